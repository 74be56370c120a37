"""Episode return and study metrics of the learned baseline against the zero-residual policy.

Usage::

    python benchmarks/rl_baselines.py [--controllers impedance,sac:pretrained] [--tilts -6,-4,-2,0,2,4,6]
        [--seeds 3] [--pid on]

For each controller (a study registry name), runs one full 10 s episode per (tilt, seed)
and prints the mean episode return (the env's reward summed over the episode) and the study
metrics (E_P mm, E_λ N as mean ± std, λ_max N and t_break % as maxima), as a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fbmpc_gym.training.callbacks import evaluate_policy_on_grid
from fbmpc_gym.evaluation.registry import make_study_env, resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="impedance,sac:pretrained")
    parser.add_argument("--tilts", default="-6,-4,-2,0,2,4,6")
    parser.add_argument("--seeds", default="3")
    parser.add_argument("--pid", default="on")
    parser.add_argument("--preset", default="paper")
    args = parser.parse_args()
    tilts = StudyConfig.parse_tilts(args.tilts)
    seeds = StudyConfig.parse_seeds(args.seeds)
    pid = args.pid == "on"
    print(f"PID {args.pid}, preset {args.preset}, tilts {list(tilts)} deg, seeds {list(seeds)}\n")
    print("| controller | return | E_P (mm) | E_λ (N) | λ_max (N) | t_break (%) | failed | wall (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.controllers.split(","):
        spec = resolve_controller(name)
        env = make_study_env(spec, pid, args.preset)
        policy = spec.factory(env)
        start = time.perf_counter()
        runs = evaluate_policy_on_grid(env, policy, tilts, seeds)["per_run"]
        wall = time.perf_counter() - start
        ok = [r for r in runs if r["status"] == "ok"]
        ret = np.array([r["return"] for r in runs])
        ep = np.array([r["position_mae_mm"] for r in ok])
        el = np.array([r["force_mae_n"] for r in ok])
        lmax = max((r["force_max_n"] for r in ok), default=float("nan"))
        brk = max((r["break_pct"] for r in ok), default=float("nan"))
        print(f"| {name} | {ret.mean():.0f} ± {ret.std():.0f} | {ep.mean():.2f} ± {ep.std():.2f} | "
              f"{el.mean():.2f} ± {el.std():.2f} | {lmax:.1f} | {brk:.2f} | {len(runs) - len(ok)} | {wall:.0f} |")
        env.close()


if __name__ == "__main__":
    main()
