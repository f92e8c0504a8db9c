"""Figures are written as PNGs and read back: expected size, not blank; the slice's grid truth agrees
with the estimate it is drawn beside."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import image as mpimg

from roa_gym import plots
from roa_gym.leaderboard import Leaderboard
from roa_gym.search import estimate_roa


def assert_png(path, size):
    """The PNG exists, has ``size`` = (width, height) pixels, and is not blank."""
    img = mpimg.imread(str(path))
    assert img.shape[1] == size[0] and img.shape[0] == size[1], img.shape
    rgb = img[..., :3]
    non_white = np.mean(np.any(rgb < 0.95, axis=-1))
    assert non_white > 0.05, f"figure looks blank: {non_white:.1%} non-white"
    colours = len(np.unique((rgb.reshape(-1, 3) * 255).astype(np.uint8), axis=0))
    assert colours > 20
    return img


@pytest.fixture(scope="module")
def yin():
    from roa_gym.systems import yin_pendulum_loop

    loop = yin_pendulum_loop()
    est = estimate_roa(loop, p=2, horizon=200, restarts=2, steps=10, rtol=0.01, n_check=0)
    return loop, est


def test_slice_figure_and_grid_truth_on_the_yin_pendulum(yin, tmp_path):
    loop, est = yin
    out = tmp_path / "slice.png"
    fig, grid = plots.plot_roa_slice(loop, est, out, resolution=61, figsize=(6.4, 5.6))
    assert_png(out, (640, 560))
    assert grid.failed.shape == (61, 61) and grid.n_rollouts == 61 * 61
    assert grid.failed.any() and not grid.failed.all()
    # the slice is a subset of the state space: its largest failure-free ball bounds the radius from
    # above, up to one grid cell; the grid point at the equilibrium converges
    cell = max(np.diff(grid.u)[0], np.diff(grid.v)[0])
    assert est.radius <= grid.r_inscribed + cell
    assert est.radius >= 0.7 * grid.r_inscribed  # and the attack is not far off on this 2-D system
    i, j = np.argmin(np.abs(grid.v)), np.argmin(np.abs(grid.u))
    assert not grid.failed[i, j]


def test_trajectories_torch_and_black_box_agree():
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    policy = load_policy("agents/rl-zoo/sac/Pendulum-v1_1", env=task.make_env())
    x0 = np.array([[0.5, 0.0], [-1.0, 2.0]])
    with GymClosedLoop(task, policy, n_envs=2) as gl:
        a = plots.trajectories(gl, x0, 30)
    b = plots.trajectories(task.torch_loop(policy), x0, 30)
    assert a.shape == b.shape == (2, 31, 2)
    assert np.allclose(task.spec.diff(a), task.spec.diff(b), atol=1e-3)


def test_slice_through_real_env_copies(tmp_path):
    """The grid truth from the black-box engine (gymnasium env copies) with a zoo agent."""
    from roa_gym.policies import load_policy
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.tasks import load_task

    task = load_task("pendulum-v1")
    policy = load_policy("agents/rl-zoo/a2c/Pendulum-v1_1", env=task.make_env())
    with GymClosedLoop(task, policy, n_envs=64) as loop:
        est = estimate_roa(loop, p=2, horizon=40, delta=0.05, grad="fd-forward", restarts=1, steps=2, rtol=0.1,
                           n_check=0)
        out = tmp_path / "slice-gym.png"
        _, grid = plots.plot_roa_slice(loop, est, out, resolution=15, n_traj=2)
    assert_png(out, (640, 560))
    torch_grid = plots.roa_slice_grid(task.torch_loop(policy), horizon=40, delta=0.05, resolution=15,
                                      extent=[(grid.u[0], grid.u[-1]), (grid.v[0], grid.v[-1])])
    assert np.mean(torch_grid.failed != grid.failed) < 0.05  # same map from the torch model, but for edge cells


def test_convergence_figure(tmp_path):
    out = tmp_path / "conv.png"
    _, data = plots.plot_convergence(out, system="yin", horizons=(50, 150), steps=6)
    assert_png(out, (720, 420))
    assert set(data["curves"]) == {("boundary", 50), ("pgd", 50), ("boundary", 150), ("pgd", 150)}
    for c in data["curves"].values():
        assert len(c) == 7 and np.all(np.diff(c) >= 0)  # best loss so far: non-decreasing
    # the boundary update jumps to the sphere's worst point: beyond delta after one step, at r=1.2 > radius
    assert data["curves"][("boundary", 150)][1] > data["delta"]
    assert data["curves"][("boundary", 150)][1] >= data["curves"][("pgd", 150)][1]


def _slice_lines(fig, gid):
    return [ln for ln in fig.axes[0].lines if ln.get_gid() == gid]


def _segments(xs, ys):
    """The NaN-separated pieces of a plotted path."""
    cut = np.isnan(xs) | np.isnan(ys)
    idx = np.nonzero(cut)[0]
    bounds = zip(np.r_[0, idx + 1], np.r_[idx, len(xs)])
    return [(xs[a:b], ys[a:b]) for a, b in bounds if b > a]


def test_wrapped_path_is_cut_at_the_seam_and_meets_itself_there():
    from roa_gym.specs import StateSpec

    spec = StateSpec(names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,), low=(-np.pi, -8.0),
                     high=(np.pi, 8.0))
    th = np.linspace(2.5, 4.0 + 2 * np.pi, 40)  # twice over the seam at +pi, unwrapped as an env reports it
    xs, ys = plots._wrapped_path(spec, np.stack([th, np.linspace(1.0, -1.0, 40)], 1), (0, 1))
    segs = _segments(xs, ys)
    assert len(segs) == 3
    for sx, _ in segs:
        assert np.all(np.abs(np.diff(sx)) < np.pi) and np.all(np.abs(sx) <= np.pi + 1e-12)
    for (ax_, ay), (bx, by) in zip(segs, segs[1:]):  # each piece ends on one edge, the next starts on the other
        assert ax_[-1] == pytest.approx(np.pi) and bx[0] == pytest.approx(-np.pi)
        assert ay[-1] == pytest.approx(by[0])  # at the same height: continuous on the cylinder
    # a non-angle coordinate moving fast is not cut (only periodic coordinates wrap)
    xs, ys = plots._wrapped_path(spec, np.array([[0.1, -7.0], [0.2, 7.0], [0.1, -7.0]]), (0, 1))
    assert not np.isnan(xs).any() and list(ys) == [-7.0, 7.0, -7.0]


def test_slice_of_a_path_that_wraps_in_theta_and_units_on_the_axes(yin, tmp_path):
    """A real closed loop (the Yin pendulum) whose counterexample swings over theta = -pi: the drawn path is
    cut there into pieces that each stay on the plot, and the axes carry the angle's units."""
    import dataclasses

    loop, est = yin
    x0 = np.array([-2.0, -6.0])
    traj = plots.trajectories(loop, x0[None], est.horizon)[0]
    assert traj[:, 0].min() < -np.pi  # it does cross the seam
    fig, _ = plots.plot_roa_slice(loop, dataclasses.replace(est, counterexample=x0), tmp_path / "wrap.png",
                                  resolution=15, n_traj=1)
    assert_png(tmp_path / "wrap.png", (640, 560))
    (line,) = _slice_lines(fig, "counterexample-path")
    xs, ys = line.get_xdata(), line.get_ydata()
    segs = _segments(xs, ys)
    assert len(segs) >= 2
    for sx, _ in segs:
        assert np.max(np.abs(np.diff(sx))) < np.pi  # no line across the plot
    ends = [(s[0][-1], s[1][-1]) for s in segs[:-1]]
    starts = [(s[0][0], s[1][0]) for s in segs[1:]]
    for (xa, ya), (xb, yb) in zip(ends, starts):
        assert abs(xa) == pytest.approx(np.pi) and xb == pytest.approx(-xa) and ya == pytest.approx(yb)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "theta [rad]" and ax.get_ylabel() == "theta_dot [rad/s]"


