"""The MPC agents' node parameters and command rule, asserted directly: the references of a
solve are the task's at the solve time shifted by the OCP delay, each node has its phase's
weights, the block path equals the one-time path, and the torque-feedback MPC interpolates.

Each agent is built once per process (:func:`_agent`; a build takes seconds) and its caches are
cleared before each use, so every test recomputes what it asserts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.agents.circle_start import CircleStartConfig
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, MPCAgent, TorqueFeedbackMPC
from fbmpc_gym.agents.touch import TouchConfig, TouchState
from fbmpc_gym.envs.task import Phase

_AGENTS: dict[type, tuple] = {}
_TOUCH_AGENTS: dict[type, tuple] = {}


def _agent(cls: type[MPCAgent] = ForceFeedbackMPC):
    """(env, agent) of ``cls`` on the paper preset (δo = 5 ms), with every cache cleared. The
    contact phase is the schedule's and the circle the task's step: the touch stage's and the
    prefilter's parameters are tested in test_touch and test_circle_start."""
    if cls not in _AGENTS:
        env = gym.make(fbmpc_gym.ENV_ID, state_variant=cls.formulation, tilt_deg=0.0)
        _AGENTS[cls] = (env, cls(env, touch=TouchConfig(source="schedule"),
                                 circle_reference=CircleStartConfig()))
    env, agent = _AGENTS[cls]
    agent.reset()
    agent._parameter_blocks.clear()
    agent._parameter_cache.clear()
    agent.task._cache.clear()
    return env, agent


def _columns(agent, name):
    return agent.stage_model.layout[name]


def test_solve_references_are_shifted_by_the_ocp_delay():
    """The plan at time t acts from t + δ: the solver gets the references of t + δ + kΔt."""
    env, agent = _agent()
    delay = agent.delay_compensation
    assert delay == pytest.approx(0.005)
    obs, _ = env.reset(seed=0)
    seen = []
    solve = agent.solver.solve

    def spy(x0, params, *args, **kwargs):
        seen.append(np.array(params))
        return solve(x0, params, *args, **kwargs)

    agent.solver.solve = spy
    try:
        t = 3.5  # in the circle: the position reference moves
        agent.predict(dict(obs, time=np.array([t])))
    finally:
        del agent.solver.solve
    params = seen[-1]
    task, p_ref = agent.task, _columns(agent, "p_ref")
    for k in range(agent.horizon + 1):
        t_k = t + delay + k * agent.node_dt
        np.testing.assert_allclose(params[k, p_ref], task.position_reference(t_k), atol=1e-12)
    assert not np.allclose(params[0, p_ref], task.position_reference(t), atol=1e-5)
    np.testing.assert_array_equal(params, agent.solve_parameters(t + delay))


_OFF_GRID = (0.2, 0.98, 1.5, 2.9991, 3.0, 3.05, 7.3)
# m of m·dt + δ; at 490, 493 and 496 a node time is exactly 1.0 s (contact starts)
_ON_GRID = (0, 1, 247, 249, 250, 490, 493, 496, 499, 500, 997, 1497, 1499, 1500, 1549, 3712)


@pytest.mark.parametrize("t, on_grid", [(t, False) for t in _OFF_GRID] + [(m, True) for m in _ON_GRID])
def test_node_parameters_follow_each_nodes_own_time(t, on_grid):
    """Node k of a solve at t has the phase, references and contact flag of t + kΔt, from the
    one-time path (any t) and from the block path (the closed loop's m·dt + δ)."""
    _, agent = _agent()
    layout, task = agent.stage_model.layout, agent.task
    if on_grid:
        t = t * agent.control_dt + agent.delay_compensation
    params = agent.node_parameters(t)
    assert bool(agent._parameter_blocks) == on_grid and bool(agent._parameter_cache) != on_grid
    assert params.shape == (agent.horizon + 1, layout.size) and not params.flags.writeable
    for k in range(agent.horizon + 1):
        t_k = t + k * agent.node_dt
        np.testing.assert_allclose(params[k, layout["p_ref"]], task.position_reference(t_k), atol=1e-12)
        assert params[k, layout["force_ref"]][0] == pytest.approx(task.force_reference(t_k), abs=1e-12)
        assert params[k, layout["contact_active"]][0] == (1.0 if t_k >= task.approach_end else 0.0)
        phase = task.phase(t_k)
        template = agent._weight_templates()[phase][k]
        for name in ("w_posture", "w_velocity_q", "w_torque", "w_velocity", "w_rotation", "w_force",
                     "q_ref", "R_ref"):
            np.testing.assert_allclose(params[k, layout[name]], template[layout[name]], atol=1e-12,
                                       err_msg=f"{name} at node {k}, {phase.name}")


