"""The circle-start prefilter: the position reference the MPC agents plan with around the
start of the circle.

At ``task.circle_start`` (t₀) the task's p̄(t) starts a circle of radius r at ω rad/s from
rest: p̄ is continuous but its velocity steps from 0 to v₀ = r·ω (0.21 m/s at 3 rad/s, 0.42 m/s
at 6 rad/s). With :class:`CircleStartConfig` ``profile="smooth"`` the agents instead plan with
a reference that runs along the same circle on a smoothed clock

    p̃(t) = p̄(t₀ + σ(t)),

where σ is the ramp max(t − t₀, 0) with its kink rounded over the window [t₀ − T/2, t₀ + T/2]
(T = ``duration``): σ' = s(τ), τ = (t − t₀ + T/2) / T, with s the minimum-jerk step
10τ³ − 15τ⁴ + 6τ⁵ of :mod:`fbmpc_gym.agents.reach`. So

* p̃ = p̄ outside the window (σ = 0 before it; after it σ = t − t₀, since s is symmetric
  about τ = 1/2 and the area it misses in the first half equals the area it adds in the
  second);
* p̃, its velocity and its acceleration (and the jerk) are continuous: the speed along the
  circle rises from 0 to v₀ as v₀·s(τ), its derivative as v₀·s'(τ)/T, both starting and
  ending at rest;
* the reference stays on the circle: only its timing moves. The lead of p̄ over p̃ along the
  circle is v₀·(max(t − t₀, 0) − σ(t)), largest at t₀ with v₀·T·∫₀^½ s = 5·v₀·T/64 (a linear
  ramp would cost v₀·T/8); the distance |p̃ − p̄| is its chord,
  2r·sin(ω·5T/128): 3.3 mm for T = 0.2 s at 3 rad/s, 6.5 mm at 6 rad/s.

The reference starts to move T/2 before t₀, in the contact phase, whose translation weight c₄
is low (50 for the force-feedback MPC, 4.93e4 in the circle): with
:attr:`CircleStartConfig.move_weight_ramp` (the default) the agents' circle weight ramp
(``MPCWeights.translation_circle_ramp``) starts there too, at t₀ − T/2, so that the moving
reference is tracked; without it the tool does not follow the first half and catches up at
t₀ with the same torque pulse (``docs/controllers.md``).

The env's own p̄ (rewards,
metrics) is unchanged: this is the controllers' plan, like the reach path. One object is
shared by all three MPCs (paper Fig. 1: one OCP, one solver; the stage only changes the p̄ the
OCP's nodes track). ``profile="step"`` (the default) is the task's reference unchanged: nothing
changes for the shipped controllers.

Symbols:

======  =====  ===================================================================
symbol  unit   meaning
======  =====  ===================================================================
t₀      s      ``task.circle_start``
T       s      :attr:`CircleStartConfig.duration`, the window's length
σ       s      the smoothed clock of the circle (0 before the window)
v₀      m/s    r·ω, the circle's speed
======  =====  ===================================================================
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np

from fbmpc_gym.agents.reach import minimum_jerk

__all__ = ["CIRCLE_START_PROFILES", "CircleStartConfig", "CircleStartReference",
           "smoothed_clock", "smoothed_clock_rate", "LEAD_FACTOR"]

CircleStartProfile = Literal["step", "smooth"]
CIRCLE_START_PROFILES: tuple[str, ...] = ("step", "smooth")
"""Legal values of :attr:`CircleStartConfig.profile`."""

LEAD_FACTOR = 5.0 / 64.0
"""max(t − t₀, 0) − σ(t) at its largest (t = t₀), over T: ∫₀^½ (10τ³ − 15τ⁴ + 6τ⁵) dτ."""


def _integral_of_minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """∫₀^τ s(u) du = 2.5τ⁴ − 3τ⁵ + τ⁶ for τ in [0, 1] (1/2 at τ = 1)."""
    return tau ** 4 * (2.5 + tau * (-3.0 + tau))


def smoothed_clock(times: np.ndarray, start: float, duration: float) -> np.ndarray:
    """σ(t), s: max(t − ``start``, 0) with its kink rounded over
    [start − duration/2, start + duration/2] (module docstring); ``duration`` 0 is the ramp."""
    times = np.asarray(times, dtype=float)
    ramp = np.maximum(times - start, 0.0)
    if duration <= 0.0:
        return ramp
    tau = (times - start + 0.5 * duration) / duration
    inside = (tau > 0.0) & (tau < 1.0)
    smooth = duration * _integral_of_minimum_jerk(np.clip(tau, 0.0, 1.0))
    return np.where(inside, smooth, ramp)


def smoothed_clock_rate(times: np.ndarray, start: float, duration: float) -> np.ndarray:
    """dσ/dt (dimensionless): s(τ) in the window, 0 before it, 1 after."""
    times = np.asarray(times, dtype=float)
    if duration <= 0.0:
        return (times >= start).astype(float)
    return minimum_jerk((times - start + 0.5 * duration) / duration)


@dataclasses.dataclass(frozen=True)
class CircleStartConfig:
    """Settings of the :class:`CircleStartReference` (s)."""

    profile: CircleStartProfile = "step"
    """``"step"``: the task's p̄ (the circle starts at full speed; off); ``"smooth"``: the
    smoothed clock of the module docstring."""
    duration: float = 0.2
    """T, the length of the window centred on ``circle_start``, s (> 0)."""
    move_weight_ramp: bool = True
    """Whether the agents' circle weight ramp (``MPCWeights.translation_circle_ramp``, from
    the contact phase's low c₄ to the circle's) starts where p̃ starts to move, t₀ − T/2,
    instead of at t₀ (when ``profile="smooth"``). Without it the first half of p̃ is tracked
    with the contact phase's c₄ (50 for the force-feedback MPC, against 4.93e4 in the circle):
    the tool does not follow, and the lag is caught up at t₀ as with the step."""

    def __post_init__(self) -> None:
        if self.profile not in CIRCLE_START_PROFILES:
            raise ValueError(f"profile must be one of {CIRCLE_START_PROFILES}, got {self.profile!r}")
        if isinstance(self.duration, bool) or not isinstance(self.duration, (int, float)):
            raise TypeError(f"duration must be a real number, s, got {self.duration!r}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"duration must be finite and > 0 s, got {self.duration}")
        if not isinstance(self.move_weight_ramp, (bool, np.bool_)):
            raise TypeError(f"move_weight_ramp must be a bool, got {self.move_weight_ramp!r}")


class CircleStartReference:
    """The prefiltered position reference of one controller; the same class for every MPC.

    :param config: the settings.
    :param task: the task (``circle_start`` s, ``position_reference(t)`` m and, vectorised,
        ``references(times)``).
    """

    def __init__(self, config: CircleStartConfig, task: Any) -> None:
        if not isinstance(config, CircleStartConfig):
            raise TypeError(f"circle_start must be a CircleStartConfig, got {type(config).__name__}")
        self.config = config
        self.task = task
        self.active = (config.profile == "smooth" and not getattr(task, "hold_still", False)
                       and float(task.circle_angular_speed) != 0.0
                       and float(task.circle_radius) > 0.0)
        """Whether the stage changes anything (off for the step, a held-still task or a
        circle of zero speed or radius)."""
        start = float(task.circle_start)
        half = 0.5 * config.duration
        self.window = (start - half, start + half)
        """[t₀ − T/2, t₀ + T/2), s: where p̃ differs from p̄."""

    @property
    def weight_ramp_start(self) -> float:
        """Where the agents' circle weight ramp starts, s: t₀ − T/2 when the stage is active
        and moves it (:attr:`CircleStartConfig.move_weight_ramp`), else t₀."""
        if self.active and self.config.move_weight_ramp:
            return self.window[0]
        return float(self.task.circle_start)

    @property
    def max_lead(self) -> float:
        """The largest lag of p̃'s clock behind p̄'s, s: 5T/64 at t₀."""
        return LEAD_FACTOR * self.config.duration

    @property
    def max_deviation(self) -> float:
        """max |p̃ − p̄|, m: the chord 2r·sin(ω·5T/128) (0 when the stage is off)."""
        if not self.active:
            return 0.0
        task = self.task
        return float(2.0 * task.circle_radius
                     * abs(math.sin(0.5 * task.circle_angular_speed * self.max_lead)))

    def inside(self, times: np.ndarray) -> np.ndarray:
        """Which of ``times`` (s) lie in :attr:`window` (always none when not active)."""
        times = np.asarray(times, dtype=float)
        if not self.active:
            return np.zeros(times.shape, dtype=bool)
        return (times > self.window[0]) & (times < self.window[1])

    def clock(self, times: np.ndarray) -> np.ndarray:
        """The times of p̄ that p̃ shows at ``times`` (s): t₀ + σ(t) in the window, t outside."""
        times = np.asarray(times, dtype=float)
        inside = self.inside(times)
        start = float(self.task.circle_start)
        return np.where(inside, start + smoothed_clock(times, start, self.config.duration), times)

    def positions(self, times: np.ndarray) -> np.ndarray:
        """p̃ at ``times`` (s, shape (T,)), m, shape (T, 3): the task's p̄ bit for bit outside
        the window."""
        times = np.asarray(times, dtype=float)
        p_ref, _, _ = self.task.references(self.clock(times))
        return p_ref

    def overwrite(self, p_ref: np.ndarray, times: np.ndarray) -> None:
        """Replace, in ``p_ref`` ((T, 3) m, p̄ at ``times`` s), the rows in the window by p̃."""
        if not self.active:  # the shipped default: nothing to do on the node-parameter path
            return
        inside = np.flatnonzero(self.inside(times))
        if inside.size:
            p_ref[inside] = self.positions(np.asarray(times, dtype=float)[inside])

    def velocities(self, times: np.ndarray) -> np.ndarray:
        """dp̃/dt at ``times`` (s), m/s, shape (T, 3): σ'(t)·ṗ̄(t₀ + σ(t))."""
        times = np.asarray(times, dtype=float)
        clock = self.clock(times)
        rate = np.where(self.inside(times),
                        smoothed_clock_rate(times, float(self.task.circle_start),
                                            self.config.duration), 1.0)
        return rate[:, None] * np.array([self.task.velocity_reference(c) for c in clock])
