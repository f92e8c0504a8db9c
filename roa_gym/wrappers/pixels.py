"""Pixel observations and frame stacking.

``PixelObservation`` replaces the observation by the env's RGB render (``render_mode="rgb_array"``),
resized to H x W where the renderer gives another size. For MuJoCo-rendered envs, make the env at
the target size (gymnasium MuJoCo: ``width``/``height``/``camera_id`` kwargs; dm_control through
shimmy: ``render_kwargs={"width":..., "height":..., "camera_id":...}``); the shadow map size is
``model.vis.quality.shadowsize`` and must be set before the first render, which
:func:`set_shadowsize` does (256 instead of the default 2048 renders 84 x 84 frames about twice as
fast; see evaluations/ for the measurement). For dm_control envs two more savings render the same bits:
one ``Camera`` kept per env (``physics.render`` builds one, and its scene, per frame) and the offscreen
buffer shrunk to the frame size (:func:`fit_offscreen_buffer`); together about 13-15 -> 9-11 ms an 84 x 84
cartpole frame here.

``FrameStack`` keeps the last N observations. Padding at reset is part of what an agent was trained
with: ``"reset"`` repeats the first observation (gymnasium ``FrameStackObservation``), ``"zero"``
pads with zeros (SB3 ``VecFrameStack``). Every reset, a reset to a state included, refills the stack.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from roa_gym.clock import rendering
from roa_gym.wrappers.reset_to_state import _fold_state

CHANNEL_ORDERS = ("hwc", "chw")
PADDINGS = ("reset", "zero")
LAYOUTS = ("channels", "stack")


def find_mujoco_model(env: gym.Env) -> Any | None:
    """The ``mujoco.MjModel`` that renders ``env``, or None (gymnasium MuJoCo, dm_control, roa_gym envs)."""
    base = env.unwrapped
    inner = base.__dict__.get("_env")
    if inner is not None and hasattr(inner, "physics"):
        return inner.physics.model.ptr if hasattr(inner.physics.model, "ptr") else inner.physics.model
    model = getattr(base, "model", None)
    if model is not None and hasattr(model, "vis"):
        return model
    return None


def pixel_wrapper(env: gym.Env) -> PixelObservation | None:
    """The outermost :class:`PixelObservation` in ``env``'s wrapper chain, or None (an env that renders its
    observation itself, or a state env)."""
    e = env
    while not isinstance(e, PixelObservation):
        if not hasattr(e, "env"):
            return None
        e = e.env
    return e


def set_shadowsize(env: gym.Env, shadowsize: int | None) -> bool:
    """Set ``model.vis.quality.shadowsize`` of a MuJoCo-rendered env; True where it applied.

    Must run before the first render (the shadow map is allocated with the render context).
    """
    return _set_quality(env, "shadowsize", shadowsize)


def set_offsamples(env: gym.Env, offsamples: int | None) -> bool:
    """Set ``model.vis.quality.offsamples`` (the offscreen buffer's multisamples, 4 in MuJoCo's default) of a
    MuJoCo-rendered env; True where it applied. 0 turns off anti-aliasing: on a software rasteriser (llvmpipe) an
    84 x 84 frame at shadowsize 256 then costs about 1.5x less (``evaluations/results/render_cost.md``), and the frames
    are not the same, so train and evaluate an agent with the same setting. Must run before the first render."""
    return _set_quality(env, "offsamples", offsamples)


def set_reflection(env: gym.Env, reflection: bool | None) -> bool:
    """``reflection=False``: no planar reflections in a MuJoCo-rendered env's frames (every material's
    ``mat_reflectance`` set to 0, so ``mjr_render`` skips the mirrored pass: the same bits as the scene's
    ``mjRND_REFLECTION`` flag off, which the test compares); True where it applied. None or True leaves the model's.
    The frames differ wherever a reflection is in view, so train and evaluate an agent with the same setting."""
    if reflection is None or reflection:
        return False
    model = find_mujoco_model(env)
    if model is None:
        return False
    model.mat_reflectance[:] = 0.0
    return True


def _set_quality(env: gym.Env, field: str, value: int | None) -> bool:
    """``model.vis.quality.<field> = value`` where the env renders through a MuJoCo model and value is not None."""
    if value is None:
        return False
    if int(value) < 0:
        raise ValueError(f"expected {field} >= 0, actual value: {value!r}")
    model = find_mujoco_model(env)
    if model is None:
        return False
    setattr(model.vis.quality, field, int(value))
    return True


def _dm_render_target(env: gym.Env) -> tuple[Any, dict] | None:
    """``(physics, render_kwargs)`` of a dm_control env behind shimmy in ``rgb_array`` mode, else None."""
    base = env.unwrapped
    physics = getattr(base.__dict__.get("_env"), "physics", None)
    kwargs = base.__dict__.get("render_kwargs")
    if physics is None or getattr(base, "render_mode", None) != "rgb_array" or not isinstance(kwargs, dict):
        return None
    return physics, kwargs


def fit_offscreen_buffer(env: gym.Env) -> bool:
    """Shrink a dm_control env's offscreen framebuffer (``model.vis.global_.offwidth/offheight``, 640 x 480 in
    dm_control's suite) to its render size; True where it applied.

    An 84 x 84 frame rendered in the 640 x 480 multisampled buffer cost about 15% more than in an 84 x 84 one
    (measured on llvmpipe, median of 4 runs of 300 frames each). The pixels are the same bits (the viewport is
    the same 84 x 84 corner; the test compares them). Applies before the GL context exists (the buffer is
    allocated with it) and only ever shrinks; a later ``physics.render`` larger than the render size then needs
    a new env.
    """
    target = _dm_render_target(env)
    if target is None or target[0].__dict__.get("_contexts") is not None:
        return False
    physics, kwargs = target
    g = physics.model.vis.global_
    w, h = int(kwargs.get("width", 320)), int(kwargs.get("height", 240))
    if w > g.offwidth or h > g.offheight:
        return False  # dm_control's Camera names the fix for a render larger than the buffer
    g.offwidth, g.offheight = w, h
    return True


def keeps_camera(env: gym.Env) -> bool:
    """Whether :class:`PixelObservation` renders ``env`` through a kept dm_control ``Camera`` (a dm_control env
    behind shimmy in ``rgb_array`` mode whose render kwargs are width, height and camera_id alone)."""
    target = _dm_render_target(env)
    return target is not None and not set(target[1]) - {"width", "height", "camera_id"}


class _StateKwarg:
    """Mixin: ``reset(state=x0)`` works on the outer wrappers too."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None, state: Any = None):
        return self._reset(seed=seed, options=_fold_state(options, state))


