"""The tuning objective: one number from a set of scored runs, lower is better.

Each run contributes a weighted sum of its metrics; a failed run (terminated, solver
fallback, non-finite) contributes a fixed cost in place of its metrics (:data:`FAILED_RUN_COST`
unless the caller names another), and the objective adds :data:`FAILURE_PENALTY` × the failed
fraction and, optionally, a weight times the largest share among some of the runs (the worst
case of a set, e.g. the actuation draws without the PID)::

    J = mean over runs(Σ_k w_k · term_k) + w_worst · max over the worst-case set(Σ_k w_k · term_k)
        + FAILURE_PENALTY · failed / runs

The terms, per run: E_λ (N), E_P (mm), chatter (N·m/step), E_τ (N·m), the peak joint-speed
ratio above 1 (max(0, dq/dq_max − 1)), the converged solves below 95 % (max(0, 95 − %)) and
the event metrics (:func:`fbmpc_gym.evaluation.metrics.event_metrics`): the landing
overshoot above the reference (max(0, overshoot), N), the longest lift-off after the first
touch (ms), the circle-start error (N), the circle's settle time (s) and the push error (the
mean over the run's pushes of E_λ during each push and over the second after it, N); and E_λ
over the contact phase (N). An event term whose metric the run does not have (no push, no
circle) is 0.

:data:`TUNING_WEIGHTS` is the tuning objective of every controller (``benchmarks/tune.py``);
:data:`MPC_WEIGHTS` is its earlier form, without the event terms; :data:`RL_WEIGHTS`
(``fbmpc sweep``) keeps E_λ and E_P only: an RL agent has no solver to converge, and the
joint-speed peak and chatter of the impedance law under its residual, which no residual
changes, would outweigh E_λ + E_P (``docs/tuning.md``, "The learned baselines' action
parametrization").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

from fbmpc_gym.envs.task import Phase
from fbmpc_gym.evaluation.metrics import phase_force_mae

__all__ = [
    "FAILED_RUN_COST",
    "FAILURE_PENALTY",
    "TUNING_FAILED_RUN_COST",
    "TUNING_WORST_WEIGHT",
    "ObjectiveWeights",
    "MPC_WEIGHTS",
    "RL_WEIGHTS",
    "TUNING_WEIGHTS",
    "score_run",
    "objective_value",
]

FAILED_RUN_COST = 20.0
"""A failed run's share of the objective in place of its metrics (the default of
:func:`score_run`)."""
FAILURE_PENALTY = 50.0
"""Added to the objective times the fraction of failed runs."""
TUNING_FAILED_RUN_COST = 1000.0
"""A failed run's share in the tuning objective: far above a completed run's (the impedance
baseline's joint-speed peak and lift-offs alone can add a hundred), so that failing a hard run
never scores better than completing it."""
TUNING_WORST_WEIGHT = 0.5
"""w_worst of the tuning objective: the weight of the worst actuation draw without the PID."""


@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of a run's terms (each term in its metric's unit, the weight in 1/unit)."""

    force: float = 1.0
    """E_λ, per N."""
    position: float = 1.0
    """E_P, per mm."""
    chatter: float = 0.0
    """Mean |Δτ| per step, per N·m/step."""
    torque: float = 0.0
    """E_τ, per N·m."""
    overspeed: float = 0.0
    """max(0, peak dq/dq_max − 1), per unit ratio."""
    unconverged: float = 0.0
    """max(0, 95 − converged solves %), per %."""
    landing: float = 0.0
    """max(0, landing overshoot max(λ − λ̄) over the force ramp), per N."""
    liftoff: float = 0.0
    """The longest lift-off after the first touch, per ms."""
    circle_start: float = 0.0
    """The circle-start error max |λ − λ̄| over the circle's first second, per N."""
    settle: float = 0.0
    """The time after the circle's start from which |λ − λ̄| stays under 5 N, per s."""
    push: float = 0.0
    """The push error: mean over the pushes of E_λ during the push and over the second after
    it, per N."""
    contact: float = 0.0
    """E_λ over the contact phase (the force ramp and the hold before the circle,
    :func:`~fbmpc_gym.evaluation.metrics.phase_force_mae`), per N: a landing that hovers
    above the table through the ramp has no overshoot and no lift-off, but scores here."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    0.0 <= value < math.inf):
                raise ValueError(f"ObjectiveWeights.{field.name} must be a finite number >= 0, "
                                 f"got {value!r}")


MPC_WEIGHTS = ObjectiveWeights(1.0, 1.0, 1.0, 0.5, 10.0, 0.1)
"""The MPC tuning's objective before the event terms (the rounds of ``docs/tuning.md``
sections 5-7)."""
RL_WEIGHTS = ObjectiveWeights()
"""``fbmpc sweep``'s objective: E_λ + E_P (module docstring)."""
TUNING_WEIGHTS = ObjectiveWeights(force=1.0, position=1.0, chatter=1.0, torque=0.5,
                                  overspeed=10.0, unconverged=0.1, landing=0.2, liftoff=0.02,
                                  circle_start=0.1, settle=1.0, push=1.0, contact=0.5)
