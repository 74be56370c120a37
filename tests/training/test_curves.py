"""Learning curves: the flat rule on synthetic curves, the evaluation's columns, the seeds'
band, reading ``evaluations.csv``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fakes import run_record as record
from fbmpc_gym.training.curves import CURVE_METRICS, FlatRule, read_curve, score_records, seed_band


def rows_of(values, metric="objective", freq=10):
    """Evaluation rows at 0, freq, 2 freq, ... with ``values`` in ``metric``."""
    return [{"timesteps": k * freq, metric: v} for k, v in enumerate(values)]


# --------------------------------------------------------------------------- the flat rule
@pytest.mark.parametrize("values, flat_at", [
    ([9.0, 5.0, 4.0, 3.0, 3.05, 3.1], 50),        # 3.0-3.1: 3.3 % of 3.0
    ([9.0, 5.0, 4.0, 3.0, 3.2, 3.1, 3.12], 60),   # 3.0-3.2 is 6.7 %: flat one evaluation later
    ([9.0, 5.0, 4.0, 3.0, 2.5, 2.0, 1.5], None),  # still improving
    ([3.0, 3.0, 3.0], None),                      # the untrained policy at 0 steps does not count
    ([9.0, 3.0, 3.0, 3.0], 30),
    ([9.0, 3.0, math.nan, 3.0, 3.0, 3.0], 50),    # a NaN inside the window is not flat
    ([9.0, 3.0, 3.15, 3.0], 30),                  # exactly 5 % of the smallest value
    ([9.0, 3.0, 3.1501, 3.0], None),
])
def test_flat_rule_finds_the_first_flat_evaluation(values, flat_at):
    assert FlatRule().flat_at(rows_of(values)) == flat_at


def test_flat_rule_takes_its_window_tolerance_and_column():
    rows = rows_of([-900.0, -500.0, -420.0, -410.0, -400.0], metric="return_mean")
    assert FlatRule(metric="return_mean").flat_at(rows) == 40  # negative values: |smallest|
    assert FlatRule(metric="return_mean", window=4).flat_at(rows) is None
    assert FlatRule(metric="return_mean", tolerance=0.25).flat_at(rows) == 30  # 90 <= 102.5
    assert FlatRule().flat_at(rows) is None  # no objective column: NaN, never flat
    assert FlatRule().is_flat([1.0, 1.0]) is False  # fewer values than the window


@pytest.mark.parametrize("kwargs, error, match", [
    ({"metric": "return"}, ValueError, "flat metric must be one of"),
    ({"window": 1}, ValueError, "flat window must be an int >= 2, got 1"),
    ({"window": 2.0}, TypeError, "flat window must be an int"),
    ({"tolerance": 0.0}, ValueError, "flat tolerance must be a finite number > 0"),
    ({"tolerance": math.inf}, ValueError, "flat tolerance must be a finite number"),
])
def test_flat_rule_errors_name_the_parameter(kwargs, error, match):
    with pytest.raises(error, match=match):
        FlatRule(**kwargs)


# --------------------------------------------------------------------------- the columns
def test_evaluation_columns_are_the_tables_means_and_maxima_and_the_sweeps_objective():
    records = [record(300, 5.0, 2.0, 1.0, 60.0, chatter_nm=0.2, liftoff_samples=0,
                      landing_overshoot_n=4.0, circle_start_error_n=6.0),
               record(301, 5.0, 4.0, 3.0, 70.0, chatter_nm=0.4, liftoff_samples=10,
                      landing_overshoot_n=8.0, circle_start_error_n=2.0),
               record(300, -3.0, 0.0, 0.0, 0.0, status="failed")]
    row = score_records(records)
    # J = mean over runs of (E_λ + E_P), a failed run counting 20, + 50 · failed fraction
    assert row["objective"] == pytest.approx((3.0 + 7.0 + 20.0) / 3 + 50.0 / 3)
    assert row["force_mae_n"] == pytest.approx(3.0) and row["position_mae_mm"] == pytest.approx(2.0)
    assert row["force_max_n"] == 70.0 and row["break_pct"] == 0.0  # maxima
    assert row["chatter_nm"] == pytest.approx(0.3) and row["liftoff_samples"] == pytest.approx(5.0)
    assert row["landing_overshoot_n"] == pytest.approx(6.0)
    assert row["circle_start_error_n"] == pytest.approx(4.0)
    assert row["n_failed"] == 1
    assert set(CURVE_METRICS) <= set(row)
    only_failed = score_records([records[2]])
    assert only_failed["objective"] == 70.0 and math.isnan(only_failed["force_mae_n"])
    with pytest.raises(ValueError, match="records must hold at least one episode"):
        score_records([])
    with pytest.raises(ValueError, match="one controller and PID setting"):
        score_records([records[0], {**records[1], "controller": "d"}])


def test_seed_band_matches_evaluations_by_step_and_averages_wall_time():
    a = [{"timesteps": 0, "env_steps": 0, "wall_time_s": 0.0, "objective": 4.0},
         {"timesteps": 50, "env_steps": 500, "wall_time_s": 10.0, "objective": 2.0},
         {"timesteps": 100, "env_steps": 1000, "wall_time_s": 20.0, "objective": 1.0}]
    b = [{"timesteps": 0, "env_steps": 0, "wall_time_s": 0.0, "objective": 6.0},
         {"timesteps": 50, "env_steps": 500, "wall_time_s": 30.0, "objective": math.nan}]
    x, mean, low, high, n = seed_band([a, b], "objective", "env_steps")
    np.testing.assert_array_equal(x, [0, 500, 1000])
    np.testing.assert_array_equal(mean, [5.0, 2.0, 1.0])
    np.testing.assert_array_equal(low, [4.0, 2.0, 1.0])
    np.testing.assert_array_equal(high, [6.0, 2.0, 1.0])
    np.testing.assert_array_equal(n, [2, 1, 1])
    x, *_ = seed_band([a, b], "objective", "wall_time_s")
    np.testing.assert_array_equal(x, [0.0, 10.0, 20.0])  # b's NaN at 50 steps does not count
    with pytest.raises(ValueError, match="x must be one of"):
        seed_band([a], "objective", "steps")
    # b ended on a NaN at 50 steps: it holds nothing (not its value at 0 steps)
    _, mean, _, _, n = seed_band([a, b], "objective", "env_steps", ended=[False, True])
    np.testing.assert_array_equal(mean, [5.0, 2.0, 1.0])
    np.testing.assert_array_equal(n, [2, 1, 1])
    # b ended at 50 steps with a value: it holds 3.0 at 100; x stays a's own wall time
    b[1] = {**b[1], "objective": 3.0}
    x, mean, low, high, n = seed_band([a, b], "objective", "wall_time_s", ended=[False, True])
    np.testing.assert_array_equal(x, [0.0, 20.0, 20.0])
    np.testing.assert_array_equal(mean, [5.0, 2.5, 2.0])
    np.testing.assert_array_equal(high, [6.0, 3.0, 3.0])
    np.testing.assert_array_equal(n, [2, 2, 2])
    with pytest.raises(ValueError, match="ended must have one flag per run"):
        seed_band([a, b], "objective", ended=[True])


def test_read_curve_fills_the_columns_an_older_run_did_not_write(tmp_path):
    path = tmp_path / "evaluations.csv"
    path.write_text("timesteps,env_steps,wall_time_s,force_mae_n,n_failed\n0,0,1.5,3.25,0\n")
    rows = read_curve(path)
    assert rows == [{"timesteps": 0, "env_steps": 0, "wall_time_s": 1.5, "force_mae_n": 3.25,
                     "n_failed": 0}]
    assert read_curve(tmp_path / "missing") == []


