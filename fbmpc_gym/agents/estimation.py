"""State estimation: the stage between the observation and the OCP's initial state.

A real MPC does not plan from raw encoder samples. In the paper preset each observation carries
independent noise of σq = 1 mrad on every joint angle; with the position and orientation gains
the polishing task needs, that noise alone makes the commanded torque chatter from one 2 ms step
to the next (``docs/tuning.md``, "Where the chatter came from"). The paper's setup
(Fig. 2) filters the sensing path before the controller; :class:`StateEstimator` is that stage,
one object shared by the three MPC formulations:

    observation → measured x̂ → **estimator** → delay predictor → OCP initial state x₀

It works on the formulation's measured state ``x̂ = (q̂, dq̂, extra)``, where ``extra`` is
empty (classical), the joint torque τ̂ (torque-feedback) or the normal force λ̂
(force-feedback), and returns an estimate with the same layout.

Symbols (n = number of joints, per joint unless noted):

==========  =========  ==========  ==============================================================
symbol      shape      unit        meaning
==========  =========  ==========  ==============================================================
dt          ()         s           time between two updates (the control period, 2 ms)
q, dq       (n,)       rad, rad/s  joint positions and velocities (estimate)
q̂, dq̂       (n,)       rad, rad/s  their measurements
σq, σdq     ()         rad, rad/s  measurement noise std the filter assumes
σa          ()         rad/s²      std of the white joint acceleration that drives the model
L           (2, 2)     -           steady-state Kalman gain on (q, dq), the same for every joint
β           ()         -           first-order low-pass gain 1 − exp(−2π·f_c·dt)
==========  =========  ==========  ==============================================================

Kinds (:attr:`EstimatorConfig.kind`):

* ``"kalman"``: per joint, the constant-velocity model ``q⁺ = q + dt·dq``, ``dq⁺ = dq``
  driven by a white acceleration of std σa, measured in both q and dq; the steady-state gain L
  solves the discrete Riccati equation once at construction. The encoders' velocity is
  accurate (σdq = 1e-3 rad/s), so the filter integrates it and only slowly corrects the
  position towards q̂: the position noise drops without the lag a low-pass on q would add.
* ``"lowpass"``: a first-order low-pass of cutoff :attr:`~EstimatorConfig.lowpass_cutoff_hz`
  on q and dq (the anti-aliasing filter of Fig. 2, applied to the 500 Hz samples).
* ``"none"``: the measurement as is (the paper's literal scheme).

For every kind, the extra channel (τ̂ or λ̂) goes through its own first-order low-pass of
cutoff :attr:`~EstimatorConfig.extra_cutoff_hz`, or as measured when that is None.

Every kind is linear: one update is ``x = A·x_previous + B·x̂`` with (nx, nx) matrices built once
per update interval (two small matrix-vector products per control step). The classes here hold
the settings and the gains; the agents' pre-solve stage (:mod:`fbmpc_gym.agents.presolve`)
applies them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal, NamedTuple

import numpy as np

from fbmpc_gym.agents._config import check_nonnegative_fields

__all__ = [
    "DISTURBANCE_LIMIT_FRACTION",
    "DisturbanceObserver",
    "ESTIMATOR_KINDS",
    "EstimatorConfig",
    "STICK_MODES",
    "StateEstimator",
    "steady_state_kalman_gain",
]

EstimatorKind = Literal["none", "lowpass", "kalman"]
ESTIMATOR_KINDS: tuple[str, ...] = ("none", "lowpass", "kalman")
"""Legal values of :attr:`EstimatorConfig.kind`."""
StickMode = Literal["hold", "decay"]
STICK_MODES: tuple[str, ...] = ("hold", "decay")
"""Legal values of :attr:`EstimatorConfig.disturbance_stick_mode`."""


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the :class:`StateEstimator` (rad, rad/s, rad/s², Hz)."""

    kind: EstimatorKind = "kalman"
    """``"kalman"``, ``"lowpass"`` or ``"none"`` (see the module docstring)."""
    position_noise_std: float = 1e-3
    """σq the Kalman filter assumes for q̂, rad (the paper's encoder noise)."""
    velocity_noise_std: float = 1e-3
    """σdq the Kalman filter assumes for dq̂, rad/s."""
    acceleration_std: float = 50.0
    """σa of the white joint acceleration in the Kalman filter's model, rad/s²: larger follows
    fast motions more closely and filters less."""
    lowpass_cutoff_hz: float = 50.0
    """Cutoff of the ``"lowpass"`` kind's first-order filter on q and dq, Hz."""
    extra_cutoff_hz: float | None = None
    """Cutoff of the first-order low-pass on τ̂ or λ̂, Hz; None passes them as measured."""
    disturbance_cutoff_hz: float | None = None
    """Cutoff of the input-disturbance observer (:class:`DisturbanceObserver`), Hz; None
    turns it off (no integral action: the paper's scheme)."""
    disturbance_jump_gate: float | None = None
    """The observer's jump detector (:class:`DisturbanceObserver`): a jump when the band
    LP(r, f_high) − LP(r, f_low) of the residual (``disturbance_jump_band_hz``) exceeds this
    fraction of a joint's bound on some joint (a push starting or ending; the steady circle
    stays under 0.11); None: no detector, the observer as before."""
    disturbance_jump_cutoff_hz: float | None = 15.0
    """The observer's cutoff for ``disturbance_jump_hold_s`` after a jump, Hz: it learns a push
    and unlearns it at the push's end within a few ms instead of winding up; None holds d̂
    instead (a freeze)."""
    disturbance_jump_hold_s: float = 0.1
    """How long after a jump the observer runs at ``disturbance_jump_cutoff_hz``, s."""
    disturbance_jump_band_hz: tuple[float, float] = (5.0, 50.0)
    """(f_low, f_high) of the jump detector's band, Hz."""
    disturbance_stick_speed: float | None = None
    """The tool's speed along the table under which it counts as sticking, m/s: in the contact
    phase the observer then does not learn what a force along the table (world x and y) at the
    tool explains, with weight exp(−|v_t|²/v_s²) at the tool's speed v_t along x and y
    (:class:`DisturbanceObserver`); None: the whole residual."""
    disturbance_stick_mode: StickMode = "hold"
    """What d̂'s part along the table does while the tool sticks: ``"hold"`` keeps it,
    ``"decay"`` lets it decay at the observer's cutoff (:class:`DisturbanceObserver`)."""

    def __post_init__(self) -> None:
        if self.kind not in ESTIMATOR_KINDS:
            raise ValueError(f"kind must be one of {ESTIMATOR_KINDS}, got {self.kind!r}")
        if self.disturbance_stick_mode not in STICK_MODES:
            raise ValueError(f"disturbance_stick_mode must be one of {STICK_MODES}, got "
                             f"{self.disturbance_stick_mode!r}")
        check_nonnegative_fields(self, skip=("kind", "extra_cutoff_hz", "disturbance_cutoff_hz",
                                             "disturbance_jump_gate", "disturbance_jump_cutoff_hz",
                                             "disturbance_jump_band_hz", "disturbance_stick_speed",
                                             "disturbance_stick_mode"))
        for name in ("position_noise_std", "velocity_noise_std", "acceleration_std",
                     "lowpass_cutoff_hz"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)!r}")
        for name in ("extra_cutoff_hz", "disturbance_cutoff_hz", "disturbance_jump_gate",
                     "disturbance_jump_cutoff_hz", "disturbance_stick_speed"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not 0.0 < value < math.inf):
                unit = " Hz" if name.endswith("_hz") else " m/s" if name.endswith("_speed") else ""
                raise ValueError(f"{name} must be None or finite and > 0{unit}, got {value!r}")
        band = self.disturbance_jump_band_hz
        if (not isinstance(band, tuple) or len(band) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in band)
                or not 0.0 < band[0] < band[1] < math.inf):
            raise ValueError("disturbance_jump_band_hz must be (f_low, f_high) Hz with "
                             f"0 < f_low < f_high, got {band!r}")


