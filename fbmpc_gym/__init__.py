"""fbmpc-gym: force-feedback MPC versus RL on a MuJoCo KUKA iiwa polishing task."""

__version__ = "0.1.0"
