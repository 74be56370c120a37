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
        [--figure docs/figures/known_normal_force.png]

``--figure`` draws the first tilt's and seed's force along the normal with the tilt unknown
and known, beside the world-z force the shipped MPC regulates.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure

import fbmpc_gym
from fbmpc_gym.agents.mpc import ForceFeedbackMPC
from fbmpc_gym.envs.scene import table_normal
from fbmpc_gym.evaluation.episodes import EpisodeResult, EpisodeSeries, run_episode
from fbmpc_gym.evaluation.metrics import SETTLE_BAND_N
from fbmpc_gym.evaluation.plots import mark_circle_start, new_figure
from fbmpc_gym.evaluation.studies import StudyConfig


class KnownNormal(gym.ObservationWrapper):
    """Puts the measured force along the true table normal into ``force[2]`` (the oracle)."""

    def observation(self, observation):
        force = np.array(observation["force"], dtype=float)
        normal = table_normal(np.radians(self.env.unwrapped.tilt_deg))
        force[2] = force @ normal
        return {**observation, "force": force}


def run(tilt: float, seed: int, pid: bool, oracle: bool) -> tuple[dict, EpisodeResult]:
    """One episode's JSON line and its result."""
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
            "circle_settle_s": None if m is None else round(m.circle_settle_s, 2)}, result


def force_figure(unknown: EpisodeSeries, known: EpisodeSeries, tilt: float, seed: int) -> Figure:
    """The force along the normal with the tilt unknown and known, and the world-z force the
    shipped MPC regulates, from 2.5 s on, with the settling band."""
    fig = new_figure(9.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    s = unknown
    shown = s.time >= 2.5
    ax.fill_between(s.time[shown], s.force_reference[shown] - SETTLE_BAND_N,
                    s.force_reference[shown] + SETTLE_BAND_N, color="0.92", label="±5 N band")
    ax.plot(s.time[shown], s.force[shown, 2], lw=0.6, color="tab:gray",
            label="world-z force (regulated), tilt unknown")
    ax.plot(s.time[shown], s.force_normal[shown], lw=0.8, color="tab:red",
            label="λ along the normal, tilt unknown (as shipped)")
    k = known
    ax.plot(k.time[shown], k.force_normal[shown], lw=0.8, color="tab:blue",
            label="λ along the normal, normal known (oracle)")
    ax.plot(s.time[shown], s.force_reference[shown], "k--", lw=0.8, label="λ̄")
    mark_circle_start(ax, s.circle_start)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force (N)")
    ax.set_title(f"force-feedback MPC, {tilt:+g}°, seed {seed}, PID on")
    ax.legend(loc="lower right", fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tilts", default="6,-6,5,-5", help="deg (default %(default)s)")
    parser.add_argument("--seeds", default="600-603", help="default %(default)s")
    parser.add_argument("--pid", choices=("on", "off", "both"), default="on")
    parser.add_argument("--figure", default=None,
                        help="also draw the first tilt's and seed's force traces to this PNG")
    args = parser.parse_args(argv)
    try:
        tilts, seeds = StudyConfig.parse_tilts(args.tilts), StudyConfig.parse_seeds(args.seeds)
    except ValueError as exc:
        parser.error(str(exc))
    pids = {"on": (True,), "off": (False,), "both": (True, False)}[args.pid]
    first: dict[bool, EpisodeResult] = {}
    for pid, tilt, seed, oracle in itertools.product(pids, tilts, seeds, (False, True)):
        line, result = run(tilt, seed, pid, oracle)
        print(json.dumps(line), flush=True)
        if (pid, tilt, seed) == (pids[0], tilts[0], seeds[0]):
            first[oracle] = result
    if args.figure is not None:
        figure = force_figure(first[False].series, first[True].series, tilts[0], seeds[0])
        figure.savefig(args.figure, dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
