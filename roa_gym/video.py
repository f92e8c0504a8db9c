"""Counterexample videos: the failing rollout from x0* beside a rollout from inside the ball.

:func:`counterexample_rollouts` rolls out two starts on the task's real env, through the same black-box engine
as the estimator (:class:`roa_gym.rollout.GymClosedLoop`: same reset-to-state, termination, divergence and
horizon), and keeps a frame per agent step: for pixel tasks the observation the agent acted on (its newest
frame, at the task's render size), for state tasks the task's camera (``env.render()`` in ``rgb_array`` mode).
The two starts are the estimate's counterexample x0* and, by default, x0* pulled towards x_e until it lies at
0.9 r_lo in the estimate's metric (:func:`inside_start`), so the two panels differ by the distance that makes one
fail and the other converge.

:func:`compose_frames` puts the two panels side by side, each with its caption and a border (red: the rollout
fails, green: it converges), and a time line below; :func:`write_video` writes GIF (pillow) or MP4 (ffmpeg, from
imageio-ffmpeg); :func:`contact_sheet` tiles a few composed frames into one PNG. ``roa-gym plot counterexample``
wires them up (``--video`` for the animation).

Needs the ``video`` extra (``pip install 'roa-gym[video]'``: imageio, imageio-ffmpeg, pillow).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.closed_loop import FAIL_LOSS, score
from roa_gym.criteria import make_criterion
from roa_gym.rollout import GymClosedLoop
from roa_gym.specs import norm, parse_norm

#: At most this many frames by default (the frame stride grows with T): keeps a GIF small.
MAX_FRAMES = 150
#: Panel height bounds, pixels.
MIN_SIZE, MAX_SIZE = 84, 240
_RED, _GREEN = (192, 57, 43), (46, 139, 87)


def _need_imageio():
    try:
        import imageio.v3 as iio
    except ModuleNotFoundError:
        raise ModuleNotFoundError("expected imageio for videos, actual value: not installed; pip install "
                                  "'roa-gym[video]' (imageio, imageio-ffmpeg, pillow)") from None
    return iio


@dataclass(frozen=True)
class RolloutFrames:
    """Two rollouts with their frames.

    Attributes:
        x0: (2, n) the starts: the counterexample, the inside start.
        cnorm: (2,) ``||C (x0 - x_e)||_p`` of each start.
        frames: two lists of (H, W, 3) uint8 frames, one per agent step from the reset (``steps[i] + 1`` each).
        states: (2, T + 1, n) the states (a stopped rollout repeats its last state).
        steps: (2,) agent steps taken (T unless the episode terminated or diverged).
        failed, loss, terminated, diverged: (2,) the outcome under the estimate's (T, delta, tail) rule.
        horizon, delta: the estimate's T and delta.
        source: ``"observation"`` (pixel tasks) or ``"render"`` (state tasks).
    """

    x0: np.ndarray
    cnorm: np.ndarray
    frames: tuple[list[np.ndarray], list[np.ndarray]]
    states: np.ndarray
    steps: np.ndarray
    failed: np.ndarray
    loss: np.ndarray
    terminated: np.ndarray
    diverged: np.ndarray
    horizon: int
    delta: float
    source: str


def inside_start(spec: Any, estimate: Any, fraction: float = 0.9) -> np.ndarray:
    """x0* moved along its ray from x_e to ``fraction * r_lo`` in the estimate's metric (x_e if r_lo is 0)."""
    if not 0 <= fraction < 1:
        raise ValueError(f"expected 0 <= fraction < 1 (of r_lo), actual value: {fraction!r}")
    x = np.asarray(estimate.counterexample, dtype=np.float64)
    d = spec.diff(x[None])[0]
    r = float(norm(np.asarray(estimate.C, dtype=np.float64) @ d, parse_norm(estimate.p)))
    if r == 0:
        return np.asarray(spec.xe, dtype=np.float64).copy()
    return np.asarray(spec.xe, dtype=np.float64) + d * (fraction * float(estimate.r_lo) / r)


def _newest_frame(obs: Any, frame_stack: int, channel_order: str) -> np.ndarray:
    """The newest (H, W, 3) frame of a (stacked) pixel observation."""
    a = np.asarray(obs)
    if a.ndim != 3:
        raise ValueError(f"expected a 3-D pixel observation, actual value: shape {a.shape}")
    if channel_order == "chw":
        a = np.moveaxis(a, 0, -1)
    c = a.shape[-1] // max(1, int(frame_stack))
    f = a[..., -c:]
    if c == 1:
        f = np.repeat(f, 3, axis=-1)
    return np.ascontiguousarray(f[..., :3]).astype(np.uint8)


