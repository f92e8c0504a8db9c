"""Where a finite-difference estimate's time goes, against the floor measured side by side in the same run.

For each task family (classic control: Pendulum-v1, CartPole-v1; gymnasium MuJoCo: InvertedPendulum-v5; dm_control:
cartpole-balance-state) one shipped agent's estimate by fd-forward runs through :class:`roa_gym.rollout.GymClosedLoop`,
and every rollout batch it makes is recorded (rows, env steps). Right after it, in the same process, the floor of each
batch size it used is measured (medians of ``--repeats``):

- the raw simulator step of the same batch, row by row: the base gymnasium env's ``step`` (classic control),
  ``mujoco.mj_step(model, data, frame_skip)`` (gymnasium MuJoCo), dm_control's ``physics.step(n_sub_steps)``;
- the policy's bare torch forward on the same rows (a float32 tensor made beforehand, under
  ``torch.inference_mode``: SAC ``tanh(mu(latent_pi(x)))``, PPO/A2C ``action_net(forward_actor(x))`` (argmax for
  Discrete), DQN ``argmax q_net(x)``).

The floor of an estimate is the sum over its batches of env steps x (simulator + forward per row) at that batch
size; the ratio is the estimate's wall time over that floor. ``before`` runs the same estimate with every copy
stepped through its env (``batched=False``) and SB3's ``predict`` per call (the code before issue 33); ``now`` is
today's default (the batched MuJoCo stepper of :mod:`roa_gym.batched_mujoco`, the direct forward of
:class:`roa_gym.policies.sb3.SB3Policy`). Both give the same radius bit for bit (checked here).

Also measured, side by side: the policy's ``act`` (today's and SB3's ``predict``) against the bare forward on 64-row
blocks (the rollout's ``act_batch``) and on 5 rows; and for the MuJoCo families ``mujoco.rollout`` (one control step
per call, the open-loop form a closed loop allows) against the Python loop over the pool's ``MjData``.

Rendering (pixels) is not in this benchmark: see ``render_cost.md`` and ``pixel_agent_wall.md``.

Run from the repository root (one core)::

    OMP_NUM_THREADS=1 python evaluations/benchmarks/step_floor.py [--cases pendulum-v1 ...] [--no-before]

Writes ``evaluations/results/step_floor.{json,md}``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym.rollout import GymClosedLoop  # noqa: E402
from roa_gym.search import estimate_roa  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "evaluations" / "results" / "step_floor"
#: the agents table's budget (as search_speed.py)
AGENT_BUDGET = {"restarts": 2, "steps": 5, "rtol": 0.05, "n_check": 64, "patience": 2}
#: name -> (agent folder, task, settings): Pendulum-v1 as the issue's `roa-gym evaluate ... --horizon 100 --delta 0.05
#: --norm 2`, the others at the agents table's budget
CASES = {
    "pendulum-v1": ("agents/rl-zoo/sac/Pendulum-v1_1", "pendulum-v1", {"horizon": 100, "delta": 0.05, "norms": ["2"]}),
    "cartpole-v1": ("agents/rl-zoo/ppo/CartPole-v1_1", "cartpole-v1", AGENT_BUDGET),
    "invertedpendulum-v5": ("agents/sac-invertedpendulum-v5", "invertedpendulum-v5", AGENT_BUDGET),
    "cartpole-balance-state": ("agents/sac-cartpole-balance-state", "cartpole-balance-state", AGENT_BUDGET),
}
FAMILY = {"pendulum-v1": "classic control", "cartpole-v1": "classic control", "invertedpendulum-v5": "gymnasium MuJoCo",
          "cartpole-balance-state": "dm_control"}


def median_time(fn, repeats: int, inner: int = 1) -> float:
    """Median over ``repeats`` of the seconds per call of ``fn`` (``inner`` calls per repeat)."""
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t) / inner)
    return statistics.median(ts)


def bare_forward(policy):
    """The bare torch forward of the policy's network: ``f(x_float32_tensor)``."""
    sb3 = policy.model.policy
    algo = policy.algo
    from gymnasium import spaces

    discrete = isinstance(sb3.action_space, spaces.Discrete)
    if algo == "SAC":
        a = sb3.actor
        return lambda x: torch.tanh(a.mu(a.latent_pi(x)))
    if algo == "DQN":
        q = sb3.q_net.q_net
        return lambda x: q(x).argmax(dim=1)
    if algo in ("PPO", "A2C"):
        ext, head = sb3.mlp_extractor, sb3.action_net
        if discrete:
            return lambda x: head(ext.forward_actor(x)).argmax(dim=1)
        return lambda x: head(ext.forward_actor(x))
    raise ValueError(f"no bare forward for {algo}")


