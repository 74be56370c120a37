"""Videos at real-time frame rates: RecordVideoStream, its memory, and the size `fbmpc episode
--video` writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fakes import FakePolishingEnv
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.evaluation.video import (
    MIN_TRACE_HEIGHT_PX,
    RecordVideoStream,
    frame_stride,
    split_video_height,
    trace_height,
)

imageio = pytest.importorskip("imageio.v2")
pytest.importorskip("imageio_ffmpeg")

ROOT = Path(__file__).resolve().parents[2]


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment of a fresh interpreter: this checkout first, no display, MUJOCO_GL unset."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    env.update(extra)
    return env


def test_record_video_stream_writes_real_time_frames_per_episode(tmp_path) -> None:
    env = RecordVideoStream(FakePolishingEnv(render_mode="rgb_array", max_steps=100), tmp_path,
                            fps=25, episode_trigger=lambda i: i != 1, name_prefix="fake",
                            trace_height_px=64)
    for episode in range(3):
        env.reset(seed=episode)
        truncated = False
        while not truncated:
            *_, truncated, _ = env.step(np.zeros(6))
    env.close()
    assert [p.name for p in env.video_paths] == ["fake-episode-0.mp4", "fake-episode-2.mp4"]
    assert not (tmp_path / "fake-episode-1.mp4").exists()
    reader = imageio.get_reader(env.video_paths[0])
    assert reader.get_meta_data()["fps"] == pytest.approx(25.0)
    frames = [np.asarray(f) for f in reader]
    # the reset frame, then one every 20 steps of 2 ms
    assert len(frames) == 1 + 100 // 20
    assert frames[0].shape == (96 + 64, 128, 3)
    assert frames[-1].std() > 0


def test_record_video_stream_fps_is_exact_real_time_when_500_is_not_a_multiple(tmp_path) -> None:
    env = RecordVideoStream(FakePolishingEnv(render_mode="rgb_array", max_steps=68), tmp_path,
                            fps=30, episode_trigger=lambda i: True, force_trace=False)
    assert env.stride == 17  # 34 ms between frames
    env.reset(seed=0)
    for _ in range(68):
        env.step(np.zeros(6))
    env.close()
    reader = imageio.get_reader(env.video_paths[0])
    assert reader.get_meta_data()["fps"] == pytest.approx(1 / 0.034, abs=0.01)
    frames = [np.asarray(f) for f in reader]
    assert len(frames) == 1 + 68 // 17 and frames[0].shape == (96, 128, 3)


def test_the_force_panel_marks_the_circle_start_of_the_envs_task(tmp_path) -> None:
    fake = FakePolishingEnv(render_mode="rgb_array", max_steps=50)
    fake.task = PolishingTask(reach_end=0.02, approach_end=0.04, force_ramp_end=0.05,
                              circle_start=0.06, duration=0.1)
    env = RecordVideoStream(fake, tmp_path, fps=25, episode_trigger=lambda i: True)
    env.reset(seed=0)
    lines = [line.get_xdata() for line in env._stream._panel.ax.get_lines()]
    env.close()
    assert [x[0] for x in lines if len(x) == 2 and x[0] == x[1]] == [0.06]


@pytest.mark.parametrize("fps", [0, 501, 2.5, True])
def test_record_video_stream_rejects_bad_fps(tmp_path, fps) -> None:
    with pytest.raises(ValueError, match=r"fps must be an int in \[1, 500\]"):
        RecordVideoStream(FakePolishingEnv(render_mode="rgb_array"), tmp_path, fps=fps)


def test_record_video_stream_needs_rgb_array(tmp_path) -> None:
    with pytest.raises(ValueError, match='render_mode="rgb_array".*None'):
        RecordVideoStream(FakePolishingEnv(), tmp_path)


def test_frame_stride() -> None:
    assert frame_stride(25, 0.002) == 20 and frame_stride(50, 0.002) == 10
    assert frame_stride(500, 0.002) == 1


def test_split_video_height_keeps_the_requested_size() -> None:
    assert split_video_height(672) == (480, 192) and trace_height(480) == 192
    assert split_video_height(480) == (343, 137)
    assert split_video_height(120) == (60, 60)
    for total in (32, 33, 200, 481, 1080):
        frame, panel = split_video_height(total)
        assert frame + panel == total and frame >= panel // 2 and panel >= min(MIN_TRACE_HEIGHT_PX, total // 2)
    for bad in (31, 0, 480.0, True):
        with pytest.raises(ValueError, match="video height must be an int >= 32 px"):
            split_video_height(bad)


def test_cli_video_has_the_requested_height(tmp_path) -> None:
    video = tmp_path / "ep.mp4"
    done = subprocess.run(
        [sys.executable, "-m", "fbmpc_gym.cli", "episode", "--controller", "hold", "--max-steps", "40",
         "--width", "160", "--height", "240", "--video", str(video)],
        env=_clean_env(), cwd=tmp_path, capture_output=True, text=True, timeout=180,
    )
    assert done.returncode == 0, done.stderr
    frames = imageio.mimread(video)
    assert len(frames) == 2 and np.asarray(frames[0]).shape == (240, 160, 3)
    bad = subprocess.run(
        [sys.executable, "-m", "fbmpc_gym.cli", "episode", "--height", "20", "--video", str(video)],
        env=_clean_env(), cwd=tmp_path, capture_output=True, text=True, timeout=180,
    )
    assert bad.returncode == 2 and "video height must be an int >= 32 px" in bad.stderr


def test_record_video_stream_memory_does_not_grow_with_frames(tmp_path) -> None:
    """2 s at 50 fps and 640 x 480 on the real env: 101 frames of 640 x 672 (scene and force
    panel), 130 MB if they were kept. Measured: the peak RSS grows by about 13 MB."""
    code = textwrap.dedent("""
        import json, resource
        import gymnasium as gym
        import fbmpc_gym
        from fbmpc_gym.agents.baselines import JointPDPolicy
        from fbmpc_gym.evaluation.video import RecordVideoStream
        env = gym.make(fbmpc_gym.ENV_ID, render_mode="rgb_array", width=640, height=480)
        env.reset(seed=0)
        env.render()  # the OpenGL context exists before the baseline
        peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        base = peak()
        rec = RecordVideoStream(env, ".", fps=50, episode_trigger=lambda i: True)
        obs, _ = rec.reset(seed=0)
        policy = JointPDPolicy(rec)
        for _ in range(1000):
            obs, *_ = rec.step(policy.predict(obs)[0])
        rec.close()
        print(json.dumps({"growth_mb": peak() - base, "path": str(rec.video_paths[0])}))
    """)
    done = subprocess.run([sys.executable, "-c", code], env=_clean_env(), cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    reader = imageio.get_reader(tmp_path / out["path"])
    assert reader.count_frames() == 101 and reader.get_data(0).shape == (672, 640, 3)
    assert out["growth_mb"] < 50.0, out
