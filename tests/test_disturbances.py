"""External pushes: applied on the named body in their window, seen by the F/T sensor only
when the body is below it, reported in ``info``; the seeded random-push generator."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym
from fbmpc_gym.envs.disturbances import ARM_BODIES, TOOL_BODIES, Push, random_pushes
from pushers import DownPusher

HOLD = dict(task={"hold_still": True}, tilt_deg=0.0, force_noise_std=0.0)
WINDOW = (1.6, 0.3)  # s: start, duration, in contact (the pusher reaches the table by 1 s)
TOOL_PUSH = (4.0, -3.0, -8.0)  # N, world
ARM_PUSH = (0.0, 40.0, -40.0)


def _run(pushes=()) -> dict[str, np.ndarray]:
    # v0: the tolerances below are the tool's inertia on v0's tip (v1's stiffer native contact
    # rings faster: 0.21 N between the F/T reading and the contact force before the push)
    env = gym.make(fbmpc_gym.ENV_ID_V0, disturbances=pushes, **HOLD).unwrapped
    policy = DownPusher(env, seed=3, depth=0.02, spike_every=10**9, noise=0.0)
    env.reset(seed=1)
    out: dict[str, list] = {"time": [], "ft": [], "contact": [], "wrench": [], "body": []}
    for _ in range(1100):
        obs, _, terminated, _, info = env.step(policy())
        assert not terminated
        out["time"].append(info["time"])
        out["ft"].append(obs["force"])
        out["contact"].append(info["contact_force"])
        out["wrench"].append(info["applied_wrench"])
        out["body"].append(info["push_body"])
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, np.ndarray]]:
    start, duration = WINDOW
    return {
        "none": _run(),
        "tool": _run((Push("tool", start, duration, TOOL_PUSH),)),
        "arm": _run((Push("iiwa_link_4", start, duration, ARM_PUSH),)),
    }


def _windows(run: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Steps inside the push (after 20 ms of settling) and in contact before it."""
    t = run["time"]
    start, duration = WINDOW
    inside = (t > start + 0.02) & (t <= start + duration)
    before = (t > 1.2) & (t <= start)
    return inside, before


def test_a_tool_push_reads_as_contact_force(runs) -> None:
    run = runs["tool"]
    inside, before = _windows(run)
    excess = run["ft"] - run["contact"]  # F/T reading minus the table's force on the tool
    # before the push the sensor reads the contact force (up to the tool's inertia)
    assert np.abs(excess[before]).max() < 0.05
    # during it, the contact force plus the push, within the contact dynamics (tool inertia)
    np.testing.assert_allclose(excess[inside].mean(0), TOOL_PUSH, atol=0.05)
    assert np.abs(excess[inside] - TOOL_PUSH).max() < 0.2
    # and the push presses the tool into the table: the contact force grows by about its z
    growth = run["contact"][inside, 2].mean() - runs["none"]["contact"][inside, 2].mean()
    assert growth == pytest.approx(-TOOL_PUSH[2], rel=0.25)


def test_an_arm_push_shows_only_through_the_contact(runs) -> None:
    run, quiet = runs["arm"], runs["none"]
    inside, before = _windows(run)
    excess = run["ft"] - run["contact"]
    assert np.abs(excess[inside].mean(0)).max() < 0.1  # not in the F/T reading itself
    assert np.abs(excess[inside]).max() < 0.5
    # but the contact force changes: the push moves the arm into the table
    change = run["contact"][inside, 2].mean() - quiet["contact"][inside, 2].mean()
    assert change > 15.0, change


def test_applied_wrench_in_info_during_the_window_only(runs) -> None:
    start, duration = WINDOW
    for name, body, force in (("tool", "tool", TOOL_PUSH), ("arm", "iiwa_link_4", ARM_PUSH)):
        run = runs[name]
        # the wrench of the last cycle of the step: the cycle starting 0.5 ms before "time"
        last = run["time"] - 0.0005
        on = (last >= start - 1e-9) & (last < start + duration - 1e-9)
        assert on.sum() == round(duration / 0.002)
        np.testing.assert_array_equal(run["wrench"][on], np.tile(force + (0.0, 0.0, 0.0), (on.sum(), 1)))
        assert not run["wrench"][~on].any()
        assert set(run["body"][on].tolist()) == {body} and set(run["body"][~on].tolist()) == {None}
    assert not runs["none"]["wrench"].any()
    # the pushes leave the trajectory alone before they start
    before = runs["none"]["time"] <= start
    np.testing.assert_array_equal(runs["tool"]["ft"][before], runs["none"]["ft"][before])


