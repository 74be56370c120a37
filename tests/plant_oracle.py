"""A Python oracle of the env's plant loop (``fbmpc_gym/envs/_step.c``), for the tests.

The product has one implementation of the plant loop, the C extension. This module computes
the same numbers in Python, operation by operation in the same order (each expression as the
C code writes it, IEEE doubles, libm's tanh and sqrt), so that the tests can require the C loop
to match it bit for bit: ``run_period`` (Eq. 31, 33, delays, F/T conversion, ``mj_step``),
``observation`` (Eq. 30, 32, averaging), ``truth_numbers`` (the info numbers, checks and
reward terms), ``tip_force`` (the contact force on the tip) and ``advance`` (one env step: the action check and clip, then those). It reads
and writes the same state arrays as the C code, those of a
:class:`~fbmpc_gym.envs.plant.PerturbedPlant`; :func:`install` makes an env use it.
"""

from __future__ import annotations

import math
import types
from fractions import Fraction
from typing import Sequence

import mujoco
import numpy as np

from fbmpc_gym.envs.plant import _CMD_RING, _RING, PerturbedPlant, c_functions
from fbmpc_gym.envs.plant_config import SIM_DT
from fbmpc_gym.envs.polishing_env import PolishingEnv
from fbmpc_gym.envs.task import Reference


def install(env: PolishingEnv) -> PolishingEnv:
    """Make ``env`` (unwrapped) step, observe and evaluate with this oracle instead of C."""
    plant = env._plant
    plant.run_period = types.MethodType(run_period, plant)
    plant.observation = types.MethodType(observation, plant)
    env._advance = types.MethodType(advance, env)
    env._evaluate = types.MethodType(evaluate, env)
    return env


