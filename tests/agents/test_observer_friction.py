"""The disturbance observer's stick speed: while the tool sticks, d̂'s part along the table is
held or decays, checked against Pinocchio's Jacobian and mass matrix; and the closed loop."""

import dataclasses

import gymnasium as gym
import numpy as np
import pinocchio as pin
import pytest

import fbmpc_gym
from fbmpc_gym.agents.estimation import EstimatorConfig
from fbmpc_gym.agents.mpc import ForceFeedbackMPC, _residual_model
from fbmpc_gym.agents.symbolic import SymbolicRobot
from fbmpc_gym.evaluation.episodes import run_episode

STICK_SPEED = 0.003  # m/s


@pytest.fixture(scope="module")
def setup():
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force")
    agent = ForceFeedbackMPC(env)
    symbolic = SymbolicRobot(agent.pin_model, "contact")
    whole = _residual_model(agent, symbolic)
    sticking = {mode: _residual_model(agent, symbolic, STICK_SPEED, mode) for mode in ("hold", "decay")}
    yield agent, whole, sticking
    env.close()


def _oracle(agent, q):
    """(J_t (2, n), M (n, n)) of Pinocchio at q: the tool's world-aligned x and y rows."""
    model = agent.pin_model
    data = model.createData()
    frame = model.getFrameId("contact")
    jacobian = pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
    return jacobian[:2], pin.crba(model, data, q)


def _sample(agent, rng, tangential_speed):
    """A previous state, a torque and a measured dq whose tool speed along x, y is the given
    (m/s), in a random direction."""
    n, nx = agent.nq, agent.dynamics.nx
    x = np.zeros(nx)
    x[:n] = rng.uniform(-1.0, 1.0, n)
    x[n:2 * n] = rng.normal(0.0, 0.05, n)
    x[2 * n:] = 40.0 + rng.normal(0.0, 5.0, nx - 2 * n)
    tangent, _ = _oracle(agent, x[:n])
    direction = rng.normal(size=2)
    direction *= tangential_speed / np.linalg.norm(direction)
    # dq = J_t⁺·v_t + a null-space part: the tool moves along x, y at exactly v_t
    null = np.eye(n) - np.linalg.pinv(tangent) @ tangent
    dq = np.linalg.pinv(tangent) @ direction + null @ rng.normal(0.0, 0.1, n)
    return x, rng.normal(0.0, 5.0, n), dq


def _call(function, x, torque, contact, dq, disturbance):
    return np.asarray(function(x, torque, contact, dq, disturbance)).ravel()


@pytest.mark.parametrize("mode", ["hold", "decay"])
def test_a_sticking_tool_holds_or_decays_the_part_along_the_table_and_learns_the_rest(setup, mode):
    agent, whole, modes = setup
    sticking = modes[mode]
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, torque, dq = _sample(agent, rng, 0.0)
        d = rng.normal(0.0, 3.0, agent.nq)
        r = _call(whole, x, torque, 1.0, dq, d)
        kept = _call(sticking, x, torque, 1.0, dq, d)
        tangent, mass = _oracle(agent, x[:agent.nq])
        scale = np.abs(r).max()
        # the update d̂ + β(kept − d̂) moves d̂ in no direction that accelerates the tool along
        # the table ("hold"), or only towards 0 there ("decay") ...
        target = d if mode == "hold" else np.zeros(agent.nq)
        assert np.abs(tangent @ np.linalg.solve(mass, kept - target)).max() < 1e-9 * scale
        # ... and what went is a force along the table at the tool, J_tᵀ·f
        removed = r - kept
        force, *_ = np.linalg.lstsq(tangent.T, removed, rcond=None)
        np.testing.assert_allclose(tangent.T @ force, removed, atol=1e-9 * scale)
        assert np.linalg.norm(removed) > 1e-3 * np.linalg.norm(r)  # something did go
        # the whole residual does not read d̂; out of the contact phase neither does this one
        np.testing.assert_array_equal(r, _call(whole, x, torque, 1.0, dq, np.zeros(agent.nq)))
        np.testing.assert_array_equal(_call(sticking, x, torque, 0.0, dq, d),
                                      _call(whole, x, torque, 0.0, dq, d))


