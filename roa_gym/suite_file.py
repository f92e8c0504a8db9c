"""Suite files: what a suite evaluates (agents x tasks x settings x seeds), read once and checked.

:func:`load_suite` reads a suite TOML into a :class:`Suite` of :class:`SuiteJob` s; :func:`protocol_cells` gives its
settings cells for ``roa-gym evaluate --protocol`` and :class:`~roa_gym.callbacks.ROACallback`'s ``protocol``.
Running a suite is :mod:`roa_gym.suites`' job; this module only reads, so the callback and the evaluation can
take a suite's settings without the runner.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


from roa_gym.bundles import is_bundle, load_bundle
from roa_gym.config import PROTOCOL_KEYS
from roa_gym.errors import LeaderboardError, check_keys
from roa_gym.tasks import load_task

#: Keys a ``[[settings]]`` entry (or ``[protocol]``) may set: the norms and scalings, every estimator setting
#: (:class:`~roa_gym.config.AttackConfig`'s fields; the seeds as a list), and the evaluation's own.
SETTING_KEYS = PROTOCOL_KEYS


#: The tables of a suite file, and the keys of ``[suite]`` and of an ``[[agents]]`` entry, as load_suite reads them.
_SUITE_TABLES = ("suite", "protocol", "agents", "settings", "tasks")


_SUITE_KEYS = ("name", "description", "root", "leaderboard", "scorecards", "figures", "slices")


_AGENT_ENTRY_KEYS = ("path", "glob", "task", "tasks", "group")


@dataclass(frozen=True)
class SuiteJob:
    """One evaluation of a suite: an agent on a task with one settings entry and one seed; ``group``: the agent
    family of its ``[[agents]]`` entry ("" for none)."""

    agent: str | None
    task: str
    settings: dict
    seed: int
    group: str = ""

    def label(self) -> str:
        """Short text for logs."""
        s = self.settings
        shown = ("norm", "horizon", "delta", "grad", "criterion")
        extra = ", ".join(f"{k}={s[k]}" for k in shown if s.get(k) is not None)
        return f"{self.agent or 'autonomous'} on {self.task} [{extra}] seed {self.seed}"


@dataclass(frozen=True)
class Suite:
    """A parsed suite file (agents x tasks x settings x seeds).

    Attributes:
        path: the suite file.
        name, description: from ``[suite]``.
        root: the folder relative paths in the suite are resolved against (``[suite] root``,
            relative to the suite file; default: the checkout holding the file, found by walking up to
            a ``pyproject.toml``; else the suite's folder).
        leaderboard, scorecards, figures: output paths (absolute).
        protocol: the defaults every settings entry starts from.
        jobs: the expanded jobs, in order.
        slices: draw an ROA slice figure per (agent, task) after the run.
    """

    path: Path
    name: str
    description: str
    root: Path
    leaderboard: Path
    scorecards: Path
    figures: Path | None
    protocol: dict
    jobs: tuple[SuiteJob, ...]
    slices: bool = False


def _find_root(start: Path) -> Path:
    for d in [start, *start.parents]:
        if (d / "pyproject.toml").is_file():
            return d
    return start


def load_suite(path: str | os.PathLike) -> Suite:
    """Read a suite TOML file::

        [suite]
        name = "zoo-pendulum"
        leaderboard = "evaluations/leaderboard.csv"     # paths relative to the root (the checkout)
        scorecards = "evaluations/scorecards/zoo-pendulum"
        figures = "evaluations/figures"
        slices = true                                   # also an ROA slice figure per agent and task

        [protocol]                                      # defaults of every [[settings]] entry
        episodes = 10
        seeds = [0]
        restarts = 4

        [[agents]]
        path = "agents/rl-zoo/sac/Pendulum-v1_1"        # one agent ...
        task = "pendulum-v1"                            # ... on one task (or tasks = [...])

        [[agents]]
        glob = "agents/*"                               # every bundle whose agent.toml names a task below
        tasks = ["pendulum-v1"]                         # (no tasks: each bundle on its own task)

        [[agents]]
        glob = "agents/sac-pendulum-seed*"              # training seeds of one agent family: the leaderboard
        group = "sac-pendulum"                          # gives the group's interval beside each seed's row

        [[settings]]
        norm = ["2", "inf"]
        horizon = 200
        delta = 0.05
        grad = "autodiff"

        [[settings]]
        tasks = ["cartpole-v1"]                         # this entry for these tasks only
        criterion = "survival"

    Raises:
        LeaderboardError: a missing file, invalid TOML, unknown keys, or no jobs.
    """
    path = Path(path)
    return suite_from_raw(path, _read(path, "a suite TOML file"))


def _read(path: Path, what: str) -> dict:
    """A suite file's TOML, read once, or a one-line error."""
    if not path.is_file():
        raise LeaderboardError(f"expected {what}, actual value: {str(path)!r} does not exist" + (
            " (the shipped ones: evaluations/suites/*.toml)" if "--protocol" in what else ""))
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as e:
        raise LeaderboardError(f"expected a valid TOML suite file, actual error in {str(path)!r}: {e}") from None


def _check(raw: dict, path: Path) -> None:
    """Every check of a suite file's tables and keys (one line each, the nearest known key named)."""
    check_keys(raw, _SUITE_TABLES, where="the top level (tables)", file=path, error=LeaderboardError)
    for key, kind in (("suite", dict), ("protocol", dict), ("agents", list), ("settings", list), ("tasks", list)):
        if key in raw and not isinstance(raw[key], kind):
            raise LeaderboardError(f"expected {'[' + key + ']' if kind is dict else '[[' + key + ']]'} to be a "
                                   f"{'table' if kind is dict else 'list'} in {str(path)!r}, actual value: "
                                   f"{raw[key]!r}")
    check_keys(raw.get("suite", {}), _SUITE_KEYS, where="[suite]", file=path, error=LeaderboardError)
    _check_head(raw.get("suite", {}), path)
    check_keys(raw.get("protocol", {}), SETTING_KEYS, where="[protocol]", file=path, error=LeaderboardError)
    _check_seeds(raw.get("protocol", {}), "[protocol]", path)
    _check_settings_entries(raw, path)
    _check_task_names(raw.get("tasks"), "the top-level tasks", path)
    for i, a in enumerate(raw.get("agents", []), start=1):
        if not isinstance(a, dict):
            raise LeaderboardError(f"expected [[agents]] entry {i} to be a table in {str(path)!r}, actual value: "
                                   f"{a!r}")
        check_keys(a, _AGENT_ENTRY_KEYS, where=f"[[agents]] entry {i}", file=path, error=LeaderboardError)
        for key in ("path", "glob", "task"):
            if key in a and not isinstance(a[key], str):
                raise LeaderboardError(f"expected {key} in [[agents]] entry {i} of {str(path)!r} to be a string, "
                                       f"actual value: {a[key]!r}")
        _check_task_names(a.get("tasks"), f"tasks in [[agents]] entry {i}", path)


def _check_head(head: dict, path: Path) -> None:
    """The ``[suite]`` table's values: text (paths, names; figures may be "none"), slices true or false."""
    for key in _SUITE_KEYS:
        if key not in head:
            continue
        v = head[key]
        if key == "slices" and not isinstance(v, bool):
            raise LeaderboardError(f"expected slices in [suite] of {str(path)!r} to be true or false, actual "
                                   f"value: {v!r}")
        if key != "slices" and (not isinstance(v, str) or (key != "description" and not v.strip())):
            what = "a folder path or \"none\"" if key == "figures" else "a path" if key in (
                "root", "leaderboard", "scorecards") else "a string"
            raise LeaderboardError(f"expected {key} in [suite] of {str(path)!r} to be {what}, actual value: {v!r}")


def _check_task_names(tasks: object, where: str, path: Path) -> None:
    """A list of task names (a string alone would be read letter by letter: unknown task 'p')."""
    if tasks is None:
        return
    if not (isinstance(tasks, list) and all(isinstance(t, str) and t for t in tasks)):
        hint = f" (write tasks = [{tasks!r}], or task = {tasks!r})" if isinstance(tasks, str) else ""
        raise LeaderboardError(f"expected {where} of {str(path)!r} to be a list of task names, actual value: "
                               f"{tasks!r}{hint}")


def _check_seeds(table: dict, where: str, path: Path) -> None:
    """``seeds``: an integer >= 0 or a list of them (0.5 used to run as seed 0; the CLI refuses --seed 1.5)."""
    if not isinstance(table, dict) or "seeds" not in table:
        return
    seeds = table["seeds"]
    items = seeds if isinstance(seeds, list) else [seeds]
    if not items or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in items):
        raise LeaderboardError(f"expected seeds in {where} of {str(path)!r} to be an integer >= 0 or a non-empty "
                               f"list of them, actual value: {seeds!r}")


