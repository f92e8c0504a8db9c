"""The benchmark scripts that rebuild an evaluation plan for each setting they compare do it through the plan's
own settings store: a refactor of EvaluationPlan fails here in seconds, not in a benchmark an hour in."""

from __future__ import annotations

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _script(name: str):
    import sys

    sys.path.insert(0, str(ROOT / "evaluations" / "benchmarks"))  # the scripts import their _results helper
    spec = importlib.util.spec_from_file_location(name, ROOT / "evaluations" / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rollout_backends_plans_each_mode_with_the_one_loaded_policy():
    from roa_gym.evaluate import plan_evaluation

    script = _script("rollout_backends")
    plan = plan_evaluation(ROOT / "agents" / "rl-zoo" / "sac" / "Pendulum-v1_1", "pendulum-v1", episodes=0,
                           grad="fd-forward", horizon=20, restarts=1, steps=1)
    for _, backend, workers in script.MODES:
        moved = script.plan_for(plan, backend, workers)
        assert (moved.backend, moved.workers) == (backend, workers)
        assert moved.policy is plan.policy and moved.job_config() == plan.job_config()
        assert moved.settings == plan.settings
    assert (plan.backend, plan.workers) == (None, 1)  # the plan it came from is untouched
    with pytest.raises(Exception, match="expected workers=1 for backend 'inline'"):
        script.plan_for(plan, "inline", 2)
