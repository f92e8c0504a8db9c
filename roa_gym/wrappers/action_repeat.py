"""Action repeat: one agent step holds its action for ``k`` env steps (zero-order hold).

Pixel agents on dm_control tasks act at a lower rate than the physics: DrQ and PlaNet hold each
action for 2-8 control steps of 0.01 s (cartpole: 8). Frames stacked at 0.01 s differ by less than a
pixel where a pole moves slowly, so the velocities a balancing policy needs are not in its
observation; at ``k = 4`` the three stacked frames span 0.08 s. Rendering, the cost of a pixel
rollout, is paid once per agent step, so a rollout of the same simulated time costs ``k`` times
fewer frames.

The closed loop of a task with ``action_repeat = k`` *is* the held-action loop: the state ``x_t`` is
the state after ``t`` agent steps (``k * t`` env steps) and the horizon ``T`` counts agent steps.

The reward of an agent step is the sum over its env steps, and the step ends early (the remaining
repeats skipped) when the env terminates or truncates, as in DrQ and dm_control's suite wrappers.
``info`` is the last env step's, with ``info["env_steps"]`` the number of env steps taken.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Repeat each action ``k`` times; sum the rewards.

    Args:
        env: the env.
        k: env steps per agent step (``k = 1`` passes each step through unchanged).

    Raises:
        ValueError: ``k`` is not an integer >= 1.

    Example:
        >>> import gymnasium as gym
        >>> env = ActionRepeat(gym.make("Pendulum-v1"), 4)
        >>> _ = env.reset(seed=0)
        >>> _, r, term, trunc, info = env.step(env.action_space.sample())
        >>> info["env_steps"]
        4
    """

    def __init__(self, env: gym.Env, k: int) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"expected action_repeat k to be an integer >= 1, actual value: {k!r}")
        gym.utils.RecordConstructorArgs.__init__(self, k=k)
        gym.Wrapper.__init__(self, env)
        self.k = int(k)

    def step(self, action: Any):
        total = 0.0
        steps = 0
        while steps < self.k:
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        info = dict(info)
        info["env_steps"] = steps
        return obs, total, terminated, truncated, info
