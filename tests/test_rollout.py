"""GymClosedLoop: batched black-box rollouts on real envs, fd gradients, and the estimator on each env family.

Tolerances stated here:

- Pendulum-v1 through gymnasium vs roa_gym's torch Pendulum-v1 (same policy): final states agree to
  1e-6 (gymnasium hands the policy float32 observations; the torch loop stays in float64).
- fd-central through the gym rollouts (eps = 1e-5 in C-coordinates) vs autodiff through the torch
  loop: max abs difference <= 1e-3 * max |grad| (measured: 2.0e-4; final states: 3.4e-8).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from roa_gym.closed_loop import FAIL_LOSS, ClosedLoop
from roa_gym.errors import StateNotSettable
from roa_gym.rollout import GymClosedLoop, PolicyLoader, lift_time_limits
from roa_gym.specs import get_spec
from roa_gym.wrappers import ResetToState


# ---- policies (module level: picklable for the worker tests) -----------------------------------------
class TorchPendulumPolicy:
    """A differentiable Pendulum-v1 policy: a PD law on (sin, theta_dot) plus a small fixed-seed tanh MLP.

    ``act`` is the black box the gym rollouts call (numpy in, numpy out, float64); ``torch_act`` is the
    same function in torch for the autodiff loop.
    """

    def __init__(self, seed: int = 0, scale: float = 0.3) -> None:
        import torch

        g = torch.Generator().manual_seed(seed)
        self.W1 = torch.randn(8, 3, generator=g, dtype=torch.float64) * 0.5
        self.W2 = torch.randn(1, 8, generator=g, dtype=torch.float64) * scale
        self.K = torch.tensor([[0.0, -6.0, -1.5]], dtype=torch.float64)

    def torch_act(self, obs):
        return obs @ self.K.T + (obs @ self.W1.T).tanh() @ self.W2.T

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.torch_act(torch.as_tensor(np.asarray(obs, dtype=np.float64))).numpy()


class PendulumPD:
    """u = -(kp sin(theta) + kd theta_dot) from Pendulum-v1's observation (cos, sin, theta_dot)."""

    def __init__(self, kp: float = 10.0, kd: float = 2.0) -> None:
        self.kp, self.kd = kp, kd

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        return np.clip(-(self.kp * obs[:, 1:2] + self.kd * obs[:, 2:3]), -2.0, 2.0)


class AlwaysPush:
    """CartPole-v1: always push right (the pole falls, episodes terminate)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.ones(len(obs), dtype=np.int64)


def make_pendulum() -> gym.Env:
    return ResetToState(gym.make("Pendulum-v1"))


def make_cartpole() -> gym.Env:
    return ResetToState(gym.make("CartPole-v1"))


# ---- Pendulum-v1: gym rollouts vs the torch model ----------------------------------------------------
@pytest.fixture(scope="module")
def torch_policy():
    return TorchPendulumPolicy()


def test_is_a_closed_loop():
    loop = GymClosedLoop(make_pendulum, PendulumPD(), n_envs=2)
    assert isinstance(loop, ClosedLoop)
    assert loop.spec == get_spec("Pendulum-v1")


def test_final_states_match_torch_pendulum(torch_policy):
    from roa_gym.systems import pendulum_v1_loop

    rng = np.random.default_rng(0)
    x0 = rng.uniform([-0.6, -1.5], [0.6, 1.5], size=(6, 2))
    T = 60
    gym_loop = GymClosedLoop(make_pendulum, torch_policy, n_envs=4)
    torch_loop = pendulum_v1_loop(torch_policy.torch_act)
    out = gym_loop.simulate(x0, T, delta=1e-2)
    ref = torch_loop.simulate(x0, T, delta=1e-2)
    np.testing.assert_allclose(out.final, ref.final, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out.loss, ref.loss, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(out.failed, ref.failed)
    assert np.all(out.steps == T) and not out.terminated.any()


def test_fd_through_gym_matches_autodiff(torch_policy):
    from roa_gym.gradients import gradient
    from roa_gym.systems import pendulum_v1_loop

    rng = np.random.default_rng(1)
    x0 = rng.uniform([-0.4, -1.0], [0.4, 1.0], size=(4, 2))
    T = 25  # not yet converged: the gradient is far from zero
    gym_loop = GymClosedLoop(make_pendulum, torch_policy, n_envs=16)
    torch_loop = pendulum_v1_loop(torch_policy.torch_act)
    g_ad = gradient(torch_loop, x0, mode="autodiff", horizon=T)
    g_fd = gradient(gym_loop, x0, mode="fd-central", horizon=T, eps=1e-5)
    scale = np.abs(g_ad).max()
    assert scale > 1e-3
    assert np.abs(g_fd - g_ad).max() <= 1e-3 * scale


def test_time_limit_does_not_end_rollouts(torch_policy):
    """Pendulum-v1's TimeLimit is 200 steps; a 260-step rollout runs 260 steps and matches the model."""
    from roa_gym.systems import pendulum_v1_loop

    x0 = np.array([[0.3, -0.5], [-0.2, 0.4]])
    out = GymClosedLoop(make_pendulum, torch_policy, n_envs=2).simulate(x0, 260, delta=1e-2)
    ref = pendulum_v1_loop(torch_policy.torch_act).simulate(x0, 260, delta=1e-2)
    assert np.all(out.steps == 260)
    np.testing.assert_allclose(out.final, ref.final, atol=1e-6)


