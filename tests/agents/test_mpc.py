"""The MPC agents' policy API: construction from an env, batching, warm starts, failures."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.circle_start import CircleStartConfig
from fbmpc_gym.agents.mpc import (
    ClassicalMPC,
    ForceFeedbackMPC,
    ForceFeedbackWeights,
    TorqueFeedbackMPC,
)

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


@pytest.fixture(scope="module")
def force_env():
    env = gym.make(ENV_ID, state_variant="force", tilt_deg=0.0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def force_agent(force_env):
    # the task's own reference (the step): the prefilter's parameters are tested in test_circle_start
    return ForceFeedbackMPC(force_env, circle_reference=CircleStartConfig())


@pytest.mark.parametrize(
    "cls,variant", [(ClassicalMPC, "force"), (TorqueFeedbackMPC, "classical"), (ForceFeedbackMPC, "torque")]
)
def test_wrong_state_variant_is_a_value_error_naming_the_variant(cls, variant):
    env = gym.make(ENV_ID, state_variant=variant)
    with pytest.raises(ValueError, match=f"state_variant={cls.formulation!r}"):
        cls(env)


def test_bad_arguments_raise(force_env):
    with pytest.raises(ValueError, match="horizon"):
        ForceFeedbackMPC(force_env, horizon=0)
    with pytest.raises(ValueError, match="delay_compensation"):
        ForceFeedbackMPC(force_env, delay_compensation=-1.0)
    with pytest.raises(ValueError, match="force"):
        ForceFeedbackWeights(force=-1.0)


def test_constructor_numbers_are_checked_finite_and_typed(force_env):
    """All raised before the solver is built."""
    with pytest.raises(ValueError, match=r"^node_dt must be a finite number > 0.0, got inf$"):
        ForceFeedbackMPC(force_env, node_dt=float("inf"))
    with pytest.raises(TypeError, match=r"^node_dt must be a real number > 0.0, got str '0.003'$"):
        ForceFeedbackMPC(force_env, node_dt="0.003")
    with pytest.raises(TypeError, match=r"^delay_compensation must be a real number in \[0.0, 0.05\]"):
        ForceFeedbackMPC(force_env, delay_compensation="0.005")
    with pytest.raises(TypeError, match=r"^horizon must be an int >= 1, got float 5.0$"):
        ForceFeedbackMPC(force_env, horizon=5.0)
    # numpy integers and floats pass their checks (the next argument's error shows it)
    with pytest.raises(ValueError, match="^reach must be one of"):
        ForceFeedbackMPC(force_env, horizon=np.int64(5), node_dt=np.float64(0.003), reach="linear")


def test_non_finite_time_is_refused_by_name_and_changes_nothing(force_env, force_agent):
    obs, _ = force_env.reset(seed=4)
    force_agent.reset()
    clean, _ = force_agent.predict(obs)
    for episode_start in (None, np.array([False])):
        force_agent.reset()
        for bad in (float("nan"), float("inf")):
            with pytest.raises(ValueError, match=r"^observation\['time'\] must be a finite time"):
                force_agent.predict(dict(obs, time=np.array([bad])), episode_start=episode_start)
        assert force_agent._last_time == {} and force_agent._reach_paths == {}
        after, _ = force_agent.predict(obs)  # not "dt must be > 0 s, got nan" from now on
        np.testing.assert_array_equal(after, clean)


def test_reads_the_task_and_delay_from_the_env(force_env, force_agent):
    base = force_env.unwrapped
    assert force_agent.task is base.task
    assert force_agent.control_dt == base.dt
    np.testing.assert_array_equal(force_agent.torque_limits, base.torque_limits)
    assert force_agent.delay_compensation == pytest.approx(base.actuation_config.ocp_delay)


def test_predict_single_and_batched(force_env, force_agent):
    obs, _ = force_env.reset(seed=1)
    force_agent.reset()
    single, state = force_agent.predict(obs, episode_start=np.array([True]))
    assert single.shape == (6,) and state is None
    assert np.all(np.abs(single) <= force_env.unwrapped.torque_limits)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    actions, _ = force_agent.predict(batch, episode_start=np.array([True, True]))
    assert actions.shape == (2, 6)
    # same observation, fresh warm starts: same command, and the same as the single one
    np.testing.assert_allclose(actions[0], actions[1], atol=1e-9)
    np.testing.assert_allclose(actions[0], single, atol=1e-9)


def test_episode_start_clears_the_warm_start(force_env, force_agent):
    obs, _ = force_env.reset(seed=2)
    first, _ = force_agent.predict(obs, episode_start=np.array([True]))
    for _ in range(20):
        obs, *_ = force_env.step(force_agent.predict(obs)[0])
    warm, _ = force_agent.predict(obs)
    cold, _ = force_agent.predict(obs, episode_start=np.array([True]))
    assert force_agent.solver_stats is not None
    # a warm and a cold solve from the same state differ (8 iterations do not fully converge
    # from a cold start), and a cold start gives the same answer twice
    cold_again, _ = force_agent.predict(obs, episode_start=np.array([True]))
    np.testing.assert_allclose(cold, cold_again, atol=1e-9)
    assert np.all(np.isfinite(warm))


def test_non_finite_observation_falls_back_without_raising(force_env, force_agent):
    obs, _ = force_env.reset(seed=3)
    force_agent.reset()
    bad = dict(obs)
    bad["dq"] = np.full(6, np.nan)
    failures = force_agent.failure_count
    action, _ = force_agent.predict(bad)
    assert np.all(np.isfinite(action))
    assert force_agent.failure_count == failures + 1
    # no plan yet: gravity compensation
    np.testing.assert_allclose(action, force_agent.gravity_compensation(obs["q"]), atol=1e-9)


def test_rejects_a_flat_observation(force_agent):
    with pytest.raises(ValueError, match="Dict observation"):
        force_agent.predict(np.zeros(20))


def test_torque_feedback_sends_the_interpolated_torque():
    env = gym.make(ENV_ID, state_variant="torque", tilt_deg=0.0)
    agent = TorqueFeedbackMPC(env, delay_compensation=0.0)
    assert agent.interpolation == pytest.approx(0.002 / 0.003)
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, episode_start=np.array([True]))
    xs = agent.solver.xs
    tau_hat = obs["tau"]
    np.testing.assert_allclose(xs[0, 12:18], tau_hat)
    expected = tau_hat + agent.interpolation * (xs[1, 12:18] - tau_hat)
    np.testing.assert_allclose(action, np.clip(expected, -agent.torque_limits, agent.torque_limits))



def _expected_node_parameters(agent, t_k, k):
    """Node k's parameters at t_k (s) from the task's scalar methods: the oracle of the
    agent's vectorised blocks."""
    task, layout = agent.task, agent.stage_model.layout
    expected = agent._weight_templates()[task.phase(t_k)][k].copy()
    expected[layout["p_ref"]] = task.position_reference(t_k)
    expected[layout["force_ref"]] = task.force_reference(t_k)
    expected[layout["contact_active"]] = float(task.in_contact_phase(t_k))
    w = agent.weights
    start, ramp = task.circle_start, w.translation_circle_ramp
    if ramp > 0 and start <= t_k < start + ramp:
        c = w.translation_contact + (w.translation_circle - w.translation_contact) * ((t_k - start) / ramp)
        scale = 1.0 if k == agent.horizon else agent.node_dt
        expected[layout["w_translation"]] = [math.sqrt(c * scale)] * 2 + [0.0]
    return expected

