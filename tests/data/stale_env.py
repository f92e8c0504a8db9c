"""An env whose set_state_vector returns a stale observation (the one cached at reset); check_env catches it."""

import gymnasium as gym
import numpy as np


class StaleEnv(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(2)
        self.cached = self.x.copy()
        return self.cached.copy(), {}

    def get_state_vector(self):
        return self.x.copy()

    def set_state_vector(self, x):
        self.x = np.array(x, dtype=np.float64)
        return self.cached.copy()  # bug: the observation is not recomputed

    def step(self, action):
        self.x = 0.9 * self.x
        return self.x.copy(), 0.0, False, False, {}


def zero_action(obs):
    """A policy: no action."""
    return np.zeros((len(obs), 1))


if "Stale-v0" not in gym.registry:
    gym.register("Stale-v0", entry_point=StaleEnv, max_episode_steps=50)
