"""Invariant sets of the closed-loop map other than x_e: fixed points and short periodic orbits.

A point with ``g_k(x*) = x*`` (``g_k`` the k-step closed-loop map) never leaves its orbit. If every point
of the orbit is farther than delta from x_e (``||d(x, x_e)||^2 > delta``), the orbit fails the criterion
at *every* horizon T, however long, so ``r_hi <= min_orbit ||C d(x, x_e)||_p``. Such points are what the
bisection misses on swing-up agents: a saturated-torque saddle (Pendulum-v1, theta ~ 0.4) holds still, but
at finite T only a band around its stable manifold fails, and that band is exponentially thin in T.

The search (the user guide, docs/guide.md, "Trust: invariant sets and flags") is batched Levenberg-Marquardt on
``F(z) = C d(g_k(x(z)), x(z)) = 0`` in C-coordinates, ``x(z) = x_e + C^-1 z``:

1. ``starts`` points uniform in the ball ``B(r_max)`` are mapped once (k-step rollouts, value only);
2. the ``newton_starts`` with the lowest residuals (half by ``||F||``, half by ``||F|| / ||z||``, since near a
   stable x_e the residual shrinks with the distance) take up to ``iters`` damped Newton steps, the Jacobian by
   autodiff where the loop is torch (n backward passes), else by forward differences of k-step rollouts,
   kept while a row's step is rejected (its z, so its Jacobian, unchanged: one rollout for the trial point);
3. converged points (``||F|| <= tol``) that fail the criterion, are not an orbit of a smaller period and
   are not a duplicate are classified from the eigenvalues of ``dg_k/dx`` at the point: ``stable``
   (all moduli < 1), ``unstable`` (all > 1), ``saddle`` (some of each), ``non-hyperbolic`` (a modulus
   within 1e-6 of 1).

k-step rollouts cost k steps where the attack's cost T: the search is reported apart, in rollouts of k
steps and in steps (:class:`InvariantSearch`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from roa_gym.attack import sample_ball
from roa_gym.closed_loop import differentiable
from roa_gym.specs import norm, wrap_angle

#: Kinds of invariant set, from the moduli of the eigenvalues of the k-step Jacobian.
KINDS = ("stable", "saddle", "unstable", "non-hyperbolic")


@dataclass(frozen=True)
class InvariantSet:
    """A failing fixed point (``period = 1``) or periodic orbit of the closed-loop map.

    Attributes:
        x: the orbit's point nearest x_e in the estimate's metric (absolute coordinates).
        period: k, the smallest with ``g_k(x) = x``.
        kind: one of :data:`KINDS`.
        moduli: moduli of the eigenvalues of ``dg_k/dx`` at x, descending.
        residual: ``||C d(g_k(x), x)||_2``.
        norm: ``||C d(x, x_e)||_p``, the radius it bounds.
        loss: the smallest ``||d(x_t, x_e)||^2`` along the orbit (> delta: it fails at every T).
        stable_dirs: C-coordinate unit eigenvectors (real parts) with modulus < 1: for a saddle, the
            directions of its stable manifold, along which nearby starts are drawn in.
        fails_at_T: the rollout of x for the estimate's T failed (a saddle computed to 1e-12 may
            still drift off it within T; the exact fixed point fails regardless).
    """

    x: tuple[float, ...]
    period: int
    kind: str
    moduli: tuple[float, ...]
    residual: float
    norm: float
    loss: float
    stable_dirs: tuple[tuple[float, ...], ...] = ()
    fails_at_T: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InvariantSet:
        d = dict(d)
        d["x"] = tuple(float(v) for v in d["x"])
        d["moduli"] = tuple(float(v) for v in d["moduli"])
        d["stable_dirs"] = tuple(tuple(float(v) for v in row) for row in d.get("stable_dirs", ()))
        return cls(**d)

    def describe(self) -> str:
        """``"saddle fixed point at (0.396, 0) (norm 0.396)"``."""
        what = "fixed point" if self.period == 1 else f"period-{self.period} orbit"
        xs = ", ".join(f"{v:.4g}" for v in self.x)
        return f"{self.kind} {what} at ({xs}), norm {self.norm:.4g}, loss {self.loss:.3g}"


@dataclass(frozen=True)
class InvariantSearch:
    """What the search found and what it cost.

    Attributes:
        sets: failing invariant sets inside ``B(r_max)``, nearest first.
        n_rollouts: k-step rollouts spent.
        n_steps: closed-loop steps spent (sum of k over those rollouts).
        jacobian: ``"autodiff"`` or ``"fd"``.
    """

    sets: tuple[InvariantSet, ...]
    n_rollouts: int
    n_steps: int
    jacobian: str


class _Map:
    """``F(z) = C d(g_k(x(z)), x(z))`` and its Jacobian, counting rollouts."""

    def __init__(self, loop: Any, C: np.ndarray, use_autodiff: bool, h: float) -> None:
        self.loop, self.spec = loop, loop.spec
        self.C = np.asarray(C, float)
        self.Cinv = np.linalg.inv(self.C)
        self.autodiff = use_autodiff
        self.h = h
        self.n_rollouts = 0
        self.n_steps = 0

    def x(self, z: np.ndarray) -> np.ndarray:
        return self.spec.xe + z @ self.Cinv.T

    def g(self, z: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``g_k(x)`` (absolute), ``C d(g_k(x), x_e)`` and a validity mask (not diverged, not terminated)."""
        if z.shape[0] == 0:
            return np.zeros_like(z), np.zeros_like(z), np.zeros(0, bool)
        out = self.loop.simulate(self.x(z), k, delta=1.0)
        self.n_rollouts += z.shape[0]
        self.n_steps += z.shape[0] * k
        ok = ~(out.diverged | out.terminated)
        return out.final, self.spec.diff(out.final) @ self.C.T, ok

    def F(self, z: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``C d(g_k(x), x)`` (periodic coordinates wrapped) and the validity mask."""
        gx, _, ok = self.g(z, k)
        d = gx - self.x(z)
        idx = list(self.spec.periodic)
        if idx:
            d[:, idx] = wrap_angle(d[:, idx])
        return d @ self.C.T, ok

    def jac(self, z: np.ndarray, k: int, Fz: np.ndarray) -> np.ndarray:
        """(B, n, n) Jacobians of F at z."""
        B, n = z.shape
        if self.autodiff:
            return self._jac_autodiff(z, k)
        E = self.h * np.eye(n)
        pts = (z[:, None, :] + E[None]).reshape(B * n, n)
        Fp, _ = self.F(pts, k)
        return ((Fp.reshape(B, n, n) - Fz[:, None, :]) / self.h).transpose(0, 2, 1)

    def _jac_autodiff(self, z: np.ndarray, k: int) -> np.ndarray:
        import torch

        loop = self.loop
        dtype = getattr(loop, "dtype", torch.float64)
        zt = torch.as_tensor(z, dtype=dtype).requires_grad_(True)
        x = torch.as_tensor(self.spec.xe, dtype=dtype) + zt @ torch.as_tensor(self.Cinv.T, dtype=dtype)
        y = x
        for _ in range(k):
            y = loop.step(y)
        Ct = torch.as_tensor(self.C.T, dtype=dtype)
        gz = (y - torch.as_tensor(self.spec.xe, dtype=dtype)) @ Ct  # wrapping is locally the identity
        rows = []
        for j in range(z.shape[1]):
            (gj,) = torch.autograd.grad(gz[:, j].sum(), zt, retain_graph=j < z.shape[1] - 1)
            rows.append(gj.detach().cpu().numpy().astype(np.float64))
        self.n_rollouts += z.shape[0]
        self.n_steps += z.shape[0] * k
        J = np.stack(rows, axis=1)  # (B, n, n): d g_z / d z
        J = np.where(np.isfinite(J), J, 0.0)
        return J - np.eye(z.shape[1])[None]


def find_invariant_sets(loop: Any, C: np.ndarray, p: float, r_max: float, delta: float,
                        rng: np.random.Generator, *, periods: tuple[int, ...] = (1, 2), starts: int = 256,
                        newton_starts: int = 32, iters: int = 30, tol: float = 1e-7, h: float = 1e-6,
                        jacobian: str = "auto") -> InvariantSearch:
    """Failing fixed points and periodic orbits (of the given periods) of a closed loop in ``B(r_max)``.

    Args:
        loop: any :class:`~roa_gym.closed_loop.ClosedLoop`; a torch one (with ``step``) gets autodiff
            Jacobians unless ``jacobian="fd"``.
        C, p, r_max: the estimate's metric and cap: starts are drawn uniformly in ``{||z||_p <= r_max}``
            and only sets inside it are reported.
        delta: the failure threshold; sets within delta of x_e do not fail and are not reported.
        rng: the random generator (the estimate's).
        periods: the k to search (1: fixed points).
        starts: points mapped once to choose the Newton starts.
        newton_starts: Newton runs per period.
        iters: Newton iterations at most.
        tol: convergence, ``||F(z)||_2 <= tol`` in C-coordinates.
        h: forward-difference step of the black-box Jacobian, in C-coordinates.
        jacobian: ``"auto"``, ``"autodiff"`` or ``"fd"``.

    Returns:
        :class:`InvariantSearch`, sets sorted by the radius they bound.
    """
    use_ad = {"auto": differentiable(loop) and hasattr(loop, "step"), "autodiff": True,
              "fd": False}[jacobian]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # starts that diverge are dropped
        return _search(loop, C, p, r_max, delta, rng, periods, starts, newton_starts, iters, tol, h, use_ad)


def _search(loop, C, p, r_max, delta, rng, periods, starts, newton_starts, iters, tol, h, use_ad) -> InvariantSearch:
    n = loop.spec.n
    m = _Map(loop, C, use_ad, h)
    found: list[InvariantSet] = []
    seen: list[np.ndarray] = []  # z of every orbit point already reported
    for k in periods:
        Z0 = sample_ball(rng, int(starts), n, p, r_max)
        F0, ok0 = m.F(Z0, k)
        res0 = np.where(ok0, np.linalg.norm(F0, axis=1), np.inf)
        # rank by the residual relative to the distance from x_e: near a stable x_e the residual shrinks
        # with the distance (g_k(x) - x ~ (A - I) x), which would draw every Newton start into x_e
        # (half the starts by each ranking: the absolute one finds saddles that the relative one ranks
        # behind slow regions far out)
        rel = res0 / np.maximum(np.linalg.norm(Z0, axis=1), 1e-12)
        half = int(newton_starts) // 2
        order = list(np.argsort(res0)[: int(newton_starts) - half])
        order += [i for i in np.argsort(rel) if i not in order][:half]
        order = np.asarray(order, dtype=int)
        order = order[np.isfinite(res0[order])]
        z, Fz = Z0[order], F0[order]
        lam = np.full(len(z), 1e-3)
        res = np.linalg.norm(Fz, axis=1)
        active = res > tol
        # the Jacobian of each row at its z, kept while the row stays put: a rejected step leaves z (and so
        # J) as it was and only raises the damping, and is then one rollout (the trial point), not n + 1
        Jz = np.zeros((len(z), n, n))
        fresh = np.zeros(len(z), bool)
        for _ in range(int(iters)):
            if not np.any(active):
                break
            idx = np.flatnonzero(active)
            need = idx[~fresh[idx]]
            if need.size:
                Jz[need] = m.jac(z[need], k, Fz[need])
                fresh[need] = True
            za, Fa, J = z[idx], Fz[idx], Jz[idx]
            JT = J.transpose(0, 2, 1)
            A = JT @ J
            diag = np.einsum("bii->bi", A)
            rhs = -(JT @ Fa[..., None])[..., 0]
            la = lam[active]
            step = np.linalg.solve(A + (la[:, None] * np.maximum(diag, 1e-12))[..., None] * np.eye(n)[None]
                                   + 1e-14 * np.eye(n)[None], rhs[..., None])[..., 0]
            zn = za + step
            Fn, okn = m.F(zn, k)
            rn = np.where(okn, np.linalg.norm(Fn, axis=1), np.inf)
            better = rn < res[active]
            z[idx[better]], Fz[idx[better]], res[idx[better]] = zn[better], Fn[better], rn[better]
            fresh[idx[better]] = False
            lam[idx] = np.where(better, np.maximum(la / 3, 1e-12), np.minimum(la * 4, 1e8))
            # stop rows that converged, left the region of interest, or whose damping blew up
            away = norm(z, p, axis=1) > 1.5 * r_max
            active = (res > tol) & ~away & (lam < 1e8)
        conv = (res <= tol) & (norm(z, p, axis=1) <= r_max)
        for zi in z[conv]:
            s = _classify(m, zi, k, p, delta, seen)
            if s is not None:
                found.append(s)
    found.sort(key=lambda s: s.norm)
    return InvariantSearch(tuple(found), m.n_rollouts, m.n_steps, "autodiff" if use_ad else "fd")


def _classify(m: _Map, z: np.ndarray, k: int, p: float, delta: float, seen: list[np.ndarray]) -> InvariantSet | None:
    """An :class:`InvariantSet` for a converged z, or None (within delta, smaller period, duplicate)."""
    spec = m.spec
    z = spec.diff(m.x(z[None]))[0] @ m.C.T  # periodic coordinates wrapped into (-pi, pi]
    orbit = [z]
    for _ in range(k - 1):
        _, gz, _ = m.g(orbit[-1][None], 1)
        orbit.append(gz[0])
    orbit_z = np.stack(orbit)
    dup_tol = 1e-5 * max(1.0, float(np.linalg.norm(z)))
    # an orbit of a smaller period (x_e included) repeats a point before k steps
    if k > 1 and any(np.linalg.norm(orbit_z[j] - z) <= dup_tol for j in range(1, k)):
        return None
    if any(np.linalg.norm(s - o) <= dup_tol for s in seen for o in orbit_z):
        return None
    xs = m.x(orbit_z)
    losses = spec.loss(xs)
    if not np.all(losses > delta):
        return None
    seen.extend(orbit_z)
    norms = norm(orbit_z, p, axis=1)
    j = int(np.argmin(norms))
    zj = orbit_z[j]
    Fj, _ = m.F(zj[None], k)
    Jg = m.jac(zj[None], k, Fj)[0] + np.eye(spec.n)
    w, V = np.linalg.eig(Jg)
    mod = np.abs(w)
    if np.any(np.abs(mod - 1) <= 1e-6):
        kind = "non-hyperbolic"
    elif np.all(mod < 1):
        kind = "stable"
    elif np.all(mod > 1):
        kind = "unstable"
    else:
        kind = "saddle"
    dirs = []
    for i in np.flatnonzero(mod < 1):
        v = np.real(V[:, i])
        if np.linalg.norm(v) > 0:
            dirs.append(tuple(float(c) for c in v / np.linalg.norm(v)))
    return InvariantSet(x=tuple(float(v) for v in xs[j]), period=int(k), kind=kind,
                        moduli=tuple(float(v) for v in sorted(mod, reverse=True)),
                        residual=float(np.linalg.norm(Fj[0])), norm=float(norms[j]), loss=float(losses.min()),
                        stable_dirs=tuple(dirs))


__all__ = ["InvariantSet", "InvariantSearch", "KINDS", "find_invariant_sets"]
