"""Exceptions. One root class, as in ``gymnasium.error``."""

from __future__ import annotations

from collections.abc import Iterable


class Error(Exception):
    """Root of roa_gym's exceptions."""


class SpecError(Error, ValueError):
    """A state spec or task file is invalid."""


class TaskError(Error, ValueError):
    """An unknown task, or a task file that cannot be used."""


class StateNotSettable(Error, TypeError):
    """The environment offers no way to put it in a given state."""


class PolicyLoadError(Error, ValueError):
    """A policy source could not be loaded."""


class LeaderboardError(Error, ValueError):
    """A leaderboard CSV is invalid or cannot be written."""


class DependencyNotInstalled(Error, ImportError):
    """An optional dependency is missing."""


class RolloutWorkerDied(Error, RuntimeError):
    """A rollout worker process (or a Ray actor, beyond its restarts) died while it held part of a batch."""


def check_keys(table: object, known: Iterable[str], *, where: str, file: object, error: type[Error]) -> None:
    """Refuse keys of a config table that no code reads: one line naming the file, the table and the
    nearest known key (``did you mean 'restarts'?``).

    Args:
        table: the parsed table (a dict; anything else is left to the caller's type check).
        known: the keys the reading code understands.
        where: the table as the file spells it, e.g. ``"[attack]"`` or ``"[[settings]] entry 2"``.
        file: the config file, for the message.
        error: the exception class to raise.
    """
    if not isinstance(table, dict):
        return
    known = sorted(set(known))
    unknown = sorted(k for k in table if k not in known)
    if not unknown:
        return
    import difflib

    hints = []
    for k in unknown:
        close = difflib.get_close_matches(str(k), known, n=1, cutoff=0.6)
        if close:
            hints.append(f"did you mean {close[0]!r} for {k!r}?" if len(unknown) > 1 else f"did you mean {close[0]!r}?")
    what = f"key {unknown[0]!r}" if len(unknown) == 1 else f"keys {unknown}"
    raise error(f"unknown {what} in {where} of {file}; " + (" ".join(hints) + " " if hints else "")
                + f"known keys: {', '.join(known) or '(none)'}")
