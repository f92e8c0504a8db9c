"""Bad inputs, as a hostile but realistic user gives them: what roa_gym says and whether anything on disk changed.

Each kind runs in a fresh temporary folder (its fixtures made there: CSVs, task, suite and agent files,
read-only folders, FIFOs, symlinks), as its own process: the ``roa-gym`` command for CLI flags and files,
``python -c`` for the Python API. The folder (every path, mode, symlink target and byte) and the checkout's
shipped leaderboards are snapshot before and after. A kind passes when it is refused with one line on
stderr, exit status 2, no traceback and nothing changed; the kinds that are meant to run (a warning,
a symlink written through) or that are a scenario of a few processes (a signal mid-run and a rerun, a
write error, a held lock, workers whose parent is killed: a short Python driver asserts what must hold)
pass when they do what they say. Every kind runs in a session of its own: a process of it still alive
after it ended fails it (and is killed), and a kind still running after ``KIND_TIMEOUT_S`` hangs. Nothing
under ``/dev`` is touched: the device kind makes its node in the temporary folder.

    python evaluations/reliability.py              # writes evaluations/results/reliability.md

Budgets are tiny (``--horizon 5 --n-check 0``): a run that is not refused finishes in seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAC = str(REPO / "agents/rl-zoo/sac/Pendulum-v1_1")
DQN = str(REPO / "agents/rl-zoo/dqn/CartPole-v1_1")
YIN = REPO / "agents/yin-nn-controller"
TINY = ["--horizon", "5", "--n-check", "0", "--restarts", "1", "--steps", "1", "--episodes", "1", "--quiet"]
WATCHED = [REPO / "evaluations/leaderboard.csv", REPO / "evaluations/leaderboard-shipped.csv"]


@dataclass
class Kind:
    category: str
    name: str
    what: str
    setup: Callable[[Path], tuple[str, object]]  # -> ("cli", args) | ("py", code)
    expect: str = "error"  # "error" | "warn" (runs, with a warning line) | "ok" (runs)
    needle: str = ""  # for warn / ok: text the output must hold


KINDS: list[Kind] = []


def kind(category: str, name: str, what: str, expect: str = "error", needle: str = ""):
    def deco(fn):
        KINDS.append(Kind(category, name, what, fn, expect, needle))
        return fn

    return deco


# ---- fixtures -----------------------------------------------------------------------------------------
def good_csv(p: Path, n: int = 2) -> Path:
    from roa_gym.leaderboard import Leaderboard

    Leaderboard(p).upsert([{"agent": f"a{i}", "agent_sha256": f"{i:064x}", "task": "pendulum-v1", "norm": "2",
                            "T": 40, "delta": 0.05, "radius": 0.5, "r_lo": 0.5, "r_hi": 0.51, "seed": 0}
                           for i in range(n)])
    return p


def task_file(d: Path, text: str, name: str = "t.toml") -> Path:
    p = d / name
    p.write_text(textwrap.dedent(text))
    return p


def suite_file(d: Path, *, suite: str = "", protocol: str = "", agents: str | None = None, settings: str = "",
               raw: str | None = None) -> Path:
    p = d / "suite.toml"
    if raw is not None:
        p.write_text(raw)
        return p
    if agents is None:
        agents = '[[agents]]\npath = "roa_gym.cli:yin_nn_controller"\ntask = "pendulum-yin-state"\n'
    p.write_text(f'[suite]\nname = "s"\nroot = "{REPO}"\nleaderboard = "{d / "lb.csv"}"\n'
                 f'scorecards = "{d / "sc"}"\nfigures = "none"\n{suite}\n'
                 f"[protocol]\nepisodes = 1\nhorizon = 5\nn_check = 0\nrestarts = 1\nsteps = 1\n{protocol}\n"
                 f'{agents}\n[[settings]]\nnorm = "2"\n{settings}\n')
    return p


def bundle(d: Path, old: str = "", new: str = "") -> Path:
    b = d / "bundle"
    shutil.copytree(YIN, b)
    card = b / "agent.toml"
    if old:
        card.write_text(card.read_text().replace(old, new, 1))
    return b


def tiny_with(flag: str, value: str) -> list[str]:
    """TINY with ``flag`` set to ``value`` (its own value dropped: argparse keeps the last)."""
    out, skip = [], False
    for x in TINY:
        if skip:
            skip = False
            continue
        if x == flag:
            skip = True
            continue
        out.append(x)
    return [*out, flag, value]


def ev(*args: str) -> tuple[str, list[str]]:
    return "cli", ["evaluate", *args]


# ---- CLI flags ----------------------------------------------------------------------------------------
for flag, value, why in [
    ("--horizon", "0", "a zero horizon"), ("--delta", "-1", "a negative threshold"), ("--delta", "nan", "NaN"),
    ("--delta", "inf", "an infinite threshold"), ("--restarts", "-2", "negative restarts"),
    ("--restarts", "1.5", "fractional restarts"), ("--norm", "3", "an unsupported norm"),
    ("--scale", "1,2,3", "a scaling of the wrong length"), ("--scale", "", "an empty scaling"),
    ("--grad", "bogus", "an unknown gradient mode"), ("--n-envs", "0", "no env copies"),
    ("--seed", "-1", "a negative seed"), ("--episodes", "-1", "negative episodes"), ("--threads", "0", "no threads"),
    ("--check-budget", "-1", "a negative check budget"), ("--rtol", "1.5", "rtol >= 1"),
]:
    def _setup(d, flag=flag, value=value):
        return ev(*tiny_with(flag, value), "--out", str(d / "c.json"))

    kind("CLI flags", f"evaluate {flag} {value!r}", f"`roa-gym evaluate {flag} '{value}'`: {why}")(_setup)


@kind("CLI flags", "evaluate --horizn 5", "a misspelt flag (`--horizn`)")
def _(d):
    return ev("--horizn", "5", "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --agent missing.zip", "an agent path that does not exist")
def _(d):
    return ev("--agent", "agents/no-such-agent.zip", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --agent none (Pendulum-v1)", "`--agent none` on an env that needs an action")
def _(d):
    return ev("--agent", "none", "--task", "pendulum-v1", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --grad autodiff (DQN)", "autodiff for an agent without a differentiable path")
def _(d):
    return ev("--agent", DQN, "--task", "cartpole-v1", "--grad", "autodiff", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --task no-such-task", "an unknown task name")
def _(d):
    return ev("--task", "no-such-task", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --task cubic:n=100000", "a cubic system too large for memory (74.5 GiB per matrix)")
def _(d):
    return ev("--task", "cubic:n=100000", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --task pendulum-v1:foo=1", "an unknown task override key")
def _(d):
    return ev("--task", "pendulum-v1:foo=1", *TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --out existing", "an --out that exists, without --overwrite")
def _(d):
    (d / "c.json").write_text("{}")
    return ev(*TINY, "--out", str(d / "c.json"))


@kind("CLI flags", "evaluate --out folder", "an --out that is a folder")
def _(d):
    (d / "dir").mkdir()
    return ev(*TINY, "--out", str(d / "dir"), "--overwrite")


@kind("CLI flags", "evaluate --out below a file", "an --out whose parent is a file")
def _(d):
    (d / "afile").write_text("x")
    return ev(*TINY, "--out", str(d / "afile" / "c.json"))


@kind("CLI flags", "evaluate --out in a read-only folder", "an --out in a folder of mode 0555")
def _(d):
    (d / "ro").mkdir()
    os.chmod(d / "ro", 0o555)
    return ev(*TINY, "--out", str(d / "ro" / "c.json"))


@kind("CLI flags", "evaluate --workers 100", "more workers than cores (runs, with a warning)", expect="warn",
      needle="warning: --workers 100 is more than the")
def _(d):
    return ev(*TINY, "--workers", "100", "--out", str(d / "c.json"))


# ---- the leaderboard file -----------------------------------------------------------------------------
@kind("leaderboard file", "wrong header", "`--leaderboard` a CSV of another schema")
def _(d):
    (d / "lb.csv").write_text("name,score\nfoo,1\n")
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "read-only CSV (0444)", "a leaderboard of mode 0444")
def _(d):
    os.chmod(good_csv(d / "lb.csv"), 0o444)
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "read-only folder (0555)", "a leaderboard in a folder of mode 0555 (the .lock and temp file)")
def _(d):
    (d / "shared").mkdir()
    good_csv(d / "shared" / "lb.csv")
    os.chmod(d / "shared", 0o555)
    return ev(*TINY, "--leaderboard", str(d / "shared" / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "read-only lock file", "a leftover `lb.csv.lock` of mode 0444")
def _(d):
    good_csv(d / "lb.csv")
    (d / "lb.csv.lock").touch()
    os.chmod(d / "lb.csv.lock", 0o444)
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "immutable CSV (chattr +i)",
      "a leaderboard with the immutable attribute (skipped without chattr)")
def _(d):
    good_csv(d / "lb.csv")
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(d / "lb.csv")], capture_output=True).returncode:
        return "skip", "chattr +i not available here"
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "FIFO", "`--leaderboard` a named pipe")
def _(d):
    os.mkfifo(d / "lb.csv")
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "folder", "`--leaderboard` a folder")
def _(d):
    (d / "lb.csv").mkdir()
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "ragged row", "a row with a cell missing")
def _(d):
    p = good_csv(d / "lb.csv")
    lines = p.read_text().splitlines()
    lines[1] = lines[1].split(",", 1)[1]
    p.write_text("\n".join(lines) + "\n")
    return ev(*TINY, "--leaderboard", str(p), "--out", str(d / "c.json"))


@kind("leaderboard file", "cut key cell", "the last line cut inside its `key` cell (used to make a duplicate row)")
def _(d):
    p = good_csv(d / "lb.csv")
    p.write_text(p.read_text().rstrip("\n")[:-4] + "\n")
    return ev(*TINY, "--leaderboard", str(p), "--out", str(d / "c.json"))


@kind("leaderboard file", "binary file", "`--leaderboard` a file of non-UTF-8 bytes")
def _(d):
    (d / "lb.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "symlink to a shared CSV", "`--leaderboard` a symlink (must write through to the target)",
      expect="ok", needle="link kept")
def _(d):
    good_csv(d / "shared.csv")
    (d / "lb.csv").symlink_to(d / "shared.csv")
    code = f"""
