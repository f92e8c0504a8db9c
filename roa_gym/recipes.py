"""Training recipes: reading one, the training env it describes, the return protocol of a model card and the
bundle a run writes. Shared by :mod:`roa_gym.train` (SB3 algorithms) and :mod:`roa_gym.distill` (distillation),
which import it and not each other.
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Any

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover  (python < 3.11)
    import tomli as tomllib  # type: ignore[no-redef]

import gymnasium as gym

from roa_gym import bundles
from roa_gym.bundles import dumps_toml
from roa_gym.evaluate import run_episodes
from roa_gym.paths import checkout_root, shipped_dir
from roa_gym.wrappers import near_equilibrium_sampler

#: The shipped recipes: the checkout's ``agents/recipes``, or the installed package's copy of it.
RECIPE_DIR = shipped_dir("agents") / "recipes"


#: The sections a recipe file may hold.
SECTIONS = ("recipe", "train", "hyperparams", "drq", "roa", "output", "distill")


def project_root() -> Path:
    """The folder recipe paths (``[output] bundle``, ``[distill] teacher``) and model-card paths are
    relative to: the checkout, or the working folder when roa_gym is installed from a wheel."""
    return checkout_root() or Path.cwd()


def find_recipe(recipe: str | os.PathLike) -> Path:
    """A recipe path, or a name looked up in ``agents/recipes/`` (with or without ``.toml``)."""
    p = Path(recipe)
    for cand in (p, RECIPE_DIR / p, RECIPE_DIR / f"{p}.toml"):
        if cand.is_file():
            return cand
    known = sorted(q.stem for q in RECIPE_DIR.glob("*.toml")) if RECIPE_DIR.is_dir() else []
    raise FileNotFoundError(f"expected a recipe file or one of {known}, actual value: {str(recipe)!r}")


def load_recipe(recipe: str | os.PathLike) -> dict[str, Any]:
    """Read and check a recipe (see the module docstring); ``_path`` holds its file."""
    path = find_recipe(recipe)
    with open(path, "rb") as f:
        try:
            r = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"expected a valid TOML recipe, actual value: {path} ({e})") from None
    unknown = sorted(set(r) - set(SECTIONS))
    if unknown:
        raise ValueError(f"expected recipe sections among {SECTIONS}, actual value: {unknown!r} in {path}")
    head = r.get("recipe", {})
    for key in ("task", "algorithm"):
        if key not in head:
            raise ValueError(f"expected [recipe] {key} = ..., actual value: missing in {path}")
    r["_path"] = str(path)
    return r


class SampledReset(gym.Wrapper):
    """Training-time resets: a plain ``reset()`` starts at a state drawn by ``sampler(rng)``.

    ``reset(options={"state": x0})`` still goes to the given state.
    """

    def __init__(self, env: gym.Env, sampler, seed: int | None = None) -> None:
        super().__init__(env)
        self.sampler = sampler
        self._rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        if "state" not in options:
            options["state"] = self.sampler(self._rng)
        return self.env.reset(seed=seed, options=options)


class DeviationWrapper(gym.Wrapper):
    """Base of the training wrappers that look at ``d = spec.diff(get_state())`` after each step, with
    a per-coordinate parameter broadcast to the state dimension (``setting`` names it in the error when it does
    not broadcast)."""

    setting, unit = "the wrapper's parameter", "value"

    def __init__(self, env: gym.Env, spec, values) -> None:
        super().__init__(env)
        self.state_spec = spec
        try:
            self._per_coordinate = np.broadcast_to(np.asarray(values, dtype=np.float64), (spec.n,)).copy()
        except ValueError:
            raise ValueError(f"expected {self.setting} as one {self.unit} or {spec.n} (one per state coordinate), "
                             f"actual value: {values!r}") from None
        self._get_state = env.get_wrapper_attr("get_state")

    def deviation(self) -> np.ndarray:
        return self.state_spec.diff(np.asarray(self._get_state(), dtype=np.float64))


class StateCostReward(DeviationWrapper):
    """Training-time reward shaping: ``r - sum_i w_i d_i^2`` with ``d = spec.diff(get_state())``.

    dm_control's balance reward barely penalises an off-centre cart, so a SAC agent learns to keep
    the pole up while the cart wanders; the ROA spec asks for convergence to the equilibrium. The
    Monitor (and the model card's evaluation return) records the env's own reward, not this one.
    """

    setting, unit = "[train] state_cost", "weight"

    def __init__(self, env: gym.Env, spec, weights) -> None:
        super().__init__(env, spec, weights)
        self.w = self._per_coordinate

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        d = self.deviation()
        return obs, float(r) - float(np.sum(self.w * d * d)), term, trunc, info


class TerminateOutside(DeviationWrapper):
    """Training-time early termination: ``terminated=True`` once any coordinate of
    ``spec.diff(get_state())`` leaves ``[-half_width, half_width]``.

    A balance task that never terminates (dm_control's cartpole) fills the replay buffer with
    fallen-pole steps that teach nothing about balancing; ending the episode there (as gymnasium's
    InvertedDoublePendulum does) keeps the data near the equilibrium and makes falling cost the
    rest of the episode's reward. The evaluation env and the ROA are unchanged.
    """

    setting, unit = "[train] terminate_half_width", "half-width"

    def __init__(self, env: gym.Env, spec, half_width) -> None:
        super().__init__(env, spec, half_width)
        if not np.all(self._per_coordinate > 0):
            raise ValueError(f"expected terminate_half_width > 0 (one value or {spec.n}), actual value: "
                             f"{half_width!r}")
        self.half_width = self._per_coordinate

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        outside = bool(np.any(np.abs(self.deviation()) > self.half_width))
        return obs, r, bool(term) or outside, trunc, info


class RepeatAction(gym.Wrapper):
    """Training-time action repeat: each agent action is held for ``k`` env steps, their rewards summed; the
    observation is the last step's. It stops early at termination or truncation.

    One env step of a finely discretised task (the Yin pendulum: dt = 0.02 s) changes the state by
    O(dt), so a critic's Q barely depends on the action and its error hides the difference; holding the action
    k steps makes each transition's action effect k times larger. The trained policy is evaluated (and its ROA
    estimated) on the task itself, acting every step: the frames it sees are the same consecutive-step frame
    stacks, only its decision rate differs."""

    def __init__(self, env: gym.Env, k: int) -> None:
        super().__init__(env)
        if int(k) < 1:
            raise ValueError(f"expected [train] action_repeat >= 1, actual value: {k!r}")
        self.k = int(k)

    def step(self, action):
        total = 0.0
        for _ in range(self.k):
            obs, r, term, trunc, info = self.env.step(action)
            total += float(r)
            if term or trunc:
                break
        return obs, total, term, trunc, info


class ObservationNoise(gym.ObservationWrapper):
    """Training-time observation noise: each observation entry ``i`` gets Gaussian noise of std ``std[i]``
    (one value broadcasts), drawn afresh every step, at resets too.

    A state agent that is the teacher of a pixel student acts, through the student, on states read off frames,
    and velocities read off a few stacked frames are the noisiest part. A teacher trained on such readings
    learns a policy that tolerates them (``agents/warm-starts/teacher_velocity_noise.py`` measures it); the
    evaluation env and the ROA see the clean observation. To roll out a trained policy on noisy readings, wrap
    the policy instead: :class:`roa_gym.policies.ObservationNoise`."""

    def __init__(self, env: gym.Env, std, seed: int | None = None) -> None:
        super().__init__(env)
        shape = env.observation_space.shape
        if not isinstance(env.observation_space, gym.spaces.Box) or len(shape) != 1:
            raise ValueError(f"expected [train] observation_noise on a flat Box observation, actual value: "
                             f"{env.observation_space}")
        try:
            self.std = np.broadcast_to(np.asarray(std, dtype=np.float64), shape).copy()
        except ValueError:
            raise ValueError(f"expected [train] observation_noise as one std or {shape[0]} (one per observation "
                             f"entry), actual value: {std!r}") from None
        if not np.all(self.std >= 0):
            raise ValueError(f"expected [train] observation_noise >= 0, actual value: {std!r}")
        self._rng = np.random.default_rng(seed)

    def observation(self, obs):
        noisy = np.asarray(obs, dtype=np.float64) + self.std * self._rng.normal(size=self.std.shape)
        return noisy.astype(self.observation_space.dtype)


def make_train_env(task, recipe: dict[str, Any], seed: int, *, monitor_dir: str | None = None, append: bool = False):
    """The task's env with the recipe's training reset distribution, episode limit, early termination,
    reward shaping, action repeat and observation noise (``append``: the Monitor appends to an existing
    ``monitor.csv``, for a resumed run). The Monitor sits inside the shaping and the repeat: it logs the env's
    own reward per env step, so episode lengths and returns compare across recipes."""
    from stable_baselines3.common.monitor import Monitor

    tr = recipe.get("train", {})
    env = task.make_env()
    if "max_episode_steps" in tr:
        env = gym.wrappers.TimeLimit(env, int(tr["max_episode_steps"]))
    if "reset_half_width" in tr:
        env = SampledReset(env, near_equilibrium_sampler(task.spec, tr["reset_half_width"]), seed=seed)
    if "terminate_half_width" in tr:  # inside the Monitor: its episodes end where training's do
        env = TerminateOutside(env, task.spec, tr["terminate_half_width"])
    env = Monitor(env, None if monitor_dir is None else os.path.join(monitor_dir, "monitor.csv"),
                  override_existing=not append)
    if "state_cost" in tr:  # outside the Monitor: logged returns stay the env's own reward
        env = StateCostReward(env, task.spec, tr["state_cost"])
    if "action_repeat" in tr:  # the shaping above applies at every env step
        env = RepeatAction(env, int(tr["action_repeat"]))
    if "observation_noise" in tr:  # outermost: what the agent reads; rewards and terminations use the true state
        env = ObservationNoise(env, tr["observation_noise"], seed=seed)
    return env


def episode_return(act, task, n_episodes: int = 10, seed: int = 1000,
                   max_episode_steps: int | None = None) -> tuple[float, float]:
    """Mean and std of the undiscounted episode return of a batched ``act(obs_batch)`` on the task's own env.

    The one return protocol of roa_gym (:func:`roa_gym.evaluate.run_episodes`, which scorecards use too):
    deterministic actions, the task env's default resets, episode ``i`` reset with ``seed + i``, until
    termination or truncation (or ``max_episode_steps``). Model cards and the agents table use seed 1000.
    """
    def make_env():
        env = task.make_env()
        return gym.wrappers.TimeLimit(env, int(max_episode_steps)) if max_episode_steps is not None else env

    stats = run_episodes(make_env, act, int(n_episodes), seed=int(seed), n_envs=min(8, max(1, int(n_episodes))))
    return stats.mean, stats.std


def evaluate_return(model, task, n_episodes: int = 10, seed: int = 1000,
                    max_episode_steps: int | None = None) -> tuple[float, float]:
    """:func:`episode_return` of an SB3 model's deterministic actions (``model.predict``, batched)."""
    return episode_return(lambda obs: model.predict(obs, deterministic=True)[0], task, n_episodes, seed,
                          max_episode_steps)


def policy_return(policy, task, n_episodes: int = 10, seed: int = 1000,
                  max_episode_steps: int | None = None) -> tuple[float, float]:
    """:func:`episode_return` of any batched black-box policy (``policy.act``)."""
    return episode_return(policy.act, task, n_episodes, seed, max_episode_steps)


def relative_to_project(p: str | os.PathLike) -> str:
    """``p`` relative to the checkout (:func:`project_root`) where it lies inside it, else as given."""
    try:
        return str(Path(p).resolve().relative_to(project_root()))
    except ValueError:
        return str(p)


def save_bundle(model, out: str | os.PathLike, *, task, algorithm: str, command: str, steps: int,
                eval_return: tuple[float, float], n_eval_episodes: int, recipe_path: str | None, seed: int,
                wall_s: float, training: dict[str, Any] | None = None, provenance: dict[str, Any] | None = None,
                observation_space=None) -> Path:
    """Save the model (no replay buffer) as an agent bundle (``roa_gym.bundles`` format); return the folder.

    The card's observation is the task env's observation as the policy receives it: pixel tasks stack
    frames inside the env (``Task.make_env``), so the card says ``frame_stack = 1`` and records the
    task's render and stacking settings under ``[training] task_pixels``.
    """
    out = Path(out)
    pixels = getattr(task, "obs", "state") == "pixels"
    if observation_space is None:
        env = task.make_env()
        observation_space = env.observation_space
        env.close()
    tr = {"command": command, "recipe": relative_to_project(recipe_path) if recipe_path else None,
          "algorithm": algorithm, "steps": int(steps), "seed": int(seed), "wall_s": round(float(wall_s), 1),
          "device": str(model.device), "policy_class": f"{type(model.policy).__module__}.{type(model.policy).__name__}"}
    if int(getattr(task, "action_repeat", 1) or 1) > 1:
        tr["action_repeat"] = int(task.action_repeat)
    if pixels:
        r = dict(getattr(task, "render", {}) or {})
        tr["task_pixels"] = {"width": r.get("width"), "height": r.get("height"), "camera_id": r.get("camera_id"),
                             "frame_stack": int(task.frame_stack), "frame_pad": task.frame_pad,
                             **{k: r[k] for k in ("shadowsize", "offsamples", "skybox", "reflection", "supersample")
                                if r.get(k) is not None}}
    tr.update(training or {})
    order = task.render.get("channel_order", "hwc") if pixels else None
    bundles.save_bundle(
        out, model, task=getattr(task, "name", None), env_id=getattr(task, "env_id", None),
        obs_mode="pixels" if pixels else "state", channel_order=order, observation_space=observation_space,
        action_space=model.action_space, training=tr,
        evaluation={"mean_return": eval_return[0], "std_return": eval_return[1], "episodes": int(n_eval_episodes),
                    "protocol": "deterministic actions; the task env's default resets"},
        provenance={"source": "trained by roa_gym.train", "license": "MIT", **(provenance or {})}, overwrite=True)
    compact_card_spaces(out / "agent.toml")
    return out


def compact_card_spaces(card: str | os.PathLike) -> None:
    """Rewrite uniform Box bounds in ``[spaces]`` as scalars plus ``shape`` (an image Box would otherwise be
    written element by element: ~800 kB for 84 x 84 x 9). ``roa_gym.bundles.space_from_dict`` broadcasts them."""
    path = Path(card)
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    changed = False
    for key, sp in dict(raw.get("spaces", {})).items():
        if isinstance(sp, dict) and sp.get("type") == "Box":
            lo, hi = np.asarray(sp["low"], float), np.asarray(sp["high"], float)
            if lo.ndim > 1 and np.all(lo == lo.flat[0]) and np.all(hi == hi.flat[0]):
                raw["spaces"][key] = {"type": "Box", "low": float(lo.flat[0]), "high": float(hi.flat[0]),
                                      "shape": list(lo.shape), "dtype": sp.get("dtype", "float32")}
                changed = True
    if changed:
        header = "# roa_gym agent bundle: model card. Format: see roa_gym/bundles.py"
        tmp = path.with_suffix(".toml.tmp")
        tmp.write_text(dumps_toml(raw, header), encoding="utf-8")
        os.replace(tmp, path)


def flat_hyperparams(hp: dict[str, Any]) -> dict[str, Any]:
    """Hyperparameters for a model card: a nested table's values as text (a schedule, a policy_kwargs entry)."""
    return {k: (v if not isinstance(v, dict) else {kk: str(vv) for kk, vv in v.items()}) for k, v in hp.items()}


def train_command(recipe: str, steps: int | None, out: Any, seed: int | None) -> str:
    """The ``roa-gym train`` command line that reruns a recipe (an option that is None is left out)."""
    parts = ["roa-gym", "train", relative_to_project(recipe)]
    if steps is not None:
        parts += ["--timesteps", str(int(steps))]
    if out is not None:
        parts += ["--out", relative_to_project(out)]
    if seed is not None:
        parts += ["--seed", str(seed)]
    return shlex.join(parts)


def card_return(model, task, recipe: dict[str, Any]) -> tuple[float, float, int]:
    """The return a model card records: ``[train] n_eval_episodes`` (default 10) episodes of
    :func:`evaluate_return` at the recipe's ``max_episode_steps``; (mean, std, episodes)."""
    tr = recipe.get("train", {})
    n_ep = int(tr.get("n_eval_episodes", 10))
    mean, std = evaluate_return(model, task, n_ep, max_episode_steps=tr.get("max_episode_steps"))[:2]
    return mean, std, n_ep


# The names before they were public, for importers that have not switched yet (roa_gym/train.py).
