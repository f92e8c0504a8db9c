"""attack_radii's steps (roa_gym.attack._Attack): the starts, the per-radius bookkeeping and the results."""

from __future__ import annotations

import numpy as np
import pytest

from roa_gym.attack import _at_radii, _Attack, _Settings, attack_radii


class _Spec:
    n = 2


class _Objective:
    """No rollouts: only what the steps below read (the state size and the rollout counter)."""

    spec = _Spec()
    n_rollouts = 0


def _settings(**kw) -> _Settings:
    base = dict(restarts=2, steps=5, update="boundary", alpha=0.25, patience=3, stall_rtol=1e-6, move_tol=1e-3,
                probes=0, stop_on_failure=True, line_points=0, extend=0, accelerate=False)
    return _Settings(**{**base, **kw})


def _state(radii, **kw):
    return _Attack.start(_Objective(), radii, 2, np.random.default_rng(0), _settings(**kw), None)


def test_the_starts_run_at_every_radius_radius_major():
    V = np.array([[1.0, 0.0], [0.0, 2.0]])
    Z, grp = _at_radii(V, np.array([1.0, 2.0, 4.0]))
    np.testing.assert_array_equal(grp, [0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(Z[2:4], 2 * V)
    np.testing.assert_array_equal(Z[4:], 4 * V)
    Z1, grp1 = _at_radii(V, np.array([3.0]))
    assert Z1 is V and grp1.tolist() == [0, 0]
    st, P, Pg = _state([2.0, 1.0], restarts=3)
    assert P is None and Pg is None
    assert st.radii.tolist() == [1.0, 2.0] and st.Z.shape == (6, 2) and st.grp.tolist() == [0, 0, 0, 1, 1, 1]
    np.testing.assert_allclose(np.linalg.norm(st.Z, axis=1), [1, 1, 1, 2, 2, 2])
    st, P, Pg = _state([1.0, 2.0], probes=5)
    assert st.Z.shape == (0, 2) and P.shape == (10, 2) and Pg.tolist() == [0] * 5 + [1] * 5


def test_a_failing_point_answers_every_radius_whose_ball_holds_it():
    st, _, _ = _state([0.5, 1.0, 1.5, 2.0])
    st.it = 3
    st.mark(np.array([0.0, 1.2]), 7.0, "gradient")
    assert [z is not None for z in st.found_z] == [False, False, True, True]
    assert st.found_it.tolist() == [0, 0, 3, 3] and st.found_src == ["", "", "gradient", "gradient"]
    assert not st.done()
    # settle: the lowest radius with a failing row, and there its highest-loss failing row
    Zr = np.array([[0.9, 0.0], [0.0, 0.4], [0.45, 0.0], [0.0, 0.3]])
    st.settle(Zr, np.array([True, True, True, False]), np.array([9.0, 1.0, 2.0, 5.0]), np.array([1, 0, 0, 0]),
              "probe")
    np.testing.assert_array_equal(st.found_z[0], [0.45, 0.0])  # group 0's failing rows: loss 1 and 2
    assert st.found_src[:2] == ["probe", "probe"] and st.done()


def test_rollouts_are_charged_to_the_radii_of_the_rows_and_reported_per_radius():
    st, _, _ = _state([1.0, 2.0])
    st.objective.n_rollouts = 6
    st.charge(np.array([0, 1, 1]), 0)  # 6 rollouts for one row of radius 0 and two of radius 1
    st.keep_best(np.array([0, 1, 1]), np.array([1.0, 3.0, 2.0]), np.array([[1.0, 0], [0, 2.0], [2.0, 0]]))
    res = st.results()
    assert [r.n_rollouts for r in res] == [2, 4] and [r.found for r in res] == [False, False]
    assert [r.best_loss for r in res] == [1.0, 3.0]
    np.testing.assert_array_equal(res[1].z_best, [0, 2.0])


def test_with_one_radius_the_level_reports_every_rollout_of_the_call():
    st, _, _ = _state([1.0])
    st.objective.n_rollouts = 5
    assert st.results()[0].n_rollouts == 5


def test_an_unknown_update_is_refused_before_anything_runs():
    with pytest.raises(ValueError, match="expected update in"):
        attack_radii(_Objective(), [1.0], 2, np.random.default_rng(0), update="newton")