def test_random_pushes_reproducible_and_within_ranges() -> None:
    kwargs = dict(n=200, bodies=("iiwa_link_3", "tool"), t_range=(2.0, 8.0),
                  force_range=(5.0, 20.0), duration_range=(0.05, 0.2))
    first = random_pushes(np.random.default_rng(4), **kwargs)
    assert first == random_pushes(np.random.default_rng(4), **kwargs)
    assert first != random_pushes(np.random.default_rng(5), **kwargs)
    starts = [p.start for p in first]
    assert starts == sorted(starts) and 2.0 <= min(starts) and max(starts) <= 8.0
    assert all(0.05 <= p.duration <= 0.2 for p in first)
    magnitudes = np.linalg.norm([p.force for p in first], axis=1)
    assert magnitudes.min() >= 5.0 and magnitudes.max() <= 20.0
    assert {p.body for p in first} == {"iiwa_link_3", "tool"}
    assert all(p.torque == (0.0, 0.0, 0.0) for p in first)
    # directions spread over the sphere
    assert np.abs(np.mean([np.array(p.force) / np.linalg.norm(p.force) for p in first], 0)).max() < 0.15


def test_env_draws_random_pushes_per_episode_from_its_seed() -> None:
    source = functools.partial(random_pushes, n=2, bodies=ARM_BODIES[2:5], t_range=(1.0, 2.0))
    env = gym.make(fbmpc_gym.ENV_ID, disturbances=source).unwrapped
    plain = gym.make(fbmpc_gym.ENV_ID).unwrapped
    obs, _ = env.reset(seed=7)
    first = env.disturbances
    assert len(first) == 2 and all(p.body in ARM_BODIES[2:5] for p in first)
    env.reset()
    assert env.disturbances != first  # new pushes every episode
    env.reset(seed=7)
    assert env.disturbances == first  # reproducible per seed
    # the pushes do not shift the env's other draws (tilt, biases, noise)
    obs_plain, _ = plain.reset(seed=7)
    for key in obs:
        np.testing.assert_array_equal(obs[key], obs_plain[key])
    assert env.tilt_deg == plain.tilt_deg


@pytest.mark.parametrize("pushes, error, message", [
    ((Push("iiwa_link_9", 0.0, 1.0, (1, 0, 0)),), ValueError,
     "disturbances: Push.body must be one of ('iiwa_link_1'"),
    (("tool",), TypeError, "disturbances must hold Push objects"),
    (5, TypeError, "disturbances must be a sequence of Push or a callable"),
])
def test_bad_disturbances_are_named(pushes, error, message) -> None:
    with pytest.raises(error) as err:
        gym.make(fbmpc_gym.ENV_ID, disturbances=pushes)
    assert message in str(err.value)


@pytest.mark.parametrize("kwargs, message", [
    (dict(start=-1.0), "Push.start must be a finite number >= 0"),
    (dict(duration=0.0), "Push.duration must be a finite number > 0"),
    (dict(force=(1.0, 2.0)), "Push.force must have shape (3,)"),
    (dict(torque=(0.0, np.nan, 0.0)), "Push.torque must be finite"),
    (dict(body=4), "Push.body must be a body name"),
])
def test_bad_push_values_are_named(kwargs, message) -> None:
    values = dict(body="tool", start=1.0, duration=0.5, force=(0.0, 0.0, 1.0)) | kwargs
    with pytest.raises((TypeError, ValueError)) as err:
        Push(**values)
    assert message in str(err.value)


def test_tip_body_only_with_the_compliant_tip() -> None:
    assert TOOL_BODIES == ("tool", "tip_ball")
    gym.make(fbmpc_gym.ENV_ID, disturbances=(Push("tip_ball", 1.0, 0.1, (0, 0, 1)),))
    with pytest.raises(ValueError, match="Push.body must be one of"):
        gym.make(fbmpc_gym.ENV_ID, contact="mujoco_soft",
                 disturbances=(Push("tip_ball", 1.0, 0.1, (0, 0, 1)),))
