"""Build the Yin et al. (2021) NN-controller bundle: a TorchScript module of the shipped weights.

Run from the repository root: ``python agents/yin-nn-controller/build.py``. It writes ``model.pt`` and
``agent.toml`` here. The controller ``u = W3 tanh(W2 tanh(W1 x))`` (no biases, float64) takes the raw state
``x = (theta, theta_dot)``, which is exactly the pendulum-yin-state observation; the plant saturates
``u`` to +/-0.7, and the bundle's ``postprocess = "clip"`` does the same to the action space.
"""

from __future__ import annotations

import pathlib

import torch

from roa_gym.bundles import save_bundle
from roa_gym.systems.pendulum import yin_weights
from roa_gym.tasks import load_task
from roa_gym.train import policy_return

HERE = pathlib.Path(__file__).resolve().parent


class YinController(torch.nn.Module):
    """``u = W3 tanh(W2 tanh(W1 x))`` for a (B, 2) batch of states -> (B, 1) torques (unsaturated)."""

    def __init__(self) -> None:
        super().__init__()
        W1, W2, W3 = (torch.as_tensor(W, dtype=torch.float64) for W in yin_weights())
        self.W1 = torch.nn.Parameter(W1, requires_grad=False)
        self.W2 = torch.nn.Parameter(W2, requires_grad=False)
        self.W3 = torch.nn.Parameter(W3, requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float64)
        return torch.tanh(torch.tanh(x @ self.W1.T) @ self.W2.T) @ self.W3.T


def main() -> None:
    task = load_task("pendulum-yin-state")
    env = task.make_env()
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    module = torch.jit.script(YinController().eval())
    save_bundle(HERE, module, task=task.name, env_id=task.env_id, name="yin-nn-controller",
                observation_space=obs_space, action_space=act_space, postprocess="clip",
                training={"command": "python agents/yin-nn-controller/build.py", "steps": 0,
                          "path": "published weights (no training here)"},
                provenance={"source": "Yin, Seiler & Arcak (2021), 'Stability analysis using quadratic constraints "
                                      "for systems with neural network controllers' (IEEE TAC); weights from "
                                      "roa_gym/data/yin2021 (see its PROVENANCE.md)"},
                overwrite=True)
    from roa_gym.policies import load_policy

    policy = load_policy(HERE)
    mean, std = policy_return(policy, task, n_episodes=10)
    save_bundle(HERE, module, task=task.name, env_id=task.env_id, name="yin-nn-controller",
                observation_space=obs_space, action_space=act_space, postprocess="clip",
                training={"command": "python agents/yin-nn-controller/build.py", "steps": 0,
                          "path": "published weights (no training here)"},
                evaluation={"mean_return": mean, "std_return": std, "episodes": 10,
                            "protocol": "deterministic actions; the task env's default resets"},
                provenance={"source": "Yin, Seiler & Arcak (2021), 'Stability analysis using quadratic constraints "
                                      "for systems with neural network controllers' (IEEE TAC); weights from "
                                      "roa_gym/data/yin2021 (see its PROVENANCE.md)"},
                overwrite=True)
    print(f"yin-nn-controller: return {mean:.2f} +/- {std:.2f} over 10 episodes")


if __name__ == "__main__":
    main()
