"""The shared simulated world: pours, the baked pile, the load-cell truth, rendering, arms.

Pours are the expensive part (~0.2 s each), so a module fixture pours one fill that several tests read.
"""

import math

import numpy as np
import pybullet as pb
import pybullet_data
import pytest
from scipy.spatial.transform import Rotation

from drivers.description import RigDescription
from drivers.sim.pile import G, median_flank_slope_deg, plate_reactions
from drivers.sim.render import _projection_matrix, _view_matrix, look_at
from drivers.sim.world import SimWorld
from drivers.types import pinhole_from_vfov

RIG = RigDescription()
BOX = RIG.box


def tipping(xy_box, height=0.2, duration=1.0, tilt_deg=120.0):
    """Bucket frame above box point `xy_box` at `height` over the floor, its x along the box's x, tipped about its
    own y axis from 0 to `tilt_deg` over `duration` s (z turns towards x, the lip)."""
    base = np.eye(4)
    base[:3, :3] = BOX.box_to_world()[:3, :3]
    base[:3, 3] = RIG.box_to_world([xy_box[0], xy_box[1], height])

    def pose(t: float) -> np.ndarray:
        out = base.copy()
        a = math.radians(tilt_deg) * min(max(t / duration, 0.0), 1.0)
        c, s = math.cos(a), math.sin(a)
        out[:3, :3] = base[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        return out

    return pose


def pour(world, xy_box, mass, **kw):
    world.load_bucket(mass)
    return world.pour(tipping(xy_box, **kw), kw.get("duration", 1.0))


def flank_angles_deg(pile):
    """Slopes of the pile's two flanks along x through its peak (mean of 5 rows), each fitted over 40–90 % of the
    peak height (the upper flank: lower down, material thrown along the lip's direction makes a flatter toe)."""
    h = pile.heights_m()
    iy = int(np.argmax(h.max(axis=1)))
    row = h[max(0, iy - 2): iy + 3].mean(axis=0)
    top = int(np.argmax(row))
    out = []
    for side in (slice(top, None), slice(None, top + 1)):
        prof, x = row[side], pile.x_m[side]
        sel = (prof > 0.4 * row[top]) & (prof < 0.9 * row[top])
        out.append(math.degrees(math.atan(abs(np.polyfit(x[sel], prof[sel], 1)[0]))))
    return out


@pytest.fixture(scope="module")
def fill():
    """One fill at the centre: 12 dumps of 0.3–0.6 kg, with the load-cell trace of each pour."""
    world = SimWorld(RIG, seed=3)
    rng = np.random.default_rng(3)
    masses, results, windows = [], [], []
    for _ in range(12):
        m = float(rng.uniform(0.3, 0.6))
        masses.append(m)
        t0 = world.now()
        results.append(pour(world, (0.2, 0.125), m))
        windows.append((t0, world.now()))
    yield world, masses, results, windows
    world.close()


def test_fill_conserves_mass(fill):
    world, masses, results, _ = fill
    truth = world.truth()
    assert sum(masses) == pytest.approx(truth["box_mass_kg"] + truth["spill_kg_total"], rel=0.01)
    for m, r in zip(masses, results):
        assert r.bucket_kg == m
        assert r.landed_kg + r.spill_kg + r.retained_kg == pytest.approx(m, rel=1e-9)
        assert r.retained_kg == 0 and r.settled and r.n_particles > 40
    assert truth["last_pour"]["bucket_mass_kg"] == masses[-1]
    assert truth["dumps_in_fill"] == 12 and world.bucket_content_kg == 0


def test_fill_forms_a_pile_at_the_angle_of_repose(fill):
    world = fill[0]
    # Limestone stands at 35–40°; accept ± 5°. Both measures come from the baked height field.
    angles = flank_angles_deg(world.pile)
    assert 30.0 <= np.mean(angles) <= 45.0 and min(angles) > 25.0, angles
    assert 30.0 <= median_flank_slope_deg(world.pile) <= 45.0
    x, y = world.truth()["cog_box_m"]
    # Material pours over the lip, which leads the bucket frame along +x while it tips.
    assert 0.2 < x < 0.3 and abs(y - 0.125) < 0.02


def test_load_cells_follow_the_pour(fill):
    world, masses, results, windows = fill
    tare = BOX.mass_kg * G
    t0, t1 = windows[-1]
    before = world.corner_forces(np.array([t0]))[0]
    after = world.corner_forces(np.array([t1, t1 + 5.0]))
    mass_after = world.truth()["box_mass_kg"]
    assert after[0] == pytest.approx(after[1])
    assert after[0].sum() == pytest.approx(tare + mass_after * G, rel=1e-9)
    assert before.sum() == pytest.approx(tare + (mass_after - results[-1].landed_kg) * G, rel=1e-9)
    # Cells 1..4 agree with the pile's statics (and so with its centre of gravity).
    assert after[0] - tare / 4 == pytest.approx(world.pile.corner_forces_N(), abs=1e-9)
    trace = world.corner_forces(np.linspace(t0, t1, 2000)).sum(axis=1)
    # Landing material hits harder than it weighs at rest: impacts show as spikes above the final weight.
    assert trace.max() > after[0].sum() + 0.5
    # Just before the end the trace (contacts and frozen particles) meets the baked statics.
    late = world.corner_forces(np.array([t1 - 0.01]))[0]
    assert late.sum() == pytest.approx(after[0].sum(), rel=0.02)


def test_pour_near_a_wall_moves_the_cog(fill):
    centre = fill[0].truth()["cog_box_m"]
    world = SimWorld(RIG, seed=1)
    for _ in range(2):
        pour(world, (0.06, 0.125), 0.45)
    x, y = world.truth()["cog_box_m"]
    assert x < centre[0] - 0.1 and abs(y - centre[1]) < 0.03
    assert world.truth()["spill_kg_total"] < 0.05
    world.close()


def test_pouring_outside_the_box_is_spill():
    world = SimWorld(RIG, seed=2)
    r = pour(world, (0.2, -0.25), 0.4)
    truth = world.truth()
    assert r.spill_kg == pytest.approx(0.4) and r.landed_kg == 0 and r.n_spilled == r.n_particles
    assert truth["box_mass_kg"] == 0 and truth["cog_box_m"] is None
    assert truth["spill_kg_total"] == pytest.approx(0.4)
    assert world.corner_forces(np.array([world.now()]))[0] == pytest.approx(np.full(4, BOX.mass_kg * G / 4))
    # Spilled particles went back to the pool, far from the lab.
    for body in world._all_particles:
        assert pb.getBasePositionAndOrientation(body, physicsClientId=world.client_id)[0][2] < -5
    world.close()


def test_same_seed_same_pile_and_empty_box_resets():
    piles = []
    for seed in (5, 5, 6):
        world = SimWorld(RIG, seed=seed)
        for _ in range(2):
            pour(world, (0.25, 0.1), 0.45)
        piles.append(world.pile.mass.copy())
        if seed == 6:
            world.empty_box()
            truth = world.truth()
            assert truth["box_mass_kg"] == 0 and truth["cog_box_m"] is None
            assert truth["spill_kg_total"] == 0 and truth["dumps_in_fill"] == 0 and truth["fill_index"] == 1
            now = world.now()
            assert world.corner_forces(np.array([now]))[0] == pytest.approx(np.full(4, BOX.mass_kg * G / 4))
            assert world.corner_forces(np.array([now - 1e-6]))[0].sum() > BOX.mass_kg * G + 8
        world.close()
    assert np.array_equal(piles[0], piles[1])
    assert not np.array_equal(piles[0], piles[2])


def test_nothing_pours_until_the_bucket_tips():
    world = SimWorld(RIG, seed=0)
    world.load_bucket(0.4)
    r = world.pour(tipping((0.2, 0.125), tilt_deg=20.0), 0.5)
    assert r.retained_kg == 0.4 and r.n_particles == 0 and r.duration_s == pytest.approx(0.5, abs=0.01)
    assert world.bucket_content_kg == 0.4 and world.now() == pytest.approx(0.5, abs=0.01)
    # A pose sequence (slerped) pours as well as a function does.
    seq = [(t, tipping((0.2, 0.125))(t)) for t in np.linspace(0, 1, 6)]
    r = world.pour(seq, 1.0)
    assert r.landed_kg == pytest.approx(0.4) and world.bucket_content_kg == 0
    with pytest.raises(ValueError):
        world.load_bucket(5.0)
    world.close()


def test_history_is_bounded_and_clock_advances():
    world = SimWorld(RIG, seed=0, history_s=10.0)
    pour(world, (0.2, 0.125), 0.3)
    assert len(world._windows) == 1
    world.advance(20.0)
    pour(world, (0.2, 0.125), 0.3)
    assert len(world._windows) == 1 and len(world._statics) <= 2
    with pytest.raises(ValueError):
        world.advance(-1.0)
    world.close()


def test_contact_loads_are_the_weight_of_resting_particles():
    """The contact pitfall: read unfiltered, Bullet's forces on a sloped height field sum to the true weight."""
    world = SimWorld(RIG, seed=0)
    pile = world.pile
    X, Y = np.meshgrid(pile.x_m, pile.y_m)
    cone = np.clip(0.08 - 0.6 * np.hypot(X - 0.2, Y - 0.125), 0, None)
    pile.mass = cone * BOX.length_m / pile.nx * BOX.width_m / pile.ny * 1600
    world._write_heightfield()
    rng = np.random.default_rng(1)
    xy = np.column_stack([rng.uniform(0.1, 0.3, 10), rng.uniform(0.06, 0.19, 10)])
    c = world.client_id
    from drivers.sim.pour import _Dump
    ids = []
    for x, y in xy:
        body = world._acquire(2, 0.006)
        z = 0.08 - 0.6 * math.hypot(x - 0.2, y - 0.125)
        pb.resetBasePositionAndOrientation(body, world._box_pose_world([x, y, max(z, 0) + 0.02]).tolist(),
                                           [0, 0, 0, 1], physicsClientId=c)
        ids.append(body)
    world._dump = _Dump(np.array(ids), np.full(10, 2), np.full(10, 0.006), np.full(10, 0.008))
    world._frozen_cache = np.zeros(4)
    for _ in range(480):
        pb.stepSimulation(physicsClientId=c)
    load = np.mean([(pb.stepSimulation(physicsClientId=c), world._dynamic_load())[1]
                    for _ in range(30)], axis=0)
    pos = np.array([pb.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in ids])
    p = world._to_box(pos, world._box_R.T)
    w = np.full(10, 0.006 * G)
    expected = plate_reactions(BOX, w.sum(), (w * (p[:, 0] - 0.2)).sum(), (w * (p[:, 1] - 0.125)).sum())
    assert load == pytest.approx(expected, rel=0.01, abs=1e-3)
    world.close()


def test_camera_matrices_follow_the_opencv_convention():
    k = pinhole_from_vfov(640, 480, 58.0)
    assert k.fy == pytest.approx(240 / math.tan(math.radians(29))) and k.cx == 319.5
    cam = look_at([0.3, -0.2, 0.6], [0.2, 0.1, 0.0])
    view = np.array(_view_matrix(cam)).reshape(4, 4).T
    proj = np.array(_projection_matrix(k, 0.05, 3.0)).reshape(4, 4).T
    point = np.array([0.25, 0.05, 0.1, 1.0])
    clip = proj @ view @ point
    ndc = clip[:3] / clip[3]
    u_gl, v_gl = (ndc[0] + 1) / 2 * 640 - 0.5, (1 - ndc[1]) / 2 * 480 - 0.5
    pc = np.linalg.inv(cam) @ point
    assert u_gl == pytest.approx(k.fx * pc[0] / pc[2] + k.cx)
    assert v_gl == pytest.approx(k.fy * pc[1] / pc[2] + k.cy)
    assert -1 < ndc[2] < 1


def test_pile_shows_in_renders():
    world = SimWorld(RIG, seed=0)
    k = pinhole_from_vfov(160, 120, 58.0)
    vp = RIG.viewpoints[0]
    cam = look_at(RIG.box_to_world(vp.eye_box_m), RIG.box_to_world(vp.target_box_m))
    empty = world.render(cam, k)
    assert empty.shape == (120, 160, 3) and empty.dtype == np.uint8
    for _ in range(3):
        pour(world, (0.2, 0.125), 0.5)
    full = world.render(cam, k)

    def grey(img):
        r, g, b = (img[..., i].astype(int) for i in range(3))
        return (abs(r - g) < 25) & (abs(g - b) < 25) & (r > 90)

    # Pixels of the box floor (red) turned limestone grey.
    box_px = (empty[..., 0] > 120) & (empty[..., 1] < 60)
    changed = np.abs(full.astype(int) - empty.astype(int)).sum(axis=2) > 40
    assert (changed & box_px).sum() > 100
    assert (grey(full) & box_px).sum() > 100 and (grey(empty) & box_px).sum() == 0
    world.close()


def test_render_randomisation_is_seeded():
    from drivers.sim.render import RenderConfig
    k = pinhole_from_vfov(80, 60, 58.0)
    cam = look_at(RIG.box_to_world((0.2, -0.3, 0.45)), RIG.box_to_world((0.2, 0.125, 0.0)))
    imgs = []
    for seed in (4, 4):
        world = SimWorld(RIG, seed=seed, render_config=RenderConfig(randomise=True))
        imgs.append([world.render(cam, k) for _ in range(2)])
        world.close()
    assert np.array_equal(imgs[0][0], imgs[1][0]) and np.array_equal(imgs[0][1], imgs[1][1])
    assert not np.array_equal(imgs[0][0], imgs[0][1])


def test_arms_are_shown_but_never_collide():
    world = SimWorld(RIG, seed=0)
    path = f"{pybullet_data.getDataPath()}/kuka_iiwa/model.urdf"
    base = np.eye(4)
    arm = world.add_urdf(path, base)
    q = [0.1, 0.5, 0.0, -1.0, 0.0, 0.8, 0.0]
    world.set_joint_positions(arm, q)
    c = world.client_id
    got = [pb.getJointState(arm, j, physicsClientId=c)[0] for j in range(7)]
    assert got == pytest.approx(q)
    with pytest.raises(ValueError):
        world.set_joint_positions(arm, q[:3])
    # A body loaded straight into the client by someone else is isolated at the next pour: a free ball standing in
    # the pour's way falls through the box instead of catching material.
    ball = pb.createMultiBody(1.0, pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.03, physicsClientId=c), -1,
                              RIG.box_to_world([0.24, 0.125, 0.03]).tolist(), physicsClientId=c)
    r = pour(world, (0.2, 0.125), 0.3)
    assert r.landed_kg == pytest.approx(0.3)
    assert pb.getBasePositionAndOrientation(ball, physicsClientId=c)[0][2] < 0.0
    world.close()


