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
    action_repeat = 4                    # optional: hold each action 4 env steps in training (rewards summed);
                                         # total_timesteps and checkpoint_freq then count agent decisions
    observation_noise = [0, 0, 0, 0.1]   # optional: Gaussian noise std per observation entry (training only)
    settle_cost = [2.0, 1.0, 1.0, 0.5]  # optional shaping: reward - sum_i w_i |x_i - x_e,i| per agent step (after
                                         # the action repeat; training only): unlike state_cost's square, its pull
                                         # does not fade near x_e, where a small steady offset is left otherwise
    n_eval_episodes = 10                 # episodes of the evaluation return on the model card
    checkpoint_freq = 5000               # optional: every N env steps save the model (+ replay buffer) to
                                         # <log_dir>/checkpoints, keeping the latest; train(resume=True) goes on from it
    init_from = "agents/sac-cartpole-double-state-r4"  # optional: start from this bundle's (or zip's) weights
                                         # (actor, critic, learned temperature) with an empty replay buffer, the
                                         # recipe's resumable hyperparameters and a step count from 0 (fine-tuning)

    [hyperparams]                        # keyword arguments of the algorithm's constructor
    learning_rate = 1e-3
    policy_kwargs = { net_arch = [64, 64] }

    [drq]                                # SAC-DrQ only: encoder, MLP and augmentation settings
    pad = 4
    critic = "pixels"                    # or "state": an asymmetric critic that reads the simulator's state in
                                         # training (roa_gym.asymmetric); the bundle ships the pixel actor alone

    [roa]                                # optional: ROACallback settings
    eval_freq = 5000
    budget = { restarts = 2, steps = 5, rtol = 0.05, n_check = 64 }

    [output]
    bundle = "agents/sac-pendulum-yin-state"

``train(recipe)`` returns the bundle folder. The CLI wires ``roa-gym train RECIPE [--timesteps N]
[--out DIR] [--resume]`` to it.

With ``checkpoint_freq``, a killed run resumes with ``--resume`` (``train(..., resume=True)``): the latest
checkpoint's model and replay buffer are loaded and training runs the remaining steps. The RNG streams are not
restored, so a resumed run is not bit-identical to an uninterrupted one; its card records ``resumed_from``.
Checkpoints are never part of a bundle (``.gitignore``: ``checkpoints/``).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from roa_gym.distill import distill_from_recipe
from roa_gym.log import enable
from roa_gym.recipes import (  # noqa: F401  (re-exported: the training API lives here)
    RECIPE_DIR,
    SECTIONS,
    DeviationWrapper,
    SampledReset,
    StateCostReward,
    TerminateOutside,
    card_return,
    compact_card_spaces,
    evaluate_return,
    find_recipe,
    flat_hyperparams,
    load_recipe,
    make_train_env,
    policy_return,
    project_root,
    relative_to_project,
    save_bundle,
    train_command,
)
from roa_gym.tasks import load_task

_log = logging.getLogger(__name__)

# ---- recipes ---------------------------------------------------------------------------------------


# ---- environments ----------------------------------------------------------------------------------


def _algo_class(name: str):
    import sb3_contrib
    import stable_baselines3

    if name.upper() == "SAC-DRQ":  # SB3's SAC; the zip brings back roa_gym.drq's policy and buffer classes
        return stable_baselines3.SAC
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


def _drq_buffer_kwargs(drq: dict[str, Any]) -> dict[str, Any]:
    """The DrQReplayBuffer settings of a recipe's ``[drq]`` table (shift pad, mirror), with their defaults."""
    return {"pad": int(drq.get("pad", 4)), "mirror": bool(drq.get("mirror", False))}


def _state_critic(drq: dict[str, Any]) -> bool:
    """Whether a recipe's ``[drq]`` table asks for the asymmetric critic (``critic = "state"``, roa_gym.asymmetric)."""
    critic = str(drq.get("critic", "pixels"))
    if critic not in ("pixels", "state"):
        raise ValueError(f"expected [drq] critic = \"pixels\" (SAC-DrQ: the critic reads the frames) or \"state\" "
                         f"(the critic reads the simulator's state, roa_gym.asymmetric), actual value: {critic!r}")
    return critic == "state"


