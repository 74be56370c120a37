"""Non-learned baselines: Cartesian impedance control with a normal force feed-forward.

:class:`ImpedanceController` is indirect force control (paper §II-A): a spring-damper pulls
the contact frame towards p̄(t) and the tool axis towards the downward orientation, gravity
is compensated, and from the contact phase on the normal stiffness is dropped and the
reference force λ̄(t) is commanded open loop along −z (the nominal table normal):

    F = Kp (p̄ − p) + Kd (ṗ̄ − ṗ) − λ̄(t)·e_z          (N, world, force of the tool on the table)
    M = −Kr·vee(R̄ᵀR − RᵀR̄)/2 − Dr·ω                  (N·m, world)
    tau = g(q) + Jᵀ (F, M) − D_joint·dq               (N·m)

It measures only q and dq, so it runs on every state variant. Without force feedback, its
force error is whatever the unmodelled friction, actuation bias and tilt leave.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

from fbmpc_gym.agents.costs import ROTATION_REFERENCE
from fbmpc_gym.agents.policy import BatchedPolicy
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.robot import Robot

__all__ = ["ImpedanceGains", "ImpedanceController"]


@dataclasses.dataclass(frozen=True)
class ImpedanceGains:
    """Gains of the Cartesian impedance baseline (SI units)."""

    stiffness_xy: float = 2000.0
    """Translational stiffness along world x and y, N/m."""
    stiffness_z_free: float = 2000.0
    """Stiffness along z before contact (reach and approach), N/m."""
    damping_xy: float = 80.0
    """Translational damping along x and y, N·s/m."""
    damping_z: float = 80.0
    """Damping along z (also in contact, where it damps the force), N·s/m."""
    rotational_stiffness: float = 60.0
    """Orientation stiffness, N·m/rad."""
    rotational_damping: float = 4.0
    """Orientation damping, N·m·s/rad."""
    joint_damping: float = 0.5
    """Extra joint-space damping, N·m·s/rad."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{field.name} must be finite and >= 0, got {value}")


class ImpedanceController(BatchedPolicy):
    """Cartesian impedance with force feed-forward, as a policy with the agents' API.

    :param env: a polishing env (robot, task and torque limits are read from
        ``env.unwrapped``), or None with ``robot`` and ``task``.
    :param gains: the impedance gains.
    """

    def __init__(
        self,
        env: Any = None,
        *,
        robot: Robot | None = None,
        task: PolishingTask | None = None,
        torque_limits: np.ndarray | None = None,
        gains: ImpedanceGains | None = None,
    ) -> None:
        if env is not None:
            base = env.unwrapped
            robot, task, torque_limits = base.robot, base.task, base.torque_limits
        if robot is None or task is None:
            raise ValueError("pass an env, or both robot and task")
        self.robot = robot
        self.task = task
        self.gains = gains if gains is not None else ImpedanceGains()
        if not isinstance(self.gains, ImpedanceGains):
            raise TypeError(f"gains must be an ImpedanceGains, got {type(self.gains).__name__}")
        self.model = robot.pinocchio_model()
        self.data = self.model.createData()
        self.frame_id = self.model.getFrameId("contact")
        self.nq = self.model.nq
        self.torque_limits = (
            robot.torque_limits if torque_limits is None else np.asarray(torque_limits, float)
        )

    def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        q, dq = obs["q"][i], obs["dq"][i]
        t = float(obs["time"][i][0])
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            return np.zeros(self.nq)
        return self.torque(q, dq, t)

    def torque(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """The commanded joint torque (N·m, (nq,)) at state (q rad, dq rad/s) and time t (s)."""
        model, data, g = self.model, self.data, self.gains
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        jacobian = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        placement = data.oMf[self.frame_id]
        twist = jacobian @ dq
        in_contact = self.task.in_contact_phase(t)
        stiffness = np.array(
            [g.stiffness_xy, g.stiffness_xy, 0.0 if in_contact else g.stiffness_z_free]
        )
        damping = np.array([g.damping_xy, g.damping_xy, g.damping_z])
        position_error = self.task.position_reference(t) - placement.translation
        velocity_error = self.task.velocity_reference(t) - twist[:3]
        force = stiffness * position_error + damping * velocity_error
        force[2] -= self.task.force_reference(t)
        rotation = placement.rotation
        error = ROTATION_REFERENCE.T @ rotation - rotation.T @ ROTATION_REFERENCE
        rotation_error = rotation @ (0.5 * np.array([error[2, 1], error[0, 2], error[1, 0]]))
        moment = -g.rotational_stiffness * rotation_error - g.rotational_damping * twist[3:]
        tau = (
            pin.computeGeneralizedGravity(model, data, q)
            + jacobian.T @ np.concatenate([force, moment])
            - g.joint_damping * dq
        )
        return np.clip(tau, -self.torque_limits, self.torque_limits)
