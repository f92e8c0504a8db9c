"""``roa-gym reproduce``: the experiments of Havens et al. (L4DC 2022), one command, one table, the figures.

Each experiment is one module (:mod:`~roa_gym.reproduce.yin_l2`, :mod:`~roa_gym.reproduce.yin_scaled`,
:mod:`~roa_gym.reproduce.pendulum_pixels`, :mod:`~roa_gym.reproduce.cartpole` for both cartpoles,
:mod:`~roa_gym.reproduce.cubic`, :mod:`~roa_gym.reproduce.cubic_10000`, :mod:`~roa_gym.reproduce.convergence`)
whose function drives the package's public pieces (:func:`roa_gym.search.estimate_roa`,
:func:`roa_gym.evaluate.plan_evaluation`, :func:`roa_gym.scaling.search_scaling`, the slice grids and figures of
:mod:`roa_gym.plots`) and returns one row: the paper's number or claim (with its section), ours, the settings, the
rollouts, the wall and CPU time and the flags, plus a details section and its figures. :func:`run_reproduction`
(:mod:`~roa_gym.reproduce.driver`) runs the experiments asked for and writes ``results/paper.md`` and
``results/paper.json`` (:mod:`~roa_gym.reproduce.report`) and the figures under ``figures/paper/`` of the output
folder (default: the checkout's ``evaluations/``; with ``quick``, ``roa-gym-out/reproduce-quick``, so that a smoke
run never stands in for the real table).

Experiments (names for ``--only``): :data:`EXPERIMENTS`. ``quick`` runs every one at small budgets (pixel
experiments at tiny ones, with a shorter horizon for the pixel pendulum); the budgets of both modes are data,
``budgets.toml`` beside this file (:data:`BUDGETS`). Rows of an earlier run with the same budget that this run does
not redo are kept (each row says when it ran), so ``--only cubic-10000`` adds the long run to a finished table; an
experiment's finished cases are kept as they land (:mod:`~roa_gym.reproduce.store`), so a killed run resumes.

The paper's numbers and claims (:data:`PAPER`, :mod:`~roa_gym.reproduce.paper`) are quoted from its text; where it
gives a figure only, the row says so.

The names below the paper's and the budgets' are loaded on first use, so that importing this package (the CLI's
parser does, for the experiments' names) does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from roa_gym.reproduce.budgets import _PIXEL_FULL, _PIXEL_QUICK, _STATE_QUICK, BUDGETS, CUBIC_LARGE
from roa_gym.reproduce.paper import (
    CARTPOLE_DELTA,
    CARTPOLE_T_PHYSICS,
    COLUMNS,
    CUBIC_DELTA,
    CUBIC_T,
    EXPERIMENTS,
    PAPER,
    PAPER_CUBIC_1000_S,
    PAPER_REF,
    TITLES,
    YIN_DELTA,
    YIN_T,
    YIN_VIEW,
)

#: Name -> the submodule that defines it (imported on first access).
_LAZY = {
    **dict.fromkeys(("Context", "RUNNERS", "default_root", "run_reproduction", "select"), "driver"),
    **dict.fromkeys(("ReproduceError", "_agent_path", "_budget_text", "_cpu_time", "_est_record", "_estimate",
                     "_flags_of", "_load", "_md_table", "_odd", "_uniq", "_yin_grid"), "common"),
    **dict.fromkeys(("table_rows", "to_markdown", "_write", "_json_default", "_cell", "_read_paper", "_kept"),
                    "report"),
    **dict.fromkeys(("_read_partial", "_append_partial"), "store"),
    **dict.fromkeys(("machine_meta", "_git_state"), "meta"),
    "exp_yin_l2": "yin_l2", "exp_yin_scaled": "yin_scaled", "exp_pendulum_pixels": "pendulum_pixels",
    **dict.fromkeys(("exp_cartpole_balance", "exp_cartpole_double", "_cartpole", "_cartpole_row", "_cartpole_table"),
                    "cartpole"),
    **dict.fromkeys(("exp_cubic", "plot_cubic", "_cubic_case", "_cubic_summary", "_cubic_table"), "cubic"),
    "exp_cubic_10000": "cubic_10000", "exp_convergence": "convergence",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["EXPERIMENTS", "PAPER", "BUDGETS", "COLUMNS", "run_reproduction", "select", "default_root", "table_rows",
           "to_markdown", "plot_cubic", "machine_meta", "ReproduceError", "TITLES", "RUNNERS", "Context",
           "PAPER_REF", "CUBIC_LARGE", "CARTPOLE_DELTA", "CARTPOLE_T_PHYSICS", "CUBIC_DELTA", "CUBIC_T",
           "PAPER_CUBIC_1000_S", "YIN_DELTA", "YIN_T", "YIN_VIEW", "_PIXEL_FULL", "_PIXEL_QUICK", "_STATE_QUICK"]
