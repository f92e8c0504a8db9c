"""roa_gym's own gymnasium envs, registered on import of ``roa_gym.envs``.

=============================== ============================================ ==============
id                              what                                         max steps
=============================== ============================================ ==============
``roa_gym/YinPendulum-v0``      Yin et al. (2021) pendulum, state obs        500
``roa_gym/YinPendulumPixels-v0`` the same, 84 x 84 RGB obs rendered by MuJoCo 500
``roa_gym/Cubic-v0``            cubic system, ``n`` and ``m_seed`` kwargs    100
=============================== ============================================ ==============

``gym.make("roa_gym.envs:roa_gym/Cubic-v0", n=10)`` also works without importing this first.
All three implement the roa_gym state protocol (``get_state_vector`` / ``set_state_vector``), so
:class:`roa_gym.wrappers.ResetToState` sets them exactly.
"""

from __future__ import annotations

import gymnasium as gym

from roa_gym.envs.cubic import CubicEnv
from roa_gym.envs.yin_pendulum import YinPendulumEnv, YinPendulumPixelsEnv

ENV_IDS = ("roa_gym/YinPendulum-v0", "roa_gym/YinPendulumPixels-v0", "roa_gym/Cubic-v0")


def register_envs() -> None:
    """Register the envs with gymnasium (idempotent)."""
    table = {
        "roa_gym/YinPendulum-v0": ("roa_gym.envs.yin_pendulum:YinPendulumEnv", 500),
        "roa_gym/YinPendulumPixels-v0": ("roa_gym.envs.yin_pendulum:YinPendulumPixelsEnv", 500),
        "roa_gym/Cubic-v0": ("roa_gym.envs.cubic:CubicEnv", 100),
    }
    for env_id, (entry, steps) in table.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=steps)


register_envs()

__all__ = ["CubicEnv", "YinPendulumEnv", "YinPendulumPixelsEnv", "ENV_IDS", "register_envs"]
