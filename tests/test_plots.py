"""Figures are written as PNGs and read back: expected size, not blank; the slice's grid truth agrees
with the estimate it is drawn beside."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from roa_gym import plots
from roa_gym.leaderboard import Leaderboard
from roa_gym.search import estimate_roa

ROOT = Path(__file__).resolve().parents[1]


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
    assert_png(out, (840, 420))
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
    assert [plots.coordinate_unit(cart, i) for i in range(4)] == ["m", "rad", "m/s", "rad/s"]  # the spec's units
    assert plots.coordinate_label(cart, 0) == "cart_x [m]"
    cart = cart.replace(units=None)  # a spec without units: angles and their rates derived, the rest unknown
    assert [plots.coordinate_unit(cart, i) for i in range(4)] == [None, "rad", None, "rad/s"]
    cubic = get_spec("roa_gym/Cubic-v0")
    assert plots.coordinate_label(cubic, 0) == "x0"  # unitless: the name alone
    assert plots.coordinate_label(cart, 0, units={"cart_x": "m"}) == "cart_x [m]"
    assert plots.coordinate_label(cart, 2, units=("m", "rad", "m/s", "rad/s")) == "cart_x_dot [m/s]"


def _leaderboard_rows():
    """Three pendulum agents over three settings, plus one on the Yin task: sac's l2 rows at the cap with no
    counterexample (r_hi inf), a2c's with check failures and flags, brackets 0.2% wide."""
    rows = []
    for i, (agent, ret) in enumerate([("sac", -150.0), ("ppo", -152.0), ("a2c", -170.0)]):
        for norm, T in (("2", 60), ("inf", 60), ("2", 100)):
            capped = agent == "sac" and norm == "2"
            r = 1.0 if capped else 0.3 + 0.1 * i + (0.2 if T == 100 else 0)
            rows.append({"agent": agent, "algo": agent.upper(), "env": "Pendulum-v1", "task": "pendulum-v1",
                         "agent_sha256": f"{i:064x}", "norm": norm, "T": T, "delta": 0.05, "radius": r, "r_lo": r,
                         "r_hi": float("inf") if capped else r * 1.002, "r_max": 1.0, "at_cap": capped,
                         "mean_return": ret, "std_return": 20.0, "seed": 0, "grad": "autodiff", "check_n": 200,
                         "check_failures": 3 if agent == "a2c" else 0,
                         "flags": "check-failures;probes-beat-gradients" if agent == "a2c" else ""})
    rows.append({"agent": "yin", "algo": "TorchScript", "env": "roa_gym/YinPendulum-v0", "task": "pendulum-yin-state",
                 "agent_sha256": f"{9:064x}", "norm": "2", "T": 500, "delta": 0.1, "radius": 1.157, "r_lo": 1.157,
                 "r_hi": 1.159, "r_max": np.pi, "at_cap": False, "mean_return": -18.0, "std_return": 14.0, "seed": 0,
                 "grad": "autodiff", "check_n": 200, "check_failures": 0, "flags": "invariant-set-found"})
    return rows


