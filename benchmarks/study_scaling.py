"""Scaling of `fbmpc study`: the process pool with 1 and 2 workers against Ray with 1 and 2 CPUs.

Runs the same grid four times in fresh directories and prints, per configuration, the
study's wall time (run_study: runs, warm-up and the tables and figures; a Ray runtime's
start-up is timed apart, as a cluster is started once), the parallel efficiency from 1 to 2
(T1 / (2 T2)), and Ray's overhead against the pool with as many CPUs, per task and in
percent of the pool's wall time. Then, once, a fresh node: Ray with 2 CPUs and an empty
compile cache (``XDG_CACHE_HOME`` of a new directory), giving the per-node warm-up (the
compilations) and the first-task latency (Ray up -> the first run saved).

Per configuration it also prints the medians over the runs of each run's own wall time, its
thread CPU time and their difference, and its involuntary context switches (the run records'
``wall_time_s``, ``cpu_time_s``, ``involuntary_context_switches``). On a machine that other
jobs load, wall times alone cannot tell a backend whose runs execute slower (CPU time up)
from one whose runs are preempted more (wall − CPU and the switches up).

    python benchmarks/study_scaling.py --controllers classical,torque,force --pid on \\
        --tilts 4,-4 --seeds 2 --max-steps 1600          # small: about 2 min here
    python benchmarks/study_scaling.py --pid both --tilts 6,4,2,0,-2,-4,-6 --seeds 10  # 420 runs

Writes the figures as JSON with ``--json PATH``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from fbmpc_gym.evaluation.backends import RaySession
from fbmpc_gym.evaluation.studies import StudyConfig, run_study


RUN_FIELDS = ("wall_time_s", "cpu_time_s", "waited_s", "involuntary_context_switches")
"""Per-run figures whose medians are reported (``waited_s`` = wall − CPU time, s)."""


def run_medians(records: list[dict]) -> dict:
    """Medians over the ok runs of :data:`RUN_FIELDS` (None for a field no run has)."""
    rows = [{**r, "waited_s": r["wall_time_s"] - r["cpu_time_s"]} if r.get("cpu_time_s") is not None
            else dict(r) for r in records if r.get("status") == "ok"]
    medians = {}
    for field in RUN_FIELDS:
        values = [r[field] for r in rows if r.get(field) is not None]
        medians[field] = statistics.median(values) if values else None
    return medians


def timed_study(config: StudyConfig) -> dict:
    """Run ``config`` (fresh directory) and return its wall time, s, what it reported and
    the medians of its runs' own figures (:func:`run_medians`)."""
    epoch, start = time.time(), time.perf_counter()
    outcome = run_study(config, progress=False)
    wall = time.perf_counter() - start
    stamps = [p.stat().st_mtime for p in Path(config.out_dir, "runs").glob("*.json")]
    return {"wall_s": wall, "n_runs": outcome.n_new, "n_failed": outcome.n_failed,
            "first_saved_s": min(stamps) - epoch if stamps else None,
            "runs": run_medians(list(outcome.records)),
            "backend_info": outcome.backend_info}