def test_lift_time_limits_dm_control():
    import shimmy  # noqa: F401  (registers dm_control/*)

    env = gym.make("dm_control/cartpole-balance-v0")
    lift_time_limits(env)
    assert env.unwrapped._env._step_limit == math.inf
    env.close()


def test_tail_loss_matches_torch_tail(torch_policy):
    from roa_gym.systems import pendulum_v1_loop

    x0 = np.array([[0.5, 0.0], [-0.3, 1.0], [2.9, 0.0]])
    T, t0 = 40, 10
    out = GymClosedLoop(make_pendulum, torch_policy, n_envs=3).simulate(x0, T, delta=1e-2, tail_from=t0)
    ref = pendulum_v1_loop(torch_policy.torch_act).simulate(x0, T, delta=1e-2, tail_from=t0)
    np.testing.assert_allclose(out.loss, ref.loss, atol=1e-6)
    plain = GymClosedLoop(make_pendulum, torch_policy, n_envs=3).simulate(x0, T, delta=1e-2)
    assert np.all(out.loss >= plain.loss - 1e-12)


# ---- batching, freezing, workers ----------------------------------------------------------------------
def test_one_policy_call_per_step():
    calls = []

    class Counting(PendulumPD):
        def act(self, obs):
            calls.append(len(obs))
            return super().act(obs)

    loop = GymClosedLoop(make_pendulum, Counting(), n_envs=8)
    loop.simulate(np.zeros((8, 2)) + [0.1, 0.0], 15, delta=1e-2)
    assert calls == [64] * 15  # one block of act_batch rows (8 copies, padded): batch-size-independent actions
    calls.clear()
    loop = GymClosedLoop(make_pendulum, Counting(), n_envs=8, act_batch=None)
    loop.simulate(np.zeros((8, 2)) + [0.1, 0.0], 15, delta=1e-2)
    assert calls == [8] * 15


@pytest.mark.slow
def test_image_observations_get_16_row_policy_blocks_with_the_bits_of_64_row_blocks():
    from pathlib import Path

    from roa_gym.policies import load_policy
    from roa_gym.rollout import auto_act_batch
    from roa_gym.tasks import load_task

    img = np.zeros((84, 84, 9), np.uint8)
    assert auto_act_batch(img) == 16 and auto_act_batch({"pixels": img, "v": np.zeros(3)}) == 16
    assert auto_act_batch(np.zeros(3, np.float32)) == 64 and auto_act_batch(np.zeros((3, 3), np.float32)) == 64
    student = load_policy(Path(__file__).resolve().parents[1] / "agents" / "distill-pendulum-yin-pixels")
    calls = []

    class Counted:  # the shipped pixel student, its call sizes seen
        def act(self, obs):
            calls.append(len(obs))
            return student.act(obs)

    task = load_task("pendulum-yin-pixels")
    x0 = np.random.default_rng(3).uniform(-0.6, 0.6, size=(5, 2))
    auto = GymClosedLoop(task, Counted(), n_envs=8).rollout(x0, 12)
    assert set(calls) == {16}  # 5 rows in one 16-row block, not a 64-row one
    calls.clear()
    wide = GymClosedLoop(task, Counted(), n_envs=8, act_batch=64).rollout(x0, 12)
    assert set(calls) == {64}
    np.testing.assert_array_equal(auto.final, wide.final)  # the same bits: the shipped results stand


