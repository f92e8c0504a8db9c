"""Leaderboard CSV: schema, dedupe by key, concurrent writers, atomic writes, bad files left untouched."""

from __future__ import annotations

import csv
import math
import re
import subprocess
import sys

import pytest

from roa_gym.errors import LeaderboardError
from roa_gym.leaderboard import COLUMNS, Leaderboard, row_key
from roa_gym.report import markdown_table


def _row(i: int, **kw) -> dict:
    r = {"agent": f"agent-{i}", "algo": "sac", "env": "Pendulum-v1", "obs": "state", "norm": "2", "T": 200,
         "delta": 0.01, "radius": 0.1 * i, "r_lo": 0.1 * i, "r_hi": 0.1 * i + 0.01, "mean_return": -150.0 - i,
         "std_return": 10.0, "n_rollouts": 100 + i, "wall_s": 1.5, "seed": 0, "created_at": "2024-01-01T00:00:00",
         "agent_sha256": f"{i:064x}", "task": "pendulum-v1", "grad": "autodiff", "restarts": 4, "steps": 20,
         "rtol": 0.002, "eps": 1e-4, "scale": "spec", "episodes": 5}
    r.update(kw)
    return r


def test_upsert_dedupes_by_key_and_round_trips_floats(tmp_path):
    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert([_row(1), _row(2)])
    lb.upsert([_row(1, radius=0.123456789012345, created_at="later")])
    rows = lb.rows()
    assert [r["agent"] for r in rows] == ["agent-1", "agent-2"]  # replaced in place, file order kept
    assert float(rows[0]["radius"]) == 0.123456789012345
    assert rows[0]["created_at"] == "later"
    # another setting (seed, norm, T ...) is another row
    lb.upsert([_row(1, seed=1), _row(1, norm="inf")])
    assert len(lb) == 4
    with open(lb.path, newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS


def test_key_is_canonical_and_needs_agent_identity():
    a = row_key(_row(1, T=200, delta=0.01))
    assert a == row_key(_row(1, T="200", delta="0.01")) == row_key(_row(1, T=200.0))
    assert a != row_key(_row(1, T=100))
    assert a != row_key(_row(2))
    # hashes made only of digits are text, not numbers
    assert row_key(_row(1, agent_sha256="1" * 64)) != row_key(_row(1, agent_sha256="1" * 63 + "2"))
    # an agent without a file is keyed by its path
    assert row_key(_row(1, agent_sha256="", agent="x")) != row_key(_row(1, agent_sha256="", agent="y"))


def test_to_frame_ranking_markdown(tmp_path):
    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert([_row(1), _row(3), _row(2, r_hi=math.inf, at_cap=True)])
    df = lb.to_frame()
    assert df["radius"].dtype.kind == "f" and math.isinf(df.loc[df.agent == "agent-2", "r_hi"].item())
    assert bool(df.loc[df.agent == "agent-2", "at_cap"].item()) is True
    rk = lb.ranking()
    assert list(rk["agent"]) == ["agent-3", "agent-2", "agent-1"]
    assert list(rk["rank"]) == [1, 2, 3]
    assert list(lb.ranking("n_rollouts")["agent"]) == ["agent-1", "agent-2", "agent-3"]  # cheaper first
    md = markdown_table(rk, ["rank", "agent", "radius", "r_hi"])
    assert md.splitlines()[0] == "| rank | agent | radius | r_hi |"
    assert "| 2 | agent-2 | 0.2 | inf |" in md
    with pytest.raises(LeaderboardError, match=re.escape("expected a sort column")):
        lb.ranking("nope")


def test_wrong_schema_is_refused_and_left_untouched(tmp_path):
    p = tmp_path / "other.csv"
    p.write_bytes(b"name,score\nfoo,1\n")
    before = p.read_bytes()
    lb = Leaderboard(p)
    with pytest.raises(LeaderboardError, match=r"^expected a roa_gym leaderboard CSV with header .*name,score") as e:
        lb.upsert([_row(1)])
    assert "\n" not in str(e.value)
    with pytest.raises(LeaderboardError):
        lb.to_frame()
    assert p.read_bytes() == before
    assert not list(tmp_path.glob(".other.csv.*"))  # no temp file left behind


def test_ragged_row_and_unknown_column_are_errors(tmp_path):
    p = tmp_path / "lb.csv"
    lb = Leaderboard(p)
    lb.upsert([_row(1)])
    with pytest.raises(LeaderboardError, match="actual extra columns"):
        lb.upsert([dict(_row(2), colour="red")])
    p.write_text(p.read_text() + "a,b,c\n")
    before = p.read_bytes()
    with pytest.raises(LeaderboardError, match="cells per row"):
        lb.upsert([_row(3)])
    assert p.read_bytes() == before


_WRITER = r"""
import sys
from roa_gym.leaderboard import Leaderboard
path, w = sys.argv[1], int(sys.argv[2])
lb = Leaderboard(path)
for i in range(25):
    lb.upsert([{"agent": f"w{w}-{i}", "agent_sha256": f"{w:02d}{i:062d}", "task": "cubic", "norm": "2", "T": 50,
                "delta": 0.01, "radius": w + i / 100, "r_lo": w + i / 100, "r_hi": w + i / 100 + 0.001, "seed": 0}])
"""


@pytest.mark.slow
def test_concurrent_writers_4x25(tmp_path):
    p = tmp_path / "lb.csv"
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(p), str(w)]) for w in range(4)]
    assert [pr.wait(timeout=120) for pr in procs] == [0, 0, 0, 0]
    lb = Leaderboard(p)
    df = lb.to_frame()
    assert len(df) == 100
    assert df["key"].is_unique and df["agent"].is_unique
    assert set(df["agent"]) == {f"w{w}-{i}" for w in range(4) for i in range(25)}
    # a rerun of the same key replaces its row
    lb.upsert([{"agent": "w0-0", "agent_sha256": "00" + "0" * 62, "task": "cubic", "norm": "2", "T": 50,
                "delta": 0.01, "radius": 9.0, "r_lo": 9.0, "r_hi": 9.1, "seed": 0}])
    df = lb.to_frame()
    assert len(df) == 100 and df.loc[df.agent == "w0-0", "radius"].item() == 9.0