def _cell(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="classical,torque,force")
    parser.add_argument("--pid", default="on")
    parser.add_argument("--tilts", default="4,-4")
    parser.add_argument("--seeds", default="2")
    parser.add_argument("--max-steps", type=int, default=None, help="steps per episode (default 10 s)")
    parser.add_argument("--no-fresh-node", action="store_true", help="skip the empty-cache run")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--workers", default="1,2",
                        help="worker counts to run for each backend, from 1,2 (default both)")
    args = parser.parse_args()
    counts = tuple(int(k) for k in args.workers.split(","))
    if not counts or any(k not in (1, 2) for k in counts):
        parser.error(f"--workers must list counts from 1,2; got {args.workers!r}")
    grid = dict(controllers=tuple(args.controllers.split(",")), pid=StudyConfig.parse_pid(args.pid),
                tilts=StudyConfig.parse_tilts(args.tilts), seeds=StudyConfig.parse_seeds(args.seeds),
                max_steps=args.max_steps)
    root = Path(tempfile.mkdtemp(prefix="fbmpc-scaling-"))
    results: dict[str, dict] = {}
    n = StudyConfig(out_dir="x", **grid).n_runs
    print(f"grid: {n} runs ({args.controllers}, pid {args.pid}, tilts {args.tilts}, seeds "
          f"{args.seeds}, max_steps {args.max_steps})", flush=True)
    for workers in counts:
        results[f"pool{workers}"] = timed_study(
            StudyConfig(out_dir=str(root / f"pool{workers}"), workers=workers, **grid))
        print(f"pool {workers}: {results[f'pool{workers}']['wall_s']:.1f} s", flush=True)
    for cpus in counts:
        start = time.perf_counter()
        with RaySession(num_cpus=cpus):
            startup = time.perf_counter() - start
            results[f"ray{cpus}"] = timed_study(StudyConfig(
                out_dir=str(root / f"ray{cpus}"), backend="ray", workers=cpus, **grid))
        results[f"ray{cpus}"]["startup_s"] = startup
        print(f"ray {cpus}: {results[f'ray{cpus}']['wall_s']:.1f} s (+{startup:.1f} s start-up)", flush=True)
    if not args.no_fresh_node:
        os.environ["XDG_CACHE_HOME"] = str(root / "fresh-cache")  # inherited by the Ray workers
        with RaySession(num_cpus=2):
            results["ray2_fresh"] = timed_study(StudyConfig(
                out_dir=str(root / "ray2_fresh"), backend="ray", workers=2, **grid))
        del os.environ["XDG_CACHE_HOME"]

    failed = sum(r["n_failed"] for r in results.values())
    print(f"\n| backend | workers | wall time (s) | efficiency 1->2 | Ray overhead per task (s) | "
          f"Ray overhead (% of pool) |\n|---|---|---|---|---|---|")
    for name in ("pool", "ray"):
        for k in counts:
            r = results[f"{name}{k}"]
            eff = (f"{results[f'{name}1']['wall_s'] / (2 * r['wall_s']):.1%}"
                   if k == 2 and f"{name}1" in results else "")
            over = per_task = ""
            if name == "ray":
                pool = results[f"pool{k}"]["wall_s"]
                per_task = f"{(r['wall_s'] - pool) / n:+.3f}"
                over = f"{(r['wall_s'] - pool) / pool:+.1%}"
            print(f"| {name} | {k} | {r['wall_s']:.1f} | {eff} | {per_task} | {over} |")
    print("\nper run, median over the runs (a run's own wall time, its thread's CPU time, the "
          "difference, its involuntary context switches):")
    print("\n| backend | workers | run wall (s) | run CPU (s) | wall − CPU (s) | preemptions |\n"
          "|---|---|---|---|---|---|")
    for name in ("pool", "ray"):
        for k in counts:
            m = results[f"{name}{k}"]["runs"]
            print(f"| {name} | {k} | {_cell(m['wall_time_s'], 3)} | {_cell(m['cpu_time_s'], 3)} | "
                  f"{_cell(m['waited_s'], 3)} | {_cell(m['involuntary_context_switches'], 0)} |")
    if "ray2_fresh" in results:
        r = results["ray2_fresh"]
        for node in r["backend_info"]["nodes"]:
            print(f"\nfresh node {node['address']}: warm-up {node['seconds']:.1f} s "
                  f"({node['value']['compilations']} compilations); first run saved "
                  f"{r['first_saved_s']:.1f} s after the study started; study {r['wall_s']:.1f} s "
                  f"(warm cache: {results['ray2']['wall_s']:.1f} s)")
    print(f"failed runs: {failed}")
    if args.json:
        Path(args.json).write_text(json.dumps({"grid": {k: v for k, v in vars(args).items()},
                                               "n_runs": n, "results": results}, indent=2))
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
