"""Torch closed loops for autodiff: batched, differentiable, float64 by default.

Each factory returns a :class:`roa_gym.closed_loop.TorchClosedLoop` (``.spec`` set), and the
plant step functions are also exposed for tests and for the gymnasium envs of ``roa_gym.envs``.
"""

from roa_gym.systems.cartpole import cartpole_v1_loop, cartpole_v1_step
from roa_gym.systems.cubic import CubicSystem, cubic_spec, random_pd_matrix
from roa_gym.systems.linear import linear_loop
from roa_gym.systems.pendulum import (
    YIN_LMI_P,
    YIN_PARAMS,
    pendulum_v1_loop,
    pendulum_v1_step,
    yin_controller,
    yin_pendulum_loop,
    yin_plant_step,
    yin_weights,
)

__all__ = [
    "CubicSystem", "cubic_spec", "random_pd_matrix", "linear_loop",
    "YIN_PARAMS", "YIN_LMI_P", "yin_weights", "yin_controller", "yin_plant_step", "yin_pendulum_loop",
    "pendulum_v1_step", "pendulum_v1_loop", "cartpole_v1_step", "cartpole_v1_loop",
]
