"""cartpole-balance (Fig. 4) and cartpole-double: the shipped cartpole agents on the paper's protocol (C = I and the
task's C, T = 200 physics steps, delta = 0.1, l2, fd-forward), slices of the single pole's."""

from __future__ import annotations

import itertools
import json
import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from roa_gym.criteria import default_settle_steps
from roa_gym.plots import plot_roa_slice, roa_slice_grid, slice_extent
from roa_gym.reproduce.common import (
    _agent_path,
    _budget_text,
    _close,
    _est_record,
    _estimate,
    _flags_of,
    _load,
    _odd,
    _quick_note,
)
from roa_gym.reproduce.paper import CARTPOLE_DELTA, CARTPOLE_T_PHYSICS, PAPER, cartpole_horizon
from roa_gym.reproduce.store import _append_partial, _read_partial
from roa_gym.search import ROAEstimate, brackets_conflict, refuted_by
from roa_gym.specs import norm
from roa_gym.tasks import load_task

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


def _xe_losses(loop: Any, task: Any, T: int) -> tuple[float, float]:
    """The rollout from x_e itself: its loss at T, and the largest loss over its last ``default_settle_steps(T)``
    steps (a controller that jitters about x_e can be near it at T alone)."""
    xe = np.asarray(task.spec.xe, dtype=float)[None]
    ro = loop.rollout(xe, T, tail_from=T - default_settle_steps(T) + 1)
    return float(task.spec.loss(ro.final)[0]), float(ro.tail[0])


def _one_estimate(ctx: Context, run: dict[str, Any], case: tuple[str, str, str], loaded: tuple[Any, ...],
                  metric: tuple[str, np.ndarray], xe_losses: tuple[float, float] | None, seed: int | None = None,
                  warm: list[Any] | None = None, tag: str | None = None) -> tuple[Any, tuple]:
    """One (controller, C) estimate, kept from an interrupted run (``partial/``, its own wall time and rollouts
    kept) or made and kept; with the losses of the rollout from x_e (:func:`_xe_losses`, made once per
    controller). ``seed``: the estimate's (default the run's); ``warm``: its warm starts (default this controller's
    estimates so far and the other controllers' in the same C); ``tag``: what sets a rerun's key apart."""
    (label, folder, task_name), (task, plan, loop, grad, kind, T), (cname, C) = case, loaded, metric
    seed = ctx.seed if seed is None else seed
    key = json.dumps([folder, plan.info.sha256, task_name, cname, T, seed, run["budget"][kind]]
                     + ([tag] if tag else []), sort_keys=True)
    done = run["done"].get(key)
    if done is not None and "tail_at_xe" in done:
        xe_losses = float(done["loss_at_xe"]), float(done["tail_at_xe"])
    elif xe_losses is None:  # not made yet, or kept by a run from before the window's maximum was recorded
        xe_losses = _xe_losses(loop, task, T)
        run["rollouts"] += 1
    at = f"{label}, C = {cname}" + (f", seed {seed}" if seed != ctx.seed else "")
    if done is not None:
        est = ROAEstimate.from_dict(done["estimate"])
        run["resumed"] += 1
        ctx.log(f"  {at}: resumed from {run['partial']}: {est.summary()}")
        return est, xe_losses
    if warm is None:
        warm = _warm_starts(run, label, cname)
    est = _estimate(loop, C=C, horizon=T, delta=CARTPOLE_DELTA, grad=grad, seed=seed, budget=run["budget"][kind],
                    warm_start=warm or None)
    ctx.log(f"  {at}: {est.summary()}")
    _append_partial(run["partial"], {"key": key, "estimate": est.to_dict(), "loss_at_xe": xe_losses[0],
                                     "tail_at_xe": xe_losses[1]})
    return est, xe_losses


def _warm_starts(run: dict[str, Any], label: str, cname: str) -> list[Any]:
    """What a controller's estimate in C ``cname`` is warm-started by: its own estimates so far (its C = I one) and
    the other controllers' in the same C."""
    return [e for (lab, cn), e in run["ests"].items() if lab == label or cn == cname]


