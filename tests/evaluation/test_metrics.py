"""Metrics on synthetic signals with known answers."""

import json

import numpy as np
import pytest

from fbmpc_gym.evaluation.metrics import (
    EpisodeMetrics,
    EventWindows,
    MetricsConfig,
    causal_moving_average,
    compute_metrics,
    event_metrics,
)

DT = 0.01
T = np.arange(1000) * DT  # 0 .. 9.99 s; t >= 3 s is samples 300..999 (700 samples)
NQ = 6


def signals(**overrides):
    base = dict(
        time=T,
        force_normal=np.full(T.size, 50.0),
        force_reference=np.full(T.size, 50.0),
        tangential_error=np.zeros((T.size, 2)),
        desired_torque=np.zeros((T.size, NQ)),
        applied_torque=np.zeros((T.size, NQ)),
    )
    base.update(overrides)
    return base


def metrics(config=MetricsConfig(), **overrides):
    return compute_metrics(**signals(**overrides), config=config)


def test_perfect_tracking_gives_zero_errors():
    m = metrics()
    assert m == EpisodeMetrics(0.0, 0.0, 50.0, 0.0, 0.0, 700, chatter_nm=0.0)


def test_position_error_is_mean_norm_of_2d_tangential_error_in_mm():
    err = np.zeros((T.size, 2))
    err[:, 0], err[:, 1] = 0.003, -0.004  # norm 5 mm in the circle phase
    err[:300] = 1.0  # before 3 s: ignored
    assert metrics(tangential_error=err).position_mae_mm == pytest.approx(5.0)
    # Half the circle samples at 5 mm, half at 0: mean of norms 2.5 mm (not an RMS).
    err[650:] = 0.0
    assert metrics(tangential_error=err).position_mae_mm == pytest.approx(2.5)


def test_force_error_against_reference():
    force = np.full(T.size, 50.0)
    force[300::2] += 2.0
    force[301::2] -= 2.0
    force[:300] = 0.0  # contact phase ignored
    assert metrics(force_normal=force).force_mae_n == pytest.approx(2.0)
    ref = np.full(T.size, 40.0)
    assert metrics(force_normal=force, force_reference=ref).force_mae_n == pytest.approx(10.0)


def test_force_max_over_circle_phase_only():
    force = np.full(T.size, 50.0)
    force[100] = 500.0  # before 3 s: ignored
    force[700] = 123.0
    assert metrics(force_normal=force).force_max_n == pytest.approx(123.0)


def test_break_percentage_uses_threshold_inclusive():
    force = np.full(T.size, 50.0)
    force[300:335] = 0.0  # 35 samples
    force[335:370] = 1e-3  # exactly the threshold counts as a break: 35 more
    force[370:380] = 2e-3  # above: contact
    force[:300] = 0.0
    assert metrics(force_normal=force).break_pct == pytest.approx(100.0 * 70 / 700)


def test_torque_error_mean_over_joints_and_samples():
    desired = np.zeros((T.size, NQ))
    applied = np.zeros((T.size, NQ))
    applied[:, :4] = [1.0, -1.0, 2.0, -2.0]  # |τd − τ̂| sums to 6 over 6 joints: mean 1
    applied[:300] = 100.0
    assert metrics(desired_torque=desired, applied_torque=applied).torque_mae_nm == pytest.approx(1.0)


def test_causal_moving_average_known_values():
    x = np.array([3.0, 6.0, 9.0, 12.0])
    np.testing.assert_allclose(causal_moving_average(x, 2), [3.0, 4.5, 7.5, 10.5])
    np.testing.assert_allclose(causal_moving_average(x, 3), [3.0, 4.5, 6.0, 9.0])
    np.testing.assert_allclose(causal_moving_average(x, 1), x)
    two_d = np.stack([x, -x], axis=1)
    np.testing.assert_allclose(causal_moving_average(two_d, 2)[:, 1], [-3.0, -4.5, -7.5, -10.5])
    # Causal: changing the future does not change the past.
    y = x.copy()
    y[3] = 1e6
    np.testing.assert_allclose(causal_moving_average(y, 3)[:3], causal_moving_average(x, 3)[:3])
    with pytest.raises(ValueError, match="window"):
        causal_moving_average(x, 0)


def test_smoothing_option_filters_and_hides_short_breaks():
    force = np.full(T.size, 50.0)
    force[0::2] += 2.0
    force[1::2] -= 2.0
    assert metrics(force_normal=force).force_mae_n == pytest.approx(2.0)
    assert metrics(MetricsConfig(smoothing_window=2), force_normal=force).force_mae_n == pytest.approx(0.0, abs=1e-12)
    # A 10-sample lift-off: counted raw, averaged away by the reference's 21-sample filter.
    force = np.full(T.size, 50.0)
    force[500:510] = 0.0
    assert metrics(force_normal=force).break_pct == pytest.approx(100.0 * 10 / 700)
    assert metrics(MetricsConfig(smoothing_window=21), force_normal=force).break_pct == 0.0
    assert MetricsConfig().smoothing_window == 1  # documented default: no smoothing


