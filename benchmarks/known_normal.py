"""What knowing the table's tilt would buy the force-feedback MPC, and what estimating it does.

Every controller takes λ̂ as the world-z part of the measured force, the tilt being unknown to
it (as in the paper). Here a wrapper gives the MPC, in that slot, the measured force along the
true table normal (``known``: read from the env, an oracle that no real controller has) or
along an estimated one (``estimated``: :class:`EstimatedNormal`, from measured signals only).
The MPC's model still moves along world z (cos 6° = 0.9945). The script runs the
force-feedback MPC as shipped (``unknown``) and with each wrapper on seeds that no table uses
(the study's steepest tilts and ±5°), paper preset, and prints one JSON line per run: E_λ
(along the normal, the study's metric), the circle-start error and the settle time (the time
after which |λ − λ̄| stays under 5 N)::

    python benchmarks/known_normal.py [--tilts 6,-6,5,-5] [--seeds 600-603] [--pid on]
        [--normals unknown,known,estimated] [--figure docs/figures/known_normal_force.png]

``--figure`` draws the first tilt's and seed's force along the normal for each of
``--normals``, beside the world-z force the shipped MPC regulates.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys

import gymnasium as gym
import numpy as np
import pinocchio as pin
from matplotlib.figure import Figure

import fbmpc_gym
from fbmpc_gym.agents.mpc import ForceFeedbackMPC
from fbmpc_gym.envs.scene import table_normal
from fbmpc_gym.envs.task import Phase
from fbmpc_gym.evaluation.episodes import EpisodeResult, EpisodeSeries, run_episode
from fbmpc_gym.evaluation.metrics import SETTLE_BAND_N
from fbmpc_gym.evaluation.plots import mark_circle_start, new_figure
from fbmpc_gym.evaluation.studies import StudyConfig
from fbmpc_gym.option_lists import parse_names


class KnownNormal(gym.ObservationWrapper):
    """Puts the measured force along the true table normal into ``force[2]`` (the oracle)."""

    def observation(self, observation):
        force = np.array(observation["force"], dtype=float)
        normal = table_normal(np.radians(self.env.unwrapped.tilt_deg))
        force[2] = force @ normal
        return {**observation, "force": force}


class EstimatedNormal(gym.ObservationWrapper):
    """Puts the measured force along an *estimated* table normal into ``force[2]``: what a
    controller could do, from measured signals only.

    In the circle phase, while λ̂_z exceeds ``contact_force_n``, the contact frame's position
    from the measured joint angles (forward kinematics of the controller's own model) is a
    sample of the plane z = a (x − x₀) + b (y − y₀) + c, (x₀, y₀) the first sample (before
    the circle, the foam's compression under the force ramp moves z, not the plane). A sample
    counts once the tool has slid ``spacing`` (m) from the last one that counted: standing
    still, the encoder noise moves x, y and z together and would fit a slope to it. The
    slopes' posterior mean under a zero-mean prior of std ``slope_std`` and a height noise of
    std ``height_noise_std`` (m) gives n̂ ∝ (−a, −b, 1); before any sample n̂ is world z.
    """

    def __init__(self, env: gym.Env, slope_std: float = 0.2, height_noise_std: float = 1e-3,
                 contact_force_n: float = 10.0, spacing: float = 2e-3) -> None:
        super().__init__(env)
        self.model = env.unwrapped.robot.pinocchio_model()
        self.data = self.model.createData()
        self.frame = self.model.getFrameId("contact")
        self.prior = np.diag([slope_std ** -2, slope_std ** -2, 1e-4])  # the height: no prior
        self.weight = height_noise_std ** -2
        self.contact_force_n = contact_force_n
        self.spacing = spacing
        self._clear()

    def _clear(self) -> None:
        self.information = self.prior.copy()
        self.moment = np.zeros(3)
        self.origin = None
        self.last = None
        self.normal = np.array([0.0, 0.0, 1.0])

    def reset(self, **kwargs):
        self._clear()
        return super().reset(**kwargs)

    def contact_position(self, q: np.ndarray) -> np.ndarray:
        """The contact frame's world position (m) at joint angles ``q``."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.frame].translation.copy()

    def observation(self, observation):
        force = np.array(observation["force"], dtype=float)
        if int(observation["phase"][0]) == Phase.CIRCLE and force[2] > self.contact_force_n:
            x, y, z = self.contact_position(np.asarray(observation["q"], float))
            if self.last is None or np.hypot(x - self.last[0], y - self.last[1]) >= self.spacing:
                self.last = (x, y)
                if self.origin is None:
                    self.origin = (x, y)
                phi = np.array([x - self.origin[0], y - self.origin[1], 1.0])
                self.information += self.weight * np.outer(phi, phi)
                self.moment += self.weight * z * phi
                a, b, _ = np.linalg.solve(self.information, self.moment)
                self.normal = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)
        force[2] = force @ self.normal
        return {**observation, "force": force}


KEYS = ("force_mae_n", "circle_start_error_n", "circle_settle_s")
"""The metrics each JSON line carries."""

NORMALS = {"unknown": None, "known": KnownNormal, "estimated": EstimatedNormal}
"""What the MPC's λ̂ slot holds: the world-z force (as shipped), the force along the true
normal (the oracle) or along the estimated one."""


def run(tilt: float, seed: int, pid: bool, normal: str) -> tuple[dict, EpisodeResult]:
    """One episode's JSON line and its result (``normal``: a key of :data:`NORMALS`)."""
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force", torque_pid=pid, preset="paper")
    if NORMALS[normal] is not None:
        env = NORMALS[normal](env)
    result = run_episode(env, ForceFeedbackMPC(env), seed=seed, options={"tilt_deg": tilt})
    env.close()
    metrics = result.metrics.as_dict() if result.metrics is not None else {}
    return {"tilt_deg": tilt, "seed": seed, "pid": pid, "normal": normal,
            "status": result.status, "reason": result.reason,
            **{k: metrics.get(k) for k in KEYS}}, result


_TRACES = {"unknown": ("tab:red", "λ along the normal, tilt unknown (as shipped)"),
           "estimated": ("tab:green", "λ along the normal, normal estimated"),
           "known": ("tab:blue", "λ along the normal, normal known (oracle)")}


def force_figure(runs: dict[str, EpisodeSeries], tilt: float, seed: int, pid: bool) -> Figure:
    """The force along the normal for each of ``runs`` (keys of :data:`NORMALS`, "unknown"
    among them), and the world-z part of the shipped run's contact force (the part the MPC
    regulates through λ̂_z), from 2.5 s on, with the settling band."""
    fig = new_figure(9.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    s = runs["unknown"]
    shown = s.time >= 2.5
    ax.fill_between(s.time[shown], s.force_reference[shown] - SETTLE_BAND_N,
                    s.force_reference[shown] + SETTLE_BAND_N, color="0.92", label="±5 N band")
    ax.plot(s.time[shown], s.force[shown, 2], lw=0.6, color="tab:gray",
            label="world-z contact force, tilt unknown (regulated)")
    for normal, (color, label) in _TRACES.items():
        if normal in runs:
            r = runs[normal]
            mine = r.time >= 2.5  # a run that ended early is shorter
            ax.plot(r.time[mine], r.force_normal[mine], lw=0.8, color=color, label=label)
    ax.plot(s.time[shown], s.force_reference[shown], "k--", lw=0.8, label="λ̄")
    mark_circle_start(ax, s.circle_start)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force (N)")
    ax.set_title(f"force-feedback MPC, {tilt:+g}°, seed {seed}, PID {'on' if pid else 'off'}")
    ax.legend(loc="lower right", fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tilts", default="6,-6,5,-5", help="deg (default %(default)s)")
    parser.add_argument("--seeds", default="600-603", help="default %(default)s")
    parser.add_argument("--pid", choices=("on", "off", "both"), default="on")
    parser.add_argument("--normals", default="unknown,known,estimated",
                        help=f"comma-separated, of {', '.join(NORMALS)} (default %(default)s)")
    parser.add_argument("--figure", default=None,
                        help="also draw the first tilt's and seed's force traces to this PNG")
    args = parser.parse_args(argv)
    try:
        tilts, seeds = StudyConfig.parse_tilts(args.tilts), StudyConfig.parse_seeds(args.seeds)
        normals = parse_names("--normals", args.normals, NORMALS)
    except ValueError as exc:
        parser.error(str(exc))
    if args.figure is not None and "unknown" not in normals:
        parser.error("--figure draws against the shipped run: --normals must hold unknown")
    if args.figure is not None and not os.path.isdir(os.path.dirname(os.path.abspath(args.figure))):
        parser.error(f"--figure: no directory {os.path.dirname(os.path.abspath(args.figure))!r}")
    pids = {"on": (True,), "off": (False,), "both": (True, False)}[args.pid]
    first: dict[str, EpisodeSeries] = {}
    for pid, tilt, seed, normal in itertools.product(pids, tilts, seeds, normals):
        line, result = run(tilt, seed, pid, normal)
        print(json.dumps(line), flush=True)
        if (pid, tilt, seed) == (pids[0], tilts[0], seeds[0]):
            first[normal] = result.series
    if args.figure is not None:
        force_figure(first, tilts[0], seeds[0], pids[0]).savefig(args.figure, dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
