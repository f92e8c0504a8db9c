"""Benchmark tasks: a TOML file per task, loaded into a :class:`Task`.

A task names an env and everything that changes what an agent sees or what "stable" means: env
kwargs, observation mode (state or pixels), frame stack and its padding, render settings, state-spec
overrides and attack defaults. Task files live in the repository's ``envs/`` folder::

    [task]
    name = "cartpole-balance-pixels"
    description = "..."

    [env]
    id = "dm_control/cartpole-balance-v0"
    kwargs = {}
    action_repeat = 4        # optional: hold each action 4 env steps (roa_gym.wrappers.ActionRepeat)

    [observation]
    mode = "pixels"          # "state" | "pixels"
    frame_stack = 3          # 1 = none
    padding = "reset"        # "reset" (repeat the first frame) | "zero" (SB3 VecFrameStack)
    flatten = false          # state mode: flatten a Dict observation into one vector
    keys = ["position"]      # optional, state mode: keep only these entries of a Dict observation

    [render]                 # pixels: part of what the agent sees
    width = 84
    height = 84
    camera_id = 0            # omitted: the env's default camera
    shadowsize = 256         # omitted: the model's; 0 = no shadows
    offsamples = 0           # omitted: MuJoCo's 4 (anti-aliasing); 0 renders about 1.5x faster on a CPU
    skybox = false           # omitted: the model's; false = a black background (dm_control pixel tasks only)
    reflection = false       # omitted: the model's; false = no planar reflections
    supersample = 3          # omitted: 1; renders at 3 width x 3 height, area-averaged to width x height (finer edges)
    channel_order = "hwc"

    [reset]                  # optional: default resets near the equilibrium (x_e +/- half_width)
    half_width = [0.1, 0.1, 0.1, 0.1]

    [params]                 # optional named parameters, passed to the env as kwargs (cubic: n)
    n = 2

    [spec]                   # overrides of the env's built-in StateSpec (roa_gym.specs.spec_from_dict)
    horizon = 500

With ``action_repeat = k`` the closed loop is the held-action loop: x_t is the state after t agent
steps (k t env steps), and the horizon counts agent steps. A built-in spec's horizon is in env steps,
so without a ``[spec] horizon`` it becomes ceil(T / k) agent steps: the same simulated time.

    [attack]                 # defaults for roa_gym.estimate_roa
    p = 2
    grad = "fd-forward"

Where names are looked up, in order (:func:`list_tasks` shows them all):

1. names registered with :func:`register_task` (in code, or by a package's ``roa_gym.tasks`` entry point);
2. the folders in ``$ROA_GYM_TASK_PATH`` (``os.pathsep``-separated, see :func:`task_dirs`);
3. the shipped tasks: the repository's ``envs/`` folder, which a wheel carries as ``roa_gym/data/envs``
   (:mod:`roa_gym.paths`);
4. a registered gymnasium id of a family roa_gym can reset to a state (:data:`BARE_FAMILIES`: classic control,
   gymnasium MuJoCo, the dm_control suite through shimmy), with no task file: :func:`bare_task` builds the tables a
   file would give, from a shipped task on another version of the env with the same spaces, the built-in spec, or
   the env itself (:func:`derived_spec`), and ``Task.origin`` says which.

A path to a ``.toml`` file works too.

Example:
    >>> from roa_gym.tasks import load_task
    >>> task = load_task("cubic:n=5")
    >>> task.params["n"], task.spec.n, task.env_id
    (5, 5, 'roa_gym/Cubic-v0')
    >>> load_task("cubic", n=3).spec.n
    3
    >>> load_task("InvertedPendulum-v4").origin.split(":")[0]  # no task file: invertedpendulum-v5's defaults
    'InvertedPendulum-v4 given as a bare gymnasium id (no task file)'
"""

from __future__ import annotations

import ast
import copy
import difflib
import math
import os
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roa_gym.config import FIELDS, AttackConfig, ConfigError
from roa_gym.errors import SpecError, TaskError, check_keys
from roa_gym.paths import shipped_dir
from roa_gym.specs import StateSpec, get_spec, spec_from_dict, spec_to_dict
from roa_gym.wrappers import (
    ActionRepeat,
    FlattenDictObservation,
    FrameStack,
    PixelObservation,
    ResetToState,
    near_equilibrium_sampler,
)
from roa_gym.wrappers.pixels import set_offsamples, set_reflection, set_shadowsize

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ENV_VAR = "ROA_GYM_TASK_PATH"
#: Entry-point group of packages that register tasks (a zero-argument callable calling register_task).
ENTRY_POINT_GROUP = "roa_gym.tasks"
OBS_MODES = ("state", "pixels")
RENDER_DEFAULTS = {"width": 84, "height": 84, "camera_id": None, "shadowsize": None, "offsamples": None,
                   "skybox": None, "reflection": None, "supersample": None, "channel_order": "hwc"}
_TABLES = {"task", "env", "observation", "render", "reset", "params", "spec", "attack"}
_DICT_OVERRIDES = ("env_kwargs", "render", "spec", "attack", "reset")
_ENV_KEYS = ("id", "kwargs", "action_repeat")
_TASK_KEYS = ("name", "description")
#: [observation] keys and the Task fields (and override names) they set.
_OBS_KEYS = {"mode": "obs", "frame_stack": "frame_stack", "padding": "frame_pad", "flatten": "flatten",
             "keys": "keys"}
_RESET_KEYS = ("half_width",)
_FIELD_OVERRIDES = ("obs", "frame_stack", "frame_pad", "flatten", "keys", "action_repeat")


