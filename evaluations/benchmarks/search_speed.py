"""Wall time of an estimate: the search as it was (bisection, full budget every level) against today's default
(the adaptive budget, k-section where a batch is cheap, Anderson acceleration), side by side in one run.

Run from the repository root::

    python evaluations/benchmarks/search_speed.py [--repeats 3] [--parts cubic agents] [--big 10000]

Parts:

- ``cubic``: the cubic system at n = 1000 (float32, torch threads 2), by autodiff and by fd-forward, with the large-n
  budget of ``cubic_scaling.py`` (warm starts only, no probes, 10 steps per level, no sampling check).
- ``agents``: the shipped state agents' estimates on their tasks (the agents-table budget), by the gradient mode the
  evaluation picks (autodiff through a torch model, fd-forward through the black-box env).
- ``big``: the cubic at n = ``--big`` (10,000) by autodiff, once each; r_hat / r* and the profile (rollouts,
  passes, simulate time).

Each pair runs the two searches alternately, ``--repeats`` times; the table gives medians, the ratio of medians and
the radii (the same within rtol is the requirement). Writes ``evaluations/results/search_speed.{json,md}``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.search import estimate_roa  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "evaluations" / "results" / "search_speed"
#: the search as it was before the adaptive budget, k-section and the acceleration (same keys as then)
BEFORE = {"budget": "full", "ksection": 1, "accelerate": False}
NEW = {"budget": "adaptive", "accelerate": True}
LARGE = {"restarts": 0, "probes": 0, "steps": 10, "n_check": 0}
AGENT_BUDGET = {"restarts": 2, "steps": 5, "rtol": 0.05, "n_check": 64, "patience": 2}
#: what a row records of the run that measured it
RUN_KEYS = ("created_at", "command", "load_avg_start")
AGENTS = ["yin-nn-controller", "sac-pendulum-yin-state", "sac-cartpole-balance-state"]


def run(make_loop, kw: dict) -> dict:
    loop = make_loop()
    t = time.perf_counter()
    est = estimate_roa(loop, **kw)
    wall = time.perf_counter() - t
    close = getattr(loop, "close", None)
    if callable(close):
        close()
    prof = est.profile
    return {"wall_s": wall, "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi, "rollouts": est.n_rollouts,
            "passes": prof.get("passes"), "gradient_passes": prof.get("gradient_passes"),
            "simulate_s": prof.get("simulate_s"), "policy_s": prof.get("policy_s"), "env_s": prof.get("env_s"),
            "radii_per_pass": prof.get("radii_per_pass"), "budget": prof.get("budget"),
            "batch_sizes": {str(k): v for k, v in prof.get("batch_sizes", {}).items()},
            "signals": [list(s) for s in est.signals], "flags": list(est.flags), "rtol": est.rtol,
            "check_n": est.check_n}


def pair(name: str, grad: str, make_loop, kw: dict, repeats: int, truth: float | None = None) -> dict:
    runs = {"before": [], "default": []}
    for _ in range(repeats):
        for side in ("before", "default"):
            extra = BEFORE if side == "before" else NEW
            runs[side].append(run(make_loop, {**kw, **extra}))
            print(f"  {name:<34} {grad:<10} {side:<8} {runs[side][-1]['wall_s']:8.2f} s  radius "
                  f"{runs[side][-1]['radius']:.5f}  rollouts {runs[side][-1]['rollouts']}", flush=True)
    med = {s: statistics.median(r["wall_s"] for r in v) for s, v in runs.items()}
    rb, rd = runs["before"][0]["radius"], runs["default"][0]["radius"]
    rtol = runs["default"][0]["rtol"]
    return {"case": name, "grad": grad, "repeats": repeats, "before": runs["before"], "default": runs["default"],
            "before_wall_s": med["before"], "default_wall_s": med["default"], "speedup": med["before"] / med["default"],
            "radius_before": rb, "radius_default": rd, "truth": truth,
            "same_radius": abs(rb - rd) <= 2 * rtol * max(rb, rd)}


def cubic_part(args, rows: list) -> None:
    from roa_gym.systems import CubicSystem

    torch.set_num_threads(2)
    s = CubicSystem.random(1000, seed=0)
    for grad in ("autodiff", "fd-forward"):
        rows.append(pair("cubic n=1000 (float32, 2 threads)", grad, lambda: s.closed_loop(dtype=torch.float32),
                         {**LARGE, "grad": grad}, args.repeats if grad == "autodiff" else 1, s.r_star))
        write(args, rows)
    torch.set_num_threads(1)


def agents_part(args, rows: list) -> None:
    from roa_gym.evaluate import plan_evaluation

    torch.set_num_threads(1)
    for name in args.agents:
        folder = ROOT / "agents" / name
        card = (folder / "agent.toml").read_text()
        task = next(ln.split("=", 1)[1].strip().strip('"') for ln in card.splitlines() if ln.startswith("task"))
        plan = plan_evaluation(str(folder), task, **AGENT_BUDGET)
        kw = {"config": plan.job_config(plan.settings["norms"][0])}
        rows.append(pair(f"{name} ({task})", plan.grad, plan.loop, kw, args.repeats if plan.grad == "autodiff" else 1))
        write(args, rows)


def big_part(args, rows: list) -> None:
    from roa_gym.systems import CubicSystem

    torch.set_num_threads(args.big_threads)
    t = time.perf_counter()
    s = CubicSystem.random(args.big, seed=0)
    make_s = time.perf_counter() - t
    r_star = s.r_star
    th = f"{args.big_threads} thread" + ("s" if args.big_threads > 1 else "")
    row = pair(f"cubic n={args.big} (float32, {th})", "autodiff", lambda: s.closed_loop(dtype=torch.float32),
               {**LARGE, "grad": "autodiff"}, 1, r_star)
    row.update(big=True, make_M_s=make_s, ratio_to_truth=row["radius_default"] / r_star,
               ratio_before=row["radius_before"] / r_star)
    rows.append(row)
    print(f"  n={args.big}: {row['default_wall_s']:.1f} s, r_hat / r* = {row['ratio_to_truth']:.4f}", flush=True)
    write(args, rows)


def to_markdown(rows: list, meta: dict) -> str:
    lines = ["# Wall time of an estimate: the search as it was against today's default (roa_gym)", "",
             f"Each row side by side in one run, alternating, {meta['repeats']} repeats (medians; fd estimates "
             "once). **as it was** = `budget=\"full\", ksection=1, accelerate=False` (every level at the configured "
             "restarts and probes, the full sampling check, one radius per level, plain boundary steps); **default** = "
             "`budget=\"adaptive\", accelerate=True` (estimate_roa's defaults; one radius per level, `ksection=1`). "
             f"{meta['machine']}, {meta['cpus']} cores; " + (
                 f"load average {meta.get('load_avg_start')} at the start, {meta.get('load_avg_end')} at the end. "
                 f"Regenerate: `{meta['command']}`." if not meta.get("merged") else
                 "rows merged from the runs listed below the table. Regenerate all in one run: "
                 "`python evaluations/benchmarks/search_speed.py`."), "",
             "| estimate | grad | as it was (s) | default (s) | speed-up | radius as it was | radius default | same "
             "within rtol | rollouts as it was | rollouts default | passes as it was | passes default | radii per pass "
             "| signals |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "before" not in r:
            continue
        b, d = r["before"][0], r["default"][0]
        k = ", ".join(f"{kk}: {vv}" for kk, vv in (d["radii_per_pass"] or {}).items())
        sig = ", ".join(s[0] for s in d["signals"]) or "-"
        lines.append(f"| {r['case']} | {r['grad']} | {r['before_wall_s']:.2f} | {r['default_wall_s']:.2f} "
                     f"| **{r['speedup']:.2f}x** | {r['radius_before']:.5f} | {r['radius_default']:.5f} "
                     f"| {'yes' if r['same_radius'] else '**no**'} | {b['rollouts']} | {d['rollouts']} "
                     f"| {b['passes']} | {d['passes']} | {k} | {sig} |")
    for r in rows:
        if not r.get("big"):
            continue
        b, d = r["before"][0], r["default"][0]
        lines += ["", f"**{r['case']}, autodiff:** the default search {d['wall_s']:.0f} s "
                  f"({d['wall_s'] / 60:.1f} min), "
                  f"r_hat / r* = {r['ratio_to_truth']:.4f}, {d['rollouts']} rollouts in {d['passes']} batched passes "
                  f"({d['gradient_passes']} with a backward pass), {d['simulate_s']:.0f} s of it in the closed loop; "
                  f"the search as it was {b['wall_s']:.0f} s ({b['wall_s'] / 60:.1f} min), r_hat / r* = "
                  f"{r['ratio_before']:.4f}, {b['rollouts']} rollouts (making M, not included: {r['make_M_s']:.0f} s). "
                  "Both sides take the cubic's quadratic form through BLAS's symmetric `?symv` for a few rows, and "
                  "its backward from the forward's own product: 4 passes over M per RK4 step "
                  "(`roa_gym.systems.cubic`)."]
    runs = {}
    for r in rows:
        if "before" in r and r.get("run"):
            runs.setdefault((r["run"]["created_at"], r["run"]["command"]), []).append(r["case"] + ", " + r["grad"])
    if len(runs) > 1:  # rows merged from runs made apart (--merge): say which run measured which
        lines += ["", "Rows measured in separate runs, each side by side within itself:"]
        lines += [f"- {when}, `{cmd}`: {'; '.join(cases)}" for (when, cmd), cases in sorted(runs.items())]
    lines.append("")
    return "\n".join(lines)


def write(args, rows: list, final: bool = False) -> str:
    meta = {**args.meta, "load_avg_end": round(os.getloadavg()[0], 2), "finished": final}
    return write_results(args.out, {"meta": meta, "rows": rows}, to_markdown(rows, meta))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", nargs="*", default=["cubic", "agents", "big"], choices=["cubic", "agents", "big"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--agents", nargs="+", default=AGENTS)
    ap.add_argument("--big", type=int, default=10000)
    ap.add_argument("--big-threads", type=int, default=2, help="torch threads for --big")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="start from the rows of earlier runs' JSON files (parts run apart)")
    args = ap.parse_args(argv)
    raw = list(argv if argv is not None else sys.argv[1:])
    args.meta = machine_meta(repeats=args.repeats, command=" ".join(["python evaluations/benchmarks/search_speed.py",
                                                                       *raw]))
    rows: list = []
    args.meta["merged"] = bool(args.merge)
    if args.merge:
        import json

        for f in args.merge:
            d = json.loads(Path(f).read_text())
            # each row keeps the run that measured it (rows merged from a file written before rows carried it
            # take that file's run)
            rows += [{**r, "run": r.get("run") or {k: d["meta"].get(k) for k in RUN_KEYS}} for r in d["rows"]]
    for part in args.parts:
        n0 = len(rows)
        {"cubic": cubic_part, "agents": agents_part, "big": big_part}[part](args, rows)
        for r in rows[n0:]:
            r["run"] = {k: args.meta.get(k) for k in RUN_KEYS}
    print(write(args, rows, final=True))


if __name__ == "__main__":
    main()
