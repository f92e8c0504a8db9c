"""SAC-DrQ for SB3: the DrQ image encoder, random-shift augmentation, and a SAC policy whose
critic owns the encoder while the actor uses it detached (Kostrikov, Yarats & Fergus, 2020).

The pieces plug into SB3's own ``SAC``, so a SAC-DrQ agent is a normal SB3 SAC zip::

    from stable_baselines3 import SAC
    from roa_gym.drq import DrQSACPolicy, DrQReplayBuffer, drq_policy_kwargs

    model = SAC(DrQSACPolicy, env, replay_buffer_class=DrQReplayBuffer,
                replay_buffer_kwargs={"pad": 4}, policy_kwargs=drq_policy_kwargs())

Loading: the zip refers to ``roa_gym.drq.DrQSACPolicy``, ``DrQEncoder`` and ``DrQReplayBuffer`` by
import path, so ``stable_baselines3.SAC.load(path)`` works wherever ``roa_gym`` is importable, with no
``custom_objects``. ``roa_gym.policies.load_policy`` decodes zips with an allow-list unpickler, which must
list the ``roa_gym.drq`` classes (and map the ``roa_gym.drq`` policy module to SAC) to accept them.

Gradient flow, and how it differs from SB3's ``share_features_extractor=True``:

- SB3 SAC with a shared extractor builds the critic on the *actor's* extractor, removes the
  extractor from the critic's optimizer, and runs the critic's extractor under ``no_grad``: the
  *actor* loss trains the encoder.
- DrQ does the opposite. :class:`DrQSACPolicy` puts the encoder in the critic optimizer and lets
  the critic loss back-propagate into it; the actor reads ``features.detach()`` and its optimizer
  holds only the actor's own MLP and heads. The target critic has its own encoder copy, updated by
  Polyak averaging with the rest of the critic (SB3's ``polyak_update(critic.parameters(), ...)``).

Augmentation: :class:`DrQReplayBuffer` applies an independent random shift of up to ``pad`` pixels
(replicate padding, then a random crop back to H x W) to the sampled ``observations`` and
``next_observations``. Only replay samples are augmented; acting (``predict``) sees clean frames.

Mirror augmentation (``mirror=True``, recipe ``[drq] mirror = true``): for a task whose scene and
dynamics are symmetric under a left-right reflection that negates the action (a pendulum: theta,
theta_dot, u -> -theta, -theta_dot, -u; a cartpole likewise), a random half of each sampled batch is
flipped left-right (observations and next observations alike) with its actions negated; the reward is
invariant. The critic then sees every transition and its mirror image, and the actor is pushed toward
an odd policy, whose torque at the upright state is zero: a learned policy with a bias there rests at
a lean instead of at x_e. Check the scene first: the reflected frame of x must match the frame of -x.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn


class DrQEncoder(BaseFeaturesExtractor):
    """DrQ / SAC-AE image encoder: conv 3x3 x ``n_layers`` (``channels`` each, first stride 2, the
    rest stride 1, ReLU), then Linear -> ``features_dim`` (50), LayerNorm, tanh.

    Args:
        observation_space: a channel-first image Box (SB3's VecTransposeImage makes one from HWC
            frames; stacked frames are concatenated along channels).
        features_dim: output size (50 in DrQ).
        channels: conv channels (32 in DrQ).
        n_layers: conv layers (4 in DrQ).
        strides: per-layer strides; default ``(2, 1, 1, ...)`` as in DrQ. Larger strides shrink
            the Linear layer (the bulk of the parameters at 84 x 84) for small shipped agents.
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 50, channels: int = 32, n_layers: int = 4,
                 strides: tuple[int, ...] | None = None) -> None:
        super().__init__(observation_space, features_dim)
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(f"expected a channel-first image observation space (C, H, W), actual value: "
                             f"{observation_space!r}")
        strides = tuple(strides) if strides is not None else (2,) + (1,) * (n_layers - 1)
        if len(strides) != n_layers:
            raise ValueError(f"expected {n_layers} strides, actual value: {strides!r}")
        c = observation_space.shape[0]
        layers: list[nn.Module] = []
        for s in strides:
            layers += [nn.Conv2d(c, channels, 3, stride=s), nn.ReLU()]
            c = channels
        layers.append(nn.Flatten())
        self.convs = nn.Sequential(*layers)
        with th.no_grad():
            n_flat = self.convs(th.zeros(1, *observation_space.shape)).shape[1]
        self.head = nn.Sequential(nn.Linear(n_flat, features_dim), nn.LayerNorm(features_dim), nn.Tanh())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """Features (B, features_dim) of images already scaled to [0, 1] by SB3's preprocessing."""
        return self.head(self.convs(observations))


