"""``check_task``: does a task's env really reset to a state? (``roa-gym check-env TASK``)

Shaped like ``gymnasium.utils.env_checker``: a row of small ``check_*`` functions, each returning
a :class:`CheckResult` whose message names the likely cause of a failure. The checks:

- ``make``: the env builds and exposes ``get_state`` through its wrapper stack;
- ``spec``: the spec's dimension matches ``get_state()``;
- ``round_trip``: ``reset(options={"state": x})`` then ``get_state()`` gives x back (also with
  angles given unwrapped);
- ``fresh_observation``: observations (pixels included) at two states differ, at one state they
  are identical, and the whole frame stack shows the state just set;
- ``observation_matches_dynamics``: the observation after setting a state equals the one the env
  produced when it reached that state by stepping;
- ``determinism``: two resets to the same x0 give identical trajectories under a fixed action
  sequence, even with another rollout in between;
- ``gymnasium_env_checker``: ``gymnasium.utils.env_checker.check_env`` passes on the wrapped env.

:func:`ensure_checked` runs them once per task file before ``roa-gym evaluate`` (cached under :func:`cache_dir`).

Example:
    >>> from roa_gym.tasks import load_task
    >>> report = check_task(load_task("pendulum-v1"))
    >>> report.ok
    True
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.paths import file_sha256, write_text_atomic
from roa_gym.specs import spec_to_dict
from roa_gym.tasks import ensure_env_registries, load_task

STATE_ATOL = 1e-9
OBS_ATOL = 1e-6


@dataclass(frozen=True)
class CheckResult:
    """One check: its name, whether it passed, what happened, and the likely cause of a failure."""

    name: str
    ok: bool
    message: str
    cause: str = ""
    seconds: float = 0.0

    def __str__(self) -> str:
        mark = "ok  " if self.ok else "FAIL"
        line = f"[{mark}] {self.name}: {self.message} ({self.seconds:.2f} s)"
        if not self.ok and self.cause:
            line += f"\n       likely cause: {self.cause}"
        return line


@dataclass
class CheckReport:
    """All checks of one task. ``ok`` is True when every check passed."""

    task: str
    env_id: str
    results: list[CheckResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether every check passed."""
        return bool(self.results) and all(r.ok for r in self.results)

    @property
    def failures(self) -> list[CheckResult]:
        """The failed checks."""
        return [r for r in self.results if not r.ok]

    def __getitem__(self, name: str) -> CheckResult:
        for r in self.results:
            if r.name == name:
                return r
        raise KeyError(f"no check named {name!r}; checks: {[r.name for r in self.results]}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {"task": self.task, "env_id": self.env_id, "ok": self.ok,
                "results": [r.__dict__.copy() for r in self.results]}

    def __str__(self) -> str:
        head = f"check-env {self.task} ({self.env_id}): " + (
            "all checks passed" if self.ok else f"{len(self.failures)} of {len(self.results)} checks failed")
        return "\n".join([head, *(str(r) for r in self.results)])


class _Fail(Exception):
    def __init__(self, message: str, cause: str = "") -> None:
        super().__init__(message)
        self.message, self.cause = message, cause


@dataclass
class _Ctx:
    task: Any
    env: Any
    rng: np.random.Generator
    steps: int
    n_states: int

    @property
    def spec(self):
        return self.task.spec

    def get_state(self) -> np.ndarray:
        return np.asarray(self.env.get_wrapper_attr("get_state")(), dtype=np.float64)

    def reset_to(self, x: np.ndarray) -> Any:
        obs, _ = self.env.reset(options={"state": np.asarray(x, dtype=np.float64)})
        return obs

    def sample_states(self, k: int) -> np.ndarray:
        """k states near the equilibrium: x_e + U(-1, 1) * w, w = 5 % of the box half-width, at most 0.2
        (0.1 where unbounded), so that rollouts stay inside the ROA of a reasonable closed loop."""
        spec = self.spec
        lo, hi = np.asarray(spec.low), np.asarray(spec.high)
        xe = spec.xe
        h = np.minimum(xe - lo, hi - xe)
        w = np.where(np.isfinite(h), np.minimum(0.05 * h, 0.2), 0.1)
        return xe + self.rng.uniform(-1.0, 1.0, size=(k, spec.n)) * w

    def actions(self, k: int) -> list[Any]:
        space = self.env.action_space
        space.seed(int(self.rng.integers(2**31)))
        return [space.sample() for _ in range(k)]


def _equal(a: Any, b: Any, atol: float = 0.0) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k], atol) for k in a)
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if atol == 0.0:
        return bool(np.array_equal(a, b))
    return bool(np.allclose(a.astype(np.float64), b.astype(np.float64), atol=atol, rtol=0))


