"""SymbolicRobot (CasADi) against Pinocchio's numeric algorithms at random states."""

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym.agents.symbolic import SymbolicRobot
from fbmpc_gym.robots.iiwa import load_iiwa

N_STATES = 100
TOL = 1e-10


@pytest.fixture(scope="module", params=[("drake", ("A7",)), ("reference", ())], ids=["6dof", "7dof-ref"])
def setup(request):
    variant, locked = request.param
    model = load_iiwa(variant, locked).pinocchio_model()
    sym = SymbolicRobot(model, "contact")
    n = model.nq
    q, dq, ddq, tau = (ca.SX.sym(name, n) for name in ("q", "dq", "ddq", "tau"))
    force = ca.SX.sym("f", 3)
    rotation, position = sym.frame_placement(q)
    linear, angular = sym.frame_velocity(q, dq)
    functions = {
        "placement": ca.Function("placement", [q], [rotation, position]),
        "jacobian": ca.Function("jacobian", [q], [sym.frame_jacobian(q)]),
        "velocity": ca.Function("velocity", [q, dq], [linear, angular]),
        "acceleration": ca.Function("acc", [q, dq, ddq], [sym.frame_classical_acceleration(q, dq, ddq)]),
        "mass": ca.Function("mass", [q], [sym.mass_matrix(q)]),
        "nle": ca.Function("nle", [q, dq], [sym.nonlinear_effects(q, dq)]),
        "gravity": ca.Function("gravity", [q], [sym.gravity_torque(q)]),
        "rnea": ca.Function("rnea", [q, dq, ddq], [sym.rnea(q, dq, ddq)]),
        "fd": ca.Function("fd", [q, dq, tau, force], [sym.forward_dynamics(q, dq, tau, force)]),
        "minv": ca.Function("minv", [q, tau], [sym.inverse_mass_times(q, tau)]),
    }
    rng = np.random.default_rng(42)
    states = [
        (
            rng.uniform(model.lowerPositionLimit, model.upperPositionLimit),
            rng.uniform(-2, 2, n),
            rng.uniform(-5, 5, n),
            rng.uniform(-50, 50, n),
            rng.uniform(-80, 80, 3),
        )
        for _ in range(N_STATES)
    ]
    return model, model.createData(), functions, states


def test_kinematics_match_pinocchio(setup):
    model, data, fns, states = setup
    fid = model.getFrameId("contact")
    for q, dq, ddq, _, _ in states:
        pin.forwardKinematics(model, data, q, dq, ddq)
        pin.updateFramePlacements(model, data)
        rotation, position = fns["placement"](q)
        np.testing.assert_allclose(np.array(position).ravel(), data.oMf[fid].translation, atol=TOL)
        np.testing.assert_allclose(np.array(rotation), data.oMf[fid].rotation, atol=TOL)
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(np.array(fns["jacobian"](q)), jac, atol=TOL)
        pin.forwardKinematics(model, data, q, dq, ddq)
        vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        linear, angular = fns["velocity"](q, dq)
        np.testing.assert_allclose(np.array(linear).ravel(), vel.linear, atol=TOL)
        np.testing.assert_allclose(np.array(angular).ravel(), vel.angular, atol=TOL)
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(np.array(fns["acceleration"](q, dq, ddq)).ravel(), acc.linear, atol=1e-9)


def test_dynamics_match_pinocchio(setup):
    model, data, fns, states = setup
    fid = model.getFrameId("contact")
    damping = model.damping
    for q, dq, ddq, tau, force in states:
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        np.testing.assert_allclose(np.array(fns["mass"](q)), mass, atol=TOL)
        nle = pin.nonLinearEffects(model, data, q, dq) + damping * dq
        np.testing.assert_allclose(np.array(fns["nle"](q, dq)).ravel(), nle, atol=TOL)
        np.testing.assert_allclose(
            np.array(fns["gravity"](q)).ravel(), pin.computeGeneralizedGravity(model, data, q), atol=TOL
        )
        np.testing.assert_allclose(
            np.array(fns["rnea"](q, dq, ddq)).ravel(), pin.rnea(model, data, q, dq, ddq) + damping * dq, atol=1e-9
        )
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
        expected = pin.aba(model, data, q, dq, tau - damping * dq + jac.T @ force)
        np.testing.assert_allclose(np.array(fns["fd"](q, dq, tau, force)).ravel(), expected, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(
            np.array(fns["minv"](q, tau)).ravel(), np.linalg.solve(mass, tau), rtol=1e-10, atol=1e-8
        )


def test_rejects_unknown_frame():
    with pytest.raises(ValueError, match="frame_name"):
        SymbolicRobot(load_iiwa().pinocchio_model(), "no_such_frame")
