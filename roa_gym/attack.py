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
    r = np.broadcast_to(np.asarray(r, dtype=np.float64).reshape(-1), (v.shape[0],))  # a radius per row
    a = np.abs(v)
    inside = a.sum(axis=1) <= r
    u = -np.sort(-a, axis=1)
    css = np.cumsum(u, axis=1)
    j = np.arange(1, v.shape[1] + 1)
    cond = u - (css - r[:, None]) / j > 0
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
def boundary_update(g: np.ndarray, r, p: float) -> np.ndarray:
    """The maximiser of the linearised loss ``<g, z>`` over ``||z||_p <= r`` (C-coordinates; r a scalar or a
    (B, 1) column, one radius per row).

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
    z[rows, j] = np.broadcast_to(np.asarray(r, dtype=np.float64).reshape(-1), (g.shape[0],)) * np.sign(g[rows, j])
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


def attack_level(objective, r: float, p: float, rng: np.random.Generator, **kw) -> LevelResult:
    """Search ``{||z||_p <= r}`` for a failing initial state: :func:`attack_radii` at one radius."""
    return attack_radii(objective, [r], p, rng, **kw)[0]


def attack_radii(objective, radii, p: float, rng: np.random.Generator, *, restarts: int = 4,
                 steps: int = 20, update: str = "boundary", alpha: float = 0.25,
                 warm_starts: list[np.ndarray] | None = None, patience: int = 3,
                 stall_rtol: float = 1e-6, move_tol: float = 1e-3, probes: int = 0,
                 stop_on_failure: bool = True, line_points: int = 0, extend: int = 0,
                 accelerate: bool = False) -> list[LevelResult]:
    """Search the balls ``{||z||_p <= r}`` for ``r`` in ``radii`` (k-section: all of them in the same batches)
    for failing initial states; one :class:`LevelResult` per radius, in ascending order of radius.

    Every start direction (warm starts first, then ``restarts`` uniform on the sphere) runs at every radius, and
    all rows run as one batch: each iteration is one :meth:`~roa_gym.gradients.Objective.evaluate` call. A failing
    point of norm ``nu`` answers every radius ``>= nu`` (their balls hold it): their rows stop, the smaller radii
    go on. A radius is clean when every start of it has stalled for ``patience`` iterations (its best loss grew
    by less than ``stall_rtol``, relative, or the update moved it by less than ``move_tol * r``: a fixed point)
    or run out of ``steps``.

    With ``probes > 0``, that many random points per radius (half uniform on the sphere, half uniform inside
    the ball: a (T, delta) ROA need not be star-shaped, so failures can hide inside) are rolled out in the
    first value-only batch, beside the warm starts; the ``restarts`` highest-loss probes then replace the plain
    random starts. A radius answered by a probe while its warm starts held says so (``source="probe"``).

    ``accelerate``: Anderson acceleration (depth :data:`ANDERSON_DEPTH`) of the boundary update's fixed-point
    iteration ``z <- r g(z) / ||g(z)||`` (l2 only): the next point combines the last few steps; a combined
    point whose loss falls below its predecessor's is dropped for the plain step. A level out of steps while its
    loss still accelerates is then extended only where the climb, kept up, would reach the failure threshold within
    another ``steps`` (see :func:`_accelerating`).
    """
    if update not in UPDATES:
        raise ValueError(f"expected update in {UPDATES}, actual value: {update!r}")
    p = parse_norm(p)
    n = objective.spec.n
    radii = np.sort(np.asarray([float(r) for r in np.atleast_1d(radii)], dtype=np.float64))
    K = radii.size
    r0 = float(radii[0])
    start_rollouts = objective.n_rollouts
    spent = np.zeros(K)
    starts = [to_sphere(np.atleast_2d(w), r0, p) for w in (warm_starts or []) if w is not None
              and np.any(w != 0)]
    warm = bool(starts)  # usable warm starts (zero rows carry no direction and are dropped)
    if not probes and restarts > 0:
        starts.append(sample_sphere(rng, restarts, n, p, r0))
    if not starts and not probes:
        starts.append(sample_sphere(rng, 1, n, p, r0))
    U = _distinct_rows(np.concatenate(starts, axis=0), move_tol * r0) if starts else np.zeros((0, n))
    scale = radii / r0

    def at_radii(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows V (at r0) at every radius, radius-major, and each row's radius index."""
        if K == 1:
            return V, np.zeros(V.shape[0], dtype=int)
        return (np.concatenate([V * s for s in scale]), np.repeat(np.arange(K), V.shape[0]))

    Z, grp = at_radii(U)
    P = Pg = None
    if probes > 0:
        k_s = (probes + 1) // 2
        P, Pg = at_radii(np.concatenate([sample_sphere(rng, k_s, n, p, r0), sample_ball(rng, probes - k_s, n, p, r0)]))
    found_z: list[np.ndarray | None] = [None] * K
    found_l = np.full(K, np.nan)
    found_src = [""] * K
    found_it = np.zeros(K, dtype=int)
    best_g = np.full(K, -np.inf)
    bestz_g: list[np.ndarray | None] = [None] * K
    curve: list[float] = []
    it = 0
    grad_max = 0.0

    def charge(groups: np.ndarray, before: int) -> None:
        """The rollouts of the last objective call, shared among the radii of its rows."""
        d = objective.n_rollouts - before
        if d and groups.size:
            spent[:] += d * np.bincount(groups, minlength=K) / groups.size

    def mark(z: np.ndarray, loss: float, src: str) -> None:
        """A failing point: every radius whose ball holds it is answered."""
        nu = float(norm(z[None], p, axis=1)[0])
        for j in range(K):
            if found_z[j] is None and radii[j] >= nu * (1 - 1e-9):
                found_z[j], found_l[j], found_src[j], found_it[j] = z.copy(), float(loss), src, it

    def settle(Zr, failed, loss, groups, src):
        """Failing rows of one batch: the lowest radius with a failing row, its highest-loss failing row."""
        if not np.any(failed):
            return
        g = int(groups[failed].min())
        cand = failed & (groups == g)
        k = int(np.argmax(np.where(cand, loss, -np.inf)))
        mark(Zr[k], float(loss[k]), src)

    def results() -> list[LevelResult]:
        out = []
        for j in range(K):
            bl = float(best_g[j]) if np.isfinite(best_g[j]) else float("nan")
            if found_z[j] is not None:
                out.append(LevelResult(float(radii[j]), True, found_z[j], float(found_l[j]), found_z[j],
                                       float(np.nanmax([bl, found_l[j]])), int(round(spent[j])), int(found_it[j]),
                                       tuple(curve), grad_max, found_src[j]))
            else:
                zb = bestz_g[j] if bestz_g[j] is not None else Z[grp == j][0] if np.any(grp == j) else np.zeros(n)
                out.append(LevelResult(float(radii[j]), False, None, float("nan"), np.array(zb, copy=True), bl,
                                       int(round(spent[j])), it, tuple(curve), grad_max, ""))
        total = objective.n_rollouts - start_rollouts
        if K == 1:
            out[0] = replace(out[0], n_rollouts=int(total))
        return out

    def done() -> bool:
        return stop_on_failure and all(f is not None for f in found_z)

    def climbing(rows: np.ndarray) -> np.ndarray:
        """Which of these rows go on: those of radii not answered yet (all of them if the caller wants the curve)."""
        return np.array([found_z[j] is None or not stop_on_failure for j in grp[rows]], dtype=bool)

    first = None  # the outcome of Z's rows from the first value-only batch (warm starts beside the probes)
    if P is not None:
        objective.phase = "probe"
        pts = np.concatenate([Z, P])
        before = objective.n_rollouts
        pout = objective.value(pts)
        charge(np.concatenate([grp, Pg]), before)
        objective.phase = "gradient"
        m0 = Z.shape[0]
        zf = pout.failed[:m0]
        settle(Z, zf, pout.loss[:m0], grp, "gradient")
        settle(P, pout.failed[m0:] & np.array([found_z[j] is None for j in Pg], dtype=bool), pout.loss[m0:], Pg,
               "probe")
        for j in range(K):  # best points per radius so far
            sel = np.concatenate([grp, Pg]) == j
            if np.any(sel):
                k = int(np.argmax(np.where(sel, pout.loss, -np.inf)))
                if pout.loss[k] > best_g[j]:
                    best_g[j], bestz_g[j] = float(pout.loss[k]), pts[k].copy()
        curve.append(float(np.max(pout.loss)))
        if done() or (K == 1 and found_z[0] is not None):
            return results()
        if restarts > 0:
            picks = []
            for j in range(K):
                sel = np.flatnonzero(Pg == j)
                picks.append(sel[np.argsort(-pout.loss[m0:][sel])[:restarts]])
            pick = np.concatenate(picks)
            Z = np.concatenate([Z, P[pick]])
            grp = np.concatenate([grp, Pg[pick]])
            first = pout.take(np.concatenate([np.arange(m0), m0 + pick]))
        else:
            first = pout.take(np.arange(m0))
        if Z.shape[0] == 0:
            return results()
        order = np.argsort(grp, kind="stable")  # keep rows radius-major
        Z, grp, first = Z[order], grp[order], first.take(order)
    objective.phase = "gradient"
    R = radii[grp]
    Rc = R[:, None]
    best = np.full(Z.shape[0], -np.inf)
    best_z = Z.copy()
    stall = np.zeros(Z.shape[0], dtype=int)
    moved_little = np.zeros(Z.shape[0], dtype=bool)
    line_done = np.zeros(Z.shape[0], dtype=bool)
    autodiff = getattr(objective, "grad_mode", "") == "autodiff"
    # fd-forward: a row whose loss fell after a gradient step (its forward differences were biased by the
    # loss's curvature, as next to a failure boundary) is differenced centrally from then on
    escalate = getattr(objective, "grad_mode", "") == "fd-forward"
    extrapolate = escalate and n >= 8
    central = np.zeros(Z.shape[0], dtype=bool)
    last = np.full(Z.shape[0], np.nan)
    # autodiff, and fd where the extrapolation batch can take the combined point as one more candidate
    anderson = bool(accelerate) and update == "boundary" and p == 2 and (autodiff or extrapolate)
    acc = _Anderson(Z.shape[0], n) if anderson else None

    active = np.array([found_z[j] is None for j in grp], dtype=bool)
    limit = steps
    while True:
        if it == limit and extend > (limit - steps) // max(steps, 1) and _accelerating(
                curve, threshold=getattr(objective, "delta", None), ahead=steps if accelerate else 0):
            limit += steps  # out of steps while the loss still accelerates: this level may yet fail
        need_grad = it < limit
        # only the starts still climbing are rolled out: a start stalled for ``patience`` iterations
        # is done (it sits at a local maximum of the loss on the sphere) and costs nothing more
        rows = np.flatnonzero(active)
        if not rows.size:
            break
        Za = Z[rows]
        # autodiff: value and gradient in one pass, except that warm starts (a previous
        # counterexample, most often still failing) get their backward pass only once the forward has
        # shown they do not fail: a failing level then costs one forward pass, not a forward and a backward
        before = objective.n_rollouts
        pending = None
        if it == 0 and first is not None:
            ev, out = None, first.take(rows)
        elif autodiff and need_grad and it == 0 and warm and hasattr(objective, "forward"):
            # the forward pass with its graph kept, the backward only for the rows that go on
            ev = None
            out, pending = objective.forward(Za)
            pend = np.arange(len(rows))
            charge(grp[rows], before)
        else:
            ev = objective.evaluate(Za) if need_grad and autodiff else None
            out = ev.outcome if ev is not None else objective.value(Za)
            charge(grp[rows], before)
        loss = out.loss
        if escalate:
            central[rows[loss < last[rows]]] = True
        # a combined (Anderson) point that lost loss against its predecessor: the plain step it stood in for
        rejected = acc.reject(rows, loss, out.failed, last) if acc is not None and not extrapolate else None
        last[rows] = loss
        improved = (loss > best[rows] * (1 + stall_rtol) + 1e-300) & ~moved_little[rows]
        stall[rows] = np.where(improved, 0, stall[rows] + 1)
        up = loss > best[rows]
        best_z[rows[up]] = Za[up]
        best[rows] = np.maximum(best[rows], loss)
        curve.append(float(best.max()))
        settle(Za, out.failed, loss, grp[rows], "gradient")
        if done():
            break
        # rows of answered radii stop (unless the caller wants the whole curve); so do stalled ones
        keep = climbing(rows)
        if it >= 1:
            keep &= stall[rows] < patience
        if not np.all(keep):
            rows, Za, loss = rows[keep], Za[keep], loss[keep]
            active[:] = False
            active[rows] = True
            if ev is not None:
                ev = replace(ev, outcome=ev.outcome.take(keep), grad=ev.grad[keep])
            else:
                out = out.take(keep)
                if pending is not None:
                    pend = pend[keep]
        if not need_grad or not rows.size:
            break
        Rr = Rc[rows]
        if ev is None and pending is not None:  # autodiff: the warm starts' backward, now they are known not to fail
            ev, pending = pending(pend), None
        elif ev is None:
            # finite differences: the perturbed rollouts only now, once the base points are known
            # not to fail (a failing level then costs B rollouts, not B (n + 1)); autodiff after a
            # value-only first pass (the probes'): the forward pass again, with the backward
            before = objective.n_rollouts
            cmask = central[rows] if escalate else None
            ev = objective.evaluate(Za, base=out, central=cmask)
            charge(grp[rows], before)
            if ev.probe_z.shape[0]:
                pr = _probe_radii(Rr[:, 0], ev, n, cmask if cmask is not None else
                                  np.full(len(rows), getattr(objective, "grad_mode", "") == "fd-central"))
                inside = norm(ev.probe_z, p, axis=1) <= pr * (1 + 1e-12)
                pg = np.searchsorted(radii, pr)
                settle(ev.probe_z, ev.probe_failed & inside, ev.probe_loss, pg, "gradient")
                if escalate and not done():
                    before = objective.n_rollouts
                    zp, lp = _pulled_in(objective, ev, pr, p, inside)
                    charge(grp[rows], before)
                    if zp is not None:
                        mark(zp, lp, "gradient")
            if done():
                break
        g = ev.grad
        grad_max = max(grad_max, float(np.max(np.linalg.norm(g, axis=1))))
        if update == "boundary":
            Znew = boundary_update(g, Rr, p)
            Znew = np.where(np.any(Znew != 0, axis=1, keepdims=True), Znew, Za)
        else:
            Znew = pgd_update(Za, g, Rr, p, alpha)
        little = np.linalg.norm(Znew - Za, axis=1) < move_tol * Rr[:, 0]
        moved_little[rows] = little
        stuck = little & ~line_done[rows]
        if line_points and np.any(stuck):
            # the update is stuck (the gradient is almost normal to the sphere: the failing set is a
            # thin cone the linearisation cannot aim at): search along the sphere, uphill, once per
            # stuck point (a row whose line search gains nothing is at a local maximum: not again)
            before = objective.n_rollouts
            Zl, ll, fl = _sphere_line(objective, Za[stuck], g[stuck], Rr[stuck], p, line_points)
            lg = np.repeat(grp[rows][stuck], line_points)
            charge(lg, before)
            settle(Zl, fl, ll, lg, "gradient")
            if done():
                break
            k = ll.reshape(-1, line_points).argmax(axis=1)
            srow = np.flatnonzero(stuck)
            cand = Zl.reshape(len(srow), line_points, -1)[np.arange(len(srow)), k]
            better = ll.reshape(-1, line_points)[np.arange(len(srow)), k] > loss[srow] * (1 + stall_rtol)
            Znew[srow[better]] = cand[better]
            moved_little[rows[srow[better]]] = False
            line_done[rows[srow[~better]]] = True
        plain = Znew
        if acc is not None:
            Znew = acc.step(rows, Za, Znew, Rr, p, rejected)
        if extrapolate and it >= 1:
            # fd: a step costs n + 1 rollouts, a few value-only ones more are cheap. Where the iteration creeps
            # (a linear fixed-point map converging at rate rho moves by (1 - rho) e per step), jump along the
            # step: Znew + gamma (Znew - Za) for gamma = 3, 10, 30, back onto the sphere; the best of these and
            # Znew is the next point (Aitken-like; only ever a higher loss than Znew's)
            cands = [Znew] + ([plain] if acc is not None and np.any(acc.combined[rows]) else []) + [
                to_sphere(plain + gmm * (plain - Za), Rr, p) for gmm in _EXTRAPOLATE]
            Zc = np.concatenate(cands)
            before = objective.n_rollouts
            cout = objective.value(Zc)
            cg = np.tile(grp[rows], len(cands))
            charge(cg, before)
            settle(Zc, cout.failed, cout.loss, cg, "gradient")
            if done():
                break
            m = len(Znew)
            cl = cout.loss.reshape(len(cands), m)
            pick = np.argmax(cl, axis=0)
            Znew = Zc.reshape(len(cands), m, -1)[pick, np.arange(m)]
            if acc is not None:
                acc.picked(rows, pick == 0)
        keep = climbing(rows)
        Z[rows] = Znew
        active[rows[~keep]] = False
        it += 1
    for j in range(K):  # each radius's best point
        sel = grp == j
        if np.any(sel):
            k = int(np.argmax(np.where(sel, best, -np.inf)))
            if best[k] > best_g[j]:
                best_g[j], bestz_g[j] = float(best[k]), best_z[k].copy()
    return results()


