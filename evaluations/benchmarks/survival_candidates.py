"""Candidates for thin failing arcs under the survival criterion (issue 37), measured side by side.

On two loops of :mod:`roa_gym.systems.thin_arc` (2-D with the thinnest cusp, w = 0.05; 6-D, w = 0.3), seeds 0..4,
``estimate_roa(loop, p=2, criterion="survival", safe_box=...)`` by autodiff with estimate_roa's defaults, under:

- ``baseline``: neither the ridge search nor the step-0 rule (``ridge_points=0``, and the step-0
  term kept: the search's ``inner_radius`` answers 0);
- ``step0``: the step-0 rule alone (the start's own excursion left out where the ball lies inside the safe box);
- ``ridge``: the ridge search alone (``attack_radii``'s ``ridge``);
- ``shipped``: both (what ``estimate_roa`` does);
- ``probes256``: the baseline with ``probes=256`` (8x);
- ``pgd``: the baseline with ``update="pgd", alpha=0.02, steps=50`` (the issue's small-step PGD);
- ``softmax``: the step-0 rule with a soft-max over time as the gradient's surrogate (tau = 0.05, straight-through:
  the value, and so every failure, stays the hard max; a torch loop of this script's own, which a black-box loop
  cannot offer);
- ``continuation``: the baseline on the safe box shrunk to 0.8, then on the real box warm-started from it
  (rollouts of both counted).

Writes ``evaluations/results/survival_candidates.{json,md}``::

    python evaluations/benchmarks/survival_candidates.py
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _results import machine_meta, write_results  # noqa: E402

import roa_gym.search as search  # noqa: E402
from roa_gym.closed_loop import TorchClosedLoop  # noqa: E402
from roa_gym.systems.thin_arc import thin_arc_loop, thin_arc_safe_box, thin_arc_truth  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "results"
CASES = ((2, 0.05), (6, 0.3))
CANDIDATES = ("baseline", "step0", "ridge", "shipped", "probes256", "pgd", "softmax", "continuation")
SEEDS = (0, 1, 2, 3, 4)
TOL = 0.01


class SoftMaxLoop(TorchClosedLoop):
    """The loop's value is the hard running max of the per-step excursion; its gradient is tau logsumexp's."""

    tau = 0.05

    def torch_loss(self, x0, horizon, *, tail_from=None, criterion=None):
        x = x0.to(self.dtype)
        es = [criterion.torch_state_loss(self._diff(x))] if criterion.start == 0 else []
        for _ in range(horizon):
            x = self.step(x)
            es.append(criterion.torch_state_loss(self._diff(x)))
        e = torch.stack(es, 1)
        hard, soft = e.amax(1), self.tau * torch.logsumexp(e / self.tau, 1)
        self._last_terminated = torch.zeros(x.shape[0], dtype=torch.bool)
        return hard + (soft - soft.detach()), x


def run(n: int, w: float, cand: str, seed: int) -> dict:
    inner = search.inner_radius
    try:
        if cand not in ("step0", "shipped", "softmax"):  # the step-0 rule has no setting: patched for the variants
            search.inner_radius = lambda *a: 0.0
        loop = thin_arc_loop(n, w=w)
        box = thin_arc_safe_box(n)
        kw = dict(p=2, criterion="survival", safe_box=box, seed=seed, grad="autodiff")
        if cand not in ("ridge", "shipped"):
            kw["ridge_points"] = 0
        if cand == "softmax":
            loop = SoftMaxLoop(loop.step, loop.spec)
        if cand == "probes256":
            kw["probes"] = 256
        if cand == "pgd":
            kw.update(update="pgd", alpha=0.02, steps=50)
        t0 = time.perf_counter()
        if cand == "continuation":
            first = search.estimate_roa(loop, **{**kw, "safe_box": tuple(0.8 * b for b in box)})
            est = search.estimate_roa(loop, warm_start=first, **kw)
            nr = est.n_rollouts + first.n_rollouts
        else:
            est = search.estimate_roa(loop, **kw)
            nr = est.n_rollouts
        return {"radius": est.radius, "n_rollouts": nr, "wall_s": time.perf_counter() - t0, "flags": list(est.flags)}
    finally:
        search.inner_radius = inner


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help, and no stray arguments
    torch.set_num_threads(1)
    rows = []
    lines = ["# Thin failing arcs under survival: the candidates measured (issue 37)", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "",
             "| case | candidate | r_hat / truth, seeds 0..4 | within 1% | median rollouts | median wall (s) | flags "
             "(seed 0) |", "|---|---|---|---|---|---|---|"]
    for n, w in CASES:
        truth, _ = thin_arc_truth(n, w=w)
        for cand in CANDIDATES:
            res = [run(n, w, cand, s) for s in SEEDS]
            ratios = [r["radius"] / truth for r in res]
            row = {"n": n, "w": w, "truth": truth, "candidate": cand, "ratios": ratios, "runs": res,
                   "within": sum(abs(x - 1) <= TOL for x in ratios)}
            rows.append(row)
            lines.append(f"| {n}-D, w = {w:g} | {cand} | {' '.join(f'{x:.4f}' for x in ratios)} | {row['within']}/5 "
                         f"| {np.median([r['n_rollouts'] for r in res]):.0f} "
                         f"| {np.median([r['wall_s'] for r in res]):.1f} | {', '.join(res[0]['flags']) or '-'} |")
            print(lines[-1], flush=True)
    meta = machine_meta(command="python evaluations/benchmarks/survival_candidates.py")
    lines += ["", f"{meta.get('machine', '')}; timings from a shared CPU: read the rollouts.", ""]
    write_results(RESULTS / "survival_candidates", {"meta": meta, "rows": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
