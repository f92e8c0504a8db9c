"""Load any trained policy as one deterministic, batched black box: :func:`load_policy` -> :class:`Policy`.

Sources :func:`load_policy` takes:

- an SB3 / sb3-contrib ``.zip`` (SAC, TD3, DDPG, PPO, A2C, DQN, TQC, TRPO, ARS, QRDQN, CrossQ, RecurrentPPO,
  MaskablePPO); the algorithm is read from the zip (see :mod:`roa_gym.policies.sb3`). A zip inside an rl-zoo
  run folder is loaded as that run (with its normalisation);
- an rl-zoo run folder ``<algo>/<EnvId>_1/`` (``config.yml`` read by a safe YAML loader, ``vecnormalize.pkl``
  obs statistics frozen, ``frame_stack`` applied, ``env_wrapper`` refused);
- an agent bundle folder or its ``agent.toml`` (:mod:`roa_gym.bundles`): SB3 zip, TorchScript ``.pt`` or
  ``module:callable`` with the declared observation pipeline;
- a TorchScript file (``.pt`` / ``.ts``; spaces from ``env=``);
- an ONNX file (``.onnx``, run by onnxruntime; spaces from ``env=``; finite-difference gradients only: see
  :mod:`roa_gym.policies.onnx_policy`);
- a Hugging Face Hub address ``hf://ORG/REPO[@REVISION][/FILE]`` (downloaded into the hub client's cache; an
  rl-zoo hub repo loads as an rl-zoo run folder: see :mod:`roa_gym.policies.hub`);
- ``"pkg.module:callable"``: a function ``fn(obs_batch) -> actions``, a torch module, a Policy, or a zero-argument
  factory returning one of those;
- an in-memory SB3 model, torch module, Policy or callable;
- ``None``: an autonomous system (no action).

Example (``project_root()`` is the checkout; ``load_policy("agents/rl-zoo/sac/Pendulum-v1_1")`` from inside it):
    >>> import numpy as np
    >>> from roa_gym.policies import load_policy
    >>> from roa_gym.recipes import project_root
    >>> policy = load_policy(project_root() / "agents/rl-zoo/sac/Pendulum-v1_1")
    >>> obs_batch = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)   # (cos, sin, theta_dot)
    >>> a = policy.act(obs_batch); a.shape, bool(np.all(np.abs(a) <= 2.0))     # (B, 1) torques in [-2, 2]
    ((2, 1), True)
"""

from __future__ import annotations

import math
import os
import pathlib
import re
from typing import Any

from roa_gym.bundles import CARD_NAME, AgentCard, load_bundle, save_bundle
from roa_gym.errors import PolicyLoadError
from roa_gym.policies.base import AutonomousPolicy, Policy, describe_space, file_sha256, spaces_match
from roa_gym.policies.hub import fetch, is_hub_url
from roa_gym.policies.noise import ObservationNoise
from roa_gym.policies.onnx_policy import load_onnx
from roa_gym.policies.sb3 import canonical_algo, sb3_policy_from_zip
from roa_gym.policies.sources import (
    load_torchscript,
    load_zoo_files,
    load_zoo_run,
    resolve_callable,
    wrap_object,
    zoo_config,
    zoo_run_paths,
)
from roa_gym.preprocess import FrameStacker, ObsNormalizer, load_vecnormalize

__all__ = [
    "AgentCard",
    "AutonomousPolicy",
    "FrameStacker",
    "ObsNormalizer",
    "ObservationNoise",
    "Policy",
    "PolicyLoadError",
    "file_sha256",
    "load_bundle",
    "load_policy",
    "load_vecnormalize",
    "save_bundle",
]

_CALLABLE_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
_TORCHSCRIPT_SUFFIXES = (".pt", ".ts", ".pth", ".jit")


def _env_spaces(env: Any) -> tuple[Any, Any]:
    if env is None:
        return None, None
    try:
        from gymnasium import spaces
    except ImportError:  # pragma: no cover
        spaces = None
    if spaces is not None and isinstance(env, spaces.Space):
        return env, None
    if hasattr(env, "observation_space"):
        return env.observation_space, getattr(env, "action_space", None)
    if hasattr(env, "make_env"):  # a roa_gym Task
        e = env.make_env()
        try:
            return e.observation_space, e.action_space
        finally:
            e.close()
    raise PolicyLoadError(
        f"expected env to be a gymnasium Env, Space or roa_gym Task, actual value: {type(env).__name__}; pass the env"
    )


