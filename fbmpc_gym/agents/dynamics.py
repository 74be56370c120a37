"""The three discrete-time dynamics models of the paper (Table I), over one small interface.

Each model maps a state ``x`` and control ``u`` (and a per-node parameter vector ``p`` whose
first entry switches the contact model on) to the next state, and exposes the quantities the
common cost needs: joint positions and velocities, the joint torque acting on the robot, the
predicted normal contact force, and the model's own extra cost residual.

Symbols (n = number of joints):

===========  ==========  ==========  ===============================================================
symbol       shape       unit        meaning
===========  ==========  ==========  ===============================================================
q, dq        (n,)        rad, rad/s  joint positions and velocities
tau          (n,)        N·m         joint torque acting on the robot
w            (n,)        N·m         unfiltered torque command (torque-feedback control)
lam          ()          N           normal contact force on the tool along world +z
x            (nx,)       mixed       state: (q, dq), (q, dq, tau) or (q, dq, lam)
u            (n,)        N·m         control: tau, w or tau
dt           ()          s           OCP node duration
alpha        ()          -           low-pass discrete pole exp(-2π·f_c·dt)
K, B         ()          N/m, N·s/m  soft-contact stiffness and damping of the MPC's model
===========  ==========  ==========  ===============================================================

Integration is semi-implicit Euler on (q, dq) (paper Eq. 8, 14, 24): dq⁺ = dq + dt·ddq,
q⁺ = q + dt·dq⁺; the torque filter uses its exact zero-order-hold form (Eq. 13) and the force
explicit Euler (Eq. 24).
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca

from fbmpc_gym.agents.symbolic import SymbolicRobot

__all__ = [
    "ContactDynamicsModel",
    "DynamicsRigidContact",
    "DynamicsLowPassActuation",
    "DynamicsSoftContact",
]


@dataclasses.dataclass(frozen=True)
class StepOutputs:
    """Symbolic quantities of one node, for the costs.

    :ivar x_next: next state (nx,).
    :ivar tau: joint torque acting on the robot at this node (n,), N·m.
    :ivar force: predicted normal contact force (scalar), N.
    :ivar force_rate: its time derivative (scalar), N/s, or None if the model has none.
    """

    x_next: ca.SX
    tau: ca.SX
    force: ca.SX
    force_rate: ca.SX | None


class ContactDynamicsModel:
    """Base of the three models: shared rigid-body parts and the interface the OCP uses.

    :param robot: symbolic robot (its operational frame is the contact frame).
    :param dt: OCP node duration, s.
    :ivar nx: state dimension. :ivar nu: control dimension. :ivar nq: joint count.
    """

    name: str = ""

    def __init__(self, robot: SymbolicRobot, dt: float) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.robot = robot
        self.dt = float(dt)
        self.nq = robot.nq
        self.nu = robot.nq

    def split_state(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX | None]:
        """(q, dq, extra) where extra is tau, lam or None."""
        n = self.nq
        extra = x[2 * n :] if x.shape[0] > 2 * n else None
        return x[:n], x[n : 2 * n], extra

    def _integrate(self, q: ca.SX, dq: ca.SX, ddq: ca.SX) -> ca.SX:
        dq_next = dq + self.dt * ddq
        return ca.vertcat(q + self.dt * dq_next, dq_next)

    def _rigid_acceleration(self, q, dq, tau, contact_active, baumgarte_gain):
        """Joint acceleration and normal force of the rigid 1D contact along world z (Eq. 4).

        With contact inactive the force is 0 and the dynamics are free.
        The constraint is p̈z + baumgarte_gain·ṗz = 0.
        """
        robot = self.robot
        ddq_free = robot.aba(q, dq, tau)
        jz = robot.frame_jacobian(q)[2, :]
        minv_jzt = robot.inverse_mass_times(q, jz.T)
        drift_z = robot.frame_drift(q, dq)[2]
        velocity_z = jz @ dq
        free_acc_z = jz @ ddq_free + drift_z + baumgarte_gain * velocity_z
        force = -contact_active * free_acc_z / (jz @ minv_jzt)
        return ddq_free + minv_jzt * force, force

    extra_size: int = 0
    """Size of the formulation's extra cost residual (Eq. 28/29); 0 for none."""

    def step(self, x: ca.SX, u: ca.SX, contact_active: ca.SX) -> StepOutputs:
        """Symbolic next state and cost quantities; ``contact_active`` is 0 or 1."""
        raise NotImplementedError

    def extra_residual(self, u: ca.SX, out: StepOutputs, tau_gravity: ca.SX) -> ca.SX | None:
        """Unweighted extra cost residual of the formulation, or None (classical)."""
        return None

    def terminal_force(self, x: ca.SX, contact_active: ca.SX) -> ca.SX | None:
        """Predicted normal force at a node without control, or None if it needs one."""
        return None

    def with_plant_torque(self, x: ca.SX, torque: ca.SX) -> ca.SX:
        """The state with the torque acting on the plant set to ``torque`` (delay prediction)."""
        return x


