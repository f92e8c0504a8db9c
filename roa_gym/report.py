"""Leaderboard reports: rows ranked within comparable groups, and rendered as text or markdown.

Works on the DataFrame of a leaderboard (:meth:`roa_gym.leaderboard.Leaderboard.to_frame`); the figures are in
:mod:`roa_gym.plots`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from roa_gym.errors import LeaderboardError


#: Rows ranked against each other: the same task, scaling C and :data:`roa_gym.config.GROUP_FIELDS` (norm, T,
#: delta, gradient mode, criterion), as columns (``criterion`` is derived from ``settings`` by the frame).
def _group() -> tuple[str, ...]:
    from roa_gym.config import COLUMN_OF, GROUP_FIELDS

    return ("task", "scale", *(COLUMN_OF.get(f, f) for f in GROUP_FIELDS))


GROUP = _group()


def ranking(df, sort: str = "radius", ascending: bool | None = None):
    """Rank rows within comparable groups; adds a ``rank`` column (1 = best)."""
    if sort not in df.columns:
        raise LeaderboardError(f"expected a sort column from {list(df.columns)}, actual value: {sort!r}")
    if ascending is None:
        ascending = sort in ("n_rollouts", "wall_s", "check_failures", "check_upper95", "std_return")
    if df.empty:
        return df.assign(rank=[])
    df = df.sort_values([*GROUP, sort], ascending=[True] * len(GROUP) + [ascending], kind="mergesort")
    df = df.assign(rank=df.groupby(list(GROUP), dropna=False)[sort].rank(method="min", ascending=ascending))
    return df.reset_index(drop=True)


def markdown_table(df, columns: Sequence[str] | None = None, *, floatfmt: str = ".3g") -> str:
    """A GitHub-markdown table of a DataFrame (no tabulate dependency)."""
    columns = list(columns or df.columns)

    def cell(v: Any) -> str:
        if isinstance(v, float):
            if math.isnan(v):
                return ""
            if math.isinf(v):
                return "inf"
            return format(v, floatfmt)
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for _, r in df[columns].iterrows():
        lines.append("| " + " | ".join(cell(r[c]) for c in columns) + " |")
    return "\n".join(lines)


def protocol_header(df) -> str:
    """The protocol of a leaderboard's rows, as markdown lines (what the numbers mean)."""
    def vals(col: str) -> str:
        v = sorted({str(x) for x in df[col].dropna()}, key=str)
        return ", ".join(v) if v else "-"

    fmt = lambda col: ", ".join(f"{x:g}" for x in sorted(set(df[col].dropna())))  # noqa: E731
    lines = [
        f"Protocol: T = {fmt('T')}; delta = {fmt('delta')} (x0 fails when ||d(x_T, x_e)||^2 > delta, on divergence, "
        f"or on termination where that is failure); norm = l{vals('norm').replace(', ', ', l')}; C = {vals('scale')} "
        f"(spec: the task's diagonal scaling); restarts = {fmt('restarts')}; steps = {fmt('steps')}; rtol = "
        f"{fmt('rtol')}; grad = {vals('grad')}; seeds = {fmt('seed')}; return over {fmt('episodes')} episodes.",
        "Radius: the largest r with no failing x0 found by the attack in {x : ||C (x - x_e)||_p <= r}: an estimate, "
        "not a certificate; [r_lo, r_hi] brackets it (r_hi: a counterexample in hand; inf: none up to r_max, the "
        "whole admissible box). check: failures among uniform samples in the ball (and the one-sided 95% upper "
        "bound on the failing fraction); a nonzero count means the attack missed failing states inside the ball, "
        "so that radius overestimates.",
    ]
    crits = sorted(set(df["criterion"])) if "criterion" in df else []
    if any(c != "terminal" for c in crits):
        lines.append(f"Criteria: {', '.join(crits)} (docs/method.md §1: terminal tests x_T; settle(k) each of the "
                     f"last k steps; tail(t0) each step from t0 on; survival only termination, divergence and leaving "
                     f"the safe box). Radii under different criteria are ranked apart.")
    return "\n\n".join(lines)