def build_model(algorithm: str, env, hyperparams: dict[str, Any], drq: dict[str, Any], seed: int, device: str):
    """The SB3 model of a recipe (``"SAC-DrQ"``: SB3 SAC with roa_gym.drq's policy and buffer)."""
    hp = dict(hyperparams)
    hp["policy_kwargs"] = _policy_kwargs(hp)
    if algorithm.upper() == "SAC-DRQ":
        from stable_baselines3 import SAC

        from roa_gym.drq import DrQReplayBuffer, DrQSACPolicy, drq_policy_kwargs

        buffer_kwargs = _drq_buffer_kwargs(drq)
        pk = drq_policy_kwargs(**{k: v for k, v in drq.items() if k not in buffer_kwargs and k != "critic"})
        pk.update(hp.pop("policy_kwargs"))
        policy, buffer = DrQSACPolicy, DrQReplayBuffer
        if _state_critic(drq):  # the actor's encoder settings stay; the critics read the state
            from roa_gym.asymmetric import AsymmetricReplayBuffer, AsymmetricSACPolicy

            policy, buffer = AsymmetricSACPolicy, AsymmetricReplayBuffer
            pk.pop("features_extractor_class")  # AsymmetricSACPolicy's own (the DrQ encoder on the frames)
        return SAC(policy, env, replay_buffer_class=buffer, replay_buffer_kwargs=buffer_kwargs,
                   policy_kwargs=pk, seed=seed, device=device, verbose=0, **hp)
    cls = _algo_class(algorithm)
    policy = hp.pop("policy", "CnnPolicy" if len(env.observation_space.shape or ()) == 3 else "MlpPolicy")
    return cls(policy, env, seed=seed, device=device, verbose=0, **hp)


#: Hyperparameters a resumed run may change (read at every update, not baked into networks or the buffer).
#: ``ent_coef`` may change to a fixed number (from a learned "auto" temperature too), not to "auto".
RESUMABLE_HYPERPARAMS = ("gamma", "tau", "batch_size", "gradient_steps", "learning_starts", "learning_rate",
                         "target_entropy", "ent_coef")


