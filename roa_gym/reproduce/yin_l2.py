"""yin-l2 (Fig. 3 left): the Yin controller's PGD ball and ellipse against the published LMI inner estimate."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.plots import ball_outline, plot_truth_outlines, truth_component
from roa_gym.reproduce.common import (
    _budget_text,
    _cell_area,
    _cx,
    _est_record,
    _estimate,
    _flags_of,
    _quick_note,
    _yin_grid,
    _yin_lmi_root,
)
from roa_gym.reproduce.paper import PAPER, YIN_DELTA, YIN_T, YIN_VIEW
from roa_gym.systems import YIN_LMI_P, yin_pendulum_loop

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


def _areas(ball: Any, ell: Any, grid: Any, truth: np.ndarray, P: np.ndarray) -> dict[str, Any]:
    """The sets' areas (theta x theta_dot), the grid's checks of the LMI ellipse, and what contains it."""
    U, Vg = np.meshgrid(grid.u, grid.v)
    X = np.stack([U.ravel(), Vg.ravel()], 1)
    xPx = np.einsum("bi,ij,bj->b", X, P, X).reshape(U.shape)
    sq_det = math.sqrt(float(np.linalg.det(P)))
    lmi_extent = 1 / math.sqrt(float(np.linalg.eigh(P)[0].min()))  # the LMI ellipse's largest l2 reach
    return {"lmi": math.pi / sq_det, "ball": math.pi * ball.radius ** 2, "ellipse": math.pi * ell.radius ** 2 / sq_det,
            "truth_in_box": float(truth.sum()) * _cell_area(grid),
            "r_ell_grid": float(np.sqrt(xPx[grid.failed].min())) if grid.failed.any() else math.inf,
            "lmi_fail": int((grid.failed & (xPx <= 1.0)).sum()), "lmi_pts": int((xPx <= 1.0).sum()),
            "ball_has_lmi": ball.radius >= lmi_extent, "ell_has_lmi": ell.radius >= 1.0}


def _figure(ctx: Context, ball: Any, ell: Any, grid: Any, truth: np.ndarray, C_P: np.ndarray,
            xe: np.ndarray) -> Path:
    curves = [(ball_outline(np.eye(2), 2, ball.radius, xe), {"color": "#1f3f99", "ls": "-", "lw": 2.0},
               f"PGD ball, C = I: r = {ball.radius:.4g}"),
              (ball_outline(C_P, 2, ell.radius, xe), {"color": "#7b2d8e", "ls": "-", "lw": 2.0},
               f"PGD ellipse, C = P^1/2: x^T P x <= r^2, r = {ell.radius:.4g}"),
              (ball_outline(C_P, 2, 1.0, xe), {"color": "k", "ls": "--", "lw": 1.6},
               "LMI inner estimate x^T P x <= 1 (published P)")]
    markers = [(np.asarray(est.counterexample), color, f"counterexample of the {what}: "
                f"({est.counterexample[0]:.3f}, {est.counterexample[1]:.3f})")
               for est, color, what in ((ball, "#1f3f99", "ball"), (ell, "#7b2d8e", "ellipse"))
               if est.counterexample is not None]
    note = _quick_note(ctx, grid)
    title = ("Yin et al. NN controller: PGD estimates vs the LMI inner estimate\n(l2, T = 500, delta = 0.1; "
             "axes to scale)" + (f"\n{note}" if note else ""))
    return plot_truth_outlines(grid, truth, curves, ctx.figure("fig3-left-yin.png"), markers=markers, title=title,
                               view=YIN_VIEW, figsize=(7.4, 8.2), ncol=2)


def _details(ball: Any, ell: Any, grid: Any, P: np.ndarray, a: dict[str, Any]) -> list[str]:
    lmi = a["lmi"]
    return [
        f"The LMI ellipse is Yin et al.'s published P = [[{P[0, 0]}, {P[0, 1]}], [{P[1, 0]}, {P[1, 1]}]] "
        f"(`roa_gym.systems.YIN_LMI_P`; not re-solved here). Areas (theta x theta_dot, rad^2/s):",
        "",
        "| set | size | area | area / LMI |",
        "|---|---|---|---|",
        f"| LMI inner estimate x^T P x <= 1 | - | {lmi:.4g} | 1 |",
        f"| PGD ball, C = I | r = {ball.radius:.4g} [{ball.r_lo:.4g}, {ball.r_hi:.4g}] | {a['ball']:.4g} | "
        f"{a['ball'] / lmi:.3g} |",
        f"| PGD ellipse, C = P^(1/2) | r = {ell.radius:.4g} [{ell.r_lo:.4g}, {ell.r_hi:.4g}] | {a['ellipse']:.4g} | "
        f"{a['ellipse'] / lmi:.3g} |",
        f"| true ROA (grid, the component of x_e inside the box [-pi, pi] x [-8, 8]; it runs on past "
        f"theta_dot = +-8) | - | {a['truth_in_box']:.4g} | {a['truth_in_box'] / lmi:.3g} |",
        "",
        f"Grid check: {a['lmi_fail']} of the {a['lmi_pts']} grid states inside the LMI ellipse fail (an inner "
        f"estimate: 0 expected); the grid's largest failure-free ball is r = {grid.r_inscribed:.4g} and its largest "
        f"failure-free P-ellipse r = {a['r_ell_grid']:.4g} (grid resolution {grid.u[1] - grid.u[0]:.3g} rad x "
        f"{grid.v[1] - grid.v[0]:.3g} rad/s). Ball counterexample {_cx(ball)}, ellipse counterexample {_cx(ell)}; "
        f"checks {ball.check_failures}/{ball.check_n} and {ell.check_failures}/{ell.check_n} failing samples.",
    ]


def exp_yin_l2(ctx: Context) -> dict[str, Any]:
    """Fig. 3 left: the Yin controller's PGD ball (C = I) and ellipse (C = P^(1/2)) against the published LMI
    ellipse x^T P x <= 1 and the grid truth; area ratios.

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    b = ctx.budget("yin-l2")
    loop = yin_pendulum_loop()
    P = np.asarray(YIN_LMI_P, dtype=float)
    C_P = _yin_lmi_root(P)
    kw = dict(horizon=YIN_T, delta=YIN_DELTA, grad="autodiff", seed=ctx.seed, budget=b["estimate"])
    ball = _estimate(loop, C=np.eye(2), **kw)
    ctx.log(f"  ball (C = I): {ball.summary()}")
    ell = _estimate(loop, C=C_P, warm_start=ball, **kw)
    ctx.log(f"  ellipse (C = P^1/2): {ell.summary()}")
    grid = _yin_grid(ctx, b["grid"])
    truth = truth_component(grid, loop.spec.xe)
    a = _areas(ball, ell, grid, truth, P)
    path = _figure(ctx, ball, ell, grid, truth, C_P, loop.spec.xe)
    ours = (f"ball r = {ball.radius:.4g} (grid's largest ball {grid.r_inscribed:.4g}), area "
            f"{a['ball'] / a['lmi']:.2f}x the LMI ellipse's; ellipse r = {ell.radius:.4g} "
            f"(grid {a['r_ell_grid']:.4g}), area {a['ellipse'] / a['lmi']:.2f}x; both contain the LMI ellipse: "
            f"{'yes' if a['ball_has_lmi'] else 'no'} / {'yes' if a['ell_has_lmi'] else 'no'}; "
            f"true ROA inside the box {a['truth_in_box'] / a['lmi']:.1f}x")
    return {"paper": PAPER["yin-l2"], "ours": ours,
            "settings": f"l2; C = I and C = P^(1/2); T = {YIN_T}; delta = {YIN_DELTA}; autodiff; "
                        f"{_budget_text(b['estimate'])}; grid {b['grid']}^2 on the box",
            "rollouts": ball.n_rollouts + ell.n_rollouts, "grid_rollouts": grid.n_rollouts,
            "flags": _flags_of(ball, ell), "figures": [path], "details": _details(ball, ell, grid, P, a),
            "data": {"ball": _est_record(ball), "ellipse": _est_record(ell), "P": P.tolist(),
                     "area": {k: a[k] for k in ("lmi", "ball", "ellipse", "truth_in_box")},
                     "ratio_to_lmi": {"ball": a["ball"] / a["lmi"], "ellipse": a["ellipse"] / a["lmi"],
                                      "truth": a["truth_in_box"] / a["lmi"]},
                     "contains_lmi": {"ball": a["ball_has_lmi"], "ellipse": a["ell_has_lmi"]},
                     "grid": {"resolution": b["grid"], "r_ball": grid.r_inscribed, "r_ellipse": a["r_ell_grid"],
                              "lmi_points": a["lmi_pts"], "lmi_points_failing": a["lmi_fail"]}}}
