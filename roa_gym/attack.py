"""Inner problem: maximise the loss over the ball ``||z||_p <= r`` (C-coordinates).

Pure functions on arrays (shape contract: z and g are (B, n), one row per restart), plus
:func:`attack_level`, which runs the restarts as one batch and stops at the first failure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from dataclasses import fields as dataclass_fields
from typing import Any

import numpy as np

from roa_gym.closed_loop import Outcome
from roa_gym.specs import norm, parse_norm

UPDATES = ("boundary", "pgd")
#: A boundary step that loses more than this share of the start's best loss has jumped across a ridge (see
#: ``attack_radii``'s ``ridge`` and ``ridge_drop``).
RIDGE_DROP = 0.02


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
        cycles: starts whose boundary update jumped downhill from their best point (by more than
            :data:`RIDGE_DROP`, relative): the gradient pointed across a thin ridge of the loss (with ``ridge``, the
            ridge search took over there).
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
    cycles: int = 0


def attack_level(objective, r: float, p: float, rng: np.random.Generator, **kw) -> LevelResult:
    """Search ``{||z||_p <= r}`` for a failing initial state: :func:`attack_radii` at one radius."""
    return attack_radii(objective, [r], p, rng, **kw)[0]


def attack_radii(objective, radii, p: float, rng: np.random.Generator, *, restarts: int = 4,
                 steps: int = 20, update: str = "boundary", alpha: float = 0.25,
                 warm_starts: list[np.ndarray] | None = None, patience: int = 3,
                 stall_rtol: float = 1e-6, move_tol: float = 1e-3, probes: int = 0,
                 stop_on_failure: bool = True, line_points: int = 0, extend: int = 0,
                 accelerate: bool = False, ridge: int = 0, ridge_drop: float = RIDGE_DROP) -> list[LevelResult]:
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
    first value-only pass, after the warm starts; the ``restarts`` highest-loss probes then replace the plain
    random starts. A radius answered by a probe while its warm starts held says so (``source="probe"``). Where a
    failing warm start answers every radius, only the probes nearer than it are rolled out: the others could
    neither lower the nearest failure nor reopen a bracket, so the outcome is that of rolling out all of them.

    ``accelerate``: Anderson acceleration (depth :data:`ANDERSON_DEPTH`) of the boundary update's fixed-point
    iteration ``z <- r g(z) / ||g(z)||`` (l2 only): the next point combines the last few steps; a combined
    point whose loss falls below its predecessor's is dropped for the plain step. A level out of steps while its
    loss still accelerates is then extended only where the climb, kept up, would reach the failure threshold within
    another ``steps`` (see :func:`_accelerating`).

    ``ridge``: where a boundary step lost more than ``ridge_drop`` (:data:`RIDGE_DROP` unless given) of a start's best
    loss (the gradient at a thin ridge of the loss points across it, and the step to the sphere jumps far past it:
    measured on the survival criterion, where the excursion at one step overshoots a box face in a narrow window of
    directions, and on the narrow failing cone, whose loss is a ridge a few hundredths of a radian wide),
    that start goes back to its best point and from then on climbs by the ridge search: ``ridge`` points along the
    sphere from its best point, tangent to the gradient there, at steps ``r / 2^j`` (j = 1 .. ridge), the best of
    them next (one value-only batch per iteration; 0: off). Rows that never lose loss are untouched.

    The steps (:class:`_Attack`): the starts (:meth:`_Attack.start`), the probes' value-only batch
    (:meth:`_Attack.probe`), then gradient iterations (:meth:`_Attack.iterate`) until every row has stopped.
    """
    if update not in UPDATES:
        raise ValueError(f"expected update in {UPDATES}, actual value: {update!r}")
    cfg = _Settings(restarts=restarts, steps=steps, update=update, alpha=alpha, patience=patience,
                    stall_rtol=stall_rtol, move_tol=move_tol, probes=probes, stop_on_failure=stop_on_failure,
                    line_points=line_points, extend=extend, accelerate=accelerate, ridge=ridge,
                    ridge_drop=float(ridge_drop))
    st, P, Pg = _Attack.start(objective, radii, parse_norm(p), rng, cfg, warm_starts)
    if P is not None and not st.probe(P, Pg):
        return st.results()
    st.begin_climb()
    while st.iterate():
        pass
    st.keep_best(st.grp, st.best, st.best_z)  # each radius's best point
    return st.results()


