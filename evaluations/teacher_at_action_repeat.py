"""ROA radius of a state agent on its task with a held action: the loop its pixel student runs.

A pixel task may hold each action k env steps (``[env] action_repeat``) while its distillation
teacher was trained and scored at k = 1. This puts the teacher on the student's loop, so the two
radii compare: same dynamics, same T in agent steps, same delta and norm.

    python evaluations/teacher_at_action_repeat.py                       # the cartpole pixel student's teacher
    python evaluations/teacher_at_action_repeat.py --agent agents/sac-cartpole-double-state \
        --task cartpole-double-state --repeat 4

Prints one line per budget (the agents table's pixel and state budgets).
"""

from __future__ import annotations

import argparse
import time

BUDGETS = {"pixel": {"restarts": 1, "steps": 2, "rtol": 0.1, "n_check": 16, "patience": 1},
           "state": {"restarts": 2, "steps": 5, "rtol": 0.05, "n_check": 64, "patience": 2}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="agents/sac-cartpole-balance-state")
    ap.add_argument("--task", default="cartpole-balance-state")
    ap.add_argument("--repeat", type=int, default=4, help="env steps per agent step")
    a = ap.parse_args()

    from roa_gym import estimate_roa, load_policy, load_task
    from roa_gym.rollout import GymClosedLoop

    policy = load_policy(a.agent)
    task = load_task(a.task, action_repeat=a.repeat)
    for name, budget in BUDGETS.items():
        t0 = time.perf_counter()
        with GymClosedLoop(task, policy, n_envs=16) as loop:
            est = estimate_roa(loop, p=task.attack.get("p", 2), horizon=task.spec.horizon, delta=task.spec.delta,
                               grad="fd-forward", seed=0, **budget)
        print(f"{a.agent} on {task.summary()}, {name} budget: {est.summary()} ({time.perf_counter() - t0:.0f} s)",
              flush=True)


if __name__ == "__main__":
    main()