@pytest.mark.parametrize("mode", ["hold", "decay"])
def test_a_sliding_tool_keeps_the_whole_residual_and_the_weight_is_gaussian(setup, mode):
    agent, whole, modes = setup
    sticking = modes[mode]
    rng = np.random.default_rng(1)
    x, torque, dq = _sample(agent, rng, 0.1)  # 33 v_s: a circle's speed is 0.1-0.3 m/s
    d = rng.normal(0.0, 3.0, agent.nq)
    np.testing.assert_allclose(_call(sticking, x, torque, 1.0, dq, d),
                               _call(whole, x, torque, 1.0, dq, d), rtol=1e-12, atol=1e-12)
    # at v_t = v_s the weight is e⁻¹
    x, torque, dq = _sample(agent, rng, STICK_SPEED)
    r = _call(whole, x, torque, 1.0, dq, d)
    kept = _call(sticking, x, torque, 1.0, dq, d)
    tangent, mass = _oracle(agent, x[:agent.nq])
    mobility = tangent @ np.linalg.solve(mass, tangent.T)
    explained = r - d if mode == "hold" else r
    friction = np.linalg.solve(mobility, tangent @ np.linalg.solve(mass, explained))
    np.testing.assert_allclose(kept, r - np.exp(-1.0) * tangent.T @ friction, rtol=1e-9,
                               atol=1e-9 * np.abs(r).max())


def test_at_a_singular_pose_the_observer_takes_the_whole_residual(setup):
    agent, whole, modes = setup
    rng = np.random.default_rng(2)
    x = np.zeros(agent.dynamics.nx)  # q = 0: the arm stretched up, the tool cannot move along y
    x[2 * agent.nq:] = 40.0
    tangent, _ = _oracle(agent, x[:agent.nq])
    assert np.linalg.svd(tangent, compute_uv=False).min() < 1e-9
    torque, dq, d = (rng.normal(0.0, 1.0, agent.nq) for _ in range(3))
    for sticking in modes.values():
        for contact in (0.0, 1.0):
            r = _call(whole, x, torque, contact, dq, d)
            assert np.all(np.isfinite(r))
            np.testing.assert_array_equal(_call(sticking, x, torque, contact, dq, d), r)


def test_the_stick_speed_is_refused_by_name_with_its_range():
    for bad in (0.0, -0.01, float("inf"), float("nan"), True, "0.01"):
        with pytest.raises(ValueError, match="^disturbance_stick_speed must be None or finite and > 0 m/s"):
            EstimatorConfig(disturbance_cutoff_hz=2.0, disturbance_stick_speed=bad)
    with pytest.raises(ValueError, match=r"^disturbance_stick_mode must be one of \('hold', 'decay'\), got 'freeze'$"):
        EstimatorConfig(disturbance_cutoff_hz=2.0, disturbance_stick_mode="freeze")


def _stick_slip_mm(stick_speed, mode="hold"):
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force", torque_pid=True, preset="paper")
    estimator = dataclasses.replace(ForceFeedbackMPC.default_estimator,
                                    disturbance_stick_speed=stick_speed, disturbance_stick_mode=mode)
    result = run_episode(env, ForceFeedbackMPC(env, estimator=estimator), seed=400,
                         options={"tilt_deg": 5.0}, max_steps=1500)
    env.close()
    assert result.ok, result.reason
    s = result.series
    hold = (s.time >= 2.0) & (s.time < 3.0)  # the hold before the circle
    offset = s.tool_position[hold, :2] - s.position_reference[hold, :2]
    return 1e3 * np.ptp(offset, axis=0).max()


@pytest.mark.slow
def test_the_decaying_stick_speed_stops_the_stick_and_slip_before_the_circle():
    # a tuning run (+5°, seed 400, PID on): 6.6 mm peak to peak with the whole residual, 1.5 mm
    # with v_s = 3 mm/s, decay (docs/controllers.md)
    whole, decay = _stick_slip_mm(None), _stick_slip_mm(STICK_SPEED, "decay")
    assert whole > 4.0 and decay < 0.4 * whole
