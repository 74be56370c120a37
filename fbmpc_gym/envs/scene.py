"""The polishing scene: a robot of :mod:`fbmpc_gym.robots`, a tiltable table and the contact model.

The scene is assembled with ``mujoco.MjSpec`` around the robot's ``mujoco_spec()`` (the robot
file stays robot-only so that Pinocchio can parse it). It adds a floor, a table whose top
surface passes through the robot's ``table_point`` (the iiwa's: (0.65, 0, 0.01) m), lights, a
camera and the contact model.
The table tilt θ (a rotation about world x through ``table_point``, positive by the right-hand
rule) is applied to the compiled model by :func:`set_table_tilt`, which edits
``model.body_quat`` of the static ``table`` body: no recompilation per reset.

Contact models
--------------
``"viscoelastic"`` (default): a **compliant tip**. The ball of radius 0.015 m (0.02 kg of the
tool's 0.3 kg) rides on a slide joint ``tip_slide`` along the tool axis with stiffness K_s and
damping B = 1e2 N·s/m: this is the foam. The ball touches the table through a stiff native
contact (elliptic cone, impratio 10, μ = 0.5, ``solref`` = (0.008 s, 1)). The spring stiffness
K_s is raised above 1e4 N/m so that the series stiffness spring + native contact is 1e4 N/m.
The rigid ``contact`` site stays on the tool body, at the nominal ball centre, so the contact
frame is exactly the one of the Pinocchio model; at zero deflection the tool's mass, centre of
mass and inertia are exactly those of the robot file.

Why the compliant tip rather than an explicit penalty force in ``xfrc_applied``: both give
the real contact-force dynamics the paper's plant has, but the compliant tip needs no Python
per simulation step, while the penalty contact needs ``mj_step1``/``mj_step2`` around a
sphere-plane force with a stateful friction anchor computed in Python at every 0.5 ms step,
which would cost more than the physics step itself. The timings, and the tip's stiffness,
friction and force dynamics as measured (``tests/test_contact.py`` asserts them), are in
``docs/contact.md`` ("The compliant tip's calibration, measured").

``"mujoco_soft"``: MuJoCo's native soft contact on the rigid ball, calibrated to the same
static stiffness. A negative ``solref`` = (−k, −b) is a mass-normalised reference
acceleration: with a constant impedance d (``solimp`` = (d, d, ...)), the physical stiffness is
K = k / ((1 − d)·invweight0) where ``invweight0`` is ``model.body_invweight0[tool, 0]``; we set
k = K·(1 − d)·invweight0 and b = B·(1 − d)·invweight0 from the compiled model. This contact
passes most of a torque step into the force within one step (near-direct feedthrough): keep it
for robustness studies.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import mujoco
import numpy as np

from fbmpc_gym.robots.iiwa import (CONTACT_FRAME, FT_SENSOR_SITE, TIP_GEOM, TIP_RADIUS_M, TOOL_BODY, Robot,
                             remove_rigid_part)
from fbmpc_gym.validation import check_real

__all__ = [
    "CONTACT_MODELS",
    "ContactParams",
    "Scene",
    "TIP_VERSIONS",
    "build_scene",
    "set_table_tilt",
]

CONTACT_MODELS: tuple[str, ...] = ("viscoelastic", "mujoco_soft")
TABLE_BODY = "table"
TABLE_GEOM = "table_top"
TIP_BODY = "tip_ball"
TIP_SLIDE_JOINT = "tip_slide"
_NATIVE_IMPEDANCE = 0.95
"""Default constant impedance d of the native ball-table contact (viscoelastic model)."""
TABLE_HALF_SIZE_M = (0.35, 0.35, 0.02)
"""Half sizes of the table box (m); its top face is the tilted table plane."""
TIP_VERSIONS: dict[int, dict[str, Any]] = {
    0: {},
    1: {"native_impedance": 0.3, "exact_native_stiffness": True},
}
"""The viscoelastic tip of each env version (``PolishingEnv(version=...)``, the ``-v0`` and
``-v1`` ids): the :class:`ContactParams` fields the version sets, the others at their
defaults. v1: the foam spring sized from the native contact's actual stiffness, so that K is
``stiffness``, and the native contact at impedance 0.3, which lifts less while the ball
slides and keeps it on the table well past the task's speeds (``docs/contact.md``, v1)."""


