"""Outer problem: bisection on the radius, and the sampling check.

:func:`estimate_roa` returns one frozen :class:`ROAEstimate`. The estimate is the largest radius
at which the attack found no failing initial state; it is an estimate, not a certificate. The
bracket ``[r_lo, r_hi]`` and the counterexample found at ``r_hi`` are part of the result.

:func:`estimate_roa` is the keyword convenience: it builds the :class:`~roa_gym.config.AttackConfig` and runs
:class:`ROASearch`, the search itself, whose named steps (precheck, seed, bisect, level, check, result) read and
change one explicit :class:`SearchState` (the bracket, the counterexample, the history, flags and signals, and the
check's and the budget's state). ``evaluations/benchmarks/estimate_identity.py`` checks that a change to the search
leaves every estimate's bits where they were.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from roa_gym.attack import RIDGE_DROP, attack_radii, sample_ball, to_sphere
from roa_gym.closed_loop import ClosedLoop, resolve_grad
from roa_gym.config import EFFECTIVE, AttackConfig
from roa_gym.criteria import explain_equilibrium_failure, inner_radius, make_criterion
from roa_gym.gradients import Objective
from roa_gym.invariant import InvariantSet, find_invariant_sets
from roa_gym.specs import norm, norm_label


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


#: The settings an estimate exposes as attributes: read-only views of its :class:`~roa_gym.config.AttackConfig`
#: (the names its JSON has always carried beside the config).
SETTING_VIEWS = ("p", "horizon", "delta", "grad", "update", "restarts", "steps", "probes", "ray_points", "rtol", "eps",
                 "alpha", "tail_from", "seed", "check_budget", "n_check")


def _setting(name: str) -> property:
    """A read-only attribute of :class:`ROAEstimate` that reads its config."""
    if name in EFFECTIVE:
        view = "effective_" + name
        return property(lambda self: getattr(self.config, view),
                        doc=f"The ``{name}`` the search ran (AttackConfig.{view}: its default resolved).")
    return property(lambda self: getattr(self.config, name), doc=f"The config's ``{name}`` (AttackConfig.{name}).")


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
        C: the scaling (n x n, as rows).
        n_rollouts: rollouts spent (the unit of cost), check included.
        wall_s: wall time of the whole estimate.
        config: the settings, the one place they are stored (:class:`~roa_gym.config.AttackConfig`, resolved:
            horizon, delta, the gradient mode and the criterion's parameter filled in). ``p``, ``horizon``,
            ``delta``, ``grad``, ``update``, ``restarts``, ``steps``, ``probes``, ``ray_points``, ``rtol``, ``eps``,
            ``alpha``, ``tail_from``, ``seed``, ``n_check`` and ``check_budget`` (the effective one) read it
            (:data:`SETTING_VIEWS`); to change one, replace the config:
            ``dataclasses.replace(est, config=est.config.merged(horizon=10))``.
        history: per-level :class:`Level` records, in order.
        check_n, check_failures, check_upper95: the sampling check inside ``B(radius)``: number of
            uniform samples, how many failed, and the one-sided 95% Clopper-Pearson upper bound on
            the failing fraction.
        best_z: the highest-loss point of the last level in C-coordinates (warm start for the next
            estimate).
        check_r: the radius of the ball the last check sampled (above ``radius`` when the check found
            failures and its budget ran out).
        flags: reliability flags, names from :data:`FLAGS` (empty for a clean estimate).
        counterexample_source: what found the counterexample: ``"gradient"``, ``"probe"``, ``"check"``,
            ``"ray"``, ``"invariant"`` (a failing invariant set) or ``"precheck"`` (x_e itself).
        invariant_sets: the failing fixed points and periodic orbits found
            (:class:`roa_gym.invariant.InvariantSet`), nearest first.
        invariant_rollouts, invariant_steps: what their search cost, in k-step rollouts and in steps (not
            in ``n_rollouts``, which counts T-step rollouts).
        signals: ``(signal, radius)`` for each :data:`SIGNALS` entry that fired, in order.
        profile: where the rollouts and the time went (not compared).
        extra: what else the estimate knows (``"equilibrium"``: the rollout from a failing x_e; not compared).
    """

    radius: float
    r_lo: float
    r_hi: float
    r_max: float
    at_cap: bool
    counterexample: tuple[float, ...] | None
    counterexample_loss: float
    C: tuple[tuple[float, ...], ...]
    n_rollouts: int
    wall_s: float
    config: AttackConfig
    history: tuple[Level, ...] = ()
    check_n: int = 0
    check_failures: int = 0
    check_upper95: float = float("nan")
    best_z: tuple[float, ...] | None = None
    check_r: float = 0.0
    flags: tuple[str, ...] = ()
    counterexample_source: str = ""
    invariant_sets: tuple = ()
    invariant_rollouts: int = 0
    invariant_steps: int = 0
    signals: tuple = ()
    profile: dict = field(default_factory=dict, compare=False)
    extra: dict = field(default_factory=dict, compare=False)

    p = _setting("p")
    horizon = _setting("horizon")
    delta = _setting("delta")
    grad = _setting("grad")
    update = _setting("update")
    restarts = _setting("restarts")
    steps = _setting("steps")
    probes = _setting("probes")
    ray_points = _setting("ray_points")
    rtol = _setting("rtol")
    eps = _setting("eps")
    alpha = _setting("alpha")
    tail_from = _setting("tail_from")
    seed = _setting("seed")
    check_budget = _setting("check_budget")
    n_check = _setting("n_check")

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
        """The failure criterion (:mod:`roa_gym.criteria`): the config's (for an estimate written before estimates
        carried their config, rebuilt from its fields: ``tail`` where it had a tail_from, else ``terminal``)."""
        return self.config.criterion

    @property
    def criterion_label(self) -> str:
        """The criterion with its parameter, e.g. ``"settle(k=20)"``."""
        return self.config.criterion_label

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (infinities as the string "inf"): the fields and, beside the config, the settings
        of :data:`SETTING_VIEWS` (the keys this JSON has always had, in the same order: readers rely on them)."""
        d = asdict(self)
        d.update({k: getattr(self, k) for k in SETTING_VIEWS})
        d["p"] = self.norm_label
        d["history"] = [asdict(h) for h in self.history]
        d["invariant_sets"] = [s.to_dict() for s in self.invariant_sets]
        d["config"] = self.config.to_dict()
        if "batch_sizes" in d["profile"]:  # as JSON writes them (object keys are text): to_dict round-trips
            d["profile"]["batch_sizes"] = {str(k): v for k, v in d["profile"]["batch_sizes"].items()}
        return jsonable({k: d[k] for k in _JSON_KEYS})

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ROAEstimate:
        """Inverse of :meth:`to_dict`; also reads estimates written before they carried a config (the config is
        then rebuilt from their settings, as :func:`_legacy_config` says)."""
        d = dict(d)
        flat = {k: d.pop(k) for k in SETTING_VIEWS if k in d}
        d["config"] = AttackConfig(**d["config"]) if d.get("config") is not None else _legacy_config(flat)
        d["history"] = tuple(Level(**{k: _from_json_float(v) if k in _LEVEL_FLOATS else v for k, v in h.items()})
                             for h in d.get("history", ()))
        d["invariant_sets"] = tuple(InvariantSet.from_dict(s) for s in d.get("invariant_sets", ()))
        prof = dict(d.get("profile") or {})
        if "batch_sizes" in prof:  # JSON object keys are text
            prof["batch_sizes"] = {int(k): int(v) for k, v in prof["batch_sizes"].items()}
        d["profile"] = prof
        d["flags"] = tuple(d.get("flags", ()))
        d["signals"] = tuple((str(a), _from_json_float(b)) for a, b in d.get("signals", ()))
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
        out = [f"{f}: {FLAGS.get(f, '')}" + (_flat_reading(self) if f == "flat-loss" else "") for f in self.flags]
        out += [f"  {s.describe()}" for s in self.invariant_sets]
        why = explain_equilibrium_failure(self)
        return out + ([f"  {why}"] if why else [])


#: The keys of :meth:`ROAEstimate.to_dict`, in their order (that of the fields before the settings became views of
#: the config: a rewritten scorecard reads as before).
_JSON_KEYS = ("radius", "r_lo", "r_hi", "r_max", "at_cap", "counterexample", "counterexample_loss", "p", "C",
              "horizon", "delta", "grad", "update", "restarts", "steps", "probes", "ray_points", "rtol", "eps", "alpha",
              "tail_from", "seed", "n_rollouts", "wall_s", "history", "check_n", "check_failures", "check_upper95",
              "best_z", "check_r", "check_budget", "n_check", "flags", "counterexample_source", "invariant_sets",
              "invariant_rollouts", "invariant_steps", "config", "signals", "profile", "extra")


def _flat_reading(est: ROAEstimate) -> str:
    """Which reading of ``flat-loss`` this estimate's bracket gives: nothing failed up to the cap, or a counterexample
    lies just past the radius, which only random points may have found."""
    if est.at_cap:
        return " (here: nothing failed up to the cap, so no sign of blindness: the loop converges well inside the box)"
    src = est.counterexample_source or "none"
    return (f" (here: a counterexample at r_hi = {est.r_hi:.4g}, found by {src}: the gradients were blind next to "
            f"it)")


def _legacy_config(flat: dict[str, Any]) -> AttackConfig:
    """The config of an estimate written before estimates carried one, from its settings (those it has; the
    rest at their defaults, as :func:`roa_gym.leaderboard.estimate_config` rebuilds it): a ``tail_from`` names the
    ``tail`` criterion, its ``check_budget`` is the effective one."""
    return AttackConfig(**{k: v for k, v in flat.items() if k in SETTING_VIEWS})


_LEVEL_FLOATS = ("r", "best_loss", "wall_s", "grad_max", "r_lo", "r_hi")


def _from_json_float(v: Any) -> float:
    """Inverse of :func:`jsonable` for one float (None is NaN, "inf" is infinity)."""
    return float("nan") if v is None else float(v)


def jsonable(v):
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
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


#: Reliability flags an estimate may carry, each with its one-line meaning (the user guide, docs/guide.md, "Trust:
#: invariant sets and flags"). A clean estimate carries none.
FLAGS: dict[str, str] = {
    "equilibrium-fails": "x_e itself fails the criterion: radius 0 means 'not stabilised at x_e', not 'a tiny ROA'",
    "invariant-set-found": "a fixed point or periodic orbit away from x_e fails at every T; it bounds r_hi",
    "check-failures": "the sampling check still found failures inside the ball when its rollout budget ran out; "
                      "the radius was lowered below them without a new check",
    "probes-beat-gradients": "random points (probes or check samples) found failures inside a ball the gradient "
                             "attack had cleared: failures there are hard for gradients to reach",
    "flat-loss": "the gradient vanished on the last clean levels (the loss moves by < 1e-3 delta across the ball). "
                 "With nothing failing up to the cap (the whole box) that is what a loop converging well inside it "
                 "looks like; next to a counterexample it means the gradients were blind there and only the probes "
                 "and the check searched (a horizon too long for a gradient attack)",
    "stochastic-loop": "the same x0 rolled out twice gave different outcomes: the closed loop is not deterministic",
    "grad-modes-disagree": "autodiff and finite differences ran for the same cell, and one's counterexample lies "
                           "inside the other's ball",
    "seeds-disagree": "the same agent and cell ran under other seeds, and one seed's counterexample lies inside "
                      "another's ball: the radius depends on the seed (a thin, scattered failing set that each seed's "
                      "attack reaches in a different place); the smallest r_hi of them bounds every seed's radius",
    "isolated-equilibrium": "x_e holds, but a start within 1e-4 of the cap fails: the criterion holds at x_e and not "
                            "around it (x_e's own loss near delta, an unstable x_e, or a loop that jumps with the "
                            "state, as rendered frames do); radius 0 is 'not robust at x_e', not a measured ball",
    "attack-cycled": "the boundary update jumped downhill from a start's best point (the gradient pointed across a "
                     "thin ridge of the loss: one step overshooting a box face in a narrow window of directions, a "
                     "narrow failing cone, or a loss that jumps, as with discrete actions or rendered frames); the "
                     "ridge search took over there (and, under survival, the later levels ran twice the probes): "
                     "where the failing set is that thin, the estimate is fragile",
    "probes-only": "survival: the counterexample bounding the radius came from random points (probes or check "
                   "samples), and the gradient attack alone, run again 2% beyond it, found no failure: a thin "
                   "failing set that random points hit by chance, so r_hi and the radius depend on the seed. A clean "
                   "sampling "
                   "check does not rule such a set out: n samples miss a failing share f of the ball with "
                   "probability (1 - f)^n (f = 3.5e-4, n = 1000: 0.70)",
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

#: The largest cap the search takes: beyond it, the squared norm of a point on the sphere overflows float64 (n r^2 >
#: 1.8e308) and the sphere's points collapse to x_e (measured: ``r_max=1e200`` returned radius 1e200, r_hi = inf).
R_MAX_LIMIT = 1e150

#: The attack's ridge search (the defaults of AttackConfig's ``ridge_points``, and the drops that start it), where the
#: boundary update jumps across a thin ridge of the loss (attack_radii's
#: ``ridge``: points per start and iteration, at steps r/2 ... r/2^points along the sphere; ``ridge_drop``: the share
#: of a start's best loss a boundary step must lose for it to take over). Survival: 12 points and 0.02 (the thin
#: arcs' windows are 2e-3 rad wide, and the max-type loss jumps at their box faces). The other criteria: 6 points and
#: 0.3, measured on the narrow failing cone over 10 seeds (evaluations/benchmarks/attack_candidates.py): without the
#: ridge search 3 seeds end more than 1% above the truth (worst 1.116); with 6 points at 0.3 none (worst 1.002), as
#: with 12 points at 0.87x their rollouts (4 points, down to r/16 only: 3 seeds again); at 0.5, one seed (1.019); at
#: 0.02 the smooth cubic loops' ordinary overshoots set it off too (n = 20: up to 1.6x the rollouts, same radii).
RIDGE_POINTS = 12
RIDGE_DROP_SURVIVAL = RIDGE_DROP
RIDGE_POINTS_OTHER = 6
RIDGE_DROP_OTHER = 0.3

#: ``probes-only``: the gradient attack alone finds no failure at ``(1 + PROBES_ONLY_GAP) r_hi``.
PROBES_ONLY_GAP = 0.02
#: the confirmation's budget (at most: the configured restarts and steps where smaller); a broad failing set fails at
#: its first batch (4 rollouts on the survival cases of estimate_identity.py)
CONFIRM_RESTARTS, CONFIRM_STEPS = 4, 10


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

    The keyword convenience over :class:`ROASearch`: it builds the config (``config`` with the keyword settings
    merged in) and runs the search. The bracket invariant holds throughout: ``r_lo < r_hi``, and the reported
    radius lies below the norm of every failing point any rollout of the estimate saw (probes, finite-difference
    perturbations, line points, check samples, invariant sets). A failure found below ``r_lo`` sends ``r_lo`` down
    to the largest clean level below it, and the bisection goes on. The one exception is a failing x_e: then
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
        update: ``"auto"`` (default: ``"pgd"`` for the linf ball, ``"boundary"`` otherwise), ``"boundary"``
            (closed-form step to the sphere; on the linf ball always a vertex of the cube) or ``"pgd"``.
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
        ridge_points: where a boundary step lost much of a start's best loss (it jumped across a thin ridge of the
            loss), the start goes back to its best point and climbs by the best of this many points along the sphere
            (None: the criterion's, :data:`RIDGE_POINTS` under ``survival``, :data:`RIDGE_POINTS_OTHER` otherwise;
            0 to skip).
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
            keyword arguments (on, as given). Where the policy's input remembers more than the state (the loop's
            ``observation_memory``), ``"auto"`` and True search only what the memory keeps: fixed points behind a
            frame stack that a reset fills with its first frame (the pixel tasks'), nothing behind a zero-padded
            stack or a stateful policy.
        seed: seeds every random draw.
        max_levels: a hard bound on bisection levels (per round of the check).

    Returns:
        The frozen :class:`ROAEstimate`.

    Example:
        >>> from roa_gym.systems import CubicSystem
        >>> sys = CubicSystem.random(2, seed=0)
        >>> est = estimate_roa(sys.closed_loop(), n_check=0, restarts=1, invariant=False)  # a small budget
        >>> abs(est.radius / sys.r_star - 1) < 0.01
        True
    """
    cfg = (config if config is not None else AttackConfig()).merged(**settings)
    return ROASearch(loop, cfg, C=C, warm_start=warm_start, progress=progress).run()


