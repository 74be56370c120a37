"""The robot registry: every arm's MuJoCo and Pinocchio models agree, its start pose is valid,
it has the torque for the polishing circle, and bad names or a missing package are explained."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import math
import os

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym import robots
from fbmpc_gym.envs.scene import ContactParams
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.robots.iiwa import CONTACT_FRAME, FT_SENSOR_SITE, TIP_GEOM, TIP_RADIUS_M, TOOL_BODY
from fbmpc_gym.robots.iiwa import Robot as IiwaRobot
from fbmpc_gym.robots import (
    ERD_ARMATURE_KGM2,
    ROBOTS,
    TOOL_DOWN_ROTATION,
    RobotDataError,
    UrdfArm,
    UrdfRobot,
    load_robot,
    register_robot,
)
from robot_diagnostics import circle_loads, model_agreement

URDF_ARMS = ("panda", "ur3", "ur5", "ur10", "xarm7", "z1")
N_STATES = 100
TOL = 1e-10
AGREEMENT: dict[str, dict[str, float]] = {}


def _random_states(model: mujoco.MjModel, rng: np.random.Generator, n: int):
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    for _ in range(n):
        yield rng.uniform(lo, hi), rng.uniform(-2.0, 2.0, size=model.nv)


def test_entries_pickle() -> None:
    import pickle

    robot = load_robot("ur5")
    again = pickle.loads(pickle.dumps(robot))
    assert again.urdf == robot.urdf and again.entry == robot.entry


def test_registry_names() -> None:
    assert set(URDF_ARMS) | {"iiwa14"} <= set(ROBOTS)
    assert isinstance(load_robot(), IiwaRobot)
    iiwa = load_robot("iiwa14", locked_joints=())
    assert iiwa.nq == 7 and iiwa.variant == "drake"


@pytest.mark.parametrize("name", URDF_ARMS)
def test_mujoco_matches_pinocchio(name: str) -> None:
    robot = load_robot(name)
    assert isinstance(robot, UrdfRobot)
    m = robot.mujoco_model()
    d = mujoco.MjData(m)
    pm = robot.pinocchio_model()
    pd = pm.createData()
    assert m.nq == m.nv == pm.nq == pm.nv == robot.nq
    assert tuple(m.joint(i).name for i in range(m.njnt)) == robot.joint_names
    assert tuple(m.actuator(i).name for i in range(m.nu)) == robot.joint_names
    np.testing.assert_array_equal(m.actuator_ctrlrange[:, 1], robot.torque_limits)
    np.testing.assert_array_equal(m.jnt_range[:, 0], pm.lowerPositionLimit)
    np.testing.assert_array_equal(m.jnt_range[:, 1], pm.upperPositionLimit)
    np.testing.assert_array_equal(m.dof_damping, pm.damping)
    np.testing.assert_array_equal(m.dof_frictionloss, pm.friction)
    # the reflected rotor inertia the URDFs lack, the same in both models
    np.testing.assert_array_equal(m.dof_armature, pm.armature)
    np.testing.assert_array_equal(m.dof_armature, ERD_ARMATURE_KGM2)
    assert math.isclose(m.body_subtreemass[0], sum(i.mass for i in pm.inertias), rel_tol=1e-14)
    tool = m.body(TOOL_BODY).id
    assert m.body_mass[tool] == pytest.approx(0.3, abs=1e-15)
    frame = pm.getFrameId(CONTACT_FRAME)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, CONTACT_FRAME)
    assert m.site_bodyid[site] == tool
    M_mj = np.zeros((m.nv, m.nv))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    worst = dict.fromkeys(("M", "h", "pos", "rot", "J"), 0.0)
    rng = np.random.default_rng(12)
    for q, dq in _random_states(m, rng, N_STATES):
        d.qpos[:], d.qvel[:] = q, dq
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M_mj)
        M_pin = pin.crba(pm, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        # MuJoCo's bias excludes the passive damping force; Pinocchio's RNEA ignores damping.
        h_mj = d.qfrc_bias - d.qfrc_passive
        h_pin = pin.rnea(pm, pd, q, dq, np.zeros(pm.nv)) + pm.damping * dq
        pin.framesForwardKinematics(pm, pd, q)
        placement = pd.oMf[frame]
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = pin.computeFrameJacobian(pm, pd, q, frame, pin.LOCAL_WORLD_ALIGNED)
        for key, err in (
            ("M", M_mj - M_pin), ("h", h_mj - h_pin),
            ("pos", d.site_xpos[site] - placement.translation),
            ("rot", d.site_xmat[site].reshape(3, 3) - placement.rotation),
            ("J", np.vstack([jp, jr]) - J),
        ):
            worst[key] = max(worst[key], float(np.abs(err).max()))
    AGREEMENT[name] = worst
    print(f"\n{name}: max |MuJoCo - Pinocchio| over {N_STATES} states: "
          + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    assert max(worst.values()) < TOL, worst


def test_model_agreement_reports_a_wrong_mass() -> None:
    """The users' check: about 1e-14 on a good arm, the error of a 0.1 kg slip otherwise."""
    robot = load_robot("ur10")
    good = model_agreement(robot, n_states=20)
    assert max(good.values()) < TOL

    class Heavier:
        def __getattr__(self, name):
            return getattr(robot, name)

        def pinocchio_model(self):
            model = robot.pinocchio_model()
            joint = model.getJointId("wrist_3_joint")
            old = model.inertias[joint]
            model.inertias[joint] = pin.Inertia(old.mass + 0.1, old.lever, old.inertia)
            return model

    bad = model_agreement(Heavier(), n_states=20)
    assert bad["h"] > 1e-3 and bad["M"] > 1e-4
    assert bad["pos"] < TOL  # kinematics untouched


