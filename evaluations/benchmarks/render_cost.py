"""Benchmark: per-frame render cost at 84 x 84, default shadow map vs ``shadowsize = 256``, and pixel identity.

Protocol (one run, both settings side by side):

- Tasks: ``cartpole-balance-pixels`` (dm_control cartpole through shimmy, camera 0) and
  ``pendulum-yin-pixels`` (roa_gym's MuJoCo-rendered Yin pendulum, camera 0), each loaded twice
  through :func:`roa_gym.tasks.load_task` with ``render={"shadowsize": None}`` (the model's default,
  2048 for both) and ``render={"shadowsize": 256}``.
- The same K states (seeded, inside each spec's admissible box) are set with
  ``reset(options={"state": x})``; then one frame per state is rendered by the base env's ``render()``
  (the call the pixel wrapper makes once per step), timed alone. A round of K frames is repeated;
  the median per-frame time over rounds is reported, rounds of the two settings interleaved.
- Pixel identity: the frames of the two settings at the same states are compared (max abs
  difference, fraction of differing pixel values), and each setting is rendered twice at the same
  state to check frames are deterministic.

Caveat: headless EGL on a shared 2-core machine; absolute times depend on the GL driver (software
rasteriser here unless a GPU is present), the ratio is what carries over.

Usage::

    python evaluations/benchmarks/render_cost.py          # writes evaluations/results/render_cost.{json,md}
    python evaluations/benchmarks/render_cost.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[2]
RESULTS = REPO / "evaluations" / "results"
TASKS = ("cartpole-balance-pixels", "pendulum-yin-pixels")
SETTINGS = (("default", None), ("256", 256))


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
    for label, s in SETTINGS:
        task = load_task(task_name, render={"shadowsize": s})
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
    a = np.stack(frames["default"]).astype(np.int16)
    b = np.stack(frames["256"]).astype(np.int16)
    diff = np.abs(a - b)
    h, w = a.shape[1:3]
    for env in envs.values():
        env.close()
    med = {label: 1e3 * statistics.median(v) for label, v in per_frame.items()}
    return {
        "task": task_name, "frame": f"{w}x{h}", "states": k, "rounds": rounds,
        "shadowsize": shadow, "ms_per_frame": med, "ms_per_frame_rounds": {k_: [1e3 * t for t in v]
                                                                            for k_, v in per_frame.items()},
        "speedup_256": med["default"] / med["256"],
        "identical": bool(diff.max() == 0), "max_abs_diff": int(diff.max()),
        "frac_values_differ": float((diff > 0).mean()), "mean_abs_diff": float(diff.mean()),
        "deterministic": deterministic,
    }


def gl_renderer() -> str:
    """The OpenGL renderer MuJoCo gets here (e.g. llvmpipe: software; a GPU name: hardware)."""
    try:
        import mujoco
        from OpenGL import GL

        ctx = mujoco.GLContext(16, 16)
        ctx.make_current()
        name = GL.glGetString(GL.GL_RENDERER).decode()
        ctx.free()
        return name
    except Exception as exc:  # pragma: no cover
        return f"unknown ({type(exc).__name__})"


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Render cost per frame: default shadow map vs shadowsize 256",
        "",
        f"Generated by `python evaluations/benchmarks/render_cost.py{' --quick' if meta['quick'] else ''}` on "
        f"{meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, shared; MUJOCO_GL={meta['mujoco_gl']}, "
        f"GL renderer {meta['gl_renderer']}, mujoco {meta['mujoco']}).",
        "",
        "One `render()` per state after `reset(options={\"state\": x})`, timed alone; median over "
        f"{meta['states']} states per round, median over {meta['rounds']} interleaved rounds.",
        "",
        "| task | frame | ms/frame (default) | ms/frame (256) | speedup | pixels identical | max abs diff | "
        "values differing |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        m = r["ms_per_frame"]
        lines.append(
            f"| {r['task']} | {r['frame']} | {m['default']:.2f} (shadowsize {r['shadowsize']['default']}) | "
            f"{m['256']:.2f} | **{r['speedup_256']:.2f}x** | {'yes' if r['identical'] else 'no'} | "
            f"{r['max_abs_diff']} | {100 * r['frac_values_differ']:.2f}% |"
        )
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
    meta = {"created_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.platform(),
            "cpus": os.cpu_count(), "mujoco_gl": os.environ.get("MUJOCO_GL"), "mujoco": mujoco.__version__,
            "gl_renderer": gl_renderer(),
            "states": k, "rounds": rounds, "quick": args.quick}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    md = to_markdown(results, meta)
    out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
