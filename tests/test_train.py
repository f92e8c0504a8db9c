"""roa_gym.train: recipes -> agent bundles, smoke-tested with the real recipes at a few hundred steps."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
import tomllib
import torch
from conftest import run_main

from roa_gym.train import load_recipe, train

TINY_ROA = {"restarts": 1, "steps": 2, "rtol": 0.2, "n_check": 8, "horizon": 100}


def _card(folder):
    return tomllib.loads((folder / "agent.toml").read_text())


@pytest.mark.slow
def test_state_recipe_trains_with_the_roa_callback_and_writes_a_loadable_bundle(tmp_path):
    from roa_gym.policies import load_policy

    out = train("sac-pendulum-yin-state", total_timesteps=300, out_dir=tmp_path / "agent", verbose=0,
                overrides={"hyperparams": {"learning_starts": 100}, "train": {"n_eval_episodes": 2},
                           "roa": {"eval_freq": 150, "budget": TINY_ROA}})
    assert (out / "model.zip").is_file()
    card = _card(out)
    assert card["task"] == "pendulum-yin-state" and card["algorithm"] == "SAC"
    assert card["training"]["steps"] == 300
    assert card["training"]["train"] == {"max_episode_steps": 200, "n_eval_episodes": 2}  # the recipe's [train]
    assert card["training"]["command"].startswith("roa-gym train agents/recipes/sac-pendulum-yin-state.toml")
    assert card["evaluation"]["episodes"] == 2 and np.isfinite(card["evaluation"]["mean_return"])
    progress = pd.read_csv(out / "logs" / "progress.csv")
    assert progress["roa/radius"].notna().sum() == 2  # the recipe's [roa] callback ran at 150 and 300
    assert (out / "logs" / "roa_history.csv").is_file()
    policy = load_policy(out)
    assert policy.act(np.zeros((4, 2))).shape == (4, 1)


@pytest.mark.parametrize("recipe, frame, strides", [("sac-drq-pendulum-yin-pixels-cpu84", 84, (2, 2, 2, 1)),
                                                     ("sac-drq-pendulum-yin-pixels-cpu", 42, (2, 1, 1, 1))])
@pytest.mark.slow
def test_sac_drq_recipe_trains_on_pixels_with_augmented_replay(tmp_path, recipe, frame, strides):
    from stable_baselines3 import SAC

    from roa_gym.drq import DetachedActor, DrQEncoder, DrQSACPolicy

    # 20 augmented updates after 100 stored frames; the ROA estimate (black-box, from pixels, every rollout
    # rendered) with 4 probes a level and no invariant-set search: the default 32 probes each render a rollout
    out = train(recipe, total_timesteps=120, out_dir=tmp_path / "drq", verbose=0,
                overrides={"hyperparams": {"learning_starts": 100, "batch_size": 16, "buffer_size": 500},
                           "train": {"n_eval_episodes": 1, "max_episode_steps": 40},
                           "roa": {"eval_freq": 120, "n_envs": 4,
                                   "budget": {"restarts": 1, "steps": 1, "rtol": 0.5, "n_check": 4, "horizon": 20,
                                              "probes": 4, "invariant": False}}})
    card = _card(out)
    assert card["observation"]["mode"] == "pixels"
    assert card["training"]["algorithm"] == "SAC-DrQ"
    assert card["spaces"]["observation"]["shape"] == [frame, frame, 9]  # the recipe's frames, 3 stacked
    model = SAC.load(out / "model.zip")
    assert isinstance(model.policy, DrQSACPolicy) and isinstance(model.policy.actor, DetachedActor)
    enc = model.policy.actor.features_extractor
    assert isinstance(enc, DrQEncoder)
    convs = [m for m in enc.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride[0] for c in convs] == list(strides) and all(c.out_channels == 32 for c in convs)
    assert model.policy.critic.features_extractor is model.policy.actor.features_extractor
    progress = pd.read_csv(out / "logs" / "progress.csv")
    assert progress["train/n_updates"].dropna().iloc[-1] > 0
    hist = pd.read_csv(out / "logs" / "roa_history.csv")  # the ROA callback ran black-box, from pixels
    assert hist["grad"].tolist() == ["fd-forward"] and hist["n_rollouts"].iloc[0] > 0


@pytest.mark.slow
def test_a_sac_drq_run_resumes_from_its_checkpoint_with_its_pixel_policy_and_augmented_buffer(tmp_path):
    from stable_baselines3 import SAC

    from roa_gym.drq import DrQReplayBuffer, DrQSACPolicy
    from roa_gym.train import latest_checkpoint

    out = tmp_path / "drq"
    # runs of 30 steps (a checkpoint at the end of each), the first 20 only stored: 10 + 30 + 30 augmented updates
    ov = {"hyperparams": {"learning_starts": 20, "batch_size": 8, "buffer_size": 200},
          "train": {"n_eval_episodes": 1, "max_episode_steps": 20, "checkpoint_freq": 30}}
    train("sac-drq-pendulum-yin-pixels-cpu", total_timesteps=30, out_dir=out, verbose=0, overrides=ov)
    assert latest_checkpoint(out / "logs" / "checkpoints")["steps"] == 30
    train("sac-drq-pendulum-yin-pixels-cpu", total_timesteps=60, out_dir=out, verbose=0, overrides=ov, resume=True)
    card = _card(out)
    assert card["training"]["algorithm"] == "SAC-DrQ" and card["training"]["resumed_from"] == 30
    model = SAC.load(out / "model.zip")
    assert model.num_timesteps == 60 and isinstance(model.policy, DrQSACPolicy)
    info = latest_checkpoint(out / "logs" / "checkpoints")
    model.load_replay_buffer(out / "logs" / "checkpoints" / info["replay_buffer"])
    assert info["steps"] == 60 and isinstance(model.replay_buffer, DrQReplayBuffer)
    # SB3 calls the checkpoint callback before it stores that step's transition: each run's buffer holds 29
    assert model.replay_buffer.size() == 29 + 29  # the first run's came back, and the resumed run added its own
    assert not model.replay_buffer.mirror
    ov_mirror = {**ov, "drq": {"mirror": True}}  # the resumed recipe turns mirror augmentation on
    train("sac-drq-pendulum-yin-pixels-cpu", total_timesteps=90, out_dir=out, verbose=0, overrides=ov_mirror,
          resume=True, fresh_buffer=True)
    assert _card(out)["training"]["fresh_buffer"] is True and _card(out)["training"]["resumed_from"] == 60
    info = latest_checkpoint(out / "logs" / "checkpoints")
    model.load_replay_buffer(out / "logs" / "checkpoints" / info["replay_buffer"])
    assert info["steps"] == 90 and model.replay_buffer.size() == 29  # only the third run's own transitions
    assert model.replay_buffer.mirror and SAC.load(out / "model.zip").replay_buffer_kwargs["mirror"] is True
    with pytest.raises(ValueError, match="add --resume, or drop --fresh-buffer"):
        train("sac-drq-pendulum-yin-pixels-cpu", total_timesteps=90, out_dir=out, verbose=0, overrides=ov,
              fresh_buffer=True)


def test_mirror_augmentation_flips_half_a_batch_of_real_frames_and_negates_their_actions():
    """The pendulum scene is left-right symmetric (the reflected frame of theta is the frame of -theta), so a
    mirrored sample is a real transition: DrQReplayBuffer(mirror=True) flips half of each batch, obs and
    next_obs alike, and negates those actions; the rest pass through."""
    from gymnasium import spaces

    from roa_gym.drq import DrQReplayBuffer, mirror_half
    from roa_gym.tasks import load_task

    env = load_task("pendulum-yin-pixels").make_env()
    env.reset(seed=0)
    frame = {th: env.reset(options={"state": np.array([th, 0.0])})[0] for th in (0.3, -0.3, 0.5)}
    env.close()
    f = {k: v.astype(int) for k, v in frame.items()}
    reflected_gap = np.abs(f[0.3] - f[-0.3][:, ::-1]).mean()
    assert reflected_gap < 0.2 * np.abs(f[0.3] - f[-0.3]).mean()  # the mirror image of -0.3 is the frame of 0.3
    chw = torch.as_tensor(np.stack([frame[0.3], frame[0.5]] * 16).transpose(0, 3, 1, 2)).float()
    acts = torch.linspace(-1, 1, 32)[:, None]
    o, no, a = mirror_half(chw, chw + 1, acts, generator=torch.Generator().manual_seed(0))
    flipped = (a[:, 0] == -acts[:, 0]) & (acts[:, 0] != 0)
    assert 6 <= int(flipped.sum()) <= 26
    assert torch.equal(o[flipped], torch.flip(chw[flipped], dims=(-1,)))
    assert torch.equal(no[flipped], torch.flip(chw[flipped] + 1, dims=(-1,)))
    assert torch.equal(o[~flipped], chw[~flipped]) and torch.equal(a[~flipped], acts[~flipped])
    img = spaces.Box(0, 255, (9, 84, 84), np.uint8)
    with pytest.raises(ValueError, match="symmetric action space.*set mirror = false"):
        DrQReplayBuffer(8, img, spaces.Box(np.array([0.0]), np.array([1.0])), mirror=True)
    with pytest.raises(ValueError, match="channel-first frames"):  # a flip along -1 would swap colours, not sides
        DrQReplayBuffer(8, spaces.Box(0, 255, (84, 84, 9), np.uint8), spaces.Box(-1.0, 1.0, (1,)), mirror=True)
    buf = DrQReplayBuffer(8, img, spaces.Box(-0.7, 0.7, (1,)), mirror=True, pad=0)
    for i in range(8):
        buf.add(chw[i % 2][None].numpy().astype(np.uint8), chw[1 - i % 2][None].numpy().astype(np.uint8),
                np.array([[0.5]], np.float32), np.zeros(1), np.zeros(1), [{}])
    signs = buf.sample(64).actions[:, 0]
    assert set(np.round(signs.numpy(), 3)) == {-0.5, 0.5}  # a real sample: about half of it mirrored


@pytest.mark.slow
def test_a_state_critic_recipe_trains_its_actor_on_frames_and_ships_it_as_a_pixel_policy(tmp_path):
    """[drq] critic = "state" (roa_gym.asymmetric): the training model's critic reads the state and its actor the
    frames; the bundle holds the actor alone as a pixel DrQSACPolicy that acts as the trained actor does, and the
    run resumes from its checkpoint with its dict replay buffer."""
    from stable_baselines3 import SAC

    from roa_gym.asymmetric import (
        PIXELS,
        STATE,
        AsymmetricReplayBuffer,
        AsymmetricSACPolicy,
        PixelsEncoder,
        StateFeatures,
        pixel_model,
    )
    from roa_gym.drq import DrQSACPolicy
    from roa_gym.policies import load_policy
    from roa_gym.tasks import load_task
    from roa_gym.train import latest_checkpoint

    recipe = "sac-drq-pendulum-yin-pixels-state-critic"
    out = tmp_path / "asym"
    ov = {"hyperparams": {"learning_starts": 20, "batch_size": 8, "buffer_size": 200},
          "train": {"n_eval_episodes": 1, "max_episode_steps": 20, "checkpoint_freq": 40}}
    train(recipe, total_timesteps=40, out_dir=out, verbose=0, overrides=ov)
    ckpts = out / "logs" / "checkpoints"
    m = SAC.load(ckpts / latest_checkpoint(ckpts)["model"], device="cpu")
    assert isinstance(m.policy, AsymmetricSACPolicy)
    assert isinstance(m.policy.actor.features_extractor, PixelsEncoder)
    assert isinstance(m.policy.critic.features_extractor, StateFeatures)
    assert isinstance(m.policy.critic_target.features_extractor, StateFeatures)
    task = load_task("pendulum-yin-pixels")
    env = task.make_env()
    frames, states = [], []
    for i, x in enumerate([[0.3, 0.0], [-0.5, 0.4], [0.05, -0.2]]):
        frames.append(env.reset(seed=i, options={"state": np.array(x)})[0])
        states.append(task.spec.diff(np.array(x)))
    pm = pixel_model(m, env)
    env.close()
    frames = np.stack(frames)
    dict_obs = {PIXELS: frames, STATE: np.asarray(states, np.float32)}
    assert isinstance(pm.policy, DrQSACPolicy)
    assert np.array_equal(pm.predict(frames, deterministic=True)[0], m.predict(dict_obs, deterministic=True)[0])
    # the actor ignores the state: its action is the same whatever state rides along with the frames
    assert np.array_equal(m.predict({**dict_obs, STATE: -dict_obs[STATE] + 5}, deterministic=True)[0],
                          m.predict(dict_obs, deterministic=True)[0])
    card = _card(out)
    assert card["training"]["policy_class"] == "roa_gym.drq.DrQSACPolicy"
    assert "asymmetric critic" in card["training"]["path"] and card["training"]["critic"].startswith("untrained")
    assert card["observation"]["mode"] == "pixels" and card["spaces"]["observation"]["shape"] == [84, 84, 9]
    assert load_policy(out).act(frames).shape == (3, 1)
    train(recipe, total_timesteps=80, out_dir=out, verbose=0, overrides=ov, resume=True)
    assert _card(out)["training"]["resumed_from"] == 40
    info = latest_checkpoint(ckpts)
    m2 = SAC.load(ckpts / info["model"], device="cpu")
    m2.load_replay_buffer(ckpts / info["replay_buffer"])
    assert isinstance(m2.replay_buffer, AsymmetricReplayBuffer) and m2.replay_buffer.mirror
    assert info["steps"] == 80 and m2.replay_buffer.size() == 39 + 39  # both runs' (less each one's step in flight)


def test_the_state_critic_buffer_mirrors_frames_states_and_actions_of_the_same_samples():
    from gymnasium import spaces

    from roa_gym.asymmetric import PIXELS, STATE, AsymmetricReplayBuffer

    img = spaces.Box(0, 255, (9, 84, 84), np.uint8)
    space = spaces.Dict({PIXELS: img, STATE: spaces.Box(-np.inf, np.inf, (2,), np.float32)})
    buf = AsymmetricReplayBuffer(8, space, spaces.Box(-0.7, 0.7, (1,)), mirror=True, pad=0)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (1, 9, 84, 84), dtype=np.uint8)
    for _ in range(8):
        buf.add({PIXELS: frame, STATE: np.array([[0.3, 0.1]], np.float32)},
                {PIXELS: frame[..., ::-1].copy(), STATE: np.array([[0.4, 0.2]], np.float32)},
                np.array([[0.5]], np.float32), np.zeros(1), np.zeros(1), [{}])
    s = buf.sample(64)
    flipped = s.actions[:, 0] < 0
    assert 10 <= int(flipped.sum()) <= 54
    f = torch.as_tensor(frame[0])
    for i in range(64):
        sign = -1.0 if flipped[i] else 1.0
        assert torch.allclose(s.observations[STATE][i], sign * torch.tensor([0.3, 0.1]))
        assert torch.allclose(s.next_observations[STATE][i], sign * torch.tensor([0.4, 0.2]))
        assert torch.equal(s.observations[PIXELS][i].to(torch.uint8), torch.flip(f, (-1,)) if flipped[i] else f)
    with pytest.raises(ValueError, match="expected a dict observation space with keys 'pixels' and 'state'"):
        AsymmetricReplayBuffer(8, img, spaces.Box(-0.7, 0.7, (1,)))
    with pytest.raises(ValueError, match="symmetric action space.*set mirror = false"):
        AsymmetricReplayBuffer(8, space, spaces.Box(np.array([0.0]), np.array([1.0])), mirror=True)


@pytest.mark.slow
def test_cli_train_runs_a_recipe(tmp_path, capsys):
    """``roa-gym train`` through ``main()`` in this process (the card's command line comes from the parsed
    arguments, not from sys.argv, so no separate interpreter is needed)."""
    res = run_main(["train", "sac-pendulum-yin-state", "--timesteps", "200", "--out", str(tmp_path / "cli")], capsys)
    assert res.returncode == 0, res.stderr[-2000:]
    card = _card(tmp_path / "cli")
    assert card["training"]["steps"] == 200
    assert "--timesteps 200" in card["training"]["command"]


def test_bad_recipes_give_one_line_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape("expected a recipe file or one of [")):
        load_recipe("no-such-recipe")
    bad = tmp_path / "bad.toml"
    bad.write_text('[recipe]\ntask = "pendulum-yin-state"\n')
    with pytest.raises(ValueError, match=re.escape("expected [recipe] algorithm = ..., actual value: missing in")):
        load_recipe(bad)
    bad.write_text('[recipe]\ntask = "pendulum-yin-state"\nalgorithm = "SAC"\n[hyperparmas]\n')
    with pytest.raises(ValueError, match=re.escape("actual value: ['hyperparmas']")):
        load_recipe(bad)
    drq = '[recipe]\ntask = "pendulum-yin-{}"\nalgorithm = "SAC-DrQ"\n[drq]\ncritic = "{}"\n'
    for text, message in [
        (drq.format("pixels", "frames"), 'expected [drq] critic = "pixels"'),
        (drq.format("pixels", "state") + "[roa]\n", "drop [roa] and estimate the bundle's ROA after training"),
        (drq.format("state", "state"), 'expected [drq] critic = "state" on a pixel task'),
        ('[recipe]\ntask = "pendulum-yin-state"\nalgorithm = "NOPE"\n',
         "expected an SB3 or sb3-contrib algorithm name"),
    ]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=re.escape(message)):
            train(bad, total_timesteps=10, out_dir=tmp_path / "x", verbose=0)


@pytest.fixture(scope="module")
def distilled_student(tmp_path_factory):
    """The distill recipe's bundle at a smoke budget (2 DAgger rounds), trained once for the two tests below (one
    xdist group, so one worker trains it)."""
    return train("distill-pendulum-yin-pixels", total_timesteps=60, out_dir=tmp_path_factory.mktemp("distill") / "s",
                 verbose=0, overrides={"distill": {"teacher": "agents/yin-nn-controller", "iterations": 2,
                                                   "episodes": 2, "n_envs": 2, "epochs": 1},
                                       "train": {"n_eval_episodes": 1, "max_episode_steps": 20}})


@pytest.mark.slow
@pytest.mark.xdist_group("distilled-student")
def test_distill_recipe_makes_a_pixel_student_in_the_drq_checkpoint_format(distilled_student):
    from stable_baselines3 import SAC

    from roa_gym.drq import DrQEncoder, DrQSACPolicy

    out = distilled_student
    card = _card(out)
    assert card["observation"]["mode"] == "pixels"
    assert card["training"]["path"].startswith("distillation (DAgger")
    assert card["training"]["dagger_rounds"] == 2
    rounds = pd.read_csv(out / "logs" / "distill.csv")
    assert rounds["beta"].tolist() == [1.0, 0.5]
    model = SAC.load(out / "model.zip")
    assert isinstance(model.policy, DrQSACPolicy)
    assert isinstance(model.policy.actor.features_extractor, DrQEncoder)


@pytest.mark.slow
@pytest.mark.xdist_group("distilled-student")
def test_a_warm_started_distillation_goes_on_from_the_earlier_student(tmp_path, distilled_student):
    """checkpoint: the latest student after each round, usable as an init_student. init_student: the new
    student starts with the earlier one's actor (same actions before any fit);
    first_round shifts the DAgger schedule; the state head starts from a least-squares readout (finite R^2 in
    round 0); a missing or mismatched source is a one-line error naming the fix."""
    from roa_gym.distill import SMALL_STUDENT, distill
    from roa_gym.tasks import load_task

    earlier = distilled_student  # the recipe's student (2 rounds), as a run of the recipe left it
    teacher, tt, st = "agents/yin-nn-controller", load_task("pendulum-yin-state"), load_task("pendulum-yin-pixels")
    kw = dict(iterations=2, episodes=2, episode_steps=10, n_envs=2, beta0=0.5, verbose=0)
    warm, rounds = distill(teacher, tt, st, epochs=0, init_student=earlier, first_round=2, state_weight=1.0, **kw)
    assert [r["beta"] for r in rounds] == [0.25, 0.125]
    assert np.isfinite(rounds[0]["state_r2_mean"])
    from stable_baselines3 import SAC

    src = SAC.load(earlier / "model.zip", device="cpu")
    env = st.make_env()
    obs = np.stack([env.reset(options={"state": np.array([th, 0.0])})[0] for th in (-0.3, 0.0, 0.4)])
    env.close()
    chw = obs.transpose(0, 3, 1, 2)
    np.testing.assert_allclose(warm.predict(chw, deterministic=True)[0], src.predict(chw, deterministic=True)[0])
    ck = tmp_path / "ck" / "student.zip"  # the per-round checkpoint holds the latest student, and warm-starts one
    fresh, _ = distill(teacher, tt, st, epochs=1, checkpoint=ck, **kw)
    assert not np.allclose(fresh.predict(chw, deterministic=True)[0], src.predict(chw, deterministic=True)[0])
    assert sorted(p.name for p in ck.parent.iterdir()) == ["student.zip"]  # no temporary file left behind
    np.testing.assert_allclose(SAC.load(ck, device="cpu").predict(chw, deterministic=True)[0],
                               fresh.predict(chw, deterministic=True)[0], rtol=1e-6)
    again, _ = distill(teacher, tt, st, epochs=0, init_student=ck, first_round=2, **kw)
    np.testing.assert_allclose(again.predict(chw, deterministic=True)[0], fresh.predict(chw, deterministic=True)[0],
                               rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="train that student first or fix the path"):
        distill(teacher, tt, st, epochs=0, init_student=tmp_path / "nowhere", **kw)
    with pytest.raises(ValueError, match="use the same \\[distill\\] student settings"):
        distill(teacher, tt, st, epochs=0, init_student=earlier, student={**SMALL_STUDENT, "features_dim": 20}, **kw)


@pytest.mark.xdist_group("distilled-student")
def test_calibrating_a_student_moves_its_action_at_x_e_to_the_teachers(distilled_student):
    """[distill] calibrate: after its last passes the student's action at x_e's frames is the teacher's there, by a
    shift of the actor's last bias (the pre-tanh actions elsewhere move by that same shift); a target given by hand
    is met too."""
    from stable_baselines3 import SAC

    from roa_gym.distill import calibrate_at_equilibrium, distill
    from roa_gym.policies import load_policy
    from roa_gym.tasks import load_task

    teacher, tt, st = "agents/yin-nn-controller", load_task("pendulum-yin-state"), load_task("pendulum-yin-pixels")
    kw = dict(iterations=1, episodes=1, episode_steps=5, n_envs=1, beta0=0.5, verbose=0)
    env = st.make_env()
    obs = np.stack([env.reset(options={"state": np.array([th, 0.0])})[0] for th in (0.0, 0.4)]).transpose(0, 3, 1, 2)
    env.close()
    before = SAC.load(distilled_student / "model.zip", device="cpu")
    model, _ = distill(teacher, tt, st, epochs=0, init_student=distilled_student, first_round=2, calibrate=True, **kw)
    want = float(load_policy(teacher).act(np.zeros((1, 2)))[0, 0])
    got = model.predict(obs, deterministic=True)[0][:, 0]
    old = before.predict(obs, deterministic=True)[0][:, 0]
    assert abs(got[0] - want) < 1e-5 and abs(old[0] - want) > 1e-3  # it was off before, and is the teacher's now

    def pre_tanh(m):
        return np.arctanh(m.policy.scale_action(m.predict(obs, deterministic=True)[0]))[:, 0]

    np.testing.assert_allclose(pre_tanh(model) - pre_tanh(before), pre_tanh(model)[0] - pre_tanh(before)[0],
                               atol=1e-4)
    shift = calibrate_at_equilibrium(model, st, 0.5)
    assert shift.shape == (1,) and abs(model.predict(obs[:1], deterministic=True)[0][0, 0] - 0.5) < 1e-5


@pytest.mark.slow
def test_distill_episodes_end_outside_terminate_half_width():
    """DAgger keeps no frames of a fallen pole: an episode ends once the state leaves the box."""
    from roa_gym.distill import distill
    from roa_gym.tasks import load_task

    kw = dict(iterations=1, episodes=2, episode_steps=15, n_envs=2, epochs=1, reset_half_width=[0.5, 0.3, 0.5, 0.5],
              verbose=0)
    teacher, tt, st = "agents/sac-cartpole-balance-state", load_task("cartpole-balance-state"), load_task(
        "cartpole-balance-pixels")
    _, full = distill(teacher, tt, st, **kw)
    _, cut = distill(teacher, tt, st, terminate_half_width=[0.01, 0.01, 0.01, 0.01], **kw)
    assert full[0]["samples"] == 30 and full[0]["rollout_mean_steps"] == 15
    assert cut[0]["samples"] == 2 and cut[0]["rollout_mean_steps"] == 1  # the first step leaves the box


@pytest.mark.parametrize("padding", ["reset", "zero"])
def test_a_frame_stacked_teacher_sees_the_stack_its_own_task_would_give(padding):
    """A teacher on cartpole-double-positions-r4 (the positions of the last 3 steps) is fed, per env copy, the stack
    that task's own env shows along the same trajectory, padded at the start as the task pads (the reset's positions
    repeated, or zeros); two copies' histories stay apart, and start() begins a copy again."""
    from dataclasses import replace

    from roa_gym.distill import _Teacher
    from roa_gym.tasks import load_task

    class Seen:  # a policy that remembers what it was shown
        def __init__(self):
            self.batches = []

        def act(self, obs):
            self.batches.append(np.array(obs, copy=True))
            return np.zeros((len(obs), 1), np.float32)

    task = replace(load_task("cartpole-double-positions-r4"), frame_pad=padding)
    pol = Seen()
    teacher = _Teacher(pol, task)
    envs = [task.make_env() for _ in range(2)]
    starts = [np.array([0.05, 0.03, -0.02, 0.3, -0.4, 0.5]), np.array([-0.1, -0.02, 0.04, 0.0, 0.2, -0.3])]
    for _ in range(2):  # the second time from fresh resets
        want = [e.reset(state=x)[0] for e, x in zip(envs, starts)]
        teacher.start([0, 1])
        for a in (0.4, -0.7, 0.2, 0.9):
            states = np.stack([e.get_wrapper_attr("get_state")() for e in envs])
            teacher.act(states[::-1], [1, 0])  # the rows in another order than the copies
            got = pol.batches[-1][::-1]
            np.testing.assert_allclose(got, np.stack(want), atol=1e-12)
            want = [e.step(np.array([a]))[0] for e in envs]
    with pytest.raises(ValueError, match="expected the env copies' indices"):
        teacher.act(states)
    for e in envs:
        e.close()


