"""The state estimator on known signals: noise attenuation, phase lag at 3 rad/s, the gain.

The updates are the oracle's (``presolve_oracle``), which test_presolve.py holds bit for bit
to the agents' C pre-solve stage; the gains and bounds are the estimator's and observer's own.
"""

import math
import re

import numpy as np
import pytest

from fbmpc_gym.agents.estimation import (
    DISTURBANCE_LIMIT_FRACTION,
    DisturbanceObserver,
    EstimatorConfig,
    StateEstimator,
    steady_state_kalman_gain,
)
from presolve_oracle import update_disturbance, update_estimate

DT = 0.002  # s, the control period
OMEGA = 3.0  # rad/s, the circle's angular speed
NQ = 6


def _sine_run(config: EstimatorConfig, seconds: float = 20.0, seed: int = 0):
    """Estimate q = 0.3 sin(ωt + φ_j), dq = its derivative, measured with σ = 1e-3 noise."""
    t = np.arange(int(seconds / DT)) * DT
    phases = np.linspace(0.0, 2.0, NQ)
    q = 0.3 * np.sin(OMEGA * t[:, None] + phases)
    dq = 0.3 * OMEGA * np.cos(OMEGA * t[:, None] + phases)
    rng = np.random.default_rng(seed)
    measured = np.hstack([q, dq]) + rng.normal(0.0, 1e-3, (t.size, 2 * NQ))
    estimator = StateEstimator(config, NQ, 2 * NQ, DT)
    estimate, out = None, np.empty_like(measured)
    for k in range(t.size):
        estimate = out[k] = update_estimate(estimator, estimate, measured[k])
    return t, q, measured[:, :NQ], out[:, :NQ]


def _lag_s(t, truth, signal):
    """Time lag (s) of ``signal`` behind ``truth`` at ω, from their phases at ω (after 2 s)."""
    keep = t > 2.0
    basis = np.exp(-1j * OMEGA * t[keep])
    phase_truth = np.angle(basis @ truth[keep])
    phase_signal = np.angle(basis @ signal[keep])
    return float(np.mean(np.angle(np.exp(1j * (phase_truth - phase_signal))) / OMEGA))


def test_kalman_filter_attenuates_position_noise_without_lag():
    t, q, measured, estimate = _sine_run(EstimatorConfig(kind="kalman"))
    keep = t > 2.0
    noise_in = np.std(measured[keep] - q[keep])
    noise_out = np.std(estimate[keep] - q[keep])
    assert noise_in == pytest.approx(1e-3, rel=0.05)
    # the filter integrates the (accurate) velocity: about 20x less position noise
    assert noise_out / noise_in < 0.1
    assert abs(_lag_s(t, q, estimate)) < 1e-4  # under 0.1 ms at 3 rad/s


def test_lowpass_filter_lags_like_a_first_order_filter():
    cutoff = 20.0
    config = EstimatorConfig(kind="lowpass", lowpass_cutoff_hz=cutoff)
    t, q, measured, estimate = _sine_run(config)
    # a discrete first-order low-pass y⁺ = y + β(u − y) at ω lags by arg(1 − (1 − β)e^{−jωdt})/ω
    beta = 1.0 - np.exp(-2 * np.pi * cutoff * DT)
    z = np.exp(1j * OMEGA * DT)
    expected = -np.angle(beta * z / (z - (1.0 - beta))) / OMEGA
    assert _lag_s(t, q, estimate) == pytest.approx(expected, rel=0.05)
    assert expected > 5e-3  # about 8 ms: what the Kalman filter avoids
    # white noise alone comes out with std σ·sqrt(β / (2 − β))
    estimator = StateEstimator(config, NQ, 2 * NQ, DT)
    noise = np.random.default_rng(3).normal(0.0, 1e-3, (20000, 2 * NQ))
    estimate, out = None, []
    for sample in noise:
        estimate = update_estimate(estimator, estimate, sample)
        out.append(estimate)
    assert np.std(out[100:]) == pytest.approx(1e-3 * np.sqrt(beta / (2 - beta)), rel=0.05)