def _estimates(ctx: Context, run: dict[str, Any], case: tuple[str, str, str]) -> None:
    """A controller's estimates in C = I and in the task's C (rows, and its loop kept for the slices)."""
    label, folder, task_name = case
    agent = _agent_path(folder)
    if agent is None:
        run["missing"].append(f"{label}: no agent bundle agents/{folder}")
        return
    task_file = load_task(task_name)
    kind, T = ("pixels" if task_file.obs == "pixels" else "state"), cartpole_horizon(task_file)
    task, plan, loop, grad = _load(agent, task_name, horizon=T, delta=CARTPOLE_DELTA, grad="fd-forward",
                                   n_envs=ctx.n_envs, workers=ctx.workers if kind == "pixels" else 1)
    run["loops"].append((label, task, plan, loop))
    loaded, xe_losses, warm_i = (task, plan, loop, grad, kind, T), None, None
    for cname, C in (("I", np.eye(task.spec.n)), ("task", task.spec.default_C())):
        if cname == "I":  # what the C = I estimate is warm-started by, for its other seeds' draws below
            warm_i = _warm_starts(run, label, cname)
        est, xe_losses = _one_estimate(ctx, run, case, loaded, (cname, C), xe_losses)
        run["ests"][(label, cname)] = est
        run["rollouts"] += est.n_rollouts
        run["rows"].append({"controller": label, "agent": folder, "task": task.name, "obs": kind,
                            "action_repeat": int(task.action_repeat), **_est_record(est), "metric": cname, "T": T,
                            "loss_at_xe": xe_losses[0], "tail_at_xe": xe_losses[1],
                            "settle_steps": default_settle_steps(T), "budget": dict(run["budget"][kind])})
    n_seeds, seeds = int(run["budget"].get("verdict_seeds", 1)), []
    if n_seeds > 1:  # the verdict's other draws: the C = I estimate under the next seeds, warm-started as the first
        row = next(r for r in run["rows"] if r["controller"] == label and r["metric"] == "I")
        row["seeds"] = [{"seed": ctx.seed, **_est_record(run["ests"][(label, "I")])}]
        for seed in range(ctx.seed + 1, ctx.seed + n_seeds):
            est, _ = _one_estimate(ctx, run, case, loaded, ("I", np.eye(task.spec.n)), xe_losses, seed=seed,
                                   warm=warm_i)
            run["rollouts"] += est.n_rollouts
            run["seed_ests"].append(est)
            seeds.append((f"I (seed {seed})", est))
            row["seeds"].append({"seed": seed, **_est_record(est)})
    _reconcile(ctx, run, case, loaded, xe_losses, seeds)


def _reconcile(ctx: Context, run: dict[str, Any], case: tuple[str, str, str], loaded: tuple[Any, ...],
               xe_losses: tuple[float, float], seeds: list[tuple[str, Any]]) -> None:
    """Rerun once each of a controller's estimates that one of its estimates in the other C refutes (that one's
    counterexample inside this one's cleared ball: :func:`roa_gym.search.refuted_by`; the verdict's other seeds in
    C = I count), warm-started from them, so the table never shows a radius another row's counterexample refutes; the
    row says so (``rerun``). Draws of the same C that disagree are ``seeds-disagree``, not a rerun."""
    label, task = case[0], loaded[0]
    mine = {cn: e for (lab, cn), e in run["ests"].items() if lab == label}
    for cname, est in list(mine.items()):
        others = [(cn, e) for cn, e in mine.items() if cn != cname] + [(n, e) for n, e in seeds if cname != "I"]
        refuters = refuted_by(est, [e for _, e in others], task.spec)
        if not refuters:
            continue
        C = np.asarray(est.C, dtype=float)
        why = "; ".join(f"the C = {cn} counterexample, of norm "
                        f"{norm(C @ task.spec.diff(np.asarray(e.counterexample)), est.p):.4g} here, inside its ball "
                        f"(r_lo {est.r_lo:.4g})" for cn, e in others if any(e is r for r in refuters))
        ctx.log(f"  {label}, C = {cname}: rerun, warm-started from {why}")
        new, _ = _one_estimate(ctx, run, case, loaded, (cname, C), xe_losses, warm=refuters, tag="reconciled")
        run["ests"][(label, cname)] = new
        run["rollouts"] += new.n_rollouts
        row = next(r for r in run["rows"] if r["controller"] == label and r["metric"] == cname)
        row.update(_est_record(new), rerun={"why": why, "first": _est_record(est),
                                            "n_rollouts": int(est.n_rollouts + new.n_rollouts)})
        if row.get("seeds"):  # the verdict's draw under the run's seed is this row's estimate
            row["seeds"][0] = {"seed": ctx.seed, **_est_record(new)}


