"""How finely a two-pole cartpole pixel agent must read the positions off its frames to settle at x_e.

A pixel agent that reads the cart's position and the poles' sines off each of its last k frames, with errors of std
sigma, and acts linearly on the 3k reads, keeps its loop near x_e with a stationary spread E||x||^2 proportional to
sigma^2. This computes, on the loop's linearisation at x_e (the one ``agents/lqr-cartpole-double-positions/build.py``
designs on: central differences of the simulator at the agent rate, 0.04 s), for frame stacks k:

- ``c*(k)``: the smallest E||x||^2 / sigma^2 that a local search (BFGS, Powell, BFGS) finds over the linear
  controllers of the 3k reads, i.i.d. Gaussian errors on every read; for the smallest stack the search starts
  from each shipped position teacher (both results are reported), for the next from the last stack's best;
- for k = 3 (the task's stack), E||x||^2 / sigma^2 of the two shipped position teachers;
- the read error sigma at which the best controller's spread reaches a tenth of the reproduce's delta (0.01, the
  settle bar of ``roa-gym reproduce``'s cartpole rows: its loss from x_e is ||x||^2), and the spread at the
  frames' resolution (``evaluations/results/frame_resolution.md``: about 0.002 as shipped, 0.001 rendered at 3x).

The spread is a stationary mean; the settle test takes the largest loss over the last k steps, which is larger.
Read errors from frames are fixed by the state, not i.i.d., so this is a guide to the scale, not a bound.

A controller with memory does better than any of the 3k reads: the last row is the observer-based design (LQG), a
steady-state Kalman filter of the newest frame's 3 reads (every past frame enters through it) and the LQR gain on its
estimate, the smallest spread over a grid of designs (:data:`LQG_GRID`). And since frame errors are a staircase of the
state, not noise, that design is also run on the real dm_control loop (``cartpole-double-positions-r4``, the
reproduce's T = 50 agent steps) with each read rounded to a staircase of step rms x sqrt(12) (the step of a uniform
quantiser with the frames' rms, ``frame_resolution.json``, as shipped) at a random offset: from x_e with the staircase
as it falls (the read at x_e off by up to half a step), and from small starts with the reads at x_e made exact.

    python evaluations/read_error_budget.py            # writes evaluations/results/read_error_budget.{json,md}
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys

import numpy as np
import scipy.linalg as sla
import torch
from scipy.optimize import minimize

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "evaluations" / "benchmarks"))
from _results import machine_meta, write_results  # noqa: E402

RESULTS = ROOT / "evaluations" / "results"
TEACHERS = ("lqr-cartpole-double-positions", "lqr-cartpole-double-positions-robust")
BAR = 0.01  # a tenth of the reproduce's cartpole delta (0.1)
RESOLUTIONS = (("as shipped", 0.002), ("rendered 3x", 0.001))
#: LQG designs searched: (LQR state weight on positions, on rates, LQR action weight, Kalman process-noise variance
#: per unit read-noise variance)
LQG_GRID = [(q, qv, r, w) for q in (1.0, 10.0, 100.0) for qv in (0.1, 1.0, 10.0) for r in (1.0, 10.0, 100.0, 1000.0)
            for w in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)]
STAIRCASE_T = 50  # the reproduce's two-pole horizon in agent steps (200 physics steps)
STAIRCASE_RADII = (0.01, 0.02, 0.05)


def _build_module():
    where = ROOT / "agents" / "lqr-cartpole-double-positions" / "build.py"
    spec = importlib.util.spec_from_file_location("lqr_positions_build", where)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def spread(L: np.ndarray, A: np.ndarray, B: np.ndarray, G: np.ndarray, build) -> float:
    """E||x||^2 / sigma^2 of the stationary loop under i.i.d. read errors of std sigma (inf where it is unstable),
    for L of 3k reads, oldest first (the bundles' order); the loop is ``build.closed_loop``'s."""
    M = build.closed_loop(np.asarray(L, float)[None], A, B, G)[0]
    if np.max(np.abs(np.linalg.eigvals(M))) >= 0.999:
        return float("inf")
    n = A.shape[0]
    Bs = np.zeros((M.shape[0], 1))
    Bs[:n] = B
    S = sla.solve_discrete_lyapunov(M, float(L @ L) * (Bs @ Bs.T))  # the action error L w has variance |L|^2
    return float(np.trace(S[:n, :n]))


def best(k: int, start: np.ndarray, A, B, G, build) -> tuple[float, np.ndarray]:
    """The smallest spread a local search finds over 3k reads, from ``start`` (oldest first; a shorter one is
    given zeros on the older frames)."""
    f = lambda v: min(spread(v, A, B, G, build), 1e12)  # noqa: E731
    x = np.r_[np.zeros(max(0, 3 * k - len(start))), start][-3 * k:]
    for method in ("BFGS", "Powell", "BFGS"):
        x = minimize(f, x, method=method, options={"maxiter": 20000}).x
    return f(x), x


def lqg(A: np.ndarray, B: np.ndarray, G: np.ndarray, design: tuple) -> tuple[float, np.ndarray, np.ndarray]:
    """(E||x||^2 / sigma^2, K, M) of the observer-based loop: the predictor ``xp = A xh + B u``, the update ``xh = xp +
    M (y - G xp)`` with the newest frame's reads ``y = G x + v`` (i.i.d. errors of std sigma), ``u = -K xh``; K the
    discrete LQR gain for ``diag(q, q, q, qv, qv, qv)`` and ``r``, M the steady-state Kalman gain for process noise
    ``w I`` per unit read noise. inf where the loop is unstable or a Riccati equation has no solution."""
    q, qv, r, w = design
    n = A.shape[0]
    try:
        P = sla.solve_discrete_are(A, B, np.diag([q] * 3 + [qv] * (n - 3)), np.array([[r]]))
        K = np.linalg.solve(r + B.T @ P @ B, B.T @ P @ A)
        S = sla.solve_discrete_are(A.T, G.T, w * np.eye(n), np.eye(G.shape[0]))
    except (np.linalg.LinAlgError, ValueError):
        return float("inf"), np.zeros((1, n)), np.zeros((n, G.shape[0]))
    M = S @ G.T @ np.linalg.inv(G @ S @ G.T + np.eye(G.shape[0]))
    eye = np.eye(n)
    # z = (x_t, x_t - xp_t): x_{t+1} = (A - BK) x + BK (I - MG) e - BKM v;  e_{t+1} = A (I - MG) e - A M v
    F = np.block([[A - B @ K, B @ K @ (eye - M @ G)], [np.zeros((n, n)), A @ (eye - M @ G)]])
    if np.max(np.abs(np.linalg.eigvals(F))) >= 0.999:
        return float("inf"), K, M
    H = np.vstack([-B @ K @ M, -A @ M])
    return float(np.trace(sla.solve_discrete_lyapunov(F, H @ H.T)[:n, :n])), K, M


class StaircaseLoop:
    """The observer-based controller on the real dm_control loop (``cartpole-double-positions-r4``: the positions of
    the last 3 agent steps; the newest step's cart position and sines are the reads), each read rounded to a
    staircase ``step * round((y + offset) / step) - offset``."""

    def __init__(self, A, B, G, K, M, step: np.ndarray) -> None:
        from roa_gym.tasks import load_task

        self.A, self.B, self.G, self.K, self.M, self.step = A, B[:, 0], G, K, M, np.asarray(step, float)
        self.env = load_task("cartpole-double-positions-r4").make_env()
        self.env.reset(seed=0)
        self.get_state = self.env.get_wrapper_attr("get_state")

    def read(self, obs: np.ndarray, offset: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        y = np.asarray(obs, float)[[10, 12, 14]] + (0.0 if noise is None else noise)
        return self.step * np.round((y + offset) / self.step) - offset if np.all(self.step > 0) else y

    def losses(self, x0, offset, *, exact_at_xe: bool = False, T: int = STAIRCASE_T, noise=None) -> np.ndarray:
        """||x_t||^2 for t = 1..T from x0; ``exact_at_xe``: the read at x_e subtracted (the staircase's error there
        made 0); ``noise``: (T + 1, 3) i.i.d. errors added before the staircase."""
        offset = np.asarray(offset, float)
        bias = self.read(self.env.reset(options={"state": np.zeros(6)})[0], offset) if exact_at_xe else 0.0
        obs, _ = self.env.reset(options={"state": np.asarray(x0, float)})
        nz = (lambda t: None) if noise is None else (lambda t: noise[t])
        xh = np.zeros(6)
        xh[:3] = np.linalg.solve(self.G[:, :3], self.read(obs, offset, nz(0)) - bias)  # positions read, rates 0
        out, u = np.empty(T), 0.0
        for t in range(T):
            if t:
                xp = self.A @ xh + self.B * u
                xh = xp + self.M @ (self.read(obs, offset, nz(t)) - bias - self.G @ xp)
            u = float(np.clip(-(self.K @ xh)[0], -1.0, 1.0))
            obs, *_ = self.env.step(np.array([u], np.float32))
            x = np.asarray(self.get_state(), float)
            out[t] = x @ x
        return out


def staircase_step() -> np.ndarray:
    """The staircase step of the three reads: rms x sqrt(12) of the two-pole frames as shipped."""
    res = json.loads((RESULTS / "frame_resolution.json").read_text())["results"]
    coords = next(r for r in res if r["task"] == "cartpole-double-pixels")["settings"]["84 x 84"]["coordinates"]
    return np.array([coords[c]["rms"] for c in ("cart position (m)", "pole 1 angle (rad)", "pole 2 angle (rad)")]) \
        * np.sqrt(12.0)


def staircase_rows(A, B, G, K, M, *, seed: int = 0, trials: int = 8) -> dict:
    """The LQG design on the real loop with staircase reads: the largest loss over the settle test's last steps, from
    x_e at ``trials`` random offsets, and from ``trials`` starts (random directions, C = I) at each of
    :data:`STAIRCASE_RADII` with the reads exact at x_e."""
    from roa_gym.criteria import default_settle_steps

    rng = np.random.default_rng(seed)
    step = staircase_step()
    loop = StaircaseLoop(A, B, G, K, M, step)
    k = default_settle_steps(STAIRCASE_T)
    xe = [float(loop.losses(np.zeros(6), rng.uniform(0, 1, 3) * step)[-k:].max()) for _ in range(trials)]
    starts = {}
    for r in STAIRCASE_RADII:
        got = []
        for _ in range(trials):
            d = rng.normal(size=6)
            got.append(float(loop.losses(r * d / np.linalg.norm(d), rng.uniform(0, 1, 3) * step,
                                         exact_at_xe=True)[-k:].max()))
        starts[str(r)] = got
    loop.env.close()
    return {"step": step.tolist(), "settle_steps": k, "T": STAIRCASE_T, "from_xe": xe, "from_starts": starts}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stacks", type=int, nargs="+", default=[3, 4, 6, 8])
    ap.add_argument("--out", default=str(RESULTS / "read_error_budget"), help="output path without extension")
    ap.add_argument("--no-staircase", action="store_true",
                    help="skip the real loop with staircase reads (about a minute)")
    args = ap.parse_args(argv)
    if min(args.stacks) < 1:
        ap.error(f"expected frame stacks >= 1, actual value: {args.stacks}")
    build = _build_module()
    A, B, G, dt = build.linearisation()
    gains = {name: torch.jit.load(str(ROOT / "agents" / name / "model.pt")).L.detach().numpy().astype(float).ravel()
             for name in TEACHERS}
    teachers = {name: spread(L, A, B, G, build) for name, L in gains.items()}
    starts = list(gains.values())  # the smallest stack's search starts from each teacher
    rows, none_found, first = [], [], {}
    for k in sorted(set(args.stacks)):
        found = [best(k, x0, A, B, G, build) for x0 in starts]
        if not first:
            first = {"frames": k, "c_star_from": {n: f[0] for n, f in zip(gains, found)}}
        c, x = min(found, key=lambda f: f[0])
        if not np.isfinite(c):  # the search found no stabilising controller of this stack
            none_found.append(k)
            continue
        starts = [x]
        rows.append({"frames": k, "c_star": c, "sigma_at_bar": float(np.sqrt(BAR / c)),
                     "spread_at": {label: c * s**2 for label, s in RESOLUTIONS}})
        print(f"k = {k}: c* = {c:.0f}", flush=True)
    c_lqg, K, M, design = min(((*lqg(A, B, G, d), d) for d in LQG_GRID), key=lambda f: f[0])
    observer = {"design": dict(zip(("q", "qv", "r", "w"), design)), "c_star": c_lqg,
                "sigma_at_bar": float(np.sqrt(BAR / c_lqg)),
                "spread_at": {label: c_lqg * s**2 for label, s in RESOLUTIONS}}
    print(f"LQG: c* = {c_lqg:.0f} at {design}", flush=True)
    stair = staircase_rows(A, B, G, K, M) if not args.no_staircase else None
    meta = machine_meta(bar=BAR, dt=dt)
    md = [
        "# Read-error budget of a two-pole cartpole pixel agent",
        "",
        f"Generated by `python evaluations/read_error_budget.py` on {meta['created_at']}. On the loop's linearisation "
        f"at x_e (agent rate {dt:g} s): the smallest stationary spread E\\|\\|x\\|\\|^2 per sigma^2 of read error, "
        "over linear controllers of the cart position and the poles' sines read off the last k frames (i.i.d. "
        f"errors); the read error at which it reaches {BAR:g} (a tenth of the reproduce's delta, its settle bar); and "
        "the spread at the frames' resolution (`frame_resolution.md`). The last row is a controller with memory: a "
        "Kalman filter of each new frame's reads and the LQR gain on its estimate. A stationary mean, below the settle "
        "test's largest loss over its window; frame errors are fixed by the state, not i.i.d.: a guide to the scale, "
        "and the real loop with staircase reads below.",
        "",
        "| frames k | c*: smallest E\\|\\|x\\|\\|^2 / sigma^2 found | sigma for " + f"{BAR:g} | "
        + " | ".join(f"spread at sigma = {s:g} ({label})" for label, s in RESOLUTIONS) + " |",
        "|---|---|---|" + "---|" * len(RESOLUTIONS),
    ]
    for r in rows:
        md.append(f"| {r['frames']} | {r['c_star']:,.0f} | {r['sigma_at_bar']:.5f} | "
                  + " | ".join(f"{r['spread_at'][label]:.4f}" for label, _ in RESOLUTIONS) + " |")
    md.append(f"| all past frames (Kalman filter + LQR) | {c_lqg:,.0f} | {observer['sigma_at_bar']:.5f} | "
              + " | ".join(f"{observer['spread_at'][label]:.4f}" for label, _ in RESOLUTIONS) + " |")
    if none_found:
        md += ["", f"No stabilising linear controller found for {none_found} frame(s)."]
    q, qv, r, w = design
    md += ["", f"The observer-based row: LQR weights diag({q:g} x 3, {qv:g} x 3), R = {r:g}; Kalman process noise "
           f"{w:g} I per unit read variance; the smallest spread over {len(LQG_GRID)} such designs."]
    if stair is not None:
        fmt = lambda v: f"median {np.median(v):.4f}, largest {max(v):.4f}"  # noqa: E731
        md += ["", f"That design on the real dm_control loop (T = {stair['T']} agent steps), each read rounded to a "
               "staircase of step " + ", ".join(f"{v:.4f}" for v in stair["step"]) + " (cart m, sines; rms x "
               f"sqrt(12) of the frames as shipped) at a random offset; the largest \\|\\|x\\|\\|^2 over the last "
               f"{stair['settle_steps']} steps (the settle test's window), {len(stair['from_xe'])} draws each:", "",
               "| start | reads at x_e | largest \\|\\|x\\|\\|^2, last steps | within the settle bar (0.01) "
               "| within delta (0.1) |",
               "|---|---|---|---|---|",
               f"| x_e | as the staircase falls | {fmt(stair['from_xe'])} | "
               f"{sum(v <= BAR for v in stair['from_xe'])} of {len(stair['from_xe'])} | "
               f"{sum(v <= 10 * BAR for v in stair['from_xe'])} of {len(stair['from_xe'])} |"]
        for rad, v in stair["from_starts"].items():
            md.append(f"| radius {rad} (C = I) | made exact | {fmt(v)} | {sum(x <= BAR for x in v)} of {len(v)} | "
                      f"{sum(x <= 10 * BAR for x in v)} of {len(v)} |")
    md += ["", f"The search for {first['frames']} frames, from each shipped position teacher: "
           + "; ".join(f"`{n}` {c:,.0f}" for n, c in first["c_star_from"].items()) + "."]
    md += ["", "The shipped position teachers, on 3 frames: "
           + "; ".join(f"`{n}` {c:,.0f} per sigma^2" for n, c in teachers.items()) + ".", ""]
    payload = {"meta": meta, "rows": rows, "teachers": teachers, "first_stack": first, "observer": observer,
               "staircase": stair}
    print(write_results(args.out, payload, "\n".join(md)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
