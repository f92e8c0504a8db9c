"""The estimator on systems with known ROA: cubic (any n), Yin pendulum vs a dense grid, linear systems."""

import math
import re

import numpy as np
import pytest
import scipy.linalg

from roa_gym.search import ROAEstimate, clopper_pearson_upper, estimate_roa
from roa_gym.specs import wrap_angle
from roa_gym.systems import YIN_LMI_P, CubicSystem, linear_loop, yin_pendulum_loop
from roa_gym.systems.pendulum import yin_plant_step, yin_weights

CUBIC_N = [2, 5, 10, 20, 50, 100]
# random M per n and gradient mode: autodiff takes seeds 0..k-1 and fd-forward the next k, so the two modes together
# cover 2k matrices per n (the estimate-quality benchmark runs both modes on more)
CUBIC_SEEDS = {2: 4, 5: 4, 10: 3, 20: 2, 50: 2, 100: 1}
# gradient steps per level (default 20): 5 up to n = 10, where the invariant-set search and the probes find the
# failures above r* (measured: within 0.2% of r* at 5 steps, as at 20) and the clean levels below r* are where the
# steps go (at n = 2 the invariant-set search finds a failing fixed point at about r* first, so every level is clean
# and runs all its steps: 578 rollout passes for the four n = 2 autodiff estimates at 20 steps, 203 at 5); 10 from
# n = 20, where fd-forward's clean levels cost n + 1 rollouts a point a step (n = 100: 57159 rollouts at 20 steps,
# 27095 at 10; r/r* - 1 = +0.26% fd-forward, +0.13% autodiff at 10; +0.78% fd-forward at 5; n = 20 and 50: every
# case within 0.31% of r* at 10 steps, 0.14% at 20, where 5 steps left n = 20 seed 1 and n = 50 seeds 0 and 1
# 0.6-1.3% above r*)
CUBIC_STEPS = {2: 5, 5: 5, 10: 5, 20: 10, 50: 10, 100: 10}


@pytest.mark.slow
@pytest.mark.parametrize("grad", ["autodiff", "fd-forward"])
@pytest.mark.parametrize("n", CUBIC_N)
def test_cubic_radius_within_one_percent(n, grad):
    """Cubic systems with a known r*: k = CUBIC_SEEDS[n] random M per n and mode (fewer where an estimate costs
    more), T = 100, delta = 1e-2, CUBIC_STEPS[n] gradient steps per level: |r_hat / r* - 1| <= 1%."""
    ratios = []
    k = CUBIC_SEEDS[n]
    for seed in range(k) if grad == "autodiff" else range(k, 2 * k):
        sys = CubicSystem.random(n, seed=seed)
        est = estimate_roa(sys.closed_loop(horizon=100, delta=1e-2), grad=grad, seed=seed, n_check=200,
                           steps=CUBIC_STEPS[n])
        ratios.append(est.radius / sys.r_star)
        assert est.counterexample is not None
        x = np.asarray(est.counterexample)
        assert x @ sys.M @ x >= 0.98  # the counterexample lies (about) outside the true ROA
    ratios = np.array(ratios)
    assert np.all(np.abs(ratios - 1) <= 0.01), ratios


#: a sublevel set of Yin et al.'s Lyapunov function V(x) = x^T P x (``YIN_LMI_P``) on which the closed loop is
#: contracting and which lies inside the delta = 0.1 ball: on a 1001^2 grid of it, max V(f(x)) / V(x) = 0.993 and
#: max |x|^2 = 0.096 (|theta| < 0.31, so the angle's wrap is the identity there). A rollout that enters it stays
#: there and ends within delta at any later T, so the grid truth stops rolling it out.
V_IN = 0.12


