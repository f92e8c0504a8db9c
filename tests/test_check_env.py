"""check_task: passes on the shipped tasks, and names the cause where an env is broken."""

import gymnasium as gym
import pytest

from roa_gym.check_env import CHECKS, CheckReport, check_task
from roa_gym.tasks import load_task

ALL = ["make", "spec", "round_trip", "fresh_observation", "observation_matches_dynamics", "determinism",
       "gymnasium_env_checker"]


@pytest.mark.parametrize("name", ["pendulum-yin-state", "cartpole-balance-state", "invertedpendulum-v5",
                                  "cubic", "pendulum-yin-pixels"])
def test_shipped_tasks_pass(name):
    report = check_task(load_task(name), steps=10)
    assert isinstance(report, CheckReport)
    assert report.ok, str(report)
    assert [r.name for r in report.results] == ALL
    assert str(report).startswith(f"check-env {name} (") and "all checks passed" in str(report)


def test_accepts_a_task_name():
    report = check_task("cubic:n=3", checks=CHECKS[:2])
    assert report.ok and report.task == "cubic" and report["spec"].message.startswith("n = 3")


def test_pendulum_v1_pixels_depend_on_the_last_action():
    # gymnasium's Pendulum-v1 draws the last torque: its frames are not a function of the state.
    task = load_task("pendulum-v1", obs="pixels", frame_stack=1)
    report = check_task(task, steps=5)
    assert not report.ok
    assert [r.name for r in report.failures] == ["observation_matches_dynamics"]
    fail = report["observation_matches_dynamics"]
    assert "the last action" in fail.cause
    assert "likely cause:" in str(report)


def _stale_env_class():
    """tests/data/stale_env.py's StaleEnv: the state protocol, but the observation cached at reset."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent / "data"))
    try:
        from stale_env import StaleEnv
    finally:
        sys.path.pop(0)
    return StaleEnv


def test_stale_observation_is_caught(tmp_path):
    if "test/Stale-v0" not in gym.registry:
        gym.register("test/Stale-v0", entry_point=_stale_env_class(), max_episode_steps=50)
    f = tmp_path / "stale.toml"
    f.write_text('[env]\nid = "test/Stale-v0"\n[spec]\nnames = ["a", "b"]\nequilibrium = [0.0, 0.0]\n'
                 'low = [-1.0, -1.0]\nhigh = [1.0, 1.0]\n')
    report = check_task(load_task(str(f)), steps=5)
    assert not report.ok
    fail = report["fresh_observation"]
    assert not fail.ok
    assert fail.message == "expected different observations at two different states, actual value: identical"
    assert "physics.forward()" in fail.cause
    assert report["round_trip"].ok  # the state itself is set right


def test_unsettable_env_fails_at_make(tmp_path):
    f = tmp_path / "lake.toml"
    f.write_text('[env]\nid = "FrozenLake-v1"\n[spec]\nnames = ["s"]\nequilibrium = [0.0]\nlow = [-1.0]\n'
                 'high = [16.0]\n')
    report = check_task(load_task(str(f)))
    assert not report.ok and [r.name for r in report.results] == ["make"]
    assert "cannot set the state of FrozenLakeEnv" in report.results[0].message
    assert "no settable state" in report.results[0].cause
