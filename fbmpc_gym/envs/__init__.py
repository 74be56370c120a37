"""Simulation side: scene, task, perturbations and the polishing environment."""

from fbmpc_gym.envs.task import Phase, PolishingTask

__all__ = ["Phase", "PolishingTask"]
