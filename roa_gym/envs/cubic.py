"""The cubic system of any dimension n as a gymnasium env (autonomous).

Dynamics: :meth:`roa_gym.systems.cubic.CubicSystem.step_numpy`, ``x' = (1 - x^T M x)(-x)``
integrated by RK4 with dt = 0.1, ``M = random_pd_matrix(n, m_seed)``. The true l2 ROA radius is
``lambda_max(M)^(-1/2)`` (``env.unwrapped.system.r_star``).

Action space: the system has no input, so the action space is the *empty* box
``Box(-1, 1, shape=(0,))``; ``step`` ignores whatever it is given (``None`` included), so an
autonomous policy (``load_policy(None)``) and gymnasium's checker (which samples the empty box)
both work. An empty action space states honestly that there is nothing to control; a dummy
1-D action that is silently ignored would invite training on it.

Observation: the state x (float64). Reward ``-||x||^2``. ``terminated`` when the state left the
divergence bound (``max |x_i| > 1e3``) or became non-finite (the system blows up in finite time
outside the ROA); the TimeLimit truncates at 100 steps.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from roa_gym.specs import StateSpec
from roa_gym.systems.cubic import CubicSystem, cubic_spec

DIVERGENCE = 1e3


class CubicEnv(gym.Env):
    """Autonomous cubic system ``x' = (1 - x^T M x)(-x)`` (see module docstring).

    Args:
        n: state dimension (>= 1).
        m_seed: seed of the random positive-definite M.
        reset_radius: default resets draw x uniformly in ``[-reset_radius, reset_radius]^n``.
        box: half-width of the spec's admissible box.

    Example:
        >>> env = CubicEnv(n=3, m_seed=0)
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((3,), (0,))
    """

    metadata = {"render_modes": []}

    def __init__(self, n: int = 2, m_seed: int = 0, reset_radius: float = 0.5, box: float = 10.0) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"expected an integer dimension n >= 1, actual value: {n!r}")
        self.n = int(n)
        self.m_seed = int(m_seed)
        self.box = float(box)
        self.reset_radius = float(reset_radius)
        self.system = CubicSystem.random(self.n, self.m_seed)
        self.state_dim = self.n
        self.action_space = spaces.Box(-1.0, 1.0, shape=(0,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(self.n,), dtype=np.float64)
        self._x = np.zeros(self.n)

    @property
    def state_spec(self) -> StateSpec:
        """``cubic_spec(n)`` for this n."""
        spec = cubic_spec(self.n, box=self.box)
        return spec.replace(description=spec.description + f", M = random_pd_matrix(n, seed={self.m_seed}), "
                                                           f"true l2 radius r* = {self.system.r_star:.6g}")

    def get_state_vector(self) -> np.ndarray:
        """The state x."""
        return self._x.copy()

    def set_state_vector(self, x: np.ndarray) -> np.ndarray:
        """Put the system in state x; returns the observation (x)."""
        self._x = np.array(x, dtype=np.float64).reshape(self.n)
        return self._x.copy()

    def observe(self) -> np.ndarray:
        """The observation (the state)."""
        return self._x.copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        r = self.reset_radius
        self._x = self.np_random.uniform(-r, r, size=self.n)
        return self._x.copy(), {}

    def step(self, action: Any = None):
        with np.errstate(over="ignore", invalid="ignore"):
            x = self.system.step_numpy(self._x[None])[0]
        bad = not np.all(np.isfinite(x)) or float(np.max(np.abs(x))) > DIVERGENCE
        if bad:
            x = np.clip(np.nan_to_num(x, nan=DIVERGENCE, posinf=DIVERGENCE, neginf=-DIVERGENCE),
                        -10 * DIVERGENCE, 10 * DIVERGENCE)
        self._x = x
        reward = -float(np.dot(x, x))
        return x.copy(), reward, bool(bad), False, {"diverged": bool(bad)}
