"""The learning-curve grid: train (or resume) it, and draw its figures.

Run::

    .venv/bin/python benchmarks/learning_curves.py run --out results/curves [--workers 1]
    .venv/bin/python benchmarks/learning_curves.py plot --out results/curves [--reference DIR]
    .venv/bin/python benchmarks/learning_curves.py status --out results/curves
    .venv/bin/python benchmarks/learning_curves.py reference --out results/curves

``run`` trains the declared grid (:data:`fbmpc_gym.training.grid.CURVE_GRID`: PPO × the three
state variants × seeds 0-2 to 1 M policy steps, SAC on the force variant × seeds 0-2 to 300 k,
each stopped early when its curve is flat; ``--grid ablation``:
:data:`~fbmpc_gym.training.grid.ABLATION_GRID`, the two suspects of "PPO ignores λ̂"), then
the reference study of the MPCs and the
impedance baseline on the evaluation episodes; the same command, run again after the process
was stopped, continues every run from its last checkpoint. ``reference`` runs (or resumes) the
reference study alone, for the lines of figures drawn while the grid trains. ``plot`` draws
``OUT/figures/<metric>_vs_{env_steps,wall_time}.png`` from the run directories as they are
(a grid still training included); ``status`` prints each run's last evaluation.
``ship`` copies each PPO entry's best seed (the lowest J at its last evaluation, on the
grid's evaluation episodes) into the package's ``pretrained/`` with its README
(:mod:`fbmpc_gym.training.shipping`), the agents trained on an earlier env version moving
to ``pretrained/v0/``. ``--smoke`` shrinks every budget to 2 000 policy steps, evaluations to every 1 000 (a check
of the machinery, into another directory).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from fbmpc_gym.training.curves import read_curve
from fbmpc_gym.training.grid import (
    ABLATION_GRID,
    CURVE_EVALUATION,
    CURVE_GRID,
    GridConfig,
    draw_grid_figures,
    run_grid,
    run_reference_study,
)
from fbmpc_gym.training.shipping import ship_grid


PRETRAINED = Path(__file__).resolve().parents[1] / "fbmpc_gym" / "pretrained"
"""``ship --to``'s default: the agents shipped with the package."""
GRIDS = {"curves": CURVE_GRID, "ablation": ABLATION_GRID}
"""``--grid``: the declared grids."""


def _config(args: argparse.Namespace) -> GridConfig:
    entries, evaluation, checkpoint_freq = GRIDS[args.grid], CURVE_EVALUATION, 50_000
    if args.smoke:
        entries = tuple(dataclasses.replace(e, timesteps=2_000) for e in entries)
        evaluation = dataclasses.replace(CURVE_EVALUATION, eval_freq=1_000)
        checkpoint_freq = 1_000
    return GridConfig(out_dir=args.out, entries=entries, evaluation=evaluation,
                      checkpoint_freq=checkpoint_freq, workers=args.workers,
                      n_envs=args.n_envs, torque_pid=args.pid == "on")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("run", "plot", "status", "reference", "ship"))
    parser.add_argument("--out", required=True, help="the grid's directory")
    parser.add_argument("--grid", default="curves", choices=tuple(GRIDS),
                        help="curves: the learning-curve grid (default); ablation: the two "
                             "suspects of 'PPO ignores the force estimate'")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time (default 1)")
    parser.add_argument("--n-envs", type=int, default=1, help="envs per run (default 1)")
    parser.add_argument("--pid", default="on", choices=("on", "off"), help="torque PID (default on)")
    parser.add_argument("--reference", default=None,
                        help="plot: a study directory with runs on the evaluation episodes "
                             "(default OUT/reference)")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets (a check of the machinery)")
    parser.add_argument("--to", default=str(PRETRAINED),
                        help="ship: where the agents go (default the package's pretrained/)")
    parser.add_argument("--entries", default=None,
                        help="run: train only these entries' runs (comma-separated names; "
                             "default all; the reference study is left to a run of the whole "
                             "grid); ship: ship these (default every PPO entry)")
    parser.add_argument("--partial", action="store_true",
                        help="ship: choose among the seeds that ended, before all have")
    args = parser.parse_args(argv)
    config = _config(args)
    names = None
    if args.entries is not None:
        if args.command not in ("run", "ship"):
            parser.error(f"--entries is for run and ship, not {args.command}")
        names = [n.strip() for n in args.entries.split(",") if n.strip()]
        try:
            config.select(names)
        except ValueError as error:
            parser.error(f"--{error}")
    if args.command == "run":
        outcome = run_grid(config, entries=names)
        print(f"new runs {outcome.n_new}, ended before {outcome.n_skipped}, failed "
              f"{outcome.n_failed}, {outcome.wall_time_s:.0f} s; {len(outcome.figures)} figures in "
              f"{args.out}/figures")
        return 1 if outcome.n_failed else 0
    if args.command == "reference":
        print(run_reference_study(config, progress=True))
        return 0
    if args.command == "ship":
        if args.smoke and args.to == str(PRETRAINED):
            parser.error("--smoke: the smoke grid's agents do not go into the package; give --to")
        entries = (config.select(names) if names is not None
                   else [e for e in config.entries if e.algo == "ppo"])
        command = (f"benchmarks/learning_curves.py run --grid {args.grid} --out OUT --pid {args.pid}"
                   f" --n-envs {args.n_envs}" + (" --smoke" if args.smoke else ""))
        for path in ship_grid(config, args.to, entries, require_all=not args.partial, command=command):
            print(path)
        return 0
    if args.command == "plot":
        figures = draw_grid_figures(config, args.reference)
        print("\n".join(str(p) for p in figures) or "no run has an evaluation yet")
        return 0
    for c in config.train_configs():
        rows = read_curve(c.out_dir)
        last = rows[-1] if rows else None
        text = ("no evaluation" if last is None else
                f"{last['timesteps']:>8} steps, {last['wall_time_s']:>7.0f} s: J {last['objective']:.3f}, "
                f"E_λ {last['force_mae_n']:.2f} N, E_P {last['position_mae_mm']:.2f} mm")
        print(f"{Path(c.out_dir).parent.name} seed {c.seed}: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
