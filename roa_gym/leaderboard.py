"""The leaderboard: one fixed-schema CSV, one row per (agent sha256, task, settings).

Writes are safe for concurrent writers and for crashes:

- every write holds an inter-process lock (``filelock``, a ``<file>.lock`` beside the CSV);
- the new file is written to a temporary file in the same folder and moved over the old one with
  ``os.replace``, so a reader (or a crash) only ever sees the old file or the new one; the file keeps
  its mode (and, where allowed, its owner), a symlink is written through to its target, and a path that
  is not a regular file, or a read-only file, is refused before anything is written;
- a row whose key is already present replaces that row: a rerun never duplicates.

A CSV whose header is not :data:`COLUMNS` is refused with a one-line :class:`LeaderboardError`
and left untouched.

Example:
    >>> import tempfile, os
    >>> lb = Leaderboard(os.path.join(tempfile.mkdtemp(), "lb.csv"))
    >>> row = {"agent": "a", "agent_sha256": "ab12", "task": "cubic", "norm": "2", "T": 50,
    ...        "delta": 0.01, "radius": 1.0, "r_lo": 1.0, "r_hi": 1.01, "seed": 0}
    >>> keys = lb.upsert([row]); keys = lb.upsert([dict(row, radius=0.9)])
    >>> len(lb.rows())
    1
    >>> lb.rows()[0]["radius"]
    '0.9'
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import stat
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roa_gym.errors import LeaderboardError, check_keys

#: The fixed schema, in order. The first 16 are the columns of docs/method.md §3; the rest make a row's key and
#: provenance explicit.
COLUMNS: tuple[str, ...] = (
    "agent", "algo", "env", "obs", "norm", "T", "delta", "radius", "r_lo", "r_hi",
    "mean_return", "std_return", "n_rollouts", "wall_s", "seed", "created_at",
    "agent_sha256", "task", "task_sha256", "grad", "update", "restarts", "steps", "rtol", "eps", "scale",
    "r_max", "at_cap", "check_n", "check_failures", "check_upper95", "flags", "settings", "episodes",
    "roa_gym_version",
    "scorecard", "key",
)

#: The settings that, with the agent's sha256, the task and its file's sha256, identify a row: the norm, the
#: scaling, every estimator setting (:class:`~roa_gym.config.AttackConfig`: those with a column of their own, and
#: the rest in ``settings``), the seed and the episodes. Derived from AttackConfig, so a new setting is in the key.
KEY_FIELDS: tuple[str, ...] = ("agent_sha256", "task", "task_sha256", "norm", "scale", "T", "delta", "grad",
                               "update", "restarts", "steps", "rtol", "eps", "seed", "episodes", "settings")

#: Earlier schemas, read and upgraded on the next write: (columns, the key fields their keys were made of).
#: Before roa_gym 0.2 the key left out the task file's sha256 and the settings without a column of their own
#: (n_check, check_budget, probes, ...), so runs that differed only there overwrote each other's row; their
#: ``settings`` cell reads as "" (unknown), so a rerun under today's key adds a row beside them.
_KEY_FIELDS_V0 = ("agent_sha256", "task", "norm", "scale", "T", "delta", "grad", "update", "restarts", "steps",
                  "rtol", "eps", "seed", "episodes")
_LEGACY_SCHEMAS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (tuple(c for c in COLUMNS if c not in ("flags", "settings")), _KEY_FIELDS_V0),  # 0.1.0 at 7450553
    (tuple(c for c in COLUMNS if c != "settings"), _KEY_FIELDS_V0),  # 0.1.x: with flags
)

_NUMERIC_KEY = ("T", "delta", "restarts", "steps", "rtol", "eps", "seed", "episodes")

#: Columns read back as numbers by :meth:`Leaderboard.to_frame`.
NUMERIC = ("T", "delta", "radius", "r_lo", "r_hi", "mean_return", "std_return", "n_rollouts", "wall_s", "seed",
           "restarts", "steps", "rtol", "eps", "r_max", "check_n", "check_failures", "check_upper95", "episodes")


def _fmt(v: Any) -> str:
    """A cell as text: floats with repr precision (round-trips), inf as "inf", None as ""."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    return str(v)


def row_key(row: Mapping[str, Any], fields: Sequence[str] = KEY_FIELDS) -> str:
    """The dedupe key of a row: a short hash of its :data:`KEY_FIELDS` (agent sha256, task, settings).

    An agent without a file (sha256 "") is keyed by its path instead.
    """
    parts = []
    for k in fields:
        v = row.get(k, "")
        if k == "agent_sha256" and not v:
            v = "path:" + str(row.get("agent", ""))
        parts.append(f"{k}={_canon(v) if k in _NUMERIC_KEY else str(v)}")
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


def _canon(v: Any) -> str:
    """Canonical text of a key value, so that 200, "200" and 200.0 give the same key."""
    s = _fmt(v) if not isinstance(v, str) else v
    try:
        f = float(s)
    except ValueError:
        return s
    if math.isfinite(f) and f == int(f) and abs(f) < 1e15:
        return str(int(f))
    return repr(f) if math.isfinite(f) else s


