"""The ``roa-gym`` command end to end, as a user runs it: real agents and real envs, with small budgets. Bad input:
one line on stderr, exit status 2, nothing written.

Most runs call :func:`roa_gym.cli.main` (what the console script calls) in this process, through the ``cli``
fixture: a fresh interpreter would only add the import of torch, SB3 and gymnasium to each run. A subprocess is kept
where the test needs one: a run killed with SIGKILL, and one bad input as a user runs it (the same line, and no
warning or traceback printed on the way)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Run, run_main

from roa_gym.leaderboard import COLUMNS, Leaderboard
from roa_gym.scorecard import Scorecard

REPO = Path(__file__).resolve().parents[1]
SAC = str(REPO / "agents/rl-zoo/sac/Pendulum-v1_1")
A2C = str(REPO / "agents/rl-zoo/a2c/Pendulum-v1_1")
TINY = ["--horizon", "40", "--delta", "0.05", "--restarts", "1", "--steps", "2", "--rtol", "0.1", "--n-check", "20",
        "--episodes", "2"]


def roa_gym(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    exe = shutil.which("roa-gym")
    cmd = [exe] if exe else [sys.executable, "-m", "roa_gym.cli"]
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    env.pop("ROA_GYM_DEBUG", None)
    return subprocess.run([*cmd, *args], cwd=cwd or REPO, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture
def cli(capsys, monkeypatch):
    """``cli(*ARGS, cwd=...)``: ``roa-gym ARGS`` through ``main()`` in this process, in the folder ``cwd`` (the
    checkout by default, as :func:`roa_gym` runs it), without ``ROA_GYM_DEBUG``: a :class:`Run` like the
    subprocess's (argparse's errors exit with status 2)."""
    monkeypatch.delenv("ROA_GYM_DEBUG", raising=False)

    def run(*args: str, cwd: Path | None = None) -> Run:
        monkeypatch.chdir(cwd or REPO)
        return run_main(args, capsys)

    return run


@pytest.mark.slow
def test_envs_lists_the_tasks(cli):
    r = cli("envs")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "| task | env id | obs | n | T | delta | grad | box | C |"
    assert "theta in [-3.14, 3.14] rad, theta_dot in [-8, 8] rad/s | box to unit cube |" in r.stdout
    assert "| pendulum-v1 | Pendulum-v1 | state | 2 | 200 | 0.01 |" in r.stdout
    assert any(line.startswith("| pendulum-yin-pixels | roa_gym/YinPendulumPixels-v0 | pixels") for line in lines)


@pytest.mark.slow
def test_evaluate_with_no_options_runs_the_default_job(tmp_path, cli):
    r = cli("evaluate", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert out.startswith("## Scorecard: ")
    assert " on pendulum-yin-state" in out.splitlines()[0]
    assert "| l2 | spec | 500 | 0.1 | autodiff |" in out and "| linf | spec | 500 | 0.1 | autodiff |" in out
    saved = list((tmp_path / "roa-gym-out" / "scorecards").glob("*.json"))
    assert len(saved) == 1
    card = Scorecard.load(saved[0])
    assert card.env.task == "pendulum-yin-state" and card.returns.episodes == 10
    l2 = card.estimates[0]
    assert 1.0 < l2.radius < 1.3  # the Yin controller's l2 radius at T=500 (Havens et al. 2022 report ~1.16)


@pytest.mark.slow
def test_evaluate_a_zoo_agent_into_a_leaderboard(tmp_path, cli):
    lb, out = tmp_path / "lb.csv", tmp_path / "card.json"
    # below TINY (the later flags win): the rows and the card are the subject here, not the estimate's value
    args = ["evaluate", "--agent", SAC, "--task", "pendulum-v1", "--norm", "2", "inf", *TINY, "--horizon", "20",
            "--n-check", "0", "--episodes", "1", "--out", str(out), "--leaderboard", str(lb), "--quiet"]
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    assert "## Scorecard: sac/Pendulum-v1_1 on pendulum-v1" in r.stdout
    card = Scorecard.load(out)
    assert [e.norm_label for e in card.estimates] == ["2", "inf"] and card.estimates[0].grad == "fd-forward"
    rows = Leaderboard(lb).rows()
    assert len(rows) == 2 and {r["norm"] for r in rows} == {"2", "inf"}
    assert rows[0]["agent_sha256"] == card.agent.sha256 and rows[0]["task"] == "pendulum-v1"
    # the same key again: the rows are replaced, not duplicated (--overwrite for the existing --out)
    r = cli(*args, "--overwrite", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["agent"]["algorithm"] == card.agent.algorithm
    again = Leaderboard(lb).rows()
    assert len(again) == 2 and [a["key"] for a in again] == [b["key"] for b in rows]


@pytest.fixture
def csvs(tmp_path):
    good = tmp_path / "good.csv"
    Leaderboard(good).upsert([{"agent": "x", "agent_sha256": "ab", "task": "pendulum-v1", "norm": "2", "T": 40,
                               "delta": 0.05, "radius": 0.5, "r_lo": 0.5, "r_hi": 0.51, "seed": 0}])
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("name,score\nfoo,1\n")
    return good, wrong


BAD = {
    "missing agent": (["--agent", "agents/no-such-agent.zip"], "expected --agent to be an existing"),
    "unknown task": (["--task", "no-such-task"], "no-such-task"),
    "horizon 0": (["--horizon", "0"], "expected --horizon T >= 1 (an integer), actual value: '0'"),
    "delta -1": (["--delta", "-1"], "expected --delta > 0, actual value: '-1'"),
    "delta nan": (["--delta", "nan"], "expected --delta > 0, actual value: 'nan'"),
    "restarts -2": (["--restarts", "-2"], "expected --restarts >= 0"),
    "norm 3": (["--norm", "3"], "expected a norm in {1, 2, inf}, actual value: '3'"),
    "scale": (["--scale", "1,2,3"], "expected --scale 'spec', 'identity' or 2 comma-separated"),
    "autodiff impossible": (["--agent", str(REPO / "agents/rl-zoo/dqn/CartPole-v1_1"), "--task", "cartpole-v1",
                             "--grad", "autodiff"], "use --grad fd-forward or fd-central"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_writes_nothing(case, csvs, tmp_path, monkeypatch, capsys):
    """Each bad input's message, through main() in this process; the first case also as a user runs it (a
    subprocess: the same exit status and the same one line, and no warning or traceback printed on the way)."""
    good, _ = csvs
    before = good.read_bytes()
    args, msg = BAD[case]
    out = tmp_path / "out.json"
    argv = ["evaluate", *args, "--leaderboard", str(good), "--out", str(out), "--quiet"]
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ROA_GYM_DEBUG", raising=False)
    runs = [run_main(argv, capsys)]
    if case == next(iter(BAD)):
        runs.append(roa_gym(*argv, cwd=tmp_path))
    for r in runs:
        assert r.returncode == 2, (r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        assert lines[0].startswith("roa-gym evaluate: error: ") and msg in lines[0], lines[0]
        assert r.stdout == ""
        assert good.read_bytes() == before and not out.exists() and not (tmp_path / "roa-gym-out").exists()


@pytest.mark.slow
def test_wrong_schema_csv_is_refused_untouched_everywhere(csvs, tmp_path, cli):
    _, wrong = csvs
    before = wrong.read_bytes()
    suite = _write_suite(tmp_path, seeds=[0], leaderboard=wrong)
    for args in (["evaluate", "--agent", SAC, "--task", "pendulum-v1", *TINY, "--leaderboard", str(wrong)],
                 ["leaderboard", "show", "--leaderboard", str(wrong)],
                 ["leaderboard", "plot", "--leaderboard", str(wrong), "--out", str(tmp_path / "f")],
                 ["leaderboard", "run", str(suite)]):
        r = cli(*args, "--quiet", cwd=tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        line, = r.stderr.strip().splitlines()
        assert "expected a roa_gym leaderboard CSV with header agent,algo,env,obs" in line
        assert "'name,score'" in line and "left untouched" in line
        assert wrong.read_bytes() == before
    assert not (tmp_path / "f").exists() and not (tmp_path / "roa-gym-out").exists()


def _write_suite(tmp_path: Path, *, seeds, leaderboard: Path, extra_agent: bool = False, n_check: int = 20) -> Path:
    agents = '[[agents]]\npath = "roa_gym.cli:yin_nn_controller"\ntask = "pendulum-yin-state"\n'
    if extra_agent:
        agents += f'\n[[agents]]\npath = "{A2C}"\ntask = "pendulum-v1"\n'
    text = f"""
