"""Choosing the renderer (tiny, egl, auto and its fallback), what the camera's identity says about it, and
incremental rendering (only what changed is redrawn) against whole renders of the same state."""

import logging
import math

import numpy as np
import pybullet as pb
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

import drivers.sim.render as render_mod
from drivers.camera.sim import SimCamera
from drivers.description import CameraGeometry, RigDescription
from drivers.rigs.sim import SimRigConfig
from drivers.sim.render import RenderConfig, look_at
from drivers.sim.world import SimWorld
from drivers.types import pinhole_from_vfov

RIG = RigDescription()
BOX = RIG.box
CAMS = [look_at(RIG.box_to_world(vp.eye_box_m), RIG.box_to_world(vp.target_box_m)) for vp in RIG.viewpoints]


def tipping(xy_box, height=0.2, duration=1.0, tilt_deg=120.0):
    """Bucket frame over box point `xy_box`, tipped about its own y axis from 0 to `tilt_deg` over `duration` s."""
    base = np.eye(4)
    base[:3, :3] = BOX.box_to_world()[:3, :3]
    base[:3, 3] = RIG.box_to_world([xy_box[0], xy_box[1], height])

    def pose(t):
        out = base.copy()
        a = math.radians(tilt_deg) * min(max(t / duration, 0.0), 1.0)
        out[:3, :3] = base[:3, :3] @ Rotation.from_euler("y", a).as_matrix()
        return out

    return pose


def pour(world, xy_box, mass):
    world.load_bucket(mass)
    return world.pour(tipping(xy_box), 1.0)


@pytest.fixture
def no_egl(monkeypatch):
    """A machine without the EGL plugin: the loader finds nothing; the once-per-process probe and warning reset."""
    monkeypatch.setattr(render_mod, "_egl_plugin_path", lambda: None)
    monkeypatch.setattr(render_mod, "_egl_probed", None)
    monkeypatch.setattr(render_mod, "_warned", set())


def egl_or_skip():
    status = render_mod.egl_status()
    if not status["ok"]:
        pytest.skip(f"EGL cannot run here: {status['reason']}")
    if render_mod._egl_owner:
        pytest.skip("another EGL world is open in this process")


# ------------------------------------------------------------------ choosing the renderer
def test_renderer_choice_is_validated():
    assert RenderConfig().renderer == "tiny" and RenderConfig().incremental is True
    for name in ("tiny", "egl", "auto"):
        assert RenderConfig(renderer=name).renderer == name
    with pytest.raises(ValidationError, match="renderer"):
        RenderConfig(renderer="opengl")
    with pytest.raises(ValidationError, match="renderer"):
        SimRigConfig.model_validate({"render": {"renderer": "TINY"}})
    with pytest.raises(ValidationError, match="incremental"):
        RenderConfig(incremental="sometimes")


def test_auto_falls_back_to_tiny_and_says_so_once(no_egl, caplog):
    k = pinhole_from_vfov(96, 72, 58.0)
    with caplog.at_level(logging.WARNING, logger="drivers.sim.render"):
        worlds = [SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="auto")) for _ in range(2)]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "TinyRenderer" in warnings[0].getMessage() and "not installed" in warnings[0].getMessage()
    assert all(w.renderer == "tiny" and w.renderer_detail.startswith("TinyRenderer") for w in worlds)
    tiny = SimWorld(RIG, seed=0)
    assert np.array_equal(worlds[0].render(CAMS[0], k), tiny.render(CAMS[0], k))
    for w in (*worlds, tiny):
        w.close()


def test_egl_where_it_cannot_load_is_an_error(no_egl):
    with pytest.raises(RuntimeError, match="'egl' cannot be used here: PyBullet's eglRenderer plugin is not installed"):
        SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="egl"))


