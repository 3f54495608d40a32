"""Episode videos (torchrl_aui.viz.video): replan marks, GIF/mp4 files, the trainer's video hook, Experiment I videos.

Most tests render a "painted" tiny task (the test Point1D with a ``render()``
drawing its state), so they need no OpenGL; the ``render`` tests draw real
MuJoCo frames and skip where EGL rendering is unavailable (``MUJOCO_GL=egl``).
"""
from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY, Point1D
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.record import PixelRenderTransform, VideoRecorder
from torchrl.record.loggers import CSVLogger
from torchrl.trainers import TrainerHookBase

from torchrl_aui import keys as K
from torchrl_aui.cli import build_parser
from torchrl_aui.experiments import run_episode, run_exp1
from torchrl_aui.gates import gate_label
from torchrl_aui.io import read_jsonl
from torchrl_aui.tasks import make_env, register_task
from torchrl_aui.training import load_checkpoint, train
from torchrl_aui.training.hooks import EpisodeVideo, RunContext
from torchrl_aui.viz.video import (REPLAN_COLOUR, Clip, FrameCapture, contact_sheet, default_formats, log_clip,
                               mark_frames, mp4_available, read_video, record_episode, record_rollout, video_name,
                               video_paths, write_clip, write_video)

PAINTED_ID = "torchrl_aui_test/PaintedPoint1D-v0"
W = 32


def column(x: float) -> int:
    """The image column where the painted env draws state ``x``."""
    return int(np.clip(round((x + 1.0) / 3.0 * (W - 1)), 0, W - 1))


class PaintedPoint1D(Point1D):
    """The test Point1D with an ``rgb_array`` render: a white bar at the column of ``x``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        frame = np.zeros((24, W, 3), np.uint8)
        frame[8:16, column(float(self.x[0]))] = 255
        return frame


if PAINTED_ID not in gym.registry:
    gym.register(PAINTED_ID, entry_point=PaintedPoint1D, max_episode_steps=30)

PAINTED = register_task(
    dataclasses.replace(TINY, name="test_point1d_painted",
                        make_base_env=lambda device="cpu", **kw: GymEnv(PAINTED_ID, device=device, **kw)),
    overwrite=True,
)


def painted_column(frame: np.ndarray) -> int:
    cols = np.flatnonzero(frame[8:16].max(axis=(0, 2)) == 255)
    assert len(cols) == 1
    return int(cols[0])


def every_third(td):
    """A policy that acts 0.5 and "replans" at steps 0, 3, 6...: writes the gate's keys like GatedPlanner."""
    step = every_third.t
    every_third.t += 1
    td.set("action", torch.full((1,), 0.5))
    td.set(K.GATE_REPLAN, torch.tensor([step % 3 == 0]))
    td.set(K.PLAN_STEP, torch.tensor([step % 3]))
    return td


# ---------------------------------------------------------------------------------------------------- marks
def test_marks_on_replan_frames_only():
    frames = np.full((5, 48, 64, 3), 100, np.uint8)
    replan = [True, False, False, True]
    out = mark_frames(frames, replan, [0, 1, 2, 0])
    assert out.shape == frames.shape and out.dtype == np.uint8
    assert not np.array_equal(frames, out) and np.all(frames == 100)  # a copy; the input is untouched
    corner = [tuple(out[t, 0, 32]) for t in range(5)]
    assert corner == [REPLAN_COLOUR, (100, 100, 100), (100, 100, 100), REPLAN_COLOUR, (100, 100, 100)]
    # the label area differs between a replan frame and a plan-age frame, and between two plan ages
    label = (slice(2, 16), slice(2, 40))
    assert not np.array_equal(out[0][label], out[1][label])
    assert not np.array_equal(out[1][label], out[2][label])
    # the timeline along the bottom: red ticks at the replans, a white cursor at the step (none on the last frame)
    strip = out[:, 44, 3:61]
    red, white = (strip == REPLAN_COLOUR).all(-1), (strip == 255).all(-1)
    assert red[1].any() and white[1].any() and white[2].any() and not white[4].any()
    assert np.flatnonzero(white[2]).min() > np.flatnonzero(white[1]).max()


def test_no_decision_no_marks():
    frames = np.full((3, 48, 64, 3), 100, np.uint8)
    out = mark_frames(frames, [None, None], timeline=False, labels=False)
    assert np.array_equal(out, frames)
    plain = Clip(frames=list(frames), replan=[True, False], plan_step=[0, 1]).without_decisions()
    assert np.array_equal(plain.marked(labels=False), frames)
    with pytest.raises(ValueError, match="3 decisions for 2 frames"):
        mark_frames(frames[:2], [True, False, True])


