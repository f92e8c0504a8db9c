"""``--agent policy.onnx``: a shipped SB3 actor exported with ``torch.onnx.export`` acts and scores as its zip does.

The export is of what the project's own SB3 policy computes for ``act`` (``SB3Policy.torch_act``: the zoo SAC's
mean action, tanh-squashed and rescaled to the torque bounds), with the legacy TorchScript-based exporter
(``dynamo=False``: the dynamo exporter needs onnxscript, not installed here) and a dynamic batch axis.
"""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
torch = pytest.importorskip("torch")

from roa_gym.cli import main  # noqa: E402
from roa_gym.errors import PolicyLoadError  # noqa: E402
from roa_gym.evaluate import evaluate_agent  # noqa: E402
from roa_gym.policies import load_policy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ZOO_SAC = REPO / "agents/rl-zoo/sac/Pendulum-v1_1"


class _Actor(torch.nn.Module):
    """The policy's own differentiable ``act``, as a module to export."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.net = policy.model.policy  # registers the weights

    def forward(self, obs):
        return self.policy.torch_act(obs)


def _export(module, path: Path, inputs: tuple, names: list[str], dynamic: bool = True) -> Path:
    axes = {n: {0: "batch"} for n in names} if dynamic else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer warnings
        torch.onnx.export(module.eval(), inputs, str(path), input_names=names, output_names=["action"],
                          dynamic_axes=axes, dynamo=False)
    return path


@pytest.fixture(scope="module")
def zoo_sac():
    return load_policy(ZOO_SAC)


@pytest.fixture(scope="module")
def sac_onnx(zoo_sac, tmp_path_factory) -> Path:
    return _export(_Actor(zoo_sac), tmp_path_factory.mktemp("onnx") / "sac-pendulum.onnx", (torch.zeros(2, 3),),
                   ["obs"])


def _pendulum_obs(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.cos(th), np.sin(th), rng.uniform(-8, 8, n)], axis=1).astype(np.float32)


def test_onnx_export_acts_as_the_zip_within_1e6_on_1000_observations(zoo_sac, sac_onnx):
    env = gym.make("Pendulum-v1")
    policy = load_policy(sac_onnx, env=env)
    assert policy.algo == "ONNX" and not policy.differentiable and policy.input_name == "obs"
    obs = _pendulum_obs(1000)
    a_onnx, a_zip = policy.act(obs), zoo_sac.act(obs)
    assert a_onnx.shape == a_zip.shape == (1000, 1)
    np.testing.assert_allclose(a_onnx, a_zip, rtol=0, atol=1e-6)
    assert np.ptp(a_zip) > 3.0  # the observations span the torque range: not a constant policy
    # rollout workers get a pickled copy: the session is rebuilt from the model's bytes
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(policy)).act(obs[:16]), a_onnx[:16])


@pytest.mark.slow
def test_onnx_export_has_the_radius_of_the_zip(sac_onnx):
    budget = dict(horizon=60, delta=0.05, restarts=1, steps=2, n_check=0, rtol=0.05, grad="fd-forward")
    card = evaluate_agent(str(sac_onnx), "pendulum-v1", episodes=0, **budget)
    assert (card.agent.name, card.agent.algorithm, card.settings["grad"]) == ("sac-pendulum", "ONNX", "fd-forward")
    r_onnx = card.estimates[0]
    r_zip = evaluate_agent(str(ZOO_SAC), "pendulum-v1", episodes=0, **budget).estimates[0]
    assert r_zip.radius > 0.05  # a real estimate (x_e settles within this delta), not the radius-0 corner case
    assert r_onnx.radius == pytest.approx(r_zip.radius, rel=budget["rtol"])
    assert (r_onnx.r_lo, r_onnx.r_hi) == pytest.approx((r_zip.r_lo, r_zip.r_hi), rel=budget["rtol"])


def test_autodiff_asked_of_an_onnx_policy_is_one_line(sac_onnx, capsys):
    rc = main(["evaluate", "--agent", str(sac_onnx), "--task", "pendulum-v1", "--grad", "autodiff", "--horizon", "5",
               "--n-check", "0", "--restarts", "1", "--steps", "1", "--episodes", "1", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1, err
    assert "ONNX" in err and "differentiable" in err and "fd-forward" in err


class _TwoInputs(torch.nn.Module):
    def forward(self, obs, extra):
        return torch.tanh(obs[:, :1] + extra[:, :1])


def test_bad_onnx_files_are_one_line_each(tmp_path):
    env = gym.make("Pendulum-v1")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a protobuf\x00\x01\x02" * 10)
    wrong_shape = _export(torch.nn.Linear(4, 1), tmp_path / "wrong-shape.onnx", (torch.zeros(2, 4),), ["obs"])
    two = _export(_TwoInputs(), tmp_path / "two-inputs.onnx", (torch.zeros(2, 3), torch.zeros(2, 3)),
                  ["obs", "extra"])
    fixed = _export(torch.nn.Linear(3, 2), tmp_path / "fixed-batch.onnx", (torch.zeros(4, 3),), ["obs"],
                    dynamic=False)
    cases = [
        (junk, r"expected an ONNX model .* onnxruntime cannot read it"),
        (wrong_shape, r"expected an ONNX input of shape \(batch, 3\) .* 'obs' of shape \['batch', 4\]"),
        (two, r"expected an ONNX policy with one input .* 2 inputs"),
        (fixed, r"expected a batch axis of any size \(dynamic_axes\) or 1 .* \[4, 3\]"),
    ]
    for path, match in cases:
        with pytest.raises(PolicyLoadError, match=match) as e:
            load_policy(path, env=env)
        assert "\n" not in str(e.value), path
    with pytest.raises(PolicyLoadError, match=r"expected the observation and action spaces of the ONNX policy"):
        load_policy(junk)  # without an env, nothing says what the graph's spaces are


def test_fixed_batch_of_one_runs_row_by_row_and_a_wrong_output_is_refused(tmp_path):
    env = gym.make("Pendulum-v1")
    lin = torch.nn.Linear(3, 1)
    one = load_policy(_export(lin, tmp_path / "one.onnx", (torch.zeros(1, 3),), ["obs"], dynamic=False), env=env)
    obs = _pendulum_obs(5)
    with torch.no_grad():
        want = torch.clamp(lin(torch.as_tensor(obs)), -2.0, 2.0).numpy()
    assert one.fixed_batch
    np.testing.assert_allclose(one.act(obs), want, atol=1e-6)
    wide = _export(torch.nn.Linear(3, 2), tmp_path / "wide.onnx", (torch.zeros(2, 3),), ["obs"])
    with pytest.raises(PolicyLoadError, match=r"expected an ONNX output of 1 action values per row"):
        load_policy(wide, env=env)


def test_an_agent_bundle_of_an_onnx_graph_with_spaces_and_unscale(tmp_path):
    lin = torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh())
    _export(lin, tmp_path / "policy.onnx", (torch.zeros(2, 3),), ["obs"])
    (tmp_path / "agent.toml").write_text(
        'format = 1\nname = "onnx-tanh"\ntask = "pendulum-v1"\nalgorithm = "ONNX"\ncheckpoint = "policy.onnx"\n'
        '[spaces]\nobservation = { type = "Box", low = [-1.0, -1.0, -8.0], high = [1.0, 1.0, 8.0], '
        'dtype = "float32" }\n'
        'action = { type = "Box", low = [-2.0], high = [2.0], dtype = "float32" }\n'
        '[action]\npostprocess = "unscale"\n')
    policy = load_policy(tmp_path)
    obs = _pendulum_obs(8)
    with torch.no_grad():
        want = 2.0 * lin(torch.as_tensor(obs)).numpy()  # [-1, 1] -> [-2, 2]
    assert policy.algo == "ONNX" and policy.card.name == "onnx-tanh"
    np.testing.assert_allclose(policy.act(obs), want, atol=1e-6)
