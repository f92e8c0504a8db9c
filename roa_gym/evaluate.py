"""Evaluations: resolve an agent, a task and the settings into a plan, then run its episodes and estimates.

:func:`plan_evaluation` validates every setting (one :class:`~roa_gym.config.AttackConfig`), loads the task and
the policy and picks the gradient mode (:func:`choose_loop`: autodiff through the task's torch model where the
policy is differentiable, else finite differences through real env copies); nothing is rolled out yet, and
:meth:`EvaluationPlan.row_keys` gives the leaderboard keys it will write. :meth:`EvaluationPlan.run` returns the
:class:`~roa_gym.scorecard.Scorecard`. :func:`evaluate_agent` does both.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.closed_loop import resolve_grad
from roa_gym.config import (
    PROTOCOL_KEYS,
    AttackConfig,
    ConfigError,
    EvalSettings,
    Resolved,
    check_backend,
    parse_scale,
    resolve,
)
from roa_gym.errors import PolicyLoadError, check_keys
from roa_gym.leaderboard import row_identity, row_key
from roa_gym.paths import file_sha256
from roa_gym.policies import checkpoint_of, load_policy
from roa_gym.policies.hub import is_hub_url
from roa_gym.rollout import GymClosedLoop, PolicyLoader, stack_obs
from roa_gym.scorecard import (
    AgentInfo,
    EnvInfo,
    ReturnStats,
    Scorecard,
    package_versions,
    scale_text,
    task_file_sha256,
    utc_now,
)
from roa_gym.search import estimate_roa, flag_disagreement, refuted_by
from roa_gym.specs import spec_to_dict
from roa_gym.tasks import load_task
from roa_gym.threads import DEFAULT_THREADS, torch_threads

_log = logging.getLogger(__name__)


def run_episodes(make_env: Callable[[], Any], act: Callable[[Any], np.ndarray], episodes: int, *, seed: int = 0,
                 n_envs: int = 8, max_steps: int = 10_000, progress: Any = None) -> ReturnStats:
    """Undiscounted returns of ``episodes`` real episodes, with any batched ``act``.

    ``min(episodes, n_envs)`` env copies step in lockstep, with one ``act(obs_batch)`` per step over
    the copies still running; episode ``i`` resets with ``seed + i``, so results do not depend on
    ``n_envs`` (up to the last bits of a float32 network evaluated at another batch size). An episode
    ends when the env terminates or truncates (its ``TimeLimit``), or after ``max_steps``.

    Args:
        make_env: builds one env (e.g. ``task.make_env``).
        act: ``act(obs_batch) -> action_batch``, as :class:`roa_gym.policies.Policy.act`.
        episodes: number of episodes (0 gives an empty result).
        seed: reset seed of the first episode.
        n_envs: env copies in lockstep.
        max_steps: a cap on episode length for envs without a time limit.
        progress: optional tqdm-like object with ``update(n)`` (called once per finished episode).
    """
    if episodes <= 0:
        return ReturnStats(mean=float("nan"), std=float("nan"), episodes=0, seed=seed)
    k = max(1, min(int(n_envs), int(episodes)))
    envs = [make_env() for _ in range(k)]
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=int)
    try:
        for start in range(0, episodes, k):
            ids = list(range(start, min(start + k, episodes)))
            obs = [envs[j].reset(seed=seed + i)[0] for j, i in enumerate(ids)]
            running = list(range(len(ids)))
            t = 0
            while running and t < max_steps:
                actions = np.asarray(act(stack_obs([obs[j] for j in running])))
                still = []
                for a, j in zip(actions, running):
                    o, rew, term, trunc, _ = envs[j].step(a)
                    returns[ids[j]] += float(rew)
                    lengths[ids[j]] += 1
                    obs[j] = o
                    if term or trunc:
                        if progress is not None:
                            progress.update(1)
                    else:
                        still.append(j)
                running = still
                t += 1
            if progress is not None and running:
                progress.update(len(running))
    finally:
        for env in envs:
            env.close()
    return ReturnStats(mean=float(np.mean(returns)), std=float(np.std(returns)), episodes=int(episodes),
                       returns=tuple(float(v) for v in returns), lengths=tuple(int(v) for v in lengths), seed=seed)


def resolve_config(task: Any, **given: Any) -> AttackConfig:
    """The estimator settings of an evaluation (``resolve(task, given).attack``): explicit settings over the task's
    ``[attack]`` defaults over :class:`~roa_gym.config.AttackConfig`'s, horizon and delta from the spec; None means
    "the default". The gradient mode is None (auto) unless set.

    Raises:
        ConfigError: an invalid or unknown setting (one line, the nearest known key).
    """
    return resolve(task, given).attack


def settings_record(resolved: Resolved, task: Any, grad: str | None = None) -> dict[str, Any]:
    """The settings a scorecard records (``Scorecard.settings``): every estimator setting but the norm (recorded
    per estimate) and the seed (the scorecard's own), the norms and the scalings."""
    out = {k: v for k, v in resolved.attack.to_dict().items() if k not in ("p", "seed")}
    if grad is not None:
        out["grad"] = grad
    ev = resolved.evaluation
    out["norms"] = list(ev.norms_for(resolved.attack.p))
    out["scales"] = [None if x is None else list(x) for x in ev.scales_for(task.spec.n)]
    return out


def choose_loop(task: Any, policy: Any, grad: str | None) -> tuple[Any | None, str]:
    """The torch closed loop (or None) and the gradient mode to use (:func:`~roa_gym.closed_loop.resolve_grad`).

    ``grad="autodiff"`` needs the task's torch model and a differentiable policy; ``None`` picks
    autodiff when both exist and ``"fd-forward"`` through real env copies otherwise.

    Raises:
        ValueError: autodiff was asked for but is not available (the message names the fd modes).
    """
    if grad not in (None, "auto", "autodiff"):
        return None, grad
    why = ""
    loop = None
    if policy is not None and hasattr(policy, "torch_act") and not getattr(policy, "differentiable", False):
        why = f"the policy ({getattr(policy, 'algo', type(policy).__name__)}) has no differentiable torch path"
    else:
        loop = task.torch_loop(policy)
        if loop is None:
            why = f"task {task.name!r} ({task.env_id}, obs {task.obs}) has no torch model"
    mode = resolve_grad(grad, loop, why=why)
    return (loop if mode == "autodiff" else None), mode


def build_loop(task: Any, policy: Any, grad: str | None, *, n_envs: int = 64, workers: int = 1,
               backend: str | None = None, worker_policy: Any = None) -> tuple[Any, str]:
    """The closed loop for a gradient mode, and the mode actually used (see :func:`choose_loop`);
    the finite-difference modes roll out real env copies (:class:`roa_gym.rollout.GymClosedLoop`, with
    ``workers`` rollout workers on ``backend``). ``worker_policy``: what the workers load the policy from (a
    :class:`~roa_gym.rollout.PolicyLoader`), instead of a pickled copy of ``policy``."""
    loop, grad = choose_loop(task, policy, grad)
    if loop is not None:
        return loop, grad

    inline = check_backend(backend, workers) == "inline"
    source = policy if inline or worker_policy is None else worker_policy
    return GymClosedLoop(task, source, n_envs=n_envs, workers=workers, backend=backend), grad


def load_agent(agent: Any, task: Any) -> Any:
    """``load_policy(agent, env=...)`` against a fresh env of the task (its spaces checked), the env closed after."""
    env = task.make_env()
    try:
        return load_policy(agent, env=env)  # None: autonomous, refused where the env needs an action
    finally:
        env.close()


def load_worker_policy(agent: Any, task: Any, sha256: str = "") -> Any:
    """The policy as :func:`plan_evaluation` loads it (``load_policy(agent, env=task.make_env())``), in a rollout
    worker; ``sha256``: the checkpoint the driver loaded, checked (a node with another file would roll out
    another policy)."""
    policy = load_agent(agent, task)
    got = str(getattr(policy, "sha256", "") or "")
    if sha256 and got != sha256:
        raise PolicyLoadError(f"expected the checkpoint of {agent} with sha256 {sha256[:12]} in this rollout worker "
                              f"(pid {os.getpid()}), actual value: sha256 {got[:12]}; give every node the same files")
    return policy


def _worker_policy(agent: Any, task: Any, policy: Any) -> Any:
    """A :class:`~roa_gym.rollout.PolicyLoader` that loads ``agent`` in each rollout worker (a file's absolute
    path, the sha256 checked), or None where the source is no path or ``module:callable`` (the workers then get
    a pickled copy of the loaded policy)."""
    if agent is None or not isinstance(agent, (str, os.PathLike)):
        return None
    src = os.path.abspath(agent) if os.path.exists(agent) else str(agent)
    pinned = str(getattr(policy, "source", "") or "")
    if is_hub_url(src) and is_hub_url(pinned):
        src = pinned  # hf://REPO@COMMIT/FILE, as the driver loaded it: each worker reads its cache, no request
    return PolicyLoader(load_worker_policy, (src, task, str(getattr(policy, "sha256", "") or "")))


def _agent_name(path: str, card: Any) -> str:
    """The agent's default name: a bundle's model-card name, an rl-zoo run as ``<algo>/<EnvId>_1``, else the
    checkpoint's file or folder name."""
    name = Path(path.rstrip("/")).name if path else "autonomous"
    if re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$", path) and not os.path.exists(path):
        name = path.split(":", 1)[1]  # module:callable
    if name.endswith((".zip", ".pt", ".onnx")):
        name = name.rsplit(".", 1)[0]
    card_name = getattr(card, "name", None)
    folder = getattr(card, "folder", None)
    is_bundle = folder is not None and (Path(folder) / "agent.toml").is_file()
    if isinstance(card_name, str) and card_name.strip() and is_bundle:
        name = card_name.strip()  # a bundle is named by its model card (an rl-zoo run's made-up card is not one)
    # an rl-zoo run folder "<algo>/<EnvId>_1": name it after the algorithm too
    if name.endswith("_1") and Path(path).parent.name:
        name = f"{Path(path).parent.name}/{name}"
    return name


def _source_text(agent: Any) -> str:
    if is_hub_url(agent):
        return agent  # a Hugging Face Hub address, not a path (Path would fold its "//")
    return "" if agent is None else (Path(agent).as_posix() if isinstance(agent, (str, os.PathLike)) else str(agent))


def describe_agent(agent: Any, policy: Any) -> AgentInfo:
    """AgentInfo from the source as given and the loaded policy."""
    path = _source_text(agent)
    sha = str(getattr(policy, "sha256", "") or "")
    algo = str(getattr(policy, "algo", "") or ("none" if policy is None else type(policy).__name__))
    return AgentInfo(path=path, sha256=sha, algorithm=algo, name=_agent_name(path, getattr(policy, "card", None)))


def identify_agent(agent: Any) -> AgentInfo:
    """The name and checkpoint sha256 :func:`describe_agent` gives the loaded policy, without loading it: hashes
    the checkpoint file and reads a bundle's model card (a suite's "done?" test). ``algorithm`` is the card's,
    else ""."""
    path = _source_text(agent)
    ck, card = checkpoint_of(agent)
    return AgentInfo(path=path, sha256=file_sha256(ck) if ck is not None else "",
                     algorithm=str(getattr(card, "algorithm", "") or ""), name=_agent_name(path, card))


def row_keys(info: AgentInfo, task: Any, estimates: Sequence[tuple[AttackConfig, Any]], episodes: int) -> list[str]:
    """The leaderboard keys of an agent's rows on a task: one per (estimate settings, scaling C)."""
    sha = task_file_sha256(task)
    return [row_key(row_identity(agent=info.name, agent_sha256=info.sha256, task=task.name, task_sha256=sha,
                                 config=cfg, scale=sc, episodes=episodes)) for cfg, sc in estimates]


@dataclass
class EvaluationPlan:
    """Everything an evaluation will do, resolved but not run: the task, the loaded policy, the
    settings (resolved once: :class:`~roa_gym.config.Resolved`) and the gradient mode. :meth:`row_keys` gives the
    leaderboard keys the evaluation will produce, so a suite can skip work already done.

    Build one with :func:`plan_evaluation`; :meth:`run` returns the :class:`Scorecard`.
    """
    agent: Any
    task: Any
    policy: Any
    info: AgentInfo
    resolved: Resolved
    grad: str
    torch_loop: Any = None
    worker_policy: Any = None

    # views of the one resolved store (nothing here is kept twice)
    @property
    def config(self) -> AttackConfig:
        """The estimator settings (the norm and seed set per estimate by :meth:`job_config`)."""
        return self.resolved.attack

    @property
    def evaluation(self) -> EvalSettings:
        return self.resolved.evaluation

    @property
    def norms(self) -> tuple[str, ...]:
        """The norms, one estimate each (default: the task's)."""
        return self.evaluation.norms_for(self.config.p)

    @property
    def seed(self) -> int:
        return self.evaluation.seed

    @property
    def episodes(self) -> int:
        return self.evaluation.episodes

    @property
    def n_envs(self) -> int:
        return self.evaluation.n_envs

    @property
    def workers(self) -> int:
        return self.evaluation.workers

    @property
    def backend(self) -> str | None:
        return self.evaluation.backend

    @property
    def settings(self) -> dict[str, Any]:
        """The settings as the scorecard records them (:func:`settings_record`), the norms and scales included."""
        return settings_record(self.resolved, self.task)

    def loop(self) -> Any:
        """The closed loop the estimates run on: the task's torch loop (autodiff), else real env copies
        (:class:`~roa_gym.rollout.GymClosedLoop`) with the plan's ``n_envs``, ``workers`` and ``backend``, the
        workers loading the policy from its source. Close it after use unless it is ``torch_loop``."""
        if self.torch_loop is not None:
            return self.torch_loop
        loop, _ = build_loop(self.task, self.policy, self.grad, n_envs=self.n_envs, workers=self.workers,
                             backend=self.backend, worker_policy=self.worker_policy)
        return loop

    def job_config(self, p: Any = None) -> AttackConfig:
        """The settings of the estimate under norm p (default the first): the plan's, with its gradient mode and
        seed. Every estimate of every command is built from this."""
        return self.resolved.job(self.norms[0] if p is None else p, self.grad)

    def jobs(self) -> list[tuple[str, tuple[float, ...] | None]]:
        """(norm, scale) pairs, one estimate each."""
        return [(p, sc) for p in self.norms for sc in self.evaluation.scales_for(self.task.spec.n)]

    def row_keys(self) -> list[str]:
        """Leaderboard keys of the rows this evaluation produces (see :mod:`roa_gym.leaderboard`)."""
        return row_keys(self.info, self.task, [(self.job_config(p), sc) for p, sc in self.jobs()], self.episodes)

    def _reconcile(self, loop, estimates: list) -> list:
        """Make the estimates of one agent consistent across norms and scalings.

        A counterexample found under one metric fails under every metric; if it lies inside another
        estimate's ball (its norm there is below that estimate's r_lo), that estimate is rerun once,
        warm-started from all the others, so the table never shows a radius that another column's
        counterexample refutes.
        """

        out = list(estimates)
        for i, (e, (p, sc)) in enumerate(zip(estimates, self.jobs())):
            if not refuted_by(e, estimates, loop.spec):
                continue
            out[i] = estimate_roa(loop, self.job_config(p),
                                  C=None if sc is None else np.diag(np.asarray(sc, dtype=float)),
                                  warm_start=[o for j, o in enumerate(estimates) if j != i])
        return out

    def run(self, *, progress: bool | None = None, threads: int | None = DEFAULT_THREADS) -> Scorecard:
        """Run the episodes and the estimates.

        Args:
            progress: tqdm bars on stderr; None (default): where stderr is a terminal. Each estimate also logs a
                line when it starts and ends (logger ``roa_gym.evaluate``; ``roa_gym.log.enable()`` shows them).
            threads: torch threads for the run, restored after (:func:`roa_gym.threads.torch_threads`; None: as
                they are).
        """
        progress = sys.stderr.isatty() if progress is None else bool(progress)
        t0 = time.perf_counter()
        with torch_threads(threads):
            bar = _bar(progress, total=self.episodes, desc="return episodes", unit="ep")
            returns = run_episodes(self.task.make_env, self.policy.act, self.episodes, seed=self.seed,
                                   n_envs=min(self.n_envs, 16), progress=bar)
            if bar is not None:
                bar.close()
            estimates = self._estimates(progress)
        return self._scorecard(returns, estimates, time.perf_counter() - t0)

    def _estimates(self, progress: bool) -> list:
        """One estimate per (norm, scale), each warm-started from the ones before, then made consistent."""
        loop = self.loop()
        estimates: list = []
        try:
            for p, sc in self.jobs():
                C = None if sc is None else np.diag(np.asarray(sc, dtype=float))
                label = f"ROA l{p}" + ("" if sc is None else " " + scale_text(sc)) + f" ({self.grad})"
                _log.info(f"{self.info.name} on {self.task.name}: {label} ...")
                bar = _bar(progress, total=None, desc=label, unit="level")
                # Earlier estimates (other norms / scalings) warm-start this one: a counterexample of
                # the l2 search is a candidate for the linf search too, which keeps the radii consistent.
                estimates.append(estimate_roa(loop, self.job_config(p), C=C, progress=_level_reporter(bar),
                                              warm_start=list(estimates) or None))
                if bar is not None:
                    bar.close()
                _log.info(f"{self.info.name} on {self.task.name}: {label}: {estimates[-1].summary()}")
            return flag_disagreement(self._reconcile(loop, estimates))
        finally:
            if loop is not self.torch_loop and callable(getattr(loop, "close", None)):
                loop.close()

    def _scorecard(self, returns: ReturnStats, estimates: list, wall_s: float) -> Scorecard:
        task = self.task
        env = EnvInfo(id=str(task.env_id), task=str(task.name), spec=spec_to_dict(task.spec), obs=str(task.obs),
                      frame_stack=int(getattr(task, "frame_stack", 1) or 1),
                      action_repeat=int(getattr(task, "action_repeat", 1) or 1))
        resolved = {**settings_record(self.resolved, task, self.grad), "episodes": self.episodes}
        return Scorecard(agent=self.info, env=env, returns=returns, estimates=tuple(estimates),
                         versions=package_versions(), seed=self.seed, created_at=utc_now(),
                         task_path=_rel(str(getattr(task, "path", "") or "")), task_sha256=task_file_sha256(task),
                         scales=tuple(sc for _, sc in self.jobs()), settings=resolved, wall_s=wall_s,
                         provenance=dict(getattr(self.policy, "provenance", None) or {}))  # a hub download's


def _level_reporter(bar: Any) -> Callable[[Any], None]:
    """``estimate_roa``'s ``progress``: each level to the bar (if any) and, at debug level, to the log."""
    def on_level(lvl: Any) -> None:
        _log.debug(f"level r={lvl.r:.4g}: {'counterexample' if lvl.found else 'none found'} "
                   f"({lvl.n_rollouts} rollouts)")
        if bar is not None:
            bar.set_postfix_str(f"r={lvl.r:.4g} {'counterexample' if lvl.found else 'none found'}", refresh=False)
            bar.update(1)

    return on_level


def check_protocol(protocol: Any, *, where: str = "protocol") -> dict[str, Any]:
    """A protocol cell as a settings layer (:func:`roa_gym.config.resolve`), its keys checked.

    Raises:
        ConfigError: an unknown key (naming the nearest known one).
    """
    cell = dict(protocol)
    check_keys(cell, PROTOCOL_KEYS, where=where, file="(arguments)", error=ConfigError)
    return cell


def plan_evaluation(
    agent: Any,
    task: Any,
    *,
    norms: Sequence[Any] | None = None,
    scales: Sequence[Any] | None = None,
    seed: int | None = None,
    episodes: int | None = None,
    n_envs: int | None = None,
    workers: int | None = None,
    backend: str | None = None,
    policy: Any = None,
    name: str | None = None,
    group: str | None = None,
    protocol: Any = None,
    defaults: Any = None,
    **settings: Any,
) -> EvaluationPlan:
    """Resolve an evaluation (arguments as :func:`evaluate_agent`): validate every setting, load the
    task and the policy, pick the gradient mode. Nothing is rolled out yet.

    The settings resolve once (:func:`roa_gym.config.resolve`), in the order task < ``defaults`` < ``protocol`` <
    the explicit arguments (None: not given)."""
    if isinstance(task, (str, os.PathLike)):
        task = load_task(str(task))
    if "p" in settings or "seed" in settings:
        raise ValueError("expected the norms as norms=[...] and the seed as seed=..., actual value: "
                         f"{sorted({'p', 'seed'} & set(settings))} among the estimator settings")
    given = {"norms": norms, "scales": scales, "seed": seed, "episodes": episodes, "n_envs": n_envs,
             "workers": workers, "backend": backend, **settings}
    resolved = resolve(task, defaults, None if protocol is None else check_protocol(protocol), given)
    resolved.evaluation.scales_for(task.spec.n)  # a bad scale fails here, before anything loads
    worker_policy = None
    if policy is None:
        policy = load_agent(agent, task)
        worker_policy = _worker_policy(agent, task, policy)
    info = describe_agent(agent, policy)
    card = getattr(policy, "card", None)
    differ = card.frames_differ(task) if hasattr(card, "frames_differ") else []
    if differ:
        _log.warning(f"{info.name} was trained on other frames than task {task.name} renders ({'; '.join(differ)}): "
                     f"its radius there is another closed loop's; its card's task is {card.task}")
    if name is not None:
        if not isinstance(name, str) or not name.strip() or "\n" in name:
            raise ValueError(f"expected a one-line agent name, actual value: {name!r}")
        info = dataclasses.replace(info, name=name.strip())
    if group is not None:
        if not isinstance(group, str) or "\n" in group:
            raise ValueError(f"expected a one-line group name, actual value: {group!r}")
        info = dataclasses.replace(info, group=group.strip())
    loop, grad_used = choose_loop(task, policy, resolved.attack.grad)
    return EvaluationPlan(agent=agent, task=task, policy=policy, info=info, resolved=resolved, grad=grad_used,
                          torch_loop=loop, worker_policy=worker_policy)


def evaluate_agent(agent: Any, task: Any, *, progress: bool | None = None, threads: int | None = DEFAULT_THREADS,
                   **kwargs: Any) -> Scorecard:
    """Evaluate one agent on one task: return statistics, ROA estimates, provenance.

    ``plan_evaluation(agent, task, **kwargs).run(progress=progress, threads=threads)``: the arguments are
    :func:`plan_evaluation`'s, and ``progress`` and ``threads``.

    Args:
        agent: the policy source (bundle folder, SB3 zip, rl-zoo run folder, TorchScript file,
            ``module:callable``), or None for an autonomous system.
        task: a :class:`roa_gym.tasks.Task`, or its name / file / env id.
        norms: norms of the candidate ball, e.g. ``["2", "inf"]`` (default: the task's ``p``).
        scales: scalings C, each None/"spec" (the spec's C), "identity", or a diagonal.
        **settings: estimator settings, fields of :class:`~roa_gym.config.AttackConfig` (horizon, delta, grad,
            restarts, steps, rtol, n_check, check_budget, ...); None takes the task's ``[attack]`` default (then
            AttackConfig's). ``grad=None`` picks autodiff where the task has a torch model and the policy is
            differentiable, else ``"fd-forward"`` through real env copies.
        seed: seeds the episodes (episode i resets with seed + i) and every estimate (default 0).
        episodes: number of return episodes (default 10).
        n_envs, workers: env copies / rollout workers of the black-box rollout engine (default 64, 1).
        backend: where the rollout workers run: ``"process"`` (default for ``workers > 1``), ``"ray"`` (``workers``
            Ray actors; see :class:`~roa_gym.rollout.GymClosedLoop`) or ``"inline"`` (this process, one worker).
        policy: an already loaded policy (skips :func:`~roa_gym.policies.load_policy`).
        name: the agent's name on the scorecard and the leaderboard (default: the bundle's model-card name, else
            the checkpoint's file or folder name).
        group: the agent family this agent's training seed belongs to (the leaderboard reports an interval over a
            group's seeds), "" or None for none.
        protocol: a suite's cell, as a mapping (its ``[protocol]`` merged with one ``[[settings]]`` entry, keys
            :data:`PROTOCOL_KEYS`; :func:`roa_gym.suites.protocol_cells` reads them from a suite file): its norms,
            scalings, estimator settings, seed and episodes, so the rows match the suite's. Arguments given
            explicitly (not None) override it.
        progress: tqdm progress bars on stderr (default: where stderr is a terminal); each estimate also logs its
            start and its one-line summary (``roa_gym.log.enable()`` shows them).
        threads: torch threads during the run, restored after (default 1, as the CLI: two threads ran ~10x slower
            for these small networks on a busy 2-core machine; None leaves torch's setting).

    Returns:
        The :class:`Scorecard`.

    Example:
        >>> card = evaluate_agent(None, "cubic", horizon=20, restarts=1, steps=2, n_check=0, episodes=0)
        >>> card.estimates[0].radius > 0
        True
    """
    return plan_evaluation(agent, task, **kwargs).run(progress=progress, threads=threads)


def _rel(path: str) -> str:
    """A task path relative to the working directory where it lies below it (portable scorecards)."""
    if not path:
        return ""
    p = Path(path).resolve()
    try:
        return p.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def _bar(progress: bool, **kw: Any):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(leave=False, dynamic_ncols=True, **kw)


__all__ = ["EvaluationPlan", "plan_evaluation", "evaluate_agent", "check_protocol", "PROTOCOL_KEYS",
           "run_episodes", "parse_scale", "resolve_config", "settings_record", "build_loop", "choose_loop",
           "describe_agent"]
