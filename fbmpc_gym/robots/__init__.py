"""Robots: the iiwa 14 (:mod:`~fbmpc_gym.robots.iiwa`), URDF arms of ``example-robot-data``
(:mod:`~fbmpc_gym.robots.urdf`), the registry that names them
(:mod:`~fbmpc_gym.robots.registry`) and the per-joint scaling rule
(:mod:`~fbmpc_gym.robots.scaling`).

``load_robot(name)`` builds any registered arm for both MuJoCo and Pinocchio;
``register_robot(name, entry)`` adds one.
"""

from fbmpc_gym.robots.registry import (
    ERD_ARMATURE_KGM2,
    ROBOTS,
    IiwaArm,
    load_robot,
    register_robot,
    robot_choices,
)
from fbmpc_gym.robots.scaling import (
    REFERENCE_ROBOT,
    per_joint,
    reference_damping,
    reference_joints,
    torque_scale,
    velocity_scale,
)
from fbmpc_gym.robots.urdf import (
    ERD_DISTRIBUTION,
    ERD_VERSION,
    TOOL_DOWN_ROTATION,
    RobotDataError,
    UrdfArm,
    UrdfRobot,
    erd_robots_dir,
    prepare_urdf,
    solve_ik,
)

__all__ = [
    "ERD_ARMATURE_KGM2",
    "ERD_DISTRIBUTION",
    "ERD_VERSION",
    "IiwaArm",
    "REFERENCE_ROBOT",
    "ROBOTS",
    "RobotDataError",
    "TOOL_DOWN_ROTATION",
    "UrdfArm",
    "UrdfRobot",
    "erd_robots_dir",
    "load_robot",
    "per_joint",
    "prepare_urdf",
    "reference_damping",
    "reference_joints",
    "register_robot",
    "robot_choices",
    "solve_ik",
    "torque_scale",
    "velocity_scale",
]
