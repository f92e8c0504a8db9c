"""The settled one-pole pixel student (issue 35): it loads through load_policy and, on the reproduce's protocol for
cartpole-balance-pixels (T = 200 physics steps = 50 agent steps at its action repeat 4, delta = 0.1, C = I),
settles at x_e (L_T(x_e) <= 0.1 delta) and from a small box around it. Every frame is rendered: 5 rollouts of 50
steps, one 4-row policy call a step."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "distill-cartpole-balance-pixels"
DELTA = 0.1
T = math.ceil(200 / 4)  # the reproduce's CARTPOLE_T_PHYSICS over the task's action repeat


@pytest.fixture(scope="module")
def loop():
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-balance-pixels")
    assert task.action_repeat == 4 and task.obs == "pixels"
    with GymClosedLoop(task, load_policy(BUNDLE), n_envs=4, act_batch=4) as lp:
        yield lp


def test_the_protocol_is_the_reproduces():
    from roa_gym.reproduce.paper import CARTPOLE_DELTA, CARTPOLE_T_PHYSICS
    from roa_gym.tasks import load_task

    repeat = load_task("cartpole-balance-pixels").action_repeat
    assert (DELTA, T) == (CARTPOLE_DELTA, math.ceil(CARTPOLE_T_PHYSICS / repeat))


@pytest.mark.slow
def test_it_settles_at_the_equilibrium_within_the_papers_horizon(loop):
    out = loop.simulate(np.zeros((1, 4)), T, delta=DELTA)
    assert out.loss[0] <= 0.1 * DELTA, f"L_T(x_e) = {out.loss[0]:.4g} > 0.1 delta: not settled within T"


@pytest.mark.slow
def test_it_settles_from_a_small_box(loop):
    z = np.random.default_rng(0).normal(size=(4, 4))
    x0 = 0.01 * z / np.linalg.norm(z, axis=1, keepdims=True)  # C = I, radius 0.01 (its README: starts at 0.01, 0.03)
    out = loop.simulate(x0, T, delta=DELTA)
    assert not out.failed.any() and np.all(out.loss <= 0.5 * DELTA), f"losses {out.loss} from x0 = {x0.tolist()}"
