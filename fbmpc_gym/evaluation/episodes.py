"""One evaluation episode: roll a policy out, log the ground truth, compute the metrics.

A *policy* is any object with stable-baselines3's ``PolicyPredictor`` method
``predict(observation, state, episode_start, deterministic) -> (action, state)``: the MPC
agents, the baselines and SB3 models alike (:class:`Policy`). :func:`run_episode` never
raises for what can go wrong inside an episode (the policy raises, returns a non-finite or
misshapen action, the simulation diverges or the env terminates): it returns an
:class:`EpisodeResult` with ``status="failed"`` and the reason, and then no metrics.

Series are logged once per env step (2 ms) *after* the step, from ``info`` (the simulator's
ground truth, never the noisy observation); references come from the env's task
(``env.unwrapped.task``), the one copy of the schedule, at the logged times.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import tempfile
import time as _time
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping, Protocol, runtime_checkable

import numpy as np

try:
    import resource
except ImportError:  # pragma: no cover - Windows
    resource = None  # type: ignore[assignment]

from fbmpc_gym.envs.task import Phase
from fbmpc_gym.evaluation.metrics import EpisodeMetrics, EventWindows, MetricsConfig, compute_metrics

__all__ = [
    "Policy",
    "EpisodeSeries",
    "EpisodeResult",
    "run_episode",
    "json_safe",
    "write_atomic",
]

def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file of its own in the same directory, so
    that a reader never sees half a file and two processes writing the same path (two grids'
    reference study) never share a temporary."""
    path = Path(path)
    handle, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.replace(name, path)
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise


Status = Literal["ok", "failed"]
_RUSAGE_THREAD = getattr(resource, "RUSAGE_THREAD", None)  # Linux only


@runtime_checkable
class Policy(Protocol):
    """SB3's ``PolicyPredictor`` protocol: what :func:`run_episode` needs from a policy."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Action for ``observation`` (for the polishing env: joint torques, N·m) and the next state."""
        ...


_SERIES_FIELDS: dict[str, str] = {
    "time": "s, (T,)",
    "force": "N, (T, 3): contact force of the table on the tool, world",
    "force_normal": "N, (T,): normal force, positive when pushing",
    "force_reference": "N, (T,): λ̄(t)",
    "tool_position": "m, (T, 3): contact frame, world",
    "position_reference": "m, (T, 3): p̄(t), world",
    "tangential_error": "m, (T, 2): tool minus reference in the table's tangent axes",
    "desired_torque": "N·m, (T, nq): the policy's action",
    "applied_torque": "N·m, (T, nq): the torque really applied",
    "phase": "(T,) int: 0 reach, 1 approach, 2 contact, 3 circle",
    "in_contact": "(T,) bool",
    "joint_velocity_ratio": "(T, nq): true |dq_j| / dq_max,j (NaN where the env does not report it)",
}