class PixelObservation(_StateKwarg, gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Observation = the env's RGB render, H x W x 3 (``"hwc"``) or 3 x H x W (``"chw"``), uint8.

    Args:
        env: an env made with ``render_mode="rgb_array"``.
        width, height: frame size; a render of another size is resized (cv2, area interpolation).
        channel_order: ``"hwc"`` or ``"chw"``.
        shadowsize: optional MuJoCo shadow map size (see :func:`set_shadowsize`).
        offsamples: optional MuJoCo offscreen multisamples (see :func:`set_offsamples`).
        skybox: False draws no skybox (the background is then the clear colour, black): a dm_control env behind
            shimmy only (the kept camera's scene flag). None or True: the model's.
        reflection: False draws no planar reflections (see :func:`set_reflection`). None or True: the model's.

    Raises:
        ValueError: wrong render mode, size or channel order; ``skybox=False`` on an env that does not render
            through a kept dm_control camera.
    """

    def __init__(self, env: gym.Env, width: int = 84, height: int = 84, channel_order: str = "hwc",
                 shadowsize: int | None = None, offsamples: int | None = None, skybox: bool | None = None,
                 reflection: bool | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, width=width, height=height, channel_order=channel_order,
                                                 shadowsize=shadowsize, offsamples=offsamples, skybox=skybox,
                                                 reflection=reflection)
        gym.ObservationWrapper.__init__(self, env)
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"expected an env made with render_mode='rgb_array', actual value: {env.render_mode!r}; "
                f"use gym.make(env_id, render_mode='rgb_array')"
            )
        if channel_order not in CHANNEL_ORDERS:
            raise ValueError(f"expected channel_order in {CHANNEL_ORDERS}, actual value: {channel_order!r}")
        for name, v in (("width", width), ("height", height)):
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"expected a positive integer {name}, actual value: {v!r}")
        self.width, self.height, self.channel_order = int(width), int(height), channel_order
        set_shadowsize(env, shadowsize)
        set_offsamples(env, offsamples)
        set_reflection(env, reflection)
        self._no_skybox = skybox is not None and not skybox
        if self._no_skybox and not keeps_camera(env):
            raise ValueError("expected skybox=False only on a dm_control env behind shimmy rendered with width, height "
                             "and camera_id alone (its kept camera's scene turns the skybox off), actual env: "
                             f"{env.unwrapped!r}; leave skybox unset")
        fit_offscreen_buffer(env)
        shape = (self.height, self.width, 3) if channel_order == "hwc" else (3, self.height, self.width)
        self.observation_space = spaces.Box(0, 255, shape=shape, dtype=np.uint8)

    def _reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs), info

    def render_frame(self) -> np.ndarray:
        """The current frame, H x W x 3 uint8 (before channel reordering)."""
        return self.finish_frame(self._render())

    def _render(self) -> np.ndarray:
        """The env's render as it comes (the kept dm_control camera's, else ``env.render()``), timed as rendering."""
        with rendering():
            camera = self._dm_camera()
            return np.asarray(self.env.render()) if camera is None else camera.render().copy()

    def to_observation(self, frame: np.ndarray) -> np.ndarray:
        """A render of the env (H' x W' x 3+) as this wrapper's observation: :meth:`finish_frame`, then the channel
        order. What :meth:`observation` does with the frame it renders (a batched renderer gives it its own)."""
        frame = self.finish_frame(frame)
        if self.channel_order == "chw":
            frame = np.ascontiguousarray(frame.transpose(2, 0, 1))
        return frame

    def finish_frame(self, frame: np.ndarray) -> np.ndarray:
        """A render as the H x W x 3 uint8 frame: RGB checked and kept, resized where the render has another size."""
        if frame.ndim != 3 or frame.shape[2] < 3:
            raise ValueError(f"expected an RGB render of shape (H, W, 3), actual shape: {frame.shape}")
        frame = frame[:, :, :3]
        if frame.shape[:2] != (self.height, self.width):
            import cv2

            frame = cv2.resize(frame, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _dm_camera(self) -> Any | None:
        """A dm_control ``Camera`` kept across frames, for a dm_control env behind shimmy; else None.

        ``physics.render`` (what shimmy's ``render`` calls) builds a ``Camera``, and with it an ``MjvScene``
        of ``max_geom`` geoms, for every frame and frees it after: about a third of an 84 x 84 frame's cost.
        The kept camera renders the same pixels (``mjv_updateScene`` rebuilds the scene from the physics
        each frame; the test compares frames bit for bit). It is rebuilt when the physics or its model
        changes (a dm_control task that reloads its model).
        """
        if not keeps_camera(self.env):
            return None
        physics, kwargs = _dm_render_target(self.env)
        key = (physics, physics.model.ptr)
        cached = self.__dict__.get("_camera")
        if cached is not None and cached[0][0] is key[0] and cached[0][1] is key[1]:
            return cached[1]
        from dm_control.mujoco.engine import Camera

        camera = Camera(physics=physics, height=kwargs.get("height", 240), width=kwargs.get("width", 320),
                        camera_id=kwargs.get("camera_id", -1))
        if self.__dict__.get("_no_skybox"):
            import mujoco

            camera._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0  # noqa: SLF001
        if cached is not None:
            cached[1]._scene.free()  # noqa: SLF001  (what physics.render does with its per-frame camera)
        self._camera = (key, camera)
        return camera

    def close(self) -> None:
        cached = self.__dict__.pop("_camera", None)
        if cached is not None:
            cached[1]._scene.free()  # noqa: SLF001
        super().close()

    def observation(self, observation: Any) -> np.ndarray:
        return self.to_observation(self._render())


class SharedFrameRenderer:
    """Renders the frames of several dm_control env copies of one model through the first copy's GL context and
    ``MjrContext``, as each copy's :class:`PixelObservation` renders them through its kept camera: the same bits (the
    batched pixel stepper's test compares them), without switching among a GL context per copy (about 1.1-1.2x less
    an 84 x 84 frame on llvmpipe, ``evaluations/results/render_batching.md``). The scene is its own, with the kept
    camera's render flags (the task's skybox setting); the draw calls are the camera's (``mjv_updateScene``, then
    ``mjr_render`` and ``mjr_readPixels`` on dm_control's GL thread).

    Args:
        pixels: the copies' pixel wrappers (each over a dm_control env behind shimmy, rendered through its kept camera
            with a fixed camera id >= 0).

    Raises:
        ValueError: a wrapper that does not render a fixed camera through a kept camera.
    """

    def __init__(self, pixels: list[PixelObservation]) -> None:
        import mujoco

        first = pixels[0]
        camera = first._dm_camera()  # noqa: SLF001
        target = _dm_render_target(first.env)
        cam_id = (target[1] if target else {}).get("camera_id", -1)
        if camera is None or isinstance(cam_id, str) or int(cam_id) < 0:
            raise ValueError("expected pixel wrappers that render a fixed camera (camera_id >= 0) of a dm_control env "
                             f"through a kept camera, actual camera_id: {cam_id!r}; render each copy itself")
        self.mj, self.pixels, self.physics = mujoco, list(pixels), target[0]
        self.model = self.physics.model.ptr
        h, w = camera.height, camera.width
        self.scene = mujoco.MjvScene(self.model, maxgeom=int(camera.scene.maxgeom))
        self.scene.flags[:] = camera.scene.flags  # the task's skybox and other render flags
        self.opt, self.pert, self.cam = mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjvCamera()
        self.cam.type, self.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, int(cam_id)
        self.rect = mujoco.MjrRect(0, 0, int(w), int(h))
        self.buf = np.empty((int(h), int(w), 3), np.uint8)

    def _draw(self) -> None:
        ctx = self.physics.contexts.mujoco.ptr
        self.mj.mjr_render(self.rect, self.scene, ctx)
        self.mj.mjr_readPixels(self.buf, None, self.rect, ctx)

    def observation(self, i: int, data: Any) -> np.ndarray:
        """Copy ``i``'s observation from its ``MjData`` (its pixel wrapper's :meth:`~PixelObservation.to_observation`
        of the frame)."""
        mj = self.mj
        with rendering():
            mj.mjv_updateScene(self.model, data, self.opt, self.pert, self.cam, mj.mjtCatBit.mjCAT_ALL, self.scene)
            gl = self.physics.contexts.gl
            with gl.make_current() as ctx:
                ctx.call(self._draw)
            frame = gl.to_pixels(self.buf).copy()
        return self.pixels[i].to_observation(frame)


class FrameStack(_StateKwarg, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Stack the last ``n`` observations, refilled on every reset.

    Layout ``"channels"`` (default) concatenates along the channel axis, oldest first: the last axis
    for H x W x C frames and 1-D vectors, the first for C x H x W frames. This is SB3
    ``VecFrameStack``'s layout, the one CNN policies take. Layout ``"stack"`` adds a new leading
    axis of length n (gymnasium ``FrameStackObservation``).

    Args:
        env: the env (a Box observation space).
        n: number of frames (1 = no stacking, the observation is unchanged in shape).
        padding: ``"reset"`` (repeat the reset observation) or ``"zero"`` (zeros).
        layout: ``"channels"`` or ``"stack"``.
        channel_order: ``"hwc"`` | ``"chw"`` for 3-D observations (default: read from an inner
            PixelObservation, else ``"hwc"``).
    """

    def __init__(self, env: gym.Env, n: int, padding: str = "reset", layout: str = "channels",
                 channel_order: str | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, n=n, padding=padding, layout=layout,
                                                 channel_order=channel_order)
        gym.Wrapper.__init__(self, env)
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"expected frame stack n >= 1, actual value: {n!r}")
        if padding not in PADDINGS:
            raise ValueError(f"expected padding in {PADDINGS}, actual value: {padding!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"expected layout in {LAYOUTS}, actual value: {layout!r}")
        space = env.observation_space
        if not isinstance(space, spaces.Box):
            raise ValueError(f"expected a Box observation space to stack, actual value: {space!r}")
        if channel_order is None:
            try:
                channel_order = env.get_wrapper_attr("channel_order")
            except AttributeError:
                channel_order = "hwc"
        if channel_order not in CHANNEL_ORDERS:
            raise ValueError(f"expected channel_order in {CHANNEL_ORDERS}, actual value: {channel_order!r}")
        self.n, self.padding, self.layout = int(n), padding, layout
        if layout == "stack":
            self.axis = 0
        elif len(space.shape) == 3 and channel_order == "chw":
            self.axis = 0
        else:
            self.axis = len(space.shape) - 1
        self.observation_space = self._stack_space(space)
        self._frames: deque = deque(maxlen=self.n)
        self._pad = np.zeros(space.shape, dtype=space.dtype)

    def _stack_space(self, space: spaces.Box) -> spaces.Box:
        lows = [space.low] * self.n
        highs = [space.high] * self.n
        if self.padding == "zero":
            lows[0] = np.minimum(space.low, 0)
            highs[0] = np.maximum(space.high, 0)
            lows = [lows[0]] * (self.n - 1) + [space.low]
            highs = [highs[0]] * (self.n - 1) + [space.high]
        return spaces.Box(low=self._join(lows), high=self._join(highs), dtype=space.dtype)

    def _join(self, frames: list[np.ndarray]) -> np.ndarray:
        if self.layout == "stack":
            return np.stack(frames, axis=0)
        return np.concatenate(frames, axis=self.axis)

    def _obs(self) -> np.ndarray:
        return self._join(list(self._frames))

    def _reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        obs = np.asarray(obs)
        fill = obs if self.padding == "reset" else self._pad
        self._frames.clear()
        for _ in range(self.n - 1):
            self._frames.append(fill)
        self._frames.append(obs)
        return self._obs(), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.push(obs), reward, terminated, truncated, info

    def push(self, obs: Any) -> np.ndarray:
        """Append the inner env's next observation and return the stack: what :meth:`step` does with it (a batched
        stepper that steps the inner env itself calls it)."""
        self._frames.append(np.asarray(obs))
        return self._obs()

    def frames(self) -> list[np.ndarray]:
        """The stacked observations, oldest first (copies)."""
        return [np.array(f) for f in self._frames]


def observation_memory(env: gym.Env) -> str | None:
    """What ``env``'s observation remembers beyond the current state, from its wrapper chain.

    None: no frame stack (the observation is a function of the state alone). ``"repeat"``: a stack that a reset
    fills with its first observation (:class:`FrameStack` ``"reset"``, gymnasium ``FrameStackObservation``
    ``"reset"``): a state that maps to itself sees the same stack every step, so a fixed point of the
    reset-then-step map is a fixed point of the closed loop, but an orbit of period 2 or more is not (its stack
    holds the other orbit points). ``"history"``: any other stack (zero or custom padding): not even a fixed point
    carries over. The invariant-set search reads it (``roa_gym.search``).
    """
    kinds = []
    e = env
    while e is not None:
        if isinstance(e, FrameStack) and e.n > 1:
            kinds.append("repeat" if e.padding == "reset" else "history")
        elif isinstance(e, gym.wrappers.FrameStackObservation) and e.stack_size > 1:
            pad = getattr(e, "padding_type", "reset")
            kinds.append("repeat" if isinstance(pad, str) and pad == "reset" else "history")
        e = getattr(e, "env", None)
    return "history" if "history" in kinds else ("repeat" if kinds else None)


class FlattenDictObservation(_StateKwarg, gym.wrappers.FlattenObservation):
    """gymnasium's ``FlattenObservation`` (a Dict observation as one vector) that also takes
    ``reset(state=x0)``. dm_control's observations are dicts; flattened, MLP policies take them."""

    def _reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs), info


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
