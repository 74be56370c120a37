"""The env and the controllers on every registered arm: ``robot=`` and ``Polishing-v0``, the
robot's table point, torque limits and scaled noise, the one per-joint scaling rule, clear
errors for ``robot=`` / ``robot_variant=``, a user-registered arm, and closed-loop episodes."""

from __future__ import annotations

import dataclasses
import os
import types

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.envs.plant_config import DEFAULT_TORQUE_NOISE_STD, ActuationConfig
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.robots.iiwa import TORQUE_LIMITS_NM, VELOCITY_LIMITS_RAD_S
from fbmpc_gym.robots import (
    ERD_ARMATURE_KGM2,
    ROBOTS,
    load_robot,
    per_joint,
    reference_damping,
    reference_joints,
    register_robot,
    torque_scale,
    velocity_scale,
)

URDF_ARMS = ("panda", "ur3", "ur5", "ur10", "xarm7", "z1")


def _make(robot: str, **kwargs):
    return gym.make(fbmpc_gym.GENERIC_ENV_ID, robot=robot, **kwargs)


@pytest.mark.parametrize("name", URDF_ARMS)
def test_env_builds_on_every_arm(name: str) -> None:
    env = _make(name, state_variant="force", tilt_deg=0.0)
    base = env.unwrapped
    robot = load_robot(name)
    obs, info = env.reset(seed=0)
    assert base.robot.name == name and base.robot.nq == robot.nq
    np.testing.assert_array_equal(base.torque_limits, robot.torque_limits)
    np.testing.assert_array_equal(env.action_space.high, robot.torque_limits)
    assert obs["q"].shape == (robot.nq,)
    np.testing.assert_allclose(obs["q"], robot.q0, atol=0.01)  # q0 plus 1 mrad noise
    # the table and the task's references sit at the robot's table point
    np.testing.assert_array_equal(base.scene.table_point, robot.table_point)
    assert base.task.table_point == tuple(robot.table_point)
    np.testing.assert_allclose(base.task.circle_center,
                               robot.table_point + [base.task.circle_radius, 0.0, 0.015])
    # the tool starts 0.1 m above the contact target, out of contact
    np.testing.assert_allclose(info["tool_position"], base.task.contact_target + [0, 0, 0.1],
                               atol=1e-6)
    assert not info["in_contact"] and base.data.ncon == 0
    # the paper's noise table, carried over by the torque-limit ratio of each joint
    expected = np.array(DEFAULT_TORQUE_NOISE_STD)[list(reference_joints(robot))] * \
        torque_scale(robot)
    np.testing.assert_allclose(base._plant.act_noise_std, expected, rtol=1e-15)
    obs, _, terminated, truncated, _ = env.step(np.zeros(robot.nq))
    assert not terminated and not truncated
    env.close()


def test_iiwa_alias_is_the_generic_env_bit_for_bit() -> None:
    a = gym.make(fbmpc_gym.ENV_ID, state_variant="force")
    b = gym.make(fbmpc_gym.GENERIC_ENV_ID, state_variant="force")
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    action = np.linspace(-5.0, 5.0, 6)
    for _ in range(20):
        oa, ra, *_ = a.step(action)
        ob, rb, *_ = b.step(action)
    assert ra == rb
    for key in oa:
        np.testing.assert_array_equal(oa[key], ob[key])
    assert b.unwrapped.robot.name == "iiwa14"
    np.testing.assert_array_equal(b.unwrapped._plant.act_noise_std, DEFAULT_TORQUE_NOISE_STD[:6])


