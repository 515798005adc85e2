"""Collision checks: the rig at rest is clear; arms driven into each other or into the box are caught by name."""

import math

import numpy as np
import pytest

from drivers.errors import LimitViolation
from drivers.robot.kinematics import solve_ik
from drivers.robot.poses import level_bucket_pose


def test_homes_are_clear(checker, dump, camera):
    assert checker.colliding_pairs({"dump": dump.home_q, "camera": camera.home_q}) == []


def test_scene_has_the_box_walls_bin_and_table(checker):
    names = set(checker.obstacle_names)
    assert {"box_floor", "box_wall_x0", "box_wall_xL", "box_wall_y0", "box_wall_yW", "table", "floor"} <= names
    assert {"bin_floor", "bin_wall_x0", "bin_wall_xL", "bin_wall_y0", "bin_wall_yW"} <= names


def test_bucket_driven_into_the_box_floor_is_named(rig, checker, dump, camera):
    centre = rig.box_to_world((rig.box.length_m / 2, rig.box.width_m / 2, 0.02))  # opening 2 cm above the floor
    target = level_bucket_pose(centre, (0.0, 1.0, 0.0))
    q = solve_ik(dump, target, "into the box", seed=dump.home_q)
    pairs = checker.colliding_pairs({"dump": q, "camera": camera.home_q})
    assert ("box_floor", "dump/bucket") in pairs
    with pytest.raises(LimitViolation) as err:
        checker.check({"dump": q, "camera": camera.home_q}, "into the box")
    assert err.value.what.startswith("into the box: ") and "box" in err.value.what


def test_arms_reaching_for_each_other_are_named(checker, dump, camera):
    reach = np.array([0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0])
    toward = {"dump": reach + [math.atan2(-0.3, 1.05), 0, 0, 0, 0, 0, 0], "camera": reach}
    pairs = checker.colliding_pairs(toward)
    assert any(a.startswith("camera/") and b.startswith("dump/") for a, b in pairs)
    with pytest.raises(LimitViolation, match="collides with") as err:
        checker.check(toward, "handshake")
    a_b = err.value.what.removeprefix("handshake: ")
    assert tuple(a_b.split("–")) in pairs


def test_margin_reports_near_misses(checker, dump, camera):
    q = {"dump": dump.home_q, "camera": camera.home_q}
    assert checker.colliding_pairs(q, margin_m=0.0) == []
    assert checker.colliding_pairs(q, margin_m=2.0) != []
    assert checker.colliding_pairs(q, margin_m=0.0) == []


def test_self_collision_of_the_bucket_with_its_own_arm(checker, dump, camera):
    # Elbow and wrist bent 120° each: the bucket comes back beside the upper arm; the last joint decides whether the
    # bucket's body faces the arm (contact) or away from it (clear).
    folded = np.array([0.0, 0.0, 0.0, -2.09, 0.0, 2.09, -1.5])
    assert ("dump/bucket", "dump/iiwa_link_2") in checker.colliding_pairs({"dump": folded, "camera": camera.home_q})
    folded[-1] = 1.5
    assert checker.colliding_pairs({"dump": folded, "camera": camera.home_q}) == []


def test_motion_check_catches_a_sweep_through_the_box(rig, checker, dump, camera):
    above = level_bucket_pose(rig.box_to_world((0.2, 0.125, 0.30)), (0.0, 1.0, 0.0))
    q_in = solve_ik(dump, above, "over the box", seed=dump.home_q)
    cam = camera.home_q
    checker.check({"dump": q_in, "camera": cam}, "over the box")
    q_far = q_in.copy()
    q_far[1] += 0.9  # lean A2 forward: the arm sweeps down through the box
    with pytest.raises(LimitViolation, match="of the move"):
        checker.check_motion({"dump": q_in, "camera": cam}, {"dump": q_far, "camera": cam}, "lean")


def test_the_bounding_sphere_pre_test_finds_exactly_what_testing_every_pair_finds(checker):
    """The fast path skips pairs whose bounding spheres are apart; over random poses of both arms (most of them in
    contact somewhere) and two margins it must name the same pairs as the exact test of all ~700 pairs."""
    rng = np.random.default_rng(3)
    touching = 0
    for _ in range(400):
        q = {"dump": rng.uniform(-2.9, 2.9, 7), "camera": rng.uniform(-2.9, 2.9, 7)}
        for margin in (0.0, 0.03):
            exact = checker.colliding_pairs_exhaustive(q, margin)
            assert checker.colliding_pairs(q, margin) == exact
            touching += bool(exact)
    assert 100 < touching < 800  # both outcomes were tested