def test_none_passes_the_measurement_through():
    estimator = StateEstimator(EstimatorConfig(kind="none"), NQ, 2 * NQ + 1, DT)
    x = np.arange(2 * NQ + 1, dtype=float)
    previous = np.zeros_like(x)
    out = update_estimate(estimator, previous, x)
    np.testing.assert_array_equal(out, x)
    assert out is not x and estimator.passthrough


def test_extra_channel_low_pass_has_its_time_constant():
    """A step on λ̂ reaches 1 − e^{-1} after 1/(2π f_c) and q, dq are left to the filter."""
    cutoff = 50.0
    estimator = StateEstimator(
        EstimatorConfig(kind="none", extra_cutoff_hz=cutoff), NQ, 2 * NQ + 1, DT
    )
    estimate = update_estimate(estimator, None, np.zeros(2 * NQ + 1))
    step = np.zeros(2 * NQ + 1)
    step[-1] = 1.0
    values = []
    for _ in range(50):
        estimate = update_estimate(estimator, estimate, step)
        values.append(estimate[-1])
    time_constant = 1.0 / (2 * np.pi * cutoff)
    k = int(round(time_constant / DT))  # 1.6 -> 2 steps: compare with the exact discrete value
    assert values[k - 1] == pytest.approx(1.0 - np.exp(-k * DT / time_constant), rel=1e-12)
    np.testing.assert_array_equal(estimate[: 2 * NQ], 0.0)


def test_kalman_gain_is_the_riccati_fixed_point():
    config = EstimatorConfig(acceleration_std=30.0)
    gain = steady_state_kalman_gain(config, DT)
    a = np.array([[1.0, DT], [0.0, 1.0]])
    g = np.array([[DT * DT / 2], [DT]])
    q = 30.0**2 * g @ g.T
    r = np.diag([1e-6, 1e-6])
    # from the gain, recover P⁻ = L R (I − L)⁻¹ and check it is a fixed point
    predicted = gain @ r @ np.linalg.inv(np.eye(2) - gain)
    again = a @ ((np.eye(2) - gain) @ predicted) @ a.T + q
    np.testing.assert_allclose(again, predicted, rtol=1e-9)
    # the position is corrected slowly, the velocity almost fully by dq̂; the q/dq coupling
    # is half a step (the filter integrates the velocity with the trapezoidal rule)
    assert gain[0, 0] < 0.01 and gain[1, 1] > 0.99
    assert gain[0, 1] == pytest.approx(DT / 2, rel=0.05)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(kind="kalmann"), "kind"),
        (dict(position_noise_std=0.0), "position_noise_std"),
        (dict(acceleration_std=-1.0), "acceleration_std"),
        (dict(lowpass_cutoff_hz=float("inf")), "lowpass_cutoff_hz"),
        (dict(extra_cutoff_hz=0.0), "extra_cutoff_hz"),
        (dict(disturbance_cutoff_hz=-1.0), "disturbance_cutoff_hz"),
        (dict(disturbance_cutoff_hz=float("nan")), "disturbance_cutoff_hz"),
    ],
)
def test_bad_settings_name_the_field(kwargs, word):
    with pytest.raises(ValueError, match=word):
        EstimatorConfig(**kwargs)
    with pytest.raises(TypeError, match="EstimatorConfig"):
        StateEstimator("kalman", NQ, 2 * NQ, DT)


# A two-joint plant with a constant inertia: M·ddq = τ + d, integrated like the model (Euler).
INERTIA = np.array([2.0, 0.5])  # kg·m²


def _double_integrator_residual(x_previous, torque, contact, dq, disturbance):
    predicted = x_previous[2:4] + DT * torque / INERTIA
    return INERTIA * (dq - predicted) / DT


