"""One resolved plan: every estimator setting given at the edge reaches the estimate that runs.

Each :class:`~roa_gym.config.AttackConfig` field is set, to a value other than its default and other than the
small budget the runs share, through each way in (``roa-gym evaluate``, ``roa-gym plot``, ``roa-gym leaderboard
run``'s suite file, ``ROACallback``'s budget), and read back from the estimate's own stored config (the scorecard
JSON, the figure's estimate JSON, the suite's scorecards, ``cb.last_estimate``). Real estimates on the cubic system
and the Yin pendulum, at tiny budgets.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from roa_gym.callbacks import ROACallback
from roa_gym.cli import build_parser, main
from roa_gym.config import EVAL_FIELDS, FIELDS, HELP, INT_AT_LEAST, AttackConfig, EvalSettings, resolve
from roa_gym.tasks import load_task

#: The shared small budget (CLI flags); the setting under test is given after it, so it wins.
TINY = {"horizon": "5", "restarts": "1", "steps": "1", "n_check": "0", "rtol": "0.2", "probes": "2",
        "invariant": "false", "max_levels": "6"}
#: field -> (the value as text, the value the estimate's config must hold); every field but the norm (``--norm``)
#: and the seed (the evaluation's), which have their own rows below.
VALUES: dict[str, tuple[str, object]] = {
    "horizon": ("7", 7), "delta": ("0.37", 0.37), "grad": ("fd-central", "fd-central"), "update": ("pgd", "pgd"),
    "restarts": ("2", 2), "steps": ("2", 2), "rtol": ("0.3", 0.3), "eps": ("0.0003", 0.0003),
    "alpha": ("0.3", 0.3), "patience": ("2", 2), "probes": ("3", 3), "ray_points": ("2", 2),
    "line_points": ("1", 1), "ridge_points": ("2", 2), "tail_from": ("3", 3), "r_max": ("0.5", 0.5),
    "n_check": ("3", 3),
    "check_budget": ("5", 5), "invariant": ("true", True), "max_levels": ("4", 4), "criterion": ("settle", "settle"),
    "settle_steps": ("2", 2), "safe_box": ("1,1", [1.0, 1.0]), "budget": ("full", "full"),
    "ksection": ("2", 2), "accelerate": ("false", False), "bisection": ("plain", "plain"),
    "warm_levels": ("false", False),
}
SETTINGS = sorted(VALUES) + ["p", "seed"]
#: TINY as values (a suite file's, a callback budget's).
TINY_VALUES = {k: v == "true" if v in ("true", "false") else int(v) if v.isdigit() else float(v)
               for k, v in TINY.items()}
EXPECT = {**{k: v[1] for k, v in VALUES.items()}, "p": "inf", "seed": 3}


def test_every_setting_is_covered_has_help_and_differs_from_the_defaults():
    assert set(SETTINGS) == set(FIELDS)  # a new AttackConfig field must be added here, and so gets a test
    assert set(HELP) == set(FIELDS)
    defaults = AttackConfig().to_dict()
    for k in VALUES:
        assert defaults[k] != EXPECT[k], k
        assert TINY.get(k) != VALUES[k][0], k


def test_every_integer_setting_has_one_lower_bound_for_the_config_and_its_flag():
    ints = {f.name for f in dataclasses.fields(AttackConfig) if str(f.type).startswith("int")}
    assert set(INT_AT_LEAST) == ints
    for k, lo in INT_AT_LEAST.items():
        with pytest.raises(ValueError, match=f"expected {k}.* >= {lo}"):
            AttackConfig(**{k: lo - 1})
        with pytest.raises(SystemExit):
            build_parser().parse_args(["evaluate", "--" + k.replace("_", "-"), str(lo - 1)])


def test_every_setting_is_a_flag_of_evaluate_and_plot():
    """The flags are made from the fields: none missing, none named twice."""
    parser = build_parser()
    for cmd in (["evaluate"], ["plot", "cubic"]):
        for k in VALUES:
            a = parser.parse_args([*cmd, "--" + k.replace("_", "-"), VALUES[k][0]])
            assert getattr(a, k) == (VALUES[k][1] if k != "safe_box" else "1,1"), (cmd, k)


def _flags(field: str) -> list[str]:
    given = dict(TINY)
    if field in ("p", "seed"):
        return [a for k, v in given.items() for a in ("--" + k.replace("_", "-"), v)] + (
            ["--norm", "inf"] if field == "p" else ["--seed", "3"])
    given.pop(field, None)
    out = [a for k, v in given.items() for a in ("--" + k.replace("_", "-"), v)]
    return out + ["--" + field.replace("_", "-"), VALUES[field][0]]


def _check(config: dict, field: str) -> None:
    got = config[field]
    assert got == EXPECT[field], f"{field}: {got!r} reached the estimate, {EXPECT[field]!r} was given"


@pytest.mark.parametrize("field", SETTINGS)
def test_evaluate_passes_every_setting_to_the_estimate(field, tmp_path):
    out = tmp_path / "card.json"
    assert main(["evaluate", "--task", "cubic", "--agent", "none", "--episodes", "0", "--quiet", "--out", str(out),
                 *_flags(field)]) == 0
    est = json.loads(out.read_text())["estimates"][0]
    _check(est["config"], field)


@pytest.mark.parametrize("field", SETTINGS)
def test_plot_passes_every_setting_to_the_estimate(field, tmp_path, capsys):
    """``roa-gym plot TASK`` used to drop most settings (it unpacked 16 of them by hand): ``--budget adaptive`` was
    accepted and ignored. The figure's estimate is now written beside it, settings included."""
    fig = tmp_path / "slice.png"
    assert main(["plot", "cubic", "--agent", "none", "--resolution", "5", "--quiet", "--out", str(fig),
                 *_flags(field)]) == 0
    est = json.loads(fig.with_suffix(".json").read_text())
    _check(est["config"], field)
    assert fig.is_file()


