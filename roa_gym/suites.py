"""Suites: agents x tasks x settings x seeds, evaluated into a leaderboard, resumably.

A suite file (TOML) names the agents, the tasks and the settings (:func:`load_suite`); :func:`run_suite`
evaluates every job whose rows are not yet on the leaderboard, one job at a time, writing each job's rows and
scorecard as it finishes, so a killed run resumes where it stopped.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roa_gym.config import resolve
from roa_gym.errors import LeaderboardError, check_keys
from roa_gym.evaluate import PROTOCOL_KEYS, check_protocol, identify_agent, row_keys
from roa_gym.leaderboard import Leaderboard, rows_from_scorecard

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
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise LeaderboardError(f"expected a suite TOML file, actual value: {str(path)!r} does not exist")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as e:
        raise LeaderboardError(f"expected a valid TOML suite file, actual error in {str(path)!r}: {e}") from None
    check_keys(raw, _SUITE_TABLES, where="the top level (tables)", file=path, error=LeaderboardError)
    for key, kind in (("suite", dict), ("protocol", dict), ("agents", list), ("settings", list), ("tasks", list)):
        if key in raw and not isinstance(raw[key], kind):
            raise LeaderboardError(f"expected {'[' + key + ']' if kind is dict else '[[' + key + ']]'} to be a "
                                   f"{'table' if kind is dict else 'list'} in {str(path)!r}, actual value: "
                                   f"{raw[key]!r}")
    check_keys(raw.get("suite", {}), _SUITE_KEYS, where="[suite]", file=path, error=LeaderboardError)
    check_keys(raw.get("protocol", {}), SETTING_KEYS, where="[protocol]", file=path, error=LeaderboardError)
    _check_settings_entries(raw, path)
    for i, a in enumerate(raw.get("agents", []), start=1):
        if not isinstance(a, dict):
            raise LeaderboardError(f"expected [[agents]] entry {i} to be a table in {str(path)!r}, actual value: "
                                   f"{a!r}")
        check_keys(a, _AGENT_ENTRY_KEYS, where=f"[[agents]] entry {i}", file=path, error=LeaderboardError)
    head = dict(raw.get("suite", {}))
    root = (path.parent / head["root"]).resolve() if "root" in head else _find_root(path.resolve().parent)

    def at_root(v: str) -> Path:
        p = Path(v)
        return p if p.is_absolute() else root / p

    protocol = dict(raw.get("protocol", {}))
    settings_list = [dict(s) for s in raw.get("settings", [{}])] or [{}]
    default_tasks = raw.get("tasks", [])
    agents: list[tuple[str | None, list[str], str]] = []
    for entry in raw.get("agents", []):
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
        if "glob" in entry:
            from roa_gym.bundles import is_bundle, load_bundle

            for folder in sorted(root.glob(entry["glob"])):
                if not is_bundle(folder):
                    continue
                card = load_bundle(folder, verify=False)
                if tasks is None:
                    if card.task:
                        agents.append((_rel_to(folder, root), [card.task], group))
                    continue
                mine = [t for t in tasks if _same_task(card.task, t)]
                if mine:
                    agents.append((_rel_to(folder, root), mine, group))
        elif "path" in entry:
            p = entry["path"]
            agents.append((None if p in ("none", None) else p, list(tasks), group))
        else:
            raise LeaderboardError(f"expected path = ... or glob = ... in agent entry {entry!r} of {str(path)!r}")
    jobs = []
    seen = set()
    for agent, tasks, group in agents:
        for task in tasks:
            for merged in _cells(protocol, settings_list, task):
                seeds = merged.pop("seeds", [0])
                for seed in (seeds if isinstance(seeds, list) else [seeds]):
                    sig = (agent, task, repr(sorted(merged.items())), int(seed))
                    if sig in seen:
                        continue
                    seen.add(sig)
                    jobs.append(SuiteJob(agent=agent, task=task, settings=merged, seed=int(seed), group=group))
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
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise LeaderboardError(f"expected a suite TOML file for --protocol, actual value: {str(path)!r} does not "
                               f"exist (the shipped ones: evaluations/suites/*.toml)")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as e:
        raise LeaderboardError(f"expected a valid TOML suite file, actual error in {str(path)!r}: {e}") from None
    if raw.get("agents"):
        suite = load_suite(path)  # every check of a suite file
        tasks = list(dict.fromkeys(j.task for j in suite.jobs))
    else:
        check_keys(raw, _SUITE_TABLES, where="the top level (tables)", file=path, error=LeaderboardError)
        check_keys(raw.get("protocol", {}), SETTING_KEYS, where="[protocol]", file=path, error=LeaderboardError)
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
        from roa_gym.tasks import load_task

        a, b = load_task(card_task), load_task(task)
        return a.name == b.name
    except Exception:  # noqa: BLE001
        return False


def _rel_to(p: Path, root: Path) -> str:
    try:
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def _job_inputs(job: SuiteJob, root: Path, tasks_cache: dict) -> tuple[Any, Any, dict]:
    """(task, agent source, protocol cell) of a job (the job's seed apart); task files load once per run."""
    from roa_gym.tasks import load_task

    s = job.settings
    task_ref = job.task
    if task_ref.endswith(".toml") and not Path(task_ref).is_absolute():
        task_ref = str(root / task_ref)
    if task_ref not in tasks_cache:
        tasks_cache[task_ref] = load_task(task_ref)
    agent = job.agent
    if agent is not None and not Path(agent).is_absolute() and (root / agent).exists():
        agent_path = str(root / agent)
    else:
        agent_path = agent
    cell = check_protocol({k: v for k, v in s.items() if k != "seeds"}, where=f"the settings of {job.label()}")
    return tasks_cache[task_ref], agent_path, cell


def _job_plan(job: SuiteJob, root: Path, tasks_cache: dict):
    import dataclasses

    from roa_gym.evaluate import describe_agent, plan_evaluation

    task, agent_path, cell = _job_inputs(job, root, tasks_cache)
    plan = plan_evaluation(agent_path, task, protocol=cell, seed=job.seed)
    # named and pathed as the suite does (relative to the root), whatever the cwd
    plan.info = dataclasses.replace(describe_agent(job.agent, plan.policy), group=job.group)
    return plan


def _job_keys(job: SuiteJob, root: Path, tasks_cache: dict) -> list[str] | None:
    """The leaderboard keys a job will write, from its settings, the task file and the checkpoint's sha256, without
    loading the policy or building an env; None where only the loaded policy can tell the gradient mode (``grad``
    unset on a task with a torch model: autodiff if the policy is differentiable)."""
    task, agent_path, cell = _job_inputs(job, root, tasks_cache)
    res = resolve(task, cell, {"seed": job.seed})  # as plan_evaluation resolves it
    grad = res.attack.grad
    if grad is None:
        if task.autodiff_possible():
            return None
        grad = "fd-forward"
    configs = [(res.job(p, grad), sc) for p in res.evaluation.norms_for(res.attack.p)
               for sc in res.evaluation.scales_for(task.spec.n)]
    return row_keys(identify_agent(agent_path), task, configs, res.evaluation.episodes)


def run_suite(suite: Suite | str | os.PathLike, *, leaderboard: str | os.PathLike | None = None,
              scorecards: str | os.PathLike | None = None, figures: str | os.PathLike | None = "suite",
              limit: int | None = None, dry_run: bool = False, rerun: bool = False, progress: bool = False,
              log=None, ray: str | None = None) -> str:
    """Evaluate every job of a suite not yet on the leaderboard; resumable and crash-safe.

    A job is skipped when all its rows' keys are already in the CSV. Each finished job's rows are
    upserted at once (locked, atomic), and its scorecard is written beside them, so a run killed
    midway leaves a valid CSV with the finished jobs, and the next run starts where it stopped.

    Args:
        suite: a :class:`Suite` or a suite file.
        leaderboard, scorecards: override the suite's output paths.
        figures: folder for the leaderboard figures (and ROA slices if the suite asks); ``"suite"``
            for the suite's own, None to skip.
        limit: evaluate at most this many new jobs.
        dry_run: only report which jobs are done.
        rerun: evaluate every job again, replacing its rows (after an estimator change, say).
        progress: tqdm progress bars.
        log: ``log(str)`` for one line per job (default: silent).
        ray: run the jobs as Ray tasks (:func:`_ray_jobs`): ``"local"`` starts a local Ray (unless one is
            running in this process), ``"auto"`` or an address joins a cluster. The driver alone writes the
            leaderboard and the scorecards, in finishing order; a job that raises is reported in the summary and
            the others go on; a worker lost mid-job is retried by Ray. None (default): in this process.

    Returns:
        A summary line: jobs done before, evaluated now, remaining (and failed, on Ray).
    """
    if not isinstance(suite, Suite):
        suite = load_suite(suite)
    log = log or (lambda m: None)
    lb = Leaderboard(leaderboard or suite.leaderboard)
    lb.validate()
    lb.check_writable()
    sc_dir = Path(scorecards or suite.scorecards)
    fig_dir = suite.figures if figures == "suite" else (Path(figures) if figures else None)
    from roa_gym.scorecard import check_out_path

    for folder, what in ((sc_dir, "suite's scorecards"), (fig_dir, "suite's figures")):
        if folder is not None and not dry_run:
            if folder.exists() and not folder.is_dir():
                raise LeaderboardError(f"expected a folder for the {what}, actual value: {str(folder)!r} is a file")
            try:
                check_out_path(folder / "x", what=what)  # before the first job, not after it
            except OSError as e:
                raise LeaderboardError(str(e)) from None
    tasks_cache: dict = {}
    done_before = ran = 0
    remaining = 0
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(suite.jobs), desc=f"suite {suite.name}", unit="job", dynamic_ncols=True)
        plain_log = log

        def log(m: str) -> None:
            bar.clear()
            plain_log(m)
            bar.refresh()

    def write(job: SuiteJob, card: Any, keys: list[str]) -> None:
        out = sc_dir / f"{_safe(card.agent.name)}__{_safe(card.env.task)}__{keys[0][:10]}.json"
        card.save(out, overwrite=True)
        try:
            lb.upsert(rows_from_scorecard(card, _rel_to(out, suite.root)))
        except (LeaderboardError, OSError) as e:
            raise LeaderboardError(f"{' '.join(str(e).split())}; the computed scorecard of {job.label()} is saved "
                                   f"at {out}") from None
        log("    -> " + "; ".join(f"l{e.norm_label} radius {e.radius:.4g} [{e.r_lo:.4g}, {e.r_hi:.4g}]"
                                  for e in card.estimates) + f"; return {card.returns.mean:.1f}; {card.wall_s:.1f} s"
            + (f"; node {card.provenance['ray_node_id'][:8]}" if card.provenance.get("ray_node_id") else ""))

    todo: list[tuple[int, SuiteJob, list[str]]] = []
    failed: list[str] = []
    for i, job in enumerate(suite.jobs, start=1):
        # "done?" from the keys alone (settings, task file, checkpoint hash); a policy is loaded only to run a job,
        # or where the gradient mode depends on it
        keys = _job_keys(job, suite.root, tasks_cache)
        plan = None
        if keys is None:
            plan = _job_plan(job, suite.root, tasks_cache)
            keys = plan.row_keys()
        have = lb.keys()
        if not rerun and all(k in have for k in keys):
            done_before += 1
            log(f"[{i}/{len(suite.jobs)}] done already: {job.label()}")
            if bar is not None:
                bar.update(1)
            continue
        if dry_run or (limit is not None and ran + len(todo) >= limit):
            remaining += 1
            log(f"[{i}/{len(suite.jobs)}] to do: {job.label()}")
            if bar is not None:
                bar.update(1)
            continue
        if ray is not None:
            todo.append((i, job, keys))
            continue
        plan = plan or _job_plan(job, suite.root, tasks_cache)
        planned = plan.row_keys()
        if planned != keys:  # the cheap keys must be the plan's, or "done?" would skip the wrong jobs
            raise LeaderboardError(f"expected the keys of {job.label()} from its settings to match its plan's, actual "
                                   f"value: {keys} != {planned}; report this as a roa_gym bug")
        log(f"[{i}/{len(suite.jobs)}] evaluating: {job.label()} ({plan.grad})")
        write(job, plan.run(progress=progress), keys)
        ran += 1
        if bar is not None:
            bar.update(1)
    if todo:
        for (i, job, keys), card, err in _ray_jobs(todo, suite.root, ray, log, len(suite.jobs)):
            if err is not None:
                failed.append(f"{job.label()}: {err}")
                log(f"[{i}/{len(suite.jobs)}] failed: {job.label()}: {err}")
            else:
                write(job, card, keys)
                ran += 1
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    written = []
    if fig_dir is not None and not dry_run and len(lb) > 0:
        written += lb.plot(fig_dir, prefix=_safe(lb.path.stem))
        if suite.slices and remaining == 0:
            written += _suite_slices(suite, lb, fig_dir, tasks_cache, log)
    parts = [f"suite {suite.name}: {len(suite.jobs)} jobs; {done_before} done before, {ran} evaluated now, "
             f"{remaining} remaining" + (f", {len(failed)} failed" if ray is not None else "")
             + f"; {time.perf_counter() - t0:.1f} s; leaderboard {lb.path}"]
    parts += [f"failed: {f}" for f in failed]
    parts += [f"figure {p}" for p in written]
    return "\n".join(parts)