def test_no_circle_samples_gives_none_and_bad_input_raises():
    short = {k: v[:200] for k, v in signals().items()}
    assert compute_metrics(**short) is None
    bad = signals()
    bad["force_normal"] = bad["force_normal"].copy()
    bad["force_normal"][400] = np.nan
    with pytest.raises(ValueError, match="force_normal"):
        compute_metrics(**bad)
    with pytest.raises(ValueError, match="tangential_error"):
        compute_metrics(**signals(tangential_error=np.zeros((T.size, 3))))
    with pytest.raises(ValueError, match="applied_torque"):
        compute_metrics(**signals(applied_torque=np.zeros((T.size, NQ + 1))))
    with pytest.raises(ValueError, match="smoothing_window"):
        MetricsConfig(smoothing_window=0)


def test_metrics_round_trip_dict():
    m = metrics()
    assert EpisodeMetrics.from_dict(m.as_dict()) == m


def test_chatter_is_median_command_change_over_the_circle():
    # Joint 0 alternates ±3 N·m every sample in the circle phase (|Δ| = 6 on one of 6 joints,
    # mean over joints 1 N·m), joint 1 ramps by 0.6 N·m per sample (mean 0.1): chatter 1.1.
    td = np.zeros((T.size, NQ))
    circle = T >= 3.0
    td[circle, 0] = 3.0 * (-1.0) ** np.arange(circle.sum())
    td[:, 1] = 0.6 * np.arange(T.size)
    td[:300, 0] = 100.0 * np.arange(300)  # large changes before the circle do not count
    m = metrics(desired_torque=td, applied_torque=td)
    # the first circle sample changes from 29900 to 3 N·m: one outlier the median ignores
    assert m.chatter_nm == pytest.approx((6.0 + 0.6) / NQ, rel=1e-12)


def test_velocity_ratio_peak_is_over_the_whole_episode():
    ratio = np.full((T.size, NQ), 0.5)
    ratio[10, 4] = 3.0  # in the reach phase, long before the circle window
    assert metrics().velocity_ratio_max is None  # not logged
    assert compute_metrics(**signals(), joint_velocity_ratio=ratio).velocity_ratio_max == 3.0
    ratio[5, 0] = np.nan  # an env that did not report it at some step: unknown, not a number
    assert compute_metrics(**signals(), joint_velocity_ratio=ratio).velocity_ratio_max is None
    with pytest.raises(ValueError, match="joint_velocity_ratio"):
        compute_metrics(**signals(), joint_velocity_ratio=ratio[:10])


def test_solver_metrics_count_converged_solves_and_iterations():
    status = np.array(["converged"] * 900 + ["max_iterations"] * 80 + ["failed"] * 10 + [""] * 10)
    iterations = np.concatenate([np.full(900, 3.0), np.full(90, 8.0), np.full(10, np.nan)])
    m = compute_metrics(**signals(), solver_status=status, solver_iterations=iterations)
    assert m.converged_pct == pytest.approx(100.0 * 900 / 990)  # steps without a solve excluded
    assert m.mean_iterations == pytest.approx((900 * 3 + 90 * 8) / 990)
    assert metrics().converged_pct is None and metrics().mean_iterations is None


def test_old_records_without_behaviour_metrics_load():
    m = EpisodeMetrics.from_dict(dict(position_mae_mm=1.0, force_mae_n=2.0, force_max_n=3.0,
                                      break_pct=0.0, torque_mae_nm=4.0, n_samples=5))
    assert m.chatter_nm is None and m.converged_pct is None
    assert EpisodeMetrics.from_dict(m.as_dict()) == m


# --------------------------------------------------------------------------- event metrics
# On the 10 ms grid T: the ramp [1, 2) s is samples 100..199, the circle's first second
# [3, 4) s samples 300..399.
WINDOWS = EventWindows(ramp_start=1.0, ramp_end=2.0, circle_start=3.0)


def events(force, reference=None, windows=WINDOWS, threshold=1e-3):
    reference = np.full(T.size, 50.0) if reference is None else reference
    return event_metrics(T, force, reference, windows, threshold)


def test_landing_overshoot_is_the_largest_excess_over_the_ramp_only():
    reference = np.where(T < 1.0, 0.0, np.minimum(5.0 + 45.0 * (T - 1.0), 50.0))
    force = reference - 1.0
    force[150] += 8.0  # t = 1.5 s: 7 N above the ramp
    force[99] += 40.0  # t = 0.99 s, before the ramp: not counted
    force[200] += 30.0  # t = 2.0 s, after it: not counted
    assert events(force, reference)["landing_overshoot_n"] == pytest.approx(7.0)
    # below the reference all along: the overshoot is negative
    assert events(reference - 1.0, reference)["landing_overshoot_n"] == pytest.approx(-1.0)
    short = event_metrics(T[:100], force[:100], reference[:100], WINDOWS)
    assert short["landing_overshoot_n"] is None  # the episode never reached the ramp


