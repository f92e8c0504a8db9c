"""Trustworthy radii: the bracket invariant, invariant-set search, the check budget, warm starts that climb,
and the reliability flags, each on a system built for it (and absent on a clean one)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roa_gym.attack import attack_level
from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.gradients import Objective
from roa_gym.invariant import find_invariant_sets
from roa_gym.search import FLAGS, RIDGE_DROP_OTHER, RIDGE_POINTS_OTHER, estimate_roa, flag_disagreement, refuted_by
from roa_gym.specs import StateSpec, norm
from roa_gym.systems import linear_loop

ROOT = Path(__file__).resolve().parents[1]
TINY = {"restarts": 2, "steps": 5, "patience": 2, "rtol": 0.01, "n_check": 200}


def _spec(n: int, *, box: float = 1.0, horizon: int = 20, delta: float = 1e-2) -> StateSpec:
    return StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.0,) * n, low=(-box,) * n,
                     high=(box,) * n, horizon=horizon, delta=delta, divergence_bound=1e3)


class Recording:
    """A real closed loop that remembers every T-step batch of starts it was asked to roll out."""

    def __init__(self, loop: TorchClosedLoop, T: int) -> None:
        self.loop, self.spec, self.T, self.step, self.dtype = loop, loop.spec, T, loop.step, loop.dtype
        self.seen: list[np.ndarray] = []

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        if horizon == self.T:
            self.seen.append(np.array(x0, dtype=float))
        return self.loop.simulate(x0, horizon, delta=delta, tail_from=tail_from)

    def torch_loss(self, x0, horizon, *, tail_from=None):
        if horizon == self.T:
            self.seen.append(x0.detach().cpu().numpy().astype(float))
        out = self.loop.torch_loss(x0, horizon, tail_from=tail_from)
        self._last_terminated = self.loop._last_terminated
        return out


def _bumpy_loop(n: int, cone_dir, cone_r: float, cone_w: float, island_c, island_s: float,
                horizon: int) -> TorchClosedLoop:
    """x' = x (0.85 + 0.5 cone(x) + 0.5 island(x)): contracting except in a cone beyond cone_r and in an
    island around island_c, where it grows (fails). The ROA need not be star-shaped."""
    u = torch.as_tensor(np.asarray(cone_dir, float) / np.linalg.norm(cone_dir))
    c = torch.as_tensor(np.asarray(island_c, float))

    def step(x):
        r = torch.linalg.norm(x, dim=1, keepdim=True)
        cos = (x @ u)[:, None] / torch.clamp(r, min=1e-12)
        cone = torch.sigmoid((r - cone_r) / 0.01) * torch.exp(-(1 - cos) / cone_w ** 2)
        island = torch.exp(-((x - c) ** 2).sum(1, keepdim=True) / island_s ** 2)
        return x * (0.85 + 0.5 * cone + 0.5 * island)

    return TorchClosedLoop(step, _spec(n, horizon=horizon), name="bumpy")


def _assert_bracket_invariant(est, rec: Recording, C: np.ndarray, p: float) -> None:
    X = np.concatenate(rec.seen)
    out = rec.loop.simulate(X, rec.T, delta=est.delta)
    nz = norm((X - rec.spec.xe) @ C.T, p, axis=1)
    fail_norm = float(nz[out.failed].min()) if out.failed.any() else math.inf
    if "equilibrium-fails" in est.flags:
        assert est.radius == est.r_lo == est.r_hi == 0.0
        return
    assert est.r_lo < est.r_hi
    assert est.radius == est.r_lo
    assert est.radius < fail_norm, (est.radius, fail_norm)
    assert est.r_hi <= fail_norm * (1 + 1e-9)  # r_hi is the nearest failing point seen
    for lvl in est.history:
        assert lvl.r_lo < lvl.r_hi, lvl  # at every moment
        if lvl.found:
            assert lvl.r >= est.r_hi * (1 - 1e-9)
        else:
            assert not (est.r_lo < lvl.r < est.r_hi), lvl  # no clean level inside the final bracket


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.sampled_from([2, 3]), p=st.sampled_from([1, 2, math.inf]), seed=st.integers(0, 10_000),
       cone_r=st.floats(0.2, 0.8), cone_w=st.floats(0.02, 0.3), island_s=st.floats(0.03, 0.15),
       grad=st.sampled_from(["autodiff", "fd-forward"]), data=st.data())
@pytest.mark.slow
def test_bracket_invariant_on_random_systems_with_cones_and_islands(n, p, seed, cone_r, cone_w, island_s, grad,
                                                                     data):
    rng = np.random.default_rng(seed)
    island_c = rng.uniform(-0.6, 0.6, n)
    loop = _bumpy_loop(n, rng.standard_normal(n), cone_r, cone_w, island_c, island_s, horizon=15)
    C = np.diag(rng.uniform(0.5, 2.0, n))
    rec = Recording(loop, 15)
    est = estimate_roa(rec, p=p, C=C, grad=grad, seed=seed, probes=data.draw(st.sampled_from([0, 8])),
                       **{**TINY, "n_check": 100})
    _assert_bracket_invariant(est, rec, C, p)


def test_a_failure_found_below_r_lo_reopens_the_bracket():
    """A failure cone: a level's probes (or the check) find a failure inside a ball a lower level
    cleared. The bracket goes back below it, r_lo < r_hi holds, and the flag says random points did it."""
    loop = _bumpy_loop(2, (1.0, 0.0), 0.9, 0.05, (0.05, 0.45), 0.04, horizon=15)
    rec = Recording(loop, 15)
    est = estimate_roa(rec, p=2, C=np.eye(2), probes=0, restarts=1, steps=3, rtol=0.01, n_check=2000,
                       invariant=False, seed=0)
    _assert_bracket_invariant(est, rec, np.eye(2), 2)
    assert est.radius < 0.45  # the island, not the cone at 0.9
    assert "probes-beat-gradients" in est.flags


def test_the_ridge_search_finds_the_narrow_cone_that_the_boundary_update_jumps_past():
    """Terminal criterion, the narrow failing cone (half-width 0.02 rad): from a start 0.02 rad off its axis at
    1.05 r*, the boundary step jumps across the cone and the start stalls clean. With the ridge search at the
    estimate's drop for the non-survival criteria it steps back along the sphere, into the cone, and fails."""
    from roa_gym.systems.hard import narrow_cone_loop, narrow_cone_truth

    truth = narrow_cone_truth(width=0.02)
    r = 1.05 * truth
    start = r * np.array([[math.cos(0.72), math.sin(0.72)]])  # the cone's axis is at 0.7 rad
    kw = dict(restarts=0, steps=20, warm_starts=[start], probes=0, line_points=4, accelerate=True)

    def attack(**extra):
        obj = Objective(narrow_cone_loop(width=0.02), np.eye(2), 60, 0.01, grad="autodiff")
        return attack_level(obj, r, 2, np.random.default_rng(0), **kw, **extra)

    plain, ridge = attack(), attack(ridge=RIDGE_POINTS_OTHER, ridge_drop=RIDGE_DROP_OTHER)
    assert not plain.found and plain.cycles == 0
    assert ridge.found and ridge.cycles == 1


