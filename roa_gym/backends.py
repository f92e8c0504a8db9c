"""Where the rollout workers of :class:`roa_gym.rollout.GymClosedLoop` run: processes on this machine or Ray actors.

A backend keeps ``workers`` long-lived hosts. Each host builds its state **once**, when it starts:
``build(*args)`` (for ``GymClosedLoop``: its env copies and the policy, loaded from its source), and then
serves requests. A request is a list of pieces of one batch, ``[(row0, x0_piece), ...]``, with the
horizon, ``tail_from`` and whether to record trajectories; the answer is the rollouts of the pieces, in
order, and the env steps and seconds (policy, env) that request cost. The caller cuts the batch and
reassembles the answers (``GymClosedLoop._run_workers``, the one code path for both backends); a
backend only sends request i to some host and hands the answers back in request order. Every host is
built alike and a row's seed is its index in the batch, so it does not matter which host serves which
request.

- :class:`ProcessBackend` (``backend="process"``): a :class:`concurrent.futures.ProcessPoolExecutor` of
  spawned processes, each initialised once (``initializer``) with its host. A worker process that dies
  (killed, out of memory, a crash in the simulator) is not retried: the call raises
  :class:`~roa_gym.errors.RolloutWorkerDied`, one line naming the pid and its exit signal, and the next
  call starts a fresh pool. (A local process that dies usually dies again: the OOM killer or a crash
  in native code; retrying would double the time to that error. Use Ray for fault tolerance.) A worker
  whose parent dies (``kill -9``) exits within :data:`PARENT_POLL_S` seconds (:func:`exit_with_parent`).
- :class:`RayBackend` (``backend="ray"``): ``workers`` Ray actors (one CPU each), placed by Ray over the
  cluster's nodes. An actor whose process dies is restarted (its host rebuilt from the same arguments)
  and the request it was serving runs again (``max_restarts`` / ``max_task_retries``); the answer is
  the same, since a host's results depend only on the request. Ray is imported only here, and only
  when this backend is asked for.
"""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from roa_gym.config import BACKENDS, check_backend
from roa_gym.errors import DependencyNotInstalled, RolloutWorkerDied

#: How often Ray restarts an actor that died, and reruns the request it was serving.
RAY_MAX_RESTARTS = 3
#: Environment variables a Ray started here hands to its workers (rendering, own task files).
RAY_ENV_VARS = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "ROA_GYM_TASK_PATH")


__all__ = ["BACKENDS", "ProcessBackend", "RayBackend", "check_backend", "init_ray", "start_backend"]


# ---- the host: one worker's state, in a process or an actor -------------------------------------------------
class _Host:
    """What one worker holds: ``build(*args)``, an object with ``run(x0, horizon, tail_from=, record=, row0=)``,
    ``env_steps``, ``policy_s``, ``env_s``, ``render_s`` and ``close()`` (a ``roa_gym.rollout._EnvPool``)."""

    def __init__(self, build: Callable[..., Any], args: tuple) -> None:
        self.pool = None
        self.error = None
        try:
            self.pool = build(*args)
        except BaseException:  # reported with the first request, as the reason the worker cannot serve
            self.error = traceback.format_exc()

    def ready(self) -> int:
        if self.pool is None:
            raise RuntimeError(f"a rollout worker failed to start (pid {os.getpid()}):\n{self.error}")
        return os.getpid()

    def handle(self, request: tuple) -> tuple[list, int, float, float, float]:
        self.ready()
        pieces, horizon, tail_from, record = request
        pool = self.pool
        steps, policy_s, env_s, render_s = pool.env_steps, pool.policy_s, pool.env_s, pool.render_s
        outs = [pool.run(x0, horizon, tail_from=tail_from, record=record, row0=row0) for row0, x0 in pieces]
        return (outs, pool.env_steps - steps, pool.policy_s - policy_s, pool.env_s - env_s,
                pool.render_s - render_s)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None


# ---- processes on this machine ------------------------------------------------------------------------------
_HOST: _Host | None = None  # the host of a worker process (set by its initializer)


def _build_from(payload: bytes) -> Any:
    build, args = pickle.loads(payload)
    return build(*args)


#: How often a worker process looks whether the process that started it is still there (seconds).
PARENT_POLL_S = 0.5