from roa_gym.leaderboard import Leaderboard
import os
lb = Leaderboard({str(d / 'lb.csv')!r})
lb.upsert([{{"agent": "new", "agent_sha256": "f" * 64, "task": "pendulum-v1", "norm": "2", "T": 40, "delta": 0.05,
             "radius": 0.5, "r_lo": 0.5, "r_hi": 0.51, "seed": 0}}])
assert os.path.islink({str(d / 'lb.csv')!r}) and len(Leaderboard({str(d / 'shared.csv')!r}).rows()) == 3
print("link kept; the shared file got the row")
"""
    return "py", code


@kind("leaderboard file", "show --sort bogus", "`leaderboard show --sort` an unknown column")
def _(d):
    return "cli", ["leaderboard", "show", "--leaderboard", str(good_csv(d / "lb.csv")), "--sort", "bogus"]


@kind("leaderboard file", "show --task missing", "`leaderboard show --task` a task not on the board")
def _(d):
    return "cli", ["leaderboard", "show", "--leaderboard", str(good_csv(d / "lb.csv")), "--task", "nope"]


@kind("leaderboard file", "show a missing CSV", "`leaderboard show` a CSV that does not exist")
def _(d):
    return "cli", ["leaderboard", "show", "--leaderboard", str(d / "none.csv")]


# ---- task files ---------------------------------------------------------------------------------------
BASE_TASK = '[env]\nid = "Pendulum-v1"\n'
for name, text, what in [
    ("[attack] restart", BASE_TASK + "[attack]\nrestart = 8\n", "a typo in [attack] (`restart`)"),
    ("[attack] stepz, horizn", BASE_TASK + "[attack]\nstepz = 3\nhorizn = 9\n", "two typos in [attack]"),
    ("[observation] framestack", BASE_TASK + "[observation]\nframestack = 3\n", "a typo in [observation]"),
    ("unknown table", BASE_TASK + "[envv]\nx = 1\n", "a misspelt table name"),
    ("invalid TOML", BASE_TASK + "[attack\n", "a TOML syntax error"),
    ("no [env] id", "[observation]\nmode = \"state\"\n", "no env id"),
    ("mode = rgb", BASE_TASK + "[observation]\nmode = \"rgb\"\n", "an unknown observation mode"),
    ("frame_stack = 0", BASE_TASK + "[observation]\nframe_stack = 0\n", "no frames"),
    ("[spec] horizn", BASE_TASK + "[spec]\nhorizn = 9\n", "a typo in a spec override"),
]:
    kind("task file", name, what)(lambda d, text=text: ev("--task", str(task_file(d, text)), "--agent", SAC, *TINY,
                                                         "--out", str(d / "c.json")))


@kind("task file", "binary task file", "a task file of binary bytes")
def _(d):
    (d / "t.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    return ev("--task", str(d / "t.toml"), *TINY, "--out", str(d / "c.json"))


for name, old, new in [("render width = 0", "width = 84", "width = 0"), ("render height = -84", "height = 84",
                                                                         "height = -84")]:
    kind("task file", name, f"`check-env` on a pixel task with {new}")(
        lambda d, old=old, new=new: ("cli", ["check-env", str(task_file(
            d, (REPO / "envs/pendulum-yin-pixels.toml").read_text().replace(old, new)))]))


# ---- suite files --------------------------------------------------------------------------------------
for name, kw, what in [
    ("[suite] leaderbord", {"suite": 'leaderbord = "x.csv"'}, "a typo that used to fall back to the shipped CSV"),
    ("[protocol] restart", {"protocol": "restart = 2"}, "a typo in [protocol]"),
    ("[[settings]] horizn", {"settings": "horizn = 9"}, "a typo in a settings entry"),
    ("[[agents]] taks", {"agents": '[[agents]]\npath = "roa_gym.cli:yin_nn_controller"\ntaks = "x"\n'},
     "a typo in an agent entry"),
    ("no agents", {"agents": ""}, "a suite without jobs"),
    ("invalid TOML", {"raw": "[suite\n"}, "a TOML syntax error"),
    ("scorecards below a file", {"suite": ""}, "a scorecards folder whose parent is a file"),
]:
    def _setup(d, kw=kw, name=name):
        p = suite_file(d, **kw)
        if name == "scorecards below a file":
            (d / "afile").write_text("x")
            p.write_text(p.read_text().replace(f'scorecards = "{d / "sc"}"', f'scorecards = "{d / "afile" / "sc"}"'))
        return "cli", ["leaderboard", "run", str(p), "--quiet"]

    kind("suite file", name, what)(_setup)


@kind("suite file", "missing suite", "`leaderboard run` a file that does not exist")
def _(d):
    return "cli", ["leaderboard", "run", str(d / "none.toml")]


# ---- agent files --------------------------------------------------------------------------------------
for name, old, new, what in [
    ("frame_stak", "frame_stack = 1", "frame_stak = 1", "a typo in the card's [observation]"),
    ("postproces", 'postprocess = "clip"', 'postproces = "clip"', "a typo in [action]"),
    ("top-level typo", "sha256 = ", "sha265 = ", "a misspelt top-level key (`sha265`)"),
    ("format = 2", "format = 1", "format = 2", "a card from a newer roa_gym"),
    ("invalid TOML", "format = 1", "format = = 1", "a TOML syntax error"),
    ("missing checkpoint", 'checkpoint = "model.pt"', 'checkpoint = "gone.pt"', "a checkpoint that is not there"),
    ("sha256 mismatch", 'sha256 = "343b', 'sha256 = "000b', "a checkpoint that changed since the card"),
    ("bad [spaces] type", 'type = "Box", low = [-0.7]', 'type = "Boxx", low = [-0.7]', "an unknown space type"),
]:
    kind("agent file", name, what)(lambda d, old=old, new=new: ev("--agent", str(bundle(d, old, new)), "--task",
                                                                  "pendulum-yin-state", *TINY, "--out",
                                                                  str(d / "c.json")))


# ---- the Python API -----------------------------------------------------------------------------------
CUBIC = "from roa_gym import load_task, estimate_roa\nloop = load_task('cubic').torch_loop()\n"
for name, code, what in [
    ("estimate_roa n_check=-5", CUBIC + "estimate_roa(loop, n_check=-5)", "a negative sampling check"),
    ("estimate_roa n_check=2.5", CUBIC + "estimate_roa(loop, n_check=2.5)", "a fractional sampling check"),
    ("estimate_roa restarts=1.7", CUBIC + "estimate_roa(loop, restarts=1.7)", "fractional restarts"),
    ("estimate_roa steps='2'", CUBIC + "estimate_roa(loop, steps='2')", "a count given as text"),
    ("estimate_roa max_levels=0", CUBIC + "estimate_roa(loop, max_levels=0)", "no bisection levels"),
    ("estimate_roa p=3", CUBIC + "estimate_roa(loop, p=3)", "an unsupported norm"),
    ("loop with wrong columns", "import torch\nfrom roa_gym import TorchClosedLoop, estimate_roa, load_task\n"
     "spec = load_task('cubic').spec\nloop = TorchClosedLoop(lambda x: torch.cat([x, x], 1), spec)\n"
     "estimate_roa(loop, n_check=0)", "a loop whose step doubles its columns (2n, 4n, ...: it ran out of memory)"),
    ("loop with too few columns", "from roa_gym import TorchClosedLoop, estimate_roa, load_task\n"
     "spec = load_task('cubic').spec\nloop = TorchClosedLoop(lambda x: x[:, :1] * 0.5, spec)\n"
     "estimate_roa(loop, n_check=0)", "a loop whose step drops a coordinate"),
    ("load_task cubic:n=100000", "from roa_gym import load_task\nload_task('cubic:n=100000')",
     "a cubic system too large for memory"),
    ("load_task attack override typo", "from roa_gym import load_task\nload_task('pendulum-v1', attack={'restart': 2})",
     "a typo in an override dict"),
    ("load_task render override 0", "from roa_gym import load_task\n"
     "load_task('pendulum-yin-pixels', render={'width': 0})", "a zero render width as an override"),
    ("GymClosedLoop n_envs=0", "from roa_gym import GymClosedLoop, load_task\n"
     "GymClosedLoop(load_task('pendulum-v1'), None, n_envs=0)", "no env copies"),
    ("GymClosedLoop act_batch=0", "from roa_gym import GymClosedLoop, load_task\n"
     "GymClosedLoop(load_task('cubic'), None, act_batch=0)", "an empty policy block"),
    ("evaluate_agent episodes=-1", "from roa_gym.evaluate import evaluate_agent\n"
     "evaluate_agent(None, 'cubic', episodes=-1)", "negative episodes"),
    ("plan_evaluation seed=1.5", "from roa_gym.evaluate import plan_evaluation\n"
     "plan_evaluation(None, 'cubic', seed=1.5)", "a fractional seed"),
    ("Leaderboard.upsert unknown column", "from roa_gym import Leaderboard\n"
     "Leaderboard('lb.csv').upsert([{'agent': 'a', 'radiuss': 1}])", "a row with a column outside the schema"),
    ("load_policy(None) with actions", "from roa_gym import load_policy, load_task\n"
     "load_policy(None, env=load_task('pendulum-v1').make_env())", "no policy for an env that needs an action"),
]:
    kind("Python API", name, what)(lambda d, code=code: ("py", code))


@kind("Python API", "Scorecard.save onto an existing file", "save without overwrite onto a file written meanwhile")
def _(d):
    src = next((REPO / "evaluations/scorecards/zoo-pendulum").glob("*.json"))
    shutil.copy(src, d / "card.json")
    return "py", "from roa_gym import Scorecard\nScorecard.load('card.json').save('card.json')"


# ---- drivers: kinds whose scenario is a few processes (run as Python in the kind's folder) -------------------
LONG = ["--horizon", "100", "--n-check", "3000", "--episodes", "1", "--quiet"]
DRIVER = """
import json, os, signal, stat, subprocess, sys, time
def _env(extra=None):
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", PYTHONDONTWRITEBYTECODE="1")
    env.pop("ROA_GYM_DEBUG", None)
    env.update(extra or {})
    return env
