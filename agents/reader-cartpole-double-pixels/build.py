"""Build the two-pole pixel agent that reads the poles off its frames and acts with the positions LQR.

Run from the repository root: ``python agents/reader-cartpole-double-pixels/build.py`` (about 4 minutes on 2
cores). It writes ``model.pt`` and ``agent.toml`` here.

The agent acts on ``cartpole-double-pixels-fine``'s observation, the last 3 frames (84 x 84 RGB, each rendered at 3x
and area-averaged), and on nothing else. It is one TorchScript module of two parts:

1. **A reader of each frame**, fitted here to frames the task renders: the cart position and the sine of each
   pole's angle from the vertical, ``read(f) = sum_i alpha_i exp(-||z(f) - c_i||^2 / h) + y_mean`` (a Gaussian
   RBF network), where ``z(f) = P (f[mask] - mu)`` projects the frame's varying pixel values (those that change
   over the fitted states) on their first ``K`` principal components. The centres ``c_i`` are the projections of
   the fitted frames (stored as float16, with ``alpha`` solved for the stored centres), so this is kernel ridge
   regression; its width and regularisation are chosen on held-out frames.
2. **The positions LQR** of ``agents/lqr-cartpole-double-positions/build.py``, ``u = clip(L y, -1, 1)`` on the 9
   reads of the 3 frames (oldest first), designed for i.i.d. read errors of std ``--read-noise``: 0.003 gives
   ``agents/lqr-cartpole-double-positions-robust``'s gain. The reader's own rms error, measured here, is about
   0.0006-0.0012 (``agent.toml``'s training table); designs for 0.0008-0.005 jitter about x_e alike (the loss from
   x_e over steps 40-250 has a median of 0.0065-0.0078), since the reads' errors jump where the frames' edges cross
   subpixel boundaries; 0.003 keeps the controller an existing bundle's.

The fitted states are at rest (frames show positions only; MuJoCo's renders have no motion blur), half drawn from a
wide box around x_e (cart +/- 0.3 m, each hinge +/- 0.12 rad) for the region the loop visits, half from a near box
(+/- 0.1 m, +/- 0.04 rad) where settling needs the finest reads. Outside the wide box the reader extrapolates.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from roa_gym.bundles import save_bundle  # noqa: E402
from roa_gym.tasks import load_task  # noqa: E402
from roa_gym.train import policy_return  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TASK = "cartpole-double-pixels-fine"
BOXES = {"wide": (0.3, 0.12, 0.12), "near": (0.1, 0.04, 0.04)}  # cart (m), hinge 1, hinge 2 (rad): +/- these
K = 32  # principal components of a frame
WIDTHS = (0.3, 1.0)  # the kernel's width h, as multiples of the fitted centres' median squared distance
LAMS = (3e-5, 1e-4, 3e-4)  # its ridge regularisation


def reads_of(states: np.ndarray) -> np.ndarray:
    """What the reader reads: cart position and the sine of each pole's angle from the vertical."""
    a1, a2 = states[:, 1], states[:, 1] + states[:, 2]
    return np.stack([states[:, 0], np.sin(a1), np.sin(a2)], 1)


def render(task, states: np.ndarray) -> np.ndarray:
    """The task's newest frame at each state (at rest), (N, 84, 84, 3) uint8."""
    env = task.make_env()
    out = []
    for x in states:
        obs, _ = env.reset(options={"state": x})
        out.append(np.asarray(obs)[:, :, -3:])
    env.close()
    return np.stack(out)


