"""The ``roa-gym`` command.

Subcommands::

    roa-gym evaluate [--agent PATH] [--task TASK] [--norm 2 inf] [--scale spec] [--horizon T] [--delta D]
                     [--grad autodiff|fd-forward|fd-central] [--restarts K] [--seed S] [--out FILE.json]
                     [--leaderboard FILE.csv] [--protocol SUITE.toml] [--group NAME] [--skip-env-check]
    roa-gym leaderboard run SUITE.toml | show [--sort radius] [--markdown] | plot | html OUT_DIR
    roa-gym plot TASK --agent PATH      ROA slice: grid truth, estimated ball, counterexample, trajectories
    roa-gym plot convergence            loss vs attack iteration, boundary vs pgd update, several T
    roa-gym plot counterexample --scorecard FILE.json [--video]   the failing rollout beside one from inside
    roa-gym envs                        the task files
    roa-gym check-env TASK              reset-to-state round trips, determinism, stale observations
    roa-gym train RECIPE                train an agent bundle from a recipe
    roa-gym reproduce [--quick] [--only NAME ...] [--out DIR]   the paper's experiments: results/paper.md + figures

``roa-gym evaluate`` with no options evaluates the shipped default agent on its task (the
embedded main job). Before the first evaluation of a task file it runs the quick env checks
(:func:`roa_gym.check_env.ensure_checked`, cached). Bad input gets a one-line error on stderr and exit
status 2; nothing is written then (an existing leaderboard CSV stays byte for byte as it was).

Pass ``--debug`` (or set ``ROA_GYM_DEBUG=1``) to get the traceback instead of the one-line error. SIGTERM and
SIGHUP stop a run as Ctrl-C does (exit status 128 + the signal's number, the claimed ``--out`` released).

Global options (before or after the subcommand): ``--quiet`` (no progress bars or info lines),
``--threads N`` (torch threads; 1 by default, measured faster for small nets on 2 cores; capped at the
cores, with a warning), ``--debug``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from roa_gym import plots, reproduce, video
from roa_gym.bundles import is_bundle, load_bundle
from roa_gym.check_env import check_task, ensure_checked
from roa_gym.config import CHOICES, FIELDS, HELP, INT_AT_LEAST, PRESETS, AttackConfig, EvalSettings
from roa_gym.errors import Error, LeaderboardError
from roa_gym.evaluate import build_loop, identify_agent, load_agent, plan_evaluation
from roa_gym.leaderboard import Leaderboard, rows_from_scorecard
from roa_gym.leaderboard_site import write_site
from roa_gym.paths import file_part, shipped_dir, write_text_atomic
from roa_gym.report import markdown_table, render_table
from roa_gym.reproduce import EXPERIMENTS
from roa_gym.scaling import search_scaling
from roa_gym.scorecard import Claim, Scorecard, check_out_path, claim_path, claim_state, rescue, save_new
from roa_gym.search import estimate_roa
from roa_gym.specs import norm_label
from roa_gym.suite_file import cell_seeds, load_suite, protocol_cells
from roa_gym.suites import run_suite
from roa_gym.systems.pendulum import yin_nn_controller  # noqa: F401  (the name older sources give: roa_gym.cli:...)
from roa_gym.tasks import BARE_FAMILIES, bare_env_ids, list_tasks, load_task
from roa_gym.threads import cap_threads
from roa_gym.train import train

#: The embedded default main job: a shipped agent on its shipped task.
DEFAULT_TASK = "pendulum-yin-state"
#: Agent bundles tried in order for the default job (in the working folder, then among the shipped
#: agents: the checkout's ``agents/`` or the installed package's copy); when none exists, the Yin et al.
#: (2021) NN controller whose weights ship inside the package is used.
DEFAULT_AGENTS = ("agents/yin-nn-controller",)
DEFAULT_CALLABLE = "roa_gym.systems.pendulum:yin_nn_controller"
#: Norms of the default main job (``roa-gym evaluate`` with no options).
DEFAULT_NORMS = ("2", "inf")
DEFAULT_OUT_DIR = Path("roa-gym-out")
#: A user's own leaderboard (``show`` and ``plot`` read it by default); the project's shipped tables are
#: ``evaluations/*.csv``, written only by their suites.
DEFAULT_LEADERBOARD = DEFAULT_OUT_DIR / "leaderboard.csv"
SHIPPED_LEADERBOARD = Path("evaluations/leaderboard.csv")


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``roa-gym evaluate: error: ...``) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        message = " ".join(message.split())
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)


# ---- argument types -------------------------------------------------------------------------
def _int_at_least(lo: int, what: str):
    def conv(s: str) -> int:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} >= {lo} (an integer), actual value: {s!r}") from None
        if not math.isfinite(v) or v != int(v) or v < lo:
            raise argparse.ArgumentTypeError(f"expected {what} >= {lo} (an integer), actual value: {s!r}")
        return int(v)

    return conv


def _positive_float(what: str):
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} > 0, actual value: {s!r}") from None
        if math.isinf(v) and v > 0:
            raise argparse.ArgumentTypeError(f"expected {what} to be a finite number > 0, actual value: {s!r} "
                                             f"(infinite)")
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"expected {what} > 0, actual value: {s!r}")
        return v

    return conv


def _norm(s: str) -> str:

    try:
        return norm_label(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a norm in {{1, 2, inf}}, actual value: {s!r}") from None


# ---- parser ---------------------------------------------------------------------------------
def _common(suppress: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    d = argparse.SUPPRESS
    p.add_argument("--quiet", "-q", action="store_true", default=d if suppress else False,
                   help="no progress bars or info lines")
    p.add_argument("--threads", type=_int_at_least(1, "--threads"), default=d if suppress else 1,
                   help="torch threads (default 1: faster for small nets on 2 cores; at most the cores)")
    p.add_argument("--debug", action="store_true", default=d if suppress else False,
                   help="show the traceback of an error instead of its one line (as ROA_GYM_DEBUG=1)")
    return p


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``roa-gym``."""
    common = _common(suppress=True)
    ap = _Parser(prog="roa-gym", parents=[_common(suppress=False)],
                 description="Region-of-attraction radii of trained RL policies, by PGD attacks over initial states.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    _add_evaluate(sub, common)
    _add_leaderboard(sub, common)
    _add_plot(sub, common)
    _add_others(sub, common)
    return ap


def _add_evaluate(sub: Any, common: argparse.ArgumentParser) -> None:
    ev = sub.add_parser("evaluate", parents=[common], help="evaluate one agent on one task, print + save its scorecard",
                        description="Evaluate one agent on one task: return, ROA radius per norm, provenance. With "
                                    "no options: the shipped default agent on its task.")
    ev.add_argument("--agent", help="agent bundle, SB3 zip, rl-zoo run folder, TorchScript file, ONNX file, "
                                    "hf://ORG/REPO[/FILE] (Hugging Face Hub), module:callable, or "
                                    "'none' (autonomous). Default: the shipped Yin NN controller")
    ev.add_argument("--task", help=f"envs/NAME.toml, a task NAME (see `roa-gym envs`) or an env id "
                                   f"(default {DEFAULT_TASK}, or the agent bundle's task)")
    _add_estimator_args(ev)
    ev.add_argument("--out", help="scorecard JSON path (default roa-gym-out/scorecards/<agent>__<task>__<time>.json)")
    ev.add_argument("--overwrite", action="store_true", help="allow --out to replace an existing file")
    ev.add_argument("--leaderboard", help="also upsert the rows into this leaderboard CSV")
    ev.add_argument("--json", action="store_true", help="print the scorecard as JSON instead of markdown")
    ev.add_argument("--profile", action="store_true",
                    help="also print where each estimate's time went: rollouts, batched passes, batch sizes, seconds "
                         "in the closed loop (policy, env and rendering), levels, radii per pass, signals")
    ev.add_argument("--name", help="the agent's name on the scorecard and leaderboard (default: the bundle's "
                                   "model-card name, else the checkpoint's file or folder name)")
    ev.add_argument("--protocol", metavar="SUITE",
                    help="take the settings of a suite's cells (its [protocol] and each [[settings]] entry, seeds "
                         "included), e.g. evaluations/suites/zoo-pendulum.toml, so the rows match the suite's rows on "
                         "the leaderboard; one evaluation per cell and seed; flags given explicitly override it")
    ev.add_argument("--group", help="the agent family this training seed belongs to: the leaderboard gives the "
                                    "group's interval over its seeds beside each row")
    ev.add_argument("--skip-env-check", action="store_true",
                    help="do not run the quick env checks (roa-gym check-env) on a task not checked before; the "
                         "scorecard then says the env's reset-to-state was not verified")
    ev.add_argument("--search-scale", type=_int_at_least(2, "--search-scale"), metavar="N",
                    help="also estimate under the diagonal C of largest ball volume, found by CMA-ES over N candidate "
                         "estimates (roa_gym.scaling.search_scaling; the first norm)")


def _add_leaderboard(sub: Any, common: argparse.ArgumentParser) -> None:
    lb = sub.add_parser("leaderboard", parents=[common], help="run a suite, show, plot or publish (html) the "
                                                               "leaderboard")
    lbs = lb.add_subparsers(dest="lb_command", metavar="ACTION", parser_class=_Parser)
    lbs.required = True
    run = lbs.add_parser("run", parents=[common], help="evaluate a suite (agents x tasks x settings); resumes")
    run.add_argument("suite", help="suite TOML, e.g. evaluations/suites/zoo-pendulum.toml")
    run.add_argument("--leaderboard", help="CSV (default: the suite's [suite] leaderboard)")
    run.add_argument("--scorecards", help="folder for the scorecards (default: the suite's)")
    run.add_argument("--figures", help="folder for the figures (default: the suite's; 'none' to skip)")
    run.add_argument("--limit", type=_int_at_least(0, "--limit"), help="evaluate at most this many new jobs")
    run.add_argument("--dry-run", action="store_true", help="list the jobs and whether each is done; run nothing")
    run.add_argument("--rerun", action="store_true",
                     help="evaluate every job again (its rows are replaced), e.g. after an estimator change")
    run.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                     help="run the jobs as Ray tasks: no ADDRESS joins $RAY_ADDRESS if set, else starts a local Ray; "
                          "'auto' or host:port joins a cluster (pip install 'roa-gym[ray]')")
    show = lbs.add_parser("show", parents=[common], help="print the leaderboard, ranked")
    show.add_argument("--leaderboard", default=None, help=f"CSV (default {DEFAULT_LEADERBOARD})")
    show.add_argument("--sort", default="radius", help="column to rank by (default radius)")
    show.add_argument("--task", help="only this task")
    show.add_argument("--markdown", action="store_true", help="markdown table with a protocol header (a results page)")
    plot = lbs.add_parser("plot", parents=[common], help="seaborn figures of the leaderboard")
    plot.add_argument("--leaderboard", default=None, help=f"CSV (default {DEFAULT_LEADERBOARD})")
    plot.add_argument("--out", default=None, help="folder (default: figures/ beside the CSV, e.g. roa-gym-out/figures)")
    site = lbs.add_parser("html", parents=[common], help="a static website of the leaderboard (sortable, filterable "
                                                         "tables, the figures, a page per row); works from file://")
    site.add_argument("out_dir", metavar="OUT_DIR", help="the site's folder (index.html, rows/, figures/, scorecards/)")
    site.add_argument("--leaderboard", default=None, help=f"CSV (default {DEFAULT_LEADERBOARD})")
    site.add_argument("--no-figures", action="store_true", help="do not draw the leaderboard figures (faster)")


