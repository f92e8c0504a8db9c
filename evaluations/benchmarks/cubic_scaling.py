"""Scaling study on the cubic system (Havens et al. 2022, §5.1): accuracy and cost against n.

For each n, random positive-definite M (seeded), T = 100, delta = 1e-2, l2 ball, C = I. Reports
mean +/- std of r_hat / r*, median wall time and rollouts per estimate, for

- ``autodiff``: back-propagation through the torch closed loop;
- ``fd-forward``: batched finite differences (all n + 1 rollouts of every start in one call);
- ``fd-forward, sequential``: the same algorithm with one rollout per simulator call, as a naive
  black-box loop would run it (small n only), so the batching speed-up is a ratio from one run.

For n >= 500 the budget is one estimate per n (seed 0), repeated for timing (median of
``--repeats``), in float32, warm starts only (``restarts=0``: a random direction in R^500 is no
better than any other), no probes, 10 steps per level, on ``--big-threads`` torch threads; n = 1000
by autodiff is also timed on 1 thread beside it, so the threads ratio comes from one run, and with the quadratic
form's backward through M (autograd's second pass over M per product) against the cubic's kept product.

Writes ``evaluations/results/cubic_scaling.{json,md}``.

    python evaluations/benchmarks/cubic_scaling.py                 # the results page's table (~35 min on 2 quiet cores)
    python evaluations/benchmarks/cubic_scaling.py --ns 2 5 --seeds 2 --big 0   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from _results import machine_meta, write_results

from roa_gym.closed_loop import Outcome, TorchClosedLoop
from roa_gym.search import estimate_roa
from roa_gym.systems import CubicSystem
from roa_gym.systems.cubic import _sym_product, cubic_spec, rk4_step

RESULTS = Path(__file__).resolve().parents[1] / "results"


class SequentialLoop:
    """A black-box simulator that takes one initial state per call (the naive baseline)."""

    def __init__(self, loop):
        self.inner, self.spec = loop, loop.spec

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        outs = [self.inner.simulate(x0[i:i + 1], horizon, delta=delta, tail_from=tail_from) for i in range(len(x0))]
        cat = {f: np.concatenate([getattr(o, f) for o in outs]) for f in Outcome.__dataclass_fields__}
        return Outcome(**cat)


def backward_through_m(system: CubicSystem, dtype) -> TorchClosedLoop:
    """The cubic's loop with the quadratic form's backward through M, as autograd through ``(y M) . y`` takes it: a
    second pass over M per product (the baseline of the kept product, ``roa_gym.systems.cubic._sym_quadratic``)."""
    Mt = torch.as_tensor(system.M, dtype=dtype)
    product = _sym_product(Mt)

    class Through(torch.autograd.Function):
        @staticmethod
        def forward(ctx, y):
            return product(y)

        @staticmethod
        def backward(ctx, g):
            return product(g)

    def quad(y):
        return (Through.apply(y) * y).sum(dim=1, keepdim=True)

    return TorchClosedLoop(rk4_step(quad, system.dt), cubic_spec(system.n), dtype=dtype, name=f"cubic-{system.n}")


def run_case(n: int, mode: str, seeds: int, *, sequential: bool = False, restarts: int = 4, probes: int = 32,
             steps: int = 20, dtype=torch.float64, repeats: int = 1, threads: int = 1, through_m: bool = False) -> dict:
    """Estimates for ``seeds`` random M (each run ``repeats`` times for timing) on ``threads`` threads
    (``through_m``: the baseline loop of :func:`backward_through_m`)."""
    torch.set_num_threads(threads)
    ratios, walls, rolls, gen = [], [], [], []
    for seed in range(seeds):
        t0 = time.perf_counter()
        sys = CubicSystem.random(n, seed=seed)
        r_star = sys.r_star
        gen.append(time.perf_counter() - t0)
        loop = backward_through_m(sys, dtype) if through_m else sys.closed_loop(dtype=dtype)
        if sequential:
            loop = SequentialLoop(loop)
        for _ in range(repeats):
            t0 = time.perf_counter()
            est = estimate_roa(loop, grad=mode, seed=seed, restarts=restarts, probes=probes, steps=steps,
                               n_check=0)
            walls.append(time.perf_counter() - t0)
        ratios.append(est.radius / r_star)
        rolls.append(est.n_rollouts)
        print(f"  n={n} {mode}{' seq' if sequential else ''} seed={seed}: r/r*={ratios[-1]:.4f} "
              f"{est.n_rollouts} rollouts, {walls[-repeats:]} s", flush=True)
    label = mode + (", sequential" if sequential else "") + (", backward through M" if through_m else "")
    return {"n": n, "mode": label, "seeds": seeds, "restarts": restarts, "probes": probes, "steps": steps,
            "threads": threads, "repeats": repeats,
            "dtype": str(dtype).replace("torch.", ""),
            "ratio_mean": float(np.mean(ratios)), "ratio_std": float(np.std(ratios)),
            "max_abs_err": float(np.max(np.abs(np.array(ratios) - 1))),
            "wall_median_s": float(statistics.median(walls)), "wall_min_s": float(min(walls)),
            "wall_max_s": float(max(walls)), "rollouts_median": int(statistics.median(rolls)),
            "make_M_s": float(statistics.median(gen))}


def to_markdown(rows: list[dict], speedups: list[dict], meta: dict) -> str:
    parts = meta.get("parts") or [meta]
    lines = [
        "# Cubic system scaling (roa_gym)",
        "",
        f"Protocol: x' = (1 - x^T M x)(-x), RK4 dt = 0.1, M = Q diag(U[0.5, 2]) Q^T seeded; T = 100, delta = 1e-2, "
        f"l2 ball, C = I, boundary update, rtol 2e-3, no sampling check. {meta['machine']}, {meta['cpus']} cores. "
        + " ".join(f"Regenerate{f' (part {i + 1})' if len(parts) > 1 else ''}: `{q['command']}` (load average "
                   f"{q.get('load_avg_start')} at the start, {q.get('load_avg_end')} at the end)."
                   for i, q in enumerate(parts)),
        "",
        "Wall time is per estimate (median over M and repeats; min-max in brackets), without making M.",
        "",
        "| n | gradient | dtype | threads | restarts | probes | steps | M per n | r_hat / r* (mean +/- std) "
        "| max abs err | wall per estimate (s) | rollouts per estimate (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        span = f" [{r['wall_min_s']:.2f}-{r['wall_max_s']:.2f}]" if r.get("repeats", 1) > 1 or r["seeds"] > 1 else ""
        lines.append(f"| {r['n']} | {r['mode']} | {r['dtype']} | {r.get('threads', 1)} | {r['restarts']} "
                     f"| {r['probes']} | {r['steps']} | {r['seeds']} x {r.get('repeats', 1)} "
                     f"| {r['ratio_mean']:.4f} +/- {r['ratio_std']:.4f} | {r['max_abs_err']:.4f} "
                     f"| {r['wall_median_s']:.2f}{span} | {r['rollouts_median']} |")
    if speedups:
        lines += ["", "Side-by-side ratios (same algorithm, same seeds, same run):", "",
                  "| n | gradient | baseline | baseline (s) | ours | ours (s) | speed-up |",
                  "|---|---|---|---|---|---|---|"]
        for s in speedups:
            lines.append(f"| {s['n']} | {s.get('mode', 'fd-forward')} | {s.get('baseline', 'sequential')} "
                         f"| {s['sequential_s']:.2f} | {s.get('ours', 'batched')} | {s['batched_s']:.2f} "
                         f"| **{s['speedup']:.1f}x** |")
    big = [r for r in rows if r["n"] >= 500]
    if big:
        lines += ["", "Making M for n >= 500 (QR of an n x n Gaussian, float64; not in the wall times): "
                  + ", ".join(f"n = {n}: {s:.1f} s" for n, s in
                              {r["n"]: r["make_M_s"] for r in big if "make_M_s" in r}.items()) + "."]
    lines += ["", "The paper (Havens et al. 2022) reports about 4 hours on a laptop for n = 1000.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[2, 5, 10, 20, 50, 100, 500, 1000])
    ap.add_argument("--seeds", type=int, default=5, help="random M per n (n <= 100)")
    ap.add_argument("--fd-max-n", type=int, default=1000, help="largest n for batched fd")
    ap.add_argument("--seq-ns", type=int, nargs="*", default=[2, 5], help="n for the sequential baseline")
    ap.add_argument("--big", type=int, default=10000, help="also n = BIG by autodiff (0 to skip)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for n <= 100")
    ap.add_argument("--big-threads", type=int, default=2, help="torch threads for n >= 500")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats per estimate for n = 500, 1000")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--merge", type=Path, nargs="+", default=None,
                    help="only merge these cubic_scaling.json files (runs split over processes) into --out")
    args = ap.parse_args(argv)
    meta = machine_meta(machine=f"{platform.machine()}", threads=args.threads, big_threads=args.big_threads)
    if args.merge:
        parts = [json.loads(p.read_text()) for p in args.merge]
        rows = sorted((r for d in parts for r in d["rows"]), key=lambda r: (r["n"], r["mode"], r.get("threads", 1)))
        speedups = sorted((s for d in parts for s in d["speedups"]), key=lambda s: s["n"])
        meta = dict(parts[0]["meta"])
        meta["command"] = " ; ".join(d["meta"]["command"] for d in parts)
        meta["parts"] = [{k: d["meta"].get(k) for k in ("command", "created_at", "load_avg_start", "load_avg_end")}
                         for d in parts]
        _write(args.out, meta, rows, speedups, running=False)
        return
    raw = list(argv if argv is not None else __import__("sys").argv[1:])
    if "--out" in raw:  # the output folder is not part of what to rerun
        k = raw.index("--out")
        del raw[k:k + 2]
    meta["command"] = " ".join(["python evaluations/benchmarks/cubic_scaling.py", *raw])
    rows, speedups = [], []
    small_budget = dict(seeds=args.seeds, restarts=4, probes=32, steps=20, dtype=torch.float64, threads=args.threads)
    large_budget = dict(seeds=1, restarts=0, probes=0, steps=10, dtype=torch.float32, threads=args.big_threads,
                        repeats=args.repeats)
    for n in args.ns:
        budget = small_budget if n <= 100 else large_budget
        rows.append(run_case(n, "autodiff", **budget))
        _write(args.out, meta, rows, speedups)
        if n == 1000 and args.big_threads != 1:  # the threads ratio, side by side
            one = run_case(n, "autodiff", **{**budget, "threads": 1})
            rows.append(one)
            speedups.append({"n": n, "mode": "autodiff", "baseline": "1 thread", "sequential_s": one["wall_median_s"],
                             "ours": f"{args.big_threads} threads", "batched_s": rows[-2]["wall_median_s"],
                             "speedup": one["wall_median_s"] / rows[-2]["wall_median_s"]})
            _write(args.out, meta, rows, speedups)
        if n == 1000:  # the quadratic form's kept product against a backward through M, side by side
            thr = run_case(n, "autodiff", **{**budget, "through_m": True})
            rows.append(thr)
            ours = next(r for r in rows if r["n"] == n and r["mode"] == "autodiff"
                        and r["threads"] == budget["threads"])
            speedups.append({"n": n, "mode": "autodiff", "baseline": "backward through M",
                             "sequential_s": thr["wall_median_s"], "ours": "backward from the kept product",
                             "batched_s": ours["wall_median_s"],
                             "speedup": thr["wall_median_s"] / ours["wall_median_s"]})
            _write(args.out, meta, rows, speedups)
        if n <= args.fd_max_n:
            rows.append(run_case(n, "fd-forward", **{**budget, "repeats": 1}))
            _write(args.out, meta, rows, speedups)
        if n in args.seq_ns:
            seq = run_case(n, "fd-forward", sequential=True, **budget)
            rows.append(seq)
            bat = next(r for r in rows if r["n"] == n and r["mode"] == "fd-forward")
            speedups.append({"n": n, "mode": "fd-forward", "baseline": "sequential",
                             "sequential_s": seq["wall_median_s"], "ours": "batched", "batched_s": bat["wall_median_s"],
                             "speedup": seq["wall_median_s"] / bat["wall_median_s"]})
            _write(args.out, meta, rows, speedups)
    if args.big:
        rows.append(run_case(args.big, "autodiff", **{**large_budget, "repeats": 1}))
    print(_write(args.out, meta, rows, speedups))


def _write(out: Path, meta: dict, rows: list[dict], speedups: list[dict], running: bool = True) -> str:
    """Write the JSON and markdown results (after every case, so a long run leaves partial results)."""
    if running:
        meta = {**meta, "load_avg_end": round(os.getloadavg()[0], 2)}
    return write_results(out / "cubic_scaling", {"meta": meta, "rows": rows, "speedups": speedups},
                         to_markdown(rows, speedups, meta))


if __name__ == "__main__":
    main()