@dataclass
class CheckState:
    """The sampling check's state (the last check's draw, and where its budget started).

    Attributes:
        n, failures: samples of the last check and how many failed.
        r: the radius of the ball it sampled.
        upper95: the Clopper-Pearson bound of its failing fraction.
        first_at: rollouts spent when the first check ended (the check budget counts from there), None before.
    """

    n: int = 0
    failures: int = 0
    r: float = 0.0
    upper95: float = float("nan")
    first_at: int | None = None


@dataclass
class BudgetState:
    """The adaptive budget (AttackConfig.budget) and k-section (AttackConfig.ksection) as the search goes.

    Attributes:
        adaptive: the adaptive budget is on (and the configured restarts exceed :data:`CHEAP_RESTARTS_MAX`).
        full: levels run at the configured budget (always, unless adaptive; after a signal, if adaptive).
        verified: the largest radius cleared at the full budget.
        verify: a cleared radius to attack again at the full budget (after an escalation), or None.
        confirmed: the radius the cheap search closed on, attacked again at the full budget, or None.
        k, k_cost: radii per pass, and :func:`choose_k`'s fit where ``ksection="auto"`` chose it.
        k_used: passes by their number of radii.
    """

    adaptive: bool = False
    full: bool = True
    verified: float = 0.0
    verify: float | None = None
    confirmed: float | None = None
    k: int = 1
    k_cost: dict | None = None
    k_used: dict[int, int] = field(default_factory=dict)


