"""Failure criteria: what "x0 fails" means, and the loss the attack climbs to find such an x0.

Every criterion is a running maximum over a window of steps of a per-state loss, compared with a threshold
(docs/method.md §1, "Criteria"):

- ``terminal`` (the default): ``L = ||d(x_T, x_e)||^2``; fails when ``L > delta``.
- ``tail``: ``L = max_{t0 <= t <= T} ||d(x_t, x_e)||^2`` (``tail_from`` = t0, default ``ceil(T / 2)``).
- ``settle``: within delta at each of the last k steps (``settle_steps`` = k, default ``ceil(T / 10)``), that is
  ``tail`` with ``t0 = T - k + 1``; its parameter counts back from T, so it follows a changed horizon.
- ``survival``: fails only on termination (where the spec says termination is failure), divergence, or leaving
  the safe box at some step 0..T. The indicator is flat almost everywhere, so the loss is a smooth surrogate, the
  largest normalised excursion toward the box's boundary, ``L = max_{0 <= t <= T} max_i d_i(x_t) / h_i`` (``h_i``
  the box's half-width on the side d_i points to; L > 1 is outside). Without a safe box, the spec's admissible
  box (and the divergence bound where it is infinite) normalises the surrogate, and only termination and
  divergence fail.

Termination and divergence fail under every criterion (where the spec says termination is failure), with the
loss :data:`~roa_gym.closed_loop.FAIL_LOSS`.

Where the whole candidate ball lies inside the safe box, no start fails at step 0, and the estimate's surrogate runs
over steps 1..T (:func:`inner_radius`; the start's own excursion only pulls the gradient to the axes, where a start
touches the face and never crosses it).

A :class:`Criterion` is what the closed loops need to score a rollout: it is made once per estimate
(:func:`make_criterion`) from the resolved :class:`~roa_gym.config.AttackConfig`, and :class:`~roa_gym.gradients.
Objective` is the one place that hands it to the loops. The distance criteria reach any closed loop through its
``tail_from`` argument (``terminal``: None; ``tail`` / ``settle``: their first step); ``survival`` needs a loop
whose ``simulate`` (and ``torch_loss``, for autodiff) takes ``criterion=``, as
:class:`~roa_gym.closed_loop.TorchClosedLoop` and :class:`~roa_gym.rollout.GymClosedLoop` do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The criteria, the default first.
CRITERIA: tuple[str, ...] = ("terminal", "settle", "tail", "survival")


def default_settle_steps(horizon: int) -> int:
    """k of ``settle`` when none is given: 10% of T, at least 1 step (``ceil(T / 10)``)."""
    return max(1, math.ceil(int(horizon) / 10))


def default_tail_from(horizon: int) -> int:
    """t0 of ``tail`` when none is given: the second half of the horizon (``ceil(T / 2)``)."""
    return max(1, math.ceil(int(horizon) / 2))


@dataclass(frozen=True)
class Criterion:
    """A failure criterion as the closed loops evaluate it (picklable: it travels to rollout workers).

    Attributes:
        name: one of :data:`CRITERIA`.
        delta: the distance threshold (``terminal``, ``tail``, ``settle``).
        start: the first step of the running max (None: the state at T only; 0: x_0 included).
        lo, hi: ``survival``: the box as offsets from x_e, per coordinate (lo < 0 < hi; infinite where unbounded).
        box_fails: ``survival``: leaving the box is failure (a safe box was given); else the box only scales the
            surrogate.
    """

    name: str = "terminal"
    delta: float = 1e-2
    start: int | None = None
    lo: tuple[float, ...] | None = None
    hi: tuple[float, ...] | None = None
    box_fails: bool = False

    @property
    def threshold(self) -> float:
        """A rollout whose loss exceeds this fails (``inf``: only termination and divergence do)."""
        if self.name != "survival":
            return self.delta
        return 1.0 if self.box_fails else math.inf

    @property
    def loss_scale(self) -> float:
        """The loss change that matters (the flat-loss flag compares gradients with it): delta, or 1 for the
        survival surrogate (1 is the box's boundary)."""
        return 1.0 if self.name == "survival" else self.delta

    @property
    def tail_from(self) -> int | None:
        """The distance criteria as the ``tail_from`` argument every closed loop takes (None: terminal)."""
        return self.start

    def state_loss(self, spec: Any, x: np.ndarray) -> np.ndarray:
        """The per-state loss of a batch of states (..., n) -> (...), numpy."""
        if self.name != "survival":
            return spec.loss(x)
        d = spec.diff(x)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.maximum(d / np.asarray(self.hi), d / np.asarray(self.lo))
        return np.max(np.nan_to_num(r, nan=np.inf), axis=-1)

    def torch_state_loss(self, d):
        """The per-state loss of a batch of differences ``d(x, x_e)`` (B, n), torch, differentiable."""
        import torch

        if self.name != "survival":
            return (d * d).sum(dim=1)
        hi = torch.as_tensor(self.hi, dtype=d.dtype)
        lo = torch.as_tensor(self.lo, dtype=d.dtype)
        return torch.maximum(d / hi, d / lo).amax(dim=1)

    def describe(self) -> str:
        """One line: the criterion and its parameter."""
        if self.name == "terminal":
            return f"terminal: x0 fails when ||d(x_T, x_e)||^2 > delta = {self.delta:g}"
        if self.name in ("tail", "settle"):
            return (f"{self.name}: x0 fails when ||d(x_t, x_e)||^2 > delta = {self.delta:g} at some step t >= "
                    f"{self.start}")
        box = "leaving the safe box" if self.box_fails else "(no safe box)"
        return f"survival: x0 fails on termination, divergence or {box} at some step 0..T"


def label(criterion: str, *, tail_from: Any = None, settle_steps: Any = None, safe_box: Any = None) -> str:
    """A criterion with its parameter as short text, for tables and ranking groups: ``"terminal"``,
    ``"tail(t0=50)"``, ``"settle(k=20)"``, ``"survival"`` / ``"survival(box=...)"``."""
    if criterion == "tail":
        return f"tail(t0={tail_from})" if tail_from is not None else "tail"
    if criterion == "settle":
        return f"settle(k={settle_steps})" if settle_steps is not None else "settle"
    if criterion == "survival" and safe_box is not None:
        return f"survival(box={box_text(safe_box)})"
    return str(criterion)


def _num(v: float) -> str:
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:g}" if v == int(v) and abs(v) < 1e15 else repr(float(v))


