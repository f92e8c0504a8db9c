"""roa_gym.policies / roa_gym.bundles: real checkpoints (the rl-zoo runs), round trips, autodiff, errors."""

from __future__ import annotations

import base64
import json
import os
import pathlib
import pickle
import re
import shutil
import sys
import textwrap
import zipfile

import gymnasium as gym
import numpy as np
import pytest

from roa_gym.bundles import load_bundle, save_bundle
from roa_gym.errors import PolicyLoadError
from roa_gym.policies import ObsNormalizer, Policy, load_policy

REPO = pathlib.Path(__file__).resolve().parents[1]
ZOO = REPO / "agents" / "rl-zoo"
ZOO_AGENTS = [
    ("sac", "Pendulum-v1", "SAC"),
    ("ppo", "Pendulum-v1", "PPO"),
    ("a2c", "Pendulum-v1", "A2C"),
    ("ppo", "CartPole-v1", "PPO"),
    ("dqn", "CartPole-v1", "DQN"),
]


def _run(algo: str, env_id: str) -> pathlib.Path:
    return ZOO / algo / f"{env_id}_1"


def _obs_batch(env_id: str, n: int = 32, seed: int = 0) -> np.ndarray:
    """Observations near and away from the equilibrium, as the env emits them."""
    rng = np.random.default_rng(seed)
    if env_id == "Pendulum-v1":
        th = rng.uniform(-np.pi, np.pi, n)
        th[: n // 2] *= 0.1
        thd = rng.uniform(-8, 8, n)
        thd[: n // 2] *= 0.1
        return np.stack([np.cos(th), np.sin(th), thd], 1).astype(np.float32)
    return (rng.uniform(-1, 1, (n, 4)) * np.array([2.0, 1.0, 0.2, 1.0])).astype(np.float32)


def _sb3_reference(algo_cls, zip_path: pathlib.Path, env: gym.Env):
    """The model loaded by SB3 itself, the way rl-zoo's enjoy.py does (spaces from the env, schedules replaced)."""
    custom = {
        "learning_rate": 0.0,
        "lr_schedule": lambda _: 0.0,
        "clip_range": lambda _: 0.0,
        "exploration_schedule": lambda _: 0.0,
        "observation_space": env.observation_space,
        "action_space": env.action_space,
    }
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return algo_cls.load(zip_path, custom_objects=custom, device="cpu", buffer_size=1)


# ---------------------------------------------------------------------------------------------- (1) zoo agents


@pytest.mark.parametrize(("algo", "env_id", "name"), ZOO_AGENTS, ids=[f"{a}-{e}" for a, e, _ in ZOO_AGENTS])
def test_zoo_agent_loads_and_acts_like_predict(algo, env_id, name):
    import stable_baselines3 as sb3

    env = gym.make(env_id)
    run = _run(algo, env_id)
    policy = load_policy(run, env=env)
    assert isinstance(policy, Policy)
    assert policy.algo == name
    assert len(policy.sha256) == 64
    assert policy.source == str(run)
    assert policy.observation_space.shape == env.observation_space.shape
    assert (policy.normalizer is not None) == (algo == "a2c")
    assert policy.differentiable == (env_id == "Pendulum-v1")
    assert policy.card.env_id == env_id and policy.card.algorithm == name

    obs = _obs_batch(env_id)
    ref = _sb3_reference(getattr(sb3, name), run / f"{env_id}.zip", env)
    model_obs = obs
    if algo == "a2c":  # predict on the VecNormalize-normalised observations, normalised by SB3 itself
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        vn = VecNormalize.load(str(run / env_id / "vecnormalize.pkl"), DummyVecEnv([lambda: gym.make(env_id)]))
        vn.training, vn.norm_reward = False, False
        model_obs = vn.normalize_obs(obs)
    expected, _ = ref.predict(model_obs, deterministic=True)
    actions = policy.act(obs)
    np.testing.assert_array_equal(actions, expected)
    assert actions.shape == expected.shape
    if isinstance(env.action_space, gym.spaces.Box):
        assert np.all(actions <= 2.0) and np.all(actions >= -2.0)
    # the zip alone, inside its run folder, is loaded as the run (normalisation included)
    np.testing.assert_array_equal(load_policy(run / f"{env_id}.zip").act(obs), actions)


@pytest.mark.parametrize(("algo", "env_id", "name"), ZOO_AGENTS, ids=[f"{a}-{e}" for a, e, _ in ZOO_AGENTS])
def test_zoo_agent_stabilises_real_env(algo, env_id, name):
    env = gym.make(env_id)
    policy = load_policy(_run(algo, env_id), env=env)
    obs, _ = env.reset(seed=3)
    if env_id == "Pendulum-v1":
        env.unwrapped.state = np.array([0.1, 0.0])
        obs = env.unwrapped._get_obs()
        for _ in range(200):
            obs, *_ = env.step(policy.act(obs[None])[0])
        theta, theta_dot = env.unwrapped.state
        theta = (theta + np.pi) % (2 * np.pi) - np.pi
        assert abs(theta) < 0.25 and abs(theta_dot) < 0.05, (theta, theta_dot)
    else:
        env.unwrapped.state = np.array([0.0, 0.0, 0.03, 0.0])
        obs = np.array(env.unwrapped.state, dtype=np.float32)
        for t in range(500):
            obs, _, terminated, _, _ = env.step(int(policy.act(obs[None])[0]))
            assert not terminated, f"fell at step {t}"


# ---------------------------------------------------------------------------------------------- (2) round trips


def _make(name: str):
    """(class, env id, policy name, kwargs, learn steps) for a tiny model of every algorithm family."""
    from sb3_contrib import ARS, QRDQN, TQC, TRPO, CrossQ, RecurrentPPO
    from stable_baselines3 import A2C, DDPG, DQN, PPO, SAC, TD3

    off = dict(learning_starts=0, buffer_size=200, batch_size=16)
    small = lambda **kw: dict(net_arch=[16, 16], **kw)  # noqa: E731 - fresh dict each time (SB3 mutates it)
    return {
        "SAC": (SAC, "Pendulum-v1", "MlpPolicy", dict(off, policy_kwargs=small()), 32),
        "SAC-gSDE": (SAC, "Pendulum-v1", "MlpPolicy", dict(off, use_sde=True, policy_kwargs=small()), 32),
        "TD3": (TD3, "Pendulum-v1", "MlpPolicy", dict(off, policy_kwargs=small()), 32),
        "DDPG": (DDPG, "Pendulum-v1", "MlpPolicy", dict(off, policy_kwargs=small()), 32),
        "TQC": (TQC, "Pendulum-v1", "MlpPolicy", dict(off, policy_kwargs=small(n_critics=2, n_quantiles=5)), 32),
        "CrossQ": (CrossQ, "Pendulum-v1", "MlpPolicy", dict(off, policy_kwargs=small()), 32),
        "PPO": (
            PPO,
            "Pendulum-v1",
            "MlpPolicy",
            dict(n_steps=32, batch_size=16, n_epochs=1, policy_kwargs=small()),
            32,
        ),
        "A2C": (A2C, "Pendulum-v1", "MlpPolicy", dict(n_steps=8, policy_kwargs=small()), 32),
        "TRPO": (TRPO, "Pendulum-v1", "MlpPolicy", dict(n_steps=32, batch_size=32, policy_kwargs=small()), 32),
        "ARS": (ARS, "Pendulum-v1", "LinearPolicy", dict(n_delta=1), 400),
        "RecurrentPPO": (
            RecurrentPPO,
            "Pendulum-v1",
            "MlpLstmPolicy",
            dict(n_steps=32, batch_size=16, n_epochs=1, policy_kwargs=dict(net_arch=[16], lstm_hidden_size=8)),
            32,
        ),
        "DQN": (DQN, "CartPole-v1", "MlpPolicy", dict(off, policy_kwargs=small()), 32),
        "QRDQN": (QRDQN, "CartPole-v1", "MlpPolicy", dict(off, policy_kwargs=small(n_quantiles=5)), 32),
        "PPO-discrete": (PPO, "CartPole-v1", "MlpPolicy", dict(n_steps=32, batch_size=16, n_epochs=1), 32),
        "A2C-discrete": (A2C, "CartPole-v1", "MlpPolicy", dict(n_steps=8), 32),
    }[name]


#: the cases whose policy class (and so load_policy's act / torch_act path) another case already covers: DDPG is
#: SB3's TD3Policy, A2C the ActorCriticPolicy of PPO (continuous and discrete); slow, so `make test-fast` skips them
_SAME_PATH = {"DDPG", "A2C", "A2C-discrete"}
ROUND_TRIPS = [
    pytest.param(case, marks=pytest.mark.slow) if case in _SAME_PATH else case
    for case in ("SAC", "SAC-gSDE", "TD3", "DDPG", "TQC", "CrossQ", "PPO", "A2C", "TRPO", "ARS", "RecurrentPPO", "DQN",
                 "QRDQN", "PPO-discrete", "A2C-discrete")
]


@pytest.mark.parametrize("case", ROUND_TRIPS)
def test_round_trip_every_algorithm(case, tmp_path):
    cls, env_id, policy_name, kwargs, steps = _make(case)
    env = gym.make(env_id)
    model = cls(policy_name, env, seed=0, device="cpu", **kwargs)
    model.learn(steps)
    model.save(tmp_path / "model.zip")

    policy = load_policy(tmp_path / "model.zip", env=env)
    assert policy.algo == case.split("-")[0]
    obs = _obs_batch(env_id, 16)
    if case == "RecurrentPPO":
        policy.reset()
        state, start = None, np.ones(16, dtype=bool)
        for _ in range(3):  # episode-start semantics: fresh state after reset, carried state afterwards
            expected, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            np.testing.assert_array_equal(policy.act(obs), expected)
            start = np.zeros(16, dtype=bool)
        policy.reset()
        first, _ = model.predict(obs, state=None, episode_start=np.ones(16, bool), deterministic=True)
        np.testing.assert_array_equal(policy.act(obs), first)
        assert policy.stateful and not policy.differentiable
    else:
        expected, _ = model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(policy.act(obs), expected)
        one, _ = model.predict(obs[:1], deterministic=True)  # a batch of one stays a batch
        np.testing.assert_array_equal(policy.act(obs[:1]), one)
        assert policy.act(obs[:1]).shape == (1, *env.action_space.shape)
        assert policy.differentiable == isinstance(env.action_space, gym.spaces.Box)
        if policy.differentiable:  # the torch path gives the same actions (SAC/TD3/TQC/CrossQ squash, PPO clip)
            import torch

            a = policy.torch_act(torch.as_tensor(obs, dtype=torch.float64))
            np.testing.assert_allclose(a.detach().numpy(), expected, rtol=0, atol=1e-6)
    # and through an agent bundle
    save_bundle(tmp_path / "bundle", model, task=env_id, evaluation={"mean_return": -1.0, "episodes": 1})
    again = load_policy(tmp_path / "bundle", env=env)
    again.reset()
    policy.reset()
    np.testing.assert_array_equal(again.act(obs), policy.act(obs))
    assert again.algo == policy.algo and again.card.evaluation["episodes"] == 1


def test_in_memory_model_with_vecnormalize_and_bundle(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    venv.training = False
    obs = _obs_batch("Pendulum-v1", 8)
    expected, _ = model.predict(venv.normalize_obs(obs), deterministic=True)

    live = load_policy(model)  # the callback's path: the training model itself, its VecNormalize frozen
    assert live.normalizer is not None and live.source.startswith("<in-memory")
    np.testing.assert_array_equal(live.act(obs), expected)

    save_bundle(tmp_path / "b", model, task="Pendulum-v1", vecnormalize=venv, training={"steps": 128})
    text = (tmp_path / "b" / "agent.toml").read_text()
    assert "[observation.normalize]" in text and "pickle" not in text
    card = load_bundle(tmp_path / "b")
    assert card.algorithm == "PPO" and card.training["steps"] == 128 and card.env_id == "Pendulum-v1"
    np.testing.assert_array_equal(load_policy(tmp_path / "b" / "agent.toml").act(obs), expected)


def test_card_toml_writer_round_trips_numpy_paths_and_none():
    import math

    import tomllib

    from roa_gym.bundles import dumps_toml

    data = {"format": 1, "name": "x", "skip": None, "path": pathlib.Path("a/b"),
            "observation": {"mode": "state", "frame_stack": np.int64(3), "flag": np.bool_(True),
                            "normalize": {"mean": np.array([0.5, -1.25]), "var": (np.float32(2.0), 1e-8)}},
            "spaces": {"observation": {"type": "Box", "low": [-math.inf, None, 0.0], "high": [math.inf, 1.0]}},
            "training": {}, "evaluation": {"rows": [{"a": 1}, {"b": "é\n\"q\""}]}}
    text = dumps_toml(data, "# a header")
    assert text.startswith("# a header\n")
    back = tomllib.loads(text)
    assert back == {"format": 1, "name": "x", "path": "a/b",
                    "observation": {"mode": "state", "frame_stack": 3, "flag": True,
                                    "normalize": {"mean": [0.5, -1.25], "var": [2.0, 1e-8]}},
                    "spaces": {"observation": {"type": "Box", "low": [-math.inf, 0.0], "high": [math.inf, 1.0]}},
                    "training": {}, "evaluation": {"rows": [{"a": 1}, {"b": "é\n\"q\""}]}}
    with pytest.raises(PolicyLoadError, match="expected TOML-able data"):
        dumps_toml({"x": object()})


def test_zoo_run_converted_to_bundle(tmp_path):
    run = _run("a2c", "Pendulum-v1")
    save_bundle(
        tmp_path / "a2c",
        run / "Pendulum-v1.zip",
        task="Pendulum-v1",
        vecnormalize=run / "Pendulum-v1" / "vecnormalize.pkl",
        provenance={"source": "DLR-RM/rl-trained-agents", "license": "MIT"},
    )
    obs = _obs_batch("Pendulum-v1")
    bundle = load_policy(tmp_path / "a2c")
    np.testing.assert_array_equal(bundle.act(obs), load_policy(run).act(obs))
    assert bundle.sha256 == load_policy(run).sha256
    assert bundle.card.provenance["license"] == "MIT"


def test_frame_stack_and_vecnormalize_run_folder(tmp_path):
    """A zoo-layout run with frame_stack: 2 + VecNormalize: act on raw single frames == SB3's wrapped env."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecNormalize

    run = tmp_path / "ppo" / "Pendulum-v1_1"
    (run / "Pendulum-v1").mkdir(parents=True)
    venv = VecFrameStack(VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False), 2)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    model.save(run / "Pendulum-v1.zip")
    venv.venv.save(str(run / "Pendulum-v1" / "vecnormalize.pkl"))
    (run / "Pendulum-v1" / "config.yml").write_text(
        "!!python/object/apply:collections.OrderedDict\n- - - frame_stack\n    - 2\n  - - normalize\n    - true\n"
        "  - - policy\n    - MlpPolicy\n"
    )
    policy = load_policy(run, env=gym.make("Pendulum-v1"))
    assert policy.frame_stack == 2 and policy.stateful and policy.observation_space.shape == (3,)

    def make():
        return gym.make("Pendulum-v1")

    ref = VecNormalize.load(str(run / "Pendulum-v1" / "vecnormalize.pkl"), DummyVecEnv([make] * 3))
    ref.training, ref.norm_reward = False, False
    ref_env = VecFrameStack(ref, 2)
    ref_env.seed(5)
    stacked = ref_env.reset()
    policy.reset()
    for _ in range(6):
        expected, _ = model.predict(stacked, deterministic=True)
        np.testing.assert_array_equal(policy.act(ref.get_original_obs()), expected)
        stacked, *_ = ref_env.step(expected)


def test_torchscript_bundle_with_normalisation(tmp_path):
    import torch

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)
    )  # scripted by save_bundle
    env = gym.make("Pendulum-v1")
    norm = ObsNormalizer(mean=[0.5, 0.0, 0.1], var=[0.4, 0.2, 9.0], clip_obs=5.0)
    save_bundle(
        tmp_path / "ts",
        net,
        task="Pendulum-v1",
        observation_space=env.observation_space,
        action_space=env.action_space,
        vecnormalize=norm,
        training={"command": "python train.py", "steps": 0},
    )
    policy = load_policy(tmp_path / "ts", env=env)
    assert policy.algo == "TorchScript" and policy.differentiable and policy.normalizer is not None
    obs = _obs_batch("Pendulum-v1", 16)
    with torch.no_grad():
        expected = net(torch.as_tensor(norm(obs))).clamp(-2.0, 2.0).numpy()
    np.testing.assert_allclose(policy.act(obs), expected, rtol=0, atol=0)
    x = torch.tensor(obs, dtype=torch.float64, requires_grad=True)
    policy.torch_act(x).sum().backward()
    fd = _central_fd(policy, obs.astype(np.float64), 1e-3)
    assert _rel_err(x.grad.numpy(), fd) < 1e-3  # small tanh net in float32: FD noise dominates
    # a bare .pt takes its spaces from env=
    bare = load_policy(tmp_path / "ts" / "model.pt", env=env)
    assert bare.normalizer is None and bare.action_space == env.action_space


class _ImageEnv(gym.Env):
    """A 36x36 RGB (channel-last) observation env, the smallest NatureCNN accepts."""

    observation_space = gym.spaces.Box(0, 255, (36, 36, 3), np.uint8)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_pixel_cnn_policy_channel_last(tmp_path):
    """CnnPolicy trained behind VecTransposeImage: act and torch_act take the env's HWC frames, as predict."""
    import torch
    from stable_baselines3 import SAC

    model = SAC("CnnPolicy", _ImageEnv(), buffer_size=10, learning_starts=100, device="cpu", seed=0)
    model.save(tmp_path / "cnn.zip")
    policy = load_policy(tmp_path / "cnn.zip", env=_ImageEnv())
    obs = np.stack([_ImageEnv.observation_space.sample() for _ in range(4)])
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(policy.act(obs), expected)
    a = policy.torch_act(torch.as_tensor(obs, dtype=torch.float64))
    np.testing.assert_allclose(a.detach().numpy(), expected, rtol=0, atol=1e-6)


def test_callable_spec_and_autonomous(tmp_path, monkeypatch):
    (tmp_path / "my_controllers.py").write_text(
        textwrap.dedent(
            """
            import numpy as np

            def pd(obs):
                return np.clip(-10.0 * obs[:, 1:2] - 1.0 * obs[:, 2:3], -2.0, 2.0)

            def make():
                return pd
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    env = gym.make("Pendulum-v1")
    obs = _obs_batch("Pendulum-v1", 8)
    for spec in ("my_controllers:pd", "my_controllers:make"):
        policy = load_policy(spec, env=env)
        assert policy.algo == "callable" and policy.source == spec and policy.sha256 == ""
        assert policy.action_space == env.action_space and not policy.differentiable
        np.testing.assert_array_equal(policy.act(obs), np.clip(-10.0 * obs[:, 1:2] - obs[:, 2:3], -2, 2))
    auto = load_policy(None)
    assert auto.algo == "none" and auto.act(np.zeros((5, 2))).shape == (5, 0) and auto.sha256 == ""
    import torch

    assert auto.torch_act(torch.zeros(5, 2)).shape == (5, 0)


# ---------------------------------------------------------------------------------------------- (3) autodiff


def _central_fd(policy: Policy, obs: np.ndarray, eps: float) -> np.ndarray:
    fd = np.zeros_like(obs, dtype=np.float64)
    for j in range(obs.shape[1]):
        e = np.zeros(obs.shape[1])
        e[j] = eps
        up = policy.act(obs + e)[:, 0].astype(np.float64)
        down = policy.act(obs - e)[:, 0].astype(np.float64)
        fd[:, j] = (up - down) / (2 * eps)
    return fd


def _rel_err(g: np.ndarray, fd: np.ndarray) -> float:
    return float(np.linalg.norm(g - fd) / np.linalg.norm(g))


@pytest.mark.parametrize("algo", ["a2c", "sac", "ppo"])
def test_torch_act_gradient_matches_finite_differences(algo):
    """A2C: VecNormalize as a torch op + gSDE mean + clip; SAC: tanh squash + unscale; PPO: mean + clip."""
    import torch

    policy = load_policy(_run(algo, "Pendulum-v1"))
    assert policy.differentiable
    rng = np.random.default_rng(1)
    th, thd = rng.uniform(-0.3, 0.3, 64), rng.uniform(-0.5, 0.5, 64)
    obs = np.stack([np.cos(th), np.sin(th), thd], 1)
    obs = obs[np.abs(policy.act(obs)[:, 0]) < 1.9][:16]  # inside the bounds, where clipping is inactive
    assert len(obs) >= 8
    x = torch.tensor(obs, dtype=torch.float64, requires_grad=True)
    a = policy.torch_act(x)
    assert a.dtype == torch.float64 and a.shape == (len(obs), 1)
    np.testing.assert_array_equal(a.detach().numpy().astype(np.float32), policy.act(obs))
    a.sum().backward()
    fd = _central_fd(policy, obs, 1e-3)
    assert _rel_err(x.grad.numpy(), fd) < 1e-4
    per_point = np.linalg.norm(x.grad.numpy() - fd, axis=1) / np.linalg.norm(x.grad.numpy(), axis=1)
    assert per_point.max() < 3e-4


def test_torch_act_unavailable_for_discrete():
    import torch

    policy = load_policy(_run("dqn", "CartPole-v1"))
    assert not policy.differentiable
    with pytest.raises(PolicyLoadError, match=re.escape("grad='fd-central'")):
        policy.torch_act(torch.zeros(2, 4))


def test_torch_act_drives_the_torch_pendulum_loop():
    """The differentiable path plugs into the core's torch closed loop (autodiff gradient w.r.t. the state)."""
    import torch

    from roa_gym.systems import pendulum_v1_loop

    policy = load_policy(_run("sac", "Pendulum-v1"))
    loop = pendulum_v1_loop(policy.torch_act)
    x0 = torch.tensor([[0.3, 0.0]], dtype=torch.float64, requires_grad=True)
    loss, final = loop.torch_loss(x0, 20)
    assert final.shape == (1, 2)
    loss.sum().backward()
    assert torch.isfinite(x0.grad).all() and x0.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------- (4) errors


def _rewrite_zip(src: pathlib.Path, dst: pathlib.Path, **entries) -> None:
    """Copy an SB3 zip, replacing entries of its 'data' JSON."""
    with zipfile.ZipFile(src) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    data.update(entries)
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(dst, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)


def _serialized(raw: bytes) -> dict:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(raw).decode()}


class _Evil:
    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def tiny_zip(tmp_path) -> pathlib.Path:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make("Pendulum-v1"), n_steps=16, batch_size=16, device="cpu", seed=0)
    model.save(tmp_path / "tiny.zip")
    return tmp_path / "tiny.zip"


def test_error_missing_file(tmp_path):
    with pytest.raises(PolicyLoadError, match=r"expected a policy file or folder at .*nope\.zip.*no such file"):
        load_policy(tmp_path / "nope.zip")


def test_error_corrupt_and_truncated_zip(tmp_path, tiny_zip):
    (tmp_path / "junk.zip").write_bytes(b"this is not a zip file at all" * 10)
    with pytest.raises(PolicyLoadError, match=r"not a readable zip \(corrupt or truncated"):
        load_policy(tmp_path / "junk.zip")
    raw = tiny_zip.read_bytes()
    (tmp_path / "half.zip").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(PolicyLoadError, match=r"corrupt or truncated") as info:
        load_policy(tmp_path / "half.zip")
    assert "\n" not in str(info.value)
    # flipped bytes inside a member: CRC check
    bad = bytearray(raw)
    with zipfile.ZipFile(tiny_zip) as z:
        info_ = z.getinfo("policy.pth")
    start = info_.header_offset + 30 + len(info_.filename) + len(info_.extra) + 100
    bad[start : start + 8] = b"\x00" * 8
    (tmp_path / "flipped.zip").write_bytes(bytes(bad))
    with pytest.raises(PolicyLoadError, match=r"(corrupt member 'policy.pth'|corrupt or truncated)"):
        load_policy(tmp_path / "flipped.zip")


def test_error_observation_space_mismatch():
    with pytest.raises(
        PolicyLoadError,
        match=re.escape("expected an env observation space matching the policy's Box(3,), actual value: Box(4,)"),
    ):
        load_policy(_run("sac", "Pendulum-v1"), env=gym.make("CartPole-v1"))
    with pytest.raises(PolicyLoadError, match=re.escape("actual value: Box(3,)")):
        load_policy(_run("dqn", "CartPole-v1"), env=gym.make("Pendulum-v1"))


def test_error_unknown_algorithm(tmp_path, tiny_zip):
    _rewrite_zip(tiny_zip, tmp_path / "custom.zip", policy_class=_serialized(b"cmypkg.policies\nMyPolicy\n."))
    with pytest.raises(PolicyLoadError, match=re.escape("mypkg.policies.MyPolicy (unknown algorithm)")):
        load_policy(tmp_path / "custom.zip")
    with pytest.raises(PolicyLoadError, match=re.escape("actual value: 'NotAnAlgo'")):
        load_policy(tiny_zip, algo="NotAnAlgo")
    with pytest.raises(PolicyLoadError, match=re.escape("holds a PPO policy")):
        load_policy(tiny_zip, algo="SAC")


def test_error_yaml_tag_that_would_run_code(tmp_path):
    marker = tmp_path / "yaml-ran"
    run = tmp_path / "ppo" / "CartPole-v1_1"
    shutil.copytree(_run("ppo", "CartPole-v1"), run)
    os.chmod(run / "CartPole-v1", 0o755)
    cfg = run / "CartPole-v1" / "config.yml"
    os.chmod(cfg, 0o644)
    cfg.write_text(f'!!python/object/apply:os.system ["touch {marker}"]\n')
    with pytest.raises(PolicyLoadError, match=r"expected only the !!python/object/apply:collections.OrderedDict tag"):
        load_policy(run)
    assert not marker.exists()


def test_error_env_wrapper_refused(tmp_path):
    run = tmp_path / "ppo" / "CartPole-v1_1"
    shutil.copytree(_run("ppo", "CartPole-v1"), run)
    os.chmod(run / "CartPole-v1", 0o755)
    cfg = run / "CartPole-v1" / "config.yml"
    os.chmod(cfg, 0o644)
    cfg.write_text(cfg.read_text() + "  - - env_wrapper\n    - sb3_contrib.common.wrappers.TimeFeatureWrapper\n")
    with pytest.raises(PolicyLoadError, match=r"env_wrapper = 'sb3_contrib.common.wrappers.TimeFeatureWrapper'"):
        load_policy(run)


def test_error_unsafe_pickles_never_run(tmp_path, tiny_zip):
    marker = tmp_path / "pickle-ran"
    _rewrite_zip(tiny_zip, tmp_path / "evil.zip", policy_kwargs=_serialized(pickle.dumps(_Evil(marker))))
    with pytest.raises(PolicyLoadError, match=r"refers to (posix|os)\.system, which roa_gym does not unpickle"):
        load_policy(tmp_path / "evil.zip")
    run = tmp_path / "a2c" / "Pendulum-v1_1"
    shutil.copytree(_run("a2c", "Pendulum-v1"), run)
    os.chmod(run / "Pendulum-v1", 0o755)
    os.chmod(run / "Pendulum-v1" / "vecnormalize.pkl", 0o644)
    (run / "Pendulum-v1" / "vecnormalize.pkl").write_bytes(pickle.dumps(_Evil(marker)))
    with pytest.raises(PolicyLoadError, match=r"refers to (posix|os)\.system"):
        load_policy(run)
    assert not marker.exists()


def test_sb3_zips_load_without_cloudpickle(monkeypatch, tiny_zip):
    """SB3 never unpickles the zip's data itself: every entry reaches it through custom_objects."""
    from stable_baselines3.common import save_util

    def refuse(*args, **kwargs):
        raise AssertionError("cloudpickle.loads was called")

    monkeypatch.setattr(save_util.cloudpickle, "loads", refuse)
    for algo, env_id, _ in ZOO_AGENTS:
        assert load_policy(_run(algo, env_id)).act(_obs_batch(env_id, 2)).shape[0] == 2
    assert load_policy(tiny_zip).act(_obs_batch("Pendulum-v1", 2)).shape == (2, 1)


def test_old_gym_pickles_and_schedules_load_quietly(recwarn):
    policy = load_policy(_run("dqn", "CartPole-v1"))  # spaces pickled from `gym`, schedules from Python 3.6
    assert isinstance(policy.observation_space, gym.spaces.Box)
    assert "exploration_schedule: replaced (schedule)" in policy.notes
    assert not [w for w in recwarn.list if "deserialize" in str(w.message) or "SB3 <" in str(w.message)]
    assert "gym" not in sys.modules


def test_bundle_errors(tmp_path, tiny_zip):
    with pytest.raises(PolicyLoadError, match=r"expected an agent bundle with agent.toml"):
        load_bundle(tmp_path)
    save_bundle(tmp_path / "b", tiny_zip, task="Pendulum-v1")
    with pytest.raises(PolicyLoadError, match=r"pass overwrite=True"):
        save_bundle(tmp_path / "b", tiny_zip, task="Pendulum-v1")
    (tmp_path / "b" / "model.zip").write_bytes(tiny_zip.read_bytes() + b"\0")
    with pytest.raises(PolicyLoadError, match=r"the checkpoint changed"):
        load_policy(tmp_path / "b")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "agent.toml").write_text('name = "x"\n')
    with pytest.raises(PolicyLoadError, match=re.escape("missing ['algorithm', 'checkpoint']")):
        load_policy(tmp_path / "c")
    with pytest.raises(PolicyLoadError, match=r"expected an importable module in 'no_such_mod_xyz:f'"):
        load_policy("no_such_mod_xyz:f")


def test_the_functional_chain_is_the_modules_bits_and_refuses_what_it_does_not_know():
    # act's direct forward runs SB3's MLPs as their functional calls (no nn.Module.__call__): the same bits as the
    # modules, the parameters read in place (a training step is seen), and None for a layer or a hook it cannot copy
    import torch
    from torch import nn

    from roa_gym.policies.sb3 import _functional

    torch.manual_seed(0)
    body = nn.Sequential(nn.Linear(3, 16), nn.ReLU(inplace=True), nn.Linear(16, 16), nn.Tanh(), nn.Identity())
    head = nn.Sequential(nn.Linear(16, 2), nn.Hardtanh(-0.5, 0.5))
    chain = _functional(body, head)
    x = torch.randn(64, 3)
    with torch.inference_mode():
        torch.testing.assert_close(chain(x), head(body(x)), rtol=0, atol=0)
    with torch.no_grad():
        body[0].weight.mul_(2.0)  # an optimizer step writes the same tensor
    with torch.inference_mode():
        torch.testing.assert_close(chain(x), head(body(x)), rtol=0, atol=0)
    assert _functional(nn.Sequential(nn.Linear(3, 4), nn.ELU())) is None
    hooked = nn.Linear(3, 4)
    hooked.register_forward_hook(lambda m, i, o: o * 0)
    assert _functional(nn.Sequential(hooked)) is None
