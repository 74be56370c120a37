"""The hardware effects of the paper's Section VIII (each off by default): gear torque
ripple, a joint-torque sensor with scale and bias, an F/T Butterworth filter, and the contact
stiffness jump of a fully compressed foam."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.envs.plant_config import (
    SIM_DT,
    ActuationConfig,
    SensingConfig,
    TorqueControlConfig,
    butterworth,
)
from fbmpc_gym.envs.plant import PerturbedPlant
import plant_oracle
from pushers import DownPusher

QUIET = dict(torque_pid=False, static_friction=0.0, viscous_friction=0.0,
             actuation_noise_std=0.0, actuation_gain_range=(1.0, 1.0),
             actuation_offset_range=(0.0, 0.0), dq_noise_std=0.0, q_noise_std=0.0)


def _spin(omega: float, **kwargs) -> np.ndarray:
    """The applied torque of A1 alone (the other joints locked; A1 is vertical, so gravity
    does not act on it), spinning at ``omega`` rad/s with no command: the ripple only."""
    env = gym.make(fbmpc_gym.ENV_ID, locked_joints=("A2", "A3", "A4", "A5", "A6", "A7"),
                   state_variant="classical", **QUIET, **kwargs).unwrapped
    env.reset(seed=0)
    env.data.qvel[0] = omega
    env._plant.dq_hist[:] = omega
    torque, speed = [], []
    for _ in range(1000):  # 2 s
        env.data.qvel[0] = omega  # held: the joint damping would slow it down
        _, _, terminated, _, info = env.step(np.zeros(1))
        assert not terminated
        torque.append(info["applied_torque"][0])
        speed.append(env.data.qvel[0])
    assert np.ptp(speed) < 0.05 * omega  # a known, constant joint speed (the ripple within a step)
    return np.array(torque)


@pytest.mark.parametrize("omega", [0.4, 0.8])
def test_ripple_frequency_is_proportional_to_joint_speed(omega: float) -> None:
    torque = _spin(omega, torque_ripple_amplitude=0.5)
    spectrum = np.abs(np.fft.rfft(torque * np.hanning(len(torque))))
    freq = np.fft.rfftfreq(len(torque), 0.002)
    expected = 500.0 * omega / (2 * math.pi)  # the default 500 periods per rad: 32 / 64 Hz
    assert freq[np.argmax(spectrum)] == pytest.approx(expected, abs=1.0)
    assert np.abs(torque).max() == pytest.approx(0.5, abs=0.01)
    # off by default: no torque at all
    assert not _spin(omega).any()


def test_ripple_cycles_per_rad_sets_the_frequency() -> None:
    torque = _spin(0.8, torque_ripple_amplitude=0.5, torque_ripple_cycles_per_rad=200.0)
    spectrum = np.abs(np.fft.rfft(torque * np.hanning(len(torque))))
    freq = np.fft.rfftfreq(len(torque), 0.002)
    assert freq[np.argmax(spectrum)] == pytest.approx(200.0 * 0.8 / (2 * math.pi), abs=1.0)


def _torque_run(**kwargs) -> tuple[np.ndarray, np.ndarray]:
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="torque", **kwargs).unwrapped
    policy = DownPusher(env, seed=2)
    env.reset(seed=5)
    observed, applied = [], []
    for _ in range(600):
        obs, _, terminated, _, info = env.step(policy())
        assert not terminated
        observed.append(obs["tau"])
        applied.append(info["applied_torque"])
    return np.array(observed), np.array(applied)


def test_torque_sensor_scale_and_bias_on_the_observed_torque_only() -> None:
    observed, applied = _torque_run()
    observed_s, applied_s = _torque_run(torque_sensor_scale=1.2, torque_sensor_bias=0.8)
    assert applied_s.tobytes() == applied.tobytes()  # τ applied unchanged, bit for bit
    # τ̂ = 1.2·τ + 0.8 on the sample the sensor reads, then the noise (0 here)
    np.testing.assert_allclose(observed_s, 1.2 * observed + 0.8, rtol=0, atol=1e-12)
    assert np.abs(observed_s - observed).max() > 5.0


_OSCILLATOR = """<mujoco><option timestep="0.0005" gravity="0 0 -9.81"/><worldbody>
<body name="carrier"><joint name="j0" type="hinge" axis="0 0 1"/>
  <geom type="sphere" size="0.01" mass="0.1" contype="0" conaffinity="0"/>
  <body name="slider"><joint name="x" type="slide" axis="1 0 0" stiffness="STIFFNESS"/>
    <geom type="sphere" size="0.02" mass="0.5" contype="0" conaffinity="0"/>
    <body name="tool" pos="0 0 -0.05"><site name="ft"/>
      <geom type="sphere" size="0.02" mass="0.5" contype="0" conaffinity="0"/></body></body>
