"""pendulum-pixels (Fig. 3 right): the shipped pixel pendulum agents beside their state teacher and the Yin
controller, estimates and grid truths on one grid."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.plots import SliceGrid, _save, add_truth_outlines, plot_roa_slice, roa_slice_grid, truth_component
from roa_gym.reproduce.common import (
    ReproduceError,
    _agent_path,
    _budget_text,
    _cell_area,
    _close,
    _estimate,
    _flags_of,
    _load,
    _md_table,
    _odd,
    _quick_note,
)
from roa_gym.reproduce.paper import PAPER, YIN_DELTA, YIN_T, YIN_VIEW
from roa_gym.reproduce.store import _append_partial, _read_partial
from roa_gym.search import ROAEstimate
from roa_gym.systems import yin_pendulum_loop

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context

STUDENT, TEACHER, DRQ = "distill-pendulum-yin-pixels", "sac-pendulum-yin-state", "sac-drq-pendulum-yin-pixels"


def _state_controllers(ctx: Context, run: dict[str, Any], teacher: Path | None) -> list[tuple[str, Any, Any]]:
    """The state controllers' estimates and grids (autodiff, cheap: they warm-start the pixel estimates)."""
    b, T = run["budget"], run["T"]
    state = [("Yin NN controller (state)", None, yin_pendulum_loop())]
    if teacher is not None:
        _, _, tloop, _ = _load(teacher, "pendulum-yin-state", horizon=T, delta=YIN_DELTA, n_envs=ctx.n_envs,
                               workers=1)
        state.append(("SAC teacher (state), agents/sac-pendulum-yin-state", teacher, tloop))
    for label, _, loop in state:
        est = _estimate(loop, C=np.eye(2), horizon=T, delta=YIN_DELTA, grad="autodiff", seed=ctx.seed,
                        budget=b["state_estimate"])
        run["ests"][label] = est
        run["grids"][label] = roa_slice_grid(loop, horizon=T, delta=YIN_DELTA, extent=run["ext"], resolution=run["res"],
                                             C=np.eye(2))
        run["rollouts"] += est.n_rollouts
        run["grid_rollouts"] += run["grids"][label].n_rollouts
        ctx.log(f"  {label}: {est.summary()}")
    return state


def _pixel_estimate(ctx: Context, run: dict[str, Any], label: str, loop: Any, grad: str, est_key: str,
                    warm: list[Any]) -> Any:
    """A pixel agent's estimate: kept from an interrupted run (``partial/``), else made and kept."""
    if est_key in run["done"]:
        est = ROAEstimate.from_dict(run["done"][est_key]["estimate"])
        run["resumed"] += 1
        ctx.log(f"  {label}: resumed from {run['partial']}: {est.summary()}")
        return est
    est = _estimate(loop, C=np.eye(2), horizon=run["T"], delta=YIN_DELTA, grad=grad, seed=ctx.seed,
                    budget=run["budget"]["estimate"], warm_start=warm)
    ctx.log(f"  {label}: {est.summary()}")
    _append_partial(run["partial"], {"key": est_key, "estimate": est.to_dict()})
    return est


def _pixel_grid(ctx: Context, run: dict[str, Any], label: str, loop: Any, grid_key: str, t0: float) -> SliceGrid:
    """A pixel agent's grid truth: kept from an interrupted run, else rolled out and kept."""
    res = run["res"]
    if grid_key in run["done"]:
        run["resumed"] += 1
        ctx.log(f"  {label}: grid {res}x{res} resumed from {run['partial']}")
        return SliceGrid.from_dict(run["done"][grid_key]["grid"])
    grid = roa_slice_grid(loop, horizon=run["T"], delta=YIN_DELTA, extent=run["ext"], resolution=res, C=np.eye(2))
    ctx.log(f"  {label}: grid {res}x{res} in {time.perf_counter() - t0:.0f} s (with the estimate)")
    _append_partial(run["partial"], {"key": grid_key, "grid": grid.to_dict()})
    return grid


