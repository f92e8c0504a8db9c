"""The run: which experiments, where the output goes, what every experiment gets (:class:`Context`), and the loop
that runs them and writes the report after each."""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roa_gym.reproduce.budgets import BUDGETS
from roa_gym.reproduce.cartpole import exp_cartpole_balance, exp_cartpole_double
from roa_gym.reproduce.common import ReproduceError, _checkout, _cpu_time
from roa_gym.reproduce.convergence import exp_convergence
from roa_gym.reproduce.cubic import exp_cubic, plot_cubic
from roa_gym.reproduce.cubic_10000 import exp_cubic_10000
from roa_gym.reproduce.meta import machine_meta
from roa_gym.reproduce.paper import EXPERIMENTS, TITLES
from roa_gym.reproduce.pendulum_pixels import exp_pendulum_pixels
from roa_gym.reproduce.report import _kept, _read_paper, _write
from roa_gym.reproduce.yin_l2 import exp_yin_l2
from roa_gym.reproduce.yin_scaled import exp_yin_scaled


@dataclass
class Context:
    """What every experiment gets: the mode, the output folders, the rollout engine's settings, a log."""

    mode: str
    root: Path
    seed: int = 0
    n_envs: int = 16
    workers: int = 1
    pixel_grid: int | None = None
    log: Callable[[str], None] = lambda m: None
    cache: dict = field(default_factory=dict)

    @property
    def quick(self) -> bool:
        return self.mode == "quick"

    @property
    def figures(self) -> Path:
        return self.root / "figures" / "paper"

    @property
    def results(self) -> Path:
        return self.root / "results"

    def budget(self, name: str) -> dict[str, Any]:
        return BUDGETS[name][self.mode]

    def partial(self, name: str) -> Path:
        """Where an experiment keeps the cases it has finished, so a killed run resumes (``partial/``);
        removed once its row is written. It is tracked, not ignored: commit it as cases land and a later session or
        machine resumes from a fresh checkout."""
        return self.root / "partial" / f"{name}-{self.mode}.jsonl"

    def figure(self, name: str) -> Path:
        self.figures.mkdir(parents=True, exist_ok=True)
        return self.figures / name

    def rel(self, path: Path) -> str:
        """A figure's path as the markdown in ``results/`` links it."""
        return os.path.relpath(path, self.results)


RUNNERS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "yin-l2": exp_yin_l2, "yin-scaled": exp_yin_scaled, "pendulum-pixels": exp_pendulum_pixels,
    "cartpole-balance": exp_cartpole_balance, "cartpole-double": exp_cartpole_double, "cubic": exp_cubic,
    "cubic-10000": exp_cubic_10000, "convergence": exp_convergence}


def default_root(quick: bool) -> Path:
    """Where the results go without ``out``: the checkout's ``evaluations/`` (full), ``roa-gym-out/reproduce-quick``
    (quick, so a smoke run never lands beside the real table) or ``roa-gym-out/reproduce`` (no checkout).

    Args:
        quick: the quick budget's folder.

    Returns:
        The output folder.
    """
    root = _checkout()
    if quick:
        return Path("roa-gym-out") / "reproduce-quick"
    return root / "evaluations" if root is not None else Path("roa-gym-out") / "reproduce"


def select(only: Sequence[str] | None = None, skip: Sequence[str] | None = None) -> list[str]:
    """The experiments to run, in :data:`EXPERIMENTS` order.

    Args:
        only: run just these (default: all).
        skip: leave these out.

    Returns:
        The names, in table order.

    Raises:
        ReproduceError: an unknown name, or nothing left to run.
    """
    for what, names in (("--only", only), ("--skip", skip)):
        bad = [n for n in names or () if n not in EXPERIMENTS]
        if bad:
            raise ReproduceError(f"expected {what} names among {', '.join(EXPERIMENTS)}, actual value: "
                                 f"{', '.join(map(repr, bad))}; see roa-gym reproduce --help")
    chosen = [n for n in EXPERIMENTS if (not only or n in only) and n not in (skip or ())]
    if not chosen:
        raise ReproduceError("expected at least one experiment to run, actual value: none left after --only/--skip; "
                             "drop a --skip name")
    return chosen


