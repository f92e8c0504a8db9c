"""Agent bundles: a folder with a checkpoint and an ``agent.toml`` model card.

An agent bundle is what roa_gym evaluates and ships. It holds everything needed to turn the env's
observations into the agent's actions exactly as in training, plus the facts a scorecard reports::

    agents/sac-pendulum/
        agent.toml        the model card (below)
        model.zip         the checkpoint: SB3 / sb3-contrib zip, or TorchScript model.pt

``agent.toml`` (format 1). Only ``algorithm`` and ``checkpoint`` are required::

    format = 1
    name = "sac-pendulum"
    task = "Pendulum-v1"              # roa_gym task (envs/*.toml or a built-in spec name)
    env_id = "Pendulum-v1"            # gymnasium id it was trained on
    algorithm = "SAC"                 # SB3 / sb3-contrib class name, "TorchScript", or "callable"
    checkpoint = "model.zip"          # relative to the folder ("pkg.mod:fn" when algorithm = "callable")
    sha256 = "9f2c..."                # of the checkpoint; checked on load

    [observation]
    mode = "state"                    # "state" | "pixels"
    frame_stack = 1                   # frames the network sees (1 = none)
    frame_pad = "zero"                # "zero" (SB3 VecFrameStack) | "reset" (gymnasium FrameStackObservation)
    stack_axis = -1                   # axis of one observation along which frames are stacked
    channel_order = "hwc"             # pixels: "hwc" | "chw", the order of the frames the policy is given
    normalize = "vecnormalize.pkl"    # EITHER a VecNormalize pickle in the folder (read by an allow-list
                                      # unpickler) OR the table below; omit both for no normalisation

    [observation.normalize]           # frozen VecNormalize statistics, inline (what save_bundle writes)
    mean = [0.1, -0.2, 0.05]
    var = [0.4, 0.3, 9.1]
    clip_obs = 10.0
    epsilon = 1e-8

    [spaces]                          # required for TorchScript; written for every bundle by save_bundle
    observation = { type = "Box", low = [-1.0, -1.0, -8.0], high = [1.0, 1.0, 8.0], dtype = "float32" }
    action = { type = "Box", low = [-2.0], high = [2.0], dtype = "float32" }   # or { type = "Discrete", n = 2 }

    [action]                          # TorchScript only: module output -> action
    postprocess = "clip"              # "clip" to the bounds | "unscale" ([-1, 1] -> bounds) | "argmax" | "none"

    [training]                        # free-form; these keys are conventional
    command = "roa-gym train agents/recipes/sac_pendulum.toml"
    steps = 20000
    seed = 0
    action_repeat = 4                 # present where the task holds actions: the rate the agent acts at

    [evaluation]
    mean_return = -152.3
    std_return = 81.0
    episodes = 10

    [provenance]
    source = "trained by roa_gym"
    license = "MIT"
    created_at = "2025-01-01T00:00:00+00:00"
    versions = { roa_gym = "0.1.0", stable_baselines3 = "2.9.2", torch = "2.13.0" }

Normalisation is applied before frame stacking (the rl-zoo order). ``agent.toml`` is read with ``tomllib``
(reading a card runs no code) and written with ``tomli_w``.

Example (an SB3 model is saved the same way, as ``model.zip`` with ``algorithm = "SAC"`` and so on):
    >>> import os, tempfile, gymnasium as gym, torch
    >>> from roa_gym.bundles import save_bundle, load_bundle
    >>> env = gym.make("Pendulum-v1")
    >>> folder = save_bundle(os.path.join(tempfile.mkdtemp(), "linear-pendulum"), torch.nn.Linear(3, 1),
    ...                      task="Pendulum-v1", observation_space=env.observation_space,
    ...                      action_space=env.action_space, evaluation={"mean_return": -150.0, "episodes": 10})
    >>> card = load_bundle(folder); card.algorithm, card.checkpoint
    ('TorchScript', 'model.pt')
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import pathlib
import shutil
import sys
from typing import Any

import numpy as np
import tomli_w

from roa_gym.errors import PolicyLoadError, check_keys
from roa_gym.paths import file_sha256
from roa_gym.preprocess import ObsNormalizer, load_vecnormalize
from roa_gym.sb3_zip import canonical_algo, detect_algo, read_zip_data

CARD_NAME = "agent.toml"
FORMAT = 1

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


#: Keys of ``[observation]``, ``[spaces]``, ``[action]`` and an inline ``[observation.normalize]`` that the
#: loaders read (``[training]``, ``[evaluation]`` and ``[provenance]`` are free-form).
OBSERVATION_KEYS = ("mode", "frame_stack", "frame_pad", "stack_axis", "channel_order", "normalize")
SPACES_KEYS = ("observation", "action")
ACTION_KEYS = ("postprocess",)
NORMALIZE_KEYS = ("mean", "var", "clip_obs", "epsilon", "keys")


@dataclasses.dataclass(frozen=True)
class AgentCard:
    """A parsed ``agent.toml`` (see the module docstring for the format).

    Attributes:
        folder: the bundle folder.
        name, task, env_id, algorithm: as in the card (``algorithm`` as written).
        checkpoint: the ``checkpoint`` value as written.
        checkpoint_path: absolute path of the checkpoint file (None for ``algorithm = "callable"``).
        sha256: recorded checkpoint hash ("" if not recorded).
        observation, spaces, action, training, evaluation, provenance: the card's tables (dicts).
        raw: the whole parsed TOML.
    """

    folder: pathlib.Path
    name: str
    task: str | None
    env_id: str | None
    algorithm: str
    checkpoint: str
    checkpoint_path: pathlib.Path | None
    sha256: str
    observation: dict
    spaces: dict
    action: dict
    training: dict
    evaluation: dict
    provenance: dict
    raw: dict

    @property
    def frame_stack(self) -> int:
        """Frames the network sees (1 = none)."""
        return int(self.observation.get("frame_stack", 1) or 1)

    @property
    def frame_pad(self) -> str:
        """``"zero"`` or ``"reset"``."""
        return str(self.observation.get("frame_pad", "zero"))

    @property
    def stack_axis(self) -> int:
        """Stacking axis of one observation."""
        return int(self.observation.get("stack_axis", -1))

    def normalizer(self):
        """The frozen :class:`~roa_gym.preprocess.ObsNormalizer`, or None."""
        norm = self.observation.get("normalize")
        if norm is None or norm is False:
            return None
        if isinstance(norm, str):
            return load_vecnormalize(self.folder / norm)
        if isinstance(norm, dict):
            return ObsNormalizer.from_dict(norm, where=str(self.folder / CARD_NAME))
        raise PolicyLoadError(
            f"expected observation.normalize to be a file name or a table in {self.folder / CARD_NAME}, "
            f"actual value: {norm!r}; see roa_gym.bundles for the format"
        )

    def frames_differ(self, task: Any) -> list[str]:
        """Where ``task`` renders other frames than this pixel bundle was trained on: ``"key: trained X, task Y"``
        for each render or stacking setting its ``[training] task_pixels`` records that the task sets otherwise
        (settings the card does not record are not compared, except ``supersample``: a card without it was trained
        at the frame's own size). Empty for a state bundle, a state task or a card without ``task_pixels``.

        The same network on other frames is another closed loop (a finer render moves its reads), so
        :func:`roa_gym.evaluate.plan_evaluation` warns of it.
        """
        trained = self.training.get("task_pixels")
        if not isinstance(trained, dict) or getattr(task, "obs", "state") != "pixels":
            return []
        render = dict(getattr(task, "render", {}) or {})
        now = {**render, "frame_stack": getattr(task, "frame_stack", None),
               "frame_pad": getattr(task, "frame_pad", None)}
        keys = [k for k in trained if k in now] + (["supersample"] if "supersample" not in trained else [])
        return [f"{k}: trained {trained.get(k)}, task {now.get(k)}" for k in keys if trained.get(k) != now.get(k)]

    def observation_space(self):
        """The declared observation space, or None."""
        return space_from_dict(self.spaces.get("observation")) if self.spaces.get("observation") else None

    def action_space(self):
        """The declared action space, or None."""
        return space_from_dict(self.spaces.get("action")) if self.spaces.get("action") else None


# ------------------------------------------------------------------ spaces <-> plain data


def space_to_dict(space: Any) -> dict:
    """A gymnasium Box / Discrete / MultiDiscrete / MultiBinary / Dict space as TOML-able data."""
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        if low.size > 8 and np.all(low == low.flat[0]) and np.all(high == high.flat[0]):  # images: compact form
            return {
                "type": "Box",
                "shape": list(space.shape),
                "low": float(low.flat[0]),
                "high": float(high.flat[0]),
                "dtype": str(space.dtype),
            }
        return {
            "type": "Box",
            "low": np.asarray(space.low, dtype=np.float64).tolist(),
            "high": np.asarray(space.high, dtype=np.float64).tolist(),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": np.asarray(space.nvec).tolist()}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_dict(v) for k, v in space.spaces.items()}}
    raise PolicyLoadError(
        f"expected a Box, Discrete, MultiDiscrete, MultiBinary or Dict space, actual value: {space!r}; "
        "declare the spaces in agent.toml by hand"
    )


def space_from_dict(d: dict) -> Any:
    """Inverse of :func:`space_to_dict`. ``inf`` bounds may be written as TOML ``inf``."""
    from gymnasium import spaces

    kind = d.get("type") if isinstance(d, dict) else None
    try:
        if kind == "Box":
            dtype = np.dtype(d.get("dtype", "float32"))
            low, high = np.asarray(d["low"], dtype=np.float64), np.asarray(d["high"], dtype=np.float64)
            if "shape" in d:
                shape = tuple(d["shape"])
                low, high = np.broadcast_to(low, shape), np.broadcast_to(high, shape)
            return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)
        if kind == "Discrete":
            return spaces.Discrete(int(d["n"]), start=int(d.get("start", 0)))
        if kind == "MultiDiscrete":
            return spaces.MultiDiscrete(d["nvec"])
        if kind == "MultiBinary":
            return spaces.MultiBinary(d["n"])
        if kind == "Dict":
            return spaces.Dict({k: space_from_dict(v) for k, v in d["spaces"].items()})
    except (KeyError, TypeError, ValueError) as e:
        raise PolicyLoadError(f"expected a complete {kind} space in agent.toml, actual value: {d!r} ({e})") from None
    raise PolicyLoadError(
        f'expected a space table with type = "Box" | "Discrete" | "MultiDiscrete" | "MultiBinary" | "Dict", '
        f"actual value: {d!r}; fix [spaces] in agent.toml"
    )


# ------------------------------------------------------------------ TOML writing (tomllib only reads)


def _toml_data(v: Any) -> Any:
    """Card data as what tomli-w writes: numpy values as Python ones, paths as strings, and None left out
    (TOML has no null; a missing key reads back as the default)."""
    if isinstance(v, dict):
        return {str(k): _toml_data(x) for k, x in v.items() if x is not None}
    if isinstance(v, np.ndarray):
        return _toml_data(v.tolist())
    if isinstance(v, (list, tuple)):
        return [_toml_data(x) for x in v if x is not None]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, (str, pathlib.PurePath)):
        return str(v)
    raise PolicyLoadError(f"expected TOML-able data (str, number, bool, list, dict), actual value: {v!r}")


def dumps_toml(data: dict, header: str = "") -> str:
    """Serialise a card (nested dicts) to TOML with tomli-w, after an optional comment line ``header``."""
    text = tomli_w.dumps(_toml_data(data))
    return f"{header}\n{text}" if header else text


# ------------------------------------------------------------------ load / save


def card_path(path: str | os.PathLike) -> pathlib.Path:
    """``folder/agent.toml`` for a bundle folder, or the path itself if it names the card."""
    p = pathlib.Path(path)
    return p if p.name == CARD_NAME or p.suffix == ".toml" else p / CARD_NAME


def is_bundle(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a bundle folder (holding ``agent.toml``) or an ``agent.toml``."""
    p = pathlib.Path(path)
    return (p.is_dir() and (p / CARD_NAME).is_file()) or (p.is_file() and p.suffix == ".toml")


def load_bundle(path: str | os.PathLike, *, verify: bool = True) -> AgentCard:
    """Read an agent bundle's ``agent.toml``.

    Args:
        path: the bundle folder or its ``agent.toml``.
        verify: check the checkpoint exists and matches the recorded ``sha256``.

    Raises:
        PolicyLoadError: missing / unparsable card, missing keys, missing checkpoint, hash mismatch.
    """
    cp = card_path(path)
    if not cp.is_file():
        raise PolicyLoadError(
            f"expected an agent bundle with {CARD_NAME} at {pathlib.Path(path)}, actual value: no such file; "
            "create one with roa_gym.bundles.save_bundle"
        )
    try:
        raw = tomllib.loads(cp.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise PolicyLoadError(f"expected valid TOML in {cp}, actual value: {e}; fix the file") from None
    _check_card_keys(raw, cp)
    fmt = raw.get("format", FORMAT)
    if fmt != FORMAT:
        raise PolicyLoadError(f"expected agent.toml format = {FORMAT}, actual value: {fmt!r} in {cp}; upgrade roa_gym")
    missing = [k for k in ("algorithm", "checkpoint") if not raw.get(k)]
    if missing:
        raise PolicyLoadError(
            f"expected keys algorithm and checkpoint in {cp}, actual value: missing {missing}; "
            "see roa_gym.bundles for the format"
        )
    folder = cp.parent.resolve()
    algorithm = str(raw["algorithm"])
    checkpoint = str(raw["checkpoint"])
    ck_path = None if algorithm.lower() == "callable" else (folder / checkpoint)
    sha = str(raw.get("sha256", "") or "")
    if verify and ck_path is not None:
        if not ck_path.is_file():
            raise PolicyLoadError(
                f"expected the checkpoint {checkpoint!r} named in {cp}, actual value: no such file; "
                "copy the checkpoint into the bundle or fix checkpoint ="
            )
        if sha and file_sha256(ck_path) != sha:
            raise PolicyLoadError(
                f"expected checkpoint sha256 {sha[:12]}... as recorded in {cp}, actual value: "
                f"{file_sha256(ck_path)[:12]}...; the checkpoint changed: re-save the bundle or fix sha256 ="
            )
    obs = raw.get("observation", {}) or {}
    for key in ("observation", "spaces", "action", "training", "evaluation", "provenance"):
        if not isinstance(raw.get(key, {}), dict):
            raise PolicyLoadError(f"expected [{key}] to be a table in {cp}, actual value: {raw[key]!r}")
    return AgentCard(
        folder=folder,
        name=str(raw.get("name", folder.name)),
        task=raw.get("task"),
        env_id=raw.get("env_id"),
        algorithm=algorithm,
        checkpoint=checkpoint,
        checkpoint_path=ck_path,
        sha256=sha,
        observation=dict(obs),
        spaces=dict(raw.get("spaces", {}) or {}),
        action=dict(raw.get("action", {}) or {}),
        training=dict(raw.get("training", {}) or {}),
        evaluation=dict(raw.get("evaluation", {}) or {}),
        provenance=dict(raw.get("provenance", {}) or {}),
        raw=raw,
    )


def _check_card_keys(raw: dict, cp: pathlib.Path) -> None:
    """Refuse keys no loader reads (a typo such as ``frame_stak`` would silently mean 1)."""
    top = {"format"} | {f.name for f in dataclasses.fields(AgentCard)} - {"folder", "checkpoint_path", "raw"}
    check_keys(raw, top, where="the top level", file=cp, error=PolicyLoadError)
    for key, known in (("observation", OBSERVATION_KEYS), ("spaces", SPACES_KEYS), ("action", ACTION_KEYS)):
        check_keys(raw.get(key), known, where=f"[{key}]", file=cp, error=PolicyLoadError)
    norm = (raw.get("observation") or {}).get("normalize") if isinstance(raw.get("observation"), dict) else None
    check_keys(norm, NORMALIZE_KEYS, where="[observation.normalize]", file=cp, error=PolicyLoadError)


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": ".".join(map(str, sys.version_info[:3]))}
    for dist, key in (
        ("roa-gym", "roa_gym"),
        ("stable-baselines3", "stable_baselines3"),
        ("sb3-contrib", "sb3_contrib"),
        ("torch", "torch"),
        ("gymnasium", "gymnasium"),
    ):
        try:
            out[key] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def save_bundle(
    folder: str | os.PathLike,
    model: Any,
    *,
    task: str | None = None,
    env_id: str | None = None,
    algorithm: str | None = None,
    name: str | None = None,
    vecnormalize: Any = None,
    frame_stack: int = 1,
    frame_pad: str = "zero",
    stack_axis: int = -1,
    obs_mode: str = "state",
    channel_order: str | None = None,
    observation_space: Any = None,
    action_space: Any = None,
    postprocess: str | None = None,
    training: dict | None = None,
    evaluation: dict | None = None,
    provenance: dict | None = None,
    overwrite: bool = False,
) -> pathlib.Path:
    """Write an agent bundle: checkpoint + ``agent.toml``.

    Args:
        folder: bundle folder (created).
        model: an SB3 / sb3-contrib model (saved as ``model.zip``), a path to an SB3 ``.zip`` or a TorchScript
            ``.pt`` (copied), a ``torch.jit.ScriptModule`` / scriptable ``torch.nn.Module`` (saved as
            ``model.pt``), or a ``"pkg.mod:fn"`` string (``algorithm = "callable"``).
        task: roa_gym task name; env_id: gymnasium id (default: the task, or the SB3 model's env spec id).
        algorithm: name; detected for SB3 models / zips, ``"TorchScript"`` for modules.
        name: bundle name (default: the folder name).
        vecnormalize: observation normalisation: a ``VecNormalize`` (its frozen statistics are written inline),
            an ``ObsNormalizer``, a path to a ``vecnormalize.pkl`` (read safely, written inline), or None.
        frame_stack, frame_pad, stack_axis: frame stacking the network was trained with.
        obs_mode: ``"state"`` or ``"pixels"``; channel_order: ``"hwc"`` | ``"chw"`` for pixels.
        observation_space, action_space: gymnasium spaces; default from the SB3 model. Required for
            TorchScript and callables.
        postprocess: TorchScript output map (``"clip"`` default for Box, ``"argmax"`` for Discrete).
        training, evaluation, provenance: free-form tables (see the module docstring for the usual keys).
        overwrite: replace an existing bundle's card and checkpoint.

    Returns:
        Path of the written ``agent.toml``.

    Raises:
        PolicyLoadError: existing bundle without ``overwrite``, unsupported model, missing spaces.
    """
    folder = pathlib.Path(folder)
    cp = folder / CARD_NAME
    if cp.exists() and not overwrite:
        raise PolicyLoadError(
            f"expected no agent bundle at {folder}, actual value: {cp} exists; pass overwrite=True or pick "
            "another folder"
        )
    folder.mkdir(parents=True, exist_ok=True)
    checkpoint, algo = _write_checkpoint(folder, model, algorithm)
    if observation_space is None and hasattr(model, "observation_space") and not isinstance(model, (str, os.PathLike)):
        observation_space = model.observation_space
    if action_space is None and hasattr(model, "action_space") and not isinstance(model, (str, os.PathLike)):
        action_space = model.action_space
    if algo == "TorchScript" and (observation_space is None or action_space is None):
        raise PolicyLoadError(
            "expected observation_space and action_space for a TorchScript bundle, actual value: None; pass them "
            "to save_bundle"
        )
    if env_id is None:
        spec = getattr(getattr(model, "env", None), "envs", [None])[0] if hasattr(model, "env") else None
        env_id = getattr(getattr(spec, "spec", None), "id", None) or task

    observation: dict[str, Any] = {"mode": obs_mode, "frame_stack": int(frame_stack), "frame_pad": frame_pad}
    if int(stack_axis) != -1:
        observation["stack_axis"] = int(stack_axis)
    if channel_order:
        observation["channel_order"] = channel_order
    norm = _normalizer_of(vecnormalize)
    if norm is not None:
        observation["normalize"] = norm.to_dict()
    from gymnasium import spaces as gspaces

    card: dict[str, Any] = {
        "format": FORMAT,
        "name": name or folder.name,
        "task": task,
        "env_id": env_id,
        "algorithm": algo,
        "checkpoint": checkpoint,
        "sha256": "" if algo == "callable" else file_sha256(folder / checkpoint),
        "observation": observation,
    }
    sp = {}
    if observation_space is not None:
        sp["observation"] = space_to_dict(observation_space)
    if action_space is not None:
        sp["action"] = space_to_dict(action_space)
    if sp:
        card["spaces"] = sp
    if algo == "TorchScript":
        card["action"] = {
            "postprocess": postprocess or ("argmax" if isinstance(action_space, gspaces.Discrete) else "clip")
        }
    card["training"] = dict(training or {})
    card["evaluation"] = dict(evaluation or {})
    prov = {"created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    prov.update(provenance or {})
    prov.setdefault("versions", _versions())
    card["provenance"] = prov
    header = "# roa_gym agent bundle: model card. Format: see roa_gym/bundles.py"
    tmp = cp.with_suffix(".toml.tmp")
    tmp.write_text(dumps_toml(card, header), encoding="utf-8")
    os.replace(tmp, cp)
    return cp


def _normalizer_of(vecnormalize: Any):
    if vecnormalize is None:
        return None
    if isinstance(vecnormalize, ObsNormalizer):
        return vecnormalize
    if isinstance(vecnormalize, (str, os.PathLike)):
        return load_vecnormalize(vecnormalize)
    if hasattr(vecnormalize, "obs_rms"):
        return ObsNormalizer.from_vecnormalize(vecnormalize)
    raise PolicyLoadError(
        f"expected a VecNormalize, ObsNormalizer or vecnormalize.pkl path, actual value: {type(vecnormalize).__name__}"
    )


def _write_checkpoint(folder: pathlib.Path, model: Any, algorithm: str | None) -> tuple[str, str]:
    if isinstance(model, str) and ":" in model and not pathlib.Path(model).exists():
        return model, "callable"
    if isinstance(model, (str, os.PathLike)):
        src = pathlib.Path(model)
        if not src.is_file():
            raise PolicyLoadError(f"expected a checkpoint file at {src}, actual value: no such file; check the path")
        if src.suffix == ".zip":
            algo = detect_algo(read_zip_data(src), algorithm, where=str(src))
            dst = folder / "model.zip"
        else:
            algo, dst = "TorchScript", folder / "model.pt"
        if src.resolve() != dst.resolve():
            shutil.copyfile(src, dst)
        return dst.name, algo
    try:
        from stable_baselines3.common.base_class import BaseAlgorithm
    except ImportError:  # pragma: no cover
        BaseAlgorithm = ()  # noqa: N806
    if BaseAlgorithm and isinstance(model, BaseAlgorithm):
        model.save(folder / "model.zip")
        return "model.zip", canonical_algo(algorithm or type(model).__name__)
    import torch

    if isinstance(model, torch.nn.Module):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch >= 2.10 deprecates TorchScript
            script = model if isinstance(model, torch.jit.ScriptModule) else torch.jit.script(model)
            torch.jit.save(script, str(folder / "model.pt"))
        return "model.pt", "TorchScript"
    raise PolicyLoadError(
        f"expected an SB3 model, a checkpoint path, a torch module or 'pkg.mod:fn', actual value: "
        f"{type(model).__name__}; convert the policy to TorchScript (torch.jit.script)"
    )