def row_identity(*, agent: str, agent_sha256: str, task: str, task_sha256: str, config: Any, scale: Any,
                 episodes: int) -> dict[str, Any]:
    """The key fields of the row of one estimate: the one place a row's identity is made, for the row written
    from a scorecard and for the row an evaluation plan will write (a suite's "done?" test).

    Args:
        config: the estimate's :class:`~roa_gym.config.AttackConfig` (norm, T, delta, gradient mode and seed set).
    """
    from roa_gym.config import ROW_FIELDS

    return {"agent": agent, "agent_sha256": agent_sha256, "task": task, "task_sha256": task_sha256,
            "norm": config.norm_label, "scale": scale_label(scale), "T": config.horizon, "delta": config.delta,
            "grad": config.grad, "update": config.update, "restarts": config.restarts, "steps": config.steps,
            "rtol": config.rtol, "eps": config.eps, "seed": config.seed, "episodes": episodes,
            "settings": config.key_text(exclude=ROW_FIELDS)}


def normalise_row(row: Mapping[str, Any]) -> dict[str, str]:
    """A row as strings over exactly :data:`COLUMNS`, with its ``key`` filled in.

    Raises:
        LeaderboardError: the row has columns outside the schema.
    """
    unknown = set(row) - set(COLUMNS)
    if unknown:
        raise LeaderboardError(f"expected leaderboard columns from {list(COLUMNS)}, actual extra columns: "
                               f"{sorted(unknown)}")
    out = {c: _fmt(row.get(c)) for c in COLUMNS}
    out["key"] = row_key(out)
    return out