def _observe(cutoff_hz, disturbance, steps, noise_std=0.0, limits=(100.0, 100.0), seed=0,
             **jump):
    """d̂ over ``steps`` periods of the plant driven by a sine command plus ``disturbance``
    (N·m), the velocity measured with ``noise_std`` (rad/s) of noise; ``jump``: the jump
    detector's EstimatorConfig fields."""
    rng = np.random.default_rng(seed)
    observer = DisturbanceObserver(EstimatorConfig(disturbance_cutoff_hz=cutoff_hz, **jump),
                                   np.array(limits), DT)
    q, dq = np.zeros(2), np.zeros(2)
    estimate = np.zeros(observer.state_size)
    history = []
    for k in range(steps):
        torque = 3.0 * np.sin(2 * np.pi * 0.7 * k * DT) * np.ones(2)
        x_previous = np.concatenate((q, dq + noise_std * rng.standard_normal(2)))
        dq = dq + DT * (torque + disturbance(k * DT)) / INERTIA
        q = q + DT * dq
        measured = dq + noise_std * rng.standard_normal(2)
        estimate = update_disturbance(observer, _double_integrator_residual, estimate, x_previous,
                                      torque, 0.0, measured, DT, (k + 1) * DT)
        history.append(estimate[:2].copy())
    return observer, np.array(history)


def test_disturbance_observer_recovers_a_constant_torque_with_its_time_constant():
    # a first-order filter of the exact residual: 1 − e⁻¹ of a step after one time constant,
    # within 0.1 % after seven, whatever the command does
    bias = np.array([4.0, -1.5])
    cutoff = 2.0
    tau = 1.0 / (2 * np.pi * cutoff)
    _, history = _observe(cutoff, lambda t: bias, steps=int(7 * tau / DT) + 1)
    one_tau = history[int(round(tau / DT)) - 1]
    np.testing.assert_allclose(one_tau / bias, 1 - np.exp(-1), atol=0.01)
    np.testing.assert_allclose(history[-1], bias, rtol=1e-3)


def test_disturbance_observer_filters_velocity_noise_and_lags_a_slow_disturbance():
    # noise: 1e-3 rad/s on dq is 1 N·m·s/rad·(1e-3/DT)·√2 ≈ 1.4 N·m raw on the 2 kg·m² joint;
    # the 1 Hz observer leaves under 0.25 N·m; a 0.48 Hz (3 rad/s) disturbance comes through
    # with the first-order filter's gain and lag
    cutoff, omega = 1.0, 3.0
    amplitude = np.array([2.0, 1.0])
    steps = 5000
    _, noisy = _observe(cutoff, lambda t: np.zeros(2), steps=steps, noise_std=1e-3)
    assert np.std(noisy[1000:, 0]) < 0.25
    _, history = _observe(cutoff, lambda t: amplitude * np.sin(omega * t), steps=steps)
    t = np.arange(1, steps + 1) * DT
    late = t > 2.0
    # least-squares fit of a·sin + b·cos on joint 0
    basis = np.stack([np.sin(omega * t[late]), np.cos(omega * t[late])], 1)
    (a, b), *_ = np.linalg.lstsq(basis, history[late, 0] / amplitude[0], rcond=None)
    ratio = omega / (2 * np.pi * cutoff)
    assert np.hypot(a, b) == pytest.approx(1 / np.sqrt(1 + ratio**2), abs=0.02)
    assert -np.arctan2(b, a) == pytest.approx(np.arctan(ratio), abs=0.03)


def test_disturbance_observer_is_clipped_and_skips_other_intervals():
    limits = (10.0, 1.0)
    observer, history = _observe(5.0, lambda t: np.array([50.0, -50.0]), steps=500, limits=limits)
    np.testing.assert_allclose(history[-1], DISTURBANCE_LIMIT_FRACTION * np.array([1, -1]) * limits)
    d = np.array([0.3, -0.2])
    same = update_disturbance(observer, _double_integrator_residual, d, np.zeros(4), np.zeros(2),
                              0.0, np.ones(2), 2 * DT)
    np.testing.assert_array_equal(same, d)
    assert same is not d
    nan = update_disturbance(observer, _double_integrator_residual, d, np.zeros(4), np.zeros(2),
                             0.0, np.full(2, np.nan), DT)
    np.testing.assert_array_equal(nan, d)
    with pytest.raises(ValueError, match="disturbance_cutoff_hz"):
        DisturbanceObserver(EstimatorConfig(), np.ones(2), DT)