@pytest.mark.parametrize("schema", [0, 1], ids=["before-flags", "before-settings"])
def test_a_csv_in_an_earlier_schema_is_read_and_upgraded(tmp_path, schema):
    """A CSV written before the flags or the settings column existed is read (those cells empty, the key
    checked by the key recipe of its time) and upgraded by the next write."""
    from roa_gym.leaderboard import _LEGACY_SCHEMAS, row_key
    from roa_gym.report import render_table

    columns, key_fields = _LEGACY_SCHEMAS[schema]
    path = tmp_path / "old.csv"
    lb = Leaderboard(path)
    lb.upsert([_row(1, flags="invariant-set-found;flat-loss")])
    row = dict(lb.rows()[0])
    row["key"] = row_key(row, key_fields)
    with open(path, "w", newline="") as f:  # the same row in the old schema, keyed as then
        w = csv.writer(f)
        w.writerow(columns)
        w.writerow([row[c] for c in columns])
    old = Leaderboard(path).rows()[0]
    assert old["settings"] == "" and old["key"] == row_key(old)
    assert old["flags"] == ("" if schema == 0 else "invariant-set-found;flat-loss")
    lb.upsert([_row(2, flags="check-failures")])
    with open(path, newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS
    assert [r["flags"] for r in lb.rows()][-1] == "check-failures" and len(lb.rows()) == 2
    assert "check-failures" in render_table(lb)
    # a cut key in the old schema is still caught, by the old recipe
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        w.writerow([row[c] if c != "key" else row[c][:7] for c in columns])
    with pytest.raises(LeaderboardError, match="expected line 2 of"):
        Leaderboard(path).rows()


def test_grad_modes_disagree_is_flagged_across_rows(tmp_path):
    """Same agent and cell, autodiff and fd-forward: fd's counterexample at 0.21 lies inside autodiff's 0.5."""
    from roa_gym.report import flags_with_disagreement

    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert([_row(5, grad="autodiff"), _row(1, grad="fd-forward", agent_sha256=f"{5:064x}", r_hi=0.21),
               _row(3, grad="fd-forward")])
    flags = flags_with_disagreement(lb.to_frame())
    assert flags == ["grad-modes-disagree", "grad-modes-disagree", "-"]


def test_seeds_disagree_is_flagged_across_rows_and_a_group_takes_each_agents_smallest_radius(tmp_path):
    """One agent and cell under seeds 0, 1, 2: seed 1's counterexample at 0.21 lies inside the ball seed 0 cleared
    (0.30), so both carry seeds-disagree; seed 2's wide bracket [0.19, 0.30] conflicts with neither. The same seeds
    of another agent, and another gradient mode of the first, are other cells."""
    from roa_gym.report import flags_with_disagreement, seed_groups

    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert([_row(1, seed=0, radius=0.30, r_lo=0.30, r_hi=0.31), _row(1, seed=1, radius=0.20, r_lo=0.20, r_hi=0.21),
               _row(1, seed=2, radius=0.19, r_lo=0.19, r_hi=0.30),
               _row(2, seed=1, radius=0.5, r_lo=0.5, r_hi=0.51),
               _row(1, seed=0, grad="fd-forward", radius=0.205, r_lo=0.205, r_hi=0.30)])
    df = lb.to_frame()
    got = dict(zip(zip(df["agent"], df["seed"], df["grad"]), flags_with_disagreement(df)))
    assert got == {("agent-1", 0, "autodiff"): "seeds-disagree", ("agent-1", 1, "autodiff"): "seeds-disagree",
                   ("agent-1", 2, "autodiff"): "-", ("agent-2", 1, "autodiff"): "-", ("agent-1", 0, "fd-forward"): "-"}
    # a family of two agents, the first under three estimate seeds: it counts once, with its smallest radius
    lb2 = Leaderboard(tmp_path / "family.csv")
    lb2.upsert([_row(1, seed=k, radius=r, r_lo=r, r_hi=r + 0.01, group="sac") for k, r in enumerate((0.14, 0.10, 0.12))]
               + [_row(2, radius=0.16, r_lo=0.16, r_hi=0.17, group="sac")])
    [(_, rows, ci, k)] = seed_groups(lb2.to_frame())
    assert (len(rows), k) == (4, 2) and ci[0] == pytest.approx((0.10 + 0.16) / 2)


def test_write_goes_through_a_symlink_to_a_shared_csv(tmp_path):
    shared = tmp_path / "shared" / "lb.csv"
    shared.parent.mkdir()
    Leaderboard(shared).upsert([_row(1)])
    link = tmp_path / "mine.csv"
    link.symlink_to(shared)
    Leaderboard(link).upsert([_row(2)])
    assert link.is_symlink() and link.resolve() == shared.resolve()  # still a link
    assert [r["agent"] for r in Leaderboard(shared).rows()] == ["agent-1", "agent-2"]  # the shared file got it


def test_write_keeps_the_file_mode(tmp_path):
    import os
    import stat

    path = tmp_path / "lb.csv"
    Leaderboard(path).upsert([_row(1)])
    os.chmod(path, 0o640)
    Leaderboard(path).upsert([_row(2)])
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640  # not mkstemp's 0600
    new = tmp_path / "new.csv"
    Leaderboard(new).upsert([_row(1)])
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(new).st_mode) == 0o666 & ~umask


