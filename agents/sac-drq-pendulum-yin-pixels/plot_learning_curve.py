"""Learning curves of the CPU SAC-DrQ runs on pendulum-yin-pixels, beside a state SAC reference.

Run from the repository root after the training runs (each writes ``<out>/logs/monitor.csv``)::

    roa-gym train agents/recipes/sac-drq-pendulum-yin-pixels-cpu84.toml --out /tmp/drq84
    roa-gym train agents/recipes/sac-drq-pendulum-yin-pixels-cpu.toml --out /tmp/drq42
    roa-gym train agents/sac-drq-pendulum-yin-pixels/state-reference.toml --out /tmp/drq-state-reference
    roa-gym train agents/recipes/sac-drq-pendulum-yin-pixels-state-critic.toml --out /tmp/asym
    python agents/sac-drq-pendulum-yin-pixels/plot_learning_curve.py \\
        "SAC-DrQ, pixels 84x84=/tmp/drq84/logs/monitor.csv" \\
        "SAC-DrQ, pixels 42x42=/tmp/drq42/logs/monitor.csv" \\
        "SAC, state (reference)=/tmp/drq-state-reference/logs/monitor.csv"

Each argument is ``LABEL=MONITOR_CSV`` (SB3 Monitor files: one row per training episode, return r,
length l, wall time t; returns of the *stochastic* training policy, the same reward for every run, shown per
100 steps: the runs' episodes are 100 steps from near upright, or 200 from the task's [-1, 1]^2 resets for
the state-critic run, whose random level is lower for it). With no arguments the monitor files kept in this folder
are used. Writes ``learning_curve.csv`` and ``learning_curve.png`` here, and prints, per run, the
random-action level (the episodes before ``learning_starts``) and the best 10-episode rolling mean.
"""

from __future__ import annotations

import pathlib
import sys

import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT = (("SAC-DrQ, pixels 84x84 (cpu84 recipe)", HERE / "cpu-run" / "logs" / "monitor.csv"),
           ("SAC-DrQ, pixels 84x84, 3 phases (cpu-run-20k)", HERE / "cpu-run-20k" / "logs" / "monitor.csv"),
           ("SAC, pixels 84x84, state critic (shipped; 200-step episodes from [-1, 1]^2)",
            HERE / "state-critic-run" / "logs" / "monitor.csv"),
           ("SAC-DrQ, pixels 42x42 (cpu recipe)", HERE / "cpu-run-42" / "logs" / "monitor.csv"),
           ("SAC, state (reference)", HERE / "state-reference" / "monitor.csv"))
RANDOM_STEPS = 500  # learning_starts: the episodes that end by then are uniform random actions


def load_monitor(path: pathlib.Path, label: str) -> pd.DataFrame:
    df = pd.read_csv(path, skiprows=1)
    df["timesteps"] = df["l"].cumsum()
    df["r"] = df["r"] * 100.0 / df["l"]  # per 100 steps: runs with 100- and 200-step episodes on one axis
    df["episode"] = range(1, len(df) + 1)
    df["return_rolling10"] = df["r"].rolling(10, min_periods=1).mean()
    df["run"] = label
    return df[["run", "episode", "timesteps", "r", "return_rolling10", "t"]].rename(columns={"r": "return",
                                                                                             "t": "wall_s"})


def main(argv: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [tuple(a.split("=", 1)) for a in argv] if argv else [(k, v) for k, v in DEFAULT if v.is_file()]
    df = pd.concat([load_monitor(pathlib.Path(p), label) for label, p in runs], ignore_index=True)
    df.to_csv(HERE / "learning_curve.csv", index=False)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, g in df.groupby("run", sort=False):
        ax.plot(g.timesteps, g["return"], ".", alpha=0.3)
        ax.plot(g.timesteps, g.return_rolling10, "-", label=label, color=ax.lines[-1].get_color())
        rand = g["return"][g.timesteps <= RANDOM_STEPS].mean()
        later = g[g.timesteps > RANDOM_STEPS]
        best = later.return_rolling10.max() if len(later) else float("nan")
        at = int(later.timesteps[later.return_rolling10.idxmax()]) if len(later) else 0
        print(f"{label}: random actions {rand:.0f}; best rolling-10 mean {best:.0f} at {at} steps; "
              f"{int(g.timesteps.max())} steps in {g.wall_s.max():.0f} s")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("training episode return per 100 steps")
    ax.set_title("pendulum-yin: SAC from pixels, one CPU core", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "learning_curve.png", dpi=120)


if __name__ == "__main__":
    main(sys.argv[1:])
