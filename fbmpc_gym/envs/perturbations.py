"""Deprecated: the plant's configs moved to :mod:`fbmpc_gym.envs.plant_config` and the plant
itself to :mod:`fbmpc_gym.envs.plant`."""

from __future__ import annotations

import warnings
from typing import Any

from fbmpc_gym.envs import plant, plant_config


def __getattr__(name: str) -> Any:
    for module in (plant_config, plant):
        if hasattr(module, name):
            warnings.warn(f"fbmpc_gym.envs.perturbations.{name} moved to {module.__name__}.{name}",
                          DeprecationWarning, stacklevel=2)
            return getattr(module, name)
    raise AttributeError(f"module 'fbmpc_gym.envs.perturbations' has no attribute {name!r}")
