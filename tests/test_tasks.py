"""Task files: loading, overrides, the wrapped envs they build, and their torch loops."""

import re

import numpy as np
import pytest
import torch

from roa_gym import tasks
from roa_gym.errors import SpecError, TaskError
from roa_gym.tasks import list_tasks, load_task, parse_task_name, register_task

TASKS = ["cartpole-balance-pixels", "cartpole-balance-state", "cartpole-double-pixels", "cartpole-double-pixels-fine",
         "cartpole-double-positions-r4", "cartpole-double-state", "cartpole-double-state-r4", "cartpole-v1", "cubic",
         "inverteddoublependulum-v5", "invertedpendulum-v5", "pendulum-v1", "pendulum-yin-pixels", "pendulum-yin-state"]


def test_list_tasks():
    assert list_tasks() == TASKS


@pytest.mark.parametrize("name", TASKS)
def test_every_task_loads(name):
    task = load_task(name)
    assert task.name == name and task.path.endswith(f"envs/{name}.toml")
    assert task.spec is not None and task.obs in ("state", "pixels")
    assert task.attack["p"] == 2
    if task.obs == "pixels":
        assert task.frame_stack == 3 and task.frame_pad == "reset"
        assert task.render["width"] == task.render["height"] == 84
        # the one-pole cartpole renders plain frames: no shadows, skybox or reflection (rendering is its estimate's
        # cost); the others a 256 shadow map and the model's skybox and reflections
        plain = name == "cartpole-balance-pixels"
        assert task.render["shadowsize"] == (0 if plain else 256)
        assert (task.render["skybox"], task.render["reflection"]) == ((False, False) if plain else (None, None))
        assert task.render["offsamples"] is None
        # rendered at the frame's own size, but for the two-pole task's finer twin (3x, area-averaged)
        assert task.render["supersample"] == (3 if name == "cartpole-double-pixels-fine" else None)


STATE_SHAPES = {"cartpole-balance-state": (5,), "cartpole-double-state": (8,), "cartpole-v1": (4,), "cubic": (2,),
                "inverteddoublependulum-v5": (9,), "invertedpendulum-v5": (4,), "pendulum-v1": (3,),
                "pendulum-yin-state": (2,), "cartpole-double-positions-r4": (15,)}


@pytest.mark.parametrize("name", sorted(STATE_SHAPES))
def test_state_task_envs(name):
    task = load_task(name)
    env = task.make_env()
    assert env.observation_space.shape == STATE_SHAPES[name]
    x0 = task.spec.xe + 0.01
    obs, _ = env.reset(seed=0, state=x0)  # reset(state=...) works on the outermost wrapper
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(env.get_wrapper_attr("get_state")(), x0)
    env.close()


def test_position_keys_show_the_last_steps_positions_and_no_rates():
    """[observation] keys = ["position"] with frame_stack 3: the agent sees the positions the full-state task shows,
    at its last three agent steps (the reset's repeated), and nothing of the rates."""
    pos, full = load_task("cartpole-double-positions-r4").make_env(), load_task("cartpole-double-state-r4").make_env()
    x0 = np.array([0.05, 0.03, -0.02, 0.3, -0.4, 0.5])
    seen = [full.reset(state=x0)[0][:5]] * 3
    obs, _ = pos.reset(state=x0)
    for a in (0.3, -0.5, 0.8, 0.0):
        np.testing.assert_array_equal(obs, np.concatenate(seen[-3:]))
        obs = pos.step(np.array([a]))[0]
        seen.append(full.step(np.array([a]))[0][:5])
    assert not np.array_equal(seen[-1], seen[-2])  # the poles moved: the stack's entries differ
    with pytest.raises(TaskError, match=re.escape("expected [observation] keys among ['position', 'velocity']")):
        load_task("cartpole-double-positions-r4", keys=["rates"]).make_env()
    with pytest.raises(TaskError, match=re.escape("expected a Dict observation for [observation] keys")):
        load_task("pendulum-v1", keys=["position"]).make_env()
    pos.close()
    full.close()


def test_pixel_task_env():
    task = load_task("pendulum-yin-pixels")
    env = task.make_env()
    assert env.observation_space.shape == (84, 84, 9)
    obs, _ = env.reset(state=[0.4, 0.0])
    np.testing.assert_array_equal(obs[..., :3], obs[..., 6:])
    np.testing.assert_array_equal(env.get_wrapper_attr("get_state")(), [0.4, 0.0])
    chw = load_task("pendulum-yin-pixels", render={"channel_order": "chw"}, frame_stack=2).make_env()
    assert chw.observation_space.shape == (6, 84, 84)
    env.close()
    chw.close()