class Leaderboard:
    """A leaderboard CSV on disk.

    Args:
        path: the CSV file (created on first write, with its parent folder).
        timeout: seconds to wait for the lock before giving up with a :class:`LeaderboardError`.
    """

    def __init__(self, path: str | os.PathLike, *, timeout: float = 60.0) -> None:
        self.path = Path(path)
        self.timeout = float(timeout)

    # ---- reading ------------------------------------------------------------------------------
    def validate(self) -> None:
        """Check the file's schema without changing it (no-op when the file does not exist)."""
        self._read()

    def check_writable(self) -> None:
        """Refuse, before any work, a path a write would damage or cannot complete: a folder, a FIFO,
        socket or device, a read-only file (by its mode bits, which root ignores but the owner meant), or
        a new file in a folder that cannot be written. A symlink is judged by its target, which a write
        goes through to."""
        t = self._target()
        if os.path.lexists(t):
            st = os.stat(t)
            if stat.S_ISDIR(st.st_mode):
                raise LeaderboardError(f"expected a leaderboard CSV file, actual value: {str(self.path)!r} is a "
                                       f"folder")
            if not stat.S_ISREG(st.st_mode):
                raise self._not_a_regular_file()
            if not st.st_mode & 0o222:
                raise LeaderboardError(f"expected a writable leaderboard, actual value: {str(self.path)!r} is "
                                       f"read-only (mode {stat.S_IMODE(st.st_mode):04o}); chmod u+w it or pass "
                                       f"another --leaderboard (it was left untouched)")
            if not os.access(t, os.W_OK):  # e.g. immutable (chattr +i), which even root cannot replace
                raise LeaderboardError(f"expected a writable leaderboard, actual value: {str(self.path)!r} cannot "
                                       f"be written (immutable, or not yours); fix its permissions or attributes "
                                       f"or pass another --leaderboard (it was left untouched)")
            # the write makes a temporary file and the .lock beside the CSV, then renames: the folder must be
            # writable too (judged by its mode bits as well, which root ignores but the owner meant)
            self._check_folder(t.parent, what="the leaderboard's folder")
            lock = Path(str(t) + ".lock")
            if os.path.lexists(lock) and (not os.path.isfile(lock) or not os.stat(lock).st_mode & 0o222
                                          or not os.access(lock, os.W_OK)):
                raise LeaderboardError(f"expected a writable lock file {str(lock)!r} beside the leaderboard, "
                                       f"actual value: it is read-only or not a file; remove it (no writer holds "
                                       f"it then) or pass another --leaderboard")
            return
        folder = t.parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        self._check_folder(folder, what=f"the new leaderboard {str(self.path)!r}")

    @staticmethod
    def _check_folder(folder: Path, *, what: str) -> None:
        if not folder.is_dir():
            raise LeaderboardError(f"expected a writable folder for {what}, actual value: {str(folder)!r} is not a "
                                   f"folder")
        mode = stat.S_IMODE(os.stat(folder).st_mode)
        if not mode & 0o222 or not os.access(folder, os.W_OK | os.X_OK):
            raise LeaderboardError(f"expected a writable folder for {what}, actual value: {str(folder)!r} is "
                                   f"read-only (mode {mode:04o}); chmod u+w it or pass another --leaderboard")

    def _not_a_regular_file(self) -> LeaderboardError:
        return LeaderboardError(f"expected a regular file for the leaderboard, actual value: {str(self.path)!r} "
                                f"is a FIFO, socket or device; pass a .csv file path")

    def _target(self) -> Path:
        """Where a write lands: a symlink's final target (so a link to a shared CSV stays a link), else
        the path itself."""
        return Path(os.path.realpath(self.path)) if self.path.is_symlink() else self.path

    def _read(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        if self.path.is_dir():
            raise LeaderboardError(f"expected a leaderboard CSV file, actual value: {str(self.path)!r} is a folder")
        if not self.path.is_file():  # a FIFO would block the read
            raise self._not_a_regular_file()
        try:
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise LeaderboardError(f"expected a readable UTF-8 leaderboard CSV, actual value: {str(self.path)!r} "
                                   f"({type(e).__name__}: {e})") from None
        if not text.strip():
            return []
        reader = csv.reader(io.StringIO(text))
        try:
            header = next(reader)
            body = list(reader)
        except csv.Error as e:
            raise LeaderboardError(f"expected a valid CSV at {str(self.path)!r}, actual error: {e}") from None
        key_fields: Sequence[str] = KEY_FIELDS
        for cols, fields in _LEGACY_SCHEMAS:
            if tuple(header) == cols:
                key_fields = fields
                break
        if tuple(header) != COLUMNS and key_fields is KEY_FIELDS:
            shown = ",".join(header)
            if len(shown) > 80:
                shown = shown[:77] + "..."
            raise LeaderboardError(
                f"expected a roa_gym leaderboard CSV with header {','.join(COLUMNS[:4])},... "
                f"({len(COLUMNS)} columns), actual header of {str(self.path)!r}: {shown!r}; "
                f"pass another leaderboard path or move this file away (it was left untouched)"
            )
        rows = []
        for i, cells in enumerate(body, start=2):
            if not cells:
                continue
            if len(cells) != len(header):
                raise LeaderboardError(f"expected {len(header)} cells per row in {str(self.path)!r}, "
                                       f"actual value: {len(cells)} cells on line {i}")
            row = dict(zip(header, cells))
            want = row_key(row, key_fields)
            if row["key"] != want:  # a cut or hand-edited line: a rerun would add its row again
                raise LeaderboardError(f"expected line {i} of {str(self.path)!r} to carry the key of its fields "
                                       f"({want}), actual key: {row['key']!r}; the line was cut or edited: delete "
                                       f"it (its job is rerun) or restore it (the file was left untouched)")
            if key_fields is not KEY_FIELDS:  # an earlier schema: today's columns, today's key
                row = {c: row.get(c, "") for c in COLUMNS}
                row["key"] = row_key(row)
            rows.append(row)
        return rows

    def rows(self) -> list[dict[str, str]]:
        """All rows as dicts of strings, in file order."""
        return self._read()

    def keys(self) -> set[str]:
        """The keys of the rows present."""
        return {r["key"] for r in self._read()}

    def __contains__(self, key: object) -> bool:
        return key in self.keys()

    def __len__(self) -> int:
        return len(self._read())

    # ---- writing ------------------------------------------------------------------------------
    def _lock(self):
        from filelock import FileLock

        target = self._target()
        target.parent.mkdir(parents=True, exist_ok=True)
        return FileLock(str(target) + ".lock", timeout=self.timeout)

    def upsert(self, rows: Iterable[Mapping[str, Any]]) -> list[str]:
        """Add rows, replacing any row with the same key. Locked and atomic.

        Returns:
            The keys of the rows written.

        Raises:
            LeaderboardError: the file on disk has another schema (it is left untouched), or a row has
                columns outside the schema.
        """
        new = [normalise_row(r) for r in rows]
        if not new:
            return []
        self.check_writable()
        from filelock import Timeout

        try:
            with self._lock():
                old = self._read()
                merged = _merge(old, new)
                self._write_atomic(merged)
        except Timeout:
            raise LeaderboardError(f"expected to lock {str(self.path)!r} within {self.timeout:g} s, actual "
                                   f"value: another process holds {str(self.path)}.lock; retry or remove it "
                                   f"if no writer is running") from None
        return [r["key"] for r in new]

    def remove(self, keys: Iterable[str]) -> int:
        """Remove rows by key; returns how many were removed."""
        keys = set(keys)
        self.check_writable()
        with self._lock():
            old = self._read()
            kept = [r for r in old if r["key"] not in keys]
            if len(kept) != len(old):
                self._write_atomic(kept)
        return len(old) - len(kept)

    def _write_atomic(self, rows: Sequence[Mapping[str, str]]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        target = self._target()
        st = os.stat(target) if target.exists() else None
        if st is None:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        else:
            mode = stat.S_IMODE(st.st_mode)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=str(target.parent))
        try:
            with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
                f.write(buf.getvalue())
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, mode)  # mkstemp makes 0600: keep the file's mode (a new file gets the umask's)
            if st is not None and hasattr(os, "chown"):
                try:
                    os.chown(tmp, st.st_uid, st.st_gid)
                except PermissionError:
                    pass  # only root may give a file away; the writer then owns the new version
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    # ---- analysis -----------------------------------------------------------------------------
    def to_frame(self):
        """The rows as a pandas DataFrame, numeric columns as floats (``inf`` kept)."""
        return to_frame(self._read())

    def ranking(self, sort: str = "radius", ascending: bool | None = None):
        """The rows ranked within each comparable group (task, norm, T, delta, grad).

        Args:
            sort: the column to rank by (``radius`` by default; ``mean_return`` etc. also work).
            ascending: sort order; default descending for radius/returns, ascending for costs.
        """
        return ranking(self.to_frame(), sort=sort, ascending=ascending)

    def plot(self, outdir: str | os.PathLike, *, prefix: str | None = None) -> list[Path]:
        """Write the seaborn figures (radius per agent with [r_lo, r_hi] bars; radius vs return) as
        ``<prefix>-radius.png`` and ``<prefix>-radius-vs-return.png``; prefix: the CSV's stem."""
        from roa_gym.plots import plot_leaderboard

        return plot_leaderboard(self.to_frame(), outdir, prefix=prefix or self.path.stem)