def apply_resumed_hyperparams(model, hyperparams: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Set a resumed model's hyperparameters to the recipe's where they differ; return ``{key: (old, new)}``.

    Only :data:`RESUMABLE_HYPERPARAMS` may change on resume (a new discount, say, on the same replay buffer); any
    other recipe value that differs from the checkpoint's is an error, since a resumed run would silently keep
    the checkpoint's."""
    from stable_baselines3.common.utils import ConstantSchedule

    changed: dict[str, tuple[Any, Any]] = {}
    for key, new in hyperparams.items():
        if key in ("policy", "policy_kwargs") or not hasattr(model, key):
            continue
        old = getattr(model, key)
        if key == "train_freq" and hasattr(old, "frequency") and isinstance(new, int):
            old = old.frequency  # SB3 stores TrainFreq(frequency, unit); a recipe's int means steps
        if isinstance(old, (int, float)) and isinstance(new, (int, float)) and not isinstance(new, bool):
            same = float(old) == float(new)
        else:
            same = old == new
        if same:
            continue
        if key not in RESUMABLE_HYPERPARAMS:
            raise ValueError(f"expected [hyperparams] {key} to match the checkpoint's on --resume, actual value: "
                             f"{new!r} (checkpoint: {old!r}); only {', '.join(RESUMABLE_HYPERPARAMS)} can change on "
                             "resume: restore it, or train afresh")
        if key == "learning_rate":
            model.learning_rate = float(new)
            model.lr_schedule = ConstantSchedule(float(new))
        elif key == "ent_coef":
            if isinstance(new, bool) or not isinstance(new, (int, float)) or float(new) <= 0:
                raise ValueError(f"expected [hyperparams] ent_coef on --resume to be a fixed number > 0, actual "
                                 f"value: {new!r} (checkpoint: {old!r}); a learned temperature cannot restart "
                                 "mid-run: give a number, or restore the checkpoint's value")
            import torch as th

            if getattr(model, "log_ent_coef", None) is not None:  # report the value it had learned
                old = f"{old} (learned: {float(th.exp(model.log_ent_coef.detach()).item()):.4g})"
            model.ent_coef = float(new)  # SB3's SAC reads ent_coef_tensor once ent_coef_optimizer is None
            model.ent_coef_tensor = th.tensor(float(new), device=model.device)
            model.ent_coef_optimizer = None
            model.log_ent_coef = None
        else:
            setattr(model, key, type(old)(new) if isinstance(old, (int, float)) else new)
        changed[key] = (old, new)
    return changed


def initial_model(algorithm: str, init_from: str | os.PathLike, env, hyperparams: dict[str, Any], seed: int,
                  device: str, *, verbose: int = 0):
    """The model a fine-tuning recipe starts from (``[train] init_from``): an agent bundle's checkpoint (or an SB3
    zip), relative to :func:`project_root`, loaded on the training env with an empty replay buffer, the recipe's
    :data:`RESUMABLE_HYPERPARAMS` (its ``learning_starts`` counted from this run's first step) and this run's seed.
    Any other recipe hyperparameter that differs from the checkpoint's is refused, as on resume."""
    from roa_gym.bundles import is_bundle, load_bundle

    p = Path(init_from)
    p = p if p.is_absolute() else project_root() / p
    if is_bundle(p):
        card = load_bundle(p)
        if card.checkpoint_path is None:
            raise ValueError(f"expected [train] init_from to name a bundle with a checkpoint, actual value: "
                             f"{str(init_from)!r} (a callable bundle); name an SB3 bundle or zip")
        p = card.checkpoint_path
    if not p.is_file():
        raise FileNotFoundError(f"expected [train] init_from to name an agent bundle or an SB3 zip, actual value: "
                                f"{str(init_from)!r} (no such file: {p}); fix the path")
    model = _algo_class(algorithm).load(p, env=env, device=device)  # SB3 makes a fresh, empty replay buffer
    if _critic_zeroed(model):
        raise ValueError(f"expected [train] init_from to name a checkpoint that can be trained on, actual value: "
                         f"{str(init_from)!r} has its critic zeroed (slimmed for shipping: roa_gym.sb3_zip."
                         f"slim_sb3_zip, drop_critic=True); name the full checkpoint the bundle was made from")
    changed = apply_resumed_hyperparams(model, {k: v for k, v in hyperparams.items() if k != "ent_coef"
                                                or not isinstance(v, str)})
    model.set_random_seed(seed)
    if verbose:
        _log.info(f"roa_gym.train: starting from {relative_to_project(p)}" + "".join(
            f"; {k} {a!r} -> {b!r}" for k, (a, b) in changed.items()))
    return model


def _critic_zeroed(model) -> bool:
    """Whether an off-policy actor-critic's Q heads are all zeros (a bundle slimmed with ``drop_critic``): trained on,
    the actor would follow a critic that knows nothing, and falls apart in a few thousand steps."""
    heads = getattr(getattr(model, "critic", None), "q_networks", None)
    if not heads:
        return False
    return all(not bool(param.any()) for q in heads for param in q.parameters())


class SettleCost(DeviationWrapper):
    """Training-time shaping ``[train] settle_cost``: ``r - sum_i w_i |d_i|`` with ``d = spec.diff(get_state())``,
    once per agent step (outside the action repeat).

    ``state_cost``'s quadratic pull vanishes at x_e: an agent trained with it may come to rest with the cart
    0.3 m off centre (the two-pole r4 teacher), or still drift at the end of a short horizon; the absolute value
    keeps a constant pull down to x_e, which is what L_T(x_e) at a finite T measures."""

    setting, unit = "[train] settle_cost", "weight"

    def __init__(self, env: gym.Env, spec, weights) -> None:
        super().__init__(env, spec, weights)
        if not np.all(self._per_coordinate >= 0):
            raise ValueError(f"expected [train] settle_cost >= 0, actual value: {weights!r}")
        self.w = self._per_coordinate

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, float(r) - float(np.sum(self.w * np.abs(self.deviation()))), term, trunc, info


# ---- checkpoints -----------------------------------------------------------------------------------
CHECKPOINT_PREFIX = "model"


def _checkpoint_callback(save_freq: int, save_path: Path, wall_offset: float = 0.0):
    """An SB3 ``CheckpointCallback`` (model + replay buffer) that keeps only the latest checkpoint and writes
    ``latest.json`` (its step count and the run's wall time so far) once both files are complete."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    class LatestCheckpoint(CheckpointCallback):
        def _init_callback(self) -> None:
            super()._init_callback()
            self._t0 = time.perf_counter() - wall_offset

        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq != 0:
                return True
            old = sorted(save_path.glob(f"{CHECKPOINT_PREFIX}_*_steps.*"))
            super()._on_step()
            model = Path(self._checkpoint_path(extension="zip"))
            buffer = Path(self._checkpoint_path("replay_buffer_", "pkl"))
            info = {"steps": int(self.num_timesteps), "wall_s": round(time.perf_counter() - self._t0, 1),
                    "model": model.name, "replay_buffer": buffer.name if buffer.is_file() else None}
            tmp = save_path / "latest.json.tmp"
            tmp.write_text(json.dumps(info))
            os.replace(tmp, save_path / "latest.json")  # the pointer moves only once both files are written
            for f in old:
                if f not in (model, buffer):
                    f.unlink(missing_ok=True)
            return True

    return LatestCheckpoint(int(save_freq), str(save_path), name_prefix=CHECKPOINT_PREFIX, save_replay_buffer=True)


def latest_checkpoint(save_path: str | os.PathLike) -> dict[str, Any] | None:
    """The latest complete checkpoint in a folder (``latest.json``: steps, wall_s, model, replay_buffer), or None."""
    p = Path(save_path) / "latest.json"
    if not p.is_file():
        return None
    info = json.loads(p.read_text())
    if not info.get("model") or not (Path(save_path) / info["model"]).is_file():
        return None
    return info


# ---- evaluation ------------------------------------------------------------------------------------


# ---- bundles ---------------------------------------------------------------------------------------


# ---- the entry point -------------------------------------------------------------------------------
def train(recipe_path: str | os.PathLike, *, total_timesteps: int | None = None,
          out_dir: str | os.PathLike | None = None, seed: int | None = None, device: str = "cpu",
          log_dir: str | os.PathLike | None = None, overrides: dict[str, dict[str, Any]] | None = None,
          verbose: int = 1, resume: bool = False, fresh_buffer: bool = False) -> Path:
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
        resume: go on from the latest checkpoint of ``[train] checkpoint_freq`` in ``<log_dir>/checkpoints``
            (model and replay buffer) for the remaining steps; without one, train from scratch.
        fresh_buffer: with ``resume``, leave the checkpoint's replay buffer behind and start an empty one (e.g.
            when the resumed recipe changes the training reward: the old transitions hold the old rewards).
            The card records ``fresh_buffer = true``.

    Returns:
        The bundle folder (with ``model.zip`` and ``agent.toml``).

    Example:
        >>> from roa_gym.train import train                                               # doctest: +SKIP
        >>> train("sac-pendulum-yin-state", total_timesteps=300, out_dir="/tmp/agent")  # doctest: +SKIP
    """
    if verbose:
        enable()
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for pixel tasks, unless the user chose
    import torch  # deferred: SB3 and torch are the training extra's, not the package's
    from stable_baselines3.common.logger import configure

    run = _TrainRun.resolve(recipe_path, total_timesteps=total_timesteps, out_dir=out_dir, seed=seed,
                            log_dir=log_dir, overrides=overrides)
    torch.manual_seed(run.seed)
    task = load_task(run.head["task"], **dict(run.head.get("task_overrides", {})))
    if run.algo.lower() == "distill":
        return distill_from_recipe(run.r, task, out=run.out, steps=run.steps, seed=run.seed, device=device,
                                   command=run.cmd, log_dir=run.logs, verbose=verbose)
    t0 = time.perf_counter()
    ckpt = latest_checkpoint(run.ckpt_dir) if resume else None
    state_critic = _check_training(run, resume=resume, fresh_buffer=fresh_buffer)
    env = _train_env(task, run, append=ckpt is not None, state_critic=state_critic)
    if ckpt is not None:
        model, wall0, done = _resumed_model(run, ckpt, env, device, fresh_buffer=fresh_buffer, verbose=verbose)
    else:
        wall0, done = 0.0, 0
        if "init_from" in run.tr:
            model = initial_model(run.algo, run.tr["init_from"], env, run.r.get("hyperparams", {}), run.seed, device,
                                  verbose=verbose)
        else:
            model = build_model(run.algo, env, run.r.get("hyperparams", {}), run.r.get("drq", {}), run.seed, device)
    model.set_logger(configure(str(run.logs), ["csv"] + (["stdout"] if verbose > 1 else [])))
    callbacks = _callbacks(run, task, wall0=wall0, verbose=verbose)
    model.learn(max(0, run.steps - done), callback=callbacks or None, log_interval=int(run.tr.get("log_interval", 4)),
                reset_num_timesteps=ckpt is None)
    wall = time.perf_counter() - t0 + wall0
    if state_critic:  # ship the actor alone, as the pixel-observation SAC-DrQ model every pixel bundle is
        model = _pixel_actor(model, task, device)
    mean, std, n_ep = card_return(model, task, run.r)
    ret = (mean, std)
    if verbose:
        _log.info(f"roa_gym.train: {run.head.get('name', run.algo)}: {run.steps} steps in {wall:.0f} s; "
                  f"return {ret[0]:.2f} +/- {ret[1]:.2f} over {n_ep} episodes -> {relative_to_project(run.out)}")
    extra = _card_training(run, overrides, resumed_from=done if ckpt is not None else None,
                           fresh_buffer=fresh_buffer, state_critic=state_critic)
    save_bundle(model, run.out, task=task, algorithm=run.algo, command=run.cmd, steps=run.steps, eval_return=ret,
                n_eval_episodes=n_ep, recipe_path=run.r["_path"], seed=run.seed, wall_s=wall, training=extra)
    env.close()
    return run.out


@dataclass(frozen=True)
class _TrainRun:
    """A recipe resolved for one :func:`train` call: the recipe with its overrides, its head, the algorithm, the
    budget, the seed, the bundle and log folders and the command line recorded on the card."""

    r: dict[str, Any]
    head: dict[str, Any]
    algo: str
    steps: int
    seed: int
    out: Path
    logs: Path
    cmd: str

    @property
    def tr(self) -> dict[str, Any]:
        """The recipe's ``[train]`` table."""
        return self.r.get("train", {})

    @property
    def ckpt_dir(self) -> Path:
        """Where ``[train] checkpoint_freq`` checkpoints go."""
        return self.logs / "checkpoints"

    @classmethod
    def resolve(cls, recipe_path, *, total_timesteps, out_dir, seed, log_dir, overrides) -> _TrainRun:
        """Load the recipe, apply the overrides and the call's settings, and make the bundle folder."""
        r = load_recipe(recipe_path)
        for section, table in (overrides or {}).items():
            if section not in SECTIONS:
                raise ValueError(f"expected override sections among {SECTIONS}, actual value: {section!r}")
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
        cmd = train_command(r["_path"], total_timesteps, out_dir, seed if seed != head.get("seed", 0) else None)
        return cls(r, head, algo, steps, seed, out, logs, cmd)


def _check_training(run: _TrainRun, *, resume: bool, fresh_buffer: bool) -> bool:
    """One-line errors for settings that cannot train, before anything is written; whether the recipe asks for
    the asymmetric (state) critic."""
    r = run.r
    if fresh_buffer and not resume:
        raise ValueError("expected fresh_buffer only with resume (it drops a checkpoint's replay buffer), actual "
                         "value: resume=False; add --resume, or drop --fresh-buffer")
    if resume and "checkpoint_freq" not in run.tr:
        raise ValueError(f"expected [train] checkpoint_freq in {r['_path']} to resume, actual value: none; "
                         "add checkpoint_freq = N (env steps) and train again")
    state_critic = run.algo.upper() == "SAC-DRQ" and _state_critic(r.get("drq", {}))
    if state_critic and "roa" in r:
        raise ValueError(f"expected no [roa] section with [drq] critic = \"state\" in {r['_path']}, actual value: "
                         "[roa] given; the ROA callback acts on the task's frames while the training model reads "
                         "frames and state: drop [roa] and estimate the bundle's ROA after training (roa-gym evaluate)")
    return state_critic


def _train_env(task, run: _TrainRun, *, append: bool, state_critic: bool):
    """The training env (monitor files in the log folder, appended to on resume); with the state critic, the
    simulator's state beside the frames."""
    env = make_train_env(task, run.r, run.seed, monitor_dir=str(run.logs), append=append)
    if "settle_cost" in run.tr:
        env = SettleCost(env, task.spec, run.tr["settle_cost"])
    if state_critic:  # the critic's state input, outermost: the frames the actor reads are the task's
        from roa_gym.asymmetric import StateInObservation  # deferred: imports SB3 and torch

        env = StateInObservation(env, task.spec)
    return env


def _resumed_model(run: _TrainRun, ckpt: dict[str, Any], env, device: str, *, fresh_buffer: bool,
                   verbose: int) -> tuple[Any, float, int]:
    """The latest checkpoint's model (and replay buffer, unless ``fresh_buffer``) with the recipe's resumable
    settings; returns (model, wall seconds so far, steps done)."""
    ckpt_dir, logs = run.ckpt_dir, run.logs
    model = _algo_class(run.algo).load(ckpt_dir / ckpt["model"], env=env, device=device)
    if ckpt.get("replay_buffer") and not fresh_buffer:
        model.load_replay_buffer(ckpt_dir / ckpt["replay_buffer"])
    if run.algo.upper() == "SAC-DRQ":  # the recipe's augmentation, not the checkpoint's, from here on
        buffer_kwargs = _drq_buffer_kwargs(run.r.get("drq", {}))
        model.replay_buffer_kwargs = {**model.replay_buffer_kwargs, **buffer_kwargs}
        model.replay_buffer.pad = buffer_kwargs["pad"]
        model.replay_buffer.set_mirror(buffer_kwargs["mirror"])
    changed = apply_resumed_hyperparams(model, run.r.get("hyperparams", {}))
    if changed and verbose:
        _log.info("roa_gym.train: the recipe changes " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in
                                                                  changed.items()) + " on resume")
    wall0, done = float(ckpt.get("wall_s", 0.0)), int(ckpt["steps"])
    if (logs / "progress.csv").is_file():  # SB3's CSV logger truncates: keep the first part beside it
        os.replace(logs / "progress.csv", logs / f"progress-to-{done}.csv")
    if verbose:
        _log.info(f"roa_gym.train: resuming from {relative_to_project(ckpt_dir / ckpt['model'])} ({done} of "
                  f"{run.steps} steps)")
    return model, wall0, done