def suite_from_raw(path: Path, raw: dict) -> Suite:
    """A :class:`Suite` from a suite file's parsed TOML (:func:`load_suite` without the reading)."""
    _check(raw, path)
    head = dict(raw.get("suite", {}))
    root = (path.parent / head["root"]).resolve() if "root" in head else _find_root(path.resolve().parent)

    def at_root(v: str) -> Path:
        p = Path(v)
        return p if p.is_absolute() else root / p

    protocol = dict(raw.get("protocol", {}))
    settings_list = [dict(s) for s in raw.get("settings", [{}])] or [{}]
    agents = [a for entry in raw.get("agents", []) for a in _entry_agents(entry, raw.get("tasks", []), root, path)]
    jobs = _expand_jobs(agents, protocol, settings_list)
    if not jobs:
        raise LeaderboardError(f"expected at least one agent x task x settings job, actual value: none in "
                               f"{str(path)!r}")
    name = str(head.get("name", path.stem))
    figures = head.get("figures", "evaluations/figures")
    return Suite(path=path, name=name, description=str(head.get("description", "")), root=root,
                 leaderboard=at_root(head.get("leaderboard", "evaluations/leaderboard.csv")),
                 scorecards=at_root(head.get("scorecards", f"evaluations/scorecards/{name}")),
                 figures=None if figures in (None, "", "none") else at_root(figures), protocol=protocol,
                 jobs=tuple(jobs), slices=bool(head.get("slices", False)))


