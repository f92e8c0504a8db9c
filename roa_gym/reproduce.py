"""``roa-gym reproduce``: the experiments of Havens et al. (L4DC 2022), one command, one table, the figures.

Each experiment is one function that drives the package's public pieces (:func:`roa_gym.search.estimate_roa`,
:func:`roa_gym.evaluate.plan_evaluation` / :func:`~roa_gym.evaluate.build_loop`,
:func:`roa_gym.scaling.search_scaling`, the slice grids and figures of :mod:`roa_gym.plots`) and returns one
row: the paper's number or claim (with its section), ours, the settings, the rollouts, the wall and CPU time
and the flags, plus a details section and its figures. :func:`run_reproduction` runs the experiments asked
for and writes ``results/paper.md`` and ``results/paper.json`` and the figures under ``figures/paper/`` of
the output folder (default: the checkout's ``evaluations/``; with ``quick``, ``roa-gym-out/reproduce-quick``,
so that a smoke run never stands in for the real table).

Experiments (names for ``--only``): :data:`EXPERIMENTS`. ``quick`` runs every one at small budgets (pixel
experiments at tiny ones, with a shorter horizon for the pixel pendulum); the full budgets are in
:data:`BUDGETS`. Rows of an earlier run with the same budget that this run does not redo are kept (each row
says when it ran), so ``--only cubic-10000`` adds the long run to a finished table.

The paper's numbers and claims (:data:`PAPER`) are quoted from its text; where it gives a figure only, the
row says so.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: The experiments, in the order they run (and appear in the table).
EXPERIMENTS = ("yin-l2", "yin-scaled", "pendulum-pixels", "cartpole-balance", "cartpole-double", "cubic",
               "cubic-10000", "convergence")

PAPER_REF = "Havens, Keivan, Seiler, Dullerud, Hu, L4DC 2022"

#: The paper's number or claim per experiment (quoted; its section and figure).
PAPER: dict[str, dict[str, str]] = {
    "yin-l2": {
        "claim": "PGD ball (C = I) and PGD ellipse of the LMI's shape are both larger than the LMI inner estimate: "
                 "they \"subsume the LMI estimate with a volume several times larger\" (figure only, no number)",
        "source": "Experiments, Inverted-Pendulum: the pendulum figure, left"},
    "yin-scaled": {
        "claim": "searched scalings give l1 and linf sets that \"significantly improve on the spherical and ellipsoid "
                 "estimates, especially in the case of the l1 norm\" (figure only, no number)",
        "source": "Appendix, Alternative Norm Projections: its figure"},
    "pendulum-pixels": {
        "claim": "SAC (DrQ architecture) from two 84x84 RGB frames \"performs similarly to the state-feedback case and "
                 "has a similar true ROA\"; \"very similar ROA estimates\" (figure only, no number)",
        "source": "Experiments, Inverted-Pendulum: the pendulum figure, right"},
    "cartpole-balance": {
        "claim": "r_hat = 0.181 (state feedback), 0.283 (image-based); C = I, T = 200, delta = 0.1, finite "
                 "differences (the paper states neither the radius' units nor the state's coordinates)",
        "source": "Experiments, Cart-Pole, single link: text and figure"},
    "cartpole-double": {
        "claim": "r_hat = 0.034 (state feedback), 0.077 (image-based); same protocol, 6-D",
        "source": "Experiments, Cart-Pole, double link: text"},
    "cubic": {
        "claim": "r_hat / r* close to 1 for n = 2 ... 1000 (mean +/- std over 10 M per n up to 500, one M at 1000), "
                 "\"slight over-estimates\"; T = 100, delta = 1e-2, finite differences; n = 1000 \"within four hours\" "
                 "on a laptop",
        "source": "Experiments, Cubic Systems: text and figure"},
    "cubic-10000": {
        "claim": "not in the paper (its largest n is 1000, about 4 h)",
        "source": "Experiments, Cubic Systems"},
    "convergence": {
        "claim": "the boundary (closed-form) update converges at about the same rate for every T and faster than "
                 "PGD; PGD needs more iterations as T grows (figure only)",
        "source": "Appendix, Comparison of Convergence: its figure"},
}

TITLES = {
    "yin-l2": "Yin et al. pendulum, state feedback: PGD ball and ellipse vs the LMI inner estimate",
    "yin-scaled": "Yin pendulum: l1 / l2 / linf with a searched diagonal scaling",
    "pendulum-pixels": "Pixel pendulum (84x84 RGB, 3 frames)",
    "cartpole-balance": "Cartpole, one pole: state and pixels",
    "cartpole-double": "Cartpole, two poles",
    "cubic": "Cubic system: accuracy and cost against n",
    "cubic-10000": "Cubic system at n = 10,000",
    "convergence": "Boundary update vs PGD against T",
}

_STATE_QUICK = {"restarts": 1, "steps": 3, "rtol": 0.05, "n_check": 16, "probes": 8, "patience": 1,
                "invariant": False}
#: Pixel estimates in the full run: every rollout renders each frame (about 10-30 ms per step on 2 cores), so a
#: smaller budget than the state tasks' (fewer probes: each is a full T-step rollout), as the shipped agents' table.
_PIXEL_FULL = {"restarts": 2, "steps": 5, "rtol": 0.02, "probes": 8, "patience": 2, "n_check": 64}
_PIXEL_QUICK = {"restarts": 0, "steps": 2, "rtol": 0.25, "n_check": 4, "probes": 4, "patience": 1,
                "invariant": False}

#: Per experiment and mode, what is run. ``estimate`` entries are :func:`~roa_gym.search.estimate_roa` settings
#: (defaults for the rest); ``grid`` is grid points per axis of the slice truth.
BUDGETS: dict[str, dict[str, dict[str, Any]]] = {
    "yin-l2": {
        "quick": {"estimate": {"restarts": 2, "steps": 10, "rtol": 5e-3, "n_check": 200}, "grid": 121},
        "full": {"estimate": {}, "grid": 401}},
    "yin-scaled": {
        "quick": {"candidates": 3, "estimate": {"restarts": 1, "steps": 6, "rtol": 2e-2, "n_check": 0, "probes": 8,
                                                "invariant": False}, "grid": 121},
        "full": {"candidates": 30, "estimate": {"n_check": 200}, "grid": 401}},
    "pendulum-pixels": {
        "quick": {"horizon": 40, "estimate": _PIXEL_QUICK, "state_estimate": _STATE_QUICK, "grid": 5, "n_traj": 1},
        "full": {"horizon": 500, "estimate": _PIXEL_FULL,
                 "state_estimate": {"n_check": 200}, "grid": 21, "n_traj": 2}},
    "cartpole-balance": {
        "quick": {"state": _STATE_QUICK, "pixels": _PIXEL_QUICK, "grid_state": 11, "grid_pixels": 5, "n_traj": 1},
        "full": {"state": {"restarts": 2, "steps": 10}, "pixels": _PIXEL_FULL, "grid_state": 41, "grid_pixels": 25,
                 "n_traj": 2}},
    "cartpole-double": {
        "quick": {"state": _STATE_QUICK, "pixels": _PIXEL_QUICK},
        "full": {"state": {"restarts": 2, "steps": 10}, "pixels": _PIXEL_FULL}},
    "cubic": {
        "quick": {"ns": [2, 5, 10], "M": 2, "modes": ["fd-forward", "autodiff"]},
        "full": {"ns": [2, 5, 10, 20, 50, 100, 500, 1000], "M": 10, "modes": ["fd-forward", "autodiff"]}},
    "cubic-10000": {"quick": {"n": 500}, "full": {"n": 10000}},
    "convergence": {
        "quick": {"horizons": [50, 150, 500], "steps": 25},
        "full": {"horizons": [50, 100, 200, 500, 1000], "steps": 40}},
}

#: The paper's cartpole protocol: T in physics steps (divided by a task's action repeat), delta, norm, gradient.
CARTPOLE_T_PHYSICS = 200
CARTPOLE_DELTA = 0.1
#: The Yin protocol (the task's own): T, delta.
YIN_T, YIN_DELTA = 500, 0.1
#: The view of the Yin figures (theta, theta_dot), equal scales: the box's theta range, |theta_dot| <= 4 of its 8
#: (the true ROA is a band that runs on to the box's edge).
YIN_VIEW = ((-math.pi, math.pi), (-4.0, 4.0))
#: The cubic protocol: T, delta; large n (>= 500) budget as in evaluations/benchmarks/cubic_scaling.py.
CUBIC_T, CUBIC_DELTA = 100, 1e-2
CUBIC_LARGE = {"restarts": 0, "probes": 0, "steps": 10}
#: The paper's CPU time at n = 1000 ("within four hours" on a laptop), for Fig. 5.
PAPER_CUBIC_1000_S = 4 * 3600.0

COLUMNS = ("experiment", "paper", "ours", "settings", "rollouts", "wall (s)", "flags")


class ReproduceError(ValueError):
    """Bad arguments to the reproduction (one line, naming the fix)."""


@dataclass
class Context:
    """What every experiment gets: the mode, the output folders, the rollout engine's settings, a log."""

    mode: str
    root: Path
    seed: int = 0
    n_envs: int = 16
    workers: int = 1
    pixel_grid: int | None = None
    log: Callable[[str], None] = lambda m: None
    cache: dict = field(default_factory=dict)

    @property
    def quick(self) -> bool:
        return self.mode == "quick"

    @property
    def figures(self) -> Path:
        return self.root / "figures" / "paper"

    @property
    def results(self) -> Path:
        return self.root / "results"

    def budget(self, name: str) -> dict[str, Any]:
        return BUDGETS[name][self.mode]

    def partial(self, name: str) -> Path:
        """Where an experiment keeps the cases it has finished, so a killed run resumes (``partial/``);
        removed once its row is written. It is tracked, not ignored: commit it as cases land and a later session or
        machine resumes from a fresh checkout."""
        return self.root / "partial" / f"{name}-{self.mode}.jsonl"

    def figure(self, name: str) -> Path:
        self.figures.mkdir(parents=True, exist_ok=True)
        return self.figures / name

    def rel(self, path: Path) -> str:
        """A figure's path as the markdown in ``results/`` links it."""
        return os.path.relpath(path, self.results)