class DetachedActor(Actor):
    """SAC actor that reads the (critic-owned) encoder's features detached from its graph."""

    def get_action_dist_params(self, obs):
        features = self.extract_features(obs, self.features_extractor).detach()
        latent_pi = self.latent_pi(features)
        mean_actions = self.mu(latent_pi)
        if self.use_sde:
            return mean_actions, self.log_std, dict(latent_sde=latent_pi)
        log_std = th.clamp(self.log_std(latent_pi), -20, 2)
        return mean_actions, log_std, {}


class DrQSACPolicy(SACPolicy):
    """SACPolicy for DrQ: one encoder, owned and trained by the critic; the actor uses it detached.

    Takes the usual ``SACPolicy`` arguments; ``features_extractor_class`` defaults to
    :class:`DrQEncoder` and ``net_arch`` to ``[1024, 1024]``. ``share_features_extractor`` is
    forced to True (one encoder for actor and critic).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("features_extractor_class", DrQEncoder)
        kwargs.setdefault("net_arch", [1024, 1024])
        kwargs["share_features_extractor"] = True
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return DetachedActor(**actor_kwargs).to(self.device)

    def _build(self, lr_schedule) -> None:
        self.actor = self.make_actor()
        actor_params = [p for n, p in self.actor.named_parameters() if not n.startswith("features_extractor.")]
        self.actor.optimizer = self.optimizer_class(actor_params, lr=lr_schedule(1), **self.optimizer_kwargs)
        # The critic gets the same encoder object and back-propagates into it (no no_grad block).
        self.critic_kwargs["share_features_extractor"] = False
        self.critic = self.make_critic(features_extractor=self.actor.features_extractor)
        self.critic.optimizer = self.optimizer_class(self.critic.parameters(), lr=lr_schedule(1),
                                                     **self.optimizer_kwargs)
        self.critic_target = self.make_critic(features_extractor=None)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)


def random_shift(x: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """DrQ augmentation: replicate-pad by ``pad`` and crop back at a random offset, per sample.

    Args:
        x: (B, C, H, W) images (any dtype; uint8 stays uint8).
        pad: maximum shift in pixels.
        generator: torch RNG.

    Returns:
        Tensor of the same shape and dtype; sample ``i`` is ``x[i]`` shifted by integers
        ``(dy, dx)`` in ``[-pad, pad]``, border pixels repeated.
    """
    if pad <= 0:
        return x
    B, C, H, W = x.shape
    dtype = x.dtype
    xp = nn.functional.pad(x.float(), (pad, pad, pad, pad), mode="replicate")
    oy = th.randint(0, 2 * pad + 1, (B,), generator=generator).to(x.device)
    ox = th.randint(0, 2 * pad + 1, (B,), generator=generator).to(x.device)
    Wp = W + 2 * pad
    rows = (oy[:, None] + th.arange(H, device=x.device)[None]).view(B, 1, H, 1).expand(B, C, H, Wp)
    xp = xp.gather(2, rows)  # (B, C, H, Wp)
    cols = (ox[:, None] + th.arange(W, device=x.device)[None]).view(B, 1, 1, W).expand(B, C, H, W)
    out = xp.gather(3, cols)
    return out.to(dtype)


class DrQReplayBuffer(ReplayBuffer):
    """ReplayBuffer whose samples are randomly shifted (DrQ), obs and next_obs independently.

    Args:
        *args: ``ReplayBuffer`` arguments.
        pad: maximum shift in pixels (4 in DrQ for 84 x 84 frames).
        **kwargs: ``ReplayBuffer`` keyword arguments.
    """

    def __init__(self, *args: Any, pad: int = 4, mirror: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not is_image_space(self.observation_space, check_channels=False):
            raise ValueError(f"expected an image observation space for DrQ augmentation, actual value: "
                             f"{self.observation_space!r}")
        self.pad = int(pad)
        self.set_mirror(mirror)

    def set_mirror(self, mirror: bool) -> None:
        """Turn mirror augmentation on or off (also on a buffer restored from a checkpoint)."""
        if mirror:
            check_mirror(self.action_space, self.observation_space)
        self.mirror = bool(mirror)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> ReplayBufferSamples:
        s = super()._get_samples(batch_inds, env)
        obs, next_obs, actions = s.observations, s.next_observations, s.actions
        if getattr(self, "mirror", False):  # buffers pickled before mirror existed have no attribute
            obs, next_obs, actions = mirror_half(obs, next_obs, actions)
        return ReplayBufferSamples(
            observations=random_shift(obs, self.pad),
            actions=actions,
            next_observations=random_shift(next_obs, self.pad),
            dones=s.dones,
            rewards=s.rewards,
            discounts=s.discounts,
        )


def check_mirror(action_space: spaces.Box, image_space: spaces.Box) -> None:
    """Raise ValueError unless mirror augmentation applies: a symmetric action space, channel-first frames."""
    if not np.allclose(action_space.low, -action_space.high):
        raise ValueError(f"expected a symmetric action space for mirror augmentation (low = -high), actual "
                         f"value: low {action_space.low}, high {action_space.high}; set mirror = false")
    if not is_image_space_channels_first(image_space):
        raise ValueError(f"expected channel-first frames for mirror augmentation (SB3 transposes HWC images "
                         f"before the buffer), actual value: shape {image_space.shape}; set "
                         f"mirror = false or store CHW frames")


def mirror_half(obs: th.Tensor, next_obs: th.Tensor, actions: th.Tensor, generator: th.Generator | None = None,
                extra: tuple[th.Tensor, ...] = ()) -> tuple[th.Tensor, ...]:
    """Flip a random half of a channel-first image batch left-right (obs and next_obs alike) and negate those
    samples' actions (SB3 stores actions scaled to [-1, 1], so a symmetric space's mirror is ``-a``) and those
    rows of each ``extra`` tensor (a state deviation, whose mirror image is its negative); returns
    ``(obs, next_obs, actions, *extra)``."""
    flip = th.rand(obs.shape[0], generator=generator, device=obs.device) < 0.5
    if not bool(flip.any()):
        return (obs, next_obs, actions, *extra)
    obs, next_obs = obs.clone(), next_obs.clone()
    obs[flip] = th.flip(obs[flip], dims=(-1,))
    next_obs[flip] = th.flip(next_obs[flip], dims=(-1,))
    negated = []
    for t in (actions, *extra):
        t = t.clone()
        t[flip] = -t[flip]
        negated.append(t)
    return (obs, next_obs, *negated)


def drq_policy_kwargs(*, features_dim: int = 50, channels: int = 32, n_layers: int = 4,
                      strides: tuple[int, ...] | None = None, net_arch: Any = (1024, 1024)) -> dict[str, Any]:
    """``policy_kwargs`` for :class:`DrQSACPolicy` (DrQ's defaults)."""
    fek: dict[str, Any] = {"features_dim": features_dim, "channels": channels, "n_layers": n_layers}
    if strides is not None:
        fek["strides"] = tuple(strides)
    arch = dict(net_arch) if isinstance(net_arch, dict) else list(net_arch)
    return {"features_extractor_class": DrQEncoder, "features_extractor_kwargs": fek, "net_arch": arch,
            "normalize_images": True}


def n_params(model) -> dict[str, int]:
    """Parameter counts of a SAC model's actor (encoder included), critic MLPs and target."""
    pol = model.policy
    enc = sum(p.numel() for p in pol.actor.features_extractor.parameters())
    actor = sum(p.numel() for p in pol.actor.parameters())
    critic = sum(p.numel() for n, p in pol.critic.named_parameters() if not n.startswith("features_extractor."))
    target = sum(p.numel() for p in pol.critic_target.parameters())
    return {"encoder": enc, "actor": actor, "critic_heads": critic, "critic_target": target,
            "total": actor + critic + target}


__all__ = ["DrQEncoder", "DetachedActor", "DrQSACPolicy", "DrQReplayBuffer", "random_shift", "drq_policy_kwargs",
           "n_params", "mirror_half", "check_mirror"]
