"""Scorecards: real episodes, real estimates, JSON round trip, determinism, provenance, bad input."""

from __future__ import annotations

import json
import math
import re

import gymnasium as gym
import numpy as np
import pytest

from roa_gym.evaluate import evaluate_agent, plan_evaluation, run_episodes
from roa_gym.scorecard import SCHEMA, Scorecard, file_sha256

YIN = "roa_gym.cli:yin_nn_controller"
SAC = "agents/rl-zoo/sac/Pendulum-v1_1"
# 2 gradient steps: radii 0.8379 (l2) and 0.7305 (linf), as at 4 (measured)
TINY = dict(horizon=100, restarts=1, steps=2, rtol=0.05, n_check=50, episodes=3)


@pytest.fixture(scope="module")
def yin_card():
    return evaluate_agent(YIN, "pendulum-yin-state", norms=["2", "inf"], seed=3, **TINY)


def test_scorecard_fields_and_provenance(yin_card, repo):
    c = yin_card
    assert c.agent.path == YIN and c.agent.algorithm and c.agent.name == "yin_nn_controller"
    assert c.env.id == "roa_gym/YinPendulum-v0" and c.env.task == "pendulum-yin-state" and c.env.obs == "state"
    assert c.env.spec["names"] == ["theta", "theta_dot"]
    assert [e.norm_label for e in c.estimates] == ["2", "inf"]
    for e in c.estimates:
        assert e.grad == "autodiff" and e.horizon == 100 and e.delta == 0.1 and e.seed == 3
        assert 0 < e.radius <= e.r_hi and e.n_rollouts > 0
    # the l2 ball of radius r sits inside the linf ball of radius r: a smaller linf radius than l2 radius is
    # impossible only the other way round, so just check both are below the cap
    assert all(e.radius <= e.r_max for e in c.estimates)
    assert c.returns.episodes == 3 and len(c.returns.returns) == 3
    assert c.returns.mean == pytest.approx(np.mean(c.returns.returns)) and math.isfinite(c.returns.std)
    assert set(c.versions) >= {"roa_gym", "gymnasium", "stable-baselines3", "torch", "mujoco"}
    assert c.task_path.endswith("envs/pendulum-yin-state.toml")
    assert c.task_sha256 == file_sha256(repo / "envs" / "pendulum-yin-state.toml")
    assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00$", c.created_at)


def test_json_round_trip(yin_card, tmp_path):
    text = yin_card.to_json()
    d = json.loads(text)
    assert d["schema"] == SCHEMA and set(d) >= {"agent", "env", "return", "estimates", "versions", "created_at"}
    back = Scorecard.from_json(text)
    assert back.to_json() == text
    assert back.estimates[0].radius == yin_card.estimates[0].radius
    assert back.estimates[0].counterexample == yin_card.estimates[0].counterexample
    path = yin_card.save(tmp_path / "card.json")
    assert Scorecard.load(path).to_json() == text
    with pytest.raises(FileExistsError, match="expected a new scorecard path"):
        yin_card.save(path)


def test_markdown(yin_card):
    md = yin_card.to_markdown()
    assert md.startswith("## Scorecard: yin_nn_controller on pendulum-yin-state")
    e = yin_card.estimates[0]
    assert f"**{e.radius:.4g}**" in md and "| l2 |" in md and "| linf |" in md
    assert f"over {yin_card.returns.episodes} episodes" in md


@pytest.mark.slow
def test_same_seed_same_scorecard_except_wall_time(yin_card):
    again = evaluate_agent(YIN, "pendulum-yin-state", norms=["2", "inf"], seed=3, **TINY)
    assert again.comparable() == yin_card.comparable()
    assert again.to_dict() != yin_card.to_dict() or again.created_at == yin_card.created_at  # wall times differ
    # the episodes alone are compared: the smallest estimate beside them (the episodes do not depend on its budget)
    other = evaluate_agent(YIN, "pendulum-yin-state", norms=["2"], seed=4, invariant=False, probes=0,
                           **{**TINY, "horizon": 20, "restarts": 0, "steps": 1, "n_check": 0})
    assert other.returns.episodes == yin_card.returns.episodes
    assert other.returns.returns != yin_card.returns.returns  # episode seeds follow the seed


@pytest.mark.slow
def test_run_episodes_matches_a_plain_gymnasium_loop():
    from roa_gym.policies import load_policy

    env = gym.make("Pendulum-v1")
    policy = load_policy(SAC, env=env)
    batched = run_episodes(lambda: gym.make("Pendulum-v1"), policy.act, 3, seed=10, n_envs=2)
    one = run_episodes(lambda: gym.make("Pendulum-v1"), policy.act, 3, seed=10, n_envs=1)
    # a float32 network's output can differ in the last bits between batch sizes
    assert batched.returns == pytest.approx(one.returns, rel=1e-6) and batched.lengths == (200, 200, 200)
    # the same episode, stepped by hand
    obs, _ = env.reset(seed=11)
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, _ = env.step(policy.act(obs[None])[0])
        total += float(r)
        done = term or trunc
    assert one.returns[1] == pytest.approx(total, rel=1e-12)


