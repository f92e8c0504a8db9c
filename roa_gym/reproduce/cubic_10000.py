"""cubic-10000: one autodiff estimate of the cubic system at n = 10,000 (not in the paper, whose largest n is
1000)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from roa_gym.reproduce.budgets import CUBIC_LARGE
from roa_gym.reproduce.common import _budget_text
from roa_gym.reproduce.cubic import _cubic_case, _cubic_summary, _cubic_table
from roa_gym.reproduce.paper import PAPER

if TYPE_CHECKING:
    from roa_gym.reproduce.driver import Context


def exp_cubic_10000(ctx: Context) -> dict[str, Any]:
    """One autodiff estimate at n = 10,000 (float32, warm starts only; about 30 minutes on 2 cores).

    Args:
        ctx: the run's context.

    Returns:
        The experiment's row.
    """
    n = int(ctx.budget("cubic-10000")["n"])
    c = _cubic_case(n, "autodiff", ctx.seed)
    ctx.log(f"  n={n} autodiff: r/r* = {c['ratio']:.4f}, {c['rollouts']} rollouts, {c['wall_s']:.1f} s")
    flags = list(c["flags"])
    if ctx.quick and n != 10000:
        flags.append(f"quick: n = {n} stands in for 10,000")
    return {"paper": PAPER["cubic-10000"],
            "ours": f"n = {n}: r_hat / r* = {c['ratio']:.4f} in {c['cpu_s']:.3g} s CPU ({c['wall_s']:.3g} s wall; "
                    f"making M: {c['make_M_s']:.3g} s more)",
            "settings": f"as cubic; one M (seed {ctx.seed}); autodiff; float32; {_budget_text(CUBIC_LARGE)}; "
                        f"{c['threads']} torch thread(s)",
            "rollouts": c["rollouts"], "flags": flags, "figures": [],
            "details": _cubic_table(_cubic_summary([c])), "data": {"cases": [c], "summary": _cubic_summary([c])}}
