"""Train an agent from a recipe file and write an agent bundle (checkpoint + agent.toml model card).

A recipe (``agents/recipes/*.toml``) is data: the task, the algorithm, its hyperparameters, the
budget, optional ROA-callback settings and where the bundle goes::

    [recipe]
    name = "sac-pendulum-yin-state"
    task = "pendulum-yin-state"          # roa_gym.tasks.load_task name or file
    algorithm = "SAC"                    # any SB3 / sb3-contrib algorithm, "SAC-DrQ", or "distill"
    total_timesteps = 20000
    seed = 0

    [train]                              # optional
    reset_half_width = [0.5, 1.0]        # training resets uniform in x_e +/- this (default: the env's)
    max_episode_steps = 200              # optional TimeLimit for training episodes
    state_cost = [0.2, 0.5, 0.05, 0.01]  # optional shaping: reward - sum_i w_i (x_i - x_e,i)^2 (training only)
    terminate_half_width = [1.0, 0.5]    # optional: end a training episode once |x - x_e| > this (any coordinate)
    n_eval_episodes = 10                 # episodes of the evaluation return on the model card

    [hyperparams]                        # keyword arguments of the algorithm's constructor
    learning_rate = 1e-3
    policy_kwargs = { net_arch = [64, 64] }

    [drq]                                # SAC-DrQ only: encoder, MLP and augmentation settings
    pad = 4

    [roa]                                # optional: ROACallback settings
    eval_freq = 5000
    budget = { restarts = 2, steps = 5, rtol = 0.05, n_check = 64 }

    [output]
    bundle = "agents/sac-pendulum-yin-state"

``train(recipe)`` returns the bundle folder. The CLI wires ``roa-gym train RECIPE [--timesteps N]
[--out DIR]`` to it.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

from roa_gym.recipes import (  # noqa: F401  (re-exported: the training API lives here)
    _SECTIONS,
    RECIPE_DIR,
    SampledReset,
    StateCostReward,
    TerminateOutside,
    _command,
    _flat_hp,
    _rel,
    card_return,
    compact_card_spaces,
    evaluate_return,
    find_recipe,
    load_recipe,
    make_train_env,
    policy_return,
    project_root,
    save_bundle,
)

_log = logging.getLogger(__name__)

# ---- recipes ---------------------------------------------------------------------------------------


# ---- environments ----------------------------------------------------------------------------------


def _algo_class(name: str):
    import sb3_contrib
    import stable_baselines3

    for mod in (stable_baselines3, sb3_contrib):
        if hasattr(mod, name.upper()):
            return getattr(mod, name.upper())
        if hasattr(mod, name):
            return getattr(mod, name)
    raise ValueError(f"expected an SB3 or sb3-contrib algorithm name (SAC, TD3, PPO, TQC, ...), "
                     f"'SAC-DrQ' or 'distill', actual value: {name!r}")


def _policy_kwargs(hp: dict[str, Any]) -> dict[str, Any]:
    pk = dict(hp.get("policy_kwargs", {}))
    if "activation_fn" in pk and isinstance(pk["activation_fn"], str):
        import torch.nn as nn

        pk["activation_fn"] = getattr(nn, pk["activation_fn"])
    return pk


def build_model(algorithm: str, env, hyperparams: dict[str, Any], drq: dict[str, Any], seed: int, device: str):
    """The SB3 model of a recipe (``"SAC-DrQ"``: SB3 SAC with roa_gym.drq's policy and buffer)."""
    hp = dict(hyperparams)
    hp["policy_kwargs"] = _policy_kwargs(hp)
    if algorithm.upper() == "SAC-DRQ":
        from stable_baselines3 import SAC

        from roa_gym.drq import DrQReplayBuffer, DrQSACPolicy, drq_policy_kwargs

        d = dict(drq)
        pad = int(d.pop("pad", 4))
        pk = drq_policy_kwargs(**d)
        pk.update(hp.pop("policy_kwargs"))
        return SAC(DrQSACPolicy, env, replay_buffer_class=DrQReplayBuffer, replay_buffer_kwargs={"pad": pad},
                   policy_kwargs=pk, seed=seed, device=device, verbose=0, **hp)
    cls = _algo_class(algorithm)
    policy = hp.pop("policy", "CnnPolicy" if len(env.observation_space.shape or ()) == 3 else "MlpPolicy")
    return cls(policy, env, seed=seed, device=device, verbose=0, **hp)


# ---- evaluation ------------------------------------------------------------------------------------


# ---- bundles ---------------------------------------------------------------------------------------


# ---- the entry point -------------------------------------------------------------------------------
def train(recipe_path: str | os.PathLike, *, total_timesteps: int | None = None,
          out_dir: str | os.PathLike | None = None, seed: int | None = None, device: str = "cpu",
          log_dir: str | os.PathLike | None = None, overrides: dict[str, dict[str, Any]] | None = None,
          verbose: int = 1) -> Path:
    """Train the recipe's agent and write its bundle.

    Args:
        recipe_path: a recipe file, or a recipe name in ``agents/recipes/``.
        total_timesteps: override the recipe's budget (e.g. a few hundred steps for a smoke test).
        out_dir: bundle folder (default: the recipe's ``[output] bundle``, relative to :func:`project_root`).
        seed: override the recipe's seed.
        device: torch device.
        log_dir: SB3 logger output (CSV) and monitor files; default ``<out_dir>/logs``.
        overrides: recipe values to replace, by section, e.g. ``{"hyperparams": {"learning_starts": 100}}``
            (smoke tests); recorded on the model card.
        verbose: 0 silent, 1 progress lines (the ``roa_gym.train`` logger at INFO; 1 also shows them on stdout
            through :func:`roa_gym.log.enable`).

    Returns:
        The bundle folder (with ``model.zip`` and ``agent.toml``).

    Example:
        >>> from roa_gym.train import train                                               # doctest: +SKIP
        >>> train("sac-pendulum-yin-state", total_timesteps=300, out_dir="/tmp/agent")  # doctest: +SKIP
    """
    if verbose:
        from roa_gym.log import enable

        enable()
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for pixel tasks, unless the user chose
    import torch
    from stable_baselines3.common.logger import configure

    from roa_gym.tasks import load_task

    r = load_recipe(recipe_path)
    for section, table in (overrides or {}).items():
        if section not in _SECTIONS:
            raise ValueError(f"expected override sections among {_SECTIONS}, actual value: {section!r}")
        r.setdefault(section, {}).update(table)
    head = r["recipe"]
    algo = str(head["algorithm"])
    steps = int(total_timesteps if total_timesteps is not None else head.get("total_timesteps", 10_000))
    if steps < 1:
        raise ValueError(f"expected total_timesteps >= 1, actual value: {steps!r}")
    seed = int(head.get("seed", 0) if seed is None else seed)
    out = Path(out_dir) if out_dir is not None else project_root() / r.get("output", {}).get(
        "bundle", f"agents/{head.get('name', Path(r['_path']).stem)}")
    out.mkdir(parents=True, exist_ok=True)
    logs = Path(log_dir) if log_dir is not None else out / "logs"
    cmd = _command(r["_path"], total_timesteps, out_dir, seed if seed != head.get("seed", 0) else None)
    torch.manual_seed(seed)
    task = load_task(head["task"], **dict(head.get("task_overrides", {})))
    if algo.lower() == "distill":
        from roa_gym.distill import distill_from_recipe

        return distill_from_recipe(r, task, out=out, steps=steps, seed=seed, device=device, command=cmd,
                                   log_dir=logs, verbose=verbose)
    t0 = time.perf_counter()
    env = make_train_env(task, r, seed, monitor_dir=str(logs))
    model = build_model(algo, env, r.get("hyperparams", {}), r.get("drq", {}), seed, device)
    model.set_logger(configure(str(logs), ["csv"] + (["stdout"] if verbose > 1 else [])))
    callbacks = []
    if "roa" in r:
        from roa_gym.callbacks import ROACallback

        roa = dict(r["roa"])
        callbacks.append(ROACallback(roa.pop("task", task), log_path=str(logs), verbose=verbose,
                                     best_model_save_path=roa.pop("best_model_save_path", None), **roa))
    model.learn(steps, callback=callbacks or None, log_interval=int(r.get("train", {}).get("log_interval", 4)))
    wall = time.perf_counter() - t0
    mean, std, n_ep = card_return(model, task, r)
    ret = (mean, std)
    if verbose:
        _log.info(f"roa_gym.train: {head.get('name', algo)}: {steps} steps in {wall:.0f} s; "
                  f"return {ret[0]:.2f} +/- {ret[1]:.2f} over {n_ep} episodes -> {_rel(out)}")
    extra = {"hyperparams": _flat_hp(r.get("hyperparams", {})), "log_dir": _rel(logs),
             "overrides": {k: str(v) for k, v in (overrides or {}).items()} or None}
    if algo.upper() == "SAC-DRQ":
        extra["drq"] = {k: str(v) for k, v in r.get("drq", {}).items()}
        extra["path"] = "SAC-DrQ (reinforcement learning from pixels)"
    save_bundle(model, out, task=task, algorithm=algo, command=cmd, steps=steps, eval_return=ret, n_eval_episodes=n_ep,
                recipe_path=r["_path"], seed=seed, wall_s=wall, training=extra)
    env.close()
    return out


__all__ = ["train", "load_recipe", "find_recipe", "build_model", "make_train_env", "save_bundle", "evaluate_return",
           "policy_return", "SampledReset", "StateCostReward"]