def test_a_plugin_that_ends_its_process_is_caught_in_the_probe(monkeypatch):
    """The plugin calls exit() where EGL is missing; the probe's child process takes that, not the caller."""
    monkeypatch.setattr(render_mod, "_egl_probed", None)
    monkeypatch.setattr(render_mod, "_EGL_PROBE", "import sys; print('no display', file=sys.stderr); sys.exit(1)")
    status = render_mod.egl_status()
    assert not status["ok"] and "exit 1" in status["reason"] and "no display" in status["reason"]
    assert render_mod.egl_status() is status      # once per process


def test_identity_records_the_renderer_used(no_egl):
    geometry = CameraGeometry(width_px=96, height_px=72)
    tiny = SimWorld(RIG, seed=0, render_config=RenderConfig(incremental=False))
    auto = SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="auto"))
    ident = SimCamera(tiny, lambda: CAMS[0], geometry).identity()
    assert ident["renderer"] == "tiny" and ident["renderer_requested"] == "tiny"
    assert ident["model"] == "PyBullet TinyRenderer pinhole" and ident["render_incremental"] is False
    ident = SimCamera(auto, lambda: CAMS[0], geometry).identity()
    assert ident["renderer"] == "tiny" and ident["renderer_requested"] == "auto"
    assert ident["renderer_detail"].startswith("TinyRenderer") and ident["render_incremental"] is True
    tiny.close()
    auto.close()


def test_egl_world_renders_the_scene_and_says_so():
    egl_or_skip()
    k = pinhole_from_vfov(160, 120, 58.0)
    world = SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="egl"))
    try:
        assert world.renderer == "egl" and "EGL" in world.renderer_detail
        ident = SimCamera(world, lambda: CAMS[0], CameraGeometry(width_px=160, height_px=120)).identity()
        assert ident["renderer"] == "egl" and ident["model"] == "PyBullet EGL pinhole"
        assert ident["render_incremental"] is False
        # One EGL world per process: a second one is refused, or under auto falls back to TinyRenderer.
        with pytest.raises(RuntimeError, match="one GL context per process"):
            SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="egl"))
        second = SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="auto"))
        assert second.renderer == "tiny"
        second.close()
        for _ in range(3):
            pour(world, (0.2, 0.125), 0.5)
        img = world.render(CAMS[2], k)
        # Background white like TinyRenderer's (not the plugin's clear colour), the box red, the pile plain grey
        # (not the plugin's blue checker on height fields).
        assert (img[0:4, 150:160] == 255).all()
        box = (img[..., 0] > 120) & (img[..., 1] < 60)
        assert box.mean() > 0.2
        r, g, b = (img[..., i].astype(int) for i in range(3))
        pile = (np.abs(r - g) < 25) & (np.abs(g - b) < 25) & (r > 120)
        bluish = (b > r + 25) & (b > 150)
        assert pile[30:90, 40:120].sum() > 300 and bluish.sum() == 0
    finally:
        world.close()


def test_auto_falls_back_when_the_check_render_is_blank(monkeypatch, caplog):
    egl_or_skip()
    monkeypatch.setattr(render_mod, "_warned", set())
    monkeypatch.setattr(SimWorld, "_egl_draws", lambda self: False)
    with caplog.at_level(logging.WARNING, logger="drivers.sim.render"):
        world = SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="auto"))
    try:
        assert world.renderer == "tiny" and not render_mod._egl_owner
        assert any("drew nothing" in r.getMessage() for r in caplog.records)
        assert world.render(CAMS[0], pinhole_from_vfov(96, 72, 58.0)).max() > 0
    finally:
        world.close()
    with pytest.raises(RuntimeError, match="drew nothing"):
        SimWorld(RIG, seed=0, render_config=RenderConfig(renderer="egl"))


# ------------------------------------------------------------------ incremental rendering
def differing(a, b):
    return int((a != b).any(axis=2).sum())