def _ray_job(job: SuiteJob, root: Path) -> dict:
    """One suite job in a Ray worker: plan, run, and the scorecard as a dict (with where it ran)."""
    import dataclasses
    import socket

    import ray
    import torch

    torch.set_num_threads(1)
    card = _job_plan(job, root, {}).run()
    where = {"ray_node_id": ray.get_runtime_context().get_node_id(), "host": socket.gethostname(), "pid": os.getpid()}
    return dataclasses.replace(card, provenance=where).to_dict()


def _ray_jobs(todo: list, root: Path, address: str, log, total: int):
    """Submit the jobs as Ray tasks (one CPU each, ``workers`` CPUs where a job asks for rollout worker processes;
    one where its workers are Ray actors, which take their own CPUs) and yield ``(item, scorecard, None)`` or
    ``(item, None, error)`` as they finish."""
    try:
        import ray
    except ImportError:
        raise LeaderboardError("expected Ray for --ray, actual value: not installed; pip install 'roa-gym[ray]'") \
            from None
    from roa_gym.backends import init_ray
    from roa_gym.scorecard import Scorecard

    init_ray(address)
    remote = ray.remote(max_retries=2, retry_exceptions=False)(_ray_job)
    pending = {}
    for item in todo:
        _, job, _ = item
        cpus = 1 if job.settings.get("backend") == "ray" else max(1, int(job.settings.get("workers", 1)))
        pending[remote.options(num_cpus=cpus).remote(job, root)] = item
    log(f"ray: {len(pending)} jobs submitted ({ray.cluster_resources().get('CPU', 0):g} CPUs in the cluster)")
    done = 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        item = pending.pop(ready[0])
        done += 1
        try:
            card = Scorecard.from_dict(ray.get(ready[0]))
        except Exception as e:  # noqa: BLE001  (a job's own error: reported, the others go on)
            msg = str(e).strip().splitlines()
            yield item, None, (msg[-1] if msg else type(e).__name__)
        else:
            log(f"[{item[0]}/{total}] done on Ray ({done} of {done + len(pending)}, {len(pending)} running or queued): "
                f"{item[1].label()}")
            yield item, card, None


