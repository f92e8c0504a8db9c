"""Exceptions. One root class, as in ``gymnasium.error``."""

from __future__ import annotations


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
