"""Batched black-box rollouts: B environment copies in lockstep, one batched policy call per step.

:class:`GymClosedLoop` is the simulator behind the finite-difference gradients
(``grad="fd-forward" | "fd-central"``): it implements the
:class:`~roa_gym.closed_loop.ClosedLoop` protocol over any gymnasium env whose state can be
set (``reset(options={"state": x0})`` and ``get_state()``, as
:class:`roa_gym.wrappers.ResetToState` provides) and any black-box policy with a batched
``act(obs_batch) -> action_batch``.

How a batch of initial states is rolled out:

- The pool holds ``n_envs`` env copies. A batch larger than the pool is cut into chunks of at
  most ``n_envs`` rows, rolled out one after the other (or spread over ``workers`` processes or
  Ray actors: :mod:`roa_gym.backends`).
- Every copy is reset to its row of x0. Each step, the observations of the copies still running
  are stacked (dict observations per key) and go to the policy in **one** ``act`` call; each
  running copy then steps once with its row of the action batch. A *stateful* policy
  (``policy.stateful``: internal frame stack, recurrent state) is ``reset()`` at the start of each
  chunk and sees the whole chunk every step in a fixed row order, frozen copies included.
- A copy that terminates stops stepping and keeps its last state ("frozen"); so does a copy
  that diverges (non-finite state, a state beyond the spec's divergence bound, a physics
  error raised by the simulator, or a MuJoCo instability warning: gymnasium MuJoCo envs silently
  reset the simulation after blowing up, which would otherwise look like convergence).
- Truncation never ends a rollout early: the pool lifts gymnasium ``TimeLimit`` wrappers and
  dm_control step limits on every copy it builds, and ignores the ``truncated`` flag. The
  horizon T alone decides how long a rollout lasts. ``OrderEnforcing`` is satisfied (every copy
  is reset before it steps) and ``PassiveEnvChecker`` only inspects the first step, so both stay.
- The engine itself never renders: pixel observations are rendered by the env's own wrapper,
  once per ``step`` (and per reset) of a running copy. Frozen copies are not stepped, hence not
  rendered either.

Every reset of a copy to row ``i`` of a batch is seeded with ``seed + i`` (the row's index in the
batch, not the copy's slot in the pool), so outcomes do not depend on ``n_envs`` or ``workers``,
for stochastic envs too.

The policy's arithmetic must not depend on them either. A float32 network's output for one row
changes in its last bits with the size of the batch it is evaluated in (the BLAS kernels pick another
reduction order for another number of rows: the zoo's SAC actor gives 21 of 64 actions different at
batch 1 than at batch 64), and chunks, worker shares and the set of running copies all change that
size; a bisection carried such bits into the 6th significant digit of a radius (measured: the linf
radius 0.05561077 with one worker, 0.05561056 with two). So a stateless policy is always called on
blocks of exactly ``act_batch`` rows, the last block padded with copies of its last observation whose
actions are dropped: 64 by default, 16 for image observations (a CNN row costs about 0.5 ms, and a
finite-difference call has few rows: a 64-row block cost the shipped cartpole pixel agent 37 ms a step for
5 rows, a 16-row block 10.5 ms). For the MLP policies measured (the zoo's SAC, PPO and A2C actors) a row's
action is then the same bits wherever it runs, so ``n_envs`` and ``workers`` give identical outcomes
(tests/test_reliability.py). Every shipped policy, measured on this CPU, gives the same bits in any block of
4 rows or more as in a 64-row block (1 and 2 rows differ), so the smaller image block changed no shipped
result. Not promised: a CNN's output can also depend on a
row's place within its block (the shipped pixel students, measured, do not: their repeated starts agree), and a
stateful policy keeps its state per batch row, so it sees the whole chunk every step, unpadded; for
these, outcomes can differ in the last bits between ``n_envs`` and ``workers`` settings.

Example:
    >>> import gymnasium as gym
    >>> from roa_gym.tasks import load_task                      # doctest: +SKIP
    >>> loop = GymClosedLoop(load_task("pendulum-v1"), policy)   # doctest: +SKIP
    >>> out = loop.simulate(x0, 200, delta=1e-2)                 # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from roa_gym.backends import check_backend, start_backend
from roa_gym.clock import render_seconds
from roa_gym.closed_loop import Outcome, score
from roa_gym.errors import SpecError, StateNotSettable
from roa_gym.policies import load_policy
from roa_gym.specs import StateSpec, get_spec
from roa_gym.wrappers import step_neutral

__all__ = ["GymClosedLoop", "PolicyLoader", "Rollout", "lift_time_limits", "mujoco_warnings_logged"]

log = logging.getLogger(__name__)


# ---- results ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rollout:
    """Raw result of a batch of rollouts (before scoring).

    Attributes:
        final: (B, n) state at the end (the frozen state for terminated or diverged copies; the last
            finite state where the state became non-finite).
        terminated: (B,) bool, the env reported ``terminated`` before or at step T.
        diverged: (B,) bool, non-finite state, beyond the divergence bound, or a physics error.
        steps: (B,) int, steps each copy took (T for copies that ran to the end).
        returns: (B,) float, sum of rewards over the steps taken.
        tail: (B,) running max of ``||d(x_t, x_e)||^2`` over ``t >= tail_from`` (with a criterion: of its
            per-state loss from its first step on; None without either).
        states: (B, T + 1, n) states x_0..x_T (frozen copies repeat their last state), or None.
        actions: (B, T, *action_shape) float64 actions, NaN after a copy stopped, or None.
    """

    final: np.ndarray
    terminated: np.ndarray
    diverged: np.ndarray
    steps: np.ndarray
    returns: np.ndarray
    tail: np.ndarray | None = None
    states: np.ndarray | None = None
    actions: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.final.shape[0])


@dataclass(frozen=True)
class PolicyLoader:
    """A recipe that builds the policy inside each process: ``fn(*args, **kwargs)``.

    Use it for ``workers > 1`` when the policy object itself cannot be pickled (or is costly to
    pickle): only ``fn`` (a module-level function), ``args`` and ``kwargs`` travel to the workers.

    Example:
        >>> from roa_gym.policies import load_policy                               # doctest: +SKIP
        >>> PolicyLoader(load_policy, ("agents/rl-zoo/sac/Pendulum-v1_1",))        # doctest: +SKIP
    """

    fn: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)

    def load(self) -> Any:
        """Build the policy."""
        return self.fn(*self.args, **self.kwargs)


def _load_policy_source(source: Any) -> Any:
    return load_policy(source)


def _resolve_policy(policy: Any) -> Any:
    """A policy object, a :class:`PolicyLoader`, a path/str for ``load_policy``, or None."""
    if isinstance(policy, PolicyLoader):
        return policy.load()
    if isinstance(policy, (str, os.PathLike)):
        return _load_policy_source(policy)
    return policy


def _act_fn(policy: Any) -> Callable[[Any], Any] | None:
    if policy is None:
        return None
    if hasattr(policy, "act"):
        return policy.act
    if callable(policy):
        return policy
    raise TypeError(
        f"expected a policy with a batched act(obs_batch) method, a callable, a PolicyLoader or None, "
        f"actual value: {type(policy).__name__}"
    )


# ---- env helpers ------------------------------------------------------------------------------------
def lift_time_limits(env: Any) -> Any:
    """Disable step limits in a wrapper stack so that only the rollout horizon ends a rollout.

    Raises the limit of every gymnasium ``TimeLimit`` wrapper to ``sys.maxsize`` and that of a
    dm_control environment under shimmy (``env.unwrapped._env._step_limit``) to infinity. The
    env is changed in place and returned.
    """
    import gymnasium as gym

    e = env
    seen = 0
    while e is not None and seen < 100:
        if isinstance(e, gym.wrappers.TimeLimit):
            e._max_episode_steps = sys.maxsize
        e = getattr(e, "env", None)
        seen += 1
    inner = getattr(getattr(env, "unwrapped", None), "_env", None)
    if inner is not None and hasattr(inner, "_step_limit"):
        inner._step_limit = math.inf
    return env


def _divergence_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [FloatingPointError]
    if "dm_control" in sys.modules:
        try:
            from dm_control.rl.control import PhysicsError

            errs.append(PhysicsError)
        except ImportError:  # pragma: no cover
            pass
    return tuple(errs)


@contextlib.contextmanager
def mujoco_warnings_logged():
    """Within: MuJoCo's warnings go to this module's logger at DEBUG, not to stdout and a ``MUJOCO_LOG.TXT`` in the
    working folder (MuJoCo's default), nor to stderr through absl (dm_control's handler, which importing dm_control
    installs). In an ROA search they are expected: a start outside the ROA blows up, and the rollout counts it as
    diverged by MuJoCo's warning counters (see :func:`_instability_probe`; dm_control raises ``PhysicsError``), which
    count with any handler. A handler the application installed (``mujoco.set_mju_user_warning``) is left in place;
    dm_control's is too, and only its records are rerouted while the rollouts run."""
    mujoco = sys.modules.get("mujoco")
    if mujoco is None or not hasattr(mujoco, "set_mju_user_warning"):
        yield
        return
    with contextlib.ExitStack() as stack:
        if "dm_control.mujoco.wrapper.core" in sys.modules:
            absl = logging.getLogger("absl")
            absl.addFilter(_dm_control_warning_to_debug)
            stack.callback(absl.removeFilter, _dm_control_warning_to_debug)
        if mujoco.get_mju_user_warning() is None:
            mujoco.set_mju_user_warning(_log_mujoco_warning)
            stack.callback(mujoco.set_mju_user_warning, None)
        yield