def _add_plot(sub: Any, common: argparse.ArgumentParser) -> None:
    pl = sub.add_parser("plot", parents=[common], help="ROA slice of an agent on a task, `plot convergence`, or "
                                                       "`plot counterexample`",
                        description="`roa-gym plot TASK --agent PATH`: the ROA slice figure. `roa-gym plot "
                                    "convergence`: loss vs attack iteration for the boundary and pgd updates. "
                                    "`roa-gym plot counterexample --scorecard FILE.json` (or --task TASK --agent "
                                    "PATH: estimate now): the counterexample's rollout beside one from inside the "
                                    "ball, as the agent sees it (pixel tasks) or from the task's camera; a PNG of "
                                    "frames, or with --video a GIF / MP4.")
    pl.add_argument("target", help="a task (envs/NAME.toml, NAME, env id), or the word 'convergence' or "
                                   "'counterexample'")
    pl.add_argument("--agent", help="the agent (default: the task's default: Yin NN controller / autonomous)")
    pl.add_argument("--system", default="yin", choices=("yin", "cubic"), help="convergence: which system")
    pl.add_argument("--horizons", type=_int_at_least(1, "--horizons"), nargs="+", help="convergence: the Ts")
    pl.add_argument("--radius", type=_positive_float("--radius"), help="convergence: the attack radius")
    pl.add_argument("--resolution", type=_int_at_least(5, "--resolution"), default=81, help="grid points per axis")
    pl.add_argument("--no-estimate", action="store_true", help="slice: draw the grid truth only")
    pl.add_argument("--out", help="PNG path (default roa-gym-out/figures/...); counterexample --video: .gif or .mp4")
    _add_estimator_args(pl, norms=False)
    pl.add_argument("--norm", type=_norm, default=None, help="norm of the estimated ball (default: task's)")
    cx = pl.add_argument_group("counterexample")
    cx.add_argument("--scorecard", help="counterexample: a scorecard JSON (its agent, task and estimate)")
    cx.add_argument("--task", help="counterexample without --scorecard: the task to estimate on now")
    cx.add_argument("--estimate", type=_int_at_least(0, "--estimate"), default=0,
                    help="counterexample: which of the scorecard's estimates (default 0, the first)")
    cx.add_argument("--video", action="store_true", help="counterexample: write a GIF or MP4 (by --out's extension; "
                                                         "default GIF) instead of a PNG of frames")
    cx.add_argument("--inside", type=float, default=0.9,
                    help="counterexample: the inside start, as a fraction of r_lo along x0*'s ray (default 0.9)")
    cx.add_argument("--size", type=_int_at_least(84, "--size"), default=160,
                    help="counterexample: panel height in pixels, 84 to 240 (default 160)")
    cx.add_argument("--frame-every", type=_int_at_least(1, "--frame-every"), default=None,
                    help="counterexample: show every k-th agent step (default: at most 150 frames)")
    cx.add_argument("--fps", type=_positive_float("--fps"), default=25.0, help="counterexample: frames per second")


