"""fbmpc_gym.evaluation.objective: the tuning objective's terms on synthetic metrics, its
worst-case term and failure penalty, and its weights' validation."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from fbmpc_gym.evaluation.metrics import EpisodeMetrics
from fbmpc_gym.evaluation.objective import (
    FAILURE_PENALTY, MPC_WEIGHTS, RL_WEIGHTS, TUNING_FAILED_RUN_COST, TUNING_WEIGHTS,
    ObjectiveWeights, objective_value, score_run,
)


def _result(ok=True, **metrics):
    values = dict(position_mae_mm=2.0, force_mae_n=3.0, force_max_n=60.0, break_pct=0.0,
                  torque_mae_nm=1.0, n_samples=10, chatter_nm=0.5, velocity_ratio_max=1.5,
                  converged_pct=90.0, landing_overshoot_n=6.0, liftoff_samples=20,
                  liftoff_max_ms=40.0, circle_start_error_n=12.0, circle_settle_s=0.4,
                  push_force_mae_n=(2.0, 4.0), after_push_force_mae_n=(3.0, None))
    values.update(metrics)
    m = EpisodeMetrics(**values) if ok else None
    return types.SimpleNamespace(ok=ok, metrics=m, reason=None if ok else "terminated")


def test_tuning_share_adds_every_event_term():
    base = 3.0 + 2.0 + 0.5 + 0.5 * 1.0 + 10.0 * 0.5 + 0.1 * 5.0
    events = 0.2 * 6.0 + 0.02 * 40.0 + 0.1 * 12.0 + 1.0 * 0.4 + 1.0 * (2.0 + 4.0 + 3.0) / 3
    value, row = score_run(_result(), TUNING_WEIGHTS, TUNING_FAILED_RUN_COST)
    assert value == pytest.approx(base + events)
    assert row["status"] == "ok" and row["landing_overshoot_n"] == 6.0


def test_event_terms_of_missing_events_and_an_undershoot_are_zero():
    # no push, no circle, and a landing that stays below the reference
    value, _ = score_run(_result(landing_overshoot_n=-3.0, liftoff_max_ms=None,
                                 circle_start_error_n=None, circle_settle_s=None,
                                 push_force_mae_n=None, after_push_force_mae_n=None),
                         TUNING_WEIGHTS)
    assert value == pytest.approx(3.0 + 2.0 + 0.5 + 0.5 + 5.0 + 0.5)


def test_the_contact_phase_error_counts_a_landing_that_hovers():
    # the same metrics; the series' contact phase (2) has λ 0, 10 N and 50 N against 5, 10, 50 N
    series = types.SimpleNamespace(phase=np.array([1, 2, 2, 2, 3]),
                                   force_normal=np.array([0.0, 0.0, 10.0, 50.0, 50.0]),
                                   force_reference=np.array([5.0, 5.0, 10.0, 50.0, 50.0]))
    plain, _ = score_run(_result(), TUNING_WEIGHTS)
    hovering = _result()
    hovering.series = series
    assert score_run(hovering, TUNING_WEIGHTS)[0] == pytest.approx(plain + 0.5 * 5.0 / 3)
    assert score_run(hovering, MPC_WEIGHTS)[0] == score_run(_result(), MPC_WEIGHTS)[0]


def test_the_earlier_objectives_ignore_the_event_terms():
    # RL: E_λ + E_P; MPC_WEIGHTS: + chatter + E_τ/2 + 10 (dq ratio − 1) + 0.1 (95 − converged)
    assert score_run(_result(), RL_WEIGHTS)[0] == pytest.approx(5.0)
    assert score_run(_result(), MPC_WEIGHTS)[0] == pytest.approx(5.0 + 0.5 + 0.5 + 5.0 + 0.5)


def test_a_failed_run_costs_the_named_share():
    value, row = score_run(_result(ok=False), TUNING_WEIGHTS, TUNING_FAILED_RUN_COST)
    assert value == TUNING_FAILED_RUN_COST and row == {"status": "failed", "reason": "terminated"}


def test_worst_case_term_and_failure_penalty():
    assert objective_value([4.0, 8.0, 6.0], 0) == pytest.approx(6.0)
    assert objective_value([4.0, 8.0, 6.0], 0, worst_of=[8.0, 6.0], worst_weight=0.5) == (
        pytest.approx(6.0 + 4.0))
    assert objective_value([4.0, 8.0], 1, worst_of=[8.0], worst_weight=0.5) == pytest.approx(
        6.0 + 4.0 + FAILURE_PENALTY / 2)
    with pytest.raises(ValueError, match=r"worst_weight must be a finite number >= 0, got -1"):
        objective_value([1.0], 0, [1.0], -1.0)
    with pytest.raises(ValueError, match=r"failures must lie in \[0, 1\]"):
        objective_value([5.0], 2)


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(ObjectiveWeights)])
def test_a_negative_weight_is_named(field):
    with pytest.raises(ValueError, match=rf"ObjectiveWeights.{field} must be a finite number >= 0"):
        ObjectiveWeights(**{field: -1.0})


def test_the_rl_objective_keeps_its_meaning():
    # fbmpc sweep's objective is E_λ + E_P: every other term weighs 0
    assert RL_WEIGHTS.force == RL_WEIGHTS.position == 1.0
    assert all(getattr(RL_WEIGHTS, f.name) == 0.0 for f in dataclasses.fields(ObjectiveWeights)
               if f.name not in ("force", "position"))
