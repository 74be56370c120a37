"""A numpy oracle of the MPC agents' pre-solve stage (``fbmpc_gym/agents/_presolve.c``).

It is the stage as the agents computed it in Python before it moved to C: the estimator's two
matrix-vector products through numpy (its BLAS), the observer's low-pass in numpy, the delay
predictor's walk over the commands in flight. The compiled models (the observer's residual and
the predictor's sub-steps) are called through their :class:`~fbmpc_gym.agents.codegen.BoundFunction`,
the same machine code the C stage calls. The tests compare the C stage with it bit for bit.

:func:`update_estimate` and :func:`update_disturbance` are one update of the
:class:`~fbmpc_gym.agents.estimation.StateEstimator` and of the
:class:`~fbmpc_gym.agents.estimation.DisturbanceObserver` alone, with their branches: the tests
of the filters' behaviour run them on known signals.
"""

from __future__ import annotations

import functools
import math

import numpy as np


def estimate(gain_a: np.ndarray, gain_b: np.ndarray, previous: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """A·previous + B·measured, as numpy computes it."""
    out = gain_a.dot(previous)
    out += gain_b.dot(measured)
    return out


def observe(gain: float, limit: np.ndarray, disturbance: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """The observer's clipped low-pass; d unchanged for a residual whose square is not finite."""
    if not math.isfinite(residual.dot(residual)):
        return disturbance.copy()
    out = disturbance + gain * (residual - disturbance)
    np.minimum(out, limit, out=out)
    return np.maximum(out, -limit, out=out)


def update_estimate(estimator, previous: np.ndarray | None, measured: np.ndarray,
                    dt: float | None = None) -> np.ndarray:
    """The estimate after one more measurement (a new array): the measurement itself at an
    episode start (``previous`` None) or for a pass-through estimator, else
    A·previous + B·measured with the gains of the interval ``dt`` (s; None is the estimator's
    own period)."""
    measured = np.asarray(measured, dtype=float)
    if previous is None or estimator.passthrough:
        return measured.copy()
    gains = estimator.gains(dt)
    return estimate(gains.A, gains.B, previous, measured)


def jump_gain(observer, t: float, r: np.ndarray, state: np.ndarray) -> float:
    """The observer's gain at ``t`` (s) after the jump detector's update with the residual
    ``r`` (N·m); ``state`` = (LP_fast (nq), LP_slow (nq), until s, started, armed), updated in
    place."""
    n = r.size
    fast, slow = state[:n], state[n : 2 * n]
    if state[2 * n + 1] == 0.0:
        fast[:] = r
        slow[:] = r
    else:
        fast[:] = fast + observer.jump_fast_gain * (r - fast)
        slow[:] = slow + observer.jump_slow_gain * (r - slow)
    if state[2 * n + 1] == 0.0:
        state[2 * n + 2] = 1.0
    state[2 * n + 1] = 1.0
    jump = bool(np.any(np.abs(fast - slow) > observer.jump_gate * observer.limit))
    if not t < state[2 * n]:
        if jump and state[2 * n + 2] != 0.0:
            state[2 * n] = t + observer.jump_hold
            state[2 * n + 2] = 0.0
        elif not jump:
            state[2 * n + 2] = 1.0
    return observer.jump_gain if t < state[2 * n] else observer.gain


def update_disturbance(observer, residual, disturbance: np.ndarray, x_previous: np.ndarray,
                       torque: np.ndarray, contact: float, dq: np.ndarray, dt: float,
                       t: float = 0.0) -> np.ndarray:
    """The observer's state (d̂ first) after an interval of ``dt`` s ending at ``t`` (a new
    array), with ``residual(x_previous, torque, contact, dq, d_previous) -> r`` (N·m) the
    model's velocity mismatch (``d_previous``: d̂ before the update); unchanged over an
    interval other than the observer's period."""
    if not -1e-9 <= dt - observer.dt <= 1e-9:
        return disturbance.copy()
    n = observer.limit.size
    r = residual(x_previous, torque, contact, dq, disturbance[:n])
    out = disturbance.copy()
    gain = observer.gain
    if observer.jump_on and math.isfinite(r.dot(r)):
        gain = jump_gain(observer, t, r, out[n:])
    out[:n] = observe(gain, observer.limit, disturbance[:n], r)
    return out


def _call(bound, *inputs) -> np.ndarray:
    for buffer, value in zip(bound.inputs, inputs):
        buffer[...] = np.reshape(value, buffer.shape)
    return bound().copy()


def presolve(agent, t: float, measured: np.ndarray, previous, dt, disturbance, sent,
             contact_previous=None, contact_now=None):
    """(estimate, d̂ or None, plan state) of ``agent`` at time ``t`` (s) from the measurement,
    the previous estimate and d̂ (None at an episode start), the interval ``dt`` (s) and the
    (time, command) pairs ``sent``, oldest first, with the models' contact over [t − dt, t)
    and at t (None: the task's contact phase); None when the measurement is not finite."""
    if contact_previous is None and previous is not None:
        contact_previous = agent.task.in_contact_phase(t - dt)
    if contact_now is None:
        contact_now = agent.task.in_contact_phase(t)
    if not np.all(np.isfinite(measured)):
        return None
    n = agent.nq
    x = update_estimate(agent.estimator, previous, measured, dt)
    sent = list(sent or ())
    d = None
    observer = agent.disturbance_observer
    if observer is not None:
        if disturbance is None or previous is None:
            d = np.zeros(observer.state_size)
        else:
            acting_time = t - 0.5 * dt - agent.delay_compensation + 1e-9
            acting = None
            for sent_time, command in sent:
                if sent_time > acting_time:
                    break
                acting = command
            if acting is None:
                d = disturbance.copy()
            else:
                torque = previous[2 * n : 3 * n] if agent.torque_in_state else acting
                contact = 1.0 if contact_previous else 0.0
                residual = functools.partial(_call, agent._presolve.residual_model)
                d = update_disturbance(observer, residual, disturbance, previous, torque, contact,
                                       x[n : 2 * n], dt, t)
    plan = x.copy()
    # the d̂ of the plan: with the jump detector the previous step's
    d_plan = d
    if d is not None and observer.jump_on and disturbance is not None and previous is not None:
        d_plan = disturbance
    if d is not None and agent.torque_in_state:
        plan[2 * n : 3 * n] += d_plan[:n]
    predictor = agent._predictor
    if predictor is not None:
        torques = np.zeros((predictor.substeps, n))
        pending = iter(sent)
        entry = next(pending, None)
        active = None
        for j, offset in enumerate(predictor.offsets):
            t_j = t + offset
            while entry is not None and entry[0] <= t_j:
                active = entry[1]
                entry = next(pending, None)
            if active is None:
                active = agent.gravity_compensation(plan[:n])
            torques[j] = active
        if d is not None:
            torques += d_plan[:n]
        contact = 1.0 if contact_now else 0.0
        out = _call(predictor.bound, plan, torques, contact)
        if np.all(np.isfinite(out)):
            plan[: 2 * n] = out[: 2 * n]
    return x, d, plan