@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Contact parameters shared by both contact models (N/m, N·s/m, unitless)."""

    stiffness: float = 1e4
    """Static normal stiffness of the contact, N/m (paper: 1e4)."""
    damping: float = 1e2
    """Normal damping of the contact, N·s/m (paper: 1e2; the reference implementation 500)."""
    friction: float = 0.5
    """Coulomb sliding friction coefficient between tip and table (paper: 0.5)."""
    tip_mass: float = 0.02
    """Mass of the compliant ball (viscoelastic model only), kg, taken from the tool's mass."""
    native_timeconst: float = 0.008
    """``solref`` time constant of the stiff native ball-table contact (viscoelastic model), s.
    Stiffer native contacts make the light ball chatter while sliding with μ = 0.5
    (``docs/contact.md``)."""
    native_impedance: float | None = None
    """Constant impedance d of the native ball-table contact (viscoelastic model), in
    [0.2, 0.95]; None: 0.95 with the time constant ``native_timeconst`` (env v0's tip; 0.95
    gives the same contact; :data:`TIP_VERSIONS` has v1's).
    A number d sets ``solimp`` = (d, d, 0.001) and the time constant
    ``native_timeconst·sqrt(0.05 / (1 − d))``, which keeps the native contact's static
    stiffness (about 1/(timeconst²·(1 − d)·invweight)) and so the foam spring and K as they
    are. MuJoCo's convex contact settles a ball sliding at v (m/s) higher by about
    2·timeconst·μ·v (m; a Coulomb contact does not move), and the ball leaves the table once
    that reaches its static native penetration: with the default (μ = 0.5) below the speed of
    the 6 rad/s circle, so the tip hops there; d = 0.5 (2.53 ms) lifts less per speed and
    stays on (``docs/contact.md``)."""
    exact_native_stiffness: bool = False
    """How the foam spring is sized (viscoelastic model): True takes the native contact's
    static stiffness as it is, 1/(timeconst²·(1 − d)·invweight), so that foam and native
    contact in series give ``stiffness``; False (env v0) takes d⁻² times that, which leaves
    the series stiffness about 5 % below ``stiffness`` (``docs/contact.md``)."""
    soft_impedance: float = 0.9
    """Constant impedance d of the ``mujoco_soft`` contact (``solimp`` = (d, d, 0.001))."""
    stiffness_jump_depth: float | None = None
    """Foam compression past which its stiffness jumps by ``stiffness_jump_factor``, m, in
    (0, 0.04) (the slide's range); None: no jump. Viscoelastic model only (paper VII-A3: the
    foam, about 1.3e4 N/m, fully compressed on the much stiffer plastic mount)."""
    stiffness_jump_factor: float = 10.0
    """Factor of the foam stiffness past ``stiffness_jump_depth``, >= 1."""

    def __post_init__(self) -> None:
        # a number first (check_real: a TypeError naming the field for '1e4' or [1, 2])
        for name in ("stiffness", "damping", "tip_mass", "native_timeconst"):
            check_real(name, getattr(self, name), 0.0, strict_low=True)
        check_real("friction", self.friction, 0.0, 2.0)
        check_real("stiffness_jump_factor", self.stiffness_jump_factor, 1.0)
        check_real("soft_impedance", self.soft_impedance, 0.0, 1.0, strict_low=True)
        if self.stiffness_jump_depth is not None and not (
                isinstance(self.stiffness_jump_depth, (int, float, np.floating, np.integer))
                and 0.0 < self.stiffness_jump_depth < 0.04):
            raise ValueError("stiffness_jump_depth must be None or a number in (0, 0.04) m, got "
                             f"{self.stiffness_jump_depth!r}")
        if self.native_impedance is not None and not (
                isinstance(self.native_impedance, (int, float, np.floating, np.integer))
                and 0.2 <= self.native_impedance <= _NATIVE_IMPEDANCE):
            raise ValueError("native_impedance must be None or a number in [0.2, 0.95], got "
                             f"{self.native_impedance!r}")
        if not isinstance(self.exact_native_stiffness, (bool, np.bool_)):
            raise TypeError(f"exact_native_stiffness must be a bool, got {self.exact_native_stiffness!r}")
        if self.soft_impedance >= 1.0:
            raise ValueError(f"soft_impedance must lie in (0, 1), got {self.soft_impedance!r}")
        if self.native_timeconst < 0.002:
            raise ValueError(
                "native_timeconst must be >= 0.002 s (4 simulation steps; stiffer native contact "
                f"makes the compliant ball hop), got {self.native_timeconst!r}"
            )
        if self.native_solref()[0] < 0.002:
            raise ValueError(
                f"native_impedance={self.native_impedance!r} with native_timeconst="
                f"{self.native_timeconst!r} gives a native time constant of "
                f"{self.native_solref()[0]:.4g} s, below 0.002 s (4 simulation steps): raise either"
            )

    def native_solref(self) -> tuple[float, float]:
        """The native ball-table contact's (time constant s, impedance d) (viscoelastic model)."""
        if self.native_impedance is None or self.native_impedance == _NATIVE_IMPEDANCE:
            return self.native_timeconst, _NATIVE_IMPEDANCE
        d = float(self.native_impedance)
        return self.native_timeconst * float(np.sqrt((1.0 - _NATIVE_IMPEDANCE) / (1.0 - d))), d


