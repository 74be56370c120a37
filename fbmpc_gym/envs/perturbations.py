"""Sensing, actuation and low-level torque control of the simulated robot (paper Eq. 30-33).

Symbols (per joint unless stated; nq active joints; one *cycle* is one 0.5 ms simulation step):

=========  ========  =============  ============================================================
symbol     shape     unit           meaning
=========  ========  =============  ============================================================
q, dq      (nq,)     rad, rad/s     simulated joint positions and velocities
q̂, dq̂     (nq,)     rad, rad/s     measured: q(t − δs) + νq, dq(t − δs) + νdq          (30)
τd         (nq,)     N·m            desired torque, the env's action, applied δo later
τm         (nq,)     N·m            motor torque output by the low-level controller      (33)
τ̂          (nq,)     N·m            joint torque actually applied, also the measured torque:
                                    a·τm(t − δa) + b − μs·tanh(10·dq̂) − μv·dq̂ + ντ       (31)
λ̂          (3,)      N              measured contact force from the F/T sensor:
                                    λ(t − δs) + νλ                                       (32)
a, b       (nq,)     1, N·m         actuation gain and offset, drawn per episode
δs, δa     int       cycles         sensing and actuation delays
δo         float     s              OCP delay (a multiple of the 0.5 ms cycle)
=========  ========  =============  ============================================================

The low-level PID (Eq. 33) runs every ``period_steps`` cycles (2, i.e. 1 kHz):
τm = τd − KP·e − KI·Σe − KD·Δe with e = τ̂_meas − τd(t − δo), the sum and difference taken per
PID tick (the reference implementation's discrete convention: its gains are per tick, and its
integral has no anti-windup). With the PID off, τm = τd(t − δo). τm and τ̂ are clipped to the
torque limits.

Timing conventions. MuJoCo computes forces (and sensor data) at the start of each step, so the
torque and force measurements always carry at least one cycle of latency: their effective delay
is max(δs, 1) cycles, while q̂ and dq̂ use δs exactly. Before the first command has come through
the OCP delay, τd (and the τm and τ̂ histories) are the gravity-compensation torque of the
initial state, as if the robot had been held still. Measurements may be averaged over the last
``averaging`` cycles (the reference implementation feeds its OCP the mean of 4 samples).

All noise is drawn from the generator given at reset, in batches of ``NOISE_CHUNK`` cycles in
a fixed order, so that a seed reproduces a trajectory exactly.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import mujoco
import numpy as np

__all__ = [
    "ActuationConfig",
    "PRESETS",
    "PerturbedPlant",
    "SensingConfig",
    "TorqueControlConfig",
    "preset",
]

SIM_DT = 0.0005
"""Simulation cycle, s."""
MAX_DELAY_CYCLES = 40
"""Largest sensing/actuation delay plus averaging window accepted, cycles (20 ms)."""
NOISE_CHUNK = 1000
"""Noise is drawn in batches of this many cycles."""
DEFAULT_TORQUE_NOISE_STD = (0.03, 0.03, 0.02, 0.02, 0.01, 0.01, 0.01)
"""Paper's actuation noise std per joint A1..A7 (A7 not given by the paper: 0.01), N·m."""