def _max_diff(a: Any, b: Any) -> float:
    if isinstance(a, dict):
        return max(_max_diff(a[k], b[k]) for k in a)
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)), initial=0.0))


def _state_err(spec, a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(spec.diff(a) - spec.diff(b))))


# ---- the checks ------------------------------------------------------------------------------
def check_spec(ctx: _Ctx) -> str:
    """The spec's coordinates match the env's state vector."""
    ctx.env.reset(seed=0)
    s = ctx.get_state()
    if s.shape != (ctx.spec.n,):
        raise _Fail(f"expected get_state() of length {ctx.spec.n} ({', '.join(ctx.spec.names)}), "
                    f"actual shape: {s.shape}",
                    "the [spec] table (or the built-in spec) describes another state vector than the adapter reads; "
                    "list the coordinates in get_state() order")
    return f"n = {ctx.spec.n} ({', '.join(ctx.spec.names)})"


def check_round_trip(ctx: _Ctx) -> str:
    """reset(options={"state": x}) then get_state() gives x back, angles wrapped."""
    worst = 0.0
    for x in ctx.sample_states(ctx.n_states):
        ctx.reset_to(x)
        got = ctx.get_state()
        err = _state_err(ctx.spec, got, x)
        worst = max(worst, err)
        if err > STATE_ATOL:
            raise _Fail(f"expected get_state() == {np.round(x, 6).tolist()} after the reset, "
                        f"actual value: {np.round(got, 6).tolist()} (max error {err:.3g})",
                        "the adapter writes where the env does not read, or the env clips/projects states on write "
                        "(joint limits, constraints, a reset that overwrites the state afterwards)")
    if ctx.spec.periodic:
        x = ctx.sample_states(1)[0]
        xu = x.copy()
        xu[list(ctx.spec.periodic)] += 4 * np.pi
        ctx.reset_to(xu)
        err = _state_err(ctx.spec, ctx.get_state(), x)
        if err > 1e-7:
            raise _Fail(f"expected angles given unwrapped (+4 pi) to reach the same state, actual error: {err:.3g}",
                        "the spec's periodic coordinates are not angles of the env, or wrapping is missing")
    return f"{ctx.n_states} states, max error {worst:.2g}"


def check_fresh_observation(ctx: _Ctx) -> str:
    """Observations at two states differ; at one state identical; the stack shows the state set."""
    xa, xb = ctx.sample_states(2)
    xb = ctx.spec.xe + 3.0 * (xb - ctx.spec.xe)  # far enough apart to be seen in 84 x 84 pixels
    oa = ctx.reset_to(xa)
    ob = ctx.reset_to(xb)
    if _equal(oa, ob):
        raise _Fail("expected different observations at two different states, actual value: identical",
                    "the observation was not recomputed after writing the state (dm_control: physics.forward(); "
                    "MuJoCo: mj_forward; a wrapper caching observations outside ResetToState)")
    for _ in range(3):
        ctx.env.step(ctx.actions(1)[0])
    oa2 = ctx.reset_to(xa)
    if not _equal(oa, oa2):
        raise _Fail(f"expected identical observations at the same state, actual max difference: "
                    f"{_max_diff(oa, oa2):.3g}",
                    "the observation depends on more than the state (stale frames, render noise, hidden state)")
    stack = int(getattr(ctx.task, "frame_stack", 1))
    if stack > 1:
        frames = ctx.env.get_wrapper_attr("frames")()
        last = frames[-1]
        for i, f in enumerate(frames[:-1]):
            want = last if ctx.task.frame_pad == "reset" else np.zeros_like(last)
            if not np.array_equal(f, want):
                what = "the frame at x0" if ctx.task.frame_pad == "reset" else "zeros"
                raise _Fail(f"expected frame {i} of the stack to be {what} after a reset to a state, "
                            f"actual value: differs by up to {_max_diff(f, want):.3g}",
                            "the frame stack was not refilled on the reset to a state")
    return "distinct states give distinct observations; same state identical" + (
        f"; all {stack} stacked frames show x0" if stack > 1 else "")


def check_observation_matches_dynamics(ctx: _Ctx) -> str:
    """The observation after setting state s equals the one the env produced on reaching s by a step."""
    x = ctx.sample_states(1)[0]
    ctx.reset_to(x)
    stacked = int(getattr(ctx.task, "frame_stack", 1)) > 1
    worst = 0.0
    for a in ctx.actions(3):
        obs, _, term, trunc, _ = ctx.env.step(a)
        if term or trunc:
            break
        if stacked:  # the newest frame: the rest of a refilled stack is padding by design
            obs = ctx.env.get_wrapper_attr("frames")()[-1]
        o_set = ctx.reset_to(ctx.get_state())
        if stacked:
            o_set = ctx.env.get_wrapper_attr("frames")()[-1]
        d = _max_diff(obs, o_set)
        worst = max(worst, d)
        if d > OBS_ATOL:
            raise _Fail(f"expected the observation at a set state to equal the one produced by stepping there, "
                        f"actual max difference: {d:.3g}",
                        "the observation depends on quantities not in the state vector (constraint forces, "
                        "actuator activations, the last action, kinematics not recomputed after mj_step)")
    return f"max difference {worst:.2g}"