@pytest.mark.parametrize(("kwargs", "error", "message"), [
    ({"robot": "drake"}, ValueError,
     r"robot must be one of \['iiwa14', 'panda'.*got 'drake' \('drake' is an inertial variant "
     r"of the iiwa: pass robot_variant='drake'\)"),
    ({"robot": "kuka"}, ValueError, r"robot must be one of \['iiwa14', 'panda', 'ur10', 'ur3'"),
    ({"robot": 7}, ValueError, r"robot must be one of .* got 7"),
    ({"robot_variant": "panda"}, ValueError,
     r"robot_variant must be one of \['drake', 'reference'\], got 'panda' \('panda' is a "
     r"robot: pass robot='panda'\)"),
    ({"robot": "panda", "robot_variant": "reference"}, ValueError,
     r"robot_variant only apply to the hand-written iiwa \(robot='iiwa14'\); robot='panda'"),
    ({"robot": "ur5", "locked_joints": ("A7",)}, ValueError,
     r"locked_joints only apply to the hand-written iiwa"),
])
def test_bad_robot_arguments_name_the_parameter(kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        gym.make(fbmpc_gym.GENERIC_ENV_ID, **kwargs)


def test_torque_scale_rule_on_a_synthetic_arm() -> None:
    # 8 joints: joint i has the iiwa's i-th joint as reference, the last ones A7
    limits = np.array([160.0, 64.0, 88.0, 17.6, 11.0, 4.0, 20.0, 8.0])
    speeds = np.array([2.96, 1.48, 1.75, 2.62, 2.27, 4.72, 2.36, 1.18])
    arm = types.SimpleNamespace(name="synthetic", joint_names=tuple(f"j{i}" for i in range(8)),
                                torque_limits=limits, velocity_limits=speeds)
    assert reference_joints(arm) == (0, 1, 2, 3, 4, 5, 6, 6)
    np.testing.assert_allclose(torque_scale(arm), [0.5, 0.2, 0.5, 0.1, 0.1, 0.1, 0.5, 0.2],
                               rtol=1e-15)
    np.testing.assert_allclose(velocity_scale(arm), [2.0, 1.0, 1.0, 2.0, 1.0, 2.0, 1.0, 0.5],
                               rtol=1e-12)
    np.testing.assert_array_equal(reference_damping(arm), 0.5)  # the iiwa's joints
    # per-joint settings: one number, one per joint, or one per reference joint
    np.testing.assert_array_equal(per_joint(arm, "w", 2.0), np.full(8, 2.0))
    np.testing.assert_array_equal(per_joint(arm, "w", np.arange(8.0)), np.arange(8.0))
    np.testing.assert_array_equal(per_joint(arm, "w", np.arange(7.0)),
                                  [0, 1, 2, 3, 4, 5, 6, 6])
    with pytest.raises(ValueError, match=r"w must be one number, 8 numbers \(the joints "
                                         r"\['j0'.*or 7 numbers .* got 3 numbers"):
        per_joint(arm, "w", (1.0, 2.0, 3.0))
    # the iiwa is its own reference, by joint name: scale exactly 1, locked joints or not
    for locked in (("A7",), (), ("A3",)):
        iiwa = load_robot("iiwa14", locked_joints=locked)
        np.testing.assert_array_equal(torque_scale(iiwa), 1.0)
        np.testing.assert_array_equal(velocity_scale(iiwa), 1.0)
        assert reference_joints(iiwa) == tuple(
            int(j[1]) - 1 for j in iiwa.joint_names)
    ur3 = load_robot("ur3")
    np.testing.assert_array_equal(ur3.torque_limits / torque_scale(ur3), TORQUE_LIMITS_NM[:6])
    # the UR3 datasheet's speeds, not the file's UR10 ones: 180°/s, and 360°/s on the wrists
    np.testing.assert_allclose(ur3.velocity_limits, np.radians([180] * 3 + [360] * 3),
                               rtol=1e-15)
    np.testing.assert_allclose(ur3.velocity_limits / velocity_scale(ur3),
                               VELOCITY_LIMITS_RAD_S[:6], rtol=1e-15)


def test_actuation_offsets_follow_the_torque_scale() -> None:
    # the paper's b ~ U[-2, 2] N·m is given for the iiwa's joints: on the UR3 each joint's
    # range is that times its torque scale (56/320, 56/320, 28/176, 12/176, 12/110, 12/40)
    ur3 = load_robot("ur3")
    bounds = ActuationConfig(actuation_offset_range=(-2.0, 2.0)).actuation_offset_bounds(
        torque_scale(ur3))
    np.testing.assert_allclose(bounds[:, 1], [0.35, 0.35, 0.3182, 0.1364, 0.2182, 0.6], atol=1e-4)
    np.testing.assert_array_equal(bounds[:, 0], -bounds[:, 1])
    env = _make("ur3")
    base = env.unwrapped
    np.testing.assert_array_equal(base.actuation_offset_bounds, bounds)
    draws = []
    for seed in range(40):
        env.reset(seed=seed)
        draws.append(base.bias_b)
        np.testing.assert_array_equal(base._plant.b, base.bias_b)  # what the plant applies
    spread = np.abs(draws).max(axis=0)
    assert np.all(spread <= bounds[:, 1]) and np.all(spread > 0.8 * bounds[:, 1])
    env.reset(seed=0, options={"bias_b": 1.5})  # an explicit b is N·m as given
    np.testing.assert_array_equal(base.bias_b, 1.5)
    env.close()
    # the iiwa: the preset's range itself, and the same draw as an unscaled U[low, high]
    for preset, offsets in (("paper", (-2.0, 2.0)), ("reference", (2.0, 2.0))):
        iiwa = gym.make(fbmpc_gym.ENV_ID, preset=preset).unwrapped
        np.testing.assert_array_equal(iiwa.actuation_offset_bounds, np.tile(offsets, (6, 1)))
        iiwa.reset(seed=112)
        rng = gym.utils.seeding.np_random(112)[0]
        rng.uniform(-6.0, 6.0)  # the draw order: tilt, a, b
        rng.uniform(0.8, 1.2, size=6)
        np.testing.assert_array_equal(iiwa.bias_b, rng.uniform(*offsets, size=6))
        iiwa.close()


def _base(robot: str, variant: str):
    return _make(robot, state_variant=variant, tilt_deg=0.0).unwrapped


@pytest.mark.parametrize("agent_class", [ClassicalMPC, TorqueFeedbackMPC, ForceFeedbackMPC])
def test_mpc_weights_follow_the_rule(agent_class) -> None:
    base = _base("ur3", agent_class.formulation)
    agent = agent_class(base)
    w, scale = agent.weights, torque_scale(base.robot)
    layout = agent.stage_model.layout
    row = agent._templates[0][0]  # reach phase, first running node
    root = np.sqrt(agent.node_dt)
    np.testing.assert_allclose(row[layout["w_torque"]], np.sqrt(w.torque) * root / scale,
                               rtol=1e-15)
    np.testing.assert_allclose(row[layout["w_posture"]],
                               np.sqrt(w.posture) * root * per_joint(base.robot, "", w.posture_q),
                               rtol=1e-15)
    # joint velocities in fractions of the limit: the UR3's wrists weigh 1/2.8-1/4.8 of 2.0
    np.testing.assert_allclose(row[layout["w_velocity_q"]],
                               np.sqrt(w.posture) * root * w.posture_dq
                               / velocity_scale(base.robot), rtol=1e-15)
    assert velocity_scale(base.robot).min() > 1.7
    # in contact the force-feedback MPC's are per rad/s again, the rigid-contact MPCs' not
    contact_row = agent._templates[max(agent._templates)][0]
    unscaled = np.sqrt(w.posture) * root * w.posture_dq
    np.testing.assert_allclose(
        contact_row[layout["w_velocity_q"]],
        unscaled if agent_class is ForceFeedbackMPC else unscaled / velocity_scale(base.robot),
        rtol=1e-15)
    extra = row[layout["w_extra"]]
    expected = np.sqrt(w.extra) * root
    np.testing.assert_allclose(extra, expected / scale if agent_class is TorqueFeedbackMPC
                               else expected, rtol=1e-15)
    # the model has the arm's damping and armature
    np.testing.assert_array_equal(agent.dynamics.robot.armature, ERD_ARMATURE_KGM2)
    np.testing.assert_array_equal(agent.dynamics.robot.damping, base.robot.pinocchio_model().damping)


def test_mpc_weights_check_the_joint_count() -> None:
    from fbmpc_gym.agents.mpc import ForceFeedbackWeights

    base = _base("ur5", "force")
    with pytest.raises(ValueError, match=r"weights.posture_q must be one number, 6 numbers"):
        ForceFeedbackMPC(base, weights=ForceFeedbackWeights(posture_q=(1.0, 2.0)))
    with pytest.raises(TypeError, match="posture_dq must be a number or a non-empty tuple"):
        ForceFeedbackWeights(posture_dq=())


def test_impedance_joint_gains_follow_the_rule() -> None:
    base = _base("xarm7", "classical")
    gains = ImpedanceGains(joint_damping=0.5)
    controller = ImpedanceController(base, gains=gains)
    scale = torque_scale(base.robot)
    np.testing.assert_allclose(controller.posture_gain, gains.posture_stiffness * scale)
    # the xArm7's own damping (2-10 N·m·s/rad) exceeds the iiwa's 0.5: nothing added
    np.testing.assert_allclose(controller.joint_damping, 0.5 * scale)
    iiwa = ImpedanceController(_base("iiwa14", "classical"))
    np.testing.assert_array_equal(iiwa.posture_gain, ImpedanceGains().posture_stiffness)
    np.testing.assert_array_equal(iiwa.joint_damping, 0.0)
    # the UR3 has no joint damping: the controller adds the iiwa's 0.5 N·m·s/rad, unscaled
    ur3 = ImpedanceController(_base("ur3", "classical"), gains=gains)
    np.testing.assert_allclose(ur3.joint_damping, 0.5 * torque_scale(ur3.robot) + 0.5,
                               rtol=1e-15)


def test_robot_plant_defaults_and_user_registered_dict_arm(tmp_path) -> None:
    entry = dataclasses.asdict(ROBOTS["ur5"])
    entry.update(table_point=[0.6, 0.05, 0.02],
                 plant_defaults={"pid_kp": 0.5, "actuation_noise_std": 0.004})
    try:
        register_robot("my_ur5", entry)
        env = _make("my_ur5", state_variant="force", tilt_deg=0.0)
        base = env.unwrapped
        obs, info = env.reset(seed=0)
        assert base.task.table_point == (0.6, 0.05, 0.02)
        np.testing.assert_allclose(info["tool_position"], [0.6, 0.05, 0.02 + 0.015 + 0.1],
                                   atol=1e-6)
        # the entry's plant values replace the preset's; the env's own arguments win
        assert base.torque_control_config.pid_kp == 0.5
        np.testing.assert_array_equal(base._plant.act_noise_std, 0.004)
        assert _make("my_ur5", pid_kp=0.2).unwrapped.torque_control_config.pid_kp == 0.2
        ROBOTS["my_ur5"] = dataclasses.replace(ROBOTS["my_ur5"], plant_defaults={"pid_k": 1.0})
        with pytest.raises(TypeError, match=r"plant_defaults of robot 'my_ur5' has unknown plant "
                                            r"parameters \['pid_k'\]"):
            _make("my_ur5")
    finally:
        ROBOTS.pop("my_ur5", None)


def _episode(robot: str, steps: int | None, seed: int = 0, tilt: float = 0.0):
    env = _make(robot, state_variant="force", torque_pid=True, preset="paper")
    agent = ForceFeedbackMPC(env)
    result = run_episode(env, agent, seed=seed, options={"tilt_deg": tilt}, max_steps=steps)
    env.close()
    return result, agent


def test_force_feedback_mpc_short_episode_on_ur5() -> None:
    # 2.4 s: reach, approach, the force ramp (5 -> 50 N over [1, 2) s) and 0.4 s at 50 N. At
    # 0.3 kg·m² of armature the first touch (1.05 s) peaks at 27 N against a 9.5 N reference
    # and lifts off once, for 14 ms (1.102-1.116 s); from 1.116 s the contact holds
    result, agent = _episode("ur5", 1200)
    assert result.status == "ok", result.reason
    assert agent.failure_count == 0
    s = result.series
    assert s.in_contact[s.time >= 1.2].all()
    first_touch = (s.time >= 1.0) & (s.time < 1.1)
    assert s.force_normal[first_touch].max() < 40.0
    late = s.time >= 2.0
    assert np.abs(s.force_normal[late] - s.force_reference[late]).mean() < 2.0
    assert np.linalg.norm(s.tangential_error[late], axis=1).max() < 3e-3


@pytest.mark.slow
@pytest.mark.parametrize("name", URDF_ARMS)
def test_force_feedback_mpc_full_episode(name: str) -> None:
    result, agent = _episode(name, None)
    assert result.status == "ok", result.reason
    assert agent.failure_count == 0
    metrics = result.metrics
    assert metrics.position_mae_mm <= 5.0
    assert metrics.force_mae_n <= 5.0


# Measured (tilt 0°, seed 0, PID on, paper preset): E_P / E_λ / λ_max = 0.66 mm / 17.2 N /
# 92 N classical, 0.56 mm / 17.4 N / 93 N torque-feedback, 6.2 mm / 5.5 N / 62 N impedance
# (its v1-tuned gains, minimum-jerk reach and scheduled contact).
# Before the velocity scale of the MPCs' joint-velocity weights the MPCs were still 30 mm
# above the table when their rigid contact models switched on (1 s), hit it at 355 N and left
# the joint range at 2.0-2.2 s; before the impedance's damping top-up, its tool pitch swung
# until wrist 1 left its range at 7.2 s.
_UR3_BOUNDS = {  # controller: (E_P mm, E_λ N, λ_max N)
    "classical": (2.0, 22.0, 130.0),
    "torque": (2.0, 22.0, 130.0),
    "impedance": (9.0, 8.0, 90.0),
}


@pytest.mark.slow
@pytest.mark.parametrize("controller", sorted(_UR3_BOUNDS))
def test_other_controllers_full_episode_on_ur3(controller: str) -> None:
    if controller == "impedance":
        env = _make("ur3", state_variant="classical", torque_pid=True, preset="paper")
        agent = ImpedanceController(env)
    else:
        cls = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC}[controller]
        env = _make("ur3", state_variant=cls.formulation, torque_pid=True, preset="paper")
        agent = cls(env)
    result = run_episode(env, agent, seed=0, options={"tilt_deg": 0.0})
    env.close()
    assert result.status == "ok", result.reason
    assert result.series.time[-1] == pytest.approx(10.0, abs=0.01)
    assert getattr(agent, "failure_count", 0) == 0
    metrics = result.metrics
    position, force, peak = _UR3_BOUNDS[controller]
    assert metrics.break_pct == 0.0
    assert metrics.position_mae_mm <= position
    assert metrics.force_mae_n <= force
    assert metrics.force_max_n <= peak
