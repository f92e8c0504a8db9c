"""Probe a training run's checkpoints as they appear (how this bundle's checkpoint was chosen, issue 35): for each
new ``latest.json`` of ``[train] checkpoint_freq``, a copy of the checkpoint (kept: the run keeps only its latest)
and one JSON line with L_T(x_e) on cartpole-double-state (T = 200 physics steps, acting every step; and T = 1000)
and the largest T = 200 loss from 8 random starts at C = I radius 0.01, 0.02 and 0.04 (the fixed seed 0).

    python agents/sac-cartpole-double-state-settled/probe_checkpoints.py RUN/logs/checkpoints PROBES.jsonl
    python agents/sac-cartpole-double-state-settled/probe_checkpoints.py MODEL.zip - once
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from roa_gym.tasks import load_task

TASK = load_task("cartpole-double-state")


def loss_from(model, env, x0, T: int = 200) -> float:
    obs, _ = env.reset(options={"state": np.asarray(x0, float)})
    for _ in range(T):
        obs, *_ = env.step(model.predict(obs, deterministic=True)[0])
    d = TASK.spec.diff(np.asarray(env.get_wrapper_attr("get_state")(), float))
    return float(np.sum(d * d))


def measure(model) -> dict:
    env = TASK.make_env()
    rng = np.random.default_rng(0)
    out = {"L_xe": loss_from(model, env, np.zeros(6)), "L_xe_1000": loss_from(model, env, np.zeros(6), 1000)}
    for r in (0.01, 0.02, 0.04):
        d = rng.normal(size=(8, 6))
        d = r * d / np.linalg.norm(d, axis=1, keepdims=True)
        out[f"max_r{r}"] = max(loss_from(model, env, x) for x in d)
    env.close()
    return out


def main(ckdir: Path, log: Path) -> None:
    from stable_baselines3 import SAC

    seen: set[str] = set()
    hist = log.with_suffix(".hist")
    hist.mkdir(exist_ok=True)
    while True:
        p = ckdir / "latest.json"
        info = json.loads(p.read_text()) if p.is_file() else None
        if info and info["model"] not in seen:
            seen.add(info["model"])
            try:
                shutil.copy(ckdir / info["model"], hist / info["model"])
                rec = {"steps": info["steps"], "wall_s": info["wall_s"], "time": time.strftime("%H:%M:%S"),
                       **{k: round(v, 5) for k, v in measure(SAC.load(hist / info["model"], device="cpu")).items()}}
                with open(log, "a") as f:
                    f.write(json.dumps(rec) + "\n")
            except (OSError, ValueError) as e:  # the checkpoint was replaced while being read: the next one
                print(e)
        time.sleep(30)


if __name__ == "__main__":
    torch.set_num_threads(1)
    if sys.argv[3:] == ["once"]:
        from stable_baselines3 import SAC

        print(json.dumps(measure(SAC.load(sys.argv[1], device="cpu"))))
    else:
        main(Path(sys.argv[1]), Path(sys.argv[2]))