@dataclasses.dataclass
class Scene:
    """A compiled polishing scene and the ids the environment needs.

    ``model``/``data`` are the MuJoCo model and data; the first ``nq`` entries of ``qpos`` and
    ``qvel`` are the robot joints in ``robot.joint_names`` order (the compliant tip's slide
    joint, if any, comes after them).
    """

    robot: Robot
    """The robot the scene was built from."""
    contact: str
    """Contact model, one of :data:`CONTACT_MODELS`."""
    params: ContactParams
    """Contact parameters."""
    model: mujoco.MjModel
    """Compiled MuJoCo model (timestep 0.5 ms)."""
    table_body: int
    """Body id of the table."""
    tool_body: int
    """Body id of the rigid tool (carries the F/T site and the ``contact`` site)."""
    tip_body: int
    """Body id of the body carrying the tip geom (the compliant ball or the tool)."""
    tip_geom: int
    """Geom id of the ball tip."""
    table_geom: int
    """Geom id of the table top box."""
    contact_site: int
    """Site id of the ``contact`` frame (nominal ball centre, rigid on the tool)."""
    ft_site: int
    """Site id of the force/torque sensor at the flange."""
    ft_force_adr: int
    """Address in ``sensordata`` of the 3 force components of the F/T sensor."""
    tool_mass: float
    """Total mass carried by the F/T sensor (tool subtree), kg."""
    table_point: np.ndarray
    """Point of the table surface on the tilt axis, m, shape (3,)."""
    slide_qpos_adr: int | None
    """``qpos`` address of the compliant tip's slide joint, or None for ``mujoco_soft``."""
    slide_stiffness: float | None
    """Stiffness of the slide joint (N/m), or None for ``mujoco_soft``."""
    slide_dof_adr: int | None
    """Dof address of the slide joint, or None for ``mujoco_soft``."""
    soft_solref: tuple[float, float] | None
    """Negative ``solref`` (−k, −b) of the ``mujoco_soft`` contact, or None."""


def _tilt_quat(theta_rad: float) -> np.ndarray:
    return np.array([np.cos(theta_rad / 2), np.sin(theta_rad / 2), 0.0, 0.0])


def table_normal(theta_rad: float) -> np.ndarray:
    """Unit normal of the table tilted by ``theta_rad`` (rad) about world x, shape (3,)."""
    return np.array([0.0, -np.sin(theta_rad), np.cos(theta_rad)])