def _lowpass_gain(cutoff_hz: float, dt: float) -> float:
    """β of the first-order low-pass y⁺ = y + β(u − y) with cutoff ``cutoff_hz`` (Hz)."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


def steady_state_kalman_gain(config: EstimatorConfig, dt: float) -> np.ndarray:
    """The (2, 2) steady-state gain L of the per-joint (q, dq) Kalman filter.

    Model x = (q, dq): x⁺ = A x + G a with A = [[1, dt], [0, 1]], G = (dt²/2, dt), a ~ N(0, σa²);
    measurement z = x + ν, ν ~ N(0, diag(σq², σdq²)). L = P⁻(P⁻ + R)⁻¹ with P⁻ the fixed point
    of the predicted covariance (iterated to convergence).

    :param config: noise levels σq (rad), σdq (rad/s) and σa (rad/s²).
    :param dt: update period, s.
    :return: L, shape (2, 2) (a new array).
    """
    return np.array(_kalman_gain(config.position_noise_std, config.velocity_noise_std,
                                 config.acceleration_std, float(dt)))


@functools.lru_cache(maxsize=64)
def _kalman_gain(position_noise_std: float, velocity_noise_std: float, acceleration_std: float,
                 dt: float) -> tuple[tuple[float, float], tuple[float, float]]:
    # Thousands of 2x2 iterations: computed once per process for each set of noise levels.
    a = np.array([[1.0, dt], [0.0, 1.0]])
    g = np.array([[0.5 * dt * dt], [dt]])
    q = acceleration_std**2 * (g @ g.T)
    r = np.diag([position_noise_std**2, velocity_noise_std**2])
    p = r.copy()
    for _ in range(100_000):
        predicted = a @ p @ a.T + q
        gain = predicted @ np.linalg.inv(predicted + r)
        updated = (np.eye(2) - gain) @ predicted
        if np.allclose(updated, p, rtol=1e-13, atol=0.0):
            break
        p = updated
    return tuple(tuple(row) for row in gain.tolist())


class _Gains(NamedTuple):
    """The filter of one update interval as one linear map: estimate = A·previous + B·measured.

    ``A``, ``B`` (nx, nx) hold, per joint on its (q, dq) pair, (I − L)·P and L for the Kalman
    kind (P = [[1, dt], [0, 1]] the constant-velocity model: x⁺ = P x + L (z − P x)), (1 − β) I
    and β I for the low-pass, 0 and I for none; and (1 − β_extra), β_extra on the extra
    channel. ``kalman`` is L (None for the other kinds), ``lowpass`` β and ``extra`` β_extra.
    """

    kalman: np.ndarray | None
    lowpass: float
    extra: float
    A: np.ndarray
    B: np.ndarray


class StateEstimator:
    """Filters the measured state of one formulation; the same class for all three.

    It holds the filter's gains per update interval (:meth:`gains`); the pre-solve stage
    computes ``A·previous + B·measured`` with them, or passes the measurement through at an
    episode start and when :attr:`passthrough`. The filter's memory is the previous estimate,
    which the caller keeps per environment (the agents keep one per env of a batch and drop it
    at an episode start).

    :param config: the estimator settings.
    :param nq: number of joints n.
    :param nx: size of the formulation's state (2n, 3n or 2n + 1).
    :param dt: time between updates, s (the control period).
    """

    def __init__(self, config: EstimatorConfig, nq: int, nx: int, dt: float) -> None:
        if not isinstance(config, EstimatorConfig):
            raise TypeError(f"estimator must be an EstimatorConfig, got {type(config).__name__}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        if nx < 2 * nq:
            raise ValueError(f"nx must be >= 2·nq = {2 * nq}, got {nx}")
        self.config = config
        self.nq = nq
        self.nx = nx
        self.dt = float(dt)
        # Gains by update interval (a policy may be queried every other step), the control
        # period's computed now.
        self._gains: dict[float, _Gains] = {}
        self._period_gains = self._gains_for(self.dt)
        self.gain = self._period_gains.kalman
        """The control period's (2, 2) Kalman gain L (None for the other kinds)."""
        self.lowpass_gain = self._period_gains.lowpass
        """The control period's β of the ``"lowpass"`` kind on q and dq."""
        self.extra_gain = self._period_gains.extra
        """The control period's β of the low-pass on the extra channel (1 passes it as measured)."""

    def _gains_for(self, dt: float) -> "_Gains":
        """The gains of an update interval ``dt`` (s)."""
        gains = self._gains.get(dt)
        if gains is None:
            config = self.config
            n, nx = self.nq, self.nx
            kalman = steady_state_kalman_gain(config, dt) if config.kind == "kalman" else None
            lowpass = _lowpass_gain(config.lowpass_cutoff_hz, dt)
            extra = 1.0 if config.extra_cutoff_hz is None else _lowpass_gain(config.extra_cutoff_hz, dt)
            if kalman is not None:
                a2 = (np.eye(2) - kalman) @ np.array([[1.0, dt], [0.0, 1.0]])
                b2 = kalman
            elif config.kind == "lowpass":
                a2, b2 = (1.0 - lowpass) * np.eye(2), lowpass * np.eye(2)
            else:
                a2, b2 = np.zeros((2, 2)), np.eye(2)
            a, b = np.zeros((nx, nx)), np.zeros((nx, nx))
            for out, block in ((a, a2), (b, b2)):
                # joint j's (q, dq) are entries j and n + j
                for r in range(2):
                    for c in range(2):
                        out[r * n : (r + 1) * n, c * n : (c + 1) * n] = block[r, c] * np.eye(n)
            extra_rows = np.arange(2 * n, nx)
            a[extra_rows, extra_rows] = 1.0 - extra
            b[extra_rows, extra_rows] = extra
            gains = _Gains(kalman, lowpass, extra, a, b)
            if len(self._gains) < 64:
                self._gains[dt] = gains
        return gains

    @property
    def passthrough(self) -> bool:
        """True when the estimate is the measurement unchanged (kind ``"none"`` and no
        low-pass on the extra channel)."""
        return self.config.kind == "none" and self.extra_gain == 1.0

    def gains(self, dt: float | None) -> _Gains:
        """The filter of an update interval ``dt`` (s, > 0; None is the construction's ``dt``)."""
        # times are sums of control periods: an interval within 1 ns of one is one
        if dt is None or abs(dt - self.dt) <= 1e-9:
            return self._period_gains
        dt = float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        return self._gains_for(round(dt, 9))  # rounded so that gains are reused


