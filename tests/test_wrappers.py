"""ResetToState, PixelObservation and FrameStack on real envs of each family."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import roa_gym.envs  # noqa: F401  (registers roa_gym/*)
from roa_gym.errors import SpecError, StateNotSettable
from roa_gym.specs import StateSpec
from roa_gym.wrappers import ActionRepeat, FrameStack, PixelObservation, ResetToState, near_equilibrium_sampler


def _make(env_id, **kw):
    if env_id.startswith("dm_control/"):
        import shimmy

        gym.register_envs(shimmy)
    return gym.make(env_id, **kw)


# (env id, adapter kind, a state near the equilibrium)
FAMILIES = [
    ("Pendulum-v1", "classic control (env.state)", [0.3, -0.5]),
    ("CartPole-v1", "classic control (env.state)", [0.1, -0.2, 0.03, 0.1]),
    ("InvertedPendulum-v5", "gymnasium MuJoCo", [0.1, 0.05, -0.2, 0.1]),
    ("InvertedDoublePendulum-v5", "gymnasium MuJoCo", [0.1, 0.05, -0.03, 0.2, -0.1, 0.1]),
    ("dm_control/cartpole-balance-v0", "dm_control (shimmy)", [0.1, 0.2, -0.3, 0.4]),
    ("dm_control/cartpole-two_poles-v0", "dm_control (shimmy)", [0.1, 0.1, -0.1, 0.2, 0.3, -0.1]),
    ("dm_control/pendulum-swingup-v0", "dm_control (shimmy)", [0.4, -0.2]),
    ("roa_gym/YinPendulum-v0", "roa_gym protocol", [0.3, -0.4]),
    ("roa_gym/Cubic-v0", "roa_gym protocol", [0.2, -0.3]),
]
IDS = [f[0] for f in FAMILIES]


def _flat(obs):
    if isinstance(obs, dict):
        return np.concatenate([np.ravel(v) for v in obs.values()])
    return np.asarray(obs, dtype=np.float64).ravel()


@pytest.mark.parametrize("env_id,kind,x0", FAMILIES, ids=IDS)
def test_round_trip(env_id, kind, x0):
    env = ResetToState(_make(env_id))
    assert env.adapter.kind == kind
    assert env.state_spec is not None and env.state_spec.n == len(x0)
    obs, info = env.reset(seed=1, options={"state": x0})
    np.testing.assert_array_equal(env.get_state(), x0)
    np.testing.assert_array_equal(info["state"], x0)
    assert env.observation_space.contains(obs)
    # The observation is the one *at x0*, not the inner env's random reset.
    obs2, _ = env.reset(seed=2, state=x0)
    np.testing.assert_array_equal(_flat(obs), _flat(obs2))
    env.close()


@pytest.mark.parametrize("env_id,kind,x0", FAMILIES, ids=IDS)
def test_determinism_and_gymnasium_checker(env_id, kind, x0):
    env = ResetToState(_make(env_id))
    env.action_space.seed(0)
    acts = [env.action_space.sample() for _ in range(15)]

    def run(x):
        out = [_flat(env.reset(options={"state": x})[0])]
        for a in acts:
            obs, _, term, trunc, _ = env.step(a)
            out.append(np.concatenate([_flat(obs), env.get_state()]))
            if term or trunc:
                break
        return out

    first = run(x0)
    run(0.5 * np.asarray(x0))  # a different rollout in between must not leak into the next
    second = run(x0)
    assert len(first) == len(second) and len(first) > 3
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


def test_classic_observation_at_state_and_unwrapped_angles():
    env = ResetToState(gym.make("Pendulum-v1"))
    obs, _ = env.reset(options={"state": [0.5, -1.0]})
    np.testing.assert_allclose(obs, [np.cos(0.5), np.sin(0.5), -1.0], rtol=1e-6)
    obs2, _ = env.reset(state=[0.5 + 4 * np.pi, -1.0])
    np.testing.assert_allclose(obs2, obs, atol=1e-6)
    np.testing.assert_allclose(env.get_state(), [0.5, -1.0], atol=1e-12)  # written wrapped into (-pi, pi]


def test_dm_control_observation_recomputed_from_new_state():
    env = ResetToState(_make("dm_control/cartpole-balance-v0"))
    obs, _ = env.reset(seed=0, options={"state": [0.3, 0.0, 0.0, 0.0]})
    # hinge 0 is upright in dm_control's cartpole: the pole's cos is 1
    np.testing.assert_allclose(obs["position"], [0.3, 1.0, 0.0], atol=1e-12)
    obs, _ = env.reset(options={"state": [-0.2, np.pi / 2, 0.5, -0.7]})
    np.testing.assert_allclose(obs["position"], [-0.2, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(obs["velocity"], [0.5, -0.7])
    env.close()


def test_mujoco_observation_recomputed_from_new_state():
    env = ResetToState(gym.make("InvertedDoublePendulum-v5"))
    x0 = np.array([0.2, 0.1, -0.05, 0.3, -0.2, 0.1])
    obs, _ = env.reset(seed=0, options={"state": x0})
    # obs = cart x, sin(q1), sin(q2), cos(q1), cos(q2), clipped qvel, qfrc_constraint[0]
    np.testing.assert_allclose(obs[:8], [0.2, np.sin(0.1), np.sin(-0.05), np.cos(0.1), np.cos(-0.05), 0.3, -0.2, 0.1])


def test_state_sampler_for_training_resets():
    spec = StateSpec(names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,),
                     low=(-np.pi, -8.0), high=(np.pi, 8.0))
    env = ResetToState(gym.make("Pendulum-v1"), spec=spec, state_sampler=near_equilibrium_sampler(spec, 0.05))
    env.reset(seed=3)
    s1 = env.get_state()
    assert np.all(np.abs(s1) <= 0.05)
    env.reset(seed=3)
    np.testing.assert_array_equal(env.get_state(), s1)
    env.reset(state=[1.0, 1.0])  # an explicit state wins over the sampler
    np.testing.assert_array_equal(env.get_state(), [1.0, 1.0])


# ---- bad input -------------------------------------------------------------------------------
def test_wrong_length_and_non_finite():
    env = ResetToState(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match=re.escape(
            "expected a state of length 4 (x, x_dot, theta, theta_dot), actual shape: (3,)")):
        env.reset(options={"state": [0.0, 0.0, 0.0]})
    msg = "expected a finite initial state, actual value: [0.0, nan, 0.0, 0.0]"
    with pytest.raises(ValueError, match=re.escape(msg)):
        env.reset(state=[0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=re.escape("expected the state once")):
        env.reset(state=[0.0] * 4, options={"state": [0.0] * 4})


def test_wrong_length_without_spec():
    env = ResetToState(gym.make("MountainCar-v0"))  # no built-in spec: the length comes from env.state
    with pytest.raises(ValueError, match=re.escape("expected a state of length 2, actual shape: (3,)")):
        env.reset(state=[0.0, 0.0, 0.0])
    env.reset(state=[-0.5, 0.01])
    np.testing.assert_array_equal(env.get_state(), [-0.5, 0.01])


def test_unsettable_envs():
    with pytest.raises(StateNotSettable, match=re.escape("cannot set the state of FrozenLakeEnv: expected methods "
                                                         "get_state_vector() and set_state_vector(x)")):
        ResetToState(gym.make("FrozenLake-v1"))

    class NoState(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(StateNotSettable, match=re.escape("cannot set the state of NoState")):
        ResetToState(NoState())


def test_spec_dimension_mismatch():
    spec = StateSpec(names=("a", "b", "c"), equilibrium=(0.0, 0.0, 0.0))
    with pytest.raises(SpecError, match=re.escape("expected a spec with 4 coordinates for InvertedPendulumEnv")):
        ResetToState(gym.make("InvertedPendulum-v5"), spec=spec)


def test_observation_changing_wrapper_inside_is_refused():
    inner = gym.wrappers.FrameStackObservation(gym.make("Pendulum-v1"), 2)
    with pytest.raises(StateNotSettable, match=re.escape("apply FrameStackObservation outside ResetToState")):
        ResetToState(inner)
    # ObservationWrappers are fine: their observation() is applied to the recomputed observation
    env = ResetToState(gym.wrappers.TransformObservation(gym.make("Pendulum-v1"), lambda o: 2 * o,
                                                         gym.make("Pendulum-v1").observation_space))
    obs, _ = env.reset(state=[0.0, 1.0])
    np.testing.assert_allclose(obs, [2.0, 0.0, 2.0])


def test_pixel_wrapper_arguments():
    with pytest.raises(ValueError, match=re.escape("expected an env made with render_mode='rgb_array', "
                                                   "actual value: None")):
        PixelObservation(ResetToState(gym.make("Pendulum-v1")))
    base = ResetToState(gym.make("roa_gym/YinPendulum-v0", render_mode="rgb_array"))
    with pytest.raises(ValueError, match=re.escape("expected channel_order in ('hwc', 'chw'), actual value: 'cwh'")):
        PixelObservation(base, channel_order="cwh")
    with pytest.raises(ValueError, match=re.escape("expected padding in ('reset', 'zero'), actual value: 'edge'")):
        FrameStack(base, 3, padding="edge")
    with pytest.raises(ValueError, match=re.escape("expected frame stack n >= 1, actual value: 0")):
        FrameStack(base, 0)


# ---- pixels ----------------------------------------------------------------------------------
def _pixel_env(env_id, padding="reset", channel_order="hwc", n=3):
    if env_id.startswith("dm_control/"):
        base = _make(env_id, render_mode="rgb_array", render_kwargs={"width": 84, "height": 84, "camera_id": 0})
    elif env_id.startswith("roa_gym/"):
        base = _make(env_id, render_mode="rgb_array")
    else:
        base = _make(env_id, render_mode="rgb_array", width=84, height=84)
    env = PixelObservation(ResetToState(base), channel_order=channel_order, shadowsize=256)
    return FrameStack(env, n, padding=padding)


PIXEL_CASES = [
    ("roa_gym/YinPendulum-v0", [0.3, 0.0], [1.2, 0.0]),
    ("InvertedPendulum-v5", [0.0, 0.1, 0.0, 0.0], [0.5, -0.15, 0.0, 0.0]),
    ("dm_control/cartpole-balance-v0", [0.0, 0.2, 0.0, 0.0], [0.6, -0.5, 0.0, 0.0]),
]


@pytest.mark.parametrize("env_id,xa,xb", PIXEL_CASES, ids=[c[0] for c in PIXEL_CASES])
def test_pixels_not_stale(env_id, xa, xb):
    env = _pixel_env(env_id)
    assert env.observation_space.shape == (84, 84, 9)
    oa, _ = env.reset(seed=0, options={"state": xa})
    ob, _ = env.reset(options={"state": xb})
    assert not np.array_equal(oa[..., 6:], ob[..., 6:])  # two states, two frames
    for _ in range(5):
        env.step(env.action_space.sample())
    oa2, _ = env.reset(state=xa)
    np.testing.assert_array_equal(oa2, oa)  # same state, same pixels, after a detour
    frames = env.frames()  # the whole stack shows xa
    assert len(frames) == 3 and all(np.array_equal(f, frames[-1]) for f in frames)
    np.testing.assert_array_equal(env.get_wrapper_attr("get_state")(), xa)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.slow
def test_dm_control_frames_from_the_kept_camera_are_physics_render_bit_for_bit():
    # PixelObservation keeps one dm_control Camera per env instead of physics.render's camera per frame, and
    # shrinks the offscreen buffer to the frame size: the reference is dm_control's own render, default buffer
    from roa_gym.wrappers import set_shadowsize

    envs = [_pixel_env("dm_control/cartpole-balance-v0", n=1) for _ in range(2)]
    g = envs[0].unwrapped._env.physics.model.vis.global_
    assert (g.offwidth, g.offheight) == (84, 84)
    ref = ResetToState(_make("dm_control/cartpole-balance-v0", render_mode="rgb_array",
                             render_kwargs={"width": 84, "height": 84, "camera_id": 0}))
    set_shadowsize(ref, 256)
    assert ref.unwrapped._env.physics.model.vis.global_.offwidth == 640
    rng = np.random.default_rng(0)
    seen = []
    for t in range(12):
        for i, env in enumerate(envs):  # interleaved: each env renders in its own GL context
            if t % 6 == 0:
                obs, _ = env.reset(seed=i, options={"state": rng.normal(size=4) * 0.3})
            else:
                obs, *_ = env.step(rng.uniform(-1, 1, size=1))
            assert env.unwrapped.render_mode == "rgb_array"
            np.testing.assert_array_equal(obs, env.unwrapped.render())  # dm_control's own, a fresh camera
            ref.reset(options={"state": env.get_wrapper_attr("get_state")()})
            np.testing.assert_array_equal(obs, ref.render())  # ... and in the suite's 640 x 480 buffer
            seen.append((obs, obs.copy()))
    kept = envs[0].env._dm_camera()
    assert kept is not None and kept is envs[0].env._dm_camera() and kept is not envs[1].env._dm_camera()
    assert len({o.tobytes() for o, _ in seen}) == len(seen)  # the frames move
    for obs, first in seen:  # no frame is a view of the camera's buffer, overwritten by the next render
        np.testing.assert_array_equal(obs, first)
    for env in envs + [ref]:
        env.close()


def test_zero_padding_and_chw():
    env = _pixel_env("roa_gym/YinPendulum-v0", padding="zero", channel_order="chw", n=4)
    assert env.observation_space.shape == (12, 84, 84)
    obs, _ = env.reset(state=[0.5, 0.0])
    assert not obs[:9].any() and obs[9:].any()  # zeros, then the frame at x0 (SB3 VecFrameStack)
    obs2, *_ = env.step(np.zeros(1))
    assert not obs2[:6].any() and obs2[6:9].any()
    np.testing.assert_array_equal(obs2[6:9], obs[9:])
    obs3, _ = env.reset(state=[0.5, 0.0])  # refilled on the next reset to a state
    np.testing.assert_array_equal(obs3, obs)


def test_frame_stack_of_state_vectors():
    env = FrameStack(ResetToState(gym.make("Pendulum-v1")), 2, padding="reset")
    obs, _ = env.reset(state=[0.0, 1.0])
    assert env.observation_space.shape == (6,)
    np.testing.assert_allclose(obs, [1.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    env2 = FrameStack(ResetToState(gym.make("Pendulum-v1")), 2, layout="stack")
    assert env2.observation_space.shape == (2, 3)


def test_observation_memory_reads_the_frame_stacks_in_the_wrapper_chain():
    from roa_gym.rollout import GymClosedLoop
    from roa_gym.wrappers.pixels import observation_memory

    def base():
        return ResetToState(gym.make("Pendulum-v1"))

    assert observation_memory(base()) is None
    assert observation_memory(FrameStack(base(), 1)) is None  # a stack of one remembers nothing
    assert observation_memory(FrameStack(base(), 3, padding="reset")) == "repeat"
    assert observation_memory(FrameStack(base(), 3, padding="zero")) == "history"
    assert observation_memory(gym.wrappers.FrameStackObservation(base(), 2)) == "repeat"
    assert observation_memory(gym.wrappers.FrameStackObservation(base(), 2, padding_type="zero")) == "history"
    # a zero-padded stack anywhere in the chain outweighs a repeated one
    assert observation_memory(FrameStack(FrameStack(base(), 2, padding="zero"), 2)) == "history"
    # a loop built from a factory reads its env's chain: its first copy's, or (a spec given, no copy made yet) an env
    # made to look and closed
    zero = lambda: FrameStack(base(), 2, padding="zero")  # noqa: E731
    from roa_gym.specs import get_spec

    for spec in (None, get_spec("Pendulum-v1")):
        loop = GymClosedLoop(zero, None, spec=spec, n_envs=2)
        try:
            assert loop.observation_memory == "history"
        finally:
            loop.close()


def test_shadowsize_is_part_of_the_pixels():
    a = _pixel_env("roa_gym/YinPendulum-v0", n=1)
    b = FrameStack(PixelObservation(ResetToState(gym.make("roa_gym/YinPendulum-v0", render_mode="rgb_array")),
                                    shadowsize=2048), 1)
    fa, _ = a.reset(state=[0.7, 0.0])
    fb, _ = b.reset(state=[0.7, 0.0])
    # Nearly the same picture, not the same pixels: the render setting belongs to the task.
    assert (fa != fb).any(axis=-1).mean() < 0.02


def test_shadowsize_0_renders_without_shadows():
    """``[render] shadowsize = 0`` (cartpole-balance-pixels) leaves out the shadow map: the same bits as the model's
    lights with ``castshadow`` off, not those of a 256 map."""
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import find_mujoco_model

    frames = {}
    for label, shadowsize, cast in (("size 0", 0, True), ("castshadow off", 256, False), ("256", 256, True)):
        task = load_task("cartpole-balance-pixels", render={"shadowsize": shadowsize})
        env = task.make_env()
        model = find_mujoco_model(env)
        assert model.nlight >= 1
        model.light_castshadow[:] = cast
        frames[label] = np.asarray(env.reset(options={"state": task.spec.xe + 0.2})[0])
        env.close()
    assert np.array_equal(frames["size 0"], frames["castshadow off"])
    assert (frames["size 0"] != frames["256"]).any()


def test_reflection_off_is_the_scene_flag_and_skybox_off_leaves_black():
    """``[render] reflection = false`` zeroes the materials' reflectance: the same bits as the scene's reflection flag
    off, and not those of the reflective floor where a hanging pole is mirrored in it. ``skybox = false`` leaves the
    background the clear colour (black) where the skybox was."""
    import mujoco

    from roa_gym.tasks import load_task
    from roa_gym.wrappers import pixel_wrapper

    x = np.array([0.0, np.pi, 0.0, 0.0])  # the pole hangs down, over the floor
    frames = {}
    for label, render in (("model", {"skybox": None, "reflection": None}),
                          ("off", {"skybox": None, "reflection": False}),
                          ("no sky", {"skybox": False, "reflection": None})):
        task = load_task("cartpole-balance-pixels", render=render)
        env = task.make_env()
        frames[label] = np.asarray(env.reset(options={"state": x})[0])[..., :3]
        if label == "model":  # the flag off, on the model's own frames
            pix = pixel_wrapper(env)
            pix._dm_camera()._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            frames["flag off"] = pix.render_frame()
        env.close()
    assert np.array_equal(frames["off"], frames["flag off"])
    assert (frames["off"] != frames["model"]).any()
    assert frames["model"][0, 0].max() > 0 and frames["no sky"][0, 0].tolist() == [0, 0, 0]


def test_skybox_off_needs_a_dm_control_pixel_task():
    """skybox = false is a scene flag of the kept dm_control camera: anywhere else a one-line error names the fix."""
    import gymnasium as gym

    from roa_gym.tasks import TaskError, load_task
    from roa_gym.wrappers import PixelObservation

    with pytest.raises(TaskError, match="skybox only in a dm_control pixel task.*drop skybox"):
        load_task("cartpole-balance-state", render={"skybox": False})
    with pytest.raises(TaskError, match="skybox to be omitted, true or false"):
        load_task("cartpole-balance-pixels", render={"skybox": 0})
    env = gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=84, height=84)
    with pytest.raises(ValueError, match="leave skybox unset"):
        PixelObservation(env, skybox=False)
    env.close()


def test_supersample_renders_larger_and_area_averages_to_the_frame():
    """``[render] supersample = k``: the env renders k times the frame's width and height, and the observation is that
    render area-averaged to the frame (cv2 INTER_AREA), the same bits as averaging it by hand; it is a finer picture
    than the frame rendered at its own size. Elsewhere than a dm_control or MuJoCo pixel task, and for a value out of
    range, a one-line error names the fix."""
    import cv2

    from roa_gym.tasks import TaskError, load_task
    from roa_gym.wrappers import pixel_wrapper

    x = np.array([0.05, 0.02, -0.03, 0.0, 0.0, 0.0])
    task = load_task("cartpole-double-pixels", render={"supersample": 2})
    env = task.make_env()
    obs = np.asarray(env.reset(options={"state": x})[0])
    pix = pixel_wrapper(env)
    big = pix._render()
    assert big.shape[:2] == (168, 168) and obs.shape == (84, 84, 9)
    assert np.array_equal(obs[..., -3:], cv2.resize(big[:, :, :3], (84, 84), interpolation=cv2.INTER_AREA))
    env.close()
    env = load_task("cartpole-double-pixels", render={"supersample": None}).make_env()
    plain = np.asarray(env.reset(options={"state": x})[0])
    env.close()
    assert plain.shape == obs.shape and (plain != obs).any()
    env = load_task("invertedpendulum-v5", obs="pixels", render={"supersample": 2}).make_env()  # gymnasium MuJoCo
    assert env.reset(options={"state": np.zeros(4)})[0].shape == (84, 84, 3)
    assert (env.unwrapped.width, env.unwrapped.height) == (168, 168)
    env.close()
    with pytest.raises(TaskError, match="supersample only in a dm_control or gymnasium MuJoCo pixel task.*drop"):
        load_task("cartpole-balance-state", render={"supersample": 2})
    with pytest.raises(TaskError, match="supersample only in a dm_control or gymnasium MuJoCo pixel task"):
        load_task("pendulum-yin-pixels", render={"supersample": 2})
    for bad in (0, 9, 2.0, True):
        with pytest.raises(TaskError, match=r"supersample to be omitted or an integer in \[1, 8\]"):
            load_task("cartpole-double-pixels", render={"supersample": bad})


@pytest.mark.parametrize("name", ["pendulum-yin-pixels", "cartpole-balance-pixels"])
def test_offsamples_reaches_the_model_and_changes_only_the_edges(name):
    """``[render] offsamples = 0`` (no multisampling: about a third of a frame's cost on a software rasteriser) is
    set on the env's model before its first render, through both ways a task renders (roa_gym's own env, dm_control
    behind PixelObservation); the frames are nearly the same picture, not the same pixels."""
    from roa_gym.tasks import load_task
    from roa_gym.wrappers import find_mujoco_model

    frames = {}
    for off in (None, 0):
        task = load_task(name, render={"offsamples": off})
        env = task.make_env()
        x = task.spec.xe + 0.2
        obs, _ = env.reset(options={"state": x})
        assert int(find_mujoco_model(env).vis.quality.offsamples) == (4 if off is None else 0)
        frames[off] = np.asarray(obs)
        env.close()
    differ = (frames[None] != frames[0]).any(axis=-1).mean()
    assert 0 < differ < 0.1


def test_action_repeat_sums_rewards_and_stops_at_the_episode_end():
    env = ActionRepeat(gym.make("Pendulum-v1", max_episode_steps=5), 3)
    plain = gym.make("Pendulum-v1", max_episode_steps=5)
    env.reset(seed=3)
    plain.reset(seed=3)
    a = np.array([1.5], np.float32)
    _, r, term, trunc, info = env.step(a)
    rs = [plain.step(a)[1] for _ in range(3)]
    assert info["env_steps"] == 3 and r == pytest.approx(sum(rs)) and not (term or trunc)
    _, r, term, trunc, info = env.step(a)  # env steps 4 and 5: the time limit ends the agent step early
    rs = [plain.step(a)[1] for _ in range(2)]
    assert trunc and info["env_steps"] == 2 and r == pytest.approx(sum(rs))
    np.testing.assert_array_equal(env.unwrapped.state, plain.unwrapped.state)
    for k in (0, 1.5, True):
        msg = f"expected action_repeat k to be an integer >= 1, actual value: {k!r}"
        with pytest.raises(ValueError, match=re.escape(msg)):
            ActionRepeat(gym.make("Pendulum-v1"), k)
