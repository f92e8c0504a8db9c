"""How a pixel pendulum agent does from the task's own resets: N starts uniform in [-1, 1]^2 (seed 0) and 4 near
x_e, rolled out T = 500 steps; how many end within the task's delta, and the angle each one ends at (a policy
that holds x_e ends at 0; one with a torque bias at upright rests at a lean).

SOURCE is a bundle folder (anything ``load_policy`` reads on pendulum-yin-pixels) or a training checkpoint of a
state-critic run (``[drq] critic = "state"``: an SB3 zip with dict observations), which is first converted to
the pixel model a bundle ships (``roa_gym.asymmetric.pixel_model``). This is how the shipped checkpoint was
chosen among its run's checkpoints (README.md)::

    python agents/sac-drq-pendulum-yin-pixels/task_resets.py runs/asym/logs/checkpoints/model_9000_steps.zip
    python agents/sac-drq-pendulum-yin-pixels/task_resets.py agents/sac-drq-pendulum-yin-pixels
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from roa_gym.policies import load_policy
from roa_gym.rollout import GymClosedLoop
from roa_gym.tasks import load_task

NEAR = [[0.05, 0.0], [-0.05, 0.0], [0.0, 0.1], [0.0, -0.1]]


def _policy(source: Path, task, tmp: Path):
    if source.is_dir():
        policy = load_policy(source)
        env = task.make_env()
        expected = tuple(env.observation_space.shape)
        env.close()
        if tuple(policy.observation_space.shape) != expected:
            raise SystemExit(f"expected a pendulum-yin-pixels agent, actual value: {source} observes "
                             f"{policy.observation_space}; pass a pixel pendulum bundle")
        return policy
    from stable_baselines3 import SAC

    from roa_gym.asymmetric import pixel_model
    from roa_gym.recipes import save_bundle

    m = SAC.load(source, device="cpu")
    env = task.make_env()
    pm = pixel_model(m, env)
    env.close()
    save_bundle(pm, tmp, task=task, algorithm="SAC-DrQ", command=f"pixel_model({source})", steps=m.num_timesteps,
                eval_return=(float("nan"), float("nan")), n_eval_episodes=0, recipe_path=None, seed=0, wall_s=0.0)
    return load_policy(tmp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path, help="a bundle folder or a state-critic training checkpoint (.zip)")
    ap.add_argument("--n", type=int, default=16, help="starts drawn from the task's resets (default 16)")
    a = ap.parse_args()
    if not (a.source.is_dir() and (a.source / "agent.toml").is_file()) and not (a.source.is_file()
                                                                               and a.source.suffix == ".zip"):
        ap.error(f"expected a bundle folder (with agent.toml) or a training checkpoint .zip, actual value: "
                 f"{str(a.source)!r}")
    torch.set_num_threads(1)
    task = load_task("pendulum-yin-pixels")
    spec = task.spec
    x0 = np.concatenate([np.random.default_rng(0).uniform(-1, 1, size=(a.n, 2)), NEAR])
    with tempfile.TemporaryDirectory() as tmp:
        policy = _policy(a.source, task, Path(tmp))
        with GymClosedLoop(task, policy, n_envs=8) as loop:
            out = loop.simulate(x0, spec.horizon, delta=spec.delta)
    ok = ~out.failed
    print(f"{a.source}: {int(ok[:a.n].sum())} of {a.n} task resets and {int(ok[a.n:].sum())} of 4 near x_e end "
          f"within delta = {spec.delta} at T = {spec.horizon}")
    print("final theta:", np.round(out.final[:, 0], 2).tolist())


if __name__ == "__main__":
    main()
