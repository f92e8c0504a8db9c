"""Evaluations: resolve an agent, a task and the settings into a plan, then run its episodes and estimates.

:func:`plan_evaluation` validates every setting (one :class:`~roa_gym.config.AttackConfig`), loads the task and
the policy and picks the gradient mode (:func:`choose_loop`: autodiff through the task's torch model where the
policy is differentiable, else finite differences through real env copies); nothing is rolled out yet, and
:meth:`EvaluationPlan.row_keys` gives the leaderboard keys it will write. :meth:`EvaluationPlan.run` returns the
:class:`~roa_gym.scorecard.Scorecard`. :func:`evaluate_agent` does both.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.config import FIELDS, AttackConfig
from roa_gym.rollout import stack_obs
from roa_gym.scorecard import (
    AgentInfo,
    EnvInfo,
    ReturnStats,
    Scorecard,
    _scale_text,
    package_versions,
    task_file_sha256,
    utc_now,
)
from roa_gym.specs import norm_label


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


def parse_scale(scale: Any, n: int) -> tuple[float, ...] | None:
    """A scaling choice as the diagonal of C: None/"spec" -> the spec's C, "identity"/"I" -> ones,
    "a,b,..." or a sequence -> that diagonal (length n, positive, finite)."""
    if scale is None:
        return None
    if isinstance(scale, str):
        s = scale.strip().lower()
        if s in ("spec", "default"):
            return None
        if not s:  # an empty --scale "" is a mistake (say spec), not a quiet default
            raise ValueError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers, "
                             f"actual value: {scale!r} (empty)")
        if s in ("identity", "i", "eye", "none", "1"):
            return (1.0,) * n
        try:
            vals = [float(v) for v in s.replace(";", ",").split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers, "
                             f"actual value: {scale!r}") from None
    else:
        vals = [float(v) for v in scale]
    if len(vals) != n or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"expected --scale 'spec', 'identity' or {n} comma-separated positive numbers "
                         f"(the diagonal of C), actual value: {scale!r}")
    return tuple(vals)


#: The estimator settings a scorecard records (every AttackConfig field but the norm, recorded per estimate, and the
#: seed, the evaluation's own).
_ATTACK_KEYS = tuple(k for k in FIELDS if k not in ("p", "seed"))


def resolve_config(task: Any, **given: Any) -> AttackConfig:
    """The estimator settings of an evaluation: explicit settings over the task's ``[attack]`` defaults over
    :class:`~roa_gym.config.AttackConfig`'s, horizon and delta from the spec; None means "the default". The
    norm ``p`` is the task's (an evaluation's norms come separately), the gradient mode None (auto) unless set.

    Raises:
        ConfigError: an invalid or unknown setting (one line, the nearest known key).
    """
    defaults = dict(getattr(task, "attack", None) or {})
    where = getattr(task, "path", None) or getattr(task, "name", "the task")
    base = AttackConfig.from_mapping(defaults, where="[attack]", file=where, base=AttackConfig(grad=None))
    return base.merged(**given).resolved(task.spec)


def resolve_settings(task: Any, **given: Any) -> dict[str, Any]:
    """:func:`resolve_config` as the dict a scorecard records (``settings``), with the norms and scales lists.

    ``norms`` (default the task's ``p``) and ``scales`` (default the spec's C) are lists; every other keyword is
    an :class:`~roa_gym.config.AttackConfig` field.
    """
    norms = given.pop("norms", None)
    scales = given.pop("scales", None)
    return _settings_view(task, resolve_config(task, **given), norms, scales)


def _settings_view(task: Any, cfg: AttackConfig, norms: Sequence[Any] | None, scales: Sequence[Any] | None) -> dict:
    out = {k: v for k, v in cfg.to_dict().items() if k not in ("p", "seed")}
    if norms is None or len(norms) == 0:
        norms = [cfg.p]
    out["norms"] = [norm_label(p) for p in norms]
    out["scales"] = [parse_scale(s, task.spec.n) for s in (scales or [None])]
    return out



def choose_loop(task: Any, policy: Any, grad: str | None) -> tuple[Any | None, str]:
    """The torch closed loop (or None) and the gradient mode to use.

    ``grad="autodiff"`` needs the task's torch model and a differentiable policy; ``None`` picks
    autodiff when both exist and ``"fd-forward"`` through real env copies otherwise.

    Raises:
        ValueError: autodiff was asked for but is not available (the message names the fd modes).
    """
    if grad not in (None, "autodiff"):
        return None, grad
    why = ""
    loop = None
    if policy is not None and hasattr(policy, "torch_act") and not getattr(policy, "differentiable", False):
        why = f"the policy ({getattr(policy, 'algo', type(policy).__name__)}) has no differentiable torch path"
    else:
        loop = task.torch_loop(policy)
        if loop is None:
            why = f"task {task.name!r} ({task.env_id}, obs {task.obs}) has no torch model"
    if loop is not None:
        return loop, "autodiff"
    if grad == "autodiff":
        raise ValueError(f"expected a differentiable closed loop for --grad autodiff, actual value: {why}; "
                         f"use --grad fd-forward or fd-central (model-free)")
    return None, "fd-forward"


def build_loop(task: Any, policy: Any, grad: str | None, *, n_envs: int = 64, workers: int = 1,
               backend: str | None = None, worker_policy: Any = None) -> tuple[Any, str]:
    """The closed loop for a gradient mode, and the mode actually used (see :func:`choose_loop`);
    the finite-difference modes roll out real env copies (:class:`roa_gym.rollout.GymClosedLoop`, with
    ``workers`` rollout workers on ``backend``). ``worker_policy``: what the workers load the policy from (a
    :class:`~roa_gym.rollout.PolicyLoader`), instead of a pickled copy of ``policy``."""
    loop, grad = choose_loop(task, policy, grad)
    if loop is not None:
        return loop, grad
    from roa_gym.backends import check_backend
    from roa_gym.rollout import GymClosedLoop

    inline = check_backend(backend, workers) == "inline"
    source = policy if inline or worker_policy is None else worker_policy
    return GymClosedLoop(task, source, n_envs=n_envs, workers=workers, backend=backend), grad


def load_agent(agent: Any, task: Any) -> Any:
    """``load_policy(agent, env=...)`` against a fresh env of the task (its spaces checked), the env closed after."""
    from roa_gym.policies import load_policy

    env = task.make_env()
    try:
        return load_policy(agent, env=env)  # None: autonomous, refused where the env needs an action
    finally:
        env.close()


def load_worker_policy(agent: Any, task: Any, sha256: str = "") -> Any:
    """The policy as :func:`plan_evaluation` loads it (``load_policy(agent, env=task.make_env())``), in a rollout
    worker; ``sha256``: the checkpoint the driver loaded, checked (a node with another file would roll out
    another policy)."""
    from roa_gym.errors import PolicyLoadError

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
    from roa_gym.rollout import PolicyLoader

    if agent is None or not isinstance(agent, (str, os.PathLike)):
        return None
    src = os.path.abspath(agent) if os.path.exists(agent) else str(agent)
    return PolicyLoader(load_worker_policy, (src, task, str(getattr(policy, "sha256", "") or "")))


def _agent_name(path: str, card: Any) -> str:
    """The agent's default name: a bundle's model-card name, an rl-zoo run as ``<algo>/<EnvId>_1``, else the
    checkpoint's file or folder name."""
    name = Path(path.rstrip("/")).name if path else "autonomous"
    if re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$", path) and not os.path.exists(path):
        name = path.split(":", 1)[1]  # module:callable
    if name.endswith(".zip") or name.endswith(".pt"):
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
    from roa_gym.paths import file_sha256
    from roa_gym.policies import checkpoint_of

    path = _source_text(agent)
    ck, card = checkpoint_of(agent)
    return AgentInfo(path=path, sha256=file_sha256(ck) if ck is not None else "",
                     algorithm=str(getattr(card, "algorithm", "") or ""), name=_agent_name(path, card))


