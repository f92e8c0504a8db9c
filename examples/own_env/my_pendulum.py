"""A damped pendulum with a settable state: the smallest env roa_gym can evaluate."""

import gymnasium as gym
import numpy as np
import torch


class MyPendulum(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)  # (theta, theta_dot)
    action_space = gym.spaces.Box(-5.0, 5.0, (1,), np.float32)  # torque

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.1, 0.1, size=2)  # near upright (theta = 0)
        return self.x.copy(), {}

    def step(self, action):
        theta, omega = self.x
        u = float(np.clip(action, -5.0, 5.0)[0])
        omega = omega + 0.05 * (9.81 * np.sin(theta) - 0.1 * omega + u)
        self.x = np.array([theta + 0.05 * omega, omega])
        return self.x.copy(), -float(self.x @ self.x), False, False, {}

    # the roa_gym state protocol: read the state; write one and return the observation there
    def get_state_vector(self):
        return self.x.copy()

    def set_state_vector(self, x):
        self.x = np.array(x, dtype=np.float64)
        return self.x.copy()


def controller():
    """The agent: u = -20 theta - 5 theta_dot, a torch module (a zero-argument factory)."""
    net = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[-20.0, -5.0]]))
    return net


if "MyPendulum-v0" not in gym.registry:
    gym.register("MyPendulum-v0", entry_point=MyPendulum, max_episode_steps=200)