def test_weight_templates_per_phase():
    """Running nodes weigh by √(c·Δt), the terminal node by √c; contact phases weigh the force,
    drop z from the position term (track_z_in_contact=False) and the torque has no terminal
    term."""
    _, agent = _agent()
    w, layout, dt, n = agent.weights, agent.stage_model.layout, agent.node_dt, agent.horizon
    templates = agent._weight_templates()
    assert set(templates) == set(Phase)
    assert all(rows.shape == (n + 1, layout.size) for rows in templates.values())
    reach, approach = templates[Phase.REACH], templates[Phase.APPROACH]
    contact, circle = templates[Phase.CONTACT], templates[Phase.CIRCLE]
    tr = layout["w_translation"]
    np.testing.assert_allclose(reach[0, tr], np.sqrt(w.translation_reach * dt) * np.ones(3))
    np.testing.assert_allclose(reach[n, tr], np.sqrt(w.translation_terminal) * np.ones(3))
    slope, cap = w.translation_approach_ramp
    for k in range(n):
        np.testing.assert_allclose(approach[k, tr], np.sqrt(min(slope * k, cap) * dt) * np.ones(3))
    np.testing.assert_allclose(approach[n, tr], np.sqrt(w.translation_terminal) * np.ones(3))
    np.testing.assert_allclose(contact[1, tr], np.sqrt(w.translation_contact * dt) * np.array([1, 1, 0]))
    np.testing.assert_allclose(circle[n, tr], np.sqrt(w.translation_circle) * np.array([1, 1, 0]))
    force = layout["w_force"]
    assert reach[0, force][0] == 0.0 and approach[n, force][0] == 0.0
    assert contact[0, force][0] == pytest.approx(np.sqrt(w.force * dt))
    assert circle[n, force][0] == pytest.approx(np.sqrt(w.force_terminal))
    torque = layout["w_torque"]
    np.testing.assert_allclose(circle[2, torque], np.sqrt(w.torque * dt) * agent._torque_weight_scale)
    assert np.all(circle[n, torque] == 0.0)
    np.testing.assert_allclose(circle[0, layout["w_velocity"]], np.sqrt(w.velocity * dt))
    np.testing.assert_allclose(circle[n, layout["w_velocity"]], np.sqrt(w.velocity_terminal))
    np.testing.assert_allclose(circle[0, layout["w_rotation"]], np.sqrt(w.rotation * dt))
    np.testing.assert_allclose(reach[n, layout["w_posture"]], np.sqrt(w.posture) * agent._posture_q)
    np.testing.assert_allclose(circle[1, layout["q_ref"]], agent.robot.q0)
    extra = layout["w_extra"]
    np.testing.assert_allclose(circle[0, extra], np.sqrt(w.extra * dt))
    assert np.all(circle[n, extra] == 0.0)


def test_circle_weight_ramp_rises_linearly_from_contact_to_circle():
    _, agent = _agent()
    w, layout, dt = agent.weights, agent.stage_model.layout, agent.node_dt
    ramp, start = w.translation_circle_ramp, agent.task.circle_start
    assert ramp == pytest.approx(0.1)
    tr = layout["w_translation"]
    for fraction in (0.0, 0.25, 0.5, 0.99):
        t = start + fraction * ramp
        c = w.translation_contact + (w.translation_circle - w.translation_contact) * fraction
        params = agent.node_parameters(t)
        np.testing.assert_allclose(params[0, tr], np.sqrt(c * dt) * np.array([1, 1, 0]), rtol=1e-9)
        n = agent.horizon
        c_n = w.translation_contact + (w.translation_circle - w.translation_contact) * (
            fraction + n * agent.node_dt / ramp)
        if fraction + n * agent.node_dt / ramp < 1.0:
            np.testing.assert_allclose(params[n, tr], np.sqrt(c_n) * np.array([1, 1, 0]), rtol=1e-9)
    after = agent.node_parameters(start + ramp + 0.01)
    np.testing.assert_allclose(after[0, tr], np.sqrt(w.translation_circle * dt) * np.array([1, 1, 0]))
    before = agent.node_parameters(start - 0.05)
    np.testing.assert_allclose(before[0, tr], np.sqrt(w.translation_contact * dt) * np.array([1, 1, 0]))


