"""The short comparison: one study through the evaluation harness.

Controllers classical, torque-feedback and force-feedback MPC; table tilt +4°, seed 0, low-level
torque PID on. It prints the paper's Table III layout (ours beside the paper's values) and
writes to ``results/demo/`` (next to this repository's ``examples/``): ``table.md|csv|json``, ``runs.csv``, ``runs/*.json|npz`` and the
figures ``figures/{bars,vs_tilt,traces_pid-on}.png`` and ``figures/runs/<run>.png`` (force
against its reference, tangential position error, tool path, per run).

Run: ``make demo`` (or ``.venv/bin/python examples/demo.py``). It is the same as::

    fbmpc study --controllers classical,torque,force --pid on --tilts 4 --seeds 1 \\
        --run-figures --out results/demo

except that the demo runs its grid again each time (a study resumes, but a demo should show
what the current code does). Three 10-s episodes on two processes: under a minute here once
the MPCs' C code is compiled (the first run on a machine compiles it: about 30 s per
controller, cached on disk).

The Cartesian impedance baseline is left out because it does not keep contact yet (at +4° it
loses contact and hits a joint limit at 5.1 s); add it with ``--controllers
classical,torque,force,impedance``.

Options: ``--duration S`` simulated seconds per episode (default 10, the full episode; the
metrics need the circle phase, t >= 3 s; also read from ``FBMPC_EXAMPLE_DURATION``),
``--controllers a,b,c`` (registry names, default classical,torque,force), ``--out DIR``,
``--workers N`` (default: cores, at most one per run).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from fbmpc_gym.evaluation.registry import resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig, run_study

CONTROLLERS = ("classical", "torque", "force")
TILT_DEG = 4.0
SEED = 0
CONTROL_DT = 0.002  # s, the env's control period
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "demo"


def _fmt(value: float | None, digits: int = 2) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float,
                        default=float(os.environ.get("FBMPC_EXAMPLE_DURATION", 10.0)),
                        help="simulated seconds per episode (default 10 = the full episode)")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS),
                        help="comma-separated controller names (default %(default)s)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="output directory (default %(default)s)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes (default: the cores, at most one per run)")
    args = parser.parse_args(argv)
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    if not args.duration > 0:
        parser.error(f"--duration must be > 0 s, got {args.duration}")
    steps = round(args.duration / CONTROL_DT)
    try:
        config = StudyConfig(
            out_dir=args.out, controllers=controllers, pid=(True,), tilts=(TILT_DEG,),
            seeds=(SEED,), workers=args.workers or min(os.cpu_count() or 1, len(controllers)),
            max_steps=None if steps >= 5000 else steps, run_figures=True,
        )
        for name in controllers:
            resolve_controller(name)
    except ValueError as exc:
        parser.error(str(exc))
    out = Path(args.out)
    # Run the grid again: drop this grid's saved runs (only them) so that nothing is resumed.
    for key in config.keys():
        for path in (out / "runs" / f"{key.stem}.json", out / "runs" / f"{key.stem}.npz",
                     out / "figures" / "runs" / f"{key.stem}.png"):
            path.unlink(missing_ok=True)
    title = (f"fbmpc study --controllers {','.join(controllers)} --pid on --tilts {TILT_DEG:g} "
             f"--seeds {SEED}, — {args.duration:g} s episodes")
    print(f"demo: {', '.join(controllers)} on {config.env_id}, tilt {TILT_DEG:+g}°, seed {SEED}, "
          f"PID on, {args.duration:g} s each, {config.workers} worker(s) -> {out}", flush=True)
    start = time.perf_counter()
    outcome = run_study(config, title=title, progress=sys.stderr.isatty())
    print(outcome.table.to_markdown())
    for record in outcome.records:
        m = record.get("metrics")
        line = f"  {record['controller']:>10}: {record['status']}"
        if m:
            line += (f", E_P {m['position_mae_mm']:.2f} mm, E_λ {m['force_mae_n']:.2f} N, "
                     f"λ_max {m['force_max_n']:.1f} N, t_break {m['break_pct']:.2f} %, "
                     f"E_τ {m['torque_mae_nm']:.2f} N·m; chatter {_fmt(m.get('chatter_nm'))} N·m/step, "
                     f"peak dq/dq_max {_fmt(m.get('velocity_ratio_max'))}, "
                     f"converged {_fmt(m.get('converged_pct'), 1)} %, "
                     f"iterations {_fmt(m.get('mean_iterations'))}\n"
                     f"{'':>14}events: landing overshoot {_fmt(m.get('landing_overshoot_n'))} N, "
                     f"lift-offs after first touch {m.get('liftoff_samples', '—')} samples "
                     f"(longest {_fmt(m.get('liftoff_max_ms'), 0)} ms), circle-start error "
                     f"{_fmt(m.get('circle_start_error_n'))} N, under 5 N after "
                     f"{_fmt(m.get('circle_settle_s'))} s")
        else:
            line += f" ({record.get('reason')})"
        print(line + f"  [{record['wall_time_s']:.1f} s]")
    figures = sorted(str(p.relative_to(out)) for p in (out / "figures").rglob("*.png"))
    print(f"figures in {out}: {', '.join(figures)}")
    print(f"runs: {outcome.n_new}, failed: {outcome.n_failed}, "
          f"wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