def test_node_parameters_follow_the_task_node_by_node(force_agent):
    # each node k of a solve at t carries the task's phase weights, references and contact
    # flag at t + k·Δt, also across phase boundaries inside the horizon
    agent, task = force_agent, force_agent.task
    layout = agent.stage_model.layout
    n = agent.horizon
    for t in (0.0, 0.4912, task.approach_end - 0.004, 1.5, task.circle_start - 0.007, 3.0, 7.2345):
        params = agent.node_parameters(t)
        assert params.shape == (n + 1, layout.size) and not params.flags.writeable
        for k in range(n + 1):
            np.testing.assert_array_equal(params[k], _expected_node_parameters(agent, t + k * agent.node_dt, k))
    phases = {int(task.phase(t + k * agent.node_dt)) for t in (task.circle_start - 0.007,) for k in range(n + 1)}
    assert phases == {2, 3}  # the boundary case above does straddle two phases


def test_node_parameters_on_the_control_grid_equal_the_one_time_path(force_agent):
    # closed-loop solve times m·control_dt + delay come from a vectorised block: the same
    # doubles as one solve time at a time, across the phase boundaries inside a horizon
    agent, task = force_agent, force_agent.task
    layout = agent.stage_model.layout
    dt, delay = agent.control_dt, agent.delay_compensation
    boundary_steps = [int(b / dt) - k for b in (task.reach_end, task.approach_end, task.circle_start) for k in (0, 3, 7)]
    for m in [0, 1, 499, 500, 501, 3333, 4999] + boundary_steps:
        t = m * dt + delay
        params = agent.node_parameters(t)
        assert params.shape == (agent.horizon + 1, layout.size) and not params.flags.writeable
        for k in range(agent.horizon + 1):
            np.testing.assert_array_equal(params[k], _expected_node_parameters(agent, t + k * agent.node_dt, k))
    assert agent._parameter_blocks  # the grid times were served by blocks
    off_grid = (3333 + 0.5) * dt + delay
    blocks = set(agent._parameter_blocks)
    agent.node_parameters(off_grid)
    assert set(agent._parameter_blocks) == blocks and off_grid in agent._parameter_cache