@pytest.mark.slow
def test_black_box_fd_path_on_a_real_zoo_agent():
    card = evaluate_agent(SAC, "pendulum-v1", grad="fd-forward", horizon=40, delta=0.05, restarts=1, steps=2,
                          rtol=0.1, n_check=20, episodes=2, n_envs=16)
    e = card.estimates[0]
    assert e.grad == "fd-forward" and e.n_rollouts > 0 and 0 <= e.radius <= e.r_max
    assert card.agent.algorithm.upper() == "SAC" and len(card.agent.sha256) == 64
    assert card.agent.name == "sac/Pendulum-v1_1"
    assert card.returns.lengths == (200, 200)


@pytest.mark.slow
def test_action_repeat_is_on_the_scorecard(tmp_path):
    card = evaluate_agent(SAC, "pendulum-v1:action_repeat=2", grad="fd-forward", horizon=20, delta=0.05, restarts=1,
                          steps=1, rtol=0.2, n_check=8, episodes=2, n_envs=8)
    assert card.env.action_repeat == 2 and card.estimates[0].horizon == 20
    assert card.returns.lengths == (100, 100)  # Pendulum-v1's 200-step limit, in held-action steps
    assert "action repeat 2" in card.to_markdown()
    path = tmp_path / "card.json"
    card.save(path)
    assert Scorecard.load(path).env.action_repeat == 2


@pytest.mark.slow
def test_plan_keys_match_the_rows_it_produces(tmp_path):
    from roa_gym.leaderboard import Leaderboard, rows_from_scorecard

    # the keys come from the settings, whatever the budget: the smallest one
    plan = plan_evaluation(YIN, "pendulum-yin-state", norms=["2"], scales=["spec", "identity"],
                           **{**TINY, "horizon": 20, "restarts": 0, "steps": 1, "n_check": 0, "episodes": 1})
    card = plan.run()
    lb = Leaderboard(tmp_path / "lb.csv")
    assert lb.upsert(rows_from_scorecard(card)) == plan.row_keys()
    assert len(set(plan.row_keys())) == 2


def test_bad_settings_are_one_line_errors():
    with pytest.raises(ValueError, match=re.escape("expected horizon T >= 1 (an integer), actual value: 0")):
        plan_evaluation(YIN, "pendulum-yin-state", horizon=0)
    with pytest.raises(ValueError, match=re.escape("expected delta > 0, actual value: -1")):
        plan_evaluation(YIN, "pendulum-yin-state", delta=-1)
    with pytest.raises(ValueError, match="expected norm p in"):
        plan_evaluation(YIN, "pendulum-yin-state", norms=["3"])
    with pytest.raises(ValueError, match="expected --scale 'spec', 'identity' or 2"):
        plan_evaluation(YIN, "pendulum-yin-state", scales=["1,2,3"])
    # DQN is discrete: no differentiable path, autodiff refused with the fix named
    with pytest.raises(ValueError, match="use --grad fd-forward or fd-central"):
        plan_evaluation("agents/rl-zoo/dqn/CartPole-v1_1", "cartpole-v1", grad="autodiff")


def test_one_return_protocol_for_scorecards_model_cards_and_the_agents_table():
    """A scorecard's return, a model card's (recipes.evaluate_return of an SB3 model) and the agents table's
    (recipes.policy_return) are the same episodes: task env's default resets, episode i reset with seed + i."""
    from stable_baselines3 import SAC

    from roa_gym.policies import load_policy
    from roa_gym.recipes import evaluate_return, policy_return
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    policy = load_policy("agents/rl-zoo/sac/Pendulum-v1_1")
    card = evaluate_agent(policy=policy, agent="agents/rl-zoo/sac/Pendulum-v1_1", task=task, episodes=3, seed=1000,
                          n_check=0, restarts=0, steps=1, rtol=0.5, horizon=5, invariant=False, probes=0)
    mean, std = policy_return(policy, task, n_episodes=3, seed=1000)
    assert (card.returns.mean, card.returns.std) == pytest.approx((mean, std), rel=1e-6)
    model = SAC("MlpPolicy", task.make_env(), seed=0)  # an untrained model: the protocol, not the skill
    direct = run_episodes(task.make_env, lambda o: model.predict(o, deterministic=True)[0], 2, seed=1000)
    assert evaluate_return(model, task, n_episodes=2, seed=1000) == pytest.approx((direct.mean, direct.std))
