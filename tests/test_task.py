"""The task options of the hardware experiments: force profiles, hold-still, ``task=``."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.envs.plant_config import SIM_DT
from fbmpc_gym.envs.task import FORCE_PROFILES, Phase, PolishingTask

DT = 0.002
TIMES = np.arange(0, 5001) * DT


def _sampled(task: PolishingTask) -> np.ndarray:
    return task.references(TIMES)[1]


def test_default_profile_is_the_old_constant() -> None:
    task = PolishingTask()
    assert task.force_profile == "constant" and not task.hold_still
    force = _sampled(task)
    after = TIMES >= task.force_ramp_end
    assert np.all(force[after] == 50.0)
    assert force[TIMES < task.approach_end].max() == 0.0


def test_square_wave_edges_at_the_right_instants() -> None:
    task = PolishingTask(force_profile="square", force_amplitude=10.0, force_period=0.8)
    force = _sampled(task)
    after = TIMES >= task.force_ramp_end
    assert set(np.unique(force[after]).tolist()) == {40.0, 60.0}
    # the first half period is high
    assert force[np.searchsorted(TIMES, 2.0)] == 60.0 and force[np.searchsorted(TIMES, 2.39)] == 60.0
    assert force[np.searchsorted(TIMES, 2.41)] == 40.0
    changes = np.flatnonzero(np.diff(force[after]) != 0) + 1
    edges = TIMES[after][changes]
    expected = 2.0 + 0.4 * np.arange(1, len(edges) + 1)
    assert len(edges) == 20  # an edge every half period, the last at 10 s
    # each edge exactly at the sample of its instant
    np.testing.assert_allclose(edges, expected, atol=1e-9)
    assert np.all(np.diff(force[after][changes - 1] < force[after][changes]))  # alternating


def test_sine_amplitude_period_and_offset() -> None:
    task = PolishingTask(force_profile="sine", force_amplitude=7.5, force_period=0.5,
                         force_target=30.0)
    t = TIMES[TIMES >= 2.0]
    force = task.references(t)[1]
    assert force.max() == pytest.approx(37.5, abs=1e-3) and force.min() == pytest.approx(22.5, abs=1e-3)
    assert force.mean() == pytest.approx(30.0, abs=0.01)
    # the period from the spectrum: 2 Hz
    spectrum = np.abs(np.fft.rfft(force - force.mean()))
    freq = np.fft.rfftfreq(len(force), DT)
    assert freq[np.argmax(spectrum)] == pytest.approx(2.0, abs=0.2)
    # starts at the offset, rising
    assert force[0] == pytest.approx(30.0) and force[1] > force[0]
    assert task.force_reference(2.125) == pytest.approx(37.5)  # quarter period


def test_ramp_rises_by_amplitude_per_period() -> None:
    task = PolishingTask(force_profile="ramp", force_amplitude=4.0, force_period=2.0,
                         force_target=20.0)
    assert task.force_reference(2.0) == 20.0
    assert task.force_reference(4.0) == pytest.approx(24.0)
    assert task.force_reference(10.0) == pytest.approx(36.0)
    falling = PolishingTask(force_profile="ramp", force_amplitude=-5.0, force_period=1.0)
    assert falling.force_reference(10.0) == pytest.approx(10.0)


@pytest.mark.parametrize("profile", FORCE_PROFILES)
def test_vectorised_profiles_match_scalar_ones(profile: str) -> None:
    task = PolishingTask(force_profile=profile, force_amplitude=3.0, force_period=0.7,
                         hold_still=profile == "sine")
    times = np.arange(0, 25000) * SIM_DT
    p, f, phase = task.references(times)
    assert f.tobytes() == np.array([task.force_reference(t) for t in times.tolist()]).tobytes()
    assert p.tobytes() == np.array([task.position_reference(t) for t in times.tolist()]).tobytes()


def test_hold_still_reference_is_constant() -> None:
    task = PolishingTask(hold_still=True, force_profile="square", force_amplitude=5.0)
    p, _, phase = task.references(TIMES)
    assert np.all(p == task.contact_target)
    assert task.phase(5.0) == Phase.CIRCLE  # the metrics window still starts at circle_start
    assert np.all(task.velocity_reference(6.0) == 0.0)
    moving = PolishingTask().references(TIMES)[0]
    assert np.ptp(moving[:, 0]) == pytest.approx(0.14)


@pytest.mark.parametrize("kwargs, message", [
    (dict(force_profile="triangle"), "force_profile must be one of ('constant', 'ramp', 'square', 'sine')"),
    (dict(force_profile="square", force_amplitude=60.0), "force_amplitude must lie in [0, force_target]"),
    (dict(force_profile="sine", force_amplitude=-1.0), "force_amplitude must lie in [0, force_target]"),
    (dict(force_profile="ramp", force_amplitude=-10.0), "force reference >= 0 until duration"),
    (dict(force_period=0.0), "force_period must be a finite number > 0"),
    (dict(force_amplitude=float("nan")), "force_amplitude must be a finite number"),
    (dict(hold_still=1), "hold_still must be a bool"),
])
def test_bad_task_values_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises((TypeError, ValueError)) as err:
        PolishingTask(**kwargs)
    assert message in str(err.value)


def test_env_takes_a_task_or_a_dict() -> None:
    env = gym.make(fbmpc_gym.ENV_ID, task={"hold_still": True, "force_profile": "sine",
                                           "force_amplitude": 5.0}).unwrapped
    assert env.task == PolishingTask(hold_still=True, force_profile="sine", force_amplitude=5.0)
    task = PolishingTask(circle_angular_speed=6.0)
    assert gym.make(fbmpc_gym.ENV_ID, task=task).unwrapped.task is task
    assert gym.make(fbmpc_gym.ENV_ID).unwrapped.task == PolishingTask()
    with pytest.raises(TypeError, match=r"task has unknown fields \['radius'\]"):
        gym.make(fbmpc_gym.ENV_ID, task={"radius": 0.1})
    with pytest.raises(TypeError, match="task must be a PolishingTask or a dict of its fields, got str"):
        gym.make(fbmpc_gym.ENV_ID, task="fast")
    with pytest.raises(ValueError, match=r"task.table_point must be the scene's \(0.65, 0.0, 0.01\)"):
        gym.make(fbmpc_gym.ENV_ID, task=PolishingTask(table_point=(0.5, 0.0, 0.01)))


def test_env_observes_the_task_references_and_truncates_at_its_duration() -> None:
    task = PolishingTask(reach_end=0.02, approach_end=0.04, force_ramp_end=0.05,
                         circle_start=0.06, duration=0.1, force_profile="square",
                         force_amplitude=10.0, force_period=0.02, hold_still=True)
    env = gym.make(fbmpc_gym.ENV_ID, task=task, tilt_deg=0.0)
    obs, _ = env.reset(seed=0)
    hold = env.unwrapped._plant.tau_init.copy()
    truncated, steps, refs = False, 0, []
    while not truncated:
        obs, _, terminated, truncated, info = env.step(hold)
        assert not terminated
        steps += 1
        refs.append(obs["force_ref"][0])
        np.testing.assert_array_equal(obs["p_ref"], task.contact_target)
    assert steps == 50 and info["time"] == pytest.approx(0.1)
    t = np.arange(1, 51) * DT
    np.testing.assert_array_equal(refs, task.references(t)[1])
    assert max(refs) == 60.0 and min(refs[30:]) == 40.0


# --------------------------------------------------------------------------- non-finite fields
_NUMBER_FIELDS = ("reach_end", "approach_end", "circle_start", "duration", "force_ramp_end",
                  "force_initial", "force_target", "circle_radius", "circle_angular_speed",
                  "tip_radius", "force_amplitude", "force_period")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("field", _NUMBER_FIELDS)
def test_task_rejects_a_non_finite_field_by_name(field, value) -> None:
    """A NaN passes every ordering check (nan < x is False): each field is checked finite."""
    with pytest.raises(ValueError, match=rf"^{field} must be a finite number"):
        PolishingTask(**{field: value})


@pytest.mark.parametrize("field", ["circle_radius", "circle_angular_speed", "force_target",
                                   "force_initial", "duration"])
def test_env_task_dict_with_nan_names_the_field(field) -> None:
    with pytest.raises(ValueError, match=rf"{field} must be a finite number"):
        gym.make(fbmpc_gym.ENV_ID, task={field: float("nan")})


def test_task_table_point_must_be_three_finite_numbers() -> None:
    with pytest.raises(ValueError, match=r"^table_point\[2\] must be a finite number"):
        PolishingTask(table_point=(0.0, 0.0, float("nan")))
    with pytest.raises(TypeError, match="^table_point must be 3 numbers"):
        PolishingTask(table_point=(0.0, 0.0))
