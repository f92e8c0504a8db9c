"""Thin failing arcs under the survival criterion: a fast start overshoots a box face in a narrow window of directions.

The closed loop (any n >= 2, box ``|x_1| <= 1``, ``|x_j| <= h`` for j >= 2, the safe box the same)::

    x' = rho x + beta ||x|| s(x / ||x||) e_1,    s(u) = 1 / (1 + ||u - u0|| / w)

with ``u0`` the unit vector along ``(0.3, 1, 0, ..., 0)``. The cusp ``s`` peaks at ``u0`` (s = 1) and falls off
linearly in the distance to it: at a radius ``(1 + eps) r*`` only the directions within about
``w eps (rho u0_1 + beta) / beta`` of the peak fail (2e-3 rad at eps = 1%, w = 0.05), and a failing start leaves the
box at the first step, while the start's own excursion ``max(|x_1|, |x_j| / h)`` stays inside. The gradient at a
start near the peak is nearly tangent to the sphere (the cusp's slope), so the boundary update's step to the
sphere jumps far past the arc: the mechanism of issue 37 (a Lyapunov-certified neural pendulum controller under
``survival``, over-claimed by 1.3-2.9% on its arc of about 1e-3 rad).

With ``terminate=True`` the box is the episode's termination (a failure) instead of a safe box given to the
criterion: the failing starts are the same (a start inside the ball never leaves the box at step 0), and so is the
truth.

Truth (:func:`thin_arc_truth`, independent of the closed loop's torch code): for ``rho < 1`` and a first-step
excursion at most ``rho + beta < 2`` times the start's, steps 2..T only contract further from where step 1 leaves
the state (checked by :func:`thin_arc_validate`), so x0 = r u fails exactly when ``r E(u) > 1`` with
``E(u) = max(|rho u_1 + beta s(u)|, |u_1|, rho |u_j| / h)``. The maximiser of ``rho u_1 + beta s(u)`` lies in the
plane of e_1 and u0 (s depends on u only through ``u . u0``), so ``r* = 1 / max E`` is a one-dimensional
maximisation: a dense scan of the plane's angle, refined by ternary search to 1e-15.
"""

from __future__ import annotations

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec

#: The peak's direction before normalising (its first two coordinates; the rest 0).
PEAK = (0.3, 1.0)


def _peak(n: int) -> np.ndarray:
    u0 = np.zeros(n)
    u0[:2] = PEAK
    return u0 / np.linalg.norm(u0)


def thin_arc_spec(n: int = 2, h: float = 1.0, horizon: int = 10, *, terminate: bool = False) -> StateSpec:
    """The spec: box ``|x_1| <= 1``, ``|x_j| <= h``; T = ``horizon``; with ``terminate``, leaving the box terminates
    the episode, and termination is failure."""
    return StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.0,) * n,
                     low=(-1.0,) + (-h,) * (n - 1), high=(1.0,) + (h,) * (n - 1), horizon=horizon, delta=1e-2,
                     termination_is_failure=terminate,
                     description=f"thin failing arc: first-step overshoot of the face x_1 = 1 ({n}-D)")


def thin_arc_safe_box(n: int = 2, h: float = 1.0) -> tuple[float, ...]:
    """The safe box's half-widths (the spec's box)."""
    return (1.0,) + (h,) * (n - 1)


def thin_arc_step_numpy(x: np.ndarray, *, rho: float = 0.5, beta: float = 1.5, w: float = 0.05) -> np.ndarray:
    """One step of the map, numpy (B, n)."""
    n = x.shape[1]
    r = np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)
    s = 1.0 / (1.0 + np.linalg.norm(x / r - _peak(n), axis=1, keepdims=True) / w)
    out = rho * x
    out[:, :1] += beta * r * s
    return out


def thin_arc_loop(n: int = 2, *, rho: float = 0.5, beta: float = 1.5, w: float = 0.05, h: float = 1.0,
                  horizon: int = 10, terminate: bool = False, dtype=None) -> TorchClosedLoop:
    """The closed loop as a differentiable torch loop (float64). ``terminate``: the box is the episode's termination
    (``terminated=``, a failure), the way an env ends an episode, instead of a safe box given to the criterion."""
    import torch

    u0 = torch.as_tensor(_peak(n), dtype=dtype or torch.float64)

    def step(x):
        r = torch.linalg.norm(x, dim=1, keepdim=True).clamp_min(1e-300)
        s = 1.0 / (1.0 + torch.linalg.norm(x / r - u0, dim=1, keepdim=True) / w)
        e1 = torch.zeros(n, dtype=x.dtype)
        e1[0] = 1.0
        return rho * x + beta * r * s * e1

    hw = torch.as_tensor(thin_arc_safe_box(n, h), dtype=dtype or torch.float64)
    def left_box(x):
        return (x.abs() > hw).any(dim=1)

    return TorchClosedLoop(step, thin_arc_spec(n, h, horizon, terminate=terminate), dtype=dtype,
                           name=f"thin-arc-{n}d", terminated=left_box if terminate else None)


