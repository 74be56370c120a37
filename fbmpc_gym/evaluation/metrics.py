"""Task metrics of the paper's simulation study (Section VI-C, Eq. 34-35), from ground truth.

All metrics are computed over the circle phase, the samples with ``t >= t_start`` (3 s by
default, :attr:`PolishingTask.circle_start`), from the simulator's ground truth as the env
logs it in ``info``, identically for every controller:

=============  ======  ======================================================================
metric         unit    definition over the K samples of the circle phase
=============  ======  ======================================================================
E_P            mm      ``1000 · mean_k ‖e_t[k]‖₂``: mean over samples of the Euclidean norm of
                       the 2D tangential position error e_t (tool minus reference, in the
                       tilted table's two tangent axes; the normal component is excluded)
E_λ            N       ``mean_k |λ_n[k] − λ̄[k]|``: normal force against its reference (50 N)
λ_max          N       ``max_k |λ_n[k]|``: largest normal force magnitude (Eq. 34, one run)
t_break        %       ``100 · #{k : λ_n[k] <= 1e-3 N} / K``: share of simulation cycles out of
                       contact (Eq. 35, one run)
E_τ            N·m     ``mean_{k,j} |τd[k, j] − τ̂[k, j]|``: desired minus applied joint torque,
                       averaged over joints and samples
=============  ======  ======================================================================

Beside the paper's metrics, four describe how the controller behaves (what a robot would
take), from the same series and the solver statistics:

==================  ========  ====================================================================
metric              unit      definition
==================  ========  ====================================================================
chatter             N·m       ``median_k mean_j |τd[k, j] − τd[k−1, j]|`` over the circle phase:
                              command change per 2 ms control step
peak dq ratio       –         ``max_{k,j} |dq_j[k]| / dq_max,j`` over the **whole episode** (true
                              joint velocity; above 1 a joint exceeds its velocity limit)
converged           %         share of the episode's solves that reached the KKT tolerance
iterations          –         mean SQP iterations per solve over the episode
==================  ========  ====================================================================

The last two exist only for policies that report solver statistics (the MPCs): None
otherwise, and for records written before these metrics existed.

The *event* metrics look at what the paper's window leaves out: the landing, the start of
the circle and the pushes. With e = λ_n − λ̄ (N) and the task's times (:class:`EventWindows`):

========================  =======  ==============================================================
metric                    unit     definition
========================  =======  ==============================================================
landing overshoot         N        ``max_k e[k]`` over the force ramp [approach_end, force_ramp_end)
lift-off samples          –        samples with ``λ_n <= 1e-3 N`` after the first sample in contact
                                   (the first touch), to the end of the episode
longest lift-off          ms       the longest run of such consecutive samples, times the sample
                                   period (0 without lift-off)
circle-start error        N        ``max_k |e[k]|`` over the circle's first second
                                   [circle_start, circle_start + 1)
circle settle time        s        from circle_start to the first sample after which ``|e|`` stays
                                   under 5 N (0: always under), up to the first push, if any; a
                                   circle that never settles gives the time to its last sample
                                   plus one sample period
push error                N        per push, ``mean_k |e[k]|`` over its window [start, end)
after-push error          N        per push, the same over the second after it [end, end + 1)
========================  =======  ==============================================================

They are taken on the signals themselves, never smoothed (a moving average hides a
lift-off), and are None where their window holds no sample (the push errors are None for a
run without pushes; a push's entry is None when the episode ended before its window, and is
taken over the part it reached when the episode ended inside it).

Across runs, the study reports mean ± std of E_P, E_λ and E_τ and the maximum of λ_max and
t_break (the paper's "max over (a, b), θ"); see :mod:`fbmpc_gym.evaluation.tables`.

Smoothing
---------
The paper's reference scripts pass every signal through a causal 21-sample moving average
before computing the metrics. :class:`MetricsConfig` makes this an option
(``smoothing_window=21``); **the default is no smoothing** (``smoothing_window=1``) because

* the paper defines λ_max and t_break on the signal itself (Eq. 34-35), and a moving average
  lowers λ_max and hides short contact breaks (21 samples are 42 ms at 500 Hz: a 20 ms
  lift-off is averaged away and counts 0 % in t_break);
* our signals are the simulator's ground truth, without sensor noise, so there is no
  measurement noise to filter.

When smoothing is on, the filter runs over the whole episode (so the window at t = 3 s uses
the samples just before it, as an online filter would) and the first samples average over the
samples available so far; the metrics are then taken over t >= t_start as usual.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, NamedTuple

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "BEHAVIOUR_METRIC_NAMES",
    "EVENT_METRIC_NAMES",
    "PUSH_METRIC_NAMES",
    "EventWindows",
    "phase_force_mae",
    "METRIC_LABELS",
    "METRIC_UNITS",
    "MetricsConfig",
    "EpisodeMetrics",
    "causal_moving_average",
    "compute_metrics",
    "event_metrics",
]

METRIC_NAMES: tuple[str, ...] = (
    "position_mae_mm",
    "force_mae_n",
    "force_max_n",
    "break_pct",
    "torque_mae_nm",
)
"""The paper's metrics (fields of :class:`EpisodeMetrics`), in its row order (E_P, E_λ, λ_max,
t_break, E_τ)."""

BEHAVIOUR_METRIC_NAMES: tuple[str, ...] = (
    "chatter_nm",
    "velocity_ratio_max",
    "converged_pct",
    "mean_iterations",
)
"""The controller-behaviour metrics (fields of :class:`EpisodeMetrics`, None when unknown)."""

EVENT_METRIC_NAMES: tuple[str, ...] = (
    "landing_overshoot_n",
    "liftoff_samples",
    "liftoff_max_ms",
    "circle_start_error_n",
    "circle_settle_s",
    "push_force_mae_n",
    "after_push_force_mae_n",
)
"""The event metrics (fields of :class:`EpisodeMetrics`, None when their window is empty)."""
PUSH_METRIC_NAMES: tuple[str, ...] = ("push_force_mae_n", "after_push_force_mae_n")
"""The event metrics with one value per push (a tuple, in the order of the pushes)."""
SETTLE_BAND_N = 5.0
"""The circle has settled once |λ_n − λ̄| stays under this, N."""
EVENT_WINDOW_S = 1.0
"""Length of the circle-start window and of the window after a push, s."""

METRIC_LABELS: dict[str, str] = {
    "position_mae_mm": "E_P",
    "force_mae_n": "E_λ",
    "force_max_n": "λ_max",
    "break_pct": "t_break",
    "torque_mae_nm": "E_τ",
    "chatter_nm": "chatter",
    "velocity_ratio_max": "peak dq/dq_max",
    "converged_pct": "converged",
    "mean_iterations": "iterations",
    "landing_overshoot_n": "landing overshoot",
    "liftoff_samples": "lift-off samples",
    "liftoff_max_ms": "longest lift-off",
    "circle_start_error_n": "circle-start error",
    "circle_settle_s": "circle settle time",
    "push_force_mae_n": "E_λ in push",
    "after_push_force_mae_n": "E_λ 1 s after push",
}
"""The paper's symbol of each metric (a short name for the others)."""

