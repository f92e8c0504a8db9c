"""cubic (Fig. 5): r_hat / r* and the cost per estimate of random n-D cubic systems against n, both gradient modes;
the shared case, summary and table of cubic-10000 too."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from roa_gym import plots
from roa_gym.reproduce.budgets import CUBIC_LARGE
from roa_gym.reproduce.common import _budget_text, _estimate, _md_table, _uniq
from roa_gym.reproduce.paper import CUBIC_DELTA, CUBIC_T, PAPER, PAPER_CUBIC_1000_S
from roa_gym.reproduce.store import _append_partial, _read_partial
from roa_gym.systems import CubicSystem

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


def _cubic_case(n: int, mode: str, seed: int) -> dict[str, Any]:
    """One estimate of a random n-D cubic system (seeded M), timed by wall clock and by this process's CPU."""
    t0 = time.perf_counter()
    sysm = CubicSystem.random(n, seed=seed)
    r_star = float(sysm.r_star)
    make_s = time.perf_counter() - t0
    large = n >= 500
    loop = sysm.closed_loop(dtype=torch.float32 if large else torch.float64)
    budget = CUBIC_LARGE if large else {}
    w0, c0 = time.perf_counter(), time.process_time()
    est = _estimate(loop, C=None, horizon=CUBIC_T, delta=CUBIC_DELTA, grad=mode, seed=seed,
                    budget={"n_check": 0, **budget})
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


def _cubic_table(summary: list[dict[str, Any]]) -> list[str]:
    return _md_table(
        ("n", "gradient", "dtype", "M", "r_hat / r* (mean +/- std)", "max abs err", "CPU per estimate (s, median)",
         "wall per estimate (s, median)", "rollouts (median)"),
        [(s["n"], s["mode"], s["dtype"], s["M"], f"{s['ratio_mean']:.4f} +/- {s['ratio_std']:.4f}",
          f"{s['max_abs_err']:.4f}", f"{s['cpu_median_s']:.2f}", f"{s['wall_median_s']:.2f}", s["rollouts_median"])
         for s in summary])


def plot_cubic(rows: dict[str, dict[str, Any]], path: Path, quick: bool = False) -> Path:
    """Fig. 5 from the cubic and cubic-10000 rows (:func:`roa_gym.plots.plot_cubic`): a line joins the cubic
    sweep's n only, so the long run's point stands alone, and a quick run's title says so.

    Args:
        rows: the report's rows by experiment name.
        path: the PNG to write.
        quick: the rows are a quick run's.

    Returns:
        ``path``.
    """
    cases = [c for name in ("cubic", "cubic-10000") if name in rows for c in rows[name]["data"]["cases"]]
    sweep = sorted({c["n"] for c in rows["cubic"]["data"]["cases"]}) if "cubic" in rows else []
    parts = []
    if sweep:
        M = rows["cubic"].get("budget", {}).get("M")
        parts.append("n = " + ", ".join(map(str, sweep)) + (f" ({M} M each)" if M else ""))
    if "cubic-10000" in rows:
        parts.append(f"n = {rows['cubic-10000']['data']['cases'][0]['n']} stands in for 10,000")
    note = "quick budget: " + "; ".join(parts) if quick else ""
    return plots.plot_cubic(_cubic_summary(cases), path, horizon=CUBIC_T, delta=CUBIC_DELTA, joined=sweep,
                            paper_s=PAPER_CUBIC_1000_S, note=note)


def _cases(ctx: Context, b: dict[str, Any], partial: Path) -> tuple[list[dict[str, Any]], int]:
    """Every (n, mode, seed) case of the budget, those an interrupted run finished reused (their times kept)."""
    done = {(c["n"], c["mode"], c["seed"]): c for c in _read_partial(partial)}
    cases, resumed = [], 0
    for n in b["ns"]:
        for mode in b["modes"]:
            for seed in range(int(b["M"])):
                key = (n, mode, ctx.seed + seed)
                if key in done:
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
    return cases, resumed


def _ours(summary: list[dict[str, Any]]) -> str:
    fd = [s for s in summary if s["mode"] == "fd-forward"]
    lo, hi = min(s["ratio_mean"] for s in fd), max(s["ratio_mean"] for s in fd)
    big = max(fd, key=lambda s: s["n"])
    ours = (f"fd-forward: mean r_hat / r* {lo:.4f} ... {hi:.4f} over n = {', '.join(str(s['n']) for s in fd)} "
            f"(max abs(r_hat / r* - 1) {max(s['max_abs_err'] for s in fd):.4f}); n = {big['n']}: "
            f"{big['cpu_median_s']:.3g} s CPU per estimate (fd-forward)")
    ad = {s["n"]: s for s in summary if s["mode"] == "autodiff"}
    if big["n"] in ad:
        ours += f", {ad[big['n']]['cpu_median_s']:.3g} s (autodiff)"
    return ours


def exp_cubic(ctx: Context) -> dict[str, Any]:
    """Fig. 5: r_hat / r* (mean +/- std over M random M per n) and the cost per estimate, both gradient modes.

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    b = ctx.budget("cubic")
    cases, resumed = _cases(ctx, b, ctx.partial("cubic"))
    summary = _cubic_summary(cases)
    return {"paper": PAPER["cubic"], "ours": _ours(summary),
            "settings": f"x' = (1 - x^T M x)(-x), RK4 dt = 0.1; M = Q diag(U[0.5, 2]) Q^T, {b['M']} seeded M per n; "
                        f"T = {CUBIC_T}; delta = {CUBIC_DELTA:g}; l2; C = I; {', '.join(b['modes'])}; no sampling "
                        f"check; n >= 500: float32, {_budget_text(CUBIC_LARGE)}"
                        + (f"; {resumed} of {len(cases)} cases resumed from an interrupted run (wall and CPU: this "
                           f"run's part only; each case keeps its own times)" if resumed else ""),
            "rollouts": sum(c["rollouts"] for c in cases), "flags": _uniq(f for c in cases for f in c["flags"]),
            "figures": [],
            "details": _cubic_table(summary) + ["", "r* = lambda_max(M)^(-1/2), the largest l2 ball inside the true "
                                                    "ROA {x^T M x < 1}. CPU: this process's CPU time "
                                                    "(time.process_time), without making M."],
            "data": {"cases": cases, "summary": summary}}
