"""Benchmark: what an agent step of the cartpole pixel closed loop costs, by frame setting and stepping, side by side.

    python evaluations/benchmarks/pixel_step.py [--rounds 5] [--rows 16] [--horizon 125]

The shipped pixel agent (``agents/distill-cartpole-balance-pixels``) closes the loop of ``cartpole-balance-pixels``
(84x84 frames, 3 stacked, each action held 4 physics steps) from the same ``--rows`` starts near x_e for
``--horizon`` agent steps, in one :class:`roa_gym.rollout.GymClosedLoop` per side (16 env copies, one process, one
torch thread):

- **256 frames, env-stepped**: the frames the task rendered before issue 33 (a 256 shadow map, the skybox and the
  floor's reflection; ``render`` override), every copy stepped through its wrappers (``batched=False``);
- **plain frames, env-stepped**: the task's frames (no shadows, skybox or reflection), stepped through the wrappers;
- **plain frames, batched**: the same, stepped by :mod:`roa_gym.batched_mujoco`'s pixel stepper (the default).

Rounds interleave the sides; each side's seconds per agent step (the loop's own clock: env steps with their
rendering, the rendering alone, the policy) are medians over the rounds. The two plain sides must give the same
rollout bit for bit (checked: states, actions, returns). Writes ``evaluations/results/pixel_step.{json,md}``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "evaluations" / "results" / "pixel_step"
AGENT = "distill-cartpole-balance-pixels"
TASK = "cartpole-balance-pixels"
BEFORE = {"shadowsize": 256, "skybox": None, "reflection": None}
SIDES = (("256 frames, env-stepped", BEFORE, False), ("plain frames, env-stepped", None, False),
         ("plain frames, batched", None, True))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--rows", type=int, default=16)
    ap.add_argument("--horizon", type=int, default=125)
    args = ap.parse_args(argv)
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    torch.set_num_threads(1)
    meta = machine_meta(command=" ".join(["python evaluations/benchmarks/pixel_step.py",
                                          *(sys.argv[1:] if argv is None else argv)]),
                        rounds=args.rounds, rows=args.rows, horizon=args.horizon)
    policy = load_policy(ROOT / "agents" / AGENT)
    loops, stepper = {}, {}
    for label, render, batched in SIDES:
        task = load_task(TASK, **({"render": render} if render else {}))
        loops[label] = GymClosedLoop(task, policy, n_envs=16, batched=batched)
    spec = load_task(TASK).spec
    x0 = spec.xe + 0.05 * np.random.default_rng(0).uniform(-1, 1, (args.rows, spec.n))
    per: dict[str, dict[str, list[float]]] = {label: {"wall": [], "env": [], "render": [], "policy": []}
                                               for label, _, _ in SIDES}
    last = {}
    try:
        for label, _, _ in SIDES:  # warm up: every copy's GL context, the policy's first call
            loops[label].rollout(x0, 3)
        for _ in range(args.rounds):
            for label, _, _ in SIDES:
                loop = loops[label]
                t0, steps0, t = loop.timing(), loop.env_steps, time.perf_counter()
                last[label] = loop.rollout(x0, args.horizon, return_trajectories=True)
                wall = time.perf_counter() - t
                t1, steps = loop.timing(), loop.env_steps - steps0
                per[label]["wall"].append(wall / steps)
                for k in ("env", "render", "policy"):
                    per[label][k].append((t1[f"{k}_s"] - t0[f"{k}_s"]) / steps)
        for label, _, _ in SIDES:
            b = loops[label]._pool._batched()
            stepper[label] = getattr(b, "kind", None)
    finally:
        for loop in loops.values():
            loop.close()
    a, b = last[SIDES[1][0]], last[SIDES[2][0]]
    same = all(np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
               for f in ("final", "states", "actions", "returns", "diverged", "steps"))
    med = {label: {k: 1e3 * statistics.median(v) for k, v in d.items()} for label, d in per.items()}
    ref = med[SIDES[0][0]]["wall"]
    rows = [{"side": label, "stepper": stepper[label], **{f"{k}_ms": v for k, v in med[label].items()},
             "speedup": ref / med[label]["wall"]} for label, _, _ in SIDES]
    lines = ["# An agent step of the cartpole pixel closed loop, by frame setting and stepping", "",
             f"`{AGENT}` on `{TASK}` (84x84 frames, 3 stacked, 4 physics steps per agent step), {args.rows} rows from "
             f"the same starts near x_e, {args.horizon} agent steps, one process, one torch thread; medians of "
             f"{args.rounds} interleaved rounds. {meta['created_at']}, {meta['cpus']} CPUs, load average "
             f"{meta['load_avg_start']} at the start. Regenerate: `{meta['command']}`.", "",
             "| side | stepper | ms per agent step (wall) | env | rendering (resets included) | policy "
             "| speed-up against the 256 frames |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['side']} | {r['stepper'] or 'each env'} | {r['wall_ms']:.2f} | {r['env_ms']:.2f} | "
                     f"{r['render_ms']:.2f} | {r['policy_ms']:.2f} | **{r['speedup']:.2f}x** |")
    lines += ["", f"The plain sides give the same rollouts bit for bit (states, actions, returns): "
              f"{'yes' if same else '**no**'}. An agent step's env time is its frame (rendered once per agent step) "
              "and 4 physics steps with the env machinery around them; the batched stepper keeps the frame and "
              "drops most of the machinery. Frames of the two settings differ, so each agent is evaluated on the "
              "frames it was trained on (the task's); the 256 side only prices the old frames.", ""]
    print(write_results(OUT, {"meta": meta, "rows": rows, "same_bits": same}, "\n".join(lines)))


if __name__ == "__main__":
    main()
