"""Non-SB3 sources and rl-zoo run folders: TorchScript, torch modules, ``module:callable``, zoo runs."""

from __future__ import annotations

import importlib
import inspect
import pathlib
import re
from typing import Any

import numpy as np

from roa_gym.bundles import AgentCard
from roa_gym.errors import PolicyLoadError
from roa_gym.policies.base import Policy, file_sha256
from roa_gym.policies.sb3 import SB3Policy, canonical_algo, sb3_policy_from_zip
from roa_gym.preprocess import ObsNormalizer, load_vecnormalize
from roa_gym.safe_pickle import load_zoo_yaml

_POSTPROCESS = ("clip", "unscale", "argmax", "none")


class TorchModulePolicy(Policy):
    """A torch module (TorchScript file or in-memory ``nn.Module``) mapping preprocessed obs to raw outputs.

    ``postprocess`` turns outputs into actions: ``"clip"`` to the Box bounds, ``"unscale"`` maps [-1, 1] to the
    bounds (a tanh-squashed actor), ``"argmax"`` picks a Discrete action from logits / Q-values, ``"none"``.
    """

    algo = "TorchScript"

    def __init__(self, module: Any, *, postprocess: str | None = None, algo: str = "TorchScript", **kw: Any):
        from gymnasium import spaces

        super().__init__(**kw)
        if postprocess is None:
            postprocess = "argmax" if isinstance(self.action_space, spaces.Discrete) else "clip"
        if postprocess not in _POSTPROCESS:
            raise PolicyLoadError(
                f"expected action.postprocess in {_POSTPROCESS}, actual value: {postprocess!r}; fix agent.toml"
            )
        if postprocess in ("clip", "unscale") and not isinstance(self.action_space, spaces.Box):
            raise PolicyLoadError(
                f"expected a Box action space for postprocess={postprocess!r}, actual value: "
                f'{self.action_space}; use postprocess = "argmax" for Discrete actions'
            )
        self.module = module.eval() if hasattr(module, "eval") else module
        self.postprocess = postprocess
        self.algo = algo
        try:
            self._dtype = next(iter(module.parameters())).dtype
        except (StopIteration, AttributeError, RuntimeError):
            import torch

            self._dtype = torch.float32

    @property
    def differentiable(self) -> bool:  # noqa: D102
        return self.postprocess != "argmax"

    def _post(self, out: Any) -> Any:
        import torch

        if self.postprocess == "argmax":
            return torch.argmax(out, dim=-1)
        if self.postprocess == "none":
            return out
        low = torch.as_tensor(self.action_space.low, dtype=out.dtype, device=out.device)
        high = torch.as_tensor(self.action_space.high, dtype=out.dtype, device=out.device)
        out = out.reshape((-1, *self.action_space.shape))
        if self.postprocess == "unscale":
            return low + 0.5 * (out + 1.0) * (high - low)
        return torch.maximum(torch.minimum(out, high), low)

    def _act_model(self, obs: Any) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs), dtype=self._dtype)
            return self._post(self.module(x)).cpu().numpy()

    def torch_act(self, obs: Any) -> Any:  # noqa: D102
        if not self.differentiable:
            return super().torch_act(obs)
        x = self.normalizer.torch(obs) if self.normalizer is not None else obs
        return self._post(self.module(x.to(self._dtype))).to(obs.dtype)


class CallablePolicy(Policy):
    """A Python function ``fn(obs_batch: np.ndarray) -> actions`` (batched, deterministic).

    If the function object has a ``torch_act`` attribute (a differentiable torch version), it is used for
    :meth:`torch_act`.
    """

    algo = "callable"

    def __init__(self, fn: Any, **kw: Any):
        super().__init__(**kw)
        self.fn = fn

    @property
    def differentiable(self) -> bool:  # noqa: D102
        return callable(getattr(self.fn, "torch_act", None))

    def _act_model(self, obs: Any) -> np.ndarray:
        return np.asarray(self.fn(obs))

    def torch_act(self, obs: Any) -> Any:  # noqa: D102
        if not self.differentiable:
            return super().torch_act(obs)
        x = self.normalizer.torch(obs) if self.normalizer is not None else obs
        return self.fn.torch_act(x)


def resolve_callable(spec: str) -> Any:
    """Import ``"pkg.mod:attr.sub"``; a zero-argument factory is called (its result is the policy).

    Raises:
        PolicyLoadError: the module or attribute does not exist.
    """
    mod_name, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as e:
        raise PolicyLoadError(
            f"expected an importable module in {spec!r}, actual value: {type(e).__name__}: {e}; "
            "install it or add it to PYTHONPATH"
        ) from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise PolicyLoadError(
                f"expected {mod_name} to define {attr!r}, actual value: no attribute {part!r}; fix the spec"
            )
        obj = getattr(obj, part)
    if inspect.isfunction(obj) or inspect.ismethod(obj):
        try:
            required = [
                p
                for p in inspect.signature(obj).parameters.values()
                if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
            ]
        except (TypeError, ValueError):
            required = [None]
        if not required:
            obj = obj()
    if not callable(obj) and not isinstance(obj, Policy):
        raise PolicyLoadError(f"expected a callable at {spec!r}, actual value: {type(obj).__name__}")
    return obj


