"""Run figures mark the circle's start where the run's own task put it."""

import numpy as np
import pytest

from fakes import FakePolishingEnv, ZeroTorquePolicy
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.plots import new_figure, plot_tool_path, run_figure

# a task whose circle starts at 60 ms, not at the default 3 s
SHORT_TASK = PolishingTask(reach_end=0.02, approach_end=0.04, force_ramp_end=0.05,
                           circle_start=0.06, duration=0.1)


def _run(task: PolishingTask, steps: int):
    env = FakePolishingEnv(max_steps=steps)
    env.task = task
    return run_episode(env, ZeroTorquePolicy(env), seed=0)


def _vertical_lines(ax) -> list[float]:
    return [line.get_xdata()[0] for line in ax.get_lines()
            if len(set(line.get_xdata())) == 1 and len(line.get_xdata()) == 2]


def test_run_figure_marks_the_circle_start_of_the_runs_task() -> None:
    result = _run(SHORT_TASK, 50)
    series = result.series
    assert series.circle_start == pytest.approx(SHORT_TASK.circle_start)
    fig = run_figure(result)
    force, error, path = fig.axes[:3]
    assert _vertical_lines(force) == [series.circle_start]
    assert _vertical_lines(error) == [series.circle_start]
    tool = path.get_lines()[0]  # the circle phase only
    assert len(tool.get_xdata()) == np.count_nonzero(series.time >= SHORT_TASK.circle_start - 1e-9)


def test_a_run_that_never_reaches_the_circle_marks_nothing_and_draws_its_whole_path() -> None:
    result = _run(PolishingTask(), 100)  # 0.2 s of the default task: the reach phase only
    assert result.series.circle_start is None
    fig = run_figure(result)
    assert _vertical_lines(fig.axes[0]) == []
    ax = new_figure(3, 3).add_subplot(1, 1, 1)
    plot_tool_path(ax, result)
    assert len(ax.get_lines()[0].get_xdata()) == result.series.n_steps