def test_reach_path_replaces_the_references_of_the_reach_nodes_only():
    env, agent = _agent()
    obs, _ = env.reset(seed=0)
    agent.predict(obs)  # t = 0: starts the reach path from the measured pose
    path = agent._reach_paths[0]
    assert path.start_time == 0.0 and path.end_time == pytest.approx(agent.task.reach_end)
    layout = agent.stage_model.layout
    t = agent.task.reach_end - 2.5 * agent.node_dt  # nodes 0-2 in the reach, 3-5 after it
    params = agent.solve_parameters(t)
    plain = agent.node_parameters(t)
    for k in range(agent.horizon + 1):
        t_k = t + k * agent.node_dt
        if t_k < path.end_time:
            np.testing.assert_allclose(params[k, layout["p_ref"]], path.at(t_k)[0], atol=1e-12)
        else:
            np.testing.assert_array_equal(params[k], plain[k])
    assert agent.solve_parameters(path.end_time) is agent.node_parameters(path.end_time)
    np.testing.assert_allclose(path.start_position, agent._pin_data.oMf[agent._frame_id].translation)


def test_torque_feedback_command_interpolates_towards_the_next_planned_torque():
    """τ = τ̂₀ + ε(τ₁* − τ̂₀) with ε = control period / Δt (Eq. 15)."""
    _, agent = _agent(TorqueFeedbackMPC)
    assert agent.interpolation == pytest.approx(agent.control_dt / agent.node_dt)
    n = agent.nq
    xs = np.zeros((agent.horizon + 1, 3 * n))
    xs[0, 2 * n:] = np.arange(n) + 1.0
    xs[1, 2 * n:] = 10.0 * (np.arange(n) + 1.0)
    command = agent._command({}, xs, np.zeros((agent.horizon, n)))
    eps = agent.interpolation
    np.testing.assert_allclose(command, (np.arange(n) + 1.0) * (1.0 + 9.0 * eps), rtol=1e-15)
    assert command.dtype == np.float64 and command.shape == (n,)


@pytest.mark.parametrize("cls", [ClassicalMPC, ForceFeedbackMPC])
def test_plain_command_is_the_first_planned_control(cls):
    _, agent = _agent(cls)
    us = np.arange(agent.horizon * agent.nq, dtype=float).reshape(agent.horizon, agent.nq)
    np.testing.assert_array_equal(agent._command({}, None, us), us[0])


def test_weight_templates_scale_per_joint_and_by_contact():
    """Per-joint posture weights, velocity weights that differ in and out of contact, and a
    torque scale other than the iiwa's 1 (set on the agent, then restored)."""
    for cls in (ForceFeedbackMPC, TorqueFeedbackMPC):
        _, agent = _agent(cls)
        saved = (agent._posture_q, agent._posture_dq_free, agent._posture_dq_contact,
                 agent._torque_weight_scale)
        n, nq = agent.horizon, agent.nq
        try:
            agent._posture_q = np.arange(1.0, nq + 1.0)
            agent._posture_dq_free = np.full(nq, 2.0)
            agent._posture_dq_contact = np.full(nq, 3.0)
            agent._torque_weight_scale = 4.0
            w, layout, dt = agent.weights, agent.stage_model.layout, agent.node_dt
            templates = agent._weight_templates()
            reach, circle = templates[Phase.REACH], templates[Phase.CIRCLE]
            np.testing.assert_allclose(reach[1, layout["w_posture"]], np.sqrt(w.posture * dt) * np.arange(1.0, nq + 1.0))
            np.testing.assert_allclose(reach[1, layout["w_velocity_q"]], np.sqrt(w.posture * dt) * 2.0)
            np.testing.assert_allclose(circle[1, layout["w_velocity_q"]], np.sqrt(w.posture * dt) * 3.0)
            np.testing.assert_allclose(templates[Phase.CONTACT][n, layout["w_velocity_q"]], np.sqrt(w.posture) * 3.0)
            np.testing.assert_allclose(circle[1, layout["w_torque"]], np.sqrt(w.torque * dt) * 4.0)
            extra = layout["w_extra"]
            expected = np.sqrt(w.extra * dt) * (4.0 if cls is TorqueFeedbackMPC else 1.0)
            np.testing.assert_allclose(circle[1, extra], expected)
            assert np.all(circle[n, extra] == 0.0)
        finally:
            (agent._posture_q, agent._posture_dq_free, agent._posture_dq_contact,
             agent._torque_weight_scale) = saved