def test_plot_runs_the_adaptive_budget_on_the_yin_controller(tmp_path, capsys, repo):
    """The issue's own case: ``roa-gym plot pendulum-yin-state --agent agents/yin-nn-controller --budget adaptive``
    (at a small budget) runs the adaptive budget, and says so."""
    fig = tmp_path / "yin.png"
    assert main(["plot", "pendulum-yin-state", "--agent", str(repo / "agents" / "yin-nn-controller"), "--budget",
                 "adaptive", "--restarts", "3", "--steps", "2", "--horizon", "20", "--n-check", "10",
                 "--resolution", "5", "--out", str(fig)]) == 0
    est = json.loads(fig.with_suffix(".json").read_text())
    assert est["config"]["budget"] == "adaptive"
    assert est["profile"]["budget"].startswith(("cheap", "full"))  # what the adaptive budget did
    assert "budget adaptive" in capsys.readouterr().err


def _toml(v: object) -> str:
    """A value as TOML writes it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return json.dumps(v)


@pytest.mark.slow
@pytest.mark.parametrize("field", SETTINGS)
def test_leaderboard_run_passes_every_suite_setting_to_the_estimate(field, tmp_path):
    base = {k: _toml(v) for k, v in TINY_VALUES.items()}
    base["episodes"] = "0"
    if field == "p":
        base["norm"] = '"inf"'
    elif field == "seed":
        base["seeds"] = "[3]"
    else:
        base[field] = _toml(EXPECT[field])
    suite = tmp_path / "suite.toml"
    suite.write_text("\n".join([
        "[suite]", f'name = "plan-{field}"', f'leaderboard = "{(tmp_path / "lb.csv").as_posix()}"',
        f'scorecards = "{(tmp_path / "cards").as_posix()}"', "", "[protocol]",
        *(f"{k} = {v}" for k, v in base.items()), "", "[[agents]]", 'path = "none"', 'task = "cubic"', ""]))
    assert main(["leaderboard", "run", str(suite), "--figures", "none", "--quiet"]) == 0
    cards = sorted((tmp_path / "cards").rglob("*.json"))
    assert len(cards) == 1
    _check(json.loads(cards[0].read_text())["estimates"][0]["config"], field)


@pytest.fixture(scope="module")
def sac_on_yin():
    """A fresh (untrained) SAC on the Yin pendulum: the callback estimates its current actor."""
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", load_task("pendulum-yin-state").make_env(), seed=0, learning_starts=10**9)


def _budget_value(field: str) -> object:
    v = EXPECT[field]
    return tuple(v) if isinstance(v, list) else v


@pytest.mark.slow
@pytest.mark.parametrize("field", [f for f in SETTINGS if f != "grad"] + ["grad"])
def test_the_callback_passes_every_budget_setting_to_the_estimate(field, sac_on_yin):
    budget = dict(TINY_VALUES)
    kw: dict = {}
    if field == "seed":
        kw["seed"] = 3
    elif field == "grad":
        kw["grad"] = "fd-central"
    elif field == "p":
        budget["p"] = "inf"
    else:
        budget[field] = _budget_value(field)
    cb = ROACallback("pendulum-yin-state", budget=budget, verbose=0, **kw)
    est = cb.evaluate(sac_on_yin)
    _check(est.config.to_dict(), field)


def test_resolve_orders_task_defaults_protocol_user():
    task = load_task("cubic")  # [attack] restarts = 4, steps = 20
    r = resolve(task, {"restarts": 1, "steps": 2, "probes": 5}, {"steps": 3, "norm": ["inf"]}, {"probes": None},
                {"probes": 7})
    assert (r.attack.restarts, r.attack.steps, r.attack.probes) == (1, 3, 7)
    assert r.evaluation.norms == ("inf",)
    assert resolve(task).attack.restarts == 4  # the task's, over AttackConfig's
    assert r.job("2", "fd-forward") == dataclasses.replace(r.attack, p=2.0, grad="fd-forward", seed=0)


def test_resolve_refuses_unknown_keys_and_several_seeds():
    task = load_task("cubic")
    with pytest.raises(ValueError, match="restarts"):
        resolve(task, {"restart": 2})  # the nearest known key is named
    with pytest.raises(ValueError, match="expected one seed"):
        resolve(task, {"seeds": [0, 1]})


def test_eval_settings_validate_when_built():
    with pytest.raises(ValueError, match=r"expected episodes >= 0 \(an integer\), actual value: -1"):
        EvalSettings(episodes=-1)
    with pytest.raises(ValueError, match="expected workers=1 for backend 'inline'"):
        EvalSettings(workers=2, backend="inline")
    assert EvalSettings(norms="inf").norms == ("inf",)
    assert set(EVAL_FIELDS) == {"norms", "scales", "seed", "episodes", "n_envs", "workers", "backend"}


def test_the_plan_keeps_each_setting_once(repo):
    from roa_gym.evaluate import plan_evaluation

    plan = plan_evaluation(None, "cubic", horizon=9, norms=["2", "inf"], episodes=0)
    assert plan.config.horizon == 9 and plan.settings["horizon"] == 9
    assert [plan.job_config(p).p for p in plan.norms] == [2.0, float("inf")]
    names = {f.name for f in dataclasses.fields(plan)}  # grad: the mode the loop resolved to, not a setting's copy
    assert not names & ({"settings", "config", "seed", "episodes"} | set(FIELDS) - {"grad"})  # views, not copies


def test_the_torch_model_registry_decides_autodiff_for_both_readers():
    from roa_gym.tasks import TORCH_MODELS

    for name in ("cubic", "pendulum-yin-state", "pendulum-v1", "cartpole-v1", "invertedpendulum-v5"):
        task = load_task(name)
        has = task.env_id in TORCH_MODELS
        assert task.autodiff_possible() == (has and TORCH_MODELS[task.env_id].loaded_policies), name
    assert load_task("cubic").torch_loop(None) is not None
    assert load_task("invertedpendulum-v5").torch_loop(None) is None


def test_one_grad_decision(repo):
    from roa_gym.closed_loop import resolve_grad
    from roa_gym.systems import CubicSystem

    torch_loop = CubicSystem.random(2, seed=0).closed_loop()
    assert resolve_grad(None, torch_loop) == "autodiff"
    assert resolve_grad("auto", None) == "fd-forward"
    assert resolve_grad("fd-central", torch_loop) == "fd-central"
    with pytest.raises(ValueError, match="use --grad fd-forward or fd-central"):
        resolve_grad("autodiff", None, why="no torch model")

