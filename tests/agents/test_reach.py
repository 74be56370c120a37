"""The minimum-jerk reach reference: the profile's values, the path's ends, its velocity and
its checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from fbmpc_gym.agents.reach import REACH_PROFILES, ReachReference, minimum_jerk, minimum_jerk_rate


@pytest.mark.parametrize("tau, s", [
    (0.0, 0.0), (1.0, 1.0), (0.5, 0.5),
    (0.25, 10 * 0.25**3 - 15 * 0.25**4 + 6 * 0.25**5),  # 0.103515625
    (0.75, 10 * 0.75**3 - 15 * 0.75**4 + 6 * 0.75**5),  # 0.896484375
    (-0.3, 0.0), (1.7, 1.0),  # clipped to [0, 1]
])
def test_minimum_jerk_profile_values(tau, s):
    assert minimum_jerk(tau) == pytest.approx(s, abs=1e-15)


def test_minimum_jerk_starts_and_ends_at_rest():
    h = 1e-6
    for tau in (0.0, 1.0):  # one-sided differences inside [0, 1]
        inside = min(max(tau, h), 1 - h)
        assert abs(minimum_jerk(inside + h) - minimum_jerk(inside - h)) / (2 * h) < 1e-4
    # the peak speed 1.875 (d/T) at the middle
    assert (minimum_jerk(0.5 + h) - minimum_jerk(0.5 - h)) / (2 * h) == pytest.approx(1.875, rel=1e-6)


@pytest.mark.parametrize("tau", [0.05, 0.25, 0.5, 0.7, 0.95])
def test_minimum_jerk_rate_is_the_profile_derivative(tau):
    h = 1e-6
    difference = (minimum_jerk(tau + h) - minimum_jerk(tau - h)) / (2 * h)
    assert minimum_jerk_rate(tau) == pytest.approx(difference, rel=1e-8, abs=1e-9)


@pytest.mark.parametrize("tau", [-0.3, 0.0, 1.0, 1.7])
def test_minimum_jerk_rate_is_zero_at_rest(tau):
    assert minimum_jerk_rate(tau) == 0.0


def _path(duration=0.5, start_time=0.1):
    return ReachReference(
        start_position=np.array([0.1, -0.2, 0.7]), start_rotation=pin.exp3(np.array([0.3, 0.0, 0.0])),
        target_position=np.array([0.5, 0.1, 0.3]), target_rotation=pin.exp3(np.array([0.0, 0.0, 0.6])),
        duration=duration, start_time=start_time)


def test_path_goes_from_the_start_pose_to_the_target_pose():
    path = _path()
    assert path.end_time == pytest.approx(0.6)
    p0, r0 = path.at(0.1)
    np.testing.assert_allclose(p0, [0.1, -0.2, 0.7], atol=1e-15)
    np.testing.assert_allclose(r0, path.start_rotation, atol=1e-12)
    p1, r1 = path.at(0.6)
    np.testing.assert_allclose(p1, [0.5, 0.1, 0.3], atol=1e-12)
    np.testing.assert_allclose(r1, path.target_rotation, atol=1e-12)
    np.testing.assert_allclose(path.at(0.0)[0], p0)  # before the start: held
    np.testing.assert_allclose(path.at(0.9)[0], p1)  # after the end: held


def test_path_midpoint_is_half_way_along_the_line_and_the_geodesic():
    path = _path()
    position, rotation = path.at(0.35)  # τ = 0.5: s = 0.5
    np.testing.assert_allclose(position, [0.3, -0.05, 0.5], atol=1e-12)
    half = path.start_rotation @ pin.exp3(0.5 * pin.log3(path.start_rotation.T @ path.target_rotation))
    np.testing.assert_allclose(rotation, half, atol=1e-12)
    # a quarter of the time: s(0.25) of the way
    s = minimum_jerk(0.25)
    np.testing.assert_allclose(path.at(0.225)[0], path.start_position + s * (path.target_position
                                                                            - path.start_position))


@pytest.mark.parametrize("t", [0.13, 0.25, 0.35, 0.48, 0.59])
def test_path_velocity_is_the_derivative_of_its_pose(t):
    """Central differences, h = 1 µs: the position's, and the rotation's as the world-frame
    rotation vector from R(t − h) to R(t + h) over 2h."""
    path, h = _path(), 1e-6
    linear, angular = path.velocity(t)
    (p_before, r_before), (p_after, r_after) = path.at(t - h), path.at(t + h)
    np.testing.assert_allclose(linear, (p_after - p_before) / (2 * h), rtol=1e-6, atol=1e-9)
    world_turn = pin.log3(r_after @ r_before.T) / (2 * h)
    np.testing.assert_allclose(angular, world_turn, rtol=1e-6, atol=1e-9)
    assert np.linalg.norm(angular) > 0.01  # the turn is under way at every sampled time


@pytest.mark.parametrize("t", [0.0, 0.1, 0.6, 0.9])
def test_path_velocity_is_zero_at_its_ends_and_outside(t):
    linear, angular = _path().velocity(t)
    np.testing.assert_array_equal(linear, np.zeros(3))
    np.testing.assert_array_equal(angular, np.zeros(3))


@pytest.mark.parametrize("duration", [0.0, -0.1, float("nan")])
def test_a_path_needs_a_positive_duration(duration):
    with pytest.raises(ValueError, match="duration must be > 0 s"):
        _path(duration=duration)


def test_profiles():
    assert REACH_PROFILES == ("minimum_jerk", "step")
