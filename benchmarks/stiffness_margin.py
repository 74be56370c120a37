"""How soft the force-feedback MPC's contact model may be against the plant, and what its force
weight trades for it.

The ``stiffness`` experiment fails where the model's K is 30-140 times below the plant's. This
script runs the force-feedback MPC with its force weights (``force`` and ``force_terminal``)
scaled on those cells and on the default one (model 1e3, plant 1e4 N/m), full 10 s episodes of
the simulation study's task (paper preset, PID on, untilted), on seeds no table uses, and
prints one JSON line per run (E_λ, E_P, the landing overshoot and the lift-off samples)::

    python benchmarks/stiffness_margin.py [--cells 100/1e4,100/1.4e4,300/1.4e4,1e3/1e4]
        [--scales 1,0.5,0.3,0.1] [--seeds 500,501]

(a cell is MODEL_K/PLANT_K in N/m).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time

import gymnasium as gym

import fbmpc_gym
from fbmpc_gym.agents.mpc import ForceFeedbackMPC
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.option_lists import parse_seeds


def run_cell(model_stiffness: float, plant_stiffness: float, scale: float, seed: int) -> dict:
    """One episode with the force weights × ``scale`` (the shipped weights otherwise)."""
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force", torque_pid=True, preset="paper",
                   contact_stiffness=plant_stiffness)
    base = ForceFeedbackMPC.weights_class()
    weights = dataclasses.replace(base, force=base.force * scale,
                                  force_terminal=base.force_terminal * scale)
    agent = ForceFeedbackMPC(env, contact_stiffness=model_stiffness, weights=weights)
    start = time.perf_counter()
    result = run_episode(env, agent, seed=seed, options={"tilt_deg": 0.0})
    env.close()
    m = result.metrics
    return {"model_stiffness": model_stiffness, "plant_stiffness": plant_stiffness,
            "force_weight_scale": scale, "seed": seed, "status": result.status,
            "reason": result.reason,
            "force_mae_n": None if m is None else round(m.force_mae_n, 2),
            "position_mae_mm": None if m is None else round(m.position_mae_mm, 2),
            "landing_overshoot_n": None if m is None else round(m.landing_overshoot_n, 2),
            "liftoff_samples": None if m is None else m.liftoff_samples,
            "wall_s": round(time.perf_counter() - start, 1)}


def _cells(text: str) -> list[tuple[float, float]]:
    cells = []
    for part in text.split(","):
        model, sep, plant = part.partition("/")
        try:
            cell = (float(model), float(plant))
        except ValueError:
            cell = None
        if not sep or cell is None or not all(math.isfinite(k) and k > 0 for k in cell):
            raise argparse.ArgumentTypeError(f"MODEL_K/PLANT_K with both finite and > 0, got {part!r}")
        cells.append(cell)
    return cells


def _scales(text: str) -> list[float]:
    try:
        scales = [float(s) for s in text.split(",")]
    except ValueError:
        scales = []
    if not scales or not all(math.isfinite(s) and s > 0 for s in scales):
        raise argparse.ArgumentTypeError(f"comma-separated finite numbers > 0, got {text!r}")
    return scales


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=_cells, default=_cells("100/1e4,100/1.4e4,300/1.4e4,1e3/1e4"))
    parser.add_argument("--scales", type=_scales, default=_scales("1,0.5,0.3,0.1"))
    parser.add_argument("--seeds", default="500,501", help="default %(default)s")
    args = parser.parse_args(argv)
    try:
        seeds = parse_seeds("--seeds", args.seeds)
    except ValueError as exc:
        parser.error(str(exc))
    for (model, plant), scale, seed in itertools.product(args.cells, args.scales, seeds):
        print(json.dumps(run_cell(model, plant, scale, seed)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
