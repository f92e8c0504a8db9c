"""Scorecards: an agent's return statistics, its ROA estimates and their provenance.

:func:`evaluate_agent` does the whole job for one agent on one task: load the policy, run real
episodes for the return, build the closed loop (the task's torch model for ``grad="autodiff"``,
B real env copies in lockstep for the finite-difference modes), estimate the ROA radius for each
norm and scaling asked, and return a frozen :class:`Scorecard`. The same seed gives the same
scorecard, all but the wall times and ``created_at`` (:meth:`Scorecard.comparable`).

Example:
    >>> card = evaluate_agent("agents/yin2021-nn", "pendulum-yin-state", episodes=2)  # doctest: +SKIP
    >>> print(card.to_markdown())                                                     # doctest: +SKIP
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.config import FIELDS, AttackConfig
from roa_gym.search import ROAEstimate, _jsonable

SCHEMA = "roa_gym.scorecard/1"

_VERSION_PACKAGES = {"roa_gym": "roa-gym", "gymnasium": "gymnasium", "stable-baselines3": "stable-baselines3",
                     "torch": "torch", "mujoco": "mujoco", "numpy": "numpy"}


@dataclass(frozen=True)
class AgentInfo:
    """Which agent: its path as given, the sha256 of its checkpoint file ("" if none), its algorithm."""

    path: str
    sha256: str
    algorithm: str
    name: str = ""


@dataclass(frozen=True)
class EnvInfo:
    """Which environment: gymnasium id, task name, state spec (as a dict) and observation mode."""

    id: str
    task: str
    spec: dict
    obs: str = "state"
    frame_stack: int = 1
    action_repeat: int = 1


@dataclass(frozen=True)
class ReturnStats:
    """Undiscounted episode returns from real episodes of the env (default reset distribution).

    Attributes:
        mean, std: over episodes (std with ddof 0, as SB3's ``evaluate_policy``).
        episodes: how many.
        returns, lengths: per episode, in seed order (episode i resets with ``seed + i``).
        seed: the first reset seed.
    """

    mean: float
    std: float
    episodes: int
    returns: tuple[float, ...] = ()
    lengths: tuple[int, ...] = ()
    seed: int = 0


@dataclass(frozen=True)
class Scorecard:
    """One agent on one task: return, ROA estimates, provenance (docs/method.md §3).

    Attributes:
        agent: :class:`AgentInfo`.
        env: :class:`EnvInfo`.
        returns: :class:`ReturnStats` (JSON key ``"return"``).
        estimates: the ROA estimates, one per (norm, scaling).
        scales: per estimate, the scaling asked for: None (the spec's C) or the diagonal of C.
        versions: package versions (roa_gym, gymnasium, stable-baselines3, torch, mujoco, numpy).
        seed: the seed of the evaluation.
        created_at: UTC time stamp (ISO 8601).
        task_path: the task file, "" for a task given by env id only.
        task_sha256: sha256 of the task file ("" if none).
        settings: the resolved evaluation settings (norms, horizon, delta, grad, ...).
        wall_s: wall time of the whole evaluation.
    """

    agent: AgentInfo
    env: EnvInfo
    returns: ReturnStats
    estimates: tuple[ROAEstimate, ...]
    versions: dict
    seed: int
    created_at: str
    task_path: str = ""
    task_sha256: str = ""
    scales: tuple = ()
    settings: dict = field(default_factory=dict)
    wall_s: float = 0.0

    # ---- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict; infinities as "inf", NaN as null."""
        return _jsonable({
            "schema": SCHEMA,
            "agent": vars(self.agent).copy(),
            "env": vars(self.env).copy(),
            "return": {**vars(self.returns), "returns": list(self.returns.returns),
                       "lengths": list(self.returns.lengths)},
            "estimates": [e.to_dict() for e in self.estimates],
            "scales": [None if s is None else list(s) for s in self.scales],
            "versions": dict(self.versions),
            "seed": self.seed,
            "created_at": self.created_at,
            "task": {"path": self.task_path, "sha256": self.task_sha256},
            "settings": dict(self.settings),
            "wall_s": self.wall_s,
        })

    def to_json(self, indent: int | None = 2) -> str:
        """The scorecard as JSON text (:meth:`from_json` reads it back)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scorecard:
        """Inverse of :meth:`to_dict`."""
        if d.get("schema") != SCHEMA:
            raise ValueError(f"expected a scorecard with schema {SCHEMA!r}, actual value: {d.get('schema')!r}")
        r = d["return"]
        returns = ReturnStats(mean=_f(r["mean"]), std=_f(r["std"]), episodes=int(r["episodes"]),
                              returns=tuple(_f(v) for v in r.get("returns", ())),
                              lengths=tuple(int(v) for v in r.get("lengths", ())), seed=int(r.get("seed", 0)))
        return cls(
            agent=AgentInfo(**d["agent"]), env=EnvInfo(**d["env"]), returns=returns,
            estimates=tuple(ROAEstimate.from_dict(e) for e in d["estimates"]),
            scales=tuple(None if s is None else tuple(float(v) for v in s) for s in d.get("scales", ())),
            versions=dict(d["versions"]), seed=int(d["seed"]), created_at=str(d["created_at"]),
            task_path=d.get("task", {}).get("path", ""), task_sha256=d.get("task", {}).get("sha256", ""),
            settings=dict(d.get("settings", {})), wall_s=float(d.get("wall_s", 0.0)),
        )

    @classmethod
    def from_json(cls, text: str) -> Scorecard:
        """Read a scorecard from JSON text."""
        return cls.from_dict(json.loads(text))

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the JSON atomically. Refuses to replace an existing file unless ``overwrite``; the
        refusal is atomic too (the file is linked into place, which fails if the path exists), so of two
        saves to one new path exactly one succeeds."""
        path = Path(path)
        check_out_path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"expected a new scorecard path, actual value: {str(path)!r} exists; "
                                  f"pass another --out or remove it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(self.to_json() + "\n", encoding="utf-8")
        try:
            if overwrite:
                os.replace(tmp, path)
                return path
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(f"expected a new scorecard path, actual value: {str(path)!r} exists (written "
                                      f"meanwhile by another run); pass another --out or remove it") from None
            except OSError:  # a filesystem without hard links: replace, after the check above
                os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Scorecard:
        """Read a scorecard JSON file."""
        return cls.from_json(Path(path).read_text(encoding="utf-8"))

    def comparable(self) -> dict[str, Any]:
        """:meth:`to_dict` without what legitimately varies between identical runs (wall times,
        ``created_at``); two runs with the same seed give equal ``comparable()`` dicts."""
        d = self.to_dict()
        d.pop("created_at")
        d.pop("wall_s")
        for e in d["estimates"]:
            e.pop("wall_s")
            for h in e["history"]:
                h.pop("wall_s")
        return d

    # ---- rendering ----------------------------------------------------------------------------
    def to_markdown(self) -> str:
        """A readable markdown rendering: provenance, return, one table row per estimate."""
        a, e, r = self.agent, self.env, self.returns
        sha = a.sha256[:12] if a.sha256 else "-"
        vers = ", ".join(f"{k} {v}" for k, v in self.versions.items() if k != "numpy")
        task = e.task + (f" ({self.task_path}, sha256 {self.task_sha256[:12]})" if self.task_path else "")
        lines = [
            f"## Scorecard: {a.name or a.path} on {e.task}",
            "",
            f"- agent: `{a.path}` ({a.algorithm}, sha256 {sha})",
            f"- env: {e.id}, task {task}, obs {e.obs}" + (f" x{e.frame_stack} frames" if e.frame_stack > 1 else "")
            + (f", action repeat {e.action_repeat}" if e.action_repeat > 1 else ""),
            f"- return: {r.mean:.2f} +/- {r.std:.2f} over {r.episodes} episodes "
            f"(reset seeds {r.seed}..{r.seed + r.episodes - 1})" if r.episodes
            else "- return: not measured (0 episodes)",
            f"- seed {self.seed}; created {self.created_at}; {self.wall_s:.1f} s",
            f"- versions: {vers}",
            "",
            "| norm | C | T | delta | grad | radius | [r_lo, r_hi] | r_max | counterexample x0* | rollouts | "
            "wall s | check (fail/n, 95% upper) | flags |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        scales = self.scales or (None,) * len(self.estimates)
        for est, sc in zip(self.estimates, scales):
            cap = " (whole box)" if est.at_cap else ""
            cex = "-" if est.counterexample is None else "(" + ", ".join(f"{v:.3f}" for v in est.counterexample) + ")"
            lines.append(
                f"| l{est.norm_label} | {_scale_text(sc)} | {est.horizon} | {est.delta:g} | {est.grad} | "
                f"**{est.radius:.4g}**{cap} | [{est.r_lo:.4g}, {_g(est.r_hi)}] | {est.r_max:.4g} | {cex} | "
                f"{est.n_rollouts} | {est.wall_s:.1f} | "
                + (f"{est.check_failures}/{est.check_n}, {_g(est.check_upper95, '.2g')}" if est.check_n else "-")
                + f" | {', '.join(est.flags) or '-'} |"
            )
        lines += ["", "Radius: the largest r with no failing x0 found in {x : ||C (x - x_e)||_p <= r}; an estimate, "
                  "not a certificate. r_hi: the smallest r with a counterexample in hand."]
        lines += _flag_notes(self.estimates)
        return "\n".join(lines)

    def summary(self) -> str:
        """One line per estimate."""
        head = f"{self.agent.name or self.agent.path} on {self.env.task}: return {self.returns.mean:.2f}"
        return "\n".join([head] + ["  " + e.summary() for e in self.estimates])


def check_out_path(path: str | os.PathLike, *, what: str = "scorecard") -> None:
    """Refuse, before any work, an output path that cannot be written: a folder, a path below a file, or
    below a folder that cannot be written (judged by its mode bits as well, which root ignores).

    Raises:
        NotADirectoryError, IsADirectoryError, PermissionError: with a one-line message.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"expected the {what} path to be a file, actual value: {str(path)!r} is a folder")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise NotADirectoryError(f"expected the {what} path {str(path)!r} inside a folder, actual value: "
                                 f"{str(folder)!r} is a file; pass another path")
    mode = os.stat(folder).st_mode & 0o777
    if not mode & 0o222 or not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"expected a writable folder for the {what} {str(path)!r}, actual value: "
                              f"{str(folder)!r} is read-only (mode {mode:04o}); chmod u+w it or pass another path")


def _flag_notes(estimates: Sequence[Any]) -> list[str]:
    """The flags the estimates carry, one line each, and the failing invariant sets found."""
    from roa_gym.search import FLAGS

    used = [f for f in FLAGS if any(f in e.flags for e in estimates)]
    if not used:
        return []
    out = ["", "Flags:"] + [f"- `{f}`: {FLAGS[f]}." for f in used]
    seen: set = set()
    for e in estimates:
        for s in e.invariant_sets:
            key = (s.period, tuple(round(v, 4) for v in s.x))
            if key not in seen:
                seen.add(key)
                out.append(f"  - {s.describe()}" + ("" if s.fails_at_T else
                                                    " (the rollout from it drifted off within T)"))
    return out


def _scale_text(sc: Any) -> str:
    if sc is None:
        return "spec"
    return "diag(" + ", ".join(f"{v:.3g}" for v in sc) + ")"


def _g(v: float, fmt: str = ".4g") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if math.isinf(v):
        return "inf"
    return format(v, fmt)


def _f(v: Any) -> float:
    if v is None:
        return float("nan")
    return float(v)


# ---- provenance -----------------------------------------------------------------------------
def package_versions() -> dict[str, str]:
    """Versions of the packages a result depends on ("not installed" where missing)."""
    out = {}
    for key, dist in _VERSION_PACKAGES.items():
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = "not installed"
    return out


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def task_file_sha256(task: Any) -> str:
    """The sha256 of a task's file ("" for a task given by env id only)."""
    path = str(getattr(task, "path", "") or "")
    return file_sha256(path) if path and os.path.isfile(path) else ""


def utc_now() -> str:
    """Current UTC time, ISO 8601, seconds precision."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# ---- episodes -------------------------------------------------------------------------------
def _stack_obs(obs: Sequence[Any]) -> Any:
    if isinstance(obs[0], dict):
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    return np.stack([np.asarray(o) for o in obs])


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
                actions = np.asarray(act(_stack_obs([obs[j] for j in running])))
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


# ---- the whole job --------------------------------------------------------------------------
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
    cfg = resolve_config(task, **given)
    out = {k: v for k, v in cfg.to_dict().items() if k not in ("p", "seed")}
    if norms is None or len(norms) == 0:
        norms = [cfg.p]
    from roa_gym.specs import parse_norm

    out["norms"] = [_norm_label(parse_norm(p)) for p in norms]
    out["scales"] = [parse_scale(s, task.spec.n) for s in (scales or [None])]
    return out


def _norm_label(p: float) -> str:
    return "inf" if p == math.inf else str(int(p))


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


def build_loop(task: Any, policy: Any, grad: str | None, *, n_envs: int = 64, workers: int = 1) -> tuple[Any, str]:
    """The closed loop for a gradient mode, and the mode actually used (see :func:`choose_loop`);
    the finite-difference modes roll out real env copies (:class:`roa_gym.rollout.GymClosedLoop`)."""
    loop, grad = choose_loop(task, policy, grad)
    if loop is not None:
        return loop, grad
    from roa_gym.rollout import GymClosedLoop

    return GymClosedLoop(task, policy, n_envs=n_envs, workers=workers), grad


def describe_agent(agent: Any, policy: Any) -> AgentInfo:
    """AgentInfo from the source as given and the loaded policy."""
    path = "" if agent is None else (Path(agent).as_posix() if isinstance(agent, (str, os.PathLike)) else str(agent))
    name = Path(path.rstrip("/")).name if path else "autonomous"
    if re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$", path) and not os.path.exists(path):
        name = path.split(":", 1)[1]  # module:callable
    if name.endswith(".zip") or name.endswith(".pt"):
        name = name.rsplit(".", 1)[0]
    sha = str(getattr(policy, "sha256", "") or "")
    algo = str(getattr(policy, "algo", "") or ("none" if policy is None else type(policy).__name__))
    # an rl-zoo run folder "<algo>/<EnvId>_1": name it after the algorithm too
    if name.endswith("_1") and Path(path).parent.name:
        name = f"{Path(path).parent.name}/{name}"
    return AgentInfo(path=path, sha256=sha, algorithm=algo, name=name)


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

    def job_config(self, p: Any) -> AttackConfig:
        """The settings of the estimate under norm p: the plan's, with its gradient mode and seed."""
        cfg = self.config if self.config is not None else resolve_config(self.task)
        return cfg.merged(p=p, grad=self.grad, seed=self.seed)

    def jobs(self) -> list[tuple[str, tuple[float, ...] | None]]:
        """(norm, scale) pairs, one estimate each."""
        return [(p, sc) for p in self.settings["norms"] for sc in self.settings["scales"]]

    def row_keys(self) -> list[str]:
        """Leaderboard keys of the rows this evaluation produces (see :mod:`roa_gym.leaderboard`)."""
        from roa_gym.leaderboard import row_identity, row_key

        return [row_key(row_identity(agent=self.info.name, agent_sha256=self.info.sha256, task=self.task.name,
                                     task_sha256=task_file_sha256(self.task), config=self.job_config(p), scale=sc,
                                     episodes=self.episodes))
                for p, sc in self.jobs()]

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
        loop = self.torch_loop
        if loop is None:
            loop, _ = build_loop(task, self.policy, self.grad, n_envs=self.n_envs, workers=self.workers)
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


def plan_evaluation(
    agent: Any,
    task: Any,
    *,
    norms: Sequence[Any] | None = None,
    scales: Sequence[Any] | None = None,
    seed: int = 0,
    episodes: int = 10,
    n_envs: int = 64,
    workers: int = 1,
    policy: Any = None,
    **settings: Any,
) -> EvaluationPlan:
    """Resolve an evaluation (arguments as :func:`evaluate_agent`): validate every setting, load the
    task and the policy, pick the gradient mode. Nothing is rolled out yet."""
    if isinstance(task, (str, os.PathLike)):
        from roa_gym.tasks import load_task

        task = load_task(str(task))
    for name, v, lo in (("seed", seed, 0), ("episodes", episodes, 0), ("n_envs", n_envs, 1), ("workers", workers, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"expected {name} >= {lo} (an integer), actual value: {v!r}")
    if "p" in settings or "seed" in settings:
        raise ValueError("expected the norms as norms=[...] and the seed as seed=..., actual value: "
                         f"{sorted({'p', 'seed'} & set(settings))} among the estimator settings")
    config = resolve_config(task, **settings)
    settings = resolve_settings(task, norms=norms, scales=scales, **settings)
    if policy is None:
        from roa_gym.policies import load_policy

        env = task.make_env()
        try:
            policy = load_policy(agent, env=env)  # None: autonomous, refused where the env needs an action
        finally:
            env.close()
    info = describe_agent(agent, policy)
    loop, grad_used = choose_loop(task, policy, config.grad)
    return EvaluationPlan(agent=agent, task=task, policy=policy, info=info, settings=settings, grad=grad_used,
                          seed=int(seed), episodes=int(episodes), n_envs=int(n_envs), workers=int(workers),
                          torch_loop=loop, config=config)


def evaluate_agent(
    agent: Any,
    task: Any,
    *,
    norms: Sequence[Any] | None = None,
    scales: Sequence[Any] | None = None,
    seed: int = 0,
    episodes: int = 10,
    n_envs: int = 64,
    workers: int = 1,
    policy: Any = None,
    progress: bool = False,
    **settings: Any,
) -> Scorecard:
    """Evaluate one agent on one task: return statistics, ROA estimates, provenance.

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
        seed: seeds the episodes (episode i resets with seed + i) and every estimate.
        episodes: number of return episodes.
        n_envs, workers: env copies / worker processes of the black-box rollout engine.
        policy: an already loaded policy (skips :func:`~roa_gym.policies.load_policy`).
        progress: show tqdm progress bars on stderr.

    Returns:
        The :class:`Scorecard`.
    """
    plan = plan_evaluation(agent, task, norms=norms, scales=scales, seed=seed, episodes=episodes, n_envs=n_envs,
                           workers=workers, policy=policy, **settings)
    return plan.run(progress=progress)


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


def with_estimates(card: Scorecard, estimates: Sequence[ROAEstimate]) -> Scorecard:
    """A copy with other estimates (helper for tests and tools)."""
    return replace(card, estimates=tuple(estimates))


__all__ = ["Scorecard", "AgentInfo", "EnvInfo", "ReturnStats", "EvaluationPlan", "plan_evaluation", "evaluate_agent",
           "run_episodes", "package_versions", "file_sha256", "parse_scale", "resolve_settings", "build_loop",
           "choose_loop", "SCHEMA"]