def test_chunking_matches_one_big_pool():
    rng = np.random.default_rng(2)
    x0 = rng.uniform([-3.0, -8.0], [3.0, 8.0], size=(23, 2))
    big = GymClosedLoop(make_pendulum, PendulumPD(), n_envs=64).rollout(x0, 80, tail_from=40,
                                                                        return_trajectories=True)
    small = GymClosedLoop(make_pendulum, PendulumPD(), n_envs=5).rollout(x0, 80, tail_from=40,
                                                                         return_trajectories=True)
    for name in ("final", "tail", "states", "actions", "steps", "terminated", "diverged", "returns"):
        np.testing.assert_array_equal(getattr(big, name), getattr(small, name), err_msg=name)
    assert big.states.shape == (23, 81, 2) and big.actions.shape == (23, 80, 1)
    np.testing.assert_array_equal(big.states[:, 0], get_spec("Pendulum-v1").diff(x0))  # angles in (-pi, pi]


def test_terminated_copies_freeze_and_fail():
    x0 = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.15, 0.0], [0.0, 0.0, -0.15, 0.0]])
    loop = GymClosedLoop(make_cartpole, AlwaysPush(), n_envs=4)
    T = 100
    ro = loop.rollout(x0, T, return_trajectories=True)
    assert ro.terminated.all() and np.all(ro.steps < T)
    for i in range(len(x0)):
        k = int(ro.steps[i])
        # frozen: the state stays at its last value, no action is taken after the copy stopped
        assert np.all(ro.states[i, k:] == ro.states[i, k])
        assert np.all(np.isnan(ro.actions[i, k:])) and not np.isnan(ro.actions[i, :k]).any()
    out = loop.simulate(x0, T, delta=0.25)
    assert out.failed.all() and np.all(out.loss == FAIL_LOSS)  # CartPole-v1: termination is failure
    assert np.array_equal(out.steps, ro.steps)


def test_divergence_freezes_and_fails():
    spec = get_spec("Pendulum-v1").replace(divergence_bound=1.0)  # |theta_dot| > 1 counts as diverged here
    loop = GymClosedLoop(make_pendulum, PendulumPD(kp=-5.0, kd=0.0), spec=spec, n_envs=2)
    x0 = np.array([[0.5, 0.0], [0.0, 0.0]])
    ro = loop.rollout(x0, 50, return_trajectories=True)
    assert ro.diverged.tolist() == [True, False]
    k = int(ro.steps[0])
    assert k < 50 and np.all(ro.states[0, k:] == ro.states[0, k])
    out = loop.simulate(x0, 50, delta=1e-2)
    assert out.failed.tolist() == [True, False] and out.loss[0] == FAIL_LOSS


def test_mujoco_silent_reset_after_blow_up_is_divergence(tmp_path, monkeypatch, caplog, capfd):
    """MuJoCo resets the data to qpos0 after an unstable step (the state then looks upright); it must fail. Its
    warning goes to the log at DEBUG: not to stdout, nor to a MUJOCO_LOG.TXT in the user's working folder."""
    import logging

    from roa_gym.tasks import load_task

    monkeypatch.chdir(tmp_path)
    loop = GymClosedLoop(load_task("invertedpendulum-v5"), InvertedPendulumLQR(), n_envs=2)
    x0 = np.array([[0.0, 0.0, 0.0, 1e9], [0.0, 0.05, 0.0, 0.0]])
    with caplog.at_level(logging.DEBUG, logger="roa_gym.rollout"):
        ro = loop.rollout(x0, 20, return_trajectories=True)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and "unstable" not in capfd.readouterr().out
    assert any("simulation is unstable" in r.getMessage() for r in caplog.records)
    assert ro.diverged.tolist() == [True, False] and ro.steps.tolist() == [1, 20]
    assert np.all(ro.states[0] == ro.states[0, 0])  # frozen at x0, not at the reset pose
    out = loop.simulate(x0, 20, delta=0.25)
    assert out.failed.tolist() == [True, False] and out.loss[0] == FAIL_LOSS
    # dm_control raises PhysicsError instead; the copy is frozen as diverged as well. Its own warning handler (absl,
    # to stderr) is rerouted to the same DEBUG log while the rollouts run, and left in place
    import mujoco

    capfd.readouterr()
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="roa_gym.rollout"):
        dm = GymClosedLoop(load_task("cartpole-balance-state"), DmCartpoleLQR(), n_envs=2).rollout(x0, 20)
    assert dm.diverged.tolist() == [True, False] and dm.steps.tolist() == [1, 20]
    assert "unstable" not in capfd.readouterr().err
    assert any("simulation is unstable" in r.getMessage() for r in caplog.records if r.name == "roa_gym.rollout")
    assert mujoco.get_mju_user_warning() is not None and logging.getLogger("absl").filters == []