@pytest.mark.slow
def test_dart_noise_perturbs_the_executed_teacher_actions_and_keeps_the_labels_clean():
    import gymnasium as gym

    from roa_gym.distill import _Teacher, collect, make_student
    from roa_gym.policies import load_policy
    from roa_gym.recipes import project_root
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import near_equilibrium_sampler

    class Recorder(gym.Wrapper):  # the real pixel env, remembering what it was asked to do
        def __init__(self, env):
            super().__init__(env)
            self.actions = []

        def step(self, action):
            self.actions.append(np.asarray(action, np.float32).copy())
            return self.env.step(action)

    tt, st = load_task("cartpole-balance-state"), load_task("cartpole-balance-pixels")
    teacher = _Teacher(load_policy(project_root() / "agents" / "sac-cartpole-balance-state"), tt)
    sampler = near_equilibrium_sampler(st.spec, [0.1, 0.05, 0.1, 0.1])
    for noise in (0.0, 0.3):
        envs = [Recorder(st.make_env()) for _ in range(2)]
        student = make_student(envs[0])
        _, labels, _, _ = collect(envs, student, teacher, beta=1.0, episodes=2, episode_steps=12, sampler=sampler,
                               rng=np.random.default_rng(0), teacher_noise=noise)
        executed = np.stack([envs[i].actions[t] for t in range(12) for i in range(2)])  # lockstep order
        gap = executed - np.clip(labels, -1, 1)
        if noise == 0:
            np.testing.assert_allclose(gap, 0, atol=1e-6)
        else:  # labels stay the teacher's own actions; what ran was off by ~0.3 of the half-range
            assert 0.15 < np.std(gap) < 0.45 and np.all(np.abs(labels) <= 1 + 1e-6)
        for e in envs:
            e.close()


