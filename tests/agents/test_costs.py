"""The polishing cost residuals over each dynamics model."""

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym.agents.costs import ROTATION_REFERENCE, PolishingStageModel
from fbmpc_gym.agents.dynamics import (
    DynamicsLowPassActuation,
    DynamicsRigidContact,
    DynamicsSoftContact,
)
from fbmpc_gym.robots.iiwa import load_iiwa

DT = 0.003


@pytest.mark.parametrize(
    "cls,extra", [(DynamicsRigidContact, 0), (DynamicsLowPassActuation, 6), (DynamicsSoftContact, 1)]
)
def test_residual_blocks_follow_the_weights(robot, cls, extra):
    model, sym = robot
    stage = PolishingStageModel(cls(sym, DT))
    layout = stage.layout
    assert layout["w_extra"].stop - layout["w_extra"].start == extra
    x = ca.SX.sym("x", stage.nx)
    u = ca.SX.sym("u", stage.nu)
    p = ca.SX.sym("p", stage.n_params)
    running = ca.Function("r", [x, u, p], [stage.running_residual(x, u, p)])
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, 6)
    x0 = np.concatenate([q, np.zeros(6), np.full(stage.nx - 12, 7.0)])
    u0 = rng.uniform(-5, 5, 6)
    params = np.zeros(stage.n_params)
    params[layout["q_ref"]] = q + 0.1
    params[layout["w_posture"]] = 2.0
    residual = np.array(running(x0, u0, params)).ravel()
    # only the posture block is weighted: r = 2 * (q - q_ref) = -0.2 per joint
    np.testing.assert_allclose(residual[:6], -0.2)
    np.testing.assert_allclose(residual[6:], 0.0)
    # translation block alone: p(q) - p_ref with unit weights on x and y only
    params[layout["w_posture"]] = 0.0
    params[layout["w_translation"]] = [1.0, 1.0, 0.0]
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    position = data.oMf[model.getFrameId("contact")].translation
    params[layout["p_ref"]] = position + [0.01, -0.02, 0.5]
    residual = np.array(running(x0, u0, params)).ravel()
    np.testing.assert_allclose(residual[12:15], [-0.01, 0.02, 0.0], atol=1e-12)
    assert np.count_nonzero(np.abs(residual) > 1e-12) == 2


def test_rotation_residual_vanishes_at_reference_and_grows_with_error(robot):
    model, sym = robot
    stage = PolishingStageModel(DynamicsSoftContact(sym, DT))
    x = ca.SX.sym("x", stage.nx)
    p = ca.SX.sym("p", stage.n_params)
    terminal = ca.Function("rN", [x, p], [stage.terminal_residual(x, p)])
    layout = stage.layout
    params = np.zeros(stage.n_params)
    params[layout["w_rotation"]] = 1.0
    data = model.createData()
    fid = model.getFrameId("contact")
    rng = np.random.default_rng(1)
    for k in range(200):
        # the fixed tool-down reference, then references the agent's reach moves
        reference = ROTATION_REFERENCE if k < 100 else pin.exp3(rng.normal(0, 0.5, 3))
        params[layout["R_ref"]] = reference.flatten(order="F")
        q = load_iiwa().q0 + rng.normal(0, 0.3, 6)
        pin.framesForwardKinematics(model, data, q)
        angle = np.linalg.norm(pin.log3(reference.T @ data.oMf[fid].rotation))
        norm = np.linalg.norm(np.array(terminal(np.concatenate([q, np.zeros(7)]), params)))
        # vee(R̄ᵀR − RᵀR̄)/2 has norm sin(angle)
        assert norm == pytest.approx(np.sin(angle), abs=1e-9)
        if k in (0, 150):
            pin.framesForwardKinematics(model, data, q)
            params[layout["R_ref"]] = data.oMf[fid].rotation.flatten(order="F")
            at_reference = np.array(terminal(np.concatenate([q, np.zeros(7)]), params))
            assert np.linalg.norm(at_reference) < 1e-12


def test_soft_extra_term_is_the_force_rate(robot):
    model, sym = robot
    dynamics = DynamicsSoftContact(sym, DT)
    stage = PolishingStageModel(dynamics)
    x = ca.SX.sym("x", stage.nx)
    u = ca.SX.sym("u", stage.nu)
    p = ca.SX.sym("p", stage.n_params)
    layout = stage.layout
    residual = ca.Function("r", [x, u, p], [stage.running_residual(x, u, p)[-1]])
    rate = ca.Function("rate", [x, u], [dynamics.step(x, u, 1.0).force_rate])
    x0 = np.concatenate([load_iiwa().q0, np.full(6, 0.1), [30.0]])
    u0 = np.full(6, 4.0)
    params = np.zeros(stage.n_params)
    params[layout["contact_active"]] = 1.0
    params[layout["w_extra"]] = 3.0
    assert float(residual(x0, u0, params)) == pytest.approx(3.0 * float(rate(x0, u0)))