class DynamicsRigidContact(ContactDynamicsModel):
    """Classical MPC: x = (q, dq), u = tau, rigid contact; the force is an output λʳ(x, u)."""

    name = "classical"

    def __init__(self, robot: SymbolicRobot, dt: float, baumgarte_gain: float = 10.0) -> None:
        super().__init__(robot, dt)
        self.nx = 2 * self.nq
        self.baumgarte_gain = float(baumgarte_gain)
        """Velocity gain of the contact stabilisation p̈z + gain·ṗz = 0, 1/s."""

    def step(self, x, u, contact_active):
        q, dq, _ = self.split_state(x)
        ddq, force = self._rigid_acceleration(q, dq, u, contact_active, self.baumgarte_gain)
        return StepOutputs(self._integrate(q, dq, ddq), u, force, None)


class DynamicsLowPassActuation(ContactDynamicsModel):
    """Torque-feedback MPC: x = (q, dq, tau), u = w, tau⁺ = alpha·tau + (1 − alpha)·w.

    The rigid-body part uses the filtered torque of the state, so the rigid contact force
    λʳ(x) no longer depends on the control (Eq. 10-14).
    """

    name = "torque"

    def __init__(
        self,
        robot: SymbolicRobot,
        dt: float,
        cutoff_frequency: float = 50.0,
        baumgarte_gain: float = 10.0,
    ) -> None:
        super().__init__(robot, dt)
        if not cutoff_frequency > 0:
            raise ValueError(f"cutoff_frequency must be > 0 Hz, got {cutoff_frequency}")
        self.nx = 3 * self.nq
        self.cutoff_frequency = float(cutoff_frequency)
        """Low-pass cut-off f_c, Hz."""
        self.alpha = math.exp(-2.0 * math.pi * cutoff_frequency * dt)
        """Discrete filter pole exp(-2π f_c dt), dimensionless."""
        self.baumgarte_gain = float(baumgarte_gain)

    def step(self, x, u, contact_active):
        q, dq, tau = self.split_state(x)
        ddq, force = self._rigid_acceleration(q, dq, tau, contact_active, self.baumgarte_gain)
        tau_next = self.alpha * tau + (1.0 - self.alpha) * u
        return StepOutputs(ca.vertcat(self._integrate(q, dq, ddq), tau_next), tau, force, None)

    @property
    def extra_size(self) -> int:
        return self.nq

    def extra_residual(self, u, out, tau_gravity):
        """w − τg (Eq. 28)."""
        return u - tau_gravity

    def terminal_force(self, x, contact_active):
        # λʳ(x) does not depend on the control: evaluate it with w = 0
        return self.step(x, ca.SX.zeros(self.nu), contact_active).force

    def with_plant_torque(self, x, torque):
        return ca.vertcat(x[: 2 * self.nq], torque)


class DynamicsSoftContact(ContactDynamicsModel):
    """Force-feedback MPC: x = (q, dq, lam), u = tau, visco-elastic 1D contact along world z.

    ddq = M⁻¹(tau − h + J_zᵀ·lam) and laṁ = −K·ṗz − B·p̈z (Eq. 18-20); lam is a state,
    independent of (q, dq) at each node (Eq. 22). Before contact the force is frozen.
    """

    name = "force"

    def __init__(
        self, robot: SymbolicRobot, dt: float, stiffness: float = 1e3, damping: float = 1e2
    ) -> None:
        super().__init__(robot, dt)
        if not stiffness > 0 or not damping >= 0:
            raise ValueError(
                f"stiffness must be > 0 N/m and damping >= 0 N·s/m, got {stiffness}, {damping}"
            )
        self.nx = 2 * self.nq + 1
        self.stiffness = float(stiffness)
        """Contact stiffness K of the MPC's model, N/m."""
        self.damping = float(damping)
        """Contact damping B of the MPC's model, N·s/m."""

    def step(self, x, u, contact_active):
        q, dq, force = self.split_state(x)
        robot = self.robot
        jz = robot.frame_jacobian(q)[2, :]
        ddq = robot.aba(q, dq, u + contact_active * jz.T * force)
        velocity_z = jz @ dq
        acceleration_z = jz @ ddq + robot.frame_drift(q, dq)[2]
        force_rate = contact_active * (-self.stiffness * velocity_z - self.damping * acceleration_z)
        x_next = ca.vertcat(self._integrate(q, dq, ddq), force + self.dt * force_rate)
        return StepOutputs(x_next, u, force, force_rate)

    extra_size = 1

    def extra_residual(self, u, out, tau_gravity):
        """laṁ (Eq. 29)."""
        return out.force_rate

    def terminal_force(self, x, contact_active):
        return x[2 * self.nq]