def _entry_agents(entry: dict, default_tasks: list, root: Path, path: Path) -> list[tuple[str | None, list[str], str]]:
    """(agent, its tasks, group) of one ``[[agents]]`` entry: a path, or every bundle a glob finds whose card names a
    task of the entry (no tasks: each bundle on its own task)."""
    group = entry.get("group", "")
    if not isinstance(group, str) or "\n" in group:
        raise LeaderboardError(f"expected group to be a one-line string in agent entry {entry!r} of "
                               f"{str(path)!r}, actual value: {group!r}")
    tasks = entry.get("tasks") or ([entry["task"]] if "task" in entry else list(default_tasks))
    if not tasks and "glob" in entry:
        tasks = None  # each bundle on its own task
    elif not tasks:
        raise LeaderboardError(f"expected a task (task = ... or tasks = [...]) for agent entry {entry!r} in "
                               f"{str(path)!r}")
    if "path" in entry and "glob" not in entry:
        p = entry["path"]
        return [(None if p in ("none", None) else p, list(tasks), group)]
    if "glob" not in entry:
        raise LeaderboardError(f"expected path = ... or glob = ... in agent entry {entry!r} of {str(path)!r}")
    pattern = entry["glob"]
    if not isinstance(pattern, str) or not pattern.strip():
        raise LeaderboardError(f"expected glob to be a pattern of bundle folders (e.g. 'agents/*') in agent entry "
                               f"{entry!r} of {str(path)!r}, actual value: {pattern!r}")
    absolute = Path(pattern).is_absolute()  # pathlib globs relative patterns only: an absolute one from its anchor
    base = Path(Path(pattern).anchor) if absolute else root
    folders = sorted(base.glob(str(Path(pattern).relative_to(base)) if absolute else pattern))
    bundles = [f for f in folders if is_bundle(f)]
    if not bundles:
        fix = "fix the pattern" + ("" if absolute else ", or set root = ... in [suite] to the folder it is relative to")
        raise LeaderboardError(f"expected glob {pattern!r} of {str(path)!r} to match agent bundle folders (each with "
                               f"an agent.toml){'' if absolute else f' under {str(root)!r}'}, actual: {len(folders)} "
                               f"match(es), none a bundle; {fix}")
    out = []
    for folder in bundles:
        card = load_bundle(folder, verify=False)
        if tasks is None:
            if card.task:
                out.append((relative_to_root(folder, root), [card.task], group))
            continue
        mine = [t for t in tasks if _same_task(card.task, t)]
        if mine:
            out.append((relative_to_root(folder, root), mine, group))
    return out


