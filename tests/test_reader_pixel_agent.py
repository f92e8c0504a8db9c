"""The two-pole pixel reader agent (issue 35): it loads through load_policy; its reader reads the cart position and
the poles' sines off frames the task renders, at states it was not fitted on; and on the reproduce's protocol for
cartpole-double-pixels-fine (T = 200 physics steps = 50 agent steps at its action repeat 4, delta = 0.1, C = I) it
settles at x_e (L_T(x_e) <= 0.1 delta) and brings back starts from a small box. Every frame is rendered (at 3x, as
the task asks): 5 rollouts of 50 steps, one 4-row policy call a step."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "reader-cartpole-double-pixels"
TASK = "cartpole-double-pixels-fine"
DELTA = 0.1
T = math.ceil(200 / 4)  # the reproduce's CARTPOLE_T_PHYSICS over the task's action repeat


@pytest.fixture(scope="module")
def policy():
    from roa_gym.policies import load_policy

    return load_policy(BUNDLE)


def test_the_protocol_is_the_reproduces_and_the_task_renders_finer_frames():
    from roa_gym.reproduce.paper import CARTPOLE_DELTA, CARTPOLE_T_PHYSICS
    from roa_gym.tasks import load_task

    task = load_task(TASK)
    assert (DELTA, T) == (CARTPOLE_DELTA, math.ceil(CARTPOLE_T_PHYSICS / task.action_repeat))
    assert task.render["supersample"] == 3 and task.obs == "pixels"


def test_it_reads_positions_off_frames_it_was_not_fitted_on(policy):
    import torch

    from roa_gym.tasks import load_task

    task = load_task(TASK)
    rng = np.random.default_rng(123)  # the build fitted seeds 0 and 1
    x = np.zeros((6, task.spec.n))
    x[:, :3] = rng.uniform(-1, 1, (6, 3)) * [0.1, 0.04, 0.04]
    env = task.make_env()
    frames = np.stack([np.asarray(env.reset(options={"state": s})[0]) for s in x])
    env.close()
    with torch.no_grad():
        reads = policy.module.read(torch.as_tensor(frames)).numpy()
    truth = np.stack([x[:, 0], np.sin(x[:, 1]), np.sin(x[:, 1] + x[:, 2])], 1)
    for j in range(3):  # a reset pads the stack with the reset's own frame: each of the 3 frames reads the state
        err = np.abs(reads[:, 3 * j:3 * j + 3] - truth)
        assert err.max() < 0.005, f"frame {j}: read errors {err.max(0)} (the card's rms: about 0.001)"
    act = policy.act(frames)
    assert act.shape == (6, 1) and np.all(np.abs(act) <= 1)


@pytest.fixture(scope="module")
def loop(policy):
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    with GymClosedLoop(load_task(TASK), policy, n_envs=4, act_batch=4) as lp:
        yield lp


@pytest.mark.slow
def test_it_settles_at_the_equilibrium_within_the_papers_horizon(loop):
    out = loop.simulate(np.zeros((1, 6)), T, delta=DELTA)
    assert out.loss[0] <= 0.1 * DELTA, f"L_T(x_e) = {out.loss[0]:.4g} > 0.1 delta: not settled within T"


@pytest.mark.slow
def test_it_brings_back_starts_from_a_small_box(loop):
    z = np.random.default_rng(0).normal(size=(4, 6))
    x0 = 0.01 * z / np.linalg.norm(z, axis=1, keepdims=True)  # C = I, radius 0.01
    out = loop.simulate(x0, T, delta=DELTA)
    assert not out.failed.any() and np.all(out.loss <= 0.5 * DELTA), f"losses {out.loss} from x0 = {x0.tolist()}"
