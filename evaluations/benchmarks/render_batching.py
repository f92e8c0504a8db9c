"""Benchmark: can a batch of pixel rollouts render cheaper per frame? Each copy through its own wrapper against one
GL context for the whole batch and against one tiled render of the batch, with pixel identity.

Rendering is most of a pixel estimate's time (``roa_gym.search``'s profile of the cartpole pixel agent at the agents
table's budget: 474 s of 618 s in ``render``). A lockstep batch of 16 env copies renders 16 frames per step, one per
copy, each through its own dm_control ``Camera`` (the pixel wrapper keeps one per copy), whose physics has its own
GL context and render thread. Two ways to batch them, side by side in one run:

- ``per copy``: each copy through its own wrapper, :meth:`roa_gym.wrappers.pixels.PixelObservation.render_frame`;
- ``one context``: what the batched pixel stepper ships, :class:`roa_gym.wrappers.pixels.SharedFrameRenderer`: every
  copy's frame through the first copy's GL context and ``MjrContext`` (per copy ``mjv_updateScene`` from its data,
  ``mjr_render``, ``mjr_readPixels``; no switch among the copies' contexts);
- ``tiled``: one MuJoCo GL context of its own, the copies rendered into the viewports of one 4 x 4 offscreen buffer
  and read back once.

Protocol: ``cartpole-balance-pixels`` (the task's own render settings: 84 x 84, camera 0, plain frames), 16 env
copies made by the task; per round the copies are reset to 16 fresh states (seeded, inside the spec's admissible
box) and each method renders the 16 frames, timed alone (the resets not included); methods interleaved, the median
per-frame time over rounds. Pixel identity: each method's frames against the per-copy ones, at the same states.

Usage::

    python evaluations/benchmarks/render_batching.py      # writes evaluations/results/render_batching.{json,md}
"""

from __future__ import annotations

import argparse
import copy
import os
import pathlib
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[2]
OUT = REPO / "evaluations" / "results" / "render_batching"
TASK = "cartpole-balance-pixels"
COPIES, COLS = 16, 4
METHODS = ("per copy", "one context", "tiled")