def test_double_cartpole_resets_near_upright():
    task = load_task("cartpole-double-state")
    env = task.make_env()
    hw = np.asarray(task.reset["half_width"])
    for seed in range(3):
        env.reset(seed=seed)
        assert np.all(np.abs(env.get_wrapper_attr("get_state")()) <= hw)
    env.close()


def test_cubic_parameter_n():
    assert parse_task_name("cubic:n=10,m_seed=3") == ("cubic", {"n": 10, "m_seed": 3})
    t = load_task("cubic:n=10")
    assert t.params == {"n": 10, "m_seed": 0} and t.env_kwargs["n"] == 10 and t.spec.n == 10
    t = load_task("cubic", n=4, m_seed=2)
    env = t.make_env()
    assert env.observation_space.shape == (4,)
    loop = t.torch_loop()
    x0 = np.full((1, 4), 0.2)
    env.reset(state=x0[0])
    for _ in range(30):
        env.step(np.zeros(0))
    out = loop.simulate(x0, 30, delta=1e-2)
    np.testing.assert_allclose(env.get_wrapper_attr("get_state")(), out.final[0], atol=1e-12)


def test_torch_loops():
    assert load_task("pendulum-yin-state").torch_loop() is not None
    assert load_task("pendulum-yin-pixels").torch_loop() is None
    assert load_task("pendulum-v1").torch_loop() is None  # no shipped policy
    lin = torch.nn.Linear(3, 1).double()
    loop = load_task("pendulum-v1").torch_loop(lin)
    assert loop is not None and loop.spec.n == 2
    assert load_task("cartpole-v1").torch_loop(lambda x: -10.0 * x[:, 2:3]) is not None
    assert load_task("invertedpendulum-v5").torch_loop(lin) is None


def test_spec_and_attack_overrides():
    t = load_task("pendulum-v1", spec={"horizon": 50, "delta": 0.5}, attack={"restarts": 1})
    assert t.spec.horizon == 50 and t.spec.delta == 0.5 and t.attack["restarts"] == 1
    assert t.attack["steps"] == 20  # the rest of the table stays
    with pytest.raises(SpecError, match=re.escape("unknown spec keys ['horizn']")):
        load_task("pendulum-v1", spec={"horizn": 5})


def test_unknown_task_and_override():
    with pytest.raises(TaskError, match=re.escape("unknown task 'nope'; known tasks: cartpole-balance-pixels, "
                                                  "cartpole-balance-state")):
        load_task("nope")
    with pytest.raises(TaskError, match=re.escape("unknown task override 'm' for cubic; valid keys: "
                                                  "['action_repeat', 'attack'")):
        load_task("cubic", m=3)
    with pytest.raises(TaskError, match=re.escape("expected an existing task file, actual value: 'no/such.toml'")):
        load_task("no/such.toml")
    with pytest.raises(TaskError, match=re.escape("expected task overrides as name:key=value")):
        load_task("cubic:n")


def test_task_file_from_path_and_search_path(tmp_path, monkeypatch):
    f = tmp_path / "my-pendulum.toml"
    f.write_text('[env]\nid = "Pendulum-v1"\n[observation]\nmode = "state"\n[spec]\nhorizon = 30\n')
    t = load_task(str(f))
    assert t.name == "my-pendulum" and t.spec.horizon == 30 and t.env_id == "Pendulum-v1"
    monkeypatch.setenv("ROA_GYM_TASK_PATH", str(tmp_path))
    assert "my-pendulum" in list_tasks()
    assert load_task("my-pendulum").path == str(f)


@pytest.fixture
def registry(monkeypatch):
    """An empty task registry for one test (entry points not loaded)."""
    monkeypatch.setattr(tasks, "_REGISTRY", {})
    monkeypatch.setattr(tasks, "_plugins_loaded", True)
    return tasks._REGISTRY


