"""The polishing env: API, checkers, sensing/actuation models, determinism, errors."""

from __future__ import annotations

import ast
import inspect
import math
import pickle
import re
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pinocchio as pin
import pytest

import fbmpc_gym
from fbmpc_gym.envs import PolishingEnv, Phase
from fbmpc_gym.envs.plant_config import PRESETS

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
# Perturbations that feed back into the dynamics switched off, so that sensing can be compared.
IDEAL = dict(
    torque_pid=False, sensing_delay=0, actuation_delay=0, ocp_delay=0.0,
    static_friction=0.0, viscous_friction=0.0, actuation_noise_std=0.0,
    actuation_gain_range=(1.0, 1.0), actuation_offset_range=(0.0, 0.0),
    q_noise_std=0.0, dq_noise_std=0.0, force_noise_std=0.0, tilt_deg=0.0,
)


class GravityPolicy:
    """τ = g(q̂) (Pinocchio), N·m."""

    def __init__(self, env: gym.Env) -> None:
        self.model = env.unwrapped.robot.pinocchio_model()
        self.data = self.model.createData()

    def __call__(self, obs) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, obs["q"]).copy()


class PushPolicy:
    """Ground-truth Cartesian PD that holds the tool over p̄ and pushes ``push`` N down."""

    def __init__(self, env: gym.Env, push: float) -> None:
        self.env = env.unwrapped
        self.model = self.env.robot.pinocchio_model()
        self.data = self.model.createData()
        self.frame = self.model.getFrameId("contact")
        self.push = push

    def __call__(self, obs) -> np.ndarray:
        m, d = self.model, self.data
        nq = self.env.robot.nq
        q = self.env.data.qpos[:nq].copy()
        dq = self.env.data.qvel[:nq].copy()
        pin.forwardKinematics(m, d, q, dq)
        pin.updateFramePlacements(m, d)
        J = pin.computeFrameJacobian(m, d, q, self.frame, pin.LOCAL_WORLD_ALIGNED)
        placement = d.oMf[self.frame]
        v = J @ dq
        target = self.env.task.contact_target
        e = target - placement.translation
        force = np.array([2000.0 * e[0], 2000.0 * e[1], 0.0]) - 60.0 * v[:3]
        force[2] += -self.push if self.push else 2000.0 * (e[2] + 0.02)
        R = placement.rotation
        R_des = np.diag([-1.0, 1.0, -1.0])
        e_rot = 0.5 * sum(np.cross(R[:, i], R_des[:, i]) for i in range(3))
        torque = 60.0 * e_rot - 3.0 * v[3:]
        g = pin.computeGeneralizedGravity(m, d, q)
        return g + J[:3].T @ force + J[3:].T @ torque - 1.0 * dq


def rollout(env: gym.Env, policy, n: int, seed: int = 0, options=None):
    obs, info = env.reset(seed=seed, options=options)
    observations, infos = [obs], [info]
    for _ in range(n):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        observations.append(obs)
        infos.append(info)
        assert not terminated, info["termination_reason"]
    return observations, infos


# --------------------------------------------------------------------------- API and checkers
def test_registration_and_attributes() -> None:
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 5000 == fbmpc_gym.EPISODE_STEPS
    u = env.unwrapped
    assert isinstance(u, PolishingEnv)
    assert u.dt == 0.002 and u.sim_dt == 0.0005 and u.state_variant == "force"
    assert u.torque_limits.shape == (u.robot.nq,) == (6,)
    assert u.task.force_target == 50.0
    obs, info = env.reset(seed=0)
    assert list(obs) == list(u.observation_structure)
    for key, size in u.observation_structure.items():
        assert obs[key].shape == (size,) and obs[key].dtype == np.float64
    assert set(u.observation_structure) == {"q", "dq", "force", "time", "p_ref", "force_ref", "phase"}
    expected_info = {
        "contact_force", "contact_force_normal", "tool_position", "tangential_position_error",
        "force_error", "in_contact", "applied_torque", "desired_torque", "phase", "time",
        "clipped_action", "termination_reason", "tilt_deg",
    }
    assert expected_info <= set(info)
    _, reward, terminated, truncated, info = env.step(np.zeros(6))
    assert expected_info | {"reward_position", "reward_force", "reward_ctrl"} <= set(info)
    assert isinstance(reward, float) and isinstance(terminated, bool)