def _excursion(u: np.ndarray, rho: float, beta: float, w: float, h: float) -> np.ndarray:
    """``E(u)`` per unit radius (see the module): the larger of the first step's and the start's own excursion."""
    s = 1.0 / (1.0 + np.linalg.norm(u - _peak(u.shape[1]), axis=1) / w)
    first = np.abs(rho * u[:, 0] + beta * s)
    rest = np.max(np.abs(u[:, 1:]), axis=1) / h
    return np.maximum.reduce([first, np.abs(u[:, 0]), rest, rho * rest])


def thin_arc_truth(n: int = 2, *, rho: float = 0.5, beta: float = 1.5, w: float = 0.05,
                   h: float = 1.0) -> tuple[float, np.ndarray]:
    """``(r*, u*)``: the true radius and the direction where it fails first (see the module)."""
    u0 = _peak(n)
    e1 = np.eye(n)[0]
    v = u0 - (u0 @ e1) * e1
    v /= np.linalg.norm(v)

    def E(th):
        th = np.atleast_1d(th)
        return _excursion(np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * v, rho, beta, w, h)

    th = np.linspace(-np.pi, np.pi, 2_000_001)
    k = int(np.argmax(E(th)))
    lo, hi = th[k - 1], th[k + 1]
    for _ in range(200):
        a, b = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        if E(a)[0] < E(b)[0]:
            lo = a
        else:
            hi = b
    t = 0.5 * (lo + hi)
    return float(1.0 / E(t)[0]), np.cos(t) * e1 + np.sin(t) * v


def thin_arc_validate(n: int = 2, *, rho: float = 0.5, beta: float = 1.5, w: float = 0.05, h: float = 1.0,
                      horizon: int = 10, samples: int = 200_000, seed: int = 0) -> dict:
    """The truth checked by numpy rollouts of the whole horizon: ``samples`` uniform starts in the ball of radius
    ``0.999 r*`` (none may fail), and the first-failing ray at ``(1 -+ 1e-6) r*`` (holds, then fails)."""
    r_star, u = thin_arc_truth(n, rho=rho, beta=beta, w=w, h=h)
    hw = np.array(thin_arc_safe_box(n, h))

    def fails(x):
        bad = np.any(np.abs(x) > hw, axis=1)
        for _ in range(horizon):
            x = thin_arc_step_numpy(x, rho=rho, beta=beta, w=w)
            bad |= np.any(np.abs(x) > hw, axis=1)
        return bad

    rng = np.random.default_rng(seed)
    g = rng.standard_normal((samples, n))
    x = 0.999 * r_star * g / np.linalg.norm(g, axis=1, keepdims=True) * rng.uniform(size=(samples, 1)) ** (1 / n)
    ray = fails(np.stack([(1 - 1e-6) * r_star * u, (1 + 1e-6) * r_star * u]))
    return {"r_star": r_star, "inside_failures": int(fails(x).sum()), "samples": samples,
            "ray_below_fails": bool(ray[0]), "ray_above_fails": bool(ray[1])}


#: The benchmark's cases: name -> (n, w, h, terminate). 2-D with the thinnest cusp; 4-D and 6-D, where random points
#: cover far less of the sphere; 6-D again with the box as the episode's termination (``survival`` without a safe box).
THIN_ARC_CASES: dict[str, tuple[int, float, float, bool]] = {
    "thin-arc-2d": (2, 0.05, 1.0, False),
    "thin-arc-4d": (4, 0.3, 1.0, False),
    "thin-arc-6d": (6, 0.3, 1.0, False),
    "thin-arc-6d-term": (6, 0.3, 1.0, True),
}

__all__ = ["thin_arc_loop", "thin_arc_spec", "thin_arc_safe_box", "thin_arc_step_numpy", "thin_arc_truth",
           "thin_arc_validate", "THIN_ARC_CASES"]
