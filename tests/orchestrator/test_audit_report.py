"""`audit --report` in a real headless Chromium: the photographs of the worst fill first, each state's views with
the box's opening outlined, the load trace beside them; every image loads, no console error.

On a private copy of the session's collected run (real renders and camera poses), with one fill damaged.
"""

from __future__ import annotations

import re
import shutil

import cv2

from orchestrator.audit.cli import audit_main
from orchestrator.audit.photos import PHOTO_FILLS, PHOTOS
from orchestrator.runformat.layout import RunLayout
from tests.browser import browser  # noqa: F401  (the pytest fixture)


def _orange(jpeg_path) -> int:
    """Pixels of the outline's orange in a thumbnail (the box is red, the floor grey, the pile white)."""
    bgr = cv2.imread(str(jpeg_path)).astype(int)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    return int(((r > 200) & (g > 90) & (g < 190) & (b < 90)).sum())


def test_report_shows_the_worst_fill_first_with_its_states_outlined_and_loads(tiny_run, tmp_path, browser):
    run = shutil.copytree(tiny_run, tmp_path / tiny_run.name)
    lay = RunLayout(run)
    recs = sorted(lay.iter_records(), key=lambda r: r["index"])
    fills = list(dict.fromkeys(r["fill_id"] for r in recs))
    victim_fill = fills[-1]
    victim = [r for r in recs if r["fill_id"] == victim_fill][-1]
    (lay.cycle_dir(victim["cycle_id"]) / "after_overhead.png").unlink()

    out = tmp_path / "report"
    assert audit_main([str(run), "--report", str(out)]) == 1
    page_dir = out / run.name
    html = (page_dir / "index.html").read_text()
    assert "http" not in html and "<script" not in html
    shown = re.findall(r"<h3>fill ([^:]+):", html)
    assert shown[0] == victim_fill and len(shown) == min(PHOTO_FILLS, len(fills))
    assert "after_overhead.png missing or unreadable" in html
    states = sum(1 + sum(1 for r in recs if r["fill_id"] == f) for f in shown)  # the tare, then each dump
    thumbs = sorted((page_dir / PHOTOS).iterdir())
    assert len(thumbs) == 3 * states - 1  # three views per state, one photograph gone
    assert all(_orange(p) > 50 for p in thumbs), "every thumbnail has the box's opening outlined"
    assert html.count("aria-label='load trace'") == states - len(shown)
    size_kb = sum(p.stat().st_size for p in page_dir.rglob("*") if p.is_file()) / 1e3
    assert size_kb < 1500, f"report of {size_kb:.0f} kB"

    page = browser.open((page_dir / "index.html").as_uri())
    assert page.check(min_images=len(thumbs)) >= len(thumbs)
    heights = page.page.evaluate("[...document.querySelectorAll('.states img')].map(i => i.naturalHeight)")
    assert len(heights) == len(thumbs) and min(heights) > 50
