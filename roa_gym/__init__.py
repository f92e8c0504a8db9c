"""roa_gym: region-of-attraction radii of trained RL policies, by PGD attacks over initial states.

``import roa_gym`` stays light: torch, SB3 and dm_control load only when used. The main entry
points load lazily through module ``__getattr__``::

    from roa_gym import estimate_roa, load_policy, load_task
"""

from __future__ import annotations

import importlib
from importlib import metadata as _metadata
from typing import Any

try:  # the one source of the version is pyproject.toml's; the scorecards read the same installed metadata
    __version__ = _metadata.version("roa-gym")
except _metadata.PackageNotFoundError:  # pragma: no cover - a checkout on sys.path that was never installed
    __version__ = "0+unknown"

_LAZY = {
    "estimate_roa": "roa_gym.search",
    "ROAEstimate": "roa_gym.search",
    "StateSpec": "roa_gym.specs",
    "get_spec": "roa_gym.specs",
    "register_spec": "roa_gym.specs",
    "TorchClosedLoop": "roa_gym.closed_loop",
    "load_policy": "roa_gym.policies",
    "load_model": "roa_gym.models",
    "load_task": "roa_gym.tasks",
    "register_task": "roa_gym.tasks",
    "ResetToState": "roa_gym.wrappers",
    "GymClosedLoop": "roa_gym.rollout",
    "Scorecard": "roa_gym.scorecard",
    "evaluate_agent": "roa_gym.evaluate",
    "AttackConfig": "roa_gym.config",
    "EvalSettings": "roa_gym.config",
    "Leaderboard": "roa_gym.leaderboard",
    "ROACallback": "roa_gym.callbacks",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'roa_gym' has no attribute {name!r}")