def flags_with_disagreement(df) -> list[str]:
    """Each row's ``flags`` cell, with ``grad-modes-disagree`` added where another row of the same cell
    (agent sha256, task, norm, scale, T, delta) ran under another gradient mode and their brackets conflict
    (one's r_lo above the other's r_hi beyond rtol: one mode cleared a ball holding the other's
    counterexample)."""
    from roa_gym.search import brackets_conflict

    out = [str(f) if isinstance(f, str) else "" for f in df["flags"]]
    cell = ["agent_sha256", "task", "norm", "scale", "T", "delta"] + (["criterion"] if "criterion" in df else [])
    recs = df[cell + ["grad", "r_lo", "r_hi", "rtol"]].to_dict("records")
    for i, a in enumerate(recs):
        for j, b in enumerate(recs):
            if j == i or a["grad"] == b["grad"] or any(a[c] != b[c] for c in cell):
                continue
            rtol = max(a["rtol"] if a["rtol"] == a["rtol"] else 0, b["rtol"] if b["rtol"] == b["rtol"] else 0)
            if brackets_conflict(a["r_lo"], a["r_hi"], b["r_lo"], b["r_hi"], rtol):
                parts = [f for f in out[i].split(";") if f]
                if "grad-modes-disagree" not in parts:
                    out[i] = ";".join(parts + ["grad-modes-disagree"])
    return [f.replace(";", ", ") or "-" for f in out]


def render_table(lb: Any, *, sort: str = "radius", task: str | None = None, markdown: bool = False) -> str:
    """The ranked leaderboard (a :class:`~roa_gym.leaderboard.Leaderboard`) as text (or markdown with the protocol
    header, for the README)."""
    df = lb.to_frame()
    if task is not None:
        df = df[df["task"] == task]
        if df.empty:
            raise LeaderboardError(f"expected a task present in {str(lb.path)!r}, actual value: {task!r}; present: "
                                   f"{sorted(set(lb.to_frame()['task']))}")
    if df.empty:
        return f"(leaderboard {lb.path} is empty)"
    rk = ranking(df, sort=sort)
    rk = rk.assign(flags=flags_with_disagreement(rk))
    rk = rk.assign(bracket=[f"[{lo:.3g}, {'inf' if math.isinf(hi) else format(hi, '.3g')}]"
                            for lo, hi in zip(rk["r_lo"], rk["r_hi"])],
                   ret=[f"{m:.1f} +/- {s:.1f}" for m, s in zip(rk["mean_return"], rk["std_return"])],
                   check=[f"{int(f)}/{int(n)}" if n == n else "" for f, n in zip(rk["check_failures"],
                                                                                   rk["check_n"])],
                   T_=rk["T"].map("{:g}".format), delta_=rk["delta"].map("{:g}".format),
                   n_rollouts_=rk["n_rollouts"].map(lambda v: "" if v != v else f"{int(v)}"),
                   rank_=rk["rank"].map(lambda v: f"{int(v)}"))
    cols = ["rank_", "agent", "algo", "task", "norm", "T_", "delta_", "grad", "radius", "bracket", "ret", "check",
            "n_rollouts_", "wall_s", "flags"]
    if "criterion" in rk and (rk["criterion"] != "terminal").any():
        cols.insert(cols.index("grad") + 1, "criterion")
    view = rk[cols].rename(columns={"rank_": "rank", "T_": "T", "delta_": "delta", "ret": "return",
                                    "n_rollouts_": "rollouts", "bracket": "[r_lo, r_hi]"})
    if markdown:
        return protocol_header(df) + "\n\n" + markdown_table(view, floatfmt=".3g")
    return view.to_string(index=False)


__all__ = ["GROUP", "ranking", "markdown_table", "protocol_header", "flags_with_disagreement", "render_table"]