@pytest.mark.parametrize("name", URDF_ARMS)
def test_tool_matches_the_iiwa(name: str) -> None:
    """Same tool on every arm: F/T site at the mount, ball tip and contact site on the tool."""
    iiwa = load_robot("iiwa14").mujoco_model()
    arm = load_robot(name).mujoco_model()
    iiwa_tool, arm_tool = iiwa.body(TOOL_BODY).id, arm.body(TOOL_BODY).id
    for kind, item in ((mujoco.mjtObj.mjOBJ_SITE, CONTACT_FRAME),
                       (mujoco.mjtObj.mjOBJ_SITE, FT_SENSOR_SITE),
                       (mujoco.mjtObj.mjOBJ_GEOM, TIP_GEOM)):
        ids = [mujoco.mj_name2id(m, kind, item) for m in (iiwa, arm)]
        assert min(ids) >= 0, item
        if kind == mujoco.mjtObj.mjOBJ_SITE:
            np.testing.assert_array_equal(iiwa.site_pos[ids[0]], arm.site_pos[ids[1]])
            assert arm.site_bodyid[ids[1]] == arm_tool
        else:
            np.testing.assert_array_equal(iiwa.geom_size[ids[0]], arm.geom_size[ids[1]])
            np.testing.assert_array_equal(iiwa.geom_friction[ids[0]], arm.geom_friction[ids[1]])
            assert arm.geom_bodyid[ids[1]] == arm_tool
            assert arm.geom_size[ids[1], 0] == TIP_RADIUS_M
    assert [arm.sensor(i).name for i in range(arm.nsensor)] == ["ft_force", "ft_torque"]
    assert all(arm.sensor_objid[i] == arm.site(FT_SENSOR_SITE).id for i in range(2))
    np.testing.assert_array_equal(iiwa.body_ipos[iiwa_tool], arm.body_ipos[arm_tool])
    np.testing.assert_array_equal(iiwa.body_inertia[iiwa_tool], arm.body_inertia[arm_tool])
    # The arm's own geoms collide with the scene, never with each other.
    own = arm.geom_bodyid != arm_tool
    assert np.all(arm.geom_contype[own] == 2) and np.all(arm.geom_conaffinity[own] == 0)


@pytest.mark.parametrize("name", URDF_ARMS)
def test_initial_pose_above_the_table(name: str) -> None:
    robot = load_robot(name)
    pm = robot.pinocchio_model()
    q0 = robot.q0
    assert np.all(q0 > pm.lowerPositionLimit) and np.all(q0 < pm.upperPositionLimit)
    pd = pm.createData()
    pin.framesForwardKinematics(pm, pd, q0)
    placement = pd.oMf[pm.getFrameId(CONTACT_FRAME)]
    task = PolishingTask(table_point=tuple(robot.table_point))
    above = task.contact_target + np.array([0.0, 0.0, robot.entry.start_height])
    np.testing.assert_allclose(placement.translation, above, atol=1e-9)
    np.testing.assert_allclose(placement.rotation, TOOL_DOWN_ROTATION, atol=1e-9)
    assert placement.translation[2] - robot.table_point[2] > 0.1


