"""The MPC agents' pre-solve stage (C) against its numpy oracle, bit for bit."""

import ctypes
import functools
import pickle

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym._extensions import load_extension
from fbmpc_gym.agents import presolve
from fbmpc_gym.agents.estimation import EstimatorConfig, StateEstimator
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.agents.presolve import SentCommands

import presolve_oracle

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


@functools.lru_cache(maxsize=None)
def _library() -> ctypes.CDLL:
    """The stage's C library with its two single updates, fbmpc_estimate and fbmpc_observe,
    bound (the agents call them only inside the whole stage)."""
    _, lib = load_extension(presolve.EXTENSION, presolve.EXTENSION_MISSING)
    pointer, integer = ctypes.c_void_p, ctypes.c_int64
    lib.fbmpc_estimate.argtypes, lib.fbmpc_estimate.restype = [integer] + [pointer] * 5, None
    lib.fbmpc_observe.argtypes = [integer, ctypes.c_double] + [pointer] * 4
    lib.fbmpc_observe.restype = integer
    return lib


def _c_estimate(gain_a, gain_b, previous, measured) -> np.ndarray:
    """A·previous + B·measured by the C stage's fbmpc_estimate."""
    previous, measured = (np.ascontiguousarray(v, dtype=np.float64) for v in (previous, measured))
    out = np.empty(gain_a.shape[0])
    _library().fbmpc_estimate(len(out), gain_a.ctypes.data, gain_b.ctypes.data,
                              previous.ctypes.data, measured.ctypes.data, out.ctypes.data)
    return out


def _c_observe(gain, limit, disturbance, residual) -> np.ndarray:
    """The observer's clipped low-pass by the C stage's fbmpc_observe."""
    disturbance, residual = (np.ascontiguousarray(v, dtype=np.float64) for v in (disturbance, residual))
    out = np.empty(limit.shape[0])
    _library().fbmpc_observe(len(out), float(gain), limit.ctypes.data, disturbance.ctypes.data,
                             residual.ctypes.data, out.ctypes.data)
    return out


@pytest.mark.parametrize("kind,nq,extra", [("kalman", 7, 0), ("kalman", 6, 6), ("lowpass", 6, 1),
                                           ("none", 7, 7), ("kalman", 6, 1)])
def test_the_estimate_equals_numpys_products(kind, nq, extra):
    config = EstimatorConfig(kind=kind, extra_cutoff_hz=None if extra == 0 else 30.0)
    estimator = StateEstimator(config, nq, 2 * nq + extra, 0.002)
    rng = np.random.default_rng(1)
    for dt in (0.002, 0.004, 0.0031):
        gains = estimator.gains(dt)
        for _ in range(2000):
            scale = 10.0 ** rng.integers(-4, 4, size=(2, estimator.nx))
            previous, measured = rng.normal(size=(2, estimator.nx)) * scale
            np.testing.assert_array_equal(
                _c_estimate(gains.A, gains.B, previous, measured),
                presolve_oracle.estimate(gains.A, gains.B, previous, measured))


def test_the_observer_update_equals_numpys_and_ignores_a_residual_too_large_to_square():
    rng = np.random.default_rng(2)
    limit = np.array([32.0, 32.0, 17.6, 17.6, 6.0, 4.0])
    for _ in range(5000):
        d = rng.normal(size=6) * 10.0
        r = rng.normal(size=6) * 10.0 ** rng.integers(-2, 3)
        np.testing.assert_array_equal(_c_observe(0.0251, limit, d, r),
                                      presolve_oracle.observe(0.0251, limit, d, r))
    d = np.ones(6)
    for bad in (np.inf, np.nan, 1e200):
        r = np.zeros(6)
        r[3] = bad
        np.testing.assert_array_equal(_c_observe(0.5, limit, d, r), d)
    # bounded by the limit on both sides
    out = _c_observe(1.0, limit, np.zeros(6), np.array([1e3, -1e3, 0, 0, 0, 0]))
    assert out[0] == limit[0] and out[1] == -limit[1]


def test_sent_commands_keep_the_newest_in_time_order_and_pickle():
    sent = SentCommands(3, 2)
    assert len(sent) == 0 and not sent
    for k in range(5):
        sent.append((0.002 * k, np.array([k, -k], dtype=float)))
    assert len(sent) == 3
    assert [t for t, _ in sent] == [0.004, 0.006, 0.008]
    assert sent[-1][1].tolist() == [4.0, -4.0] and sent[0][1].tolist() == [2.0, -2.0]
    assert sent.pop()[0] == 0.008 and len(sent) == 2
    copy = pickle.loads(pickle.dumps(sent))
    assert [t for t, _ in copy] == [0.004, 0.006]
    np.testing.assert_array_equal(copy.commands[:2], sent.commands[:2])
    with pytest.raises(IndexError):
        sent[2]


def test_sent_commands_move_their_window_back_to_the_front_and_keep_the_order():
    sent = SentCommands(3, 2, spare=4)
    for k in range(20):  # the window reaches the arrays' end every few appends
        sent.append((0.002 * k, np.array([k, 2 * k], dtype=float)))
        kept = list(range(max(0, k - 2), k + 1))
        assert [t for t, _ in sent] == [0.002 * j for j in kept]
        assert [c.tolist() for _, c in sent] == [[j, 2 * j] for j in kept]
        assert 0 <= sent.window[0] and sent.window.sum() <= len(sent.times)


