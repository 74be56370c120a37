"""The touch stage (fbmpc_gym/agents/touch.py): the detector on known signals, the contact
phase it gives the MPCs' node parameters, the torque signature's scale, and one closed-loop
landing per controller."""

import math

import gymnasium as gym
import numpy as np
import pinocchio as pin
import pytest

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.agents.touch import TouchConfig, TouchStage, TouchState
from fbmpc_gym.envs.task import Phase, PolishingTask
from fbmpc_gym.evaluation import run_episode

DT = 0.002
TASK = PolishingTask()
ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


def _detect(stage: TouchStage, times: np.ndarray, values: np.ndarray) -> float | None:
    state = TouchState()
    for t, v in zip(times.tolist(), values.tolist()):
        stage.update(state, t, v)
        if state.touch_time is not None:
            return state.touch_time
    return None


def _force_series(touch_at: float, rng, noise=0.05, rate=100.0, duration=1.6):
    """λ̂ (N): noise, then a rise of ``rate`` N/s from ``touch_at`` (s)."""
    t = np.arange(0.0, duration, DT)
    return t, np.maximum(0.0, rate * (t - touch_at)) + noise * rng.standard_normal(t.size)


def test_a_force_touch_is_detected_within_the_dwell_of_the_threshold_crossing():
    stage = TouchStage(TouchConfig(), TASK, DT, "force")
    rng = np.random.default_rng(0)
    for touch_at in (0.583, 0.71, 0.95):
        t, lam = _force_series(touch_at, rng)
        detected = _detect(stage, t, lam)
        crossing = touch_at + stage.config.force_threshold_n / 100.0  # 10 ms
        assert crossing - DT <= detected <= crossing + stage.dwell_samples * DT + DT


def test_a_spike_and_noise_around_the_threshold_do_not_touch():
    config = TouchConfig()
    stage = TouchStage(config, TASK, DT, "force")
    t = np.arange(0.0, 1.6, DT)
    lam = np.zeros(t.size)
    lam[(t > 0.7) & (t < 0.7 + DT)] = 20.0  # one sample
    lam[(t > 0.8) & (t < 0.8 + 2 * DT)] = 5.0  # two samples: shorter than the dwell
    # alternating just above the threshold and below the release: the count restarts
    flicker = (t > 0.9) & (t < 1.0)
    lam[flicker] = np.where(np.arange(flicker.sum()) % 2 == 0, config.force_threshold_n + 0.1,
                            config.force_release_n - 0.1)
    state = TouchState()
    for tk, v in zip(t.tolist(), lam.tolist()):
        stage.update(state, tk, v)
        if tk < stage.fallback_time - 1e-9:
            assert state.touch_time is None, tk
    assert state.touch_time == pytest.approx(stage.fallback_time)  # no touch: the fallback


def test_between_release_and_threshold_the_count_holds_and_the_touch_latches():
    config = TouchConfig()
    stage = TouchStage(config, TASK, DT, "force")
    middle = 0.5 * (config.force_threshold_n + config.force_release_n)
    values = [0.0, config.force_threshold_n, middle, config.force_threshold_n, middle,
              config.force_threshold_n, 0.0, 0.0]
    t = 0.6 + DT * np.arange(len(values))
    state = TouchState()
    on = [stage.update(state, tk, v) for tk, v in zip(t.tolist(), values)]
    assert on == [False] * 5 + [True] * 3  # the third count, then latched as λ̂ drops
    assert state.touch_time == pytest.approx(t[5])
    assert stage.in_contact(state, t[5]) and not stage.in_contact(state, t[4])


def test_the_detector_is_armed_from_the_end_of_the_reach():
    stage = TouchStage(TouchConfig(), TASK, DT, "force")
    t = np.arange(0.0, 1.0, DT)
    lam = np.where(t >= 0.2, 10.0, 0.0)  # pressed during the reach already
    detected = _detect(stage, t, lam)
    assert detected == pytest.approx(TASK.reach_end + (stage.dwell_samples - 1) * DT)