def test_liftoffs_count_the_samples_after_the_first_touch_and_the_longest_run():
    force = np.full(T.size, 50.0)
    force[:62] = 0.0  # in the air until the first touch at t = 0.62 s: not a lift-off
    force[100:105] = 0.0  # 5 samples
    force[300:312] = 0.0  # 12 samples: the longest, 120 ms
    force[500] = 1e-3  # at the threshold: out of contact
    force[999] = 0.0  # the last sample
    m = events(force)
    assert m["liftoff_samples"] == 5 + 12 + 1 + 1
    assert m["liftoff_max_ms"] == pytest.approx(120.0)
    assert events(np.full(T.size, 50.0))["liftoff_samples"] == 0
    assert events(np.full(T.size, 50.0))["liftoff_max_ms"] == 0.0
    never = events(np.zeros(T.size))
    assert never["liftoff_samples"] is None and never["liftoff_max_ms"] is None


def test_circle_start_error_and_the_time_it_takes_to_stay_under_5_n():
    force = np.full(T.size, 50.0)
    force[250] += 30.0  # before the circle: ignored by both
    force[310] -= 13.0  # t = 3.10 s
    force[350] += 9.0
    force[399] += 6.0  # t = 3.99 s, the last sample of the first second
    force[450] += 4.9  # under the band
    m = events(force)
    assert m["circle_start_error_n"] == pytest.approx(13.0)
    assert m["circle_settle_s"] == pytest.approx(1.0)  # from the sample after 3.99 s
    force[420] += 5.0  # exactly 5 N is not under it
    assert events(force)["circle_settle_s"] == pytest.approx(1.21)
    assert events(force)["circle_start_error_n"] == pytest.approx(13.0)  # 4.2 s: after the window
    assert events(np.full(T.size, 50.0))["circle_settle_s"] == 0.0
    late = np.full(T.size, 50.0)
    late[999] += 6.0  # never settles: the time to the end plus one sample
    assert events(late)["circle_settle_s"] == pytest.approx(7.0)
    # a push cuts the settling window at its start: an error inside the push does not count
    force[620] += 20.0
    pushed = WINDOWS._replace(pushes=((6.0, 6.5),))
    assert events(force, windows=pushed)["circle_settle_s"] == pytest.approx(1.21)
    assert events(force)["circle_settle_s"] == pytest.approx(3.21)


def test_push_errors_over_each_push_and_the_second_after_it():
    force = np.full(T.size, 50.0)
    force[400:450] += 2.0  # the first push [4.0, 4.5) s
    force[450:550] += 1.0  # the second after it, [4.5, 5.5) s ...
    force[460:470] -= 5.0  # ... of which 10 samples 4 N below: (90·1 + 10·4) / 100 = 1.3
    force[980:] -= 3.0  # the second push [9.8, 10.3) s: its 20 samples before the end
    windows = WINDOWS._replace(pushes=((4.0, 4.5), (9.8, 10.3)))
    m = events(force, windows=windows)
    assert m["push_force_mae_n"] == pytest.approx((2.0, 3.0))
    assert m["after_push_force_mae_n"][0] == pytest.approx(1.3)
    assert m["after_push_force_mae_n"][1] is None  # the episode ended before it
    assert events(force)["push_force_mae_n"] is None  # no pushes: no push error


def test_event_metrics_reach_the_episode_metrics_unsmoothed_and_round_trip():
    force = np.full(T.size, 50.0)
    force[150] += 7.0
    force[500:510] = 0.0  # 10 samples: a 100 ms lift-off
    windows = WINDOWS._replace(pushes=((6.0, 6.5),))
    m = compute_metrics(**signals(force_normal=force), events=windows)
    assert m.landing_overshoot_n == pytest.approx(7.0)
    assert (m.liftoff_samples, m.liftoff_max_ms) == (10, pytest.approx(100.0))
    assert m.circle_start_error_n == 0.0 and m.circle_settle_s == pytest.approx(2.1)
    assert m.push_force_mae_n == (0.0,) and m.after_push_force_mae_n == (0.0,)
    # the 21-sample filter would average the lift-off away: the events see the signal itself
    smoothed = compute_metrics(**signals(force_normal=force), events=windows,
                               config=MetricsConfig(smoothing_window=21))
    assert smoothed.break_pct == 0.0 and smoothed.liftoff_samples == 10
    assert EpisodeMetrics.from_dict(json.loads(json.dumps(m.as_dict()))) == m
    assert compute_metrics(**signals(force_normal=force)).landing_overshoot_n is None  # no windows


def test_event_windows_from_the_task_and_its_pushes():
    from fbmpc_gym.envs.disturbances import Push
    from fbmpc_gym.envs.task import PolishingTask

    push = Push("iiwa_link_4", 4.5, 0.5, (0.0, 40.0, 0.0))
    assert EventWindows.of(PolishingTask(), [push]) == EventWindows(1.0, 2.0, 3.0, ((4.5, 5.0),))
