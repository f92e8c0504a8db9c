"""The closed-loop interface the search talks to.

A closed loop maps a batch of initial states to outcomes after T steps. Two kinds implement it:

- :class:`TorchClosedLoop` (here): dynamics and policy in torch, so the loss is differentiable
  (``grad="autodiff"``) and also available as a black box.
- ``roa_gym.rollout.GymClosedLoop``: B real environment copies in lockstep with a black-box
  policy (``grad="fd-forward" | "fd-central"``).

Both score trajectories through :func:`score`, so "failure" means the same thing everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from roa_gym.specs import StateSpec

#: Loss assigned to a failed-by-divergence or failed-by-termination rollout: large but finite, so
#: a search never sees NaN or inf.
FAIL_LOSS = 1e6
#: TorchClosedLoop looks for rows gone non-finite every this many steps (each look costs a reduction and a sync)
FINITE_EVERY = 4


@dataclass(frozen=True)
class Outcome:
    """Result of a batch of rollouts.

    Attributes:
        loss: (B,) finite float64, ``L_T`` (or the tail loss); ``FAIL_LOSS`` where diverged/terminated.
        failed: (B,) bool, the failure flag of docs/method.md §1 (loss > delta, diverged, or terminated
            where termination is failure).
        final: (B, n) final states (last finite state for diverged rollouts).
        steps: (B,) int, steps simulated before the rollout ended or froze.
        diverged: (B,) bool.
        terminated: (B,) bool, the env terminated before T.
    """

    loss: np.ndarray
    failed: np.ndarray
    final: np.ndarray
    steps: np.ndarray
    diverged: np.ndarray
    terminated: np.ndarray

    def __len__(self) -> int:
        return int(self.loss.shape[0])

    def take(self, idx) -> Outcome:
        """The rollouts ``idx`` (an index, slice or mask) of the batch."""
        return Outcome(loss=self.loss[idx], failed=self.failed[idx], final=self.final[idx], steps=self.steps[idx],
                       diverged=self.diverged[idx], terminated=self.terminated[idx])

    @staticmethod
    def concat(parts: list[Outcome]) -> Outcome:
        """The batches ``parts``, one after the other, as one batch."""
        return Outcome(**{f: np.concatenate([getattr(o, f) for o in parts]) for f in
                          ("loss", "failed", "final", "steps", "diverged", "terminated")})


def score(
    spec: StateSpec,
    delta: float,
    loss: np.ndarray,
    final: np.ndarray,
    *,
    diverged: np.ndarray | None = None,
    terminated: np.ndarray | None = None,
    steps: np.ndarray | None = None,
    horizon: int | None = None,
) -> Outcome:
    """Turn raw rollout results into an :class:`Outcome` with the failure rule of docs/method.md §1."""
    loss = np.asarray(loss, dtype=np.float64).reshape(-1)
    B = loss.shape[0]
    final = np.asarray(final, dtype=np.float64)
    if final.size != B * spec.n:
        raise ValueError(f"expected the closed loop's final states of shape ({B}, {spec.n}) (one row of the spec's "
                         f"{spec.n} coordinates per start), actual shape: {final.shape}; check the loop's step "
                         f"function or the spec")
    final = final.reshape(B, spec.n)
    div = np.zeros(B, bool) if diverged is None else np.asarray(diverged, bool).copy()
    div |= ~np.isfinite(loss) | ~np.all(np.isfinite(final), axis=1)
    with np.errstate(invalid="ignore"):
        div |= np.max(np.abs(np.nan_to_num(spec.diff(final), nan=np.inf)), axis=1) > spec.divergence_bound
    term = np.zeros(B, bool) if terminated is None else np.asarray(terminated, bool)
    term_fail = term & spec.termination_is_failure
    hard = div | term_fail
    loss = np.where(hard, FAIL_LOSS, np.minimum(np.nan_to_num(loss, nan=FAIL_LOSS), FAIL_LOSS))
    failed = hard | (loss > delta)
    if steps is None:
        steps = np.full(B, horizon if horizon is not None else spec.horizon, dtype=np.int64)
    return Outcome(loss=loss, failed=failed, final=final, steps=np.asarray(steps, np.int64),
                   diverged=div, terminated=term)


@runtime_checkable
class ClosedLoop(Protocol):
    """What :func:`roa_gym.search.estimate_roa` needs from a closed loop.

    Optional: ``observation_memory``, what the policy's input remembers beyond the state (None, ``"repeat"`` or
    ``"history"``: :attr:`roa_gym.rollout.GymClosedLoop.observation_memory`), which limits the invariant-set search
    to the sets such a loop keeps; a loop without it is taken to see the state alone.
    """

    spec: StateSpec

    def simulate(self, x0: np.ndarray, horizon: int, *, delta: float, tail_from: int | None = None) -> Outcome:
        """Roll out a batch (B, n) of initial states for ``horizon`` steps, all in one batch.

        A loop that also takes ``criterion=`` (a :class:`roa_gym.criteria.Criterion`, which then replaces delta
        and tail_from) can be estimated under every criterion; without it, under all but ``survival``.
        """
        ...


@runtime_checkable
class DifferentiableClosedLoop(ClosedLoop, Protocol):
    """A closed loop whose loss can be back-propagated (``grad="autodiff"``)."""

    def torch_loss(self, x0, horizon: int, *, tail_from: int | None = None):
        """``(loss, final)`` torch tensors for a batch x0 (torch, requires_grad), differentiable (``criterion=`` as
        for ``simulate``, where the loop takes it)."""
        ...


class TorchClosedLoop:
    """A closed loop ``x_{t+1} = f(x_t, pi(x_t))`` written in torch.

    Args:
        step: ``step(x) -> x_next`` for a (B, n) torch tensor, the *closed-loop* map (policy
            included), differentiable.
        spec: the state spec.
        dtype: torch dtype of the rollout (float64 by default: gradients are compared with
            finite differences).
        name: a label for scorecards.
        terminated: ``terminated(x) -> (B,)`` bool tensor, or None (episodes never end). A row where it holds
            freezes at that state for the rest of the rollout (as a finished env copy does); it fails only where
            the spec says ``termination_is_failure=True``, and is otherwise scored by its loss like any row.

    The ball's scaling C defaults to the spec's ``scale`` (identity only where the spec has none), and
    ``estimate_roa(loop, grad="fd-forward")`` (or ``"fd-central"``) runs on this loop too: finite differences
    need rollouts only.

    Example:
        >>> import torch
        >>> from roa_gym.specs import StateSpec
        >>> loop = TorchClosedLoop(lambda x: 0.5 * x, StateSpec(names=("x",), equilibrium=(0.0,)))
        >>> out = loop.simulate(np.array([[1.0]]), 3, delta=1e-2)
        >>> float(out.final[0, 0]), bool(out.failed[0])
        (0.125, True)
    """

    def __init__(self, step: Callable, spec: StateSpec, *, dtype=None, name: str = "torch-system",
                 terminated: Callable | None = None) -> None:
        import torch

        self.step = step
        self.terminated = terminated
        self.spec = spec
        self.dtype = dtype or torch.float64
        self.name = name
        self._xe = torch.as_tensor(spec.xe, dtype=self.dtype)
        self._periodic = list(spec.periodic)

    def _diff(self, x):
        import torch

        d = x - self._xe
        if self._periodic:
            idx = self._periodic
            w = torch.remainder(d[:, idx] + torch.pi, 2 * torch.pi) - torch.pi
            d = d.clone()
            d[:, idx] = w
        return d

    def torch_loss(self, x0, horizon: int, *, tail_from: int | None = None, criterion=None):
        """Differentiable loss (B,) and final state (B, n).

        The loss is ``||d(x_T, x_e)||^2``, or its running max over ``t >= tail_from``; with a
        :class:`~roa_gym.criteria.Criterion`, the running max of its per-state loss from its first step on.
        """
        import torch

        x = x0.to(self.dtype)
        run = None
        state_loss = None
        if criterion is not None:
            tail_from, state_loss = criterion.start, criterion.torch_state_loss
            if tail_from == 0:
                run = state_loss(self._diff(x))
        # Diverging states may overflow to inf/nan: score() counts them as failures (FAIL_LOSS) and the
        # gradient's non-finite entries are zeroed, so the graph needs no clamping. A row whose state is no
        # longer finite is dropped from the batch (inf and nan stay non-finite through the step, so it fails
        # at T as it does now, with a zero gradient): a diverging start costs the steps to its overflow, not T.
        done = torch.zeros(x.shape[0], dtype=torch.bool)
        rows = torch.arange(x.shape[0])
        dropped: list[tuple] = []  # (rows, run, x, done) of rows dropped once non-finite
        for t in range(1, horizon + 1):
            nxt = self.step(x)
            if getattr(nxt, "shape", None) != x.shape:  # checked each step: a growing output would exhaust memory
                raise ValueError(f"expected the closed loop's step(x) to return a tensor of the input's shape "
                                 f"{tuple(x.shape)} (B starts x the spec's {self.spec.n} coordinates), actual "
                                 f"value: {tuple(getattr(nxt, 'shape', ())) or type(nxt).__name__} at step {t}; "
                                 f"check the step function or the spec")
            if self.terminated is not None:
                # Terminated rollouts freeze (as a finished env copy does).
                x = torch.where(done[:, None], x, nxt)
                done = done | self.terminated(x)
            else:
                x = nxt
            if tail_from is not None and t >= tail_from:
                d = self._diff(x)
                cur = (d * d).sum(dim=1) if state_loss is None else state_loss(d)
                run = cur if run is None else torch.maximum(run, cur)
            if t % FINITE_EVERY == 0 and t < horizon and not bool(torch.isfinite(x).all()):
                bad = ~torch.isfinite(x).all(dim=1)  # some row is non-finite: which
                dropped.append((rows[bad], None if run is None else run[bad], x[bad], done[bad]))
                keep = ~bad
                rows, x, done = rows[keep], x[keep], done[keep]
                run = None if run is None else run[keep]
                if not x.shape[0]:
                    break

        def final_loss(x, run):
            if run is not None:
                return run
            d = self._diff(x)
            return (d * d).sum(dim=1) if state_loss is None else state_loss(d)

        run = final_loss(x, run)
        if dropped:  # back into the caller's row order
            order = torch.cat([rows] + [d[0] for d in dropped])
            inv = torch.argsort(order)
            run = torch.cat([run] + [final_loss(d[2], d[1]) for d in dropped])[inv]
            x = torch.cat([x] + [d[2] for d in dropped])[inv]
            done = torch.cat([done] + [d[3] for d in dropped])[inv]
        self._last_terminated = done
        return run, x

    def simulate(self, x0: np.ndarray, horizon: int, *, delta: float, tail_from: int | None = None,
                 criterion=None) -> Outcome:
        import torch

        if criterion is not None:
            delta = criterion.threshold
        with torch.no_grad():
            loss, x = self.torch_loss(torch.as_tensor(np.asarray(x0), dtype=self.dtype), horizon,
                                      tail_from=tail_from, criterion=criterion)
        term = self._last_terminated.cpu().numpy()
        return score(self.spec, delta, loss.cpu().numpy(), x.cpu().numpy(), horizon=horizon, terminated=term)


def differentiable(loop: object) -> bool:
    """Whether a closed loop's loss can be back-propagated (a :class:`DifferentiableClosedLoop`)."""
    return loop is not None and hasattr(loop, "torch_loss")


def resolve_grad(requested: str | None, loop: object = None, *, why: str = "") -> str:
    """The gradient mode an estimate uses: the one decision, made here for every caller.

    Args:
        requested: ``"autodiff"``, ``"fd-forward"``, ``"fd-central"``, or None / ``"auto"``: autodiff where the loop
            is differentiable, else fd-forward.
        loop: the differentiable loop on offer (None: there is none).
        why: for the error: why there is no differentiable loop.

    Raises:
        ValueError: autodiff was asked for and the loop is not differentiable (the message names the fd modes).

    Example:
        >>> resolve_grad(None), resolve_grad("fd-central")
        ('fd-forward', 'fd-central')
    """
    if requested not in (None, "auto", "autodiff"):
        return requested
    if differentiable(loop):
        return "autodiff"
    if requested == "autodiff":
        raise ValueError(f"expected a differentiable closed loop for --grad autodiff, actual value: "
                         f"{why or 'a black-box loop'}; use --grad fd-forward or fd-central (model-free)")
    return "fd-forward"
