"""Controllers: symbolic dynamics, the OCP and its solver, the three MPC agents, baselines and
the loading of trained RL policies.

The agents are imported lazily: building them pulls in CasADi code generation, which the
simulation side never needs.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any

_LAZY = {
    "ClassicalMPC": "fbmpc_gym.agents.mpc",
    "TorqueFeedbackMPC": "fbmpc_gym.agents.mpc",
    "ForceFeedbackMPC": "fbmpc_gym.agents.mpc",
    "MPCAgent": "fbmpc_gym.agents.mpc",
    "ClassicalWeights": "fbmpc_gym.agents.mpc",
    "TorqueFeedbackWeights": "fbmpc_gym.agents.mpc",
    "ForceFeedbackWeights": "fbmpc_gym.agents.mpc",
    "GaussNewtonSQP": "fbmpc_gym.agents.solver",
    "SQPOptions": "fbmpc_gym.agents.solver",
    "SolverStats": "fbmpc_gym.agents.solver",
    "OptimalControlProblem": "fbmpc_gym.agents.ocp",
    "SymbolicRobot": "fbmpc_gym.agents.symbolic",
    # Baselines: the impedance controller, the hold policy, RL wrappers and SB3 loading.
    "ImpedanceController": "fbmpc_gym.agents.baselines",
    "ImpedanceGains": "fbmpc_gym.agents.baselines",
    "JointPDPolicy": "fbmpc_gym.agents.baselines",
    "WrapperConfig": "fbmpc_gym.agents.wrappers",
    "wrap_env": "fbmpc_gym.agents.wrappers",
    "load_policy": "fbmpc_gym.agents.rl",
    "SB3Policy": "fbmpc_gym.agents.rl",
}
_MOVED = {"TrainConfig": "fbmpc_gym.training", "train": "fbmpc_gym.training"}
"""Names that moved to the training room above the agents (deprecated here)."""

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _MOVED:
        warnings.warn(f"fbmpc_gym.agents.{name} moved to {_MOVED[name]}.{name}",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'fbmpc_gym.agents' has no attribute {name!r}")