def _recorder_class():
    import gymnasium as gym

    class FrameRecorder(gym.Wrapper):
        """Keeps a frame after every reset and step: the newest observation frame, or ``env.render()``."""

        def __init__(self, env: Any, source: str, frame_stack: int = 1, channel_order: str = "hwc") -> None:
            super().__init__(env)
            self.source = source
            self.frame_stack = frame_stack
            self.channel_order = channel_order
            self.frames: list[np.ndarray] = []

        def _frame(self, obs: Any) -> np.ndarray:
            if self.source == "observation":
                return _newest_frame(obs, self.frame_stack, self.channel_order)
            img = self.env.render()
            if img is None:
                raise ValueError("expected env.render() to return an rgb_array frame, actual value: None; the env "
                                 "has no rgb_array render mode")
            return np.asarray(img, dtype=np.uint8)[..., :3]

        def reset(self, **kwargs: Any):
            obs, info = self.env.reset(**kwargs)
            self.frames = [self._frame(obs)]
            return obs, info

        def step(self, action: Any):
            out = self.env.step(action)
            self.frames.append(self._frame(out[0]))
            return out

    return FrameRecorder


def counterexample_rollouts(task: Any, policy: Any, estimate: Any, *, inside: float = 0.9,
                            render_size: int | None = None, seed: int = 0) -> RolloutFrames:
    """Roll out the estimate's counterexample and an inside start on the task's real env, keeping frames.

    Args:
        task: the :class:`~roa_gym.tasks.Task` the estimate was made on.
        policy: its policy (``act(obs_batch)``), None for an autonomous system.
        estimate: an :class:`~roa_gym.search.ROAEstimate` with a counterexample.
        inside: the inside start's distance from x_e, as a fraction of ``r_lo`` (:func:`inside_start`).
        render_size: state tasks: the camera's width and height (pixel tasks keep the agent's own view).
        seed: reset seed of the first row (the engine's ``seed + row``).
    """
    if estimate.counterexample is None:
        raise ValueError(f"expected an estimate with a counterexample, actual value: none found up to r_max "
                         f"{estimate.r_max:.4g} (r_hi = inf); nothing fails to show")
    spec = task.spec
    pixels = getattr(task, "obs", "state") == "pixels"
    if not pixels and render_size is not None:
        task = replace(task, render={**task.render, "width": int(render_size), "height": int(render_size)})
    Recorder = _recorder_class()
    made: list[Any] = []

    def make_env():
        env = task.make_env() if pixels else task.make_env(render_mode="rgb_array")
        rec = Recorder(env, "observation" if pixels else "render", int(getattr(task, "frame_stack", 1) or 1),
                       task.render.get("channel_order", "hwc"))
        made.append(rec)
        return rec

    x0 = np.stack([np.asarray(estimate.counterexample, dtype=np.float64), inside_start(spec, estimate, inside)])
    C = np.asarray(estimate.C, dtype=np.float64)
    cn = norm(spec.diff(x0) @ C.T, parse_norm(estimate.p), axis=1)
    T = int(estimate.horizon)
    tail = getattr(estimate, "tail_from", None)
    loop = GymClosedLoop(make_env, policy, spec=spec, n_envs=2, seed=seed)
    try:
        ro = loop.rollout(x0, T, tail_from=tail, return_trajectories=True)
    finally:
        frames = ([*made[0].frames], [*made[1].frames]) if len(made) >= 2 else ([], [])
        loop.close()
    loss = ro.tail if tail is not None else spec.loss(ro.final)
    out = score(spec, float(estimate.delta), loss, ro.final, diverged=ro.diverged, terminated=ro.terminated,
                steps=ro.steps, horizon=T)
    return RolloutFrames(x0=x0, cnorm=np.asarray(cn, dtype=np.float64), frames=frames, states=ro.states,
                         steps=np.asarray(ro.steps), failed=np.asarray(out.failed), loss=np.asarray(out.loss),
                         terminated=np.asarray(out.terminated), diverged=np.asarray(out.diverged), horizon=T,
                         delta=float(estimate.delta), source="observation" if pixels else "render")


#: How far beside a saddle counterexample (a fraction of its distance from x_e), along its ray and its stable
#: manifold, the video may start: the nearest of these that fails.
SADDLE_STEPS = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3)