def exit_with_parent(parent: int, every: float = PARENT_POLL_S) -> threading.Thread:
    """In a worker process: a daemon thread that ends the process (``os._exit``) as soon as ``parent``, the process
    that started it, is gone. A parent killed with ``kill -9`` cannot stop its workers; without this they (each
    with its env copies and policy) and the pool's resource tracker lived on, orphaned."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(1)

    t = threading.Thread(target=watch, name="roa-gym-parent-watch", daemon=True)
    t.start()
    return t


def _init_process(payload: bytes, parent: int | None = None) -> None:
    global _HOST
    import multiprocessing.util

    if parent is not None:
        exit_with_parent(parent)
    _HOST = _Host(_build_from, (payload,))  # never raises: a start error is the answer to every request
    multiprocessing.util.Finalize(_HOST, _HOST.close, exitpriority=10)  # close the env copies at the pool's end


def _process_ready() -> int:
    return _HOST.ready()


def _process_handle(request: tuple) -> tuple:
    return _HOST.handle(request)


class ProcessBackend:
    """``workers`` spawned processes (a :class:`~concurrent.futures.ProcessPoolExecutor`), each initialised once."""

    kind = "process"

    def __init__(self, build: Callable[..., Any], args: tuple, workers: int, *, start_method: str = "spawn") -> None:
        try:
            self._payload = pickle.dumps((build, args))
        except Exception as exc:
            raise TypeError(
                f"expected a picklable env factory and policy for workers={workers} (a Task or a module-level "
                f"function, and a picklable policy, a PolicyLoader or a path), actual error: {exc}; or use workers=1"
            ) from exc
        self.workers = int(workers)
        self.start_method = start_method
        self._ex = None
        self._procs: dict[int, Any] = {}
        self._start()

    def _start(self) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self._ex = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context(self.start_method),
                                       initializer=_init_process, initargs=(self._payload, os.getpid()))
        # One call per worker starts them all now (the executor spawns a process per call while none is idle) and
        # reports a start error here, not at the first batch.
        try:
            self._wait([self._ex.submit(_process_ready) for _ in range(self.workers)])
        except BaseException:
            self.close()
            raise
        self._procs = dict(getattr(self._ex, "_processes", None) or {})

    @property
    def pids(self) -> list[int]:
        return sorted(self._procs)

    def map(self, requests: Sequence[tuple]) -> list:
        """The answers to the requests, in their order."""
        if self._ex is None:  # a worker died in an earlier call: a fresh pool
            self._start()
        return self._wait([self._ex.submit(_process_handle, r) for r in requests])

    def _wait(self, futures: list) -> list:
        from concurrent.futures.process import BrokenProcessPool

        try:
            return [f.result() for f in futures]
        except BrokenProcessPool:
            dead = self._dead()
            self.close()
            raise RolloutWorkerDied(
                f"a rollout worker died ({dead}); its batch is lost: look for the kernel's out-of-memory killer "
                f"(each worker holds n_envs env copies and a policy) or a crash in the simulator, use fewer --workers "
                f"or --n-envs, or backend='ray', which restarts a lost worker and reruns its share") from None

    def _dead(self) -> str:
        procs = dict(self._procs or getattr(self._ex, "_processes", None) or {})
        # the broken pool stops the others and reaps them all from its own thread: wait until every exit code is in
        deadline = time.monotonic() + 10
        while any(getattr(p, "exitcode", 0) is None for p in procs.values()) and time.monotonic() < deadline:
            time.sleep(0.02)
        died = []
        for pid, proc in sorted(procs.items()):
            code = getattr(proc, "exitcode", None)
            if code is None or code == 0 or code == -signal.SIGTERM:  # alive, or stopped by the broken pool itself
                continue
            try:
                how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit status {code}"
            except ValueError:
                how = f"exit code {code}"
            died.append(f"pid {pid}, {how}")
        return "; ".join(died) if died else "pid " + ", ".join(str(p) for p in sorted(procs)) + " (one of them)"

    def close(self) -> None:
        ex, self._ex = self._ex, None
        if ex is not None:
            ex.shutdown(wait=True, cancel_futures=True)


# ---- Ray actors ---------------------------------------------------------------------------------------------
class _RolloutActor:
    """A Ray actor holding one host (its env copies and policy, built once per actor life)."""

    def __init__(self, payload: tuple) -> None:
        self.host = _Host(*payload)

    def ready(self) -> int:
        return self.host.ready()

    def pid(self) -> int:
        return os.getpid()

    def node(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def handle(self, request: tuple) -> tuple:
        return self.host.handle(request)

    def close(self) -> None:
        self.host.close()


_ACTOR_CLASS = None


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise DependencyNotInstalled("expected Ray for backend='ray', actual value: not installed; pip install "
                                     "'roa-gym[ray]'") from None
    return ray


def init_ray(address: str | None = None) -> Any:
    """Join (or start) Ray unless this process already has: ``address`` None, ``""`` or ``"local"`` is
    ``ray.init()``'s own choice (``$RAY_ADDRESS``, else the cluster ``ray start`` runs on this machine, else a new
    local Ray), ``"auto"`` or ``host:port`` joins that cluster. The workers get this process's rendering and
    task-path variables (:data:`RAY_ENV_VARS`). Returns the ``ray`` module."""
    ray = _import_ray()
    if not ray.is_initialized():
        env = {k: os.environ[k] for k in RAY_ENV_VARS if k in os.environ}
        ray.init(address=None if address in (None, "", "local") else address, include_dashboard=False,
                 log_to_driver=False,
                 runtime_env={"env_vars": env} if env else None)
    return ray


class RayBackend:
    """``workers`` Ray actors (one CPU each), restarted by Ray with their request rerun when their process dies."""

    kind = "ray"

    def __init__(self, build: Callable[..., Any], args: tuple, workers: int, *, address: str | None = None) -> None:
        global _ACTOR_CLASS
        ray = init_ray(address)
        if _ACTOR_CLASS is None:
            _ACTOR_CLASS = ray.remote(num_cpus=1, max_restarts=RAY_MAX_RESTARTS,
                                      max_task_retries=RAY_MAX_RESTARTS)(_RolloutActor)
        self._ray = ray
        self.workers = int(workers)
        # By value: a small payload (a task, a PolicyLoader) travels inside the actor's creation task, which Ray
        # keeps for restarts (a reference to a stored object may be gone by then).
        payload = (build, args)
        self.actors = [_ACTOR_CLASS.remote(payload) for _ in range(self.workers)]
        try:
            ray.get([a.ready.remote() for a in self.actors])
        except ray.exceptions.RayActorError as e:
            self.close()
            raise RolloutWorkerDied(
                f"a rollout worker (Ray actor) could not start: {' '.join(str(e).split())[:300]}; check that every "
                f"node has roa_gym installed and the agent's and task's files at the same paths") from None
        except BaseException as e:
            self.close()
            raise _unwrap(ray, e) from None

    @property
    def pids(self) -> list[int]:
        return self._ray.get([a.pid.remote() for a in self.actors])

    def map(self, requests: Sequence[tuple]) -> list:
        """The answers to the requests, in their order (request i to actor i mod workers)."""
        refs = [self.actors[i % len(self.actors)].handle.remote(r) for i, r in enumerate(requests)]
        try:
            return self._ray.get(refs)
        except self._ray.exceptions.RayActorError as e:
            raise RolloutWorkerDied(
                f"a rollout worker (Ray actor) died more than {RAY_MAX_RESTARTS} times: "
                f"{' '.join(str(e).split())[:300]}; check the Ray logs of its node (ray status) for the cause") \
                from None
        except self._ray.exceptions.RayTaskError as e:
            raise _unwrap(self._ray, e) from None

    def close(self) -> None:
        actors, self.actors = getattr(self, "actors", []), []
        if not actors:
            return
        try:
            closing = [a.close.remote() for a in actors]  # the env copies first (GL contexts, files)
            self._ray.wait(closing, num_returns=len(closing), timeout=30)
            for a in actors:
                self._ray.kill(a, no_restart=True)
        except Exception:  # noqa: BLE001  (Ray already shut down: nothing left to end)
            pass


def _unwrap(ray: Any, e: BaseException) -> BaseException:
    """A worker's own error as its own exception (``RayTaskError.cause``), so a bad policy or env reads as it does
    in this process; anything else unchanged."""
    cause = getattr(e, "cause", None) if isinstance(e, ray.exceptions.RayTaskError) else None
    return cause if isinstance(cause, BaseException) else e


def start_backend(kind: str, build: Callable[..., Any], args: tuple, workers: int, *, start_method: str = "spawn",
                  address: str | None = None) -> ProcessBackend | RayBackend:
    """A started backend of ``kind`` (``"process"`` or ``"ray"``) with ``workers`` hosts, each ``build(*args)``."""
    if kind == "process":
        return ProcessBackend(build, args, workers, start_method=start_method)
    if kind == "ray":
        return RayBackend(build, args, workers, address=address)
    raise ValueError(f"expected backend 'process' or 'ray', actual value: {kind!r}")