def _add_others(sub: Any, common: argparse.ArgumentParser) -> None:
    sub.add_parser("envs", parents=[common], help="list the tasks (name, env id, obs, n, T, delta) and the gymnasium "
                                                  "ids that work without a task file")
    ce = sub.add_parser("check-env", parents=[common], help="verify reset-to-state round trips of a task")
    ce.add_argument("task")
    tr = sub.add_parser("train", parents=[common], help="train an agent bundle from a recipe")
    tr.add_argument("recipe", help="agents/recipes/NAME.toml or NAME")
    tr.add_argument("--timesteps", type=_int_at_least(1, "--timesteps"), help="override the recipe's budget")
    tr.add_argument("--out", help="bundle folder (default: the recipe's)")
    tr.add_argument("--seed", type=_int_at_least(0, "--seed"))
    tr.add_argument("--resume", action="store_true",
                    help="go on from the latest checkpoint ([train] checkpoint_freq) in the bundle's logs/checkpoints")
    tr.add_argument("--fresh-buffer", action="store_true",
                    help="with --resume: start an empty replay buffer instead of the checkpoint's (e.g. after "
                         "changing the training reward)")

    rp = sub.add_parser("reproduce", parents=[common], help="the experiments of Havens et al. (2022): one table "
                                                            "(results/paper.md, .json) and the figures",
                        description="Run the paper's experiments with roa_gym (each one row of results/paper.md: the "
                                    "paper's number or claim, ours, the settings, rollouts, wall time, flags) and draw "
                                    "its figures under figures/paper/. Experiments: " + ", ".join(EXPERIMENTS) + ". "
                                    "Without --out the full run writes into the checkout's evaluations/ and --quick "
                                    "into roa-gym-out/reproduce-quick/. Rows of an earlier run at the same budget that "
                                    "this run does not redo are kept.")
    rp.add_argument("--quick", action="store_true", help="small budgets (a few minutes on 2 cores): a smoke run, not "
                                                         "the paper's numbers")
    rp.add_argument("--only", nargs="+", metavar="NAME", help="run only these experiments")
    rp.add_argument("--skip", nargs="+", metavar="NAME", help="run all but these (e.g. cubic-10000, ~30 min)")
    rp.add_argument("--out", help="output folder (results/ and figures/paper/ inside it)")
    rp.add_argument("--seed", type=_int_at_least(0, "--seed"), default=0, help="seed of every estimate (default 0)")
    rp.add_argument("--n-envs", type=_int_at_least(1, "--n-envs"), default=16,
                    help="env copies in lockstep for the black-box loops (default 16)")
    rp.add_argument("--workers", type=_int_at_least(1, "--workers"), default=1,
                    help="rollout worker processes for the pixel tasks (default 1)")
    rp.add_argument("--pixel-grid", type=_int_at_least(3, "--pixel-grid"), default=None,
                    help="grid points per axis of the pixel slices' truth (default: the budget's)")
    rp.add_argument("--list", action="store_true", help="list the experiments with their budgets; run nothing")


#: The evaluation's defaults, as the help states them.
_EVAL = EvalSettings()
#: Flag labels where the error names more than the flag.
_FLAG_LABELS = {"horizon": "--horizon T"}
_METAVARS = {"tail_from": "T0", "settle_steps": "K", "safe_box": "H1,H2,...", "ksection": "K|auto"}


def _bool_text(what: str):
    def conv(s: str) -> bool:
        v = s.strip().lower()
        if v in ("true", "yes", "on", "1"):
            return True
        if v in ("false", "no", "off", "0"):
            return False
        raise argparse.ArgumentTypeError(f"expected {what} true or false, actual value: {s!r}")

    return conv


def _invariant_text(s: str) -> Any:
    return "auto" if s.strip().lower() == "auto" else _bool_text("--invariant (auto, true or false)")(s)


def _field_type(name: str, annotation: str) -> dict[str, Any]:
    """argparse keywords of one AttackConfig field's flag, from its type (the one list of settings: the fields)."""
    flag = "--" + name.replace("_", "-")
    what = _FLAG_LABELS.get(name, flag)
    if name in CHOICES:
        return {"choices": CHOICES[name]}
    if annotation.startswith("int"):
        return {"type": _int_at_least(INT_AT_LEAST[name], what)}
    if annotation.startswith("float"):
        return {"type": _positive_float(what)}
    if annotation.startswith("bool"):
        return {"type": _bool_text(what), "metavar": "true|false"}
    return {"type": {"ksection": _ksection, "invariant": _invariant_text}.get(name, str)}


def _add_estimator_args(p: argparse.ArgumentParser, *, norms: bool = True) -> None:
    """Every estimator setting as a flag (one per :class:`~roa_gym.config.AttackConfig` field; the norm and the seed
    are the evaluation's), and the evaluation's own settings (:class:`~roa_gym.config.EvalSettings`)."""
    if norms:
        p.add_argument("--norm", type=_norm, nargs="+", default=None, help="norms: 1, 2, inf (default: task's)")
        p.add_argument("--scale", nargs="+", default=None,
                       help="scalings C: 'spec' (the spec's diag), 'identity', or a diagonal 'a,b,...'")
        p.add_argument("--episodes", type=_int_at_least(0, "--episodes"), default=None,
                       help=f"return episodes (default {_EVAL.episodes})")
    for f in dataclasses.fields(AttackConfig):
        if f.name in ("p", "seed"):
            continue
        flags = ["--" + f.name.replace("_", "-")] + (["-T"] if f.name == "horizon" else [])
        kw = {"default": None, "help": HELP[f.name], "dest": f.name, **_field_type(f.name, str(f.type))}
        if f.name in _METAVARS:
            kw["metavar"] = _METAVARS[f.name]
        p.add_argument(*flags, **kw)
    p.add_argument("--seed", type=_int_at_least(0, "--seed"), default=None, help=f"seed (default {_EVAL.seed})")
    p.add_argument("--n-envs", type=_int_at_least(1, "--n-envs"), default=None,
                   help=f"env copies in lockstep (default {_EVAL.n_envs})")
    p.add_argument("--workers", type=_int_at_least(1, "--workers"), default=None,
                   help=f"rollout workers (default {_EVAL.workers}: in this process)")
    p.add_argument("--backend", choices=("process", "ray"), default=None,
                   help="where the --workers run: 'process' (default: processes on this machine) or 'ray' (Ray actors "
                        "on the cluster of $RAY_ADDRESS or `ray start`, else a local Ray; pip install 'roa-gym[ray]')")


# ---- helpers --------------------------------------------------------------------------------
def _info(args: argparse.Namespace, msg: str) -> None:
    if not args.quiet:
        print(msg, file=sys.stderr)


def default_agent() -> str:
    """The shipped default agent: a Yin NN controller bundle if shipped, else the in-package callable."""

    for rel in DEFAULT_AGENTS:
        for folder in (Path.cwd() / rel, shipped_dir("agents") / Path(rel).relative_to("agents")):
            if (folder / "agent.toml").is_file():
                return _display_path(folder)
    return DEFAULT_CALLABLE


