"""One pixel estimate on each rollout backend, side by side in one run: in this process, 2 worker processes, 1 and
2 Ray actors.

    python evaluations/benchmarks/rollout_backends.py [--repeats 3]

The estimate: task ``cartpole-balance-pixels`` (84x84 frames, 3 stacked, each action held 4 physics steps, T = 125)
with the shipped pixel agent ``agents/distill-cartpole-balance-pixels``, fd-forward, at a fixed small budget
(``BUDGET``: restarts=1, steps=2, rtol=0.2, n_check=0, probes=8, invariant off; not the state budget). One plan
(the policy loaded once here), then per backend and repeat: the loop is built (its workers started; timed apart as
``start_s``: processes spawned, each loading the policy from its checkpoint) and the estimate runs (``wall_s``). A
local Ray with 2 CPUs is started once first (timed as ``ray_init_s``, in no row).

Reported per backend: medians over the repeats of the wall time and the start-up time, rollouts, simulate calls,
env steps and frames rendered (one per reset and one per step of a running copy: ``env_steps + rollouts``), the
ratio of wall time to in-process, and whether radius, bracket and rollout count equal the in-process ones. The
costs for a scaling model: wall seconds per frame and per rollout on each backend, the in-process split of a
frame's cost (``env_s``: physics and rendering; ``policy_s``: the CNN on a padded 64-row block each step), and the
overhead per simulate call of a backend against in-process ``(wall - wall_inline) / calls``. Worker clocks are
summed over workers. Writes ``evaluations/results/rollout_backends.{json,md}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.evaluate import plan_evaluation  # noqa: E402
from roa_gym.search import estimate_roa  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "evaluations" / "results" / "rollout_backends"
AGENT = str(ROOT / "agents" / "distill-cartpole-balance-pixels")
TASK = "cartpole-balance-pixels"
BUDGET = {"restarts": 1, "steps": 2, "rtol": 0.2, "n_check": 0, "probes": 8, "invariant": False}
#: (label, backend, workers)
MODES = [("in-process", "inline", 1), ("2 processes", "process", 2), ("1 Ray actor", "ray", 1),
         ("2 Ray actors", "ray", 2)]


def plan_for(plan, backend: str, workers: int):
    """The plan with its rollouts on ``workers`` workers of ``backend``, the loaded policy and every other setting
    kept (they live in the plan's one resolved store)."""
    evaluation = dataclasses.replace(plan.evaluation, backend=backend, workers=workers)
    return dataclasses.replace(plan, resolved=dataclasses.replace(plan.resolved, evaluation=evaluation))


def one(plan, backend: str, workers: int) -> dict:
    plan = plan_for(plan, backend, workers)
    t = time.perf_counter()
    loop = plan.loop()
    start_s = time.perf_counter() - t
    try:
        t = time.perf_counter()
        est = estimate_roa(loop, plan.job_config(plan.settings["norms"][0]))
        wall = time.perf_counter() - t
        steps = int(loop.env_steps)
    finally:
        loop.close()
    prof = est.profile
    return {"wall_s": wall, "start_s": start_s, "rollouts": int(est.n_rollouts), "calls": int(prof["passes"]),
            "env_steps": steps, "frames": steps + int(est.n_rollouts), "policy_s": float(prof.get("policy_s", 0.0)),
            "env_s": float(prof.get("env_s", 0.0)), "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi,
            "batch_sizes": {str(k): int(v) for k, v in prof.get("batch_sizes", {}).items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=None, help="a shorter T, for a smoke test of this script only")
    ap.add_argument("--render-only", action="store_true",
                    help=f"rewrite the table from the runs saved in {OUT.relative_to(ROOT)}.json, running nothing")
    a = ap.parse_args()
    if a.render_only:
        saved = json.loads(OUT.with_suffix(".json").read_text())
        report(saved["meta"], saved["runs"])
        return
    torch.set_num_threads(1)
    start = machine_meta()
    import ray

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray_init_s = time.perf_counter() - t
    plan = plan_evaluation(AGENT, TASK, episodes=0, grad="fd-forward", horizon=a.horizon, **BUDGET)
    runs: dict[str, list[dict]] = {label: [] for label, _, _ in MODES}
    try:
        for r in range(a.repeats):
            for label, backend, workers in MODES:
                got = one(plan, backend, workers)
                runs[label].append(got)
                print(f"repeat {r} {label}: {got['wall_s']:.1f} s (+{got['start_s']:.1f} s start), "
                      f"{got['rollouts']} rollouts, {got['frames']} frames, radius {got['radius']:.6g}", flush=True)
    finally:
        ray.shutdown()
    meta = {**start, "command": "python evaluations/benchmarks/rollout_backends.py"
            + (f" --repeats {a.repeats}" if a.repeats != 3 else "")
            + (f" --horizon {a.horizon}" if a.horizon else ""), "repeats": a.repeats,
            "horizon": plan.job_config(plan.settings["norms"][0]).horizon, "load_avg_end": round(os.getloadavg()[0], 2),
            "agent": "agents/distill-cartpole-balance-pixels", "task": TASK, "budget": BUDGET, "ray_init_s": ray_init_s,
            "ray": ray.__version__}
    report(meta, runs)


def report(meta: dict, runs: dict[str, list[dict]]) -> None:
    """The medians, ratios and costs of the runs; writes the JSON (meta and runs included) and the table."""
    med = {label: {k: statistics.median(x[k] for x in rs) for k in ("wall_s", "start_s", "policy_s", "env_s")}
           for label, rs in runs.items()}
    first = {label: rs[0] for label, rs in runs.items()}
    ref = first["in-process"]
    ident = ("radius", "r_lo", "r_hi", "rollouts")
    same = {label: all(tuple(x[k] for k in ident) == tuple(ref[k] for k in ident) for x in rs)
            for label, rs in runs.items()}
    base = med["in-process"]["wall_s"]
    costs = {}
    for label, _, _ in MODES:
        f = first[label]
        costs[label] = {"wall_per_frame_ms": 1e3 * med[label]["wall_s"] / f["frames"],
                        "wall_per_rollout_s": med[label]["wall_s"] / f["rollouts"],
                        "overhead_per_call_ms": 1e3 * (med[label]["wall_s"] - base) / f["calls"]}
    inline = med["in-process"]
    T = int(meta["horizon"])
    # every copy ran all T steps (no early stop) and every call had at most 64 rows: one policy block per step
    full = ref["frames"] == ref["rollouts"] * (T + 1) and max(int(k) for k in ref.get("batch_sizes") or {"1": 1}) <= 64
    split = {"env_per_frame_ms": 1e3 * inline["env_s"] / ref["frames"],
             "policy_per_copy_step_ms": 1e3 * inline["policy_s"] / (ref["frames"] - ref["rollouts"]),
             "policy_per_block_ms": 1e3 * inline["policy_s"] / (ref["calls"] * T) if full else None,
             "policy_per_rollout_s": inline["policy_s"] / ref["rollouts"],
             "env_per_rollout_s": inline["env_s"] / ref["rollouts"], "rows_per_call": ref["rollouts"] / ref["calls"]}
    ray_init_s, repeats = meta["ray_init_s"], meta["repeats"]
    rows = []
    for label, _, _ in MODES:
        f, m, c = first[label], med[label], costs[label]
        rows.append(f"| {label} | {m['wall_s']:.1f} | {m['wall_s'] / base:.2f} | {m['start_s']:.1f} | "
                    f"{f['rollouts']} | {f['calls']} | {f['frames']} | {c['wall_per_frame_ms']:.1f} | "
                    f"{c['wall_per_rollout_s']:.2f} | "
                    f"{c['overhead_per_call_ms']:+.0f} | {m['policy_s']:.1f} | {m['env_s']:.1f} | "
                    f"{f['radius']:.6g} [{f['r_lo']:.6g}, {f['r_hi']:.6g}] | {'yes' if same[label] else '**no**'} |")
    md = "\n".join([
        "# One pixel estimate per rollout backend",
        "",
        f"`{TASK}` with `agents/distill-cartpole-balance-pixels`, fd-forward, T = {meta['horizon']}, at a fixed "
        f"small budget ({', '.join(f'{k}={v}' for k, v in BUDGET.items())}). {meta['created_at']}, "
        f"{meta['cpus']} CPUs, load average {meta['load_avg_start']} at the start, {meta['load_avg_end']} at the end; "
        f"Ray {meta['ray']} "
        f"(local, 2 CPUs, started in {ray_init_s:.1f} s, in no row); median of {repeats} run(s). "
        f"Regenerate: `{meta['command']}`.",
        "",
        "Wall: the estimate alone; start: building the loop (workers spawned, each loading the policy from its "
        "checkpoint; in-process: the plan's policy, already loaded). Frames: one per reset and per step of a running "
        "copy (env steps + rollouts). Overhead per call: "
        "(wall - in-process wall) / simulate calls. Policy and env seconds: the workers' clocks, summed.",
        "",
        "| backend | wall (s) | ratio to in-process | start (s) | rollouts | simulate calls | frames | wall per frame "
        "(ms) | wall per rollout (s) | overhead per call (ms) | policy (s) | env (s) | radius [r_lo, r_hi] | "
        "same as in-process |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"In-process costs: env (physics and rendering) {split['env_per_frame_ms']:.1f} ms per frame and "
        f"{split['env_per_rollout_s']:.2f} s per rollout; policy {split['policy_per_rollout_s']:.2f} s per rollout, "
        f"{split['policy_per_copy_step_ms']:.1f} ms per step of one copy"
        + (f", {split['policy_per_block_ms']:.1f} ms per call on its padded 64-row block (one per lockstep step; "
           f"{split['rows_per_call']:.1f} rows per simulate call on average)" if split["policy_per_block_ms"] else "")
        + ". Each worker calls the policy on its own padded block, so a call of B <= 64 rows on w workers costs "
          "min(w, B) blocks per step: with few rows per call the policy seconds grow with the workers (the policy "
          "column, summed over the workers).",
    ])
    print(write_results(OUT, {"meta": meta, "runs": runs, "median": med, "same_as_in_process": same, "costs": costs,
                              "in_process_split": split}, md))


if __name__ == "__main__":
    main()
