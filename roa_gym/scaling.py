"""The scaling search: the diagonal C whose ball ``{x : ||C (x - x_e)||_p <= r(C)}`` has the largest volume.

The radius r(C) of a ball is an estimate (:func:`roa_gym.search.estimate_roa`) in the metric C. The set's
volume is ``V_p(n) r^n / det C``, so the search maximises the log-volume::

    log vol(C) = n log r(C) - sum_i log c_i + log V_p(n),   V_p(n) = (2 Gamma(1 + 1/p))^n / Gamma(1 + n/p)

over ``C = diag(exp(u))``. The volume does not change when C is scaled as a whole (r scales with it), so u
is taken with mean zero. Proposals come from CMA-ES (the ``cma`` package) or, as the paper sketches it, from
plain random sampling; each candidate's estimate is warm-started from the best estimate so far (its
counterexample, rescaled to the new metric, is attacked first), so a worse candidate usually costs a few
cheap failing levels.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from roa_gym.closed_loop import ClosedLoop
from roa_gym.search import ROAEstimate, estimate_roa
from roa_gym.specs import log_unit_ball_volume, parse_norm

_log = logging.getLogger(__name__)

METHODS = ("cma", "random")


def log_volume(radius: float, C_diag: np.ndarray, p: Any) -> float:
    """The log-volume of ``{x : ||diag(C_diag) (x - x_e)||_p <= radius}`` (-inf at radius 0)."""
    c = np.asarray(C_diag, dtype=np.float64)
    if radius <= 0:
        return -math.inf
    return c.size * math.log(radius) - float(np.sum(np.log(c))) + log_unit_ball_volume(c.size, p)


@dataclass(frozen=True)
class Candidate:
    """One evaluated scaling: its diagonal (geometric mean 1), radius and log-volume."""

    C_diag: tuple[float, ...]
    radius: float
    log_volume: float
    n_rollouts: int


@dataclass(frozen=True)
class ScalingResult:
    """Outcome of :func:`search_scaling`.

    Attributes:
        C_diag: the best diagonal found (geometric mean 1).
        estimate: its estimate (radius in that metric).
        log_volume: its set's log-volume.
        identity: the estimate at C = I (the search's first candidate).
        log_volume_identity: the log-volume of the C = I ball.
        gain: ``exp(log_volume - log_volume_identity)``, the volume ratio over C = I (>= 1).
        candidates: every candidate, in order.
        method: ``"cma"`` or ``"random"``.
        n_rollouts: rollouts over all candidates.
        wall_s: wall time.
    """

    C_diag: tuple[float, ...]
    estimate: ROAEstimate
    log_volume: float
    identity: ROAEstimate
    log_volume_identity: float
    gain: float
    candidates: tuple[Candidate, ...]
    method: str
    n_rollouts: int
    wall_s: float

    def summary(self) -> str:
        c = ", ".join(f"{v:.4g}" for v in self.C_diag)
        return (f"best C = diag({c}): radius {self.estimate.radius:.4g}, volume {self.gain:.3g}x the C = I ball's "
                f"(radius {self.identity.radius:.4g}); {len(self.candidates)} candidates by {self.method}, "
                f"{self.n_rollouts} rollouts, {self.wall_s:.1f} s")


def search_scaling(loop: ClosedLoop, *, p: Any = 2, method: str = "cma", budget: int = 30, sigma: float = 1.0,
                   max_ratio: float = 100.0, seed: int = 0, **estimate_kwargs: Any) -> ScalingResult:
    """Search diagonal scalings C for the largest-volume ball (module docstring).

    Args:
        loop: the closed loop.
        p: the norm (1, 2 or inf).
        method: ``"cma"`` (CMA-ES on u = log diag C) or ``"random"`` (u drawn from N(0, sigma^2 I)).
        budget: candidates to estimate, C = I included (at least 2).
        sigma: the initial step (CMA-ES) or the spread (random) of u.
        max_ratio: bound on each c_i / geometric mean (C's condition number is at most its square).
        seed: seeds the proposals and every estimate.
        **estimate_kwargs: passed to each :func:`~roa_gym.search.estimate_roa` (horizon, delta, grad, budgets;
            not ``C``, ``p``, ``seed`` or ``warm_start``).
    """
    t0 = time.perf_counter()
    p = parse_norm(p)
    if method not in METHODS:
        raise ValueError(f"expected method in {METHODS}, actual value: {method!r}")
    if isinstance(budget, bool) or int(budget) != budget or budget < 2:
        raise ValueError(f"expected an integer budget >= 2 (C = I and at least one candidate), "
                         f"actual value: {budget!r}")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ValueError(f"expected sigma > 0, actual value: {sigma!r}")
    if not (max_ratio > 1 and math.isfinite(max_ratio)):
        raise ValueError(f"expected max_ratio > 1, actual value: {max_ratio!r}")
    taken = {"C", "p", "seed", "warm_start"} & set(estimate_kwargs)
    if taken:
        raise ValueError(f"search_scaling sets {sorted(taken)} itself; remove them from the estimate arguments")
    n = loop.spec.n
    bound = math.log(max_ratio)
    candidates: list[Candidate] = []
    best: dict[str, Any] = {}

    def evaluate(u: np.ndarray) -> float:
        u = np.clip(np.asarray(u, dtype=np.float64) - np.mean(u), -bound, bound)
        c = np.exp(u - np.mean(u))
        est = estimate_roa(loop, p=p, C=c, seed=seed, warm_start=best.get("estimate"), **estimate_kwargs)
        lv = log_volume(est.radius, c, p)
        candidates.append(Candidate(tuple(float(v) for v in c), float(est.radius), lv, int(est.n_rollouts)))
        diag = ", ".join(f"{v:.3g}" for v in c)
        _log.info(f"search_scaling: candidate {len(candidates)} of {budget}: C = diag({diag}), radius "
                  f"{est.radius:.4g}, log volume {lv:.4g} ({est.n_rollouts} rollouts)")
        if not best or lv > best["log_volume"]:
            best.update(estimate=est, log_volume=lv, C_diag=c)
        return lv

    evaluate(np.zeros(n))
    identity, lv_identity = best["estimate"], best["log_volume"]
    rng = np.random.default_rng(seed)
    if n > 1:
        if method == "random":
            for _ in range(budget - 1):
                evaluate(rng.normal(0.0, sigma, size=n))
        else:
            import cma

            es = cma.CMAEvolutionStrategy(np.zeros(n), sigma, {
                "seed": int(seed) + 1, "bounds": [-bound, bound], "verbose": -9, "maxfevals": budget - 1,
                "popsize": max(4, 4 + int(3 * math.log(n)))})
            while len(candidates) < budget and not es.stop():
                xs = es.ask()[: budget - len(candidates)]
                vals = [-evaluate(np.asarray(x)) for x in xs]
                vals = [v if math.isfinite(v) else 1e9 for v in vals]  # radius 0: worst
                if len(xs) < es.popsize:
                    break  # the budget ends inside a generation: nothing more to tell CMA-ES
                es.tell(xs, vals)
    gain = math.exp(best["log_volume"] - lv_identity) if math.isfinite(lv_identity) else math.inf
    return ScalingResult(
        C_diag=tuple(float(v) for v in best["C_diag"]), estimate=best["estimate"], log_volume=best["log_volume"],
        identity=identity, log_volume_identity=lv_identity, gain=gain, candidates=tuple(candidates),
        method=method, n_rollouts=sum(c.n_rollouts for c in candidates), wall_s=time.perf_counter() - t0)


__all__ = ["search_scaling", "ScalingResult", "Candidate", "log_volume", "log_unit_ball_volume", "METHODS"]
