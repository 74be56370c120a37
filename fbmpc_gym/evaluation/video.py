"""Render an episode to a video with its force trace below the frames.

The env must be made with ``render_mode="rgb_array"``; headless machines need ``MUJOCO_GL=egl``
(or ``osmesa``) in the environment *before* mujoco is imported (the ``fbmpc`` CLI sets
``egl`` when unset). Frames are taken every ``round(1 / (fps · dt))`` env steps, so the video
plays in real time; below each frame a matplotlib panel shows the normal force so far against
its reference. Writing uses imageio with its ffmpeg plugin (``pip install
fbmpc-gym[video]``).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from fbmpc_gym.evaluation.episodes import EpisodeResult, Policy, run_episode
from fbmpc_gym.evaluation.metrics import MetricsConfig
from fbmpc_gym.evaluation.plots import CIRCLE_START_S, new_figure

__all__ = ["ForceTracePanel", "record_video"]


class ForceTracePanel:
    """A matplotlib panel of the normal force so far, rendered to an RGB array.

    :param width_px: panel width, pixels (the frame width).
    :param height_px: panel height, pixels.
    :param duration_s: time axis length, s.
    :param reference: ``(times (s), force reference (N))`` drawn dashed in full.
    :param force_max_n: upper limit of the force axis, N.
    """

    def __init__(self, width_px: int, height_px: int, duration_s: float,
                 reference: tuple[np.ndarray, np.ndarray] | None = None,
                 force_max_n: float = 120.0, title: str = "") -> None:
        dpi = 100
        self.fig = new_figure(width_px / dpi, height_px / dpi, dpi=dpi)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.ax.set_xlim(0.0, duration_s)
        self.ax.set_ylim(-2.0, force_max_n)
        self.ax.set_xlabel("time (s)", fontsize=8)
        self.ax.set_ylabel("normal force (N)", fontsize=8)
        self.ax.tick_params(labelsize=7)
        self.ax.grid(alpha=0.3)
        self.ax.axvline(CIRCLE_START_S, color="0.6", lw=0.6, ls=":")
        if reference is not None:
            self.ax.plot(*reference, "k--", lw=1.0, label="λ̄ reference")
        (self.line,) = self.ax.plot([], [], color="tab:red", lw=1.0, label="λ (ground truth)")
        self.ax.legend(fontsize=7, loc="upper left")
        if title:
            self.ax.set_title(title, fontsize=8)
        with warnings.catch_warnings():  # a short panel cannot fit every margin: fine
            warnings.simplefilter("ignore", UserWarning)
            self.fig.tight_layout()
        self.size = (height_px, width_px)

    def render(self, times: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """The panel with the trace ``forces`` (N) at ``times`` (s), uint8 RGB (H, W, 3)."""
        self.line.set_data(times, forces)
        if len(forces) and np.max(forces) > self.ax.get_ylim()[1]:
            self.ax.set_ylim(-2.0, 1.15 * float(np.max(forces)))
        self.fig.canvas.draw()
        image = np.asarray(self.fig.canvas.buffer_rgba())[..., :3]
        return image[: self.size[0], : self.size[1]].copy()


def _even(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def record_video(
    env: Any,
    policy: Policy,
    path: str | os.PathLike,
    *,
    seed: int | None = None,
    options: Mapping[str, Any] | None = None,
    fps: int = 25,
    max_steps: int | None = None,
    trace_height_px: int | None = None,
    title: str = "",
    metrics_config: MetricsConfig = MetricsConfig(),
) -> EpisodeResult:
    """Run one episode with :func:`run_episode`, writing frames with the force trace below.

    :param env: the polishing env made with ``render_mode="rgb_array"``.
    :param policy: a policy (``predict(obs, state, episode_start, deterministic)``).
    :param path: output video file (``.mp4`` through ffmpeg; ``.gif`` also works).
    :param seed: ``env.reset`` seed.
    :param options: ``env.reset`` options, e.g. ``{"tilt_deg": 4.0}``.
    :param fps: frames per second of the video (real time), 1..500.
    :param max_steps: stop after this many env steps (2 ms each), None for the full episode.
    :param trace_height_px: height of the force panel, pixels (default 40 % of the frame).
    :param title: title of the force panel.
    :param metrics_config: passed to :func:`run_episode`.
    :return: the episode's result (the video holds the frames up to its end or failure).
    :raises ValueError: if ``fps`` is out of range or the env does not render RGB arrays.
    :raises ImportError: if imageio (and imageio-ffmpeg for mp4) is not installed.
    """
    if not (isinstance(fps, int) and 1 <= fps <= 500):
        raise ValueError(f"fps must be an int in [1, 500], got {fps!r}")
    try:
        import imageio.v2 as imageio  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("record_video needs imageio: pip install 'fbmpc-gym[video]'") from exc
    dt = float(env.unwrapped.dt)
    stride = max(1, int(round(1.0 / (fps * dt))))
    task = getattr(env.unwrapped, "task", None)
    duration = float(task.duration) if task is not None else 10.0
    if max_steps is not None:
        duration = min(duration, max_steps * dt)
    reference = None
    if task is not None:
        grid = np.linspace(0.0, duration, 400)
        reference = (grid, task.references(grid)[1])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    writer = None
    panel: ForceTracePanel | None = None
    times: list[float] = []
    forces: list[float] = []

    def grab(env_: Any, step: int, obs: Any, info: Mapping[str, Any]) -> None:
        nonlocal writer, panel
        times.append(float(info["time"]))
        forces.append(float(info["contact_force_normal"]))
        if step % stride:
            return
        frame = env_.render()
        if frame is None:
            raise ValueError('record_video needs an env made with render_mode="rgb_array"')
        frame = np.asarray(frame, dtype=np.uint8)
        if panel is None:
            height = trace_height_px or max(120, int(0.4 * frame.shape[0]))
            panel = ForceTracePanel(frame.shape[1], height, duration, reference, title=title)
            writer = imageio.get_writer(str(path), fps=fps, macro_block_size=2) if str(path).endswith(
                ".mp4") else imageio.get_writer(str(path), fps=fps)
        trace = panel.render(np.asarray(times), np.asarray(forces))
        writer.append_data(_even(np.vstack([frame, trace])))

    try:
        result = run_episode(env, policy, seed=seed, options=options, max_steps=max_steps,
                             metrics_config=metrics_config, step_callback=grab)
    finally:
        if writer is not None:
            writer.close()
    return result
