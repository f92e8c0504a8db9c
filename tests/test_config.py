"""AttackConfig: one settings object, validated once; the leaderboard key and ranking group derive from it."""

from __future__ import annotations

import math
import shutil

import pytest

from roa_gym.config import FIELDS, AttackConfig, ConfigError
from roa_gym.evaluate import evaluate_agent, plan_evaluation
from roa_gym.leaderboard import Leaderboard, rows_from_scorecard
from roa_gym.report import ranking
from roa_gym.search import ROAEstimate, estimate_roa
from roa_gym.systems import CubicSystem
from roa_gym.tasks import load_task

FAST = dict(horizon=20, restarts=1, steps=2, rtol=0.2, n_check=0, invariant=False)


def test_defaults_are_estimate_roas_and_every_field_is_validated_once():
    cfg = AttackConfig()
    assert (cfg.p, cfg.restarts, cfg.steps, cfg.rtol, cfg.n_check, cfg.effective_check_budget) == (2, 4, 20, 2e-3,
                                                                                                    1000, 4000)
    assert AttackConfig(p="inf").p == math.inf and AttackConfig(p="l1").norm_label == "1"
    for bad, msg in [(dict(restarts=-1), "expected restarts >= 0"), (dict(steps=2.5), "expected steps >= 0"),
                     (dict(rtol=1.0), "expected 0 < rtol < 1"), (dict(delta=float("inf")), "expected delta > 0"),
                     (dict(grad="sgd"), "expected grad in"), (dict(p=3), "expected norm p"),
                     (dict(horizon=10, tail_from=11), "tail_from <= T=10"), (dict(invariant="yes"), "invariant")]:
        with pytest.raises(ConfigError, match=msg):
            AttackConfig(**bad)


def test_an_unknown_key_names_the_file_the_table_and_the_nearest_key():
    with pytest.raises(ConfigError, match=r"unknown key 'restart' in \[attack\] of t\.toml; did you mean 'restarts'"):
        AttackConfig.from_mapping({"restart": 8}, where="[attack]", file="t.toml")
    with pytest.raises(ConfigError, match="did you mean 'n_check'"):
        AttackConfig().merged(ncheck=5)


def test_the_config_round_trips_through_the_estimates_json():
    loop = CubicSystem.random(2, seed=0).closed_loop()
    est = estimate_roa(loop, AttackConfig(restarts=1, steps=3, n_check=10), rtol=0.05, invariant=False)
    assert est.config.rtol == 0.05 and est.config.restarts == 1 and est.config.horizon == loop.spec.horizon
    back = ROAEstimate.from_dict(est.to_dict())
    assert back.config == est.config and back.config.key_text() == est.config.key_text()
    assert set(est.to_dict()["config"]) == set(FIELDS)


def test_rows_that_differ_only_in_n_check_or_the_task_file_get_different_keys(tmp_path):
    """Before, the key left out n_check (which changes the radius through the check) and the task file's sha256,
    so such runs overwrote each other's row."""
    keys = {n: plan_evaluation(None, "cubic", episodes=0, **{**FAST, "n_check": n}).row_keys()[0] for n in (0, 50)}
    assert keys[0] != keys[50]
    edited = tmp_path / "cubic.toml"
    shutil.copy(load_task("cubic").path, edited)
    edited.write_text(edited.read_text() + "\n# the same task, edited\n")
    assert plan_evaluation(None, str(edited), episodes=0, **FAST).row_keys()[0] != keys[0]
    # the plan's key is the key of the row its scorecard writes (one function makes both)
    plan = plan_evaluation(None, "cubic", episodes=0, **FAST)
    card = plan.run()
    assert Leaderboard(tmp_path / "lb.csv").upsert(rows_from_scorecard(card)) == plan.row_keys()


def test_radii_under_different_scalings_are_ranked_apart(tmp_path):
    """Before, the ranking group left out the scaling C: radii in different metrics were ranked together."""
    task = load_task("cubic")
    cards = [evaluate_agent(None, task, scales=[sc], episodes=0, **FAST) for sc in ("spec", "2,0.5")]
    lb = Leaderboard(tmp_path / "lb.csv")
    for c in cards:
        lb.upsert(rows_from_scorecard(c))
    df = ranking(lb.to_frame())
    assert sorted(df["scale"]) == ["2.0;0.5", "spec"] and list(df["rank"]) == [1, 1]
