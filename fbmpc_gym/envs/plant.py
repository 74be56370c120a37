"""The simulated robot as the controller sees it: MuJoCo plus the perturbations of Eq. 30-33.

:class:`PerturbedPlant` steps one control period at a time in C (``_step.c``, the extension
built at install), :class:`GroundTruthKernel` binds the env's ground-truth kernel to the same data,
and :func:`tip_contact_force` reads the tip's contact force. The model and its parameters are
described in :mod:`fbmpc_gym.envs.plant_config`.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import mujoco
import numpy as np

from fbmpc_gym._extensions import c_struct, load_extension, missing_message
from fbmpc_gym.envs.disturbances import PUSH_COLUMNS
from fbmpc_gym.envs.plant_config import (
    MAX_DELAY_CYCLES,
    NOISE_CHUNK,
    SIM_DT,
    ActuationConfig,
    SensingConfig,
    StiffnessJump,
    TorqueControlConfig,
    butterworth,
)
from fbmpc_gym.envs.scene import Scene

__all__ = ["GroundTruthKernel", "PerturbedPlant", "c_functions", "tip_contact_force"]

_RING = 128  # history length, cycles; > MAX_DELAY_CYCLES + cycles per period
_CMD_RING = 16  # command history length, control periods; > largest OCP delay (40 cycles) / 4 + 1

EXTENSION = "fbmpc_gym.envs._step"
"""The extension module of the plant loop (``_step.c``), built when the package is installed."""
EXTENSION_MISSING = missing_message(EXTENSION, "fbmpc_gym/envs/_step.c", "the env's plant loop")
MUJOCO_MISMATCH = (
    "the env's plant loop {extension} was compiled against the MuJoCo headers of version "
    "{built} (mjVERSION_HEADER), but the loaded MuJoCo is version {loaded} (mujoco.mj_version()):"
    " their mjData layouts may differ. Rebuild the extension against the installed mujoco: "
    "`python -m pip install --no-build-isolation -e .` in the source tree"
)


class CFunctions(NamedTuple):
    """The functions of ``_step.c``, its struct mirrors, and the MuJoCo functions it calls."""

    run_period: Any
    """``fbmpc_plant_run_period(plant*, cycle) -> status``."""
    observe: Any
    """``fbmpc_plant_observe(plant*, T)``."""
    force: Any
    """``fbmpc_plant_force(plant*, out*)``."""
    truth: Any
    """``fbmpc_truth_eval(truth*, plant*, T, rx, ry, rz) -> status`` (the env's)."""
    env_step: Any
    """The module function ``env_step(truth address, plant address, c, action, *reference)
    -> packed code`` (``fbmpc_env_step``; see :meth:`PerturbedPlant.step`)."""
    plant_struct: type
    """ctypes mirror of ``fbmpc_plant`` (from its layout table)."""
    truth_struct: type
    """ctypes mirror of ``fbmpc_truth`` (from its layout table)."""
    mj_step: int
    """Address of ``mj_step``."""
    mj_kinematics: int
    """Address of ``mj_kinematics``."""
    user_error: int
    """Address of the ``mju_user_error`` handler slot."""
    error_message: Any
    """``fbmpc_plant_error() -> const char*``: the last trapped MuJoCo error."""
    tip_force: Any
    """``fbmpc_tip_force(mj_contactForce, model*, data*, tip, out*)``."""
    mj_contact_force: int
    """Address of ``mj_contactForce``."""


def _mujoco_library() -> ctypes.CDLL:
    """The libmujoco the bindings use: the wheel ships it next to them, and dlopen of a file
    already loaded returns that library (the C loop must step the very library that owns the
    mjModel/mjData)."""
    directory = Path(mujoco.__file__).parent
    version = mujoco.mj_versionString()
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        for path in sorted(directory.glob(pattern)):
            try:
                lib = ctypes.CDLL(str(path))
                lib.mj_versionString.restype = ctypes.c_char_p
                if lib.mj_versionString().decode() == version:
                    return lib
            except (OSError, AttributeError):
                continue
    raise RuntimeError(f"no MuJoCo {version} library found in {directory}")


def check_mujoco_headers(built: int, loaded: int) -> None:
    """Check that the plant loop was compiled against the headers of the loaded MuJoCo
    (``mjVERSION_HEADER`` against ``mujoco.mj_version()``): it reads mjData and mjContact with
    their layout.

    :raises ImportError: if the versions differ (the message names the fix).
    """
    if built != loaded:
        raise ImportError(MUJOCO_MISMATCH.format(extension=EXTENSION, built=built, loaded=loaded))


@functools.lru_cache(maxsize=None)
def c_functions() -> CFunctions:
    """The functions of the extension module :data:`EXTENSION`, loaded once per process.

    :raises ImportError: if the extension is not built (:data:`EXTENSION_MISSING`).
    """
    module, lib = load_extension(EXTENSION, EXTENSION_MISSING)
    header_version = lib.fbmpc_mujoco_header_version
    header_version.argtypes, header_version.restype = [], ctypes.c_int64
    check_mujoco_headers(header_version(), mujoco.mj_version())
    run = lib.fbmpc_plant_run_period
    run.argtypes, run.restype = [ctypes.c_void_p, ctypes.c_int64], ctypes.c_int64
    error_message = lib.fbmpc_plant_error
    error_message.argtypes, error_message.restype = [], ctypes.c_char_p
    observe = lib.fbmpc_plant_observe
    observe.argtypes, observe.restype = [ctypes.c_void_p, ctypes.c_int64], None
    force = lib.fbmpc_plant_force
    force.argtypes, force.restype = [ctypes.c_void_p, ctypes.c_void_p], None
    truth = lib.fbmpc_truth_eval
    truth.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_double,
                      ctypes.c_double, ctypes.c_double]
    truth.restype = ctypes.c_int64
    env_step = module.env_step
    tip_force = lib.fbmpc_tip_force
    tip_force.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
                          ctypes.c_void_p]
    tip_force.restype = None
    mj = _mujoco_library()
    address = ctypes.c_void_p
    return CFunctions(
        run, observe, force, truth, env_step,
        c_struct(lib, "fbmpc_plant_layout"), c_struct(lib, "fbmpc_truth_layout"),
        ctypes.cast(mj.mj_step, address).value,
        ctypes.cast(mj.mj_kinematics, address).value,
        ctypes.addressof(ctypes.c_void_p.in_dll(mj, "mju_user_error")),
        error_message, tip_force, ctypes.cast(mj.mj_contactForce, address).value,
    )


