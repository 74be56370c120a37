"""Aggregate a study's runs into the paper's Tables II, III and IV (markdown, CSV, JSON).

Per (robot, controller, PID setting), over the runs that finished with status ok and have
metrics (a record without ``robot`` ran the iiwa; a study of the iiwa alone gives the tables
it always gave, a study across arms one table by robot, controller and PID):

* E_P, E_λ and E_τ: mean ± std over runs (population std, ``ddof=0``, so one run gives 0);
* λ_max and t_break: maximum over runs (the paper's Eq. 34-35);
* failed runs are counted and listed with their reasons, never aggregated;
* below the paper's rows, the controller-behaviour metrics (chatter, peak joint-velocity ratio,
  converged solves, iterations; :data:`~fbmpc_gym.evaluation.metrics.BEHAVIOUR_METRIC_NAMES`),
  over the runs that report them (the peak ratio by its maximum, the others mean ± std);
* then the event metrics (landing, lift-offs, circle start, pushes;
  :data:`~fbmpc_gym.evaluation.metrics.EVENT_METRIC_NAMES`) by their median and maximum over
  the runs (the push errors over every push of every run), the lift-offs with the number of
  runs that had one.

Given the controllers' sample costs (``aggregate(..., sample_costs=...)``, as the study passes
them), Tables II and III end with the row "env steps to make it": the env steps (2 ms each)
spent to tune or train each controller (:mod:`fbmpc_gym.evaluation.sample_cost`), ``≥`` for a
lower bound, ``—`` when unknown; the table across robots gets it as its last column, the CSV
and JSON rows the columns ``sample_cost_env_steps`` and ``sample_cost_lower_bound``, the JSON
each cost with its tuning rounds (``sample_costs``).

When a controller ran with and without PID, Table IV gives ΔE_λ and ΔE_τ = (mean without PID)
− (mean with PID); their std is that of the paired differences over the (tilt, seed) pairs
where both runs are ok (None without pairs). The paper's values
(:mod:`fbmpc_gym.evaluation.paper_values`) sit beside ours.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from fbmpc_gym.evaluation.episodes import json_safe
from fbmpc_gym.evaluation.metrics import (
    BEHAVIOUR_METRIC_NAMES,
    EVENT_METRIC_NAMES,
    METRIC_LABELS,
    METRIC_NAMES,
    METRIC_UNITS,
    PUSH_METRIC_NAMES,
)
from fbmpc_gym.evaluation.paper_values import PAPER_DELTAS, paper_value
from fbmpc_gym.evaluation.sample_cost import SampleCost, check_sample_costs
from fbmpc_gym.evaluation.store import DEFAULT_ROBOT, record_env_id, record_robot

__all__ = [
    "MAX_METRICS",
    "DELTA_METRICS",
    "MetricSummary",
    "GroupSummary",
    "DeltaSummary",
    "StudyTable",
    "NO_METRICS_REASON",
    "SAMPLE_COST_LABEL",
    "aggregate",
    "has_metrics",
]

MAX_METRICS: tuple[str, ...] = ("force_max_n", "break_pct", "velocity_ratio_max")
"""Metrics aggregated by their maximum over runs (the others by mean ± std)."""
DELTA_METRICS: tuple[str, ...] = ("force_mae_n", "torque_mae_nm")
"""Metrics whose change without/with PID forms Table IV."""
SAMPLE_COST_LABEL = "env steps to make it"
"""The name of the sample-cost row of the study's and the experiments' tables."""
SAMPLE_COST_NOTE = (
    f"{SAMPLE_COST_LABEL[0].upper()}{SAMPLE_COST_LABEL[1:]} (2 ms each): the tuning "
    "(benchmarks/tune.py) of an MPC or the impedance baseline, the training of a learned agent; "
    "0 = hand-tuned weights, ≥ a lower bound, — unknown.")
"""The line under a table with the sample-cost row that says what it counts."""


def sample_cost_cell(cost: SampleCost | None) -> str:
    """A controller's cell of the sample-cost row: ``≥ 3.1 M``, ``600 k``, ``—`` when unknown."""
    return "—" if cost is None else cost.label


