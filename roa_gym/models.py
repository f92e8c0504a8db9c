"""A trainable SB3 model from any SB3 checkpoint :func:`~roa_gym.policies.load_policy` takes: :func:`load_model`.

``SAC.load("agents/rl-zoo/sac/Pendulum-v1_1/Pendulum-v1.zip")`` fails in SB3 with "No module named 'gym'": the zoo's
zips pickle old ``gym`` spaces and cloudpickled schedules. :func:`load_model` reads them through the same allow-list
unpickler as :func:`~roa_gym.policies.load_policy` (SB3 itself unpickles nothing) and gives back the model, ready
for ``model.learn(..., callback=ROACallback(...))``:

- the weights and the optimizers' state as saved;
- the hyper-parameters from the zip's plain data; a schedule pickled as a function (``learning_rate``, PPO's
  ``clip_range`` ...) is taken from ``overrides``, else from the rl-zoo ``config.yml`` beside the zip (``lin_3e-4``
  as the zoo's linear schedule), else refused with one line naming the keyword to pass;
- a zip of SB3 < 1.0 that trained once per episode (``train_freq = -1``, ``n_episodes_rollout = k``) trains with
  ``train_freq = (k, "episode")``, what the zoo's configs say today;
- the replay buffer is new and empty (SB3 keeps it out of the zip); its size is the saved ``buffer_size``;
- the env: the one given, else ``gym.make`` of the run's env id (an rl-zoo run, hub repo or bundle names it) with
  the run's ``env_kwargs``; with the run's VecNormalize (``vecnormalize.pkl``, the hub's ``vec_normalize.pkl``, an
  agent bundle's) around it, its statistics restored and updating as training goes on, as the zoo continues a run.

Example (``project_root()`` is the checkout)::

    >>> from roa_gym import ROACallback, load_model                                     # doctest: +SKIP
    >>> model = load_model(project_root() / "agents/rl-zoo/sac/Pendulum-v1_1")           # doctest: +SKIP
    >>> model.learn(2_000, callback=ROACallback("pendulum-v1", eval_freq=1_000))         # doctest: +SKIP
"""

from __future__ import annotations

import logging
import os
import pathlib
import re
import warnings
from typing import Any

from roa_gym.bundles import CARD_NAME, load_bundle
from roa_gym.errors import PolicyLoadError
from roa_gym.policies.hub import fetch, is_hub_url
from roa_gym.policies.sb3 import algo_class, decode_entries
from roa_gym.policies.sources import zoo_config, zoo_run_paths
from roa_gym.preprocess import read_vecnormalize
from roa_gym.safe_pickle import load_zoo_yaml
from roa_gym.sb3_zip import canonical_algo, detect_algo, read_zip_data
from roa_gym.tasks import ensure_env_registries

_log = logging.getLogger(__name__)
#: Schedules SB3's ``_setup_model`` rebuilds from plain hyper-parameters (learning_rate, exploration_*): never asked.
_REBUILT = {"lr_schedule", "exploration_schedule"}
_LIN = re.compile(r"^lin_([-+0-9.eE]+)$")


class _Run:
    """What a checkpoint source resolves to: the zip, its VecNormalize file, zoo config, env id and kwargs."""

    def __init__(self, zip_path: pathlib.Path, *, vecnormalize: pathlib.Path | None = None, config: dict | None = None,
                 env_id: str | None = None, env_kwargs: dict | None = None, algo: str | None = None,
                 normalizer: Any = None):
        self.zip_path = zip_path
        self.vecnormalize = vecnormalize
        self.config = config or {}
        self.env_id = env_id
        self.env_kwargs = env_kwargs or {}
        self.algo = algo
        self.normalizer = normalizer  # an agent bundle's inline statistics (roa_gym.preprocess.ObsNormalizer)


def _not_trainable(what: str) -> PolicyLoadError:
    return PolicyLoadError(
        f"expected an SB3 / sb3-contrib checkpoint to train (a .zip, an rl-zoo run folder, an agent bundle of an SB3 "
        f"algorithm, or hf://ORG/REPO of one), actual value: {what}; load it with load_policy to evaluate it")