def run_cli(*args, env_extra=None, **kw):
    return subprocess.run([sys.executable, "-m", "roa_gym.cli", *args], env=_env(env_extra), capture_output=True,
                          text=True, timeout=300, **kw)
def popen_cli(*args, env_extra=None, **kw):
    kw.setdefault("stdout", subprocess.DEVNULL)
    return subprocess.Popen([sys.executable, "-m", "roa_gym.cli", *args], env=_env(env_extra), stderr=subprocess.PIPE,
                            text=True, **kw)
def wait_for(cond, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False
def _stat(pid):
    try:
        text = open(f"/proc/{pid}/stat").read()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()
def children(pid):
    return [int(d) for d in os.listdir("/proc") if d.isdigit() and (f := _stat(d)) and int(f[1]) == pid and f[0] != "Z"]
def alive(pid):
    f = _stat(pid)
    return f is not None and f[0] != "Z"
"""


# ---- issue 34: data lost or corrupted -----------------------------------------------------------------
def _mknod_char(p: Path) -> bool:
    """A character device node (1:3, the null device's numbers) in the temporary folder, never under /dev."""
    try:
        os.mknod(p, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        return True
    except (OSError, AttributeError):
        return False


def _socket_file(p: Path) -> None:
    import socket

    s = socket.socket(socket.AF_UNIX)
    s.bind(str(p))
    s.close()


for name, make, what in [
    ("--out FIFO --overwrite", lambda p: os.mkfifo(p), "a named pipe (was replaced by a regular 0644 file, exit 0)"),
    ("--out socket --overwrite", _socket_file, "a Unix socket file"),
    ("--out hard-linked file --overwrite", lambda p: (p.write_text("{}"), os.link(p, p.with_name("other.json"))),
     "a scorecard with a second name (a rename would split them)"),
    ("--out symlink loop", lambda p: p.symlink_to(p.name), "a symlink to itself"),
]:
    def _setup(d, make=make):
        make(d / "c.json")
        return ev(*TINY, "--out", str(d / "c.json"), "--overwrite")

    kind("data loss", f"evaluate {name}", what)(_setup)


@kind("data loss", "evaluate --out char device --overwrite",
      "a character device node made in the temporary folder (mknod 1:3; never /dev/*; skipped without mknod)")
def _(d):
    if not _mknod_char(d / "c.json"):
        return "skip", "mknod is not permitted here (tests/test_reliability.py checks the stat-mode stand-in)"
    return ev(*TINY, "--out", str(d / "c.json"), "--overwrite")


@kind("data loss", "evaluate --out symlink --overwrite", "a link to a shared scorecard: written through, mode kept",
      expect="ok", needle="link kept, target written, mode 0640")
def _(d):
    (d / "shared.json").write_text("{}")
    os.chmod(d / "shared.json", 0o640)
    (d / "c.json").symlink_to("shared.json")
    return "py", DRIVER + f"""
r = run_cli("evaluate", *{TINY!r}, "--out", "c.json", "--overwrite")
assert r.returncode == 0, r.stderr
assert os.path.islink("c.json") and json.load(open("shared.json"))["estimates"]
assert stat.S_IMODE(os.stat("shared.json").st_mode) == 0o640
print("link kept, target written, mode 0640")
"""


for sig, status in [("SIGKILL", "-9"), ("SIGTERM", "143"), ("SIGHUP", "129"), ("SIGINT", "130")]:
    def _setup(d, sig=sig, status=status):
        return "py", DRIVER + f"""
p = popen_cli("evaluate", "--out", "o.json", *{LONG!r})
assert wait_for(lambda: os.path.exists("o.json")) and p.poll() is None
p.send_signal(signal.{sig})
_, err = p.communicate(timeout=120)
assert p.returncode == {status}, (p.returncode, err)
left = "an empty claim" if os.path.exists("o.json") else "nothing"
assert "Traceback" not in err, err
r = run_cli("evaluate", "--out", "o.json", *{TINY!r})
assert r.returncode == 0 and json.load(open("o.json"))["estimates"], r.stderr
print(f"exit {{p.returncode}}, left {{left}}; the rerun with the same --out wrote its scorecard")
"""

    kind("data loss", f"{sig} during evaluate, then rerun", f"`kill -{sig[3:]}` mid-run, then the same --out again "
         "(was: a 0-byte o.json that blocked every rerun)", expect="ok", needle="the rerun with the same --out wrote")(
        _setup)


@kind("data loss", "ulimit -f 8 (a write error)", "the scorecard and its rescue copy both too large to write "
      "(was: two chained tracebacks, truncated files, no complete JSON)", expect="ok",
      needle="one line; JSON on stdout")
def _(d):
    return "py", DRIVER + f"""
import resource
os.mkdir("tmp")
def limit():
    resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))
r = run_cli("evaluate", *{TINY!r}, "--out", "o.json", preexec_fn=limit, env_extra={{"TMPDIR": os.path.abspath("tmp")}})
lines = r.stderr.strip().splitlines()
assert r.returncode == 2 and len(lines) == 1 and "File too large" in lines[0], r.stderr
assert sorted(os.listdir(".")) == ["tmp"] and not os.listdir("tmp"), os.listdir(".")
assert json.loads(r.stdout)["estimates"]
os.rmdir("tmp")
print("one line; JSON on stdout; no debris: " + lines[0][:150])
"""


@kind("data loss", "stdout a closed pipe (| head -c 10)", "the reader of stdout goes away", expect="ok",
      needle="scorecard kept")
def _(d):
    return "py", DRIVER + f"""
p = popen_cli("evaluate", *{TINY!r}, "--out", "o.json", stdout=subprocess.PIPE)
p.stdout.read(10)
p.stdout.close()
err = p.stderr.read()
p.wait(timeout=300)
assert p.returncode in (0, 2) and "Traceback" not in err and json.load(open("o.json"))["estimates"], err
print(f"exit {{p.returncode}}, scorecard kept: " + (err.strip().splitlines() or [""])[-1][:150])
"""


@kind("data loss", "Scorecard.load of an empty file", "the 0-byte claim a killed run left, read as a scorecard")
def _(d):
    (d / "o.json").touch()
    return "py", "from roa_gym import Scorecard\nScorecard.load('o.json')"


@kind("leaderboard file", "hard-linked CSV", "`ln lb.csv other.csv`: was split (lb.csv a new inode, other.csv the old "
      "rows)")
def _(d):
    os.link(good_csv(d / "lb.csv"), d / "other.csv")
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "symlink loop (evaluate)", "`--leaderboard` a symlink to itself (was: an OSError)")
def _(d):
    (d / "lb.csv").symlink_to("lb.csv")
    return ev(*TINY, "--leaderboard", str(d / "lb.csv"), "--out", str(d / "c.json"))


@kind("leaderboard file", "symlink loop (show)", "`leaderboard show` a symlink loop (was: 'does not exist')")
def _(d):
    (d / "lb.csv").symlink_to("lb.csv")
    return "cli", ["leaderboard", "show", "--leaderboard", str(d / "lb.csv")]


@kind("leaderboard file", "show a FIFO", "`leaderboard show` a named pipe (a read would block)")
def _(d):
    os.mkfifo(d / "lb.csv")
    return "cli", ["leaderboard", "show", "--leaderboard", str(d / "lb.csv")]


def _edit_cell(p: Path, column: str, value: str) -> Path:
    import csv

    from roa_gym.leaderboard import COLUMNS

    rows = list(csv.reader(p.open()))
    rows[1][COLUMNS.index(column)] = value
    with p.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    return p


for col, val in [("radius", "abc"), ("T", "x"), ("mean_return", "--")]:
    kind("leaderboard file", f"non-numeric {col} cell (evaluate)", f"a {col} cell {val!r} (was: kept by evaluate)")(
        lambda d, col=col, val=val: ev(*TINY, "--leaderboard", str(_edit_cell(good_csv(d / "lb.csv"), col, val)),
                                       "--out", str(d / "c.json")))
kind("leaderboard file", "non-numeric radius cell (show)", "`show` of a radius cell 'abc' (was: 'cannot convert float "
     "NaN to integer', no line named)")(
    lambda d: ("cli", ["leaderboard", "show", "--leaderboard", str(_edit_cell(good_csv(d / "lb.csv"), "radius",
                                                                              "abc"))]))
kind("leaderboard file", "non-numeric radius cell (plot)", "`plot` of a radius cell 'abc' (was: one figure, then a "
     "failure)")(
    lambda d: ("cli", ["leaderboard", "plot", "--leaderboard", str(_edit_cell(good_csv(d / "lb.csv"), "radius", "abc")),
                       "--out", str(d / "figs")]))


@kind("leaderboard file", "duplicated row (show)", "`tail -1 lb.csv >> lb.csv` (was: shown twice, both rank 1)")
def _(d):
    p = good_csv(d / "lb.csv")
    p.write_text(p.read_text() + p.read_text().splitlines()[-1] + "\n")
    return "cli", ["leaderboard", "show", "--leaderboard", str(p)]


@kind("leaderboard file", "ROA_GYM_LOCK_TIMEOUT=abc", "a lock timeout that is not a number")
def _(d):
    return "py", DRIVER + f"""
r = run_cli("evaluate", *{TINY!r}, "--leaderboard", "lb.csv", "--out", "c.json",
            env_extra={{"ROA_GYM_LOCK_TIMEOUT": "abc"}})
sys.stderr.write(r.stderr)
sys.exit(r.returncode)
"""


# ---- issue 34: hangs --------------------------------------------------------------------------------------
for flag, value, why in [
    ("--horizon", "1e9", "T = 10^9 (was: level 0 for more than 5 minutes)"),
    ("--horizon", "100001", "just past the cap"),
    ("--restarts", "1e9", "10^9 random starts a level"), ("--steps", "1e9", "10^9 gradient steps a level"),
    ("--n-check", "1e12", "10^12 sampled rollouts"), ("--check-budget", "1e15", "a check budget of 10^15"),
    ("--episodes", "1e9", "10^9 return episodes"), ("--n-envs", "1e6", "10^6 env copies"),
    ("--probes", "1e9", "10^9 probes"), ("--max-levels", "1e6", "10^6 bisection levels"),
    ("--seed", "1e30", "a seed past 32 bits"),
]:
    kind("absurd sizes", f"evaluate {flag} {value}", f"`{flag} {value}`: {why}")(
        lambda d, flag=flag, value=value: ev(*tiny_with(flag, value), "--out", str(d / "c.json")))

for name, text in [("[spec] horizon = 1e9", "[spec]\nhorizon = 1e9\n"), ("[attack] horizon = 1e9",
                                                                         "[attack]\nhorizon = 1000000000\n"),
                   ("[attack] restarts = 1e9", "[attack]\nrestarts = 1000000000\n")]:
    kind("absurd sizes", f"task file {name}", f"a task file with {name}")(
        lambda d, text=text: ev("--task", str(task_file(d, BASE_TASK + text)), "--agent", SAC, *TINY, "--out",
                                str(d / "c.json")))
def _suite_with(d: Path, drop: tuple[str, ...] = (), **kw) -> Path:
    """suite_file with the fixture's own lines for the keys in ``drop`` taken out (a key set twice is a TOML error)."""
    p = suite_file(d, **kw)
    text = p.read_text()
    for key in drop:
        text = re.sub(rf"(?m)^{key} = .*\n", "", text, count=1)
    p.write_text(text)
    return p


for name, kw, drop in [("[protocol] horizon = 1e9", {"protocol": "horizon = 1e9"}, ("horizon",)),
                       ("[[settings]] n_check = 1e12", {"settings": "n_check = 1e12"}, ())]:
    kind("absurd sizes", f"suite {name}", f"a suite with {name}")(
        lambda d, kw=kw, drop=drop: ("cli", ["leaderboard", "run", str(_suite_with(d, drop, **kw)), "--quiet"]))


@kind("absurd sizes", "--threads 100000", "100000 torch threads (was: a segfault after using up the process limit)",
      expect="warn", needle="warning: --threads 100000 is more than the")
def _(d):
    return "cli", ["--threads", "100000", "evaluate", *TINY, "--out", str(d / "c.json")]


@kind("absurd sizes", "--threads 5000 (a suite)", "5000 threads for a suite (was: not done in 5 minutes)",
      expect="warn", needle="warning: --threads 5000 is more than the")
def _(d):
    return "cli", ["--threads", "5000", "leaderboard", "run", str(suite_file(d)), "--figures", "none"]


for sig in ("SIGKILL", "SIGTERM"):
    def _setup(d, sig=sig):
        return "py", DRIVER + f"""
p = popen_cli("evaluate", "--agent", {SAC!r}, "--task", "pendulum-v1", "--horizon", "30", "--workers", "2",
              "--episodes", "0", "--quiet", "--out", "o.json")
assert wait_for(lambda: len(children(p.pid)) >= 2), "the workers did not start"
kids = children(p.pid)
p.send_signal(signal.{sig})
p.wait(timeout=120)
assert wait_for(lambda: not any(alive(k) for k in kids), 20), [k for k in kids if alive(k)]
print(f"{{len(kids)}} worker/tracker processes, none left running after the parent's {sig}")
"""

    kind("hangs", f"{sig} of evaluate --workers 2", f"`kill -{sig[3:]}` of the parent of 2 workers (was, for -9: the "
         f"workers and the resource tracker alive 5 minutes later, ~330 MB each)", expect="ok",
         needle="none left running")(_setup)


@kind("hangs", "held leaderboard lock", "another process holds lb.csv.lock for the whole run (was: a silent wait for "
      "ever after 'saved scorecard')", expect="ok", needle="waited, named the holder, kept the scorecard")
def _(d):
    good_csv(d / "lb.csv")
    return "py", DRIVER + f"""
h = subprocess.Popen([sys.executable, "-c", "import fcntl, os, time; fd = os.open('lb.csv.lock', os.O_RDWR | "
                      "os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); print(1, flush=True); time.sleep(300)"],
                     stdout=subprocess.PIPE)
h.stdout.readline()
try:
    r = run_cli("evaluate", *{TINY!r}, "--leaderboard", "lb.csv", "--out", "c.json",
                env_extra={{"ROA_GYM_LOCK_TIMEOUT": "3"}})
finally:
    h.kill()
    h.wait()
lines = r.stderr.strip().splitlines()
assert r.returncode == 2 and len(lines) == 2 and f"held by pid {{h.pid}}" in lines[0], r.stderr
assert "the computed scorecard is saved at c.json" in lines[1] and json.load(open("c.json"))["estimates"]
os.remove("c.json")
print("waited, named the holder, kept the scorecard: " + lines[0][:120])
"""


# ---- issue 34: accepted nonsense, tracebacks and misleading messages --------------------------------------
for name, text in [
    ("[spec] horizon = 7.9", "horizon = 7.9"), ("[spec] horizon = true", "horizon = true"),
    ("[spec] delta = true", "delta = true"), ("[spec] periodic = [0.7]", "periodic = [0.7]"),
    ("[spec] names = \"ab\"", 'names = "ab"'), ("[spec] box of +-1e308", "low = [-1e308, -8.0]\nhigh = [1e308, 8.0]"),
    ("[spec] low = \"x\"", 'low = "x"'), ("[spec] tail_from = 2.5", "tail_from = 2.5"),
    ("[spec] termination_is_failure = \"yes\"", 'termination_is_failure = "yes"'),
    ("[spec] divergence_bound = true", "divergence_bound = true"),
]:
    kind("task file", name, f"a spec value that was coerced or leaked a numpy warning: `{text.splitlines()[0]}`")(
        lambda d, text=text: ev("--task", str(task_file(d, BASE_TASK + "[spec]\n" + text + "\n")), "--agent", SAC,
                                *TINY, "--out", str(d / "c.json")))


@kind("task file", "a task path that is a folder", "`--task` a folder (was: '(no such file)')")
def _(d):
    (d / "tdir").mkdir()
    return ev("--task", str(d / "tdir"), *TINY, "--out", str(d / "c.json"))


for name, kw in [
    ("seeds = [0.5, 0.7]", {"protocol": "seeds = [0.5, 0.7]"}), ("seeds = true", {"protocol": "seeds = true"}),
    ("seeds = -1", {"settings": "seeds = -1"}), ("seeds = []", {"settings": "seeds = []"}),
    ("leaderboard = 3", {"suite": "leaderboard = 3"}), ("figures = true", {"suite": "figures = true"}),
    ("scorecards = 3", {"suite": "scorecards = 3"}), ("name = 3", {"suite": "name = 3"}),
    ("slices = \"yes\"", {"suite": 'slices = "yes"'}),
    ("[[agents]] tasks = \"a string\"", {"agents": '[[agents]]\npath = "roa_gym.cli:yin_nn_controller"\n'
                                                  'tasks = "pendulum-yin-state"\n'}),
    ("[[agents]] path = 3", {"agents": '[[agents]]\npath = 3\ntask = "pendulum-yin-state"\n'}),
]:
    def _setup(d, kw=kw, name=name):
        key = name.split(" ")[0]
        drop = (key,) if key in ("leaderboard", "scorecards", "name", "figures") else ()
        return "cli", ["leaderboard", "run", str(_suite_with(d, drop, **kw)), "--quiet"]

    kind("suite file", name, f"a suite value of the wrong type: `{name}` (was: coerced, a TypeError or 'unknown task "
         f"\\'p\\'')")(_setup)


@kind("CLI flags", "evaluate --scale -1,1", "a negative scaling (was: argparse's 'expected at least one argument')")
def _(d):
    return ev(*TINY, "--scale", "-1,1", "--out", str(d / "c.json"))


for workers in (1, 2):
    kind("agent code", f"a policy that raises (--workers {workers})", "`--agent polmod:raising_policy` (was: a 25-line "
         "traceback)")(lambda d, workers=workers: (
             (d / "polmod.py").write_text("def raising_policy(obs):\n    raise RuntimeError('boom')\n"),
             ev("--agent", "polmod:raising_policy", "--task", "pendulum-v1", *tiny_with("--episodes", str(2 - workers)),
                "--workers", str(workers), "--out", str(d / "c.json")))[1])


@kind("Python API", "ROACallback('no-such-task')", "an unknown task in the training callback (was: the TaskError "
      "150 training steps later)")
def _(d):
    return "py", "from roa_gym.callbacks import ROACallback\nROACallback('no-such-task', eval_freq=150, verbose=0)"


R_MAX = ("import torch\nfrom roa_gym import StateSpec, TorchClosedLoop, estimate_roa\n"
         "spec = StateSpec(names=('a', 'b'), equilibrium=(0.0, 0.0), low=(-2.0, -2.0), high=(2.0, 2.0))\n"
         "loop = TorchClosedLoop(lambda x: 0.5 * x, spec)\n")


@kind("Python API", "estimate_roa r_max=1e200", "r_max whose squared norms overflow (was: radius 1e200, r_hi = inf); "
      "the search is another helper's: this row reports what the code does")
def _(d):
    return "py", R_MAX + "print(estimate_roa(loop, r_max=1e200, horizon=20, delta=0.01, n_check=0).summary())"


@kind("Python API", "estimate_roa r_max=1e100", "a huge r_max (was: radius 0.0, isolated-equilibrium; the truth is "
      "104858)", expect="ok", needle="radius <= 104858")
def _(d):
    return "py", R_MAX + ("est = estimate_roa(loop, r_max=1e100, horizon=20, delta=0.01, n_check=0)\n"
                          "assert 0 < est.radius <= 104858 * 1.001, est.summary()\n"
                          "print(f'radius <= 104858 (the truth): {est.radius:.6g}, flags {list(est.flags)}')")



# ---- running ------------------------------------------------------------------------------------------
PY_WRAP = """
import sys
from roa_gym.errors import Error
try:
{body}
except (Error, ValueError, OSError) as e:  # the user errors the CLI reports as one line; anything else: traceback
    print(f"{{type(e).__name__}}: {{' '.join(str(e).split())}}", file=sys.stderr)
    sys.exit(2)
"""


def snapshot(root: Path) -> dict:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                out[str(p.relative_to(root))] = ("link", os.readlink(p))
            elif stat.S_ISREG(st.st_mode):
                out[str(p.relative_to(root))] = ("file", stat.S_IMODE(st.st_mode),
                                                 hashlib.sha256(p.read_bytes()).hexdigest())
            else:
                out[str(p.relative_to(root))] = (stat.S_IFMT(st.st_mode), stat.S_IMODE(st.st_mode))
    for w in WATCHED:
        out[f"<checkout>/{w.relative_to(REPO)}"] = hashlib.sha256(w.read_bytes()).hexdigest() if w.exists() else None
    return out


def run_kind(k: Kind) -> dict:
    d = Path(tempfile.mkdtemp(prefix="roa-rel-"))
    try:
        mode, payload = k.setup(d)
        if mode == "skip":
            return {"kind": k, "rc": "-", "line": f"(skipped: {payload})", "changed": "-", "verdict": "skipped"}
        before = snapshot(d)
        env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", PYTHONPATH=str(REPO),
                   PYTHONDONTWRITEBYTECODE="1")
        env.pop("ROA_GYM_DEBUG", None)
        if mode == "cli":
            cmd = [sys.executable, "-m", "roa_gym.cli", *payload]
        else:
            cmd = [sys.executable, "-c", PY_WRAP.format(body=textwrap.indent(textwrap.dedent(payload), "    "))]
        t0 = time.perf_counter()
        r, hung = _run(cmd, d, env)
        wall = time.perf_counter() - t0
        left = _left_running(r.args)
        after = snapshot(d)
        changed = sorted(set(before) ^ set(after) | {p for p in before if p in after and before[p] != after[p]})
        err = [ln for ln in r.stderr.splitlines() if ln.strip()]
        tb = any(ln.startswith("Traceback") for ln in err)
        if k.expect == "error":
            line = next((ln for ln in err if "error:" in ln or ": " in ln and not ln.startswith(" ")), "")
            line = err[-1] if tb else line
            ok = r.returncode == 2 and len(err) == 1 and not tb and not changed
        else:
            text = r.stdout + r.stderr
            line = next((ln for ln in (r.stdout + "\n" + r.stderr).splitlines() if k.needle in ln), err[-1] if err
                        else "")
            ok = r.returncode == 0 and k.needle in text and not tb
        if hung:
            line = f"(still running after {KIND_TIMEOUT_S} s: killed) " + line
        if left:
            line = f"(left running: pids {left}) " + line
        verdict = "HANGS" if hung else "MISBEHAVES" if left or not ok else "ok"
        return {"kind": k, "rc": r.returncode, "line": line.strip(), "changed": changed, "verdict": verdict,
                "wall": wall, "lines": len(err), "traceback": tb, "left": left}
    finally:
        subprocess.run(["chattr", "-R", "-i", str(d)], capture_output=True) if shutil.which("chattr") else None
        for dirpath, dirnames, _ in os.walk(d):
            for n in dirnames:
                try:
                    os.chmod(Path(dirpath) / n, 0o755)
                except OSError:
                    pass
        shutil.rmtree(d, ignore_errors=True)


#: A kind still running after this many seconds hangs (its process group is killed).
KIND_TIMEOUT_S = 300


def _run(cmd: list[str], cwd: Path, env: dict) -> tuple[subprocess.CompletedProcess, bool]:
    """Run a kind in a session of its own (so that what it leaves running can be found, and a hang killed whole)."""
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=KIND_TIMEOUT_S)
        hung = False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        hung = True
    return subprocess.CompletedProcess(p.pid, p.returncode, out, err), hung