def _check_env(policy: Policy, env: Any) -> Policy:
    obs_space, act_space = _env_spaces(env)
    if obs_space is not None:
        if policy.observation_space is None:
            policy.observation_space = obs_space
            if policy.model_observation_space is None:
                policy.model_observation_space = obs_space
        elif not (
            spaces_match(policy.observation_space, obs_space) or spaces_match(policy.model_observation_space, obs_space)
        ):
            raise PolicyLoadError(
                f"expected an env observation space matching the policy's {describe_space(policy.observation_space)}"
                f", actual value: {describe_space(obs_space)}; evaluate the agent on the task it was trained on"
                + _trained_on(policy)
            )
    if act_space is not None:
        if policy.action_space is None and not isinstance(policy, AutonomousPolicy):
            policy.action_space = act_space
        elif policy.action_space is not None and not spaces_match(policy.action_space, act_space):
            raise PolicyLoadError(
                f"expected an env action space matching the policy's {describe_space(policy.action_space)}, "
                f"actual value: {describe_space(act_space)}; evaluate the agent on the task it was trained on"
                + _trained_on(policy)
            )
    return policy


def _trained_on(policy: Policy) -> str:
    """`` (its card names TASK: --task TASK)`` where the agent's model card or run folder says what it was trained
    on, else ""."""
    card = getattr(policy, "card", None)
    task = getattr(card, "task", None) or getattr(card, "env_id", None)
    return f" (its card names {task}: --task {task})" if task else ""


def _is_channel_transpose(declared, model_space) -> bool:
    """SB3 stores image policies channel-first (VecTransposeImage) and ``predict`` transposes channel-last
    frames itself: a bundle may declare the env's (H, W, C) space for a (C, H, W) checkpoint."""
    ds, ms = getattr(declared, "shape", None), getattr(model_space, "shape", None)
    return (ds is not None and ms is not None and len(ds) == 3 and len(ms) == 3
            and tuple(ds) == (ms[1], ms[2], ms[0]))


def _load_bundle_policy(path: pathlib.Path, env: Any, *, algo: str | None, trusted: bool) -> Policy:
    card = load_bundle(path)
    kind = (algo or card.algorithm).strip()
    if kind.lower() == "callable":
        obj = resolve_callable(card.checkpoint)
        policy = wrap_object(obj, source=card.checkpoint, card=card, env_spaces=_env_spaces(env))
        policy.card = card
        return policy
    if kind.lower() in ("torchscript", "torch"):
        return load_torchscript(card.checkpoint_path, card=card, env_spaces=_env_spaces(env))
    if kind.lower() == "onnx":
        return load_onnx(card.checkpoint_path, card=card, env_spaces=_env_spaces(env))
    name = canonical_algo(kind)
    policy = sb3_policy_from_zip(
        card.checkpoint_path,
        algo=name,
        normalizer=card.normalizer(),
        frame_stack=card.frame_stack,
        frame_pad=card.frame_pad,
        stack_axis=card.stack_axis,
        card=card,
        trusted=trusted,
        source=str(card.folder),
    )
    if card.observation_space() is not None and card.frame_stack == 1:
        declared = card.observation_space()
        if not (spaces_match(declared, policy.model_observation_space)
                or _is_channel_transpose(declared, policy.model_observation_space)):
            raise PolicyLoadError(
                f"expected the checkpoint's observation space to match agent.toml's "
                f"{describe_space(card.observation_space())}, actual value: "
                f"{describe_space(policy.model_observation_space)}; fix [spaces] in {card.folder / 'agent.toml'}"
            )
        if _is_channel_transpose(declared, policy.model_observation_space):
            policy.observation_space = declared  # the env emits (H, W, C); predict transposes
    return policy


