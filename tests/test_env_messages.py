"""Errors of the env name the argument the caller passed, actions of a non-real dtype are
rejected, and the episode's tilt is a read-only public attribute."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401
from fbmpc_gym.envs import PolishingEnv

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


@pytest.mark.parametrize("kwargs, message", [
    ({"robot_variant": "x"}, r"^robot_variant must be one of \['drake', 'reference'\], got 'x'$"),
    ({"ocp_delay": -1.0}, r"^ocp_delay must be a finite number >= 0, got -1.0$"),
    ({"ocp_delay": 0.1}, r"^ocp_delay must be a multiple of 0.0005 s in \[0, 0.02\], got 0.1$"),
    ({"sensing_delay": 40}, r"^sensing_delay must be an int in \[0, 32\], got 40$"),
    ({"actuation_delay": 40}, r"^actuation_delay must be an int in \[0, 32\], got 40$"),
    ({"pid_kp": -1.0}, r"^pid_kp must be a finite number >= 0, got -1.0$"),
    ({"measurement_averaging": 9}, r"^measurement_averaging must be an int in \[1, 8\], got 9$"),
])
def test_constructor_errors_name_the_argument_once(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PolishingEnv(**kwargs)


@pytest.mark.parametrize("action, dtype", [
    (np.ones(6, dtype=bool), "bool"),
    ([True] * 6, "bool"),
    (np.full(6, 1 + 2j), "complex128"),
    ([1j] * 6, "complex128"),
    (["1"] * 6, "<U1"),
])
def test_actions_of_a_non_real_dtype_are_rejected(action, dtype):
    env = PolishingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"^action must hold real numbers \(desired joint torques, "
                                         rf"N·m\), got dtype {dtype}"):
        env.step(action)


@pytest.mark.parametrize("action", [np.zeros(6, dtype=np.float32), [0] * 6, np.zeros(6, dtype=np.int8)])
def test_integer_and_float32_actions_still_step(action):
    env = PolishingEnv()
    env.reset(seed=0)
    ref = PolishingEnv()
    ref.reset(seed=0)
    obs, *_ = env.step(action)
    expected, *_ = ref.step(np.zeros(6))
    for key in expected:
        np.testing.assert_array_equal(obs[key], expected[key])


def test_tilt_is_a_read_only_attribute_of_the_episode():
    env = gym.make(ENV_ID, tilt_deg=(-6.0, 6.0))
    assert env.unwrapped.tilt_deg == 0.0  # before the first reset: the untilted table
    _, info = env.reset(seed=3)
    drawn = env.unwrapped.tilt_deg
    assert isinstance(drawn, float) and -6.0 <= drawn <= 6.0 and drawn != 0.0
    assert drawn == info["tilt_deg"]
    env.reset(seed=3, options={"tilt_deg": 2.5})
    assert env.unwrapped.tilt_deg == 2.5
    with pytest.raises(AttributeError):
        env.unwrapped.tilt_deg = 1.0
    assert "deg" in type(env.unwrapped).tilt_deg.__doc__


@pytest.mark.parametrize("kwargs, error, message", [
    ({"contact_stiffness": "1e4"}, TypeError,
     r"^contact_stiffness must be a real number > 0.0, got str '1e4'$"),
    ({"contact_damping": [1, 2]}, TypeError,
     r"^contact_damping must be a real number > 0.0, got list \[1, 2\]$"),
    ({"contact_friction": "x"}, TypeError, r"^contact_friction must be a real number in \[0.0, 2.0\]"),
    ({"contact_damping": float("nan")}, ValueError, r"^contact_damping must be a finite number > 0.0, got nan$"),
])
def test_contact_arguments_of_the_wrong_type_are_named(kwargs, error, message):
    """Not "contact_ufunc 'isfinite' not supported" or "contact_The truth value ..."."""
    with pytest.raises(error, match=message):
        PolishingEnv(**kwargs)


@pytest.mark.parametrize("options", [[1], "tilt_deg", 4.0])
def test_reset_options_that_are_not_a_dict_are_a_type_error(options):
    env = PolishingEnv()
    with pytest.raises(TypeError, match=r"^options must be a dict with keys among 'tilt_deg', "
                                        rf"'bias_a', 'bias_b', 'noise_seed', or None; got {type(options).__name__}"):
        env.reset(options=options)


def test_step_before_reset_says_to_call_reset():
    env = PolishingEnv()
    with pytest.raises(RuntimeError, match=r"^step\(\) was called before reset\(\): call env.reset\(\) "
                                           r"first"):
        env.step(np.zeros(env.action_space.shape))
