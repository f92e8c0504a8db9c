"""Leaderboard suites as Ray tasks: the same rows as the serial run, one writer, errors reported per job."""

from __future__ import annotations

import pytest

from roa_gym.leaderboard import Leaderboard
from roa_gym.suites import SuiteJob, _ray_jobs, load_suite, run_suite

ray = pytest.importorskip("ray")
pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.slow]  # Ray clusters take seconds to start

SUITE = """
[suite]
name = "tiny"
leaderboard = "lb.csv"
scorecards = "cards"
figures = "none"

[protocol]
episodes = 0
seeds = [0, 1]
restarts = 1
steps = 3
rtol = 0.05
n_check = 16
invariant = false

[[agents]]
path = "none"
task = "cubic"

[[settings]]
horizon = 20

[[settings]]
horizon = 40
"""


def _rows(path):
    return {r["key"]: (r["radius"], r["r_lo"], r["r_hi"], r["n_rollouts"]) for r in Leaderboard(path).rows()}


def test_a_suite_on_ray_writes_the_rows_of_the_serial_run(tmp_path, local_ray):
    (tmp_path / "serial").mkdir()
    (tmp_path / "ray").mkdir()
    for sub in ("serial", "ray"):
        (tmp_path / sub / "tiny.toml").write_text(SUITE)
    serial = run_suite(load_suite(tmp_path / "serial" / "tiny.toml"))
    lines = []
    summary = run_suite(load_suite(tmp_path / "ray" / "tiny.toml"), ray="local", log=lines.append)
    assert "4 evaluated now" in serial and "4 evaluated now, 0 remaining, 0 failed" in summary
    a, b = _rows(tmp_path / "serial" / "lb.csv"), _rows(tmp_path / "ray" / "lb.csv")
    assert len(a) == 4 and a == b  # same keys, same radii, brackets and rollout counts
    # each scorecard says where it ran
    from roa_gym.scorecard import Scorecard

    cards = [Scorecard.load(p) for p in sorted((tmp_path / "ray" / "cards").glob("*.json"))]
    assert len(cards) == 4 and all(c.provenance.get("ray_node_id") for c in cards)
    assert any("done on Ray" in m for m in lines)
    # resumable as the serial runner: nothing left to do
    again = run_suite(load_suite(tmp_path / "ray" / "tiny.toml"), ray="local")
    assert "4 done before, 0 evaluated now" in again


def test_a_job_that_raises_is_reported_and_the_others_go_on(tmp_path, local_ray):
    good = SuiteJob(agent=None, task="cubic", settings={"horizon": 20, "restarts": 1, "steps": 2, "n_check": 0,
                                                         "episodes": 0, "invariant": False}, seed=0)
    bad = SuiteJob(agent=None, task="no-such-task", settings={"episodes": 0}, seed=0)
    out = list(_ray_jobs([(1, bad, ["k1"]), (2, good, ["k2"])], tmp_path, "local", lambda m: None, 2))
    errors = {item[0]: err for item, card, err in out}
    cards = {item[0]: card for item, card, err in out}
    assert errors[2] is None and cards[2].estimates[0].radius > 0
    assert "unknown task 'no-such-task'" in errors[1]


def _job_pids() -> list[int]:
    """Ray worker processes running a suite job (Ray titles them ``ray::_ray_job`` while they do)."""
    import os

    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if f.read().startswith(b"ray::_ray_job"):
                        pids.append(int(d))
            except OSError:
                continue
    return pids


def test_a_worker_killed_mid_job_is_retried_and_no_row_is_lost_or_doubled(tmp_path, local_ray):
    import os
    import signal
    import threading
    import time

    (tmp_path / "tiny.toml").write_text(SUITE.replace("n_check = 16", "n_check = 3000").replace("steps = 3",
                                                                                               "steps = 20"))
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(run_suite(load_suite(tmp_path / "tiny.toml"), ray="local")))
    t.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and t.is_alive():
        pids = _job_pids()
        if pids:
            killed = pids[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    t.join(timeout=600)
    assert killed is not None, "no job process seen to kill"
    assert out and "4 evaluated now, 0 remaining, 0 failed" in out[0]
    rows = Leaderboard(tmp_path / "lb.csv").rows()
    assert len(rows) == 4 and len({r["key"] for r in rows}) == 4
