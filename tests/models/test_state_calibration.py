"""benchmarks/state_calibration.py's arithmetic on synthetic fills: the biases and spreads it measures are the ones
put in, and its replay of the filter is exact where the numbers are."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import state_calibration as sc  # noqa: E402

from models.state_filter import Calibration  # noqa: E402

REALISED = {1: (0.10, 0.05), 2: (0.20, 0.10), 3: (0.30, 0.20)}
OFFSET = (0.002, 0.006)  # where every dump lands, from its realised point


def synthetic_fills(n_fills=6, dumps=14, image_bias=(-0.2, 0.001, -0.003), seed=0):
    """Fills whose dumps of 0.4-0.5 kg land exactly OFFSET from their position's realised point; the image
    estimate after each dump is the truth plus `image_bias` plus a little noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for f in range(n_fills):
        m, mom = 0.0, np.zeros(2)
        for k in range(1, dumps + 1):
            pos = int(rng.integers(1, 4))
            b = float(rng.uniform(0.4, 0.5))
            before = (m, None if m < 0.02 else tuple(mom / m))
            p = np.add(REALISED[pos], OFFSET)
            m, mom = m + b, mom + b * p
            after = (m, tuple(mom / m))
            noise = rng.normal(0, [0.01, 0.0005, 0.0005])
            img = (m + image_bias[0] + noise[0], (after[1][0] + image_bias[1] + noise[1],
                                                  after[1][1] + image_bias[2] + noise[2]))
            rows.append({"fill": f"1.1.{f}", "k": k, "pos": pos, "before": before, "after": after, "img_after": img})
    return rows


def test_it_measures_the_landing_offset_and_the_image_bias_put_in():
    m = sc.measure(synthetic_fills(), REALISED)
    for bias, sd in zip(m["landing_bias"], m["landing_sd"]):
        assert bias == pytest.approx(OFFSET, abs=1e-9) and sd == pytest.approx((0, 0), abs=1e-9)
    heavy = sc.EDGES.index(4.0)
    assert m["image_bias"][heavy] == pytest.approx((-0.2, 0.001, -0.003), abs=0.002)
    assert m["image_sd"][heavy][1] == pytest.approx(0.0005, rel=0.5)
    assert 0.4 < m["landed_kg"] < 0.5 and m["landed_sd_kg"] == pytest.approx(0.1 / 12 ** 0.5, rel=0.3)


def test_the_replay_with_exact_landings_is_better_than_the_biased_images():
    rows = synthetic_fills()
    m = sc.measure(rows, REALISED)
    m.pop("counts")
    r = sc.replay(rows, REALISED, Calibration(mass_edges_kg=sc.EDGES, image_inflation=4.0, **m))
    assert r["images_full"]["cog_rmse_mm"] > 2.5  # the images' 3 mm bias in y
    assert r["fused_full"]["cog_rmse_mm"] < 1.0
    dead = sc.replay(rows, REALISED, Calibration(mass_edges_kg=sc.EDGES, image_inflation=1e12, **m))
    # dead reckoning: only the dumps' masses, taken as their mean, are wrong; the de-biased images correct that
    assert r["fused_full"]["cog_rmse_mm"] < dead["fused_full"]["cog_rmse_mm"] < r["images_full"]["cog_rmse_mm"]
    assert dead["fused_full"]["n"] == r["fused_full"]["n"] > 0
