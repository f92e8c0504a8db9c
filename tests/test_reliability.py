"""Reliability: strict config files, errors before the work, keys checked on read, exact worker results.

Real files only (tmp_path, symlinks, chmod, chattr where the filesystem allows it), real envs and agents,
small budgets. Mode bits are what the checks read, so the read-only cases hold when the tests run as root.

The CLI runs through :func:`roa_gym.cli.main` in this process (the ``cli`` fixture) unless the test needs a process
of its own: one killed (SIGKILL, SIGTERM), one that holds a claim or a lock while another run tries, one under
``ulimit -f``.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import pytest
from conftest import Run, run_main

import roa_gym  # noqa: E402
from roa_gym.errors import LeaderboardError, PolicyLoadError, SpecError
from roa_gym.leaderboard import Leaderboard
from roa_gym.suites import load_suite

REPO = Path(__file__).resolve().parents[1]
#: the checkout of the roa_gym under test (subprocesses import the same one)
CODE = Path(roa_gym.__file__).resolve().parents[1]
SAC = str(REPO / "agents/rl-zoo/sac/Pendulum-v1_1")
TINY = ["--horizon", "5", "--n-check", "0", "--restarts", "1", "--steps", "1", "--episodes", "1", "--quiet"]


def _row(i: int, **kw) -> dict:
    r = {"agent": f"agent-{i}", "agent_sha256": f"{i:064x}", "task": "pendulum-v1", "norm": "2", "T": 200,
         "delta": 0.01, "radius": 0.1 * i, "r_lo": 0.1 * i, "r_hi": 0.1 * i + 0.01, "seed": 0}
    r.update(kw)
    return r


@pytest.fixture
def cli(capsys, monkeypatch):
    """``cli(*ARGS, cwd=FOLDER)``: ``roa-gym ARGS`` through ``main()`` (what the console script calls) in this process,
    in FOLDER, without ``ROA_GYM_DEBUG``; argparse's errors exit with status 2. Torch's thread count is put back
    afterwards (``--threads`` sets it for the process)."""
    import torch

    monkeypatch.delenv("ROA_GYM_DEBUG", raising=False)
    threads = torch.get_num_threads()

    def run(*args: str, cwd: Path, timeout: float = 300) -> Run:
        """``timeout``: a run still going after that many seconds fails the test (the catalogue's hang kinds, e.g.
        T = 1e9, would otherwise hang the suite), as the subprocess timeout did."""
        def too_long(signum, frame):
            pytest.fail(f"roa-gym {' '.join(args)} still ran after {timeout:g} s: a hang")

        monkeypatch.chdir(cwd)
        old = signal.signal(signal.SIGALRM, too_long)
        signal.setitimer(signal.ITIMER_REAL, timeout)
        try:
            return run_main(args, capsys)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)

    yield run
    torch.set_num_threads(threads)


def _tree(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.stat().st_mode, p.read_bytes() if p.is_file() else b"")
            for p in sorted(root.rglob("*")) if not p.is_fifo()}


# ---- item 2: strict suite files and agent cards ------------------------------------------------------
SUITE = """
[suite]
name = "s"
root = "{root}"
{suite_extra}
[protocol]
episodes = 1
{protocol_extra}
[[agents]]
path = "roa_gym.cli:yin_nn_controller"
task = "pendulum-yin-state"
{agent_extra}
[[settings]]
norm = "2"
{settings_extra}
"""


@pytest.mark.parametrize(("where", "line", "message"), [
    ("suite_extra", 'leaderbord = "x.csv"', "unknown key 'leaderbord' in [suite] of"),
    ("suite_extra", 'leaderbord = "x.csv"', "did you mean 'leaderboard'?"),
    ("protocol_extra", "restart = 2", "unknown key 'restart' in [protocol] of"),
    ("protocol_extra", "restart = 2", "did you mean 'restarts'?"),
    ("settings_extra", "horizn = 5", "unknown key 'horizn' in [[settings]] entry 1 of"),
    ("agent_extra", 'taks = "x"', "unknown key 'taks' in [[agents]] entry 1 of"),
])
def test_suite_typos_name_the_file_table_and_nearest_key(tmp_path, where, line, message):
    fields = dict(root=REPO, suite_extra="", protocol_extra="", agent_extra="", settings_extra="")
    fields[where] = line
    p = tmp_path / "suite.toml"
    p.write_text(SUITE.format(**fields))
    with pytest.raises(LeaderboardError) as info:
        load_suite(p)
    msg = str(info.value)
    assert message in msg and str(p) in msg and "\n" not in msg


@pytest.mark.slow
def test_suite_typo_is_refused_by_the_cli_before_any_work(tmp_path, cli):
    p = tmp_path / "suite.toml"
    p.write_text(SUITE.format(root=REPO, suite_extra=f'leaderbord = "{tmp_path / "lb.csv"}"', protocol_extra="",
                              agent_extra="", settings_extra=""))
    before = _tree(tmp_path)
    r = cli("leaderboard", "run", str(p), "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "did you mean 'leaderboard'?" in r.stderr.strip().splitlines()[-1]
    assert _tree(tmp_path) == before


def test_agent_card_typos_are_refused(tmp_path):
    from roa_gym.bundles import load_bundle

    src = REPO / "agents/yin-nn-controller"
    for text_from, text_to, message in [
        ("frame_stack = 1", "frame_stak = 1", "unknown key 'frame_stak' in [observation] of"),
        ('postprocess = "clip"', 'postproces = "clip"', "did you mean 'postprocess'?"),
        ('algorithm = "TorchScript"', 'algorithm = "TorchScript"\nalgoritm = "x"', "did you mean 'algorithm'?"),
    ]:
        b = tmp_path / "bundle"
        shutil.rmtree(b, ignore_errors=True)
        shutil.copytree(src, b)
        card = b / "agent.toml"
        card.write_text(card.read_text().replace(text_from, text_to, 1))
        with pytest.raises(PolicyLoadError, match=message.replace("[", r"\[").replace("]", r"\]")):
            load_bundle(b)


# ---- item 3: checks before the first rollout; a late failure keeps the scorecard ---------------------
def test_read_only_folder_and_lock_file_are_refused_before_any_work(tmp_path):
    folder = tmp_path / "shared"
    folder.mkdir()
    lb = folder / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    os.chmod(folder, 0o555)  # the write makes a temp file and the .lock in the folder
    try:
        with pytest.raises(LeaderboardError, match=r"is read-only \(mode 0555\); chmod u\+w it"):
            Leaderboard(lb).check_writable()
        with pytest.raises(LeaderboardError, match="read-only"):
            Leaderboard(lb).upsert([_row(2)])
    finally:
        os.chmod(folder, 0o755)
    lock = Path(str(lb) + ".lock")
    lock.touch()
    os.chmod(lock, 0o444)
    with pytest.raises(LeaderboardError, match="expected a writable lock file"):
        Leaderboard(lb).check_writable()
    assert len(Leaderboard(lb).rows()) == 1


def test_immutable_csv_is_refused_up_front(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(lb)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here (needs root and a filesystem with the attribute)")
    try:
        with pytest.raises(LeaderboardError, match="cannot be written"):
            Leaderboard(lb).check_writable()
    finally:
        subprocess.run([chattr, "-i", str(lb)], check=True)


@pytest.mark.slow
def test_out_below_a_file_is_one_line_before_any_work(tmp_path, cli):
    (tmp_path / "afile").write_text("x")
    before = _tree(tmp_path)
    r = cli("evaluate", "--out", "afile/card.json", *TINY, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert "expected the --out path 'afile/card.json' inside a folder, actual value: 'afile' is a file" in line
    assert _tree(tmp_path) == before


@pytest.mark.slow
def test_a_second_run_with_the_same_new_out_stops_before_computing(tmp_path, cli):
    """The first run in a process of its own (it holds the claim while it computes), the second in this one."""
    out = tmp_path / "card.json"
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(CODE))
    # one norm: seconds of computing after the claim (the second run, in this process, gives up in well under one)
    first = subprocess.Popen([sys.executable, "-m", "roa_gym.cli", "evaluate", "--out", str(out), "--horizon", "100",
                              "--norm", "2", "--n-check", "3000", "--episodes", "1", "--quiet"], cwd=tmp_path, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not out.exists() and first.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert first.poll() is None and out.exists() and out.stat().st_size == 0  # claimed while it runs
        t0 = time.time()
        second = cli("evaluate", "--out", str(out), *TINY, cwd=tmp_path)
        assert second.returncode == 2 and "exists" in second.stderr and time.time() - t0 < 60
        assert first.poll() is None  # the second run gave up while the first was still computing
    finally:
        _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    from roa_gym.scorecard import Scorecard

    assert Scorecard.load(out).env.task == "pendulum-yin-state"


def test_scorecard_save_is_exclusive(tmp_path):
    from roa_gym.scorecard import Scorecard

    card = Scorecard.load(next((REPO / "evaluations/scorecards/zoo-pendulum").glob("*.json")))
    p = card.save(tmp_path / "a.json")
    with pytest.raises(FileExistsError, match="exists"):
        card.save(p)
    with pytest.raises(NotADirectoryError, match="is a file"):
        card.save(p / "b.json")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]  # no temporary file left behind


def make_controller_and_lock_the_leaderboard():
    """An agent factory (module:callable) that makes the leaderboard read-only while the run goes on:
    the up-front check passed, the write at the end fails."""
    os.chmod(os.environ["ROA_GYM_TEST_LOCK"], 0o444)
    from roa_gym.cli import yin_nn_controller

    return yin_nn_controller()


def test_a_write_failing_at_the_end_keeps_the_scorecard_and_says_where(tmp_path, monkeypatch, capsys):
    from roa_gym.cli import main
    from roa_gym.scorecard import Scorecard

    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    before = lb.read_bytes()
    monkeypatch.setenv("ROA_GYM_TEST_LOCK", str(lb))
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    out = tmp_path / "card.json"
    rc = main(["evaluate", "--agent", "test_reliability:make_controller_and_lock_the_leaderboard", "--task",
               "pendulum-yin-state", "--leaderboard", str(lb), "--out", str(out), *TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "was not updated" in err[0] and f"the computed scorecard is saved at {out}" in err[0]
    assert Scorecard.load(out).estimates and lb.read_bytes() == before


def test_a_scorecard_that_cannot_be_saved_at_the_end_is_rescued(tmp_path):
    import argparse

    from roa_gym.cli import _save_card
    from roa_gym.scorecard import Scorecard

    card = Scorecard.load(next((REPO / "evaluations/scorecards/zoo-pendulum").glob("*.json")))
    (tmp_path / "afile").write_text("x")  # --out's folder became a file meanwhile
    a = argparse.Namespace(out=str(tmp_path / "afile" / "card.json"), overwrite=False)
    out, problems = _save_card(a, card, None, None)
    try:
        assert problems and "could not write the scorecard" in problems[0]
        assert Scorecard.load(out).comparable() == card.comparable()
    finally:
        out.unlink()


@pytest.mark.slow
def test_suite_scorecards_below_a_file_are_refused_before_the_first_job(tmp_path, cli):
    (tmp_path / "afile").write_text("x")
    p = tmp_path / "suite.toml"
    p.write_text(SUITE.format(root=REPO, suite_extra=f'leaderboard = "{tmp_path / "lb.csv"}"\n'
                                                     f'scorecards = "{tmp_path / "afile" / "sc"}"',
                              protocol_extra="", agent_extra="", settings_extra=""))
    before = _tree(tmp_path)
    r = cli("leaderboard", "run", str(p), "--quiet", "--figures", "none", cwd=tmp_path)
    assert r.returncode == 2 and "is a file" in r.stderr.strip().splitlines()[-1], r.stderr
    assert _tree(tmp_path) == before


# ---- item 4: keys recomputed on read ------------------------------------------------------------------
def test_a_cut_key_is_an_error_naming_the_line(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1), _row(2)])
    text = lb.read_text()
    lb.write_text(text.rstrip("\n")[:-5] + "\n")  # the last line cut inside its key cell
    before = lb.read_bytes()
    with pytest.raises(LeaderboardError, match=r"expected line 3 of .* to carry the key of its fields"):
        Leaderboard(lb).upsert([_row(2)])  # before: passed validation and added row 2 a second time
    assert lb.read_bytes() == before


# ---- item 5: --agent none where the env needs an action -----------------------------------------------
@pytest.mark.slow
def test_agent_none_on_an_env_with_actions_is_one_line(tmp_path, cli):
    r = cli("evaluate", "--agent", "none", "--task", "pendulum-v1", *TINY, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert "expected an env that takes no action for an autonomous run" in line and "Box(1,)" in line
    assert not any(tmp_path.iterdir())


# ---- item 6: render sizes -----------------------------------------------------------------------------
@pytest.mark.slow
def test_check_env_names_a_zero_render_size(tmp_path, cli):
    t = tmp_path / "zero.toml"
    t.write_text((REPO / "envs/pendulum-yin-pixels.toml").read_text().replace("width = 84", "width = 0"))
    r = cli("check-env", str(t), cwd=tmp_path)
    assert r.returncode == 2 and "expected [render] width to be an integer in [1, 8192]" in r.stderr, r.stderr


# ---- item 7: API inputs -------------------------------------------------------------------------------
def test_cubic_dimension_too_large_for_memory_is_refused_before_allocating():
    from roa_gym.tasks import load_task

    t0 = time.perf_counter()
    with pytest.raises(SpecError, match=r"n=100000 needs about .* GiB .* use n <= \d+"):
        load_task("cubic:n=100000")
    assert time.perf_counter() - t0 < 5
    assert load_task("cubic:n=50").spec.n == 50


@pytest.mark.parametrize(("kw", "message"), [
    ({"max_levels": 0}, "expected max_levels >= 1"),
    ({"n_check": 2.5}, "expected n_check >= 0 (an integer), actual value: 2.5"),
    ({"restarts": 1.7}, "expected restarts >= 0 (an integer)"),
])
def test_estimate_roa_counts_are_checked(kw, message):
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task

    loop = load_task("cubic").torch_loop()
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        estimate_roa(loop, **kw)


@pytest.mark.parametrize("step", ["grows", "shrinks"])
def test_a_torch_loop_of_the_wrong_width_is_named_at_its_first_step(step):
    """A step doubling its columns used to run until the machine ran out of memory (2^T columns)."""
    import torch

    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task

    f = (lambda x: torch.cat([x, x], 1)) if step == "grows" else (lambda x: 0.5 * x[:, :1])
    loop = TorchClosedLoop(f, load_task("cubic").spec)
    with pytest.raises(ValueError, match=r"expected the closed loop's step\(x\) to return a tensor of the input's "
                                         r"shape \(\d+, 2\) .* at step 1"):
        estimate_roa(loop, horizon=5, n_check=0, max_levels=2)  # T = 5: before the check, 64 columns, not 2^100


# ---- item 8: --workers and n_envs do not change an outcome --------------------------------------------
@pytest.mark.slow
def test_float32_policy_outcomes_do_not_depend_on_n_envs_or_workers():
    """The zoo's float32 SAC actor rounds differently at other batch sizes; the engine evaluates it on
    fixed-size blocks, so chunking (n_envs) and worker shares give the same bits."""
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop, PolicyLoader
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    pol = load_policy(SAC, env=task.make_env())
    x0 = np.random.default_rng(0).uniform([-1.0, -2.0], [1.0, 2.0], size=(30, 2))
    ref = GymClosedLoop(task, pol, n_envs=64).rollout(x0, 20, return_trajectories=True)
    small = GymClosedLoop(task, pol, n_envs=7).rollout(x0, 20, return_trajectories=True)
    with GymClosedLoop(task, PolicyLoader(load_policy, (SAC,)), n_envs=64, workers=2) as loop:
        two = loop.rollout(x0, 20, return_trajectories=True)
    for got in (small, two):
        np.testing.assert_array_equal(ref.actions, got.actions)
        np.testing.assert_array_equal(ref.final, got.final)


# ---- item 9: minor --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "message"), [
    (["--scale", ""], "expected --scale 'spec', 'identity' or 2 comma-separated positive numbers, actual value: ''"),
    (["--delta", "inf"], "expected --delta to be a finite number > 0, actual value: 'inf' (infinite)"),
])
@pytest.mark.slow
def test_minor_flags(tmp_path, args, message, cli):
    r = cli("evaluate", *args, *TINY, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_more_workers_than_cores_warns(tmp_path, capsys):
    from roa_gym.cli import main

    n = (os.cpu_count() or 1) + 1
    rc = main(["evaluate", "--workers", str(n), "--out", str(tmp_path / "c.json"), *TINY])
    assert rc == 0
    assert f"warning: --workers {n} is more than the {n - 1} CPU cores" in capsys.readouterr().err


def test_cli_shows_a_bug_as_a_traceback_not_a_user_error():
    """A TypeError inside roa_gym is a bug: the CLI no longer turns it into a one-line 'user error'."""
    from roa_gym import cli

    def broken(a):
        raise TypeError("a bug")

    old = cli.COMMANDS["envs"]
    cli.COMMANDS["envs"] = broken
    try:
        with pytest.raises(TypeError, match="a bug"):
            cli.main(["envs"])
    finally:
        cli.COMMANDS["envs"] = old


# ==== issue 34: data lost or corrupted ===============================================================
def _card():
    from roa_gym.scorecard import Scorecard

    return Scorecard.load(next((REPO / "evaluations/scorecards/zoo-pendulum").glob("*.json")))


@pytest.mark.parametrize(("mode", "nlink", "words"), [
    (stat.S_IFCHR | 0o666, 1, "is a character device, not a regular file"),  # /dev/null, /dev/full: never written
    (stat.S_IFBLK | 0o660, 1, "is a block device"),
    (stat.S_IFIFO | 0o644, 1, "is a FIFO (named pipe)"),
    (stat.S_IFSOCK | 0o755, 1, "is a socket"),
    (stat.S_IFDIR | 0o755, 2, "is a folder"),
    (stat.S_IFREG | 0o644, 2, "has 2 hard links"),
    (stat.S_IFREG | 0o644, 1, ""),
])
def test_what_a_rename_would_damage_is_told_from_the_stat_mode(mode, nlink, words):
    """The check a save runs before writing, as a function of the stat result: a stand-in for the devices a root
    run with --out /dev/null --overwrite used to replace by a regular file."""
    from roa_gym.paths import replace_problem

    got = replace_problem(mode, nlink)
    assert (words in got and got) if words else got == ""


def test_overwrite_onto_a_fifo_a_symlink_or_a_hard_link(tmp_path):
    from roa_gym.paths import UnsafePathError

    card = _card()
    os.mkfifo(tmp_path / "pipe")
    with pytest.raises(UnsafePathError, match="is a FIFO"):
        card.save(tmp_path / "pipe", overwrite=True)  # before: replaced by a regular 0644 file, exit 0
    assert stat.S_ISFIFO(os.lstat(tmp_path / "pipe").st_mode)
    target = tmp_path / "shared.json"
    target.write_text("old")
    os.chmod(target, 0o640)
    (tmp_path / "link.json").symlink_to(target)
    card.save(tmp_path / "link.json", overwrite=True)  # written through: the link stays a link, the mode stays
    assert (tmp_path / "link.json").is_symlink() and stat.S_IMODE(target.stat().st_mode) == 0o640
    assert type(card).load(target).comparable() == card.comparable()
    os.link(target, tmp_path / "other.json")
    before = target.read_bytes()
    with pytest.raises(UnsafePathError, match="has 2 hard links"):
        card.save(tmp_path / "other.json", overwrite=True)
    assert (tmp_path / "other.json").read_bytes() == before and target.stat().st_nlink == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "other.json", "pipe", "shared.json"]


@pytest.mark.slow
def test_cli_refuses_out_onto_a_fifo_with_overwrite(tmp_path, cli):
    os.mkfifo(tmp_path / "o.json")
    r = cli("evaluate", *TINY, "--out", str(tmp_path / "o.json"), "--overwrite", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "is a FIFO" in r.stderr, r.stderr
    assert stat.S_ISFIFO(os.lstat(tmp_path / "o.json").st_mode) and len(list(tmp_path.iterdir())) == 1


_CLAIM_AND_SLEEP = ("from roa_gym.scorecard import claim_path; import time; c = claim_path({!r}); "
                    "print(1, flush=True); time.sleep(120)")


def test_a_claim_left_by_a_killed_run_is_taken_over_and_a_live_one_is_not(tmp_path):
    from roa_gym.scorecard import claim_path, claim_state

    out = tmp_path / "o.json"
    env = dict(os.environ, PYTHONPATH=str(CODE))
    p = subprocess.Popen([sys.executable, "-c", _CLAIM_AND_SLEEP.format(str(out))], env=env, stdout=subprocess.PIPE)
    try:
        assert p.stdout.readline().strip() == b"1"
        assert out.stat().st_size == 0 and claim_state(out) == "held"
        with pytest.raises(FileExistsError, match="claimed by another evaluate run still in progress"):
            claim_path(out)
    finally:
        p.kill()
        p.wait()
    assert claim_state(out) == "stale"  # kill -9: the empty file stays, its lock went with the process
    c = claim_path(out)  # before: "expected a new --out path ... exists" for ever after
    assert claim_state(out) == "held"
    c.release()
    assert not out.exists()
    out.write_text("{}")
    assert claim_state(out) == "taken"


def test_an_empty_scorecard_is_one_line_not_a_json_traceback(tmp_path):
    from roa_gym.scorecard import Scorecard

    (tmp_path / "o.json").touch()
    with pytest.raises(ValueError, match="is empty .* rerun the evaluation with this --out"):
        Scorecard.load(tmp_path / "o.json")


def _wait_for(cond, timeout: float = 120) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


LONG = ["--horizon", "100", "--n-check", "3000", "--episodes", "1", "--quiet"]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_run_killed_or_terminated_does_not_block_its_rerun(tmp_path, sig, cli):
    out = tmp_path / "o.json"
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(CODE))
    p = subprocess.Popen([sys.executable, "-m", "roa_gym.cli", "evaluate", "--out", str(out), *LONG], cwd=tmp_path,
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert _wait_for(out.exists) and p.poll() is None
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    if sig == signal.SIGTERM:  # handled as Ctrl-C is: the claim released, one line, exit 128 + 15
        assert p.returncode == 143 and not out.exists(), err
        assert err.strip().splitlines()[-1] == "roa-gym evaluate: stopped by SIGTERM; nothing half-written was left " \
                                               "behind"
    else:
        assert p.returncode == -9 and out.stat().st_size == 0
    r = cli("evaluate", "--out", str(out), *TINY, cwd=tmp_path)  # before: "... 'o.json' exists"
    assert r.returncode == 0, r.stderr
    from roa_gym.scorecard import Scorecard

    assert Scorecard.load(out).estimates


@pytest.mark.slow
def test_a_write_error_keeps_the_result_in_one_line_and_leaves_no_debris(tmp_path):
    """``ulimit -f 8``: the save and the rescue both fail (File too large); before: two chained tracebacks, a
    truncated .o.json.<pid>.tmp and /tmp/roa-gym-scorecard-*.json, no complete JSON anywhere."""
    import json
    import resource

    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(CODE), TMPDIR=str(tmp), PYTHONDONTWRITEBYTECODE="1")
    env.pop("ROA_GYM_DEBUG", None)

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))

    r = subprocess.run([sys.executable, "-m", "roa_gym.cli", "evaluate", *TINY, "--out", "o.json"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert "could not write the scorecard to o.json (File too large)" in line
    assert "its JSON is printed on stdout" in line and "Traceback" not in r.stderr
    assert not list(work.iterdir()) and not list(tmp.iterdir())  # no claim, no temp file, no partial rescue
    card = json.loads(r.stdout)
    assert card["schema"] == "roa_gym.scorecard/1" and card["estimates"]


def test_a_hard_linked_leaderboard_is_refused_not_split(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    os.link(lb, tmp_path / "other.csv")
    before = lb.read_bytes()
    with pytest.raises(LeaderboardError, match="has 2 hard links"):
        Leaderboard(lb).upsert([_row(2)])  # before: lb.csv got a new inode, other.csv kept the old rows
    assert lb.read_bytes() == before and lb.stat().st_nlink == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lb.csv", "lb.csv.lock", "other.csv"]


# ==== issue 34: hangs ==================================================================================
def test_an_absurd_horizon_is_refused_everywhere_it_can_be_given(tmp_path):
    from roa_gym.config import AttackConfig, ConfigError
    from roa_gym.specs import MAX_HORIZON, spec_from_dict
    from roa_gym.tasks import load_task

    with pytest.raises(ConfigError, match=rf"expected horizon T <= {MAX_HORIZON} .*actual value: 1000000000"):
        AttackConfig(horizon=10**9)  # before: T = 10^9, the bar at level 0 for more than 5 minutes
    assert AttackConfig(horizon=MAX_HORIZON).horizon == MAX_HORIZON
    with pytest.raises(SpecError, match=rf"expected horizon T <= {MAX_HORIZON} \(a cost guard"):
        spec_from_dict({"names": ["a"], "equilibrium": [0.0], "horizon": 1e9})
    t = tmp_path / "t.toml"
    t.write_text('[env]\nid = "Pendulum-v1"\n[spec]\nhorizon = 1e9\n')
    with pytest.raises(ValueError, match=rf"<= {MAX_HORIZON}"):
        load_task(str(t))


@pytest.mark.slow
def test_cli_and_suite_refuse_horizon_1e9_before_any_work(tmp_path, cli):
    r = cli("evaluate", *TINY, "--horizon", "1e9", "--out", str(tmp_path / "o.json"), cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and "expected horizon T <= 100000" in r.stderr and not any(tmp_path.iterdir()), r.stderr
    p = tmp_path / "suite.toml"
    p.write_text(SUITE.format(root=REPO, suite_extra=f'leaderboard = "{tmp_path / "lb.csv"}"', agent_extra="",
                              protocol_extra="horizon = 1e9", settings_extra=""))
    r = cli("leaderboard", "run", str(p), "--quiet", "--figures", "none", cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and "100000" in r.stderr.strip().splitlines()[-1], r.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["suite.toml"]


def test_threads_are_capped_at_the_cores():
    from roa_gym.threads import cap_threads, torch_threads

    cores = os.cpu_count() or 1
    n, warning = cap_threads(100_000, what="--threads")
    assert n == cores and f"--threads 100000 is more than the {cores} CPU cores here; using {cores}" in warning
    assert cap_threads(cores) == (cores, "")
    import torch

    with torch_threads(5000):  # before: 5000 torch threads, a run that did not finish in 5 minutes
        assert torch.get_num_threads() == cores


@pytest.mark.slow
def test_cli_threads_100000_runs_capped_with_a_warning(tmp_path, cli):
    r = cli("--threads", "100000", "evaluate", *TINY, "--out", str(tmp_path / "o.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr  # before: a segfault after using up the process limit
    assert "warning: --threads 100000 is more than the" in r.stderr


def _stat(pid: int | str) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state, ppid, ...), None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()


def _children(pid: int) -> list[int]:
    """The live (not zombie) processes whose parent is ``pid``, from /proc."""
    return [int(d) for d in os.listdir("/proc") if d.isdigit() and (f := _stat(d)) and int(f[1]) == pid
            and f[0] != "Z"]


def _alive(pid: int) -> bool:
    f = _stat(pid)
    return f is not None and f[0] != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_kill_9_of_evaluate_with_workers_leaves_no_process(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(CODE))
    p = subprocess.Popen([sys.executable, "-m", "roa_gym.cli", "evaluate", "--agent", SAC, "--task", "pendulum-v1",
                          "--horizon", "30", "--workers", "2", "--episodes", "0", "--quiet", "--out",
                          str(tmp_path / "o.json")], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        assert _wait_for(lambda: len(_children(p.pid)) >= 2, timeout=120), "the workers did not start"
        kids = _children(p.pid)  # the 2 workers and the pool's resource tracker
    finally:
        p.kill()
        p.wait()
    # before: the workers (about 330 MB each) and the resource tracker were alive 5 minutes later
    assert _wait_for(lambda: not any(_alive(k) for k in kids), timeout=15), [k for k in kids if _alive(k)]


_HOLD_LOCK = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
              "fcntl.flock(fd, fcntl.LOCK_EX); print(1, flush=True); time.sleep(120)")


def _hold(lock: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(lock)], stdout=subprocess.PIPE)
    assert p.stdout.readline().strip() == b"1"
    return p


def test_a_held_leaderboard_lock_is_said_with_its_holder_and_times_out(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    before = lb.read_bytes()
    holder = _hold(Path(str(lb) + ".lock"))
    said: list[str] = []
    try:
        t0 = time.perf_counter()
        with pytest.raises(LeaderboardError, match=rf"within 1 s, actual value: pid {holder.pid} .*holds "):
            Leaderboard(lb, timeout=1, on_wait=said.append).upsert([_row(2)])  # before: silent
        assert 0.9 < time.perf_counter() - t0 < 8
    finally:
        holder.kill()
        holder.wait()
    assert len(said) == 1 and f"waiting up to 1 s for the leaderboard lock {lb}.lock, held by pid {holder.pid}" \
        in said[0]
    assert lb.read_bytes() == before
    assert Leaderboard(lb, timeout=3).upsert([_row(2)])  # the holder gone: the lock is free again


@pytest.mark.slow
def test_evaluate_waiting_on_a_held_lock_says_so_and_keeps_the_scorecard(tmp_path, cli, monkeypatch):
    """The lock held by another process; the evaluate in this one."""
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1)])
    holder = _hold(Path(str(lb) + ".lock"))
    monkeypatch.setenv("ROA_GYM_LOCK_TIMEOUT", "1")
    try:
        r = cli("evaluate", *TINY, "--leaderboard", str(lb), "--out", str(tmp_path / "o.json"), cwd=tmp_path)
    finally:
        holder.kill()
        holder.wait()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 2, r.stderr
    assert f"waiting up to 1 s for the leaderboard lock {lb}.lock, held by pid {holder.pid}" in lines[0]
    assert "was not updated" in lines[1] and f"the computed scorecard is saved at {tmp_path / 'o.json'}" in lines[1]
    from roa_gym.scorecard import Scorecard

    assert Scorecard.load(tmp_path / "o.json").estimates and len(Leaderboard(lb).rows()) == 1


# ==== issue 34: accepted nonsense, tracebacks and misleading messages ==================================
@pytest.mark.parametrize(("where", "line", "words"), [
    ("protocol_extra", "seeds = [0.5, 0.7]", ("expected seeds in [protocol] of", "actual value: [0.5, 0.7]")),
    ("settings_extra", "seeds = true", ("expected seeds in [[settings]] entry 1 of",)),  # ^ was one job, seed 0
    ("settings_extra", "seeds = []", ("a non-empty list of them, actual value: []",)),
    ("suite_extra", "leaderboard = 3", ("expected leaderboard in [suite] of", "to be a path, actual value: 3")),
    ("suite_extra", "figures = true", ("expected figures in [suite] of", 'to be a folder path or "none"')),
    ("suite_extra", "scorecards = ''", ("expected scorecards in [suite]", "to be a path, actual value: ''")),
    ("suite_extra", 'slices = "yes"', ("expected slices in [suite] of", "to be true or false")),
    ("agent_extra", 'tasks = "pendulum-yin-state"', ("write tasks = ['pendulum-yin-state']",)),  # was task 'p'
    ("agent_extra", "task = 3", ("expected task in [[agents]] entry 1 of", "to be a string, actual value: 3")),
])
def test_suite_values_of_the_wrong_type_are_one_line(tmp_path, where, line, words):
    fields = dict(root=REPO, suite_extra="", protocol_extra="", agent_extra="", settings_extra="")
    fields[where] = line
    p = tmp_path / "suite.toml"
    p.write_text(SUITE.format(**fields).replace('task = "pendulum-yin-state"\n', "") if "task = 3" in line
                 else SUITE.format(**fields))
    with pytest.raises(LeaderboardError) as info:  # before: a TypeError for leaderboard = 3 and figures = true
        load_suite(p)
    msg = str(info.value)
    assert all(w in msg for w in words) and "\n" not in msg, msg


def test_roa_callback_checks_its_task_when_built():
    from roa_gym.callbacks import ROACallback
    from roa_gym.errors import TaskError

    with pytest.raises(TaskError, match="unknown task 'no-such-task'"):
        ROACallback("no-such-task", eval_freq=150, verbose=0)  # before: at the first evaluation, 150 steps later


def raising_policy(obs):
    """A module:callable policy whose own code raises."""
    raise RuntimeError("boom")


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.slow
def test_a_policy_that_raises_is_one_line_naming_it(tmp_path, workers, cli, monkeypatch):
    """In this process (its workers started as any run starts them); with --debug the exception leaves main(), as the
    console script's traceback and exit status 1."""
    from roa_gym.cli import main

    monkeypatch.syspath_prepend(str(Path(__file__).parent))  # test_reliability:raising_policy, for the workers too
    args = ["evaluate", "--agent", "test_reliability:raising_policy", "--task", "pendulum-v1", *TINY, "--workers",
            str(workers), "--episodes", str(2 - workers), "--out", str(tmp_path / "o.json")]
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()  # before: a 25-line traceback
    assert "the agent 'test_reliability:raising_policy' raised RuntimeError: boom in raising_policy" in line
    assert "test_reliability.py:" in line and "--debug shows the traceback" in line
    assert ("given observations of shape" in line) == (workers == 1) and not any(tmp_path.iterdir())
    with pytest.raises(Exception) as info:  # not SystemExit, not a return: the traceback is shown
        main(["--debug", *args])
    assert "boom" in "".join(traceback.format_exception(info.value))


@pytest.mark.slow
def test_misleading_messages_of_the_cli(tmp_path, cli):
    (tmp_path / "adir").mkdir()
    r = cli("evaluate", "--task", str(tmp_path / "adir"), *TINY, cwd=tmp_path)
    assert r.returncode == 2 and "(a folder: pass the .toml file inside it)" in r.stderr, r.stderr  # was no such file
    r = cli("evaluate", "--scale", "-1,1", *TINY, cwd=tmp_path)  # was argparse's "expected at least one argument"
    assert r.returncode == 2 and "expected --scale 'spec', 'identity' or 2 comma-separated positive numbers" \
        in r.stderr and "actual value: '-1,1'" in r.stderr, r.stderr
    (tmp_path / "lb.csv").symlink_to(tmp_path / "lb.csv")
    r = cli("leaderboard", "show", "--leaderboard", str(tmp_path / "lb.csv"), cwd=tmp_path)
    assert r.returncode == 2 and "a symlink loop" in r.stderr and "does not exist" not in r.stderr, r.stderr
