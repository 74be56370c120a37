"""The Cartesian impedance baseline: configuration errors, the agents' API, its reach path, and
closed-loop contact through the circle phase."""

from __future__ import annotations

import dataclasses
import pickle

import gymnasium as gym
import numpy as np
import pinocchio as pin
import pytest

import fbmpc_gym  # noqa: F401
from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains
from fbmpc_gym.agents.costs import ROTATION_REFERENCE
from fbmpc_gym.envs.polishing_env import CONTACT_THRESHOLD_N
from fbmpc_gym.evaluation import run_episode

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
V1_ENV_ID = "fbmpc_gym/IiwaPolishing-v1"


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
    t = 3 s. Measured with the default gains, reach and touch stage (seeds 0-5): E_P 4.2-4.5 mm,
    E_λ 2.3-3.0 N, λ_max 63-65 N, smallest normal force 32-37 N."""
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


def _contact_pose(agent, q):
    """The contact frame's position (m) and rotation at joint positions ``q`` (rad)."""
    data = agent.model.createData()
    pin.framesForwardKinematics(agent.model, data, q)
    placement = data.oMf[agent.frame_id]
    return placement.translation.copy(), placement.rotation.copy()


def _at_rest(obs):
    """``obs`` with the joints at rest (dq = 0)."""
    return {**obs, "dq": np.zeros_like(obs["dq"])}


def test_reach_must_be_a_known_profile():
    env = gym.make(ENV_ID, state_variant="classical")
    with pytest.raises(ValueError, match=r"^reach must be one of \('minimum_jerk', 'step'\), "
                                         r"got 'linear'$"):
        ImpedanceController(env, reach="linear")


def test_reach_path_starts_at_the_measured_pose_and_ends_at_the_task_target():
    """At the episode's first observation the targets are the measured pose: at rest, no
    Cartesian force or moment is commanded, only gravity and the posture term. The path ends at
    the task's target and the tool pointing down at ``reach_end``; from there the command is
    the step reach's."""
    env = gym.make(ENV_ID, state_variant="classical")
    agent = ImpedanceController(env)
    assert agent.reach == "minimum_jerk"
    obs, _ = env.reset(seed=0)
    obs = _at_rest(obs)
    tau, _ = agent.predict(obs)
    q = obs["q"]
    np.testing.assert_allclose(tau, agent.gravity(q) + agent.posture_gain * (agent.q_posture - q),
                               rtol=0, atol=1e-9)
    path, task = agent.reach_path(0), agent.task
    position, rotation = _contact_pose(agent, q)
    start_position, start_rotation = path.at(0.0)
    np.testing.assert_allclose(start_position, position, atol=1e-12)
    np.testing.assert_allclose(start_rotation, rotation, atol=1e-12)
    assert path.start_time == 0.0 and path.end_time == pytest.approx(task.reach_end)
    end_position, end_rotation = path.at(task.reach_end)
    np.testing.assert_allclose(end_position, task.position_reference(task.reach_end), atol=1e-12)
    np.testing.assert_allclose(end_rotation, ROTATION_REFERENCE, atol=1e-12)
    # the step pulls hard at the same instant
    step = ImpedanceController(env, reach="step")
    assert step.reach_path(0) is None
    assert np.max(np.abs(step.predict(obs)[0] - tau)) > 1.0
    # on the path, mid-reach, the command is not the step's; after it, it is
    dq = obs["dq"]
    assert not np.allclose(agent.torque(q, dq, 0.25, reach=path), agent.torque(q, dq, 0.25))
    for t in (task.reach_end, 0.7):
        np.testing.assert_array_equal(agent.torque(q, dq, t, reach=path), agent.torque(q, dq, t))


def test_reach_path_sets_the_velocity_targets():
    """Two paths through the same pose at their middle, in opposite directions: the commands
    differ by Jᵀ (2·D·ṗ̄, 2·Dr·ω̄), the damping terms of the path's velocity (ṗ̄, ω̄)."""
    from fbmpc_gym.agents.reach import ReachReference  # noqa: PLC0415

    env = gym.make(ENV_ID, state_variant="classical")
    agent = ImpedanceController(env)
    obs, _ = env.reset(seed=0)
    q, dq = obs["q"], obs["dq"]
    position, rotation = _contact_pose(agent, q)
    target_position = position + np.array([0.05, -0.02, -0.08])
    target_rotation = rotation @ pin.exp3(np.array([0.1, 0.2, -0.1]))
    forward = ReachReference(position, rotation, target_position, target_rotation, 0.4)
    backward = ReachReference(target_position, target_rotation, position, rotation, 0.4)
    t = 0.2  # the middle: the same pose, opposite velocities
    np.testing.assert_allclose(forward.at(t)[0], backward.at(t)[0], atol=1e-12)
    np.testing.assert_allclose(forward.at(t)[1], backward.at(t)[1], atol=1e-12)
    linear, angular = forward.velocity(t)
    data = agent.model.createData()
    pin.computeJointJacobians(agent.model, data, q)
    pin.framesForwardKinematics(agent.model, data, q)
    jacobian = pin.getFrameJacobian(agent.model, data, agent.frame_id, pin.LOCAL_WORLD_ALIGNED)
    g = agent.gains
    damping = np.array([g.damping_xy, g.damping_xy, g.damping_z])
    wrench = np.concatenate((2 * damping * linear, 2 * g.rotational_damping * angular))
    difference = agent.torque(q, dq, t, reach=forward) - agent.torque(q, dq, t, reach=backward)
    assert np.linalg.norm(wrench) > 1.0
    np.testing.assert_allclose(difference, jacobian.T @ wrench, rtol=0, atol=1e-9)