def draw_states(n_wide: int, n_near: int, n_dims: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros((n_wide + n_near, n_dims))
    x[:n_wide, :3] = rng.uniform(-1, 1, (n_wide, 3)) * np.asarray(BOXES["wide"])
    x[n_wide:, :3] = rng.uniform(-1, 1, (n_near, 3)) * np.asarray(BOXES["near"])
    return x[rng.permutation(len(x))]


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum((a ** 2).sum(1)[:, None] + (b ** 2).sum(1)[None] - 2 * a @ b.T, 0.0)


def fit_reader(frames: np.ndarray, y: np.ndarray, test_frames: np.ndarray, y_test: np.ndarray) -> dict:
    """The reader's arrays, with its rms error per read on the test frames (width, lam chosen there)."""
    X = frames.reshape(len(frames), -1).astype(np.float64) / 255.0
    Xt = test_frames.reshape(len(test_frames), -1).astype(np.float64) / 255.0
    mask = np.flatnonzero(X.max(0) - X.min(0) > 1 / 255)
    mu = X[:, mask].mean(0).astype(np.float32).astype(np.float64)
    A = X[:, mask] - mu
    _, _, Vt = np.linalg.svd(A[:2000], full_matrices=False)
    P = Vt[:K].astype(np.float16).astype(np.float64)  # stored as float16; the centres are of the stored P
    C = (A @ P.T).astype(np.float16).astype(np.float64)
    Zt = (Xt[:, mask] - mu) @ P.T
    ym = y.mean(0)
    d2, d2t = _sqdist(C, C), _sqdist(Zt, C)
    med = float(np.median(d2))
    best: dict = {}
    for w in WIDTHS:
        G, Gt = np.exp(-d2 / (w * med)), np.exp(-d2t / (w * med))
        for lam in LAMS:
            alpha = np.linalg.solve(G + lam * np.eye(len(C)), y - ym)
            rms = np.sqrt(((Gt @ alpha + ym - y_test) ** 2).mean(0))
            if not best or rms.sum() < best["rms"].sum():
                best = {"rms": rms, "width": w, "lam": lam, "alpha": alpha, "h": w * med}
    return {"mask": mask, "mu": mu, "P": P, "C": C, "ym": ym, **best}


class FrameReaderLQR(torch.nn.Module):
    """``u = L (read(f_1), read(f_2), read(f_3))`` for a (B, 84, 84, 9) batch of 3 stacked frames -> (B, 1)."""

    def __init__(self, r: dict, L: np.ndarray) -> None:
        super().__init__()
        self.h = float(r["h"])
        self.register_buffer("mask", torch.as_tensor(r["mask"], dtype=torch.int64))
        self.register_buffer("mu", torch.as_tensor(r["mu"], dtype=torch.float32))
        self.register_buffer("P", torch.as_tensor(r["P"], dtype=torch.float16))
        self.register_buffer("C", torch.as_tensor(r["C"], dtype=torch.float16))
        self.register_buffer("alpha", torch.as_tensor(r["alpha"], dtype=torch.float64))
        self.register_buffer("ym", torch.as_tensor(r["ym"], dtype=torch.float64))
        self.register_buffer("L", torch.as_tensor(L, dtype=torch.float64))

    def read(self, obs: torch.Tensor) -> torch.Tensor:
        """The 9 reads (cart, sin 1, sin 2 of each frame, oldest first), (B, 9)."""
        x = obs.to(torch.float64) / 255.0
        P, C, mu = self.P.to(torch.float64), self.C.to(torch.float64), self.mu.to(torch.float64)
        csq = (C ** 2).sum(1)
        out = []
        for j in range(3):
            f = x[..., 3 * j:3 * j + 3].reshape(x.shape[0], -1)[:, self.mask]
            z = (f - mu) @ P.T
            d2 = ((z ** 2).sum(1, keepdim=True) + csq[None] - 2 * z @ C.T).clamp_min(0.0)
            out.append(torch.exp(-d2 / self.h) @ self.alpha + self.ym)
        return torch.cat(out, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.read(obs) @ self.L.T


def _positions_lqr():
    spec = importlib.util.spec_from_file_location("lqr_build", ROOT / "agents" / "lqr-cartpole-double-positions"
                                                  / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wide", type=int, default=4000, help="fitted states drawn from the wide box")
    ap.add_argument("--near", type=int, default=4000, help="fitted states drawn from the near box")
    ap.add_argument("--test", type=int, default=1000, help="held-out states (half of each box)")
    ap.add_argument("--read-noise", type=float, default=0.003,
                    help="the LQR's design read-error std (0.003: agents/lqr-cartpole-double-positions-robust's gain)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=HERE, help="the bundle's folder (default: this one)")
    ap.add_argument("--name", default="reader-cartpole-double-pixels", help="the bundle's name")
    args = ap.parse_args(argv)
    if min(args.wide, args.near, args.test) < 1:
        ap.error(f"expected --wide, --near and --test >= 1, actual values: {args.wide}, {args.near}, {args.test}")
    t0 = time.perf_counter()
    task = load_task(TASK)
    n = task.spec.n
    x_fit = draw_states(args.wide, args.near, n, args.seed)
    x_test = draw_states(args.test // 2, args.test - args.test // 2, n, args.seed + 1)
    reader = fit_reader(render(task, x_fit), reads_of(x_fit), render(task, x_test), reads_of(x_test))
    lqr = _positions_lqr()
    L, rho = lqr.design(args.read_noise)
    module = torch.jit.script(FrameReaderLQR(reader, L).eval())
    env = task.make_env()
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    rms = ", ".join(f"{v:.5f}" for v in reader["rms"])
    command = "python agents/reader-cartpole-double-pixels/build.py" + (
        f" --out {args.out} --name {args.name}" if args.out != HERE else "")
    r = task.render
    kw = dict(task=task.name, env_id=task.env_id, name=args.name, obs_mode="pixels", channel_order="hwc",
              observation_space=obs_space, action_space=act_space, postprocess="clip",
              training={"command": command, "steps": 0, "action_repeat": task.action_repeat,
                        "fitted_frames": len(x_fit), "seed": args.seed,
                        "path": f"a Gaussian RBF reader of each frame's cart position and pole sines (kernel ridge "
                                f"on the frames' first {K} principal components; {len(x_fit)} frames at rest, width "
                                f"{reader['width']:g} x the median squared distance, lambda {reader['lam']:g}; rms "
                                f"error on {len(x_test)} held-out frames: {rms}) and the positions LQR of "
                                f"agents/lqr-cartpole-double-positions/build.py designed for read errors of std "
                                f"{args.read_noise:g} (linear loop's spectral radius {rho:.4f}); its build.py",
                        "reader_rms": [float(v) for v in reader["rms"]], "read_noise": args.read_noise,
                        "task_pixels": {"width": r["width"], "height": r["height"], "camera_id": r["camera_id"],
                                        "frame_stack": task.frame_stack, "frame_pad": task.frame_pad,
                                        "shadowsize": r["shadowsize"], "supersample": r["supersample"]}},
              provenance={"source": "fitted and designed here (agents/reader-cartpole-double-pixels/build.py)"},
              overwrite=True)
    save_bundle(args.out, module, **kw)
    from roa_gym.policies import load_policy

    mean, std = policy_return(load_policy(args.out), task, n_episodes=10)
    save_bundle(args.out, module, evaluation={"mean_return": mean, "std_return": std, "episodes": 10,
                                          "protocol": "deterministic actions; the task env's default resets"}, **kw)
    print(f"reader rms {rms}; L = {np.round(L, 3).tolist()}, spectral radius {rho:.4f}; return {mean:.1f} +/- "
          f"{std:.1f}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