def act_vs_bare(policy, obs_dim: int, repeats: int) -> dict:
    """act (now), SB3 predict (before) and the bare forward on 64 and 5 rows, seconds per call (medians)."""
    bare = bare_forward(policy)
    out = {}
    rng = np.random.default_rng(0)
    for rows in (64, 5):
        obs = rng.standard_normal((rows, obs_dim)) * 0.1
        x = torch.as_tensor(policy._preprocess(obs)).float()

        def run_bare(x=x):
            with torch.inference_mode():
                bare(x)

        def run_predict(obs=obs):
            policy.model.predict(policy._preprocess(obs), deterministic=True)

        def run_act(obs=obs):
            policy.act(obs)

        for _ in range(20):
            run_bare(), run_act(), run_predict()
        # interleaved, so that the machine's load falls on all three alike
        b, a, p = [], [], []
        for _ in range(repeats):
            b.append(median_time(run_bare, 1, 50))
            a.append(median_time(run_act, 1, 50))
            p.append(median_time(run_predict, 1, 50))
        out[rows] = {"bare_s": statistics.median(b), "act_s": statistics.median(a), "predict_s": statistics.median(p)}
        out[rows]["act_ratio"] = out[rows]["act_s"] / out[rows]["bare_s"]
        out[rows]["predict_ratio"] = out[rows]["predict_s"] / out[rows]["bare_s"]
    return out


class Recorder:
    """Wraps a loop's rollout to record each batch: (rows, env steps it took)."""

    def __init__(self, loop):
        self.loop, self.calls = loop, []
        self._rollout = loop.rollout

        def rollout(x0, horizon, **kw):
            s = loop.env_steps
            out = self._rollout(x0, horizon, **kw)
            self.calls.append((int(np.shape(x0)[0]), int(loop.env_steps - s)))
            return out

        loop.rollout = rollout


def raw_stepper(task, b: int, policy, pool: list):
    """``step()`` of the raw simulator for b rows near the equilibrium (the first b copies of ``pool``, reset), and
    what it is (for the table)."""
    envs = pool[:b]
    rng = np.random.default_rng(0)
    obs = []
    for i, env in enumerate(envs):
        o, _ = env.reset(seed=i, options={"state": task.spec.xe + 0.01 * rng.standard_normal(task.spec.n)})
        obs.append(o)
    acts = np.asarray(policy.act(np.stack(obs)))
    base = [env.unwrapped for env in envs]
    import mujoco

    if hasattr(base[0], "frame_skip") and hasattr(base[0], "data"):
        m, ds, fs = base[0].model, [e.data for e in base], int(base[0].frame_skip)
        for d, a in zip(ds, acts):
            d.ctrl[:] = a

        def step():
            for d in ds:
                mujoco.mj_step(m, d, fs)

        def step_rollout():
            _rollout_step(m, ds, fs)

        return step, step_rollout, "mujoco.mj_step"
    if type(base[0]).__name__ == "DmControlCompatibilityV0":
        phys = [e._env.physics for e in base]
        nsub = int(base[0]._env._n_sub_steps)
        for p, a in zip(phys, acts):
            p.set_control(a)

        def step():
            for p in phys:
                p.step(nsub)

        m, ds = phys[0].model.ptr, [p.data.ptr for p in phys]

        def step_rollout():
            _rollout_step(m, ds, nsub)

        return step, step_rollout, "dm_control physics.step"

    def step():
        for e, a in zip(base, acts):
            e.step(a)

    return step, None, "gymnasium base env step"


_ROLL: dict = {}


def _rollout_step(model, datas, nstep):
    """One control step of every row by ``mujoco.rollout`` (the state in, nstep physics steps, the state out)."""
    import mujoco
    from mujoco import rollout

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    key = (id(model), len(datas))
    if key not in _ROLL:
        size = mujoco.mj_stateSize(model, spec)
        st = np.empty((len(datas), size))
        for i, d in enumerate(datas):
            mujoco.mj_getState(model, d, st[i], spec)
        ctrl = np.stack([np.array(d.ctrl) for d in datas])[:, None, :].repeat(nstep, axis=1)
        _ROLL[key] = [st, ctrl]
    st, ctrl = _ROLL[key]
    state, _ = rollout.rollout(model, datas[0], st, ctrl)
    _ROLL[key][0] = state[:, -1]