def test_register_task(tmp_path, registry):
    f = tmp_path / "short-pendulum.toml"
    f.write_text('[env]\nid = "Pendulum-v1"\n[spec]\nhorizon = 30\n')
    register_task("My-Pendulum", f)
    assert "my-pendulum" in list_tasks() and set(TASKS) < set(list_tasks())
    t = load_task("my-pendulum", spec={"delta": 0.5})
    assert t.path == str(f.resolve()) and t.name == "short-pendulum"  # the file's name, as for folder tasks
    assert t.spec.horizon == 30 and t.spec.delta == 0.5
    register_task("my-pendulum", f)  # the same file again (a module imported twice): fine
    other = tmp_path / "other.toml"
    other.write_text('[env]\nid = "Pendulum-v1"\n')
    with pytest.raises(TaskError, match=re.escape("a task named 'my-pendulum' is already known")):
        register_task("my-pendulum", other)
    with pytest.raises(TaskError, match=re.escape("a task named 'pendulum-v1' is already known")):
        register_task("pendulum-v1", other)  # a shipped task is taken too
    register_task("pendulum-v1", other, overwrite=True)
    assert load_task("pendulum-v1").path == str(other.resolve())
    for bad in ("cubic:n=2", "a/b", "x.toml", " "):
        with pytest.raises(TaskError, match="expected a task name without"):
            register_task(bad, f)
    with pytest.raises(TaskError, match="expected an existing task file"):
        register_task("nope", tmp_path / "missing.toml")


class _EntryPoint:
    def __init__(self, name, fn):
        self.name, self.value, self._fn = name, f"plugin:{name}", fn

    def load(self):
        return self._fn


def test_entry_point_plugins_register_tasks(tmp_path, registry, monkeypatch):
    import importlib.metadata

    f = tmp_path / "plugged.toml"
    f.write_text('[env]\nid = "Pendulum-v1"\n')

    def broken():
        raise RuntimeError("boom")

    eps = [_EntryPoint("good", lambda: register_task("plugged", f)), _EntryPoint("bad", broken)]
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group: eps if group == tasks.ENTRY_POINT_GROUP else [])
    monkeypatch.setattr(tasks, "_plugins_loaded", False)
    with pytest.warns(UserWarning, match=re.escape("task plugin 'bad' (plugin:bad) failed: RuntimeError: boom")):
        assert "plugged" in list_tasks()
    assert load_task("plugged").path == str(f.resolve())


def test_envs_command_lists_registered_and_path_tasks(tmp_path, registry, monkeypatch, capsys):
    from roa_gym.cli import main

    (tmp_path / "from-path.toml").write_text('[env]\nid = "Pendulum-v1"\n[spec]\nhorizon = 7\n')
    monkeypatch.setenv("ROA_GYM_TASK_PATH", str(tmp_path))
    reg = tmp_path / "reg" / "registered.toml"
    reg.parent.mkdir()
    reg.write_text('[env]\nid = "CartPole-v1"\n')
    register_task("registered", reg)
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    assert "| from-path | Pendulum-v1 | state | 2 | 7 |" in out
    assert "| registered | CartPole-v1 | state | 4 | 200 |" in out
    assert "| pendulum-yin-state | roa_gym/YinPendulum-v0 | state | 2 | 500 |" in out


