"""Counterexample videos (roa_gym.video, `roa-gym plot counterexample`): real envs, real agents, tiny budgets."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
from PIL import Image

from roa_gym import video
from roa_gym.cli import main
from roa_gym.policies import load_policy
from roa_gym.search import estimate_roa
from roa_gym.specs import norm
from roa_gym.tasks import load_task

os.environ.setdefault("MUJOCO_GL", "egl")

YIN = "agents/yin-nn-controller"
TINY = ["--horizon", "60", "--restarts", "1", "--steps", "2", "--rtol", "0.2", "--n-check", "0"]
SHORT = ["--horizon", "30", *TINY[2:]]


@pytest.fixture(scope="module")
def yin_estimate():
    task = load_task("pendulum-yin-state")
    env = task.make_env()
    pol = load_policy(YIN, env=env)
    env.close()
    est = estimate_roa(task.torch_loop(pol), p=2, horizon=60, restarts=1, steps=2, rtol=0.2, n_check=0)
    assert est.counterexample is not None and est.r_lo > 0
    return task, pol, est


def test_inside_start_lies_on_the_counterexample_ray_at_the_fraction_of_r_lo(yin_estimate):
    task, _, est = yin_estimate
    spec = task.spec
    C = np.asarray(est.C)
    x_in = video.inside_start(spec, est, 0.9)
    d_in, d_cex = spec.diff(x_in[None])[0], spec.diff(np.asarray(est.counterexample)[None])[0]
    assert norm(C @ d_in, 2) == pytest.approx(0.9 * est.r_lo, rel=1e-12)
    assert abs(np.dot(d_in, d_cex)) == pytest.approx(np.linalg.norm(d_in) * np.linalg.norm(d_cex), rel=1e-12)
    np.testing.assert_array_equal(video.inside_start(spec, est, 0.0), spec.xe)
    with pytest.raises(ValueError, match="expected 0 <= fraction < 1"):
        video.inside_start(spec, est, 1.0)


def test_frame_indices_cap_the_default_frame_count():
    assert video.frame_indices(60, 3) == list(range(0, 61, 3))
    idx = video.frame_indices(500)
    assert len(idx) <= video.MAX_FRAMES and idx[:2] == [0, 4] and idx[-1] == 500
    assert video.frame_indices(125) == list(range(126))


@pytest.mark.slow
def test_state_task_frames_are_the_task_camera_at_each_state(yin_estimate):
    """The first frame of each panel is what the task's camera shows at that start, rendered independently."""
    task, pol, est = yin_estimate
    est = dataclasses.replace(est, config=est.config.merged(horizon=10))  # the settings live in the config
    ro = video.counterexample_rollouts(task, pol, est, render_size=96)
    assert ro.source == "render" and [len(f) for f in ro.frames] == [11, 11] and ro.frames[0][0].shape == (96, 96, 3)
    env = dataclasses.replace(task, render={**task.render, "width": 96, "height": 96}).make_env(render_mode="rgb_array")
    for i in range(2):
        env.reset(options={"state": ro.x0[i]})
        np.testing.assert_array_equal(ro.frames[i][0], env.render())
    env.close()
    np.testing.assert_allclose(ro.states[:, 0], ro.x0)
    assert not np.array_equal(ro.frames[0][0], ro.frames[1][0])  # two different starts, two different pictures


@pytest.mark.slow
def test_pixel_task_frames_are_the_newest_frame_the_agent_saw(yin_estimate):
    """Pixel task: a panel's frame at step t is the last RGB frame of the stacked observation at step t."""
    _, _, est = yin_estimate
    task = load_task("pendulum-yin-pixels")
    env = task.make_env()
    pol = load_policy("agents/distill-pendulum-yin-pixels", env=env)
    est = dataclasses.replace(est, config=est.config.merged(horizon=3))
    ro = video.counterexample_rollouts(task, pol, est)
    assert ro.source == "observation" and [len(f) for f in ro.frames] == [4, 4] and ro.frames[0][0].shape == (84, 84, 3)
    obs, _ = env.reset(options={"state": ro.x0[0]})
    for _ in range(3):
        obs, *_ = env.step(np.asarray(pol.act(obs[None]))[0])
    assert obs.shape == (84, 84, 9) and not np.array_equal(obs[..., -3:], obs[..., :3])  # the stack moved on
    np.testing.assert_array_equal(ro.frames[0][3], obs[..., -3:])
    env.close()


