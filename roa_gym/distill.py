"""Pixel agents by distillation: DAgger from a state agent onto rendered frames.

SAC-DrQ from pixels needs far more compute than two shared CPU cores give. This module makes a
pixel agent in the *same checkpoint format* (an SB3 ``SAC`` zip with :class:`roa_gym.drq.DrQSACPolicy`
and the DrQ encoder) by imitation instead: the student's actor (encoder + MLP) is trained by
behaviour cloning on the teacher's actions, with DAgger (Ross, Gordon & Bagnell, 2011) to fix the
covariate shift.

Each DAgger iteration ``k``:

1. roll out ``n_envs`` pixel-env copies for ``episodes`` episodes from training resets; each step
   the *teacher* acts with probability ``beta_k = beta0 ** k`` (``beta_0 = 1``: the first round is
   pure teacher), otherwise the student acts (its deterministic action);
2. label every visited frame stack with the teacher's action at that state: the state comes from
   the pixel env's ``get_state()``, and the teacher sees the observation its own (state) task gives
   at that state (``teacher_env.reset(options={"state": x})``);
3. aggregate, and fit the student's deterministic action to the labels (MSE in the squashed
   [-1, 1] action space) for ``epochs`` passes, with DrQ random shifts on the frames.

Optionally (``state_weight > 0``) the encoder also learns to read the state: a linear head on its
features regresses the (standardised) state of each frame stack, an auxiliary loss added to the BC loss.
The action labels of a precise balancing task are a steep function of the state and give the encoder
one number per frame to learn from; the state gives it as many as the state has components, the
geometry the actor needs. The head is dropped afterwards: the saved student is the same SB3 zip.

The critic of the saved model is untrained (it is never used to act); the model card says so.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from roa_gym.log import enable
from roa_gym.policies import load_policy
from roa_gym.preprocess import FrameStacker
from roa_gym.recipes import TerminateOutside, card_return, project_root, save_bundle
from roa_gym.tasks import load_task
from roa_gym.wrappers import near_equilibrium_sampler

#: Default student architecture for shipped distilled agents: the DrQ encoder shape (4 conv 3x3, 32
#: channels, LayerNorm+tanh to 50 features) with strides (2, 2, 2, 1) instead of (2, 1, 1, 1), and a
#: 2 x 256 actor MLP, so a bundle stays ~1 MB (the DrQ 84 x 84 encoder's Linear alone is 2M params).
SMALL_STUDENT: dict[str, Any] = {"strides": (2, 2, 2, 1), "net_arch": {"pi": [256, 256], "qf": [64, 64]}}

_log = logging.getLogger(__name__)


class _Teacher:
    """Teacher actions at given states: the teacher policy on its own task's observation there.

    A teacher task with ``frame_stack`` k > 1 (e.g. the positions of the last k steps, as frames show them) is
    fed the stack of its single-step observations at each env copy's last k states, padded at a reset as its
    task's ``FrameStack`` pads (each copy's own :class:`~roa_gym.preprocess.FrameStacker`, the stacking a policy
    with ``frame_stack`` does itself): :meth:`act` takes the env copies' indices, and :meth:`start` begins a copy's
    history at its reset state."""

    def __init__(self, policy, task) -> None:
        self.policy = policy
        self.stack, self.pad = int(task.frame_stack), task.frame_pad
        self.env = (replace(task, frame_stack=1) if self.stack > 1 else task).make_env()
        self.env.reset(seed=0)
        self._stackers: dict[int, FrameStacker] = {}

    def obs_at(self, x: np.ndarray):
        obs, _ = self.env.reset(options={"state": np.asarray(x, float)})
        return obs

    def start(self, slots) -> None:
        """Forget the histories of these env copies (they were reset)."""
        for i in slots:
            self._stackers.pop(int(i), None)

    def act(self, states: np.ndarray, slots=None) -> np.ndarray:
        obs = [self.obs_at(x) for x in states]
        if self.stack > 1:
            if slots is None:
                raise ValueError("expected the env copies' indices (slots) for a frame-stacked teacher task, "
                                 "actual value: None")
            for i in slots:  # a copy's stacker is made at its first step after start()
                if int(i) not in self._stackers:
                    self._stackers[int(i)] = FrameStacker(self.stack, -1, self.pad)
            obs = [self._stackers[int(i)](np.asarray(o)[None])[0] for i, o in zip(slots, obs)]
        if isinstance(obs[0], dict):
            batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        else:
            batch = np.stack(obs)
        return np.asarray(self.policy.act(batch), dtype=np.float32).reshape(len(states), -1)


def _teacher_policy(teacher: Any):
    if hasattr(teacher, "act"):
        return teacher
    return load_policy(teacher)


def make_student(env, *, seed: int = 0, device: str = "cpu", student: dict[str, Any] | None = None):
    """An SB3 SAC model with the DrQ policy, for the pixel env (only its actor gets trained here)."""
    from stable_baselines3 import SAC

    from roa_gym.drq import DrQReplayBuffer, DrQSACPolicy, drq_policy_kwargs

    cfg = dict(SMALL_STUDENT if student is None else student)
    pk = drq_policy_kwargs(**cfg)
    return SAC(DrQSACPolicy, env, replay_buffer_class=DrQReplayBuffer, buffer_size=1, learning_starts=0,
               policy_kwargs=pk, seed=seed, device=device, verbose=0)


def _state_getter(env):
    return env.get_wrapper_attr("get_state")


def collect(envs, student, teacher: _Teacher, *, beta: float, episodes: int, episode_steps: int, sampler,
            rng: np.random.Generator, teacher_noise: float = 0.0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """Roll out ``episodes`` episodes over the env copies in lockstep; return (frames, teacher actions, states,
    stats): the states are those the frame stacks were rendered at.

    ``teacher_noise``: std of Gaussian noise, as a fraction of the action's half-range, added to the action
    *executed* at the steps where the teacher acts (DART, Laskey et al. 2017); the label stays the teacher's
    clean action, so the data shows how the teacher recovers from the small errors a student makes."""
    frames: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    visited: list[np.ndarray] = []
    low, high = envs[0].action_space.low, envs[0].action_space.high
    rets: list[float] = []
    lengths: list[int] = []
    done_eps = 0
    while done_eps < episodes:
        k = min(len(envs), episodes - done_eps)
        obs = [envs[i].reset(options={"state": sampler(rng)})[0] for i in range(k)]
        teacher.start(range(k))
        ret = np.zeros(k)
        length = np.zeros(k, int)
        alive = np.ones(k, bool)
        for _ in range(episode_steps):
            idx = np.flatnonzero(alive)
            if idx.size == 0:
                break
            states = np.stack([_state_getter(envs[i])() for i in idx])
            ta = teacher.act(states, idx)
            ob = np.stack([obs[i] for i in idx])
            frames.append(ob)
            labels.append(ta)
            visited.append(states)
            use_teacher = rng.random(idx.size) < beta
            ex = ta
            if teacher_noise > 0:
                ex = ta + rng.normal(size=ta.shape).astype(np.float32) * float(teacher_noise) * (high - low) / 2
            if np.all(use_teacher):
                act = ex
            else:
                sa, _ = student.predict(ob, deterministic=True)
                act = np.where(use_teacher[:, None], ex, np.asarray(sa, np.float32).reshape(idx.size, -1))
            act = np.clip(act, low, high)
            for j, i in enumerate(idx):
                o, rwd, term, trunc, _ = envs[i].step(act[j])
                obs[i] = o
                ret[i] += float(rwd)
                length[i] += 1
                if term:
                    alive[i] = False
        rets += list(ret)
        lengths += list(length)
        done_eps += k
    stats = {"mean_return": float(np.mean(rets)), "mean_steps": float(np.mean(lengths))}
    return np.concatenate(frames), np.concatenate(labels), np.concatenate(visited), stats


class StateHead:
    """The auxiliary state readout: a linear map from the student's encoder features to the standardised state.

    ``scale`` (per component, e.g. the spread of the first round's states) fixes the standardisation, so the
    targets do not move as the dataset grows."""

    def __init__(self, features_dim: int, x_e: np.ndarray, scale: np.ndarray) -> None:
        import torch as th

        self.linear = th.nn.Linear(int(features_dim), len(x_e))
        self.x_e = th.as_tensor(np.asarray(x_e, float), dtype=th.float32)
        self.scale = th.as_tensor(np.maximum(np.asarray(scale, float), 1e-6), dtype=th.float32)

    def loss(self, features, states):
        target = (states - self.x_e) / self.scale
        return ((self.linear(features) - target) ** 2).mean()

    def fit_lstsq(self, features, states) -> None:
        """Set the readout to the least-squares fit of the standardised states on ``features``."""
        import torch as th

        target = (th.as_tensor(np.asarray(states), dtype=th.float32) - self.x_e) / self.scale
        X = th.cat([features, th.ones(len(features), 1)], 1)
        sol = th.linalg.lstsq(X.double(), target.double()).solution.float()
        with th.no_grad():
            self.linear.weight.copy_(sol[:-1].T)
            self.linear.bias.copy_(sol[-1])

    def explained(self, features, states) -> np.ndarray:
        """Per state component, 1 - residual variance / variance of the standardised target (R^2)."""
        import torch as th

        with th.no_grad():
            target = (states - self.x_e) / self.scale
            res = ((self.linear(features) - target) ** 2).mean(0)
            var = target.var(0).clamp_min(1e-12)
        return (1 - res / var).numpy()


def fit(student, frames: np.ndarray, labels: np.ndarray, *, epochs: int, batch_size: int = 64, lr: float = 1e-3,
        pad: int = 4, rng: np.random.Generator, optimizer=None, states: np.ndarray | None = None,
        state_head: StateHead | None = None, state_weight: float = 0.0) -> tuple[float, Any]:
    """Behaviour cloning of the student's actor on (frames, teacher actions); returns (last BC loss, optimizer).

    With ``state_head``, ``states`` and ``state_weight > 0`` the loss is BC + ``state_weight`` x the head's
    state-regression loss (the returned loss is the BC part alone, comparable across settings)."""
    import torch as th

    from roa_gym.drq import random_shift

    pol = student.policy
    actor = pol.actor
    low = th.as_tensor(student.action_space.low, dtype=th.float32)
    high = th.as_tensor(student.action_space.high, dtype=th.float32)
    y_all = th.as_tensor(labels, dtype=th.float32)
    y_all = th.clamp(2 * (y_all - low) / (high - low) - 1, -0.97, 0.97)  # squashed target, away from tanh's flats
    aux = state_head is not None and states is not None and float(state_weight) > 0
    if aux and len(states) != len(frames):
        raise ValueError(f"fit: {len(states)} states for {len(frames)} frame stacks; pass one state per frame stack")
    s_all = th.as_tensor(states, dtype=th.float32) if aux else None
    if optimizer is None:
        params = list(actor.parameters()) + (list(state_head.linear.parameters()) if aux else [])
        optimizer = th.optim.Adam(params, lr=lr)
    opt = optimizer
    pol.set_training_mode(True)
    n = len(frames)
    last = float("nan")
    for _ in range(int(epochs)):
        perm = rng.permutation(n)
        losses = []
        for s in range(0, n, batch_size):
            b = perm[s:s + batch_size]
            obs, _ = pol.obs_to_tensor(frames[b])
            obs = random_shift(obs, pad)
            features = actor.extract_features(obs, actor.features_extractor)  # attached: BC trains the encoder
            mean = th.tanh(actor.mu(actor.latent_pi(features)))
            bc = ((mean - y_all[b]) ** 2).mean()
            loss = bc + float(state_weight) * state_head.loss(features, s_all[b]) if aux else bc
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(bc.item())
        last = float(np.mean(losses))
    pol.set_training_mode(False)
    return last, opt


def _features(student, frames: np.ndarray, batch_size: int = 256):
    """The actor's encoder features of ``frames`` (no shift augmentation, no gradient)."""
    import torch as th

    actor = student.policy.actor
    feats = []
    with th.no_grad():
        for s in range(0, len(frames), batch_size):
            obs, _ = student.policy.obs_to_tensor(frames[s:s + batch_size])
            feats.append(actor.extract_features(obs, actor.features_extractor))
    return th.cat(feats)


def state_readout(student, state_head: StateHead, frames: np.ndarray, states: np.ndarray,
                  batch_size: int = 256) -> np.ndarray:
    """R^2 per state component of the head's readout of ``states`` from ``frames`` (no shift augmentation)."""
    import torch as th

    return state_head.explained(_features(student, frames, batch_size), th.as_tensor(states, dtype=th.float32))


def _warm_start(model, source: str | Path, device: str) -> None:
    """Load a trained student's policy weights (a bundle folder or its SB3 zip) into ``model``."""
    from stable_baselines3 import SAC

    path = Path(source)
    if path.is_dir():
        path = path / "model.zip"
    if not path.is_file():
        raise FileNotFoundError(f"expected init_student to be a student bundle folder or its model.zip, actual "
                                f"value: {str(source)!r} (no such file); train that student first or fix the path")
    src = SAC.load(path, device=device).policy.actor.state_dict()  # only the actor is distilled (and shipped)
    own = model.policy.actor.state_dict()
    if own.keys() != src.keys() or any(own[k].shape != src[k].shape for k in own):
        raise ValueError(f"expected init_student {str(source)!r} to have the student's architecture, actual value: "
                         "different layers or shapes; use the same [distill] student settings as the run it came from")
    model.policy.actor.load_state_dict(src)


def calibrate_at_equilibrium(model, student_task, target: float | np.ndarray = 0.0) -> np.ndarray:
    """Shift the student's deterministic action so that at x_e it is ``target`` (the teacher's action there).

    The student's action at x_e's frames (the task env's reset to x_e: every frame of the stack x_e's) is moved to
    ``target`` by adding the difference of their pre-tanh values to the bias of the actor's last layer: x_e is then a
    fixed point of the student's loop where the teacher's is one, and its actions elsewhere move by about the same
    amount (exactly so in the pre-tanh space). A BC fit leaves a small offset at x_e (a -0.013 action on the two-pole
    pixel student), which the teacher's feedback turns into a standing offset of the state.

    Args:
        model: the SB3 SAC student (``roa_gym.drq.DrQSACPolicy``), changed in place.
        student_task: its pixel task.
        target: the action at x_e (the teacher's), in the env's action units, inside the action space's bounds.

    Returns:
        The added bias (the pre-tanh shift), one entry per action dimension.
    """
    import torch as th

    env = student_task.make_env()
    obs, _ = env.reset(options={"state": np.asarray(student_task.spec.xe, float)})
    env.close()
    actor = model.policy.actor
    tgt = np.broadcast_to(np.asarray(target, np.float64), actor.mu.bias.shape)
    tgt = np.clip(model.policy.scale_action(tgt), -1 + 1e-6, 1 - 1e-6)  # the policy's [-1, 1] (tanh) scale
    with th.no_grad():
        x, _ = model.policy.obs_to_tensor(np.asarray(obs)[None])
        u0 = actor.mu(actor.latent_pi(actor.extract_features(x, actor.features_extractor)))[0]
        shift = th.as_tensor(np.arctanh(tgt), dtype=u0.dtype) - u0
        actor.mu.bias.add_(shift)
    return shift.numpy().astype(np.float64)


def distill(teacher: Any, teacher_task, student_task, *, iterations: int = 6, episodes: int = 8,
            episode_steps: int = 150, n_envs: int = 8, epochs: int = 4, beta0: float = 0.5, batch_size: int = 64,
            lr: float = 1e-3, pad: int = 4, reset_half_width: Any = None, terminate_half_width: Any = None,
            max_samples: int = 20_000, teacher_noise: float = 0.0, final_epochs: int = 0, state_weight: float = 0.0,
            student: dict[str, Any] | None = None, init_student: str | Path | None = None, first_round: int = 0,
            checkpoint: str | Path | None = None, calibrate: bool = False,
            seed: int = 0, device: str = "cpu", verbose: int = 1, log_csv: str | Path | None = None):
    """DAgger distillation of a state agent into a pixel agent (an SB3 SAC zip with the DrQ policy).

    Args:
        teacher: the state agent: a ``Policy`` (``act``) or a source for ``load_policy``.
        teacher_task: the teacher's (state) task, used to turn states into its observations.
        student_task: the pixel task.
        iterations: DAgger rounds (round 0 is pure teacher).
        episodes: episodes collected per round.
        episode_steps: steps per episode.
        n_envs: pixel-env copies stepped in lockstep.
        epochs: BC passes over the aggregated data per round.
        beta0: teacher-mixing base; round k uses ``beta0 ** k``.
        batch_size, lr, pad: BC settings (pad: DrQ random-shift pixels).
        reset_half_width: training resets uniform in ``x_e +/- reset_half_width`` (default 0.5 * the
            spec's admissible half-box).
        terminate_half_width: optional; an episode ends once the state leaves ``x_e +/-`` this
            (:class:`roa_gym.train.TerminateOutside`). An early student drops the pole in its first
            second; without this the rest of its episodes is hanging- or spinning-pole frames, which
            fill the dataset with labels that teach nothing about balancing.
        max_samples: cap on the aggregated dataset (oldest samples dropped first).
        teacher_noise: DART noise on the teacher's executed actions (see :func:`collect`); 0 = none.
        final_epochs: extra BC passes over the final dataset after the last round (logged as one more row,
            ``round = iterations``, no new data).
        state_weight: weight of the auxiliary state-regression loss (:class:`StateHead`; 0 = plain BC). The
            log then also has ``state_r2_min`` / ``state_r2_mean``: how well the encoder reads each state
            component off each round's *new* frames, before fitting them (NaN in round 0).
        student: architecture override for :func:`make_student` (default :data:`SMALL_STUDENT`).
        init_student: optional warm start: a student bundle folder or its SB3 zip (same architecture) whose
            policy weights the student starts from, so a further run goes on where an earlier one stopped.
            With ``state_weight > 0`` the state head is then fitted by least squares on the first round's
            features before training, so the auxiliary loss does not start from a random readout.
        first_round: the DAgger schedule starts at this round: round k mixes with ``beta0 ** (k + first_round)``
            (0: round 0 is pure teacher). With a warm-started student, a later round's low beta puts the data
            where the student itself goes.
        seed, device, verbose: as usual.
        checkpoint: optional SB3 zip path, rewritten with the student after every round (and after the final
            passes), so a killed run leaves its latest student: ``init_student`` takes it, with ``first_round`` the
            next round's schedule.
        log_csv: per-round CSV (round, beta, samples, bc_loss, rollout mean return and steps, wall_s).
        calibrate: after the last passes, shift the student's action at x_e to the teacher's there
            (:func:`calibrate_at_equilibrium`); the shift is logged.

    Returns:
        ``(model, rounds)``: the SB3 SAC student and the per-round records.
    """
    if verbose:
        enable()
    import torch as th  # deferred: torch comes with SB3, the training extra

    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    tch = _Teacher(_teacher_policy(teacher), teacher_task)
    spec = student_task.spec
    envs = _student_envs(student_task, n_envs, terminate_half_width, seed)
    if reset_half_width is None:
        reset_half_width = 0.5 * (np.asarray(spec.high, float) - np.asarray(spec.low, float)) / 2
    sampler = near_equilibrium_sampler(spec, reset_half_width)
    model = make_student(envs[0], seed=seed, device=device, student=student)
    if init_student is not None:
        _warm_start(model, init_student, device)
    if int(first_round) < 0:
        raise ValueError(f"expected first_round >= 0, actual value: {first_round!r}")
    run = _Dagger(model, envs, tch, sampler, rng, spec, reset_half_width, warm=init_student is not None,
                  fit_kw={"batch_size": batch_size, "lr": lr, "pad": pad}, state_weight=float(state_weight),
                  max_samples=int(max_samples), verbose=verbose, log_csv=log_csv, checkpoint=checkpoint)
    for k in range(int(iterations)):
        beta = 1.0 if k + int(first_round) == 0 else float(beta0) ** (k + int(first_round))
        run.round(k, beta, episodes=int(episodes), episode_steps=int(episode_steps),
                  teacher_noise=float(teacher_noise), epochs=epochs)
    if int(final_epochs) > 0 and run.F is not None:
        run.final_passes(int(final_epochs), round_no=int(iterations))
    if calibrate:
        tch.start([-1])
        shift = calibrate_at_equilibrium(model, student_task, tch.act(np.asarray(spec.xe, float)[None], [-1])[0])
        if verbose:
            _log.info(f"distill: calibrated at x_e, the actor's last bias moved by {np.round(shift, 6).tolist()}")
        run.save()
    for e in envs:
        e.close()
    return model, run.rounds


def _student_envs(student_task, n_envs: int, terminate_half_width: Any, seed: int) -> list:
    """The pixel-env copies the rounds step in lockstep (ending outside ``terminate_half_width``), seeded."""
    envs = [student_task.make_env() for _ in range(int(n_envs))]
    if terminate_half_width is not None:
        envs = [TerminateOutside(e, student_task.spec, terminate_half_width) for e in envs]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    return envs


@dataclass
class _Dagger:
    """The state of one :func:`distill` run between its rounds: the student, the envs, the teacher, the reset
    sampler and the RNG; the aggregated dataset (frames ``F``, teacher actions ``Y``, states ``S``), the state head,
    the optimizer and the per-round records."""

    model: Any
    envs: list
    teacher: _Teacher
    sampler: Any
    rng: np.random.Generator
    spec: Any
    reset_half_width: Any
    warm: bool
    fit_kw: dict[str, Any]
    state_weight: float
    max_samples: int
    verbose: int
    log_csv: str | Path | None
    checkpoint: str | Path | None
    F: np.ndarray | None = None
    Y: np.ndarray | None = None
    S: np.ndarray | None = None
    head: StateHead | None = None
    opt: Any = None
    rounds: list[dict[str, float]] = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)

    def round(self, k: int, beta: float, *, episodes: int, episode_steps: int, teacher_noise: float,
              epochs: int) -> None:
        """One DAgger round: collect with teacher share ``beta``, aggregate, fit, log."""
        fr, lab, xs, st = collect(self.envs, self.model, self.teacher, beta=beta, episodes=episodes,
                                  episode_steps=episode_steps, sampler=self.sampler, rng=self.rng,
                                  teacher_noise=teacher_noise)
        r2 = self.state_r2(fr, xs)
        cap = self.max_samples
        self.F = fr if self.F is None else np.concatenate([self.F, fr])[-cap:]
        self.Y = lab if self.Y is None else np.concatenate([self.Y, lab])[-cap:]
        self.S = xs if self.S is None else np.concatenate([self.S, xs])[-cap:]
        loss = self.fit(epochs)
        rec = {"round": k, "beta": beta, "samples": int(len(self.F)), "bc_loss": loss,
               "rollout_mean_return": st["mean_return"], "rollout_mean_steps": st["mean_steps"],
               "wall_s": time.perf_counter() - self.t0}
        if r2 is not None:
            rec.update(state_r2_min=float(np.min(r2)), state_r2_mean=float(np.mean(r2)))
        self.rounds.append(rec)
        if self.verbose:
            extra = "" if r2 is None or np.isnan(r2).all() else f", state R^2 {np.array2string(r2, precision=2)}"
            _log.info(f"distill round {k}: beta {beta:.3f}, {len(self.F)} samples, bc loss {loss:.4g}, rollout "
                      f"return {st['mean_return']:.2f} over {st['mean_steps']:.0f} steps ({rec['wall_s']:.0f} s)"
                      f"{extra}")
        self.save()

    def state_r2(self, fr: np.ndarray, xs: np.ndarray) -> np.ndarray | None:
        """With the state loss: R^2 per state component of the head's readout of this round's new frames, before
        fitting them (the first round makes the head: NaN, or held out from its least-squares fit when warm)."""
        if not self.state_weight > 0:
            return None
        if self.head is not None:
            return state_readout(self.model, self.head, fr, xs)
        import torch as th  # deferred: torch comes with SB3, the training extra

        floor = 1e-3 * np.broadcast_to(np.asarray(self.reset_half_width, float), (self.spec.n,))
        self.head = StateHead(self.model.policy.actor.features_extractor.features_dim, self.spec.xe,
                              np.std(xs, axis=0) + floor)
        if not self.warm:
            return np.full(self.spec.n, np.nan)
        feats = _features(self.model, fr)  # a trained encoder: start from its least-squares readout
        half = len(fr) // 2  # R^2 held out: fit on the first half, score the second, then refit all
        self.head.fit_lstsq(feats[:half], xs[:half])
        r2 = self.head.explained(feats[half:], th.as_tensor(xs[half:], dtype=th.float32))
        self.head.fit_lstsq(feats, xs)
        return r2

    def fit(self, epochs: int) -> float:
        """BC passes over the aggregated dataset (the optimizer carries over); the last BC loss."""
        loss, self.opt = fit(self.model, self.F, self.Y, epochs=epochs, rng=self.rng, optimizer=self.opt,
                             states=self.S, state_head=self.head, state_weight=self.state_weight, **self.fit_kw)
        return loss

    def final_passes(self, epochs: int, round_no: int) -> None:
        """Extra BC passes over the final dataset, logged as one more row (no new data)."""
        loss = self.fit(epochs)
        self.rounds.append({**self.rounds[-1], "round": round_no, "bc_loss": loss,
                            "rollout_mean_return": float("nan"), "rollout_mean_steps": float("nan"),
                            "wall_s": time.perf_counter() - self.t0})
        if self.verbose:
            _log.info(f"distill: {epochs} final BC passes over {len(self.F)} samples, bc loss {loss:.4g}")
        self.save()

    def save(self) -> None:
        """The per-round CSV and the student checkpoint, rewritten."""
        if self.log_csv is not None:
            _write_csv(self.log_csv, self.rounds)
        _save_checkpoint(self.model, self.checkpoint)


