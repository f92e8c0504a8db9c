"""How finely a two-pole cartpole pixel agent must read the positions off its frames to settle at x_e.

A pixel agent that reads the cart's position and the poles' sines off each of its last k frames, with errors of std
sigma, and acts linearly on the 3k reads, keeps its loop near x_e with a stationary spread E||x||^2 proportional to
sigma^2. This computes, on the loop's linearisation at x_e (the one ``agents/lqr-cartpole-double-positions/build.py``
designs on: central differences of the simulator at the agent rate, 0.04 s), for frame stacks k:

- ``c*(k)``: the smallest E||x||^2 / sigma^2 that a local search (BFGS, Powell, BFGS) finds over the linear
  controllers of the 3k reads, i.i.d. Gaussian errors on every read; for the smallest stack the search starts
  from each shipped position teacher (both results are reported), for the next from the last stack's best;
- for k = 3 (the task's stack), E||x||^2 / sigma^2 of the two shipped position teachers;
- the read error sigma at which the best controller's spread reaches a tenth of the reproduce's delta (0.01, the
  settle bar of ``roa-gym reproduce``'s cartpole rows: its loss from x_e is ||x||^2), and the spread at the
  frames' resolution (``evaluations/results/frame_resolution.md``: about 0.002 as shipped, 0.001 rendered at 3x).

The spread is a stationary mean; the settle test takes the largest loss over the last k steps, which is larger.
Read errors from frames are fixed by the state, not i.i.d., so this is a guide to the scale, not a bound.

    python evaluations/read_error_budget.py            # writes evaluations/results/read_error_budget.{json,md}
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import numpy as np
import scipy.linalg as sla
import torch
from scipy.optimize import minimize

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "evaluations" / "benchmarks"))
from _results import machine_meta, write_results  # noqa: E402

RESULTS = ROOT / "evaluations" / "results"
TEACHERS = ("lqr-cartpole-double-positions", "lqr-cartpole-double-positions-robust")
BAR = 0.01  # a tenth of the reproduce's cartpole delta (0.1)
RESOLUTIONS = (("as shipped", 0.002), ("rendered 3x", 0.001))


def _build_module():
    where = ROOT / "agents" / "lqr-cartpole-double-positions" / "build.py"
    spec = importlib.util.spec_from_file_location("lqr_positions_build", where)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def spread(L: np.ndarray, A: np.ndarray, B: np.ndarray, G: np.ndarray, build) -> float:
    """E||x||^2 / sigma^2 of the stationary loop under i.i.d. read errors of std sigma (inf where it is unstable),
    for L of 3k reads, oldest first (the bundles' order); the loop is ``build.closed_loop``'s."""
    M = build.closed_loop(np.asarray(L, float)[None], A, B, G)[0]
    if np.max(np.abs(np.linalg.eigvals(M))) >= 0.999:
        return float("inf")
    n = A.shape[0]
    Bs = np.zeros((M.shape[0], 1))
    Bs[:n] = B
    S = sla.solve_discrete_lyapunov(M, float(L @ L) * (Bs @ Bs.T))  # the action error L w has variance |L|^2
    return float(np.trace(S[:n, :n]))


def best(k: int, start: np.ndarray, A, B, G, build) -> tuple[float, np.ndarray]:
    """The smallest spread a local search finds over 3k reads, from ``start`` (oldest first; a shorter one is
    given zeros on the older frames)."""
    f = lambda v: min(spread(v, A, B, G, build), 1e12)  # noqa: E731
    x = np.r_[np.zeros(max(0, 3 * k - len(start))), start][-3 * k:]
    for method in ("BFGS", "Powell", "BFGS"):
        x = minimize(f, x, method=method, options={"maxiter": 20000}).x
    return f(x), x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stacks", type=int, nargs="+", default=[3, 4, 6, 8])
    ap.add_argument("--out", default=str(RESULTS / "read_error_budget"), help="output path without extension")
    args = ap.parse_args(argv)
    if min(args.stacks) < 1:
        ap.error(f"expected frame stacks >= 1, actual value: {args.stacks}")
    build = _build_module()
    A, B, G, dt = build.linearisation()
    gains = {name: torch.jit.load(str(ROOT / "agents" / name / "model.pt")).L.detach().numpy().astype(float).ravel()
             for name in TEACHERS}
    teachers = {name: spread(L, A, B, G, build) for name, L in gains.items()}
    starts = list(gains.values())  # the smallest stack's search starts from each teacher
    rows, none_found, first = [], [], {}
    for k in sorted(set(args.stacks)):
        found = [best(k, x0, A, B, G, build) for x0 in starts]
        if not first:
            first = {"frames": k, "c_star_from": {n: f[0] for n, f in zip(gains, found)}}
        c, x = min(found, key=lambda f: f[0])
        if not np.isfinite(c):  # the search found no stabilising controller of this stack
            none_found.append(k)
            continue
        starts = [x]
        rows.append({"frames": k, "c_star": c, "sigma_at_bar": float(np.sqrt(BAR / c)),
                     "spread_at": {label: c * s**2 for label, s in RESOLUTIONS}})
        print(f"k = {k}: c* = {c:.0f}", flush=True)
    meta = machine_meta(bar=BAR, dt=dt)
    md = [
        "# Read-error budget of a two-pole cartpole pixel agent",
        "",
        f"Generated by `python evaluations/read_error_budget.py` on {meta['created_at']}. On the loop's linearisation "
        f"at x_e (agent rate {dt:g} s): the smallest stationary spread E\\|\\|x\\|\\|^2 per sigma^2 of read error, "
        "over linear controllers of the cart position and the poles' sines read off the last k frames (i.i.d. "
        f"errors); the read error at which it reaches {BAR:g} (a tenth of the reproduce's delta, its settle bar); and "
        "the spread at the frames' resolution (`frame_resolution.md`). A stationary mean, below the settle test's "
        "largest loss over its window; frame errors are fixed by the state, not i.i.d.: a guide to the scale.",
        "",
        "| frames k | c*: smallest E\\|\\|x\\|\\|^2 / sigma^2 found | sigma for " + f"{BAR:g} | "
        + " | ".join(f"spread at sigma = {s:g} ({label})" for label, s in RESOLUTIONS) + " |",
        "|---|---|---|" + "---|" * len(RESOLUTIONS),
    ]
    for r in rows:
        md.append(f"| {r['frames']} | {r['c_star']:,.0f} | {r['sigma_at_bar']:.5f} | "
                  + " | ".join(f"{r['spread_at'][label]:.4f}" for label, _ in RESOLUTIONS) + " |")
    if none_found:
        md += ["", f"No stabilising linear controller found for {none_found} frame(s)."]
    md += ["", f"The search for {first['frames']} frames, from each shipped position teacher: "
           + "; ".join(f"`{n}` {c:,.0f}" for n, c in first["c_star_from"].items()) + "."]
    md += ["", "The shipped position teachers, on 3 frames: "
           + "; ".join(f"`{n}` {c:,.0f} per sigma^2" for n, c in teachers.items()) + ".", ""]
    payload = {"meta": meta, "rows": rows, "teachers": teachers, "first_stack": first}
    print(write_results(args.out, payload, "\n".join(md)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