def _check_nonneg(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_int(name: str, value: int, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int in [{low}, {high}], got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be an int in [{low}, {high}], got {value!r}")


def _check_range(name: str, value: Sequence[float], low: float, high: float) -> None:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise TypeError(
            f"{name} must be a (low, high) pair of numbers in [{low}, {high}], got {value!r}"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and low <= lo <= hi <= high):
        raise ValueError(
            f"{name} must be a (low, high) pair with {low} <= low <= high <= {high}, got {value!r}"
        )


@dataclasses.dataclass(frozen=True)
class SensingConfig:
    """Sensing model (Eq. 30, 32): delays in simulation cycles, noise standard deviations."""

    delay_steps: int = 1
    """Sensing delay δs, simulation cycles (0.5 ms each), in [0, 32]. Paper: 1."""
    q_noise_std: float = 1e-3
    """Std of the joint-position noise νq, rad. Paper: 1e-3."""
    dq_noise_std: float = 1e-3
    """Std of the joint-velocity noise νdq, rad/s (also enters the friction model). Paper: 1e-3."""
    torque_noise_std: float = 0.0
    """Std of an extra noise on the measured joint torque τ̂, N·m, >= 0. Default 0: τ̂ already
    carries the actuation noise ντ."""
    force_noise_std: float = 0.01
    """Std of the contact-force noise νλ, N, per world axis. Paper: 0.01."""
    averaging: int = 1
    """Number of most recent cycles averaged in each observation, in [1, 8]. Reference
    implementation: 4 (the mean of the 4 samples of one control period)."""

    def __post_init__(self) -> None:
        _check_int("delay_steps", self.delay_steps, 0, 32)
        for name in ("q_noise_std", "dq_noise_std", "torque_noise_std", "force_noise_std"):
            _check_nonneg(name, getattr(self, name))
        _check_int("averaging", self.averaging, 1, 8)


@dataclasses.dataclass(frozen=True)
class ActuationConfig:
    """Actuation model (Eq. 31) and OCP delay: bias ranges, friction, noise and delays."""

    gain_range: tuple[float, float] = (0.8, 1.2)
    """Range of the per-joint actuation gain a ~ U[low, high], unitless, within [0.1, 3]. Paper:
    (0.8, 1.2). Set low = high for a fixed gain."""
    offset_range: tuple[float, float] = (-2.0, 2.0)
    """Range of the per-joint actuation offset b ~ U[low, high], N·m, within [-50, 50]. Paper:
    (-2, 2); reference implementation: (2, 2)."""
    torque_noise_std: float | tuple[float, ...] = DEFAULT_TORQUE_NOISE_STD
    """Std of the actuation noise ντ, N·m: one number for every joint, or 7 numbers for joints
    A1..A7 (the active ones are used). Paper: (0.03, 0.03, 0.02, 0.02, 0.01, 0.01)."""
    static_friction: float = 1.0
    """Static joint friction μs in μs·tanh(10·dq̂), N·m, >= 0. Paper: 1."""
    viscous_friction: float = 0.5
    """Viscous joint friction μv in μv·dq̂, N·m·s/rad, >= 0. Paper: 0.5."""
    delay_steps: int = 1
    """Actuation delay δa on τm, simulation cycles, in [0, 32]. Paper: δs = 1."""
    ocp_delay: float = 0.005
    """OCP delay δo after which a commanded τd takes effect, s, a multiple of 0.5 ms in
    [0, 0.02]. Paper: 0.005."""

    def __post_init__(self) -> None:
        _check_range("gain_range", self.gain_range, 0.1, 3.0)
        _check_range("offset_range", self.offset_range, -50.0, 50.0)
        object.__setattr__(self, "gain_range", tuple(float(v) for v in self.gain_range))
        object.__setattr__(self, "offset_range", tuple(float(v) for v in self.offset_range))
        std = self.torque_noise_std
        if isinstance(std, (int, float, np.floating, np.integer)) and not isinstance(std, bool):
            _check_nonneg("torque_noise_std", std)
        else:
            try:
                values = tuple(float(v) for v in std)
            except TypeError:
                raise TypeError(
                    f"torque_noise_std must be a number or 7 numbers (A1..A7), got {std!r}"
                ) from None
            if len(values) != 7:
                raise ValueError(
                    f"torque_noise_std must be a number or 7 numbers (A1..A7), got {len(values)}"
                )
            for v in values:
                _check_nonneg("torque_noise_std", v)
            object.__setattr__(self, "torque_noise_std", values)
        _check_nonneg("static_friction", self.static_friction)
        _check_nonneg("viscous_friction", self.viscous_friction)
        _check_int("delay_steps", self.delay_steps, 0, 32)
        _check_nonneg("ocp_delay", self.ocp_delay)
        cycles = self.ocp_delay / SIM_DT
        if self.ocp_delay > 0.02 or abs(cycles - round(cycles)) > 1e-6:
            raise ValueError(
                f"ocp_delay must be a multiple of {SIM_DT} s in [0, 0.02], got {self.ocp_delay!r}"
            )

    @property
    def ocp_delay_steps(self) -> int:
        """δo in simulation cycles."""
        return int(round(self.ocp_delay / SIM_DT))

    def torque_noise_for(self, joint_indices: Sequence[int]) -> np.ndarray:
        """Actuation-noise std of the given joints (indices into A1..A7), N·m."""
        std = self.torque_noise_std
        if isinstance(std, tuple):
            return np.array([std[i] for i in joint_indices])
        return np.full(len(joint_indices), float(std))


@dataclasses.dataclass(frozen=True)
class TorqueControlConfig:
    """Low-level torque PID with feed-forward (Eq. 33); gains per PID tick."""

    enabled: bool = True
    """Whether the PID runs; off: τm = τd(t − δo)."""
    kp: float = 0.7
    """Proportional gain KP, unitless, >= 0. Reference implementation: 0.7 (0.07 with its
    torque-feedback MPC)."""
    ki: float = 0.01
    """Integral gain KI per tick on the summed torque error, unitless, >= 0. Reference: 0.01."""
    kd: float = 1e-5
    """Derivative gain KD on the per-tick error difference, unitless, >= 0. Reference: 1e-5."""
    period_steps: int = 2
    """PID period, simulation cycles, in [1, 4]: 2 is 1 kHz."""

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, (bool, np.bool_)):
            raise TypeError(f"enabled (torque_pid) must be a bool, got {self.enabled!r}")
        for name in ("kp", "ki", "kd"):
            _check_nonneg(name, getattr(self, name))
        _check_int("period_steps", self.period_steps, 1, 4)


PRESETS: dict[str, tuple[SensingConfig, ActuationConfig, TorqueControlConfig]] = {
    "paper": (SensingConfig(), ActuationConfig(), TorqueControlConfig()),
    "reference": (
        SensingConfig(delay_steps=0, averaging=4),
        ActuationConfig(offset_range=(2.0, 2.0), delay_steps=0, ocp_delay=0.0),
        TorqueControlConfig(),
    ),
}
"""Perturbation presets. ``"paper"``: the paper's stated model (DESIGN §3). ``"reference"``:
the reference implementation's variant (no delays, b = +2 N·m fixed, mean-of-4 measurement)."""


def preset(name: str) -> tuple[SensingConfig, ActuationConfig, TorqueControlConfig]:
    """The (sensing, actuation, torque control) configs of preset ``name`` (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]


_RING = 128  # history length, cycles; > MAX_DELAY_CYCLES + cycles per period


class PerturbedPlant:
    """The robot as the controller sees it: MuJoCo plus Eq. 30-33, stepped one control period
    at a time.

    The hot loop works on Python floats and preallocated lists (6-vectors are faster that way
    than with numpy); noise is pre-drawn in batches.

    :param model: compiled MuJoCo scene; its first ``nq`` dofs are the robot joints, with one
        motor each (``ctrl`` in N·m).
    :param data: its data.
    :param nq: number of robot joints.
    :param joint_indices: indices of the active joints in A1..A7 (for per-joint noise).
    :param torque_limits: (nq,) N·m.
    :param ft_site: site id of the F/T sensor; ``ft_force_adr`` its force's ``sensordata``
        address; ``tool_mass`` the mass it carries (kg), removed from the reading.
    :param cycles_per_period: simulation cycles per control period (4 for 2 ms).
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
    ) -> None:
        self.model = model
        self.data = data
        self.nq = nq
        self.sensing = sensing
        self.actuation = actuation
        self.torque_control = torque_control
        self.cycles_per_period = cycles_per_period
        self.torque_limits = [float(v) for v in torque_limits]
        self.act_noise_std = actuation.torque_noise_for(joint_indices)
        self.ft_site = ft_site
        self.ft_force_adr = ft_force_adr
        self.tool_weight = [-tool_mass * float(g) for g in model.opt.gravity]
        self.measure_force = measure_force
        ds = sensing.delay_steps
        dm = max(ds, 1)
        self._ds, self._dm = ds, dm
        self._da = actuation.delay_steps
        self._do = actuation.ocp_delay_steps
        self._navg = sensing.averaging
        if max(ds, self._da) + self._navg + cycles_per_period > MAX_DELAY_CYCLES:
            raise ValueError(
                f"sensing delay + averaging + {cycles_per_period} must not exceed "
                f"{MAX_DELAY_CYCLES} cycles, got {ds} + {self._navg}"
            )
        # Force samples (at instant s) needed by an observation at T ≡ 0 (mod period).
        self._need_force = [False] * cycles_per_period
        for k in range(self._navg):
            self._need_force[(-dm - k) % cycles_per_period] = True
        self._views()
        self._obs_layout: tuple[tuple[str, int], ...] | None = None
        self._obs_noise: np.ndarray | None = None
        self._noise: dict[str, np.ndarray] = {}
        self.a = [1.0] * nq
        self.b = [0.0] * nq
        self.cycle = 0

    _VIEWS = ("_qpos", "_qvel", "_ctrl", "_ft_sens", "_ft_xmat")

    def _views(self) -> None:
        """Views into ``data`` used by the hot loop (rebuilt after unpickling)."""
        d, nq, a = self.data, self.nq, self.ft_force_adr
        self._qpos = d.qpos[:nq]
        self._qvel = d.qvel[:nq]
        self._ctrl = d.ctrl[:nq]
        self._ft_sens = d.sensordata[a : a + 3]
        self._ft_xmat = d.site_xmat[self.ft_site]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in self._VIEWS:  # views into data: rebuilt after unpickling
            state.pop(key)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    # ---------------------------------------------------------------- reset and noise
    def reset(self, rng: np.random.Generator, a: np.ndarray, b: np.ndarray) -> None:
        """Start an episode from the current ``data`` state (``mj_forward`` done by the caller).

        :param rng: generator all noise is drawn from.
        :param a: actuation gains (nq,); ``b``: offsets (nq,) N·m.
        """
        nq = self.nq
        self.a = [float(v) for v in a]
        self.b = [float(v) for v in b]
        self._rng = rng
        self.cycle = 0
        # Gravity-compensation torque of the initial state (dq = 0): qfrc_bias. Hold it in the
        # motors and recompute, so that the first F/T reading is that of a robot held still.
        self.tau_init = [float(v) for v in self.data.qfrc_bias[:nq]]
        self._ctrl[:] = self.tau_init
        mujoco.mj_forward(self.model, self.data)
        q = self._qpos.tolist()
        dq = self._qvel.tolist()
        self.q_hist = [q] * _RING
        self.dq_hist = [dq] * _RING
        self.tau_hist = [list(self.tau_init)] * _RING
        f0 = self._ft_force()
        self.force_hist = [f0] * _RING
        self.cmd_hist = [self.tau_init] * 16
        self.taum_hist = [self.tau_init] * _RING
        self.integral = [0.0] * nq
        self.err_prev = [0.0] * nq
        self.last_taum = list(self.tau_init)
        self.last_tau = list(self.tau_init)
        self._noise_base = 0
        self._noise_end = 0
        self._noise: dict[str, np.ndarray] = {}
        self._ensure_noise(self.cycles_per_period + 1)

    def _ensure_noise(self, upto: int) -> None:
        """Make noise rows available for instants [upto - 64, upto].

        Streams (rows per instant): ``"dq_act"`` = (νdq | b + ντ) (2·nq), ``"q"`` (nq),
        ``"tau"`` (nq), ``"force"`` (3). Drawn in this order, NOISE_CHUNK rows at a time.
        """
        while self._noise_end <= upto:
            rng, n, nq = self._rng, NOISE_CHUNK, self.nq
            s = self.sensing
            new = {
                "dq_act": np.hstack([
                    rng.standard_normal((n, nq)) * s.dq_noise_std,
                    rng.standard_normal((n, nq)) * self.act_noise_std + np.array(self.b),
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

    def set_observation_layout(self, layout: Sequence[tuple[str, int]]) -> None:
        """Declare the flat observation layout, ``(key, size)`` in order, for
        :attr:`observation_noise`: keys ``"q"``, ``"dq"``, ``"tau"``, ``"force"`` are the noisy
        measurements, any other key is noise-free."""
        self._obs_layout = tuple((str(k), int(n)) for k, n in layout)
        self._build_observation_noise()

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

    @property
    def observation_noise(self) -> np.ndarray:
        """Noise of the current instant laid out as declared by :meth:`set_observation_layout`
        (zero on noise-free entries), shape (width,). Without averaging, the observation is the
        delayed sample (:attr:`q_hist` ... at the instants of :meth:`measured_q` ...) plus this."""
        return self._obs_noise[self.cycle - self._noise_base]

    def _ft_force(self) -> list[float]:
        """Contact force from the F/T sensor of the current ``data`` (no noise), N, world.

        The sensor gives the force of the arm on the tool in the sensor frame; the table's force
        on the tool is λ = −R·f − m_tool·g (tool weight removed; while the tool accelerates, its
        inertia m_tool·a is included, as on a real sensor).
        """
        f0, f1, f2 = self._ft_sens.tolist()
        r = self._ft_xmat.tolist()
        w = self.tool_weight
        return [
            -(r[0] * f0 + r[1] * f1 + r[2] * f2) + w[0],
            -(r[3] * f0 + r[4] * f1 + r[5] * f2) + w[1],
            -(r[6] * f0 + r[7] * f1 + r[8] * f2) + w[2],
        ]

    # ---------------------------------------------------------------- one control period
    def run_period(self, tau_d: list[float]) -> None:
        """Simulate one control period with the new desired torque ``tau_d`` (nq floats, N·m)."""
        m, d = self.model, self.data
        nq = self.nq
        P = self.torque_control.period_steps
        pid = self.torque_control.enabled
        kp, ki, kd = self.torque_control.kp, self.torque_control.ki, self.torque_control.kd
        mus, muv = self.actuation.static_friction, self.actuation.viscous_friction
        ds, dm, da, do = self._ds, self._dm, self._da, self._do
        lim = self.torque_limits
        a = self.a
        cpp = self.cycles_per_period
        c = self.cycle
        if c + cpp + 1 >= self._noise_end:
            self._ensure_noise(c + cpp + 1)
        base = self._noise_base
        n_dqa, n_tau = self._noise["dq_act"], self._noise["tau"]
        tau_noise = self.sensing.torque_noise_std > 0
        q_hist, dq_hist, tau_hist = self.q_hist, self.dq_hist, self.tau_hist
        force_hist, taum_hist, cmd_hist = self.force_hist, self.taum_hist, self.cmd_hist
        need_force = self._need_force if self.measure_force else (False,) * cpp
        integral, err_prev = self.integral, self.err_prev
        tau_init = self.tau_init
        qpos, qvel, ctrl = self._qpos, self._qvel, self._ctrl
        tanh = math.tanh
        rng_idx = range(nq)
        cmd_hist[(c // cpp) % 16] = tau_d
        for _ in range(cpp):
            if c % P == 0:
                jd = (c - do) // cpp
                td = cmd_hist[jd % 16] if jd >= 0 else tau_init
                taum = [0.0] * nq
                if pid:
                    meas = tau_hist[(c - dm) % _RING]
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
            tm = taum_hist[ke % _RING] if ke >= 0 else tau_init
            dqs = dq_hist[(c - ds) % _RING]
            nz = n_dqa[c - base].tolist()  # (νdq | b + ντ)
            tau = [0.0] * nq
            for i in rng_idx:
                v = dqs[i] + nz[i]
                t = a[i] * tm[i] + nz[nq + i] - mus * tanh(10.0 * v) - muv * v
                li = lim[i]
                tau[i] = li if t > li else (-li if t < -li else t)
            tau_hist[c % _RING] = tau
            ctrl[:] = tau
            mujoco.mj_step(m, d)
            if need_force[c % cpp]:
                force_hist[c % _RING] = self._ft_force()
            c += 1
            q_hist[c % _RING] = qpos.tolist()
            dq_hist[c % _RING] = qvel.tolist()
        self.cycle = c
        self.last_tau = tau
        self.last_taum = tm

    # ---------------------------------------------------------------- measurements
    def _average(self, hist: list, noise: np.ndarray, delay: int, width: int) -> np.ndarray:
        T = self.cycle
        base = self._noise_base
        if self._navg == 1:
            return np.array(hist[(T - delay) % _RING]) + noise[T - base, :width]
        acc = np.zeros(width)
        for k in range(self._navg):
            acc += hist[(T - k - delay) % _RING]
        acc += noise[T - base - self._navg + 1 : T - base + 1, :width].sum(axis=0)
        return acc / self._navg

    def measured_q(self) -> np.ndarray:
        """q̂ at the current instant, rad, shape (nq,)."""
        return self._average(self.q_hist, self._noise["q"], self._ds, self.nq)

    def measured_dq(self) -> np.ndarray:
        """dq̂ at the current instant, rad/s, shape (nq,)."""
        return self._average(self.dq_hist, self._noise["dq_act"], self._ds, self.nq)

    def measured_tau(self) -> np.ndarray:
        """Measured joint torque τ̂ (delay max(δs, 1) cycles), N·m, shape (nq,)."""
        return self._average(self.tau_hist, self._noise["tau"], self._dm, self.nq)

    def measured_force(self) -> np.ndarray:
        """Measured contact force λ̂ (world, table on tool), N, shape (3,)."""
        return self._average(self.force_hist, self._noise["force"], self._dm, 3)