"""The tuning objective of every controller (``benchmarks/tune.py``): :data:`MPC_WEIGHTS`
plus the event terms, scaled so that a 5 N landing overshoot, a 50 ms lift-off, a 10 N
circle-start error, a 1 s settle time and a 1 N push error each weigh as much as 1 N of E_λ,
and E_λ over the contact phase half as much."""


def _push_error(metrics: Any) -> float:
    values = [v for key in ("push_force_mae_n", "after_push_force_mae_n")
              for v in (getattr(metrics, key, None) or ()) if v is not None]
    return sum(values) / len(values) if values else 0.0


def score_run(result: Any, weights: ObjectiveWeights = MPC_WEIGHTS,
              failed_cost: float = FAILED_RUN_COST) -> tuple[float, dict[str, Any]]:
    """One run's share of the objective and its row.

    :param result: an :class:`~fbmpc_gym.evaluation.episodes.EpisodeResult`.
    :param weights: the terms' weights.
    :param failed_cost: a failed run's share, in place of its metrics.
    :return: ``(value, row)``; ``row`` is ``{"status": "ok", **metrics}`` or ``{"status":
        "failed", "reason": ...}`` (then ``value`` is ``failed_cost``).
    """
    if not result.ok or result.metrics is None:
        return failed_cost, {"status": "failed", "reason": result.reason}
    m = result.metrics

    def event(name: str) -> float:
        value = getattr(m, name, None)
        return 0.0 if value is None else float(value)

    chatter = m.chatter_nm if m.chatter_nm is not None else 0.0
    over = max(0.0, (m.velocity_ratio_max or 0.0) - 1.0)
    unconverged = max(0.0, 95.0 - (m.converged_pct if m.converged_pct is not None else 100.0))
    value = (weights.force * m.force_mae_n + weights.position * m.position_mae_mm
             + weights.chatter * chatter + weights.torque * m.torque_mae_nm
             + weights.overspeed * over + weights.unconverged * unconverged)
    if weights.landing:
        value += weights.landing * max(0.0, event("landing_overshoot_n"))
    if weights.liftoff:
        value += weights.liftoff * event("liftoff_max_ms")
    if weights.circle_start:
        value += weights.circle_start * event("circle_start_error_n")
    if weights.settle:
        value += weights.settle * event("circle_settle_s")
    if weights.push:
        value += weights.push * _push_error(m)
    series = getattr(result, "series", None)
    if weights.contact and series is not None:
        contact = phase_force_mae(series.force_normal, series.force_reference, series.phase,
                                  int(Phase.CONTACT))
        value += weights.contact * (contact or 0.0)
    return value, {"status": "ok", **m.as_dict()}


def objective_value(values: Sequence[float], failures: int, worst_of: Sequence[float] = (),
                    worst_weight: float = 0.0) -> float:
    """The objective of runs whose shares are ``values``, ``failures`` of them failed.

    :param worst_of: the shares of the worst-case set (a subset of ``values``); empty: no
        worst-case term.
    :param worst_weight: w_worst, >= 0.
    :raises ValueError: for no runs, more failures than runs, or a negative ``worst_weight``.
    """
    if not values or not 0 <= failures <= len(values):
        raise ValueError(f"failures must lie in [0, {len(values)}] for {len(values)} run(s) (>= 1), "
                         f"got {failures}")
    if not 0.0 <= worst_weight < math.inf:
        raise ValueError(f"worst_weight must be a finite number >= 0, got {worst_weight!r}")
    worst = worst_weight * max(worst_of) if worst_of else 0.0
    return sum(values) / len(values) + worst + FAILURE_PENALTY * failures / len(values)
