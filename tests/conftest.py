"""Shared test set-up: headless rendering, one torch thread (faster for small nets on 2 cores), a temporary cache."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dataclasses  # noqa: E402
import pathlib  # noqa: E402

import pytest  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]

#: helper modules that tests import by name (agents, a broken env), not test modules: `--doctest-modules` (pyproject
#: addopts) would import them a second time under another name
collect_ignore = ["data"]


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    try:
        import torch
    except ImportError:  # pragma: no cover
        yield
        return
    torch.set_num_threads(1)
    yield


@pytest.fixture(autouse=True, scope="session")
def _cache_folder(tmp_path_factory):
    """roa_gym's cache (the env checks before an evaluation) in a temporary folder, for this process and the CLI
    runs it starts, never the user's ~/.cache."""
    old = os.environ.get("ROA_GYM_CACHE_DIR")
    os.environ["ROA_GYM_CACHE_DIR"] = str(tmp_path_factory.mktemp("roa-gym-cache"))
    yield
    if old is None:
        os.environ.pop("ROA_GYM_CACHE_DIR", None)
    else:
        os.environ["ROA_GYM_CACHE_DIR"] = old


@pytest.fixture(autouse=True)
def _roa_gym_logger_restored():
    """A test that turns roa_gym's log on (an in-process CLI run calls ``roa_gym.log.enable()``) leaves the logger
    as it found it: later tests, and the docstring examples that run after them on the same worker (their expected
    output has no log lines), see only their own output."""
    import logging

    logger = logging.getLogger("roa_gym")
    handlers, level, propagate = list(logger.handlers), logger.level, logger.propagate
    yield
    logger.handlers[:] = handlers
    logger.setLevel(level)
    logger.propagate = propagate


@dataclasses.dataclass
class Run:
    """What a ``roa-gym`` run left, in process or in a subprocess (tests/test_cli.py, tests/test_reliability.py): its
    exit status and what it printed."""

    returncode: int
    stdout: str
    stderr: str


def run_main(args, capsys) -> Run:
    """``roa-gym ARGS`` through ``main()`` (what the console script calls) in this process, its output captured by
    ``capsys``; argparse's errors exit with status 2."""
    from roa_gym.cli import main

    try:
        rc = main(list(args))
    except SystemExit as e:
        rc = e.code
    captured = capsys.readouterr()
    return Run(rc, captured.out, captured.err)


@pytest.fixture(scope="module")
def local_ray(request):
    """A small local Ray (2 CPUs, no dashboard) for this process, started once and shared by the modules of the
    "ray" xdist group (test_rollout_ray.py, test_suites_ray.py: one worker): each ray.init costs seconds. It stays up
    to the end of the session (test_ray_cluster.py shuts it down for its own cluster; the next module starts it
    again)."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        request.config.add_cleanup(ray.shutdown)


@pytest.fixture
def repo() -> pathlib.Path:
    """The repository root."""
    return REPO
