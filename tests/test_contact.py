"""Contact models: static stiffness, sliding friction and force dynamics."""

from __future__ import annotations

import pathlib
import sys

import mujoco
import numpy as np
import pytest

from contact_probe import Probe
from fbmpc_gym.envs.plant import tip_contact_force
from fbmpc_gym.envs.scene import TIP_VERSIONS, ContactParams, build_scene
from fbmpc_gym.robots.iiwa import load_iiwa

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import contact_lift  # noqa: E402  (the tip rig)

CONTACTS = ["viscoelastic", "mujoco_soft"]


V1 = ContactParams(**TIP_VERSIONS[1])
"""The env v1's compliant tip."""


def _stiffness(contact: str, tilt_deg: float, params: ContactParams | None = None) -> tuple[float, float]:
    """The static stiffness (N/m) at 50 N and its slope between 20 and 50 N (asserting that
    the push is the normal force)."""
    probe = Probe(contact, tilt_deg, params)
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
    return forces[1] / depths[1], (forces[1] - forces[0]) / (depths[1] - depths[0])


@pytest.mark.parametrize("contact", CONTACTS)
@pytest.mark.parametrize("tilt_deg", [0.0, 6.0])
def test_static_stiffness(contact: str, tilt_deg: float) -> None:
    """Penetration under a known push: K within ±10 % of 1e4 N/m (absolute and slope)."""
    absolute, slope = _stiffness(contact, tilt_deg)
    assert absolute == pytest.approx(1e4, rel=0.10)
    assert slope == pytest.approx(1e4, rel=0.10)


@pytest.mark.parametrize("tilt_deg", [0.0, 6.0])
def test_v1_tip_has_the_stated_stiffness_and_v0_the_d2_short_one(tilt_deg: float) -> None:
    """v1 sizes the foam from the native contact's actual stiffness: K = 1e4 N/m within 2 %
    (measured 1.0017e4 / 1.0066e4 at 0° / 6°); v0's formula, d² off, leaves 9.50e3-9.55e3."""
    absolute, slope = _stiffness("viscoelastic", tilt_deg, V1)
    assert absolute == pytest.approx(1e4, rel=0.02) and slope == pytest.approx(1e4, rel=0.02)
    absolute, slope = _stiffness("viscoelastic", tilt_deg)
    assert 9.4e3 < absolute < 9.6e3 and 9.4e3 < slope < 9.6e3


def _drag(probe: Probe) -> tuple[np.ndarray, np.ndarray]:
    """Push ``probe`` down with 30 N, then drag it at 5 cm/s: the tangential and normal contact
    force (N) over 1500 probe steps, after 600 steps at that speed."""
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
    return np.array(tangential), np.array(normal)


@pytest.mark.parametrize("contact", CONTACTS)
def test_sliding_friction(contact: str) -> None:
    """Dragging the tool at 5 cm/s while pushing 30 N: |f_t| / f_n = 0.5 ± 0.05."""
    tangential, normal = _drag(Probe(contact, 0.0))
    mu = np.sum(tangential) / np.sum(normal)
    assert mu == pytest.approx(0.5, abs=0.05)
    assert np.median(np.array(tangential) / np.maximum(normal, 1e-9)) == pytest.approx(0.5, abs=0.05)


def _torque_step_response(contact: str, params: ContactParams | None = None) -> tuple[float, float, float]:
    """Contact-force change after 1, 2 and 40 sim steps (20 ms) of a 20 N joint-torque step."""
    probe = Probe(contact, 0.0, params)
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


LOW_LIFT = ContactParams(native_impedance=0.5)
"""The compliant tip with the native contact that lifts less while sliding (v0's stiffness)."""


