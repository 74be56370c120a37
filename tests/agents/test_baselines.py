"""The Cartesian impedance baseline: configuration errors, the agents' API, and closed-loop
contact through the circle phase."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401
from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains
from fbmpc_gym.envs.polishing_env import CONTACT_THRESHOLD_N
from fbmpc_gym.evaluation import run_episode

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(ImpedanceGains)])
def test_gains_reject_negative_values(field):
    with pytest.raises(ValueError, match=field):
        ImpedanceGains(**{field: -1.0})


def test_gains_reject_non_numbers():
    with pytest.raises(TypeError, match="stiffness_xy"):
        ImpedanceGains(stiffness_xy="1000")


def test_controller_needs_env_or_robot_and_task():
    with pytest.raises(ValueError, match="robot and task"):
        ImpedanceController()


def test_controller_on_a_non_polishing_env_is_a_type_error():
    with pytest.raises(TypeError, match=r"^env must be a polishing env .* got CartPoleEnv without a 'robot'"):
        ImpedanceController(gym.make("CartPole-v1"))


def test_agent_on_a_vector_env_checks_batch_size_episode_start_and_state():
    """Built on two envs: a batch of 1 or 3, or one unbatched observation, is another env's
    observation; episode_start must be booleans and state None (SB3's contract)."""
    vector = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", state_variant="classical")
    agent = ImpedanceController(vector)
    assert agent.n_envs == 2
    obs, _ = vector.reset(seed=0)
    actions, state = agent.predict(obs, episode_start=np.array([True, False]))
    assert actions.shape == (2, agent.nq) and state is None
    for rows in (1, 3):
        batch = {k: np.repeat(v[:1], rows, axis=0) for k, v in obs.items()}
        with pytest.raises(ValueError, match=rf"^observation must be a batch of the 2 envs .* got a batch of {rows}$"):
            agent.predict(batch)
    with pytest.raises(ValueError, match="got one unbatched observation$"):
        agent.predict({k: v[0] for k, v in obs.items()})
    with pytest.raises(TypeError, match="^episode_start must be booleans, one per env"):
        agent.predict(obs, episode_start="yes")
    with pytest.raises(TypeError, match="^state must be None: ImpedanceController keeps its memory"):
        agent.predict(obs, state="junk")
    vector.close()


def test_predict_single_and_batched_and_offsets():
    env = gym.make(ENV_ID, state_variant="classical")
    agent = ImpedanceController(env)
    obs, _ = env.reset(seed=0)
    single, state = agent.predict(obs)
    assert single.shape == (agent.nq,) and state is None
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    batched, _ = agent.predict(batch, episode_start=np.array([True, False]))
    assert batched.shape == (2, agent.nq)
    np.testing.assert_allclose(batched[0], single)
    assert np.all(np.abs(single) <= env.unwrapped.torque_limits + 1e-9)
    # Offsets change the command only where they act: Δλ only from the contact phase on.
    q, dq = obs["q"], obs["dq"]
    np.testing.assert_allclose(agent.torque(q, dq, 0.2, force_offset=10.0), agent.torque(q, dq, 0.2))
    assert not np.allclose(agent.torque(q, dq, 1.5, force_offset=10.0), agent.torque(q, dq, 1.5))
    assert not np.allclose(agent.torque(q, dq, 0.2, position_offset=[0.01, 0, 0]), agent.torque(q, dq, 0.2))
    with pytest.raises(ValueError, match="Dict observation"):
        agent.predict(np.zeros(20))


@pytest.mark.parametrize("seed", [0, 1])
def test_keeps_contact_through_the_circle_on_the_untilted_table(seed):
    """Default env (paper preset: 5 ms OCP delay), PID on, θ = 0: no contact break after
    t = 3 s. Measured with the default gains (seeds 0-5): E_P 4.4-4.6 mm, E_λ 3.1-3.4 N,
    λ_max 61-63 N, smallest normal force 32-37 N."""
    env = gym.make(ENV_ID, state_variant="force", torque_pid=True)
    result = run_episode(env, ImpedanceController(env), seed=seed, options={"tilt_deg": 0.0})
    assert result.ok, result.reason
    series, m = result.series, result.metrics
    circle = series.time >= 3.0
    assert series.time[-1] == pytest.approx(10.0)
    assert np.min(series.force_normal[circle]) > CONTACT_THRESHOLD_N
    assert np.min(series.force_normal[circle]) > 20.0
    assert m.break_pct == 0.0
    assert m.force_mae_n < 4.5
    assert m.position_mae_mm < 5.5
    assert m.force_max_n < 75.0
