"""``ResetToState``: reset any supported env to a given state.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> env = ResetToState(gym.make("Pendulum-v1"))
    >>> obs, info = env.reset(seed=0, options={"state": [0.5, -1.0]})
    >>> env.get_state().tolist(), [round(float(v), 4) for v in obs]
    ([0.5, -1.0], [0.8776, 0.4794, -1.0])
    >>> obs2, _ = env.reset(state=[0.5 + 2 * np.pi, -1.0])  # angles may be unwrapped
    >>> bool(np.allclose(obs2, obs))
    True
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from roa_gym.errors import SpecError, StateNotSettable
from roa_gym.specs import StateSpec, get_spec, wrap_angle
from roa_gym.wrappers.adapters import StateAdapter, adapter_for

# Wrappers between ResetToState and the base env that never change observations.
_PASS_THROUGH = ("TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "RecordEpisodeStatistics", "ClipAction",
                 "RescaleAction", "Autoreset", "StickyAction")


def _fold_state(options: dict[str, Any] | None, state: Any) -> dict[str, Any] | None:
    """``reset(state=x0)`` is ``reset(options={"state": x0})``."""
    if state is None:
        return options
    options = dict(options or {})
    if "state" in options:
        raise ValueError("expected the state once, actual value: both reset(state=...) and options['state']")
    options["state"] = state
    return options


def resolve_spec(env: gym.Env, spec: StateSpec | None = None) -> StateSpec | None:
    """The state spec of an env: ``spec`` if given, else ``env.unwrapped.state_spec`` (roa_gym's own
    envs), else the built-in spec registered for ``env.spec.id``, else None."""
    if spec is not None:
        return spec
    own = getattr(env.unwrapped, "state_spec", None)
    if isinstance(own, StateSpec):
        return own
    env_id = getattr(getattr(env, "spec", None), "id", None)
    if env_id:
        try:
            return get_spec(env_id)
        except SpecError:
            return None
    return None


class ResetToState(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Reset an env to a given state: ``reset(options={"state": x0})``, or ``reset(state=x0)``.

    The inner env is reset first (with ``seed`` and the remaining options: this clears time limits,
    episode statistics and solver warm starts), then x0 is written through the env's adapter
    (:mod:`roa_gym.wrappers.adapters`) and the observation *at x0* is returned. Periodic
    coordinates (from the spec) outside (-pi, pi] are wrapped into it before they are written, so
    angles may be given unwrapped; a state inside is written bit for bit.

    Without a state, ``reset`` draws x0 from ``state_sampler(rng)`` when one is given (training
    resets near the equilibrium, say; ``rng`` is a ``np.random.Generator`` seeded by ``seed``),
    else it is the inner env's own reset.

    Args:
        env: the env; must be settable (see :func:`roa_gym.wrappers.adapters.adapter_for`).
            Wrappers between it and the base env must not change observations, or be
            ``gymnasium.ObservationWrapper`` s (their ``observation()`` is applied to the
            recomputed observation).
        spec: the state spec; default ``env.unwrapped.state_spec`` or the built-in spec of the env id.
        state_sampler: optional ``sampler(rng) -> x0`` for resets without a state.

    Raises:
        StateNotSettable: the env's state cannot be set (the message names what is missing).
        SpecError: the spec's dimension differs from the env's state dimension.
    """

    def __init__(self, env: gym.Env, spec: StateSpec | None = None,
                 state_sampler: Callable[[np.random.Generator], Any] | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, spec=spec, state_sampler=state_sampler)
        gym.Wrapper.__init__(self, env)
        self.adapter: StateAdapter = adapter_for(env)
        self._obs_chain = self._observation_chain(env)
        self.state_spec = resolve_spec(env, spec)
        n = self.adapter.n
        if self.state_spec is not None and n is not None and self.state_spec.n != n:
            raise SpecError(
                f"expected a spec with {n} coordinates for {type(env.unwrapped).__name__} (its state length), "
                f"actual value: {self.state_spec.n} ({', '.join(self.state_spec.names)})"
            )
        if state_sampler is not None and not callable(state_sampler):
            raise TypeError(f"expected a callable state_sampler(rng) -> x0, actual value: {state_sampler!r}")
        self.state_sampler = state_sampler
        self._rng = np.random.default_rng()

    @staticmethod
    def _observation_chain(env: gym.Env) -> list[gym.ObservationWrapper]:
        chain: list[gym.ObservationWrapper] = []
        e = env
        while isinstance(e, gym.Wrapper):
            if isinstance(e, gym.ObservationWrapper):
                chain.append(e)
            elif type(e).__name__ not in _PASS_THROUGH and e.observation_space is not e.env.observation_space:
                raise StateNotSettable(
                    f"expected ResetToState directly around the base env, actual value: wrapper "
                    f"{type(e).__name__} changes observations in a way ResetToState cannot recompute; "
                    f"apply {type(e).__name__} outside ResetToState"
                )
            e = e.env
        return chain[::-1]  # innermost first

    # ---- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """The env's current state (float64, coordinates in the spec's order)."""
        return self.adapter.get()

    def validate(self, x0: Any) -> np.ndarray:
        """x0 as a float64 vector of the right length, finite, periodic coordinates wrapped.

        Raises:
            ValueError: wrong length or non-finite values.
        """
        if self.state_spec is not None:
            x = self.state_spec.validate_state(x0)
        else:
            x = np.asarray(x0, dtype=np.float64)
            n = self.adapter.n
            if n is None:
                n = self.adapter.get().shape[0]
            if x.shape != (n,):
                raise ValueError(f"expected a state of length {n}, actual shape: {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError(f"expected a finite initial state, actual value: {x.tolist()!r}")
        if self.state_spec is not None and self.state_spec.periodic:
            x = x.copy()
            idx = list(self.state_spec.periodic)
            a = x[idx]
            # only angles outside (-pi, pi] are wrapped: inside, x0 is written bit for bit
            x[idx] = np.where((a > -np.pi) & (a <= np.pi), a, wrap_angle(a))
        return x

    def set_state(self, x0: Any) -> Any:
        """Write x0 into the (already reset) env and return the observation there."""
        x = self.validate(x0)
        obs = self.adapter.set_and_observe(x)
        for w in self._obs_chain:
            obs = w.observation(obs)
        return obs

    # ---- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None,
              state: Any = None) -> tuple[Any, dict[str, Any]]:
        """Reset; with ``options={"state": x0}`` (or ``state=x0``) the env is then exactly in x0."""
        options = _fold_state(options, state)
        x0 = None
        if options and "state" in options:
            options = dict(options)
            x0 = options.pop("state")
            if x0 is None:
                raise ValueError("expected options['state'] to be a state vector, actual value: None")
            if self.state_spec is not None:  # fail before touching the env
                self.state_spec.validate_state(x0)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if x0 is None and self.state_sampler is not None:
            x0 = self.state_sampler(self._rng)
        if x0 is not None:
            obs = self.set_state(x0)
            info = dict(info)
            info["state"] = self.get_state()
        return obs, info