def test_the_narrow_cone_is_found_where_the_probes_missed_it():
    """Seed 8: a failing fixed point in the cone's direction (norm 0.603) sets the first level at 0.48, below the
    cone, and no probe of the later levels lands in it. Without the ridge search (``ridge_points=0``) the estimate
    ends at 1.116 x the truth with no flag; with the default, within 1% and flagged ``attack-cycled``."""
    from roa_gym.systems.hard import narrow_cone_loop, narrow_cone_truth

    truth, loop = narrow_cone_truth(width=0.02), narrow_cone_loop(width=0.02)
    est = estimate_roa(loop, C=np.eye(2), seed=8)
    assert 0.99 * truth <= est.radius <= 1.005 * truth
    assert "attack-cycled" in est.flags
    off = estimate_roa(loop, C=np.eye(2), seed=8, ridge_points=0)
    assert off.radius > 1.1 * truth and "attack-cycled" not in off.flags


# ---- invariant sets ---------------------------------------------------------------------------
def _saddle_loop(horizon: int = 50) -> TorchClosedLoop:
    """x' = x + dt (-x (1 - x / s)), y' = 0.9 y: a stable origin and a saddle at (s, 0) = (0.6, 0)."""
    s, dt = 0.6, 0.1

    def step(x):
        return torch.stack([x[:, 0] + dt * (-x[:, 0] * (1 - x[:, 0] / s)), 0.9 * x[:, 1]], 1)

    return TorchClosedLoop(step, _spec(2, horizon=horizon, delta=0.01), name="saddle")


