"""The tables and figures of an experiment (:mod:`fbmpc_gym.evaluation.experiments`).

The metrics are computed again from each run's saved series over the experiment's own window,
t >= the task's ``circle_start`` (the study's metrics use the default 3 s):

* ``controllers``, ``sweep``, ``heatmap``, ``effects`` layouts: one value per run;
* ``circles``: one value per complete circle (period 2π/ω from ``circle_start``), mean ± std
  over the circles of all runs of a group (the paper's Table V: over the 10 circles of a run);
* ``pushes``: separately over the samples inside the pushes' [start, end) windows and outside.

Given the controllers' sample costs (``build_table(..., sample_costs=...)``, as
:func:`~fbmpc_gym.evaluation.experiments.run_experiment` passes them), the tables end with the
row "env steps to make it" (the ``sweep``, ``heatmap`` and ``effects`` layouts: one table of it
after their metrics), the same for every variant of a controller: a variant runs its weights.
The CSV and JSON rows get the columns ``sample_cost_env_steps`` and ``sample_cost_lower_bound``.

A group is (controller, variant, PID). Failed runs are left out of the means and counted; for
``stable_pct`` they count as unstable: a run is *stable* if it finished (no divergence or
termination), lost contact in less than 1 % of the window and never pushed harder than twice
the largest force reference.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fbmpc_gym.evaluation.episodes import EpisodeResult, json_safe
from fbmpc_gym.evaluation.plots import new_figure, plot_force, plot_position_error
from fbmpc_gym.evaluation.sample_cost import SampleCost, check_sample_costs
from fbmpc_gym.evaluation.store import RunKey
from fbmpc_gym.evaluation.tables import (
    SAMPLE_COST_LABEL, SAMPLE_COST_NOTE, rows_as_csv, sample_cost_cell, sample_cost_columns,
    write_table_files,
)

__all__ = ["EXPERIMENT_METRICS", "GroupRow", "ExperimentTable", "run_values", "build_table",
           "write_outputs"]

EXPERIMENT_METRICS: dict[str, tuple[str, str, str]] = {
    "force_mae_n": ("E_λ", "N", "mean"),
    "position_mae_mm": ("E_P", "mm", "mean"),
    "force_max_n": ("λ_max", "N", "max"),
    "break_pct": ("t_break", "%", "max"),
    "solve_time_ms": ("solve time", "ms", "mean"),
    "stable_pct": ("stable runs", "%", "share"),
}
"""Metric name -> (symbol, unit, aggregate over a group: mean ± std, max, or share of runs)."""
STABLE_BREAK_PCT = 1.0
"""A stable run loses contact in less than this share of its window, %."""
STABLE_FORCE_FACTOR = 2.0
"""A stable run never pushes harder than this times the largest force reference."""


def _window_values(t: np.ndarray, fn: np.ndarray, fr: np.ndarray, et: np.ndarray,
                   mask: np.ndarray) -> dict[str, float]:
    if not np.any(mask):
        return {}
    return {
        "force_mae_n": float(np.mean(np.abs(fn[mask] - fr[mask]))),
        "position_mae_mm": float(1000.0 * np.mean(np.linalg.norm(et[mask], axis=1))),
        "force_max_n": float(np.max(np.abs(fn[mask]))),
        "break_pct": float(100.0 * np.mean(fn[mask] <= 1e-3)),
    }


def run_values(result: EpisodeResult | None, record: Mapping[str, Any], layout: str, circle_start: float,
               angular_speed: float, pushes: Sequence[tuple[float, float]] = ()) -> dict[str, Any]:
    """The experiment metrics of one run.

    :param result: the run's saved series (None if it has none, e.g. construction failed).
    :param record: its run record (status, solver summary).
    :param layout: the experiment's table layout.
    :param circle_start: start of the evaluated window, s.
    :param angular_speed: circle speed, rad/s (the period of the ``circles`` layout).
    :param pushes: [start, end) windows of the pushes, s.
    :return: ``{"ok": bool, "stable": bool, "values": {metric: [value, ...]}}``; a
        ``pushes`` layout names its metrics ``<metric>@in`` and ``<metric>@out``.
    """
    ok = record.get("status") == "ok"
    out: dict[str, Any] = {"ok": ok, "stable": False, "values": {}}
    if result is None or not result.series.n_steps:
        return out
    s = result.series
    t, fn, fr, et = s.time, s.force_normal, s.force_reference, s.tangential_error
    window = t >= circle_start - 1e-9
    whole = _window_values(t, fn, fr, et, window)
    if whole:
        limit = STABLE_FORCE_FACTOR * max(float(np.max(fr[window])), 1e-9)
        out["stable"] = ok and whole["break_pct"] < STABLE_BREAK_PCT and whole["force_max_n"] <= limit
    if not ok:
        return out
    values: dict[str, list[float]] = {}
    if layout == "circles":
        period = 2.0 * math.pi / angular_speed
        n = int(math.floor((t[-1] - circle_start) / period + 1e-6))
        for i in range(n):
            a, b = circle_start + i * period, circle_start + (i + 1) * period
            for k, v in _window_values(t, fn, fr, et, (t >= a - 1e-9) & (t < b - 1e-9)).items():
                values.setdefault(k, []).append(v)
    elif layout == "pushes":
        inside = np.zeros_like(window)
        for a, b in pushes:
            inside |= (t >= a - 1e-9) & (t < b - 1e-9)
        for where, mask in (("in", window & inside), ("out", window & ~inside)):
            for k, v in _window_values(t, fn, fr, et, mask).items():
                values[f"{k}@{where}"] = [v]
    else:
        values = {k: [v] for k, v in whole.items()}
    solve = (record.get("solver") or {}).get("solve_time_s_mean")
    if solve is not None:
        values["solve_time_ms"] = [1000.0 * float(solve)]
    out["values"] = values
    return out


@dataclasses.dataclass(frozen=True)
class GroupRow:
    """One group's metrics: (controller, variant, PID) over its runs."""

    controller: str
    """Registry name of the controller."""
    variant: str
    """Variant label ("" = nominal)."""
    pid: bool
    """Torque PID on."""
    parameters: dict[str, Any]
    """The variant's swept values, ``"agent.horizon" -> 5``."""
    n_ok: int
    """Runs that finished."""
    n_failed: int
    """Runs that failed."""
    stats: dict[str, dict[str, float]]
    """Metric -> {"mean", "std", "max", "n"} (``stable_pct`` -> {"mean": share %, "n": runs})."""
    failures: tuple[str, ...] = ()
    """One line per failed run."""

    def cell(self, metric: str) -> str:
        """The table cell of ``metric``: mean ± std, the max, or the share, "—" if none."""
        s = self.stats.get(metric)
        if s is None:
            return "—"
        how = EXPERIMENT_METRICS[metric.split("@")[0]][2]
        if how == "max":
            return f"{s['max']:.2f}"
        if how == "share":
            return f"{s['mean']:.0f} ({s['n']} runs)"
        return f"{s['mean']:.2f} ± {s['std']:.2f}"


