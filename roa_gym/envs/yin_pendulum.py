"""The Yin et al. (2021) pendulum as gymnasium envs: state observations and MuJoCo-rendered pixels.

Dynamics (both envs): :func:`roa_gym.systems.pendulum.yin_plant_step`, explicit Euler with
dt = 0.02, theta = 0 upright, torque saturated at +/- 0.7::

    theta'     = theta + dt * theta_dot
    theta_dot' = theta_dot + dt * (g/l sin(theta) - mu/(m l^2) theta_dot + sat(u)/(m l^2))

so a rollout of the env is, step for step, the numpy twin of roa_gym's torch closed loop
(``roa_gym.systems.yin_pendulum_loop``) and ROA radii on the state task, the pixel task and the
autodiff model refer to one and the same map.

Pixels: ``assets/yin_pendulum.xml`` describes the same pendulum (point mass 0.15 kg at 0.5 m).
MuJoCo only *renders* it: each frame writes ``qpos = theta`` and calls ``mj_forward`` (kinematics),
never ``mj_step``. Integrating that MJCF in MuJoCo instead would give a different map:
MuJoCo's default integrator is semi-implicit Euler (velocity first, then
``theta' = theta + dt * theta_dot'``), which differs from explicit Euler by O(dt^2) per step,
the viscous friction mu would have to be a joint ``damping`` (integrated implicitly under
``implicitfast``), and the saturation would be an actuator ``ctrlrange``. Those closed loops are
close but not identical, so the renderer is kept out of the dynamics.

Action: ``Box(-0.7, 0.7, (1,), float64)``, the torque u; values outside are saturated, as in
the model. Reward: ``-(wrap(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)``. No termination; gymnasium's
TimeLimit truncates at 500 steps (10 s, the spec's horizon). Default reset: theta and theta_dot
uniform in [-1, 1] (``reset_low`` / ``reset_high`` to change it); ``options={"state": x0}``
through :class:`roa_gym.wrappers.ResetToState`, or ``set_state_vector`` directly.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from roa_gym.clock import rendering
from roa_gym.specs import StateSpec, get_spec, wrap_angle
from roa_gym.systems.pendulum import YIN_PARAMS, yin_plant_step

ASSET = "yin_pendulum.xml"


def load_model(shadowsize: int | None = None, offsamples: int | None = None):
    """The MuJoCo model of the pendulum (rendering only), with its shadow map size and offscreen multisamples where
    given."""
    import mujoco

    path = resources.files("roa_gym.envs") / "assets" / ASSET
    with resources.as_file(path) as p:
        model = mujoco.MjModel.from_xml_path(str(p))
    if shadowsize is not None:
        model.vis.quality.shadowsize = int(shadowsize)
    if offsamples is not None:
        model.vis.quality.offsamples = int(offsamples)
    return model


class YinPendulumEnv(gym.Env):
    """The Yin pendulum with state observations ``(theta, theta_dot)`` (float64, theta not wrapped:
    the Yin controller takes the raw state).

    Args:
        render_mode: None or ``"rgb_array"`` (MuJoCo, see module docstring).
        width, height, camera_id: render settings.
        shadowsize: MuJoCo shadow map size (None: the MJCF's 2048).
        offsamples: MuJoCo offscreen multisamples (None: MuJoCo's 4; see
            :func:`roa_gym.wrappers.set_offsamples`).
        reset_low, reset_high: box of the default reset distribution.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    state_dim = 2

    def __init__(self, render_mode: str | None = None, width: int = 84, height: int = 84, camera_id: int = 0,
                 shadowsize: int | None = None, reset_low: Any = (-1.0, -1.0), reset_high: Any = (1.0, 1.0),
                 offsamples: int | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"expected render_mode in {self.metadata['render_modes']} or None, "
                             f"actual value: {render_mode!r}")
        self.render_mode = render_mode
        self.width, self.height, self.camera_id = int(width), int(height), int(camera_id)
        self.shadowsize = shadowsize
        self.offsamples = offsamples
        self.params = dict(YIN_PARAMS)
        u = self.params["u_max"]
        self.action_space = spaces.Box(-u, u, shape=(1,), dtype=np.float64)
        self.observation_space = self._make_observation_space()
        self.reset_low = np.asarray(reset_low, dtype=np.float64).reshape(2)
        self.reset_high = np.asarray(reset_high, dtype=np.float64).reshape(2)
        self._x = np.zeros(2)
        self._model = self._data = self._renderer = None

    def _make_observation_space(self) -> spaces.Space:
        return spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)

    @property
    def state_spec(self) -> StateSpec:
        """The built-in spec of ``roa_gym/YinPendulum-v0``."""
        return get_spec("roa_gym/YinPendulum-v0")

    # ---- roa_gym state protocol -------------------------------------------------------------
    def get_state_vector(self) -> np.ndarray:
        """The state (theta, theta_dot)."""
        return self._x.copy()

    def set_state_vector(self, x: np.ndarray) -> Any:
        """Put the pendulum in state x; returns the observation there."""
        self._x = np.array(x, dtype=np.float64).reshape(2)
        return self.observe()

    def observe(self) -> Any:
        """The observation at the current state."""
        return self._x.copy()

    # ---- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._x = self.np_random.uniform(self.reset_low, self.reset_high)
        return self.observe(), {}

    def step(self, action):
        u = np.asarray(action, dtype=np.float64).reshape(1)
        th, thd = self._x
        us = float(np.clip(u[0], -self.params["u_max"], self.params["u_max"]))
        cost = float(wrap_angle(np.asarray(th))) ** 2 + 0.1 * thd**2 + 0.001 * us**2
        self._x = np.asarray(yin_plant_step(self._x[None], u[None])[0], dtype=np.float64)
        return self.observe(), -cost, False, False, {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.render_frame()

    def render_frame(self) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of the current state: write qpos, ``mj_forward``, render."""
        import mujoco

        if self._renderer is None:
            self._model = load_model(self.shadowsize, self.offsamples)
            self._data = mujoco.MjData(self._model)
            self._renderer = mujoco.Renderer(self._model, height=self.height, width=self.width)
        self._data.qpos[0] = self._x[0]
        self._data.qvel[0] = self._x[1]
        mujoco.mj_forward(self._model, self._data)

        with rendering():
            self._renderer.update_scene(self._data, camera=self.camera_id)
            return self._renderer.render().copy()

    @property
    def model(self):
        """The MuJoCo model (loaded on first use; rendering only)."""
        if self._model is None:
            self._model = load_model(self.shadowsize, self.offsamples)
        return self._model

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class YinPendulumPixelsEnv(YinPendulumEnv):
    """The Yin pendulum observed through MuJoCo-rendered pixels (H x W x 3 or 3 x H x W, uint8).

    Dynamics, action and reward as :class:`YinPendulumEnv`. ``render()`` returns the same frame.
    ``pixel_observation = True`` tells :meth:`roa_gym.tasks.Task.make_env` not to add a
    :class:`roa_gym.wrappers.PixelObservation` on top.

    Args:
        channel_order: ``"hwc"`` or ``"chw"``.
        (others as :class:`YinPendulumEnv`; ``render_mode`` is always ``"rgb_array"``.)
    """

    pixel_observation = True

    def __init__(self, render_mode: str | None = "rgb_array", width: int = 84, height: int = 84,
                 camera_id: int = 0, shadowsize: int | None = None, channel_order: str = "hwc",
                 reset_low: Any = (-1.0, -1.0), reset_high: Any = (1.0, 1.0), offsamples: int | None = None) -> None:
        if channel_order not in ("hwc", "chw"):
            raise ValueError(f"expected channel_order in ('hwc', 'chw'), actual value: {channel_order!r}")
        self.channel_order = channel_order
        super().__init__("rgb_array", width, height, camera_id, shadowsize, reset_low, reset_high, offsamples)

    def _make_observation_space(self) -> spaces.Space:
        hw = (self.height, self.width)
        shape = (*hw, 3) if self.channel_order == "hwc" else (3, *hw)
        return spaces.Box(0, 255, shape=shape, dtype=np.uint8)

    @property
    def state_spec(self) -> StateSpec:
        return get_spec("roa_gym/YinPendulumPixels-v0")

    def observe(self) -> np.ndarray:
        frame = self.render_frame()
        if self.channel_order == "chw":
            frame = np.ascontiguousarray(frame.transpose(2, 0, 1))
        return frame

    def render(self) -> np.ndarray:
        return self.render_frame()