[suite]
name = "tiny"
root = "{REPO}"
leaderboard = "{leaderboard}"
scorecards = "{tmp_path / 'scorecards'}"
figures = "{tmp_path / 'figures'}"

[protocol]
episodes = 2
seeds = {seeds}
restarts = 1
steps = 3
rtol = 0.05
n_check = {n_check}
horizon = 60
delta = 0.1

{agents}
[[settings]]
norm = ["2"]
"""
    p = tmp_path / "suite.toml"
    p.write_text(text)
    return p


@pytest.mark.slow
def test_leaderboard_run_show_plot_and_resume(tmp_path, cli):
    lb = tmp_path / "lb.csv"
    suite = _write_suite(tmp_path, seeds=[0], leaderboard=lb, extra_agent=True)
    r = cli("leaderboard", "run", str(suite), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "2 jobs; 0 done before, 2 evaluated now, 0 remaining" in r.stdout
    assert (tmp_path / "figures" / "lb-radius.png").is_file()
    rows = Leaderboard(lb).rows()
    assert {row["agent"] for row in rows} == {"yin_nn_controller", "a2c/Pendulum-v1_1"}
    for row in rows:
        assert (REPO / row["scorecard"]).is_file() or Path(row["scorecard"]).is_file()
    # resume: nothing left to do
    r = cli("leaderboard", "run", str(suite), "--quiet", "--figures", "none")
    assert r.returncode == 0 and "2 done before, 0 evaluated now" in r.stdout, r.stderr
    assert Leaderboard(lb).rows() == rows

    r = cli("leaderboard", "show", "--leaderboard", str(lb), "--sort", "radius")
    assert r.returncode == 0, r.stderr
    head = r.stdout.splitlines()[0].split()
    assert head[:4] == ["rank", "agent", "algo", "task"] and "yin_nn_controller" in r.stdout
    r = cli("leaderboard", "show", "--leaderboard", str(lb), "--markdown")
    assert r.stdout.startswith("Protocol: T = 60; delta = 0.1") and "seeds = 0" in r.stdout
    assert "| rank | agent | algo | task | norm | T | delta | grad | radius | [r_lo, r_hi] |" in r.stdout
    r = cli("leaderboard", "plot", "--leaderboard", str(lb), "--out", str(tmp_path / "figs"))
    assert r.returncode == 0, r.stderr
    made = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert made == ["lb-radius-vs-return.png", "lb-radius.png"]


@pytest.mark.slow
def test_killed_leaderboard_run_leaves_a_valid_csv_and_resumes(tmp_path, cli):
    lb = tmp_path / "lb.csv"
    seeds = list(range(4))  # killed at 2 rows (each job takes seconds, the poll 50 ms): 2 left for the resume
    suite = _write_suite(tmp_path, seeds=seeds, leaderboard=lb, n_check=300)
    exe = shutil.which("roa-gym")
    cmd = [exe] if exe else [sys.executable, "-m", "roa_gym.cli"]
    proc = subprocess.Popen([*cmd, "leaderboard", "run", str(suite), "--quiet", "--figures", "none"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            if lb.exists() and len(Leaderboard(lb).rows()) >= 2:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    rows = Leaderboard(lb).rows()  # parses: the header and every row are whole
    assert 2 <= len(rows) < len(seeds), f"{len(rows)} rows when killed"
    with open(lb) as f:
        assert f.readline().rstrip("\n").split(",") == list(COLUMNS)
    r = cli("leaderboard", "run", str(suite), "--quiet", "--figures", "none")  # the resume: in this process
    assert r.returncode == 0, r.stderr
    assert f"{len(seeds)} jobs; {len(rows)} done before, {len(seeds) - len(rows)} evaluated now" in r.stdout
    after = Leaderboard(lb).rows()
    assert len(after) == len(seeds) and len({a["key"] for a in after}) == len(seeds)
    assert after[:len(rows)] == rows  # finished rows were not redone
    assert sorted(int(a["seed"]) for a in after) == seeds


@pytest.mark.slow
def test_plot_slice_and_convergence(tmp_path, cli):
    out = tmp_path / "slice.png"
    r = cli("plot", "pendulum-v1", "--agent", SAC, *TINY[:-2], "--resolution", "15", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "grid truth: 225 states" in r.stdout and out.is_file()
    out = tmp_path / "conv.png"
    r = cli("plot", "convergence", "--horizons", "20", "50", "--steps", "3", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith("boundary T=20") and out.is_file()
    out = tmp_path / "conv-agent.png"  # any task and agent (at 1.1 x a quick estimate's radius)
    # the shipped task file at T = 100, not the spec's 500: the quick estimate runs at the task's T (the plot's
    # --horizons are the curves'), so 1/5 of its rollout steps; the same agent, the same path through the CLI
    task = tmp_path / "pendulum-yin-state.toml"
    task.write_text((REPO / "envs/pendulum-yin-state.toml").read_text() + "\n[spec]\nhorizon = 100\n")
    r = cli("plot", "convergence", "--task", str(task), "--agent",
            str(REPO / "agents/yin-nn-controller"), "--horizons", "50", "--steps", "3", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith("boundary T=50") and out.is_file()


@pytest.mark.slow
def test_check_env_and_train_are_wired(tmp_path, cli):
    r = cli("check-env", "pendulum-v1", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "all checks passed" in r.stdout
    r = cli("check-env", "no-such-task")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = cli("train", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("roa-gym train: error: ")


@pytest.mark.slow
def test_evaluate_with_search_scale_adds_the_searched_scaling(tmp_path, cli):
    out = tmp_path / "c.json"
    # the smallest search (C = I and one candidate) at a short horizon: the searched C is appended and used either way
    r = cli("evaluate", "--agent", "none", "--task", "cubic", "--search-scale", "2", "--n-check", "0",
            "--restarts", "1", "--steps", "3", "--horizon", "30", "--episodes", "0", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    card = Scorecard.load(out)
    assert [sc is None for sc in card.scales] == [True, False]  # the spec's C, then the searched one
    c = np.asarray(card.scales[1])
    assert c.shape == (2,) and np.prod(c) == pytest.approx(1.0)  # a diagonal with geometric mean 1
    assert card.estimates[1].C == ((c[0], 0.0), (0.0, c[1]))
    bad = cli("evaluate", "--agent", "none", "--task", "cubic", "--search-scale", "1", "--out",
              str(tmp_path / "d.json"))
    assert bad.returncode == 2 and "--search-scale" in bad.stderr and not (tmp_path / "d.json").exists()


@pytest.mark.slow
def test_evaluate_names_the_agent_as_asked_and_a_bundle_by_its_card(tmp_path, cli):
    lb = tmp_path / "lb.csv"
    r = cli("evaluate", "--agent", "agents/rl-zoo/sac/Pendulum-v1_1", "--task", "pendulum-v1", "--name",
            "my-sac", "--horizon", "5", "--n-check", "0", "--restarts", "0", "--steps", "1", "--episodes", "1",
            "--norm", "2", "--out", str(tmp_path / "c.json"), "--leaderboard", str(lb), "--quiet")
    assert r.returncode == 0, r.stderr
    assert Scorecard.load(tmp_path / "c.json").agent.name == "my-sac"
    assert [row["agent"] for row in Leaderboard(lb).rows()] == ["my-sac"]
    from roa_gym.evaluate import plan_evaluation

    assert plan_evaluation("agents/yin-nn-controller", "pendulum-yin-state", episodes=0).info.name == \
        "yin-nn-controller"
    with pytest.raises(ValueError, match="one-line agent name"):
        plan_evaluation(None, "cubic", episodes=0, name="a\nb")


DATA = Path(__file__).resolve().parent / "data"


def _main(*args: str) -> int:
    from roa_gym.cli import main

    return main(list(args))


@pytest.mark.slow
def test_evaluate_with_a_suites_protocol_lands_on_the_suites_rows(tmp_path, monkeypatch, capsys, repo):
    from roa_gym.suites import SuiteJob, _job_plan, protocol_cells

    monkeypatch.syspath_prepend(str(DATA))
    monkeypatch.chdir(tmp_path)
    suite = repo / "evaluations" / "suites" / "zoo-pendulum.toml"
    lb = tmp_path / "lb.csv"
    agent = "pendulum_agents:constant_torque"
    rc = _main("evaluate", "--agent", agent, "--task", "pendulum-v1", "--protocol", str(suite), "--leaderboard",
               str(lb), "--quiet")
    assert rc == 0, capsys.readouterr().err
    rows = Leaderboard(lb).rows()
    # the rows a suite job for this agent would write: same keys, so the same leaderboard rows
    cells, tasks = protocol_cells(suite)
    assert tasks == ["pendulum-v1"] and len(cells) == 3
    want = []
    for cell in cells:
        job = SuiteJob(agent=agent, task="pendulum-v1", settings={k: v for k, v in cell.items() if k != "seeds"},
                       seed=0)
        want += _job_plan(job, repo, {}).row_keys()
    assert sorted(r["key"] for r in rows) == sorted(want) and len(rows) == 5
    # ... and every key field but the agent equals a shipped row of the same cell
    fields = ["task", "task_sha256", "norm", "scale", "T", "delta", "grad", "update", "restarts", "steps", "rtol",
              "eps", "seed", "episodes", "settings"]
    shipped = {tuple(r[f] for f in fields) for r in Leaderboard(repo / "evaluations" / "leaderboard.csv").rows()}
    assert {tuple(r[f] for f in fields) for r in rows} <= shipped
    assert {(r["T"], r["grad"], r["norm"]) for r in rows} == {("60", "autodiff", "2"), ("60", "autodiff", "inf"),
                                                              ("100", "autodiff", "2"), ("100", "autodiff", "inf"),
                                                              ("60", "fd-forward", "2")}
    assert all(r["episodes"] == "10" and "n_check=1000" in r["settings"] for r in rows)


def test_explicit_settings_override_the_protocol(repo):
    from roa_gym.evaluate import plan_evaluation
    from roa_gym.suites import protocol_cells

    cells, _ = protocol_cells(repo / "evaluations" / "suites" / "zoo-pendulum.toml")
    plan = plan_evaluation("agents/rl-zoo/sac/Pendulum-v1_1", "pendulum-v1", protocol=cells[0], episodes=2,
                           restarts=1, norms=["inf"])
    assert (plan.episodes, plan.settings["restarts"], plan.settings["norms"]) == (2, 1, ["inf"])
    assert (plan.settings["horizon"], plan.settings["delta"], plan.settings["steps"], plan.grad) == (60, 0.05, 20,
                                                                                                     "autodiff")
    # the task's defaults where neither says: pendulum-v1's own T = 200, delta = 0.01, fd-forward
    plain = plan_evaluation("agents/rl-zoo/sac/Pendulum-v1_1", "pendulum-v1")
    assert (plain.settings["horizon"], plain.settings["delta"]) == (200, 0.01)
    with pytest.raises(ValueError, match="unknown key 'horizn' in protocol.*did you mean 'horizon'"):
        plan_evaluation("agents/rl-zoo/sac/Pendulum-v1_1", "pendulum-v1", protocol={"horizn": 5})
    with pytest.raises(ValueError, match=r"expected one seed in a protocol cell, actual value: seeds = \[0, 1\]"):
        plan_evaluation("agents/rl-zoo/sac/Pendulum-v1_1", "pendulum-v1", protocol={"seeds": [0, 1]})


def test_evaluate_checks_a_new_task_and_stops_on_a_stale_env(tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(DATA))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ROA_GYM_CACHE_DIR", str(tmp_path / "cache"))
    lb = tmp_path / "lb.csv"
    common = ["evaluate", "--agent", "stale_env:zero_action", "--task", str(DATA / "stale.toml"), "--episodes", "1",
              "--restarts", "0", "--steps", "2", "--n-check", "10", "--leaderboard", str(lb), "--quiet"]
    assert _main(*common) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("roa-gym evaluate: error: expected task 'stale' to pass the env check before an "
                          "evaluation, actual value: check 'fresh_observation' failed (and 1 more): expected different "
                          "observations at two different states")
    assert "fix: the observation was not recomputed after writing the state" in err
    assert "--skip-env-check" in err and "roa-gym check-env stale" in err
    assert not lb.exists() and not (tmp_path / "cache" / "env-checks").exists()  # a failure is not cached
    # --skip-env-check runs it, and the scorecard says so
    out = tmp_path / "card.json"
    assert _main(*common, "--skip-env-check", "--out", str(out)) == 0
    captured = capsys.readouterr()
    assert "env check: SKIPPED (--skip-env-check)" in captured.out
    assert "--skip-env-check: the reset-to-state of task 'stale' is not verified" in captured.err
    assert Scorecard.load(out).env_check == "skipped" and len(Leaderboard(lb).rows()) == 1


def test_evaluate_caches_a_passed_env_check(tmp_path, monkeypatch, capsys):
    from roa_gym.check_env import cache_dir, task_check_key
    from roa_gym.tasks import load_task

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ROA_GYM_CACHE_DIR", str(tmp_path / "cache"))
    assert cache_dir() == tmp_path / "cache"
    args = ["evaluate", "--task", "cubic", "--agent", "none", "--episodes", "0", "--restarts", "0", "--steps", "2",
            "--n-check", "0", "--horizon", "20"]
    assert _main(*args, "--out", str(tmp_path / "a.json")) == 0
    err = capsys.readouterr().err
    assert "task cubic has not been checked here before: running the quick env checks" in err
    assert "env check: check-env cubic (roa_gym/Cubic-v0): all checks passed" in err
    key = task_check_key(load_task("cubic"))
    assert (tmp_path / "cache" / "env-checks" / f"{key}.json").is_file()
    assert Scorecard.load(tmp_path / "a.json").env_check == "passed"
    assert _main(*args, "--out", str(tmp_path / "b.json")) == 0
    assert "has not been checked" not in capsys.readouterr().err
    assert Scorecard.load(tmp_path / "b.json").env_check == "passed (cached)"
    # another task file (or override) is another key: checked again
    assert task_check_key(load_task("cubic:n=3")) != key
    full = load_task("cartpole-double-state-r4")
    assert task_check_key(load_task("cartpole-double-state-r4", keys=["position"])) != task_check_key(full)
    monkeypatch.delenv("ROA_GYM_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "roa_gym"
