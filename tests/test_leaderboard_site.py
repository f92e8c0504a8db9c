"""``roa-gym leaderboard html OUT_DIR``: a static site of the shipped zoo leaderboard, opened in headless Chromium
(Debian's ``chromium``, which the Makefile's system-deps installs), sorted by radius and filtered through the URL
fragment, the order read back from the DOM the page's own JavaScript left."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from roa_gym.cli import main
from roa_gym.errors import LeaderboardError
from roa_gym.leaderboard import Leaderboard
from roa_gym.leaderboard_site import write_site
from roa_gym.search import FLAGS

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO / "evaluations" / "leaderboard-zoo-and-mujoco.csv"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _tables(dom: str) -> dict[str, list[tuple[str, float, bool]]]:
    """Per task table: (agent, radius, hidden) of each body row, in DOM order."""
    out = {}
    for task, body in re.findall(r'<table class="lb" data-task="([^"]+)">.*?<tbody>(.*?)</tbody>', dom, re.S):
        rows = []
        for attrs, cells in re.findall(r"<tr([^>]*)>(.*?)</tr>", body, re.S):
            agent = re.search(r'<td class="agent"[^>]*>([^<]*)</td>', cells).group(1)
            radius = float(re.search(r'<td class="num" data-v="([^"]*)"><b>', cells).group(1))
            rows.append((agent, radius, "hidden" in attrs))
        out[task] = rows
    return out


def _chromium_dom(index: Path, fragment: str, profile: Path) -> str:
    r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
                        "--virtual-time-budget=3000", "--dump-dom", f"{index.as_uri()}#{fragment}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert 'data-ready="1"' in r.stdout, "the page's script did not run"
    return r.stdout


def test_the_site_is_self_contained_with_a_page_per_row(tmp_path):
    index = write_site(ZOO, tmp_path / "site", figures=False)
    text = index.read_text()
    rows = Leaderboard(ZOO).rows()
    tables = _tables(text)
    assert set(tables) == {"pendulum-v1", "cartpole-v1", "inverteddoublependulum-v5", "invertedpendulum-v5"}
    assert sum(len(v) for v in tables.values()) == len(rows) == 9
    assert [a for a, _, _ in tables["cartpole-v1"]] == [r["agent"] for r in rows if r["task"] == "cartpole-v1"]
    links = re.findall(r'(?:href|src)="([^"]+)"', text)
    assert links and not [u for u in links if re.match(r"[a-z]+:", u) or u.startswith("/")]  # relative, no network
    for u in links:
        assert (index.parent / u).is_file(), u  # every link resolves inside the site
    assert "<script>" in text and "<style>" in text and "<link" not in text  # inline CSS and JS, nothing fetched
    for name, meaning in FLAGS.items():  # the flags explained, each
        assert f'<dt id="flag-{name}">' in text and f"<dd>{html.escape(meaning)}</dd>" in text
    row = next(r for r in rows if "equilibrium-fails" in r["flags"])
    page = (index.parent / "rows" / f"{row['key']}.html").read_text()
    assert f'href="../scorecards/{Path(row["scorecard"]).name}"' in page and 'href="../index.html"' in page
    assert "equilibrium-fails</dt><dd>" in page and (index.parent / "scorecards" / Path(row["scorecard"]).name
                                                     ).read_bytes() == (REPO / row["scorecard"]).read_bytes()


def test_the_cli_writes_the_site_and_refuses_a_bad_csv_in_one_line(tmp_path, capsys):
    out = tmp_path / "site"
    assert main(["leaderboard", "html", str(out), "--leaderboard", str(ZOO), "--no-figures", "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(out / "index.html")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["leaderboard", "html", str(tmp_path / "x"), "--leaderboard", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected a roa_gym leaderboard CSV" in err[0]
    with pytest.raises(LeaderboardError, match="does not exist"):
        write_site(tmp_path / "none.csv", tmp_path / "y")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install chromium; the "
                                             "Makefile's system-deps installs it)")
def test_chromium_sorts_by_radius_and_filters(tmp_path):
    index = write_site(ZOO, tmp_path / "site")  # with the figures
    for fig in ("leaderboard-zoo-and-mujoco-radius.png", "leaderboard-zoo-and-mujoco-radius-vs-return.png"):
        assert f'<img src="figures/{fig}"' in index.read_text() and (index.parent / "figures" / fig).stat().st_size
    file_order = [r for _, r, _ in _tables(index.read_text())["cartpole-v1"]]
    assert file_order != sorted(file_order)  # the CSV's order is not the sorted one: the sort has work to do

    dom = _tables(_chromium_dom(index, "sort=radius", tmp_path / "profile"))
    for task, rows in dom.items():
        radii = [r for _, r, _ in rows]
        assert radii == sorted(radii), task
    assert [r for _, r, _ in dom["cartpole-v1"]] == [0.0, 0.02672761077156782, 0.08230707392259462,
                                                    0.22369950021466195]

    dom = _tables(_chromium_dom(index, "sort=-radius&filter=dqn", tmp_path / "profile"))
    cart = dom["cartpole-v1"]
    assert [r for _, r, _ in cart] == sorted((r for _, r, _ in cart), reverse=True)
    assert [a for a, _, hidden in cart if not hidden] == ["dqn/CartPole-v1_1", "dqn/CartPole-v1_1"]
    assert all(hidden for rows in (dom["pendulum-v1"], dom["invertedpendulum-v5"]) for _, _, hidden in rows)