def _pixel_agent(ctx: Context, run: dict[str, Any], label: str, agent: Path, state: list[Any], name: str) -> Path:
    """One pixel agent: its estimate (warm-started by the teacher's, else Yin's), its grid and its figure, each
    estimate and grid kept as it finishes (keyed by the checkpoint's sha256 and all the result depends on)."""
    b, T = run["budget"], run["T"]
    task, plan, loop, grad = _load(agent, "pendulum-yin-pixels", horizon=T, delta=YIN_DELTA, n_envs=ctx.n_envs,
                                   workers=ctx.workers)
    try:
        t0 = time.perf_counter()
        key = [agent.name, plan.info.sha256, T, ctx.seed, b["estimate"], b["state_estimate"]]
        est_key, grid_key = json.dumps(key + ["estimate"]), json.dumps(key + ["grid", run["res"], run["ext"]])
        warm = [run["ests"][lab] for lab, *_ in state[1:]] or list(run["ests"].values())
        est = _pixel_estimate(ctx, run, label, loop, grad, est_key, warm)
        grid = _pixel_grid(ctx, run, label, loop, grid_key, t0)
        run["ests"][label], run["grids"][label] = est, grid
        run["rollouts"] += est.n_rollouts
        run["grid_rollouts"] += grid.n_rollouts
        note = _quick_note(ctx, grid)
        fig, _ = plot_roa_slice(loop, est, None, grid=grid, n_traj=int(b["n_traj"]), seed=ctx.seed,
                                title=f"{plan.info.name} on {task.name}\nfd-forward through 84x84 frames, T = {T}, "
                                      f"delta = {YIN_DELTA:g}" + (f"; {note}" if note else ""), figsize=(7.6, 6.9))
        add_truth_outlines(fig, [(lab, run["grids"][lab]) for lab, *_ in state])
        return _save(fig, ctx.figure(name))
    finally:
        _close(loop)


def _rows(run: dict[str, Any], pix: str) -> list[dict[str, Any]]:
    """One row per controller: its estimate, its true ROA's area on the grid and its IoU with the student's."""
    ests, grids = run["ests"], run["grids"]
    truth = {k: truth_component(g, np.zeros(2)) for k, g in grids.items()}
    rows = []
    for label in ests:
        inter = float((truth[label] & truth[pix]).sum())
        union = float((truth[label] | truth[pix]).sum())
        rows.append({"agent": label, "radius": ests[label].radius, "r_lo": ests[label].r_lo,
                     "r_hi": ests[label].r_hi, "grad": ests[label].grad, "rollouts": ests[label].n_rollouts,
                     "truth_area": float(truth[label].sum()) * _cell_area(grids[label]),
                     "iou_with_pixel_student": inter / union if union else math.nan,
                     "flags": list(ests[label].flags), "check": f"{ests[label].check_failures}/{ests[label].check_n}"})
    return rows


def _ours(rows: list[dict[str, Any]], state: list[Any], pixel_agents: list[Any], drq: Path | None) -> str:
    r = {row["agent"]: row for row in rows}
    pix = pixel_agents[0][0]
    return (f"pixel student r = {r[pix]['radius']:.3g} vs Yin controller {r[state[0][0]]['radius']:.3g}"
            + (f" and its state teacher {r[state[1][0]]['radius']:.3g}" if len(state) > 1 else "")
            + "; true ROA on the grid overlaps the Yin controller's by IoU "
            + f"{r[state[0][0]]['iou_with_pixel_student']:.2f}"
            + (f", the teacher's by {r[state[1][0]]['iou_with_pixel_student']:.2f}" if len(state) > 1 else "")
            + (f"; SAC from pixels (reinforcement learning, an asymmetric state critic in training) r = "
               f"{r[pixel_agents[1][0]]['radius']:.3g}, IoU with "
               f"the student's {r[pixel_agents[1][0]]['iou_with_pixel_student']:.2f}" if drq is not None else
               ". No SAC-DrQ checkpoint exists yet (agents/sac-drq-pendulum-yin-pixels holds learning curves only): "
               "the pixel agent is distilled (DAgger) from the state SAC teacher"))