# --------------------------------------------------------------------------- checks and gains by hand
@pytest.mark.parametrize("name", ["position_noise_std", "velocity_noise_std", "acceleration_std",
                                  "lowpass_cutoff_hz"])
def test_noise_levels_and_cutoffs_must_be_finite_and_positive(name):
    with pytest.raises(ValueError, match=rf"^{name} must be finite and > 0, got 0.0$"):
        EstimatorConfig(**{name: 0.0})
    with pytest.raises(ValueError, match=rf"^{name} must be finite and >= 0, got inf$"):
        EstimatorConfig(**{name: float("inf")})
    for name in ("extra_cutoff_hz", "disturbance_cutoff_hz"):
        with pytest.raises(ValueError, match=rf"^{name} must be None or finite and > 0 Hz, got inf$"):
            EstimatorConfig(**{name: float("inf")})


def test_estimator_arguments_are_checked_by_name():
    with pytest.raises(TypeError, match=r"^estimator must be an EstimatorConfig, got dict$"):
        StateEstimator({"kind": "none"}, NQ, 2 * NQ, DT)
    with pytest.raises(ValueError, match=r"^dt must be > 0 s, got 0.0$"):
        StateEstimator(EstimatorConfig(), NQ, 2 * NQ, 0.0)
    with pytest.raises(ValueError, match=r"^nx must be >= 2·nq = 6, got 5$"):
        StateEstimator(EstimatorConfig(), 3, 5, DT)
    StateEstimator(EstimatorConfig(), 3, 6, DT)


def test_gains_of_the_period_and_of_other_intervals_by_hand():
    config = EstimatorConfig(kind="kalman", extra_cutoff_hz=20.0)
    est = StateEstimator(config, 2, 5, DT)
    np.testing.assert_array_equal(est.gain, steady_state_kalman_gain(config, DT))
    assert est.lowpass_gain == 1.0 - np.exp(-2.0 * np.pi * 50.0 * DT)
    assert est.extra_gain == 1.0 - np.exp(-2.0 * np.pi * 20.0 * DT)
    period = est.gains(None)
    assert est.gains(DT) is period and est.gains(DT + 5e-10) is period  # within 1 ns: the period
    other = est.gains(0.004)
    assert other is not period and est.gains(0.004) is other  # computed once, then reused
    np.testing.assert_array_equal(other.kalman, steady_state_kalman_gain(config, 0.004))
    assert other.lowpass == 1.0 - np.exp(-2.0 * np.pi * 50.0 * 0.004)
    assert est.gains(0.0040000004) is other and 0.0040000004 not in est._gains  # rounded to 1e-9 s
    assert est.gains(0.5).lowpass == pytest.approx(1.0 - np.exp(-2.0 * np.pi * 50.0 * 0.5))
    # A and B on joint j's (q, dq) = entries j, n + j, and the extra channel
    a, b = other.A, other.B
    a2 = (np.eye(2) - other.kalman) @ np.array([[1.0, 0.004], [0.0, 1.0]])
    assert a[0, 0] == a2[0, 0] and a[0, 2] == a2[0, 1] and a[3, 3] == a2[1, 1] and a[0, 1] == 0.0
    assert a[3, 1] == a2[1, 0]
    assert b[1, 3] == other.kalman[0, 1] and b[4, 4] == other.extra and a[4, 4] == 1.0 - other.extra
    for bad in (0.0, -0.001):
        with pytest.raises(ValueError, match=rf"^dt must be > 0 s, got {bad!r}$"):
            est.gains(bad)


def test_at_most_64_intervals_are_kept():
    est = StateEstimator(EstimatorConfig(kind="lowpass"), 1, 2, DT)
    for k in range(70):
        est.gains(0.003 + k * 1e-4)
    # the period's and the first 63 others
    assert len(est._gains) == 64 and est._gains[round(0.003 + 62 * 1e-4, 9)] is not None
    assert round(0.003 + 63 * 1e-4, 9) not in est._gains


