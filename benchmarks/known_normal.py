"""What knowing the table's tilt would buy the force-feedback MPC: an oracle, not a controller.

Every controller takes λ̂ as the world-z part of the measured force, the tilt being unknown to
it (as in the paper). Here a wrapper gives the MPC, in that slot, the measured force along the
true table normal instead (read from the env: an oracle that no real controller has). The
MPC's model still moves along world z (cos 6° = 0.9945). The script runs the force-feedback
MPC with and without the oracle on seeds that no table uses (the study's steepest tilts
and ±5°), paper preset, and prints one JSON line per run: E_λ (along the normal, the
study's metric), the circle-start error and the settle time (the time after which
|λ − λ̄| stays under 5 N)::

    python benchmarks/known_normal.py [--tilts 6,-6,5,-5] [--seeds 600-603] [--pid on]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import gymnasium as gym
import numpy as np

import fbmpc_gym
from fbmpc_gym.agents.mpc import ForceFeedbackMPC
from fbmpc_gym.envs.scene import table_normal
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.studies import StudyConfig


class KnownNormal(gym.ObservationWrapper):
    """Puts the measured force along the true table normal into ``force[2]`` (the oracle)."""

    def observation(self, observation):
        force = np.array(observation["force"], dtype=float)
        normal = table_normal(np.radians(self.env.unwrapped.tilt_deg))
        force[2] = force @ normal
        return {**observation, "force": force}


def run(tilt: float, seed: int, pid: bool, oracle: bool) -> dict:
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force", torque_pid=pid, preset="paper")
    if oracle:
        env = KnownNormal(env)
    result = run_episode(env, ForceFeedbackMPC(env), seed=seed, options={"tilt_deg": tilt})
    env.close()
    m = result.metrics
    return {"tilt_deg": tilt, "seed": seed, "pid": pid, "known_normal": oracle,
            "status": result.status, "reason": result.reason,
            "force_mae_n": None if m is None else round(m.force_mae_n, 2),
            "circle_start_error_n": None if m is None else round(m.circle_start_error_n, 2),
            "circle_settle_s": None if m is None else round(m.circle_settle_s, 2)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tilts", default="6,-6,5,-5", help="deg (default %(default)s)")
    parser.add_argument("--seeds", default="600-603", help="default %(default)s")
    parser.add_argument("--pid", choices=("on", "off", "both"), default="on")
    args = parser.parse_args(argv)
    try:
        tilts, seeds = StudyConfig.parse_tilts(args.tilts), StudyConfig.parse_seeds(args.seeds)
    except ValueError as exc:
        parser.error(str(exc))
    pids = {"on": (True,), "off": (False,), "both": (True, False)}[args.pid]
    for pid, tilt, seed, oracle in itertools.product(pids, tilts, seeds, (False, True)):
        print(json.dumps(run(tilt, seed, pid, oracle)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