@dataclasses.dataclass(frozen=True)
class EpisodeSeries:
    """Time series of one episode, one row per env step, logged after the step (SI units)."""

    time: np.ndarray
    """Simulation time of each sample, s, shape (T,)."""
    force: np.ndarray
    """Ground-truth contact force of the table on the tool, N, world, shape (T, 3)."""
    force_normal: np.ndarray
    """Ground-truth normal force, positive when pushing, N, shape (T,)."""
    force_reference: np.ndarray
    """Normal force reference λ̄(t), N, shape (T,)."""
    tool_position: np.ndarray
    """Ground-truth contact-frame position, m, world, shape (T, 3)."""
    position_reference: np.ndarray
    """Position reference p̄(t), m, world, shape (T, 3)."""
    tangential_error: np.ndarray
    """Tool minus reference in the tilted table's tangent axes, m, shape (T, 2)."""
    desired_torque: np.ndarray
    """Desired joint torque τd (the action), N·m, shape (T, nq)."""
    applied_torque: np.ndarray
    """Joint torque really applied τ̂, N·m, shape (T, nq)."""
    phase: np.ndarray
    """Task phase (0 reach, 1 approach, 2 contact, 3 circle), shape (T,), int."""
    in_contact: np.ndarray
    """Whether the tool touches the table, shape (T,), bool."""
    joint_velocity_ratio: np.ndarray
    """True joint speed over its limit, |dq_j| / dq_max,j, shape (T, nq); NaN where the env's
    ``info`` has no ``joint_velocity_ratio`` (and in series saved before it was logged)."""

    @property
    def n_steps(self) -> int:
        """Number of samples T."""
        return int(self.time.shape[0])

    @property
    def circle_start(self) -> float | None:
        """Time of the first sample logged in the circle phase, s: the run's own task's
        ``circle_start``, to within one step; None when no sample reached the circle (or the
        env logged no phase)."""
        circle = np.flatnonzero(self.phase == int(Phase.CIRCLE))
        return float(self.time[circle[0]]) if circle.size else None

    def arrays(self) -> dict[str, np.ndarray]:
        """The fields as a dict of arrays (what :meth:`save_npz` writes)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "EpisodeSeries":
        """Inverse of :meth:`arrays` (a missing ``joint_velocity_ratio`` becomes NaN)."""
        values = {name: np.asarray(arrays[name]) for name in _SERIES_FIELDS if name in arrays}
        if "joint_velocity_ratio" not in values:
            shape = np.shape(values["desired_torque"])
            values["joint_velocity_ratio"] = np.full(shape, np.nan)
        return cls(**values)

    @classmethod
    def empty(cls, nq: int) -> "EpisodeSeries":
        """A series with no samples and ``nq`` joints."""
        z = np.zeros
        return cls(
            time=z(0), force=z((0, 3)), force_normal=z(0), force_reference=z(0),
            tool_position=z((0, 3)), position_reference=z((0, 3)), tangential_error=z((0, 2)),
            desired_torque=z((0, nq)), applied_torque=z((0, nq)), phase=z(0, dtype=int),
            in_contact=z(0, dtype=bool), joint_velocity_ratio=z((0, nq)),
        )


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """Outcome of :func:`run_episode`: series, solver statistics, metrics and status."""

    series: EpisodeSeries
    """The logged time series (up to the failure, if any)."""
    metrics: EpisodeMetrics | None
    """Circle-phase metrics; None if the episode failed or never reached the circle phase."""
    status: Status
    """``"ok"``, or ``"failed"`` (policy exception, bad action, non-finite state, env
    termination or env exception)."""
    reason: str | None = None
    """Why the episode failed, None if ok."""
    solver_stats: dict[str, np.ndarray] | None = None
    """Per-step solver statistics when the policy has ``solver_stats`` (one array of length T
    per field of the stats dataclass; NaN or "" where a step had none), else None."""
    seed: int | None = None
    """The seed passed to ``env.reset``."""
    options: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The options passed to ``env.reset`` (e.g. ``{"tilt_deg": 4.0}``)."""
    wall_time_s: float = 0.0
    """Wall-clock duration of the rollout, s."""
    cpu_time_s: float | None = None
    """CPU time of the thread that ran the rollout, over the same span as ``wall_time_s``,
    s (``time.thread_time``). ``wall_time_s - cpu_time_s`` is the time the rollout waited:
    preempted by other processes, or blocked. None in records saved before it was logged."""
    involuntary_context_switches: int | None = None
    """Times the rollout's thread was preempted (``ru_nivcsw`` of ``RUSAGE_THREAD``) during
    the rollout; None where the platform has no per-thread usage (only Linux has it) and in
    records saved before it was logged."""
    policy_failure_count: int | None = None
    """The policy's ``failure_count`` at the end (MPC solves that fell back), if it has one."""

    @property
    def ok(self) -> bool:
        """True if the episode ran to its end without failure."""
        return self.status == "ok"

    def solver_summary(self) -> dict[str, Any] | None:
        """Compact solver statistics: steps with stats, per-status counts, mean/max of numbers."""
        if self.solver_stats is None:
            return None
        summary: dict[str, Any] = {}
        for name, values in self.solver_stats.items():
            if values.dtype.kind in "USO":
                labels, counts = np.unique(values[values != ""], return_counts=True)
                summary[f"{name}_counts"] = {str(k): int(c) for k, c in zip(labels, counts)}
            else:
                finite = values[np.isfinite(values)]
                if finite.size:
                    summary[f"{name}_mean"] = float(np.mean(finite))
                    summary[f"{name}_max"] = float(np.max(finite))
                summary.setdefault("steps_with_stats", int(finite.size))
        return summary

    def to_record(self) -> dict[str, Any]:
        """A JSON-ready summary: status, reason, seed, options, metrics, solver summary."""
        return json_safe(
            {
                "status": self.status,
                "reason": self.reason,
                "seed": self.seed,
                "options": dict(self.options),
                "n_steps": self.series.n_steps,
                "final_time_s": float(self.series.time[-1]) if self.series.n_steps else 0.0,
                "wall_time_s": self.wall_time_s,
                "cpu_time_s": self.cpu_time_s,
                "involuntary_context_switches": self.involuntary_context_switches,
                "metrics": self.metrics.as_dict() if self.metrics is not None else None,
                "policy_failure_count": self.policy_failure_count,
                "solver": self.solver_summary(),
            }
        )

    def save(self, directory: str | os.PathLike, stem: str, extra: Mapping[str, Any] | None = None) -> Path:
        """Write ``<stem>.npz`` (series and solver stats) then ``<stem>.json`` (the record).

        Both are written to a temporary name and renamed, so a present JSON file means the
        run is complete (what resuming a study relies on).

        :param directory: output directory (created if missing).
        :param stem: file name without extension.
        :param extra: more JSON-ready keys to put in the record (e.g. the study's run key).
        :return: the path of the JSON file.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = {f"series/{k}": v for k, v in self.series.arrays().items()}
        if self.solver_stats is not None:
            arrays.update({f"solver/{k}": v for k, v in self.solver_stats.items()})
        npz = io.BytesIO()
        np.savez_compressed(npz, **arrays)
        write_atomic(directory / f"{stem}.npz", npz.getvalue())
        record = self.to_record()
        record.update(json_safe(dict(extra or {})))
        json_path = directory / f"{stem}.json"
        write_atomic(json_path, json.dumps(record, indent=2, ensure_ascii=False).encode("utf-8"))
        return json_path

    @classmethod
    def load(cls, json_path: str | os.PathLike) -> "EpisodeResult":
        """Read a result written by :meth:`save` (its ``.json`` and the ``.npz`` beside it)."""
        json_path = Path(json_path)
        record = json.loads(json_path.read_text())
        with np.load(json_path.with_suffix(".npz"), allow_pickle=False) as data:
            series = EpisodeSeries.from_arrays(
                {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("series/")}
            )
            solver = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("solver/")}
        metrics = record.get("metrics")
        return cls(
            series=series,
            metrics=EpisodeMetrics.from_dict(metrics) if metrics else None,
            status=record["status"],
            reason=record.get("reason"),
            solver_stats=solver or None,
            seed=record.get("seed"),
            options=dict(record.get("options") or {}),
            wall_time_s=float(record.get("wall_time_s", 0.0)),
            cpu_time_s=record.get("cpu_time_s"),
            involuntary_context_switches=record.get("involuntary_context_switches"),
            policy_failure_count=record.get("policy_failure_count"),
        )


def json_safe(value: Any) -> Any:
    """Recursively convert numpy scalars/arrays to Python types and non-finite floats to None."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _stats_fields(stats: Any) -> dict[str, Any]:
    """Scalar fields of a solver-stats object (dataclass, mapping or plain object)."""
    if dataclasses.is_dataclass(stats) and not isinstance(stats, type):
        items = {f.name: getattr(stats, f.name) for f in dataclasses.fields(stats)}
    elif isinstance(stats, Mapping):
        items = dict(stats)
    else:
        items = dict(vars(stats)) if hasattr(stats, "__dict__") else {}
    out: dict[str, Any] = {}
    for name, value in items.items():
        if isinstance(value, (str, bool, np.bool_, int, float, np.integer, np.floating)):
            out[name] = value
        elif hasattr(value, "name") and isinstance(getattr(value, "name"), str):  # Enum
            out[name] = value.name
    return out