@dataclass
class SearchState:
    """Everything one estimate changes as it runs (:class:`ROASearch`'s state), in one place.

    Attributes:
        r_lo, r_hi: the bracket (``r_lo < r_hi`` but for a failing x_e, where both are 0).
        cex_z, cex_loss, cex_source: the counterexample at ``r_hi`` (C-coordinates), its loss, what found it.
        best_z: the best point of the last level (C-coordinates).
        history: the levels so far; flags, signals: what the estimate will carry (:data:`FLAGS`, :data:`SIGNALS`).
        reopened, reopens: what found failures at or below ``r_lo``, and how often that reopened the bracket.
        warm, hints, pending: starting points (C-coordinates) and radius hints from the warm start and the invariant
            sets; the hint the first pass attacks.
        invariant_sets, invariant_rollouts, invariant_steps: the failing invariant sets and what finding them cost.
        extra: the estimate's ``extra``.
        check, budget: the sampling check's state and the budget's.
        cycles: downhill boundary jumps so far (the attack's ``cycles``: the ``attack-cycled`` flag; under survival,
            once there are any, each later level runs twice the configured probes).
    """

    r_lo: float = 0.0
    r_hi: float = math.inf
    cex_z: np.ndarray | None = None
    cex_loss: float = float("nan")
    cex_source: str = ""
    best_z: np.ndarray | None = None
    history: list[Level] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    signals: list[tuple[str, float]] = field(default_factory=list)
    reopened: set[str] = field(default_factory=set)
    reopens: int = 0
    warm: list[np.ndarray] = field(default_factory=list)
    hints: list[float] = field(default_factory=list)
    pending: float | None = None
    invariant_sets: tuple = ()
    invariant_rollouts: int = 0
    invariant_steps: int = 0
    extra: dict = field(default_factory=dict)
    check: CheckState = field(default_factory=CheckState)
    budget: BudgetState = field(default_factory=BudgetState)
    cycles: int = 0

    def take(self, failure: tuple[float, np.ndarray, float, str] | None) -> None:
        """A failing point ``(radius, z, loss, source)`` below ``r_hi`` becomes the counterexample."""
        if failure is not None and failure[0] < self.r_hi:
            r, z, loss, source = failure
            self.r_hi, self.cex_z, self.cex_loss, self.cex_source = r, z.copy(), loss, source

    def reopen_if_crossed(self) -> None:
        """A failure at or below ``r_lo`` sends ``r_lo`` down to the largest clean level below ``r_hi``."""
        if self.r_hi <= self.r_lo:
            self.reopened.add(self.cex_source)
            self.reopens += 1
            self.r_lo = max((h.r for h in self.history if not h.found and h.r < self.r_hi), default=0.0)