def _period2_loop() -> TorchClosedLoop:
    """x' = -x (0.5 + 0.5 x^2), y' = 0.5 y: origin stable, an orbit {(1, 0), (-1, 0)} of period 2."""

    def step(x):
        return torch.stack([-x[:, 0] * (0.5 + 0.5 * x[:, 0] ** 2), 0.5 * x[:, 1]], 1)

    return TorchClosedLoop(step, _spec(2, box=1.5, horizon=40, delta=0.01), name="period2")


class BlackBox:
    """The same loop with its torch path hidden: only ``simulate`` (finite differences)."""

    def __init__(self, loop):
        self.spec, self._loop = loop.spec, loop

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        return self._loop.simulate(x0, horizon, delta=delta, tail_from=tail_from)


@pytest.mark.parametrize("jacobian", ["autodiff", "fd"])
def test_second_equilibrium_is_found_and_classified(jacobian):
    loop = _saddle_loop() if jacobian == "autodiff" else BlackBox(_saddle_loop())
    res = find_invariant_sets(loop, np.eye(2), 2, 1.0, 0.01, np.random.default_rng(0), jacobian="auto")
    assert res.jacobian == jacobian
    assert len(res.sets) == 1
    s = res.sets[0]
    np.testing.assert_allclose(s.x, (0.6, 0.0), atol=1e-6)
    assert (s.period, s.kind) == (1, "saddle")
    np.testing.assert_allclose(s.moduli, (1.1, 0.9), atol=1e-4)  # 1 + dt (1 - 2 x/s) at x = s; 0.9
    np.testing.assert_allclose(np.abs(s.stable_dirs[0]), (0.0, 1.0), atol=1e-6)


