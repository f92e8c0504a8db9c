"""k-section, the adaptive budget, Anderson acceleration and the profile (docs/method.md §2, "Wall time")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_estimate_trust import Recording, _assert_bracket_invariant, _bumpy_loop

from roa_gym import estimate_roa
from roa_gym.attack import attack_level, attack_radii
from roa_gym.config import AttackConfig, ConfigError
from roa_gym.gradients import Objective
from roa_gym.search import SIGNALS, ROAEstimate, choose_k
from roa_gym.systems import CubicSystem
from roa_gym.systems.ellipse import ellipse_loop

LEGACY = dict(budget="full", ksection=1, accelerate=False)
NEW = dict(budget="adaptive", accelerate=True)


@pytest.mark.parametrize("n,seed", [(2, 0), (5, 1)])
@pytest.mark.parametrize("grad", ["autodiff", "fd-forward"])
@pytest.mark.slow
def test_ksection_and_bisection_give_the_same_bracket_on_the_cubic(n, seed, grad):
    s = CubicSystem.random(n, seed=seed)
    rtol = 5e-3
    # 10 gradient steps per level (default 20): the same radii and levels (6 vs 5 at n = 2, 11 vs 6 at n = 5) in
    # all four cases; bisection + k-section rollouts 4658 -> 3269 (n = 2 fd-forward), 11120 -> 6482 (n = 5
    # fd-forward), gradient passes 126 -> 80 (n = 5 autodiff), 67 both ways at n = 2 autodiff
    bis = estimate_roa(s.closed_loop(), grad=grad, ksection=1, n_check=0, rtol=rtol, seed=seed, steps=10, **NEW)
    kse = estimate_roa(s.closed_loop(), grad=grad, ksection=5, n_check=0, rtol=rtol, seed=seed, steps=10, **NEW)
    assert kse.profile["radii_per_pass"].get("5", 0) >= 1  # five radii per pass did run
    for e in (bis, kse):
        assert e.r_hi - e.r_lo <= rtol * e.r_hi
        assert e.r_lo <= s.r_star * (1 + rtol) and e.r_hi >= s.r_star * (1 - rtol)
    assert abs(kse.radius - bis.radius) <= 2 * rtol * s.r_star
    assert kse.profile["levels"] < bis.profile["levels"]  # fewer, wider passes


@pytest.mark.slow
def test_ksection_on_an_ellipse_with_known_radius():
    loop = ellipse_loop(axes=(0.6, 1.5))  # the largest l2 ball inside the ellipse: radius 0.6, the short axis
    for k in (1, 3, 9):
        e = estimate_roa(loop, ksection=k, n_check=0, rtol=1e-2)
        assert e.r_lo <= 0.6 * 1.01 and e.r_hi >= 0.6 * 0.99, k


@pytest.mark.parametrize("k", [2, 7])  # k = 2 and a k > 2 (4 and 7 ran the same pass code)
@pytest.mark.parametrize("grad", ["autodiff", "fd-forward"])
@pytest.mark.parametrize("seed", [0, 3])
def test_ksection_never_reports_a_radius_above_a_failing_point_it_rolled_out(k, grad, seed):
    rng = np.random.default_rng(seed)
    n = 2
    loop = _bumpy_loop(n, rng.standard_normal(n), 0.4, 0.1, rng.uniform(-0.6, 0.6, n), 0.08, horizon=15)
    C = np.eye(n)
    rec = Recording(loop, 15)
    est = estimate_roa(rec, grad=grad, ksection=k, seed=seed, restarts=2, steps=6, probes=8, n_check=100)
    _assert_bracket_invariant(est, rec, C, 2)


@pytest.mark.slow
def test_attack_radii_answers_every_radius_above_a_failure():
    s = CubicSystem.random(3, seed=0)
    obj = Objective(s.closed_loop(), np.eye(3), 100, 1e-2)
    radii = s.r_star * np.array([0.5, 0.9, 1.05, 1.3, 2.0])
    res = attack_radii(obj, radii, 2, np.random.default_rng(0), restarts=2, steps=20, probes=4)
    assert [r.r for r in res] == sorted(radii)
    assert [r.found for r in res] == [False, False, True, True, True]
    for r in res:
        if r.found:
            assert np.linalg.norm(r.z_fail) <= r.r * (1 + 1e-9)
    assert sum(r.n_rollouts for r in res) == obj.n_rollouts


@pytest.mark.slow
def test_anderson_acceleration_reaches_the_failure_in_fewer_steps():
    s = CubicSystem.random(200, seed=0)
    r = 1.01 * s.r_star
    z0 = np.random.default_rng(1).standard_normal((1, 200))
    its = {}
    for acc in (False, True):
        obj = Objective(s.closed_loop(), np.eye(200), 100, 1e-2)
        res = attack_level(obj, r, 2, np.random.default_rng(0), restarts=0, steps=60, warm_starts=[z0],
                           accelerate=acc, patience=60)
        assert res.found
        its[acc] = res.iterations
    assert its[True] < 0.75 * its[False], its


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_cubic_quadratic_form_and_its_gradient_on_every_product_path(dtype):
    # every path of _sym_product (BLAS ?symv row by row, the thin product, y @ M) under _sym_quadratic, against
    # autograd through the plain y @ M: the value y^T M y and the gradient (g y) M^T + g (y M), which the custom
    # backward gives as 2 g (y M) without a second pass over M
    import torch

    from roa_gym.systems.cubic import SYMV_MIN_N, SYMV_ROWS, THIN_BATCH, _sym_quadratic, random_pd_matrix

    dt = getattr(torch, dtype)
    n = SYMV_MIN_N + 44
    M = torch.as_tensor(random_pd_matrix(n, 0), dtype=dt)
    quad = _sym_quadratic(M)
    tol = 1e-4 if dtype == "float32" else 1e-10
    for b in (1, SYMV_ROWS, SYMV_ROWS + 1, THIN_BATCH + 3):
        y = torch.randn(b, n, dtype=dt, generator=torch.Generator().manual_seed(b), requires_grad=True)
        y_ref = y.detach().clone().requires_grad_(True)
        out, ref = quad(y), ((y_ref @ M) * y_ref).sum(dim=1, keepdim=True)
        assert out.dtype == dt and out.shape == (b, 1)
        torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
        w = torch.randn(b, 1, dtype=dt)
        (out * w).sum().backward()
        (ref * w).sum().backward()
        torch.testing.assert_close(y.grad, y_ref.grad, rtol=tol, atol=tol)


def test_a_diagonal_c_takes_no_n_by_n_work_and_gives_the_same_numbers():
    # C diagonal (the default): the condition number, r_max and z <-> x from the diagonal, equal to the dense forms
    import torch

    from roa_gym.specs import StateSpec, dual_norm, norm

    n = 7
    spec = StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.1,) * n, low=(-2.0,) * n,
                     high=(3.0,) * n)
    C = np.diag(np.linspace(-2.0, 5.0, n + 1)[np.arange(n + 1) != 2])  # signed, no zero
    Cinv = np.linalg.inv(C)
    assert spec._diagonal(C) is not None and spec._diagonal(C + 1e-9 * np.ones((n, n))) is None
    assert spec.check_C(C) is not None
    for p in (1, 2, math.inf):
        dense = float(np.min(np.minimum(spec.xe + 2.0, 3.0 - spec.xe) / norm(Cinv, dual_norm(p), axis=1)))
        assert spec.r_max(C, p) == pytest.approx(dense, rel=1e-12)
    with pytest.raises(ValueError, match="invertible"):
        spec.check_C(np.diag([1.0] * (n - 1) + [1e-13]))
    s = CubicSystem.random(n, seed=0)
    loop = s.closed_loop(horizon=20)
    obj = Objective(loop, C, 20, 1e-2)
    z = np.random.default_rng(0).standard_normal((3, n)) * 0.3
    np.testing.assert_array_equal(obj.to_x(z), z @ Cinv.T)
    np.testing.assert_allclose(obj.to_z(obj.to_x(z)), z, rtol=1e-12)
    ev = obj.evaluate(z)
    zt = torch.as_tensor(z, dtype=torch.float64).requires_grad_(True)
    loss, _ = loop.torch_loss(zt @ torch.as_tensor(Cinv.T), 20)
    (g,) = torch.autograd.grad(loss.sum(), zt)
    np.testing.assert_allclose(ev.grad, g.numpy(), rtol=1e-10)


def test_extension_only_where_the_climb_can_reach_the_threshold():
    from roa_gym.attack import _accelerating

    curve = [1e-8, 1.05e-8, 1.12e-8, 1.22e-8]  # accelerating on a log scale, 13 e-folds below delta = 1e-2
    assert _accelerating(curve)
    assert not _accelerating(curve, threshold=1e-2, ahead=10)  # at this pace 10 more steps gain about 5 of the 13
    assert _accelerating(curve, threshold=2e-8, ahead=10)  # the threshold within reach
    assert _accelerating(curve, threshold=float("inf"), ahead=10)  # no finite threshold: the plain rule
    assert not _accelerating([1e-8, 2e-8, 4e-8, 8e-8], threshold=1.0, ahead=100)  # not accelerating at all
    # the cubic level 0.57% above r* that the extension exists for still gets it under accelerate=True
    s = CubicSystem.random(100, seed=1)
    obj = Objective(s.closed_loop(horizon=100, delta=1e-2), np.eye(100), 100, 1e-2)
    ext = attack_level(obj, 1.0057 * s.r_star, 2, np.random.default_rng(0), restarts=4, steps=20, probes=32,
                       line_points=4, extend=2, accelerate=True)
    assert ext.found


@pytest.mark.slow
def test_adaptive_budget_costs_less_on_a_smooth_system_at_the_same_radius():
    s = CubicSystem.random(10, seed=0)
    # 10 gradient steps per level (default 20) in both: the same radius (0.72549542978721, to 1e-16) and cheap
    # budget; rollouts 1776 full against 749 cheap (1895 against 855 at 20), gradient passes 50 + 50 against 80 + 94
    full = estimate_roa(s.closed_loop(), steps=10, **LEGACY)
    cheap = estimate_roa(s.closed_loop(), steps=10, **NEW)
    assert not cheap.signals and cheap.profile["budget"].startswith("cheap") and cheap.check_n == 100
    assert abs(cheap.radius - full.radius) <= 2 * full.rtol * s.r_star
    assert cheap.n_rollouts < full.n_rollouts / 2


@pytest.mark.slow
def test_a_probe_beating_the_warm_start_escalates_and_the_island_is_still_found():
    # an island of failure off the ray of the first counterexample: cheap levels clear balls the island lies in,
    # the check or a probe finds it, and the full budget takes over
    from roa_gym.systems.hard import fails_numpy, island_loop, island_step_numpy, island_truth, polar_scan_radius

    loop = island_loop()
    # island_truth()'s scan (2000 rays, radii 0.01, 0.02, ... up to 1.5, then refined) stopped at 0.62: the
    # coarse points up to 0.62 are the same, a ray whose first failure is beyond 0.62 refines to above 0.62, and
    # the least refined radius is below it, so the answer is the same float (0.6044904076625048 both ways,
    # 128700 point rollouts against 307840); if nothing failed below 0.62 the full scan runs
    # island_truth()'s failure test (its default map, T = 200, delta = 0.01, bound 1e3), except that a row is done,
    # and passes, once it is within 0.09 of the origin (checked every 10 steps): there |x - c| >= 0.58, the island's
    # term of the flow is below 2e-6, and x' = -x + that keeps the ball, inside delta's (radius 0.1), at any later T.
    # The same float as rolling every row out to T (0.6044904076625048), in 3.8 s against 29 s
    def fails(x):
        return fails_numpy(island_step_numpy, x, 200, 0.01, 1e3, settled=lambda z: np.sum(z * z, axis=1) <= 0.09**2)

    truth = polar_scan_radius(fails, 0.62)
    if truth >= 0.62:
        truth = island_truth()
    # 5 gradient steps per level (default 20) and n_check 200 (default 1000; the cheap check draws 20, not 100): the
    # same radius 0.6037739426775632, signal (flat-loss) and escalation as at 20 or 10 steps and n_check 1000;
    # 35 gradient passes and 927 rollouts against 108 / 70 passes and 2169 rollouts at (20 or 10, 1000)
    est = estimate_roa(loop, seed=0, steps=5, n_check=200, **NEW)
    assert est.radius <= truth * 1.005 and est.radius >= 0.95 * truth
    assert est.signals and all(name in SIGNALS for name, _ in est.signals)
    assert est.profile["budget"] == "full" and est.check_n == est.n_check


@pytest.mark.slow
def test_narrow_cone_and_saddle_still_found_under_the_adaptive_budget():
    from roa_gym.systems.hard import narrow_cone_loop, narrow_cone_truth, saddle_manifold_loop, saddle_manifold_truth

    # 10 gradient steps per level (default 20): radii 0.4956069978641905 and 0.8652388301850571, budget "cheap,
    # confirmed at the full budget", both flagged attack-cycled (the ridge search took over), 31 and 50 gradient passes
    for loop, truth in ((narrow_cone_loop(), narrow_cone_truth()), (saddle_manifold_loop(), saddle_manifold_truth())):
        est = estimate_roa(loop, seed=0, steps=10, **NEW)
        assert 0.95 * truth <= est.radius <= 1.005 * truth, (loop, est.radius, truth)


def test_choose_k_follows_the_measured_batch_cost():
    flat = [(1, 0.01), (4, 0.01), (40, 0.0105)]
    linear = [(1, 0.01), (4, 0.04), (40, 0.4)]
    assert choose_k(flat, 3)[0] > 1
    assert choose_k(linear, 3)[0] == 1
    assert choose_k([(1, 0.01)], 3)[0] == 1  # one batch size: nothing to fit
    k, fit = choose_k([(1, 0.01), (4, 0.01)], 3)
    assert k * 3 <= 2 * 4 or k == 1  # no further than twice the largest batch measured
    assert fit["b_s"] >= 0


@pytest.mark.slow
def test_profile_reports_where_the_time_goes_and_round_trips():
    s = CubicSystem.random(3, seed=0)
    est = estimate_roa(s.closed_loop(), n_check=50)
    prof = est.profile
    for key in ("rollouts", "passes", "gradient_passes", "batch_sizes", "simulate_s", "wall_s", "levels",
                "radii_per_pass", "budget"):
        assert key in prof, key
    assert prof["rollouts"] == est.n_rollouts
    assert sum(prof["batch_sizes"].values()) == prof["passes"]
    assert sum(int(k) * v for k, v in prof["batch_sizes"].items()) == est.n_rollouts
    assert 0 < prof["simulate_s"] <= prof["wall_s"]
    back = ROAEstimate.from_dict(est.to_dict())
    assert back == est and back.signals == est.signals


def test_speed_settings_are_checked_and_legacy_keys_unchanged():
    with pytest.raises(ConfigError, match="expected budget one of 'adaptive', 'full'"):
        AttackConfig(budget="cheap")
    with pytest.raises(ConfigError, match="expected ksection"):
        AttackConfig(ksection=0)
    with pytest.raises(ConfigError, match="expected bisection"):
        AttackConfig(bisection="golden")
    legacy = AttackConfig(**LEGACY).key_text()
    assert ";budget=" not in legacy and "ksection" not in legacy and "accelerate" not in legacy
    # the defaults are the adaptive budget with acceleration: their rows' keys say so, rows of the search as it
    # was (the legacy values) keep theirs
    default = AttackConfig().key_text()
    assert default.endswith(";budget=adaptive;accelerate=true") and default.replace(
        ";budget=adaptive;accelerate=true", "") == legacy
    assert "budget=adaptive" not in AttackConfig(budget="full").key_text()
    # the ridge search's default (the criterion's) keeps the keys; a count given is in them
    off = AttackConfig(ridge_points=0).key_text()
    assert "ridge_points" not in default and ";ridge_points=0;" in off and off.replace("ridge_points=0;", "") == default


@pytest.mark.slow
def test_paper_attack_settings_run_plain_bisection_from_fresh_starts():
    s = CubicSystem.random(2, seed=0)
    est = estimate_roa(s.closed_loop(), grad="fd-central", restarts=1, probes=0, n_check=0, invariant=False,
                       bisection="plain", warm_levels=False, line_points=0, **{**LEGACY})
    assert abs(est.radius / s.r_star - 1) < 0.01
    first = [h.r for h in est.history[:3]]
    assert math.isclose(first[1], first[0] / 2, rel_tol=1e-9)  # the cap, then its half


def _counting_cubic(n: int, seed: int):
    """A cubic closed loop whose step records the batch size of every call."""
    import torch

    from roa_gym.closed_loop import TorchClosedLoop

    s = CubicSystem.random(n, seed=seed)
    loop = s.closed_loop()
    sizes: list[int] = []

    def step(x):
        sizes.append(int(x.shape[0]))
        return loop.step(x)

    return s, TorchClosedLoop(step, loop.spec, dtype=torch.float64, name="counting"), sizes


def test_a_diverging_row_leaves_the_batch_and_the_outcome_is_unchanged():
    """Rows whose state overflows stop being stepped; every row's loss, flag and gradient are what it gets alone."""
    s, loop, sizes = _counting_cubic(3, seed=0)
    u = np.linalg.eigh(s.M)[1][:, -1]  # the top eigendirection: x^T M x = r^2 lambda_max along it
    x0 = np.stack([0.5 * s.r_star * u, 30 * s.r_star * u, 0.9 * s.r_star * u, 3 * s.r_star * u])
    out = loop.simulate(x0, 100, delta=1e-2)
    assert list(out.failed) == [False, True, False, True] and out.diverged[[1, 3]].all()
    assert sizes[0] == 4 and sizes[-1] == 2 and len(sizes) == 100  # the two diverging rows left early
    for i in range(4):
        alone = loop.simulate(x0[i:i + 1], 100, delta=1e-2)
        assert alone.failed[0] == out.failed[i] and alone.loss[0] == out.loss[i]
        assert np.array_equal(np.isfinite(alone.final[0]), np.isfinite(out.final[i]))
    x = x0[[0, 2]]  # numpy reference of the clean rows
    for _ in range(100):
        x = s.step_numpy(x)
    np.testing.assert_allclose(out.final[[0, 2]], x, rtol=1e-10, atol=1e-14)
    # gradients: the batch's clean rows as alone, the diverged ones zero
    obj = Objective(loop, np.eye(3), 100, 1e-2, grad="autodiff")
    ev = obj.evaluate(x0)
    for i in (0, 2):
        np.testing.assert_allclose(ev.grad[i], obj.evaluate(x0[i:i + 1]).grad[0], rtol=1e-12)
    assert np.all(ev.grad[[1, 3]] == 0) and np.all(np.abs(ev.grad[[0, 2]]).sum(1) > 0)


