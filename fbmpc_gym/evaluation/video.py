"""Videos of episodes, with the normal force against its reference in a panel below the frames.

* :class:`RecordVideoStream`: a wrapper like ``gymnasium.wrappers.RecordVideo`` for any loop.
* :func:`record_video`: one episode of a policy (what ``fbmpc episode --video`` runs).

Both render one frame every ``round(1 / (fps · dt))`` env steps, so the video plays in real
time, and stream the frames to ffmpeg through imageio (``pip install 'fbmpc-gym[video]'``), so
memory does not grow with the episode. The env must be made with ``render_mode="rgb_array"``;
``import fbmpc_gym`` picks a headless OpenGL backend when there is no display.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping

import gymnasium as gym
import numpy as np

from fbmpc_gym.evaluation.episodes import EpisodeResult, Policy, run_episode
from fbmpc_gym.evaluation.metrics import MetricsConfig
from fbmpc_gym.evaluation.plots import mark_circle_start, new_figure

__all__ = [
    "VIDEO_FORMATS", "ForceTracePanel", "RecordVideoStream", "check_video_path", "frame_stride",
    "record_video", "split_video_height", "trace_height",
]

VIDEO_FORMATS: tuple[str, ...] = (".mp4", ".gif")
"""The file extensions a video is written in: ``.mp4`` (H.264 through ffmpeg) and ``.gif``."""


def check_video_path(name: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path after checking its extension is one of :data:`VIDEO_FORMATS` (the
    extension chooses the encoder; without one imageio fails after the episode has run).

    :raises ValueError: naming ``name``, the formats and what was given.
    """
    video = Path(path)
    if video.suffix.lower() not in VIDEO_FORMATS:
        raise ValueError(f"{name} must be a file ending in {' or '.join(VIDEO_FORMATS)} (the format "
                         f"is chosen by the extension), got {str(path)!r}")
    return video


class ForceTracePanel:
    """A matplotlib panel of the normal force so far, rendered to an RGB array.

    :param width_px: panel width, pixels (the frame width).
    :param height_px: panel height, pixels.
    :param duration_s: time axis length, s.
    :param reference: ``(times (s), force reference (N))`` drawn dashed in full.
    :param force_max_n: upper limit of the force axis, N.
    :param title: panel title.
    :param circle_start_s: start of the circle phase, s, marked dotted (the task's
        ``circle_start``); None marks nothing.
    """

    def __init__(self, width_px: int, height_px: int, duration_s: float,
                 reference: tuple[np.ndarray, np.ndarray] | None = None,
                 force_max_n: float = 120.0, title: str = "",
                 circle_start_s: float | None = None) -> None:
        dpi = 100
        self.fig = new_figure(width_px / dpi, height_px / dpi, dpi=dpi)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.ax.set_xlim(0.0, duration_s)
        self.ax.set_ylim(-2.0, force_max_n)
        self.ax.set_xlabel("time (s)", fontsize=8)
        self.ax.set_ylabel("normal force (N)", fontsize=8)
        self.ax.tick_params(labelsize=7)
        self.ax.grid(alpha=0.3)
        mark_circle_start(self.ax, circle_start_s)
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


MIN_TRACE_HEIGHT_PX = 120
"""Smallest default height of the force panel, pixels (smaller is unreadable)."""
TRACE_SHARE = 0.4
"""Default height of the force panel as a share of the scene frame's height."""
MIN_VIDEO_HEIGHT_PX = 32
"""Smallest total video height :func:`split_video_height` accepts, pixels."""


def trace_height(frame_height_px: int) -> int:
    """Default force-panel height for a scene frame of ``frame_height_px`` pixels, pixels."""
    return max(MIN_TRACE_HEIGHT_PX, int(TRACE_SHARE * frame_height_px))


