"""Bit-identity of the estimator: a fixed list of estimates through the public API, written to JSON for comparison.

A refactor of the search (:mod:`roa_gym.search`, :mod:`roa_gym.attack`, :mod:`roa_gym.gradients`, ...) must not move a
single bit of what an estimate finds. This script runs a fixed list of small, seeded estimates that together take
every branch of the search, and writes what each found (never a timing):

- ``radius``, ``r_lo``, ``r_hi``, ``r_max``, ``at_cap``, ``n_rollouts``, the counterexample, its loss and source,
  ``best_z``, ``flags``, ``signals``;
- the sampling check: ``check_n``, ``check_failures``, ``check_upper95``, ``check_r``;
- the history: its length and, per level, ``(r, found, n_rollouts)`` with the level's best loss, iterations, largest
  gradient, source and bracket after it;
- the invariant sets found (kind, period, point, whether each fails at T) and what their search cost;
- the profile's counts (rollouts, passes, batch sizes, levels, radii per pass, budget), never its seconds;
- the radii the ``progress`` callback saw.

The cases cover: the cubic system at n = 2 and 10 by autodiff, fd-forward and fd-central; the norms 1, 2 and inf;
``update="pgd"``; ``bisection="plain"``; ``warm_levels=False``; ``ksection=3`` (never ``"auto"``: it depends on
measured batch times); ``budget="adaptive"``; ``accelerate=True``; ``ray_points``; warm starts from a previous
estimate, from a list of estimates and from a state; the hard systems of :mod:`roa_gym.systems.hard` (narrow cone,
saddle manifold, reversed Van der Pol, island); a fixed point and a period-2 orbit found by the invariant-set search;
an island the sampling check finds (with and without check budget: the ``check-failures`` flag); a failing
equilibrium, an isolated one, a flat loss, a stochastic loop (seeded), the whole box, a diverging loop; the criteria
``settle``, ``tail`` and ``survival`` (with a safe box); ``max_levels``; the Yin pendulum torch loop (autodiff and
fd-forward); and a black-box gymnasium loop (Pendulum-v1 with the shipped zoo SAC agent, horizon 20, one restart, two
steps; skipped with a note in the JSON when gymnasium or the agent is missing).

Floats are written with ``repr`` precision (infinities and NaN as the strings ``"inf"``, ``"-inf"``, ``"nan"``), so
equal JSON means equal bits. Only API that has existed since before the search was split into steps is used, so the
script runs on old and new checkouts alike.

Run from the repository root (one core is enough; the whole list takes about a minute or two)::

    OMP_NUM_THREADS=1 python evaluations/benchmarks/estimate_identity.py --out /tmp/identity-new.json

and, to check a refactor against the code before it, run it once in a worktree of the old commit and compare::

    git worktree add /tmp/base fddb560
    (cd /tmp/base && PYTHONPATH=/tmp/base python /path/to/estimate_identity.py --out /tmp/identity-base.json)
    python evaluations/benchmarks/estimate_identity.py --compare /tmp/identity-base.json /tmp/identity-new.json

``--compare A B`` prints every difference (case, field, value in A, value in B) and exits 1 if there is any, 0 when
the two files are identical. ``--only NAME [NAME ...]`` runs a subset of the cases (names as in ``--list``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from roa_gym.closed_loop import TorchClosedLoop  # noqa: E402
from roa_gym.config import AttackConfig  # noqa: E402
from roa_gym.search import estimate_roa  # noqa: E402
from roa_gym.specs import StateSpec  # noqa: E402
from roa_gym.systems import CubicSystem, hard, linear_loop, yin_pendulum_loop  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
#: the shipped zoo agent of the black-box case (relative to the repository this script lives in)
ZOO_SAC = ROOT / "agents" / "rl-zoo" / "sac" / "Pendulum-v1_1"
#: a small budget for the systems built for one branch each
TINY = {"restarts": 2, "steps": 5, "patience": 2, "rtol": 0.01, "n_check": 200}
#: a small budget for the cubic (its horizon 50 instead of 100), which the cases below vary one setting at a time
CB = {"restarts": 2, "steps": 6, "patience": 2, "rtol": 0.005, "probes": 8, "n_check": 50}
#: profile entries that are counts (the rest are seconds, or depend on them)
PROFILE_COUNTS = ("rollouts", "passes", "gradient_passes", "central_rows", "batch_sizes", "levels", "radii_per_pass",
                  "budget", "invariant_rollouts")


# ---- systems built for one branch each (as in tests/test_estimate_trust.py and tests/test_criteria.py) ------------
def _spec(n: int, *, box: float = 1.0, horizon: int = 20, delta: float = 1e-2) -> StateSpec:
    return StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.0,) * n, low=(-box,) * n,
                     high=(box,) * n, horizon=horizon, delta=delta, divergence_bound=1e3)


def _saddle_loop(horizon: int = 50) -> TorchClosedLoop:
    """A stable origin and a failing saddle at (0.6, 0)."""
    s, dt = 0.6, 0.1

    def step(x):
        return torch.stack([x[:, 0] + dt * (-x[:, 0] * (1 - x[:, 0] / s)), 0.9 * x[:, 1]], 1)

    return TorchClosedLoop(step, _spec(2, horizon=horizon, delta=0.01), name="saddle")


def _period2_loop() -> TorchClosedLoop:
    """Origin stable, a failing orbit {(1, 0), (-1, 0)} of period 2."""

    def step(x):
        return torch.stack([-x[:, 0] * (0.5 + 0.5 * x[:, 0] ** 2), 0.5 * x[:, 1]], 1)

    return TorchClosedLoop(step, _spec(2, box=1.5, horizon=40, delta=0.01), name="period2")


def _island_loop() -> TorchClosedLoop:
    """x' = x / 2, except in a disc around (0.5, 0) that contracts onto its centre (fails): not star-shaped."""
    c = torch.tensor([0.5, 0.0], dtype=torch.float64)

    def step(x):
        inside = (((x - c) ** 2).sum(1, keepdim=True) < 0.15 ** 2)
        return torch.where(inside, c + 0.5 * (x - c), 0.5 * x)

    return TorchClosedLoop(step, _spec(2, horizon=20), name="island")