def check_determinism(ctx: _Ctx) -> str:
    """Two resets to x0 give identical trajectories under one action sequence (another rollout between)."""
    x0 = ctx.sample_states(1)[0]
    acts = ctx.actions(ctx.steps)

    def run(x):
        out = [ctx.reset_to(x)]
        states, rewards = [ctx.get_state()], []
        for a in acts:
            obs, r, term, trunc, _ = ctx.env.step(a)
            out.append(obs)
            states.append(ctx.get_state())
            rewards.append(float(r))
            if term or trunc:
                break
        return out, np.array(states), np.array(rewards)

    o1, s1, r1 = run(x0)
    run(ctx.sample_states(1)[0])  # another rollout in between: hidden state must not leak
    o2, s2, r2 = run(x0)
    if s1.shape != s2.shape or not np.array_equal(s1, s2):
        n = min(len(s1), len(s2))
        t = next((i for i in range(n) if not np.array_equal(s1[i], s2[i])), n)
        raise _Fail(f"expected identical state trajectories from the same x0, actual value: they differ from step {t}",
                    "hidden state survives the reset to a state (solver warm start, counters, randomness in step, "
                    "action noise)")
    if len(o1) != len(o2) or not all(_equal(a, b) for a, b in zip(o1, o2)) or not np.array_equal(r1, r2):
        raise _Fail("expected identical observations and rewards from the same x0, actual value: they differ",
                    "observations or rewards depend on more than the state and the action (render noise, RNG)")
    return f"{len(s1) - 1} steps identical"


def check_gymnasium_env_checker(ctx: _Ctx) -> str:
    """gymnasium's own env checker on the wrapped env."""
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            check_env(ctx.env, skip_render_check=True, skip_close_check=True)
        except Exception as e:  # the checker raises AssertionError and friends
            raise _Fail(f"expected gymnasium.utils.env_checker.check_env to pass, actual error: "
                        f"{type(e).__name__}: {e}",
                        "the wrapped observation/action spaces do not match what reset/step return") from e
    return "passed"


CHECKS: tuple[Callable[[_Ctx], str], ...] = (
    check_spec, check_round_trip, check_fresh_observation, check_observation_matches_dynamics,
    check_determinism, check_gymnasium_env_checker,
)


def _name(fn: Callable) -> str:
    return fn.__name__.removeprefix("check_")


def check_task(task: Any, *, n_states: int = 3, steps: int = 20, seed: int = 0,
               checks: tuple[Callable, ...] | None = None) -> CheckReport:
    """Run the reset-to-state checks on a task.

    Args:
        task: a :class:`roa_gym.tasks.Task` or a task name / path.
        n_states: states per round-trip check.
        steps: steps per determinism rollout.
        seed: seeds the sampled states and actions.
        checks: a subset of :data:`CHECKS` (default: all).

    Returns:
        A :class:`CheckReport`; ``report.ok`` is True when all checks passed, ``str(report)`` prints them.
    """
    if not hasattr(task, "make_env"):
        task = load_task(str(task))
    report = CheckReport(task=str(task.name), env_id=str(task.env_id))
    t0 = time.perf_counter()
    try:
        env = task.make_env()
        env.get_wrapper_attr("get_state")
    except Exception as e:
        report.results.append(CheckResult(
            "make", False, f"expected the task's env to build with get_state(), actual error: {type(e).__name__}: {e}",
            "the env has no settable state (see roa_gym.wrappers.adapters) or its dependencies are missing",
            time.perf_counter() - t0))
        return report
    report.results.append(CheckResult("make", True, f"{type(env.unwrapped).__name__} wrapped as {env}",
                                      seconds=time.perf_counter() - t0))
    ctx = _Ctx(task=task, env=env, rng=np.random.default_rng(seed), steps=steps, n_states=n_states)
    try:
        for fn in checks or CHECKS:
            t = time.perf_counter()
            try:
                msg = fn(ctx)
                res = CheckResult(_name(fn), True, msg, seconds=time.perf_counter() - t)
            except _Fail as f:
                res = CheckResult(_name(fn), False, f.message, f.cause, time.perf_counter() - t)
            except Exception as e:
                res = CheckResult(_name(fn), False, f"raised {type(e).__name__}: {e}",
                                  "the env or a wrapper raised while resetting to a state",
                                  time.perf_counter() - t)
            report.results.append(res)
    finally:
        env.close()
    return report


