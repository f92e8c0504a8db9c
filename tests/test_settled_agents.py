"""The settled cartpole agents of the reproduce's rows (issue 35): each loads through load_policy and, on the
reproduce's protocol (T = 200 physics steps, divided by the task's action repeat; delta = 0.1; C = I), settles at
x_e (L_T(x_e) <= 0.1 delta, the bar of roa_gym.reproduce.cartpole.SETTLED_SHARE) and brings back 4 starts from a
small sphere around it within half of delta. Pixel agents render every frame: 5 rollouts of 50 steps, one 4-row
policy call a step."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

#: (bundle, task, radius of the small sphere: inside each agent's estimated radius, its card)
AGENTS = [("sac-cartpole-double-state-settled", "cartpole-double-state", 0.002),
          ("distill-cartpole-balance-pixels", "cartpole-balance-pixels", 0.01),
          ("reader-cartpole-double-pixels", "cartpole-double-pixels-fine", 0.01)]


@pytest.fixture(scope="module", params=AGENTS, ids=[a[0] for a in AGENTS])
def agent(request):
    from roa_gym.policies import load_policy
    from roa_gym.reproduce.cartpole import SETTLED_SHARE
    from roa_gym.reproduce.paper import CARTPOLE_DELTA, cartpole_horizon
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    bundle, task_name, r = request.param
    task = load_task(task_name)
    T = cartpole_horizon(task)
    with GymClosedLoop(task, load_policy(REPO / "agents" / bundle), n_envs=4, act_batch=4) as lp:
        yield lp, T, CARTPOLE_DELTA, SETTLED_SHARE * CARTPOLE_DELTA, r


@pytest.mark.slow
def test_it_settles_at_the_equilibrium_within_the_papers_horizon(agent):
    loop, T, delta, bar, _ = agent
    out = loop.simulate(np.zeros((1, loop.spec.n)), T, delta=delta)
    assert out.loss[0] <= bar, f"L_T(x_e) = {out.loss[0]:.4g} > {bar:g} (0.1 delta): not settled within T = {T}"


@pytest.mark.slow
def test_it_brings_back_starts_from_a_small_sphere(agent):
    loop, T, delta, _, r = agent
    z = np.random.default_rng(0).normal(size=(4, loop.spec.n))
    x0 = r * z / np.linalg.norm(z, axis=1, keepdims=True)
    out = loop.simulate(x0, T, delta=delta)
    assert not out.failed.any() and np.all(out.loss <= 0.5 * delta), f"losses {out.loss} from x0 = {x0.tolist()}"
