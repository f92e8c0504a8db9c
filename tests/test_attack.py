"""Projections, boundary updates and sampling, against brute-force references."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from roa_gym.attack import (
    attack_level,
    attack_radii,
    boundary_update,
    project,
    project_l1,
    sample_ball,
    sample_sphere,
    to_sphere,
)
from roa_gym.specs import norm

NORMS = [1, 2, math.inf]


def _reference_projection(v, r, p):
    """argmin ||w - v||_2 s.t. ||w||_p <= r, by a generic constrained optimiser (split w = a - b for l1)."""
    n = v.size
    if p == 1:
        # variables (a, b) >= 0, w = a - b, sum(a + b) <= r: smooth QP
        def f(ab):
            w = ab[:n] - ab[n:]
            return 0.5 * np.sum((w - v) ** 2)
        cons = [{"type": "ineq", "fun": lambda ab: r - ab.sum()}]
        split = np.concatenate([np.maximum(v, 0), np.maximum(-v, 0)])
        best = None  # SLSQP can stop early at a degenerate vertex (seen once under pytest-xdist): best of 3 starts
        for x0 in (0.5 * split, split * min(1.0, r / max(split.sum(), 1e-12)), np.zeros(2 * n)):
            res = minimize(f, x0, bounds=[(0, None)] * (2 * n), constraints=cons, method="SLSQP",
                           options={"ftol": 1e-14, "maxiter": 500})
            if res.x.sum() <= r * (1 + 1e-9) and (best is None or res.fun < best.fun):
                best = res
        return best.x[:n] - best.x[n:]
    if p == 2:
        cons = [{"type": "ineq", "fun": lambda w: r**2 - w @ w}]
        res = minimize(lambda w: 0.5 * np.sum((w - v) ** 2), np.zeros(n), constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 500})
        return res.x
    res = minimize(lambda w: 0.5 * np.sum((w - v) ** 2), np.zeros(n), bounds=[(-r, r)] * n, method="L-BFGS-B",
                   options={"ftol": 1e-15, "gtol": 1e-12})
    return res.x


@pytest.mark.parametrize("p", NORMS)
def test_projection_matches_optimiser(p):
    rng = np.random.default_rng(1)
    for _ in range(25):
        n = int(rng.integers(1, 8))
        v = rng.standard_normal(n) * rng.uniform(0.1, 3)
        r = float(rng.uniform(0.2, 2))
        w = project(v[None], r, p)[0]
        ref = _reference_projection(v, r, p)
        assert norm(w, p) <= r * (1 + 1e-9)
        np.testing.assert_allclose(w, ref, atol=2e-5)
        # optimality: the projection is at least as close as the (feasible up to 1e-8) reference
        assert np.sum((w - v) ** 2) <= np.sum((ref - v) ** 2) * (1 + 1e-7) + 1e-9


def test_l1_projection_brute_force_2d():
    # brute force on a fine grid of the l1 ball in 2-D
    rng = np.random.default_rng(2)
    t = np.linspace(-1, 1, 801)
    X, Y = np.meshgrid(t, t)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    pts = pts[np.abs(pts).sum(1) <= 1]
    for _ in range(10):
        v = rng.standard_normal(2) * 2
        w = project_l1(v[None], 1.0)[0]
        best = pts[np.argmin(((pts - v) ** 2).sum(1))]
        np.testing.assert_allclose(w, best, atol=4e-3)


def test_projection_keeps_inside_points():
    rng = np.random.default_rng(3)
    for p in NORMS:
        z = sample_ball(rng, 50, 5, p, 0.7)
        np.testing.assert_array_equal(project(z, 0.7, p), z)


@pytest.mark.parametrize("p", NORMS)
def test_boundary_update_maximises_linear_loss(p):
    rng = np.random.default_rng(4)
    n, r = 4, 1.3
    g = rng.standard_normal((20, n))
    z = boundary_update(g, r, p)
    np.testing.assert_allclose(norm(z, p, axis=1), r, rtol=1e-12)
    cand = sample_sphere(rng, 20000, n, p, r)
    # <g, z*> >= <g, z> for every sampled point of the ball
    assert np.all((g * z).sum(1) >= (g @ cand.T).max(1) - 1e-9)
    # and the maximum equals r ||g||_q (dual norm)
    q = {1: math.inf, 2: 2, math.inf: 1}[p]
    np.testing.assert_allclose((g * z).sum(1), r * norm(g, q, axis=1), rtol=1e-12)


@pytest.mark.parametrize("p", NORMS)
def test_sphere_and_ball_samples(p):
    rng = np.random.default_rng(5)
    s = sample_sphere(rng, 2000, 3, p, 2.0)
    np.testing.assert_allclose(norm(s, p, axis=1), 2.0, rtol=1e-12)
    b = sample_ball(rng, 20000, 3, p, 2.0)
    nb = norm(b, p, axis=1)
    assert nb.max() <= 2.0
    # uniform in a 3-D ball: P(||z|| <= r/2) = 1/8
    assert abs(np.mean(nb <= 1.0) - 1 / 8) < 0.01
    np.testing.assert_allclose(norm(to_sphere(b, 0.5, p), p, axis=1), 0.5, rtol=1e-12)


def _objective(A, grad="autodiff", horizon=20):
    from roa_gym.gradients import Objective
    from roa_gym.systems import linear_loop

    loop = linear_loop(np.asarray(A, float), horizon=horizon)
    return Objective(loop, np.eye(len(A)), horizon, 1e-2, grad=grad)


@pytest.mark.parametrize("grad", ["autodiff", "fd-forward"])
def test_duplicate_warm_starts_cost_one_row(grad):
    from roa_gym.attack import attack_level

    z = np.array([[0.3, -0.2]])
    costs = []
    for starts in ([z], [z, z.copy(), 1.0000001 * z]):
        obj = _objective(0.5 * np.eye(2), grad)  # stable: nothing fails, every step is taken
        res = attack_level(obj, 0.5, 2, np.random.default_rng(0), restarts=0, steps=4, warm_starts=starts)
        assert not res.found
        costs.append(res.n_rollouts)
    assert costs[0] == costs[1] > 0


def test_failing_warm_start_needs_no_backward_pass():
    import torch

    from roa_gym.attack import attack_level
    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.gradients import Objective
    from roa_gym.specs import StateSpec

    grad_passes = []

    def step(x):  # unstable x+ = 2x; records whether autograd is recording this rollout
        grad_passes.append(torch.is_grad_enabled() and x.requires_grad)
        return 2.0 * x

    spec = StateSpec(names=("a", "b"), equilibrium=(0.0, 0.0), low=(-1, -1), high=(1, 1), horizon=10, delta=1e-2)
    obj = Objective(TorchClosedLoop(step, spec), np.eye(2), 10, 1e-2, grad="autodiff")
    res = attack_level(obj, 0.5, 2, np.random.default_rng(0), restarts=0, steps=5,
                       warm_starts=[np.array([[0.1, 0.1]])])
    assert res.found and res.n_rollouts == 1
    assert grad_passes and (obj.n_calls, obj.grad_calls) == (1, 0)  # one forward pass, its backward never run
    # without a warm start the first pass is fused (value and gradient): autograd records it, the backward runs
    grad_passes.clear()
    attack_level(obj, 0.5, 2, np.random.default_rng(0), restarts=1, steps=5)
    assert any(grad_passes) and obj.grad_calls >= 1


def test_accelerating_log_loss_is_the_extension_signal():
    from roa_gym.attack import _accelerating

    assert _accelerating([1e-8, 2e-8, 5e-8, 2e-7])  # gains grow on a log scale
    assert not _accelerating([1e-8, 2e-8, 4e-8, 8e-8])  # steady: below the boundary the log-loss flattens
    assert not _accelerating([1e-8, 3e-8, 5e-8, 6e-8])  # slowing down
    assert not _accelerating([1e-8, 2e-8, 2e-8, 5e-8])  # one step gained nothing
    assert not _accelerating([0.0, 1e-8, 3e-8, 1e-7])  # a zero loss has no log
    assert not _accelerating([1e-8, 3e-8])  # too short to tell


@pytest.mark.slow
def test_a_level_still_accelerating_at_its_last_step_gets_more_steps():
    # cubic n = 100 (seed 1), 0.57% above r*: 20 steps of the boundary update end still climbing (the
    # failing cap is a thin one around the top eigenvector); the extension finds the failure
    import torch

    from roa_gym.gradients import Objective
    from roa_gym.systems import CubicSystem

    torch.set_num_threads(1)
    s = CubicSystem.random(100, seed=1)
    obj = Objective(s.closed_loop(horizon=100, delta=1e-2), np.eye(100), 100, 1e-2)
    r = 1.0057 * s.r_star
    plain = attack_level(obj, r, 2, np.random.default_rng(0), restarts=4, steps=20, probes=32, line_points=4)
    assert not plain.found and plain.iterations == 20
    ext = attack_level(obj, r, 2, np.random.default_rng(0), restarts=4, steps=20, probes=32, line_points=4,
                       extend=2)
    assert ext.found and 20 < ext.iterations <= 60
    # below r* the log-loss flattens: no extension, the same cost as without
    below = attack_level(obj, 0.95 * s.r_star, 2, np.random.default_rng(0), restarts=4, steps=20, probes=32,
                         line_points=4, extend=2)
    assert not below.found and below.iterations == 20


def test_central_rows_of_forward_differences_are_the_central_gradient():
    from roa_gym.gradients import Objective
    from roa_gym.systems import CubicSystem

    s = CubicSystem.random(5, seed=0)
    loop = s.closed_loop(horizon=30, delta=1e-2)
    z = np.random.default_rng(0).normal(size=(3, 5)) * 0.2
    fwd = Objective(loop, np.eye(5), 30, 1e-2, grad="fd-forward")
    cen = Objective(loop, np.eye(5), 30, 1e-2, grad="fd-central")
    mask = np.array([True, False, True])
    mixed = fwd.evaluate(z, central=mask)
    np.testing.assert_array_equal(mixed.grad[mask], cen.evaluate(z[mask]).grad)
    np.testing.assert_array_equal(mixed.grad[~mask], fwd.evaluate(z[~mask]).grad)
    assert mixed.n_rollouts == 3 + 3 * 5 + 2 * 5 and fwd.central_rows == 2


def _dense_top_cubic(n=12):
    """A cubic whose top eigenvalues crowd together (2.0, 1.98, ...): the boundary update is power iteration
    on M, and creeps toward the top eigenvector."""
    from roa_gym.systems import CubicSystem

    rng = np.random.default_rng(3)
    Q, R = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.linspace(2.0, 2.0 - 0.02 * (n - 1), n)
    return CubicSystem((Q * lam) @ Q.T)


@pytest.mark.slow
def test_forward_differences_jump_along_a_creeping_step(monkeypatch):
    # just outside r* the failing cap is thin; 15 plain steps of the fd boundary update end short of it,
    # the extrapolated steps (value-only, a few rollouts against n + 1 a step) reach it
    import roa_gym.attack as attack
    from roa_gym.gradients import Objective

    s = _dense_top_cubic()
    loop = s.closed_loop(horizon=100, delta=1e-2)
    r = 1.002 * s.r_star
    kw = dict(restarts=1, steps=15, probes=0, line_points=0)
    with_jumps = attack.attack_level(Objective(loop, np.eye(s.n), 100, 1e-2, grad="fd-forward"), r, 2,
                                     np.random.default_rng(0), **kw)
    monkeypatch.setattr(attack, "_EXTRAPOLATE", ())
    plain = attack.attack_level(Objective(loop, np.eye(s.n), 100, 1e-2, grad="fd-forward"), r, 2,
                                np.random.default_rng(0), **kw)
    assert with_jumps.found and not plain.found
    # inside r* nothing fails, jumps or not
    inside = attack.attack_level(Objective(loop, np.eye(s.n), 100, 1e-2, grad="fd-forward"), 0.995 * s.r_star, 2,
                                 np.random.default_rng(0), **kw)
    assert not inside.found


def test_extrapolated_pick_is_not_rolled_out_again(monkeypatch):
    """fd: the point the extrapolation picked was rolled out in its candidate batch; the next iteration takes that
    outcome instead of rolling it out again. The same path (losses, best point, iterations, to rounding) for B
    rollouts fewer per iteration after the first extrapolation."""
    import roa_gym.attack as attack
    from roa_gym.gradients import Objective

    s = _dense_top_cubic()
    loop = s.closed_loop(horizon=60, delta=1e-2)
    kw = dict(restarts=2, steps=6, probes=0, line_points=0)

    def level():
        return attack.attack_level(Objective(loop, np.eye(s.n), 60, 1e-2, grad="fd-forward"), 0.99 * s.r_star, 2,
                                   np.random.default_rng(0), **kw)

    reused = level()
    monkeypatch.setattr(attack._Attack, "known_outcome", lambda self, rows, Za: self.objective.value(Za))
    again = level()
    assert not reused.found and reused.iterations == again.iterations == 6
    # the torch loop's last bits depend on the batch a point is rolled out in, so the paths agree to rounding
    np.testing.assert_allclose(reused.losses, again.losses, rtol=1e-9)
    np.testing.assert_allclose(reused.z_best, again.z_best, rtol=1e-9)
    # extrapolation from iteration 1 on: iterations 2..6 and the final value-only pass take the known outcome
    assert again.n_rollouts - reused.n_rollouts == 2 * 5


def test_forward_differences_turn_central_where_a_step_went_downhill():
    # near the failure boundary the loss curves so sharply that the O(eps) forward bias outweighs the part of
    # the gradient along the sphere: the step from a near-optimal start goes downhill, and the row is then
    # differenced centrally; far inside, forward differences are fine and nothing escalates
    import roa_gym.attack as attack
    from roa_gym.gradients import Objective

    s = _dense_top_cubic()
    loop = s.closed_loop(horizon=100, delta=1e-2)
    _, V = np.linalg.eigh(s.M)
    u = V[:, -1] + 0.05 * V[:, -2]
    u = u[None] / np.linalg.norm(u)
    central = {}
    for fac in (0.5, 0.99):
        obj = Objective(loop, np.eye(s.n), 100, 1e-2, grad="fd-forward")
        res = attack.attack_level(obj, fac * s.r_star, 2, np.random.default_rng(0), restarts=0, steps=15, probes=0,
                                  line_points=0, warm_starts=[u])
        assert not res.found
        central[fac] = obj.central_rows
    assert central[0.5] == 0 and central[0.99] > 0


@pytest.mark.parametrize("radii", [[0.8], [0.7, 0.8, 0.9]])
def test_a_failing_warm_start_rolls_out_only_the_probes_nearer_than_it_and_finds_what_all_would(radii):
    """Failing set: ||x|| > 0.5 (x+ = x ||x||^2 / 0.25). A warm start that fails at every radius answers the level: of
    the 32 probes (16 on the sphere, 16 inside the ball, as attack_radii draws them) only those nearer than that
    failure are rolled out, and the nearest failure seen (the search's next r_hi and counterexample) is that of all
    of them in one batch."""
    torch = pytest.importorskip("torch")
    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.gradients import Objective
    from roa_gym.specs import StateSpec

    spec = StateSpec(names=("a", "b"), equilibrium=(0.0, 0.0), low=(-2, -2), high=(2, 2), horizon=10, delta=1e-2)
    loop = TorchClosedLoop(lambda x: x * (x * x).sum(-1, keepdim=True) / 0.25, spec)
    obj = Objective(loop, np.eye(2), 10, 1e-2, grad="autodiff")
    obj.track(2)  # the nearest failure seen, as the search keeps it
    res = attack_radii(obj, radii, 2, np.random.default_rng(0), restarts=2, steps=5, probes=32,
                       warm_starts=[np.array([[0.6, 0.0]])])
    assert all(r.found and r.source == "gradient" for r in res)
    # the probes attack_radii drew (its first draws: the warm start is given, so no random restarts before them)
    rng = np.random.default_rng(0)
    P = np.concatenate([sample_sphere(rng, 16, 2, 2, radii[0]), sample_ball(rng, 16, 2, 2, radii[0])])
    P = np.concatenate([P * (r / radii[0]) for r in radii])
    warm = to_sphere(np.array([[0.6, 0.0]]), radii[0], 2)
    warm = np.concatenate([warm * (r / radii[0]) for r in radii])
    # nearer than the warm start's failure at the smallest radius (the sphere's probes there, a rounding below it,
    # count: in one batch they would have won the tie)
    nearer = norm(P, 2, axis=1) < norm(warm, 2, axis=1).min()
    assert obj.n_rollouts == len(warm) + int(nearer.sum()) < len(warm) + len(P)
    every = np.concatenate([warm, P])
    with torch.no_grad():
        final = loop.simulate(every, 10, delta=1e-2)
    nu = norm(every, 2, axis=1)
    k = int(np.argmin(np.where(final.failed, nu, np.inf)))  # one batch's nearest failure: the first of the nearest
    got = obj.nearest_failure()
    assert got[0] == nu[k] and np.array_equal(got[1], every[k])
    assert nu[final.failed].min() < radii[0]  # an inside probe did beat the warm start: the case is not vacuous
