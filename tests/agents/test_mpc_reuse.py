"""Agents a user reuses, copies and feeds odd input: episodes without reset(), pickling, errors."""

import copy
import pickle
import time

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.estimation import EstimatorConfig
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
STEPS = 80  # 0.16 s per episode: the reach phase, where the warm start and estimate matter


def _episode(env, agent, seed, steps=STEPS):
    """Actions and predict times of one short episode, never calling agent.reset()."""
    obs, _ = env.reset(seed=seed, options={"tilt_deg": 2.0})
    actions, times = [], []
    for _ in range(steps):
        start = time.perf_counter()
        action, _ = agent.predict(obs)
        times.append(time.perf_counter() - start)
        actions.append(action)
        obs, _, terminated, _, _ = env.step(action)
        assert not terminated
    return np.array(actions), np.median(times)


@pytest.fixture(scope="module")
def force_env():
    env = gym.make(ENV_ID, state_variant="force")
    yield env
    env.close()


def test_consecutive_episodes_without_reset_act_as_fresh_agents(force_env):
    reused = ForceFeedbackMPC(force_env)
    runs = [_episode(force_env, reused, seed) for seed in range(5)]
    for seed in (0, 4):
        fresh = ForceFeedbackMPC(force_env)
        actions, _ = _episode(force_env, fresh, seed)
        np.testing.assert_array_equal(runs[seed][0], actions)
    # the memory is bounded: commands in flight cover the 5 ms delay and no more
    assert max(len(sent) for sent in reused._sent.values()) <= 5
    medians = [m for _, m in runs]
    assert max(medians) < 3.0 * min(medians)  # no per-episode growth (it grew 25x before)


def test_episode_start_and_reset_forget_everything(force_env):
    agent = ForceFeedbackMPC(force_env)
    _episode(force_env, agent, 0, steps=10)
    assert agent._estimates and agent._warm and agent._reach_paths
    agent.reset()
    assert not (agent._estimates or agent._warm or agent._reach_paths or agent._sent)


@pytest.mark.parametrize("copier", [lambda a: pickle.loads(pickle.dumps(a)), copy.deepcopy],
                         ids=["pickle", "deepcopy"])
def test_copies_mid_episode_continue_with_identical_actions(force_env, copier):
    agent = ForceFeedbackMPC(force_env, estimator=EstimatorConfig(extra_cutoff_hz=80.0))
    obs, _ = force_env.reset(seed=3)
    for _ in range(40):
        action, _ = agent.predict(obs)
        obs, *_ = force_env.step(action)
    clone = copier(agent)
    assert clone is not agent and clone.solver is not agent.solver
    assert clone.estimator.config == agent.estimator.config
    assert clone.contact_stiffness == agent.contact_stiffness
    for _ in range(20):
        a, _ = agent.predict(obs)
        b, _ = clone.predict(obs)
        np.testing.assert_array_equal(a, b)
        obs, *_ = force_env.step(a)


def test_agent_accepts_vector_envs():
    vector = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", state_variant="classical")
    agent = ClassicalMPC(vector)
    assert agent.nq == 6 and agent.delay_compensation == pytest.approx(0.005)
    obs, _ = vector.reset(seed=0)
    actions, _ = agent.predict(obs, episode_start=np.array([True, True]))
    assert actions.shape == (2, 6) and np.all(np.isfinite(actions))
    # built on two envs: other batch sizes, an unbatched observation, a non-boolean
    # episode_start and a state are refused by name
    assert agent.n_envs == 2
    with pytest.raises(ValueError, match="^observation must be a batch of the 2 envs .* got a batch of 3$"):
        agent.predict({k: np.concatenate([v, v[:1]]) for k, v in obs.items()})
    with pytest.raises(ValueError, match="got one unbatched observation$"):
        agent.predict({k: v[0] for k, v in obs.items()})
    with pytest.raises(TypeError, match="^episode_start must be booleans"):
        agent.predict(obs, episode_start="yes")
    with pytest.raises(TypeError, match="^state must be None"):
        agent.predict(obs, state="junk")
    assert pickle.loads(pickle.dumps(agent)).n_envs == 2
    vector.close()


