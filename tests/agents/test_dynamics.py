"""The three dynamics models: AD derivatives, the rigid KKT force, the soft force rate."""

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym.agents.dynamics import (
    DynamicsLowPassActuation,
    DynamicsRigidContact,
    DynamicsSoftContact,
)
from fbmpc_gym.robots.iiwa import load_iiwa

DT = 0.003


MODEL_FACTORY = {
    "rigid": lambda sym: DynamicsRigidContact(sym, DT),
    "lowpass": lambda sym: DynamicsLowPassActuation(sym, DT),
    "soft": lambda sym: DynamicsSoftContact(sym, DT),
}


def _random_state(model, dynamics, rng):
    n = model.nq
    q = rng.uniform(-1.5, 1.5, n)
    dq = rng.uniform(-1, 1, n)
    extra = {"classical": [], "torque": rng.uniform(-20, 20, n), "force": rng.uniform(0, 60, 1)}
    x = np.concatenate([q, dq, extra[dynamics.name]])
    u = rng.uniform(-30, 30, n)
    return x, u


def numdiff(fun, x, eps):
    """Central finite-difference Jacobian of ``fun`` at ``x``."""
    base = fun(x)
    jac = np.zeros((base.size, x.size))
    for j in range(x.size):
        step = np.zeros_like(x)
        step[j] = eps
        jac[:, j] = (fun(x + step) - fun(x - step)) / (2 * eps)
    return jac


@pytest.mark.parametrize("kind", sorted(MODEL_FACTORY))
@pytest.mark.parametrize("contact", [0.0, 1.0])
def test_ad_derivatives_match_finite_differences(robot, kind, contact):
    model, sym = robot
    dynamics = MODEL_FACTORY[kind](sym)
    x = ca.SX.sym("x", dynamics.nx)
    u = ca.SX.sym("u", dynamics.nu)
    x_next = dynamics.step(x, u, contact).x_next
    f = ca.Function("f", [x, u], [x_next])
    fx = ca.Function("fx", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u)])
    rng = np.random.default_rng(3)
    eps = np.finfo(float).eps ** (1 / 3)
    for _ in range(5):
        x0, u0 = _random_state(model, dynamics, rng)
        jx, ju = (np.array(m) for m in fx(x0, u0))
        jx_fd = numdiff(lambda z: np.array(f(z, u0)).ravel(), x0, eps)
        ju_fd = numdiff(lambda z: np.array(f(x0, z)).ravel(), u0, eps)
        np.testing.assert_allclose(jx, jx_fd, atol=1e-5 * max(1, abs(jx).max()))
        np.testing.assert_allclose(ju, ju_fd, atol=1e-5 * max(1, abs(ju).max()))


def test_rigid_force_matches_kkt_solve(robot):
    model, sym = robot
    data = model.createData()
    dynamics = DynamicsRigidContact(sym, DT, baumgarte_gain=10.0)
    x = ca.SX.sym("x", dynamics.nx)
    u = ca.SX.sym("u", dynamics.nu)
    out = dynamics.step(x, u, 1.0)
    n = model.nq
    ddq_sym = (out.x_next[n:] - x[n:]) / DT
    f = ca.Function("f", [x, u], [out.force, ddq_sym])
    fid = model.getFrameId("contact")
    rng = np.random.default_rng(5)
    for _ in range(20):
        x0, tau = _random_state(model, dynamics, rng)
        q, dq = x0[:n], x0[n:]
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        h = pin.nonLinearEffects(model, data, q, dq) + model.damping * dq
        jz = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[2]
        pin.forwardKinematics(model, data, q, dq, np.zeros(n))
        drift = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear[2]
        kkt = np.block([[mass, jz[:, None]], [jz[None, :], np.zeros((1, 1))]])
        rhs = np.concatenate([tau - h, [-drift - 10.0 * jz @ dq]])
        solution = np.linalg.solve(kkt, rhs)
        force, ddq = f(x0, tau)
        np.testing.assert_allclose(float(force), -solution[n], rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(np.array(ddq).ravel(), solution[:n], rtol=1e-7, atol=1e-7)


def test_rigid_force_is_zero_without_contact(robot):
    model, sym = robot
    dynamics = DynamicsRigidContact(sym, DT)
    x = ca.SX.sym("x", dynamics.nx)
    u = ca.SX.sym("u", dynamics.nu)
    flag = ca.SX.sym("flag")
    force = ca.Function("force", [x, u, flag], [dynamics.step(x, u, flag).force])
    x0, u0 = _random_state(model, dynamics, np.random.default_rng(0))
    assert float(force(x0, u0, 0.0)) == 0.0
    assert abs(float(force(x0, u0, 1.0))) > 1e-3


def test_soft_force_rate_matches_spring_damper_derivative(robot):
    """Along a simulated trajectory in soft contact, λ̇ of the model is d/dt(−KΔp − Bṗ)."""
    model, sym = robot
    data = model.createData()
    stiffness, damping = 1e3, 1e2
    dynamics = DynamicsSoftContact(sym, DT, stiffness, damping)
    n = model.nq
    x = ca.SX.sym("x", dynamics.nx)
    u = ca.SX.sym("u", dynamics.nu)
    rate = ca.Function("rate", [x, u], [dynamics.step(x, u, 1.0).force_rate])
    fid = model.getFrameId("contact")
    q = load_iiwa().q0.copy()
    dq = np.zeros(n)
    pin.framesForwardKinematics(model, data, q)
    anchor_z = data.oMf[fid].translation[2] + 0.002
    tau = pin.computeGeneralizedGravity(model, data, q) + 3.0
    h = 1e-5

    def force_of(q_, dq_):
        pin.forwardKinematics(model, data, q_, dq_)
        pin.updateFramePlacements(model, data)
        vz = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear[2]
        return -stiffness * (data.oMf[fid].translation[2] - anchor_z) - damping * vz

    def acceleration(q_, dq_):
        lam = force_of(q_, dq_)
        jz = pin.computeFrameJacobian(model, data, q_, fid, pin.LOCAL_WORLD_ALIGNED)[2]
        return pin.aba(model, data, q_, dq_, tau - model.damping * dq_ + jz * lam), lam

    checked = 0
    for step in range(400):
        ddq, lam = acceleration(q, dq)
        if step % 100 == 50:
            # central difference of the force along the exact flow
            q_plus, dq_plus = q + h * dq + 0.5 * h * h * ddq, dq + h * ddq
            q_minus, dq_minus = q - h * dq + 0.5 * h * h * ddq, dq - h * ddq
            numeric_rate = (force_of(q_plus, dq_plus) - force_of(q_minus, dq_minus)) / (2 * h)
            model_rate = float(rate(np.concatenate([q, dq, [lam]]), tau))
            assert model_rate == pytest.approx(numeric_rate, rel=1e-3, abs=1e-2)
            checked += 1
        dq = dq + 1e-4 * ddq
        q = q + 1e-4 * dq
    assert checked == 4


@pytest.mark.parametrize("kind", sorted(MODEL_FACTORY))
def test_bad_parameters_raise(robot, kind):
    _, sym = robot
    with pytest.raises(ValueError, match="dt"):
        MODEL_FACTORY[kind](sym).__class__(sym, 0.0)


def test_lowpass_pole(robot):
    _, sym = robot
    dynamics = DynamicsLowPassActuation(sym, DT, cutoff_frequency=50.0)
    assert dynamics.alpha == pytest.approx(np.exp(-2 * np.pi * 50 * DT))
    assert dynamics.alpha == pytest.approx(0.39, abs=0.01)
