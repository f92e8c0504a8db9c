"""Inner problem: maximise the loss over the ball ``||z||_p <= r`` (C-coordinates).

Pure functions on arrays (shape contract: z and g are (B, n), one row per restart), plus
:func:`attack_level`, which runs the restarts as one batch and stops at the first failure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from roa_gym.specs import norm, parse_norm

UPDATES = ("boundary", "pgd")


# ---- sampling ---------------------------------------------------------------------------------
def sample_sphere(rng: np.random.Generator, k: int, n: int, p: float, r: float = 1.0) -> np.ndarray:
    """k points uniform on the p-sphere of radius r in R^n, (k, n)."""
    p = parse_norm(p)
    if p == 2:
        g = rng.standard_normal((k, n))
        return r * g / np.linalg.norm(g, axis=1, keepdims=True)
    if p == 1:
        e = rng.exponential(size=(k, n))
        s = rng.choice([-1.0, 1.0], size=(k, n))
        return r * s * e / e.sum(axis=1, keepdims=True)
    z = rng.uniform(-r, r, size=(k, n))
    face = rng.integers(0, n, size=k)
    z[np.arange(k), face] = r * rng.choice([-1.0, 1.0], size=k)
    return z


def sample_ball(rng: np.random.Generator, k: int, n: int, p: float, r: float = 1.0) -> np.ndarray:
    """k points uniform inside the p-ball of radius r in R^n, (k, n)."""
    p = parse_norm(p)
    if p == math.inf:
        return rng.uniform(-r, r, size=(k, n))
    if p == 1:
        e = rng.exponential(size=(k, n + 1))
        s = rng.choice([-1.0, 1.0], size=(k, n))
        return r * s * e[:, :n] / e.sum(axis=1, keepdims=True)
    u = rng.uniform(size=(k, 1)) ** (1.0 / n)
    return sample_sphere(rng, k, n, 2, r) * u


# ---- projections ------------------------------------------------------------------------------
def project_l1(v: np.ndarray, r: float) -> np.ndarray:
    """Euclidean projection of each row of v onto the l1 ball of radius r (Duchi et al. 2008)."""
    v = np.atleast_2d(np.asarray(v, dtype=np.float64))
    a = np.abs(v)
    inside = a.sum(axis=1) <= r
    u = -np.sort(-a, axis=1)
    css = np.cumsum(u, axis=1)
    j = np.arange(1, v.shape[1] + 1)
    cond = u - (css - r) / j > 0
    rho = v.shape[1] - 1 - np.argmax(cond[:, ::-1], axis=1)  # last index where cond holds
    theta = (css[np.arange(v.shape[0]), rho] - r) / (rho + 1)
    w = np.sign(v) * np.maximum(a - theta[:, None], 0.0)
    return np.where(inside[:, None], v, w)


def project_l2(v: np.ndarray, r: float) -> np.ndarray:
    """Projection of each row onto the l2 ball of radius r (scaling)."""
    v = np.atleast_2d(np.asarray(v, dtype=np.float64))
    nv = np.linalg.norm(v, axis=1, keepdims=True)
    return v * np.minimum(1.0, r / np.maximum(nv, 1e-300))


def project_linf(v: np.ndarray, r: float) -> np.ndarray:
    """Projection of each row onto the linf ball of radius r (clipping)."""
    return np.clip(np.atleast_2d(np.asarray(v, dtype=np.float64)), -r, r)


def project(v: np.ndarray, r: float, p: float) -> np.ndarray:
    """Projection onto the p-ball of radius r, p in {1, 2, inf}."""
    p = parse_norm(p)
    return {1: project_l1, 2: project_l2, math.inf: project_linf}[p](v, r)


def to_sphere(z: np.ndarray, r: float, p: float) -> np.ndarray:
    """Radially rescale rows of z onto the p-sphere of radius r (zero rows are left at zero)."""
    nz = norm(z, parse_norm(p), axis=1)[:, None]
    return np.where(nz > 0, z * (r / np.maximum(nz, 1e-300)), z)


# ---- updates ----------------------------------------------------------------------------------
def boundary_update(g: np.ndarray, r: float, p: float) -> np.ndarray:
    """The maximiser of the linearised loss ``<g, z>`` over ``||z||_p <= r`` (C-coordinates).

    - p = 2: ``r g / ||g||_2``;
    - p = 1: magnitude r on the coordinate where ``|g|`` is largest, with its sign;
    - p = inf: ``r sign(g)``.

    A zero gradient row leaves no preferred direction; it is returned as zero (the caller keeps
    the previous point).
    """
    p = parse_norm(p)
    g = np.atleast_2d(np.asarray(g, dtype=np.float64))
    if p == 2:
        ng = np.linalg.norm(g, axis=1, keepdims=True)
        return np.where(ng > 0, r * g / np.maximum(ng, 1e-300), 0.0)
    if p == math.inf:
        return r * np.sign(g)
    z = np.zeros_like(g)
    j = np.argmax(np.abs(g), axis=1)
    rows = np.arange(g.shape[0])
    z[rows, j] = r * np.sign(g[rows, j])
    return z


def pgd_update(z: np.ndarray, g: np.ndarray, r: float, p: float, alpha: float) -> np.ndarray:
    """Projected gradient ascent ``Proj_B(r)(z + alpha r g / ||g||_2)``.

    The step is normalised (its length is ``alpha r``): the raw gradient of ``L_T`` spans orders of
    magnitude across T and r, so an unnormalised alpha would need retuning per problem.
    """
    ng = np.linalg.norm(g, axis=1, keepdims=True)
    step = np.where(ng > 0, g / np.maximum(ng, 1e-300), 0.0)
    return project(z + alpha * r * step, r, p)


# ---- one radius level -------------------------------------------------------------------------
@dataclass(frozen=True)
class LevelResult:
    """Outcome of the attack at one radius.

    Attributes:
        r: the radius.
        found: a failing point was found in the ball.
        z_fail: the failing point (C-coordinates), or None.
        fail_loss: its loss.
        z_best: the highest-loss point seen (C-coordinates).
        best_loss: its loss.
        n_rollouts: rollouts spent at this level.
        iterations: gradient steps taken.
        losses: per-iteration best loss (the convergence curve).
        grad_max: the largest ``||g||_2`` of any start at any iteration (C-coordinates); ``grad_max * r``
            is the first-order loss change the attack could see across the ball (0 when no gradient
            was taken).
        source: where the failing point came from: ``"probe"`` (the random probes) or ``"gradient"``
            (the starts and their gradient steps, finite-difference perturbations included); ``""``
            when nothing failed.
    """

    r: float
    found: bool
    z_fail: np.ndarray | None
    fail_loss: float
    z_best: np.ndarray
    best_loss: float
    n_rollouts: int
    iterations: int
    losses: tuple[float, ...]
    grad_max: float = 0.0
    source: str = ""


def attack_level(objective, r: float, p: float, rng: np.random.Generator, *, restarts: int = 4,
                 steps: int = 20, update: str = "boundary", alpha: float = 0.25,
                 warm_starts: list[np.ndarray] | None = None, patience: int = 3,
                 stall_rtol: float = 1e-6, move_tol: float = 1e-3, probes: int = 0,
                 stop_on_failure: bool = True, line_points: int = 0, extend: int = 0) -> LevelResult:
    """Search ``{||z||_p <= r}`` for a failing initial state.

    All starts (warm starts first, then ``restarts`` uniform on the sphere) run as one batch:
    each iteration is one :meth:`~roa_gym.gradients.Objective.evaluate` call. The attack stops as
    soon as any start (or, for finite differences, any probe inside the ball) fails, or when every
    start has stalled for ``patience`` iterations: its best loss grew by less than ``stall_rtol``
    (relative), or the update moved it by less than ``move_tol * r`` (a fixed point).

    With ``probes > 0``, that many random points (half uniform on the sphere, half uniform inside
    the ball: a (T, delta) ROA need not be star-shaped, so failures can hide inside) are rolled out
    first in one value-only batch; a failing probe ends the level, and otherwise the ``restarts``
    highest-loss probes replace the plain random starts.
    """
    if update not in UPDATES:
        raise ValueError(f"expected update in {UPDATES}, actual value: {update!r}")
    p = parse_norm(p)
    n = objective.spec.n
    start_rollouts = objective.n_rollouts
    starts = [to_sphere(np.atleast_2d(w), r, p) for w in (warm_starts or []) if w is not None
              and np.any(w != 0)]
    warm = bool(starts)  # usable warm starts (zero rows carry no direction and are dropped)
    if probes > 0:
        k_s = (probes + 1) // 2
        P = np.concatenate([sample_sphere(rng, k_s, n, p, r), sample_ball(rng, probes - k_s, n, p, r)])
        objective.phase = "probe"
        pout = objective.value(P)
        objective.phase = "gradient"
        if np.any(pout.failed) and stop_on_failure:
            k = int(np.argmax(np.where(pout.failed, pout.loss, -np.inf)))
            return LevelResult(r, True, P[k].copy(), float(pout.loss[k]), P[k].copy(), float(pout.loss[k]),
                               objective.n_rollouts - start_rollouts, 0, (float(pout.loss.max()),), 0.0, "probe")
        if restarts > 0:
            starts.append(P[np.argsort(-pout.loss)[:restarts]])
    elif restarts > 0:
        starts.append(sample_sphere(rng, restarts, n, p, r))
    if not starts:
        starts.append(sample_sphere(rng, 1, n, p, r))
    objective.phase = "gradient"
    Z = _distinct_rows(np.concatenate(starts, axis=0), move_tol * r)
    best = np.full(Z.shape[0], -np.inf)
    best_z = Z.copy()
    stall = np.zeros(Z.shape[0], dtype=int)
    moved_little = np.zeros(Z.shape[0], dtype=bool)
    line_done = np.zeros(Z.shape[0], dtype=bool)
    curve: list[float] = []
    it = 0
    autodiff = getattr(objective, "grad_mode", "") == "autodiff"
    # fd-forward: a row whose loss fell after a gradient step (its forward differences were biased by the
    # loss's curvature, as next to a failure boundary) is differenced centrally from then on
    escalate = getattr(objective, "grad_mode", "") == "fd-forward"
    extrapolate = escalate and n >= 8
    central = np.zeros(Z.shape[0], dtype=bool)
    last = np.full(Z.shape[0], np.nan)
    grad_max = 0.0

    def found(fail_z: np.ndarray, fail_l: float) -> LevelResult:
        return LevelResult(r, True, fail_z, fail_l, fail_z, float(max(best.max(), fail_l)),
                           objective.n_rollouts - start_rollouts, it, tuple(curve), grad_max, "gradient")

    active = np.ones(Z.shape[0], dtype=bool)
    limit = steps
    while True:
        if it == limit and extend > (limit - steps) // max(steps, 1) and _accelerating(curve):
            limit += steps  # out of steps while the loss still accelerates: this level may yet fail
        need_grad = it < limit
        # only the starts still climbing are rolled out: a start stalled for ``patience`` iterations
        # is done (it sits at a local maximum of the loss on the sphere) and costs nothing more
        rows = np.flatnonzero(active)
        Za = Z[rows]
        # autodiff: value and gradient in one pass, except that warm starts (a previous
        # counterexample, most often still failing) are first rolled out value-only: a failing level
        # then costs one forward pass, not a forward and a backward
        fused = autodiff and not (it == 0 and warm)
        ev = objective.evaluate(Za) if need_grad and fused else None
        out = ev.outcome if ev is not None else objective.value(Za)
        loss = out.loss
        if escalate:
            central[rows[loss < last[rows]]] = True
            last[rows] = loss
        improved = (loss > best[rows] * (1 + stall_rtol) + 1e-300) & ~moved_little[rows]
        stall[rows] = np.where(improved, 0, stall[rows] + 1)
        up = loss > best[rows]
        best_z[rows[up]] = Za[up]
        best[rows] = np.maximum(best[rows], loss)
        curve.append(float(best.max()))
        fail_z, fail_l = _first_failure(Za, out.failed, loss, None, r, p)
        if fail_z is not None and stop_on_failure:
            return found(fail_z, fail_l)
        if it >= 1:
            keep = stall[rows] < patience
            rows, Za, loss = rows[keep], Za[keep], loss[keep]
            active[:] = False
            active[rows] = True
            if ev is not None:
                ev = replace(ev, outcome=ev.outcome.take(keep), grad=ev.grad[keep])
            else:
                out = out.take(keep)
        if not need_grad or not rows.size:
            break
        if ev is None:
            # finite differences: the perturbed rollouts only now, once the base points are known
            # not to fail (a failing level then costs B rollouts, not B (n + 1)); autodiff after a
            # value-only first pass: the forward pass again, with the backward
            ev = objective.evaluate(Za, base=out, central=central[rows] if escalate else None)
            fail_z, fail_l = _first_failure(Za, np.zeros(len(Za), bool), loss, ev, r, p)
            if fail_z is None and escalate:
                fail_z, fail_l = _pulled_in(objective, ev, r, p)
            if fail_z is not None and stop_on_failure:
                return found(fail_z, fail_l)
        g = ev.grad
        grad_max = max(grad_max, float(np.max(np.linalg.norm(g, axis=1))))
        if update == "boundary":
            Znew = boundary_update(g, r, p)
            Znew = np.where(np.any(Znew != 0, axis=1, keepdims=True), Znew, Za)
        else:
            Znew = pgd_update(Za, g, r, p, alpha)
        little = np.linalg.norm(Znew - Za, axis=1) < move_tol * r
        moved_little[rows] = little
        stuck = little & ~line_done[rows]
        if line_points and np.any(stuck):
            # the update is stuck (the gradient is almost normal to the sphere: the failing set is a
            # thin cone the linearisation cannot aim at): search along the sphere, uphill, once per
            # stuck point (a row whose line search gains nothing is at a local maximum: not again)
            Zl, ll, fl = _sphere_line(objective, Za[stuck], g[stuck], r, p, line_points)
            fail_z, fail_l = _first_failure(Zl, fl, ll, None, r, p)
            if fail_z is not None and stop_on_failure:
                return found(fail_z, fail_l)
            k = ll.reshape(-1, line_points).argmax(axis=1)
            srow = np.flatnonzero(stuck)
            cand = Zl.reshape(len(srow), line_points, -1)[np.arange(len(srow)), k]
            better = ll.reshape(-1, line_points)[np.arange(len(srow)), k] > loss[srow] * (1 + stall_rtol)
            Znew[srow[better]] = cand[better]
            moved_little[rows[srow[better]]] = False
            line_done[rows[srow[~better]]] = True
        if extrapolate and it >= 1:
            # fd: a step costs n + 1 rollouts, a few value-only ones more are cheap. Where the iteration creeps
            # (a linear fixed-point map converging at rate rho moves by (1 - rho) e per step), jump along the
            # step: Znew + gamma (Znew - Za) for gamma = 3, 10, 30, back onto the sphere; the best of these and
            # Znew is the next point (Aitken-like; only ever a higher loss than Znew's)
            Zc = np.concatenate([Znew] + [to_sphere(Znew + gmm * (Znew - Za), r, p) for gmm in _EXTRAPOLATE])
            cout = objective.value(Zc)
            fail_z, fail_l = _first_failure(Zc, cout.failed, cout.loss, None, r, p)
            if fail_z is not None and stop_on_failure:
                return found(fail_z, fail_l)
            m = len(Znew)
            cl = cout.loss.reshape(len(_EXTRAPOLATE) + 1, m)
            pick = np.argmax(cl, axis=0)
            Znew = Zc.reshape(len(_EXTRAPOLATE) + 1, m, -1)[pick, np.arange(m)]
        Z[rows] = Znew
        it += 1
    k = int(np.argmax(best))
    return LevelResult(r, False, None, float("nan"), best_z[k].copy(), float(best[k]),
                       objective.n_rollouts - start_rollouts, it, tuple(curve), grad_max, "")


#: Step multiples tried beyond the boundary update's point, finite differences only (see attack_level).
_EXTRAPOLATE = (3.0, 10.0, 30.0)


def _accelerating(curve: list[float], k: int = 3, factor: float = 1.1) -> bool:
    """Whether the best loss still climbs faster and faster, on a log scale: each of its last k steps gained,
    and the last gained more than ``factor`` times the one k - 1 steps before (a failing set the attack is
    closing in on; below the boundary the log-loss flattens out instead)."""
    if len(curve) < k + 1:
        return False
    c = np.asarray(curve[-(k + 1):], dtype=np.float64)
    if not np.all(np.isfinite(c)) or np.any(c <= 0):
        return False
    d = np.diff(np.log(c))
    return bool(np.all(d > 0) and d[-1] > factor * d[0])


def _sphere_line(objective, Z: np.ndarray, g: np.ndarray, r: float, p: float, k: int):
    """k points uphill along the sphere from each row of Z: ``Z + s t`` rescaled onto ``||z||_p = r``, with t
    the gradient's component tangent to the (l2) sphere and s = r / 4^j, j = k-1 .. 0. One value-only batch;
    returns the (B k, n) points, their losses and failure flags."""
    u = Z / np.maximum(np.linalg.norm(Z, axis=1, keepdims=True), 1e-300)
    t = g - np.sum(g * u, axis=1, keepdims=True) * u
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    steps = r / 4.0 ** np.arange(k - 1, -1, -1)
    pts = to_sphere((Z[:, None, :] + steps[None, :, None] * t[:, None, :]).reshape(-1, Z.shape[1]), r, p)
    out = objective.value(pts)
    return pts, out.loss, out.failed


def _distinct_rows(Z: np.ndarray, tol: float) -> np.ndarray:
    """Drop rows within ``tol`` (l2) of an earlier row: a warm start that repeats another (the
    counterexample is often also the best point) would double the cost of every iteration."""
    keep: list[int] = []
    for i in range(Z.shape[0]):
        if all(np.linalg.norm(Z[i] - Z[k]) > tol for k in keep):
            keep.append(i)
    return Z[keep]


def _pulled_in(objective, ev, r: float, p: float, k: int = 4):
    """Finite-difference perturbations that failed just outside the ball (a start within eps of a failing set)
    pulled back onto the sphere: up to k of them, highest loss first, rolled out value-only; the first that
    fails there, or (None, nan)."""
    if not ev.probe_z.shape[0] or not np.any(ev.probe_failed):
        return None, float("nan")
    out = ev.probe_failed & (norm(ev.probe_z, p, axis=1) > r * (1 + 1e-12))
    if not np.any(out):
        return None, float("nan")
    idx = np.flatnonzero(out)[np.argsort(-ev.probe_loss[out])[:k]]
    Zs = to_sphere(ev.probe_z[idx], r, p)
    res = objective.value(Zs)
    return _first_failure(Zs, res.failed, res.loss, None, r, p)


def _first_failure(Z, failed, loss, ev, r, p):
    if np.any(failed):
        k = int(np.argmax(np.where(failed, loss, -np.inf)))
        return Z[k].copy(), float(loss[k])
    if ev is not None and ev.probe_z.shape[0] and np.any(ev.probe_failed):
        inside = norm(ev.probe_z, p, axis=1) <= r * (1 + 1e-12)
        ok = ev.probe_failed & inside
        if np.any(ok):
            k = int(np.argmax(np.where(ok, ev.probe_loss, -np.inf)))
            return ev.probe_z[k].copy(), float(ev.probe_loss[k])
    return None, float("nan")