def test_axis_units_from_the_spec_or_given():
    from roa_gym.specs import get_spec

    cart = get_spec("dm_control/cartpole-balance-v0")
    assert [plots.coordinate_unit(cart, i) for i in range(4)] == [None, "rad", None, "rad/s"]
    cubic = get_spec("roa_gym/Cubic-v0")
    assert plots.coordinate_label(cubic, 0) == "x0"  # not derivable: the name alone, no invented unit
    assert plots.coordinate_label(cart, 0, units={"cart_x": "m"}) == "cart_x [m]"
    assert plots.coordinate_label(cart, 2, units=("m", "rad", "m/s", "rad/s")) == "cart_x_dot [m/s]"


def test_leaderboard_figures(tmp_path):
    lb = Leaderboard(tmp_path / "lb.csv")
    rows = []
    for i, (agent, ret) in enumerate([("sac", -150.0), ("ppo", -180.0), ("a2c", -170.0)]):
        for norm, T in (("2", 60), ("inf", 60), ("2", 100)):
            r = 0.3 + 0.1 * i + (0.2 if T == 100 else 0)
            rows.append({"agent": agent, "algo": agent.upper(), "env": "Pendulum-v1", "task": "pendulum-v1",
                         "agent_sha256": f"{i:064x}", "norm": norm, "T": T, "delta": 0.05, "radius": r, "r_lo": r,
                         "r_hi": r * 1.01 if i else float("inf"), "r_max": 1.0, "mean_return": ret,
                         "std_return": 20.0, "seed": 0, "grad": "autodiff"})
    lb.upsert(rows)
    paths = lb.plot(tmp_path / "figs", prefix="t")
    assert [p.name for p in paths] == ["t-radius.png", "t-radius-vs-return.png"]
    img = assert_png(paths[0], (750, int(100 * (1.2 + 0.45 * 3 * 3 + 0.6))))
    assert img.shape[0] > img.shape[1] / 2
    assert_png(paths[1], (640, 440))
    with pytest.raises(ValueError, match="expected a leaderboard with at least one row"):
        Leaderboard(tmp_path / "empty.csv").plot(tmp_path / "figs")