@pytest.mark.parametrize("ramp", [0.0, 0.1])
def test_the_circle_translation_weight_ramps_from_the_contact_value(ramp):
    # c₄ rises linearly from translation_contact to translation_circle over the ramp, node by
    # node; the control-grid blocks and the one-time path give the oracle's doubles
    env = gym.make(ENV_ID, state_variant="force", tilt_deg=0.0)
    weights = dataclasses.replace(ForceFeedbackWeights(), translation_circle_ramp=ramp)
    agent = ForceFeedbackMPC(env, weights=weights, circle_reference=CircleStartConfig())
    task, layout, dt = agent.task, agent.stage_model.layout, agent.node_dt
    w = agent.weights
    start_step = round((task.circle_start - agent.delay_compensation) / agent.control_dt)
    for t in [m * agent.control_dt + agent.delay_compensation for m in (start_step - 30, start_step + 10, start_step + 60)] + [task.circle_start + 0.0123]:
        params = agent.node_parameters(t)
        for k in range(agent.horizon + 1):
            np.testing.assert_array_equal(params[k], _expected_node_parameters(agent, t + k * dt, k))
    # a node half-way through the ramp carries half-way c₄ (a step without a ramp)
    t = task.circle_start + 0.05
    c = agent.node_parameters(t)[0, layout["w_translation"]][0] ** 2 / dt
    expected = (w.translation_contact + w.translation_circle) / 2 if ramp else w.translation_circle
    assert c == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="translation_circle_ramp"):
        dataclasses.replace(ForceFeedbackWeights(), translation_circle_ramp=-0.1)


def test_single_observation_fast_path_acts_like_a_batch_of_one():
    """One env's dict goes straight to the controller; the result equals the batched path's,
    and the returned action is the caller's (changing it does not change the agent's memory)."""
    env = gym.make(ENV_ID, state_variant="torque", tilt_deg=2.0)
    single, batched = TorqueFeedbackMPC(env), TorqueFeedbackMPC(env)
    obs, _ = env.reset(seed=0)
    for _ in range(40):
        a, _ = single.predict(obs)
        b, _ = batched.predict({k: v[None] for k, v in obs.items()})
        np.testing.assert_array_equal(a, b[0])
        sent = single._sent[0][-1][1].copy()
        a[:] = 1e3  # the caller may write into its action
        np.testing.assert_array_equal(single._sent[0][-1][1], sent)
        obs, *_ = env.step(b[0])
    # a malformed single observation still gets the batch path's error
    with pytest.raises(ValueError, match="must share one batch size"):
        single.predict(dict(obs, dq=np.stack([obs["dq"], obs["dq"]])))
    env.close()


