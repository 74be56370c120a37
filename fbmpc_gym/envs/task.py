"""The polishing task: phases, position reference p̄(t) and force reference λ̄(t).

One :class:`PolishingTask` is shared by the environment (rewards, metrics, observations) and
the controllers (cost references): ``env.unwrapped.task`` is the only copy of the schedule.
It also holds the one reference cache: :meth:`PolishingTask.reference_at` (one instant, what
the env reads every step) and :meth:`PolishingTask.horizon` (the node times of an MPC solve),
memoised per task object, so that every env and agent holding the task shares it.

Phases (time-based, known to the controllers), defaults from the paper's reference setup:

========  ==============  =====================================================================
phase     times (s)       what the tool does
========  ==============  =====================================================================
REACH     [0, 0.5)        moves above the table towards ``contact_target``
APPROACH  [0.5, 1)        comes down onto the table (controllers ramp their position weights)
CONTACT   [1, 3)          pushes; λ̄ ramps 5 → 50 N over [1, 2) s, then holds 50 N
CIRCLE    [3, 10]         draws a circle of radius 0.07 m at 3 rad/s while pushing 50 N
========  ==============  =====================================================================

Options for the paper's hardware experiments (Section VII), all off by default:

- ``force_profile``: after the initial ramp (from ``force_ramp_end``) λ̄ is ``"constant"``
  (``force_target``), a ``"ramp"`` (rising ``force_amplitude`` N per ``force_period``), a
  ``"square"`` wave (``force_target`` ± ``force_amplitude``: + for the first half of each
  period, edges every ``force_period / 2`` from ``force_ramp_end``) or a ``"sine"``
  (``force_target + force_amplitude·sin(2π(t − force_ramp_end)/force_period)``).
- ``hold_still``: no circle; p̄ stays at the contact target for the whole episode (the CIRCLE
  phase still starts at ``circle_start``, and the metrics with it).

The circle starts at the contact target and is centred ``circle_radius`` further along +x;
it runs counter-clockwise seen from +z. The paper's reference implementation starts the circle
from the *measured* tool position at t = 1 s; we start it from the reference position at that
time, so that every controller and the metrics see the same deterministic p̄(t) (after the
reach phase the two differ by the reach error, about a millimetre).

All positions are of the ``contact`` frame (the centre of the tool's ball tip) in the world
frame, in m. Forces follow the controllers' convention: λ is the force the table exerts on the
tool, in N, whose component along the surface normal is positive while the tool pushes.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any, NamedTuple

import numpy as np

from fbmpc_gym.robots.iiwa import TABLE_POINT_M, TIP_RADIUS_M
from fbmpc_gym.validation import check_choice, check_real

__all__ = ["FORCE_PROFILES", "Phase", "PolishingTask", "Reference", "References"]

FORCE_PROFILES: tuple[str, ...] = ("constant", "ramp", "square", "sine")
"""The force reference profiles after the initial ramp (:attr:`PolishingTask.force_profile`)."""

REFERENCE_BLOCK = 250
"""Instants computed at once when :meth:`PolishingTask.reference_at` misses its cache (a
vectorised block costs far less per instant than scalar evaluations: ``docs/solver.md``)."""
REFERENCE_CACHE_SIZE = 100_000
"""Most cached entries per task (200 s of 2 ms control steps); a full cache starts over."""


class Reference(NamedTuple):
    """The references at one instant, as plain floats (cheap to store by the hundred thousand:
    the garbage collector does not track tuples of floats)."""

    time: float
    """t, s."""
    p_ref_x: float
    """p̄(t) world x, m."""
    p_ref_y: float
    """p̄(t) world y, m."""
    p_ref_z: float
    """p̄(t) world z, m."""
    force_ref: float
    """λ̄(t), N."""
    phase: int
    """:class:`Phase` at t, as an int."""

    @property
    def p_ref(self) -> tuple[float, float, float]:
        """p̄(t), m (world)."""
        return (self.p_ref_x, self.p_ref_y, self.p_ref_z)


class References(NamedTuple):
    """The references at several instants (read-only arrays)."""

    time: np.ndarray
    """(T,) s."""
    p_ref: np.ndarray
    """(T, 3) m, world."""
    force_ref: np.ndarray
    """(T,) N."""
    phase: np.ndarray
    """(T,) int, :class:`Phase` values."""
    contact_active: np.ndarray
    """(T,) bool: :meth:`PolishingTask.in_contact_phase`."""


class Phase(enum.IntEnum):
    """Task phase; the integer value is what observations carry."""

    REACH = 0
    APPROACH = 1
    CONTACT = 2
    CIRCLE = 3


@dataclasses.dataclass(frozen=True)
class PolishingTask:
    """Phase schedule and references of the polishing task (s, m, N, rad/s).

    The table geometry here is the *nominal* (untilted) one the controllers know; the env's
    actual table may be tilted about world x through ``table_point``.
    """

    table_point: tuple[float, float, float] = TABLE_POINT_M
    """A point of the table surface, m (world); the tilt axis passes through it. The default
    is the iiwa's; the env's default task takes its robot's (``robot.table_point``)."""
    tip_radius: float = TIP_RADIUS_M
    """Radius of the tool's ball tip, m: the contact frame sits this far above the surface."""
    reach_end: float = 0.5
    """End of the reach phase, s."""
    approach_end: float = 1.0
    """End of the approach phase and start of contact (contact models switch on), s."""
    circle_start: float = 3.0
    """Start of the circle phase, s; the metrics are computed from here on."""
    duration: float = 10.0
    """Episode length, s."""
    force_ramp_end: float = 2.0
    """End of the force ramp, s (it starts at ``approach_end``)."""
    force_initial: float = 5.0
    """Force reference at the start of contact, N."""
    force_target: float = 50.0
    """Force reference after the ramp and during the circle, N."""
    circle_radius: float = 0.07
    """Radius of the circle, m."""
    circle_angular_speed: float = 3.0
    """Angular speed along the circle, rad/s (counter-clockwise seen from +z)."""
    force_profile: str = "constant"
    """λ̄ after ``force_ramp_end``: one of :data:`FORCE_PROFILES` (see the module docstring)."""
    force_amplitude: float = 0.0
    """Half the peak-to-peak of the square and sine profiles, N; the rise per period of the
    ramp, N (negative: a falling ramp)."""
    force_period: float = 1.0
    """Period of the square and sine profiles (and the ramp's time unit), s, > 0."""
    hold_still: bool = False
    """No circle: p̄ stays at the contact target after ``circle_start`` too."""

    def __post_init__(self) -> None:
        # every number finite first: a NaN passes every comparison below (nan < x is False)
        point = self.table_point
        if not (isinstance(point, (tuple, list, np.ndarray)) and len(point) == 3):
            raise TypeError(f"table_point must be 3 numbers (x, y, z), m, got {point!r}")
        for i, value in enumerate(point):
            check_real(f"table_point[{i}]", value)
        for name in ("reach_end", "approach_end", "circle_start", "duration", "force_ramp_end"):
            check_real(name, getattr(self, name), 0.0)
        for name in ("tip_radius", "circle_radius", "force_initial", "force_target"):
            check_real(name, getattr(self, name), 0.0)
        check_real("circle_angular_speed", self.circle_angular_speed)
        times = (0.0, self.reach_end, self.approach_end, self.circle_start, self.duration)
        if any(b < a for a, b in zip(times, times[1:])):
            raise ValueError(
                "phase times must satisfy 0 <= reach_end <= approach_end <= circle_start <= "
                f"duration, got {times[1:]}"
            )
        if not self.approach_end <= self.force_ramp_end <= self.circle_start:
            raise ValueError(
                "force_ramp_end must lie in [approach_end, circle_start] = "
                f"[{self.approach_end}, {self.circle_start}], got {self.force_ramp_end}"
            )
        check_choice("force_profile", self.force_profile, FORCE_PROFILES)
        check_real("force_amplitude", self.force_amplitude)
        check_real("force_period", self.force_period, 0.0, strict_low=True)
        if not isinstance(self.hold_still, (bool, np.bool_)):
            raise TypeError(f"hold_still must be a bool, got {self.hold_still!r}")
        # λ̄ is a pushing force (the observation space bounds it below by 0)
        if self.force_profile in ("square", "sine") and not (
                0.0 <= self.force_amplitude <= self.force_target):
            raise ValueError(
                f"force_amplitude must lie in [0, force_target] = [0, {self.force_target}] N "
                f"for the {self.force_profile!r} profile, got {self.force_amplitude}")
        if self.force_profile == "ramp":
            lowest = self.force_target + min(0.0, self.force_amplitude) * (
                self.duration - self.force_ramp_end) / self.force_period
            if lowest < 0.0:
                raise ValueError(
                    "force_amplitude of the 'ramp' profile must keep the force reference >= 0 "
                    f"until duration = {self.duration} s: >= "
                    f"{-self.force_target * self.force_period / max(self.duration - self.force_ramp_end, 1e-12):.6g}"
                    f" N per period, got {self.force_amplitude}")
        # Not a field: equality, hashing, replace and asdict ignore it.
        object.__setattr__(self, "_cache", {})

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_cache", None)  # recomputed on demand
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        object.__setattr__(self, "_cache", {})

    def _cache_room(self, n: int) -> dict:
        cache = self._cache
        if len(cache) + n > REFERENCE_CACHE_SIZE:
            # full (a run longer than the cache): start over rather than miss on every call
            cache.clear()
        return cache

    def reference_at(self, index: int, dt: float, stride: int = 1) -> Reference:
        """The references at time ``index * dt`` (s), memoised per task and ``(index, dt)``.

        A miss computes the instants ``index + k * stride`` (k < :data:`REFERENCE_BLOCK`) at
        once, the ones a caller stepping by ``stride`` asks for next. The values are those of
        :meth:`position_reference`, :meth:`force_reference` and :meth:`phase` bit for bit.
        """
        hit = self._cache.get((index, dt))
        if hit is not None:
            return hit
        indices = index + stride * np.arange(REFERENCE_BLOCK)
        times = indices * dt  # the doubles of index * dt in Python
        p_ref, force_ref, phase = self.references(times)
        entries = list(map(Reference._make, zip(
            times.tolist(), *p_ref.T.tolist(), force_ref.tolist(), phase.tolist())))
        self._cache_room(REFERENCE_BLOCK).update(zip(((i, dt) for i in indices.tolist()), entries))
        return entries[0]

    def horizon(self, t: float, dt: float, n: int) -> References:
        """The references at ``t + k * dt`` (s) for k < ``n`` (an MPC's node times), memoised
        per task and ``(t, dt, n)``; the times are the doubles of ``t + k * dt`` in Python."""
        key = ("horizon", t, dt, n)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        times = t + np.arange(n) * dt
        p_ref, force_ref, phase = self.references(times)
        contact = np.array([self.in_contact_phase(x) for x in times.tolist()], dtype=bool)
        value = References(times, p_ref, force_ref, phase, contact)
        for array in value:
            array.flags.writeable = False
        self._cache_room(1)[key] = value
        return value

    @property
    def contact_target(self) -> np.ndarray:
        """Contact-frame position when touching the nominal table at ``table_point``, m."""
        return np.array(self.table_point) + np.array([0.0, 0.0, self.tip_radius])

    @property
    def circle_center(self) -> np.ndarray:
        """Centre of the circle, m (world)."""
        return self.contact_target + np.array([self.circle_radius, 0.0, 0.0])

    def phase(self, t: float) -> Phase:
        """The phase at time ``t`` (s)."""
        if t < self.reach_end:
            return Phase.REACH
        if t < self.approach_end:
            return Phase.APPROACH
        if t < self.circle_start:
            return Phase.CONTACT
        return Phase.CIRCLE

    def in_contact_phase(self, t: float) -> bool:
        """Whether the controllers' contact models are active at ``t`` (s): t >= approach_end."""
        return t >= self.approach_end

    def position_reference(self, t: float) -> np.ndarray:
        """Reference position p̄(t) of the contact frame, m, shape (3,)."""
        target = self.contact_target
        if t < self.circle_start or self.hold_still:
            return target
        angle = self.circle_angular_speed * (t - self.circle_start)
        return self.circle_center - self.circle_radius * np.array(
            [np.cos(angle), np.sin(angle), 0.0]
        )

    def velocity_reference(self, t: float) -> np.ndarray:
        """Time derivative of p̄(t), m/s, shape (3,)."""
        if t < self.circle_start or self.hold_still:
            return np.zeros(3)
        angle = self.circle_angular_speed * (t - self.circle_start)
        speed = self.circle_radius * self.circle_angular_speed
        return speed * np.array([np.sin(angle), -np.cos(angle), 0.0])

    def force_reference(self, t: float) -> float:
        """Reference normal force λ̄(t), N: 0 before contact, then the initial ramp, then the
        target or the ``force_profile``."""
        if t < self.approach_end:
            return 0.0
        if t >= self.force_ramp_end:
            if self.force_profile == "constant":
                return float(self.force_target)
            return float(self._profile(np.float64(t)))
        ramp = (t - self.approach_end) / max(self.force_ramp_end - self.approach_end, 1e-12)
        return float(self.force_initial + ramp * (self.force_target - self.force_initial))

    def _profile(self, t: np.ndarray) -> np.ndarray:
        """λ̄ of the non-constant profiles at ``t`` (s, t >= force_ramp_end), N; one numpy
        expression for the scalar and the vectorised references (the same doubles)."""
        cycles = (t - self.force_ramp_end) / self.force_period
        if self.force_profile == "ramp":
            return self.force_target + self.force_amplitude * cycles
        if self.force_profile == "square":
            # half periods since the start; the 1e-9 puts an instant that is an edge up to
            # rounding (e.g. 2.4 s) after the edge
            halves = np.floor(2.0 * cycles + 1e-9)
            return np.where(halves % 2.0 == 0.0, self.force_target + self.force_amplitude,
                            self.force_target - self.force_amplitude)
        return self.force_target + self.force_amplitude * np.sin(2.0 * np.pi * cycles)

    def references(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised references at ``times`` (s, shape (T,)), equal bit for bit to
        :meth:`position_reference`, :meth:`force_reference` and :meth:`phase` at each time.

        :return: ``(p_ref, force_ref, phase)`` of shapes (T, 3) m, (T,) N and (T,) int.
        """
        times = np.asarray(times, dtype=float)
        cls = type(self)
        if times.ndim == 1 and (
            cls.position_reference is PolishingTask.position_reference
            and cls.force_reference is PolishingTask.force_reference
            and cls.phase is PolishingTask.phase
        ):
            return self._references_vectorised(times)
        # A subclass overriding the scalar references: evaluate them one time at a time.
        p_ref = np.array([self.position_reference(t) for t in times]).reshape(-1, 3)
        force_ref = np.array([self.force_reference(t) for t in times])
        phase = np.array([int(self.phase(t)) for t in times], dtype=int)
        return p_ref, force_ref, phase

    def _references_vectorised(
        self, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`references` with numpy: the scalar methods' operations, in the same order,
        elementwise (so the same doubles), for both branches, then selected per time."""
        angle = self.circle_angular_speed * (t - self.circle_start)
        offset = self.circle_radius * np.stack([np.cos(angle), np.sin(angle), np.zeros_like(t)], 1)
        still = (t < self.circle_start) | self.hold_still
        p_ref = np.where(still[:, None], self.contact_target, self.circle_center - offset)
        ramp = (t - self.approach_end) / max(self.force_ramp_end - self.approach_end, 1e-12)
        after = (float(self.force_target) if self.force_profile == "constant"
                 else self._profile(t))
        force_ref = np.where(
            t < self.approach_end, 0.0,
            np.where(t >= self.force_ramp_end, after,
                     self.force_initial + ramp * (self.force_target - self.force_initial)),
        ).astype(float)
        phase = np.select(
            [t < self.reach_end, t < self.approach_end, t < self.circle_start],
            [int(Phase.REACH), int(Phase.APPROACH), int(Phase.CONTACT)], int(Phase.CIRCLE),
        ).astype(int)
        return p_ref, force_ref, phase
