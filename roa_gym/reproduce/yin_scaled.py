"""yin-scaled (Appendix A): l1, l2 and linf balls with the diagonal scaling of largest area (CMA-ES)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.plots import ball_outline, plot_truth_outlines, truth_component
from roa_gym.reproduce.common import _budget_text, _est_record, _flags_of, _quick_note, _yin_grid, _yin_lmi_root
from roa_gym.reproduce.paper import PAPER, YIN_DELTA, YIN_T, YIN_VIEW
from roa_gym.scaling import search_scaling
from roa_gym.systems import YIN_LMI_P, yin_pendulum_loop

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context

_COLORS = {"1": "#d1495b", "2": "#1f3f99", "inf": "#edae49"}


def _figure(ctx: Context, out: dict[str, Any], grid: Any, xe: np.ndarray, candidates: int) -> Path:
    """The three scaled balls, the l2 ball of C = I and the LMI ellipse on the grid truth; the view's theta_dot
    range grows (up to the box's 8) to hold every outline."""
    a_l2_ball = math.exp(out["2"].log_volume_identity)
    outlines = {p: ball_outline(np.diag(res.C_diag), p, res.estimate.radius, xe) for p, res in out.items()}
    reach = max(float(np.abs(pts[:, 1]).max()) for pts in outlines.values())
    top = min(8.0, max(YIN_VIEW[1][1], 1.1 * reach))
    view = (YIN_VIEW[0], (-top, top))
    curves = []
    for p, res in out.items():
        c = ", ".join(f"{v:.3g}" for v in res.C_diag)
        curves.append((outlines[p], {"color": _COLORS[p], "lw": 2},
                       f"l{p}, C = diag({c}): r = {res.estimate.radius:.4g}, area {math.exp(res.log_volume):.3g} "
                       f"({math.exp(res.log_volume) / a_l2_ball:.2f}x the l2 ball)"))
    curves.append((ball_outline(np.eye(2), 2, out["2"].identity.radius, xe), {"color": "#1f3f99", "lw": 1.2, "ls": ":"},
                   f"l2 ball, C = I: r = {out['2'].identity.radius:.4g}"))
    curves.append((ball_outline(_yin_lmi_root(np.asarray(YIN_LMI_P, dtype=float)), 2, 1.0, xe),
                   {"color": "k", "lw": 1.4, "ls": "--"}, "LMI inner estimate x^T P x <= 1"))
    note = _quick_note(ctx, grid)
    title = (f"Yin pendulum: l1, l2, linf balls with searched diagonal scalings\n({candidates} candidates "
             f"per norm, CMA-ES; T = {YIN_T}, delta = {YIN_DELTA}; axes to scale)" + (f"\n{note}" if note else ""))
    return plot_truth_outlines(grid, truth_component(grid, xe), curves, ctx.figure("appendix-a-yin-l1-linf.png"),
                               title=title, view=view, figsize=(7.4, 8.2 + 0.35 * (top - YIN_VIEW[1][1])), ncol=1)


def _details(out: dict[str, Any], a_l2_ball: float) -> list[str]:
    details = ["| norm | best C (diagonal, geometric mean 1) | radius | area | C = I radius | C = I area | gain over "
               "C = I | area / l2 ball (C = I) | candidates | rollouts | wall (s) |",
               "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p, r in out.items():
        details.append(f"| l{p} | ({', '.join(f'{v:.4g}' for v in r.C_diag)}) | {r.estimate.radius:.4g} | "
                       f"{math.exp(r.log_volume):.4g} | {r.identity.radius:.4g} | "
                       f"{math.exp(r.log_volume_identity):.4g} "
                       f"| {r.gain:.3g} | {math.exp(r.log_volume) / a_l2_ball:.3g} | {len(r.candidates)} | "
                       f"{r.n_rollouts} | {r.wall_s:.1f} |")
    return details


def _data(out: dict[str, Any], a_l2_ball: float) -> dict[str, Any]:
    return {p: {"C_diag": list(r.C_diag), "radius": r.estimate.radius, "area": math.exp(r.log_volume),
                "identity_radius": r.identity.radius, "identity_area": math.exp(r.log_volume_identity),
                "gain": r.gain, "ratio_to_l2_ball": math.exp(r.log_volume) / a_l2_ball,
                "candidates": [list(c.C_diag) + [c.radius] for c in r.candidates],
                "n_rollouts": r.n_rollouts, "wall_s": r.wall_s, "estimate": _est_record(r.estimate)}
            for p, r in out.items()}


def exp_yin_scaled(ctx: Context) -> dict[str, Any]:
    """Appendix A: l1, l2 and linf balls with the diagonal scaling of largest area (CMA-ES), against C = I.

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    b = ctx.budget("yin-scaled")
    loop = yin_pendulum_loop()
    out: dict[str, Any] = {}
    rollouts = 0
    for p in ("1", "2", "inf"):
        res = search_scaling(loop, p=p, budget=b["candidates"], seed=ctx.seed, horizon=YIN_T, delta=YIN_DELTA,
                             grad="autodiff", **b["estimate"])
        ctx.log(f"  l{p}: {res.summary()}")
        rollouts += res.n_rollouts
        out[p] = res
    a_l2_ball = math.exp(out["2"].log_volume_identity)
    grid = _yin_grid(ctx, b["grid"])
    path = _figure(ctx, out, grid, loop.spec.xe, b["candidates"])
    ours = "; ".join(f"l{p}: area {math.exp(r.log_volume) / a_l2_ball:.2f}x the l2 ball (C = I), gain {r.gain:.2f}x "
                     f"over its own C = I" for p, r in out.items())
    return {"paper": PAPER["yin-scaled"], "ours": ours,
            "settings": f"l1, l2, linf; C = diag by CMA-ES ({b['candidates']} candidates each, C = I first); "
                        f"T = {YIN_T}; delta = {YIN_DELTA}; autodiff; {_budget_text(b['estimate'])}",
            "rollouts": rollouts, "grid_rollouts": grid.n_rollouts,
            "flags": _flags_of(*(r.estimate for r in out.values())), "figures": [path],
            "details": _details(out, a_l2_ball), "data": _data(out, a_l2_ball)}
