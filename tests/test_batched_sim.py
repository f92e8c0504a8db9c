"""Batched MuJoCo stepping (roa_gym.batched_mujoco): the same bits as the env stepped one row at a time."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("mujoco")

from roa_gym.batched_mujoco import batched_stepper  # noqa: E402
from roa_gym.rollout import GymClosedLoop  # noqa: E402
from roa_gym.tasks import load_task  # noqa: E402

TASKS = ["invertedpendulum-v5", "cartpole-balance-state"]


def _task(name):
    if name.startswith("cartpole"):
        pytest.importorskip("dm_control")
        pytest.importorskip("shimmy")
    return load_task(name)


def _starts(spec, b, scale, seed=0):
    rng = np.random.default_rng(seed)
    return spec.xe + scale * rng.uniform(-1, 1, (b, spec.n))


@pytest.mark.parametrize("name", TASKS)
def test_stepper_matches_env_step_bit_for_bit(name):
    """From the same states and actions, every row's observation, state, reward and termination after each step
    equal those of env.step on a twin copy, bit for bit (actions include large ones, so rows leave the box)."""
    task = _task(name)
    b, steps = 6, 40
    envs = [task.make_env() for _ in range(b)]
    twins = [task.make_env() for _ in range(b)]
    stepper = batched_stepper(envs)
    assert stepper is not None and len(stepper) == b
    x0 = _starts(task.spec, b, 0.1)
    space = envs[0].action_space
    rng = np.random.default_rng(1)
    for i in range(b):
        o1, _ = envs[i].reset(seed=i, options={"state": x0[i]})
        o2, _ = twins[i].reset(seed=i, options={"state": x0[i]})
        assert np.array_equal(o1, o2)
    rows = np.arange(b)
    for _ in range(steps):
        a = rng.uniform(space.low, space.high, (b, *space.shape)).astype(space.dtype) * 1.5
        a = np.clip(a, space.low, space.high)
        obs, parts, term, raised, state = stepper.step(rows, a)
        (rew,) = stepper.rewards([parts])
        assert not raised.any()
        for i in range(b):
            o, r, t, _, _ = twins[i].step(a[i])
            assert obs[i].dtype == np.asarray(o).dtype
            assert obs[i].tobytes() == np.asarray(o).tobytes(), (i, obs[i], o)
            assert state[i].tobytes() == twins[i].get_wrapper_attr("get_state")().tobytes()
            assert float(rew[i]) == float(r) and bool(term[i]) == bool(t)
    # something happened: the states moved away from the start
    assert np.abs(state - x0).max() > 0.05


@pytest.mark.parametrize("name", [*TASKS, "cartpole-double-state"])
def test_closed_loop_batched_equals_env_stepped(name):
    """A closed loop with the batched stepper gives the same Rollout (finals, trajectories, actions, returns, steps,
    flags) as with every copy stepped through its env, under a real policy; large starts terminate or fail. On
    dm_control the batched side also resets the rows in the stepper and builds its copies by deep copy, the other
    through each env's reset and the task's factory."""
    task = _task(name)
    spec = task.spec

    def policy(obs):  # a fixed linear feedback, batched
        obs = np.asarray(obs, dtype=np.float64)
        w = np.linspace(0.5, 2.0, obs.shape[1])
        return np.clip((obs @ w)[:, None], -1.0, 1.0).astype(np.float32)

    x0 = np.concatenate([_starts(spec, 5, 0.05), _starts(spec, 4, 1.5, seed=3)])
    outs = []
    for batched in (True, False):
        with GymClosedLoop(task, policy, n_envs=4, batched=batched) as loop:
            outs.append(loop.rollout(x0, 60, return_trajectories=True, tail_from=10))
            assert (loop._pool._batched() is not None) == batched
            if name.startswith("cartpole") and batched:
                assert loop._pool._batched().resets
    a, b = outs
    for f in ("final", "terminated", "diverged", "steps", "returns", "tail", "states", "actions"):
        assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes(), f
    if name == "invertedpendulum-v5":
        assert a.terminated.any() and not a.terminated.all()


@pytest.mark.parametrize("name", ["cartpole-balance-state", "cartpole-double-state"])
def test_stepper_reset_leaves_the_env_resets_data(name):
    """dm_control's stepper resets a row itself (one mj_resetData, the state written, one mj_forward): every MjData
    array and the observation are the bits the env's own reset (``ResetToState``, two more forwards around the task's
    random initial state) leaves, after a history that dirtied the data."""
    task = _task(name)
    twin, env = task.make_env(), task.make_env()
    for e in (twin, env):
        e.reset(seed=0)
        for k in range(30):
            e.step(np.array([0.7 * np.sin(k)]))
    stepper = batched_stepper([env])
    assert stepper.resets
    x0 = _starts(task.spec, 3, 0.3, seed=1)
    for j in range(3):
        o_env, _ = twin.reset(seed=5 + j, options={"state": x0[j]})
        obs, state = stepper.reset(np.arange(1), x0[j:j + 1])
        assert obs[0].tobytes() == np.asarray(o_env).tobytes()
        assert state[0].tobytes() == twin.get_wrapper_attr("get_state")().tobytes()
        da, db = twin.unwrapped._env.physics.data.ptr, stepper.datas[0]
        fields = [f for f in dir(da) if not f.startswith("_") and isinstance(getattr(da, f, None), np.ndarray)]
        assert len(fields) > 50
        assert [f for f in fields if getattr(da, f).tobytes() != getattr(db, f).tobytes()] == []
        for k in range(5):  # and the steps after it
            a = np.array([[0.5 - 0.2 * k]])
            o_env, *_ = twin.step(a[0])
            assert stepper.step(np.arange(1), a)[0][0].tobytes() == np.asarray(o_env).tobytes()


def test_pixel_stepper_matches_the_wrapped_env_with_a_supersampled_render():
    """The two-pole cartpole rendered at 3x and area-averaged (``[render] supersample = 3``, as its finer-frame student
    phases were trained): the batched stepper's shared renderer draws at the render's size, and each row's wrapper
    averages it, so its frames are env.step's bit for bit."""
    _task("cartpole-double-pixels")
    task = load_task("cartpole-double-pixels", render={"supersample": 3})
    b = 2
    envs, twins = [task.make_env() for _ in range(b)], [task.make_env() for _ in range(b)]
    stepper = batched_stepper(envs)
    assert stepper is not None
    x0 = _starts(task.spec, b, 0.1)
    for i in range(b):
        envs[i].reset(seed=i, options={"state": x0[i]})
        twins[i].reset(seed=i, options={"state": x0[i]})
    rng, rows = np.random.default_rng(2), np.arange(b)
    for _ in range(4):
        a = rng.uniform(-1, 1, (b, 1)).astype(np.float32)
        obs, *_ = stepper.step(rows, a)
        for i in range(b):
            o, *_ = twins[i].step(a[i])
            assert obs[i].shape == (84, 84, 9) and obs[i].tobytes() == np.asarray(o).tobytes()
    assert type(stepper._renderer).__name__ == "SharedFrameRenderer"
    for e in envs + twins:
        e.close()


