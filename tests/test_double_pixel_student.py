"""The two-pole pixel student (issue 35): it loads through load_policy and, on the task's own protocol for
cartpole-double-pixels (T = 125 agent steps, delta = 0.25, the task's C), brings back every one of the first 4 of the
16 starts at 2% of the C-scaled box that its README reports (rng seed 0): it 16 of 16, at 0.002-0.189, these 4 at
0.015-0.141 (median 0.056), and they end nearer x_e than delta asks: their median loss is at most 0.1. The student
before it (agents/warm-starts/distill-cartpole-double-pixels-phase6: 15 of 16, its failure draw 14) brings these 4
back too, but at 0.12-0.18 (median 0.138), so the median bound is what tells the two apart. Every frame is rendered:
4 rollouts of 125 steps, one 4-row policy call a step."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "distill-cartpole-double-pixels"


def task_protocol_starts(spec, n_draws: int = 16, radius: float = 0.02) -> np.ndarray:
    """The README's starts: n_draws directions (seed 0) at `radius` of the C-scaled box around x_e."""
    z = np.random.default_rng(0).normal(size=(n_draws, spec.n))
    z *= radius / np.linalg.norm(z, axis=1, keepdims=True)
    return spec.xe + np.linalg.solve(spec.check_C(None), z.T).T


def rollout_losses(folder: pathlib.Path, n_starts: int = 4):
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-double-pixels")
    assert task.obs == "pixels"
    spec = task.spec
    x0 = task_protocol_starts(spec)[:n_starts]
    with GymClosedLoop(task, load_policy(folder), n_envs=len(x0), act_batch=4) as loop:
        out = loop.simulate(x0, spec.horizon, delta=spec.delta)
    return x0, out, spec


@pytest.mark.slow
def test_it_brings_back_the_first_four_task_protocol_starts_near_x_e():
    x0, out, spec = rollout_losses(BUNDLE)
    assert not out.failed.any() and np.all(out.loss <= spec.delta), (
        f"losses {out.loss} > delta {spec.delta} at T = {spec.horizon} from x0 = {x0.tolist()}"
    )
    assert np.median(out.loss) <= 0.4 * spec.delta, f"losses {out.loss}: not nearer x_e than the old student's"
