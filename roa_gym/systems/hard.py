"""Hard 2-D closed loops whose ground truth is known: where a ball-radius attack can go wrong.

Each builder returns a float64 :class:`~roa_gym.closed_loop.TorchClosedLoop` (equilibrium 0, spec with the
given ``horizon`` and ``delta``), and each ``*_truth`` function computes, by its own numpy rollouts, the
true finite-horizon radius: the largest r such that no start with ``||x||_2 < r`` fails, where x0 fails
when ``||x_T||^2 > delta``, when ``x_T`` is not finite, or when ``max |x_T| > divergence_bound`` (the
rule of :func:`roa_gym.closed_loop.score`). C = I throughout.

1. :func:`narrow_cone_loop` (box [-1, 1]^2): in polar coordinates the angle stays constant and::

       rho' = rho * (0.9 + 0.25 * sigmoid((rho - r0) / edge) * exp(-(wrap(theta - theta0) / width)^2))

   Inside ``rho < r0`` every ray contracts; beyond ``r0`` only the narrow cone where the Gaussian exceeds
   0.4 (``|theta - theta0| < width sqrt(ln 2.5)``, about +-width) grows, by up to 1.15 a step. The map
   is monotone in rho and its growth is largest at theta0, so the failing radius is smallest on the ray
   theta0: the truth is a bisection along that ray (close to the repelling radius
   ``r0 + edge logit(0.4)``, which the finite horizon moves by far less than 1e-6).

2. :func:`saddle_manifold_loop` (box [-2, 2]^2): in the coordinates ``u = x + c y^2``, y, explicit Euler::

       u' = u + dt * (-u (1 - u / s)),    y' = y - dt * y,    x = u - c y^2

   Equilibria: the origin (stable) and a saddle at (s, 0). For T -> inf the ROA is ``{u < s}``, bounded
   by the saddle's stable manifold ``x = s - c y^2``, which passes nearer the origin than the saddle:
   ``min ||x|| = sqrt(s/c - 1/(4 c^2))`` when ``2 c s > 1`` (0.866 at s = c = 1, at ``y^2 = s/c - 1/(2c^2)``),
   else s. At finite T the starts just inside the manifold are still near the saddle at T and fail too:
   the truth is a dense polar scan (at most the T -> inf value, :func:`saddle_manifold_limit_radius`).

3. :func:`reversed_vdp_loop` (box [-3, 3]^2): Van der Pol in reversed time, RK4 with step dt::

       x' = -y,    y' = x - mu (1 - x^2) y

   The origin is stable; its ROA is bounded by an unstable limit cycle (outside it, trajectories blow
   up). Truth: dense polar scan at the horizon.

4. :func:`island_loop` (box [-1.5, 1.5]^2): the gradient flow ``x' = -grad V`` by RK4 with step dt, where
   V is the bowl ``|x|^2 / 2`` with a crater at c (a narrow well inside a wider hill)::

       V(x) = |x|^2 / 2 - A exp(-|x - c|^2 / (2 sigma^2)) + B exp(-|x - c|^2 / (2 tau^2))
       -grad V = -x - ((A / sigma^2) exp(-|x - c|^2 / (2 sigma^2)) - (B / tau^2) exp(-|x - c|^2 / (2 tau^2))) (x - c)

   With c = (0.6, 0.3), A = 0.3, sigma = 0.06, B = 0.45, tau = 0.1 the critical points on the line through c
   are: the origin (sink), a saddle at norm 0.6045 (the crater's rim, near side), a second sink at 0.6523
   (the island), a source at 0.7742 (the rim, far side) and a saddle at 0.8887 (behind the crater). The
   island's basin is the inside of the rim, bounded (about 0.17 across): the ROA of the origin is
   everything else, not star-shaped (rays through the island re-enter the ROA behind it). A well alone
   (B = 0) is not enough: its basin is then a shadow that reaches out to the box (the saddle's stable
   manifold has no source to end at), and the ROA is star-shaped again. Truth: dense polar scan.

The scans (:func:`polar_scan_radius`) roll out many rays at coarse radii, refine each ray that fails to a
resolution of 1e-4 after its first coarse failure, bisect the nearest one further, and return the smallest
first-failure radius; rays that never fail within the scanned range (the box's inscribed ball) do not count,
and when none fails the truth is the scan's end (the whole box).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec


def _spec(box: float, horizon: int, delta: float, divergence_bound: float, description: str) -> StateSpec:
    return StateSpec(names=("x", "y"), equilibrium=(0.0, 0.0), low=(-box, -box), high=(box, box),
                     horizon=horizon, delta=delta, divergence_bound=divergence_bound, description=description)


def fails_numpy(step: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, horizon: int, delta: float,
                divergence_bound: float, *, settled: Callable[[np.ndarray], np.ndarray] | None = None,
                every: int = 10) -> np.ndarray:
    """The failure flag of each start of a (B, 2) batch after ``horizon`` steps of the numpy map ``step``.

    ``settled(x) -> bool (B,)``, optional: states known to pass at any later step (a set the map keeps, inside the
    delta ball), checked every ``every`` steps; their rows stop being stepped and count as passing. It changes the
    cost, not the answer, where that holds (a NaN row is never settled: ``settled`` sees it as it is).
    """
    x = np.asarray(x0, dtype=np.float64)
    out, live = np.zeros(len(x), dtype=bool), np.arange(len(x))
    with np.errstate(all="ignore"):
        for t in range(int(horizon)):
            if settled is not None and t % every == 0:
                keep = ~np.asarray(settled(x), dtype=bool)
                x, live = x[keep], live[keep]
            x = step(x)
        finite = np.all(np.isfinite(x), axis=1)
        xs = np.where(finite[:, None], x, 0.0)
        out[live] = ~finite | (np.max(np.abs(xs), axis=1) > divergence_bound) | (np.sum(xs * xs, axis=1) > delta)
    return out


def _unit_dirs(n_rays: int, p: float) -> np.ndarray:
    """n_rays directions of unit p-norm (p = 2: the circle; p = inf: the square), (n_rays, 2)."""
    ang = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    if p == math.inf:
        u = u / np.max(np.abs(u), axis=1, keepdims=True)
    return u


def polar_scan_radius(fails: Callable[[np.ndarray], np.ndarray], r_max: float, *, n_rays: int = 2000,
                      h: float = 0.01, tol: float = 1e-4, p: float = 2, chunk: int = 200_000,
                      details: bool = False):
    """Inscribed radius of the failing set of a 2-D map, by a dense scan along rays.

    Args:
        fails: ``fails(x0) -> bool (B,)`` for a (B, 2) batch.
        r_max: the scan ends here (radii h, 2h, ..., r_max).
        n_rays: rays (directions uniform in angle; for p = inf normalised onto the unit square).
        h: coarse radius step.
        tol: resolution of the refinement after each ray's first coarse failure (h / tol points).
        p: 2 or inf, the norm of the radius.
        details: also return ``(radius, direction of the nearest failing ray, number of failing rays)``.

    Returns:
        The smallest first-failure radius over the rays that fail (``r_max`` when none does).
    """

    def run(x):
        return np.concatenate([fails(x[i:i + chunk]) for i in range(0, len(x), chunk)]) if len(x) else np.zeros(0, bool)

    u = _unit_dirs(n_rays, p)
    radii = np.arange(1, int(math.floor(r_max / h + 1e-9)) + 1) * h
    if radii.size == 0 or radii[-1] < r_max - 1e-12:
        radii = np.append(radii, r_max)
    f = run((radii[:, None, None] * u[None]).reshape(-1, 2)).reshape(len(radii), len(u))
    hit = f.any(axis=0)
    if not hit.any():
        return (float(r_max), None, 0) if details else float(r_max)
    u, f = u[hit], f[:, hit]
    k = np.argmax(f, axis=0)
    first = radii[k]
    prev = np.where(k > 0, radii[np.maximum(k - 1, 0)], 0.0)
    m = int(round(h / tol))
    frac = np.arange(1, m + 1) / m
    rr = prev[None, :] + (first - prev)[None, :] * frac[:, None]  # (m, rays), ending at `first`
    ff = run((rr[:, :, None] * u[None]).reshape(-1, 2)).reshape(rr.shape)
    j = np.argmax(ff, axis=0)  # ff[-1] is the coarse failure itself, so every column has one
    refined = rr[j, np.arange(rr.shape[1])]
    below = np.where(j > 0, rr[np.maximum(j - 1, 0), np.arange(rr.shape[1])], prev)
    best = int(np.argmin(refined))
    lo, hi, d = float(below[best]), float(refined[best]), u[best]
    for _ in range(40):  # bisect the nearest ray's crossing further (lo passes, hi fails)
        mid = 0.5 * (lo + hi)
        if run(mid * d[None])[0]:
            hi = mid
        else:
            lo = mid
    r = min(hi, float(refined.min()))
    return (r, d.copy(), int(hit.sum())) if details else r


# ---- 1. narrow cone -------------------------------------------------------------------------------------
def _sigmoid_np(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def narrow_cone_step_numpy(x: np.ndarray, *, width: float = 0.02, r0: float = 0.5, theta0: float = 0.7,
                           edge: float = 0.01) -> np.ndarray:
    """One step of the narrow-cone map for a (B, 2) numpy batch."""
    rho = np.sqrt(np.sum(x * x, axis=1))
    th = np.arctan2(x[:, 1], x[:, 0]) - theta0
    dth = np.arctan2(np.sin(th), np.cos(th))  # wrap(theta - theta0)
    fac = 0.9 + 0.25 * _sigmoid_np((rho - r0) / edge) * np.exp(-((dth / width) ** 2))
    return x * fac[:, None]


def narrow_cone_loop(width: float = 0.02, r0: float = 0.5, theta0: float = 0.7, *, edge: float = 0.01,
                     horizon: int = 60, delta: float = 0.01, divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The narrow-cone loop (module docstring, system 1); box [-1, 1]^2."""
    import torch

    c0, s0 = math.cos(theta0), math.sin(theta0)

    def step(x):
        a = x[:, 0] * c0 + x[:, 1] * s0  # x rotated by -theta0: its angle is wrap(theta - theta0)
        b = -x[:, 0] * s0 + x[:, 1] * c0
        r2 = a * a + b * b
        nz = r2 > 0
        a_safe = torch.where(nz, a, torch.ones_like(a))  # the origin maps to itself: keep its gradient finite
        rho = torch.sqrt(torch.where(nz, r2, torch.ones_like(r2))) * nz
        dth = torch.atan2(b, a_safe)
        fac = 0.9 + 0.25 * torch.sigmoid((rho - r0) / edge) * torch.exp(-((dth / width) ** 2))
        return x * fac[:, None]

    spec = _spec(1.0, horizon, delta, divergence_bound,
                 f"narrow cone: rho' = rho (0.9 + 0.25 sigmoid((rho - {r0:g})/{edge:g}) "
                 f"exp(-((theta - {theta0:g})/{width:g})^2))")
    return TorchClosedLoop(step, spec, name="narrow-cone")


