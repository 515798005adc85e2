"""The camera's look (drivers/sim/look.py): its configuration, that it is reproducible and independent of the pile,
that each effect changes the photographs the way it says, that the recorded pose stays the commanded one, and that
with the look off the images are today's, bit for bit."""

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.camera.sim import SimCamera
from drivers.description import CameraGeometry, RigDescription
from drivers.rigs.sim import SimRigConfig
from drivers.sim.look import PRESETS, Look, LookConfig, _responses, white_balance_gains
from drivers.sim.render import RenderConfig, look_at
from drivers.sim.world import SimWorld
from orchestrator.rigs import RigConfigError, load_rig_config

RIG = RigDescription()
GEOMETRY = CameraGeometry(width_px=96, height_px=72)
ROOT = Path(__file__).resolve().parents[3]
LIGHT, DIFFUSE = (0.4, -0.3, 1.0), 0.45


def pose():
    return look_at(RIG.box_to_world((0.2, -0.3, 0.45)), RIG.box_to_world((0.2, 0.125, 0.0)))


def camera(look: LookConfig, seed: int = 0) -> tuple[SimCamera, SimWorld]:
    world = SimWorld(RIG, seed=seed, render_config=RenderConfig(look=look))
    cam = SimCamera(world, pose, GEOMETRY)
    cam.connect()
    return cam, world


def grey_bands(levels=(30, 80, 150, 220), h=120, w=160) -> np.ndarray:
    """Vertical bands of one grey level each, (h, w, 3) uint8."""
    img = np.empty((h, w, 3), dtype=np.uint8)
    for i, v in enumerate(levels):
        img[:, i * w // len(levels):(i + 1) * w // len(levels)] = v
    return img


def developed(config: LookConfig, img: np.ndarray, n: int = 0, seed: int = 0) -> tuple[np.ndarray, object]:
    look = Look(config, seed, "camera")
    shot = look.shot(n, LIGHT, DIFFUSE)
    return look.develop(img, shot), shot


# ------------------------------------------------------------------ configuration
def test_the_look_is_off_by_default_and_presets_fill_what_is_not_given():
    assert not LookConfig().enabled and RenderConfig().look == LookConfig()
    lab = LookConfig(preset="lab")
    assert lab.enabled and lab.moves_view and lab.noise and lab.exposure_ev == PRESETS["lab"]["exposure_ev"]
    cam = LookConfig(preset="camera")
    assert cam.enabled and not cam.moves_view and cam.light_cone_deg == 0
    mine = LookConfig(preset="lab", noise=False, exposure_ev=1.0)
    assert not mine.noise and mine.exposure_ev == 1.0 and mine.light_cone_deg == PRESETS["lab"]["light_cone_deg"]
    # What the manifest holds reads back as the same look.
    assert LookConfig.model_validate(mine.model_dump(mode="json")) == mine


def test_the_varied_rig_file_turns_on_the_lab_preset():
    rig = load_rig_config(str(ROOT / "rigs" / "sim-varied.toml"))
    assert rig["render"]["look"]["preset"] == "lab" and rig["render"]["look"]["noise"] is True
    assert SimRigConfig.model_validate(rig).render.look == LookConfig(preset="lab")


def test_the_light_rig_file_moves_the_light_and_nothing_else():
    look = SimRigConfig.model_validate(load_rig_config(str(ROOT / "rigs" / "sim-light.toml"))).render.look
    assert look.moves_view and look.light_cone_deg == 30 and look.light_intensity == 0.3
    assert look == LookConfig(light_cone_deg=30, light_intensity=0.3)       # no noise, dust, exposure or pose


@pytest.mark.parametrize("look, field", [
    ({"preset": "studio"}, "render.look.preset"),
    ({"exposure": 0.5}, "render.look.exposure"),
    ({"exposure_ev": -0.5}, "render.look.exposure_ev"),
    ({"light_cone_deg": 90}, "render.look.light_cone_deg"),
    ({"response": "gamma"}, "render.look.response"),
    ({"dust_spots": 2.5}, "render.look.dust_spots"),
])
def test_a_bad_look_is_an_error_naming_the_field(look, field):
    with pytest.raises(ValidationError) as err:
        SimRigConfig.model_validate({"render": {"look": look}})
    assert field in str(err.value)


def test_a_bad_look_in_a_rig_file_names_file_and_key(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('backend = "sim"\n[render.look]\npreset = "lab"\nexposure_stops = 1\n')
    with pytest.raises(RigConfigError, match="render.look.exposure_stops") as err:
        load_rig_config(str(path))
    assert str(path) in str(err.value)


def test_randomise_and_a_look_together_are_refused():
    with pytest.raises(ValidationError, match="randomise and render.look"):
        RenderConfig(randomise=True, look=LookConfig(preset="camera"))
    assert RenderConfig(randomise=True).randomise


# ------------------------------------------------------------------ off, reproducible, independent
def test_look_off_gives_todays_images_bit_for_bit():
    cam, world = camera(LookConfig())
    plain = SimWorld(RIG, seed=0)
    assert cam.look is None
    for _ in range(2):
        assert np.array_equal(cam.capture().rgb, plain.render(pose(), cam.intrinsics))
    world.close()
    plain.close()


@pytest.mark.parametrize("response", ["srgb", "linear"])
def test_developing_without_an_effect_changes_no_pixel(response):
    """The response and the 12-bit ADC round-trip every 8-bit level: an effect at zero is no effect."""
    img = np.arange(256, dtype=np.uint8).repeat(3).reshape(16, 16, 3)
    out, shot = developed(LookConfig(response=response, pose_jitter_mm=1.0), img)
    assert shot.gains == (1.0, 1.0, 1.0) and np.array_equal(out, img)
    lin, from_adc = _responses(response)
    assert np.array_equal(from_adc[np.rint(lin * 4095).astype(int)], np.arange(256))


def test_same_seed_same_photographs_another_seed_others():
    runs = []
    for seed in (0, 0, 1):
        cam, world = camera(LookConfig(preset="lab"), seed=seed)
        runs.append([cam.capture().rgb for _ in range(2)])
        world.close()
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1]))
    assert not np.array_equal(runs[0][0], runs[0][1])            # each photograph draws its own
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_the_look_draws_nothing_from_the_worlds_streams():
    cam, world = camera(LookConfig(preset="lab"))
    streams = [world._rng, world._dig_rng, world._render_rng]
    before = [s.bit_generator.state for s in streams]
    cam.capture()
    cam.capture()
    assert [s.bit_generator.state for s in streams] == before
    world.close()


