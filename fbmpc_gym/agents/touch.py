"""Touch detection: the stage that starts the contact phase at the measured first touch.

The task's schedule switches the controllers' contact (the rigid constraint, the soft model,
the contact weights, the force reference) on at ``approach_end`` (1 s). The tool does not
touch the table then: in the paper preset it often rests on it during the approach already
(0.55-0.65 s), and a model that switches on later pulls it off and lands it again; on a slow
arm it is still millimetres above the table at 1 s and the contact model, switched on in free
space, throws it down. :class:`TouchStage` is one object shared by every controller (the three
MPCs and the impedance baseline), like the state estimator: it watches one scalar signal, the
normal force on the tool (N, positive when the tool pushes), and latches the time of the
first touch; the contact phase starts there.

What the signal is depends on what the controller observes (:class:`TouchSignal`):

* ``"force"``: the F/T reading λ̂ (the force-feedback MPC; any controller on an env whose
  observation has ``force``);
* ``"torque"``: the torque signature, the normal force that explains the joint-velocity
  mismatch of the controller's own free-space model over one control period,

      λ̃ = Λz · Jz (dq − dq_model) / dt,      Λz = 1 / (Jz M⁻¹ Jzᵀ),

  with dq_model the velocity the model predicts from the previous state and the torque that
  acted (the command in flight, or the sensed τ̂ of the torque-feedback MPC), i.e. the
  external torque residual projected on the contact normal. It is low-passed at
  :attr:`TouchConfig.signature_cutoff_hz` and a slow baseline (cutoff
  :attr:`TouchConfig.baseline_cutoff_hz`) is subtracted, which removes what the model misses
  all the time (actuation gain and bias, joint friction, the arm's gravity error).

The detector is a latched Schmitt trigger with a dwell: samples at or above
:attr:`~TouchConfig.threshold_n` count up, samples below :attr:`~TouchConfig.release_n`
restart the count, samples in between hold it; the touch is the sample at which the count
reaches the dwell. A one-sample spike does not touch; noise around the threshold cannot
chatter the contact phase, which never switches back within an episode. It is armed from the
end of the reach (``task.reach_end``): the reach's own accelerations are not a touch. If no
touch is detected by ``approach_end + timeout_s`` the contact phase starts anyway (a missed
touch must not stall the task).

From the touch on, every node of a plan is in contact (the contact phase's weights, the
contact model on), and the force reference is the task's with its initial ramp moved to the
touch (:meth:`TouchStage.force_reference`): held at ``force_initial`` from an early touch until
``approach_end``, where the task's ramp takes over (the env's λ̄ from then on); after a late
touch it rises from ``force_initial`` at the ramp's slope, for the ramp's duration, never above
the task's λ̄.

``TouchConfig(source="schedule")`` is the schedule as before: the contact phase starts at
``approach_end`` and the stage does nothing else.

Symbols:

==========  =========  ======  ================================================================
symbol      shape      unit    meaning
==========  =========  ======  ================================================================
λ̂, λ̃        ()         N       measured normal force; its torque signature
Jz          (n,)       m       world-z row of the contact frame's translational Jacobian
M           (n, n)     kg·m²   joint-space inertia
Λz          ()         kg      the arm's effective mass along z at the contact frame
dt          ()         s       control period
t_c         ()         s       the detected touch
==========  =========  ======  ================================================================
"""

from __future__ import annotations

import bisect

import dataclasses
import math
from typing import Literal

import numpy as np

from fbmpc_gym.agents._config import check_nonnegative_fields

__all__ = ["TOUCH_SIGNALS", "TOUCH_SOURCES", "TouchConfig", "TouchStage", "TouchState", "commands_acted"]



def commands_acted(sent_times: list[float], t: float, control_dt: float, delay: float) -> int:
    """How many of the commands sent at ``sent_times`` (s, increasing) had begun to act over
    the period [t − control_dt, t) of the torque signature: those sent at least half a period
    plus ``delay`` (s) before ``t``. The last of them is the command that acted."""
    return bisect.bisect_right(sent_times, t - 0.5 * control_dt - delay + 1e-9)


TouchSource = Literal["touch", "schedule"]
TOUCH_SOURCES: tuple[str, ...] = ("touch", "schedule")
"""Legal values of :attr:`TouchConfig.source`."""
TouchSignal = Literal["force", "torque"]
TOUCH_SIGNALS: tuple[str, ...] = ("force", "torque")
"""What a controller's touch stage watches: the F/T reading or the torque signature."""