def _yin_grid_inscribed_radius(T=500, delta=0.1, block=10):
    """Largest l2 ball free of failures on a dense polar grid (coarse grid, then refined along each ray).

    The grid: 360 rays, radii h, 2h, ..., 2.4 (about twice the radius sought); on each ray that fails, the first
    failing radius is refined on 20 points of the step below it, and the answer is the least refined radius. The
    radii are rolled out in blocks from the centre out, and the scan stops at the first block where a ray fails:
    with R0 the least first failing radius, a ray that first fails at R0 + h or beyond refines to above R0 (its
    finest point is R0 + h/20), and the rays that fail at R0 refine to at most R0, so the least refined radius is
    one of theirs. The same grid answer as rolling out all 360 x 240 points, for about half of them. The rollouts
    are float64 torch (the same map as numpy, about twice as fast on one thread; the same answer at T = 100 and
    500), and a row is dropped once it enters {V <= V_IN} (checked every 10 steps; half of them do within 33)."""
    import torch

    W1, W2, W3 = (torch.as_tensor(W) for W in yin_weights())

    P = torch.as_tensor(YIN_LMI_P, dtype=torch.float64)

    def fails(x):
        x = torch.as_tensor(x)
        out = np.zeros(len(x), bool)
        live = np.arange(len(x))
        for t in range(T):
            x = yin_plant_step(x, torch.tanh(torch.tanh(x @ W1.T) @ W2.T) @ W3.T)
            if t % 10 == 9:  # rows inside {V <= V_IN} stay there, within delta: they pass
                keep = (((x @ P) * x).sum(1) > V_IN).numpy()
                x, live = x[keep], live[keep]
        x = x.numpy()
        d0 = wrap_angle(x[:, 0])
        out[live] = ~np.isfinite(x).all(1) | (d0**2 + x[:, 1] ** 2 > delta)
        return out

    ang = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    h = 0.01
    radii = np.arange(1, 241) * h  # up to 2.4, about twice the radius sought
    for start in range(0, len(radii), block):
        rb = radii[start:start + block]
        f = fails((rb[:, None, None] * u[None]).reshape(-1, 2)).reshape(len(rb), len(ang))
        if f.any():
            break
    assert f.any(), "grid too small: no ray fails"
    i0 = int(np.argmax(f.any(axis=1)))  # the least radius at which some ray fails
    u = u[f[i0]]  # the rays that fail there
    first = np.full(len(u), rb[i0])
    fine = np.linspace(-h, 0, 21)[1:]
    rr = first[None, :] + fine[:, None]
    ff = fails((rr[:, :, None] * u[None]).reshape(-1, 2)).reshape(rr.shape)
    refined = np.where(ff.any(0), rr[np.argmax(ff, axis=0), np.arange(len(u))], first)
    return float(refined.min())


@pytest.mark.slow
def test_yin_pendulum_matches_grid_truth():
    """Yin pendulum against a dense grid: l2 ball, C = I, T = 500, delta = 0.1: within 2% of the grid's
    inscribed ball."""
    truth = _yin_grid_inscribed_radius()
    est = estimate_roa(yin_pendulum_loop(), C=np.eye(2), horizon=500, delta=0.1, grad="fd-forward", seed=0)
    assert abs(est.radius / truth - 1) <= 0.02, (est.radius, truth)
    assert est.check_failures == 0
    ad = estimate_roa(yin_pendulum_loop(), C=np.eye(2), horizon=500, delta=0.1, grad="autodiff", seed=0,
                      n_check=0)
    assert abs(ad.radius / truth - 1) <= 0.02, (ad.radius, truth)


@pytest.mark.slow
def test_yin_pendulum_lmi_ellipse():
    """The LMI ellipse x^T P x <= 1 is an inner estimate, so in C = P^(1/2) coordinates the PGD radius is >= 1."""
    P = np.asarray(YIN_LMI_P, dtype=float)
    C = scipy.linalg.sqrtm(P).real
    est = estimate_roa(yin_pendulum_loop(), C=C, horizon=500, delta=0.1, grad="fd-forward", seed=0, n_check=500)
    assert est.radius >= 1.0
    x = np.asarray(est.counterexample)
    assert x @ P @ x > 1.0


def test_stable_linear_is_whole_box():
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    est = estimate_roa(linear_loop(A, horizon=200), n_check=100)
    assert est.at_cap and est.radius == est.r_max == 1.0 and math.isinf(est.r_hi)
    assert est.counterexample is None and est.check_failures == 0


def test_unstable_linear_is_about_zero_with_counterexample():
    A = np.array([[1.2, 0.0], [0.0, 0.5]])
    est = estimate_roa(linear_loop(A, horizon=100), n_check=100)
    assert est.radius < 1e-5 and not est.at_cap
    assert est.counterexample is not None and abs(est.counterexample[0]) > 0
    assert est.counterexample_loss > est.delta