def _slices(ctx: Context, run: dict[str, Any], fig_names: dict[str, str]) -> None:
    """The slice figure of each C = I estimate whose observation kind ``fig_names`` names a figure for."""
    b = run["budget"]
    r_all = [run["ests"][(lab, "I")].radius for lab, *_ in run["loops"]]
    for label, task, plan, loop in run["loops"]:
        kind = "pixels" if task.obs == "pixels" else "state"
        if kind not in fig_names:
            continue
        est = run["ests"][(label, "I")]
        res = _odd(int(ctx.pixel_grid or b["grid_pixels"]) if kind == "pixels" else int(b["grid_state"]))
        n = task.spec.n
        ext = slice_extent(task.spec, task.spec.slice_axes, 2.5 * max(r_all + [1e-3]), np.eye(n), 2)
        t0 = time.perf_counter()
        grid = roa_slice_grid(loop, horizon=est.horizon, delta=est.delta, extent=ext, resolution=res, C=np.eye(n),
                              p=2)
        run["grid_rollouts"] += grid.n_rollouts
        ctx.log(f"  {label}: grid {res}x{res} in {time.perf_counter() - t0:.0f} s")
        path = ctx.figure(fig_names[kind])
        note = _quick_note(ctx, grid)
        plot_roa_slice(loop, est, path, grid=grid, n_traj=int(b["n_traj"]), seed=ctx.seed,
                       title=f"{plan.info.name} on {task.name}\nC = I, T = {est.horizon} agent steps "
                             f"({CARTPOLE_T_PHYSICS} physics steps), delta = {CARTPOLE_DELTA:g}; cart at rest"
                             + (f"\n{note}" if note else ""), figsize=(7.6, 6.6))
        run["figures"].append(path)
        for row in run["rows"]:
            if row["controller"] == label and row["metric"] == "I":
                row["slice"] = {"resolution": res, "r_inscribed": grid.r_inscribed,
                                "fail_fraction": float(grid.failed.mean())}


def _cartpole(ctx: Context, name: str, cases: list[tuple[str, str, str]],
              fig_names: dict[str, str] | None = None) -> dict[str, Any]:
    """Cartpole experiments: each (label, agent folder, task) in C = I and in the task's C, T = 200 physics steps
    (divided by the task's action repeat), delta = 0.1, l2, fd-forward; the slice of each C = I estimate where
    ``fig_names`` names a figure for its observation kind ("state", "pixels")."""
    partial = ctx.partial(name)  # each finished estimate, so a killed run (hours for pixel agents) resumes
    run: dict[str, Any] = {"budget": ctx.budget(name), "rows": [], "missing": [], "rollouts": 0, "grid_rollouts": 0,
                           "figures": [], "ests": {}, "loops": [], "partial": partial, "resumed": 0, "seed_ests": [],
                           "done": {c.get("key"): c for c in _read_partial(partial)}}
    try:
        for case in cases:
            _estimates(ctx, run, case)
        if fig_names:
            _slices(ctx, run, fig_names)
    finally:
        for _, _, plan, loop in run["loops"]:
            _close(loop, keep=plan.torch_loop)
    ests, resumed, made = run["ests"], run["resumed"], len(run["ests"]) + len(run["seed_ests"])
    if resumed:
        ctx.log(f"  {name}: {resumed} of {made} estimates came from {partial} (an interrupted run)")
    flags = _flags_of(*ests.values(), *run["seed_ests"])
    if any(_seeds_disagree(r) for r in run["rows"]):
        flags.append("seeds-disagree")
    return {"rows": run["rows"], "missing": run["missing"], "rollouts": run["rollouts"],
            "grid_rollouts": run["grid_rollouts"], "figures": run["figures"], "flags": flags,
            "resumed": (resumed, made)}


def _seeds_disagree(row: dict[str, Any]) -> bool:
    """Whether a row's draws under several estimate seeds conflict: one seed's failing start (its r_hi) inside the
    ball another seed cleared (its r_lo)."""
    return any(brackets_conflict(a["r_lo"], a["r_hi"], b["r_lo"], b["r_hi"], 0.0)
               for a, b in itertools.combinations(row.get("seeds", []), 2))


def _seed_radii(row: dict[str, Any]) -> list[float]:
    """A C = I row's radius under each estimate seed it was drawn under (its own alone where only one)."""
    return [float(s["radius"]) for s in row.get("seeds", [])] or [float(row["radius"])]


def _cartpole_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| controller | task | C | T (agent steps) | L_T(x_e) | max L(x_e), last k | radius | [r_lo, r_hi] | "
           "counterexample x0* | check | rollouts | wall (s) | flags |", "|---" * 13 + "|"]
    for r in rows:
        cx = "-" if r["counterexample"] is None else "(" + ", ".join(f"{v:.3g}" for v in r["counterexample"]) + ")"
        out.append(f"| {r['controller']} | {r['task']} | {r['metric']} | {r['T']} | {r['loss_at_xe']:.3g} | "
                   f"{r['tail_at_xe']:.3g} (k = {r['settle_steps']}) | {r['radius']:.4g} | "
                   f"[{r['r_lo']:.4g}, {r['r_hi']:.4g}] | {cx} | {r['check']} | {r['n_rollouts']} | "
                   f"{r['wall_s']:.1f} | {', '.join(r['flags']) or '-'} |")
    return out


