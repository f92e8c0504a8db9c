"""Thin failing arcs under the survival criterion (issue 37): the ridge search, the step-0 term left out where the
ball lies inside the safe box, and the flags that say the attack cycled or that only random points found the
counterexample."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roa_gym.attack import attack_level
from roa_gym.criteria import Criterion, inner_radius
from roa_gym.gradients import Objective
from roa_gym.search import FLAGS, estimate_roa
from roa_gym.systems.thin_arc import (
    THIN_ARC_CASES,
    thin_arc_loop,
    thin_arc_safe_box,
    thin_arc_truth,
    thin_arc_validate,
)


def test_the_thin_arc_truth_holds_under_numpy_rollouts_of_the_whole_horizon():
    val = thin_arc_validate(2, w=0.05, samples=20_000)
    assert val["inside_failures"] == 0 and not val["ray_below_fails"] and val["ray_above_fails"]
    assert val["r_star"] == pytest.approx(1 / (0.5 * 0.3 / math.hypot(0.3, 1.0) + 1.5), rel=1e-3)  # near the peak


def _objective(n: int, w: float, grad: str = "autodiff") -> Objective:
    loop = thin_arc_loop(n, w=w)
    box = thin_arc_safe_box(n)
    crit = Criterion("survival", 1e-2, 1, tuple(-b for b in box), box, box_fails=True)
    return Objective(loop, np.eye(n), 10, 1e-2, grad=grad, criterion=crit)


def test_the_ridge_search_finds_the_arc_that_the_boundary_update_jumps_past():
    """From a start 0.02 rad off the peak at 1.01 r*, the boundary step lands far away (loss 0.95 -> 0.61, the
    cusp's gradient is nearly tangent) and then sits at an axis; the ridge search climbs the cusp and fails."""
    r_star, u = thin_arc_truth(2, w=0.3)
    a0 = math.atan2(u[1], u[0]) + 0.02
    start = 1.01 * r_star * np.array([[math.cos(a0), math.sin(a0)]])
    kw = dict(restarts=0, steps=20, warm_starts=[start], probes=0, line_points=4)
    plain = attack_level(_objective(2, 0.3), 1.01 * r_star, 2, np.random.default_rng(0), **kw)
    ridge = attack_level(_objective(2, 0.3), 1.01 * r_star, 2, np.random.default_rng(0), ridge=12, **kw)
    assert not plain.found and plain.best_loss < 1 and plain.cycles == 0  # no ridge: nothing counted either
    assert ridge.found and ridge.cycles == 1 and ridge.fail_loss > 1


@pytest.mark.parametrize("name", list(THIN_ARC_CASES))
def test_thin_arcs_within_one_percent_and_flagged(name):
    n, w, h, term = THIN_ARC_CASES[name]
    r_star, _ = thin_arc_truth(n, w=w, h=h)
    box = {} if term else {"safe_box": thin_arc_safe_box(n, h)}  # the box as termination, or as the safe box
    est = estimate_roa(thin_arc_loop(n, w=w, h=h, terminate=term), p=2, criterion="survival", seed=1, n_check=200,
                       **box)
    assert abs(est.radius / r_star - 1) <= 0.01 and r_star * 0.99 < est.r_hi
    assert "attack-cycled" in est.flags  # the estimate is fragile there, and says so
    assert est.criterion == "survival" and est.r_max == 1.0


def test_probes_only_is_raised_when_random_points_alone_found_the_counterexample():
    kw = dict(p=2, criterion="survival", safe_box=thin_arc_safe_box(2))
    est = estimate_roa(thin_arc_loop(2, w=0.05), seed=2, **kw)
    assert est.counterexample_source in ("probe", "check") and "probes-only" in est.flags
    # the adaptive budget's cheap levels climb from one start: there the probes find the arc first at seeds 0-4
    by_gradient = estimate_roa(thin_arc_loop(2, w=0.05), seed=5, n_check=200, **kw)
    assert by_gradient.counterexample_source == "gradient" and "probes-only" not in by_gradient.flags
    assert "1000: 0.70" in FLAGS["probes-only"] and "whole box" in FLAGS["flat-loss"]


def test_no_cycle_flag_and_no_probes_only_on_a_plain_contraction_under_survival():
    """x' = 0.5 x + 1.2 x_2 e_1 leaves the box |x_1| <= 1 from a large x_2: a broad failing set that the gradient finds
    at once; nothing cycles."""
    import torch

    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.specs import StateSpec

    A = torch.tensor([[0.5, 1.2], [0.0, 0.5]], dtype=torch.float64)
    spec = StateSpec(names=("a", "b"), equilibrium=(0.0, 0.0), low=(-1.0, -1.0), high=(1.0, 1.0), horizon=10)
    est = estimate_roa(TorchClosedLoop(lambda x: x @ A.T, spec), p=2, criterion="survival", safe_box=(1.0, 1.0),
                       seed=0, n_check=200)
    truth = 1 / math.hypot(0.5, 1.2)  # max over the circle of 0.5 x_1 + 1.2 x_2, the first step (later ones: less)
    assert abs(est.radius / truth - 1) <= 0.01
    assert "attack-cycled" not in est.flags and "probes-only" not in est.flags


def test_inner_radius_of_the_safe_box_and_the_step0_term():
    crit = Criterion("survival", 1e-2, 0, (-1.0, -3.0), (2.0, 3.0), box_fails=True)
    assert inner_radius(crit, np.eye(2), 2) == 1.0
    assert inner_radius(crit, np.diag([1.0, 0.25]), math.inf) == pytest.approx(0.75)  # x_2 = z_2 / 0.25
    assert inner_radius(Criterion(), np.eye(2), 2) == math.inf


def test_flat_loss_reads_as_converging_at_the_cap_and_as_blind_next_to_a_counterexample():
    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.specs import StateSpec

    spec = StateSpec(names=("a", "b"), equilibrium=(0.0, 0.0), low=(-1.0, -1.0), high=(1.0, 1.0), horizon=60,
                     delta=1e-2)
    est = estimate_roa(TorchClosedLoop(lambda x: 0.5 * x, spec), seed=0, n_check=50, restarts=1, steps=2)
    assert est.at_cap and "flat-loss" in est.flags  # x_T = 2^-60 x0: nothing fails, the gradient is ~1e-18
    (line,) = [t for t in est.explain_flags() if t.startswith("flat-loss")]
    assert "nothing failed up to the cap" in line and "blind next to" not in line
