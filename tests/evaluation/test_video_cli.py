"""`fbmpc episode`: per-run figures, and a headless video with the force trace."""

import os
import subprocess
import sys

import numpy as np
import pytest

from fbmpc_gym import cli
from fakes import FakePolishingEnv, ZeroTorquePolicy


def test_record_video_on_fake_env_composites_trace(tmp_path):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    from fbmpc_gym.evaluation.video import record_video

    env = FakePolishingEnv(render_mode="rgb_array")
    path = tmp_path / "fake.mp4"
    result = record_video(env, ZeroTorquePolicy(env), path, seed=0, fps=25, max_steps=100,
                          trace_height_px=64)
    assert result.ok
    frames = imageio.mimread(path)
    assert len(frames) == 5  # a frame every 20 steps of 2 ms
    assert frames[0].shape[0] == 96 + 64  # the trace panel below the 96-px frame
    assert np.asarray(frames[0]).std() > 0  # not a blank frame


def test_cli_episode_figures_and_video(tmp_path, capsys):
    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "episode"
    assert cli.main(["episode", "--controller", "hold", "--tilt", "4", "--pid", "off",
                     "--max-steps", "1600", "--out", str(out)]) == 0
    stem = "hold_pid-off_tilt+4.0_seed000"
    for name in (f"{stem}.json", f"{stem}.npz", f"{stem}.png"):
        assert (out / name).stat().st_size > 0
    assert "E_P" in capsys.readouterr().out
    assert cli.main(["episode", "--pid", "both", "--out", str(out)]) == 2
    assert "--pid must be on or off" in capsys.readouterr().err


def test_cli_video_headless_in_a_fresh_process(tmp_path):
    """The console script sets MUJOCO_GL=egl itself before mujoco is imported."""
    pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / "ep.mp4"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run(
        [sys.executable, "-m", "fbmpc_gym.cli", "episode", "--controller", "hold", "--tilt", "4",
         "--max-steps", "60", "--width", "160", "--height", "120", "--video", str(video)],
        env=env, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert video.stat().st_size > 0 and "status ok" in done.stdout