def test_parameter_blocks_are_computed_once_and_capped(monkeypatch):
    from fbmpc_gym.agents import mpc  # noqa: PLC0415

    _, agent = _agent()
    calls = []
    original = agent._parameter_block
    agent._parameter_block = lambda block: (calls.append(block), original(block))[1]
    try:
        dt, delay = agent.control_dt, agent.delay_compensation
        for m in (3, 4, 499, 3, 520):
            agent.node_parameters(m * dt + delay)
        assert calls == [0, 1]
        monkeypatch.setattr(mpc, "_PARAMETER_BLOCKS_MAX", 2)
        agent.node_parameters(1100 * dt + delay)  # a third block: the two kept are dropped first
        assert sorted(agent._parameter_blocks) == [2]
        agent.node_parameters(1600 * dt + delay)
        assert sorted(agent._parameter_blocks) == [2, 3]
    finally:
        del agent._parameter_block


def test_one_time_parameters_are_cached_up_to_a_bound(monkeypatch):
    from fbmpc_gym.agents import mpc  # noqa: PLC0415

    _, agent = _agent()
    monkeypatch.setattr(mpc, "_PARAMETER_CACHE_SIZE", 2)
    first = agent.node_parameters(0.1234)
    assert agent.node_parameters(0.1234) is first
    agent.node_parameters(0.2234)
    agent.node_parameters(0.3234)
    assert sorted(agent._parameter_cache) == [0.1234, 0.2234]


def test_circle_ramp_ends_exactly_at_the_circle_weight():
    """A node at start + ramp (3.1 s) has the circle's template weight, not the ramp formula's
    (whose fraction 1.0000000000000009 gives another double)."""
    _, agent = _agent()
    params = agent.node_parameters(3.1)
    template = agent._templates[Phase.CIRCLE][0]
    tr = agent.stage_model.layout["w_translation"]
    np.testing.assert_array_equal(params[0, tr], template[tr])


def test_circle_ramp_keeps_only_the_tracked_axes_for_small_weights():
    """With a circle weight whose √(c·Δt) is below 1, the ramp still weighs x and y (the
    tracked axes are the template's non-zero ones)."""
    import dataclasses  # noqa: PLC0415

    _, agent = _agent()
    saved = (agent.weights, agent._templates, agent._template_table)
    try:
        agent.weights = dataclasses.replace(agent.weights, translation_circle=100.0,
                                            translation_contact=10.0)
        agent._templates = agent._weight_templates()
        agent._template_table = np.stack([agent._templates[phase] for phase in sorted(Phase)])
        agent._parameter_cache.clear()
        params = agent.node_parameters(3.05)
        tr = agent.stage_model.layout["w_translation"]
        c = 10.0 + 90.0 * ((3.05 - 3.0) / 0.1)
        np.testing.assert_allclose(params[0, tr], np.sqrt(c * agent.node_dt) * np.array([1, 1, 0]))
    finally:
        agent.weights, agent._templates, agent._template_table = saved
        agent._parameter_cache.clear()


def test_block_path_reads_a_tasks_own_contact_rule():
    """A task subclass overriding in_contact_phase: the block path asks it, node by node."""
    from fbmpc_gym.envs.task import PolishingTask  # noqa: PLC0415

    class LateContact(PolishingTask):
        def in_contact_phase(self, t: float) -> bool:
            return t >= 3.205

    _, agent = _agent()
    saved = agent.task
    try:
        agent.task = LateContact()
        t = 1600 * agent.control_dt + agent.delay_compensation  # 3.205 s
        params = agent.node_parameters(t)
        flags = params[:, agent.stage_model.layout["contact_active"]].ravel()
        assert flags.tolist() == [1.0] * (agent.horizon + 1)
        assert not agent.node_parameters(t - 2 * agent.control_dt)[0, agent.stage_model.layout["contact_active"]].any()
    finally:
        agent.task = saved
        agent._parameter_blocks.clear()


