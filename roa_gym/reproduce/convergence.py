"""convergence (Appendix B): best loss against attack iteration, boundary update vs PGD, at several T."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from roa_gym.plots import convergence_curves, plot_convergence_panels
from roa_gym.reproduce.paper import PAPER

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context

_NOTES = ["", "The paper's y-axis is the distance from the current guess to the nearest failing start; ours is "
              "the loss L_T (the failing set's boundary is L_T = delta). r = {r:g} (just outside the "
              "l2 radius 1.16 at T = 500), one random start plus the same start for both updates, autodiff.",
          "", "Our PGD update is `Proj(z + alpha r g / ||g||_2)` (a normalised step; the user guide's design notes): "
              "the raw gradient of L_T shrinks by orders of magnitude as T grows, and the paper's PGD, which "
              "steps along it, slows down with T for that reason. With the normalised step the iteration count "
              "depends on T far less; the boundary update needs one step at every T, as in the paper."]


def _first_above(data: dict[str, Any]) -> dict[str, dict[int, int | None]]:
    """Per update and T, the first iteration whose best loss exceeds delta (None: never)."""
    hits: dict[str, dict[int, int | None]] = {"boundary": {}, "pgd": {}}
    for (update, T), c in data["curves"].items():
        hits[update][T] = next((i for i, v in enumerate(c) if v > data["delta"]), None)
    return hits


def _details(data: dict[str, Any], hits: dict[str, dict[int, int | None]]) -> list[str]:
    details = ["| update | T | loss at start | loss at the end | first iteration above delta |",
               "|---|---|---|---|---|"]
    for (update, T), c in sorted(data["curves"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
        details.append(f"| {update} | {T} | {c[0]:.3g} | {c[-1]:.3g} | "
                       f"{'-' if hits[update][T] is None else hits[update][T]} |")
    return details + [line.format(r=data["r"]) for line in _NOTES]


def exp_convergence(ctx: Context) -> dict[str, Any]:
    """Appendix B: best loss against attack iteration, boundary update vs PGD, at several T (Yin, r = 1.2).

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    b = ctx.budget("convergence")
    data = convergence_curves("yin", horizons=tuple(b["horizons"]), steps=int(b["steps"]), seed=ctx.seed)
    note = f"quick budget: {b['steps']} iterations, T in {list(b['horizons'])}" if ctx.quick else ""
    path = plot_convergence_panels(data, ctx.figure("appendix-b-convergence-yin.png"), note=note)
    hits = _first_above(data)

    def text(update: str) -> str:
        return ", ".join(f"T={T}: {'-' if hits[update][T] is None else hits[update][T]}"
                         for T in sorted(hits[update]))

    ours = (f"iteration at which the best loss first exceeds delta: boundary {text('boundary')}; pgd {text('pgd')} "
            "(our pgd step is normalised, alpha r g / norm(g): see the details)")
    return {"paper": PAPER["convergence"], "ours": ours,
            "settings": f"Yin pendulum; l2; r = {data['r']:g}; T in {list(b['horizons'])}; {b['steps']} iterations; "
                        f"pgd alpha 0.1; autodiff",
            "rollouts": sum(len(c) for c in data["curves"].values()), "flags": [], "figures": [path],
            "details": _details(data, hits),
            "data": {"r": data["r"], "delta": data["delta"],
                     "curves": {f"{u}, T={T}": [float(v) for v in c] for (u, T), c in data["curves"].items()},
                     "first_above_delta": {u: {str(T): h for T, h in d.items()} for u, d in hits.items()}}}
