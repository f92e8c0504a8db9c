"""The one interface every loaded policy offers: :class:`Policy`."""

from __future__ import annotations

from typing import Any

import numpy as np

from roa_gym.errors import PolicyLoadError
from roa_gym.paths import file_sha256  # noqa: F401  (re-exported)
from roa_gym.preprocess import FrameStacker, ObsNormalizer


def _is_image_shape(shape: tuple[int, ...]) -> bool:
    return len(shape) == 3 and (shape[-1] in (1, 3, 4) or shape[0] in (1, 3, 4))


def spaces_match(expected: Any, actual: Any) -> bool:
    """Whether an env's observation space can feed a policy trained on ``expected`` (type, shape / n, keys).

    Channel-last vs channel-first images count as matching (SB3's ``predict`` transposes them).
    """
    from gymnasium import spaces

    if isinstance(expected, spaces.Dict):
        return (
            isinstance(actual, spaces.Dict)
            and set(expected.spaces) == set(actual.spaces)
            and all(spaces_match(expected[k], actual[k]) for k in expected.spaces)
        )
    if type(expected) is not type(actual):
        return False
    if isinstance(expected, spaces.Discrete):
        return int(expected.n) == int(actual.n)
    if isinstance(expected, spaces.MultiDiscrete):
        return np.array_equal(expected.nvec, actual.nvec)
    es, as_ = tuple(expected.shape or ()), tuple(actual.shape or ())
    if es == as_:
        return True
    return _is_image_shape(es) and as_ in ((es[1], es[2], es[0]), (es[2], es[0], es[1]))


