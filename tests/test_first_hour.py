"""A newcomer's first hour: the mistakes a new user makes get an answer that names the fix.

Each test is one of the points a new user met on a fresh clone: a task without an agent, a typo in a task name, an
agent on a task it was not trained on, the leaderboard's default file.
"""

from __future__ import annotations

import json

from roa_gym.cli import DEFAULT_LEADERBOARD, main


def _error(capsys, argv: list[str]) -> str:
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors exit
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1  # one line
    return err[0]


def test_a_task_without_an_agent_is_refused_rather_than_given_the_yin_controller(capsys, tmp_path):
    line = _error(capsys, ["evaluate", "--task", "pendulum-v1", "--out", str(tmp_path / "c.json")])
    assert "expected --agent PATH for task 'pendulum-v1'" in line and "--agent none" in line
    assert not (tmp_path / "c.json").exists()
    line = _error(capsys, ["plot", "pendulum-v1", "--out", str(tmp_path / "s.png")])
    assert "expected --agent PATH for task 'pendulum-v1'" in line


def test_a_misspelt_task_gets_did_you_mean(capsys):
    line = _error(capsys, ["evaluate", "--task", "pendulm-v1"])
    assert "unknown task 'pendulm-v1'; did you mean 'pendulum-v1'?" in line


def test_an_agent_on_another_task_is_told_its_own(capsys, repo):
    line = _error(capsys, ["evaluate", "--task", "pendulum-v1", "--agent",
                           str(repo / "agents" / "rl-zoo" / "ppo" / "CartPole-v1_1"), "--quiet"])
    assert "observation space" in line and "--task CartPole-v1" in line


def test_the_leaderboard_commands_default_to_the_users_own_file(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert str(DEFAULT_LEADERBOARD).startswith("roa-gym-out")
    line = _error(capsys, ["leaderboard", "show"])
    assert f"'{DEFAULT_LEADERBOARD}' does not exist" in line and "--leaderboard evaluations/leaderboard.csv" in line
    # the user's rows land there, and show reads them back with no --leaderboard
    assert main(["evaluate", "--task", "cubic", "--agent", "none", "--episodes", "0", "--horizon", "5",
                 "--restarts", "1", "--steps", "1", "--n-check", "0", "--quiet",
                 "--leaderboard", str(DEFAULT_LEADERBOARD)]) == 0
    capsys.readouterr()
    assert main(["leaderboard", "show"]) == 0
    assert "cubic" in capsys.readouterr().out


def test_a_saddle_counterexample_says_why_its_rollout_does_not_fail(capsys, tmp_path, repo):
    """The zoo SAC's counterexample on pendulum-v1 is a saddle fixed point (it bounds r_hi): replayed, it drifts off
    and settles. The command looks beside it for a failing start, and says what it found, not "another
    checkpoint, or a stochastic env?"."""
    folder = repo / "evaluations" / "scorecards" / "zoo-pendulum"
    cards = sorted(folder.glob("sac-Pendulum-v1_1__pendulum-v1__*.json"))
    card = next(c for c in cards if json.loads(c.read_text())["estimates"][0]["config"]["horizon"] == 100)  # T = 100
    assert main(["plot", "counterexample", "--scorecard", str(card), "--out", str(tmp_path / "cx.png")]) == 0
    err = capsys.readouterr().err
    assert "x0* is a saddle fixed point" in err and "another checkpoint" not in err
    assert (tmp_path / "cx.png").is_file()
