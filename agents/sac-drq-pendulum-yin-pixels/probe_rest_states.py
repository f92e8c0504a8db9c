"""What a SAC-DrQ checkpoint does with the pendulum at rest: the lean it settles at, and why its critic keeps it.

For each angle theta (pendulum at rest, the frame stack padded with that frame) it prints the deterministic
torque, the policy's std (squashed space), the critic's Q of that action (mean of the two heads), and the
torque that holds the pendulum still there, ``-m g l sin(theta)``; then where the closed loop is after T = 500
steps from a few starts. A policy that stabilises x_e = 0 has Q highest at theta = 0 and ends there; one whose
critic rates a lean above the upright state holds the pendulum at the angle where its torque equals the
holding torque. ``--resets N`` also runs N starts drawn uniformly from the env's own resets, [-1, 1]^2 (N env
copies in lockstep, one batched ``predict`` per step), and counts those that end within the task's delta of
x_e. ``--q-grid K`` prints the critic's Q over K torques at each rest angle: a critic nearly flat in the
torque gives the actor no gradient to hold the pendulum upright with. ``--lqr HOLD GAMMA COST`` prints the
gain an exact critic would lead to (the discounted LQR of the linearised plant). Needs the full checkpoint (a
training run's ``model.zip`` or ``logs/checkpoints/*.zip``: a slimmed one has no critic).

    python agents/sac-drq-pendulum-yin-pixels/probe_rest_states.py runs/drq84/logs/checkpoints/model_12000_steps.zip
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from roa_gym.systems.pendulum import YIN_PARAMS, yin_plant_step
from roa_gym.tasks import load_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="an SB3 SAC-DrQ zip with its critic")
    ap.add_argument("--thetas", type=float, nargs="+", default=[-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6])
    ap.add_argument("--starts", type=float, nargs="+", default=[0.3, 0.3, -0.3, -0.3, 0.0, 0.0, 0.9, -0.9],
                    help="closed-loop starts, as theta theta_dot pairs")
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--resets", type=int, default=0, help="also run this many of the env's resets, [-1, 1]^2")
    ap.add_argument("--seed", type=int, default=0, help="seed of the --resets draws")
    ap.add_argument("--q-grid", type=int, default=0, metavar="K",
                    help="also print the critic's Q at each theta for K torques across the action range: how much "
                         "the critic tells the actions apart")
    ap.add_argument("--lqr", type=float, nargs=3, metavar=("HOLD", "GAMMA", "COST"), default=None,
                    help="also print the discounted LQR gain of the linearised plant for actions held HOLD steps, "
                         "discount GAMMA per decision and the state cost scaled by COST: the gain an exact critic "
                         "would lead the actor to (unsaturated), against gravity's m g l")
    a = ap.parse_args()
    if a.lqr is not None:
        lqr_gain(int(a.lqr[0]), a.lqr[1], a.lqr[2])
    torch.set_num_threads(1)
    from stable_baselines3 import SAC

    model = SAC.load(a.checkpoint, device="cpu")
    task = load_task("pendulum-yin-pixels")
    env = task.make_env()
    p = YIN_PARAMS
    u_max = float(env.action_space.high[0])
    learned = model.log_ent_coef is not None
    alpha = torch.exp(model.log_ent_coef.detach()) if learned else model.ent_coef_tensor
    print(f"entropy coefficient {float(alpha):.3f} ({'learned' if learned else 'fixed'})")
    print("theta (rad) | torque | std | Q | holding torque")
    for th in a.thetas:
        obs, _ = env.reset(options={"state": np.array([th, 0.0])})
        o = torch.as_tensor(obs.transpose(2, 0, 1)[None]).float()  # SB3 stores images channel-first
        with torch.no_grad():
            mean, log_std, _ = model.policy.actor.get_action_dist_params(o)
            q = torch.cat(model.policy.critic(o, torch.tanh(mean)), 1).mean()
        hold = -p["m"] * p["g"] * p["l"] * math.sin(th)
        print(f"{th:+.2f} | {u_max * torch.tanh(mean).item():+.3f} | {log_std.exp().item():.3f} | {q.item():.2f} | "
              f"{hold:+.3f}")
    if a.q_grid > 1:
        acts = torch.linspace(-1, 1, a.q_grid)[:, None]
        print("Q(theta at rest, torque): torques " + " ".join(f"{u_max * float(u):+.2f}" for u in acts[:, 0]))
        for th in a.thetas:
            obs, _ = env.reset(options={"state": np.array([th, 0.0])})
            o = torch.as_tensor(obs.transpose(2, 0, 1)[None]).float().repeat(a.q_grid, 1, 1, 1)
            with torch.no_grad():
                q = torch.cat(model.policy.critic(o, acts), 1).mean(1)
            row = " ".join(f"{float(v):.2f}" for v in q)
            print(f"{th:+.2f} | {row} | spread {float(q.max() - q.min()):.2f}")
    print(f"closed loop, T = {a.horizon}: start -> (theta wrapped to [-pi, pi), theta_dot)")
    starts = np.asarray(a.starts, float).reshape(-1, 2)
    for x0 in starts:
        obs, _ = env.reset(options={"state": x0})
        for _ in range(a.horizon):
            act, _ = model.predict(obs.transpose(2, 0, 1)[None], deterministic=True)
            obs, *_ = env.step(act[0])
        th, thd = env.get_wrapper_attr("get_state")()
        print(f"({x0[0]:+.2f}, {x0[1]:+.2f}) -> ({(th + math.pi) % (2 * math.pi) - math.pi:+.3f}, {thd:+.3f})")
    env.close()
    if a.resets > 0:
        recovered(model, task, a.resets, a.horizon, a.seed)


def lqr_gain(hold: int, gamma: float, cost: float) -> None:
    """The discounted LQR of the Yin plant linearised at upright, on the training reward
    ``-(cost (theta^2 + 0.1 theta_dot^2) + 0.001 u^2)`` per step, each action held ``hold`` steps."""
    import scipy.linalg

    p = YIN_PARAMS

    def held(x, u):  # the plant itself (roa_gym.systems.yin_plant_step), the action held ``hold`` steps
        x = np.asarray(x, float)
        for _ in range(hold):
            x = yin_plant_step(x, np.array([u]))
        return x

    eps = 1e-6  # central differences at upright: the linearisation of the plant as the env steps it
    Ah = np.stack([(held(eps * e, 0.0) - held(-eps * e, 0.0)) / (2 * eps) for e in np.eye(2)], axis=1)
    Bh = ((held(np.zeros(2), eps) - held(np.zeros(2), -eps)) / (2 * eps))[:, None]
    Q, R = cost * hold * np.diag([1.0, 0.1]), np.array([[0.001 * hold]])
    As, Bs = math.sqrt(gamma) * Ah, math.sqrt(gamma) * Bh  # discounting = LQR of the sqrt(gamma)-scaled system
    P = scipy.linalg.solve_discrete_are(As, Bs, Q, R)
    K = -np.linalg.solve(R + Bs.T @ P @ Bs, Bs.T @ P @ As)
    rho = np.abs(np.linalg.eigvals(Ah + Bh @ K)).max()
    print(f"discounted LQR (hold {hold}, gamma {gamma} per decision, state cost x{cost:g}): u = {K[0, 0]:.2f} theta "
          f"{K[0, 1]:+.2f} theta_dot (gain {-K[0, 0]:.2f} N m/rad against gravity's m g l = "
          f"{p['m'] * p['g'] * p['l']:.2f}); closed-loop largest |eigenvalue| {rho:.3f} per decision")


def recovered(model, task, n: int, horizon: int, seed: int) -> None:
    """Run n of the env's resets in lockstep; print how many end within delta of x_e, and where the others end."""
    x0s = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 2))
    envs = [task.make_env() for _ in range(n)]
    obs = [e.reset(options={"state": x})[0] for e, x in zip(envs, x0s)]
    for _ in range(horizon):
        act, _ = model.predict(np.stack([o.transpose(2, 0, 1) for o in obs]), deterministic=True)
        obs = [e.step(u)[0] for e, u in zip(envs, act)]
    ends = np.array([e.get_wrapper_attr("get_state")() for e in envs], float)
    ends[:, 0] = (ends[:, 0] + math.pi) % (2 * math.pi) - math.pi
    dist = np.linalg.norm(ends, axis=1)
    ok = dist <= task.spec.delta
    print(f"the env's resets: {int(ok.sum())} of {n} end within delta = {task.spec.delta} of x_e after T = {horizon} "
          f"(median end |theta| {np.median(np.abs(ends[:, 0])):.3f} rad)")
    for x, end in zip(x0s[~ok], ends[~ok]):
        print(f"  not recovered: ({x[0]:+.2f}, {x[1]:+.2f}) -> ({end[0]:+.3f}, {end[1]:+.3f})")
    for e in envs:
        e.close()


if __name__ == "__main__":
    main()
