"""Batched classic-control stepping: every row's step in numpy at once, no Python-level ``env.step`` per row.

A rollout through gymnasium's classic-control envs pays, per row and per step, for the env's ``step`` in Python
(about ten numpy scalar operations, each far dearer than the arithmetic) while the physics is a few floating-point
operations. :func:`classic_stepper` recognises a pool of copies whose step it reproduces exactly and returns a
:class:`~roa_gym.batched_mujoco.BatchedStepper` that computes the step of all rows from a (n, B) array of their
states with the same floating-point operations in the same order and precision as the env, one numpy call per
operation for all rows. The outcome is the same bits as ``env.step`` one row at a time: states, observations (float32),
rewards, terminations (``tests/test_batched_classic.py`` checks them, and the rollouts of real agents).

Supported (anything else returns None and the env is stepped as before):

- gymnasium's ``Pendulum-v1`` (``PendulumEnv``): ``u = clip(a, -max_torque, max_torque)[0]`` in the action's dtype;
  the cost ``angle_normalize(th)**2 + 0.1 * thdot**2 + 0.001 * u**2``; ``thdot += (3g/2l sin th + 3/(ml^2) u) dt``,
  clipped to ``max_speed``; ``th += thdot dt``; observation ``(cos th, sin th, thdot)`` float32; never terminated.
- gymnasium's ``CartPole-v1`` (``CartPoleEnv``), both integrators (``"euler"``, anything else semi-implicit), either
  reward (``sutton_barto_reward``): the env's ``temp``, ``thetaacc``, ``xacc``; terminated beyond ``x_threshold`` or
  ``theta_threshold_radians``; the reward of ``steps_beyond_terminated`` (kept per row, with the env's warning when a
  terminated row is stepped again); observation the state in float32. An action the env's ``Discrete`` space does
  not contain raises the env's ``AssertionError``.

Where the float operations need care (measured on many random states in the tests): a numpy scalar's ``x ** 2`` is
libm's ``pow(x, 2)``, not the ``x * x`` that ``array ** 2`` computes (they differ in the last bit for about 0.1% of
values), so the batch raises to an array of twos; ``np.sin``/``np.cos`` of a numpy scalar and of an array run the same
ufunc loop. Once per process :func:`_vector_ops_exact` checks, on a few thousand values, that these vectorised
calls give the scalar calls' bits on this machine (a SIMD build could differ); where one does not, that operation is
computed row by row with the scalar call (still far cheaper than ``env.step``).

Wrappers between the base env and the outside must be step-neutral (:func:`roa_gym.wrappers.step_neutral`), and
``render_mode`` None; the class must be gymnasium's own (a subclass may change the step), with no ``step`` or
``_get_obs`` set on the instance, and its parameters (read from each copy: ``g, m, l, dt, max_speed, max_torque``;
``gravity, masscart, masspole, total_mass, length, polemass_length, force_mag, tau, kinematics_integrator`` and the
thresholds) plain Python numbers equal across copies. A row whose ``state`` is not a float64 vector of the env's
length, an action batch the vectorised step would type differently from one row at a time (not one array of one
dtype), or numpy's error state set to raise or call, are stepped by the env's own ``step``.

The env copies stay consistent: resets still go through them (``ResetToState``), and the stepper notices a reset (or
any new ``state`` object written to a copy) by identity and reloads that row. Each stepped row's ``state`` (and
Pendulum's ``last_u``, CartPole's ``steps_beyond_terminated``) are written back to the copy once per chunk, by
:meth:`ClassicStepper.sync`, which :meth:`~ClassicStepper.rewards` calls: the rollout calls ``rewards`` once at the
end of each chunk. (Writing back every step costs more than the vectorised step itself; measured.)
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from roa_gym.batched_mujoco import BatchedStepper, _stack

__all__ = ["ClassicStepper", "classic_stepper"]

_STALE = object()  # a row's "last seen state": never the env's, so the row is reloaded from its env
_FLOATS = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


@functools.cache
def _vector_ops_exact() -> dict[str, bool]:
    """Whether numpy's vectorised ``sin``, ``cos`` and ``power(x, 2)`` give the bits of the same call on a numpy
    scalar, one value at a time, on this machine (checked once per process on 4000 values per dtype)."""
    rng = np.random.default_rng(12345)
    x = np.concatenate([rng.uniform(-10, 10, 2000), rng.uniform(-1e4, 1e4, 1000), rng.normal(0, 1e-3, 1000)])
    out = {}
    for name, fn in (("sin", np.sin), ("cos", np.cos)):
        out[name] = fn(x).tobytes() == np.array([fn(v) for v in x]).tobytes()
    for dt in (np.float64, np.float32):
        xs = x.astype(dt)
        two = np.full(xs.shape, 2, dt)
        out[f"pow2_{np.dtype(dt).name}"] = (np.power(xs, two).tobytes()
                                            == np.array([v ** 2 for v in xs], dtype=dt).tobytes())
    return out


class ClassicStepper(BatchedStepper):
    """Steps rows of a pool of classic-control env copies in numpy (see the module docstring).

    Args:
        bases: the copies' base envs (``env.unwrapped``), in the pool's order.

    Subclasses give ``n`` (the state length), :meth:`_compute` and, where the env keeps more than ``state``,
    :meth:`_load_extra` and :meth:`_sync_extra`.
    """

    kind = "classic control"
    n = 0
    obs_dim = 0
    #: resets go through the envs (``ResetToState``: their seeded reset, then the state written)
    resets = False

    def __init__(self, bases: Sequence[Any]) -> None:  # no MjModel: BatchedStepper's own fields do not apply
        self.bases = list(bases)
        size = len(self.bases)
        self._s = np.zeros((self.n, size))  # one row per coordinate: each column slice of rows is contiguous
        self._seen: list[Any] = [_STALE] * size  # the state object each row's cache came from (or was written to)
        self._dirty = np.zeros(size, bool)  # stepped here since the last sync
        self._exact = _vector_ops_exact()

    def __len__(self) -> int:
        return len(self.bases)

    # ---- the cache of the rows' states ------------------------------------------------------------
    def _refresh(self, rows: np.ndarray) -> np.ndarray:
        """Reload the rows whose env holds a state object this stepper has not seen (a reset); returns a mask of the
        rows that must be stepped by their env (a state that is not a float64 vector of length n)."""
        odd = np.zeros(rows.size, bool)
        bases, seen, n = self.bases, self._seen, self.n
        for j, i in enumerate(rows.tolist()):
            st = bases[i].state
            if st is seen[i]:
                continue
            if not (type(st) is np.ndarray and st.dtype == np.float64 and st.shape == (n,)) or not self._load_extra(i):
                odd[j] = True
                seen[i] = _STALE
                continue
            self._s[:, i] = st
            seen[i] = st
            self._dirty[i] = False
        return odd

    def _load_extra(self, i: int) -> bool:
        """Read what else the env keeps for row i; False where it is not one this stepper models."""
        return True

    def _sync_extra(self, i: int) -> None:
        """Write what else the env keeps for row i."""

    def states(self, rows: np.ndarray) -> np.ndarray:
        """The rows' states, float64 (k, n): what the env's ``state`` holds (after the rows' pending steps)."""
        rows = np.asarray(rows, dtype=np.int64)
        odd = self._refresh(rows)
        out = np.ascontiguousarray(self._s[:, rows].T)
        for j in np.flatnonzero(odd):
            out[j] = np.asarray(self.bases[rows[j]].state, dtype=np.float64)
        return out

    def sync(self) -> None:
        """Write every row stepped here since the last sync back to its env: ``state`` (a new float64 array, as the
        env's step makes) and what else the env's step leaves."""
        for i in np.flatnonzero(self._dirty).tolist():
            self._sync_row(i)

    def _sync_row(self, i: int) -> None:
        st = self._s[:, i].copy()
        self.bases[i].state = st
        self._seen[i] = st
        self._sync_extra(i)
        self._dirty[i] = False

    def rewards(self, parts: Sequence[Any]) -> list[np.ndarray]:  # noqa: D102 - see BatchedStepper.rewards
        self.sync()  # the rollout's chunk ends here: the copies get their states
        return [np.asarray(r) for r in parts]

    # ---- a step ----------------------------------------------------------------------------------
    def _actions(self, actions: Any, k: int) -> np.ndarray | None:
        """The actions as one array, or None where one array would type them otherwise than row by row (a list of
        actions of different dtypes or shapes)."""
        if isinstance(actions, np.ndarray):
            return actions if actions.shape[:1] == (k,) else None
        arrs = [np.asarray(a) for a in actions]
        if not arrs or len(arrs) != k or any(a.dtype != arrs[0].dtype or a.shape != arrs[0].shape for a in arrs):
            return None
        return np.stack(arrs)

    def step(self, rows, actions):  # noqa: D102 - see BatchedStepper.step
        rows = np.asarray(rows, dtype=np.int64)
        k = rows.size
        odd = self._refresh(rows)
        err = np.geterr()
        a = self._actions(actions, k) if not any(v in ("raise", "call") for v in err.values()) else None
        if a is None or not self._valid(a):
            odd[:] = True
        out = self._empty(k)
        vec = ~odd
        if vec.any():
            sel = rows if not odd.any() else rows[vec]
            res = self._compute(sel, a if not odd.any() else a[vec])
            for o, r in zip(out, res):
                o[vec] = r
            self._dirty[sel] = True
        for j in np.flatnonzero(odd).tolist():  # the env's own step for these rows
            i = int(rows[j])
            if self._dirty[i]:  # the env first gets the state this stepper took it to
                self._sync_row(i)
            o, r, t, _, _ = self.bases[i].step(actions[j])
            st = self.bases[i].state
            out[0][j], out[1][j], out[2][j] = o, r, t
            out[4][j] = np.asarray(st, dtype=np.float64)
            self._seen[i] = _STALE
        obs, rew, term, state = out[0], out[1], out[2], out[4]
        return obs, rew, term, out[3], state

    def _empty(self, k: int) -> list[np.ndarray]:
        return [np.empty((k, self.obs_dim), np.float32), np.empty(k), np.zeros(k, bool), np.zeros(k, bool),
                np.empty((k, self.n))]

    def _valid(self, a: np.ndarray) -> bool:
        """Whether the vectorised step types these actions as the env does row by row (else: the env's step)."""
        return True

    def _compute(self, rows: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step the (refreshed, ordinary) rows: update ``self._s[:, rows]`` and return (obs, reward, terminated,
        raised, state)."""
        raise NotImplementedError  # pragma: no cover

    def _pow2(self, x: np.ndarray) -> np.ndarray:
        """``x ** 2`` as a numpy scalar computes it (libm's ``pow``), element by element."""
        if self._exact.get(f"pow2_{x.dtype.name}", False):
            return np.power(x, np.full(x.shape, 2, x.dtype))
        return np.array([v ** 2 for v in x], dtype=x.dtype)

    def _trig(self, name: str, x: np.ndarray) -> np.ndarray:
        fn = getattr(np, name)
        if self._exact[name]:
            return fn(x)
        return np.array([fn(v) for v in x], dtype=x.dtype)


class _Pendulum(ClassicStepper):
    kind = "gymnasium Pendulum"
    n = 2
    obs_dim = 3

    def __init__(self, bases: Sequence[Any], p: dict[str, Any]) -> None:
        super().__init__(bases)
        g, m, l, self.dt = p["g"], p["m"], p["l"], p["dt"]  # noqa: E741 - the env's names
        self.max_speed, self.max_torque = p["max_speed"], p["max_torque"]
        self.c_g = 3 * g / (2 * l)  # the env's sub-expressions, as Python evaluates them there
        self.c_u = 3.0 / (m * l**2)
        self._u = np.zeros(len(self.bases))  # each row's last torque (exact in float64) and its dtype in _FLOATS
        self._udt = np.zeros(len(self.bases), np.int8)

    def _valid(self, a):
        return a.ndim == 2 and a.shape[1] >= 1 and np.result_type(a.dtype, 1.0) in _FLOATS

    def _compute(self, rows, a):
        s = self._s
        th, thdot = s[0, rows], s[1, rows]
        mt = self.max_torque
        u = np.ascontiguousarray(np.clip(a, -mt, mt)[:, 0])
        costs = (self._pow2(((th + np.pi) % (2 * np.pi)) - np.pi) + 0.1 * self._pow2(thdot)
                 + 0.001 * self._pow2(u))
        newthdot = thdot + (self.c_g * self._trig("sin", th) + self.c_u * u) * self.dt
        newthdot = np.clip(newthdot, -self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        s[0, rows] = newth
        s[1, rows] = newthdot
        self._u[rows] = u  # exact: u is float16, float32 or float64
        self._udt[rows] = _FLOATS.index(u.dtype)
        obs = np.empty((rows.size, 3), np.float32)
        obs[:, 0] = self._trig("cos", newth)
        obs[:, 1] = self._trig("sin", newth)
        obs[:, 2] = newthdot
        state = np.empty((rows.size, 2))
        state[:, 0], state[:, 1] = newth, newthdot
        return obs, -costs, np.zeros(rows.size, bool), np.zeros(rows.size, bool), state

    def _sync_extra(self, i):
        self.bases[i].last_u = _FLOATS[self._udt[i]].type(self._u[i])


class _CartPole(ClassicStepper):
    kind = "gymnasium CartPole"
    n = 4
    obs_dim = 4

    def __init__(self, bases: Sequence[Any], p: dict[str, Any]) -> None:
        super().__init__(bases)
        self.p = p
        self.euler = p["kinematics_integrator"] == "euler"
        self.space = bases[0].action_space
        self._beyond = np.full(len(self.bases), -1, np.int64)  # steps_beyond_terminated, -1 for None

    def _load_extra(self, i):
        b = self.bases[i].steps_beyond_terminated
        if b is None:
            self._beyond[i] = -1
            return True
        if type(b) is int and b >= 0:
            self._beyond[i] = b
            return True
        return False

    def _sync_extra(self, i):
        b = int(self._beyond[i])
        self.bases[i].steps_beyond_terminated = None if b < 0 else b

    def _valid(self, a):
        sp = self.space
        if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer) or not np.can_cast(a.dtype, sp.dtype):
            return False
        lo, hi = int(sp.start), int(sp.start) + int(sp.n)
        if not bool(np.all((a >= lo) & (a < hi))):
            bad = a[np.flatnonzero((a < lo) | (a >= hi))[0]]
            raise AssertionError(f"{bad!r} ({type(bad)}) invalid")  # the env's assertion
        return True

    def _compute(self, rows, a):
        p = self.p
        s = self._s
        x, x_dot, theta, theta_dot = s[0, rows], s[1, rows], s[2, rows], s[3, rows]
        fm = p["force_mag"]
        force = np.where(a == 1, fm, -fm)
        costheta = self._trig("cos", theta)
        sintheta = self._trig("sin", theta)
        pml, tm, tau = p["polemass_length"], p["total_mass"], p["tau"]
        temp = (force + pml * np.square(theta_dot) * sintheta) / tm
        thetaacc = (p["gravity"] * sintheta - costheta * temp) / (
            p["length"] * (4.0 / 3.0 - p["masspole"] * np.square(costheta) / tm))
        xacc = temp - pml * thetaacc * costheta / tm
        if self.euler:
            x = x + tau * x_dot
            x_dot = x_dot + tau * xacc
            theta = theta + tau * theta_dot
            theta_dot = theta_dot + tau * thetaacc
        else:
            x_dot = x_dot + tau * xacc
            x = x + tau * x_dot
            theta_dot = theta_dot + tau * thetaacc
            theta = theta + tau * theta_dot
        s[0, rows], s[1, rows], s[2, rows], s[3, rows] = x, x_dot, theta, theta_dot
        xt, tt = p["x_threshold"], p["theta_threshold_radians"]
        term = (x < -xt) | (x > xt) | (theta < -tt) | (theta > tt)
        sb = p["_sutton_barto_reward"]
        reward = np.full(rows.size, 0.0 if sb else 1.0)
        if term.any():
            beyond = self._beyond[rows]
            first = term & (beyond < 0)
            again = term & (beyond >= 0)
            reward[first] = -1.0 if sb else 1.0
            reward[again] = -1.0 if sb else 0.0
            if again.any():
                from gymnasium import logger

                for _ in range(int(np.count_nonzero(again & (beyond == 0)))):
                    logger.warn(
                        "You are calling 'step()' even though this environment has already returned terminated = "
                        "True. You should always call 'reset()' once you receive 'terminated = True' -- any further "
                        "steps are undefined behavior.")
            beyond = np.where(first, 0, np.where(again, beyond + 1, beyond))
            self._beyond[rows] = beyond
        state = np.empty((rows.size, 4))
        state[:, 0], state[:, 1], state[:, 2], state[:, 3] = x, x_dot, theta, theta_dot
        return state.astype(np.float32), reward, term, np.zeros(rows.size, bool), state


_PENDULUM = ("g", "m", "l", "dt", "max_speed", "max_torque")
_CARTPOLE = ("gravity", "masscart", "masspole", "total_mass", "length", "polemass_length", "force_mag", "tau",
             "theta_threshold_radians", "x_threshold")


def _params(bases: Sequence[Any], numbers: Sequence[str], others: Sequence[str] = ()) -> dict[str, Any] | None:
    """The parameters read from each copy, where numbers are plain Python numbers and all are equal across copies."""
    out: dict[str, Any] = {}
    for name in (*numbers, *others):
        vals = [b.__dict__.get(name, _STALE) for b in bases]
        v0 = vals[0]
        if v0 is _STALE:
            return None
        if name in numbers and type(v0) not in (int, float):
            return None
        if any(type(v) is not type(v0) or v != v0 for v in vals[1:]):
            return None
        out[name] = v0
    return out


def classic_stepper(envs: Sequence[Any]) -> ClassicStepper | None:
    """A :class:`ClassicStepper` for these env copies (a rollout pool's), or None where their step is not one this
    module reproduces (see the module docstring)."""
    if not envs:
        return None
    try:
        return _build(envs)
    except Exception:  # noqa: BLE001 - anything unexpected: step the envs as before
        return None


def _build(envs: Sequence[Any]) -> ClassicStepper | None:
    pend = sys.modules.get("gymnasium.envs.classic_control.pendulum")
    cart = sys.modules.get("gymnasium.envs.classic_control.cartpole")
    stacks = [_stack(e) for e in envs]
    names, neutral, base = stacks[0]
    bases = [b for _, _, b in stacks]
    cls = type(base)
    known = [c for c in (getattr(pend, "PendulumEnv", None), getattr(cart, "CartPoleEnv", None)) if c is not None]
    if cls not in known or not all(neutral):
        return None
    if any(n != names or f != neutral or type(b) is not cls for n, f, b in stacks[1:]):
        return None
    if any(getattr(e, "render_mode", None) is not None for e in envs) or any(b.render_mode is not None for b in bases):
        return None
    if any("step" in vars(b) or "_get_obs" in vars(b) for b in bases):
        return None
    if pend is not None and cls is pend.PendulumEnv:
        p = _params(bases, _PENDULUM)
        return None if p is None else _Pendulum(bases, p)
    p = _params(bases, _CARTPOLE, ("kinematics_integrator", "_sutton_barto_reward", "action_space"))
    if p is None or type(p["kinematics_integrator"]) is not str or type(p["_sutton_barto_reward"]) is not bool:
        return None
    from gymnasium.spaces import Discrete

    if type(p["action_space"]) is not Discrete:
        return None
    return _CartPole(bases, p)