METRIC_UNITS: dict[str, str] = {
    "position_mae_mm": "mm",
    "force_mae_n": "N",
    "force_max_n": "N",
    "break_pct": "%",
    "torque_mae_nm": "N·m",
    "chatter_nm": "N·m/step",
    "velocity_ratio_max": "–",
    "converged_pct": "%",
    "mean_iterations": "–",
    "landing_overshoot_n": "N",
    "liftoff_samples": "samples",
    "liftoff_max_ms": "ms",
    "circle_start_error_n": "N",
    "circle_settle_s": "s",
    "push_force_mae_n": "N",
    "after_push_force_mae_n": "N",
}
"""Unit of each metric."""


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """How the metrics are computed (s, samples, N)."""

    t_start: float = 3.0
    """Start of the evaluated window, s: the circle phase (``PolishingTask.circle_start``)."""
    smoothing_window: int = 1
    """Length of the causal moving average applied before computing, in samples; 1 = none
    (default, see the module docstring), 21 = the paper's reference scripts."""
    break_threshold: float = 1e-3
    """A sample is out of contact when its normal force is <= this, N (the paper's γ)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.smoothing_window, int) and self.smoothing_window >= 1):
            raise ValueError(
                "smoothing_window must be an int >= 1 (1 = no smoothing, 21 = the reference "
                f"scripts' moving average), got {self.smoothing_window!r}"
            )
        if not math.isfinite(self.t_start) or self.t_start < 0:
            raise ValueError(f"t_start must be a finite time >= 0 s, got {self.t_start!r}")
        if not math.isfinite(self.break_threshold) or self.break_threshold < 0:
            raise ValueError(
                f"break_threshold must be a finite force >= 0 N, got {self.break_threshold!r}"
            )


class EventWindows(NamedTuple):
    """The task's times the event metrics need, s."""

    ramp_start: float
    """Start of the force ramp (``PolishingTask.approach_end``)."""
    ramp_end: float
    """End of the force ramp (``PolishingTask.force_ramp_end``)."""
    circle_start: float
    """Start of the circle (``PolishingTask.circle_start``)."""
    pushes: tuple[tuple[float, float], ...] = ()
    """[start, end) of each push, in order."""

    @classmethod
    def of(cls, task: Any, pushes: Any = ()) -> "EventWindows":
        """The windows of a :class:`~fbmpc_gym.envs.task.PolishingTask` and its pushes
        (objects with ``start`` and ``duration``, s: :class:`~fbmpc_gym.envs.disturbances.Push`)."""
        return cls(float(task.approach_end), float(task.force_ramp_end), float(task.circle_start),
                   tuple((float(p.start), float(p.start) + float(p.duration)) for p in pushes))