class ROASearch:
    """One ROA estimate: the search of :func:`estimate_roa` as named steps around an explicit :class:`SearchState`.

    ``ROASearch(loop, config, C=..., warm_start=..., progress=...).run()`` is the core; :func:`estimate_roa` is its
    keyword convenience. The constructor takes a whole :class:`~roa_gym.config.AttackConfig` and no loose settings;
    it resolves it against the loop's spec (the gradient mode where it is None, then horizon, delta and the
    criterion's parameter: resolving twice changes nothing), checks C and the cap, and builds the objective: an
    invalid setting fails here, before any rollout. :meth:`run` then takes the steps, each a method:

    1. :meth:`precheck`: x_e, and two starts rolled out twice (is the loop deterministic, does x_e hold?);
    2. :meth:`seed`: the warm starts and radius hints, then the invariant-set search (:meth:`seed_invariant_sets`);
    3. rounds of :meth:`bisect` (levels: :meth:`next_radii`, :meth:`level`, :meth:`take_levels`, :meth:`react`,
       :meth:`ray`) and :meth:`check` (the sampling check), until a check is clean or its budget is spent;
    4. :meth:`result`: the flags (:meth:`final_flags`), the profile (:meth:`profile`) and the :class:`ROAEstimate`.

    A search runs once (its random generator and rollout counts are part of the state): build another for another
    estimate.

    Attributes:
        loop, spec: the closed loop and its spec.
        config: the resolved settings (the estimate's ``config``).
        C: the scaling matrix; cap: the largest radius tried (``r_max``); r_floor: the bracket's absolute floor.
        obj: the :class:`~roa_gym.gradients.Objective` every rollout goes through (it counts them).
        rng: the random generator (``config.seed``).
        state: the :class:`SearchState`.
    """

    def __init__(self, loop: ClosedLoop, config: AttackConfig, *, C: Any = None, warm_start: Any = None,
                 progress: Callable[[Level], None] | None = None) -> None:
        if not isinstance(config, AttackConfig):
            raise TypeError(f"expected an AttackConfig (estimate_roa takes loose settings), actual value: {config!r}")
        spec = loop.spec
        if config.grad is None:
            config = config.merged(grad=resolve_grad(None, loop))
        cfg = self.config = config.resolved(spec)
        self.loop, self.spec, self.warm_start, self.progress = loop, spec, warm_start, progress
        self.C = spec.check_C(C)
        natural = spec.r_max(self.C, cfg.p)
        self.cap = natural if cfg.r_max is None else cfg.r_max
        if not (self.cap > 0 and math.isfinite(self.cap)):
            raise ValueError(f"expected a finite r_max > 0 (give the spec an admissible box or pass r_max), "
                             f"actual value: {self.cap!r}")
        if self.cap > R_MAX_LIMIT:
            raise ValueError(f"expected r_max <= {R_MAX_LIMIT:g} (the squared norms of points that far out overflow "
                             f"float64, and an overflowed norm is no radius), actual value: {self.cap!r}; pass a "
                             f"smaller r_max" + ("" if cfg.r_max is not None else " or give the spec a smaller box"))
        #: the scale the bracket's floor and the isolated-equilibrium flag are relative to: the cap, or the spec's own
        #: admissible ball where a larger r_max was passed (an r_max of 1e100 must not make a failure at 1e5 "isolated")
        self.r_scale = min(self.cap, natural) if math.isfinite(natural) and natural > 0 else self.cap
        self.r_floor = self.r_scale * 1e-6
        self.invariant_options = None  # off under survival (an orbit away from x_e survives)
        if cfg.criterion != "survival" and cfg.invariant not in (False, None):
            # what the policy's input remembers beyond the state decides which sets are the loop's (_invariant_options)
            memory = getattr(loop, "observation_memory", None)
            self.invariant_options = _invariant_options(cfg.invariant, spec.n, memory)
        self.rng = np.random.default_rng(cfg.seed)
        self.criterion = make_criterion(cfg, spec)
        if self.criterion.name == "survival" and (not self.criterion.box_fails or self.cap <= inner_radius(
                self.criterion, self.C, cfg.p) * (1 + 1e-12)):
            # no start fails at step 0 (the whole ball lies inside the safe box; without one, only termination and
            # divergence fail, which a rollout checks from step 1 on), and the surrogate's step-0 term (the start's own
            # excursion) only pulls the gradient to the axes, where the start touches the face but never crosses it
            # (measured on the thin-arc cases: at the cap, every start ended there). Steps 1..T decide.
            self.criterion = replace(self.criterion, start=1)
        self.obj = Objective(loop, self.C, cfg.horizon, cfg.delta, grad=cfg.grad, eps=cfg.eps, criterion=self.criterion)
        self.obj.track(cfg.p)
        #: the attack's ridge search (attack_radii's ``ridge``), and the loss drop that starts it (``ridge_drop``)
        #: (AttackConfig's ``ridge_points``, None: the criterion's)
        survival = self.criterion.name == "survival"
        self.ridge_points = cfg.ridge_points if cfg.ridge_points is not None else (
            RIDGE_POINTS if survival else RIDGE_POINTS_OTHER)
        self.ridge_drop = RIDGE_DROP_SURVIVAL if survival else RIDGE_DROP_OTHER
        #: rollouts per start and gradient step (finite differences perturb each coordinate)
        self.rows_per_start = {"autodiff": 1, "fd-forward": spec.n + 1, "fd-central": 2 * spec.n + 1}[cfg.grad]
        # a configured budget of at most CHEAP_RESTARTS_MAX restarts is already cheap: the cheap levels would save
        # less than the confirmation at the end costs (measured on the agents-table budget, restarts=2: 1.4x slower)
        adaptive = cfg.budget == "adaptive" and cfg.restarts > CHEAP_RESTARTS_MAX
        self.state = SearchState(budget=BudgetState(adaptive=adaptive, k=1 if cfg.ksection == "auto" else
                                                    int(cfg.ksection)))
        self._ran = False

    # ---- the steps --------------------------------------------------------------------------------------------
    def run(self) -> ROAEstimate:
        """The estimate: precheck, seed, rounds of bisection and check, result."""
        if self._ran:
            raise RuntimeError("an ROASearch runs once (its random draws and counts are spent): build another")
        self._ran = True
        t0 = time.perf_counter()
        timing0 = self.loop.timing() if callable(getattr(self.loop, "timing", None)) else None
        s = self.state
        if self.precheck():
            self.seed()
        s.budget.full = not s.budget.adaptive or bool(s.signals)
        s.pending = s.hints.pop(0) if s.hints else None
        while s.r_hi != 0.0:
            self.bisect()
            if not self.check():
                break
        return self.result(t0, timing0)

    def precheck(self) -> bool:
        """x_e itself, and the same two starts twice: is the loop deterministic (else the ``stochastic-loop`` flag),
        and does x_e hold? A failing x_e closes the bracket at 0 (``equilibrium-fails``). Returns whether x_e holds."""
        s, obj, n = self.state, self.obj, self.spec.n
        obj.phase = "precheck"
        zq = sample_ball(self.rng, 2, n, self.config.p, self.cap)
        if self.config.ksection == "auto":  # two batches, of 1 and of 4: their costs calibrate k-section
            pre = obj.value(np.zeros((1, n)))
            pre4 = obj.value(np.concatenate([zq, zq]))
        else:
            both = obj.value(np.concatenate([np.zeros((1, n)), zq, zq]))
            pre, pre4 = both.take(slice(0, 1)), both.take(slice(1, 5))
        if _differs(pre4.loss[0:2], pre4.loss[2:4]) or np.any(pre4.failed[0:2] != pre4.failed[2:4]):
            s.flags.append("stochastic-loop")
            s.signals.append(("stochastic-loop", 0.0))
        if not pre.failed[0]:
            return True
        s.flags.append("equilibrium-fails")
        s.r_hi, s.cex_z, s.cex_loss, s.cex_source = 0.0, np.zeros(n), float(pre.loss[0]), "precheck"
        # what the rollout from x_e did, so that the scorecard can say why (roa_gym.criteria.explain_...)
        s.extra["equilibrium"] = {"loss": float(pre.loss[0]), "terminated": bool(pre.terminated[0]),
                                  "diverged": bool(pre.diverged[0]), "steps": int(pre.steps[0])}
        return False

    def seed(self) -> None:
        """Starting points and radius hints from the warm start, the failing invariant sets, and the nearest failure
        seen so far as ``r_hi``."""
        s = self.state
        s.warm, s.hints = _warm_starts(self.warm_start, self.obj, self.C, self.config.p, self.cap)
        if self.invariant_options is not None:
            self.seed_invariant_sets()
        self.absorb()

    def seed_invariant_sets(self) -> None:
        """Failing fixed points and orbits (:func:`~roa_gym.invariant.find_invariant_sets`): the nearest bounds
        ``r_hi``, and seeds the levels below it: the set itself and, for a saddle, two steps along its stable
        manifold (starts there are drawn in towards it)."""
        s, obj, cfg = self.state, self.obj, self.config
        found = find_invariant_sets(self.loop, self.C, cfg.p, self.cap, cfg.delta, self.rng, **self.invariant_options)
        s.invariant_rollouts, s.invariant_steps = found.n_rollouts, found.n_steps
        if not found.sets:
            return
        obj.phase = "invariant"
        zs = obj.to_z(np.asarray([x.x for x in found.sets]))
        out = obj.value(zs)  # does each still fail when rolled out for T? (a saddle may drift off)
        s.invariant_sets = tuple(replace(x, fails_at_T=bool(f)) for x, f in zip(found.sets, out.failed))
        s.flags.append("invariant-set-found")
        s0 = s.invariant_sets[0]
        self.absorb((s0.norm, zs[0], s0.loss, "invariant"))
        s.warm.append(zs[0][None])
        if s0.kind == "saddle":
            for sgn in (1.0, -1.0):
                s.warm.append((zs[0] + sgn * 0.05 * s0.norm * np.asarray(s0.stable_dirs[0]))[None])

    def bisect(self) -> None:
        """One round of levels: until the bracket closes (and no cleared radius awaits its full-budget attack), or
        ``max_levels`` levels, or the check's budget is spent."""
        levels = 0
        while ((self.state.budget.verify is not None or not self.done()) and levels < self.config.max_levels
               and not self.over_budget()):
            self.level(self.next_radii())
            levels += 1

    def next_radii(self) -> list[float]:
        """The radii of the next pass: a cleared radius awaiting its full-budget attack, else :func:`_next_radii`
        (the pending hint first, k from :meth:`pick_k`)."""
        s, b = self.state, self.state.budget
        if b.verify is not None and b.verify < s.r_hi:
            radii, b.verify = [b.verify], None
        elif s.r_lo == 0 and self.r_scale < s.r_hi < math.inf and not s.hints and s.pending is None:
            # an r_max beyond the spec's own ball, and failures all the way down so far: halve the log-distance to
            # that ball per level (FIRST_STEP alone would take ~60 levels from 1e100 to 1e5)
            b.verify = None
            radii = [math.sqrt(self.r_scale * s.r_hi)]
        else:
            b.verify = None
            radii = _next_radii(s.r_lo, s.r_hi, self.cap, s.hints, self.pick_k(), s.pending, self.config.bisection)
        b.k_used[len(radii)] = b.k_used.get(len(radii), 0) + 1
        return radii

    def level(self, radii: list[float]) -> None:
        """One level (a pass of k radii): attack them, take what they found, react to it; after a failure, the line
        search along the counterexample's ray; once the cheap search has closed the bracket, its ``r_lo`` is
        attacked again at the configured budget before it is reported (a failure there reopens the bracket, a
        signal, and the search goes on at that budget)."""
        s, b, cfg = self.state, self.state.budget, self.config
        lt = time.perf_counter()
        starts = self.level_starts()
        res_all = attack_radii(self.obj, radii, cfg.p, self.rng, restarts=cfg.restarts if b.full else
                               min(cfg.restarts, 1), steps=cfg.steps, update=cfg.effective_update, alpha=cfg.alpha,
                               warm_starts=starts if cfg.warm_levels else None, patience=cfg.patience,
                               probes=cfg.probes * (2 if s.cycles and self.criterion.name == "survival" else 1),
                               line_points=cfg.line_points, extend=EXTEND, accelerate=cfg.accelerate,
                               ridge=self.ridge_points, ridge_drop=self.ridge_drop)
        reopens_before = s.reopens
        cyc = sum(x.cycles for x in res_all)
        if cyc:  # a thin ridge; under survival the levels to come run twice AttackConfig's probes (the probes= above)
            s.cycles += cyc
        self.take_levels(res_all, lt)
        found = [x for x in res_all if x.found]
        self.react(found, starts, reopens_before)
        if found and cfg.ray_points and s.cex_z is not None:
            self.ray()
        s.pending = None
        if b.adaptive and not b.full and self.done() and s.r_lo > 0 and b.verify is None:
            b.full, b.verify, b.confirmed = True, s.r_lo, s.r_lo

    def level_starts(self) -> list[np.ndarray]:
        """The warm starts of a level (the counterexample, the warm-start points, the last best point): every
        level's with ``warm_levels``, else the first level's only (where they only mark that warm starts exist)."""
        s = self.state
        starts = []
        if self.config.warm_levels or not s.history:
            starts = list(s.warm)
            if s.cex_z is not None:
                starts.insert(0, s.cex_z[None])
            if s.best_z is not None:
                starts.append(s.best_z[None])
        return starts

    def take_levels(self, res_all: list, t_start: float) -> None:
        """A pass's results: clean radii raise ``r_lo``, failures lower ``r_hi`` (:meth:`absorb`), one
        :class:`Level` each in the history (and to ``progress``), and the pass's best point."""
        s, b = self.state, self.state.budget
        for res in res_all:
            if not res.found:
                s.r_lo = max(s.r_lo, res.r)
                if b.full:
                    b.verified = max(b.verified, res.r)
        self.absorb()
        wall = (time.perf_counter() - t_start) / len(res_all)
        for res in res_all:
            lvl = Level(r=float(res.r), found=res.found, best_loss=float(res.best_loss), n_rollouts=res.n_rollouts,
                        iterations=res.iterations, wall_s=wall, grad_max=res.grad_max, source=res.source,
                        r_lo=float(s.r_lo), r_hi=float(s.r_hi))
            s.history.append(lvl)
            if self.progress is not None:
                self.progress(lvl)
        clean = [x for x in res_all if not x.found]
        s.best_z = (max(clean, key=lambda x: x.r).z_best if clean else
                    min((x for x in res_all if x.found), key=lambda x: x.r).z_best)

    def react(self, found: list, starts: list[np.ndarray], reopens_before: int) -> None:
        """The signals of a level that the cheap budget may miss what is there (:data:`SIGNALS`): a probe beat the
        warm starts, the bracket reopened, or (once the bracket has closed) the last clean levels were flat: deep
        inside the ROA a flat loss is what converging looks like, next to ``r_hi`` it means the gradients are
        blind."""
        s = self.state
        if self.config.warm_levels and starts and any(x.source == "probe" for x in found):
            self.escalate("probe-beat-warm-start", min(x.r for x in found if x.source == "probe"))
        if s.reopens > reopens_before:
            self.escalate("bracket-reopened", s.r_hi)
        flat = _flat_last_levels(s.history, self.criterion.loss_scale) if self.done() else []
        if flat:
            self.escalate("flat-loss", flat[-1].r)

    def ray(self) -> None:
        """The line search along the counterexample's ray (:func:`_ray_search`), recorded as a level of its own
        where it found a nearer failure."""
        s, obj = self.state, self.obj
        obj.phase = "ray"
        before = obj.n_rollouts
        hit = _ray_search(obj, s.cex_z, s.r_lo, s.r_hi, self.config.p, self.config.ray_points)
        self.absorb()
        if hit is not None:
            s.history.append(Level(r=float(s.r_hi), found=True, best_loss=s.cex_loss,
                                   n_rollouts=obj.n_rollouts - before, iterations=0, wall_s=0.0, source="ray",
                                   r_lo=float(s.r_lo), r_hi=float(s.r_hi)))

    def check(self) -> bool:
        """The sampling check: uniform draws inside ``B(r_lo)``. A failing draw is a counterexample the attack
        missed: it becomes ``r_hi``, and (while the budget lasts) the bisection resumes below it. The adaptive
        budget's first check is ``n_check / CHEAP_CHECK`` draws, the full one once a signal has fired.

        Returns:
            True when the bisection should resume (the check found failures, budget is left for another check).
        """
        s, c, cfg = self.state, self.state.check, self.config
        if not (cfg.n_check and s.r_lo > 0) or self.over_budget():
            return False
        self.obj.phase = "check"
        m = int(cfg.n_check) if not s.budget.adaptive or s.signals else max(1, int(cfg.n_check) // CHEAP_CHECK)
        out = self.obj.value(sample_ball(self.rng, m, self.spec.n, cfg.p, s.r_lo))
        c.n, c.failures, c.r = m, int(out.failed.sum()), float(s.r_lo)
        c.upper95 = clopper_pearson_upper(c.failures, c.n)
        if c.first_at is None:
            c.first_at = self.obj.n_rollouts
        if c.failures == 0:
            return False
        self.absorb()
        s.history.append(Level(r=float(s.r_hi), found=True, best_loss=s.cex_loss, n_rollouts=m, iterations=0,
                               wall_s=0.0, source="check", r_lo=float(s.r_lo), r_hi=float(s.r_hi)))
        self.escalate("check-found", s.r_hi)
        # no budget for another check: report this one, below its failures
        return self.obj.n_rollouts - c.first_at + cfg.n_check <= cfg.effective_check_budget

    def result(self, t0: float, timing0: dict | None) -> ROAEstimate:
        """The frozen :class:`ROAEstimate` (``t0``: when the run started; ``timing0``: the loop's own timing then)."""
        s, c = self.state, self.state.check
        self.final_flags()
        cex = None if s.cex_z is None else tuple(float(v) for v in self.obj.to_x(s.cex_z[None])[0])
        wall = time.perf_counter() - t0
        return ROAEstimate(
            radius=float(s.r_lo), r_lo=float(s.r_lo), r_hi=float(s.r_hi), r_max=float(self.cap),
            at_cap=s.r_hi == math.inf, counterexample=cex, counterexample_loss=float(s.cex_loss),
            C=tuple(map(tuple, self.C.tolist())), n_rollouts=int(self.obj.n_rollouts), wall_s=wall, config=self.config,
            history=tuple(s.history), check_n=c.n, check_failures=c.failures, check_upper95=c.upper95, check_r=c.r,
            best_z=None if s.best_z is None else tuple(float(v) for v in s.best_z),
            flags=tuple(f for f in FLAGS if f in s.flags), counterexample_source=s.cex_source,
            invariant_sets=s.invariant_sets, invariant_rollouts=int(s.invariant_rollouts),
            invariant_steps=int(s.invariant_steps), profile=self.profile(wall, timing0), extra=s.extra,
            signals=tuple((str(a), float(b)) for a, b in s.signals),
        )

    # ---- the state's bookkeeping --------------------------------------------------------------------------------
    def absorb(self, extra: tuple[float, np.ndarray, float, str] | None = None) -> None:
        """Take the nearest failing point seen (the objective's, then ``extra``) as ``r_hi``; a failure at or below
        ``r_lo`` reopens the bracket."""
        self.state.take(self.obj.nearest_failure())
        self.state.take(extra)
        self.state.reopen_if_crossed()

    def done(self) -> bool:
        """The bracket has closed: within rtol (or below the floor), or the cap cleared with no failure known."""
        s = self.state
        if s.r_hi == math.inf:
            return s.r_lo >= self.cap
        return s.r_hi - s.r_lo <= self.config.rtol * s.r_hi or s.r_hi <= self.r_floor

    def over_budget(self) -> bool:
        """The check's budget (rollouts after the first check) is spent."""
        c = self.state.check
        return c.first_at is not None and self.obj.n_rollouts - c.first_at >= self.config.effective_check_budget

    def pick_k(self) -> int:
        """k for the next pass: the configured one, or chosen from the value batches measured so far."""
        b, cfg = self.state.budget, self.config
        if cfg.ksection == "auto":
            n_starts = (2 if cfg.warm_levels else 0) + max(1, cfg.restarts if b.full else min(cfg.restarts, 1))
            b.k, b.k_cost = choose_k(self.obj.value_times, n_starts * self.rows_per_start)
        return b.k

    def escalate(self, signal: str, at: float) -> None:
        """Record a signal (once, with the radius where it fired); under the cheap budget, switch to the full one
        and attack ``r_lo`` again at it unless it was cleared there already."""
        s, b = self.state, self.state.budget
        if not any(name == signal for name, _ in s.signals):
            s.signals.append((signal, float(at)))
        if b.adaptive and not b.full:
            b.full = True
            if s.r_lo > b.verified and s.r_lo > 0:
                b.verify = s.r_lo

    def final_flags(self) -> None:
        """The flags known only at the end: check failures left, failures that random points found below cleared
        levels, a flat loss on the last clean levels, and an isolated equilibrium."""
        s = self.state
        if s.check.failures:
            s.flags.append("check-failures")
        if s.reopened & {"probe", "check"}:
            s.flags.append("probes-beat-gradients")
        if _flat_last_levels(s.history, self.criterion.loss_scale):
            s.flags.append("flat-loss")
        if "equilibrium-fails" not in s.flags and s.r_hi <= ISOLATED * self.r_scale:
            s.flags.append("isolated-equilibrium")
        if s.cycles:
            s.flags.append("attack-cycled")
        if self.gradient_blind():
            s.flags.append("probes-only")

    def gradient_blind(self) -> bool:
        """Under survival, where random points found the counterexample: the gradient attack alone (its random starts:
        no probes, no warm start, whose points the probes found) at ``(1 + PROBES_ONLY_GAP) r_hi``; True
        when it finds no failure there (``probes-only``). A failing level is most often answered by its probes before
        any gradient step runs, so the levels alone cannot tell a broad failing set from one only probes can hit.
        Its rollouts count in ``n_rollouts``; it moves neither the bracket nor the counterexample."""
        s, cfg = self.state, self.config
        if not (self.criterion.name == "survival" and s.cex_source in ("probe", "check") and 0 < s.r_hi < math.inf):
            return False
        self.obj.phase = "confirm"
        r = s.r_hi * (1 + PROBES_ONLY_GAP)
        res = attack_radii(self.obj, [r], cfg.p, self.rng, restarts=min(max(cfg.restarts, 1), CONFIRM_RESTARTS),
                           steps=min(cfg.steps, CONFIRM_STEPS),
                           update=cfg.effective_update, alpha=cfg.alpha, warm_starts=None,
                           patience=cfg.patience, probes=0, line_points=cfg.line_points, extend=0,
                           accelerate=cfg.accelerate, ridge=self.ridge_points, ridge_drop=self.ridge_drop)[0]
        s.extra["gradient_confirm"] = {"r": float(r), "found": bool(res.found), "n_rollouts": int(res.n_rollouts)}
        return not res.found

    def profile(self, wall: float, timing0: dict | None) -> dict:
        """Where the rollouts and the time went: the objective's counts, the levels, k-section's passes, the budget,
        and the black-box engine's own split of the simulate time."""
        s, b = self.state, self.state.budget
        budget = ("full" if s.signals or not b.adaptive else
                  "cheap, confirmed at the full budget" if b.confirmed is not None else "cheap")
        prof = {**self.obj.profile(), "invariant_rollouts": int(s.invariant_rollouts), "wall_s": wall,
                "levels": int(sum(b.k_used.values())),
                "radii_per_pass": {str(k): int(v) for k, v in sorted(b.k_used.items())}, "budget": budget}
        if b.k_cost is not None:
            prof["k_calibration"] = b.k_cost
        timing1 = self.loop.timing() if timing0 is not None else None
        if timing1 is not None:
            prof.update({k: timing1[k] - timing0[k] for k in ("policy_s", "env_s", "render_s") if k in timing1})
        return prof


def _flat_last_levels(history: list[Level], scale: float) -> list[Level]:
    """The flat-loss test: the last two clean levels with gradient steps, where both saw
    ``grad_max * r < FLAT_LOSS * scale``; else (or with none) an empty list."""
    clean = [h for h in history if not h.found and h.iterations > 0][-2:]
    return clean if clean and all(h.grad_max * h.r < FLAT_LOSS * scale for h in clean) else []


def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    """Two rollouts of the same starts disagree beyond float noise (relative 1e-3)."""
    return bool(np.any(np.abs(a - b) > 1e-3 * np.maximum(np.abs(a), np.abs(b)) + 1e-12))


def _invariant_options(invariant: Any, n: int, memory: str | None = None) -> dict | None:
    """Keyword arguments for the invariant-set search, or None when it is off.

    ``memory``: the loop's ``observation_memory`` (None where its observation is a function of the state). The
    search's k-step map resets the loop at its start, so its fixed points are the closed loop's only where the policy
    sees nothing but the state: with a stack that a reset fills with its first frame (``"repeat"``) a fixed point
    still is one (the stack it sees never changes), an orbit of period 2 is not, so ``"auto"`` and True search fixed
    points only; with any other memory (``"history"``) they search nothing. A dict is searched as given."""
    if isinstance(invariant, dict):
        return dict(invariant)
    if invariant is False or invariant is None:
        return None
    if invariant not in ("auto", True):
        raise ValueError(f"expected invariant 'auto', True, False or a dict of find_invariant_sets options, "
                         f"actual value: {invariant!r}")
    if (invariant == "auto" and n > 100) or memory == "history":
        return None
    return {"periods": (1,)} if memory == "repeat" else {}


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


__all__ = ["ROAEstimate", "Level", "FLAGS", "SIGNALS", "SETTING_VIEWS", "choose_k", "estimate_roa", "ROASearch",
           "SearchState", "CheckState", "BudgetState", "clopper_pearson_upper", "to_sphere", "flag_disagreement",
           "refuted_by", "brackets_conflict"]


def brackets_conflict(lo_a: float, hi_a: float, lo_b: float, hi_b: float, rtol: float) -> bool:
    """Two brackets of the same cell conflict when one's r_lo exceeds the other's r_hi beyond rtol: one
    estimate cleared a ball that holds the other's counterexample."""
    return lo_a > hi_b * (1 + rtol) or lo_b > hi_a * (1 + rtol)


def refuted_by(est: ROAEstimate, others: list[ROAEstimate], spec: Any) -> list[ROAEstimate]:
    """The estimates among ``others`` whose counterexample lies inside ``est``'s cleared ball.

    A counterexample fails whatever the ball's norm and scaling, so one found in another C or norm (on the same
    loop, T, delta and criterion) whose norm in ``est``'s C and p is below ``est.r_lo`` refutes ``est``'s radius.
    Rerun ``est`` warm-started from them (the hint of their counterexample fails at once, and the bisection goes on
    below it): ``roa_gym.evaluate`` and ``roa-gym reproduce`` do, so a table never shows a radius that another
    column's counterexample refutes.

    Args:
        est: the estimate to test.
        others: estimates of the same closed loop (``est`` itself among them is skipped).
        spec: the loop's :class:`~roa_gym.specs.StateSpec` (x_e, and its periodic coordinates).
    """
    C = np.asarray(est.C, dtype=float)
    cell = (est.horizon, est.delta, est.criterion_label)
    return [o for o in others if o is not est and o.counterexample is not None
            and (o.horizon, o.delta, o.criterion_label) == cell
            and float(norm(C @ spec.diff(np.asarray(o.counterexample, dtype=float)), est.p)) < est.r_lo]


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