def test_each_effect_draws_the_same_whatever_else_is_on():
    alone = Look(LookConfig(exposure_ev=1.0), 3, "camera").shot(5, LIGHT, DIFFUSE)
    among = Look(LookConfig(preset="lab", exposure_ev=1.0), 3, "camera").shot(5, LIGHT, DIFFUSE)
    assert alone.ev == among.ev and alone.ev != 0


# ------------------------------------------------------------------ pose: recorded commanded, rendered moved
def test_the_recorded_pose_is_the_commanded_one_while_the_view_moves():
    cam, world = camera(LookConfig(pose_offset_mm=3.0, pose_offset_deg=0.5, pose_jitter_mm=1.0))
    moved = []
    for n in range(3):
        frame = cam.capture()
        assert frame.camera_pose.matrix() == pytest.approx(pose(), abs=1e-9)
        shot = cam.look.shot(n, world.render_config.light_direction, world.render_config.diffuse)
        view = cam.look.view(pose(), shot)
        # The photograph is the render from the moved pose (no sensor effect is on), not from the commanded one.
        assert np.array_equal(frame.rgb, world.render(view, cam.intrinsics))
        assert not np.array_equal(frame.rgb, world.render(pose(), cam.intrinsics))
        moved.append(np.linalg.norm(view[:3, 3] - pose()[:3, 3]))
    assert 0 < min(moved) and max(moved) < 0.03                    # millimetres, not centimetres
    assert not world.renders_incrementally                           # a jitter per photograph never repeats a view
    world.close()


def test_a_mounting_error_alone_keeps_incremental_rendering():
    cam, world = camera(LookConfig(preset="camera"))
    assert world.renders_incrementally
    offset = cam.look.pose_offset
    assert 0 < np.linalg.norm(offset[:3, 3]) < 0.02
    world.close()


# ------------------------------------------------------------------ the sensor's effects
def test_exposure_scales_the_light_within_its_bounds_and_clips_at_full_scale():
    lin, _ = _responses("srgb")
    img = grey_bands((60, 120))
    ratios = []
    for n in range(12):
        out, shot = developed(LookConfig(exposure_ev=1.0), img, n)
        assert -1.0 <= shot.ev <= 1.0
        ratio = lin[out[:, :40]].mean() / lin[60]
        assert ratio == pytest.approx(2 ** shot.ev, rel=0.03)
        ratios.append(ratio)
    assert min(ratios) < 0.8 and max(ratios) > 1.25                 # it varies, both ways
    up = next(n for n in range(12) if Look(LookConfig(exposure_ev=2.0), 0, "camera").shot(n, LIGHT, DIFFUSE).ev > 0.2)
    bright, _ = developed(LookConfig(exposure_ev=2.0), np.full((8, 8, 3), 240, np.uint8), up)
    assert (bright == 255).all()                                      # the sensor clips


