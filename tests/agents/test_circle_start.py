"""The circle-start prefilter (issue 23): on the task's known circle, the prefiltered reference
equals p̄ outside its window, is continuous in position, velocity and acceleration, stays on
the circle, and deviates from p̄ by exactly the analytic chord 2r·sin(ω·5T/128), at t₀; the
agents plan with it only when it is switched on, and with the same doubles on the block and
the one-time paths."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.agents.circle_start import (
    LEAD_FACTOR, CircleStartConfig, CircleStartReference, smoothed_clock, smoothed_clock_rate)
from fbmpc_gym.envs.task import PolishingTask

_TASKS = [PolishingTask(), PolishingTask(circle_angular_speed=6.0)]


def _stage(task, duration=0.2):
    return CircleStartReference(CircleStartConfig(profile="smooth", duration=duration), task)


def test_lead_factor_is_the_integral_of_the_first_half():
    tau = np.linspace(0.0, 0.5, 200_001)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    assert np.trapezoid(s, tau) == pytest.approx(LEAD_FACTOR, rel=1e-9)
    assert LEAD_FACTOR < 1.0 / 8.0  # below the linear ramp's T/8


@pytest.mark.parametrize("duration", [0.05, 0.2, 0.5])
def test_smoothed_clock_is_the_ramp_outside_the_window(duration):
    start = 3.0
    outside = np.r_[np.linspace(0.0, start - duration / 2, 50),
                    np.linspace(start + duration / 2, 10.0, 50)]
    np.testing.assert_allclose(smoothed_clock(outside, start, duration),
                               np.maximum(outside - start, 0.0), rtol=0, atol=1e-15)
    # the largest lag, at t₀, is 5T/64
    assert smoothed_clock(np.array([start]), start, duration)[0] == pytest.approx(
        LEAD_FACTOR * duration, rel=1e-12)


@pytest.mark.parametrize("duration", [0.05, 0.2, 0.5])
def test_smoothed_clock_rate_is_its_derivative(duration):
    start, h = 3.0, 1e-7
    t = np.linspace(start - duration, start + duration, 41)
    difference = (smoothed_clock(t + h, start, duration) - smoothed_clock(t - h, start, duration)) / (2 * h)
    np.testing.assert_allclose(smoothed_clock_rate(t, start, duration), difference, atol=1e-6)


@pytest.mark.parametrize("task", _TASKS, ids=["3rad/s", "6rad/s"])
def test_equals_the_task_reference_outside_the_window(task):
    stage = _stage(task)
    a, b = stage.window
    times = np.r_[np.linspace(0.0, a, 300), np.linspace(b, task.duration, 300), a, b]
    p_ref, _, _ = task.references(times)
    np.testing.assert_array_equal(stage.positions(times), p_ref)  # bit for bit
    assert not stage.inside(times).any()
    assert stage.inside(np.linspace(a, b, 101)[1:-1]).all()


@pytest.mark.parametrize("task", _TASKS, ids=["3rad/s", "6rad/s"])
def test_position_velocity_and_acceleration_are_continuous(task):
    stage = _stage(task)
    dt = 1e-5
    t = np.arange(2.7, 3.3, dt)
    p = stage.positions(t)
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    v0 = task.circle_radius * task.circle_angular_speed
    # no jump anywhere: the largest change per sample is that of a smooth signal
    assert np.abs(np.diff(p, axis=0)).max() <= v0 * dt * 1.001
    jerk_bound = v0 * 30.0 / 8.0 * 2.0 / stage.config.duration**2 + v0 * task.circle_angular_speed**2 * 4
    assert np.abs(np.diff(v, axis=0)).max() <= (
        v0 * 1.875 / stage.config.duration + v0 * task.circle_angular_speed) * dt * 1.01
    assert np.abs(np.diff(a[2:-2], axis=0)).max() <= jerk_bound * dt * 1.5
    # the analytic velocity matches and starts and ends as p̄'s
    np.testing.assert_allclose(stage.velocities(t[5:-5:500]), v[5:-5:500], atol=1e-6)
    assert np.linalg.norm(stage.velocities(np.array([stage.window[0]]))) == 0.0
    np.testing.assert_allclose(stage.velocities(np.array([stage.window[1]]))[0],
                               task.velocity_reference(stage.window[1]), atol=1e-12)
    # at rest before, the circle's acceleration after: v0·ω, no step at either end
    accel = np.linalg.norm(a, axis=1)
    assert accel[t < stage.window[0] - 1e-3].max() < 1e-6
    after = (t > stage.window[1] + 1e-3) & (t < t[-1] - 1e-3)
    np.testing.assert_allclose(accel[after], v0 * task.circle_angular_speed, rtol=1e-3)


@pytest.mark.parametrize("task", _TASKS, ids=["3rad/s", "6rad/s"])
@pytest.mark.parametrize("duration", [0.1, 0.2, 0.4])
def test_deviation_is_the_analytic_chord_at_the_circle_start(task, duration):
    stage = _stage(task, duration)
    t = np.linspace(2.0, 4.0, 200_001)
    p_ref, _, _ = task.references(t)
    p = stage.positions(t)
    gap = np.linalg.norm(p - p_ref, axis=1)
    expected = 2 * task.circle_radius * math.sin(
        task.circle_angular_speed * LEAD_FACTOR * duration / 2)
    assert stage.max_deviation == pytest.approx(expected, rel=1e-12)
    assert gap.max() == pytest.approx(expected, rel=1e-6)
    assert t[gap.argmax()] == pytest.approx(task.circle_start, abs=2e-5)
    v0 = task.circle_radius * task.circle_angular_speed
    assert gap.max() <= v0 * LEAD_FACTOR * duration <= v0 * duration / 8
    # on the circle throughout (only the timing moves)
    radius = np.linalg.norm((p - task.circle_center)[:, :2], axis=1)
    np.testing.assert_allclose(radius, task.circle_radius, rtol=1e-12)


def test_off_and_held_still_change_nothing():
    task = PolishingTask()
    t = np.linspace(2.5, 3.5, 1001)
    p_ref, _, _ = task.references(t)
    off = CircleStartReference(CircleStartConfig(), task)
    assert not off.active and off.max_deviation == 0.0
    assert np.array_equal(off.positions(t), p_ref)
    held = PolishingTask(hold_still=True)
    still = _stage(held)
    assert not still.active
    assert off.weight_ramp_start == still.weight_ramp_start == 3.0
    assert np.array_equal(still.positions(t), held.references(t)[0])


@pytest.mark.parametrize("kwargs, error", [
    ({"profile": "ramp"}, ValueError), ({"duration": 0.0}, ValueError),
    ({"duration": -1.0}, ValueError), ({"duration": float("nan")}, ValueError),
    ({"duration": True}, TypeError), ({"duration": "0.2"}, TypeError),
    ({"move_weight_ramp": 1}, TypeError),
])
def test_config_refuses_bad_values(kwargs, error):
    with pytest.raises(error):
        CircleStartConfig(**kwargs)


_AGENTS: dict[tuple, tuple] = {}


def _agent(formulation, circle_reference):
    from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
    from fbmpc_gym.agents.touch import TouchConfig
    cls = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}[formulation]
    key = (formulation, repr(circle_reference))
    if key not in _AGENTS:
        env = gym.make(fbmpc_gym.ENV_ID, state_variant=formulation, tilt_deg=0.0)
        _AGENTS[key] = (env, cls(env, touch=TouchConfig(source="schedule"),
                                 circle_reference=circle_reference))
    env, agent = _AGENTS[key]
    agent._parameter_blocks.clear()
    agent._parameter_cache.clear()
    return env, agent


def _translation_weight(agent, node_times, start):
    """The circle ramp's c₄ of the nodes at ``node_times`` (s) from a ramp starting at
    ``start`` (s), as sqrt(c·scale) per node, with the formula of before the stage."""
    w = agent.weights
    ramp = w.translation_circle_ramp
    fraction = np.clip((node_times - start) / ramp, 0.0, 1.0)
    c = np.where(node_times < start, w.translation_contact,
                 w.translation_contact + (w.translation_circle - w.translation_contact) * fraction)
    scale = np.where(np.arange(node_times.size) == agent.horizon, 1.0, agent.node_dt)
    return np.sqrt(c * scale)


@pytest.mark.parametrize("formulation", ["classical", "torque", "force"])
def test_agents_plan_with_the_prefiltered_reference_only_when_on(formulation):
    _, off = _agent(formulation, {"profile": "step"})
    _, default = _agent(formulation, None)
    cls = type(default)
    assert default.circle_reference.config == cls.default_circle_reference
    # the prefilter's scan shipped it for the classical and force-feedback MPCs (tuning §16-17)
    assert cls.default_circle_reference == {
        "classical": CircleStartConfig("smooth", 0.1), "torque": CircleStartConfig(),
        "force": CircleStartConfig("smooth", 0.2)}[formulation]
    _, on = _agent(formulation, {"profile": "smooth", "duration": 0.2})
    _, only_p = _agent(formulation, {"profile": "smooth", "duration": 0.2,
                                     "move_weight_ramp": False})
    assert off.circle_reference.config == CircleStartConfig()
    assert on.circle_reference.config == CircleStartConfig("smooth", 0.2)
    assert off.circle_reference.weight_ramp_start == 3.0
    assert on.circle_reference.weight_ramp_start == pytest.approx(2.9)
    assert only_p.circle_reference.weight_ramp_start == 3.0
    layout = on.stage_model.layout
    columns, weights = layout["p_ref"], layout["w_translation"]
    task = on.task
    rest = np.ones(layout.size, bool)
    rest[columns] = False
    rest[weights] = False
    # solve times of the closed loop (block path) around t₀, and the one-time path
    for m in (1400, 1450, 1455, 1480, 1497, 1500, 1510, 1550, 1700):
        t = m * on.control_dt + on.delay_compensation
        nodes = t + on._node_offsets
        block_on = np.array(on.node_parameters(t))
        block_off = np.array(off.node_parameters(t))
        block_p = np.array(only_p.node_parameters(t))
        # off: the task's p̄ and the ramp from t₀, as before the stage
        np.testing.assert_array_equal(block_off[:, columns], task.references(nodes)[0])
        np.testing.assert_allclose(block_off[:, weights][:, 0],
                                   _translation_weight(off, nodes, task.circle_start), rtol=1e-12)
        # on: p̃, and the ramp from t₀ − T/2 (or from t₀ without move_weight_ramp)
        np.testing.assert_array_equal(block_on[:, columns], on.circle_reference.positions(nodes))
        np.testing.assert_array_equal(block_p[:, columns], block_on[:, columns])
        np.testing.assert_allclose(block_on[:, weights][:, 0],
                                   _translation_weight(on, nodes, 2.9), rtol=1e-12)
        np.testing.assert_array_equal(block_p[:, weights], block_off[:, weights])
        # z stays untracked in contact, and nothing else changes
        np.testing.assert_array_equal(block_on[:, weights][:, 2] > 0, block_off[:, weights][:, 2] > 0)
        np.testing.assert_array_equal(block_on[:, rest], block_off[:, rest])
        # the one-time path gives the same doubles as the block
        on._parameter_cache.clear()
        one = on.node_parameters(t + 1e-7)
        np.testing.assert_array_equal(one[:, columns], on.circle_reference.positions(nodes + 1e-7))
        np.testing.assert_allclose(one[:, weights][:, 0],
                                   _translation_weight(on, nodes + 1e-7, 2.9), rtol=1e-12)
    # the agents' pickles keep the setting
    import pickle
    assert pickle.loads(pickle.dumps(on)).circle_reference.config == CircleStartConfig("smooth", 0.2)
