"""State adapters: how to read and write the state of each kind of environment.

An adapter knows, for one *unwrapped* env, three things: how to read the state vector, how to
write one (so that everything derived from it, observations and pixels included, is up to date),
and how to compute the observation at the current state. :func:`adapter_for` picks one:

1. the roa_gym protocol: the env defines ``get_state_vector() -> np.ndarray`` and
   ``set_state_vector(x) -> obs`` (roa_gym's own envs do; any custom env can);
2. dm_control through shimmy (``env.unwrapped._env.physics``): the state is
   ``concat(qpos, qvel)``; after writing, ``physics.forward()`` recomputes the derived quantities,
   and the observation is recomputed with the task's ``get_observation(physics)``, exactly as
   ``dm_control.rl.control.Environment.reset`` and ``shimmy.DmControlCompatibilityV0.reset`` do;
3. gymnasium MuJoCo (any ``MujocoEnv``): ``set_state(qpos, qvel)`` (which runs ``mj_forward``),
   state ``concat(qpos, qvel)``, observation ``_get_obs()``;
4. gymnasium classic control (and any env with a numpy ``state`` attribute): ``env.state``;
   observation ``_get_obs()`` / ``_get_ob()`` where defined, else ``state`` cast to the
   observation dtype (CartPole, MountainCar).

Anything else raises :class:`roa_gym.errors.StateNotSettable` naming what is missing.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from roa_gym.errors import StateNotSettable

_PROTOCOL = ("get_state_vector", "set_state_vector")


class StateAdapter:
    """Read/write the state of one unwrapped env. Subclasses implement the three methods."""

    kind = "base"

    def __init__(self, env: Any) -> None:
        self.env = env

    @property
    def n(self) -> int | None:
        """The state dimension, or None where it is only known after the first reset."""
        return None

    def get(self) -> np.ndarray:
        """The current state, float64 copy."""
        raise NotImplementedError

    def set(self, x: np.ndarray) -> None:
        """Write ``x`` and bring every derived quantity up to date."""
        raise NotImplementedError

    def observation(self) -> Any:
        """The base env's observation at the current state."""
        raise NotImplementedError

    def set_and_observe(self, x: np.ndarray) -> Any:
        """Write ``x`` and return the observation there."""
        self.set(x)
        return self.observation()


class ProtocolAdapter(StateAdapter):
    """Envs implementing ``get_state_vector()`` / ``set_state_vector(x) -> obs``."""

    kind = "roa_gym protocol"

    @property
    def n(self) -> int | None:
        n = getattr(self.env, "state_dim", None)
        return int(n) if n is not None else None

    def get(self) -> np.ndarray:
        return np.array(self.env.get_state_vector(), dtype=np.float64).reshape(-1)

    def set(self, x: np.ndarray) -> None:
        self._obs = self.env.set_state_vector(np.array(x, dtype=np.float64))

    def observation(self) -> Any:
        if hasattr(self.env, "observe"):
            return self.env.observe()
        return self.env.set_state_vector(self.get())

    def set_and_observe(self, x: np.ndarray) -> Any:
        return self.env.set_state_vector(np.array(x, dtype=np.float64))


class _QposQvelAdapter(StateAdapter):
    """MuJoCo-backed envs: the state is ``(qpos, qvel)`` of ``self.sim.model`` / ``self.sim.data``, where ``sim``
    is dm_control's physics or gymnasium's ``MujocoEnv``."""

    sim: Any

    @property
    def n(self) -> int:
        return int(self.sim.model.nq + self.sim.model.nv)

    def get(self) -> np.ndarray:
        return np.concatenate([self.sim.data.qpos, self.sim.data.qvel]).astype(np.float64)


