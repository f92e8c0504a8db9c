"""Built-in state specs, registered on first use of :func:`roa_gym.specs.get_spec`.

Keys are gymnasium env ids. Each spec states the coordinates in the order ``get_state()``
returns them, the equilibrium, periodic (angle) coordinates, the admissible box, the default
scaling C = diag(scale), the default (T, delta) and whether termination is failure.
"""

from __future__ import annotations

import math

from roa_gym.specs import StateSpec, register_spec

PI = math.pi

# gymnasium classic control --------------------------------------------------------------------
register_spec("Pendulum-v1", StateSpec(
    names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=(1 / PI, 1 / 8.0),
    horizon=200, delta=1e-2, slice_axes=(0, 1),
    description="Pendulum-v1 upright (theta=0). C scales the box [-pi,pi]x[-8,8] to the unit square, "
                "so r_max = 1 for every norm: radius is a fraction of the admissible box.",
))

_CP_THETA = 12 * 2 * PI / 360
register_spec("CartPole-v1", StateSpec(
    names=("x", "x_dot", "theta", "theta_dot"), equilibrium=(0.0, 0.0, 0.0, 0.0), periodic=(),
    low=(-2.4, -2.0, -_CP_THETA, -2.0), high=(2.4, 2.0, _CP_THETA, 2.0),
    scale=(1 / 2.4, 1 / 2.0, 1 / _CP_THETA, 1 / 2.0),
    horizon=200, delta=0.25, termination_is_failure=True, slice_axes=(2, 3),
    description="CartPole-v1 upright; termination (|x|>2.4 or |theta|>12 deg) before T is failure. "
                "Discrete bang-bang agents never settle exactly, hence the loose delta.",
))

# roa_gym's own envs ---------------------------------------------------------------------------
register_spec("roa_gym/YinPendulum-v0", StateSpec(
    names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=None,
    horizon=500, delta=0.1, slice_axes=(0, 1),
    description="Yin et al. (2021) pendulum, theta=0 upright; C = I as in Havens et al. (2022).",
))
