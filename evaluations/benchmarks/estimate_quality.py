"""Estimate quality: r_hat against a known truth, the paper's attack beside estimate_roa's defaults, same run.

Cases (C = I throughout but for the zoo A2C linf row):

- three thin failing arcs of ``roa_gym.systems.thin_arc`` (2-D, 4-D, 6-D) under ``criterion="survival"``: a fast
  start overshoots the box face at the first step in a narrow window of directions; truth by a 1-D maximisation
  (checked by numpy rollouts); seeds 0..4, the default attack by autodiff and fd-forward, the paper's beside it; the
  6-D loop once more with the box as the episode's termination (a failure) instead of a safe box;
- four hard 2-D loops of ``roa_gym.systems.hard`` (narrow cone, saddle with a curved stable manifold,
  reversed Van der Pol, a second basin), l2; truth by their ``*_truth`` functions (a bisection on the
  growth ray, or a dense polar scan);
- the Yin pendulum, T = 500, delta = 0.1, l2 and linf; truth by a dense scan along rays (circles for
  l2, squares for linf) in numpy;
- the cubic system for n = 2 ... 100, T = 100, delta = 1e-2, l2; truth ``r* = lambda_max(M)^(-1/2)``;
- the rl-zoo Pendulum-v1 agents (SAC, PPO, A2C) at T = 60, 100, 200, delta = 0.1, l2; the truth is an
  upper bound: the smaller of the saddle fixed point's norm (where the saturated torque no longer holds
  gravity: the root of 15 sin(theta) + 3 u(theta, 0) in the torch loop's one-step map) and a dense polar
  grid of the torch loop inside radius 0.45 ("grid");
- the zoo A2C agent's leaderboard row in linf (``zoo-a2c-linf``: T = 60, delta = 0.05, the spec's C, as the
  zoo-pendulum suite runs it), seeds 0..4: its failing set near the linf sphere's corners is a thin band (the
  corner fails at r = 0.0809-0.0810 and not just above), where single seeds closed 8-46% above the best; the truth
  is an upper bound, the smaller of a polar scan along squares and a fine scan of the four corner rays.

Attacks, each with ``estimate_roa``:

- ``paper``: the attack as published, ``restarts=1, probes=0, n_check=0, invariant=False, check_budget=0,
  line_points=0, grad="fd-central"``, boundary update, on the torch loop (finite differences work on it as
  on a black box), and no ridge search outside survival (``ridge_points=0``);
  ``restarts=1`` is one random start per level *plus* the project's warm starts (the last counterexample
  and the previous level's best point), which the published attack does not have;
- ``default``: estimate_roa's defaults with ``grad="autodiff"`` on the torch loop; for the zoo agents also
  ``grad="fd-forward"`` on ``roa_gym.rollout.GymClosedLoop`` (64 gymnasium env copies, the black box).

A case passes when ``truth * 0.95 <= r_hat <= truth * 1.005``. A second table compares the default attack
on the smooth cases (Yin and cubic) with ``evaluations/results/estimate_quality_baseline.json``, the same
calls at commit 7450553 (``evaluations/benchmarks/smooth_reference.py``): radii within 0.5%, rollouts at
most 1.5x.

Writes ``evaluations/results/estimate_quality.{json,md}`` (after every case, so a long run leaves partial
results) and prints the markdown::

    python evaluations/benchmarks/estimate_quality.py              # everything (about 30 min on 2 cores)
    python evaluations/benchmarks/estimate_quality.py --quick      # cubic n <= 10, zoo T = 60, default attack
    python evaluations/benchmarks/estimate_quality.py --only island yin-l2 zoo-sac
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.search import estimate_roa  # noqa: E402
from roa_gym.specs import wrap_angle  # noqa: E402
from roa_gym.systems import hard  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "results"
#: The paper's attack as published: one random start per level (no warm starts between levels), central differences,
#: the boundary update, plain bisection (the midpoint), no probes, no line search, no check, no invariant sets.
PAPER = dict(restarts=1, probes=0, n_check=0, invariant=False, check_budget=0, line_points=0, grad="fd-central",
             update="boundary", bisection="plain", warm_levels=False, budget="full", ksection=1, accelerate=False)
#: The "default" attack of this benchmark: estimate_roa's defaults (the adaptive budget and Anderson acceleration)
NEW_SEARCH: dict = {}
PASS_LO, PASS_HI = 0.95, 1.005
SMOOTH_RADIUS_TOL, SMOOTH_ROLLOUT_MAX = 0.005, 1.5
CUBIC_NS = (2, 5, 10, 20, 50, 100)
ZOO_TS = (60, 100, 200)
ZOO_ALGOS = ("sac", "ppo", "a2c")
ZOO_GRID_R = 0.45

HARD = {
    "narrow-cone": (hard.narrow_cone_loop, hard.narrow_cone_truth,
                    "bisection on the ray theta0 (the radius map is monotone, growth largest there), to 1e-12"),
    "saddle-manifold": (hard.saddle_manifold_loop, hard.saddle_manifold_truth,
                        "dense polar scan (2000 rays, step 0.01, refined to 1e-4, then bisected); "
                        f"T -> inf: {hard.saddle_manifold_limit_radius():.6f}"),
    "reversed-vdp": (hard.reversed_vdp_loop, hard.reversed_vdp_truth,
                     "dense polar scan (2000 rays, step 0.01, refined to 1e-4, then bisected)"),
    "island": (hard.island_loop, hard.island_truth,
               "dense polar scan (2000 rays, step 0.01, refined to 1e-4, then bisected)"),
}


def git_state() -> dict:
    """The checkout's commit and its uncommitted changes under roa_gym/ (what the numbers were made with)."""
    root = Path(__file__).resolve().parents[2]

    def git(*a):
        return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True, check=True).stdout

    try:
        return {"commit": git("rev-parse", "--short", "HEAD").strip(),
                "uncommitted": [ln[3:] for ln in git("status", "--porcelain", "--", "roa_gym").splitlines() if ln]}
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "uncommitted": []}