def checkpoint_of(source: Any) -> tuple[pathlib.Path | None, Any]:
    """The checkpoint file a policy source loads (the file whose sha256 the loaded policy records) and its model
    card, without loading anything: the dispatch of :func:`load_policy`, for callers that need an agent's
    identity cheaply (a suite's "done?" test).

    Returns:
        ``(path, card)``: path None for a source without a file (None, ``module:callable``, in-memory objects, a
        bundle of algorithm ``callable``); card the bundle's :class:`~roa_gym.bundles.ModelCard` or None.

    Raises:
        PolicyLoadError: as :func:`load_policy` for a path that is no policy source.
    """
    if source is None or not isinstance(source, (str, os.PathLike)):
        return None, None
    if is_hub_url(source):
        path = fetch(source).path
        return checkpoint_of(path) if path.name == CARD_NAME else (path, None)  # a bundle: its checkpoint
    if isinstance(source, str) and _CALLABLE_SPEC.match(source) and not os.path.exists(source):
        return None, None
    path = pathlib.Path(source).expanduser()
    bundle = path if path.is_dir() and (path / CARD_NAME).is_file() else (path if path.suffix == ".toml" else None)
    if bundle is not None:
        card = load_bundle(bundle)
        if card.algorithm.strip().lower() == "callable":
            return None, card
        return card.checkpoint_path, card
    if path.is_dir():
        run = zoo_run_paths(path)
        if run is None:
            raise PolicyLoadError(f"expected an rl-zoo run folder (<EnvId>.zip and <EnvId>/config.yml) or an agent "
                                  f"bundle at {path}, actual value: neither; point at a checkpoint or its folder")
        return run[0], None
    if path.suffix in (".yml", ".yaml") and path.name == "config.yml":
        run = zoo_run_paths(path.parent.parent)
        return (run[0] if run is not None else None), None
    if not path.exists():
        raise PolicyLoadError(
            f"expected a policy file or folder at {path}, actual value: no such file or folder; check the path "
            "(SB3 .zip, rl-zoo run folder, agent bundle, TorchScript .pt, or pkg.mod:callable)"
        )
    return path, None


def load_policy(source: Any, env: Any = None, *, algo: str | None = None, trusted: bool = False) -> Policy:
    """Load a trained policy as a deterministic batched :class:`Policy`.

    Args:
        source: path (SB3 zip, rl-zoo run folder, agent bundle folder / ``agent.toml``, TorchScript file, ONNX
            file), a Hugging Face Hub address ``"hf://ORG/REPO[@REVISION][/FILE]"``, ``"pkg.mod:callable"``, an
            in-memory SB3 model / torch module / callable / Policy, or None (autonomous system).
        env: optional gymnasium Env, observation Space or roa_gym Task: its spaces are checked against the
            policy's (and fill them in for sources that do not declare spaces).
        algo: optional algorithm name; needed only to tell apart algorithms that share a checkpoint layout
            beyond what the zip records. Checked against the checkpoint.
        trusted: let the SB3 unpickler resolve any global (custom feature extractors / policies). Only for files
            you trust: an SB3 zip or pickle can then run arbitrary code.

    Returns:
        The policy (see :class:`Policy` for ``act``, ``torch_act``, ``reset`` and metadata).

    Raises:
        PolicyLoadError: one line naming the problem and the fix: missing file, corrupt / truncated zip,
            observation space mismatch, unknown algorithm, YAML tag that would run code, unreproducible
            env wrapper, unsafe pickle.
    """
    if source is None:
        _, act_space = _env_spaces(env)
        if act_space is not None and not (getattr(act_space, "shape", None) is not None
                                          and math.prod(act_space.shape) == 0 and not hasattr(act_space, "n")):
            raise PolicyLoadError(
                f"expected an env that takes no action for an autonomous run (no policy, --agent none): an action "
                f"space of shape (0,), as the cubic task's, actual value: its action space is "
                f"{describe_space(act_space)}; give a policy (--agent PATH)"
            )
        return _check_env(AutonomousPolicy(), env)
    if isinstance(source, Policy):
        return _check_env(source, env)
    if is_hub_url(source):
        return _check_env(_load_hub(source, env, algo=algo, trusted=trusted), env)
    if isinstance(source, str) and _CALLABLE_SPEC.match(source) and not os.path.exists(source):
        obj = resolve_callable(source)
        return _check_env(wrap_object(obj, source=source, env_spaces=_env_spaces(env)), env)
    if not isinstance(source, (str, os.PathLike)):
        return _check_env(
            wrap_object(source, source=f"<in-memory {type(source).__name__}>", env_spaces=_env_spaces(env)), env
        )

    path = pathlib.Path(source).expanduser()
    if not path.exists():
        raise PolicyLoadError(
            f"expected a policy file or folder at {path}, actual value: no such file or folder; check the path "
            "(SB3 .zip, rl-zoo run folder, agent bundle, TorchScript .pt, or pkg.mod:callable)"
        )

    if path.is_dir():
        if (path / CARD_NAME).is_file():
            policy = _load_bundle_policy(path, env, algo=algo, trusted=trusted)
        else:
            policy = load_zoo_run(path, algo=algo, trusted=trusted)
    elif path.suffix == ".toml":
        policy = _load_bundle_policy(path, env, algo=algo, trusted=trusted)
    elif path.suffix == ".zip":
        run = zoo_run_paths(path.parent)
        if run is not None and run[0].resolve() == path.resolve():
            policy = load_zoo_run(path.parent, algo=algo, trusted=trusted)
        else:
            policy = sb3_policy_from_zip(path, algo=algo, trusted=trusted)
    elif path.suffix in _TORCHSCRIPT_SUFFIXES:
        policy = load_torchscript(path, env_spaces=_env_spaces(env))
    elif path.suffix == ".onnx":
        policy = load_onnx(path, env_spaces=_env_spaces(env))
    elif path.suffix in (".yml", ".yaml") and path.name == "config.yml":
        policy = load_zoo_run(path.parent.parent, algo=algo, trusted=trusted)
    else:
        raise PolicyLoadError(
            f"expected an SB3 .zip, agent.toml, TorchScript .pt, ONNX .onnx or run folder, actual value: "
            f"{path.name!r}; point at a checkpoint or its folder"
        )
    return _check_env(policy, env)


