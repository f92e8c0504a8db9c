"""``[train] init_from``: a fine-tuning recipe starts from a bundle's weights with an empty buffer and its own
resumable hyperparameters (issue 35: the settled two-pole agent is the r4 teacher fine-tuned)."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
import torch

from roa_gym.recipes import make_train_env
from roa_gym.tasks import load_task
from roa_gym.train import initial_model, train

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLE = REPO / "agents" / "sac-pendulum-yin-state"
HP = {"learning_rate": 3e-4, "buffer_size": 50000, "learning_starts": 100, "batch_size": 256, "gamma": 0.98,
      "train_freq": 8, "gradient_steps": 8, "ent_coef": 0.02}


def _env():
    task = load_task("pendulum-yin-state")
    return make_train_env(task, {"train": {"max_episode_steps": 50}}, 0)


def test_initial_model_has_the_bundles_weights_an_empty_buffer_and_the_recipes_settings():
    from stable_baselines3 import SAC

    ref = SAC.load(BUNDLE / "model.zip", device="cpu")
    env = _env()
    model = initial_model("SAC", "agents/sac-pendulum-yin-state", env, HP, seed=3, device="cpu")
    obs = np.random.default_rng(0).normal(size=(16, 2))
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], ref.predict(obs, deterministic=True)[0])
    assert model.replay_buffer.size() == 0
    assert model.learning_rate == 3e-4 and model.learning_starts == 100
    assert model.ent_coef_optimizer is None and float(model.ent_coef_tensor) == pytest.approx(0.02)
    env.close()


def test_init_from_refuses_a_missing_path_and_a_changed_buffer_size():
    env = _env()
    with pytest.raises(FileNotFoundError, match="init_from to name an agent bundle or an SB3 zip"):
        initial_model("SAC", "agents/no-such-bundle", env, HP, seed=0, device="cpu")
    with pytest.raises(ValueError, match="buffer_size"):
        initial_model("SAC", BUNDLE, env, {**HP, "buffer_size": 1000}, seed=0, device="cpu")
    env.close()


def test_init_from_refuses_a_bundle_slimmed_without_its_critic(tmp_path):
    # a shipped bundle slimmed with drop_critic acts as trained but has zero Q heads: fine-tuning it would train the
    # actor against a critic that knows nothing (the two-pole agent fell from return 993 to 206 in 12,000 steps)
    from roa_gym.sb3_zip import slim_sb3_zip

    slim_sb3_zip(BUNDLE / "model.zip", tmp_path / "lean.zip", drop_critic=True)
    env = _env()
    with pytest.raises(ValueError, match="has its critic zeroed .* name the full checkpoint"):
        initial_model("SAC", tmp_path / "lean.zip", env, HP, seed=0, device="cpu")
    slim_sb3_zip(BUNDLE / "model.zip", tmp_path / "slim.zip")  # moments dropped, the critic kept: still trainable
    assert initial_model("SAC", tmp_path / "slim.zip", env, HP, seed=0, device="cpu").replay_buffer.size() == 0
    env.close()


def test_a_fine_tuning_recipe_trains_from_the_bundle_and_counts_its_own_steps(tmp_path):
    torch.set_num_threads(1)
    recipe = tmp_path / "ft.toml"
    recipe.write_text(f'''[recipe]
name = "ft"
task = "pendulum-yin-state"
algorithm = "SAC"
total_timesteps = 60
[train]
init_from = "{BUNDLE.as_posix()}"
max_episode_steps = 30
n_eval_episodes = 1
[hyperparams]
learning_rate = 3e-4
buffer_size = 50000
learning_starts = 40
batch_size = 32
gamma = 0.98
train_freq = 8
gradient_steps = 1
''')
    out = train(recipe, out_dir=tmp_path / "b", verbose=0)
    from stable_baselines3 import SAC

    model, ref = SAC.load(out / "model.zip", device="cpu"), SAC.load(BUNDLE / "model.zip", device="cpu")
    assert 60 <= model.num_timesteps < 70, "this run's steps (train_freq 8 rounds up), not the bundle's 20000 more"
    moved = [not torch.equal(a, b) for a, b in zip(model.actor.parameters(), ref.actor.parameters())]
    assert any(moved), "gradient steps after learning_starts changed the bundle's actor"
    assert 'init_from = "' in (out / "agent.toml").read_text()


def test_settle_cost_subtracts_the_weighted_absolute_deviation_after_the_step():
    from roa_gym.train import SettleCost

    task = load_task("pendulum-yin-state")
    plain, shaped = task.make_env(), SettleCost(task.make_env(), task.spec, [2.0, 0.5])
    x0 = np.array([0.3, -0.2])
    plain.reset(options={"state": x0})
    shaped.reset(options={"state": x0})
    _, r0, *_ = plain.step(np.array([0.1], dtype=plain.action_space.dtype))
    _, r1, *_ = shaped.step(np.array([0.1], dtype=plain.action_space.dtype))
    d = task.spec.diff(np.asarray(plain.get_wrapper_attr("get_state")(), dtype=float))
    assert abs(d[0]) > 0.1, "the state after the step is away from x_e"
    assert r1 == pytest.approx(r0 - 2.0 * abs(d[0]) - 0.5 * abs(d[1]))
    with pytest.raises(ValueError, match="settle_cost as one weight or 2"):
        SettleCost(task.make_env(), task.spec, [1.0, 2.0, 3.0])
    plain.close()
    shaped.close()