def _dm_control_warning_to_debug(record: logging.LogRecord) -> bool:
    """A filter on the ``absl`` logger: a record of dm_control's MuJoCo warning handler goes to this module's logger
    at DEBUG instead (False: absl drops it); every other record passes."""
    if record.funcName == "_warning_callback" and record.pathname.replace("\\", "/").endswith(
            "dm_control/mujoco/wrapper/core.py"):
        _log_mujoco_warning(record.getMessage())
        return False
    return True


def _log_mujoco_warning(msg: str) -> None:
    log.debug("MuJoCo: %s", msg)


def _instability_probe(env: Any) -> Callable[[], bool] | None:
    """For a gymnasium MuJoCo env: ``probe() -> True`` once MuJoCo flagged the simulation unstable.

    On a non-finite or huge qpos / qvel / qacc, ``mj_step`` warns and *silently resets* the data to
    the model's initial pose, so the next state looks perfectly upright. The warning counters (cleared
    by every reset) are the only trace; a copy with a non-zero count has diverged. dm_control raises
    ``PhysicsError`` instead (caught in the step loop).
    """
    if "mujoco" not in sys.modules:
        return None
    import mujoco

    data = getattr(getattr(env, "unwrapped", env), "__dict__", {}).get("data")
    if not isinstance(data, mujoco.MjData):
        return None
    kinds = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                              mujoco.mjtWarning.mjWARN_BADQACC)]

    def unstable() -> bool:
        warning = data.warning
        return any(warning[k].number > 0 for k in kinds)

    return unstable


