"""Outer problem: bisection on the radius, and the sampling check.

:func:`estimate_roa` returns one frozen :class:`ROAEstimate`. The estimate is the largest radius
at which the attack found no failing initial state; it is an estimate, not a certificate. The
bracket ``[r_lo, r_hi]`` and the counterexample found at ``r_hi`` are part of the result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from roa_gym.attack import attack_radii, sample_ball, to_sphere
from roa_gym.closed_loop import ClosedLoop
from roa_gym.config import AttackConfig
from roa_gym.criteria import explain_equilibrium_failure, make_criterion
from roa_gym.gradients import Objective
from roa_gym.specs import norm, norm_label, parse_norm


@dataclass(frozen=True)
class Level:
    """One bisection level: the radius tried, what the attack found there, and the bracket after it.

    ``source`` says what found the failure (``"probe"``, ``"gradient"``; ``"ray"`` and ``"check"`` for the
    line search and the sampling check, recorded as levels of their own); ``grad_max`` is the largest
    gradient norm the level saw (C-coordinates).
    """

    r: float
    found: bool
    best_loss: float
    n_rollouts: int
    iterations: int
    wall_s: float
    grad_max: float = 0.0
    source: str = ""
    r_lo: float = float("nan")
    r_hi: float = float("nan")


@dataclass(frozen=True)
class ROAEstimate:
    """An ROA radius estimate (docs/method.md §3). All arrays are stored as tuples: the object is frozen.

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
        check_r: the radius of the ball the last check sampled (above ``radius`` when the check found
            failures and its budget ran out).
        check_budget, n_check: the check's settings.
        flags: reliability flags, names from :data:`FLAGS` (empty for a clean estimate).
        counterexample_source: what found the counterexample: ``"gradient"``, ``"probe"``, ``"check"``,
            ``"ray"``, ``"invariant"`` (a failing invariant set) or ``"precheck"`` (x_e itself).
        invariant_sets: the failing fixed points and periodic orbits found
            (:class:`roa_gym.invariant.InvariantSet`), nearest first.
        invariant_rollouts, invariant_steps: what their search cost, in k-step rollouts and in steps (not
            in ``n_rollouts``, which counts T-step rollouts).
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
    check_r: float = 0.0
    check_budget: int = 0
    n_check: int = 0
    flags: tuple[str, ...] = ()
    counterexample_source: str = ""
    invariant_sets: tuple = ()
    invariant_rollouts: int = 0
    invariant_steps: int = 0
    config: AttackConfig | None = None
    signals: tuple = ()
    profile: dict = field(default_factory=dict, compare=False)
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def bracket(self) -> tuple[float, float]:
        """``(r_lo, r_hi)``."""
        return (self.r_lo, self.r_hi)

    @property
    def norm_label(self) -> str:
        """``"1"``, ``"2"`` or ``"inf"``."""
        return norm_label(self.p)

    @property
    def criterion(self) -> str:
        """The failure criterion (:mod:`roa_gym.criteria`): the config's; for an estimate written before estimates
        carried their config, ``tail`` where it had a tail_from, else ``terminal``."""
        if self.config is not None:
            return self.config.criterion
        return "tail" if self.tail_from is not None else "terminal"

    @property
    def criterion_label(self) -> str:
        """The criterion with its parameter, e.g. ``"settle(k=20)"``."""
        if self.config is not None:
            return self.config.criterion_label
        return f"tail(t0={self.tail_from})" if self.tail_from is not None else "terminal"

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (infinities as the string "inf")."""
        d = asdict(self)
        d["p"] = self.norm_label
        d["history"] = [asdict(h) for h in self.history]
        d["invariant_sets"] = [s.to_dict() for s in self.invariant_sets]
        d["config"] = None if self.config is None else self.config.to_dict()
        if "batch_sizes" in d["profile"]:  # as JSON writes them (object keys are text): to_dict round-trips
            d["profile"]["batch_sizes"] = {str(k): v for k, v in d["profile"]["batch_sizes"].items()}
        return _jsonable(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ROAEstimate:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["p"] = parse_norm(d["p"])
        d["history"] = tuple(Level(**{k: _from_json_float(v) if k in _LEVEL_FLOATS else v for k, v in h.items()})
                             for h in d.get("history", ()))
        from roa_gym.invariant import InvariantSet

        d["invariant_sets"] = tuple(InvariantSet.from_dict(s) for s in d.get("invariant_sets", ()))
        prof = dict(d.get("profile") or {})
        if "batch_sizes" in prof:  # JSON object keys are text
            prof["batch_sizes"] = {int(k): int(v) for k, v in prof["batch_sizes"].items()}
        d["profile"] = prof
        d["flags"] = tuple(d.get("flags", ()))
        d["signals"] = tuple((str(a), _from_json_float(b)) for a, b in d.get("signals", ()))
        if d.get("config") is not None:  # absent in estimates written before roa_gym 0.2
            d["config"] = AttackConfig(**d["config"])
        d["C"] = tuple(tuple(float(v) for v in row) for row in d["C"])
        for k in ("r_hi", "r_lo", "radius", "r_max", "counterexample_loss", "check_upper95"):
            d[k] = _from_json_float(d.get(k))
        for k in ("counterexample", "best_z"):
            if d.get(k) is not None:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)

    def summary(self) -> str:
        """One line: radius, bracket, cost, check, flags."""
        cap = " (the whole admissible box)" if self.at_cap else ""
        check = (f"check: {self.check_failures}/{self.check_n} fail, <= {self.check_upper95:.3g} at 95%"
                 if self.check_n else "no check")
        flags = f"; flags: {', '.join(self.flags)}" if self.flags else ""
        if self.signals:
            flags += f"; full budget after: {', '.join(a for a, _ in self.signals)}"
        crit = "" if self.criterion == "terminal" else f", criterion={self.criterion_label}"
        return (f"radius {self.radius:.4g}{cap}  [r_lo {self.r_lo:.4g}, r_hi {self.r_hi:.4g}]  "
                f"l{self.norm_label}, T={self.horizon}, delta={self.delta:g}, grad={self.grad}{crit}; "
                f"{self.n_rollouts} rollouts, {self.wall_s:.2f} s; {check}{flags}")

    def explain_flags(self) -> list[str]:
        """``"name: meaning"`` for each flag, with the invariant sets found."""
        out = [f"{f}: {FLAGS.get(f, '')}" for f in self.flags]
        out += [f"  {s.describe()}" for s in self.invariant_sets]
        why = explain_equilibrium_failure(self)
        return out + ([f"  {why}"] if why else [])


_LEVEL_FLOATS = ("r", "best_loss", "wall_s", "grad_max", "r_lo", "r_hi")


def _from_json_float(v: Any) -> float:
    """Inverse of :func:`_jsonable` for one float (None is NaN, "inf" is infinity)."""
    return float("nan") if v is None else float(v)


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


#: Reliability flags an estimate may carry, each with its one-line meaning (the README, "Trust: invariant sets
#: and flags"). A clean estimate carries none.
FLAGS: dict[str, str] = {
    "equilibrium-fails": "x_e itself fails the criterion: radius 0 means 'not stabilised at x_e', not 'a tiny ROA'",
    "invariant-set-found": "a fixed point or periodic orbit away from x_e fails at every T; it bounds r_hi",
    "check-failures": "the sampling check still found failures inside the ball when its rollout budget ran out; "
                      "the radius was lowered below them without a new check",
    "probes-beat-gradients": "random points (probes or check samples) found failures inside a ball the gradient "
                             "attack had cleared: failures there are hard for gradients to reach",
    "flat-loss": "the gradient vanished on the last clean levels (the loss moves by < 1e-3 delta across the ball): "
                 "the horizon may be too long for a gradient attack",
    "stochastic-loop": "the same x0 rolled out twice gave different outcomes: the closed loop is not deterministic",
    "grad-modes-disagree": "autodiff and finite differences ran for the same cell, and one's counterexample lies "
                           "inside the other's ball",
    "isolated-equilibrium": "x_e holds, but a start within 1e-4 of the cap fails: the criterion holds at x_e and not "
                            "around it (x_e's own loss near delta, an unstable x_e, or a loop that jumps with the "
                            "state, as rendered frames do); radius 0 is 'not robust at x_e', not a measured ball",
}

#: What makes the adaptive budget spend the configured one (AttackConfig.budget), each with its meaning; an
#: estimate's ``signals`` name those that fired, with the radius where.
SIGNALS: dict[str, str] = {
    "stochastic-loop": "the same x0 rolled out twice gave different outcomes",
    "probe-beat-warm-start": "a random probe failed at a radius where the last counterexample and best point held",
    "bracket-reopened": "a failure turned up below a radius the attack had cleared",
    "flat-loss": "a clean level's gradient was flat (grad_max * r < 1e-3 delta): gradients cannot see there",
    "check-found": "the sampling check found a failure inside the ball",
}

#: ``grad_max * r < FLAT_LOSS * delta`` on a clean level counts as a vanished gradient.
FLAT_LOSS = 1e-3

#: x_e holds but ``r_hi <= ISOLATED * cap``: the ``isolated-equilibrium`` flag (a failure that close is no ball the
#: search resolved, whatever the system's scale: the cap is the admissible box's).
ISOLATED = 1e-4


def estimate_roa(
    loop: ClosedLoop,
    config: AttackConfig | None = None,
    *,
    C: Any = None,
    warm_start: Any = None,
    progress: Callable[[Level], None] | None = None,
    **settings: Any,
) -> ROAEstimate:
    """Estimate the ROA radius of a closed loop by PGD attacks and bisection on r.

    The bracket invariant holds throughout: ``r_lo < r_hi``, and the reported radius lies below the norm
    of every failing point any rollout of the estimate saw (probes, finite-difference perturbations, line
    points, check samples, invariant sets). A failure found below ``r_lo`` sends ``r_lo`` down to the
    largest clean level below it, and the bisection goes on. The one exception is a failing x_e: then
    radius, ``r_lo`` and ``r_hi`` are all 0 and the estimate carries the ``equilibrium-fails`` flag.

    Args:
        loop: the closed loop (:class:`~roa_gym.closed_loop.TorchClosedLoop` for autodiff, or any
            black-box :class:`~roa_gym.closed_loop.ClosedLoop` for finite differences).
        config: the settings (:class:`~roa_gym.config.AttackConfig`; default its defaults). Keyword settings
            below override it, and are checked there (an unknown one names the nearest known setting).
        C: invertible scaling (n x n, or its diagonal); default from the spec.
        warm_start: a previous :class:`ROAEstimate` or a state x0 to start the search from.
        progress: called with each :class:`Level` as it finishes.

    Settings (fields of :class:`~roa_gym.config.AttackConfig`):
        p: norm of the candidate ball, 1, 2 or inf.
        horizon, delta: T and the failure threshold (defaults from the spec).
        grad: ``"autodiff"``, ``"fd-forward"`` or ``"fd-central"`` (None: autodiff where the loop is
            differentiable, else fd-forward).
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
        line_points: where the update is stuck at a point of the sphere that does not fail, roll out this
            many points uphill along the sphere from it (tangent to the gradient, steps r/4^j) and move to
            the best (0 to skip).
        tail_from: if set, the tail loss ``max_{t >= tail_from} ||d(x_t, x_e)||^2`` (criterion ``tail``).
        criterion, settle_steps, safe_box: the failure criterion and its parameters (:mod:`roa_gym.criteria`):
            ``"terminal"`` (default), ``"settle"``, ``"tail"`` or ``"survival"``.
        r_max: the cap; default the largest ball inside the spec's admissible box.
        n_check: uniform samples inside the final ball for the sampling check (0 to skip).
        check_budget: rollouts the search may spend after the first check, while checks keep finding
            failures: each failing sample becomes the new ``r_hi``, the bisection resumes below it and the
            check reruns. Default ``4 * n_check``; 0 reports the first check as is. When the budget runs
            out with failures still inside, the radius drops below them and the estimate carries the
            ``check-failures`` flag.
        invariant: the invariant-set search (:func:`roa_gym.invariant.find_invariant_sets`) for failing
            fixed points and period-2 orbits before the bisection: ``"auto"`` (on for n <= 100, off under
            ``survival``, where an orbit away from x_e does not fail), True, False, or a dict of that function's
            keyword arguments (on).
        seed: seeds every random draw.
        max_levels: a hard bound on bisection levels (per round of the check).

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
    cfg = (config if config is not None else AttackConfig()).merged(**settings)
    if cfg.grad is None:
        cfg = cfg.merged(grad="autodiff" if hasattr(loop, "torch_loss") else "fd-forward")
    cfg = cfg.resolved(spec)
    p, T, dl, grad, update = cfg.p, cfg.horizon, cfg.delta, cfg.grad, cfg.update
    restarts, probes, steps, n_check = cfg.restarts, cfg.probes, cfg.steps, cfg.n_check
    ray_points, line_points, patience, max_levels = cfg.ray_points, cfg.line_points, cfg.patience, cfg.max_levels
    rtol, eps, alpha, tail_from, seed = cfg.rtol, cfg.eps, cfg.alpha, cfg.tail_from, cfg.seed
    check_budget = cfg.effective_check_budget
    Cm = spec.check_C(C)
    cap = spec.r_max(Cm, p) if cfg.r_max is None else cfg.r_max
    if not (cap > 0 and math.isfinite(cap)):
        raise ValueError(f"expected a finite r_max > 0 (give the spec an admissible box or pass r_max), "
                         f"actual value: {cap!r}")
    inv_opts = _invariant_options(cfg.invariant, spec.n) if cfg.criterion != "survival" else None
    rng = np.random.default_rng(seed)
    crit = make_criterion(cfg, spec)
    obj = Objective(loop, Cm, T, dl, grad=grad, eps=eps, criterion=crit)
    obj.track(p)
    timing0 = loop.timing() if callable(getattr(loop, "timing", None)) else None

    history: list[Level] = []
    flags: list[str] = []
    signals: list[tuple[str, float]] = []  # (signal, radius): what asked for the full budget, where
    r_lo, r_hi = 0.0, math.inf
    cex_z: np.ndarray | None = None
    cex_loss = float("nan")
    cex_phase = ""
    best_z: np.ndarray | None = None
    reopened: set[str] = set()
    reopens = [0]  # how often a failure below r_lo reopened the bracket

    def absorb(extra: tuple[float, np.ndarray, float, str] | None = None) -> None:
        """Take the nearest failing point seen as r_hi; a failure at or below r_lo reopens the bracket."""
        nonlocal r_lo, r_hi, cex_z, cex_loss, cex_phase
        for f in (obj.nearest_failure(), extra):
            if f is not None and f[0] < r_hi:
                r_hi, cex_z, cex_loss, cex_phase = f[0], f[1].copy(), f[2], f[3]
        if r_hi <= r_lo:
            reopened.add(cex_phase)
            reopens[0] += 1
            r_lo = max((h.r for h in history if not h.found and h.r < r_hi), default=0.0)

    # x_e itself, and the same two starts twice: is the loop deterministic, and does x_e hold?
    obj.phase = "precheck"
    zq = sample_ball(rng, 2, spec.n, p, cap)
    if cfg.ksection == "auto":  # two batches, of 1 and of 4: their costs calibrate k-section
        pre = obj.value(np.zeros((1, spec.n)))
        pre4 = obj.value(np.concatenate([zq, zq]))
    else:
        both = obj.value(np.concatenate([np.zeros((1, spec.n)), zq, zq]))
        pre, pre4 = both.take(slice(0, 1)), both.take(slice(1, 5))
    if _differs(pre4.loss[0:2], pre4.loss[2:4]) or np.any(pre4.failed[0:2] != pre4.failed[2:4]):
        flags.append("stochastic-loop")
        signals.append(("stochastic-loop", 0.0))
    inv_sets: tuple = ()
    inv_rollouts = inv_steps = 0
    warm: list[np.ndarray] = []
    hints: list[float] = []
    extra: dict = {}
    if pre.failed[0]:
        flags.append("equilibrium-fails")
        r_hi, cex_z, cex_loss, cex_phase = 0.0, np.zeros(spec.n), float(pre.loss[0]), "precheck"
        # what the rollout from x_e did, so that the scorecard can say why (roa_gym.criteria.explain_...)
        extra["equilibrium"] = {"loss": float(pre.loss[0]), "terminated": bool(pre.terminated[0]),
                                "diverged": bool(pre.diverged[0]), "steps": int(pre.steps[0])}
    else:
        warm, hints = _warm_starts(warm_start, obj, Cm, p, cap)
        if inv_opts is not None:
            from roa_gym.invariant import find_invariant_sets

            found = find_invariant_sets(loop, Cm, p, cap, dl, rng, **inv_opts)
            inv_rollouts, inv_steps = found.n_rollouts, found.n_steps
            if found.sets:
                obj.phase = "invariant"
                zs = obj.to_z(np.asarray([s.x for s in found.sets]))
                out = obj.value(zs)  # does each still fail when rolled out for T? (a saddle may drift off)
                inv_sets = tuple(replace(s, fails_at_T=bool(f)) for s, f in zip(found.sets, out.failed))
                flags.append("invariant-set-found")
                s0 = inv_sets[0]
                absorb((s0.norm, zs[0], s0.loss, "invariant"))
                # seeds for the levels below the nearest set: the set itself and, for a saddle, two
                # steps along its stable manifold (starts there are drawn in towards it)
                warm.append(zs[0][None])
                if s0.kind == "saddle":
                    for sgn in (1.0, -1.0):
                        warm.append((zs[0] + sgn * 0.05 * s0.norm * np.asarray(s0.stable_dirs[0]))[None])
        absorb()
    r_floor = cap * 1e-6
    check_n = check_fail = 0
    check_r = 0.0
    upper = float("nan")
    first_check_at: int | None = None

    def over_budget() -> bool:
        return first_check_at is not None and obj.n_rollouts - first_check_at >= check_budget

    def done() -> bool:
        if r_hi == math.inf:
            return r_lo >= cap
        return r_hi - r_lo <= rtol * r_hi or r_hi <= r_floor

    # a configured budget of at most CHEAP_RESTARTS_MAX restarts is already cheap: the cheap levels would save less
    # than the confirmation at the end costs (measured on the agents-table budget, restarts=2: 1.4x slower)
    adaptive = cfg.budget == "adaptive" and restarts > CHEAP_RESTARTS_MAX
    full = not adaptive or bool(signals)
    verified = 0.0  # the largest radius cleared at the full budget
    verify: float | None = None  # a cleared radius to attack again at the full budget (after an escalation)
    confirmed: float | None = None  # the radius the cheap search closed on, attacked again at the full budget
    per_row = {"autodiff": 1, "fd-forward": spec.n + 1, "fd-central": 2 * spec.n + 1}[grad]
    auto_k = cfg.ksection == "auto"
    k_sec, k_cost = (1, None) if auto_k else (int(cfg.ksection), None)
    k_used: dict[int, int] = {}

    def pick_k() -> int:
        """k for the next pass: the configured one, or chosen from the value batches measured so far."""
        nonlocal k_sec, k_cost
        if auto_k:
            n_starts = (2 if cfg.warm_levels else 0) + max(1, restarts if full else min(restarts, 1))
            k_sec, k_cost = choose_k(obj.value_times, n_starts * per_row)
        return k_sec

    def escalate(signal: str, at: float) -> None:
        nonlocal full, verify
        if not any(s_ == signal for s_, _ in signals):
            signals.append((signal, float(at)))
        if adaptive and not full:
            full = True
            if r_lo > verified and r_lo > 0:
                verify = r_lo

    r = hints.pop(0) if hints else None
    while not (r_hi == 0.0):
        levels = 0
        while (verify is not None or not done()) and levels < max_levels and not over_budget():
            if verify is not None and verify < r_hi:
                radii, verify = [verify], None
            else:
                verify = None
                radii = _next_radii(r_lo, r_hi, cap, hints, pick_k(), r, cfg.bisection)
            k_used[len(radii)] = k_used.get(len(radii), 0) + 1
            levels += 1
            lt = time.perf_counter()
            starts = []
            if cfg.warm_levels or not history:
                starts = list(warm)
                if cex_z is not None:
                    starts.insert(0, cex_z[None])
                if best_z is not None:
                    starts.append(best_z[None])
            res_all = attack_radii(obj, radii, p, rng, restarts=restarts if full else min(restarts, 1), steps=steps,
                                   update=update, alpha=alpha, warm_starts=starts if cfg.warm_levels else None,
                                   patience=patience, probes=probes,
                                   line_points=line_points, extend=EXTEND, accelerate=cfg.accelerate)
            reopens_before = reopens[0]
            for res in res_all:
                if not res.found:
                    r_lo = max(r_lo, res.r)
                    if full:
                        verified = max(verified, res.r)
            absorb()
            wall = (time.perf_counter() - lt) / len(res_all)
            for res in res_all:
                lvl = Level(r=float(res.r), found=res.found, best_loss=float(res.best_loss),
                            n_rollouts=res.n_rollouts, iterations=res.iterations, wall_s=wall, grad_max=res.grad_max,
                            source=res.source, r_lo=float(r_lo), r_hi=float(r_hi))
                history.append(lvl)
                if progress is not None:
                    progress(lvl)
            clean = [x for x in res_all if not x.found]
            found_ = [x for x in res_all if x.found]
            best_z = (max(clean, key=lambda x: x.r).z_best if clean else min(found_, key=lambda x: x.r).z_best)
            # signals that the cheap budget may miss what is there
            if cfg.warm_levels and starts and any(x.source == "probe" for x in found_):
                escalate("probe-beat-warm-start", min(x.r for x in found_ if x.source == "probe"))
            if reopens[0] > reopens_before:
                escalate("bracket-reopened", r_hi)
            # the flat-loss flag's test (the last two clean levels flat), once the bracket has closed: deep inside
            # the ROA a flat loss is what converging looks like, next to r_hi it means the gradients are blind
            flat = _flat_last_levels(history, crit.loss_scale) if done() else []
            if flat:
                escalate("flat-loss", flat[-1].r)
            if found_ and ray_points and cex_z is not None:
                obj.phase = "ray"
                before = obj.n_rollouts
                hit = _ray_search(obj, cex_z, r_lo, r_hi, p, ray_points)
                absorb()
                if hit is not None:
                    history.append(Level(r=float(r_hi), found=True, best_loss=cex_loss,
                                         n_rollouts=obj.n_rollouts - before, iterations=0, wall_s=0.0, source="ray",
                                         r_lo=float(r_lo), r_hi=float(r_hi)))
            r = None
            if adaptive and not full and done() and r_lo > 0 and verify is None:
                # the cheap search has closed the bracket: attack its r_lo once at the configured budget before
                # reporting it (a failure there reopens the bracket, a signal, and the search goes on at that budget)
                full, verify, confirmed = True, r_lo, r_lo
        radius = r_lo
        if not (n_check and radius > 0) or over_budget():
            break
        # Sampling check: uniform draws inside B(radius). A failing draw is a counterexample the attack
        # missed: it becomes r_hi, and (while the budget lasts) the bisection resumes below it. The adaptive
        # budget's first check is n_check / CHEAP_CHECK draws, the full one once a signal has fired.
        obj.phase = "check"
        m_check = int(n_check) if not adaptive or signals else max(1, int(n_check) // CHEAP_CHECK)
        zs = sample_ball(rng, m_check, spec.n, p, radius)
        out = obj.value(zs)
        check_n, check_fail, check_r = m_check, int(out.failed.sum()), float(radius)
        upper = clopper_pearson_upper(check_fail, check_n)
        if first_check_at is None:
            first_check_at = obj.n_rollouts
        if check_fail == 0:
            break
        absorb()
        history.append(Level(r=float(r_hi), found=True, best_loss=cex_loss, n_rollouts=m_check, iterations=0,
                             wall_s=0.0, source="check", r_lo=float(r_lo), r_hi=float(r_hi)))
        escalate("check-found", r_hi)
        if obj.n_rollouts - first_check_at + n_check > check_budget:
            break  # no budget for another check: report this one, below its failures
    radius = r_lo
    if check_fail:
        flags.append("check-failures")
    if reopened & {"probe", "check"}:
        flags.append("probes-beat-gradients")
    if _flat_last_levels(history, crit.loss_scale):
        flags.append("flat-loss")
    if "equilibrium-fails" not in flags and r_hi <= ISOLATED * cap:
        flags.append("isolated-equilibrium")

    cex = None if cex_z is None else tuple(float(v) for v in obj.to_x(cex_z[None])[0])
    wall = time.perf_counter() - t0
    profile = {**obj.profile(), "invariant_rollouts": int(inv_rollouts), "wall_s": wall,
               "levels": int(sum(k_used.values())),
               "radii_per_pass": {str(k): int(v) for k, v in sorted(k_used.items())},
               "budget": "full" if signals or not adaptive else "cheap, confirmed at the full budget"
               if confirmed is not None else "cheap"}
    if k_cost is not None:
        profile["k_calibration"] = k_cost
    timing1 = loop.timing() if timing0 is not None else None
    if timing1 is not None:  # the black-box engine's own split of the simulate time
        profile.update({k: timing1[k] - timing0[k] for k in ("policy_s", "env_s", "render_s") if k in timing1})
    return ROAEstimate(
        radius=float(radius), r_lo=float(r_lo), r_hi=float(r_hi), r_max=float(cap), at_cap=r_hi == math.inf,
        counterexample=cex, counterexample_loss=float(cex_loss), p=p,
        C=tuple(map(tuple, Cm.tolist())), horizon=T, delta=dl, grad=grad, update=update,
        restarts=int(restarts), steps=int(steps), probes=int(probes), ray_points=int(ray_points),
        rtol=float(rtol), eps=float(eps), alpha=float(alpha),
        tail_from=tail_from, seed=int(seed), n_rollouts=int(obj.n_rollouts),
        wall_s=wall, history=tuple(history), check_n=check_n,
        check_failures=check_fail, check_upper95=upper, check_r=check_r,
        best_z=None if best_z is None else tuple(float(v) for v in best_z),
        flags=tuple(f for f in FLAGS if f in flags), counterexample_source=cex_phase,
        invariant_sets=inv_sets, invariant_rollouts=int(inv_rollouts), invariant_steps=int(inv_steps),
        check_budget=int(check_budget), n_check=int(n_check), config=cfg, profile=profile, extra=extra,
        signals=tuple((str(a), float(b)) for a, b in signals),
    )


def _flat_last_levels(history: list[Level], scale: float) -> list[Level]:
    """The flat-loss test: the last two clean levels with gradient steps, where both saw
    ``grad_max * r < FLAT_LOSS * scale``; else (or with none) an empty list."""
    clean = [h for h in history if not h.found and h.iterations > 0][-2:]
    return clean if clean and all(h.grad_max * h.r < FLAT_LOSS * scale for h in clean) else []


def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    """Two rollouts of the same starts disagree beyond float noise (relative 1e-3)."""
    return bool(np.any(np.abs(a - b) > 1e-3 * np.maximum(np.abs(a), np.abs(b)) + 1e-12))


def _invariant_options(invariant: Any, n: int) -> dict | None:
    """Keyword arguments for the invariant-set search, or None when it is off."""
    if isinstance(invariant, dict):
        return dict(invariant)
    if invariant == "auto":
        return {} if n <= 100 else None
    if invariant is True:
        return {}
    if invariant is False or invariant is None:
        return None
    raise ValueError(f"expected invariant 'auto', True, False or a dict of find_invariant_sets options, "
                     f"actual value: {invariant!r}")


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


# Where the bisection splits the bracket. A clean level runs every start for all its steps (and, for finite
# differences, n + 1 rollouts per step), while a failing level stops at its first failure, most often at once
# from the counterexample rescaled: on the smooth benchmarks a clean level costs 10-60x a failing one. So the
# split sits nearer r_hi: fewer expensive clean levels, more cheap failing ones (measured on the cubic,
# n = 2 ... 50, and Yin: SPLIT = 0.65, FIRST_STEP = 0.8 cut the rollouts by a third at fd, with the radius
# within 0.2% of plain bisection; see docs/method.md §2).
SPLIT = 0.65  # the split's position in the log-bracket: r_lo^(1 - SPLIT) * r_hi^SPLIT (0.5 = geometric bisection)
EXTEND = 2  # a level out of steps while its log-loss still accelerates gets up to this many more rounds of steps
FIRST_STEP = 0.8  # with nothing clean known below (r_lo = 0), the next radius is FIRST_STEP * r_hi


def _next_radius(r_lo: float, r_hi: float, cap: float, hints: list[float], bisection: str = "skewed") -> float:
    """The next radius to attack (one per level: bisection).

    Hints (radii from a warm-start estimate) inside the open bracket come first; then: the cap while
    no counterexample is known, ``FIRST_STEP * r_hi`` while nothing clean is known below, and otherwise
    the split ``r_lo^(1 - SPLIT) * r_hi^SPLIT`` (geometric: the tolerance is relative). ``bisection="plain"``: the
    midpoint ``(r_lo + r_hi) / 2`` (the paper's bisection).
    """
    while hints:
        h = hints.pop(0)
        if r_lo < h < r_hi:
            return h
    if r_hi == math.inf:
        return cap  # nothing fails up to r_lo: is the whole box clean? (then done at once)
    if bisection == "plain":
        return 0.5 * (r_lo + r_hi)
    return FIRST_STEP * r_hi if r_lo == 0 else r_lo ** (1 - SPLIT) * r_hi ** SPLIT


def _next_radii(r_lo: float, r_hi: float, cap: float, hints: list[float], k: int, pending: float | None,
                bisection: str = "skewed") -> list[float]:
    """The radii of the next pass, ascending, all inside the open bracket ``(r_lo, r_hi)``.

    k = 1: :func:`_next_radius` (a pending hint first). k > 1 (k-section): with no counterexample yet, k radii up
    to the cap (``cap j / k``); with nothing clean below, ``r_hi j / (k + 1)``; otherwise k points evenly spaced in
    the log-bracket, ``r_lo (r_hi / r_lo)^(j / (k + 1))``. The bracket then shrinks by a factor k + 1 per pass.
    Hints inside the bracket replace the nearest of these.
    """
    if k <= 1:
        if pending is not None and r_lo < pending < r_hi:
            return [pending]
        return [_next_radius(r_lo, r_hi, cap, hints, bisection)]
    j = np.arange(1, k + 1)
    if r_hi == math.inf:
        lo = max(r_lo, 0.0)
        radii = lo + (cap - lo) * j / k
    elif r_lo <= 0:
        radii = r_hi * j / (k + 1)
    else:
        radii = r_lo * (r_hi / r_lo) ** (j / (k + 1))
    radii = list(radii)
    extra = ([pending] if pending is not None else []) + hints
    hints.clear()
    for h in extra:
        if r_lo < h < r_hi:
            i = int(np.argmin([abs(math.log(h / x)) for x in radii]))
            radii[i] = h
    return sorted({float(x) for x in radii if r_lo < x < r_hi or (r_hi == math.inf and x == cap)})


#: The adaptive budget's cheap level (see AttackConfig.budget): one restart beside the warm starts (the probes stay:
#: value-only, one batch per level, and the narrow failing cone of the trust benchmark needs them: with 16 of the
#: 32 the cheap search misses it at seed 0), and a first check of n_check // CHEAP_CHECK draws, until a signal
#: (:data:`SIGNALS`) asks for the configured budget; the radius the cheap search closes on is attacked again at the
#: configured budget before it is reported.
CHEAP_CHECK = 10
CHEAP_RESTARTS_MAX = 2
#: Radii per pass that k-section may choose, and the share of a bisection level's cost that a k-section level
#: pays at its clean radii (the failing radii of a bisection are cheap, those of k-section ride along).
K_CHOICES = (1, 2, 3, 4, 5, 7, 9, 11, 15)
CLEAN_SHARE = 0.55


def choose_k(samples: list[tuple[int, float]], rows: int) -> tuple[int, dict]:
    """Radii per pass for k-section, from the measured cost of a batch against its size.

    ``samples``: ``(batch size, seconds)`` of value-only batches so far (the estimate's first pass rolls out 1 and
    then 4). A linear fit ``a + b B`` of their medians by size prices a pass of ``k * rows`` rollouts (``rows``:
    rollouts per radius per pass), no further than twice the largest batch measured (the fit is not trusted
    beyond what was seen; as larger batches are measured, k may grow). k radii shrink the bracket by k + 1 where
    bisection's levels halve it, and a k-section level pays at its clean radii: the k that minimises
    ``cost(k rows) / (CLEAN_SHARE * log2(k + 1))`` against bisection's ``cost(rows)``, where it gains at least
    10%. Returns k and the fit (``a_s``, ``b_s``, the relative costs by k).

    Example:
        >>> choose_k([(1, 0.010), (4, 0.010), (64, 0.011)], 3)[0]   # a batch costs what one rollout does
        15
        >>> choose_k([(1, 0.010), (4, 0.040), (64, 0.640)], 3)[0]   # cost grows with the batch: bisection
        1
    """
    by: dict[int, list[float]] = {}
    for b_, t_ in samples:
        by.setdefault(int(b_), []).append(float(t_))
    if len(by) < 2 or rows < 1:
        return 1, {"a_s": float("nan"), "b_s": float("nan"), "rows": int(rows), "relative_cost": {}}
    B = np.array(sorted(by), dtype=float)
    t = np.array([float(np.median(by[int(x)])) for x in B])
    b, a = np.polyfit(B, t, 1)
    b = max(float(b), 0.0)
    a = max(float(np.mean(t - b * B)), 1e-9)
    rel = {}
    for k in K_CHOICES:
        if k > 1 and k * rows > 2 * B.max():
            break
        c = a + b * k * rows
        rel[k] = c / (a + b * rows) / (1.0 if k == 1 else CLEAN_SHARE * math.log2(k + 1))
    best = min(rel, key=lambda k: (rel[k], k))
    if rel[best] > 0.9:
        best = 1
    return best, {"a_s": a, "b_s": b, "rows": int(rows), "relative_cost": {str(k): float(v) for k, v in rel.items()}}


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


__all__ = ["ROAEstimate", "Level", "FLAGS", "SIGNALS", "choose_k", "estimate_roa", "clopper_pearson_upper", "to_sphere",
           "flag_disagreement",
           "brackets_conflict"]


def brackets_conflict(lo_a: float, hi_a: float, lo_b: float, hi_b: float, rtol: float) -> bool:
    """Two brackets of the same cell conflict when one's r_lo exceeds the other's r_hi beyond rtol: one
    estimate cleared a ball that holds the other's counterexample."""
    return lo_a > hi_b * (1 + rtol) or lo_b > hi_a * (1 + rtol)


def flag_disagreement(estimates: list[ROAEstimate]) -> list[ROAEstimate]:
    """Add ``grad-modes-disagree`` to estimates of the same cell (norm, C, T, delta, criterion) under different
    gradient modes whose brackets conflict: one's ``r_lo`` exceeds the other's ``r_hi`` (beyond rtol), so
    one mode cleared a ball in which the other holds a counterexample."""
    out = list(estimates)
    for i, a in enumerate(estimates):
        for j, b in enumerate(estimates):
            if j <= i or a.grad == b.grad or (a.p, a.C, a.horizon, a.delta, a.criterion_label) != (
                    b.p, b.C, b.horizon, b.delta, b.criterion_label):
                continue
            if brackets_conflict(a.r_lo, a.r_hi, b.r_lo, b.r_hi, max(a.rtol, b.rtol)):
                for k in (i, j):
                    if "grad-modes-disagree" not in out[k].flags:
                        fl = set(out[k].flags) | {"grad-modes-disagree"}
                        out[k] = replace(out[k], flags=tuple(f for f in FLAGS if f in fl))
    return out
