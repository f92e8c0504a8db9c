"""A policy that acts on a noisy read of its observation: :class:`ObservationNoise`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


class ObservationNoise:
    """A policy that acts on its observation plus i.i.d. Gaussian noise: how much sensor noise a controller
    tolerates, found by rolling it out.

    Each ``act`` draws fresh noise from its own seeded generator, so its closed loop is random: roll it out
    (``GymClosedLoop.rollout`` / ``simulate``) to see how far from x_e the noise drives the loop. An ROA estimate on
    it would carry the ``stochastic-loop`` flag. Noise on an env's observations while training (a recipe's
    ``[train] observation_noise``) is the env wrapper :class:`roa_gym.recipes.ObservationNoise`; this one wraps the
    policy, so the task's own envs (which ``GymClosedLoop`` makes) stay as they are.

    Args:
        policy: anything with ``act(obs_batch)`` and the two spaces (a :class:`~roa_gym.policies.Policy`).
        std: the noise's standard deviation, in the observation's units (>= 0).
        entries: which entries of each observation row get noise: ``None`` every entry, a positive int ``n`` the
            last ``n`` (e.g. the velocities ending a dm_control state vector), or a sequence of indices.
        seed: the noise generator's seed.

    Example:
        >>> import numpy as np
        >>> from roa_gym.policies import ObservationNoise, load_policy
        >>> from roa_gym.recipes import project_root
        >>> policy = load_policy(project_root() / "agents/rl-zoo/sac/Pendulum-v1_1")
        >>> noisy = ObservationNoise(policy, 0.05, entries=1)     # noise on theta_dot only
        >>> noisy.act(np.array([[1.0, 0.0, 0.0]], np.float32)).shape
        (1, 1)
    """

    def __init__(self, policy: Any, std: float, *, entries: int | Sequence[int] | None = None, seed: int = 0) -> None:
        if not callable(getattr(policy, "act", None)):
            raise TypeError(f"expected a policy with act(obs_batch), actual value: {type(policy).__name__}; "
                            f"load one with roa_gym.policies.load_policy")
        if not np.isfinite(std) or std < 0:
            raise ValueError(f"expected a finite std >= 0, actual value: {std!r}")
        if isinstance(entries, (bool, np.bool_)):
            raise ValueError(f"expected entries None, a positive int or a sequence of indices, actual value: "
                             f"{entries!r}")
        if isinstance(entries, (int, np.integer)):
            if entries < 1:
                raise ValueError(f"expected entries >= 1 (the last n entries get noise), actual value: {entries}")
            self._index: Any = slice(-int(entries), None)
        elif entries is None:
            self._index = slice(None)
        else:
            self._index = np.asarray(entries, dtype=np.intp).reshape(-1)
        self.policy, self.std, self.entries = policy, float(std), entries
        self.observation_space, self.action_space = policy.observation_space, policy.action_space
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The policy's actions on ``obs`` (B, d) with noise added to the chosen entries of each row."""
        if isinstance(obs, dict):
            raise TypeError("expected an array observation batch, actual value: a dict; ObservationNoise adds noise "
                            "to vector observations (flatten the task's observation)")
        obs = np.array(obs, dtype=np.float64, copy=True)
        if obs.ndim != 2:
            raise ValueError(f"expected an observation batch of shape (B, d), actual shape: {obs.shape}")
        if isinstance(self._index, slice):
            if self._index.start is not None and -self._index.start > obs.shape[1]:
                raise ValueError(f"expected entries <= the observation's {obs.shape[1]} entries, actual value: "
                                 f"{self.entries}")
        elif self._index.size and (self._index.max() >= obs.shape[1] or self._index.min() < -obs.shape[1]):
            raise ValueError(f"expected indices within the observation's {obs.shape[1]} entries, actual value: "
                             f"{self.entries!r}")
        obs[:, self._index] += self.std * self.rng.normal(size=obs[:, self._index].shape)
        return self.policy.act(obs)

    @property
    def stateful(self) -> bool:
        """The wrapped policy's: a policy with internal state (frame stack, recurrent state) is reset per rollout."""
        return bool(getattr(self.policy, "stateful", False))

    def reset(self) -> None:
        """Reset the wrapped policy's internal state (the noise generator runs on)."""
        if callable(getattr(self.policy, "reset", None)):
            self.policy.reset()

    def __repr__(self) -> str:
        return f"ObservationNoise({self.policy!r}, std={self.std:g}, entries={self.entries!r})"