def wrap_object(obj: Any, *, source: str, card: Any = None, env_spaces: tuple = (None, None)) -> Policy:
    """A Policy from an in-memory object: Policy, SB3 model, torch module or plain callable."""
    if isinstance(obj, Policy):
        return obj
    obs_space = env_spaces[0] if card is None or card.observation_space() is None else card.observation_space()
    act_space = env_spaces[1] if card is None or card.action_space() is None else card.action_space()
    common = dict(
        observation_space=obs_space or getattr(obj, "observation_space", None),
        action_space=act_space or getattr(obj, "action_space", None),
        source=source,
        normalizer=card.normalizer() if card is not None else None,
        frame_stack=card.frame_stack if card is not None else 1,
        frame_pad=card.frame_pad if card is not None else "zero",
        stack_axis=card.stack_axis if card is not None else -1,
        card=card,
    )
    try:
        from stable_baselines3.common.base_class import BaseAlgorithm
    except ImportError:  # pragma: no cover
        BaseAlgorithm = None  # noqa: N806
    if BaseAlgorithm is not None and isinstance(obj, BaseAlgorithm):
        venv = obj.get_vec_normalize_env()
        norm = ObsNormalizer.from_vecnormalize(venv) if venv is not None else common["normalizer"]
        return SB3Policy(
            obj,
            algo=canonical_algo(type(obj).__name__),
            source=source,
            normalizer=norm,
            frame_stack=common["frame_stack"],
            frame_pad=common["frame_pad"],
            stack_axis=common["stack_axis"],
            card=card,
        )
    try:
        import torch

        is_module = isinstance(obj, torch.nn.Module)
    except ImportError:  # pragma: no cover
        is_module = False
    if is_module:
        if common["action_space"] is None:
            raise PolicyLoadError(
                f"expected the action space of torch module {source}, actual value: unknown; pass env= or "
                "ship it as an agent bundle with [spaces]"
            )
        post = card.action.get("postprocess") if card is not None else None
        return TorchModulePolicy(obj, postprocess=post, algo="TorchScript", **common)
    if callable(obj):
        return CallablePolicy(obj, **common)
    raise PolicyLoadError(
        f"expected a Policy, SB3 model, torch module or callable, actual value: {type(obj).__name__}; "
        "see roa_gym.policies.load_policy for the accepted sources"
    )


def load_torchscript(path: pathlib.Path, *, card: Any = None, env_spaces: tuple = (None, None)) -> Policy:
    """A TorchScript file (``torch.jit.save``), with its pipeline and spaces from the bundle card (or env)."""
    import torch

    if not path.is_file():
        raise PolicyLoadError(f"expected a TorchScript file at {path}, actual value: no such file; check the path")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch >= 2.10 deprecates TorchScript
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError / ValueError for damaged archives
        msg = " ".join(str(e).split())[:200]
        raise PolicyLoadError(
            f"expected a TorchScript archive (torch.jit.save) at {path}, actual value: {type(e).__name__}: {msg}; "
            "save the model with torch.jit.save, or copy it again"
        ) from None
    for param in module.parameters():  # evaluation only: no parameter gradients
        param.requires_grad_(False)
    policy = wrap_object(
        module, source=str(card.folder) if card is not None else str(path), card=card, env_spaces=env_spaces
    )
    policy.sha256 = file_sha256(path)
    return policy


