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
    assert sum(len(v) for v in tables.values()) == len(rows) == 25  # CartPole-v1's two cells under 5 seeds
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
    one = Leaderboard(tmp_path / "one.csv")
    one.upsert([row])
    write_site(one.path, tmp_path / "site", figures=False)  # the same folder, a board of one row
    assert [p.stem for p in (index.parent / "rows").iterdir()] == [row["key"]]
    assert len(_tables(index.read_text())["cartpole-v1"]) == 1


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
    # every cartpole-v1 row of the CSV, in the browser's sorted order
    assert [r for _, r, _ in dom["cartpole-v1"]] == sorted(
        float(row["radius"]) for row in Leaderboard(ZOO).rows() if row["task"] == "cartpole-v1")

    dom = _tables(_chromium_dom(index, "sort=-radius&filter=dqn", tmp_path / "profile"))
    cart = dom["cartpole-v1"]
    assert [r for _, r, _ in cart] == sorted((r for _, r, _ in cart), reverse=True)
    dqn = [row["agent"] for row in Leaderboard(ZOO).rows() if row["agent"].startswith("dqn/")]
    assert [a for a, _, hidden in cart if not hidden] == dqn and len(dqn) == 10  # 2 cells x 5 seeds
    assert all(hidden for rows in (dom["pendulum-v1"], dom["invertedpendulum-v5"]) for _, _, hidden in rows)


class _DevTools:
    """Chromium driven over its DevTools protocol on a pipe (``--remote-debugging-pipe``: fds 3 and 4, messages
    ended by NUL), so the page is clicked and typed into as a user would; nothing listens on a port."""

    def __init__(self, url: str, profile: Path) -> None:
        import os

        r_in, self.w = os.pipe()
        self.r, w_out = os.pipe()

        def fds() -> None:  # the browser reads commands on fd 3 and writes replies on fd 4
            a, b = os.dup(r_in), os.dup(w_out)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                                      f"--user-data-dir={profile}", "--remote-debugging-pipe", url],
                                     preexec_fn=fds, close_fds=False, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        os.close(r_in)
        os.close(w_out)
        self.buf, self.n = b"", 0
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]

    def call(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30) -> dict:
        import json
        import os
        import select
        import time

        self.n += 1
        msg = {"id": self.n, "method": method, "params": params or {}, **({"sessionId": session} if session else {})}
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while True:
            while b"\0" in self.buf:
                raw, self.buf = self.buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self.n:
                    assert "error" not in reply, reply
                    return reply["result"]
            ready, _, _ = select.select([self.r], [], [], max(0.0, end - time.monotonic()))
            assert ready, f"no reply to {method} within {timeout} s"
            chunk = os.read(self.r, 1 << 16)
            assert chunk, "chromium closed the pipe"
            self.buf += chunk

    def js(self, expression: str):
        return self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True},
                         self.session)["result"].get("value")

    def close(self) -> None:
        import os

        try:
            self.call("Browser.close", timeout=10)
        finally:
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            os.close(self.w)
            os.close(self.r)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install chromium; the "
                                             "Makefile's system-deps installs it)")
def test_clicking_a_header_sorts_and_typing_filters_in_chromium(tmp_path):
    import time

    index = write_site(ZOO, tmp_path / "site", figures=False)
    browser = _DevTools(index.as_uri(), tmp_path / "profile")
    try:
        for _ in range(200):
            if browser.js("document.body && document.body.getAttribute('data-ready')") == "1":
                break
            time.sleep(0.05)
        table = "document.querySelector('table[data-task=\"cartpole-v1\"]')"
        radii = (f"Array.from({table}.tBodies[0].rows).map(r => parseFloat(r.querySelector('td.num b')"
                 f".parentNode.getAttribute('data-v')))")
        click = f"{table}.querySelector('th[data-key=radius]').click(); location.hash"
        before = browser.js(radii)
        assert before != sorted(before) and before != sorted(before, reverse=True)
        assert browser.js(click) == "#sort=-radius"  # a number column: largest first on the first click
        assert browser.js(radii) == sorted(before, reverse=True)
        assert browser.js(f"{table}.querySelector('th[data-key=radius]').getAttribute('aria-sort')") == "descending"
        assert browser.js(click) == "#sort=radius" and browser.js(radii) == sorted(before)  # a second click reverses
        shown = ("Array.from(document.querySelectorAll('table.lb tbody tr:not(.hidden) td.agent'))"
                 ".map(c => c.textContent)")
        typed = ("(() => { const b = document.getElementById('filter'); b.value = 'ppo cartpole'; "
                 "b.dispatchEvent(new Event('input')); return location.hash; })()")
        assert browser.js(typed) == "#sort=radius&filter=ppo%20cartpole"
        rows = Leaderboard(ZOO).rows()
        ppo = [r["agent"] for r in rows if r["agent"] == "ppo/CartPole-v1_1" and r["task"] == "cartpole-v1"]
        assert browser.js(shown) == ppo and len(ppo) == 10  # 2 cells x 5 seeds
        assert browser.js("document.getElementById('shown').textContent") == f"{len(ppo)} of {len(rows)} rows"
    finally:
        browser.close()
