"""How far the tool's axis leans from vertical during one run: the impedance baseline's UR3
failures without the PID are a tool that tips over (docs/tuning.md, section 18).

Runs one episode of a controller (``run_episode``), paper preset, and prints every 0.1 s the
angle between the F/T sensor's z axis and world z (deg) and the normal force (N), then how the
run ended::

    python benchmarks/tool_tilt.py [--controller impedance] [--robot ur3] [--tilt 2.5]
        [--seed 162] [--pid off] [--rotational-stiffness 33.8]

``--rotational-stiffness`` sets the impedance baseline's orientation gain (N·m/rad; default
its shipped gains).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.registry import make_study_env, resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig
from fbmpc_gym.robots import robot_choices

PRINT_EVERY_S = 0.1


def tool_axis_angle_deg(sensor_rotation: np.ndarray) -> float:
    """The angle (deg) between a frame's z axis, the third column of its world rotation
    matrix (3, 3), and world z, whichever way the axis points."""
    return float(np.degrees(np.arccos(np.clip(abs(sensor_rotation[2, 2]), 0.0, 1.0))))


def run(controller: str, robot: str, tilt: float, seed: int, pid: bool,
        rotational_stiffness: float | None) -> None:
    kwargs = {}
    if rotational_stiffness is not None:
        kwargs["gains"] = dataclasses.replace(ImpedanceController.default_gains,
                                              rotational_stiffness=rotational_stiffness)
    spec = resolve_controller(controller).configured(controller, env_kwargs={"robot": robot},
                                                     agent_kwargs=kwargs)
    env = make_study_env(spec, pid, "paper")
    base = env.unwrapped
    every = int(round(PRINT_EVERY_S / base.dt))

    def show(_env, step: int, _obs, info) -> None:
        if (step + 1) % every == 0:
            sensor = base.data.site_xmat[base.scene.ft_site].reshape(3, 3)
            print(f"t = {info['time']:5.2f} s: tool axis {tool_axis_angle_deg(sensor):5.1f}° off "
                  f"vertical, λ {info.get('contact_force_normal', float('nan')):6.1f} N")

    result = run_episode(env, spec.build(env), seed=seed, options={"tilt_deg": tilt},
                         step_callback=show)
    env.close()
    print(f"ended at t = {result.series.time[-1]:.3f} s: {result.reason or 'the episode ran to its end'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="impedance")
    parser.add_argument("--robot", default="ur3", choices=robot_choices())
    parser.add_argument("--tilt", default="2.5", help="deg (default %(default)s)")
    parser.add_argument("--seed", type=int, default=162)
    parser.add_argument("--pid", choices=("on", "off"), default="off")
    parser.add_argument("--rotational-stiffness", type=float, default=None,
                        help="the impedance baseline's orientation gain, N·m/rad, > 0")
    args = parser.parse_args(argv)
    try:
        tilts = StudyConfig.parse_tilts(args.tilt, "--tilt")
    except ValueError as exc:
        parser.error(str(exc))
    try:
        resolve_controller(args.controller)
    except (ValueError, KeyError) as exc:
        parser.error(f"--controller: {exc}")
    if len(tilts) != 1:
        parser.error(f"--tilt must be one angle, got {args.tilt!r}")
    (tilt,) = tilts
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    stiffness = args.rotational_stiffness
    if stiffness is not None and not (np.isfinite(stiffness) and stiffness > 0):
        parser.error(f"--rotational-stiffness must be a finite number > 0, got {stiffness}")
    if stiffness is not None and args.controller != "impedance":
        parser.error("--rotational-stiffness is the impedance baseline's gain: "
                     "use --controller impedance")
    run(args.controller, args.robot, tilt, args.seed, args.pid == "on", stiffness)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