def test_send_subtracts_the_disturbance_and_clips_as_numpy_and_records():
    env = gym.make(ENV_ID, state_variant="classical", tilt_deg=0.0)
    agent = ClassicalMPC(env)
    env.close()
    stage, limits = agent._presolve, agent.torque_limits
    rng = np.random.default_rng(3)
    sent = SentCommands(agent._sent_capacity, agent.nq)
    for k in range(200):
        stage.disturbance[:] = rng.normal(size=agent.nq) * 5.0
        torque = rng.normal(size=agent.nq) * limits * rng.choice([0.5, 2.0])
        subtract = bool(k % 2)
        command = stage.send(0.002 * k, torque, subtract, sent)
        expected = np.minimum(np.maximum(torque - stage.disturbance if subtract else torque,
                                         -limits), limits)
        np.testing.assert_array_equal(command, expected)
        assert sent[-1][0] == 0.002 * k and sent[-1][1].tolist() == expected.tolist()
        command[:] = 0.0  # the caller's array: the record stays
        assert sent[-1][1].tolist() == expected.tolist()
    assert len(sent) == agent._sent_capacity
    stage.send(1.0, torque, False, None)  # not recorded
    assert sent[-1][0] == 0.002 * 199


def _checked(agent, calls):
    """Wrap ``agent``'s stage so that every step is compared with the oracle; counts the
    steps that predicted and those that observed in ``calls``."""
    stage = agent._presolve
    run = stage.run

    def checked(t, measured, previous, dt, disturbance, sent, gravity, contact_previous=None,
                contact_now=None):
        measured = measured.copy()
        sent_pairs = [(s, c.copy()) for s, c in sent] if sent is not None else None
        status = run(t, measured, previous, dt, disturbance, sent, gravity, contact_previous,
                     contact_now)
        expected = presolve_oracle.presolve(agent, t, measured, previous, dt, disturbance,
                                            sent_pairs, contact_previous, contact_now)
        if expected is None:
            assert status == stage.not_finite
            return status
        assert status == 0
        x, d, plan = expected
        np.testing.assert_array_equal(stage.estimate, x)
        np.testing.assert_array_equal(stage.plan_state, plan)
        if d is not None:
            np.testing.assert_array_equal(stage.observer_state, d)
            calls["observed"] += bool(np.any(d[: agent.nq] != 0.0))
            if d.size > agent.nq:  # the jump detector's hold has started
                calls["jumps"] += bool(d[3 * agent.nq] > 0.0)
        calls["steps"] += 1
        return status

    stage.run = checked


@pytest.mark.parametrize("cls,agent_kwargs,every", [
    (ClassicalMPC, {}, 1),
    (TorqueFeedbackMPC, {}, 1),
    (ForceFeedbackMPC, {}, 1),
    (ForceFeedbackMPC, {}, 2),  # queried every other step: other gains, d̂ held
    (TorqueFeedbackMPC, {"estimator": EstimatorConfig(kind="lowpass", extra_cutoff_hz=40.0,
                                                      disturbance_cutoff_hz=2.0)}, 1),
    (ForceFeedbackMPC, {"estimator": EstimatorConfig(kind="none"), "delay_compensation": 0.0}, 1),
    # the observer's jump detector, tripped often by a low gate: faster, and held (a freeze)
    (ForceFeedbackMPC, {"estimator": EstimatorConfig(disturbance_cutoff_hz=2.0,
                                                     disturbance_jump_gate=0.01)}, 1),
    (ClassicalMPC, {"estimator": EstimatorConfig(disturbance_cutoff_hz=1.0, disturbance_jump_gate=0.01,
                                                 disturbance_jump_cutoff_hz=None)}, 1),
    # the stick split, which reads the previous d̂ (hold), in the contact phase; decay differs
    # only in the compiled residual, held to Pinocchio in test_observer_friction.py
    (ForceFeedbackMPC, {"estimator": EstimatorConfig(disturbance_cutoff_hz=2.0,
                                                     disturbance_stick_speed=0.01)}, 1),
])
def test_the_closed_loop_stage_equals_the_oracle_bit_for_bit(cls, agent_kwargs, every):
    env = gym.make(ENV_ID, state_variant=cls.formulation, preset="paper", tilt_deg=2.0)
    agent = cls(env, **agent_kwargs)
    calls = {"steps": 0, "observed": 0, "jumps": 0}
    _checked(agent, calls)
    obs, _ = env.reset(seed=4)
    steps = 900  # through the reach and the approach into contact (t >= 1 s)
    for k in range(steps):
        if k % every == 0:
            action, _ = agent.predict(obs)
            if k % 97 == 5:
                action, _ = agent.predict(obs)  # the same observation again: planned again
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated
    env.close()
    assert calls["steps"] >= steps // every
    if agent.disturbance_observer is not None and every == 1:
        assert calls["observed"] > steps // 2
    elif agent.disturbance_observer is not None:
        assert calls["observed"] == 0  # the observer's model is one period: other intervals hold d̂
    if agent.disturbance_observer is not None and agent.disturbance_observer.jump_gate == 0.01:
        assert calls["jumps"] > steps // 4
