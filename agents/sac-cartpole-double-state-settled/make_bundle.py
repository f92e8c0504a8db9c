"""Make this bundle from the chosen checkpoint of a training run (issue 35): the card through roa_gym's own
``save_bundle`` (as ``roa-gym train`` writes it), then the checkpoint slimmed with its critic dropped (the card's
sha256 and ``[training] slimmed`` updated), since the repository's checkpoints are capped at 8 MB in all.

    python agents/sac-cartpole-double-state-settled/make_bundle.py CHECKPOINT.zip RECIPE STEPS WALL_S "COMMAND" "NOTE"
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import tomllib
import torch

from roa_gym.bundles import dumps_toml
from roa_gym.recipes import card_return, flat_hyperparams, load_recipe, save_bundle
from roa_gym.sb3_zip import slim_sb3_zip
from roa_gym.tasks import load_task

OUT = Path(__file__).resolve().parent


def main(ckpt: str, recipe: str, steps: int, wall_s: float, command: str, note: str) -> None:
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    r = load_recipe(recipe)
    task = load_task(r["recipe"]["task"])
    model = SAC.load(ckpt, device="cpu")
    mean, std, n_ep = card_return(model, task, r)
    extra = {"hyperparams": flat_hyperparams(r.get("hyperparams", {})), "train": flat_hyperparams(r.get("train", {})),
             "note": note}
    save_bundle(model, OUT, task=task, algorithm="SAC", command=command, steps=steps, eval_return=(mean, std),
                n_eval_episodes=n_ep, recipe_path=r["_path"], seed=int(r["recipe"].get("seed", 0)),
                wall_s=wall_s, training=extra)
    zp = OUT / "model.zip"
    sizes = slim_sb3_zip(zp, OUT / "model.slim.zip", drop_critic=True)
    (OUT / "model.slim.zip").replace(zp)
    card = tomllib.loads((OUT / "agent.toml").read_text())
    card["sha256"] = hashlib.sha256(zp.read_bytes()).hexdigest()
    card["training"]["slimmed"] = (f"optimizer moments dropped, critic Q heads and target zeroed, entries deflated "
                                   f"(roa_gym.sb3_zip.slim_sb3_zip, drop_critic=True): {sizes['before'] // 1000} -> "
                                   f"{sizes['after'] // 1000} kB; the actor's weights as trained (it acts the same, "
                                   "cannot be trained on)")
    (OUT / "agent.toml").write_text(dumps_toml(card, "# roa_gym agent bundle: model card. Format: see "
                                                     "roa_gym/bundles.py"))
    print(f"return {mean:.1f} +/- {std:.1f}; {sizes}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5], sys.argv[6])
