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
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from roa_gym.attack import UPDATES
from roa_gym.errors import Error, check_keys
from roa_gym.gradients import GRAD_MODES
from roa_gym.specs import norm_label, parse_norm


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
        update: ``"boundary"`` or ``"pgd"``.
        restarts, steps, patience, probes, ray_points, line_points: the attack's budget per level
            (see :func:`roa_gym.search.estimate_roa`).
        rtol: the bracket's relative tolerance, 0 < rtol < 1.
        eps: the finite-difference step (C-coordinates).
        alpha: the pgd step as a fraction of r.
        tail_from: the tail loss from this step on (None: the loss at T).
        r_max: the cap (None: the largest ball inside the spec's box).
        n_check: samples of the sampling check (0: none).
        check_budget: rollouts after the first check (None: 4 n_check).
        invariant: the invariant-set search: ``"auto"``, True, False or a dict of its options.
        seed: seeds every random draw.
        max_levels: bisection levels per round of the check.
    """

    p: Any = 2
    horizon: int | None = None
    delta: float | None = None
    grad: str | None = "autodiff"
    update: str = "boundary"
    restarts: int = 4
    steps: int = 20
    rtol: float = 2e-3
    eps: float = 1e-4
    alpha: float = 0.25
    patience: int = 3
    probes: int = 32
    ray_points: int = 0
    line_points: int = 4
    tail_from: int | None = None
    r_max: float | None = None
    n_check: int = 1000
    check_budget: int | None = None
    invariant: Any = "auto"
    seed: int = 0
    max_levels: int = 60

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        try:
            set_(self, "p", parse_norm(self.p))
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        if self.horizon is not None:
            set_(self, "horizon", _int_at_least(self.horizon, "horizon T", 1))
        if self.delta is not None:
            set_(self, "delta", _positive(self.delta, "delta"))
        if self.grad is not None and self.grad not in GRAD_MODES:
            raise ConfigError(f"expected grad in {GRAD_MODES}, actual value: {self.grad!r}")
        if self.update not in UPDATES:
            raise ConfigError(f"expected update in {UPDATES}, actual value: {self.update!r}")
        for k, lo in (("restarts", 0), ("steps", 0), ("patience", 1), ("probes", 0), ("ray_points", 0),
                      ("line_points", 0), ("n_check", 0), ("seed", 0), ("max_levels", 1)):
            set_(self, k, _int_at_least(getattr(self, k), k, lo))
        if self.check_budget is not None:
            set_(self, "check_budget", _int_at_least(self.check_budget, "check_budget", 0))
        set_(self, "rtol", _positive(self.rtol, "rtol", 1.0))
        for k in ("eps", "alpha"):
            set_(self, k, _positive(getattr(self, k), k))
        if self.r_max is not None:
            set_(self, "r_max", _positive(self.r_max, "r_max"))
        if self.tail_from is not None:
            set_(self, "tail_from", _int_at_least(self.tail_from, "tail_from", 1))
            if self.horizon is not None and self.tail_from > self.horizon:
                raise ConfigError(f"expected 1 <= tail_from <= T={self.horizon}, actual value: {self.tail_from!r}")
        if not (self.invariant in ("auto", True, False) or isinstance(self.invariant, Mapping)):
            raise ConfigError(f"expected invariant 'auto', True, False or a dict of options, actual value: "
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
        """This config with the given settings replaced; None means "keep this one's"."""
        check_keys(given, FIELDS, where="the estimator settings", file="(arguments)", error=ConfigError)
        return dataclasses.replace(self, **{k: v for k, v in given.items() if v is not None})

    def resolved(self, spec: Any) -> AttackConfig:
        """Horizon, delta and the tail loss's start filled in from the spec (the values an estimate will use)."""
        return dataclasses.replace(self, horizon=self.horizon if self.horizon is not None else spec.horizon,
                                   delta=self.delta if self.delta is not None else spec.delta,
                                   tail_from=self.tail_from if self.tail_from is not None else spec.tail_from)

    # ---- views -----------------------------------------------------------------------------------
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
        return d

    def key_text(self, exclude: tuple[str, ...] = ()) -> str:
        """A canonical text of every setting (``name=value;...``), for keys: equal configs, equal texts."""
        d = self.to_dict()
        d["check_budget"] = self.effective_check_budget
        return ";".join(f"{k}={_canon(d[k])}" for k in FIELDS if k not in exclude)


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
#: The settings a leaderboard row shows in its own columns (the rest go into its ``settings`` column);
#: together they are the row key's settings part.
ROW_FIELDS: tuple[str, ...] = ("p", "horizon", "delta", "grad", "update", "restarts", "steps", "rtol", "eps", "seed")
#: The settings under which radii measure the same thing and may be ranked against each other (with the task and
#: the scaling C).
GROUP_FIELDS: tuple[str, ...] = ("p", "horizon", "delta", "grad")
#: The leaderboard column of a setting, where its name differs.
COLUMN_OF: dict[str, str] = {"p": "norm", "horizon": "T"}


__all__ = ["AttackConfig", "ConfigError", "FIELDS", "ROW_FIELDS", "GROUP_FIELDS", "COLUMN_OF", "GRAD_MODES", "UPDATES"]
