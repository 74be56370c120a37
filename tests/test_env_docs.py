"""The plant parameters are documented from one source: the config dataclasses.

The parameter table of the environment page (``docs/environment.md``) is
:func:`parameter_table` (rewrite it with ``python tests/test_env_docs.py --write``); the env's Arguments table, its signature and its
keyword arguments are generated from the same fields, and the C struct of the plant loop
carries each parameter it reads under that same name.
"""

from __future__ import annotations

import dataclasses
import inspect
import pathlib
import re
import sys

import numpy as np
import pytest

from fbmpc_gym.envs import (
    ActuationConfig,
    PolishingEnv,
    SensingConfig,
    TorqueControlConfig,
)
from fbmpc_gym.envs.plant_config import PLANT_PARAMETERS, PRESETS, parameter_table

ENV_PAGE = pathlib.Path(__file__).parent.parent / "docs" / "environment.md"
BEGIN, END = "<!-- plant-parameters: begin -->\n", "\n<!-- plant-parameters: end -->"


def _page_table() -> str:
    text = ENV_PAGE.read_text()
    return text[text.index(BEGIN) + len(BEGIN) : text.index(END)]


def test_docs_table_is_the_generated_one() -> None:
    assert _page_table() == parameter_table(), (
        "docs/environment.md plant table out of date: run python tests/test_env_docs.py --write")


def test_docs_table_lists_every_field_with_both_presets() -> None:
    rows = [line for line in _page_table().splitlines()[2:]]
    names = [re.match(r"\| `(\w+)` \|", row).group(1) for row in rows]
    fields = [f.name for cls in (SensingConfig, ActuationConfig, TorqueControlConfig)
              for f in dataclasses.fields(cls)]
    assert names == fields == list(PLANT_PARAMETERS)
    row = dict(zip(names, rows))["ocp_delay"]
    assert row.startswith("| `ocp_delay` | `0.005` | `0.0` | δo")


def test_every_field_is_a_keyword_argument_of_the_env() -> None:
    params = inspect.signature(PolishingEnv.__init__).parameters
    for name in PLANT_PARAMETERS:
        assert params[name].kind is inspect.Parameter.KEYWORD_ONLY and params[name].default is None
    assert {"sensing", "actuation", "torque_control"} <= set(params)


def test_flat_arguments_override_the_config_objects() -> None:
    sensing = SensingConfig(q_noise_std=0.0, sensing_delay=3)
    env = PolishingEnv(sensing=sensing, sensing_delay=2, ocp_delay=0.002, torque_pid=False)
    assert env.sensing_config == SensingConfig(q_noise_std=0.0, sensing_delay=2)
    assert env.actuation_config == dataclasses.replace(PRESETS["paper"].actuation, ocp_delay=0.002)
    assert env.torque_control_config.torque_pid is False
    # a config object alone replaces the preset's
    env = PolishingEnv(preset="reference", actuation=ActuationConfig(actuation_delay=4))
    assert env.actuation_config.actuation_delay == 4 and env.actuation_config.ocp_delay == 0.005
    assert env.sensing_config == PRESETS["reference"].sensing


@pytest.mark.parametrize("kwargs, error, message", [
    ({"sensing": ActuationConfig()}, TypeError,
     r"^sensing must be a SensingConfig or None, got ActuationConfig$"),
    ({"ocp_dealy": 0.002}, TypeError, r"^unexpected keyword argument 'ocp_dealy' \(plant parameters"),
    ({"torque_pid": 1}, TypeError, r"^torque_pid must be a bool, got 1$"),
    ({"pid_period": 5}, ValueError, r"^pid_period must be an int in \[1, 4\], got 5$"),
    ({"actuation_noise_std": (0.1,) * 6}, ValueError,
     r"^actuation_noise_std must be a number or 7 numbers \(A1..A7\), got 6$"),
    ({"actuation_gain_range": (0.05, 1.0)}, ValueError,
     r"^actuation_gain_range must be a \(low, high\) pair with 0.1 <= low <= high <= 3.0"),
])
def test_bad_plant_arguments_name_the_parameter(kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        PolishingEnv(**kwargs)


def test_the_c_struct_reads_the_parameters_by_their_names() -> None:
    env = PolishingEnv(sensing_delay=3, measurement_averaging=2, actuation_delay=2,
                           ocp_delay=0.0035, pid_kp=0.3, pid_period=1, static_friction=0.25,
                           torque_noise_std=0.01, torque_ripple_amplitude=0.2,
                           torque_ripple_cycles_per_rad=300.0, torque_sensor_scale=1.1,
                           torque_sensor_bias=0.3)
    struct = env._plant._c_plant
    shared = {name for name, _ in struct._fields_} & set(PLANT_PARAMETERS)
    # every scalar the loop reads; the ranges and the noise stds are drawn in Python
    assert shared == {"sensing_delay", "measurement_averaging", "actuation_delay", "ocp_delay",
                      "torque_pid", "pid_kp", "pid_ki", "pid_kd", "pid_period",
                      "static_friction", "viscous_friction", "torque_noise_std",
                      "torque_ripple_amplitude", "torque_ripple_cycles_per_rad",
                      "torque_sensor_scale", "torque_sensor_bias"}
    configs = (env.sensing_config, env.actuation_config, env.torque_control_config)
    for name in shared:
        value = getattr(configs[list(PRESETS["paper"]._fields).index(PLANT_PARAMETERS[name])], name)
        assert getattr(struct, name) == value, name
    assert struct.measurement_delay == 3 and struct.sim_dt == env.sim_dt
    # a name the C struct lacks (a stale build against newer Python) is refused, not kept
    with pytest.raises(AttributeError, match="has no field 'no_such_field'"):
        struct.no_such_field = 1


def test_configs_describe_their_fields() -> None:
    assert "``ocp_delay`` = ``0.005``: δo" in ActuationConfig.__doc__
    assert all(f.metadata["doc"] for cls in (SensingConfig, ActuationConfig, TorqueControlConfig)
               for f in dataclasses.fields(cls))
    np.testing.assert_array_equal(ActuationConfig(actuation_noise_std=0.5).actuation_noise_for([0, 3]),
                                  [0.5, 0.5])


if __name__ == "__main__":
    if "--write" in sys.argv:
        text = ENV_PAGE.read_text()
        start, stop = text.index(BEGIN) + len(BEGIN), text.index(END)
        ENV_PAGE.write_text(text[:start] + parameter_table() + text[stop:])
        print(f"rewrote the plant table of {ENV_PAGE}")
    else:
        print(__doc__)