def test_divergence_is_failure_not_crash():
    # x+ = 10 x overflows to inf within the horizon: large finite loss, no NaN in the result
    est = estimate_roa(linear_loop(10 * np.eye(3), horizon=400), n_check=50)
    assert est.radius < 1e-5 and np.isfinite(est.counterexample_loss)
    assert all(np.isfinite(v) for v in est.counterexample)
    assert all(np.isfinite(h.best_loss) for h in est.history)


@pytest.mark.parametrize("p", [1, 2, "inf"])
def test_norms_on_cubic(p):
    sys = CubicSystem.random(3, seed=7)
    est = estimate_roa(sys.closed_loop(), p=p, seed=0, n_check=300)
    assert est.norm_label == str(p)
    assert est.check_failures == 0 and est.r_lo < est.r_hi
    # the true radius for norm p: min over the ellipsoid boundary of ||x||_p, sampled
    from roa_gym.attack import sample_sphere
    u = sample_sphere(np.random.default_rng(0), 200000, 3, p, 1.0)
    true = np.min(1 / np.sqrt(np.einsum("bi,ij,bj->b", u, sys.M, u)))
    assert est.radius == pytest.approx(true, rel=0.01)


@pytest.mark.slow
def test_pgd_update_agrees_with_boundary():
    sys = CubicSystem.random(4, seed=3)
    # 10 pgd steps per level: the same estimate as 40 (measured: 46 gradient passes against 160)
    e1 = estimate_roa(sys.closed_loop(), update="pgd", seed=0, n_check=0, steps=10)
    assert e1.radius / sys.r_star == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow
def test_same_seed_same_estimate_and_dict_round_trip():
    sys = CubicSystem.random(5, seed=2)
    # 5 steps per level (default 20): the random draws (probes, restarts, the check) and the dict are the same
    a = estimate_roa(sys.closed_loop(), seed=3, n_check=100, steps=5)
    b = estimate_roa(sys.closed_loop(), seed=3, n_check=100, steps=5)
    strip = {"wall_s", "history", "profile"}
    da, db = ({k: v for k, v in e.to_dict().items() if k not in strip} for e in (a, b))
    assert da == db
    timings = {"wall_s", "simulate_s"}
    assert {k: v for k, v in a.profile.items() if k not in timings} == \
        {k: v for k, v in b.profile.items() if k not in timings}
    back = ROAEstimate.from_dict(a.to_dict())
    assert back.radius == a.radius and back.counterexample == a.counterexample and back.p == a.p
    assert [h.r for h in back.history] == [h.r for h in a.history]


@pytest.mark.slow
def test_warm_start_from_previous_estimate_is_cheaper():
    sys = CubicSystem.random(20, seed=4)
    # 10 gradient steps per level (default 20): the same radii (r/r* = 0.99967 cold and warm), rollouts 824 cold
    # against 140 warm (984 against 200 at 20), gradient passes 52 + 10 against 82 + 20
    cold = estimate_roa(sys.closed_loop(), seed=0, n_check=0, steps=10)
    warm = estimate_roa(sys.closed_loop(), seed=1, n_check=0, warm_start=cold, steps=10)
    assert warm.radius / sys.r_star == pytest.approx(1.0, abs=0.01)
    assert warm.n_rollouts < cold.n_rollouts


def test_clopper_pearson():
    assert clopper_pearson_upper(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000), rel=1e-9)
    assert clopper_pearson_upper(5, 5) == 1.0
    from scipy.stats import binom
    u = clopper_pearson_upper(3, 100)
    assert binom.cdf(3, 100, u) == pytest.approx(0.05, rel=1e-6)