def box_sampler(low: Any, high: Any) -> Callable[[np.random.Generator], np.ndarray]:
    """A ``state_sampler`` drawing x0 uniformly in the box [low, high] (for training-time resets)."""
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    if lo.shape != hi.shape or np.any(hi < lo) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"expected finite low <= high of equal shape, actual value: low={lo!r}, high={hi!r}")

    def sample(rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(lo, hi)

    return sample


def near_equilibrium_sampler(spec: StateSpec, half_width: Any) -> Callable[[np.random.Generator], np.ndarray]:
    """A ``state_sampler`` uniform in ``x_e +/- half_width`` (scalar or per coordinate)."""
    hw = np.broadcast_to(np.asarray(half_width, dtype=np.float64), (spec.n,))
    return box_sampler(spec.xe - hw, spec.xe + hw)


def step_neutral(wrapper: Any) -> bool:
    """Whether ``wrapper`` changes nothing in a step of an env copy that a rollout pool built, so that a step may
    go to the env below it: ``TimeLimit`` (the pool lifts it and ignores ``truncated``), ``OrderEnforcing`` (every
    copy is reset first), ``PassiveEnvChecker`` (it only inspects a first step) and :class:`ResetToState` (a reset
    wrapper). The exact classes only: a subclass may change the step."""
    return type(wrapper) in (gym.wrappers.TimeLimit, gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker,
                             ResetToState)
