"""The rig's named configurations: solved at every grid point and viewpoint, and bad input refused by name."""

import math

import numpy as np
import pytest

from drivers.errors import LimitViolation
from drivers.description import RigDescription, Viewpoint
from drivers.robot.collision import CollisionChecker
from drivers.robot.model import load_arm
from drivers.robot.poses import solve_rig_poses
from drivers.robot.trajectory import check_trajectory, plan_trajectory


def _solve(rig, **kw):
    dump, camera = load_arm(rig.dump_arm, rig), load_arm(rig.camera_arm, rig)
    return solve_rig_poses(rig, dump, camera, CollisionChecker(rig, {"dump": dump, "camera": camera}), **kw)


def test_every_dump_point_is_held_level_at_lip_height_over_the_point(rig, dump, poses):
    points = rig.dump_points_box()
    assert sorted(poses.hold) == list(range(1, len(points) + 1)) == sorted(poses.tip) == sorted(poses.approach)
    for pid, q in poses.hold.items():
        bucket = dump.fk(q)
        opening = rig.world_to_box(bucket[:3, 3])
        np.testing.assert_allclose(opening, [*points[pid - 1], rig.grid.lip_height_m], atol=1e-4)
        assert bucket[2, 2] > math.cos(1e-3)  # opening up
        np.testing.assert_allclose(dump.fk(q), poses.targets[f"dump point {pid}: hold"], atol=1e-3)


def test_tip_turns_the_bucket_about_its_y_axis_in_place(dump, poses):
    for pid in poses.hold:
        held, tipped = dump.fk(poses.hold[pid]), dump.fk(poses.tip[pid])
        np.testing.assert_allclose(tipped[:3, 3], held[:3, 3], atol=1e-3)
        np.testing.assert_allclose(tipped[:3, 1], held[:3, 1], atol=1e-3)  # same y axis
        angle = math.acos(np.clip(held[:3, 2] @ tipped[:3, 2], -1, 1))
        assert 110 <= math.degrees(angle) <= 130
        assert tipped[:3, 2] @ held[:3, 0] > 0.8  # the opening turned towards the lip: material pours over it


def test_dig_is_inside_the_bin_below_the_surface_and_lift_is_above_it(rig, dump, poses):
    b = rig.bin
    dig, lift = dump.fk(poses.dig), dump.fk(poses.dig_lift)
    surface = b.center_xyz_m[2] + b.fill_height_m
    assert b.center_xyz_m[2] + rig.bucket.depth_m < dig[2, 3] < surface
    assert abs(dig[0, 3] - b.center_xyz_m[0]) < b.length_m / 2 and abs(dig[1, 3] - b.center_xyz_m[1]) < b.width_m / 2
    assert dig[2, 2] > 0.999 and lift[2, 2] > 0.999
    assert lift[2, 3] - rig.bucket.depth_m > b.center_xyz_m[2] + b.depth_m


def test_every_viewpoint_puts_the_camera_at_the_eye_looking_at_the_target(rig, camera, poses):
    assert list(poses.views) == [v.name for v in rig.viewpoints]
    for vp in rig.viewpoints:
        cam = camera.fk(poses.views[vp.name])
        eye, target = rig.box_to_world(vp.eye_box_m), rig.box_to_world(vp.target_box_m)
        np.testing.assert_allclose(cam[:3, 3], eye, atol=1e-4)
        look = (target - eye) / np.linalg.norm(target - eye)
        assert cam[:3, 2] @ look > math.cos(1e-3)


def test_neighbouring_dump_points_have_neighbouring_configurations(rig, poses):
    points = rig.dump_points_box()
    step = np.min([np.linalg.norm(points[i] - points[j]) for i in range(len(points)) for j in range(i)])
    for i in poses.hold:
        for j in poses.hold:
            if 0 < np.linalg.norm(points[i - 1] - points[j - 1]) <= step * 1.01:
                assert np.max(np.abs(poses.hold[i] - poses.hold[j])) < 0.5


def test_all_poses_are_clear_and_within_torque_limits(poses, dump, camera, checker):
    cam_home = poses.camera_home
    for q in [poses.dump_home, poses.dig, poses.dig_lift, *poses.hold.values(), *poses.tip.values()]:
        assert checker.colliding_pairs({"dump": q, "camera": cam_home}) == []
        dump.check_torques(q, poses.max_payload_kg, "pose")
    for q in poses.views.values():
        assert checker.colliding_pairs({"dump": poses.dig_lift, "camera": q}) == []


def test_dump_cycle_waypoints_plan_within_limits(dump, poses):
    traj = plan_trajectory(poses.dump_cycle(5), dump, 0.5)
    check_trajectory(traj, dump, 0.5)


def test_unreachable_dump_point_is_named(rig):
    far = rig.model_copy(update={"box": rig.box.model_copy(update={"origin_xyz_m": (1.6, -0.2, 0.25)})})
    with pytest.raises(LimitViolation) as err:
        _solve(far, check_motions=False)
    assert err.value.what.startswith("dump point ") and "hold" in err.value.what
    assert "residual" in str(err.value) and "reach" in str(err.value)


def test_unreachable_viewpoint_is_named(rig):
    vps = (*rig.viewpoints, Viewpoint(name="from_afar", eye_box_m=(0.2, -1.6, 0.5), target_box_m=(0.2, 0.125, 0.0)))
    with pytest.raises(LimitViolation) as err:
        _solve(rig.model_copy(update={"viewpoints": vps}), check_motions=False)
    assert err.value.what == "viewpoint from_afar"
    assert "from_afar" in str(err.value) and "reach" in str(err.value)


def test_colliding_waypoint_names_the_pair(rig):
    low = rig.model_copy(update={"grid": rig.grid.model_copy(update={"lip_height_m": 0.03})})
    with pytest.raises(LimitViolation) as err:
        _solve(low, check_motions=False)
    assert err.value.what.startswith("dump point 1: hold: ")
    assert "box_floor" in err.value.what and "dump/bucket" in err.value.what


def test_camera_arm_in_the_way_of_the_dump_arm_is_named(rig):
    leaning = rig.model_copy(update={"camera_arm": rig.camera_arm.model_copy(
        update={"home_q_rad": (0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0)})})
    with pytest.raises(LimitViolation) as err:
        _solve(leaning, check_motions=False)
    assert "camera/" in err.value.what and "dump/" in err.value.what


def test_payload_beyond_torque_limits_names_the_joint(rig, dump):
    with pytest.raises(LimitViolation) as err:
        _solve(rig, max_payload_kg=50.0, check_motions=False)
    joint = err.value.what.rsplit(": ", 1)[1]
    assert joint in dump.joint_names
    assert err.value.value > err.value.limit == dump.tau_max[dump.joint_names.index(joint)]


def test_solving_is_deterministic(rig):
    a = _solve(rig, check_motions=False)
    b = _solve(RigDescription(), check_motions=False)
    for pid in a.hold:
        np.testing.assert_array_equal(a.hold[pid], b.hold[pid])
