"""Controllers: symbolic dynamics, the OCP and its solver, the three MPC agents, baselines.

The agents are imported lazily: building them pulls in CasADi code generation, which the
simulation side never needs.
"""

from __future__ import annotations

import importlib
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
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fbmpc_gym.agents' has no attribute {name!r}")
