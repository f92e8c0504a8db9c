"""check_task: passes on the shipped tasks, and names the cause where an env is broken."""

import gymnasium as gym
import numpy as np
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


class StaleEnv(gym.Env):
    """Implements the state protocol but returns the observation cached at reset."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(2)
        self.cached = self.x.copy()
        return self.cached.copy(), {}

    def get_state_vector(self):
        return self.x.copy()

    def set_state_vector(self, x):
        self.x = np.array(x, dtype=np.float64)
        return self.cached.copy()  # bug: the observation is not recomputed

    def step(self, action):
        self.x = 0.9 * self.x
        return self.x.copy(), 0.0, False, False, {}


def test_stale_observation_is_caught(tmp_path):
    if "test/Stale-v0" not in gym.registry:
        gym.register("test/Stale-v0", entry_point=StaleEnv, max_episode_steps=50)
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
