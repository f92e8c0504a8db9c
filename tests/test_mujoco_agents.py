"""The shipped gymnasium MuJoCo balance agents (InvertedPendulum-v5, InvertedDoublePendulum-v5): they load through
``roa_gym.load_policy``, see the task's own observation and action spaces, and balance from the task's resets."""

from __future__ import annotations

import pathlib
import zipfile

import numpy as np
import pytest
import tomllib

REPO = pathlib.Path(__file__).resolve().parents[1]
#: bundle -> its task; both are trained by agents/recipes/<bundle>.toml
MUJOCO_BUNDLES = {"sac-invertedpendulum-v5": "invertedpendulum-v5",
                  "sac-inverteddoublependulum-v5": "inverteddoublependulum-v5"}
STEPS = 300  # 12 s of InvertedPendulum, 15 s of InvertedDoublePendulum: past the spec's T = 200


def _card(name: str) -> dict:
    return tomllib.loads((REPO / "agents" / name / "agent.toml").read_text())


def _same_box(a, b) -> bool:
    return (a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a.low, b.low)
            and np.array_equal(a.high, b.high))


@pytest.mark.parametrize("name", sorted(MUJOCO_BUNDLES))
def test_mujoco_bundle_loads_and_matches_its_task(name):
    import roa_gym
    from roa_gym.tasks import env_family

    card = _card(name)
    task = roa_gym.load_task(MUJOCO_BUNDLES[name])
    assert card["task"] == task.name and card["env_id"] == task.env_id and env_family(task.env_id) == "mujoco"
    assert card["observation"]["mode"] == "state" and card["observation"].get("frame_stack", 1) == 1
    assert (REPO / "agents" / "recipes" / f"{name}.toml").is_file() and card["training"]["recipe"].endswith(
        f"{name}.toml")
    policy = roa_gym.load_policy(REPO / "agents" / name)
    env = task.make_env()
    assert _same_box(policy.observation_space, env.observation_space), (policy.observation_space, env.observation_space)
    assert _same_box(policy.action_space, env.action_space), (policy.action_space, env.action_space)
    obs, _ = env.reset(seed=0)
    a = policy.act(np.stack([obs, obs]))
    assert a.shape == (2, *env.action_space.shape) and env.action_space.contains(a[0].astype(env.action_space.dtype))
    env.close()


@pytest.mark.parametrize("name", sorted(MUJOCO_BUNDLES))
def test_mujoco_checkpoint_is_small_and_has_no_replay_buffer(name):
    path = REPO / "agents" / name / "model.zip"
    assert path.stat().st_size < 2**20, f"{path.stat().st_size / 1024:.0f} kB"
    with zipfile.ZipFile(path) as z:
        assert not any("replay_buffer" in n for n in z.namelist()), z.namelist()


def _tip_height(env) -> float:
    return float(env.unwrapped.data.site_xpos[0][2])


@pytest.mark.parametrize("name", sorted(MUJOCO_BUNDLES))
@pytest.mark.parametrize("seed", [0, 1])
def test_mujoco_agent_balances_from_the_task_resets(name, seed):
    """A deterministic episode from the task env's own reset survives STEPS steps without termination and ends
    close to upright: within the spec's delta of x_e, poles within 0.05 rad."""
    import roa_gym

    task = roa_gym.load_task(MUJOCO_BUNDLES[name])
    spec = task.spec
    policy = roa_gym.load_policy(REPO / "agents" / name)
    env = task.make_env()
    get_state = env.get_wrapper_attr("get_state")
    if name == "sac-inverteddoublependulum-v5":  # the tip's height upright, from the equilibrium itself
        env.reset(options={"state": spec.xe})
        upright = _tip_height(env)
        assert 1.15 < upright < 1.25
    obs, _ = env.reset(seed=seed)
    x0 = np.asarray(get_state())
    assert 0 < np.abs(spec.diff(x0)).max() < 0.2  # a perturbed start, as the task resets it
    ret = 0.0
    for t in range(STEPS):
        obs, r, term, trunc, _ = env.step(policy.act(obs[None])[0])
        ret += float(r)
        assert not term, f"terminated at step {t} from x0 = {x0.tolist()}"
        assert not trunc
    d = spec.diff(np.asarray(get_state()))
    angles = [i for i, s in enumerate(spec.names) if s != "cart_x" and not s.endswith("_dot")]
    assert np.abs(d[angles]).max() < 0.05, d.tolist()
    assert float(np.sum(d * d)) <= spec.delta, d.tolist()
    if name == "sac-inverteddoublependulum-v5":
        assert _tip_height(env) > upright - 0.01
        assert ret > 9.0 * STEPS  # the env pays at most ~9.35 per step
    else:
        assert ret == STEPS  # +1 per step alive
    env.close()
