"""gymnasium CartPole-v1 dynamics in torch, with a continuous force input.

CartPole's agents act with two discrete pushes (+/- 10 N); a continuous ``force`` covers both
(``force = 10 (2a - 1)``) and also linear controllers, which is what autodiff can use.
Termination (``|x| > 2.4`` or ``|theta| > 12 deg``) is failure.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec, get_spec

CARTPOLE_V1 = {"gravity": 9.8, "masscart": 1.0, "masspole": 0.1, "length": 0.5, "force_mag": 10.0,
               "tau": 0.02, "x_threshold": 2.4, "theta_threshold": 12 * 2 * math.pi / 360}


def cartpole_v1_step(x, force, params: dict | None = None):
    """One explicit-Euler step (gymnasium's ``kinematics_integrator="euler"``), torch, batched."""
    import torch

    p = params or CARTPOLE_V1
    pos, vel, th, thd = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    f = force.reshape(-1)
    total = p["masspole"] + p["masscart"]
    pml = p["masspole"] * p["length"]
    c, s = torch.cos(th), torch.sin(th)
    temp = (f + pml * thd**2 * s) / total
    thacc = (p["gravity"] * s - c * temp) / (p["length"] * (4.0 / 3.0 - p["masspole"] * c**2 / total))
    xacc = temp - pml * thacc * c / total
    tau = p["tau"]
    return torch.stack([pos + tau * vel, vel + tau * xacc, th + tau * thd, thd + tau * thacc], 1)


def cartpole_terminated(x, params: dict | None = None):
    """CartPole-v1's termination test on a (B, 4) batch."""
    p = params or CARTPOLE_V1
    return (x[:, 0].abs() > p["x_threshold"]) | (x[:, 2].abs() > p["theta_threshold"])


def cartpole_v1_loop(controller: Callable, spec: StateSpec | None = None, *, dtype=None) -> TorchClosedLoop:
    """CartPole-v1 closed loop with ``controller(state) -> force`` (N), differentiable."""
    spec = spec or get_spec("CartPole-v1")

    def step(x):
        return cartpole_v1_step(x, controller(x).to(x.dtype))

    return TorchClosedLoop(step, spec, dtype=dtype, name="CartPole-v1", terminated=cartpole_terminated)
