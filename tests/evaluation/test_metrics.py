"""Metrics on synthetic signals with known answers."""

import json
import re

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


# --------------------------------------------------------------------------- hand-computed series
# Six samples at 2 ms, the window (t >= 3 s) holds the last three; every value by hand.
HAND_T = np.array([2.994, 2.996, 2.998, 3.000, 3.002, 3.004])


def hand(**overrides):
    base = dict(time=HAND_T, force_normal=np.full(6, 50.0), force_reference=np.full(6, 50.0),
                tangential_error=np.zeros((6, 2)), desired_torque=np.zeros((6, 2)),
                applied_torque=np.zeros((6, 2)))
    base.update(overrides)
    config = base.pop("config", MetricsConfig())
    return compute_metrics(**base, config=config)


def test_chatter_window_starts_with_the_change_into_its_first_sample():
    """Changes |Δτd| per sample (mean over 2 joints): 0, 0, 6 (into 3.000 s), 0, 2. The window's
    three samples carry 6, 0 and 2: median 2. Shifted by one sample it would be 0, 2 (or
    0, 6, 0): medians 1 or 0."""
    td = np.array([[0, 0], [0, 0], [0, 0], [12, 0], [12, 0], [12, 4]], dtype=float)
    assert hand(desired_torque=td, applied_torque=td).chatter_nm == 2.0


def test_force_max_is_the_largest_magnitude_in_the_window():
    """λ_max = max |λ_n|: a pull of −30 N outweighs 10 N of push; 99 N before 3 s is out."""
    m = hand(force_normal=np.array([99.0, 0.0, 0.0, 10.0, -30.0, 5.0]))
    assert m.force_max_n == 30.0
    assert m.force_mae_n == pytest.approx((40.0 + 80.0 + 45.0) / 3)
    assert m.break_pct == pytest.approx(100.0 / 3)  # the −30 N sample is out of contact


def test_hand_series_every_paper_metric():
    e = np.array([[9, 9], [9, 9], [9, 9], [0.003, 0.004], [0.0, 0.0], [-0.006, 0.008]])
    td = np.array([[1, 1], [1, 1], [1, 1], [2.0, -2.0], [1.0, 0.0], [0.0, 4.0]])
    ta = np.array([[0, 0], [0, 0], [0, 0], [1.0, -1.0], [1.0, 1.0], [0.0, 0.0]])
    force = np.array([7.0, 7.0, 7.0, 49.0, 0.0005, 53.0])
    reference = np.array([0.0, 0.0, 0.0, 50.0, 50.0, 50.0])
    m = hand(tangential_error=e, desired_torque=td, applied_torque=ta, force_normal=force,
             force_reference=reference)
    assert m.n_samples == 3
    assert m.position_mae_mm == pytest.approx(1000.0 * (0.005 + 0.0 + 0.010) / 3)
    assert m.force_mae_n == pytest.approx((1.0 + 49.9995 + 3.0) / 3)
    assert m.force_max_n == 53.0
    assert m.break_pct == pytest.approx(100.0 / 3)  # 0.5 mN <= the 1 mN threshold
    assert m.torque_mae_nm == pytest.approx((1 + 1 + 0 + 1 + 0 + 4) / 6)
    # the window's lower edge: a sample logged 1e-10 s before 3 s counts, one 1e-8 s before not
    assert hand(time=HAND_T - np.array([0, 0, 1e-8, 1e-10, 0, 0])).n_samples == 3
    assert hand(time=HAND_T - np.array([0, 0, 0, 1e-8, 0, 0])).n_samples == 2


def test_break_threshold_and_window_start_come_from_the_config():
    force = np.array([0.0, 0.0, 0.0, 0.2, 0.4, 60.0])
    assert hand(force_normal=force, config=MetricsConfig(break_threshold=0.3)).break_pct == \
        pytest.approx(100.0 / 3)
    assert hand(force_normal=force, config=MetricsConfig(break_threshold=0.4)).break_pct == \
        pytest.approx(200.0 / 3)
    assert hand(config=MetricsConfig(t_start=3.003)).n_samples == 1
    assert hand(config=MetricsConfig(t_start=3.01)) is None


def test_smoothing_runs_over_the_whole_episode_before_the_window():
    """A causal 2-sample average: the window's first sample averages 0 N (before 3 s) and
    10 N; E_λ against a 0 N reference is then (5 + 10 + 10) / 3."""
    force = np.array([0.0, 0.0, 0.0, 10.0, 10.0, 10.0])
    m = hand(force_normal=force, force_reference=np.zeros(6),
             config=MetricsConfig(smoothing_window=2))
    assert m.force_mae_n == pytest.approx(25.0 / 3)
    assert m.force_max_n == pytest.approx(10.0)
    # chatter is computed on the raw command, never smoothed
    td = np.array([[0, 0], [0, 0], [0, 0], [12, 0], [12, 0], [12, 4]], dtype=float)
    assert hand(desired_torque=td, applied_torque=td,
                config=MetricsConfig(smoothing_window=2)).chatter_nm == 2.0


def test_window_edge_is_the_start_minus_one_nanosecond_inclusive():
    edge = 3.0 - 1e-9  # the same double as the mask's bound
    assert hand(time=np.array([2.9, 2.95, 2.99, edge, 3.5, 3.6])).n_samples == 3
    assert hand(time=np.array([2.9, 2.95, 2.99, np.nextafter(edge, 0.0), 3.5, 3.6])).n_samples == 2


