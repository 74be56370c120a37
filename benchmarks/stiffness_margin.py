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
import sys
import time

import gymnasium as gym

import fbmpc_gym
from fbmpc_gym.agents.mpc import ForceFeedbackMPC
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.option_lists import parse_numbers, parse_seeds, split_items
from fbmpc_gym.validation import check_real

KEYS = ("force_mae_n", "position_mae_mm", "landing_overshoot_n", "liftoff_samples")
"""The metrics each JSON line carries."""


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
    metrics = result.metrics.as_dict() if result.metrics is not None else {}
    return {"model_stiffness": model_stiffness, "plant_stiffness": plant_stiffness,
            "force_weight_scale": scale, "seed": seed, "status": result.status,
            "reason": result.reason, **{k: metrics.get(k) for k in KEYS},
            "wall_s": round(time.perf_counter() - start, 1)}


def _positive(option: str, value: float) -> float:
    return check_real(option, value, 0.0, strict_low=True)


def parse_cells(text: str) -> list[tuple[float, float]]:
    """``"100/1e4,1e3/1.4e4"`` -> [(100, 1e4), (1000, 1.4e4)]: (model K, plant K), N/m.

    :raises ValueError: naming ``--cells`` for an item that is not two numbers > 0.
    """
    cells = []
    for part in split_items("--cells", text, "MODEL_K/PLANT_K,..."):
        model, sep, plant = part.partition("/")
        try:
            pair = (float(model), float(plant)) if sep else None
        except ValueError:
            pair = None
        if pair is None:
            raise ValueError(f"--cells must be MODEL_K/PLANT_K,..., got {part!r} in {text!r}")
        cells.append(tuple(_positive("--cells", k) for k in pair))
    return cells


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", default="100/1e4,100/1.4e4,300/1.4e4,1e3/1e4",
                        help="MODEL_K/PLANT_K pairs, N/m (default %(default)s)")
    parser.add_argument("--scales", default="1,0.5,0.3,0.1", help="default %(default)s")
    parser.add_argument("--seeds", default="500,501", help="default %(default)s")
    args = parser.parse_args(argv)
    try:
        cells = parse_cells(args.cells)
        scales = parse_numbers("--scales", args.scales, _positive)
        seeds = parse_seeds("--seeds", args.seeds)
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    for (model, plant), scale, seed in itertools.product(cells, scales, seeds):
        print(json.dumps(run_cell(model, plant, scale, seed)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