@pytest.mark.parametrize("kind", ["lowpass", "none"])
def test_lowpass_and_none_kinds_as_matrices(kind):
    config = EstimatorConfig(kind=kind, extra_cutoff_hz=None if kind == "none" else 10.0)
    est = StateEstimator(config, 2, 5, DT)
    gains = est.gains(None)
    beta = est.lowpass_gain
    expected_a = (1.0 - beta) * np.eye(4) if kind == "lowpass" else np.zeros((4, 4))
    np.testing.assert_array_equal(gains.A[:4, :4], expected_a)
    np.testing.assert_array_equal(gains.B[:4, :4], beta * np.eye(4) if kind == "lowpass" else np.eye(4))
    assert gains.kalman is None and est.gain is None
    assert est.passthrough == (kind == "none")


def test_disturbance_observer_holds_its_gain_and_bound():
    config = EstimatorConfig(disturbance_cutoff_hz=2.0)
    observer = DisturbanceObserver(config, [100, 200], DT)
    assert observer.config is config and observer.dt == DT
    assert observer.limit.tolist() == [20.0, 40.0] and observer.limit.flags.c_contiguous
    assert observer.gain == 1.0 - np.exp(-2.0 * np.pi * 2.0 * DT)
    with pytest.raises(ValueError, match=r"^DisturbanceObserver needs EstimatorConfig\.disturbance_cutoff_hz$"):
        DisturbanceObserver(EstimatorConfig(), [1.0, 1.0], DT)
def _push(start, end, size):
    return lambda t: (start <= t < end) * np.asarray(size, dtype=float)


def test_the_jump_detector_takes_a_push_up_and_drops_it_at_its_end():
    """A 0.3 s step of 15 N·m on joint 0 (a push on the arm) over a slow 0.48 Hz disturbance
    and velocity noise: the plain 2 Hz observer is still 6 N·m (40 %) off 50 ms after each edge
    and winds up for 0.2 s after the push; with the jump detector (15 Hz for 0.1 s after each
    edge) d̂ is within 1.6 N·m after 50 ms of either edge."""
    slow = lambda t: np.array([3.0, 1.0]) * np.sin(3.0 * t)  # noqa: E731
    push = _push(2.0, 2.3, [15.0, 0.0])
    total = lambda t: slow(t) + push(t)  # noqa: E731
    steps = int(3.0 / DT)
    t = np.arange(1, steps + 1) * DT
    truth = np.array([total(x - DT) for x in t])  # the residual over [t − DT, t)
    jump = dict(disturbance_jump_gate=0.05)  # bound 20 N·m on the 100 N·m joint: gate 1 N·m
    _, plain = _observe(2.0, total, steps, noise_std=2e-4)
    observer, fast = _observe(2.0, total, steps, noise_std=2e-4, **jump)
    for edge in (2.0, 2.3):
        k = int(round((edge + 0.05) / DT)) - 1
        assert abs(fast[k, 0] - truth[k, 0]) < 1.6, (edge, fast[k, 0], truth[k, 0])
        assert abs(plain[k, 0] - truth[k, 0]) > 6.0
    after = (t >= 2.35) & (t < 2.5)
    assert np.max(np.abs(fast[after, 0] - truth[after, 0])) < 1.6
    assert np.max(np.abs(plain[after, 0] - truth[after, 0])) > 4.0
    # the slow disturbance alone does not trip it: the observer is the plain one
    _, quiet = _observe(2.0, slow, steps, noise_std=2e-4, **jump)
    _, reference = _observe(2.0, slow, steps, noise_std=2e-4)
    np.testing.assert_array_equal(quiet, reference)