BAD_TASK_FILES = [
    ('[env]\nid = "Pendulum-v1"\n[observation]\nmode = "rgb"\n',
     "expected observation mode in ('state', 'pixels'), actual value: 'rgb'"),
    ('[observation]\nmode = "state"\n', 'expected [env] id = "<gymnasium id>"'),
    ('[env]\nid = "Acrobot-v1"\n', "no built-in state spec for 'Acrobot-v1'; give a full [spec]"),
    ('[env]\nid = "Pendulum-v1"\n[envv]\nx = 1\n', "unknown key 'envv' in the top level (tables) of"),
    ('[env]\nid = "Pendulum-v1"\naction_repeat = 0\n',
     "expected [env] action_repeat to be an integer >= 1, actual value: 0"),
    ('[env]\nid = "Pendulum-v1"\naction_repat = 2\n', "unknown key 'action_repat' in [env] of"),
    # every table is strict: the file, the table and the nearest known key
    ('[env]\nid = "Pendulum-v1"\n[attack]\nrestart = 8\n', "unknown key 'restart' in [attack] of"),
    ('[env]\nid = "Pendulum-v1"\n[attack]\nrestart = 8\n', "did you mean 'restarts'?"),
    ('[env]\nid = "Pendulum-v1"\n[attack]\nstepz = 8\nhorizn = 9\n',
     "unknown keys ['horizn', 'stepz'] in [attack] of"),
    ('[env]\nid = "Pendulum-v1"\n[attack]\nstepz = 8\nhorizn = 9\n', "did you mean 'horizon' for 'horizn'?"),
    ('[env]\nid = "Pendulum-v1"\n[observation]\nframestack = 3\n', "did you mean 'frame_stack'?"),
    ('[task]\nnmae = "x"\n[env]\nid = "Pendulum-v1"\n', "unknown key 'nmae' in [task]"),
    ('[env]\nid = "Pendulum-v1"\n[reset]\nhalf_widht = [0.1, 0.1]\n', "did you mean 'half_width'?"),
    ('[env]\nid = "Pendulum-v1"\n[spec]\nhorizn = 9\n', "unknown key 'horizn' in [spec] of"),
    ('[env]\nid = "Pendulum-v1"\n[render]\nwidht = 9\n', "did you mean 'width'?"),
    # render sizes are checked when the task loads
    ('[env]\nid = "Pendulum-v1"\n[observation]\nkeys = "position"\n',
     "expected [observation] keys to be a list of observation names"),
    ('[env]\nid = "Pendulum-v1"\n[observation]\nmode = "pixels"\nkeys = ["position"]\n',
     "expected [observation] keys only with mode = \"state\""),
    ('[env]\nid = "Pendulum-v1"\n[render]\nwidth = 0\n',
     "expected [render] width to be an integer in [1, 8192] (pixels), actual value: 0"),
    ('[env]\nid = "Pendulum-v1"\n[render]\nheight = -84\n',
     "expected [render] height to be an integer in [1, 8192] (pixels), actual value: -84"),
    ('[env]\nid = "Pendulum-v1"\n[render]\nwidth = 84.5\n', "expected [render] width to be an integer"),
    ('[env]\nid = "Pendulum-v1"\n[render]\nshadowsize = -1\n', "expected [render] shadowsize to be omitted"),
    ('[env]\nid = "Pendulum-v1"\n[render]\noffsamples = 2.5\n', "expected [render] offsamples to be omitted"),
]


@pytest.mark.parametrize(("text", "message"), BAD_TASK_FILES, ids=range(len(BAD_TASK_FILES)))
def test_bad_task_files(tmp_path, text, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(TaskError, match=re.escape(message)) as info:
        load_task(str(bad))
    assert str(bad) in str(info.value) and "\n" not in str(info.value)


def test_binary_task_file_names_the_file(tmp_path):
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(TaskError, match=re.escape(f"expected a readable UTF-8 TOML task file, actual value: {bad}")):
        load_task(str(bad))


def test_render_override_is_checked_too():
    with pytest.raises(TaskError, match="expected \\[render\\] width to be an integer in \\[1, 8192\\]"):
        load_task("pendulum-yin-pixels", render={"width": 0})
    with pytest.raises(TaskError, match="did you mean 'restarts'"):
        load_task("pendulum-v1", attack={"restart": 2})


def test_action_repeat_holds_the_action_and_scales_the_horizon():
    t = load_task("cartpole-balance-pixels")
    assert t.action_repeat == 4 and t.spec.horizon == 125  # ceil(500 / 4): the built-in 5 s, in agent steps
    assert "action repeat 4" in t.summary()
    held = load_task("cartpole-balance-state", action_repeat=3)
    assert held.spec.horizon == 167 and held.torch_loop(None) is None
    assert load_task("cartpole-balance-state", action_repeat=3, spec={"horizon": 40}).spec.horizon == 40
    # one agent step of the held-action env == three env steps of the plain env, from the same state
    plain = load_task("cartpole-balance-state").make_env()
    env = held.make_env()
    x0 = np.array([0.1, 0.05, -0.2, 0.3])
    env.reset(options={"state": x0})
    plain.reset(options={"state": x0})
    a = np.array([0.4])
    obs, r, *_ , info = env.step(a)
    total = 0.0
    for _ in range(3):
        obs1, r1, *_ = plain.step(a)
        total += r1
    assert info["env_steps"] == 3 and r == pytest.approx(total)
    np.testing.assert_array_equal(obs, obs1)
    np.testing.assert_array_equal(env.get_wrapper_attr("get_state")(), plain.get_wrapper_attr("get_state")())
