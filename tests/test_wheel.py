"""A regular install works: build the wheel, install it in a fresh venv, run the CLI outside the checkout.

The venv sees the test interpreter's packages (torch, gymnasium, ...) but imports roa_gym from the
wheel, whatever editable install the interpreter has; the test checks which file it imported.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
TASKS = sorted(p.stem for p in (REPO / "envs").glob("*.toml"))
#: What the default job and `roa-gym train NAME` need from agents/; nothing else of it ships.
SHIPPED_AGENT_FILES = {"yin-nn-controller/agent.toml", "yin-nn-controller/model.pt"} | {
    f"recipes/{p.name}" for p in (REPO / "agents" / "recipes").glob("*.toml")}
MAX_WHEEL_BYTES = 1_000_000


def _shipped_data_packages(cfg: dict) -> set[str]:
    """The data packages the envs/ and agents/ mapping ships: each mapped folder, and each subfolder of one
    whose name Python could import and that holds a shipped file (setuptools warns about data in such a folder
    unless it is listed as a package of its own)."""
    out = set(cfg["package-dir"])
    for pkg, folder in cfg["package-dir"].items():
        for sub in (REPO / folder).iterdir():
            if not (sub.is_dir() and sub.name.isidentifier()):
                continue
            name = f"{pkg}.{sub.name}"
            patterns = [f"{sub.name}/{pat}" for pat in cfg["package-data"].get(name, [])]
            patterns += [pat for pat in cfg["package-data"].get(pkg, []) if pat.startswith(sub.name + "/")]
            if any(f.is_file() for pat in patterns for f in (REPO / folder).glob(pat)):
                out.add(name)
    return out


def test_package_list_matches_the_source_tree():
    """pyproject lists the packages by hand (because of the envs/ and agents/ mapping): none is missing."""
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(d.relative_to(REPO).parts) for d in [REPO / "roa_gym", *(REPO / "roa_gym").rglob("*")]
             if d.is_dir() and d.name != "__pycache__" and "__pycache__" not in d.parts}
    assert cfg["package-dir"] == {"roa_gym.data.envs": "envs", "roa_gym.data.agents": "agents"}
    assert set(cfg["packages"]) == found | _shipped_data_packages(cfg)
    # a mapped package's own patterns stay in its folder: a subfolder's data is that subpackage's
    for pkg in cfg["package-dir"]:
        assert not [pat for pat in cfg["package-data"].get(pkg, []) if pat.split("/")[0].isidentifier()
                    and "/" in pat], pkg


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "ROA_GYM_TASK_PATH", "ROA_GYM_DEBUG")}
    env.update(PYTHONNOUSERSITE="1", MUJOCO_GL=env.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=env.get("PYOPENGL_PLATFORM", "egl"))
    return env


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, cwd=cwd, env=_clean_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


def _setuptools_builds_wheels() -> bool:
    try:
        import setuptools
    except ImportError:  # pragma: no cover
        return False
    version = tuple(int(x) for x in setuptools.__version__.split(".")[:2] if x.isdigit())
    return version >= (77, 0)  # pyproject's build requirement: the SPDX license string, no wheel package


def _copy_build_inputs(tmp: Path) -> Path:
    """A copy of the build's inputs (the checkout gets no build/ or egg-info)."""
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("roa_gym", "envs", "agents"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    return src


def _build_env() -> dict[str, str]:
    return {k: v for k, v in _clean_env().items() if k != "PYTHONDONTWRITEBYTECODE"}  # build's own "skipping" warning


def _can_python_m_build() -> bool:
    try:
        import build  # noqa: F401
    except ImportError:  # pragma: no cover
        return False
    return _setuptools_builds_wheels()


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[subprocess.CompletedProcess | None, Path]:
    """One build for the module: ``python -m build --no-isolation`` (sdist, then the wheel from it: the same files,
    byte for byte, as pip builds from the tree) where build and setuptools >= 77 are here, its result and the dist
    folder; elsewhere ``pip wheel`` (None, the dist folder)."""
    tmp = tmp_path_factory.mktemp("build")
    src = _copy_build_inputs(tmp)
    dist = tmp / "dist"
    if _can_python_m_build():
        r = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(dist), str(src)],
                           cwd=tmp, env=_build_env(), capture_output=True, text=True, timeout=600)
        return r, dist
    # offline: build with the setuptools installed here (the dev extra brings it, >= 77 as pyproject's
    # build requirement); otherwise pip fetches the build requirements
    isolation = ["--no-build-isolation"] if _setuptools_builds_wheels() else []
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", "-w", str(dist), str(src)], cwd=tmp)
    return None, dist