def _zoo_dir_run(folder: pathlib.Path) -> _Run:
    found = zoo_run_paths(folder)
    if found is None:
        raise PolicyLoadError(
            f"expected an rl-zoo run folder <algo>/<EnvId>_1/ with <EnvId>.zip and <EnvId>/config.yml, or an agent "
            f"bundle with agent.toml, actual value: {folder} has neither; point at the run or bundle folder")
    zip_path, cfg_dir, env_id = found
    args = cfg_dir / "args.yml"
    config, run_args = zoo_config(cfg_dir / "config.yml", args if args.is_file() else None)
    pkl = cfg_dir / "vecnormalize.pkl"
    kwargs_file = cfg_dir / "env_kwargs.yml"
    env_kwargs = load_zoo_yaml(kwargs_file) if kwargs_file.is_file() else (run_args.get("env_kwargs") or {})
    return _Run(zip_path, vecnormalize=pkl if pkl.is_file() else None, config=config, env_id=env_id,
                env_kwargs=env_kwargs, algo=run_args.get("algo") or folder.parent.name)


def _resolve(source: Any) -> _Run:
    if not isinstance(source, (str, os.PathLike)):
        raise _not_trainable(f"a {type(source).__name__}")
    if is_hub_url(source):
        ck = fetch(str(source))
        if ck.path.name == CARD_NAME:  # an agent bundle on the hub: its snapshot folder is the bundle
            return _resolve(ck.path)
        if ck.path.suffix != ".zip":
            raise _not_trainable(f"{ck.filename} in {ck.address.repo}")
        side = ck.side_files
        config, run_args = ({}, {}) if "config.yml" not in side else zoo_config(side["config.yml"],
                                                                              side.get("args.yml"))
        name = ck.address.repo.split("/", 1)[1]
        algo, _, env_id = name.partition("-")
        env_kwargs = load_zoo_yaml(side["env_kwargs.yml"]) if "env_kwargs.yml" in side else {}
        return _Run(ck.path, vecnormalize=side.get("vec_normalize.pkl"), config=config,
                    env_id=run_args.get("env") or (env_id if "config.yml" in side else None),
                    env_kwargs=env_kwargs, algo=run_args.get("algo") or algo)
    path = pathlib.Path(source).expanduser()
    if not path.exists():
        raise PolicyLoadError(f"expected a checkpoint file or folder at {path}, actual value: no such file or "
                              "folder; check the path (SB3 .zip, rl-zoo run folder, agent bundle, hf://ORG/REPO)")
    if (path.is_dir() and (path / CARD_NAME).is_file()) or path.suffix == ".toml":
        card = load_bundle(path)
        try:
            algo = canonical_algo(card.algorithm)
        except PolicyLoadError:
            raise _not_trainable(f"the agent bundle {card.folder} of algorithm {card.algorithm!r}") from None
        norm = card.observation.get("normalize")
        pkl = card.folder / norm if isinstance(norm, str) and norm.endswith(".pkl") else None
        return _Run(card.checkpoint_path, vecnormalize=pkl, env_id=card.env_id, algo=algo,
                    normalizer=None if pkl is not None else card.normalizer())
    if path.is_dir():
        return _zoo_dir_run(path)
    if path.name == "config.yml":
        return _zoo_dir_run(path.parent.parent)
    if path.suffix == ".zip":
        run = zoo_run_paths(path.parent)
        if run is not None and run[0].resolve() == path.resolve():
            return _zoo_dir_run(path.parent)
        return _Run(path)
    raise _not_trainable(repr(path.name))


def _schedule_value(key: str, run: _Run, overrides: dict, where: str) -> Any:
    """A real value for a schedule the zip pickled as a function: ``overrides``, else the zoo config's."""
    from stable_baselines3.common.utils import LinearSchedule

    value = overrides.get(key, run.config.get(key))
    if isinstance(value, str):
        m = _LIN.match(value.strip())
        if m is None:
            raise PolicyLoadError(f"expected {key} in the run's config.yml as a number or lin_<number>, actual value: "
                                  f"{value!r}; pass load_model(..., {key}=...)")
        return LinearSchedule(float(m[1]), 0.0, 1.0)  # the zoo's linear_schedule: from the value down to 0
    if value is None:
        example = {"learning_rate": "3e-4", "clip_range": "0.2", "clip_range_vf": "None"}.get(key, "...")
        raise PolicyLoadError(
            f"expected a value for {key!r} to train {where}, actual value: the zip pickles it as a function (or "
            f"saves a learning rate of 0), and no config.yml beside it names one; pass "
            f"load_model(..., {key}={example})")
    return value