def failing_start(task: Any, policy: Any, est: Any) -> tuple[Any, str]:
    """The estimate whose counterexample the video rolls out, and a note.

    Where x0* is a fixed point the invariant-set search found (a saddle that bounds r_hi), a rollout from it drifts
    off it (it is known to 1e-12, and the map is unstable along one direction), and need not fail within T. The
    video then starts at the nearest failing point beside it, along its ray or its stable manifold
    (:data:`SADDLE_STEPS`), and the note says so (or that none fails at T); elsewhere the estimate is unchanged and
    the note is "".
    """
    if est.counterexample_source != "invariant" or est.config is None:
        return est, ""
    spec = task.spec
    x = np.asarray(est.counterexample, dtype=np.float64)
    d = spec.diff(x)
    cinv = np.linalg.inv(np.asarray(est.C, dtype=np.float64))
    dirs = [d] + [cinv @ np.asarray(v, dtype=np.float64) * np.linalg.norm(d) / max(
        np.linalg.norm(cinv @ np.asarray(v, dtype=np.float64)), 1e-300) for s in est.invariant_sets[:1]
        for v in s.stable_dirs]
    steps = [(f, sign, k) for f in SADDLE_STEPS for k in range(len(dirs)) for sign in (1.0, -1.0)]
    starts = np.stack([x + sign * f * dirs[k] for f, sign, k in steps])
    loop = GymClosedLoop(task, policy, n_envs=min(len(starts), 32))
    try:
        out = loop.simulate(starts, est.horizon, delta=est.delta, criterion=make_criterion(est.config, spec))
    finally:
        loop.close()
    hit = np.flatnonzero(out.failed)
    if hit.size == 0:
        return est, (f"x0* is a saddle fixed point: it bounds r_hi and fails as the exact point, but a rollout from "
                     f"it drifts off it and no start beside it (up to {SADDLE_STEPS[-1]:g} x its distance from x_e, "
                     f"along its ray and its stable manifold) fails at T={est.horizon}; showing x0* itself")
    f, sign, k = steps[int(hit[0])]
    where = ("further out along its ray" if sign > 0 else "further in along its ray") if k == 0 else \
        "along its stable manifold"
    return replace(est, counterexample=tuple(float(v) for v in starts[int(hit[0])])), (
        f"x0* is a saddle fixed point (it bounds r_hi; a rollout from it drifts off it): the video starts beside "
        f"it, {f:g} x its distance {where}, where the rollout fails")


def frame_indices(horizon: int, every: int | None = None) -> list[int]:
    """The agent steps shown: 0, k, 2k, ... <= T, with ``k = every`` or the smallest stride giving at most
    :data:`MAX_FRAMES` frames."""
    if every is None:
        every = max(1, math.ceil((int(horizon) + 1) / MAX_FRAMES))
    if isinstance(every, bool) or int(every) != every or every < 1:
        raise ValueError(f"expected a frame stride >= 1 (an integer), actual value: {every!r}")
    return list(range(0, int(horizon) + 1, int(every)))


def _font(px: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=px)
    except TypeError:  # pragma: no cover  (Pillow < 10.1: the fixed bitmap font)
        return ImageFont.load_default()


