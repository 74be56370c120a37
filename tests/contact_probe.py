"""Test helpers: put the tool on the table and push with a known force (MuJoCo level).

The probe bypasses the env's actuation model: it writes joint torques into ``qfrc_applied``
(gravity compensation + a Cartesian PD in the table's tangent plane and in orientation + a
known push along −n), so that the table's normal force at equilibrium is the push.
"""

from __future__ import annotations

import mujoco
import numpy as np

from fbmpc_gym.envs.scene import ContactParams, Scene, build_scene, set_table_tilt, table_normal
from fbmpc_gym.robots.iiwa import load_iiwa

R_DOWN = np.diag([-1.0, 1.0, -1.0])  # tool z down, rpy (π, 0, π)


def orientation_error(R: np.ndarray) -> np.ndarray:
    return 0.5 * sum(np.cross(R[:, i], R_DOWN[:, i]) for i in range(3))


def inverse_kinematics(scene: Scene, target: np.ndarray, q_init: np.ndarray) -> np.ndarray:
    """Joint angles (rad) putting the contact frame at ``target`` (m) with the tool pointing down."""
    m = scene.model
    d = mujoco.MjData(m)
    nq = scene.robot.nq
    q = q_init.copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(200):
        d.qpos[:nq] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        e = np.concatenate([
            target - d.site_xpos[scene.contact_site],
            orientation_error(d.site_xmat[scene.contact_site].reshape(3, 3)),
        ])
        mujoco.mj_jacSite(m, d, jp, jr, scene.contact_site)
        J = np.vstack([jp, jr])[:, :nq]
        step = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
        step *= min(1.0, 0.1 / max(np.linalg.norm(step), 1e-12))
        q = np.clip(q + step, m.jnt_range[:nq, 0] + 0.05, m.jnt_range[:nq, 1] - 0.05)
    return q


class Probe:
    """A scene with the tool touching the table, driven through ``qfrc_applied``."""

    def __init__(self, contact: str = "viscoelastic", tilt_deg: float = 0.0,
                 params: ContactParams | None = None) -> None:
        self.robot = load_iiwa()
        self.scene = build_scene(self.robot, contact, params)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        theta = np.deg2rad(tilt_deg)
        set_table_tilt(self.scene, theta)
        self.normal = table_normal(theta)
        self.surface_point = self.scene.table_point + 0.015 * self.normal  # contact frame
        q = inverse_kinematics(self.scene, self.surface_point + 0.002 * self.normal, self.robot.q0)
        self.data.qpos[: self.robot.nq] = q
        mujoco.mj_forward(self.model, self.data)
        self.push = 0.0
        self.target = self.surface_point.copy()
        self.velocity = np.zeros(3)
        self.time = 0.0
        self._jp = np.zeros((3, self.model.nv))
        self._jr = np.zeros((3, self.model.nv))

    def control(self) -> None:
        m, d, nq, n = self.model, self.data, self.robot.nq, self.normal
        site = self.scene.contact_site
        mujoco.mj_jacSite(m, d, self._jp, self._jr, site)
        p = d.site_xpos[site]
        e = self.target + self.velocity * self.time - p
        e -= n * (n @ e)
        ev = self.velocity - self._jp @ d.qvel
        ev -= n * (n @ ev)
        force = 3000.0 * e + 100.0 * ev - self.push * n
        torque = 100.0 * orientation_error(d.site_xmat[site].reshape(3, 3)) - 5.0 * (self._jr @ d.qvel)
        tau = self._jp.T @ force + self._jr.T @ torque
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[:nq] = d.qfrc_bias[:nq] + tau[:nq] - 2.0 * d.qvel[:nq]

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.control()
            mujoco.mj_step(self.model, self.data)
            self.time += self.model.opt.timestep

    def native_penetration(self) -> float:
        """Depth of the deepest MuJoCo contact (for the compliant tip: the ball into the
        table, without the foam's compression), m; 0 without contact."""
        return max([-float(self.data.contact[i].dist) for i in range(self.data.ncon)] or [0.0])

    def penetration(self) -> float:
        """Depth of the nominal ball below the table surface along n, m."""
        return float(self.normal @ (self.surface_point - self.data.site_xpos[self.scene.contact_site]))