#: Steps of history the Anderson acceleration combines (see attack_radii).
ANDERSON_DEPTH = 3


class _Anderson:
    """Anderson acceleration, per row, of the fixed-point map ``z -> G(z)`` (the boundary update).

    ``step`` turns the plain next points G(z) into combined ones from the last few residuals ``G(z) - z``.
    ``reject``, at the next evaluation, names the combined points whose loss fell below their predecessor's (and
    did not fail): ``step`` then takes the plain point they stood in for, and forgets that row's history.
    """

    def __init__(self, m: int, n: int) -> None:
        self.F: list[list[np.ndarray]] = [[] for _ in range(m)]
        self.G: list[list[np.ndarray]] = [[] for _ in range(m)]
        self.plain = np.full((m, n), np.nan)
        self.combined = np.zeros(m, dtype=bool)
        self.rejected = 0

    def reject(self, rows, loss, failed, last) -> np.ndarray:
        bad = self.combined[rows] & (loss < last[rows]) & ~np.asarray(failed, bool)
        self.rejected += int(np.count_nonzero(bad))
        return rows[bad]

    def step(self, rows, Za, Gz, Rr, p, rejected=None):
        out = Gz.copy()
        for a, i in enumerate(rows):
            if rejected is not None and i in rejected:
                out[a] = self.plain[i]
                self.F[i].clear()
                self.G[i].clear()
                self.combined[i] = False
                continue
            self.F[i].append(Gz[a] - Za[a])
            self.G[i].append(Gz[a].copy())
            del self.F[i][:-(ANDERSON_DEPTH + 1)], self.G[i][:-(ANDERSON_DEPTH + 1)]
            self.plain[i] = Gz[a]
            self.combined[i] = False
            if len(self.F[i]) < 2:
                continue
            dF = np.diff(np.asarray(self.F[i]), axis=0).T
            dG = np.diff(np.asarray(self.G[i]), axis=0).T
            gam = np.linalg.lstsq(dF, self.F[i][-1], rcond=None)[0]
            za = Gz[a] - dG @ gam
            if np.all(np.isfinite(za)) and np.any(za != 0):
                out[a] = to_sphere(za[None], float(Rr[a, 0]), p)[0]
                self.combined[i] = True
        return out

    def picked(self, rows, combined_kept):
        self.combined[rows] &= combined_kept