def _bumpy_loop() -> TorchClosedLoop:
    """Contracting except in a cone beyond 0.9 and an island near (0.05, 0.45): failures below cleared levels."""
    u = torch.tensor([1.0, 0.0], dtype=torch.float64)
    c = torch.tensor([0.05, 0.45], dtype=torch.float64)

    def step(x):
        r = torch.linalg.norm(x, dim=1, keepdim=True)
        cos = (x @ u)[:, None] / torch.clamp(r, min=1e-12)
        cone = torch.sigmoid((r - 0.9) / 0.01) * torch.exp(-(1 - cos) / 0.05 ** 2)
        island = torch.exp(-((x - c) ** 2).sum(1, keepdim=True) / 0.04 ** 2)
        return x * (0.85 + 0.5 * cone + 0.5 * island)

    return TorchClosedLoop(step, _spec(2, horizon=15), name="bumpy")


def _offset_loop() -> TorchClosedLoop:
    """Every start settles at (0.3, 0), not at x_e = 0: x_e fails."""
    ct = torch.tensor([0.3, 0.0], dtype=torch.float64)
    return TorchClosedLoop(lambda x: ct + 0.5 * (x - ct), _spec(2, horizon=30), name="offset")


def _stochastic_loop() -> TorchClosedLoop:
    """Seeded noise: the same x0 rolled out twice differs (the generator is built afresh for each case)."""
    gen = torch.Generator().manual_seed(0)

    def step(x):
        return 0.9 * x + 0.01 * torch.randn(x.shape, generator=gen, dtype=x.dtype)

    return TorchClosedLoop(step, _spec(2), name="stochastic")


class _BlackBox:
    """A torch loop with its torch path hidden: only ``simulate`` (finite differences by default)."""

    def __init__(self, loop: TorchClosedLoop) -> None:
        self.spec, self._loop = loop.spec, loop

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        return self._loop.simulate(x0, horizon, delta=delta, tail_from=tail_from)


A_GROW = np.array([[1.04, 0.15], [-0.1, 0.97]])  # a slow unstable spiral: starts drift out of the box


def _cubic(n: int, seed: int = 0) -> TorchClosedLoop:
    return CubicSystem.random(n, seed=seed).closed_loop(horizon=50)