def test_incremental_renders_match_whole_renders_of_the_same_state():
    """Tolerance: TinyRenderer decides pixels whose centre lies exactly on a triangle edge by float rounding, which
    a shifted sub-image can round the other way (in these views the centre column, where the eye's plane holds a
    column of height-field vertices); at most 0.1 % of the pixels may differ and the mean difference stays below
    0.05 grey levels. Everything else must be identical."""
    k = pinhole_from_vfov(640, 480, 58.0)
    whole = SimWorld(RIG, seed=1, render_config=RenderConfig(incremental=False))
    inc = SimWorld(RIG, seed=1)
    rng = np.random.default_rng(5)
    try:
        for n in range(5):
            xy = (float(rng.uniform(0.08, 0.32)), float(rng.uniform(0.06, 0.19)))
            for w in (whole, inc):
                pour(w, xy, 0.45)
            last = []
            for cam in CAMS:
                a, b = whole.render(cam, k), inc.render(cam, k)
                assert differing(a, b) <= 0.001 * a.shape[0] * a.shape[1]
                assert np.abs(a.astype(int) - b).mean() < 0.05
                last.append(b)
        s = inc.render_stats
        assert s["full"] == 3 and s["partial"] == 12          # only the first image of each view is whole
        assert s["partial_px"] / s["partial"] < 0.5 * 640 * 480
        # Nothing changed: the same image again without drawing.
        before = dict(s)
        assert np.array_equal(inc.render(CAMS[0], k), last[0])
        assert inc.render_stats["partial"] == before["partial"] + 1
        assert inc.render_stats["partial_px"] == before["partial_px"]
        # Emptying the box changes the whole pile.
        for w in (whole, inc):
            w.empty_box()
        assert differing(whole.render(CAMS[1], k), inc.render(CAMS[1], k)) <= 0.001 * 640 * 480
    finally:
        whole.close()
        inc.close()


def test_incremental_redraws_the_whole_image_when_anything_else_moves():
    k = pinhole_from_vfov(320, 240, 58.0)
    whole = SimWorld(RIG, seed=2, render_config=RenderConfig(incremental=False))
    inc = SimWorld(RIG, seed=2)
    try:
        for w in (whole, inc):
            pour(w, (0.2, 0.125), 0.4)
        inc.render(CAMS[0], k)
        balls = []
        for w in (whole, inc):
            c = w.client_id
            vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.03, rgbaColor=[0, 0, 1, 1], physicsClientId=c)
            balls.append(pb.createMultiBody(0, -1, vis, basePosition=RIG.box_to_world([0.1, 0.1, 0.2]).tolist(),
                                            physicsClientId=c))
        full = inc.render_stats["full"]
        assert np.array_equal(whole.render(CAMS[0], k), inc.render(CAMS[0], k))
        assert inc.render_stats["full"] == full + 1
        for w, ball in zip((whole, inc), balls):
            pb.resetBasePositionAndOrientation(ball, RIG.box_to_world([0.3, 0.15, 0.2]).tolist(), [0, 0, 0, 1],
                                               physicsClientId=w.client_id)
        assert np.array_equal(whole.render(CAMS[0], k), inc.render(CAMS[0], k))
        assert inc.render_stats["full"] == full + 2
        # A different view of the same scene is drawn whole too.
        assert np.array_equal(whole.render(CAMS[1], k), inc.render(CAMS[1], k))
        assert inc.render_stats["full"] == full + 3
        # A colour is not part of what the kept views compare: forget_renders() makes the next image whole.
        for w in (whole, inc):
            pb.changeVisualShape(w.box_body, -1, rgbaColor=[0.1, 0.5, 0.1, 1], physicsClientId=w.client_id)
        inc.forget_renders()
        assert np.array_equal(whole.render(CAMS[1], k), inc.render(CAMS[1], k))
        assert inc.render_stats["full"] == full + 4
    finally:
        whole.close()
        inc.close()


def test_randomised_renders_are_never_incremental():
    world = SimWorld(RIG, seed=4, render_config=RenderConfig(randomise=True, incremental=True))
    try:
        assert not world.renders_incrementally
        k = pinhole_from_vfov(80, 60, 58.0)
        world.render(CAMS[0], k)
        world.render(CAMS[0], k)
        assert world.render_stats == {"full": 0, "partial": 0, "partial_px": 0}
    finally:
        world.close()
