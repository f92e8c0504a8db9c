"""Build the two-pole LQR teacher that sees what frames show: a linear map of the last 3 agent steps' positions.

Run from the repository root: ``python agents/lqr-cartpole-double-positions/build.py``. It writes ``model.pt`` and
``agent.toml`` here.

The controller acts on ``cartpole-double-positions-r4``'s observation, the positions (cart, the poles' cos and sin)
of the last 3 agent steps, oldest first, and no rates. It is ``u = clip(L y, -1, 1)`` with ``y`` the cart position
and the two sines of the three steps (9 numbers). ``L`` is designed on the loop's linearisation at x_e (central
differences of the simulator at the agent rate, 0.04 s):

1. the discrete LQR gain ``K`` for ``Q = diag(10, 10, 10, 1, 1, 1)``, ``R = 100`` (a gentle gain: with ``R = 1`` the
   loop settles as well with exact positions but tolerates a tenth of the position error);
2. ``K`` applied to the positions and to the rates of a quadratic fit through the three positions, which is
   already a stabilising static feedback of ``y``;
3. that ``L`` refined (Nelder-Mead, then BFGS) to minimise the LQ cost of the loop that acts on ``y``, from resets
   whose three frames are one state, as the task's frame stack pads them.

``--read-noise S`` adds to that cost the stationary LQ cost of i.i.d. Gaussian errors of std ``S`` on each of the 9
reads (weighted by ``NOISE_WEIGHT``): the gain it gives is gentler and a pixel student's read errors move its loop
less. ``--out DIR`` and ``--name`` write that bundle elsewhere (``lqr-cartpole-double-positions-robust`` is
``--read-noise 0.003``).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import scipy.linalg as sla
import torch
from scipy.optimize import minimize

from roa_gym.bundles import save_bundle
from roa_gym.tasks import load_task
from roa_gym.train import policy_return

HERE = pathlib.Path(__file__).resolve().parent
Q, R = np.diag([10.0, 10.0, 10.0, 1.0, 1.0, 1.0]), np.array([[100.0]])
#: the entries of the stacked observation L reads: cart position, sin of pole 1, sin of pole 2, for each step
READ = [0, 2, 4, 5, 7, 9, 10, 12, 14]
RESET_SPREAD = np.diag([0.1, 0.05, 0.05, 0.1, 0.1, 0.1]) ** 2  # the task's reset half-widths, as a covariance
NOISE_WEIGHT = 50.0  # the stationary read-noise cost against the reset cost, in --read-noise designs


def linearisation(eps: float = 1e-5):
    """(A, B, G, dt): x_{t+1} = A x_t + B u_t at the agent rate, and the read positions y = G x, at x_e = 0."""
    task = load_task("cartpole-double-state-r4")
    env = task.make_env()
    env.reset(seed=0)
    get = env.get_wrapper_attr("get_state")
    n = task.spec.n

    def step(x, u):
        env.reset(options={"state": np.asarray(x, float)})
        env.step(np.array([u], np.float32))
        return np.asarray(get(), float)

    def read(x):
        return env.reset(options={"state": np.asarray(x, float)})[0][[0, 2, 4]]

    zero, eye = np.zeros(n), np.eye(n)
    A = np.stack([(step(zero + eps * e, 0) - step(zero - eps * e, 0)) / (2 * eps) for e in eye], 1)
    B = ((step(zero, eps) - step(zero, -eps)) / (2 * eps))[:, None]
    G = np.stack([(read(zero + eps * e) - read(zero - eps * e)) / (2 * eps) for e in eye], 1)
    env.close()
    return A, B, G, 0.01 * task.action_repeat


def closed_loop(L, A, B, G):
    """The linear loop on s_t = (x_t, x_{t-1}, ..., x_{t-k+1}) with u_t = L (G x_{t-k+1}, ..., G x_t), for L of
    1 x 3k (k frames' reads, oldest first; the bundles' k = 3), and the state feedback it is (newest first)."""
    n, k = A.shape[0], L.shape[1] // 3
    Lo = [L[:, 3 * j:3 * j + 3] @ G for j in range(k)]  # oldest first
    M = np.zeros((n * k, n * k))
    M[:n, :n] = A
    for j, block in enumerate(Lo[::-1]):  # x_t, x_{t-1}, ...
        M[:n, n * j:n * j + n] += B @ block
    M[n:, :-n] = np.eye(n * (k - 1))
    return M, np.hstack(Lo[::-1])


def lq_cost(L, A, B, G, read_noise: float = 0.0) -> float:
    """The LQ cost of the loop from the reset spread, plus (read_noise > 0) NOISE_WEIGHT times its stationary cost
    per step under i.i.d. errors of std read_noise on the 9 reads, which enter as action errors L w."""
    Acl, Lo = closed_loop(L, A, B, G)
    rho = np.max(np.abs(np.linalg.eigvals(Acl)))
    if rho >= 0.999:
        return 1e6 * rho
    n = A.shape[0]
    Qs = sla.block_diag(Q, 1e-9 * np.eye(2 * n)) + Lo.T @ R @ Lo
    P = sla.solve_discrete_lyapunov(Acl.T, Qs)
    cost = float(np.trace(P @ np.kron(np.ones((3, 3)), RESET_SPREAD)))
    if read_noise > 0:
        W = read_noise**2 * float((L @ L.T)[0, 0])  # the action error's variance
        Bs = np.vstack([B, np.zeros((2 * n, 1))])
        cost += NOISE_WEIGHT * W * (float((Bs.T @ P @ Bs)[0, 0]) + float(R[0, 0]))
    return cost


def design(read_noise: float = 0.0) -> tuple[np.ndarray, float]:
    """The gain L (1 x 9) and its loop's spectral radius."""
    A, B, G, dt = linearisation()
    P = sla.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    Kq, Kv = K[:, :3] @ np.linalg.pinv(G[:, :3]), K[:, 3:] @ np.linalg.pinv(G[:, :3])
    L0 = -np.hstack([Kv / (2 * dt), -4 * Kv / (2 * dt), Kq + 3 * Kv / (2 * dt)])  # v = (3 q_t - 4 q_t-1 + q_t-2) / 2dt
    cost = lambda v: lq_cost(v.reshape(1, -1), A, B, G, read_noise)  # noqa: E731
    res = minimize(cost, L0.ravel(), method="Nelder-Mead", options={"maxiter": 20000, "xatol": 1e-6, "fatol": 1e-9})
    res = minimize(cost, res.x, method="BFGS")
    L = res.x.reshape(1, -1)
    return L, float(np.max(np.abs(np.linalg.eigvals(closed_loop(L, A, B, G)[0]))))


