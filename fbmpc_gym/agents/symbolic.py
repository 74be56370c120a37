"""Symbolic rigid-body dynamics in CasADi, built from a ``pinocchio.Model``'s own data.

The PyPI wheels of Pinocchio have no ``pinocchio.casadi``, so the few algorithms the MPC needs
are written here over CasADi ``SX`` from the model's joint placements, joint axes, inertias,
gravity and damping. ``tests/agents/test_symbolic.py`` checks them against Pinocchio's numeric
algorithms at random states.

Symbols (n = number of joints, all revolute):

=========  ===========  ==========  ============================================================
symbol     shape        unit        meaning
=========  ===========  ==========  ============================================================
q          (n,)         rad         joint positions
dq         (n,)         rad/s       joint velocities
ddq        (n,)         rad/s²      joint accelerations
tau        (n,)         N·m         joint torques
M          (n, n)       kg·m²       joint-space inertia matrix
h          (n,)         N·m         Coriolis, centrifugal and gravity torques, + damping·dq
p          (3,)         m           frame position, world
R          (3, 3)       -           frame orientation, world
J          (6, n)       m, -        frame Jacobian, world-aligned, rows (linear; angular)
v, w       (3,)         m/s, rad/s  frame linear / angular velocity, world-aligned
a          (3,)         m/s²        frame classical linear acceleration J·ddq + dJ·dq, world
f          (3,)         N           force applied to the robot at the frame origin, world
=========  ===========  ==========  ============================================================

Spatial vectors are (linear; angular), as in Pinocchio. Joint damping is part of the model
here (h includes ``damping * dq``), unlike in Pinocchio's ABA/RNEA; the armature (reflected
rotor inertia, ``model.armature``, kg·m²) is, as in Pinocchio's: M includes diag(armature).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

__all__ = ["SymbolicRobot"]

_REVOLUTE_AXES = {
    "JointModelRX": np.array([1.0, 0.0, 0.0]),
    "JointModelRY": np.array([0.0, 1.0, 0.0]),
    "JointModelRZ": np.array([0.0, 0.0, 1.0]),
}


def _skew(v) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def _axis_rotation(axis: np.ndarray, angle: ca.SX) -> ca.SX:
    """Rotation matrix of ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    k = ca.DM(_skew_np(axis))
    return ca.DM.eye(3) + ca.sin(angle) * k + (1 - ca.cos(angle)) * (k @ k)