@pytest.mark.parametrize(
    "variant, extra",
    [("classical", None), ("torque", ("tau", 6)), ("force", ("force", 3))],
)
def test_observation_per_variant(variant: str, extra) -> None:
    env = gym.make(ENV_ID, state_variant=variant, locked_joints=())
    structure = env.unwrapped.observation_structure
    assert structure["q"] == structure["dq"] == 7
    assert ("tau" in structure) == (variant == "torque")
    assert ("force" in structure) == (variant == "force")
    if extra:
        assert structure[extra[0]] == (7 if extra[0] == "tau" else 3)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    flat = gym.wrappers.FlattenObservation(env)
    assert flat.observation_space.shape == (sum(structure.values()),)


@pytest.mark.parametrize("variant", ["classical", "force"])
def test_gymnasium_checker(variant: str) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make(ENV_ID, state_variant=variant).unwrapped, skip_render_check=True)


def test_sb3_checker() -> None:
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make(ENV_ID, state_variant="torque").unwrapped, warn=False)


def test_async_vector_env() -> None:
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(ENV_ID) for _ in range(2)])
    try:
        obs, _ = envs.reset(seed=[0, 1])
        assert obs["q"].shape == (2, 6)
        for _ in range(5):
            obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 6)))
        assert reward.shape == (2,) and obs["force"].shape == (2, 3)
        assert not np.allclose(info["tilt_deg"][0], info["tilt_deg"][1])
    finally:
        envs.close()


def test_pickle_roundtrip() -> None:
    env = PolishingEnv(render_mode="rgb_array")
    env.reset(seed=3)
    clone = pickle.loads(pickle.dumps(env))
    a = np.full(6, 1.0)
    o1, r1, *_ = env.step(a)
    o2, r2, *_ = clone.step(a)
    assert r1 == r2
    for key in o1:
        np.testing.assert_array_equal(o1[key], o2[key])