def test_pixel_stepper_matches_the_wrapped_env_bit_for_bit():
    """dm_control's cartpole seen in stacked frames with each action held 4 steps (cartpole-balance-pixels): the
    stepper's observations (one renderer for all rows, each row's own PixelObservation and FrameStack), states and
    rewards (ActionRepeat's sums) equal env.step's on twin copies, bit for bit; a closed loop under the shipped pixel
    agent gives the same Rollout batched and not, large starts included."""
    from roa_gym.policies import load_policy

    task = _task("cartpole-balance-pixels")
    b = 3
    envs, twins = [task.make_env() for _ in range(b)], [task.make_env() for _ in range(b)]
    stepper = batched_stepper(envs)
    assert stepper is not None and stepper.repeat == 4 and not stepper.resets
    x0 = _starts(task.spec, b, 0.1)
    for i in range(b):
        o1, _ = envs[i].reset(seed=i, options={"state": x0[i]})
        o2, _ = twins[i].reset(seed=i, options={"state": x0[i]})
        assert np.array_equal(o1, o2)
    rng, rows = np.random.default_rng(1), np.arange(b)
    for _ in range(12):
        a = rng.uniform(-1, 1, (b, 1)).astype(np.float32)
        obs, parts, _, raised, state = stepper.step(rows, a)
        (rew,) = stepper.rewards([parts])
        assert not raised.any()
        for i in range(b):
            o, r, *_ = twins[i].step(a[i])
            assert obs[i].tobytes() == np.asarray(o).tobytes()
            assert state[i].tobytes() == twins[i].get_wrapper_attr("get_state")().tobytes()
            assert float(rew[i]) == float(r)
    # the frames came from one shared renderer (the first copy's GL context), not each copy's camera
    assert type(stepper._renderer).__name__ == "SharedFrameRenderer"
    for e in envs + twins:
        e.close()
    policy = load_policy("agents/distill-cartpole-balance-pixels")
    x0 = np.concatenate([_starts(task.spec, 3, 0.05), _starts(task.spec, 2, 1.5, seed=3)])
    outs = []
    for batched in (True, False):
        with GymClosedLoop(task, policy, n_envs=5, batched=batched) as loop:
            outs.append(loop.rollout(x0, 25, return_trajectories=True, tail_from=5))
            assert (loop._pool._batched() is not None) == batched
    for f in ("final", "terminated", "diverged", "steps", "returns", "tail", "states", "actions"):
        assert np.asarray(getattr(outs[0], f)).tobytes() == np.asarray(getattr(outs[1], f)).tobytes(), f
    assert np.abs(outs[0].states[3:, -1] - x0[3:]).max() > 0.1  # the large starts moved


