"""A suite on a two-node Ray cluster on one machine (ray.cluster_utils.Cluster, loopback only)."""

from __future__ import annotations

import pytest

from roa_gym.suites import load_suite, run_suite

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.xdist_group("ray")


def test_a_suite_on_two_nodes_places_jobs_on_both_and_matches_the_serial_run(tmp_path):
    from ray.cluster_utils import Cluster
    from test_suites_ray import SUITE, _rows

    from roa_gym.scorecard import Scorecard

    for sub in ("serial", "cluster"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "tiny.toml").write_text(SUITE)
    run_suite(load_suite(tmp_path / "serial" / "tiny.toml"))
    if ray.is_initialized():
        ray.shutdown()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        summary = run_suite(load_suite(tmp_path / "cluster" / "tiny.toml"), ray=cluster.address)
        assert "4 evaluated now, 0 remaining, 0 failed" in summary
        nodes = {Scorecard.load(p).provenance["ray_node_id"] for p in (tmp_path / "cluster" / "cards").glob("*.json")}
        assert len(nodes) == 2  # one CPU per node, four jobs: both nodes took some
        assert _rows(tmp_path / "serial" / "lb.csv") == _rows(tmp_path / "cluster" / "lb.csv")
    finally:
        ray.shutdown()
        cluster.shutdown()
