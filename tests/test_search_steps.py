"""The search as named steps (ROASearch around a SearchState), the estimate's settings as views of its config, and
the identity script that checks a refactor of the search moved nothing."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from roa_gym.config import EFFECTIVE, AttackConfig
from roa_gym.search import (
    SETTING_VIEWS,
    BudgetState,
    Level,
    ROAEstimate,
    ROASearch,
    SearchState,
    estimate_roa,
    flag_disagreement,
)
from roa_gym.systems import CubicSystem, linear_loop

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"restarts": 1, "steps": 3, "probes": 4, "rtol": 0.02, "n_check": 20, "invariant": False}


def _loop():
    return CubicSystem.random(2, seed=0).closed_loop(horizon=30)


def _strip(est: ROAEstimate) -> dict:
    """An estimate's dict without its timings."""
    d = est.to_dict()
    d.pop("wall_s")
    d.pop("profile")
    d["history"] = [{k: v for k, v in h.items() if k != "wall_s"} for h in d["history"]]
    return d


class _BlackBox:
    def __init__(self, loop):
        self.spec, self._loop = loop.spec, loop

    def simulate(self, x0, horizon, *, delta, tail_from=None):
        return self._loop.simulate(x0, horizon, delta=delta, tail_from=tail_from)


# ---- ROASearch ------------------------------------------------------------------------------------------------
def test_the_search_object_is_what_estimate_roa_runs():
    seen = []
    a = ROASearch(_loop(), AttackConfig(**SMALL), progress=seen.append).run()
    b = estimate_roa(_loop(), **SMALL)
    assert _strip(a) == _strip(b)
    assert [lvl.r for lvl in seen] == [h.r for h in a.history if h.source not in ("ray", "check")]


def test_the_search_resolves_its_config_and_fails_before_any_rollout():
    loop = _loop()
    search = ROASearch(loop, AttackConfig(**SMALL))
    assert search.config.horizon == 30 and search.config.delta == loop.spec.delta
    assert search.obj.n_rollouts == 0 and search.state.r_hi == math.inf and search.state.history == []
    assert ROASearch(_BlackBox(loop), AttackConfig(grad=None, **SMALL)).config.grad == "fd-forward"
    assert ROASearch(loop, AttackConfig(grad=None, **SMALL)).config.grad == "autodiff"
    with pytest.raises(TypeError, match="expected an AttackConfig"):
        ROASearch(loop, {"restarts": 1})
    with pytest.raises(ValueError, match="expected C of shape"):
        ROASearch(loop, AttackConfig(), C=np.eye(3))


def test_a_search_runs_once():
    search = ROASearch(_loop(), AttackConfig(**SMALL))
    est = search.run()
    assert search.state.r_lo == est.r_lo and search.state.r_hi == est.r_hi
    with pytest.raises(RuntimeError, match="runs once"):
        search.run()


def test_precheck_of_a_failing_equilibrium_closes_the_bracket_at_zero():
    search = ROASearch(linear_loop(np.eye(2), horizon=5, delta=1e-2), AttackConfig(**SMALL))
    assert search.precheck() is True  # x' = x holds at x_e = 0
    spec = CubicSystem.random(2, seed=0).closed_loop().spec
    from roa_gym.closed_loop import TorchClosedLoop

    off = TorchClosedLoop(lambda x: 0.5 * x + 0.3, spec)  # settles at 0.6, not at x_e
    search = ROASearch(off, AttackConfig(**SMALL))
    assert search.precheck() is False
    s = search.state
    assert (s.r_lo, s.r_hi, s.cex_source, s.flags) == (0.0, 0.0, "precheck", ["equilibrium-fails"])
    assert s.extra["equilibrium"]["loss"] > spec.delta


def test_a_failure_below_r_lo_reopens_the_bracket_to_the_largest_clean_level_below_it():
    s = SearchState(r_lo=0.5, r_hi=0.8)
    s.history = [Level(r=r, found=False, best_loss=0.0, n_rollouts=1, iterations=1, wall_s=0.0) for r in (0.2, 0.5)]
    s.take((0.9, np.ones(2), 1.0, "gradient"))  # not below r_hi: ignored
    assert s.r_hi == 0.8 and s.cex_z is None
    z = np.full(2, 0.3)
    s.take((0.45, z, 2.0, "probe"))
    z[:] = 0  # the state keeps its own copy
    s.reopen_if_crossed()
    assert (s.r_lo, s.r_hi, s.cex_loss, s.cex_source, s.reopens, s.reopened) == (0.2, 0.45, 2.0, "probe", 1, {"probe"})
    assert s.cex_z.tolist() == [0.3, 0.3]


def test_a_signal_under_the_cheap_budget_switches_to_the_full_one_and_revisits_r_lo():
    search = ROASearch(_loop(), AttackConfig(**{**SMALL, "restarts": 4, "budget": "adaptive"}))
    b = search.state.budget
    assert b.adaptive and isinstance(b, BudgetState)
    b.full, search.state.r_lo = False, 0.4
    search.escalate("flat-loss", 0.7)
    search.escalate("flat-loss", 0.9)  # once per signal
    assert b.full and b.verify == 0.4 and search.state.signals == [("flat-loss", 0.7)]
    assert search.next_radii() == [0.4] and b.verify is None
    # two restarts or fewer are cheap already: no adaptive budget
    assert not ROASearch(_loop(), AttackConfig(**{**SMALL, "restarts": 2, "budget": "adaptive"})).state.budget.adaptive