def _gym_pendulum() -> Any:
    """Pendulum-v1 through real gymnasium envs, the shipped zoo SAC agent acting (None when unavailable)."""
    try:
        from roa_gym import load_policy, load_task
        from roa_gym.rollout import GymClosedLoop
    except ImportError:
        return None
    if not ZOO_SAC.exists():
        return None
    return GymClosedLoop(load_task("pendulum-v1"), load_policy(str(ZOO_SAC)), n_envs=8)


# ---- the cases --------------------------------------------------------------------------------------------------
#: name -> (make the loop, estimate_roa keyword arguments); a "warm" entry names an earlier case whose estimate
#: (or a list of earlier cases, or a state) is passed as ``warm_start``.
Case = tuple[Callable[[], Any], dict]
CASES: dict[str, Case] = {
    # the cubic system, every gradient mode, n = 2 and 10 (one case at the default budget)
    "cubic2-autodiff-default": (lambda: _cubic(2), {"n_check": 200}),
    "cubic2-fd-forward": (lambda: _cubic(2), {**CB, "grad": "fd-forward"}),
    "cubic2-fd-central": (lambda: _cubic(2), {**CB, "grad": "fd-central"}),
    "cubic10-autodiff": (lambda: _cubic(10, 1), {**CB, "seed": 1}),
    "cubic10-fd-forward": (lambda: _cubic(10, 1), {**CB, "grad": "fd-forward", "steps": 4}),
    "cubic10-fd-central": (lambda: _cubic(10, 2), {**CB, "grad": "fd-central", "restarts": 1, "steps": 3,
                                                   "probes": 4, "n_check": 20, "rtol": 0.02, "invariant": False}),
    "cubic3-p1": (lambda: _cubic(3, 7), {**CB, "p": 1}),
    "cubic3-pinf": (lambda: _cubic(3, 7), {**CB, "p": "inf"}),
    "cubic3-pinf-fd": (lambda: _cubic(3, 7), {**CB, "p": "inf", "grad": "fd-forward"}),
    "cubic4-pgd": (lambda: _cubic(4, 3), {**CB, "update": "pgd", "steps": 15, "n_check": 0}),
    "cubic4-pgd-p1-fd": (lambda: _cubic(4, 3), {**CB, "update": "pgd", "p": 1, "grad": "fd-forward"}),
    "cubic3-plain-bisection": (lambda: _cubic(3, 1), {**CB, "bisection": "plain"}),
    "cubic3-cold-levels": (lambda: _cubic(3, 1), {**CB, "warm_levels": False}),
    "cubic5-ksection3": (lambda: _cubic(5, 2), {**CB, "ksection": 3}),
    "cubic5-ksection3-fd": (lambda: _cubic(5, 2), {**CB, "ksection": 3, "grad": "fd-forward", "steps": 4}),
    "cubic5-adaptive": (lambda: _cubic(5, 2), {**CB, "budget": "adaptive", "restarts": 4, "n_check": 200}),
    "cubic5-adaptive-accelerate-k3": (lambda: _cubic(5, 2), {**CB, "budget": "adaptive", "restarts": 3,
                                                             "accelerate": True, "ksection": 3, "n_check": 100}),
    "cubic5-accelerate": (lambda: _cubic(5, 2), {**CB, "accelerate": True}),
    "cubic3-ray": (lambda: _cubic(3, 4), {**CB, "ray_points": 4}),
    "cubic3-ray-fd": (lambda: _cubic(3, 4), {**CB, "ray_points": 3, "grad": "fd-forward", "restarts": 1,
                                             "n_check": 20}),
    "cubic3-no-probes": (lambda: _cubic(3, 5), {**CB, "probes": 0, "line_points": 0, "seed": 4}),
    "cubic3-max-levels": (lambda: _cubic(3, 5), {**CB, "max_levels": 3}),
    "cubic3-r-max": (lambda: _cubic(3, 5), {**CB, "r_max": 0.3}),
    "cubic3-C-diag": (lambda: _cubic(3, 5), {**CB, "C": [1.0, 2.0, 0.5], "invariant": False}),
    # warm starts: from one estimate, from a list (another norm), from a state
    "warm-base": (lambda: _cubic(6, 4), {**CB, "n_check": 0}),
    "warm-from-estimate": (lambda: _cubic(6, 4), {**CB, "seed": 1, "warm": "warm-base"}),
    "warm-base-inf": (lambda: _cubic(6, 4), {**CB, "p": "inf", "n_check": 0}),
    "warm-from-list": (lambda: _cubic(6, 4), {**CB, "n_check": 0, "seed": 2, "warm": ["warm-base", "warm-base-inf"]}),
    "warm-from-state": (lambda: _cubic(2), {**CB, "n_check": 0, "warm": [0.3, -0.2]}),
    "warm-adaptive": (lambda: _cubic(6, 4), {**CB, "budget": "adaptive", "restarts": 3, "warm": "warm-base"}),
    # the hard systems
    "narrow-cone": (lambda: hard.narrow_cone_loop(horizon=30), {**TINY, "probes": 16}),
    "narrow-cone-adaptive": (lambda: hard.narrow_cone_loop(horizon=30), {"budget": "adaptive", "steps": 5,
                                                                        "rtol": 0.01, "n_check": 200}),
    "saddle-manifold": (lambda: hard.saddle_manifold_loop(horizon=60), {**TINY}),
    "reversed-vdp": (lambda: hard.reversed_vdp_loop(horizon=60), {**TINY}),
    "hard-island": (lambda: hard.island_loop(horizon=60), {**TINY, "n_check": 300}),
    "hard-island-fd": (lambda: hard.island_loop(horizon=40), {**TINY, "grad": "fd-forward", "n_check": 100}),
    # invariant sets
    "saddle-invariant": (lambda: _saddle_loop(), {"C": np.eye(2), **TINY}),
    "saddle-invariant-fd": (lambda: _BlackBox(_saddle_loop()), {"C": np.eye(2), "grad": "fd-forward", **TINY}),
    "saddle-grad-auto": (lambda: _BlackBox(_saddle_loop()), {"config": {"grad": None, "restarts": 1}, "C": np.eye(2),
                                                             "steps": 3, "n_check": 50}),
    "saddle-no-invariant": (lambda: _saddle_loop(), {"C": np.eye(2), "invariant": False, **TINY}),
    "period2-orbit": (lambda: _period2_loop(), {**TINY}),
    # the sampling check: reopening the bisection, and a spent budget with failures inside
    "island-check-reopens": (lambda: _island_loop(), {"C": np.eye(2), "probes": 0, "restarts": 1, "steps": 3,
                                                      "n_check": 1000, "invariant": False, "seed": 1, "rtol": 0.01}),
    "island-check-budget0": (lambda: _island_loop(), {"C": np.eye(2), "probes": 0, "restarts": 1, "steps": 3,
                                                      "n_check": 1000, "invariant": False, "seed": 1,
                                                      "check_budget": 0}),
    "island-check-adaptive": (lambda: _island_loop(), {"C": np.eye(2), "probes": 0, "restarts": 4, "steps": 3,
                                                       "n_check": 1000, "invariant": False, "seed": 1,
                                                       "budget": "adaptive"}),
    "bumpy-reopens": (lambda: _bumpy_loop(), {"p": 2, "C": np.eye(2), "probes": 0, "restarts": 1, "steps": 3,
                                              "rtol": 0.01, "n_check": 2000, "invariant": False, "seed": 0}),
    "bumpy-probes-k3": (lambda: _bumpy_loop(), {"p": 1, "probes": 8, "restarts": 2, "steps": 5, "rtol": 0.01,
                                                "n_check": 100, "ksection": 3, "seed": 3}),
    # flags
    "equilibrium-fails": (lambda: _offset_loop(), {**TINY}),
    "equilibrium-fails-adaptive": (lambda: _offset_loop(), {**TINY, "budget": "adaptive", "restarts": 4}),
    "isolated-equilibrium": (lambda: linear_loop(3.0 * np.eye(2), horizon=20), {**TINY}),
    "flat-loss": (lambda: linear_loop(0.5 * np.eye(2), horizon=200), {**TINY}),
    "flat-loss-adaptive": (lambda: linear_loop(0.5 * np.eye(2), horizon=200), {**TINY, "budget": "adaptive",
                                                                              "restarts": 4}),
    "stochastic-loop": (lambda: _stochastic_loop(), {**TINY}),
    "stochastic-loop-adaptive": (lambda: _stochastic_loop(), {**TINY, "budget": "adaptive", "restarts": 3}),
    "whole-box": (lambda: linear_loop(np.array([[0.9, 0.1], [0.0, 0.8]]), horizon=200), {"n_check": 100}),
    "diverges": (lambda: linear_loop(10 * np.eye(3), horizon=400), {"n_check": 50}),
    # criteria
    "settle": (lambda: _cubic(3, 2), {**CB, "criterion": "settle", "settle_steps": 10}),
    "settle-default-k": (lambda: _cubic(3, 2), {**CB, "criterion": "settle", "grad": "fd-forward"}),
    "tail": (lambda: _cubic(3, 2), {**CB, "criterion": "tail", "tail_from": 30}),
    "tail-from-alone": (lambda: _cubic(3, 2), {**CB, "tail_from": 40, "grad": "fd-forward", "restarts": 1,
                                               "n_check": 20}),
    "survival-box": (lambda: linear_loop(A_GROW, box=1.0, horizon=25), {"criterion": "survival",
                                                                       "safe_box": [0.5, 0.8], "rtol": 0.005,
                                                                       "n_check": 300}),
    "survival-box-fd": (lambda: linear_loop(A_GROW, box=1.0, horizon=25), {"criterion": "survival",
                                                                          "safe_box": [0.5, 0.8], "rtol": 0.01,
                                                                          "grad": "fd-forward", "n_check": 100}),
    "survival-offset": (lambda: _offset_loop(), {"criterion": "survival", "safe_box": [0.6, 0.6], "rtol": 0.005,
                                                 "n_check": 200}),
    # the Yin pendulum (a torch NN controller)
    "yin-autodiff": (lambda: yin_pendulum_loop(), {"C": np.eye(2), "horizon": 100, "delta": 0.1, "n_check": 100}),
    "yin-fd-forward": (lambda: yin_pendulum_loop(), {"C": np.eye(2), "horizon": 100, "delta": 0.1,
                                                     "grad": "fd-forward", "restarts": 2, "steps": 5,
                                                     "n_check": 100, "rtol": 0.01}),
    "yin-adaptive-p-inf": (lambda: yin_pendulum_loop(), {"p": "inf", "horizon": 100, "delta": 0.1,
                                                         "budget": "adaptive", "accelerate": True, "n_check": 100}),
    # a black-box gymnasium loop
    "gym-pendulum-sac": (_gym_pendulum, {"grad": "fd-forward", "horizon": 20, "restarts": 1, "steps": 2,
                                         "probes": 4, "rtol": 0.05, "n_check": 16, "delta": 0.1}),
}