def _merge(old: list[dict[str, str]], new: list[dict[str, str]]) -> list[dict[str, str]]:
    """Replace rows of ``old`` by key, keep file order, append the rest; later rows of ``new`` win."""
    latest: dict[str, dict[str, str]] = {}
    for r in new:
        latest[r["key"]] = r
    out = []
    seen = set()
    for r in old:
        k = r["key"]
        if k in seen:  # a duplicate in the file (hand edits): keep the first
            continue
        seen.add(k)
        out.append(latest.pop(k, r))
    out.extend(latest.values())
    return out


def to_frame(rows: Sequence[Mapping[str, str]]):
    """Rows (dicts of strings) as a DataFrame with typed numeric columns."""
    import pandas as pd

    df = pd.DataFrame(list(rows), columns=list(COLUMNS))
    for c in NUMERIC:
        df[c] = pd.to_numeric(df[c].replace("", float("nan")), errors="coerce")
    df["at_cap"] = df["at_cap"].map({"true": True, "false": False})
    return df


#: Rows ranked against each other: the same task, scaling C and :data:`roa_gym.config.GROUP_FIELDS` (norm, T,
#: delta, gradient mode), as columns.
def _group() -> tuple[str, ...]:
    from roa_gym.config import COLUMN_OF, GROUP_FIELDS

    return ("task", "scale", *(COLUMN_OF.get(f, f) for f in GROUP_FIELDS))


GROUP = _group()


def ranking(df, sort: str = "radius", ascending: bool | None = None):
    """Rank rows within comparable groups; adds a ``rank`` column (1 = best)."""
    if sort not in df.columns:
        raise LeaderboardError(f"expected a sort column from {list(df.columns)}, actual value: {sort!r}")
    if ascending is None:
        ascending = sort in ("n_rollouts", "wall_s", "check_failures", "check_upper95", "std_return")
    if df.empty:
        return df.assign(rank=[])
    df = df.sort_values([*GROUP, sort], ascending=[True] * len(GROUP) + [ascending], kind="mergesort")
    df = df.assign(rank=df.groupby(list(GROUP), dropna=False)[sort].rank(method="min", ascending=ascending))
    return df.reset_index(drop=True)


def markdown_table(df, columns: Sequence[str] | None = None, *, floatfmt: str = ".3g") -> str:
    """A GitHub-markdown table of a DataFrame (no tabulate dependency)."""
    columns = list(columns or df.columns)

    def cell(v: Any) -> str:
        if isinstance(v, float):
            if math.isnan(v):
                return ""
            if math.isinf(v):
                return "inf"
            return format(v, floatfmt)
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for _, r in df[columns].iterrows():
        lines.append("| " + " | ".join(cell(r[c]) for c in columns) + " |")
    return "\n".join(lines)


