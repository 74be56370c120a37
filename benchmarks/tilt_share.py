"""How much of a study's normal-force error comes from the table tilt the controllers do not know.

Every controller regulates the world-z component of the measured force (the paper's 1D contact
along the nominal table normal; the tilt is unknown to it). The study scores the force along
the true table normal n. With a tilt θ the two differ, and by more than cos θ, because the
sliding friction f_t lies in the tilted plane and so has a world-z part::

    λ_n − λ̄ = ((F_z − λ̄) − f_t·e_z + λ̄ (1 − n_z)) / n_z,   f_t = F − (n·F) n

(F: the contact force in the world frame, the ``force`` of a run's saved series). The
friction's part changes sign with the direction of sliding, so on a circle it comes once per
revolution, up to μ λ_n sin θ (2.6 N at 6°, μ = 0.5, λ_n = λ̄ = 50 N). This script reads the
run files of a finished ``fbmpc study`` and prints, per robot, controller, PID and tilt: E_λ along n (the study's metric) and
along world z (what the controller regulates), both from the circle start on, and the largest of
each, with the largest |f_t·e_z|, from 0.3 s after the circle start on (the settling target's
window), and the largest error of each over the circle's first second (the circle-start
error)::

    python benchmarks/tilt_share.py STUDY_DIR [--controllers force] [--pid on]
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

from fbmpc_gym.envs.scene import table_normal
from fbmpc_gym.envs.task import Phase
from fbmpc_gym.evaluation.metrics import EVENT_WINDOW_S, SETTLE_BAND_N
from fbmpc_gym.evaluation.episodes import EpisodeSeries
from fbmpc_gym.evaluation.store import RUNS_DIR, iter_run_results, load_records, record_robot

SETTLE_S = 0.3
"""The circle-start target's settling time, s: the largest errors count from then on."""
START_TARGET_N = 8.0
"""The circle-start target's bound on the error over the circle's first second, N."""


def run_shares(series: EpisodeSeries, tilt_deg: float) -> dict[str, float] | None:
    """One run's errors along n and along world z (N), from its circle phase on (None for a
    run without one). The raw series to the episode's end: unlike the study's settle time,
    no smoothing and no cut at a push."""
    circle_start = series.circle_start
    if circle_start is None:
        return None
    time, force, reference = series.time, series.force, series.force_reference
    circle = series.phase == Phase.CIRCLE
    n = table_normal(np.radians(tilt_deg))
    along_n = force @ n
    friction_z = (force - along_n[:, None] * n)[:, 2]
    settled = time >= circle_start + SETTLE_S
    start = circle & (time < circle_start + EVENT_WINDOW_S)
    error_n = np.abs(along_n - reference)
    error_z = np.abs(force[:, 2] - reference)
    return {"mae_normal": float(error_n[circle].mean()), "mae_z": float(error_z[circle].mean()),
            "max_normal": float(error_n[settled].max()), "max_z": float(error_z[settled].max()),
            "max_friction_z": float(np.abs(friction_z[settled]).max()),
            "start_normal": float(error_n[start].max()), "start_z": float(error_z[start].max())}


Key = tuple[str, str, bool, float]
"""(robot, controller, PID, tilt in degrees)."""


def collect(study: Path, controllers: set[str] | None, pid: set[bool] | None
            ) -> dict[Key, list[dict[str, float]]]:
    """The runs' shares grouped by (robot, controller, PID, tilt); failed runs, and runs that
    never reached the circle, are left out."""
    records = [r for r in load_records(study) if r.get("status") == "ok"
               and (controllers is None or r["controller"] in controllers)
               and (pid is None or r["pid"] in pid)]
    groups: dict[Key, list[dict[str, float]]] = collections.defaultdict(list)
    for record, result in iter_run_results(study, records):
        key = (record_robot(record), record["controller"], bool(record["pid"]),
               float(record["tilt_deg"]))
        shares = run_shares(result.series, key[3])
        if shares is not None:
            groups[key].append(shares)
    return groups


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path, help="a finished `fbmpc study` --out directory")
    parser.add_argument("--controllers", default=None,
                        help="comma-separated controllers (default: every one in the study)")
    parser.add_argument("--pid", choices=("on", "off", "both"), default="both")
    args = parser.parse_args(argv)
    if not (args.study / RUNS_DIR).is_dir():
        parser.error(f"study: {args.study} has no {RUNS_DIR}/ directory")
    controllers = None if args.controllers is None else set(args.controllers.split(","))
    pid = {"on": {True}, "off": {False}, "both": None}[args.pid]
    groups = collect(args.study, controllers, pid)
    if not groups:
        parser.error("no finished runs match --controllers and --pid")
    print("| robot | controller | PID | tilt (°) | runs | E_λ along n | E_λ along z | max along n "
          f"after {SETTLE_S:g} s | max along z | max friction along z | circle-start error "
          "along n / z |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    totals: dict[tuple[str, str, bool], list[dict[str, float]]] = collections.defaultdict(list)
    for (robot, controller, with_pid, tilt), runs in sorted(groups.items()):
        totals[(robot, controller, with_pid)] += runs
        mean = {k: np.mean([r[k] for r in runs]) for k in ("mae_normal", "mae_z")}
        top = {k: max(r[k] for r in runs)
               for k in ("max_normal", "max_z", "max_friction_z", "start_normal", "start_z")}
        print(f"| {robot} | {controller} | {'on' if with_pid else 'off'} | {tilt:+g} | {len(runs)} | "
              f"{mean['mae_normal']:.2f} | {mean['mae_z']:.2f} | {top['max_normal']:.2f} | "
              f"{top['max_z']:.2f} | {top['max_friction_z']:.2f} | {top['start_normal']:.2f} / "
              f"{top['start_z']:.2f} |")
    print()
    for (robot, controller, with_pid), runs in sorted(totals.items()):
        print(f"{robot}, {controller}, PID {'on' if with_pid else 'off'}: E_λ along n "
              f"{np.mean([r['mae_normal'] for r in runs]):.2f} N, along z "
              f"{np.mean([r['mae_z'] for r in runs]):.2f} N over {len(runs)} runs; runs at or over "
              f"{SETTLE_BAND_N:g} N after {SETTLE_S:g} s (the metric's band): "
              f"{sum(r['max_normal'] >= SETTLE_BAND_N for r in runs)} along n, "
              f"{sum(r['max_z'] >= SETTLE_BAND_N for r in runs)} along z; circle-start error over "
              f"{START_TARGET_N:g} N: {sum(r['start_normal'] > START_TARGET_N for r in runs)} "
              f"along n, {sum(r['start_z'] > START_TARGET_N for r in runs)} along z")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