def stack_obs(obs: Sequence[Any]) -> Any:
    """One batch of observations (a dict of stacked arrays for dict observations), as ``act`` takes it."""
    first = obs[0]
    if isinstance(first, dict):
        return {k: np.stack([o[k] for o in obs]) for k in first}
    return np.stack([np.asarray(o) for o in obs])


def _zero_action(space: Any) -> Any:
    shape = getattr(space, "shape", None)
    if shape is not None and getattr(space, "dtype", None) is not None and len(shape) > 0:
        return np.zeros(shape, dtype=space.dtype)
    if hasattr(space, "n"):  # Discrete: an autonomous env ignores it
        return int(getattr(space, "start", 0))
    return np.zeros(shape or (0,), dtype=np.float32)


class _EnvPool:
    """The env copies of one process, rolled out in lockstep (used in-process and by workers)."""

    def __init__(self, env_fn: Callable[[], Any], policy: Any, spec: StateSpec, n_envs: int, seed: int,
                 first_env: Any = None, act_batch: int | str | None = "auto", batched: bool = True) -> None:
        self.env_fn = env_fn
        self.batched = bool(batched)
        self._stepper: Any = None  # a roa_gym.batched_mujoco.BatchedStepper over self.envs, or False: none fits
        self.policy = policy
        self.act = _act_fn(policy)
        self.act_batch = act_batch
        self.spec = spec
        self.n_envs = int(n_envs)
        self.seed = int(seed)
        self.envs: list[Any] = []
        self._get_state: list[Callable[[], np.ndarray]] = []
        self._step: list[Callable[[Any], Any]] = []
        self._unstable: list[Callable[[], bool] | None] = []
        self._validate: list[Callable[[Any], np.ndarray] | None] = []  # each copy's ResetToState.validate
        self._div_errors: tuple[type[BaseException], ...] | None = None
        self.env_steps = 0
        #: seconds in the policy's act calls, and in env.step (which renders, for pixel observations)
        self.policy_s = 0.0
        self.env_s = 0.0
        self.render_s = 0.0  # of which rendering (roa_gym.clock), resets included
        if first_env is not None:
            self._add(first_env)

    def _add(self, env: Any) -> None:
        lift_time_limits(env)
        self.envs.append(env)
        self._step.append(_step_fn(env) if self.batched else env.step)
        self._get_state.append(_state_getter(env))
        self._unstable.append(_instability_probe(env))
        self._validate.append(_reset_validator(env))

    def _grow(self, k: int) -> None:
        while len(self.envs) < k:
            self._add(self._new_env())
            self._stepper = None

    def _new_env(self) -> Any:
        """Another env copy: the factory's, or where that is known to give the same env for a fraction of the cost
        (a dm_control env with no renderer, whose factory parses its model's XML again: about 95 ms against 18 ms),
        a deep copy of the first (every rollout resets its copy with a seed and a state first)."""
        if self.batched and self.envs and _clonable(self.envs[0]):
            return copy.deepcopy(self.envs[0])
        return self.env_fn()

    def _batched(self) -> Any:
        """The batched stepper of the pool's copies (:mod:`roa_gym.batched_mujoco`), or None."""
        if not self.batched:
            return None
        if self._stepper is None:
            from roa_gym.batched_classic import classic_stepper
            from roa_gym.batched_mujoco import batched_stepper

            # classic control first (it needs no mujoco); each returns None where it does not fit, or on any error
            self._stepper = classic_stepper(self.envs) or batched_stepper(self.envs) or False
        return self._stepper or None

    def close(self) -> None:
        for env in self.envs:
            try:
                env.close()
            except Exception:  # pragma: no cover  (closing is best effort)
                pass
        self.envs.clear()
        self._stepper = None
        self._step.clear()
        self._get_state.clear()
        self._unstable.clear()
        self._validate.clear()

    def run(self, x0: np.ndarray, horizon: int, *, tail_from: Any, record: bool,
            row0: int = 0) -> Rollout:
        """Roll out x0 (B, n) in chunks of at most ``n_envs`` rows; row i is seeded ``seed + row0 + i``.

        ``tail_from``: None, a step (the running max of ``||d(x_t, x_e)||^2`` from it on), or a
        :class:`~roa_gym.criteria.Criterion` (the running max of its per-state loss from its first step on).
        """
        r0 = render_seconds()
        # the copies first: a MuJoCo env imports mujoco as it is made, and the warnings' handler needs it imported
        self._grow(min(self.n_envs, x0.shape[0]))
        with mujoco_warnings_logged():
            parts = [self._run_chunk(x0[s:s + self.n_envs], horizon, tail_from=tail_from, record=record,
                                     row0=row0 + s) for s in range(0, x0.shape[0], self.n_envs)]
        self.render_s += render_seconds() - r0
        return _concat(parts)

    def _run_chunk(self, x0: np.ndarray, horizon: int, *, tail_from: Any, record: bool,
                   row0: int) -> Rollout:
        b, n = x0.shape
        self._grow(b)
        if self._div_errors is None:
            self._div_errors = _divergence_errors()
        envs, getters, unstable, spec = self.envs[:b], self._get_state[:b], self._unstable[:b], self.spec
        step_of = self._step[:b]
        crit = None
        if tail_from is not None and not isinstance(tail_from, (int, np.integer)):
            crit, tail_from = tail_from, tail_from.start
        loss_of = spec.loss if crit is None else (lambda s: crit.state_loss(spec, s))
        obs, state = self._reset(x0, row0)
        active = np.ones(b, bool)
        term = np.zeros(b, bool)
        div = np.zeros(b, bool)
        steps = np.zeros(b, np.int64)
        ret = np.zeros(b)
        tail = np.full(b, -np.inf) if tail_from is not None else None
        if tail_from == 0:
            tail = loss_of(state)
        states = actions = None
        if record:
            states = np.empty((b, horizon + 1, n))
            states[:, 0] = state
        zero = None if self.act is not None else _zero_action(envs[0].action_space)
        # A stateful policy (internal frame stack, recurrent state) starts new episodes here and sees the
        # whole chunk every step, in a fixed row order (frozen copies repeat their last observation, and
        # their actions are dropped); a stateless one sees the running copies only.
        stateful = bool(getattr(self.policy, "stateful", False))
        if self.act is not None and callable(getattr(self.policy, "reset", None)):
            self.policy.reset()
        all_rows = np.arange(b)
        bound = spec.divergence_bound
        stepper = self._batched()
        if stepper is not None:  # the observations as one array, stepped by the batched stepper
            obs = stack_obs(obs) if isinstance(obs, list) else obs
            pending: list[tuple[np.ndarray, Any]] = []  # (rows, reward inputs) per step: rewards once per chunk
        for t in range(1, horizon + 1):
            idx = np.flatnonzero(active)
            if idx.size == 0:  # everyone frozen: the state stays put until T
                if record:
                    states[:, t:] = state[:, None]
                if tail is not None:
                    np.maximum(tail, loss_of(state), out=tail)
                break
            t_act = time.perf_counter()
            if self.act is not None:
                if stateful:
                    a = np.asarray(self._act(obs if stepper is not None else [obs[i] for i in all_rows]))[idx]
                else:
                    a = self._act_blocks(obs[idx] if stepper is not None else [obs[i] for i in idx])
            else:
                a = [zero] * idx.size
            t_env = time.perf_counter()
            self.policy_s += t_env - t_act
            if record:
                if actions is None:
                    shape = np.shape(a[0])
                    actions = np.full((b, horizon, *shape), np.nan)
                actions[idx, t - 1] = np.asarray(a, dtype=np.float64).reshape(idx.size, *actions.shape[2:])
            new = state[idx]  # a copy: rows stay at the old state where a step raised
            done_now = np.zeros(idx.size, bool)
            raised = np.zeros(idx.size, bool)
            if stepper is not None:
                o, r, term_now, raised, st = stepper.step(idx, a)
                ok = ~raised
                obs[idx[ok]] = o[ok]
                pending.append((idx[ok], r[ok]))
                new[ok] = st[ok]
                done_now[ok] = term_now[ok]
            for j, i in enumerate(idx if stepper is None else ()):
                try:
                    o, r, terminated, _truncated, _ = step_of[i](a[j])
                except self._div_errors:
                    raised[j] = True
                    continue
                if unstable[i] is not None and unstable[i]():  # MuJoCo reset itself after blowing up
                    raised[j] = True
                    continue
                obs[i] = o
                ret[i] += float(r)
                new[j] = getters[i]()
                done_now[j] = terminated
            self.env_s += time.perf_counter() - t_env
            steps[idx] = t
            self.env_steps += int(idx.size)
            # divergence, vectorised over the running copies: a physics error, a non-finite state (the
            # copy keeps its last finite state), or a state beyond the divergence bound
            finite = np.all(np.isfinite(new), axis=1)
            with np.errstate(invalid="ignore"):
                far = np.max(np.abs(spec.diff(np.where(finite[:, None], new, 0.0))), axis=1) > bound
            bad = raised | ~finite | far
            ok_rows = idx[finite & ~raised]
            state[ok_rows] = new[finite & ~raised]
            div[idx[bad]] = True
            term[idx[~bad & done_now]] = True
            active[idx[bad | done_now]] = False
            if tail is not None and t >= tail_from:
                np.maximum(tail, loss_of(state), out=tail)
            if record:
                states[:, t] = state
        if stepper is not None:  # the returns, step by step in order (the same sums as one step at a time)
            for (rows, _), r in zip(pending, stepper.rewards([q for _, q in pending])):
                ret[rows] += r
        return Rollout(final=state, terminated=term, diverged=div, steps=steps, returns=ret, tail=tail,
                       states=states, actions=actions)


    def _reset(self, x0: np.ndarray, row0: int) -> tuple[list[Any] | np.ndarray, np.ndarray]:
        """Reset the first ``len(x0)`` copies to x0 (row i seeded ``seed + row0 + i``): their observations (a list,
        or one array where the batched stepper resets them) and states (b, n)."""
        b, n = x0.shape
        stepper = self._batched()
        if stepper is not None and stepper.resets and all(v is not None for v in self._validate[:b]):
            rows = np.arange(b)
            done = stepper.reset(rows, np.stack([self._validate[i](x0[i]) for i in rows]))
            if done is not None and done[1].shape == (b, n):
                return done
        obs: list[Any] = [None] * b
        state = np.empty((b, n))
        for i, env in enumerate(self.envs[:b]):
            obs[i], _ = env.reset(seed=self.seed + row0 + i, options={"state": x0[i]})
            state[i] = _checked_state(self._get_state[i](), n)
        return obs, state

    def _act(self, obs: list[Any] | np.ndarray) -> Any:
        a = self.act(obs if isinstance(obs, np.ndarray) else stack_obs(obs))
        if len(a) != len(obs):
            raise ValueError(
                f"expected the policy to return one action per observation ({len(obs)}), "
                f"actual value: {len(a)} actions; act() must be batched"
            )
        return a

    def _act_blocks(self, obs: list[Any] | np.ndarray) -> Any:
        """Actions of a stateless policy, evaluated in blocks of exactly ``act_batch`` rows (padded), so that
        a row's action does not depend on how many rows share its call. ``obs``: a list of observations, or
        their stacked array (the batched stepper's)."""
        m = self.act_batch
        if m == "auto":
            m = self.act_batch = auto_act_batch(obs[0])
        if not m:
            return self._act(obs)
        out = []
        for s in range(0, len(obs), m):
            block = obs[s:s + m]
            k = len(block)
            if isinstance(block, np.ndarray):
                padded = block if k == m else np.concatenate([block, np.repeat(block[-1:], m - k, axis=0)])
            else:
                padded = block + [block[-1]] * (m - k)
            out.append(np.asarray(self._act(padded))[:k])
        return out[0] if len(out) == 1 else np.concatenate(out, axis=0)


