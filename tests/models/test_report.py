"""train's report.html in a real headless Chromium: the test states with the largest errors, as the networks see
them, with target and prediction written on each; every image loads, no console error."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np

from models.report import WORST_STATES
from tests.browser import browser  # noqa: F401  (the pytest fixture)


def test_report_shows_the_worst_test_states_as_the_networks_see_them(tiny_model, browser):
    m = json.loads((tiny_model / "metrics.json").read_text())
    cfg = json.loads((tiny_model / "config.json").read_text())
    html = (tiny_model / "report.html").read_text()
    n = min(WORST_STATES, m["n"])
    tiles = sorted((tiny_model / "plots").glob("worst_*.png"))
    assert len(tiles) == n and all(f'src="plots/{t.name}"' in html for t in tiles)

    target = np.array(m["scatter"]["target"])
    err = np.abs(np.array(m["scatter"]["model"]) - target).max(axis=1)
    shown = [float(x) for x in re.findall(r"max \|error\| ([0-9.]+) kg;", html)]
    assert np.allclose(shown, np.sort(err)[::-1][:n], atol=1e-4), "largest error first"
    h, w = cfg["preprocess"]["height"], cfg["preprocess"]["width"]
    for t in tiles:
        tile = cv2.imread(str(t), cv2.IMREAD_UNCHANGED)
        assert tile.ndim == 2, "grayscale, as the networks see it"
        views = len(cfg["views"])
        k, rest = divmod(tile.shape[1] - (views - 1) * 4, views * w)  # side by side, scaled up by a whole factor
        assert k >= 1 and rest == 0
        band = tile.shape[0] - h * k  # the text above them
        assert band > 30
        assert (tile[:band] < 128).sum() > 200, "target and prediction are written on the tile"

    page = browser.open((tiny_model / "report.html").as_uri())
    assert page.check(min_images=n + 8) >= n + 8  # the eight figures and the states
    sizes = page.page.evaluate("[...document.images].filter(i => i.src.includes('worst_'))"
                               ".map(i => [i.naturalWidth, i.naturalHeight])")
    assert len(sizes) == n and all(wd > 100 and ht > h for wd, ht in sizes)