def _task_default_agent(task: Any) -> str | None:
    """The agent a task runs with when no --agent is given: the shipped Yin controller on the Yin pendulum's state
    task, none on an autonomous system (the cubic); any other task refuses, rather than guess an agent whose
    spaces do not fit it."""
    if task.env_id == "roa_gym/YinPendulum-v0" and task.obs == "state":
        return default_agent()
    if task.env_id == "roa_gym/Cubic-v0":
        return None
    raise CLIError(f"expected --agent PATH for task {task.name!r} (only {DEFAULT_TASK} has a default agent, and "
                   f"cubic runs with none), actual value: none given; give --agent (an SB3 zip, a bundle, an rl-zoo "
                   f"run folder, ...), or --agent none for a system with no policy")


def _display_path(p: Path) -> str:
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.resolve().as_posix()


def _load_task(name: str):

    return load_task(name)


def _agent_task(agent: str | None) -> str | None:
    """The task an agent bundle names in its agent.toml, if any."""
    if not agent or ":" in agent and not os.path.exists(agent):
        return None
    try:

        if is_bundle(agent):
            return load_bundle(agent, verify=False).task
    except Exception:  # noqa: BLE001  (the loader reports problems with the agent itself later)
        return None
    return None


def _check_agent_exists(agent: str | None) -> None:
    if agent is None or agent.startswith("hf://"):  # a Hugging Face Hub address: the loader fetches it
        return
    looks_like_path = ("/" in agent or os.sep in agent or agent.endswith((".zip", ".pt", ".ts", ".toml", ".onnx"))
                       or not re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$", agent))
    if looks_like_path and not os.path.exists(agent):
        raise CLIError(f"expected --agent to be an existing bundle folder, SB3 zip, rl-zoo run folder, TorchScript "
                       f"file or module:callable, actual value: {agent!r} (no such file or folder)")


def _check_leaderboard(path: str | os.PathLike | None) -> None:
    if path is None:
        return

    lb = Leaderboard(path)
    lb.validate()
    lb.check_writable()


def _ksection(v: str) -> Any:
    if v == "auto":
        return v
    try:
        k = int(v)
    except ValueError:
        k = 0
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 or 'auto', actual value: {v!r}")
    return k


def _profile_lines(card: Any) -> list[str]:
    """Where each estimate's time went (``--profile``): one line per estimate."""
    out = []
    for e in card.estimates:
        pr = e.profile
        parts = [f"l{e.norm_label}: {pr.get('rollouts', e.n_rollouts)} rollouts in {pr.get('passes', '?')} batched "
                 f"passes ({pr.get('gradient_passes', 0)} with a backward pass), {pr.get('levels', '?')} levels, "
                 f"radii per pass {pr.get('radii_per_pass', {})}, budget {pr.get('budget', '?')}",
                 f"{e.wall_s:.2f} s wall, {pr.get('simulate_s', 0.0):.2f} s in the closed loop"
                 + (f" ({pr['policy_s']:.2f} s policy, {pr['env_s']:.2f} s env and rendering"
                    + (f", of which {pr['render_s']:.2f} s rendering" if "render_s" in pr else "") + ")"
                    if "policy_s" in pr and "env_s" in pr else ""),
                 "batch sizes " + ", ".join(f"{k} x{v}" for k, v in pr.get("batch_sizes", {}).items())]
        if e.signals:
            parts.append("full budget after " + ", ".join(f"{n} (r = {r:.4g})" for n, r in e.signals))
        out.append("profile " + "; ".join(parts))
    return out


def _estimator_kwargs(a: argparse.Namespace) -> dict[str, Any]:
    """The settings given on the command line (None: not given): every AttackConfig field but the norm, and the
    evaluation's seed, n_envs, workers and backend."""
    keys = [k for k in FIELDS if k != "p"] + ["n_envs", "workers", "backend"]
    return {k: getattr(a, k, None) for k in keys}


# ---- commands -------------------------------------------------------------------------------
def cmd_evaluate(a: argparse.Namespace) -> int:

    agent = a.agent
    norms = a.norm
    if agent is None and a.task is None:
        agent = default_agent()
        if norms is None and a.protocol is None:
            norms = list(DEFAULT_NORMS)  # the embedded default main job
    elif agent is None:
        agent = _task_default_agent(_load_task(a.task))
    elif agent.lower() in ("none", "autonomous"):
        agent = None
    _check_agent_exists(agent)
    task_name = a.task or _agent_task(agent) or DEFAULT_TASK
    if a.out is not None:
        out = Path(a.out)
        state = claim_state(out)
        if state == "held":
            raise CLIError(f"expected a new --out path, actual value: {a.out!r} exists, claimed by another evaluate "
                           f"run still in progress; wait for it or pass another --out")
        if state == "taken" and not a.overwrite and os.path.lexists(out):
            raise CLIError(f"expected a new --out path, actual value: {a.out!r} exists; pass --overwrite or another "
                           f"--out")
        if out.is_dir():
            raise CLIError(f"expected --out to be a file path, actual value: {a.out!r} is a folder")
        _check_out(out, "--out")
    else:
        _check_out(DEFAULT_OUT_DIR / "scorecards" / "scorecard.json", "default scorecard")
    _check_leaderboard(a.leaderboard)
    _warn_workers(a)
    task = _load_task(task_name)
    if task.origin:  # a bare gymnasium id: say where its defaults came from (the scorecard's spec says it too)
        print(f"roa-gym: note: {task.origin}", file=sys.stderr)
    cells = _protocol_cells(a, task)
    if a.search_scale and len(cells) > 1:
        raise CLIError(f"expected --search-scale with one evaluation, actual value: --protocol {a.protocol} gives "
                       f"{len(cells)} (cells x seeds); pass --seed and a protocol of one cell, or drop --search-scale")
    if a.out is not None and len(cells) > 1:
        raise CLIError(f"expected one evaluation for --out (one file), actual value: --protocol {a.protocol} gives "
                       f"{len(cells)} (cells x seeds); drop --out (the scorecards go to {DEFAULT_OUT_DIR}/scorecards)")
    t0 = time.perf_counter()
    plans = [plan_evaluation(agent, task, norms=norms, scales=a.scale, episodes=a.episodes, name=a.name, group=a.group,
                             protocol=cell, **_estimator_kwargs(a)) for cell in cells]
    if a.search_scale:
        plans = [_with_searched_scale(a, plans[0], agent, task, norms)]
    env_check = _env_check(a, task)
    problems: list[str] = []
    saved = []
    for k, plan in enumerate(plans, start=1):
        of = f" ({k} of {len(plans)}, --protocol {a.protocol})" if a.protocol else ""
        st = plan.settings
        _info(a, f"roa-gym: evaluating {plan.info.name} ({plan.info.algorithm}) on {task.name} [{task.env_id}]{of}: "
                 f"l{', l'.join(st['norms'])}, T={st['horizon']}, delta={st['delta']:g}, grad={plan.grad}, "
                 f"restarts={st['restarts']}, seed={plan.seed}, {plan.episodes} episodes")
        # a new --out is claimed before the first rollout, so a second run given the same path stops here
        try:
            claim = claim_path(a.out) if a.out is not None and claim_state(a.out) in ("free", "stale") else None
        except FileExistsError as e:
            raise CLIError(str(e)) from None
        try:
            card = dataclasses.replace(plan.run(progress=not a.quiet), env_check=env_check)
        except BaseException as e:
            if claim is not None:
                claim.release()
            line = (None if _debug(a) or not isinstance(e, Exception) else
                    _agent_code_error(e, a.agent or plan.info.name))
            if line:
                raise CLIError(line) from None
            raise
        out, failed = _save_card(a, card, task, claim)  # saved before it is shown: a closed stdout loses nothing
        problems += failed
        if out is not None:  # else its JSON went to stdout, or nowhere: the problem line says so
            problems += _show(card.to_json() if a.json else card.to_markdown(),
                              *([f"\nTask defaults: {task.origin}."] if task.origin and not a.json else []),
                              *(_profile_lines(card) if getattr(a, "profile", False) else []))
            saved.append(out)
            _info(a, f"saved scorecard: {out}")
        if a.leaderboard:

            try:
                keys = Leaderboard(a.leaderboard, on_wait=lambda m: print(f"roa-gym: {m}", file=sys.stderr,
                                                                          flush=True)).upsert(
                    rows_from_scorecard(card, out))
            except (LeaderboardError, OSError) as e:
                problems.append(f"the leaderboard {a.leaderboard!r} was not updated ({' '.join(str(e).split())}); "
                                f"fix it and rerun to add the rows")
            else:
                _info(a, f"leaderboard {a.leaderboard}: upserted {len(keys)} row(s) ({', '.join(keys)})")
    _info(a, f"done in {time.perf_counter() - t0:.1f} s")
    if problems:
        where = ("" if not saved else f"; the computed scorecard is saved at {saved[0]}" if len(saved) == 1 else
                 f"; the computed scorecards are saved at {', '.join(map(str, saved))}")
        raise CLIError(f"{'; '.join(problems)}{where}")
    return 0


def _protocol_cells(a: argparse.Namespace, task: Any) -> list[dict | None]:
    """``--protocol SUITE``: one protocol cell per (settings entry, seed) of the suite, the seed fixed in each (an
    explicit --seed gives one cell per entry); without --protocol: [None]."""
    if a.protocol is None:
        return [None]

    cells, tasks = protocol_cells(a.protocol, task.name)
    names = set()
    for t in tasks:
        try:
            names.add(load_task(t).name)
        except Exception:  # noqa: BLE001  (a suite task that does not load here: compared by name only)
            names.add(t)
    if tasks and task.name not in names:
        print(f"roa-gym: warning: task {task.name!r} is not among the tasks of {a.protocol} ({', '.join(sorted(names))}"
              f"); its settings are applied as given, but no row of that suite shares this task", file=sys.stderr)
    out: list[dict | None] = []
    for cell in cells:
        seeds = cell_seeds(cell)
        for seed in ([a.seed] if a.seed is not None else seeds):
            out.append({**cell, "seeds": [seed]})
    return out


def _env_check(a: argparse.Namespace, task: Any) -> str:
    """The quick env checks on a task not checked before (cached; :func:`roa_gym.check_env.ensure_checked`): the
    scorecard's ``env_check``, or a one-line error naming the fix."""
    if a.skip_env_check:
        print(f"roa-gym: warning: --skip-env-check: the reset-to-state of task {task.name!r} is not verified; the "
              f"scorecard says so", file=sys.stderr)
        return "skipped"

    res = ensure_checked(task, log=None if a.quiet else (lambda m: print(m, file=sys.stderr)))
    if not res.ok:
        raise CLIError(res.error_line())
    return "passed (cached)" if res.cached else "passed"


def _with_searched_scale(a: argparse.Namespace, plan: Any, agent: Any, task: Any, norms: Any) -> Any:
    """The plan with one more scaling: the diagonal C of largest ball volume (``--search-scale N``)."""

    loop = plan.loop()
    cfg = plan.job_config()
    try:
        res = search_scaling(loop, p=cfg.p, budget=a.search_scale, seed=plan.seed, config=cfg)
    finally:
        if loop is not plan.torch_loop and callable(getattr(loop, "close", None)):
            loop.close()
    _info(a, f"roa-gym: scaling search (l{cfg.norm_label}): {res.summary()}")
    scales = list(a.scale or ["spec"]) + [",".join(repr(v) for v in res.C_diag)]
    return plan_evaluation(agent, task, norms=norms, scales=scales, episodes=a.episodes, policy=plan.policy,
                           name=a.name, group=a.group, **_estimator_kwargs(a))


def _check_out(path: Path, what: str) -> None:

    try:
        check_out_path(path, what=what)
    except OSError as e:
        raise CLIError(str(e)) from None


def _save_card(a: argparse.Namespace, card: Any, task: Any, claim: Claim | None) -> tuple[Path | None, list[str]]:
    """Save the scorecard where asked (the claimed --out, else a new name under roa-gym-out/scorecards); if that
    fails now, in the temporary folder, and say so; if that fails too (a full disk, ``ulimit -f``), print its JSON
    on stdout. Nothing half-written is left behind."""
    try:
        if a.out is not None:
            out = Path(a.out)
            card.save(out, overwrite=a.overwrite or claim is not None)
            if claim is not None:
                claim.close()
            return out, []
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        return save_new(card, DEFAULT_OUT_DIR / "scorecards" / (
            f"{file_part(card.agent.name, 'agent')}__{file_part(task.name, 'agent')}__{stamp}.json")), []
    except OSError as e:
        if claim is not None:
            claim.release()
        problem = f"could not write the scorecard to {a.out or DEFAULT_OUT_DIR} ({_os_error_text(e)})"
    try:
        return rescue(card), [problem]
    except OSError as e:
        problem += f", nor to the temporary folder ({_os_error_text(e)})"
    if _show(card.to_json()):
        return None, [f"{problem}, nor on stdout: the result is lost"]
    return None, [f"{problem}; its JSON is printed on stdout instead"]


def _show(*lines: str) -> list[str]:
    """Print the lines on stdout; a stdout that cannot take them (a closed pipe, a full disk, ``ulimit -f``) is a
    problem line (the run's one error line says it), not a traceback."""
    try:
        for line in lines:
            print(line)
        sys.stdout.flush()
    except OSError as e:
        try:  # nothing more goes there, and the flush at exit does not fail again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return [f"could not print the scorecard on stdout ({_os_error_text(e)})"]
    return []


def _os_error_text(e: OSError) -> str:
    """An OSError as a short line: its own message, or the system's text for its errno (``File too large``)."""
    text = " ".join(str(e).split())
    if e.errno and e.strerror and not getattr(e, "filename", None) and text.startswith("[Errno"):
        return e.strerror
    return text


def _debug(a: argparse.Namespace) -> bool:
    return bool(os.environ.get("ROA_GYM_DEBUG") or getattr(a, "debug", False))


_PACKAGE_DIR = str(Path(__file__).resolve().parent)


def _agent_code_error(e: Exception, agent: str) -> str | None:
    """One line for an error raised by the agent's own code (a ``module:callable`` policy, a custom env), here or in
    a worker process: the agent, the error, where it was raised and the first argument it was given (the
    observation: the state the policy was asked about); None for an error raised inside roa_gym or a library
    (a bug there keeps its traceback)."""
    frames = []  # (file, line, function, first argument or None), innermost last
    tb = e.__traceback__
    while tb is not None:
        code = tb.tb_frame.f_code
        first = tb.tb_frame.f_locals.get(code.co_varnames[0]) if code.co_argcount else None
        frames.append((code.co_filename, tb.tb_lineno, code.co_name, first))
        tb = tb.tb_next
    remote = getattr(e.__cause__, "tb", "") if e.__cause__ is not None else ""  # a worker's traceback, as text
    frames += [(f, int(n), fn, None) for f, n, fn in re.findall(r'File "([^"]+)", line (\d+), in (\S+)', remote)]
    if not frames or not _is_user_file(frames[-1][0]):
        return None
    user = next(f for f in frames if _is_user_file(f[0]))
    arg = "" if user[3] is None else f", given {_short(user[3])}"
    return (f"the agent {agent!r} raised {type(e).__name__}: {' '.join(str(e).split()) or '(no message)'} in "
            f"{user[2]} ({user[0]}:{user[1]}){arg}; fix the agent's code (--debug shows the traceback)")


def _is_user_file(path: str) -> bool:
    return not (path.startswith(_PACKAGE_DIR) or path.startswith("<") or "site-packages" in path
                or path.startswith(os.path.dirname(os.__file__)))


def _short(v: Any) -> str:
    """A policy's input as a short text: an array's shape and first row."""
    try:
        import numpy as np

        arr = np.asarray(v, dtype=float)
        if arr.ndim >= 2:
            row = ", ".join(f"{x:.4g}" for x in arr[0].reshape(-1)[:8])
            return f"observations of shape {arr.shape} (the first: [{row}{', ...' if arr[0].size > 8 else ''}])"
        return f"the observation [{', '.join(f'{x:.4g}' for x in arr.reshape(-1)[:8])}]"
    except (TypeError, ValueError):
        text = repr(v)
        return text if len(text) <= 80 else text[:77] + "..."


def _warn_workers(a: argparse.Namespace) -> None:
    cores = os.cpu_count() or 1
    if (getattr(a, "workers", 1) or 1) > cores and getattr(a, "backend", None) != "ray":  # Ray: the cluster's CPUs
        print(f"roa-gym: warning: --workers {a.workers} is more than the {cores} CPU cores here; the workers will "
              f"share them (and each holds its own env copies and policy): use --workers {cores} or fewer",
              file=sys.stderr)


def cmd_leaderboard(a: argparse.Namespace) -> int:

    if a.lb_command == "run":

        suite = load_suite(a.suite)
        lb_path = a.leaderboard or suite.leaderboard
        _check_leaderboard(lb_path)
        _warn_workers(argparse.Namespace(workers=max(
            [w for j in suite.jobs if isinstance(w := j.settings.get("workers", 1), int)], default=1)))
        figures = a.figures if a.figures is not None else suite.figures
        if figures is not None and str(figures).lower() == "none":
            figures = None
        summary = run_suite(suite, leaderboard=lb_path, scorecards=a.scorecards or suite.scorecards, figures=figures,
                            limit=a.limit, dry_run=a.dry_run, rerun=a.rerun, progress=not a.quiet,
                            log=(lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr)),
                            ray=None if a.ray is None else (a.ray or os.environ.get("RAY_ADDRESS") or "local"))
        print(summary)
        return 0
    path = a.leaderboard or DEFAULT_LEADERBOARD
    lb = Leaderboard(path)
    lb.validate()  # a symlink loop, a FIFO, another schema: named before "does not exist"
    if not Path(path).exists():
        raise CLIError(f"expected an existing leaderboard CSV, actual value: {str(path)!r} does not exist; write "
                       f"rows with `roa-gym evaluate ... --leaderboard {DEFAULT_LEADERBOARD}` or `roa-gym leaderboard "
                       f"run SUITE.toml`, or pass --leaderboard (the shipped table: --leaderboard "
                       f"{SHIPPED_LEADERBOARD})")
    if a.lb_command == "html":
        print(write_site(path, a.out_dir, figures=not a.no_figures))
        return 0
    if a.lb_command == "show":

        print(render_table(lb, sort=a.sort, task=a.task, markdown=a.markdown))
        return 0
    outdir = Path(a.out) if a.out else Path(path).resolve().parent / "figures"
    for p in lb.plot(outdir):
        print(p)
    return 0