def rows_from_scorecard(card, scorecard_path: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """One leaderboard row per ROA estimate of a :class:`~roa_gym.scorecard.Scorecard`."""
    rows = []
    for est, scale in zip(card.estimates, card.scales or [None] * len(card.estimates)):
        rows.append({
            **row_identity(agent=card.agent.name, agent_sha256=card.agent.sha256, task=card.env.task,
                           task_sha256=card.task_sha256, config=estimate_config(est), scale=scale,
                           episodes=card.returns.episodes),
            "algo": card.agent.algorithm, "env": card.env.id, "obs": card.env.obs,
            "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi, "mean_return": card.returns.mean,
            "std_return": card.returns.std, "n_rollouts": est.n_rollouts, "wall_s": round(est.wall_s, 3),
            "created_at": card.created_at, "r_max": est.r_max, "at_cap": bool(est.at_cap), "check_n": est.check_n,
            "check_failures": est.check_failures, "check_upper95": est.check_upper95,
            "flags": ";".join(est.flags), "roa_gym_version": card.versions.get("roa_gym", ""),
            "scorecard": "" if scorecard_path is None else Path(scorecard_path).as_posix(),
        })
    return rows


def estimate_config(est: Any) -> Any:
    """The :class:`~roa_gym.config.AttackConfig` of an estimate (rebuilt from its fields for an estimate written
    before estimates carried it)."""
    if getattr(est, "config", None) is not None:
        return est.config
    from roa_gym.config import AttackConfig

    return AttackConfig(p=est.p, horizon=est.horizon, delta=est.delta, grad=est.grad, update=est.update,
                        restarts=est.restarts, steps=est.steps, rtol=est.rtol, eps=est.eps, alpha=est.alpha,
                        probes=est.probes, ray_points=est.ray_points, tail_from=est.tail_from, n_check=est.n_check,
                        check_budget=est.check_budget, seed=est.seed)


def scale_label(scale: Any) -> str:
    """Text of a scaling choice: "spec" for the spec's default C, else the diagonal ``a;b;c``."""
    if scale is None or (isinstance(scale, str) and scale in ("", "spec", "default")):
        return "spec"
    if isinstance(scale, str):
        return scale
    return ";".join(_fmt(float(v)) for v in scale)


# ---- suites ----------------------------------------------------------------------------------
def _setting_keys() -> tuple[str, ...]:
    from roa_gym.config import FIELDS

    return ("norm", "scale", *(k for k in FIELDS if k not in ("p", "seed")), "episodes", "seeds", "n_envs", "workers")


#: Keys a ``[[settings]]`` entry (or ``[protocol]``) may set: the norms and scalings, every estimator setting
#: (:class:`~roa_gym.config.AttackConfig`'s fields; the seeds as a list), and the evaluation's own.
SETTING_KEYS = _setting_keys()
_EVALUATION_KEYS = ("norm", "scale", "episodes", "seeds", "n_envs", "workers")


#: The tables of a suite file, and the keys of ``[suite]`` and of an ``[[agents]]`` entry, as load_suite reads them.
_SUITE_TABLES = ("suite", "protocol", "agents", "settings", "tasks")
_SUITE_KEYS = ("name", "description", "root", "leaderboard", "scorecards", "figures", "slices")
_AGENT_ENTRY_KEYS = ("path", "glob", "task", "tasks")


@dataclass(frozen=True)
class SuiteJob:
    """One evaluation of a suite: an agent on a task with one settings entry and one seed."""

    agent: str | None
    task: str
    settings: dict
    seed: int

    def label(self) -> str:
        """Short text for logs."""
        s = self.settings
        extra = ", ".join(f"{k}={s[k]}" for k in ("norm", "horizon", "delta", "grad") if s.get(k) is not None)
        return f"{self.agent or 'autonomous'} on {self.task} [{extra}] seed {self.seed}"


@dataclass(frozen=True)
class Suite:
    """A parsed suite file (agents x tasks x settings x seeds).

    Attributes:
        path: the suite file.
        name, description: from ``[suite]``.
        root: the folder relative paths in the suite are resolved against (``[suite] root``,
            relative to the suite file; default: the checkout holding the file, found by walking up to
            a ``pyproject.toml``; else the suite's folder).
        leaderboard, scorecards, figures: output paths (absolute).
        protocol: the defaults every settings entry starts from.
        jobs: the expanded jobs, in order.
        slices: draw an ROA slice figure per (agent, task) after the run.
    """

    path: Path
    name: str
    description: str
    root: Path
    leaderboard: Path
    scorecards: Path
    figures: Path | None
    protocol: dict
    jobs: tuple[SuiteJob, ...]
    slices: bool = False


def _find_root(start: Path) -> Path:
    for d in [start, *start.parents]:
        if (d / "pyproject.toml").is_file():
            return d
    return start


def load_suite(path: str | os.PathLike) -> Suite:
    """Read a suite TOML file::

        [suite]
        name = "zoo-pendulum"
        leaderboard = "evaluations/leaderboard.csv"     # paths relative to the root (the checkout)
        scorecards = "evaluations/scorecards/zoo-pendulum"
        figures = "evaluations/figures"
        slices = true                                   # also an ROA slice figure per agent and task

        [protocol]                                      # defaults of every [[settings]] entry
        episodes = 10
        seeds = [0]
        restarts = 4

        [[agents]]
        path = "agents/rl-zoo/sac/Pendulum-v1_1"        # one agent ...
        task = "pendulum-v1"                            # ... on one task (or tasks = [...])

        [[agents]]
        glob = "agents/*"                               # every bundle whose agent.toml names a task below
        tasks = ["pendulum-v1"]                         # (no tasks: each bundle on its own task)

        [[settings]]
        norm = ["2", "inf"]
        horizon = 200
        delta = 0.05
        grad = "autodiff"

    Raises:
        LeaderboardError: a missing file, invalid TOML, unknown keys, or no jobs.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise LeaderboardError(f"expected a suite TOML file, actual value: {str(path)!r} does not exist")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as e:
        raise LeaderboardError(f"expected a valid TOML suite file, actual error in {str(path)!r}: {e}") from None
    check_keys(raw, _SUITE_TABLES, where="the top level (tables)", file=path, error=LeaderboardError)
    for key, kind in (("suite", dict), ("protocol", dict), ("agents", list), ("settings", list), ("tasks", list)):
        if key in raw and not isinstance(raw[key], kind):
            raise LeaderboardError(f"expected {'[' + key + ']' if kind is dict else '[[' + key + ']]'} to be a "
                                   f"{'table' if kind is dict else 'list'} in {str(path)!r}, actual value: "
                                   f"{raw[key]!r}")
    check_keys(raw.get("suite", {}), _SUITE_KEYS, where="[suite]", file=path, error=LeaderboardError)
    check_keys(raw.get("protocol", {}), SETTING_KEYS, where="[protocol]", file=path, error=LeaderboardError)
    for i, s in enumerate(raw.get("settings", []), start=1):
        check_keys(s, SETTING_KEYS, where=f"[[settings]] entry {i}", file=path, error=LeaderboardError)
    for i, a in enumerate(raw.get("agents", []), start=1):
        if not isinstance(a, dict):
            raise LeaderboardError(f"expected [[agents]] entry {i} to be a table in {str(path)!r}, actual value: "
                                   f"{a!r}")
        check_keys(a, _AGENT_ENTRY_KEYS, where=f"[[agents]] entry {i}", file=path, error=LeaderboardError)
    head = dict(raw.get("suite", {}))
    root = (path.parent / head["root"]).resolve() if "root" in head else _find_root(path.resolve().parent)

    def at_root(v: str) -> Path:
        p = Path(v)
        return p if p.is_absolute() else root / p

    protocol = dict(raw.get("protocol", {}))
    settings_list = [dict(s) for s in raw.get("settings", [{}])] or [{}]
    default_tasks = raw.get("tasks", [])
    agents: list[tuple[str | None, list[str]]] = []
    for entry in raw.get("agents", []):
        tasks = entry.get("tasks") or ([entry["task"]] if "task" in entry else list(default_tasks))
        if not tasks and "glob" in entry:
            tasks = None  # each bundle on its own task
        elif not tasks:
            raise LeaderboardError(f"expected a task (task = ... or tasks = [...]) for agent entry {entry!r} in "
                                   f"{str(path)!r}")
        if "glob" in entry:
            from roa_gym.bundles import is_bundle, load_bundle

            for folder in sorted(root.glob(entry["glob"])):
                if not is_bundle(folder):
                    continue
                card = load_bundle(folder, verify=False)
                if tasks is None:
                    if card.task:
                        agents.append((_rel_to(folder, root), [card.task]))
                    continue
                mine = [t for t in tasks if _same_task(card.task, t)]
                if mine:
                    agents.append((_rel_to(folder, root), mine))
        elif "path" in entry:
            p = entry["path"]
            agents.append((None if p in ("none", None) else p, list(tasks)))
        else:
            raise LeaderboardError(f"expected path = ... or glob = ... in agent entry {entry!r} of {str(path)!r}")
    jobs = []
    seen = set()
    for agent, tasks in agents:
        for task in tasks:
            for s in settings_list:
                merged = {**protocol, **s}
                seeds = merged.pop("seeds", [0])
                for seed in (seeds if isinstance(seeds, list) else [seeds]):
                    sig = (agent, task, repr(sorted(merged.items())), int(seed))
                    if sig in seen:
                        continue
                    seen.add(sig)
                    jobs.append(SuiteJob(agent=agent, task=task, settings=merged, seed=int(seed)))
    if not jobs:
        raise LeaderboardError(f"expected at least one agent x task x settings job, actual value: none in "
                               f"{str(path)!r}")
    name = str(head.get("name", path.stem))
    figures = head.get("figures", "evaluations/figures")
    return Suite(path=path, name=name, description=str(head.get("description", "")), root=root,
                 leaderboard=at_root(head.get("leaderboard", "evaluations/leaderboard.csv")),
                 scorecards=at_root(head.get("scorecards", f"evaluations/scorecards/{name}")),
                 figures=None if figures in (None, "", "none") else at_root(figures), protocol=protocol,
                 jobs=tuple(jobs), slices=bool(head.get("slices", False)))


def _same_task(card_task: str | None, task: str) -> bool:
    if not card_task:
        return False
    stem = lambda s: Path(s).stem if s.endswith(".toml") else s  # noqa: E731
    if stem(card_task) == stem(task):
        return True
    try:
        from roa_gym.tasks import load_task

        a, b = load_task(card_task), load_task(task)
        return a.name == b.name
    except Exception:  # noqa: BLE001
        return False


def _rel_to(p: Path, root: Path) -> str:
    try:
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def _job_plan(job: SuiteJob, root: Path, tasks_cache: dict):
    from roa_gym.scorecard import plan_evaluation
    from roa_gym.tasks import load_task

    s = job.settings
    task_ref = job.task
    if task_ref.endswith(".toml") and not Path(task_ref).is_absolute():
        task_ref = str(root / task_ref)
    if task_ref not in tasks_cache:
        tasks_cache[task_ref] = load_task(task_ref)
    agent = job.agent
    if agent is not None and not Path(agent).is_absolute() and (root / agent).exists():
        agent_path = str(root / agent)
    else:
        agent_path = agent
    norms = s.get("norm")
    norms = norms if isinstance(norms, list) else ([norms] if norms is not None else None)
    scales = s.get("scale")
    scales = scales if isinstance(scales, list) and (not scales or isinstance(scales[0], (list, str))) else (
        [scales] if scales is not None else None)
    attack = {k: v for k, v in s.items() if k not in _EVALUATION_KEYS}
    plan = plan_evaluation(agent_path, tasks_cache[task_ref], norms=norms, scales=scales, seed=job.seed,
                           episodes=int(s.get("episodes", 10)), n_envs=int(s.get("n_envs", 64)),
                           workers=int(s.get("workers", 1)), **attack)
    # name and path the agent as the suite does (relative to the root), whatever the cwd
    from roa_gym.scorecard import describe_agent

    plan.info = describe_agent(agent, plan.policy)
    return plan


def run_suite(suite: Suite | str | os.PathLike, *, leaderboard: str | os.PathLike | None = None,
              scorecards: str | os.PathLike | None = None, figures: str | os.PathLike | None = "suite",
              limit: int | None = None, dry_run: bool = False, rerun: bool = False, progress: bool = False,
              log=None) -> str:
    """Evaluate every job of a suite not yet on the leaderboard; resumable and crash-safe.

    A job is skipped when all its rows' keys are already in the CSV. Each finished job's rows are
    upserted at once (locked, atomic), and its scorecard is written beside them, so a run killed
    midway leaves a valid CSV with the finished jobs, and the next run starts where it stopped.

    Args:
        suite: a :class:`Suite` or a suite file.
        leaderboard, scorecards: override the suite's output paths.
        figures: folder for the leaderboard figures (and ROA slices if the suite asks); ``"suite"``
            for the suite's own, None to skip.
        limit: evaluate at most this many new jobs.
        dry_run: only report which jobs are done.
        rerun: evaluate every job again, replacing its rows (after an estimator change, say).
        progress: tqdm progress bars.
        log: ``log(str)`` for one line per job (default: silent).

    Returns:
        A summary line: jobs done before, evaluated now, remaining.
    """
    if not isinstance(suite, Suite):
        suite = load_suite(suite)
    log = log or (lambda m: None)
    lb = Leaderboard(leaderboard or suite.leaderboard)
    lb.validate()
    lb.check_writable()
    sc_dir = Path(scorecards or suite.scorecards)
    fig_dir = suite.figures if figures == "suite" else (Path(figures) if figures else None)
    from roa_gym.scorecard import check_out_path

    for folder, what in ((sc_dir, "suite's scorecards"), (fig_dir, "suite's figures")):
        if folder is not None and not dry_run:
            if folder.exists() and not folder.is_dir():
                raise LeaderboardError(f"expected a folder for the {what}, actual value: {str(folder)!r} is a file")
            try:
                check_out_path(folder / "x", what=what)  # before the first job, not after it
            except OSError as e:
                raise LeaderboardError(str(e)) from None
    tasks_cache: dict = {}
    done_before = ran = 0
    remaining = 0
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(suite.jobs), desc=f"suite {suite.name}", unit="job", dynamic_ncols=True)
        plain_log = log

        def log(m: str) -> None:
            bar.clear()
            plain_log(m)
            bar.refresh()
    for i, job in enumerate(suite.jobs, start=1):
        plan = _job_plan(job, suite.root, tasks_cache)
        keys = plan.row_keys()
        have = lb.keys()
        if not rerun and all(k in have for k in keys):
            done_before += 1
            log(f"[{i}/{len(suite.jobs)}] done already: {job.label()}")
            if bar is not None:
                bar.update(1)
            continue
        if dry_run or (limit is not None and ran >= limit):
            remaining += 1
            log(f"[{i}/{len(suite.jobs)}] to do: {job.label()}")
            if bar is not None:
                bar.update(1)
            continue
        log(f"[{i}/{len(suite.jobs)}] evaluating: {job.label()} ({plan.grad})")
        card = plan.run(progress=progress)
        out = sc_dir / f"{_safe(card.agent.name)}__{_safe(card.env.task)}__{keys[0][:10]}.json"
        card.save(out, overwrite=True)
        try:
            lb.upsert(rows_from_scorecard(card, _rel_to(out, suite.root)))
        except (LeaderboardError, OSError) as e:
            raise LeaderboardError(f"{' '.join(str(e).split())}; the computed scorecard of {job.label()} is saved "
                                   f"at {out}") from None
        ran += 1
        log("    -> " + "; ".join(f"l{e.norm_label} radius {e.radius:.4g} [{e.r_lo:.4g}, {e.r_hi:.4g}]"
                                  for e in card.estimates) + f"; return {card.returns.mean:.1f}; {card.wall_s:.1f} s")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    written = []
    if fig_dir is not None and not dry_run and len(lb) > 0:
        written += lb.plot(fig_dir, prefix=_safe(lb.path.stem))
        if suite.slices and remaining == 0:
            written += _suite_slices(suite, lb, fig_dir, tasks_cache, log)
    parts = [f"suite {suite.name}: {len(suite.jobs)} jobs; {done_before} done before, {ran} evaluated now, "
             f"{remaining} remaining; {time.perf_counter() - t0:.1f} s; leaderboard {lb.path}"]
    parts += [f"figure {p}" for p in written]
    return "\n".join(parts)


def _safe(s: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "-", s).strip("-") or "x"


def _suite_slices(suite: Suite, lb: Leaderboard, fig_dir: Path, tasks_cache: dict, log) -> list[Path]:
    """One ROA slice per (agent, task) of the suite, for the first job's first estimate (from its
    scorecard: no new search)."""
    from roa_gym.plots import plot_roa_slice
    from roa_gym.scorecard import Scorecard, build_loop

    out = []
    seen = set()
    rows = lb.rows()
    for job in suite.jobs:
        if (job.agent, job.task) in seen:
            continue
        seen.add((job.agent, job.task))
        plan = _job_plan(job, suite.root, tasks_cache)
        key = plan.row_keys()[0]
        row = next((r for r in rows if r["key"] == key), None)
        if row is None or not row["scorecard"]:
            continue
        sc_path = Path(row["scorecard"])
        sc_path = sc_path if sc_path.is_absolute() else suite.root / sc_path
        if not sc_path.is_file():
            continue
        card = Scorecard.load(sc_path)
        est = card.estimates[0]
        loop, _ = build_loop(plan.task, plan.policy, est.grad if est.grad == "autodiff" else "fd-forward")
        path = fig_dir / f"slice-{_safe(card.agent.name)}__{_safe(card.env.task)}.png"
        log(f"slice figure: {path}")
        plot_roa_slice(loop, est, path, resolution=61, title=f"{card.agent.name} on {card.env.task}")
        if callable(getattr(loop, "close", None)) and loop is not plan.torch_loop:
            loop.close()
        out.append(path)
    return out


def protocol_header(df) -> str:
    """The protocol of a leaderboard's rows, as markdown lines (what the numbers mean)."""
    def vals(col: str) -> str:
        v = sorted({str(x) for x in df[col].dropna()}, key=str)
        return ", ".join(v) if v else "-"

    fmt = lambda col: ", ".join(f"{x:g}" for x in sorted(set(df[col].dropna())))  # noqa: E731
    lines = [
        f"Protocol: T = {fmt('T')}; delta = {fmt('delta')} (x0 fails when ||d(x_T, x_e)||^2 > delta, on divergence, "
        f"or on termination where that is failure); norm = l{vals('norm').replace(', ', ', l')}; C = {vals('scale')} "
        f"(spec: the task's diagonal scaling); restarts = {fmt('restarts')}; steps = {fmt('steps')}; rtol = "
        f"{fmt('rtol')}; grad = {vals('grad')}; seeds = {fmt('seed')}; return over {fmt('episodes')} episodes.",
        "Radius: the largest r with no failing x0 found by the attack in {x : ||C (x - x_e)||_p <= r}: an estimate, "
        "not a certificate; [r_lo, r_hi] brackets it (r_hi: a counterexample in hand; inf: none up to r_max, the "
        "whole admissible box). check: failures among uniform samples in the ball (and the one-sided 95% upper "
        "bound on the failing fraction); a nonzero count means the attack missed failing states inside the ball, "
        "so that radius overestimates.",
    ]
    return "\n\n".join(lines)


