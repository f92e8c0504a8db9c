"""A state agent on its task with a held action: the loop its pixel student runs.

A pixel task may hold each action k env steps (``[env] action_repeat``) while its distillation
teacher was trained and scored at k = 1. This puts the teacher on the student's loop, so the two
compare: same dynamics, same T in agent steps, same delta and norm. It prints

- how many of ``--starts`` states drawn uniformly from ``x_e +/- --half-width`` (default: the
  distill recipe's DAgger resets) the agent brings within delta by T, at k = 1 and at k;
- the ROA radius at k, at the agents table's pixel and state budgets.

    python evaluations/teacher_at_action_repeat.py                       # the cartpole pixel student's teacher
    python evaluations/teacher_at_action_repeat.py --agent agents/sac-cartpole-double-state \
        --task cartpole-double-state --half-width 0.1,0.05,0.05,0.1,0.1,0.1
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from agents_table import PIXEL_BUDGET, STATE_BUDGET


def recoveries(task, policy, half_width, starts: int, seed: int = 0) -> int:
    """Starts uniform in x_e +/- half_width that end within delta of x_e at T (the ROA criterion)."""
    from roa_gym.rollout import GymClosedLoop

    rng = np.random.default_rng(seed)
    x0 = task.spec.xe + rng.uniform(-1, 1, size=(starts, task.spec.n)) * np.asarray(half_width, float)
    with GymClosedLoop(task, policy, n_envs=min(starts, 16)) as loop:
        out = loop.simulate(x0, task.spec.horizon, delta=task.spec.delta)
    return int(starts - out.failed.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="agents/sac-cartpole-balance-state")
    ap.add_argument("--task", default="cartpole-balance-state")
    ap.add_argument("--repeat", type=int, default=4, help="env steps per agent step")
    ap.add_argument("--half-width", default="0.5,0.3,0.5,0.5",
                    help="comma-separated start box half-widths (default: distill-cartpole-balance-pixels' resets)")
    ap.add_argument("--starts", type=int, default=32)
    ap.add_argument("--no-roa", action="store_true", help="count recoveries only")
    a = ap.parse_args()

    from roa_gym import estimate_roa, load_policy, load_task
    from roa_gym.rollout import GymClosedLoop

    policy = load_policy(a.agent)
    half_width = [float(v) for v in a.half_width.split(",")]
    for k in sorted({1, a.repeat}):
        task = load_task(a.task, action_repeat=k)
        n = recoveries(task, policy, half_width, a.starts)
        print(f"{a.agent} on {task.summary()}, T={task.spec.horizon}: recovers from {n} of {a.starts} starts "
              f"in x_e +/- {half_width}", flush=True)
    if a.no_roa:
        return
    task = load_task(a.task, action_repeat=a.repeat)
    for name, budget in (("pixel", PIXEL_BUDGET), ("state", STATE_BUDGET)):
        t0 = time.perf_counter()
        with GymClosedLoop(task, policy, n_envs=16) as loop:
            est = estimate_roa(loop, p=task.attack.get("p", 2), horizon=task.spec.horizon, delta=task.spec.delta,
                               grad="fd-forward", seed=0, **budget)
        print(f"{a.agent} on {task.summary()}, {name} budget: {est.summary()} ({time.perf_counter() - t0:.0f} s)",
              flush=True)


if __name__ == "__main__":
    main()