def cell_seeds(cell: dict) -> list[int]:
    """The seeds of a cell, taken out of it (``seeds``: one or a list; default ``[0]``): one evaluation each."""
    seeds = cell.pop("seeds", [0])
    return [int(s) for s in (seeds if isinstance(seeds, list) else [seeds])]


def _expand_jobs(agents: list, protocol: dict, settings_list: list[dict]) -> list[SuiteJob]:
    """agents x their tasks x the cells that apply x each cell's seeds, each job once."""
    jobs, seen = [], set()
    for agent, tasks, group in agents:
        for task in tasks:
            for merged in _cells(protocol, settings_list, task):
                for seed in cell_seeds(merged):
                    sig = (agent, task, repr(sorted(merged.items())), int(seed))
                    if sig in seen:
                        continue
                    seen.add(sig)
                    jobs.append(SuiteJob(agent=agent, task=task, settings=merged, seed=int(seed), group=group))
    return jobs


def _cells(protocol: dict, settings_list: list[dict], task: str | None = None) -> list[dict]:
    """The suite's cells: ``[protocol]`` under each ``[[settings]]`` entry (one cell with none); with ``task``, only
    the entries whose ``tasks`` (if they have one) name it."""
    out = []
    for s in settings_list or [{}]:
        s = dict(s)
        only = s.pop("tasks", None)
        if only is not None and task is not None and not any(_same_task(t, task) for t in only):
            continue
        out.append({**protocol, **s})
    return out


def _check_settings_entries(raw: dict, path: Path) -> None:
    for i, s in enumerate(raw.get("settings", []), start=1):
        where = f"[[settings]] entry {i}"
        check_keys(s, (*SETTING_KEYS, "tasks"), where=where, file=path, error=LeaderboardError)
        _check_seeds(s, where, path)
        only = s.get("tasks")
        if only is not None and not (isinstance(only, list) and only and all(isinstance(t, str) for t in only)):
            raise LeaderboardError(f"expected tasks in {where} of {str(path)!r} to be a list of task names (the "
                                   f"entry applies to those tasks only), actual value: {only!r}")


def protocol_cells(path: str | os.PathLike, task: str | None = None) -> tuple[list[dict], list[str]]:
    """The cells of a suite file (its ``[protocol]`` merged with each ``[[settings]]`` entry, seeds as a list),
    for ``roa-gym evaluate --protocol SUITE`` (:func:`roa_gym.evaluate.plan_evaluation`'s ``protocol``), and the
    tasks its jobs name ([] when it names no agents). ``task``: only the cells of the entries that apply to it (an
    entry's ``tasks`` limits it to those tasks).

    Raises:
        LeaderboardError: as :func:`load_suite` (a missing file, invalid TOML, unknown keys).
    """
    path = Path(path)
    raw = _read(path, "a suite TOML file for --protocol")
    if raw.get("agents"):
        suite = suite_from_raw(path, raw)  # every check of a suite file, on the text read once
        tasks = list(dict.fromkeys(j.task for j in suite.jobs))
    else:
        check_keys(raw, _SUITE_TABLES, where="the top level (tables)", file=path, error=LeaderboardError)
        check_keys(raw.get("protocol", {}), SETTING_KEYS, where="[protocol]", file=path, error=LeaderboardError)
        _check_seeds(raw.get("protocol", {}), "[protocol]", path)
        _check_settings_entries(raw, path)
        tasks = []
    return _cells(dict(raw.get("protocol", {})), [dict(s) for s in raw.get("settings", [])], task), tasks


def _same_task(card_task: str | None, task: str) -> bool:
    if not card_task:
        return False
    stem = lambda s: Path(s).stem if s.endswith(".toml") else s  # noqa: E731
    if stem(card_task) == stem(task):
        return True
    try:
        a, b = load_task(card_task), load_task(task)
        return a.name == b.name
    except Exception:  # noqa: BLE001
        return False


def relative_to_root(p: Path, root: Path) -> str:
    """``p`` relative to ``root`` where it lies below it, else as given (paths a suite writes are portable)."""
    try:
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return p.as_posix()


__all__ = ["SETTING_KEYS", "Suite", "SuiteJob", "cell_seeds", "load_suite", "protocol_cells", "suite_from_raw"]