def test_white_balance_moves_the_channel_ratios_as_the_colour_temperature_says():
    lin, _ = _responses("srgb")
    img = grey_bands((120,))
    rb = []
    for n in range(12):
        out, shot = developed(LookConfig(white_balance_mired=30.0), img, n)
        r, g, b = (lin[out[..., c]].mean() for c in range(3))
        want = white_balance_gains(shot.mired, 0.0)
        assert r / g == pytest.approx(want[0], rel=0.01) and b / g == pytest.approx(want[2], rel=0.01)
        if abs(shot.mired) > 5:                                       # (1 mired moves a channel 0.5 %: a level)
            assert (r > b) == (shot.mired > 0)                        # warmer light: redder
        rb.append(r / b)
    assert min(rb) < 0.9 < 1.1 < max(rb)
    g = white_balance_gains(15.0, 0.0)
    assert g[0] == pytest.approx(1.043, abs=0.002) and g[2] == pytest.approx(0.934, abs=0.002)


@pytest.mark.parametrize("response", ["srgb", "linear"])
def test_noise_variance_grows_with_the_signal_as_shot_and_read_noise_do(response):
    cfg = LookConfig(noise=True, full_scale_e=2000.0, read_noise_e=5.0, response=response)
    levels = (30, 80, 150, 220)
    img = grey_bands(levels)
    out, _ = developed(cfg, img)
    lin, _ = _responses(response)
    w = img.shape[1] // len(levels)
    variances = []
    for i, v in enumerate(levels):
        band = lin[out[:, i * w:(i + 1) * w]]
        s = lin[v] * cfg.full_scale_e
        want = (s + cfg.read_noise_e ** 2) / cfg.full_scale_e ** 2   # Poisson + read, in full-scale units
        assert band.var() == pytest.approx(want, rel=0.2)
        assert band.mean() == pytest.approx(lin[v], rel=0.01)         # noise adds no bias
        variances.append(band.var())
    assert variances == sorted(variances)
    if response == "linear":                                          # there the 8-bit levels show it directly
        dn = [out[:, i * w:(i + 1) * w].astype(float).var() for i in range(len(levels))]
        assert dn == sorted(dn)
    again, _ = developed(cfg, img)
    other, _ = developed(cfg, img, n=1)
    assert np.array_equal(out, again) and not np.array_equal(out, other)


def test_dust_darkens_a_few_soft_spots_the_same_in_every_photograph():
    cfg = LookConfig(dust_spots=4, dust_opacity=0.2, dust_radius=0.08)
    img = np.full((120, 160, 3), 200, np.uint8)
    a, _ = developed(cfg, img, 0)
    b, _ = developed(cfg, img, 7)
    assert np.array_equal(a, b) and (a <= img).all()
    dark = (a < img).any(axis=2)
    assert 0.01 < dark.mean() < 0.5
    assert a.min() >= 200 * (1 - 0.2) - 2                            # no spot removes more than its opacity


def test_the_light_moves_within_its_cone_and_dims_within_its_bounds():
    cfg = LookConfig(light_cone_deg=20.0, light_intensity=0.2)
    look = Look(cfg, 0, "camera")
    nominal = np.asarray(LIGHT)
    angles, scales = [], []
    for n in range(200):
        shot = look.shot(n, LIGHT, DIFFUSE)
        d = np.asarray(shot.light_direction)
        assert np.linalg.norm(d) == pytest.approx(np.linalg.norm(nominal))
        angles.append(math.degrees(math.acos(np.clip(d @ nominal / (nominal @ nominal), -1, 1))))
        scales.append(shot.diffuse / DIFFUSE)
    assert max(angles) <= 20.0 + 1e-9 and max(angles) > 17.0
    assert 0.8 <= min(scales) < 0.85 and 1.15 < max(scales) <= 1.2
    cam, world = camera(cfg)
    a, b = cam.capture().rgb, cam.capture().rgb
    assert not np.array_equal(a, b)                                   # the light is rendered: the shading moves
    world.close()


def test_identity_states_the_look():
    cam, world = camera(LookConfig(preset="lab"))
    look = cam.identity()["look"]
    assert look["preset"] == "lab" and look["enabled"] and look["noise"] is True
    assert look["light_cone_deg"] == PRESETS["lab"]["light_cone_deg"]
    assert len(look["pose_offset_drawn"]["position_mm"]) == 3
    world.close()
    off, world = camera(LookConfig())
    assert off.identity()["look"]["enabled"] is False and off.identity()["look"]["preset"] == "none"
    world.close()