def _slide(params: ContactParams | None, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Normal forces (N) and native penetrations (m) over 0.2 s of sliding along +x at
    ``speed`` (m/s) with a 50 N push, after 0.1 s to pick up the speed."""
    probe = Probe("viscoelastic", 0.0, params)
    probe.push = 50.0
    probe.step(1000)
    probe.target = probe.data.site_xpos[probe.scene.contact_site].copy()
    probe.velocity = np.array([speed, 0.0, 0.0])
    probe.time = 0.0
    probe.step(200)
    forces, depths = [], []
    for _ in range(400):
        probe.step()
        forces.append(probe.normal @ tip_contact_force(probe.scene, probe.data))
        depths.append(probe.native_penetration())
    return np.array(forces), np.array(depths)


@pytest.mark.parametrize("params", [None, LOW_LIFT], ids=["default", "native_impedance=0.5"])
def test_sliding_lifts_the_native_contact_by_twice_its_timeconst_times_mu_v(params) -> None:
    """MuJoCo's convex contact settles a sliding ball higher by about 2·timeconst·μ·v (a
    Coulomb contact would not move): at 0.1 m/s 0.79 mm of the default's 2.79 mm static
    native penetration (8 ms), 0.30 mm with native_impedance 0.5 (2.53 ms), within ±25 %."""
    params = params or ContactParams()
    timeconst, _ = params.native_solref()
    _, resting = _slide(params, 0.0)
    _, sliding = _slide(params, 0.1)
    assert np.mean(resting) == pytest.approx(2.79e-3, rel=0.03)  # the same static stiffness
    lift = np.mean(resting) - np.mean(sliding)
    assert lift == pytest.approx(2.0 * timeconst * params.friction * 0.1, rel=0.25)


def test_the_default_tip_hops_at_the_fast_circles_speed_and_the_low_lift_one_does_not() -> None:
    """At 0.42 m/s (the 6 rad/s circle) the default's lift exceeds its static native
    penetration and the ball leaves the table (1.2 % zero-force samples, measured); with
    native_impedance 0.5 it stays on (lowest force 17.9 N)."""
    default, _ = _slide(None, 0.42)
    low_lift, _ = _slide(LOW_LIFT, 0.42)
    assert np.mean(default <= 1e-3) > 0.0
    assert np.min(low_lift) > 5.0


def test_the_low_lift_tip_keeps_friction_and_force_dynamics() -> None:
    """native_impedance 0.5: the same sliding friction (0.5 ± 0.05 at 5 cm/s, 30 N) and
    still < 20 % of a torque step's 20 ms force change in the first step."""
    tangential, normal = _drag(Probe("viscoelastic", 0.0, LOW_LIFT))
    assert np.sum(tangential) / np.sum(normal) == pytest.approx(0.5, abs=0.05)
    first, second, after_20ms = _torque_step_response("viscoelastic", LOW_LIFT)
    assert after_20ms > 3.0
    assert abs(first) < 0.2 * after_20ms and abs(second) < 0.2 * after_20ms


def test_low_lift_native_contact_values() -> None:
    """native_impedance d: solimp d, time constant 8 ms·sqrt(0.05/(1 − d)), the same foam
    spring as the default; None leaves the default's (0.95, 8 ms)."""
    robot = load_iiwa()
    default, low = build_scene(robot), build_scene(robot, params=LOW_LIFT)
    assert tuple(default.model.geom_solimp[default.tip_geom, :2]) == (0.95, 0.95)
    assert tuple(default.model.geom_solref[default.tip_geom]) == (0.008, 1.0)
    np.testing.assert_allclose(low.model.geom_solimp[low.tip_geom, :2], [0.5, 0.5])
    np.testing.assert_allclose(low.model.geom_solref[low.tip_geom], [0.008 * np.sqrt(0.1), 1.0])
    assert low.slide_stiffness == default.slide_stiffness


def test_native_soft_contact_is_feedthrough() -> None:
    """The contrast the paper relies on: native soft contact passes most of the step at once."""
    first, _, after_20ms = _torque_step_response("mujoco_soft")
    assert first > 0.5 * after_20ms


def test_soft_solref_from_model() -> None:
    """mujoco_soft: solref = -(K, B)·(1 − d)·invweight0(tool), computed from the model."""
    scene = build_scene(load_iiwa(), "mujoco_soft")
    inv = scene.model.body_invweight0[scene.tool_body, 0]
    k, b = scene.soft_solref
    assert k == pytest.approx(-1e4 * 0.1 * inv)
    assert b == pytest.approx(-1e2 * 0.1 * inv)
    np.testing.assert_allclose(scene.model.geom_solref[scene.tip_geom], scene.soft_solref)


def test_compliant_tip_keeps_tool_inertia() -> None:
    """At zero deflection the tool + ball have the robot file's mass and centre of mass."""
    robot = load_iiwa()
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
     ({"native_timeconst": 0.001}, "native_timeconst"), ({"soft_impedance": 1.0}, "soft_impedance"),
     ({"native_impedance": 0.96}, r"native_impedance must be None or a number in \[0\.2, 0\.95\]"),
     ({"native_impedance": 0.1}, "native_impedance"),
     ({"native_impedance": 0.5, "native_timeconst": 0.004}, r"native time constant of 0\.001265 s")],
)
def test_contact_params_errors(kwargs, word) -> None:
    with pytest.raises(ValueError, match=word):
        ContactParams(**kwargs)


def test_native_impedance_needs_the_compliant_tip_and_is_named_as_the_env_argument() -> None:
    import gymnasium as gym

    with pytest.raises(ValueError, match="native_impedance needs the 'viscoelastic' contact"):
        build_scene(load_iiwa(), "mujoco_soft", LOW_LIFT)
    with pytest.raises(ValueError, match=r"^contact_native_impedance must be None or a number"):
        gym.make("fbmpc_gym/IiwaPolishing-v0", contact_native_impedance=1.0)
    with pytest.raises(ValueError, match=r"^contact_native_impedance needs the 'viscoelastic'"):
        gym.make("fbmpc_gym/IiwaPolishing-v0", contact="mujoco_soft", contact_native_impedance=0.5)


def test_unknown_contact_model() -> None:
    with pytest.raises(ValueError, match="contact"):
        build_scene(load_iiwa(), "rigid")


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


