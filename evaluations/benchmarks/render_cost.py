"""Benchmark: per-frame render cost at 84 x 84 under the render settings a task can choose (shadow map size,
multisampling, skybox, reflections), and pixel identity.

Protocol (one run, every setting side by side):

- Tasks: ``cartpole-balance-pixels`` (dm_control cartpole through shimmy, camera 0) and ``pendulum-yin-pixels``
  (roa_gym's MuJoCo-rendered Yin pendulum, camera 0), each loaded once per setting through
  :func:`roa_gym.tasks.load_task` with a ``render`` override of all four keys (:data:`SETTINGS`): the model's defaults
  (a 2048 shadow map for both, MuJoCo's 4 offscreen multisamples, the skybox and reflections); ``shadowsize = 256``
  (pendulum-yin-pixels and cartpole-double-pixels as shipped); 256 with ``offsamples = 0``; ``shadowsize = 0`` (a
  shadow map of size 0 is none, the same bits as the lights' ``castshadow`` off); plain frames, no shadows, skybox or
  reflection (cartpole-balance-pixels as shipped; the skybox setting is dm_control's only, so the Yin pendulum has no
  such row); plain frames with ``offsamples = 0``.
- The same K states (seeded, inside each spec's admissible box) are set with
  ``reset(options={"state": x})``; then one frame per state is rendered by the call a rollout makes once per step
  (``PixelObservation.render_frame``, with the dm_control camera it keeps across frames; the Yin pendulum env's own
  ``render_frame``), timed alone. A round of K frames is repeated; the median per-frame time over rounds is reported,
  rounds of the settings interleaved.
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
SETTINGS = (("default", {"shadowsize": None, "offsamples": None, "skybox": None, "reflection": None}),
            ("shadowsize 256", {"shadowsize": 256, "offsamples": None, "skybox": None, "reflection": None}),
            ("256, offsamples 0", {"shadowsize": 256, "offsamples": 0, "skybox": None, "reflection": None}),
            ("no shadows", {"shadowsize": 0, "offsamples": None, "skybox": None, "reflection": None}),
            ("plain", {"shadowsize": 0, "offsamples": None, "skybox": False, "reflection": False}),
            ("plain, offsamples 0", {"shadowsize": 0, "offsamples": 0, "skybox": False, "reflection": False}))


def _settings(task_name: str) -> list[tuple[str, dict]]:
    """The settings a task takes (the skybox is a dm_control scene flag: the Yin pendulum keeps its own)."""
    from roa_gym.tasks import load_task

    dm = load_task(task_name).env_id.startswith("dm_control/")
    return [(label, r) for label, r in SETTINGS if dm or r["skybox"] is None]


def _shipped(task_name: str) -> str | None:
    """The label of the setting the task file renders with, or None."""
    from roa_gym.tasks import load_task

    r = load_task(task_name).render
    return next((label for label, o in SETTINGS if all(r[k] == v for k, v in o.items())), None)


def _states(spec: Any, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(spec.low), spec.xe - 1.0)
    hi = np.minimum(np.asarray(spec.high), spec.xe + 1.0)
    return rng.uniform(lo, hi, size=(k, spec.n))


def _frame_call(env: Any) -> Any:
    """What a rollout of the task env calls for a frame: its PixelObservation's ``render_frame`` (dm_control), else
    the base env's own ``render_frame`` (roa_gym's Yin pendulum renders its observation itself)."""
    from roa_gym.wrappers import pixel_wrapper

    w = pixel_wrapper(env)
    return env.unwrapped.render_frame if w is None else w.render_frame


def _render_round(env: Any, states: np.ndarray) -> tuple[list[float], list[np.ndarray]]:
    render_frame = _frame_call(env)
    times, frames = [], []
    for x in states:
        env.reset(options={"state": x})
        t = time.perf_counter()
        frame = render_frame()
        times.append(time.perf_counter() - t)
        frames.append(np.asarray(frame).copy())
    return times, frames


def bench(task_name: str, k: int, rounds: int, seed: int) -> dict[str, Any]:
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import find_mujoco_model

    settings = _settings(task_name)
    envs, shadow = {}, {}
    for label, r in settings:
        task = load_task(task_name, render=r)
        envs[label] = task.make_env()
        envs[label].reset(options={"state": task.spec.xe})  # first render: GL context, shadow map
        shadow[label] = int(find_mujoco_model(envs[label]).vis.quality.shadowsize)
    spec = task.spec
    states = _states(spec, k, seed)
    per_frame: dict[str, list[float]] = {label: [] for label, _ in settings}
    frames: dict[str, list[np.ndarray]] = {}
    for _ in range(rounds):
        for label, _ in settings:
            times, fr = _render_round(envs[label], states)
            per_frame[label].append(statistics.median(times))
            frames.setdefault(label, fr)
    # determinism: a second render at the same states gives the same frames
    deterministic = {}
    for label, _ in settings:
        _, again = _render_round(envs[label], states[:4])
        deterministic[label] = all(np.array_equal(a, b) for a, b in zip(again, frames[label][:4]))
    ref = settings[0][0]
    a = np.stack(frames[ref]).astype(np.int16)
    h, w = a.shape[1:3]
    for env in envs.values():
        env.close()
    med = {label: 1e3 * statistics.median(v) for label, v in per_frame.items()}
    vs = {}
    for label, _ in settings[1:]:
        diff = np.abs(a - np.stack(frames[label]).astype(np.int16))
        vs[label] = {"speedup": med[ref] / med[label], "identical": bool(diff.max() == 0),
                     "max_abs_diff": int(diff.max()), "frac_values_differ": float((diff > 0).mean()),
                     "mean_abs_diff": float(diff.mean())}
    return {
        "task": task_name, "frame": f"{w}x{h}", "states": k, "rounds": rounds, "shipped": _shipped(task_name),
        "shadowsize": shadow, "ms_per_frame": med, "ms_per_frame_rounds": {k_: [1e3 * t for t in v]
                                                                            for k_, v in per_frame.items()},
        "against_default": vs, "deterministic": deterministic,
    }


def to_markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Render cost per frame: shadow map, multisampling, skybox and reflections",
        "",
        f"Generated by `python evaluations/benchmarks/render_cost.py{' --quick' if meta['quick'] else ''}` on "
        f"{meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, shared; MUJOCO_GL={meta['mujoco_gl']}, "
        f"GL renderer {meta['gl_renderer']}, mujoco {meta['mujoco']}).",
        "",
        "One frame per state by a rollout's call (`PixelObservation.render_frame`, the Yin env's `render_frame`) "
        "after `reset(options={\"state\": x})`, timed alone; median over "
        f"{meta['states']} states per round, median over {meta['rounds']} interleaved rounds. Settings (a task's "
        "`[render]` keys): *default* is the model's own (a 2048 shadow map, MuJoCo's 4 offscreen multisamples, the "
        "skybox and reflections); *shadowsize 256*; *offsamples 0* turns multisampling off; *no shadows* is "
        "`shadowsize = 0`; *plain* is no shadows, `skybox = false` (a black background; dm_control tasks only) and "
        "`reflection = false`. **shipped** marks the setting the task file renders with; cartpole-double-pixels "
        "renders as pendulum-yin-pixels does (shadowsize 256). An agent is trained and evaluated with the same "
        "setting: frames of two settings are not the same bits.",
        "",
        "| task | setting | ms/frame | speed-up against default | pixel values differing from default | max abs diff |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        m, v = r["ms_per_frame"], r["against_default"]
        for label, ms in m.items():
            name = f"**{label}** (shipped)" if label == r.get("shipped") else label
            if label not in v:
                cells = [f"{ms:.2f} (shadowsize {r['shadowsize'][label]})", "1.00x", "-", "-"]
            else:
                d = v[label]
                cells = [f"{ms:.2f}", f"**{d['speedup']:.2f}x**", f"{100 * d['frac_values_differ']:.2f}%",
                         str(d["max_abs_diff"])]
            lines.append(f"| {r['task']} ({r['frame']}) | {name} | " + " | ".join(cells) + " |")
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