def test_the_torque_signature_ignores_a_drifting_bias_and_sees_the_step():
    """λ̃ (N) with a bias drifting by 6 N over the approach, noise of 0.8 N and a force rising
    at 100 N/s from a known instant."""
    stage = TouchStage(TouchConfig(), TASK, DT, "torque")
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 1.6, DT)
    bias = 10.0 - 6.0 * np.clip((t - 0.3) / 0.7, 0.0, 1.0)
    for touch_at in (0.65, 0.9):
        signal = bias + np.maximum(0.0, 100.0 * (t - touch_at)) + 0.8 * rng.standard_normal(t.size)
        detected = _detect(stage, t, signal)
        assert touch_at < detected < touch_at + 0.08, (touch_at, detected)
        drift_only = bias + 0.8 * rng.standard_normal(t.size)
        assert _detect(stage, t, drift_only) == pytest.approx(stage.fallback_time)


def test_the_schedule_source_is_the_tasks_contact_phase():
    stage = TouchStage(TouchConfig(source="schedule"), TASK, DT, "force")
    state = TouchState()
    for tk in (0.0, 0.6, 0.999, 1.0, 2.5):
        assert stage.update(state, tk, 50.0) == TASK.in_contact_phase(tk)
        assert stage.in_contact(state, tk) == TASK.in_contact_phase(tk)
    assert state.touch_time is None and not stage.needs_signature


def test_the_force_reference_moves_its_initial_ramp_to_the_touch():
    stage = TouchStage(TouchConfig(), TASK, DT, "force")
    times = np.arange(0.6, 3.5, DT)
    task_reference = TASK.references(times)[1]
    early = stage.force_reference(0.6, times, task_reference)
    # held at the initial force until the ramp, then the task's λ̄
    np.testing.assert_array_equal(early[times < 1.0], TASK.force_initial)
    np.testing.assert_array_equal(early[times >= 1.0], task_reference[times >= 1.0])
    late = stage.force_reference(1.2, times, task_reference)
    assert np.all(late[times < 1.2] == 0.0)
    after = times >= 1.2
    slope = (TASK.force_target - TASK.force_initial) / (TASK.force_ramp_end - TASK.approach_end)
    expected = np.minimum(TASK.force_initial + slope * (times - 1.2), TASK.force_target)
    np.testing.assert_allclose(late[after], expected[after], atol=1e-12)
    assert np.all(late <= task_reference + 1e-12)


def test_the_config_checks_its_fields():
    with pytest.raises(ValueError, match="source"):
        TouchConfig(source="clock")
    with pytest.raises(ValueError, match="force_release_n"):
        TouchConfig(force_threshold_n=1.0, force_release_n=2.0)
    with pytest.raises(ValueError, match="baseline_cutoff_hz"):
        TouchConfig(signature_cutoff_hz=2.0, baseline_cutoff_hz=5.0)
    with pytest.raises(ValueError, match="dwell_s"):
        TouchConfig(dwell_s=-1.0)


@pytest.fixture(scope="module")
def classical():
    env = gym.make(ENV_ID, state_variant="classical")
    agent = ClassicalMPC(env)
    env.close()
    return agent


def test_before_the_touch_the_plan_stays_in_the_approach_and_descends(classical):
    agent = classical
    layout = agent.stage_model.layout
    t = 0.997  # nodes on both sides of approach_end
    params = agent.node_parameters(t)
    out = agent.touch_parameters(params, t, None)
    node_times = t + np.arange(agent.horizon + 1) * agent.node_dt
    late = node_times >= TASK.approach_end
    assert late.any() and (~late).any()
    assert np.all(params[late, layout["contact_active"]] == 1.0)  # the schedule's
    assert np.all(out[:, layout["contact_active"]] == 0.0)
    assert np.all(out[:, layout["force_ref"]] == 0.0)
    weights = slice(layout["q_ref"].start, layout["R_ref"].stop)
    approach = agent._templates[Phase.APPROACH]
    np.testing.assert_array_equal(out[late, weights], approach[late, weights])
    descent = agent.touch.descent(node_times)
    np.testing.assert_allclose(out[:, layout["p_ref"]][:, 2],
                               params[:, layout["p_ref"]][:, 2] - descent)
    assert np.all(descent > 0.0) and np.all(descent <= agent.touch.config.descent_depth)