@pytest.mark.slow
def test_workers_match_one_process():
    rng = np.random.default_rng(3)
    x0 = rng.uniform([-3.0, -8.0], [3.0, 8.0], size=(13, 2))
    ref = GymClosedLoop(make_pendulum, PendulumPD(), n_envs=4).rollout(x0, 60, return_trajectories=True)
    with GymClosedLoop(make_pendulum, PolicyLoader(PendulumPD, (10.0, 2.0)), n_envs=4, workers=2) as loop:
        got = loop.rollout(x0, 60, return_trajectories=True)
        out = loop.simulate(x0, 60, delta=1e-2)
        assert loop.env_steps == 2 * 13 * 60
    for name in ("final", "states", "actions", "steps", "returns"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(got, name), err_msg=name)
    assert out.failed.any() and not out.failed.all()


def test_autonomous_cubic_matches_torch_model():
    """policy=None: the cubic env (empty action space) steps on its own, exactly as the torch model."""
    from roa_gym.tasks import load_task

    task = load_task("cubic")
    x0 = np.random.default_rng(4).uniform(-0.5, 0.5, size=(5, task.spec.n))
    out = GymClosedLoop(task, None, n_envs=2).simulate(x0, 50, delta=task.spec.delta)
    ref = task.torch_loop().simulate(x0, 50, delta=task.spec.delta)
    np.testing.assert_allclose(out.final, ref.final, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out.failed, ref.failed)


@pytest.mark.slow
def test_pixel_rollouts_render_once_per_step_per_copy():
    """The engine never renders itself: 5 more steps of 3 copies cost exactly 15 more frames."""
    from roa_gym.tasks import load_task

    loop = GymClosedLoop(load_task("pendulum-yin-pixels"), PixelPendulumPD(), n_envs=3)
    x0 = np.array([[0.1, 0.0], [-0.2, 0.5], [0.3, -0.5]])
    loop.rollout(x0, 1)  # builds the copies
    counts = []
    for env in loop._pool.envs:
        base = env.unwrapped
        real = base.render_frame

        def counted(real=real):
            counts.append(1)
            return real()

        base.render_frame = counted
    loop.rollout(x0, 1)
    n1 = len(counts)
    loop.rollout(x0, 6)
    assert len(counts) - n1 - n1 == 5 * len(x0)


# ---- bad input ---------------------------------------------------------------------------------------
def test_bad_input_is_a_clear_error():
    loop = GymClosedLoop(make_pendulum, PendulumPD(), n_envs=2)
    with pytest.raises(ValueError, match=r"expected a batch of states of shape \(B, 2\)"):
        loop.simulate(np.zeros((3, 3)), 10, delta=1e-2)
    with pytest.raises(ValueError, match="expected a finite initial state"):
        loop.simulate(np.array([[np.nan, 0.0]]), 10, delta=1e-2)
    with pytest.raises(ValueError, match="expected n_envs >= 1"):
        GymClosedLoop(make_pendulum, PendulumPD(), n_envs=0)
    with pytest.raises(StateNotSettable, match="wrap it with roa_gym.wrappers.ResetToState"):
        GymClosedLoop(lambda: gym.make("Pendulum-v1"), PendulumPD())
    with pytest.raises(TypeError, match="expected a picklable env factory"):
        GymClosedLoop(lambda: make_pendulum(), PendulumPD(), workers=2)
    assert len(loop.simulate(np.zeros((0, 2)), 10, delta=1e-2)) == 0


class StatefulPush(AlwaysPush):
    """A stateful policy (as one with an internal frame stack): it must see a fixed batch every step."""

    stateful = True

    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1
        self.sizes.append(-1)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.sizes.append(len(obs))
        return super().act(obs)


