"""Figures: the ROA slice, the attack's convergence, and the leaderboard.

All figures are drawn with matplotlib's Agg backend (no display needed) and saved as PNG.

- :func:`plot_roa_slice`: on a 2-D slice through the equilibrium (the spec's ``slice_axes``, other
  coordinates at x_e), the dense-grid true (T, delta) ROA map, the estimated ball or ellipse in
  the C-metric, the largest such ball inside the grid truth, the counterexample, and a few
  trajectories from it and from inside the ball.
- :func:`plot_convergence`: loss against PGD iteration, for the boundary and the pgd update at
  several horizons T (the appendix comparison of Havens et al. 2022).
- :func:`plot_leaderboard`: seaborn figures of a leaderboard frame: the radius per agent with its
  [r_lo, r_hi] bracket, and radius against return.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.specs import norm, parse_norm

DPI = 100


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


# ---- ground truth on a slice ----------------------------------------------------------------
@dataclass(frozen=True)
class SliceGrid:
    """The dense-grid (T, delta) ROA map on a 2-D slice.

    Attributes:
        axes: the two state coordinates of the slice.
        u, v: 1-D grid values of the two slice coordinates (absolute coordinates).
        failed: (len(v), len(u)) bool, True where the initial state fails.
        loss: (len(v), len(u)) the loss there.
        cnorm: (len(v), len(u)) ``||C (x - x_e)||_p`` of each grid point.
        r_inscribed: the largest C-ball radius whose slice meets no failing grid cell (each grid
            point's cell is the rectangle half a grid step to each side, as the figure draws it), so
            the ball drawn on the grid truth crosses no failing cell. Up to grid resolution, an upper
            bound on the true radius (the slice is a subset).
        horizon, delta: the (T, delta) of the map.
        n_rollouts: rollouts spent.
    """

    axes: tuple[int, int]
    u: np.ndarray
    v: np.ndarray
    failed: np.ndarray
    loss: np.ndarray
    cnorm: np.ndarray
    r_inscribed: float
    horizon: int
    delta: float
    n_rollouts: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (arrays as nested lists; a diverged rollout's infinite loss stays a float)."""
        return {"axes": list(self.axes), "u": self.u.tolist(), "v": self.v.tolist(), "failed": self.failed.tolist(),
                "loss": self.loss.tolist(), "cnorm": self.cnorm.tolist(), "r_inscribed": float(self.r_inscribed),
                "horizon": int(self.horizon), "delta": float(self.delta), "n_rollouts": int(self.n_rollouts)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SliceGrid:
        """Inverse of :meth:`to_dict`."""
        return cls(axes=tuple(int(a) for a in d["axes"]), u=np.asarray(d["u"], float), v=np.asarray(d["v"], float),
                   failed=np.asarray(d["failed"], bool), loss=np.asarray(d["loss"], float),
                   cnorm=np.asarray(d["cnorm"], float), r_inscribed=float(d["r_inscribed"]),
                   horizon=int(d["horizon"]), delta=float(d["delta"]), n_rollouts=int(d["n_rollouts"]))


def slice_extent(spec: Any, axes: Sequence[int], radius: float | None = None, C: Any = None, p: Any = 2,
                 margin: float = 1.6) -> list[tuple[float, float]]:
    """Plot limits per slice axis: the admissible box, or ``margin`` times the ball's extent where
    the box is unbounded (or much larger than the ball)."""
    xe = spec.xe
    Cm = spec.check_C(C)
    Cinv = np.linalg.inv(Cm)
    q = {1: math.inf, 2: 2, math.inf: 1}[parse_norm(p)]
    out = []
    for a in axes:
        lo, hi = spec.low[a], spec.high[a]
        if a in spec.periodic:
            lo, hi = max(lo, xe[a] - math.pi), min(hi, xe[a] + math.pi)
        if radius is not None and radius > 0 and math.isfinite(radius):
            reach = radius * float(norm(Cinv[a], q))
            lo = max(lo, xe[a] - margin * reach) if math.isfinite(lo) else xe[a] - margin * reach
            hi = min(hi, xe[a] + margin * reach) if math.isfinite(hi) else xe[a] + margin * reach
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = xe[a] - 1.0, xe[a] + 1.0
        out.append((float(lo), float(hi)))
    return out


def roa_slice_grid(loop: Any, *, horizon: int | None = None, delta: float | None = None, axes: Sequence[int] | None
                   = None, extent: Sequence[tuple[float, float]] | None = None, resolution: int = 81, C: Any = None,
                   p: Any = 2, tail_from: int | None = None, batch: int = 4096, criterion: Any = None) -> SliceGrid:
    """Roll out a dense grid of initial states on a 2-D slice through x_e (other coordinates at x_e).

    Args:
        loop: any closed loop (``simulate`` in batches: torch model or real env copies).
        horizon, delta: the (T, delta) of the map (spec defaults).
        axes: the slice coordinates (the spec's ``slice_axes``).
        extent: ``[(lo, hi), (lo, hi)]`` per axis (default :func:`slice_extent` of the box).
        resolution: grid points per axis.
        C, p: the metric of ``cnorm`` and ``r_inscribed``.
        tail_from: tail loss, as in the estimator.
        batch: states per ``simulate`` call.
        criterion: a :class:`~roa_gym.criteria.Criterion` (replacing delta and tail_from), as the estimate's.
    """
    spec = loop.spec
    T = int(horizon or spec.horizon)
    dl = float(delta or spec.delta)
    axes = tuple(axes or spec.slice_axes)
    if len(axes) != 2 or axes[0] == axes[1]:
        raise ValueError(f"expected two distinct slice axes, actual value: {axes!r}")
    extent = list(extent or slice_extent(spec, axes))
    u = np.linspace(*extent[0], resolution)
    v = np.linspace(*extent[1], resolution)
    U, V = np.meshgrid(u, v)
    X = np.tile(spec.xe, (U.size, 1))
    X[:, axes[0]] = U.ravel()
    X[:, axes[1]] = V.ravel()
    failed = np.zeros(U.size, bool)
    loss = np.zeros(U.size)
    for s in range(0, U.size, batch):
        if criterion is not None and criterion.name == "survival":
            out = loop.simulate(X[s:s + batch], T, delta=dl, criterion=criterion)
        else:
            out = loop.simulate(X[s:s + batch], T, delta=dl, tail_from=tail_from if criterion is None else
                                criterion.tail_from)
        failed[s:s + batch] = out.failed
        loss[s:s + batch] = out.loss
    Cm = spec.check_C(C)
    cn = norm(spec.diff(X) @ Cm.T, parse_norm(p), axis=1)
    steps = (u[1] - u[0] if len(u) > 1 else 0.0, v[1] - v[0] if len(v) > 1 else 0.0)
    r_in = cell_free_radius(spec.diff(X[failed])[:, list(axes)], steps, Cm[:, list(axes)], p)
    return SliceGrid(axes=axes, u=u, v=v, failed=failed.reshape(U.shape), loss=loss.reshape(U.shape),
                     cnorm=cn.reshape(U.shape), r_inscribed=r_in, horizon=T, delta=dl, n_rollouts=int(U.size))


def cell_free_radius(centres: np.ndarray, steps: Sequence[float], C_axes: np.ndarray, p: Any = 2) -> float:
    """The largest r such that the C-ball ``{x : ||C (x - x_e)||_p <= r}`` meets none of the given grid cells.

    Each cell is the rectangle of half a grid step to each side of its centre (as ``pcolormesh`` draws it), in
    the two slice coordinates, the others at x_e. The radius is the smallest distance, in the C-metric, from x_e
    to any cell: 0 where a cell holds x_e, else the minimum over the cell's four edges of a convex function of
    the position along the edge (a golden-section search, to ~1e-12 of the edge's length), over the cells that
    can be nearest.

    Args:
        centres: (m, 2) the cells' centres minus x_e on the slice axes (periodic coordinates wrapped).
        steps: the grid steps (du, dv) on the two axes.
        C_axes: (n, 2) the columns of C of the slice axes.
        p: the norm.

    Returns:
        The radius (inf without cells).
    """
    if len(centres) == 0:
        return math.inf
    q = parse_norm(p)
    A = np.asarray(C_axes, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64)
    h = 0.5 * np.abs(np.asarray(steps, dtype=np.float64))
    if np.any(np.all(np.abs(c) <= h, axis=1)):
        return 0.0
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * h
    reach = float(norm(corners @ A.T, q, axis=1).max())  # no point of a cell is further from its centre
    upper = float(norm((c[:, None, :] + corners[None]) @ A.T, q, axis=2).min())  # a corner's distance bounds it
    c = c[norm(c @ A.T, q, axis=1) - reach <= upper + 1e-12]
    best = upper
    for k in range(4):
        a, b = c + corners[k], c + corners[(k + 1) % 4]
        lo, hi = np.zeros(len(c)), np.ones(len(c))
        g = (math.sqrt(5) - 1) / 2
        for _ in range(60):
            t1, t2 = hi - g * (hi - lo), lo + g * (hi - lo)
            f1 = norm((a + t1[:, None] * (b - a)) @ A.T, q, axis=1)
            f2 = norm((a + t2[:, None] * (b - a)) @ A.T, q, axis=1)
            left = f1 <= f2
            hi, lo = np.where(left, t2, hi), np.where(left, lo, t1)
        t = 0.5 * (lo + hi)
        best = min(best, float(norm((a + t[:, None] * (b - a)) @ A.T, q, axis=1).min()))
    return best


def slice_outline(spec: Any, C: Any, p: Any, r: float, axes: Sequence[int], k: int = 721) -> tuple[np.ndarray,
                                                                                                   np.ndarray]:
    """The boundary of the ball's slice ``{x : ||C (x - x_e)||_p <= r}``, the coordinates off ``axes`` at x_e, as
    ``(xs, ys)`` on the two slice axes: exact (each direction u from x_e reaches ``r / ||C_axes u||_p``), however
    coarse the grid beside it."""
    Ca = np.asarray(spec.check_C(C), dtype=np.float64)[:, list(axes)]
    ang = np.linspace(0.0, 2 * np.pi, k)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    t = r / norm(u @ Ca.T, parse_norm(p), axis=1)
    xe = np.asarray(spec.xe, dtype=np.float64)[list(axes)]
    return xe[0] + t * u[:, 0], xe[1] + t * u[:, 1]


def trajectories(loop: Any, x0: np.ndarray, horizon: int) -> np.ndarray:
    """States (B, T+1, n) of a batch of rollouts, from a torch closed loop (its ``step``) or a
    black-box one (its ``rollout(..., return_trajectories=True)``)."""
    x0 = np.atleast_2d(np.asarray(x0, dtype=np.float64))
    if hasattr(loop, "step") and hasattr(loop, "torch_loss"):
        import torch

        with torch.no_grad():
            x = torch.as_tensor(x0, dtype=loop.dtype)
            out = [x.numpy().copy()]
            for _ in range(horizon):
                x = loop.step(x)
                out.append(x.numpy().copy())
        return np.stack(out, axis=1)
    if hasattr(loop, "rollout"):
        res = loop.rollout(x0, horizon, return_trajectories=True)
        states = getattr(res, "states", None)
        if states is None and isinstance(res, dict):
            states = res["states"]
        if states is None and isinstance(res, tuple):
            states = res[0]
        return np.asarray(states, dtype=np.float64)
    raise TypeError(f"expected a closed loop with step/torch_loss or rollout(), actual type: {type(loop).__name__}")


def _wrapped_path(spec: Any, traj: np.ndarray, axes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Slice coordinates of a trajectory, angles wrapped into x_e +/- pi, split where it wraps.

    A step that crosses the seam at x_e +/- pi of a periodic coordinate is cut there: the path runs on
    to the edge (the other coordinate interpolated linearly along the step), breaks (a NaN row, which
    matplotlib draws as a gap), and resumes at the same point on the opposite edge. So no segment jumps
    across the plot, and the path stays continuous on the cylinder (or torus). Each step is taken the
    short way round (a step of more than pi in an angle is ambiguous in discrete time anyway).

    Returns:
        ``(xs, ys)``, with NaN rows between the segments.
    """
    axes = list(axes)
    d = spec.diff(np.asarray(traj, dtype=np.float64))[:, axes]
    per = [k for k, a in enumerate(axes) if a in spec.periodic]
    xe = spec.xe[axes]
    if not per or len(d) < 2:
        return xe[0] + d[:, 0], xe[1] + d[:, 1]
    steps = np.diff(d, axis=0)
    for k in per:
        steps[:, k] = np.mod(steps[:, k] + np.pi, 2 * np.pi) - np.pi  # the short way round
    two_pi = 2 * np.pi
    out = [d[0]]
    for i, step in enumerate(steps):
        a = d[i]
        cuts = []
        for k in per:
            b = a[k] + step[k]
            if step[k] != 0 and abs(b - d[i + 1, k]) > np.pi:  # the step leaves (-pi, pi]: it wraps
                edge = np.pi if step[k] > 0 else -np.pi
                cuts.append((float(np.clip((edge - a[k]) / step[k], 0.0, 1.0)), k, edge))
        shift = np.zeros(2)
        for t, k, edge in sorted(cuts):
            p = a + t * step + shift
            p[k] = edge
            out.append(p)
            out.append(np.full(2, np.nan))
            shift[k] -= math.copysign(two_pi, edge)
            q = p.copy()
            q[k] = -edge
            out.append(q)
        out.append(d[i + 1])
    pts = xe + np.asarray(out)
    return pts[:, 0], pts[:, 1]


def coordinate_unit(spec: Any, i: int, units: Any = None) -> str | None:
    """The unit of state coordinate ``i``, where it is known or can be derived, else None.

    In order: ``units`` (a sequence, one entry per coordinate, or a mapping from coordinate name),
    a ``units`` attribute of the spec where one carries it, then what the spec implies: a periodic
    coordinate is an angle of period 2 pi, so in rad, and ``<angle>_dot`` is its rate in rad/s (the
    time derivative, in seconds as gymnasium and MuJoCo report velocities). Other coordinates: None
    (the spec does not say).
    """
    name = spec.names[i]
    for given in (units, getattr(spec, "units", None)):
        if given is None:
            continue
        u = given.get(name) if hasattr(given, "get") else (given[i] if i < len(given) else None)
        if u:
            return str(u)
    if i in spec.periodic:
        return "rad"
    if name.endswith("_dot") and name[:-4] in spec.names and spec.names.index(name[:-4]) in spec.periodic:
        return "rad/s"
    return None


def coordinate_label(spec: Any, i: int, units: Any = None) -> str:
    """An axis label for state coordinate ``i``: its name, with its unit in brackets where known."""
    u = coordinate_unit(spec, i, units)
    return f"{spec.names[i]} [{u}]" if u else spec.names[i]


def plot_roa_slice(loop: Any, estimate: Any = None, path: str | os.PathLike | None = None, *,
                   grid: SliceGrid | None = None, resolution: int = 81, n_traj: int = 4, seed: int = 0,
                   title: str | None = None, figsize: tuple[float, float] = (6.4, 5.6),
                   units: Any = None) -> tuple[Any, SliceGrid]:
    """The ROA slice figure.

    Args:
        loop: the closed loop the estimate was made on.
        estimate: an :class:`~roa_gym.search.ROAEstimate` (its p, C, T, delta, radius and
            counterexample are drawn); None draws the grid truth only.
        path: PNG file to write (None: just return the figure).
        grid: a precomputed :class:`SliceGrid` (else it is computed at ``resolution``).
        n_traj: trajectories from inside the ball (beside the one from the counterexample).
        seed: seeds the inside-ball trajectory starts.
        title: figure title.
        figsize: inches (at 100 dpi).
        units: the axes' units, one per state coordinate (or a mapping from coordinate name), for
            coordinates whose unit :func:`coordinate_unit` cannot derive from the spec.

    Returns:
        ``(figure, grid)``; the counterexample's path is the line with gid ``"counterexample-path"``.
    """
    plt = _plt()
    spec = loop.spec
    p = parse_norm(estimate.p) if estimate is not None else 2
    C = np.asarray(estimate.C) if estimate is not None else spec.default_C()
    if grid is None:
        grid = _estimate_grid(loop, estimate, resolution, C, p)
    fig, ax = plt.subplots(figsize=figsize, dpi=DPI)
    handles = _draw_truth_and_balls(ax, spec, grid, estimate, C, p)
    ax.set_xlim(grid.u[0], grid.u[-1])
    ax.set_ylim(grid.v[0], grid.v[-1])
    handles += _draw_paths(ax, loop, estimate, grid, C, p, n_traj, seed)
    ax.plot(spec.xe[spec.slice_axes[0]], spec.xe[spec.slice_axes[1]], "k+", ms=10)
    ax.set_xlabel(coordinate_label(spec, spec.slice_axes[0], units))
    ax.set_ylabel(coordinate_label(spec, spec.slice_axes[1], units))
    ax.set_title(title or "ROA slice", fontsize=10)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7, ncol=2, frameon=False)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig, grid


def _estimate_grid(loop: Any, estimate: Any, resolution: int, C: np.ndarray, p: Any) -> SliceGrid:
    """The grid truth of a slice figure: around the estimate's ball (2.5 radii), at its (T, delta, criterion)."""
    spec = loop.spec
    T = estimate.horizon if estimate is not None else spec.horizon
    dl = estimate.delta if estimate is not None else spec.delta
    crit = None
    if getattr(estimate, "config", None) is not None:
        from roa_gym.criteria import make_criterion

        crit = make_criterion(estimate.config, spec)
    axes = spec.slice_axes
    ext = slice_extent(spec, axes, None if estimate is None else max(estimate.radius, 1e-9) * 2.5, C, p)
    return roa_slice_grid(loop, horizon=T, delta=dl, axes=axes, extent=ext, resolution=resolution, C=C, p=p,
                          tail_from=getattr(estimate, "tail_from", None), criterion=crit)


def _draw_truth_and_balls(ax: Any, spec: Any, grid: SliceGrid, estimate: Any, C: np.ndarray, p: Any) -> list[Any]:
    """The grid truth's cells, its largest failure-free ball and the estimate's ball; their legend handles."""
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    axes = spec.slice_axes
    ax.pcolormesh(grid.u, grid.v, (~grid.failed).astype(float), cmap=ListedColormap(["#f4c7c3", "#cfe8cf"]),
                  shading="auto", vmin=0, vmax=1, rasterized=True)
    handles = [Patch(color="#cfe8cf", label=f"converges (grid, T={grid.horizon}, delta={grid.delta:g})"),
               Patch(color="#f4c7c3", label="fails")]
    if math.isfinite(grid.r_inscribed):
        xs, ys = slice_outline(spec, C, p, grid.r_inscribed, axes)
        ax.plot(xs, ys, color="#2a7a2a", ls="--", lw=1.2, gid="grid-ball")
        handles.append(Line2D([], [], color="#2a7a2a", ls="--",
                              label=f"largest ball in grid truth, r={grid.r_inscribed:.3g}"))
    if estimate is not None and estimate.radius > 0:
        xs, ys = slice_outline(spec, C, p, estimate.radius, axes)
        ax.plot(xs, ys, color="#1f3f99", lw=2, gid="estimate-ball")
        handles.append(Line2D([], [], color="#1f3f99", lw=2,
                              label=f"estimate l{estimate.norm_label}, r={estimate.radius:.3g}"))
    return handles


def view_exit(xs: np.ndarray, ys: np.ndarray, xlim: Sequence[float],
              ylim: Sequence[float]) -> tuple[float, float] | None:
    """Where a path drawn from ``(xs[0], ys[0])`` first leaves the view ``xlim x ylim`` (the point on the view's
    edge, interpolated along the step that leaves), or None where it stays inside (NaN rows, the breaks of a
    wrapped path, are skipped)."""
    pts = np.c_[xs, ys]
    lo, hi = np.array([min(xlim), min(ylim)]), np.array([max(xlim), max(ylim)])
    ok = ~np.isnan(pts).any(axis=1)
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    out = np.nonzero(ok & ~inside)[0]
    if not len(out) or not inside[0]:
        return None
    k = int(out[0])
    a = pts[k - 1] if ok[k - 1] else pts[k]
    b = pts[k]
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.concatenate([(lo - a) / (b - a), (hi - a) / (b - a)])
    ts = ts[np.isfinite(ts) & (ts >= 0) & (ts <= 1)]
    t = float(ts.min()) if len(ts) else 1.0
    e = np.clip(a + t * (b - a), lo, hi)
    return float(e[0]), float(e[1])


def _draw_paths(ax: Any, loop: Any, estimate: Any, grid: SliceGrid, C: np.ndarray, p: Any, n_traj: int,
                seed: int) -> list[Any]:
    """Trajectories from inside the ball and from the counterexample, cut at the view's edge (the grid's extent;
    where the counterexample's path leaves it, an open circle marks the exit); the legend handles."""
    from matplotlib.lines import Line2D

    spec = loop.spec
    axes = spec.slice_axes
    starts = []
    if estimate is not None and estimate.radius > 0 and n_traj > 0:
        from roa_gym.attack import sample_sphere

        rng = np.random.default_rng(seed)
        z = sample_sphere(rng, n_traj, spec.n, p, 0.9 * estimate.radius)
        starts.append(("inside", spec.xe + z @ np.linalg.inv(C).T))
    if estimate is not None and estimate.counterexample is not None:
        starts.append(("cex", np.asarray(estimate.counterexample)[None]))
    exits = []
    T = estimate.horizon if estimate is not None else spec.horizon
    for kind, x0 in starts:
        traj = trajectories(loop, x0, T)
        for i in range(traj.shape[0]):
            xs, ys = _wrapped_path(spec, traj[i], axes)
            color = "#c0392b" if kind == "cex" else "#333333"
            ax.plot(xs, ys, color=color, lw=1.0 if kind == "inside" else 1.4, alpha=0.85, clip_on=True,
                    gid="counterexample-path" if kind == "cex" else "inside-path")
            ax.plot(xs[0], ys[0], "o", color=color, ms=3)
            exit_ = view_exit(xs, ys, ax.get_xlim(), ax.get_ylim()) if kind == "cex" else None
            if exit_ is not None:
                ax.plot(*exit_, "o", mfc="white", mec=color, mew=1.4, ms=7, clip_on=False, zorder=5, gid="path-exit")
                exits.append(exit_)
    handles = []
    if estimate is not None and estimate.counterexample is not None:
        handles.append(_draw_counterexample(ax, spec, estimate))
    if exits:
        handles.append(Line2D([], [], ls="none", marker="o", mfc="white", mec="#c0392b", mew=1.4, ms=7,
                              label="its path leaves the view here (cut at the axes)"))
    if starts and starts[0][0] == "inside":
        handles.append(Line2D([], [], color="#333333", lw=1, label="trajectories from inside the ball"))
    return handles


def _draw_counterexample(ax: Any, spec: Any, estimate: Any) -> Any:
    """The counterexample's marker on the slice; its legend handle."""
    from matplotlib.lines import Line2D

    axes = spec.slice_axes
    d = spec.diff(np.asarray(estimate.counterexample)[None])[0]
    cx = spec.xe + d
    ax.plot(cx[axes[0]], cx[axes[1]], marker="X", color="#c0392b", ms=11, mec="white", ls="none")
    off = np.delete(d, list(axes)) if spec.n > 2 else []
    note = " (off-slice coordinates projected)" if len(off) and np.max(np.abs(off)) > 1e-9 else ""
    return Line2D([], [], color="#c0392b", marker="X", ls="-", lw=1.4,
                  label=f"counterexample x0*, loss {estimate.counterexample_loss:.3g}{note}")


# ---- convergence ----------------------------------------------------------------------------
def convergence_curves(system: str = "yin", *, horizons: Sequence[int] | None = None, r: float | None = None,
                       p: Any = 2, restarts: int = 1, steps: int = 25, alpha: float = 0.1, seed: int = 0,
                       n: int = 2, loop: Any = None, grad: str = "autodiff", C: Any = None) -> dict[str, Any]:
    """Loss against attack iteration for the boundary and pgd updates at several horizons.

    Each curve is :attr:`roa_gym.attack.LevelResult.losses` (best loss over all starts after each
    iteration) of one :func:`~roa_gym.attack.attack_level` at a fixed radius ``r``, with the same
    random starts for both updates, autodiff gradients, and no early stop.

    Args:
        system: ``"yin"`` (the Yin et al. NN-controlled pendulum) or ``"cubic"`` (random n-D cubic).
        horizons: the Ts (default 50, 150, 500 for yin; 10, 30, 100 for cubic).
        r: the radius (default: just outside the ROA: 1.2 for yin, whose l2 radius at T=500 is about
            1.16; 0.95 r* for cubic, inside its ROA: beyond it a start diverges at once).
        p, restarts, steps, alpha, seed: attack settings.
        n: dimension of the cubic system.
        loop, grad, C: any closed loop instead of a built-in system (a task and an agent: ``roa-gym plot convergence
            --task TASK --agent PATH``), its gradient mode (``fd-forward`` / ``fd-central`` for a black box) and
            its scaling (default the spec's); ``system`` is then only its label, and ``r`` is required (the CLI
            takes 1.1 x a quick estimate's radius: just outside the ball, where the updates must climb past
            delta). Horizons default to T/4, T/2 and T of the spec.

    Returns:
        ``{"system", "r", "p", "delta", "curves": {(update, T): np.ndarray}}``.
    """
    from roa_gym.attack import attack_level
    from roa_gym.gradients import Objective

    if loop is not None:
        if r is None:
            raise ValueError("expected the attack radius r for a given loop, actual value: None; pass r= (e.g. "
                             "just outside an estimate's radius)")
        T0 = int(loop.spec.horizon)
        horizons = horizons or tuple(sorted({max(1, T0 // 4), max(1, T0 // 2), T0}))
    elif system == "yin":
        from roa_gym.systems import yin_pendulum_loop

        loop = yin_pendulum_loop()
        horizons = horizons or (50, 150, 500)
        r = 1.2 if r is None else r
    elif system == "cubic":
        from roa_gym.systems import CubicSystem

        sysm = CubicSystem.random(n, seed=seed)
        loop = sysm.closed_loop()
        horizons = horizons or (10, 30, 100)
        r = 0.95 * float(sysm.r_star) if r is None else r
    else:
        raise ValueError(f"expected system 'yin' or 'cubic', actual value: {system!r}")
    spec = loop.spec
    curves = {}
    for T in horizons:
        for update in ("boundary", "pgd"):
            obj = Objective(loop, spec.default_C() if C is None else np.asarray(C, float), int(T), spec.delta,
                            grad=grad)
            rng = np.random.default_rng(seed)
            res = attack_level(obj, r, p, rng, restarts=restarts, steps=steps, update=update, alpha=alpha,
                               patience=steps + 1, stall_rtol=0.0, stop_on_failure=False)
            curves[(update, int(T))] = np.asarray(res.losses, dtype=float)
    return {"system": system, "r": float(r), "p": parse_norm(p), "delta": spec.delta, "curves": curves, "grad": grad}


def plot_convergence(path: str | os.PathLike | None = None, *, data: dict | None = None,
                     figsize: tuple[float, float] = (8.4, 4.2), **kw: Any):
    """Plot :func:`convergence_curves` (computed from ``kw`` unless ``data`` is given)."""
    plt = _plt()
    data = data or convergence_curves(**kw)
    fig, ax = plt.subplots(figsize=figsize, dpi=DPI)
    Ts = sorted({T for _, T in data["curves"]})
    colors = dict(zip(Ts, ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]))
    for (update, T), c in sorted(data["curves"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
        ax.plot(np.arange(len(c)), np.maximum(c, 1e-12), color=colors[T], ls="-" if update == "boundary" else "--",
                marker="o" if update == "boundary" else None, ms=3, label=f"{update}, T={T}")
    ax.axhline(data["delta"], color="k", lw=0.8, ls=":", label=f"delta = {data['delta']:g}")
    ax.set_yscale("log")
    ax.set_xlabel("attack iteration")
    ax.set_ylabel("best loss L_T over starts")
    pl = "inf" if data["p"] == math.inf else int(data["p"])
    via = "" if data.get("grad", "autodiff") == "autodiff" else f", {data['grad']}"
    ax.set_title(f"{data['system']}: boundary vs pgd update at r = {data['r']:.3g} (l{pl}{via})", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # outside the data
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig, data


# ---- leaderboard ----------------------------------------------------------------------------
#: Short codes of the reliability flags (roa_gym.search.FLAGS) beside a leaderboard bar; the figure's
#: legend spells each used one out. A flag without a code is written in full.
FLAG_CODES = {"equilibrium-fails": "E", "invariant-set-found": "I", "check-failures": "C",
              "probes-beat-gradients": "P", "flat-loss": "F", "stochastic-loop": "S", "grad-modes-disagree": "G",
              "isolated-equilibrium": "Z", "attack-cycled": "Y", "probes-only": "R", "seeds-disagree": "D"}

#: The smallest drawn width of a finite [r_lo, r_hi] bracket, as a fraction of the radius axis.
MIN_BRACKET_FRAC = 0.015


def _is_spec_scale(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or str(v) in ("", "spec", "default")


def radius_unit(task: str, scales: Sequence[Any] = ("spec",)) -> str:
    """What a leaderboard radius on ``task`` measures, for an axis label.

    The radius is the l_p norm of ``C (x - x_e)``. With the spec's C (scale "spec") that C is known: where
    it scales the task's box to the unit cube (``C = diag(1 / half-range)``) the radius is a fraction of the
    box's half-range; where the spec has no scale (C = I) it is in the state's own units. Any other C, a
    mix of them, or a task that cannot be loaded: "C-scaled units".
    """
    if not all(_is_spec_scale(s) for s in scales):
        return "C-scaled units"
    try:
        from roa_gym.tasks import load_task

        spec = load_task(str(task)).spec
    except Exception:  # a task file that moved or a user's env: the label falls back, the plot goes on
        return "C-scaled units"
    xe = spec.xe
    half = np.minimum(xe - np.asarray(spec.low), np.asarray(spec.high) - xe)
    if spec.scale is None:
        units = [coordinate_unit(spec, i) for i in range(spec.n)]
        return "state units, C = I" + (f": {', '.join(units)}" if all(units) else "")
    reach = ", ".join(f"{name} +-{e:.3g}" + (f" {u}" if (u := coordinate_unit(spec, i)) else "")
                      for i, (name, e) in enumerate(zip(spec.names, spec.ball_extent(1.0, None, 2))))
    if np.all(np.isfinite(half)) and np.allclose(np.asarray(spec.scale) * half, 1.0, rtol=1e-6):
        return f"fraction of the task box's half-range; r = 1 reaches {reach}"
    return f"C-scaled units; r = 1 reaches {reach}"


def _flag_list(v: Any) -> list[str]:
    if not isinstance(v, str):
        return []
    return [f.strip() for f in v.replace(";", ",").split(",") if f.strip() and f.strip() != "-"]


def _bracket_text(lo: float, hi: float) -> str:
    """``[r_lo, r_hi]`` with enough digits to tell the ends apart."""
    if not math.isfinite(hi):
        return f"[{lo:.3g}, inf]"
    big = max(abs(lo), abs(hi))
    d0 = max(0, 2 - math.floor(math.log10(big))) if big > 0 else 3
    for d in range(d0, d0 + 4):  # the same decimals on both ends
        a, b = format(lo, f".{d}f"), format(hi, f".{d}f")
        if a != b:
            break
    return f"[{a}, {b}]"


def _leaderboard_frame(df: Any) -> Any:
    """The frame with a ``panel`` (task, norm, T, delta, grad, and C where not the spec's) and a
    ``setting`` (the panel without the task) column, and the flags (with grad-mode disagreements)."""
    df = df.copy()
    for c, default in (("scale", "spec"), ("flags", ""), ("check_failures", math.nan), ("check_n", math.nan),
                       ("at_cap", False), ("std_return", math.nan), ("r_max", math.nan)):
        if c not in df.columns:
            df[c] = default
    try:
        from roa_gym.report import flags_with_disagreement

        df["flags"] = flags_with_disagreement(df)
    except (KeyError, TypeError, ValueError):  # a hand-made frame without the cell's columns
        pass
    scale = ["" if _is_spec_scale(s) else f"  C=diag({s})" for s in df["scale"]]
    df["setting"] = ("l" + df["norm"].astype(str) + "  T=" + df["T"].map("{:g}".format) + "  delta="
                     + df["delta"].map("{:g}".format) + "  " + df["grad"].fillna("").astype(str) + scale)
    df["panel"] = df["task"].astype(str) + "  " + df["setting"]
    return df


def _agent_labels(rows: Any, agents: Sequence[str]) -> list[str]:
    """The agents' tick labels in a panel, each with its group's interval over training seeds where it has one
    (:func:`roa_gym.report.seed_groups`): ``agent`` over ``group: mean [95% CI], k seeds``."""
    from roa_gym.report import seed_groups

    text: dict[str, str] = {}
    try:
        groups = seed_groups(rows)
    except (KeyError, TypeError, ValueError):  # a hand-made frame without the columns
        groups = []
    for key, idx, ci, k in groups:
        if ci is not None:
            for agent in rows.loc[idx, "agent"]:
                text[agent] = f"{key[0]}: {ci[0]:.3g} [{ci[1]:.3g}, {ci[2]:.3g}], {k} seeds (95% CI)"
    return [f"{a}\n{text[a]}" if a in text else str(a) for a in agents]


def _aggregate(sub: Any) -> Any:
    """One row per agent of a panel (several seeds: the smallest radius, each seed's r_hi being a failure of the same
    agent, and the union of their brackets)."""
    import pandas as pd

    rows = []
    for agent, g in sub.groupby("agent", sort=False):
        flags: list[str] = []
        for v in g["flags"]:
            flags += [f for f in _flag_list(v) if f not in flags]
        cf = pd.to_numeric(g["check_failures"], errors="coerce")
        cn = pd.to_numeric(g["check_n"], errors="coerce")
        rows.append({"agent": agent, "radius": float(g["radius"].min()), "r_lo": float(g["r_lo"].min()),
                     "r_hi": float(g["r_hi"].max()), "r_max": float(g["r_max"].max()),
                     "at_cap": bool(g["at_cap"].fillna(False).astype(bool).any()),
                     "check_failures": float(cf.sum()) if cf.notna().any() else math.nan,
                     "check_n": float(cn.sum()) if cn.notna().any() else math.nan, "flags": flags})
    return pd.DataFrame(rows)


def _radius_axis_right(sub: Any) -> tuple[float, float]:
    """(right end of the radius axis, r_max or nan when it lies off the axis)."""
    finite_hi = sub["r_hi"][np.isfinite(sub["r_hi"])]
    top = max([float(sub["radius"].max()), float(sub["r_lo"].max())] + [float(v) for v in finite_hi])
    r_max = float(np.nanmax(sub["r_max"])) if sub["r_max"].notna().any() else math.nan
    capped = bool((~np.isfinite(sub["r_hi"])).any() or sub["at_cap"].any())
    if math.isfinite(r_max) and (capped or r_max <= 1.6 * top):
        return 1.12 * r_max, r_max
    return (1.3 * top if top > 0 else 1.0), math.nan


def _plot_radius_bars(df: Any, palette: dict, path: Path) -> Any:
    plt = _plt()
    panels = list(dict.fromkeys(df["panel"]))
    aggs = [_aggregate(df[df["panel"] == p]).sort_values("radius", ascending=True) for p in panels]
    heights = [0.55 + 0.42 * len(a) for a in aggs]
    fig, axs = plt.subplots(len(panels), 1, figsize=(9.0, sum(heights) + 0.9 * len(panels) + 1.1), dpi=DPI,
                            squeeze=False, layout="constrained", gridspec_kw={"height_ratios": heights})
    seen = {"flags": [], "inf": False, "check": False, "band": False, "min": False}
    for ax, panel, sub in zip(axs[:, 0], panels, aggs):
        _radius_bars_panel(ax, df, panel, sub, palette, seen)
    fig.legend(handles=_radius_bars_legend(seen), loc="outside lower center", ncol=2, fontsize=7, frameon=False,
               title="right of each bar: radius  [r_lo, r_hi]  flags", title_fontsize=7)
    _save(fig, path)
    return fig


def _radius_bars_panel(ax: Any, df: Any, panel: str, sub: Any, palette: dict, seen: dict) -> None:
    """One panel of the radius figure: a bar per agent with its bracket and its note; ``seen`` collects what the
    legend must explain (flags used, open brackets, check failures, the band beyond r_max, widened brackets)."""
    from matplotlib.transforms import blended_transform_factory

    task = df.loc[df["panel"] == panel, "task"].iloc[0]
    right, r_max = _radius_axis_right(sub)
    ys = np.arange(len(sub))
    side = blended_transform_factory(ax.transAxes, ax.transData)
    if math.isfinite(r_max):
        ax.axvspan(r_max, right, color="0.85", zorder=0, lw=0, gid="cap-band")
        ax.axvline(r_max, color="0.45", lw=0.9, ls=":", zorder=1)
        seen["band"] = True
    for y, (_, row) in zip(ys, sub.iterrows()):
        _radius_bar(ax, y, row, palette, MIN_BRACKET_FRAC * right, right, side, seen)
    ax.set_yticks(ys, _agent_labels(df[df["panel"] == panel], sub["agent"]))
    ax.set_ylim(-0.6, len(sub) - 0.4)
    ax.set_xlim(0, right)
    ax.set_xlabel(f"ROA radius ({radius_unit(task, df.loc[df['panel'] == panel, 'scale'])})")
    off_axis = ""
    if not math.isfinite(r_max) and sub["r_max"].notna().any():
        off_axis = f"    (r_max = {float(np.nanmax(sub['r_max'])):.3g}, the whole box: off the axis)"
    ax.set_title(panel + off_axis, fontsize=9)


def _radius_bar(ax: Any, y: float, row: Any, palette: dict, w_min: float, right: float, side: Any,
                seen: dict) -> None:
    """One agent's bar, its [r_lo, r_hi] bracket (at least ``w_min`` wide; an arrow to the axis' end where r_hi is
    infinite) and the note right of the axes."""
    from matplotlib.patches import FancyArrowPatch

    failed = row["check_failures"] == row["check_failures"] and row["check_failures"] > 0
    ax.barh(y, row["radius"], color=palette[row["agent"]], alpha=0.8, height=0.6, zorder=2,
            hatch="///" if failed else None, edgecolor="#b00020" if failed else "none", lw=1.4 if failed else 0)
    lo, hi = float(row["r_lo"]), float(row["r_hi"])
    if math.isfinite(hi):
        a, b = lo, hi
        if b - a < w_min:  # too narrow to see: drawn at the minimum width, centred on the bracket
            c = 0.5 * (a + b)
            a, b = c - 0.5 * w_min, c + 0.5 * w_min
            seen["min"] = True
        ax.plot([a, b], [y, y], color="k", lw=1.6, solid_capstyle="butt", zorder=4, gid="bracket")
        ax.plot([a, b], [y, y], ls="none", marker="|", ms=11, mew=1.6, color="k", zorder=4)
    else:  # no counterexample up to r_max: the bracket is open to the right
        ax.plot([lo], [y], ls="none", marker="|", ms=11, mew=1.6, color="k", zorder=4)
        ax.add_patch(FancyArrowPatch((lo, y), (right, y), arrowstyle="-|>", mutation_scale=12, color="k",
                                     lw=1.6, zorder=4, gid="r_hi-inf", clip_on=False))
        seen["inf"] = True
    codes = [FLAG_CODES.get(f, f) for f in row["flags"]]
    seen["flags"] += [f for f in row["flags"] if f not in seen["flags"]]
    note = f"{row['radius']:.3g}  {_bracket_text(lo, hi)}"
    if codes:
        note += "  " + ",".join(codes)
    if failed:
        note += f"  check: {int(row['check_failures'])}/{int(row['check_n'])} fail"
        seen["check"] = True
    ax.text(1.01, y, note, transform=side, va="center", ha="left", fontsize=7, color="#b00020" if failed else "0.1",
            gid="bar-note")


def _radius_bars_legend(seen: dict) -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    widened = f" (drawn >= {MIN_BRACKET_FRAC:.1%} of the axis)" if seen["min"] else ""
    handles = [Patch(color="0.5", alpha=0.8, label="bar: radius estimate"),
               Line2D([], [], color="k", lw=1.6, marker="|", ms=9, mew=1.6, label="[r_lo, r_hi]" + widened)]
    if seen["inf"]:
        handles.append(Line2D([], [], color="k", lw=1.6, marker=">", ms=6,
                              label="r_hi = inf: no counterexample up to r_max"))
    if seen["band"]:
        handles.append(Patch(color="0.85", label="beyond r_max (the whole box)"))
    if seen["check"]:
        handles.append(Patch(facecolor="0.8", edgecolor="#b00020", hatch="///",
                             label="check found failures inside the ball (radius overestimates)"))
    for f in seen["flags"]:
        code = FLAG_CODES.get(f)
        if code:
            handles.append(Line2D([], [], ls="none", label=f"{code}: {f}"))
    return handles


def _gap_functions(y1: float, y2: float, gap: float):
    """A y-scale linear on [0, y1] and beyond y2, with (y1, y2) squeezed into ``gap`` data units."""
    g = gap / (y2 - y1)
    t2 = y1 + gap

    def fwd(y):
        y = np.asarray(y, dtype=float)
        return np.where(y <= y1, y, np.where(y < y2, y1 + (y - y1) * g, t2 + (y - y2)))

    def inv(t):
        t = np.asarray(t, dtype=float)
        return np.where(t <= y1, t, np.where(t < t2, y1 + (t - y1) / g, y2 + (t - t2)))

    return fwd, inv


def _dodge(xn: np.ndarray, yn: np.ndarray, tol: float = 0.025) -> np.ndarray:
    """Horizontal offsets (in marker widths) that spread points closer than ``tol`` (axis fractions)
    apart, so that no marker hides another."""
    n = len(xn)
    cluster = -np.ones(n, int)
    k = 0
    for i in range(n):
        if cluster[i] >= 0:
            continue
        cluster[i] = k
        grow = True
        while grow:  # join everything within tol of any member
            grow = False
            for j in np.nonzero(cluster < 0)[0]:
                mem = cluster == k
                if np.any((np.abs(xn[mem] - xn[j]) < tol) & (np.abs(yn[mem] - yn[j]) < tol)):
                    cluster[j] = k
                    grow = True
        k += 1
    off = np.zeros(n)
    for c in range(k):
        idx = np.nonzero(cluster == c)[0]
        off[idx] = np.arange(len(idx)) - 0.5 * (len(idx) - 1)
    return off


def _plot_radius_vs_return(df: Any, palette: dict, path: Path) -> Any:
    """One panel per task (radii of different tasks are different units); colour: agent, marker: setting."""
    plt = _plt()
    tasks = list(dict.fromkeys(df["task"].astype(str)))
    settings = list(dict.fromkeys(df["setting"]))
    markers = dict(zip(settings, ["o", "s", "D", "^", "v", "P", "X", "<", ">", "h", "*", "p"] * 4))
    ncols = min(len(tasks), 3)
    nrows = math.ceil(len(tasks) / ncols)
    fig, axs = plt.subplots(nrows, ncols, figsize=(3.9 * ncols + 3.2, 3.9 * nrows + 0.5), dpi=DPI, squeeze=False,
                            layout="constrained")
    any_check = any_band = False
    for ax in axs.ravel()[len(tasks):]:
        ax.set_visible(False)
    for ax, task in zip(axs.ravel(), tasks):
        sub = df[df["task"].astype(str) == task].reset_index(drop=True)
        check, band = _radius_return_panel(fig, ax, task, sub, palette, markers)
        any_check, any_band = any_check or check, any_band or band
    fig.legend(handles=_radius_return_legend(palette, markers, settings, any_check, any_band),
               loc="outside right upper", fontsize=7, frameon=False)
    fig.suptitle("ROA radius vs return", fontsize=10)
    _save(fig, path)
    return fig


def _radius_return_legend(palette: dict, markers: dict, settings: Sequence[str], any_check: bool,
                          any_band: bool) -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], ls="none", label="agent")]
    handles += [Line2D([], [], ls="none", marker="o", ms=7, color=palette[a], label=str(a)) for a in palette]
    handles.append(Line2D([], [], ls="none", label="setting"))
    handles += [Line2D([], [], ls="none", marker=markers[s], ms=7, color="0.35", label=s) for s in settings]
    if any_band:
        handles.append(Patch(color="0.82", label="cap: r_max (whole box)"))
    handles.append(Line2D([], [], ls="none", label="coinciding points are\ndodged sideways"))
    if any_check:
        handles.append(Line2D([], [], ls="none", marker="o", ms=7, color="0.8", mec="#b00020", mew=1.4,
                              label="check found failures\ninside the ball"))
    return handles


def _wrapped_label(text: str, width: int = 44) -> str:
    """An axis label in lines of at most ``width`` characters, broken after its clauses ("; ") first, so that a
    long unit fits beside a panel instead of running off the figure."""
    import textwrap

    head, _, unit = text.partition(" (")
    if not unit:
        return "\n".join(textwrap.wrap(text, width))
    parts = ("(" + unit).split("; ")
    lines = [head]
    for k, part in enumerate(parts):
        lines += textwrap.wrap(part + (";" if k < len(parts) - 1 else ""), width)
    return "\n".join(lines)


def _mark_break(ax: Any, y1: float, y2: float) -> None:
    """The conventional break marks (short diagonals) on both vertical spines where the axis skips (y1, y2)."""
    from matplotlib.transforms import blended_transform_factory

    side = blended_transform_factory(ax.transAxes, ax.transData)
    for x in (0.0, 1.0):
        ax.plot([x, x], [y1, y2], transform=side, color="white", lw=3, clip_on=False, zorder=5, solid_capstyle="butt")
        ax.plot([x, x], [y1, y2], transform=side, ls="none", marker=[(-1, -0.5), (1, 0.5)], ms=9, mew=1.1,
                color="0.3", clip_on=False, zorder=6, gid="axis-break")


def _radius_return_yaxis(ax: Any, rad: np.ndarray, hi: np.ndarray, r_max: float,
                         capped: np.ndarray) -> tuple[tuple[float, float], str, bool]:
    """The radius axis of a panel: ``(ylim, title note, cap band drawn)``.

    Without a finite r_max, or with every point far below it and none at it, a plain linear axis over the data
    (r_max then named in the title, off the axis). Where points sit at the cap far above the rest, the gap
    between them is squeezed and marked as a break on the axis; the cap r_max is a band either way."""
    top_data = max(float(np.max(np.where(np.isfinite(hi), hi, rad))), float(np.max(rad)))
    if not math.isfinite(r_max):
        return (0, 1.15 * top_data if top_data > 0 else 1.0), "", False
    y1 = 1.2 * float(np.max(np.where(capped, 0.0, np.where(np.isfinite(hi), hi, rad)), initial=0.0))
    far = y1 > 0 and r_max > 2 * y1
    if far and not capped.any():
        return (0, 1.15 * top_data), f"\n(r_max = {r_max:.3g}, the whole box: above the axis)", False
    band = 0.08 * (y1 if far else r_max)
    if far:  # the capped points lie far above the rest: squeeze the gap between them, marked as a break
        fwd, inv = _gap_functions(y1, r_max, 0.06 * y1)
        ax.set_yscale("function", functions=(fwd, inv))
        ticks = [t for t in _nice_ticks(0, y1) if t <= y1] + [r_max]
        ax.set_yticks(ticks, [f"{t:g}" for t in ticks[:-1]] + [f"r_max={r_max:.3g}"])
        ax.axhspan(y1, r_max, color="white", zorder=0.5, lw=0)
        for yy in (y1, r_max):
            ax.axhline(yy, color="0.6", lw=0.6, ls=(0, (2, 2)), zorder=0.6)
        _mark_break(ax, y1, r_max)
    ax.axhspan(r_max, r_max + band, color="0.82", zorder=0.4, lw=0, gid="cap-band")
    ax.axhline(r_max, color="0.4", lw=0.9, ls=":", zorder=0.7)
    return (0, r_max + band), "", True


def _radius_return_panel(fig: Any, ax: Any, task: str, sub: Any, palette: dict, markers: dict) -> tuple[bool, bool]:
    """One task's panel: a point per row with the return's std and the radius' bracket as error bars, coinciding
    points dodged sideways; ``(any check failures, cap band drawn)``."""
    import pandas as pd
    from matplotlib.transforms import ScaledTranslation

    x = sub["mean_return"].to_numpy(float)
    sd = np.nan_to_num(sub["std_return"].to_numpy(float))
    rad, lo, hi = (sub[c].to_numpy(float) for c in ("radius", "r_lo", "r_hi"))
    r_max = float(np.nanmax(sub["r_max"])) if sub["r_max"].notna().any() else math.nan
    capped = (~np.isfinite(hi)) | sub["at_cap"].fillna(False).astype(bool).to_numpy()
    if math.isfinite(r_max):
        capped |= rad >= r_max * (1 - 1e-9)
    ylim, note, band = _radius_return_yaxis(ax, rad, hi, r_max, capped)
    xl = float(np.min(x - sd)), float(np.max(x + sd))
    pad = 0.06 * (xl[1] - xl[0] or max(1.0, abs(xl[0])))
    xlim = (xl[0] - pad, xl[1] + pad)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    fwd_y = ax.yaxis.get_transform().transform
    ty = fwd_y(np.asarray(ylim, float))
    off = _dodge((x - xlim[0]) / (xlim[1] - xlim[0]), (fwd_y(rad) - ty[0]) / (ty[1] - ty[0]))
    cf = pd.to_numeric(sub["check_failures"], errors="coerce").fillna(0).to_numpy()
    step_pt = 8.0  # the dodge step, points
    for i, row in sub.iterrows():
        col = palette[row["agent"]]
        tr = ax.transData + ScaledTranslation(off[i] * step_pt / 72.0, 0, fig.dpi_scale_trans)
        yerr = [[max(rad[i] - lo[i], 0.0)], [max(hi[i] - rad[i], 0.0) if np.isfinite(hi[i]) else 0.0]]
        ax.errorbar([x[i]], [rad[i]], xerr=[[sd[i]], [sd[i]]], yerr=yerr, fmt="none", ecolor=col, elinewidth=0.9,
                    capsize=2.5, alpha=0.55, transform=tr, zorder=2)
        ax.plot([x[i]], [rad[i]], ls="none", marker=markers[row["setting"]], ms=7, color=col,
                mec="#b00020" if cf[i] > 0 else "white", mew=1.4 if cf[i] > 0 else 0.7, transform=tr, zorder=3,
                gid=f"point:{row['agent']}|{row['setting']}")
    ax.set_title(task + note, fontsize=9)
    ax.set_xlabel("mean episode return (bars: +/- 1 std)")
    ax.set_ylabel(_wrapped_label(f"ROA radius ({radius_unit(task, sub['scale'])})"), fontsize=8)
    return bool(np.any(cf > 0)), band


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    from matplotlib.ticker import MaxNLocator

    return [float(t) for t in MaxNLocator(n).tick_values(lo, hi) if lo - 1e-12 <= t <= hi + 1e-12]


def plot_leaderboard(df: Any, outdir: str | os.PathLike, *, prefix: str = "leaderboard",
                     return_figures: bool = False) -> list[Path] | tuple[list[Path], list[Any]]:
    """Write ``<prefix>-radius.png`` and ``<prefix>-radius-vs-return.png``; return the paths written.

    ``<prefix>-radius.png``: one panel per (task, norm, T, delta, grad[, C]); per agent a bar (the
    radius; several seeds: their mean), its [r_lo, r_hi] bracket with caps (drawn at least
    :data:`MIN_BRACKET_FRAC` of the axis wide, so that a narrow one stays visible), an arrow to the
    axis' end where r_hi is infinite, the band beyond r_max, and beside each bar the numbers, the
    flags' codes and, in red with a hatched bar, any check failures. The axis states the radius' unit.

    ``<prefix>-radius-vs-return.png``: one panel per task; a point per row (colour: agent, marker:
    setting) with the return's std and the radius' bracket as error bars, the cap r_max drawn as a
    band, coinciding points dodged sideways, and the legend outside the axes.

    With ``return_figures``, ``(paths, figures)``: the two (closed) matplotlib figures, to inspect.
    """
    _plt()
    import seaborn as sns

    if df is None or len(df) == 0:
        raise ValueError("expected a leaderboard with at least one row, actual value: an empty leaderboard; "
                         "run `roa-gym leaderboard run SUITE.toml` first")
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    sns.set_theme(style="whitegrid", context="notebook", font_scale=0.8)
    try:
        df = _leaderboard_frame(df)
        agents = list(dict.fromkeys(df["agent"]))
        palette = dict(zip(agents, sns.color_palette("deep" if len(agents) <= 10 else "husl", len(agents))))
        p1 = outdir / f"{prefix}-radius.png"
        f1 = _plot_radius_bars(df, palette, p1)
        p2 = outdir / f"{prefix}-radius-vs-return.png"
        f2 = _plot_radius_vs_return(df, palette, p2)
    finally:
        sns.reset_orig()
    return ([p1, p2], [f1, f2]) if return_figures else [p1, p2]


def _save(fig: Any, path: str | os.PathLike) -> Path:
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=DPI)
    plt.close(fig)
    os.replace(tmp, path)
    return path


# ---- the reproduction's figures (roa_gym.reproduce) -----------------------------------------------------------
def ball_outline(C: np.ndarray, p: Any, r: float, xe: np.ndarray, k: int = 721) -> np.ndarray:
    """Points (k, 2) on the boundary of ``{x : ||C (x - x_e)||_p <= r}`` in 2-D.

    Args:
        C: the (2, 2) metric.
        p: the norm.
        r: the radius.
        xe: the centre.
        k: points on the outline.
    """
    ang = np.linspace(0, 2 * np.pi, k)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    z = r * u / norm(u, parse_norm(p), axis=1)[:, None]
    return xe[None, :] + z @ np.linalg.inv(C).T


def truth_component(grid: SliceGrid, xe: np.ndarray) -> np.ndarray:
    """The grid's converging states connected to x_e (the true ROA's cells on the grid), a bool (len(v), len(u)).

    Args:
        grid: the slice's grid truth.
        xe: the equilibrium (its coordinates on the grid's axes pick the component).
    """
    from scipy import ndimage

    ok = ~grid.failed
    lab, _ = ndimage.label(ok)
    i = int(np.argmin(np.abs(grid.v - xe[grid.axes[1]])))
    j = int(np.argmin(np.abs(grid.u - xe[grid.axes[0]])))
    return lab == lab[i, j] if lab[i, j] > 0 else np.zeros_like(ok)


def draw_grid_truth(ax: Any, grid: SliceGrid, truth: np.ndarray, view: Any) -> list[Any]:
    """Draw a pendulum's grid truth (``truth``: the cells of the true ROA) on ``ax``, to scale in ``view``
    ((theta range), (theta_dot range)); the legend handles.

    Args:
        ax: the matplotlib axes.
        grid: the grid truth (its axes' values, T and delta).
        truth: bool (len(v), len(u)), e.g. :func:`truth_component`.
        view: the axes' limits.
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ax.pcolormesh(grid.u, grid.v, truth.astype(float), cmap=ListedColormap(["#f4c7c3", "#cfe8cf"]), shading="auto",
                  vmin=0, vmax=1, rasterized=True)
    ax.set_xlim(*view[0])
    ax.set_ylim(*view[1])
    ax.set_aspect("equal")
    ax.set_xlabel("theta [rad]")
    ax.set_ylabel("theta_dot [rad/s]")
    ax.plot(0, 0, "k+", ms=9)
    return [Patch(color="#cfe8cf", label=f"true ROA (grid {len(grid.u)}x{len(grid.v)}, T={grid.horizon}, "
                                         f"delta={grid.delta:g})"),
            Patch(color="#f4c7c3", label="fails")]


def plot_truth_outlines(grid: SliceGrid, truth: np.ndarray, curves: Sequence[tuple[np.ndarray, dict, str]],
                        path: str | os.PathLike, *, markers: Sequence[tuple[Any, str, str]] = (), title: str,
                        view: Any, figsize: tuple[float, float], ncol: int = 2) -> Path:
    """A pendulum's grid truth with sets' outlines and points on it (the Yin figures of ``roa-gym reproduce``).

    Args:
        grid, truth, view: as :func:`draw_grid_truth`.
        curves: ``(points (k, 2), line style (color, ls, lw), label)`` per outline, e.g. :func:`ball_outline`.
        path: the PNG to write.
        markers: ``((x, y), color, label)`` per point (drawn as an X), e.g. counterexamples.
        title: the axes' title.
        figsize: inches.
        ncol: the legend's columns (below the axes).

    Returns:
        ``path``.
    """
    plt = _plt()
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=figsize, dpi=DPI, layout="constrained")
    handles = draw_grid_truth(ax, grid, truth, view)
    for pts, style, label in curves:
        ax.plot(pts[:, 0], pts[:, 1], **style)
        handles.append(Line2D([], [], label=label, **style))
    for xy, color, label in markers:
        ax.plot(xy[0], xy[1], marker="X", color=color, ms=11, mec="white", ls="none")
        handles.append(Line2D([], [], color=color, marker="X", ms=9, mec="white", ls="none", label=label))
    ax.set_title(title, fontsize=10)
    fig.legend(handles=handles, loc="outside lower center", ncol=ncol, fontsize=7.5, frameon=False)
    return _save(fig, path)


def add_truth_outlines(fig: Any, grids: Sequence[tuple[str, SliceGrid]]) -> None:
    """Beside a pixel agent's slice (:func:`plot_roa_slice`'s figure): the boundary of each state controller's grid
    truth (same grid), in the legend.

    Args:
        fig: the slice figure.
        grids: ``(label, grid truth)`` per controller (the label up to its first comma names it).
    """
    from matplotlib.lines import Line2D

    ax = fig.axes[0]
    leg = ax.get_legend()
    handles = list(leg.legend_handles) if leg is not None else []
    labels = [t.get_text() for t in leg.get_texts()] if leg is not None else []
    for (label, grid), (color, ls) in zip(grids, [("k", ":"), ("#555555", "-.")]):
        truth = truth_component(grid, np.zeros(2)).astype(float)
        if truth.any() and not truth.all():
            ax.contour(grid.u, grid.v, truth, levels=[0.5], colors=color, linestyles=ls, linewidths=1.4)
            handles.append(Line2D([], [], color=color, ls=ls, lw=1.4))
            labels.append(f"true ROA of the {label.split(',')[0]} (grid)")
    ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7, ncol=2, frameon=False)


def _runs(ns: Sequence[float], joined: Any) -> list[list[int]]:
    """Indices of ``ns`` (sorted) split into the runs a line may join: consecutive entries both in ``joined``
    (None: all); an entry outside it stands alone."""
    runs: list[list[int]] = []
    for i, n in enumerate(ns):
        linked = joined is None or n in joined
        if runs and linked and (joined is None or ns[runs[-1][-1]] in joined):
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def _cubic_lines(a1: Any, a2: Any, summary: Sequence[dict[str, Any]], joined: Any) -> None:
    """Both modes' points (a1: r_hat / r* with its std; a2: CPU per estimate); a line only between the points of
    one sweep (``joined``: its n), never across an n it did not run."""
    style = {"fd-forward": ("#c0392b", "o", "fd-forward (the paper's)", 0.95),
             "autodiff": ("#1f3f99", "s", "autodiff", 1.05)}
    for mode, (color, marker, label, dodge) in style.items():
        s = [x for x in summary if x["mode"] == mode]
        if not s:
            continue
        ns = [x["n"] for x in s]
        n = np.array(ns, float) * dodge  # side by side, not on top of each other
        ratio, std, cpu = (np.array([x[k] for x in s], float) for k in ("ratio_mean", "ratio_std", "cpu_median_s"))
        for k, idx in enumerate(_runs(ns, joined)):  # the legend names the first run of each mode
            a1.errorbar(n[idx], ratio[idx], yerr=std[idx], color=color, marker=marker, ms=5, capsize=3, lw=1.2,
                        label=label + " (mean +/- std over M)" if k == 0 else "_nolegend_")
            a2.plot(n[idx], cpu[idx], color=color, marker=marker, ms=5, lw=1.2,
                    label=label + ", median per estimate" if k == 0 else "_nolegend_")


def plot_cubic(summary: Sequence[dict[str, Any]], path: str | os.PathLike, *, horizon: int, delta: float,
               joined: Sequence[int] | None = None, paper_s: float = 4 * 3600.0, note: str = "") -> Path:
    """Fig. 5 of Havens et al.: r_hat / r* (mean +/- std) against n, and CPU time per estimate against n (log-log)
    with the paper's ~4 h at n = 1000 marked.

    Args:
        summary: one dict per (n, mode): ``n``, ``mode`` ("fd-forward", "autodiff"), ``ratio_mean``, ``ratio_std``,
            ``cpu_median_s``.
        path: the PNG to write.
        horizon, delta: the protocol's (T, delta), for the title.
        joined: the n of the sweep: a line joins neighbouring points only where both are in it (a point beyond it,
            e.g. one long run at n = 10,000, stands alone; None: every point joined).
        paper_s: the paper's CPU time at n = 1000.
        note: added to the title (e.g. the budget of a quick run).

    Returns:
        ``path``.
    """
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 4.4), dpi=DPI, layout="constrained")
    _cubic_lines(a1, a2, summary, None if joined is None else set(joined))
    a1.axhline(1.0, color="k", lw=0.8, ls=":")
    a1.set_xscale("log")
    a1.set_xlabel("state dimension n")
    a1.set_ylabel("r_hat / r*")
    a1.set_title("accuracy: r_hat / r*", fontsize=10)
    a2.plot([1000], [paper_s], marker="*", ms=16, color="#e69f00", ls="none", mec="k",
            label="paper: about 4 h on a laptop at n = 1000")
    a2.annotate("paper: ~4 h, n = 1000", (1000, paper_s), xytext=(0, -11), textcoords="offset points",
                ha="center", va="top", fontsize=8)  # below the star: clear of the y label at any x range
    a2.set_xscale("log")
    a2.set_yscale("log")
    a2.set_ylim(min([x["cpu_median_s"] for x in summary] + [paper_s]) / 3, paper_s * 4)
    a2.set_xlabel("state dimension n")
    a2.set_ylabel("CPU time per estimate [s]")
    a2.set_title("cost per estimate (CPU, this machine)", fontsize=10)
    ns = [x["n"] for x in summary] + [1000]
    for ax in (a1, a2):
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(min(ns) / 1.6, max(ns) * 1.6)
    handles, labels = [], []
    for ax in (a1, a2):
        for hh, ll in zip(*ax.get_legend_handles_labels()):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"Cubic system x' = (1 - x^T M x)(-x): T = {horizon}, delta = {delta:g}, l2, C = I"
                 + (f"\n{note}" if note else ""), fontsize=10)
    return _save(fig, path)


def plot_convergence_panels(data: dict[str, Any], path: str | os.PathLike, *, note: str = "") -> Path:
    """Appendix B's layout of :func:`convergence_curves`: the boundary update (left) and PGD (right) at each T,
    the same y-axis.

    Args:
        data: :func:`convergence_curves`' result.
        path: the PNG to write.
        note: added to the title (e.g. the budget of a quick run).

    Returns:
        ``path``.
    """
    plt = _plt()
    Ts = sorted({T for _, T in data["curves"]})
    cmap = plt.get_cmap("viridis")
    colors = {T: cmap(i / max(1, len(Ts) - 1) * 0.8) for i, T in enumerate(Ts)}
    fig, axs = plt.subplots(1, 2, figsize=(11.5, 4.2), dpi=DPI, sharey=True, layout="constrained")
    for ax, update, title in ((axs[0], "boundary", "boundary (closed-form) update"), (axs[1], "pgd", "PGD update")):
        for T in Ts:
            c = data["curves"].get((update, T))
            if c is None:
                continue
            ax.plot(np.arange(len(c)), np.maximum(c, 1e-12), color=colors[T], marker="o", ms=2.5, lw=1.4,
                    label=f"T = {T}")
        ax.axhline(data["delta"], color="k", lw=0.9, ls=":", label=f"delta = {data['delta']:g} (fails above)")
        ax.set_yscale("log")
        ax.set_xlabel("attack iteration")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axs[0].set_ylabel("best loss L_T over the starts")
    handles, labels = axs[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8, frameon=False)
    fig.suptitle(f"Yin pendulum, l2 sphere r = {data['r']:g}: the same random start for both updates"
                 + (f"\n{note}" if note else ""), fontsize=10)
    return _save(fig, path)


__all__ = ["SliceGrid", "roa_slice_grid", "slice_extent", "slice_outline", "trajectories", "plot_roa_slice",
           "convergence_curves",
           "plot_convergence", "plot_leaderboard", "coordinate_unit", "coordinate_label", "radius_unit",
           "cell_free_radius", "view_exit", "ball_outline", "truth_component", "draw_grid_truth",
           "plot_truth_outlines", "add_truth_outlines", "plot_cubic", "plot_convergence_panels"]
