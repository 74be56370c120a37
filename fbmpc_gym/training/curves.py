"""Learning curves: the values of an evaluation, the flat rule, and the figures.

An *evaluation* scores a policy on a fixed set of episodes (tilts × reset seeds): the
training callback (:class:`~fbmpc_gym.training.callbacks.StudyEvalCallback`) does it every
``eval_freq`` policy steps, and a study of the MPCs and the impedance baseline on the same
episodes gives the reference lines. Both reduce their episodes with :func:`score_records`,
so a curve and its reference lines are the same numbers of the same episodes:

========================  =====  ===============================================================
column                    unit   over the evaluation's episodes that ran to the end
========================  =====  ===============================================================
``objective``             –      J of ``fbmpc sweep``: mean(E_λ [N] + E_P [mm]) + 50 · failed
                                 fraction, a failed episode counting 20
                                 (:mod:`fbmpc_gym.evaluation.objective`, ``RL_WEIGHTS``)
``force_mae_n``           N      E_λ, mean
``position_mae_mm``       mm     E_P, mean
``force_max_n``           N      λ_max, max
``break_pct``             %      t_break, max
``chatter_nm``            N·m    chatter (command change per 2 ms step), mean
``landing_overshoot_n``   N      ``max(λ_n − λ̄)`` over the force ramp, mean
``liftoff_samples``       –      samples out of contact after the first touch, mean
``circle_start_error_n``  N      ``max |λ_n − λ̄|`` over the circle's first second, mean
``n_failed``              –      episodes that failed or have no metrics
========================  =====  ===============================================================

Means and maxima follow the study tables (:func:`fbmpc_gym.evaluation.tables.aggregate`,
λ_max and t_break by their maximum, :data:`~fbmpc_gym.evaluation.tables.MAX_METRICS`).

**The flat rule** (:class:`FlatRule`): a curve is flat once its last ``window`` (3)
evaluations after the start of training lie within ``tolerance`` (5 %) of each other:
``max − min <= tolerance · min |value|`` of one column, J by default. J rather than the
episode return: the return's scale is the reward's weighting, which differs between reward
variants, while J is the same for all of them.

Figures (:func:`curve_figure`, :func:`save_curve_figures`): per column, each group's mean
over its seeds against env steps or wall time, with the band from the smallest to the largest
seed, and the references as horizontal lines; :func:`plot_learning_curve` draws one run's
columns.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import types
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from fbmpc_gym.evaluation.metrics import METRIC_LABELS, METRIC_UNITS, EpisodeMetrics
from fbmpc_gym.evaluation.objective import RL_WEIGHTS, objective_value, score_run
from fbmpc_gym.evaluation.tables import MAX_METRICS, aggregate, has_metrics
from fbmpc_gym.validation import check_choice, check_int, check_real

__all__ = [
    "CURVE_METRICS",
    "CURVE_X_AXES",
    "FlatRule",
    "score_records",
    "read_curve",
    "seed_band",
    "curve_figure",
    "save_curve_figures",
    "plot_learning_curve",
]

CURVE_METRICS: tuple[str, ...] = (
    "objective", "force_mae_n", "position_mae_mm", "force_max_n", "break_pct", "chatter_nm",
    "landing_overshoot_n", "liftoff_samples", "circle_start_error_n",
)
"""The columns of an evaluation that are drawn (module docstring), in figure order."""
CURVE_X_AXES: dict[str, str] = {
    "timesteps": "policy steps",
    "env_steps": "env steps (2 ms each)",
    "wall_time_s": "training wall time (s)",
}
"""The x axes a curve is drawn against (columns of ``evaluations.csv``) and their labels."""
_INT_COLUMNS = ("timesteps", "env_steps", "n_failed")
_LABELS = {"objective": "J = E_λ + E_P (+ failures)", "return_mean": "episode return",
           **METRIC_LABELS}
_UNITS = {"objective": "–", "return_mean": "–", **METRIC_UNITS}


def _label(metric: str) -> str:
    unit = _UNITS.get(metric, "")
    return f"{_LABELS.get(metric, metric)} ({unit})" if unit and unit != "–" else _LABELS.get(metric, metric)


# --------------------------------------------------------------------------- values
def score_records(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The columns of :data:`CURVE_METRICS` and ``n_failed`` of one evaluation's episodes.

    :param records: one per episode, in the study's run-record form: ``status`` ("ok" or
        "failed"), ``reason``, ``metrics`` (:meth:`EpisodeMetrics.as_dict`, or None), and
        ``controller``, ``pid``, ``tilt_deg``, ``seed`` (one controller and PID setting).
    :return: column -> value (NaN where no episode has the metric).
    :raises ValueError: for no records, or records of several controllers or PID settings.
    """
    if not records:
        raise ValueError("records must hold at least one episode")
    groups = aggregate(records).groups
    if len(groups) != 1:
        raise ValueError("records must be the episodes of one controller and PID setting, got "
                         f"{[(g.controller, g.pid) for g in groups]}")
    group = groups[0]
    shares, failures = [], 0
    for record in records:
        ok = has_metrics(record)
        result = types.SimpleNamespace(
            ok=ok, reason=record.get("reason"),
            metrics=EpisodeMetrics.from_dict(record["metrics"]) if ok else None)
        value, _ = score_run(result, RL_WEIGHTS)
        shares.append(value)
        failures += not ok
    out: dict[str, Any] = {"objective": objective_value(shares, failures)}
    for name in CURVE_METRICS[1:]:
        s = group.metrics.get(name)
        out[name] = math.nan if s is None else (s.max if name in MAX_METRICS else s.mean)
    out["n_failed"] = group.n_failed
    return out


