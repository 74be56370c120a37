"""The plant loop (``fbmpc_gym/envs/_step.c``, built at install time) against its Python
oracle (``tests/plant_oracle.py``).

The C loop must give bit-identical trajectories to the oracle (observations, rewards, flags
and info, down to the sign of zeros); it is an extension module built by setuptools, so an env
compiles nothing at run time, and a missing build or compiler fails with a message naming the
fix.
"""

from __future__ import annotations

import copy
import ctypes
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401
import plant_oracle
from pushers import DownPusher
from fbmpc_gym import _compile
from fbmpc_gym.envs import PolishingEnv
from fbmpc_gym.envs.disturbances import Push
from fbmpc_gym.envs.plant_config import TorqueControlConfig
from fbmpc_gym.envs.task import PolishingTask

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
ROOT = Path(__file__).resolve().parent.parent



def _make(monkeypatch: pytest.MonkeyPatch, loop: str, **kwargs) -> PolishingEnv:
    """An env on the C loop (``"c"``) or on the oracle (``"oracle"``)."""
    env = gym.make(ENV_ID, **kwargs).unwrapped
    return plant_oracle.install(env) if loop == "oracle" else env


def _subprocess_env(**extra: str) -> dict[str, str]:
    """The environment of a child Python that imports this checkout and the tests' helpers."""
    env = dict(os.environ, **extra)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), str(ROOT / "tests")] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    return env