def _ours(res: dict[str, Any], paper_kinds: dict[str, float]) -> str:
    parts = []
    for kind, paper_r in paper_kinds.items():
        mine = {r["metric"]: r for r in res["rows"] if r["obs"] == kind}
        if not mine:
            parts.append(f"{kind}: not run (no agent; paper {paper_r})")
            continue
        settle, k = mine["I"]["tail_at_xe"], mine["I"]["settle_steps"]
        unsettled = (f" (L(x_e) up to {settle:.2g} over the last {k} steps, delta {CARTPOLE_DELTA:g}: not settled "
                     f"within T)" if _unsettled(mine["I"]) else "")
        parts.append(f"{kind}: r = {mine['I']['radius']:.3g} in C = I (paper {paper_r}), {mine['task']['radius']:.3g} "
                     f"in the task's C" + unsettled)
    ours = "; ".join(parts)
    verdict = _images_vs_states(res, paper_kinds)
    if verdict:
        ours += ". " + verdict
    if res["missing"]:
        ours += ". " + "; ".join(res["missing"])
    return ours


#: the loss from x_e above this share of delta at any of the last k steps: the agent has not settled within T, and
#: its radius says little. A tenth, the bar the settled agents' own tests hold them to (tests/test_settled_agents.py)
SETTLED_SHARE = 0.1


def _unsettled(row: dict[str, Any]) -> bool:
    """Whether a row's controller has not settled at x_e within T: the loss of its rollout from x_e above
    SETTLED_SHARE of delta at any of the last ``settle_steps`` steps (at T alone, a jittering controller can pass)."""
    return row["tail_at_xe"] > SETTLED_SHARE * CARTPOLE_DELTA


def _images_vs_states(res: dict[str, Any], paper_kinds: dict[str, float]) -> str:
    """The paper's claim that the image-based agent's ROA estimate is as large as the state agent's, or larger, read
    from this run's C = I rows: a verdict where both agents settle at x_e within T, else why there is none."""
    mine = {r["obs"]: r for r in res["rows"] if r["metric"] == "I"}
    if "state" not in mine or "pixels" not in mine or not {"state", "pixels"} <= set(paper_kinds):
        return ""
    unsettled = [k for k, r in mine.items() if _unsettled(r)]
    if unsettled:
        return (f"Images against states: no verdict, the {' and '.join(unsettled)} agent has not settled within T")
    pix, state = _seed_radii(mine["pixels"]), _seed_radii(mine["state"])
    ours = _ratio(min(pix), min(state))
    paper = paper_kinds["pixels"] / paper_kinds["state"]
    word = "as large as the state agent's or larger" if ours >= 1 else "smaller than the state agent's"
    agrees = "as the paper finds" if ours >= 1 else "unlike the paper's"
    text = (f"the pixel agent's radius is {ours:.2f}x the state agent's ({word}), {agrees} ({paper:.2f}x)")
    if len(pix) == 1 or len(pix) != len(state):
        return "Images against states: " + text
    seeds = ", ".join(str(s["seed"]) for s in mine["pixels"]["seeds"])
    by_seed = [_ratio(a, b) for a, b in zip(pix, state)]
    split = min(by_seed) < 1 <= max(by_seed)
    return (f"Images against states, each agent's smallest C = I radius over estimate seeds {seeds} (pixels "
            f"{', '.join(f'{r:.3g}' for r in pix)}; state {', '.join(f'{r:.3g}' for r in state)}): {text}; seed by "
            f"seed {', '.join(f'{r:.2f}x' for r in by_seed)}"
            + (": single draws disagree on the verdict" if split else ""))


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.inf


