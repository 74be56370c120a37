"""Shared fixtures of the agents' tests."""

import pytest

from fbmpc_gym.agents.symbolic import SymbolicRobot
from fbmpc_gym.robot import load_robot


@pytest.fixture(scope="module")
def robot():
    """(Pinocchio model, SymbolicRobot) of the default 6-joint iiwa, contact frame."""
    model = load_robot().pinocchio_model()
    return model, SymbolicRobot(model, "contact")
