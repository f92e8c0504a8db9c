"""Does a two-pole cartpole loop settle when its positions are read off the task's frames as well as they can be?

A pixel agent of ``cartpole-double-pixels`` can act on no finer a read of the cart's position and the poles' sines than
its frames give (``evaluations/results/frame_resolution.md``), and on the loop's linearisation the best linear
controller of such reads needs errors below about 0.0015 to settle (``read_error_budget.md``). This puts both to the
test on the real loop, with readers fitted to the frames instead of a CNN student: for each render setting it

- renders the task's newest frame (its observation, the task's own render keys with the setting's overrides) at
  ``--fit`` + ``--test`` states drawn uniformly near x_e (cart within 0.15 m, each hinge within 0.06 rad, at rest);
- fits two readers of (cart position, sin of each pole's angle from the vertical) on the first ``--fit``: ridge
  regression on the frame's pixels (the regularisation chosen on the test states) and kernel ridge regression with a
  Gaussian kernel (its width and regularisation chosen on the test states), and reports each one's rms error on the
  test states;
- closes the loop with the better reader and ``agents/lqr-cartpole-double-positions-robust``, the positions teacher
  designed for read errors (its observation is the 3 stacked frames' reads, as it sees the positions of the last 3
  agent steps): the rollout from x_e for 100 agent steps, and ``--starts`` starts on the C = I sphere at each radius,
  on the reproduce's protocol (T = 50 agent steps = 200 physics steps, delta = 0.1, the loss ||x_T - x_e||^2; its
  settle bar: the largest loss over steps 46-50 at most 0.1 delta).

A reader fitted on states at rest reads the frames of a moving loop (no motion blur in MuJoCo's renders), and the
loop's states stay inside the fitted box near x_e; outside it, the readers extrapolate. Settings: the task's 84 x 84
frames, and the same rendered at 2x and 3x and area-averaged (``[render] supersample``).

    python evaluations/frame_reader_loop.py        # writes evaluations/results/frame_reader_loop.{json,md} (~6 min)
    python evaluations/frame_reader_loop.py --quick
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "evaluations" / "benchmarks"))
from _results import machine_meta, write_results  # noqa: E402

RESULTS = ROOT / "evaluations" / "results"
TASK = "cartpole-double-pixels"
TEACHER = ROOT / "agents" / "lqr-cartpole-double-positions-robust"
#: label -> the task's [render] supersample
SETTINGS = (("84 x 84 (the task's)", None), ("rendered 2x, averaged", 2), ("rendered 3x, averaged", 3))
BOX = (0.15, 0.06, 0.06)  # the fitted states: cart (m), hinge 1, hinge 2 (rad), uniform within +/- these
RIDGE = (1e-3, 1e-2, 1e-1, 1.0, 10.0)
KERNEL = ((0.3, 1.0, 3.0), (1e-6, 1e-4, 1e-2))  # widths (x the median squared distance), regularisations
T, DELTA, LONG = 50, 0.1, 100
READS = ("cart position", "sin pole 1", "sin pole 2")


def _positions(states: np.ndarray) -> np.ndarray:
    """The teacher's per-step observation: cart position, cos and sin of each pole's angle from the vertical."""
    a1, a2 = states[..., 1], states[..., 1] + states[..., 2]
    return np.stack([states[..., 0], np.cos(a1), np.sin(a1), np.cos(a2), np.sin(a2)], -1)


def _frames(task, states: np.ndarray) -> tuple[np.ndarray, float]:
    env = task.make_env()
    out, t0 = [], time.perf_counter()
    for x in states:
        obs, _ = env.reset(options={"state": x})
        out.append(np.asarray(obs)[:, :, -3:])
    dt = (time.perf_counter() - t0) / len(states)
    env.close()
    return np.stack(out), dt


def _fit_readers(X: np.ndarray, Y: np.ndarray, n_fit: int) -> dict[str, Any]:
    """Ridge and Gaussian kernel ridge readers of Y from X (rows), fitted on the first n_fit, chosen on the rest."""
    mu, ym = X[:n_fit].mean(0), Y[:n_fit].mean(0)
    Xc = X - mu
    K = Xc[:n_fit] @ Xc[:n_fit].T
    Kte = Xc[n_fit:] @ Xc[:n_fit].T
    eye = np.eye(n_fit)
    best: dict[str, Any] = {}
    for lam in RIDGE:
        W = Xc[:n_fit].T @ np.linalg.solve(K + lam * eye, Y[:n_fit] - ym)
        rms = np.sqrt(((Xc[n_fit:] @ W + ym - Y[n_fit:]) ** 2).mean(0))
        if "ridge" not in best or rms.sum() < best["ridge"]["rms"].sum():
            best["ridge"] = {"rms": rms, "lam": lam, "W": W}
    sq = np.diag(K)
    d2 = np.maximum(sq[:, None] + sq[None] - 2 * K, 0)
    d2te = np.maximum((Xc[n_fit:] ** 2).sum(1)[:, None] + sq[None] - 2 * Kte, 0)
    med = float(np.median(d2))
    for width in KERNEL[0]:
        for lam in KERNEL[1]:
            a = np.linalg.solve(np.exp(-d2 / (width * med)) + lam * eye, Y[:n_fit] - ym)
            rms = np.sqrt(((np.exp(-d2te / (width * med)) @ a + ym - Y[n_fit:]) ** 2).mean(0))
            if "kernel" not in best or rms.sum() < best["kernel"]["rms"].sum():
                best["kernel"] = {"rms": rms, "lam": lam, "width": width, "a": a}
    best.update(mu=mu, ym=ym, Xfit=Xc[:n_fit], sq=sq, h=best["kernel"]["width"] * med)
    return best


class _ReaderTeacher:
    """A pixel policy: each of the 3 stacked frames read by a fitted reader, the teacher acting on the reads."""

    def __init__(self, readers: dict[str, Any], kind: str, observation_space, action_space) -> None:
        import torch

        self.torch, self.kind, self.r = torch, kind, readers
        self.teacher = torch.jit.load(str(TEACHER / "model.pt"))
        self.observation_space, self.action_space = observation_space, action_space

    def _read(self, x: np.ndarray) -> np.ndarray:
        xc = x - self.r["mu"]
        if self.kind == "ridge":
            return xc @ self.r["ridge"]["W"] + self.r["ym"]
        d2 = np.maximum((xc ** 2).sum(1)[:, None] + self.r["sq"][None] - 2 * xc @ self.r["Xfit"].T, 0)
        return np.exp(-d2 / self.r["h"]) @ self.r["kernel"]["a"] + self.r["ym"]

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        steps = []
        for k in range(3):  # oldest frame first, as the positions task stacks its steps
            r = self._read(obs[..., 3 * k:3 * k + 3].reshape(len(obs), -1).astype(np.float64) / 255.0)
            s1, s2 = np.clip(r[:, 1], -1, 1), np.clip(r[:, 2], -1, 1)
            steps.append(np.stack([r[:, 0], np.sqrt(1 - s1 ** 2), s1, np.sqrt(1 - s2 ** 2), s2], 1))
        with self.torch.no_grad():
            return self.teacher(self.torch.as_tensor(np.concatenate(steps, 1))).numpy().reshape(len(obs), 1)


def run_setting(label: str, supersample: int | None, n_fit: int, n_test: int, radii: list[float], starts: int,
                seed: int) -> dict[str, Any]:
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task(TASK, render={"supersample": supersample})
    rng = np.random.default_rng(seed)
    x = np.zeros((n_fit + n_test, task.spec.n))
    x[:, :3] = rng.uniform(-1, 1, (len(x), 3)) * np.asarray(BOX)
    frames, dt = _frames(task, x)
    readers = _fit_readers(frames.reshape(len(frames), -1).astype(np.float64) / 255.0,
                           _positions(x)[:, [0, 2, 4]], n_fit)
    kind = min(("ridge", "kernel"), key=lambda k: readers[k]["rms"].sum())
    env = task.make_env()
    policy = _ReaderTeacher(readers, kind, env.observation_space, env.action_space)
    env.close()
    xe = task.spec.xe
    z = np.random.default_rng(seed + 1).normal(size=(starts, task.spec.n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    with GymClosedLoop(task, policy, n_envs=starts, act_batch=starts) as loop:
        path = loop.rollout(xe[None], LONG, return_trajectories=True).states[0]
        d = ((path - xe) ** 2).sum(-1)
        rows = []
        for r in radii:
            loss = loop.simulate(xe + r * z, T, delta=DELTA).loss
            rows.append({"radius": r, "median": float(np.median(loss)), "worst": float(loss.max()),
                         "fails": int((loss > DELTA).sum())})
    k = -(-T // 10)
    return {"label": label, "supersample": supersample, "ms_per_frame": 1e3 * dt,
            "ridge_rms": readers["ridge"]["rms"].tolist(), "ridge_lam": readers["ridge"]["lam"],
            "kernel_rms": readers["kernel"]["rms"].tolist(), "kernel_width": readers["kernel"]["width"],
            "kernel_lam": readers["kernel"]["lam"], "reader": kind,
            "L_T_xe": float(d[T]), "max_last_k": float(d[T - k + 1:T + 1].max()), "k": k,
            "max_after_T": float(d[T + 1:].max()), "starts": rows}


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    radii = [r["radius"] for r in results[0]["starts"]]
    bar = 0.1 * DELTA
    lines = [
        "# Does the two-pole loop settle on the frames' best reads?",
        "",
        f"Generated by `python evaluations/frame_reader_loop.py{' --quick' if meta['quick'] else ''}` on "
        f"{meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs; MUJOCO_GL={meta['mujoco_gl']}, mujoco "
        f"{meta['mujoco']}).",
        "",
        f"`{TASK}`'s newest frame rendered at {meta['fit']} + {meta['test']} states near x_e (cart within "
        f"{BOX[0]} m, each hinge within {BOX[1]} rad, at rest); two readers of the cart position and the poles' sines "
        f"fitted on the first {meta['fit']} (ridge regression on the pixels, and Gaussian kernel ridge regression), "
        "with their rms errors on the rest. The better one reads each of the 3 stacked frames for "
        "`agents/lqr-cartpole-double-positions-robust` (the positions teacher designed for read errors) on the real "
        f"dm_control loop. Reproduce's protocol: T = {T} agent steps, delta = {DELTA}, loss ||x_T - x_e||^2; settled "
        f"when the largest loss from x_e over steps {T - results[0]['k'] + 1}-{T} is at most {bar:g} (0.1 delta). "
        f"Starts: {meta['starts']} on the C = I sphere at each radius.",
        "",
        "| frames | ms per frame | ridge reader rms (cart, sin 1, sin 2) | kernel reader rms | loop's reader | "
        f"from x_e: loss at T, largest over the last {results[0]['k']} | largest over steps {T + 1}-{LONG} | settled | "
        + " | ".join(f"r = {r}: fail, worst" for r in radii) + " |",
        "|---|---|---|---|---|---|---|---|" + "---|" * len(radii),
    ]
    for r in results:
        cells = [f"{s['fails']} of {meta['starts']}, {s['worst']:.3g}" for s in r["starts"]]
        lines.append(
            f"| {r['label']} | {r['ms_per_frame']:.1f} | " + ", ".join(f"{v:.5f}" for v in r["ridge_rms"]) + " | "
            + ", ".join(f"{v:.5f}" for v in r["kernel_rms"]) + f" | {r['reader']} | {r['L_T_xe']:.4g}, "
            f"{r['max_last_k']:.4g} | {r['max_after_T']:.3g} | {'yes' if r['max_last_k'] <= bar else 'no'} | "
            + " | ".join(cells) + " |")
    lines += [
        "",
        "The readers see each frame alone and are fitted at rest, as a pixel student's encoder reads a frame; the "
        "kernel reader is the finer. From x_e alone a loop can sit on the frames' staircase by chance (where every "
        "read at x_e happens to be near exact), so the starts are what tell the settings apart: a loop that brings "
        "them back on these reads does so on reads a pixel agent could make, and one that does not, on the frames' "
        "best reads, leaves an agent nothing to learn. Outside the fitted box (the largest radius) the readers "
        "extrapolate, and their loop fails there whatever the frames.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer states, starts and radii")
    ap.add_argument("--fit", type=int, default=None, help="states the readers are fitted on (default 4000)")
    ap.add_argument("--test", type=int, default=None, help="states they are chosen and scored on (default 1000)")
    ap.add_argument("--starts", type=int, default=None, help="starts per radius (default 16)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(RESULTS / "frame_reader_loop"), help="output path without extension")
    args = ap.parse_args(argv)
    import mujoco

    n_fit = args.fit or (600 if args.quick else 4000)
    n_test = args.test or (200 if args.quick else 1000)
    starts = args.starts or (4 if args.quick else 16)
    radii = [0.01] if args.quick else [0.005, 0.01, 0.02, 0.04]
    if min(n_fit, n_test, starts) < 1:
        ap.error(f"expected --fit, --test and --starts >= 1, actual values: {n_fit}, {n_test}, {starts}")
    results = []
    for label, k in SETTINGS:
        results.append(run_setting(label, k, n_fit, n_test, radii, starts, args.seed))
        print(f"{label}: {results[-1]}", flush=True)
    meta = machine_meta(mujoco_gl=os.environ.get("MUJOCO_GL"), mujoco=mujoco.__version__, quick=args.quick,
                        fit=n_fit, test=n_test, starts=starts, seed=args.seed)
    print(write_results(args.out, {"meta": meta, "results": results}, to_markdown(results, meta)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
