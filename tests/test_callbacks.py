"""ROACallback in real SB3 training runs (tiny budgets), read back from the logger's CSV files."""

from __future__ import annotations

import logging
import math
import re

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from roa_gym.callbacks import ModelPredictPolicy, ROACallback
from roa_gym.rollout import GymClosedLoop
from roa_gym.systems import pendulum_v1_loop
from roa_gym.wrappers import ResetToState

ROA_KEYS = ("roa/radius", "roa/r_lo", "roa/r_hi", "roa/n_rollouts", "roa/wall_s")
TINY = {"restarts": 1, "steps": 2, "rtol": 0.2, "n_check": 8, "horizon": 40, "patience": 1}


def _sac(seed: int = 0) -> SAC:
    return SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, batch_size=32, buffer_size=1000,
               policy_kwargs={"net_arch": [32, 32]}, seed=seed, verbose=0)


def _pendulum_env():
    return ResetToState(gym.make("Pendulum-v1"))


def _gym_loop(policy, grad):
    return GymClosedLoop(_pendulum_env, policy, n_envs=8)


@pytest.mark.slow
def test_callback_in_real_sac_training_logs_roa_keys_to_csv(tmp_path):
    model = _sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(_gym_loop, eval_freq=100, budget=TINY, log_path=str(tmp_path / "roa"), verbose=0)
    model.learn(300, callback=cb)

    progress = pd.read_csv(tmp_path / "log" / "progress.csv")
    for key in ROA_KEYS:
        assert key in progress.columns, key
    rows = progress.dropna(subset=["roa/n_rollouts"])
    assert len(rows) == 3
    assert (rows["roa/n_rollouts"] > 0).all()
    assert (rows["roa/wall_s"] > 0).all()
    assert (rows["roa/r_lo"] <= rows["roa/r_hi"]).all()
    assert cb._grad_used == "fd-forward"

    hist = pd.read_csv(tmp_path / "roa" / "roa_history.csv")
    assert hist["timesteps"].tolist() == [100, 200, 300]
    assert hist["warm"].tolist() == [False, True, True]
    npz = np.load(tmp_path / "roa" / "roa_evaluations.npz")
    np.testing.assert_allclose(npz["radius"], rows["roa/radius"].to_numpy())
    assert npz["counterexamples"].shape == (3, 2)


@pytest.mark.slow
def test_autodiff_path_uses_the_current_actor_and_matches_predict(tmp_path):
    model = _sac(seed=1)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=150,
                     budget=TINY, verbose=0)
    model.learn(300, callback=cb)
    assert cb._grad_used == "autodiff" and len(cb.estimates) == 2
    # the differentiable action equals the black-box deterministic predict, batched
    import torch

    pol = ModelPredictPolicy(model)
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 3)).astype(np.float32)
    np.testing.assert_allclose(pol.torch_act(torch.as_tensor(obs)).detach().numpy(), pol.act(obs), atol=1e-6)
    assert pol.act(obs).shape == (16, 1)


def _pd_pretrained_sac(**kwargs) -> SAC:
    """A SAC whose actor is set to a stabilising PD law (so the radius is > 0 at the first call)."""
    import torch

    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=10_000, policy_kwargs={"net_arch": []},
                seed=0, verbose=0, **kwargs)
    with torch.no_grad():
        mu = model.policy.actor.mu
        mu.weight.zero_()
        mu.bias.zero_()
        # squashed action a = tanh(w . obs) * 2; obs = (cos, sin, theta_dot): u ~ -(10 sin + 2 theta_dot) / 2
        mu.weight[0, 1] = -5.0 / 2
        mu.weight[0, 2] = -1.0 / 2
    return model


@pytest.mark.slow
def test_best_model_and_stop_at_target_radius(tmp_path):
    model = _pd_pretrained_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=50,
                     budget={**TINY, "horizon": 100}, target_radius=1e-3, best_model_save_path=str(tmp_path / "best"),
                     verbose=0)
    model.learn(500, callback=cb)
    assert cb.last_estimate.radius >= 1e-3
    assert model.num_timesteps == 50  # stopped at the first evaluation
    assert (tmp_path / "best" / "best_roa_model.zip").is_file()
    reloaded = SAC.load(tmp_path / "best" / "best_roa_model.zip")
    obs = np.array([[1.0, 0.1, 0.0]], np.float32)
    np.testing.assert_allclose(reloaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.slow
def test_warm_start_reuses_the_previous_estimate(tmp_path):
    model = _pd_pretrained_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=1,
                     budget=TINY, verbose=0)  # horizon 40: a counterexample, radius 0.0190 both times (measured)
    cb.init_callback(model)
    first = cb.evaluate()
    second = cb.evaluate()  # same policy: warm-started from `first`
    assert first.counterexample is not None
    assert second.radius == pytest.approx(first.radius, rel=0.25)
    assert cb.history.column("warm").tolist() == [False, True]


