"""External wrenches on the robot: scheduled pushes (the paper's Experiment 3.3) and a seeded
random-push generator.

A :class:`Push` is a constant world-frame force (N) and torque (N·m) on one body of the
scene, applied by the env through ``mjData.xfrc_applied`` (at the body's centre of mass)
during the simulation cycles that start in [start, start + duration). Pushes on one body add.

Which body decides what the F/T sensor sees. The sensor (site ``ft_sensor`` on the ``tool``
body) measures the force between ``tool`` and its parent ``iiwa_link_7``:

- a push on a body **below** it (:data:`TOOL_BODIES`: ``tool``, and ``tip_ball``, the
  compliant tip of the ``"viscoelastic"`` contact) reads as contact force: the sensor carries
  the push plus the table's force, so λ̂ − λ ≈ the push (up to the tool's inertia);
- a push on an **arm link above** it (:data:`ARM_BODIES`: ``iiwa_link_1`` .. ``iiwa_link_7``)
  does not show in λ̂; it reaches the reading only through the motion it causes and the
  contact force that follows.

A force-feedback controller therefore sees, and can reject, a tool push as a force error,
while an arm push is for it, as for the other controllers, a disturbance of the motion.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from fbmpc_gym.envs.scene import TIP_BODY
from fbmpc_gym.robots.iiwa import LINK_BODIES, TOOL_BODY
from fbmpc_gym.validation import check_array, check_int, check_pair, check_real

__all__ = ["ARM_BODIES", "PUSH_COLUMNS", "Push", "TOOL_BODIES", "push_table", "random_pushes"]

ARM_BODIES: tuple[str, ...] = LINK_BODIES
"""The arm links, above the F/T sensor: a push on them does not read as contact force."""
TOOL_BODIES: tuple[str, ...] = (TOOL_BODY, TIP_BODY)
"""The bodies below the F/T sensor (``tip_ball`` exists with the viscoelastic contact only)."""
PUSH_COLUMNS = 9
"""Columns of a push table row: body id, first cycle, end cycle, force (3), torque (3)."""


def _vector(name: str, value: Any) -> tuple[float, float, float]:
    return tuple(float(v) for v in check_array(name, value, (3,)))


@dataclasses.dataclass(frozen=True)
class Push:
    """A constant external wrench on ``body`` during [start, start + duration) s.

    :param body: an MJCF body name of the scene (:data:`ARM_BODIES`, :data:`TOOL_BODIES`).
    :param start: s, >= 0.
    :param duration: s, > 0.
    :param force: (3,) N, world frame, at the body's centre of mass.
    :param torque: (3,) N·m, world frame.
    """

    body: str
    start: float
    duration: float
    force: tuple[float, float, float]
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.body, str):
            raise TypeError(f"Push.body must be a body name (str), got {self.body!r}")
        object.__setattr__(self, "start", check_real("Push.start", self.start, 0.0))
        object.__setattr__(self, "duration",
                           check_real("Push.duration", self.duration, 0.0, strict_low=True))
        object.__setattr__(self, "force", _vector("Push.force", self.force))
        object.__setattr__(self, "torque", _vector("Push.torque", self.torque))

    @property
    def wrench(self) -> np.ndarray:
        """(force, torque), (6,) N and N·m, world."""
        return np.array(self.force + self.torque)


def _cycle(t: float, sim_dt: float) -> int:
    """The first simulation cycle starting at or after ``t`` (s); 1e-6 cycle of slack so that
    an instant on the grid up to rounding is that cycle."""
    return math.ceil(t / sim_dt - 1e-6)


def push_table(pushes: Sequence[Push], body_ids: Sequence[int], sim_dt: float) -> np.ndarray:
    """The pushes as the plant loop reads them: one row per push, ``(body id, first cycle,
    end cycle, fx, fy, fz, tx, ty, tz)`` (float64, shape (n, :data:`PUSH_COLUMNS`)); cycle c
    (simulating [c·sim_dt, (c + 1)·sim_dt)) is pushed if first <= c < end."""
    rows = [[float(i), float(_cycle(p.start, sim_dt)), float(_cycle(p.start + p.duration, sim_dt)),
             *p.force, *p.torque] for p, i in zip(pushes, body_ids)]
    return np.array(rows, dtype=float).reshape(len(rows), PUSH_COLUMNS)


def random_pushes(
    rng: np.random.Generator,
    n: int = 3,
    bodies: Sequence[str] = ("iiwa_link_4",),
    t_range: tuple[float, float] = (3.0, 9.0),
    force_range: tuple[float, float] = (10.0, 30.0),
    duration_range: tuple[float, float] = (0.1, 0.5),
) -> tuple[Push, ...]:
    """``n`` pushes drawn from ``rng``, sorted by start: per push, in this order, a body
    uniformly from ``bodies``, a start uniform in ``t_range`` (s), a duration uniform in
    ``duration_range`` (s), a force magnitude uniform in ``force_range`` (N) and a direction
    uniform on the unit sphere; no torque. The same generator state gives the same pushes.

    As the env's ``disturbances=``, ``functools.partial(random_pushes, n=..., ...)`` draws new
    pushes at every reset.

    :raises ValueError: for n < 0, an empty ``bodies`` or bad ranges (named).
    """
    check_int("n", n, 0)
    bodies = tuple(bodies)
    if not bodies or not all(isinstance(b, str) for b in bodies):
        raise ValueError(f"bodies must be a non-empty sequence of body names, got {bodies!r}")
    t_lo, t_hi = check_pair("t_range", t_range, 0.0, math.inf)
    f_lo, f_hi = check_pair("force_range", force_range, 0.0, math.inf)
    d_lo, d_hi = check_pair("duration_range", duration_range, 0.0, math.inf)
    if d_lo <= 0.0:
        raise ValueError(f"duration_range must be > 0 s, got {duration_range!r}")
    pushes = []
    for _ in range(n):
        body = bodies[int(rng.integers(len(bodies)))]
        start = float(rng.uniform(t_lo, t_hi))
        duration = float(rng.uniform(d_lo, d_hi))
        magnitude = float(rng.uniform(f_lo, f_hi))
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        pushes.append(Push(body, start, duration, tuple((magnitude * direction).tolist())))
    return tuple(sorted(pushes, key=lambda p: p.start))