def _command(quick: bool, names: Sequence[str], only: Any, skip: Any, out: Any) -> str:
    """The command line a run without ``command`` records (rebuilt from the arguments)."""
    return "roa-gym reproduce" + (" --quick" if quick else "") + (
        f" --only {' '.join(names)}" if only else "") + (f" --skip {' '.join(skip)}" if skip else "") + (
        f" --out {out}" if out is not None else "")


def _run_one(ctx: Context, name: str, run_id: str, rows: dict[str, Any]) -> None:
    """Run one experiment into ``rows[name]`` (and redraw the cubic figure after a cubic row)."""
    ctx.log(f"roa-gym reproduce: {name} ({ctx.mode}) ...")
    w0, c0 = time.perf_counter(), _cpu_time()
    row = RUNNERS[name](ctx)
    row.update({"name": name, "title": TITLES[name], "mode": ctx.mode, "run": run_id,
                "ran_at": time.strftime("%Y-%m-%d %H:%M:%S"), "wall_s": time.perf_counter() - w0,
                "cpu_s": _cpu_time() - c0, "budget": BUDGETS[name][ctx.mode],
                "figures": [ctx.rel(Path(p)) for p in row.get("figures", [])]})
    ctx.log(f"roa-gym reproduce: {name} done in {row['wall_s']:.1f} s")
    rows[name] = row
    if name in ("cubic", "cubic-10000"):
        fig = plot_cubic(rows, ctx.figure("fig5-cubic.png"), quick=ctx.quick)
        for k in ("cubic", "cubic-10000"):
            if k in rows and ctx.rel(fig) not in rows[k]["figures"]:
                rows[k]["figures"] = list(rows[k]["figures"]) + [ctx.rel(fig)]


def run_reproduction(*, quick: bool = False, only: Sequence[str] | None = None, skip: Sequence[str] | None = None,
                     out: str | os.PathLike | None = None, seed: int = 0, n_envs: int = 16, workers: int = 1,
                     pixel_grid: int | None = None, command: str | None = None,
                     log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the experiments and write ``results/paper.{md,json}`` and ``figures/paper/*.png`` under ``out``.

    Args:
        quick: small budgets (a smoke run; see :data:`BUDGETS`).
        only, skip: experiment names (:data:`EXPERIMENTS`).
        out: the output folder (default :func:`default_root`).
        seed: seeds every estimate (cubic: the first M's seed).
        n_envs, workers: env copies in lockstep and rollout worker processes for the black-box loops (workers:
            pixel tasks only).
        pixel_grid: grid points per axis of the pixel slices (default per budget).
        command: the command line recorded in the report (default: rebuilt from the arguments).
        log: progress lines (default: none).

    Returns:
        The report's JSON payload (``meta``, ``rows`` by experiment name).
    """
    names = select(only, skip)
    mode = "quick" if quick else "full"
    root = Path(out) if out is not None else default_root(quick)
    ctx = Context(mode=mode, root=root, seed=int(seed), n_envs=int(n_envs), workers=int(workers),
                  pixel_grid=pixel_grid, log=log or (lambda m: None))
    ctx.results.mkdir(parents=True, exist_ok=True)
    json_path = ctx.results / "paper.json"
    old_rows: dict[str, Any] = {}
    runs: list[dict[str, Any]] = []
    old = _read_paper(json_path)
    if old.get("mode") == mode:
        old_rows, runs = _kept(old, names)
    elif old:
        ctx.log(f"roa-gym reproduce: {json_path} holds a {old.get('mode')} run; this {mode} run replaces it")
    meta = machine_meta()
    # created_at is to the second, and two runs may start within one (the rows name their run by this id)
    run_id = f"{meta['created_at']} {uuid.uuid4().hex[:8]}"
    command = command if command is not None else _command(quick, names, only, skip, out)
    meta.update({"id": run_id, "command": command, "mode": mode, "experiments": names, "seed": ctx.seed,
                 "n_envs": ctx.n_envs, "workers": ctx.workers})
    rows = dict(old_rows)
    t_all = time.perf_counter()
    for name in names:
        _run_one(ctx, name, run_id, rows)
        _write(ctx, meta, runs, rows, partial=True)
        ctx.partial(name).unlink(missing_ok=True)  # the written row holds the cases now: a later run starts afresh
    meta["wall_s"] = time.perf_counter() - t_all
    meta["load_avg_end"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    return _write(ctx, meta, runs, rows, partial=False)


__all__ = ["Context", "RUNNERS", "default_root", "run_reproduction", "select"]