@dataclasses.dataclass(frozen=True)
class EpisodeMetrics:
    """The metrics of one episode over its circle phase (all finite)."""

    position_mae_mm: float
    """E_P: mean over samples of the norm of the 2D tangential position error, mm."""
    force_mae_n: float
    """E_λ: mean absolute normal-force error against the reference, N."""
    force_max_n: float
    """λ_max: maximum normal force magnitude, N."""
    break_pct: float
    """t_break: percentage of samples with normal force <= the break threshold, %."""
    torque_mae_nm: float
    """E_τ: mean absolute desired-minus-applied torque over joints and samples, N·m."""
    n_samples: int
    """Number of samples the metrics were computed over."""
    chatter_nm: float | None = None
    """Median over the circle phase of the mean over joints of |τd(k) − τd(k−1)|, N·m per
    control step."""
    velocity_ratio_max: float | None = None
    """Largest |dq_j| / dq_max,j over the whole episode and the joints (None if not logged)."""
    converged_pct: float | None = None
    """Share of the episode's solves that converged, % (None without solver statistics)."""
    mean_iterations: float | None = None
    """Mean SQP iterations per solve over the episode (None without solver statistics)."""
    landing_overshoot_n: float | None = None
    """Largest λ_n − λ̄ over the force ramp, N."""
    liftoff_samples: int | None = None
    """Samples out of contact after the first touch (None: never in contact)."""
    liftoff_max_ms: float | None = None
    """Longest lift-off after the first touch, ms."""
    circle_start_error_n: float | None = None
    """Largest |λ_n − λ̄| over the circle's first second, N."""
    circle_settle_s: float | None = None
    """Time from the circle's start after which |λ_n − λ̄| stays under 5 N, s."""
    push_force_mae_n: tuple[float | None, ...] | None = None
    """E_λ over each push's window, N (None: no push)."""
    after_push_force_mae_n: tuple[float | None, ...] | None = None
    """E_λ over the second after each push, N (None: no push)."""

    def as_dict(self) -> dict[str, Any]:
        """The metrics as a plain dict (JSON-ready but for the push tuples, which JSON writes
        as lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "EpisodeMetrics":
        """Inverse of :meth:`as_dict` (behaviour metrics missing from old records are None)."""

        def optional(name: str) -> float | None:
            value = values.get(name)
            return None if value is None else float(value)

        def per_push(name: str) -> tuple[float | None, ...] | None:
            value = values.get(name)
            return None if value is None else tuple(None if v is None else float(v) for v in value)

        samples = values.get("liftoff_samples")
        return cls(
            **{name: float(values[name]) for name in METRIC_NAMES},
            n_samples=int(values["n_samples"]),
            **{name: optional(name) for name in BEHAVIOUR_METRIC_NAMES},
            **{name: optional(name) for name in EVENT_METRIC_NAMES
               if name not in PUSH_METRIC_NAMES and name != "liftoff_samples"},
            liftoff_samples=None if samples is None else int(samples),
            **{name: per_push(name) for name in PUSH_METRIC_NAMES},
        )


def causal_moving_average(signal: np.ndarray, window: int) -> np.ndarray:
    """Causal moving average along axis 0: ``y[k] = mean(x[max(0, k - window + 1) : k + 1])``.

    The first ``window - 1`` outputs average over the samples available so far.

    :param signal: samples, shape (T,) or (T, ...), any unit.
    :param window: number of samples averaged, >= 1 (1 returns a copy).
    :return: the smoothed signal, same shape and unit.
    :raises ValueError: if ``window`` is not an int >= 1.
    """
    if not (isinstance(window, (int, np.integer)) and window >= 1):
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    x = np.asarray(signal, dtype=float)
    if window == 1 or x.shape[0] == 0:
        return x.copy()
    csum = np.cumsum(x, axis=0)
    out = csum.copy()
    out[window:] = csum[window:] - csum[:-window]
    counts = np.minimum(np.arange(1, x.shape[0] + 1), window).astype(float)
    return out / counts.reshape((-1,) + (1,) * (x.ndim - 1))


def _check(name: str, value: Any, shape_tail: tuple[int | None, ...], n: int | None) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim != 1 + len(shape_tail) or (
        any(s is not None and array.shape[1 + i] != s for i, s in enumerate(shape_tail))
    ):
        expected = "(T" + "".join(f", {s if s is not None else 'n'}" for s in shape_tail) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    if n is not None and array.shape[0] != n:
        raise ValueError(f"{name} must have as many samples as time ({n}), got {array.shape[0]}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains non-finite values: metrics need a finite signal")
    return array


def _longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in ``flags`` (0 if none)."""
    if not flags.any():
        return 0
    padded = np.concatenate(([False], flags, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return int(np.max(edges[1::2] - edges[::2]))


def event_metrics(time: np.ndarray, force_normal: np.ndarray, force_reference: np.ndarray,
                  windows: EventWindows, break_threshold: float = 1e-3) -> dict[str, Any]:
    """The event metrics (module docstring) of one episode's unsmoothed series.

    :param time: sample times, shape (T,), s, evenly spaced.
    :param force_normal: ground-truth normal force, shape (T,), N.
    :param force_reference: λ̄(t), shape (T,), N.
    :param windows: the task's ramp, circle start and pushes.
    :param break_threshold: out of contact at or below this force, N.
    :return: :data:`EVENT_METRIC_NAMES` -> value (None where the window is empty).
    """
    t = np.asarray(time, dtype=float)
    fn = np.asarray(force_normal, dtype=float)
    e = fn - np.asarray(force_reference, dtype=float)
    out: dict[str, Any] = dict.fromkeys(EVENT_METRIC_NAMES)
    if t.size == 0:
        return out
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    eps = 1e-9

    def within(a: float, b: float) -> np.ndarray:
        return (t >= a - eps) & (t < b - eps)

    ramp = within(windows.ramp_start, windows.ramp_end)
    if ramp.any():
        out["landing_overshoot_n"] = float(np.max(e[ramp]))
    touching = fn > break_threshold
    if touching.any():
        after = ~touching[int(np.argmax(touching)):]
        out["liftoff_samples"] = int(np.count_nonzero(after))
        out["liftoff_max_ms"] = 1000.0 * _longest_run(after) * period
    start = windows.circle_start
    first = within(start, start + EVENT_WINDOW_S)
    if first.any():
        out["circle_start_error_n"] = float(np.max(np.abs(e[first])))
    cut = min([a for a, b in windows.pushes if b > start + eps], default=math.inf)
    circle = within(start, cut)
    if circle.any():
        outside = np.flatnonzero(circle & (np.abs(e) >= SETTLE_BAND_N))
        out["circle_settle_s"] = 0.0 if outside.size == 0 else float(t[outside[-1]] + period - start)
    if windows.pushes:
        def mae(mask: np.ndarray) -> float | None:
            return float(np.mean(np.abs(e[mask]))) if mask.any() else None

        out["push_force_mae_n"] = tuple(mae(within(a, b)) for a, b in windows.pushes)
        out["after_push_force_mae_n"] = tuple(mae(within(b, b + EVENT_WINDOW_S))
                                              for _, b in windows.pushes)
    return out


def phase_force_mae(force_normal: np.ndarray, force_reference: np.ndarray, phase: np.ndarray,
                    which: int) -> float | None:
    """E_λ over the samples logged in one task phase: mean |λ_n − λ̄|, N.

    Over the contact phase (the force ramp and the hold before the circle) it measures the
    landing as a whole: a tool that overshoots, rings or hovers above the table there scores
    high, where the landing overshoot sees only the first.

    :param force_normal: ground-truth normal force, shape (T,), N.
    :param force_reference: λ̄(t), shape (T,), N.
    :param phase: the task phase of each sample, shape (T,) (``fbmpc_gym.envs.task.Phase``).
    :param which: the phase's integer value.
    :return: the mean, or None when no sample is in that phase.
    :raises ValueError: for series of different lengths.
    """
    fn = np.asarray(force_normal, dtype=float)
    ref = np.asarray(force_reference, dtype=float)
    ph = np.asarray(phase)
    if not fn.shape == ref.shape == ph.shape or fn.ndim != 1:
        raise ValueError(f"force_normal, force_reference and phase must be (T,) series of one "
                         f"length, got {fn.shape}, {ref.shape} and {ph.shape}")
    mask = ph == int(which)
    return float(np.mean(np.abs(fn[mask] - ref[mask]))) if mask.any() else None


def compute_metrics(
    time: np.ndarray,
    force_normal: np.ndarray,
    force_reference: np.ndarray,
    tangential_error: np.ndarray,
    desired_torque: np.ndarray,
    applied_torque: np.ndarray,
    config: MetricsConfig = MetricsConfig(),
    *,
    joint_velocity_ratio: np.ndarray | None = None,
    solver_status: np.ndarray | None = None,
    solver_iterations: np.ndarray | None = None,
    events: EventWindows | None = None,
) -> EpisodeMetrics | None:
    """Compute E_P, E_λ, λ_max, t_break and E_τ over ``time >= config.t_start``, and the
    behaviour metrics (chatter over the same window, the rest over the whole episode).

    :param time: sample times, shape (T,), s.
    :param force_normal: ground-truth normal force, positive when pushing, shape (T,), N.
    :param force_reference: normal force reference λ̄(t), shape (T,), N.
    :param tangential_error: tool minus reference position in the table's tangent axes,
        shape (T, 2), m.
    :param desired_torque: torque the policy asked for τd, shape (T, nq), N·m.
    :param applied_torque: torque really applied τ̂, shape (T, nq), N·m.
    :param config: window, smoothing and break threshold.
    :param joint_velocity_ratio: true |dq_j| / dq_max,j per sample, shape (T, nq); None (or
        NaN entries) leaves ``velocity_ratio_max`` None.
    :param solver_status: per-step solver status strings ("converged", "max_iterations",
        "failed", "" for a step without a solve), shape (T,); None without a solver.
    :param solver_iterations: per-step SQP iterations, shape (T,), NaN without a solve.
    :param events: the task's windows of the event metrics (:func:`event_metrics`, on the
        unsmoothed series); None leaves them None.
    :return: the metrics, or None when no sample lies in the window (e.g. a short episode).
    :raises ValueError: on inconsistent shapes or non-finite samples.
    """
    t = _check("time", time, (), None)
    n = t.shape[0]
    fn = _check("force_normal", force_normal, (), n)
    fr = _check("force_reference", force_reference, (), n)
    et = _check("tangential_error", tangential_error, (2,), n)
    td = _check("desired_torque", desired_torque, (None,), n)
    ta = _check("applied_torque", applied_torque, (td.shape[1],), n)
    events_values = ({} if events is None else
                     event_metrics(t, fn, fr, events, config.break_threshold))
    window = config.smoothing_window
    if window > 1:
        fn, fr, et, td, ta = (causal_moving_average(s, window) for s in (fn, fr, et, td, ta))
    # A tiny tolerance so that a sample logged at 3.0 s minus rounding counts as circle.
    mask = t >= config.t_start - 1e-9
    k = int(np.count_nonzero(mask))
    if k == 0:
        return None
    # The command change of the window's first sample is taken from the sample before it
    # (unsmoothed: chatter is what the low-level controller receives).
    raw_td = np.asarray(desired_torque, dtype=float)
    changes = np.abs(np.diff(raw_td, axis=0)).mean(axis=1) if raw_td.shape[1] else np.zeros(n - 1)
    window_changes = changes[mask[1:]]
    chatter = float(np.median(window_changes)) if window_changes.size else None
    velocity_ratio_max = None
    if joint_velocity_ratio is not None:
        ratio = np.asarray(joint_velocity_ratio, dtype=float)
        if ratio.ndim != 2 or ratio.shape[0] != n:
            raise ValueError(
                f"joint_velocity_ratio must have shape (T, nq) with T = {n}, got {ratio.shape}"
            )
        if ratio.size and np.all(np.isfinite(ratio)):
            velocity_ratio_max = float(ratio.max())
    converged_pct = mean_iterations = None
    if solver_status is not None:
        status = np.asarray(solver_status).astype(str)
        solved = status != ""
        if np.any(solved):
            converged_pct = float(100.0 * np.mean(status[solved] == "converged"))
    if solver_iterations is not None:
        iterations = np.asarray(solver_iterations, dtype=float)
        iterations = iterations[np.isfinite(iterations)]
        if iterations.size:
            mean_iterations = float(iterations.mean())
    fn, fr, et, td, ta = fn[mask], fr[mask], et[mask], td[mask], ta[mask]
    return EpisodeMetrics(
        position_mae_mm=float(1000.0 * np.mean(np.linalg.norm(et, axis=1))),
        force_mae_n=float(np.mean(np.abs(fn - fr))),
        force_max_n=float(np.max(np.abs(fn))),
        break_pct=float(100.0 * np.count_nonzero(fn <= config.break_threshold) / k),
        torque_mae_nm=float(np.mean(np.abs(td - ta))) if td.shape[1] else 0.0,
        n_samples=k,
        chatter_nm=chatter,
        velocity_ratio_max=velocity_ratio_max,
        converged_pct=converged_pct,
        mean_iterations=mean_iterations,
        **events_values,
    )