#: policy block rows of ``act_batch="auto"``: image observations, others
AUTO_ACT_BATCH = {"image": 16, "vector": 64}


def auto_act_batch(obs: Any) -> int:
    """The policy block of ``act_batch="auto"`` for one observation: 16 rows where it holds an image (a uint8
    array of 2 or more axes, or a dict with one), else 64. The same kind of observation on every worker gives
    the same block, so outcomes stay independent of ``n_envs`` and ``workers``."""
    parts = obs.values() if isinstance(obs, dict) else (obs,)
    image = any(np.asarray(v).dtype == np.uint8 and np.ndim(v) >= 2 for v in parts)
    return AUTO_ACT_BATCH["image" if image else "vector"]


def _step_fn(env: Any) -> Callable[[Any], Any]:
    """``env.step``, or the base env's ``step`` where every wrapper above it changes nothing in a step of a pool's
    copy (:func:`roa_gym.wrappers.step_neutral`). The same outcome, without a Python call per wrapper per row per
    step."""
    import gymnasium as gym

    e, seen = env, 0
    while isinstance(e, gym.Wrapper) and seen < 100:
        if not step_neutral(e):
            return env.step
        e, seen = e.env, seen + 1
    return e.step if e is not env and isinstance(e, gym.Env) else env.step