</body></worldbody><actuator><motor joint="j0"/></actuator>
<sensor><force site="ft"/></sensor></mujoco>"""


def _gain(frequency: float, cutoff: float) -> float:
    """|H| of the F/T filter at ``frequency`` (Hz): a free, undamped mass-spring oscillator
    at that frequency shakes the sensor; the amplitude of the filtered reading over that of
    the raw one (the filter does not act back on the motion, so both see the same force)."""
    stiffness = 1.0 * (2 * math.pi * frequency) ** 2  # slider + tool = 1 kg
    model = mujoco.MjModel.from_xml_string(_OSCILLATOR.replace("STIFFNESS", repr(stiffness)))
    amplitude = {}
    for name, f_c in (("raw", None), ("filtered", cutoff)):
        data = mujoco.MjData(model)
        data.qpos[1] = 0.01
        mujoco.mj_forward(model, data)
        sensing = SensingConfig(sensing_delay=0, q_noise_std=0.0, dq_noise_std=0.0,
                                force_noise_std=0.0, force_filter_cutoff_hz=f_c)
        actuation = ActuationConfig(actuation_noise_std=0.0, static_friction=0.0,
                                    viscous_friction=0.0, ocp_delay=0.0)
        plant = PerturbedPlant(model, data, 1, [0], np.array([50.0]), sensing, actuation,
                               TorqueControlConfig(torque_pid=False), 0, 0, 0.5)
        plant.set_observation_layout([("force", 3)])
        plant.reset(np.random.default_rng(0), np.ones(1), np.zeros(1))
        periods = max(int(round(4.0 * max(1.0, 1.0 / frequency) / 0.002)), 1000)
        samples = []
        for _ in range(periods):
            plant_oracle.c_run_period(plant, [0.0])
            samples.append(plant.observation([])[0])
        t = np.arange(1, periods + 1) * 0.002
        keep = t > 1.0  # after the filter's transient
        w = 2 * math.pi * frequency
        basis = np.stack([np.sin(w * t[keep]), np.cos(w * t[keep]), np.ones(keep.sum())], 1)
        coef = np.linalg.lstsq(basis, np.array(samples)[keep], rcond=None)[0]
        amplitude[name] = math.hypot(coef[0], coef[1])
    assert amplitude["raw"] > 0.1  # the oscillator shakes the sensor (N)
    return amplitude["filtered"] / amplitude["raw"]


def test_noise_free_observation_entries_need_their_reference_columns() -> None:
    model = mujoco.MjModel.from_xml_string(_OSCILLATOR.replace("STIFFNESS", "100.0"))
    plant = PerturbedPlant(model, mujoco.MjData(model), 1, [0], np.array([50.0]), SensingConfig(),
                           ActuationConfig(), TorqueControlConfig(torque_pid=False), 0, 0, 0.5)
    with pytest.raises(ValueError, match=r"extra_columns\['time'\] must be 1 positions in \[0, 6\)"):
        plant.set_observation_layout([("force", 3), ("time", 1)])
    with pytest.raises(ValueError, match=r"extra_columns\['phase'\] must be 1 positions"):
        plant.set_observation_layout([("phase", 1)], {"phase": (6,)})
    plant.set_observation_layout([("time", 1), ("force_ref", 1)], {"time": (0,), "force_ref": (4,)})
    plant.reset(np.random.default_rng(0), np.ones(1), np.zeros(1))
    np.testing.assert_array_equal(plant.observation([0.25, 1, 2, 3, 50.0, 1]), [0.25, 50.0])


def test_force_filter_passes_1_hz_attenuates_100_hz_and_is_3_db_at_its_cutoff() -> None:
    assert _gain(1.0, 10.0) == pytest.approx(1.0, abs=0.01)
    assert _gain(10.0, 10.0) == pytest.approx(1 / math.sqrt(2), abs=0.02)  # -3 dB
    assert _gain(100.0, 10.0) < 0.012  # 2nd order: -40 dB a decade above the cutoff
    k = butterworth(10.0, 1.0 / SIM_DT)
    assert sum(k[:3]) == pytest.approx(1.0 + k[3] + k[4])  # unit gain at DC


def _press(**kwargs) -> tuple[np.ndarray, np.ndarray, float]:
    """Foam compression (m) and normal force (N) while the tool is pressed slowly deeper, and
    the foam's stiffness (N/m)."""
    env = gym.make(fbmpc_gym.ENV_ID, tilt_deg=0.0, **kwargs).unwrapped
    policy = DownPusher(env, seed=0, depth=0.0, spike_every=10**9, noise=0.0)
    env.reset(seed=0)
    adr = env.scene.slide_qpos_adr
    compression, force = [], []
    for k in range(2000):
        policy.depth = min(0.06, max(0.0, (k - 500) * 0.00004))
        _, _, terminated, _, info = env.step(policy())
        assert not terminated
        if info["in_contact"]:
            compression.append(-env.data.qpos[adr])
            force.append(info["contact_force_normal"])
    return np.array(compression), np.array(force), env.scene.slide_stiffness