@dataclass
class Task:
    """One benchmark task (see the module docstring for the file format).

    Attributes:
        name: task name (the file stem unless ``[task] name`` says otherwise).
        env_id: gymnasium id.
        env_kwargs: kwargs for ``gym.make`` (``params`` included).
        obs: ``"state"`` or ``"pixels"``.
        frame_stack: frames stacked (1 = none).
        frame_pad: ``"reset"`` or ``"zero"``.
        render: width, height, camera_id (None: the env's default camera), shadowsize and offsamples (None:
            the model's own), skybox and reflection (None: the model's; false turns them off; skybox only for
            dm_control pixel tasks), supersample (None or 1: render at width x height; k: render k times larger
            and area-average, dm_control and gymnasium MuJoCo pixel tasks), channel_order.
        spec: the state spec (built-in spec of the env with the file's overrides).
        attack: defaults for :func:`roa_gym.estimate_roa`.
        path: the task file.
        params: named parameters (cubic: ``n``, ``m_seed``).
        reset: default-reset settings (``half_width``: resets uniform in x_e +/- half_width).
        flatten: state mode: flatten a Dict observation (dm_control) into one float vector.
        keys: state mode: the entries of a Dict observation the agent sees (``()``: all). dm_control's
            ``("position",)`` hides the rates, so the agent sees what frames show: with ``frame_stack`` 3 it reads
            the positions of its last three steps, as a pixel agent does (a distillation teacher for one).
        description: free text.
        action_repeat: env steps per agent step (1 = none); the horizon counts agent steps.
        origin: where the defaults come from: "" for a task file; for a bare gymnasium id (no task file, see
            :func:`bare_task`), one line stating them (also the spec's description, so the scorecard carries it).
    """

    name: str
    env_id: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    obs: str = "state"
    frame_stack: int = 1
    frame_pad: str = "reset"
    render: dict[str, Any] = field(default_factory=lambda: dict(RENDER_DEFAULTS))
    spec: StateSpec | None = None
    attack: dict[str, Any] = field(default_factory=dict)
    path: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    reset: dict[str, Any] = field(default_factory=dict)
    flatten: bool = False
    keys: tuple[str, ...] = ()
    description: str = ""
    action_repeat: int = 1
    origin: str = ""

    # ---- envs -------------------------------------------------------------------------------
    def _gym_kwargs(self, render_mode: str | None) -> dict[str, Any]:
        kw = dict(self.env_kwargs)
        family = env_family(self.env_id)
        r = self.render
        pixels = self.obs == "pixels"
        if pixels or render_mode is not None:
            mode = "rgb_array" if pixels else render_mode
            cam = {} if r["camera_id"] is None else {"camera_id": r["camera_id"]}
            k = int(r.get("supersample") or 1) if pixels else 1  # PixelObservation area-averages to the frame size
            width, height = r["width"] * k, r["height"] * k
            if family == "roa_gym":
                kw.update(width=r["width"], height=r["height"], shadowsize=r["shadowsize"], **cam)
                if r["offsamples"] is not None:
                    kw["offsamples"] = r["offsamples"]
                if _native_pixels(self.env_id):
                    kw["channel_order"] = r["channel_order"]
                else:
                    kw["render_mode"] = mode
            elif family == "dm_control":
                kw["render_mode"] = mode
                kw["render_kwargs"] = {"width": width, "height": height, **cam}
            elif family == "mujoco":
                kw.update(render_mode=mode, width=width, height=height, **cam)
            else:
                kw["render_mode"] = mode
        return kw

    def make_env(self, render_mode: str | None = None):
        """The env, wrapped: ``ResetToState`` (+ ``ActionRepeat``; + ``PixelObservation`` + ``FrameStack`` for pixels).

        Args:
            render_mode: for state tasks, e.g. ``"rgb_array"`` for videos (pixel tasks always render).
        """
        import gymnasium as gym  # deferred: listing and loading tasks needs no simulator

        ensure_env_registries(self.env_id)
        env = gym.make(self.env_id, **self._gym_kwargs(render_mode))
        sampler = None
        if self.reset.get("half_width") is not None:
            sampler = near_equilibrium_sampler(self.spec, self.reset["half_width"])
        env = ResetToState(env, spec=self.spec, state_sampler=sampler)
        if self.action_repeat > 1:
            env = ActionRepeat(env, self.action_repeat)
        r = self.render
        if self.obs == "pixels":
            if not getattr(env.unwrapped, "pixel_observation", False):
                env = PixelObservation(env, width=r["width"], height=r["height"], channel_order=r["channel_order"],
                                       shadowsize=r["shadowsize"], offsamples=r["offsamples"], skybox=r["skybox"],
                                       reflection=r["reflection"])
            else:
                set_reflection(env, r["reflection"])
        else:
            if render_mode is not None:
                set_shadowsize(env, r["shadowsize"])
                set_offsamples(env, r["offsamples"])
                set_reflection(env, r["reflection"])
            if self.keys:
                env = _filter_keys(env, self.keys, self.name)
            if self.flatten and isinstance(env.observation_space, gym.spaces.Dict):
                env = FlattenDictObservation(env)
        if self.frame_stack > 1:
            env = FrameStack(env, self.frame_stack, padding=self.frame_pad, channel_order=r["channel_order"])
        return env

    def autodiff_possible(self) -> bool:
        """Whether :meth:`torch_loop` can give a loop for a policy loaded from a source; False means it gives None
        for every one, so ``grad=None`` resolves to fd-forward whatever the agent (a suite's cheap "done?" test)."""
        model = TORCH_MODELS.get(self.env_id)
        return self.obs == "state" and self.action_repeat == 1 and model is not None and model.loaded_policies

    def torch_loop(self, policy: Any = None):
        """The differentiable torch closed loop of this task, or None where there is none.

        The models come from :data:`TORCH_MODELS` (:func:`register_torch_model`).

        Args:
            policy: None (Yin pendulum: the shipped Yin controller; cubic: autonomous), a
                :class:`roa_gym.policies.Policy` with a differentiable ``torch_act``, or a torch
                callable ``obs -> action`` (CartPole-v1: ``state -> force`` in newtons).

        Returns:
            A :class:`roa_gym.closed_loop.TorchClosedLoop` with this task's spec, or None (pixel
            tasks, MuJoCo and dm_control envs, no usable policy).
        """
        model = TORCH_MODELS.get(self.env_id)
        if model is None or self.obs != "state" or self.action_repeat != 1:
            return None
        fn = _torch_fn(policy)
        if fn is None and (policy is not None or not model.autonomous):
            return None
        if policy is not None and hasattr(policy, "action_space") and not model.loaded_policies:
            return None
        return model.factory(fn, self)

    def summary(self) -> str:
        """One line: name, env, observation pipeline, state dimension."""
        pipe = self.obs
        if self.obs == "pixels":
            r = self.render
            pipe += f" {r['width']}x{r['height']} {r['channel_order']}"
        if self.keys:
            pipe += " " + "+".join(self.keys)
        if self.frame_stack > 1:
            pipe += f" x{self.frame_stack} ({self.frame_pad})"
        if self.action_repeat > 1:
            pipe += f", action repeat {self.action_repeat}"
        n = self.spec.n if self.spec is not None else "?"
        return f"{self.name}: {self.env_id} [{pipe}] n={n}"