def test_pixel_stepper_without_a_fixed_camera_renders_each_row_through_its_own_wrapper():
    """With dm_control's free camera (no camera_id) the shared renderer does not apply: each row's PixelObservation
    renders its frame, and the observations are still env.step's bit for bit."""
    _task("cartpole-balance-pixels")  # skips without dm_control
    task = load_task("cartpole-balance-pixels", render={"camera_id": None})
    envs, twins = [task.make_env() for _ in range(2)], [task.make_env() for _ in range(2)]
    stepper = batched_stepper(envs)
    x0 = _starts(task.spec, 2, 0.1)
    for i in range(2):
        envs[i].reset(seed=i, options={"state": x0[i]})
        twins[i].reset(seed=i, options={"state": x0[i]})
    for k in range(3):
        a = np.full((2, 1), 0.3 * k - 0.2, np.float32)
        obs = stepper.step(np.arange(2), a)[0]
        for i in range(2):
            assert obs[i].tobytes() == np.asarray(twins[i].step(a[i])[0]).tobytes()
    assert stepper._renderer is False
    for e in envs + twins:
        e.close()


def test_unsupported_env_is_stepped_as_before():
    """An env the modules do not reproduce (a classic-control env other than Pendulum-v1 and CartPole-v1, or a MuJoCo
    env rendering pixels) gets no stepper."""
    import gymnasium as gym

    assert batched_stepper([gym.make("MountainCarContinuous-v0")]) is None
    env = gym.make("InvertedPendulum-v5", render_mode="rgb_array")
    assert batched_stepper([env]) is None
    env.close()


@pytest.mark.parametrize("agent", ["agents/rl-zoo/sac/Pendulum-v1_1", "agents/rl-zoo/ppo/CartPole-v1_1",
                                   "agents/rl-zoo/ppo/Pendulum-v1_1", "agents/sac-invertedpendulum-v5"])
def test_policy_direct_forward_same_bits_as_predict(agent):
    """SB3Policy.act's direct forward (no per-call predict overhead) gives model.predict's actions bit for bit, at
    every block size (gSDE actors included: the zoo's SAC and PPO on Pendulum), and still after the policy was put in
    training mode (it is put back in eval mode)."""
    from roa_gym.policies import load_policy

    p = load_policy(agent)
    rng = np.random.default_rng(0)
    for b in (1, 5, 64):
        obs = rng.standard_normal((b, *p.observation_space.shape)) * 2
        fast = p.act(obs)
        ref, _ = p.model.predict(p._preprocess(obs), deterministic=True)
        assert fast.dtype == ref.dtype and fast.tobytes() == ref.tobytes()
    assert p._forward  # the direct path was taken
    p.model.policy.set_training_mode(True)
    again = p.act(obs)
    assert not p.model.policy.training and again.tobytes() == fast.tobytes()


def test_discrete_direct_forward_near_a_tie_is_predicts_argmax():
    """A discrete actor's act takes the argmax of its logits where the top two are far apart, and the categorical's own
    steps near a tie: observations bisected onto the line where the zoo PPO's two CartPole logits cross (where the
    plain argmax of the logits differs from predict's for some) give predict's actions bit for bit, alone and mixed
    with far rows."""
    import torch

    from roa_gym.policies import load_policy
    from roa_gym.policies.sb3 import _TIE_RTOL

    p = load_policy("agents/rl-zoo/ppo/CartPole-v1_1")
    pol = p.model.policy

    def logits(o):
        with torch.inference_mode():
            x = torch.as_tensor(p._preprocess(np.atleast_2d(o)), dtype=torch.float32)
            return pol.action_net(pol.mlp_extractor.forward_actor(x))

    def side(o):
        lg = logits(o)
        return (lg[:, 0] > lg[:, 1]).numpy()

    rng = np.random.default_rng(1)
    a, b = rng.standard_normal((2, 200, 4)) * 0.5
    cross = side(a) != side(b)
    a, b = a[cross][:60], b[cross][:60]
    for _ in range(60):  # bisect the crossings: both ends within an ulp or two of it
        m = (a + b) / 2
        same = side(m) == side(a)
        a, b = np.where(same[:, None], m, a), np.where(same[:, None], b, m)
    near = np.concatenate([a, b])
    lg = logits(near)
    top = torch.topk(lg, 2, dim=-1).values
    assert bool(torch.all(top[:, 0] - top[:, 1] <= _TIE_RTOL * (1 + top[:, 0].abs())))  # the fallback's rows
    ref, _ = p.model.predict(p._preprocess(near), deterministic=True)
    assert (lg.argmax(dim=1).numpy() != ref).any()  # where the logits' own argmax would be wrong
    far = rng.standard_normal((60, 4)) * 2
    # large batches take the numpy check, a few rows (at most _SMALL_LOGITS logits) the Python one
    for obs in (near, np.concatenate([far[:30], near[:8], far[30:]]), far, near[:1], near[-3:], far[:5],
                np.concatenate([far[:4], near[:1]])):
        ref, _ = p.model.predict(p._preprocess(obs), deterministic=True)
        assert p.act(obs).tobytes() == ref.tobytes()