# ---- running one estimate ----------------------------------------------------------------------------------
def run_attack(loop, attack: str, *, p, C, T: int, delta: float, grad: str | None = None, seed: int = 0,
               **criterion) -> dict:
    """One estimate; what the tables need from it (``criterion``: the criterion's settings, default terminal)."""
    kw = dict(PAPER) if attack == "paper" else {"grad": grad, **NEW_SEARCH}
    kw.update(criterion)
    if attack == "paper" and criterion.get("criterion") != "survival":
        kw["ridge_points"] = 0  # the published attack has no ridge search (under survival it keeps the default's)
    t0 = time.perf_counter()
    est = estimate_roa(loop, p=p, C=C, horizon=T, delta=delta, seed=seed, **kw)
    wall = time.perf_counter() - t0
    inv_eq = est.invariant_steps / T
    return {"attack": attack, "grad": est.grad, "seed": seed, "r_hat": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi,
            "at_cap": est.at_cap, "n_rollouts": est.n_rollouts, "invariant_rollout_equiv": inv_eq,
            "total_rollout_equiv": est.n_rollouts + inv_eq, "wall_s": wall, "flags": list(est.flags),
            "counterexample_source": est.counterexample_source,
            "counterexample": None if est.counterexample is None else list(est.counterexample),
            "check_failures": est.check_failures, "check_n": est.check_n,
            "invariant_sets": [s.describe() for s in est.invariant_sets]}


#: The thin-arc cases' own requirement (issue 37): within 1% of the truth, every seed, never above it by more than 1%.
THIN_TOL = 0.01
THIN_SEEDS = (0, 1, 2, 3, 4)


def verdict(r_hat: float, truth: float) -> bool:
    return truth * PASS_LO <= r_hat <= truth * PASS_HI


# ---- truths -----------------------------------------------------------------------------------------------
def yin_truth(p, T: int = 500, delta: float = 0.1, *, n_rays: int = 720, r_max: float = 1.6) -> float:
    """Yin pendulum: first failure along rays (circles for l2, squares for linf), numpy rollouts."""
    from roa_gym.systems.pendulum import yin_plant_step, yin_weights

    W1, W2, W3 = yin_weights()

    def fails(x):
        with np.errstate(all="ignore"):
            for _ in range(T):
                x = yin_plant_step(x, np.tanh(np.tanh(x @ W1.T) @ W2.T) @ W3.T)
            fin = np.all(np.isfinite(x), axis=1)
            d = np.where(fin[:, None], np.stack([wrap_angle(x[:, 0]), x[:, 1]], 1), 0.0)
            return ~fin | (np.max(np.abs(d), axis=1) > 1e3) | (np.sum(d * d, axis=1) > delta)

    return hard.polar_scan_radius(fails, r_max, n_rays=n_rays, h=0.01, tol=1e-4, p=p)