# ---- what an estimate found -------------------------------------------------------------------------------------
def _num(v: Any) -> Any:
    """JSON-safe, bit-exact: floats as floats (repr round-trips), infinities and NaN as text, tuples as lists."""
    if isinstance(v, dict):
        return {str(k): _num(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_num(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    return v


def record(est: Any, seen: list[float]) -> dict:
    """What an estimate found, without its timings."""
    prof = dict(getattr(est, "profile", {}) or {})
    return _num({
        "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi, "r_max": est.r_max, "at_cap": est.at_cap,
        "n_rollouts": est.n_rollouts, "counterexample": est.counterexample,
        "counterexample_loss": est.counterexample_loss, "counterexample_source": est.counterexample_source,
        "best_z": est.best_z, "flags": list(est.flags), "signals": [list(s) for s in getattr(est, "signals", ())],
        "check_n": est.check_n, "check_failures": est.check_failures, "check_upper95": est.check_upper95,
        "check_r": est.check_r, "len_history": len(est.history),
        "history": [[h.r, h.found, h.n_rollouts, h.best_loss, h.iterations, h.grad_max, h.source, h.r_lo, h.r_hi]
                    for h in est.history],
        "invariant_sets": [[s.kind, s.period, list(s.x), s.fails_at_T] for s in est.invariant_sets],
        "invariant_rollouts": est.invariant_rollouts, "invariant_steps": est.invariant_steps,
        "profile": {k: prof[k] for k in PROFILE_COUNTS if k in prof},
        "settings": [est.norm_label, est.horizon, est.delta, est.grad, est.update, est.restarts, est.steps,
                     est.probes, est.ray_points, est.rtol, est.eps, est.alpha, est.tail_from, est.seed,
                     est.check_budget, est.n_check, est.criterion_label],
        "progress": seen,
    })


def run_cases(names: list[str]) -> dict:
    """Run the named cases in order (earlier estimates feed the warm starts of later ones)."""
    done: dict[str, Any] = {}
    out: dict[str, Any] = {}
    for name in names:
        make, kw = CASES[name]
        kw = dict(kw)
        warm = kw.pop("warm", None)
        config = kw.pop("config", None)
        if config is not None:
            kw["config"] = AttackConfig(**config)
        if isinstance(warm, str):
            kw["warm_start"] = done[warm]
        elif isinstance(warm, list) and warm and all(isinstance(w, str) for w in warm):
            kw["warm_start"] = [done[w] for w in warm]
        elif warm is not None:
            kw["warm_start"] = np.asarray(warm, dtype=float)
        t = time.perf_counter()
        loop = make()
        if loop is None:
            out[name] = {"skipped": "gymnasium or the zoo agent is not available"}
            print(f"{name:32s} skipped", flush=True)
            continue
        seen: list[float] = []
        try:
            est = estimate_roa(loop, progress=lambda lvl, seen=seen: seen.append(lvl.r), **kw)
        finally:
            close = getattr(loop, "close", None)
            if callable(close):
                close()
        done[name] = est
        out[name] = record(est, seen)
        print(f"{name:32s} radius {est.radius:.6g}  [{est.r_lo:.4g}, {est.r_hi:.4g}]  {est.n_rollouts:6d} rollouts  "
              f"{len(est.history):3d} levels  flags {','.join(est.flags) or '-'}  {time.perf_counter() - t:5.1f} s",
              flush=True)
    return out


def with_dependencies(names: list[str]) -> list[str]:
    """The named cases and the earlier cases their warm starts need, in the order of :data:`CASES`."""
    want = set(names)
    for name in names:
        warm = CASES[name][1].get("warm")
        want |= {w for w in ([warm] if isinstance(warm, str) else warm or []) if isinstance(w, str)}
    return [n for n in CASES if n in want]


def compare(a: dict, b: dict) -> list[str]:
    """Every difference between two result files, one line each (empty: identical)."""
    diffs = []
    for name in sorted(set(a) | set(b), key=lambda k: (list(CASES).index(k) if k in CASES else len(CASES), k)):
        if name not in a or name not in b:
            diffs.append(f"{name}: only in {'the first' if name in a else 'the second'} file")
            continue
        ra, rb = a[name], b[name]
        for key in sorted(set(ra) | set(rb)):
            va, vb = ra.get(key, "<missing>"), rb.get(key, "<missing>")
            if json.dumps(va, sort_keys=True) != json.dumps(vb, sort_keys=True):
                diffs.append(f"{name}.{key}: {_short(va)} != {_short(vb)}")
    return diffs


def _short(v: Any, n: int = 300) -> str:
    s = json.dumps(v, sort_keys=True)
    return s if len(s) <= n else s[:n] + "..."


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the results of the cases to this JSON file")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"), help="compare two result files")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these cases")
    ap.add_argument("--list", action="store_true", help="list the case names")
    a = ap.parse_args(argv)
    if a.list:
        print("\n".join(CASES))
        return 0
    if a.compare:
        ra, rb = (json.loads(p.read_text()) for p in a.compare)
        ra, rb = ra.get("cases", ra), rb.get("cases", rb)
        diffs = compare(ra, rb)
        for line in diffs:
            print(line)
        n = len(set(ra) | set(rb))
        print(f"{n} cases: " + (f"{len(diffs)} differences" if diffs else "identical"))
        return 1 if diffs else 0
    if a.out is None:
        ap.error("give --out FILE.json, --compare A.json B.json or --list")
    unknown = [n for n in a.only or () if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; --list names them")
    names = with_dependencies(a.only) if a.only else list(CASES)
    t0 = time.perf_counter()
    cases = run_cases(names)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"cases": cases}, indent=1, sort_keys=True) + "\n")
    print(f"{len(cases)} cases in {time.perf_counter() - t0:.1f} s -> {a.out}")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)  # the timings do not matter, and one thread leaves the other cores to others
    sys.exit(main())