@dataclass(frozen=True)
class TorchModel:
    """A torch model of an env's dynamics, for autodiff (:func:`register_torch_model`).

    Attributes:
        factory: ``factory(fn, task) -> TorchClosedLoop``; ``fn`` is the policy's differentiable ``obs -> action``
            (None for a model that runs without one).
        loaded_policies: whether a policy loaded from a source (with an ``action_space``) may drive it; False where
            the model takes raw torch callables only (CartPole-v1's: state -> force in newtons).
        autonomous: whether the model runs with no policy (``fn`` None).
    """

    factory: Callable[[Callable | None, Any], Any]
    loaded_policies: bool = True
    autonomous: bool = False


#: env id -> its torch model: read by :meth:`Task.torch_loop` and :meth:`Task.autodiff_possible` alike.
TORCH_MODELS: dict[str, TorchModel] = {}


def register_torch_model(env_id: str, factory: Callable[[Callable | None, Any], Any], *,
                         loaded_policies: bool = True, autonomous: bool = False) -> None:
    """Give an env id a torch model, so tasks on it get ``grad="autodiff"`` (:meth:`Task.torch_loop`).

    Args:
        env_id: the gymnasium id.
        factory: ``factory(fn, task) -> TorchClosedLoop`` with ``task.spec``; ``fn`` is the policy's differentiable
            ``obs -> action`` (None where the model is autonomous).
        loaded_policies: whether a policy loaded from a checkpoint may drive it.
        autonomous: whether it runs with no policy.
    """
    TORCH_MODELS[env_id] = TorchModel(factory, loaded_policies=loaded_policies, autonomous=autonomous)


def _yin_model(fn: Callable | None, task: Any) -> Any:
    from roa_gym.systems.pendulum import yin_pendulum_loop

    return yin_pendulum_loop(fn, spec=task.spec)


def _cubic_model(fn: Callable | None, task: Any) -> Any:
    from roa_gym.closed_loop import TorchClosedLoop
    from roa_gym.systems.cubic import CubicSystem

    sysm = CubicSystem.random(int(task.env_kwargs.get("n", 2)), int(task.env_kwargs.get("m_seed", 0)))
    base = sysm.closed_loop()
    return TorchClosedLoop(base.step, task.spec, dtype=base.dtype, name=f"cubic-{sysm.n}")


def _pendulum_v1_model(fn: Callable | None, task: Any) -> Any:
    from roa_gym.systems.pendulum import pendulum_v1_loop

    return pendulum_v1_loop(fn, spec=task.spec)


def _cartpole_v1_model(fn: Callable | None, task: Any) -> Any:
    from roa_gym.systems.cartpole import cartpole_v1_loop

    return cartpole_v1_loop(fn, spec=task.spec)


register_torch_model("roa_gym/YinPendulum-v0", _yin_model, autonomous=True)  # None: the shipped Yin controller
register_torch_model("roa_gym/Cubic-v0", _cubic_model, autonomous=True)
register_torch_model("Pendulum-v1", _pendulum_v1_model)
register_torch_model("CartPole-v1", _cartpole_v1_model, loaded_policies=False)


def _torch_fn(policy: Any) -> Callable | None:
    if policy is None:
        return None
    if hasattr(policy, "torch_act"):
        if not getattr(policy, "differentiable", False):
            return None
        return policy.torch_act
    if callable(policy):
        return policy
    raise TypeError(f"expected None, a Policy or a torch callable obs -> action, actual value: {policy!r}")


# ---- families and registries -----------------------------------------------------------------
def env_family(env_id: str) -> str:
    """``"roa_gym"``, ``"dm_control"``, ``"mujoco"`` (gymnasium MuJoCo) or ``"gymnasium"``."""
    if env_id.startswith("roa_gym/"):
        return "roa_gym"
    if env_id.startswith("dm_control/"):
        return "dm_control"
    import gymnasium as gym

    try:
        entry = str(gym.spec(env_id).entry_point)
    except Exception:  # unknown id: gym.make will say so
        return "gymnasium"
    return "mujoco" if "mujoco" in entry else "gymnasium"


def _native_pixels(env_id: str) -> bool:
    return env_id == "roa_gym/YinPendulumPixels-v0"


def ensure_env_registries(env_id: str) -> None:
    if env_id.startswith("roa_gym/"):
        import roa_gym.envs  # noqa: F401
    elif env_id.startswith("dm_control/"):
        import gymnasium as gym
        import shimmy

        gym.register_envs(shimmy)


def _base_spec(env_id: str, env_kwargs: dict[str, Any]) -> StateSpec | None:
    if env_id.startswith("roa_gym/"):
        import gymnasium as gym

        import roa_gym.envs  # noqa: F401

        try:
            cls = gym.spec(env_id).entry_point
        except Exception as e:
            raise TaskError(f"expected a roa_gym env id in {roa_gym.envs.ENV_IDS}, actual value: {env_id!r}") from e
        if isinstance(cls, str):
            mod, _, attr = cls.partition(":")
            cls = getattr(__import__(mod, fromlist=[attr]), attr)
        kw = {k: v for k, v in env_kwargs.items() if k in ("n", "m_seed", "box")}
        if env_id == "roa_gym/Cubic-v0":
            return cls(**kw).state_spec
        return get_spec(env_id)
    try:
        return get_spec(env_id)
    except SpecError:
        return None


# ---- loading ---------------------------------------------------------------------------------
_REGISTRY: dict[str, Path] = {}
_plugins_loaded = False


