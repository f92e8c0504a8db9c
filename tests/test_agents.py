"""Shipped agent bundles: model cards, load_policy, stabilisation near the equilibrium, pixels-only inputs."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
import tomllib
from gymnasium import spaces

REPO = pathlib.Path(__file__).resolve().parents[1]
BUNDLES = sorted(p.parent for p in (REPO / "agents").glob("*/agent.toml"))
EXPECTED = {"yin-nn-controller", "sac-pendulum-yin-state", "sac-cartpole-balance-state", "sac-cartpole-double-state",
            "distill-pendulum-yin-pixels", "distill-cartpole-balance-pixels", "sac-invertedpendulum-v5",
            "sac-inverteddoublependulum-v5", "sac-cartpole-double-state-r4",
            "sac-drq-pendulum-yin-pixels", "distill-cartpole-double-pixels",
            "sac-cartpole-double-state-settled", "reader-cartpole-double-pixels"}  # the last two: the reproduce's


#: policy rows per call in the pixel rollouts below: 4, not the loop's default 16 for images. Every shipped policy gives
#: the same bits in any block of 4 rows or more (roa_gym.rollout's note; measured for these rollouts: the same final
#: states and losses as with 16), and a 16-row CNN call costs 10-15 ms a step where 4 rows cost 3.5 ms.
PIXEL_ACT_BATCH = 4


def _stab_params():
    return [pytest.param(b, id=b.name) for b in BUNDLES]


def _card(folder: pathlib.Path) -> dict:
    return tomllib.loads((folder / "agent.toml").read_text())


def _load(folder: pathlib.Path):
    from roa_gym.policies import load_policy

    return load_policy(folder)


def _load_params():
    """Every bundle; the dm_control pixel students slow (a rendering env each, the slowest loads here): their frames
    are checked in test-fast by test_pixel_agents_see_pixels_only."""
    return [pytest.param(b, id=b.name, marks=[pytest.mark.slow] if b.name.startswith("distill-cartpole-") else [])
            for b in BUNDLES]


@pytest.mark.parametrize("folder", _load_params())
def test_agent_loads_through_load_policy(folder):
    from roa_gym.policies import load_policy

    policy = load_policy(folder)
    env = __import__("roa_gym.tasks", fromlist=["load_task"]).load_task(_card(folder)["task"]).make_env()
    obs, _ = env.reset(seed=0)
    batch = np.stack([obs, obs])
    a = policy.act(batch)
    assert a.shape == (2, *env.action_space.shape) and env.action_space.contains(a[0].astype(env.action_space.dtype))
    env.close()


@pytest.mark.parametrize("folder", BUNDLES, ids=[b.name for b in BUNDLES])
def test_a_pixel_bundle_was_trained_on_the_frames_its_task_renders(folder):
    from roa_gym.bundles import load_bundle
    from roa_gym.tasks import load_task

    card = load_bundle(folder)
    assert card.frames_differ(load_task(card.task)) == []


def test_the_expected_bundles_are_shipped_and_small():
    names = {b.name for b in BUNDLES}
    assert EXPECTED <= names, sorted(EXPECTED - names)
    assert any(_card(b)["observation"]["mode"] == "pixels" for b in BUNDLES), "no pixel agent shipped"
    total = sum((b / _card(b)["checkpoint"]).stat().st_size for b in BUNDLES)
    assert total < 8 * 2**20, f"{total / 2**20:.1f} MB of checkpoints"


def test_a_slimmed_sb3_zip_acts_the_same_and_is_smaller(tmp_path):
    import io
    import zipfile

    import torch

    from roa_gym.policies.sb3 import load_sb3_zip
    from roa_gym.sb3_zip import slim_sb3_zip

    src = REPO / "agents" / "sac-cartpole-double-state" / "model.zip"  # as SB3 saved it: stored, Adam moments
    sizes = slim_sb3_zip(src, tmp_path / "slim.zip")
    assert sizes["after"] < 0.5 * sizes["before"]
    with zipfile.ZipFile(tmp_path / "slim.zip") as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
        opt = torch.load(io.BytesIO(z.read("critic.optimizer.pth")), weights_only=True)
    assert opt["state"] == {} and opt["param_groups"]
    full, _, _ = load_sb3_zip(src)
    slim, _, notes = load_sb3_zip(tmp_path / "slim.zip")  # SB3's own loader takes it, without a warning
    assert notes == []
    obs = np.random.default_rng(0).normal(size=(64, 8)).astype(np.float32)
    np.testing.assert_array_equal(full.predict(obs, deterministic=True)[0], slim.predict(obs, deterministic=True)[0])
    with pytest.raises(ValueError, match="other than the source"):
        slim_sb3_zip(tmp_path / "slim.zip", tmp_path / "slim.zip")
    # the critic dropped too, on a pixel student (its actor reads the critic's encoder, which stays)
    pix = REPO / "agents" / "distill-pendulum-yin-pixels" / "model.zip"
    lean = slim_sb3_zip(pix, tmp_path / "lean.zip", drop_critic=True)
    assert lean["after"] < slim_sb3_zip(pix, tmp_path / "slim2.zip")["after"] < lean["before"]
    a, _, _ = load_sb3_zip(pix)
    b, _, _ = load_sb3_zip(tmp_path / "lean.zip")
    img = np.random.default_rng(1).integers(0, 256, size=(8, *a.observation_space.shape), dtype=np.uint8)
    np.testing.assert_array_equal(a.predict(img, deterministic=True)[0], b.predict(img, deterministic=True)[0])
    assert not any(p.abs().sum() for p in b.critic_target.parameters())


@pytest.mark.parametrize("folder", BUNDLES, ids=[b.name for b in BUNDLES])
def test_model_card_has_the_facts(folder):
    card = _card(folder)
    for key in ("task", "algorithm", "checkpoint", "sha256"):
        assert card.get(key), key
    assert (folder / card["checkpoint"]).is_file()
    assert card["training"]["command"]
    assert "steps" in card["training"]
    assert np.isfinite(card["evaluation"]["mean_return"])
    assert card["provenance"]["source"]
    if card["observation"]["mode"] == "pixels":
        assert "path" in card["training"], "pixel cards say which path (SAC-DrQ or distillation) made the agent"
    task = __import__("roa_gym.tasks", fromlist=["load_task"]).load_task(card["task"])
    assert int(card["training"].get("action_repeat", 1)) == task.action_repeat, "trained at the task's action rate"


@pytest.mark.slow
@pytest.mark.parametrize("folder", _stab_params())
def test_agent_stabilises_near_the_equilibrium(folder):
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    card = _card(folder)
    task = load_task(card["task"])
    policy = _load(folder)
    env = task.make_env()
    assert policy.observation_space.shape == env.observation_space.shape
    env.close()
    spec = task.spec
    rng = np.random.default_rng(0)
    # a pixel rollout renders every frame (8-16 ms each): the first two of the four directions, the same draws
    z = rng.normal(size=(4, spec.n))[:2 if task.obs == "pixels" else 4]
    z *= 0.02 / np.linalg.norm(z, axis=1, keepdims=True)  # 2% of the C-scaled box around x_e (radii: agents.md)
    C = spec.check_C(None)
    x0 = spec.xe + np.linalg.solve(C, z.T).T
    act_batch = PIXEL_ACT_BATCH if task.obs == "pixels" else "auto"
    with GymClosedLoop(task, policy, n_envs=len(x0), act_batch=act_batch) as loop:
        out = loop.simulate(x0, spec.horizon, delta=spec.delta)
    assert not out.failed.any(), f"losses {out.loss} > delta {spec.delta} from x0 = {x0.tolist()}"


@pytest.mark.slow
def test_the_reinforcement_learned_pixel_pendulum_stabilises_from_the_tasks_resets():
    """The issue's bar for the SAC pixel pendulum: from the Yin env's own resets ([-1, 1]^2), not only near x_e, the
    closed loop ends within delta, as its state-observation counterpart's does. Of 8 uniform starts (seed 0) the
    state SAC agent holds all 8, the distilled student 7 (it loses (-0.92, -0.97)); the pixel-critic SAC-DrQ
    checkpoint this one replaced (cpu-run-20k/) held none of 16 such starts. The test rolls out the first 4 of those
    8 (every frame rendered, 500 steps; one 4-row policy call a step), (-0.92, -0.97) among them."""
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    folder = REPO / "agents" / "sac-drq-pendulum-yin-pixels"
    assert "reinforcement learning" in _card(folder)["training"]["path"]
    task = load_task("pendulum-yin-pixels")
    x0 = np.random.default_rng(0).uniform(-1, 1, size=(8, 2))[:4]
    assert np.allclose(x0[1], [-0.92, -0.97], atol=5e-3)  # the start the distilled student loses is one of them
    with GymClosedLoop(task, load_policy(folder), n_envs=len(x0), act_batch=PIXEL_ACT_BATCH) as loop:
        out = loop.simulate(x0, task.spec.horizon, delta=task.spec.delta)
    assert not out.failed.any(), f"losses {out.loss} > delta {task.spec.delta} from x0 = {x0.tolist()}"


@pytest.mark.parametrize("folder", [b for b in BUNDLES if _card(b)["observation"]["mode"] == "pixels"],
                         ids=lambda b: b.name)
def test_pixel_agents_see_pixels_only(folder):
    from roa_gym.tasks import load_task

    card = _card(folder)
    task = load_task(card["task"])
    assert task.obs == "pixels"
    env = task.make_env()
    space = env.observation_space
    assert isinstance(space, spaces.Box) and not isinstance(space, spaces.Dict)
    assert space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[-1] % 3 == 0  # RGB frames, stacked
    declared = card["spaces"]["observation"]
    assert declared["dtype"] == "uint8" and declared["shape"] == list(space.shape)
    # two different states give two different observations (the frames carry the state) ...
    a, _ = env.reset(options={"state": task.spec.xe})
    x1 = task.spec.xe.copy()
    x1[list(task.spec.periodic)[:1] or [0]] += 0.3
    b, _ = env.reset(options={"state": x1})
    assert not np.array_equal(a, b)
    env.close()


@pytest.mark.parametrize("folder", _stab_params())
def test_a_model_card_is_named_after_its_bundle(folder):
    assert _card(folder)["name"] == folder.name
