"""What the reports and `browse` draw of a cycle: the box's opening is the networks' ROI, pixel for pixel; the
thinned load trace keeps every cell's extremes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.data import read_run
from models.preprocess import roi_polygon as networks_roi
from orchestrator.display import box_of, load_trace, roi_polygon
from orchestrator.runformat.loads import read_cycle_loads


def test_the_opening_drawn_is_the_trapezoid_the_networks_crop_to(tiny_run):
    manifest, records, samples, _ = read_run(tiny_run)
    box = box_of(manifest)
    by_file = {(r["cycle_id"], im["file"]): im for r in records for im in r["images"]}
    n = 0
    for s in samples:
        for im in s.images:
            ours = roi_polygon(by_file[(im.path.parent.name, im.path.name)], box)
            assert np.allclose(ours, networks_roi(im, box), atol=0.01), im.path
            n += 1
    assert n >= 3 * len(samples)
    behind = dict(by_file[next(iter(by_file))], camera_pose={"position": [0.0, 0.0, 0.0],
                                                             "quaternion": [1.0, 0.0, 0.0, 0.0]})
    assert roi_polygon(behind, box) is None and roi_polygon(behind, None) is None


def test_the_thinned_trace_keeps_each_cells_extremes_and_the_windows(tiny_run):
    r = next(r for r in read_run(tiny_run)[1] if r["dump_index"] == 2)
    t, _, kg, _ = read_cycle_loads(tiny_run, r["cycle_id"])
    trace = load_trace(Path(tiny_run), r, bins=100)
    assert trace["samples"] == len(t) and abs(trace["duration_s"] - (t[-1] - t[0])) < 1e-3
    for c, cell in enumerate(trace["cells"]):
        tared = kg[:, c] - r["zero_kg"][c]
        assert len(cell["t"]) <= 200 and np.all(np.diff(cell["t"]) >= 0)
        assert abs(min(cell["kg"]) - tared.min()) < 1e-4 and abs(max(cell["kg"]) - tared.max()) < 1e-4
    w = trace["windows"]["after"]
    assert abs(w[0] - (r["stable_windows_s"]["after"][0] - t[0])) < 1e-3