def task_dirs() -> list[Path]:
    """Folders searched for task names, in order: ``$ROA_GYM_TASK_PATH``, then the shipped tasks."""
    dirs = [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    dirs.append(shipped_dir("envs"))
    return dirs


def register_task(name: str, path: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Register a task file under a name, as gymnasium's ``register`` does for env ids.

    ``load_task(name)`` (with ``name:key=value`` overrides), :func:`list_tasks` and ``roa-gym envs``
    then know it; a registered name comes before the folders of :func:`task_dirs`. The task's own
    name (``Task.name``) stays the file's: its ``[task] name``, else its stem. The file is read on
    load, not here. A package registers its tasks on import, or, so that the CLI sees them too,
    through an entry point that is called once, on the first lookup::

        [project.entry-points."roa_gym.tasks"]
        my_tasks = "my_package.tasks:register"    # a zero-argument callable that calls register_task

    Args:
        name: the task name (case-insensitive; no ``:``, which starts overrides, and no path separator).
        path: the task file (see the module docstring for the format).
        overwrite: replace a task of that name (registered, or found in a folder) instead of raising.

    Raises:
        TaskError: a bad name, no such file, or a name already taken by another file without ``overwrite``.
    """
    key = str(name).strip().lower()
    if not key or ":" in key or "/" in key or os.sep in key or key.endswith(".toml"):
        raise TaskError(f"expected a task name without ':', '/' or '.toml', actual value: {name!r}")
    p = Path(path).expanduser().resolve()
    if not p.is_file():
        raise TaskError(f"expected an existing task file for {name!r}, actual value: {str(path)!r} (no such file)")
    taken = _REGISTRY.get(key) or _folder_task_files().get(key)
    if not overwrite and taken is not None and taken.resolve() != p:
        raise TaskError(f"a task named {key!r} is already known ({taken}); pass overwrite=True or pick another name")
    _REGISTRY[key] = p


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()()
        except Exception as e:  # noqa: BLE001  (one broken plugin must not hide the other tasks)
            warnings.warn(f"roa_gym: task plugin {ep.name!r} ({ep.value}) failed: {type(e).__name__}: {e}",
                          stacklevel=2)


def _folder_task_files() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for d in task_dirs():
        if d.is_dir():
            for p in sorted(d.glob("*.toml")):
                found.setdefault(p.stem.lower(), p)
    return found


def _task_files() -> dict[str, Path]:
    _load_plugins()
    found = dict(_REGISTRY)
    for k, p in _folder_task_files().items():
        found.setdefault(k, p)
    return found


def list_tasks() -> list[str]:
    """Names of every known task, sorted: the registered ones and those in the folders of :func:`task_dirs`."""
    return sorted(_task_files())


def _parse_value(text: str) -> Any:
    s = text.strip()
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    try:
        return ast.literal_eval(s)
    except (ValueError, SyntaxError):
        return s


def parse_task_name(name: str) -> tuple[str, dict[str, Any]]:
    """``"cubic:n=10,m_seed=1"`` -> ``("cubic", {"n": 10, "m_seed": 1})``."""
    base, sep, rest = name.partition(":")
    over: dict[str, Any] = {}
    if sep:
        for item in filter(None, (s.strip() for s in rest.split(","))):
            key, eq, val = item.partition("=")
            if not eq or not key.strip():
                raise TaskError(f"expected task overrides as name:key=value,key=value, actual value: {name!r}")
            over[key.strip()] = _parse_value(val)
    return base.strip(), over


def _resolve_path(name_or_path: str) -> tuple[Path, dict[str, Any]]:
    p = Path(name_or_path).expanduser()
    if name_or_path.startswith("dm_control/") and not p.is_file():
        raise TaskError(f"expected a registered dm_control id (`roa-gym envs` lists those that work without a task "
                        f"file) or an existing task file, actual value: {name_or_path!r}")
    if p.suffix == ".toml" or os.sep in name_or_path:
        if not p.is_file():
            why = ("a folder: pass the .toml file inside it" if p.is_dir() else "not a regular file" if p.exists()
                   else "no such file")
            raise TaskError(f"expected an existing task file, actual value: {name_or_path!r} ({why})")
        return p, {}
    base, over = parse_task_name(name_or_path)
    files = _task_files()
    key = base.lower()
    if key not in files:
        close = difflib.get_close_matches(key, sorted(files), n=1, cutoff=0.6)
        if close:
            raise TaskError(f"unknown task {base!r}; did you mean {close[0]!r}? (`roa-gym envs` lists the "
                            f"{len(files)} tasks and the gymnasium ids that work without a task file)")
        known = ", ".join(sorted(files)) or "(none found)"
        raise TaskError(
            f"unknown task {base!r}; known tasks: {known}. Give a task name, a path to a .toml file, the id of a "
            f"{_families_text()} env (`roa-gym envs` lists them), add a "
            f"folder with task files to ${ENV_VAR}, or register one with roa_gym.tasks.register_task"
        )
    return files[key], over


def _require_table(d: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise TaskError(f"expected [{key}] to be a table in {path}, actual value: {v!r}")
    return v


def load_task(name_or_path: str, **overrides: Any) -> Task:
    """Load a task by name (``"pendulum-yin-state"``, ``"cubic:n=10"``) or path, with overrides.

    Args:
        name_or_path: a task name from :func:`list_tasks`, optionally with ``:key=value,...``
            overrides, or a path to a ``.toml`` task file.
        **overrides: ``params`` keys (e.g. ``n=10``), ``obs``, ``frame_stack``, ``frame_pad``,
            ``flatten``, or the dicts ``env_kwargs``, ``render``, ``spec``, ``attack``, ``reset``
            (merged into the file's tables).

    Raises:
        TaskError: unknown task, unreadable file, invalid values or unknown override keys.
        SpecError: invalid ``[spec]`` overrides.
    """
    if isinstance(name_or_path, Task):
        return name_or_path if not overrides else _apply(name_or_path, overrides)
    bare = _bare_request(str(name_or_path))
    if bare is not None:
        env_id, name_over = bare
        return bare_task(env_id, **{**name_over, **overrides})
    path, name_over = _resolve_path(str(name_or_path))
    return _build(_read_raw(path), path, {**name_over, **overrides})


def _read_raw(path: Path) -> dict[str, dict[str, Any]]:
    """The tables of a task file, checked against the keys the code reads (a missing table: {})."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise TaskError(f"expected a readable UTF-8 TOML task file, actual value: {path} ({type(e).__name__}: {e})"
                        ) from e
    check_keys(data, _TABLES, where="the top level (tables)", file=path, error=TaskError)
    raw = {k: copy.deepcopy(_require_table(data, k, path)) for k in _TABLES}
    _check_task_keys(raw, path)
    return raw


#: Keys of a task's ``[attack]`` table: every estimator setting (:class:`~roa_gym.config.AttackConfig`) but the seed,
#: which belongs to an evaluation.
ATTACK_KEYS = tuple(k for k in FIELDS if k != "seed")


def _check_task_keys(raw: dict[str, dict[str, Any]], path: Path) -> None:
    """Every table of a task file against the keys the code reads ([params] is free: env kwargs)."""
    from roa_gym.specs import SPEC_KEYS

    known = {"task": _TASK_KEYS, "env": _ENV_KEYS, "observation": _OBS_KEYS, "render": RENDER_DEFAULTS,
             "reset": _RESET_KEYS, "spec": SPEC_KEYS, "attack": ATTACK_KEYS}
    for table, keys in known.items():
        check_keys(raw[table], keys, where=f"[{table}]", file=path, error=TaskError)


def _apply(task: Task, overrides: dict[str, Any]) -> Task:
    if task.origin and not task.path:  # a bare gymnasium id: derived again, with the overrides
        return bare_task(task.env_id, **overrides)
    if not task.path:
        raise TaskError("expected a task loaded from a file to apply overrides to, actual value: no path")
    return load_task(task.path, **overrides)


def _check_render(render: dict[str, Any], path: Path) -> None:
    """Render sizes are part of what a pixel agent sees: positive integers (a 0 or negative size would
    only fail later, in the renderer, with a misleading message)."""
    for k in ("width", "height"):
        v = render[k]
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 8192:
            raise TaskError(f"expected [render] {k} to be an integer in [1, 8192] (pixels), actual value: {v!r} "
                            f"({path})")
    for k, lo in (("camera_id", -1), ("shadowsize", 0), ("offsamples", 0)):
        v = render[k]
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < lo):
            raise TaskError(f"expected [render] {k} to be omitted or an integer >= {lo}, actual value: {v!r} "
                            f"({path})")
    for k in ("skybox", "reflection"):
        if render[k] is not None and not isinstance(render[k], bool):
            raise TaskError(f"expected [render] {k} to be omitted, true or false, actual value: {render[k]!r} ({path})")
    k = render["supersample"]
    if k is not None and (isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 8
                          or k * max(render["width"], render["height"]) > 8192):
        raise TaskError(f"expected [render] supersample to be omitted or an integer in [1, 8] (the render is "
                        f"supersample x width by supersample x height, at most 8192), actual value: {k!r} ({path})")


def _build(raw: dict[str, dict[str, Any]], path: Path, overrides: dict[str, Any], *, file: bool = True) -> Task:
    params = dict(raw["params"])
    env = raw["env"]
    obs_t = raw["observation"]
    defaults = {"obs": "state", "frame_stack": 1, "frame_pad": "reset", "flatten": False, "keys": ()}
    fields: dict[str, Any] = {f: obs_t.get(k, defaults[f]) for k, f in _OBS_KEYS.items()}
    fields["action_repeat"] = env.get("action_repeat", 1)
    dicts = {"env_kwargs": dict(env.get("kwargs", {})), "render": {**RENDER_DEFAULTS, **raw["render"]},
             "spec": dict(raw["spec"]), "attack": dict(raw["attack"]), "reset": dict(raw["reset"])}
    valid = sorted(set(params) | set(_FIELD_OVERRIDES) | set(_DICT_OVERRIDES))
    for k, v in overrides.items():
        if k in params:
            params[k] = v
        elif k in _FIELD_OVERRIDES:
            fields[k] = v
        elif k in _DICT_OVERRIDES:
            if not isinstance(v, dict):
                raise TaskError(f"expected a dict for override {k!r}, actual value: {v!r}")
            dicts[k].update(v)
        else:
            raise TaskError(f"unknown task override {k!r} for {path.stem}; valid keys: {valid}")
    if "id" not in env or not isinstance(env["id"], str):
        raise TaskError(f"expected [env] id = \"<gymnasium id>\" in {path}, actual value: {env.get('id')!r}")
    env_id = env["id"]
    if fields["obs"] not in OBS_MODES:
        raise TaskError(f"expected observation mode in {OBS_MODES}, actual value: {fields['obs']!r} ({path})")
    fs = fields["frame_stack"]
    if isinstance(fs, bool) or not isinstance(fs, int) or fs < 1:
        raise TaskError(f"expected frame_stack >= 1, actual value: {fs!r} ({path})")
    if fields["frame_pad"] not in ("reset", "zero"):
        raise TaskError(f"expected padding in ('reset', 'zero'), actual value: {fields['frame_pad']!r} ({path})")
    keys = fields["keys"]
    if isinstance(keys, str) or not isinstance(keys, (list, tuple)) or not all(
            isinstance(k, str) and k for k in keys):
        raise TaskError(f"expected [observation] keys to be a list of observation names, e.g. [\"position\"], "
                        f"actual value: {keys!r} ({path})")
    if keys and fields["obs"] != "state":
        raise TaskError(f"expected [observation] keys only with mode = \"state\", actual value: mode = "
                        f"{fields['obs']!r} ({path}); drop keys (pixels are the observation)")
    ar = fields["action_repeat"]
    if isinstance(ar, bool) or not isinstance(ar, int) or ar < 1:
        raise TaskError(f"expected [env] action_repeat to be an integer >= 1, actual value: {ar!r} ({path})")
    render = dicts["render"]
    check_keys(render, RENDER_DEFAULTS, where="[render] (or the render override)", file=path, error=TaskError)
    check_keys(dicts["reset"], _RESET_KEYS, where="[reset] (or the reset override)", file=path, error=TaskError)
    if render["channel_order"] not in ("hwc", "chw"):
        raise TaskError(f"expected channel_order in ('hwc', 'chw'), actual value: {render['channel_order']!r}")
    _check_render(render, path)
    check_keys(dicts["attack"], ATTACK_KEYS, where="[attack] (or the attack override)", file=path,
               error=TaskError)
    try:  # every value checked when the task loads, not at the first estimate
        AttackConfig.from_mapping(dicts["attack"], where="[attack]", file=path)
    except ConfigError as e:
        raise TaskError(str(e)) from None
    if render["skybox"] is not None and (fields["obs"] != "pixels" or env_family(env_id) != "dm_control"):
        raise TaskError(f"expected [render] skybox only in a dm_control pixel task, actual value: skybox = "
                        f"{str(render['skybox']).lower()} with mode = {fields['obs']!r} and id {env_id!r} ({path}); "
                        "drop skybox")
    if render["supersample"] not in (None, 1) and (fields["obs"] != "pixels"
                                                   or env_family(env_id) not in ("dm_control", "mujoco")):
        raise TaskError(f"expected [render] supersample only in a dm_control or gymnasium MuJoCo pixel task, actual "
                        f"value: supersample = {render['supersample']} with mode = {fields['obs']!r} and id "
                        f"{env_id!r} ({path}); drop supersample")
    env_kwargs = {**dicts["env_kwargs"], **params}
    base = _base_spec(env_id, env_kwargs)
    if base is None and not dicts["spec"]:
        raise TaskError(f"no built-in state spec for {env_id!r}; give a full [spec] table in {path} "
                        f"(names, equilibrium, low, high, ...)")
    if ar > 1 and base is not None and "horizon" not in dicts["spec"]:
        dicts["spec"]["horizon"] = -(-int(base.horizon) // ar)  # same simulated time, in agent steps
    spec = spec_from_dict(dicts["spec"], base) if dicts["spec"] else base
    name = raw["task"].get("name", path.stem)
    return Task(
        name=name, env_id=env_id, env_kwargs=env_kwargs, obs=fields["obs"], frame_stack=fs,
        frame_pad=fields["frame_pad"], render=render, spec=spec, attack=dicts["attack"],
        path=str(path) if file else "", params=params, reset=dicts["reset"], flatten=bool(fields["flatten"]),
        keys=tuple(keys),
        description=str(raw["task"].get("description", "")), action_repeat=ar,
    )


def _filter_keys(env, keys: tuple[str, ...], name: str):
    """Keep the named entries of a Dict observation (``[observation] keys``), or a one-line error naming the ones
    the env has."""
    import gymnasium as gym

    space = env.observation_space
    if not isinstance(space, gym.spaces.Dict):
        raise TaskError(f"expected a Dict observation for [observation] keys in task {name!r}, actual value: "
                        f"{type(space).__name__}; drop keys")
    missing = [k for k in keys if k not in space.spaces]
    if missing:
        raise TaskError(f"expected [observation] keys among {sorted(space.spaces)} in task {name!r}, actual value: "
                        f"{missing}")
    return gym.wrappers.FilterObservation(env, list(keys))


# ---- bare gymnasium ids ------------------------------------------------------------------------
#: The families of env ids that work as a task without a task file (:func:`bare_task`), and how roa_gym writes
#: their state (:mod:`roa_gym.wrappers.adapters`).
BARE_FAMILIES: dict[str, str] = {
    "classic control": "env.unwrapped.state (gymnasium.envs.classic_control)",
    "gymnasium MuJoCo": "set_state(qpos, qvel) (gymnasium.envs.mujoco)",
    "dm_control": "physics qpos, qvel, then physics.forward() (the dm_control suite through shimmy)",
}
#: Where a user is sent for an env roa_gym cannot reset to a state.
OWN_ENV_POINTER = ('write a task file for it and give the env get_state_vector() / set_state_vector(x) (README.md, '
                   '"Your own env")')
#: The defaults derived for an id with no shipped task and no built-in spec (stated in the spec's description).
BARE_HORIZON = 200
BARE_VELOCITY_BOX = 10.0
BARE_RESETS = 16
BARE_ATTACK = {"p": 2, "grad": "fd-forward", "restarts": 2, "steps": 10}


def _families_text() -> str:
    *head, last = BARE_FAMILIES
    return f"{', '.join(head)} or {last} suite"


def _registry():
    import gymnasium as gym

    return gym.registry


def _entry_module(env_id: str) -> str:
    ep = _registry()[env_id].entry_point
    return ep.partition(":")[0] if isinstance(ep, str) else ""


def _dm_suite_ids() -> set[str]:
    from dm_control import suite

    return {f"dm_control/{d}-{t}-v0" for d, t in suite.ALL_TASKS}


def bare_family(env_id: str) -> str | None:
    """The family in :data:`BARE_FAMILIES` of a registered gymnasium id, or None where roa_gym cannot reset it to a
    state without a task file (Box2D, toy text, Atari, dm_control's composer envs, ...)."""
    if env_id.startswith("dm_control/"):
        return "dm_control" if env_id in _dm_suite_ids() else None
    mod = _entry_module(env_id) if env_id in _registry() else ""
    if mod.startswith("gymnasium.envs.classic_control"):
        return "classic control"
    if mod.startswith("gymnasium.envs.mujoco"):
        return "gymnasium MuJoCo"
    return None


def bare_env_ids() -> dict[str, list[str]]:
    """Every registered id that works as a bare task, by family (:data:`BARE_FAMILIES`); no env is made."""
    ensure_env_registries("dm_control/")
    out: dict[str, list[str]] = {f: [] for f in BARE_FAMILIES}
    for env_id in sorted(_registry(), key=str.lower):
        fam = bare_family(env_id)
        if fam is not None:
            out[fam].append(env_id)
    return out


def _canonical_id(name: str) -> str | None:
    """The registered gymnasium id ``name`` spells (case-insensitively), or None."""
    if name.startswith(("dm_control/", "roa_gym/")) or "/" not in name:
        ensure_env_registries(name)
    reg = _registry()
    if name in reg:
        return name
    by_lower = {k.lower(): k for k in reg}
    return by_lower.get(name.lower())


def _bare_request(name_or_path: str) -> tuple[str, dict[str, Any]] | None:
    """``(env id, overrides)`` where a task name is a gymnasium id and no task file or task name: a bare task."""
    if name_or_path.endswith(".toml") or os.path.exists(name_or_path):
        return None
    base, over = parse_task_name(name_or_path)
    if not base or base.lower() in _task_files() or base.startswith("roa_gym/"):
        return None  # a task name (names come first), or roa_gym's own envs (each has its task files)
    if os.sep in base and not base.startswith("dm_control/"):
        return None  # a path
    env_id = _canonical_id(base)
    if env_id is None:
        return None
    return env_id, over


def _strip_version(env_id: str) -> str:
    base, sep, v = env_id.rpartition("-v")
    return (base if sep and v.isdigit() else env_id).lower()


def _shipped_candidates(env_id: str) -> list[tuple[str, Path, dict[str, dict[str, Any]]]]:
    """Shipped or registered state tasks on this env or another version of it, with their tables (:func:`_read_raw`):
    the exact id first, then those without action repeat or frame stack, then by name."""
    found = []
    for name, path in _task_files().items():
        try:
            raw = _read_raw(path)
        except TaskError:
            continue
        other = raw["env"].get("id")
        if not isinstance(other, str) or _strip_version(other) != _strip_version(env_id):
            continue
        if raw["observation"].get("mode", "state") != "state":
            continue
        plain = raw["env"].get("action_repeat", 1) == 1 and raw["observation"].get("frame_stack", 1) == 1
        found.append(((other != env_id, not plain, name), name, path, raw))
    return [(n, p, raw) for _, n, p, raw in sorted(found, key=lambda f: f[0])]


def _spaces(task: Task) -> tuple[Any, Any]:
    env = task.make_env()
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def bare_task(env_id: str, **overrides: Any) -> Task:
    """A task for a bare gymnasium id, with no task file: the same dict a task file would give, built here.

    Its defaults are, in order: a shipped (or registered) state task on this env or another version of it whose
    observation and action spaces are those of this id (``InvertedPendulum-v4`` takes ``invertedpendulum-v5``'s
    spec, horizon, delta and attack settings); else the built-in state spec of this id
    (:data:`roa_gym.builtin_specs.SPECS`); else a spec derived from the env (:func:`derived_spec`). ``Task.origin``
    and the spec's description state which, so the scorecard carries it.

    Args:
        env_id: a gymnasium id of a family in :data:`BARE_FAMILIES` (case-insensitive).
        **overrides: as for :func:`load_task` (``spec={...}``, ``attack={...}``, ...).

    Raises:
        TaskError: not a registered id, or one roa_gym cannot reset to a state (the message says what to do).
    """
    canon = _canonical_id(env_id)
    if canon is None:
        raise TaskError(f"expected a registered gymnasium id, actual value: {env_id!r}")
    env_id = canon
    family = bare_family(env_id)
    if family is None:
        where = _entry_module(env_id) or "a dm_control composer env"  # registered: _canonical_id found it
        raise TaskError(f"cannot reset {env_id} ({where}) to a state without a task file: bare ids work for "
                        f"{_families_text()} envs (`roa-gym envs` lists them); for another env, {OWN_ENV_POINTER}")
    pseudo = Path(env_id)
    obs = {"mode": "state", "flatten": True} if family == "dm_control" else {"mode": "state"}
    skipped: list[str] = []
    for name, path, raw in _shipped_candidates(env_id):
        shipped = _build(copy.deepcopy(raw), path, {})
        raw["env"]["id"] = env_id
        raw["task"] = {"name": env_id}
        raw["spec"] = spec_to_dict(shipped.spec)
        raw["reset"] = {}
        shipped_path = _display(path)
        try:
            task = _build(copy.deepcopy(raw), pseudo, {}, file=False)
            same = env_id == shipped.env_id or _spaces(task) == _spaces(shipped)
        except Exception:  # noqa: BLE001  (another state dimension, say: try the next, else derive and say why)
            same = False
        if not same:
            skipped.append(name)
            continue
        origin = (f"{env_id} given as a bare gymnasium id (no task file): the defaults of the shipped task {name} "
                  f"({shipped_path}{', same observation and action spaces' if env_id != shipped.env_id else ''}): "
                  f"T={shipped.spec.horizon}, delta={shipped.spec.delta:g}, its box and C, [attack] "
                  f"{_attack_text(raw['attack'])}")
        raw["spec"]["description"] = f"{origin}. {shipped.spec.description}".strip()
        return _bare_build(raw, pseudo, overrides, origin)
    other = (f" (the shipped task{'s' if len(skipped) > 1 else ''} {', '.join(skipped)}: another version of the env, "
             f"with other observation or action spaces)" if skipped else "")
    try:
        base = get_spec(env_id)
    except SpecError:
        base = None
    if base is not None:
        origin = (f"{env_id} given as a bare gymnasium id (no task file){other}: roa_gym's built-in state spec for it "
                  f"(roa_gym.builtin_specs): T={base.horizon}, delta={base.delta:g}, its box and C; [attack] "
                  f"{_attack_text(BARE_ATTACK)}")
        raw = _bare_raw(env_id, obs, {"description": f"{origin}. {base.description}"})
        return _bare_build(raw, pseudo, overrides, origin)
    spec_d, how = derived_spec(env_id, flatten=obs.get("flatten", False))
    origin = (f"{env_id} given as a bare gymnasium id (no task file) with no shipped task{other} or built-in spec: "
              f"defaults derived from the env: {how}; [attack] {_attack_text(BARE_ATTACK)}")
    spec_d["description"] = origin
    return _bare_build(_bare_raw(env_id, obs, spec_d), pseudo, overrides, origin)


def _display(path: Path) -> str:
    try:
        return path.resolve().relative_to(shipped_dir("envs").resolve().parent).as_posix()
    except ValueError:
        return str(path)


def _attack_text(attack: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in attack.items()) or "the estimator's defaults"


def _bare_raw(env_id: str, obs: dict[str, Any], spec: dict[str, Any]) -> dict[str, dict[str, Any]]:
    raw: dict[str, dict[str, Any]] = {k: {} for k in _TABLES}
    raw["task"] = {"name": env_id}
    raw["env"] = {"id": env_id}
    raw["observation"] = dict(obs)
    raw["spec"] = spec
    raw["attack"] = dict(BARE_ATTACK)
    return raw


def _bare_build(raw: dict[str, dict[str, Any]], pseudo: Path, overrides: dict[str, Any], origin: str) -> Task:
    task = _build(raw, pseudo, overrides, file=False)
    task.origin = origin
    task.description = origin
    return task


def _mujoco_layout(model: Any) -> list[tuple[str, str, bool, tuple[float, float] | None]]:
    """Per qpos coordinate, then per qvel coordinate: (name, unit, periodic, range or None) from the model's
    joints (a hinge without limits is an angle, periodic)."""
    import mujoco

    free = ("x", "y", "z", "qw", "qx", "qy", "qz")
    pos: list[tuple[int, tuple]] = []
    vel: list[tuple[int, tuple]] = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        kind, qa, da = int(model.jnt_type[j]), int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        rng = tuple(float(v) for v in model.jnt_range[j]) if model.jnt_limited[j] else None
        if kind == mujoco.mjtJoint.mjJNT_FREE:
            pos += [(qa + i, (f"{name}_{c}", "m" if i < 3 else "", False, None)) for i, c in enumerate(free)]
            vel += [(da + i, (f"{name}_{c}", "m/s" if i < 3 else "rad/s", False, None))
                    for i, c in enumerate(("vx", "vy", "vz", "wx", "wy", "wz"))]
        elif kind == mujoco.mjtJoint.mjJNT_BALL:
            pos += [(qa + i, (f"{name}_{c}", "", False, None)) for i, c in enumerate(free[3:])]
            vel += [(da + i, (f"{name}_{c}", "rad/s", False, None)) for i, c in enumerate(("wx", "wy", "wz"))]
        else:
            hinge = kind == mujoco.mjtJoint.mjJNT_HINGE
            pos.append((qa, (name, "rad" if hinge else "m", hinge and rng is None, rng)))
            vel.append((da, (f"{name}_dot", "rad/s" if hinge else "m/s", False, None)))
    return [v for _, v in sorted(pos)] + [v for _, v in sorted(vel)]


def derived_spec(env_id: str, *, flatten: bool = False) -> tuple[dict[str, Any], str]:
    """A ``[spec]`` table for an id with no shipped task and no built-in spec, derived from the env, and the rules
    in words (for the scorecard).

    - coordinates: MuJoCo and dm_control: ``concat(qpos, qvel)`` named after the model's joints, a hinge without
      limits periodic; classic control: ``env.unwrapped.state``, named ``x0, x1, ...``;
    - equilibrium x_e: the model's reference state (gymnasium MuJoCo: ``init_qpos, init_qvel``; dm_control:
      ``qpos0`` at rest); classic control: the middle of the states of 16 seeded resets, rounded at the decimal of
      their spread (Acrobot: 0; MountainCar: position -0.5, velocity 0);
    - box: a limited joint's range, +-pi about x_e for an angle, x_e +- 1 for other positions, +-10 for velocities;
      classic control: the observation space's finite bounds where the observation is the state, else x_e +- 1;
    - C maps the box to the unit cube; T = min(the env's time limit, 200); delta = (0.1 ||h||_2)^2 for the box's
      half-widths h (the final state within a tenth of the box's half-diagonal); termination is failure for
      gymnasium MuJoCo (its terminations are falls), not otherwise.
    """
    import gymnasium as gym
    import numpy as np

    ensure_env_registries(env_id)
    family = bare_family(env_id)
    try:
        env = gym.make(env_id)
    except Exception as e:  # noqa: BLE001  (gymnasium's own refusal, e.g. Pusher-v4 under mujoco >= 3)
        raise TaskError(f"gymnasium could not make {env_id} ({type(e).__name__}: {' '.join(str(e).split())[:200]})"
                        ) from None
    try:
        try:
            wrapped = ResetToState(env)
        except Exception as e:  # noqa: BLE001  (StateNotSettable, or an env that breaks on inspection)
            raise TaskError(f"cannot reset {env_id} to a state ({' '.join(str(e).split())[:160]}); "
                            f"{OWN_ENV_POINTER}") from None
        states = []
        for seed in range(BARE_RESETS):
            wrapped.reset(seed=seed)
            states.append(wrapped.get_state())
        states_a = np.asarray(states, dtype=np.float64)
        n = states_a.shape[1]
        base = env.unwrapped
        if family in ("gymnasium MuJoCo", "dm_control"):
            model = base.model if family == "gymnasium MuJoCo" else base._env.physics.model.ptr
            layout = _mujoco_layout(model)
            if family == "gymnasium MuJoCo":
                xe = np.concatenate([base.init_qpos, base.init_qvel]).astype(np.float64)
                xe_how = "x_e = the model's init_qpos, init_qvel"
            else:
                xe = np.concatenate([np.asarray(model.qpos0), np.zeros(model.nv)]).astype(np.float64)
                xe_how = "x_e = the model's qpos0 at rest"
            nq = len(xe) - int(model.nv)
            low, high = [], []
            for i, (_, _, periodic, rng) in enumerate(layout):
                if i >= nq:
                    h = (xe[i] - BARE_VELOCITY_BOX, xe[i] + BARE_VELOCITY_BOX)
                elif rng is not None and rng[0] < xe[i] < rng[1]:
                    h = rng
                elif periodic:
                    h = (xe[i] - np.pi, xe[i] + np.pi)
                else:
                    h = (xe[i] - 1.0, xe[i] + 1.0)
                low.append(h[0])
                high.append(h[1])
            names = [c[0] for c in layout]
            units = [c[1] for c in layout]
            periodic_idx = [i for i, c in enumerate(layout) if c[2]]
            box_how = (f"box: joint ranges, +-pi for angles, +-1 for other positions, +-{BARE_VELOCITY_BOX:g} for "
                       f"velocities")
        else:
            lo_s, hi_s = states_a.min(axis=0), states_a.max(axis=0)
            mid, spread = (lo_s + hi_s) / 2, hi_s - lo_s
            xe = np.array([round(float(m), -math.floor(math.log10(d))) if d > 0 else float(m)
                           for m, d in zip(mid, spread)]) + 0.0
            xe_how = f"x_e = the middle of {BARE_RESETS} seeded resets' states, rounded at the decimal of their spread"
            space = env.observation_space
            obs_lo = np.asarray(getattr(space, "low", np.full(n, -np.inf)), dtype=np.float64).reshape(-1)
            obs_hi = np.asarray(getattr(space, "high", np.full(n, np.inf)), dtype=np.float64).reshape(-1)
            if obs_lo.shape != (n,):
                obs_lo, obs_hi = np.full(n, -np.inf), np.full(n, np.inf)
            ok = np.isfinite(obs_lo) & np.isfinite(obs_hi) & (obs_lo < xe) & (xe < obs_hi)
            low = np.where(ok, obs_lo, xe - 1.0).tolist()
            high = np.where(ok, obs_hi, xe + 1.0).tolist()
            names = [f"x{i}" for i in range(n)]
            units, periodic_idx = None, []
            box_how = ("box: the observation space's bounds (the observation is the state)" if ok.all() else
                       "box: the observation space's finite bounds where the observation is the state, else x_e +- 1"
                       if ok.any() else "box: x_e +- 1 (the env states no bounds of its state)")
        if len(names) != n:
            raise TaskError(f"cannot derive a state spec for {env_id}: its model names {len(names)} coordinates, its "
                            f"state has {n}; {OWN_ENV_POINTER}")
        low_a, high_a = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        half = np.minimum(xe - low_a, high_a - xe)
        delta = float(f"{(0.1 * float(np.linalg.norm(half))) ** 2:.3g}")
        limit = getattr(env.spec, "max_episode_steps", None) or BARE_HORIZON
        horizon = int(min(limit, BARE_HORIZON))
        spec = {"names": names, "equilibrium": [float(v) for v in xe], "periodic": periodic_idx,
                "low": [float(v) for v in low_a], "high": [float(v) for v in high_a],
                "scale": [float(2.0 / (h - lo)) for lo, h in zip(low_a, high_a)], "horizon": horizon, "delta": delta,
                "termination_is_failure": family == "gymnasium MuJoCo",
                "slice_axes": [0, 1] if n > 1 else [0, 0]}
        if units is not None:
            spec["units"] = units
    finally:
        env.close()
    how = (f"state {', '.join(names)}; {xe_how}; {box_how}; C maps the box to the unit cube; T = {horizon} "
           f"(min of the time limit and {BARE_HORIZON}); delta = {delta:g} ((0.1 |half-widths|)^2); termination "
           f"{'is' if spec['termination_is_failure'] else 'is not'} failure")
    return spec, how
