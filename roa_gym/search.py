"""Outer problem: bisection on the radius, and the sampling check.

:func:`estimate_roa` returns one frozen :class:`ROAEstimate`. The estimate is the largest radius
at which the attack found no failing initial state; it is an estimate, not a certificate. The
bracket ``[r_lo, r_hi]`` and the counterexample found at ``r_hi`` are part of the result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from roa_gym.attack import UPDATES, attack_level, sample_ball, to_sphere
from roa_gym.closed_loop import ClosedLoop
from roa_gym.gradients import Objective, check_grad_mode
from roa_gym.specs import norm, parse_norm


@dataclass(frozen=True)
class Level:
    """One bisection level: the radius tried and what the attack found there."""

    r: float
    found: bool
    best_loss: float
    n_rollouts: int
    iterations: int
    wall_s: float


@dataclass(frozen=True)
class ROAEstimate:
    """An ROA radius estimate (DESIGN §4). All arrays are stored as tuples: the object is frozen.

    Attributes:
        radius: the estimate, equal to ``r_lo``.
        r_lo: largest radius where the attack found nothing.
        r_hi: smallest radius with a counterexample in hand (``inf`` if none: radius is the cap).
        r_max: the cap (largest ball inside the admissible box).
        at_cap: True when no counterexample was found up to ``r_max`` ("the whole admissible box").
        counterexample: failing initial state x0* (absolute coordinates) at ``r_hi``, or None.
        counterexample_loss: its loss.
        p, C, horizon, delta, grad, update, restarts, steps, rtol, eps, alpha, tail_from, seed:
            the settings.
        n_rollouts: rollouts spent (the unit of cost), check included.
        wall_s: wall time of the whole estimate.
        history: per-level :class:`Level` records, in order.
        check_n, check_failures, check_upper95: the sampling check inside ``B(radius)``: number of
            uniform samples, how many failed, and the one-sided 95% Clopper-Pearson upper bound on
            the failing fraction.
        best_z: the highest-loss point of the last level in C-coordinates (warm start for the next
            estimate).
    """

    radius: float
    r_lo: float
    r_hi: float
    r_max: float
    at_cap: bool
    counterexample: tuple[float, ...] | None
    counterexample_loss: float
    p: float
    C: tuple[tuple[float, ...], ...]
    horizon: int
    delta: float
    grad: str
    update: str
    restarts: int
    steps: int
    probes: int
    ray_points: int
    rtol: float
    eps: float
    alpha: float
    tail_from: int | None
    seed: int
    n_rollouts: int
    wall_s: float
    history: tuple[Level, ...] = ()
    check_n: int = 0
    check_failures: int = 0
    check_upper95: float = float("nan")
    best_z: tuple[float, ...] | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def bracket(self) -> tuple[float, float]:
        """``(r_lo, r_hi)``."""
        return (self.r_lo, self.r_hi)

    @property
    def norm_label(self) -> str:
        """``"1"``, ``"2"`` or ``"inf"``."""
        return "inf" if self.p == math.inf else str(int(self.p))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (infinities as the string "inf")."""
        d = asdict(self)
        d["p"] = self.norm_label
        d["history"] = [asdict(h) for h in self.history]
        return _jsonable(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ROAEstimate:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["p"] = parse_norm(d["p"])
        d["history"] = tuple(Level(**h) for h in d.get("history", ()))
        d["C"] = tuple(tuple(float(v) for v in row) for row in d["C"])
        for k in ("r_hi", "r_lo", "radius", "r_max", "counterexample_loss", "check_upper95"):
            d[k] = float(d[k]) if d.get(k) is not None else float("nan")
        for k in ("counterexample", "best_z"):
            if d.get(k) is not None:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)

    def summary(self) -> str:
        """One line: radius, bracket, cost."""
        cap = " (the whole admissible box)" if self.at_cap else ""
        return (f"radius {self.radius:.4g}{cap}  [r_lo {self.r_lo:.4g}, r_hi {self.r_hi:.4g}]  "
                f"l{self.norm_label}, T={self.horizon}, delta={self.delta:g}, grad={self.grad}; "
                f"{self.n_rollouts} rollouts, {self.wall_s:.2f} s; check: {self.check_failures}/"
                f"{self.check_n} fail, <= {self.check_upper95:.3g} at 95%")


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        v = float(v)
        if math.isnan(v):
            return None
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def clopper_pearson_upper(failures: int, n: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound on a binomial proportion (Clopper-Pearson).

    Example:
        >>> round(clopper_pearson_upper(0, 1000), 5)   # the "rule of three": about 3/n
        0.00299
    """
    if n <= 0:
        return float("nan")
    if failures >= n:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(confidence, failures + 1, n - failures))


def estimate_roa(
    loop: ClosedLoop,
    *,
    p: Any = 2,
    C: Any = None,
    horizon: int | None = None,
    delta: float | None = None,
    grad: str = "autodiff",
    update: str = "boundary",
    restarts: int = 4,
    steps: int = 20,
    rtol: float = 2e-3,
    eps: float = 1e-4,
    alpha: float = 0.25,
    patience: int = 3,
    probes: int = 32,
    ray_points: int = 0,
    tail_from: int | None = None,
    r_max: float | None = None,
    n_check: int = 1000,
    seed: int = 0,
    warm_start: Any = None,
    max_levels: int = 60,
    refine: int = 2,
    progress: Callable[[Level], None] | None = None,
) -> ROAEstimate:
    """Estimate the ROA radius of a closed loop by PGD attacks and bisection on r.

    Args:
        loop: the closed loop (:class:`~roa_gym.closed_loop.TorchClosedLoop` for autodiff, or any
            black-box :class:`~roa_gym.closed_loop.ClosedLoop` for finite differences).
        p: norm of the candidate ball, 1, 2 or inf.
        C: invertible scaling (n x n, or its diagonal); default from the spec.
        horizon, delta: T and the failure threshold (defaults from the spec).
        grad: ``"autodiff"``, ``"fd-forward"`` or ``"fd-central"``.
        update: ``"boundary"`` (closed-form step to the sphere) or ``"pgd"``.
        restarts: random starts per level (uniform on the sphere), beside the warm starts.
        steps: gradient steps per level (the attack also stops early, see ``patience``).
        rtol: relative tolerance of the bracket: stop when ``r_hi - r_lo <= rtol * r_hi``.
        eps: finite-difference step, in C-coordinates.
        alpha: pgd step length as a fraction of r.
        patience: stop a level after this many iterations without improvement.
        probes: random points (on the sphere and inside the ball) rolled out per level before the
            gradient steps; the best of them seed the restarts (0: plain random starts on the sphere).
        ray_points: after a level that found a counterexample, roll out 2 x this many points along
            its ray, between r_lo and its radius, in two value-only batches; the nearest failing one
            tightens r_hi (0 to skip).
        tail_from: if set, the tail loss ``max_{t >= tail_from} ||d(x_t, x_e)||^2``.
        r_max: the cap; default the largest ball inside the spec's admissible box.
        n_check: uniform samples inside the final ball for the sampling check (0 to skip).
        seed: seeds every random draw.
        warm_start: a previous :class:`ROAEstimate` or a state x0 to start the search from.
        max_levels: a hard bound on bisection levels (per refinement round).
        refine: how many times a failure found by the sampling check may reopen the bisection below
            it (the check then reruns); 0 reports the check as is.
        progress: called with each :class:`Level` as it finishes.

    Returns:
        The frozen :class:`ROAEstimate`.

    Example:
        >>> from roa_gym.systems import CubicSystem
        >>> sys = CubicSystem.random(2, seed=0)
        >>> est = estimate_roa(sys.closed_loop(), n_check=0)
        >>> abs(est.radius / sys.r_star - 1) < 0.01
        True
    """
    t0 = time.perf_counter()
    spec = loop.spec
    p = parse_norm(p)
    Cm = spec.check_C(C)
    T = spec.horizon if horizon is None else horizon
    if isinstance(T, bool) or int(T) != T or int(T) < 1:
        raise ValueError(f"expected horizon T >= 1, actual value: {horizon!r}")
    T = int(T)
    dl = spec.delta if delta is None else float(delta)
    if not (dl > 0 and math.isfinite(dl)):
        raise ValueError(f"expected delta > 0, actual value: {delta!r}")
    check_grad_mode(grad)
    if update not in UPDATES:
        raise ValueError(f"expected update in {UPDATES}, actual value: {update!r}")
    if int(restarts) < 0:
        raise ValueError(f"expected restarts >= 0, actual value: {restarts!r}")
    if int(probes) < 0:
        raise ValueError(f"expected probes >= 0, actual value: {probes!r}")
    if int(steps) < 0:
        raise ValueError(f"expected steps >= 0, actual value: {steps!r}")
    if not 0 < rtol < 1:
        raise ValueError(f"expected 0 < rtol < 1, actual value: {rtol!r}")
    tail_from = spec.tail_from if tail_from is None else tail_from
    if tail_from is not None and not 1 <= int(tail_from) <= T:
        raise ValueError(f"expected 1 <= tail_from <= T={T}, actual value: {tail_from!r}")
    cap = spec.r_max(Cm, p) if r_max is None else float(r_max)
    if not (cap > 0 and math.isfinite(cap)):
        raise ValueError(f"expected a finite r_max > 0 (give the spec an admissible box or pass r_max), "
                         f"actual value: {cap!r}")
    rng = np.random.default_rng(seed)
    obj = Objective(loop, Cm, T, dl, grad=grad, eps=eps, tail_from=tail_from)

    warm, hints = _warm_starts(warm_start, obj, Cm, p, cap)

    history: list[Level] = []
    r_lo, r_hi = 0.0, math.inf
    cex_z: np.ndarray | None = None
    cex_loss = float("nan")
    best_z: np.ndarray | None = None
    r_floor = cap * 1e-6
    r = hints.pop(0) if hints else cap
    check_n = check_fail = 0
    upper = float("nan")
    rounds = 0
    levels = 0
    while True:
        while levels < max_levels:
            levels += 1
            lt = time.perf_counter()
            starts = list(warm)
            if cex_z is not None:
                starts.insert(0, cex_z[None])
            if best_z is not None:
                starts.append(best_z[None])
            res = attack_level(obj, r, p, rng, restarts=restarts, steps=steps, update=update, alpha=alpha,
                               warm_starts=starts, patience=patience, probes=probes)
            lvl = Level(r=float(r), found=res.found, best_loss=float(res.best_loss), n_rollouts=res.n_rollouts,
                        iterations=res.iterations, wall_s=time.perf_counter() - lt)
            history.append(lvl)
            if progress is not None:
                progress(lvl)
            best_z = res.z_best
            if res.found:
                r_hi, cex_z, cex_loss = float(norm(res.z_fail[None], p, axis=1)[0]), res.z_fail, res.fail_loss
                if ray_points:
                    hit = _ray_search(obj, res.z_fail, r_lo, r_hi, p, ray_points)
                    if hit is not None and hit[0] < r_hi:
                        r_hi, cex_z, cex_loss = hit
                        history.append(Level(r=float(r_hi), found=True, best_loss=cex_loss,
                                             n_rollouts=2 * ray_points, iterations=0, wall_s=0.0))
            else:
                r_lo = r
            if r_hi == math.inf and r_lo >= cap:  # no counterexample up to the cap
                break
            if r_hi - r_lo <= rtol * r_hi or r_hi <= r_floor:
                break
            r = _next_radius(r_lo, r_hi, cap, hints)
        radius = r_lo
        check_n = check_fail = 0
        upper = float("nan")
        if not (n_check and radius > 0):
            break
        # Sampling check: uniform draws inside B(radius). A failing draw is a counterexample the
        # attack missed; with refine > 0 it becomes the new r_hi and the bisection resumes below it.
        zs = sample_ball(rng, int(n_check), spec.n, p, radius)
        out = obj.value(zs)
        check_n, check_fail = int(n_check), int(out.failed.sum())
        upper = clopper_pearson_upper(check_fail, check_n)
        if check_fail == 0 or rounds >= refine:
            break
        rounds += 1
        nz = norm(zs, p, axis=1)
        k = int(np.argmin(np.where(out.failed, nz, np.inf)))
        r_hi, cex_z, cex_loss = float(nz[k]), zs[k].copy(), float(out.loss[k])
        history.append(Level(r=r_hi, found=True, best_loss=cex_loss, n_rollouts=int(n_check), iterations=0,
                             wall_s=0.0))
        below = [h.r for h in history if not h.found and h.r < r_hi]
        r_lo = max(below, default=0.0)
        if r_hi - r_lo <= rtol * r_hi or r_hi <= r_floor:
            radius = r_lo
            break
        r = _next_radius(r_lo, r_hi, cap, hints)
        levels = 0

    cex = None if cex_z is None else tuple(float(v) for v in obj.to_x(cex_z[None])[0])
    return ROAEstimate(
        radius=float(radius), r_lo=float(r_lo), r_hi=float(r_hi), r_max=float(cap), at_cap=r_hi == math.inf,
        counterexample=cex, counterexample_loss=float(cex_loss), p=p,
        C=tuple(tuple(float(v) for v in row) for row in Cm), horizon=T, delta=dl, grad=grad, update=update,
        restarts=int(restarts), steps=int(steps), probes=int(probes), ray_points=int(ray_points),
        rtol=float(rtol), eps=float(eps), alpha=float(alpha),
        tail_from=tail_from, seed=int(seed), n_rollouts=int(obj.n_rollouts),
        wall_s=time.perf_counter() - t0, history=tuple(history), check_n=check_n,
        check_failures=check_fail, check_upper95=upper,
        best_z=None if best_z is None else tuple(float(v) for v in best_z),
    )


def _ray_search(obj: Objective, z_fail: np.ndarray, r_lo: float, r_up: float, p: float,
                k: int) -> tuple[float, np.ndarray, float] | None:
    """The nearest failing point on the ray through a counterexample, between r_lo and its radius r_up.

    Two value-only batches of k points each: a uniform grid on (r_lo, r_up], then a uniform grid
    between the first failing radius and the grid point below it (resolution (r_up - r_lo) / k^2).
    """
    nz = float(norm(z_fail[None], p, axis=1)[0])
    if nz <= 0 or not r_up > r_lo:
        return None
    u = z_fail / nz
    lo, hi, best = r_lo, r_up, None
    for _ in range(2):
        radii = lo + (hi - lo) * np.arange(1, k + 1) / k
        out = obj.value(radii[:, None] * u[None])
        if not np.any(out.failed):
            break
        j = int(np.argmax(out.failed))
        best = (float(radii[j]), radii[j] * u, float(out.loss[j]))
        lo, hi = (radii[j - 1] if j > 0 else lo), radii[j]
    return best


def _next_radius(r_lo: float, r_hi: float, cap: float, hints: list[float]) -> float:
    """The next radius to attack.

    Hints (radii from a warm-start estimate) inside the open bracket come first; then: double up to
    the cap while no counterexample is known, halve while nothing is known below, and otherwise
    bisect geometrically (the tolerance is relative).
    """
    while hints:
        h = hints.pop(0)
        if r_lo < h < r_hi:
            return h
    if r_hi == math.inf:
        return min(2 * r_lo, cap)
    return r_hi / 2 if r_lo == 0 else math.sqrt(r_lo * r_hi)


def _warm_starts(warm_start: Any, obj: Objective, Cm: np.ndarray, p: float,
                 cap: float) -> tuple[list[np.ndarray], list[float]]:
    """Starting points (C-coordinates) and radius hints from a warm start.

    ``warm_start`` may be an :class:`ROAEstimate`, a list of them (for example the same agent's
    estimate under another norm), or an initial state x0. From an estimate come its counterexample
    and best point as starting points, and as radius hints (tried first, descending) the norm of its
    counterexample in the current metric and, when its norm and C match, its bracket. The closed loop
    may have changed since (a callback during training), so nothing is taken as known: each hint is
    attacked like any other radius, and a still-valid counterexample fails at once.
    """
    spec = obj.spec
    warm: list[np.ndarray] = []
    hints: list[float] = []
    items = warm_start if isinstance(warm_start, (list, tuple)) and warm_start and all(
        isinstance(e, ROAEstimate) for e in warm_start) else [warm_start]
    for e in items:
        if e is None:
            continue
        if not isinstance(e, ROAEstimate):
            warm.append(obj.to_z(spec.validate_state(e)[None]))
            continue
        if e.counterexample is not None:
            zc = obj.to_z(np.asarray(e.counterexample, float)[None])
            warm.append(zc)
            hints.append(float(norm(zc, p, axis=1)[0]))
        if e.best_z is not None:
            Cp = np.asarray(e.C, float)
            if Cp.shape == Cm.shape:
                xb = spec.xe + np.linalg.solve(Cp, np.asarray(e.best_z, float))
                warm.append(obj.to_z(xb[None]))
        if e.p == p and np.allclose(np.asarray(e.C, float), Cm):
            hints += [v for v in (e.r_hi, e.r_lo) if math.isfinite(v)]
    hints = sorted({h for h in hints if 0 < h <= cap}, reverse=True)
    return warm, hints


__all__ = ["ROAEstimate", "Level", "estimate_roa", "clopper_pearson_upper", "to_sphere"]