def test_reach_path_memory_is_per_env_cleared_on_episode_start_and_pickled():
    env = gym.make(ENV_ID, state_variant="classical")
    agent = ImpedanceController(env)
    obs, _ = env.reset(seed=0)
    other, _ = env.reset(seed=1)
    other = {**other, "q": other["q"] + 0.05}
    batch = {k: np.stack([obs[k], other[k]]) for k in obs}
    agent.predict(batch)
    first, second = agent.reach_path(0), agent.reach_path(1)
    np.testing.assert_allclose(first.start_position, _contact_pose(agent, obs["q"])[0])
    np.testing.assert_allclose(second.start_position, _contact_pose(agent, other["q"])[0])
    later = {**batch, "time": batch["time"] + 0.1}
    agent.predict(later)
    assert agent.reach_path(0) is first  # kept through the episode
    copy = pickle.loads(pickle.dumps(agent))
    assert copy.reach == "minimum_jerk"
    np.testing.assert_array_equal(copy.reach_path(1).start_position, second.start_position)
    step = {**batch, "time": batch["time"] + 0.2}
    np.testing.assert_array_equal(copy.predict(step)[0], agent.predict(step)[0])
    # an episode start starts a new path at that observation, the time going back too
    restart = {**batch, "time": batch["time"] + 0.3}
    agent.predict(restart, episode_start=np.array([True, False]))
    assert agent.reach_path(0).start_time == pytest.approx(0.3) and agent.reach_path(1) is second
    agent.predict(batch)
    assert agent.reach_path(0).start_time == 0.0 and agent.reach_path(1) is not second
    np.testing.assert_array_equal(agent.reach_path(1).start_position, second.start_position)
    agent.reset()
    assert agent.reach_path(0) is None
    agent.predict(later)
    assert agent.reach_path(0).start_time == pytest.approx(0.1)
    # an agent whose first observation is after the reach phase has no path
    agent.reset()
    agent.predict({**batch, "time": batch["time"] + agent.task.reach_end})
    assert agent.reach_path(0) is None


def test_reach_path_on_the_schedule_restarts_when_time_goes_back():
    """With the task's schedule the controller keeps no touch memory; its reach path still
    starts at each episode's first observation."""
    from fbmpc_gym.agents.touch import TouchConfig  # noqa: PLC0415

    env = gym.make(ENV_ID, state_variant="classical")
    agent = ImpedanceController(env, touch=TouchConfig(source="schedule"))
    obs, _ = env.reset(seed=0)
    agent.predict({**obs, "time": obs["time"] + 0.3})
    late = agent.reach_path(0)
    assert late.start_time == pytest.approx(0.3)
    agent.predict(obs)
    assert agent.reach_path(0).start_time == 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_minimum_jerk_reach_keeps_the_joints_inside_their_velocity_limits_on_v1(seed):
    """v1, PID on, θ = 0, the default (minimum-jerk) reach: the peak joint speed stays under
    dq_max over the whole episode, where the step reach peaks at 7.9-9.8 × dq_max. Measured
    with the default gains and touch stage (seeds 0-3): peak dq/dq_max 0.71-0.80, E_λ 1.86-2.44 N,
    E_P 4.21-4.53 mm, λ_max 54.0-54.8 N, smallest normal force in the circle 41.7-43.8 N."""
    env = gym.make(V1_ENV_ID, state_variant="classical", torque_pid=True)
    result = run_episode(env, ImpedanceController(env), seed=seed, options={"tilt_deg": 0.0})
    env.close()
    assert result.ok, result.reason
    m = result.metrics
    assert result.series.time[-1] == pytest.approx(10.0)
    assert m.velocity_ratio_max <= 1.0
    assert m.break_pct == 0.0
    assert m.force_mae_n < 3.0
    assert m.position_mae_mm < 5.0
    assert m.force_max_n < 60.0