def _probe_radii(Rrows: np.ndarray, ev, n: int, central: np.ndarray) -> np.ndarray:
    """The radius of each finite-difference perturbation's row (plus points row by row, then minus points)."""
    pr = [np.repeat(Rrows, n)]
    if np.any(central):
        pr.append(np.repeat(Rrows[np.asarray(central, bool)], n))
    pr = np.concatenate(pr)
    return pr[:ev.probe_z.shape[0]] if pr.size >= ev.probe_z.shape[0] else np.full(ev.probe_z.shape[0], Rrows.max())


#: Step multiples tried beyond the boundary update's point, finite differences only (see attack_level).
_EXTRAPOLATE = (3.0, 10.0, 30.0)


def _accelerating(curve: list[float], k: int = 3, factor: float = 1.1, threshold: float | None = None,
                  ahead: int = 0) -> bool:
    """Whether the best loss still climbs faster and faster, on a log scale: each of its last k steps gained,
    and the last gained more than ``factor`` times the one k - 1 steps before (a failing set the attack is
    closing in on; below the boundary the log-loss flattens out instead).

    With a finite failure ``threshold`` (in loss units) and ``ahead`` steps: also whether the climb, kept up for
    ``ahead`` more steps at its current acceleration (each gain the one before times the slowest growth per step
    of the last k gains), would reach the threshold. Just below a failure boundary the log-loss also accelerates
    (on the cubic, log of ``s / (1 - s)``), but so slowly that no number of steps of this kind would make the level
    fail: it then ends.
    """
    if len(curve) < k + 1:
        return False
    c = np.asarray(curve[-(k + 1):], dtype=np.float64)
    if not np.all(np.isfinite(c)) or np.any(c <= 0):
        return False
    d = np.diff(np.log(c))
    if not (np.all(d > 0) and d[-1] > factor * d[0]):
        return False
    if threshold is None or not np.isfinite(threshold) or threshold <= 0 or ahead <= 0:
        return True
    gap = math.log(threshold) - math.log(c[-1])
    q = max(1.0, float(np.min(d[1:] / d[:-1])))  # growth of the gain per step: the slowest of the last k
    reach = d[-1] * (ahead if q == 1 else q * (q ** ahead - 1) / (q - 1))
    return bool(reach >= gap)