# ---- small helpers ----------------------------------------------------------------------------------------
def _checkout() -> Path | None:
    from roa_gym.paths import checkout_root

    return checkout_root()


def _agent_path(name: str) -> Path | None:
    """A shipped agent bundle by folder name (the checkout's ``agents/``), or None where it is missing."""
    root = _checkout()
    for base in ([root / "agents"] if root is not None else []) + [Path.cwd() / "agents"]:
        if (base / name / "agent.toml").is_file():
            return base / name
    return None


def _est_record(est: Any) -> dict[str, Any]:
    """The parts of an estimate the JSON keeps."""
    return {"radius": float(est.radius), "r_lo": float(est.r_lo), "r_hi": float(est.r_hi),
            "r_max": float(est.r_max), "at_cap": bool(est.at_cap), "p": est.norm_label, "horizon": int(est.horizon),
            "delta": float(est.delta), "grad": est.grad,
            "C": [list(map(float, row)) for row in est.C],
            "counterexample": None if est.counterexample is None else [float(v) for v in est.counterexample],
            "n_rollouts": int(est.n_rollouts), "invariant_rollouts": int(est.invariant_rollouts),
            "wall_s": float(est.wall_s), "check": f"{est.check_failures}/{est.check_n}", "flags": list(est.flags)}


def _fmt(v: float, d: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.{d}g}"


def _budget_text(b: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in b.items()) or "estimator defaults"


def _flags_of(*ests: Any) -> list[str]:
    out: list[str] = []
    for e in ests:
        for f in getattr(e, "flags", ()):
            if f not in out:
                out.append(f)
    return out


def _cpu_time() -> float:
    """CPU seconds of this process and of its finished children: ``--workers N`` rollout processes do the pixel
    experiments' work, and their time counts once the loop that started them is closed (and they are reaped)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _close(loop: Any, keep: Any = None) -> None:
    if loop is not None and loop is not keep and callable(getattr(loop, "close", None)):
        loop.close()


def _load(agent: Path, task_name: str, *, horizon: int, delta: float, n_envs: int, workers: int,
          grad: str | None = None) -> tuple[Any, Any, Any, str]:
    """(task, plan, loop, grad) of a shipped agent on a task: the torch loop where autodiff applies, else real
    env copies (:meth:`roa_gym.evaluate.EvaluationPlan.loop`; close it after use unless it is the plan's torch
    loop)."""
    from roa_gym.evaluate import plan_evaluation

    plan = plan_evaluation(str(agent), task_name, episodes=0, horizon=horizon, delta=delta, grad=grad,
                           n_envs=n_envs, workers=workers)
    return plan.task, plan, plan.loop(), plan.grad


def _estimate(loop: Any, *, C: Any, horizon: int, delta: float, grad: str, seed: int, budget: dict[str, Any],
              p: Any = 2, warm_start: Any = None) -> Any:
    from roa_gym.search import estimate_roa

    return estimate_roa(loop, p=p, C=C, horizon=horizon, delta=delta, grad=grad, seed=seed, warm_start=warm_start,
                        **budget)


def _outline(C: np.ndarray, p: Any, r: float, xe: np.ndarray, k: int = 721) -> np.ndarray:
    """Points (k, 2) on the boundary of ``{x : ||C (x - x_e)||_p <= r}`` in 2-D."""
    from roa_gym.specs import norm, parse_norm

    ang = np.linspace(0, 2 * np.pi, k)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    z = r * u / norm(u, parse_norm(p), axis=1)[:, None]
    return xe[None, :] + z @ np.linalg.inv(C).T


def _truth_component(grid: Any, xe: np.ndarray) -> np.ndarray:
    """The grid's converging states connected to x_e (the true ROA's cells on the grid)."""
    from scipy import ndimage

    ok = ~grid.failed
    lab, _ = ndimage.label(ok)
    i = int(np.argmin(np.abs(grid.v - xe[grid.axes[1]])))
    j = int(np.argmin(np.abs(grid.u - xe[grid.axes[0]])))
    return lab == lab[i, j] if lab[i, j] > 0 else np.zeros_like(ok)


def _odd(res: int) -> int:
    """A grid resolution with x_e on the grid (the slices are centred on it)."""
    return res if res % 2 else res + 1


def _cell_area(grid: Any) -> float:
    return float((grid.u[1] - grid.u[0]) * (grid.v[1] - grid.v[0]))


def _plt():
    from roa_gym.plots import _plt as plt_

    return plt_()


def _save(fig: Any, path: Path) -> Path:
    from roa_gym.plots import _save as save_

    return save_(fig, path)


# ---- the Yin pendulum -------------------------------------------------------------------------------------
def _yin_grid(ctx: Context, res: int) -> Any:
    """The Yin closed loop's (T = 500, delta = 0.1) truth on the whole admissible box, cached per resolution."""
    key = ("yin-grid", res)
    if key not in ctx.cache:
        from roa_gym.plots import roa_slice_grid
        from roa_gym.systems import yin_pendulum_loop

        loop = yin_pendulum_loop()
        ext = [(float(loop.spec.low[0]), float(loop.spec.high[0])), (float(loop.spec.low[1]),
                                                                     float(loop.spec.high[1]))]
        t0 = time.perf_counter()
        ctx.cache[key] = roa_slice_grid(loop, horizon=YIN_T, delta=YIN_DELTA, extent=ext, resolution=res,
                                        C=np.eye(2), p=2)
        ctx.log(f"  grid truth {res}x{res} on the box: {time.perf_counter() - t0:.1f} s")
    return ctx.cache[key]