def _save_checkpoint(model, path) -> None:
    """Write the student to ``path`` through a temporary file, so a kill mid-write leaves the previous one."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.zip")
    model.save(tmp)
    os.replace(tmp, path)


def _write_csv(path, rows) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def distill_from_recipe(r: dict[str, Any], task, *, out: Path, steps: int, seed: int, device: str, command: str,
                        log_dir: Path, verbose: int = 1) -> Path:
    """``roa_gym.train.train`` for ``algorithm = "distill"`` recipes.

    Recipe keys: ``[distill] teacher`` (a bundle / load_policy source, relative to
    :func:`roa_gym.train.project_root`), ``teacher_task``, and :func:`distill`'s keyword arguments;
    ``total_timesteps`` caps the frames collected (``iterations * episodes * episode_steps`` is scaled down to fit).
    """
    d = dict(r.get("distill", {}))
    teacher_src = d.pop("teacher")
    tp = Path(teacher_src)
    if not tp.is_absolute() and (project_root() / tp).exists():
        teacher_src = str(project_root() / tp)
    teacher_task = load_task(d.pop("teacher_task"))
    if "init_student" in d and not Path(d["init_student"]).is_absolute():
        d["init_student"] = str(project_root() / d["init_student"])
    if "student" in d and "strides" in d["student"]:
        d["student"]["strides"] = tuple(d["student"]["strides"])
    it, ep, es = int(d.get("iterations", 6)), int(d.get("episodes", 8)), int(d.get("episode_steps", 150))
    if it * ep * es > steps:  # a smaller budget (smoke tests): shrink episodes, then rounds
        es = max(10, min(es, steps // max(1, it * ep)))
        while it * ep * es > steps and ep > 1:
            ep -= 1
        while it * ep * es > steps and it > 1:
            it -= 1
        d.update(iterations=it, episodes=ep, episode_steps=es)
    log_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model, rounds = distill(teacher_src, teacher_task, task, seed=seed, device=device, verbose=verbose,
                            log_csv=log_dir / "distill.csv", checkpoint=log_dir / "checkpoints" / "student.zip", **d)
    wall = time.perf_counter() - t0
    frames = int(rounds[-1]["samples"])
    mean, std, n_ep = card_return(model, task, r)
    ret = (mean, std)
    if verbose:
        _log.info(f"roa_gym.train (distill): {frames} frames, {len(rounds)} rounds in {wall:.0f} s; "
                  f"return {ret[0]:.2f} +/- {ret[1]:.2f}")
    training = {"path": "distillation (DAgger, behaviour cloning of the teacher's actions)",
                "teacher": str(r["distill"]["teacher"]), "teacher_task": teacher_task.name,
                "dagger_rounds": int(d.get("iterations", 6)), "frames": frames, "final_bc_loss": rounds[-1]["bc_loss"],
                "critic": "untrained (never used to act)",
                **({"calibrated_at_xe": True} if d.get("calibrate") else {}),
                **({"init_student": str(r["distill"]["init_student"]),
                    "first_round": int(d.get("first_round", 0))} if "init_student" in d else {}),
                "student": {k: str(v) for k, v in (d.get("student") or SMALL_STUDENT).items()}}
    return save_bundle(model, out, task=task, algorithm="distill", command=command, steps=frames, eval_return=ret,
                       n_eval_episodes=n_ep, recipe_path=r["_path"], seed=seed, wall_s=wall, training=training)


__all__ = ["distill", "distill_from_recipe", "calibrate_at_equilibrium", "make_student", "collect", "fit",
           "state_readout", "StateHead",
           "SMALL_STUDENT"]