def test_render_rgb_array() -> None:
    """Offscreen rendering with MUJOCO_GL=egl, in a subprocess (the GL backend is chosen at import)."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from fbmpc_gym.envs import PolishingEnv\n"
        "env = PolishingEnv(render_mode='rgb_array', width=96, height=64)\n"
        "env.reset(seed=0)\n"
        "image = env.render()\n"
        "assert image.shape == (64, 96, 3) and image.dtype == np.uint8 and image.std() > 0\n"
        "env.close()\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, "MUJOCO_GL": "egl"},
        capture_output=True, text=True, timeout=120,
    )
    if result.returncode != 0 and ("EGL" in result.stderr or "GL" in result.stderr) and "assert" not in result.stderr:
        pytest.skip(f"offscreen EGL rendering unavailable: {result.stderr[-300:]}")
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


# --------------------------------------------------------------------------- reward and docs
def test_reward_terms_sum_to_reward() -> None:
    env = gym.make(ENV_ID)
    policy = GravityPolicy(env)
    obs, _ = env.reset(seed=2)
    seen_force_term = False
    for k in range(700):
        obs, reward, terminated, _, info = env.step(policy(obs))
        total = info["reward_position"] + info["reward_force"] + info["reward_ctrl"]
        assert reward == pytest.approx(total, abs=1e-12)
        if info["time"] < 1.0:
            assert info["reward_force"] == 0.0
        else:
            seen_force_term = True
            assert info["reward_force"] == pytest.approx(-0.02 * abs(info["force_error"]))
        ex = np.linalg.norm(info["tangential_position_error"])
        assert info["reward_position"] == pytest.approx(-100.0 * ex)
    assert seen_force_term


def _documented_arguments() -> dict[str, list[str]]:
    doc = inspect.getdoc(PolishingEnv)
    section = doc.split("## Arguments", 1)[1].split("## Info", 1)[0]
    rows = {}
    for line in section.splitlines():
        match = re.match(r"\|\s*`(\w+)`\s*\|", line)
        if match:
            rows[match.group(1)] = [c.strip() for c in line.strip().strip("|").split("|")]
    return rows


def _literal(cell: str):
    return ast.literal_eval(cell.strip("`"))


def test_documented_defaults_match_signature() -> None:
    rows = _documented_arguments()
    params = inspect.signature(PolishingEnv.__init__).parameters
    names = [p for p in params if p != "self"]
    assert sorted(rows) == sorted(names)
    for name in names:
        assert _literal(rows[name][2]) == params[name].default, name


def test_documented_presets_match_configs() -> None:
    from fbmpc_gym.envs.plant_config import PLANT_PARAMETERS

    rows = _documented_arguments()
    assert set(PLANT_PARAMETERS) <= set(rows)
    for arg, which in PLANT_PARAMETERS.items():
        for column, name in ((3, "paper"), (4, "reference")):
            actual = getattr(getattr(PRESETS[name], which), arg)
            assert _literal(rows[arg][column]) == pytest.approx(actual), (arg, name)


# --------------------------------------------------------------------------- determinism
def _assert_same(a, b) -> None:
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


def test_same_seed_same_trajectory() -> None:
    runs = []
    for _ in range(2):
        env = gym.make(ENV_ID)
        runs.append(rollout(env, GravityPolicy(env), 300, seed=7))
    _assert_same(runs[0][0], runs[1][0])
    _assert_same(runs[0][1], runs[1][1])
    env = gym.make(ENV_ID)
    other = rollout(env, GravityPolicy(env), 10, seed=8)
    assert other[1][0]["tilt_deg"] != runs[0][1][0]["tilt_deg"]
    assert not np.array_equal(other[0][5]["q"], runs[0][0][5]["q"])


def test_reset_options_fix_the_study_parameters() -> None:
    env = gym.make(ENV_ID)
    opts = {"tilt_deg": 4.0, "bias_a": 1.1, "bias_b": [1, 2, 0, 0, -1, 0], "noise_seed": 5}
    a = rollout(env, GravityPolicy(env), 50, seed=1, options=opts)
    np.testing.assert_array_equal(env.unwrapped.bias_a, np.full(6, 1.1))
    np.testing.assert_array_equal(env.unwrapped.bias_b, [1, 2, 0, 0, -1, 0])
    assert a[1][0]["tilt_deg"] == 4.0
    b = rollout(env, GravityPolicy(env), 50, seed=2, options=opts)  # other seed, same study
    _assert_same(a[0], b[0])
    with pytest.raises(ValueError, match="tilt_deg"):
        env.reset(options={"tilt_deg": 20.0})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"tilt": 1.0})
    with pytest.raises(ValueError, match="bias_a"):
        env.reset(options={"bias_a": [1.0, 1.0]})


def test_tilt_ranges() -> None:
    env = gym.make(ENV_ID)
    tilts = [env.reset(seed=s)[1]["tilt_deg"] for s in range(30)]
    assert -6.0 <= min(tilts) < -3.0 and 3.0 < max(tilts) <= 6.0
    env = gym.make(ENV_ID, tilt_deg=(1.0, 2.0))
    assert all(1.0 <= env.reset(seed=s)[1]["tilt_deg"] <= 2.0 for s in range(5))
    env = gym.make(ENV_ID, tilt_deg=-3.5)
    assert env.reset(seed=0)[1]["tilt_deg"] == -3.5
    q = env.unwrapped.model.body_quat[env.unwrapped.scene.table_body]
    np.testing.assert_allclose(q, [np.cos(np.radians(-1.75)), np.sin(np.radians(-1.75)), 0, 0])


# --------------------------------------------------------------------------- sensing model
def test_noise_statistics() -> None:
    """Noisy minus noise-free env (same seed, open-loop actions): the noise, with its std."""
    sigma = dict(q_noise_std=2e-3, dq_noise_std=3e-3, force_noise_std=0.5, torque_noise_std=0.2)
    actions = None
    results = {}
    for noisy in (False, True):
        kwargs = dict(IDEAL, state_variant="force", actuation_noise_std=0.05)
        kwargs.update({k: (v if noisy else 0.0) for k, v in sigma.items()})
        env = PolishingEnv(**kwargs)
        obs, _ = env.reset(seed=4)
        if actions is None:
            actions = [GravityPolicy(env)(obs)] * 1500
        results[noisy] = [env.step(a)[0] for a in actions]
    for key, std in (("q", 2e-3), ("dq", 3e-3), ("force", 0.5)):
        diff = np.array([n[key] - c[key] for n, c in zip(results[True], results[False])])
        assert np.abs(diff.mean()) < 0.1 * std
        assert diff.std() == pytest.approx(std, rel=0.1), key


def test_averaged_observations_average_noise_from_the_first_step() -> None:
    """Mean-of-4 measurements (reference preset, δs = 0): at reset and on the next step the
    noise of q̂ is the mean of 4 samples, std σq/2 (the first cycles too)."""
    per_step: dict[int, list[np.ndarray]] = {0: [], 1: []}
    for seed in range(150):
        env = PolishingEnv(preset="reference", state_variant="classical", tilt_deg=0.0)
        obs, _ = env.reset(seed=seed)
        q0 = env.data.qpos[: env.robot.nq].copy()  # the arm is held still before any command
        per_step[0].append(obs["q"] - q0)
        obs, *_ = env.step(GravityPolicy(env)(obs))
        per_step[1].append(obs["q"] - np.mean(env._plant.q_hist[[(env._plant.cycle - k) % 128 for k in range(4)]], 0))
    for step, diffs in per_step.items():
        diffs = np.array(diffs)
        assert diffs.std() == pytest.approx(1e-3 / 2, rel=0.1), step
        assert np.abs(diffs.mean()) < 1e-4


def test_configs_store_python_floats() -> None:
    # the validators return Python numbers: a numpy float32 field would reach the C loop as is
    from fbmpc_gym.envs.plant_config import ActuationConfig, SensingConfig, TorqueControlConfig

    s = SensingConfig(q_noise_std=np.float32(2e-3), sensing_delay=np.int64(2))
    a = ActuationConfig(static_friction=np.float32(1.1), actuation_noise_std=np.float32(0.02))
    t = TorqueControlConfig(pid_kp=np.float32(0.7), pid_period=np.int64(2),
                            torque_pid=np.bool_(False))
    assert type(s.q_noise_std) is float and type(s.sensing_delay) is int
    assert type(a.static_friction) is float and type(a.actuation_noise_std) is float
    assert type(t.pid_kp) is float and t.pid_kp == float(np.float32(0.7))
    assert type(t.pid_period) is int and t.torque_pid is False


def test_actuation_noise_and_bias() -> None:
    """PID off, no delays, no friction: τ̂ = a·τd + b + ντ with ντ of the configured std."""
    std = (0.3, 0.3, 0.2, 0.2, 0.1, 0.1, 0.1)
    env = PolishingEnv(**dict(IDEAL, actuation_noise_std=std))
    obs, _ = env.reset(seed=0, options={"bias_a": 1.2, "bias_b": -1.5})
    policy = GravityPolicy(env)
    residual = []
    for _ in range(1500):
        obs, _, _, _, info = env.step(policy(obs))
        residual.append(info["applied_torque"] - (1.2 * info["desired_torque"] - 1.5))
    residual = np.array(residual)
    np.testing.assert_allclose(residual.mean(axis=0), 0.0, atol=0.03)
    np.testing.assert_allclose(residual.std(axis=0), std[:6], rtol=0.1)


def test_ft_sensor_gives_the_contact_force() -> None:
    """λ̂ (F/T sensor, tool weight removed, no noise) matches the true contact force."""
    env = PolishingEnv(**IDEAL)
    policy = PushPolicy(env, push=0.0)
    obs, info = env.reset(seed=0)
    for _ in range(600):  # settle in the air, 2 cm above the table
        obs, _, _, _, info = env.step(policy(obs))
    assert not info["in_contact"]
    np.testing.assert_allclose(obs["force"], 0.0, atol=0.05)
    policy.push = 40.0
    for _ in range(700):
        obs, _, _, _, info = env.step(policy(obs))
    assert info["in_contact"]
    assert info["contact_force_normal"] == pytest.approx(40.0, rel=0.05)
    assert obs["force"][2] > 35.0  # positive while pushing down
    np.testing.assert_allclose(obs["force"], info["contact_force"], atol=0.3)


def test_sensing_delay_in_samples() -> None:
    """δs = 8 cycles lags every measurement by one 2 ms step (4 cycles) against δs = 4."""
    actions = None
    runs = {}
    for delay in (4, 8):
        env = PolishingEnv(**dict(IDEAL, sensing_delay=delay, state_variant="force"))
        obs, _ = env.reset(seed=0)
        if actions is None:
            g = GravityPolicy(env)(obs)
            actions = [g + (3.0 if k % 20 < 10 else -3.0) for k in range(200)]
        runs[delay] = [obs] + [env.step(a)[0] for a in actions]
    for k in range(5, 200):
        for key in ("q", "dq", "force"):
            np.testing.assert_array_equal(runs[8][k + 1][key], runs[4][k][key])
    assert not np.array_equal(runs[4][100]["q"], runs[4][101]["q"])


def test_torque_measurement_delay() -> None:
    env4 = PolishingEnv(**dict(IDEAL, sensing_delay=4, state_variant="torque"))
    env8 = PolishingEnv(**dict(IDEAL, sensing_delay=8, state_variant="torque"))
    o4, _ = env4.reset(seed=0)
    o8, _ = env8.reset(seed=0)
    g = GravityPolicy(env4)(o4)
    prev = None
    for k in range(30):
        a = g + k
        o4, *_ = env4.step(a)
        o8, *_ = env8.step(a)
        if prev is not None:
            np.testing.assert_array_equal(o8["tau"], prev)
        prev = o4["tau"]


@pytest.mark.parametrize("ocp_delay, actuation_delay, lag_steps", [(0.0, 0, 0), (0.002, 0, 1), (0.005, 1, 2)])
def test_ocp_and_actuation_delays(ocp_delay, actuation_delay, lag_steps) -> None:
    """A τd step at step j reaches the applied torque δo + δa later (the last cycle of a step)."""
    env = PolishingEnv(**dict(IDEAL, ocp_delay=ocp_delay, actuation_delay=actuation_delay))
    obs, _ = env.reset(seed=0)
    g = GravityPolicy(env)(obs)
    applied = []
    for k in range(10):
        a = g + (5.0 if k >= 4 else 0.0)
        applied.append(env.step(a)[4]["applied_torque"][0])
    base = applied[3]
    changed = [abs(v - base) > 4.0 for v in applied]
    assert changed.index(True) == 4 + lag_steps


def test_pid_tracks_desired_torque_under_bias() -> None:
    """With a = 1.2, b = 2 N·m and friction, the PID brings τ̂ much closer to τd."""
    errors = {}
    for pid in (False, True):
        env = gym.make(ENV_ID, torque_pid=pid, tilt_deg=0.0)
        policy = GravityPolicy(env)
        obs, _ = env.reset(seed=0, options={"bias_a": 1.2, "bias_b": 2.0})
        err = []
        for k in range(500):
            obs, _, _, _, info = env.step(policy(obs))
            if k >= 250:
                err.append(np.abs(info["applied_torque"] - info["desired_torque"]).mean())
        errors[pid] = np.mean(err)
    assert errors[True] < 0.3 * errors[False]


# --------------------------------------------------------------------------- termination
def test_force_safety_bound_terminates() -> None:
    env = PolishingEnv(**dict(IDEAL, max_contact_force=10.0))
    policy = PushPolicy(env, push=30.0)
    obs, _ = env.reset(seed=0)
    for _ in range(1500):
        obs, _, terminated, _, info = env.step(policy(obs))
        if terminated:
            break
    assert terminated and info["termination_reason"] == "contact_force_limit"


def test_joint_limit_terminates_without_raising() -> None:
    env = PolishingEnv(**IDEAL)
    env.reset(seed=0)
    action = np.zeros(6)
    action[0] = 320.0
    for _ in range(2000):
        _, _, terminated, _, info = env.step(action)
        if terminated:
            break
    assert terminated and info["termination_reason"] == "joint_limit"


def test_joint_velocity_ratio_is_true_speed_over_limit() -> None:
    env = PolishingEnv(**IDEAL)
    env.reset(seed=0)
    action = np.zeros(6)
    action[0] = 320.0  # spins A1 up (its limit is 1.48 rad/s)
    for _ in range(60):
        _, _, terminated, _, info = env.step(action)
    assert not terminated
    limits = env.robot.velocity_limits
    expected = np.abs(env.data.qvel[:6]) / limits
    np.testing.assert_allclose(info["joint_velocity_ratio"], expected, rtol=1e-15, atol=0)
    assert info["joint_velocity_ratio"].shape == (6,)
    assert info["joint_velocity_ratio"][0] > 1.0  # 320 N·m for 0.12 s overspeeds A1


def test_velocity_limit_terminates_only_when_asked() -> None:
    action = np.zeros(6)
    action[0] = 320.0
    steps = {}
    for flag in (False, True):
        env = PolishingEnv(**dict(IDEAL, terminate_on_velocity_limit=flag))
        env.reset(seed=0)
        previous = 0.0
        for k in range(1, 400):
            _, _, terminated, _, info = env.step(action)
            if terminated:
                break
            previous = info["joint_velocity_ratio"].max()
        steps[flag] = (k, info["termination_reason"], info["joint_velocity_ratio"].max(), previous)
    k, reason, ratio, previous = steps[True]
    # it ends at the first step a joint is faster than its limit
    assert reason == "joint_velocity_limit" and previous <= 1.0 < ratio
    # without the flag the same run goes on past that step, to the joint limit
    assert steps[False][0] > k and steps[False][1] != "joint_velocity_limit"
    with pytest.raises(TypeError, match="terminate_on_velocity_limit"):
        PolishingEnv(terminate_on_velocity_limit="yes")


def test_non_finite_state_terminates_without_raising(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env = PolishingEnv()
    env.reset(seed=0)
    env.data.qvel[0] = np.nan
    obs, reward, terminated, _, info = env.step(np.zeros(6))
    assert terminated and info["termination_reason"] == "non_finite_state"
    assert all(np.isfinite(v).all() for v in obs.values()) and np.isfinite(reward)


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"state_variant": "velocity"}, "state_variant"),
        ({"tilt_deg": 20.0}, "tilt_deg"),
        ({"tilt_deg": (5.0, 3.0)}, "tilt_deg"),
        ({"tilt_deg": "flat"}, "tilt_deg"),
        ({"contact": "rigid"}, "contact"),
        ({"preset": "fast"}, "preset"),
        ({"robot_variant": "iiwa7"}, "variant"),
        ({"locked_joints": ("A8",)}, "locked_joints"),
        ({"q_noise_std": -1.0}, "q_noise_std"),
        ({"force_noise_std": float("nan")}, "force_noise_std"),
        ({"sensing_delay": -1}, "sensing_delay"),
        ({"sensing_delay": 1.5}, "sensing_delay"),
        ({"measurement_averaging": 0}, "measurement_averaging"),
        ({"ocp_delay": 0.0013}, "ocp_delay"),
        ({"actuation_gain_range": (1.2, 0.8)}, "actuation_gain_range"),
        ({"actuation_noise_std": (0.1, 0.1)}, "actuation_noise_std"),
        ({"static_friction": -1.0}, "static_friction"),
        ({"pid_kp": -0.7}, "pid_kp"),
        ({"torque_pid": "yes"}, "torque_pid"),
        ({"contact_stiffness": 0.0}, "contact_stiffness"),
        ({"contact_friction": 5.0}, "contact_friction"),
        ({"max_contact_force": 0.0}, "max_contact_force"),
        ({"position_weight": -1.0}, "position_weight"),
        ({"render_mode": "window"}, "render_mode"),
        ({"camera_name": "top"}, "camera_name"),
    ],
)
def test_constructor_errors_name_the_parameter(kwargs, word) -> None:
    with pytest.raises((ValueError, TypeError), match=word):
        PolishingEnv(**kwargs)


@pytest.mark.parametrize(
    "action, word",
    [(np.full(6, np.nan), "finite"), (np.array([0, 0, 0, np.inf, 0, 0.0]), "finite"),
     (np.zeros(5), "shape"), (np.zeros((2, 6)), "shape"), ("push", "action")],
)
def test_bad_actions_raise(action, word) -> None:
    env = PolishingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=word):
        env.step(action)


def test_out_of_range_actions_are_clipped_and_counted() -> None:
    env = PolishingEnv()
    env.reset(seed=0)
    action = np.array([1000.0, -1000.0, 0, 0, 0, 45.0])
    _, _, _, _, info = env.step(action)
    assert info["clipped_action"] == 3
    np.testing.assert_array_equal(info["desired_torque"], [320, -320, 0, 0, 0, 40])


def test_phase_in_observation() -> None:
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    assert obs["phase"][0] == Phase.REACH and obs["force_ref"][0] == 0.0
    for _ in range(500):
        obs, *_ = env.step(np.zeros(6))
        if obs["time"][0] >= 1.0:
            break
    assert obs["phase"][0] == Phase.CONTACT
    assert obs["force_ref"][0] == pytest.approx(5.0)


def _failing_step(plant):
    """``plant.step`` as it returns after MuJoCo raised inside the period."""
    def step(action, truth_address, reference):
        return 65536
    return step


@pytest.mark.parametrize("loop", ["c", "oracle"])
def test_mujoco_error_ends_the_episode_without_raising(monkeypatch, loop: str) -> None:
    """A MuJoCo error inside mj_step ends the episode (reason and message in info, a finite
    observation), and the env resets normally afterwards."""
    import plant_oracle

    env = PolishingEnv(tilt_deg=0.0)
    if loop == "oracle":
        plant_oracle.install(env)
    obs, _ = env.reset(seed=0)
    policy = GravityPolicy(env)
    env.step(policy(obs))

    def overflow(tau_d):
        raise mujoco.FatalError("mj_stackAlloc: out of memory (simulated)")

    if loop == "oracle":
        monkeypatch.setattr(env._plant, "run_period", overflow)
    else:  # what the C step reports after MuJoCo's error handler fired inside mj_step
        monkeypatch.setattr(env._plant, "step", _failing_step(env._plant))
        monkeypatch.setattr(env._plant, "error_message",
                            lambda: "mj_stackAlloc: out of memory (simulated)")
    obs, reward, terminated, truncated, info = env.step(policy(obs))
    assert terminated and not truncated and math.isfinite(reward)
    assert info["termination_reason"] == "simulation_error"
    assert "out of memory" in info["simulation_error"]
    assert all(np.isfinite(v).all() for v in obs.values())
    monkeypatch.undo()
    obs, info = env.reset(seed=1)
    obs, _, terminated, _, info = env.step(policy(obs))
    assert not terminated and info["termination_reason"] is None


@pytest.mark.parametrize("tilt", [4.0, -6.0])
def test_contact_normal_and_tangents_are_the_tilted_tables_axes(tilt):
    """A +θ tilt about world x turns the table's normal towards −y: n = (0, −sin θ, cos θ), the
    z axis of the table geom MuJoCo simulates; the tangents are its x and y axes."""
    from fbmpc_gym.envs.scene import table_normal, table_tangents

    env = PolishingEnv()
    env.reset(seed=0, options={"tilt_deg": tilt})
    theta = math.radians(tilt)
    frame = env.data.geom_xmat[env.scene.table_geom].reshape(3, 3)  # columns: the geom's axes
    np.testing.assert_allclose(frame[:, 2], [0.0, -math.sin(theta), math.cos(theta)], atol=1e-12)
    np.testing.assert_allclose(table_normal(theta), frame[:, 2], atol=1e-12)
    np.testing.assert_allclose(table_tangents(theta), frame[:, :2].T, atol=1e-12)
    assert env.unwrapped.tilt_deg == tilt
    # the force the table exerts on the tool along that normal: a push into the table, read
    # by the env the same way
    force = 30.0 * frame[:, 2] + 4.0 * frame[:, 0]
    assert float(table_normal(theta) @ force) == pytest.approx(30.0)