@dataclass(frozen=True)
class _Settings:
    """The keyword settings of one :func:`attack_radii` call (see there)."""

    restarts: int
    steps: int
    update: str
    alpha: float
    patience: int
    stall_rtol: float
    move_tol: float
    probes: int
    stop_on_failure: bool
    line_points: int
    extend: int
    accelerate: bool
    ridge: int = 0
    ridge_drop: float = RIDGE_DROP


@dataclass
class _Batch:
    """The rows of one gradient iteration: their indices into the batch, points, outcome and (once known) gradient.

    ``pending`` (autodiff warm starts): the backward pass still to run, on the rows ``pend`` of the forward's.
    ``rejected``: the rows whose combined (Anderson) point lost loss against its predecessor.
    """

    rows: np.ndarray
    Za: np.ndarray
    out: Any
    ev: Any = None
    pending: Any = None
    pend: np.ndarray | None = None
    loss: np.ndarray | None = None
    rejected: np.ndarray | None = None


@dataclass
class _Attack:
    """The state of one :func:`attack_radii` call, and its steps.

    The batch: ``Z`` (one row per start and radius, radius-major), ``grp`` (each row's radius index). Per radius:
    the rollouts ``spent`` on it, its failing point (``found_z``, ``found_l``, ``found_src``, ``found_it``) and its
    best point so far (``best_g``, ``bestz_g``). The gradient phase (:meth:`begin_climb`) adds per row: the radius
    column ``Rc``, the best loss and point, the stall counter, the fixed-point and line-search marks, the central
    differencing marks, the last loss, which rows still climb, and the Anderson history ``acc``.
    """

    objective: Any
    radii: np.ndarray
    p: float
    n: int
    cfg: _Settings
    warm: bool
    start_rollouts: int
    Z: np.ndarray
    grp: np.ndarray
    spent: np.ndarray
    found_z: list[np.ndarray | None]
    found_l: np.ndarray
    found_src: list[str]
    found_it: np.ndarray
    best_g: np.ndarray
    bestz_g: list[np.ndarray | None]
    curve: list[float] = field(default_factory=list)
    it: int = 0
    grad_max: float = 0.0
    first: Any = None  # the outcome of Z's rows from the first value-only batch (warm starts beside the probes)
    # the gradient phase (begin_climb)
    Rc: np.ndarray = field(init=False)
    best: np.ndarray = field(init=False)
    best_z: np.ndarray = field(init=False)
    stall: np.ndarray = field(init=False)
    moved_little: np.ndarray = field(init=False)
    line_done: np.ndarray = field(init=False)
    central: np.ndarray = field(init=False)
    last: np.ndarray = field(init=False)
    active: np.ndarray = field(init=False)
    acc: _Anderson | None = field(init=False)
    autodiff: bool = field(init=False)
    escalate: bool = field(init=False)
    extrapolate: bool = field(init=False)
    limit: int = field(init=False)
    ridge_on: np.ndarray | None = field(init=False)
    best_grad: np.ndarray | None = field(init=False)
    #: downhill boundary jumps per radius (the ridge search's trigger; zeros until the gradient phase counts any)
    cycles: np.ndarray | None = None
    #: (rows, points, outcome) of the next points that :meth:`extrapolate_step` has already rolled out, or None
    known: Any = None

    @property
    def K(self) -> int:
        """The number of radii."""
        return self.radii.size

    # ---- the starts ----------------------------------------------------------------------------
    @classmethod
    def start(cls, objective, radii, p: float, rng: np.random.Generator, cfg: _Settings,
              warm_starts: list[np.ndarray] | None) -> tuple[_Attack, np.ndarray | None, np.ndarray | None]:
        """The state before the first batch, and the probes (points, radius index; None without probes)."""
        n = objective.spec.n
        radii = np.sort(np.asarray([float(r) for r in np.atleast_1d(radii)], dtype=np.float64))
        K = radii.size
        r0 = float(radii[0])
        start_rollouts = objective.n_rollouts
        starts = [to_sphere(np.atleast_2d(w), r0, p) for w in (warm_starts or []) if w is not None
                  and np.any(w != 0)]
        warm = bool(starts)  # usable warm starts (zero rows carry no direction and are dropped)
        if not cfg.probes and cfg.restarts > 0:
            starts.append(sample_sphere(rng, cfg.restarts, n, p, r0))
        if not starts and not cfg.probes:
            starts.append(sample_sphere(rng, 1, n, p, r0))
        U = _distinct_rows(np.concatenate(starts, axis=0), cfg.move_tol * r0) if starts else np.zeros((0, n))
        Z, grp = _at_radii(U, radii)
        P = Pg = None
        if cfg.probes > 0:
            k_s = (cfg.probes + 1) // 2
            P, Pg = _at_radii(np.concatenate([sample_sphere(rng, k_s, n, p, r0),
                                              sample_ball(rng, cfg.probes - k_s, n, p, r0)]), radii)
        st = cls(objective, radii, p, n, cfg, warm, start_rollouts, Z, grp, spent=np.zeros(K), found_z=[None] * K,
                 found_l=np.full(K, np.nan), found_src=[""] * K, found_it=np.zeros(K, dtype=int),
                 best_g=np.full(K, -np.inf), bestz_g=[None] * K, cycles=np.zeros(K, dtype=int))
        return st, P, Pg

    # ---- bookkeeping ---------------------------------------------------------------------------
    def charge(self, groups: np.ndarray, before: int) -> None:
        """The rollouts of the last objective call, shared among the radii of its rows."""
        d = self.objective.n_rollouts - before
        if d and groups.size:
            self.spent[:] += d * np.bincount(groups, minlength=self.K) / groups.size

    def mark(self, z: np.ndarray, loss: float, src: str) -> None:
        """A failing point: every radius whose ball holds it is answered."""
        nu = float(norm(z[None], self.p, axis=1)[0])
        for j in range(self.K):
            if self.found_z[j] is None and self.radii[j] >= nu * (1 - 1e-9):
                self.found_z[j], self.found_l[j] = z.copy(), float(loss)
                self.found_src[j], self.found_it[j] = src, self.it

    def settle(self, Zr, failed, loss, groups, src) -> None:
        """Failing rows of one batch: the lowest radius with a failing row, its highest-loss failing row."""
        if not np.any(failed):
            return
        g = int(groups[failed].min())
        cand = failed & (groups == g)
        k = int(np.argmax(np.where(cand, loss, -np.inf)))
        self.mark(Zr[k], float(loss[k]), src)

    def keep_best(self, groups: np.ndarray, loss: np.ndarray, points: np.ndarray) -> None:
        """Each radius's best point so far: the highest-loss row of its group, where it beats the one kept."""
        for j in range(self.K):
            sel = groups == j
            if np.any(sel):
                k = int(np.argmax(np.where(sel, loss, -np.inf)))
                if loss[k] > self.best_g[j]:
                    self.best_g[j], self.bestz_g[j] = float(loss[k]), points[k].copy()

    def done(self) -> bool:
        """Whether the attack ends now: every radius answered (with ``stop_on_failure``)."""
        return self.cfg.stop_on_failure and all(f is not None for f in self.found_z)

    def climbing(self, rows: np.ndarray) -> np.ndarray:
        """Which of these rows go on: those of radii not answered yet (all of them if the caller wants the curve)."""
        return np.array([self.found_z[j] is None or not self.cfg.stop_on_failure for j in self.grp[rows]],
                        dtype=bool)

    def results(self) -> list[LevelResult]:
        """One :class:`LevelResult` per radius, ascending."""
        out = []
        for j in range(self.K):
            bl = float(self.best_g[j]) if np.isfinite(self.best_g[j]) else float("nan")
            if self.found_z[j] is not None:
                out.append(LevelResult(float(self.radii[j]), True, self.found_z[j], float(self.found_l[j]),
                                       self.found_z[j], float(np.nanmax([bl, self.found_l[j]])),
                                       int(round(self.spent[j])), int(self.found_it[j]), tuple(self.curve),
                                       self.grad_max, self.found_src[j], int(self.cycles[j])))
            else:
                sel = self.grp == j
                zb = self.bestz_g[j]
                if zb is None:
                    zb = self.Z[sel][0] if np.any(sel) else np.zeros(self.n)
                out.append(LevelResult(float(self.radii[j]), False, None, float("nan"), np.array(zb, copy=True), bl,
                                       int(round(self.spent[j])), self.it, tuple(self.curve), self.grad_max, "",
                                       int(self.cycles[j])))
        total = self.objective.n_rollouts - self.start_rollouts
        if self.K == 1:
            out[0] = replace(out[0], n_rollouts=int(total))
        return out

    # ---- the probes ----------------------------------------------------------------------------
    def probe(self, P: np.ndarray, Pg: np.ndarray) -> bool:
        """The first, value-only pass: the starts, then the probes ``P`` (radius index ``Pg``). The highest-loss
        probes join the starts (``first`` keeps their outcome); False when the attack ends here."""
        obj = self.objective
        obj.phase = "probe"
        m0 = self.Z.shape[0]
        outs = []
        if m0:
            # The warm starts first. Where a failing one answers every radius, a probe can only matter if it is
            # nearer than that failure (a nearer r_hi, or a reopened bracket): only those are rolled out, and the
            # search goes on as if all had been (a single batch puts the warm starts first, and ties keep the first).
            before = obj.n_rollouts
            outs.append(obj.value(self.Z))
            self.charge(self.grp, before)
            self.settle(self.Z, outs[0].failed, outs[0].loss, self.grp, "gradient")
            if self.done() or (self.K == 1 and self.found_z[0] is not None):
                near = norm(P, self.p, axis=1) < float(np.min(norm(self.Z[outs[0].failed], self.p, axis=1)))
                P, Pg = P[near], Pg[near]
        if P.shape[0]:
            before = obj.n_rollouts
            outs.append(obj.value(P))
            self.charge(Pg, before)
        obj.phase = "gradient"
        pout = Outcome.concat(outs)
        pts = np.concatenate([self.Z, P])
        self.settle(P, pout.failed[m0:] & np.array([self.found_z[j] is None for j in Pg], dtype=bool),
                    pout.loss[m0:], Pg, "probe")
        self.keep_best(np.concatenate([self.grp, Pg]), pout.loss, pts)  # best points per radius so far
        self.curve.append(float(np.max(pout.loss)))
        if self.done() or (self.K == 1 and self.found_z[0] is not None):
            return False
        if self.cfg.restarts > 0:
            picks = []
            for j in range(self.K):
                sel = np.flatnonzero(Pg == j)
                picks.append(sel[np.argsort(-pout.loss[m0:][sel])[:self.cfg.restarts]])
            pick = np.concatenate(picks)
            self.Z = np.concatenate([self.Z, P[pick]])
            self.grp = np.concatenate([self.grp, Pg[pick]])
            self.first = pout.take(np.concatenate([np.arange(m0), m0 + pick]))
        else:
            self.first = pout.take(np.arange(m0))
        if self.Z.shape[0] == 0:
            return False
        order = np.argsort(self.grp, kind="stable")  # keep rows radius-major
        self.Z, self.grp, self.first = self.Z[order], self.grp[order], self.first.take(order)
        return True

    # ---- the gradient phase --------------------------------------------------------------------
    def begin_climb(self) -> None:
        """The per-row state of the gradient iterations."""
        obj, cfg, m = self.objective, self.cfg, self.Z.shape[0]
        obj.phase = "gradient"
        self.Rc = self.radii[self.grp][:, None]
        self.best = np.full(m, -np.inf)
        self.best_z = self.Z.copy()
        self.stall = np.zeros(m, dtype=int)
        self.moved_little = np.zeros(m, dtype=bool)
        self.line_done = np.zeros(m, dtype=bool)
        self.autodiff = getattr(obj, "grad_mode", "") == "autodiff"
        # fd-forward: a row whose loss fell after a gradient step (its forward differences were biased by the
        # loss's curvature, as next to a failure boundary) is differenced centrally from then on
        self.escalate = getattr(obj, "grad_mode", "") == "fd-forward"
        self.extrapolate = self.escalate and self.n >= 8
        self.central = np.zeros(m, dtype=bool)
        self.last = np.full(m, np.nan)
        # autodiff, and fd where the extrapolation batch can take the combined point as one more candidate
        anderson = bool(cfg.accelerate) and cfg.update == "boundary" and self.p == 2 and (
            self.autodiff or self.extrapolate)
        self.acc = _Anderson(m, self.n) if anderson else None
        self.active = np.array([self.found_z[j] is None for j in self.grp], dtype=bool)
        self.limit = cfg.steps
        # the ridge search's per-row state: which rows climb by it, the gradient at each row's best point
        on = cfg.ridge > 0 and cfg.update == "boundary"
        self.ridge_on = np.zeros(m, dtype=bool) if on else None
        self.best_grad = np.zeros((m, self.n)) if on else None

    def iterate(self) -> bool:
        """One gradient iteration of the rows still climbing; False once the attack ends."""
        cfg = self.cfg
        if self.it == self.limit and cfg.extend > (self.limit - cfg.steps) // max(cfg.steps, 1) and _accelerating(
                self.curve, threshold=getattr(self.objective, "delta", None),
                ahead=cfg.steps if cfg.accelerate else 0):
            self.limit += cfg.steps  # out of steps while the loss still accelerates: this level may yet fail
        need_grad = self.it < self.limit
        # only the starts still climbing are rolled out: a start stalled for ``patience`` iterations
        # is done (it sits at a local maximum of the loss on the sphere) and costs nothing more
        rows = np.flatnonzero(self.active)
        if not rows.size:
            return False
        b = self.roll_out(rows, need_grad)
        self.record(b)
        if self.done():
            return False
        self.drop_stopped(b)
        if not need_grad or not b.rows.size:
            return False
        if not self.gradient(b):
            return False
        Znew = self.next_points(b)
        if Znew is None:
            return False
        keep = self.climbing(b.rows)
        self.Z[b.rows] = Znew
        self.active[b.rows[~keep]] = False
        self.it += 1
        return True

    def roll_out(self, rows: np.ndarray, need_grad: bool) -> _Batch:
        """The outcome of the rows (autodiff: with their gradient where one is needed)."""
        obj = self.objective
        Za = self.Z[rows]
        # autodiff: value and gradient in one pass, except that warm starts (a previous
        # counterexample, most often still failing) get their backward pass only once the forward has
        # shown they do not fail: a failing level then costs one forward pass, not a forward and a backward
        before = obj.n_rollouts
        if self.it == 0 and self.first is not None:
            return _Batch(rows, Za, self.first.take(rows))
        if self.autodiff and need_grad and self.it == 0 and self.warm and hasattr(obj, "forward"):
            # the forward pass with its graph kept, the backward only for the rows that go on
            out, pending = obj.forward(Za)
            self.charge(self.grp[rows], before)
            return _Batch(rows, Za, out, None, pending, np.arange(len(rows)))
        ev = obj.evaluate(Za) if need_grad and self.autodiff else None
        out = ev.outcome if ev is not None else self.known_outcome(rows, Za)
        self.charge(self.grp[rows], before)
        return _Batch(rows, Za, out, ev)

    def known_outcome(self, rows: np.ndarray, Za: np.ndarray) -> Any:
        """The value-only outcome of the rows' points: where the extrapolation rolled out exactly that point as its
        pick, its outcome (the same rollout again would give the same bits on a deterministic loop: B rollouts of the
        B (n + 5) an iteration costs), the others rolled out now."""
        known, self.known = self.known, None
        if known is None:
            return self.objective.value(Za)
        krows, kz, kout = known
        pos = np.minimum(np.searchsorted(krows, rows), len(krows) - 1)
        hit = (krows[pos] == rows) & np.all(kz[pos] == Za, axis=1)
        if hit.all():
            return kout.take(pos)
        if not hit.any():
            return self.objective.value(Za)
        old, new = kout.take(pos[hit]), self.objective.value(Za[~hit])
        merged = {}
        for f in dataclass_fields(old):
            a, b = getattr(old, f.name), getattr(new, f.name)
            v = np.empty((len(rows), *a.shape[1:]), dtype=np.result_type(a, b))
            v[hit], v[~hit] = a, b
            merged[f.name] = v
        return type(old)(**merged)

    def record(self, b: _Batch) -> None:
        """The batch's losses: stall counters, best points, the curve, failures."""
        rows = b.rows
        loss = b.loss = b.out.loss
        if self.escalate:
            self.central[rows[loss < self.last[rows]]] = True
        # a combined (Anderson) point that lost loss against its predecessor: the plain step it stood in for
        b.rejected = None
        if self.acc is not None and not self.extrapolate:
            b.rejected = self.acc.reject(rows, loss, b.out.failed, self.last)
        self.last[rows] = loss
        improved = (loss > self.best[rows] * (1 + self.cfg.stall_rtol) + 1e-300) & ~self.moved_little[rows]
        self.stall[rows] = np.where(improved, 0, self.stall[rows] + 1)
        up = loss > self.best[rows]
        self.best_z[rows[up]] = b.Za[up]
        self.best[rows] = np.maximum(self.best[rows], loss)
        self.curve.append(float(self.best.max()))
        self.settle(b.Za, b.out.failed, loss, self.grp[rows], "gradient")

    def drop_stopped(self, b: _Batch) -> None:
        """Rows of answered radii stop (unless the caller wants the whole curve); so do stalled ones."""
        keep = self.climbing(b.rows)
        if self.it >= 1:
            keep &= self.stall[b.rows] < self.cfg.patience
        if np.all(keep):
            return
        b.rows, b.Za, b.loss = b.rows[keep], b.Za[keep], b.loss[keep]
        self.active[:] = False
        self.active[b.rows] = True
        if b.ev is not None:
            b.ev = replace(b.ev, outcome=b.ev.outcome.take(keep), grad=b.ev.grad[keep])
        else:
            b.out = b.out.take(keep)
            if b.pending is not None:
                b.pend = b.pend[keep]

    def gradient(self, b: _Batch) -> bool:
        """The batch's gradient, where the roll-out did not take it; False once the attack ends."""
        if b.ev is None and b.pending is not None:  # autodiff: the warm starts' backward, now known not to fail
            b.ev, b.pending = b.pending(b.pend), None
        elif b.ev is None:
            # finite differences: the perturbed rollouts only now, once the base points are known
            # not to fail (a failing level then costs B rollouts, not B (n + 1)); autodiff after a
            # value-only first pass (the probes'): the forward pass again, with the backward
            obj = self.objective
            before = obj.n_rollouts
            cmask = self.central[b.rows] if self.escalate else None
            b.ev = obj.evaluate(b.Za, base=b.out, central=cmask)
            self.charge(self.grp[b.rows], before)
            if b.ev.probe_z.shape[0]:
                self.fd_probes(b, cmask)
            if self.done():
                return False
        return True

    def fd_probes(self, b: _Batch, cmask: np.ndarray | None) -> None:
        """The finite-difference perturbations: those that failed inside their row's ball answer it; fd-forward,
        those just outside it are pulled back onto its sphere (:func:`_pulled_in`)."""
        obj, ev = self.objective, b.ev
        pr = _probe_radii(self.Rc[b.rows][:, 0], ev, self.n, cmask if cmask is not None else
                          np.full(len(b.rows), getattr(obj, "grad_mode", "") == "fd-central"))
        inside = norm(ev.probe_z, self.p, axis=1) <= pr * (1 + 1e-12)
        pg = np.searchsorted(self.radii, pr)
        self.settle(ev.probe_z, ev.probe_failed & inside, ev.probe_loss, pg, "gradient")
        if self.escalate and not self.done():
            before = obj.n_rollouts
            zp, lp = _pulled_in(obj, ev, pr, self.p, inside)
            self.charge(self.grp[b.rows], before)
            if zp is not None:
                self.mark(zp, lp, "gradient")

    def next_points(self, b: _Batch) -> np.ndarray | None:
        """The rows' next points: the update, the line search where it is stuck, Anderson's combination and the
        extrapolation; None once the attack ends."""
        cfg, rows, Za = self.cfg, b.rows, b.Za
        Rr = self.Rc[rows]
        g = b.ev.grad
        self.grad_max = max(self.grad_max, float(np.max(np.linalg.norm(g, axis=1))))
        if cfg.update == "boundary":
            Znew = boundary_update(g, Rr, self.p)
            Znew = np.where(np.any(Znew != 0, axis=1, keepdims=True), Znew, Za)
        else:
            Znew = pgd_update(Za, g, Rr, self.p, cfg.alpha)
        little = np.linalg.norm(Znew - Za, axis=1) < cfg.move_tol * Rr[:, 0]
        self.moved_little[rows] = little
        stuck = little & ~self.line_done[rows]
        if cfg.line_points and np.any(stuck) and not self.line_search(b, Znew, g, stuck):
            return None
        plain = Znew
        if self.acc is not None:
            Znew = self.acc.step(rows, Za, Znew, Rr, self.p, b.rejected)
        if self.extrapolate and self.it >= 1:
            Znew = self.extrapolate_step(b, Znew, plain)
            if Znew is None:
                return None
        if self.ridge_on is not None and not self.ridge(b, Znew, g):
            return None
        return Znew

    def ridge(self, b: _Batch, Znew: np.ndarray, g: np.ndarray) -> bool:
        """The ridge search (``attack_radii``'s ``ridge``): rows whose last boundary step lost loss against their best
        point switch to it; each switched row's next point is the best of ``ridge`` points along the sphere from its
        best point, tangent to the gradient there, at steps ``r / 2^j``, where that beats the best (else it stays
        there and stalls). Changes ``Znew`` in place; False once the attack ends."""
        rows, loss = b.rows, b.loss
        at_best = loss >= self.best[rows]
        self.best_grad[rows[at_best]] = g[at_best]
        lost = loss < self.best[rows] - self.cfg.ridge_drop * np.abs(self.best[rows])
        drop = ~at_best & lost & ~self.ridge_on[rows]
        if np.any(drop):
            np.add.at(self.cycles, self.grp[rows[drop]], 1)
            self.ridge_on[rows[drop]] = True
        on = self.ridge_on[rows]
        if not np.any(on):
            return True
        obj, k, sel = self.objective, self.cfg.ridge, rows[on]
        base, gb, Rr = self.best_z[sel], self.best_grad[sel], self.Rc[sel]
        u = base / np.maximum(np.linalg.norm(base, axis=1, keepdims=True), 1e-300)
        t = gb - np.sum(gb * u, axis=1, keepdims=True) * u
        t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
        steps = Rr / 2.0 ** np.arange(1, k + 1)[None, :]
        pts = to_sphere((base[:, None, :] + steps[:, :, None] * t[:, None, :]).reshape(-1, self.n),
                        np.repeat(Rr, k, axis=0), self.p)
        before = obj.n_rollouts
        out = obj.value(pts)
        lg = np.repeat(self.grp[sel], k)
        self.charge(lg, before)
        self.settle(pts, out.failed, out.loss, lg, "gradient")
        if self.done():
            return False
        ll = out.loss.reshape(-1, k)
        j = ll.argmax(axis=1)
        better = ll[np.arange(len(sel)), j] > self.best[sel] * (1 + self.cfg.stall_rtol) + 1e-300
        cand = pts.reshape(len(sel), k, -1)[np.arange(len(sel)), j]
        idx = np.flatnonzero(on)
        Znew[idx] = np.where(better[:, None], cand, base)
        return True

    def line_search(self, b: _Batch, Znew: np.ndarray, g: np.ndarray, stuck: np.ndarray) -> bool:
        """Stuck rows (the gradient is almost normal to the sphere: the failing set is a thin cone the
        linearisation cannot aim at) search along the sphere, uphill, once per stuck point (a row whose line search
        gains nothing is at a local maximum: not again); a better point replaces the row's in ``Znew``, in place.
        False once the attack ends."""
        obj, lp, rows = self.objective, self.cfg.line_points, b.rows
        before = obj.n_rollouts
        Zl, ll, fl = _sphere_line(obj, b.Za[stuck], g[stuck], self.Rc[rows][stuck], self.p, lp)
        lg = np.repeat(self.grp[rows][stuck], lp)
        self.charge(lg, before)
        self.settle(Zl, fl, ll, lg, "gradient")
        if self.done():
            return False
        k = ll.reshape(-1, lp).argmax(axis=1)
        srow = np.flatnonzero(stuck)
        cand = Zl.reshape(len(srow), lp, -1)[np.arange(len(srow)), k]
        better = ll.reshape(-1, lp)[np.arange(len(srow)), k] > b.loss[srow] * (1 + self.cfg.stall_rtol)
        Znew[srow[better]] = cand[better]
        self.moved_little[rows[srow[better]]] = False
        self.line_done[rows[srow[~better]]] = True
        return True

    def extrapolate_step(self, b: _Batch, Znew: np.ndarray, plain: np.ndarray) -> np.ndarray | None:
        """fd: a step costs n + 1 rollouts, a few value-only ones more are cheap. Where the iteration creeps (a
        linear fixed-point map converging at rate rho moves by (1 - rho) e per step), jump along the step:
        ``Znew + gamma (Znew - Za)`` for gamma in :data:`_EXTRAPOLATE`, back onto the sphere; the best of these and
        ``Znew`` is the next point (Aitken-like; only ever a higher loss than Znew's). None once the attack ends."""
        obj, rows, acc = self.objective, b.rows, self.acc
        Rr = self.Rc[rows]
        cands = [Znew] + ([plain] if acc is not None and np.any(acc.combined[rows]) else []) + [
            to_sphere(plain + gmm * (plain - b.Za), Rr, self.p) for gmm in _EXTRAPOLATE]
        Zc = np.concatenate(cands)
        before = obj.n_rollouts
        cout = obj.value(Zc)
        cg = np.tile(self.grp[rows], len(cands))
        self.charge(cg, before)
        self.settle(Zc, cout.failed, cout.loss, cg, "gradient")
        if self.done():
            return None
        m = len(Znew)
        cl = cout.loss.reshape(len(cands), m)
        pick = np.argmax(cl, axis=0)
        Znew = Zc.reshape(len(cands), m, -1)[pick, np.arange(m)]
        self.known = (rows.copy(), Znew.copy(), cout.take(pick * m + np.arange(m)))
        if acc is not None:
            acc.picked(rows, pick == 0)
        return Znew


def _at_radii(V: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows V (at ``radii[0]``) at every radius, radius-major, and each row's radius index."""
    if radii.size == 1:
        return V, np.zeros(V.shape[0], dtype=int)
    scale = radii / float(radii[0])
    return (np.concatenate([V * s for s in scale]), np.repeat(np.arange(radii.size), V.shape[0]))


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
