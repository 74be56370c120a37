"""The disturbance observer against the table's friction before the circle (issue 23).

Runs each MPC with its shipped estimator, with the observer's stick speed of 3 or 10 mm/s
(``EstimatorConfig.disturbance_stick_speed``) in either mode (``disturbance_stick_mode``) and
with the observer off, PID on and off, on
tuning-only runs (tilts ±5, ±3°; seeds 400-405; no published table uses them), each episode cut
after 4.5 s (the landing, the hold and the circle's first 1.5 s), one at a time in this
process (``--full``: whole episodes), and appends one JSON line per run to ``OUT`` (a second
run appends again: give it another file): the stick and slip in the hold before the
circle (peak-to-peak and RMS of the tool's offset along x and y over [2, 3) s, mm), the event
metrics, E_λ, E_P and the peak joint-velocity ratio::

    OMP_NUM_THREADS=1 python benchmarks/stick_slip.py OUT.jsonl [--controllers force]
        [--variants whole,hold3,hold10,decay3,decay10,off] [--seeds 400-405] [--tilts 5,-5,3,-3]
        [--full]

``python benchmarks/stick_slip.py --summary OUT.jsonl`` prints the table of
``docs/controllers.md`` ("Integral action and the table's friction").
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import itertools
import json
import sys

import gymnasium as gym
import numpy as np

import fbmpc_gym
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.envs.polishing_env import MAX_TILT_DEG
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.option_lists import parse_seeds

AGENTS = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}
VARIANTS = {"whole": {}, "hold3": {"disturbance_stick_speed": 0.003},
            "hold10": {"disturbance_stick_speed": 0.01},
            "decay3": {"disturbance_stick_speed": 0.003, "disturbance_stick_mode": "decay"},
            "decay10": {"disturbance_stick_speed": 0.01, "disturbance_stick_mode": "decay"},
            "off": {"disturbance_cutoff_hz": None, "disturbance_jump_gate": None}}
"""Changes to each MPC's shipped estimator (``default_estimator``)."""
STEPS = 2250  # 4.5 s: the landing, the hold and the circle's first 1.5 s
KEYS = ("force_mae_n", "position_mae_mm", "circle_start_error_n", "circle_settle_s",
        "landing_overshoot_n", "liftoff_samples", "velocity_ratio_max")


def run(out: str, controllers, variants, seeds, tilts, steps: int | None = STEPS) -> None:
    with open(out, "a") as sink:
        for controller, pid, variant in itertools.product(controllers, (True, False), variants):
            cls = AGENTS[controller]
            env = gym.make(fbmpc_gym.ENV_ID, state_variant=cls.formulation, torque_pid=pid,
                           preset="paper")
            policy = cls(env, estimator=dataclasses.replace(cls.default_estimator, **VARIANTS[variant]))
            for tilt, seed in itertools.product(tilts, seeds):
                result = run_episode(env, policy, seed=seed, options={"tilt_deg": tilt}, max_steps=steps)
                s = result.series
                hold = (s.time >= 2.0) & (s.time < 3.0)
                offset = 1e3 * (s.tool_position[hold, :2] - s.position_reference[hold, :2])
                metrics = result.metrics.as_dict() if result.metrics is not None else {}
                record = dict(ctrl=controller, pid=pid, variant=variant, tilt=tilt, seed=seed,
                              status=result.status,
                              hold_pp_mm=float(np.ptp(offset, axis=0).max()) if hold.any() else None,
                              hold_rms_mm=float(np.sqrt((offset ** 2).sum(1).mean())) if hold.any() else None,
                              **{k: metrics.get(k) for k in KEYS})
                sink.write(json.dumps(record) + "\n")
                sink.flush()
                print(controller, "pid" if pid else "no-pid", variant, tilt, seed, result.status, flush=True)
            env.close()


def summary(path: str) -> None:
    groups = collections.defaultdict(list)
    for line in open(path):
        r = json.loads(line)
        groups[(r["ctrl"], r["pid"], r["variant"])].append(r)
    print("| MPC | PID | observer | runs ok | hold p-p, median / max (mm) | hold RMS (mm) | E_λ (N) "
          "| E_P (mm) | circle-start error, median / max (N) | > 8 N | settle > 0.3 s "
          "| peak dq/dq_max |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    def rank(name: str, names: list[str]) -> int:  # a line of another script's version last
        return names.index(name) if name in names else len(names)

    for key in sorted(groups, key=lambda k: (rank(k[0], list(AGENTS)), not k[1], rank(k[2], list(VARIANTS)))):
        rows = groups[key]
        ok = [r for r in rows if r["status"] == "ok"]
        if not ok:
            print(f"| {key[0]} | {'on' if key[1] else 'off'} | {key[2]} | 0/{len(rows)} |" + " |" * 8)
            continue
        a = lambda name: np.array([r[name] for r in ok], dtype=float)  # noqa: E731
        error = a("circle_start_error_n")
        print(f"| {key[0]} | {'on' if key[1] else 'off'} | {key[2]} | {len(ok)}/{len(rows)} "
              f"| {np.median(a('hold_pp_mm')):.2f} / {a('hold_pp_mm').max():.2f} "
              f"| {a('hold_rms_mm').mean():.2f} | {a('force_mae_n').mean():.2f} "
              f"| {a('position_mae_mm').mean():.2f} | {np.median(error):.2f} / {error.max():.2f} "
              f"| {int(np.sum(error > 8))} | {int(np.sum(a('circle_settle_s') > 0.3))} "
              f"| {a('velocity_ratio_max').max():.2f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--summary", action="store_true", help="print the table of OUT")
    parser.add_argument("--controllers", default="force")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--seeds", default="400-405")
    parser.add_argument("--tilts", default="5,-5,3,-3")
    parser.add_argument("--full", action="store_true",
                        help="whole 10 s episodes (the metrics over the whole circle)")
    args = parser.parse_args(argv)
    if args.summary:
        summary(args.out)
        return
    controllers = [c.strip() for c in args.controllers.split(",")]
    variants = [v.strip() for v in args.variants.split(",")]
    for name, values, allowed in (("--controllers", controllers, AGENTS), ("--variants", variants, VARIANTS)):
        unknown = [v for v in values if v not in allowed]
        if unknown:
            parser.error(f"{name}: unknown {unknown}, choose from {list(allowed)}")
    try:
        tilts = [float(t) for t in args.tilts.split(",")]
    except ValueError:
        tilts = []
    if not tilts or not all(-MAX_TILT_DEG <= t <= MAX_TILT_DEG for t in tilts):
        parser.error(f"--tilts: a comma-separated list of degrees in [-{MAX_TILT_DEG:g}, "
                     f"{MAX_TILT_DEG:g}], got {args.tilts!r}")
    try:
        seeds = parse_seeds("--seeds", args.seeds)
    except ValueError as error:
        parser.error(str(error))
    run(args.out, controllers, variants, seeds, tilts, None if args.full else STEPS)


if __name__ == "__main__":
    main(sys.argv[1:])
