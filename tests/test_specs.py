"""StateSpec: wrapping, distances, r_max and validation."""

import math
import re

import numpy as np
import pytest

from roa_gym.errors import SpecError
from roa_gym.specs import StateSpec, get_spec, parse_norm, spec_from_dict, spec_to_dict, wrap_angle


def pend():
    return StateSpec(names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,),
                     low=(-math.pi, -8.0), high=(math.pi, 8.0))


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    assert wrap_angle(np.array([-math.pi]))[0] == math.pi


def test_distance_wraps_periodic_only():
    s = pend()
    d = s.diff(np.array([[2 * math.pi + 0.1, 2 * math.pi + 0.1]]))
    np.testing.assert_allclose(d, [[0.1, 2 * math.pi + 0.1]], atol=1e-12)
    np.testing.assert_allclose(s.loss(np.array([[-2 * math.pi, 0.0]])), [0.0], atol=1e-20)


@pytest.mark.parametrize("p", [1, 2, math.inf])
def test_r_max_is_largest_ball_in_box(p):
    s = pend()
    C = np.array([[2.0, 0.5], [0.1, 1.0]])
    r = s.r_max(C, p)
    # points on the sphere of radius r stay inside the box; a slightly larger sphere leaves it
    from roa_gym.attack import sample_sphere
    rng = np.random.default_rng(0)
    z = sample_sphere(rng, 20000, 2, p, 1.0)
    x = z @ np.linalg.inv(C).T
    reach = np.max(np.abs(x) / np.array([math.pi, 8.0]), axis=0)
    assert np.all(reach * r <= 1 + 1e-9)
    assert reach.max() * r > 0.97  # tight along the binding coordinate


def test_default_scale_makes_box_unit():
    s = get_spec("Pendulum-v1")
    for p in (1, 2, "inf"):
        assert s.r_max(p=p) == pytest.approx(1.0)


def test_parse_norm():
    assert parse_norm("inf") == math.inf and parse_norm("l2") == 2 and parse_norm(1) == 1
    with pytest.raises(ValueError, match=re.escape("expected norm p in {1, 2, inf}, actual value: 3")):
        parse_norm(3)


def test_validation_messages():
    s = pend()
    msg = "expected a state of length 2 (theta, theta_dot), actual shape: (3,)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        s.validate_state([0, 0, 0])
    with pytest.raises(ValueError, match=re.escape("expected a finite initial state")):
        s.validate_state([0, float("nan")])
    with pytest.raises(SpecError, match=re.escape("expected equilibrium of length 2")):
        StateSpec(names=("a", "b"), equilibrium=(0.0,))
    with pytest.raises(ValueError, match=re.escape("expected C of shape (2, 2) or a diagonal of length 2")):
        s.check_C(np.eye(3))
    with pytest.raises(ValueError, match=re.escape("expected an invertible C")):
        s.check_C(np.array([[1.0, 2.0], [2.0, 4.0]]))
    with pytest.raises(ValueError, match=re.escape("expected delta > 0 (a finite number), actual value: 0")):
        StateSpec(names=("a",), equilibrium=(0.0,), delta=0)
    with pytest.raises(ValueError, match=re.escape("expected horizon T >= 1 (an integer), actual value: 0")):
        StateSpec(names=("a",), equilibrium=(0.0,), horizon=0)


def test_spec_dict_round_trip_and_unknown_keys():
    s = get_spec("CartPole-v1")
    assert spec_from_dict(spec_to_dict(s)) == s
    with pytest.raises(SpecError, match=re.escape("unknown spec keys ['horizn']")):
        spec_from_dict({"horizn": 3}, base=s)


@pytest.mark.parametrize(("extra", "message"), [
    ({"horizon": 7.9}, "expected horizon T >= 1 (an integer), actual value: 7.9"),  # was T = 7
    ({"horizon": True}, "expected horizon T >= 1 (an integer), actual value: True"),  # was 1
    ({"horizon": 1e9}, "expected horizon T <= 100000 (a cost guard"),
    ({"delta": True}, "expected delta > 0 (a finite number), actual value: True"),  # was 1.0
    ({"periodic": [0.7]}, "expected periodic indices in [0, 2) (integers), actual value: [0.7]"),  # was [0]
    ({"periodic": "0"}, "expected periodic as a list of coordinate indices"),
    ({"names": "ab"}, "expected names as a list of strings, one per coordinate, actual value: 'ab'"),  # was a, b
    ({"tail_from": 2.5}, "expected tail_from >= 1 (an integer)"),
    ({"termination_is_failure": "yes"}, "expected termination_is_failure true or false"),
    ({"low": [-1e308, -1.0], "high": [1e308, 1.0]}, "expected a box whose width high - low is a finite number"),
    ({"low": "-1,-1"}, "expected [spec] low as a list of numbers"),
    ({"high": [True, 1]}, "expected [spec] high as a list of numbers"),
])
def test_spec_values_are_not_coerced(extra, message):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the 1e308 box leaked a numpy overflow warning
        with pytest.raises(SpecError, match=re.escape(message)):
            spec_from_dict({"names": ["a", "b"], "equilibrium": [0.0, 0.0], **extra})


def test_integral_floats_and_unbounded_boxes_still_read():
    s = spec_from_dict({"names": ["a", "b"], "equilibrium": [0.0, 0.0], "horizon": 7.0, "periodic": [0],
                        "low": ["-inf", -1e300], "high": ["inf", 1e300]})
    assert s.horizon == 7 and isinstance(s.horizon, int) and s.periodic == (0,)
    assert s.ball_box_fraction(1.0)[1] == "unbounded"
