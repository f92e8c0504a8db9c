"""README "Your own env": the files it shows are the example's files, and its two commands run."""

from __future__ import annotations

import re
import shlex
import sys

from roa_gym.scorecard import Scorecard


def _blocks(text: str, kind: str) -> dict[str, str]:
    pat = re.compile(r"<!-- " + kind + r": (\S+) -->\n```\w+\n(.*?)```", re.S)
    return {m.group(1): m.group(2) for m in pat.finditer(text)}


def test_readme_shows_the_example_files_verbatim(repo):
    files = _blocks((repo / "README.md").read_text(), "file")
    assert sorted(files) == ["examples/own_env/my-pendulum.toml", "examples/own_env/my_pendulum.py"]
    for path, shown in files.items():
        assert shown == (repo / path).read_text(), path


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