# ---------------------------------------------------------------------------------------------------- files
def test_gif_written_and_read_back(tmp_path):
    frames = mark_frames(np.linspace(0, 200, 9 * 24 * 32 * 3).reshape(9, 24, 32, 3).astype(np.uint8), [True] * 8)
    path = write_video(frames, tmp_path / "sub" / "clip.gif", fps=10)
    back = read_video(path)
    assert back.shape == (9, 24, 32, 3)
    assert tuple(back[0, 0, 16]) == pytest.approx(REPLAN_COLOUR, abs=30)  # GIF palette: close to the colour
    small = read_video(write_video(frames, tmp_path / "small.gif", fps=10, every=2, scale=0.5))
    assert small.shape == (5, 12, 16, 3)
    with pytest.raises(ValueError, match=".mp4 or .gif"):
        write_video(frames, tmp_path / "clip.avi")
    with pytest.raises(ValueError, match="every"):
        write_video(frames, tmp_path / "clip.gif", every=0)


@pytest.mark.skipif(not mp4_available(), reason="mp4 needs imageio-ffmpeg (the video extra)")
def test_mp4_written_and_read_back(tmp_path):
    frames = np.zeros((6, 25, 33, 3), np.uint8)  # odd sizes are padded for yuv420p
    back = read_video(write_video(frames, tmp_path / "clip.mp4", fps=10))
    assert back.shape == (6, 26, 34, 3)


def test_gif_without_the_video_extra(monkeypatch, tmp_path):
    import torchrl_aui.viz.video as video

    monkeypatch.setattr(video, "mp4_available", lambda: False)
    assert video.default_formats() == ("gif",)
    clip = Clip(frames=list(np.zeros((3, 24, 32, 3), np.uint8)), replan=[True, False], plan_step=[0, 1], fps=10)
    assert [p.name for p in video.write_clip(clip, tmp_path / "ep")] == ["ep.gif"]
    with pytest.raises(ModuleNotFoundError, match=r"\[video\]"):
        video.write_video(clip.frames, tmp_path / "ep.mp4")


def test_video_paths_and_names():
    assert [p.name for p in video_paths("v/FSA0.90_seed0", ["mp4", "gif"])] == ["FSA0.90_seed0.mp4",
                                                                                 "FSA0.90_seed0.gif"]
    assert [p.suffix for p in video_paths("v/x")] == ["." + f for f in default_formats()]
    assert default_formats() == (("mp4",) if mp4_available() else ("gif",))
    assert video_name(gate_label("fut:beta=4,lookahead=1")) == "FUT01_4"
    with pytest.raises(ValueError, match="unknown video format"):
        video_paths("v/x", ["avi"])


def test_contact_sheet(tmp_path):
    frames = mark_frames(np.zeros((10, 24, 32, 3), np.uint8), [t % 2 == 0 for t in range(9)])
    sheet = read_video_png(contact_sheet(frames, tmp_path / "sheet.png", count=6, columns=3, gap=2))
    assert sheet.shape == (2 * 24 + 3 * 2, 3 * 32 + 4 * 2, 3)


def read_video_png(path):
    import imageio.v3 as iio

    return iio.imread(path)[..., :3]


def test_log_clip_through_videorecorder(tmp_path):
    logger = CSVLogger("run", log_dir=str(tmp_path))
    clip = Clip(frames=list(np.zeros((4, 24, 32, 3), np.uint8)), replan=[True, False, True], plan_step=[0, 1, 0])
    log_clip(logger, clip, step=3)
    video = torch.load(tmp_path / "run" / "videos" / "episode_3.pt")
    assert video.shape == (1, 4, 3, 24, 32)
    assert tuple(video[0, 0, :, 0, 16].tolist()) == REPLAN_COLOUR


# ---------------------------------------------------------------------------------------------------- capture
def test_capture_records_beside_the_data_and_aligns_frames(tmp_path):
    env = make_env(PAINTED, render_mode="rgb_array")
    env.set_seed(3)
    every_third.t = 0
    plain = env.rollout(7, every_third)
    n = len(env.transform)
    env.set_seed(3)
    every_third.t = 0
    td, clip = record_rollout(env, every_third, 7)
    assert len(env.transform) == n  # the env is left as it was
    assert set(td.keys(True)) == set(plain.keys(True))
    assert (td == plain).all()
    assert clip.steps == 7 and len(clip.frames) == 8 and clip.fps == 10
    assert clip.replan == [t % 3 == 0 for t in range(7)] == td[K.GATE_REPLAN].reshape(-1).tolist()
    assert clip.plan_step == [t % 3 for t in range(7)]
    # frame t shows the state acted upon at step t; the last one the state after the last step
    states = [*td["observation"].reshape(-1).tolist(), float(td["next", "observation"][-1])]
    assert [painted_column(f) for f in clip.frames] == [column(x) for x in states]
    path = record_episode(env, every_third, 5, tmp_path / "ep")
    assert path.suffix == "." + default_formats()[0] and path.exists()