def _slope(x: np.ndarray, y: np.ndarray, low: float, high: float) -> float:
    keep = (x > low) & (x < high)
    assert keep.sum() > 50
    return float(np.polyfit(x[keep], y[keep], 1)[0])


def test_contact_stiffness_jumps_by_the_factor_past_the_depth() -> None:
    x, f, foam = _press(contact_stiffness_jump_depth=0.002, contact_stiffness_jump_factor=10.0)
    soft, stiff = _slope(x, f, 0.0003, 0.0018), _slope(x, f, 0.00205, 0.003)
    assert soft == pytest.approx(foam, rel=0.05)  # the foam, 2.0e4 N/m at K = 1e4 N/m
    assert stiff / soft == pytest.approx(10.0, rel=0.05)
    assert f.max() > 80.0
    # without the jump the slope stays
    x0, f0, _ = _press()
    assert _slope(x0, f0, 0.00205, 0.003) / _slope(x0, f0, 0.0003, 0.0018) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("kwargs, message", [
    (dict(torque_ripple_amplitude=-1.0), "torque_ripple_amplitude must be a finite number >= 0"),
    (dict(torque_ripple_cycles_per_rad=0.0), "torque_ripple_cycles_per_rad must be a finite number > 0"),
    (dict(torque_sensor_scale=5.0), "torque_sensor_scale must be a finite number in [0.1, 3.0]"),
    (dict(torque_sensor_bias=float("nan")), "torque_sensor_bias must be a finite number"),
    (dict(force_filter_cutoff_hz=600.0), "force_filter_cutoff_hz must be a finite number in (0.0, 500.0]"),
    (dict(force_filter_cutoff_hz=0.0), "force_filter_cutoff_hz must be a finite number in (0.0, 500.0]"),
    (dict(contact_stiffness_jump_depth=0.05), "contact_stiffness_jump_depth must be None or a number in (0, 0.04) m"),
    (dict(contact_stiffness_jump_factor=0.5), "contact_stiffness_jump_factor must be a finite number >= 1"),
    (dict(contact_stiffness_jump_depth=0.003, contact="mujoco_soft"),
     "contact_stiffness_jump_depth needs the 'viscoelastic' contact"),
])
def test_bad_hardware_values_are_named(kwargs, message) -> None:
    with pytest.raises((TypeError, ValueError)) as err:
        gym.make(fbmpc_gym.ENV_ID, **kwargs)
    assert message in str(err.value)