@dataclasses.dataclass(frozen=True)
class TouchConfig:
    """Settings of the :class:`TouchStage` (N, s, Hz)."""

    source: TouchSource = "touch"
    """``"touch"``: the contact phase starts at the detected touch; ``"schedule"``: at the
    task's ``approach_end``, as the paper's controllers do (VIII-B2)."""
    force_threshold_n: float = 1.0
    """λ̂ at or above which a sample counts towards a touch, N."""
    force_release_n: float = 0.3
    """λ̂ below which the count restarts, N (<= ``force_threshold_n``: the hysteresis)."""
    signature_threshold_n: float = 3.5
    """The torque signature at or above which a sample counts towards a touch, N."""
    signature_release_n: float = 1.0
    """The signature below which the count restarts, N (<= ``signature_threshold_n``)."""
    dwell_s: float = 0.006
    """How long the count must last, s (rounded up to whole control periods, at least one)."""
    signature_cutoff_hz: float = 30.0
    """Low-pass of the torque signature λ̃, Hz."""
    baseline_cutoff_hz: float = 2.0
    """Low-pass of the signature's slow baseline, subtracted from it, Hz."""
    timeout_s: float = 0.5
    """After ``approach_end``, the contact phase starts without a detected touch, s."""
    descent_speed: float = 0.01
    """The guarded approach: from the end of the reach until the touch, the position
    reference moves down (world −z) from the contact target at this speed, m/s, so that the
    tool meets the table and presses on it until the detector sees it."""
    descent_depth: float = 0.01
    """How far below the contact target the guarded approach goes at most, m."""

    def __post_init__(self) -> None:
        if self.source not in TOUCH_SOURCES:
            raise ValueError(f"source must be one of {TOUCH_SOURCES}, got {self.source!r}")
        check_nonnegative_fields(self, skip=("source",))
        for kind in ("force", "signature"):
            threshold, release = (getattr(self, f"{kind}_{end}_n") for end in ("threshold", "release"))
            if not release <= threshold:
                raise ValueError(f"{kind}_release_n must be <= {kind}_threshold_n = {threshold} N, "
                                 f"got {release}")
        for name in ("force_threshold_n", "signature_threshold_n", "signature_cutoff_hz",
                     "baseline_cutoff_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.baseline_cutoff_hz < self.signature_cutoff_hz:
            raise ValueError("baseline_cutoff_hz must be below signature_cutoff_hz = "
                             f"{self.signature_cutoff_hz} Hz, got {self.baseline_cutoff_hz}")


class TouchState:
    """One env's touch memory (the controller keeps one per env of a batch and drops it at an
    episode start)."""

    __slots__ = ("touch_time", "count", "fast", "slow", "signal", "started")

    def __init__(self) -> None:
        self.touch_time: float | None = None
        """The detected touch, s (None: not yet)."""
        self.count = 0
        """Samples counted towards a touch."""
        self.fast = 0.0
        """The torque signature's low-pass, N."""
        self.slow = 0.0
        """Its baseline, N."""
        self.signal = math.nan
        """The last signal the detector saw, N (NaN: none yet)."""
        self.started = False
        """Whether the signature's filters hold a sample."""

    def copy(self) -> "TouchState":
        out = TouchState.__new__(TouchState)
        out.touch_time, out.count, out.fast = self.touch_time, self.count, self.fast
        out.slow, out.signal, out.started = self.slow, self.signal, self.started
        return out

    def __getstate__(self):
        return {name: getattr(self, name) for name in self.__slots__}

    def __setstate__(self, state) -> None:
        for name, value in state.items():
            setattr(self, name, value)


def _lowpass_gain(cutoff_hz: float, dt: float) -> float:
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class TouchStage:
    """The touch detector of one controller; the same class for every controller.

    :param config: the settings.
    :param task: the controller's :class:`~fbmpc_gym.envs.task.PolishingTask` (its schedule:
        the arming time, the fallback, the force ramp).
    :param dt: the control period, s.
    :param signal: ``"force"`` (the controller observes λ̂) or ``"torque"`` (it watches the
        torque signature).
    """

    def __init__(self, config: TouchConfig, task, dt: float, signal: TouchSignal) -> None:
        if not isinstance(config, TouchConfig):
            raise TypeError(f"touch must be a TouchConfig, got {type(config).__name__}")
        if signal not in TOUCH_SIGNALS:
            raise ValueError(f"signal must be one of {TOUCH_SIGNALS}, got {signal!r}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.config = config
        self.task = task
        self.dt = float(dt)
        self.signal = signal
        """``"force"`` or ``"torque"``: what the detector watches."""
        self.scheduled = config.source == "schedule"
        """Whether the contact phase follows the task's schedule (the stage does nothing)."""
        self.dwell_samples = max(1, math.ceil(config.dwell_s / self.dt - 1e-9))
        """Samples the count must reach."""
        self.fast_gain = _lowpass_gain(config.signature_cutoff_hz, self.dt)
        self.slow_gain = _lowpass_gain(config.baseline_cutoff_hz, self.dt)
        self.arm_time = float(task.reach_end)
        """From this time on, s, a touch is detected."""
        self.fallback_time = min(float(task.approach_end) + config.timeout_s, float(task.circle_start))
        """Without a detected touch, the contact phase starts here, s."""
        if signal == "force":
            self.threshold, self.release = config.force_threshold_n, config.force_release_n
        else:
            self.threshold, self.release = config.signature_threshold_n, config.signature_release_n

    @property
    def needs_signature(self) -> bool:
        """Whether the controller must compute the torque signature λ̃ for :meth:`update`."""
        return not self.scheduled and self.signal == "torque"

    def update(self, state: TouchState, t: float, value: float | None) -> bool:
        """One control step at time ``t`` (s): the new sample ``value`` of the signal (λ̂ or
        the raw signature λ̃, N; None when there is none this step, e.g. before a command has
        acted). Returns whether the contact phase is on at ``t``.

        Call it once per control step, in time order, until it returns True; after the touch
        it returns True without reading ``value``.
        """
        if self.scheduled:
            return self.task.in_contact_phase(t)
        if state.touch_time is not None:
            return t >= state.touch_time
        signal = None
        if value is not None and math.isfinite(value):
            if self.signal == "torque":
                if not state.started:
                    state.fast = state.slow = value
                    state.started = True
                else:
                    state.fast += self.fast_gain * (value - state.fast)
                    state.slow += self.slow_gain * (value - state.slow)
                signal = state.fast - state.slow
            else:
                signal = value
            state.signal = signal
        if t + 1e-9 >= self.arm_time and signal is not None:
            if signal >= self.threshold:
                state.count += 1
            elif signal < self.release:
                state.count = 0
            if state.count >= self.dwell_samples:
                state.touch_time = t
                return True
        if t + 1e-9 >= self.fallback_time:
            state.touch_time = t
            return True
        return False

    def in_contact(self, state: TouchState | None, t: float) -> bool:
        """Whether the contact phase is on at ``t`` (s), by the touch already detected (or the
        schedule)."""
        if self.scheduled or state is None:
            return self.task.in_contact_phase(t) if self.scheduled else False
        return state.touch_time is not None and t >= state.touch_time

    def descent(self, times: np.ndarray) -> np.ndarray:
        """How far below the contact target (m, >= 0) the guarded approach puts the position
        reference at ``times`` (s) before the touch."""
        times = np.asarray(times, dtype=float)
        return np.minimum(self.config.descent_speed * np.maximum(times - self.arm_time, 0.0),
                          self.config.descent_depth)

    def force_reference(self, touch_time: float, times: np.ndarray,
                        task_reference: np.ndarray) -> np.ndarray:
        """λ̄ (N) at ``times`` (s, after the touch ``touch_time``) with the task's initial ramp
        moved to the touch, from the task's λ̄ at those times ``task_reference`` (N): before
        ``approach_end`` ``force_initial``; after a late touch the ramp from
        ``force_initial`` at the touch, at the task's slope, for the ramp's duration and never
        above the task's λ̄. A new array."""
        task = self.task
        times = np.asarray(times, dtype=float)
        reference = np.where(times < task.approach_end, float(task.force_initial),
                             np.asarray(task_reference, dtype=float))
        late = touch_time - task.approach_end
        duration = task.force_ramp_end - task.approach_end
        if late > 0.0 and duration > 0.0:
            slope = (task.force_target - task.force_initial) / duration
            ramp = task.force_initial + slope * (times - touch_time)
            inside = times < task.force_ramp_end + late
            reference = np.where(inside, np.minimum(ramp, reference), reference)
        return np.where(times < touch_time, 0.0, reference)
