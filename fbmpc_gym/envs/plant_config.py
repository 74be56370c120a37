"""The plant's parameters: sensing, actuation and low-level torque control (paper Eq. 30-33).

The configs, their presets and validators; the plant that runs them is
:class:`fbmpc_gym.envs.plant.PerturbedPlant`.

Symbols (per joint unless stated; nq active joints; one *cycle* is one 0.5 ms simulation step):

=========  ========  =============  ============================================================
symbol     shape     unit           meaning
=========  ========  =============  ============================================================
q, dq      (nq,)     rad, rad/s     simulated joint positions and velocities
q̂, dq̂      (nq,)     rad, rad/s     measured: q(t − δs) + νq, dq(t − δs) + νdq          (30)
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

The low-level PID (Eq. 33) runs every ``pid_period`` cycles (2, i.e. 1 kHz):
τm = τd − KP·e − KI·Σe − KD·Δe with e = τ̂_meas − τd(t − δo), the sum and difference taken per
PID tick (the reference implementation's discrete convention: its gains are per tick, and its
integral has no anti-windup). With the PID off, τm = τd(t − δo). τm and τ̂ are clipped to the
torque limits.

Timing conventions. MuJoCo computes forces (and sensor data) at the start of each step, so the
torque and force measurements always carry at least one cycle of latency: their effective delay
is max(δs, 1) cycles, while q̂ and dq̂ use δs exactly. Before the first command has come through
the OCP delay, τd (and the τm and τ̂ histories) are the gravity-compensation torque of the
initial state, as if the robot had been held still. Measurements may be averaged over the last
``measurement_averaging`` cycles (the reference implementation feeds its OCP the mean of 4
samples).

All noise is drawn from the generator given at reset, in batches of ``NOISE_CHUNK`` cycles in
a fixed order, so that a seed reproduces a trajectory exactly.

Parameters. Each plant parameter is one field of :class:`SensingConfig`,
:class:`ActuationConfig` or :class:`TorqueControlConfig`, and keeps that one name as the env's
keyword argument (:data:`PLANT_PARAMETERS`), in the docs tables (:func:`parameter_table`) and
in the C struct the plant loop reads. A field carries its validator and its one-line
description in its metadata.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from fbmpc_gym.validation import check_int, check_pair, check_real

__all__ = [
    "ActuationConfig",
    "PLANT_PARAMETERS",
    "PRESETS",
    "PlantConfig",
    "SensingConfig",
    "StiffnessJump",
    "TorqueControlConfig",
    "butterworth",
    "parameter_table",
    "plant_config",
    "preset",
]

SIM_DT = 0.0005
"""Simulation cycle, s."""
MAX_DELAY_CYCLES = 40
"""Largest sensing/actuation delay plus averaging window accepted, cycles (20 ms)."""
MAX_OCP_DELAY = 0.02
"""Largest OCP delay δo, s."""
NOISE_CHUNK = 1000
"""Noise is drawn in batches of this many cycles."""
GAIN_LIMITS = (0.1, 3.0)
"""Bounds of the actuation gain a, unitless."""
OFFSET_LIMITS = (-50.0, 50.0)
"""Bounds of the actuation offset b, N·m."""
TORQUE_SENSOR_SCALE_LIMITS = (0.1, 3.0)
"""Bounds of the joint-torque sensor scale, unitless."""
MAX_FILTER_CUTOFF_HZ = 500.0
"""Largest F/T filter cutoff, Hz (a quarter of the 2 kHz cycle rate)."""
RIPPLE_CYCLES_PER_RAD = 500.0
"""Default ripple periods per rad of joint travel: the iiwa's fastest joint on the 3 rad/s
circle ripples at the paper's 30-40 Hz (VIII-C1) with it; the joint speeds it rests on:
``docs/robots.md`` (The torque ripple's default)."""
DEFAULT_TORQUE_NOISE_STD = (0.03, 0.03, 0.02, 0.02, 0.01, 0.01, 0.01)
"""Paper's actuation noise std per joint A1..A7 (A7 not given by the paper: 0.01), N·m."""


def check_bool(name: str, value: Any) -> bool:
    """Return ``value`` as a bool after checking it is one (a numpy bool included).

    :raises TypeError: for anything else (1, "yes", None).
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def _nonneg(name: str, value: Any) -> float:
    return check_real(name, value, 0)


def _cutoff(name: str, value: Any) -> float | None:
    if value is None:
        return None
    return check_real(name, value, 0.0, MAX_FILTER_CUTOFF_HZ, strict_low=True)


def butterworth(cutoff_hz: float, sample_hz: float) -> np.ndarray:
    """Coefficients (b0, b1, b2, a1, a2) of the 2nd-order Butterworth low-pass at
    ``cutoff_hz`` (Hz) sampled at ``sample_hz`` (Hz): the bilinear transform with the cutoff
    prewarped, so the gain is exactly 1/√2 (-3 dB) at the cutoff and 1 at DC."""
    k = math.tan(math.pi * cutoff_hz / sample_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return np.array([b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm,
                     (1.0 - math.sqrt(2.0) * k + k * k) * norm])


def _ocp_delay(name: str, value: Any) -> float:
    value = check_real(name, value, 0)
    cycles = value / SIM_DT
    if value > MAX_OCP_DELAY or abs(cycles - round(cycles)) > 1e-6:
        raise ValueError(
            f"{name} must be a multiple of {SIM_DT} s in [0, {MAX_OCP_DELAY}], got {value!r}"
        )
    return value


def _per_joint_std(name: str, value: Any) -> float | tuple[float, ...]:
    if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        return _nonneg(name, value)
    try:
        values = tuple(value)
    except TypeError:
        raise TypeError(f"{name} must be a number or 7 numbers (A1..A7), got {value!r}") from None
    if len(values) != 7:
        raise ValueError(f"{name} must be a number or 7 numbers (A1..A7), got {len(values)}")
    return tuple(_nonneg(name, v) for v in values)


def _parameter(default: Any, check: Callable[[str, Any], Any], doc: str) -> Any:
    """A plant parameter field: ``default``, ``check(name, value)`` returning the validated
    value as stored (Python float/int/bool/tuple), and ``doc``, its description in the docs
    tables (symbol, unit, range)."""
    return dataclasses.field(default=default, metadata={"check": check, "doc": doc})


def _validate(config: object) -> None:
    """Run every field's check and store the value it returns (frozen dataclass)."""
    for f in dataclasses.fields(config):
        object.__setattr__(config, f.name, f.metadata["check"](f.name, getattr(config, f.name)))


def _documented(cls: type) -> type:
    """Append the field table (name, default, description) to the class docstring."""
    rows = [f"``{f.name}`` = ``{f.default!r}``: {f.metadata['doc']}." for f in dataclasses.fields(cls)]
    cls.__doc__ = (cls.__doc__ or "") + "\n\n    Fields:\n\n" + "\n".join(f"    - {r}" for r in rows)
    return cls


@_documented
@dataclasses.dataclass(frozen=True)
class SensingConfig:
    """Sensing model (Eq. 30, 32): delays in simulation cycles, noise standard deviations."""

    sensing_delay: int = _parameter(
        1, functools.partial(check_int, low=0, high=32),
        "δs, simulation cycles (0.5 ms), in [0, 32]")
    q_noise_std: float = _parameter(1e-3, _nonneg, "σq, std of the joint-position noise, rad")
    dq_noise_std: float = _parameter(
        1e-3, _nonneg, "σdq, std of the joint-velocity noise (also in the friction model), rad/s")
    torque_noise_std: float = _parameter(
        0.0, _nonneg, "std of an extra noise on the measured τ̂ (τ̂ already carries ντ), N·m")
    force_noise_std: float = _parameter(0.01, _nonneg, "σλ, std of the contact-force noise, N per axis")
    measurement_averaging: int = _parameter(
        1, functools.partial(check_int, low=1, high=8),
        "number of most recent cycles averaged in each observation, in [1, 8]")
    torque_sensor_scale: float = _parameter(
        1.0, functools.partial(check_real, low=TORQUE_SENSOR_SCALE_LIMITS[0],
                               high=TORQUE_SENSOR_SCALE_LIMITS[1]),
        "scale of the joint-torque sensor: the observed τ̂ is scale·τ + bias, the applied τ (and "
        "the PID's) unchanged (paper VIII-C2), in "
        f"{list(TORQUE_SENSOR_SCALE_LIMITS)}")
    torque_sensor_bias: float = _parameter(
        0.0, functools.partial(check_real, low=OFFSET_LIMITS[0], high=OFFSET_LIMITS[1]),
        f"bias of the joint-torque sensor on the observed τ̂ only, N·m, in {list(OFFSET_LIMITS)}")
    force_filter_cutoff_hz: float | None = _parameter(
        None, _cutoff,
        "cutoff of a 2nd-order Butterworth low-pass on the F/T reading λ̂ at the 2 kHz cycle "
        f"rate (paper VIII-C1), Hz, in (0, {MAX_FILTER_CUTOFF_HZ}]; None: no filter")

    def __post_init__(self) -> None:
        _validate(self)


@_documented
@dataclasses.dataclass(frozen=True)
class ActuationConfig:
    """Actuation model (Eq. 31) and OCP delay: bias ranges, friction, noise and delays."""

    actuation_gain_range: tuple[float, float] = _parameter(
        (0.8, 1.2), functools.partial(check_pair, low=GAIN_LIMITS[0], high=GAIN_LIMITS[1]),
        f"range of the actuation gain a ~ U[low, high] per joint, within {list(GAIN_LIMITS)}")
    actuation_offset_range: tuple[float, float] = _parameter(
        (-2.0, 2.0), functools.partial(check_pair, low=OFFSET_LIMITS[0], high=OFFSET_LIMITS[1]),
        f"range of the actuation offset b ~ U[low, high] per joint, N·m, within {list(OFFSET_LIMITS)} "
        "(on another arm, joint i's range times its torque-limit ratio, "
        "ActuationConfig.actuation_offset_bounds)")
    actuation_noise_std: float | tuple[float, ...] = _parameter(
        DEFAULT_TORQUE_NOISE_STD, _per_joint_std,
        "ντ std, N·m: one number (every joint), or 7 numbers for the iiwa's A1..A7 (on another "
        "arm joint i takes its reference joint's value times the torque-limit ratio, "
        "robots.torque_scale)")
    static_friction: float = _parameter(1.0, _nonneg, "μs in μs·tanh(10·dq̂), N·m")
    viscous_friction: float = _parameter(0.5, _nonneg, "μv in μv·dq̂, N·m·s/rad")
    actuation_delay: int = _parameter(
        1, functools.partial(check_int, low=0, high=32), "δa on τm, simulation cycles, in [0, 32]")
    ocp_delay: float = _parameter(
        0.005, _ocp_delay, f"δo after which a command takes effect, s, a multiple of {SIM_DT} s "
        f"in [0, {MAX_OCP_DELAY}]")
    torque_ripple_amplitude: float = _parameter(
        0.0, _nonneg, "amplitude A of the gear torque ripple A·sin(n·q + φ) added to each applied "
        "τ (φ drawn per joint and episode; paper VIII-C1), N·m; 0: off")
    torque_ripple_cycles_per_rad: float = _parameter(
        RIPPLE_CYCLES_PER_RAD, functools.partial(check_real, low=0.0, strict_low=True),
        "n, ripple periods per rad of joint travel: frequency n·|dq|/(2π) Hz, 30-40 Hz at the "
        "joint speeds of the 3 rad/s circle (A4 0.45 rad/s on average)")

    def __post_init__(self) -> None:
        _validate(self)

    def actuation_noise_for(self, joint_indices: Sequence[int],
                            scale: Sequence[float] | None = None) -> np.ndarray:
        """Actuation-noise std of the given joints, N·m: ``joint_indices`` index the 7
        per-joint values (reference joints A1..A7, :func:`fbmpc_gym.robots.reference_joints`),
        each multiplied by the joint's ``scale`` (:func:`fbmpc_gym.robots.torque_scale`; None:
        1). One number is every joint's std, unscaled."""
        std = self.actuation_noise_std
        if isinstance(std, tuple):
            values = np.array([std[i] for i in joint_indices])
            return values if scale is None else values * np.asarray(scale, dtype=float)
        return np.full(len(joint_indices), std)

    def actuation_offset_bounds(self, scale: Sequence[float]) -> np.ndarray:
        """Range (low, high) of each joint's actuation offset b, N·m, shape (nq, 2): the
        ``actuation_offset_range`` (given for the iiwa's joints: the paper's U[−2, 2]) times
        the joint's ``scale`` (:func:`fbmpc_gym.robots.torque_scale`, exactly 1 on the iiwa).

        Unscaled, ±2 N·m would be 17 % of a UR3 wrist's 12 N·m limit against 1.1 % of the
        iiwa's A4 (176 N·m), while the controllers' torque weights and gains, scaled by the
        same rule, expect the iiwa's fractions of the limit. A scaled range may pass
        ``OFFSET_LIMITS``, which bound the range as given.
        """
        return np.asarray(scale, dtype=float)[:, None] * np.asarray(self.actuation_offset_range)


@_documented
@dataclasses.dataclass(frozen=True)
class TorqueControlConfig:
    """Low-level torque PID with feed-forward (Eq. 33); gains per PID tick."""

    torque_pid: bool = _parameter(True, check_bool, "low-level torque PID (Eq. 33) on or off")
    pid_kp: float = _parameter(
        0.7, _nonneg, "KP, unitless (the reference used 0.07 with its torque-feedback MPC)")
    pid_ki: float = _parameter(0.01, _nonneg, "KI per PID tick on the summed torque error")
    pid_kd: float = _parameter(1e-5, _nonneg, "KD per PID tick on the error difference")
    pid_period: int = _parameter(
        2, functools.partial(check_int, low=1, high=4),
        "PID period, simulation cycles, in [1, 4] (2: 1 kHz)")

    def __post_init__(self) -> None:
        _validate(self)


class StiffnessJump(NamedTuple):
    """The compliant tip's stiffening once the foam is fully compressed (paper VII-A3)."""

    qpos_adr: int
    """``qpos`` address of the tip's slide joint (its compression is -qpos, m)."""
    dof_adr: int
    """Its dof address (the added force goes into ``qfrc_applied``)."""
    depth: float
    """Compression past which the stiffness jumps, m."""
    added_stiffness: float
    """Stiffness added past it, N/m: (factor - 1) times the foam's."""


class PlantConfig(NamedTuple):
    """The three configs of the plant model."""

    sensing: SensingConfig
    actuation: ActuationConfig
    torque_control: TorqueControlConfig


PRESETS: dict[str, PlantConfig] = {
    "paper": PlantConfig(SensingConfig(), ActuationConfig(), TorqueControlConfig()),
    "reference": PlantConfig(
        SensingConfig(sensing_delay=0, measurement_averaging=4),
        ActuationConfig(actuation_offset_range=(2.0, 2.0), actuation_delay=0, ocp_delay=0.0),
        TorqueControlConfig(),
    ),
}
"""Perturbation presets. ``"paper"``: the paper's stated model (Section VI-B, Eq. 30-33). ``"reference"``:
the reference implementation's variant (no delays, b = +2 N·m fixed, mean-of-4 measurement)."""

_CONFIG_TYPES: dict[str, type] = {
    name: type(config) for name, config in zip(PlantConfig._fields, PRESETS["paper"])
}
PLANT_PARAMETERS: dict[str, str] = {
    f.name: which for which, cls in _CONFIG_TYPES.items() for f in dataclasses.fields(cls)
}
"""Plant parameter (a field name, also the env's keyword argument) -> the :class:`PlantConfig`
entry holding it."""
assert len(PLANT_PARAMETERS) == sum(len(dataclasses.fields(c)) for c in _CONFIG_TYPES.values())


def preset(name: str) -> PlantConfig:
    """The (sensing, actuation, torque control) configs of preset ``name`` (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]


def plant_config(preset_name: str = "paper", sensing: SensingConfig | None = None,
                 actuation: ActuationConfig | None = None,
                 torque_control: TorqueControlConfig | None = None,
                 **parameters: Any) -> PlantConfig:
    """The plant configs: those of ``preset_name``, replaced by the configs given, then the
    single ``parameters`` (names of :data:`PLANT_PARAMETERS`; None leaves a field as is).

    :raises TypeError: for an unknown parameter or a config of the wrong type.
    :raises ValueError: for an unknown preset or a parameter out of range (the message names
        the parameter).
    """
    configs = PlantConfig(*preset(preset_name))._asdict()
    for which, given in (("sensing", sensing), ("actuation", actuation),
                         ("torque_control", torque_control)):
        if given is None:
            continue
        if not isinstance(given, _CONFIG_TYPES[which]):
            raise TypeError(f"{which} must be a {_CONFIG_TYPES[which].__name__} or None, "
                            f"got {type(given).__name__}")
        configs[which] = given
    changes: dict[str, dict[str, Any]] = {}
    for name, value in parameters.items():
        if name not in PLANT_PARAMETERS:
            raise TypeError(f"unexpected keyword argument {name!r} (plant parameters: "
                            f"{', '.join(PLANT_PARAMETERS)})")
        if value is not None:
            changes.setdefault(PLANT_PARAMETERS[name], {})[name] = value
    for which, fields in changes.items():
        configs[which] = dataclasses.replace(configs[which], **fields)
    return PlantConfig(**configs)


class PlantParameter(NamedTuple):
    """One plant parameter: its config field and its value in every preset."""

    name: str
    field: dataclasses.Field
    preset_values: dict[str, Any]


def plant_parameters() -> list[PlantParameter]:
    """Every plant parameter, in :data:`PLANT_PARAMETERS` order (for generated docs)."""
    result = []
    for name, which in PLANT_PARAMETERS.items():
        field = next(f for f in dataclasses.fields(_CONFIG_TYPES[which]) if f.name == name)
        values = {key: getattr(getattr(config, which), name) for key, config in PRESETS.items()}
        result.append(PlantParameter(name, field, values))
    return result


def parameter_table() -> str:
    """The plant parameters as a Markdown table (parameter, its value in each preset,
    description): the environment page's table, generated. A ``|`` in a description is
    escaped, so that it stays in its cell."""
    header = " | ".join(f'`"{key}"`' for key in PRESETS)
    lines = [f"| Parameter | {header} | Description |", "|---|" + "---|" * len(PRESETS) + "---|"]
    for parameter in plant_parameters():
        values = " | ".join(f"`{v!r}`" for v in parameter.preset_values.values())
        doc = parameter.field.metadata["doc"].replace("|", "\\|")
        lines.append(f"| `{parameter.name}` | {values} | {doc} |")
    return "\n".join(lines)
