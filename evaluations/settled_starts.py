"""Does a cartpole agent settle on the paper's protocol? L_T(x_e) and the losses from C = I starts around x_e.

The protocol of ``roa-gym reproduce``'s cartpole rows (``roa_gym/reproduce/paper.py``): T = 200 physics steps (in
agent steps: over the task's action repeat), delta = 0.1, the l2 loss ||x_T - x_e||^2, C = I. It prints L_T(x_e)
(the rollout from x_e itself: "settled within T" where it is at most 0.1 delta), then for each radius the worst and
median loss of ``--starts`` starts drawn uniformly on the C = I sphere of that radius, and how many fail (loss above
delta). The agents' cards quote it.

    python evaluations/settled_starts.py                                   # the one-pole pixel student
    python evaluations/settled_starts.py --agent agents/sac-cartpole-balance-state --task cartpole-balance-state
    python evaluations/settled_starts.py --render '{"shadowsize": 256}'    # another render setting of the task
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (without it dm_control tries glfw and fails)

REPO = pathlib.Path(__file__).resolve().parents[1]


def settled_starts(agent: str, task_name: str, radii: list[float], starts: int, seed: int = 0,
                   render: dict | None = None) -> dict:
    from roa_gym.policies import load_policy
    from roa_gym.reproduce.paper import CARTPOLE_DELTA, cartpole_horizon
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task(task_name, **({"render": render} if render else {}))
    T, delta, n = cartpole_horizon(task), CARTPOLE_DELTA, task.spec.n
    rng = np.random.default_rng(seed)
    rows = []
    with GymClosedLoop(task, load_policy(agent), n_envs=starts, act_batch=starts) as loop:
        le = float(loop.simulate(task.spec.xe[None], T, delta=delta).loss[0])
        for r in radii:
            z = rng.normal(size=(starts, n))
            loss = loop.simulate(task.spec.xe + r * z / np.linalg.norm(z, axis=1, keepdims=True), T, delta=delta).loss
            rows.append({"radius": r, "worst": float(loss.max()), "median": float(np.median(loss)),
                         "fails": int((loss > delta).sum())})
    return {"T": T, "delta": delta, "L_T_xe": le, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default=str(REPO / "agents" / "distill-cartpole-balance-pixels"))
    ap.add_argument("--task", default="cartpole-balance-pixels")
    ap.add_argument("--radii", default="0.01,0.03,0.07,0.15,0.25", help="C = I radii, comma-separated")
    ap.add_argument("--starts", type=int, default=16, help="starts per radius")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render", type=json.loads, default=None, help="a JSON render override of the task")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = settled_starts(args.agent, args.task, [float(r) for r in args.radii.split(",")], args.starts, args.seed,
                         args.render)
    d = out["delta"]
    print(f"{args.agent} on {args.task}: T = {out['T']} agent steps, delta = {d}")
    print(f"L_T(x_e) = {out['L_T_xe']:.5f} = {out['L_T_xe'] / d:.3f} delta "
          f"({'settled' if out['L_T_xe'] <= 0.1 * d else 'not settled'} within T)")
    for row in out["rows"]:
        print(f"r = {row['radius']}: worst {row['worst']:.4f}, median {row['median']:.4f}, "
              f"{row['fails']} of {args.starts} fail")
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