def row_keys(info: AgentInfo, task: Any, estimates: Sequence[tuple[AttackConfig, Any]], episodes: int) -> list[str]:
    """The leaderboard keys of an agent's rows on a task: one per (estimate settings, scaling C)."""
    from roa_gym.leaderboard import row_identity, row_key

    sha = task_file_sha256(task)
    return [row_key(row_identity(agent=info.name, agent_sha256=info.sha256, task=task.name, task_sha256=sha,
                                 config=cfg, scale=sc, episodes=episodes)) for cfg, sc in estimates]


@dataclass
class EvaluationPlan:
    """Everything an evaluation will do, resolved but not run: the task, the loaded policy, the
    concrete estimator settings and the gradient mode. :meth:`row_keys` gives the leaderboard keys
    the evaluation will produce, so a suite can skip work already done.

    Build one with :func:`plan_evaluation`; :meth:`run` returns the :class:`Scorecard`.
    """

    agent: Any
    task: Any
    policy: Any
    info: AgentInfo
    settings: dict
    grad: str
    seed: int
    episodes: int
    n_envs: int = 64
    workers: int = 1
    torch_loop: Any = None
    config: AttackConfig | None = None
    backend: str | None = None
    worker_policy: Any = None

    def loop(self) -> Any:
        """The closed loop the estimates run on: the task's torch loop (autodiff), else real env copies
        (:class:`~roa_gym.rollout.GymClosedLoop`) with the plan's ``n_envs``, ``workers`` and ``backend``, the
        workers loading the policy from its source. Close it after use unless it is ``torch_loop``."""
        if self.torch_loop is not None:
            return self.torch_loop
        loop, _ = build_loop(self.task, self.policy, self.grad, n_envs=self.n_envs, workers=self.workers,
                             backend=self.backend, worker_policy=self.worker_policy)
        return loop

    def job_config(self, p: Any) -> AttackConfig:
        """The settings of the estimate under norm p: the plan's, with its gradient mode and seed."""
        cfg = self.config if self.config is not None else resolve_config(self.task)
        return cfg.merged(p=p, grad=self.grad, seed=self.seed)

    def jobs(self) -> list[tuple[str, tuple[float, ...] | None]]:
        """(norm, scale) pairs, one estimate each."""
        return [(p, sc) for p in self.settings["norms"] for sc in self.settings["scales"]]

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
        from roa_gym.search import estimate_roa
        from roa_gym.specs import norm

        spec = loop.spec
        out = list(estimates)
        for i, (e, (p, sc)) in enumerate(zip(estimates, self.jobs())):
            C = np.asarray(e.C, dtype=float)
            cex = [np.asarray(o.counterexample, float) for j, o in enumerate(estimates)
                   if j != i and o.counterexample is not None]
            if not cex or min(float(norm(C @ spec.diff(x), e.p)) for x in cex) >= e.r_lo:
                continue
            out[i] = estimate_roa(loop, self.job_config(p),
                                  C=None if sc is None else np.diag(np.asarray(sc, dtype=float)),
                                  warm_start=[o for j, o in enumerate(estimates) if j != i])
        return out

    def run(self, *, progress: bool = False) -> Scorecard:
        """Run the episodes and the estimates."""
        from roa_gym.search import estimate_roa, flag_disagreement
        from roa_gym.specs import spec_to_dict

        t0 = time.perf_counter()
        task, s = self.task, self.settings
        bar = _bar(progress, total=self.episodes, desc="return episodes", unit="ep")
        returns = run_episodes(task.make_env, self.policy.act, self.episodes, seed=self.seed,
                               n_envs=min(self.n_envs, 16), progress=bar)
        if bar is not None:
            bar.close()
        loop = self.loop()
        estimates = []
        try:
            for p, sc in self.jobs():
                C = None if sc is None else np.diag(np.asarray(sc, dtype=float))
                label = f"ROA l{p}" + ("" if sc is None else " " + _scale_text(sc)) + f" ({self.grad})"
                bar = _bar(progress, total=None, desc=label, unit="level")

                def on_level(lvl, bar=bar):
                    if bar is not None:
                        bar.set_postfix_str(f"r={lvl.r:.4g} {'counterexample' if lvl.found else 'none found'}",
                                            refresh=False)
                        bar.update(1)

                # Earlier estimates (other norms / scalings) warm-start this one: a counterexample of
                # the l2 search is a candidate for the linf search too, which keeps the radii consistent.
                estimates.append(estimate_roa(loop, self.job_config(p), C=C, progress=on_level,
                                              warm_start=list(estimates) or None))
                if bar is not None:
                    bar.close()
            estimates = flag_disagreement(self._reconcile(loop, estimates))
        finally:
            if loop is not self.torch_loop and callable(getattr(loop, "close", None)):
                loop.close()
        task_path = str(getattr(task, "path", "") or "")
        task_sha = task_file_sha256(task)
        env = EnvInfo(id=str(task.env_id), task=str(task.name), spec=spec_to_dict(task.spec), obs=str(task.obs),
                      frame_stack=int(getattr(task, "frame_stack", 1) or 1),
                      action_repeat=int(getattr(task, "action_repeat", 1) or 1))
        resolved = {**{k: s[k] for k in _ATTACK_KEYS if k in s}, "grad": self.grad, "norms": list(s["norms"]),
                    "scales": [None if x is None else list(x) for x in s["scales"]], "episodes": self.episodes}
        return Scorecard(agent=self.info, env=env, returns=returns, estimates=tuple(estimates),
                         versions=package_versions(), seed=self.seed, created_at=utc_now(), task_path=_rel(task_path),
                         task_sha256=task_sha, scales=tuple(sc for _, sc in self.jobs()), settings=resolved,
                         wall_s=time.perf_counter() - t0)


