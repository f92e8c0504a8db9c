"""Leaderboard reports: rows ranked within comparable groups, and rendered as text or markdown.

Works on the DataFrame of a leaderboard (:meth:`roa_gym.leaderboard.Leaderboard.to_frame`); the figures are in
:mod:`roa_gym.plots`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from roa_gym.config import COLUMN_OF, GROUP_FIELDS
from roa_gym.errors import LeaderboardError
from roa_gym.search import brackets_conflict
from roa_gym.specs import spec_from_dict
from roa_gym.tasks import load_task


#: Rows ranked against each other: the same task, scaling C and :data:`roa_gym.config.GROUP_FIELDS` (norm, T,
#: delta, gradient mode, criterion), as columns (``criterion`` is derived from ``settings`` by the frame).
def _group() -> tuple[str, ...]:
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
        "so that radius overestimates; a zero count cannot see a failing set thinner than about 3/n of the ball "
        "(n samples miss a share f with probability (1 - f)^n: 0.70 for f = 3.5e-4, n = 1000), which is what the "
        "attack-cycled and probes-only flags warn of. In state units: how far the ball reaches from x_e along "
        "each coordinate (r / C_ii, each alone in l1 and l2, all at once in linf) and the fraction of the "
        "admissible box's volume it covers.",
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
    counterexample), and ``seeds-disagree`` where another row of the same cell and gradient mode ran under
    another seed and their brackets conflict (the radius depends on the seed)."""
    out = [str(f) if isinstance(f, str) else "" for f in df["flags"]]
    cell = ["agent_sha256", "task", "norm", "scale", "T", "delta"] + (["criterion"] if "criterion" in df else [])
    seeds = list(df["seed"]) if "seed" in df else [0] * len(df)
    recs = df[cell + ["grad", "r_lo", "r_hi", "rtol"]].to_dict("records")
    for i, a in enumerate(recs):
        for j, b in enumerate(recs):
            if j == i or any(a[c] != b[c] for c in cell):
                continue
            if a["grad"] != b["grad"]:
                flag = "grad-modes-disagree"
            elif seeds[i] != seeds[j]:
                flag = "seeds-disagree"
            else:
                continue
            rtol = max(a["rtol"] if a["rtol"] == a["rtol"] else 0, b["rtol"] if b["rtol"] == b["rtol"] else 0)
            if brackets_conflict(a["r_lo"], a["r_hi"], b["r_lo"], b["r_hi"], rtol):
                parts = [f for f in out[i].split(";") if f]
                if flag not in parts:
                    out[i] = ";".join(parts + [flag])
    return [f.replace(";", ", ") or "-" for f in out]


# ---- physical units ---------------------------------------------------------------------------
def _find_file(path: str, near: Any) -> Any:
    """A scorecard path as a row records it (relative to the working folder, or to the checkout the suite ran in):
    the existing file, trying the folders above the leaderboard too; None if none exists."""
    from pathlib import Path

    p = Path(path)
    if p.is_absolute():
        return p if p.is_file() else None
    if p.is_file():
        return p
    if near is not None:
        for d in [Path(near).resolve().parent, *Path(near).resolve().parents]:
            if (d / p).is_file():
                return d / p
    return None


def row_specs(df, near: Any = None) -> list[Any]:
    """Each row's :class:`~roa_gym.specs.StateSpec` (None where unknown): from the row's scorecard where that file
    exists (it records the spec it ran under, overrides such as ``cubic:n=5`` included), else the task as loaded now;
    units the scorecard predates are taken from the task where the coordinates agree.

    Args:
        near: the leaderboard file: scorecard paths are also tried relative to the folders above it.
    """
    cache: dict = {}

    def task_spec(task: str):
        if ("task", task) not in cache:
            try:
                cache[("task", task)] = load_task(str(task)).spec
            except Exception:  # noqa: BLE001  (a task file that moved, a user's env: the cell stays empty)
                cache[("task", task)] = None
        return cache[("task", task)]

    def card_spec(path: str):
        if ("card", path) not in cache:
            spec = None
            f = _find_file(path, near) if path else None
            if f is not None:
                import json

                try:
                    spec = spec_from_dict(json.loads(f.read_text(encoding="utf-8"))["env"]["spec"])
                except (OSError, ValueError, KeyError, TypeError):
                    spec = None
            cache[("card", path)] = spec
        return cache[("card", path)]

    out = []
    for task, card in zip(df["task"], df["scorecard"] if "scorecard" in df.columns else [""] * len(df)):
        spec = card_spec(str(card) if isinstance(card, str) else "")
        now = task_spec(task)
        if spec is None:
            spec = now
        elif spec.units is None and now is not None and now.names == spec.names and now.units is not None:
            spec = spec.replace(units=now.units)
        out.append(spec)
    return out


def _scale_C(spec: Any, scale: Any) -> Any:
    import numpy as np

    if not isinstance(scale, str) or scale in ("", "spec", "default"):
        return spec.default_C()
    return np.diag([float(v) for v in scale.split(";")])


def physical_cells(df, near: Any = None) -> list[str]:
    """Each row's radius in the state's own units (:meth:`~roa_gym.specs.StateSpec.describe_ball`, compact): the
    ball's reach from x_e along each coordinate and the fraction of the box's volume it covers; "" where the spec
    is unknown."""
    out = []
    for spec, r, p, scale in zip(row_specs(df, near), df["radius"], df["norm"], df["scale"]):
        try:
            out.append("" if spec is None or r != r else spec.describe_ball(float(r), _scale_C(spec, scale), p,
                                                                           compact=True))
        except (ValueError, TypeError):  # a diagonal of another length, a norm the spec cannot use
            out.append("")
    return out