def _truthy(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() not in ("", "false", "0", "none", "no")
    return bool(v)


def zoo_run_paths(folder: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path, str] | None:
    """(zip, config folder, env id) of an rl-zoo run folder ``<algo>/<EnvId>_<n>/``, or None if it is not one."""
    env_id = re.sub(r"_\d+$", "", folder.name)
    zip_path = folder / f"{env_id}.zip"
    cfg = folder / env_id
    if zip_path.is_file() and (cfg / "config.yml").is_file():
        return zip_path, cfg, env_id
    zips = sorted(folder.glob("*.zip"))
    cfgs = sorted(p.parent for p in folder.glob("*/config.yml"))
    if len(cfgs) == 1 and zips:
        best = [z for z in zips if z.stem == cfgs[0].name] or [z for z in zips if z.stem == "best_model"] or zips
        return best[0], cfgs[0], cfgs[0].name
    return None


def load_zoo_run(folder: pathlib.Path, *, algo: str | None = None, trusted: bool = False) -> Policy:
    """Load an rl-zoo run folder: the zip, frozen ``vecnormalize.pkl``, ``frame_stack``; refuse ``env_wrapper``.

    Raises:
        PolicyLoadError: not a run folder, a wrapper roa_gym cannot reproduce, unsafe YAML tags, bad files.
    """
    found = zoo_run_paths(folder)
    if found is None:
        raise PolicyLoadError(
            f"expected an rl-zoo run folder <algo>/<EnvId>_1/ with <EnvId>.zip and <EnvId>/config.yml, or an agent "
            f"bundle with agent.toml, actual value: {folder} has neither; point at the run or bundle folder"
        )
    zip_path, cfg_dir, env_id = found
    args_path = cfg_dir / "args.yml"
    return load_zoo_files(
        zip_path, cfg_dir / "config.yml", args=args_path if args_path.is_file() else None,
        vecnormalize=cfg_dir / "vecnormalize.pkl" if (cfg_dir / "vecnormalize.pkl").is_file() else None,
        env_id=env_id, algo=algo or folder.parent.name, folder=folder, trusted=trusted,
        provenance={"source": "rl-zoo run folder", "path": str(folder)},
        normalize_name=f"{cfg_dir.name}/vecnormalize.pkl", algo_given=algo is not None,
    )


def zoo_config(config_path: pathlib.Path, args_path: pathlib.Path | None = None) -> tuple[dict, dict]:
    """An rl-zoo run's ``config.yml`` and ``args.yml`` (``{}`` where absent), read by the safe YAML loader."""
    config = load_zoo_yaml(config_path)
    args = load_zoo_yaml(args_path) if args_path is not None else {}
    return config, args


def load_zoo_files(
    zip_path: pathlib.Path,
    config_path: pathlib.Path,
    *,
    args: pathlib.Path | None = None,
    vecnormalize: pathlib.Path | None = None,
    env_id: str,
    algo: str | None = None,
    folder: pathlib.Path | None = None,
    trusted: bool = False,
    provenance: dict | None = None,
    normalize_name: str = "vecnormalize.pkl",
    algo_given: bool = False,
    source: str | None = None,
) -> Policy:
    """An rl-zoo run from its files, wherever they lie (a run folder's ``<EnvId>/`` layout, or an rl-zoo Hugging
    Face Hub repo's flat one, where the statistics are ``vec_normalize.pkl``): ``config.yml`` and ``args.yml`` by
    the safe YAML loader, the statistics frozen, ``frame_stack`` applied, ``env_wrapper`` refused.

    Args:
        algo: the algorithm as the run names it (its folder, the hub repo's prefix); checked against the zip only
            where ``algo_given`` (the caller's own), else a hint.
        folder: what the card names as the run's folder (default: the zip's).
        provenance: the card's ``[provenance]`` (where the files came from).

    Raises:
        PolicyLoadError: as :func:`load_zoo_run`.
    """
    config, run_args = zoo_config(config_path, args)
    wrapper = config.get("env_wrapper")
    if wrapper:
        raise PolicyLoadError(
            f"expected a zoo run without env_wrapper, actual value: env_wrapper = {wrapper!r} in "
            f"{config_path}, which roa_gym cannot reproduce; wrap the env yourself and load the .zip "
            "as an agent bundle"
        )
    for key in ("frame_stack",):
        if config.get(key) is not None and not isinstance(config.get(key), int):
            raise PolicyLoadError(
                f"expected an integer {key} in {config_path}, actual value: {config[key]!r}; fix the file"
            )
    frame_stack = int(config.get("frame_stack") or 1)
    normalizer = None
    if vecnormalize is not None:
        normalizer = load_vecnormalize(vecnormalize)
    elif _truthy(config.get("normalize", False)):
        raise PolicyLoadError(
            f"expected {normalize_name} beside {config_path} (config.yml says normalize = "
            f"{config.get('normalize')!r}), actual value: missing; copy {normalize_name} from the run"
        )
    hint = (algo if algo_given else None) or run_args.get("algo") or algo
    try:
        hint = canonical_algo(hint) if hint else None
    except PolicyLoadError:
        if algo_given:
            raise
        hint = None
    folder = pathlib.Path(folder) if folder is not None else zip_path.parent
    card = AgentCard(
        folder=folder.resolve(),
        name=f"{(hint or 'sb3').lower()}-{env_id}",
        task=env_id,
        env_id=env_id,
        algorithm=hint or "",
        checkpoint=zip_path.name,
        checkpoint_path=zip_path.resolve(),
        sha256=file_sha256(zip_path),
        observation={
            "mode": "state",
            "frame_stack": frame_stack,
            "frame_pad": "zero",
            "normalize": normalize_name if normalizer is not None else None,
        },
        spaces={},
        action={},
        training={
            "steps": config.get("n_timesteps"),
            "seed": run_args.get("seed"),
            "hyperparams": {k: v for k, v in config.items() if isinstance(v, (int, float, str, bool))},
        },
        evaluation={},
        provenance=dict(provenance or {}),
        raw={"config": config, "args": run_args},
    )
    policy = sb3_policy_from_zip(
        zip_path,
        algo=hint,
        normalizer=normalizer,
        frame_stack=frame_stack,
        frame_pad="zero",
        card=card,
        trusted=trusted,
        source=source or str(folder),
    )
    return policy