def test_stateful_policy_sees_a_fixed_batch():
    pol = StatefulPush()
    x0 = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, -0.19, 0.0], [0.0, 0.0, 0.1, 0.0]])
    ro = GymClosedLoop(make_cartpole, pol, n_envs=2).rollout(x0, 100)
    assert pol.resets == 2  # one per chunk
    first, second = np.split(np.array(pol.sizes), np.flatnonzero(np.array(pol.sizes) == -1)[1:])
    assert set(first[1:]) == {2} and len(first) - 1 == max(ro.steps[:2])
    assert set(second[1:]) == {1} and len(second) - 1 == ro.steps[2]
    assert ro.steps[1] < ro.steps[0]  # the copy that fell first froze while the other one ran on


# ---- the estimator end to end, one env of each family ------------------------------------------------
# The gradient attack alone: no probes (the default's 32 random points a level, each a full rollout) and no line
# search; both are estimator features with tests of their own (test_search, test_attack), and without them every
# level's failure is found by the fd gradient steps or their starts.
FD_BUDGET = dict(grad="fd-forward", restarts=1, steps=3, rtol=0.05, n_check=50, probes=0, line_points=0)


def _check_estimate(est, loop) -> None:
    """A finite radius inside the cap, a clean sampling check, and a counterexample that really fails: a
    rollout from it fails, or it is a failing fixed point (a saddle, whose rollout may drift off it within T
    from a rounding error, and then fail or not: the exact point fails at every T)."""
    assert 0 < est.radius <= est.r_max and est.r_lo < est.r_hi
    assert est.grad == "fd-forward" and est.n_rollouts > 0
    assert est.check_n == 50 and est.check_failures <= 2
    if est.counterexample is None:
        return
    x = np.array([est.counterexample])
    if est.counterexample_source == "invariant":
        fp = est.invariant_sets[0]
        assert fp.period == 1 and np.allclose(fp.x, est.counterexample) and fp.loss > est.delta
        step = loop.simulate(x, 1, delta=est.delta).final
        np.testing.assert_allclose(step, x, atol=1e-6)
    else:
        assert loop.simulate(x, est.horizon, delta=est.delta).failed[0]


class InvertedPendulumLQR:
    """InvertedPendulum-v5: a = -K obs (obs = cart x, pole angle, their velocities), K from a discrete LQR
    (Q = diag(1, 10, 1, 1), R = 1) on MuJoCo's finite-difference linearisation at the upright state."""

    K = np.array([[-0.58975449, -7.59247424, -1.04817617, -1.36199213]])

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.clip(-np.asarray(obs, dtype=np.float64) @ self.K.T, -3.0, 3.0)


