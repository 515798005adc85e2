"""Registering the ROI on the box as photographed (models/register.py, `--look-training register`): it finds the box
a pose error moved, in a drawn image and in a rendered photograph whose true pose is known; it stays within its
bounds and keeps the commanded polygon where the photograph shows no rim; and it is off by default, so today's
preprocessing and its cache key are unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models import look_training as LT
from models import register as R
from models.preprocess import PreprocessConfig, preprocess_rgb


def _box_image(polygon: np.ndarray, h: int = 360, w: int = 480) -> np.ndarray:
    """A drawn photograph: white background, the red box's rim 5 px wide around `polygon`, its darker inner walls,
    and a grey heap inside."""
    import cv2

    img = np.full((h, w, 3), 245, dtype=np.uint8)
    centre = polygon.mean(axis=0)
    # the rim's outer edge: each edge moved out by the rim's width (as the default box's walls are), the corners
    # where the moved edges meet
    a, d, n = R._outward(polygon)
    a = a + R._rim_width_px(polygon)[:, None] * n
    outer = []
    for i in range(4):
        j = (i - 1) % 4                                   # the edge that ends at corner i
        t = np.linalg.solve(np.stack([d[i], -d[j]], axis=1), a[j] - a[i])
        outer.append(a[i] + t[0] * d[i])
    outer = np.array(outer)
    cv2.fillPoly(img, [np.round(outer * 16).astype(np.int32)], (205, 25, 20), shift=4)
    cv2.fillPoly(img, [np.round(polygon * 16).astype(np.int32)], (140, 18, 15), shift=4)
    cv2.circle(img, tuple(int(v) for v in centre), 30, (200, 200, 195), -1)
    return img


def _similar(polygon: np.ndarray, shift, rot_deg: float) -> np.ndarray:
    c = polygon.mean(axis=0)
    m = Rotation.from_euler("z", rot_deg, degrees=True).as_matrix()[:2, :2]
    return c + (polygon - c) @ m.T + np.asarray(shift)


COMMANDED = np.array([[100.0, 90.0], [380.0, 95.0], [385.0, 280.0], [95.0, 275.0]])


@pytest.mark.parametrize("shift,rot", [((6.0, -4.0), 0.0), ((-9.0, 3.0), 0.8), ((0.0, 0.0), 0.0)])
def test_the_fit_finds_the_box_a_pose_error_moved(shift, rot):
    true = _similar(COMMANDED, shift, rot)
    r = R.register_polygon(_box_image(true), COMMANDED)
    assert r.fell_back is None and len(r.open_edges) == 4
    assert np.abs(r.polygon - true).max() < 1.0       # within a pixel, from up to 10 px off
    assert r.contrast > R.MIN_CONTRAST


def test_the_coarse_grid_reads_what_transforming_every_candidate_reads():
    # `_coarse_objective` rounds each turned point once and reads it at every shift of a padded copy; the direct way
    # transforms all 2 205 candidates and reads each at the nearest pixel. Points near and beyond the image's edge
    # (read as 0) included. The same samples; their means (float32, as the redness is) summed in another order.
    rng = np.random.default_rng(3)
    red = rng.random((120, 160)).astype(np.float32)
    centre = np.array([70.0, 50.0])
    templates = tuple(rng.uniform([-30, -30], [190, 150], size=(n, 2)) for n in (32, 32, 48))
    grid = np.arange(-R.MAX_SHIFT_PX, R.MAX_SHIFT_PX + 1e-9, R.COARSE_STEP_PX)
    tx, ty, rot = np.meshgrid(grid, grid, R.COARSE_ROTATIONS_DEG, indexing="ij")
    zero = np.zeros(tx.size)
    params = np.stack([tx.ravel(), ty.ravel(), rot.ravel(), np.ones(tx.size), zero, zero], axis=1)
    means = [R._bilinear(red, R._transform(t, centre, params), nearest=True).mean(axis=1) for t in templates]
    direct = means[0] - means[1] + 0.25 * means[2]
    fast = R._coarse_objective(red, centre, templates, grid).ravel()
    np.testing.assert_allclose(fast, direct, rtol=0, atol=1e-6)
    assert int(np.argmax(fast)) == int(np.argmax(direct))


def test_a_photograph_without_the_rim_keeps_the_commanded_polygon():
    grey = np.full((360, 480, 3), 128, dtype=np.uint8)
    r = R.register_polygon(grey, COMMANDED)
    assert r.fell_back is not None and np.array_equal(r.polygon, COMMANDED)
    red = np.zeros((360, 480, 3), dtype=np.uint8)
    red[..., 0] = 200                                  # all red: every edge walled, nothing to match
    r = R.register_polygon(red, COMMANDED)
    assert "open edges" in r.fell_back and np.array_equal(r.polygon, COMMANDED)


def test_the_fit_stays_within_its_bounds():
    # The box 40 px away: out of reach, so the fit either keeps the commanded polygon or stops at the bound.
    r = R.register_polygon(_box_image(_similar(COMMANDED, (40.0, 0.0), 0.0)), COMMANDED)
    assert abs(r.shift_px[0]) <= R.MAX_SHIFT_PX and abs(r.shift_px[1]) <= R.MAX_SHIFT_PX
    assert np.abs(r.polygon - COMMANDED).max() <= R.MAX_SHIFT_PX + 300 * np.radians(R.MAX_ROTATION_DEG) + 10


def test_a_rendered_photograph_with_a_mounting_error_is_registered_on_its_true_pose():
    """The sim rig's three views through a look with a 4 mm / 0.6° mounting error: the corners come back from
    several pixels off to within about two of where the true pose projects them."""
    from drivers.description import RigDescription
    from drivers.sim.look import Look, LookConfig
    from drivers.sim.render import RenderConfig, look_at
    from drivers.sim.world import SimWorld
    from drivers.types import pinhole_from_vfov, project

    rig = RigDescription()
    k = pinhole_from_vfov(640, 480, 58.0)
    world = SimWorld(rig, seed=0, render_config=RenderConfig())
    look = Look(LookConfig(preset="camera", pose_offset_mm=4.0, pose_offset_deg=0.6), 3, "camera")
    rim, intr = rig.box.rim_corners_world(), k.as_dict()

    def projected(pose):
        return project(rim, pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat(), intr)

    before, after = [], []
    for n, vp in enumerate(rig.viewpoints):
        commanded = look_at(rig.box_to_world(vp.eye_box_m), rig.box_to_world(vp.target_box_m))
        shot = look.shot(n, (0.4, -0.3, 1.0), 0.45)
        view = look.view(commanded, shot)
        rgb = look.develop(world.render(view, k), shot)
        true, cmd = projected(view), projected(commanded)
        r = R.register_polygon(rgb, cmd)
        assert r.fell_back is None, (vp.name, r.fell_back)
        before.append(np.linalg.norm(cmd - true, axis=1).max())
        after.append(np.linalg.norm(r.polygon - true, axis=1).max())
    assert min(before) > 4.0            # the mounting error moved every view's box by pixels
    assert max(after) < 0.5 * min(before) and np.median(after) < 2.5


def test_registration_is_off_by_default_and_in_the_cache_key_when_on():
    assert PreprocessConfig().key == "2b643a220a94"    # every default cache and model keeps its name
    assert PreprocessConfig(register=True).key != PreprocessConfig().key
    for name in ("register", "augment+register", "augment+inset+register"):
        inp, pre = LT.approach(name)
        assert pre["register"] is True and inp.approach == name
    assert "register" not in LT.approach("none")[1] and "register" not in LT.approach("augment+inset")[1]
    assert LT.approach("augment+register")[0].augment is not None
    assert LT.approach("augment+inset+register")[1]["margin_px"] == LT.INSET_MARGIN_PX


def test_a_new_version_of_the_fit_gets_caches_of_its_own(monkeypatch):
    import models.preprocess as P

    first = PreprocessConfig(register=True).key
    monkeypatch.setattr(P, "REGISTER_VERSION", 2)
    assert PreprocessConfig(register=True).key != first
    assert PreprocessConfig().key == "2b643a220a94"


def test_preprocess_rgb_crops_the_registered_roi_only_when_asked():
    true = _similar(COMMANDED, (8.0, -6.0), 0.0)
    img = _box_image(true)
    cfg = PreprocessConfig(height=24, width=32)
    plain = preprocess_rgb(img, COMMANDED, cfg)
    registered = preprocess_rgb(img, COMMANDED, PreprocessConfig(height=24, width=32, register=True))
    on_the_box = preprocess_rgb(img, true, cfg)
    assert np.array_equal(plain, preprocess_rgb(img, COMMANDED, cfg))
    # registered: the crop the true polygon gives (within a grey level or two from sub-pixel differences)
    assert np.abs(registered.astype(int) - on_the_box.astype(int)).mean() < 2
    assert np.abs(plain.astype(int) - on_the_box.astype(int)).mean() > 5