def zoo_saddle(loop) -> dict:
    """The saturated-torque saddles (theta*, 0): roots of theta_dot' (theta, 0) where it turns from - to +."""
    th = np.linspace(-1.0, 1.0, 200_001)

    def g(t):
        with torch.no_grad():
            x = torch.as_tensor(np.stack([np.atleast_1d(t), np.zeros_like(np.atleast_1d(t))], 1), dtype=torch.float64)
            return loop.step(x).numpy()[:, 1]

    v = g(th)
    idx = np.flatnonzero((v[:-1] < 0) & (v[1:] >= 0))  # gravity wins beyond: a saddle, not the stable point

    def bisect(lo, hi):
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if g(mid)[0] < 0 else (lo, mid)
        return 0.5 * (lo + hi)

    roots = [bisect(th[i], th[i + 1]) for i in idx]
    pos = min((r for r in roots if r > 0), default=math.inf)
    neg = max((r for r in roots if r < 0), default=-math.inf)
    nearest = min(pos, -neg)
    return {"theta_pos": pos, "theta_neg": neg, "norm": nearest,
            "a_max_implied": 5.0 * math.sin(nearest) if math.isfinite(nearest) else math.nan}


def zoo_grid(loop, T: int, delta: float) -> float:
    """Polar grid of the torch loop inside radius 0.45 (720 rays, step 0.005, refined to 1e-4)."""

    def fails(x):
        return loop.simulate(x, T, delta=delta).failed

    return hard.polar_scan_radius(fails, ZOO_GRID_R, n_rays=720, h=0.005, tol=1e-4, chunk=100_000)


def zoo_linf_truth(loop, scale, T: int, delta: float) -> tuple[float, str]:
    """An upper bound on a 2-D zoo loop's linf radius in C = diag(scale): the smaller of a polar scan along squares
    (2000 rays, step 0.002 to 0.2, refined to 1e-5) and a scan of the four corner rays (step 1e-6 on [0.05, 0.1])."""
    c, xe = np.asarray(scale, float), np.asarray(loop.spec.xe, float)

    def fails(z):
        return loop.simulate(xe + z / c, T, delta=delta).failed

    polar = hard.polar_scan_radius(fails, 0.2, n_rays=2000, h=0.002, tol=1e-5, p=math.inf, chunk=100_000)
    r = np.arange(0.05, 0.1, 1e-6)
    corners = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        f = fails(np.stack([sx * r, sy * r], 1))
        corners.append(float(r[np.argmax(f)]) if f.any() else math.inf)
    how = (f"min(polar scan along squares {polar:.6f}: 2000 rays, step 0.002 to 0.2, refined to 1e-5; corner rays "
           f"{', '.join(f'{v:.6f}' for v in corners)}: step 1e-6 on [0.05, 0.1]): an upper bound")
    return min(polar, *corners), how


