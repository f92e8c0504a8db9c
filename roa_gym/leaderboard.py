"""The leaderboard: one fixed-schema CSV, one row per (agent sha256, task, settings).

Writes are safe for concurrent writers and for crashes:

- every write holds an inter-process lock (``filelock``, a ``<file>.lock`` beside the CSV);
- the new file is written to a temporary file in the same folder and moved over the old one with
  ``os.replace``, so a reader (or a crash) only ever sees the old file or the new one;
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
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from roa_gym.errors import LeaderboardError

#: The fixed schema, in order. The first 16 are DESIGN §4's columns; the rest make a row's key and
#: provenance explicit.
COLUMNS: tuple[str, ...] = (
    "agent", "algo", "env", "obs", "norm", "T", "delta", "radius", "r_lo", "r_hi",
    "mean_return", "std_return", "n_rollouts", "wall_s", "seed", "created_at",
    "agent_sha256", "task", "task_sha256", "grad", "update", "restarts", "steps", "rtol", "eps", "scale",
    "r_max", "at_cap", "check_n", "check_failures", "check_upper95", "episodes", "roa_gym_version",
    "scorecard", "key",
)

#: The settings that, with the agent's sha256 and the task, identify a row.
KEY_FIELDS: tuple[str, ...] = ("agent_sha256", "task", "norm", "scale", "T", "delta", "grad", "update",
                               "restarts", "steps", "rtol", "eps", "seed", "episodes")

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


def row_key(row: Mapping[str, Any]) -> str:
    """The dedupe key of a row: a short hash of (agent sha256, task, settings).

    An agent without a file (sha256 "") is keyed by its path instead.
    """
    parts = []
    for k in KEY_FIELDS:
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

    def _read(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        if self.path.is_dir():
            raise LeaderboardError(f"expected a leaderboard CSV file, actual value: {str(self.path)!r} is a folder")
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
        if tuple(header) != COLUMNS:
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
            if len(cells) != len(COLUMNS):
                raise LeaderboardError(f"expected {len(COLUMNS)} cells per row in {str(self.path)!r}, "
                                       f"actual value: {len(cells)} cells on line {i}")
            rows.append(dict(zip(COLUMNS, cells)))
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

        self.path.parent.mkdir(parents=True, exist_ok=True)
        return FileLock(str(self.path) + ".lock", timeout=self.timeout)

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

    append = upsert

    def remove(self, keys: Iterable[str]) -> int:
        """Remove rows by key; returns how many were removed."""
        keys = set(keys)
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
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=str(self.path.parent))
        try:
            with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
                f.write(buf.getvalue())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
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

    def plot(self, outdir: str | os.PathLike, *, prefix: str = "leaderboard") -> list[Path]:
        """Write the seaborn figures (radius per agent with [r_lo, r_hi] bars; radius vs return)."""
        from roa_gym.plots import plot_leaderboard

        return plot_leaderboard(self.to_frame(), outdir, prefix=prefix)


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


GROUP = ("task", "norm", "T", "delta", "grad")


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
            "agent": card.agent.name, "algo": card.agent.algorithm, "env": card.env.id, "obs": card.env.obs,
            "norm": est.norm_label, "T": est.horizon, "delta": est.delta, "radius": est.radius, "r_lo": est.r_lo,
            "r_hi": est.r_hi, "mean_return": card.returns.mean, "std_return": card.returns.std,
            "n_rollouts": est.n_rollouts, "wall_s": round(est.wall_s, 3), "seed": card.seed,
            "created_at": card.created_at, "agent_sha256": card.agent.sha256, "task": card.env.task,
            "task_sha256": card.task_sha256, "grad": est.grad, "update": est.update, "restarts": est.restarts,
            "steps": est.steps, "rtol": est.rtol, "eps": est.eps, "scale": scale_label(scale),
            "r_max": est.r_max, "at_cap": bool(est.at_cap), "check_n": est.check_n,
            "check_failures": est.check_failures, "check_upper95": est.check_upper95,
            "episodes": card.returns.episodes, "roa_gym_version": card.versions.get("roa_gym", ""),
            "scorecard": "" if scorecard_path is None else Path(scorecard_path).as_posix(),
        })
    return rows


def scale_label(scale: Any) -> str:
    """Text of a scaling choice: "spec" for the spec's default C, else the diagonal ``a;b;c``."""
    if scale is None or (isinstance(scale, str) and scale in ("", "spec", "default")):
        return "spec"
    if isinstance(scale, str):
        return scale
    return ";".join(_fmt(float(v)) for v in scale)


__all__ = ["COLUMNS", "KEY_FIELDS", "Leaderboard", "row_key", "normalise_row", "to_frame", "ranking",
           "markdown_table", "rows_from_scorecard", "scale_label"]