BAD = [
    (dict(C=np.eye(3)), "expected C of shape (2, 2) or a diagonal of length 2"),
    (dict(C=np.zeros((2, 2))), "expected an invertible C"),
    (dict(p=3), "expected norm p in {1, 2, inf}, actual value: 3"),
    (dict(delta=0.0), "expected delta > 0, actual value: 0.0"),
    (dict(delta=-1), "expected delta > 0, actual value: -1"),
    (dict(horizon=0), "expected horizon T >= 1 (an integer), actual value: 0"),
    (dict(restart=2), "unknown key 'restart' in the estimator settings of (arguments); did you mean 'restarts'?"),
    (dict(rtol=1.5), "expected 0 < rtol < 1, actual value: 1.5"),
    (dict(grad="sgd"), "expected grad in ('autodiff', 'fd-forward', 'fd-central'), actual value: 'sgd'"),
    (dict(update="adam"), "expected update in ('auto', 'boundary', 'pgd'), actual value: 'adam'"),
    (dict(warm_start=[0.1, float("nan")]), "expected a finite initial state, actual value: [0.1, nan]"),
    (dict(warm_start=[0.1, 0.2, 0.3]), "expected a state of length 2 (x0, x1), actual shape: (3,)"),
    (dict(n_check=-5), "expected n_check >= 0 (an integer), actual value: -5"),
    (dict(n_check=2.5), "expected n_check >= 0 (an integer), actual value: 2.5"),
    (dict(restarts=1.7), "expected restarts >= 0 (an integer), actual value: 1.7"),
    (dict(steps="2"), "expected steps >= 0 (an integer), actual value: '2'"),
    (dict(max_levels=0), "expected max_levels >= 1 (an integer), actual value: 0"),
    (dict(check_budget=-1), "expected check_budget >= 0 (an integer), actual value: -1"),
    (dict(line_points=True), "expected line_points >= 0 (an integer), actual value: True"),
    (dict(ridge_points=-1), "expected ridge_points >= 0 (an integer), actual value: -1"),
    (dict(invariant="yes"), "expected invariant 'auto', True, False or a dict"),
]


@pytest.mark.parametrize("kwargs,msg", BAD, ids=[m[:30] for _, m in BAD])
def test_bad_input_clear_error(kwargs, msg):
    loop = CubicSystem.random(2, seed=0).closed_loop()
    with pytest.raises(ValueError, match=re.escape(msg)):
        estimate_roa(loop, **kwargs)


def test_loop_with_the_wrong_number_of_columns_is_one_clear_error():
    from roa_gym.closed_loop import score

    class ThreeColumns:  # a user's black-box loop that returns 3 coordinates for a 2-D spec
        spec = CubicSystem.random(2, seed=0).closed_loop().spec

        def simulate(self, x0, horizon, *, delta, tail_from=None):
            x0 = np.asarray(x0)
            return score(self.spec, delta, np.zeros(len(x0)), np.zeros((len(x0), 3)), horizon=horizon)

    loop = ThreeColumns()
    with pytest.raises(ValueError, match=re.escape("expected the closed loop's final states of shape (5, 2)")):
        estimate_roa(loop, grad="fd-forward", invariant=False)


def test_bad_equilibrium_length():
    from roa_gym.specs import StateSpec
    with pytest.raises(ValueError, match=re.escape("expected equilibrium of length 2, actual length: 3")):
        StateSpec(names=("a", "b"), equilibrium=(0.0, 0.0, 0.0))


def test_every_estimate_says_where_its_rollouts_and_time_went():
    from roa_gym.search import ROAEstimate

    loop = CubicSystem.random(2, seed=0).closed_loop()
    est = estimate_roa(loop, restarts=2, steps=5, n_check=50)
    prof = est.profile
    assert prof["rollouts"] == est.n_rollouts
    assert sum(prof["batch_sizes"].values()) == prof["passes"] and prof["gradient_passes"] >= 1
    assert sum(b * k for b, k in prof["batch_sizes"].items()) == est.n_rollouts
    assert 50 in prof["batch_sizes"]  # the sampling check is one pass of n_check rollouts
    assert 0 < prof["simulate_s"] <= prof["wall_s"] and prof["wall_s"] == est.wall_s
    assert ROAEstimate.from_dict(est.to_dict()).profile == prof


def test_the_black_box_engine_splits_simulate_time_into_policy_and_env():
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    loop = GymClosedLoop(task, lambda obs: np.zeros((len(obs), 1)), n_envs=8)
    try:
        est = estimate_roa(loop, grad="fd-forward", restarts=1, steps=1, n_check=8, rtol=0.2, horizon=10,
                           invariant=False, probes=4)
    finally:
        loop.close()
    prof = est.profile
    assert prof["policy_s"] > 0 and prof["env_s"] > 0
    assert prof["policy_s"] + prof["env_s"] <= prof["simulate_s"] * 1.05
    assert prof["gradient_passes"] == 0  # finite differences: every pass is a plain rollout batch
