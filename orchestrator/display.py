"""What the audit report and the run browser show of a cycle: where the box's opening lies in each photograph, a
thumbnail with it drawn, and the cycle's load trace thinned to what a screen can show.

The opening is the trapezoid the networks crop to (models/preprocess.py, paper section 3.2): the box's inner top
rim, its four corners at rim height in the box frame, projected through the photograph's own camera pose and
pinhole intrinsics (OpenCV camera frame: z forward, x right, y down; quaternions [x, y, z, w] as in the records).
The orchestrator imports no model code, so the projection is written here as well; a test holds the two to each
other on a collected run's photographs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.description import BoxGeometry
from drivers.types import project
from orchestrator.runformat.loads import read_cycle_loads

#: The outline drawn on thumbnails (BGR): an orange that stands out on the grey limestone and the box's walls.
ROI_BGR = (0, 140, 255)
#: Thinned load traces keep the lowest and the highest sample of each bin (an envelope), so ringing stays visible.
TRACE_BINS = 160


def box_of(manifest: dict | None) -> BoxGeometry | None:
    """The box of a run's rig description, or None where the manifest has none usable."""
    try:
        return BoxGeometry.model_validate(manifest["rig"]["description"]["box"])
    except (KeyError, TypeError, ValueError):
        return None


def roi_polygon(image: dict, box: BoxGeometry | None) -> list[list[float]] | None:
    """The box's opening in one photograph of a record's `images` list: four pixel corners [u, v], counter-clockwise
    from above cell 1; None where the record has no usable camera or a rim corner lies behind the camera."""
    if box is None:
        return None
    try:
        pose, k = image["camera_pose"], image["intrinsics"]
        uv = project(box.rim_corners_world(), pose["position"], pose["quaternion"],
                     {n: float(k[n]) for n in ("fx", "fy", "cx", "cy")})
    except (KeyError, TypeError, ValueError):
        return None
    return uv.round(2).tolist()


def thumbnail(path: Path, polygon: list[list[float]] | None, width: int = 160, quality: int = 72) -> bytes:
    """A JPEG `width` pixels wide of the photograph at `path`, with the opening outlined where `polygon` is given.
    Raises ValueError for a file that does not decode."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    h, w = bgr.shape[:2]
    scale = width / w
    small = cv2.resize(bgr, (width, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    if polygon is not None:
        pts = np.round(np.asarray(polygon) * scale * 16).astype(np.int32)  # 4 fractional bits (shift=4)
        cv2.polylines(small, [pts], True, ROI_BGR, thickness=max(1, round(width / 160)), lineType=cv2.LINE_AA,
                      shift=4)
    ok, data = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"{path}: could not encode a thumbnail")
    return data.tobytes()


def _envelope(t: np.ndarray, x: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Per bin of samples, its lowest and highest value in time order: at most 2 × bins points of (t, x)."""
    n = len(t)
    if n <= 2 * bins:
        return t, x
    edges = np.linspace(0, n, bins + 1).astype(int)
    keep = []
    for a, b in zip(edges[:-1], edges[1:]):
        lo, hi = a + int(np.argmin(x[a:b])), a + int(np.argmax(x[a:b]))
        keep += [lo, hi] if lo <= hi else [hi, lo]
    keep = np.asarray(keep)
    return t[keep], x[keep]


def load_trace(run: Path, record: dict, bins: int = TRACE_BINS) -> dict:
    """The cycle's tared load per cell (kg − zero line) over its samples, thinned to an envelope of `bins` bins,
    with its stable windows; times in s from the first sample. Raises OSError, KeyError or ValueError for a
    loads.npz that is missing or does not decode."""
    loads = read_cycle_loads(run, record["cycle_id"])
    t = np.asarray(loads.time_s, dtype=float)
    kg = np.asarray(loads.kg, dtype=float)
    zero = np.asarray(record.get("zero_kg") or np.zeros(kg.shape[1]), dtype=float)
    t0 = float(t[0]) if len(t) else 0.0
    cells = []
    for c in range(kg.shape[1]):
        tc, xc = _envelope(t - t0, kg[:, c] - zero[c], bins)
        # 1 ms (a sample period at 1 kHz) and 0.1 g (below a code of the converter) are what a plot can show.
        cells.append({"t": tc.round(3).tolist(), "kg": xc.round(4).tolist()})
    windows = {phase: None if not span else [round(span[0] - t0, 4), round(span[1] - t0, 4)]
               for phase, span in (record.get("stable_windows_s") or {}).items()}
    return {"cells": cells, "windows": windows, "duration_s": round(float(t[-1] - t0), 4) if len(t) else 0.0,
            "samples": int(len(t)), "overload": bool(np.asarray(loads.overload).any())}
