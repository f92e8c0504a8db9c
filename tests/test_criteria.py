"""Named failure criteria (terminal, settle, tail, survival): each measured against a truth computed apart, the
survival surrogate's gradient through torch and through a real env, and the criterion in the scorecard and the
leaderboard key (the default's key unchanged)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roa_gym.closed_loop import FAIL_LOSS, TorchClosedLoop
from roa_gym.config import AttackConfig, ConfigError
from roa_gym.criteria import CRITERIA, make_criterion
from roa_gym.gradients import Objective
from roa_gym.leaderboard import Leaderboard, rows_from_scorecard
from roa_gym.report import ranking, render_table
from roa_gym.search import estimate_roa
from roa_gym.specs import StateSpec
from roa_gym.systems import linear_loop

FAST = dict(horizon=20, restarts=1, steps=2, rtol=0.2, n_check=0, invariant=False)


def _linear_truth(A: np.ndarray, h: np.ndarray, T: int) -> float:
    """The largest l2 ball around 0 whose every start stays in the box |x_i| <= h_i for t = 0..T under x+ = A x:
    the survival set is the polytope of the slabs |row_i(A^t) x0| <= h_i, so the ball's radius is the distance to
    the nearest slab face, min_{t, i} h_i / ||row_i(A^t)||_2."""
    M, best = np.eye(len(h)), math.inf
    for _ in range(T + 1):
        best = min(best, float(np.min(h / np.linalg.norm(M, axis=1))))
        M = A @ M
    return best


A_GROW = np.array([[1.04, 0.15], [-0.1, 0.97]])  # a slow unstable spiral: starts drift out of the box
BOX = np.array([0.5, 0.8])


@pytest.mark.parametrize("grad", ["autodiff", "fd-forward"])
def test_survival_radius_of_a_linear_system_with_a_box_exit_is_the_nearest_slab(grad):
    T = 25
    truth = _linear_truth(A_GROW, BOX, T)
    loop = linear_loop(A_GROW, box=1.0, horizon=T)
    est = estimate_roa(loop, criterion="survival", safe_box=list(BOX), grad=grad, rtol=0.005, n_check=300)
    assert 0.1 < truth < est.r_max  # the box exit, not the cap, sets the radius
    assert est.radius == pytest.approx(truth, rel=0.01) and est.r_hi >= truth * (1 - 1e-9)
    assert est.check_failures == 0 and est.criterion == "survival" and "equilibrium-fails" not in est.flags
    # terminal asks another question, ||A^T x0||^2 <= delta: the ball of radius sqrt(delta) / sigma_max(A^T)
    terminal = math.sqrt(loop.spec.delta) / np.linalg.norm(np.linalg.matrix_power(A_GROW, T), 2)
    assert estimate_roa(loop, grad=grad, rtol=0.005, n_check=0).radius == pytest.approx(terminal, rel=0.01)
    assert terminal < 0.25 * truth


def _orbit_loop(T: int) -> TorchClosedLoop:
    """theta+ = theta + omega, omega+ = omega (theta an angle): the start (0, 2 pi / T) turns once round and is back
    at theta = 0 at exactly t = T, but was far from it just before."""
    spec = StateSpec(names=("theta", "omega"), equilibrium=(0.0, 0.0), periodic=(0,), low=(-math.pi, -1.0),
                     high=(math.pi, 1.0), horizon=T, delta=0.05)
    return TorchClosedLoop(lambda x: torch.stack([x[:, 0] + x[:, 1], x[:, 1]], 1), spec)


def test_settle_fails_an_orbit_that_passes_x_e_at_T_where_terminal_does_not():
    T = 50
    loop = _orbit_loop(T)
    x0 = np.array([[0.0, 2 * math.pi / T]])  # ||d(x_T, x_e)||^2 = omega^2 = 0.016 < delta; at T - 4: 0.27
    out = {}
    for crit in ("terminal", "settle", "tail"):
        cfg = AttackConfig(criterion=crit, settle_steps=5 if crit == "settle" else None).resolved(loop.spec)
        obj = Objective(loop, np.eye(2), T, cfg.delta, criterion=make_criterion(cfg, loop.spec))
        out[crit] = obj.value(x0 @ np.eye(2))
    assert out["terminal"].loss[0] == pytest.approx((2 * math.pi / T) ** 2) and not out["terminal"].failed[0]
    assert out["settle"].failed[0] and out["settle"].loss[0] == pytest.approx(
        17 * (2 * math.pi / T) ** 2, rel=1e-9)  # the worst of the last 5 steps, t = T - 4: (4 omega)^2 + omega^2
    assert out["tail"].failed[0]  # from ceil(T/2) on: half a turn away
    # settle(k) is tail(T - k + 1), bit for bit; settle(1) is terminal
    starts = np.random.default_rng(0).uniform(-0.5, 0.5, (16, 2))
    settle = Objective(loop, np.eye(2), T, 0.05, criterion=make_criterion(
        AttackConfig(criterion="settle", settle_steps=7).resolved(loop.spec), loop.spec)).value(starts)
    tail = loop.simulate(starts, T, delta=0.05, tail_from=T - 6)
    assert np.array_equal(settle.loss, tail.loss) and np.array_equal(settle.failed, tail.failed)
    one = make_criterion(AttackConfig(criterion="settle", settle_steps=1).resolved(loop.spec), loop.spec)
    assert np.array_equal(Objective(loop, np.eye(2), T, 0.05, criterion=one).value(starts).loss,
                          loop.simulate(starts, T, delta=0.05).loss)


def test_the_survival_surrogate_gradient_is_the_outward_normal_of_the_nearest_face():
    """At a start whose trajectory comes nearest the box's boundary on face i at step t, the surrogate is
    ``row_i(A^t) x0 / h_i`` (locally linear), so its gradient is that row over h_i: the direction to the exit."""
    T = 25
    loop = linear_loop(A_GROW, box=1.0, horizon=T)
    cfg = AttackConfig(criterion="survival", safe_box=list(BOX)).resolved(loop.spec)
    crit = make_criterion(cfg, loop.spec)
    x0 = np.array([[0.05, -0.12]])
    traj, x = [x0[0]], x0[0]
    for _ in range(T):
        x = A_GROW @ x
        traj.append(x)
    ratios = np.abs(np.asarray(traj)) / BOX
    t, i = np.unravel_index(np.argmax(ratios), ratios.shape)
    assert ratios.max() < 1  # inside: the indicator is flat here, the surrogate is not
    normal = np.sign(traj[t][i]) * np.linalg.matrix_power(A_GROW, t)[i] / BOX[i]
    for grad in ("autodiff", "fd-central"):
        ev = Objective(loop, np.eye(2), T, cfg.delta, grad=grad, eps=1e-6, criterion=crit).evaluate(x0)
        assert ev.outcome.loss[0] == pytest.approx(ratios.max(), rel=1e-12) and not ev.outcome.failed[0]
        np.testing.assert_allclose(ev.grad[0], normal, rtol=1e-5)


class _ZeroTorque:
    """A batched black-box policy: no torque (the pendulum falls from near upright)."""

    def act(self, obs):
        return np.zeros((len(obs), 1), np.float32)


def test_survival_through_a_real_gymnasium_env_agrees_with_the_torch_model_value_and_gradient():
    """Pendulum-v1 without torque, safe box |theta| <= 0.6: finite differences through real env copies
    (GymClosedLoop) and autodiff through roa_gym's torch model of the same env give the same surrogate and the
    same gradient, which points down the side the pendulum falls to."""
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.systems.pendulum import pendulum_v1_loop
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    T = 10
    cfg = AttackConfig(criterion="survival", safe_box=[0.6, math.inf], horizon=T).resolved(task.spec)
    crit = make_criterion(cfg, task.spec)
    C = task.spec.default_C()
    z = (np.array([[0.05, 0.1], [-0.03, -0.05], [0.0, 1.0]]) - task.spec.xe) @ C.T  # the last leaves the box
    gym_loop = GymClosedLoop(task, _ZeroTorque(), n_envs=8)
    try:
        fd = Objective(gym_loop, C, T, cfg.delta, grad="fd-central", eps=1e-5, criterion=crit).evaluate(z)
    finally:
        gym_loop.close()
    torch_loop = pendulum_v1_loop(lambda obs: torch.zeros(obs.shape[0], 1, dtype=obs.dtype), spec=task.spec)
    ad = Objective(torch_loop, C, T, cfg.delta, grad="autodiff", criterion=crit).evaluate(z)
    np.testing.assert_allclose(fd.outcome.loss, ad.outcome.loss, rtol=1e-5)
    assert list(fd.outcome.failed) == list(ad.outcome.failed) == [False, False, True]
    ok = ~ad.outcome.failed
    np.testing.assert_allclose(fd.grad[ok], ad.grad[ok], rtol=2e-3, atol=1e-4)
    assert np.all(np.sign(ad.grad[ok, 0]) == np.sign(z[ok, 0]))  # further out on the side it falls to
    assert 1 < ad.outcome.loss[2] < FAIL_LOSS  # out of the box (no termination): the surrogate says how far


def _offset_loop(c: tuple[float, float], horizon: int = 30) -> TorchClosedLoop:
    """x+ = c + 0.5 (x - c): every start settles at c, not at x_e = 0 (a steady-state offset)."""
    ct = torch.tensor(c, dtype=torch.float64)
    spec = StateSpec(names=("x0", "x1"), equilibrium=(0.0, 0.0), low=(-1.0, -1.0), high=(1.0, 1.0), horizon=horizon,
                     delta=0.01)
    return TorchClosedLoop(lambda x: ct + 0.5 * (x - ct), spec)


def test_a_failing_equilibrium_is_explained_and_survival_gives_the_offset_agent_a_radius():
    from roa_gym.evaluate import evaluate_agent
    from roa_gym.scorecard import with_estimates
    from roa_gym.tasks import load_task

    loop = _offset_loop((0.3, 0.0))
    est = estimate_roa(loop, n_check=0, invariant=False)
    assert est.radius == 0 and "equilibrium-fails" in est.flags
    why = "\n".join(est.explain_flags())
    assert "never settles within delta" in why and "--criterion survival" in why and "0.09" in why
    card = with_estimates(evaluate_agent(None, load_task("cubic"), episodes=0, **FAST), [est])
    md = card.to_markdown()
    assert "equilibrium-fails" in md and "try --criterion survival" in md.lower()
    # staying inside the box |x| <= 0.6 is what this agent does: radius set by the box and the contraction
    surv = estimate_roa(loop, criterion="survival", safe_box=[0.6, 0.6], rtol=0.005, n_check=200)
    assert surv.radius == pytest.approx(0.6, rel=0.01) and not surv.flags


def test_each_criterion_is_recorded_in_the_scorecard_and_the_key_and_ranked_apart(tmp_path):
    from roa_gym.evaluate import evaluate_agent, plan_evaluation
    from roa_gym.scorecard import Scorecard
    from roa_gym.tasks import load_task

    task = load_task("cubic")
    extra = {"terminal": {}, "settle": {"settle_steps": 4}, "tail": {"tail_from": 12},
             "survival": {"safe_box": [2.0, 2.0]}}
    default_key = plan_evaluation(None, task, episodes=0, **FAST).row_keys()
    keys, lb = {}, Leaderboard(tmp_path / "lb.csv")
    for crit in CRITERIA:
        card = evaluate_agent(None, task, episodes=0, criterion=crit, **extra[crit], **FAST)
        (est,) = card.estimates
        assert est.criterion == crit and est.config.criterion == crit
        back = Scorecard.from_json(card.to_json())
        assert back.estimates[0].config == est.config and back.settings["criterion"] == crit
        assert f"- criterion: {est.criterion_label}" in card.to_markdown()
        rows = rows_from_scorecard(card)
        keys[crit] = lb.upsert(rows)
        assert keys[crit] == plan_evaluation(None, task, episodes=0, criterion=crit, **extra[crit],
                                             **FAST).row_keys()
    assert keys["terminal"] == default_key  # the default: the key it had before criteria had names
    assert len({tuple(k) for k in keys.values()}) == 4
    df = ranking(lb.to_frame())
    assert sorted(df["criterion"]) == sorted(["terminal", "settle(k=4)", "tail(t0=12)", "survival(box=[2,2])"])
    assert list(df["rank"]) == [1, 1, 1, 1]  # four groups of one: never ranked against each other
    assert "criterion" in render_table(lb)


def test_every_way_in_takes_the_criterion_settings():
    """Task files, suite entries and the training callback's budget accept exactly AttackConfig's fields; the CLI
    has a flag for each criterion setting."""
    from roa_gym.callbacks import _BUDGET_KEYS
    from roa_gym.cli import build_parser
    from roa_gym.suites import SETTING_KEYS
    from roa_gym.tasks import ATTACK_KEYS

    for keys in (ATTACK_KEYS, SETTING_KEYS, _BUDGET_KEYS):
        assert {"criterion", "settle_steps", "tail_from", "safe_box"} <= set(keys)
    a = build_parser().parse_args(["evaluate", "--task", "cartpole-v1", "--criterion", "survival", "--safe-box",
                                   "1,inf,0.1,inf", "--settle-steps", "3", "--tail-from", "4"])
    assert (a.criterion, a.safe_box, a.settle_steps, a.tail_from) == ("survival", "1,inf,0.1,inf", 3, 4)


def test_tail_from_alone_is_the_tail_criterion_with_its_old_key_text():
    old = AttackConfig(tail_from=50)
    assert old.criterion == "tail" and old == AttackConfig(criterion="tail", tail_from=50)
    text = old.key_text()
    assert "tail_from=50" in text and "criterion" not in text and "settle_steps" not in text
    assert AttackConfig().key_text() == AttackConfig(criterion="terminal", settle_steps=9, safe_box=[1]).key_text()
    # another criterion given later drops tail_from (it is tail's parameter), and back to terminal works
    assert old.merged(criterion="settle").tail_from is None and old.merged(criterion="terminal").criterion == "terminal"
    assert old.merged(horizon=80).criterion == "tail"


def test_the_shipped_leaderboard_rows_keep_their_keys(repo):
    from roa_gym.suites import run_suite

    summary = run_suite(repo / "evaluations/suites/zoo-pendulum.toml", dry_run=True, figures=None)
    assert " 0 remaining" in summary and "0 done before" not in summary


def test_bad_criterion_input_is_one_line_naming_the_fix(tmp_path, repo):
    with pytest.raises(ConfigError) as e:
        AttackConfig(criterion="stay-up")
    msg = str(e.value)
    assert "\n" not in msg and all(repr(c) in msg for c in CRITERIA) and "'stay-up'" in msg
    with pytest.raises(ConfigError, match="tail_from only with criterion 'tail'"):
        AttackConfig(criterion="survival", tail_from=3)
    with pytest.raises(ConfigError, match=r"expected safe_box of 2 half-widths \(x0, x1\), actual length: 3"):
        AttackConfig(criterion="survival", safe_box="1,1,1").resolved(linear_loop(np.eye(2)).spec)
    with pytest.raises(ConfigError, match="safe_box as per-coordinate half-widths > 0"):
        AttackConfig(safe_box=[1.0, -2.0])
    with pytest.raises(ConfigError, match="settle_steps <= T=10"):
        AttackConfig(criterion="settle", settle_steps=11, horizon=10)
    from roa_gym.errors import TaskError
    from roa_gym.tasks import load_task

    bad = tmp_path / "bad.toml"
    bad.write_text('[env]\nid = "CartPole-v1"\n[attack]\ncriterion = "upright"\n')
    with pytest.raises(TaskError, match="expected criterion one of 'terminal', 'settle', 'tail', 'survival'"):
        load_task(str(bad))
    from roa_gym.cli import main

    with pytest.raises(SystemExit) as ex:
        main(["evaluate", "--task", "cubic", "--criterion", "upright"])
    assert ex.value.code == 2