# --------------------------------------------------------------------------- the flat rule
@dataclasses.dataclass(frozen=True)
class FlatRule:
    """When a learning curve has stopped improving (module docstring)."""

    metric: str = "objective"
    """The column judged: one of :data:`CURVE_METRICS` or ``return_mean``."""
    window: int = 3
    """Number of last evaluations that must agree (>= 2)."""
    tolerance: float = 0.05
    """Largest spread of those evaluations, as a fraction of the smallest |value| (> 0)."""

    def __post_init__(self) -> None:
        check_choice("flat metric", self.metric, CURVE_METRICS + ("return_mean",))
        check_int("flat window", self.window, 2)
        check_real("flat tolerance", self.tolerance, 0.0, strict_low=True)

    def is_flat(self, values: Sequence[float]) -> bool:
        """Whether the last :attr:`window` of ``values`` (oldest first) are within
        :attr:`tolerance` of each other; False for fewer values or a non-finite one."""
        last = np.asarray(list(values)[-self.window:], dtype=float)
        if last.size < self.window or not np.all(np.isfinite(last)):
            return False
        return bool(last.max() - last.min() <= self.tolerance * np.abs(last).min())

    def flat_at(self, rows: Sequence[Mapping[str, Any]]) -> int | None:
        """The policy steps of the first evaluation at which the curve ``rows`` (evaluation
        rows, oldest first; the one before training, at 0 steps, does not count) is flat,
        None if it never is."""
        trained = [r for r in rows if int(r["timesteps"]) > 0]
        values = [float(r.get(self.metric, math.nan)) for r in trained]
        for k in range(self.window, len(trained) + 1):
            if self.is_flat(values[:k]):
                return int(trained[k - 1]["timesteps"])
        return None

    def as_dict(self) -> dict[str, Any]:
        """The rule as plain values (part of a run's identity)."""
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- reading
def _number(key: str, value: Any) -> Any:
    if value is None or value == "":
        return math.nan
    try:
        number = float(value)
    except (TypeError, ValueError):
        return value
    return int(number) if key in _INT_COLUMNS and math.isfinite(number) else number