@pytest.mark.slow
def test_leaderboard_figures(tmp_path, monkeypatch):
    from matplotlib.patches import FancyArrowPatch

    import roa_gym.leaderboard

    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert(_leaderboard_rows())
    # the figures Leaderboard.plot draws and saves, kept to inspect (the real plot_leaderboard, asked for its
    # figures too: one drawing of the two figures, not a second one of the same frame to look at)
    drawn = []

    def keep_figures(df, outdir, **kw):
        paths, figs = plots.plot_leaderboard(df, outdir, **kw, return_figures=True)
        drawn.append(figs)
        return paths

    monkeypatch.setattr(roa_gym.leaderboard, "plot_leaderboard", keep_figures)
    paths = lb.plot(tmp_path / "figs", prefix="t")
    assert [p.name for p in paths] == ["t-radius.png", "t-radius-vs-return.png"]
    ((bars, scatter),) = drawn
    for p, fig in zip(paths, (bars, scatter)):
        w, h = (fig.get_size_inches() * plots.DPI).round().astype(int)
        assert_png(p, (w, h))

    # -- bars: one panel per setting; brackets visible, inf r_hi as an arrow, failures and flags marked, unit
    axes = [ax for ax in bars.axes if ax.get_title()]
    assert len(axes) == 4
    for ax in axes:
        left, right = ax.get_xlim()
        labels = [t.get_text() for t in ax.get_yticklabels()]
        brackets = [ln for ln in ax.lines if ln.get_gid() == "bracket"]
        arrows = [p for p in ax.patches if isinstance(p, FancyArrowPatch) and p.get_gid() == "r_hi-inf"]
        n_inf = int(sum(ax.get_title().startswith("pendulum-v1  l2") and a == "sac" for a in labels))
        assert len(arrows) == n_inf and len(brackets) == len(labels) - n_inf
        for ln in brackets:  # a bracket 0.2% of the radius wide is drawn at least the minimum width
            assert np.ptp(ln.get_xdata()) >= plots.MIN_BRACKET_FRAC * (right - left) - 1e-12
        if n_inf:  # the arrow runs to the axis' end, over the band beyond r_max
            assert max(v[0] for v in arrows[0].get_path().vertices) > 0  # drawn
            assert any(p.get_gid() == "cap-band" for p in ax.patches)
        notes = {t.get_text().split()[0]: t for t in ax.texts if t.get_gid() == "bar-note"}
        assert len(notes) == len(labels)
        if "pendulum-v1" in ax.get_title():
            assert ax.get_xlabel() == ("ROA radius (fraction of the task box's half-range; r = 1 reaches theta +-3.14 "
                                       "rad, theta_dot +-8 rad/s)")
            a2c = [t for t in ax.texts if t.get_gid() == "bar-note" and "check" in t.get_text()]
            assert len(a2c) == 1 and "3/200 fail" in a2c[0].get_text() and "C,P" in a2c[0].get_text()
            assert a2c[0].get_color() == "#b00020"
        else:
            assert ax.get_xlabel().startswith("ROA radius (state units, C = I")
    legend_text = " ".join(t.get_text() for lg in bars.legends for t in lg.get_texts())
    for f in ("C: check-failures", "P: probes-beat-gradients", "I: invariant-set-found", "r_hi = inf"):
        assert f in legend_text

    # -- radius vs return: a panel per task, legend outside every panel, every agent visible and labelled
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    renderer = FigureCanvasAgg(scatter).get_renderer()  # the figure is closed once saved: a canvas to measure on
    scatter.draw(renderer)
    axes = [ax for ax in scatter.axes if ax.get_visible()]
    assert [ax.get_title().split("\n")[0] for ax in axes] == ["pendulum-v1", "pendulum-yin-state"]
    (legend,) = scatter.legends
    lbox = legend.get_window_extent(renderer)
    for ax in axes:
        assert not lbox.overlaps(ax.get_window_extent(renderer))
    labels = [t.get_text() for t in legend.get_texts()]
    assert {"sac", "ppo", "a2c", "yin"} <= set(labels)
    ax = axes[0]
    pts = [ln for ln in ax.lines if str(ln.get_gid()).startswith("point:")]
    assert len(pts) == 9
    xy = np.array([ln.get_transform().transform(np.c_[ln.get_xdata(), ln.get_ydata()])[0] for ln in pts])
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert dist.min() > 5.0  # pixels: the two capped sac points (and a2c's equal radii) do not hide each other
    band = [p for p in ax.patches if p.get_gid() == "cap-band"]
    assert len(band) == 1 and band[0].get_y() == pytest.approx(1.0)  # the cap r_max drawn as a band
    # the return's std as error bars on the points: each horizontal bar is mean +/- std, well inside the axis
    from matplotlib.container import ErrorbarContainer

    bars_ = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars_) == 9 and all(c.has_xerr and c.has_yerr for c in bars_)
    spans = [np.ptp(np.asarray(c.lines[2][0].get_segments()[0])[:, 0]) for c in bars_]  # lines[2][0]: the xerr
    assert np.allclose(spans, 40.0) and 40.0 < 0.8 * np.ptp(ax.get_xlim())
    assert "fraction of the task box's half-range" in " ".join(ax.get_ylabel().split())
    # every y label fits inside the figure (a long unit is wrapped, not clipped at the figure's edge)
    fig_box = scatter.bbox
    for a in axes:
        box = a.yaxis.label.get_window_extent(renderer)
        assert box.y0 >= fig_box.y0 - 0.5 and box.y1 <= fig_box.y1 + 0.5 and box.x0 >= fig_box.x0 - 0.5, box
    # the yin panel's points lie far below its r_max and none at it: a plain linear axis up to the data, r_max named
    # in the title (no band, no broken axis); pendulum-v1's capped points keep the band
    yin_ax = axes[1]
    assert "r_max = 3.14" in yin_ax.get_title() and yin_ax.get_yscale() == "linear"
    assert not any(p.get_gid() == "cap-band" for p in yin_ax.patches) and yin_ax.get_ylim()[1] < 3.0
    assert not any(ln.get_gid() == "axis-break" for a in axes for ln in a.lines)

    with pytest.raises(ValueError, match="expected a leaderboard with at least one row"):
        Leaderboard(tmp_path / "empty.csv").plot(tmp_path / "figs")


