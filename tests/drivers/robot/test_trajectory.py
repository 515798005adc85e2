"""Ruckig trajectories: never above the scaled limits, on a uniform clock, straight between waypoints."""

import dataclasses

import numpy as np
import pytest

from drivers.errors import LimitViolation
from drivers.robot.trajectory import check_trajectory, plan_trajectory, scaled_limits
from drivers.types import JointTrajectory

OVERRIDES = [1.0, 0.6, 0.25]


def _waypoints(model, seed, n=4):
    rng = np.random.default_rng(seed)
    return [rng.uniform(model.lower, model.upper) for _ in range(n)]


@pytest.mark.parametrize("override", OVERRIDES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_samples_stay_within_limits(dump, override, seed):
    wps = _waypoints(dump, seed)
    traj = plan_trajectory(wps, dump, override)
    check_trajectory(traj, dump, override)
    # The same bounds, computed here without the module's checker.
    vmax, amax, jmax = dump.vmax * override, dump.amax * override ** 2, dump.jmax * override ** 3
    dt = np.diff(traj.time_s)[:, None]
    slack = 1 + 1e-6
    assert np.all(traj.positions >= dump.lower - 1e-9) and np.all(traj.positions <= dump.upper + 1e-9)
    assert np.all(np.abs(traj.velocities) <= vmax * slack)
    assert np.all(np.abs(np.diff(traj.positions, axis=0)) / dt <= vmax * slack)
    assert np.all(np.abs(traj.accelerations) <= amax * slack)
    assert np.all(np.abs(np.diff(traj.velocities, axis=0)) / dt <= amax * slack)
    assert np.all(np.abs(np.diff(traj.accelerations, axis=0)) / dt <= jmax * slack)
    # Time-optimal: some joint actually uses its velocity or acceleration limit.
    assert np.max(np.abs(traj.velocities) / vmax) > 0.95 or np.max(np.abs(traj.accelerations) / amax) > 0.95


def test_passes_through_every_waypoint_at_rest_on_a_uniform_clock(dump):
    wps = _waypoints(dump, 4)
    dt = 0.004
    traj = plan_trajectory(wps, dump, 0.8, dt)
    np.testing.assert_allclose(traj.time_s, np.arange(len(traj.time_s)) * dt, atol=1e-12)
    for w in wps:
        k = int(np.argmin(np.linalg.norm(traj.positions - w, axis=1)))
        np.testing.assert_allclose(traj.positions[k], w, atol=1e-12)
        np.testing.assert_allclose(traj.velocities[k], 0, atol=1e-12)
    np.testing.assert_allclose(traj.target, wps[-1])


def test_segments_are_straight_lines_in_joint_space(dump):
    a, b = _waypoints(dump, 9, 2)
    traj = plan_trajectory([a, b], dump)
    s = (traj.positions - a) / (b - a)  # the same fraction of the way on every joint
    assert np.ptp(s, axis=1).max() < 1e-9
    assert np.all(np.diff(s[:, 0]) >= -1e-12)


def test_lower_override_is_slower(dump):
    wps = _waypoints(dump, 3)
    fast = plan_trajectory(wps, dump, 1.0).duration_s
    slow = plan_trajectory(wps, dump, 0.5).duration_s
    assert slow == pytest.approx(2 * fast, rel=0.01)  # the limits' scaling stretches time by exactly 1/override


def test_checker_catches_a_too_fast_trajectory(dump):
    traj = plan_trajectory(_waypoints(dump, 5, 2), dump, 1.0)
    with pytest.raises(LimitViolation, match="velocity|acceleration|jerk") as err:
        check_trajectory(traj, dump, 0.5)
    assert err.value.what.split(" ")[0] in dump.joint_names and "t=" in err.value.what


def test_checker_catches_a_jerk_spike(dump):
    traj = plan_trajectory(_waypoints(dump, 6, 2), dump, 0.5)
    acc = traj.accelerations.copy()
    k = len(acc) // 2
    acc[k, 4] += dump.jmax[4] * 0.125 * 0.004 * 1.5  # a step 1.5× the allowed jerk over one sample
    bad = dataclasses.replace(traj, accelerations=acc)
    with pytest.raises(LimitViolation, match="jerk") as err:
        check_trajectory(bad, dump, 0.5)
    assert err.value.what.startswith("A5 jerk")
    assert f"t={traj.time_s[k - 1]:.3f}" in err.value.what or f"t={traj.time_s[k]:.3f}" in err.value.what


def test_checker_catches_positions_out_of_range(dump):
    n = 5
    q = np.tile(dump.home_q, (n, 1))
    q[3, 6] = dump.upper[6] + 0.01
    traj = JointTrajectory(np.arange(n) * 0.004, q, np.zeros_like(q), np.zeros_like(q))
    with pytest.raises(LimitViolation, match="A7") as err:
        check_trajectory(traj, dump)
    assert err.value.what == "A7 position at t=0.012 s"


def test_out_of_range_waypoint_is_refused_before_planning(dump):
    wps = _waypoints(dump, 7, 3)
    wps[1][2] = dump.lower[2] - 0.1
    with pytest.raises(LimitViolation) as err:
        plan_trajectory(wps, dump)
    assert err.value.what == "waypoint 1: A3"


def test_bad_override_is_refused(dump):
    with pytest.raises(ValueError):
        scaled_limits(dump, 0.0)
    with pytest.raises(ValueError):
        scaled_limits(dump, 1.5)


def test_repeated_waypoints_add_no_motion(dump):
    a, b = _waypoints(dump, 8, 2)
    once = plan_trajectory([a, b], dump)
    twice = plan_trajectory([a, a, b, b], dump)
    assert twice.duration_s == pytest.approx(once.duration_s)