def _vecnormalize(venv: Any, run: _Run) -> Any:
    """``venv`` in a VecNormalize with the run's statistics, updating as training goes on."""
    import numpy as np
    from stable_baselines3.common.vec_env import VecNormalize

    if run.vecnormalize is not None:
        bag = read_vecnormalize(run.vecnormalize)
        if not hasattr(getattr(bag, "obs_rms", None), "mean"):  # None, or a dict observation's statistics
            raise PolicyLoadError(f"expected one obs_rms (mean, var) in the VecNormalize statistics of "
                                  f"{run.vecnormalize}, actual value: {type(getattr(bag, 'obs_rms', None)).__name__}; "
                                  "load_model trains on flat observations: point at that run's vecnormalize.pkl")
        vn = VecNormalize(venv, training=True, norm_obs=bool(getattr(bag, "norm_obs", True)),
                          norm_reward=bool(getattr(bag, "norm_reward", True)),
                          clip_obs=float(getattr(bag, "clip_obs", 10.0)),
                          clip_reward=float(getattr(bag, "clip_reward", 10.0)),
                          gamma=float(getattr(bag, "gamma", 0.99)),
                          epsilon=float(getattr(bag, "epsilon", 1e-8)))
        for name in ("obs_rms", "ret_rms"):
            src, dst = getattr(bag, name, None), getattr(vn, name, None)
            if hasattr(src, "mean") and dst is not None:
                dst.mean = np.asarray(src.mean, dtype=np.float64)
                dst.var = np.asarray(src.var, dtype=np.float64)
                dst.count = float(src.count)
        return vn
    norm = run.normalizer  # an agent bundle's inline statistics: observations only
    vn = VecNormalize(venv, training=True, norm_obs=True, norm_reward=False, clip_obs=float(norm.clip),
                      epsilon=float(norm.epsilon))
    vn.obs_rms.mean = np.asarray(norm.mean, dtype=np.float64)
    vn.obs_rms.var = np.asarray(norm.var, dtype=np.float64)
    vn.obs_rms.count = 1e4
    return vn