def test_capture_switched_off_renders_nothing():
    calls = []
    capture = FrameCapture(enabled=False, render=lambda: calls.append(1) or np.zeros((4, 4, 3), np.uint8))
    env = make_env(TINY).append_transform(capture)
    env.rollout(3)
    assert calls == [] and capture.take() is None
    capture.switch()
    env.rollout(3)
    assert len(calls) == 4 and capture.take().steps == 3


def test_capture_needs_a_rendering_env():
    with pytest.raises(RuntimeError, match="render_mode='rgb_array'"):
        record_rollout(make_env(PAINTED), None, 2)


# ---------------------------------------------------------------------------------------------------- trainer
class EnvProbe(TrainerHookBase):
    """Keeps the trainer's collector env."""

    def register(self, trainer, name):
        self.env = trainer.collector.env
        trainer.register_module(name, self)

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass


def _transforms(env):
    if not isinstance(env, TransformedEnv):
        return []
    return list(env.transform.transforms) if isinstance(env.transform, Compose) else [env.transform]


def test_no_video_nothing_on_the_env(tmp_path):
    probe = EnvProbe()
    train(PAINTED, "cpu", out_dir=tmp_path, episodes=0, seed=0, progress=False, logger=None, hooks=[probe])
    kinds = (FrameCapture, PixelRenderTransform, VideoRecorder)
    assert not any(isinstance(t, kinds) for t in _transforms(probe.env))
    assert probe.env.base_env._env.render_mode is None
    assert not (tmp_path / "videos").exists()
    assert "video" not in load_checkpoint(tmp_path / "checkpoint.pt")["hooks"]


def test_video_hook_registered_only_when_asked(tmp_path):
    probe = EnvProbe()
    train(PAINTED, "cpu", out_dir=tmp_path, episodes=0, seed=0, progress=False, logger=None, hooks=[probe],
          video=[0])
    assert sum(isinstance(t, FrameCapture) for t in _transforms(probe.env)) == 1
    assert probe.env.base_env._env.render_mode == "rgb_array"
    assert "video" in load_checkpoint(tmp_path / "checkpoint.pt")["hooks"]
    random_episode = read_video(next((tmp_path / "videos").glob("iteration000.*")))
    assert len(random_episode) == 31


def test_video_iterations():
    ctx = RunContext(0)
    assert [i for i in range(13) if EpisodeVideo(ctx, "v", 5, last=12).wants(i)] == [5, 10, 12]
    assert [i for i in range(13) if EpisodeVideo(ctx, "v", 1).wants(i)] == list(range(1, 13))
    assert [i for i in range(13) if EpisodeVideo(ctx, "v", [0, 7, 7]).wants(i)] == [0, 7]
    for bad in (0, -1, True, [], [-1]):
        with pytest.raises(ValueError, match="video"):
            EpisodeVideo(ctx, "v", bad)


def _steady_rows(result):
    """The metrics rows without their timings, NaN as None (so that rows compare equal)."""
    return [{k: None if v != v else v for k, v in row.items() if "time" not in k} for row in result.rows]


def test_video_does_not_change_the_run(tmp_path):
    plain = train(PAINTED, "cpu", out_dir=tmp_path / "plain", episodes=2, seed=0, progress=False, logger=None,
                  gate="nskip:n=2")
    video = train(PAINTED, "cpu", out_dir=tmp_path / "video", episodes=2, seed=0, progress=False, logger=None,
                  gate="nskip:n=2", video=1)
    assert video.rewards == plain.rewards
    assert _steady_rows(video) == _steady_rows(plain)
    a, b = (load_checkpoint(p / "checkpoint.pt") for p in (tmp_path / "plain", tmp_path / "video"))
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    files = sorted(p.stem for p in (tmp_path / "video" / "videos").iterdir())
    assert files == ["iteration001", "iteration002"]
    frames = read_video(next((tmp_path / "video" / "videos").glob("iteration002.*")))
    assert len(frames) == 31
    # resumed with video: the same run again
    train(PAINTED, "cpu", out_dir=tmp_path / "resumed", episodes=1, seed=0, progress=False, logger=None,
          gate="nskip:n=2", video=1)
    resumed = train(PAINTED, "cpu", out_dir=tmp_path / "resumed", episodes=2, seed=0, progress=False, logger=None,
                    gate="nskip:n=2", video=1, resume=True)
    assert resumed.rewards == plain.rewards


