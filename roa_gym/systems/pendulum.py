"""Pendulum closed loops: the Yin et al. (2021) NN-controlled pendulum and gymnasium's Pendulum-v1.

Yin plant (explicit Euler, dt = 0.02, theta = 0 upright)::

    theta'     = theta + dt * theta_dot
    theta_dot' = theta_dot + dt * (g/l sin(theta) - mu/(m l^2) theta_dot + sat(u)/(m l^2))

with g = 10, m = 0.15, l = 0.5, mu = 0.05, sat(u) = clip(u, -0.7, 0.7) and the controller
``u = W3 tanh(W2 tanh(W1 x))`` (no biases). Weights ship in ``roa_gym/data/yin2021``.

Pendulum-v1 (gymnasium, g = 10, m = l = 1, dt = 0.05)::

    u = clip(a, -2, 2)
    theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, -8, 8)
    theta'     = theta + theta_dot' dt

observations ``(cos theta, sin theta, theta_dot)``.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec, get_spec

YIN_PARAMS = {"g": 10.0, "m": 0.15, "l": 0.5, "mu": 0.05, "dt": 0.02, "u_max": 0.7}

#: The published LMI (quadratic-constraint) inner estimate of the Yin controller's ROA, saturated case: the
#: ellipse ``{x : x^T P x <= 1}`` (Yin, Seiler, Arcak 2021, Example IV.A; ``roa_gym/data/yin2021/PROVENANCE.md``).
YIN_LMI_P = ((2.7358, 0.5736), (0.5736, 1.4734))


def yin_weights() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shipped controller weights (W1 32x2, W2 32x32, W3 1x32)."""
    base = resources.files("roa_gym") / "data" / "yin2021"
    Ws = []
    for name in ("W1.csv", "W2.csv", "W3.csv"):
        with resources.as_file(base / name) as p:
            Ws.append(np.loadtxt(p, delimiter=",", ndmin=2))
    return Ws[0], Ws[1], Ws[2]


def yin_controller(dtype=None) -> Callable:
    """``u(x)`` for a (B, 2) torch batch -> (B, 1), *unsaturated* (the plant saturates)."""
    import torch

    dtype = dtype or torch.float64
    W1, W2, W3 = (torch.as_tensor(W, dtype=dtype) for W in yin_weights())

    def u(x):
        return torch.tanh(torch.tanh(x @ W1.T) @ W2.T) @ W3.T

    u.weights = (W1, W2, W3)  # type: ignore[attr-defined]
    return u


def yin_plant_step(x, u, params: dict | None = None):
    """One explicit-Euler step of the Yin pendulum; works on torch tensors and numpy arrays."""
    p = params or YIN_PARAMS
    mod = _module_of(x)
    th, thd = x[..., 0], x[..., 1]
    us = mod.clip(u[..., 0], -p["u_max"], p["u_max"])
    ml2 = p["m"] * p["l"] ** 2
    thdd = p["g"] / p["l"] * mod.sin(th) - p["mu"] / ml2 * thd + us / ml2
    return mod.stack([th + p["dt"] * thd, thd + p["dt"] * thdd], -1)


def yin_pendulum_loop(controller: Callable | None = None, spec: StateSpec | None = None,
                      *, dtype=None) -> TorchClosedLoop:
    """The Yin pendulum closed loop (shipped NN controller unless ``controller`` is given)."""
    ctrl = controller or yin_controller(dtype)
    spec = spec or get_spec("roa_gym/YinPendulum-v0")

    def step(x):
        return yin_plant_step(x, ctrl(x))

    return TorchClosedLoop(step, spec, dtype=dtype, name="yin-pendulum")


PENDULUM_V1 = {"g": 10.0, "m": 1.0, "l": 1.0, "dt": 0.05, "max_speed": 8.0, "max_torque": 2.0}


def pendulum_v1_obs(x):
    """Pendulum-v1 observation ``(cos, sin, theta_dot)`` of a (B, 2) state batch."""
    mod = _module_of(x)
    return mod.stack([mod.cos(x[..., 0]), mod.sin(x[..., 0]), x[..., 1]], -1)


def pendulum_v1_step(x, a, params: dict | None = None):
    """One step of gymnasium's Pendulum-v1 for a batch of states (B, 2) and actions (B, 1)."""
    p = params or PENDULUM_V1
    mod = _module_of(x)
    th, thd = x[..., 0], x[..., 1]
    u = mod.clip(a[..., 0], -p["max_torque"], p["max_torque"])
    new_thd = thd + (3 * p["g"] / (2 * p["l"]) * mod.sin(th) + 3.0 / (p["m"] * p["l"] ** 2) * u) * p["dt"]
    new_thd = mod.clip(new_thd, -p["max_speed"], p["max_speed"])
    return mod.stack([th + new_thd * p["dt"], new_thd], -1)


def pendulum_v1_loop(policy: Callable, spec: StateSpec | None = None, *, dtype=None) -> TorchClosedLoop:
    """Pendulum-v1 closed loop with a differentiable torch policy ``policy(obs) -> action``."""
    spec = spec or get_spec("Pendulum-v1")

    def step(x):
        return pendulum_v1_step(x, policy(pendulum_v1_obs(x)).to(x.dtype))

    return TorchClosedLoop(step, spec, dtype=dtype, name="Pendulum-v1")


def _module_of(x):
    if isinstance(x, np.ndarray):
        return np
    import torch

    class _T:
        clip = staticmethod(torch.clamp)
        sin = staticmethod(torch.sin)
        cos = staticmethod(torch.cos)
        stack = staticmethod(torch.stack)

    return _T


def yin_nn_controller():
    """The Yin et al. (2021) NN controller ``u = W3 tanh(W2 tanh(W1 x))`` as a float64 torch module.

    The fallback default agent (``roa_gym.systems.pendulum:yin_nn_controller``, a zero-argument factory for
    :func:`roa_gym.policies.load_policy`) where no Yin controller bundle is shipped: the weights come
    with the package (``roa_gym/data/yin2021``), so ``roa-gym evaluate`` works on any install. Its
    action is clipped to the env's bounds, which is the plant's saturation.
    """
    import torch

    W1, W2, W3 = yin_weights()
    net = torch.nn.Sequential(torch.nn.Linear(2, 32, bias=False), torch.nn.Tanh(), torch.nn.Linear(32, 32, bias=False),
                              torch.nn.Tanh(), torch.nn.Linear(32, 1, bias=False)).double()
    with torch.no_grad():
        for layer, W in zip((net[0], net[2], net[4]), (W1, W2, W3)):
            layer.weight.copy_(torch.as_tensor(W, dtype=torch.float64))
    return net