def _wheel(built) -> Path:
    r, dist = built
    if r is not None:
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    (wheel,) = dist.glob("roa_gym-*.whl")
    return wheel


def _make_venv(tmp: Path, wheel: Path) -> Path:
    """A venv with the wheel installed (no dependencies: those come from the interpreter running the tests)."""
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True,
                   env=_clean_env(), timeout=120)
    py = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp)
                .stdout.strip())
    if sys.prefix != sys.base_prefix:
        # the tests run in a venv: --system-site-packages reaches the base interpreter's packages only, so
        # list this environment's site folders after the new venv's own (plain paths: their .pth files,
        # an editable roa_gym among them, are not run)
        import site as site_mod

        (site / "_parent_env.pth").write_text("\n".join(site_mod.getsitepackages()) + "\n")
    _run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "--no-compile", "-q", str(wheel)], cwd=tmp)
    return venv


@pytest.mark.slow
def test_wheel_installs_and_runs_the_cli_outside_the_checkout(tmp_path, built):
    wheel = _wheel(built)
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"roa_gym/data/envs/{t}.toml" for t in TASKS} <= names
    assert {n.removeprefix("roa_gym/data/agents/") for n in names if n.startswith("roa_gym/data/agents/")} == \
        SHIPPED_AGENT_FILES
    assert not [n for n in names if n.endswith((".zip", ".pkl", ".csv.lock"))]
    assert wheel.stat().st_size < MAX_WHEEL_BYTES, f"{wheel.name}: {wheel.stat().st_size} bytes"

    venv = _make_venv(tmp_path, wheel)
    bindir = venv / ("Scripts" if os.name == "nt" else "bin")
    work = tmp_path / "work"
    work.mkdir()
    assert REPO not in work.resolve().parents
    r = _run([str(bindir / "python"), "-c", "import roa_gym, roa_gym.paths as p; print(roa_gym.__file__); "
              "print(p.checkout_root()); print(p.shipped_dir('envs'))"], cwd=work)
    imported, root, envs = r.stdout.split()
    assert Path(imported).resolve().is_relative_to(venv.resolve()), f"roa_gym imported from {imported}, not the wheel"
    assert root == "None" and Path(envs).resolve().is_relative_to(venv.resolve())

    exe = str(bindir / "roa-gym")
    r = _run([exe, "envs"], cwd=work)
    assert r.stdout.splitlines()[0] == "| task | env id | obs | n | T | delta | grad | box | C |"
    table = r.stdout.split("\n\n")[0].splitlines()  # the shipped tasks' table (the bare ids' follows it)
    listed = [line.split("|")[1].strip() for line in table[2:]]
    assert listed == TASKS
    assert "InvertedPendulum-v4" in r.stdout  # and the ids that work without a task file
    assert "(error" not in r.stdout

    r = _run([exe, "evaluate", "--quiet", "--n-check", "0", "--horizon", "50", "--restarts", "1", "--steps", "5",
              "--episodes", "1", "--n-envs", "4"], cwd=work)
    lines = r.stdout.splitlines()
    assert lines[0] == "## Scorecard: yin-nn-controller on pendulum-yin-state"
    agent_line = next(line for line in lines if line.startswith("- agent: "))
    assert "roa_gym/data/agents/yin-nn-controller" in agent_line  # the shipped bundle, not the fallback callable
    assert "| l2 | spec | 50 | 0.1 | autodiff |" in r.stdout and "| linf | spec | 50 | 0.1 | autodiff |" in r.stdout
    assert len(list((work / "roa-gym-out" / "scorecards").glob("*.json"))) == 1


@pytest.mark.slow
def test_sdist_and_wheel_build_without_warnings(tmp_path, built):
    """`python -m build` and `twine check --strict` pass and print no warning (the SPDX license string, the recipes
    as a package of their own); offline: build with the setuptools installed here."""
    pytest.importorskip("build")
    pytest.importorskip("twine")
    if not _setuptools_builds_wheels():  # pragma: no cover
        pytest.skip("setuptools < 77 here: python -m build would fetch the build requirements")
    r, dist = built
    env = _build_env()
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    warned = [line for line in (r.stdout + r.stderr).splitlines() if "warn" in line.lower()]
    assert not warned, warned
    files = sorted(str(f) for f in dist.iterdir())
    assert sorted(Path(f).suffix for f in files) == [".gz", ".whl"], files
    r = subprocess.run([sys.executable, "-m", "twine", "check", "--strict", *files], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "warn" not in (r.stdout + r.stderr).lower(), r.stdout + r.stderr
