"""Benchmark: how finely an 84 x 84 frame of the cartpole pixel tasks resolves the cart's position and the poles'
angles: rendered at 84 x 84, without multisampling, and rendered at 2x and 3x then area-averaged.

Why: a pixel agent can act on no finer a read of the state than its frames give. Anti-aliasing with MuJoCo's
4 offscreen multisamples changes an edge's pixels only where the edge crosses a sample, so a body's image moves in
steps, not smoothly, and near the upright (every edge vertical, every row's samples at the same offsets) the steps
of all rows coincide.

Protocol (one run, the settings side by side, on each task):

- Tasks ``cartpole-double-pixels`` and ``cartpole-balance-pixels`` through :func:`roa_gym.tasks.load_task`, with
  the render overrides of :data:`SETTINGS` (their other render keys as in their files); the frame is the newest of
  the task env's own observation. 2x and 3x are the task's ``[render] supersample``: rendered that much larger and
  area-averaged to 84 x 84 by :class:`roa_gym.wrappers.PixelObservation` (cv2 ``INTER_AREA``).
- The background: the frame with the cart moved far out of view (x = 50). A frame's foreground weight is
  ``max(0, (F - B) . c)`` per pixel, ``c = (1, 0.4, 0)`` (the orange bodies against the blue background).
- Each coordinate (the cart's position, each pole's angle from the vertical; the others at x_e, and the upper pole
  kept at its angle while the lower one turns) is swept from x_e over a span of about one pixel of motion in
  equal steps. The read is the x-centroid of the foreground weight (the whole frame): linear in the coordinate for
  an image that moves smoothly, and a staircase where it moves in steps.
- Reported per coordinate: the fitted slope (pixels per unit of the coordinate) and the rms and largest distance
  from the fitted line, in the coordinate's units: the resolution a reader of the frame's geometry meets. Also
  the median time of one frame (a reset to the state: its render and average) over the sweep.

Usage::

    python evaluations/benchmarks/frame_resolution.py     # writes evaluations/results/frame_resolution.{json,md}
    python evaluations/benchmarks/frame_resolution.py --quick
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

from roa_gym.wrappers.pixels import gl_renderer  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[2]
RESULTS = REPO / "evaluations" / "results"
TASKS = ("cartpole-double-pixels", "cartpole-balance-pixels")
SIZE = 84
#: label -> (render overrides, render size factor); the others as each task's file has them
SETTINGS = (("84 x 84", {}, 1), ("offsamples 0", {"offsamples": 0}, 1),
            ("rendered 2x, averaged", {}, 2), ("rendered 3x, averaged", {}, 3))
SPAN = 0.06  # about one pixel of motion, for the cart (m) and for the poles' angles (rad), at camera 0
WEIGHT = np.array([1.0, 0.4, 0.0], dtype=np.float32)
FAR = 50.0  # a cart position out of view


def _sweeps(n: int) -> list[tuple[str, int]]:
    """(coordinate name, index into qpos) per coordinate: the cart and each pole's hinge."""
    return [("cart position (m)", 0)] + [(f"pole {i} angle (rad)", i) for i in range(1, n)]


def _renderer(task_name: str, render: dict[str, Any], factor: int):
    """(env, frame(qpos) -> 84 x 84 x 3 float32): the newest frame of the task's own observation, its render keys
    overridden (the factor as the task's supersample: rendered that much larger, then area-averaged)."""
    from roa_gym.tasks import load_task

    task = load_task(task_name, render={**render, "supersample": factor if factor > 1 else None})
    env = task.make_env()
    nq = task.spec.n // 2

    def frame(q: np.ndarray) -> tuple[np.ndarray, float]:
        t = time.perf_counter()
        obs, _ = env.reset(options={"state": np.r_[q, np.zeros(nq)]})
        f = np.asarray(obs)[:, :, -3:]
        return f.astype(np.float32), time.perf_counter() - t

    return env, nq, frame