def test_read_only_csv_and_fifo_are_refused_untouched(tmp_path):
    import os

    ro = tmp_path / "ro.csv"
    Leaderboard(ro).upsert([_row(1)])
    before = ro.read_bytes()
    os.chmod(ro, 0o444)
    with pytest.raises(LeaderboardError, match=r"read-only \(mode 0444\); chmod u\+w it"):
        Leaderboard(ro).upsert([_row(2)])  # refused by its mode bits, even for root
    assert ro.read_bytes() == before
    fifo = tmp_path / "lb.fifo"
    os.mkfifo(fifo)
    for call in (lambda lb: lb.upsert([_row(1)]), lambda lb: lb.rows(), lambda lb: lb.check_writable()):
        with pytest.raises(LeaderboardError, match="is a FIFO, socket or device"):
            call(Leaderboard(fifo))
    assert fifo.is_fifo()
    link = tmp_path / "to-fifo.csv"
    link.symlink_to(fifo)
    with pytest.raises(LeaderboardError, match="is a FIFO, socket or device"):
        Leaderboard(link).check_writable()


@pytest.mark.slow
def test_cli_refuses_a_read_only_leaderboard_before_any_work(tmp_path, capsys, monkeypatch):
    """Through main() (what the console script calls), in this process."""
    import os

    from roa_gym.cli import main

    monkeypatch.delenv("ROA_GYM_DEBUG", raising=False)
    ro = tmp_path / "ro.csv"
    Leaderboard(ro).upsert([_row(1)])
    os.chmod(ro, 0o444)
    rc = main(["evaluate", "--task", "pendulum-yin-state", "--leaderboard", str(ro), "--out", str(tmp_path / "sc")])
    assert rc == 2 and "read-only" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "sc").exists()  # nothing was computed or written