def _safe(s: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "-", s).strip("-") or "x"


def _suite_slices(suite: Suite, lb: Leaderboard, fig_dir: Path, tasks_cache: dict, log) -> list[Path]:
    """One ROA slice per (agent, task) of the suite, for the first job's first estimate (from its
    scorecard: no new search)."""
    from roa_gym.evaluate import build_loop
    from roa_gym.plots import plot_roa_slice
    from roa_gym.scorecard import Scorecard

    out = []
    seen = set()
    rows = lb.rows()
    for job in suite.jobs:
        if (job.agent, job.task) in seen:
            continue
        seen.add((job.agent, job.task))
        plan = _job_plan(job, suite.root, tasks_cache)
        key = plan.row_keys()[0]
        row = next((r for r in rows if r["key"] == key), None)
        if row is None or not row["scorecard"]:
            continue
        sc_path = Path(row["scorecard"])
        sc_path = sc_path if sc_path.is_absolute() else suite.root / sc_path
        if not sc_path.is_file():
            continue
        card = Scorecard.load(sc_path)
        est = card.estimates[0]
        loop, _ = build_loop(plan.task, plan.policy, est.grad if est.grad == "autodiff" else "fd-forward")
        path = fig_dir / f"slice-{_safe(card.agent.name)}__{_safe(card.env.task)}.png"
        log(f"slice figure: {path}")
        plot_roa_slice(loop, est, path, resolution=61, title=f"{card.agent.name} on {card.env.task}")
        if callable(getattr(loop, "close", None)) and loop is not plan.torch_loop:
            loop.close()
        out.append(path)
    return out


__all__ = ["SETTING_KEYS", "Suite", "SuiteJob", "load_suite", "protocol_cells", "run_suite"]