def _is_frozen_dataclass(stats: Any) -> bool:
    params = getattr(type(stats), "__dataclass_params__", None)
    return bool(params is not None and params.frozen)


def _stack_stats(rows: list[dict[str, Any] | None]) -> dict[str, np.ndarray] | None:
    names: dict[str, bool] = {}
    for row in rows:
        for name, value in (row or {}).items():
            names[name] = names.get(name, False) or isinstance(value, str)
    if not names:
        return None
    out: dict[str, np.ndarray] = {}
    for name, is_text in names.items():
        if is_text:
            out[name] = np.array([str((row or {}).get(name, "")) for row in rows], dtype=str)
        else:
            out[name] = np.array(
                [float((row or {}).get(name, np.nan)) for row in rows], dtype=float
            )
    return out


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _all_finite(arrays: Iterable[np.ndarray], obs: Any) -> bool:
    """One vectorised finiteness check of the ground-truth arrays and the observation."""
    values = list(obs.values()) if isinstance(obs, Mapping) else [obs]
    flat = np.concatenate([np.ravel(v) for v in arrays] + [np.ravel(v) for v in values])
    return bool(np.isfinite(flat.astype(float, copy=False)).all())


def _thread_preemptions() -> int | None:
    """Involuntary context switches of the calling thread so far, None where the platform
    has no per-thread resource usage."""
    if _RUSAGE_THREAD is None:
        return None
    return int(resource.getrusage(_RUSAGE_THREAD).ru_nivcsw)


