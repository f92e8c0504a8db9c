"""Scorecards: an agent's return statistics, its ROA estimates and their provenance.

This module is the data and its JSON only; :func:`roa_gym.evaluate.evaluate_agent` makes a scorecard (the
policy's episodes, the closed loop, an estimate per norm and scaling). The same seed gives the same scorecard,
all but the wall times and ``created_at`` (:meth:`Scorecard.comparable`).

Example:
    >>> from roa_gym.evaluate import evaluate_agent
    >>> card = evaluate_agent("agents/yin2021-nn", "pendulum-yin-state", episodes=2)  # doctest: +SKIP
    >>> print(card.to_markdown())                                                     # doctest: +SKIP
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import math
import os
import stat
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path
from typing import Any

from roa_gym.criteria import describe_estimate, explain_equilibrium_failure
from roa_gym.paths import check_replaceable, file_sha256, new_file_mode, replace_text
from roa_gym.search import FLAGS, ROAEstimate, jsonable
from roa_gym.specs import spec_from_dict

SCHEMA = "roa_gym.scorecard/1"

_VERSION_PACKAGES = {"roa_gym": "roa-gym", "gymnasium": "gymnasium", "stable-baselines3": "stable-baselines3",
                     "torch": "torch", "mujoco": "mujoco", "numpy": "numpy"}


@dataclass(frozen=True)
class AgentInfo:
    """Which agent: its path as given, the sha256 of its checkpoint file ("" if none), its algorithm, its name, and
    its group (the agent family its training seed belongs to, "" for none: the leaderboard's seed intervals)."""

    path: str
    sha256: str
    algorithm: str
    name: str = ""
    group: str = ""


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
        provenance: where it ran, when not in the driver's process (a Ray suite: ``ray_node_id``, ``host``).
        env_check: the reset-to-state check of the task before the run (``roa-gym evaluate``): ``"passed"``,
            ``"passed (cached)"``, ``"skipped"`` (``--skip-env-check``: the env's state protocol was not verified), or
            "" (not run: the Python API and suites).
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
    provenance: dict = field(default_factory=dict)
    env_check: str = ""

    # ---- physical units ------------------------------------------------------------------------
    def spec(self) -> Any:
        """The task's :class:`~roa_gym.specs.StateSpec`, rebuilt from the scorecard (None if it cannot be)."""
        try:
            return spec_from_dict(self.env.spec)
        except (ValueError, TypeError, KeyError):
            return None

    def radius_meanings(self) -> list[dict[str, Any]]:
        """Per estimate, what its radius means in the state's own units: each coordinate's reach from x_e
        (``extent``, with ``units``), the fraction of the box's volume the ball covers (``box_fraction``, with
        ``box_fraction_how``: inside / covers / partial / unbounded) and the one-line ``text``
        (:meth:`roa_gym.specs.StateSpec.describe_ball`)."""
        spec = self.spec()
        out = []
        for est in self.estimates:
            if spec is None or est.C is None or spec.n != len(est.C):
                out.append({})
                continue
            C = [list(row) for row in est.C]
            frac, how = spec.ball_box_fraction(est.radius, C, est.p)
            out.append({"extent": dict(zip(spec.names, (float(v) for v in spec.ball_extent(est.radius, C, est.p)))),
                        "units": dict(zip(spec.names, (spec.unit(i) or "" for i in range(spec.n)))),
                        "box_fraction": frac, "box_fraction_how": how,
                        "text": spec.describe_ball(est.radius, C, est.p)})
        return out

    # ---- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict; infinities as "inf", NaN as null."""
        return jsonable({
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
            **({"provenance": dict(self.provenance)} if self.provenance else {}),
            **({"env_check": self.env_check} if self.env_check else {}),
            "radius_meanings": self.radius_meanings(),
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
            provenance=dict(d.get("provenance", {})), env_check=str(d.get("env_check", "")),
        )

    @classmethod
    def from_json(cls, text: str) -> Scorecard:
        """Read a scorecard from JSON text."""
        return cls.from_dict(json.loads(text))

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the JSON whole or not at all (:func:`roa_gym.paths.replace_text`: a temporary file renamed into
        place and removed on any failure). Refuses to replace an existing file unless ``overwrite``; the refusal
        is atomic too (the file is linked into place, which fails if the path exists), so of two saves to one new
        path exactly one succeeds. With ``overwrite`` a symlink is written through to its target and the file
        keeps its mode; a FIFO, device, socket or hard-linked file is refused, untouched."""
        path = Path(path)
        check_out_path(path)
        if os.path.lexists(path) and not overwrite:
            raise FileExistsError(f"expected a new scorecard path, actual value: {str(path)!r} exists; "
                                  f"pass another --out or remove it")
        try:
            replace_text(path, self.to_json() + "\n", what="scorecard", exclusive=not overwrite)
        except FileExistsError:
            raise FileExistsError(f"expected a new scorecard path, actual value: {str(path)!r} exists (written "
                                  f"meanwhile by another run); pass another --out or remove it") from None
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Scorecard:
        """Read a scorecard JSON file.

        Raises:
            ValueError: the file is empty (claimed by a run that was killed) or not a scorecard's JSON, one line.
        """
        text = Path(path).read_text(encoding="utf-8")
        if not text.strip():
            raise ValueError(f"expected a scorecard JSON file, actual value: {str(path)!r} is empty (claimed by an "
                             f"evaluate run that was killed before it finished); rerun the evaluation with this "
                             f"--out, which takes the empty file over")
        try:
            return cls.from_json(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"expected a scorecard JSON file, actual value: {str(path)!r} is not JSON ({e})") \
                from None

    def comparable(self) -> dict[str, Any]:
        """:meth:`to_dict` without what legitimately varies between identical runs (wall times,
        ``created_at``); two runs with the same seed give equal ``comparable()`` dicts."""
        d = self.to_dict()
        d.pop("created_at")
        d.pop("wall_s")
        d.pop("provenance", None)
        for e in d["estimates"]:
            e.pop("wall_s")
            for k in ("wall_s", "simulate_s", "policy_s", "env_s", "render_s"):
                e.get("profile", {}).pop(k, None)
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
            f"- agent: `{a.path}` ({a.algorithm}, sha256 {sha})" + (f", group {a.group}" if a.group else "")
            + (f"; from the Hugging Face Hub: `{hub.get('url')}`" if (hub := self.provenance.get("hub")) else ""),
            f"- env: {e.id}, task {task}, obs {e.obs}" + (f" x{e.frame_stack} frames" if e.frame_stack > 1 else "")
            + (f", action repeat {e.action_repeat}" if e.action_repeat > 1 else ""),
            f"- return: {r.mean:.2f} +/- {r.std:.2f} over {r.episodes} episodes "
            f"(reset seeds {r.seed}..{r.seed + r.episodes - 1})" if r.episodes
            else "- return: not measured (0 episodes)",
            f"- seed {self.seed}; created {self.created_at}; {self.wall_s:.1f} s",
            *_criterion_lines(self.estimates),
            f"- versions: {vers}",
            *([f"- env check: {_ENV_CHECK_TEXT.get(self.env_check, self.env_check)}"] if self.env_check else []),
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
                f"| l{est.norm_label} | {scale_text(sc)} | {est.horizon} | {est.delta:g} | {est.grad} | "
                f"**{est.radius:.4g}**{cap} | [{est.r_lo:.4g}, {_g(est.r_hi)}] | {est.r_max:.4g} | {cex} | "
                f"{est.n_rollouts} | {est.wall_s:.1f} | "
                + (f"{est.check_failures}/{est.check_n}, {_g(est.check_upper95, '.2g')}" if est.check_n else "-")
                + f" | {', '.join(est.flags) or '-'} |"
            )
        lines += ["", "Radius: the largest r with no failing x0 found in {x : ||C (x - x_e)||_p <= r}; an estimate, "
                  "not a certificate. r_hi: the smallest r with a counterexample in hand."]
        meanings = self.radius_meanings()
        if any(meanings):
            lines += ["", "In the state's units (reach from x_e along each coordinate; volume of the box covered):"]
            lines += [f"- l{est.norm_label}, r = {est.radius:.4g}: {m['text']}"
                      for est, m in zip(self.estimates, meanings) if m]
        lines += _flag_notes(self.estimates)
        return "\n".join(lines)

    def summary(self) -> str:
        """One line per estimate."""
        head = f"{self.agent.name or self.agent.path} on {self.env.task}: return {self.returns.mean:.2f}"
        return "\n".join([head] + ["  " + e.summary() for e in self.estimates])


_ENV_CHECK_TEXT = {"passed": "passed (roa-gym check-env: reset-to-state round trips, fresh observations, "
                             "determinism)",
                   "passed (cached)": "passed earlier for this task file (cached; roa-gym check-env TASK reruns it)",
                   "skipped": "SKIPPED (--skip-env-check): the env's reset-to-state was not verified; the radius is "
                              "only as good as the env's set_state"}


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
    if os.path.lexists(path):
        check_replaceable(path, what=what)  # a FIFO, device, socket, hard-linked file or symlink loop: refused


@dataclass
class Claim:
    """A new output path claimed before the work that fills it: an empty file, made exclusively and locked
    (``flock``) for as long as this process holds it, and the folders made for it. A second run given the same
    path stops at once; a claim whose run was killed (``kill -9``: its lock is gone with it) is taken over by the
    next run (:func:`claim_path`). :meth:`release` undoes it if the run fails."""

    path: Path
    made: list[Path] = field(default_factory=list)
    fd: int | None = None

    def release(self) -> None:
        """Remove the claim while it is still ours and empty, and the folders made for it (the run failed)."""
        try:
            if self.fd is not None and _same_file(self.fd, self.path) and self.path.stat().st_size == 0:
                self.path.unlink()
        except OSError:
            pass
        self.close()
        _remove_folders(self.made)

    def close(self) -> None:
        """Let go of the lock (the scorecard is saved: the claim's file was replaced)."""
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)


def _same_file(fd: int, path: Path) -> bool:
    a, b = os.fstat(fd), os.stat(path, follow_symlinks=False)
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _remove_folders(made: list[Path]) -> None:
    """Remove folders a claim made, innermost first, while they are empty."""
    try:
        for d in made:
            d.rmdir()
    except OSError:
        pass


def claim_state(path: str | os.PathLike) -> str:
    """What is at an output path, for a run about to claim it: ``"free"`` (nothing), ``"stale"`` (an empty regular
    file nobody holds: the claim of a run that was killed, or an empty file; a claim takes it over, losing
    nothing), ``"held"`` (the claim of a run still going) or ``"taken"`` (anything else: a file with content, a
    link, a special file)."""
    path = Path(path)
    if not os.path.lexists(path):
        return "free"
    fd = _open_empty(path)
    if fd is None:
        return "taken"
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return "held"
    finally:
        os.close(fd)
    return "stale"


def _open_empty(path: Path) -> int | None:
    """A read descriptor on ``path`` if it is an empty regular file with one name (not through a link; a FIFO is not
    waited on), else None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size or st.st_nlink != 1:
        os.close(fd)
        return None
    return fd


def claim_path(path: str | os.PathLike) -> Claim:
    """Claim a new output path (:class:`Claim`): a locked empty file is linked into place (atomic: it fails if
    the name exists), or a stale claim found there (:func:`claim_state`) is locked and taken over.

    Raises:
        FileExistsError: the path is taken, or held by a run still in progress, with a one-line message.
    """
    path = Path(path)
    made = []
    folder = path.parent
    while not folder.exists():
        made.append(folder)
        folder = folder.parent
    for d in reversed(made):
        d.mkdir(exist_ok=True)
    try:
        fd = _new_claim(path)
        if fd is None:
            fd = _take_over(path)
    except BaseException:
        _remove_folders(made)
        raise
    return Claim(path, made, fd)


def _new_claim(path: Path) -> int | None:
    """A locked empty file at the new name ``path`` (its descriptor), None if the name exists."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".claim", dir=str(path.parent))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.fchmod(fd, new_file_mode())  # the scorecard later renamed over it keeps this mode
        try:
            os.link(tmp, path)
        except FileExistsError:
            os.close(fd)
            return None
        except OSError:  # a filesystem without hard links: create the name exclusively, then lock it
            os.close(fd)
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            except FileExistsError:
                return None
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except BaseException:
        os.close(fd)
        raise
    finally:
        os.unlink(tmp)


def _take_over(path: Path) -> int:
    """Lock the stale claim at ``path`` (an empty file whose run is gone) for this run; its descriptor."""
    fd = _open_empty(path)
    if fd is None:
        raise FileExistsError(f"expected a new --out path, actual value: {str(path)!r} was created meanwhile "
                              f"(another run with the same --out?); pass another --out")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise FileExistsError(f"expected a new --out path, actual value: {str(path)!r} exists, claimed by another "
                              f"evaluate run still in progress; wait for it or pass another --out") from None
    if not _same_file(fd, path) or os.fstat(fd).st_size:  # replaced or written meanwhile
        os.close(fd)
        raise FileExistsError(f"expected a new --out path, actual value: {str(path)!r} was written meanwhile by "
                              f"another run; pass another --out")
    return fd


def save_new(card: Scorecard, base: str | os.PathLike, *, tries: int = 100) -> Path:
    """Save a scorecard under a new name: ``base``, else ``base-2``, ``base-3``, ... (each written exclusively, so
    two runs saving the same name meanwhile take two names)."""
    base = Path(base)
    for i in range(1, tries + 1):
        out = base if i == 1 else base.with_name(f"{base.stem}-{i}{base.suffix}")
        if out.exists():
            continue
        try:
            card.save(out)
            return out
        except FileExistsError:
            continue
    raise FileExistsError(f"expected a free scorecard name near {str(base)!r}, actual value: all {tries} taken")


def rescue(card: Scorecard) -> Path:
    """Write a scorecard that could not be saved where asked into the temporary folder; its path (say it).

    Raises:
        OSError: that write failed too (a full disk, ``ulimit -f``); the partial file is removed.
    """
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in card.agent.name)
    fd, path = tempfile.mkstemp(prefix=f"roa-gym-scorecard-{name}-", suffix=".json")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(card.to_json() + "\n")
    except BaseException:
        os.unlink(path)
        raise
    return Path(path)


def _flag_notes(estimates: Sequence[Any]) -> list[str]:
    """The flags the estimates carry, one line each, and the failing invariant sets found."""
    used = [f for f in FLAGS if any(f in e.flags for e in estimates)]
    if not used:
        return []
    out = ["", "Flags:"] + [f"- `{f}`: {FLAGS[f]}." for f in used]
    out += [f"  - {w}" for w in dict.fromkeys(explain_equilibrium_failure(e) for e in estimates) if w]
    seen: set = set()
    for e in estimates:
        for s in e.invariant_sets:
            key = (s.period, tuple(round(v, 4) for v in s.x))
            if key not in seen:
                seen.add(key)
                out.append(f"  - {s.describe()}" + ("" if s.fails_at_T else
                                                    " (the rollout from it drifted off within T)"))
    return out


def _criterion_lines(estimates: Sequence[Any]) -> list[str]:
    """The failure criterion of the estimates, one line each distinct one."""
    return [f"- criterion: {d}" for d in dict.fromkeys(describe_estimate(e) for e in estimates)]


def scale_text(sc: Any) -> str:
    """A scaling C as a table cell: ``spec`` (the spec's own box) or ``diag(c1, c2, ...)``."""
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


def task_file_sha256(task: Any) -> str:
    """The sha256 of a task's file ("" for a task given by env id only)."""
    path = str(getattr(task, "path", "") or "")
    return file_sha256(path) if path and os.path.isfile(path) else ""


def utc_now() -> str:
    """Current UTC time, ISO 8601, seconds precision."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# ---- episodes -------------------------------------------------------------------------------


# ---- the whole job --------------------------------------------------------------------------


def with_estimates(card: Scorecard, estimates: Sequence[ROAEstimate]) -> Scorecard:
    """A copy with other estimates (helper for tests and tools)."""
    return replace(card, estimates=tuple(estimates))


__all__ = ["Scorecard", "AgentInfo", "EnvInfo", "ReturnStats", "package_versions", "file_sha256", "task_file_sha256",
           "check_out_path", "SCHEMA"]
