"""Batched classic-control stepping: every row's step in numpy at once, no Python-level ``env.step`` per row.

A rollout through gymnasium's classic-control envs pays, per row and per step, for the env's ``step`` in Python
(about ten numpy scalar operations, each far dearer than the arithmetic) while the physics is a few floating-point
operations. :func:`classic_stepper` recognises a pool of copies whose step it reproduces exactly and returns a
:class:`~roa_gym.batched_mujoco.BatchedStepper` that computes the step of all rows from a (n, B) array of their
states with the same floating-point operations in the same order and precision as the env, one numpy call per
operation for all rows. The outcome is the same bits as ``env.step`` one row at a time: states, observations (float32),
rewards, terminations (``tests/test_batched_classic.py`` checks them, and the rollouts of real agents).

Supported (anything else returns None and the env is stepped as before):

- gymnasium's ``Pendulum-v1`` (``PendulumEnv``): ``u = clip(a, -max_torque, max_torque)[0]`` in the action's dtype
  (float16, 32 or 64; a Python float times a float32 stays float32, as in the env); ``thdot += (3g/2l sin th +
  3/(ml^2) u) dt``, clipped to ``max_speed``; ``th += thdot dt``; observation ``(cos th, sin th, thdot)`` float32;
  never terminated. The reward ``-(angle_normalize(th)**2 + 0.1 * thdot**2 + 0.001 * u**2)`` is computed by
  :meth:`~BatchedStepper.rewards` for the whole chunk at once (element by element, the same bits).
- gymnasium's ``CartPole-v1`` (``CartPoleEnv``), both integrators (``"euler"``, anything else semi-implicit), either
  reward (``sutton_barto_reward``): the env's ``temp``, ``thetaacc``, ``xacc``; terminated beyond ``x_threshold`` or
  ``theta_threshold_radians``; the reward of ``steps_beyond_terminated`` (kept per row, with the env's warning when a
  terminated row is stepped again); observation the state in float32. An action the env's ``Discrete`` space does
  not contain raises the env's ``AssertionError``.

Where the float operations need care (measured on many random states in the tests): a numpy scalar's ``x ** 2`` is
libm's ``pow(x, 2)``, not the ``x * x`` that ``array ** 2`` computes (they differ in the last bit for about 0.1% of
values), so the batch raises to an array of twos; ``np.sin``/``np.cos`` of a numpy scalar and of an array run the same
ufunc loop; ``np.clip`` is its loop's max-then-min (NaN kept); an in-place ``a += b`` is the env's ``b + a`` (IEEE
addition and multiplication commute). Once per process :func:`_vector_ops_exact` checks, on a few thousand values,
that the vectorised sin, cos and power give the scalar calls' bits on this machine (a SIMD build could differ); where
one does not, that operation is computed row by row with the scalar call (still far cheaper than ``env.step``).

Wrappers between the base env and the outside must be step-neutral (:func:`roa_gym.wrappers.step_neutral`), and
``render_mode`` None; the class must be gymnasium's own (a subclass may change the step), with no ``step`` or
``_get_obs`` set on the instance, and its parameters (read from each copy: ``g, m, l, dt, max_speed, max_torque``;
``gravity, masscart, masspole, total_mass, length, polemass_length, force_mag, tau, kinematics_integrator`` and the
thresholds) plain Python numbers equal across copies. A row whose ``state`` is not a float64 vector of the env's
length, an action batch the vectorised step would type differently from one row at a time (not one array of one
dtype), or numpy's error state set to raise or call, are stepped by the env's own ``step``.

The env copies stay consistent. A pool's resets write the rows' states as ``ResetToState`` does, and compute the
observations at once (:meth:`ClassicStepper.reset`: the env's seeded reset is skipped, since x0 overwrites its draw;
a copy's first reset still goes through the env); the stepper also notices a reset through the env (or any new
``state`` object written to a copy) by identity and reloads that row. Each stepped row's ``state`` (and
Pendulum's ``last_u``, CartPole's ``steps_beyond_terminated``) are written back to the copy once per chunk, by
:meth:`ClassicStepper.sync`, which :meth:`~ClassicStepper.rewards` calls: the rollout calls ``rewards`` once at the
end of each chunk. (Writing back every step would cost about as much again as the vectorised step itself, twice
to three times its time on 16 to 64 rows; measured.)
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from roa_gym.batched_mujoco import BatchedStepper, wrapper_stack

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
        out[f"pow2_{np.dtype(dt)}"] = (np.power(xs, two).tobytes()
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
    #: :meth:`reset` writes the rows' states as ``ResetToState`` does, without the env's seeded reset (see there)
    resets = True

    def __init__(self, bases: Sequence[Any]) -> None:  # no MjModel: BatchedStepper's own fields do not apply
        self.bases = list(bases)
        size = len(self.bases)
        self._s = np.zeros((self.n, size))  # one row per coordinate: each column slice of rows is contiguous
        self._seen: list[Any] = [_STALE] * size  # the state object each row's cache came from (or was written to)
        self._dirty = np.zeros(size, bool)  # stepped here since the last sync
        self._exact = _vector_ops_exact()
        self._twos: dict[Any, np.ndarray] = {}
        self._pow_exact = {np.dtype(d): self._exact[f"pow2_{d}"] for d in ("float64", "float32")}

    def __len__(self) -> int:
        return len(self.bases)

    # ---- the cache of the rows' states ------------------------------------------------------------
    def _refresh(self, rows: np.ndarray) -> np.ndarray:
        """Reload the rows whose env holds a state object this stepper has not seen (a reset); returns a mask of the
        rows that must be stepped by their env (a state that is not a float64 vector of length n), None where there
        are none."""
        odd = None
        bases, seen, n = self.bases, self._seen, self.n
        idx = rows.tolist()
        stale = [j for j, i in enumerate(idx) if getattr(bases[i], "state", None) is not seen[i]]
        for j in stale:
            i = idx[j]
            st = getattr(bases[i], "state", None)
            if not (type(st) is np.ndarray and st.dtype == np.float64 and st.shape == (n,)) or not self._load_extra(i):
                if odd is None:
                    odd = np.zeros(rows.size, bool)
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

    def reset(self, rows: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Reset the rows to the states ``x0`` (k, n), already validated by the copies' ``ResetToState.validate``, and
        return ``(obs, state)``: what ``env.reset(seed=..., options={"state": x0})`` returns and leaves in ``state``
        (a new float64 array; Pendulum's ``last_u`` and CartPole's ``steps_beyond_terminated`` None, as the adapter
        writes them). The env's own seeded reset is skipped: its draw is overwritten by x0 and nothing in these envs'
        steps is random, so only the copies' ``np_random`` (re-seeded by the env's next seeded reset) is left as it
        was. None (the caller resets through the envs) where a copy was never reset, so that its wrappers' first reset
        (``OrderEnforcing``, ``TimeLimit``) is the env's."""
        rows = np.asarray(rows, dtype=np.int64)
        x0 = np.asarray(x0, dtype=np.float64)
        idx = rows.tolist()
        bases = self.bases
        if x0.shape != (rows.size, self.n) or any(getattr(bases[i], "state", None) is None for i in idx):
            return None
        for j, i in enumerate(idx):
            st = x0[j].copy()
            bases[i].state = st
            self._seen[i] = st
            self._reset_extra(i)
        self._s[:, rows] = x0.T
        self._dirty[rows] = False
        return self._observe(rows), x0.copy()

    def _reset_extra(self, i: int) -> None:
        """What the adapter's state write leaves besides ``state``."""

    def _observe(self, rows: np.ndarray) -> np.ndarray:
        """The observations of the rows' cached states (k, obs_dim), float32."""
        raise NotImplementedError  # pragma: no cover

    def states(self, rows: np.ndarray) -> np.ndarray:
        """The rows' states, float64 (k, n): what the env's ``state`` holds (after the rows' pending steps)."""
        rows = np.asarray(rows, dtype=np.int64)
        odd = self._refresh(rows)
        out = np.ascontiguousarray(self._s[:, rows].T)
        for j in np.flatnonzero(odd) if odd is not None else ():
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
        a = self._actions(actions, k)
        if a is None or not self._valid(a) or any(v == "raise" or v == "call" for v in np.geterr().values()):
            odd = np.ones(k, bool)  # an action batch or error state the vectorised step would treat otherwise
        if odd is None:
            self._dirty[rows] = True
            return self._compute(rows, a)
        vec = ~odd
        out = [np.empty((k, self.obs_dim), np.float32), None, np.zeros(k, bool), np.zeros(k, bool),
               np.empty((k, self.n))]
        rew: list[Any] = [None] * k
        if vec.any():
            res = self._compute(rows[vec], a[vec])
            out[0][vec], out[2][vec], out[4][vec] = res[0], res[2], res[4]
            for j, r in zip(np.flatnonzero(vec).tolist(), res[1]):
                rew[j] = r
            self._dirty[rows[vec]] = True
        for j in np.flatnonzero(odd).tolist():  # the env's own step for these rows
            i = int(rows[j])
            if self._dirty[i]:  # the env first gets the state this stepper took it to
                self._sync_row(i)
            o, r, t, _, _ = self.bases[i].step(actions[j])
            out[0][j], out[2][j] = o, t
            rew[j] = self._known(r)
            out[4][j] = np.asarray(self.bases[i].state, dtype=np.float64)
            self._seen[i] = _STALE
        out[1] = np.array(rew) if k else np.zeros((0, *np.shape(self._known(0.0))))
        return tuple(out)

    def _known(self, r: Any) -> Any:
        """The reward part of a row stepped by its env, whose reward ``r`` is known."""
        return float(r)

    def _valid(self, a: np.ndarray) -> bool:
        """Whether the vectorised step types these actions as the env does row by row (else: the env's step)."""
        return True

    def _compute(self, rows: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step the (refreshed, ordinary) rows: update ``self._s[:, rows]`` and return (obs, reward parts,
        terminated, raised, state)."""
        raise NotImplementedError  # pragma: no cover

    def _pow2(self, x: np.ndarray) -> np.ndarray:
        """``x ** 2`` as a numpy scalar computes it (libm's ``pow``), element by element."""
        two = self._twos.get(x.dtype)
        if two is None:
            two = self._twos[x.dtype] = np.full(max(1, len(self.bases)), 2, x.dtype)
        if self._pow_exact.get(x.dtype, False) and x.size <= two.size:
            return np.power(x, two[:x.size])
        return np.array([v ** 2 for v in x], dtype=x.dtype)

    def _trig(self, name: str, x: np.ndarray) -> np.ndarray:
        if self._exact[name]:
            return (np.sin if name == "sin" else np.cos)(x)
        fn = getattr(np, name)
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
        return a.ndim == 2 and a.shape[1] >= 1 and a.dtype in _FLOATS

    def _compute(self, rows, a):
        # the env's step, operation by operation; an in-place a += b is b + a, the same bits (+ and * commute)
        k = rows.size
        cur = self._s[:, rows]
        th, thdot = cur[0], cur[1]
        mt, ms, dt = self.max_torque, self.max_speed, self.dt
        u = np.minimum(np.maximum(a[:, 0], -mt), mt)  # np.clip(a, -mt, mt)[0]: max then min, NaN kept
        acc = self._trig("sin", th)
        acc *= self.c_g
        acc += self.c_u * u  # c_u * u in u's dtype (a Python float times a float32 is float32), then in float64
        acc *= dt
        new = np.empty((2, k))
        nd = np.add(thdot, acc, out=new[1])
        np.maximum(nd, -ms, out=nd)  # np.clip(newthdot, -max_speed, max_speed)
        np.minimum(nd, ms, out=nd)
        nt = np.multiply(nd, dt, out=new[0])
        nt += th
        self._s[:, rows] = new
        code = _FLOATS.index(u.dtype)
        self._u[rows] = u
        self._udt[rows] = code
        obs = np.empty((k, 3), np.float32)
        obs[:, 0] = self._trig("cos", nt)
        obs[:, 1] = self._trig("sin", nt)
        obs[:, 2] = nd
        parts = np.empty((k, 4))  # the reward's inputs (th, thdot, u, u's dtype): rewards() computes the costs
        parts[:, :2] = cur.T
        parts[:, 2] = u
        parts[:, 3] = code
        return obs, parts, np.zeros(k, bool), np.zeros(k, bool), new.T

    def _known(self, r):
        return np.array([float(r), 0.0, 0.0, -1.0])  # dtype code -1: the reward itself

    def rewards(self, parts):  # noqa: D102 - see BatchedStepper.rewards
        self.sync()  # the rollout's chunk ends here: the copies get their states
        if not parts:
            return []
        allp = np.concatenate(parts, axis=0)
        out = np.empty(allp.shape[0])
        code = allp[:, 3]
        for c in np.unique(code).tolist():
            sel = code == c
            p = allp[sel]
            if c < 0:
                out[sel] = p[:, 0]
                continue
            th, thdot, u = p[:, 0], p[:, 1], p[:, 2].astype(_FLOATS[int(c)])
            costs = (self._pow2(((th + np.pi) % (2 * np.pi)) - np.pi) + 0.1 * self._pow2(thdot)
                     + 0.001 * self._pow2(u))
            out[sel] = -costs
        return np.split(out, np.cumsum([len(q) for q in parts])[:-1])

    def _sync_extra(self, i):
        self.bases[i].last_u = _FLOATS[self._udt[i]].type(self._u[i])

    def _reset_extra(self, i):
        self.bases[i].last_u = None

    def _observe(self, rows):
        th = self._s[0, rows]
        obs = np.empty((rows.size, 3), np.float32)
        obs[:, 0] = self._trig("cos", th)
        obs[:, 1] = self._trig("sin", th)
        obs[:, 2] = self._s[1, rows]
        return obs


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
        self._dtypes: dict[Any, bool] = {}
        fm = p["force_mag"]
        sp = self.space  # force_mag if action == 1 else -force_mag, by the action (0 or 1) as an index
        self._lo_n = (int(sp.start), int(sp.n))
        self._force = np.array([-fm, fm]) if self._lo_n == (0, 2) else None
        self._thresholds = np.array([[p["x_threshold"]], [p["theta_threshold_radians"]]])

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

    def _reset_extra(self, i):
        self.bases[i].steps_beyond_terminated = None
        self._beyond[i] = -1

    def _observe(self, rows):
        return self._s[:, rows].T.astype(np.float32, order="C")

    def _valid(self, a):
        ok = self._dtypes.get(a.dtype)
        if ok is None:
            sp = self.space
            ok = self._dtypes[a.dtype] = bool(np.issubdtype(a.dtype, np.integer) and np.can_cast(a.dtype, sp.dtype))
        if a.ndim != 1 or not ok:
            return False
        lo, n = self._lo_n
        if self._force is not None:  # Discrete(2) from 0
            inside = not np.count_nonzero(a >> 1)  # 0 or 1 (a negative number shifted stays negative)
        else:
            inside = a.size == 0 or (lo <= int(a.min()) and int(a.max()) < lo + n)
        if not inside:
            bad = a[np.flatnonzero((a < lo) | (a >= lo + n))[0]]
            raise AssertionError(f"{bad!r} ({type(bad)}) invalid")  # the env's assertion
        return True

    def _compute(self, rows, a):
        # the env's step, operation by operation; an in-place a += b is b + a, the same bits (+ and * commute)
        p = self.p
        k = rows.size
        cur = self._s[:, rows]
        x, x_dot, theta, theta_dot = cur
        fm, pml, tm, tau = p["force_mag"], p["polemass_length"], p["total_mass"], p["tau"]
        force = self._force[a] if self._force is not None else np.where(a == 1, fm, -fm)
        costheta = self._trig("cos", theta)
        sintheta = self._trig("sin", theta)
        temp = np.square(theta_dot)  # (force + polemass_length * theta_dot**2 * sintheta) / total_mass
        temp *= pml
        temp *= sintheta
        temp += force
        temp /= tm
        num = p["gravity"] * sintheta  # (gravity * sintheta - costheta * temp) / (length * (4/3 - ...))
        num -= costheta * temp
        den = np.square(costheta)
        den *= p["masspole"]
        den /= tm
        np.subtract(4.0 / 3.0, den, out=den)
        den *= p["length"]
        new = np.empty((4, k))  # (x_dot, xacc, theta_dot, thetaacc), then the new state in place
        thetaacc = np.divide(num, den, out=new[3])
        xacc = np.multiply(thetaacc, pml, out=new[1])  # temp - polemass_length * thetaacc * costheta / total_mass
        xacc *= costheta
        xacc /= tm
        np.subtract(temp, xacc, out=xacc)
        if self.euler:  # x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc
            new[0::2] = cur[1::2]
            new *= tau
            new += cur
        else:  # semi-implicit euler
            new[1] *= tau
            new[1] += x_dot
            np.multiply(new[1], tau, out=new[0])
            new[0] += x
            new[3] *= tau
            new[3] += theta_dot
            np.multiply(new[3], tau, out=new[2])
            new[2] += theta
        self._s[:, rows] = new
        # x < -x_threshold or x > x_threshold (|x| is exact; NaN is neither), the same for theta
        term = np.logical_or.reduce(np.abs(new[0::2]) > self._thresholds, axis=0)
        sb = p["_sutton_barto_reward"]
        reward = np.full(k, 0.0 if sb else 1.0)
        if np.count_nonzero(term):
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
            self._beyond[rows] = np.where(first, 0, np.where(again, beyond + 1, beyond))
        return new.T.astype(np.float32, order="C"), reward, term, np.zeros(k, bool), new.T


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
    stacks = [wrapper_stack(e) for e in envs]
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