def run_period(self: PerturbedPlant, tau_d: Sequence[float]) -> None:
    """:func:`c_run_period` with the loop in Python (``mj_step`` raises
    ``mujoco.FatalError`` itself)."""
    c = self.cycle
    cpp = self.cycles_per_period
    if c + cpp + 1 >= self._noise_end:
        self._ensure_noise(c + cpp + 1)
    self.cmd_hist[(c // cpp) % _CMD_RING] = tau_d
    _loop(self)


def c_run_period(self: PerturbedPlant, tau_d: Sequence[float]) -> None:
    """One control period of the C loop alone (``fbmpc_plant_run_period``), without the env
    step's action check and ground truth: the loop the oracle's :func:`run_period` mirrors.

    :raises mujoco.FatalError: if MuJoCo gave up inside ``mj_step`` (its message).
    """
    c = self.cycle
    cpp = self.cycles_per_period
    if c + cpp + 1 >= self._noise_end:
        self._ensure_noise(c + cpp + 1)
    self.cmd_hist[(c // cpp) % _CMD_RING] = tau_d
    if c_functions().run_period(self._c_address, c):
        raise mujoco.FatalError(self.error_message())
    self.cycle = c + cpp


def _loop(self: PerturbedPlant) -> None:
    """``run_period`` of ``_step.c``: the same operations in the same order.

    Rows are read as lists and written back whole: per-element numpy access would be
    several times slower than list arithmetic on 6-vectors.
    """
    m, d = self.model, self.data
    nq = self.nq
    P = self.torque_control.pid_period
    pid = self.torque_control.torque_pid
    kp, ki, kd = self.torque_control.pid_kp, self.torque_control.pid_ki, self.torque_control.pid_kd
    mus, muv = self.actuation.static_friction, self.actuation.viscous_friction
    ds, dm, da = self.sensing.sensing_delay, self.measurement_delay, self.actuation.actuation_delay
    do = int(round(self.actuation.ocp_delay / SIM_DT))
    lim = self.torque_limits.tolist()
    a = self.a.tolist()
    cpp = self.cycles_per_period
    c = self.cycle
    base = self._noise_base
    n_dqa, n_tau = self._noise["dq_act"], self._noise["tau"]
    tau_noise = self.sensing.torque_noise_std > 0
    q_hist, dq_hist, tau_hist = self.q_hist, self.dq_hist, self.tau_hist
    force_hist, taum_hist, cmd_hist = self.force_hist, self.taum_hist, self.cmd_hist
    need_force = self.need_force.tolist()
    integral, err_prev = self.integral.tolist(), self.err_prev.tolist()
    tau_init = self.tau_init.tolist()
    qpos, qvel, ctrl = self._qpos, self._qvel, self._ctrl
    tanh = math.tanh
    rng_idx = range(nq)
    pushes = self.push_table.tolist()
    ripple, cycles_per_rad = (self.actuation.torque_ripple_amplitude,
                              self.actuation.torque_ripple_cycles_per_rad)
    phase = self.ripple_phase.tolist()
    sin = math.sin
    jump = self.stiffness_jump
    filtered = self.sensing.force_filter_cutoff_hz is not None
    coef = self.filter_coef.tolist()
    for _ in range(cpp):
        if c % P == 0:
            jd = (c - do) // cpp
            td = cmd_hist[jd % _CMD_RING].tolist() if jd >= 0 else tau_init
            taum = [0.0] * nq
            if pid:
                meas = tau_hist[(c - dm) % _RING].tolist()
                if tau_noise:
                    nz = n_tau[c - base].tolist()
                    meas = [meas[i] + nz[i] for i in rng_idx]
                for i in rng_idx:
                    e = meas[i] - td[i]
                    integral[i] += e
                    u = td[i] - kp * e - ki * integral[i] - kd * (e - err_prev[i])
                    err_prev[i] = e
                    li = lim[i]
                    taum[i] = li if u > li else (-li if u < -li else u)
            else:
                for i in rng_idx:
                    u = td[i]
                    li = lim[i]
                    taum[i] = li if u > li else (-li if u < -li else u)
            taum_hist[(c // P) % _RING] = taum
        ke = (c - da) // P
        tm = taum_hist[ke % _RING].tolist() if ke >= 0 else tau_init
        dqs = dq_hist[(c - ds) % _RING].tolist()
        nz = n_dqa[c - base].tolist()  # (νdq | b + ντ)
        tau = [0.0] * nq
        qc = q_hist[c % _RING].tolist()
        for i in rng_idx:
            v = dqs[i] + nz[i]
            t = a[i] * tm[i] + nz[nq + i] - mus * tanh(10.0 * v) - muv * v
            if ripple > 0:
                t += ripple * sin(cycles_per_rad * qc[i] + phase[i])
            li = lim[i]
            tau[i] = li if t > li else (-li if t < -li else t)
        tau_hist[c % _RING] = tau
        ctrl[:] = tau
        if len(pushes):
            _apply_pushes(pushes, d.xfrc_applied, c)
        if jump is not None:
            over = -d.qpos[jump.qpos_adr] - jump.depth
            d.qfrc_applied[jump.dof_adr] = jump.added_stiffness * over if over > 0 else 0.0
        mujoco.mj_step(m, d)
        if filtered:
            force_hist[c % _RING] = _filter(coef, self.filter_state, ft_force(self))
        elif need_force[c % cpp]:
            force_hist[c % _RING] = ft_force(self)
        c += 1
        q_hist[c % _RING] = qpos
        dq_hist[c % _RING] = qvel
    self.integral[:] = integral
    self.err_prev[:] = err_prev
    self.cycle = c
    if self.kinematics:
        mujoco.mj_kinematics(m, d)


def _filter(k: list[float], state: np.ndarray, x: list[float]) -> list[float]:
    """``filter_force`` of ``_step.c``: one Butterworth sample per axis (transposed direct
    form II)."""
    y = [0.0] * 3
    for j in range(3):
        z0, z1 = state[j].tolist()
        out = k[0] * x[j] + z0
        state[j] = [k[1] * x[j] - k[3] * out + z1, k[2] * x[j] - k[4] * out]
        y[j] = out
    return y


def _apply_pushes(pushes: list[list[float]], xfrc: np.ndarray, c: int) -> None:
    """``apply_pushes`` of ``_step.c``: zero the pushed bodies' rows, then add the wrench of
    every push whose window holds cycle c."""
    for row in pushes:
        xfrc[int(row[0])] = 0.0
    for row in pushes:
        if row[1] <= c < row[2]:
            w = xfrc[int(row[0])]
            w[:] = [w[j] + row[3 + j] for j in range(6)]


def _average(self: PerturbedPlant, hist: np.ndarray, noise: np.ndarray, delay: int, width: int) -> np.ndarray:
    T = self.cycle
    base = self._noise_base
    if self.sensing.measurement_averaging == 1:
        return hist[(T - delay) % _RING] + noise[T - base, :width]
    acc = np.zeros(width)
    for k in range(self.sensing.measurement_averaging):
        acc += hist[(T - k - delay) % _RING]
    # the noise rows summed oldest first, one by one: numpy's sum reorders a single column
    rows = noise[T - base - self.sensing.measurement_averaging + 1 : T - base + 1, :width]
    nz = rows[0].copy()
    for row in rows[1:]:
        nz += row
    acc += nz
    return acc / self.sensing.measurement_averaging

def measured_q(self: PerturbedPlant) -> np.ndarray:
    """q̂ at the current instant, rad, shape (nq,)."""
    return _average(self, self.q_hist, self._noise["q"], self.sensing.sensing_delay, self.nq)

def measured_dq(self: PerturbedPlant) -> np.ndarray:
    """dq̂ at the current instant, rad/s, shape (nq,)."""
    return _average(self, self.dq_hist, self._noise["dq_act"], self.sensing.sensing_delay, self.nq)

def measured_tau(self: PerturbedPlant) -> np.ndarray:
    """Measured joint torque τ̂ (delay max(δs, 1) cycles), N·m, shape (nq,)."""
    return _average(self, _sensed_tau(self), self._noise["tau"], self.measurement_delay, self.nq)

def measured_force(self: PerturbedPlant) -> np.ndarray:
    """Measured contact force λ̂ (world, table on tool), N, shape (3,)."""
    return _average(self, self.force_hist, self._noise["force"], self.measurement_delay, 3)


def _sensed_tau(self: PerturbedPlant) -> np.ndarray:
    """The torque history as the joint-torque sensor reads it: scale·τ + bias per sample."""
    s = self.sensing
    if s.torque_sensor_scale == 1.0 and s.torque_sensor_bias == 0.0:
        return self.tau_hist
    return s.torque_sensor_scale * self.tau_hist + s.torque_sensor_bias


def observation(self: PerturbedPlant, extra: Sequence[float]) -> np.ndarray:
    """``PerturbedPlant.observation`` (``fbmpc_plant_observe`` of ``_step.c``)."""
    T = self.cycle
    if self.sensing.measurement_averaging == 1:
        # The delayed samples plus the noise of this instant, on every entry.
        i, j = (T - self.sensing.sensing_delay) % _RING, (T - self.measurement_delay) % _RING
        rows = {"q": self.q_hist[i], "dq": self.dq_hist[i], "tau": _sensed_tau(self)[j],
                "force": self.force_hist[j]}
    else:
        rows = {"q": measured_q, "dq": measured_dq, "tau": measured_tau, "force": measured_force}
    extra = list(extra)
    flat: list[float] = []
    for key, n in self._obs_layout:
        if key in rows:
            row = rows[key]
            flat += (row if self.sensing.measurement_averaging == 1 else row(self))[:n].tolist()
        else:
            flat += [extra[c] for c in self._extra_columns[key]]
    arr = np.array(flat)
    if self.sensing.measurement_averaging == 1:
        arr += self._obs_noise[T - self._noise_base]
    return arr


def ft_force(self: PerturbedPlant) -> list[float]:
    """Contact force from the F/T sensor of the current ``data`` (no noise), N, world.

    The sensor gives the force of the arm on the tool in the sensor frame; the table's force
    on the tool is λ = −R·f − m_tool·g (tool weight removed; while the tool accelerates, its
    inertia m_tool·a is included, as on a real sensor).
    """
    f0, f1, f2 = self._ft_sens.tolist()
    r = self._ft_xmat.tolist()
    w = self.tool_weight.tolist()
    return [
        -(r[0] * f0 + r[1] * f1 + r[2] * f2) + w[0],
        -(r[3] * f0 + r[4] * f1 + r[5] * f2) + w[1],
        -(r[6] * f0 + r[7] * f1 + r[8] * f2) + w[2],
    ]


def _fma(a: float, b: float, c: float) -> float:
    """a·b + c rounded once, as C's fma: exact rational arithmetic, then CPython's correctly
    rounded int division (``math.fma`` from Python 3.13 on)."""
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return a * b + c
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def tip_force(model: mujoco.MjModel, data: mujoco.MjData, tip: int) -> list[float]:
    """``fbmpc_tip_force``: the force on geom ``tip`` (N, world) from ``mujoco.mj_contactForce``
    of each of its contacts in the constraint set, through the rows of the contact frame
    (fma(f2, r2, fma(f1, r1, f0·r0)) for condim >= 3), summed in contact order."""
    out = [0.0, 0.0, 0.0]
    con = data.contact
    buf = np.zeros(6)
    for i in range(data.ncon):
        g1, g2 = con.geom[i].tolist()
        if (g1 != tip and g2 != tip) or int(con.efc_address[i]) < 0:
            continue
        mujoco.mj_contactForce(model, data, i, buf)
        f = buf.tolist()
        r = con.frame[i].tolist()
        for j in range(3):
            if int(con.dim[i]) >= 3:
                w = _fma(f[2], r[6 + j], _fma(f[1], r[3 + j], f[0] * r[j]))
            else:
                w = f[0] * r[j]
            out[j] = out[j] + w if g2 == tip else out[j] - w
    return out


def truth_numbers(self: PolishingEnv, ref: Reference) -> tuple[int, list[float]]:
    """``fbmpc_truth_eval``: the status (0, 1 non-finite or unstable, 2 joint limit) and the
    numbers of :attr:`GroundTruthKernel.out`."""
    plant, truth = self._plant, self._truth
    cycle = plant.cycle
    p = self.data.site_xpos[self.scene.contact_site].tolist()
    rx, ry, rz = ref.p_ref
    ex, ey, ez = p[0] - rx, p[1] - ry, p[2] - rz
    t1, t2 = self._tangents.tolist()
    e1 = t1[0] * ex + t1[1] * ey + t1[2] * ez
    e2 = t2[0] * ex + t2[1] * ey + t2[2] * ez
    tau_d = plant.cmd_hist[(cycle // plant.cycles_per_period - 1) % _CMD_RING].tolist()
    acc = 0.0
    for v, w in zip(tau_d, truth._inv_lim2.tolist()):
        acc += v * v * w
    ratio = [abs(v) * w for v, w in zip(self.data.qvel.tolist(), truth._inv_vel_lim.tolist())]
    status = 0
    qpos = self.data.qpos.tolist()
    if truth.instability_count() != truth._warn_base or not (
        math.isfinite(sum(qpos)) and math.isfinite(sum(self.data.qvel.tolist()))
    ):
        status = 1
    else:
        for x, lo, hi in zip(qpos, *truth._jnt_range.tolist()):
            if x < lo or x > hi:
                status = 2
                break
    numbers = (tip_force(self.model, self.data, self.scene.tip_geom) + p + [e1, e2] + plant.tau_hist[(cycle - 1) % _RING].tolist()
               + tau_d + [math.sqrt(e1 * e1 + e2 * e2), acc] + ratio)
    return status, numbers


def evaluate(self: PolishingEnv, ref: Reference) -> int:
    """``PolishingEnv._evaluate``: ground-truth numbers and observation of the instant."""
    plant = self._plant
    plant._obs_out[:] = observation(plant, ref)
    status, numbers = truth_numbers(self, ref)
    self._truth.out[:] = numbers
    return status


def advance(self: PolishingEnv, action: np.ndarray, ref: Reference) -> tuple[int, int, str | None]:
    """``PolishingEnv._advance`` (``fbmpc_env_step``): check and clip the action, run the
    period, evaluate the new instant."""
    plant = self._plant
    values = action.tolist()
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"action must be finite, got {values} (component {i})")
    clipped = 0
    for i, (v, li) in enumerate(zip(values, plant.torque_limits.tolist())):
        u = li if v > li else (-li if v < -li else v)
        clipped += u != v
        values[i] = u
    try:
        plant.run_period(values)  # the oracle loop once installed
    except mujoco.FatalError as exc:
        return clipped, 0, str(exc)
    return clipped, evaluate(self, ref), None
