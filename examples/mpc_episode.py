"""Minimal closed loop: the polishing env and a force-feedback MPC, a few seconds, top to bottom.

Run: ``.venv/bin/python examples/mpc_episode.py [--duration 4]`` (seconds simulated; also read
from ``FBMPC_EXAMPLE_DURATION``). The first run compiles the MPC's C code (cached on disk).
The episode: reach (0-0.5 s), approach (0.5-1 s), force ramp to 40 N (1-2 s), hold, then the
circle from 3 s. Printed: the true normal force λ against its reference λ̄ and their error.
"""

import argparse
import os

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers fbmpc_gym/IiwaPolishing-v1)
from fbmpc_gym.agents import ForceFeedbackMPC

parser = argparse.ArgumentParser(description="force-feedback MPC closed loop")
parser.add_argument("--duration", type=float, default=float(os.environ.get("FBMPC_EXAMPLE_DURATION", 4.0)),
                    help="simulated seconds (default 4)")
args = parser.parse_args()

# The env: the force-feedback state variant (the observation carries the measured force), torque PID on.
env = gym.make("fbmpc_gym/IiwaPolishing-v1", state_variant="force", torque_pid=True)
# The MPC reads robot, task, control period and torque limits from the env.
mpc = ForceFeedbackMPC(env)
obs, info = env.reset(seed=0, options={"tilt_deg": 4.0})
mpc.reset()

approach_end = env.unwrapped.task.approach_end  # s: the force reference starts here
errors = []  # |λ - λ̄| over the contact phases, N
print(" time  λ true (N)  λ̄ ref (N)  error (N)  SQP iters")
for k in range(round(args.duration / env.unwrapped.dt)):
    tau, _ = mpc.predict(obs)  # desired joint torques, N·m
    obs, reward, terminated, truncated, info = env.step(tau)
    if info["time"] >= approach_end:
        errors.append(abs(info["force_error"]))
    if k % 250 == 249:
        print(f"{info['time']:5.2f}  {info['contact_force_normal']:10.2f}  "
              f"{info['contact_force_normal'] - info['force_error']:9.2f}  {info['force_error']:+9.2f}  "
              f"{mpc.solver_stats.iterations:9d}")
    if terminated or truncated:
        print(f"episode ended at t = {info['time']:.3f} s: {info['termination_reason']}")
        break
env.close()

print(f"solves: {mpc.solve_count}, failed: {mpc.failure_count}")
if errors:
    print(f"mean |force error| after t = {approach_end:g} s: {np.mean(errors):.3f} N "
          f"over {len(errors)} steps")
else:
    print(f"mean |force error|: none (the episode ended before t = {approach_end:g} s)")