@pytest.mark.parametrize(("kwargs", "msg"), [
    ({"eval_freq": 0}, "expected eval_freq an int >= 1, actual value: 0"),
    ({"grad": "spsa"}, "expected grad in ('auto', 'autodiff', 'fd-forward', 'fd-central'), actual value: 'spsa'"),
    ({"budget": {"restart": 2}}, "unknown key 'restart' in the budget of ROACallback; did you mean 'restarts'?"),
    ({"budget": {"rtol": 2.0}}, "expected 0 < rtol < 1, actual value: 2.0"),
    ({"target_radius": -1.0}, "expected target_radius > 0 or None, actual value: -1.0"),
])
def test_bad_arguments_give_one_line_errors(kwargs, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        ROACallback(_gym_loop, **kwargs)


@pytest.mark.slow
def test_warm_start_costs_no_more_rollouts_than_cold_on_a_fixed_policy(tmp_path):
    """Same policy, same seed: the warm-started estimate reuses the previous bracket and counterexample. One
    restart at horizon 40 (measured: rollouts 329 cold twice against 191 warm, the same radius 0.02202; 319/226 and
    0.01773 at horizon 100; 335/234 at two restarts)."""
    model = _pd_pretrained_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    budget = {"restarts": 1, "steps": 5, "rtol": 0.05, "n_check": 64, "patience": 2, "horizon": 40}
    warm = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=1,
                       budget=budget, verbose=0)
    cold = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=1,
                       budget=budget, warm_start=False, verbose=0)
    for cb in (warm, cold):
        cb.init_callback(model)
        cb.evaluate()
        cb.evaluate()
    assert cold.estimates[1].n_rollouts == cold.estimates[0].n_rollouts  # cold: same work twice
    assert warm.estimates[1].n_rollouts <= cold.estimates[1].n_rollouts
    assert warm.estimates[1].radius == pytest.approx(cold.estimates[1].radius, rel=0.05)


@pytest.mark.slow
def test_logged_radius_rises_as_the_policy_learns(tmp_path):
    """A real 4k-step SAC run on Pendulum-v1 with the callback's default budget. The untrained policy fails
    at x_e (radius 0); once it balances (by 3000 steps at seed 0), the warm-started estimates climb instead of
    stopping at the old bracket (they used to log the previous r_hi as 'the whole admissible box'). A [32, 32] net,
    one gradient update every 2 steps at a learning rate of 3e-3 (the updates are what the run costs): measured
    radii [0, 0, 0.0748, 0.0787]; [0, 0, 0.098, 0.122] with a [64, 64] net over 6k steps (2900 updates of the
    larger net against 1900)."""
    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_rate=3e-3, learning_starts=200, batch_size=128,
                train_freq=2, policy_kwargs={"net_arch": [32, 32]}, seed=0, verbose=0)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=1000,
                     budget={"delta": 0.1, "horizon": 200}, verbose=0)
    model.learn(4000, callback=cb)
    radii = pd.read_csv(tmp_path / "log" / "progress.csv").dropna(subset=["roa/radius"])["roa/radius"].tolist()
    assert len(radii) == 4 and cb.history.column("warm").tolist() == [False, True, True, True]
    assert radii[0] == 0.0 and "equilibrium-fails" in cb.estimates[0].flags
    assert radii[-1] > 0.05 and radii[-1] >= radii[-2] > 0
    assert not any(e.at_cap for e in cb.estimates)  # the saturated-torque saddle bounds it


def test_evaluate_outside_learn_on_a_model_without_a_logger(tmp_path):
    model = _sac()  # never trained: no logger yet
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", budget=TINY, verbose=0)
    with pytest.raises(ValueError, match="expected a model: call cb.evaluate"):
        cb.evaluate()
    est = cb.evaluate(model)
    assert est.n_rollouts > 0 and cb.last_estimate is est and len(cb.history.rows) == 1
    # with a logger, the scalars are finite: an infinite r_hi (no counterexample up to the cap) is left out
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    est = cb.evaluate()
    import pandas as pd

    df = pd.read_csv(tmp_path / "log" / "progress.csv")
    vals = df.select_dtypes("number").to_numpy(dtype=float)
    assert np.isfinite(vals[~np.isnan(vals)]).all()
    assert ("roa/r_hi" in df.columns) == np.isfinite(est.r_hi)


