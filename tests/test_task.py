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


# --------------------------------------------------------------------------- by hand
@pytest.mark.parametrize("t, phase", [
    (0.0, Phase.REACH), (0.4999, Phase.REACH), (0.5, Phase.APPROACH), (0.9999, Phase.APPROACH),
    (1.0, Phase.CONTACT), (2.9999, Phase.CONTACT), (3.0, Phase.CIRCLE), (10.0, Phase.CIRCLE),
])
def test_phase_boundaries_belong_to_the_next_phase(t, phase):
    task = PolishingTask()
    assert task.phase(t) is phase
    assert task.references(np.array([t, t]))[2].tolist() == [int(phase)] * 2
    assert task.in_contact_phase(t) == (t >= 1.0)


def test_references_at_the_phase_edges_by_hand():
    task = PolishingTask(table_point=(0.3, 0.0, 0.1), tip_radius=0.01, circle_radius=0.1)
    target = np.array([0.3, 0.0, 0.11])
    assert task.force_reference(0.9999) == 0.0 and task.force_reference(1.0) == 5.0  # the ramp's start
    assert task.force_reference(1.5) == pytest.approx(27.5) and task.force_reference(2.0) == 50.0
    # from 3.0 s on the circle's formula, center − r (0.30000000000000004 in x), the same
    # doubles in the scalar and the vectorised references; before it the target itself
    on_circle = (task.circle_center - [0.1, 0.0, 0.0]).tolist()
    assert on_circle[0] == 0.30000000000000004
    assert task.position_reference(3.0).tolist() == on_circle
    assert task.references(np.array([3.0, 3.0]))[0].tolist() == [on_circle] * 2
    assert task.position_reference(2.9999).tolist() == target.tolist()
    np.testing.assert_array_equal(task.velocity_reference(3.0 - 1e-9), np.zeros(3))
    # a quarter turn (3 rad/s): at π/6 s after the start, angle π/2
    t = 3.0 + np.pi / 6
    np.testing.assert_allclose(task.position_reference(t), target + [0.1, -0.1, 0.0], atol=1e-15)
    np.testing.assert_allclose(task.velocity_reference(t), [0.3, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(task.velocity_reference(3.0), [0.0, -0.3, 0.0], atol=1e-15)
    h = 1e-6  # the velocity is the derivative of the position
    for s in (3.2, 5.0, 8.7):
        fd = (task.position_reference(s + h) - task.position_reference(s - h)) / (2 * h)
        np.testing.assert_allclose(task.velocity_reference(s), fd, atol=1e-8)
    still = dataclasses.replace(task, hold_still=True)
    np.testing.assert_array_equal(still.velocity_reference(t), np.zeros(3))
    assert task.velocity_reference(2.0).shape == (3,) and not task.velocity_reference(2.0).any()


def test_phase_times_may_be_equal_but_not_decreasing():
    PolishingTask(reach_end=1.0, approach_end=1.0, force_ramp_end=1.0)  # no approach phase
    PolishingTask(circle_start=10.0, duration=10.0, force_ramp_end=10.0)  # no circle
    PolishingTask(force_ramp_end=3.0)  # the ramp ends at the circle's start
    with pytest.raises(ValueError, match=r"^phase times must satisfy 0 <= reach_end <= approach_end "
                                         r"<= circle_start <= duration, got \(0\.8, 0\.6, 3\.0, 10\.0\)$"):
        PolishingTask(reach_end=0.8, approach_end=0.6)
    with pytest.raises(ValueError, match=r"^force_ramp_end must lie in \[approach_end, circle_start\] = "
                                         r"\[1\.0, 3\.0\], got 3\.5$"):
        PolishingTask(force_ramp_end=3.5)
    with pytest.raises(ValueError, match=r"got 0\.9$"):
        PolishingTask(force_ramp_end=0.9)


@pytest.mark.parametrize("field", ["reach_end", "approach_end", "circle_start", "duration",
                                   "force_ramp_end", "tip_radius", "circle_radius", "force_initial",
                                   "force_target"])
def test_negative_values_are_refused_by_name(field):
    with pytest.raises(ValueError, match=rf"^{field} must be a finite number >= 0.0, got -0.5$"):
        PolishingTask(**{field: -0.5})


def test_profile_amplitude_bounds_by_hand():
    PolishingTask(force_profile="square", force_amplitude=0.0)
    PolishingTask(force_profile="sine", force_amplitude=0.5)
    PolishingTask(force_profile="square", force_amplitude=50.0)  # = force_target: down to 0 N
    with pytest.raises(ValueError, match=r"^force_amplitude must lie in \[0, force_target\] = \[0, 50.0\] N "
                                         r"for the 'sine' profile, got 50.5$"):
        PolishingTask(force_profile="sine", force_amplitude=50.5)
    # a falling ramp may reach 0 N at the episode's end, not below: 50 N − 8 s · 6.25 N/s = 0
    PolishingTask(force_profile="ramp", force_amplitude=-6.25)
    PolishingTask(force_profile="ramp", force_amplitude=-6.2)  # 0.4 N at 10 s
    PolishingTask(force_profile="ramp", force_amplitude=-12.5, force_period=2.0)  # per 2 s
    with pytest.raises(ValueError, match=r"^force_amplitude of the 'ramp' profile must keep the force "
                                         r"reference >= 0 until duration = 10.0 s: >= -6.25 N per "
                                         r"period, got -6.3$"):
        PolishingTask(force_profile="ramp", force_amplitude=-6.3)
    with pytest.raises(ValueError, match=r">= -12.5 N per period, got -12.6$"):
        PolishingTask(force_profile="ramp", force_amplitude=-12.6, force_period=2.0)


class _ConstantForce(PolishingTask):
    def force_reference(self, t: float) -> float:
        return 7.0


class _LatePhases(PolishingTask):
    def phase(self, t: float) -> Phase:
        return Phase.REACH


class _StillPosition(PolishingTask):
    def position_reference(self, t: float) -> np.ndarray:
        return np.array([1.0, 2.0, t])


def test_a_subclass_overriding_any_reference_gets_its_scalar_values():
    times = np.array([0.2, 1.5, 4.0])
    p_ref, force, phase = _ConstantForce().references(times)
    assert force.tolist() == [7.0] * 3 and p_ref.shape == (3, 3) and phase.tolist() == [0, 2, 3]
    assert _LatePhases().references(times)[2].tolist() == [0, 0, 0]
    assert _LatePhases().references(times)[2].dtype.kind == "i"
    p_ref, force, _ = _StillPosition().references(times)
    assert p_ref.tolist() == [[1.0, 2.0, 0.2], [1.0, 2.0, 1.5], [1.0, 2.0, 4.0]]
    assert force.tolist() == [0.0, 27.5, 50.0]
    one = _StillPosition().references(np.array([4.0]))
    assert one[0].shape == (1, 3) and one[1].shape == (1,)


def test_reference_at_memoises_a_block_of_the_next_instants():
    task = PolishingTask()
    first = task.reference_at(1500, SIM_DT)
    assert task.reference_at(1500, SIM_DT) is first  # a hit
    assert (1501, SIM_DT) in task._cache and (1499, SIM_DT) not in task._cache
    strided = PolishingTask()
    strided.reference_at(1500, SIM_DT, 4)
    assert (1504, SIM_DT) in strided._cache and (1501, SIM_DT) not in strided._cache
    t = 1500 * SIM_DT
    assert first == (t, *task.position_reference(t), task.force_reference(t), int(task.phase(t)))


def test_reference_cache_starts_over_when_full(monkeypatch):
    from fbmpc_gym.envs import task as task_module

    monkeypatch.setattr(task_module, "REFERENCE_CACHE_SIZE", 10)
    task = PolishingTask()
    task._cache.update({k: None for k in range(7)})
    assert len(task._cache_room(3)) == 7  # 7 + 3 = 10 fit
    assert len(task._cache_room(4)) == 0  # 11 do not: cleared
    task._cache.update({k: None for k in range(9)})
    assert len(task._cache_room(2)) == 0


def test_horizon_references_are_those_of_the_node_times():
    task = PolishingTask()
    refs = task.horizon(0.99, 0.005, 4)
    times = 0.99 + np.arange(4) * 0.005
    np.testing.assert_array_equal(refs.time, times)
    p_ref, force, phase = task.references(times)
    np.testing.assert_array_equal(refs.p_ref, p_ref)
    np.testing.assert_array_equal(refs.force_ref, force)
    np.testing.assert_array_equal(refs.phase, phase)
    assert refs.contact_active.tolist() == [False, False, True, True]
    assert refs.contact_active.dtype == bool
    for array in refs:
        assert not array.flags.writeable
    assert task.horizon(0.99, 0.005, 4) is refs and task.horizon(0.99, 0.005, 5) is not refs
    assert ("horizon", 0.99, 0.005, 4) in task._cache


def test_task_pickles_without_its_cache():
    import pickle  # noqa: PLC0415

    task = PolishingTask(circle_radius=0.05)
    task.reference_at(10, SIM_DT)
    assert "_cache" not in task.__getstate__() and task._cache
    copy = pickle.loads(pickle.dumps(task))
    assert copy == task and copy._cache == {} and task._cache
    assert copy.reference_at(10, SIM_DT) == task.reference_at(10, SIM_DT)
    assert copy.circle_radius == 0.05


def test_force_ramp_over_a_half_second_and_its_bound_with_a_short_tail():
    task = PolishingTask(force_ramp_end=1.5, force_initial=10.0, force_target=30.0)
    assert task.force_reference(1.25) == pytest.approx(20.0)  # half way through a 0.5 s ramp
    assert task.references(np.array([1.125, 1.25]))[1].tolist() == pytest.approx([15.0, 20.0])
    # 0.5 s after the ramp: at most −60 N per 1 s period keeps 30 N above 0
    with pytest.raises(ValueError, match=r">= -60 N per period, got -61.0$"):
        PolishingTask(force_profile="ramp", force_amplitude=-61.0, force_target=30.0,
                      force_ramp_end=2.5, circle_start=2.5, duration=3.0)


def test_float32_times_give_the_references_of_their_float64_values():
    task = PolishingTask()
    times = np.linspace(0.0, 10.0, 2001).astype(np.float32)
    for ours, theirs in zip(task.references(times), task.references(times.astype(np.float64))):
        np.testing.assert_array_equal(ours, theirs)


def test_horizon_takes_one_cache_entry(monkeypatch):
    from fbmpc_gym.envs import task as task_module

    monkeypatch.setattr(task_module, "REFERENCE_CACHE_SIZE", 10)
    task = PolishingTask()
    task._cache.update({k: None for k in range(9)})
    task.horizon(1.0, 0.005, 3)
    assert len(task._cache) == 10  # 9 + 1 fit: nothing cleared
