"""Rollout workers as Ray actors and as a process pool: the same bits as the in-process engine.

Real envs and a real agent (the rl-zoo SAC actor on Pendulum-v1, float32), small batches. Ray is started
small (2 CPUs, no dashboard) once for this module and test_suites_ray.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from roa_gym.errors import RolloutWorkerDied
from roa_gym.policies import load_policy
from roa_gym.rollout import GymClosedLoop, PolicyLoader
from roa_gym.tasks import load_task

ray = pytest.importorskip("ray")
# The tests that use Ray share one local Ray (and test_suites_ray.py's): one xdist worker runs them all. The
# process-pool tests need no Ray, so they stay out of the group and the other worker can take them.
RAY = pytest.mark.xdist_group("ray")

REPO = Path(__file__).resolve().parents[1]
SAC = str(REPO / "agents/rl-zoo/sac/Pendulum-v1_1")
FIELDS = ("final", "terminated", "diverged", "steps", "returns", "actions")


@pytest.fixture(scope="module")
def task():
    return load_task("pendulum-v1")


@pytest.fixture(scope="module")
def x0():
    return np.random.default_rng(0).uniform([-3.0, -6.0], [3.0, 6.0], size=(37, 2))


@pytest.fixture(scope="module")
def reference(task, x0):
    """The in-process engine (one worker, this process)."""
    loop = GymClosedLoop(task, load_policy(SAC, env=task.make_env()), n_envs=16)
    ro = loop.rollout(x0, 40, return_trajectories=True)
    delta = float(np.median(task.spec.loss(ro.final)))  # half the rows fail: the outcome bits say something
    out = loop.simulate(x0, 40, delta=delta)
    return ro, out, loop.env_steps, delta


def _same(a, b):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _in_process_bits(loop, x0, reference, workers):
    """The loop's workers (Ray actors or processes) give the in-process rollout and outcome, bit for bit."""
    ro, out, steps, delta = reference
    got = loop.rollout(x0, 40, return_trajectories=True)
    sim = loop.simulate(x0, 40, delta=delta)
    assert loop.env_steps == steps  # the workers' steps, counted once
    assert len(set(loop._workers.pids)) == workers and os.getpid() not in loop._workers.pids
    timing = loop.timing()
    assert timing["policy_s"] > 0 and timing["env_s"] > 0  # the actors' clocks come back
    assert timing["render_s"] == 0  # a state task renders no frame
    _same(ro, got)
    np.testing.assert_array_equal(out.failed, sim.failed)
    np.testing.assert_array_equal(out.loss, sim.loss)
    assert 0 < out.failed.sum() < len(x0)


@RAY
@pytest.mark.slow
def test_one_ray_actor_gives_the_in_process_bits(local_ray, task, x0, reference):
    with GymClosedLoop(task, PolicyLoader(load_policy, (SAC,)), n_envs=16, workers=1, backend="ray") as loop:
        _in_process_bits(loop, x0, reference, 1)


