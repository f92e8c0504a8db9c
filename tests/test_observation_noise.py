"""roa_gym.policies.ObservationNoise: a policy acting on a noisy read of its observation (sensor-noise tolerance by
simulation), on a shipped linear bundle whose actions are L obs, clipped."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from roa_gym.policies import ObservationNoise, load_policy

REPO = pathlib.Path(__file__).resolve().parents[1]
AGENT = REPO / "agents" / "lqr-cartpole-double-positions"  # 15 observation entries


@pytest.fixture(scope="module")
def policy():
    return load_policy(AGENT)


def _obs(rows: int = 4) -> np.ndarray:
    return np.random.default_rng(7).normal(scale=0.01, size=(rows, 15))


@pytest.mark.parametrize("entries, cols", [(None, np.arange(15)), (3, np.arange(12, 15)), ([0, 5, 10], [0, 5, 10])])
def test_noise_lands_on_the_chosen_entries_drawn_from_its_seed(policy, entries, cols):
    obs = _obs()
    noisy = ObservationNoise(policy, 0.02, entries=entries, seed=3)
    want = obs.copy()
    want[:, cols] += 0.02 * np.random.default_rng(3).normal(size=(4, len(cols)))
    np.testing.assert_array_equal(noisy.act(obs), policy.act(want))
    # the next call draws afresh (a random loop), and the caller's batch is not touched
    assert not np.array_equal(noisy.act(obs), policy.act(want))
    np.testing.assert_array_equal(obs, _obs())


def test_zero_noise_is_the_policy_itself(policy):
    obs = _obs()
    np.testing.assert_array_equal(ObservationNoise(policy, 0.0).act(obs), policy.act(obs))
    assert ObservationNoise(policy, 0.1).observation_space == policy.observation_space


@pytest.mark.parametrize("kwargs, match", [
    ({"std": -0.1}, "expected a finite std >= 0"),
    ({"std": float("nan")}, "expected a finite std >= 0"),
    ({"std": 0.1, "entries": 0}, r"expected entries >= 1"),
    ({"std": 0.1, "entries": True}, "expected entries None, a positive int or a sequence"),
])
def test_bad_settings_are_refused_in_one_line(policy, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ObservationNoise(policy, **kwargs)


def test_entries_beyond_the_observation_and_bad_batches_name_the_fix(policy):
    with pytest.raises(ValueError, match="expected entries <= the observation's 15 entries, actual value: 16"):
        ObservationNoise(policy, 0.1, entries=16).act(_obs())
    with pytest.raises(ValueError, match="expected indices within the observation's 15 entries"):
        ObservationNoise(policy, 0.1, entries=[3, 15]).act(_obs())
    with pytest.raises(ValueError, match=r"expected an observation batch of shape \(B, d\), actual shape: \(15,\)"):
        ObservationNoise(policy, 0.1).act(_obs()[0])
    with pytest.raises(TypeError, match="load one with roa_gym.policies.load_policy"):
        ObservationNoise(lambda x: x, 0.1)


def test_a_stateful_policy_stays_stateful_and_is_reset_through_the_wrapper(tmp_path):
    """A policy with an internal frame stack (stateful: the rollout engine resets it per rollout) keeps that through
    the wrapper: without it the second rollout would start on the first one's history. An untrained SB3 PPO on 2
    stacked Pendulum-v1 frames, in a bundle that stacks the env's single frames."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    from roa_gym.bundles import save_bundle

    venv = VecFrameStack(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), 2)
    save_bundle(tmp_path / "b", PPO("MlpPolicy", venv, seed=0), task="Pendulum-v1", frame_stack=2)
    inner = load_policy(tmp_path / "b")
    noisy = ObservationNoise(inner, 0.0)
    assert inner.stateful and noisy.stateful
    obs = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.5]])
    first = noisy.act(obs)
    assert not np.array_equal(noisy.act(obs), first)  # the stack now holds two frames, not a zero pad
    noisy.reset()
    np.testing.assert_array_equal(noisy.act(obs), first)
    assert not ObservationNoise(load_policy(AGENT), 0.1).stateful