def _details(rows: list[dict[str, Any]], res: int, T: int) -> list[str]:
    details = _md_table(
        ("controller", "grad", "radius", "[r_lo, r_hi]", "check", "true ROA area on the grid (rad^2/s)",
         "IoU of true ROA with the pixel student's", "rollouts", "flags"),
        [(row["agent"], row["grad"], f"{row['radius']:.4g}", f"[{row['r_lo']:.4g}, {row['r_hi']:.4g}]", row["check"],
          f"{row['truth_area']:.3g}", f"{row['iou_with_pixel_student']:.3f}", row["rollouts"],
          ", ".join(row["flags"]) or "-") for row in rows])
    return details + ["", f"Grid truths: {res}x{res} states on [-pi, pi] x [-4, 4] for every controller (the same "
                          f"grid), T = {T}, delta = {YIN_DELTA}; IoU = |A and B| / |A or B| of the cells connected to "
                          "x_e."]


def exp_pendulum_pixels(ctx: Context) -> dict[str, Any]:
    """Fig. 3 right: the shipped pixel pendulum agent (fd-forward through rendered frames) beside its state
    teacher and the Yin controller, estimates and grid truths on the same grid.

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.

    Raises:
        ReproduceError: the pixel student's bundle is missing (not a checkout).
    """
    b = ctx.budget("pendulum-pixels")
    student, teacher, drq = _agent_path(STUDENT), _agent_path(TEACHER), _agent_path(DRQ)
    if student is None:
        raise ReproduceError("expected the agent bundle agents/distill-pendulum-yin-pixels (a checkout of the "
                             "repository), actual value: not found; run from a checkout")
    partial = ctx.partial("pendulum-pixels")
    run = {"budget": b, "T": int(b["horizon"]), "res": _odd(int(ctx.pixel_grid or b["grid"])),
           "ext": [tuple(YIN_VIEW[0]), tuple(YIN_VIEW[1])], "ests": {}, "grids": {}, "rollouts": 0,
           "grid_rollouts": 0, "resumed": 0, "partial": partial,
           "done": {c.get("key"): c for c in _read_partial(partial)}}
    T, res = run["T"], run["res"]
    state = _state_controllers(ctx, run, teacher)
    pixel_agents = [("pixel student (DAgger from the SAC teacher), agents/distill-pendulum-yin-pixels", student)]
    if drq is not None:
        pixel_agents.append(("SAC from pixels (RL; DrQ encoder, state critic in training), "
                             "agents/sac-drq-pendulum-yin-pixels", drq))
    figures = [_pixel_agent(ctx, run, label, agent, state, "fig3-right-pendulum-pixels.png" if agent == student
                            else "fig3-right-pendulum-pixels-drq.png") for label, agent in pixel_agents]
    rows = _rows(run, pixel_agents[0][0])
    flags = _flags_of(*run["ests"].values())
    if ctx.quick and T != YIN_T:
        flags.append(f"quick: T = {T}, not {YIN_T}")
    if drq is None:
        flags.append("no SAC-DrQ checkpoint")
    resumed = run["resumed"]
    return {"paper": PAPER["pendulum-pixels"], "ours": _ours(rows, state, pixel_agents, drq),
            "settings": f"l2; C = I; T = {T}; delta = {YIN_DELTA}; fd-forward through 84x84 RGB frames (3 stacked) "
                        f"for pixels, autodiff for the state controllers; pixels {_budget_text(b['estimate'])}; state "
                        f"{_budget_text(b['state_estimate'])}; grid {res}^2"
                        + (f"; {resumed} of {2 * len(pixel_agents)} pixel estimates and grids resumed from an "
                           "interrupted run (wall: this run's part)" if resumed else ""),
            "rollouts": run["rollouts"], "grid_rollouts": run["grid_rollouts"], "flags": flags, "figures": figures,
            "details": _details(rows, res, T), "data": {"rows": rows, "horizon": T, "grid": res}}