# ---- ROAEstimate: the settings stored once ---------------------------------------------------------------------
def test_the_settings_of_an_estimate_are_views_of_its_config():
    est = estimate_roa(_loop(), **SMALL, tail_from=20, p="inf")
    cfg = est.config
    for k in SETTING_VIEWS:
        want = getattr(cfg, "effective_" + k) if k in EFFECTIVE else getattr(cfg, k)
        assert getattr(est, k) == want, k
    assert cfg.update == "auto" and est.update == "pgd"  # the update the attack ran, resolved by the norm
    assert est.check_budget == 4 * 20 and est.tail_from == 20 and est.p == math.inf and est.criterion == "tail"
    assert not {f.name for f in dataclasses.fields(est)} & set(SETTING_VIEWS)  # one store: the config
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.horizon = 5
    flagged = dataclasses.replace(est, flags=("flat-loss",))
    assert flagged.flags == ("flat-loss",) and flagged.config is cfg
    shorter = dataclasses.replace(est, config=cfg.merged(horizon=25))
    assert shorter.horizon == 25 and shorter.summary().count("T=25") == 1


def test_to_dict_writes_the_settings_beside_the_config_in_the_order_it_always_had():
    est = estimate_roa(_loop(), **SMALL)
    d = est.to_dict()
    assert list(d)[:12] == ["radius", "r_lo", "r_hi", "r_max", "at_cap", "counterexample", "counterexample_loss", "p",
                            "C", "horizon", "delta", "grad"]
    assert list(d)[-4:] == ["config", "signals", "profile", "extra"]
    assert set(d) == {f.name for f in dataclasses.fields(est)} | set(SETTING_VIEWS)
    assert (d["p"], d["horizon"], d["check_budget"], d["config"]["check_budget"]) == ("2", 30, 80, None)
    back = ROAEstimate.from_dict(json.loads(json.dumps(d)))
    assert back == est and back.to_dict() == d


def test_an_estimate_written_before_estimates_carried_a_config_gets_one_from_its_settings():
    from roa_gym.leaderboard import estimate_config

    est = estimate_roa(_loop(), **SMALL, tail_from=20, check_budget=7)
    d = est.to_dict()
    d.pop("config")
    d.pop("signals")
    old = ROAEstimate.from_dict(d)
    assert old.config == estimate_config(old)  # what the leaderboard rebuilds
    assert (old.criterion, old.criterion_label, old.check_budget, old.tail_from) == ("tail", "tail(t0=20)", 7, 20)
    assert {k: getattr(old, k) for k in SETTING_VIEWS} == {k: getattr(est, k) for k in SETTING_VIEWS}
    assert old.radius == est.radius and old.history == est.history


def test_the_shipped_scorecards_estimates_load_and_write_back_the_same_keys():
    paths = sorted((ROOT / "evaluations" / "scorecards").rglob("*.json"))
    assert paths
    for path in paths[:4]:
        for e in json.loads(path.read_text())["estimates"]:
            est = ROAEstimate.from_dict(e)
            back = est.to_dict()
            assert [k for k in back if k != "signals" or "signals" in e] == list(e)  # older cards: no signals
            assert {k: back[k] for k in e if k != "config"} == {k: e[k] for k in e if k != "config"}


def test_flag_disagreement_still_replaces_the_flags():
    a = estimate_roa(linear_loop(0.98 * np.eye(2), horizon=20, delta=1e-2), grad="autodiff", **SMALL)
    b = estimate_roa(linear_loop(0.95 * np.eye(2), horizon=20, delta=1e-2), grad="fd-forward", **SMALL)
    fa, fb = flag_disagreement([a, b])
    assert "grad-modes-disagree" in fa.flags and "grad-modes-disagree" in fb.flags and fa.config == a.config


# ---- the identity script ---------------------------------------------------------------------------------------
def test_the_identity_script_runs_its_cases_and_finds_a_changed_bit(tmp_path, capsys):
    import importlib.util

    where = ROOT / "evaluations" / "benchmarks" / "estimate_identity.py"
    spec = importlib.util.spec_from_file_location("estimate_identity", where)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "a.json"
    assert script.main(["--only", "equilibrium-fails", "warm-from-estimate", "--out", str(out)]) == 0
    cases = json.loads(out.read_text())["cases"]
    assert list(cases) == ["equilibrium-fails", "warm-base", "warm-from-estimate"]  # with what its warm start needs
    assert cases["warm-from-estimate"]["progress"] and "wall_s" not in cases["warm-base"]
    capsys.readouterr()
    assert script.main(["--compare", str(out), str(out)]) == 0 and "3 cases: identical" in capsys.readouterr().out
    cases["warm-base"]["r_lo"] = math.nextafter(cases["warm-base"]["r_lo"], 1.0)
    (tmp_path / "b.json").write_text(json.dumps({"cases": cases}))
    assert script.main(["--compare", str(out), str(tmp_path / "b.json")]) == 1
    said = capsys.readouterr().out
    assert "warm-base.r_lo:" in said and "3 cases: 1 differences" in said
