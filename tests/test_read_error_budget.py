"""evaluations/read_error_budget.py: its stationary spread, computed on the loop's linearisation, is what the real
simulator's loop does under the same read noise."""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np
import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
AGENT = ROOT / "agents" / "lqr-cartpole-double-positions-robust"
READ = [0, 2, 4, 5, 7, 9, 10, 12, 14]  # the stacked observation's cart position and sines


def _script():
    spec = importlib.util.spec_from_file_location("read_error_budget", ROOT / "evaluations" / "read_error_budget.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_the_linearised_spread_is_the_simulated_loops_under_read_noise():
    """E||x||^2 / sigma^2 from the Lyapunov equation against the mean loss of 32 rollouts of the real dm_control loop
    from x_e, 120 agent steps each (3.6 of its time constants: rho = 0.973), with i.i.d. errors of std 0.0005 on the 9
    reads."""
    from roa_gym.policies import ObservationNoise, load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    script = _script()
    build = script._build_module()
    A, B, G, _ = build.linearisation()
    L = torch.jit.load(str(AGENT / "model.pt")).L.detach().numpy().astype(float).ravel()
    c = script.spread(L, A, B, G, build)
    assert 10_000 < c < 40_000, c  # the results file's 18,135 for this teacher
    sigma, task = 0.0005, load_task("cartpole-double-positions-r4")
    noisy = ObservationNoise(load_policy(AGENT), sigma, entries=READ, seed=0)
    xe = np.repeat(np.asarray(task.spec.xe, float)[None], 32, axis=0)
    with GymClosedLoop(task, noisy, n_envs=16) as loop:
        final = loop.rollout(xe, 120).final
    simulated = float(task.spec.loss(final).mean()) / sigma**2
    assert 0.6 < simulated / c < 1.6, (simulated, c)
    # a loop that is not stable has no spread
    assert script.spread(np.zeros(9), A, B, G, build) == float("inf")


@pytest.mark.slow
def test_the_observer_based_spread_is_the_simulated_loops_and_staircase_reads_exact_at_xe_hold_it():
    """The Kalman filter + LQR loop's E||x||^2 / sigma^2 (the Lyapunov equation) against the real dm_control loop under
    i.i.d. read errors of std 0.0005: the mean of ||x_t||^2 over steps 100-149 of 24 rollouts from x_e (a design with
    a fast filter, spectral radius 0.96, so that 100 steps reach the stationary spread). Then the same controller
    with the staircase, its reads made exact at x_e, stays at x_e bit for bit, and with the staircase as it falls
    there it does not."""
    script = _script()
    build = script._build_module()
    A, B, G, _ = build.linearisation()
    c, K, M = script.lqg(A, B, G, (10.0, 10.0, 1.0, 1e-2))
    assert 3_000 < c < 8_000, c
    sigma, rng = 0.0005, np.random.default_rng(0)
    clean = script.StaircaseLoop(A, B, G, K, M, np.zeros(3))
    tail = [clean.losses(np.zeros(6), np.zeros(3), T=150, noise=rng.normal(0, sigma, (151, 3)))[100:].mean()
            for _ in range(24)]
    assert 0.6 < np.mean(tail) / sigma**2 / c < 1.6, (np.mean(tail) / sigma**2, c)
    step = script.staircase_step()
    assert np.all((0.004 < step) & (step < 0.012)), step  # rms 0.002 of the frames x sqrt(12)
    stair = script.StaircaseLoop(A, B, G, K, M, step)
    offset = 0.37 * step
    assert np.all(stair.losses(np.zeros(6), offset, exact_at_xe=True, T=20) == 0.0)
    assert stair.losses(np.zeros(6), offset, T=20).max() > 1e-4
    # reads that see nothing give no filter, and no spread
    assert script.lqg(A, B, 0 * G, (10.0, 10.0, 1.0, 1e-2))[0] == float("inf")