def test_radius_unit_of_a_custom_scale_or_an_unknown_task():
    assert plots.radius_unit("pendulum-v1", ["spec"]) == ("fraction of the task box's half-range; r = 1 reaches "
                                                          "theta +-3.14 rad, theta_dot +-8 rad/s")
    assert plots.radius_unit("pendulum-v1", ["1;0.5"]) == "C-scaled units"
    assert plots.radius_unit("no-such-task", ["spec"]) == "C-scaled units"
    assert plots.radius_unit("pendulum-yin-state") == "state units, C = I: rad, rad/s"


@pytest.mark.slow
def test_convergence_for_any_task_and_agent(tmp_path):
    # a black box (the zoo PPO through real Pendulum-v1 env copies, fd-forward), not a built-in system: curves at
    # the spec's T/4, T/2, T by default, and the same two updates from the same starts
    from roa_gym import load_policy, load_task
    from roa_gym.rollout import GymClosedLoop

    task = load_task("pendulum-v1")
    loop = GymClosedLoop(task, load_policy(str(ROOT / "agents/rl-zoo/ppo/Pendulum-v1_1"), env=task), n_envs=8)
    out = tmp_path / "conv.png"
    _, data = plots.plot_convergence(out, loop=loop, grad="fd-forward", r=0.5, steps=3, system="ppo on pendulum-v1")
    assert_png(out, (840, 420))
    T = task.spec.horizon
    assert {T_ for _, T_ in data["curves"]} == {T // 4, T // 2, T} and data["grad"] == "fd-forward"
    for c in data["curves"].values():
        assert len(c) == 4 and np.all(np.diff(c) >= 0)
    with pytest.raises(ValueError, match="expected the attack radius r"):
        plots.convergence_curves(loop=loop, grad="fd-forward")


def test_radius_vs_return_marks_a_squeezed_gap_as_a_break(tmp_path):
    """Capped points far above the rest: the gap between them is squeezed and the axis shows break marks."""
    lb = Leaderboard(tmp_path / "lb.csv")
    lb.upsert(_leaderboard_rows())
    df = lb.to_frame()
    low = (df["task"] == "pendulum-v1") & (df["agent"] != "sac")
    for c in ("radius", "r_lo", "r_hi"):
        df.loc[low, c] = df.loc[low, c] * 0.25  # at most 0.09: far below the cap r_max = 1 of sac's l2 rows
    _, (_, scatter) = plots.plot_leaderboard(df, tmp_path / "figs", prefix="t", return_figures=True)
    ax = [a for a in scatter.axes if a.get_visible() and a.get_title().startswith("pendulum-v1")][0]
    assert ax.get_yscale() == "function"
    assert len([ln for ln in ax.lines if ln.get_gid() == "axis-break"]) == 2  # both spines
    assert any(p.get_gid() == "cap-band" for p in ax.patches)


class _CellLoop:
    """A stand-in closed loop on the Yin pendulum's spec: x0 fails where theta > 0.4 or theta_dot < -1.3."""

    def __init__(self):
        from roa_gym.systems import yin_pendulum_loop

        self.spec = yin_pendulum_loop().spec

    def simulate(self, x0, T, delta=None, tail_from=None, criterion=None):
        from types import SimpleNamespace

        failed = (x0[:, 0] > 0.4) | (x0[:, 1] < -1.3)
        return SimpleNamespace(failed=failed, loss=failed.astype(float))


def test_grid_ball_meets_no_failing_cell():
    """The largest ball in the grid truth is inscribed in the drawn cells: no point of its outline lies inside a
    failing cell (the rectangle half a grid step to each side of a failing grid point), and it touches one."""
    loop = _CellLoop()
    for p, res in ((2, 5), (2, 11), ("inf", 7), (1, 9)):
        grid = plots.roa_slice_grid(loop, horizon=10, delta=0.1, extent=[(-2, 2), (-3, 3)], resolution=res, p=p)
        h = np.array([grid.u[1] - grid.u[0], grid.v[1] - grid.v[0]]) / 2
        centres = np.c_[np.meshgrid(grid.u, grid.v)[0][grid.failed], np.meshgrid(grid.u, grid.v)[1][grid.failed]]
        point_r = float(grid.cnorm[grid.failed].min())
        assert 0 < grid.r_inscribed <= point_r
        for scale, inside_any in ((1 - 1e-6, False), (1 + 1e-3, True)):
            xs, ys = plots.slice_outline(loop.spec, None, p, scale * grid.r_inscribed, (0, 1), k=4001)
            d = np.abs(np.c_[xs, ys][:, None, :] - centres[None])
            inside = np.all(d < h - 1e-12, axis=2).any()
            assert inside == inside_any, (p, res, scale)


def test_view_exit_of_a_path():
    xs, ys = np.array([0.0, 0.5, 0.5, 3.0]), np.array([0.0, 0.5, 0.9, 0.9])
    assert plots.view_exit(xs, ys, (-1, 1), (-1, 1)) == pytest.approx((1.0, 0.9))
    assert plots.view_exit(xs[:3], ys[:3], (-1, 1), (-1, 1)) is None
    assert plots.view_exit(np.array([0.0, np.nan, 0.0, 0.0]), np.array([0.0, np.nan, 0.5, 2.0]),
                           (-1, 1), (-1, 1)) == pytest.approx((0.0, 1.0))


def test_cubic_figure_draws_no_line_across_a_missing_n(tmp_path):
    """A sweep over n = 2, 5, 10 and one long run at n = 500: the line joins the sweep's points only."""
    summary = [{"n": n, "mode": mode, "ratio_mean": 1.0, "ratio_std": 0.01, "cpu_median_s": 0.1 * n}
               for mode in ("fd-forward", "autodiff") for n in (2, 5, 10)]
    summary.append({"n": 500, "mode": "autodiff", "ratio_mean": 0.99, "ratio_std": 0.0, "cpu_median_s": 30.0})
    out = plots.plot_cubic(summary, tmp_path / "cubic.png", horizon=100, delta=0.01, joined=[2, 5, 10],
                           note="quick budget: n = 2, 5, 10, 500")
    assert out.is_file()
    import matplotlib.pyplot as plt

    fig = plt.figure()  # plot_cubic closes its figure: draw again on the same summary to inspect the lines
    plt.close(fig)
    a1, a2 = plt.subplots(1, 2)[1]
    plots._cubic_lines(a1, a2, summary, {2, 5, 10})
    for ax in (a1, a2):
        for ln in ax.lines:
            x = np.asarray(ln.get_xdata(), float)
            if len(x) > 1 and ln.get_linestyle() not in ("None", "none", ""):
                assert x.max() < 100, x  # no segment reaches the lone n = 500 point
    plt.close("all")