def _same(a, b, what: str) -> None:
    """Bit-identical: same type, and for arrays the same dtype, shape and bytes."""
    assert type(a) is type(b), (what, type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, what
        assert a.tobytes() == b.tobytes(), (what, a, b)
    elif isinstance(a, float):
        assert np.float64(a).tobytes() == np.float64(b).tobytes(), (what, a, b)
    else:
        assert a == b, (what, a, b)


def _compare(c_out, py_out, k: int) -> None:
    obs_c, obs_p = c_out[0], py_out[0]
    assert list(obs_c) == list(obs_p)
    for key in obs_c:
        _same(obs_c[key], obs_p[key], f"step {k} obs[{key}]")
    if len(c_out) == 5:  # a step (a reset returns obs, info)
        for i, name in enumerate(("reward", "terminated", "truncated"), start=1):
            _same(c_out[i], py_out[i], f"step {k} {name}")
    info_c, info_p = c_out[-1], py_out[-1]
    assert list(info_c) == list(info_p)
    for key in info_c:
        _same(info_c[key], info_p[key], f"step {k} info[{key}]")


# name -> (gym.make kwargs, reset options, steps, steps after a second reset, push depth m)
CASES = {
    "paper_force_pid": ({}, None, 600, 50, 0.01),
    "pid_off_tilt": (dict(torque_pid=False, tilt_deg=8.0), None, 500, 0, 0.01),
    "no_delays_torque_noise": (
        dict(state_variant="torque", sensing_delay=0, actuation_delay=0, ocp_delay=0.0,
             torque_noise_std=0.05),
        None, 400, 0, 0.01,
    ),
    "long_delays": (
        dict(sensing_delay=5, actuation_delay=4, ocp_delay=0.007), {"tilt_deg": -4.0}, 400, 0, 0.01,
    ),
    "reference_torque": (dict(state_variant="torque", preset="reference"), None, 500, 30, 0.01),
    "reference_force_avg8": (
        dict(preset="reference", measurement_averaging=8, sensing_delay=2), None, 400, 0, 0.01,
    ),
    "classical_7dof": (
        dict(state_variant="classical", locked_joints=(), tilt_deg=(-6, 6)),
        {"bias_a": 1.1, "noise_seed": 5}, 400, 0, 0.005,
    ),
    # the native contact takes the pusher's impact harder (about 850 N)
    "soft_contact": (dict(contact="mujoco_soft", max_contact_force=5000.0), None, 400, 0, 0.005),
    "force_limit_termination": (dict(max_contact_force=30.0), None, 600, 0, 0.03),
    # overlapping pushes on one body, a tool push with a torque, the tip below the sensor
    "pushes": (dict(disturbances=(
        Push("tool", 0.3, 0.2, (3.0, -2.0, -5.0), (0.1, 0.0, 0.0)),
        Push("iiwa_link_4", 0.5, 0.3, (0.0, 30.0, -20.0)),
        Push("iiwa_link_4", 0.6, 0.05, (5.0, 0.0, 0.0)),
        Push("tip_ball", 0.7001, 0.0013, (0.0, 0.0, -9.0)))), None, 500, 30, 0.01),
    # the hardware effects: ripple, F/T filter, stiffness jump (the pusher compresses 1.5 mm)
    "hardware_force": (dict(torque_ripple_amplitude=0.5, force_filter_cutoff_hz=40.0,
                            contact_stiffness_jump_depth=0.001, contact_stiffness_jump_factor=5.0),
                       None, 500, 30, 0.01),
    "hardware_torque_sensor": (dict(state_variant="torque", torque_sensor_scale=1.1,
                                    torque_sensor_bias=-0.7, torque_ripple_amplitude=1.0,
                                    torque_ripple_cycles_per_rad=80.0), None, 400, 0, 0.01),
    "torque_sensor_averaged": (dict(state_variant="torque", torque_sensor_scale=0.9,
                                    torque_sensor_bias=0.3, measurement_averaging=3,
                                    force_filter_cutoff_hz=5.0), None, 300, 0, 0.01),
}


@pytest.mark.parametrize("name", list(CASES))
def test_c_and_python_loops_are_bit_identical(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    kwargs, options, n1, n2, depth = CASES[name]
    env_c = _make(monkeypatch, "c", **kwargs)
    env_p = _make(monkeypatch, "oracle", **kwargs)
    policy = DownPusher(env_c, seed=7, depth=depth, spike_every=53)
    seed = 3
    out_c = env_c.reset(seed=seed, options=options)
    out_p = env_p.reset(seed=seed, options=options)
    _compare(out_c, out_p, 0)
    terminated = False
    contact_steps = clipped = k = 0
    for n, reset_before in ((n1, False), (n2, True)):
        if reset_before and n:
            _compare(env_c.reset(), env_p.reset(), k)
        for _ in range(n):
            action = policy()  # from the C env's state; replayed on the Python env
            out_c, out_p = env_c.step(action), env_p.step(action)
            k += 1
            _compare(out_c, out_p, k)
            contact_steps += out_c[-1]["in_contact"]
            clipped += out_c[-1]["clipped_action"]
            if out_c[2]:
                terminated = True
                break
    if name == "force_limit_termination":
        assert terminated and out_c[-1]["termination_reason"] == "contact_force_limit"
    else:
        assert not terminated
        # the contact-force path and the clipping were exercised
        assert contact_steps > 20 and clipped > 0


@pytest.mark.parametrize("fault", ["nan_velocity", "joint_limit"])
def test_terminations_are_bit_identical(
    monkeypatch: pytest.MonkeyPatch, tmp_path, fault: str
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env_c = _make(monkeypatch, "c")
    env_p = _make(monkeypatch, "oracle")
    for env in (env_c, env_p):  # weights read at every step, also by the C path
        env.position_weight, env.ctrl_cost_weight = 30.0, 0.01
    policy = DownPusher(env_c, seed=5, spike_every=53)
    _compare(env_c.reset(seed=1), env_p.reset(seed=1), 0)
    for k in range(20):
        action = policy()
        _compare(env_c.step(action), env_p.step(action), k + 1)
    action = policy()
    for env in (env_c, env_p):
        if fault == "nan_velocity":
            env.data.qvel[2] = np.nan
        else:
            env.data.qpos[0] = env.model.jnt_range[0, 1] + 0.2
    out_c, out_p = env_c.step(action), env_p.step(action)
    _compare(out_c, out_p, 21)
    expected = "non_finite_state" if fault == "nan_velocity" else "joint_limit"
    assert out_c[2] and out_c[-1]["termination_reason"] == expected


@pytest.mark.parametrize("period", [1, 3])
def test_pid_periods_are_bit_identical(monkeypatch: pytest.MonkeyPatch, period: int) -> None:
    env_c = _make(monkeypatch, "c", pid_period=period)
    env_p = _make(monkeypatch, "oracle", torque_control=TorqueControlConfig(pid_period=period))
    assert env_c._plant.torque_control.pid_period == period
    policy = DownPusher(env_c, seed=1, spike_every=53)
    _compare(env_c.reset(seed=0), env_p.reset(seed=0), 0)
    for k in range(300):
        action = policy()
        _compare(env_c.step(action), env_p.step(action), k + 1)


_NO_COMPILE = """
import sys, gymnasium as gym, numpy as np
import fbmpc_gym
from fbmpc_gym import _compile
def refuse(*args, **kwargs):
    raise AssertionError("the env compiled something at run time")
_compile.build_library = _compile.compile_shared_library = refuse
env = gym.make("fbmpc_gym/IiwaPolishing-v0")
env.reset(seed=0)
for _ in range(5):
    obs, reward, terminated, truncated, info = env.step(np.zeros(6))
print("stepped", np.isfinite(reward), terminated)
"""


def test_first_make_compiles_nothing(tmp_path) -> None:
    # an empty user cache: no library of the env is built or loaded from it
    out = subprocess.run([sys.executable, "-c", _NO_COMPILE], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path,
                         env=_subprocess_env(XDG_CACHE_HOME=str(tmp_path / "cache")))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "stepped True False"
    assert not (tmp_path / "cache").exists()


def test_missing_extension_names_the_fix(tmp_path) -> None:
    code = ("import sys; sys.modules['fbmpc_gym.envs._step'] = None\n"
            "from fbmpc_gym.envs import PolishingEnv\n"
            "PolishingEnv()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path, env=_subprocess_env())
    assert out.returncode != 0
    assert ("ImportError: the env's plant loop fbmpc_gym.envs._step is not built" in out.stderr
            and "`python -m pip install -e .`" in out.stderr and "C compiler" in out.stderr), \
        out.stderr[-2000:]


def test_missing_presolve_extension_names_the_fix(tmp_path) -> None:
    code = ("import sys; sys.modules['fbmpc_gym.agents._presolve'] = None\n"
            "from fbmpc_gym.agents.presolve import SentCommands\n"
            "import numpy as np\n"
            "SentCommands(3, 2).append((0.0, np.zeros(2)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path, env=_subprocess_env())
    assert out.returncode != 0
    assert ("ImportError: the MPC agents' pre-solve stage fbmpc_gym.agents._presolve is not built"
            in out.stderr and "`python -m pip install -e .`" in out.stderr), out.stderr[-2000:]


def test_build_without_a_compiler_names_the_fix(tmp_path) -> None:
    # setup.py of this checkout, with a compiler that does not exist
    out = subprocess.run(
        [sys.executable, str(ROOT / "setup.py"), "-q", "build_ext", "--build-temp",
         str(tmp_path / "temp"), "--build-lib", str(tmp_path / "lib"), "--force"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
        env=_subprocess_env(CC="fbmpc-no-such-compiler"),
    )
    assert out.returncode != 0
    assert "building its C extensions" in out.stderr and "_presolve.c" in out.stderr, out.stderr[-2000:]
    assert "needs a C compiler and the Python headers" in out.stderr
    assert "apt-get install gcc python3-dev" in out.stderr
    assert "fbmpc-no-such-compiler" in out.stderr  # the compiler's own complaint
    assert not list(tmp_path.rglob("*.so"))


def test_the_extension_is_the_loop_in_use() -> None:
    from fbmpc_gym.envs import _step
    from fbmpc_gym.envs.plant import EXTENSION, c_functions

    assert _step.__name__ == EXTENSION and Path(_step.__file__).suffix in (".so", ".pyd")
    env = PolishingEnv()
    assert env._plant._c_step is c_functions().env_step and env._truth._eval is c_functions().truth


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_copies_keep_the_c_loop_and_continue_identically(
    monkeypatch: pytest.MonkeyPatch, how: str
) -> None:
    env = _make(monkeypatch, "c")
    policy = DownPusher(env, seed=2, spike_every=53)
    env.reset(seed=4)
    for _ in range(100):
        env.step(policy())
    clone = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    assert clone._truth.address != env._truth.address and clone._truth.out is clone._truth_out
    assert clone._plant._c_address != env._plant._c_address
    for k in range(150):
        action = policy()  # from the original's state; both must stay identical
        _compare(env.step(action), clone.step(action), k)
    # the clone owns its data: stepping it leaves the original alone
    qpos = env.data.qpos.copy()
    clone.step(policy())
    np.testing.assert_array_equal(env.data.qpos, qpos)


def test_vector_references_match_scalar_ones() -> None:
    times = np.concatenate([np.arange(0, 25000) * 0.002, [np.nan, -1.0, 1e4]])
    other = PolishingTask(force_initial=5, force_ramp_end=1.0, circle_start=2.0)
    for task in (PolishingTask(), other):
        p, f, phase = task.references(times)
        expected_p = np.array([task.position_reference(t) for t in times.tolist()])
        expected_f = np.array([task.force_reference(t) for t in times.tolist()])
        expected_phase = np.array([int(task.phase(t)) for t in times.tolist()])
        assert p.tobytes() == expected_p.tobytes()
        assert f.tobytes() == expected_f.tobytes()
        assert phase.dtype == expected_phase.dtype and np.array_equal(phase, expected_phase)


def test_shared_library_cache(tmp_path) -> None:
    if shutil.which("gcc") is None:
        pytest.skip("gcc not available")
    source = "double fbmpc_twice(double x) { return 2.0 * x; }\n"
    first, second = (
        _compile.compile_shared_library(source, name="twice", flags=("-O2",), cache_dir=tmp_path)
        for _ in range(2)
    )
    assert not first.from_cache and second.from_cache and first.path == second.path
    assert len(list(tmp_path.glob("*.so"))) == 1
    with pytest.raises(_compile.CompilationError, match="failed"):
        _compile.compile_shared_library("not C", name="bad", flags=(), cache_dir=tmp_path)


_ARENA_OVERFLOW = '''
import mujoco, numpy as np
import types
import plant_oracle
from fbmpc_gym.envs.plant_config import ActuationConfig, SensingConfig, TorqueControlConfig
from fbmpc_gym.envs.plant import PerturbedPlant
boxes = "".join(f'<body pos="{(i % 10) * 0.05} {(i // 10) * 0.05} 0.3"><freejoint/>'
                '<geom type="box" size=".03 .03 .03"/></body>' for i in range(100))
xml = f"""<mujoco><size memory="250K"/><option timestep="0.0005"/><worldbody>
<geom type="plane" size="5 5 .1"/>{boxes}
<body pos="0 0 1"><joint type="hinge" axis="0 1 0"/>
<geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.05"/><site name="ft" pos="0.5 0 0"/></body>
</worldbody><actuator><motor joint="j0"/></actuator><sensor><force site="ft"/></sensor></mujoco>"""
xml = xml.replace('<joint type', '<joint name="j0" type')
m = mujoco.MjModel.from_xml_string(xml)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
plant = PerturbedPlant(m, d, 1, [0], np.array([50.0]), SensingConfig(), ActuationConfig(),
                       TorqueControlConfig(), 0, 0, 0.1)
plant.run_period = types.MethodType(
    plant_oracle.run_period if LOOP == "python" else plant_oracle.c_run_period, plant)
plant.reset(np.random.default_rng(0), np.ones(1), np.zeros(1))
try:
    for _ in range(100):
        plant.run_period([0.0])
    print("no error")
except mujoco.FatalError as exc:
    print("FatalError:", exc)
print("alive")
'''


def test_mujoco_error_raises_fatal_error_on_both_paths(tmp_path) -> None:
    # the arena overflows in the first step: MuJoCo's default handler would exit the process
    outputs = {}
    for loop in ("c", "python"):
        # in tmp_path: MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
        out = subprocess.run([sys.executable, "-c", _ARENA_OVERFLOW.replace("LOOP", repr(loop))],
                             capture_output=True, text=True, timeout=300, cwd=tmp_path,
                             env=_subprocess_env())
        assert out.returncode == 0, (loop, out.stderr[-2000:])
        assert out.stdout.rstrip().endswith("alive")
        assert "FatalError: mj_stackAlloc: out of memory" in out.stdout, (loop, out.stdout)
        outputs[loop] = out.stdout
    assert outputs["c"] == outputs["python"]


def test_one_joint_with_averaging_is_bit_identical(monkeypatch: pytest.MonkeyPatch) -> None:
    # one joint: each measurement column is one wide, which numpy would sum in another order
    kwargs = dict(preset="reference", measurement_averaging=8, state_variant="classical",
                  locked_joints=("A2", "A3", "A4", "A5", "A6", "A7"))
    env_c, env_p = _make(monkeypatch, "c", **kwargs), _make(monkeypatch, "oracle", **kwargs)
    assert env_c.robot.nq == 1 and env_c._plant.sensing.measurement_averaging == 8
    _compare(env_c.reset(seed=2), env_p.reset(seed=2), 0)
    rng = np.random.default_rng(0)
    noise = []
    for k in range(1, 301):  # past a noise refill (1000 cycles)
        action = rng.uniform(-20.0, 20.0, 1)
        out_c, out_p = env_c.step(action), env_p.step(action)
        _compare(out_c, out_p, k)
        assert out_c[0]["q"].tobytes() == out_p[0]["q"].tobytes(), k
        plant = env_c._plant
        true_mean = np.mean(plant.q_hist[[(plant.cycle - j) % 128 for j in range(8)]], 0)
        noise.append(out_c[0]["q"] - true_mean)
    # the case exercises the averaged noise: std of a mean of 8 samples of 1 mrad
    assert np.std(noise) == pytest.approx(1e-3 / np.sqrt(8), rel=0.25)


def test_reference_cache_stays_bounded_and_correct(monkeypatch: pytest.MonkeyPatch) -> None:
    from fbmpc_gym.envs import task as task_module

    monkeypatch.setattr(task_module, "REFERENCE_CACHE_SIZE", 600)
    env = PolishingEnv(tilt_deg=0.0)
    obs, _ = env.reset(seed=0)
    hold = np.array(env._plant.tau_init)
    sizes = []
    for _ in range(1600):  # the references of 1600 steps do not fit: the cache starts over
        obs, *_ = env.step(hold)
        sizes.append(len(env.task._cache))
        t = float(obs["time"][0])
        np.testing.assert_array_equal(obs["p_ref"], env.task.position_reference(t))
    assert max(sizes) <= 600 and min(sizes[300:]) >= 250


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
@pytest.mark.parametrize("condim", [1, 3, 4, 6])
def test_tip_force_is_mj_contact_force_bit_for_bit(cone: str, condim: int) -> None:
    # every condim gives the contact's dim (the tip has the priority), both cones the two
    # branches of mj_contactForce; the C force must equal the Python twin on mj_contactForce.
    # v0's tip: the 300 contact steps were counted on it (v1's, under a pyramidal cone, has 289)
    from fbmpc_gym.envs.plant import tip_contact_force

    env = PolishingEnv(version=0, max_contact_force=5000.0)
    m, d, tip = env.model, env.data, env.scene.tip_geom
    m.opt.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if cone == "elliptic"
                  else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    m.geom_condim[tip] = condim
    policy = DownPusher(env, seed=5, depth=0.01)
    env.reset(seed=1)
    contact_steps, dims = 0, set()
    for k in range(500):
        info = env.step(policy())[-1]
        expected = np.array(plant_oracle.tip_force(m, d, tip))
        _same(info["contact_force"], expected, f"step {k} info['contact_force']")
        _same(tip_contact_force(env.scene, d), expected, f"step {k} tip_contact_force")
        dims.update(d.contact.dim[d.contact.efc_address >= 0].tolist())
        contact_steps += info["contact_force_normal"] > 1.0
    assert contact_steps > 300 and dims == {condim}


def test_tip_force_sign_and_excluded_contacts() -> None:
    from fbmpc_gym.envs.plant import tip_contact_force

    env = PolishingEnv()
    d, tip = env.data, env.scene.tip_geom
    policy = DownPusher(env, seed=5, depth=0.01)
    env.reset(seed=1)
    for _ in range(300):
        env.step(policy())
    assert d.ncon == 1 and tip in d.contact.geom[0].tolist()
    force = tip_contact_force(env.scene, d)
    n = env._normal @ force
    assert 5.0 < n < 500.0, n  # the table pushes back on the tip
    # the frame's force is geom1's on geom2: with the geoms swapped, the tip gets its opposite
    d.contact.geom[0] = d.contact.geom[0][::-1].copy()
    np.testing.assert_array_equal(tip_contact_force(env.scene, d), -force)
    # a contact outside the constraint set (efc_address -1) exerts nothing
    d.contact.efc_address[0] = -1
    np.testing.assert_array_equal(tip_contact_force(env.scene, d), np.zeros(3))
    out = np.full(3, 7.0)
    assert tip_contact_force(env.scene, d, out) is out and not out.any()
    with pytest.raises(ValueError, match=r"out must be a writable C-contiguous float64 array of "
                                         r"shape \(3,\), got float32 \(3,\)"):
        tip_contact_force(env.scene, d, np.zeros(3, dtype=np.float32))


def test_mujoco_header_mismatch_names_the_fix() -> None:
    from fbmpc_gym.envs import _step
    from fbmpc_gym.envs.plant import check_mujoco_headers

    lib = ctypes.CDLL(_step.__file__)
    lib.fbmpc_mujoco_header_version.restype = ctypes.c_int64
    assert lib.fbmpc_mujoco_header_version() == mujoco.mj_version()  # this build's headers
    check_mujoco_headers(mujoco.mj_version(), mujoco.mj_version())
    with pytest.raises(ImportError, match=r"compiled against the MuJoCo headers of version "
                                          r"3002007 \(mjVERSION_HEADER\), but the loaded MuJoCo "
                                          r"is version 4000001 .*--no-build-isolation"):
        check_mujoco_headers(3002007, 4000001)


def test_extension_functions_refuse_address_zero_and_wrong_buffers() -> None:
    from fbmpc_gym.agents.presolve import presolve_functions
    from fbmpc_gym.envs.plant import c_functions

    env_step = c_functions().env_step
    with pytest.raises(ValueError, match="env_step: the truth must be the address of a set-up struct"):
        env_step(0, 0, 0, np.zeros(7), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    functions = presolve_functions()
    with pytest.raises(ValueError, match="the pre-solve state must be the address"):
        functions.step(0, 0.0, np.zeros(12), None, 0.0, None, 0.0, 0.0)
    with pytest.raises(ValueError, match="the pre-solve state must be the address"):
        functions.send(0, 0.0, np.zeros(6), False, False)
    with pytest.raises(TypeError, match="takes 10 arguments, got 2"):
        env_step(0, 0)
    # a real env: the action must be nq float64
    env = gym.make("fbmpc_gym/IiwaPolishing-v0").unwrapped
    env.reset(seed=0)
    plant = env._plant
    with pytest.raises(TypeError, match="env_step: the action must be 6 float64 values"):
        env_step(env._truth.address, plant._c_address, plant.cycle, np.zeros(6, dtype=np.float32),
                 *env._reference())
    with pytest.raises(TypeError, match=r"the action must be 6 float64 values \(a 1-D numpy array\), got list"):
        env_step(env._truth.address, plant._c_address, plant.cycle, [0.0] * 6, *env._reference())
    env.close()