def _callbacks(run: _TrainRun, task, *, wall0: float, verbose: int) -> list:
    """The training callbacks: checkpoints (``[train] checkpoint_freq``) and the ROA callback (``[roa]``)."""
    callbacks = []
    if "checkpoint_freq" in run.tr:
        freq = int(run.tr["checkpoint_freq"])
        if freq < 1:
            raise ValueError(f"expected [train] checkpoint_freq >= 1 (env steps), actual value: {freq!r}")
        callbacks.append(_checkpoint_callback(freq, run.ckpt_dir, wall_offset=wall0))
    if "roa" in run.r:
        from roa_gym.callbacks import ROACallback  # deferred: imports SB3

        roa = dict(run.r["roa"])
        callbacks.append(ROACallback(roa.pop("task", task), log_path=str(run.logs), verbose=verbose,
                                     best_model_save_path=roa.pop("best_model_save_path", None), **roa))
    return callbacks


def _pixel_actor(model, task, device: str):
    """A state-critic model's actor alone, as the pixel-observation SAC-DrQ model every pixel bundle is."""
    from roa_gym.asymmetric import pixel_model  # deferred: imports SB3 and torch

    pix_env = task.make_env()
    model = pixel_model(model, pix_env, device=device)
    pix_env.close()
    return model