def box_text(safe_box: Any) -> str:
    """Canonical text of a safe box (half-widths ``[a,b]`` or ``{low:[..],high:[..]}``)."""
    if isinstance(safe_box, dict):
        return "{" + ",".join(f"{k}:[{','.join(_num(v) for v in safe_box[k])}]" for k in ("low", "high")) + "}"
    return "[" + ",".join(_num(float(v)) for v in safe_box) + "]"


def box_offsets(spec: Any, safe_box: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The box as (lo, hi) offsets from x_e: a safe box (half-widths, or absolute low/high), or, for None, the
    spec's admissible box with the divergence bound where it is unbounded."""
    xe = spec.xe
    if safe_box is None:
        lo = np.asarray(spec.low, float) - xe
        hi = np.asarray(spec.high, float) - xe
        b = spec.divergence_bound
        lo, hi = np.where(np.isfinite(lo), lo, -b), np.where(np.isfinite(hi), hi, b)
        for i in spec.periodic:  # an angle's wrapped distance is at most pi
            lo[i], hi[i] = max(lo[i], -math.pi), min(hi[i], math.pi)
    elif isinstance(safe_box, dict):
        lo = np.asarray(safe_box["low"], float) - xe
        hi = np.asarray(safe_box["high"], float) - xe
    else:
        h = np.asarray(safe_box, float)
        lo, hi = -h, h
    return tuple(float(v) for v in lo), tuple(float(v) for v in hi)


def inner_radius(criterion: Criterion, C: Any, p: Any) -> float:
    """The largest radius r with ``{x : ||C d(x, x_e)||_p <= r}`` inside a survival criterion's box (``inf`` for the
    other criteria): coordinate i of ``C^-1 z`` reaches ``r ||row_i(C^-1)||_q`` (q the dual of p)."""
    if criterion.lo is None or criterion.hi is None:
        return math.inf
    from roa_gym.specs import dual_norm, norm, parse_norm

    h = np.minimum(-np.asarray(criterion.lo, float), np.asarray(criterion.hi, float))
    rows = norm(np.linalg.inv(np.asarray(C, float)), dual_norm(parse_norm(p)), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        caps = np.where(rows > 0, h / rows, np.inf)
    return float(np.min(caps))


def make_criterion(config: Any, spec: Any) -> Criterion:
    """The :class:`Criterion` of a resolved :class:`~roa_gym.config.AttackConfig` on a spec."""
    name, T, delta = config.criterion, int(config.horizon), float(config.delta)
    if name == "survival":
        lo, hi = box_offsets(spec, config.safe_box)
        return Criterion("survival", delta, 0, lo, hi, box_fails=config.safe_box is not None)
    if name == "settle":
        k = config.settle_steps if config.settle_steps is not None else default_settle_steps(T)
        return Criterion("settle", delta, T - int(k) + 1)
    if name == "tail":
        t0 = config.tail_from if config.tail_from is not None else default_tail_from(T)
        return Criterion("tail", delta, int(t0))
    return Criterion("terminal", delta, None)


def describe_estimate(estimate: Any) -> str:
    """The criterion of an estimate in words, for scorecards: ``"settle(k=20): x0 fails when ..."``."""
    name = getattr(estimate, "criterion", "terminal")
    lab = getattr(estimate, "criterion_label", name)
    cfg = getattr(estimate, "config", None)
    delta = f"delta = {estimate.delta:g}"
    hard = "termination (where it is failure) or divergence"
    if name == "terminal":
        return f"{lab}: x0 fails when ||d(x_T, x_e)||^2 > {delta}, or on {hard}"
    if name == "settle":
        k = getattr(cfg, "settle_steps", None)
        return f"{lab}: x0 fails when ||d(x_t, x_e)||^2 > {delta} at any of the last {k} steps, or on {hard}"
    if name == "tail":
        return f"{lab}: x0 fails when ||d(x_t, x_e)||^2 > {delta} at any step t >= {estimate.tail_from}, or on {hard}"
    box = getattr(cfg, "safe_box", None)
    where = f"or leaving the safe box {box_text(box)} at some step 0..T" if box is not None else "(no safe box)"
    return f"{lab}: x0 fails only on {hard} {where}; delta is not used"


def explain_equilibrium_failure(estimate: Any) -> str:
    """Why x_e itself failed (an estimate with the ``equilibrium-fails`` flag), in words, with the criteria that
    fit; "" for an estimate without the flag."""
    if "equilibrium-fails" not in getattr(estimate, "flags", ()):
        return ""
    info = dict((getattr(estimate, "extra", None) or {}).get("equilibrium", {}))
    crit = getattr(estimate, "criterion", "terminal")
    T = estimate.horizon
    if info.get("diverged") or info.get("terminated"):
        what = "diverges" if info.get("diverged") else "terminates"
        at = f" at step {info['steps']}" if info.get("steps") is not None else ""
        return (f"Radius 0: the rollout from x_e itself {what}{at} of T = {T}: the agent does not hold the "
                f"equilibrium at all, under any criterion (check the task's equilibrium and the agent's task).")
    if crit == "survival":
        return (f"Radius 0: the rollout from x_e itself leaves the safe box within T = {T} steps (surrogate "
                f"{info.get('loss', float('nan')):.3g} > 1): widen --safe-box, or check the task's equilibrium.")
    loss = info.get("loss", float("nan"))
    where = "at T" if crit == "terminal" else "in the criterion's window"
    tips = ["--criterion survival (the goal of stay-up tasks: no termination, no divergence)",
            f"a --delta above {loss:.3g}"]
    return (f"Radius 0: the agent keeps the system going from x_e (no termination or divergence in T = {T} steps) "
            f"but never settles within delta there: ||d(x_t, x_e)||^2 reaches {loss:.3g} > delta = "
            f"{estimate.delta:g} {where}. Try " + ", or ".join(tips) + ".")


__all__ = ["CRITERIA", "Criterion", "make_criterion", "inner_radius", "default_settle_steps", "default_tail_from",
           "label", "box_text", "box_offsets", "describe_estimate", "explain_equilibrium_failure"]