def _details(rows: list[dict[str, Any]]) -> list[str]:
    details = _cartpole_table(rows)
    details += ["", "C = I: the radius in the state's own units (m, rad, m/s, rad/s together), as the paper's C = I; "
                    "the task's C scales the admissible box to the unit cube (radius = fraction of each half-range). "
                    f"T = {CARTPOLE_T_PHYSICS} physics steps (0.01 s each) is {CARTPOLE_T_PHYSICS} agent steps for "
                    "state and fewer where the task holds each action for several physics steps. L_T(x_e): the loss "
                    f"of the rollout from x_e itself (x0 fails above delta = {CARTPOLE_DELTA:g}); max L(x_e), last k: "
                    "its largest loss over the last k = ceil(T / 10) steps (the settle criterion's window). Above "
                    f"{SETTLED_SHARE:g} delta the policy has not settled within T, and small perturbations fail."]
    for r in rows:
        if len(r.get("seeds", [])) > 1:
            details.append(f"- {r['controller']}, C = I, by estimate seed (the verdict's draws; each warm-started as "
                           "the first): " + "; ".join(
                               f"seed {s['seed']} r = {s['radius']:.4g} [{s['r_lo']:.4g}, {s['r_hi']:.4g}], "
                               f"{s['n_rollouts']} rollouts, {s['wall_s']:.0f} s" for s in r["seeds"])
                           + (" (seeds-disagree: one seed's failing start inside the ball another cleared)"
                              if _seeds_disagree(r) else ""))
    for r in rows:
        if "rerun" in r:
            f = r["rerun"]["first"]
            details.append(f"- {r['controller']}, C = {r['metric']}: rerun, warm-started from {r['rerun']['why']}; "
                           f"its first estimate r = {f['radius']:.4g} [{f['r_lo']:.4g}, {f['r_hi']:.4g}] "
                           f"({f['n_rollouts']} rollouts, {f['wall_s']:.0f} s) is refuted, the row is the rerun's")
    for r in rows:
        if "slice" in r:
            details.append(f"- slice of {r['controller']} (pole angle x angular velocity, cart at rest): grid "
                           f"{r['slice']['resolution']}^2, {r['slice']['fail_fraction']:.0%} fail, largest C = I disc "
                           f"on the slice r = {r['slice']['r_inscribed']:.3g}")
    return details


def _cartpole_row(ctx: Context, name: str, res: dict[str, Any], paper_kinds: dict[str, float]) -> dict[str, Any]:
    """The table row of a cartpole experiment from :func:`_cartpole`'s result (``paper_kinds``: the paper's radius
    per observation kind)."""
    rows = res["rows"]
    budgets = {r["obs"]: r["budget"] for r in rows}
    Ts = ", ".join(sorted({f"{r['obs']} T = {r['T']}" + (f" (action repeat {r['action_repeat']})"
                                                         if r["action_repeat"] > 1 else "") for r in rows}))
    flags = list(res["flags"])
    n_seeds = max((len(r.get("seeds", [])) for r in rows), default=1)
    if ctx.quick:
        flags.append("quick: invariant-set search off")
    flags += [m.split(":")[0] + ": no agent" for m in res["missing"]]
    return {"paper": PAPER[name], "ours": _ours(res, paper_kinds),
            "settings": f"l2; C = I and the task's C; {Ts}; delta = {CARTPOLE_DELTA}; fd-forward; "
                        + "; ".join(f"{k} {_budget_text(v)}" for k, v in budgets.items())
                        + (f"; C = I also under estimate seeds {ctx.seed + 1}..{ctx.seed + n_seeds - 1} (the verdict's "
                           "draws)" if n_seeds > 1 else "")
                        + (f"; {res['resumed'][0]} of {res['resumed'][1]} estimates resumed from an interrupted run "
                           "(wall: this run's part; each estimate keeps its own)" if res["resumed"][0] else ""),
            "rollouts": res["rollouts"], "grid_rollouts": res["grid_rollouts"], "flags": flags,
            "figures": res["figures"], "details": _details(rows), "data": {"rows": rows, "missing": res["missing"]}}


def exp_cartpole_balance(ctx: Context) -> dict[str, Any]:
    """Fig. 4: the shipped state and pixel cartpole agents on the paper's protocol, slices of both.

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    res = _cartpole(ctx, "cartpole-balance",
                    [("state SAC", "sac-cartpole-balance-state", "cartpole-balance-state"),
                     ("pixel student", "distill-cartpole-balance-pixels", "cartpole-balance-pixels")],
                    fig_names={"state": "fig4-left-cartpole-state.png", "pixels": "fig4-right-cartpole-pixels.png"})
    return _cartpole_row(ctx, "cartpole-balance", res, {"state": 0.181, "pixels": 0.283})


def exp_cartpole_double(ctx: Context) -> dict[str, Any]:
    """The cartpole with two poles: the shipped state agent and the pixel reader agent (on the finer frames).

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    res = _cartpole(ctx, "cartpole-double",
                    [("state SAC", "sac-cartpole-double-state-settled", "cartpole-double-state"),
                     ("pixel agent", "reader-cartpole-double-pixels", "cartpole-double-pixels-fine")])
    return _cartpole_row(ctx, "cartpole-double", res, {"state": 0.034, "pixels": 0.077})