DISTURBANCE_LIMIT_FRACTION = 0.2
"""|d̂ᵢ| is kept within this fraction of joint i's torque limit: the observer corrects model
errors, it does not take over the command."""


class DisturbanceObserver:
    """Estimates the joint torque d (N·m) that the agent's own model misses: integral action.

    Without the low-level PID, the plant applies a·τ + b (a ∈ [0.8, 1.2], b ∈ [−2, 2] N·m per
    joint) and no MPC formulation models it, so a steady force offset remains that grows with
    the gravity load. The observer compares the estimated joint velocity with the velocity the
    formulation's own model (its dynamics, contact model and sensed τ̂ or λ̂) predicts from the
    previous estimate and the torque that acted, and explains the difference as a torque:

        r = M(q)·(dq − dq_model) / dt,        d̂⁺ = d̂ + β·(r − d̂)

    with β the first-order low-pass gain of :attr:`EstimatorConfig.disturbance_cutoff_hz`
    (β = 1 − exp(−2π·f_c·dt)), d̂ clipped to ±:data:`DISTURBANCE_LIMIT_FRACTION`·τmax. The
    agent then plans with the torque that acts, command + d̂, and sends command − d̂. It is one
    stage shared by the three formulations; only the residual's model is the formulation's.

    A slow observer learns a push on the arm as an actuation error while the push lasts and
    unlearns it only after it ends: the wound-up d̂ then pushes the arm the other way. With
    :attr:`EstimatorConfig.disturbance_jump_gate` the observer watches the band

        h = LP(r, f_high) − LP(r, f_low),     a jump: |h_j| > gate·bound_j on some joint,

    which a push's start and end trip and the slow disturbances (the actuation's gain and
    bias, the friction turning with the circle) do not, and for
    :attr:`~EstimatorConfig.disturbance_jump_hold_s` after each jump it runs at
    :attr:`~EstimatorConfig.disturbance_jump_cutoff_hz` (β_jump) instead of β: it takes the
    push up at its start and drops it at its end within a few ms (or, with no jump cutoff,
    holds d̂). A jump disarms the detector until the band is back under the gate after the
    hold: a hold is never extended, and a loop that keeps the band up cannot keep the
    observer fast. Its state per env is then (d̂, LP(r, f_high), LP(r, f_low), the end of the
    jump's hold, whether the filters started, whether the detector is armed):
    :attr:`state_size` values, d̂ first.

    No plan model has the table's Coulomb friction. While the tool slides, the observer learns
    it as a slowly turning disturbance, which helps; while the tool sticks, the friction takes
    whatever tangential push the plan makes, the observer learns that as an actuation deficit
    and winds up until the tool slips (stick and slip before the circle). With
    :attr:`EstimatorConfig.disturbance_stick_speed` v_s the residual, in the contact phase,
    loses the part f_t that a force along the table (world x, y) at the tool explains,
    weighted by exp(−|v_t|²/v_s²) at the tool's speed v_t along the table:

        r ← r − w·J_tᵀ·f_t,     f_t = (J_t M⁻¹ J_tᵀ)⁻¹ J_t M⁻¹ e,     w = exp(−|J_t·dq|²/v_s²)

    with e = r − d̂ (:attr:`~EstimatorConfig.disturbance_stick_mode` ``"hold"``: while the
    tool sticks, the update leaves d̂'s part along the table as it was) or e = r (``"decay"``:
    that part decays at the cutoff). While the tool slides, w ≈ 0 and d̂ learns it all.

    This class holds β and the bound; the pre-solve stage (:mod:`fbmpc_gym.agents.presolve`)
    runs the update with the formulation's compiled residual. An update over an interval other
    than the control period (a policy queried at another rate) leaves d̂ unchanged, since the
    residual's model step is one period, and so does a residual whose square is not finite.

    :param config: the estimator settings (``disturbance_cutoff_hz`` not None).
    :param torque_limits: τmax, N·m, shape (nq,).
    :param dt: the control period, s.
    """

    def __init__(self, config: EstimatorConfig, torque_limits: np.ndarray, dt: float) -> None:
        if config.disturbance_cutoff_hz is None:
            raise ValueError("DisturbanceObserver needs EstimatorConfig.disturbance_cutoff_hz")
        self.config = config
        self.dt = float(dt)
        self.gain = _lowpass_gain(config.disturbance_cutoff_hz, self.dt)
        """β of the observer's low-pass."""
        self.limit = np.ascontiguousarray(DISTURBANCE_LIMIT_FRACTION * np.asarray(torque_limits, dtype=float))
        """The bound on |d̂ᵢ|, N·m, (nq,)."""
        nq = self.limit.size
        self.jump_on = config.disturbance_jump_gate is not None
        """Whether the jump detector runs."""
        self.jump_gate = 0.0 if config.disturbance_jump_gate is None else float(config.disturbance_jump_gate)
        """The detector's threshold, a fraction of the bound."""
        low, high = config.disturbance_jump_band_hz
        self.jump_slow_gain = _lowpass_gain(low, self.dt)
        """The band's low-pass gain at f_low."""
        self.jump_fast_gain = _lowpass_gain(high, self.dt)
        """The band's low-pass gain at f_high."""
        cutoff = config.disturbance_jump_cutoff_hz
        self.jump_gain = 0.0 if cutoff is None else _lowpass_gain(cutoff, self.dt)
        """β_jump: the observer's gain after a jump (0: d̂ held)."""
        self.jump_hold = float(config.disturbance_jump_hold_s)
        """s after a jump at β_jump."""
        self.state_size = 3 * nq + 3 if self.jump_on else nq
        """Values of the observer's state per env (d̂ first)."""