@pytest.mark.slow
def test_process_pool_gives_the_in_process_bits_and_a_killed_worker_is_one_clear_error(task, x0, reference):
    """The same bits as in this process; then a worker SIGKILLed mid-call fails that call with one clear line,
    and the next call starts a fresh pool, which gives the same bits again. (One pool start serves both halves.)"""
    _, out, _, delta = reference
    # Long enough (256 rows of 20,000 steps: a minute or more per worker uninterrupted, against the 0.1 s of CPU the
    # kill waits for) that the kill lands mid-call, even on an idle machine where the batched stepper is fast.
    x1 = np.random.default_rng(2).uniform([-3.0, -6.0], [3.0, 6.0], size=(256, 2))
    with GymClosedLoop(task, SAC, n_envs=16, workers=2) as loop:  # a path: loaded in each worker process
        assert loop.backend == "process"
        _in_process_bits(loop, x0, reference, 2)

        victim = loop._workers.pids[0]
        errors = []

        def call():
            try:
                loop.simulate(x1, 20_000, delta=task.spec.delta)
            except RolloutWorkerDied as e:
                errors.append(str(e))

        t = threading.Thread(target=call)
        t.start()
        assert _kill_when_busy(victim, t)
        t.join(timeout=600)
        assert len(errors) == 1
        msg = errors[0]
        assert msg.startswith(f"a rollout worker died (pid {victim}, killed by SIGKILL)") and "\n" not in msg
        assert "backend='ray'" in msg
        again = loop.simulate(x0, 40, delta=delta)  # a fresh pool serves the next call, with the same bits
        assert len(again.failed) == len(x0) and victim not in loop._workers.pids and len(loop._workers.pids) == 2
        np.testing.assert_array_equal(out.loss, again.loss)
        np.testing.assert_array_equal(out.failed, again.failed)


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _kill_when_busy(pid: int, running: threading.Thread, ticks: int = 10) -> bool:
    """SIGKILL ``pid`` once it has spent ``ticks`` more CPU ticks (it is rolling out), while the call runs."""
    base = _cpu_ticks(pid)
    deadline = time.monotonic() + 120
    while running.is_alive() and time.monotonic() < deadline:
        if _cpu_ticks(pid) - base >= ticks:
            os.kill(pid, signal.SIGKILL)
            return True
        time.sleep(0.02)
    return False


@RAY
@pytest.mark.slow
def test_two_ray_actors_give_the_in_process_bits_and_one_killed_mid_call_is_restarted(local_ray, task, x0, reference):
    """Two actors give the in-process bits; then one SIGKILLed mid-call is restarted (a new process), its share is
    rerun, and the outcome is that of this process. (One start of the two actors serves both halves.)"""
    x1 = np.random.default_rng(1).uniform([-3.0, -6.0], [3.0, 6.0], size=(48, 2))
    T = 500  # each actor's share is ~1 s of CPU: killed after 0.1 s of it, well inside the call
    one = GymClosedLoop(task, load_policy(SAC, env=task.make_env()), n_envs=16)
    ref = one.simulate(x1, T, delta=task.spec.delta)
    with GymClosedLoop(task, PolicyLoader(load_policy, (SAC,)), n_envs=16, workers=2, backend="ray") as loop:
        _in_process_bits(loop, x0, reference, 2)
        before = loop.env_steps
        victim = loop._workers.pids[0]
        got = []
        t = threading.Thread(target=lambda: got.append(loop.simulate(x1, T, delta=task.spec.delta)))
        t.start()
        killed = _kill_when_busy(victim, t, ticks=10)
        t.join(timeout=600)
        assert killed, "the actor finished before it could be killed: give it more work"
        assert got, "simulate did not return"
        after = loop._workers.pids
        assert victim not in after and len(after) == 2  # restarted: a new process
        assert loop.env_steps - before == one.env_steps  # the share lost with the actor is counted once
    np.testing.assert_array_equal(ref.loss, got[0].loss)
    np.testing.assert_array_equal(ref.failed, got[0].failed)
    np.testing.assert_array_equal(ref.final, got[0].final)


@RAY
@pytest.mark.slow
def test_fd_estimate_on_ray_matches_in_process(local_ray):
    """An fd-forward estimate (B x (n + 1) rollouts per gradient) through plan_evaluation: the same radius,
    bracket and rollout count on two Ray actors as in this process."""
    from roa_gym.evaluate import plan_evaluation

    kw = dict(norms=["2"], episodes=0, grad="fd-forward", horizon=30, restarts=1, steps=2, rtol=0.2, n_check=0,
              probes=4, invariant=False)
    cards = {}
    for backend, workers in (("inline", 1), ("ray", 2)):
        plan = plan_evaluation(SAC, "pendulum-v1", workers=workers, backend=backend, **kw)
        if backend == "ray":
            assert plan.worker_policy is not None and plan.worker_policy.args[0] == SAC  # loaded in each actor
        cards[backend] = plan.run().estimates[0]
    a, b = cards["inline"], cards["ray"]
    assert (a.radius, a.r_lo, a.r_hi, a.n_rollouts) == (b.radius, b.r_lo, b.r_hi, b.n_rollouts)
    assert a.n_rollouts > 0 and a.grad == "fd-forward"


