"""Simulation side: scene, task, the plant and its configs, and the polishing environment."""

from fbmpc_gym.envs.disturbances import Push, random_pushes
from fbmpc_gym.envs.plant_config import (
    PRESETS,
    ActuationConfig,
    SensingConfig,
    TorqueControlConfig,
)
from fbmpc_gym.envs.polishing_env import STATE_VARIANTS, IiwaPolishingEnv, PolishingEnv
from fbmpc_gym.envs.scene import CONTACT_MODELS, ContactParams
from fbmpc_gym.envs.task import Phase, PolishingTask

__all__ = [
    "ActuationConfig",
    "CONTACT_MODELS",
    "ContactParams",
    "IiwaPolishingEnv",
    "PolishingEnv",
    "PRESETS",
    "Phase",
    "PolishingTask",
    "Push",
    "STATE_VARIANTS",
    "SensingConfig",
    "TorqueControlConfig",
    "random_pushes",
]
