"""Observation pipeline of a trained agent: frozen VecNormalize statistics and frame stacking.

Order, as the rl-zoo trains: every raw observation is normalised first, then stacked
(``VecNormalize`` wraps the env, ``VecFrameStack`` wraps ``VecNormalize``).
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import numpy as np

from roa_gym.errors import PolicyLoadError
from roa_gym.safe_pickle import UnsafeGlobal, restricted_loads


@dataclasses.dataclass
class ObsNormalizer:
    """Frozen ``VecNormalize`` observation normalisation: ``clip((obs - mean) / sqrt(var + epsilon), -c, c)``.

    Reward normalisation is never applied (it does not change actions).

    Attributes:
        mean: running mean, an array, or a dict of arrays for dict observations.
        var: running variance, same structure as ``mean``.
        clip_obs: the clip bound c.
        epsilon: added to ``var`` before the square root.
        keys: for dict observations, the keys that are normalised (``norm_obs_keys``); None = all.
    """

    mean: Any
    var: Any
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    keys: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.mean, dict):
            self.mean = {k: np.asarray(v, dtype=np.float64) for k, v in self.mean.items()}
            self.var = {k: np.asarray(v, dtype=np.float64) for k, v in self.var.items()}
            if self.keys is None:
                self.keys = tuple(self.mean)
        else:
            self.mean = np.asarray(self.mean, dtype=np.float64)
            self.var = np.asarray(self.var, dtype=np.float64)
            if self.mean.shape != self.var.shape:
                raise PolicyLoadError(
                    f"expected normalisation mean and var of one shape, actual value: {self.mean.shape} vs "
                    f"{self.var.shape}; fix the agent's normalisation statistics"
                )
        self.clip_obs = float(self.clip_obs)
        self.epsilon = float(self.epsilon)

    @property
    def shape(self) -> tuple[int, ...] | None:
        """Shape of one normalised observation (None for dict observations)."""
        return None if isinstance(self.mean, dict) else tuple(self.mean.shape)

    def _one(self, obs: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
        # exactly VecNormalize._normalize_obs followed by .astype(np.float32), as VecNormalize.normalize_obs does
        return np.clip((obs - mean) / np.sqrt(var + self.epsilon), -self.clip_obs, self.clip_obs).astype(np.float32)

    def __call__(self, obs: Any) -> Any:
        """Normalise a batch (numpy), bit-identical to ``VecNormalize.normalize_obs``."""
        if isinstance(self.mean, dict):
            out = dict(obs)
            for k in self.keys or ():
                out[k] = self._one(np.asarray(obs[k]), self.mean[k], self.var[k])
            return out
        return self._one(np.asarray(obs), self.mean, self.var)

    def torch(self, obs: Any) -> Any:
        """The same map as a differentiable torch op (in the input's dtype; clipping has zero gradient outside)."""
        import torch

        def one(x, mean, var):
            m = torch.as_tensor(mean, dtype=x.dtype, device=x.device)
            s = torch.sqrt(torch.as_tensor(var, dtype=x.dtype, device=x.device) + self.epsilon)
            return torch.clamp((x - m) / s, -self.clip_obs, self.clip_obs)

        if isinstance(self.mean, dict):
            out = dict(obs)
            for k in self.keys or ():
                out[k] = one(obs[k], self.mean[k], self.var[k])
            return out
        return one(obs, self.mean, self.var)

    def to_dict(self) -> dict:
        """Plain-data form, as written into ``agent.toml`` (``[observation.normalize]``)."""
        if isinstance(self.mean, dict):
            return {
                "mean": {k: v.tolist() for k, v in self.mean.items()},
                "var": {k: v.tolist() for k, v in self.var.items()},
                "clip_obs": self.clip_obs,
                "epsilon": self.epsilon,
                "keys": list(self.keys or ()),
            }
        return {
            "mean": self.mean.tolist(),
            "var": self.var.tolist(),
            "clip_obs": self.clip_obs,
            "epsilon": self.epsilon,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "agent.toml") -> ObsNormalizer:
        """Inverse of :meth:`to_dict`."""
        missing = [k for k in ("mean", "var") if k not in d]
        if missing:
            raise PolicyLoadError(
                f"expected keys mean and var in [observation.normalize] of {where}, actual value: missing "
                f"{missing}; write them or point normalize at a vecnormalize.pkl"
            )
        keys = d.get("keys")
        return cls(d["mean"], d["var"], d.get("clip_obs", 10.0), d.get("epsilon", 1e-8), tuple(keys) if keys else None)

    @classmethod
    def from_vecnormalize(cls, vec_normalize: Any) -> ObsNormalizer | None:
        """From a live ``VecNormalize`` (or the state read from its pickle); None if it does not normalise obs."""
        get = vec_normalize.get if isinstance(vec_normalize, dict) else lambda k, d=None: getattr(vec_normalize, k, d)
        if not get("norm_obs", True):
            return None
        rms = get("obs_rms")
        if rms is None:
            raise PolicyLoadError(
                "expected obs_rms in the VecNormalize statistics, actual value: None; save them with "
                "VecNormalize.save() after training"
            )

        def stats(r):
            g = r.get if isinstance(r, dict) else lambda k, d=None: getattr(r, k, d)
            return g("mean"), g("var")

        if isinstance(rms, dict):
            mean, var = {}, {}
            for k, r in rms.items():
                mean[k], var[k] = stats(r)
            keys = get("norm_obs_keys")
            return cls(mean, var, get("clip_obs", 10.0), get("epsilon", 1e-8), tuple(keys) if keys else None)
        mean, var = stats(rms)
        return cls(mean, var, get("clip_obs", 10.0), get("epsilon", 1e-8))


class _StateBag:
    """Stand-in for VecNormalize / RunningMeanStd while unpickling: keeps the state as attributes, runs no code."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)


def read_vecnormalize(path: str | pathlib.Path) -> Any:
    """The state of a pickled ``VecNormalize`` (``vecnormalize.pkl``), read without running code from it: an
    object whose attributes are the pickle's (``obs_rms``, ``ret_rms`` with ``mean``/``var``/``count``,
    ``clip_obs``, ``gamma`` ...).

    The pickle is decoded by :class:`~roa_gym.safe_pickle.RestrictedUnpickler`, with the VecNormalize and
    RunningMeanStd classes replaced by plain state holders (so a missing ``gym`` module or a changed SB3
    does not matter, and no constructor or ``__setstate__`` of theirs runs).

    Raises:
        PolicyLoadError: missing / unreadable file, or a pickle referring to a global outside the allow-list.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"expected a vecnormalize.pkl at {path}, actual value: missing; copy it from the run")
    replace = {
        ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): _StateBag,
        ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): _StateBag,
    }
    try:
        obj = restricted_loads(path.read_bytes(), replace=replace)
    except UnsafeGlobal as e:
        raise PolicyLoadError(
            f"expected a VecNormalize pickle of arrays and spaces in {path}, actual value: it refers to "
            f"{e.module}.{e.name}, which roa_gym does not unpickle; re-save the statistics inline in agent.toml"
        ) from None
    except Exception as e:  # noqa: BLE001 - any decoding failure of a corrupt file
        raise PolicyLoadError(
            f"expected a readable vecnormalize.pkl at {path}, actual value: {type(e).__name__}: {e}; "
            "copy the file again from the run folder"
        ) from None
    if not isinstance(obj, _StateBag):
        raise PolicyLoadError(
            f"expected a pickled VecNormalize in {path}, actual value: {type(obj).__name__}; point at vecnormalize.pkl"
        )
    return obj


