"""Batched classic-control stepping (roa_gym.batched_classic): the same bits as the env stepped one row at a time."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from roa_gym.batched_classic import classic_stepper
from roa_gym.rollout import GymClosedLoop
from roa_gym.tasks import load_task
from roa_gym.wrappers import ResetToState

NAMES = ["pendulum-v1", "cartpole-v1"]


def _starts(name, b, rng):
    """Starts far and near: Pendulum angles up to +-1000 rad (angle_normalize's modulo) and speeds beyond max_speed
    (clipped), CartPole states on both sides of its thresholds."""
    if name == "pendulum-v1":
        th = rng.uniform(-1, 1, b) * rng.choice([0.1, 3.0, 1e3], b)
        return np.column_stack([th, rng.uniform(-12, 12, b)])
    return rng.uniform(-1, 1, (b, 4)) * np.array([3.0, 3.0, 0.3, 3.0])


def _actions(name, k, rng):
    if name == "pendulum-v1":  # out-of-range torques (clipped), float32 or float64 (the torque's dtype follows),
        a = rng.uniform(-4, 4, (k, 1))  # a few infinite, -0.0 or NaN (np.clip's NaN, not max/min's)
        a[rng.random((k, 1)) < 0.004] = rng.choice([np.inf, -np.inf, -0.0, np.nan])
        return a.astype(rng.choice([np.float32, np.float64]))
    return rng.integers(0, 2, k)


def _bits(x):
    return np.asarray(x).dtype.str, np.asarray(x).tobytes()


@pytest.mark.parametrize("name", NAMES)
def test_stepper_matches_env_step_bit_for_bit(name):
    """From the same states and actions, every row's observation (its dtype too), state, reward and termination after
    each step equal those of env.step on a twin copy, bit for bit; terminated CartPole rows are stepped again (the
    reward of steps_beyond_terminated). After the chunk (sync), each copy's state, last_u / steps_beyond_terminated
    equal the twin's."""
    task = load_task(name)
    b, steps = 48, 150
    envs = [task.make_env() for _ in range(b)]
    twins = [task.make_env() for _ in range(b)]
    stepper = classic_stepper(envs)
    assert stepper is not None and type(stepper).__module__ == "roa_gym.batched_classic" and len(stepper) == b
    rng = np.random.default_rng(0)
    x0 = _starts(name, b, rng)
    for i in range(b):
        o1, _ = envs[i].reset(seed=i, options={"state": x0[i]})
        o2, _ = twins[i].reset(seed=i, options={"state": x0[i]})
        assert _bits(o1) == _bits(o2)
        if name == "pendulum-v1" and abs(x0[i, 0]) > np.pi:  # ResetToState wraps angles: unwrapped ones, written
            envs[i].unwrapped.state, twins[i].unwrapped.state = x0[i].copy(), x0[i].copy()
    alive = np.ones(b, bool)
    n_term = clipped = 0
    parts, twin_rewards = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole's warning about stepping a terminated env (both sides)
        for _ in range(steps):
            rows = np.flatnonzero(alive)
            a = _actions(name, rows.size, rng)
            obs, part, term, raised, state = stepper.step(rows, a)
            assert not raised.any() and obs.dtype == np.float32
            parts.append(part)
            twin_rewards.append([])
            for j, i in enumerate(rows):
                o, r, t, _, _ = twins[i].step(a[j])
                assert _bits(obs[j]) == _bits(o), (i, obs[j], o)
                assert _bits(state[j]) == _bits(twins[i].get_wrapper_attr("get_state")())
                assert bool(term[j]) == t
                twin_rewards[-1].append(float(r))
            if name == "pendulum-v1":
                clipped += int(np.count_nonzero(np.abs(state[:, 1]) == 8.0))
            if name == "cartpole-v1":  # most terminated rows go on a few steps (again terminated or not), then stop
                n_term += int(term.sum())
                alive[rows[term]] = rng.random(int(term.sum())) < 0.8
    # the rewards of the whole chunk at once (as the rollout asks at a chunk's end), which also writes the states back
    rewards = stepper.rewards(parts)
    assert [_bits(r) for r in rewards] == [_bits(np.array(r)) for r in twin_rewards]
    for e, w in zip(envs, twins):
        u, v = e.unwrapped, w.unwrapped
        assert _bits(u.state) == _bits(v.state)
        for attr in ("last_u", "steps_beyond_terminated"):
            if hasattr(v, attr):
                assert type(getattr(u, attr)) is type(getattr(v, attr)) and getattr(u, attr) == getattr(v, attr)
    if name == "cartpole-v1":
        beyond = [w.unwrapped.steps_beyond_terminated for w in twins]
        assert n_term > b and sum(x is not None and x > 0 for x in beyond) > 5  # terminated rows stepped again
        assert not all(beyond)  # and some never terminated
    else:
        assert clipped > b  # the speed clip was hit
        th = np.array([w.unwrapped.state[0] for w in twins])
        assert np.nanmax(np.abs(th)) > 300  # large angles, modulo 2 pi
        assert 0 < np.isnan(th).sum() < b // 4  # a few NaN torques (the same NaN bits as np.clip's)


@pytest.mark.parametrize("name", NAMES)
def test_reset_between_steps_is_noticed(name):
    """A copy reset (to a new state) between two steps is stepped from that state, not from the stepper's cache; the
    other rows' pending steps are kept."""
    task = load_task(name)
    envs = [task.make_env() for _ in range(3)]
    twins = [task.make_env() for _ in range(3)]
    stepper = classic_stepper(envs)
    rng = np.random.default_rng(5)
    x0, x1 = _starts(name, 3, rng) * 0.1, _starts(name, 3, rng) * 0.1
    for e in envs + twins:
        e.reset(seed=0, options={"state": x0[0]})
    rows = np.arange(3)
    for _ in range(2):
        a = _actions(name, 3, rng)
        stepper.step(rows, a)
        for j in rows:
            twins[j].step(a[j])
    envs[1].reset(seed=1, options={"state": x1[1]})
    twins[1].reset(seed=1, options={"state": x1[1]})
    a = _actions(name, 3, rng)
    _, _, _, _, state = stepper.step(rows, a)
    for j in rows:
        twins[j].step(a[j])
        assert _bits(state[j]) == _bits(twins[j].unwrapped.state)
    assert _bits(stepper.states(rows)) == _bits(np.stack([t.unwrapped.state for t in twins]))


@pytest.mark.parametrize("name", NAMES)
def test_batched_reset_equals_env_reset(name):
    """The stepper's reset (the pool's, from states its ResetToState validated) gives the observations and states of
    the env's seeded reset bit for bit, leaves each copy's state, last_u / steps_beyond_terminated as the env's reset
    does, and the steps after it match; a copy never reset is left to its env (None)."""
    task = load_task(name)
    b = 6
    envs = [task.make_env() for _ in range(b)]
    twins = [task.make_env() for _ in range(b)]
    stepper = classic_stepper(envs)
    rows = np.arange(b)
    rng = np.random.default_rng(7)
    x0 = _starts(name, b, rng)  # Pendulum angles beyond pi: validate wraps them, as the env's reset does
    assert stepper.reset(rows, np.stack([envs[i].validate(x0[i]) for i in rows])) is None  # never reset
    for i in rows:
        envs[i].reset(seed=100 + int(i), options={"state": x0[i] * 0.5})
        twins[i].reset(seed=100 + int(i), options={"state": x0[i] * 0.5})
    for _ in range(3):  # steps before the reset, pending in the stepper (not written back): the reset discards them
        a = _actions(name, b, rng)
        stepper.step(rows, a)
    obs, state = stepper.reset(rows, np.stack([envs[i].validate(x0[i]) for i in rows]))
    for i in rows:
        o, _ = twins[i].reset(seed=int(i), options={"state": x0[i]})
        assert _bits(obs[i]) == _bits(o) and _bits(state[i]) == _bits(twins[i].get_wrapper_attr("get_state")())
        u, v = envs[i].unwrapped, twins[i].unwrapped
        assert _bits(u.state) == _bits(v.state)
        for attr in ("last_u", "steps_beyond_terminated"):
            if hasattr(v, attr):
                assert getattr(u, attr) is None and getattr(v, attr) is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(20):
            a = _actions(name, b, rng)
            o, _, t, _, st = stepper.step(rows, a)
            for i in rows:
                o2, _, t2, _, _ = twins[i].step(a[i])
                assert _bits(o[i]) == _bits(o2) and _bits(st[i]) == _bits(twins[i].unwrapped.state) and t[i] == t2


def test_odd_rows_are_stepped_by_their_env():
    """A Pendulum row whose state is float32 (not what the env's reset writes), and an action list of mixed dtypes,
    go through the env's own step: the same bits as the twin's."""
    task = load_task("pendulum-v1")
    envs = [task.make_env() for _ in range(2)]
    twins = [task.make_env() for _ in range(2)]
    stepper = classic_stepper(envs)
    for e in envs + twins:
        e.reset(seed=0, options={"state": [0.3, -0.2]})
    for e in (envs[0], twins[0]):
        e.unwrapped.state = e.unwrapped.state.astype(np.float32)
    rows = np.arange(2)
    for a in (np.array([[0.5], [-3.0]], np.float32), [np.array([1.0], np.float32), np.array([-1.5])]):
        obs, part, _, _, state = stepper.step(rows, a)
        (rew,) = stepper.rewards([part])
        for j in rows:
            o, r, _, _, _ = twins[j].step(a[j])
            assert _bits(obs[j]) == _bits(o) and float(rew[j]) == float(r)
            assert _bits(state[j]) == _bits(np.asarray(twins[j].unwrapped.state, np.float64))
    with np.errstate(all="raise"):  # numpy set to raise: every row through its env (a row's error is its own)
        a = np.array([[0.25], [1.0]], np.float32)
        obs, _, _, _, state = stepper.step(rows, a)
        for j in rows:
            o, _, _, _, _ = twins[j].step(a[j])
            assert _bits(obs[j]) == _bits(o) and _bits(state[j]) == _bits(np.asarray(twins[j].unwrapped.state, float))
    stepper.sync()
    for e, w in zip(envs, twins):
        assert _bits(e.unwrapped.state) == _bits(w.unwrapped.state) and e.unwrapped.last_u == w.unwrapped.last_u


def test_invalid_cartpole_action_raises_as_the_env():
    """An action CartPole's Discrete(2) does not contain raises the env's AssertionError; a float action is stepped by
    the env, which raises the same."""
    task = load_task("cartpole-v1")
    envs = [task.make_env() for _ in range(2)]
    stepper = classic_stepper(envs)
    for e in envs:
        e.reset(seed=0, options={"state": [0.0, 0.0, 0.01, 0.0]})
    with pytest.raises(AssertionError, match="invalid"):
        stepper.step(np.arange(2), np.array([1, 2]))
    with pytest.raises(AssertionError, match="invalid"):
        envs[0].unwrapped.step(2)
    with pytest.raises(AssertionError, match="invalid"):
        stepper.step(np.arange(2), np.array([1.0, 0.0]))


def _pendulum(**kw):
    return ResetToState(gym.make("Pendulum-v1", **kw))


class _MyPendulum(PendulumEnv):
    pass


class _MyWrapper(gym.Wrapper):
    pass


def test_refusals():
    """None (the envs are stepped as before) for a subclass, a parameter that differs between copies or is not a
    plain number, a render mode, a wrapper that is not step-neutral, or an env this module does not model; the same
    non-default parameter on every copy is accepted (read from the copies)."""
    ok = [_pendulum() for _ in range(2)]
    assert classic_stepper(ok) is not None
    assert classic_stepper([PendulumEnv(), PendulumEnv()]) is not None
    assert classic_stepper([_MyPendulum(), _MyPendulum()]) is None
    changed = [_pendulum() for _ in range(2)]
    changed[1].unwrapped.m = 1.5
    assert classic_stepper(changed) is None
    typed = [_pendulum(g=np.float32(9.81)) for _ in range(2)]
    assert classic_stepper(typed) is None
    assert classic_stepper([_pendulum(g=9.81) for _ in range(2)]) is not None
    assert classic_stepper([_pendulum(render_mode="rgb_array")]) is None
    assert classic_stepper([_MyWrapper(_pendulum())]) is None
    assert classic_stepper([ResetToState(gym.wrappers.ClipAction(gym.make("Pendulum-v1")))]) is None
    patched = _pendulum()
    patched.unwrapped.step = lambda u: None
    assert classic_stepper([patched]) is None
    cart = [load_task("cartpole-v1").make_env() for _ in range(2)]
    assert classic_stepper(cart) is not None
    cart[0].unwrapped.kinematics_integrator = "semi-implicit"
    assert classic_stepper(cart) is None
    assert classic_stepper([ResetToState(gym.make("MountainCar-v0"))]) is None
    assert classic_stepper([]) is None


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_cartpole_integrators_match(integrator):
    """Both of CartPole's integrators, bit for bit against env.step (the semi-implicit one set on every copy)."""
    task = load_task("cartpole-v1")
    envs = [task.make_env() for _ in range(8)]
    twins = [task.make_env() for _ in range(8)]
    for e in envs + twins:
        e.unwrapped.kinematics_integrator = integrator
    stepper = classic_stepper(envs)
    assert stepper is not None and stepper.euler == (integrator == "euler")
    rng = np.random.default_rng(2)
    x0 = _starts("cartpole-v1", 8, rng) * 0.2
    for i in range(8):
        envs[i].reset(seed=i, options={"state": x0[i]})
        twins[i].reset(seed=i, options={"state": x0[i]})
    rows = np.arange(8)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(30):
            a = _actions("cartpole-v1", 8, rng)
            obs, part, term, _, state = stepper.step(rows, a)
            (rew,) = stepper.rewards([part])
            for j in rows:
                o, r, t, _, _ = twins[j].step(a[j])
                assert _bits(obs[j]) == _bits(o) and _bits(state[j]) == _bits(twins[j].unwrapped.state)
                assert float(rew[j]) == r and bool(term[j]) == t
    # the env's warning on stepping a terminated copy again: once per copy from the stepper as from the twins
    ours = [w for w in caught if "already returned terminated" in str(w.message) and "batched_classic" in w.filename]
    theirs = [w for w in caught if "already returned terminated" in str(w.message) and "cartpole" in w.filename]
    assert len(ours) == len(theirs) > 0


AGENTS = {"pendulum-v1": "agents/rl-zoo/sac/Pendulum-v1_1", "cartpole-v1": "agents/rl-zoo/ppo/CartPole-v1_1"}


@pytest.mark.parametrize("name", NAMES)
def test_closed_loop_batched_equals_env_stepped(name):
    """GymClosedLoop under a real zoo agent gives the same Rollout (finals, trajectories, actions, returns, steps,
    flags, tail) with the batched stepper as with every copy stepped through its env; two chunks (n_envs=16 for 21
    rows), CartPole's large starts terminate, and after the rollout the copies hold the states the env would have."""
    from roa_gym.policies import load_policy

    task = load_task(name)
    spec = task.spec
    policy = load_policy(AGENTS[name])
    rng = np.random.default_rng(3)
    scale = np.where(np.arange(21)[:, None] < 12, 0.3, 1.5)
    x0 = spec.xe + scale * rng.uniform(-1, 1, (21, spec.n)) * (np.array([3.0, 8.0]) if name == "pendulum-v1"
                                                                  else np.array([1.0, 1.0, 0.15, 1.0]))
    outs, finals = [], []
    for batched in (True, False):
        with GymClosedLoop(task, policy, n_envs=16, batched=batched) as loop:
            # twice: the second call's resets all go through the stepper (the first resets each copy through its env)
            outs.append([loop.rollout(x0[::-1], 80, return_trajectories=True, tail_from=20),
                         loop.rollout(x0, 80, return_trajectories=True, tail_from=20)])
            stepper = loop._pool._batched()
            assert (stepper is not None and type(stepper).__module__ == "roa_gym.batched_classic") == batched
            finals.append([(np.array(e.unwrapped.state).tobytes(), getattr(e.unwrapped, "last_u", 0),
                            getattr(e.unwrapped, "steps_beyond_terminated", 0)) for e in loop._pool.envs])
    for a, b in zip(*outs):
        for f in ("final", "terminated", "diverged", "steps", "returns", "tail", "states", "actions"):
            assert _bits(getattr(a, f)) == _bits(getattr(b, f)), f
    assert finals[0] == finals[1]
    a = outs[0][1]
    if name == "cartpole-v1":
        assert a.terminated.any() and not a.terminated.all()
    else:
        assert np.ptp(a.returns) > 10
