"""SAC from pixels with an asymmetric critic: the actor reads frames, the critic reads the simulator's state.

Asymmetric actor-critic (Pinto, Andrychowicz, Welinder, Zaremba & Abbeel, 2018) for a pixel task in simulation:
during training the critic ``Q(s, a)`` sees the true state ``s`` (the deviation ``spec.diff(get_state())``
from the equilibrium), which a simulator has and a deployed policy does not need; the actor ``pi(a | o)`` sees
only the stacked frames ``o`` and learns, with its own DrQ encoder, from the critic's gradient. The policy is
reinforcement-learned from the reward alone (no teacher, no demonstrations), and it acts from pixels alone.

Why (the SAC-DrQ pendulum's runs, ``agents/sac-drq-pendulum-yin-pixels/README.md``): a critic that reads
frames must read the velocity off three 84 x 84 frames, and one step's torque moves the next state by O(dt);
its Q came out flat in the torque near upright, the actor rested where its weak torque met gravity, and nine
phases of pixel-critic SAC-DrQ did not leave that fixed point. A state critic sees the torque's effect exactly,
as the state agent's critic does (it learns the task in about 1500 steps).

Pieces, all plugging into SB3's own ``SAC``:

- :class:`StateInObservation`: a training-env wrapper whose observation is ``{"pixels": frames, "state": d}``;
- :class:`AsymmetricSACPolicy`: the actor's extractor is a :class:`~roa_gym.drq.DrQEncoder` on ``"pixels"``
  (trained by the actor loss), the critics' (and target critics') is the ``"state"`` vector;
- :class:`AsymmetricReplayBuffer`: a ``DictReplayBuffer`` with DrQ's random shifts on the frames and the
  optional mirror augmentation (frames flipped left-right, the state deviation and the action negated);
- :func:`pixel_model`: the trained actor as a plain pixel-observation SAC-DrQ model
  (:class:`~roa_gym.drq.DrQSACPolicy`, its critic untrained), the form a bundle ships and ``load_policy`` reads.

Recipes turn it on with ``[drq] critic = "state"`` (``roa_gym.train``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import Actor, ContinuousCritic, SACPolicy

from roa_gym.distill import make_student
from roa_gym.drq import DrQEncoder, check_mirror, mirror_half, random_shift

PIXELS, STATE = "pixels", "state"


class StateInObservation(gym.ObservationWrapper):
    """Training only: observe ``{"pixels": obs, "state": spec.diff(get_state())}`` (float32)."""

    def __init__(self, env: gym.Env, spec) -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 3:
            raise ValueError(f"expected [drq] critic = \"state\" on a pixel task (an image observation), actual "
                             f"value: {env.observation_space}; drop critic = \"state\" for a state task")
        self.state_spec = spec
        self._get_state = env.get_wrapper_attr("get_state")
        self.observation_space = spaces.Dict({PIXELS: env.observation_space,
                                              STATE: spaces.Box(-np.inf, np.inf, (spec.n,), np.float32)})

    def observation(self, obs):
        d = self.state_spec.diff(np.asarray(self._get_state(), dtype=np.float64))
        return {PIXELS: obs, STATE: np.asarray(d, dtype=np.float32)}


class PixelsEncoder(BaseFeaturesExtractor):
    """A :class:`~roa_gym.drq.DrQEncoder` on the ``"pixels"`` entry of a dict observation (``encoder``)."""

    def __init__(self, observation_space: spaces.Dict, **encoder_kwargs: Any) -> None:
        enc = DrQEncoder(observation_space[PIXELS], **encoder_kwargs)
        super().__init__(observation_space, enc.features_dim)
        self.encoder = enc

    def forward(self, observations) -> th.Tensor:
        return self.encoder(observations[PIXELS])


class StateFeatures(BaseFeaturesExtractor):
    """The ``"state"`` entry of a dict observation, as it is."""

    def __init__(self, observation_space: spaces.Dict) -> None:
        super().__init__(observation_space, int(np.prod(observation_space[STATE].shape)))

    def forward(self, observations) -> th.Tensor:
        return observations[STATE].float().flatten(1)


class AsymmetricSACPolicy(SACPolicy):
    """SACPolicy whose actor sees the frames (its own DrQ encoder, trained by the actor loss) and whose critics
    see the state. ``features_extractor_kwargs`` are the actor encoder's (:class:`~roa_gym.drq.DrQEncoder`);
    ``share_features_extractor`` is forced off."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["features_extractor_class"] = PixelsEncoder
        kwargs["share_features_extractor"] = False
        kwargs.setdefault("net_arch", [256, 256])
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        fe = features_extractor or PixelsEncoder(self.observation_space, **self.features_extractor_kwargs)
        return Actor(**self._update_features_extractor(self.actor_kwargs, fe)).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        fe = StateFeatures(self.observation_space)  # the actor's pixel extractor is never the critic's
        return ContinuousCritic(**self._update_features_extractor(self.critic_kwargs, fe)).to(self.device)