def _card_training(run: _TrainRun, overrides: dict[str, dict[str, Any]] | None, *, resumed_from: int | None,
                   fresh_buffer: bool, state_critic: bool) -> dict[str, Any]:
    """The model card's training details beyond :func:`save_bundle`'s own: the hyperparameters, ``[train]``,
    the log folder, the overrides, the resume and the SAC-DrQ settings."""
    r = run.r
    extra = {"hyperparams": flat_hyperparams(r.get("hyperparams", {})), "train": flat_hyperparams(run.tr) or None,
             "log_dir": relative_to_project(run.logs),
             "overrides": {k: str(v) for k, v in (overrides or {}).items()} or None}
    if resumed_from is not None:
        extra["resumed_from"] = resumed_from
        if fresh_buffer:
            extra["fresh_buffer"] = True
    if run.algo.upper() == "SAC-DRQ":
        extra["drq"] = {k: str(v) for k, v in r.get("drq", {}).items()}
        extra["path"] = "SAC-DrQ (reinforcement learning from pixels)"
        if state_critic:
            extra["path"] = ("SAC from pixels with an asymmetric critic (reinforcement learning; the actor reads "
                             "the frames, the critic read the simulator's state in training: roa_gym.asymmetric)")
            extra["critic"] = "untrained (the training critic read the state and is not shipped)"
    return extra


__all__ = ["train", "load_recipe", "find_recipe", "build_model", "initial_model", "make_train_env", "save_bundle",
           "evaluate_return", "policy_return", "SampledReset", "StateCostReward", "SettleCost",
           "latest_checkpoint"]