def test_deferred_backward_gives_the_fused_gradient_and_rolls_out_once():
    s, loop, sizes = _counting_cubic(4, seed=1)
    z = np.random.default_rng(0).normal(size=(3, 4)) * 0.3 * s.r_star
    obj = Objective(loop, np.eye(4), 50, 1e-2, grad="autodiff")
    fused = obj.evaluate(z)
    n_calls = obj.n_calls
    out, backward = obj.forward(z)
    late = backward(np.array([0, 2]))
    assert obj.n_calls == n_calls + 1 and obj.grad_calls == 2  # one more pass, one more backward
    np.testing.assert_array_equal(late.grad, fused.grad[[0, 2]])
    np.testing.assert_array_equal(late.outcome.loss, fused.outcome.loss[[0, 2]])


def test_a_failing_warm_start_costs_one_forward_and_a_clean_one_is_not_rolled_out_twice():
    s = CubicSystem.random(3, seed=0)
    u = np.linalg.eigh(s.M)[1][:, -1]
    for r, fails in ((1.2 * s.r_star, True), (0.8 * s.r_star, False)):
        obj = Objective(s.closed_loop(), np.eye(3), 100, 1e-2, grad="autodiff")
        res = attack_level(obj, r, 2, np.random.default_rng(0), restarts=0, steps=3, probes=0,
                           warm_starts=[u[None]], patience=3)
        assert res.found == fails
        if fails:
            assert (obj.n_calls, obj.grad_calls) == (1, 0)
        else:  # every pass but the last (value-only at the step budget's end) carries its backward
            assert obj.grad_calls == obj.n_calls - 1 and obj.n_rollouts == obj.n_calls