# ---------------------------------------------------------------------------------------------------- Experiment I
@pytest.fixture(scope="module")
def painted_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("painted")
    train(PAINTED, "cpu", out_dir=out, episodes=1, seed=0, progress=False, logger=None)
    return str(out / "checkpoint.pt")


def test_exp1_video_job_same_episode_and_a_file(painted_checkpoint, tmp_path):
    job = {"checkpoint": painted_checkpoint, "spec": "nskip:n=3", "seed": 1}
    plain = run_episode(job)
    recorded = run_episode({**job, "video": str(tmp_path / "ep.gif")})
    for field in ("reward", "rewards", "replanned", "score", "steps", "replans"):
        assert recorded[field] == plain[field]
    assert recorded["video"] == [str(tmp_path / "ep.gif")]
    frames = read_video(tmp_path / "ep.gif")
    assert len(frames) == plain["steps"] + 1
    replan_border = [tuple(f[0, 16]) == pytest.approx(REPLAN_COLOUR, abs=30) for f in frames[:-1]]
    assert replan_border == [c == "1" for c in plain["replanned"]]


def test_run_exp1_video_seeds(painted_checkpoint, tmp_path):
    out = tmp_path / "exp1"
    with pytest.raises(ValueError, match="not among the seeds"):
        run_exp1(painted_checkpoint, ["nskip:n=2"], [0], out=out, video_seeds=[5], plots=False)
    plain = run_exp1(painted_checkpoint, ["nskip:n=2"], [0, 1], out=tmp_path / "plain", plots=False)
    result = run_exp1(painted_checkpoint, ["nskip:n=2"], [0, 1], out=out, video_seeds=[1], plots=False)
    ext = default_formats()[0]
    assert result.videos == [(out / "videos" / f"NSKIP2_seed1.{ext}").resolve()]
    assert result.videos[0].exists()
    assert [r["job_key"] for r in result.records] == [r["job_key"] for r in plain.records]
    assert [r["reward"] for r in result.records] == [r["reward"] for r in plain.records]
    # a video asked for an episode already in the log: recorded again, the log untouched
    log = (out / "episodes.jsonl").read_text()
    result.videos[0].unlink()
    again = run_exp1(painted_checkpoint, ["nskip:n=2"], [0, 1], out=out, video_seeds=[0, 1], plots=False)
    assert all(p.exists() for p in again.videos) and len(again.videos) == 2
    assert (out / "episodes.jsonl").read_text() == log
    assert len(read_jsonl(out / "episodes.jsonl")) == 2


def test_cli_video_flags():
    parser = build_parser()
    assert parser.parse_args(["train", "--video", "5"]).video == 5
    assert parser.parse_args(["train"]).video is None
    assert parser.parse_args(["exp1", "--checkpoint", "c.pt", "--video", "0", "2"]).video == [0, 2]
    assert parser.parse_args(["exp1", "--checkpoint", "c.pt"]).video is None


# ---------------------------------------------------------------------------------------------------- MuJoCo
@pytest.fixture(scope="module")
def cartpole_render():
    """A pets_cartpole env that renders, or a skip where MuJoCo cannot render (no EGL)."""
    try:
        env = make_env("pets_cartpole", render_mode="rgb_array")
        env.reset()
        frame = env.render()
    except Exception as err:  # mujoco.FatalError without an OpenGL platform
        pytest.skip(f"MuJoCo cannot render here ({type(err).__name__}: {err}); set MUJOCO_GL=egl")
    if frame is None:
        pytest.skip("the env rendered nothing")
    return env


@pytest.mark.render
def test_cartpole_episode_video(cartpole_render, tmp_path):
    env = cartpole_render
    env.set_seed(0)
    torch.manual_seed(0)
    plain = env.rollout(6)
    env.set_seed(0)
    torch.manual_seed(0)
    td, clip = record_rollout(env, None, 6)
    assert torch.equal(td["next", "reward"], plain["next", "reward"])
    assert len(clip.frames) == 7 and clip.frames[0].shape == (240, 320, 3) and clip.fps == 25
    assert clip.frames[0].max() > 0 and not np.array_equal(clip.frames[0], clip.frames[-1])
    paths = write_clip(clip, tmp_path / "cartpole", formats=["gif"], every=2, scale=0.5)
    assert read_video(paths[0]).shape == (4, 120, 160, 3)
