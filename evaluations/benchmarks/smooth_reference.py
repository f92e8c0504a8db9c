"""Smooth-case reference: radius and rollouts of estimate_roa's defaults on the Yin pendulum and the cubic system.

Runs against any checkout of roa_gym (it uses only ``estimate_roa``'s defaults and the two systems), so it records
what a given commit does on the smooth cases, for ``estimate_quality.py``'s comparison table::

    git worktree add /tmp/base 7450553
    PYTHONPATH=/tmp/base python evaluations/benchmarks/smooth_reference.py \
        evaluations/results/estimate_quality_baseline.json

Cases: Yin pendulum (C = I, T = 500, delta = 0.1), l2 and linf, autodiff and fd-forward, seeds 0 and 1; cubic system
(T = 100, delta = 1e-2, l2, C = I) for n = 2, 5, 10, 20, 50, 100, autodiff and fd-forward, seeds 0, 1, 2. Writes
``{"commit", "how", "rows"}``; each row is case, grad, seed, radius, n_rollouts, wall_s. One torch thread.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

import roa_gym
from roa_gym.search import estimate_roa
from roa_gym.systems import CubicSystem, yin_pendulum_loop


def _commit() -> str | None:
    """The commit of the roa_gym checkout imported (None outside a git checkout)."""
    try:
        out = subprocess.run(["git", "-C", str(Path(roa_gym.__file__).resolve().parent), "rev-parse", "--short",
                              "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="the JSON file to write")
    out_path = ap.parse_args(argv).out
    torch.set_num_threads(1)
    rows = []

    def run(name, loop, **kw):
        t = time.perf_counter()
        est = estimate_roa(loop, **kw)
        rows.append({"case": name, "grad": kw.get("grad", "autodiff"), "seed": kw.get("seed", 0),
                     "radius": est.radius, "n_rollouts": est.n_rollouts, "wall_s": time.perf_counter() - t})
        print(rows[-1], flush=True)

    for p in (2, "inf"):
        for grad in ("autodiff", "fd-forward"):
            for seed in (0, 1):
                run(f"yin-l{p}", yin_pendulum_loop(), p=p, C=np.eye(2), horizon=500, delta=0.1, grad=grad, seed=seed)
    for n in (2, 5, 10, 20, 50, 100):
        for grad in ("autodiff", "fd-forward"):
            for seed in (0, 1, 2):
                sys_ = CubicSystem.random(n, seed=seed)
                run(f"cubic-n{n}", sys_.closed_loop(horizon=100, delta=1e-2), grad=grad, seed=seed)
    out = {"commit": _commit(), "how": "python evaluations/benchmarks/smooth_reference.py OUT.json against that "
           "checkout (estimate_roa's defaults; one torch thread)", "rows": rows}
    Path(out_path).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