class DmCartpoleLQR:
    """dm_control cartpole (flattened obs: cart x, cos, sin of the pole angle, cart and pole velocities):
    a = -K (x, theta, x_dot, theta_dot) with theta = atan2(sin, cos), K a discrete LQR (Q = diag(1, 10, 1, 1),
    R = 1) on the physics' finite-difference linearisation at the upright state."""

    K = np.array([[-0.88661579, -9.77191534, -1.5354259, -2.6153806]])

    def act(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        x = np.stack([o[:, 0], np.arctan2(o[:, 2], o[:, 1]), o[:, 3], o[:, 4]], axis=1)
        return np.clip(-x @ self.K.T, -1.0, 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("task, controller, horizon", [
    ("pendulum-v1", PendulumPD, 100),                    # classic gymnasium
    ("invertedpendulum-v5", InvertedPendulumLQR, 100),   # gymnasium MuJoCo
    ("cartpole-balance-state", DmCartpoleLQR, 150),      # dm_control through shimmy
])
def test_estimator_through_each_env_family(task, controller, horizon):
    """8 copies, not 32: a dm_control copy costs ~85 ms to build and the check's 50 rows would build 32 (the chunks give
    the same bits, test_chunking_matches_one_big_pool); the invariant-set search with 8 Newton starts a period, not 32
    (its 1-step rollouts each reset a copy, 5.8 of the dm_control estimate's 10 s)."""
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task

    loop = GymClosedLoop(load_task(task), controller(), n_envs=8)
    est = estimate_roa(loop, horizon=horizon, invariant={"newton_starts": 8}, **FD_BUDGET)
    _check_estimate(est, loop)


class YinNumpyController:
    """The shipped Yin et al. (2021) NN controller as a numpy black box (the env saturates the torque)."""

    def __init__(self) -> None:
        from roa_gym.systems import yin_weights

        self.W1, self.W2, self.W3 = yin_weights()

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        return np.tanh(np.tanh(x @ self.W1.T) @ self.W2.T) @ self.W3.T


@pytest.mark.slow
def test_estimator_own_env_yin_fd_matches_autodiff():
    """fd through the gym env and autodiff through the torch model find the same radius (same budgets), and their
    attacks see the same gradients.

    Both at T = 250, half the task's 500: the comparison needs the same T on both sides, not the task's; at T = 250 the
    levels' gradient norms are 0.014 and 0.13 (at T = 500, 4e-5 and 4e-4, where fd-forward sits near its noise floor).
    Measured: the largest gradient norm of each level agrees to 5e-5 (relative); an fd step of eps = 1e-2 instead
    of 1e-4 puts it 5% and 16% off (the radius alone does not see it: the levels' failures come from their starts).
    """
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task

    task = load_task("pendulum-yin-state")
    loop = GymClosedLoop(task, YinNumpyController(), n_envs=32)
    est_fd = estimate_roa(loop, horizon=250, **FD_BUDGET)
    est_ad = estimate_roa(task.torch_loop(), horizon=250, **{**FD_BUDGET, "grad": "autodiff"})
    _check_estimate(est_fd, loop)
    assert abs(est_fd.radius - est_ad.radius) <= 0.05 * est_ad.radius
    g_fd, g_ad = ([lv.grad_max for lv in e.history if lv.iterations] for e in (est_fd, est_ad))
    assert len(g_fd) == len(g_ad) >= 1 and min(g_ad) > 1e-3
    np.testing.assert_allclose(g_fd, g_ad, rtol=1e-3)
    assert est_fd.counterexample is not None
    x = np.array([est_fd.counterexample])
    model = task.torch_loop()
    if est_fd.counterexample_source == "invariant":  # the gym env's saddle is the model's saddle too
        np.testing.assert_allclose(model.simulate(x, 1, delta=est_fd.delta).final, x, atol=1e-6)
    else:
        assert model.simulate(x, est_fd.horizon, delta=est_fd.delta).failed[0]  # fails in the model too


class PixelPendulumPD:
    """A pixel-only controller for ``pendulum-yin-pixels`` (84 x 84 RGB, 3 frames stacked on channels).

    It never sees the state. From each frame it segments the red bob (``R - (G + B)/2 > 0``) and the blue
    pole (``B - (R + G)/2 > 0``) and takes their intensity-weighted centroids (image moments); the pole
    angle is the direction from the pole's centroid (the pole's middle) to the bob's,
    ``theta = atan2(dx, -dy)`` (image y points down; theta = 0 upright, measured error < 0.015 rad).
    theta_dot is the wrapped difference of the angles in the last two stacked frames over dt = 0.02 s.
    The action is the PD law ``u = clip(-(kp theta + kd theta_dot), -0.7, 0.7)``.
    """

    def __init__(self, kp: float = 2.0, kd: float = 0.3, dt: float = 0.02, u_max: float = 0.7) -> None:
        self.kp, self.kd, self.dt, self.u_max = kp, kd, dt, u_max

    @staticmethod
    def angle(frames: np.ndarray) -> np.ndarray:
        """Pole angle of a batch of (B, H, W, 3) RGB frames."""
        f = frames.astype(np.float32)
        r, g, b = f[..., 0], f[..., 1], f[..., 2]
        ys, xs = np.mgrid[0:f.shape[1], 0:f.shape[2]].astype(np.float32)

        def centroid(w):
            m = w.sum(axis=(1, 2)) + 1e-6
            return (w * xs).sum(axis=(1, 2)) / m, (w * ys).sum(axis=(1, 2)) / m

        bob_x, bob_y = centroid(np.clip(r - 0.5 * (g + b), 0, None))
        pole_x, pole_y = centroid(np.clip(b - 0.5 * (r + g), 0, None))
        return np.arctan2(bob_x - pole_x, pole_y - bob_y)

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        th = self.angle(obs[..., -3:])
        th_prev = self.angle(obs[..., -6:-3])
        thd = (np.mod(th - th_prev + np.pi, 2 * np.pi) - np.pi) / self.dt
        return np.clip(-(self.kp * th + self.kd * thd), -self.u_max, self.u_max)[:, None]


@pytest.mark.slow
def test_estimator_pixel_task_with_frame_stack():
    """The estimator on pendulum-yin-pixels (84x84, 3 frames) with a controller that acts from pixels only.

    Its radius is close to the radius of the same PD law on the true state (torch model, autodiff).
    Rendering costs ~5-10 ms per frame here, so the budget is tiny (T = 40, rtol 0.25, 2 fd steps a level from the
    warm start alone: no random restarts beside it and no probes, where each start costs its fd rollouts and each
    probe a full one; no invariant-set search): the estimate renders 840 frames and gives 0.77 (with one restart
    and 4 probes a level it rendered 1840 and gave 0.69; both within 30% of the state PD's).
    """
    from roa_gym.search import estimate_roa
    from roa_gym.systems import yin_pendulum_loop
    from roa_gym.tasks import load_task

    task = load_task("pendulum-yin-pixels")
    assert task.obs == "pixels" and task.frame_stack == 3
    pol = PixelPendulumPD()
    loop = GymClosedLoop(task, pol, n_envs=32)
    x0 = np.array([[0.4, 0.0], [-0.3, 1.0], [2.5, 0.0]])
    ro = loop.rollout(x0, 40)
    assert task.spec.loss(ro.final)[:2].max() < 1e-2 and task.spec.loss(ro.final)[2] > 1.0  # real control
    budget = dict(grad="fd-forward", restarts=0, steps=2, rtol=0.25, n_check=8, horizon=40, r_max=1.5, probes=0,
                  invariant=False)
    est = estimate_roa(loop, **budget)
    assert 0 < est.radius < 1.5 and est.check_failures <= 1 and est.counterexample is not None
    assert loop.simulate(np.array([est.counterexample]), 40, delta=est.delta).failed[0]
    state_pd = yin_pendulum_loop(lambda x: -(pol.kp * x[:, :1] + pol.kd * x[:, 1:2]))
    ref = estimate_roa(state_pd, **{**budget, "grad": "autodiff", "rtol": 0.05})
    assert abs(est.radius - ref.radius) <= 0.3 * ref.radius


def test_action_repeat_rollout_is_the_held_action_loop():
    """With [env] action_repeat = k, x_t is the state after t agent steps, each holding its action k env steps."""
    from roa_gym.policies import load_policy
    from roa_gym.tasks import load_task

    policy = load_policy("agents/sac-cartpole-balance-state")
    task = load_task("cartpole-balance-state", action_repeat=4, spec={"horizon": 20})
    x0 = np.array([[0.2, 0.1, 0.0, -0.3], [-0.3, -0.2, 0.5, 0.0]])
    with GymClosedLoop(task, policy, n_envs=2) as loop:
        out = loop.rollout(x0, 20, return_trajectories=True)
    plain = load_task("cartpole-balance-state").make_env()
    for b in range(2):
        obs, _ = plain.reset(options={"state": x0[b]})
        for t in range(20):
            a = policy.act(obs[None])[0]
            np.testing.assert_allclose(out.actions[b, t], a, atol=1e-4)  # batched vs single predict
            for _ in range(4):
                obs, *_ = plain.step(a)
        np.testing.assert_allclose(out.states[b, -1], plain.get_wrapper_attr("get_state")(), atol=1e-4)


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: worker processes start
def test_the_profile_says_how_much_of_the_env_time_was_rendering(workers):
    """Pixel rollouts: render_s counts every frame (resets included), in this process or summed over worker processes,
    and is part of what the estimate's profile reports; a state task renders nothing."""
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task

    task = load_task("pendulum-yin-pixels")
    with GymClosedLoop(task, PixelPendulumPD(), n_envs=4, workers=workers) as loop:
        loop.simulate(np.array([[0.3, 0.0], [0.0, 0.5]]), 5, delta=0.1)
        t = loop.timing()
        assert 0 < t["render_s"] and t["env_s"] > 0 and t["render_s"] < t["env_s"] + t["policy_s"] + 1.0
        if workers == 1:
            est = estimate_roa(loop, grad="fd-forward", restarts=0, probes=0, steps=1, rtol=0.5, n_check=0,
                               horizon=5, r_max=0.5, invariant=False)
            assert est.profile["render_s"] > 0 and est.profile["render_s"] <= est.profile["simulate_s"]
    state = load_task("pendulum-yin-state")
    loop = GymClosedLoop(state, lambda obs: np.zeros((len(obs), 1)), n_envs=2)
    loop.simulate(np.array([[0.1, 0.0]]), 5, delta=0.1)
    assert loop.timing()["render_s"] == 0
