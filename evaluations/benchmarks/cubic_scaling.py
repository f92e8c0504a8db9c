"""Scaling study on the cubic system (Havens et al. 2022, §5.1): accuracy and cost against n.

For each n, random positive-definite M (seeded), T = 100, delta = 1e-2, l2 ball, C = I. Reports
mean +/- std of r_hat / r*, median wall time and rollouts per estimate, for

- ``autodiff``: back-propagation through the torch closed loop;
- ``fd-forward``: batched finite differences (all n + 1 rollouts of every start in one call);
- ``fd-forward, sequential``: the same algorithm with one rollout per simulator call, as a naive
  black-box loop would run it (small n only), so the batching speed-up is a ratio from one run.

Writes ``evaluations/results/cubic_scaling.{json,md}``.

    python evaluations/benchmarks/cubic_scaling.py                 # the README table (~15 min on 2 cores)
    python evaluations/benchmarks/cubic_scaling.py --ns 2 5 --seeds 2 --big 0   # a quick look
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from roa_gym.closed_loop import Outcome
from roa_gym.search import estimate_roa
from roa_gym.systems import CubicSystem

RESULTS = Path(__file__).resolve().parents[1] / "results"


class SequentialLoop:
    """A black-box simulator that takes one initial state per call (the naive baseline)."""

    def __init__(self, loop):
        self.inner, self.spec = loop, loop.spec

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        outs = [self.inner.simulate(x0[i:i + 1], horizon, delta=delta, tail_from=tail_from) for i in range(len(x0))]
        cat = {f: np.concatenate([getattr(o, f) for o in outs]) for f in Outcome.__dataclass_fields__}
        return Outcome(**cat)


def run_case(n: int, mode: str, seeds: int, *, sequential: bool = False, restarts: int = 4, probes: int = 32,
             steps: int = 20, dtype=torch.float64) -> dict:
    ratios, walls, rolls = [], [], []
    for seed in range(seeds):
        sys = CubicSystem.random(n, seed=seed)
        loop = sys.closed_loop(dtype=dtype)
        if sequential:
            loop = SequentialLoop(loop)
        t0 = time.perf_counter()
        est = estimate_roa(loop, grad=mode, seed=seed, restarts=restarts, probes=probes, steps=steps,
                           n_check=0)
        walls.append(time.perf_counter() - t0)
        ratios.append(est.radius / sys.r_star)
        rolls.append(est.n_rollouts)
    return {"n": n, "mode": mode + (", sequential" if sequential else ""), "seeds": seeds, "restarts": restarts,
            "probes": probes, "steps": steps,
            "dtype": str(dtype).replace("torch.", ""),
            "ratio_mean": float(np.mean(ratios)), "ratio_std": float(np.std(ratios)),
            "max_abs_err": float(np.max(np.abs(np.array(ratios) - 1))),
            "wall_median_s": float(statistics.median(walls)), "rollouts_median": int(statistics.median(rolls))}


def to_markdown(rows: list[dict], speedups: list[dict], meta: dict) -> str:
    lines = [
        "# Cubic system scaling (roa_gym)",
        "",
        f"Protocol: x' = (1 - x^T M x)(-x), RK4 dt = 0.1, M = Q diag(U[0.5, 2]) Q^T seeded; T = 100, delta = 1e-2, "
        f"l2 ball, C = I, boundary update, rtol 2e-3, no sampling check. {meta['machine']}; "
        f"torch threads {meta['threads']}. Regenerate: `{meta['command']}`.",
        "",
        "| n | gradient | dtype | restarts | probes | steps | M per n | r_hat / r* (mean +/- std) | max abs err "
        "| wall per estimate (median, s) | rollouts per estimate (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['n']} | {r['mode']} | {r['dtype']} | {r['restarts']} | {r['probes']} | {r['steps']} "
                     f"| {r['seeds']} "
                     f"| {r['ratio_mean']:.4f} +/- "
                     f"{r['ratio_std']:.4f} | {r['max_abs_err']:.4f} | {r['wall_median_s']:.2f} | "
                     f"{r['rollouts_median']} |")
    if speedups:
        lines += ["", "Batched vs sequential fd-forward (same algorithm, same seeds, same run):", "",
                  "| n | sequential (s) | batched (s) | speed-up |", "|---|---|---|---|"]
        for s in speedups:
            lines.append(f"| {s['n']} | {s['sequential_s']:.2f} | {s['batched_s']:.2f} | **{s['speedup']:.1f}x** |")
    lines += ["", "The paper (Havens et al. 2022) reports about 4 hours on a laptop for n = 1000.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[2, 5, 10, 20, 50, 100, 500, 1000])
    ap.add_argument("--seeds", type=int, default=5, help="random M per n (n <= 100)")
    ap.add_argument("--big-seeds", type=int, default=1, help="random M per n for n >= 500")
    ap.add_argument("--fd-max-n", type=int, default=1000, help="largest n for batched fd")
    ap.add_argument("--seq-ns", type=int, nargs="*", default=[2, 5, 10], help="n for the sequential baseline")
    ap.add_argument("--big", type=int, default=10000, help="also n = BIG by autodiff (0 to skip)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--merge", type=Path, nargs="+", default=None,
                    help="only merge these cubic_scaling.json files (runs split over processes) into --out")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    meta = {"machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
            "threads": args.threads, "command": "python evaluations/benchmarks/cubic_scaling.py"}
    if args.merge:
        parts = [json.loads(p.read_text()) for p in args.merge]
        rows = sorted((r for d in parts for r in d["rows"]), key=lambda r: (r["n"], r["mode"]))
        speedups = sorted((s for d in parts for s in d["speedups"]), key=lambda s: s["n"])
        meta["command"] = " ; ".join(d["meta"]["command"] for d in parts)
        _write(args.out, meta, rows, speedups)
        return
    raw = list(argv if argv is not None else __import__("sys").argv[1:])
    if "--out" in raw:  # the output folder is not part of what to rerun
        k = raw.index("--out")
        del raw[k:k + 2]
    meta["command"] = " ".join(["python evaluations/benchmarks/cubic_scaling.py", *raw])
    rows, speedups = [], []
    for n in args.ns:
        small = n <= 100
        seeds = args.seeds if small else args.big_seeds
        # large n: one restart (beside the warm starts), no probes, 10 steps per level, float32
        budget = dict(restarts=4 if small else 1, probes=32 if small else 0, steps=20 if small else 10,
                      dtype=torch.float64 if small else torch.float32)
        rows.append(run_case(n, "autodiff", seeds, **budget))
        print(rows[-1], flush=True)
        _write(args.out, meta, rows, speedups)
        if n <= args.fd_max_n:
            rows.append(run_case(n, "fd-forward", seeds, **budget))
            print(rows[-1], flush=True)
            _write(args.out, meta, rows, speedups)
        if n in args.seq_ns:
            seq = run_case(n, "fd-forward", seeds, sequential=True)
            rows.append(seq)
            print(seq, flush=True)
            bat = next(r for r in rows if r["n"] == n and r["mode"] == "fd-forward")
            speedups.append({"n": n, "sequential_s": seq["wall_median_s"], "batched_s": bat["wall_median_s"],
                             "speedup": seq["wall_median_s"] / bat["wall_median_s"]})
            _write(args.out, meta, rows, speedups)
    if args.big:
        rows.append(run_case(args.big, "autodiff", 1, restarts=1, probes=0, steps=10, dtype=torch.float32))
        print(rows[-1], flush=True)
    print(_write(args.out, meta, rows, speedups))


def _write(out: Path, meta: dict, rows: list[dict], speedups: list[dict]) -> str:
    """Write the JSON and markdown results (after every case, so a long run leaves partial results)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "cubic_scaling.json").write_text(json.dumps({"meta": meta, "rows": rows, "speedups": speedups}, indent=2))
    md = to_markdown(rows, speedups, meta)
    (out / "cubic_scaling.md").write_text(md)
    return md


if __name__ == "__main__":
    main()
