"""A suite on a two-node Ray cluster on one machine (ray.cluster_utils.Cluster, loopback only)."""

from __future__ import annotations

import contextlib

import pytest

from roa_gym.suites import load_suite, run_suite

ray = pytest.importorskip("ray")
pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.slow]  # Ray clusters take seconds to start


@pytest.fixture(scope="module")
def head():
    """A head node (1 CPU), this process connected, started once for the module: a Ray cluster takes seconds."""
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        ray.init(address=cluster.address, log_to_driver=False)
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()


@contextlib.contextmanager
def two_nodes(cluster):
    """The head and one worker node, 1 CPU each: the worker node is added here (one a test removed is gone for
    good) and left as the test leaves it; yields (cluster, worker node)."""
    worker = next(iter(cluster.worker_nodes), None) or cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    yield cluster, worker


def test_a_suite_on_two_nodes_places_jobs_on_both_and_matches_the_serial_run(tmp_path, head):
    from test_suites_ray import SUITE, _rows

    from roa_gym.scorecard import Scorecard

    for sub in ("serial", "cluster"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "tiny.toml").write_text(SUITE)
    run_suite(load_suite(tmp_path / "serial" / "tiny.toml"))
    with two_nodes(head) as (cluster, _):
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        summary = run_suite(load_suite(tmp_path / "cluster" / "tiny.toml"), ray=cluster.address)
        assert "4 evaluated now, 0 remaining, 0 failed" in summary
        nodes = {Scorecard.load(p).provenance["ray_node_id"] for p in (tmp_path / "cluster" / "cards").glob("*.json")}
        assert len(nodes) == 2  # one CPU per node, four jobs: both nodes took some
        assert _rows(tmp_path / "serial" / "lb.csv") == _rows(tmp_path / "cluster" / "lb.csv")


def test_a_node_that_leaves_mid_suite_loses_no_row_and_the_rerun_completes(tmp_path, head):
    # a worker node removed while the suite runs: its jobs are retried elsewhere by Ray or reported failed; the
    # rest finish, the rerun evaluates only what is missing, and the rows end up those of the serial run
    import threading
    import time

    from test_suites_ray import SUITE, _rows

    suite_text = SUITE.replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3]")
    for sub in ("serial", "cluster"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "tiny.toml").write_text(suite_text)
    run_suite(load_suite(tmp_path / "serial" / "tiny.toml"))
    with two_nodes(head) as (cluster, worker):
        lines: list[str] = []
        out: dict = {}
        suite = load_suite(tmp_path / "cluster" / "tiny.toml")
        run = threading.Thread(target=lambda: out.setdefault("summary", run_suite(suite, ray=cluster.address,
                                                                                   log=lines.append)))
        run.start()
        t0 = time.monotonic()
        while not any("jobs submitted" in m for m in lines) and time.monotonic() - t0 < 120:
            time.sleep(0.1)
        time.sleep(1.0)  # jobs are running on both nodes
        cluster.remove_node(worker)
        run.join(timeout=600)
        assert not run.is_alive()
        first = out["summary"]
        assert "8 jobs" in first and "0 remaining" in first
        again = run_suite(load_suite(tmp_path / "cluster" / "tiny.toml"), ray=cluster.address)
        assert "0 failed" in again
        # none lost, none doubled
        assert _rows(tmp_path / "serial" / "lb.csv") == _rows(tmp_path / "cluster" / "lb.csv")
        assert len(_rows(tmp_path / "cluster" / "lb.csv")) == 8