# ---- the benchmark ----------------------------------------------------------------------------------------
class Bench:
    def __init__(self, args, meta, baseline):
        self.args, self.meta, self.baseline = args, meta, baseline
        self.rows: list[dict] = []
        self.truths: list[dict] = []
        self.smooth: list[dict] = []

    def selected(self, name: str, group: str) -> bool:
        only = self.args.only
        return not only or any(o in (group, name) or name.startswith(o + "-") for o in only)

    def attacks(self, extra_fd_loop=None):
        out = [("default", "autodiff", "torch")]
        if not self.args.quick:
            out.insert(0, ("paper", "fd-central", "torch"))
            if extra_fd_loop is not None:
                out.append(("default", "fd-forward", "gym"))
        return out

    def record(self, case: dict, res: dict) -> None:
        row = {**case, **res, "ratio": res["r_hat"] / case["truth"], "pass": verdict(res["r_hat"], case["truth"])}
        self.rows.append(row)
        print(f"  {row['case']:<16} {row.get('note', ''):<8} {row['attack']:<8} {row['grad']:<10} {row['loop']:<5} "
              f"r_hat {row['r_hat']:.5f} truth {row['truth']:.5f} ratio {row['ratio']:.4f} "
              f"{'pass' if row['pass'] else 'MISS'} rollouts {row['n_rollouts']} "
              f"(+{row['invariant_rollout_equiv']:.0f}) "
              f"{row['wall_s']:.1f} s flags {','.join(row['flags']) or '-'} src {row['counterexample_source'] or '-'}",
              flush=True)
        self.write()

    def truth(self, **t) -> None:
        self.truths.append(t)
        print(f"truth {t['case']} {t.get('note', '')}: {t['truth']:.6f} ({t['how']}; {t['wall_s']:.1f} s)", flush=True)

    def smooth_row(self, case: str, grad: str, seed: int, res: dict) -> None:
        base = next((b for b in self.baseline.get("rows", []) if b["case"] == case and b["grad"] == grad
                     and b["seed"] == seed), None)
        if base is None:
            return
        rr, nr = res["r_hat"] / base["radius"], res["n_rollouts"] / base["n_rollouts"]
        self.smooth.append({"case": case, "grad": grad, "seed": seed, "radius": res["r_hat"],
                            "baseline_radius": base["radius"], "radius_ratio": rr, "n_rollouts": res["n_rollouts"],
                            "baseline_n_rollouts": base["n_rollouts"], "rollout_ratio": nr,
                            "total_rollout_equiv": res["total_rollout_equiv"],
                            "ok": abs(rr - 1) <= SMOOTH_RADIUS_TOL and nr <= SMOOTH_ROLLOUT_MAX})
        self.write()

    def write(self, final: bool = False) -> str:
        meta = {**self.meta, "load_avg_end": round(os.getloadavg()[0], 2), "finished": final}
        md = to_markdown(self.rows, self.truths, self.smooth, meta)
        payload = {"meta": meta, "truths": self.truths, "rows": self.rows, "smooth": self.smooth}
        write_results(self.args.out, _jsonable(payload), md)
        return md

    # -- groups
    def hard_cases(self) -> None:
        for name, (build, truth_fn, how) in HARD.items():
            if not self.selected(name, "hard"):
                continue
            loop = build()
            T, dl = loop.spec.horizon, loop.spec.delta
            t0 = time.perf_counter()
            tr = truth_fn()
            self.truth(case=name, truth=tr, how=how, wall_s=time.perf_counter() - t0, T=T, delta=dl, p="2")
            case = {"case": name, "group": "hard", "p": "2", "T": T, "delta": dl, "truth": tr}
            for attack, grad, kind in self.attacks():
                self.record({**case, "loop": kind}, run_attack(loop, attack, p=2, C=np.eye(2), T=T, delta=dl,
                                                                grad=grad))

    def yin_cases(self) -> None:
        from roa_gym.systems import yin_pendulum_loop

        for p in ("2", "inf"):
            name = f"yin-l{p}"
            if not self.selected(name, "yin"):
                continue
            loop = yin_pendulum_loop()
            t0 = time.perf_counter()
            tr = yin_truth(float(p))
            how = ("dense scan along " + ("circles" if p == "2" else "squares")
                   + " (720 rays, step 0.01 to 1.6, refined to 1e-4, then bisected), numpy")
            self.truth(case=name, truth=tr, how=how, wall_s=time.perf_counter() - t0, T=500, delta=0.1, p=p)
            case = {"case": name, "group": "yin", "p": p, "T": 500, "delta": 0.1, "truth": tr}
            for attack, grad, kind in self.attacks():
                res = run_attack(loop, attack, p=p, C=np.eye(2), T=500, delta=0.1, grad=grad)
                self.record({**case, "loop": kind}, res)
                if attack == "default":
                    self.smooth_row(name, grad, 0, res)
            if not self.args.quick:
                for grad, seed in (("autodiff", 1), ("fd-forward", 0), ("fd-forward", 1)):
                    self.smooth_row(name, grad, seed, run_attack(loop, "default", p=p, C=np.eye(2), T=500, delta=0.1,
                                                                 grad=grad, seed=seed))

    def thin_arc_cases(self) -> None:
        from roa_gym.systems import thin_arc as ta

        for name, (n, w, h, term) in ta.THIN_ARC_CASES.items():
            if not self.selected(name, "thin-arc"):
                continue
            loop = ta.thin_arc_loop(n, w=w, h=h, terminate=term)
            T = loop.spec.horizon
            t0 = time.perf_counter()
            val = ta.thin_arc_validate(n, w=w, h=h, horizon=T)
            tr = val["r_star"]
            how = (f"1-D maximisation in the plane of e_1 and the peak (scan + ternary search); checked by numpy "
                   f"rollouts: {val['inside_failures']} of {val['samples']} uniform starts in 0.999 r* fail, the "
                   f"first-failing ray holds at (1 - 1e-6) r* ({not val['ray_below_fails']}) and fails at "
                   f"(1 + 1e-6) r* ({val['ray_above_fails']})")
            self.truth(case=name, truth=tr, how=how, wall_s=time.perf_counter() - t0, T=T, delta=1e-2, p="2")
            crit = {"criterion": "survival", **({} if term else {"safe_box": ta.thin_arc_safe_box(n, h)})}
            for attack, grad, kind in self.attacks():
                for seed in THIN_SEEDS if attack == "default" or not self.args.quick else (0,):
                    case = {"case": name, "note": f"seed {seed}", "group": "thin-arc", "p": "2", "T": T,
                            "delta": 1e-2, "truth": tr, "loop": kind}
                    self.record(case, run_attack(loop, attack, p=2, C=np.eye(n), T=T, delta=1e-2, grad=grad,
                                                 seed=seed, **crit))
                    if attack == "default" and not self.args.quick:  # the model-free mode beside it
                        self.record({**case, "loop": "torch"},
                                    run_attack(loop, attack, p=2, C=np.eye(n), T=T, delta=1e-2, grad="fd-forward",
                                               seed=seed, **crit))

    def cubic_cases(self) -> None:
        from roa_gym.systems import CubicSystem

        ns = [n for n in CUBIC_NS if not self.args.quick or n <= 10]
        for n in ns:
            name = f"cubic-n{n}"
            if not self.selected(name, "cubic"):
                continue
            for seed in self.args.cubic_seeds:
                sysm = CubicSystem.random(n, seed=seed)
                loop = sysm.closed_loop(horizon=100, delta=1e-2)
                self.truth(case=name, note=f"seed {seed}", truth=sysm.r_star, how="lambda_max(M)^(-1/2)", wall_s=0.0,
                           T=100, delta=1e-2, p="2")
                case = {"case": name, "note": f"seed {seed}", "group": "cubic", "p": "2", "T": 100, "delta": 1e-2,
                        "truth": sysm.r_star}
                for attack, grad, kind in self.attacks():
                    res = run_attack(loop, attack, p=2, C=np.eye(n), T=100, delta=1e-2, grad=grad, seed=seed)
                    self.record({**case, "loop": kind}, res)
                    if attack == "default":
                        self.smooth_row(name, grad, seed, res)
                if not self.args.quick:
                    self.smooth_row(name, "fd-forward", seed,
                                    run_attack(loop, "default", p=2, C=np.eye(n), T=100, delta=1e-2, grad="fd-forward",
                                               seed=seed))

    @contextmanager
    def zoo_loops(self, algo: str):
        """(task, torch loop, gymnasium loop or None under --quick) of a zoo agent on Pendulum-v1; the gymnasium
        copies are closed after."""
        from roa_gym import load_policy, load_task
        from roa_gym.rollout import GymClosedLoop

        task = load_task("pendulum-v1")
        policy = load_policy(f"agents/rl-zoo/{algo}/Pendulum-v1_1")
        gl = None if self.args.quick else GymClosedLoop(task, policy, n_envs=64)
        try:
            yield task, task.torch_loop(policy), gl
        finally:
            if gl is not None:
                gl.close()

    def zoo_cases(self) -> None:
        Ts = [t for t in ZOO_TS if not self.args.quick or t == 60]
        for algo in ZOO_ALGOS:
            name = f"zoo-{algo}"
            if not self.selected(name, "zoo"):
                continue
            with self.zoo_loops(algo) as (_, tl, gl):
                t0 = time.perf_counter()
                sad = zoo_saddle(tl)
                sad_s = time.perf_counter() - t0
                for T in Ts:
                    t0 = time.perf_counter()
                    grid = zoo_grid(tl, T, 0.1)
                    tr = min(grid, sad["norm"])
                    self.truth(case=name, note=f"T={T}", truth=tr, grid=grid, saddle=sad, T=T, delta=0.1, p="2",
                               how=f"min(grid {grid:.5f}, saddle {sad['norm']:.5f}; theta* = {sad['theta_pos']:.5f} / "
                                   f"{sad['theta_neg']:.5f}, implied a_max = {sad['a_max_implied']:.4f}): "
                                   f"an upper bound", wall_s=time.perf_counter() - t0 + sad_s)
                    case = {"case": name, "note": f"T={T}", "group": "zoo", "p": "2", "T": T, "delta": 0.1,
                            "truth": tr, "grid": grid, "saddle": sad["norm"]}
                    for attack, grad, kind in self.attacks(extra_fd_loop=gl):
                        loop = gl if kind == "gym" else tl
                        self.record({**case, "loop": kind}, run_attack(loop, attack, p=2, C=np.eye(2), T=T, delta=0.1,
                                                                        grad=grad))

    def zoo_linf_cases(self) -> None:
        name = "zoo-a2c-linf"
        if not self.selected(name, "zoo"):
            return
        with self.zoo_loops("a2c") as (task, tl, gl):
            T, dl, C = 60, 0.05, np.diag(task.spec.scale)
            t0 = time.perf_counter()
            tr, how = zoo_linf_truth(tl, task.spec.scale, T, dl)
            self.truth(case=name, note=f"T={T}", truth=tr, how=how, wall_s=time.perf_counter() - t0, T=T, delta=dl,
                       p="inf")
            for attack, grad, kind in self.attacks(extra_fd_loop=gl):
                for seed in THIN_SEEDS if attack == "default" else (0,):
                    case = {"case": name, "note": f"T={T} seed {seed}", "group": "zoo", "p": "inf", "T": T,
                            "delta": dl, "truth": tr, "loop": kind}
                    self.record(case, run_attack(gl if kind == "gym" else tl, attack, p="inf", C=C, T=T, delta=dl,
                                                 grad=grad, seed=seed))


