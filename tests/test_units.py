"""Radii in physical units: the ball's reach per coordinate and the fraction of the box it covers, checked against
independent computations (Monte Carlo, sampled boundaries), and their place in scorecards and the leaderboard."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from roa_gym.errors import SpecError
from roa_gym.specs import StateSpec, get_spec, registered_specs, spec_from_dict, spec_to_dict


def _mc_fraction(spec: StateSpec, r: float, C: np.ndarray, p, n: int = 400_000, seed: int = 123) -> tuple[float, float]:
    """The fraction of uniform points of the box with ||C (x - x_e)||_p <= r, and its standard error (numpy only)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(spec.low), np.array(spec.high)
    x = rng.uniform(lo, hi, size=(n, spec.n))
    z = (x - np.array(spec.equilibrium)) @ C.T
    if p == "inf":
        nz = np.abs(z).max(axis=1)
    elif p == 1:
        nz = np.abs(z).sum(axis=1)
    else:
        nz = np.sqrt((z * z).sum(axis=1))
    f = float(np.mean(nz <= r))
    return f, math.sqrt(max(f * (1 - f), 1e-12) / n)


SPEC2 = StateSpec(names=("a", "b"), equilibrium=(0.3, -1.0), low=(-1.0, -3.0), high=(2.0, 4.0), scale=(1.5, 0.4))
SPEC4 = StateSpec(names=("x", "x_dot", "theta", "theta_dot"), equilibrium=(0.1, 0.0, 0.0, 0.2),
                  low=(-2.4, -2.0, -0.5, -2.0), high=(2.4, 2.0, 0.5, 2.5), scale=(0.5, 0.6, 2.5, 0.7))


@pytest.mark.parametrize("spec", [SPEC2, SPEC4], ids=["n2", "n4"])
@pytest.mark.parametrize("p", [1, 2, "inf"])
def test_box_fraction_of_a_ball_inside_the_box_matches_monte_carlo(spec, p):
    C = spec.default_C()
    r = 0.9 * spec.r_max(C, p)
    frac, how = spec.ball_box_fraction(r, C, p)
    assert how == "inside"
    mc, se = _mc_fraction(spec, r, C, p)
    assert abs(frac - mc) < 4 * se + 1e-4, (frac, mc, se)


def test_box_fraction_closed_forms_and_a_full_matrix():
    # n = 2, l2: an ellipse of area pi r^2 / (c1 c2) in a 3 x 7 box; l1: a diamond 2 r^2 / (c1 c2); linf: 4 r^2 / ...
    r = 0.5
    for p, area in ((2, math.pi * r * r), (1, 2 * r * r), ("inf", 4 * r * r)):
        assert SPEC2.ball_box_fraction(r, None, p) == (pytest.approx(area / (1.5 * 0.4) / 21.0, rel=1e-12), "inside")
    # a non-diagonal C: the volume scales by 1 / |det C|
    C = np.array([[1.5, 0.3], [-0.2, 0.5]])
    r = 0.9 * SPEC2.r_max(C, 2)
    frac, how = SPEC2.ball_box_fraction(r, C, 2)
    assert how == "inside" and frac == pytest.approx(math.pi * r * r / abs(np.linalg.det(C)) / 21.0, rel=1e-12)
    mc, se = _mc_fraction(SPEC2, r, C, 2)
    assert abs(frac - mc) < 4 * se


def test_a_ball_beyond_the_box_is_partial_or_covers_it():
    spec = get_spec("Pendulum-v1")  # C maps the box to the unit square, x_e its centre
    frac, how = spec.ball_box_fraction(1.2, None, 2)  # past the inscribed circle, short of the corners (sqrt 2)
    mc, se = _mc_fraction(spec, 1.2, spec.default_C(), 2, seed=7)
    assert how == "partial" and abs(frac - mc) < 4 * se + 4 * math.sqrt(0.25 / 200_000)
    assert spec.ball_box_fraction(1.5, None, 2) == (1.0, "covers")
    assert spec.ball_box_fraction(1.0, None, "inf") == (pytest.approx(1.0), "inside")  # the box itself
    assert spec.describe_ball(1.5, p=2).endswith("; covers the box")
    assert get_spec("roa_gym/YinPendulum-v0").replace(low=None, high=None).ball_box_fraction(1.0) == (
        pytest.approx(math.nan, nan_ok=True), "unbounded")


@pytest.mark.parametrize("p", [1, 2, "inf"])
def test_ball_extent_is_the_largest_reach_of_the_ball(p):
    C = np.array([[1.5, 0.3, 0.0, 0.1], [-0.2, 0.5, 0.2, 0.0], [0.0, 0.0, 2.0, 0.4], [0.1, 0.0, -0.3, 0.8]])
    r = 0.3
    ext = SPEC4.ball_extent(r, C, p)
    # sample the ball's boundary ||z||_p = r (and its vertices for l1/linf) and map back: x - x_e = C^-1 z
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200_000, 4))
    if p == 1:
        z = np.concatenate([z, np.eye(4), -np.eye(4)])
        z = z / np.abs(z).sum(axis=1, keepdims=True)
    elif p == 2:
        z = z / np.linalg.norm(z, axis=1, keepdims=True)
    else:
        z = np.concatenate([np.sign(z), np.clip(z, -1, 1)])
    reach = np.abs(r * z @ np.linalg.inv(C).T).max(axis=0)
    assert np.all(reach <= ext * (1 + 1e-9))
    assert np.allclose(reach, ext, rtol=0.02 if p == 2 else 1e-9)
    # a diagonal C: r / C_ii whatever the norm
    assert np.allclose(SPEC4.ball_extent(r, None, p), r / np.array(SPEC4.scale))


