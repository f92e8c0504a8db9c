"""A bare gymnasium id as a task (no task file): the shipped task's defaults where one fits, else the built-in spec,
else defaults derived from the env, stated in the scorecard; an id roa_gym cannot reset gets one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from roa_gym.cli import main
from roa_gym.errors import TaskError
from roa_gym.specs import spec_to_dict
from roa_gym.tasks import bare_env_ids, load_task

pytestmark = pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")

TINY = ["--horizon", "5", "--n-check", "0", "--restarts", "1", "--steps", "1", "--episodes", "1", "--quiet"]


def _without_description(spec) -> dict:
    d = spec_to_dict(spec)
    d.pop("description")
    return d


def test_an_older_version_takes_the_shipped_tasks_defaults_when_the_spaces_match():
    v4, v5 = load_task("InvertedPendulum-v4"), load_task("invertedpendulum-v5")
    assert v4.env_id == "InvertedPendulum-v4" and v4.name == "InvertedPendulum-v4" and v4.path == ""
    assert _without_description(v4.spec) == _without_description(v5.spec)  # T=200, delta=0.25, box, C
    assert v4.attack == v5.attack and v4.obs == "state"
    assert "the defaults of the shipped task invertedpendulum-v5 (envs/invertedpendulum-v5.toml, same observation " \
           "and action spaces)" in v4.origin
    assert v4.origin in v4.spec.description  # what the scorecard's env.spec carries
    assert load_task("invertedpendulum-v4").env_id == "InvertedPendulum-v4"  # case-insensitive, as task names are
    idp = load_task("InvertedDoublePendulum-v4")  # 11 observations where v5 has 9: derived, and said why
    assert idp.spec.names == ("slider", "hinge", "hinge2", "slider_dot", "hinge_dot", "hinge2_dot")
    assert "(the shipped task inverteddoublependulum-v5: another version of the env, with other observation or " \
           "action spaces)" in idp.origin and "defaults derived from the env" in idp.origin


def test_a_shipped_task_name_still_wins_case_insensitively(repo):
    t = load_task("Pendulum-V1")
    assert t.path == str(repo / "envs" / "pendulum-v1.toml") and t.origin == ""


def test_a_dm_control_id_of_a_shipped_task_and_one_with_a_built_in_spec():
    bare, shipped = load_task("dm_control/cartpole-balance-v0"), load_task("cartpole-balance-state")
    assert _without_description(bare.spec) == _without_description(shipped.spec) and bare.flatten
    assert "shipped task cartpole-balance-state" in bare.origin
    swing = load_task("dm_control/pendulum-swingup-v0")  # no task file ships; roa_gym.builtin_specs has its spec
    assert (swing.spec.horizon, swing.spec.delta, swing.spec.names) == (250, 0.1, ("theta", "theta_dot"))
    assert "built-in state spec" in swing.origin


def test_classic_control_defaults_are_derived_from_the_env_and_stated():
    acro = load_task("Acrobot-v1")  # resets uniform in [-0.1, 0.1]^4; a 6-d observation, so no bounds to take
    s = acro.spec
    assert s.equilibrium == (0.0, 0.0, 0.0, 0.0) and s.low == (-1.0,) * 4 and s.high == (1.0,) * 4
    assert (s.horizon, s.delta, s.termination_is_failure) == (200, 0.04, False)  # min(500, 200); (0.1 * 2)^2
    assert "derived from the env" in acro.origin and "x_e +- 1" in acro.origin
    car = load_task("MountainCarContinuous-v0")  # resets at position U(-0.6, -0.4), velocity 0; obs = state
    assert car.spec.equilibrium == (-0.5, 0.0)
    assert car.spec.low == pytest.approx((-1.2, -0.07)) and car.spec.high == pytest.approx((0.6, 0.07))
    assert "the observation space's bounds" in car.origin


def test_mujoco_defaults_come_from_the_models_joints():
    r = load_task("Reacher-v5").spec
    assert r.names == ("joint0", "joint1", "target_x", "target_y", "joint0_dot", "joint1_dot", "target_x_dot",
                       "target_y_dot")
    assert r.periodic == (0,)  # joint0 is an unlimited hinge; joint1 is limited to [-3, 3]
    assert r.low[:4] == pytest.approx((-math.pi, -3.0, -0.27, -0.27)) and r.high[4:] == (10.0,) * 4
    assert r.equilibrium == pytest.approx((0.0, 0.0, 0.1, -0.1, 0, 0, 0, 0))  # init_qpos, init_qvel
    assert r.horizon == 50 and r.termination_is_failure and r.units[0] == "rad" and r.units[2] == "m"
    swing = load_task("dm_control/cartpole-swingup-v0").spec
    assert swing.names == ("slider", "hinge_1", "slider_dot", "hinge_1_dot") and swing.periodic == (1,)
    assert swing.low[0] == -1.8 and swing.high[0] == 1.8  # the slider's joint range


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "Reacher-v5", "dm_control/cartpole-swingup-v0"])
def test_a_derived_task_resets_its_env_to_a_state(env_id):
    task = load_task(env_id)
    env = task.make_env()
    try:
        x0 = task.spec.xe + 0.05 * (np.asarray(task.spec.high) - task.spec.xe)
        env.reset(seed=0, options={"state": x0})
        np.testing.assert_allclose(env.get_wrapper_attr("get_state")(), x0)
    finally:
        env.close()


def test_overrides_apply_to_a_bare_id():
    t = load_task("Acrobot-v1", spec={"horizon": 7})
    assert t.spec.horizon == 7 and t.origin
    assert load_task(t, spec={"delta": 0.5}).spec.delta == 0.5  # a loaded bare task, overridden again


def test_an_id_roa_gym_cannot_reset_gets_one_line_pointing_to_your_own_env(capsys):
    with pytest.raises(TaskError, match=r'README.md, "Your own env"'):
        load_task("FrozenLake-v1")
    assert main(["evaluate", "--agent", "none", "--task", "FrozenLake-v1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("roa-gym evaluate: error: cannot reset FrozenLake-v1 "
                                               "(gymnasium.envs.toy_text.frozen_lake) to a state")
    assert "Your own env" in err[0]


def test_bare_env_ids_lists_the_families():
    ids = bare_env_ids()
    assert {"Acrobot-v1", "MountainCarContinuous-v0", "Pendulum-v1"} <= set(ids["classic control"])
    assert {"InvertedPendulum-v4", "Reacher-v5"} <= set(ids["gymnasium MuJoCo"])
    assert "dm_control/cartpole-balance-v0" in ids["dm_control"]
    assert not any("CmuHumanoid" in i for i in ids["dm_control"])  # composer envs: their state is not writable
    assert "FrozenLake-v1" not in sum(ids.values(), [])


@pytest.mark.slow
def test_evaluate_on_a_bare_id_runs_and_states_its_defaults(repo, tmp_path, capsys):
    out = tmp_path / "card.json"
    rc = main(["evaluate", "--agent", str(repo / "agents/sac-invertedpendulum-v5"), "--task", "InvertedPendulum-v4",
               "--out", str(out), *TINY])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "roa-gym: note: InvertedPendulum-v4 given as a bare gymnasium id (no task file): the defaults of the " \
           "shipped task invertedpendulum-v5" in cap.err
    assert "Task defaults: InvertedPendulum-v4 given as a bare gymnasium id" in cap.out
    card = json.loads(out.read_text())
    assert card["env"]["id"] == "InvertedPendulum-v4" and card["env"]["task"] == "InvertedPendulum-v4"
    assert card["task"] == {"path": "", "sha256": ""}
    assert "shipped task invertedpendulum-v5" in card["env"]["spec"]["description"]
    assert card["env"]["spec"]["delta"] == 0.25 and card["estimates"][0]["horizon"] == 5
    assert card["return"]["mean"] > 0 and card["estimates"][0]["radius"] > 0


@pytest.mark.slow
def test_envs_lists_the_ids_that_work_bare(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == "| task | env id | obs | n | T | delta | grad | box | C |"
    bare = out[out.index("without a task file"):]
    assert "| gymnasium MuJoCo | set_state(qpos, qvel)" in bare and "InvertedPendulum-v4" in bare
    assert "dm_control/cartpole-swingup-v0" in bare and "Acrobot-v1" in bare


def test_an_evaluation_on_derived_defaults_carries_them_in_its_scorecard_and_rows():
    from roa_gym.evaluate import evaluate_agent
    from roa_gym.leaderboard import rows_from_scorecard
    from roa_gym.scorecard import Scorecard

    card = evaluate_agent(lambda obs: np.zeros((len(obs), 1), np.float32), "MountainCarContinuous-v0", horizon=5,
                          restarts=1, steps=1, n_check=0, episodes=1, progress=False)
    card = Scorecard.from_json(card.to_json())  # what a saved scorecard says
    assert card.env.id == card.env.task == "MountainCarContinuous-v0" and (card.task_path, card.task_sha256) == ("", "")
    assert card.env.spec["description"].startswith("MountainCarContinuous-v0 given as a bare gymnasium id (no task "
                                                   "file) with no shipped task or built-in spec: defaults derived")
    assert card.env.spec["equilibrium"] == [-0.5, 0.0] and card.env.spec["delta"] == 0.00495  # 0.01 (0.7^2 + 0.07^2)
    assert 0 < card.estimates[0].radius <= card.estimates[0].r_max
    (row,) = rows_from_scorecard(card)
    assert (row["task"], row["task_sha256"], row["env"]) == ("MountainCarContinuous-v0", "", "MountainCarContinuous-v0")