_INFO_KEYS = (
    "contact_force",
    "contact_force_normal",
    "tool_position",
    "tangential_position_error",
    "applied_torque",
)


def run_episode(
    env: Any,
    policy: Policy,
    *,
    seed: int | None = None,
    options: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    deterministic: bool = True,
    metrics_config: MetricsConfig = MetricsConfig(),
    step_callback: Callable[[Any, int, Any, Mapping[str, Any]], None] | None = None,
) -> EpisodeResult:
    """Run one episode of ``policy`` in the polishing ``env`` and compute its metrics.

    Calls ``policy.reset()`` if the policy has one, then ``env.reset(seed=seed,
    options=options)``, then steps until the env truncates (its time limit, 5000 steps = 10 s),
    ``max_steps`` steps are done, or something fails. ``episode_start`` is ``[True]`` on the
    first ``predict`` call and ``[False]`` after.

    Failures (recorded, never raised): the policy's ``predict`` raises; the action is not
    finite or cannot be reshaped to the action space; ``env.step`` raises; the observation or
    the logged ground truth is not finite; the env terminates (``terminated=True``, the reason
    from ``info["termination_reason"]``). A failed episode keeps its series up to the failure
    and has no metrics.

    :param env: a polishing env (``gym.make(fbmpc_gym.ENV_ID, ...)``), or any env
        with the same ``info`` keys.
    :param policy: an object with ``predict(obs, state, episode_start, deterministic)``.
    :param seed: seed for ``env.reset``: the same seed gives the same bias draw.
    :param options: options for ``env.reset``, e.g. ``{"tilt_deg": 4.0}``.
    :param max_steps: stop after this many steps (each ``env.unwrapped.dt`` = 2 ms) with
        status ok; None runs to the env's end. The metrics need samples at t >= 3 s.
    :param deterministic: passed to ``predict``.
    :param metrics_config: circle window, smoothing and break threshold of the metrics.
    :param step_callback: called as ``step_callback(env, step_index, obs, info)`` after each
        step (e.g. to grab video frames); its exceptions propagate.
    :return: the episode's :class:`EpisodeResult`.
    :raises TypeError: if ``policy`` has no ``predict`` method.
    :raises ValueError: if ``max_steps`` is not a positive int or None.
    """
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(
            "policy must have predict(observation, state, episode_start, deterministic) "
            f"(SB3's PolicyPredictor), got {type(policy).__name__}"
        )
    if max_steps is not None and not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise ValueError(f"max_steps must be an int >= 1 or None, got {max_steps!r}")
    options = dict(options or {})
    nq = int(np.prod(env.action_space.shape))
    action_shape = tuple(env.action_space.shape)
    task = getattr(env.unwrapped, "task", None)

    rows: dict[str, list[Any]] = {k: [] for k in _SERIES_FIELDS}
    stats_rows: list[dict[str, Any] | None] = []
    has_stats = hasattr(policy, "solver_stats")
    status: Status = "ok"
    reason: str | None = None
    start, cpu_start, switches_start = _time.perf_counter(), _time.thread_time(), _thread_preemptions()

    def fail(why: str) -> None:
        nonlocal status, reason
        status, reason = "failed", why

    try:
        if callable(getattr(policy, "reset", None)):
            policy.reset()
        obs, _ = env.reset(seed=seed, options=options)
    except Exception as exc:  # noqa: BLE001 - recorded as the failure reason
        fail(f"reset raised {_describe(exc)}")
        obs = None
    state = None
    step = 0
    no_velocity_ratio = np.full(nq, np.nan)
    not_start = np.array([False])
    not_start.flags.writeable = False  # shared by every call after the first
    while status == "ok" and (max_steps is None or step < max_steps):
        try:
            action, state = policy.predict(
                obs, state=state, episode_start=np.array([True]) if step == 0 else not_start,
                deterministic=deterministic,
            )
        except Exception as exc:  # noqa: BLE001
            fail(f"policy raised {_describe(exc)} at step {step}")
            break
        if has_stats:
            stats = getattr(policy, "solver_stats", None)
            # An immutable stats object is kept as is and read after the loop (cheaper than
            # converting it at every step); a mutable one may change later: read it now.
            stats_rows.append(stats if stats is None or _is_frozen_dataclass(stats) else _stats_fields(stats))
        try:
            action = np.asarray(action, dtype=float)
        except (TypeError, ValueError) as exc:
            fail(f"policy returned a non-numeric action ({_describe(exc)}) at step {step}")
            break
        if action.shape != action_shape:
            if action.size != nq:
                fail(
                    f"policy returned an action of shape {action.shape}, expected {action_shape} "
                    f"at step {step}"
                )
                break
            action = action.reshape(action_shape)
        if not np.all(np.isfinite(action)):
            fail(f"policy returned a non-finite action at step {step}")
            break
        try:
            obs, _, terminated, truncated, info = env.step(action)
        except Exception as exc:  # noqa: BLE001
            fail(f"env.step raised {_describe(exc)} at step {step}")
            break
        step += 1
        try:
            sample = {k: np.asarray(info[k], dtype=float) for k in _INFO_KEYS}
        except KeyError as exc:
            fail(f"env info lacks the ground-truth key {exc} (see fbmpc_gym.evaluation.episodes)")
            break
        if not _all_finite(sample.values(), obs):
            fail(f"non-finite state (observation or ground truth) at step {step}")
            break
        rows["time"].append(float(info.get("time", step * float(env.unwrapped.dt))))
        rows["force"].append(sample["contact_force"].reshape(3))
        rows["force_normal"].append(float(sample["contact_force_normal"]))
        rows["tool_position"].append(sample["tool_position"].reshape(3))
        rows["tangential_error"].append(sample["tangential_position_error"].reshape(2))
        rows["desired_torque"].append(np.asarray(info.get("desired_torque", action), float).reshape(nq))
        rows["applied_torque"].append(sample["applied_torque"].reshape(nq))
        rows["phase"].append(int(info.get("phase", -1)))
        rows["in_contact"].append(bool(info.get("in_contact", sample["contact_force_normal"] > 0)))
        ratio = info.get("joint_velocity_ratio", no_velocity_ratio)
        rows["joint_velocity_ratio"].append(ratio if np.shape(ratio) == (nq,) else no_velocity_ratio)
        if task is None:
            rows["position_reference"].append(np.asarray(obs["p_ref"], float).reshape(3))
            rows["force_reference"].append(float(np.asarray(obs["force_ref"]).reshape(-1)[0]))
        if step_callback is not None:
            step_callback(env, step - 1, obs, info)
        if terminated:
            why = info.get("termination_reason") or "unspecified"
            fail(f"env terminated at t = {rows['time'][-1]:.3f} s: {why}")
            break
        if truncated:
            break
    wall, cpu = _time.perf_counter() - start, _time.thread_time() - cpu_start
    switches_end = _thread_preemptions()
    switches = None if switches_end is None or switches_start is None else switches_end - switches_start

    if rows["time"]:
        times = np.asarray(rows["time"], dtype=float)
        if task is not None:
            p_ref, f_ref, _ = task.references(times)
        else:
            p_ref = np.asarray(rows["position_reference"], float)
            f_ref = np.asarray(rows["force_reference"], float)
        series = EpisodeSeries(
            time=times,
            force=np.asarray(rows["force"], float),
            force_normal=np.asarray(rows["force_normal"], float),
            force_reference=np.asarray(f_ref, float),
            tool_position=np.asarray(rows["tool_position"], float),
            position_reference=np.asarray(p_ref, float),
            tangential_error=np.asarray(rows["tangential_error"], float),
            desired_torque=np.asarray(rows["desired_torque"], float),
            applied_torque=np.asarray(rows["applied_torque"], float),
            phase=np.asarray(rows["phase"], int),
            in_contact=np.asarray(rows["in_contact"], bool),
            joint_velocity_ratio=np.asarray(rows["joint_velocity_ratio"], float).reshape(-1, nq),
        )
    else:
        series = EpisodeSeries.empty(nq)
    solver_stats = None
    if has_stats:
        solver_stats = _stack_stats([
            row if row is None or isinstance(row, dict) else _stats_fields(row)
            for row in stats_rows[: series.n_steps]
        ])
    metrics = None
    if status == "ok" and series.n_steps:
        stats = solver_stats or {}
        # the pushes of this episode (a callable source draws them at reset)
        events = None if task is None else EventWindows.of(
            task, getattr(env.unwrapped, "disturbances", ()) or ())
        try:
            metrics = compute_metrics(
                series.time, series.force_normal, series.force_reference,
                series.tangential_error, series.desired_torque, series.applied_torque,
                metrics_config, joint_velocity_ratio=series.joint_velocity_ratio,
                solver_status=stats.get("status"), solver_iterations=stats.get("iterations"),
                events=events,
            )
        except ValueError as exc:
            fail(f"metrics could not be computed: {exc}")
    failures = getattr(policy, "failure_count", None)
    return EpisodeResult(
        series=series,
        metrics=metrics,
        status=status,
        reason=reason,
        solver_stats=solver_stats,
        seed=seed,
        options=options,
        wall_time_s=wall,
        cpu_time_s=cpu,
        involuntary_context_switches=switches,
        policy_failure_count=int(failures) if isinstance(failures, (int, np.integer)) else None,
    )
