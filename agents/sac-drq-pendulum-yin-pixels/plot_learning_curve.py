"""Learning curve of the CPU SAC-DrQ run on pendulum-yin-pixels, beside the state SAC run.

Run from the repository root after the training run::

    roa-gym train agents/recipes/sac-drq-pendulum-yin-pixels-cpu.toml --out /tmp/drq-cpu-run
    python agents/sac-drq-pendulum-yin-pixels/plot_learning_curve.py /tmp/drq-cpu-run/logs/monitor.csv

Reads SB3 Monitor files (one row per training episode: return r, length l, wall time t; returns are
of the *stochastic* training policy, 200-step episodes from the Yin env's default resets, the same
reward as the state run) and writes ``learning_curve.csv`` and ``learning_curve.png`` here.
"""

from __future__ import annotations

import pathlib
import sys

import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
STATE = ROOT / "agents" / "sac-pendulum-yin-state" / "logs" / "monitor.csv"


def load_monitor(path: pathlib.Path, label: str) -> pd.DataFrame:
    df = pd.read_csv(path, skiprows=1)
    df["timesteps"] = df["l"].cumsum()
    df["episode"] = range(1, len(df) + 1)
    df["return_rolling10"] = df["r"].rolling(10, min_periods=1).mean()
    df["run"] = label
    return df[["run", "episode", "timesteps", "r", "return_rolling10", "t"]].rename(columns={"r": "return",
                                                                                             "t": "wall_s"})


def main(argv: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pix = load_monitor(pathlib.Path(argv[0]) if argv else HERE / "cpu-run" / "logs" / "monitor.csv",
                       "SAC-DrQ, pixels (42x42 x3, CPU recipe)")
    runs = [pix]
    if STATE.is_file():
        runs.append(load_monitor(STATE, "SAC, state (reference)"))
    df = pd.concat(runs, ignore_index=True)
    df.to_csv(HERE / "learning_curve.csv", index=False)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, g in df.groupby("run", sort=False):
        ax.plot(g.timesteps, g["return"], ".", alpha=0.3)
        ax.plot(g.timesteps, g.return_rolling10, "-", label=label, color=ax.lines[-1].get_color())
    ax.set_xlim(0, max(pix.timesteps.max() * 1.05, 1000))
    ax.set_xlabel("environment steps")
    ax.set_ylabel("training episode return (200 steps)")
    ax.set_title("pendulum-yin: SAC-DrQ from pixels on one shared CPU core")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "learning_curve.png", dpi=120)
    print(df.groupby("run").tail(3).to_string(index=False))


if __name__ == "__main__":
    main(sys.argv[1:])