def describe_space(space: Any) -> str:
    """Short text for error messages: ``Box(3,)``, ``Discrete(2)``."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return f"Discrete({int(space.n)})"
    if isinstance(space, spaces.Dict):
        return "Dict(" + ", ".join(f"{k}: {describe_space(v)}" for k, v in space.spaces.items()) + ")"
    if space is None:
        return "None"
    return f"{type(space).__name__}{tuple(space.shape)}"


class Policy:
    """A trained policy as a deterministic, batched black box.

    ``act(obs_batch) -> action_batch`` applies the agent's own observation pipeline (frozen VecNormalize
    statistics, frame stacking) and returns actions in the env's action space, clipped or unsquashed
    exactly as SB3's ``predict`` does.

    Statefulness: a policy with internal frame stacking (the env gives single frames) or a recurrent policy
    keeps history between calls. Call :meth:`reset` at the start of every batch of rollouts; the first
    ``act`` after it starts a new episode (zero padding / fresh LSTM state, ``episode_start=True``) for
    each batch entry. A change of batch size also starts new episodes. Stateless policies ignore ``reset``.

    Attributes:
        observation_space: the space ``act`` takes one observation from (what the env emits).
        action_space: the env's action space (None for an autonomous system).
        model_observation_space: the space the network sees (after frame stacking), where known.
        source: where it was loaded from (path, ``module:callable``, ``<in-memory ...>``).
        sha256: SHA-256 of the checkpoint file, ``""`` when there is no file.
        algo: algorithm name (``"SAC"``, ``"PPO"``, ``"TorchScript"``, ``"callable"``, ``"none"``).
        normalizer: the frozen :class:`ObsNormalizer`, or None.
        frame_stack: number of stacked frames (1 = none). frame_pad: ``"zero"`` or ``"reset"``.
        card: the :class:`roa_gym.bundles.AgentCard` it came with, or None.
        notes: what the loader replaced or worked around (e.g. ``"learning_rate: replaced (schedule)"``).
        provenance: where the checkpoint was fetched from, for the scorecard's ``provenance`` (a Hugging Face Hub
            download: ``{"hub": {"repo", "revision", "file", "sha256", ...}}``); ``{}`` for a local file.
    """

    algo: str = "unknown"

    def __init__(
        self,
        *,
        observation_space: Any,
        action_space: Any,
        source: str,
        sha256: str = "",
        normalizer: ObsNormalizer | None = None,
        frame_stack: int = 1,
        frame_pad: str = "zero",
        stack_axis: int = -1,
        model_observation_space: Any = None,
        card: Any = None,
        notes: tuple[str, ...] = (),
    ):
        self.observation_space = observation_space
        self.action_space = action_space
        self.model_observation_space = (
            model_observation_space if model_observation_space is not None else (observation_space)
        )
        self.source = str(source)
        self.sha256 = sha256
        self.normalizer = normalizer
        self.frame_stack = int(frame_stack)
        self.frame_pad = frame_pad
        self.card = card
        self.notes = tuple(notes)
        self.provenance: dict = {}
        self._stacker = FrameStacker(frame_stack, stack_axis, frame_pad) if int(frame_stack) > 1 else None

    # ------------------------------------------------------------------ public interface
    @property
    def differentiable(self) -> bool:
        """Whether :meth:`torch_act` exists for this policy."""
        return False

    @property
    def stateful(self) -> bool:
        """Whether ``act`` keeps history between calls (internal frame stack, recurrent state)."""
        return self._stacker is not None

    def reset(self) -> None:
        """Start new episodes: clear frame-stack history and recurrent state."""
        if self._stacker is not None:
            self._stacker.reset()

    def act(self, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
        """Deterministic actions for a batch of observations.

        Args:
            obs: (B, *obs_shape) array, or a dict of such arrays for dict observation spaces.

        Returns:
            (B, *action_shape) actions (B integers for Discrete).
        """
        return self._act_model(self._preprocess(obs))

    __call__ = act

    def torch_act(self, obs: Any) -> Any:
        """Differentiable actions for a torch batch of (model-level) observations.

        Raises:
            PolicyLoadError: where the policy has no differentiable path (discrete actions, recurrent, black-box).
        """
        raise PolicyLoadError(
            f"expected a policy with a differentiable torch path, actual value: {self.algo} from {self.source} "
            "has none; use a finite-difference gradient (grad='fd-central')"
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(algo={self.algo!r}, source={self.source!r}, "
            f"obs={describe_space(self.observation_space)}, "
            f"action={describe_space(self.action_space)}, normalize={self.normalizer is not None}, "
            f"frame_stack={self.frame_stack})"
        )

    # ------------------------------------------------------------------ helpers for subclasses
    def _batch_check(self, obs: Any) -> Any:
        from gymnasium import spaces

        space = self.observation_space
        if isinstance(space, spaces.Dict):
            if not isinstance(obs, dict):
                raise ValueError(f"expected a dict observation batch, actual value: {type(obs).__name__}")
            return {k: np.asarray(v) for k, v in obs.items()}
        obs = np.asarray(obs)
        if space is not None and getattr(space, "shape", None) is not None:
            shape = tuple(space.shape)
            model_shape = tuple(getattr(self.model_observation_space, "shape", ()) or ())
            ok = obs.shape[1:] in (shape, model_shape) or (
                _is_image_shape(shape) and obs.ndim == len(shape) + 1 and sorted(obs.shape[1:]) == sorted(shape)
            )
            if obs.ndim != len(shape) + 1 or not ok:
                raise ValueError(
                    f"expected an observation batch of shape (B, {', '.join(map(str, shape))}), actual value: "
                    f"shape {obs.shape}; add the batch axis (obs[None]) or check the env"
                )
        return obs

    def _preprocess(self, obs: Any) -> Any:
        obs = self._batch_check(obs)
        model_shape = tuple(getattr(self.model_observation_space, "shape", ()) or ())
        needs_stack = self._stacker is not None and isinstance(obs, np.ndarray) and obs.shape[1:] != model_shape
        if self.normalizer is not None:
            nshape = self.normalizer.shape
            if nshape is not None and tuple(obs.shape[1:]) != nshape:
                raise ValueError(
                    f"expected observations of shape {nshape} to normalise, actual value: {obs.shape[1:]}; give the "
                    "env's single frames and let the policy stack them"
                )
            obs = self.normalizer(obs)
        if needs_stack:
            obs = self._stacker(obs)
        return obs

    def _act_model(self, obs: Any) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class AutonomousPolicy(Policy):
    """No controller: ``act`` returns (B, 0) actions. ``load_policy(None)`` gives this (e.g. the cubic)."""

    algo = "none"

    def __init__(self):
        super().__init__(observation_space=None, action_space=None, source="none")

    @property
    def differentiable(self) -> bool:  # noqa: D102
        return True

    def act(self, obs: Any) -> np.ndarray:  # noqa: D102
        n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(np.asarray(obs))
        return np.zeros((n, 0), dtype=np.float32)

    __call__ = act

    def torch_act(self, obs: Any) -> Any:  # noqa: D102
        return obs.new_zeros((obs.shape[0], 0))
