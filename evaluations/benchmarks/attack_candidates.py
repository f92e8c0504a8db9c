"""Which extra attack stage earns its rollouts on thin failure sets: measured, not guessed.

On the narrow failing cone (``roa_gym.systems.hard.narrow_cone_loop``, half-widths 0.02 and 0.05 rad) over 10
seeds, and on Yin (T = 500, C = I, l2 and linf) for the cost, side by side in one run:

- ``none``: estimate_roa's defaults without the sphere line search (``line_points=0``);
- ``line``: the defaults (``line_points=4``: once per point where the boundary update is stuck, 4 points
  uphill along the sphere; and the ridge search where a boundary step lost more than
  ``roa_gym.search.RIDGE_DROP_OTHER`` of a start's best loss);
- ``line, no ridge``: the defaults with the ridge search off (``ridge_points=0``);
- ``probes x2``: no line search, 64 probes per level instead of 32.

Writes ``evaluations/results/attack_candidates.{json,md}``::

    python evaluations/benchmarks/attack_candidates.py
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

from roa_gym import estimate_roa  # noqa: E402
from roa_gym.systems import yin_pendulum_loop  # noqa: E402
from roa_gym.systems.hard import narrow_cone_loop, narrow_cone_truth  # noqa: E402

#: Each variant's estimate_roa settings.
VARIANTS = {"none": {"line_points": 0}, "line": {}, "line, no ridge": {"ridge_points": 0},
            "probes x2": {"line_points": 0, "probes": 64}}


OUT = Path(__file__).resolve().parents[1] / "results" / "attack_candidates"


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help, and no stray arguments
    torch.set_num_threads(1)
    meta = machine_meta(command="python evaluations/benchmarks/attack_candidates.py")
    rows = []
    for w in (0.02, 0.05):
        loop, truth = narrow_cone_loop(width=w), narrow_cone_truth(width=w)
        for name in VARIANTS:
            t0 = time.perf_counter()
            ests = [estimate_roa(loop, C=np.eye(2), seed=s, **VARIANTS[name]) for s in range(10)]
            ratios = [e.radius / truth for e in ests]
            rows.append({"case": f"narrow-cone w={w}", "variant": name, "worst": max(ratios),
                         "median": float(np.median(ratios)), "over_1pct": sum(r > 1.01 for r in ratios),
                         "rollouts": int(np.median([e.n_rollouts for e in ests])), "wall_s": time.perf_counter() - t0})
            print(rows[-1], flush=True)
    for p in ("2", "inf"):
        for name in VARIANTS:
            t0 = time.perf_counter()
            e = estimate_roa(yin_pendulum_loop(), p=p, C=np.eye(2), horizon=500, delta=0.1, seed=0, **VARIANTS[name])
            rows.append({"case": f"yin-l{p}", "variant": name, "radius": e.radius, "rollouts": e.n_rollouts,
                         "wall_s": time.perf_counter() - t0})
            print(rows[-1], flush=True)
    md = ["# Attack candidates on thin failure sets", "",
          f"Narrow cone: 10 seeds, C = I, l2, T = 60, delta = 0.01; r_hat / truth (truth by ray bisection). Yin: "
          f"seed 0, T = 500, delta = 0.1. Rollouts: median over seeds (T-step). {meta['machine']}, load average "
          f"{meta['load_avg_start']} at the start. Regenerate: `{meta['command']}`.", "",
          "| case | variant | worst r_hat/truth | median | seeds > 1.01 | radius | rollouts | wall (s) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['case']} | {r['variant']} | {r.get('worst', float('nan')):.4f} | "
                  f"{r.get('median', float('nan')):.4f} | {r.get('over_1pct', '')} | "
                  f"{r.get('radius', float('nan')):.4f} | {r['rollouts']} | {r['wall_s']:.1f} |")
    print(write_results(OUT, {"meta": meta, "rows": rows}, "\n".join(md).replace("nan", "-")))


if __name__ == "__main__":
    main()
