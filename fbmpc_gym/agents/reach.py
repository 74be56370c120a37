"""The reach reference the MPC agents plan with at the start of an episode.

The task's position reference is the contact target from t = 0 (a step), and the tool must
also turn to point down. Handed to a 15 ms horizon, that step (about 10 cm and 15° here) makes
the first plans saturate the wrist torques and drive the wrist joints past their velocity
limits (``docs/tuning.md``, "The reach"). With ``reach="minimum_jerk"`` the agents instead track a minimum-jerk path from
the pose they measure at the episode's first step to the target pose, over the reach phase
[0, ``task.reach_end``): position along the straight line, orientation along the geodesic,
both with the profile

    s(τ) = 10τ³ − 15τ⁴ + 6τ⁵,  τ = t / T,

which starts and ends at rest (zero velocity and acceleration). Its peak speed is 1.875·d/T: for
d = 0.1 m over T = 0.5 s, 0.375 m/s, and 0.98 rad/s for a 15° turn. The env's own reference
(rewards, metrics) is unchanged: this is the controller's plan, from where the robot really is.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
import pinocchio as pin

__all__ = ["REACH_PROFILES", "ReachProfile", "ReachReference", "minimum_jerk", "minimum_jerk_rate"]

ReachProfile = Literal["minimum_jerk", "step"]
REACH_PROFILES: tuple[str, ...] = ("minimum_jerk", "step")
"""Legal values of the agents' ``reach``: a minimum-jerk path, or the task's step."""


def minimum_jerk(tau: float | np.ndarray) -> float | np.ndarray:
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ for τ clipped to [0, 1] (dimensionless), of a float or, element
    by element, of an array."""
    # a float takes min/max: np.clip costs about a microsecond on the reach's per-step path
    tau = np.clip(tau, 0.0, 1.0) if isinstance(tau, np.ndarray) else min(max(tau, 0.0), 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


def minimum_jerk_rate(tau: float) -> float:
    """ds/dτ = 30τ²(1 − τ)² of :func:`minimum_jerk` (dimensionless): 0 outside [0, 1], where
    the path rests at its start or its end."""
    if not 0.0 < tau < 1.0:
        return 0.0
    return 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau)


@dataclasses.dataclass(frozen=True)
class ReachReference:
    """A minimum-jerk path of the contact frame from a start pose to a target pose.

    :ivar start_position: contact-frame position at t = 0, m, world, shape (3,).
    :ivar start_rotation: its orientation, shape (3, 3).
    :ivar target_position: position at the end of the reach, m, shape (3,).
    :ivar target_rotation: orientation at the end of the reach, shape (3, 3).
    :ivar duration: time to reach the target, s (> 0).
    :ivar start_time: time of the start pose, s (the path ends at ``start_time + duration``).
    """

    start_position: np.ndarray
    start_rotation: np.ndarray
    target_position: np.ndarray
    target_rotation: np.ndarray
    duration: float
    start_time: float = 0.0

    @property
    def end_time(self) -> float:
        """When the path reaches the target, s."""
        return self.start_time + self.duration

    def __post_init__(self) -> None:
        if not self.duration > 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration}")
        # the rotation from start to target, as a rotation vector in the start frame
        object.__setattr__(
            self, "_rotation_vector", pin.log3(self.start_rotation.T @ self.target_rotation)
        )

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference pose at time ``t`` (s): position (3,) m and rotation (3, 3)."""
        s = minimum_jerk((t - self.start_time) / self.duration)
        position = self.start_position + s * (self.target_position - self.start_position)
        rotation = self.start_rotation @ pin.exp3(s * self._rotation_vector)
        return position, rotation

    def velocity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The time derivative of :meth:`at` at ``t`` (s): linear velocity (3,) m/s and angular
        velocity (3,) rad/s, both world; zero before ``start_time`` and after ``end_time``."""
        rate = minimum_jerk_rate((t - self.start_time) / self.duration) / self.duration
        linear = rate * (self.target_position - self.start_position)
        # the turn is about one fixed axis, which exp3 leaves where it is: the world rate is
        # that axis in the start frame, times ds/dt
        angular = rate * (self.start_rotation @ self._rotation_vector)
        return linear, angular


def measured_reach(model: pin.Model, data: pin.Data, frame_id: int, q: np.ndarray, t: float,
                   task: Any, target_rotation: np.ndarray) -> ReachReference | None:
    """The path a controller follows from the pose it measures at an episode's first step.

    :param model: the arm's Pinocchio model, with ``data`` its data (overwritten).
    :param frame_id: the contact frame's id.
    :param q: the measured joint positions, rad.
    :param t: the time of the measurement, s.
    :param task: the task (``reach_end`` s, ``position_reference(t)`` m).
    :param target_rotation: the contact frame's orientation at the end of the reach, (3, 3).
    :return: the minimum-jerk path from the contact frame's pose at ``q`` to the task's target at
        ``task.reach_end``; None from ``task.reach_end`` on.
    """
    if t >= task.reach_end:
        return None
    pin.framesForwardKinematics(model, data, q)
    placement = data.oMf[frame_id]
    return ReachReference(
        start_position=placement.translation.copy(),
        start_rotation=placement.rotation.copy(),
        target_position=task.position_reference(task.reach_end),
        target_rotation=target_rotation,
        duration=task.reach_end - t,
        start_time=t,
    )
