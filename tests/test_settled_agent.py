"""The settled two-pole state agent (issue 35): it loads through load_policy and, on the paper's protocol (T = 200,
delta = 0.1, C = I), settles at x_e (L_T(x_e) <= 0.1 delta) and from a small box around it."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "sac-cartpole-double-state-settled"
T, DELTA = 200, 0.1


@pytest.fixture(scope="module")
def loop():
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("cartpole-double-state")
    with GymClosedLoop(task, load_policy(BUNDLE), n_envs=4) as lp:
        yield lp


@pytest.mark.slow
def test_it_settles_at_the_equilibrium_within_the_papers_horizon(loop):
    out = loop.simulate(np.zeros((1, 6)), T, delta=DELTA)
    assert out.loss[0] <= 0.1 * DELTA, f"L_T(x_e) = {out.loss[0]:.4g} > 0.1 delta: not settled within T"


@pytest.mark.slow
def test_it_settles_from_a_small_box(loop):
    z = np.random.default_rng(0).normal(size=(4, 6))
    x0 = 0.002 * z / np.linalg.norm(z, axis=1, keepdims=True)  # C = I, inside the estimated radius (its card)
    out = loop.simulate(x0, T, delta=DELTA)
    assert not out.failed.any() and np.all(out.loss <= 0.5 * DELTA), f"losses {out.loss} from x0 = {x0.tolist()}"