def _label(metric: str) -> str:
    base, _, where = metric.partition("@")
    symbol, unit, how = EXPERIMENT_METRICS[base]
    suffix = {"in": ", in the pushes", "out": ", out of the pushes"}.get(where, "")
    how = {"mean": "mean ± std", "max": "max", "share": "share"}[how]
    return f"{symbol} ({unit}){suffix}, {how}"


@dataclasses.dataclass(frozen=True)
class ExperimentTable:
    """An experiment's aggregate, in its layout, with the hardware values beside ours."""

    name: str
    """Experiment name."""
    layout: str
    """Table layout."""
    title: str
    """Heading."""
    metrics: tuple[str, ...]
    """Metrics shown (``pushes``: each as ``@in`` and ``@out``)."""
    axes: tuple[str, ...]
    """The swept parameters."""
    groups: tuple[GroupRow, ...]
    """Groups in grid order."""
    hardware_values: dict[str, dict[str, tuple[float, float | None]]]
    """controller -> metric -> (mean, std or None), the paper's hardware results."""
    hardware_note: str
    """Where they come from."""
    sample_costs: Mapping[str, SampleCost | None] | None = None
    """Controller -> the env steps spent to make it (None: unknown); None: no sample-cost
    row."""

    def sample_cost(self, controller: str) -> SampleCost | None:
        """The sample cost of ``controller``, None if unknown or not given."""
        return (self.sample_costs or {}).get(controller)

    def _sample_cost_row(self) -> list[str]:
        """The sample-cost row of a table with one (ours, hardware) column pair per controller."""
        row = [SAMPLE_COST_LABEL]
        for c in self.controllers:
            row += [sample_cost_cell(self.sample_cost(c)), ""]
        return ["| " + " | ".join(row) + " |"]

    @property
    def controllers(self) -> list[str]:
        """Controllers in order."""
        return list(dict.fromkeys(g.controller for g in self.groups))

    @property
    def variants(self) -> list[str]:
        """Variant labels in order."""
        return list(dict.fromkeys(g.variant for g in self.groups))

    def group(self, controller: str, variant: str = "", pid: bool | None = None) -> GroupRow | None:
        """The group of (controller, variant[, PID]), or None."""
        return next((g for g in self.groups if g.controller == controller and g.variant == variant
                     and (pid is None or g.pid == pid)), None)

    def _hardware(self, controller: str, metric: str) -> str:
        value = self.hardware_values.get(controller, {}).get(metric.split("@")[0])
        if value is None:
            return "—"
        return f"{value[0]:.2f}" + ("" if value[1] is None else f" ± {value[1]:.2f}")

    def to_markdown(self) -> str:
        """The table(s) of the layout, then the runs and failures."""
        lines = [f"## {self.title}", ""]
        pids = sorted({g.pid for g in self.groups})
        for pid in pids:
            groups = [g for g in self.groups if g.pid == pid]
            if len(pids) > 1:
                lines += [f"### {'with' if pid else 'without'} torque PID", ""]
            if self.layout in ("controllers", "circles", "pushes"):
                header = ["metric"]
                for c in self.controllers:
                    header += [f"{c} (ours)", f"{c} (hardware)"]
                lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                for metric in self.metrics:
                    row = [_label(metric)]
                    for c in self.controllers:
                        g = next((g for g in groups if g.controller == c), None)
                        row += [g.cell(metric) if g else "—", self._hardware(c, metric)]
                    lines.append("| " + " | ".join(row) + " |")
                row = ["runs ok / failed"]
                for c in self.controllers:
                    g = next((g for g in groups if g.controller == c), None)
                    row += [f"{g.n_ok} / {g.n_failed}" if g else "—", ""]
                lines.append("| " + " | ".join(row) + " |")
                if self.sample_costs is not None:
                    lines += self._sample_cost_row()
                lines.append("")
            elif self.layout == "heatmap":
                first, second = self.axes
                for c in self.controllers:
                    mine = [g for g in groups if g.controller == c]
                    rows = list(dict.fromkeys(g.parameters[first] for g in mine))
                    cols = list(dict.fromkeys(g.parameters[second] for g in mine))
                    for metric in self.metrics:
                        lines += [f"**{c}: {_label(metric)}**, rows {first}, columns {second}", ""]
                        header = [f"{first} \\ {second}", *(f"{v:g}" for v in cols)]
                        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                        for r in rows:
                            cells = [next((g.cell(metric) for g in mine if g.parameters[first] == r
                                           and g.parameters[second] == col), "—") for col in cols]
                            lines.append("| " + " | ".join([f"{r:g}", *cells]) + " |")
                        lines.append("")
            else:  # sweep, effects: rows = variants
                nominal = self.variants[0]
                for metric in self.metrics:
                    lines += [f"**{_label(metric)}**" + (
                        f" (Δ against {nominal!r})" if self.layout == "effects" else ""), ""]
                    header = ["variant", *self.controllers]
                    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                    for v in self.variants:
                        cells = []
                        for c in self.controllers:
                            g = next((g for g in groups if g.controller == c and g.variant == v), None)
                            cell = g.cell(metric) if g else "—"
                            base = next((b for b in groups if b.controller == c and b.variant == nominal), None)
                            if (self.layout == "effects" and g and base and v != nominal
                                    and metric in g.stats and metric in base.stats):
                                cell += f" ({g.stats[metric]['mean'] - base.stats[metric]['mean']:+.2f})"
                            cells.append(cell)
                        lines.append("| " + " | ".join([v or "nominal", *cells]) + " |")
                    lines.append("")
        if self.sample_costs is not None and self.layout in ("sweep", "heatmap", "effects"):
            header = ["metric", *self.controllers]
            lines += [f"**{SAMPLE_COST_LABEL}** (every variant)", "",
                      "| " + " | ".join(header) + " |", "|" + "---|" * len(header),
                      "| " + " | ".join([SAMPLE_COST_LABEL, *(sample_cost_cell(self.sample_cost(c))
                                                             for c in self.controllers)]) + " |", ""]
        n_ok = sum(g.n_ok for g in self.groups)
        n_failed = sum(g.n_failed for g in self.groups)
        lines.append(f"Runs ok: {n_ok}; failed: {n_failed}. Hardware: {self.hardware_note or '—'}.")
        if self.sample_costs is not None:
            lines += ["", SAMPLE_COST_NOTE]
        failures = [f for g in self.groups for f in g.failures]
        if failures:
            lines += ["", "Failed runs:", ""] + [f"- {f}" for f in failures]
        return "\n".join(lines) + "\n"

    def rows(self) -> list[dict[str, Any]]:
        """Long-format rows (group × metric), what :meth:`to_csv` writes."""
        out = []
        for g in self.groups:
            for metric in self.metrics:
                s = g.stats.get(metric, {})
                hw = self.hardware_values.get(g.controller, {}).get(metric.split("@")[0])
                out.append({
                    "controller": g.controller, "variant": g.variant, "pid": g.pid,
                    **{f"param:{a}": g.parameters.get(a) for a in self.axes},
                    "metric": metric, "mean": s.get("mean"), "std": s.get("std"), "max": s.get("max"),
                    "n": s.get("n"), "hardware_mean": None if hw is None else hw[0],
                    "hardware_std": None if hw is None else hw[1], "n_ok": g.n_ok, "n_failed": g.n_failed,
                    **({} if self.sample_costs is None else sample_cost_columns(self.sample_cost(g.controller))),
                })
        return json_safe(out)

    def to_csv(self) -> str:
        """:meth:`rows` as CSV."""
        return rows_as_csv(self.rows(), empty_header="controller")

    def to_json(self) -> str:
        """Everything as JSON; with sample costs, each controller's under ``sample_costs``
        (None when unknown)."""
        data: dict[str, Any] = {
            "name": self.name, "layout": self.layout, "title": self.title, "metrics": list(self.metrics),
            "axes": list(self.axes), "groups": [dataclasses.asdict(g) for g in self.groups],
            "hardware_values": self.hardware_values, "hardware_note": self.hardware_note,
        }
        if self.sample_costs is not None:
            data["sample_costs"] = {c: None if (cost := self.sample_cost(c)) is None else cost.as_dict()
                                    for c in self.controllers}
        return json.dumps(json_safe(data), indent=2, ensure_ascii=False)