def _make_env(env: Any, run: _Run) -> Any:
    """The training VecEnv (or None: the model is loaded without one; ``model.set_env`` it before ``learn``)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

    if env is None and run.env_id:
        env_id, kwargs = str(run.env_id), dict(run.env_kwargs or {})
        ensure_env_registries(env_id)  # roa_gym/... and dm_control/... ids
        env = lambda: gym.make(env_id, **kwargs)  # noqa: E731
    elif isinstance(env, str):
        env_id = env
        ensure_env_registries(env_id)
        env = lambda: gym.make(env_id)  # noqa: E731
    elif env is not None and hasattr(env, "make_env") and not hasattr(env, "step"):  # a roa_gym Task
        env = env.make_env
    if env is None:
        if run.vecnormalize is not None or run.normalizer is not None:
            raise PolicyLoadError(f"expected env= to train {run.zip_path} (its observations are normalised, and the "
                                  "VecNormalize needs an env to wrap), actual value: none, and the checkpoint names no "
                                  "env id; pass load_model(..., env=ENV)")
        return None
    if isinstance(env, VecEnv):
        venv = env
    else:
        venv = DummyVecEnv([env if callable(env) and not hasattr(env, "step") else (lambda e=env: e)])
    if run.vecnormalize is not None or run.normalizer is not None:
        from stable_baselines3.common.vec_env import VecNormalize

        if not isinstance(venv, VecNormalize):
            venv = _vecnormalize(venv, run)
    return venv


def load_model(source: Any, env: Any = None, *, algo: str | None = None, trusted: bool = False, device: str = "cpu",
               **overrides: Any) -> Any:
    """A trainable SB3 / sb3-contrib model from a checkpoint (see the module docstring for what is restored).

    Args:
        source: an SB3 ``.zip``, an rl-zoo run folder (or the zip / ``config.yml`` in it), an agent bundle of an SB3
            algorithm, or ``hf://ORG/REPO[@REVISION][/FILE]`` of one.
        env: the training env: a gymnasium Env, a VecEnv, an env id, a roa_gym Task, or None (the run's env id, made
            with its env_kwargs; no env where the checkpoint names none: call ``model.set_env`` before ``learn``).
        algo: the algorithm, where the zip's policy class is shared (PPO / A2C / TRPO, TD3 / DDPG); checked.
        trusted: let the unpickler resolve any global (custom policies, schedules); only for files you trust.
        device: torch device of the model.
        **overrides: hyper-parameters set on the model as it loads (``learning_rate=1e-4``, ``clip_range=0.2``,
            ``buffer_size=100_000``, ``train_freq=(1, "episode")`` ...), over the checkpoint's.

    Returns:
        The SB3 model (``model.learn(..., callback=ROACallback(...))`` continues training it).

    Raises:
        PolicyLoadError: one line: not an SB3 checkpoint, an unsafe pickle, a schedule with no value to train with,
            a normalised run with no env.
    """
    run = _resolve(source)
    where = str(run.zip_path)
    data = read_zip_data(pathlib.Path(run.zip_path))
    hint = algo or run.algo
    try:
        hint = canonical_algo(hint) if hint else None
    except PolicyLoadError:
        if algo:
            raise
        hint = None
    name = detect_algo(data, hint, where=where)
    custom, notes, unresolved = decode_entries(data, name, where, trusted, training=True)
    lr = data.get("learning_rate")
    if isinstance(lr, (int, float)) and not isinstance(lr, bool) and lr <= 0 and "learning_rate" not in unresolved:
        unresolved.append("learning_rate")  # the zoo saves finished runs with learning_rate 0.0: nothing would learn
    for key in unresolved:
        if key in _REBUILT:
            custom[key] = None  # SB3's _setup_model makes it again from the plain hyper-parameters
            continue
        custom[key] = _schedule_value(key, run, overrides, where)
        notes.append(f"{key}: {custom[key]!r} (the zip's is a pickled function or 0)")
    train_freq, per_episode = data.get("train_freq"), data.get("n_episodes_rollout")
    if isinstance(train_freq, int) and train_freq < 1 and isinstance(per_episode, int) and per_episode > 0:
        custom["train_freq"] = (per_episode, "episode")  # SB3 < 1.0's train-once-per-episode, as SB3 2 spells it
        notes.append(f"train_freq: ({per_episode}, 'episode') (SB3 < 1.0's train_freq=-1, n_episodes_rollout="
                     f"{per_episode})")
    custom.update(overrides)
    venv = _make_env(env, run)
    for key in ("observation_space", "action_space") if venv is not None else ():
        saved, live = custom.get(key), getattr(venv, key)
        if (saved is not None and type(saved) is type(live) and getattr(saved, "shape", None) == live.shape
                and saved != live and getattr(saved, "dtype", None) == getattr(live, "dtype", None)):
            custom[key] = live  # e.g. CartPole's velocity bounds: float32 max in old gym, inf in gymnasium
            notes.append(f"{key}: the env's (the checkpoint's has the same shape, other bounds)")
    cls = algo_class(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = cls.load(run.zip_path, env=venv, device=device, custom_objects=custom, print_system_info=False)
        except PolicyLoadError:
            raise
        except Exception as e:  # noqa: BLE001 - SB3 raises many kinds for damaged / mismatched files
            msg = " ".join(str(e).split())[:300]
            raise PolicyLoadError(f"expected a loadable {name} checkpoint at {where} for training, actual value: "
                                  f"{type(e).__name__}: {msg}; check the env's spaces against the checkpoint's"
                                  ) from None
    notes += [f"sb3: {' '.join(str(w.message).split())[:160]}" for w in caught]
    for note in notes:
        _log.info("load_model %s: %s", where, note)
    return model


__all__ = ["load_model"]
