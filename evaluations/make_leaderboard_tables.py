"""Print a leaderboard CSV as the results pages' tables: a protocol header, then per task one row per agent
with its return and its ROA radius under each (norm, T, delta, grad) setting.

    python evaluations/make_leaderboard_tables.py [evaluations/leaderboard.csv] [--task pendulum-v1]

Every number comes from the CSV, which `roa-gym leaderboard run evaluations/suites/zoo-pendulum.toml`
writes; rerun both, then `python evaluations/update_docs.py`, to regenerate docs/results/leaderboards.md.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from roa_gym.leaderboard import Leaderboard
from roa_gym.plots import FLAG_CODES
from roa_gym.report import flags_with_disagreement, markdown_table, physical_cells, protocol_header
from roa_gym.search import FLAGS

HERE = Path(__file__).resolve().parent


#: one-letter marks for the flags in a cell (the legend under the table): the leaderboard figure's codes
MARKS = FLAG_CODES


def _cell(radius: float, r_hi: float, fails: float, n: float, flags: str, note: str = "") -> str:
    txt = "1 (box)" if math.isinf(r_hi) else f"{radius:.3f}"
    if n == n and n > 0 and fails > 0:
        txt += f" ({int(fails)}/{int(n)})"
    txt += note
    marks = "".join(MARKS[f] for f in MARKS if f in str(flags))
    return txt + (f" [{marks}]" if marks else "")


def _seeds_cell(hit) -> str:
    """The cell of one agent and setting: its row's, or under several estimate seeds the smallest radius (each
    seed's r_hi is a failure of the same agent: the smallest is the tightest), with the seeds' range and every
    flag any of them carries."""
    if hit.empty:
        return ""
    best = hit.loc[hit["radius"].idxmin()]
    flags = ";".join(str(f) for f in hit["flags"] if isinstance(f, str))
    note = f" (min of {len(hit)} seeds; max {hit['radius'].max():.3f})" if len(hit) > 1 else ""
    return _cell(best["radius"], best["r_hi"], best["check_failures"], best["check_n"], flags, note)


def _units_note(sub, csv) -> str:
    """How the first column's best radius reads in the state's units (``roa-gym leaderboard show`` has every row's)."""
    first = sub[sub["setting"] == sub["setting"].iloc[0]] if "setting" in sub else sub
    first = first.loc[first.groupby("agent", sort=False)["radius"].idxmin()]  # each agent's seeds: the tightest
    best = first.loc[first["radius"].idxmax()]
    cell = physical_cells(best.to_frame().T, csv)[0]
    if not cell:
        return ""
    how = "at once" if best["norm"] == "inf" else "each alone"
    reach = cell.replace("; ", f" from x_e ({how}), ").replace(" of box", " of the box's volume")
    return (f"; in the state's units, {best['agent']}'s {best['radius']:.3f} (l{best['norm']}, T={best['T']:g}) "
            f"reaches {reach}")


def leaderboard_tables(csv: str | Path, task: str | None = None) -> str:
    """The markdown: protocol header and the per-agent table of each task in the CSV."""
    df = Leaderboard(csv).to_frame()
    if df.empty:
        raise SystemExit(f"expected rows in {csv}, actual value: an empty leaderboard; run the suite first")
    if task is not None:
        df = df[df["task"] == task]
    df = df.assign(flags=flags_with_disagreement(df))
    out = []
    for tname, sub in df.groupby("task", sort=True):
        sub = sub.copy()
        sub["setting"] = ("l" + sub["norm"].astype(str) + ", T=" + sub["T"].map("{:g}".format) + ", "
                          + sub["grad"].astype(str)
                          + sub["criterion"].map(lambda c: "" if c == "terminal" else f", {c}"))
        order = sub.drop_duplicates("setting").assign(fd=lambda d: d["grad"] != "autodiff")
        order = order.sort_values(["fd", "T", "norm"], kind="mergesort")
        settings = list(order["setting"])
        rows = []
        for agent, a in sub.groupby("agent", sort=False):
            row = {"agent": agent, "algo": a["algo"].iloc[0],
                   "return (mean +/- std)": f"{a['mean_return'].iloc[0]:.1f} +/- {a['std_return'].iloc[0]:.1f}"}
            for s in settings:
                row[s] = _seeds_cell(a[a["setting"] == s])
            rows.append(row)
        import pandas as pd

        table = pd.DataFrame(rows)
        first = settings[0]
        table = table.sort_values(first, ascending=False, key=lambda c: c.str.split().str[0].astype(float))
        out.append(f"**{tname}** ({sub['env'].iloc[0]}), radius in the task's C-metric (r_max = "
                   f"{sub['r_max'].max():g}; 1 (box) = no counterexample in the whole admissible box)"
                   + _units_note(sub, csv) + ":")
        out.append(markdown_table(table))
    header = protocol_header(df)
    note = ("(a/b) after a radius: a of b uniform samples inside the estimated ball fail (the check). [..]: the "
            "estimate's flags: " + "; ".join(f"{m} `{f}`" for f, m in MARKS.items()) + " (meanings: the flags table "
            "in the user guide).")
    assert set(MARKS) == set(FLAGS)
    return header + "\n\n" + note + "\n\n" + "\n\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", nargs="?", default=str(HERE / "leaderboard.csv"))
    ap.add_argument("--task", default=None)
    a = ap.parse_args(argv)
    print(leaderboard_tables(a.csv, a.task))
    return 0


if __name__ == "__main__":
    sys.exit(main())