def _jsonable(v):
    """Plain JSON values: numpy scalars to Python, infinities as "inf" / "-inf", NaN as None."""
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else v
    return v


# ---- markdown ---------------------------------------------------------------------------------------------
def _f(v, nd=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):  # "inf" as read back from the JSON
        return v
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.{nd}f}"


def rollouts_against_paper(rows: list[dict], smooth: list[dict]) -> list[str]:
    """The table of rollouts per estimate: the paper's attack as published against the default (autodiff, and
    fd-forward, the model-free mode like the paper's), on the smooth cases, with each side's accuracy."""
    cases = [c for c in dict.fromkeys(r["case"] for r in rows) if c.startswith(("cubic", "yin"))]
    if not cases:
        return []
    out = ["## Rollouts: the paper's attack as published against the default", "",
           "Median rollouts per estimate over the seeds (T-step rollouts, the default's sampling check included, the "
           "invariant-set search not: it is in rollout-equivalents in the table above); accuracy as the worst "
           "|r_hat / truth - 1| over the seeds. The goal: the default at most 1/3 of the paper's rollouts.", "",
           "| case | seeds | paper rollouts | paper worst error | default autodiff | ratio | fd-forward | ratio "
           "| default worst error |", "|---|---|---|---|---|---|---|---|---|"]
    ratios = []
    for c in cases:
        pap = [r for r in rows if r["case"] == c and r["attack"] == "paper"]
        ad = [r for r in rows if r["case"] == c and r["attack"] == "default" and r["grad"] == "autodiff"]
        fd = [s_ for s_ in smooth if s_["case"] == c and s_["grad"] == "fd-forward"]
        if not pap or not ad:
            continue
        mp = float(np.median([r["n_rollouts"] for r in pap]))
        ma = float(np.median([r["n_rollouts"] for r in ad]))
        mf = float(np.median([s_["n_rollouts"] for s_ in fd])) if fd else float("nan")
        ep = max(abs(r["ratio"] - 1) for r in pap)
        truth = {r.get("note", ""): r["truth"] for r in ad}
        errs = [abs(r["ratio"] - 1) for r in ad] + [abs(s_["radius"] / truth.get(f"seed {s_['seed']}", ad[0]["truth"])
                                                        - 1) for s_ in fd]
        ratios.append((ma / mp, mf / mp))
        out.append(f"| {c} | {len(pap)} | {mp:.0f} | {ep:.2%} | {ma:.0f} | {ma / mp:.2f} | "
                   + (f"{mf:.0f} | {mf / mp:.2f}" if fd else "- | -") + f" | {max(errs):.2%} |")
    if ratios:
        out += ["", f"Ratio default / paper, median over the cases: autodiff {np.median([a for a, _ in ratios]):.2f}, "
                f"fd-forward {np.nanmedian([b for _, b in ratios]):.2f}.", ""]
    return out