@pytest.mark.parametrize("jacobian", ["autodiff", "fd"])
def test_period_two_orbit_is_found(jacobian):
    res = find_invariant_sets(_period2_loop(), np.eye(2), 2, 1.5, 0.01, np.random.default_rng(1), jacobian=jacobian)
    assert [(s.period, s.kind) for s in res.sets] == [(2, "saddle")]
    np.testing.assert_allclose(np.abs(res.sets[0].x), (1.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(res.sets[0].moduli, (4.0, 0.25), rtol=1e-4)  # (f^2)' = f'(1) f'(-1) = 4


def _newest_frame_pd(obs):
    """A PD law on the newest of a stack of Pendulum-v1 observations (cos, sin, rate): saturated at 2 N m, it holds
    a saddle near theta = 0.41, as the zoo SAC does, and the hanging position."""
    o = np.asarray(obs, float)[:, -3:]
    return np.clip(-10 * o[:, 1:2] - 2 * o[:, 2:3], -2, 2)


@pytest.mark.parametrize("stack, pad", [(1, "reset"), (3, "reset"), (3, "zero")])
def test_a_frame_stacked_loop_searches_only_the_invariant_sets_it_keeps(stack, pad):
    """The search's k-step map resets the env at its start. Behind a frame stack that a reset fills with its first
    observation, a fixed point sees the same stack every step, so it is still the loop's (the saddle and the hanging
    position are found, as without a stack), but a period-2 orbit's stack holds the other point: only k = 1 is
    searched, every map one step. A zero-padded stack keeps no fixed point either: no search."""
    from roa_gym import load_task
    from roa_gym.rollout import GymClosedLoop

    loop = GymClosedLoop(load_task("pendulum-v1", frame_stack=stack, frame_pad=pad), _newest_frame_pd, n_envs=16)
    try:
        assert loop.observation_memory == {1: None, 3: {"reset": "repeat", "zero": "history"}[pad]}[stack]
        est = estimate_roa(loop, grad="fd-forward", horizon=30, delta=0.1, seed=0, restarts=1, steps=3, probes=4,
                           rtol=0.05, n_check=0)
    finally:
        loop.close()
    if pad == "zero":
        assert est.invariant_rollouts == 0 and est.invariant_sets == () and "invariant-set-found" not in est.flags
        return
    kinds = [(s.period, s.kind) for s in est.invariant_sets]
    assert (1, "saddle") in kinds and abs(abs(est.invariant_sets[0].x[0]) - 0.4115) < 1e-3
    assert any(abs(abs(s.x[0]) - np.pi) < 1e-4 for s in est.invariant_sets)  # hanging down
    if stack == 1:
        assert est.invariant_steps > est.invariant_rollouts  # period-2 maps of 2 steps each
    else:
        assert est.invariant_steps == est.invariant_rollouts > 0 and {k for k, _ in kinds} == {1}


@pytest.mark.slow
def test_failing_fixed_point_bounds_the_radius_at_every_horizon():
    """Started on the saddle, the loop never moves, so it fails at every T: r_hi <= 0.6 however long T. T = 200 (was
    400) for the long one: the same saddle, r_hi = 0.6000000108, radius 0.5943 (0.5988 without the invariant sets) and
    flags at either, at half the rollout steps."""
    for T in (50, 200):
        est = estimate_roa(_saddle_loop(T), C=np.eye(2), horizon=T, seed=0, **TINY)
        assert "invariant-set-found" in est.flags
        assert est.r_hi <= 0.6 + 1e-6 and est.radius < 0.6
        assert est.invariant_sets[0].kind == "saddle" and est.invariant_steps > 0
        off = estimate_roa(_saddle_loop(T), C=np.eye(2), horizon=T, seed=0, invariant=False, **TINY)
        assert off.radius >= est.radius * (1 - TINY["rtol"])  # the search alone agrees here (a simple saddle)


@pytest.mark.parametrize("grad", ["autodiff", pytest.param("fd-forward", marks=pytest.mark.slow)])
def test_zoo_sac_pendulum_saddle_bounds_the_radius(grad):
    """A saddle the bisection missed: the zoo SAC saturates its torque at -1.928 near theta = 0.4, so
    (0.396, 0) is a failing saddle. At C = I, delta = 0.1 the radius is at most 0.396 (it was 'the whole
    box'). A fixed point fails at every T, so T = 60 (not the task's 200) shows it at 1/3.6 of the cost: the same
    saddle is found (fd-forward: radius 0.366 at T = 60, 0.385 at T = 200)."""
    from roa_gym import load_policy, load_task
    from roa_gym.rollout import GymClosedLoop

    task = load_task("pendulum-v1")
    pol = load_policy("agents/rl-zoo/sac/Pendulum-v1_1")
    loop = task.torch_loop(pol) if grad == "autodiff" else GymClosedLoop(task, pol, n_envs=16)
    est = estimate_roa(loop, p=2, C=np.eye(2), horizon=60, delta=0.1, grad=grad, seed=0, restarts=1, steps=3,
                       probes=4, rtol=0.05, n_check=0)
    saddle = est.invariant_sets[0]
    assert saddle.kind == "saddle" and abs(abs(saddle.x[0]) - 0.3959) < 1e-3 and abs(saddle.x[1]) < 1e-5
    assert est.radius <= 0.3959 and not est.at_cap
    assert "invariant-set-found" in est.flags


# ---- warm starts ------------------------------------------------------------------------------
def _contraction(a: float, T: int = 20) -> TorchClosedLoop:
    """x' = a x: fails where a^(2T) |x|^2 > delta, so the l2 radius is sqrt(delta) a^-T."""
    return linear_loop(a * np.eye(2), horizon=T, delta=1e-2)


def test_warm_start_from_a_worse_loop_climbs_to_the_new_radius():
    worse = estimate_roa(_contraction(0.98), seed=0, **TINY)
    assert worse.radius == pytest.approx(0.1 * 0.98 ** -20, rel=0.02)
    better = estimate_roa(_contraction(0.95), seed=0, warm_start=worse, **TINY)
    assert better.radius == pytest.approx(0.1 * 0.95 ** -20, rel=0.02)  # 0.279, not worse's 0.149
    assert not better.at_cap


def test_warm_start_climbs_to_the_whole_box():
    """A clean hint at 0.05 (an estimate of a worse loop) is not 'the whole box': the cap is tried."""
    hint = estimate_roa(_contraction(1.05, T=20), seed=0, **TINY)  # unstable: tiny radius
    est = estimate_roa(linear_loop(0.5 * np.eye(2), horizon=20), seed=0, warm_start=hint, **TINY)
    assert est.at_cap and est.radius == pytest.approx(est.r_max)


# ---- the check budget -------------------------------------------------------------------------
def _island_loop() -> TorchClosedLoop:
    """x' = x / 2, except in the disc |x - (0.5, 0)| < 0.15, which contracts onto its centre (fails).
    Rays through the island re-enter the ROA: it is not star-shaped. True radius 0.35."""
    c = torch.tensor([0.5, 0.0], dtype=torch.float64)

    def step(x):
        inside = (((x - c) ** 2).sum(1, keepdim=True) < 0.15 ** 2)
        return torch.where(inside, c + 0.5 * (x - c), 0.5 * x)

    return TorchClosedLoop(step, _spec(2, horizon=20), name="island")


def test_check_reopens_the_bisection_until_clean():
    est = estimate_roa(_island_loop(), C=np.eye(2), probes=0, restarts=1, steps=3, n_check=1000, invariant=False,
                       seed=1, rtol=0.01)
    assert 0.33 <= est.radius <= 0.35 * 1.01 and est.check_failures == 0
    assert "probes-beat-gradients" in est.flags and "check-failures" not in est.flags


def test_check_budget_spent_with_failures_inside_says_so():
    # seed 1: the sphere at the cap misses the island and so does the precheck; the first check hits it
    est = estimate_roa(_island_loop(), C=np.eye(2), probes=0, restarts=1, steps=3, n_check=1000, invariant=False,
                       seed=1, check_budget=0)
    assert est.check_failures > 0 and "check-failures" in est.flags
    assert est.radius < est.r_hi <= est.check_r  # lowered below the failing samples, the check's ball is bigger
    assert est.r_hi >= 0.35 - 1e-9


# ---- flags ------------------------------------------------------------------------------------
def test_clean_system_carries_no_flag():
    est = estimate_roa(_contraction(0.98), seed=0, **TINY)
    assert est.flags == () and est.invariant_sets == ()
    assert "flags" not in est.summary()


def test_equilibrium_fails_flag_and_radius_zero():
    shift = torch.tensor([0.3, 0.0], dtype=torch.float64)
    loop = TorchClosedLoop(lambda x: 0.5 * x + shift, _spec(2), name="offset")  # settles at (0.6, 0)
    est = estimate_roa(loop, seed=0, **TINY)
    assert est.flags[0] == "equilibrium-fails"
    assert est.radius == est.r_lo == est.r_hi == 0.0 and est.counterexample == (0.0, 0.0)
    assert est.n_rollouts <= 10  # x_e failing is known after the first batch


def test_isolated_equilibrium_flag_when_x_e_holds_and_its_neighbours_fail():
    """x' = 3 x: x_e = 0 holds (loss 0), any start grows 3^20-fold; the flag says radius 0 is no measured ball."""
    est = estimate_roa(linear_loop(3.0 * np.eye(2), horizon=20), seed=0, **TINY)
    assert "isolated-equilibrium" in est.flags and "equilibrium-fails" not in est.flags
    assert est.radius == est.r_lo == 0.0 < est.r_hi <= 1e-4 * est.r_max
    assert est.explain_flags()[0].startswith("isolated-equilibrium: x_e holds")
    # a stable x_e with a small ROA: x' = x (0.5 + |x|^2 / s^2) contracts for |x| < s / sqrt(2), s = 1e-3
    loop = TorchClosedLoop(lambda x: x * (0.5 + (x ** 2).sum(1, keepdim=True) / 1e-6), _spec(2), name="small")
    small = estimate_roa(loop, seed=0, **TINY)
    assert small.radius == pytest.approx(1e-3 / math.sqrt(2), rel=0.05) and "isolated-equilibrium" not in small.flags
    assert "isolated-equilibrium" in estimate_roa(linear_loop(np.diag([0.5, 1.5]), horizon=20), seed=0, **TINY).flags


def test_flat_loss_flag_on_a_long_horizon():
    est = estimate_roa(linear_loop(0.5 * np.eye(2), horizon=200), seed=0, **TINY)
    assert est.at_cap and "flat-loss" in est.flags


def test_stochastic_loop_flag():
    gen = torch.Generator().manual_seed(0)

    def step(x):
        return 0.9 * x + 0.01 * torch.randn(x.shape, generator=gen, dtype=x.dtype)

    est = estimate_roa(TorchClosedLoop(step, _spec(2)), seed=0, **TINY)
    assert "stochastic-loop" in est.flags


def test_grad_modes_disagree_flag():
    """Same cell, two gradient modes, brackets that conflict: both estimates get the flag."""
    a = estimate_roa(_contraction(0.98), grad="autodiff", seed=0, **TINY)
    b = estimate_roa(_contraction(0.95), grad="fd-forward", seed=0, **TINY)  # a stand-in for a wrong mode
    c = estimate_roa(_contraction(0.98), grad="fd-forward", seed=0, **TINY)
    fa, fb = flag_disagreement([a, b])
    assert "grad-modes-disagree" in fa.flags and "grad-modes-disagree" in fb.flags
    assert [e.flags for e in flag_disagreement([a, c])] == [(), ()]


def test_a_counterexample_from_another_scaling_refutes_a_radius_and_the_rerun_ends_below_it():
    """The narrow cone: the paper's attack (one start, no probes or check) clears the whole box in C = I; the default
    search in another C finds the cone. Its counterexample lies inside the first ball, so it refutes that radius
    (not the other way round), and the rerun warm-started from it ends below the counterexample's norm."""
    from roa_gym.systems import hard

    paper = dict(restarts=1, probes=0, n_check=0, invariant=False, check_budget=0, line_points=0, grad="fd-central",
                 update="boundary", bisection="plain", budget="full", accelerate=False)
    loop = hard.narrow_cone_loop()
    a = estimate_roa(loop, seed=0, **paper)
    b = estimate_roa(loop, C=np.diag([2.0, 1.0]), seed=0)
    cx = float(norm(np.asarray(b.counterexample), 2))
    assert a.r_lo > cx, (a.summary(), cx)  # the premise: the first ball holds b's failing start
    assert refuted_by(a, [a, b], loop.spec) == [b] and refuted_by(b, [a, b], loop.spec) == []
    rerun = estimate_roa(loop, seed=0, warm_start=[b], **paper)
    assert rerun.r_hi <= cx and rerun.radius < cx and refuted_by(rerun, [b], loop.spec) == []


def test_every_flag_has_a_one_line_explanation():
    assert all(v and "\n" not in v for v in FLAGS.values())
    est = estimate_roa(_saddle_loop(), C=np.eye(2), seed=0, **TINY)
    lines = est.explain_flags()
    assert lines[0].startswith("invariant-set-found: ") and "saddle fixed point at (0.6" in lines[1]


def test_estimate_with_flags_and_invariant_sets_round_trips():
    from roa_gym.search import ROAEstimate

    est = estimate_roa(_saddle_loop(), C=np.eye(2), seed=0, **TINY)
    back = ROAEstimate.from_dict(est.to_dict())
    assert back == est and back.invariant_sets[0].kind == "saddle"


@pytest.mark.slow
def test_check_budget_from_a_task_file_and_the_cli(tmp_path):
    """``[attack] check_budget`` reaches the estimate; ``--check-budget`` overrides it; a bad value is one line."""
    import subprocess
    import sys

    from roa_gym.evaluate import plan_evaluation
    from roa_gym.tasks import load_task

    path = tmp_path / "yin-budget.toml"
    path.write_text('[env]\nid = "roa_gym/YinPendulum-v0"\n[observation]\nmode = "state"\n'
                    '[attack]\np = 2\ncheck_budget = 0\nn_check = 20\nrestarts = 1\nsteps = 2\nrtol = 0.1\n')
    task = load_task(str(path))
    card = plan_evaluation("agents/yin-nn-controller", task, episodes=0, horizon=50).run()
    assert card.estimates[0].check_budget == 0 and card.settings["check_budget"] == 0
    card = plan_evaluation("agents/yin-nn-controller", task, episodes=0, horizon=50, check_budget=40).run()
    assert card.estimates[0].check_budget == 40
    out = subprocess.run([sys.executable, "-m", "roa_gym.cli", "evaluate", "--task", str(path), "--check-budget", "-1"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "--check-budget" in out.stderr.strip().splitlines()[-1]


# ---- absurd caps (issue 34, "accepted nonsense" 4) ------------------------------------------------------------------
def _half_loop() -> TorchClosedLoop:
    """x' = x / 2: at T = 20, delta = 0.01 it fails beyond r* = 0.1 * 2^20 = 104857.6 (an r_max past the box)."""
    return TorchClosedLoop(lambda x: 0.5 * x, _spec(2, box=2.0, horizon=20, delta=0.01))


@pytest.mark.parametrize("r_max", [1e20, 1e100])
def test_a_huge_r_max_finds_the_truth_and_no_isolated_equilibrium(r_max):
    est = estimate_roa(_half_loop(), r_max=r_max, seed=0, restarts=1, steps=3, n_check=100)
    truth = 0.1 * 2 ** 20
    assert 0.99 * truth <= est.radius <= truth < est.r_hi
    assert "isolated-equilibrium" not in est.flags
    assert est.r_max == r_max


def test_an_r_max_whose_square_overflows_is_refused_before_any_rollout():
    with pytest.raises(ValueError, match=r"expected r_max <= 1e\+150 .*pass a smaller r_max"):
        estimate_roa(_half_loop(), r_max=1e200)


def test_the_linf_ball_is_attacked_along_its_faces_and_finds_the_band_beside_a_vertex():
    """The zoo A2C agent's linf row (T = 60, delta = 0.05, the spec's C): a thin failing band beside the cube's vertex
    (the corner fails at r = 0.0809-0.0810, not just above). The boundary update's step r sign(g) only visits
    vertices: at seed 2 it closed at 1.45x the corner's failure. The default (update "auto": pgd for linf) steps along
    the faces and ends within 0.5% below it; l2 configs keep the boundary update and their keys."""
    from roa_gym import load_policy, load_task
    from roa_gym.config import AttackConfig

    task = load_task("pendulum-v1")
    spec, c = task.spec, np.asarray(task.spec.scale, float)
    loop = task.torch_loop(load_policy(ROOT / "agents/rl-zoo/a2c/Pendulum-v1_1"))
    r = np.arange(0.0805, 0.0815, 1e-6)
    fails = loop.simulate(spec.xe + np.stack([r, r], 1) / c, 60, delta=0.05).failed
    assert fails.any()
    corner = float(r[np.argmax(fails)])  # the first failing radius along the vertex's ray
    kw = dict(p="inf", C=c, horizon=60, delta=0.05, seed=2, grad="autodiff")
    est = estimate_roa(loop, **kw)
    assert est.update == "pgd" and 0.99 * corner <= est.radius <= corner
    assert estimate_roa(loop, update="boundary", **kw).radius > 1.3 * corner
    assert AttackConfig().effective_update == "boundary" and "update=boundary" in AttackConfig().key_text()
    assert AttackConfig().merged(p="inf").effective_update == "pgd"  # resolved by the norm where it is used