def tip_contact_force(scene: Scene, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
    """Force exerted by the table (and anything else touching it) on the ball tip, N, world frame.

    Sums MuJoCo's contact forces (``mj_contactForce``) over the contacts involving the tip
    geom. MuJoCo computes them at the start of a step: after ``mj_step`` this is the force of
    the step just taken. Its component along the table normal is positive while the tool pushes
    on the table. This is the plant loop's C function (``fbmpc_tip_force`` in ``_step.c``), the
    one the env's ground truth (``info["contact_force"]``) comes from.

    :param data: an ``MjData`` of ``scene.model``.
    :param out: optional preallocated output, C-contiguous float64 of shape (3,).
    :return: force, shape (3,), N (``out`` when given).
    :raises ValueError: if ``out`` is not a C-contiguous float64 array of shape (3,).
    """
    if out is None:
        out = np.empty(3)
    elif not (isinstance(out, np.ndarray) and out.shape == (3,) and out.dtype == np.float64
              and out.flags.c_contiguous and out.flags.writeable):
        raise ValueError("out must be a writable C-contiguous float64 array of shape (3,), got "
                         f"{getattr(out, 'dtype', type(out).__name__)} "
                         f"{getattr(out, 'shape', '')}")
    fns = c_functions()
    fns.tip_force(fns.mj_contact_force, scene.model._address, data._address, scene.tip_geom,
                  out.ctypes.data)
    return out


def _address(array: np.ndarray) -> int:
    """Address of a C-contiguous float64/int64 array's data (checked: the C loop relies on it)."""
    if not array.flags.c_contiguous or array.dtype.itemsize != 8:
        raise ValueError(f"the C loop needs C-contiguous 8-byte arrays, got {array.dtype} "
                         f"strides {array.strides}")
    return array.ctypes.data


class PerturbedPlant:
    """The robot as the controller sees it: MuJoCo plus Eq. 30-33, stepped one control period
    at a time.

    The per-cycle loop (Eq. 31, 33, delays, F/T conversion, ``mj_step``) and the observation
    run in C (``_step.c``, the extension :data:`EXTENSION` built at install time), calling
    MuJoCo directly on the same ``model``/``data``. The state they read and write lives in
    numpy arrays here: histories are rings of ``_RING`` cycles (row ``k % _RING`` holds
    instant k). Noise is pre-drawn in batches.

    :param model: compiled MuJoCo scene; its first ``nq`` dofs are the robot joints, with one
        motor each (``ctrl`` in N·m).
    :param data: its data.
    :param nq: number of robot joints.
    :param joint_indices: each joint's reference joint in A1..A7 (for per-joint noise).
    :param noise_scale: per-joint factor of the 7-value noise table (the arm's torque scale,
        :func:`fbmpc_gym.robots.torque_scale`); None: 1.
    :param torque_limits: (nq,) N·m.
    :param ft_site: site id of the F/T sensor; ``ft_force_adr`` its force's ``sensordata``
        address; ``tool_mass`` the mass it carries (kg), removed from the reading.
    :param cycles_per_period: simulation cycles per control period (4 for 2 ms).
    :param measure_force: whether the force history is needed (else it is not updated).
    :param kinematics: run ``mj_kinematics`` after each period (``data``'s positions, e.g.
        ``site_xpos``, then describe the state at the end of the period, not one cycle before).
    :param stiffness_jump: the compliant tip's stiffening past a compression, or None.
    :raises ImportError: if the extension is not built.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        nq: int,
        joint_indices: Sequence[int],
        torque_limits: np.ndarray,
        sensing: SensingConfig,
        actuation: ActuationConfig,
        torque_control: TorqueControlConfig,
        ft_site: int,
        ft_force_adr: int,
        tool_mass: float,
        cycles_per_period: int = 4,
        measure_force: bool = True,
        kinematics: bool = False,
        stiffness_jump: StiffnessJump | None = None,
        noise_scale: Sequence[float] | None = None,
    ) -> None:
        self.model = model
        self.data = data
        self.nq = nq
        self.sensing = sensing
        self.actuation = actuation
        self.torque_control = torque_control
        self.cycles_per_period = cycles_per_period
        self.act_noise_std = actuation.actuation_noise_for(joint_indices, noise_scale)
        """ντ std of the active joints, N·m, shape (nq,)."""
        self.ft_site = ft_site
        self.ft_force_adr = ft_force_adr
        self.measure_force = measure_force
        self.kinematics = bool(kinematics)
        self.stiffness_jump = stiffness_jump
        ds = sensing.sensing_delay
        navg = sensing.measurement_averaging
        self.measurement_delay = dm = max(ds, 1)
        """Delay of the torque and force measurements, cycles: max(sensing_delay, 1)."""
        if max(ds, actuation.actuation_delay) + navg + cycles_per_period > MAX_DELAY_CYCLES:
            raise ValueError(
                f"sensing_delay (or actuation_delay) + measurement_averaging + "
                f"{cycles_per_period} must not exceed {MAX_DELAY_CYCLES} cycles, got "
                f"{max(ds, actuation.actuation_delay)} + {navg}"
            )
        self._obs_layout: tuple[tuple[str, int], ...] | None = None
        self._obs_noise: np.ndarray | None = None
        self._noise: dict[str, np.ndarray] = {}
        self._noise_base = 0
        self._noise_end = 0
        self._rng: np.random.Generator | None = None
        self.cycle = 0
        """The current instant, simulation cycles since reset."""
        # The state the C loop reads and writes; allocated once (it holds their addresses).
        self.torque_limits = np.array(torque_limits, dtype=float)
        """τmax, N·m, shape (nq,)."""
        self.tool_weight = -tool_mass * np.array(model.opt.gravity, dtype=float)
        """-m_tool·g, N, world, shape (3,)."""
        self.need_force = np.zeros(cycles_per_period, dtype=np.int64)
        """Whether the force sample of cycle c is kept, by c % cycles_per_period: those an
        observation at a period boundary averages."""
        if measure_force:
            for k in range(navg):
                self.need_force[(-dm - k) % cycles_per_period] = 1
        self.a = np.ones(nq)
        """Actuation gains a of the episode, shape (nq,)."""
        self.b = np.zeros(nq)
        """Actuation offsets b of the episode, N·m, shape (nq,)."""
        self.tau_init = np.zeros(nq)
        """Gravity-compensation torque of the initial state, N·m, shape (nq,)."""
        self.q_hist = np.zeros((_RING, nq))
        """q at instant k in row k % _RING, rad."""
        self.dq_hist = np.zeros((_RING, nq))
        """dq at instant k in row k % _RING, rad/s."""
        self.tau_hist = np.zeros((_RING, nq))
        """τ̂ applied during cycle k (from instant k) in row k % _RING, N·m."""
        self.force_hist = np.zeros((_RING, 3))
        """λ (no noise) of cycle k in row k % _RING, N; only the rows observations need."""
        self.taum_hist = np.zeros((_RING, nq))
        """τm of PID tick j in row j % _RING, N·m."""
        self.cmd_hist = np.zeros((_CMD_RING, nq))
        """τd of control period j in row j % _CMD_RING, N·m."""
        self.integral = np.zeros(nq)
        """PID error sum Σe, N·m."""
        self.err_prev = np.zeros(nq)
        """PID error of the previous tick, N·m."""
        self.action = np.zeros(nq)
        """A buffer for an action converted to float64 (nq,), N·m (the env's checks write it)."""
        self.push_table = np.zeros((0, PUSH_COLUMNS))
        """The external wrenches (:func:`~fbmpc_gym.envs.disturbances.push_table`), set by
        :meth:`set_pushes`."""
        self.ripple_phase = np.zeros(nq)
        """Torque-ripple phase φ per joint of the episode, rad (set by :meth:`reset`)."""
        cutoff = sensing.force_filter_cutoff_hz
        self.filter_coef = butterworth(cutoff, 1.0 / SIM_DT) if cutoff is not None else np.zeros(5)
        """F/T Butterworth coefficients (b0, b1, b2, a1, a2); zeros without the filter."""
        self.filter_state = np.zeros((3, 2))
        """Its state per axis, N."""
        if cutoff is not None:
            self.need_force[:] = 1  # the filter sees every cycle
        self._bind()

    _UNPICKLED = ("_qpos", "_qvel", "_ctrl", "_xfrc", "_ft_sens", "_ft_xmat", "_c_plant", "_c_address",
                  "_c_error", "_c_observe", "_c_force", "_c_step")

    def _bind(self) -> None:
        """Views into ``data`` and the C loop's state (rebuilt after unpickling)."""
        d, nq, a = self.data, self.nq, self.ft_force_adr
        self._qpos = d.qpos[:nq]
        self._qvel = d.qvel[:nq]
        self._ctrl = d.ctrl[:nq]
        self._xfrc = d.xfrc_applied
        self._ft_sens = d.sensordata[a : a + 3]
        self._ft_xmat = d.site_xmat[self.ft_site]
        fns = c_functions()
        s = fns.plant_struct(
            **self._c_parameters(fns.plant_struct),
            mj_step=fns.mj_step, mj_kinematics=fns.mj_kinematics, user_error=fns.user_error,
            model=self.model._address, data=d._address,
            qpos=_address(self._qpos), qvel=_address(self._qvel), ctrl=_address(self._ctrl),
            ft_sens=_address(self._ft_sens), ft_xmat=_address(self._ft_xmat),
            tool_weight=_address(self.tool_weight), lim=_address(self.torque_limits),
            a=_address(self.a), tau_init=_address(self.tau_init),
            need_force=_address(self.need_force),
            q_hist=_address(self.q_hist), dq_hist=_address(self.dq_hist),
            tau_hist=_address(self.tau_hist), force_hist=_address(self.force_hist),
            taum_hist=_address(self.taum_hist), cmd_hist=_address(self.cmd_hist),
            integral=_address(self.integral), err_prev=_address(self.err_prev),
            xfrc=_address(self._xfrc),
            ripple_phase=_address(self.ripple_phase), filter_coef=_address(self.filter_coef),
            filter_state=_address(self.filter_state),
            force_filter=int(self.sensing.force_filter_cutoff_hz is not None),
            torque_sensor=int(self.sensing.torque_sensor_scale != 1.0
                              or self.sensing.torque_sensor_bias != 0.0),
            **self._jump_fields(),
            push_table=_address(self.push_table), n_push=len(self.push_table), nq=nq, cpp=self.cycles_per_period, ring=_RING, cmd_ring=_CMD_RING,
            kinematics=int(self.kinematics), measurement_delay=self.measurement_delay,
            sim_dt=SIM_DT,
        )
        self._c_plant = s
        self._c_address = ctypes.addressof(s)
        self._c_error = fns.error_message
        self._c_observe = fns.observe
        self._c_force = fns.force
        self._c_step = fns.env_step
        self._bind_noise()

    def _jump_fields(self) -> dict[str, Any]:
        """The stiffness-jump fields of the C struct (pointers into ``data``)."""
        jump = self.stiffness_jump
        if jump is None:
            return dict(stiffness_jump=0)
        return dict(stiffness_jump=1, slide_qpos=_address(self.data.qpos[jump.qpos_adr:]),
                    slide_qfrc=_address(self.data.qfrc_applied[jump.dof_adr:]),
                    jump_depth=jump.depth, jump_stiffness=jump.added_stiffness)

    def _c_parameters(self, struct: type) -> dict[str, Any]:
        """The plant parameters the C struct has a field for, by their one name."""
        names = {name for name, _ in struct._fields_}
        return {name: getattr(config, name) for config in (self.sensing, self.actuation,
                                                           self.torque_control)
                for name in (f.name for f in dataclasses.fields(config)) if name in names}

    def _bind_noise(self) -> None:
        """Point the C loop at the current noise arrays and observation layout."""
        s = self._c_plant
        if self._noise:
            s.noise_dq_act = _address(self._noise["dq_act"])
            s.noise_tau = _address(self._noise["tau"])
            s.noise_base = self._noise_base
        if self._obs_layout is not None:
            s.obs_kind = _address(self._obs_kind)
            s.obs_index = _address(self._obs_index)
            s.obs_extra = _address(self._obs_extra)
            s.extra_width = len(self._obs_extra)
            s.obs_out = _address(self._obs_out)
            s.obs_width = len(self._obs_kind)
            if self._obs_noise is not None:
                s.obs_noise = _address(self._obs_noise)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in self._UNPICKLED:  # views into data and ctypes objects: rebuilt after unpickling
            state.pop(key)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def set_pushes(self, table: np.ndarray) -> None:
        """Apply the external wrenches of ``table`` (rows of
        :func:`~fbmpc_gym.envs.disturbances.push_table`) from the next period on; an empty
        table applies none (and leaves ``xfrc_applied`` alone)."""
        table = np.ascontiguousarray(table, dtype=float).reshape(-1, PUSH_COLUMNS)
        self.push_table = table
        self._c_plant.push_table = _address(table)
        self._c_plant.n_push = len(table)

    # ---------------------------------------------------------------- reset and noise
    def reset(self, rng: np.random.Generator, a: np.ndarray, b: np.ndarray,
              ripple_phase: np.ndarray | None = None) -> None:
        """Start an episode from the current ``data`` state (``mj_forward`` done by the caller).

        :param rng: generator all noise is drawn from.
        :param a: actuation gains (nq,); ``b``: offsets (nq,) N·m.
        :param ripple_phase: torque-ripple phases (nq,) rad; None: 0.
        """
        self.a[:] = a
        self.b[:] = b
        self.ripple_phase[:] = 0.0 if ripple_phase is None else ripple_phase
        self._rng = rng
        self.cycle = 0
        # Gravity-compensation torque of the initial state (dq = 0): qfrc_bias. Hold it in the
        # motors and recompute, so that the first F/T reading is that of a robot held still.
        self.tau_init[:] = self.data.qfrc_bias[: self.nq]
        self._ctrl[:] = self.tau_init
        mujoco.mj_forward(self.model, self.data)
        self.q_hist[:] = self._qpos
        self.dq_hist[:] = self._qvel
        self.tau_hist[:] = self.tau_init
        self._c_force(self._c_address, _address(self.force_hist))
        self.force_hist[:] = self.force_hist[0]
        # the filter starts at rest on the first reading (its steady state: output = input)
        b0, _, b2, _, a2 = self.filter_coef.tolist()
        x0 = self.force_hist[0]
        self.filter_state[:, 0] = (1.0 - b0) * x0
        self.filter_state[:, 1] = (b2 - a2) * x0
        if self.stiffness_jump is not None:
            self.data.qfrc_applied[self.stiffness_jump.dof_adr] = 0.0
        self.cmd_hist[:] = self.tau_init
        self.taum_hist[:] = self.tau_init
        self.integral[:] = 0.0
        self.err_prev[:] = 0.0
        # Noise rows start at instant 1 - averaging, so that the averaged observations of the
        # first cycles also average `averaging` noise samples (the history before instant 0
        # is the initial state). Averaging 1: rows start at instant 0.
        self._noise_base = 1 - self.sensing.measurement_averaging
        self._noise_end = self._noise_base
        self._noise = {}
        self._ensure_noise(self.cycles_per_period + 1)

    def _ensure_noise(self, upto: int) -> None:
        """Make noise rows available for instants [upto - 64, upto].

        Streams (rows per instant): ``"dq_act"`` = (νdq | b + ντ) (2·nq), ``"q"`` (nq),
        ``"tau"`` (nq), ``"force"`` (3). Drawn in this order, NOISE_CHUNK rows at a time.
        """
        if self._rng is None:
            raise RuntimeError("step() was called before reset(): call env.reset() first (the "
                               "episode's state and noise are drawn there)")
        while self._noise_end <= upto:
            rng, n, nq = self._rng, NOISE_CHUNK, self.nq
            s = self.sensing
            new = {
                "dq_act": np.hstack([
                    rng.standard_normal((n, nq)) * s.dq_noise_std,
                    rng.standard_normal((n, nq)) * self.act_noise_std + self.b,
                ]),
                "q": rng.standard_normal((n, nq)) * s.q_noise_std,
                "tau": rng.standard_normal((n, nq)) * s.torque_noise_std,
                "force": rng.standard_normal((n, 3)) * s.force_noise_std,
            }
            if not self._noise:
                self._noise = new
            else:
                keep = 64
                self._noise = {k: np.concatenate([self._noise[k][-keep:], v]) for k, v in new.items()}
                self._noise_base = self._noise_end - keep
            self._noise_end = self._noise_base + len(self._noise["q"])
            self._build_observation_noise()
        self._bind_noise()

    _MEASUREMENTS = ("q", "dq", "tau", "force")
    REFERENCE_WIDTH = 6
    """Values of the reference row :meth:`step` and :meth:`observation` take (time s, p̄ x, y,
    z m, λ̄ N, phase: a :class:`~fbmpc_gym.envs.task.Reference`); ``fbmpc_env_step`` reads
    as many."""

    def set_observation_layout(self, layout: Sequence[tuple[str, int]],
                               extra_columns: Mapping[str, Sequence[int]] | None = None) -> None:
        """Declare the flat observation layout, ``(key, size)`` in order, for
        :meth:`observation` and :attr:`observation_noise`: keys ``"q"``, ``"dq"``, ``"tau"``,
        ``"force"`` are the noisy measurements (their first ``size`` components), any other key
        is noise-free: its components are the values at the positions ``extra_columns[key]``
        (each in [0, :attr:`REFERENCE_WIDTH`)) of the reference row given to
        :meth:`observation` and :meth:`step`.

        :raises ValueError: for a noise-free key without its columns, or columns out of range.
        """
        self._obs_layout = tuple((str(k), int(n)) for k, n in layout)
        kind: list[int] = []
        index: list[int] = []
        extra_columns = {} if extra_columns is None else extra_columns
        for key, n in self._obs_layout:
            if key in self._MEASUREMENTS:
                width = 3 if key == "force" else self.nq
                if not 0 <= n <= width:
                    raise ValueError(f"observation entry {key!r} has {width} components, got {n}")
                kind += [self._MEASUREMENTS.index(key)] * n
                index += range(n)
            else:
                columns = [int(c) for c in extra_columns.get(key, ())]
                if len(columns) != n or not all(0 <= c < self.REFERENCE_WIDTH for c in columns):
                    raise ValueError(
                        f"observation entry {key!r} has {n} components: extra_columns[{key!r}] "
                        f"must be {n} positions in [0, {self.REFERENCE_WIDTH}) of the reference "
                        f"row, got {columns}")
                kind += [len(self._MEASUREMENTS)] * n
                index += columns
        self._extra_columns = {key: tuple(extra_columns[key]) for key, _ in self._obs_layout
                               if key not in self._MEASUREMENTS}
        self._obs_kind = np.array(kind, dtype=np.int64)
        self._obs_index = np.array(index, dtype=np.int64)
        # the reference row, or nothing when every entry is a measurement
        self._obs_extra = np.zeros(self.REFERENCE_WIDTH if self._extra_columns else 0)
        self._obs_out = np.zeros(len(kind))
        self._build_observation_noise()
        self._bind_noise()

    def _build_observation_noise(self) -> None:
        if self._obs_layout is None or not self._noise:
            return
        streams = {"q": "q", "dq": "dq_act", "tau": "tau", "force": "force"}
        rows = len(self._noise["q"])
        out = np.zeros((rows, sum(n for _, n in self._obs_layout)))
        col = 0
        for key, n in self._obs_layout:
            if key in streams:
                out[:, col : col + n] = self._noise[streams[key]][:, :n]
            col += n
        self._obs_noise = out

    def observation(self, extra: Sequence[float]) -> np.ndarray:
        """The observation at the current instant in the layout of
        :meth:`set_observation_layout`, a fresh array (width,): the measurements q̂, dq̂, τ̂, λ̂
        (Eq. 30, 32, averaged over ``measurement_averaging`` cycles), and the noise-free
        entries taken from ``extra`` (see :meth:`set_observation_layout`)."""
        if self._obs_noise is None:
            raise RuntimeError("PerturbedPlant.observation needs set_observation_layout and reset")
        self._obs_extra[:] = extra
        self._c_observe(self._c_address, self.cycle)
        return self._obs_out.copy()

    def step(self, action: np.ndarray, truth_address: int, reference: Sequence[float]) -> int:
        """One env step in one C call (``fbmpc_env_step``): ``action`` ((nq,) float64, N·m)
        checked and clipped into the command history, one control period, then the env's
        ground truth (its ``fbmpc_truth`` at ``truth_address``) and the observation at the new
        instant. ``reference`` is that instant's row (time s, p̄ x, y, z m, λ̄ N, phase): p̄ goes
        to the ground truth, the row to the observation's noise-free entries (the layout's
        ``extra_columns`` index it).

        :return: ``-1 - i`` if ``action[i]`` is not finite (nothing changed); else ``clipped +
            256 * status + 65536 * error``: the clipped count, the truth status and whether
            MuJoCo raised an error (:meth:`error_message`; the instant is then not advanced).
        :raises TypeError: if ``action`` is not a 1-D buffer of nq float64.
        """
        c = self.cycle
        cpp = self.cycles_per_period
        if c + cpp + 1 >= self._noise_end:
            self._ensure_noise(c + cpp + 1)
        code = self._c_step(truth_address, self._c_address, c, action, *reference)
        if 0 <= code < 65536:
            self.cycle = c + cpp
        return code

    def error_message(self) -> str:
        """The MuJoCo error of the last failed period in this thread."""
        return self._c_error().decode(errors="replace")


class GroundTruthKernel:
    """The env's ground-truth kernel (``fbmpc_truth_eval`` in ``_step.c``) bound to one env's
    MuJoCo data: after each period it writes into :attr:`out` the contact force, tool position,
    tangential error, applied and desired torque, ‖e_t‖ (m), Σ (τd,i/τmax,i)² and the
    joint-velocity ratios, and returns a status (0 ok, 1 non-finite state, 2 joint limit).

    :param data: the env's ``MjData``; ``site`` the contact site, ``tip_geom`` the tip geom.
    :param nq: robot joints (the first ``nq`` dofs).
    :param joint_range: (2, nq) lower and upper joint limits, rad.
    :param torque_limits: (nq,) τmax, N·m.
    :param velocity_limits: (nq,) joint-velocity limits, rad/s.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, nq: int, site: int,
                 tip_geom: int, joint_range: np.ndarray, torque_limits: np.ndarray,
                 velocity_limits: np.ndarray) -> None:
        self.model, self.data, self.nq = model, data, nq
        self.site, self.tip_geom = site, tip_geom
        self._jnt_range = np.array(joint_range, dtype=float, order="C")
        self._inv_lim2 = 1.0 / (np.asarray(torque_limits, dtype=float) ** 2)
        self._inv_vel_lim = 1.0 / np.asarray(velocity_limits, dtype=float)
        self.tangents = np.zeros(6)
        """The table's two unit tangents (row-major (2, 3)), world; set by the env at reset."""
        self.out = np.zeros(8 + 3 * nq + 2)
        """The kernel's output (see the class docstring), rewritten by every evaluation."""
        self._warn_ids = (int(mujoco.mjtWarning.mjWARN_BADQACC),
                          int(mujoco.mjtWarning.mjWARN_BADQVEL),
                          int(mujoco.mjtWarning.mjWARN_BADQPOS))
        self._warn_base = 0
        self._bind()

    _UNPICKLED = ("_site_pos", "_warn_number", "_state", "address", "_eval")

    def _bind(self) -> None:
        """The C struct over the data's arrays (rebuilt after unpickling: a pickled view would
        come back as a copy, and ctypes objects do not pickle)."""
        d = self.data
        self._site_pos = d.site_xpos[self.site]
        warn = self._warn_number = d.warning.number
        if warn.dtype != np.int32:
            raise RuntimeError(f"mjData.warning.number is {warn.dtype}, expected int32")
        fns = c_functions()
        ids = self._warn_ids
        self._state = fns.truth_struct(
            site_pos=self._site_pos.ctypes.data, qpos=d.qpos.ctypes.data,
            qvel=d.qvel.ctypes.data, jnt_lo=self._jnt_range[0].ctypes.data,
            jnt_hi=self._jnt_range[1].ctypes.data, warn_number=warn.ctypes.data,
            tangents=self.tangents.ctypes.data, inv_lim2=self._inv_lim2.ctypes.data,
            inv_vel_lim=self._inv_vel_lim.ctypes.data,
            out=self.out.ctypes.data, contact_force=fns.mj_contact_force,
            tip_geom=self.tip_geom, nq=self.nq, nq_all=self.model.nq,
            nv_all=self.model.nv, warn_stride=warn.strides[0], warn0=ids[0], warn1=ids[1],
            warn2=ids[2], warn_base=self._warn_base,
        )
        self.address = ctypes.addressof(self._state)
        """Address of the kernel's struct, handed to :meth:`PerturbedPlant.step`."""
        self._eval = fns.truth

    def instability_count(self) -> int:
        """MuJoCo's count of unstable-state warnings (it resets the data when they fire)."""
        number = self._warn_number
        i, j, k = self._warn_ids
        return int(number[i] + number[j] + number[k])

    def start_episode(self) -> None:
        """Count only the unstable-state warnings raised from now on."""
        self._warn_base = self._state.warn_base = self.instability_count()

    def evaluate(self, plant: PerturbedPlant, p_ref: Sequence[float]) -> int:
        """The ground truth of the plant's current instant with position reference ``p_ref``
        (m, world) into :attr:`out`; returns its status."""
        return self._eval(self.address, plant._c_address, plant.cycle, *p_ref)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in self._UNPICKLED:
            state.pop(key)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()
