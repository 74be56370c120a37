"""URDF arms of ``example-robot-data`` prepared for both models: one URDF string that Pinocchio
(``pin.buildModelFromXML``) and MuJoCo (``mujoco.MjSpec.from_string``) both read.

:class:`UrdfArm` is a registry entry, pure data: which file, where the tool goes, what to drop
and which numbers of the file to correct. :func:`prepare_urdf` turns it into the string,
:class:`UrdfRobot` is the loaded arm and :func:`solve_ik` its start pose. ``docs/robots.md``
explains each preparation step.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin

from fbmpc_gym.robots import iiwa as _iiwa
from fbmpc_gym.robots.iiwa import CONTACT_FRAME, TOOL_BODY

ERD_DISTRIBUTION = "example-robot-data"
"""Distribution name of the robot files (data only; version 6.0.0 has no Python module)."""
ERD_VERSION = "6.0.0"
"""The version the per-arm tables were checked against."""
_ERD_SUBDIR = "cmeel.prefix/share/example-robot-data/robots"
_ERD_PACKAGE_PREFIX = "package://example-robot-data/robots/"

TOOL_DOWN_ROTATION = np.diag([-1.0, 1.0, -1.0])
"""Orientation of the contact frame the initial pose is solved for (tool z axis pointing down,
tool x along world −x): the orientation reference the MPCs track."""

CONTINUOUS_RANGE_RAD = 2.0 * math.pi
"""Continuous joints become revolute joints with this range (±, rad), so that nq = nv."""

_JOINT_KEYS = ("effort", "velocity", "lower", "upper", "damping", "friction", "armature")
_INERTIA_KEYS = ("mass", "ixx", "iyy", "izz", "ixy", "ixz", "iyz")
_TOOL_JOINT = "fbmpc_tool_mount"
_CONTACT_JOINT = "fbmpc_contact_mount"
# Arm geoms touch the scene (table, floor) but never each other, like the iiwa's capsules.
_ARM_CONTYPE, _ARM_CONAFFINITY = 2, 0
_IK_LIMIT_MARGIN_RAD = 1e-3
_IK_POLISH_ERROR = 1e-6


class RobotDataError(RuntimeError):
    """The robot files are missing or unusable (package not installed, file not found)."""


def erd_robots_dir() -> str:
    """Directory of the ``example-robot-data`` robot folders (``panda_description``, ...).

    :raises RobotDataError: naming the fix when the package is not installed or has no robots.
    """
    try:
        dist = importlib.metadata.distribution(ERD_DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        raise RobotDataError(
            f"the URDF arms need the '{ERD_DISTRIBUTION}' package, which is not installed: "
            f"pip install 'fbmpc-gym[robots]' or '{ERD_DISTRIBUTION}=={ERD_VERSION}' ("
            f"do not use 'example-robot-data-loaders', it pins the data back to 5.0.0)"
        ) from None
    path = str(dist.locate_file(_ERD_SUBDIR))
    if not os.path.isdir(path):
        raise RobotDataError(
            f"'{ERD_DISTRIBUTION}' {dist.version} is installed but has no robot folder at "
            f"{path}: pip install '{ERD_DISTRIBUTION}=={ERD_VERSION}'"
        )
    return path


def _override_table(name: str, table: Mapping[str, Mapping[str, float]] | None,
                  keys: tuple[str, ...]) -> Mapping[str, Mapping[str, float]]:
    if table is None:
        return {}
    if not isinstance(table, Mapping):
        raise TypeError(f"{name} must be a mapping of name -> {{key: value}}, got {table!r}")
    out = {}
    for entry, values in table.items():
        if not isinstance(values, Mapping):
            raise TypeError(f"{name}[{entry!r}] must be a mapping, got {values!r}")
        bad = sorted(set(values) - set(keys))
        if bad:
            raise ValueError(f"{name}[{entry!r}] has unknown keys {bad}; allowed: {list(keys)}")
        for key, value in values.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ValueError(f"{name}[{entry!r}][{key!r}] must be a finite number, "
                                 f"got {value!r}")
        out[str(entry)] = {k: float(v) for k, v in values.items()}
    # Plain dicts (copies of the caller's), so that an entry pickles for worker processes.
    return out


def _vector(name: str, value: Sequence[float], size: int | None) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of numbers, got {value!r}") from None
    if arr.ndim != 1 or (size is not None and arr.size != size) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {size or 'a list of'} finite numbers, got {value!r}")
    return tuple(float(v) for v in arr)


@dataclasses.dataclass(frozen=True)
class UrdfArm:
    """One URDF arm, as data: the file and how to prepare it. All lengths in m, angles in rad.

    The prepared file is the original with: ``package://`` mesh paths made absolute, every
    ``<visual>`` (MuJoCo's import discards them) and every ``.dae`` mesh (MuJoCo cannot read
    COLLADA) removed, the subtrees of
    ``drop`` removed, continuous joints turned into revolute ±2π joints, the overrides
    applied, and the 0.3 kg ball tool of :mod:`fbmpc_gym.robots.iiwa` mounted at ``flange``.
    """

    urdf: str
    """URDF file: a path relative to the ``example-robot-data`` robots folder
    (``"ur_description/urdf/ur5_robot.urdf"``) or an absolute path."""
    flange: str
    """Link the tool is mounted on."""
    table_point: tuple[float, float, float]
    """Point of the table surface (world, m) where the reach ends; the task's circle starts
    there and is centred one circle radius further along +x."""
    ik_seed: tuple[float, ...]
    """Start of the initial-pose IK and the posture it is pulled towards (rad, one per joint,
    in kinematic order): picks the elbow/wrist branch."""
    drop: tuple[str, ...] = ()
    """Links removed with everything below them (grippers, hands)."""
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Direction of the tool (flange outwards) in the flange frame."""
    flange_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position of the tool mount in the flange frame, m."""
    tool_yaw: float = 0.0
    """Rotation of the tool frame about the tool axis, rad: turns the contact frame's x axis so
    that the tool-down orientation lies inside the last joint's range."""
    joint_overrides: Mapping[str, Mapping[str, float]] = dataclasses.field(default_factory=dict)
    """Joint name (or ``"*"`` for every joint) -> new values among ``effort`` (N·m),
    ``velocity`` (rad/s), ``lower``/``upper`` (rad), ``damping`` (N·m·s/rad), ``friction``
    (N·m, MuJoCo's frictionloss) and ``armature`` (kg·m², the motor's reflected rotor inertia,
    which URDF cannot say: it becomes MuJoCo's joint ``armature`` and Pinocchio's
    ``model.armature``). A named joint's values win over ``"*"``."""
    inertia_overrides: Mapping[str, Mapping[str, float]] = dataclasses.field(
        default_factory=dict)
    """Link name -> new values among ``mass`` (kg) and ``ixx``, ``iyy``, ``izz``, ``ixy``,
    ``ixz``, ``iyz`` (kg·m², about the link's centre of mass, in its inertial frame)."""
    start_height: float = 0.1
    """Height of the initial contact-frame position above the contact target, m."""
    plant_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Plant parameters of this arm (names of ``fbmpc_gym.envs.PLANT_PARAMETERS``, e.g.
    ``{"pid_kp": 0.5, "actuation_noise_std": 0.02}``): they replace the preset's values, and
    the env's own arguments replace them. Checked when an env is built. Empty: the preset's
    values, with the per-joint actuation noise and offset range scaled by :func:`torque_scale`
    (both are given for the iiwa's joints)."""
    notes: str = ""
    """Why the overrides: the data problems of the file."""

    def __post_init__(self) -> None:
        for name in ("urdf", "flange"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise TypeError(f"{name} must be a non-empty string, got {getattr(self, name)!r}")
        if isinstance(self.drop, str):
            raise TypeError(f"drop must be a sequence of link names, got the string {self.drop!r}")
        object.__setattr__(self, "drop", tuple(str(d) for d in self.drop))
        object.__setattr__(self, "table_point", _vector("table_point", self.table_point, 3))
        object.__setattr__(self, "ik_seed", _vector("ik_seed", self.ik_seed, None))
        axis = np.asarray(_vector("tool_axis", self.tool_axis, 3))
        if np.linalg.norm(axis) < 1e-9:
            raise ValueError(f"tool_axis must be a non-zero vector, got {self.tool_axis!r}")
        object.__setattr__(self, "tool_axis", tuple(axis / np.linalg.norm(axis)))
        object.__setattr__(self, "flange_offset",
                           _vector("flange_offset", self.flange_offset, 3))
        object.__setattr__(self, "joint_overrides",
                           _override_table("joint_overrides", self.joint_overrides, _JOINT_KEYS))
        object.__setattr__(self, "inertia_overrides", _override_table(
            "inertia_overrides", self.inertia_overrides, _INERTIA_KEYS))
        if (isinstance(self.tool_yaw, bool) or not isinstance(self.tool_yaw, (int, float))
                or not -math.pi <= self.tool_yaw <= math.pi):
            raise ValueError(f"tool_yaw must be a number in [-pi, pi] rad, got {self.tool_yaw!r}")
        if (isinstance(self.start_height, bool) or not isinstance(self.start_height, (int, float))
                or not 0.0 <= self.start_height <= 1.0):
            raise ValueError(
                f"start_height must be a number in [0, 1] m, got {self.start_height!r}")
        if not isinstance(self.plant_defaults, Mapping) or not all(
                isinstance(k, str) for k in self.plant_defaults):
            raise TypeError(f"plant_defaults must be a mapping of plant parameter names to "
                            f"values, got {self.plant_defaults!r}")
        object.__setattr__(self, "plant_defaults", dict(self.plant_defaults))


# ---------------------------------------------------------------------------------------------
# URDF preparation


def _tool_numbers() -> dict[str, Any]:
    """The polishing tool of the iiwa's file, so that every arm carries the same tool."""
    spec = mujoco.MjSpec.from_file(_iiwa._asset_path("iiwa14.xml"))
    tool = spec.body(TOOL_BODY)
    full = np.asarray(tool.fullinertia, dtype=float)
    return {
        "mass": float(tool.mass),
        "com": np.asarray(tool.ipos, dtype=float).copy(),
        "inertia": full.copy(),
        "contact": np.asarray(spec.site(CONTACT_FRAME).pos, dtype=float).copy(),
        "spec": spec,
    }


def _fmt(values: Sequence[float]) -> str:
    # repr keeps every digit: both parsers read the same 17 significant figures.
    return " ".join(repr(float(v)) for v in values)


def _tool_rotation(axis: np.ndarray, yaw: float) -> np.ndarray:
    """The tool frame in the flange frame: z column along ``axis`` (unit), turned by ``yaw``
    (rad) about it."""
    z = np.array([0.0, 0.0, 1.0])
    if np.allclose(axis, z):
        align = np.eye(3)
    elif np.allclose(axis, -z):
        align = np.diag([1.0, -1.0, -1.0])
    else:
        align = pin.Quaternion.FromTwoVectors(z, axis).matrix()
    return align @ pin.rpy.rpyToMatrix(0.0, 0.0, yaw)


def _resolve_urdf_path(entry: UrdfArm) -> str:
    if os.path.isabs(entry.urdf):
        path = entry.urdf
    else:
        path = os.path.join(erd_robots_dir(), entry.urdf)
    if not os.path.isfile(path):
        raise RobotDataError(f"urdf file not found: {path}")
    return path


def _subtree(links: set[str], joints: list[ET.Element], root: str) -> set[str]:
    children: dict[str, list[str]] = {}
    for joint in joints:
        children.setdefault(joint.find("parent").get("link"), []).append(
            joint.find("child").get("link"))
    out, stack = set(), [root]
    while stack:
        link = stack.pop()
        out.add(link)
        stack.extend(children.get(link, []))
    return out


def _fix_meshes(link: ET.Element, urdf_dir: str, erd_dir: str | None) -> None:
    for tag in ("visual", "collision"):
        for element in list(link.findall(tag)):
            mesh = element.find("geometry/mesh")
            if tag == "visual" or (mesh is not None
                                   and mesh.get("filename", "").lower().endswith(".dae")):
                link.remove(element)
                continue
            if mesh is None:
                continue
            filename = mesh.get("filename", "")
            if filename.startswith(_ERD_PACKAGE_PREFIX):
                filename = os.path.join(erd_dir or erd_robots_dir(),
                                        filename[len(_ERD_PACKAGE_PREFIX):])
            elif filename.startswith("package://"):
                raise ValueError(
                    f"mesh {filename!r} of link {link.get('name')!r}: only "
                    f"'{_ERD_PACKAGE_PREFIX}...' package paths can be resolved; give the mesh "
                    f"an absolute path or a path relative to the URDF file"
                )
            elif filename.startswith("file://"):
                filename = filename[len("file://"):]
            elif not os.path.isabs(filename):
                filename = os.path.join(urdf_dir, filename)
            mesh.set("filename", filename)


def _apply_joint_overrides(joint: ET.Element, values: Mapping[str, float]) -> None:
    limit = joint.find("limit")
    dynamics = joint.find("dynamics")
    for key, value in values.items():
        if key == "armature":
            continue  # not a URDF attribute: UrdfRobot applies it to both models
        if key in ("effort", "velocity", "lower", "upper"):
            if limit is None:
                limit = ET.SubElement(joint, "limit")
            limit.set(key, repr(float(value)))
        else:
            if dynamics is None:
                dynamics = ET.SubElement(joint, "dynamics")
            dynamics.set(key, repr(float(value)))


def _apply_inertia_overrides(link: ET.Element, values: Mapping[str, float]) -> None:
    inertial = link.find("inertial")
    if inertial is None or inertial.find("mass") is None or inertial.find("inertia") is None:
        raise ValueError(f"inertia_overrides: link {link.get('name')!r} has no <inertial> "
                         f"with <mass> and <inertia> to override")
    for key, value in values.items():
        if key == "mass":
            inertial.find("mass").set("value", repr(value))
        else:
            inertial.find("inertia").set(key, repr(value))


def prepare_urdf(entry: UrdfArm) -> str:
    """The prepared URDF string of ``entry`` (see :class:`UrdfArm`): the one description both
    Pinocchio and MuJoCo are built from.

    :raises RobotDataError: when the file cannot be found.
    :raises ValueError: for a file that is not valid XML, a name of the entry that the file does
        not have, a joint type other than revolute/continuous/fixed, or a joint without an
        effort limit.
    """
    path = _resolve_urdf_path(entry)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"urdf: {path} is not valid XML ({exc})") from None
    erd_dir = None if os.path.isabs(entry.urdf) else erd_robots_dir()
    # Only links, joints and materials are kinematics or dynamics; transmissions, gazebo and
    # ros2_control blocks (which repeat joint names) are dropped.
    for child in list(root):
        if child.tag not in ("link", "joint", "material"):
            root.remove(child)
    links = {link.get("name"): link for link in root.findall("link")}
    joints = root.findall("joint")
    for name in (*entry.drop, entry.flange, *entry.inertia_overrides):
        if name not in links:
            raise ValueError(f"link {name!r} of the entry is not in {path}; links: "
                             f"{sorted(links)}")
    for taken in (TOOL_BODY, CONTACT_FRAME):
        if taken in links:
            raise ValueError(f"{path} already has a link named {taken!r}, the tool's name")
    dropped: set[str] = set()
    for name in entry.drop:
        dropped |= _subtree(set(links), joints, name)
    if entry.flange in dropped:
        raise ValueError(f"flange {entry.flange!r} lies in a dropped subtree {entry.drop}")
    for name in dropped:
        root.remove(links.pop(name))
    for joint in list(joints):
        if joint.find("child").get("link") in dropped:
            root.remove(joint)
            joints.remove(joint)

    moving = [j for j in joints if j.get("type") != "fixed"]
    names = [j.get("name") for j in moving]
    unknown = sorted(set(entry.joint_overrides) - set(names) - {"*"})
    if unknown:
        raise ValueError(f"joint_overrides names joints {unknown} not in the arm; joints: "
                         f"{names}")
    for joint in moving:
        kind = joint.get("type")
        if kind == "continuous":
            joint.set("type", "revolute")
            limit = joint.find("limit")
            if limit is None:
                limit = ET.SubElement(joint, "limit")
            limit.set("lower", repr(-CONTINUOUS_RANGE_RAD))
            limit.set("upper", repr(CONTINUOUS_RANGE_RAD))
        elif kind != "revolute":
            raise ValueError(f"joint {joint.get('name')!r} is {kind!r}: only revolute, "
                             f"continuous and fixed joints are supported (drop its subtree)")
        values = {**entry.joint_overrides.get("*", {}),
                  **entry.joint_overrides.get(joint.get("name"), {})}
        _apply_joint_overrides(joint, values)
        limit = joint.find("limit")
        if limit is None or float(limit.get("effort", "0")) <= 0:
            raise ValueError(f"joint {joint.get('name')!r} has no effort limit > 0: give one "
                             f"in joint_overrides")
    for name, values in entry.inertia_overrides.items():
        _apply_inertia_overrides(links[name], values)
    urdf_dir = os.path.dirname(path)
    for link in links.values():
        _fix_meshes(link, urdf_dir, erd_dir)

    tool = _tool_numbers()
    rotation = _tool_rotation(np.asarray(entry.tool_axis), float(entry.tool_yaw))
    rpy = pin.rpy.matrixToRpy(rotation)
    mount = ET.SubElement(root, "joint", name=_TOOL_JOINT, type="fixed")
    ET.SubElement(mount, "origin", xyz=_fmt(entry.flange_offset), rpy=_fmt(rpy))
    ET.SubElement(mount, "parent", link=entry.flange)
    ET.SubElement(mount, "child", link=TOOL_BODY)
    tool_link = ET.SubElement(root, "link", name=TOOL_BODY)
    inertial = ET.SubElement(tool_link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_fmt(tool["com"]), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(float(tool["mass"])))
    full = tool["inertia"]
    ET.SubElement(inertial, "inertia", ixx=repr(float(full[0])), iyy=repr(float(full[1])),
                  izz=repr(float(full[2])), ixy=repr(float(full[3])),
                  ixz=repr(float(full[4])), iyz=repr(float(full[5])))
    contact = ET.SubElement(root, "joint", name=_CONTACT_JOINT, type="fixed")
    ET.SubElement(contact, "origin", xyz=_fmt(tool["contact"]), rpy="0 0 0")
    ET.SubElement(contact, "parent", link=TOOL_BODY)
    ET.SubElement(contact, "child", link=CONTACT_FRAME)
    ET.SubElement(root, "link", name=CONTACT_FRAME)
    return ET.tostring(root, encoding="unicode")


# ---------------------------------------------------------------------------------------------
# Loaded robot


@dataclasses.dataclass(frozen=True)
class UrdfRobot:
    """A URDF arm as the library uses it, with the interface of :class:`fbmpc_gym.robots.iiwa.Robot`.

    Build it with :func:`load_robot`. Both models come from ``urdf``; their joints are
    ``joint_names`` in the same order, so a configuration ``q`` (rad, length ``nq``) means the
    same in both. The contact frame (``"contact"``, the tool's ball centre) is a Pinocchio
    frame and a MuJoCo site on the ``"tool"`` body, with the F/T site ``"ft_sensor"`` at the
    tool mount, as on the iiwa.
    """

    name: str
    """Registry name."""
    entry: UrdfArm
    """The registry entry it was built from."""
    urdf: str
    """The prepared URDF string both models are built from."""
    joint_names: tuple[str, ...]
    """Actuated joints, in kinematic order."""
    torque_limits_nm: tuple[float, ...]
    """Per-joint effort limits, N·m (URDF ``effort`` after overrides)."""
    velocity_limits_rad_s: tuple[float, ...]
    """Per-joint velocity limits, rad/s (URDF ``velocity``; MuJoCo drops them)."""
    q0_rad: tuple[float, ...]
    """Initial configuration, rad: the contact frame ``start_height`` above the contact target
    with the tool pointing down (:data:`TOOL_DOWN_ROTATION`), inside the joint limits."""

    armature_kgm2: tuple[float, ...] = ()
    """Per-joint reflected rotor inertia, kg·m² (the ``armature`` overrides; empty: none),
    added to both models' joint-space inertia."""
    locked_joints: tuple[str, ...] = ()
    """No joint is locked on URDF arms (interface of :class:`fbmpc_gym.robots.iiwa.Robot`)."""

    @property
    def nq(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    @property
    def torque_limits(self) -> np.ndarray:
        """Per-joint torque limits (N·m), shape (nq,)."""
        return np.array(self.torque_limits_nm)

    @property
    def velocity_limits(self) -> np.ndarray:
        """Per-joint velocity limits (rad/s), shape (nq,)."""
        return np.array(self.velocity_limits_rad_s)

    @property
    def q0(self) -> np.ndarray:
        """Initial configuration (rad), shape (nq,)."""
        return np.array(self.q0_rad)

    @property
    def table_point(self) -> np.ndarray:
        """Point of the table surface where the reach ends (world, m), shape (3,)."""
        return np.array(self.entry.table_point)

    def pinocchio_model(self) -> pin.Model:
        """The Pinocchio model (fixed base). Joint damping (N·m·s/rad) is in ``model.damping``
        and dry friction (N·m) in ``model.friction``; Pinocchio's RNEA/ABA ignore both. The
        armature (kg·m²) is in ``model.armature``, which CRBA, RNEA and ABA include."""
        model = pin.buildModelFromXML(self.urdf)
        if self.armature_kgm2:
            model.armature[:] = self.armature_kgm2
        return model

    def mujoco_spec(self) -> mujoco.MjSpec:
        """The arm as an editable ``mujoco.MjSpec``: the prepared URDF plus what URDF cannot
        say: static bodies kept (``fusestatic`` off, so ``tool`` survives), arm geoms that
        touch only the scene, the tool's sites and geoms (copied from the iiwa's file), one
        motor per joint (``ctrlrange`` = ± effort limit) and the F/T sensor."""
        spec = mujoco.MjSpec.from_string(self.urdf)
        spec.compiler.fusestatic = False
        # The URDF import marks non-colliding geoms (the tool mount) as visual and would drop
        # them; the prepared file has no visuals left to discard.
        spec.compiler.discardvisual = False
        for geom in spec.geoms:
            geom.contype, geom.conaffinity = _ARM_CONTYPE, _ARM_CONAFFINITY
        tool = spec.body(TOOL_BODY)
        spec.delete(spec.body(CONTACT_FRAME))
        iiwa = _tool_numbers()["spec"]
        iiwa_tool = iiwa.body(TOOL_BODY)
        for site in iiwa_tool.sites:
            tool.add_site(name=site.name, pos=site.pos, quat=site.quat, size=site.size,
                          rgba=site.rgba)
        for geom in iiwa_tool.geoms:
            tool.add_geom(
                name=geom.name, type=geom.type, size=geom.size, pos=geom.pos, quat=geom.quat,
                fromto=geom.fromto, rgba=geom.rgba, contype=geom.contype,
                conaffinity=geom.conaffinity, condim=geom.condim, priority=geom.priority,
                friction=geom.friction, solref=geom.solref, solimp=geom.solimp,
                group=geom.group, mass=0.0,
            )
        for joint_name, armature in zip(self.joint_names, self.armature_kgm2):
            spec.joint(joint_name).armature = armature
        for joint_name, limit in zip(self.joint_names, self.torque_limits_nm):
            spec.add_actuator(name=joint_name, target=joint_name,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT,
                              ctrlrange=[-limit, limit],
                              ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE)
        for sensor in iiwa.sensors:  # the F/T sensor at the tool mount
            spec.add_sensor(name=sensor.name, type=sensor.type, objtype=sensor.objtype,
                            objname=sensor.objname)
        return spec

    def mujoco_model(self) -> mujoco.MjModel:
        """A compiled MuJoCo model of the arm alone (no table)."""
        return self.mujoco_spec().compile()


def solve_ik(
    model: pin.Model,
    frame: str,
    position: np.ndarray,
    rotation: np.ndarray,
    seed: np.ndarray,
    *,
    posture_weight: float = 1e-3,
    damping: float = 1e-6,
    tol: float = 1e-9,
    max_iter: int = 500,
) -> np.ndarray:
    """Damped least-squares IK: the configuration (rad) that puts ``frame`` at ``position`` (m,
    world) with ``rotation`` (3, 3, world), pulled towards ``seed`` (rad) in the null space.

    Each iteration takes the step dq = Ke + w(I − KJ)(seed − q), K = Jᵀ(JJᵀ + λ²I)⁻¹, on the
    6-D error e (position, then the rotation's log in the world frame), λ² = ``damping``, and
    clips q to the joint limits minus 1 mrad. Below an error of 1e-6 the posture pull stops.

    :raises RuntimeError: when the error stays above ``tol`` (unreachable pose or wrong branch:
        change the seed or the target).
    """
    data = model.createData()
    frame_id = model.getFrameId(frame)
    lo = model.lowerPositionLimit + _IK_LIMIT_MARGIN_RAD
    hi = model.upperPositionLimit - _IK_LIMIT_MARGIN_RAD
    seed = np.clip(np.asarray(seed, dtype=float), lo, hi)
    q = seed.copy()
    err = np.inf
    for _ in range(max_iter):
        pin.framesForwardKinematics(model, data, q)
        placement = data.oMf[frame_id]
        e = np.concatenate([
            position - placement.translation,
            placement.rotation @ pin.log3(placement.rotation.T @ rotation),
        ])
        err = float(np.linalg.norm(e))
        if err < tol:
            return q
        J = pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL_WORLD_ALIGNED)
        gain = J.T @ np.linalg.inv(J @ J.T + damping * np.eye(6))
        step = gain @ e
        if err > _IK_POLISH_ERROR:
            # The posture pull leaks into the task through the damping: off for the last digits.
            step += posture_weight * (np.eye(model.nv) - gain @ J) @ (seed - q)
        q = np.clip(q + step, lo, hi)
    raise RuntimeError(f"IK for frame {frame!r} did not converge: error {err:.3g} after "
                       f"{max_iter} iterations (target {position}); change the seed or target")


def build_urdf_robot(name: str, entry: UrdfArm) -> UrdfRobot:
    urdf = prepare_urdf(entry)
    model = pin.buildModelFromXML(urdf)
    joint_names = tuple(model.names[1:])
    if len(entry.ik_seed) != model.nq:
        raise ValueError(f"ik_seed of {name!r} must have {model.nq} entries (joints "
                         f"{list(joint_names)}), got {len(entry.ik_seed)}")
    # One contact target per table point: the tip's centre sits one tip radius above it.
    target = np.asarray(entry.table_point) + np.array(
        [0.0, 0.0, _iiwa.TIP_RADIUS_M + entry.start_height])
    q0 = solve_ik(model, CONTACT_FRAME, target, TOOL_DOWN_ROTATION, np.asarray(entry.ik_seed))
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    if np.any(q0 <= lo) or np.any(q0 >= hi):
        raise ValueError(f"initial pose of {name!r} touches a joint limit: q0 {q0}, limits "
                         f"{lo} .. {hi}")
    armature = tuple(
        float({**entry.joint_overrides.get("*", {}), **entry.joint_overrides.get(j, {})}
              .get("armature", 0.0)) for j in joint_names)
    return UrdfRobot(
        name=name,
        entry=entry,
        urdf=urdf,
        armature_kgm2=armature if any(armature) else (),
        joint_names=joint_names,
        torque_limits_nm=tuple(float(v) for v in model.effortLimit),
        velocity_limits_rad_s=tuple(float(v) for v in model.velocityLimit),
        q0_rad=tuple(float(v) for v in q0),
    )


