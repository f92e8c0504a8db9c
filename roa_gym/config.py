"""One settings object for the estimator: :class:`AttackConfig`.

Every estimator setting lives here, with its default and its check, once. It is built from a task file's
``[attack]`` table, CLI flags, a suite entry or the training callback's budget (:meth:`AttackConfig.from_mapping`
refuses unknown keys with the nearest known one), and :func:`roa_gym.search.estimate_roa` takes it. The
leaderboard's row key and ranking group derive from its fields (:data:`KEY_FIELDS`, :data:`GROUP_FIELDS`), so a
new setting reaches the key without another list to update.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import numpy as np

from roa_gym.attack import UPDATES
from roa_gym.criteria import CRITERIA, box_text, default_settle_steps, default_tail_from
from roa_gym.criteria import label as criterion_label
from roa_gym.errors import Error, check_keys
from roa_gym.gradients import GRAD_MODES
from roa_gym.specs import MAX_HORIZON, norm_label, parse_norm

#: The update setting's values: ``"auto"`` resolves by the norm (:attr:`AttackConfig.effective_update`).
UPDATE_CHOICES = ("auto", *UPDATES)
#: The settings whose default the search resolves (``AttackConfig.effective_<name>``): an estimate's view of each, and
#: the key texts, hold the resolved value.
EFFECTIVE = ("check_budget", "update")


class ConfigError(Error, ValueError):
    """An estimator setting is invalid or unknown."""




def _int_at_least(v: Any, name: str, lo: int) -> int:
    """An integer setting >= lo, or a one-line error (``2.5``, ``"2"``, ``True`` and ``-1`` are refused)."""
    if (isinstance(v, bool) or not isinstance(v, (int, np.integer, float)) or not math.isfinite(v) or int(v) != v
            or int(v) < lo):
        raise ConfigError(f"expected {name} >= {lo} (an integer), actual value: {v!r}")
    return int(v)


def _positive(v: Any, name: str, below: float = math.inf) -> float:
    """A number 0 < v < below, or a one-line error that shows the value as given."""
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.floating, np.integer))
    f = float(v) if ok else math.nan
    if not (math.isfinite(f) and 0 < f < below):
        want = f"0 < {name} < {below:g}" if below < math.inf else f"{name} > 0"
        raise ConfigError(f"expected {want}, actual value: {v!r}")
    return f


@dataclass(frozen=True)
class AttackConfig:
    """The estimator's settings (docs/method.md §2), validated when built.

    Attributes:
        p: norm of the candidate ball, 1, 2 or inf (parsed: ``"inf"``, ``"l2"``, ...).
        horizon: T (None: the spec's).
        delta: the failure threshold (None: the spec's).
        grad: ``"autodiff"``, ``"fd-forward"``, ``"fd-central"``, or None (an evaluation picks autodiff where the
            task has a torch model and the policy is differentiable, else fd-forward).
        update: ``"auto"`` (the default: ``"pgd"`` for the linf ball, ``"boundary"`` otherwise), ``"boundary"`` or
            ``"pgd"``. On the linf ball the boundary update's step is ``r sign(g)``, a vertex of the cube, so a start
            only ever visits vertices; a thin failing band beside a vertex (the zoo A2C agent's linf row) was missed on
            4 of 5 seeds, and found on 5 of 5 by pgd's steps along the faces (``evaluations/benchmarks/
            estimate_quality.py``, ``zoo-a2c-linf``). :attr:`effective_update` is the one it runs (an estimate's
            ``update`` and a row's column say that one; so do key texts, so l1 and l2 rows keep their keys).
        restarts, steps, patience, probes, ray_points, line_points: the attack's budget per level
            (see :func:`roa_gym.search.estimate_roa`).
        ridge_points: the ridge search's points per start and iteration, where a boundary step jumped across a thin
            ridge of the loss (None: the criterion's, :data:`roa_gym.search.RIDGE_POINTS` under ``survival`` and
            :data:`roa_gym.search.RIDGE_POINTS_OTHER` otherwise; 0: no ridge search, as the paper's attack).
        rtol: the bracket's relative tolerance, 0 < rtol < 1.
        eps: the finite-difference step (C-coordinates).
        alpha: the pgd step as a fraction of r.
        tail_from: the first step t0 of the ``tail`` criterion (None: its default ``ceil(T / 2)``). Given alone it
            selects ``tail`` (the spelling before criteria had names); with another criterion it is an error.
        r_max: the cap (None: the largest ball inside the spec's box).
        n_check: samples of the sampling check (0: none).
        check_budget: rollouts after the first check (None: 4 n_check).
        invariant: the invariant-set search: ``"auto"``, True, False or a dict of its options (what ``"auto"`` and
            True search on a loop whose policy input remembers more than the state: ``estimate_roa``).
        seed: seeds every random draw.
        max_levels: bisection levels per round of the check.
        criterion: what "x0 fails" means (:mod:`roa_gym.criteria`, docs/method.md §1): ``"terminal"`` (x_T within
            delta), ``"settle"`` (within delta at each of the last ``settle_steps`` steps), ``"tail"`` (within
            delta from step ``tail_from`` on) or ``"survival"`` (no termination, divergence or exit from
            ``safe_box`` before T).
        settle_steps: k of ``settle`` (None: ``ceil(T / 10)``); ignored by the other criteria.
        safe_box: ``survival``'s box in state coordinates: per-coordinate half-widths around x_e (``inf`` where
            unbounded), or ``{"low": [...], "high": [...]}``; a text ``"a,b,..."`` is read as half-widths. None:
            no box (only termination and divergence fail; the spec's admissible box scales the surrogate).
            Ignored by the other criteria.
        budget: ``"adaptive"`` (the default: each level starts cheap: one restart beside the warm starts and the
            probes, a first check of ``n_check // 10``; the configured restarts and check once a signal asks for
            them, see :data:`roa_gym.search.SIGNALS`; the radius the cheap search closes on is attacked again at
            the configured budget before it is reported) or ``"full"`` (the configured budget on every level, as
            before it was the default). With at most 2 restarts both are the same search (``CHEAP_RESTARTS_MAX``). A row
            key names these settings where they differ from ``"full"`` / no acceleration, so rows computed with
            the old search keep their keys and are never mistaken for the new one's.
        ksection: radii per batched pass (k-section: the bracket shrinks by k + 1 per level); 1 (the default) is
            bisection; ``"auto"`` chooses k before each pass from the measured cost of a batch against its size
            (faster where batches are cheap, but timing-dependent: two runs may choose differently, so the
            default stays 1 and estimates stay bit-reproducible).
        accelerate: Anderson acceleration of the boundary update's fixed-point iteration (a few previous steps
            combined; no extra rollouts, a step that loses loss falls back to the plain one). On by default; it acts
            on l2 balls by autodiff, and by fd-forward where n >= 8 (there the extrapolation batch takes the
            combined point as one more candidate).
        bisection: where a level splits the bracket: ``"skewed"`` (nearer r_hi, the project's) or ``"plain"``
            (the midpoint, the paper's).
        warm_levels: start each level from the last counterexample and the previous level's best point (False:
            fresh random starts only, as the paper).
    """

    p: Any = 2
    horizon: int | None = None
    delta: float | None = None
    grad: str | None = "autodiff"
    update: str = "auto"
    restarts: int = 4
    steps: int = 20
    rtol: float = 2e-3
    eps: float = 1e-4
    alpha: float = 0.25
    patience: int = 3
    probes: int = 32
    ray_points: int = 0
    line_points: int = 4
    ridge_points: int | None = None
    tail_from: int | None = None
    r_max: float | None = None
    n_check: int = 1000
    check_budget: int | None = None
    invariant: Any = "auto"
    seed: int = 0
    max_levels: int = 60
    criterion: str = "terminal"
    settle_steps: int | None = None
    safe_box: Any = None
    budget: str = "adaptive"
    ksection: Any = 1
    accelerate: bool = True
    bisection: str = "skewed"
    warm_levels: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        try:
            set_(self, "p", parse_norm(self.p))
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        if self.horizon is not None:
            set_(self, "horizon", _int_setting(self.horizon, "horizon", "horizon T"))
        if self.delta is not None:
            set_(self, "delta", _positive(self.delta, "delta"))
        if self.grad is not None and self.grad not in GRAD_MODES:
            raise ConfigError(f"expected grad in {GRAD_MODES}, actual value: {self.grad!r}")
        if self.update not in UPDATE_CHOICES:
            raise ConfigError(f"expected update in {UPDATE_CHOICES}, actual value: {self.update!r}")
        for k in ("restarts", "steps", "patience", "probes", "ray_points", "line_points", "n_check", "seed",
                  "max_levels"):
            set_(self, k, _int_setting(getattr(self, k), k))
        if self.budget not in BUDGETS:
            raise ConfigError(f"expected budget one of {', '.join(map(repr, BUDGETS))}, actual value: {self.budget!r}")
        if self.bisection not in BISECTIONS:
            raise ConfigError(f"expected bisection one of {', '.join(map(repr, BISECTIONS))}, actual value: "
                              f"{self.bisection!r}")
        if self.ksection != "auto":
            if self.ksection is None or isinstance(self.ksection, str) and not self.ksection.isdigit():
                raise ConfigError(f"expected ksection an integer >= 1 or 'auto', actual value: {self.ksection!r}")
            set_(self, "ksection", _int_at_least(int(self.ksection), "ksection", 1))
        for k in ("accelerate", "warm_levels"):
            v = getattr(self, k)
            if isinstance(v, str) and v.lower() in ("true", "false"):
                v = v.lower() == "true"
            if not isinstance(v, (bool, np.bool_)):
                raise ConfigError(f"expected {k} true or false, actual value: {v!r}")
            set_(self, k, bool(v))
        for k in ("check_budget", "ridge_points"):
            if getattr(self, k) is not None:
                set_(self, k, _int_setting(getattr(self, k), k))
        set_(self, "rtol", _positive(self.rtol, "rtol", 1.0))
        for k in ("eps", "alpha"):
            set_(self, k, _positive(getattr(self, k), k))
        if self.r_max is not None:
            set_(self, "r_max", _positive(self.r_max, "r_max"))
        if not isinstance(self.criterion, str) or self.criterion not in CRITERIA:
            raise ConfigError(f"expected criterion one of {', '.join(map(repr, CRITERIA))}, actual value: "
                              f"{self.criterion!r}")
        if self.tail_from is not None:
            set_(self, "tail_from", _int_setting(self.tail_from, "tail_from"))
            if self.horizon is not None and self.tail_from > self.horizon:
                raise ConfigError(f"expected 1 <= tail_from <= T={self.horizon}, actual value: {self.tail_from!r}")
            if self.criterion == "terminal":
                set_(self, "criterion", "tail")  # tail_from alone names the tail criterion (its older spelling)
            elif self.criterion != "tail":
                raise ConfigError(f"expected tail_from only with criterion 'tail' (it is that criterion's first "
                                  f"step), actual value: tail_from={self.tail_from} with criterion "
                                  f"{self.criterion!r}; drop tail_from or use criterion 'tail'")
        if self.settle_steps is not None:
            set_(self, "settle_steps", _int_setting(self.settle_steps, "settle_steps"))
            if self.horizon is not None and self.settle_steps > self.horizon:
                raise ConfigError(f"expected 1 <= settle_steps <= T={self.horizon}, actual value: "
                                  f"{self.settle_steps!r}")
        if self.safe_box is not None:
            set_(self, "safe_box", _safe_box(self.safe_box))
        if not (self.invariant in ("auto", True, False) or isinstance(self.invariant, Mapping)):
            raise ConfigError(f"expected invariant 'auto', True, False or a dict of options, actual value: "
                              f"{self.invariant!r}")
        if self.criterion == "survival" and (self.invariant is True or isinstance(self.invariant, Mapping)):
            raise ConfigError(f"expected invariant 'auto' or False with criterion 'survival' (a fixed point or orbit "
                              f"away from x_e survives: the search finds nothing that fails), actual value: "
                              f"{self.invariant!r}")

    # ---- construction ------------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], *, where: str = "the settings", file: Any = "(arguments)",
                     base: AttackConfig | None = None) -> AttackConfig:
        """A config from a table (task file, suite entry, callback budget): unknown keys are an error naming the
        nearest known one; None values keep ``base``'s (default: the defaults)."""
        check_keys(dict(table), FIELDS, where=where, file=file, error=ConfigError)
        return (base or cls()).merged(**table)

    def merged(self, **given: Any) -> AttackConfig:
        """This config with the given settings replaced; None means "keep this one's". A criterion given without
        ``tail_from`` drops this config's ``tail_from`` unless it is ``"tail"`` (tail_from is that criterion's
        parameter)."""
        check_keys(given, FIELDS, where="the estimator settings", file="(arguments)", error=ConfigError)
        given = {k: v for k, v in given.items() if v is not None}
        if given.get("criterion", "tail") != "tail" and "tail_from" not in given:
            given["tail_from"] = None
        return dataclasses.replace(self, **given)

    def resolved(self, spec: Any) -> AttackConfig:
        """Horizon, delta and the criterion's parameter filled in from the spec and the defaults (the values an
        estimate will use), the safe box checked against the spec."""
        T = self.horizon if self.horizon is not None else spec.horizon
        tail_from, settle = self.tail_from, self.settle_steps
        if tail_from is None and self.criterion in ("terminal", "tail"):
            tail_from = spec.tail_from  # a spec's own tail loss, as before criteria had names
        if tail_from is None and self.criterion == "tail":
            tail_from = default_tail_from(T)
        if settle is None and self.criterion == "settle":
            settle = default_settle_steps(T)
        if self.safe_box is not None:
            _check_box(self.safe_box, spec)
        return dataclasses.replace(self, horizon=T, delta=self.delta if self.delta is not None else spec.delta,
                                   tail_from=tail_from, settle_steps=settle)

    # ---- views -----------------------------------------------------------------------------------
    @property
    def effective_update(self) -> str:
        """The update the attack runs: ``"auto"`` resolved by the norm (``"pgd"`` for linf, else ``"boundary"``)."""
        if self.update != "auto":
            return self.update
        return "pgd" if math.isinf(self.p) else "boundary"

    @property
    def norm_label(self) -> str:
        return norm_label(self.p)

    @property
    def effective_check_budget(self) -> int:
        return 4 * self.n_check if self.check_budget is None else self.check_budget

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-friendly: the norm as ``"2"``/``"inf"``, everything else as is."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["p"] = self.norm_label
        if isinstance(d["invariant"], Mapping):
            d["invariant"] = dict(d["invariant"])
        if isinstance(d["safe_box"], Mapping):
            d["safe_box"] = {k: list(v) for k, v in d["safe_box"].items()}
        elif d["safe_box"] is not None:
            d["safe_box"] = list(d["safe_box"])
        return d

    @property
    def criterion_label(self) -> str:
        """The criterion with its parameter, e.g. ``"settle(k=20)"`` (:func:`roa_gym.criteria.label`)."""
        return criterion_label(self.criterion, tail_from=self.tail_from, settle_steps=self.settle_steps,
                     safe_box=self.safe_box)

    def key_text(self, exclude: tuple[str, ...] = ()) -> str:
        """A canonical text of every setting (``name=value;...``), for keys: equal configs, equal texts.

        The criterion's settings appear only where they change what is measured, so the texts (and leaderboard
        keys) of configs from before criteria had names stay what they were: ``criterion`` when it is not the one
        ``tail_from`` implies (``terminal`` without it, ``tail`` with it), ``settle_steps`` under ``settle`` and
        ``safe_box`` under ``survival`` only.
        """
        d = self.to_dict()
        # what the search runs (the check's budget, "auto"'s update): keys of rows from before "auto" are kept
        d.update({k: getattr(self, "effective_" + k) for k in EFFECTIVE})
        skip = set(exclude)
        if self.criterion == ("tail" if self.tail_from is not None else "terminal"):
            skip.add("criterion")
        if self.criterion != "settle":
            skip.add("settle_steps")
        if self.criterion != "survival":
            skip.add("safe_box")
        if self.safe_box is not None:
            d["safe_box"] = box_text(self.safe_box)
        # the search's speed settings, where they keep the behaviour from before they existed: keys unchanged
        skip |= {k for k, v in _LEGACY_SEARCH.items() if d[k] == v}
        return ";".join(f"{k}={_canon(d[k])}" for k in FIELDS if k not in skip)


#: Budgets (see :class:`AttackConfig`'s ``budget``) and where a level splits the bracket.
BUDGETS = ("adaptive", "full")
BISECTIONS = ("skewed", "plain")
#: The least value of each integer setting (checked when a config is built; the CLI's flags check the same).
INT_AT_LEAST: dict[str, int] = {"horizon": 1, "restarts": 0, "steps": 0, "patience": 1, "probes": 0, "ray_points": 0,
                                "line_points": 0, "ridge_points": 0, "tail_from": 1, "n_check": 0, "check_budget": 0,
                                "seed": 0, "max_levels": 1, "settle_steps": 1}
#: The largest value of the integer settings that set a run's cost (a cost guard, checked when a config is built:
#: ``--horizon 1e9`` or ``restarts = 1e9`` ran for hours with no word). Each is 100x or more above any shipped use.
INT_AT_MOST: dict[str, int] = {"horizon": MAX_HORIZON, "restarts": 10_000, "steps": 10_000, "patience": 10_000,
                               "probes": 100_000, "ray_points": 100_000, "line_points": 100_000,
                               "ridge_points": 100_000, "n_check": 10_000_000, "check_budget": 10_000_000,
                               "max_levels": 1_000, "seed": 2**32 - 1, "episodes": 100_000, "n_envs": 10_000}


def _int_setting(v: Any, key: str, name: str | None = None) -> int:
    """The integer setting ``key`` in [:data:`INT_AT_LEAST`, :data:`INT_AT_MOST`] (``name``: how errors call it)."""
    v = _int_at_least(v, name or key, INT_AT_LEAST[key])
    _at_most(v, key)
    return v


def _at_most(v: int, name: str) -> None:
    hi = INT_AT_MOST.get(name)
    if hi is not None and v > hi:
        what = "horizon T" if name == "horizon" else name
        why = {"horizon": "each rollout takes T steps", "seed": "seeds are 32-bit"}.get(name, "a cost guard")
        raise ConfigError(f"expected {what} <= {hi} (roa_gym.config.INT_AT_MOST: {why}), actual value: {v!r}; "
                          f"pass a smaller value")


#: The speed settings' values that reproduce the search from before they existed (full budget, bisection, no
#: acceleration): a key text leaves them out, so rows computed then keep their keys.
_LEGACY_SEARCH = {"budget": "full", "ksection": 1, "accelerate": False, "bisection": "skewed", "warm_levels": True,
                  "ridge_points": None}


def _safe_box(v: Any) -> Any:
    """A safe box as a tuple of half-widths or ``{"low": (...), "high": (...)}``, or a one-line error."""
    want = ("expected safe_box as per-coordinate half-widths > 0 ('inf' where unbounded, e.g. '2.4,inf,0.21,inf') or "
            "a table {low = [...], high = [...]}")

    def floats(seq: Any) -> tuple[float, ...]:
        if isinstance(seq, str):
            seq = [s for s in seq.replace(";", ",").split(",") if s.strip()]
        out = []
        for e in seq:
            try:
                f = float(e.strip()) if isinstance(e, str) else float(e)
            except (TypeError, ValueError):
                raise ConfigError(f"{want}, actual value: {v!r}") from None
            if isinstance(e, bool) or math.isnan(f):
                raise ConfigError(f"{want}, actual value: {v!r}")
            out.append(f)
        if not out:
            raise ConfigError(f"{want}, actual value: {v!r} (empty)")
        return tuple(out)

    if isinstance(v, Mapping):
        if set(v) != {"low", "high"}:
            raise ConfigError(f"{want}, actual value: {dict(v)!r} (keys must be low and high)")
        lo, hi = floats(v["low"]), floats(v["high"])
        if len(lo) != len(hi) or not all(a < b for a, b in zip(lo, hi)):
            raise ConfigError(f"{want}, actual value: {dict(v)!r} (low < high, as many of each)")
        return {"low": lo, "high": hi}
    if not isinstance(v, (str, list, tuple, np.ndarray)):
        raise ConfigError(f"{want}, actual value: {v!r}")
    h = floats(v)
    if not all(x > 0 for x in h):
        raise ConfigError(f"{want}, actual value: {v!r}")
    return h


def _check_box(box: Any, spec: Any) -> None:
    """A safe box fits the spec: one entry per coordinate, x_e strictly inside."""
    n = spec.n
    if isinstance(box, Mapping):
        lo, hi = box["low"], box["high"]
        if len(lo) != n:
            raise ConfigError(f"expected safe_box low and high of length {n} ({', '.join(spec.names)}), actual "
                              f"length: {len(lo)}")
        if not all(a < e < b for a, e, b in zip(lo, spec.xe, hi)):
            raise ConfigError(f"expected safe_box low < x_e < high (x_e = {tuple(spec.xe)}), actual value: low={lo}, "
                              f"high={hi}")
    elif len(box) != n:
        raise ConfigError(f"expected safe_box of {n} half-widths ({', '.join(spec.names)}), actual length: "
                          f"{len(box)}: {box_text(box)}")


def _canon(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v).lower()
    if isinstance(v, float):
        if math.isfinite(v) and v == int(v) and abs(v) < 1e15:
            return str(int(v))
        return repr(v)
    if isinstance(v, Mapping):
        return "{" + ",".join(f"{k}:{_canon(v[k])}" for k in sorted(v)) + "}"
    return str(v)


#: Every setting, in order.
FIELDS: tuple[str, ...] = tuple(f.name for f in fields(AttackConfig))


def _load_presets() -> dict[str, dict[str, Any]]:
    """``roa_gym/data/presets.toml``: named budgets, each checked as AttackConfig settings."""
    path = Path(__file__).with_name("data") / "presets.toml"
    presets = tomllib.loads(path.read_text(encoding="utf-8"))
    for name, table in presets.items():
        AttackConfig.from_mapping(table, where=f"[{name}]", file=path)
    return presets


#: Named budgets roa_gym uses (``training``: :class:`~roa_gym.callbacks.ROACallback`'s; ``quick``: the quick
#: estimate of ``roa-gym plot convergence``), from ``roa_gym/data/presets.toml``.
PRESETS: dict[str, dict[str, Any]] = _load_presets()

#: One line of help per setting: the CLI's flags (``--name-with-dashes``) are made from these and the fields'
#: types, so every setting is a flag with no second list to keep (``tests/test_plan.py`` checks both).
HELP: dict[str, str] = {
    "p": "norm of the candidate ball: 1, 2 or inf (default: the task's)",
    "horizon": "horizon T, at most 100000 (default: the task's)",
    "delta": "failure threshold on L_T (default: the task's)",
    "grad": "gradient mode (default: autodiff where a torch model exists, else fd-forward)",
    "update": "the attack's update: auto (default: pgd for the linf ball, boundary otherwise), boundary (closed-form "
              "step to the sphere) or pgd",
    "restarts": "random starts per level, beside the warm starts",
    "steps": "gradient steps per level",
    "rtol": "relative bracket tolerance: stop when r_hi - r_lo <= rtol r_hi",
    "eps": "finite-difference step, in C-coordinates",
    "alpha": "pgd step as a fraction of r",
    "patience": "stop a level after this many iterations without improvement",
    "probes": "random points rolled out per level before the gradient steps",
    "ray_points": "after a failing level, points along the counterexample's ray (0: skip)",
    "line_points": "points uphill along the sphere where the update is stuck (0: skip)",
    "ridge_points": "points along the sphere where a boundary step jumped across a thin ridge of the loss (default: "
                    "12 under survival, 6 otherwise; 0: skip)",
    "tail_from": "tail: from step T0 on (default ceil(T/2))",
    "r_max": "the cap on the radius (default: the largest ball inside the spec's box)",
    "n_check": "sampling-check states (0: skip)",
    "check_budget": "rollouts the check may spend reopening the bisection while it finds failures (default 4 x "
                    "n-check; 0: report the first check as is)",
    "invariant": "the invariant-set search for failing fixed points and orbits: auto, true or false",
    "seed": "seed (default 0)",
    "max_levels": "a hard bound on bisection levels per round of the check",
    "criterion": "what 'x0 fails' means: terminal (x_T within delta; default), settle (within delta at each of the "
                 "last --settle-steps steps), tail (each step from --tail-from on), survival (only termination, "
                 "divergence, leaving --safe-box)",
    "settle_steps": "settle: the last K steps (default ceil(T/10))",
    "safe_box": "survival: per-coordinate half-widths around x_e, 'inf' where unbounded (default: the task's "
                "[attack] safe_box, else none)",
    "budget": "full (default): the configured restarts, probes and check on every level; adaptive: cheap levels "
              "until a signal asks for the configured budget, the closing radius confirmed at it",
    "ksection": "radii per batched pass (default 1: bisection; 'auto': chosen from the measured batch cost)",
    "accelerate": "Anderson acceleration of the boundary update: true or false",
    "bisection": "where a level splits the bracket: skewed (nearer r_hi) or plain (the midpoint, the paper's)",
    "warm_levels": "start each level from the last counterexample and best point: true or false",
}
#: The choices of the settings that take one of a few words (the CLI lists them).
CHOICES: dict[str, tuple[str, ...]] = {"grad": GRAD_MODES, "update": UPDATE_CHOICES, "criterion": CRITERIA,
                                       "budget": BUDGETS, "bisection": BISECTIONS}


def parse_scale(scale: Any, n: int) -> tuple[float, ...] | None:
    """A scaling choice as the diagonal of C: None/"spec" -> the spec's C, "identity"/"I" -> ones,
    "a,b,..." or a sequence -> that diagonal (length n, positive, finite).

    Example:
        >>> parse_scale("identity", 2), parse_scale("spec", 2), parse_scale("1,0.5", 2)
        ((1.0, 1.0), None, (1.0, 0.5))
    """
    if scale is None:
        return None
    if isinstance(scale, str):
        s = scale.strip().lower()
        if s in ("spec", "default"):
            return None
        if not s:  # an empty --scale "" is a mistake (say spec), not a quiet default
            raise ConfigError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers, "
                              f"actual value: {scale!r} (empty)")
        if s in ("identity", "i", "eye", "none", "1"):
            return (1.0,) * n
        try:
            vals = [float(v) for v in s.replace(";", ",").split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers, "
                              f"actual value: {scale!r}") from None
    else:
        vals = [float(v) for v in scale]
    if len(vals) != n or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ConfigError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers "
                          f"(the diagonal of C), actual value: {scale!r}")
    return tuple(vals)


def _listed(v: Any, *, nested: bool = False) -> tuple | None:
    """A norm or scale setting as a tuple (a scale is itself a list or a string: a list of them is several)."""
    if v is None:
        return None
    if isinstance(v, tuple):
        v = list(v)
    if nested:
        return tuple(v) if isinstance(v, list) and (not v or isinstance(v[0], (list, tuple, str))) else (v,)
    return tuple(v) if isinstance(v, list) else (v,)


@dataclass(frozen=True)
class EvalSettings:
    """An evaluation's own settings, beside the estimator's (:class:`AttackConfig`), validated when built.

    Attributes:
        norms: the norms of the candidate balls, one estimate each, as labels (``("2", "inf")``); None: the
            task's ``p``.
        scales: the scalings C, one estimate each per norm: None/"spec" (the spec's C), "identity", or a diagonal
            (a list or ``"a,b,..."``); None: the spec's only.
        seed: seeds the episodes (episode i resets with seed + i) and every estimate.
        episodes: return episodes.
        n_envs: env copies in lockstep of the black-box rollout engine.
        workers: rollout workers.
        backend: where the workers run: ``"process"``, ``"ray"``, ``"inline"`` or None (process for workers > 1).

    Example:
        >>> EvalSettings(norms=["2", "inf"], episodes=3).norms
        ('2', 'inf')
    """

    norms: Any = None
    scales: Any = None
    seed: int = 0
    episodes: int = 10
    n_envs: int = 64
    workers: int = 1
    backend: str | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for k, lo in (("seed", 0), ("episodes", 0), ("n_envs", 1), ("workers", 1)):
            set_(self, k, _int_at_least(getattr(self, k), k, lo))
            _at_most(getattr(self, k), k)
        if self.norms is not None:
            try:
                labels = tuple(norm_label(parse_norm(p)) for p in _listed(self.norms))
            except (ValueError, TypeError) as e:
                raise ConfigError(str(e)) from None
            set_(self, "norms", labels or None)
        if self.scales is not None:
            set_(self, "scales", _listed(self.scales, nested=True) or None)
        check_backend(self.backend, self.workers)

    def norms_for(self, task_p: Any) -> tuple[str, ...]:
        """The norms to estimate under: these, else the task's."""
        return self.norms if self.norms else (norm_label(task_p),)

    def scales_for(self, n: int) -> tuple[tuple[float, ...] | None, ...]:
        """The scalings as diagonals of C for an n-dimensional state (None: the spec's C)."""
        return tuple(parse_scale(s, n) for s in (self.scales or (None,)))


#: Where rollout workers may run (:mod:`roa_gym.backends`).
BACKENDS = ("inline", "process", "ray")


def check_backend(backend: Any, workers: int) -> str:
    """The backend that runs ``workers`` rollout workers: ``None`` is ``"inline"`` (this process) for one worker
    and ``"process"`` for more.

    Raises:
        ConfigError: an unknown backend, or ``"inline"`` with more than one worker.
    """
    if backend is None:
        return "inline" if workers == 1 else "process"
    if backend not in BACKENDS:
        raise ConfigError(f"expected backend 'inline', 'process' or 'ray', actual value: {backend!r}")
    if backend == "inline" and workers != 1:
        raise ConfigError(f"expected workers=1 for backend 'inline' (rollouts in this process), actual value: "
                          f"workers={workers}; use backend='process' or 'ray' for more workers")
    return backend
#: The evaluation's settings, in order.
EVAL_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(EvalSettings))
#: Other spellings a settings layer may use: a suite's ``norm``/``scale`` (one or a list), its ``seeds`` (one of
#: them: an evaluation runs one seed), and a callback budget's ``p`` (one norm).
ALIASES: dict[str, str] = {"norm": "norms", "scale": "scales", "seeds": "seed", "p": "norms"}
#: Every key a settings layer may hold.
LAYER_KEYS: tuple[str, ...] = (*(k for k in FIELDS if k not in ("p", "seed")), *EVAL_FIELDS, *ALIASES)
#: Keys of a suite's protocol cell (its ``[protocol]`` merged with one ``[[settings]]`` entry): every layer key but
#: the callback's ``p`` (a suite names its norms ``norm``).
PROTOCOL_KEYS: tuple[str, ...] = tuple(k for k in LAYER_KEYS if k != "p")


@dataclass(frozen=True)
class Resolved:
    """The settings of an evaluation, resolved once (:func:`resolve`): the estimator's and the evaluation's.

    ``attack`` has horizon, delta and the criterion's parameter filled in from the task's spec; its ``grad`` is None
    where the gradient mode is left to the loop (:func:`roa_gym.closed_loop.resolve_grad`); its ``p`` and ``seed``
    are set per estimate (:meth:`job`).
    """

    attack: AttackConfig
    evaluation: EvalSettings

    def job(self, p: Any, grad: str | None = None) -> AttackConfig:
        """The settings of one estimate: under norm p, with the evaluation's seed and the gradient mode used."""
        return self.attack.merged(p=p, seed=self.evaluation.seed, grad=grad)


def resolve(task: Any, *layers: Mapping[str, Any] | None, where: str = "the settings") -> Resolved:
    """Every setting of an evaluation, resolved once: the task's ``[attack]`` table < each layer in turn (for
    example a caller's defaults < a suite's protocol cell < what the user gave), horizon and delta from the spec.

    A layer maps :data:`LAYER_KEYS` to values; None values (and None layers) mean "not given". A key neither an
    :class:`AttackConfig` nor an :class:`EvalSettings` field is an error naming the nearest known key. ``task`` None
    (a bare closed loop, e.g. a training callback's loop factory): no ``[attack]`` layer, and horizon and delta are
    left for the estimate to take from the loop's spec.

    Example:
        >>> from roa_gym.tasks import load_task
        >>> r = resolve(load_task("cubic"), {"restarts": 8}, {"norm": ["2", "inf"], "horizon": 30})
        >>> r.attack.restarts, r.attack.horizon, r.evaluation.norms
        (8, 30, ('2', 'inf'))

    Raises:
        ConfigError: an unknown key, an invalid value, or several seeds in one layer.
    """
    file = getattr(task, "path", None) or getattr(task, "name", "the task")
    attack = AttackConfig.from_mapping(dict(getattr(task, "attack", None) or {}), where="[attack]", file=file,
                                       base=AttackConfig(grad=None))
    ev: dict[str, Any] = {}
    for layer in layers:
        if layer is None:
            continue
        layer = dict(layer)
        check_keys(layer, LAYER_KEYS, where=where, file="(arguments)", error=ConfigError)
        given = {ALIASES.get(k, k): v for k, v in layer.items() if v is not None}
        if "seed" in given and isinstance(given["seed"], (list, tuple)):
            seeds = list(given["seed"])
            if len(seeds) != 1:
                raise ConfigError(f"expected one seed in a protocol cell, actual value: seeds = {seeds!r}; evaluate "
                                  f"once per seed (pass seed=...)")
            given["seed"] = seeds[0]
        ev.update({k: v for k, v in given.items() if k in EVAL_FIELDS})
        attack = attack.merged(**{k: v for k, v in given.items() if k not in EVAL_FIELDS})
    return Resolved(attack=attack if task is None else attack.resolved(task.spec), evaluation=EvalSettings(**ev))
#: The settings a leaderboard row shows in its own columns (the rest go into its ``settings`` column);
#: together they are the row key's settings part.
ROW_FIELDS: tuple[str, ...] = ("p", "horizon", "delta", "grad", "update", "restarts", "steps", "rtol", "eps", "seed")
#: The settings under which radii measure the same thing and may be ranked against each other (with the task and
#: the scaling C). A leaderboard has no criterion column: its frame derives one from the ``settings`` text
#: (:func:`roa_gym.leaderboard.to_frame`, ``terminal`` for rows from before criteria had names), with the
#: criterion's parameter (:attr:`AttackConfig.criterion_label`).
GROUP_FIELDS: tuple[str, ...] = ("p", "horizon", "delta", "grad", "criterion")
#: The leaderboard column of a setting, where its name differs.
COLUMN_OF: dict[str, str] = {"p": "norm", "horizon": "T"}


__all__ = ["AttackConfig", "EvalSettings", "Resolved", "resolve", "parse_scale", "ConfigError", "FIELDS",
           "EVAL_FIELDS", "LAYER_KEYS", "PROTOCOL_KEYS", "HELP", "INT_AT_LEAST", "INT_AT_MOST", "ROW_FIELDS",
           "GROUP_FIELDS", "COLUMN_OF", "GRAD_MODES", "UPDATES",
           "CRITERIA"]
