"""MuJoCo and Pinocchio describe the same robot: M(q), h(q, dq), contact-frame pose and Jacobian."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym.robots.iiwa import CONTACT_FRAME, load_iiwa, remove_rigid_part

N_STATES = 100
TOL = 1e-8


def _random_states(robot, rng: np.random.Generator, n: int):
    model = robot.mujoco_model()
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    for _ in range(n):
        yield rng.uniform(lo, hi), rng.uniform(-2.0, 2.0, size=robot.nq)


@pytest.mark.parametrize("variant", ["drake", "reference"])
@pytest.mark.parametrize("locked", [("A7",), ()])
def test_mujoco_matches_pinocchio(variant: str, locked: tuple[str, ...]) -> None:
    robot = load_iiwa(variant=variant, locked_joints=locked)
    assert robot.nq == 7 - len(locked)
    m = robot.mujoco_model()
    d = mujoco.MjData(m)
    pm = robot.pinocchio_model()
    pd = pm.createData()
    assert pm.nq == robot.nq == m.nq
    frame = pm.getFrameId(CONTACT_FRAME)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, CONTACT_FRAME)
    damping = m.dof_damping.copy()
    np.testing.assert_allclose(pm.damping, damping)
    M_mj = np.zeros((m.nv, m.nv))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    rng = np.random.default_rng(1)
    for q, dq in _random_states(robot, rng, N_STATES):
        d.qpos[:] = q
        d.qvel[:] = dq
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M_mj)
        M_pin = pin.crba(pm, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(M_mj, M_pin, atol=TOL, rtol=0)
        # MuJoCo's bias excludes the passive damping force; Pinocchio's rnea ignores damping.
        h_mj = d.qfrc_bias - d.qfrc_passive
        h_pin = pin.rnea(pm, pd, q, dq, np.zeros(robot.nq)) + damping * dq
        np.testing.assert_allclose(h_mj, h_pin, atol=TOL, rtol=0)
        pin.framesForwardKinematics(pm, pd, q)
        placement = pd.oMf[frame]
        np.testing.assert_allclose(d.site_xpos[site], placement.translation, atol=TOL, rtol=0)
        np.testing.assert_allclose(
            d.site_xmat[site].reshape(3, 3), placement.rotation, atol=TOL, rtol=0
        )
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = pin.computeFrameJacobian(pm, pd, q, frame, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jp, J[:3], atol=TOL, rtol=0)
        np.testing.assert_allclose(jr, J[3:], atol=TOL, rtol=0)


def test_robot_limits_and_q0() -> None:
    robot = load_iiwa()
    assert robot.joint_names == ("A1", "A2", "A3", "A4", "A5", "A6")
    np.testing.assert_allclose(robot.torque_limits, [320, 320, 176, 176, 110, 40])
    np.testing.assert_allclose(robot.q0, [0.0, np.pi / 3, 0.0, -1.13446, 0.2, np.pi / 4])
    full = load_iiwa(locked_joints=())
    assert full.nq == 7 and full.torque_limits[-1] == 40


def test_reference_variant_is_lighter() -> None:
    heavy = mujoco.MjData(m_heavy := load_iiwa("drake").mujoco_model())
    light = mujoco.MjData(m_light := load_iiwa("reference").mujoco_model())
    links = slice(2, 9)  # iiwa_link_1..7 (body 0 is the world, 1 the base)
    assert m_light.body_mass[links].sum() < 0.85 * m_heavy.body_mass[links].sum()
    del heavy, light


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        ({"variant": "kuka"}, ValueError, "variant"),
        ({"locked_joints": ("A9",)}, ValueError, "locked_joints"),
        ({"locked_joints": "A7"}, TypeError, "locked_joints"),
        ({"locked_joints": ("A7", "A7")}, ValueError, "locked_joints"),
        ({"locked_joints": ("A1", "A2", "A3", "A4", "A5", "A6", "A7")}, ValueError, "locked_joints"),
    ],
)
def test_load_robot_errors(kwargs, exc, words) -> None:
    with pytest.raises(exc, match=words):
        load_iiwa(**kwargs)


def test_remove_rigid_part_is_the_inverse_of_adding_the_part() -> None:
    """The remainder plus the part, added by Pinocchio's own inertia sum (the oracle), is the
    body again, for an off-centre part with a full (non-diagonal) inertia."""
    rng = np.random.default_rng(3)

    def random_inertia(mass: float) -> pin.Inertia:
        a = rng.normal(size=(3, 3))
        return pin.Inertia(mass, rng.normal(scale=0.1, size=3), a @ a.T * 1e-3 + 1e-3 * np.eye(3))

    body, part = random_inertia(2.5), random_inertia(0.4)
    whole = body + part
    mass, com, inertia = remove_rigid_part(whole.mass, whole.lever, whole.inertia,
                                           part.mass, part.lever, part.inertia)
    np.testing.assert_allclose(mass, body.mass, rtol=1e-14)
    np.testing.assert_allclose(com, body.lever, atol=1e-14)
    np.testing.assert_allclose(inertia, body.inertia, atol=1e-14)
    # the remainder is a physical inertia: symmetric, positive definite
    assert np.all(np.linalg.eigvalsh(inertia) > 0)