def build_table(experiment: Any, grid: Any, runs: Mapping[str, tuple[str, Any]],
                records: Sequence[Mapping[str, Any]], out_dir: str | Path, title: str = "",
                sample_costs: Mapping[str, SampleCost | None] | None = None) -> ExperimentTable:
    """Aggregate the runs of ``experiment`` (an :class:`~fbmpc_gym.evaluation.experiments.Experiment`).

    :param grid: the grid that ran.
    :param runs: study controller name -> (controller, :class:`Variant`).
    :param records: the study's run records.
    :param out_dir: the study directory (its saved series are read).
    :param sample_costs: controller (the registry name, without the variant) -> the env steps
        spent to make it (missing or None: unknown); None: no sample-cost row.
    :raises TypeError: if ``sample_costs`` is not a mapping of names to SampleCost or None.
    """
    from fbmpc_gym.envs.task import PolishingTask  # noqa: PLC0415

    sample_costs = check_sample_costs("sample_costs", sample_costs)
    axes = tuple(experiment.axes(grid))
    metrics = tuple(f"{m}@{w}" for m in experiment.metrics for w in ("in", "out")
                    if EXPERIMENT_METRICS[m][2] != "share" and m != "solve_time_ms") \
        if experiment.layout == "pushes" else experiment.metrics
    groups = []
    for name, (controller, variant) in runs.items():
        task = dataclasses.replace(PolishingTask(), **{
            k: v for k, v in experiment.task_fields(variant, grid).items()
            if k in ("circle_start", "circle_angular_speed")})
        pushes = experiment.push_windows(variant)
        for pid in grid.pid:
            mine = [r for r in records if r["controller"] == name and bool(r["pid"]) == pid]
            values: dict[str, list[float]] = {}
            stable = []
            failures = []
            for r in mine:
                path = RunKey.from_record(r).record_path(out_dir)
                result = EpisodeResult.load(path) if path.with_suffix(".npz").exists() else None
                v = run_values(result, r, experiment.layout, task.circle_start, task.circle_angular_speed,
                               pushes)
                stable.append(v["stable"])
                if not v["ok"]:
                    failures.append(f"{name} tilt {r['tilt_deg']}° seed {r['seed']}: {r.get('reason')}")
                for k, xs in v["values"].items():
                    values.setdefault(k, []).extend(xs)
            stats = {k: {"mean": float(np.mean(x)), "std": float(np.std(x)), "max": float(np.max(x)),
                         "n": len(x)} for k, x in values.items() if x}
            if stable:
                stats["stable_pct"] = {"mean": 100.0 * float(np.mean(stable)), "std": 0.0,
                                       "max": 100.0 * float(np.mean(stable)), "n": len(stable)}
            groups.append(GroupRow(controller, variant.label, pid, {a: variant.value(a) for a in axes},
                                   len(mine) - len(failures), len(failures), stats, tuple(failures)))
    costs = None if sample_costs is None else {
        c: sample_costs.get(c) for c in dict.fromkeys(g.controller for g in groups)}
    return ExperimentTable(experiment.name, experiment.layout, title or experiment.name, metrics, axes,
                           tuple(groups), experiment.hardware_values, experiment.hardware_note, costs)