# ---- seeds of one agent family ----------------------------------------------------------------------
#: The interval over training seeds: scipy.stats.bootstrap of the mean radius, percentile method, 95%, seeded.
CI_LEVEL = 0.95
CI_RESAMPLES = 9999


def seed_interval(radii: Sequence[float], *, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): the mean of the seeds' radii and its 95% bootstrap interval (``scipy.stats.bootstrap``,
    percentile method, 9999 resamples, seeded; equal radii give a zero-width interval).

    Raises:
        ValueError: fewer than two radii.
    """
    import numpy as np

    x = np.asarray([float(v) for v in radii], dtype=float)
    if x.size < 2:
        raise ValueError(f"expected the radii of at least 2 seeds for an interval, actual value: {x.size}")
    mean = float(x.mean())
    if np.ptp(x) == 0:
        return mean, mean, mean
    from scipy.stats import bootstrap

    res = bootstrap((x,), np.mean, confidence_level=CI_LEVEL, n_resamples=CI_RESAMPLES, method="percentile",
                    random_state=np.random.default_rng(seed))
    return mean, float(res.confidence_interval.low), float(res.confidence_interval.high)


def seed_groups(df) -> list[tuple[Any, list[int], tuple[float, float, float] | None, int]]:
    """The agent families of a leaderboard frame: per (``group``, ranking cell: task, C, norm, T, delta, grad), the
    row indices, the seed interval (:func:`seed_interval` over the agents' radii; an agent evaluated under several
    evaluation seeds counts once, with its smallest radius: each seed's r_hi holds a failing start of that agent,
    so the smallest is its tightest estimate and the others over-estimate it), or None with one agent, and the
    number of agents."""
    if "group" not in df.columns:
        return []
    out = []
    sub = df[df["group"].fillna("").astype(str) != ""]
    for key, g in sub.groupby(["group", *GROUP], dropna=False, sort=True):
        who = g["agent_sha256"].where(g["agent_sha256"].astype(str) != "", "path:" + g["agent"].astype(str))
        per_agent = g.groupby(who, sort=False)["radius"].min()
        ci = seed_interval(per_agent.to_numpy()) if len(per_agent) >= 2 else None
        out.append((key, list(g.index), ci, len(per_agent)))
    return out


def seed_cells(df) -> list[str]:
    """Per row, its family's interval: ``mean [low, high] (k seeds)``; "" for rows without a group or alone in
    theirs."""
    cells = [""] * len(df)
    pos = {ix: i for i, ix in enumerate(df.index)}
    for _, rows, ci, k in seed_groups(df):
        text = "" if ci is None else f"{ci[0]:.3g} [{ci[1]:.3g}, {ci[2]:.3g}] ({k} seeds)"
        for ix in rows:
            cells[pos[ix]] = text
    return cells


def render_table(lb: Any, *, sort: str = "radius", task: str | None = None, markdown: bool = False) -> str:
    """The ranked leaderboard (a :class:`~roa_gym.leaderboard.Leaderboard`) as text (or markdown with the protocol
    header, for a results page)."""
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
                   check=[f"{int(f)}/{int(n)}" if n == n and n > 0 else "-" for f, n in zip(rk["check_failures"],
                                                                                              rk["check_n"])],
                   T_=rk["T"].map("{:g}".format), delta_=rk["delta"].map("{:g}".format),
                   n_rollouts_=rk["n_rollouts"].map(lambda v: "" if v != v else f"{int(v)}"),
                   rank_=rk["rank"].map(lambda v: f"{int(v)}"))
    rk = rk.assign(physical=physical_cells(rk, lb.path))
    cols = ["rank_", "agent", "algo", "task", "norm", "T_", "delta_", "grad", "radius", "bracket", "physical", "ret",
            "check", "n_rollouts_", "wall_s", "flags"]
    if "criterion" in rk and (rk["criterion"] != "terminal").any():
        cols.insert(cols.index("grad") + 1, "criterion")
    groups = "group" in rk.columns and bool((rk["group"].fillna("").astype(str) != "").any())
    if groups:
        rk = rk.assign(seeds=seed_cells(rk), group_=rk["group"].fillna("").astype(str))
        cols[cols.index("bracket") + 1:cols.index("bracket") + 1] = ["group_", "seeds"]
    view = rk[cols].rename(columns={"rank_": "rank", "T_": "T", "delta_": "delta", "ret": "return",
                                    "n_rollouts_": "rollouts", "bracket": "[r_lo, r_hi]",
                                    "physical": "in state units (reach; box volume)", "group_": "group",
                                    "seeds": "group mean [95% CI]"})
    if markdown:
        head = protocol_header(df)
        if groups:
            head += ("\n\ngroup mean [95% CI]: the mean radius of a group's training seeds (the agents of one "
                     "[[agents]] group, in the same task, C, norm, T, delta and grad) and its 95% bootstrap interval "
                     "(scipy.stats.bootstrap, percentile, 9999 resamples), beside each seed's own row.")
        return head + "\n\n" + markdown_table(view, floatfmt=".3g")
    return view.to_string(index=False)


__all__ = ["GROUP", "ranking", "markdown_table", "protocol_header", "flags_with_disagreement", "render_table",
           "row_specs", "physical_cells", "seed_interval", "seed_groups", "seed_cells"]
