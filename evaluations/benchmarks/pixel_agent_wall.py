"""The shipped cartpole pixel agent's ROA at the agents table's budget, on rollout workers: wall time, and the result
against the agents table's in-process row.

    python evaluations/benchmarks/pixel_agent_wall.py [--backend ray] [--workers 2] [--inline]

The estimate is the agents table's (``evaluations/agents_table.py``: ``agents/distill-cartpole-balance-pixels`` on
``cartpole-balance-pixels``, fd-forward, seed 0, the task's norm, T and delta, the budget of its row in
``evaluations/results/agents.csv``, 16 env copies per worker), run on ``--workers`` workers of ``--backend`` (a local
Ray with 2 CPUs is started first, timed apart). Outcomes are the same bits on every backend, so the radius, bracket and
rollout count must equal the table's row (computed in one process); the wall time is the estimate's alone (workers
started beforehand, timed as ``start_s``). ``--inline`` also runs it in this process, side by side. Writes
``evaluations/results/pixel_agent_wall.{json,md}``.
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "evaluations"))
from agents_table import roa_settings  # noqa: E402

OUT = ROOT / "evaluations" / "results" / "pixel_agent_wall"
AGENT = "distill-cartpole-balance-pixels"
GOAL_S = 300  # issue 33: the estimate in at most 5 minutes in one process


def table_row() -> dict:
    with open(ROOT / "evaluations" / "results" / "agents.csv", newline="") as f:
        return next(r for r in csv.DictReader(f) if r["agent"] == AGENT)


def one(task, policy, settings: dict, backend: str, workers: int) -> dict:
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.search import estimate_roa

    t = time.perf_counter()
    loop = GymClosedLoop(task, policy, n_envs=16, backend=backend, workers=workers)
    start_s = time.perf_counter() - t
    try:
        t, steps0 = time.perf_counter(), loop.env_steps
        est = estimate_roa(loop, grad="fd-forward", seed=0, **settings)
        wall = time.perf_counter() - t
        steps = loop.env_steps - steps0
        stepper = loop._pool._batched() if loop._pool is not None else None  # in this process only
    finally:
        loop.close()
    prof = est.profile
    return {"backend": backend, "workers": workers, "wall_s": wall, "start_s": start_s, "radius": est.radius,
            "r_lo": est.r_lo, "r_hi": est.r_hi, "rollouts": int(est.n_rollouts), "passes": int(prof["passes"]),
            "check": f"{est.check_failures}/{est.check_n}", "policy_s": float(prof.get("policy_s", 0.0)),
            "env_s": float(prof.get("env_s", 0.0)), "render_s": float(prof.get("render_s", 0.0)),
            "steps": int(steps), "stepper": getattr(stepper, "kind", None)}


def to_markdown(meta: dict, ref: dict, runs: list[dict]) -> str:
    lines = ["# The shipped cartpole pixel agent's ROA on rollout workers", "",
             f"`{AGENT}` on `cartpole-balance-pixels` (84x84 frames, 3 stacked, T = {meta['horizon']}), fd-forward, "
             f"seed 0, the agents table's budget `{meta['budget']}`, 16 env copies per worker. {meta['created_at']}, "
             f"{meta['cpus']} CPUs, load average {meta['load_avg_start']} at the start, {meta['load_avg_end']} at the "
             f"end; Ray {meta.get('ray') or '-'} (started in {meta.get('ray_init_s', 0):.1f} s, in no row). "
             f"Regenerate: `{meta['command']}`.", "",
             "| backend | workers | wall (s) | start (s) | under 5 min | rollouts (table's) | passes "
             "| radius [r_lo, r_hi] | check | radius and bracket as the agents table | env s (of which rendering) "
             "| policy s | ms per agent step, env + policy |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        same = (f"{r['radius']:.6g}", f"{r['r_lo']:.6g}", f"{r['r_hi']:.6g}") == (
            f"{float(ref['radius']):.6g}", f"{float(ref['r_lo']):.6g}", f"{float(ref['r_hi']):.6g}")
        lines.append(f"| {r['backend']} | {r['workers']} | {r['wall_s']:.1f} | {r['start_s']:.1f} | "
                     f"{'yes' if r['wall_s'] < GOAL_S else '**no**'} | {r['rollouts']} ({ref['n_rollouts']}) | "
                     f"{r['passes']} | {r['radius']:.6g} [{r['r_lo']:.6g}, {r['r_hi']:.6g}] | {r['check']} | "
                     f"{'yes' if same else '**no**'} | {r['env_s']:.0f} ({r.get('render_s', 0):.0f}) | "
                     f"{r['policy_s']:.0f} | {1e3 * (r['env_s'] + r['policy_s']) / max(1, r.get('steps', 0)):.2f} |")
    lines += ["", "env s: the estimate's seconds in env steps (the frames' rendering included, and in brackets the "
              "rendering alone, resets included), summed over the workers; policy s: in the policy's forward; the "
              "last column divides their sum by the agent steps taken."]
    lines += ["", f"The agents table's row (one process, `python evaluations/agents_table.py`): radius "
              f"{float(ref['radius']):.6g} [{float(ref['r_lo']):.6g}, {float(ref['r_hi']):.6g}], {ref['n_rollouts']} "
              f"rollouts, check {ref['check']}, {float(ref['wall_s']) - float(ref['return_wall_s']):.0f} s for the "
              "estimate (its wall time less the return episodes), on a machine under other load then.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="ray", choices=["ray", "process"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--inline", action="store_true", help="also run the estimate in this process, side by side")
    ap.add_argument("--render-only", action="store_true",
                    help="rewrite the table from the saved runs, running nothing, against the agents table's row now "
                         "(after `python evaluations/agents_table.py` has rerun it)")
    args = ap.parse_args(argv)
    if args.render_only:
        saved = json.loads(OUT.with_suffix(".json").read_text())
        saved["reference"] = table_row()
        print(write_results(OUT, saved, to_markdown(saved["meta"], saved["reference"], saved["runs"])))
        return
    from roa_gym.policies import load_policy
    from roa_gym.tasks import load_task

    torch.set_num_threads(1)
    meta = machine_meta(command="python evaluations/benchmarks/pixel_agent_wall.py " + " ".join(
        sys.argv[1:] if argv is None else argv))
    ref = table_row()
    budget = ast.literal_eval(ref["budget"])
    task = load_task(ref["task"])
    policy = load_policy(ROOT / "agents" / AGENT)
    settings = roa_settings(task, budget)
    if args.backend == "ray":
        import ray

        t = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        meta.update(ray_init_s=time.perf_counter() - t, ray=ray.__version__)
    runs = []
    try:
        for backend, workers in [(args.backend, args.workers)] + ([("inline", 1)] if args.inline else []):
            runs.append(one(task, policy, settings, backend, workers))
            r = runs[-1]
            print(f"{backend} x{workers}: {r['wall_s']:.1f} s, radius {r['radius']:.6g} [{r['r_lo']:.6g}, "
                  f"{r['r_hi']:.6g}], {r['rollouts']} rollouts", flush=True)
    finally:
        if args.backend == "ray":
            ray.shutdown()
    meta.update(load_avg_end=round(os.getloadavg()[0], 2), budget=budget,
                horizon=settings.get("horizon") or task.spec.horizon)
    print(write_results(OUT, {"meta": meta, "reference": ref, "runs": runs}, to_markdown(meta, ref, runs)))


if __name__ == "__main__":
    main()