def _sphere_line(objective, Z: np.ndarray, g: np.ndarray, r, p: float, k: int):
    """k points uphill along the sphere from each row of Z: ``Z + s t`` rescaled onto ``||z||_p = r`` (r a scalar or
    one radius per row), with t the gradient's component tangent to the (l2) sphere and s = r / 4^j, j = k-1 .. 0.
    One value-only batch; returns the (B k, n) points, their losses and failure flags."""
    u = Z / np.maximum(np.linalg.norm(Z, axis=1, keepdims=True), 1e-300)
    t = g - np.sum(g * u, axis=1, keepdims=True) * u
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    rr = np.broadcast_to(np.asarray(r, dtype=np.float64).reshape(-1, 1), (Z.shape[0], 1))
    steps = rr / 4.0 ** np.arange(k - 1, -1, -1)[None, :]
    pts = (Z[:, None, :] + steps[:, :, None] * t[:, None, :]).reshape(-1, Z.shape[1])
    pts = to_sphere(pts, np.repeat(rr, k, axis=0), p)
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


def _pulled_in(objective, ev, pr: np.ndarray, p: float, inside: np.ndarray, k: int = 4):
    """Finite-difference perturbations that failed just outside their row's ball (radius ``pr``; a start within eps
    of a failing set) pulled back onto its sphere: up to k of them, highest loss first, rolled out value-only; the
    first that fails there, or (None, nan)."""
    out = ev.probe_failed & ~inside
    if not np.any(out):
        return None, float("nan")
    idx = np.flatnonzero(out)[np.argsort(-ev.probe_loss[out])[:k]]
    Zs = to_sphere(ev.probe_z[idx], pr[idx][:, None], p)
    res = objective.value(Zs)
    if np.any(res.failed):
        j = int(np.argmax(np.where(res.failed, res.loss, -np.inf)))
        return Zs[j].copy(), float(res.loss[j])
    return None, float("nan")
