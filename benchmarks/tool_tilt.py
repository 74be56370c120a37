"""How far the tool's axis leans from vertical during one run: the impedance baseline's UR3
failures without the PID are a tool that tips over (docs/tuning.md, section 18).

Steps one episode of a controller, paper preset, and prints every 0.1 s the angle between the
F/T sensor's z axis and world z (deg) and the normal force (N), then how the run ended::

    python benchmarks/tool_tilt.py [--controller impedance] [--robot ur3] [--tilt 2.5]
        [--seed 162] [--pid off] [--rotational-stiffness 33.8]

``--rotational-stiffness`` sets the impedance baseline's orientation gain (N·m/rad; default
its shipped gains).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import gymnasium as gym
import numpy as np

import fbmpc_gym
from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.evaluation.registry import resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig
from fbmpc_gym.robots import robot_choices

PRINT_EVERY_S = 0.1


def tool_axis_angle_deg(sensor_rotation: np.ndarray) -> float:
    """The angle (deg) between a frame's z axis, the third column of its world rotation
    matrix (3, 3), and world z, whichever way the axis points."""
    return float(np.degrees(np.arccos(np.clip(abs(sensor_rotation[2, 2]), 0.0, 1.0))))


def run(controller: str, robot: str, tilt: float, seed: int, pid: bool,
        rotational_stiffness: float | None) -> None:
    spec = resolve_controller(controller)
    env = gym.make(fbmpc_gym.ENV_ID, **{"state_variant": spec.state_variant, "torque_pid": pid,
                                        "robot": robot, "preset": "paper", **dict(spec.env_kwargs)})
    kwargs = {}
    if rotational_stiffness is not None:
        kwargs["gains"] = dataclasses.replace(ImpedanceController.default_gains,
                                              rotational_stiffness=rotational_stiffness)
    policy = spec.configured(controller, agent_kwargs=kwargs).build(env)
    base = env.unwrapped
    every = int(round(PRINT_EVERY_S / base.dt))
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    obs, _ = env.reset(seed=seed, options={"tilt_deg": tilt})
    state, step, info = None, 0, {}
    ended = "the episode's end"
    while True:
        action, state = policy.predict(obs, state=state, episode_start=np.array([step == 0]),
                                       deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        step += 1
        if step % every == 0 or terminated or truncated:
            sensor = base.data.site_xmat[base.scene.ft_site].reshape(3, 3)
            print(f"t = {step * base.dt:5.2f} s: tool axis {tool_axis_angle_deg(sensor):5.1f}° "
                  f"off vertical, λ {info.get('contact_force_normal', float('nan')):6.1f} N")
        if terminated or truncated:
            if terminated:
                ended = f"terminated: {info.get('termination_reason', 'unknown')}"
            break
    print(f"ended at t = {step * base.dt:.3f} s, {ended}")
    env.close()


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