def test_reach_path_covers_every_node_of_an_early_solve():
    env, agent = _agent()
    obs, _ = env.reset(seed=1)
    agent.predict(obs)
    path = agent._reach_paths[0]
    layout = agent.stage_model.layout
    from fbmpc_gym.agents.costs import rotation_parameter  # noqa: PLC0415

    params = agent.solve_parameters(0.1)  # all six nodes before 0.5 s
    for k in range(agent.horizon + 1):
        position, rotation = path.at(0.1 + k * agent.node_dt)
        np.testing.assert_allclose(params[k, layout["p_ref"]], position, atol=1e-12)
        np.testing.assert_allclose(params[k, layout["R_ref"]], rotation_parameter(rotation), atol=1e-12)
    edge = agent.solve_parameters(0.494)  # node 2 at exactly 0.5 s: the task's, not the path's
    np.testing.assert_array_equal(edge[2:], agent.node_parameters(0.494)[2:])


def test_reach_path_starts_where_and_when_the_memory_starts():
    env, agent = _agent()
    obs, _ = env.reset(seed=2)
    q = obs["q"]
    agent._start_reach(0, q, 0.2)
    path = agent._reach_paths[0]
    assert (path.start_time, path.duration) == (0.2, pytest.approx(0.3))
    agent._reach_paths.clear()
    agent._start_reach(0, q, agent.task.reach_end)  # at the reach's end: no path
    assert agent._reach_paths == {}


def test_fallback_sends_the_shifted_plan_else_gravity_compensation():
    env, agent = _agent()
    obs, _ = env.reset(seed=0)
    n, nx = agent.horizon, agent.dynamics.nx
    xs = np.zeros((n + 1, nx))
    us = np.arange(n * agent.nq, dtype=float).reshape(n, agent.nq)
    command = agent._fallback(obs, 0, (xs, us))
    np.testing.assert_array_equal(command, us[1])  # the previous plan, shifted by one node
    np.testing.assert_array_equal(agent._warm[0][1][0], us[1])
    us[1] = np.nan  # a shifted plan that is not finite: gravity compensation
    np.testing.assert_allclose(agent._fallback(obs, 0, (xs, us)), agent.gravity_compensation(obs["q"]))
    np.testing.assert_allclose(agent._fallback(obs, 0, None), agent.gravity_compensation(obs["q"]))
    bad = dict(obs, q=np.full_like(obs["q"], np.nan))
    np.testing.assert_array_equal(agent._fallback(bad, 0, None), np.zeros(agent.nq))


def test_torque_feedback_fallback_interpolates_the_shifted_plan():
    env, agent = _agent(TorqueFeedbackMPC)
    obs, _ = env.reset(seed=0)
    n, nq = agent.horizon, agent.nq
    xs = np.zeros((n + 1, 3 * nq))
    xs[:, 2 * nq:] = np.arange(n + 1, dtype=float)[:, None]  # τ of node k: k N·m
    command = agent._fallback(obs, 0, (xs, np.zeros((n, nq))))
    eps = agent.interpolation
    np.testing.assert_allclose(command, np.full(nq, 1.0 + eps))  # shifted: τ₀ = 1, τ₁ = 2


def test_solve_parameters_take_each_envs_contact_phase_from_its_own_touch():
    """With the touch stage on (the default), a solve's contact phase is the one of its env's
    latest touch memory: before the touch the approach's (:meth:`touch_parameters` with no
    touch), after it the touch's, and another env's touch does not change it."""
    if ForceFeedbackMPC not in _TOUCH_AGENTS:
        env = gym.make(fbmpc_gym.ENV_ID, state_variant="force", tilt_deg=0.0)
        _TOUCH_AGENTS[ForceFeedbackMPC] = (env, ForceFeedbackMPC(env))
    _, agent = _TOUCH_AGENTS[ForceFeedbackMPC]
    agent.reset()
    assert not agent.touch.scheduled
    t = 0.7
    plain = agent.node_parameters(t)
    before = agent.touch_parameters(plain, t, None)
    after = agent.touch_parameters(plain, t, 0.65)
    assert not np.array_equal(before, after)
    np.testing.assert_array_equal(agent.solve_parameters(t, 0), before)  # no memory yet
    untouched, touched = TouchState(), TouchState()
    touched.touch_time = 0.65
    agent._touches[1] = (untouched, touched)  # (before the latest update, after it)
    np.testing.assert_array_equal(agent.solve_parameters(t, 1), after)
    np.testing.assert_array_equal(agent.solve_parameters(t, 0), before)
    agent._touches[0] = (touched, untouched)  # the latest update is what counts
    np.testing.assert_array_equal(agent.solve_parameters(t, 0), before)
    agent.reset()