def flags_with_disagreement(df) -> list[str]:
    """Each row's ``flags`` cell, with ``grad-modes-disagree`` added where another row of the same cell
    (agent sha256, task, norm, scale, T, delta) ran under another gradient mode and their brackets conflict
    (one's r_lo above the other's r_hi beyond rtol: one mode cleared a ball holding the other's
    counterexample)."""
    from roa_gym.search import brackets_conflict

    out = [str(f) if isinstance(f, str) else "" for f in df["flags"]]
    cell = ["agent_sha256", "task", "norm", "scale", "T", "delta"]
    recs = df[cell + ["grad", "r_lo", "r_hi", "rtol"]].to_dict("records")
    for i, a in enumerate(recs):
        for j, b in enumerate(recs):
            if j == i or a["grad"] == b["grad"] or any(a[c] != b[c] for c in cell):
                continue
            rtol = max(a["rtol"] if a["rtol"] == a["rtol"] else 0, b["rtol"] if b["rtol"] == b["rtol"] else 0)
            if brackets_conflict(a["r_lo"], a["r_hi"], b["r_lo"], b["r_hi"], rtol):
                parts = [f for f in out[i].split(";") if f]
                if "grad-modes-disagree" not in parts:
                    out[i] = ";".join(parts + ["grad-modes-disagree"])
    return [f.replace(";", ", ") or "-" for f in out]


