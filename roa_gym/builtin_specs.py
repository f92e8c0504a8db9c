"""Built-in state specs, as data: :data:`SPECS` maps a gymnasium env id to the keyword arguments of its
:class:`~roa_gym.specs.StateSpec`, which :mod:`roa_gym.specs` registers on first use of
:func:`~roa_gym.specs.get_spec` (this module imports nothing of roa_gym, so the dependency runs one way).

Keys are gymnasium env ids. Each spec states the coordinates in the order ``get_state()``
returns them with their physical units (SI, as the env reports them; "" = unitless), the equilibrium,
periodic (angle) coordinates, the admissible box, the default
scaling C = diag(scale), the default (T, delta) and whether termination is failure.
"""

from __future__ import annotations

import math

PI = math.pi

#: env id -> StateSpec keyword arguments.
SPECS: dict[str, dict] = {}

# gymnasium classic control --------------------------------------------------------------------
SPECS["Pendulum-v1"] = dict(
    names=("theta", "theta_dot"), units=("rad", "rad/s"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=(1 / PI, 1 / 8.0),
    horizon=200, delta=1e-2, slice_axes=(0, 1),
    description="Pendulum-v1 upright (theta=0). C scales the box [-pi,pi]x[-8,8] to the unit square, "
                "so r_max = 1 for every norm: radius is a fraction of the admissible box.",
)

_CP_THETA = 12 * 2 * PI / 360
SPECS["CartPole-v1"] = dict(
    names=("x", "x_dot", "theta", "theta_dot"), units=("m", "m/s", "rad", "rad/s"),
    equilibrium=(0.0, 0.0, 0.0, 0.0), periodic=(),
    low=(-2.4, -2.0, -_CP_THETA, -2.0), high=(2.4, 2.0, _CP_THETA, 2.0),
    scale=(1 / 2.4, 1 / 2.0, 1 / _CP_THETA, 1 / 2.0),
    horizon=200, delta=0.25, termination_is_failure=True, slice_axes=(2, 3),
    description="CartPole-v1 upright; termination (|x|>2.4 or |theta|>12 deg) before T is failure. "
                "Discrete bang-bang agents never settle exactly, hence the loose delta.",
)

# roa_gym's own envs ---------------------------------------------------------------------------
SPECS["roa_gym/YinPendulum-v0"] = dict(
    names=("theta", "theta_dot"), units=("rad", "rad/s"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=None,
    horizon=500, delta=0.1, slice_axes=(0, 1),
    description="Yin et al. (2021) pendulum, theta=0 upright; C = I as in Havens et al. (2022).",
)

SPECS["roa_gym/YinPendulumPixels-v0"] = dict(
    names=("theta", "theta_dot"), units=("rad", "rad/s"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=None,
    horizon=500, delta=0.1, slice_axes=(0, 1),
    description="Yin et al. (2021) pendulum observed through MuJoCo-rendered pixels; same dynamics and spec as "
                "roa_gym/YinPendulum-v0 (explicit Euler in numpy, MuJoCo renders only).",
)

# The default n = 2 of roa_gym/Cubic-v0; tasks and the env itself use cubic_spec(n) for other n.
SPECS["roa_gym/Cubic-v0"] = dict(
    names=("x0", "x1"), units=("", ""), equilibrium=(0.0, 0.0), low=(-10.0, -10.0), high=(10.0, 10.0),
    horizon=100, delta=1e-2, divergence_bound=1e3, slice_axes=(0, 1),
    description="cubic system x' = (1 - x^T M x)(-x), n=2 (other n: roa_gym.systems.cubic_spec(n)), RK4 dt=0.1; "
                "autonomous. The env terminates once the state leaves the divergence bound.",
)

# gymnasium MuJoCo ---------------------------------------------------------------------------
# State = concat(qpos, qvel) as ResetToState's MuJoCo adapter reads it.
SPECS["InvertedPendulum-v5"] = dict(
    names=("cart_x", "pole_angle", "cart_x_dot", "pole_angle_dot"), units=("m", "rad", "m/s", "rad/s"),
    equilibrium=(0.0, 0.0, 0.0, 0.0),
    periodic=(), low=(-1.0, -0.2, -2.0, -2.0), high=(1.0, 0.2, 2.0, 2.0),
    scale=(1.0, 1 / 0.2, 1 / 2.0, 1 / 2.0),
    horizon=200, delta=0.25, termination_is_failure=True, slice_axes=(1, 3),
    description="InvertedPendulum-v5 upright (hinge 0). Terminates (= failure) when |pole_angle| > 0.2, so the "
                "angle box is that threshold; the rail is [-1, 1]. C scales the box to the unit cube: radius is a "
                "fraction of it. T = 200 steps (8 s).",
)

SPECS["InvertedDoublePendulum-v5"] = dict(
    names=("cart_x", "hinge1", "hinge2", "cart_x_dot", "hinge1_dot", "hinge2_dot"),
    units=("m", "rad", "rad", "m/s", "rad/s", "rad/s"),
    equilibrium=(0.0,) * 6, periodic=(1, 2),
    low=(-1.0, -0.5, -0.5, -2.0, -3.0, -3.0), high=(1.0, 0.5, 0.5, 2.0, 3.0, 3.0),
    scale=(1.0, 2.0, 2.0, 0.5, 1 / 3.0, 1 / 3.0),
    horizon=200, delta=0.25, termination_is_failure=True, slice_axes=(1, 2),
    description="InvertedDoublePendulum-v5 upright (hinge2 is relative to pole 1). Terminates (= failure) when the "
                "tip height y <= 1 (upright: ~1.2). C scales the box to the unit cube. T = 200 steps (10 s).",
)

# dm_control through shimmy -----------------------------------------------------------------
# State = concat(physics qpos, qvel). In dm_control's pendulum and cartpole, hinge angle 0 is
# upright (the pole's z axis along world z: observation cos = 1).
SPECS["dm_control/pendulum-swingup-v0"] = dict(
    names=("theta", "theta_dot"), units=("rad", "rad/s"), equilibrium=(0.0, 0.0), periodic=(0,),
    low=(-PI, -8.0), high=(PI, 8.0), scale=(1 / PI, 1 / 8.0),
    horizon=250, delta=0.1, slice_axes=(0, 1),
    description="dm_control pendulum upright (hinge 0). No termination; T = 250 steps (5 s). C scales "
                "[-pi,pi]x[-8,8] to the unit square.",
)

SPECS["dm_control/cartpole-balance-v0"] = dict(
    names=("cart_x", "pole_angle", "cart_x_dot", "pole_angle_dot"), units=("m", "rad", "m/s", "rad/s"),
    equilibrium=(0.0, 0.0, 0.0, 0.0),
    periodic=(1,), low=(-1.8, -PI, -3.0, -2 * PI), high=(1.8, PI, 3.0, 2 * PI),
    scale=(1 / 1.8, 1 / PI, 1 / 3.0, 1 / (2 * PI)),
    horizon=500, delta=0.25, slice_axes=(1, 3),
    description="dm_control cartpole upright (hinge_1 = 0); the rail ends at +/-1.8 (a joint limit, not a "
                "termination). No termination; T = 500 steps (5 s). C scales the box to the unit cube.",
)

SPECS["dm_control/cartpole-two_poles-v0"] = dict(
    names=("cart_x", "hinge1", "hinge2", "cart_x_dot", "hinge1_dot", "hinge2_dot"),
    units=("m", "rad", "rad", "m/s", "rad/s", "rad/s"),
    equilibrium=(0.0,) * 6, periodic=(1, 2),
    low=(-1.8, -PI, -PI, -3.0, -2 * PI, -2 * PI), high=(1.8, PI, PI, 3.0, 2 * PI, 2 * PI),
    scale=(1 / 1.8, 1 / PI, 1 / PI, 1 / 3.0, 1 / (2 * PI), 1 / (2 * PI)),
    horizon=500, delta=0.25, slice_axes=(1, 2),
    description="dm_control cartpole with two poles, both upright (hinge2 relative to pole 1, 0 = straight). "
                "dm_control's task swings up from hanging; the ROA is of balancing near upright. No termination; "
                "T = 500 steps (5 s).",
)
