"""The two-pole pixel student (issue 35): it loads through load_policy and, on the task's own protocol for
cartpole-double-pixels (T = 125 agent steps, delta = 0.25, the task's C), brings back draws 3 and 4 of the 16 starts
at 2% of the C-scaled box that its README reports (rng seed 0; draws 1 and 2 are tests/test_agents.py's
test_agent_stabilises_near_the_equilibrium): it brings back 16 of 16, at 0.002-0.189, these two at 0.021 and 0.141,
nearer x_e than delta asks (their median at most 0.4 delta). The student before it
(agents/warm-starts/distill-cartpole-double-pixels-phase6: 15 of 16, its failure draw 14) brings them back too, but at
0.155 and 0.119 (median 0.137), so the median bound is what tells the two apart. Every frame is rendered: 2
rollouts of 125 steps, one 4-row policy call a step. The last tests check the linear teachers on the positions:
agents/lqr-cartpole-double-positions (of the student's phase 9, agents/warm-starts) and its read-noise design."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "distill-cartpole-double-pixels"


def task_protocol_starts(spec, n_draws: int = 16, radius: float = 0.02, C=None) -> np.ndarray:
    """The README's starts: n_draws directions (seed 0) at `radius` of the C-scaled box around x_e (C: the task's
    unless given)."""
    z = np.random.default_rng(0).normal(size=(n_draws, spec.n))
    z *= radius / np.linalg.norm(z, axis=1, keepdims=True)
    return spec.xe + np.linalg.solve(spec.check_C(C), z.T).T


def rollout_losses(folder: pathlib.Path, draws: slice = slice(2, 4)):
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-double-pixels")
    assert task.obs == "pixels"
    spec = task.spec
    x0 = task_protocol_starts(spec)[draws]
    with GymClosedLoop(task, load_policy(folder), n_envs=len(x0), act_batch=4) as loop:
        out = loop.simulate(x0, spec.horizon, delta=spec.delta)
    return x0, out, spec


@pytest.mark.slow
def test_it_brings_back_two_task_protocol_starts_near_x_e():
    x0, out, spec = rollout_losses(BUNDLE)
    assert not out.failed.any() and np.all(out.loss <= spec.delta), (
        f"losses {out.loss} > delta {spec.delta} at T = {spec.horizon} from x0 = {x0.tolist()}"
    )
    assert np.median(out.loss) <= 0.4 * spec.delta, f"losses {out.loss}: not nearer x_e than the old student's"


@pytest.mark.parametrize("teacher", ["lqr-cartpole-double-positions", "lqr-cartpole-double-positions-robust"])
def test_the_positions_teacher_settles_from_small_starts_and_brings_back_the_tasks(teacher):
    """The linear teachers on the positions of the last 3 agent steps (agents/lqr-cartpole-double-positions and its
    read-noise design, -robust): from 15 starts at C = I radius 0.02 (the reproduce's protocol, T = 50, delta = 0.1)
    each ends within 0.1 delta at the median and within delta for every one, and brings back all 16 of the
    task-protocol starts."""
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-double-positions-r4")
    spec = task.spec
    near = task_protocol_starts(spec, 15, C=np.eye(spec.n))
    with GymClosedLoop(task, load_policy(REPO / "agents" / teacher), n_envs=4) as loop:
        small = loop.simulate(near, 50, delta=0.1)
        own = loop.simulate(task_protocol_starts(spec), spec.horizon, delta=spec.delta)
    assert np.median(small.loss) <= 0.01 and not small.failed.any(), f"losses {np.round(small.loss, 4)}"
    assert not own.failed.any(), f"task-protocol losses {np.round(own.loss, 3)} (delta {spec.delta})"


def test_the_read_noise_design_keeps_its_loop_near_x_e_where_the_plain_one_wanders():
    """Why the -robust teacher exists: with read errors of std 0.001 on every entry (about what the two-pole pixel
    student's phase 9 misreads), the plain design's loss from x_e reaches past 0.2 (twice the reproduce's delta, 0.1)
    over 100 agent steps (0.21-0.32 over noise seeds 1-6), the read-noise design's stays under 0.1 (0.02-0.08)."""
    from roa_gym.policies import ObservationNoise, load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-double-positions-r4")
    xe = np.asarray(task.spec.xe, float)[None]
    worst = {}
    for teacher in ("lqr-cartpole-double-positions", "lqr-cartpole-double-positions-robust"):
        noisy = ObservationNoise(load_policy(REPO / "agents" / teacher), 0.001, seed=1)
        with GymClosedLoop(task, noisy, n_envs=1) as loop:
            worst[teacher] = float(loop.rollout(xe, 100, tail_from=1).tail[0])
    assert worst["lqr-cartpole-double-positions"] > 0.2 and worst["lqr-cartpole-double-positions-robust"] < 0.1, worst