def _clonable(env: Any) -> bool:
    """Whether a deep copy of ``env`` is the env its factory would build: a dm_control env behind shimmy, with no
    renderer, whose wrappers are step-neutral or flatten its observation (all of them hold no more than settings and
    the episode's state, which every rollout's seeded reset overwrites)."""
    import gymnasium as gym

    from roa_gym.wrappers.pixels import FlattenDictObservation

    e = env
    while isinstance(e, gym.Wrapper):
        if not (step_neutral(e) or type(e) is FlattenDictObservation):
            return False
        e = e.env
    return (type(e).__name__ == "DmControlCompatibilityV0" and type(e).__module__.startswith("shimmy.")
            and getattr(e, "render_mode", None) is None and getattr(env, "render_mode", None) is None)


def _reset_validator(env: Any) -> Callable[[Any], np.ndarray] | None:
    """The copy's :meth:`ResetToState.validate <roa_gym.wrappers.ResetToState.validate>` (what its reset writes for
    x0: checked, angles wrapped), or None."""
    from roa_gym.wrappers import ResetToState

    e = env
    while e is not None:
        if type(e) is ResetToState:
            return e.validate
        e = getattr(e, "env", None)
    return None


def _state_getter(env: Any) -> Callable[[], np.ndarray]:
    getter = None
    if hasattr(env, "get_wrapper_attr"):
        try:
            getter = env.get_wrapper_attr("get_state")
        except AttributeError:
            getter = None
    if getter is None:
        getter = getattr(env, "get_state", None)
    if getter is None:
        raise StateNotSettable(
            f"expected an env with get_state() and reset(options={{'state': x0}}), actual value: "
            f"{env!r}; wrap it with roa_gym.wrappers.ResetToState or give a roa_gym Task"
        )
    return getter


def _checked_state(s: Any, n: int) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64).reshape(-1)
    if s.shape[0] != n:
        raise ValueError(
            f"expected get_state() of length {n} (the spec's coordinates), actual length: {s.shape[0]}; "
            f"give GymClosedLoop the spec of this env"
        )
    return s