def sample_cost_columns(cost: SampleCost | None) -> dict[str, Any]:
    """The CSV columns of a controller's sample cost: env steps and whether they are a lower
    bound (both None when unknown)."""
    return {"sample_cost_env_steps": None if cost is None else cost.env_steps,
            "sample_cost_lower_bound": None if cost is None else cost.lower_bound}


@dataclasses.dataclass(frozen=True)
class MetricSummary:
    """One metric over the ok runs of a group, in the metric's unit."""

    mean: float
    """Mean over runs."""
    std: float
    """Population standard deviation over runs."""
    max: float
    """Maximum over runs."""
    n: int
    """Number of runs (of pushes, for the push errors)."""
    median: float | None = None
    """Median over runs (event metrics only)."""
    n_positive: int | None = None
    """Runs with a value above 0 (event metrics only)."""


@dataclasses.dataclass(frozen=True)
class GroupSummary:
    """The runs of one (controller, PID setting)."""

    controller: str
    """Controller name (registry key)."""
    pid: bool
    """Whether the low-level torque PID was on."""
    n_ok: int
    """Runs aggregated (status ok with metrics)."""
    n_failed: int
    """Runs that failed (or had no metrics), left out of the aggregate."""
    metrics: dict[str, MetricSummary]
    """Metric name -> summary (empty if no run was ok)."""
    failures: tuple[str, ...] = ()
    """One line per failed run: its key and reason."""
    robot: str = DEFAULT_ROBOT
    """Robot name."""


@dataclasses.dataclass(frozen=True)
class DeltaSummary:
    """Change of a metric from with PID to without PID (without minus with)."""

    controller: str
    """Controller name."""
    metric: str
    """Metric name (``force_mae_n`` or ``torque_mae_nm``)."""
    mean: float
    """Mean without PID minus mean with PID, in the metric's unit."""
    std: float | None
    """Std of the paired differences over common (tilt, seed), None without pairs."""
    n_pairs: int
    """Number of (tilt, seed) pairs ok in both settings."""
    robot: str = DEFAULT_ROBOT
    """Robot name."""


def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}f}"


