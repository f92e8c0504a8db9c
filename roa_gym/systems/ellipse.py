"""A closed loop whose region of attraction is an axis-aligned ellipsoid with known semi-axes.

In the scaled coordinates ``y = x / a`` (a the semi-axes) the map is radial::

    y' = y - dt * y * (1 - |y|^2)

so ``|y|`` shrinks where ``|y| < 1`` and grows where ``|y| > 1``: the ROA of the origin is the ellipsoid
``sum_i (x_i / a_i)^2 < 1``. Near the boundary ``1 - |y|`` grows by about ``1 + 2 dt`` per step, so at
``T = 200`` (dt = 0.1) the finite-horizon region equals the ellipsoid to machine precision.

The best diagonal scaling for any p-norm ball is ``C ∝ diag(1 / a)``: it maps the ellipsoid to the unit
ball, where by symmetry the isotropic ball is the largest. This is the test case of
:func:`roa_gym.scaling.search_scaling`.
"""

from __future__ import annotations

import math

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec


def ellipse_loop(axes=(2.0, 0.5), *, dt: float = 0.1, horizon: int = 200, delta: float = 1e-2,
                 box: float = 1.5, divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The ellipsoid loop with semi-axes ``axes``; admissible box ``[-box a_i, box a_i]`` per axis."""
    a = np.asarray(axes, dtype=np.float64)
    if a.ndim != 1 or a.size < 1 or not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise ValueError(f"expected positive finite semi-axes, actual value: {axes!r}")
    if not (0 < dt < 1 and math.isfinite(dt)):
        raise ValueError(f"expected 0 < dt < 1, actual value: {dt!r}")
    import torch

    at = torch.as_tensor(a)

    def step(x):
        y = x / at.to(x.dtype)
        r2 = (y * y).sum(dim=1, keepdim=True)
        return (y - dt * y * (1 - r2)) * at.to(x.dtype)

    n = a.size
    spec = StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.0,) * n,
                     low=tuple(-box * a), high=tuple(box * a), horizon=horizon, delta=delta,
                     divergence_bound=divergence_bound,
                     description=f"ellipsoid ROA with semi-axes {tuple(float(v) for v in a)}")
    return TorchClosedLoop(step, spec, name="ellipse")


__all__ = ["ellipse_loop"]