def _concat(parts: Sequence[Rollout]) -> Rollout:
    if len(parts) == 1:
        return parts[0]

    def cat(name: str) -> np.ndarray | None:
        vals = [getattr(p, name) for p in parts]
        if any(v is None for v in vals):
            return None
        return np.concatenate(vals, axis=0)

    return Rollout(**{k: cat(k) for k in ("final", "terminated", "diverged", "steps", "returns", "tail",
                                          "states", "actions")})


def _empty(n: int, horizon: int, tail: bool, record: bool) -> Rollout:
    return Rollout(final=np.zeros((0, n)), terminated=np.zeros(0, bool), diverged=np.zeros(0, bool),
                   steps=np.zeros(0, np.int64), returns=np.zeros(0), tail=np.zeros(0) if tail else None,
                   states=np.zeros((0, horizon + 1, n)) if record else None,
                   actions=np.zeros((0, horizon)) if record else None)


# ---- worker processes -------------------------------------------------------------------------------
def _worker_pool(env_fn: Callable[[], Any], policy_src: Any, spec: StateSpec, n_envs: int, seed: int,
                 act_batch: int | None, batched: bool = True) -> _EnvPool:
    """One worker's env copies and policy, built once when the worker starts (a process or a Ray actor, see
    :mod:`roa_gym.backends`): the policy is loaded there from its source (a :class:`PolicyLoader` or a path)."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    policy = _resolve_policy(policy_src)
    if "torch" in sys.modules:  # again: loading the policy may have imported torch
        sys.modules["torch"].set_num_threads(1)
    return _EnvPool(env_fn, policy, spec, n_envs, seed, act_batch=act_batch, batched=batched)


# ---- the closed loop --------------------------------------------------------------------------------
class GymClosedLoop:
    """A black-box closed loop: B gymnasium env copies in lockstep under one batched policy.

    Args:
        env_fn_or_task: a :class:`roa_gym.tasks.Task` (its ``make_env`` builds each copy and its
            ``spec`` is the default spec) or a zero-argument callable returning an env that offers
            ``reset(options={"state": x0})`` and ``get_state()`` (e.g. wrapped with
            :class:`roa_gym.wrappers.ResetToState`).
        policy: the black box, deterministic and batched: an object with ``act(obs_batch) ->
            action_batch`` (a :class:`roa_gym.policies.Policy`), a plain callable with the same
            signature, a :class:`PolicyLoader`, a path for ``roa_gym.policies.load_policy``, or
            ``None`` for an autonomous env (each copy then steps with a zero or zero-size action,
            which such an env ignores). The observation batch is ``np.stack`` of the copies'
            observations (per key for dict observations), actions come back with one row per copy.
        spec: the state spec; default the task's spec, else the registered spec of the env id.
        n_envs: env copies per process; larger batches are chunked.
        workers: rollout workers. ``1`` (with the default backend) rolls out in this process. Otherwise
            that many workers start (see ``backend``), each with its own pool of ``n_envs`` copies and its
            own policy, built once when the worker starts, and every batch is spread over them: cut into
            pieces of at most ``n_envs`` rows, contiguous shares per worker, reassembled in row order (one
            code path for every backend). The env factory and the policy travel to the workers once, by
            pickle: give a Task or a module-level function (or ``functools.partial``), and a
            :class:`PolicyLoader` or a path (the policy is then loaded in each worker) or a picklable
            policy. Call :meth:`close` (or use ``with``) to stop the workers.
        seed: reset seeds are ``seed + row`` for each row of a batch.
        start_method: multiprocessing start method of the process backend ("spawn" or "forkserver";
            "fork" is unsafe with torch threads and EGL contexts).
        act_batch: rows per call of a stateless policy (the last block padded), so that its actions do not
            depend on ``n_envs`` or ``workers`` (see the module docstring). ``"auto"`` (default): 16 for image
            observations (a CNN row costs about 0.5 ms, so a 64-row block for the few rows of a
            finite-difference call was mostly padding), else 64 (an MLP row costs next to nothing, a call
            does). None: one call per step on the running copies, whatever their number (not exact).
        backend: where the workers run (:mod:`roa_gym.backends`). ``"inline"``: this process (``workers=1``
            only). ``"process"``: worker processes on this machine (a ``ProcessPoolExecutor``); a worker that
            dies fails the call with :class:`~roa_gym.errors.RolloutWorkerDied`. ``"ray"``: ``workers`` Ray
            actors (one CPU each) anywhere on the Ray cluster; an actor that dies is restarted and its share
            rerun, with the same outcome. None (default): ``"inline"`` for one worker, else ``"process"``.
            Outcomes are the same bits on every backend (the seeds and policy blocks above).
        batched: step MuJoCo copies whose step :mod:`roa_gym.batched_mujoco` reproduces (gymnasium's
            InvertedPendulum-v5, dm_control's cartpole) through their ``MjData`` at once, with observations built
            from the batch: the same bits as ``env.step`` row by row, several times faster (default True; False
            steps every copy through its env, for comparison).
        ray_address: for ``backend="ray"`` when this process has not joined Ray yet: None (``ray.init()``'s
            choice: ``$RAY_ADDRESS``, the cluster ``ray start`` runs here, else a new local Ray), ``"auto"``
            or ``"host:port"``.

    Attributes:
        spec: the state spec.
        env_steps: env steps taken so far, all processes together.

    Raises:
        StateNotSettable: the env offers no ``get_state()``.
        SpecError: no spec given and none registered for the env id.
    """

    def __init__(self, env_fn_or_task: Any, policy: Any, spec: StateSpec | None = None, n_envs: int = 64,
                 workers: int = 1, seed: int = 0, *, start_method: str = "spawn", act_batch: int | str | None = "auto",
                 backend: str | None = None, ray_address: str | None = None, batched: bool = True) -> None:
        self.batched = bool(batched)
        if isinstance(n_envs, bool) or int(n_envs) != n_envs or int(n_envs) < 1:
            raise ValueError(f"expected n_envs >= 1, actual value: {n_envs!r}")
        if act_batch is not None and act_batch != "auto" and (
                isinstance(act_batch, bool) or not isinstance(act_batch, int) or act_batch < 1):
            raise ValueError(f"expected act_batch >= 1 (an integer), 'auto' or None, actual value: {act_batch!r}")
        self.act_batch = act_batch
        if isinstance(workers, bool) or int(workers) != workers or int(workers) < 1:
            raise ValueError(f"expected workers >= 1, actual value: {workers!r}")

        self.backend = check_backend(backend, int(workers))
        self.ray_address = ray_address
        self.task = None
        if hasattr(env_fn_or_task, "make_env") and hasattr(env_fn_or_task, "spec"):
            self.task = env_fn_or_task
            env_fn = env_fn_or_task.make_env
            spec = spec or env_fn_or_task.spec
        elif callable(env_fn_or_task):
            env_fn = env_fn_or_task
        else:
            raise TypeError(
                f"expected a roa_gym Task or a zero-argument env factory, actual value: "
                f"{type(env_fn_or_task).__name__}; e.g. GymClosedLoop(load_task('pendulum-v1'), policy)"
            )
        self.env_fn = env_fn
        self.n_envs = int(n_envs)
        self.workers = int(workers)
        self.seed = int(seed)
        self.start_method = start_method
        self._policy_src = policy
        first_env = None
        if spec is None:
            first_env = env_fn()
            spec = _spec_of(first_env)
        self.spec: StateSpec = spec
        self._workers: Any = None  # a roa_gym.backends backend
        self._worker_steps = 0
        self._worker_clock = {"policy_s": 0.0, "env_s": 0.0, "render_s": 0.0}
        self._pool: _EnvPool | None = None
        if self.backend == "inline":
            self._pool = _EnvPool(env_fn, _resolve_policy(policy), spec, self.n_envs, self.seed, first_env,
                                  act_batch=self.act_batch, batched=self.batched)
        else:
            if first_env is not None:
                _state_getter(first_env)  # fail early, here, rather than in a worker
                first_env.close()
            self._start_workers()

    # ---- ClosedLoop -----------------------------------------------------------------------------
    def simulate(self, x0: np.ndarray, horizon: int, *, delta: float, tail_from: int | None = None,
                 criterion: Any = None) -> Outcome:
        """Roll out x0 (B, n) for ``horizon`` steps and score it (the failure rule of docs/method.md §1).

        The loss is ``||d(x_T, x_e)||^2`` or, with ``tail_from``, the running max of
        ``||d(x_t, x_e)||^2`` over ``t >= tail_from`` (computed from ``get_state()`` each step). A
        :class:`~roa_gym.criteria.Criterion` replaces both, and delta: the running max of its per-state loss
        from its first step on, against its threshold.
        """
        ro = self.rollout(x0, horizon, tail_from=tail_from, criterion=criterion)
        if criterion is not None:
            delta = criterion.threshold
            loss = ro.tail if criterion.start is not None else criterion.state_loss(self.spec, ro.final)
        else:
            loss = ro.tail if tail_from is not None else self.spec.loss(ro.final)
        return score(self.spec, delta, loss, ro.final, diverged=ro.diverged, terminated=ro.terminated,
                     steps=ro.steps, horizon=horizon)

    def rollout(self, x0: np.ndarray, horizon: int, *, tail_from: int | None = None,
                return_trajectories: bool = False, criterion: Any = None) -> Rollout:
        """Roll out x0 (B, n) for ``horizon`` steps; trajectories on request.

        ``criterion`` (a :class:`~roa_gym.criteria.Criterion`, replacing ``tail_from``): ``tail`` is the running
        max of its per-state loss from its first step on.

        Returns:
            A :class:`Rollout` (``states`` (B, T+1, n) and ``actions`` only with
            ``return_trajectories=True``).
        """
        if isinstance(horizon, bool) or int(horizon) != horizon or int(horizon) < 1:
            raise ValueError(f"expected horizon T >= 1, actual value: {horizon!r}")
        horizon = int(horizon)
        if tail_from is not None and not 1 <= int(tail_from) <= horizon:
            raise ValueError(f"expected 1 <= tail_from <= T={horizon}, actual value: {tail_from!r}")
        if criterion is not None:
            if criterion.start is not None and not 0 <= criterion.start <= horizon:
                raise ValueError(f"expected the criterion's first step in [0, T={horizon}], actual value: "
                                 f"{criterion.start!r}")
            tail_from = criterion if criterion.start is not None else None
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.ndim == 2 and x0.shape[0] == 0 and x0.shape[1] == self.spec.n:
            return _empty(self.spec.n, horizon, tail_from is not None, return_trajectories)
        x0 = self.spec.validate_state(x0, batch=True)
        if self._pool is not None:
            return self._pool.run(x0, horizon, tail_from=tail_from, record=return_trajectories)
        return self._run_workers(x0, horizon, tail_from, return_trajectories)

    @property
    def observation_memory(self) -> str | None:
        """What the policy's input remembers beyond the current state: None (nothing: each step's action is a
        function of the state), ``"repeat"`` (a frame stack that a reset fills with its first observation) or
        ``"history"`` (a zero-padded stack, or a stateful policy: recurrent, or its own frame stack). The
        invariant-set search reads it (:func:`roa_gym.search.estimate_roa`'s ``invariant``): a k-step map that
        resets at its start is the closed loop's only where nothing is remembered, and for a repeated stack only
        at k = 1 (:func:`roa_gym.wrappers.pixels.observation_memory`). From the task where the loop has one, else
        from an env of the factory's; a policy given by path to workers is not loaded here, and counts as
        stateless unless it says otherwise."""
        if "_memory" not in self.__dict__:
            policy = self._pool.policy if self._pool is not None else self._policy_src
            if bool(getattr(policy, "stateful", False)):
                self._memory = "history"
            elif self.task is not None:
                fs, pad = int(getattr(self.task, "frame_stack", 1)), getattr(self.task, "frame_pad", "reset")
                self._memory = None if fs <= 1 else ("repeat" if pad == "reset" else "history")
            else:
                from roa_gym.wrappers.pixels import observation_memory

                pool_envs = self._pool.envs if self._pool is not None else []
                env = pool_envs[0] if pool_envs else self.env_fn()
                try:
                    self._memory = observation_memory(env)
                finally:
                    if not pool_envs:
                        env.close()
        return self._memory

    def timing(self) -> dict | None:
        """Seconds so far in the policy (``policy_s``), in env steps, rendering included (``env_s``), and rendering
        frames, resets included (``render_s``); with workers, their clocks summed (worker seconds, not wall time)."""
        if self._pool is None:
            return {k: float(v) for k, v in self._worker_clock.items()}
        return {"policy_s": float(self._pool.policy_s), "env_s": float(self._pool.env_s),
                "render_s": float(self._pool.render_s)}

    @property
    def env_steps(self) -> int:
        """Env steps taken so far (all workers; a share a Ray actor lost and reran counts once)."""
        if self._pool is not None:
            return self._pool.env_steps
        return int(self._worker_steps)

    # ---- workers --------------------------------------------------------------------------------
    def _start_workers(self) -> None:
        args = (self.env_fn, self._policy_src, self.spec, self.n_envs, self.seed, self.act_batch, self.batched)
        self._workers = start_backend(self.backend, _worker_pool, args, self.workers, start_method=self.start_method,
                                      address=self.ray_address)

    def _run_workers(self, x0: np.ndarray, horizon: int, tail_from: int | None, record: bool) -> Rollout:
        """Cut the batch into pieces of at most ``n_envs`` rows, give each worker a contiguous share, and
        reassemble the answers in row order (the one split of every backend)."""
        if self._workers is None:
            raise RuntimeError(f"expected an open {self!r}, actual value: closed; build a new one")
        B = x0.shape[0]
        # pieces of at most n_envs rows, a multiple of the workers in number where the rows allow it, so that
        # every worker gets the same number of rows (+-1 per piece): 33 rows on 2 workers of 16 copies are
        # 4 pieces of 8-9, two each, not 3 pieces of 11 (22 rows against 11)
        k = min(B, self.workers * math.ceil(math.ceil(B / self.n_envs) / self.workers))
        bounds = np.linspace(0, B, k + 1).round().astype(int)
        pieces = [(int(bounds[j]), x0[bounds[j]:bounds[j + 1]]) for j in range(k) if bounds[j + 1] > bounds[j]]
        shares: list[list[int]] = [[] for _ in range(self.workers)]
        for j in range(len(pieces)):
            shares[j * self.workers // len(pieces)].append(j)  # contiguous, balanced
        requests = [([pieces[j] for j in js], horizon, tail_from, record) for js in shares if js]
        parts: list[Rollout] = []
        for outs, steps, policy_s, env_s, render_s in self._workers.map(requests):  # in request order: row order
            parts.extend(outs)
            self._worker_steps += int(steps)
            self._worker_clock["policy_s"] += float(policy_s)
            self._worker_clock["env_s"] += float(env_s)
            self._worker_clock["render_s"] += float(render_s)
        return _concat(parts)

    # ---- lifetime -------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the env copies and stop the worker processes."""
        if self._pool is not None:
            self._pool.close()
        workers, self._workers = self._workers, None
        if workers is not None:
            workers.close()

    def __enter__(self) -> GymClosedLoop:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover  (best effort at interpreter exit)
        try:
            if getattr(self, "_workers", None) is not None:
                self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        name = getattr(self.task, "name", None) or getattr(self.env_fn, "__name__", type(self.env_fn).__name__)
        backend = "" if self.backend in ("inline", "process") else f", backend={self.backend!r}"
        return f"GymClosedLoop({name!r}, n_envs={self.n_envs}, workers={self.workers}{backend})"


def _spec_of(env: Any) -> StateSpec:
    env_spec = getattr(getattr(env, "unwrapped", env), "spec", None) or getattr(env, "spec", None)
    env_id = getattr(env_spec, "id", None)
    if env_id is None:
        raise SpecError(f"expected a spec= for an env without a registered id, actual value: {env!r}; "
                        f"pass GymClosedLoop(..., spec=StateSpec(...))")
    return get_spec(env_id)
