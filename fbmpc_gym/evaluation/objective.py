"""The tuning objective: one number from a set of scored runs, lower is better.

Each run contributes a weighted sum of its study metrics; a failed run (terminated, solver
fallback, non-finite) contributes :data:`FAILED_RUN_COST` in place of its metrics, and the
objective adds :data:`FAILURE_PENALTY` × the failed fraction::

    J = mean over runs(Σ_k w_k · term_k) + FAILURE_PENALTY · failed / runs

The terms, per run: E_λ (N), E_P (mm), chatter (N·m/step), E_τ (N·m), the peak joint-speed
ratio above 1 (max(0, dq/dq_max − 1)) and the converged solves below 95 % (max(0, 95 − %)).
:data:`MPC_WEIGHTS` is the MPC tuning's objective (``benchmarks/tune.py``); :data:`RL_WEIGHTS`
(``fbmpc sweep``) keeps E_λ and E_P only: an RL agent has no solver to converge, and the
joint-speed peak and chatter of the impedance law under its residual, which no residual
changes, would outweigh E_λ + E_P (``docs/tuning.md``, "The learned baselines' action
parametrization").
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

__all__ = [
    "FAILED_RUN_COST",
    "FAILURE_PENALTY",
    "ObjectiveWeights",
    "MPC_WEIGHTS",
    "RL_WEIGHTS",
    "score_run",
    "objective_value",
]

FAILED_RUN_COST = 20.0
"""A failed run's share of the objective in place of its metrics."""
FAILURE_PENALTY = 50.0
"""Added to the objective times the fraction of failed runs."""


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


MPC_WEIGHTS = ObjectiveWeights(1.0, 1.0, 1.0, 0.5, 10.0, 0.1)
"""The MPC tuning's objective (``benchmarks/tune.py``)."""
RL_WEIGHTS = ObjectiveWeights()
"""``fbmpc sweep``'s objective: E_λ + E_P (module docstring)."""


def score_run(result: Any, weights: ObjectiveWeights = MPC_WEIGHTS) -> tuple[float, dict[str, Any]]:
    """One run's share of the objective and its row.

    :param result: an :class:`~fbmpc_gym.evaluation.episodes.EpisodeResult`.
    :param weights: the terms' weights.
    :return: ``(value, row)``; ``row`` is ``{"status": "ok", **metrics}`` or ``{"status":
        "failed", "reason": ...}`` (then ``value`` is :data:`FAILED_RUN_COST`).
    """
    if not result.ok or result.metrics is None:
        return FAILED_RUN_COST, {"status": "failed", "reason": result.reason}
    m = result.metrics
    chatter = m.chatter_nm if m.chatter_nm is not None else 0.0
    over = max(0.0, (m.velocity_ratio_max or 0.0) - 1.0)
    unconverged = max(0.0, 95.0 - (m.converged_pct if m.converged_pct is not None else 100.0))
    value = (weights.force * m.force_mae_n + weights.position * m.position_mae_mm
             + weights.chatter * chatter + weights.torque * m.torque_mae_nm
             + weights.overspeed * over + weights.unconverged * unconverged)
    return value, {"status": "ok", **m.as_dict()}


def objective_value(values: Sequence[float], failures: int) -> float:
    """The objective of runs whose shares are ``values``, ``failures`` of them failed.

    :raises ValueError: for no runs, or more failures than runs.
    """
    if not values or not 0 <= failures <= len(values):
        raise ValueError(f"failures must lie in [0, {len(values)}] for {len(values)} run(s) (>= 1), "
                         f"got {failures}")
    return sum(values) / len(values) + FAILURE_PENALTY * failures / len(values)
