"""How much velocity-reading error the two-pole teacher tolerates: the student's budget for perception error.

The pixel student reads the state off three stacked frames, the rates worst (held-out R^2 about 0.8-0.9 for the
poles' angular velocities). This runs the state teacher with i.i.d. Gaussian noise of each given std added to the
velocity entries of its observation (cart m/s, poles rad/s) at every step, from the starts of
``tests/test_agents.py::test_agent_stabilises_near_the_equilibrium`` (rng seed 0, ``--frac`` of the C-scaled box;
the first 4 are the test's), and prints how many end within the task's delta at its horizon.

    python agents/warm-starts/teacher_velocity_noise.py --noise 0 0.05 0.1 0.2
"""

from __future__ import annotations

import argparse

import numpy as np

from roa_gym.policies import ObservationNoise, load_policy
from roa_gym.rollout import GymClosedLoop
from roa_gym.tasks import load_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="agents/sac-cartpole-double-state-r4")
    ap.add_argument("--task", default="cartpole-double-state-r4")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2])
    ap.add_argument("--frac", type=float, default=0.02, help="start radius, a fraction of the C-scaled box")
    ap.add_argument("--n", type=int, default=8, help="starts")
    a = ap.parse_args()
    task, policy = load_task(a.task), load_policy(a.agent)
    spec = task.spec
    n_vel = spec.n // 2  # dm_control cartpole: the velocity block (cart, poles) ends the observation
    z = np.random.default_rng(0).normal(size=(a.n, spec.n))
    z *= a.frac / np.linalg.norm(z, axis=1, keepdims=True)
    x0 = spec.xe + np.linalg.solve(spec.check_C(None), z.T).T
    for std in a.noise:
        with GymClosedLoop(task, ObservationNoise(policy, std, entries=n_vel, seed=1), n_envs=min(a.n, 8)) as loop:
            out = loop.simulate(x0, spec.horizon, delta=spec.delta)
        print(f"velocity noise std {std:g}: {int((~out.failed).sum())} of {a.n} within delta {spec.delta} at "
              f"T = {spec.horizon}; losses {np.round(out.loss, 3).tolist()}")


if __name__ == "__main__":
    main()
