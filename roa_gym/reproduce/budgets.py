"""The reproduction's budgets, as data: ``budgets.toml`` beside this module, read once.

:data:`BUDGETS` maps experiment -> mode (``"quick"``, ``"full"``) -> what is run. ``estimate`` entries (and
``state_estimate``, ``state``, ``pixels``) are :func:`~roa_gym.search.estimate_roa` settings (its defaults for the
rest); ``grid`` is grid points per axis of the slice truth. The shared sets (``[sets]`` in the file) are one dict
each, as the experiments that name them share it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: The data file.
BUDGETS_FILE = Path(__file__).with_name("budgets.toml")


def _resolve(value: Any, sets: dict[str, dict[str, Any]]) -> Any:
    """``value`` with every ``"@NAME"`` string replaced by ``sets[NAME]`` (the same dict each time)."""
    if isinstance(value, str) and value.startswith("@"):
        return sets[value[1:]]
    if isinstance(value, dict):
        return {k: _resolve(v, sets) for k, v in value.items()}
    return value


def load_budgets(path: Path = BUDGETS_FILE) -> tuple[dict[str, dict[str, dict[str, Any]]],
                                                      dict[str, dict[str, Any]], dict[str, Any]]:
    """Read a budgets file.

    Args:
        path: the TOML file (default :data:`BUDGETS_FILE`).

    Returns:
        ``(budgets, sets, cubic_large)``: per experiment and mode the budget, the shared sets by name, and the cubic
        system's budget at n >= 500.
    """
    with open(path, "rb") as f:
        data = tomllib.load(f)
    sets = data["sets"]
    return _resolve(data["experiments"], sets), sets, data["cubic_large"]


BUDGETS, _SETS, CUBIC_LARGE = load_budgets()
_STATE_QUICK = _SETS["state_quick"]
#: Pixel estimates in the full run: every rollout renders each frame (about 10-30 ms per step on 2 cores), so a
#: smaller budget than the state tasks' (fewer probes: each is a full T-step rollout), as the shipped agents' table.
_PIXEL_FULL = _SETS["pixel_full"]
_PIXEL_QUICK = _SETS["pixel_quick"]

__all__ = ["BUDGETS", "BUDGETS_FILE", "CUBIC_LARGE", "load_budgets"]
