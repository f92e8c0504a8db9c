"""Regenerate the shipped-agents table (return and ROA radius per agent) for docs/results/agents.md.

Run from the repository root::

    python evaluations/agents_table.py [--episodes 5] [--agents NAME ...]

For every bundle ``agents/*/agent.toml`` (the rl-zoo runs excepted) it loads the agent through
``roa_gym.policies.load_policy``, measures the deterministic episode return on the bundle's task
(the task env's default resets and episode length; episode ``i`` seeded ``1000 + i``) and estimates
the ROA radius with ``roa_gym.estimate_roa`` on the same task: autodiff through the task's torch
model where the task has one and the policy is differentiable, else fd-forward through
``GymClosedLoop`` (the black-box path). The estimator budget is the task's attack defaults capped
to the table budget below (pixel tasks get the smaller one: every rollout renders).

Writes ``evaluations/results/agents.md`` (the table, with its protocol) and ``agents.csv``.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import time

import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "evaluations" / "results"
STATE_BUDGET = {"restarts": 2, "steps": 5, "rtol": 0.05, "n_check": 64, "patience": 2}
PIXEL_BUDGET = {"restarts": 1, "steps": 2, "rtol": 0.1, "n_check": 16, "patience": 1}
_PIXEL_DEFAULT = dict(PIXEL_BUDGET)


def bundles(names: list[str] | None = None) -> list[pathlib.Path]:
    """Shipped bundle folders, sorted (rl-zoo runs excepted)."""
    out = []
    for card in sorted((ROOT / "agents").glob("*/agent.toml")):
        if names and card.parent.name not in names:
            continue
        out.append(card.parent)
    return out


def roa_settings(task, budget: dict) -> dict:
    """The estimate's settings for a task at a budget: the task's norm, T, delta, eps and update, the budget's
    search settings (restarts and steps no more than the task's own)."""
    settings = {k: v for k, v in task.attack.items() if k in ("p", "horizon", "delta", "eps", "update")}
    settings.update({k: min(v, task.attack.get(k, v)) if k in ("restarts", "steps") else v for k, v in budget.items()})
    return settings


def evaluate(folder: pathlib.Path, episodes: int, warm: dict | None = None, roa: bool = True) -> dict:
    """Return and ROA radius of one bundle.

    ``warm`` maps bundle names to their estimates: a distilled agent's estimate is warm-started from
    its teacher's (same dynamics and spec; the hinted radii are attacked like any other, so nothing
    is carried over unchecked). ``roa=False`` measures the return only (radius NaN, said in the note).
    """
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.search import estimate_roa
    from roa_gym.tasks import load_task
    from roa_gym.train import policy_return

    card = tomllib.loads((folder / "agent.toml").read_text())
    task = load_task(card["task"])
    policy, note = load_policy(folder), ""
    t0 = time.perf_counter()
    mean, std = policy_return(policy, task, n_episodes=episodes)
    t_ret = time.perf_counter() - t0
    pixels = task.obs == "pixels"
    budget = PIXEL_BUDGET if pixels else STATE_BUDGET
    if pixels and PIXEL_BUDGET != _PIXEL_DEFAULT:
        note = f"ROA at the budget {PIXEL_BUDGET} (--pixel-budget), not the pixel default"
    settings = roa_settings(task, budget)
    loop = None
    grad = "fd-forward"
    if not pixels and getattr(policy, "differentiable", False):
        loop = task.torch_loop(policy)
        if loop is not None:
            grad = "autodiff"
    if loop is None and roa:
        loop = GymClosedLoop(task, policy, n_envs=16)
    teacher = pathlib.Path(str(card.get("training", {}).get("teacher", ""))).name
    warm_est = (warm or {}).get(teacher)
    if warm_est is not None and warm_est.horizon == settings.get("horizon", task.spec.horizon) and \
            warm_est.r_max > 0 and len(warm_est.C) == task.spec.n:
        note = (note + "; " if note else "") + "pixel estimates warm-started from the teacher's estimate"
    else:
        warm_est = None
    if not roa:
        training = card.get("training", {})
        note = (note + "; " if note else "") + ("ROA not estimated in this run (--no-roa: pixel fd-forward at "
                                                "T=500 did not fit the session budget)")
        nan = float("nan")
        return {"agent": folder.name, "task": task.name, "obs": task.obs, "algorithm": card.get("algorithm", ""),
                "path": training.get("path", training.get("algorithm", card.get("algorithm", ""))),
                "steps": training.get("steps", ""), "return_mean": mean, "return_std": std, "episodes": episodes,
                "radius": nan, "r_lo": nan, "r_hi": nan, "at_cap": False, "r_max": nan, "norm": "", "T": "",
                "delta": "", "grad": "", "n_rollouts": 0, "check": "",
                "size_kB": round((folder / card["checkpoint"]).stat().st_size / 1024),
                "wall_s": round(time.perf_counter() - t0, 1), "return_wall_s": round(t_ret, 1), "budget": "",
                "note": note}
    est = estimate_roa(loop, grad=grad, seed=0, warm_start=warm_est, **settings)
    if warm is not None:
        warm[folder.name] = est
    if hasattr(loop, "close"):
        loop.close()
    training = card.get("training", {})
    return {"agent": folder.name, "task": task.name, "obs": task.obs, "algorithm": card.get("algorithm", ""),
            "path": training.get("path", training.get("algorithm", card.get("algorithm", ""))),
            "steps": training.get("steps", ""), "return_mean": mean, "return_std": std, "episodes": episodes,
            "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi, "at_cap": est.at_cap, "r_max": est.r_max,
            "norm": est.norm_label, "T": est.horizon, "delta": est.delta, "grad": grad,
            "n_rollouts": est.n_rollouts, "check": f"{est.check_failures}/{est.check_n}",
            "size_kB": round((folder / card["checkpoint"]).stat().st_size / 1024) if card.get("checkpoint") and
            (folder / card["checkpoint"]).is_file() else "", "wall_s": round(time.perf_counter() - t0, 1),
            "return_wall_s": round(t_ret, 1), "budget": str(budget),
            "flags": ", ".join(est.flags) or "-",
            "note": "; ".join([note] * bool(note) + [s.describe() for s in est.invariant_sets[:2]])}


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        return f"{v:.3g}"
    return str(v)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--agents", nargs="*", help="bundle folder names (default: all)")
    ap.add_argument("--out", default=str(OUT / "agents"))
    ap.add_argument("--render-only", action="store_true", help="rewrite agents.md from agents.csv, evaluate nothing")
    ap.add_argument("--no-roa", nargs="*", default=[], help="bundle names to measure the return of only")
    ap.add_argument("--pixel-budget", default="", help="override PIXEL_BUDGET, e.g. 'steps=1,rtol=0.25,n_check=8'")
    a = ap.parse_args(argv)
    for item in filter(None, a.pixel_budget.split(",")):
        k, _, v = item.partition("=")
        if k not in PIXEL_BUDGET:
            raise SystemExit(f"expected --pixel-budget keys among {sorted(PIXEL_BUDGET)}, actual value: {k!r}")
        PIXEL_BUDGET[k] = type(PIXEL_BUDGET[k])(float(v)) if isinstance(PIXEL_BUDGET[k], int) else float(v)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import pandas as pd
    import torch

    torch.set_num_threads(1)
    rows = []
    warm: dict = {}
    # state agents first: their estimates warm-start their pixel students
    folders = [] if a.render_only else bundles(a.agents)
    folders.sort(key=lambda f: tomllib.loads((f / "agent.toml").read_text()).get("observation", {}).get("mode") ==
                 "pixels")
    for folder in folders:
        row = evaluate(folder, a.episodes, warm, roa=folder.name not in a.no_roa)
        print(" ".join(f"{k}={_fmt(v)}" for k, v in row.items()), flush=True)
        rows.append(row)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if a.render_only:
        df = pd.read_csv(out.with_suffix(".csv")).sort_values("agent")
    elif a.agents and out.with_suffix(".csv").is_file():  # partial rerun: replace those rows only
        old = pd.read_csv(out.with_suffix(".csv"))
        old = old[~old.agent.isin([r["agent"] for r in rows])]
        df = pd.concat([old, pd.DataFrame(rows)], ignore_index=True).sort_values("agent")
    else:
        df = pd.DataFrame(rows).sort_values("agent")
    if not a.render_only:  # a render reads the CSV and leaves it as it is (pandas would rewrite 2 as 2.0)
        df.to_csv(out.with_suffix(".csv"), index=False)
    cols = ["agent", "task", "obs", "path", "steps", "return", "radius", "bracket", "norm", "T", "delta", "grad",
            "n_rollouts", "check", "flags", "size_kB"]
    lines = [
        "# Shipped agents",
        "",
        "Generated by `python evaluations/agents_table.py" + (f" --episodes {a.episodes}" if a.episodes != 5 else "")
        + (f" --pixel-budget {a.pixel_budget}" if a.pixel_budget else "") + "` (rows may come from runs with "
        "`--agents NAME ...`; each row's budget is in agents.csv).\nReturn: deterministic actions, mean +/- std "
        "over the episodes, task env's default resets and length "
        "(seeds 1000+i). Radius: `estimate_roa` on the same task (seed 0), the task's norm/T/delta, budget "
        f"state {STATE_BUDGET}, pixels {PIXEL_BUDGET}; autodiff where the task has a torch model, else fd-forward "
        "through the real env. It is an estimate (a PGD attack found nothing inside the ball), not a certificate; "
        "`check` = failures among uniform samples inside the ball; `flags`: the estimate's reliability flags "
        "(the user guide's flags table), with the nearest failing invariant sets in the notes. Each row is one "
        "draw of the search (seed 0); where the loss is a staircase in the state (pixels, discrete actions) another "
        "seed can find a failure inside the ball this one cleared, so the radius of such a row is an upper estimate "
        "that depends on the seed (the leaderboards' `seeds-disagree`).",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in df.to_dict("records"):
        cells = dict(r)
        cells["return"] = f"{r['return_mean']:.1f} +/- {r['return_std']:.1f} ({r['episodes']})"
        cells["radius"] = _fmt(float(r["radius"])) + (" (cap)" if bool(r["at_cap"]) else "")
        cells["bracket"] = f"[{_fmt(float(r['r_lo']))}, {_fmt(float(r['r_hi']))}]"
        cells["flags"] = r.get("flags") if isinstance(r.get("flags"), str) else "-"
        lines.append("| " + " | ".join(_fmt(cells[c]) for c in cols) + " |")
    notes = [f"`{r['agent']}`: {r['note']}" for r in df.to_dict("records")
             if isinstance(r.get("note"), str) and r["note"]]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
