"""Benchmark: per-frame render cost at 84 x 84: default shadow map, ``shadowsize = 256`` and ``shadowsize = 256`` with
``offsamples = 0`` (no multisampling), and pixel identity.

Protocol (one run, both settings side by side):

- Tasks: ``cartpole-balance-pixels`` (dm_control cartpole through shimmy, camera 0) and
  ``pendulum-yin-pixels`` (roa_gym's MuJoCo-rendered Yin pendulum, camera 0), each loaded three times
  through :func:`roa_gym.tasks.load_task` with ``render={"shadowsize": None}`` (the model's default,
  2048 for both), ``render={"shadowsize": 256}`` (the shipped tasks') and ``render={"shadowsize": 256,
  "offsamples": 0}`` (MuJoCo's default offscreen multisampling is 4).
- The same K states (seeded, inside each spec's admissible box) are set with
  ``reset(options={"state": x})``; then one frame per state is rendered by the base env's ``render()``
  (the call the pixel wrapper makes once per step), timed alone. A round of K frames is repeated;
  the median per-frame time over rounds is reported, rounds of the two settings interleaved.
- Pixel identity: the frames of each setting are compared with the first's (max abs difference, fraction of
  differing pixel values) at the same states, and each setting is rendered twice at the same state to check frames
  are deterministic.

Caveat: headless EGL on a shared 2-core machine; absolute times depend on the GL driver (software
rasteriser here unless a GPU is present), the ratio is what carries over.

Usage::

    python evaluations/benchmarks/render_cost.py          # writes evaluations/results/render_cost.{json,md}
    python evaluations/benchmarks/render_cost.py --quick
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.wrappers.pixels import gl_renderer

REPO = pathlib.Path(__file__).resolve().parents[2]
RESULTS = REPO / "evaluations" / "results"
TASKS = ("cartpole-balance-pixels", "pendulum-yin-pixels")
#: label -> the task's render override (the first is the reference of the speed-ups and pixel comparisons)
SETTINGS = (("default", {"shadowsize": None}), ("256", {"shadowsize": 256}),
            ("256, offsamples 0", {"shadowsize": 256, "offsamples": 0}))


def _states(spec: Any, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(spec.low), spec.xe - 1.0)
    hi = np.minimum(np.asarray(spec.high), spec.xe + 1.0)
    return rng.uniform(lo, hi, size=(k, spec.n))


def _render_round(env: Any, states: np.ndarray) -> tuple[list[float], list[np.ndarray]]:
    base = env.unwrapped
    times, frames = [], []
    for x in states:
        env.reset(options={"state": x})
        t = time.perf_counter()
        frame = base.render()
        times.append(time.perf_counter() - t)
        frames.append(np.asarray(frame).copy())
    return times, frames


def bench(task_name: str, k: int, rounds: int, seed: int) -> dict[str, Any]:
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import find_mujoco_model

    envs, shadow = {}, {}
    for label, r in SETTINGS:
        task = load_task(task_name, render=r)
        envs[label] = task.make_env()
        envs[label].reset(options={"state": task.spec.xe})  # first render: GL context, shadow map
        shadow[label] = int(find_mujoco_model(envs[label]).vis.quality.shadowsize)
    spec = task.spec
    states = _states(spec, k, seed)
    per_frame: dict[str, list[float]] = {label: [] for label, _ in SETTINGS}
    frames: dict[str, list[np.ndarray]] = {}
    for _ in range(rounds):
        for label, _ in SETTINGS:
            times, fr = _render_round(envs[label], states)
            per_frame[label].append(statistics.median(times))
            frames.setdefault(label, fr)
    # determinism: a second render at the same states gives the same frames
    deterministic = {}
    for label, _ in SETTINGS:
        _, again = _render_round(envs[label], states[:4])
        deterministic[label] = all(np.array_equal(a, b) for a, b in zip(again, frames[label][:4]))
    ref = SETTINGS[0][0]
    a = np.stack(frames[ref]).astype(np.int16)
    h, w = a.shape[1:3]
    for env in envs.values():
        env.close()
    med = {label: 1e3 * statistics.median(v) for label, v in per_frame.items()}
    vs = {}
    for label, _ in SETTINGS[1:]:
        diff = np.abs(a - np.stack(frames[label]).astype(np.int16))
        vs[label] = {"speedup": med[ref] / med[label], "identical": bool(diff.max() == 0),
                     "max_abs_diff": int(diff.max()), "frac_values_differ": float((diff > 0).mean()),
                     "mean_abs_diff": float(diff.mean())}
    return {
        "task": task_name, "frame": f"{w}x{h}", "states": k, "rounds": rounds,
        "shadowsize": shadow, "ms_per_frame": med, "ms_per_frame_rounds": {k_: [1e3 * t for t in v]
                                                                            for k_, v in per_frame.items()},
        "against_default": vs, "deterministic": deterministic,
    }


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    labels = [label for label, _ in SETTINGS]
    lines = [
        "# Render cost per frame: default shadow map, shadowsize 256, and shadowsize 256 without multisampling",
        "",
        f"Generated by `python evaluations/benchmarks/render_cost.py{' --quick' if meta['quick'] else ''}` on "
        f"{meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, shared; MUJOCO_GL={meta['mujoco_gl']}, "
        f"GL renderer {meta['gl_renderer']}, mujoco {meta['mujoco']}).",
        "",
        "One `render()` per state after `reset(options={\"state\": x})`, timed alone; median over "
        f"{meta['states']} states per round, median over {meta['rounds']} interleaved rounds. The shipped pixel tasks "
        "render at shadowsize 256 with MuJoCo's 4 offscreen multisamples; `offsamples = 0` in a task's `[render]` "
        "turns multisampling off (an agent must be trained with the setting it is evaluated with).",
        "",
        "| task | frame | " + " | ".join(f"ms/frame ({lb})" for lb in labels) + " | "
        + " | ".join(f"{lb}: speedup, values differing, max abs diff" for lb in labels[1:]) + " |",
        "|---|---|" + "---|" * (len(labels) + len(labels) - 1),
    ]
    for r in results:
        m, v = r["ms_per_frame"], r["against_default"]
        cells = [f"{m[labels[0]]:.2f} (shadowsize {r['shadowsize'][labels[0]]})"]
        cells += [f"{m[lb]:.2f}" for lb in labels[1:]]
        cells += [f"**{v[lb]['speedup']:.2f}x**, {100 * v[lb]['frac_values_differ']:.2f}%, {v[lb]['max_abs_diff']}"
                  for lb in labels[1:]]
        lines.append(f"| {r['task']} | {r['frame']} | " + " | ".join(cells) + " |")
    lines += ["", "Frames are deterministic (same state, same pixels): " + ", ".join(
        f"{r['task']} {all(r['deterministic'].values())}" for r in results) + ".", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer states and rounds")
    ap.add_argument("--states", type=int, default=None)
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(RESULTS / "render_cost"), help="output path without extension")
    args = ap.parse_args(argv)
    import mujoco

    k = args.states or (10 if args.quick else 30)
    rounds = args.rounds or (3 if args.quick else 7)
    results = [bench(name, k, rounds, args.seed) for name in TASKS]
    meta = machine_meta(mujoco_gl=os.environ.get("MUJOCO_GL"), mujoco=mujoco.__version__, gl_renderer=gl_renderer(),
                        states=k, rounds=rounds, quick=args.quick)
    print(write_results(args.out, {"meta": meta, "results": results}, to_markdown(results, meta)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
