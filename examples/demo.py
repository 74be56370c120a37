"""A short episode of the polishing env with a gravity-compensation policy.

The policy sends τd = g(q̂) (Pinocchio, on the measured joints): it holds nothing but the arm's
weight, so the actuation bias (a, b), the joint friction and the tilt make the tool drift and
sag onto the table. The script prints what happened: contact force, position error, torque
tracking. Run: ``make demo`` (or ``.venv/bin/python examples/demo.py``).
"""

import gymnasium as gym
import numpy as np
import pinocchio as pin

import fbmpc_gym  # noqa: F401  (registers fbmpc_gym/IiwaPolishing-v0)

env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant="force", torque_pid=True)
robot = env.unwrapped.robot
model = robot.pinocchio_model()
data = model.createData()

obs, info = env.reset(seed=0)
print(f"tilt {info['tilt_deg']:+.2f} deg, a = {np.round(env.unwrapped.bias_a, 3)}, "
      f"b = {np.round(env.unwrapped.bias_b, 2)} N·m, {robot.nq} joints")
print(" time  phase  in contact  λn true  λ̂z meas  λ̄ ref  |e_t| (mm)  |τ̂-τd| (N·m)")
steps = int(3.0 / env.unwrapped.dt)
for k in range(steps):
    action = pin.computeGeneralizedGravity(model, data, obs["q"])
    obs, reward, terminated, truncated, info = env.step(action)
    if k % 250 == 249 or terminated:
        print(f"{info['time']:5.2f}  {info['phase']:5d}  {str(info['in_contact']):>10}  "
              f"{info['contact_force_normal']:7.2f}  {obs['force'][2]:8.2f}  "
              f"{obs['force_ref'][0]:6.1f}  "
              f"{1e3 * np.linalg.norm(info['tangential_position_error']):10.1f}  "
              f"{np.abs(info['applied_torque'] - info['desired_torque']).mean():12.3f}")
    if terminated or truncated:
        print("episode ended:", info["termination_reason"])
        break
env.close()
