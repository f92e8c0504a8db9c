"""Gradients of the attack loss in C-coordinates, behind one interface.

The attack works on ``z = C (x - x_e)``; the loss is ``L(z) = L_T(x_e + C^-1 z)``. Its gradient
in z is ``C^-T`` times the gradient in x, which is what the boundary update needs.

Modes:
    - ``"autodiff"``: back-propagation through a :class:`~roa_gym.closed_loop.DifferentiableClosedLoop`.
    - ``"fd-forward"``: ``(L(z + eps e_j) - L(z)) / eps``; n + 1 rollouts per point.
    - ``"fd-central"``: ``(L(z + eps e_j) - L(z - eps e_j)) / (2 eps)``; 2n rollouts per point,
      plus the base point (its loss and failure flag are needed anyway).

In both finite-difference modes every rollout of a call (all points, all perturbations) goes
out in one batched ``simulate`` call; eps is taken in C-coordinates.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from roa_gym.closed_loop import ClosedLoop, Outcome, score
from roa_gym.criteria import Criterion
from roa_gym.specs import norm

GRAD_MODES = ("autodiff", "fd-forward", "fd-central")


def check_grad_mode(mode: str) -> str:
    """Validate a gradient mode name."""
    if mode not in GRAD_MODES:
        raise ValueError(f"expected grad in {GRAD_MODES}, actual value: {mode!r}")
    return mode


@dataclass(frozen=True)
class Evaluation:
    """Loss, failure flags and gradient at a batch of points z (B, n).

    Attributes:
        outcome: the rollouts at z itself.
        grad: (B, n) gradient of the loss in C-coordinates (None for value-only calls).
        probe_z: (M, n) the perturbed points the finite differences rolled out (empty for autodiff).
        probe_failed: (M,) their failure flags; a failing probe inside the ball is a counterexample.
        n_rollouts: rollouts spent by this call.
    """

    outcome: Outcome
    grad: np.ndarray | None
    probe_z: np.ndarray
    probe_failed: np.ndarray
    probe_loss: np.ndarray
    n_rollouts: int


class Objective:
    """``L(z)`` of a closed loop in C-coordinates, with its gradient.

    Args:
        loop: the closed loop (differentiable for ``grad="autodiff"``).
        C: (n, n) invertible scaling.
        horizon: T.
        delta: failure threshold.
        grad: gradient mode, one of :data:`GRAD_MODES`.
        eps: finite-difference step in C-coordinates.
        tail_from: if set, the tail loss ``max_{t >= tail_from} ||d(x_t, x_e)||^2``.
        criterion: a :class:`~roa_gym.criteria.Criterion` (replacing delta and tail_from): the one place the
            failure criterion reaches the closed loop. The distance criteria go to the loop as its ``tail_from``
            (so any closed loop takes them); ``survival`` as ``criterion=``, which the loop must accept.
    """

    def __init__(self, loop: ClosedLoop, C: np.ndarray, horizon: int, delta: float, *,
                 grad: str = "autodiff", eps: float = 1e-4, tail_from: int | None = None,
                 criterion: Criterion | None = None) -> None:
        self.loop = loop
        self.spec = loop.spec
        self.C = np.asarray(C, dtype=np.float64)
        #: 1 / diag(C) where C is diagonal (the default): z <-> x then scale coordinate by coordinate, the same
        #: numbers as the products with the n x n matrices, which at large n cost more than a rollout
        self._cinv_diag = 1.0 / np.diagonal(self.C) if self.spec._diagonal(self.C) is not None else None
        self.Cinv = np.diag(self._cinv_diag) if self._cinv_diag is not None else np.linalg.inv(self.C)
        self.horizon = int(horizon)
        self.delta = float(delta)
        self.grad_mode = check_grad_mode(grad)
        if grad == "autodiff" and not hasattr(loop, "torch_loss"):
            raise ValueError(
                f"grad='autodiff' needs a differentiable torch closed loop; {type(loop).__name__} is a "
                f"black box: use grad='fd-forward' or 'fd-central'"
            )
        if not eps > 0:
            raise ValueError(f"expected eps > 0, actual value: {eps!r}")
        self.eps = float(eps)
        if criterion is None:
            criterion = Criterion("tail" if tail_from is not None else "terminal", float(delta), tail_from)
        self.criterion = criterion
        #: the criterion as the loop's arguments: ``tail_from`` for the distance criteria, ``criterion=`` else
        self._by_name = criterion.name == "survival"
        if self._by_name:
            for what in ("simulate",) + (("torch_loss",) if grad == "autodiff" else ()):
                if not _takes_criterion(getattr(loop, what)):
                    raise ValueError(f"expected a closed loop whose {what} takes criterion= for criterion "
                                     f"'survival' (TorchClosedLoop and GymClosedLoop do), actual value: "
                                     f"{type(loop).__name__}; add the argument or use another criterion")
        self.tail_from = criterion.tail_from
        self.delta = float(criterion.threshold)
        self.n_rollouts = 0
        self.n_calls = 0
        #: where the time goes: seconds inside the closed loop (rollouts, and the backward pass for autodiff), and
        #: how many batched passes of each size (see :meth:`profile`)
        self.sim_s = 0.0
        self.grad_calls = 0
        #: fd-forward gradients taken centrally (see :meth:`evaluate`'s ``central``)
        self.central_rows = 0
        self.batch_sizes: dict[int, int] = {}
        #: (batch size, seconds) of every value-only batch: what k-section's choice of k is fitted to
        self.value_times: list[tuple[int, float]] = []
        #: what the caller is doing (``"probe"``, ``"gradient"``, ``"check"``, ...), recorded with failures
        self.phase = ""
        self._track_p: float | None = None
        #: phase -> (norm, z, loss) of the nearest failing point seen in that phase (see :meth:`track`)
        self.failures: dict[str, tuple[float, np.ndarray, float]] = {}

    def track(self, p: float) -> None:
        """Record, from now on, the nearest failing point (in the p-norm of z) of every rollout, per phase.

        Every rollout goes through :meth:`value` or :meth:`evaluate`, so nothing that failed escapes:
        probes, finite-difference perturbations, line points and check samples alike.
        """
        self._track_p = float(p)

    def nearest_failure(self) -> tuple[float, np.ndarray, float, str] | None:
        """``(norm, z, loss, phase)`` of the nearest failing point seen, or None."""
        items = [(v[0], v[1], v[2], k) for k, v in self.failures.items()]
        return min(items, key=lambda t: t[0], default=None)

    def _record(self, z: np.ndarray, out: Outcome) -> None:
        if self._track_p is None or not np.any(out.failed):
            return

        nz = np.where(out.failed, norm(z, self._track_p, axis=1), np.inf)
        k = int(np.argmin(nz))
        cur = self.failures.get(self.phase)
        if cur is None or nz[k] < cur[0]:
            self.failures[self.phase] = (float(nz[k]), z[k].copy(), float(out.loss[k]))

    def to_x(self, z: np.ndarray) -> np.ndarray:
        """``x = x_e + C^-1 z`` for a batch."""
        if self._cinv_diag is not None:
            return self.spec.xe + z * self._cinv_diag
        return self.spec.xe + z @ self.Cinv.T

    def to_z(self, x: np.ndarray) -> np.ndarray:
        """``z = C d(x, x_e)`` for a batch (angles wrapped)."""
        if self._cinv_diag is not None:
            return self.spec.diff(x) * np.diagonal(self.C)
        return self.spec.diff(x) @ self.C.T

    def value(self, z: np.ndarray) -> Outcome:
        """Roll out the points z (B, n) in one batch."""
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        t = time.perf_counter()
        if self._by_name:
            out = self.loop.simulate(self.to_x(z), self.horizon, delta=self.delta, criterion=self.criterion)
        else:
            out = self.loop.simulate(self.to_x(z), self.horizon, delta=self.delta, tail_from=self.tail_from)
        self._count(z.shape[0], time.perf_counter() - t)
        self.value_times.append((int(z.shape[0]), time.perf_counter() - t))
        self._record(z, out)
        return out

    def _count(self, b: int, seconds: float) -> None:
        self.n_rollouts += b
        self.n_calls += 1
        self.sim_s += seconds
        self.batch_sizes[b] = self.batch_sizes.get(b, 0) + 1

    def profile(self) -> dict:
        """Rollouts, batched passes (with autodiff, those with a backward pass), the batch sizes used
        (``{size: passes}``) and the seconds spent inside the closed loop."""
        return {"rollouts": int(self.n_rollouts), "passes": int(self.n_calls), "gradient_passes": int(self.grad_calls),
                "central_rows": int(self.central_rows),
                "batch_sizes": {int(k): int(v) for k, v in sorted(self.batch_sizes.items())},
                "simulate_s": float(self.sim_s)}

    def evaluate(self, z: np.ndarray, base: Outcome | None = None, central: np.ndarray | None = None) -> Evaluation:
        """Loss, failures and gradient at z (B, n).

        ``base``: the outcome at z, if already rolled out; finite differences then roll out only the
        perturbed points (still all in one batch). ``central``: with ``fd-forward``, rows (a bool mask) to
        difference centrally all the same (the attack's escalation where a forward step went downhill).
        """
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        if self.grad_mode == "autodiff":
            return self._autodiff(z)
        if self.grad_mode == "fd-central" or central is None:
            central = np.full(z.shape[0], self.grad_mode == "fd-central")
        return self._finite_differences(z, central=np.asarray(central, dtype=bool), base=base)

    def _autodiff(self, z: np.ndarray) -> Evaluation:
        out, backward = self.forward(z)
        return replace(backward(), n_rollouts=z.shape[0])

    def forward(self, z: np.ndarray) -> tuple[Outcome, Callable[..., Evaluation]]:
        """Autodiff only: the rollouts at z (B, n) with their graph kept, and ``backward(rows=None)``, which
        returns the :class:`Evaluation` of those rows (default all), gradient included. A start that fails
        then costs the forward pass alone (no backward), and one that does not is not rolled out twice."""
        import torch

        dtype = getattr(self.loop, "dtype", torch.float64)
        t = time.perf_counter()
        zt = torch.as_tensor(z, dtype=dtype).requires_grad_(True)
        xe = torch.as_tensor(self.spec.xe, dtype=dtype)
        if self._cinv_diag is not None:
            x0 = xe + zt * torch.as_tensor(self._cinv_diag, dtype=dtype)
        else:
            x0 = xe + zt @ torch.as_tensor(self.Cinv.T, dtype=dtype)
        if self._by_name:
            loss, final = self.loop.torch_loss(x0, self.horizon, criterion=self.criterion)
        else:
            loss, final = self.loop.torch_loss(x0, self.horizon, tail_from=self.tail_from)
        term = getattr(self.loop, "_last_terminated", None)
        out = score(self.spec, self.delta, loss.detach().cpu().numpy(), final.detach().cpu().numpy(),
                    horizon=self.horizon, terminated=None if term is None else term.cpu().numpy())
        self._count(z.shape[0], time.perf_counter() - t)
        self._record(z, out)

        def backward(rows: np.ndarray | None = None) -> Evaluation:
            t = time.perf_counter()
            idx = np.arange(z.shape[0]) if rows is None else np.asarray(rows)
            sel = loss if rows is None else loss[torch.as_tensor(idx, dtype=torch.long)]
            (g,) = torch.autograd.grad(sel.sum(), zt)
            g = g.detach().cpu().numpy().astype(np.float64)[idx]
            g = np.where(np.isfinite(g), g, 0.0)
            self.sim_s += time.perf_counter() - t
            self.grad_calls += 1
            empty = np.zeros((0, z.shape[1]))
            return Evaluation(out.take(idx), g, empty, np.zeros(0, bool), np.zeros(0), 0)

        return out, backward

    def _finite_differences(self, z: np.ndarray, *, central: np.ndarray, base: Outcome | None = None) -> Evaluation:
        """Forward differences ``(L(z + eps e_i) - L(z)) / eps``, central ``(L(z + eps e_i) - L(z - eps e_i)) / 2 eps``
        on the rows where ``central`` is set (no O(eps) bias from the curvature: near a failure boundary the
        loss curves so sharply that the forward bias can outweigh the part of the gradient along the sphere)."""
        B, n = z.shape
        E = self.eps * np.eye(n)
        plus = (z[:, None, :] + E[None]).reshape(B * n, n)
        parts = [plus]
        nc = int(np.count_nonzero(central))
        if nc:
            parts.append((z[central][:, None, :] - E[None]).reshape(nc * n, n))
        if base is None:
            parts.insert(0, z)
        pts = np.concatenate(parts, axis=0)
        out_all = self.value(pts)  # one batched call for every rollout
        k = 0 if base is not None else B
        if base is None:
            base = out_all.take(slice(0, B))
        Lp = out_all.loss[k:k + B * n].reshape(B, n)
        g = (Lp - base.loss[:, None]) / self.eps
        if nc:
            Lm = out_all.loss[k + B * n:].reshape(nc, n)
            g[central] = (Lp[central] - Lm) / (2 * self.eps)
        self.central_rows += nc
        return Evaluation(base, g, pts[k:], out_all.failed[k:], out_all.loss[k:], pts.shape[0])


def _takes_criterion(fn) -> bool:
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "criterion" or p.kind is p.VAR_KEYWORD for p in params)


def gradient(loop: ClosedLoop, x0: np.ndarray, *, mode: str = "autodiff", C: np.ndarray | None = None,
             horizon: int | None = None, delta: float | None = None, eps: float = 1e-4,
             tail_from: int | None = None, criterion: Criterion | None = None) -> np.ndarray:
    """Gradient of ``L_T`` with respect to the initial state x0 (B, n), in *x*-coordinates.

    A convenience for tests and users; the attack itself uses :class:`Objective` in C-coordinates.

    Example:
        >>> from roa_gym.systems import linear_loop
        >>> loop = linear_loop(0.5 * np.eye(2), horizon=1)
        >>> gradient(loop, np.array([[1.0, 2.0]]), horizon=1).round(6).tolist()
        [[0.5, 1.0]]
    """
    spec = loop.spec
    Cm = spec.check_C(C)
    obj = Objective(loop, Cm, horizon or spec.horizon, delta or spec.delta, grad=mode, eps=eps,
                    tail_from=tail_from, criterion=criterion)
    x0 = np.atleast_2d(np.asarray(x0, dtype=np.float64))
    gz = obj.evaluate((x0 - spec.xe) @ Cm.T).grad
    # dL/dx = C^T dL/dz
    return gz @ Cm
