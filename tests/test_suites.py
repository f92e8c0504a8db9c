"""The serial suite runner: "done?" from keys alone (no policy loaded), the cheap keys equal to the plan's."""

from __future__ import annotations

from pathlib import Path

import pytest

import roa_gym.evaluate
import roa_gym.policies
from roa_gym.evaluate import describe_agent, identify_agent, plan_evaluation
from roa_gym.leaderboard import Leaderboard
from roa_gym.suites import SuiteJob, _job_keys, load_suite, run_suite

ROOT = Path(__file__).resolve().parents[1]

SUITE = """
[suite]
name = "cheap-done"
root = "{root}"
leaderboard = "{out}/lb.csv"
scorecards = "{out}/cards"
figures = "none"

[protocol]
episodes = 0
seeds = [0]
restarts = 1
steps = 2
rtol = 0.1
n_check = 0
invariant = false
horizon = 20

[[agents]]
path = "agents/yin-nn-controller"
task = "pendulum-yin-state"

[[agents]]
path = "agents/rl-zoo/sac/Pendulum-v1_1"
task = "pendulum-v1"

[[settings]]
grad = "fd-forward"
n_envs = 4

[[settings]]
grad = "autodiff"
"""


@pytest.fixture
def count_loads(monkeypatch):
    """Counts load_policy calls (the real one runs)."""
    calls = []
    real = roa_gym.policies.load_policy

    def counting(source, *a, **kw):
        calls.append(source)
        return real(source, *a, **kw)

    monkeypatch.setattr(roa_gym.policies, "load_policy", counting)
    monkeypatch.setattr(roa_gym.evaluate, "load_policy", counting)  # evaluate's own name for it
    return calls


@pytest.mark.slow
def test_finished_jobs_are_skipped_without_loading_a_policy(tmp_path, count_loads):
    suite_file = tmp_path / "suite.toml"
    suite_file.write_text(SUITE.format(root=ROOT.as_posix(), out=tmp_path.as_posix()))
    first = run_suite(load_suite(suite_file))
    assert "4 evaluated now" in first
    assert len(count_loads) == 4  # one load per job run, no second planning pass
    assert len(Leaderboard(tmp_path / "lb.csv").rows()) == 4
    count_loads.clear()
    again = run_suite(load_suite(suite_file))
    assert "4 done before, 0 evaluated now" in again
    assert count_loads == []


@pytest.mark.parametrize("agent, task", [
    ("agents/yin-nn-controller", "pendulum-yin-state"),                 # TorchScript bundle
    ("agents/sac-pendulum-yin-state", "pendulum-yin-state"),            # SB3 bundle
    ("agents/sac-pendulum-yin-state/model.zip", "pendulum-yin-state"),  # a plain SB3 zip
    ("agents/rl-zoo/ppo/Pendulum-v1_1", "pendulum-v1"),                 # rl-zoo run folder
    ("agents/rl-zoo/ppo/Pendulum-v1_1/Pendulum-v1.zip", "pendulum-v1"),  # its zip
    ("agents/rl-zoo/dqn/CartPole-v1_1", "cartpole-v1"),                 # discrete: fd whatever is asked
])
def test_cheap_identity_and_keys_equal_the_loaded_plans(agent, task):
    src = str(ROOT / agent)
    plan = plan_evaluation(src, task, norms=["2", "inf"], episodes=0, grad="fd-forward", horizon=30)
    cheap, loaded = identify_agent(src), describe_agent(src, plan.policy)
    assert (cheap.name, cheap.sha256, cheap.path) == (loaded.name, loaded.sha256, loaded.path)
    assert cheap.sha256  # every one of these has a checkpoint file
    job = SuiteJob(agent=agent, task=task, settings={"norm": ["2", "inf"], "episodes": 0, "grad": "fd-forward",
                                                     "horizon": 30}, seed=0)
    assert _job_keys(job, ROOT, {}) == plan.row_keys()