def _left_running(sid: int, wait_s: float = 20.0) -> list[int]:
    """The processes of the kind's session still alive (not zombies) ``wait_s`` seconds after it ended (a worker
    process notices a dead parent within a second); those are killed, and listed."""
    def alive() -> list[int]:
        out = []
        for d in os.listdir("/proc") if os.path.isdir("/proc") else ():
            try:
                text = Path(f"/proc/{d}/stat").read_text()
            except (OSError, ValueError):
                continue
            f = text[text.rindex(")") + 2:].split()
            if d.isdigit() and int(f[3]) == sid and f[0] != "Z":
                out.append(int(d))
        return out

    deadline = time.monotonic() + wait_s
    while (pids := alive()) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return pids


def cell(s: str, n: int = 230) -> str:
    s = " ".join(str(s).split())
    s = s if len(s) <= n else s[:n - 3] + "..."
    s = re.sub(r"/tmp/roa-rel-[^/'\s]+", "<tmp>", s)  # the temporary folder's random name: stable output
    return s.replace("|", "\\|").replace(str(REPO), "<checkout>")


def changed_text(res: dict) -> str:
    c = res["changed"]
    if c == "-":
        return "-"
    if not c:
        return "no"
    return "yes: " + ", ".join(c[:3]) + (f" (+{len(c) - 3})" if len(c) > 3 else "")