def test_a_jump_hold_is_not_extended_and_a_freeze_holds_d():
    # a band that stays above the gate (a 4 Hz square wave of 10 N·m) trips the detector once:
    # after the first hold the detector waits for the band to fall under the gate
    square = lambda t: np.array([10.0 * (np.sin(2 * np.pi * 4.0 * t) > 0), 0.0])  # noqa: E731
    observer = DisturbanceObserver(EstimatorConfig(disturbance_cutoff_hz=2.0,
                                                   disturbance_jump_gate=0.01),
                                   np.array([100.0, 100.0]), DT)
    assert observer.state_size == 3 * 2 + 3
    state = np.zeros(observer.state_size)
    holds = set()
    for k in range(500):
        t = (k + 1) * DT
        r = square(k * DT)
        state = update_disturbance(observer, lambda *args: r, state, np.zeros(4), np.zeros(2),
                                   0.0, np.zeros(2), DT, t)
        holds.add(round(state[3 * 2], 6))  # (d̂, LP fast, LP slow, until, started, armed)
    assert len(holds) <= 1 + 8  # at most one hold per half period, none extended
    # the freeze: no jump cutoff, d̂ held through the hold
    frozen = DisturbanceObserver(EstimatorConfig(disturbance_cutoff_hz=2.0,
                                                 disturbance_jump_gate=0.05,
                                                 disturbance_jump_cutoff_hz=None),
                                 np.array([100.0, 100.0]), DT)
    assert frozen.jump_gain == 0.0
    state = np.zeros(frozen.state_size)
    state[0] = 1.0
    state[3 * 2 + 1] = state[3 * 2 + 2] = 1.0  # started and armed
    state = update_disturbance(frozen, lambda *args: np.array([50.0, 0.0]), state, np.zeros(4),
                               np.zeros(2), 0.0, np.zeros(2), DT, 1.0)
    assert state[0] == 1.0 and state[3 * 2] == pytest.approx(1.0 + frozen.jump_hold)


def test_the_jump_settings_are_checked():
    with pytest.raises(ValueError, match="disturbance_jump_gate"):
        EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_gate=-0.1)
    with pytest.raises(ValueError, match="disturbance_jump_band_hz"):
        EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_gate=0.1,
                        disturbance_jump_band_hz=(50.0, 5.0))
    with pytest.raises(ValueError, match="disturbance_jump_hold_s"):
        EstimatorConfig(disturbance_jump_hold_s=-1.0)


def test_the_jump_settings_are_refused_by_name_with_their_range():
    band_message = (r"^disturbance_jump_band_hz must be \(f_low, f_high\) Hz with 0 < f_low < f_high, "
                    r"got {}$")
    for band in [(-1.0, 5.0), (0.0, 5.0), (5.0, 5.0), (50.0, 5.0), (5.0, math.inf), (5.0,),
                 [5.0, 50.0], (True, 5.0), (1.0, "a")]:
        with pytest.raises(ValueError, match=band_message.format(re.escape(repr(band)))):
            EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_band_hz=band)
    EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_band_hz=(0.5, 5.0))
    for bad in (0.0, -0.1, math.inf, True, "0.1"):
        with pytest.raises(ValueError, match=rf"^disturbance_jump_gate must be None or finite and > 0, got {re.escape(repr(bad))}$"):
            EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_gate=bad)
    with pytest.raises(ValueError, match=r"^disturbance_jump_cutoff_hz must be None or finite and > 0 Hz, got 0.0$"):
        EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_cutoff_hz=0.0)


def test_the_observer_state_is_d_alone_without_the_jump_detector():
    plain = DisturbanceObserver(EstimatorConfig(disturbance_cutoff_hz=2.0), [100.0, 200.0], DT)
    assert not plain.jump_on and plain.state_size == 2
    jump = DisturbanceObserver(EstimatorConfig(disturbance_cutoff_hz=2.0, disturbance_jump_gate=0.1,
                                               disturbance_jump_band_hz=(4.0, 40.0)),
                               [100.0, 200.0], DT)
    assert jump.jump_on and jump.state_size == 3 * 2 + 3 and jump.jump_gate == 0.1
    assert jump.jump_slow_gain == 1.0 - np.exp(-2.0 * np.pi * 4.0 * DT)
    assert jump.jump_fast_gain == 1.0 - np.exp(-2.0 * np.pi * 40.0 * DT)
    assert jump.jump_gain == 1.0 - np.exp(-2.0 * np.pi * 15.0 * DT) and jump.jump_hold == 0.1
