import gymnasium as gym
import numpy as np
import torch


class MyPendulum(gym.Env):  # a damped pendulum, upright at theta = 0; state (theta, theta_dot)
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-5.0, 5.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.1, 0.1, size=2)
        return self.x.copy(), {}

    def step(self, action):
        theta, omega = self.x
        omega += 0.05 * (9.81 * np.sin(theta) - 0.1 * omega + float(np.clip(action, -5, 5)[0]))
        self.x = np.array([theta + 0.05 * omega, omega])
        return self.x.copy(), -float(self.x @ self.x), False, False, {}

    def get_state_vector(self):  # the roa_gym state protocol: read the state ...
        return self.x.copy()

    def set_state_vector(self, x):  # ... write one, and return the observation there
        self.x = np.array(x, dtype=np.float64)
        return self.x.copy()


def controller():  # the agent, a torch module: u = -20 theta - 5 theta_dot
    net = torch.nn.Linear(2, 1, bias=False)
    net.weight.data[:] = torch.tensor([[-20.0, -5.0]])
    return net


gym.register("MyPendulum-v0", entry_point=MyPendulum, max_episode_steps=200)