def test_bad_backend_is_a_clear_error(task):
    with pytest.raises(ValueError, match="expected backend 'inline', 'process' or 'ray', actual value: 'dask'"):
        GymClosedLoop(task, None, backend="dask")
    with pytest.raises(ValueError, match="expected workers=1 for backend 'inline'"):
        GymClosedLoop(task, None, workers=2, backend="inline")


@RAY
@pytest.mark.slow
def test_a_worker_that_cannot_load_its_policy_says_so_at_start(local_ray, task, tmp_path):
    missing = str(tmp_path / "no-such-agent.zip")
    for backend in ("ray", "process"):
        with pytest.raises(RuntimeError, match=r"a rollout worker failed to start \(pid \d+\)") as e:
            GymClosedLoop(task, missing, workers=1, backend=backend)
        assert "expected a policy file or folder at" in str(e.value)


@pytest.mark.slow
def test_ray_is_imported_only_for_the_ray_backend():
    code = ("import sys, numpy as np\n"
            "from roa_gym.rollout import GymClosedLoop\n"
            "from roa_gym.tasks import load_task\n"
            "from roa_gym.evaluate import plan_evaluation\n"
            "import roa_gym.cli, roa_gym.suites\n"
            "with GymClosedLoop(load_task('cubic'), None, n_envs=2, workers=2) as loop:\n"
            "    loop.simulate(np.zeros((3, 2)), 3, delta=1.0)\n"
            "print('ray' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


@RAY
@pytest.mark.slow
def test_cli_evaluate_on_ray_actors_writes_the_in_process_radius(local_ray, tmp_path):
    from roa_gym.cli import main
    from roa_gym.scorecard import Scorecard

    tiny = ["--agent", SAC, "--task", "pendulum-v1", "--grad", "fd-forward", "--horizon", "20", "--n-check", "0",
            "--restarts", "1", "--steps", "1", "--episodes", "0", "--quiet"]
    assert main(["evaluate", *tiny, "--out", str(tmp_path / "inline.json")]) == 0
    assert main(["evaluate", *tiny, "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray.json")]) == 0
    a, b = (Scorecard.load(tmp_path / f"{n}.json").estimates[0] for n in ("inline", "ray"))
    assert (a.radius, a.r_lo, a.r_hi, a.n_rollouts) == (b.radius, b.r_lo, b.r_hi, b.n_rollouts)


@RAY
@pytest.mark.slow
def test_a_suite_cell_can_ask_for_ray_workers(local_ray, tmp_path):
    """``backend = "ray"`` in a suite's settings: the rows (keys included) are those of the in-process run."""
    from test_suites_ray import _rows

    from roa_gym.suites import load_suite, run_suite

    suite = f"""
[suite]
name = "tiny"
leaderboard = "lb.csv"
scorecards = "cards"
figures = "none"

[protocol]
episodes = 0
restarts = 1
steps = 1
n_check = 0
invariant = false
grad = "fd-forward"
horizon = 20

[[agents]]
path = "{SAC}"
task = "pendulum-v1"

[[settings]]
BACKEND
"""
    for sub, line in (("inline", ""), ("ray", 'backend = "ray"\nworkers = 2')):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "tiny.toml").write_text(suite.replace("BACKEND", line))
        assert "1 evaluated now" in run_suite(load_suite(tmp_path / sub / "tiny.toml"))
    assert _rows(tmp_path / "inline" / "lb.csv") == _rows(tmp_path / "ray" / "lb.csv")
