"""The two-pole pixel reader agent (issue 35): it loads through load_policy, its task renders finer frames, and its
reader reads the cart position and the poles' sines off frames the task renders, at states it was not fitted on.
That it settles: tests/test_settled_agents.py."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "reader-cartpole-double-pixels"
TASK = "cartpole-double-pixels-fine"


@pytest.fixture(scope="module")
def policy():
    from roa_gym.policies import load_policy

    return load_policy(BUNDLE)


def test_the_task_renders_finer_frames():
    from roa_gym.tasks import load_task

    task = load_task(TASK)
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


def test_evaluating_it_on_the_plain_frames_warns_that_they_are_not_its_own(caplog):
    """The same observation shape on cartpole-double-pixels, but frames rendered at 1x: the plan says so in one line
    naming the setting and the card's task; on its own task it says nothing."""
    import logging

    from roa_gym.evaluate import plan_evaluation

    with caplog.at_level(logging.WARNING, logger="roa_gym.evaluate"):
        plan_evaluation(str(BUNDLE), "cartpole-double-pixels")
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(lines) == 1 and "supersample: trained 3, task None" in lines[0] and TASK in lines[0], lines
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="roa_gym.evaluate"):
        plan_evaluation(str(BUNDLE), TASK)
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]