@dataclasses.dataclass(frozen=True)
class StudyTable:
    """The aggregate of a study: one :class:`GroupSummary` per (controller, PID) and the Δs."""

    groups: tuple[GroupSummary, ...]
    """Groups in study order (controllers, then PID off before on)."""
    deltas: tuple[DeltaSummary, ...]
    """Table IV entries, for controllers that ran with and without PID."""
    title: str = ""
    """Optional heading (e.g. the study command)."""
    skipped_files: tuple[str, ...] = ()
    """Run files found but not aggregated because they are not readable run records."""
    env_id: str | None = None
    """Gymnasium id of the env every run ran on (None: records that do not say)."""
    sample_costs: Mapping[str, SampleCost | None] | None = None
    """Controller -> the env steps spent to make it (None: unknown); None: no sample-cost
    row (the tables as before it existed)."""

    @property
    def controllers(self) -> list[str]:
        """Controllers in order of appearance."""
        return list(dict.fromkeys(g.controller for g in self.groups))

    @property
    def robots(self) -> list[str]:
        """Robots in order of appearance."""
        return list(dict.fromkeys(g.robot for g in self.groups))

    def sample_cost(self, controller: str) -> SampleCost | None:
        """The sample cost of ``controller``, None if unknown or not given."""
        return (self.sample_costs or {}).get(controller)

    def group(self, controller: str, pid: bool, robot: str = DEFAULT_ROBOT) -> GroupSummary | None:
        """The group of ``controller`` on ``robot`` with/without PID, or None."""
        return next((g for g in self.groups if g.controller == controller and g.pid == pid
                     and g.robot == robot), None)

    def _cell(self, group: GroupSummary | None, metric: str) -> str:
        if group is None or metric not in group.metrics:
            return "—"
        s = group.metrics[metric]
        if metric in EVENT_METRIC_NAMES:
            runs = f" ({s.n_positive} of {s.n} runs)" if metric == "liftoff_samples" else ""
            return f"{_fmt(s.median)} / {_fmt(s.max)}{runs}"
        if metric in MAX_METRICS:
            return _fmt(s.max)
        return f"{_fmt(s.mean)} ± {_fmt(s.std)}"

    @staticmethod
    def _paper_cell(controller: str, pid: bool, metric: str) -> str:
        value = paper_value(controller, pid, metric)
        if value is None:
            return "—"
        mean, std = value
        return _fmt(mean) if std is None else f"{_fmt(mean)} ± {_fmt(std)}"

    def _behaviour_metrics(self, pid: bool) -> tuple[str, ...]:
        """The behaviour and event metrics that some run of this PID setting reported."""
        return tuple(
            m for m in BEHAVIOUR_METRIC_NAMES + EVENT_METRIC_NAMES
            if any(m in g.metrics for g in self.groups if g.pid == pid)
        )

    def _robots_markdown(self) -> list[str]:
        """One table of every (robot, controller, PID) group: the paper's metrics (mean ± std,
        λ_max and t_break by their max) and the runs ok / failed."""
        header = ["robot", "controller", "PID"] + [
            f"{METRIC_LABELS[m]} ({METRIC_UNITS[m]})" for m in METRIC_NAMES] + ["runs ok / failed"]
        if self.sample_costs is not None:
            header.append(SAMPLE_COST_LABEL)
        lines = ["### Across robots (E: mean ± std over runs; λ_max, t_break: max)", "",
                 "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for g in self.groups:
            row = [g.robot, g.controller, "on" if g.pid else "off"]
            row += [self._cell(g, m) for m in METRIC_NAMES]
            row.append(f"{g.n_ok} / {g.n_failed}")
            if self.sample_costs is not None:
                row.append(sample_cost_cell(self.sample_cost(g.controller)))
            lines.append("| " + " | ".join(row) + " |")
        return lines + [""]

    def to_markdown(self) -> str:
        """Tables II/III (one per PID setting that ran) and IV, ours beside the paper's; for
        runs on other robots than the iiwa alone, one table across robots instead."""
        lines: list[str] = []
        if self.title:
            lines += [f"## {self.title}", ""]
        if self.env_id is not None:
            lines += [f"Env: `{self.env_id}`", ""]
        if self.robots and self.robots != [DEFAULT_ROBOT]:
            return self._summary_markdown(lines + self._robots_markdown())
        controllers = self.controllers
        names = {False: "Table II — without low-level torque PID",
                 True: "Table III — with low-level torque PID"}
        for pid in (False, True):
            if not any(g.pid == pid for g in self.groups):
                continue
            lines += [f"### {names[pid]}", ""]
            header = ["metric"]
            for c in controllers:
                header += [f"{c} (ours)", f"{c} (paper)"]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            for metric in METRIC_NAMES + self._behaviour_metrics(pid):
                how = ("median / max" if metric in EVENT_METRIC_NAMES else
                       "max" if metric in MAX_METRICS else "mean ± std")
                row = [f"{METRIC_LABELS[metric]} ({METRIC_UNITS[metric]}), {how}"]
                for c in controllers:
                    row += [self._cell(self.group(c, pid), metric), self._paper_cell(c, pid, metric)]
                lines.append("| " + " | ".join(row) + " |")
            row = ["runs ok / failed"]
            for c in controllers:
                g = self.group(c, pid)
                row += [f"{g.n_ok} / {g.n_failed}" if g else "—", ""]
            lines.append("| " + " | ".join(row) + " |")
            if self.sample_costs is not None:
                row = [SAMPLE_COST_LABEL]
                for c in controllers:
                    row += [sample_cost_cell(self.sample_cost(c)), ""]
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
        if self.deltas:
            lines += ["### Table IV — change without minus with PID", ""]
            with_delta = list(dict.fromkeys(d.controller for d in self.deltas))
            header = ["metric"]
            for c in with_delta:
                header += [f"{c} (ours)", f"{c} (paper)"]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            for metric in DELTA_METRICS:
                row = [f"Δ{METRIC_LABELS[metric]} ({METRIC_UNITS[metric]}), mean ± std"]
                for c in with_delta:
                    d = next((d for d in self.deltas if d.controller == c and d.metric == metric), None)
                    row.append("—" if d is None else f"{_fmt(d.mean)} ± {_fmt(d.std)}")
                    p = PAPER_DELTAS.get(c, {}).get(metric)
                    row.append("—" if p is None else f"{_fmt(p[0])} ± {_fmt(p[1])}")
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
        return self._summary_markdown(lines)

    def _summary_markdown(self, lines: list[str]) -> str:
        """``lines`` and the closing summary: runs aggregated, failed and skipped runs."""
        n_failed = sum(g.n_failed for g in self.groups)
        unreadable = f"; unreadable run files skipped: {len(self.skipped_files)}" if self.skipped_files else ""
        lines.append(
            f"Runs aggregated: {sum(g.n_ok for g in self.groups)}; failed (left out): {n_failed}"
            f"{unreadable}. E_P: mean over circle-phase samples of the norm of the 2D tangential error."
        )
        if self.sample_costs is not None:
            lines += ["", SAMPLE_COST_NOTE]
        failures = [f for g in self.groups for f in g.failures]
        if failures:
            lines += ["", "Failed runs:", ""] + [f"- {f}" for f in failures]
        if self.skipped_files:
            lines += ["", "Skipped (not readable run records):", ""] + [f"- {f}" for f in self.skipped_files]
        return "\n".join(lines) + "\n"

    def rows(self) -> list[dict[str, Any]]:
        """Long-format rows (one per table, controller, metric): what :meth:`to_csv` writes;
        with a ``robot`` entry when the runs are not the iiwa's alone (the iiwa's tables keep
        their columns)."""
        out: list[dict[str, Any]] = []
        for g in self.groups:
            for metric in METRIC_NAMES + BEHAVIOUR_METRIC_NAMES:
                s = g.metrics.get(metric)
                if s is None and metric in BEHAVIOUR_METRIC_NAMES:
                    continue
                paper = paper_value(g.controller, g.pid, metric)
                out.append({
                    "table": "III" if g.pid else "II",
                    "robot": g.robot,
                    "controller": g.controller,
                    "pid": "on" if g.pid else "off",
                    "metric": metric,
                    "symbol": METRIC_LABELS[metric],
                    "unit": METRIC_UNITS[metric],
                    "aggregate": "max" if metric in MAX_METRICS else "mean",
                    "value": None if s is None else (s.max if metric in MAX_METRICS else s.mean),
                    "std": None if s is None or metric in MAX_METRICS else s.std,
                    "paper_value": None if paper is None else paper[0],
                    "paper_std": None if paper is None else paper[1],
                    "n_ok": g.n_ok,
                    "n_failed": g.n_failed,
                })
            for metric in EVENT_METRIC_NAMES:
                s = g.metrics.get(metric)
                if s is None:
                    continue
                for how, value in (("median", s.median), ("max", s.max)):
                    out.append({
                        "table": "III" if g.pid else "II", "robot": g.robot,
                        "controller": g.controller, "pid": "on" if g.pid else "off",
                        "metric": metric, "symbol": METRIC_LABELS[metric],
                        "unit": METRIC_UNITS[metric], "aggregate": how, "value": value,
                        "std": None, "paper_value": None, "paper_std": None,
                        "n_ok": g.n_ok, "n_failed": g.n_failed,
                    })
        for d in self.deltas:
            paper = PAPER_DELTAS.get(d.controller, {}).get(d.metric)
            out.append({
                "table": "IV", "robot": d.robot, "controller": d.controller, "pid": "off-on",
                "metric": d.metric,
                "symbol": "Δ" + METRIC_LABELS[d.metric], "unit": METRIC_UNITS[d.metric],
                "aggregate": "mean difference", "value": d.mean, "std": d.std,
                "paper_value": None if paper is None else paper[0],
                "paper_std": None if paper is None else paper[1],
                "n_ok": d.n_pairs, "n_failed": None,
            })
        if self.robots == [DEFAULT_ROBOT]:
            for row in out:
                del row["robot"]
        if self.sample_costs is not None:
            for row in out:
                row.update(sample_cost_columns(self.sample_cost(row["controller"])))
        return json_safe(out)

    def to_csv(self) -> str:
        """The :meth:`rows` as CSV text (empty cells for missing values)."""
        return rows_as_csv(self.rows(), empty_header="table")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: groups (with every metric's mean/std/max/n), deltas, rows, and
        with sample costs each controller's (:meth:`SampleCost.as_dict
        <fbmpc_gym.evaluation.sample_cost.SampleCost.as_dict>`, None when unknown)."""
        data: dict[str, Any] = {
            "title": self.title,
            "env_id": self.env_id,
            "groups": [dataclasses.asdict(g) for g in self.groups],
            "deltas": [dataclasses.asdict(d) for d in self.deltas],
            "skipped_files": list(self.skipped_files),
            "rows": self.rows(),
        }
        if self.sample_costs is not None:
            data["sample_costs"] = {c: None if (cost := self.sample_cost(c)) is None else cost.as_dict()
                                    for c in self.controllers}
        return json_safe(data)

    def to_json(self) -> str:
        """:meth:`to_dict` as JSON text (no NaN: missing values are null)."""
        return json.dumps(self.to_dict(), indent=2, ensure_ascii=False)


def _run_label(record: Mapping[str, Any]) -> str:
    robot = record_robot(record)
    return (
        f"{'' if robot == DEFAULT_ROBOT else robot + ' '}"
        f"{record.get('controller')} pid-{'on' if record.get('pid') else 'off'} "
        f"tilt {record.get('tilt_deg')}° seed {record.get('seed')}"
    )


def has_metrics(record: Mapping[str, Any]) -> bool:
    """Whether a run record is aggregated: status ok and metrics (an ok episode that ended
    before the circle phase has none)."""
    return record.get("status") == "ok" and bool(record.get("metrics"))


NO_METRICS_REASON = "no metrics (episode ended before the circle phase)"
"""What the tables and ``runs.csv`` say of an ok run without metrics."""


def aggregate(records: Iterable[Mapping[str, Any]], title: str = "",
              skipped_files: Sequence[str] = (),
              sample_costs: Mapping[str, SampleCost | None] | None = None) -> StudyTable:
    """Aggregate run records into a :class:`StudyTable`.

    :param records: one dict per run with keys ``controller`` (str), ``pid`` (bool),
        ``tilt_deg`` (deg), ``seed`` (int), ``status`` ("ok"/"failed"), ``reason`` and
        ``metrics`` (dict of :data:`METRIC_NAMES`, or None): the run JSON files of a study.
    :param title: heading of the markdown.
    :param skipped_files: run files that could not be read, counted and listed in the summary.
    :param sample_costs: controller -> the env steps spent to make it (a controller missing or
        None: unknown, ``—``); None: no sample-cost row.
    :return: the aggregate; groups in order of first appearance, PID off before on.
    :raises ValueError: if the records ran on several env ids (versions must not mix).
    :raises TypeError: if ``sample_costs`` is not a mapping of names to SampleCost or None.
    """
    records = list(records)
    sample_costs = check_sample_costs("sample_costs", sample_costs)
    env_ids = sorted({e for e in map(record_env_id, records) if e is not None})
    if len(env_ids) > 1:
        raise ValueError(f"the run records come from several envs {env_ids}: a table "
                         "aggregates the runs of one env id (keep each in its own directory)")
    order: list[tuple[str, str, bool]] = []
    for r in records:
        key = (record_robot(r), str(r["controller"]), bool(r["pid"]))
        if key not in order:
            order.append(key)
    pairs_seen = list(dict.fromkeys((robot, c) for robot, c, _ in order))
    order = [(robot, c, p) for robot, c in pairs_seen for p in (False, True)
             if (robot, c, p) in order]

    valid = has_metrics

    groups: list[GroupSummary] = []
    for robot, controller, pid in order:
        members = [r for r in records if r["controller"] == controller
                   and bool(r["pid"]) == pid and record_robot(r) == robot]
        ok = [r for r in members if valid(r)]
        metrics: dict[str, MetricSummary] = {}
        for name in METRIC_NAMES + BEHAVIOUR_METRIC_NAMES:
            # every ok run has the paper's metrics; the behaviour ones only some runs report
            reported = [r["metrics"][name] if name in METRIC_NAMES else r["metrics"].get(name)
                        for r in ok]
            values = np.array([float(v) for v in reported if v is not None])
            if values.size:
                metrics[name] = MetricSummary(
                    mean=float(values.mean()), std=float(values.std()),
                    max=float(values.max()), n=int(values.size),
                )
        for name in EVENT_METRIC_NAMES:
            reported = [r["metrics"].get(name) for r in ok]
            if name in PUSH_METRIC_NAMES:  # one value per push
                reported = [v for push in reported if push is not None for v in push]
            values = np.array([float(v) for v in reported if v is not None])
            if values.size:
                metrics[name] = MetricSummary(
                    mean=float(values.mean()), std=float(values.std()), max=float(values.max()),
                    n=int(values.size), median=float(np.median(values)),
                    n_positive=int(np.count_nonzero(values > 0)),
                )
        failures = tuple(
            f"{_run_label(r)}: {r.get('reason') or NO_METRICS_REASON}"
            for r in members if not valid(r)
        )
        groups.append(GroupSummary(controller, pid, len(ok), len(members) - len(ok), metrics,
                                   failures, robot))

    deltas: list[DeltaSummary] = []
    for robot, controller in pairs_seen:
        runs = [r for r in records
                if r["controller"] == controller and record_robot(r) == robot and valid(r)]
        off = {(r["tilt_deg"], r["seed"]): r for r in runs if not r["pid"]}
        on = {(r["tilt_deg"], r["seed"]): r for r in runs if r["pid"]}
        if not off or not on:
            continue
        pairs = sorted(set(off) & set(on), key=str)
        for name in DELTA_METRICS:
            mean = float(np.mean([off[k]["metrics"][name] for k in off])
                         - np.mean([on[k]["metrics"][name] for k in on]))
            diffs = np.array([off[k]["metrics"][name] - on[k]["metrics"][name] for k in pairs])
            deltas.append(DeltaSummary(
                controller, name, mean, float(diffs.std()) if diffs.size else None, len(pairs),
                robot,
            ))
    costs = None if sample_costs is None else {
        c: sample_costs.get(c) for c in dict.fromkeys(g.controller for g in groups)}
    return StudyTable(tuple(groups), tuple(deltas), title, tuple(str(f) for f in skipped_files),
                      env_ids[0] if env_ids else None, costs)


def sort_records(records: Sequence[Mapping[str, Any]], controllers: Sequence[str],
                 robots: Sequence[str] = ()) -> list[Mapping[str, Any]]:
    """Records sorted by robot (in ``robots`` order, then the others by name), controller (in
    ``controllers`` order), PID, tilt and seed."""
    rank = {c: i for i, c in enumerate(controllers)}
    robot_rank = {r: i for i, r in enumerate(robots)}
    return sorted(
        records,
        key=lambda r: (robot_rank.get(record_robot(r), len(robot_rank)), record_robot(r),
                       rank.get(r["controller"], len(rank)), bool(r["pid"]),
                       -float(r["tilt_deg"]), int(r["seed"])),
    )


def rows_as_csv(rows: Sequence[Mapping[str, Any]], empty_header: str) -> str:
    """CSV text of long-format ``rows`` (the first row's keys as the header; ``empty_header``
    alone when there are none), None written as an empty cell."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else [empty_header])
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return buffer.getvalue()


def write_table_files(out_dir: str | os.PathLike, stem: str, table: Any) -> list[str]:
    """Write ``table``'s ``to_markdown``, ``to_csv`` and ``to_json`` (a :class:`StudyTable` or an
    experiment's table) as ``STEM.md|csv|json`` in ``out_dir``; return the paths written."""
    files = []
    for suffix, text in (("md", table.to_markdown()), ("csv", table.to_csv()),
                         ("json", table.to_json())):
        path = Path(out_dir) / f"{stem}.{suffix}"
        path.write_text(text)
        files.append(str(path))
    return files
