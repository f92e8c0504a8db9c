"""SB3 / sb3-contrib checkpoints (``.zip``): algorithm detection, safe decoding, deterministic acting.

How a zip is loaded (:func:`load_sb3_zip`):

1. The archive is opened and CRC-checked; its ``data`` entry (JSON) is parsed.
2. The algorithm is read from the zip itself: the module / class of the pickled ``policy_class`` is read from
   the pickle's opcodes (nothing is executed) and mapped to SAC, TD3, DDPG, PPO, A2C, DQN, TQC, TRPO, ARS,
   QRDQN, CrossQ, RecurrentPPO or MaskablePPO. Classes SB3 shares between algorithms are told apart by the
   hyper-parameters in ``data`` (PPO has ``clip_range``, TRPO ``cg_damping``, DDPG is TD3 with
   ``policy_delay == 1`` and ``target_noise_clip == 0``).
3. Every serialized entry of ``data`` is decoded by roa_gym's allow-list unpickler (old ``gym`` spaces become
   ``gymnasium`` spaces) and handed to SB3 through ``custom_objects``, so SB3 itself unpickles nothing.
   Entries that cannot be decoded safely are replaced as the zoo's ``enjoy.py`` does: ``learning_rate`` by
   0.0 and other schedules (``lr_schedule``, ``clip_range``, ``exploration_schedule`` ...) by a constant-zero
   schedule; training-only state (``_last_obs``, ``ep_info_buffer`` ...) by None; off-policy replay buffers
   are created with size 1. What was replaced is listed in ``Policy.notes``; SB3's load warnings are
   collected there too instead of being printed.
4. SB3 reads the weights (``*.pth``) with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import base64
import pathlib
import warnings
from typing import Any

import numpy as np

from roa_gym.errors import PolicyLoadError
from roa_gym.policies.base import Policy, file_sha256
from roa_gym.preprocess import ObsNormalizer
from roa_gym.safe_pickle import UnsafeGlobal, pickle_globals, restricted_loads
from roa_gym.sb3_zip import ALGOS, canonical_algo, detect_algo, read_zip_data  # noqa: F401  (re-exported)

_OFF_POLICY = {"SAC", "TD3", "DDPG", "DQN", "TQC", "QRDQN", "CrossQ"}
_CRITICAL = {"policy_class", "observation_space", "action_space", "policy_kwargs"}
_SCHEDULES = {"learning_rate", "lr_schedule", "clip_range", "clip_range_vf", "exploration_schedule", "sde_schedule"}
_TRAINING_STATE = {
    "_last_obs",
    "_last_original_obs",
    "_last_episode_starts",
    "_last_dones",
    "_last_lstm_states",
    "ep_info_buffer",
    "ep_success_buffer",
}


def _zero_schedule(_progress_remaining: float) -> float:
    """Constant-zero schedule that replaces cloudpickled schedules (only training uses them)."""
    return 0.0


def algo_class(name: str) -> type:
    """The SB3 / sb3-contrib class of an algorithm name."""
    import importlib

    pkg, cls = ALGOS[canonical_algo(name)]
    return getattr(importlib.import_module(pkg), cls)


def decode_entries(data: dict, algo: str, where: str, trusted: bool, *, training: bool = False
                   ) -> tuple[dict, list[str], list[str]]:
    """SB3's ``custom_objects`` for a zip's ``data``: every serialized entry decoded by the allow-list unpickler.

    For acting (``training=False``), entries that cannot be decoded safely are replaced as the module docstring
    says and off-policy replay buffers get size 1. For training (:func:`roa_gym.models.load_model`), schedules that
    cannot be decoded are left to the caller (returned as ``unresolved``: it must give them real values) and the
    replay buffer keeps its size.

    Returns:
        ``(custom_objects, notes, unresolved schedule keys)``.
    """
    custom: dict[str, Any] = {}
    notes: list[str] = []
    unresolved: list[str] = []
    for key, item in data.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            continue
        if key in _TRAINING_STATE:
            custom[key] = None
            continue
        try:
            raw = base64.b64decode(item[":serialized:"].encode())
        except (ValueError, TypeError, AttributeError) as e:
            raise PolicyLoadError(
                f"expected base64 data for {key!r} in {where}, actual value: {e}; copy the checkpoint again"
            ) from None
        try:
            custom[key] = restricted_loads(raw, trusted=trusted)
            continue
        except UnsafeGlobal as e:
            problem = f"{e.module}.{e.name}"
        except Exception as e:  # noqa: BLE001 - old pickles fail in many ways (ImportError, TypeError, ...)
            problem = f"{type(e).__name__}: {e}"
        is_function = any(m.startswith("cloudpickle") for m, _ in pickle_globals(raw)) or item.get(
            ":type:", ""
        ).startswith("<class 'function")
        if (is_function or key in _SCHEDULES) and key not in _CRITICAL:
            if training:
                unresolved.append(key)
            else:
                custom[key] = 0.0 if key == "learning_rate" else _zero_schedule
                notes.append(f"{key}: replaced (schedule)")
        elif key in _CRITICAL:
            raise PolicyLoadError(
                f"expected {key!r} in {where} to hold only plain data, SB3 classes and spaces, actual value: it "
                f"refers to {problem}, which roa_gym does not unpickle; pass trusted=True if you trust the file"
            )
        else:
            custom[key] = None
            notes.append(f"{key}: dropped ({problem})")
    if algo in _OFF_POLICY and not training:
        custom["buffer_size"] = 1
        custom["optimize_memory_usage"] = False
    return custom, notes, unresolved


def load_sb3_zip(path: str | pathlib.Path, *, algo: str | None = None, trusted: bool = False) -> tuple[Any, str, list]:
    """Load an SB3 / sb3-contrib zip for prediction, without SB3 unpickling anything.

    Args:
        path: the ``.zip``.
        algo: optional algorithm hint (see :func:`detect_algo`).
        trusted: let the unpickler resolve any global (custom feature extractors); only for files you trust.

    Returns:
        (model, algorithm name, notes).
    """
    path = pathlib.Path(path)
    data = read_zip_data(path)
    algo = detect_algo(data, algo, where=str(path))
    custom, notes, _ = decode_entries(data, algo, str(path), trusted)
    cls = algo_class(algo)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = cls.load(path, device="cpu", custom_objects=custom, print_system_info=False)
        except PolicyLoadError:
            raise
        except Exception as e:  # noqa: BLE001 - SB3 raises many kinds for damaged / mismatched files
            msg = " ".join(str(e).split())[:300]
            raise PolicyLoadError(
                f"expected a loadable {algo} checkpoint at {path}, actual value: {type(e).__name__}: {msg}; "
                "check that it was saved by SB3 / sb3-contrib and copy it again"
            ) from None
    for w in caught:
        text = " ".join(str(w.message).split())
        notes.append(f"sb3: {text[:160]}")
    return model, algo, notes


def _single_frame_space(space: Any, n: int, axis: int) -> Any:
    """Space of one frame inside an SB3 ``VecFrameStack`` space (which repeats bounds ``n`` times)."""
    from gymnasium import spaces

    if n <= 1 or not isinstance(space, spaces.Box):
        return space
    size = space.shape[axis]
    if size % n:
        raise PolicyLoadError(
            f"expected an observation axis divisible by frame_stack={n}, actual value: shape {space.shape}; "
            "fix frame_stack in the agent's config"
        )
    idx = np.arange(0, size, n)
    return spaces.Box(np.take(space.low, idx, axis=axis), np.take(space.high, idx, axis=axis), dtype=space.dtype)


class SB3Policy(Policy):
    """An SB3 / sb3-contrib model behind :class:`Policy` (``act`` is ``model.predict(..., deterministic=True)``).

    Recurrent policies (RecurrentPPO) keep their LSTM state between ``act`` calls, with SB3's episode-start
    semantics: the first call after :meth:`reset` (or after a change of batch size) passes
    ``episode_start=True`` for every entry, which zeroes the state, and later calls pass False.
    """

    def __init__(self, model: Any, *, algo: str, frame_stack: int = 1, stack_axis: int = -1,
                 observation_space: Any = None, **kw: Any):
        """``kw``: :class:`Policy`'s other keywords (source, sha256, normalizer, frame_pad, card, notes); the spaces
        come from the model (``observation_space``: the env's single frame, when the model's stacks frames)."""
        model_space = model.observation_space
        single = observation_space if observation_space is not None else _single_frame_space(
            model_space, int(frame_stack), stack_axis)
        super().__init__(observation_space=single, action_space=model.action_space, frame_stack=frame_stack,
                         stack_axis=stack_axis, model_observation_space=model_space, **kw)
        self.model = model
        self.algo = algo
        self._recurrent = algo == "RecurrentPPO"
        self._rstate: Any = None
        self._rbatch = -1
        self._forward: Any = None  # the direct forward of :meth:`_direct`, built on first use (False: none)

    @property
    def differentiable(self) -> bool:  # noqa: D102
        from gymnasium import spaces

        return isinstance(self.action_space, spaces.Box) and not self._recurrent

    @property
    def stateful(self) -> bool:  # noqa: D102
        return self._recurrent or super().stateful

    def reset(self) -> None:  # noqa: D102
        super().reset()
        self._rstate, self._rbatch = None, -1

    def _act_model(self, obs: Any) -> np.ndarray:
        if self._recurrent:
            n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
            start = np.ones(n, dtype=bool) if (self._rstate is None or n != self._rbatch) else np.zeros(n, bool)
            if start.all():
                self._rstate = None
            actions, self._rstate = self.model.predict(obs, state=self._rstate, episode_start=start, deterministic=True)
            self._rbatch = n
            return actions
        if self._forward is None:
            self._forward = self._direct() or False
        if self._forward and isinstance(obs, np.ndarray):
            return self._forward(obs)
        actions, _ = self.model.predict(obs, deterministic=True)
        return actions

    def _direct(self) -> Any:
        """``predict(obs, deterministic=True)`` without its per-call overhead, for a vector observation: the same
        operations in the same order (float64 -> float32 tensor, the network, then ``unscale_action`` or the clip
        in numpy), so the same bits, under ``torch.inference_mode``; ``set_training_mode(False)`` (a walk over every
        module, most of a small MLP's call) only when the policy is in training mode. A SAC actor without gSDE
        skips the log-std head, which a deterministic action never reads (its action is ``tanh`` of the mean, as
        ``SquashedDiagGaussianDistribution.mode``). None where the observation is not a 1-D Box (images and dicts
        keep SB3's transposes and copies). Measured: ``evaluations/results/step_floor.md``."""
        import torch
        from gymnasium import spaces

        policy = self.model.policy
        space = policy.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            return None
        act_space = policy.action_space
        box = isinstance(act_space, spaces.Box)
        act_shape = tuple(act_space.shape or ())
        shape = tuple(space.shape)
        net = policy._predict
        try:
            from stable_baselines3.common.distributions import StateDependentNoiseDistribution
            from stable_baselines3.common.torch_layers import FlattenExtractor
            from stable_baselines3.sac.policies import Actor

            actor = getattr(policy, "actor", None)
            # the deterministic action is tanh of the mean without gSDE (SquashedDiagGaussianDistribution.mode) and
            # with it (StateDependentNoiseDistribution.mode: its TanhBijector of the mean)
            squashed = type(actor) is Actor and (not actor.use_sde or (
                type(actor.action_dist) is StateDependentNoiseDistribution and actor.action_dist.bijector is not None))
            if (type(actor) is Actor and squashed and type(actor.features_extractor) is FlattenExtractor
                    and policy.squash_output):
                mean = _functional(actor.latent_pi, actor.mu) or (lambda x: actor.mu(actor.latent_pi(x)))

                def net(x: Any, deterministic: bool = True) -> Any:
                    return torch.tanh(mean(x))
            net = _actor_critic_net(policy, box, cpu=policy.device.type == "cpu") or net
        except ImportError:  # pragma: no cover
            pass

        device = policy.device  # a walk over the parameters each time it is read: once

        cpu = device.type == "cpu"
        squash = bool(policy.squash_output)
        if box:
            low, high = act_space.low, act_space.high
            span = high - low
        direct = net is not policy._predict
        batch_shape = (-1, *shape)

        def forward(obs: np.ndarray) -> np.ndarray:
            if policy.training:
                policy.set_training_mode(False)
            obs = np.asarray(obs).reshape(batch_shape)
            if direct:  # float32 in numpy: the same rounding as predict's float64 tensor's .float(), one op fewer
                obs = obs.astype(np.float32, copy=False)
            if cpu and obs.flags.writeable and obs.flags.c_contiguous:
                x = torch.from_numpy(obs)  # the same tensor as as_tensor's, at a third of its 13 us on 5 rows
            else:
                x = torch.as_tensor(obs, device=device)
            with torch.inference_mode():
                actions = net(x, deterministic=True)
            actions = (actions.numpy() if cpu else actions.cpu().numpy()).reshape((-1, *act_shape))
            if box and squash:  # BasePolicy.unscale_action, its high - low computed once (the same value)
                return low + (0.5 * (actions + 1.0) * span)
            if box:
                return np.clip(actions, low, high)
            return actions

        return forward

    def torch_act(self, obs: Any) -> Any:
        """Differentiable deterministic action: normalisation op, actor, then unsquash or clip as ``predict``.

        Args:
            obs: torch tensor (B, *model_obs_shape), any float dtype; the network runs in float32 (as
                ``predict``) and the result comes back in ``obs.dtype``.

        Returns:
            (B, *action_shape) tensor. Clipping (PPO / A2C Gaussian means) has zero gradient outside the bounds.
        """
        if not self.differentiable:
            return super().torch_act(obs)
        import torch

        policy = self.model.policy
        policy.set_training_mode(False)
        dtype = obs.dtype if not isinstance(obs, dict) else next(iter(obs.values())).dtype
        x = self.normalizer.torch(obs) if self.normalizer is not None else obs
        x = {k: v.float() for k, v in x.items()} if isinstance(x, dict) else x.float()
        ms = tuple(getattr(self.model_observation_space, "shape", ()) or ())
        if not isinstance(x, dict) and len(ms) == 3 and tuple(x.shape[1:]) == (ms[1], ms[2], ms[0]) != ms:
            x = x.permute(0, 3, 1, 2)  # channel-last images, transposed as predict does (VecTransposeImage)
        a = policy._predict(x, deterministic=True)
        low = torch.as_tensor(self.action_space.low, dtype=a.dtype, device=a.device)
        high = torch.as_tensor(self.action_space.high, dtype=a.dtype, device=a.device)
        a = a.reshape((-1, *self.action_space.shape))
        if policy.squash_output:
            a = low + 0.5 * (a + 1.0) * (high - low)
        else:
            a = torch.maximum(torch.minimum(a, high), low)
        return a.to(dtype)


def sb3_policy_from_zip(
    path: str | pathlib.Path,
    *,
    algo: str | None = None,
    normalizer: ObsNormalizer | None = None,
    frame_stack: int = 1,
    frame_pad: str = "zero",
    stack_axis: int = -1,
    card: Any = None,
    trusted: bool = False,
    source: str | None = None,
) -> SB3Policy:
    """Load a zip into an :class:`SB3Policy` with the given observation pipeline."""
    path = pathlib.Path(path)
    model, algo, notes = load_sb3_zip(path, algo=algo, trusted=trusted)
    # evaluation only: no parameter gradients (autodiff attacks differentiate w.r.t. observations)
    model.policy.requires_grad_(False)
    return SB3Policy(model, algo=algo, source=source or str(path), sha256=file_sha256(path), normalizer=normalizer,
                     frame_stack=frame_stack, frame_pad=frame_pad, stack_axis=stack_axis, card=card,
                     notes=tuple(notes))


#: Top-two logits closer than this (relative to 1 + |top|) take the categorical's own steps to the argmax: float32
#: rounding in them is about 1e-7 relative, so a margin of 1e-4 can neither tie nor invert.
_TIE_RTOL = 1e-4


def _functional(*modules: Any) -> Any:
    """``x -> modules[-1](...modules[0](x))`` as the functional calls the modules' own ``forward`` makes, in the same
    order on the same parameters (so the same bits), without ``nn.Module.__call__``'s hooks and dispatch: 3-5 us a
    module, a third of a small MLP's forward on a 64-row batch. For ``Sequential`` chains of ``Linear``, ``ReLU``,
    ``Tanh``, ``Hardtanh``, ``Identity`` (the SB3 MLPs); None for anything else, or a module with hooks. The
    parameters are the modules' own tensors, so training in place (an optimizer step, ``load_state_dict``) is seen."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    ops: list[Any] = []

    def walk(m: Any) -> bool:
        if m._forward_hooks or m._forward_pre_hooks:
            return False
        t = type(m)
        if t is nn.Sequential:
            return all(walk(c) for c in m)
        if t is nn.Linear:
            w, b = m.weight, m.bias
            ops.append(lambda x: F.linear(x, w, b))
        elif t is nn.ReLU:
            ops.append((lambda x: F.relu(x, inplace=True)) if m.inplace else torch.relu)
        elif t is nn.Tanh:
            ops.append(torch.tanh)
        elif t is nn.Hardtanh:
            lo, hi, inplace = m.min_val, m.max_val, m.inplace
            ops.append(lambda x: F.hardtanh(x, lo, hi, inplace))
        elif t is not nn.Identity:
            return False
        return True

    if not all(walk(m) for m in modules):
        return None

    def chain(x: Any) -> Any:
        for op in ops:
            x = op(x)
        return x

    return chain


#: Batches of at most this many logits take :func:`_clear_argmax`'s Python path: a dozen numpy calls on a few rows
#: cost more than reading them as floats.
_SMALL_LOGITS = 64


def _clear_argmax(lg: np.ndarray) -> np.ndarray | None:
    """The argmax of each row of ``lg`` (B, n) where every row's top two are apart by more than ``_TIE_RTOL`` (relative
    to 1 + |top|); None where some row is within it (a near-tie, for the categorical's own steps)."""
    if lg.size > _SMALL_LOGITS:
        top2 = np.partition(lg, lg.shape[1] - 2, axis=1)[:, -2:]
        if bool(np.all(top2[:, 1] - top2[:, 0] > _TIE_RTOL * (1.0 + np.abs(top2[:, 1])))):
            return lg.argmax(axis=1)
        return None
    out = []
    for row in lg.tolist():
        i = max(range(len(row)), key=row.__getitem__)  # the first of the largest, as numpy's argmax
        top = row[i]
        if not top - max(row[:i] + row[i + 1:]) > _TIE_RTOL * (1.0 + abs(top)):
            return None
        out.append(i)
    return np.array(out, dtype=np.intp)


def _actor_critic_net(policy: Any, box: bool, *, cpu: bool = False) -> Any:
    """The deterministic action of an SB3 ``ActorCriticPolicy`` (PPO, A2C, TRPO) without building its distribution:
    the mean (``DiagGaussianDistribution.mode``) for a Box, else the argmax of the categorical's probabilities (the
    logits normalised by their logsumexp, then softmax: ``torch.distributions.Categorical``'s own steps), so the same
    bits; with gSDE the mean too (``StateDependentNoiseDistribution.mode``, tanh of it where the distribution squashes).
    None for anything else (other distributions, other feature extractors)."""
    import torch
    from stable_baselines3.common.distributions import (
        CategoricalDistribution,
        DiagGaussianDistribution,
        StateDependentNoiseDistribution,
    )
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor

    if not isinstance(policy, ActorCriticPolicy) or type(policy).__name__ not in ("ActorCriticPolicy", "MlpPolicy"):
        return None
    if type(policy.pi_features_extractor) is not FlattenExtractor:
        return None
    dist = type(policy.action_dist)
    ext, head = policy.mlp_extractor, policy.action_net
    # MlpExtractor.forward_actor is its policy_net on the features (the flatten of a 1-D observation is the identity)
    chain = _functional(ext.policy_net, head) if type(ext) is MlpExtractor else None
    if chain is None:
        def chain(x: Any) -> Any:
            return head(ext.forward_actor(x))
    sde = dist is StateDependentNoiseDistribution and policy.use_sde
    if box and (dist is DiagGaussianDistribution and not policy.use_sde or sde):
        tanh = sde and policy.action_dist.bijector is not None  # StateDependentNoiseDistribution.mode

        def net(x: Any, deterministic: bool = True) -> Any:
            mean = chain(x)
            return torch.tanh(mean) if tanh else mean

        return net
    if not box and dist is CategoricalDistribution:
        def net(x: Any, deterministic: bool = True) -> Any:
            logits = chain(x)
            if logits.shape[-1] > 1:
                # Every step from the logits to the probabilities (subtracting their logsumexp, softmax) keeps their
                # order or makes a tie, never inverts it, and argmax takes the first of a tie. Where the top two
                # logits of every row are apart by far more than those steps' rounding, the probabilities' argmax is
                # the logits'; only a near-tie needs the distribution's own arithmetic. On a CPU the check runs in
                # numpy on the logits' own memory (a handful of torch calls cost about 100 us, as much as the MLP).
                if cpu:
                    clear = _clear_argmax(logits.numpy())
                    if clear is not None:
                        return torch.from_numpy(clear)
                else:
                    top = torch.topk(logits, 2, dim=-1).values
                    if bool(torch.all(top[:, 0] - top[:, 1] > _TIE_RTOL * (1.0 + top[:, 0].abs()))):
                        return torch.argmax(logits, dim=1)
            logits = logits - logits.logsumexp(dim=-1, keepdim=True)
            return torch.argmax(torch.nn.functional.softmax(logits, dim=-1), dim=1)

        return net
    return None