# --------------------------------------------------------------------------- figures
def _traces_figure(table: ExperimentTable, out_dir: Path, runs: Sequence[tuple[str, EpisodeResult]],
                   pushes: Sequence[tuple[float, float]]) -> Any:
    fig = new_figure(13, 2.6 * max(len(runs), 1))
    axes = fig.subplots(max(len(runs), 1), 2, squeeze=False)
    for (label, result), row in zip(runs, axes):
        plot_force(row[0], result, label=label)
        plot_position_error(row[1], result, label=label, components=False)
        for ax in row:
            for a, b in pushes:
                ax.axvspan(a, b, color="tab:red", alpha=0.15, lw=0)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        row[0].set_title(f"{label}: normal force" + (" (pushes shaded)" if pushes else ""), fontsize=9)
        row[1].set_title(f"{label}: ‖tangential error‖", fontsize=9)
    fig.suptitle(table.title, fontsize=10)
    fig.tight_layout()
    return fig


def _metric_figure(table: ExperimentTable) -> Any:
    metrics = [m for m in table.metrics]
    fig = new_figure(4.2 * len(metrics), 3.8)
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    variants = table.variants
    x = np.arange(len(variants))
    width = 0.8 / max(len(table.controllers), 1)
    for ax, metric in zip(axes, metrics):
        for i, c in enumerate(table.controllers):
            means, stds = [], []
            for v in variants:
                g = table.group(c, v)
                s = g.stats.get(metric) if g else None
                means.append(np.nan if s is None else s["mean"])
                stds.append(0.0 if s is None else s["std"])
            if table.layout == "effects":
                ax.bar(x + (i - (len(table.controllers) - 1) / 2) * width, means, width, yerr=stds,
                       capsize=2, label=c, color=f"C{i}")
            else:
                ax.errorbar(x, means, yerr=stds, marker="o", ms=4, capsize=2, label=c, color=f"C{i}")
        ax.set_xticks(x, [v or "nominal" for v in variants], rotation=35, ha="right", fontsize=7)
        ax.set_title(_label(metric), fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(table.title, fontsize=10)
    fig.tight_layout()
    return fig


def _heatmap_figure(table: ExperimentTable, metric: str) -> Any:
    first, second = table.axes
    fig = new_figure(5.0 * len(table.controllers), 4.2)
    axes = fig.subplots(1, len(table.controllers), squeeze=False)[0]
    for ax, c in zip(axes, table.controllers):
        mine = [g for g in table.groups if g.controller == c]
        rows = list(dict.fromkeys(g.parameters[first] for g in mine))
        cols = list(dict.fromkeys(g.parameters[second] for g in mine))
        grid = np.full((len(rows), len(cols)), np.nan)
        for g in mine:
            s = g.stats.get(metric)
            if s is not None:
                grid[rows.index(g.parameters[first]), cols.index(g.parameters[second])] = s["mean"]
        image = ax.imshow(grid, cmap="viridis_r", aspect="auto")
        for (i, j), value in np.ndenumerate(grid):
            ax.text(j, i, "failed" if np.isnan(value) else f"{value:.1f}", ha="center", va="center",
                    fontsize=8, color="k", bbox={"facecolor": "w", "alpha": 0.6, "lw": 0})
        ax.set_xticks(range(len(cols)), [f"{v:g}" for v in cols])
        ax.set_yticks(range(len(rows)), [f"{v:g}" for v in rows])
        ax.set_xlabel(second)
        ax.set_ylabel(first)
        ax.set_title(f"{c}: {_label(metric)}", fontsize=9)
        fig.colorbar(image, ax=ax)
    fig.tight_layout()
    return fig


def write_outputs(table: ExperimentTable, out_dir: str | Path, traces: Sequence[tuple[str, EpisodeResult]] = (),
                  pushes: Sequence[tuple[float, float]] = ()) -> list[str]:
    """Write ``experiment.md|csv|json`` and the figures; return the paths.

    :param traces: (label, run) pairs to draw as force and position traces (the
        ``controllers``, ``circles`` and ``pushes`` layouts).
    :param pushes: push windows shaded on the traces, s.
    """
    out = Path(out_dir)
    files = write_table_files(out, "experiment", table)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    drawn = []
    if traces:
        drawn.append(("experiment_traces.png", _traces_figure(table, out, traces, pushes)))
    if table.layout in ("sweep", "effects"):
        drawn.append(("experiment_metrics.png", _metric_figure(table)))
    if table.layout == "heatmap":
        drawn += [(f"experiment_heatmap_{m}.png", _heatmap_figure(table, m)) for m in table.metrics
                  if m != "stable_pct"]
    for name, fig in drawn:
        fig.savefig(figures / name, dpi=90)
        files.append(str(figures / name))
    return files