def test_no_joints_and_one_sample_windows():
    """Zero joints: no command change (chatter 0), E_τ 0. A window of one sample: no change in
    the window, chatter None."""
    empty = np.zeros((6, 0))
    m = hand(desired_torque=empty, applied_torque=empty)
    assert (m.chatter_nm, m.torque_mae_nm) == (0.0, 0.0)
    one = compute_metrics(time=np.array([3.0]), force_normal=np.array([50.0]),
                          force_reference=np.array([50.0]), tangential_error=np.zeros((1, 2)),
                          desired_torque=np.ones((1, 2)), applied_torque=np.ones((1, 2)))
    assert one.n_samples == 1 and one.chatter_nm is None


@pytest.mark.parametrize("name", ["force_normal", "force_reference", "tangential_error",
                                  "desired_torque", "applied_torque"])
def test_every_series_needs_as_many_samples_as_time(name):
    base = dict(time=HAND_T, force_normal=np.full(6, 50.0), force_reference=np.full(6, 50.0),
                tangential_error=np.zeros((6, 2)), desired_torque=np.zeros((6, 2)),
                applied_torque=np.zeros((6, 2)))
    base[name] = base[name][:5]
    with pytest.raises(ValueError, match=rf"^{name} must have as many samples as time \(6\), got 5$"):
        compute_metrics(**base)


@pytest.mark.parametrize("name, value, shape", [
    ("time", np.zeros((6, 1)), r"\(T\)"),
    ("force_normal", np.zeros((6, 1)), r"\(T\)"),
    ("force_reference", np.zeros(()), r"\(T\)"),
    ("tangential_error", np.zeros((6, 3)), r"\(T, 2\)"),
    ("desired_torque", np.zeros(6), r"\(T, n\)"),
    ("applied_torque", np.zeros((6, 3)), r"\(T, 2\)"),
])
def test_shape_errors_name_the_series_and_its_shape(name, value, shape):
    base = dict(time=HAND_T, force_normal=np.full(6, 50.0), force_reference=np.full(6, 50.0),
                tangential_error=np.zeros((6, 2)), desired_torque=np.zeros((6, 2)),
                applied_torque=np.zeros((6, 2)))
    base[name] = value
    with pytest.raises(ValueError, match=rf"^{name} must have shape {shape}, got {re.escape(str(value.shape))}$"):
        compute_metrics(**base)


@pytest.mark.parametrize("name", ["time", "force_normal", "tangential_error", "applied_torque"])
def test_non_finite_samples_name_the_series(name):
    base = dict(time=HAND_T.copy(), force_normal=np.full(6, 50.0), force_reference=np.full(6, 50.0),
                tangential_error=np.zeros((6, 2)), desired_torque=np.zeros((6, 2)),
                applied_torque=np.zeros((6, 2)))
    base[name] = base[name].copy()
    base[name][0] = np.nan
    with pytest.raises(ValueError, match=rf"^{name} contains non-finite values: metrics need a finite signal$"):
        compute_metrics(**base)


def test_config_checks_and_their_messages():
    assert MetricsConfig(t_start=0.0).t_start == 0.0 and MetricsConfig(t_start=0.5).t_start == 0.5
    assert MetricsConfig(break_threshold=0.0).break_threshold == 0.0
    for bad in (float("nan"), float("inf"), -1.0):
        with pytest.raises(ValueError, match=rf"^t_start must be a finite time >= 0 s, got {bad!r}$"):
            MetricsConfig(t_start=bad)
        with pytest.raises(ValueError, match=rf"^break_threshold must be a finite force >= 0 N, got {bad!r}$"):
            MetricsConfig(break_threshold=bad)
    for bad in (0, 2.0):
        with pytest.raises(ValueError, match=r"^smoothing_window must be an int >= 1 \(1 = no smoothing, "
                                             r"21 = the reference scripts' moving average\), got "):
            MetricsConfig(smoothing_window=bad)


def test_float32_series_are_computed_in_float64():
    """A policy's float32 commands (or float32 logs) give the metrics of the same values in
    float64, not float32 arithmetic."""
    rng = np.random.default_rng(3)
    series = dict(time=T.astype(np.float32), force_normal=rng.uniform(40, 60, T.size).astype(np.float32),
                  force_reference=np.full(T.size, 50.0, dtype=np.float32),
                  tangential_error=rng.normal(0, 1e-3, (T.size, 2)).astype(np.float32),
                  desired_torque=rng.normal(0, 3, (T.size, NQ)).astype(np.float32),
                  applied_torque=rng.normal(0, 3, (T.size, NQ)).astype(np.float32))
    extra32 = dict(solver_iterations=rng.integers(1, 9, T.size).astype(np.float32) / 3,
                   solver_status=np.full(T.size, "converged"))
    as64 = {k: v.astype(np.float64) for k, v in series.items()}
    extra64 = dict(extra32, solver_iterations=extra32["solver_iterations"].astype(np.float64))
    for config in (MetricsConfig(), MetricsConfig(smoothing_window=21)):
        assert compute_metrics(**series, **extra32, config=config) == \
            compute_metrics(**as64, **extra64, config=config)
    smoothed = causal_moving_average(series["force_normal"], 5)
    assert smoothed.dtype == np.float64
    np.testing.assert_array_equal(smoothed, causal_moving_average(as64["force_normal"], 5))


def test_phase_force_mae_is_the_mean_error_over_one_phase():
    from fbmpc_gym.evaluation.metrics import phase_force_mae

    phase = np.array([1, 2, 2, 2, 3])
    force = np.array([0.0, 0.0, 12.0, 50.0, 40.0])
    reference = np.array([5.0, 5.0, 10.0, 50.0, 50.0])
    assert phase_force_mae(force, reference, phase, 2) == pytest.approx((5.0 + 2.0 + 0.0) / 3)
    assert phase_force_mae(force, reference, phase, 0) is None
    with pytest.raises(ValueError, match="must be \\(T,\\) series of one length"):
        phase_force_mae(force[:4], reference, phase, 2)
