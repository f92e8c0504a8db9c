"""Linear closed loops ``x+ = A x`` (a sanity check: stable -> whole box, unstable -> radius 0)."""

from __future__ import annotations

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.specs import StateSpec


def linear_loop(A: np.ndarray, spec: StateSpec | None = None, *, box: float = 1.0, horizon: int = 100,
                delta: float = 1e-2, divergence_bound: float = 1e3) -> TorchClosedLoop:
    """The closed loop ``x_{t+1} = A x_t`` with equilibrium 0 and admissible box [-box, box]^n."""
    import torch

    A = np.asarray(A, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"expected a square matrix A, actual shape: {A.shape}")
    n = A.shape[0]
    if spec is None:
        spec = StateSpec(names=tuple(f"x{i}" for i in range(n)), equilibrium=(0.0,) * n,
                         low=(-box,) * n, high=(box,) * n, horizon=horizon, delta=delta,
                         divergence_bound=divergence_bound, description="linear x+ = A x")
    At = torch.as_tensor(A.T, dtype=torch.float64)
    return TorchClosedLoop(lambda x: x @ At.to(x.dtype), spec, name=f"linear-{n}")