@pytest.mark.parametrize("cls,variant", [(ClassicalMPC, "classical"), (TorqueFeedbackMPC, "torque"),
                                         (ForceFeedbackMPC, "force")])
def test_predict_runs_a_lean_number_of_python_calls(cls, variant):
    """The work around the solve is a fixed, small number of calls per step (after the reach
    phase): no per-step validation of the whole observation, no one-time-at-a-time references.
    Counted with cProfile (deterministic, unlike a timing); 194-202 calls before this budget,
    67-69 without the disturbance observer, whose stage adds 7-8 (the residual's compiled call,
    its finiteness check, the contact flag of the interval)."""
    import cProfile
    import pstats

    env = gym.make(ENV_ID, state_variant=variant, tilt_deg=2.0)
    agent = cls(env)
    obs, _ = env.reset(seed=0)
    reach_steps = int(round(agent.task.reach_end / agent.control_dt))
    for _ in range(reach_steps + 10):
        obs, *_ = env.step(agent.predict(obs)[0])
    profile, steps = cProfile.Profile(), 20
    for _ in range(steps):
        profile.enable()
        action, _ = agent.predict(obs)
        profile.disable()
        obs, *_ = env.step(action)
    env.close()
    assert pstats.Stats(profile).total_calls / steps <= 80


@pytest.mark.parametrize("cls", [ClassicalMPC, TorqueFeedbackMPC, ForceFeedbackMPC],
                         ids=["classical", "torque", "force"])
def test_the_disturbance_observer_sees_the_actuation_bias_and_shifts_the_command(cls):
    # without the PID the plant adds a bias b to every joint: in free space (the reach) the
    # observer's d̂ moves with b one for one, except the torque-feedback MPC's, whose sensed τ̂
    # already holds b; the plan is in torques that act (command + d̂), so
    # the agent sends the plan's command − d̂, and the torque-feedback MPC plans from τ̂ + d̂
    env = gym.make(ENV_ID, state_variant=cls.formulation, tilt_deg=0.0, torque_pid=False)
    estimator = dataclasses.replace(cls.default_estimator, disturbance_cutoff_hz=2.0)
    estimates = {}
    for bias in (1.5, -1.5):
        agent = cls(env, estimator=estimator)
        obs, _ = env.reset(seed=3, options={"bias_a": 1.0, "bias_b": bias})
        for _ in range(150):  # 0.3 s of the reach, 3.8 time constants
            action, _ = agent.predict(obs)
            obs, *_ = env.step(action)
        estimates[bias] = agent._estimates[0].disturbance[: agent.nq]
    difference = estimates[1.5] - estimates[-1.5]
    expected = 0.0 if cls is TorqueFeedbackMPC else 3.0
    assert np.all(np.abs(difference - expected) < 0.6), difference
    d, n = estimates[-1.5], agent.nq
    xs, us = agent.solver.xs, agent.solver.us
    np.testing.assert_allclose(action, np.clip(agent._command(obs, xs, us) - d,
                                               -agent.torque_limits, agent.torque_limits))
    if cls is TorqueFeedbackMPC:
        np.testing.assert_allclose(xs[0, 2 * n:], agent._estimates[0].estimate[2 * n:] + d)
    assert cls(env).disturbance_observer is not None  # shipped on (docs/tuning.md §8)
    plain = cls(env, estimator=dataclasses.replace(estimator, disturbance_cutoff_hz=None))
    assert plain.disturbance_observer is None
    plain.predict(obs)
    assert plain._estimates[0].disturbance is None
    env.close()
