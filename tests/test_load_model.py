"""``roa_gym.load_model``: the shipped rl-zoo checkpoints (old gym pickles) as trainable SB3 models.

``SAC.load`` of the zoo's SAC fails ("No module named 'gym'"); ``load_model`` reads the same zip through the safe
loader, and ``model.learn(..., callback=ROACallback(...))`` fine-tunes it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from roa_gym import ROACallback, load_model
from roa_gym.errors import PolicyLoadError
from roa_gym.policies import load_policy, load_vecnormalize

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO / "agents" / "rl-zoo"
TINY = {"restarts": 1, "steps": 1, "n_check": 0, "horizon": 20, "rtol": 0.2}


def _obs(n: int = 32) -> np.ndarray:
    rng = np.random.default_rng(0)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.cos(th), np.sin(th), rng.uniform(-8, 8, n)], axis=1).astype(np.float32)


@pytest.mark.slow
def test_fine_tunes_the_shipped_zoo_sac_with_roacallback():
    from stable_baselines3 import SAC

    with pytest.raises(ModuleNotFoundError, match="gym"):  # what a new user meets: SB3 unpickles old gym spaces
        SAC.load(ZOO / "sac/Pendulum-v1_1/Pendulum-v1.zip")
    model = load_model(ZOO / "sac/Pendulum-v1_1", verbose=0)
    assert isinstance(model, SAC) and model.get_env() is not None  # the run's env id: Pendulum-v1
    assert model.learning_rate == 0.001  # the zip's is a cloudpickled function; config.yml says 0.001
    assert (model.train_freq.frequency, model.train_freq.unit.value) == (1, "episode")  # SB3 0.x's train_freq=-1
    assert model.buffer_size == 1_000_000  # the saved size, not the evaluation loader's 1
    obs = _obs()
    acting = load_policy(ZOO / "sac/Pendulum-v1_1")
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], acting.act(obs))  # the same weights
    before = [p.detach().clone() for p in model.policy.actor.parameters()]

    cb = ROACallback("pendulum-v1", eval_freq=200, budget=TINY, verbose=0)
    model.learn(400, callback=cb)

    assert model.num_timesteps == 400 and model.replay_buffer.size() == 400
    assert cb.n_evaluations == 2 and [int(t) for t in cb.history.column("timesteps")] == [200, 400]
    assert all(np.isfinite(e.radius) for e in cb.estimates)
    moved = max(float((a - b.detach()).abs().max()) for a, b in zip(before, model.policy.actor.parameters()))
    assert moved > 1e-3  # 400 gradient steps (two 200-step episodes) changed the actor
    np.testing.assert_raises(AssertionError, np.testing.assert_array_equal,
                             model.predict(obs, deterministic=True)[0], acting.act(obs))


def test_a2c_comes_with_its_vecnormalize_and_its_linear_learning_rate():
    from stable_baselines3.common.utils import LinearSchedule
    from stable_baselines3.common.vec_env import VecNormalize

    folder = ZOO / "a2c/Pendulum-v1_1"
    model = load_model(folder, verbose=0)
    vn = model.get_vec_normalize_env()
    assert isinstance(vn, VecNormalize) and vn.training
    saved = load_vecnormalize(folder / "Pendulum-v1/vecnormalize.pkl")
    np.testing.assert_allclose(vn.obs_rms.mean, saved.mean)
    np.testing.assert_allclose(vn.obs_rms.var, saved.var)
    # the zip saves learning_rate 0.0 (a finished zoo run); config.yml's lin_7e-4 is used, as the zoo's schedule
    assert isinstance(model.learning_rate, LinearSchedule) and model.lr_schedule(1.0) == pytest.approx(7e-4)
    obs = _obs()
    np.testing.assert_allclose(model.predict(vn.normalize_obs(obs), deterministic=True)[0],
                               load_policy(folder).act(obs), atol=1e-6)
    model.learn(16)
    assert model.num_timesteps >= 16


def test_cartpole_checkpoint_takes_gymnasiums_space_bounds():
    from stable_baselines3 import DQN

    model = load_model(ZOO / "dqn/CartPole-v1_1", verbose=0)
    assert isinstance(model, DQN) and np.isinf(model.observation_space.high[1])  # the env's (old gym: float32 max)


def test_a_bare_zip_needs_the_learning_rate_its_zip_pickles_as_a_function(tmp_path):
    bare = tmp_path / "sac.zip"
    shutil.copy(ZOO / "sac/Pendulum-v1_1/Pendulum-v1.zip", bare)
    with pytest.raises(PolicyLoadError, match=r"learning_rate.*pass load_model\(\.\.\., learning_rate=3e-4\)") as e:
        load_model(bare)
    assert "\n" not in str(e.value)
    model = load_model(bare, env="Pendulum-v1", learning_rate=3e-4, verbose=0)
    assert model.learning_rate == 3e-4 and model.lr_schedule(0.3) == pytest.approx(3e-4)
    assert load_model(bare, learning_rate=3e-4, verbose=0).get_env() is None  # no env id known: set_env before learn


def test_what_is_not_an_sb3_checkpoint_is_one_line(tmp_path):
    cases = [
        (REPO / "agents/yin-nn-controller", r"expected an SB3 / sb3-contrib checkpoint to train .* 'TorchScript'"),
        (tmp_path / "missing.zip", r"expected a checkpoint file or folder at .* no such file"),
        ("pkg.mod:fn", r"expected a checkpoint file or folder"),
        (torch.nn.Linear(3, 1), r"expected an SB3 / sb3-contrib checkpoint to train .* a Linear"),
    ]
    onnx = tmp_path / "policy.onnx"
    onnx.write_bytes(b"x")
    cases.append((onnx, r"expected an SB3 / sb3-contrib checkpoint to train .* 'policy.onnx'"))
    for source, match in cases:
        with pytest.raises(PolicyLoadError, match=match) as e:
            load_model(source)
        assert "\n" not in str(e.value)
