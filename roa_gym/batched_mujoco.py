"""Batched MuJoCo stepping: one model, a pool of ``MjData``, no Python-level env per row.

A rollout through a gymnasium MuJoCo env or a dm_control suite env pays, per row and per step, for the env's Python
machinery (wrappers, ``TimeStep`` tuples, observation dicts, dm_control's named indexing, a reward built from
``rewards.tolerance`` one row at a time) that costs many times the physics step itself (measured,
``evaluations/results/step_floor.md``). :func:`batched_stepper` recognises an env whose step it can reproduce
exactly and returns a :class:`BatchedStepper` that steps the rows' ``MjData`` with the raw ``mujoco`` calls the env
makes, in the env's order, then builds the observations, rewards, terminations and physics-error flags of all rows
from arrays at once. The outcome is the same bits as ``env.step`` one row at a time (``tests/test_batched_sim.py``
checks states, observations, rewards and flags on both families).

Supported (anything else returns None and the env is stepped as before; gymnasium's classic-control Pendulum-v1 and
CartPole-v1 are stepped in numpy by :mod:`roa_gym.batched_classic`, which a rollout pool tries first):

- gymnasium's ``InvertedPendulum-v5`` (``InvertedPendulumEnv``): ``ctrl = a``; ``mj_step(frame_skip)``;
  ``mj_rnePostConstraint``; observation ``(qpos, qvel)``; terminated where not finite or ``|qpos[1]| > 0.2``;
  reward ``1 - terminated``; a MuJoCo instability warning (``BADQPOS``/``BADQVEL``/``BADQACC``, cleared by every
  reset) marks the row as raised, as the rollout's instability probe does.
- dm_control's suite cartpole (``balance`` / ``swingup``, smooth or sparse reward, any number of poles) behind
  shimmy: ``ctrl = a``; dm_control's legacy step (``mj_step2``, ``nstep - 1`` more ``mj_step``, ``mj_step1``);
  a new warning count during the step is dm_control's ``PhysicsError``; observation ``position`` (cart, then per
  pole ``zz``, ``xz`` of ``xmat``) and ``velocity`` (``qvel``), flattened as ``FlattenDictObservation`` does;
  the task's reward, computed by ``rewards.tolerance`` on the batch; never terminated.
- The same cartpole seen in frames (a pixel task: ``FrameStack`` over ``PixelObservation`` over ``ActionRepeat``,
  each optional but the pixels, rendered through the kept dm_control camera): the physics as above, ``k`` dm_control
  steps per agent step, then each row's frame from its own ``PixelObservation`` pushed onto its own ``FrameStack``;
  the reward is the sum of the ``k`` steps' rewards in order, as ``ActionRepeat`` adds them; every row's frame is
  rendered through the first copy's GL context (:class:`~roa_gym.wrappers.pixels.SharedFrameRenderer`, the same
  bits). Rendering is most of an agent step either way; what this saves is the per-row env machinery around it and
  the switches among the copies' GL contexts (an agent step of cartpole-balance-pixels 5.0 -> 3.2 ms on the 2-CPU
  machine, ``evaluations/results/pixel_step.md``).

The env copies themselves stay: resets still go through them (``ResetToState``), so a row starts from exactly the
state the env would give. Other wrappers between the base env and the outside must be ones that change nothing in
a step (``TimeLimit`` lifted, ``OrderEnforcing``, ``PassiveEnvChecker``, ``ResetToState``, ``FlattenDictObservation``
over a dm_control env), and ``render_mode`` must be None except under a ``PixelObservation``.

Why a Python loop over the pool rather than ``mujoco.rollout``: its open-loop form fits one control step per call
here (the policy closes the loop each step), and per call it packs and unpacks the full state of every row; the
benchmark measures both (``step_floor.py``, the ``rollout`` column) and the loop was the faster for these models.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from roa_gym.wrappers import step_neutral

__all__ = ["BatchedStepper", "batched_stepper", "wrapper_stack"]


class BatchedStepper:
    """Steps rows of a pool of env copies through their ``MjData`` (see the module docstring).

    Args:
        model: the one ``MjModel`` every row steps with (all copies are built from the same file).
        datas: one ``MjData`` per env copy, in the pool's order.

    Subclasses give :meth:`step`.
    """

    kind = "mujoco"

    def __init__(self, model: Any, datas: Sequence[Any]) -> None:
        self.model = model
        self.datas = list(datas)
        self.nq, self.nv, self.nu = int(model.nq), int(model.nv), int(model.nu)
        # views into each MjData, made once (the arrays live as long as the data)
        self._qpos = [d.qpos for d in self.datas]
        self._qvel = [d.qvel for d in self.datas]
        self._ctrl = [d.ctrl for d in self.datas]
        self._warn = [d.warning.number if hasattr(d.warning, "number") else None for d in self.datas]

    def __len__(self) -> int:
        return len(self.datas)

    def states(self, rows: np.ndarray) -> np.ndarray:
        """``(qpos, qvel)`` of the rows, float64 (k, nq + nv): what the env's ``get_state()`` gives."""
        out = np.empty((rows.size, self.nq + self.nv))
        nq = self.nq
        for j, i in enumerate(rows):
            out[j, :nq] = self._qpos[i]
            out[j, nq:] = self._qvel[i]
        return out

    def step(self, rows: np.ndarray, actions: Any) -> tuple[np.ndarray, Any, np.ndarray, np.ndarray, np.ndarray]:
        """Step the given rows once with their actions.

        Returns:
            ``(obs, reward, terminated, raised, state)``: the rows' observations (k, obs_dim), rewards (k,) or what
            :meth:`rewards` computes them from (its inputs, row-major), terminated (k,) bool, raised (k,) bool (a
            physics error or instability: the row's other values are then meaningless), and states (k, nq + nv).
        """
        raise NotImplementedError  # pragma: no cover

    #: whether :meth:`reset` reproduces the env's reset (else the rows are reset through their envs)
    resets = False

    def reset(self, rows: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Reset the given rows to the (validated) states ``x0`` (k, nq + nv), as the env's ``ResetToState`` reset
        would, and return ``(obs, state)``; None where a row's reset raised a warning (the caller then resets every
        row through its env, which raises what the env raises)."""
        raise NotImplementedError  # pragma: no cover

    def rewards(self, parts: Sequence[Any]) -> list[np.ndarray]:
        """The rewards of the steps whose ``step`` gave ``parts`` (one array per step). Rewards enter no loss, only
        :attr:`Rollout.returns`, so a stepper may compute them once per chunk, all steps together, element by element
        (the same bits as step by step)."""
        return [np.asarray(r) for r in parts]


class _GymInvertedPendulum(BatchedStepper):
    kind = "gymnasium InvertedPendulum"

    def __init__(self, model: Any, datas: Sequence[Any], frame_skip: int) -> None:
        super().__init__(model, datas)
        import mujoco

        self.frame_skip = int(frame_skip)
        self._kinds = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                        mujoco.mjtWarning.mjWARN_BADQACC)]

    def step(self, rows, actions):  # noqa: D102
        import mujoco

        mj_step, post = mujoco.mj_step, mujoco.mj_rnePostConstraint
        m, fs, nu, kinds = self.model, self.frame_skip, self.nu, self._kinds
        k = rows.size
        raised = np.zeros(k, bool)
        for j, i in enumerate(rows):
            a = actions[j]
            if np.shape(a) != (nu,):
                raise ValueError(f"Action dimension mismatch. Expected {(nu,)}, found {np.shape(a)}")
            d = self.datas[i]
            self._ctrl[i][:] = a
            mj_step(m, d, nstep=fs)
            post(m, d)
            w = self._warn[i]
            if w[kinds[0]] > 0 or w[kinds[1]] > 0 or w[kinds[2]] > 0:
                raised[j] = True
        state = self.states(rows)
        with np.errstate(invalid="ignore"):
            term = ~np.all(np.isfinite(state), axis=1) | (np.abs(state[:, 1]) > 0.2)
        return state, (~term).astype(np.int64), term, raised, state


class _DmCartpole(BatchedStepper):
    kind = "dm_control cartpole"

    def __init__(self, model: Any, datas: Sequence[Any], n_sub_steps: int, sparse: bool, rk4: bool) -> None:
        super().__init__(model, datas)
        self.n_sub_steps = int(n_sub_steps)
        self.sparse = bool(sparse)
        self.rk4 = bool(rk4)
        self._xmat = [d.xmat for d in self.datas]
        self.poles = self.nq - 1

    resets = True

    def reset(self, rows, x0):  # noqa: D102
        # dm_control's reset: mj_resetData, forwards with actuation off around the task's random initial state, then
        # ResetToState writes (qpos, qvel) (act = 0) and calls forward. Every forward recomputes the same quantities
        # from (qpos, qvel, act, ctrl = 0), and none reads what an earlier one wrote, so one mj_resetData, the write
        # and one mj_forward leave the same MjData bits (tests/test_batched_sim.py checks whole rollouts).
        import mujoco

        m, nq, na = self.model, self.nq, self.model.na
        for j, i in enumerate(rows.tolist()):
            d = self.datas[i]
            mujoco.mj_resetData(m, d)
            self._qpos[i][:] = x0[j, :nq]
            self._qvel[i][:] = x0[j, nq:]
            if na:
                d.act[:] = 0.0
            mujoco.mj_forward(m, d)
            if np.count_nonzero(self._warn[i]):
                return None
        obs, _, state = self._observe(rows)
        return obs, state

    def _observe(self, rows):
        """The rows' observations (``position`` then ``velocity``, flattened), the reward's control inputs, and their
        states."""
        p, k, idx = self.poles, rows.size, rows.tolist()
        # gathered by concatenating the rows' views (np.stack costs about 4 times as much at 64 rows)
        qpos = np.concatenate([self._qpos[i] for i in idx]).reshape(k, self.nq)
        qvel = np.concatenate([self._qvel[i] for i in idx]).reshape(k, self.nv)
        xmat = np.array([self._xmat[i] for i in idx])
        out = np.empty((k, 1 + 2 * p + self.nv))
        out[:, 0] = qpos[:, 0]
        out[:, 1:1 + 2 * p:2] = xmat[:, 2:, 8]
        out[:, 2:1 + 2 * p:2] = xmat[:, 2:, 2]
        out[:, 1 + 2 * p:] = qvel
        ctrl = np.concatenate([self._ctrl[i] for i in idx]).reshape(k, self.nu)
        return out, ctrl, np.concatenate([qpos, qvel], axis=1)

    def _advance(self, rows, actions) -> np.ndarray:
        """One dm_control step of the rows with their actions; which rows raised (dm_control's PhysicsError)."""
        import mujoco

        m, ns = self.model, self.n_sub_steps
        raised = np.zeros(rows.size, bool)
        step1, step2, step = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_step
        for j, i in enumerate(rows.tolist()):
            d = self.datas[i]
            np.copyto(self._ctrl[i], actions[j])
            w = self._warn[i]
            # dm_control's PhysicsError: a warning count grew during the step (counts only grow between resets, so
            # "grew" is "changed"; comparing the bytes costs a tenth of a numpy comparison)
            before = w.tobytes()
            if not self.rk4:
                step2(m, d)
                if ns > 1:
                    step(m, d, ns - 1)
            else:
                step(m, d, ns)
            step1(m, d)
            if w.tobytes() != before:
                raised[j] = True
        return raised

    def _reward_parts(self, obs, ctrl) -> np.ndarray:
        """The reward's inputs: the cart, the poles' cosines, the control and the poles' angular velocities."""
        p = self.poles
        return np.concatenate([obs[:, :1], obs[:, 1:1 + 2 * p:2], ctrl, obs[:, 2 + 2 * p:]], axis=1)

    def step(self, rows, actions):  # noqa: D102
        raised = self._advance(rows, actions)
        obs, ctrl, state = self._observe(rows)
        return obs, self._reward_parts(obs, ctrl), np.zeros(rows.size, bool), raised, state

    def rewards(self, parts):  # noqa: D102
        if not parts:
            return []
        reward = self._step_rewards(np.concatenate(parts, axis=0))
        return np.split(reward, np.cumsum([len(q) for q in parts])[:-1])

    def _step_rewards(self, allp: np.ndarray) -> np.ndarray:
        """The reward of each step's row of reward inputs (one dm_control step per row here)."""
        return self._reward(allp)

    def _reward(self, allp: np.ndarray) -> np.ndarray:
        """The task's reward of each row of reward inputs (see :meth:`_reward_parts`)."""
        from dm_control.utils import rewards

        p, nu = self.poles, self.nu
        cart, cos, ctrl, angvel = allp[:, 0], allp[:, 1:1 + p], allp[:, 1 + p:1 + p + nu], allp[:, 1 + p + nu:]
        if self.sparse:
            cart_in = rewards.tolerance(cart, (-.25, .25))
            angle_in = rewards.tolerance(cos, (.995, 1)).prod(axis=1)
            return cart_in * angle_in
        upright = (cos + 1) / 2
        centered = (1 + rewards.tolerance(cart, margin=2)) / 2
        small_control = (4 + rewards.tolerance(ctrl, margin=1, value_at_margin=0, sigmoid="quadratic")[:, 0]) / 5
        small_velocity = (1 + rewards.tolerance(angvel, margin=5).min(axis=1)) / 2
        return upright.mean(axis=1) * small_control * small_velocity * centered


class _DmCartpolePixels(_DmCartpole):
    """dm_control's cartpole seen in frames: ``FrameStack`` (optional) over ``PixelObservation`` over ``ActionRepeat``
    (optional) over the env. Per agent step, each row takes ``repeat`` dm_control steps with its action (stopping
    where one raises, as ``ActionRepeat`` stops where ``env.step`` raises), then its frame is rendered by the row's
    own ``PixelObservation`` (its kept camera, on the ``MjData`` just stepped) and pushed onto the row's own
    ``FrameStack``: the observation is the wrappers' own, built by their own code. Where the copies render a fixed
    camera, one :class:`~roa_gym.wrappers.pixels.SharedFrameRenderer` renders every row's frame instead (the same
    bits, no GL context switch per row). The reward of an agent step is the sum of its dm_control steps' rewards in
    order, as ``ActionRepeat`` adds them. Resets go through the envs (they render the first frame and fill the
    stack)."""

    kind = "dm_control cartpole, pixels"
    resets = False

    def __init__(self, model, datas, n_sub_steps, sparse, rk4, repeat: int, pixels: Sequence[Any],
                 stacks: Sequence[Any]) -> None:
        super().__init__(model, datas, n_sub_steps, sparse, rk4)
        self.repeat = int(repeat)
        self._pixels, self._stacks = list(pixels), list(stacks)
        self._renderer: Any = None  # a SharedFrameRenderer, made at the first step; False: each row renders itself

    def _frame(self, i: int) -> np.ndarray:
        """Row ``i``'s observation from its current ``MjData``, as its ``PixelObservation`` gives it."""
        if self._renderer is None:
            from roa_gym.wrappers.pixels import SharedFrameRenderer

            try:
                self._renderer = SharedFrameRenderer(self._pixels)
            except ValueError:
                self._renderer = False
        if self._renderer:
            return self._renderer.observation(i, self.datas[i])
        return self._pixels[i].observation(None)

    def step(self, rows, actions):  # noqa: D102
        k = rows.size
        raised = np.zeros(k, bool)
        parts = None
        for s in range(self.repeat):
            live = np.flatnonzero(~raised)
            if live.size == 0:
                break
            raised[live] = self._advance(rows[live], actions[live])
            obs, ctrl, state = self._observe(rows)
            q = self._reward_parts(obs, ctrl)
            if parts is None:
                parts = np.full((k, self.repeat, q.shape[1]), np.nan)
            parts[live, s] = q[live]
        out = None
        for j, i in enumerate(rows.tolist()):
            if raised[j]:
                continue
            frame = self._frame(i)
            stack = self._stacks[i]
            if stack is not None:
                frame = stack.push(frame)
            if out is None:
                out = np.zeros((k, *frame.shape), frame.dtype)
            out[j] = frame
        if out is None:  # every row raised: the observations are meaningless
            pix = self._stacks[rows[0]] or self._pixels[rows[0]]
            out = np.zeros((k, *pix.observation_space.shape), pix.observation_space.dtype)
        return out, parts, np.zeros(k, bool), raised, state

    def _step_rewards(self, allp: np.ndarray) -> np.ndarray:  # noqa: D102
        n, r = allp.shape[:2]  # (rows, repeat, inputs): the reward inputs of each agent step's dm_control steps
        each = self._reward(allp.reshape(n * r, -1)).reshape(n, r)
        total = np.zeros(n)
        for s in range(r):  # ActionRepeat's sum, step by step: 0.0 + r_1 + ... + r_k
            total = total + each[:, s]
        return total


def _wrappers(env: Any) -> tuple[list[Any], Any]:
    """The wrappers of ``env``, top down, and the base env."""
    out, e = [], env
    while hasattr(e, "env") and e is not getattr(e, "unwrapped", None):
        out.append(e)
        e = e.env
    return out, e


def wrapper_stack(env: Any) -> tuple[list[str], list[bool], Any]:
    """The wrappers' class names, top down, whether each is step-neutral (:func:`~roa_gym.wrappers.step_neutral`),
    and the base env."""
    wrappers, base = _wrappers(env)
    return [type(w).__name__ for w in wrappers], [step_neutral(w) for w in wrappers], base


def _check_same_model(models: Sequence[Any]) -> bool:
    m0 = models[0]
    return all(int(m.nq) == int(m0.nq) and int(m.nv) == int(m0.nv) and int(m.nu) == int(m0.nu)
               and float(m.opt.timestep) == float(m0.opt.timestep) for m in models)


def batched_stepper(envs: Sequence[Any]) -> BatchedStepper | None:
    """A :class:`BatchedStepper` for these env copies (a rollout pool's), or None where their step is not one this
    module reproduces (see the module docstring)."""
    if not envs or "mujoco" not in __import__("sys").modules:
        return None
    try:
        return _build(envs)
    except Exception:  # noqa: BLE001 - anything unexpected: step the envs as before
        return None


def _build(envs: Sequence[Any]) -> BatchedStepper | None:
    stacks = [wrapper_stack(e) for e in envs]
    names, neutral, base = stacks[0]
    bases = [b for _, _, b in stacks]
    if any(n != names or f != neutral or type(b) is not type(base) for n, f, b in stacks[1:]):
        return None
    if "PixelObservation" in names:
        return _build_pixels(envs, names, neutral, bases)
    if getattr(envs[0], "render_mode", None) is not None or getattr(base, "render_mode", None) is not None:
        return None
    cls = type(base)
    if cls.__name__ == "InvertedPendulumEnv" and cls.__module__ == "gymnasium.envs.mujoco.inverted_pendulum_v5":
        if not all(neutral):
            return None
        models = [b.model for b in bases]
        if not _check_same_model(models) or len({int(b.frame_skip) for b in bases}) != 1:
            return None
        return _GymInvertedPendulum(models[0], [b.data for b in bases], bases[0].frame_skip)
    if cls.__name__ == "DmControlCompatibilityV0":
        if not all(f or n == "FlattenDictObservation" for n, f in zip(names, neutral)):
            return None
        if names and names[0] != "FlattenDictObservation":
            return None  # an unflattened dict observation: not built here
        return _dm_cartpole(bases)
    return None


def _dm_cartpole(bases: Sequence[Any], cls: type = _DmCartpole, **extra: Any) -> BatchedStepper | None:
    """The stepper of dm_control suite cartpoles behind shimmy (the env copies' base envs), or None."""
    if type(bases[0]).__name__ != "DmControlCompatibilityV0":
        return None
    from dm_control.suite import cartpole

    dms = [b._env for b in bases]
    tasks = [d.task for d in dms]
    if any(type(t) is not cartpole.Balance or type(d.physics) is not cartpole.Physics for t, d in zip(tasks, dms)):
        return None
    if any(getattr(t, "_visualize_reward", False) for t in tasks) or any(getattr(d, "_flat_observation", False)
                                                                         for d in dms):
        return None
    phys = [d.physics for d in dms]
    if any(not p.legacy_step or not p._warnings_cause_exception for p in phys):
        return None
    models = [p.model.ptr for p in phys]
    if not _check_same_model(models) or len({int(d._n_sub_steps) for d in dms}) != 1:
        return None
    if len({bool(t._sparse) for t in tasks}) != 1:
        return None
    import mujoco

    rk4 = int(models[0].opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4)
    return cls(models[0], [p.data.ptr for p in phys], dms[0]._n_sub_steps, tasks[0]._sparse, rk4, **extra)


def _build_pixels(envs: Sequence[Any], names: list[str], neutral: list[bool],
                  bases: Sequence[Any]) -> BatchedStepper | None:
    """A dm_control cartpole seen in frames (see :class:`_DmCartpolePixels`), or None."""
    from roa_gym.wrappers import ActionRepeat, FrameStack, PixelObservation
    from roa_gym.wrappers.pixels import keeps_camera

    moving = [n for n, f in zip(names, neutral) if not f]
    if moving not in (["FrameStack", "PixelObservation", "ActionRepeat"], ["FrameStack", "PixelObservation"],
                      ["PixelObservation", "ActionRepeat"], ["PixelObservation"]):
        return None
    pixels, frames, repeats = [], [], set()
    for env in envs:
        found: dict[type, Any] = {}
        for w in _wrappers(env)[0]:
            if type(w) in (FrameStack, PixelObservation, ActionRepeat):
                found.setdefault(type(w), w)
        pix = found.get(PixelObservation)
        if pix is None or not keeps_camera(pix.env):
            return None
        pixels.append(pix)
        frames.append(found.get(FrameStack))
        repeats.add(found[ActionRepeat].k if ActionRepeat in found else 1)
    if len(repeats) != 1:
        return None
    return _dm_cartpole(bases, _DmCartpolePixels, repeat=repeats.pop(), pixels=pixels, stacks=frames)