def read_curve(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of an ``evaluations.csv`` (or of the one in the run directory ``path``) as
    numbers: ints for the step counts and ``n_failed``, NaN for an empty cell (a column the
    run's version did not write); [] if there is no file."""
    path = Path(path)
    if path.is_dir():
        path = path / "evaluations.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        return [{k: _number(k, v) for k, v in row.items()} for row in csv.DictReader(handle)]


# --------------------------------------------------------------------------- figures
def seed_band(runs: Sequence[Sequence[Mapping[str, Any]]], metric: str, x: str = "env_steps",
              ended: Sequence[bool] | None = None,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and spread over the runs (one per seed) of a column at each evaluation.

    The evaluations are matched by their policy steps; at each, the runs that have it count.
    A run that ended (``ended``: flat or at its budget) holds its last value at the later
    steps of the others, so that the mean past its end is not of the remaining seeds alone; a
    run still training drops out. Against ``wall_time_s`` the x of an evaluation is the mean
    wall time of the runs that made it.

    :param runs: each run's evaluation rows (:func:`read_curve`).
    :param metric: the column.
    :param x: one of :data:`CURVE_X_AXES`.
    :param ended: per run, whether it ended; None = none did.
    :return: ``(x, mean, low, high, n)``, one entry per policy-step count with a finite value:
        the x values, the mean, the smallest and largest run's value, and the number of runs.
    """
    check_choice("x", x, tuple(CURVE_X_AXES))
    if ended is not None and len(ended) != len(runs):
        raise ValueError(f"ended must have one flag per run ({len(runs)}), got {len(ended)}")
    values_at: dict[int, list[float]] = {}
    xs_at: dict[int, list[float]] = {}
    lasts: list[tuple[int, float]] = []
    for k, rows in enumerate(runs):
        for r in rows:
            value = float(r.get(metric, math.nan))
            if math.isfinite(value):
                step = int(r["timesteps"])
                values_at.setdefault(step, []).append(value)
                xs_at.setdefault(step, []).append(float(r[x]))
        if ended is not None and ended[k] and rows:
            # its last evaluation, if it has a value: a run that ended on a NaN holds nothing
            last = max(rows, key=lambda r: int(r["timesteps"]))
            value = float(last.get(metric, math.nan))
            if math.isfinite(value):
                lasts.append((int(last["timesteps"]), value))
    steps = sorted(values_at)
    for end, value in lasts:
        for step in steps:
            if step > end:
                values_at[step].append(value)
    values = [np.array(values_at[s]) for s in steps]
    return (np.array([np.mean(xs_at[s]) for s in steps]), np.array([v.mean() for v in values]),
            np.array([v.min() for v in values]), np.array([v.max() for v in values]),
            np.array([v.size for v in values]))


def _draw(ax: Any, groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], metric: str,
          x: str, references: Mapping[str, Mapping[str, Any]],
          ended: Mapping[str, Sequence[bool]]) -> None:
    colors = [f"C{k}" for k in range(10)]
    for k, (name, runs) in enumerate(groups.items()):
        xs, mean, low, high, n = seed_band(runs, metric, x, ended.get(name))
        if not xs.size:
            continue
        color = colors[k % len(colors)]
        ax.plot(xs, mean, "o-", ms=2.5, lw=1.2, color=color,
                label=f"{name} ({len([r for r in runs if r])} seed{'s' if len(runs) != 1 else ''})")
        if np.any(n > 1):
            ax.fill_between(xs, low, high, color=color, alpha=0.2, lw=0)
    # a (shade, dash) pair per line, all different for up to 6 lines
    looks = [(shade, dash) for shade in ("0.1", "0.55") for dash in ("--", "-.", ":")]
    looks = looks[::3] + looks[1::3] + looks[2::3]  # dark dashed, light dashed, dark dash-dot, ...
    for k, (name, row) in enumerate(references.items()):
        value = row.get(metric)
        shade, dash = looks[k % len(looks)]
        if value is not None and math.isfinite(float(value)):
            ax.axhline(float(value), color=shade, lw=1.1, ls=dash,
                       label=f"{name} ({float(value):.3g})")
    ax.set_xlabel(CURVE_X_AXES[x])
    ax.set_ylabel(_label(metric))
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))  # 1e5 steps, not 100000
    ax.grid(alpha=0.3)


def _holds_any(groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
               ended: Mapping[str, Sequence[bool]]) -> bool:
    """Whether some ended run of a group stopped before another run of it (so it holds)."""
    for name, runs in groups.items():
        flags = ended.get(name) or [False] * len(runs)
        ends = [max((int(r["timesteps"]) for r in rows), default=0) for rows in runs]
        if any(flag and end < max(ends) for flag, end in zip(flags, ends)):
            return True
    return False


def curve_figure(groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], metric: str,
                 x: str = "env_steps", references: Mapping[str, Mapping[str, Any]] | None = None,
                 title: str = "", ended: Mapping[str, Sequence[bool]] | None = None) -> Any:
    """One column's learning curves: per group (e.g. ``"ppo_force"``) its mean over seeds
    (line) and the band from its smallest to its largest seed, and each reference (e.g.
    ``"force"`` MPC, ``"impedance"``) as a horizontal line.

    :param groups: group name -> its runs' evaluation rows (:func:`read_curve`), one per seed.
    :param metric: the column, one of :data:`CURVE_METRICS` (or ``return_mean``).
    :param x: one of :data:`CURVE_X_AXES`.
    :param references: name -> its row of :func:`score_records`; None = none.
    :param ended: group name -> per run, whether it ended (:func:`seed_band`); None = none.
    :return: a pyplot-free :class:`matplotlib.figure.Figure`.
    """
    from fbmpc_gym.evaluation.plots import new_figure  # noqa: PLC0415

    check_choice("metric", metric, CURVE_METRICS + ("return_mean",))
    fig = new_figure(7.5, 4.5)
    ax = fig.subplots()
    _draw(ax, groups, metric, x, references or {}, ended or {})
    ax.legend(fontsize=7, loc="best")
    held = "; an ended seed holds its last value" if _holds_any(groups, ended or {}) else ""
    ax.set_title(title or f"{_label(metric)}: mean over seeds, band min-max{held}", fontsize=10)
    fig.tight_layout()
    return fig


def save_curve_figures(groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
                       directory: str | os.PathLike,
                       references: Mapping[str, Mapping[str, Any]] | None = None,
                       metrics: Iterable[str] = CURVE_METRICS,
                       x_axes: Iterable[str] = ("env_steps", "wall_time_s"),
                       ended: Mapping[str, Sequence[bool]] | None = None) -> list[Path]:
    """Save :func:`curve_figure` of every metric against every x axis as
    ``<directory>/<metric>_vs_<x>.png`` (x ``env_steps`` or ``wall_time``).

    :return: the paths written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for metric in metrics:
        for x in x_axes:
            path = directory / f"{metric}_vs_{x.removesuffix('_s')}.png"
            curve_figure(groups, metric, x, references, ended=ended).savefig(path, dpi=100)
            paths.append(path)
    return paths


def plot_learning_curve(evaluations_csv: str | os.PathLike, png_path: str | os.PathLike,
                        baseline: Mapping[str, Any] | None = None, title: str = "",
                        x: str = "timesteps") -> Path:
    """Draw one run's evaluations: the return and every :data:`CURVE_METRICS` column
    against ``x``, the zero-residual baseline's values (``baseline.json``) dashed.

    :param evaluations_csv: the run's ``evaluations.csv`` (or its directory).
    :param png_path: the figure to write (PNG).
    :param baseline: the values drawn as the reference line, or None.
    :param title: figure title.
    :param x: one of :data:`CURVE_X_AXES`.
    :return: the PNG path.
    :raises ValueError: if the file has no rows.
    """
    from fbmpc_gym.evaluation.plots import new_figure  # noqa: PLC0415

    rows = read_curve(evaluations_csv)
    if not rows:
        raise ValueError(f"evaluations_csv: {evaluations_csv} has no rows")
    panels = ("return_mean",) + CURVE_METRICS
    fig = new_figure(16, 7.5)
    axes = fig.subplots(2, 5).ravel()
    refs = {"zero residual": baseline} if baseline else {}
    for ax, metric in zip(axes, panels):
        _draw(ax, {"trained policy": [rows]}, metric, x, refs, {})
        ax.set_title(_LABELS.get(metric, metric), fontsize=9)
    axes[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=90)
    return png_path