def _convergence_loop(a: argparse.Namespace) -> dict[str, Any]:
    """``plot convergence --task TASK [--agent PATH]``: the loop, gradient mode, C and radius to attack at."""

    task = _load_task(a.task)
    policy = load_agent(None if a.agent in (None, "none", "autonomous") else a.agent, task)
    loop, grad = build_loop(task, policy, a.grad, n_envs=a.n_envs or 16)
    spec = loop.spec
    kw: dict[str, Any] = {"loop": loop, "grad": grad, "C": spec.default_C(),
                          "system": f"{identify_agent(a.agent).name if a.agent else 'autonomous'} on {task.name}"}
    if not a.radius:
        cfg = AttackConfig.from_mapping(PRESETS["quick"]).merged(p=a.norm or 2, grad=grad, seed=a.seed or 0)
        est = estimate_roa(loop, cfg, C=spec.default_C())
        kw["r"] = 1.1 * est.radius if est.radius > 0 else 0.05
        _info(a, f"roa-gym: quick estimate radius {est.radius:.4g}; attacking at r = {kw['r']:.4g}")
    return kw


def cmd_plot(a: argparse.Namespace) -> int:

    if a.target == "convergence":
        kw: dict[str, Any] = {"system": a.system, "seed": a.seed or 0}
        if a.task is not None:  # any task and agent: its loop, at 1.1 x a quick estimate's radius unless --radius
            kw.update(_convergence_loop(a))
        label = kw["system"].replace("/", "-")
        out = Path(a.out) if a.out else DEFAULT_OUT_DIR / "figures" / f"convergence-{label}.png"
        _info(a, f"roa-gym: convergence of the boundary vs pgd update on {kw['system']} ...")
        given = {"horizons": a.horizons, "r": a.radius, "p": a.norm, "restarts": a.restarts, "steps": a.steps}
        kw.update({k: v for k, v in given.items() if v is not None})
        _, data = plots.plot_convergence(out, **kw)
        for (update, T), c in sorted(data["curves"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
            hit = next((i for i, v in enumerate(c) if v > data["delta"]), None)
            print(f"{update:8s} T={T:<4d} loss {c[0]:.3g} -> {c[-1]:.3g}; exceeds delta={data['delta']:g} at "
                  f"iteration {hit if hit is not None else '-'}")
        print(out)
        return 0
    if a.target == "counterexample":
        return _plot_counterexample(a)

    agent = a.agent
    task = _load_task(a.target)
    if agent is not None and agent.lower() in ("none", "autonomous"):
        agent = None
    elif agent is None:
        agent = _task_default_agent(task)
    _check_agent_exists(agent)
    _warn_workers(a)
    plan = plan_evaluation(agent, task, norms=[a.norm] if a.norm else None, episodes=0, **_estimator_kwargs(a))
    loop, grad = plan.loop(), plan.grad
    try:
        est = None
        if not a.no_estimate:

            cfg = plan.job_config()
            _info(a, f"roa-gym: estimating the ROA of {plan.info.name} on {task.name} (l{cfg.norm_label}, T="
                     f"{cfg.horizon}, delta={cfg.delta:g}, {grad}, budget {cfg.budget}) ...")
            est = estimate_roa(loop, cfg)
            print(est.summary())
        _info(a, f"roa-gym: dense grid {a.resolution}x{a.resolution} on the slice "
                 f"{task.spec.names[task.spec.slice_axes[0]]} x {task.spec.names[task.spec.slice_axes[1]]} ...")
        out = Path(a.out) if a.out else DEFAULT_OUT_DIR / "figures" / (
            f"slice-{file_part(plan.info.name, 'agent')}__{file_part(task.name, 'agent')}.png")
        _, grid = plots.plot_roa_slice(loop, est, out, resolution=a.resolution, seed=plan.seed,
                                       title=f"{plan.info.name} on {task.name}")
        frac = float(grid.failed.mean())
        print(f"grid truth: {grid.failed.size} states, {frac:.1%} fail at T={grid.horizon}, delta={grid.delta:g}; "
              f"largest ball on the slice r={grid.r_inscribed:.4g}")
        if est is not None:  # the figure's estimate, settings included, beside it
            write_text_atomic(out.with_suffix(".json"), json.dumps(est.to_dict(), indent=1) + "\n")
            print(out.with_suffix(".json"))
        print(out)
    finally:
        if loop is not plan.torch_loop and callable(getattr(loop, "close", None)):
            loop.close()
    return 0


def _plot_counterexample(a: argparse.Namespace) -> int:
    """``roa-gym plot counterexample``: the estimate's failing rollout beside one from inside the ball."""

    if not 0 <= a.inside < 1:
        raise CLIError(f"expected 0 <= --inside < 1 (a fraction of r_lo), actual value: {a.inside!r}")
    if not video.MIN_SIZE <= a.size <= video.MAX_SIZE:
        raise CLIError(f"expected --size in [{video.MIN_SIZE}, {video.MAX_SIZE}] pixels, actual value: {a.size}")
    out = Path(a.out) if a.out else None
    if out is not None:
        want = (".gif", ".mp4") if a.video else (".png",)
        if out.suffix.lower() not in want:
            raise CLIError(f"expected --out ending in {' or '.join(want)}" + (" (--video)" if a.video else
                           " (a PNG of frames; pass --video for a GIF or MP4)") + f", actual value: {a.out!r}")
        _check_out(out, "figure")
    if a.scorecard:
        task, policy, est, name = _scorecard_counterexample(a)
    elif a.task:
        task, policy, est, name = _estimate_counterexample(a)
    else:
        raise CLIError("expected --scorecard FILE.json, or --task TASK with --agent PATH (estimate now), actual "
                       "value: neither given")
    if est.counterexample is None:
        raise CLIError(f"expected an estimate with a counterexample, actual value: none found up to r_max "
                       f"{est.r_max:.4g} (r_hi = inf); estimate with a larger budget, horizon or --norm")
    est, note = video.failing_start(task, policy, est)
    if note:
        _info(a, f"roa-gym: {note}")
    view = "the agent's frames" if task.obs == "pixels" else "the task's camera"
    _info(a, f"roa-gym: rolling out x0* and {a.inside:g} r_lo on {task.name} ({view}, T={est.horizon}) ...")
    ro = video.counterexample_rollouts(task, policy, est, inside=a.inside, render_size=a.size, seed=0)
    frames = video.compose_frames(ro, size=a.size, every=a.frame_every, inside=a.inside, p=est.p,
                                  title=f"{name} on {task.name}", note=f"r in [{est.r_lo:.3g}, {est.r_hi:.3g}]")
    for i, (title, what) in enumerate(video.panel_captions(ro, a.inside, est.p)):
        x0 = ", ".join(f"{v:.4g}" for v in ro.x0[i])
        print(f"{title}: x0 = ({x0}); {what}")
    if not ro.failed[0]:
        why = ("x0* is a saddle fixed point that fails as the exact point only; see above" if note else
               "another checkpoint, or a stochastic env?")
        print(f"roa-gym: warning: the counterexample did not fail in this rollout ({why})", file=sys.stderr)
    if out is None:
        stem = f"counterexample-{file_part(name, 'agent')}__{file_part(task.name, 'agent')}"
        out = DEFAULT_OUT_DIR / "figures" / (stem + (".gif" if a.video else ".png"))
    if a.video:
        video.write_video(out, frames, fps=a.fps)
    else:
        video.contact_sheet(frames, out)
    print(f"{len(frames)} frames" + (f" at {a.fps:g} fps" if a.video else "") + f", {out.stat().st_size / 1e3:.0f} kB")
    print(out)
    return 0


def _scorecard_counterexample(a: argparse.Namespace) -> tuple[Any, Any, Any, str]:

    path = Path(a.scorecard)
    if not path.is_file():
        raise CLIError(f"expected --scorecard to be a scorecard JSON file, actual value: {a.scorecard!r} (no such "
                       f"file)")
    card = Scorecard.load(path)
    if not a.estimate < len(card.estimates):
        raise CLIError(f"expected --estimate in 0..{len(card.estimates) - 1} (the scorecard has {len(card.estimates)} "
                       f"estimates), actual value: {a.estimate}")
    est = card.estimates[a.estimate]
    task = _load_task(card.task_path if card.task_path and Path(card.task_path).is_file() else card.env.task)
    agent = a.agent or card.agent.path or None
    _check_agent_exists(agent)
    policy = load_agent(agent, task)
    sha = str(getattr(policy, "sha256", "") or "")
    if card.agent.sha256 and sha and sha != card.agent.sha256:
        raise CLIError(f"expected the scorecard's checkpoint (sha256 {card.agent.sha256[:12]}), actual value: "
                       f"{agent!r} has sha256 {sha[:12]}; pass --agent with the checkpoint the scorecard evaluated")
    return task, policy, est, card.agent.name or Path(str(agent)).name


def _estimate_counterexample(a: argparse.Namespace) -> tuple[Any, Any, Any, str]:

    task = _load_task(a.task)
    agent = a.agent
    if agent is not None and agent.lower() in ("none", "autonomous"):
        agent = None
    elif agent is None:
        raise CLIError(f"expected --agent PATH with --task {a.task!r}, actual value: none given")
    _check_agent_exists(agent)
    plan = plan_evaluation(agent, task, norms=[a.norm] if a.norm else None, episodes=0, **_estimator_kwargs(a))
    loop, grad = plan.loop(), plan.grad
    try:
        cfg = plan.job_config()
        _info(a, f"roa-gym: estimating the ROA of {plan.info.name} on {task.name} (l{cfg.norm_label}, T={cfg.horizon}, "
                 f"delta={cfg.delta:g}, {grad}) ...")
        est = estimate_roa(loop, cfg)
        print(est.summary())
    finally:
        if loop is not plan.torch_loop and callable(getattr(loop, "close", None)):
            loop.close()
    return task, plan.policy, est, plan.info.name


def cmd_envs(a: argparse.Namespace) -> int:

    rows = []
    for name in list_tasks():
        try:
            t = load_task(name)
        except Exception as e:  # noqa: BLE001  (list the others; name the broken one)
            rows.append({"task": name, "env id": f"(error: {type(e).__name__}: {str(e).splitlines()[0][:60]})",
                         "obs": "", "n": "", "T": "", "delta": "", "grad": "", "box": "", "C": ""})
            continue
        obs = t.obs + (f" x{t.frame_stack}" if t.frame_stack > 1 else "") + (
            f", repeat {t.action_repeat}" if t.action_repeat > 1 else "")
        rows.append({"task": t.name, "env id": t.env_id, "obs": obs, "n": t.spec.n, "T": t.spec.horizon,
                     "delta": f"{t.spec.delta:g}", "grad": t.attack.get("grad", "-"), **_box_and_C(t.spec)})
    import pandas as pd

    df = pd.DataFrame(rows)
    bare = pd.DataFrame([{"family (no task file needed)": fam, "state written through": BARE_FAMILIES[fam],
                          "ids": ", ".join(ids)} for fam, ids in bare_env_ids().items()])
    if a.quiet:
        print(df.to_string(index=False))
        print(bare.to_string(index=False))
    else:
        print(markdown_table(df))
        print("\nGymnasium ids that work as --task without a task file (defaults: a shipped task on another version "
              "of the env with the same spaces, else the built-in spec, else derived from the env and stated in the "
              "scorecard):\n")
        print(markdown_table(bare))
    return 0


def _box_and_C(spec) -> dict[str, str]:
    """The admissible box as ``name in [lo, hi]`` per coordinate, and the default C in words."""
    if spec.low is None or spec.high is None:
        box = "(none)"
    else:
        box = ", ".join(f"{n} in [{lo:.3g}, {hi:.3g}]" + (f" {u}" if (u := spec.unit(i)) else "")
                        for i, (n, lo, hi) in enumerate(zip(spec.names, spec.low, spec.high)))
    if spec.scale is None:
        c = "I"
    elif spec.low is not None and all(abs(s * (hi - lo) / 2 - 1) < 1e-6
                                      for s, lo, hi in zip(spec.scale, spec.low, spec.high)):
        c = "box to unit cube"
    else:
        c = "diag(" + ", ".join(f"{s:.3g}" for s in spec.scale) + ")"
    return {"box": box, "C": c}


def cmd_check_env(a: argparse.Namespace) -> int:

    report = check_task(_load_task(a.task))
    print(report)
    return 0 if report.ok else 1


def cmd_train(a: argparse.Namespace) -> int:

    given = {"total_timesteps": a.timesteps, "out_dir": a.out, "seed": a.seed, "verbose": 0 if a.quiet else None,
             "resume": True if a.resume else None, "fresh_buffer": True if a.fresh_buffer else None}
    out = train(a.recipe, **{k: v for k, v in given.items() if v is not None})
    print(out)
    return 0


def cmd_reproduce(a: argparse.Namespace) -> int:

    names = reproduce.select(a.only, a.skip)
    mode = "quick" if a.quick else "full"
    if a.list:
        for name in names:
            print(f"{name:18s} {reproduce.TITLES[name]}; {mode} budget {reproduce.BUDGETS[name][mode]}")
        return 0
    root = Path(a.out) if a.out else reproduce.default_root(a.quick)
    _check_out(root / "results" / "paper.md", "reproduction table")
    _warn_workers(a)
    argv = ["roa-gym reproduce"] + (["--quick"] if a.quick else []) + (["--only", *a.only] if a.only else []) + (
        ["--skip", *a.skip] if a.skip else []) + (["--out", a.out] if a.out else []) + (
        [f"--seed {a.seed}"] if a.seed else []) + ([f"--workers {a.workers}"] if a.workers != 1 else []) + (
        [f"--pixel-grid {a.pixel_grid}"] if a.pixel_grid else [])
    t0 = time.perf_counter()
    payload = reproduce.run_reproduction(quick=a.quick, only=a.only, skip=a.skip, out=root, seed=a.seed,
                                         n_envs=a.n_envs, workers=a.workers, pixel_grid=a.pixel_grid,
                                         command=" ".join(argv), log=(lambda m: None) if a.quiet else
                                         (lambda m: print(m, file=sys.stderr, flush=True)))
    for name in names:
        row = payload["rows"][name]
        print(f"{name}: {row['ours']} [{row['wall_s']:.1f} s]")
    print(root / "results" / "paper.md")
    _info(a, f"roa-gym reproduce: {len(names)} experiment(s) in {time.perf_counter() - t0:.1f} s; figures in "
             f"{root / 'figures' / 'paper'}")
    return 0


COMMANDS = {"evaluate": cmd_evaluate, "leaderboard": cmd_leaderboard, "plot": cmd_plot, "envs": cmd_envs,
            "check-env": cmd_check_env, "train": cmd_train,
            "reproduce": cmd_reproduce}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``roa-gym`` console script. Returns the exit status."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    parser = build_parser()
    args = parser.parse_args(_glue_negative_lists(sys.argv[1:] if argv is None else list(argv)))
    prog = f"roa-gym {args.command}" + (f" {args.lb_command}" if args.command == "leaderboard" else "")
    threads, warning = cap_threads(int(args.threads), what="--threads")
    if warning:
        print(f"roa-gym: warning: {warning}", file=sys.stderr)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover
        pass
    _stop_on_signals()

    # User errors: the project's own error classes, the ValueErrors of the API's argument checks, and the
    # OSErrors of the paths given. A TypeError or KeyError is a bug in roa_gym: its traceback is shown.
    try:
        return COMMANDS[args.command](args)
    except (CLIError, Error, ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
            PermissionError, ModuleNotFoundError) as e:
        if _debug(args):
            raise
        msg = " ".join(str(e).split()) or type(e).__name__
        sys.stderr.write(f"{prog}: error: {msg}\n")
        return 2
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        how = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
        sys.stderr.write(f"{prog}: {how}; nothing half-written was left behind\n")
        return 128 + signum


def _glue_negative_lists(argv: list[str]) -> list[str]:
    """``--scale -1,1`` as ``--scale=-1,1``: argparse takes a value that starts with '-' and is not a plain number for
    a flag ("expected at least one argument"); glued, the value reaches --scale's own check, which names it."""
    out: list[str] = []
    for tok in argv:
        if out and out[-1] == "--scale" and re.match(r"^-[\d.]", tok) and "," in tok:
            out[-1] = f"--scale={tok}"
        else:
            out.append(tok)
    return out


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the main thread is, so that it unwinds as Ctrl-C does: the claimed --out
    released, the workers stopped, temporary files removed (exit status 128 + the signal's number)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _stop_on_signals() -> None:
    def stop(signum: int, frame: Any) -> None:
        raise Stopped(signum)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, stop)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