class TiledRenderer:
    """One GL context, MjrContext and scene of its own for copies of one model, rendered into one buffer's tiles."""

    def __init__(self, model: Any, width: int, height: int, camera_id: int) -> None:
        import mujoco

        self.mj, self.w, self.h = mujoco, width, height
        self.model = copy.copy(model)  # the offscreen buffer's size is the model's: a copy, the copies' untouched
        rows = -(-COPIES // COLS)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width * COLS)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height * rows)
        self.gl = mujoco.GLContext(width * COLS, height * rows)
        self.gl.make_current()
        self.ctx = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.ctx)
        self.scene = mujoco.MjvScene(self.model, maxgeom=10_000)
        self.opt, self.pert, self.cam = mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjvCamera()
        self.cam.type, self.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, camera_id
        self.big = np.empty((height * rows, width * COLS, 3), np.uint8)

    def _draw(self, data: Any, rect: Any) -> None:
        mj = self.mj
        mj.mjv_updateScene(self.model, data, self.opt, self.pert, self.cam, mj.mjtCatBit.mjCAT_ALL, self.scene)
        mj.mjr_render(rect, self.scene, self.ctx)

    def tiled(self, datas: list[Any]) -> list[np.ndarray]:
        self.gl.make_current()
        mj, w, h = self.mj, self.w, self.h
        for i, d in enumerate(datas):
            self._draw(d, mj.MjrRect((i % COLS) * w, (i // COLS) * h, w, h))
        mj.mjr_readPixels(self.big, None, mj.MjrRect(0, 0, self.big.shape[1], self.big.shape[0]), self.ctx)
        return [np.flipud(self.big[(i // COLS) * h:(i // COLS + 1) * h, (i % COLS) * w:(i % COLS + 1) * w]).copy()
                for i in range(len(datas))]

    def close(self) -> None:
        self.ctx.free()
        self.gl.free()


def bench(rounds: int, seed: int) -> dict[str, Any]:
    from roa_gym.tasks import load_task
    from roa_gym.wrappers.pixels import SharedFrameRenderer, _dm_render_target, pixel_wrapper

    task = load_task(TASK)
    spec = task.spec
    envs = [task.make_env() for _ in range(COPIES)]
    pix = [pixel_wrapper(e) for e in envs]
    targets = [_dm_render_target(p.env) for p in pix]
    physics = [t[0] for t in targets]
    kw = targets[0][1]
    tiles = TiledRenderer(physics[0].model.ptr, pix[0].width, pix[0].height, kw.get("camera_id", 0))
    datas = [p.data.ptr for p in physics]
    run = {"per copy": lambda: [p.render_frame() for p in pix], "tiled": lambda: tiles.tiled(datas)}
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(spec.low), spec.xe - 0.5)
    hi = np.minimum(np.asarray(spec.high), spec.xe + 0.5)
    for e in envs:
        e.reset(options={"state": spec.xe})  # first render: GL contexts, shadow maps
    tiles.scene.flags[:] = pix[0]._dm_camera()._scene.flags  # the task's render flags (its skybox setting)
    shared = SharedFrameRenderer(pix)  # after the first render: it takes the first copy's GL context and camera
    run["one context"] = lambda: [shared.observation(i, d) for i, d in enumerate(datas)]
    run["one context"](), run["tiled"]()
    per_frame = {m: [] for m in METHODS}
    differ = {m: [] for m in METHODS[1:]}
    for r in range(rounds):
        states = rng.uniform(lo, hi, size=(COPIES, spec.n))
        for e, x in zip(envs, states):
            e.reset(options={"state": x})
        frames = {}
        for m in (METHODS if r % 2 == 0 else METHODS[::-1]):
            t = time.perf_counter()
            frames[m] = run[m]()
            per_frame[m].append((time.perf_counter() - t) / COPIES)
        ref = np.stack(frames["per copy"]).astype(np.int16)
        for m in METHODS[1:]:
            differ[m].append(float((np.abs(ref - np.stack(frames[m]).astype(np.int16)) > 0).mean()))
    tiles.close()
    for e in envs:
        e.close()
    med = {m: 1e3 * statistics.median(v) for m, v in per_frame.items()}
    return {"task": TASK, "copies": COPIES, "frame": f"{pix[0].width}x{pix[0].height}", "rounds": rounds,
            "ms_per_frame": med, "ms_per_frame_rounds": {m: [1e3 * t for t in v] for m, v in per_frame.items()},
            "speedup": {m: med["per copy"] / med[m] for m in METHODS[1:]},
            "frac_values_differ": {m: max(v) for m, v in differ.items()}}


def to_markdown(r: dict[str, Any], meta: dict[str, Any]) -> str:
    lines = ["# Batched rendering of a pixel batch: one GL context, one tiled render", "",
             f"Generated by `{meta['command']}` on {meta['created_at']} ({meta['machine']}, {meta['cpus']} CPUs, "
             f"shared; MUJOCO_GL={meta['mujoco_gl']}, GL renderer {meta['gl_renderer']}, mujoco {meta['mujoco']}).", "",
             f"`{r['task']}` ({r['frame']} frames, the task's render settings), {r['copies']} env copies; per round "
             "fresh states, every method renders the same 16 frames, timed alone; methods interleaved, the median "
             f"over {r['rounds']} rounds. **per copy** = the unbatched path (each copy's kept dm_control camera, its "
             "own GL context and render thread); **one context** = the batched pixel stepper's "
             "`SharedFrameRenderer`: every copy's frame through the first copy's GL context and MjrContext, one read "
             "per frame; **tiled** = one GL context of its own, the copies into the viewports of one 4 x 4 buffer, "
             "one read.",
             "", "| method | ms/frame | speed-up against per copy | values differing from per copy (worst round) |",
             "|---|---|---|---|"]
    for m in METHODS:
        sp = "1.00x" if m == "per copy" else f"**{r['speedup'][m]:.2f}x**"
        dif = "-" if m == "per copy" else f"{100 * r['frac_values_differ'][m]:.4f}%"
        lines.append(f"| {m} | {r['ms_per_frame'][m]:.2f} | {sp} | {dif} |")
    same = [m for m in METHODS[1:] if r["frac_values_differ"][m] == 0]
    best = max(same, key=lambda m: r["speedup"][m]) if same else None
    lines += ["", "Pixel-identical to the per-copy path: " + (", ".join(f"{m} ({r['speedup'][m]:.2f}x)" for m in same)
              if same else "neither") + ". " + (
        (f"The best of them saves {100 * (1 - 1 / r['speedup'][best]):.0f}% of a frame." if r["speedup"][best] >= 1.05
         else "No pixel-identical method saves 5% of a frame: a frame costs its rasterisation (4x "
              "multisampling on this renderer, and the shadow map and reflections of a task that draws them), not the "
              "per-copy context or read-back that batching removes.")
        if best else
        "A method whose pixels differ cannot replace the per-copy path: an agent is evaluated on the pixels it was "
        "trained on."), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT), help="output path without extension")
    args = ap.parse_args(argv)
    import mujoco

    from roa_gym.wrappers.pixels import gl_renderer

    r = bench(args.rounds, args.seed)
    meta = machine_meta(command="python evaluations/benchmarks/render_batching.py", mujoco_gl=os.environ.get(
        "MUJOCO_GL"), mujoco=mujoco.__version__, gl_renderer=gl_renderer(), rounds=args.rounds)
    print(write_results(args.out, {"meta": meta, "result": r}, to_markdown(r, meta)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