def narrow_cone_truth(width: float = 0.02, r0: float = 0.5, theta0: float = 0.7, *, edge: float = 0.01,
                      horizon: int = 60, delta: float = 0.01, divergence_bound: float = 1e3) -> float:
    """True radius of :func:`narrow_cone_loop`: bisection (to 1e-12) on the ray theta0, where growth is largest.

    The radius map is monotone in rho and increasing in the Gaussian factor, so every other ray fails
    (if at all) at a larger radius, and along theta0 the failing set is ``[rho_b, inf)``. Returns 1.0 (the
    box) when the ray theta0 does not fail inside it.
    """
    d = np.array([math.cos(theta0), math.sin(theta0)])

    def fails(rho):
        return bool(fails_numpy(lambda x: narrow_cone_step_numpy(x, width=width, r0=r0, theta0=theta0, edge=edge),
                                rho * d[None], horizon, delta, divergence_bound)[0])

    lo, hi = 0.0, 1.0
    if not fails(hi):
        return 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fails(mid) else (mid, hi)
    return hi


# ---- 2. saddle with a curved stable manifold ----------------------------------------------------------
def saddle_manifold_step_numpy(x: np.ndarray, *, s: float = 1.0, c: float = 1.0, dt: float = 0.05) -> np.ndarray:
    """One step of the saddle-manifold map for a (B, 2) numpy batch."""
    y = x[:, 1]
    u = x[:, 0] + c * y * y
    u2 = u + dt * (-u * (1.0 - u / s))
    y2 = y - dt * y
    return np.stack([u2 - c * y2 * y2, y2], 1)


