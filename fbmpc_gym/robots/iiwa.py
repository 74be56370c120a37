"""One robot description, loaded for both the simulator (MuJoCo) and the controllers (Pinocchio).

The robot is the KUKA LBR iiwa 14 R820 of ``assets/iiwa14.xml`` (Drake's published inertial
and kinematic numbers) with a polishing tool: a force/torque sensor site ``ft_sensor`` at the
flange and a ball tip whose centre is the ``contact`` frame. Both models are built from that
one file, so that the MPC's model and the simulated plant share their kinematics and inertias;
``tests/robots/test_iiwa.py`` checks M(q), h(q, dq), the contact-frame pose and its Jacobian agree.

Variants (``load_iiwa(variant=...)``):

========================  =================================================================
``"drake"`` (default)     Drake's iiwa14 link masses 5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2 kg.
``"reference"``           the paper's reference implementation's lighter arm: link masses
                          3.95, 4.50, 2.46, 2.61, 3.41, 3.39, 0.35 kg; each link's rotational
                          inertia is scaled by its mass ratio (centres of mass unchanged),
                          since only the masses are published.
========================  =================================================================
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from typing import Literal, Sequence

import mujoco
import numpy as np
import pinocchio as pin

__all__ = [
    "ROBOT_VARIANTS",
    "Robot",
    "load_iiwa",
]

ALL_JOINTS: tuple[str, ...] = ("A1", "A2", "A3", "A4", "A5", "A6", "A7")
LINK_BODIES: tuple[str, ...] = tuple(f"iiwa_link_{i}" for i in range(1, 8))
TORQUE_LIMITS_NM: tuple[float, ...] = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)
VELOCITY_LIMITS_RAD_S: tuple[float, ...] = (1.48, 1.48, 1.75, 1.31, 2.27, 2.36, 2.36)
# q0 of the paper's reference setup for A1..A6; A7 (locked by default) rests at 0.
DEFAULT_Q0_RAD: tuple[float, ...] = (0.0, np.pi / 3, 0.0, -1.13446, 0.2, np.pi / 4, 0.0)

ROBOT_VARIANTS: dict[str, tuple[float, ...] | None] = {
    "drake": None,
    "reference": (3.95, 4.50, 2.46, 2.61, 3.41, 3.39, 0.35),
}

CONTACT_FRAME = "contact"
FT_SENSOR_SITE = "ft_sensor"
TOOL_BODY = "tool"
TIP_GEOM = "tool_tip"
TIP_RADIUS_M = 0.015
TABLE_POINT_M: tuple[float, float, float] = (0.65, 0.0, 0.01)
"""The iiwa's table point, m (world): where the scene places the table surface, the tilt axis
passes through and the reach ends (the paper's setup)."""


def _asset_path(name: str) -> str:
    return str(resources.files("fbmpc_gym") / "assets" / name)


@dataclasses.dataclass(frozen=True)
class Robot:
    """The robot as the library uses it: joint set, limits, and builders for both models.

    Build it with :func:`load_robot`. The MuJoCo and Pinocchio models it returns have the
    same active joints in the same order (``joint_names``), so a configuration vector ``q``
    (rad) of length ``nq`` means the same thing in both.
    """

    variant: str
    """Inertial variant, a key of :data:`ROBOT_VARIANTS`."""
    joint_names: tuple[str, ...]
    """Active (unlocked) joints, in kinematic order."""
    locked_joints: tuple[str, ...]
    """Joints fixed at 0 rad in both models."""
    mjcf_path: str
    """Path of the robot-only MJCF file both models are built from."""
    table_point: tuple[float, float, float] = TABLE_POINT_M
    """Point of the table surface where the reach ends (world, m): the scene's table point."""
    name: str = "iiwa14"
    """Registry name (:data:`fbmpc_gym.robots.ROBOTS`)."""

    @property
    def nq(self) -> int:
        """Number of active joints."""
        return len(self.joint_names)

    def _active_index(self) -> list[int]:
        return [ALL_JOINTS.index(j) for j in self.joint_names]

    @property
    def torque_limits(self) -> np.ndarray:
        """Per-joint torque limits (N·m), shape (nq,)."""
        return np.array(TORQUE_LIMITS_NM)[self._active_index()]

    @property
    def velocity_limits(self) -> np.ndarray:
        """Per-joint velocity limits (rad/s), shape (nq,)."""
        return np.array(VELOCITY_LIMITS_RAD_S)[self._active_index()]

    @property
    def q0(self) -> np.ndarray:
        """Default initial configuration (rad), shape (nq,)."""
        return np.array(DEFAULT_Q0_RAD)[self._active_index()]

    def mujoco_spec(self) -> mujoco.MjSpec:
        """The robot-only MJCF as an editable ``mujoco.MjSpec``, variant and locks applied.

        Locked joints are deleted (their child body is then welded at joint angle 0), and
        their motors with them. The scene builder adds the table, lights and contact model.
        """
        spec = mujoco.MjSpec.from_file(self.mjcf_path)
        masses = ROBOT_VARIANTS[self.variant]
        if masses is not None:
            for body_name, mass in zip(LINK_BODIES, masses):
                body = spec.body(body_name)
                ratio = mass / body.mass
                body.mass = mass
                body.fullinertia = np.asarray(body.fullinertia) * ratio
        for joint_name in self.locked_joints:
            spec.delete(spec.actuator(joint_name))
            spec.delete(spec.joint(joint_name))
        return spec

    def mujoco_model(self) -> mujoco.MjModel:
        """A compiled MuJoCo model of the robot alone (no table), for checks and references."""
        return self.mujoco_spec().compile()

    def pinocchio_model(self) -> pin.Model:
        """The Pinocchio model of the robot, with the same variant and locked joints.

        Joints are locked with ``pin.buildReducedModel`` on the full model (removing a joint
        from the file first misplaces nested frames in Pinocchio's MJCF parser). Joint damping
        (N·m·s/rad) is in ``model.damping``; Pinocchio's ABA/RNEA ignore it, so a controller
        must add ``-damping * dq`` itself.
        """
        full = pin.buildModelFromMJCF(self.mjcf_path)
        masses = ROBOT_VARIANTS[self.variant]
        if masses is not None:
            for body_name, mass in zip(LINK_BODIES, masses):
                joint_id = full.getJointId(ALL_JOINTS[LINK_BODIES.index(body_name)])
                old = full.inertias[joint_id]
                # The tool body is merged into link 7 by the parser: scale only the link's share.
                if body_name == "iiwa_link_7":
                    old = self._link7_own_inertia(full)
                    tool = self._tool_inertia_in_link7()
                    new = pin.Inertia(mass, old.lever, old.inertia * (mass / old.mass)) + tool
                else:
                    new = pin.Inertia(mass, old.lever, old.inertia * (mass / old.mass))
                full.inertias[joint_id] = new
        if not self.locked_joints:
            return full
        lock_ids = [full.getJointId(j) for j in self.locked_joints]
        return pin.buildReducedModel(full, lock_ids, pin.neutral(full))

    def _tool_inertia_in_link7(self) -> pin.Inertia:
        spec = mujoco.MjSpec.from_file(self.mjcf_path)
        tool = spec.body(TOOL_BODY)
        inertia = np.zeros((3, 3))
        full_inertia = np.asarray(tool.fullinertia)
        inertia[np.diag_indices(3)] = full_inertia[:3]
        inertia[0, 1] = inertia[1, 0] = full_inertia[3]
        inertia[0, 2] = inertia[2, 0] = full_inertia[4]
        inertia[1, 2] = inertia[2, 1] = full_inertia[5]
        placement = pin.SE3(np.eye(3), np.asarray(tool.pos, dtype=float))
        return placement.act(pin.Inertia(tool.mass, np.asarray(tool.ipos, dtype=float), inertia))

    def _link7_own_inertia(self, full: pin.Model) -> pin.Inertia:
        joint_id = full.getJointId("A7")
        merged = full.inertias[joint_id]
        tool = self._tool_inertia_in_link7()
        mass, com, inertia = remove_rigid_part(merged.mass, merged.lever, merged.inertia,
                                               tool.mass, tool.lever, tool.inertia)
        return pin.Inertia(mass, com, inertia)


def parallel_axis_term(mass: float, offset: np.ndarray) -> np.ndarray:
    """What a point mass ``mass`` (kg) at ``offset`` (m, 3,) adds to an inertia about the
    origin (kg·m², 3×3): m·(|r|²·I − r·rᵀ), Steiner's parallel-axis theorem."""
    return mass * (offset @ offset * np.eye(3) - np.outer(offset, offset))


def remove_rigid_part(
    mass: float, com: np.ndarray, inertia: np.ndarray,
    part_mass: float, part_com: np.ndarray, part_inertia: np.ndarray,
) -> tuple[float, np.ndarray, np.ndarray]:
    """A rigid body with one of its parts taken out, so that remainder + part = the body.

    :param mass: the whole body's mass, kg.
    :param com: its centre of mass, m, shape (3,), in the body frame.
    :param inertia: its inertia about ``com``, kg·m², shape (3, 3).
    :param part_mass: the part's mass, kg (less than ``mass``).
    :param part_com: the part's centre of mass, m, (3,), same frame.
    :param part_inertia: the part's inertia about ``part_com``, kg·m², (3, 3).
    :return: the remainder's mass (kg), centre of mass (m, (3,)) and inertia about that centre
        (kg·m², (3, 3)). Both inertias are carried to the frame origin, subtracted there and
        carried back; the scene (splitting the compliant tip off the tool) and the Pinocchio
        model (splitting the tool off link 7) use this one computation.
    """
    rest_mass = mass - part_mass
    rest_com = (mass * com - part_mass * part_com) / rest_mass
    rest_at_origin = (inertia + parallel_axis_term(mass, com) - part_inertia
                      - parallel_axis_term(part_mass, part_com))
    return rest_mass, rest_com, rest_at_origin - parallel_axis_term(rest_mass, rest_com)


def load_iiwa(
    variant: Literal["drake", "reference"] | str = "drake",
    locked_joints: Sequence[str] = ("A7",),
) -> Robot:
    """Load the iiwa 14 with its polishing tool.

    :param variant: inertial variant, one of :data:`ROBOT_VARIANTS` (``"drake"`` or
        ``"reference"``).
    :param locked_joints: joints held at 0 rad, a subset of ``("A1", ..., "A7")``. The paper's
        reference setup locks ``("A7",)`` (6 controlled joints); ``()`` gives all 7.
    :return: a :class:`Robot`.
    :raises ValueError: for an unknown variant or joint name.
    """
    if variant not in ROBOT_VARIANTS:
        raise ValueError(
            f"variant must be one of {sorted(ROBOT_VARIANTS)}, got {variant!r}"
        )
    if isinstance(locked_joints, str):
        raise TypeError(
            f"locked_joints must be a sequence of joint names such as ('A7',), got the string "
            f"{locked_joints!r}"
        )
    locked = tuple(locked_joints)
    unknown = [j for j in locked if j not in ALL_JOINTS]
    if unknown:
        raise ValueError(f"locked_joints must be names among {ALL_JOINTS}, got unknown {unknown}")
    if len(set(locked)) != len(locked):
        raise ValueError(f"locked_joints has duplicates: {locked}")
    active = tuple(j for j in ALL_JOINTS if j not in locked)
    if not active:
        raise ValueError("locked_joints must leave at least one joint active")
    return Robot(
        variant=variant,
        joint_names=active,
        locked_joints=locked,
        mjcf_path=_asset_path("iiwa14.xml"),
    )