def test_predict_errors_name_what_is_wrong(force_env):
    agent = ForceFeedbackMPC(force_env)
    obs, _ = force_env.reset(seed=0)
    without_force = {k: v for k, v in obs.items() if k != "force"}
    with pytest.raises(ValueError, match=r"lacks the keys \['force'\]"):
        agent.predict(without_force)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    batch["dq"] = batch["dq"][:1]
    with pytest.raises(ValueError, match="batch size"):
        agent.predict(batch)
    with pytest.raises(ValueError, match="episode_start"):
        agent.predict({k: np.stack([v, v]) for k, v in obs.items()},
                      episode_start=np.array([True, False, True]))
    with pytest.raises(ValueError, match="reach"):
        ForceFeedbackMPC(force_env, reach="linear")


@pytest.mark.parametrize("cls", [ClassicalMPC, TorqueFeedbackMPC, ForceFeedbackMPC],
                         ids=["classical", "torque", "force"])
def test_reach_keeps_velocity_limits_and_torque_unsaturated(cls):
    """The first 0.6 s (reach and start of the approach) at +6°, the largest tilt."""
    env = gym.make(ENV_ID, state_variant=cls.formulation)
    agent = cls(env)
    obs, info = env.reset(seed=0, options={"tilt_deg": 6.0})
    limits = env.unwrapped.torque_limits
    peak = 0.0
    for k in range(300):
        action, _ = agent.predict(obs)
        if k < 25:  # the first 50 ms
            assert np.all(np.abs(action) < 0.95 * limits), (k, action)
        obs, _, terminated, _, info = env.step(action)
        assert not terminated
        peak = max(peak, info["joint_velocity_ratio"].max())
    assert peak <= 1.0
    env.close()


def test_repeated_calls_and_skipped_steps_keep_the_estimate_right(force_env):
    """Asking twice at the same time re-plans without advancing; every other step is fine."""
    agent = ForceFeedbackMPC(force_env)
    obs, _ = force_env.reset(seed=1)
    for _ in range(30):
        action, _ = agent.predict(obs)
        obs, *_ = force_env.step(action)
    first, _ = agent.predict(obs)
    estimate = agent._estimates[0].estimate.copy()
    sent = len(agent._sent[0])
    again, _ = agent.predict(obs)
    # the same problem, warm-started from the first answer: the same optimum to the tolerance
    np.testing.assert_allclose(again, first, rtol=1e-3, atol=0.05)
    np.testing.assert_array_equal(agent._estimates[0].estimate, estimate)
    assert len(agent._sent[0]) == sent  # replaced, not sent twice
    # the estimator's interval follows the observed time: a 4 ms update uses 4 ms gains
    obs, *_ = force_env.step(again)
    obs, *_ = force_env.step(again)
    agent.predict(obs)
    memory = agent._estimates[0]
    assert memory.dt == pytest.approx(0.004)
    q_true = force_env.unwrapped.data.qpos[:6]
    assert np.max(np.abs(memory.estimate[:6] - q_true)) < 5e-3


def test_a_new_episode_at_the_same_time_is_detected(force_env):
    agent = ForceFeedbackMPC(force_env)
    obs, _ = force_env.reset(seed=0)
    agent.predict(obs)
    path = agent._reach_paths[0]
    obs2, _ = force_env.reset(seed=0, options={"tilt_deg": 4.0})
    obs2 = dict(obs2, q=obs2["q"] + 0.05)  # another start pose, also at t = 0
    agent.predict(obs2)
    assert agent._reach_paths[0] is not path
    np.testing.assert_allclose(agent._estimates[0].estimate[:6], obs2["q"])


def test_memory_started_mid_reach_plans_a_path_to_the_end_of_the_reach(force_env):
    agent = ForceFeedbackMPC(force_env)
    obs, _ = force_env.reset(seed=0)
    for _ in range(125):  # 0.25 s: half the reach phase
        action, _ = agent.predict(obs)
        obs, *_ = force_env.step(action)
    agent.reset()
    agent.predict(obs)
    path = agent._reach_paths[0]
    assert path.start_time == pytest.approx(0.25) and path.end_time == pytest.approx(0.5)
    start, _ = path.at(path.start_time)
    np.testing.assert_allclose(start, path.start_position)  # no jump at the restart