def test_bucket_frame_rotation_tips_towards_the_lip():
    T = tipping((0.2, 0.125), tilt_deg=90.0)(1.0)
    # After a quarter turn the opening (z) faces the box's +x, the lip side.
    assert T[:3, 2] == pytest.approx(BOX.box_to_world()[:3, 0], abs=1e-12)
    assert Rotation.from_matrix(T[:3, :3]).magnitude() > 0


def test_material_at_rest_ends_the_physics_while_the_bucket_moves_on():
    world = SimWorld(RIG, seed=0)
    tip = tipping((0.2, 0.125))
    world.load_bucket(0.4)
    t0 = world.now()
    # Tip over 1 s, then hold for 3 s (an arm that waits before it returns): the clock takes all 4 s.
    r = world.pour(lambda t: tip(min(t, 1.0)), 4.0)
    assert world.now() == pytest.approx(t0 + 4.0, abs=0.01) and r.duration_s == pytest.approx(4.0, abs=0.01)
    assert r.settled and r.settle_s == 0 and r.landed_kg == pytest.approx(0.4)
    window = world._windows[-1]
    assert window.t1 < t0 + 3.0
    final = world.corner_forces(np.array([window.t1, t0 + 3.5, t0 + 4.0]))
    assert final[0] == pytest.approx(final[1]) and final[1] == pytest.approx(final[2])
    world.close()


def test_a_shallow_tip_keeps_part_of_the_load_in_the_bucket():
    world = SimWorld(RIG, seed=0)
    world.load_bucket(0.45)
    r = world.pour(tipping((0.2, 0.125), tilt_deg=70.0), 1.0)
    assert 0 < r.retained_kg < 0.45 and r.landed_kg > 0
    assert r.landed_kg + r.spill_kg + r.retained_kg == pytest.approx(0.45, rel=1e-9)
    assert r.poured_kg == pytest.approx(0.45 - r.retained_kg)
    assert world.bucket_content_kg == pytest.approx(r.retained_kg)
    assert world.truth()["box_mass_kg"] == pytest.approx(r.landed_kg)
    world.close()
