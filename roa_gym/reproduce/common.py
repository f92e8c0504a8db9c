"""Small helpers the experiments share: agents, estimates and their records, budgets as text, the Yin grid."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.config import resolve
from roa_gym.evaluate import plan_evaluation
from roa_gym.paths import checkout_root
from roa_gym.plots import roa_slice_grid
from roa_gym.reproduce.paper import YIN_DELTA, YIN_T
from roa_gym.search import estimate_roa
from roa_gym.systems import yin_pendulum_loop

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


class ReproduceError(ValueError):
    """Bad arguments to the reproduction (one line, naming the fix)."""


def _checkout() -> Path | None:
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


def _cx(est: Any) -> str:
    if est.counterexample is None:
        return "none (r_hi = inf)"
    return "(" + ", ".join(f"{v:.4g}" for v in est.counterexample) + ")"


def _budget_text(b: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in b.items()) or "estimator defaults"


def _uniq(items: Any) -> list[str]:
    out: list[str] = []
    for f in items:
        if f not in out:
            out.append(f)
    return out


def _flags_of(*ests: Any) -> list[str]:
    return _uniq(f for e in ests for f in getattr(e, "flags", ()))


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
    plan = plan_evaluation(str(agent), task_name, episodes=0, horizon=horizon, delta=delta, grad=grad,
                           n_envs=n_envs, workers=workers)
    return plan.task, plan, plan.loop(), plan.grad


def _estimate(loop: Any, *, C: Any, horizon: int, delta: float, grad: str, seed: int, budget: dict[str, Any],
              p: Any = 2, warm_start: Any = None) -> Any:
    """One estimate of an experiment: its budget < the experiment's protocol (T, delta, grad, seed), resolved once
    (:func:`roa_gym.config.resolve`; the loop's spec fills in the rest)."""
    res = resolve(None, budget, {"horizon": horizon, "delta": delta, "seed": seed}, where="the experiment's budget")
    return estimate_roa(loop, res.job(p, grad), C=C, warm_start=warm_start)


def _odd(res: int) -> int:
    """A grid resolution with x_e on the grid (the slices are centred on it)."""
    return res if res % 2 else res + 1


def _cell_area(grid: Any) -> float:
    return float((grid.u[1] - grid.u[0]) * (grid.v[1] - grid.v[0]))


def _md_table(columns: Sequence[str], rows: Any) -> list[str]:
    """A markdown table's lines: the header, the rule, one line per row (cells already text or numbers)."""
    return (["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _quick_note(ctx: Context, grid: Any = None) -> str:
    """What a quick run's figure titles add: the budget and, for a figure over a grid truth, its size ("" in a
    full run, whose titles stay as they are)."""
    if not ctx.quick:
        return ""
    if grid is None:
        return "quick budget"
    return f"quick budget; grid truth {len(grid.u)}x{len(grid.v)}"


def _yin_grid(ctx: Context, res: int) -> Any:
    """The Yin closed loop's (T = 500, delta = 0.1) truth on the whole admissible box, cached per resolution."""
    key = ("yin-grid", res)
    if key not in ctx.cache:
        loop = yin_pendulum_loop()
        ext = [(float(loop.spec.low[0]), float(loop.spec.high[0])), (float(loop.spec.low[1]),
                                                                     float(loop.spec.high[1]))]
        t0 = time.perf_counter()
        ctx.cache[key] = roa_slice_grid(loop, horizon=YIN_T, delta=YIN_DELTA, extent=ext, resolution=res,
                                        C=np.eye(2), p=2)
        ctx.log(f"  grid truth {res}x{res} on the box: {time.perf_counter() - t0:.1f} s")
    return ctx.cache[key]


def _yin_lmi_root(P: np.ndarray) -> np.ndarray:
    """P^(1/2) of a symmetric positive definite P (the C of the LMI ellipse x^T P x <= 1 as a unit C-ball)."""
    lam, V = np.linalg.eigh(P)
    return (V * np.sqrt(lam)) @ V.T


__all__ = ["ReproduceError"]
