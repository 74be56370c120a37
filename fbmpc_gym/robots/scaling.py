"""Scaling per joint: the one rule that carries the iiwa's per-joint numbers (the paper's noise,
the controllers' tuned weights and gains) to any arm."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from fbmpc_gym.robots import iiwa as _iiwa

REFERENCE_ROBOT = "iiwa14"
"""The arm whose per-joint numbers (the paper's noise, the controllers' tuned weights and
gains) are the reference that :func:`torque_scale` carries to the other arms."""


def reference_joints(robot: Any) -> tuple[int, ...]:
    """For each joint of ``robot``, the index of its reference joint in the iiwa's A1..A7.

    The iiwa's joints are their own reference (by name, so a locked joint changes nothing).
    Joint i of any other arm has the iiwa's i-th joint as reference (the seventh for joints
    past it): arms are serial chains shoulder first, so the same place in the chain carries
    about the same share of the load.
    """
    names = tuple(robot.joint_names)
    if getattr(robot, "name", None) == REFERENCE_ROBOT and set(names) <= set(_iiwa.ALL_JOINTS):
        return tuple(_iiwa.ALL_JOINTS.index(j) for j in names)
    last = len(_iiwa.ALL_JOINTS) - 1
    return tuple(min(i, last) for i in range(len(names)))


def torque_scale(robot: Any) -> np.ndarray:
    """The rule that sizes every per-joint torque quantity of an arm: s_i = τmax_i / τmax_ref(i),
    its joint's torque limit over its reference joint's (:func:`reference_joints`), shape (nq,).

    Exactly 1 on the iiwa, so that its numbers are unchanged. Used by the env (the actuation
    noise, N·m: σ_i = σ_ref(i)·s_i) and by every controller: the MPCs weigh their torque
    residuals (N·m) by 1/s_i, so a torque costs the same as the same fraction of the limit on
    the iiwa, and the impedance baseline multiplies its joint-space stiffness and damping
    (N·m/rad, N·m·s/rad) by s_i. Dimensionless gains (the torque PID's) and task-space ones
    (N/m, N, the Cartesian weights) are the same on every arm.
    """
    reference = np.asarray(_iiwa.TORQUE_LIMITS_NM)[list(reference_joints(robot))]
    return np.asarray(robot.torque_limits, dtype=float) / reference


def velocity_scale(robot: Any) -> np.ndarray:
    """The same rule for joint velocities: v_i = dq_max_i / dq_max_ref(i), the joint's velocity
    limit over its reference joint's (:func:`reference_joints`), shape (nq,).

    Exactly 1 on the iiwa. The MPCs weigh their joint-velocity regularisation (rad/s) by 1/v_i,
    so that a joint velocity costs what the same fraction of its limit costs on the iiwa; as
    for torques, a weight tuned on the iiwa then means the same on a faster arm.
    """
    reference = np.asarray(_iiwa.VELOCITY_LIMITS_RAD_S)[list(reference_joints(robot))]
    return np.asarray(robot.velocity_limits, dtype=float) / reference


@functools.lru_cache(maxsize=1)
def _reference_joint_damping() -> tuple[float, ...]:
    return tuple(float(v) for v in
                 _iiwa.load_iiwa(locked_joints=()).pinocchio_model().damping)


def reference_damping(robot: Any) -> np.ndarray:
    """The viscous joint damping (N·m·s/rad) of each joint's reference joint on the iiwa, the
    arm the controllers were tuned on (:func:`reference_joints`), shape (nq,)."""
    return np.asarray(_reference_joint_damping())[list(reference_joints(robot))]


def per_joint(robot: Any, name: str, value: Any) -> np.ndarray:
    """A per-joint setting of ``robot`` as an array (nq,): ``value`` is one number (every
    joint), one number per joint of the arm (``robot.nq``), or one per reference joint
    (the iiwa's 7, A1..A7: joint i takes its reference joint's entry, :func:`reference_joints`).

    :raises ValueError: naming ``name``, the sizes allowed and the arm's joints.
    """
    arr = np.asarray(value, dtype=float)
    nq = len(robot.joint_names)
    if arr.ndim == 0:
        return np.full(nq, float(arr))
    n_ref = len(_iiwa.ALL_JOINTS)
    if arr.ndim == 1 and arr.size == n_ref:
        return arr[list(reference_joints(robot))]
    if arr.ndim == 1 and arr.size == nq:
        return arr.copy()
    raise ValueError(
        f"{name} must be one number, {nq} numbers (the joints {list(robot.joint_names)} of "
        f"robot {getattr(robot, 'name', '?')!r}) or {n_ref} numbers (the reference joints "
        f"A1..A7), got {arr.size} numbers: {value!r}")
