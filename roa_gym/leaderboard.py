"""The leaderboard store: one fixed-schema CSV, one row per (agent sha256, task, settings).

This module is the file and its rows only; the suite runner is :mod:`roa_gym.suites`, the ranked tables
:mod:`roa_gym.report`, the figures :mod:`roa_gym.plots`.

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
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from roa_gym.config import ROW_FIELDS, AttackConfig
from roa_gym.criteria import label
from roa_gym.errors import LeaderboardError
from roa_gym.paths import UnsafePathError, lock_holder, replace_problem, replace_text, write_target
from roa_gym.plots import plot_leaderboard
from roa_gym.report import ranking

#: The fixed schema, in order. The first 16 are the columns of docs/method.md §3; the rest make a row's key and
#: provenance explicit.
COLUMNS: tuple[str, ...] = (
    "agent", "algo", "env", "obs", "norm", "T", "delta", "radius", "r_lo", "r_hi",
    "mean_return", "std_return", "n_rollouts", "wall_s", "seed", "created_at",
    "agent_sha256", "task", "task_sha256", "grad", "update", "restarts", "steps", "rtol", "eps", "scale",
    "r_max", "at_cap", "check_n", "check_failures", "check_upper95", "flags", "settings", "episodes",
    "roa_gym_version", "group",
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
#: The ``group`` column (the agent family of a training seed, from a suite's ``[[agents]] group``) came later and is
#: not part of the key, so a file without it reads with every key unchanged and its group as "" (none).
_LEGACY_SCHEMAS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (tuple(c for c in COLUMNS if c not in ("flags", "settings", "group")), _KEY_FIELDS_V0),  # 0.1.0 at 7450553
    (tuple(c for c in COLUMNS if c not in ("settings", "group")), _KEY_FIELDS_V0),  # 0.1.x: with flags
    (tuple(c for c in COLUMNS if c != "group"), KEY_FIELDS),  # 0.1.x: with settings, before groups
)

_NUMERIC_KEY = ("T", "delta", "restarts", "steps", "rtol", "eps", "seed", "episodes")

#: Columns read back as numbers by :meth:`Leaderboard.to_frame`.
NUMERIC = ("T", "delta", "radius", "r_lo", "r_hi", "mean_return", "std_return", "n_rollouts", "wall_s", "seed",
           "restarts", "steps", "rtol", "eps", "r_max", "check_n", "check_failures", "check_upper95", "episodes")

#: ``dtype=`` for reading a leaderboard with ``pandas.read_csv`` yourself: text columns stay text (without it the
#: norm column "2", "inf" is read as the floats 2.0, inf, a group "1" as an int, an empty flags cell as NaN); use
#: with ``keep_default_na=False`` and convert :data:`NUMERIC` with ``pd.to_numeric``. :meth:`Leaderboard.to_frame`
#: does all of that.
CSV_DTYPES: dict[str, type] = {c: str for c in COLUMNS if c not in NUMERIC}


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
    return {"agent": agent, "agent_sha256": agent_sha256, "task": task, "task_sha256": task_sha256,
            "norm": config.norm_label, "scale": scale_label(scale), "T": config.horizon, "delta": config.delta,
            "grad": config.grad, "update": config.effective_update, "restarts": config.restarts, "steps": config.steps,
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
        timeout: seconds to wait for the lock before giving up with a :class:`LeaderboardError` (default:
            ``$ROA_GYM_LOCK_TIMEOUT``, else :data:`LOCK_TIMEOUT_S`).
        on_wait: called with one line (the lock file and who holds it) when a write has waited
            :data:`LOCK_NOTICE_S` seconds for the lock; default: a warning on the ``roa_gym.leaderboard`` logger.
    """

    def __init__(self, path: str | os.PathLike, *, timeout: float | None = None,
                 on_wait: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        if timeout is None:
            timeout = _env_timeout()
        self.timeout = float(timeout)
        self.on_wait = on_wait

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
            if st.st_nlink > 1:
                raise LeaderboardError(f"expected a leaderboard CSV with one name, actual value: {str(self.path)!r} "
                                       f"{replace_problem(st.st_mode, st.st_nlink)} (it was left untouched)")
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
        the path itself; a symlink loop is a :class:`LeaderboardError`."""
        try:
            return write_target(self.path, what="leaderboard")
        except UnsafePathError as e:
            raise LeaderboardError(str(e)) from None

    def _read(self) -> list[dict[str, str]]:
        if not self.path.exists():
            self._target()  # a symlink loop is an error, not an empty leaderboard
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
        legacy = False
        for cols, fields in _LEGACY_SCHEMAS:
            if tuple(header) == cols:
                key_fields, legacy = fields, True
                break
        if tuple(header) != COLUMNS and not legacy:
            shown = ",".join(header)
            if len(shown) > 80:
                shown = shown[:77] + "..."
            raise LeaderboardError(
                f"expected a roa_gym leaderboard CSV with header {','.join(COLUMNS[:4])},... "
                f"({len(COLUMNS)} columns), actual header of {str(self.path)!r}: {shown!r}; "
                f"pass another leaderboard path or move this file away (it was left untouched)"
            )
        rows: list[dict[str, str]] = []
        seen: dict[str, int] = {}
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
            self._check_numbers(row, i)
            if legacy:  # an earlier schema: today's columns, today's key
                row = {c: row.get(c, "") for c in COLUMNS}
                row["key"] = row_key(row)
            if row["key"] in seen:  # a pasted copy: shown twice, both at rank 1
                raise LeaderboardError(f"expected one row per key in {str(self.path)!r}, actual value: line {i} "
                                       f"repeats line {seen[row['key']]} (key {row['key']}); delete one of them "
                                       f"(the file was left untouched)")
            seen[row["key"]] = i
            rows.append(row)
        return rows

    def _check_numbers(self, row: Mapping[str, str], line: int) -> None:
        """The :data:`NUMERIC` cells of a row read as numbers (or are empty), else an error naming the line."""
        for c in NUMERIC:
            v = row.get(c, "")
            if not v:
                continue
            try:
                float(v)
            except ValueError:
                raise LeaderboardError(f"expected a number in column {c!r} on line {line} of {str(self.path)!r}, "
                                       f"actual value: {v!r}; fix the cell or delete the line (the file was left "
                                       f"untouched)") from None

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
        with self._locked():
            old = self._read()
            merged = _merge(old, new)
            self._write_atomic(merged)
        return [r["key"] for r in new]

    @contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the lock; past :data:`LOCK_NOTICE_S` seconds of waiting say so (``on_wait``: the lock file and
        its holder), past ``timeout`` give up with one line."""
        from filelock import Timeout

        lock = self._lock()
        t0 = time.monotonic()
        try:
            lock.acquire(timeout=min(LOCK_NOTICE_S, self.timeout))
        except Timeout:
            holder = lock_holder(lock.lock_file)
            self._say(f"waiting up to {self.timeout:g} s for the leaderboard lock {lock.lock_file}, held by {holder}")
            try:
                lock.acquire(timeout=max(0.0, self.timeout - (time.monotonic() - t0)))
            except Timeout:
                raise LeaderboardError(f"expected to lock {str(self.path)!r} within {self.timeout:g} s, actual "
                                       f"value: {holder} holds {lock.lock_file}; retry when it is done, or remove "
                                       f"the lock file if that process is gone") from None
        try:
            yield
        finally:
            lock.release()

    def _say(self, line: str) -> None:
        if self.on_wait is not None:
            self.on_wait(line)
        else:
            import logging

            logging.getLogger(__name__).warning(line)

    def remove(self, keys: Iterable[str]) -> int:
        """Remove rows by key; returns how many were removed."""
        keys = set(keys)
        self.check_writable()
        with self._locked():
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
        replace_text(self._target(), buf.getvalue(), what="leaderboard")

    # ---- analysis -----------------------------------------------------------------------------
    def to_frame(self):
        """The rows as a pandas DataFrame: the :data:`NUMERIC` columns as numbers (``inf`` kept, an empty cell
        NaN), ``at_cap`` as bool (False where not recorded), every other column as text (``norm`` "1", "2", "inf";
        ``scale`` "spec" or the diagonal; ``flags``, ``settings``, ``group`` "" where empty)."""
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
        return plot_leaderboard(self.to_frame(), outdir, prefix=prefix or self.path.stem)


#: Seconds a write waits for the lock before it says that it waits (and for whom), and before it gives up.
LOCK_NOTICE_S = 2.0
LOCK_TIMEOUT_S = 60.0


def _env_timeout() -> float:
    text = os.environ.get("ROA_GYM_LOCK_TIMEOUT", "")
    try:
        v = float(text) if text else LOCK_TIMEOUT_S
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise LeaderboardError(f"expected $ROA_GYM_LOCK_TIMEOUT a number of seconds >= 0, actual value: {text!r}")
    return v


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
    df["at_cap"] = (df["at_cap"] == "true").astype(bool)  # "" (not recorded): False
    df["criterion"] = [criterion_of_settings(t) for t in df["settings"]]
    return df


def criterion_of_settings(text: Any) -> str:
    """The criterion (with its parameter: :attr:`~roa_gym.config.AttackConfig.criterion_label`) of a row's
    ``settings`` text. Texts leave the criterion out where ``tail_from`` implies it, so a row from before
    criteria had names reads ``terminal`` (or ``tail(t0=...)`` where it had a tail_from)."""
    kv = dict(item.split("=", 1) for item in str(text or "").split(";") if "=" in item)
    tail = kv.get("tail_from", "none")
    tail = None if tail in ("", "none") else tail
    name = kv.get("criterion", "tail" if tail is not None else "terminal")
    box = kv.get("safe_box", "none")
    if name == "survival" and box != "none":
        return f"survival(box={box})"  # the text key_text wrote: roa_gym.criteria.box_text
    return label(name, tail_from=tail, settle_steps=kv.get("settle_steps"))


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
            "group": getattr(card.agent, "group", ""),
            "scorecard": "" if scorecard_path is None else Path(scorecard_path).as_posix(),
        })
    return rows


def estimate_config(est: Any) -> Any:
    """The :class:`~roa_gym.config.AttackConfig` of an estimate (rebuilt from its fields for an estimate written
    before estimates carried it)."""
    if getattr(est, "config", None) is not None:
        return est.config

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


__all__ = ["COLUMNS", "KEY_FIELDS", "NUMERIC", "CSV_DTYPES", "Leaderboard", "row_key", "row_identity", "normalise_row",
           "to_frame", "rows_from_scorecard", "estimate_config", "scale_label", "criterion_of_settings"]