def test_an_unset_gradient_mode_is_cheap_only_where_no_torch_model_exists(tmp_path):
    for name in ("pendulum-v1", "invertedpendulum-v5"):  # the shipped files set grad: these copies don't
        text = (ROOT / "envs" / f"{name}.toml").read_text()
        (tmp_path / f"{name}.toml").write_text("\n".join(x for x in text.splitlines() if not x.startswith("grad")))
    depends = SuiteJob(agent="agents/rl-zoo/ppo/Pendulum-v1_1", task=str(tmp_path / "pendulum-v1.toml"),
                       settings={"episodes": 0}, seed=0)
    fd_only = SuiteJob(agent="agents/rl-zoo/dqn/CartPole-v1_1", task=str(tmp_path / "invertedpendulum-v5.toml"),
                       settings={"episodes": 0}, seed=0)
    assert _job_keys(depends, ROOT, {}) is None  # autodiff iff the loaded policy is differentiable
    keys = _job_keys(fd_only, ROOT, {})
    assert keys is not None and len(keys) == 1
    explicit = SuiteJob(agent=fd_only.agent, task=fd_only.task, settings={"episodes": 0, "grad": "fd-forward"}, seed=0)
    assert _job_keys(explicit, ROOT, {}) == keys  # unset resolved to fd-forward: the same rows


def test_a_settings_entry_with_tasks_applies_to_those_tasks_only(tmp_path):
    suite_file = tmp_path / "suite.toml"
    suite_file.write_text(f"""
[suite]
root = "{ROOT.as_posix()}"
leaderboard = "{tmp_path.as_posix()}/lb.csv"

[[agents]]
path = "agents/rl-zoo/ppo/CartPole-v1_1"
task = "cartpole-v1"

[[agents]]
path = "agents/rl-zoo/ppo/Pendulum-v1_1"
task = "pendulum-v1"

[[settings]]
horizon = 50

[[settings]]
tasks = ["cartpole-v1"]
criterion = "survival"
""")
    jobs = load_suite(suite_file).jobs
    assert sorted((j.task, j.settings.get("criterion", "terminal")) for j in jobs) == [
        ("cartpole-v1", "survival"), ("cartpole-v1", "terminal"), ("pendulum-v1", "terminal")]
    bad = tmp_path / "bad.toml"
    bad.write_text(suite_file.read_text().replace('tasks = ["cartpole-v1"]', 'tasks = "cartpole-v1"'))
    from roa_gym.errors import LeaderboardError

    with pytest.raises(LeaderboardError, match="to be a list of task names"):
        load_suite(bad)


def test_a_glob_finds_the_same_bundles_relative_or_absolute_and_one_that_finds_none_is_an_error(tmp_path):
    """An absolute pattern (pathlib globs relative ones only) and a pattern that finds no bundle: a shipped suite copied
    elsewhere found none under its new root, and ran without those agents, silently."""
    from roa_gym.errors import LeaderboardError

    def jobs(pattern: str, root: Path = ROOT) -> list[tuple[str, str]]:
        f = tmp_path / "suite.toml"
        f.write_text(f'[suite]\nroot = "{root.as_posix()}"\nleaderboard = "{tmp_path.as_posix()}/lb.csv"\n\n'
                     f'[[agents]]\nglob = "{pattern}"\n')
        return sorted((j.agent, j.task) for j in load_suite(f).jobs)

    relative = jobs("agents/sac-inverted*")
    assert relative and {t for _, t in relative} == {"invertedpendulum-v5", "inverteddoublependulum-v5"}
    assert jobs((ROOT / "agents").as_posix() + "/sac-inverted*") == relative
    with pytest.raises(LeaderboardError, match=r"expected glob 'agents/sac-inverted\*' .* to match agent bundle "
                                               r"folders .* actual: 0 match\(es\).*set root = "):
        jobs("agents/sac-inverted*", root=tmp_path)
    with pytest.raises(LeaderboardError, match=r"to match agent bundle folders \(each with an agent.toml\), actual: 0 "
                                               r"match\(es\), none a bundle; fix the pattern$"):
        jobs(tmp_path.as_posix() + "/nothing*")