def split_video_height(video_height_px: int) -> tuple[int, int]:
    """(scene frame height, force-panel height), pixels, summing to ``video_height_px``.

    The panel is ``TRACE_SHARE`` of the scene's height (as :func:`trace_height`, so 672
    splits into 480 + 192), at least ``MIN_TRACE_HEIGHT_PX`` or half the video.

    :raises ValueError: if ``video_height_px`` is not an int >= ``MIN_VIDEO_HEIGHT_PX``.
    """
    if (isinstance(video_height_px, bool) or not isinstance(video_height_px, (int, np.integer))
            or video_height_px < MIN_VIDEO_HEIGHT_PX):
        raise ValueError(
            f"video height must be an int >= {MIN_VIDEO_HEIGHT_PX} px (the scene plus its "
            f"force panel), got {video_height_px!r}"
        )
    total = int(video_height_px)
    panel = max(min(MIN_TRACE_HEIGHT_PX, total // 2), round(total * TRACE_SHARE / (1 + TRACE_SHARE)))
    return total - panel, panel


def frame_stride(fps: int, dt: float) -> int:
    """Env steps of ``dt`` seconds between two video frames at ``fps`` frames per second.

    :raises ValueError: if ``fps`` is not an int in [1, 1/dt].
    """
    top = int(round(1.0 / dt))
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or not 1 <= fps <= top:
        raise ValueError(f"fps must be an int in [1, {top}] (one frame per env step at most), got {fps!r}")
    return max(1, int(round(1.0 / (fps * dt))))


def _import_imageio() -> Any:
    try:
        import imageio.v2 as imageio  # noqa: PLC0415
        import imageio_ffmpeg  # noqa: F401, PLC0415
    except ImportError as exc:
        raise ImportError("videos need imageio and imageio-ffmpeg: pip install 'fbmpc-gym[video]'") from exc
    return imageio


def _even(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


class _VideoStream:
    """One video file written frame by frame: every ``stride``-th :meth:`add` renders a frame,
    stacks the force panel below it and hands it to ffmpeg, so memory does not grow with the
    number of frames (only the force samples, 16 bytes per step, are kept)."""

    def __init__(self, path: str | os.PathLike, stride: int, dt: float, task: Any,
                 duration_s: float, trace_height_px: int | None, title: str,
                 force_trace: bool = True) -> None:
        self.path = check_video_path("path", path)
        self.imageio = _import_imageio()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stride = stride
        self.fps = 1.0 / (stride * dt)  # exact real time, also when 1/fps is not a multiple of dt
        self.duration_s = duration_s
        self.reference = None
        self.circle_start_s = None
        if task is not None:
            grid = np.linspace(0.0, duration_s, 400)
            self.reference = (grid, task.references(grid)[1])
            self.circle_start_s = float(task.circle_start)
        self.trace_height_px = trace_height_px
        self.title = title
        self.force_trace = force_trace
        self.frames = 0
        """Frames written so far."""
        self._count = 0
        self._writer: Any = None
        self._panel: ForceTracePanel | None = None
        self._times: list[float] = []
        self._forces: list[float] = []

    def add(self, render: Callable[[], Any], time_s: float, force_n: float) -> None:
        """Log the force sample (``time_s`` s, ``force_n`` N); render a frame if one is due."""
        self._times.append(time_s)
        self._forces.append(force_n)
        due = self._count % self.stride == 0
        self._count += 1
        if not due:
            return
        frame = render()
        if frame is None:
            raise ValueError('videos need an env made with render_mode="rgb_array"')
        frame = np.asarray(frame, dtype=np.uint8)
        if self._writer is None:
            if self.force_trace:
                height = self.trace_height_px or trace_height(frame.shape[0])
                self._panel = ForceTracePanel(frame.shape[1], height, self.duration_s,
                                              self.reference, title=self.title,
                                              circle_start_s=self.circle_start_s)
            extra = {"macro_block_size": 2} if self.path.suffix == ".mp4" else {}
            self._writer = self.imageio.get_writer(str(self.path), fps=self.fps, **extra)
        if self._panel is not None:
            trace = self._panel.render(np.asarray(self._times), np.asarray(self._forces))
            frame = np.vstack([frame, trace])
        self._writer.append_data(_even(frame))
        self.frames += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _duration(env: Any, max_steps: int | None = None) -> float:
    task = getattr(env.unwrapped, "task", None)
    duration = float(task.duration) if task is not None else 10.0
    if max_steps is not None:
        duration = min(duration, max_steps * float(env.unwrapped.dt))
    return duration


class RecordVideoStream(gym.Wrapper):
    """Records episodes to mp4 at ``fps`` frames per second of simulation time, in real time,
    with the force panel of :class:`ForceTracePanel` below the frames.

    Like ``gymnasium.wrappers.RecordVideo`` (same ``video_folder``, ``episode_trigger`` and
    ``name_prefix``; files ``{name_prefix}-episode-{i}.mp4``), but it renders only one frame
    every ``round(1 / (fps · dt))`` env steps and streams it to ffmpeg: memory stays flat
    whatever the episode length. ``RecordVideo`` keeps one frame per 2 ms step in memory
    (``render_fps`` is 500): about 4.3 GB for a 10 s episode at 640 x 480, and it needs
    moviepy. A file is finished when its episode ends (``terminated``/``truncated``), at the
    next ``reset`` or at ``close``.

    :param env: the polishing env made with ``render_mode="rgb_array"``.
    :param video_folder: output folder.
    :param fps: frames per second of video, 1..500 (25 or 50 for real time).
    :param episode_trigger: episode index -> record it; None records episodes 0, 1, 8, 27, ...
        (Gymnasium's ``capped_cubic_video_schedule``); ``lambda i: True`` records all.
    :param name_prefix: file name prefix.
    :param force_trace: stack the force panel below the frames (the video is then taller
        than the frame by ``trace_height_px``, see :func:`split_video_height`).
    :param trace_height_px: panel height, pixels; None for :func:`trace_height`.
    :param title: panel title.
    :raises ValueError: for a bad ``fps`` or an env without ``render_mode="rgb_array"``.
    :raises ImportError: without imageio and imageio-ffmpeg (the ``video`` extra).
    """

    def __init__(self, env: gym.Env, video_folder: str | os.PathLike, *, fps: int = 25,
                 episode_trigger: Callable[[int], bool] | None = None,
                 name_prefix: str = "fbmpc-video", force_trace: bool = True,
                 trace_height_px: int | None = None, title: str = "") -> None:
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(
                f'RecordVideoStream needs an env made with render_mode="rgb_array", got '
                f"render_mode={env.render_mode!r}"
            )
        self.stride = frame_stride(fps, float(env.unwrapped.dt))
        _import_imageio()
        if episode_trigger is None:
            from gymnasium.utils.save_video import capped_cubic_video_schedule  # noqa: PLC0415

            episode_trigger = capped_cubic_video_schedule
        self.video_folder = Path(video_folder)
        self.episode_trigger = episode_trigger
        self.name_prefix = name_prefix
        self.force_trace = force_trace
        self.trace_height_px = trace_height_px
        self.title = title
        self.episode_id = -1
        self.video_paths: list[Path] = []
        """Files written (or being written), in order."""
        self._stream: _VideoStream | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env; start a file if ``episode_trigger`` selects the new episode."""
        obs, info = super().reset(seed=seed, options=options)
        self._finish()
        self.episode_id += 1
        if self.episode_trigger(self.episode_id):
            path = self.video_folder / f"{self.name_prefix}-episode-{self.episode_id}.mp4"
            self._stream = _VideoStream(
                path, self.stride, float(self.env.unwrapped.dt), getattr(self.env.unwrapped, "task", None),
                _duration(self.env), self.trace_height_px, self.title, self.force_trace,
            )
            self.video_paths.append(path)
            self._add(info)
        return obs, info

    def step(self, action: Any):
        """Step the env; every ``stride``-th step adds a frame to the current file."""
        obs, reward, terminated, truncated, info = super().step(action)
        if self._stream is not None:
            self._add(info)
            if terminated or truncated:
                self._finish()
        return obs, reward, terminated, truncated, info

    def _add(self, info: Mapping[str, Any]) -> None:
        self._stream.add(self.env.render, float(info.get("time", np.nan)),
                         float(info.get("contact_force_normal", np.nan)))

    def _finish(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def close(self) -> None:
        """Finish the current file and close the env."""
        self._finish()
        super().close()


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

    Frames are streamed to the file (memory does not grow with the episode). The video is
    the env's frame plus the panel: for a given total height, make the env with the first
    value of :func:`split_video_height` and pass the second as ``trace_height_px``.

    :param env: the polishing env made with ``render_mode="rgb_array"``.
    :param policy: a policy (``predict(obs, state, episode_start, deterministic)``).
    :param path: output video file (``.mp4`` through ffmpeg; ``.gif`` also works).
    :param seed: ``env.reset`` seed.
    :param options: ``env.reset`` options, e.g. ``{"tilt_deg": 4.0}``.
    :param fps: frames per second of the video (real time), 1..500.
    :param max_steps: stop after this many env steps (2 ms each), None for the full episode.
    :param trace_height_px: height of the force panel, pixels (default :func:`trace_height`).
    :param title: title of the force panel.
    :param metrics_config: passed to :func:`run_episode`.
    :return: the episode's result (the video holds the frames up to its end or failure).
    :raises ValueError: if ``fps`` is out of range, ``path`` does not end in one of
        :data:`VIDEO_FORMATS`, or the env does not render RGB arrays.
    :raises ImportError: without imageio and imageio-ffmpeg (the ``video`` extra).
    """
    dt = float(env.unwrapped.dt)
    stream = _VideoStream(path, frame_stride(fps, dt), dt, getattr(env.unwrapped, "task", None),
                          _duration(env, max_steps), trace_height_px, title)

    def grab(env_: Any, step: int, obs: Any, info: Mapping[str, Any]) -> None:
        stream.add(env_.render, float(info["time"]), float(info["contact_force_normal"]))

    try:
        result = run_episode(env, policy, seed=seed, options=options, max_steps=max_steps,
                             metrics_config=metrics_config, step_callback=grab)
    finally:
        stream.close()
    return result
