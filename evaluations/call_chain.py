"""The walk from a command's arguments to the search: which roa_gym modules the call stack passes through.

A profile hook (``sys.setprofile``) records the call stack at the moment the search starts (``ROASearch.run``), for
each way in: ``roa-gym evaluate``, ``roa-gym plot``, ``roa-gym leaderboard run`` (tiny budgets on the cubic
system) and the training callback (a fresh SAC on the Yin pendulum). It prints the roa_gym modules of each
stack, outermost first, and checks that the walk visits each module at most once, without going back (a module
that appears, is left, and is entered again means the settings or the control pass back and forth between layers).

    python evaluations/call_chain.py
"""

from __future__ import annotations

import sys
import tempfile
import traceback
from pathlib import Path

from roa_gym.cli import main
from roa_gym.search import ROASearch

TINY = ["--horizon", "5", "--restarts", "1", "--steps", "1", "--n-check", "0", "--quiet"]


def stack_at_search(run) -> list[str]:
    """The roa_gym modules on the call stack when the first search starts, outermost first (runs collapsed)."""
    seen: list[traceback.StackSummary] = []

    def hook(frame, event, arg):
        if event == "call" and frame.f_code is ROASearch.run.__code__ and not seen:
            seen.append(traceback.extract_stack(frame))

    sys.setprofile(hook)
    try:
        run()
    finally:
        sys.setprofile(None)
    if not seen:
        raise SystemExit("the search never started")
    mods: list[str] = []
    for fr in seen[0]:
        parts = Path(fr.filename).parts
        if "roa_gym" not in parts or "evaluations" in parts:
            continue
        mod = "roa_gym." + ".".join(parts[parts.index("roa_gym") + 1:]).removesuffix(".py")
        if not mods or mods[-1] != mod:
            mods.append(mod)
    return mods


def _callback() -> None:
    """The training callback on a fresh SAC (the Yin pendulum: the callback needs a model that acts)."""
    from stable_baselines3 import SAC

    from roa_gym.callbacks import ROACallback
    from roa_gym.tasks import load_task

    model = SAC("MlpPolicy", load_task("pendulum-yin-state").make_env(), seed=0)
    ROACallback("pendulum-yin-state", budget={"horizon": 5, "restarts": 1, "steps": 1, "n_check": 0},
                verbose=0).evaluate(model)


def main_() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="roa-gym-chain-"))
    suite = tmp / "suite.toml"
    suite.write_text(f'[suite]\nname = "chain"\nleaderboard = "{(tmp / "lb.csv").as_posix()}"\nscorecards = '
                     f'"{(tmp / "cards").as_posix()}"\n\n[protocol]\nhorizon = 5\nrestarts = 1\nsteps = 1\n'
                     f'n_check = 0\nepisodes = 0\n\n[[agents]]\npath = "none"\ntask = "cubic"\n')
    ways = {
        "roa-gym evaluate": lambda: main(["evaluate", "--task", "cubic", "--agent", "none", "--episodes", "0",
                                          "--out", str(tmp / "card.json"), *TINY]),
        "roa-gym plot": lambda: main(["plot", "cubic", "--agent", "none", "--resolution", "5", "--out",
                                      str(tmp / "slice.png"), *TINY]),
        "roa-gym leaderboard run": lambda: main(["leaderboard", "run", str(suite), "--figures", "none", "--quiet"]),
        "ROACallback": lambda: _callback(),
    }
    ok = True
    for name, run in ways.items():
        mods = stack_at_search(run)
        again = sorted({m for m in mods if mods.count(m) > 1})
        ok &= not again
        print(f"{name}: {' -> '.join(mods)}" + (f"   REVISITS {', '.join(again)}" if again else ""))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main_())