class PositionsLQR(torch.nn.Module):
    """``u = L y`` for a (B, 15) batch of stacked position observations -> (B, 1) (unclipped)."""

    def __init__(self, L: np.ndarray) -> None:
        super().__init__()
        self.L = torch.nn.Parameter(torch.as_tensor(L, dtype=torch.float64), requires_grad=False)
        self.register_buffer("read", torch.tensor(READ))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(torch.float64)[:, self.read] @ self.L.T


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--read-noise", type=float, default=0.0, help="design for i.i.d. read errors of this std")
    ap.add_argument("--out", type=pathlib.Path, default=HERE, help="the bundle's folder (default: this one)")
    ap.add_argument("--name", default="lqr-cartpole-double-positions", help="the bundle's name")
    args = ap.parse_args(argv)
    L, rho = design(args.read_noise)
    task = load_task("cartpole-double-positions-r4")
    env = task.make_env()
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    module = torch.jit.script(PositionsLQR(L).eval())
    command = "python agents/lqr-cartpole-double-positions/build.py" + (
        f" --read-noise {args.read_noise:g} --out agents/{args.name} --name {args.name}" if args.read_noise else "")
    noise = f", designed for read errors of std {args.read_noise:g}" if args.read_noise else ""
    kw = dict(task=task.name, env_id=task.env_id, name=args.name, observation_space=obs_space,
              action_space=act_space, postprocess="clip",
              training={"command": command, "steps": 0,
                        "action_repeat": task.action_repeat,
                        "path": f"LQR on the loop's linearisation, refined as a static feedback of the last 3 steps' "
                                f"positions (its build.py){noise}; linear loop's spectral radius {rho:.4f}"},
              provenance={"source": "designed here (agents/lqr-cartpole-double-positions/build.py)"}, overwrite=True)
    save_bundle(args.out, module, **kw)
    from roa_gym.policies import load_policy

    mean, std = policy_return(load_policy(args.out), task, n_episodes=10)
    save_bundle(args.out, module, evaluation={"mean_return": mean, "std_return": std, "episodes": 10,
                                          "protocol": "deterministic actions; the task env's default resets"}, **kw)
    print(f"L = {np.round(L, 3).tolist()}; spectral radius {rho:.4f}; return {mean:.1f} +/- {std:.1f}")


if __name__ == "__main__":
    main()