@pytest.mark.parametrize("n", [2, 3, 7])
def test_the_clear_argmax_of_few_rows_is_the_numpy_one(n):
    """The Python path of the tie check (a few rows) gives numpy's argmax (the first of equal tops) where every row's
    top two are apart, and None exactly where the numpy path says some row is a near-tie."""
    from roa_gym.policies.sb3 import _SMALL_LOGITS, _TIE_RTOL, _clear_argmax

    rng = np.random.default_rng(n)
    rows = _SMALL_LOGITS // n
    for trial in range(200):
        lg = rng.standard_normal((rows, n)).astype(np.float32)
        if trial % 3 == 1:  # a near-tie in one row, at a margin either side of the bar
            r, (i, j) = rng.integers(rows), rng.choice(n, 2, replace=False)
            lg[r, j] = lg[r, i] = lg[r].max() + 0.5
            lg[r, j] += np.float32(rng.choice([0.3, 3.0]) * _TIE_RTOL * (1 + abs(float(lg[r, i]))))
        elif trial % 3 == 2:
            lg = np.round(lg, 1)  # exact ties, also below the top
        top2 = np.sort(lg, axis=1)[:, -2:]
        clear = bool(np.all(top2[:, 1] - top2[:, 0] > _TIE_RTOL * (1.0 + np.abs(top2[:, 1]))))
        got = _clear_argmax(lg)
        assert (got is not None) == clear
        if clear:
            assert got.dtype == np.intp and got.tolist() == lg.argmax(axis=1).tolist()


@pytest.mark.parametrize("name", ["pendulum-v1", "cartpole-v1"])
def test_classic_control_base_step_equals_wrapped_step(name):
    """Copies under step-neutral wrappers only (ResetToState, TimeLimit, OrderEnforcing, PassiveEnvChecker) step
    through the base env: the same Rollout as through the wrappers (CartPole's large starts terminate)."""
    task = load_task(name)
    spec = task.spec

    def policy(obs):
        obs = np.asarray(obs, dtype=np.float64)
        if name == "cartpole-v1":
            return (obs @ np.array([0.5, 1.0, 8.0, 1.5]) > 0).astype(np.int64)
        return np.clip(-(obs @ np.array([1.0, 2.0, 0.5]))[:, None], -2, 2).astype(np.float32)

    x0 = np.concatenate([_starts(spec, 4, 0.05), _starts(spec, 3, 0.6, seed=2)])
    outs = []
    for batched in (True, False):
        with GymClosedLoop(task, policy, n_envs=4, batched=batched) as loop:
            outs.append(loop.rollout(x0, 50, return_trajectories=True))
            base = loop._pool._step[0].__self__
            assert (base is loop._pool.envs[0].unwrapped) == batched
    for f in ("final", "terminated", "diverged", "steps", "returns", "states", "actions"):
        assert np.asarray(getattr(outs[0], f)).tobytes() == np.asarray(getattr(outs[1], f)).tobytes(), f
    if name == "cartpole-v1":
        assert outs[0].terminated.any() and not outs[0].terminated.all()


@pytest.mark.parametrize("name", TASKS)
def test_blow_up_is_flagged_as_by_the_env(name):
    """A start whose velocity makes MuJoCo blow up (its instability warning; dm_control's PhysicsError) is diverged
    with the same final state and step count as when every copy steps through its env."""
    task = _task(name)
    spec = task.spec
    x0 = np.tile(spec.xe, (3, 1))
    x0[1, -1] = 1e15
    x0[2, 0] = 0.01

    def policy(obs):
        return np.zeros((len(obs), 1), np.float32)

    outs = []
    for batched in (True, False):
        with GymClosedLoop(task, policy, n_envs=3, batched=batched) as loop:
            outs.append(loop.rollout(x0, 5))
    a, b = outs
    assert a.diverged.tolist() == b.diverged.tolist() and a.diverged[1] and not a.diverged[0]
    for f in ("final", "steps", "returns", "terminated"):
        assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes(), f