def to_markdown(rows: list[dict], truths: list[dict], smooth: list[dict], meta: dict) -> str:
    wall = meta.get("wall_s")
    lines = [
        "# Estimate quality: r_hat against known truths (roa_gym)",
        "",
        f"Protocol: `estimate_roa` on each case, C = I (the zoo A2C linf row: the spec's C, as its leaderboard "
        f"row); attacks side by side in one run: **paper** = the paper's "
        f"attack as published, on the torch loop: one random start per level and no warm starts between levels, "
        f"central differences, the boundary update, plain bisection (the midpoint), no probes, line search, ridge "
        f"search (outside survival), check or invariant-set search "
        f"(`{', '.join(f'{k}={v!r}' for k, v in PAPER.items())}`); **default** = estimate_roa's "
        f"defaults (`budget=\"adaptive\", accelerate=True`: the adaptive budget, Anderson acceleration), "
        f"`grad=\"autodiff\"` on the torch loop, and for the zoo agents also `grad=\"fd-forward\"` on GymClosedLoop "
        f"(64 gymnasium copies). Seed 0 unless noted. A case **passes** when truth x {PASS_LO} <= r_hat <= "
        f"truth x {PASS_HI}. Zoo truths are upper bounds (min of the saddle fixed point's norm and a polar grid "
        f"of the torch loop inside radius {ZOO_GRID_R}; for the linf row, a polar scan and the corner rays), so a "
        f"zoo r_hat below 0.95 x truth is not necessarily wrong. "
        + (f"roa_gym at commit {meta['commit']}" + (f" (uncommitted: {', '.join(meta['uncommitted'])})"
                                                     if meta.get("uncommitted") else "") + ". "
           if meta.get("commit") else "")
        + f"{meta['machine']}, {meta['cpus']} cores, torch threads {meta.get('threads')}; load average "
        f"{meta.get('load_avg_start')} at the start, {meta.get('load_avg_end')} at the end"
        + (f"; total wall time {wall / 60:.1f} min" if wall else "") + ". "
        f"Regenerate: `{meta['command']}`." + ("" if meta.get("finished") else " (partial: run in progress)"),
        "",
        "Rollouts are T-step rollouts (`n_rollouts`, sampling check included); invariant = the invariant-set search "
        "in T-step rollout-equivalents (`invariant_steps / T`); total = their sum.",
        "",
        "| case | | p | T | delta | attack | grad (loop) | r_hat | truth | r_hat / truth | pass | bracket "
        "| rollouts | invariant | total | wall (s) | flags | cex source |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r.get('note', '')} | {r['p']} | {r['T']} | {r['delta']:g} | {r['attack']} "
            f"| {r['grad']} ({r['loop']}) | {_f(r['r_hat'])} | {_f(r['truth'])} | {r['ratio']:.4f} "
            f"| {'yes' if r['pass'] else '**no**'} | [{_f(r['r_lo'])}, {_f(r['r_hi'])}] | {r['n_rollouts']} "
            f"| {r['invariant_rollout_equiv']:.0f} | {r['total_rollout_equiv']:.0f} | {r['wall_s']:.1f} "
            f"| {', '.join(r['flags']) or '-'} | {r['counterexample_source'] or '-'} |")
    n_pass = {a: (sum(r["pass"] for r in rows if r["attack"] == a), sum(r["attack"] == a for r in rows))
              for a in ("paper", "default")}
    lines += ["", "Passed: " + "; ".join(f"{a} {k} of {m}" for a, (k, m) in n_pass.items() if m) + ".", ""]
    thin = [r for r in rows if r.get("group") == "thin-arc"]
    if thin:
        lines += ["Thin arcs (survival; issue 37's requirement: |r_hat / truth - 1| <= 1% on every seed): "
                  + "; ".join(f"{a} {g} {sum(abs(r['ratio'] - 1) <= THIN_TOL for r in sel)} of {len(sel)}"
                              f" (worst {max(sel, key=lambda r: abs(r['ratio'] - 1))['ratio']:.4f})"
                              for a in ("paper", "default") for g in ("fd-central", "autodiff", "fd-forward")
                              for sel in [[r for r in thin if r["attack"] == a and r["grad"] == g]] if sel)
                  + ". Under survival the attack's ridge search and the step-0 rule (the start's own excursion left "
                  "out where the ball lies inside the safe box, or where there is none) are not settings: the "
                  "paper's attack runs with them too.", ""]
    lines += rollouts_against_paper(rows, smooth)
    misses = [r for r in rows if not r["pass"] and r["attack"] == "default"]
    if misses:
        lines += ["Default-attack misses:", ""]
        for r in misses:
            side = "above" if r["ratio"] > 1 else "below"
            lines.append(f"- {r['case']} {r.get('note', '')} ({r['grad']}, {r['loop']}): r_hat {r['r_hat']:.5f} is "
                         f"{side} truth {r['truth']:.5f} (ratio {r['ratio']:.4f}); flags: "
                         f"{', '.join(r['flags']) or 'none'}; counterexample source: "
                         f"{r['counterexample_source'] or 'none'}"
                         + (f"; invariant sets: {'; '.join(r['invariant_sets'])}" if r["invariant_sets"] else ""))
        lines.append("")
    over = [r for r in rows if r["pass"] and r["ratio"] > 1]
    if over:
        lines += ["Passing estimates above the truth (r_lo beyond a known failure, inside the tolerance): "
                  + "; ".join(f"{r['case']} {r.get('note', '')} {r['attack']} {r['grad']} ({r['loop']}) "
                              f"{r['ratio']:.4f}".replace("  ", " ") for r in over) + ".", ""]
    lines += ["Truths (the cubic's r* is the T -> inf radius; at T = 100 the band inside the ellipsoid whose "
              "starts are still near it at T is far thinner than the tolerance):", "",
              "| case | | truth | how | time (s) |", "|---|---|---|---|---|"]
    for t in truths:
        lines.append(f"| {t['case']} | {t.get('note', '')} | {t['truth']:.6f} | {t['how']} | {t['wall_s']:.1f} |")
    if smooth:
        lines += ["", "## Smooth cases against main at 7450553", "",
                  "The default attack with the baseline's seed and gradient mode, against "
                  "`evaluations/results/estimate_quality_baseline.json` (the same calls at commit 7450553, before the "
                  "bracket invariant and the invariant-set search). Requirement: radius within "
                  f"{SMOOTH_RADIUS_TOL:.1%}, rollouts (T-step) at most {SMOOTH_ROLLOUT_MAX}x. The invariant-set "
                  "search is not in the rollouts column; total adds it in rollout-equivalents.", "",
                  "| case | grad | seed | radius | baseline | radius ratio | rollouts | baseline | rollouts ratio "
                  "| total | ok |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in smooth:
            lines.append(f"| {s['case']} | {s['grad']} | {s['seed']} | {s['radius']:.5f} | {s['baseline_radius']:.5f} "
                         f"| {s['radius_ratio']:.4f} | {s['n_rollouts']} | {s['baseline_n_rollouts']} "
                         f"| {s['rollout_ratio']:.2f} | {s['total_rollout_equiv']:.0f} "
                         f"| {'yes' if s['ok'] else '**no**'} |")
        lines += ["", f"Each seed within the requirement: {sum(s['ok'] for s in smooth)} of {len(smooth)}.", "",
                  "Per case and gradient mode, the median over the seeds (rollout counts depend on the seed's path "
                  "through the bisection: one extra clean level at fd costs about 2000 rollouts at n = 20):", "",
                  "| case | grad | seeds | median radius ratio | median rollouts ratio | ok |",
                  "|---|---|---|---|---|---|"]
        groups: dict = {}
        for s_ in smooth:
            groups.setdefault((s_["case"], s_["grad"]), []).append(s_)
        n_ok = 0
        for (case, grad), g in groups.items():
            rr = float(np.median([x["radius_ratio"] for x in g]))
            nr = float(np.median([x["rollout_ratio"] for x in g]))
            ok = abs(rr - 1) <= SMOOTH_RADIUS_TOL and nr <= SMOOTH_ROLLOUT_MAX
            n_ok += ok
            lines.append(f"| {case} | {grad} | {len(g)} | {rr:.4f} | {nr:.2f} | {'yes' if ok else '**no**'} |")
        lines += ["", f"Medians within the requirement: {n_ok} of {len(groups)}."]
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME",
                    help="cases or groups to run: hard, thin-arc, yin, cubic, zoo, or a case name (narrow-cone, "
                         "saddle-manifold, reversed-vdp, island, thin-arc-2d, yin-l2, yin-linf, cubic-n10, zoo-sac, "
                         "zoo-a2c-linf, "
                         "...)")
    ap.add_argument("--quick", action="store_true", help="cubic n <= 10, zoo T = 60 only, the default attack only")
    ap.add_argument("--cubic-seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="seeds of M for the cubic cases (the baseline has 0, 1, 2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--baseline", type=Path, default=RESULTS / "estimate_quality_baseline.json")
    ap.add_argument("--out", type=Path, default=RESULTS / "estimate_quality")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    raw = list(argv if argv is not None else sys.argv[1:])
    if "--out" in raw:  # the output path is not part of what to rerun
        k = raw.index("--out")
        del raw[k:k + 2]
    meta = machine_meta(machine=platform.machine(), threads=args.threads,
                        command=" ".join(["python evaluations/benchmarks/estimate_quality.py", *raw]), **git_state())
    baseline = json.loads(args.baseline.read_text()) if args.baseline.exists() else {}
    if isinstance(baseline, list):  # smooth_reference.py's rows alone
        baseline = {"rows": baseline}
    bench = Bench(args, meta, baseline)
    t0 = time.perf_counter()
    bench.hard_cases()
    bench.thin_arc_cases()
    bench.yin_cases()
    bench.cubic_cases()
    bench.zoo_cases()
    bench.zoo_linf_cases()
    bench.meta["wall_s"] = time.perf_counter() - t0
    print(bench.write(final=True))


if __name__ == "__main__":
    main()