class AsymmetricReplayBuffer(DictReplayBuffer):
    """DictReplayBuffer for :class:`StateInObservation` data: DrQ random shifts (up to ``pad`` pixels) on the
    sampled frames, obs and next obs independently; with ``mirror``, a random half of each batch flipped
    left-right, its state deviations and actions negated (see :mod:`roa_gym.drq` for when a task allows it)."""

    def __init__(self, buffer_size: int, observation_space: spaces.Space, *args: Any, pad: int = 4,
                 mirror: bool = False, **kwargs: Any) -> None:
        if not isinstance(observation_space, spaces.Dict) or set(observation_space.spaces) != {PIXELS, STATE}:
            raise ValueError(f"expected a dict observation space with keys {PIXELS!r} and {STATE!r} "
                             f"(StateInObservation), actual value: {observation_space!r}")
        super().__init__(buffer_size, observation_space, *args, **kwargs)
        self.pad = int(pad)
        self.set_mirror(mirror)

    def set_mirror(self, mirror: bool) -> None:
        """Turn mirror augmentation on or off (also on a buffer restored from a checkpoint)."""
        if mirror:
            check_mirror(self.action_space, self.observation_space[PIXELS])
        self.mirror = bool(mirror)

    def _get_samples(self, batch_inds: np.ndarray, env=None):
        s = super()._get_samples(batch_inds, env)
        obs, nxt, actions = dict(s.observations), dict(s.next_observations), s.actions
        if self.mirror:  # one coin per sample: its frames, next frames, action, state and next state together
            obs[PIXELS], nxt[PIXELS], actions, obs[STATE], nxt[STATE] = mirror_half(
                obs[PIXELS], nxt[PIXELS], actions, extra=(obs[STATE], nxt[STATE]))
        obs[PIXELS] = random_shift(obs[PIXELS], self.pad)
        nxt[PIXELS] = random_shift(nxt[PIXELS], self.pad)
        return s._replace(observations=obs, next_observations=nxt, actions=actions)


def pixel_model(model, pixel_env, *, critic_arch: tuple[int, ...] = (64, 64), device: str = "cpu"):
    """The actor of an :class:`AsymmetricSACPolicy` model as a pixel-observation SB3 SAC model with
    :class:`~roa_gym.drq.DrQSACPolicy` (the form every shipped pixel agent takes): the same encoder and actor
    weights, so ``predict`` on frames gives the same actions; its critic (``critic_arch``) is untrained, never
    used to act, and a bundle may slim it away.

    Args:
        model: the trained SAC model (dict observations).
        pixel_env: an env with the task's pixel observation (``Task.make_env()``).
    """
    pol = model.policy
    if not isinstance(pol, AsymmetricSACPolicy):
        raise ValueError(f"expected a model with AsymmetricSACPolicy, actual value: {type(pol).__name__}")
    arch = {"pi": list(pol.actor_kwargs["net_arch"]), "qf": list(critic_arch)}
    out = make_student(pixel_env, device=device, student={**pol.features_extractor_kwargs, "net_arch": arch})
    src = {k.replace("features_extractor.encoder.", "features_extractor."): v
           for k, v in pol.actor.state_dict().items()}
    out.policy.actor.load_state_dict(src)  # strict: every actor weight has its counterpart
    out.num_timesteps = model.num_timesteps
    return out


__all__ = ["StateInObservation", "PixelsEncoder", "StateFeatures", "AsymmetricSACPolicy", "AsymmetricReplayBuffer",
           "pixel_model"]
