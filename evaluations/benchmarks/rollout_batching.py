"""Benchmark: batched lockstep rollouts vs one env at a time, and one vs two worker processes.

Protocol (one run, all configurations side by side, same initial states):

- ``batched``: :class:`roa_gym.rollout.GymClosedLoop` with ``n_envs = B`` copies in lockstep, one
  ``policy.act`` call per step for the whole batch.
- ``naive``: one env, the B initial states one after the other, one ``policy.act`` call per env per
  step (batch of 1), as a plain evaluation loop does.
- ``workers=2``: ``GymClosedLoop(..., workers=2)``, the batch split over two processes (worker start-up
  is excluded: it happens once per loop, not per batch).

Tasks:

- state: Pendulum-v1 with the rl-zoo SAC agent (``agents/rl-zoo/sac/Pendulum-v1_1``, through
  ``roa_gym.policies.load_policy``); a fixed-seed torch MLP of SB3's default size (256, 256) if the
  loader is missing.
- pixels: the ``pendulum-yin-pixels`` task (84 x 84 RGB, frame stack from the task file), with a
  fixed-seed torch CNN of SB3's ``NatureCNN`` shape (no trained pixel agent is needed to time the
  forward pass; its actions are clipped to the action space).

Each configuration is repeated; the median wall time is reported, with the ratio naive / batched and
workers=1 / workers=2. Caveat: the machine is shared (2 cores, several jobs), so absolute times are
noisy; the ratios are measured within one run, interleaved by repeat.

Usage::

    python evaluations/benchmarks/rollout_batching.py            # writes evaluations/results/rollout_batching.{json,md}
    python evaluations/benchmarks/rollout_batching.py --quick    # smaller B, T, repeats
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.wrappers.pixels import gl_renderer

REPO = pathlib.Path(__file__).resolve().parents[2]
RESULTS = REPO / "evaluations" / "results"
SAC_RUN = REPO / "agents" / "rl-zoo" / "sac" / "Pendulum-v1_1"


# ---- policies (module level: picklable for the worker processes) -------------------------------------
class TorchMLP:
    """Fixed-seed MLP obs -> tanh action (SB3's default actor size), batched ``act``."""

    def __init__(self, obs_dim: int, act_dim: int, high: float, hidden: int = 256, seed: int = 0) -> None:
        import torch

        torch.manual_seed(seed)
        self.net = torch.nn.Sequential(torch.nn.Linear(obs_dim, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, act_dim), torch.nn.Tanh())
        self.high = float(high)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.high * self.net(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy()


class TorchCNN:
    """Fixed-seed NatureCNN-shaped policy on (B, H, W, C) uint8 frames (channels = 3 x frame stack)."""

    def __init__(self, obs_shape: tuple[int, ...], act_dim: int, high: float, seed: int = 0) -> None:
        import torch
        from torch import nn

        torch.manual_seed(seed)
        h, w, c = obs_shape
        self.net = nn.Sequential(
            nn.Conv2d(c, 32, 8, stride=4), nn.ReLU(), nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n_flat = self.net(torch.zeros(1, c, h, w)).shape[1]
        self.head = nn.Sequential(nn.Linear(n_flat, 256), nn.ReLU(), nn.Linear(256, act_dim), nn.Tanh())
        self.high = float(high)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs)).float().permute(0, 3, 1, 2) / 255.0
            return self.high * self.head(self.net(x)).numpy()


def load_sac() -> Any:
    from roa_gym.policies import load_policy

    return load_policy(str(SAC_RUN))


def make_pendulum() -> Any:
    import gymnasium as gym

    from roa_gym.wrappers import ResetToState

    return ResetToState(gym.make("Pendulum-v1"))


def flat_pixels(obs: Any) -> np.ndarray:
    """A frame-stacked observation as one (H, W, 3N) array (whatever layout the stack wrapper uses)."""
    a = np.asarray(obs)
    if a.ndim == 4:  # (N, H, W, C) -> (H, W, N*C)
        a = np.concatenate(list(a), axis=-1)
    return a


class PixelAdapter:
    """Gives TorchCNN channel-stacked frames whatever the stack layout."""

    def __init__(self, cnn: TorchCNN) -> None:
        self.cnn = cnn

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.cnn.act(np.stack([flat_pixels(o) for o in obs]))


# ---- timing ------------------------------------------------------------------------------------------
def naive_rollouts(env: Any, policy: Any, x0: np.ndarray, horizon: int) -> np.ndarray:
    """One env, one state after another, one policy call (batch of 1) per step."""
    from roa_gym.rollout import lift_time_limits

    lift_time_limits(env)
    get_state = env.get_wrapper_attr("get_state")
    finals = []
    for i, x in enumerate(x0):
        obs, _ = env.reset(seed=i, options={"state": x})
        for _ in range(horizon):
            a = policy.act(np.asarray(obs)[None])[0]
            obs, _, terminated, _, _ = env.step(a)
            if terminated:
                break
        finals.append(get_state())
    return np.asarray(finals)


def bench_task(name: str, env_fn: Any, policy: Any, policy_for_workers: Any, x0: np.ndarray, horizon: int,
               repeats: int, workers: int) -> dict[str, Any]:
    from roa_gym.rollout import GymClosedLoop

    B = x0.shape[0]
    batched = GymClosedLoop(env_fn, policy, n_envs=B)
    single = env_fn.make_env() if hasattr(env_fn, "make_env") else env_fn()
    multi = GymClosedLoop(env_fn, policy_for_workers, n_envs=B, workers=workers) if workers > 1 else None
    # warm up every configuration (first renders, torch kernels, worker imports)
    batched.rollout(x0[:2], 2)
    naive_rollouts(single, policy, x0[:1], 2)
    if multi is not None:
        multi.rollout(x0[:2], 2)
    times: dict[str, list[float]] = {"batched": [], "naive": [], f"workers={workers}": []}
    finals = {}
    for _ in range(repeats):
        t = time.perf_counter()
        finals["batched"] = batched.rollout(x0, horizon).final
        times["batched"].append(time.perf_counter() - t)
        t = time.perf_counter()
        finals["naive"] = naive_rollouts(single, policy, x0, horizon)
        times["naive"].append(time.perf_counter() - t)
        if multi is not None:
            t = time.perf_counter()
            finals["workers"] = multi.rollout(x0, horizon).final
            times[f"workers={workers}"].append(time.perf_counter() - t)
    if multi is not None:
        multi.close()
    batched.close()
    single.close()
    med = {k: statistics.median(v) for k, v in times.items() if v}
    best = {k: min(v) for k, v in times.items() if v}
    agree = float(np.max(np.abs(finals["batched"] - finals["naive"])))
    res = {
        "task": name, "B": B, "T": horizon, "repeats": repeats, "env_steps": B * horizon,
        "median_s": med, "min_s": best, "all_s": times,
        "ratio_naive_over_batched": med["naive"] / med["batched"],
        "ratio_naive_over_batched_min": best["naive"] / best["batched"],
        "us_per_env_step": {k: 1e6 * v / (B * horizon) for k, v in med.items()},
        "max_abs_final_diff_batched_vs_naive": agree,
    }
    if multi is not None:
        res["ratio_w1_over_w2"] = med["batched"] / med[f"workers={workers}"]
        res["ratio_w1_over_w2_min"] = best["batched"] / best[f"workers={workers}"]
        res["max_abs_final_diff_w1_vs_w2"] = float(np.max(np.abs(finals["batched"] - finals["workers"])))
    return res


def state_task(quick: bool) -> tuple[Any, ...]:
    from roa_gym.rollout import PolicyLoader

    try:
        policy = load_sac()
        loader: Any = PolicyLoader(load_sac)
        label = f"Pendulum-v1, rl-zoo SAC ({SAC_RUN.relative_to(REPO)})"
    except Exception as exc:  # the policies helper's loader not there yet
        print(f"load_policy unavailable ({exc}); timing a fixed-seed torch MLP instead", file=sys.stderr)
        policy = TorchMLP(3, 1, 2.0)
        loader = PolicyLoader(TorchMLP, (3, 1, 2.0))
        label = "Pendulum-v1, torch MLP 256x256 (fixed seed)"
    rng = np.random.default_rng(0)
    B, T = (16, 50) if quick else (64, 200)
    x0 = rng.uniform([-np.pi, -8.0], [np.pi, 8.0], size=(B, 2))
    return label, make_pendulum, policy, loader, x0, T


def pixel_task(quick: bool) -> tuple[Any, ...]:
    from roa_gym.rollout import PolicyLoader
    from roa_gym.tasks import load_task

    task = load_task("pendulum-yin-pixels")
    env = task.make_env()
    obs, _ = env.reset(options={"state": task.spec.xe})
    shape = flat_pixels(obs).shape
    high = float(np.max(env.action_space.high))
    act_dim = int(np.prod(env.action_space.shape))
    env.close()
    policy = PixelAdapter(TorchCNN(shape, act_dim, high))
    loader = PolicyLoader(_make_pixel_policy, (shape, act_dim, high))
    rng = np.random.default_rng(0)
    B, T = (8, 20) if quick else (16, 50)
    x0 = task.spec.xe + rng.uniform(-0.5, 0.5, size=(B, task.spec.n))
    label = f"{task.name} ({shape[0]}x{shape[1]}, frame_stack={task.frame_stack}), torch NatureCNN (fixed seed)"
    return label, task, policy, loader, x0, T


def _make_pixel_policy(shape: tuple[int, ...], act_dim: int, high: float) -> PixelAdapter:
    return PixelAdapter(TorchCNN(shape, act_dim, high))


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    w = meta["workers"]
    lines = [
        "# Batched lockstep rollouts vs one env at a time",
        "",
        f"Generated by `python evaluations/benchmarks/rollout_batching.py{' --quick' if meta['quick'] else ''}` "
        f"on {meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, shared; torch threads = 1; "
        f"GL renderer {meta['gl_renderer']}).",
        "",
        "- **batched**: `GymClosedLoop`, B env copies in lockstep, one `policy.act` per step for the batch.",
        "- **naive**: one env, one initial state after another, one `policy.act` (batch of 1) per step.",
        f"- **workers={w}**: `GymClosedLoop(..., workers={w})`, the batch split over {w} processes (start-up "
        "excluded).",
        f"- Median of {meta['repeats']} repeats, interleaved; the same initial states for every configuration.",
        "",
        f"| task | B x T | naive (s) | batched (s) | naive / batched | workers={w} (s) | workers 1 / {w} |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        m = r["median_s"]
        wk = f"workers={w}"
        lines.append(
            f"| {r['task']} | {r['B']} x {r['T']} | {m['naive']:.3f} | {m['batched']:.3f} | "
            f"**{r['ratio_naive_over_batched']:.1f}x** | {m.get(wk, float('nan')):.3f} | "
            f"{r.get('ratio_w1_over_w2', float('nan')):.2f}x |"
        )
    lines += ["", "Per env step (microseconds, median):", ""]
    for r in results:
        us = ", ".join(f"{k} {v:.0f}" for k, v in r["us_per_env_step"].items())
        lines.append(f"- {r['task']}: {us}; batched and naive final states agree to "
                     f"{r['max_abs_final_diff_batched_vs_naive']:.1e}")
    lines += ["", "The same ratios from the fastest repeat of each configuration (less sensitive to the other "
              "jobs on the machine):", ""]
    for r in results:
        lines.append(f"- {r['task']}: naive / batched {r['ratio_naive_over_batched_min']:.1f}x, "
                     f"workers 1 / {w} {r.get('ratio_w1_over_w2_min', float('nan')):.2f}x")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small B, T and repeats (a smoke run)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", default="state,pixels", help="comma-separated subset of state,pixels")
    ap.add_argument("--out", default=str(RESULTS / "rollout_batching"), help="output path without extension")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    repeats = args.repeats or (2 if args.quick else 5)
    results = []
    builders = {"state": state_task, "pixels": pixel_task}
    for key in args.tasks.split(","):
        label, env_fn, policy, loader, x0, T = builders[key](args.quick)
        print(f"[{key}] {label}: B={x0.shape[0]}, T={T}, repeats={repeats}", file=sys.stderr)
        res = bench_task(label, env_fn, policy, loader, x0, T, repeats, args.workers)
        print(json.dumps(res["median_s"]), file=sys.stderr)
        results.append(res)
    meta = machine_meta(repeats=repeats, workers=args.workers, quick=args.quick, gl_renderer=gl_renderer())
    print(write_results(args.out, {"meta": meta, "results": results}, to_markdown(results, meta)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
