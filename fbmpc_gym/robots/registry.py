"""The robot registry: the name of every arm :func:`load_robot` builds.

``load_robot(name)`` returns a robot with the interface of :class:`fbmpc_gym.robots.iiwa.Robot`
(``joint_names``, ``nq``, ``torque_limits``, ``velocity_limits``, ``q0``, ``mujoco_spec()``,
``mujoco_model()``, ``pinocchio_model()``), whatever the arm: ``"iiwa14"`` is the hand-written
MJCF model of :mod:`fbmpc_gym.robots.iiwa`; every other entry is a
:class:`~fbmpc_gym.robots.urdf.UrdfArm`. A user adds an arm by registering one entry
(:func:`register_robot`), no code.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from fbmpc_gym.robots import iiwa as _iiwa
from fbmpc_gym.robots.urdf import UrdfArm, UrdfRobot, build_urdf_robot
from fbmpc_gym.validation import dataclass_from_fields

@dataclasses.dataclass(frozen=True)
class IiwaArm:
    """Registry entry of the hand-written iiwa 14 model (:func:`fbmpc_gym.robots.iiwa.load_iiwa`)."""

    variant: str = "drake"
    """Inertial variant, a key of :data:`fbmpc_gym.robots.iiwa.ROBOT_VARIANTS`."""
    locked_joints: tuple[str, ...] = ("A7",)
    """Joints locked at 0 rad (the paper's setup locks A7)."""
    table_point: tuple[float, float, float] = _iiwa.TABLE_POINT_M
    """Point of the table surface where the reach ends, m (the scene's table point)."""
    plant_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Plant parameters of this arm (see :attr:`UrdfArm.plant_defaults`); the iiwa has the
    presets' values, which are the paper's."""


_UR5_WRIST = "a solid cylinder of radius 0.06 m and length 0.12 m"
ERD_ARMATURE_KGM2 = 0.3
"""Reflected rotor inertia given to every joint of the example-robot-data arms, kg·m² (their
URDFs carry none; a geared joint has it). The same value in the plant and the MPC's model,
which stays exact: a property of the simulated arms, not a controller tuning. Why 0.3:
``docs/robots.md`` (No rotor inertia)."""
_ARMATURE = {"armature": ERD_ARMATURE_KGM2}
_UR3_ARM_SPEED = math.pi
"""UR3 datasheet: 180°/s on the base, shoulder and elbow joints, rad/s."""
_UR3_WRIST_SPEED = 2.0 * math.pi
"""UR3 datasheet: 360°/s on the three wrist joints, rad/s."""
ROBOTS: dict[str, UrdfArm | IiwaArm] = {
    "iiwa14": IiwaArm(),
    "panda": UrdfArm(
        urdf="panda_description/urdf/panda.urdf",
        flange="panda_link8",
        drop=("panda_hand",),
        # 0.53 m rather than 0.65 m: the circle centre at 0.6 m keeps joint 4 off its limit.
        table_point=(0.53, 0.0, 0.01),
        ik_seed=(0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.0),
        # Tool x along −world x with joint 7 mid-range (±2.9 rad): yaw π on the flange.
        tool_yaw=math.pi,
        joint_overrides={"*": _ARMATURE},
        notes="The hand (and its fingers) is removed; the tool sits on the flange link8.",
    ),
    "ur3": UrdfArm(
        urdf="ur_description/urdf/ur3_joint_limited_robot.urdf",
        flange="tool0",
        table_point=(0.33, 0.0, 0.01),
        ik_seed=(0.0, -1.2, 1.6, -1.97, -1.571, 0.0),
        joint_overrides={
            "*": _ARMATURE,
            "shoulder_pan_joint": {"effort": 56.0, "velocity": _UR3_ARM_SPEED},
            "shoulder_lift_joint": {"effort": 56.0, "velocity": _UR3_ARM_SPEED},
            "elbow_joint": {"effort": 28.0, "velocity": _UR3_ARM_SPEED},
            "wrist_1_joint": {"effort": 12.0, "velocity": _UR3_WRIST_SPEED},
            "wrist_2_joint": {"effort": 12.0, "velocity": _UR3_WRIST_SPEED},
            "wrist_3_joint": {"effort": 12.0, "velocity": _UR3_WRIST_SPEED},
        },
        notes="The file carries the UR10's effort limits (330/330/150/54/54/54 N·m) and "
              "velocity limits (2.16/2.16/3.15/3.2/3.2/3.2 rad/s); the UR3 datasheet gives "
              "56/56/28/12/12/12 N·m, 180°/s for the first three joints and 360°/s for the "
              "wrists. The joint-limited file (±π) is used.",
    ),
    "ur5": UrdfArm(
        urdf="ur_description/urdf/ur5_robot.urdf",
        flange="tool0",
        table_point=(0.65, 0.0, 0.01),
        ik_seed=(0.0, -1.0, 1.6, -2.17, -1.571, 0.0),
        joint_overrides={"*": _ARMATURE},
        inertia_overrides={
            "wrist_1_link": {"ixx": 0.0025599, "iyy": 0.0025599, "izz": 0.0021942},
            "wrist_2_link": {"ixx": 0.0025599, "iyy": 0.0025599, "izz": 0.0021942},
            "wrist_3_link": {"ixx": 0.00039459, "iyy": 0.00039459, "izz": 0.00033822},
        },
        notes="The wrist links' inertias are those of a cylinder of radius 0.6 m (0.11 kg·m² "
              f"for a 1.2 kg link); they are replaced by {_UR5_WRIST}, the same masses.",
    ),
    "ur10": UrdfArm(
        urdf="ur_description/urdf/ur10_robot.urdf",
        flange="tool0",
        table_point=(0.65, 0.0, 0.01),
        ik_seed=(0.0, -1.2, 2.0, -2.37, -1.571, 0.0),
        joint_overrides={"*": _ARMATURE},
    ),
    "xarm7": UrdfArm(
        urdf="xarm_description/urdf/xarm7.urdf",
        flange="link_eef",
        table_point=(0.53, 0.0, 0.01),
        ik_seed=(0.0, 0.2, 0.0, 1.2, 0.0, 1.0, 0.0),
        tool_yaw=math.pi,
        joint_overrides={"*": {"friction": 0.0, **_ARMATURE}},
        notes="Joint damping (10/10/5/5/5/2/2 N·m·s/rad) is kept in both models; the dry "
              "friction (1 N·m per joint, MuJoCo frictionloss) is zeroed: it cannot enter the "
              "MPC's smooth dynamics, and the env's actuation model has its own friction.",
    ),
    "z1": UrdfArm(
        urdf="z1_description/urdf/z1.urdf",
        flange="link06",
        drop=("gripperStator",),
        tool_axis=(1.0, 0.0, 0.0),
        flange_offset=(0.051, 0.0, 0.0),
        table_point=(0.33, 0.0, 0.01),
        ik_seed=(0.0, 1.3, -1.2, -1.6, 0.0, 0.0),
        joint_overrides={"*": {"friction": 0.0, **_ARMATURE}},
        notes="The gripper (stator and mover) is removed; the tool mounts where the stator was "
              "(0.051 m along link06's x, the tool axis). Joint damping (1-2 N·m·s/rad) is "
              "kept, the dry friction (1-2 N·m) zeroed as for the xarm7.",
    ),
}
"""Registered robots: name -> entry. Add one with :func:`register_robot`."""


def register_robot(name: str, entry: UrdfArm | Mapping[str, Any], *,
                   replace: bool = False) -> UrdfArm:
    """Register a URDF arm under ``name`` so that ``load_robot(name)`` builds it.

    :param name: registry key (non-empty string).
    :param entry: a :class:`UrdfArm`, or a plain dict of its fields (e.g. read from YAML).
    :param replace: allow replacing an existing entry.
    :return: the registered :class:`UrdfArm`.
    :raises ValueError: for a taken name (unless ``replace``) or a bad entry.
    """
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a non-empty string, got {name!r}")
    if name in ROBOTS and not replace:
        raise ValueError(f"robot {name!r} is already registered (pass replace=True)")
    entry = dataclass_from_fields("entry", entry, UrdfArm)
    ROBOTS[name] = entry
    return entry


def load_robot(name: str = "iiwa14", **iiwa_kwargs: Any) -> _iiwa.Robot | UrdfRobot:
    """Load a registered robot with its polishing tool.

    :param name: a key of :data:`ROBOTS`: ``"iiwa14"`` (default), ``"panda"``, ``"ur3"``,
        ``"ur5"``, ``"ur10"``, ``"xarm7"``, ``"z1"`` or a user-registered arm.
    :param iiwa_kwargs: for ``"iiwa14"`` only, ``variant`` and ``locked_joints`` of
        :func:`fbmpc_gym.robots.iiwa.load_iiwa` (they default to the registry entry's).
    :return: the iiwa's :class:`fbmpc_gym.robots.iiwa.Robot`, or a :class:`UrdfRobot`.
    :raises ValueError: for an unknown name (the message lists the choices).
    :raises RobotDataError: when ``example-robot-data`` is missing (the message names the fix).
    """
    if not isinstance(name, str) or name not in ROBOTS:
        raise ValueError(f"robot must be one of {robot_choices()}, got {name!r}")
    entry = ROBOTS[name]
    if isinstance(entry, IiwaArm):
        kwargs = {"variant": entry.variant, "locked_joints": entry.locked_joints, **iiwa_kwargs}
        robot = _iiwa.load_iiwa(**kwargs)
        return dataclasses.replace(robot, name=name,
                                   table_point=tuple(float(v) for v in entry.table_point))
    if iiwa_kwargs:
        raise TypeError(f"robot {name!r} takes no options, got {sorted(iiwa_kwargs)} "
                        f"(variant and locked_joints are for 'iiwa14')")
    return build_urdf_robot(name, entry)


def robot_choices() -> list[str]:
    """The registered robot names, sorted (for error messages and ``--robots``)."""
    return sorted(ROBOTS)