def _yin_axes(ax: Any, grid: Any, truth: np.ndarray, view: Any = YIN_VIEW) -> list[Any]:
    """Draw the grid truth on ``ax``; the legend handles."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ax.pcolormesh(grid.u, grid.v, truth.astype(float), cmap=ListedColormap(["#f4c7c3", "#cfe8cf"]), shading="auto",
                  vmin=0, vmax=1, rasterized=True)
    ax.set_xlim(*view[0])
    ax.set_ylim(*view[1])
    ax.set_aspect("equal")
    ax.set_xlabel("theta [rad]")
    ax.set_ylabel("theta_dot [rad/s]")
    ax.plot(0, 0, "k+", ms=9)
    return [Patch(color="#cfe8cf", label=f"true ROA (grid {len(grid.u)}x{len(grid.v)}, T={grid.horizon}, "
                                         f"delta={grid.delta:g})"),
            Patch(color="#f4c7c3", label="fails")]


def exp_yin_l2(ctx: Context) -> dict[str, Any]:
    """Fig. 3 left: the Yin controller's PGD ball (C = I) and ellipse (C = P^(1/2)) against the published LMI
    ellipse x^T P x <= 1 and the grid truth; area ratios."""
    from matplotlib.lines import Line2D

    from roa_gym.systems import YIN_LMI_P, yin_pendulum_loop

    b = ctx.budget("yin-l2")
    loop = yin_pendulum_loop()
    P = np.asarray(YIN_LMI_P, dtype=float)
    lam, V = np.linalg.eigh(P)
    C_P = (V * np.sqrt(lam)) @ V.T
    kw = dict(horizon=YIN_T, delta=YIN_DELTA, grad="autodiff", seed=ctx.seed, budget=b["estimate"])
    ball = _estimate(loop, C=np.eye(2), **kw)
    ctx.log(f"  ball (C = I): {ball.summary()}")
    ell = _estimate(loop, C=C_P, warm_start=ball, **kw)
    ctx.log(f"  ellipse (C = P^1/2): {ell.summary()}")
    grid = _yin_grid(ctx, b["grid"])
    truth = _truth_component(grid, loop.spec.xe)
    U, Vg = np.meshgrid(grid.u, grid.v)
    X = np.stack([U.ravel(), Vg.ravel()], 1)
    xPx = np.einsum("bi,ij,bj->b", X, P, X).reshape(U.shape)
    sq_det = math.sqrt(float(np.linalg.det(P)))
    a_lmi = math.pi / sq_det
    a_ball = math.pi * ball.radius ** 2
    a_ell = math.pi * ell.radius ** 2 / sq_det
    a_truth = float(truth.sum()) * _cell_area(grid)
    r_ell_grid = float(np.sqrt(xPx[grid.failed].min())) if grid.failed.any() else math.inf
    lmi_fail = int((grid.failed & (xPx <= 1.0)).sum())
    lmi_pts = int((xPx <= 1.0).sum())
    lmi_extent = 1 / math.sqrt(float(lam.min()))  # the LMI ellipse's largest l2 reach
    ball_has_lmi = ball.radius >= lmi_extent
    ell_has_lmi = ell.radius >= 1.0
    # figure
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.4, 8.2), dpi=100, layout="constrained")
    handles = _yin_axes(ax, grid, truth)
    for pts, color, ls, lw, label in (
            (_outline(np.eye(2), 2, ball.radius, loop.spec.xe), "#1f3f99", "-", 2.0,
             f"PGD ball, C = I: r = {ball.radius:.4g}"),
            (_outline(C_P, 2, ell.radius, loop.spec.xe), "#7b2d8e", "-", 2.0,
             f"PGD ellipse, C = P^1/2: x^T P x <= r^2, r = {ell.radius:.4g}"),
            (_outline(C_P, 2, 1.0, loop.spec.xe), "k", "--", 1.6,
             "LMI inner estimate x^T P x <= 1 (published P)")):
        ax.plot(pts[:, 0], pts[:, 1], color=color, ls=ls, lw=lw)
        handles.append(Line2D([], [], color=color, ls=ls, lw=lw, label=label))
    for est, color, what in ((ball, "#1f3f99", "ball"), (ell, "#7b2d8e", "ellipse")):
        if est.counterexample is not None:
            cx = np.asarray(est.counterexample)
            ax.plot(cx[0], cx[1], marker="X", color=color, ms=11, mec="white", ls="none")
            handles.append(Line2D([], [], color=color, marker="X", ms=9, mec="white", ls="none",
                                  label=f"counterexample of the {what}: ({cx[0]:.3f}, {cx[1]:.3f})"))
    ax.set_title("Yin et al. NN controller: PGD estimates vs the LMI inner estimate\n(l2, T = 500, delta = 0.1; "
                 "axes to scale)", fontsize=10)
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=7.5, frameon=False)
    path = _save(fig, ctx.figure("fig3-left-yin.png"))
    ours = (f"ball r = {ball.radius:.4g} (grid's largest ball {grid.r_inscribed:.4g}), area {a_ball / a_lmi:.2f}x "
            f"the LMI ellipse's; ellipse r = {ell.radius:.4g} (grid {r_ell_grid:.4g}), area {a_ell / a_lmi:.2f}x; "
            f"both contain the LMI ellipse: {'yes' if ball_has_lmi else 'no'} / {'yes' if ell_has_lmi else 'no'}; "
            f"true ROA inside the box {a_truth / a_lmi:.1f}x")
    details = [
        f"The LMI ellipse is Yin et al.'s published P = [[{P[0, 0]}, {P[0, 1]}], [{P[1, 0]}, {P[1, 1]}]] "
        f"(`roa_gym.systems.YIN_LMI_P`; not re-solved here). Areas (theta x theta_dot, rad^2/s):",
        "",
        "| set | size | area | area / LMI |",
        "|---|---|---|---|",
        f"| LMI inner estimate x^T P x <= 1 | - | {a_lmi:.4g} | 1 |",
        f"| PGD ball, C = I | r = {ball.radius:.4g} [{ball.r_lo:.4g}, {ball.r_hi:.4g}] | {a_ball:.4g} | "
        f"{a_ball / a_lmi:.3g} |",
        f"| PGD ellipse, C = P^(1/2) | r = {ell.radius:.4g} [{ell.r_lo:.4g}, {ell.r_hi:.4g}] | {a_ell:.4g} | "
        f"{a_ell / a_lmi:.3g} |",
        f"| true ROA (grid, the component of x_e inside the box [-pi, pi] x [-8, 8]; it runs on past "
        f"theta_dot = +-8) | - | {a_truth:.4g} | {a_truth / a_lmi:.3g} |",
        "",
        f"Grid check: {lmi_fail} of the {lmi_pts} grid states inside the LMI ellipse fail (an inner estimate: 0 "
        f"expected); the grid's largest failure-free ball is r = {grid.r_inscribed:.4g} and its largest "
        f"failure-free P-ellipse r = {r_ell_grid:.4g} (grid resolution {grid.u[1] - grid.u[0]:.3g} rad x "
        f"{grid.v[1] - grid.v[0]:.3g} rad/s). Ball counterexample {_cx(ball)}, ellipse counterexample {_cx(ell)}; "
        f"checks {ball.check_failures}/{ball.check_n} and {ell.check_failures}/{ell.check_n} failing samples.",
    ]
    return {"paper": PAPER["yin-l2"], "ours": ours,
            "settings": f"l2; C = I and C = P^(1/2); T = {YIN_T}; delta = {YIN_DELTA}; autodiff; "
                        f"{_budget_text(b['estimate'])}; grid {b['grid']}^2 on the box",
            "rollouts": ball.n_rollouts + ell.n_rollouts, "grid_rollouts": grid.n_rollouts,
            "flags": _flags_of(ball, ell), "figures": [path], "details": details,
            "data": {"ball": _est_record(ball), "ellipse": _est_record(ell), "P": P.tolist(),
                     "area": {"lmi": a_lmi, "ball": a_ball, "ellipse": a_ell, "truth_in_box": a_truth},
                     "ratio_to_lmi": {"ball": a_ball / a_lmi, "ellipse": a_ell / a_lmi, "truth": a_truth / a_lmi},
                     "contains_lmi": {"ball": ball_has_lmi, "ellipse": ell_has_lmi},
                     "grid": {"resolution": b["grid"], "r_ball": grid.r_inscribed, "r_ellipse": r_ell_grid,
                              "lmi_points": lmi_pts, "lmi_points_failing": lmi_fail}}}


def _cx(est: Any) -> str:
    if est.counterexample is None:
        return "none (r_hi = inf)"
    return "(" + ", ".join(f"{v:.4g}" for v in est.counterexample) + ")"


def exp_yin_scaled(ctx: Context) -> dict[str, Any]:
    """Appendix A: l1, l2 and linf balls with the diagonal scaling of largest area (CMA-ES), against C = I."""
    from matplotlib.lines import Line2D

    from roa_gym.scaling import search_scaling
    from roa_gym.systems import YIN_LMI_P, yin_pendulum_loop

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
    truth = _truth_component(grid, loop.spec.xe)
    plt = _plt()
    outlines = {p: _outline(np.diag(res.C_diag), p, res.estimate.radius, loop.spec.xe) for p, res in out.items()}
    reach = max(float(np.abs(pts[:, 1]).max()) for pts in outlines.values())
    view = (YIN_VIEW[0], (-min(8.0, max(YIN_VIEW[1][1], 1.1 * reach)), min(8.0, max(YIN_VIEW[1][1], 1.1 * reach))))
    fig, ax = plt.subplots(figsize=(7.4, 8.2 + 0.35 * (view[1][1] - YIN_VIEW[1][1])), dpi=100, layout="constrained")
    handles = _yin_axes(ax, grid, truth, view)
    colors = {"1": "#d1495b", "2": "#1f3f99", "inf": "#edae49"}
    for p, res in out.items():
        pts = outlines[p]
        ax.plot(pts[:, 0], pts[:, 1], color=colors[p], lw=2)
        c = ", ".join(f"{v:.3g}" for v in res.C_diag)
        handles.append(Line2D([], [], color=colors[p], lw=2,
                              label=f"l{p}, C = diag({c}): r = {res.estimate.radius:.4g}, area "
                                    f"{math.exp(res.log_volume):.3g} ({math.exp(res.log_volume) / a_l2_ball:.2f}x "
                                    f"the l2 ball)"))
    pts = _outline(np.eye(2), 2, out["2"].identity.radius, loop.spec.xe)
    ax.plot(pts[:, 0], pts[:, 1], color="#1f3f99", lw=1.2, ls=":")
    handles.append(Line2D([], [], color="#1f3f99", lw=1.2, ls=":",
                          label=f"l2 ball, C = I: r = {out['2'].identity.radius:.4g}"))
    P = np.asarray(YIN_LMI_P, dtype=float)
    lam, V = np.linalg.eigh(P)
    pts = _outline((V * np.sqrt(lam)) @ V.T, 2, 1.0, loop.spec.xe)
    ax.plot(pts[:, 0], pts[:, 1], color="k", lw=1.4, ls="--")
    handles.append(Line2D([], [], color="k", lw=1.4, ls="--", label="LMI inner estimate x^T P x <= 1"))
    ax.set_title(f"Yin pendulum: l1, l2, linf balls with searched diagonal scalings\n({b['candidates']} candidates "
                 f"per norm, CMA-ES; T = {YIN_T}, delta = {YIN_DELTA}; axes to scale)", fontsize=10)
    fig.legend(handles=handles, loc="outside lower center", ncol=1, fontsize=7.5, frameon=False)
    path = _save(fig, ctx.figure("appendix-a-yin-l1-linf.png"))
    ours = "; ".join(f"l{p}: area {math.exp(r.log_volume) / a_l2_ball:.2f}x the l2 ball (C = I), gain {r.gain:.2f}x "
                     f"over its own C = I" for p, r in out.items())
    details = ["| norm | best C (diagonal, geometric mean 1) | radius | area | C = I radius | C = I area | gain over "
               "C = I | area / l2 ball (C = I) | candidates | rollouts | wall (s) |",
               "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p, r in out.items():
        details.append(f"| l{p} | ({', '.join(f'{v:.4g}' for v in r.C_diag)}) | {r.estimate.radius:.4g} | "
                       f"{math.exp(r.log_volume):.4g} | {r.identity.radius:.4g} | "
                       f"{math.exp(r.log_volume_identity):.4g} "
                       f"| {r.gain:.3g} | {math.exp(r.log_volume) / a_l2_ball:.3g} | {len(r.candidates)} | "
                       f"{r.n_rollouts} | {r.wall_s:.1f} |")
    return {"paper": PAPER["yin-scaled"], "ours": ours,
            "settings": f"l1, l2, linf; C = diag by CMA-ES ({b['candidates']} candidates each, C = I first); "
                        f"T = {YIN_T}; delta = {YIN_DELTA}; autodiff; {_budget_text(b['estimate'])}",
            "rollouts": rollouts, "grid_rollouts": grid.n_rollouts,
            "flags": _flags_of(*(r.estimate for r in out.values())), "figures": [path], "details": details,
            "data": {p: {"C_diag": list(r.C_diag), "radius": r.estimate.radius, "area": math.exp(r.log_volume),
                         "identity_radius": r.identity.radius, "identity_area": math.exp(r.log_volume_identity),
                         "gain": r.gain, "ratio_to_l2_ball": math.exp(r.log_volume) / a_l2_ball,
                         "candidates": [list(c.C_diag) + [c.radius] for c in r.candidates],
                         "n_rollouts": r.n_rollouts, "wall_s": r.wall_s, "estimate": _est_record(r.estimate)}
                     for p, r in out.items()}}


# ---- pixels and cartpoles ---------------------------------------------------------------------------------
def exp_pendulum_pixels(ctx: Context) -> dict[str, Any]:
    """Fig. 3 right: the shipped pixel pendulum agent (fd-forward through rendered frames) beside its state
    teacher and the Yin controller, estimates and grid truths on the same grid."""
    from roa_gym.plots import SliceGrid, plot_roa_slice, roa_slice_grid
    from roa_gym.search import ROAEstimate
    from roa_gym.systems import yin_pendulum_loop

    b = ctx.budget("pendulum-pixels")
    T = int(b["horizon"])
    res = _odd(int(ctx.pixel_grid or b["grid"]))
    student = _agent_path("distill-pendulum-yin-pixels")
    teacher = _agent_path("sac-pendulum-yin-state")
    drq = _agent_path("sac-drq-pendulum-yin-pixels")
    if student is None:
        raise ReproduceError("expected the agent bundle agents/distill-pendulum-yin-pixels (a checkout of the "
                             "repository), actual value: not found; run from a checkout")
    ext = [tuple(YIN_VIEW[0]), tuple(YIN_VIEW[1])]
    rows: list[dict[str, Any]] = []
    grids: dict[str, Any] = {}
    ests: dict[str, Any] = {}
    rollouts = grid_rollouts = 0
    # state controllers first (autodiff, cheap): they warm-start the pixel estimates
    state = [("Yin NN controller (state)", None, yin_pendulum_loop())]
    if teacher is not None:
        _, _, tloop, _ = _load(teacher, "pendulum-yin-state", horizon=T, delta=YIN_DELTA, n_envs=ctx.n_envs,
                               workers=1)
        state.append(("SAC teacher (state), agents/sac-pendulum-yin-state", teacher, tloop))
    for label, _, loop in state:
        est = _estimate(loop, C=np.eye(2), horizon=T, delta=YIN_DELTA, grad="autodiff", seed=ctx.seed,
                        budget=b["state_estimate"])
        ests[label] = est
        grids[label] = roa_slice_grid(loop, horizon=T, delta=YIN_DELTA, extent=ext, resolution=res, C=np.eye(2))
        rollouts += est.n_rollouts
        grid_rollouts += grids[label].n_rollouts
        ctx.log(f"  {label}: {est.summary()}")
    pixel_agents = [("pixel student (DAgger from the SAC teacher), agents/distill-pendulum-yin-pixels", student)]
    if drq is not None:
        pixel_agents.append(("SAC from pixels (RL; DrQ encoder, state critic in training), "
                             "agents/sac-drq-pendulum-yin-pixels", drq))
    figures = []
    # each pixel agent's estimate and grid (about 80 min together at full budget) are kept as they finish, so a
    # killed run resumes; keyed by the checkpoint's sha256 and everything the result depends on
    partial = ctx.partial("pendulum-pixels")
    done = {c.get("key"): c for c in _read_partial(partial)}
    resumed = 0  # of 2 * len(pixel_agents) records: an estimate and a grid per pixel agent
    for label, agent in pixel_agents:
        task, plan, loop, grad = _load(agent, "pendulum-yin-pixels", horizon=T, delta=YIN_DELTA, n_envs=ctx.n_envs,
                                       workers=ctx.workers)
        try:
            t0 = time.perf_counter()
            key = [agent.name, plan.info.sha256, T, ctx.seed, b["estimate"], b["state_estimate"]]
            est_key, grid_key = json.dumps(key + ["estimate"]), json.dumps(key + ["grid", res, ext])
            if est_key in done:
                est = ROAEstimate.from_dict(done[est_key]["estimate"])
                resumed += 1
                ctx.log(f"  {label}: resumed from {partial}: {est.summary()}")
            else:
                warm = [ests[lab] for lab, *_ in state[1:]] or list(ests.values())  # the teacher's, else Yin's
                est = _estimate(loop, C=np.eye(2), horizon=T, delta=YIN_DELTA, grad=grad, seed=ctx.seed,
                                budget=b["estimate"], warm_start=warm)
                ctx.log(f"  {label}: {est.summary()}")
                _append_partial(partial, {"key": est_key, "estimate": est.to_dict()})
            if grid_key in done:
                grid = SliceGrid.from_dict(done[grid_key]["grid"])
                resumed += 1
                ctx.log(f"  {label}: grid {res}x{res} resumed from {partial}")
            else:
                grid = roa_slice_grid(loop, horizon=T, delta=YIN_DELTA, extent=ext, resolution=res, C=np.eye(2))
                ctx.log(f"  {label}: grid {res}x{res} in {time.perf_counter() - t0:.0f} s (with the estimate)")
                _append_partial(partial, {"key": grid_key, "grid": grid.to_dict()})
            ests[label], grids[label] = est, grid
            rollouts += est.n_rollouts
            grid_rollouts += grid.n_rollouts
            name = "fig3-right-pendulum-pixels.png" if agent == student else "fig3-right-pendulum-pixels-drq.png"
            fig, _ = plot_roa_slice(loop, est, None, grid=grid, n_traj=int(b["n_traj"]), seed=ctx.seed,
                                    title=f"{plan.info.name} on {task.name}\nfd-forward through 84x84 frames, T = {T}, "
                                          f"delta = {YIN_DELTA:g}", figsize=(7.6, 6.9))
            _add_truth_outlines(fig, [(lab, grids[lab]) for lab, *_ in state])
            figures.append(_save(fig, ctx.figure(name)))
        finally:
            _close(loop)
    truth = {k: _truth_component(g, np.zeros(2)) for k, g in grids.items()}
    pix = pixel_agents[0][0]
    for label in ests:
        inter = float((truth[label] & truth[pix]).sum())
        union = float((truth[label] | truth[pix]).sum())
        rows.append({"agent": label, "radius": ests[label].radius, "r_lo": ests[label].r_lo,
                     "r_hi": ests[label].r_hi, "grad": ests[label].grad, "rollouts": ests[label].n_rollouts,
                     "truth_area": float(truth[label].sum()) * _cell_area(grids[label]),
                     "iou_with_pixel_student": inter / union if union else math.nan,
                     "flags": list(ests[label].flags), "check": f"{ests[label].check_failures}/{ests[label].check_n}"})
    r = {row["agent"]: row for row in rows}
    ours = (f"pixel student r = {r[pix]['radius']:.3g} vs Yin controller {r[state[0][0]]['radius']:.3g}"
            + (f" and its state teacher {r[state[1][0]]['radius']:.3g}" if len(state) > 1 else "")
            + "; true ROA on the grid overlaps the Yin controller's by IoU "
            + f"{r[state[0][0]]['iou_with_pixel_student']:.2f}"
            + (f", the teacher's by {r[state[1][0]]['iou_with_pixel_student']:.2f}" if len(state) > 1 else "")
            + (f"; SAC from pixels (reinforcement learning, an asymmetric state critic in training) r = "
               f"{r[pixel_agents[1][0]]['radius']:.3g}, IoU with "
               f"the student's {r[pixel_agents[1][0]]['iou_with_pixel_student']:.2f}" if drq is not None else
               ". No SAC-DrQ checkpoint exists yet (agents/sac-drq-pendulum-yin-pixels holds learning curves only): "
               "the pixel agent is distilled (DAgger) from the state SAC teacher"))
    details = _md_table(
        ("controller", "grad", "radius", "[r_lo, r_hi]", "check", "true ROA area on the grid (rad^2/s)",
         "IoU of true ROA with the pixel student's", "rollouts", "flags"),
        [(row["agent"], row["grad"], f"{row['radius']:.4g}", f"[{row['r_lo']:.4g}, {row['r_hi']:.4g}]", row["check"],
          f"{row['truth_area']:.3g}", f"{row['iou_with_pixel_student']:.3f}", row["rollouts"],
          ", ".join(row["flags"]) or "-") for row in rows])
    details += ["", f"Grid truths: {res}x{res} states on [-pi, pi] x [-4, 4] for every controller (the same grid), "
                    f"T = {T}, delta = {YIN_DELTA}; IoU = |A and B| / |A or B| of the cells connected to x_e."]
    flags = _flags_of(*ests.values())
    if ctx.quick and T != YIN_T:
        flags.append(f"quick: T = {T}, not {YIN_T}")
    if drq is None:
        flags.append("no SAC-DrQ checkpoint")
    return {"paper": PAPER["pendulum-pixels"], "ours": ours,
            "settings": f"l2; C = I; T = {T}; delta = {YIN_DELTA}; fd-forward through 84x84 RGB frames (3 stacked) "
                        f"for pixels, autodiff for the state controllers; pixels {_budget_text(b['estimate'])}; state "
                        f"{_budget_text(b['state_estimate'])}; grid {res}^2"
                        + (f"; {resumed} of {2 * len(pixel_agents)} pixel estimates and grids resumed from an "
                           "interrupted run (wall: this run's part)" if resumed else ""),
            "rollouts": rollouts, "grid_rollouts": grid_rollouts, "flags": flags, "figures": figures,
            "details": details, "data": {"rows": rows, "horizon": T, "grid": res}}


def _add_truth_outlines(fig: Any, grids: list[tuple[str, Any]]) -> None:
    """Beside a pixel agent's slice: the boundary of each state controller's grid truth (same grid), in the legend."""
    from matplotlib.lines import Line2D

    ax = fig.axes[0]
    leg = ax.get_legend()
    handles = list(leg.legend_handles) if leg is not None else []
    labels = [t.get_text() for t in leg.get_texts()] if leg is not None else []
    for (label, grid), (color, ls) in zip(grids, [("k", ":"), ("#555555", "-.")]):
        truth = _truth_component(grid, np.zeros(2)).astype(float)
        if truth.any() and not truth.all():
            ax.contour(grid.u, grid.v, truth, levels=[0.5], colors=color, linestyles=ls, linewidths=1.4)
            handles.append(Line2D([], [], color=color, ls=ls, lw=1.4))
            labels.append(f"true ROA of the {label.split(',')[0]} (grid)")
    ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7, ncol=2, frameon=False)


def _cartpole(ctx: Context, name: str, cases: list[tuple[str, str, str]],
              fig_names: dict[str, str] | None = None) -> dict[str, Any]:
    """Cartpole experiments: each (label, agent folder, task) in C = I and in the task's C, T = 200 physics steps
    (divided by the task's action repeat), delta = 0.1, l2, fd-forward; the slice of each C = I estimate where
    ``fig_names`` names a figure for its observation kind ("state", "pixels")."""
    from roa_gym.plots import plot_roa_slice, roa_slice_grid, slice_extent
    from roa_gym.search import ROAEstimate
    from roa_gym.tasks import load_task

    b = ctx.budget(name)
    rows: list[dict[str, Any]] = []
    missing: list[str] = []
    rollouts = grid_rollouts = 0
    figures: list[Path] = []
    ests: dict[tuple[str, str], Any] = {}
    loops: list[tuple[str, Any, Any, Any]] = []
    partial = ctx.partial(name)  # each finished estimate, so a killed run (hours for pixel agents) resumes
    done = {c.get("key"): c for c in _read_partial(partial)}
    resumed = 0
    try:
        for label, folder, task_name in cases:
            agent = _agent_path(folder)
            if agent is None:
                missing.append(f"{label}: no agent bundle agents/{folder}")
                continue
            kind = "pixels" if load_task(task_name).obs == "pixels" else "state"
            T = math.ceil(CARTPOLE_T_PHYSICS / max(1, int(load_task(task_name).action_repeat)))
            task, plan, loop, grad = _load(agent, task_name, horizon=T, delta=CARTPOLE_DELTA, grad="fd-forward",
                                           n_envs=ctx.n_envs, workers=ctx.workers if kind == "pixels" else 1)
            loops.append((label, task, plan, loop))
            sha = plan.info.sha256  # the loaded checkpoint's hash: a retrained agent's estimates are not reused
            loss_xe = None
            for cname, C in (("I", np.eye(task.spec.n)), ("task", task.spec.default_C())):
                key = json.dumps([folder, sha, task_name, cname, T, ctx.seed, b[kind]], sort_keys=True)
                if key in done:  # an interrupted run's estimate (its own wall time and rollouts kept)
                    est, loss_xe = ROAEstimate.from_dict(done[key]["estimate"]), float(done[key]["loss_at_xe"])
                    resumed += 1
                    ctx.log(f"  {label}, C = {cname}: resumed from {partial}: {est.summary()}")
                else:
                    if loss_xe is None:
                        xe = np.asarray(task.spec.xe, dtype=float)[None]
                        loss_xe = float(loop.simulate(xe, T, delta=CARTPOLE_DELTA).loss[0])
                        rollouts += 1
                    # this controller's C = I estimate and the state controller's in the same C warm-start it
                    warm = [e for (lab, cn), e in ests.items() if lab == label or cn == cname] or None
                    est = _estimate(loop, C=C, horizon=T, delta=CARTPOLE_DELTA, grad=grad, seed=ctx.seed,
                                    budget=b[kind], warm_start=warm)
                    ctx.log(f"  {label}, C = {cname}: {est.summary()}")
                    _append_partial(partial, {"key": key, "estimate": est.to_dict(), "loss_at_xe": loss_xe})
                ests[(label, cname)] = est
                rollouts += est.n_rollouts
                rows.append({"controller": label, "agent": folder, "task": task.name, "obs": kind,
                             "action_repeat": int(task.action_repeat), **_est_record(est), "metric": cname, "T": T,
                             "loss_at_xe": loss_xe, "budget": dict(b[kind])})
        r_all = [ests[(lab, "I")].radius for lab, *_ in loops]
        for label, task, plan, loop in loops if fig_names else []:
            kind = "pixels" if task.obs == "pixels" else "state"
            if kind not in fig_names:
                continue
            est = ests[(label, "I")]
            res = _odd(int(ctx.pixel_grid or b["grid_pixels"]) if kind == "pixels" else int(b["grid_state"]))
            n = task.spec.n
            ext = slice_extent(task.spec, task.spec.slice_axes, 2.5 * max(r_all + [1e-3]), np.eye(n), 2)
            t0 = time.perf_counter()
            grid = roa_slice_grid(loop, horizon=est.horizon, delta=est.delta, extent=ext, resolution=res,
                                  C=np.eye(n), p=2)
            grid_rollouts += grid.n_rollouts
            ctx.log(f"  {label}: grid {res}x{res} in {time.perf_counter() - t0:.0f} s")
            path = ctx.figure(fig_names[kind])
            plot_roa_slice(loop, est, path, grid=grid, n_traj=int(b["n_traj"]), seed=ctx.seed,
                           title=f"{plan.info.name} on {task.name}\nC = I, T = {est.horizon} agent steps "
                                 f"({CARTPOLE_T_PHYSICS} physics steps), delta = {CARTPOLE_DELTA:g}; cart at rest",
                           figsize=(7.6, 6.6))
            figures.append(path)
            for row in rows:
                if row["controller"] == label and row["metric"] == "I":
                    row["slice"] = {"resolution": res, "r_inscribed": grid.r_inscribed,
                                    "fail_fraction": float(grid.failed.mean())}
    finally:
        for _, _, plan, loop in loops:
            _close(loop, keep=plan.torch_loop)
    if resumed:
        ctx.log(f"  {name}: {resumed} of {len(ests)} estimates came from {partial} (an interrupted run)")
    return {"rows": rows, "missing": missing, "rollouts": rollouts, "grid_rollouts": grid_rollouts,
            "figures": figures, "flags": _flags_of(*ests.values()), "resumed": (resumed, len(ests))}


def _cartpole_row(ctx: Context, name: str, res: dict[str, Any], paper_kinds: dict[str, float]) -> dict[str, Any]:
    rows = res["rows"]
    parts = []
    for kind, paper_r in paper_kinds.items():
        mine = {r["metric"]: r for r in rows if r["obs"] == kind}
        if not mine:
            parts.append(f"{kind}: not run (no agent; paper {paper_r})")
            continue
        settle = mine["I"]["loss_at_xe"]
        parts.append(f"{kind}: r = {mine['I']['radius']:.3g} in C = I (paper {paper_r}), {mine['task']['radius']:.3g} "
                     f"in the task's C" + (f" (L_T(x_e) = {settle:.2g} of delta {CARTPOLE_DELTA:g}: not settled within "
                                           f"T)" if settle > 0.25 * CARTPOLE_DELTA else ""))
    ours = "; ".join(parts)
    if res["missing"]:
        ours += ". " + "; ".join(res["missing"])
    budgets = {r["obs"]: r["budget"] for r in rows}
    Ts = ", ".join(sorted({f"{r['obs']} T = {r['T']}" + (f" (action repeat {r['action_repeat']})"
                                                         if r["action_repeat"] > 1 else "") for r in rows}))
    details = _cartpole_table(rows)
    details += ["", "C = I: the radius in the state's own units (m, rad, m/s, rad/s together), as the paper's C = I; "
                    "the task's C scales the admissible box to the unit cube (radius = fraction of each half-range). "
                    f"T = {CARTPOLE_T_PHYSICS} physics steps (0.01 s each) is {CARTPOLE_T_PHYSICS} agent steps for "
                    "state and fewer where the task holds each action for several physics steps. L_T(x_e): the loss "
                    f"of the rollout from x_e itself (x0 fails above delta = {CARTPOLE_DELTA:g}); near delta, small "
                    "perturbations fail: the policy has not settled within T."]
    for r in rows:
        if "slice" in r:
            details.append(f"- slice of {r['controller']} (pole angle x angular velocity, cart at rest): grid "
                           f"{r['slice']['resolution']}^2, {r['slice']['fail_fraction']:.0%} fail, largest C = I disc "
                           f"on the slice r = {r['slice']['r_inscribed']:.3g}")
    flags = list(res["flags"])
    if ctx.quick:
        flags.append("quick: invariant-set search off")
    flags += [m.split(":")[0] + ": no agent" for m in res["missing"]]
    return {"paper": PAPER[name], "ours": ours,
            "settings": f"l2; C = I and the task's C; {Ts}; delta = {CARTPOLE_DELTA}; fd-forward; "
                        + "; ".join(f"{k} {_budget_text(v)}" for k, v in budgets.items())
                        + (f"; {res['resumed'][0]} of {res['resumed'][1]} estimates resumed from an interrupted run "
                           "(wall: this run's part; each estimate keeps its own)" if res["resumed"][0] else ""),
            "rollouts": res["rollouts"], "grid_rollouts": res["grid_rollouts"], "flags": flags,
            "figures": res["figures"], "details": details, "data": {"rows": rows, "missing": res["missing"]}}


def _cartpole_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| controller | task | C | T (agent steps) | L_T(x_e) | radius | [r_lo, r_hi] | counterexample x0* | check "
           "| rollouts | wall (s) | flags |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cx = "-" if r["counterexample"] is None else "(" + ", ".join(f"{v:.3g}" for v in r["counterexample"]) + ")"
        out.append(f"| {r['controller']} | {r['task']} | {r['metric']} | {r['T']} | {r['loss_at_xe']:.3g} | "
                   f"{r['radius']:.4g} | "
                   f"[{r['r_lo']:.4g}, {r['r_hi']:.4g}] | {cx} | {r['check']} | {r['n_rollouts']} | "
                   f"{r['wall_s']:.1f} | {', '.join(r['flags']) or '-'} |")
    return out


def exp_cartpole_balance(ctx: Context) -> dict[str, Any]:
    """Fig. 4: the shipped state and pixel cartpole agents on the paper's protocol, slices of both."""
    res = _cartpole(ctx, "cartpole-balance",
                    [("state SAC", "sac-cartpole-balance-state", "cartpole-balance-state"),
                     ("pixel student", "distill-cartpole-balance-pixels", "cartpole-balance-pixels")],
                    fig_names={"state": "fig4-left-cartpole-state.png", "pixels": "fig4-right-cartpole-pixels.png"})
    return _cartpole_row(ctx, "cartpole-balance", res, {"state": 0.181, "pixels": 0.283})


def exp_cartpole_double(ctx: Context) -> dict[str, Any]:
    """The cartpole with two poles: the shipped state agent (and a pixel agent, once one is shipped)."""
    res = _cartpole(ctx, "cartpole-double",
                    [("state SAC", "sac-cartpole-double-state", "cartpole-double-state"),
                     ("pixel agent", "distill-cartpole-double-pixels", "cartpole-double-pixels")])
    return _cartpole_row(ctx, "cartpole-double", res, {"state": 0.034, "pixels": 0.077})


# ---- the cubic system -------------------------------------------------------------------------------------
def _cubic_case(n: int, mode: str, seed: int) -> dict[str, Any]:
    """One estimate of a random n-D cubic system (seeded M), timed by wall clock and by this process's CPU."""
    import torch

    from roa_gym.search import estimate_roa
    from roa_gym.systems import CubicSystem

    t0 = time.perf_counter()
    sysm = CubicSystem.random(n, seed=seed)
    r_star = float(sysm.r_star)
    make_s = time.perf_counter() - t0
    large = n >= 500
    loop = sysm.closed_loop(dtype=torch.float32 if large else torch.float64)
    budget = CUBIC_LARGE if large else {}
    w0, c0 = time.perf_counter(), time.process_time()
    est = estimate_roa(loop, grad=mode, seed=seed, n_check=0, horizon=CUBIC_T, delta=CUBIC_DELTA, **budget)
    return {"n": n, "mode": mode, "seed": seed, "r_hat": float(est.radius), "r_star": r_star,
            "ratio": float(est.radius) / r_star, "wall_s": time.perf_counter() - w0,
            "cpu_s": time.process_time() - c0, "rollouts": int(est.n_rollouts), "make_M_s": make_s,
            "dtype": "float32" if large else "float64", "threads": torch.get_num_threads(),
            "budget": dict(budget) or "estimator defaults", "flags": list(est.flags)}


def _cubic_summary(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for key in sorted({(c["n"], c["mode"]) for c in cases}):
        cs = [c for c in cases if (c["n"], c["mode"]) == key]
        ratios = np.array([c["ratio"] for c in cs])
        out.append({"n": key[0], "mode": key[1], "M": len(cs), "ratio_mean": float(ratios.mean()),
                    "ratio_std": float(ratios.std()), "max_abs_err": float(np.max(np.abs(ratios - 1))),
                    "wall_median_s": float(np.median([c["wall_s"] for c in cs])),
                    "cpu_median_s": float(np.median([c["cpu_s"] for c in cs])),
                    "rollouts_median": int(np.median([c["rollouts"] for c in cs])), "dtype": cs[0]["dtype"]})
    return out


def _md_table(columns: Sequence[str], rows: Any) -> list[str]:
    """A markdown table's lines: the header, the rule, one line per row (cells already text or numbers)."""
    return (["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _cubic_table(summary: list[dict[str, Any]]) -> list[str]:
    return _md_table(
        ("n", "gradient", "dtype", "M", "r_hat / r* (mean +/- std)", "max abs err", "CPU per estimate (s, median)",
         "wall per estimate (s, median)", "rollouts (median)"),
        [(s["n"], s["mode"], s["dtype"], s["M"], f"{s['ratio_mean']:.4f} +/- {s['ratio_std']:.4f}",
          f"{s['max_abs_err']:.4f}", f"{s['cpu_median_s']:.2f}", f"{s['wall_median_s']:.2f}", s["rollouts_median"])
         for s in summary])


def exp_cubic(ctx: Context) -> dict[str, Any]:
    """Fig. 5: r_hat / r* (mean +/- std over M random M per n) and the cost per estimate, both gradient modes."""
    b = ctx.budget("cubic")
    partial = ctx.partial("cubic")
    done = {(c["n"], c["mode"], c["seed"]): c for c in _read_partial(partial)}
    cases, resumed = [], 0
    for n in b["ns"]:
        for mode in b["modes"]:
            for seed in range(int(b["M"])):
                key = (n, mode, ctx.seed + seed)
                if key in done:  # an interrupted run's case: reuse it (its own times are kept)
                    cases.append(done[key])
                    resumed += 1
                    continue
                c = _cubic_case(n, mode, ctx.seed + seed)
                ctx.log(f"  n={n} {mode} seed={c['seed']}: r/r* = {c['ratio']:.4f}, {c['rollouts']} rollouts, "
                        f"{c['wall_s']:.1f} s wall, {c['cpu_s']:.1f} s CPU")
                _append_partial(partial, c)
                cases.append(c)
    if resumed:
        ctx.log(f"  cubic: {resumed} of {len(cases)} cases came from {partial} (an interrupted run)")
    summary = _cubic_summary(cases)
    fd = [s for s in summary if s["mode"] == "fd-forward"]
    lo, hi = min(s["ratio_mean"] for s in fd), max(s["ratio_mean"] for s in fd)
    big = max(fd, key=lambda s: s["n"])
    ours = (f"fd-forward: mean r_hat / r* {lo:.4f} ... {hi:.4f} over n = {', '.join(str(s['n']) for s in fd)} "
            f"(max abs(r_hat / r* - 1) {max(s['max_abs_err'] for s in fd):.4f}); n = {big['n']}: "
            f"{big['cpu_median_s']:.3g} s CPU per estimate (fd-forward)")
    ad = {s["n"]: s for s in summary if s["mode"] == "autodiff"}
    if big["n"] in ad:
        ours += f", {ad[big['n']]['cpu_median_s']:.3g} s (autodiff)"
    rollouts = sum(c["rollouts"] for c in cases)
    return {"paper": PAPER["cubic"], "ours": ours,
            "settings": f"x' = (1 - x^T M x)(-x), RK4 dt = 0.1; M = Q diag(U[0.5, 2]) Q^T, {b['M']} seeded M per n; "
                        f"T = {CUBIC_T}; delta = {CUBIC_DELTA:g}; l2; C = I; {', '.join(b['modes'])}; no sampling "
                        f"check; n >= 500: float32, {_budget_text(CUBIC_LARGE)}"
                        + (f"; {resumed} of {len(cases)} cases resumed from an interrupted run (wall and CPU: this "
                           f"run's part only; each case keeps its own times)" if resumed else ""),
            "rollouts": rollouts, "flags": _uniq(f for c in cases for f in c["flags"]), "figures": [],
            "details": _cubic_table(summary) + ["", "r* = lambda_max(M)^(-1/2), the largest l2 ball inside the true "
                                                    "ROA {x^T M x < 1}. CPU: this process's CPU time "
                                                    "(time.process_time), without making M."],
            "data": {"cases": cases, "summary": summary}}


def _read_partial(path: Path) -> list[dict[str, Any]]:
    """The cases an interrupted run wrote (one JSON object a line); a torn last line is skipped."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def _append_partial(path: Path, case: dict[str, Any]) -> None:
    """Add one case as a line (fsynced); after a torn last line, start a new line so this one stays whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torn = False
    if path.is_file() and path.stat().st_size > 0:
        with open(path, "rb") as f:  # the last byte only: appends stay O(1) as the file grows
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        f.write(("\n" if torn else "") + json.dumps(case, default=_json_default) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _uniq(items: Any) -> list[str]:
    out: list[str] = []
    for f in items:
        if f not in out:
            out.append(f)
    return out


def exp_cubic_10000(ctx: Context) -> dict[str, Any]:
    """One autodiff estimate at n = 10,000 (float32, warm starts only; about 30 minutes on 2 cores)."""
    n = int(ctx.budget("cubic-10000")["n"])
    c = _cubic_case(n, "autodiff", ctx.seed)
    ctx.log(f"  n={n} autodiff: r/r* = {c['ratio']:.4f}, {c['rollouts']} rollouts, {c['wall_s']:.1f} s")
    flags = list(c["flags"])
    if ctx.quick and n != 10000:
        flags.append(f"quick: n = {n} stands in for 10,000")
    return {"paper": PAPER["cubic-10000"],
            "ours": f"n = {n}: r_hat / r* = {c['ratio']:.4f} in {c['cpu_s']:.3g} s CPU ({c['wall_s']:.3g} s wall; "
                    f"making M: {c['make_M_s']:.3g} s more)",
            "settings": f"as cubic; one M (seed {ctx.seed}); autodiff; float32; {_budget_text(CUBIC_LARGE)}; "
                        f"{c['threads']} torch thread(s)",
            "rollouts": c["rollouts"], "flags": flags, "figures": [],
            "details": _cubic_table(_cubic_summary([c])), "data": {"cases": [c], "summary": _cubic_summary([c])}}


def plot_cubic(rows: dict[str, dict[str, Any]], path: Path) -> Path:
    """Fig. 5: r_hat / r* (mean +/- std) against n, and CPU time per estimate against n (log-log) with the
    paper's ~4 h at n = 1000 marked; from the cubic and cubic-10000 rows."""
    plt = _plt()
    cases = [c for name in ("cubic", "cubic-10000") if name in rows for c in rows[name]["data"]["cases"]]
    summary = _cubic_summary(cases)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 4.4), dpi=100, layout="constrained")
    style = {"fd-forward": ("#c0392b", "o", "fd-forward (the paper's)", 0.95),
             "autodiff": ("#1f3f99", "s", "autodiff", 1.05)}
    for mode, (color, marker, label, dodge) in style.items():
        s = [x for x in summary if x["mode"] == mode]
        if not s:
            continue
        n = np.array([x["n"] for x in s], float) * dodge  # side by side, not on top of each other
        a1.errorbar(n, [x["ratio_mean"] for x in s], yerr=[x["ratio_std"] for x in s], color=color, marker=marker,
                    ms=5, capsize=3, lw=1.2, label=label + " (mean +/- std over M)")
        a2.plot(n, [x["cpu_median_s"] for x in s], color=color, marker=marker, ms=5, lw=1.2,
                label=label + ", median per estimate")
    a1.axhline(1.0, color="k", lw=0.8, ls=":")
    a1.set_xscale("log")
    a1.set_xlabel("state dimension n")
    a1.set_ylabel("r_hat / r*")
    a1.set_title("accuracy: r_hat / r*", fontsize=10)
    a2.plot([1000], [PAPER_CUBIC_1000_S], marker="*", ms=16, color="#e69f00", ls="none", mec="k",
            label="paper: about 4 h on a laptop at n = 1000")
    a2.annotate("paper: ~4 h, n = 1000", (1000, PAPER_CUBIC_1000_S), xytext=(0, -11), textcoords="offset points",
                 ha="center", va="top", fontsize=8)  # below the star: clear of the y label at any x range
    a2.set_xscale("log")
    a2.set_yscale("log")
    lo_y = min([x["cpu_median_s"] for x in summary] + [PAPER_CUBIC_1000_S])
    a2.set_ylim(lo_y / 3, PAPER_CUBIC_1000_S * 4)
    a2.set_xlabel("state dimension n")
    a2.set_ylabel("CPU time per estimate [s]")
    a2.set_title("cost per estimate (CPU, this machine)", fontsize=10)
    ns = [x["n"] for x in summary] + [1000]
    for ax in (a1, a2):
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(min(ns) / 1.6, max(ns) * 1.6)
    handles, labels = [], []
    for ax in (a1, a2):
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"Cubic system x' = (1 - x^T M x)(-x): T = {CUBIC_T}, delta = {CUBIC_DELTA:g}, l2, C = I",
                 fontsize=10)
    return _save(fig, path)


# ---- convergence ------------------------------------------------------------------------------------------
def exp_convergence(ctx: Context) -> dict[str, Any]:
    """Appendix B: best loss against attack iteration, boundary update vs PGD, at several T (Yin, r = 1.2)."""
    from roa_gym.plots import convergence_curves

    b = ctx.budget("convergence")
    data = convergence_curves("yin", horizons=tuple(b["horizons"]), steps=int(b["steps"]), seed=ctx.seed)
    path = plot_convergence_panels(data, ctx.figure("appendix-b-convergence-yin.png"))
    hits: dict[str, dict[int, int | None]] = {"boundary": {}, "pgd": {}}
    for (update, T), c in data["curves"].items():
        hits[update][T] = next((i for i, v in enumerate(c) if v > data["delta"]), None)

    def text(update: str) -> str:
        return ", ".join(f"T={T}: {'-' if hits[update][T] is None else hits[update][T]}"
                         for T in sorted(hits[update]))

    ours = (f"iteration at which the best loss first exceeds delta: boundary {text('boundary')}; pgd {text('pgd')} "
            "(our pgd step is normalised, alpha r g / norm(g): see the details)")
    rollouts = sum(len(c) for c in data["curves"].values())
    details = ["| update | T | loss at start | loss at the end | first iteration above delta |",
               "|---|---|---|---|---|"]
    for (update, T), c in sorted(data["curves"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
        details.append(f"| {update} | {T} | {c[0]:.3g} | {c[-1]:.3g} | "
                       f"{'-' if hits[update][T] is None else hits[update][T]} |")
    details += ["", "The paper's y-axis is the distance from the current guess to the nearest failing start; ours is "
                    f"the loss L_T (the failing set's boundary is L_T = delta). r = {data['r']:g} (just outside the "
                    "l2 radius 1.16 at T = 500), one random start plus the same start for both updates, autodiff.",
                "", "Our PGD update is `Proj(z + alpha r g / ||g||_2)` (a normalised step; the README's design notes): "
                    "the raw gradient of L_T shrinks by orders of magnitude as T grows, and the paper's PGD, which "
                    "steps along it, slows down with T for that reason. With the normalised step the iteration count "
                    "depends on T far less; the boundary update needs one step at every T, as in the paper."]
    return {"paper": PAPER["convergence"], "ours": ours,
            "settings": f"Yin pendulum; l2; r = {data['r']:g}; T in {list(b['horizons'])}; {b['steps']} iterations; "
                        f"pgd alpha 0.1; autodiff",
            "rollouts": rollouts, "flags": [], "figures": [path], "details": details,
            "data": {"r": data["r"], "delta": data["delta"],
                     "curves": {f"{u}, T={T}": [float(v) for v in c] for (u, T), c in data["curves"].items()},
                     "first_above_delta": {u: {str(T): h for T, h in d.items()} for u, d in hits.items()}}}


def plot_convergence_panels(data: dict[str, Any], path: Path) -> Path:
    """Appendix B's layout: the boundary update (left) and PGD (right) at each T, the same y-axis."""
    plt = _plt()
    Ts = sorted({T for _, T in data["curves"]})
    cmap = plt.get_cmap("viridis")
    colors = {T: cmap(i / max(1, len(Ts) - 1) * 0.8) for i, T in enumerate(Ts)}
    fig, axs = plt.subplots(1, 2, figsize=(11.5, 4.2), dpi=100, sharey=True, layout="constrained")
    for ax, update, title in ((axs[0], "boundary", "boundary (closed-form) update"), (axs[1], "pgd", "PGD update")):
        for T in Ts:
            c = data["curves"].get((update, T))
            if c is None:
                continue
            ax.plot(np.arange(len(c)), np.maximum(c, 1e-12), color=colors[T], marker="o", ms=2.5, lw=1.4,
                    label=f"T = {T}")
        ax.axhline(data["delta"], color="k", lw=0.9, ls=":", label=f"delta = {data['delta']:g} (fails above)")
        ax.set_yscale("log")
        ax.set_xlabel("attack iteration")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axs[0].set_ylabel("best loss L_T over the starts")
    handles, labels = axs[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8, frameon=False)
    fig.suptitle(f"Yin pendulum, l2 sphere r = {data['r']:g}: the same random start for both updates", fontsize=10)
    return _save(fig, path)


RUNNERS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "yin-l2": exp_yin_l2, "yin-scaled": exp_yin_scaled, "pendulum-pixels": exp_pendulum_pixels,
    "cartpole-balance": exp_cartpole_balance, "cartpole-double": exp_cartpole_double, "cubic": exp_cubic,
    "cubic-10000": exp_cubic_10000, "convergence": exp_convergence}


# ---- the run and the report -------------------------------------------------------------------------------
def machine_meta() -> dict[str, Any]:
    """When and where the run happened (the fields of evaluations/benchmarks/_results.py's machine_meta), with
    the package versions, torch threads and the checkout's commit."""
    from roa_gym.scorecard import package_versions

    meta: dict[str, Any] = {"created_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.platform(),
                            "cpus": os.cpu_count(), "python": platform.python_version(),
                            "load_avg_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
                            "versions": package_versions()}
    try:
        import torch

        meta["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        pass
    meta.update(_git_state())
    return meta


def _git_state() -> dict[str, Any]:
    root = _checkout()
    if root is None:
        return {"commit": None, "uncommitted": []}
    try:
        def git(*a: str) -> str:
            return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True, check=True,
                                  timeout=20).stdout

        return {"commit": git("rev-parse", "--short", "HEAD").strip(),
                "uncommitted": [ln[3:] for ln in git("status", "--porcelain", "--", "roa_gym").splitlines() if ln]}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "uncommitted": []}


def default_root(quick: bool) -> Path:
    """Where the results go without ``out``: the checkout's ``evaluations/`` (full), ``roa-gym-out/reproduce-quick``
    (quick, so a smoke run never lands beside the real table) or ``roa-gym-out/reproduce`` (no checkout)."""
    root = _checkout()
    if quick:
        return Path("roa-gym-out") / "reproduce-quick"
    return root / "evaluations" if root is not None else Path("roa-gym-out") / "reproduce"


def select(only: Sequence[str] | None = None, skip: Sequence[str] | None = None) -> list[str]:
    """The experiments to run, in :data:`EXPERIMENTS` order."""
    for what, names in (("--only", only), ("--skip", skip)):
        bad = [n for n in names or () if n not in EXPERIMENTS]
        if bad:
            raise ReproduceError(f"expected {what} names among {', '.join(EXPERIMENTS)}, actual value: "
                                 f"{', '.join(map(repr, bad))}; see roa-gym reproduce --help")
    chosen = [n for n in EXPERIMENTS if (not only or n in only) and n not in (skip or ())]
    if not chosen:
        raise ReproduceError("expected at least one experiment to run, actual value: none left after --only/--skip; "
                             "drop a --skip name")
    return chosen


def run_reproduction(*, quick: bool = False, only: Sequence[str] | None = None, skip: Sequence[str] | None = None,
                     out: str | os.PathLike | None = None, seed: int = 0, n_envs: int = 16, workers: int = 1,
                     pixel_grid: int | None = None, command: str | None = None,
                     log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the experiments and write ``results/paper.{md,json}`` and ``figures/paper/*.png`` under ``out``.

    Args:
        quick: small budgets (a smoke run; see :data:`BUDGETS`).
        only, skip: experiment names (:data:`EXPERIMENTS`).
        out: the output folder (default :func:`default_root`).
        seed: seeds every estimate (cubic: the first M's seed).
        n_envs, workers: env copies in lockstep and rollout worker processes for the black-box loops (workers:
            pixel tasks only).
        pixel_grid: grid points per axis of the pixel slices (default per budget).
        command: the command line recorded in the report (default: rebuilt from the arguments).
        log: progress lines (default: none).

    Returns:
        The report's JSON payload (``meta``, ``rows`` by experiment name).
    """
    names = select(only, skip)
    mode = "quick" if quick else "full"
    root = Path(out) if out is not None else default_root(quick)
    ctx = Context(mode=mode, root=root, seed=int(seed), n_envs=int(n_envs), workers=int(workers),
                  pixel_grid=pixel_grid, log=log or (lambda m: None))
    ctx.results.mkdir(parents=True, exist_ok=True)
    json_path = ctx.results / "paper.json"
    old_rows: dict[str, Any] = {}
    runs: list[dict[str, Any]] = []
    old = _read_paper(json_path)
    if old.get("mode") == mode:
        old_rows, runs = _kept(old, names)
    elif old:
        ctx.log(f"roa-gym reproduce: {json_path} holds a {old.get('mode')} run; this {mode} run replaces it")
    if command is None:
        command = "roa-gym reproduce" + (" --quick" if quick else "") + (
            f" --only {' '.join(names)}" if only else "") + (f" --skip {' '.join(skip)}" if skip else "") + (
            f" --out {out}" if out is not None else "")
    meta = machine_meta()
    # created_at is to the second, and two runs may start within one (the rows name their run by this id)
    run_id = f"{meta['created_at']} {uuid.uuid4().hex[:8]}"
    meta.update({"id": run_id, "command": command, "mode": mode, "experiments": names, "seed": ctx.seed,
                 "n_envs": ctx.n_envs, "workers": ctx.workers})
    rows = dict(old_rows)
    t_all = time.perf_counter()
    for name in names:
        ctx.log(f"roa-gym reproduce: {name} ({mode}) ...")
        w0, c0 = time.perf_counter(), _cpu_time()
        row = RUNNERS[name](ctx)
        row.update({"name": name, "title": TITLES[name], "mode": mode, "run": run_id,
                    "ran_at": time.strftime("%Y-%m-%d %H:%M:%S"), "wall_s": time.perf_counter() - w0,
                    "cpu_s": _cpu_time() - c0, "budget": BUDGETS[name][mode],
                    "figures": [ctx.rel(Path(p)) for p in row.get("figures", [])]})
        ctx.log(f"roa-gym reproduce: {name} done in {row['wall_s']:.1f} s")
        rows[name] = row
        if name in ("cubic", "cubic-10000"):
            fig = plot_cubic(rows, ctx.figure("fig5-cubic.png"))
            for k in ("cubic", "cubic-10000"):
                if k in rows and ctx.rel(fig) not in rows[k]["figures"]:
                    rows[k]["figures"] = list(rows[k]["figures"]) + [ctx.rel(fig)]
        _write(ctx, meta, runs, rows, partial=True)
        ctx.partial(name).unlink(missing_ok=True)  # the written row holds the cases now: a later run starts afresh
    meta["wall_s"] = time.perf_counter() - t_all
    meta["load_avg_end"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    return _write(ctx, meta, runs, rows, partial=False)


def _read_paper(path: Path) -> dict[str, Any]:
    """paper.json's payload, or {} where there is none or it cannot be read."""
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def _kept(old: dict[str, Any], names: Sequence[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """What a run of ``names`` at ``old``'s budget keeps of it: the other experiments' rows, and the records of
    the runs that made them."""
    rows = {k: v for k, v in old.get("rows", {}).items() if k in EXPERIMENTS and k not in names}
    runs = [r for r in old.get("runs", []) if any(v.get("run") == r.get("id") for v in rows.values())]
    return rows, runs


def _write(ctx: Context, meta: dict[str, Any], runs: list[dict[str, Any]], rows: dict[str, Any], *,
           partial: bool) -> dict[str, Any]:
    """Write paper.json and paper.md (after every experiment, so a long run leaves what it finished).

    Under a lock (``paper.json.lock``), the rows of the experiments this run does not redo are read again from
    disk, not kept from this run's start: two ``--only`` runs into one folder at once (two terminals, hours each)
    then both keep their rows, whichever writes last. ``rows`` is updated in place with what was read."""
    from filelock import FileLock

    path = ctx.results / "paper.json"
    with FileLock(str(path) + ".lock"):
        disk = _read_paper(path)
        known = {r.get("id"): r for r in runs}
        if disk.get("mode") == ctx.mode:
            kept_rows, kept_runs = _kept(disk, meta["experiments"])
            rows.update(kept_rows)
            known.update({r.get("id"): r for r in kept_runs})  # another run's own record is the newer
        ordered = {k: rows[k] for k in EXPERIMENTS if k in rows}
        used = {v.get("run") for v in ordered.values()}
        this = {**meta, "finished": not partial}
        all_runs = [r for i, r in known.items() if i != meta["id"] and i in used] + [this]
        payload = {"mode": ctx.mode, "runs": all_runs, "columns": list(COLUMNS), "rows": ordered}
        tmp = ctx.results / ".paper.json.tmp"
        tmp.write_text(json.dumps(payload, indent=2, default=_json_default) + "\n")
        os.replace(tmp, path)
        tmp = ctx.results / ".paper.md.tmp"
        tmp.write_text(to_markdown(payload))
        os.replace(tmp, ctx.results / "paper.md")
    return payload


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def _cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def table_rows(payload: dict[str, Any]) -> list[dict[str, str]]:
    """The main table: one row per experiment, :data:`COLUMNS`."""
    out = []
    for name, r in payload["rows"].items():
        rollouts = f"{r['rollouts']:,}" + (f" + {r['grid_rollouts']:,} grid" if r.get("grid_rollouts") else "")
        out.append({"experiment": f"**{name}**: {r['title']}",
                    "paper": f"{r['paper']['claim']} ({r['paper']['source']})",
                    "ours": r["ours"], "settings": r["settings"], "rollouts": rollouts,
                    "wall (s)": f"{r['wall_s']:.1f} (CPU {r['cpu_s']:.1f})",
                    "flags": ", ".join(r["flags"]) or "-"})
    return out


def to_markdown(payload: dict[str, Any]) -> str:
    """paper.md: the header (when, where, which budget, how to regenerate), the table, details and figures."""
    runs = payload["runs"]
    mode = payload["mode"]
    lines = [f"# Havens et al. (2022) reproduced with roa_gym ({mode} budget)", ""]
    if mode == "quick":
        lines += ["**Quick budget**: every experiment at a small budget (pixel experiments tiny, the pixel pendulum at "
                  "a shorter horizon), to check that the command runs end to end. These are not the paper's "
                  "protocol's numbers; `roa-gym reproduce` (no `--quick`) makes those.", ""]
    lines += [f"Paper: {PAPER_REF}, \"Revisiting PGD Attacks for Stability Analysis of Large-Scale Nonlinear Systems "
              "and Perception-Based Control\". Every number in the \"ours\" column was made by the run(s) below; the "
              "paper's column quotes its text (where the paper gives a figure only, it says so).", ""]
    for r in runs:
        exps = ", ".join(r.get("experiments", []))
        state = "" if r.get("finished", True) else " (unfinished: the rows written so far)"
        commit = r.get("commit") or "?"
        dirty = f" (uncommitted changes in {', '.join(r['uncommitted'])})" if r.get("uncommitted") else ""
        v = r.get("versions", {})
        vers = ", ".join(f"{k} {v[k]}" for k in ("torch", "gymnasium", "mujoco", "stable_baselines3") if k in v)
        wall = f"; {r['wall_s'] / 60:.1f} min in all" if r.get("wall_s") is not None else ""
        lines.append(f"- Run {r['created_at']}{state}: `{r['command']}` ({exps}); {r['machine']}, {r['cpus']} CPUs, "
                     f"Python {r['python']}, torch threads {r.get('torch_threads', '?')}, load average "
                     f"{r.get('load_avg_start')} at the start" + (f", {r['load_avg_end']} at the end"
                                                                  if r.get("load_avg_end") is not None else "")
                     + f"{wall}; roa_gym at commit {commit}{dirty}; {vers}; seed {r.get('seed', 0)}, "
                       f"{r.get('n_envs')} env copies, {r.get('workers')} worker(s).")
    lines += ["", "Regenerate: `roa-gym reproduce" + (" --quick" if mode == "quick" else "") + "` (all experiments; "
              "`--only NAME ...` for some; `make reproduce` runs the full one). Budgets per experiment: "
              "`roa_gym.reproduce.BUDGETS`.", ""]
    rows = table_rows(payload)
    lines += ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r[c]) for c in COLUMNS) + " |")
    lines += ["", "Radius: the largest r with no failing x0 found in {x : ||C (x - x_e)||_p <= r}: an estimate, not a "
                  "certificate. Rollouts: the estimates' T-step rollouts (sampling checks included; invariant-set "
                  "searches apart), plus the grid truths'. Wall: this experiment's wall time (CPU: this process's). "
                  "Flags: the estimates' reliability flags (README) and where this run departs from the paper.", ""]
    for name, r in payload["rows"].items():
        lines += [f"## {name}: {r['title']}", "",
                  f"Ran {r['ran_at']} ({r['mode']} budget: `{json.dumps(r['budget'], default=str)}`), "
                  f"{r['wall_s']:.1f} s wall.", ""]
        lines += list(r.get("details", []))
        for f in r.get("figures", []):
            lines += ["", f"![{name}]({f})"]
        lines.append("")
    return "\n".join(lines) + "\n"


__all__ = ["EXPERIMENTS", "PAPER", "BUDGETS", "COLUMNS", "run_reproduction", "select", "default_root", "table_rows",
           "to_markdown", "plot_cubic", "machine_meta", "ReproduceError"]
