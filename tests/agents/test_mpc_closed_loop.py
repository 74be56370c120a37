"""Closed loop: one full 10 s episode per MPC on the untilted table of the default env, v1
(default suite).

Untilted table, no actuation bias, torque PID on, the paper's default noise and delays. Each
controller must keep contact through the circle phase and never fail a solve, land within the
event bounds, and the force-feedback MPC must also track the force and the circle and start it
within its bounds (metrics over t >= 3 s and the event windows, from the simulator's ground
truth).
"""

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.evaluation import run_episode

NO_BIAS = {"tilt_deg": 0.0, "bias_a": 1.0, "bias_b": 0.0}


@pytest.fixture(scope="module", params=[ClassicalMPC, TorqueFeedbackMPC, ForceFeedbackMPC],
                ids=["classical", "torque", "force"])
def episode(request):
    cls = request.param
    env = gym.make(fbmpc_gym.ENV_ID, state_variant=cls.formulation, torque_pid=True)
    agent = cls(env)
    result = run_episode(env, agent, seed=0, options=NO_BIAS)
    env.close()
    return cls, agent, result


def test_full_episode_keeps_contact_without_solver_failure(episode):
    cls, agent, result = episode
    assert result.ok, result.reason
    assert result.series.time[-1] == pytest.approx(10.0, abs=0.01)
    circle = result.series.time >= 3.0
    assert np.min(result.series.force_normal[circle]) > 1e-3
    assert result.metrics.break_pct == 0.0
    assert agent.failure_count == 0
    statuses = result.solver_stats["status"]
    assert not np.any(statuses == "failed")


def test_commands_are_smooth_and_within_velocity_limits(episode):
    """What a torque-controlled arm would take: chatter <= 2 N·m per step (it was 6.5-12 with
    the raw encoder noise), no joint above its velocity limit at any time (the reach drove the
    wrists to 5-7x), and a torque the PID can track (E_τ <= 4 N·m)."""
    _, _, result = episode
    m = result.metrics
    assert m.chatter_nm <= 2.0
    assert m.velocity_ratio_max <= 1.0
    assert m.torque_mae_nm <= 4.0


def test_force_feedback_tracks_force_and_circle(episode):
    cls, _, result = episode
    if cls is not ForceFeedbackMPC:
        pytest.skip("force and position targets are the force-feedback MPC's")
    assert result.metrics.force_mae_n < 3.0
    assert result.metrics.position_mae_mm < 5.0


def test_every_controller_tracks_within_measured_bounds(episode):
    """Regression bounds from the measured runs (E_λ 2.9 / 5.2 / 4.1 N, E_P 3.5 / 4.1 / 5.3 mm)."""
    cls, _, result = episode
    bounds = {"classical": (8.0, 6.0), "torque": (8.0, 8.0), "force": (3.0, 5.0)}[cls.formulation]
    assert result.metrics.force_mae_n < bounds[0]
    assert result.metrics.position_mae_mm < bounds[1]


PUSH_BODY = "iiwa_link_7"  # above the F/T sensor: the sensor does not see the push itself
PUSH_FORCE = np.array([0.0, 20.0, -20.0])  # N, world, as a person leaning on the wrist
PUSH_START, PUSH_END, WINDOW_END = 5.0, 5.3, 6.0  # s, during the circle


def _pushed_force_error(cls) -> float:
    """E_λ (N) over [PUSH_START, WINDOW_END) of a +2° episode with a push on the arm."""
    import mujoco

    env = gym.make(fbmpc_gym.ENV_ID, state_variant=cls.formulation, torque_pid=True)
    base = env.unwrapped
    body = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_BODY, PUSH_BODY)
    assert body >= 0

    def push(env_, step, obs, info):
        t_next = info["time"] + base.dt  # the wrench set now acts during the next step
        base.data.xfrc_applied[body, :3] = PUSH_FORCE if PUSH_START <= t_next < PUSH_END else 0.0

    result = run_episode(env, cls(env), seed=0, options={"tilt_deg": 2.0},
                         max_steps=int(round(WINDOW_END / base.dt)), step_callback=push)
    env.close()
    assert result.ok, result.reason
    s = result.series
    window = (s.time >= PUSH_START) & (s.time < WINDOW_END)
    return float(np.mean(np.abs(s.force_normal[window] - s.force_reference[window])))


def test_force_feedback_rejects_a_push_on_the_arm_best():
    """A push above the F/T sensor costs the force-feedback MPC the least force error."""
    errors = {cls.formulation: _pushed_force_error(cls)
              for cls in (ClassicalMPC, TorqueFeedbackMPC, ForceFeedbackMPC)}
    assert errors["force"] < errors["classical"], errors
    assert errors["force"] < errors["torque"], errors


def test_landing_and_circle_start_are_within_the_event_bounds(episode):
    """Every MPC lands with at most 5 N over the ramp reference and never leaves the table
    after its first touch; the force-feedback MPC starts the circle within 8 N of the reference
    and stays within 5 N of it from 0.3 s into the circle on."""
    cls, _, result = episode
    m = result.metrics
    assert m.landing_overshoot_n <= 5.0
    assert m.liftoff_samples == 0 and m.liftoff_max_ms == 0.0
    if cls is ForceFeedbackMPC:
        assert m.circle_start_error_n <= 8.0
        assert m.circle_settle_s <= 0.3