def test_after_an_early_touch_every_node_is_in_contact(classical):
    agent = classical
    layout = agent.stage_model.layout
    t = 0.7
    params = agent.node_parameters(t)
    out = agent.touch_parameters(params, t, 0.65)
    assert np.all(out[:, layout["contact_active"]] == 1.0)
    assert np.all(out[:, layout["force_ref"]] == TASK.force_initial)
    contact = agent._templates[Phase.CONTACT]
    weights = slice(layout["q_ref"].start, layout["R_ref"].stop)
    np.testing.assert_array_equal(out[:, weights], contact[:, weights])
    np.testing.assert_array_equal(out[:, layout["p_ref"]], params[:, layout["p_ref"]])
    # after approach_end an early touch changes nothing
    assert agent.touch_parameters(agent.node_parameters(1.2), 1.2, 0.65) is agent.node_parameters(1.2)


@pytest.mark.parametrize("cls", [ClassicalMPC, TorqueFeedbackMPC])
def test_the_torque_signature_is_the_normal_force_on_the_tool(cls):
    """λ̃ of a velocity change that a force F along world z on the contact frame explains is F:
    the model's own step, from Pinocchio, with Jzᵀ·F added to the torque."""
    env = gym.make(ENV_ID, state_variant=cls.formulation)
    agent = cls(env)
    env.close()
    model = agent.pin_model
    data = model.createData()
    frame = model.getFrameId("contact")
    rng = np.random.default_rng(2)
    signature = agent._touch_signature
    for force in (3.0, -12.0, 40.0):
        q = agent.robot.q0 + 0.1 * rng.standard_normal(agent.nq)
        dq = 0.3 * rng.standard_normal(agent.nq)
        torque = pin.computeGeneralizedGravity(model, data, q) + rng.standard_normal(agent.nq)
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        jz = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[2]
        pushed = torque + jz * force - model.damping * dq
        dq_next = dq + agent.control_dt * pin.aba(model, data, q, dq, pushed)
        x = np.concatenate((q, dq, torque)) if agent.torque_in_state else np.concatenate((q, dq))
        x_buffer, u_buffer, dq_buffer = signature.inputs
        x_buffer[:], u_buffer[:], dq_buffer[:] = x, torque, dq_next
        assert signature()[0] == pytest.approx(force, rel=1e-6, abs=1e-6)


LANDING = {"tilt_deg": 3.0}
LANDING_SEED = 202  # not a tilt or seed of the published study


@pytest.mark.parametrize("name", ["classical", "torque", "force", "impedance"])
def test_a_closed_loop_landing_starts_contact_at_the_measured_touch(name):
    """Contact from the touch, PID on, v0 with the faithful tip (contact_native_impedance=0.5):
    the touch is detected after the tool meets the table and within 0.15 s (the force-feedback
    MPC within 20 ms: it reads λ̂), the MPCs do not leave the table again and land with at most
    5 N of overshoot over the force ramp."""
    cls = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC,
           "impedance": ImpedanceController}[name]
    variant = "classical" if name == "impedance" else cls.formulation
    env = gym.make(ENV_ID, state_variant=variant, torque_pid=True, contact_native_impedance=0.5)
    # the MPCs' own thresholds (tuned); the impedance baseline ships the schedule
    agent = cls(env, touch=TouchConfig()) if name == "impedance" else cls(env)
    assert not agent.touch.scheduled
    result = run_episode(env, agent, seed=LANDING_SEED, options=LANDING,
                         max_steps=int(round(2.2 / env.unwrapped.dt)))
    env.close()
    assert result.ok, result.reason
    s = result.series
    touching = s.force_normal > 1e-3
    detected = agent.touch_time(0)
    assert detected is not None
    if name == "impedance":  # its reach already hits the table: armed from the reach's end
        assert TASK.reach_end <= detected < TASK.approach_end
        return
    first = s.time[int(np.argmax(touching))]
    bound = 0.02 if name == "force" else 0.15
    assert first - 1e-9 <= detected <= first + bound, (first, detected)
    assert not np.any(~touching[int(np.argmax(touching)):]), "lifted off after the first touch"
    ramp = (s.time >= TASK.approach_end) & (s.time < TASK.force_ramp_end)
    assert np.max(s.force_normal[ramp] - s.force_reference[ramp]) <= 5.0
    assert math.isfinite(detected)