def test_to_frame_keeps_text_text_and_numbers_numeric(tmp_path):
    import pandas as pd

    from roa_gym.leaderboard import CSV_DTYPES, NUMERIC

    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert([_row(1), _row(2, norm="inf", group="1", r_hi=math.inf), _row(3, norm="1", flags="")])
    df = lb.to_frame()
    assert list(df["norm"]) == ["2", "inf", "1"] and all(isinstance(v, str) for v in df["norm"])
    assert list(df["group"]) == ["", "1", ""] and list(df["flags"]) == ["", "", ""]
    assert all(pd.api.types.is_numeric_dtype(df[c]) for c in NUMERIC)
    assert math.isinf(df["r_hi"].iloc[1]) and df["T"].iloc[0] == 200
    # what a plain read_csv does to the same file, and the dtype hint that undoes it
    raw = pd.read_csv(lb.path)
    assert pd.api.types.is_float_dtype(raw["norm"]) and math.isinf(raw["norm"].iloc[1])
    hinted = pd.read_csv(lb.path, dtype=CSV_DTYPES, keep_default_na=False)
    assert list(hinted["norm"]) == ["2", "inf", "1"] and list(hinted["group"]) == ["", "1", ""]


def test_file_from_before_the_group_column_keeps_its_keys(tmp_path, repo):
    import io

    # the shipped rows as a file of the schema before the column (every column but group, in order)
    shipped = list(csv.DictReader((repo / "evaluations" / "leaderboard.csv").read_text().splitlines()))
    old_cols = [c for c in COLUMNS if c != "group"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=old_cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(shipped)
    path = tmp_path / "lb.csv"
    path.write_text(buf.getvalue())
    lb = Leaderboard(path)
    before = [r["key"] for r in shipped]
    assert [r["key"] for r in lb.rows()] == before and all(r["group"] == "" for r in lb.rows())
    lb.upsert([_row(9, group="sac")])  # the next write upgrades the file, keys unchanged
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS and [r["key"] for r in rows[:-1]] == before and rows[-1]["group"] == "sac"


@pytest.mark.slow
def test_seed_interval_of_a_group_in_show_and_plot(tmp_path):
    import numpy as np

    from roa_gym import plots
    from roa_gym.report import render_table, seed_interval

    lb = Leaderboard(tmp_path / "lb.csv")
    radii = [0.10, 0.13, 0.115, 0.16]
    lb.upsert([_row(i + 1, agent=f"sac-seed{i}", radius=r, r_lo=r, r_hi=r + 0.01, group="sac")
               for i, r in enumerate(radii)]
              + [_row(7, agent="ppo", radius=0.2, r_lo=0.2, r_hi=0.21),
                 _row(1, agent="sac-seed0", norm="inf", radius=0.09, r_lo=0.09, r_hi=0.1, group="sac")])
    mean, lo, hi = seed_interval(radii)
    # an independent percentile bootstrap of the mean (numpy, another seed) agrees to resampling noise
    rng = np.random.default_rng(99)
    boots = np.asarray(radii)[rng.integers(0, 4, size=(100_000, 4))].mean(axis=1)
    assert mean == pytest.approx(np.mean(radii))
    assert lo == pytest.approx(np.percentile(boots, 2.5), abs=2e-3) and hi == pytest.approx(np.percentile(boots, 97.5),
                                                                                            abs=2e-3)
    assert min(radii) <= lo < mean < hi <= max(radii)
    assert seed_interval([0.2, 0.2, 0.2]) == pytest.approx((0.2, 0.2, 0.2), abs=1e-15)
    with pytest.raises(ValueError, match="at least 2 seeds"):
        seed_interval([0.1])

    text = render_table(lb)
    cell = f"{mean:.3g} [{lo:.3g}, {hi:.3g}] (4 seeds)"
    lines = text.splitlines()
    assert sum(cell in ln for ln in lines) == 4  # beside each seed's row of the l2 cell
    assert all(cell not in ln for ln in lines if " ppo " in ln or " inf " in ln)  # alone in its group / its cell
    md = render_table(lb, markdown=True)
    assert "| group | group mean [95% CI] |" in md and "scipy.stats.bootstrap" in md

    _, (bars, _) = plots.plot_leaderboard(lb.to_frame(), tmp_path / "figs", return_figures=True)
    labels = [t.get_text() for ax in bars.axes for t in ax.get_yticklabels()]
    assert sum(f"sac: {mean:.3g} [{lo:.3g}, {hi:.3g}], 4 seeds (95% CI)" in t for t in labels) == 4
    assert "ppo" in labels


def test_a_suites_agent_group_reaches_the_row(tmp_path, repo):
    import dataclasses

    from roa_gym.leaderboard import rows_from_scorecard
    from roa_gym.scorecard import Scorecard
    from roa_gym.suites import _job_plan, load_suite

    suite = tmp_path / "s.toml"
    suite.write_text(f'[suite]\nroot = "{repo}"\n[[agents]]\npath = "agents/rl-zoo/sac/Pendulum-v1_1"\n'
                     f'task = "pendulum-v1"\ngroup = "sac-zoo"\n[[agents]]\npath = "agents/rl-zoo/ppo/Pendulum-v1_1"\n'
                     f'task = "pendulum-v1"\n[[settings]]\nhorizon = 20\n')
    jobs = load_suite(suite).jobs
    assert [j.group for j in jobs] == ["sac-zoo", ""]
    assert _job_plan(jobs[0], repo, {}).info.group == "sac-zoo"
    card = Scorecard.load(next((repo / "evaluations/scorecards/zoo-pendulum").glob("sac-*.json")))
    card = dataclasses.replace(card, agent=dataclasses.replace(card.agent, group="sac-zoo"))
    assert Scorecard.from_json(card.to_json()).agent.group == "sac-zoo"
    assert {r["group"] for r in rows_from_scorecard(card)} == {"sac-zoo"}
    bad = tmp_path / "bad.toml"
    bad.write_text('[[agents]]\npath = "x"\ntask = "pendulum-v1"\ngroup = 3\n')
    with pytest.raises(LeaderboardError, match="expected group to be a one-line string"):
        load_suite(bad)


def test_a_non_numeric_cell_is_an_error_naming_the_line(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1), _row(2)])
    rows = list(csv.reader(lb.open()))
    rows[2][COLUMNS.index("radius")] = "abc"  # radius is not in the key: the key check passes
    with lb.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    before = lb.read_bytes()
    for call in (lambda b: b.rows(), lambda b: b.to_frame(), lambda b: b.upsert([_row(3)])):
        # before: kept by upsert; `show` failed with "cannot convert float NaN to integer", naming no line
        with pytest.raises(LeaderboardError, match=r"expected a number in column 'radius' on line 3 of .*'abc'"):
            call(Leaderboard(lb))
    assert lb.read_bytes() == before


def test_a_duplicated_row_is_an_error_naming_both_lines(tmp_path):
    lb = tmp_path / "lb.csv"
    Leaderboard(lb).upsert([_row(1), _row(2)])
    lb.write_text(lb.read_text() + lb.read_text().splitlines()[-1] + "\n")  # tail -1 lb.csv >> lb.csv
    with pytest.raises(LeaderboardError, match=r"line 4 repeats line 3 \(key [0-9a-f]{16}\); delete one of them"):
        Leaderboard(lb).rows()  # before: shown twice by `show`, both at rank 1


def test_a_symlink_loop_is_named_not_read_as_missing(tmp_path):
    lb = tmp_path / "lb.csv"
    lb.symlink_to(lb)
    for call in (lambda b: b.rows(), lambda b: b.check_writable(), lambda b: b.upsert([_row(1)])):
        with pytest.raises(LeaderboardError, match="a symlink loop"):  # before: an OSError; `show`: "does not exist"
            call(Leaderboard(lb))
    assert lb.is_symlink() and sorted(p.name for p in tmp_path.iterdir()) == ["lb.csv"]