@pytest.mark.slow
def test_plot_counterexample_video_writes_a_gif_with_one_frame_per_shown_step(tmp_path, capsys):
    """At T = 30 (every step of both rollouts is rendered, so the horizon is what it costs): x0* still fails
    (L_T 0.101) and 0.9 r_lo converges (0.0523), measured."""
    gif = tmp_path / "cex.gif"
    rc = main(["-q", "plot", "counterexample", "--task", "pendulum-yin-state", "--agent", YIN, *SHORT, "--video",
               "--frame-every", "3", "--size", "84", "--out", str(gif)])
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == str(gif) and out[-2].startswith("11 frames at 25 fps")
    cex_line = next(line for line in out if line.startswith("x0*"))
    inside_line = next(line for line in out if line.startswith("0.9 r_lo"))
    assert "FAILS" in cex_line and "converges" in inside_line  # on the real env, beside the estimate's torch model
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == len(range(0, 31, 3)) == 11
        assert im.info["duration"] == 40 and im.info["loop"] == 0
        assert im.width >= 2 * 84 and im.height > 84 and im.width % 2 == 0 == im.height % 2
    assert gif.stat().st_size < 2_000_000


@pytest.mark.slow
def test_plot_counterexample_from_a_scorecard_writes_a_sheet_of_frames(tmp_path, capsys):
    card = tmp_path / "card.json"
    assert main(["-q", "evaluate", "--agent", YIN, "--task", "pendulum-yin-state", "--norm", "2", "--episodes", "0",
                 *SHORT, "--out", str(card)]) == 0
    sheet = tmp_path / "sheet.png"
    capsys.readouterr()
    assert main(["-q", "plot", "counterexample", "--scorecard", str(card), "--frame-every", "3", "--size", "84",
                 "--out", str(sheet)]) == 0
    assert capsys.readouterr().out.splitlines()[-2].startswith("11 frames, ")
    with Image.open(sheet) as im:
        frame_w = im.width // 4
        assert im.width == 4 * frame_w and im.height % 2 == 0 and frame_w >= 2 * 84  # 8 of 11 frames, 4 a row


@pytest.mark.parametrize(("args", "msg"), [
    (["--estimate", "3"], "expected --estimate in 0..0 (the scorecard has 1 estimates), actual value: 3"),
    (["--video", "--out", "x.png"], "expected --out ending in .gif or .mp4 (--video), actual value: 'x.png'"),
    (["--out", "x.gif"], "expected --out ending in .png (a PNG of frames; pass --video for a GIF or MP4)"),
    (["--inside", "1.5"], "expected 0 <= --inside < 1 (a fraction of r_lo), actual value: 1.5"),
])
def test_plot_counterexample_bad_input_gives_one_line_errors(args, msg, capsys):
    card = "evaluations/scorecards/videos/distill-cartpole-balance-pixels__cartpole-balance-pixels.json"
    assert main(["-q", "plot", "counterexample", "--scorecard", card, *args]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_plot_counterexample_needs_a_scorecard_or_a_task(capsys):
    assert main(["-q", "plot", "counterexample"]) == 2
    assert "expected --scorecard FILE.json, or --task TASK with --agent PATH" in capsys.readouterr().err


def test_write_video_mp4_round_trips_its_frames(tmp_path):
    import imageio.v2 as iio2

    rng = np.random.default_rng(0)
    frames = [np.full((48, 64, 3), 40 * k, np.uint8) + rng.integers(0, 5, (48, 64, 3), dtype=np.uint8)
              for k in range(6)]
    path = video.write_video(tmp_path / "v.mp4", frames, fps=10)
    with iio2.get_reader(path, format="FFMPEG") as r:
        back = [f for f in r]
        assert r.get_meta_data()["fps"] == 10
    assert len(back) == 6 and back[0].shape == (48, 64, 3)
    assert [int(f.mean() // 40) for f in back] == list(range(6))  # frame k is the k-th grey level, in order
    with pytest.raises(ValueError, match=r"expected a video path ending in \.gif or \.mp4, actual value: '.*v\.avi'"):
        video.write_video(tmp_path / "v.avi", frames)
