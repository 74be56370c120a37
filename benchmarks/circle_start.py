"""The circle-start prefilter (issue 23) against the step, on runs no published table uses.

Runs the three MPCs with the circle-start prefilter off (``CircleStartConfig()``), on without
moving the weight ramp, and on (``CircleStartConfig("smooth", 0.2)``), with the PID on and off,
at 3 rad/s (the simulation study's task, ``slow-circle``) and 6 rad/s (``fast-circle-tilt``),
on the tilts ±5, ±3, ±1° and the seeds 100-103 (force-feedback) or 100 (classical,
torque-feedback), one episode at a time in this process, and appends one JSON line per run
(the event metrics, E_λ, E_P and the peak joint-velocity ratio) to ``OUT``::

    OMP_NUM_THREADS=1 python benchmarks/circle_start.py OUT.jsonl [--seeds-force 100-103]
        [--seeds-others 100] [--variants off,ramp-at-t0,smooth]

``python benchmarks/circle_start.py --summary OUT.jsonl`` prints the table of
``docs/controllers.md`` ("Circle start") from the lines.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import sys
import time

import gymnasium as gym
import numpy as np

import fbmpc_gym
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.registry import resolve_controller
from fbmpc_gym.option_lists import parse_seeds

TILTS = (5.0, -5.0, 3.0, -3.0, 1.0, -1.0)
VARIANTS = {
    "off": {"profile": "step"},  # the task's step, whatever the formulation ships
    "ramp-at-t0": {"profile": "smooth", "duration": 0.2, "move_weight_ramp": False},
    "smooth": {"profile": "smooth", "duration": 0.2},
}
KEYS = ("force_mae_n", "position_mae_mm", "circle_start_error_n", "circle_settle_s",
        "landing_overshoot_n", "liftoff_samples", "velocity_ratio_max")


def run(out: str, seeds_force: tuple[int, ...], seeds_others: tuple[int, ...],
        variants: tuple[str, ...]) -> None:
    with open(out, "a") as sink:
        for controller, seeds in (("force", seeds_force), ("classical", seeds_others),
                                  ("torque", seeds_others)):
            spec = resolve_controller(controller)
            for omega, pid, variant in itertools.product((3.0, 6.0), (True, False), variants):
                kwargs = dict(state_variant=spec.state_variant, torque_pid=pid, preset="paper")
                if omega != 3.0:
                    kwargs["task"] = {"circle_angular_speed": omega}
                env = gym.make(fbmpc_gym.ENV_ID, **kwargs)
                config = VARIANTS[variant]
                policy = spec.configured(controller, agent_kwargs={"circle_reference": config}).build(env)
                for tilt, seed in itertools.product(TILTS, seeds):
                    start = time.perf_counter()
                    result = run_episode(env, policy, seed=seed, options={"tilt_deg": tilt})
                    metrics = result.metrics.as_dict() if result.metrics is not None else {}
                    record = dict(ctrl=controller, omega=omega, pid=pid, opt=variant, tilt=tilt,
                                  seed=seed, status=result.status,
                                  **{k: metrics.get(k) for k in KEYS})
                    sink.write(json.dumps(record) + "\n")
                    sink.flush()
                    print(controller, omega, "pid" if pid else "no-pid", variant, tilt, seed,
                          result.status, f"{time.perf_counter() - start:.1f} s", flush=True)
                env.close()


def summary(path: str) -> None:
    rows = [json.loads(line) for line in open(path)]
    groups = collections.defaultdict(list)
    for r in rows:
        groups[(r["ctrl"], r["omega"], r["pid"], r["opt"])].append(r)
    order = {"force": 0, "classical": 1, "torque": 2}
    print("| MPC | ω (rad/s) | PID | prefilter | runs | circle-start error, median / max (N) "
          "| > 8 N | settle time, median / max (s) | > 0.3 s | both met | E_λ (N) | E_P (mm) "
          "| landing overshoot, max (N) | runs with lift-off | peak dq/dq_max |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key in sorted(groups, key=lambda k: (order[k[0]], k[1], not k[2], list(VARIANTS).index(k[3]))):
        ok = [r for r in groups[key] if r["status"] == "ok"]
        error = np.array([r["circle_start_error_n"] for r in ok])
        settle = np.array([r["circle_settle_s"] for r in ok])
        mean = lambda name: np.mean([r[name] for r in ok])  # noqa: E731
        print(f"| {key[0]} | {key[1]:g} | {'on' if key[2] else 'off'} | {key[3]} | {len(ok)}/{len(groups[key])} "
              f"| {np.median(error):.2f} / {error.max():.2f} | {np.sum(error > 8)} "
              f"| {np.median(settle):.3f} / {settle.max():.2f} | {np.sum(settle > 0.3)} "
              f"| {np.sum((error <= 8) & (settle <= 0.3))} | {mean('force_mae_n'):.2f} "
              f"| {mean('position_mae_mm'):.2f} | {max(r['landing_overshoot_n'] for r in ok):.2f} "
              f"| {sum(1 for r in ok if r['liftoff_samples'])} "
              f"| {max(r['velocity_ratio_max'] for r in ok):.2f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--summary", action="store_true", help="print the table of OUT")
    parser.add_argument("--seeds-force", default="100-103")
    parser.add_argument("--seeds-others", default="100-100")
    parser.add_argument("--variants", default="off,ramp-at-t0,smooth")
    args = parser.parse_args(argv)
    if args.summary:
        summary(args.out)
        return
    variants = tuple(v.strip() for v in args.variants.split(","))
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"--variants: unknown {unknown}, choose from {list(VARIANTS)}")
    run(args.out, parse_seeds("--seeds-force", args.seeds_force),
        parse_seeds("--seeds-others", args.seeds_others), variants)


if __name__ == "__main__":
    main(sys.argv[1:])