def bench(task_name: str, steps: int) -> dict[str, Any]:
    out: dict[str, Any] = {"task": task_name, "steps": steps, "settings": {}}
    for label, render, factor in SETTINGS:
        env, nq, frame = _renderer(task_name, render, factor)
        far = np.zeros(nq)
        far[0] = FAR
        bg, _ = frame(far)
        xs = np.arange(SIZE, dtype=np.float32)
        s = np.linspace(0.0, SPAN, steps)
        rows, times = {}, []
        for name, i in _sweeps(nq):
            reads = []
            for v in s:
                q = np.zeros(nq)
                q[i] = v
                if i + 1 < nq:
                    q[i + 1] = -v  # the next pole keeps its angle from the vertical
                f, dt = frame(q)
                times.append(dt)
                w = np.maximum((f - bg) @ WEIGHT, 0.0)
                reads.append(float((w.sum(0) * xs).sum() / w.sum()))
            reads = np.asarray(reads)
            slope, icpt = np.polyfit(s, reads, 1)
            dev = (reads - (icpt + slope * s)) / slope
            rows[name] = {"px_per_unit": float(slope), "rms": float(np.sqrt(np.mean(dev ** 2))),
                          "max": float(np.abs(dev).max())}
        env.close()
        out["settings"][label] = {"coordinates": rows, "ms_per_frame": 1e3 * statistics.median(times),
                                  "render": {**render, "factor": factor}}
    return out


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    labels = [label for label, _, _ in SETTINGS]
    lines = [
        "# What an 84 x 84 cartpole frame resolves: the cart's position and the poles' angles",
        "",
        f"Generated by `python evaluations/benchmarks/frame_resolution.py{' --quick' if meta['quick'] else ''}` on "
        f"{meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, shared; MUJOCO_GL={meta['mujoco_gl']}, "
        f"GL renderer {meta['gl_renderer']}, mujoco {meta['mujoco']}).",
        "",
        f"Each coordinate is swept from x_e over {SPAN} (about one pixel of motion) in {meta['steps']} steps, the "
        "others at x_e. The read is the x-centroid of the frame's foreground (the orange bodies against the "
        "background frame). The table gives how far that read departs from the line fitted to it, rms and "
        "largest, in the coordinate's units (the slope is the whole foreground's: what does not move dilutes it, "
        "and the ratio is the same). A frame that moved smoothly with the state would give about 0. "
        "Every setting keeps the task file's other render keys (cartpole-balance-pixels: plain frames; "
        "cartpole-double-pixels: a 256 shadow map) and MuJoCo's 4 offscreen multisamples (anti-aliasing) but "
        "the one without. \"Rendered 2x/3x, averaged\" is `[render] supersample = 2/3`: rendered at 168/252 "
        "pixels and area-averaged to 84 x 84; both tasks ship with 84 x 84. Time: one frame (a reset to the state: "
        "its render and average), median over the sweep.",
        "",
        "| task | coordinate | read's slope (px per unit) | " + " | ".join(f"{lb}: rms, max" for lb in labels) + " |",
        "|---|---|---|" + "---|" * len(labels),
    ]
    for r in results:
        ref = r["settings"][labels[0]]["coordinates"]
        for name, c in ref.items():
            cells = [f"{r['settings'][lb]['coordinates'][name]['rms']:.5f}, "
                     f"{r['settings'][lb]['coordinates'][name]['max']:.4f}" for lb in labels]
            lines.append(f"| {r['task']} | {name} | {c['px_per_unit']:.1f} | " + " | ".join(cells) + " |")
        lines.append(f"| {r['task']} | ms per frame | | "
                     + " | ".join(f"{r['settings'][lb]['ms_per_frame']:.1f}" for lb in labels) + " |")
    lines += [
        "",
        "Near the upright, a reader of the frames' geometry cannot do better than the rms column, and its error is "
        "a function of the state (the same at the same state), not noise that averages out over steps.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps per sweep")
    ap.add_argument("--steps", type=int, default=None, help="steps per sweep (default 121, --quick 31)")
    ap.add_argument("--out", default=str(RESULTS / "frame_resolution"), help="output path without extension")
    args = ap.parse_args(argv)
    import mujoco

    steps = args.steps or (31 if args.quick else 121)
    if steps < 3:
        ap.error(f"expected --steps >= 3, actual value: {steps}")
    results = [bench(name, steps) for name in TASKS]
    meta = machine_meta(mujoco_gl=os.environ.get("MUJOCO_GL"), mujoco=mujoco.__version__, gl_renderer=gl_renderer(),
                        steps=steps, quick=args.quick)
    print(write_results(args.out, {"meta": meta, "results": results}, to_markdown(results, meta)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