def test_v1_tip_keeps_friction_and_force_dynamics_on_the_arm() -> None:
    """v1: sliding friction 0.50 ± 0.01 (5 cm/s, 30 N), and of a torque step's 20 ms force
    change under 1 % in the first and the second step (v0: 0.0 % and 0.7 %; v1 0.0 % and
    1.0 %)."""
    tangential, normal = _drag(Probe("viscoelastic", 0.0, V1))
    assert np.sum(tangential) / np.sum(normal) == pytest.approx(0.5, abs=0.01)
    for params in (None, V1):
        first, second, after_20ms = _torque_step_response("viscoelastic", params)
        assert after_20ms > 3.0
        assert abs(first) < 0.01 * after_20ms and abs(second) < 0.01 * after_20ms


def test_v1_tip_stays_on_at_the_fast_circles_speed_on_the_arm() -> None:
    """On the arm at 0.42 m/s and 50 N, v1's ball stays on the table (lowest force 18.6 N,
    measured); v0's hops (tested above)."""
    forces, _ = _slide(V1, 0.42)
    assert np.min(forces) > 5.0


@pytest.fixture(scope="module")
def rigs() -> dict[str, mujoco.MjModel]:
    """The tip rig (benchmarks/contact_lift.py: no arm, a carriage pushed down with 50 N and
    dragged at a set speed) with v0's and v1's tip."""
    return {"v0": contact_lift.tip_rig(ContactParams()), "v1": contact_lift.tip_rig(V1)}


def test_rig_lift_v1_lifts_five_times_less_than_v0(rigs) -> None:
    """The rig at 0.1 m/s: v0's native contact settles 0.731 mm higher than at rest, v1's
    0.145 mm (measured; about 2·timeconst·μ·v: 0.80 and 0.21 mm); both rest 2.749 mm deep."""
    lifts = {}
    for name, model in rigs.items():
        rest = contact_lift.slide(model, 0.0)["native_penetration_mm"]
        assert rest == pytest.approx(2.749, abs=0.01)
        lifts[name] = rest - contact_lift.slide(model, 0.1)["native_penetration_mm"]
    assert lifts["v0"] == pytest.approx(0.731, rel=0.05)
    assert lifts["v1"] == pytest.approx(0.145, rel=0.10)


@pytest.mark.parametrize("version, stays, hops", [("v0", 0.3, 0.36), ("v1", 1.3, 1.4)])
def test_rig_hop_onset(rigs, version: str, stays: float, hops: float) -> None:
    """The rig at 50 N: v0's ball slides on at 0.3 m/s and hops at 0.36 m/s (force std > 5 N,
    zero-force samples); v1's slides on at 1.0 and 1.3 m/s (constant 50 N) and hops at 1.4."""
    for speed in (stays, 1.0) if version == "v1" else (stays,):
        run = contact_lift.slide(rigs[version], speed)
        assert run["force_std_n"] < 0.5 and run["zero_force_pct"] == 0.0, speed
    run = contact_lift.slide(rigs[version], hops)
    assert run["force_std_n"] > 5.0 and run["zero_force_pct"] > 0.0


def test_rig_static_stiffness_friction_and_feedthrough(rigs) -> None:
    """The rig without the arm: K 9.51e3 (v0) and 1.002e4 N/m (v1) at 50 N; friction 0.500
    at 5 cm/s and 30 N; a 20 N push step reaches the force by 0 % in the first step and by
    1.0 % (v0) and 1.5 % (v1) in the second."""
    stiffness = {k: contact_lift.static_stiffness(m)["K"] for k, m in rigs.items()}
    assert stiffness["v0"] == pytest.approx(9.51e3, rel=0.005)
    assert stiffness["v1"] == pytest.approx(1e4, rel=0.02)
    for model in rigs.values():
        assert contact_lift.slide(model, 0.05, 30.0)["friction"] == pytest.approx(0.5, abs=0.01)
        step = contact_lift.feedthrough(model)
        assert abs(step["first_step_pct"]) < 0.5 and step["second_step_pct"] < 2.0


def test_the_env_versions_build_their_tips() -> None:
    """-v1 builds v1's tip (native impedance 0.3, the exact foam sizing); -v0 the first one;
    contact_native_impedance overrides the version's (0.95 gives v0's native contact) and
    mujoco_soft takes none of it."""
    import gymnasium as gym

    import fbmpc_gym

    def params(env_id: str, **kwargs) -> ContactParams:
        env = gym.make(env_id, **kwargs)
        out = env.unwrapped.scene.params
        env.close()
        return out

    assert params(fbmpc_gym.ENV_ID) == V1 and params(fbmpc_gym.GENERIC_ENV_ID) == V1
    assert params(fbmpc_gym.ENV_ID_V0) == ContactParams() == params(fbmpc_gym.GENERIC_ENV_ID_V0)
    other = params(fbmpc_gym.ENV_ID, contact_native_impedance=0.95)
    assert other.native_solref() == ContactParams().native_solref() and other.exact_native_stiffness
    assert params(fbmpc_gym.ENV_ID, contact="mujoco_soft") == ContactParams()
    with pytest.raises(ValueError, match=r"version must be one of \(0, 1\), got 2"):
        gym.make(fbmpc_gym.ENV_ID_V0, version=2)
