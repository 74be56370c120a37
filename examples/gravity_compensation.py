"""A short episode of the polishing env with a gravity-compensation policy (a smoke test of the env).

The policy sends τd = g(q̂) (Pinocchio, on the measured joints): it holds nothing but the arm's
weight, so the actuation bias (a, b), the joint friction and the tilt make the tool drift and
sag onto the table. The script prints what happened: contact force, position error, torque
tracking. Run: ``.venv/bin/python examples/gravity_compensation.py [--duration 3]`` (seconds
simulated; also read from ``FBMPC_EXAMPLE_DURATION``).
"""

import argparse
import os

import gymnasium as gym
import numpy as np
import pinocchio as pin

import fbmpc_gym  # noqa: F401  (registers fbmpc_gym/IiwaPolishing-v1)

parser = argparse.ArgumentParser(description="gravity compensation in the polishing env")
parser.add_argument("--duration", type=float, default=float(os.environ.get("FBMPC_EXAMPLE_DURATION", 3.0)),
                    help="simulated seconds (default 3)")
args = parser.parse_args()

env = gym.make("fbmpc_gym/IiwaPolishing-v1", state_variant="force", torque_pid=True)
robot = env.unwrapped.robot
model = robot.pinocchio_model()
data = model.createData()

obs, info = env.reset(seed=0)
print(f"tilt {info['tilt_deg']:+.2f} deg, a = {np.round(env.unwrapped.bias_a, 3)}, "
      f"b = {np.round(env.unwrapped.bias_b, 2)} N·m, {robot.nq} joints")
print(" time  phase  in contact  λn true  λ̂z meas  λ̄ ref  |e_t| (mm)  |τ̂-τd| (N·m)")
steps = max(1, round(args.duration / env.unwrapped.dt))
torque_errors = []
for k in range(steps):
    action = pin.computeGeneralizedGravity(model, data, obs["q"])
    obs, reward, terminated, truncated, info = env.step(action)
    torque_errors.append(np.abs(info["applied_torque"] - info["desired_torque"]).mean())
    if k % 250 == 249 or k == steps - 1 or terminated:
        print(f"{info['time']:5.2f}  {info['phase']:5d}  {str(info['in_contact']):>10}  "
              f"{info['contact_force_normal']:7.2f}  {obs['force'][2]:8.2f}  "
              f"{obs['force_ref'][0]:6.1f}  "
              f"{1e3 * np.linalg.norm(info['tangential_position_error']):10.1f}  "
              f"{torque_errors[-1]:12.3f}")
    if terminated or truncated:
        print("episode ended:", info["termination_reason"])
        break
env.close()
print(f"mean |τ̂ - τd| over {len(torque_errors)} steps: {np.mean(torque_errors):.3f} N·m")