def _fit(draw: Any, text: str, font: Any, width: int) -> str:
    """The text, cut with "..." to fit ``width`` pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def _panel(img: np.ndarray, size: int):
    """A frame scaled to ``size`` pixels high (nearest neighbour for upscaling, so pixels stay pixels)."""
    from PIL import Image

    im = Image.fromarray(img)
    if im.height != size:
        w = max(1, round(im.width * size / im.height))
        im = im.resize((w, size), Image.NEAREST if size > im.height else Image.LANCZOS)
    return im


def panel_captions(ro: RolloutFrames, inside: float, p: Any) -> list[tuple[str, str]]:
    """(title, outcome) per panel."""
    pl = "inf" if parse_norm(p) == math.inf else int(parse_norm(p))
    out = []
    titles = (f"x0*: |x0|_{pl} = {ro.cnorm[0]:.3g}", f"{inside:g} r_lo: |x0|_{pl} = {ro.cnorm[1]:.3g}")
    for i, title in enumerate(titles):
        if ro.diverged[i]:
            what = f"FAILS: diverged, step {int(ro.steps[i])}"
        elif ro.failed[i] and ro.terminated[i] and ro.loss[i] >= FAIL_LOSS:  # termination that is failure
            what = f"FAILS: terminated, step {int(ro.steps[i])}"
        elif ro.failed[i]:
            what = f"FAILS: L_T {ro.loss[i]:.3g} > {ro.delta:g}"
        else:
            what = f"converges: L_T {ro.loss[i]:.3g}"
        out.append((title, what))
    return out


def compose_frames(ro: RolloutFrames, *, size: int = 160, every: int | None = None, inside: float = 0.9,
                   p: Any = 2, title: str | None = None, note: str = "") -> list[np.ndarray]:
    """The two panels side by side, per shown step: ``title`` and the captions above, a red (fails) or green
    (converges) border, the step and ``note`` below. Returns (H, W, 3) uint8 frames of equal size (even sides)."""
    from PIL import Image, ImageDraw

    if isinstance(size, bool) or int(size) != size or not MIN_SIZE <= int(size) <= MAX_SIZE:
        raise ValueError(f"expected a panel size in [{MIN_SIZE}, {MAX_SIZE}] pixels, actual value: {size!r}")
    size = int(size)
    idx = frame_indices(ro.horizon, every)
    caps = panel_captions(ro, inside, p)
    fpx = max(9, size // 14)
    font = _font(fpx)
    line = fpx + 3
    top = (3 if title else 2) * line + 2
    bottom = line + 2
    border = 3
    sample = [_panel(ro.frames[i][0], size) for i in range(2)]
    widths = [im.width + 2 * border for im in sample]
    gap = 6
    W = sum(widths) + gap
    H = top + size + 2 * border + bottom
    W, H = W + W % 2, H + H % 2  # even sides (yuv420p video)
    out = []
    for t in idx:
        canvas = Image.new("RGB", (W, H), (255, 255, 255))
        draw = ImageDraw.Draw(canvas)
        y0 = 2
        if title:
            draw.text((4, y0), _fit(draw, title, font, W - 8), fill=(0, 0, 0), font=font)
            y0 += line
        x = 0
        for i in range(2):
            frames = ro.frames[i]
            k = min(t, len(frames) - 1)  # a rollout that stopped holds its last frame
            im = _panel(frames[k], size)
            color = _RED if ro.failed[i] else _GREEN
            draw.text((x + 2, y0), _fit(draw, caps[i][0], font, widths[i] - 4), fill=(0, 0, 0), font=font)
            draw.text((x + 2, y0 + line), _fit(draw, caps[i][1], font, widths[i] - 4), fill=color, font=font)
            draw.rectangle([x, top, x + im.width + 2 * border - 1, top + size + 2 * border - 1], fill=color)
            canvas.paste(im, (x + border, top + border))
            if t > k:
                draw.text((x + border + 3, top + border + 2), "stopped", fill=color, font=font)
            x += widths[i] + gap
        foot = f"step {t}/{ro.horizon}" + (f"    {note}" if note else "")
        draw.text((4, top + size + 2 * border + 2), _fit(draw, foot, font, W - 8), fill=(0, 0, 0), font=font)
        out.append(np.asarray(canvas))
    return out


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 25.0) -> Path:
    """Write frames as a GIF (looping) or an MP4 (H.264), by the file's extension."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"expected a video path ending in .gif or .mp4, actual value: {str(path)!r}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= 100):
        raise ValueError(f"expected 0 < fps <= 100, actual value: {fps!r}")
    iio = _need_imageio()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{ext}")
    arr = np.stack(list(frames))
    if ext == ".gif":
        iio.imwrite(tmp, arr, extension=".gif", duration=round(1000.0 / fps), loop=0)
    else:
        try:
            import imageio_ffmpeg  # noqa: F401
        except ModuleNotFoundError:
            raise ModuleNotFoundError("expected imageio-ffmpeg for MP4, actual value: not installed; pip install "
                                      "'roa-gym[video]', or write a .gif") from None
        import imageio.v2 as iio2

        iio2.mimwrite(tmp, list(arr), format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                      macro_block_size=2, output_params=["-crf", "28"])
    os.replace(tmp, path)
    return path


def contact_sheet(frames: Sequence[np.ndarray], path: str | os.PathLike, n: int = 8, cols: int = 4) -> Path:
    """``n`` composed frames, evenly spaced from the first to the last, tiled ``cols`` per row, as a PNG."""
    from PIL import Image

    frames = list(frames)
    pick = sorted({round(i * (len(frames) - 1) / max(1, n - 1)) for i in range(min(n, len(frames)))})
    h, w = frames[0].shape[:2]
    rows = math.ceil(len(pick) / cols)
    sheet = Image.new("RGB", (min(cols, len(pick)) * w, rows * h), (255, 255, 255))
    for j, k in enumerate(pick):
        sheet.paste(Image.fromarray(frames[k]), ((j % cols) * w, (j // cols) * h))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


__all__ = ["RolloutFrames", "counterexample_rollouts", "failing_start", "inside_start", "frame_indices",
           "compose_frames", "write_video", "contact_sheet", "panel_captions", "MAX_FRAMES"]