def saddle_manifold_loop(s: float = 1.0, c: float = 1.0, dt: float = 0.05, *, horizon: int = 200,
                         delta: float = 0.01, divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The saddle-manifold loop (module docstring, system 2); box [-2, 2]^2."""
    import torch

    def step(x):
        y = x[:, 1]
        u = x[:, 0] + c * y * y
        u2 = u + dt * (-u * (1.0 - u / s))
        y2 = y - dt * y
        return torch.stack([u2 - c * y2 * y2, y2], 1)

    spec = _spec(2.0, horizon, delta, divergence_bound,
                 f"saddle manifold: u = x + {c:g} y^2, u' = u - dt u (1 - u/{s:g}), y' = (1 - dt) y, dt={dt:g}")
    return TorchClosedLoop(step, spec, name="saddle-manifold")


def saddle_manifold_limit_radius(s: float = 1.0, c: float = 1.0) -> float:
    """Distance from the origin to the stable manifold ``x = s - c y^2`` (the T -> inf radius)."""
    return math.sqrt(s / c - 1.0 / (4 * c * c)) if 2 * c * s > 1 else float(s)


def saddle_manifold_truth(s: float = 1.0, c: float = 1.0, dt: float = 0.05, *, horizon: int = 200,
                          delta: float = 0.01, divergence_bound: float = 1e3, **scan) -> float:
    """True finite-T radius of :func:`saddle_manifold_loop` by a dense polar scan of the box's inscribed ball."""
    return polar_scan_radius(
        lambda x: fails_numpy(lambda z: saddle_manifold_step_numpy(z, s=s, c=c, dt=dt), x, horizon, delta,
                              divergence_bound), 2.0, **scan)


# ---- 3. reversed Van der Pol ---------------------------------------------------------------------------
def _rk4(f, x, h):
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def reversed_vdp_step_numpy(x: np.ndarray, *, mu: float = 1.0, dt: float = 0.05) -> np.ndarray:
    """One RK4 step of the reversed Van der Pol oscillator for a (B, 2) numpy batch."""

    def f(z):
        return np.stack([-z[:, 1], z[:, 0] - mu * (1.0 - z[:, 0] ** 2) * z[:, 1]], 1)

    return _rk4(f, x, dt)


def reversed_vdp_loop(mu: float = 1.0, dt: float = 0.05, *, horizon: int = 200, delta: float = 0.01,
                      divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The reversed Van der Pol loop (module docstring, system 3); box [-3, 3]^2."""
    import torch

    def f(z):
        return torch.stack([-z[:, 1], z[:, 0] - mu * (1.0 - z[:, 0] ** 2) * z[:, 1]], 1)

    spec = _spec(3.0, horizon, delta, divergence_bound,
                 f"reversed Van der Pol: x' = -y, y' = x - {mu:g} (1 - x^2) y, RK4 dt={dt:g}")
    return TorchClosedLoop(lambda x: _rk4(f, x, dt), spec, name="reversed-vdp")


def reversed_vdp_truth(mu: float = 1.0, dt: float = 0.05, *, horizon: int = 200, delta: float = 0.01,
                       divergence_bound: float = 1e3, **scan) -> float:
    """True finite-T radius of :func:`reversed_vdp_loop` by a dense polar scan of the box's inscribed ball."""
    return polar_scan_radius(
        lambda x: fails_numpy(lambda z: reversed_vdp_step_numpy(z, mu=mu, dt=dt), x, horizon, delta,
                              divergence_bound), 3.0, **scan)


# ---- 4. island: a second basin --------------------------------------------------------------------------
ISLAND_CENTER = (0.6, 0.3)


def _island_rate(q, A, sigma, B, tau, exp):
    """The factor k(|x - c|^2) of ``-grad V = -x - k (x - c)``."""
    return (A / sigma**2) * exp(-q / (2 * sigma**2)) - (B / tau**2) * exp(-q / (2 * tau**2))


def island_step_numpy(x: np.ndarray, *, A: float = 0.3, sigma: float = 0.06, B: float = 0.45, tau: float = 0.1,
                      center: tuple[float, float] = ISLAND_CENTER, dt: float = 0.05) -> np.ndarray:
    """One RK4 step of the island gradient flow for a (B, 2) numpy batch."""
    cc = np.asarray(center, dtype=np.float64)

    def f(z):
        d = z - cc
        return -z - _island_rate(np.sum(d * d, axis=1), A, sigma, B, tau, np.exp)[:, None] * d

    return _rk4(f, x, dt)


def island_loop(A: float = 0.3, sigma: float = 0.06, B: float = 0.45, tau: float = 0.1,
                center: tuple[float, float] = ISLAND_CENTER, dt: float = 0.05, *, horizon: int = 200,
                delta: float = 0.01, divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The island loop (module docstring, system 4); box [-1.5, 1.5]^2."""
    import torch

    cc = torch.as_tensor(np.asarray(center, dtype=np.float64))

    def f(z):
        d = z - cc.to(z.dtype)
        return -z - _island_rate((d * d).sum(dim=1), A, sigma, B, tau, torch.exp)[:, None] * d

    spec = _spec(1.5, horizon, delta, divergence_bound,
                 f"island: x' = -grad(|x|^2/2 - {A:g} exp(-|x - c|^2 / (2 {sigma:g}^2)) "
                 f"+ {B:g} exp(-|x - c|^2 / (2 {tau:g}^2))), c={tuple(center)}, RK4 dt={dt:g}")
    return TorchClosedLoop(lambda x: _rk4(f, x, dt), spec, name="island")


def island_truth(A: float = 0.3, sigma: float = 0.06, B: float = 0.45, tau: float = 0.1,
                 center: tuple[float, float] = ISLAND_CENTER, dt: float = 0.05, *, horizon: int = 200,
                 delta: float = 0.01, divergence_bound: float = 1e3, **scan) -> float:
    """True finite-T radius of :func:`island_loop` by a dense polar scan of the box's inscribed ball."""
    return polar_scan_radius(
        lambda x: fails_numpy(lambda z: island_step_numpy(z, A=A, sigma=sigma, B=B, tau=tau, center=center, dt=dt),
                              x, horizon, delta, divergence_bound), 1.5, **scan)


__all__ = [
    "narrow_cone_loop", "narrow_cone_truth", "narrow_cone_step_numpy",
    "saddle_manifold_loop", "saddle_manifold_truth", "saddle_manifold_limit_radius", "saddle_manifold_step_numpy",
    "reversed_vdp_loop", "reversed_vdp_truth", "reversed_vdp_step_numpy",
    "island_loop", "island_truth", "island_step_numpy",
    "fails_numpy", "polar_scan_radius",
]
