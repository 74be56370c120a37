"""Figures of runs and studies (matplotlib, Agg canvas, PNG).

Figures are built with :class:`matplotlib.figure.Figure` on an Agg canvas, without pyplot,
so the library never changes the user's backend and works headless.

Per run (:func:`run_figure`, :func:`save_run_figures`): (a) normal force against its
reference over time, like the paper's Fig. 6-9 a; (b) the tangential position error over
time (both tangent components and the norm, mm); (c) the tool path on the table (x-y, mm)
against the reference circle. Time plots mark the start of the circle phase where the run
logged it (:attr:`~fbmpc_gym.evaluation.episodes.EpisodeSeries.circle_start`), so a task
whose circle starts elsewhere is drawn as it ran. Per study (:func:`save_study_figures`): bar
charts of each metric by controller with and without PID (the paper's values as black marks),
metrics against tilt, and the traces (a)-(c) of every controller overlaid over tilts.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fbmpc_gym.evaluation.episodes import EpisodeResult, EpisodeSeries
from fbmpc_gym.evaluation.metrics import METRIC_LABELS, METRIC_NAMES, METRIC_UNITS
from fbmpc_gym.evaluation.paper_values import paper_value
from fbmpc_gym.evaluation.store import iter_run_results

__all__ = [
    "mark_circle_start",
    "new_figure",
    "plot_force",
    "plot_position_error",
    "plot_tool_path",
    "run_figure",
    "save_run_figures",
    "bar_figure",
    "tilt_figure",
    "traces_figure",
    "save_study_figures",
]

_PID_COLORS = {False: "tab:orange", True: "tab:blue"}


def new_figure(width_in: float, height_in: float, dpi: int = 100) -> Figure:
    """A pyplot-free figure with an Agg canvas attached (size in inches)."""
    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _series(x: EpisodeResult | EpisodeSeries) -> EpisodeSeries:
    return x.series if isinstance(x, EpisodeResult) else x


def mark_circle_start(ax: Any, start_s: float | None) -> None:
    """A dotted vertical line on a time plot at the start of the circle phase, ``start_s``
    (s); nothing for None (a run that never reached the circle)."""
    if start_s is not None:
        ax.axvline(start_s, color="0.6", lw=0.6, ls=":")


def plot_force(ax: Any, run: EpisodeResult | EpisodeSeries, label: str | None = None,
               color: Any = None, reference: bool = True) -> None:
    """Normal force (N) against time (s) on ``ax``, with its reference dashed and the circle's
    start dotted."""
    s = _series(run)
    ax.plot(s.time, s.force_normal, color=color, lw=0.8, label=label or "λ (ground truth)")
    if reference:
        ax.plot(s.time, s.force_reference, "k--", lw=1.0, label="λ̄ reference")
    mark_circle_start(ax, s.circle_start)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("normal force (N)")


def plot_position_error(ax: Any, run: EpisodeResult | EpisodeSeries, label: str | None = None,
                        color: Any = None, components: bool = True) -> None:
    """Tangential position error (mm) against time (s): its norm, and optionally its components."""
    s = _series(run)
    err = 1000.0 * s.tangential_error
    if components:
        ax.plot(s.time, err[:, 0], lw=0.6, color="tab:green", label="e_t1")
        ax.plot(s.time, err[:, 1], lw=0.6, color="tab:purple", label="e_t2")
    ax.plot(s.time, np.linalg.norm(err, axis=1), lw=0.8, color=color or "k", label=label or "‖e_t‖")
    mark_circle_start(ax, s.circle_start)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tangential error (mm)")


def plot_tool_path(ax: Any, run: EpisodeResult | EpisodeSeries, label: str | None = None,
                   color: Any = None, reference: bool = True) -> None:
    """Tool path on the table (world x-y, mm) over the circle phase, and the reference circle."""
    s = _series(run)
    start = s.circle_start
    # a run that never reached the circle: its whole path
    mask = np.ones_like(s.time, dtype=bool) if start is None else s.time >= start - 1e-9
    p = 1000.0 * s.tool_position[mask]
    ax.plot(p[:, 0], p[:, 1], lw=0.7, color=color, label=label or "tool")
    if reference:
        r = 1000.0 * s.position_reference[mask]
        ax.plot(r[:, 0], r[:, 1], "k--", lw=1.0, label="reference")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def run_figure(result: EpisodeResult, title: str = "") -> Figure:
    """The three panels of one run: force, tangential error, tool path (+ its metrics)."""
    fig = new_figure(15, 4.2)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.4, 1.4, 1]})
    plot_force(axes[0], result)
    plot_position_error(axes[1], result)
    plot_tool_path(axes[2], result)
    axes[0].set_title("(a) normal force")
    axes[1].set_title("(b) tangential position error")
    axes[2].set_title("(c) tool path, circle phase")
    for ax in axes:
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    m = result.metrics
    status = (
        f"E_P {m.position_mae_mm:.2f} mm · E_λ {m.force_mae_n:.2f} N · λ_max {m.force_max_n:.1f} N"
        f" · t_break {m.break_pct:.2f} % · E_τ {m.torque_mae_nm:.2f} N·m"
        if m is not None else f"status {result.status}: {result.reason or 'no circle-phase samples'}"
    )
    fig.suptitle(f"{title}\n{status}" if title else status, fontsize=10)
    fig.tight_layout()
    return fig


def save_run_figures(result: EpisodeResult, directory: str | os.PathLike, stem: str,
                     title: str = "") -> list[Path]:
    """Save :func:`run_figure` as ``<directory>/<stem>.png``; returns the paths written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{stem}.png"
    run_figure(result, title).savefig(path, dpi=100)
    return [path]


