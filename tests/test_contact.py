"""Contact models: static stiffness, sliding friction and force dynamics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from contact_probe import Probe
from fbmpc_gym.envs.perturbations import tip_contact_force
from fbmpc_gym.envs.scene import ContactParams, build_scene
from fbmpc_gym.robot import load_robot

CONTACTS = ["viscoelastic", "mujoco_soft"]


@pytest.mark.parametrize("contact", CONTACTS)
@pytest.mark.parametrize("tilt_deg", [0.0, 6.0])
def test_static_stiffness(contact: str, tilt_deg: float) -> None:
    """Penetration under a known push: K within ±10 % of 1e4 N/m (absolute and slope)."""
    probe = Probe(contact, tilt_deg)
    forces, depths = [], []
    for push in (20.0, 50.0):
        probe.push = push
        probe.step(3000)
        f, x = [], []
        for _ in range(1000):
            probe.step()
            f.append(probe.normal @ tip_contact_force(probe.scene, probe.data))
            x.append(probe.penetration())
        forces.append(np.mean(f))
        depths.append(np.mean(x))
        assert forces[-1] == pytest.approx(push, rel=0.02)  # the push is the normal force
        assert forces[-1] / depths[-1] == pytest.approx(1e4, rel=0.10)
    slope = (forces[1] - forces[0]) / (depths[1] - depths[0])
    assert slope == pytest.approx(1e4, rel=0.10)


@pytest.mark.parametrize("contact", CONTACTS)
def test_sliding_friction(contact: str) -> None:
    """Dragging the tool at 5 cm/s while pushing 30 N: |f_t| / f_n = 0.5 ± 0.05."""
    probe = Probe(contact, 0.0)
    probe.push = 30.0
    probe.step(600)
    probe.velocity = 0.05 * np.array([0.6, 0.8, 0.0])
    probe.time = 0.0
    probe.step(600)
    tangential, normal = [], []
    for _ in range(1500):
        probe.step()
        f = tip_contact_force(probe.scene, probe.data)
        fn = probe.normal @ f
        normal.append(fn)
        tangential.append(np.linalg.norm(f - fn * probe.normal))
    mu = np.sum(tangential) / np.sum(normal)
    assert mu == pytest.approx(0.5, abs=0.05)
    assert np.median(np.array(tangential) / np.maximum(normal, 1e-9)) == pytest.approx(0.5, abs=0.05)


def _torque_step_response(contact: str) -> tuple[float, float, float]:
    """Contact-force change after 1, 2 and 40 sim steps (20 ms) of a 20 N joint-torque step."""
    probe = Probe(contact, 0.0)
    probe.push = 30.0
    probe.step(3000)
    m, d = probe.model, probe.data
    nq = probe.robot.nq
    f0 = probe.normal @ tip_contact_force(probe.scene, d)
    jp = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, None, probe.scene.contact_site)
    d.ctrl[:nq] = jp[:, :nq].T @ (-20.0 * probe.normal)  # the commanded-torque step
    changes = []
    for _ in range(40):
        probe.step()
        changes.append(probe.normal @ tip_contact_force(probe.scene, d) - f0)
    return changes[0], changes[1], changes[-1]


def test_default_contact_has_force_dynamics() -> None:
    """Viscoelastic: < 20 % of the 20 ms force change within the first simulation step."""
    first, second, after_20ms = _torque_step_response("viscoelastic")
    assert after_20ms > 3.0
    assert abs(first) < 0.2 * after_20ms  # force of the first step (torque already applied)
    assert abs(second) < 0.2 * after_20ms  # force at the end of the first step


def test_native_soft_contact_is_feedthrough() -> None:
    """The contrast the paper relies on: native soft contact passes most of the step at once."""
    first, _, after_20ms = _torque_step_response("mujoco_soft")
    assert first > 0.5 * after_20ms


def test_soft_solref_from_model() -> None:
    """mujoco_soft: solref = -(K, B)·(1 − d)·invweight0(tool), computed from the model."""
    scene = build_scene(load_robot(), "mujoco_soft")
    inv = scene.model.body_invweight0[scene.tool_body, 0]
    k, b = scene.soft_solref
    assert k == pytest.approx(-1e4 * 0.1 * inv)
    assert b == pytest.approx(-1e2 * 0.1 * inv)
    np.testing.assert_allclose(scene.model.geom_solref[scene.tip_geom], scene.soft_solref)


def test_compliant_tip_keeps_tool_inertia() -> None:
    """At zero deflection the tool + ball have the robot file's mass and centre of mass."""
    robot = load_robot()
    rigid = robot.mujoco_model()
    scene = build_scene(robot, "viscoelastic")
    tool = rigid.body("tool").id
    assert scene.tool_mass == pytest.approx(rigid.body_subtreemass[tool])
    d_rigid, d_soft = mujoco.MjData(rigid), mujoco.MjData(scene.model)
    d_rigid.qpos[:] = robot.q0
    d_soft.qpos[: robot.nq] = robot.q0
    mujoco.mj_forward(rigid, d_rigid)
    mujoco.mj_forward(scene.model, d_soft)
    np.testing.assert_allclose(
        d_soft.subtree_com[scene.tool_body], d_rigid.subtree_com[tool], atol=1e-12
    )
    np.testing.assert_allclose(d_soft.qfrc_bias[: robot.nq], d_rigid.qfrc_bias, atol=1e-9)


@pytest.mark.parametrize(
    "kwargs, word",
    [({"stiffness": -1.0}, "stiffness"), ({"friction": 3.0}, "friction"),
     ({"native_timeconst": 0.001}, "native_timeconst"), ({"soft_impedance": 1.0}, "soft_impedance")],
)
def test_contact_params_errors(kwargs, word) -> None:
    with pytest.raises(ValueError, match=word):
        ContactParams(**kwargs)


def test_unknown_contact_model() -> None:
    with pytest.raises(ValueError, match="contact"):
        build_scene(load_robot(), "rigid")


def test_a_table_stiffer_than_the_tip_can_simulate_is_refused_by_name() -> None:
    """Past the series limit the foam spring diverges (K = 2e4 N/m left the table at the 4th
    step, 3e4 read 3258 N before any contact): the env names the allowed range instead."""
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"contact_stiffness must be < 1\.589e\+04 N/m .*got 20000\.0"):
        gym.make("fbmpc_gym/IiwaPolishing-v0", contact_stiffness=2e4)
    env = gym.make("fbmpc_gym/IiwaPolishing-v0", contact_stiffness=1.5e4)
    env.reset(seed=0)
    for _ in range(50):  # the reach, tool in the air: no force, no termination
        _, _, terminated, _, info = env.step(np.zeros(env.action_space.shape))
        assert not terminated and info["contact_force_normal"] == 0.0
    env.close()