@pytest.mark.slow
def test_the_state_head_teaches_the_encoder_to_read_the_state_off_frames_it_has_not_seen():
    """state_weight > 0: the student's encoder learns the state (here the cart's position, the most visible
    component of the one-pole frames); held-out frames are read with R^2 well above the untrained head's."""
    from roa_gym.distill import StateHead, _Teacher, collect, fit, make_student, state_readout
    from roa_gym.policies import load_policy
    from roa_gym.recipes import project_root
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import near_equilibrium_sampler

    torch.manual_seed(0)
    tt, st = load_task("cartpole-balance-state"), load_task("cartpole-balance-pixels")
    teacher = _Teacher(load_policy(project_root() / "agents" / "sac-cartpole-balance-state"), tt)
    envs = [st.make_env() for _ in range(4)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    rng = np.random.default_rng(0)
    sampler = near_equilibrium_sampler(st.spec, [0.6, 0.1, 0.3, 0.3])
    frames, labels, states, _ = collect(envs, make_student(envs[0]), teacher, beta=1.0, episodes=12, episode_steps=40,
                                        sampler=sampler, rng=rng)
    assert frames.shape[0] == labels.shape[0] == states.shape[0] == 480 and states.shape[1] == st.spec.n
    train_i, test_i = np.arange(400), np.arange(400, 480)  # the held-out frames are whole episodes
    student = make_student(envs[0])
    head = StateHead(50, st.spec.xe, states[train_i].std(0) + 1e-3)
    before = state_readout(student, head, frames[test_i], states[test_i])
    fit(student, frames[train_i], labels[train_i], epochs=5, rng=rng, states=states[train_i], state_head=head,
        state_weight=1.0)
    after = state_readout(student, head, frames[test_i], states[test_i])
    assert before[0] < 0.2 and after[0] > 0.6, (before, after)
    with pytest.raises(ValueError, match="one state per frame stack"):
        fit(student, frames[:10], labels[:10], epochs=1, rng=rng, states=states[:9], state_head=head, state_weight=1.0)
    for e in envs:
        e.close()


def test_training_env_terminates_outside_the_box_and_monitor_ends_the_episode(tmp_path):
    from roa_gym.tasks import load_task
    from roa_gym.train import make_train_env

    task = load_task("pendulum-yin-state")
    recipe = {"train": {"terminate_half_width": [0.3, 5.0], "max_episode_steps": 100}}
    env = make_train_env(task, recipe, seed=0, monitor_dir=str(tmp_path))
    env.reset(options={"state": [0.25, 0.0]})  # inside the box; with no torque the pendulum falls out of it
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        _, _, term, trunc, _ = env.step(np.zeros(1))
        steps += 1
    assert term and not trunc and steps < 100
    angle = env.get_wrapper_attr("get_state")()[0]
    assert abs(angle) > 0.3
    env.reset(options={"state": [0.0, 0.0]})  # the equilibrium stays inside: the TimeLimit ends it
    for _ in range(100):
        _, _, term, trunc, _ = env.step(np.zeros(1))
        assert not term
    assert trunc
    env.close()
    monitor = pd.read_csv(tmp_path / "monitor.csv", skiprows=1)
    assert list(monitor["l"]) == [steps, 100]
    with pytest.raises(ValueError, match="terminate_half_width > 0"):
        make_train_env(task, {"train": {"terminate_half_width": [0.0, 1.0]}}, seed=0)


def test_training_action_repeat_holds_each_action_k_env_steps_with_shaping_at_every_step(tmp_path):
    from roa_gym.tasks import load_task
    from roa_gym.train import make_train_env

    task = load_task("pendulum-yin-state")
    shaped = {"state_cost": [1.0, 0.1], "max_episode_steps": 10}
    plain = make_train_env(task, {"train": shaped}, seed=0)
    held = make_train_env(task, {"train": {**shaped, "action_repeat": 4}}, seed=0, monitor_dir=str(tmp_path))
    x0 = [0.3, -0.2]
    plain.reset(options={"state": x0})
    held.reset(options={"state": x0})
    u = np.array([0.5])
    rewards = [plain.step(u)[1] for _ in range(4)]  # four env steps, each shaped
    _, r, term, trunc, _ = held.step(u)
    np.testing.assert_allclose(held.get_wrapper_attr("get_state")(), plain.get_wrapper_attr("get_state")())
    assert r == pytest.approx(sum(rewards)) and not (term or trunc)
    for _ in range(3):  # 4 + 4 + 2 env steps: the TimeLimit (env steps) ends the third agent step early
        _, _, term, trunc, _ = held.step(u)
        if trunc:
            break
    assert trunc
    held.close()
    plain.close()
    assert list(pd.read_csv(tmp_path / "monitor.csv", skiprows=1)["l"]) == [10]  # the Monitor counts env steps
    with pytest.raises(ValueError, match="action_repeat >= 1"):
        make_train_env(task, {"train": {"action_repeat": 0}}, seed=0)


def test_training_observation_noise_perturbs_what_the_agent_reads_not_the_state(tmp_path):
    """[train] observation_noise: the agent's observation is the clean one plus noise of the given std per entry
    (seeded), while the state, the reward and the episode end come from the true state."""
    from roa_gym.tasks import load_task
    from roa_gym.train import make_train_env

    task = load_task("pendulum-yin-state")
    base = {"state_cost": [1.0, 0.1], "max_episode_steps": 400}
    clean = make_train_env(task, {"train": base}, seed=0)
    noisy = make_train_env(task, {"train": {**base, "observation_noise": [0.0, 0.5]}}, seed=0)
    again = make_train_env(task, {"train": {**base, "observation_noise": [0.0, 0.5]}}, seed=0)
    x0 = [0.1, 0.0]
    obs_c, obs_n, obs_a = [clean.reset(options={"state": x0})[0]], [noisy.reset(options={"state": x0})[0]], \
        [again.reset(options={"state": x0})[0]]
    u = np.array([0.05])
    for _ in range(300):
        oc, rc, *_ = clean.step(u)
        on, rn, *_ = noisy.step(u)
        obs_c.append(oc), obs_n.append(on), obs_a.append(again.step(u)[0])
        assert rn == rc  # the shaping reads the true state
    np.testing.assert_allclose(noisy.get_wrapper_attr("get_state")(), clean.get_wrapper_attr("get_state")())
    err = np.asarray(obs_n) - np.asarray(obs_c)
    assert np.all(err[:, 0] == 0) and abs(err[:, 1].std() - 0.5) < 0.06 and abs(err[:, 1].mean()) < 0.08
    np.testing.assert_array_equal(obs_n, obs_a)  # seeded: the same noise again
    for e in (clean, noisy, again):
        e.close()
    with pytest.raises(ValueError, match="observation_noise as one std or 2"):
        make_train_env(task, {"train": {"observation_noise": [0.1, 0.1, 0.1]}}, seed=0)
    with pytest.raises(ValueError, match="observation_noise >= 0"):
        make_train_env(task, {"train": {"observation_noise": -0.1}}, seed=0)


@pytest.mark.slow
def test_checkpoints_keep_the_latest_and_a_resumed_run_finishes_the_budget(tmp_path):
    from stable_baselines3 import SAC

    from roa_gym.train import latest_checkpoint

    out = tmp_path / "agent"
    ov = {"hyperparams": {"learning_starts": 250}, "train": {"n_eval_episodes": 1, "checkpoint_freq": 100}}
    train("sac-pendulum-yin-state", total_timesteps=300, out_dir=out, verbose=0, overrides=ov)
    ckpt = out / "logs" / "checkpoints"
    info = latest_checkpoint(ckpt)
    assert info["steps"] == 300 and info["wall_s"] > 0
    assert sorted(p.name for p in ckpt.iterdir()) == ["latest.json", "model_300_steps.zip",
                                                      "model_replay_buffer_300_steps.pkl"]  # older ones deleted
    assert SAC.load(ckpt / info["model"]).num_timesteps == 300
    # a run "killed" at 300 of 500 steps goes on from its checkpoint: model, replay buffer and step count
    train("sac-pendulum-yin-state", total_timesteps=500, out_dir=out, verbose=0, overrides=ov, resume=True)
    card = _card(out)
    assert card["training"]["steps"] == 500 and card["training"]["resumed_from"] == 300
    assert card["training"]["train"]["checkpoint_freq"] == 100
    model = SAC.load(out / "model.zip")
    assert model.num_timesteps == 500
    assert latest_checkpoint(ckpt)["steps"] == 500
    assert (out / "logs" / "progress-to-300.csv").is_file() and (out / "logs" / "progress.csv").is_file()
    monitor = pd.read_csv(out / "logs" / "monitor.csv", skiprows=1)
    assert monitor["l"].sum() == 400  # 200-step episodes: the first run's and the resumed run's, appended
    with pytest.raises(ValueError, match="checkpoint_freq"):
        train("sac-pendulum-yin-state", total_timesteps=300, out_dir=tmp_path / "b", verbose=0, resume=True)
    # a resumed run may change the discount (read at each update), not the buffer's size (baked in)
    ov2 = {**ov, "hyperparams": {**ov["hyperparams"], "gamma": 0.9, "learning_rate": 3e-4}}
    train("sac-pendulum-yin-state", total_timesteps=700, out_dir=out, verbose=0, overrides=ov2, resume=True)
    model = SAC.load(out / "model.zip")
    assert model.num_timesteps == 700 and model.gamma == 0.9 and model.lr_schedule(1.0) == 3e-4
    assert model.actor.optimizer.param_groups[0]["lr"] == 3e-4
    # and may fix the temperature that it had learned ("auto"): a number, not a new "auto"
    ov4 = {**ov2, "hyperparams": {**ov2["hyperparams"], "ent_coef": 0.02}}
    train("sac-pendulum-yin-state", total_timesteps=800, out_dir=out, verbose=0, overrides=ov4, resume=True)
    model = SAC.load(out / "model.zip")
    assert model.ent_coef_optimizer is None and float(model.ent_coef_tensor) == pytest.approx(0.02)
    with pytest.raises(ValueError, match="expected \\[hyperparams\\] ent_coef on --resume to be a fixed number"):
        train("sac-pendulum-yin-state", total_timesteps=900, out_dir=out, verbose=0,
              overrides={**ov, "hyperparams": {**ov2["hyperparams"], "ent_coef": "auto_0.5"}}, resume=True)
    ov3 = {**ov, "hyperparams": {**ov4["hyperparams"], "buffer_size": 1234}}
    with pytest.raises(ValueError, match=r"expected \[hyperparams\] buffer_size to match the checkpoint's"):
        train("sac-pendulum-yin-state", total_timesteps=900, out_dir=out, verbose=0, overrides=ov3, resume=True)
    assert latest_checkpoint(ckpt)["steps"] == 800  # the refused resumes left the checkpoint as it was
