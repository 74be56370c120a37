"""Tiny analytic stage models for tests and benchmarks of the OCP solver.

:class:`ToyArmModel` is a planar chain of ``n_joints`` coupled pendulums with an optional
first-order low-pass actuation (the torque-feedback state shape), semi-implicit Euler::

    qdd = D(q) (tau - g_c sin(q) - c sum_j sin(q_i - q_j) - d dq)
    D(q)_ij = delta_ij - 0.1 cos(q_i - q_j) / n          (a configuration-dependent inverse inertia)
    dq+ = dq + dt qdd,   q+ = q + dt dq+,   tau+ = alpha tau + (1 - alpha) u   (low-pass only)

State x = (q, dq) or (q, dq, tau), control u = tau or the unfiltered torque w. Residuals
(weights and dt inside, all in SI units of rad, rad/s, N·m, m)::

    r_k = sqrt(dt) * ( w_q (q - q_ref),  w_v dq,  w_u u,  p[2] (ee(q) - p[0:2]) )
    r_N = ( w_qN (q - q_ref),  w_vN dq,  p[2] (ee(q) - p[0:2]) )

with ee(q) the planar chain tip (links of length 1/n, angles the cumulative sums of q). The
parameters per node are p = (target_x, target_y, tip_weight) (n_params = 3).

======  ===========  ======================================
symbol  dimension    meaning
======  ===========  ======================================
q, dq   n_joints     joint angles (rad), velocities (rad/s)
tau     n_joints     filtered torque (N·m), low-pass only
u       n_joints     torque or unfiltered torque w (N·m)
p       3            tip target (m, m) and tip weight (-)
======  ===========  ======================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["ToyArmModel"]


@dataclass(frozen=True)
class ToyArmModel:
    """Coupled planar pendulum chain, optionally with low-pass actuation (see module doc).

    nx = 2 n_joints (3 n_joints with low-pass), nu = n_joints, n_params = 3.
    """

    n_joints: int = 2
    """Number of joints."""
    lowpass: bool = False
    """Augment the state with a first-order filtered torque (cut-off ``cutoff_hz``)."""
    dt: float = 0.01
    """Integration step in s."""
    gravity: float = 9.81
    """Gravity-like stiffness g_c in 1/s^2."""
    coupling: float = 2.0
    """Joint coupling c in 1/s^2."""
    damping: float = 0.5
    """Viscous damping d in 1/s."""
    cutoff_hz: float = 50.0
    """Low-pass cut-off frequency in Hz."""
    posture_weight: float = 1.0
    """w_q."""
    velocity_weight: float = 0.3
    """w_v."""
    control_weight: float = 0.1
    """w_u."""
    terminal_posture_weight: float = 3.0
    """w_qN."""
    terminal_velocity_weight: float = 1.0
    """w_vN."""

    @property
    def nx(self) -> int:
        """State dimension."""
        return (3 if self.lowpass else 2) * self.n_joints

    @property
    def nu(self) -> int:
        """Control dimension."""
        return self.n_joints

    @property
    def n_params(self) -> int:
        """Parameters per node: tip target (x, y) and tip weight."""
        return 3

    def tip(self, q: ca.SX) -> ca.SX:
        """Planar chain tip position, shape (2, 1), in m."""
        n = self.n_joints
        angle = ca.SX(0)
        px, py = ca.SX(0), ca.SX(0)
        for i in range(n):
            angle = angle + q[i]
            px = px + ca.cos(angle) / n
            py = py + ca.sin(angle) / n
        return ca.vertcat(px, py)

    def _split(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX | None]:
        n = self.n_joints
        return x[:n], x[n : 2 * n], (x[2 * n :] if self.lowpass else None)

    def discrete_dynamics(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """Semi-implicit Euler step, shape (nx, 1)."""
        n = self.n_joints
        q, dq, tau_state = self._split(x)
        tau = tau_state if self.lowpass else u
        diff = ca.repmat(q, 1, n) - ca.repmat(q.T, n, 1)  # q_i - q_j
        coupling = ca.sum2(ca.sin(diff))
        inv_inertia = ca.SX.eye(n) - 0.1 * ca.cos(diff) / n
        qdd = ca.mtimes(inv_inertia, tau - self.gravity * ca.sin(q) - self.coupling * coupling - self.damping * dq)
        dq_next = dq + self.dt * qdd
        q_next = q + self.dt * dq_next
        if not self.lowpass:
            return ca.vertcat(q_next, dq_next)
        a = math.exp(-2 * math.pi * self.cutoff_hz * self.dt)
        return ca.vertcat(q_next, dq_next, a * tau_state + (1 - a) * u)

    def _q_ref(self) -> ca.DM:
        return ca.DM(np.linspace(0.3, -0.3, self.n_joints))

    def running_residual(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """Running residual (posture, velocity, control, tip), scaled by sqrt(dt)."""
        q, dq, _ = self._split(x)
        s = math.sqrt(self.dt)
        return s * ca.vertcat(
            self.posture_weight * (q - self._q_ref()),
            self.velocity_weight * dq,
            self.control_weight * u,
            p[2] * (self.tip(q) - p[0:2]),
        )

    def terminal_residual(self, x: ca.SX, p: ca.SX) -> ca.SX:
        """Terminal residual (posture, velocity, tip)."""
        q, dq, _ = self._split(x)
        return ca.vertcat(
            self.terminal_posture_weight * (q - self._q_ref()),
            self.terminal_velocity_weight * dq,
            p[2] * (self.tip(q) - p[0:2]),
        )

    def default_params(self, horizon: int, target: tuple[float, float] = (0.3, 0.6), tip_weight: float = 3.0) -> np.ndarray:
        """Constant parameters for all N + 1 nodes, shape (N + 1, 3)."""
        return np.tile(np.array([target[0], target[1], tip_weight], dtype=float), (horizon + 1, 1))