def table_tangents(theta_rad: float) -> np.ndarray:
    """Tangent axes of the tilted table as rows (t1 = world x, t2 = tilted y), shape (2, 3)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(theta_rad), np.sin(theta_rad)]])


def set_table_tilt(scene: Scene, theta_rad: float) -> None:
    """Tilt the table by ``theta_rad`` (rad) about world x through ``scene.table_point``.

    Edits ``scene.model.body_quat`` of the static table body; call ``mj_forward`` (or step)
    afterwards. No recompilation.
    """
    scene.model.body_quat[scene.table_body] = _tilt_quat(float(theta_rad))


# Static stiffness of the native ball-table contact (N/m), in series with the slide spring.
# For solref = (timeconst, 1) and a constant impedance d (solimp (d, d, 0.001)) MuJoCo's
# reference acceleration is −k·d·r with k = 1/(d²·timeconst²), and the static force on the
# ball is d·k·r/((1 − d)·invweight): the stiffness 1/(timeconst²·(1 − d)·invweight)
# (exact_native_stiffness). Env v0 took k/((1 − d)·invweight), d⁻² times too stiff, so its
# foam spring came out too soft (tests/test_contact.py checks both; docs/contact.md).
# Always evaluated at native_timeconst and d = 0.95: native_impedance keeps that stiffness.
def _native_ball_stiffness(params: ContactParams, ball_invweight: float) -> float:
    d = _NATIVE_IMPEDANCE
    if params.exact_native_stiffness:
        return 1.0 / (params.native_timeconst**2 * (1.0 - d) * ball_invweight)
    k = 1.0 / (d**2 * params.native_timeconst**2)
    return k / ((1.0 - d) * ball_invweight)


def add_compliant_tip(parent: mujoco.MjsBody, params: ContactParams, position: np.ndarray) -> None:
    """Add the viscoelastic tip to the body spec ``parent`` at ``position`` (m, in its frame):
    the ball :data:`TIP_BODY` (``params.tip_mass``, a solid sphere of radius
    :data:`~fbmpc_gym.robots.iiwa.TIP_RADIUS_M`) on the foam slide joint :data:`TIP_SLIDE_JOINT` along
    z (damping ``params.damping``; its stiffness is set on the compiled model by
    :func:`set_foam_stiffness`), touching the table through the native contact geom
    :data:`TIP_GEOM` (``params.native_solref()``, friction ``params.friction``)."""
    native_timeconst, native_impedance = params.native_solref()
    ball = parent.add_body(name=TIP_BODY, pos=np.asarray(position, dtype=float).tolist())
    ball.add_joint(
        name=TIP_SLIDE_JOINT, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0],
        stiffness=params.stiffness, damping=params.damping, range=[-0.04, 0.01],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.0,
    )
    ball.mass = params.tip_mass
    ball.ipos = [0.0, 0.0, 0.0]
    ball.fullinertia = [0.4 * params.tip_mass * TIP_RADIUS_M**2] * 3 + [0.0] * 3
    ball.explicitinertial = True
    ball.add_geom(
        name=TIP_GEOM, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[TIP_RADIUS_M, 0, 0],
        rgba=[0.1, 0.1, 0.1, 1.0], contype=1, conaffinity=1, condim=3, priority=1,
        friction=[params.friction, 0.005, 0.0001],
        solref=[native_timeconst, 1.0],
        solimp=[native_impedance, native_impedance, 0.001, 0.5, 2.0],
    )


def set_foam_stiffness(model: mujoco.MjModel, params: ContactParams) -> float:
    """Raise the foam slide joint's stiffness in the compiled ``model`` (with a tip from
    :func:`add_compliant_tip`) so that foam and native contact in series give
    ``params.stiffness``; returns that slide stiffness, N/m.

    :raises ValueError: if ``params.stiffness`` is too close to the native contact's stiffness
        for the explicit step to simulate the slide spring stably (the limit is named).
    """
    ball_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TIP_BODY)
    native = _native_ball_stiffness(params, float(model.body_invweight0[ball_id, 0]))
    # The slide spring must be stiffer than K, by 1/(1/K − 1/K_native): it diverges as K
    # reaches K_native, and past ω·dt = 1 (ω² = K_s / tip mass) the explicit step rings
    # (what it did: docs/contact.md).
    stable_slide = params.tip_mass / model.opt.timestep**2
    limit = 1.0 / (1.0 / stable_slide + 1.0 / native)
    if params.stiffness >= limit:
        raise ValueError(
            f"contact_stiffness must be < {limit:.4g} N/m for the viscoelastic tip (its foam "
            f"spring in series with the {native:.4g} N/m ball-table contact, simulated stably "
            f"at {model.opt.timestep} s steps), got {params.stiffness!r}"
        )
    slide_stiffness = 1.0 / (1.0 / params.stiffness - 1.0 / native)
    model.jnt_stiffness[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, TIP_SLIDE_JOINT)] = slide_stiffness
    return slide_stiffness


def build_scene(
    robot: Robot,
    contact: Literal["viscoelastic", "mujoco_soft"] | str = "viscoelastic",
    params: ContactParams | None = None,
) -> Scene:
    """Assemble and compile the polishing scene.

    :param robot: the robot (:func:`fbmpc_gym.robots.load_robot`); its ``table_point`` (m)
        places the table.
    :param contact: ``"viscoelastic"`` (compliant tip, default) or ``"mujoco_soft"``.
    :param params: contact parameters (defaults: K = 1e4 N/m, B = 1e2 N·s/m, μ = 0.5).
    :return: a :class:`Scene` with the table untilted.
    :raises ValueError: for an unknown contact model.
    """
    if contact not in CONTACT_MODELS:
        raise ValueError(f"contact must be one of {CONTACT_MODELS}, got {contact!r}")
    params = params if params is not None else ContactParams()
    if params.native_impedance is not None and contact != "viscoelastic":
        raise ValueError("native_impedance needs the 'viscoelastic' contact (its native "
                         f"ball-table contact), got contact={contact!r}")
    if params.stiffness_jump_depth is not None and contact != "viscoelastic":
        raise ValueError("stiffness_jump_depth needs the 'viscoelastic' contact (its foam "
                         f"compresses), got contact={contact!r}")
    spec = robot.mujoco_spec()
    spec.option.timestep = 0.0005
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.quality.shadowsize = 0

    world = spec.worldbody
    world.add_light(name="top", pos=[0.5, 0.0, 2.0], dir=[0.0, 0.0, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=0)
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05],
        pos=[0.0, 0.0, -0.3], rgba=[0.85, 0.85, 0.85, 1.0], contype=0, conaffinity=2,
    )
    table_point = np.array(robot.table_point, dtype=float)
    table = world.add_body(name=TABLE_BODY, pos=table_point.tolist(), quat=[1.0, 0.0, 0.0, 0.0])
    table.add_geom(
        name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF_SIZE_M),
        pos=[0.0, 0.0, -TABLE_HALF_SIZE_M[2]], rgba=[0.55, 0.4, 0.3, 1.0],
        contype=1, conaffinity=3, condim=3, friction=[params.friction, 0.005, 0.0001],
    )
    world.add_camera(
        name="side", pos=[0.7, -1.4, 0.6], xyaxes=[1.0, 0.0, 0.0, 0.0, 0.4, 0.92],
    )

    tip = spec.geom(TIP_GEOM)
    tip.friction = [params.friction, 0.005, 0.0001]
    tool = spec.body(TOOL_BODY)
    slide_stiffness = None
    if contact == "viscoelastic":
        tip_pos = np.asarray(tip.pos, dtype=float).copy()
        full = np.asarray(tool.fullinertia, dtype=float)
        if np.any(full[3:] != 0):
            raise ValueError("the tool's inertia must be diagonal to split off the compliant tip")
        # the tip is a solid sphere of the tip's mass, split off the tool's rigid body
        sphere_inertia = 0.4 * params.tip_mass * TIP_RADIUS_M**2 * np.eye(3)
        rest_mass, rest_com, rest = remove_rigid_part(
            tool.mass, np.asarray(tool.ipos, dtype=float), np.diag(full[:3]),
            params.tip_mass, tip_pos, sphere_inertia,
        )
        tool.mass = rest_mass
        tool.ipos = rest_com
        tool.fullinertia = [rest[0, 0], rest[1, 1], rest[2, 2], rest[0, 1], rest[0, 2], rest[1, 2]]
        spec.delete(tip)
        add_compliant_tip(tool, params, tip_pos)
        model = spec.compile()
        slide_stiffness = set_foam_stiffness(model, params)
        jnt = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, TIP_SLIDE_JOINT)
        slide_qpos_adr = int(model.jnt_qposadr[jnt])
        slide_dof_adr = int(model.jnt_dofadr[jnt])
        soft_solref = None
    else:
        d = params.soft_impedance
        tip.solimp = [d, d, 0.001, 0.5, 2.0]
        model = spec.compile()
        tool_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TOOL_BODY)
        invweight = float(model.body_invweight0[tool_id, 0])
        soft_solref = (
            -params.stiffness * (1.0 - d) * invweight,
            -params.damping * (1.0 - d) * invweight,
        )
        geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, TIP_GEOM)
        model.geom_solref[geom_id] = soft_solref
        slide_qpos_adr = slide_dof_adr = None

    def oid(kind: mujoco.mjtObj, name: str) -> int:
        return int(mujoco.mj_name2id(model, kind, name))

    tip_geom = oid(mujoco.mjtObj.mjOBJ_GEOM, TIP_GEOM)
    tool_body = oid(mujoco.mjtObj.mjOBJ_BODY, TOOL_BODY)
    sensor = oid(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
    return Scene(
        robot=robot,
        contact=contact,
        params=params,
        model=model,
        table_body=oid(mujoco.mjtObj.mjOBJ_BODY, TABLE_BODY),
        tool_body=tool_body,
        tip_body=int(model.geom_bodyid[tip_geom]),
        tip_geom=tip_geom,
        table_geom=oid(mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM),
        contact_site=oid(mujoco.mjtObj.mjOBJ_SITE, CONTACT_FRAME),
        ft_site=oid(mujoco.mjtObj.mjOBJ_SITE, FT_SENSOR_SITE),
        ft_force_adr=int(model.sensor_adr[sensor]),
        tool_mass=float(model.body_subtreemass[tool_body]),
        table_point=table_point,
        slide_qpos_adr=slide_qpos_adr,
        slide_stiffness=slide_stiffness,
        slide_dof_adr=slide_dof_adr,
        soft_solref=soft_solref,
    )
