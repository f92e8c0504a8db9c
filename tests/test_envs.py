"""roa_gym's own envs and the built-in specs of every supported env."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import roa_gym.envs
from roa_gym.specs import get_spec
from roa_gym.systems import CubicSystem, yin_controller, yin_pendulum_loop
from roa_gym.wrappers import ResetToState


def test_ids_registered():
    for env_id in roa_gym.envs.ENV_IDS:
        assert env_id in gym.registry
    env = gym.make("roa_gym.envs:roa_gym/Cubic-v0", n=3)
    assert env.observation_space.shape == (3,)


@pytest.mark.parametrize("env_id,kw", [("roa_gym/YinPendulum-v0", {}), ("roa_gym/YinPendulumPixels-v0", {}),
                                       ("roa_gym/Cubic-v0", {"n": 4})])
def test_gymnasium_checker_on_own_envs(env_id, kw):
    env = gym.make(env_id, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_yin_env_is_the_torch_model_step_for_step():
    env = ResetToState(gym.make("roa_gym/YinPendulum-v0"))
    ctrl = yin_controller()
    x0 = np.array([0.6, -0.8])
    obs, _ = env.reset(state=x0)
    for _ in range(100):
        u = ctrl(torch.as_tensor(obs[None])).numpy()[0]
        obs, *_ = env.step(np.clip(u, -0.7, 0.7))
    out = yin_pendulum_loop().simulate(x0[None], 100, delta=0.1)
    np.testing.assert_allclose(env.get_state(), out.final[0], rtol=0, atol=1e-12)


def test_yin_action_space_and_reward():
    env = gym.make("roa_gym/YinPendulum-v0")
    assert env.action_space == gym.spaces.Box(-0.7, 0.7, (1,), np.float64)
    env.reset(seed=0)
    env.unwrapped.set_state_vector([0.1, 0.2])
    _, r, term, trunc, _ = env.step(np.array([0.5]))
    assert r == pytest.approx(-(0.01 + 0.1 * 0.04 + 0.001 * 0.25))
    assert not term and not trunc
    assert env.spec.max_episode_steps == 500


def test_yin_pixels_obs_follows_state():
    env = gym.make("roa_gym/YinPendulumPixels-v0", channel_order="chw", shadowsize=256)
    assert env.observation_space == gym.spaces.Box(0, 255, (3, 84, 84), np.uint8)
    env.reset(seed=0)
    base = env.unwrapped
    a = base.set_state_vector([0.0, 0.0])
    b = base.set_state_vector([1.0, 0.0])
    c = base.set_state_vector([1.0, 0.0])
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(b, c)
    np.testing.assert_array_equal(base.render().transpose(2, 0, 1), c)
    # the same dynamics as the state env
    s = gym.make("roa_gym/YinPendulum-v0").unwrapped
    s.reset(seed=0)
    s.set_state_vector([1.0, 0.0])
    s.step(np.array([0.3]))
    env.step(np.array([0.3]))
    np.testing.assert_array_equal(base.get_state_vector(), s.get_state_vector())
    env.close()


def test_cubic_env_matches_system_and_is_autonomous():
    env = gym.make("roa_gym/Cubic-v0", n=3, m_seed=7)
    assert env.action_space.shape == (0,)
    sysm = CubicSystem.random(3, 7)
    base = env.unwrapped
    np.testing.assert_array_equal(base.system.M, sysm.M)
    env.reset(seed=0)
    x = np.array([0.3, -0.2, 0.1])
    base.set_state_vector(x)
    obs, r, term, _, _ = env.step(None)  # the action is ignored
    np.testing.assert_array_equal(obs, sysm.step_numpy(x[None])[0])
    assert not term
    assert base.state_spec.n == 3 and "r* = " in base.state_spec.description


def test_cubic_divergence_terminates():
    env = ResetToState(gym.make("roa_gym/Cubic-v0", n=2))
    big = 3.0 * env.unwrapped.system.r_star / 0.5  # far outside the ROA ellipsoid
    env.reset(state=[big, 0.0])
    for _ in range(100):
        obs, _, term, _, info = env.step(np.zeros(0))
        if term:
            break
    assert term and info["diverged"] and np.all(np.isfinite(obs))


def test_cubic_bad_n():
    with pytest.raises(ValueError, match=re.escape("expected an integer dimension n >= 1, actual value: 0")):
        gym.make("roa_gym/Cubic-v0", n=0)


# ---- built-in specs --------------------------------------------------------------------------
SPEC_IDS = ["Pendulum-v1", "CartPole-v1", "InvertedPendulum-v5", "InvertedDoublePendulum-v5",
            "dm_control/pendulum-swingup-v0", "dm_control/cartpole-balance-v0", "dm_control/cartpole-two_poles-v0",
            "roa_gym/YinPendulum-v0", "roa_gym/YinPendulumPixels-v0", "roa_gym/Cubic-v0"]


@pytest.mark.parametrize("env_id", SPEC_IDS)
def test_builtin_spec_matches_env_state(env_id):
    if env_id.startswith("dm_control/"):
        import shimmy

        gym.register_envs(shimmy)
    spec = get_spec(env_id)
    env = ResetToState(gym.make(env_id))
    env.reset(seed=0)
    assert env.get_state().shape == (spec.n,)
    assert spec.r_max(p=2) > 0
    env.close()


def test_spec_choices():
    assert get_spec("CartPole-v1").termination_is_failure
    assert get_spec("InvertedPendulum-v5").termination_is_failure
    assert get_spec("InvertedDoublePendulum-v5").termination_is_failure
    assert not get_spec("dm_control/cartpole-balance-v0").termination_is_failure
    assert get_spec("dm_control/cartpole-two_poles-v0").periodic == (1, 2)
    # the three specs that existed before keep their values
    assert get_spec("Pendulum-v1").horizon == 200 and get_spec("CartPole-v1").delta == 0.25
    assert get_spec("roa_gym/YinPendulum-v0").delta == 0.1 and get_spec("roa_gym/YinPendulum-v0").scale is None
    # C scales the admissible box to the unit cube: r_max = 1 for every norm
    for env_id in ("InvertedPendulum-v5", "dm_control/cartpole-balance-v0", "dm_control/cartpole-two_poles-v0"):
        for p in (1, 2, np.inf):
            assert get_spec(env_id).r_max(p=p) == pytest.approx(1.0)


def test_dm_control_upright_is_hinge_zero():
    import shimmy

    gym.register_envs(shimmy)
    env = ResetToState(gym.make("dm_control/cartpole-two_poles-v0"))
    obs, _ = env.reset(seed=0, state=np.zeros(6))
    np.testing.assert_allclose(obs["position"], [0.0, 1.0, 0.0, 1.0, 0.0], atol=1e-12)  # both poles' cos = 1
    env.close()
    env = ResetToState(gym.make("dm_control/pendulum-swingup-v0"))
    obs, _ = env.reset(seed=0, state=np.zeros(2))
    np.testing.assert_allclose(obs["orientation"], [1.0, 0.0], atol=1e-12)
    env.close()
