"""A scaling model for suites on Ray, from costs measured on this machine.

Inputs (each written by its own benchmark or run):

- ``evaluations/results/suite_ray.json``: the zoo-pendulum suite serial vs on Ray with 2 CPUs (wall times);
- ``evaluations/scorecards/zoo-pendulum/*.json``: each job's own wall time (their shape: the suite's job sizes);
- ``evaluations/results/pixel_agent_wall.json``: the shipped pixel agent's estimate at the agents table's budget,
  in one process and on 2 Ray actors (wall times, rollouts; the invariant-set search included);
- measured here: building one pixel env (start-up), one leaderboard upsert into a CSV of 100 and 2000 rows (the
  driver's single writer), the size of a scorecard (what a job sends through the object store).

Model: a node has ``--cores`` CPUs, one job per CPU. A suite's wall time on N nodes is the start-up (Ray's, from
the 2-CPU run) plus the longest-processing-time-first schedule of its jobs on N x cores slots, plus the driver's
writes. Writes ``evaluations/results/scaling_model.{json,md}``.

    python evaluations/benchmarks/scaling_model.py
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import tempfile
import time
from pathlib import Path

from _results import machine_meta, write_results

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "evaluations" / "results"


def lpt(jobs: list[float], slots: int) -> float:
    """Makespan of the jobs on ``slots`` identical workers, longest first (what Ray's queue does, near enough)."""
    heap = [0.0] * max(1, slots)
    for j in sorted(jobs, reverse=True):
        heapq.heappush(heap, heapq.heappop(heap) + j)
    return max(heap)


def measure_upsert(rows: int) -> float:
    """Seconds for one more row upserted into a leaderboard of ``rows`` rows (locked, atomic rewrite)."""
    from roa_gym.leaderboard import Leaderboard

    with tempfile.TemporaryDirectory() as d:
        lb = Leaderboard(Path(d) / "lb.csv")
        base = {"agent": "a", "algo": "SAC", "env": "Pendulum-v1", "obs": "state", "norm": "2", "T": 60, "delta": 0.05,
                "radius": 0.1, "r_lo": 0.1, "r_hi": 0.11, "task": "pendulum-v1", "grad": "autodiff"}
        lb.upsert([{**base, "agent_sha256": f"{i:064x}"} for i in range(rows)])
        t = time.perf_counter()
        lb.upsert([{**base, "agent_sha256": f"{rows + 1:064x}"}])
        return time.perf_counter() - t


def measure_env_start(task_name: str) -> float:
    """Seconds to build and reset one env of the task (a rollout engine builds n_envs of them per job)."""
    from roa_gym.tasks import load_task

    task = load_task(task_name)
    t = time.perf_counter()
    env = task.make_env()
    env.reset(seed=0)
    s = time.perf_counter() - t
    env.close()
    return s


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cores", type=int, default=2, help="CPUs per node (this machine: 2)")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--agents", type=int, default=100, help="agents of the pixel leaderboard")
    a = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    suite = json.loads((RESULTS / "suite_ray.json").read_text())
    wall = {r["backend"]: r for r in json.loads((RESULTS / "pixel_agent_wall.json").read_text())["runs"]}
    if "inline" not in wall or "ray" not in wall:
        raise SystemExit("expected pixel_agent_wall.json with an inline and a ray row; run "
                         "python evaluations/benchmarks/pixel_agent_wall.py --inline")
    # zoo suite: the jobs' shape from their scorecards, scaled to the quiet serial run's total
    walls = [json.loads(p.read_text())["wall_s"] for p in sorted((ROOT / "evaluations/scorecards/zoo-pendulum")
                                                                  .glob("*.json"))]
    serial = float(suite["median"]["serial"])
    jobs = [w * serial / sum(walls) for w in walls]
    ray2 = float(suite["median"]["ray"])
    overhead = ray2 - lpt(jobs, 2)  # Ray start-up, task submission and the driver's writes, from the 2-CPU run
    # pixel leaderboard: one estimate of the shipped pixel agent at the agents table's budget per agent
    inline, ray_row = wall["inline"], wall["ray"]
    env_start = measure_env_start("cartpole-balance-pixels")
    n_envs = 16  # the benchmark's copies per worker
    pixel_job = float(inline["wall_s"]) + n_envs * env_start  # one CPU: the estimate, then its env copies' start
    upserts = {r: measure_upsert(r) for r in (100, 2000)}
    ray_ratio = float(ray_row["wall_s"]) / float(inline["wall_s"])
    frames = int(inline["rollouts"])  # T-step rollouts of the attack (the invariant search's short ones apart)
    card_kb = max(p.stat().st_size for p in (ROOT / "evaluations/scorecards/zoo-pendulum").glob("*.json")) / 1e3
    rows = []
    for n in a.nodes:
        slots = n * a.cores
        zoo = overhead + lpt(jobs, slots)
        pixel = overhead + lpt([pixel_job] * a.agents, slots) + a.agents * upserts[100]
        rows.append({"nodes": n, "slots": slots, "zoo_s": zoo, "pixel_s": pixel})
    out = {"meta": {**machine_meta(), "command": "python evaluations/benchmarks/scaling_model.py", "cores": a.cores},
           "zoo_jobs_s": jobs, "serial_s": serial, "ray2_s": ray2, "overhead_s": overhead,
           "pixel_rollouts_per_job": frames, "pixel_ray2_ratio": ray_ratio, "env_start_s": env_start,
           "pixel_job_s": pixel_job,
           "upsert_s": upserts, "scorecard_kb": card_kb, "rows": rows}
    md = [
        "# Scaling model: suites on Ray (roa_gym)",
        "",
        f"Measured on this machine ({out['meta']['cpus']} CPUs, load average {out['meta'].get('load_avg_start', '-')} "
        "at the start: the env start-up and upserts are measured here, the rest read from the files below); "
        f"model: one job per CPU, {a.cores} CPUs a node, the "
        "wall time = start-up + the longest-first schedule of the jobs on the slots (+ the driver's writes). "
        f"Regenerate: `{out['meta']['command']}`.",
        "",
        "Inputs:",
        f"- zoo-pendulum suite: {len(jobs)} jobs, serial {serial:.1f} s, on Ray with 2 CPUs {ray2:.1f} s "
        f"(`suite_ray.json`); job sizes {min(jobs):.1f}-{max(jobs):.1f} s (their scorecards' shape); start-up and "
        f"submission overhead {overhead:.1f} s (the 2-CPU run minus its schedule).",
        f"- pixel estimate (distill-cartpole-balance-pixels at the agents table's budget, {frames} T-step rollouts "
        f"and the invariant-set search): {float(inline['wall_s']):.0f} s in one process (`pixel_agent_wall.json`) + "
        f"{n_envs} env copies at {env_start:.2f} s each = {pixel_job:.0f} s a job on one CPU; on 2 Ray actors "
        f"{float(ray_row['wall_s']):.0f} s ({ray_ratio:.2f}x).",
        f"- the driver (single writer): one upsert into a leaderboard of 100 rows {upserts[100] * 1e3:.0f} ms, of "
        f"2000 rows {upserts[2000] * 1e3:.0f} ms (the locked, atomic rewrite is linear in the rows); a scorecard "
        f"through the object store: at most {card_kb:.0f} kB.",
        "",
        f"| nodes | CPUs | zoo-pendulum suite ({len(jobs)} jobs) | {a.agents}-agent pixel leaderboard |",
        "|---|---|---|---|",
    ]
    for r in rows:
        md.append(f"| {r['nodes']} | {r['slots']} | {r['zoo_s']:.0f} s | {r['pixel_s'] / 3600:.2f} h |")
    md += [
        "",
        "What stops it scaling:",
        f"- the longest job. From {len(jobs)} CPUs on, the zoo suite takes its longest job ({max(jobs):.1f} s) plus "
        f"the start-up ({overhead:.1f} s); from {a.agents} CPUs on, the pixel leaderboard takes one pixel estimate "
        f"({pixel_job / 60:.0f} min). Past that, rollouts on Ray actors (`--backend ray`) split one estimate: 2 "
        f"actors took {ray_ratio:.2f}x the in-process time here (`pixel_agent_wall.md`); a finite-difference call "
        "has B x (n + 1) rows (10 at this budget), so an estimate splits over about that many actors at most.",
        f"- env start-up: {n_envs} env copies per job cost {n_envs * env_start:.0f} s of each pixel job; fewer copies "
        "(`n_envs`) trade start-up for lockstep batching.",
        f"- the driver: {a.agents} upserts cost {a.agents * upserts[100]:.1f} s in all; at thousands of rows each "
        f"rewrite grows ({upserts[2000] * 1e3:.0f} ms at 2000 rows), so a 10,000-job suite would spend minutes "
        "writing; the object store carries kilobytes per job and is not a limit.",
    ]
    write_results(RESULTS / "scaling_model", out, "\n".join(md))
    print("\n".join(md))
    return out


if __name__ == "__main__":
    main()
