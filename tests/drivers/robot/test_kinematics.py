"""Inverse kinematics: round trips, the free optical-axis roll, and unreachable targets reported by name."""

import numpy as np
import pytest

from drivers.errors import LimitViolation
from drivers.robot.kinematics import pose_error, solve_ik


@pytest.mark.parametrize("role", ["dump", "camera"])
def test_round_trip_from_random_reachable_poses(dump, camera, role):
    model = dump if role == "dump" else camera
    rng = np.random.default_rng(5)
    for k in range(15):
        target = model.fk(rng.uniform(model.lower * 0.9, model.upper * 0.9))
        q = solve_ik(model, target, f"pose {k}")
        assert np.all(q >= model.lower) and np.all(q <= model.upper)
        pos, rot = pose_error(model, q, target)
        assert pos <= 1e-4 and rot <= 1e-3
        np.testing.assert_allclose(model.fk(q)[:3, 3], target[:3, 3], atol=1e-4)


def test_seed_keeps_the_nearby_solution(dump):
    q0 = np.array([-0.5, 0.7, 0.3, -1.2, 0.4, 0.9, 0.2])
    nudged = dump.fk(q0)
    nudged[:3, 3] += [0.01, -0.01, 0.005]
    q = solve_ik(dump, nudged, "nudged", seed=q0)
    assert np.max(np.abs(q - q0)) < 0.1


def test_free_tool_z_leaves_the_roll_about_the_optical_axis(camera):
    q0 = np.array([0.2, 0.5, -0.1, -1.3, 0.2, 0.9, 0.4])
    target = camera.fk(q0)
    roll = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90° about the camera's z
    rolled = target.copy()
    rolled[:3, :3] = target[:3, :3] @ roll
    q = solve_ik(camera, rolled, "rolled", seed=q0, free_tool_z=True)
    got = camera.fk(q)
    np.testing.assert_allclose(got[:3, 3], target[:3, 3], atol=1e-4)
    assert got[:3, 2] @ target[:3, 2] > np.cos(1e-3)
    assert pose_error(camera, q, rolled, free_tool_z=True)[1] <= 1e-3


def test_unreachable_target_names_the_point_residual_and_reach(dump):
    target = np.eye(4)
    target[:3, 3] = [1.6, 0.2, 0.5]
    with pytest.raises(LimitViolation) as err:
        solve_ik(dump, target, "far point")
    e = err.value
    assert e.what == "far point" and e.limit == pytest.approx(dump.reach_m)
    assert e.value > 0.3  # the residual, m: at least the distance beyond the reach
    assert "far point" in str(e) and "residual" in str(e) and "reach" in str(e)


def test_rejected_solutions_fall_through_to_the_first_rejection(dump):
    target = dump.fk(dump.home_q)

    def never(q):
        raise LimitViolation("rejected on purpose", what="never")

    with pytest.raises(LimitViolation, match="rejected on purpose"):
        solve_ik(dump, target, "home", accept=never)
