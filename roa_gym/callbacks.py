"""ROACallback: track the region-of-attraction radius of the policy being trained (SB3).

The callback has the shape of SB3's ``EvalCallback`` (an ``EventCallback``): every ``eval_freq`` calls it
estimates the ROA radius of the *current* policy (``model.predict(obs_batch, deterministic=True)``, batched) on an
eval task, logs ``roa/radius``, ``roa/r_lo``, ``roa/r_hi`` (when finite), ``roa/n_rollouts``, ``roa/wall_s``
and ``roa/at_cap`` through ``self.logger.record``, appends the estimate to a history saved as ``roa_evaluations.npz``
and ``roa_history.csv`` in ``log_path``, optionally saves the best-ROA model and stops training at a
target radius. With ``n_eval_episodes > 0`` it also logs the return (``roa/mean_return``, ``roa/std_return``,
``roa/mean_ep_length``), with ``figure_every = k`` the ROA slice figure (``roa/slice``, an SB3 ``Figure``, written
by the tensorboard output format), and like ``EvalCallback`` it runs ``callback_on_new_best`` when the radius
improves and ``callback_after_eval`` after every evaluation. Each estimate warm-starts from the previous one:
``estimate_roa(warm_start=previous)``
attacks the previous bracket's radii first and starts from its counterexample and best point. Measured
in ``evaluations/benchmarks/callback_warm_start.py`` (SAC on pendulum-yin-state, 8 calls): once the policy
holds the pendulum, 0.79-0.85x the rollouts of cold estimates, at radii within rtol; the call where the radius
first jumped (0 -> 1.1) cost the same as cold; while x_e itself fails, both stop after 5 rollouts.

Gradients: ``grad="auto"`` (default) uses ``"autodiff"`` when the task has a torch closed loop and
the actor is differentiable (SB3 SAC/TD3/DDPG actors on state observations), and ``"fd-forward"``
through :class:`roa_gym.rollout.GymClosedLoop` otherwise (any env whose state can be set, pixels
included).

The return: the project's one return protocol (:func:`roa_gym.evaluate.run_episodes`: deterministic actions, the
eval task's own env and default resets, episode ``i`` reset with ``seed + i``), so the logged
``roa/mean_return`` is the return a scorecard (``roa-gym evaluate --seed S --episodes N``) gives the same policy.
It is logged under ``roa/`` and not as ``eval/mean_reward`` on purpose: SB3's ``EvalCallback`` logs that key with
its own protocol (its eval env, its seeding), and both callbacks compose; pass them together in a list (SB3 wraps
it in a ``CallbackList``) and each logs its own keys, dumping at its own evaluations.

Example:
    >>> from stable_baselines3 import SAC                                  # doctest: +SKIP
    >>> from stable_baselines3.common.callbacks import EvalCallback, StopTrainingOnMaxEpisodes  # doctest: +SKIP
    >>> from roa_gym.callbacks import ROACallback                          # doctest: +SKIP
    >>> cb = ROACallback("pendulum-yin-state", eval_freq=1000, log_path="runs/roa", n_eval_episodes=5,
    ...                  figure_every=4)                                   # doctest: +SKIP
    >>> model = SAC("MlpPolicy", env, tensorboard_log="runs/tb")           # doctest: +SKIP
    >>> model.learn(10_000, callback=[cb, EvalCallback(eval_env, eval_freq=1000)])  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EventCallback

from roa_gym.closed_loop import resolve_grad
from roa_gym.config import FIELDS, GRAD_MODES, PRESETS, AttackConfig, ConfigError, resolve
from roa_gym.criteria import explain_equilibrium_failure
from roa_gym.errors import check_keys
from roa_gym.evaluate import build_loop, check_protocol, run_episodes
from roa_gym.log import enable
from roa_gym.plots import plot_roa_slice
from roa_gym.policies.sb3 import SB3Policy
from roa_gym.preprocess import ObsNormalizer
from roa_gym.search import ROAEstimate, estimate_roa
from roa_gym.suite_file import protocol_cells
from roa_gym.tasks import load_task
from roa_gym.threads import DEFAULT_THREADS, torch_threads

_log = logging.getLogger(__name__)

#: The cheap default budget of one estimate during training.
DEFAULT_BUDGET: dict[str, Any] = PRESETS["training"]
#: Keys of ``budget``: the estimator's settings (AttackConfig's fields; the gradient mode and the seed are the
#: callback's own arguments) and the scaling C.
_BUDGET_KEYS = ("C", *(k for k in FIELDS if k not in ("grad", "seed")))
#: ``grad``: "auto" (:func:`roa_gym.closed_loop.resolve_grad` decides) or a gradient mode.
_GRAD_CHOICES = ("auto", *GRAD_MODES)
HISTORY_FIELDS = ("timesteps", "radius", "r_lo", "r_hi", "at_cap", "n_rollouts", "wall_s", "grad",
                  "warm", "check_failures", "check_n", "mean_return", "std_return")
#: What the figure's scalars and image skip: the text and table outputs cannot show a figure.
_FIGURE_EXCLUDE = ("stdout", "log", "json", "csv")


class ModelPredictPolicy:
    """The current SB3 model as a batched deterministic black-box policy.

    ``act(obs_batch)`` is ``model.predict(obs_batch, deterministic=True)[0]`` on the whole batch,
    with the training env's VecNormalize (if any) applied first, frozen. It holds a reference to the
    model, so it always acts with the current weights.

    Args:
        model: an SB3 ``BaseAlgorithm``.
    """

    algo = "sb3-current"
    source = "<training model>"
    sha256 = ""

    def __init__(self, model) -> None:
        self.model = model
        self.observation_space = _raw_obs_space(model)
        self.action_space = model.action_space
        self._view = None

    def act(self, obs_batch):
        """Deterministic actions for a batch of raw env observations."""
        vn = self.model.get_vec_normalize_env()
        obs = vn.normalize_obs(obs_batch) if vn is not None else obs_batch
        actions, _ = self.model.predict(obs, deterministic=True)
        return actions

    __call__ = act

    def refresh(self) -> None:
        """Take the training env's VecNormalize statistics as they stand now (the callback does, once per
        estimate: within one estimate the policy is fixed)."""
        self._view = None

    def _sb3_view(self):
        """The current model as a loaded agent would be (:class:`~roa_gym.policies.sb3.SB3Policy`, the training
        env's VecNormalize frozen at the last :meth:`refresh`): its ``torch_act`` is the one differentiable SB3
        actor. Built once per refresh, not per call: ``torch_act`` runs at every step of every rollout."""
        if self._view is None:
            vn = self.model.get_vec_normalize_env()
            self._view = SB3Policy(self.model, algo=type(self.model).__name__, source=self.source,
                                   normalizer=ObsNormalizer.from_vecnormalize(vn) if vn is not None else None,
                                   observation_space=self.observation_space)
        return self._view

    @property
    def differentiable(self) -> bool:
        """True where :meth:`torch_act` works (a continuous, non-recurrent actor)."""
        return self._sb3_view().differentiable

    def torch_act(self, obs):
        """Differentiable action (in the env's action space) of a torch observation batch."""
        return self._sb3_view().torch_act(obs)


def _raw_obs_space(model):
    env = model.get_env()
    if env is not None:
        try:  # the space before VecTransposeImage (the raw env's)
            from stable_baselines3.common.vec_env import VecTransposeImage

            e = env
            while hasattr(e, "venv"):
                if isinstance(e, VecTransposeImage):
                    return e.venv.observation_space
                e = e.venv
        except ImportError:  # pragma: no cover
            pass
    return model.observation_space


@dataclass
class ROAHistory:
    """The estimates so far, one row per evaluation (columns :data:`HISTORY_FIELDS`)."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    counterexamples: list[np.ndarray] = field(default_factory=list)

    def add(self, timesteps: int, est: ROAEstimate, grad: str, warm: bool, n: int,
            returns: tuple[float, float] = (math.nan, math.nan)) -> None:
        self.rows.append({"timesteps": int(timesteps), "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi,
                          "at_cap": bool(est.at_cap), "n_rollouts": int(est.n_rollouts), "wall_s": est.wall_s,
                          "grad": grad, "warm": bool(warm), "check_failures": est.check_failures,
                          "check_n": est.check_n, "mean_return": float(returns[0]), "std_return": float(returns[1])})
        cex = est.counterexample
        self.counterexamples.append(np.full(n, np.nan) if cex is None else np.asarray(cex, float))

    def column(self, name: str) -> np.ndarray:
        """One column as an array."""
        return np.asarray([r[name] for r in self.rows])

    def save(self, log_path: str) -> None:
        """Write ``roa_evaluations.npz`` and ``roa_history.csv`` into ``log_path``."""
        os.makedirs(log_path, exist_ok=True)
        arrays = {k: self.column(k) for k in HISTORY_FIELDS if k != "grad"}
        np.savez(os.path.join(log_path, "roa_evaluations.npz"), counterexamples=np.asarray(self.counterexamples),
                 **arrays)
        with open(os.path.join(log_path, "roa_history.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(HISTORY_FIELDS))
            w.writeheader()
            w.writerows(self.rows)


def _protocol_budget(protocol: Any, eval_task: Any, index: int) -> tuple[dict[str, Any], str | None]:
    """A suite cell for ``eval_task`` as a callback budget (AttackConfig fields, ``p`` and ``C``) and its grad."""

    if callable(eval_task) and not isinstance(eval_task, (str, os.PathLike)) and not hasattr(eval_task, "make_env"):
        raise ValueError("expected a task (name, file or Task) with protocol=, actual value: a loop factory; pass "
                         "the task, or the cell's settings as budget=")
    task = eval_task if hasattr(eval_task, "make_env") else load_task(str(eval_task))
    cells, _ = protocol_cells(protocol, task.name)
    if not cells:
        raise ValueError(f"expected a suite with a cell for task {task.name!r}, actual value: none in {protocol}; "
                         f"choose a suite whose [[settings]] apply to it")
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(cells):
        raise ValueError(f"expected protocol_cell in 0..{len(cells) - 1} (the cells of {protocol} for "
                         f"{task.name!r}), actual value: {index!r}")
    cell = check_protocol({k: v for k, v in cells[index].items() if k != "seeds"}, where=f"cell {index} of {protocol}")
    res = resolve(task, cell)
    out = {k: v for k, v in cell.items() if k in _BUDGET_KEYS and v is not None}
    if res.evaluation.norms:
        out["p"] = res.evaluation.norms[0]
    diag = res.evaluation.scales_for(task.spec.n)[0]
    if diag is not None:
        out["C"] = np.diag(diag)
    return out, cell.get("grad")


class ROACallback(EventCallback):
    """Estimate the ROA radius of the current policy every ``eval_freq`` calls (SB3 callback).

    Args:
        eval_task: a task name or file (``roa_gym.tasks.load_task``), a ``Task``, or a callable
            ``loop_factory(policy, grad) -> ClosedLoop`` for full control.
        eval_freq: evaluate every this many calls of the callback (one call per ``env.step`` of the
            vectorised training env, as in ``EvalCallback``).
        budget: ``estimate_roa`` settings (restarts, steps, rtol, horizon, n_check, p, delta, eps,
            patience, ...). Defaults: the task's attack defaults, overridden by
            :data:`DEFAULT_BUDGET`, overridden by ``budget``.
        grad: ``"auto"`` (autodiff where a torch loop and a differentiable actor exist, else
            fd-forward), ``"autodiff"``, ``"fd-forward"`` or ``"fd-central"``.
        n_envs: env copies of the black-box rollout engine.
        warm_start: warm-start each estimate from the previous one.
        log_path: folder for ``roa_evaluations.npz`` and ``roa_history.csv`` (None: not saved).
        best_model_save_path: folder for ``best_roa_model.zip`` (saved when the radius improves).
        target_radius: stop training (``_on_step`` returns False) once the radius reaches it.
        seed: seed of the estimates (the same for every call, so successive estimates differ by
            the policy and the warm start only) and first reset seed of the return episodes.
        callback_on_new_best: an SB3 callback run when the radius improves on the best so far (the first
            evaluation always does, as in ``EvalCallback``); its ``parent`` is this callback, so it can read
            ``parent.last_estimate`` and ``parent.best_radius``. Training stops when it returns False.
        callback_after_eval: an SB3 callback run after every evaluation (``EventCallback``'s ``callback``), not
            when the evaluation already stopped training; training stops when it returns False. Both are
            initialised with the model (``init_callback``), and run during ``learn`` only, not from a direct
            :meth:`evaluate` call.
        n_eval_episodes: also log the return of the deterministic policy over this many episodes of the eval
            task's env (0: no return), with :func:`roa_gym.evaluate.run_episodes`: ``roa/mean_return``,
            ``roa/std_return``, ``roa/mean_ep_length``; the history gains ``mean_return`` and ``std_return``.
        eval_env: where the return episodes run when ``eval_task`` is a loop factory: a task (name, file,
            ``Task``) or a zero-argument env factory. Default: ``eval_task`` itself.
        figure_every: log the ROA slice figure (:func:`roa_gym.plots.plot_roa_slice`: a grid of
            ``figure_resolution`` x ``figure_resolution`` rollouts, the estimated ball, the counterexample) at the
            first evaluation and every ``figure_every``-th after it, as ``roa/slice`` (an SB3 ``Figure``; only the
            tensorboard output format writes it), with ``roa/grid_r`` (the largest ball the grid allows, where
            finite). 0: no figure. On a black-box (fd) loop each figure costs ``figure_resolution**2`` env rollouts.
        figure_resolution: grid points per slice axis.
        protocol, protocol_cell: a suite file (``evaluations/suites/zoo-pendulum.toml``) and the index of one of its
            cells for ``eval_task`` (its ``[protocol]`` merged with a ``[[settings]]`` entry that applies to the
            task; ``roa-gym evaluate --protocol`` runs them all): its norm (the first), scaling, T, delta, gradient
            mode and budget replace the defaults, so the logged radius is measured as the suite's rows are
            (``budget`` and ``grad`` still override). Needs a task, not a loop factory.
        verbose: 0 silent, 1 one line per estimate. A radius 0 is explained in a warning either way (the first time
            with ``verbose=0``): most often x_e itself fails under the task's delta.
        threads: torch threads during each estimate, restored after, so training keeps its own (default 1:
            :mod:`roa_gym.threads`; None: as they are).

    Attributes:
        last_estimate: the latest :class:`~roa_gym.search.ROAEstimate` (None before the first).
        estimates: every estimate, in order.
        history: :class:`ROAHistory`.
        best_radius: the largest radius so far.
        last_return: ``(mean, std)`` of the latest return episodes (NaNs without them).
        last_improved: whether the latest evaluation improved on ``best_radius``.
        n_evaluations: evaluations so far.
    """

    def __init__(self, eval_task: Any, *, eval_freq: int = 10_000, budget: dict[str, Any] | None = None,
                 grad: str = "auto", n_envs: int = 32, warm_start: bool = True, log_path: str | None = None,
                 best_model_save_path: str | None = None, target_radius: float | None = None, seed: int = 0,
                 callback_on_new_best: BaseCallback | None = None, callback_after_eval: BaseCallback | None = None,
                 n_eval_episodes: int = 0, eval_env: Any = None, figure_every: int = 0, figure_resolution: int = 41,
                 protocol: str | os.PathLike | None = None, protocol_cell: int = 0, verbose: int = 1,
                 threads: int | None = DEFAULT_THREADS) -> None:
        for name, cb in (("callback_on_new_best", callback_on_new_best), ("callback_after_eval", callback_after_eval)):
            if cb is not None and not isinstance(cb, BaseCallback):
                raise ValueError(f"expected {name} an SB3 BaseCallback or None, actual value: {type(cb).__name__}; "
                                 f"wrap a function in stable_baselines3.common.callbacks.ConvertCallback")
        super().__init__(callback_after_eval, verbose=verbose)
        if verbose:
            enable()  # SB3's verbose=1 prints; the lines go through the roa_gym.callbacks logger
        if isinstance(eval_freq, bool) or int(eval_freq) != eval_freq or int(eval_freq) < 1:
            raise ValueError(f"expected eval_freq an int >= 1, actual value: {eval_freq!r}")
        if grad not in _GRAD_CHOICES:
            raise ValueError(f"expected grad in {_GRAD_CHOICES}, actual value: {grad!r}")
        for name, v, lo in (("n_eval_episodes", n_eval_episodes, 0), ("figure_every", figure_every, 0),
                            ("figure_resolution", figure_resolution, 3)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"expected {name} an int >= {lo}, actual value: {v!r}")
        budget = dict(budget or {})
        check_keys(budget, _BUDGET_KEYS, where="the budget", file="ROACallback", error=ConfigError)
        self.protocol_budget: dict[str, Any] = {}
        self.protocol = protocol
        if protocol is not None:  # a suite's cell for this task, under the explicit budget and grad
            self.protocol_budget, cell_grad = _protocol_budget(protocol, eval_task, protocol_cell)
            if grad == "auto" and cell_grad is not None:
                grad = cell_grad
        AttackConfig.from_mapping({k: v for k, v in budget.items() if k != "C"}, where="the budget",
                                  file="ROACallback")  # every value checked now, not at the first estimate
        if target_radius is not None and not (float(target_radius) > 0):
            raise ValueError(f"expected target_radius > 0 or None, actual value: {target_radius!r}")
        if isinstance(eval_task, (str, os.PathLike)):
            load_task(str(eval_task))  # an unknown task or a bad file now (a TaskError), not after eval_freq steps
        self.eval_task = eval_task
        if n_eval_episodes and eval_env is None and self._is_factory():
            raise ValueError("expected eval_env= (a task or a zero-argument env factory) for the return episodes, "
                             "actual value: none, and eval_task is a loop factory; pass eval_env='TASK' or "
                             "n_eval_episodes=0")
        self.eval_freq = int(eval_freq)
        self.user_budget = budget
        self.grad = grad
        self.n_envs = int(n_envs)
        self.warm_start = bool(warm_start)
        self.log_path = log_path
        self.best_model_save_path = best_model_save_path
        self.target_radius = None if target_radius is None else float(target_radius)
        self.seed = int(seed)
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"expected threads an int >= 1 or None, actual value: {threads!r}")
        self.threads = threads
        self.callback_on_new_best = callback_on_new_best
        if callback_on_new_best is not None:
            callback_on_new_best.parent = self  # as EvalCallback does: the child reads the estimate from its parent
        self.n_eval_episodes = int(n_eval_episodes)
        self.eval_env = eval_env
        self.figure_every = int(figure_every)
        self.figure_resolution = int(figure_resolution)
        self.last_estimate: ROAEstimate | None = None
        self.estimates: list[ROAEstimate] = []
        self.history = ROAHistory()
        self.best_radius = -math.inf
        self.last_return: tuple[float, float] = (math.nan, math.nan)
        self.last_improved = False
        self.n_evaluations = 0
        self._loop = None
        self._policy: ModelPredictPolicy | None = None
        self._grad_used: str | None = None
        self._task = None
        self._zero_explained = False

    def _explain_zero(self, est: ROAEstimate) -> None:
        """A radius 0 says why, as a warning (shown without any logging set up): every time with ``verbose``, else
        the first time. A logged 0 is most often "x_e itself fails" (an agent that holds the pendulum off upright,
        under a delta tighter than its lean), which a larger delta or another criterion fixes."""
        if est.radius > 0 or (self._zero_explained and not self.verbose):
            return
        self._zero_explained = True
        why = explain_equilibrium_failure(est) or (
            "radius 0: " + "; ".join(est.explain_flags()) if est.flags else "radius 0: a failing start next to x_e")
        _log.warning(f"ROACallback @ {self.num_timesteps} steps: {why}")

    # -- construction of the closed loop ------------------------------------------------------------
    def _resolve_task(self):
        if self._task is None and not self._is_factory():
            t = self.eval_task
            if isinstance(t, (str, os.PathLike)):
                t = load_task(str(t))
            self._task = t
        return self._task

    def _is_factory(self) -> bool:
        t = self.eval_task
        return callable(t) and not isinstance(t, (str, os.PathLike)) and not hasattr(t, "make_env")

    def budget(self) -> dict[str, Any]:
        """The settings layers merged, as given: task defaults < DEFAULT_BUDGET < user budget, or with a protocol
        task defaults < the protocol's cell < user budget (the suite's own budget, not the cheap default)."""
        b: dict[str, Any] = {}
        task = self._task
        if task is not None:
            for k, v in dict(getattr(task, "attack", {}) or {}).items():
                if k in _BUDGET_KEYS:
                    b[k] = v
        for layer in self._layers():
            b.update(layer or {})
        if self._C() is not None:
            b["C"] = self._C()
        return b

    def _C(self) -> Any:
        """The scaling: the budget's ``C``, else the protocol cell's, else None (the spec's)."""
        return self.user_budget.get("C", self.protocol_budget.get("C"))

    def _layers(self) -> list[dict[str, Any] | None]:
        """defaults < protocol < user (the task's ``[attack]`` comes first, in :func:`~roa_gym.config.resolve`)."""
        user = {k: v for k, v in self.user_budget.items() if k != "C"}
        cell = {k: v for k, v in self.protocol_budget.items() if k != "C"}
        return [None if self.protocol is not None else DEFAULT_BUDGET, cell, user]

    def config(self) -> AttackConfig:
        """The settings of each estimate, resolved once (:func:`roa_gym.config.resolve`) from :meth:`_layers`, with
        the callback's seed and the gradient mode in use."""
        res = resolve(self._task, *self._layers(), {"seed": self.seed}, where="the budget")
        return res.job(res.evaluation.norms_for(res.attack.p)[0], self._grad_used)

    def _build_loop(self):
        policy = self._policy = ModelPredictPolicy(self.model)
        requested = None if self.grad == "auto" else self.grad
        if self._is_factory():
            grad = requested or resolve_grad(None)  # the factory builds its loop for the mode: auto is fd-forward
            return self.eval_task(policy, grad), grad
        return build_loop(self._resolve_task(), policy, requested, n_envs=self.n_envs)

    # -- SB3 hooks -----------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        for path in (self.log_path, self.best_model_save_path):
            if path is not None:
                os.makedirs(path, exist_ok=True)
        if self.callback_on_new_best is not None:
            self.callback_on_new_best.init_callback(self.model)

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq != 0:
            return True
        est = self.evaluate()
        continue_training = True
        if self.target_radius is not None and est.radius >= self.target_radius:
            if self.verbose:
                _log.info(f"ROACallback: radius {est.radius:.4g} >= target {self.target_radius:.4g}; stopping training")
            continue_training = False
        if self.last_improved and self.callback_on_new_best is not None:
            continue_training = self.callback_on_new_best.on_step() and continue_training
        if continue_training and self.callback is not None:  # EvalCallback's order: after_eval last, if going on
            continue_training = self._on_event()
        return continue_training

    def update_child_locals(self, locals_: dict[str, Any]) -> None:
        """Pass the training loop's locals on to both child callbacks."""
        for cb in (self.callback, self.callback_on_new_best):
            if cb is not None:
                cb.update_locals(locals_)

    # -- one evaluation ------------------------------------------------------------------------------
    def _return_env_factory(self):
        src = self.eval_env if self.eval_env is not None else self._task
        if isinstance(src, (str, os.PathLike)):
            src = self.eval_env = load_task(str(src))
        if hasattr(src, "make_env"):
            return src.make_env
        if callable(src):
            return src
        raise ValueError(f"expected eval_env a task or a zero-argument env factory, actual value: {src!r}")

    def _episodes(self) -> tuple[float, float, float]:
        """(mean, std, mean length) of the return episodes, through the one episode loop."""
        stats = run_episodes(self._return_env_factory(), self._policy.act, self.n_eval_episodes, seed=self.seed,
                             n_envs=min(8, self.n_eval_episodes))
        return stats.mean, stats.std, float(np.mean(stats.lengths))

    def _figure(self, est: ROAEstimate, logger: Any) -> Any:
        """Record the slice figure; return it (to close after the dump)."""
        from stable_baselines3.common.logger import Figure

        fig, grid = plot_roa_slice(self._loop, est, None, resolution=self.figure_resolution, seed=self.seed,
                                   title=f"ROA slice at {self.num_timesteps} steps (radius {est.radius:.3g})")
        logger.record("roa/slice", Figure(fig, close=True), exclude=_FIGURE_EXCLUDE)
        if math.isfinite(grid.r_inscribed):
            logger.record("roa/grid_r", float(grid.r_inscribed))
        return fig

    def evaluate(self, model: Any = None) -> ROAEstimate:
        """Estimate now, log, save, and return the estimate.

        Outside ``learn`` pass the model (``cb.evaluate(model)``, a loaded or fresh SB3 model): the scalars go to
        its logger only once it has one (``learn`` or ``model.set_logger`` gives it one). The child callbacks
        run from ``_on_step`` (during ``learn``), not from here.
        """
        if model is not None and model is not getattr(self, "model", None):
            self.init_callback(model)
            self._loop = None
        if getattr(self, "model", None) is None:
            raise ValueError("expected a model: call cb.evaluate(model) outside learn, or pass the callback to "
                             "model.learn(callback=cb)")
        if self._loop is None:
            self._resolve_task()
            self._loop, self._grad_used = self._build_loop()
        self._policy.refresh()  # this estimate's VecNormalize statistics
        warm = self.last_estimate if self.warm_start else None
        t0 = time.perf_counter()
        with torch_threads(self.threads):
            est = estimate_roa(self._loop, self.config(), C=self._C(), warm_start=warm)
        wall = time.perf_counter() - t0
        self.n_evaluations += 1
        ep = self._episodes() if self.n_eval_episodes else (math.nan, math.nan, math.nan)
        self.last_return = (ep[0], ep[1])
        self.last_estimate = est
        self.estimates.append(est)
        self.history.add(self.num_timesteps, est, self._grad_used, warm is not None, self._loop.spec.n, ep[:2])
        logger = getattr(self.model, "_logger", None)  # none before learn() or set_logger()
        fig = None
        if logger is not None:
            logger.record("roa/radius", float(est.radius))
            logger.record("roa/r_lo", float(est.r_lo))
            if math.isfinite(est.r_hi):  # no counterexample up to the cap: roa/at_cap says so, no inf scalar
                logger.record("roa/r_hi", float(est.r_hi))
            logger.record("roa/n_rollouts", int(est.n_rollouts))
            logger.record("roa/wall_s", float(wall))
            logger.record("roa/at_cap", int(est.at_cap))
            if self.n_eval_episodes:
                logger.record("roa/mean_return", float(ep[0]))
                logger.record("roa/std_return", float(ep[1]))
                logger.record("roa/mean_ep_length", float(ep[2]))
            if self.figure_every and (self.n_evaluations - 1) % self.figure_every == 0:
                fig = self._figure(est, logger)
        if self.log_path is not None:
            self.history.save(self.log_path)
        self.last_improved = est.radius > self.best_radius
        if self.last_improved:
            self.best_radius = est.radius
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_roa_model"))
        if self.verbose:
            ret = (f"; return {ep[0]:.2f} +/- {ep[1]:.2f} ({self.n_eval_episodes} episodes)"
                   if self.n_eval_episodes else "")
            _log.info(f"ROACallback @ {self.num_timesteps} steps: {est.summary()}{ret}")
        self._explain_zero(est)
        if logger is not None:
            logger.dump(self.num_timesteps)
        if fig is not None:  # the tensorboard format closes it; without one, nothing else would
            import matplotlib.pyplot as plt  # deferred: matplotlib only where a figure is drawn

            plt.close(fig)
        return est


__all__ = ["ROACallback", "ModelPredictPolicy", "ROAHistory", "DEFAULT_BUDGET"]