#: Keys of a protocol cell (a suite's ``[protocol]`` merged with one ``[[settings]]`` entry; :func:`plan_evaluation`'s
#: ``protocol``): the norms and scalings, every estimator setting (:class:`~roa_gym.config.AttackConfig`'s fields but
#: the norm and the seed), the evaluation's own, and the seeds as a list.
PROTOCOL_KEYS = ("norm", "scale", *(k for k in FIELDS if k not in ("p", "seed")), "episodes", "seeds", "n_envs",
                 "workers", "backend")
#: The protocol keys that are the evaluation's own, not estimator settings.
_EVALUATION_KEYS = ("norm", "scale", "episodes", "seeds", "n_envs", "workers", "backend")
_DEFAULTS = {"seed": 0, "episodes": 10, "n_envs": 64, "workers": 1}


def _as_list(v: Any, *, nested: bool = False) -> list | None:
    """A protocol's norm or scale as a list (a scale is itself a list or a string: a list of them is a list of
    scales)."""
    if v is None:
        return None
    if nested:
        return list(v) if isinstance(v, list) and (not v or isinstance(v[0], (list, str))) else [v]
    return list(v) if isinstance(v, list) else [v]


def protocol_arguments(protocol: Any, *, where: str = "protocol") -> dict[str, Any]:
    """A protocol cell as :func:`plan_evaluation`'s keyword arguments (norms, scales, seed, episodes, n_envs,
    workers, backend and the estimator settings).

    Raises:
        ConfigError: an unknown key (naming the nearest known one), or several seeds (one evaluation per seed:
            pass ``seed=`` for each).
    """
    from roa_gym.config import ConfigError
    from roa_gym.errors import check_keys

    if not isinstance(protocol, dict):
        protocol = dict(protocol)
    check_keys(protocol, PROTOCOL_KEYS, where=where, file="(arguments)", error=ConfigError)
    out: dict[str, Any] = {k: v for k, v in protocol.items() if k not in _EVALUATION_KEYS}
    out["norms"] = _as_list(protocol.get("norm"))
    out["scales"] = _as_list(protocol.get("scale"), nested=True)
    for k in ("episodes", "n_envs", "workers", "backend"):
        out[k] = protocol.get(k)
    seeds = protocol.get("seeds")
    if seeds is not None:
        seeds = seeds if isinstance(seeds, list) else [seeds]
        if len(seeds) != 1:
            raise ConfigError(f"expected one seed in a protocol cell, actual value: seeds = {seeds!r}; evaluate once "
                              f"per seed (pass seed=...)")
        out["seed"] = seeds[0]
    return out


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
    **settings: Any,
) -> EvaluationPlan:
    """Resolve an evaluation (arguments as :func:`evaluate_agent`): validate every setting, load the
    task and the policy, pick the gradient mode. Nothing is rolled out yet."""
    if isinstance(task, (str, os.PathLike)):
        from roa_gym.tasks import load_task

        task = load_task(str(task))
    if protocol is not None:  # explicit arguments (not None) over the protocol's cell
        cell = protocol_arguments(protocol)
        given = {"norms": norms, "scales": scales, "seed": seed, "episodes": episodes, "n_envs": n_envs,
                 "workers": workers, "backend": backend, **settings}
        merged = {**cell, **{k: v for k, v in given.items() if v is not None}}
        norms, scales = merged.pop("norms", None), merged.pop("scales", None)
        seed, episodes = merged.pop("seed", None), merged.pop("episodes", None)
        n_envs, workers = merged.pop("n_envs", None), merged.pop("workers", None)
        backend = merged.pop("backend", None)
        settings = merged
    seed = _DEFAULTS["seed"] if seed is None else seed
    episodes = _DEFAULTS["episodes"] if episodes is None else episodes
    n_envs = _DEFAULTS["n_envs"] if n_envs is None else n_envs
    workers = _DEFAULTS["workers"] if workers is None else workers
    for what, v, lo in (("seed", seed, 0), ("episodes", episodes, 0), ("n_envs", n_envs, 1), ("workers", workers, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"expected {what} >= {lo} (an integer), actual value: {v!r}")
    from roa_gym.backends import check_backend

    check_backend(backend, int(workers))
    if "p" in settings or "seed" in settings:
        raise ValueError("expected the norms as norms=[...] and the seed as seed=..., actual value: "
                         f"{sorted({'p', 'seed'} & set(settings))} among the estimator settings")
    config = resolve_config(task, **settings)
    settings = _settings_view(task, config, norms, scales)
    worker_policy = None
    if policy is None:
        policy = load_agent(agent, task)
        worker_policy = _worker_policy(agent, task, policy)
    info = describe_agent(agent, policy)
    if name is not None:
        if not isinstance(name, str) or not name.strip() or "\n" in name:
            raise ValueError(f"expected a one-line agent name, actual value: {name!r}")
        info = dataclasses.replace(info, name=name.strip())
    if group is not None:
        if not isinstance(group, str) or "\n" in group:
            raise ValueError(f"expected a one-line group name, actual value: {group!r}")
        info = dataclasses.replace(info, group=group.strip())
    loop, grad_used = choose_loop(task, policy, config.grad)
    return EvaluationPlan(agent=agent, task=task, policy=policy, info=info, settings=settings, grad=grad_used,
                          seed=int(seed), episodes=int(episodes), n_envs=int(n_envs), workers=int(workers),
                          torch_loop=loop, config=config, backend=backend, worker_policy=worker_policy)


def evaluate_agent(agent: Any, task: Any, *, progress: bool = False, **kwargs: Any) -> Scorecard:
    """Evaluate one agent on one task: return statistics, ROA estimates, provenance.

    ``plan_evaluation(agent, task, **kwargs).run(progress=progress)``: the arguments are
    :func:`plan_evaluation`'s, and ``progress``.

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
        progress: show tqdm progress bars on stderr.

    Returns:
        The :class:`Scorecard`.
    """
    return plan_evaluation(agent, task, **kwargs).run(progress=progress)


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


__all__ = ["EvaluationPlan", "plan_evaluation", "evaluate_agent", "protocol_arguments", "PROTOCOL_KEYS",
           "run_episodes", "parse_scale", "resolve_config", "resolve_settings", "build_loop", "choose_loop",
           "describe_agent"]