# ---- the cached check before an evaluation ----------------------------------------------------
#: Environment variable naming the cache folder (default ``$XDG_CACHE_HOME/roa_gym``, else ``~/.cache/roa_gym``).
CACHE_ENV_VAR = "ROA_GYM_CACHE_DIR"
#: The quick checks' budget: states per round trip, steps per determinism rollout.
QUICK = {"n_states": 2, "steps": 10}


def cache_dir() -> Path:
    """roa_gym's cache folder: ``$ROA_GYM_CACHE_DIR``, else ``$XDG_CACHE_HOME/roa_gym``, else ``~/.cache/roa_gym``."""
    if os.environ.get(CACHE_ENV_VAR):
        return Path(os.environ[CACHE_ENV_VAR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "roa_gym"


def _module_sha256(env_id: str) -> str:
    """The sha256 of the source file of an env's entry point ("" where it cannot be found): a changed env module
    is checked again."""
    try:
        import importlib
        import inspect

        import gymnasium as gym

        mod_name, _, env_name = env_id.rpartition(":")
        if mod_name:
            importlib.import_module(mod_name)
        ensure_env_registries(env_name)
        entry = gym.spec(env_name).entry_point
        if isinstance(entry, str):
            module = importlib.import_module(entry.partition(":")[0])
        else:
            module = inspect.getmodule(entry)
        path = inspect.getsourcefile(module) if module is not None else None
        return file_sha256(path) if path else ""
    except Exception:  # noqa: BLE001  (no cache key part then; the check still runs)
        return ""


def task_check_key(task: Any) -> str:
    """The cache key of a task's check: the sha256 of its file, of what the loaded task adds to it (overrides such
    as ``cubic:n=5``, the spec), of its env's module file, and of the roa_gym and gymnasium versions."""
    from importlib import metadata

    path = str(getattr(task, "path", "") or "")
    parts = {
        "file": file_sha256(path) if path and os.path.isfile(path) else "", "env_id": task.env_id,
        "env_kwargs": task.env_kwargs, "obs": task.obs, "frame_stack": task.frame_stack, "frame_pad": task.frame_pad,
        "flatten": task.flatten, "action_repeat": task.action_repeat, "render": task.render, "reset": task.reset,
        "spec": spec_to_dict(task.spec), "module": _module_sha256(task.env_id), "quick": QUICK,
        "versions": [metadata.version(d) for d in ("roa-gym", "gymnasium")],
    }
    if task.keys:  # only where set: the keys of tasks without it stay what they were
        parts["keys"] = list(task.keys)
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class CachedCheck:
    """The outcome of :func:`ensure_checked`: the report (None when the cache answered), whether it came from the
    cache, and the cache file."""

    ok: bool
    cached: bool
    report: CheckReport | None
    path: Path

    def error_line(self) -> str:
        """One line naming the first failed check and its fix (for a failed report)."""
        if self.report is None or self.ok:
            return ""
        f = self.report.failures[0]
        more = f" (and {len(self.report.failures) - 1} more)" if len(self.report.failures) > 1 else ""
        return (f"expected task {self.report.task!r} to pass the env check before an evaluation, actual value: check "
                f"{f.name!r} failed{more}: {f.message}; fix: {f.cause or 'see the check'}; "
                f"`roa-gym check-env {self.report.task}` shows every check, and --skip-env-check evaluates anyway "
                f"(the scorecard says so)")


def ensure_checked(task: Any, *, log: Callable[[str], None] | None = None) -> CachedCheck:
    """The quick checks (:func:`check_task` at :data:`QUICK`) on a task not checked before; a pass is cached under
    :func:`cache_dir` by :func:`task_check_key`, so the next evaluation of the same task file is not slowed.

    Args:
        task: a :class:`roa_gym.tasks.Task`.
        log: ``log(str)`` for one line before a check runs and one after (default: silent).
    """
    key = task_check_key(task)
    path = cache_dir() / "env-checks" / f"{key}.json"
    if path.is_file():
        return CachedCheck(ok=True, cached=True, report=None, path=path)
    if log is not None:
        log(f"roa-gym: task {task.name} has not been checked here before: running the quick env checks "
            f"(reset-to-state round trips, fresh observations, determinism; cached in {path.parent})")
    report = check_task(task, **QUICK)
    if log is not None:
        log(f"roa-gym: env check: {str(report).splitlines()[0]}")
    if report.ok:
        try:
            write_text_atomic(path, json.dumps(report.to_dict(), indent=1, default=str) + "\n")
        except OSError as e:
            if log is not None:
                log(f"roa-gym: warning: the env check's pass was not cached ({e}); set ${CACHE_ENV_VAR} to a "
                    f"writable folder")
    return CachedCheck(ok=report.ok, cached=False, report=report, path=path)