def _hub_names(repo: str) -> tuple[str | None, str]:
    """(algorithm, env id) an rl-zoo hub repo's name gives: ``sb3/sac-Pendulum-v1`` -> ("sac", "Pendulum-v1")."""
    name = repo.split("/", 1)[1]
    algo, sep, env_id = name.partition("-")
    return (algo, env_id) if sep and env_id else (None, name)


def _load_hub(source: str, env: Any, *, algo: str | None, trusted: bool) -> Policy:
    """An ``hf://`` agent: fetched (:func:`roa_gym.policies.hub.fetch`), then loaded as the local file would be."""
    ck = fetch(source)
    path, side = ck.path, ck.side_files
    url = ck.url
    prov = ck.provenance()
    if path.name == CARD_NAME:  # a roa_gym agent bundle: its files lie in one snapshot folder of the cache
        policy = _load_bundle_policy(path.parent, env, algo=algo, trusted=trusted)
    elif path.suffix == ".zip" and "config.yml" in side:
        name_algo, name_env = _hub_names(ck.address.repo)
        _, run_args = zoo_config(side["config.yml"], side.get("args.yml"))
        env_id = str(run_args.get("env") or name_env)
        policy = load_zoo_files(
            path, side["config.yml"], args=side.get("args.yml"), vecnormalize=side.get("vec_normalize.pkl"),
            env_id=env_id, algo=algo or name_algo, algo_given=algo is not None, folder=path.parent, trusted=trusted,
            provenance={"source": "Hugging Face Hub (rl-zoo layout)", **prov}, normalize_name="vec_normalize.pkl",
            source=url)
        kwargs_file = side.get("env_kwargs.yml")
        env_kwargs = zoo_config(kwargs_file)[0] if kwargs_file is not None else {}
        if env_kwargs:
            policy.notes = (*policy.notes, f"env_kwargs.yml: {env_kwargs} (the task's env must be made with them)")
    elif path.suffix == ".zip":
        policy = sb3_policy_from_zip(path, algo=algo, trusted=trusted, source=url)
    elif path.suffix == ".onnx":
        policy = load_onnx(path, env_spaces=_env_spaces(env))
    elif path.suffix in _TORCHSCRIPT_SUFFIXES:
        policy = load_torchscript(path, env_spaces=_env_spaces(env))
    else:
        raise PolicyLoadError(
            f"expected an SB3 .zip, ONNX .onnx, TorchScript .pt or agent.toml on the hub, actual value: "
            f"{ck.filename!r} in {ck.address.repo}; name the checkpoint: hf://{ck.address.repo}/FILE")
    policy.source = url
    policy.provenance = {"hub": prov}
    return policy