def concurrency(writers: int = 4, upserts: int = 50) -> str:
    """4 writers x 50 upserts of distinct rows into one CSV: lost and duplicated rows."""
    code = textwrap.dedent(f"""
        import sys
        from roa_gym.leaderboard import Leaderboard
        lb = Leaderboard(sys.argv[1]); w = int(sys.argv[2])
        for i in range({upserts}):
            lb.upsert([{{"agent": f"w{{w}}-{{i}}", "agent_sha256": f"{{w:02d}}{{i:062d}}", "task": "cubic", "norm": "2",
                         "T": 50, "delta": 0.01, "radius": 1.0, "r_lo": 1.0, "r_hi": 1.1, "seed": 0}}])
    """)
    d = Path(tempfile.mkdtemp(prefix="roa-rel-lock-"))
    try:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        procs = [subprocess.Popen([sys.executable, "-c", code, str(d / "lb.csv"), str(w)], env=env)
                 for w in range(writers)]
        rcs = [p.wait(timeout=600) for p in procs]
        from roa_gym.leaderboard import Leaderboard

        agents = [r["agent"] for r in Leaderboard(d / "lb.csv").rows()]
        want = {f"w{w}-{i}" for w in range(writers) for i in range(upserts)}
        return (f"{writers} writers x {upserts} upserts (exit {rcs}): {len(want - set(agents))} lost, "
                f"{len(agents) - len(set(agents))} duplicated, {len(agents)} rows")
    finally:
        shutil.rmtree(d, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "evaluations/results/reliability.md"))
    ap.add_argument("--only", help="run the kinds whose name contains this text (several: a|b)")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    kinds = [k for k in KINDS if not a.only or any(o in k.name for o in a.only.split("|"))]
    results = []
    for i, k in enumerate(kinds, 1):
        res = run_kind(k)
        results.append(res)
        print(f"[{i}/{len(kinds)}] {res['verdict']:10s} {k.category}: {k.name}: {cell(res['line'], 120)}",
              file=sys.stderr)
    lock = concurrency() if not a.only else ""
    ok = sum(r["verdict"] == "ok" for r in results)
    bad = [r for r in results if r["verdict"] in ("MISBEHAVES", "HANGS")]
    lines = [
        "# Reliability: bad inputs and what roa_gym does with them",
        "",
        f"Generated by `python evaluations/reliability.py` ({time.strftime('%Y-%m-%d', time.gmtime())}). "
        f"{len(results)} kinds of bad input, each in a fresh temporary folder and its own process; "
        f"{ok} behave, {len(bad)} misbehave, {sum(r['verdict'] == 'skipped' for r in results)} skipped.",
        "",
        "A kind behaves when it is refused with one line on stderr, exit status 2, no traceback and nothing on "
        "disk changed (the temporary folder, every path's mode, link target and bytes, and the checkout's "
        "shipped leaderboards); the kinds marked *runs* are meant to run and behave when they do what the "
        "message says (the scenario kinds: a short Python driver runs the processes and asserts the outcome, "
        "and prints the line shown). Python API kinds run as `python -c` with the user errors the CLI reports "
        "(roa_gym's own errors, ValueError, OSError) printed as one line and exit 2; anything else would show "
        "as a traceback. Each kind runs in a session of its own: a process of it still alive after it ended "
        f"makes it misbehave (*left running*), and one still running after {KIND_TIMEOUT_S} s *HANGS*. "
        "Nothing under `/dev` is touched (the device kind makes its node, 1:3, in the temporary folder).",
        "",
    ]
    if lock:
        lines += [f"Concurrent writers: {lock}.", ""]
    lines += ["| # | input | tried | first line of the message | disk changed | exit | verdict |",
              "|---|---|---|---|---|---|---|"]
    for i, r in enumerate(results, 1):
        k = r["kind"]
        verdict = r["verdict"] + (" (runs)" if k.expect != "error" else "")
        lines.append(f"| {i} | {cell(k.category)}: {cell(k.name)} | {cell(k.what)} | {cell(r['line'])} | "
                     f"{cell(changed_text(r))} | {r['rc']} | {verdict} |")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"{len(results)} kinds: {ok} ok, {len(bad)} misbehave; {lock}; wrote {out}", file=sys.stderr)
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
