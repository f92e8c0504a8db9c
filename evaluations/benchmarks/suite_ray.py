"""The zoo-pendulum suite serial against Ray (2 CPUs), side by side in one run, into temporary leaderboards.

    python evaluations/benchmarks/suite_ray.py [--repeats 1]

Each run evaluates every job of ``evaluations/suites/zoo-pendulum.toml`` from scratch (a fresh leaderboard and
scorecard folder in a temporary directory, figures off); the serial run is ``run_suite`` in this process, the Ray
run ``run_suite(..., ray="local")`` on a local Ray started with 2 CPUs (start-up included in its time). Checks that
both give the same rows (keys, radii, brackets, rollouts). Writes ``evaluations/results/suite_ray.{md,json}``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.leaderboard import Leaderboard  # noqa: E402
from roa_gym.suites import load_suite, run_suite  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SUITE = ROOT / "evaluations" / "suites" / "zoo-pendulum.toml"


def one(mode: str, tmp: Path) -> tuple[float, dict]:
    import ray

    out = tmp / mode
    lb = out / "lb.csv"
    t = time.perf_counter()
    if mode == "ray":
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_suite(load_suite(SUITE), leaderboard=lb, scorecards=out / "cards", figures=None,
                  ray="local" if mode == "ray" else None)
    finally:
        if mode == "ray":
            ray.shutdown()
    wall = time.perf_counter() - t
    rows = {r["key"]: (r["radius"], r["r_lo"], r["r_hi"], r["n_rollouts"]) for r in Leaderboard(lb).rows()}
    return wall, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(1)
    start = machine_meta()
    walls: dict[str, list[float]] = {"serial": [], "ray": []}
    same = True
    n_rows = 0
    jobs = len(load_suite(SUITE).jobs)
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            got = {}
            for mode in ("serial", "ray"):
                w, rows = one(mode, Path(d) / f"{r}")
                walls[mode].append(w)
                got[mode] = rows
                print(f"repeat {r} {mode}: {w:.1f} s, {len(rows)} rows", flush=True)
            same &= got["serial"] == got["ray"]
            n_rows = len(got["serial"])
    med = {m: statistics.median(v) for m, v in walls.items()}
    command = "python evaluations/benchmarks/suite_ray.py" + (f" --repeats {a.repeats}" if a.repeats != 1 else "")
    meta = {**start, "command": command, "repeats": a.repeats,
            "load_avg_end": round(os.getloadavg()[0], 2)}
    md = "\n".join([
        "# The zoo-pendulum suite: serial against Ray (2 CPUs)",
        "",
        f"{jobs} jobs ({n_rows} leaderboard rows: each job a scorecard of one or two estimates and 10 return "
        f"episodes), from scratch in temporary folders; the Ray time includes starting the local Ray. "
        f"{meta['created_at']}, "
        f"{meta['cpus']} CPUs, load average {meta['load_avg_start']} at the start, {meta['load_avg_end']} at the "
        f"end; median of {a.repeats} run(s). Regenerate: `{command}`.",
        "",
        "| run | wall (s) | ratio to serial | same rows as serial |",
        "|---|---|---|---|",
        f"| serial (one process) | {med['serial']:.1f} | 1.00 | - |",
        f"| Ray, 2 CPUs | {med['ray']:.1f} | {med['ray'] / med['serial']:.2f} | {'yes' if same else '**no**'} |",
    ])
    print(write_results(ROOT / "evaluations" / "results" / "suite_ray",
                        {"meta": meta, "walls": walls, "median": med, "same_rows": same, "jobs": jobs}, md))


if __name__ == "__main__":
    main()