class _Recorder(BaseCallback):
    """A child callback that records what its parent had just estimated, and stops training at call ``stop_at``."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.stop_at = stop_at
        self.seen: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        self.seen.append((self.num_timesteps, self.parent.last_estimate.radius if self.parent else math.nan))
        return self.stop_at is None or self.n_calls < self.stop_at


def _chained(tmp_path, **kwargs):
    """The PD-set SAC (it never trains: learning_starts 10000) and a callback at TINY's horizon 40 (radius 0.0190 at
    every evaluation, as 0.0161 at horizon 100: > 0, and the first evaluation the one new best, measured)."""
    model = _pd_pretrained_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff", eval_freq=50,
                     budget=TINY, verbose=0, **kwargs)
    return model, cb


@pytest.mark.slow
def test_new_best_and_after_eval_children_run_as_in_eval_callback(tmp_path):
    best, after = _Recorder(), _Recorder()
    model, cb = _chained(tmp_path, callback_on_new_best=best, callback_after_eval=after, warm_start=False)
    assert best.parent is cb and after.parent is cb
    model.learn(250, callback=cb)
    radii = cb.history.column("radius").tolist()
    assert len(radii) == 5 and after.seen == list(zip([50, 100, 150, 200, 250], radii))
    # new best: strictly above every earlier radius, the first evaluation included (best starts at -inf)
    improved = [(t, r) for i, (t, r) in enumerate(after.seen) if r > max(radii[:i], default=-math.inf)]
    assert best.seen == improved and len(improved) >= 1
    assert best.model is model and after.model is model  # init_callback reached both children


@pytest.mark.slow
def test_a_child_returning_false_stops_training(tmp_path):
    after = _Recorder()
    model, cb = _chained(tmp_path, callback_on_new_best=_Recorder(stop_at=1), callback_after_eval=after)
    model.learn(500, callback=cb)
    assert model.num_timesteps == 50 and after.seen == []  # as EvalCallback: after_eval is skipped once stopping
    model, cb = _chained(tmp_path, callback_after_eval=_Recorder(stop_at=2))
    model.learn(500, callback=cb)
    assert model.num_timesteps == 100 and len(cb.estimates) == 2


@pytest.mark.slow
def test_tensorboard_run_logs_finite_roa_scalars_the_return_and_the_slice_figure(tmp_path):
    """A real SB3 run with the tensorboard logger, composed with SB3's EvalCallback; the event file read back."""
    from stable_baselines3.common.callbacks import EvalCallback
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = _pd_pretrained_sac(tensorboard_log=str(tmp_path / "tb"))
    cb = ROACallback("pendulum-v1", eval_freq=100, budget=TINY, n_eval_episodes=2,
                     figure_every=2, figure_resolution=15, verbose=0)
    ev = EvalCallback(gym.make("Pendulum-v1"), eval_freq=150, n_eval_episodes=1, verbose=0, warn=False)
    model.learn(300, callback=[cb, ev], tb_log_name="run")
    assert cb._grad_used == "autodiff"
    events = list((tmp_path / "tb" / "run_1").glob("events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(str(events[0]), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    scalars = acc.Tags()["scalars"]
    roa = [t for t in scalars if t.startswith("roa/")]
    for key in (*ROA_KEYS, "roa/at_cap", "roa/mean_return", "roa/std_return", "roa/mean_ep_length"):
        assert key in roa, key
    for key in roa:
        vals = [e.value for e in acc.Scalars(key)]
        assert vals and np.isfinite(vals).all(), (key, vals)
    assert [e.step for e in acc.Scalars("roa/radius")] == [100, 200, 300]
    assert [e.value for e in acc.Scalars("roa/radius")] == pytest.approx(cb.history.column("radius").tolist())
    assert [e.value for e in acc.Scalars("roa/mean_return")] == pytest.approx(cb.history.column("mean_return"))
    assert [e.value for e in acc.Scalars("roa/mean_ep_length")] == [200.0] * 3  # Pendulum-v1's time limit
    assert "eval/mean_reward" in scalars  # EvalCallback's own key, beside ours
    # the figure: at the first evaluation and every 2nd after it, a 640 x 560 PNG (6.4 x 5.6 in at 100 dpi)
    images = acc.Images("roa/slice")
    assert [e.step for e in images] == [100, 300]
    assert all((e.width, e.height) == (640, 560) and e.encoded_image_string[:8] == b"\x89PNG\r\n\x1a\n"
               for e in images)


@pytest.mark.slow
def test_logged_return_is_the_return_of_the_one_episode_loop(tmp_path):
    """roa/mean_return equals a plain gymnasium loop of model.predict over the same reset seeds."""
    model = _pd_pretrained_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    cb = ROACallback("pendulum-v1", budget={**TINY, "horizon": 100}, n_eval_episodes=1, seed=3, verbose=0)
    cb.evaluate(model)
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=3)
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, _ = env.step(model.predict(obs[None], deterministic=True)[0][0])
        total += float(r)
        done = term or trunc
    assert cb.last_return[0] == pytest.approx(total, rel=1e-9)
    df = pd.read_csv(tmp_path / "log" / "progress.csv")
    assert df["roa/mean_return"].iloc[-1] == pytest.approx(total, rel=1e-6)
    assert cb.history.rows[-1]["mean_return"] == pytest.approx(total, rel=1e-9)


@pytest.mark.slow
def test_summary_says_no_check_when_none_ran(tmp_path, caplog):
    model = _pd_pretrained_sac()
    cb = ROACallback(lambda pol, grad: pendulum_v1_loop(pol.torch_act), grad="autodiff",
                     budget={**TINY, "horizon": 100, "n_check": 0}, verbose=1)
    with caplog.at_level(logging.INFO, logger="roa_gym.callbacks"):
        logging.getLogger("roa_gym").propagate = True  # enable() stops propagation; caplog listens at the root
        try:
            est = cb.evaluate(model)
        finally:
            logging.getLogger("roa_gym").propagate = False
    assert est.check_n == 0
    line = next(r.getMessage() for r in caplog.records if r.name == "roa_gym.callbacks")
    assert "no check" in line and "0/0" not in line and "nan" not in line


@pytest.mark.parametrize(("kwargs", "msg"), [
    ({"n_eval_episodes": -1}, "expected n_eval_episodes an int >= 0, actual value: -1"),
    ({"figure_every": 1.5}, "expected figure_every an int >= 0, actual value: 1.5"),
    ({"n_eval_episodes": 2}, "expected eval_env= (a task or a zero-argument env factory) for the return episodes"),
    ({"callback_after_eval": print}, "expected callback_after_eval an SB3 BaseCallback or None"),
])
def test_bad_child_and_return_arguments_give_one_line_errors(kwargs, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        ROACallback(_gym_loop, **kwargs)


def test_protocol_gives_the_suites_cell_for_the_task():
    from pathlib import Path

    from roa_gym.callbacks import ROACallback

    suite = Path(__file__).resolve().parents[1] / "evaluations" / "suites" / "zoo-pendulum.toml"
    cb = ROACallback("pendulum-v1", protocol=suite, protocol_cell=1, verbose=0)
    # [protocol] under the second [[settings]] entry (l2 and linf, T = 100, autodiff); the first norm
    assert cb.budget() == {"restarts": 4, "steps": 20, "rtol": 0.002, "n_check": 1000, "delta": 0.05, "horizon": 100,
                           "p": "2"}
    assert cb.grad == "autodiff"
    over = ROACallback("pendulum-v1", protocol=suite, budget={"n_check": 0}, grad="fd-forward", verbose=0)
    assert over.budget()["n_check"] == 0 and over.budget()["horizon"] == 60 and over.grad == "fd-forward"
    with pytest.raises(ValueError, match=r"expected protocol_cell in 0\.\.2"):
        ROACallback("pendulum-v1", protocol=suite, protocol_cell=3, verbose=0)
    with pytest.raises(ValueError, match="expected a suite with a cell for task 'cubic'"):
        ROACallback("cubic", protocol=suite.parent / "zoo-and-mujoco.toml", verbose=0)  # entries for other tasks only


def test_a_zero_radius_says_why_in_the_callbacks_log(repo):
    """The shipped zoo SAC holds Pendulum-v1 about 0.18 rad off upright: under the task's delta = 0.01, x_e itself
    fails, and the callback logs radius 0. It says why, with the delta that would do, even with verbose=0."""
    from roa_gym.policies import load_policy

    model = load_policy(str(repo / "agents" / "rl-zoo" / "sac" / "Pendulum-v1_1")).model  # the safe loader's SB3 SAC
    cb = ROACallback("pendulum-v1", budget={"horizon": 60, "restarts": 1, "steps": 1, "n_check": 0}, grad="fd-forward",
                     n_envs=8, verbose=0)
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append  # the callback's own logger, whatever roa_gym.log.enable() did to propagation
    logger = logging.getLogger("roa_gym.callbacks")
    logger.addHandler(handler)
    try:
        est = cb.evaluate(model)
        again = cb.evaluate(model)
    finally:
        logger.removeHandler(handler)
    assert est.radius == 0 and "equilibrium-fails" in est.flags and again.radius == 0
    lines = [r.getMessage() for r in records if "Radius 0" in r.getMessage()]
    assert len(lines) == 1  # once without verbose
    loss = est.extra["equilibrium"]["loss"]
    assert f"a --delta above {loss:.3g}" in lines[0] and loss > 0.01
