"""Shared fixtures of the agents' tests."""

import pytest

from fbmpc_gym.agents.symbolic import SymbolicRobot
from fbmpc_gym.robots.iiwa import load_iiwa


@pytest.fixture(scope="module")
def robot():
    """(Pinocchio model, SymbolicRobot) of the default 6-joint iiwa, contact frame."""
    model = load_iiwa().pinocchio_model()
    return model, SymbolicRobot(model, "contact")