def test_describe_ball_reads_in_units():
    spec = get_spec("Pendulum-v1")
    # theta reaches 0.1 pi rad, theta_dot 0.1 x 8 rad/s; the l2 ball (ellipse) is pi 0.01 / 4 of the unit square
    assert spec.describe_ball(0.1, p=2) == ("theta +-0.314 rad, theta_dot +-0.8 rad/s (each alone; l2 ball); 0.79% of "
                                           "the box's volume")
    assert spec.describe_ball(0.1, p="inf").startswith("theta +-0.314 rad, theta_dot +-0.8 rad/s (at once, a box;")
    assert spec.describe_ball(0.1, p=2, compact=True) == "theta 0.314 rad, theta_dot 0.8 rad/s; 0.79% of box"
    assert spec.describe_ball(0.0, p=2) == "x_e only (radius 0)"  # no reach, no 10^-inf of the box
    cubic = get_spec("roa_gym/Cubic-v0")  # unitless: no unit written
    assert cubic.describe_ball(1.0, p=2).startswith("x0 +-1, x1 +-1 (each alone; l2 ball)")


def test_units_of_the_shipped_specs_and_tasks():
    for env_id, spec in registered_specs().items():
        assert spec.units is not None and len(spec.units) == spec.n, env_id
    from roa_gym.tasks import list_tasks, load_task

    for name in list_tasks():
        spec = load_task(name).spec
        assert spec.units is not None and len(spec.units) == spec.n, name
    assert get_spec("CartPole-v1").units == ("m", "m/s", "rad", "rad/s")
    assert load_task("cubic:n=5").spec.units == ("",) * 5
    cp = get_spec("dm_control/cartpole-balance-v0")
    assert [cp.unit(i) for i in range(cp.n)] == ["m", "rad", "m/s", "rad/s"]


def test_units_are_checked_and_round_trip():
    s = spec_from_dict({"names": ["a", "b"], "equilibrium": [0, 0], "units": ["m", ""]})
    assert s.units == ("m", "") and spec_from_dict(spec_to_dict(s)) == s
    with pytest.raises(SpecError, match=r"expected units as a list of 2 strings, one per coordinate \(a, b"):
        spec_from_dict({"names": ["a", "b"], "equilibrium": [0, 0], "units": ["m"]})
    with pytest.raises(SpecError, match="expected units as a list of 2 strings"):
        StateSpec(names=("a", "b"), equilibrium=(0, 0), units="m")
    # no units stated: angles and their rates are derived, the rest unknown
    s = StateSpec(names=("th", "th_dot", "y"), equilibrium=(0, 0, 0), periodic=(0,))
    assert [s.unit(i) for i in range(3)] == ["rad", "rad/s", None]


def test_scorecard_states_the_radius_in_units(repo):
    from roa_gym.scorecard import Scorecard

    card = Scorecard.load(next((repo / "evaluations/scorecards/zoo-pendulum").glob("sac-*.json")))
    md = card.to_markdown()
    est = card.estimates[0]
    assert "In the state's units (reach from x_e along each coordinate; volume of the box covered):" in md
    line = next(ln for ln in md.splitlines() if ln.startswith(f"- l{est.norm_label}, r = {est.radius:.4g}: "))
    assert f"theta +-{est.radius * math.pi:.3g} rad, theta_dot +-{est.radius * 8:.3g} rad/s" in line
    d = json.loads(card.to_json())
    m = d["radius_meanings"][0]
    assert m["extent"]["theta"] == pytest.approx(est.radius * math.pi) and m["units"]["theta_dot"] == "rad/s"
    assert m["box_fraction_how"] == "inside"
    assert Scorecard.from_dict(d).to_dict() == d  # derived, not read back


def test_large_n_is_summarised_and_tiny_fractions_keep_their_power_of_ten():
    from roa_gym.systems.cubic import cubic_spec

    spec = cubic_spec(10_000)  # box [-10, 10]^n: V_2(n) 0.7^n / 20^n underflows a float
    text = spec.describe_ball(0.7, p=2)
    n = 10_000  # log10 of pi^(n/2) / Gamma(n/2 + 1) (0.7 / 20)^n
    log10 = (n / 2 * math.log(math.pi) - math.lgamma(n / 2 + 1) + n * math.log(0.7 / 20)) / math.log(10)
    assert text == f"every coordinate (x0 .. x9999) +-0.7 (each alone; l2 ball); 10^{log10 + 2:.0f}% of the box's " \
                   "volume"
    assert spec.ball_box_fraction(0.7, None, 2) == (0.0, "inside")
