"""Autodiff and finite differences agree; finite differences go out as one batched call."""

import re

import numpy as np
import pytest

from roa_gym.gradients import Objective, gradient
from roa_gym.systems import CubicSystem, yin_pendulum_loop


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.parametrize("n", [2, 10, 50])
def test_cubic_autodiff_matches_fd_central(n):
    sys = CubicSystem.random(n, seed=n)
    loop = sys.closed_loop()
    rng = np.random.default_rng(0)
    x0 = rng.standard_normal((3, n))
    x0 *= 0.9 * sys.r_star / np.linalg.norm(x0, axis=1, keepdims=True)
    ga = gradient(loop, x0, mode="autodiff", horizon=100)
    gf = gradient(loop, x0, mode="fd-central", horizon=100, eps=1e-5)
    for a, f in zip(ga, gf):
        assert _rel(a, f) < 1e-3


def test_yin_autodiff_matches_fd_central():
    loop = yin_pendulum_loop()
    x0 = np.array([[0.5, -0.3], [-0.8, 1.0], [0.2, 0.9]])
    ga = gradient(loop, x0, mode="autodiff", horizon=200)
    gf = gradient(loop, x0, mode="fd-central", horizon=200, eps=1e-6)
    for a, f in zip(ga, gf):
        assert _rel(a, f) < 1e-3


def test_fd_forward_close_and_scaled():
    sys = CubicSystem.random(5, seed=1)
    loop = sys.closed_loop()
    x0 = np.full((1, 5), 0.2)
    C = np.diag([1.0, 2.0, 3.0, 4.0, 5.0])
    ga = gradient(loop, x0, mode="autodiff", C=C)
    gf = gradient(loop, x0, mode="fd-forward", C=C, eps=1e-6)
    assert _rel(gf[0], ga[0]) < 1e-3


class CountingLoop:
    """A real closed loop that counts its simulate calls (not a mock: it delegates)."""

    def __init__(self, loop):
        self.inner, self.spec, self.calls, self.sizes = loop, loop.spec, 0, []

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        self.calls += 1
        self.sizes.append(len(x0))
        return self.inner.simulate(x0, horizon, delta=delta, tail_from=tail_from)


@pytest.mark.parametrize("mode,per_point", [("fd-forward", 1 + 6), ("fd-central", 1 + 12)])
def test_finite_differences_are_one_batch(mode, per_point):
    loop = CountingLoop(CubicSystem.random(6, seed=0).closed_loop())
    obj = Objective(loop, np.eye(6), 50, 1e-2, grad=mode)
    ev = obj.evaluate(np.full((4, 6), 0.1))
    assert loop.calls == 1 and loop.sizes == [4 * per_point]
    assert ev.n_rollouts == 4 * per_point == obj.n_rollouts


def test_autodiff_needs_a_torch_loop():
    loop = CountingLoop(CubicSystem.random(2, seed=0).closed_loop())
    with pytest.raises(ValueError, match=re.escape("grad='autodiff' needs a differentiable torch closed loop")):
        Objective(loop, np.eye(2), 10, 1e-2, grad="autodiff")
    with pytest.raises(ValueError, match=re.escape("expected grad in")):
        Objective(loop, np.eye(2), 10, 1e-2, grad="spsa")
