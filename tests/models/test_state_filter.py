"""The fused state's filter (models/state_filter.py): it follows noiseless images, dead-reckons through useless
ones, weighs the two by their variances in between, and its calibration file is checked field by field."""

from __future__ import annotations

import json
import math

import pytest

from models.state_filter import TARE, Belief, Calibration, CalibrationError, load_calibration, predict, update

EDGES = (0.0, 1.0, 100.0)


def cal(image_sd=(0.1, 0.005, 0.005), landing_sd=(0.01, 0.01), image_bias=(0.0, 0.0, 0.0),
        landing_bias=(0.0, 0.0), landed_sd=0.05, inflation=1.0) -> Calibration:
    return Calibration(mass_edges_kg=EDGES, image_bias=(image_bias,) * 2, image_sd=(image_sd,) * 2,
                       landing_bias=(landing_bias,) * 2, landing_sd=(landing_sd,) * 2, landed_kg=0.4,
                       landed_sd_kg=landed_sd, image_inflation=inflation)


def fill(c: Calibration, dumps, images):
    """Tare, then for each dump: predict at its point, update with the image said after it."""
    b = TARE
    for p, (m, cog) in zip(dumps, images):
        b = predict(b, p, c)
        b = update(b, m, cog, c)
    return b


DUMPS = [(0.20, 0.10), (0.10, 0.15), (0.30, 0.08), (0.20, 0.125)]
WRONG = [(1.0, (0.25, 0.20))] * 4  # an image estimate far from where the dumps went


def test_the_first_dump_puts_the_cog_at_its_landing_point():
    b = predict(TARE, (0.2, 0.1), cal(landing_bias=(0.001, 0.01)))
    assert b.mass_kg == pytest.approx(0.4) and b.cog_m == pytest.approx((0.201, 0.11))
    assert b.var_cog == pytest.approx((1e-4, 1e-4)) and b.var_mass == pytest.approx(0.05 ** 2)


def test_dead_reckoning_is_the_mass_weighted_mean_of_the_landing_points():
    b = TARE
    for p in DUMPS:
        b = predict(b, p, cal())
    assert b.mass_kg == pytest.approx(1.6)
    assert b.cog_m == pytest.approx((0.2, (0.10 + 0.15 + 0.08 + 0.125) / 4))
    # each dump's scatter averages out: the variance shrinks below one dump's
    assert all(v < 1e-4 for v in b.var_cog)


def test_with_noiseless_images_it_follows_the_images():
    b = fill(cal(image_sd=(0.0, 0.0, 0.0)), DUMPS, WRONG)
    assert b.mass_kg == pytest.approx(1.0) and b.cog_m == pytest.approx((0.25, 0.20))
    assert b.var_cog == pytest.approx((0.0, 0.0))


def test_with_huge_image_noise_it_dead_reckons():
    b = fill(cal(image_sd=(1e6, 1e6, 1e6)), DUMPS, WRONG)
    assert b.mass_kg == pytest.approx(1.6, abs=1e-6)
    assert b.cog_m == pytest.approx((0.2, 0.11375), abs=1e-6)
    inflated = fill(cal(inflation=1e12), DUMPS, WRONG)  # the inflation factor does the same
    assert inflated.cog_m == pytest.approx((0.2, 0.11375), abs=1e-6)


def test_in_between_the_weights_are_the_variances():
    prior = Belief(2.0, 0.01, (0.2, 0.1), (4e-6, 1e-6))
    post = update(prior, 2.0, (0.21, 0.11), cal(image_sd=(0.1, 0.002, 0.002)))
    # x: prior variance = image variance → halfway; y: prior 4× more certain → a fifth of the way
    assert post.cog_m == pytest.approx((0.205, 0.102))
    assert post.var_cog == pytest.approx((2e-6, 0.8e-6))


def test_the_image_bias_is_removed():
    prior = Belief(2.0, 0.01, (0.2, 0.1), (1.0, 1.0))  # an uninformative prior: the corrected image wins
    post = update(prior, 2.3, (0.2, 0.1), cal(image_bias=(0.3, 0.0, -0.004), image_sd=(1e-6, 1e-6, 1e-6)))
    assert post.mass_kg == pytest.approx(2.0) and post.cog_m == pytest.approx((0.2, 0.104))


def test_a_belief_round_trips_through_its_record_the_tare_too():
    for b in (TARE, Belief(2.0, 0.01, (0.2, 0.1), (4e-6, 1e-6))):
        rec = json.loads(json.dumps(b.record()).replace("Infinity", "null"))
        assert Belief.from_record(rec) == b
    assert math.isinf(Belief.from_record({"mass_kg": 0.0, "cog_m": None, "var": [0.0, None, None]}).var_cog[0])


def test_the_calibration_round_trips_and_bad_fields_are_named(tmp_path):
    c = cal()
    f = tmp_path / "c.json"
    f.write_text(json.dumps(c.to_json()))
    assert load_calibration(f) == c
    with pytest.raises(CalibrationError, match="image_sd: 2 rows"):
        Calibration(mass_edges_kg=EDGES, image_bias=((0, 0, 0),) * 2, image_sd=((0, 0, 0),), landing_bias=((0, 0),) * 2,
                    landing_sd=((0, 0),) * 2, landed_kg=0.4, landed_sd_kg=0.1)
    bad = c.to_json()
    del bad["landed_kg"]
    f.write_text(json.dumps(bad))
    with pytest.raises(CalibrationError, match=f"{f}: landed_kg"):
        load_calibration(f)
    f.write_text("{}")
    with pytest.raises(CalibrationError, match="format"):
        load_calibration(f)