@pytest.mark.parametrize("name", ("iiwa14", *URDF_ARMS))
def test_circle_torque_ratio_below_one(name: str) -> None:
    """(g + Jᵀf)/τ_max at 50 N down and 25 N of friction along the circle, worst joint."""
    robot = load_robot(name)
    task = PolishingTask(table_point=tuple(ROBOTS[name].table_point))
    friction = ContactParams().friction * task.force_target
    assert friction == 25.0
    loads = circle_loads(robot, task.circle_center, task.circle_radius, task.force_target,
                         friction, task.circle_angular_speed)
    print(f"\n| {name} | {task.circle_center[0]:.2f} m | {loads.static_ratio:.2f} "
          f"({loads.worst_joint}) | with motion {loads.dynamic_ratio:.2f} | "
          f"limit margin {loads.limit_margin:.2f} rad |")
    assert loads.static_ratio < 1.0 and loads.dynamic_ratio < 1.0
    assert loads.limit_margin > 0.3
    # The path is continuous (one IK branch all around).
    assert np.abs(np.diff(loads.path, axis=0)).max() < 0.2


def test_circle_loads_scale_with_force() -> None:
    """Zero contact force leaves gravity alone: a smaller ratio than 50 N + friction."""
    robot = load_robot("ur3")
    task = PolishingTask(table_point=tuple(robot.table_point))
    pushed = circle_loads(robot, task.circle_center, 0.07, 50.0, 25.0, 3.0, n_points=12)
    free = circle_loads(robot, task.circle_center, 0.07, 0.0, 0.0, 3.0, n_points=12)
    assert free.static_ratio < 0.5 * pushed.static_ratio


def test_ur3_datasheet_limits_and_ur5_wrists() -> None:
    ur3 = load_robot("ur3")
    np.testing.assert_array_equal(ur3.torque_limits, [56, 56, 28, 12, 12, 12])
    assert ur3.joint_names[0] == "shoulder_pan_joint"
    ur5 = load_robot("ur5").pinocchio_model()
    wrist = ur5.inertias[ur5.getJointId("wrist_2_joint")]
    assert wrist.mass == pytest.approx(1.219)
    assert np.diag(wrist.inertia).max() < 0.003  # the file's 0.22 kg·m² is a 0.6 m cylinder


@pytest.mark.parametrize("name", ("xarm7", "z1"))
def test_damping_kept_frictionloss_zeroed(name: str) -> None:
    m = load_robot(name).mujoco_model()
    assert np.all(m.dof_damping >= 1.0)
    np.testing.assert_array_equal(m.dof_frictionloss, 0.0)


