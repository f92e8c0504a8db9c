"""The report: ``results/paper.json`` and ``results/paper.md`` (the header, the main table, each experiment's
details and figures), written under a lock after every experiment."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.reproduce.paper import COLUMNS, EXPERIMENTS, PAPER_REF

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


def _read_paper(path: Path) -> dict[str, Any]:
    """paper.json's payload, or {} where there is none or it cannot be read."""
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def _kept(old: dict[str, Any], names: Sequence[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """What a run of ``names`` at ``old``'s budget keeps of it: the other experiments' rows, and the records of
    the runs that made them."""
    rows = {k: v for k, v in old.get("rows", {}).items() if k in EXPERIMENTS and k not in names}
    runs = [r for r in old.get("runs", []) if any(v.get("run") == r.get("id") for v in rows.values())]
    return rows, runs


def _write(ctx: Context, meta: dict[str, Any], runs: list[dict[str, Any]], rows: dict[str, Any], *,
           partial: bool) -> dict[str, Any]:
    """Write paper.json and paper.md (after every experiment, so a long run leaves what it finished).

    Under a lock (``paper.json.lock``), the rows of the experiments this run does not redo are read again from
    disk, not kept from this run's start: two ``--only`` runs into one folder at once (two terminals, hours each)
    then both keep their rows, whichever writes last. ``rows`` is updated in place with what was read."""
    from filelock import FileLock

    path = ctx.results / "paper.json"
    with FileLock(str(path) + ".lock"):
        disk = _read_paper(path)
        known = {r.get("id"): r for r in runs}
        if disk.get("mode") == ctx.mode:
            kept_rows, kept_runs = _kept(disk, meta["experiments"])
            rows.update(kept_rows)
            known.update({r.get("id"): r for r in kept_runs})  # another run's own record is the newer
        ordered = {k: rows[k] for k in EXPERIMENTS if k in rows}
        used = {v.get("run") for v in ordered.values()}
        this = {**meta, "finished": not partial}
        all_runs = [r for i, r in known.items() if i != meta["id"] and i in used] + [this]
        payload = {"mode": ctx.mode, "runs": all_runs, "columns": list(COLUMNS), "rows": ordered}
        tmp = ctx.results / ".paper.json.tmp"
        tmp.write_text(json.dumps(payload, indent=2, default=_json_default) + "\n")
        os.replace(tmp, path)
        tmp = ctx.results / ".paper.md.tmp"
        tmp.write_text(to_markdown(payload))
        os.replace(tmp, ctx.results / "paper.md")
    return payload


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def _cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def table_rows(payload: dict[str, Any]) -> list[dict[str, str]]:
    """The main table: one row per experiment, :data:`COLUMNS`.

    Args:
        payload: paper.json's payload (``rows`` by experiment name).

    Returns:
        One dict per experiment, keyed by the columns, the cells as text.
    """
    out = []
    for name, r in payload["rows"].items():
        rollouts = f"{r['rollouts']:,}" + (f" + {r['grid_rollouts']:,} grid" if r.get("grid_rollouts") else "")
        out.append({"experiment": f"**{name}**: {r['title']}",
                    "paper": f"{r['paper']['claim']} ({r['paper']['source']})",
                    "ours": r["ours"], "settings": r["settings"], "rollouts": rollouts,
                    "wall (s)": f"{r['wall_s']:.1f} (CPU {r['cpu_s']:.1f})",
                    "flags": ", ".join(r["flags"]) or "-"})
    return out


def to_markdown(payload: dict[str, Any]) -> str:
    """paper.md: the header (when, where, which budget, how to regenerate), the table, details and figures.

    Args:
        payload: paper.json's payload (``mode``, ``runs``, ``rows``).

    Returns:
        The markdown text.
    """
    runs = payload["runs"]
    mode = payload["mode"]
    lines = [f"# Havens et al. (2022) reproduced with roa_gym ({mode} budget)", ""]
    if mode == "quick":
        lines += ["**Quick budget**: every experiment at a small budget (pixel experiments tiny, the pixel pendulum at "
                  "a shorter horizon), to check that the command runs end to end. These are not the paper's "
                  "protocol's numbers; `roa-gym reproduce` (no `--quick`) makes those.", ""]
    lines += [f"Paper: {PAPER_REF}, \"Revisiting PGD Attacks for Stability Analysis of Large-Scale Nonlinear Systems "
              "and Perception-Based Control\". Every number in the \"ours\" column was made by the run(s) below; the "
              "paper's column quotes its text (where the paper gives a figure only, it says so).", ""]
    for r in runs:
        exps = ", ".join(r.get("experiments", []))
        state = "" if r.get("finished", True) else " (unfinished: the rows written so far)"
        commit = r.get("commit") or "?"
        dirty = f" (uncommitted changes in {', '.join(r['uncommitted'])})" if r.get("uncommitted") else ""
        v = r.get("versions", {})
        vers = ", ".join(f"{k} {v[k]}" for k in ("torch", "gymnasium", "mujoco", "stable_baselines3") if k in v)
        wall = f"; {r['wall_s'] / 60:.1f} min in all" if r.get("wall_s") is not None else ""
        lines.append(f"- Run {r['created_at']}{state}: `{r['command']}` ({exps}); {r['machine']}, {r['cpus']} CPUs, "
                     f"Python {r['python']}, torch threads {r.get('torch_threads', '?')}, load average "
                     f"{r.get('load_avg_start')} at the start" + (f", {r['load_avg_end']} at the end"
                                                                  if r.get("load_avg_end") is not None else "")
                     + f"{wall}; roa_gym at commit {commit}{dirty}; {vers}; seed {r.get('seed', 0)}, "
                       f"{r.get('n_envs')} env copies, {r.get('workers')} worker(s).")
    lines += ["", "Regenerate: `roa-gym reproduce" + (" --quick" if mode == "quick" else "") + "` (all experiments; "
              "`--only NAME ...` for some; `make reproduce` runs the full one). Budgets per experiment: "
              "`roa_gym.reproduce.BUDGETS`.", ""]
    rows = table_rows(payload)
    lines += ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r[c]) for c in COLUMNS) + " |")
    lines += ["", "Radius: the largest r with no failing x0 found in {x : ||C (x - x_e)||_p <= r}: an estimate, not a "
                  "certificate. Rollouts: the estimates' T-step rollouts (sampling checks included; invariant-set "
                  "searches apart), plus the grid truths'. Wall: this experiment's wall time (CPU: this process's). "
                  "Flags: the estimates' flags (docs/guide.md) and where this run departs from the paper.", ""]
    for name, r in payload["rows"].items():
        lines += [f"## {name}: {r['title']}", "",
                  f"Ran {r['ran_at']} ({r['mode']} budget: `{json.dumps(r['budget'], default=str)}`), "
                  f"{r['wall_s']:.1f} s wall.", ""]
        lines += list(r.get("details", []))
        for f in r.get("figures", []):
            lines += ["", f"![{name}]({f})"]
        lines.append("")
    return "\n".join(lines) + "\n"


__all__ = ["table_rows", "to_markdown"]
