"""Suites: agents x tasks x settings x seeds, evaluated into a leaderboard, resumably.

A suite file (TOML) names the agents, the tasks and the settings (:func:`load_suite`); :func:`run_suite`
evaluates every job whose rows are not yet on the leaderboard, one job at a time, writing each job's rows and
scorecard as it finishes, so a killed run resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

from roa_gym.backends import init_ray
from roa_gym.config import resolve
from roa_gym.errors import LeaderboardError
from roa_gym.evaluate import build_loop, check_protocol, describe_agent, identify_agent, plan_evaluation, row_keys
from roa_gym.leaderboard import Leaderboard, rows_from_scorecard
from roa_gym.paths import file_part
from roa_gym.plots import plot_roa_slice
from roa_gym.scorecard import Scorecard, check_out_path, rescue
from roa_gym.suite_file import SETTING_KEYS, Suite, SuiteJob, load_suite, protocol_cells, relative_to_root
from roa_gym.tasks import load_task


def _job_inputs(job: SuiteJob, root: Path, tasks_cache: dict) -> tuple[Any, Any, dict]:
    """(task, agent source, protocol cell) of a job (the job's seed apart); task files load once per run."""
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
    lb = Leaderboard(leaderboard or suite.leaderboard)
    lb.validate()
    lb.check_writable()
    sc_dir = Path(scorecards or suite.scorecards)
    fig_dir = suite.figures if figures == "suite" else (Path(figures) if figures else None)
    if not dry_run:
        _check_folders(((sc_dir, "suite's scorecards"), (fig_dir, "suite's figures")))
    run = _SuiteRun(suite, lb, sc_dir, log or (lambda m: None), progress)
    todo = run.inline(limit=limit, dry_run=dry_run, rerun=rerun, defer=ray is not None)
    if todo:
        run.on_ray(todo, ray)
    run.close()
    written = []
    if fig_dir is not None and not dry_run and len(lb) > 0:
        written += lb.plot(fig_dir, prefix=file_part(lb.path.stem))
        if suite.slices and run.remaining == 0:
            written += _suite_slices(suite, lb, fig_dir, run.tasks_cache, run.log)
    return run.summary(on_ray=ray is not None, figures=written)


def _check_folders(folders) -> None:
    """The output folders can be written, before the first job rather than after it."""
    for folder, what in folders:
        if folder is None:
            continue
        if folder.exists() and not folder.is_dir():
            raise LeaderboardError(f"expected a folder for the {what}, actual value: {str(folder)!r} is a file")
        try:
            check_out_path(folder / "x", what=what)
        except OSError as e:
            raise LeaderboardError(str(e)) from None


class _SuiteRun:
    """One run of a suite: its counters, its progress bar, and the writing of each finished job."""

    def __init__(self, suite: Suite, lb: Leaderboard, sc_dir: Path, log, progress: bool) -> None:
        self.suite, self.lb, self.sc_dir, self.progress = suite, lb, sc_dir, progress
        self.tasks_cache: dict = {}
        self.done_before = self.ran = self.remaining = 0
        self.failed: list[str] = []
        self.t0 = time.perf_counter()
        self.bar = None
        self.log = log
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(suite.jobs), desc=f"suite {suite.name}", unit="job", dynamic_ncols=True)

            def bar_log(m: str) -> None:
                self.bar.clear()
                log(m)
                self.bar.refresh()

            self.log = bar_log

    def tick(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def write(self, job: SuiteJob, card: Any, keys: list[str]) -> None:
        """A finished job's scorecard, then its rows (locked, atomic); the scorecard's path in any error."""
        out = self.sc_dir / f"{file_part(card.agent.name)}__{file_part(card.env.task)}__{keys[0][:10]}.json"
        try:
            card.save(out, overwrite=True)
        except OSError as e:  # the computed result is kept, as the CLI keeps a scorecard it cannot write
            raise LeaderboardError(f"could not write the scorecard of {job.label()} to {out} "
                                   f"({' '.join(str(e).split())}); it is saved at {rescue(card)}; rerun the suite to "
                                   f"add its rows") from None
        try:
            self.lb.upsert(rows_from_scorecard(card, relative_to_root(out, self.suite.root)))
        except (LeaderboardError, OSError) as e:
            raise LeaderboardError(f"{' '.join(str(e).split())}; the computed scorecard of {job.label()} is saved "
                                   f"at {out}") from None
        self.log("    -> " + "; ".join(f"l{e.norm_label} radius {e.radius:.4g} [{e.r_lo:.4g}, {e.r_hi:.4g}]"
                                       for e in card.estimates)
                 + f"; return {card.returns.mean:.1f}; {card.wall_s:.1f} s"
                 + (f"; node {card.provenance['ray_node_id'][:8]}" if card.provenance.get("ray_node_id") else ""))

    def inline(self, *, limit: int | None, dry_run: bool, rerun: bool, defer: bool) -> list:
        """Every job in order: skipped when done, counted when not to run now, else run here (or, with ``defer``,
        returned to run on Ray)."""
        todo: list[tuple[int, SuiteJob, list[str]]] = []
        n = len(self.suite.jobs)
        for i, job in enumerate(self.suite.jobs, start=1):
            # "done?" from the keys alone (settings, task file, checkpoint hash); a policy is loaded only to run a
            # job, or where the gradient mode depends on it
            keys = _job_keys(job, self.suite.root, self.tasks_cache)
            plan = None
            if keys is None:
                plan = _job_plan(job, self.suite.root, self.tasks_cache)
                keys = plan.row_keys()
            have = self.lb.keys()
            if not rerun and all(k in have for k in keys):
                self.done_before += 1
                self.log(f"[{i}/{n}] done already: {job.label()}")
            elif dry_run or (limit is not None and self.ran + len(todo) >= limit):
                self.remaining += 1
                self.log(f"[{i}/{n}] to do: {job.label()}")
            elif defer:
                todo.append((i, job, keys))
                continue
            else:
                self._run_one(i, job, keys, plan)
            self.tick()
        return todo

    def _run_one(self, i: int, job: SuiteJob, keys: list[str], plan: Any) -> None:
        plan = plan or _job_plan(job, self.suite.root, self.tasks_cache)
        planned = plan.row_keys()
        if planned != keys:  # the cheap keys must be the plan's, or "done?" would skip the wrong jobs
            raise LeaderboardError(f"expected the keys of {job.label()} from its settings to match its plan's, actual "
                                   f"value: {keys} != {planned}; report this as a roa_gym bug")
        self.log(f"[{i}/{len(self.suite.jobs)}] evaluating: {job.label()} ({plan.grad})")
        self.write(job, plan.run(progress=self.progress), keys)
        self.ran += 1

    def on_ray(self, todo: list, address: str) -> None:
        for (i, job, keys), card, err in _ray_jobs(todo, self.suite.root, address, self.log, len(self.suite.jobs)):
            if err is not None:
                self.failed.append(f"{job.label()}: {err}")
                self.log(f"[{i}/{len(self.suite.jobs)}] failed: {job.label()}: {err}")
            else:
                self.write(job, card, keys)
                self.ran += 1
            self.tick()

    def summary(self, *, on_ray: bool, figures: list) -> str:
        parts = [f"suite {self.suite.name}: {len(self.suite.jobs)} jobs; {self.done_before} done before, {self.ran} "
                 f"evaluated now, {self.remaining} remaining" + (f", {len(self.failed)} failed" if on_ray else "")
                 + f"; {time.perf_counter() - self.t0:.1f} s; leaderboard {self.lb.path}"]
        parts += [f"failed: {f}" for f in self.failed]
        parts += [f"figure {p}" for p in figures]
        return "\n".join(parts)


def _ray_job(job: SuiteJob, root: Path) -> dict:
    """One suite job in a Ray worker: plan, run, and the scorecard as a dict (with where it ran)."""
    import socket

    import ray
    import torch

    torch.set_num_threads(1)
    card = _job_plan(job, root, {}).run()
    where = {"ray_node_id": ray.get_runtime_context().get_node_id(), "host": socket.gethostname(), "pid": os.getpid()}
    return dataclasses.replace(card, provenance={**card.provenance, **where}).to_dict()  # a hub agent's kept


def _ray_jobs(todo: list, root: Path, address: str, log, total: int):
    """Submit the jobs as Ray tasks (one CPU each, ``workers`` CPUs where a job asks for rollout worker processes;
    one where its workers are Ray actors, which take their own CPUs) and yield ``(item, scorecard, None)`` or
    ``(item, None, error)`` as they finish."""
    try:
        import ray
    except ImportError:
        raise LeaderboardError("expected Ray for --ray, actual value: not installed; pip install 'roa-gym[ray]'") \
            from None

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


def _suite_slices(suite: Suite, lb: Leaderboard, fig_dir: Path, tasks_cache: dict, log) -> list[Path]:
    """One ROA slice per (agent, task) of the suite, for the first job's first estimate (from its
    scorecard: no new search)."""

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
        path = fig_dir / f"slice-{file_part(card.agent.name)}__{file_part(card.env.task)}.png"
        log(f"slice figure: {path}")
        plot_roa_slice(loop, est, path, resolution=61, title=f"{card.agent.name} on {card.env.task}")
        if callable(getattr(loop, "close", None)) and loop is not plan.torch_loop:
            loop.close()
        out.append(path)
    return out


__all__ = ["SETTING_KEYS", "Suite", "SuiteJob", "load_suite", "protocol_cells", "run_suite"]