def load_vecnormalize(path: str | pathlib.Path) -> ObsNormalizer | None:
    """The observation statistics of a ``vecnormalize.pkl`` (:func:`read_vecnormalize`), as an
    :class:`ObsNormalizer`; None where it does not normalise observations.

    Raises:
        PolicyLoadError: missing / unreadable file, or a pickle referring to a global outside the allow-list.
    """
    return ObsNormalizer.from_vecnormalize(read_vecnormalize(path))


class FrameStacker:
    """Stacks the last ``n`` observations of a batch, as SB3's ``VecFrameStack`` (newest last).

    Args:
        n: number of frames.
        axis: stacking axis of one observation (-1 = last; SB3 stacks 1-D obs and channel-last images on the
            last axis, channel-first images on axis 0).
        padding: "zero" (``VecFrameStack``: zeros before the first frame) or "reset" (gymnasium's
            ``FrameStackObservation``: copies of the first frame).
    """

    def __init__(self, n: int, axis: int = -1, padding: str = "zero"):
        if int(n) < 1:
            raise PolicyLoadError(f"expected frame_stack >= 1, actual value: {n!r}; fix the agent's frame_stack")
        if padding not in ("zero", "reset"):
            raise PolicyLoadError(f'expected frame padding "zero" or "reset", actual value: {padding!r}')
        self.n, self.axis, self.padding = int(n), int(axis), padding
        self._buf: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the history: the next call starts a new episode for every batch entry."""
        self._buf = None

    def stacked_shape(self, frame_shape: tuple[int, ...]) -> tuple[int, ...]:
        """Shape of a stacked observation given one frame's shape."""
        shape = list(frame_shape)
        shape[self.axis] *= self.n
        return tuple(shape)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Push one batch of frames (B, ...) and return the stacked batch."""
        obs = np.asarray(obs)
        frames = np.moveaxis(obs, self.axis if self.axis < 0 else self.axis + 1, 1)  # (B, C, ...) along stack axis
        if self._buf is None or self._buf.shape[0] != obs.shape[0] or self._buf.shape[2:] != frames.shape[2:]:
            c = frames.shape[1]
            if self.padding == "zero":
                buf = np.zeros((obs.shape[0], c * self.n, *frames.shape[2:]), dtype=obs.dtype)
            else:
                buf = np.concatenate([frames] * self.n, axis=1)
            self._buf = buf
        c = frames.shape[1]
        self._buf = np.concatenate([self._buf[:, c:], frames], axis=1)
        return np.moveaxis(self._buf, 1, self.axis if self.axis < 0 else self.axis + 1).copy()