def floor_of(task, policy, sizes, repeats: int) -> dict:
    """Per batch size: raw simulator seconds per step of the whole batch, bare forward seconds on the batch, and
    ``mujoco.rollout``'s seconds where it applies (medians)."""
    bare = bare_forward(policy)
    obs_dim = int(np.prod(policy.observation_space.shape))
    out = {}
    pool = [task.make_env() for _ in range(max(sizes))]
    for b in sorted(sizes):
        _ROLL.clear()
        step, step_rollout, what = raw_stepper(task, b, policy, pool)
        x = torch.as_tensor(policy._preprocess(np.zeros((b, obs_dim)))).float()

        def fwd(x=x):
            with torch.inference_mode():
                bare(x)

        for _ in range(3):
            step(), fwd()
        inner = max(1, 200 // b)
        row = {"sim_s": median_time(step, repeats, inner), "forward_s": median_time(fwd, repeats, inner), "sim": what}
        if step_rollout is not None:
            for _ in range(3):
                step_rollout()
            row["rollout_s"] = median_time(step_rollout, repeats, inner)
        out[b] = row
    for env in pool:
        env.close()
    return out


def estimate_side(plan, side: str) -> dict:
    """One estimate: ``before`` (env-stepped copies, SB3's predict), ``now`` (the default) or ``full`` (the default
    code with the search as it was before the adaptive budget and acceleration were the defaults: ``budget="full",
    accelerate=False``)."""
    from dataclasses import replace

    policy = plan.policy
    policy._forward = False if side == "before" else None  # SB3's predict per call, or the direct forward
    loop = GymClosedLoop(plan.task, policy, n_envs=plan.n_envs, batched=side != "before")
    rec = Recorder(loop)
    t = time.perf_counter()
    cfg = plan.job_config(plan.norms[0])
    if side == "full":
        cfg = replace(cfg, budget="full", accelerate=False)
    est = estimate_roa(loop, config=cfg)
    wall = time.perf_counter() - t
    timing = loop.timing()
    steps = loop.env_steps
    loop.close()
    policy._forward = None
    return {"wall_s": wall, "radius": est.radius, "r_lo": est.r_lo, "r_hi": est.r_hi, "rollouts": est.n_rollouts,
            "env_steps": steps, "policy_s": timing["policy_s"], "env_s": timing["env_s"], "calls": rec.calls}


def run_case(name: str, args) -> dict:
    from roa_gym.evaluate import plan_evaluation

    agent, task, settings = CASES[name]
    plan = plan_evaluation(str(ROOT / agent), task, grad="fd-forward", **settings)
    row = {"case": name, "family": FAMILY[name], "agent": agent, "task": task, "algo": plan.policy.algo,
           "settings": {k: v for k, v in settings.items()}}
    sides = ["now"] + (["before"] if args.before else []) + (["full"] if name in args.full else [])
    for side in sides:
        row[side] = estimate_side(plan, side)
        print(f"  {name} {side}: {row[side]['wall_s']:.1f} s, radius {row[side]['radius']:.6g}", flush=True)
    sizes = {b for side in sides for b, _ in row[side]["calls"]}
    fl = floor_of(plan.task, plan.policy, sizes, args.repeats)
    row["floor_by_batch"] = {str(b): v for b, v in fl.items()}
    for side in sides:
        s = row[side]
        floor = sum(steps * (fl[b]["sim_s"] + fl[b]["forward_s"]) / b for b, steps in s["calls"])
        sim = sum(steps * fl[b]["sim_s"] / b for b, steps in s["calls"])
        s["floor_s"], s["floor_sim_s"] = floor, sim
        s["ratio"] = s["wall_s"] / floor
        s["us_per_step"] = 1e6 * s["wall_s"] / s["env_steps"]
        s["floor_us_per_step"] = 1e6 * floor / s["env_steps"]
        del s["calls"]
    row["same_radius"] = all(row[s]["radius"] == row["now"]["radius"] and row[s]["r_hi"] == row["now"]["r_hi"]
                             for s in sides if s != "full")
    if "full" in row:
        rt = plan.job_config(plan.norms[0]).rtol
        row["full_within_rtol"] = abs(row["full"]["radius"] - row["now"]["radius"]) <= rt * row["now"]["radius"]
    if any("rollout_s" in v for v in fl.values()):
        bs = [b for b in fl if "rollout_s" in fl[b]]
        row["rollout_vs_loop"] = statistics.median(fl[b]["rollout_s"] / fl[b]["sim_s"] for b in bs)
    obs_dim = int(np.prod(plan.policy.observation_space.shape))
    row["act"] = {str(k): v for k, v in act_vs_bare(plan.policy, obs_dim, args.repeats).items()}
    return row


def _same(r: dict, side: str) -> str:
    if side == "full":
        return "within rtol" if r.get("full_within_rtol") else "NO (beyond rtol)"
    return "yes" if r["same_radius"] else "NO"


def markdown(rows: list, meta: dict) -> str:
    lines = ["# Where an fd estimate's time goes, against the floor (issue 33)", "",
             "Each estimate by fd-forward through real env copies, once per side, and right after it in the same "
             "process the floor of every batch size it used: the raw simulator step of the batch (the base env's "
             "`step`, `mujoco.mj_step`, dm_control's `physics.step`) plus the policy's bare torch forward on the same "
             f"rows (medians of {meta['repeats']}). **ratio** = wall / floor. **before** = every copy stepped through "
             "its env and SB3's `predict` per call; **now** = the batched steppers (MuJoCo, dm_control, classic "
             "control) and the direct forward, with the default search (the adaptive budget, acceleration); "
             "**full** = now with the search as it was before those were the defaults (`budget=\"full\", "
             "accelerate=False`; same radius = within the estimate's rtol of now's). "
             f"{meta['created_at']}, {meta['machine']}, {meta['cpus']} CPUs, load average "
             f"{meta['load_avg_start']} at the start. Regenerate: `{meta['command']}`.", "",
             "| task (family) | agent | side | wall (s) | rollouts | env steps | us / env step | floor us / step "
             "| **ratio** | policy | env | other | radius | same radius |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        for side in ("before", "now", "full"):
            if side not in r:
                continue
            s = r[side]
            other = s["wall_s"] - s["policy_s"] - s["env_s"]
            lines.append(f"| {r['task']} ({r['family']}) | {Path(r['agent']).name} ({r['algo']}) | {side} | "
                         f"{s['wall_s']:.1f} | {s['rollouts']} | {s['env_steps']} | {s['us_per_step']:.0f} | "
                         f"{s['floor_us_per_step']:.0f} | **{s['ratio']:.2f}x** | {s['policy_s']:.1f} s | "
                         f"{s['env_s']:.1f} s | {other:.1f} s | {s['radius']:.6g} | "
                         f"{_same(r, side)} |")
    lines += ["", "The policy's `act` against the bare torch forward of the same network on the same batch "
              "(seconds per call, medians; interleaved):", "",
              "| agent | rows | bare forward (us) | act now (us) | **act / bare** | SB3 predict (us) "
              "| predict / bare |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        for rows_, v in r["act"].items():
            lines.append(f"| {Path(r['agent']).name} | {rows_} | {1e6 * v['bare_s']:.0f} | {1e6 * v['act_s']:.0f} | "
                         f"**{v['act_ratio']:.2f}x** | {1e6 * v['predict_s']:.0f} | {v['predict_ratio']:.2f}x |")
    mj = [r for r in rows if "rollout_vs_loop" in r]
    if mj:
        lines += ["", "`mujoco.rollout` (one control step of the batch per call, the full physics state in and out) "
                  "against the floor's raw step loop over the same `MjData` (`mujoco.mj_step` for gymnasium MuJoCo; "
                  "dm_control's `physics.step`, with its Python-level warning check, for dm_control), median over the "
                  "batch sizes: " + "; ".join(f"{r['task']} {r['rollout_vs_loop']:.2f}x the loop's time" for r in mj)
                  + ". The batched stepper loops over the pool with the raw `mujoco` calls the env makes "
                  "(`mj_step`; dm_control's `mj_step2` + `mj_step1`) and checks each row's warnings after its step: "
                  "`mujoco.rollout` is slower than that loop for gymnasium MuJoCo, and for dm_control it takes whole "
                  "`mj_step`s, not dm_control's legacy order (not checked for bit-identity here, so not used)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-before", dest="before", action="store_false", help="only today's code path")
    ap.add_argument("--full", nargs="*", default=["pendulum-v1", "cartpole-balance-state"], choices=list(CASES),
                    help="cases that also run budget='full', accelerate=False (none: --full alone)")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--markdown-only", action="store_true", help="rewrite OUT.md from OUT.json, run nothing")
    args = ap.parse_args(argv)
    if args.markdown_only:
        import json

        payload = json.loads(Path(args.out).with_suffix(".json").read_text())
        write_results(args.out, payload, markdown(payload["rows"], payload["meta"]))
        return 0
    torch.set_num_threads(1)
    meta = machine_meta(repeats=args.repeats, command=" ".join(["python evaluations/benchmarks/step_floor.py",
                                                                *sys.argv[1:]]).strip())
    rows = []
    for name in args.cases:
        rows.append(run_case(name, args))
        write_results(args.out, {"meta": meta, "rows": rows}, markdown(rows, meta))
    print(markdown(rows, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