class DmControlAdapter(_QposQvelAdapter):
    """dm_control ``control.Environment`` behind ``shimmy.DmControlCompatibilityV0``."""

    kind = "dm_control (shimmy)"

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.dm_env = env._env
        self.physics = self.sim = self.dm_env.physics

    def set(self, x: np.ndarray) -> None:
        nq = self.sim.model.nq
        d = self.sim.data
        d.qpos[:] = x[:nq]
        d.qvel[:] = x[nq:]
        if self.sim.model.na:
            d.act[:] = 0.0
        self.physics.forward()

    def observation(self) -> Any:
        from dm_control.rl import control
        from shimmy.utils.dm_env import dm_obs2gym_obs

        obs = self.dm_env.task.get_observation(self.physics)
        if getattr(self.dm_env, "_flat_observation", False):
            obs = control.flatten_observation(obs)
        return dm_obs2gym_obs(obs)


class MujocoAdapter(_QposQvelAdapter):
    """gymnasium ``MujocoEnv``: ``set_state(qpos, qvel)``, ``_get_obs()``."""

    kind = "gymnasium MuJoCo"

    @property
    def sim(self) -> Any:
        return self.env

    def set(self, x: np.ndarray) -> None:
        nq = self.env.model.nq
        self.env.set_state(np.array(x[:nq]), np.array(x[nq:]))

    def observation(self) -> Any:
        return self.env._get_obs()


class ClassicControlAdapter(StateAdapter):
    """Envs whose whole state is the numpy attribute ``state`` (gymnasium classic control)."""

    kind = "classic control (env.state)"

    def get(self) -> np.ndarray:
        s = self.env.state
        if s is None:
            raise StateNotSettable(
                f"expected {type(self.env).__name__}.state to be set, actual value: None; call reset() first"
            )
        return np.array(s, dtype=np.float64).reshape(-1)

    def set(self, x: np.ndarray) -> None:
        self.env.state = np.array(x, dtype=np.float64)
        if hasattr(self.env, "last_u"):  # Pendulum-v1 draws its last torque
            self.env.last_u = None
        if hasattr(self.env, "steps_beyond_terminated"):  # CartPole-v1
            self.env.steps_beyond_terminated = None

    def observation(self) -> Any:
        for name in ("_get_obs", "_get_ob"):
            fn = getattr(self.env, name, None)
            if callable(fn):
                return fn()
        dtype = getattr(self.env.observation_space, "dtype", np.float32)
        return np.array(self.env.state, dtype=dtype)


def _is_mujoco_env(env: Any) -> bool:
    mod = sys.modules.get("gymnasium.envs.mujoco.mujoco_env")
    return mod is not None and isinstance(env, mod.MujocoEnv)


def _is_dm_control(env: Any) -> bool:
    inner = getattr(env, "__dict__", {}).get("_env")
    return inner is not None and hasattr(inner, "physics") and hasattr(inner, "task")


def adapter_for(env: Any) -> StateAdapter:
    """The adapter for an env (wrapped or not; it looks at ``env.unwrapped``).

    Raises:
        StateNotSettable: no known way to set this env's state; the message names what is missing.
    """
    base = getattr(env, "unwrapped", env)
    if all(callable(getattr(base, m, None)) for m in _PROTOCOL):
        return ProtocolAdapter(base)
    if _is_dm_control(base):
        inner = base.__dict__["_env"]
        if not hasattr(inner, "_flat_observation"):
            raise StateNotSettable(
                f"expected a dm_control.rl.control.Environment inside {type(base).__name__}, actual value: "
                f"{type(inner).__name__} (composer envs are not supported: their observables cannot be "
                f"recomputed after a state write)"
            )
        return DmControlAdapter(base)
    if _is_mujoco_env(base):
        return MujocoAdapter(base)
    if type(base).__module__.startswith("gymnasium.envs.classic_control"):
        return ClassicControlAdapter(base)  # `state` exists only after the first reset
    state = getattr(base, "state", _MISSING)
    if state is None or isinstance(state, (np.ndarray, tuple, list)):
        return ClassicControlAdapter(base)
    raise StateNotSettable(
        f"cannot set the state of {type(base).__name__}: expected methods get_state_vector() and "
        f"set_state_vector(x) (the roa_gym protocol), a gymnasium MujocoEnv, a dm_control env through shimmy "
        f"(env.unwrapped._env.physics), or a numpy attribute `state` (classic control); actual value: none of "
        f"these found. Implement get_state_vector/set_state_vector on the env"
    )


class _Missing:
    pass


_MISSING = _Missing()