def _skew_np(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _motion_transform(rotation, translation) -> ca.SX:
    """6x6 transform of motion vectors from a parent frame to a child frame.

    ``rotation``, ``translation`` place the child in the parent (x_parent = R x_child + p).
    """
    rt = rotation.T
    return ca.vertcat(
        ca.horzcat(rt, -rt @ _skew(translation)),
        ca.horzcat(ca.SX.zeros(3, 3), rt),
    )


def _symmetric(a) -> ca.SX:
    """The symmetric matrix of ``a``'s upper triangle (its lower one is not used)."""
    n = a.shape[0]
    rows = [[a[min(i, j), max(i, j)] for j in range(n)] for i in range(n)]
    return ca.vertcat(*[ca.horzcat(*row) for row in rows])


def _motion_to_child(rotation, translation, m) -> ca.SX:
    """``_motion_transform(rotation, translation) @ m`` without the 6x6 product."""
    rt = rotation.T
    return ca.vertcat(rt @ (m[:3] - ca.cross(translation, m[3:])), rt @ m[3:])


def _force_to_parent(rotation, translation, f) -> ca.SX:
    """``_motion_transform(rotation, translation).T @ f`` without the 6x6 product."""
    linear = rotation @ f[:3]
    return ca.vertcat(linear, ca.cross(translation, linear) + rotation @ f[3:])


def _inertia_to_parent(rotation, translation, inertia) -> ca.SX:
    """``X.T @ inertia @ X`` for the symmetric 6x6 ``inertia``, X = ``_motion_transform(...)``.

    X.T = [[1, 0], [P, 1]] blockdiag(R, R), P = translation x: the rotation of the three 3x3
    blocks, then the shift of the reference point, upper triangles only.
    """
    r = rotation
    a, b, c = inertia[:3, :3], inertia[:3, 3:], inertia[3:, 3:]
    a_r = _symmetric(r @ _symmetric(a) @ r.T)
    b_r = r @ b @ r.T
    c_r = _symmetric(r @ _symmetric(c) @ r.T)
    skew_p = _skew(translation)
    b_new = b_r - a_r @ skew_p
    c_new = _symmetric(c_r + skew_p @ b_r - b_new.T @ skew_p)
    return ca.vertcat(ca.horzcat(a_r, b_new), ca.horzcat(b_new.T, c_new))


def _motion_cross(m) -> ca.SX:
    """6x6 matrix of ``m ×`` acting on motion vectors."""
    v_skew, w_skew = _skew(m[:3]), _skew(m[3:])
    return ca.vertcat(
        ca.horzcat(w_skew, v_skew),
        ca.horzcat(ca.SX.zeros(3, 3), w_skew),
    )


def _force_cross(m) -> ca.SX:
    """6x6 matrix of ``m ×*`` acting on force vectors (= -crm(m)ᵀ)."""
    return -_motion_cross(m).T


def _spatial_inertia(inertia: pin.Inertia) -> np.ndarray:
    """6x6 spatial inertia (linear; angular) about the body frame origin."""
    mass, com, rot = inertia.mass, inertia.lever, inertia.inertia
    c = _skew_np(com)
    return np.block([[mass * np.eye(3), -mass * c], [mass * c, rot - mass * c @ c]])


class SymbolicRobot:
    """CasADi expressions of a serial revolute robot's kinematics and dynamics.

    :param model: a Pinocchio model whose joints are all revolute about x, y or z (the iiwa).
    :param frame_name: the operational frame (default ``"contact"``) of the kinematics methods.
    :raises ValueError: for an unsupported joint type or an unknown frame.
    """

    def __init__(self, model: pin.Model, frame_name: str = "contact") -> None:
        if not model.existFrame(frame_name):
            raise ValueError(f"frame_name {frame_name!r} is not a frame of the model")
        self.model = model
        self.nq = model.nq
        self.frame_name = frame_name
        self._axes: list[np.ndarray] = []
        for joint_id in range(1, model.njoints):
            kind = model.joints[joint_id].shortname()
            if kind not in _REVOLUTE_AXES:
                raise ValueError(
                    f"joint {model.names[joint_id]!r} has type {kind}; SymbolicRobot supports "
                    f"only {sorted(_REVOLUTE_AXES)}"
                )
            self._axes.append(_REVOLUTE_AXES[kind])
        self._parents = [model.parents[j] for j in range(1, model.njoints)]
        self._placements = [model.jointPlacements[j] for j in range(1, model.njoints)]
        self._inertias = [_spatial_inertia(model.inertias[j]) for j in range(1, model.njoints)]
        frame = model.frames[model.getFrameId(frame_name)]
        self._frame_joint = frame.parentJoint
        self._frame_placement = frame.placement
        self.gravity = np.asarray(model.gravity.linear, dtype=float).copy()
        """Gravity acceleration (m/s², world), shape (3,)."""
        self.damping = np.asarray(model.damping, dtype=float).copy()
        """Joint viscous damping (N·m·s/rad), shape (n,)."""
        self.armature = np.asarray(model.armature, dtype=float).copy()
        """Joint armature (reflected rotor inertia, kg·m²), shape (n,); a zero entry adds no
        term to the expressions."""
        self.motion_subspace = [np.concatenate([np.zeros(3), axis]) for axis in self._axes]
        self._drift_function: ca.Function | None = None

    # ---------------------------------------------------------------- kinematics
    def joint_transforms(self, q) -> list[tuple[ca.SX, ca.SX]]:
        """Each joint frame's (R, p) relative to its parent joint frame at ``q``."""
        out = []
        for i in range(self.nq):
            placement = self._placements[i]
            rotation = ca.DM(placement.rotation) @ _axis_rotation(self._axes[i], q[i])
            out.append((rotation, ca.DM(placement.translation)))
        return out

    def joint_placements_world(self, q) -> list[tuple[ca.SX, ca.SX]]:
        """Each joint frame's (R, p) in the world at ``q``."""
        world = []
        for i, (rotation, translation) in enumerate(self.joint_transforms(q)):
            parent = self._parents[i] - 1
            if parent < 0:
                world.append((rotation, translation))
            else:
                parent_rotation, parent_translation = world[parent]
                world.append(
                    (parent_rotation @ rotation, parent_translation + parent_rotation @ translation)
                )
        return world

    def frame_placement(self, q) -> tuple[ca.SX, ca.SX]:
        """Pose (R (3, 3), p (3,) m) of the operational frame in the world."""
        world = self.joint_placements_world(q)
        if self._frame_joint == 0:
            joint_rotation, joint_translation = ca.DM.eye(3), ca.DM.zeros(3)
        else:
            joint_rotation, joint_translation = world[self._frame_joint - 1]
        rotation = joint_rotation @ ca.DM(self._frame_placement.rotation)
        translation = joint_translation + joint_rotation @ ca.DM(self._frame_placement.translation)
        return rotation, translation

    def frame_position(self, q) -> ca.SX:
        """Position p(q) of the operational frame, m, world, shape (3,)."""
        return self.frame_placement(q)[1]

    def frame_jacobian(self, q) -> ca.SX:
        """World-aligned Jacobian (6, n): rows 0-2 linear (m/rad), rows 3-5 angular (-)."""
        world = self.joint_placements_world(q)
        position = self.frame_position(q)
        supporting = self._supporting_joints()
        columns = []
        for i in range(self.nq):
            if i not in supporting:
                columns.append(ca.SX.zeros(6, 1))
                continue
            rotation, translation = world[i]
            axis = rotation @ ca.DM(self._axes[i])
            columns.append(ca.vertcat(ca.cross(axis, position - translation), axis))
        return ca.horzcat(*columns)

    def _supporting_joints(self) -> set[int]:
        joints, j = set(), self._frame_joint
        while j > 0:
            joints.add(j - 1)
            j = self._parents[j - 1]
        return joints

    def frame_velocity(self, q, dq) -> tuple[ca.SX, ca.SX]:
        """World-aligned (linear m/s, angular rad/s) velocity of the frame, each (3,)."""
        twist = self.frame_jacobian(q) @ dq
        return twist[:3], twist[3:]

    def frame_drift(self, q, dq) -> ca.SX:
        """dJ·dq: the classical linear acceleration of the frame at ddq = 0, m/s², world (3,).

        Built once as a function of pure symbols (directional derivatives need them) and
        applied to any expressions ``q``, ``dq``.
        """
        if self._drift_function is None:
            q_sym, dq_sym = ca.SX.sym("q", self.nq), ca.SX.sym("dq", self.nq)
            velocity = self.frame_jacobian(q_sym)[:3, :] @ dq_sym
            self._drift_function = ca.Function(
                "frame_drift", [q_sym, dq_sym], [ca.jtimes(velocity, q_sym, dq_sym)]
            )
        return self._drift_function(q, dq)

    def frame_classical_acceleration(self, q, dq, ddq) -> ca.SX:
        """Classical linear acceleration J·ddq + dJ·dq of the frame origin, m/s², world (3,)."""
        return self.frame_jacobian(q)[:3, :] @ ddq + self.frame_drift(q, dq)

    # ---------------------------------------------------------------- dynamics
    def rnea(self, q, dq, ddq, include_gravity: bool = True, include_damping: bool = True) -> ca.SX:
        """Inverse dynamics tau = M ddq + h(q, dq), N·m, shape (n,)."""
        transforms = [_motion_transform(r, p) for r, p in self.joint_transforms(q)]
        base_acceleration = ca.vertcat(
            -ca.DM(self.gravity) if include_gravity else ca.DM.zeros(3), ca.DM.zeros(3)
        )
        velocities, accelerations, forces = [], [], []
        for i in range(self.nq):
            s = ca.DM(self.motion_subspace[i])
            parent = self._parents[i] - 1
            v_parent = ca.SX.zeros(6) if parent < 0 else velocities[parent]
            a_parent = base_acceleration if parent < 0 else accelerations[parent]
            v = transforms[i] @ v_parent + s * dq[i]
            a = transforms[i] @ a_parent + s * ddq[i] + _motion_cross(v) @ (s * dq[i])
            inertia = ca.DM(self._inertias[i])
            velocities.append(v)
            accelerations.append(a)
            forces.append(inertia @ a + _force_cross(v) @ (inertia @ v))
        tau = [None] * self.nq
        for i in reversed(range(self.nq)):
            tau[i] = ca.dot(ca.DM(self.motion_subspace[i]), forces[i])
            if self.armature[i] != 0.0:
                tau[i] = tau[i] + float(self.armature[i]) * ddq[i]
            parent = self._parents[i] - 1
            if parent >= 0:
                forces[parent] = forces[parent] + transforms[i].T @ forces[i]
        tau = ca.vertcat(*tau)
        if include_damping:
            tau = tau + ca.DM(self.damping) * dq
        return tau

    def nonlinear_effects(self, q, dq) -> ca.SX:
        """h(q, dq): Coriolis, centrifugal, gravity and damping torques, N·m, (n,)."""
        return self.rnea(q, dq, ca.SX.zeros(self.nq))

    def gravity_torque(self, q) -> ca.SX:
        """g(q): gravity torques, N·m, (n,)."""
        zeros = ca.SX.zeros(self.nq)
        return self.rnea(q, zeros, zeros, include_damping=False)

    def mass_matrix(self, q) -> ca.SX:
        """M(q), kg·m², (n, n), by RNEA columns without gravity, velocity or damping."""
        zeros = ca.SX.zeros(self.nq)
        columns = []
        for j in range(self.nq):
            unit = ca.DM.zeros(self.nq)
            unit[j] = 1.0
            columns.append(self.rnea(q, zeros, unit, include_gravity=False, include_damping=False))
        return ca.horzcat(*columns)

    def aba(self, q, dq, tau, include_gravity: bool = True, include_damping: bool = True) -> ca.SX:
        """Forward dynamics ddq = M⁻¹(tau − h(q, dq)) by the articulated-body algorithm, rad/s²."""
        if include_damping:
            tau = tau - ca.DM(self.damping) * dq
        n = self.nq
        # (R, p) of each joint in its parent; the spatial transforms are applied in structured
        # form (rotation, then shift) instead of as 6x6 products
        transforms = self.joint_transforms(q)
        velocities, bias_accelerations = [], []
        articulated_inertias, bias_forces = [], []
        for i in range(n):
            s = ca.DM(self.motion_subspace[i])
            parent = self._parents[i] - 1
            v_parent = ca.SX.zeros(6) if parent < 0 else velocities[parent]
            v = (s * dq[i]) if parent < 0 else _motion_to_child(*transforms[i], v_parent) + s * dq[i]
            inertia = ca.DM(self._inertias[i])
            velocities.append(v)
            bias_accelerations.append(_motion_cross(v) @ (s * dq[i]))
            articulated_inertias.append(ca.SX(inertia))
            bias_forces.append(_force_cross(v) @ (inertia @ v))
        u_vectors, d_scalars, u_scalars = [None] * n, [None] * n, [None] * n
        for i in reversed(range(n)):
            s = ca.DM(self.motion_subspace[i])
            inertia = articulated_inertias[i]
            u_vectors[i] = inertia @ s
            d_scalars[i] = ca.dot(s, u_vectors[i])
            if self.armature[i] != 0.0:
                d_scalars[i] = d_scalars[i] + float(self.armature[i])
            u_scalars[i] = tau[i] - ca.dot(s, bias_forces[i])
            parent = self._parents[i] - 1
            if parent >= 0:
                projected = inertia - (u_vectors[i] @ u_vectors[i].T) / d_scalars[i]
                projected_bias = (
                    bias_forces[i]
                    + projected @ bias_accelerations[i]
                    + u_vectors[i] * (u_scalars[i] / d_scalars[i])
                )
                articulated_inertias[parent] = articulated_inertias[parent] + _inertia_to_parent(
                    *transforms[i], projected
                )
                bias_forces[parent] = bias_forces[parent] + _force_to_parent(*transforms[i], projected_bias)
        base_acceleration = ca.vertcat(
            -ca.DM(self.gravity) if include_gravity else ca.DM.zeros(3), ca.DM.zeros(3)
        )
        accelerations, ddq = [None] * n, [None] * n
        for i in range(n):
            s = ca.DM(self.motion_subspace[i])
            parent = self._parents[i] - 1
            a_parent = base_acceleration if parent < 0 else accelerations[parent]
            a = _motion_to_child(*transforms[i], a_parent) + bias_accelerations[i]
            ddq[i] = (u_scalars[i] - ca.dot(u_vectors[i], a)) / d_scalars[i]
            accelerations[i] = a + ca.DM(self.motion_subspace[i]) * ddq[i]
        return ca.vertcat(*ddq)

    def forward_dynamics(self, q, dq, tau, force=None) -> ca.SX:
        """ddq = M⁻¹(tau + Jᵀf − h), with an optional force ``f`` (N, world, (3,)) at the frame."""
        if force is not None:
            tau = tau + self.frame_jacobian(q)[:3, :].T @ force
        return self.aba(q, dq, tau)

    def inverse_mass_times(self, q, tau) -> ca.SX:
        """M(q)⁻¹·tau (an ABA without gravity, velocity or damping), (n,) or (n, k)."""
        zeros = ca.SX.zeros(self.nq)
        if tau.shape[1] == 1:
            return self.aba(q, zeros, tau, include_gravity=False, include_damping=False)
        return ca.horzcat(
            *[
                self.aba(q, zeros, tau[:, j], include_gravity=False, include_damping=False)
                for j in range(tau.shape[1])
            ]
        )