def render_table(lb: Leaderboard, *, sort: str = "radius", task: str | None = None, markdown: bool = False) -> str:
    """The ranked leaderboard as text (or markdown with the protocol header, for the README)."""
    df = lb.to_frame()
    if task is not None:
        df = df[df["task"] == task]
        if df.empty:
            raise LeaderboardError(f"expected a task present in {str(lb.path)!r}, actual value: {task!r}; present: "
                                   f"{sorted(set(lb.to_frame()['task']))}")
    if df.empty:
        return f"(leaderboard {lb.path} is empty)"
    rk = ranking(df, sort=sort)
    rk = rk.assign(flags=flags_with_disagreement(rk))
    rk = rk.assign(bracket=[f"[{lo:.3g}, {'inf' if math.isinf(hi) else format(hi, '.3g')}]"
                            for lo, hi in zip(rk["r_lo"], rk["r_hi"])],
                   ret=[f"{m:.1f} +/- {s:.1f}" for m, s in zip(rk["mean_return"], rk["std_return"])],
                   check=[f"{int(f)}/{int(n)}" if n == n else "" for f, n in zip(rk["check_failures"],
                                                                                   rk["check_n"])],
                   T_=rk["T"].map("{:g}".format), delta_=rk["delta"].map("{:g}".format),
                   n_rollouts_=rk["n_rollouts"].map(lambda v: "" if v != v else f"{int(v)}"),
                   rank_=rk["rank"].map(lambda v: f"{int(v)}"))
    cols = ["rank_", "agent", "algo", "task", "norm", "T_", "delta_", "grad", "radius", "bracket", "ret", "check",
            "n_rollouts_", "wall_s", "flags"]
    view = rk[cols].rename(columns={"rank_": "rank", "T_": "T", "delta_": "delta", "ret": "return",
                                    "n_rollouts_": "rollouts", "bracket": "[r_lo, r_hi]"})
    if markdown:
        return protocol_header(df) + "\n\n" + markdown_table(view, floatfmt=".3g")
    return view.to_string(index=False)


__all__ = ["COLUMNS", "KEY_FIELDS", "Leaderboard", "row_key", "normalise_row", "to_frame", "ranking",
           "markdown_table", "rows_from_scorecard", "scale_label", "Suite", "SuiteJob", "load_suite", "run_suite",
           "render_table", "protocol_header"]
