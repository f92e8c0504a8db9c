"""README "Your own env": the files it shows are the example's files, its two commands run (route a: a gymnasium
env with a task file), and its torch closed loop runs as shown (route b)."""

from __future__ import annotations

import re
import shlex
import sys

import numpy as np
import pytest

from roa_gym.scorecard import Scorecard


def _blocks(text: str, kind: str) -> dict[str, str]:
    pat = re.compile(r"<!-- " + kind + r": (\S+) -->\n```\w+\n(.*?)```", re.S)
    return {m.group(1): m.group(2) for m in pat.finditer(text)}


def test_readme_shows_the_example_files_verbatim(repo):
    files = _blocks((repo / "README.md").read_text(), "file")
    assert sorted(files) == ["examples/own_env/my-pendulum.toml", "examples/own_env/my_pendulum.py"]
    for path, shown in files.items():
        assert shown == (repo / path).read_text(), path


@pytest.mark.slow
def test_readme_commands_evaluate_the_own_env(repo, tmp_path, monkeypatch, capsys):
    from roa_gym.cli import main

    runs = _blocks((repo / "README.md").read_text(), "run")
    monkeypatch.chdir(repo)
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.setenv("ROA_GYM_CACHE_DIR", str(tmp_path / "cache"))
    # the command line, as shown (PYTHONPATH=examples/own_env roa-gym ...), with a small budget added
    env, exe, *args = shlex.split(runs["cli"].strip())
    assert (env, exe) == ("PYTHONPATH=examples/own_env", "roa-gym")
    monkeypatch.syspath_prepend(str(repo / "examples" / "own_env"))
    out = tmp_path / "card.json"
    small = ["--episodes", "2", "--restarts", "1", "--steps", "3", "--n-check", "20", "--out", str(out), "--quiet"]
    assert main([*args, *small]) == 0, capsys.readouterr().err
    card = Scorecard.load(out)
    assert (card.env.task, card.env.id, card.env_check) == ("my-pendulum", "my_pendulum:MyPendulum-v0", "passed")
    assert card.estimates[0].grad == "fd-forward" and 0 < card.estimates[0].radius < 1
    assert "theta +-" in capsys.readouterr().out
    # the Python call, exactly as shown
    exec(compile(runs["python"], "README.md", "exec"), {})
    md = capsys.readouterr().out
    assert md.startswith("## Scorecard: controller on my-pendulum")
    assert re.search(r"- l2, r = [0-9.]+: theta \+-[0-9.]+ rad, theta_dot \+-[0-9.]+ rad/s \(each alone; l2 ball\); "
                     r"[0-9.]+% of the box's volume", md)


def test_readme_torch_closed_loop_runs_as_shown(capsys):
    """Route (b): StateSpec + TorchClosedLoop + estimate_roa from roa_gym, autodiff and fd-forward on one loop, the
    radius the README states (0.134, route a's) both ways, C from the spec's scale."""
    from pathlib import Path

    runs = _blocks((Path(__file__).resolve().parents[1] / "README.md").read_text(), "run")
    namespace: dict = {}
    exec(compile(runs["torch"], "README.md", "exec"), namespace)
    lines = capsys.readouterr().out.splitlines()
    assert [line.split("grad=")[1].split(";")[0] for line in lines] == ["autodiff", "fd-forward"]
    radii = [float(line.split()[1]) for line in lines]
    assert all(round(r, 3) == 0.134 for r in radii), radii
    loop = namespace["loop"]
    est = namespace["estimate_roa"](loop, p=2, seed=0, restarts=1, steps=3, n_check=0)
    assert np.allclose(np.asarray(est.C, float), np.diag([1 / np.pi, 1 / 8]))  # the spec's scale, not I


def test_readme_stays_a_manual(repo):
    """At most 400 lines, results on the docs pages: no generated block, and every docs link it has resolves."""
    text = (repo / "README.md").read_text()
    assert len(text.splitlines()) <= 400
    assert "<!-- BEGIN" not in text
    links = re.findall(r"\]\(((?:docs|agents)/[^)#]+)(?:#[^)]*)?\)", text)
    assert links and [link for link in links if not (repo / link).is_file()] == []
