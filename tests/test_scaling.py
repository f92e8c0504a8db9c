"""The scaling search on a system whose best diagonal scaling is known: an axis-aligned ellipsoid ROA."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roa_gym.scaling import log_unit_ball_volume, log_volume, search_scaling
from roa_gym.search import estimate_roa
from roa_gym.systems.ellipse import ellipse_loop

FAST = dict(n_check=0, restarts=1, steps=10, rtol=1e-2, probes=8, invariant=False)


def test_unit_ball_volumes_match_the_closed_forms():
    assert math.exp(log_unit_ball_volume(2, 2)) == pytest.approx(math.pi)
    assert math.exp(log_unit_ball_volume(3, 2)) == pytest.approx(4 / 3 * math.pi)
    assert math.exp(log_unit_ball_volume(2, 1)) == pytest.approx(2.0)  # the diamond |x| + |y| <= 1
    assert math.exp(log_unit_ball_volume(3, "inf")) == pytest.approx(8.0)
    # the set {||C x|| <= r} has volume V r^n / det C
    assert math.exp(log_volume(2.0, np.array([0.5, 4.0]), 2)) == pytest.approx(math.pi * 4 / 2)


@pytest.mark.slow
def test_the_ellipse_loop_has_the_ellipse_as_its_roa():
    # with C = diag(1/a) the ellipse is the unit ball: the radius is 1 (to the attack's tolerance)
    est = estimate_roa(ellipse_loop((2.0, 0.5)), C=[0.5, 2.0], **FAST)
    assert est.radius == pytest.approx(1.0, rel=0.02)
    # with C = I the largest l2 ball inside it has the short semi-axis as radius
    est = estimate_roa(ellipse_loop((2.0, 0.5)), C=[1.0, 1.0], **FAST)
    assert est.radius == pytest.approx(0.5, rel=0.02)


@pytest.mark.slow
def test_cma_finds_the_scaling_that_fills_the_ellipse():
    # best diagonal: C ∝ diag(1/a) = diag(0.5, 2), ratio c0/c1 = 1/4; its ball is the ellipse, volume
    # pi a b = pi, against pi 0.5^2 for C = I: gain 4
    # 20 candidates (30 before): ratio 0.214 and gain 3.42 at 20 (0.245 and 3.91 at 30), in the same bounds.
    # T = 100, not the loop's 200: 1 - |x / a| grows 1.2x a step off the boundary, so the finite-T region is the
    # ellipse to ~1e-6 either way (the same candidates, ratio and radii; the gain agrees to 1e-11), at half the steps
    res = search_scaling(ellipse_loop((2.0, 0.5), horizon=100), p=2, method="cma", budget=20, seed=1, **FAST)
    assert res.candidates[0].C_diag == (1.0, 1.0)
    assert res.identity.radius == pytest.approx(0.5, rel=0.02)
    ratio = res.C_diag[0] / res.C_diag[1]
    assert 0.2 < ratio < 0.32, ratio
    assert math.prod(res.C_diag) == pytest.approx(1.0)  # C is normalised: geometric mean 1
    assert 3.3 < res.gain <= 4.0 * 1.02, res.gain
    # the reported gain is the volume ratio of the two balls it reports
    v_best = log_volume(res.estimate.radius, np.asarray(res.C_diag), 2)
    assert res.gain == pytest.approx(math.exp(v_best - log_volume(res.identity.radius, np.ones(2), 2)))
    assert res.n_rollouts == sum(c.n_rollouts for c in res.candidates)
    assert len(res.candidates) <= 20


@pytest.mark.slow
def test_random_proposals_respect_the_budget_and_never_lose_volume():
    res = search_scaling(ellipse_loop((2.0, 0.5)), p="inf", method="random", budget=4, seed=0, **FAST)
    assert len(res.candidates) == 4
    assert res.gain >= 1.0
    assert res.log_volume == max(c.log_volume for c in res.candidates)


@pytest.mark.parametrize("kw, match", [
    (dict(method="nelder"), "expected method in"),
    (dict(budget=1), "budget >= 2"),
    (dict(budget=2.5), "budget >= 2"),
    (dict(sigma=0.0), "sigma > 0"),
    (dict(max_ratio=1.0), "max_ratio > 1"),
    (dict(C=[1, 1]), "sets \\['C'\\] itself"),
])
def test_bad_arguments_are_one_line_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        search_scaling(ellipse_loop(), **kw)


def test_the_ellipse_loop_rejects_bad_axes():
    with pytest.raises(ValueError, match="positive finite semi-axes"):
        ellipse_loop((1.0, -2.0))