def _groups(records: Sequence[Mapping[str, Any]], controllers: Sequence[str]):
    ok = [r for r in records if r.get("status") == "ok" and r.get("metrics")]
    pids = sorted({bool(r["pid"]) for r in records})
    return ok, [c for c in controllers if any(r["controller"] == c for r in records)], pids


def bar_figure(records: Sequence[Mapping[str, Any]], controllers: Sequence[str]) -> Figure:
    """One bar chart per metric: controllers on x, PID off/on side by side; mean ± std (max for
    λ_max, t_break) over ok runs; the paper's values as black marks."""
    ok, controllers, pids = _groups(records, controllers)
    fig = new_figure(3.3 * len(METRIC_NAMES), 3.6)
    axes = fig.subplots(1, len(METRIC_NAMES))
    width = 0.8 / max(len(pids), 1)
    x = np.arange(len(controllers))
    for ax, metric in zip(axes, METRIC_NAMES):
        use_max = metric in ("force_max_n", "break_pct")
        for j, pid in enumerate(pids):
            heights, errors, marks = [], [], []
            for c in controllers:
                values = np.array([r["metrics"][metric] for r in ok if r["controller"] == c and bool(r["pid"]) == pid])
                heights.append(values.max() if use_max and values.size else (values.mean() if values.size else np.nan))
                errors.append(0.0 if use_max or not values.size else values.std())
                pv = paper_value(c, pid, metric)
                marks.append(np.nan if pv is None else pv[0])
            pos = x + (j - (len(pids) - 1) / 2) * width
            ax.bar(pos, heights, width, yerr=None if use_max else errors, capsize=3, color=_PID_COLORS[pid],
                   label="with PID" if pid else "without PID")
            ax.plot(pos, marks, "kx", ms=7, label="paper" if j == len(pids) - 1 else None)
        ax.set_xticks(x, controllers, rotation=20)
        how = "max" if use_max else "mean ± std"
        ax.set_title(f"{METRIC_LABELS[metric]} ({METRIC_UNITS[metric]}), {how}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def tilt_figure(records: Sequence[Mapping[str, Any]], controllers: Sequence[str]) -> Figure:
    """Each metric against the table tilt: one line per (controller, PID), mean over seeds
    (max for λ_max and t_break), ok runs only."""
    ok, controllers, pids = _groups(records, controllers)
    fig = new_figure(3.3 * len(METRIC_NAMES), 3.6)
    axes = fig.subplots(1, len(METRIC_NAMES))
    markers = "osd^v<>p*h"
    for ax, metric in zip(axes, METRIC_NAMES):
        use_max = metric in ("force_max_n", "break_pct")
        for i, c in enumerate(controllers):
            for pid in pids:
                rs = [r for r in ok if r["controller"] == c and bool(r["pid"]) == pid]
                tilts = sorted({float(r["tilt_deg"]) for r in rs})
                if not tilts:
                    continue
                values = []
                for t in tilts:
                    v = np.array([r["metrics"][metric] for r in rs if float(r["tilt_deg"]) == t])
                    values.append(v.max() if use_max else v.mean())
                ax.plot(tilts, values, marker=markers[i % len(markers)], ms=4,
                        ls="-" if pid else "--", color=f"C{i}",
                        label=f"{c} {'PID' if pid else 'no PID'}")
        ax.set_xlabel("tilt (deg)")
        ax.set_title(f"{METRIC_LABELS[metric]} ({METRIC_UNITS[metric]})", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def traces_figure(runs: Sequence[tuple[Mapping[str, Any], EpisodeResult]], controllers: Sequence[str],
                  title: str = "") -> Figure:
    """Rows = controllers; columns = force, tangential-error norm, tool path; runs overlaid and
    coloured by tilt (one seed per tilt)."""
    controllers = [c for c in controllers if any(r["controller"] == c for r, _ in runs)]
    fig = new_figure(15, 3.3 * max(len(controllers), 1))
    axes = np.atleast_2d(fig.subplots(max(len(controllers), 1), 3, squeeze=False,
                                      gridspec_kw={"width_ratios": [1.4, 1.4, 1]}))
    tilts = sorted({float(r["tilt_deg"]) for r, _ in runs})
    span = max(max(tilts) - min(tilts), 1e-9) if tilts else 1.0
    from matplotlib import colormaps  # noqa: PLC0415

    cmap = colormaps["coolwarm"]
    for row, c in zip(axes, controllers):
        mine = [(r, res) for r, res in runs if r["controller"] == c]
        for k, (r, res) in enumerate(mine):
            color = cmap((float(r["tilt_deg"]) - min(tilts)) / span)
            label = f"{float(r['tilt_deg']):+g}°"
            plot_force(row[0], res, label=label, color=color, reference=k == 0)
            plot_position_error(row[1], res, label=label, color=color, components=False)
            plot_tool_path(row[2], res, label=label, color=color, reference=k == 0)
        row[0].set_title(f"{c}: normal force", fontsize=9)
        row[1].set_title(f"{c}: ‖tangential error‖", fontsize=9)
        row[2].set_title(f"{c}: tool path, circle phase", fontsize=9)
        for ax in row:
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=6, ncol=2)
    top = 1.0
    if title:
        fig.suptitle(title, fontsize=10)
        top -= 0.4 / fig.get_figheight()  # 0.4 in for the title: tight_layout leaves it out
    fig.tight_layout(rect=(0.0, 0.0, 1.0, top))
    return fig


def save_study_figures(out_dir: str | os.PathLike, records: Sequence[Mapping[str, Any]],
                       controllers: Sequence[str]) -> list[Path]:
    """Write ``figures/bars.png``, ``figures/vs_tilt.png`` and ``figures/traces_pid-{on,off}.png``
    (the first seed of each tilt, ok runs with saved series); returns the paths written."""
    figures = Path(out_dir) / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in (("bars.png", bar_figure(records, controllers)),
                      ("vs_tilt.png", tilt_figure(records, controllers))):
        fig.savefig(figures / name, dpi=100)
        paths.append(figures / name)
    for pid in sorted({bool(r["pid"]) for r in records}):
        ok = [r for r in records if bool(r["pid"]) == pid and r.get("status") == "ok"]
        first_seed: dict[tuple[str, float], Mapping[str, Any]] = {}
        for r in sorted(ok, key=lambda r: int(r["seed"])):
            first_seed.setdefault((r["controller"], float(r["tilt_deg"])), r)
        runs = list(iter_run_results(out_dir, first_seed.values()))
        if not runs:
            continue
        name = f"traces_pid-{'on' if pid else 'off'}.png"
        seeds = sorted({int(r["seed"]) for r in first_seed.values()})
        traces_figure(runs, controllers, f"{'with' if pid else 'without'} torque PID, seed {seeds[0]}"
                      + (" (first ok seed per tilt)" if len(seeds) > 1 else "")).savefig(figures / name, dpi=90)
        paths.append(figures / name)
    return paths