def test_drops_hand_and_gripper() -> None:
    panda = load_robot("panda").mujoco_model()
    z1 = load_robot("z1").mujoco_model()
    assert panda.nq == 7 and z1.nq == 6
    for m, gone in ((panda, "panda_hand"), (z1, "gripperStator")):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, gone) == -1
    # z1's tool points along link06's x axis, mounted 0.051 m out.
    z1p = load_robot("z1").pinocchio_model()
    tool = z1p.frames[z1p.getFrameId(TOOL_BODY)]
    np.testing.assert_allclose(tool.placement.rotation[:, 2], [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(tool.placement.translation, [0.051, 0.0, 0.0], atol=1e-15)


def test_prepared_urdf_has_no_package_paths_or_dae() -> None:
    for name in URDF_ARMS:
        urdf = load_robot(name).urdf
        assert "package://" not in urdf and ".dae" not in urdf and "<visual" not in urdf
        assert "transmission" not in urdf and "continuous" not in urdf


def test_unknown_robot_lists_the_choices() -> None:
    with pytest.raises(ValueError, match=r"robot must be one of \[.*'panda'.*'z1'.*\], got 'ur7'"):
        load_robot("ur7")
    with pytest.raises(TypeError, match="variant and locked_joints are for 'iiwa14'"):
        load_robot("panda", variant="drake")


def test_missing_package_names_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.metadata.distribution

    def missing(name: str):
        if name == "example-robot-data":
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    with pytest.raises(RobotDataError, match=r"pip install 'fbmpc-gym\[robots\]' or 'example-robot-data==6\.0\.0'"):
        load_robot("panda")
    assert isinstance(load_robot("iiwa14"), IiwaRobot)  # the iiwa needs no package


def test_package_without_robot_folder(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    class Empty:
        version = "5.0.0"

        @staticmethod
        def locate_file(path: str) -> str:
            return str(tmp_path / path)

    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Empty())
    with pytest.raises(RobotDataError, match=r"5\.0\.0 is installed but has no robot folder"):
        robots.erd_robots_dir()


def _user_entry(tmp_path) -> dict:
    """A user's arm as plain data: the UR5 file copied elsewhere, with a continuous joint."""
    source = os.path.join(robots.erd_robots_dir(), ROBOTS["ur5"].urdf)
    with open(source) as file:
        text = file.read().replace('<joint name="wrist_3_joint" type="revolute">',
                                   '<joint name="wrist_3_joint" type="continuous">')
    path = tmp_path / "my_arm.urdf"
    path.write_text(text)
    entry = dataclasses.asdict(ROBOTS["ur5"])
    entry.update(urdf=str(path), table_point=[0.6, 0.1, 0.02],
                 joint_overrides={"*": {"damping": 0.25}})
    return entry


def test_user_registered_entry_loads(tmp_path) -> None:
    entry = _user_entry(tmp_path)
    try:
        register_robot("my_arm", entry)
        with pytest.raises(ValueError, match="already registered"):
            register_robot("my_arm", entry)
        robot = load_robot("my_arm")
        m, pm = robot.mujoco_model(), robot.pinocchio_model()
        # The continuous joint became revolute ±2π; the damping override reached both models.
        np.testing.assert_array_equal(m.jnt_range[-1], [-2 * np.pi, 2 * np.pi])
        np.testing.assert_array_equal(pm.upperPositionLimit[-1], 2 * np.pi)
        np.testing.assert_array_equal(m.dof_damping, 0.25)
        np.testing.assert_array_equal(pm.damping, 0.25)
        pd = pm.createData()
        pin.framesForwardKinematics(pm, pd, robot.q0)
        np.testing.assert_allclose(pd.oMf[pm.getFrameId(CONTACT_FRAME)].translation,
                                   [0.6, 0.1, 0.02 + TIP_RADIUS_M + 0.1], atol=1e-9)
        d = mujoco.MjData(m)
        d.qpos[:] = robot.q0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.site("contact").xpos,
                                   pd.oMf[pm.getFrameId(CONTACT_FRAME)].translation, atol=1e-12)
    finally:
        ROBOTS.pop("my_arm", None)


@pytest.mark.parametrize(
    "change, exc, words",
    [
        ({"flange": "no_such_link"}, ValueError, "link 'no_such_link' of the entry"),
        ({"drop": ("wrist_3_link",)}, ValueError, "flange 'tool0' lies in a dropped subtree"),
        ({"joint_overrides": {"elbow": {"effort": 1.0}}}, ValueError, r"joints \['elbow'\]"),
        ({"joint_overrides": {"*": {"stiffness": 1.0}}}, ValueError, "allowed: .*'effort'"),
        ({"inertia_overrides": {"world": {"mass": 1.0}}}, ValueError, "has no <inertial>"),
        ({"ik_seed": (0.0, 0.0)}, ValueError, "ik_seed of 'bad' must have 6 entries"),
        ({"table_point": (3.0, 0.0, 0.0)}, RuntimeError, "IK for frame 'contact' did not"),
        ({"tool_axis": (0.0, 0.0, 0.0)}, ValueError, "tool_axis must be a non-zero vector"),
        ({"tool_yaw": 4.0}, ValueError, r"tool_yaw must be a number in \[-pi, pi\]"),
        ({"start_height": -0.1}, ValueError, r"start_height must be a number in \[0, 1\]"),
        ({"urdf": "/no/such.urdf"}, RobotDataError, "urdf file not found"),
        ({"colour": "red"}, TypeError, r"entry has unknown fields \[.colour.\]"),
    ],
)
def test_bad_entries_are_explained(tmp_path, change, exc, words) -> None:
    entry = _user_entry(tmp_path)
    entry.update(change)
    try:
        with pytest.raises(exc, match=words):
            register_robot("bad", entry)
            load_robot("bad")
    finally:
        ROBOTS.pop("bad", None)


def test_malformed_urdf_is_a_value_error_naming_the_file(tmp_path):
    from fbmpc_gym.robots.urdf import UrdfArm, prepare_urdf

    broken = tmp_path / "arm.urdf"
    broken.write_text('<robot name="arm"><link name="base"></robot>')
    entry = UrdfArm(urdf=str(broken), flange="base", table_point=(0.5, 0.0, 0.0), ik_seed=(0.0,))
    with pytest.raises(ValueError, match=rf"^urdf: {broken} is not valid XML \(mismatched tag: line 1"):
        prepare_urdf(entry)
