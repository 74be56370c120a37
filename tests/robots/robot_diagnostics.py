"""Diagnostics of a registered arm, for the tests: how well its MuJoCo and Pinocchio models
agree (:func:`model_agreement`), and the joint loads of the polishing circle
(:func:`circle_loads`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin

from fbmpc_gym.robots.iiwa import CONTACT_FRAME
from fbmpc_gym.robots.urdf import TOOL_DOWN_ROTATION, solve_ik

def model_agreement(robot: Any, n_states: int = 100, seed: int = 0) -> dict[str, float]:
    """Largest MuJoCo-Pinocchio differences of a robot's two models at random states.

    States: q uniform within the joint limits (rad), dq uniform in [−2, 2] rad/s. Compared:
    ``"M"`` the mass matrix (kg·m²), ``"h"`` the bias forces C(q, dq)dq + g(q) + damping·dq
    (N·m), ``"pos"`` (m) and ``"rot"`` the contact frame's pose, ``"J"`` its world-aligned
    Jacobian. Run it on a newly registered arm: all five should be around 1e-13.

    :param robot: any robot of :func:`load_robot`.
    :return: the maximum absolute difference per quantity.
    """
    m = robot.mujoco_model()
    d = mujoco.MjData(m)
    pm = robot.pinocchio_model()
    pd = pm.createData()
    frame = pm.getFrameId(CONTACT_FRAME)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, CONTACT_FRAME)
    rng = np.random.default_rng(seed)
    full = np.zeros((m.nv, m.nv))
    jac = np.zeros((6, m.nv))
    worst = dict.fromkeys(("M", "h", "pos", "rot", "J"), 0.0)
    for _ in range(n_states):
        q = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
        dq = rng.uniform(-2.0, 2.0, size=m.nv)
        d.qpos[:], d.qvel[:] = q, dq
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], site)
        mass = pin.crba(pm, pd, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        # qfrc_passive holds −damping·dq; Pinocchio's RNEA has no damping.
        bias = pin.rnea(pm, pd, q, dq, np.zeros(pm.nv)) + pm.damping * dq
        pin.framesForwardKinematics(pm, pd, q)
        placement = pd.oMf[frame]
        J = pin.computeFrameJacobian(pm, pd, q, frame, pin.LOCAL_WORLD_ALIGNED)
        for key, err in (("M", full - mass), ("h", d.qfrc_bias - d.qfrc_passive - bias),
                         ("pos", d.site_xpos[site] - placement.translation),
                         ("rot", d.site_xmat[site].reshape(3, 3) - placement.rotation),
                         ("J", jac - J)):
            worst[key] = max(worst[key], float(np.abs(err).max()))
    return worst


@dataclasses.dataclass(frozen=True)
class CircleLoads:
    """Joint torques needed to polish along a circle, relative to the torque limits."""

    static_ratio: float
    """max over the circle and the joints of |g(q) + Jᵀf| / τ_max (gravity and the contact
    force f only)."""
    dynamic_ratio: float
    """The same with the motion: |RNEA(q, dq, ddq) + damping·dq + Jᵀf| / τ_max."""
    worst_joint: str
    """Joint of ``static_ratio``."""
    limit_margin: float
    """Smallest distance of any joint to its position limit along the circle, rad."""
    path: np.ndarray
    """Configurations along the circle (rad), shape (n_points, nq)."""


def circle_loads(
    robot: Any,
    centre: Sequence[float],
    radius: float,
    normal_force: float,
    friction_force: float,
    angular_speed: float,
    n_points: int = 72,
) -> CircleLoads:
    """Torques to draw a circle with the tool pressed on a horizontal table.

    The contact frame follows p(a) = centre − radius·(cos a, sin a, 0), counter-clockwise at
    ``angular_speed`` (rad/s), with the tool down (:data:`TOOL_DOWN_ROTATION`); each point is
    solved by :func:`solve_ik` from the previous one (the first from ``robot.q0``). The robot
    pushes ``normal_force`` (N) down and ``friction_force`` (N) along the motion (it must
    overcome the sliding friction). Joint velocities and accelerations are central
    differences along the closed path.

    :param robot: any robot of :func:`load_robot`.
    :param centre: circle centre, contact-frame position (world, m).
    :param radius: circle radius, m.
    """
    model = robot.pinocchio_model()
    data = model.createData()
    frame = model.getFrameId(CONTACT_FRAME)
    centre = np.asarray(centre, dtype=float)
    angles = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    q = np.asarray(robot.q0, dtype=float)
    path = []
    for a in angles:
        p = centre - radius * np.array([np.cos(a), np.sin(a), 0.0])
        q = solve_ik(model, CONTACT_FRAME, p, TOOL_DOWN_ROTATION, q)
        path.append(q)
    path = np.array(path)
    dt = (angles[1] - angles[0]) / angular_speed
    dq = (np.roll(path, -1, 0) - np.roll(path, 1, 0)) / (2 * dt)
    ddq = (np.roll(path, -1, 0) - 2 * path + np.roll(path, 1, 0)) / dt**2
    limits = np.asarray(model.effortLimit)
    static, dynamic = np.zeros_like(path), np.zeros_like(path)
    for k, a in enumerate(angles):
        direction = np.array([np.sin(a), -np.cos(a), 0.0])
        force = friction_force * direction - np.array([0.0, 0.0, normal_force])
        pin.computeJointJacobians(model, data, path[k])
        pin.framesForwardKinematics(model, data, path[k])
        J = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        contact = J.T @ force
        g = pin.computeGeneralizedGravity(model, data, path[k])
        static[k] = np.abs(g + contact) / limits
        tau = pin.rnea(model, data, path[k], dq[k], ddq[k]) + model.damping * dq[k]
        dynamic[k] = np.abs(tau + contact) / limits
    worst = int(np.argmax(static.max(axis=0)))
    margin = np.minimum(path - model.lowerPositionLimit, model.upperPositionLimit - path)
    return CircleLoads(
        static_ratio=float(static.max()),
        dynamic_ratio=float(dynamic.max()),
        worst_joint=str(model.names[worst + 1]),
        limit_margin=float(margin.min()),
        path=path,
    )


