"""One step's ground truth, references and reward terms come back as one value, and the
reference cache lives on the task (shared by every env and agent that holds it)."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from fbmpc_gym.envs import PolishingEnv, PolishingTask
from fbmpc_gym.envs.polishing_env import CYCLES_PER_STEP, GroundTruth
from fbmpc_gym.envs.task import REFERENCE_BLOCK, Reference, References


def test_ground_truth_is_one_value_with_the_step_terms() -> None:
    env = PolishingEnv(tilt_deg=2.0)
    env.reset(seed=0)
    hold = np.array(env._plant.tau_init)
    for _ in range(600):
        _, reward, _, _, info = env.step(hold)
    ref = env._reference()
    truth = env._ground_truth(ref, 0, env._evaluate(ref))  # the same state again: same numbers
    assert isinstance(truth, GroundTruth) and isinstance(truth.reference, Reference)
    assert truth.reward_position == info["reward_position"]
    assert truth.reward_ctrl == info["reward_ctrl"]
    assert truth.reference.time == info["time"] == pytest.approx(1.2)
    assert truth.reference.force_ref == pytest.approx(info["contact_force_normal"] - info["force_error"])
    for key, value in truth.info.items():
        np.testing.assert_array_equal(value, info[key], err_msg=key)
    assert reward == pytest.approx(info["reward_position"] + info["reward_force"] + info["reward_ctrl"])


def test_evaluation_takes_its_references_as_an_argument() -> None:
    env = PolishingEnv()
    obs, _ = env.reset(seed=1)
    other = Reference(time=7.0, p_ref_x=1.0, p_ref_y=2.0, p_ref_z=3.0, force_ref=4.0, phase=3)
    env._evaluate(other)
    again = env._observation()
    assert again["time"].tolist() == [7.0] and again["p_ref"].tolist() == [1.0, 2.0, 3.0]
    assert again["force_ref"].tolist() == [4.0] and again["phase"].tolist() == [3.0]
    np.testing.assert_array_equal(again["q"], obs["q"])  # the measurements: the plant's


def test_envs_sharing_a_task_share_its_reference_cache() -> None:
    first, second = PolishingEnv(), PolishingEnv()
    second.task = first.task
    first.reset(seed=0)
    hold = np.array(first._plant.tau_init)
    for _ in range(100):
        first.step(hold)
    cached = len(first.task._cache)
    assert cached == REFERENCE_BLOCK  # one block: 250 control steps ahead
    second.reset(seed=0)
    for _ in range(100):
        obs, *_ = second.step(hold)
    assert len(first.task._cache) == cached  # nothing computed twice
    # a new task object takes effect at the next step, with its own cache
    second.task = dataclasses.replace(first.task, force_target=30.0)
    for _ in range(900):
        obs, *_ = second.step(hold)
    assert obs["force_ref"].tolist() == [30.0] and second.task._cache


def test_reference_at_matches_the_scalar_references() -> None:
    task = PolishingTask(circle_start=1.5, force_ramp_end=1.2)
    for cycle in (0, 4, 3996, 4000, 8004):
        ref = task.reference_at(cycle, 0.0005, CYCLES_PER_STEP)
        t = cycle * 0.0005
        assert ref.time == t and type(ref.phase) is int
        assert ref.p_ref == tuple(task.position_reference(t).tolist())
        assert ref.force_ref == task.force_reference(t) and ref.phase == int(task.phase(t))
    assert task.reference_at(8, 0.0005, CYCLES_PER_STEP) is task.reference_at(8, 0.0005)


def test_horizon_matches_the_scalar_references_and_is_memoised() -> None:
    task = PolishingTask()
    t, dt, n = 2.9735, 0.01, 26
    refs = task.horizon(t, dt, n)
    assert isinstance(refs, References) and task.horizon(t, dt, n) is refs
    times = [t + k * dt for k in range(n)]
    assert refs.time.tolist() == times
    assert refs.p_ref.tobytes() == np.array([task.position_reference(x) for x in times]).tobytes()
    assert refs.force_ref.tolist() == [task.force_reference(x) for x in times]
    assert refs.phase.tolist() == [int(task.phase(x)) for x in times]
    assert refs.contact_active.tolist() == [task.in_contact_phase(x) for x in times]
    with pytest.raises(ValueError, match="read-only"):
        refs.p_ref[0, 0] = 1.0


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_task_copies_leave_the_cache_behind(how: str) -> None:
    task = PolishingTask()
    task.horizon(0.0, 0.01, 5)
    clone = pickle.loads(pickle.dumps(task)) if how == "pickle" else copy.deepcopy(task)
    assert clone == task and clone._cache == {} and task._cache
    assert dataclasses.asdict(task) == dataclasses.asdict(clone)
    assert clone.horizon(0.0, 0.01, 5).time.tolist() == [0.0, 0.01, 0.02, 0.03, 0.04]


def test_a_rejected_action_changes_nothing() -> None:
    env, ref = PolishingEnv(), PolishingEnv()
    env.reset(seed=3)
    ref.reset(seed=3)
    before = env._plant.cmd_hist.copy()
    with pytest.raises(ValueError, match=r"action must be finite, got .* \(component 2\)$"):
        env.step(np.array([0.0, 1.0, np.nan, 0.0, 0.0, 0.0]))
    assert env._plant.cycle == 0 and np.array_equal(env._plant.cmd_hist, before)
    action = np.array([400.0, -1.0, 0.0, 0.0, 0.0, -50.0])  # two components clipped
    out, expected = env.step(action), ref.step(action)
    assert out[-1]["clipped_action"] == 2 and out[-1]["desired_torque"][0] == 320.0
    for key in expected[0]:
        assert out[0][key].tobytes() == expected[0][key].tobytes()


def test_a_strided_or_converted_action_steps_as_its_float64_copy() -> None:
    envs = [PolishingEnv(tilt_deg=1.0) for _ in range(3)]
    for env in envs:
        env.reset(seed=5)
    hold = np.array(envs[0]._plant.tau_init)
    strided = np.zeros((6, 2))
    for k in range(30):
        strided[:, 0] = hold + 0.5 * k
        out = [envs[0].step(strided[:, 0]), envs[1].step(strided[:, 0].copy()),
               envs[2].step(strided[:, 0].tolist())]
        for key in out[1][0]:
            assert out[0][0][key].tobytes() == out[1][0][key].tobytes() == out[2][0][key].tobytes()
        assert out[0][1] == out[1][1] == out[2][1]
