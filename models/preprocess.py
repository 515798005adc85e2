"""Paper section 3.2 for images: a trapezoid ROI of the box, grayscale I = 0.30 R + 0.59 G + 0.11 B, resize.

The ROI is computed, not drawn: the box's inner top rim (its four corners at the rim height, box frame) is projected
through each image's own camera pose and intrinsics. Everything inside the box (floor, inner walls, the pile, which
never rises above the rim) is seen through that opening, so the projected quadrilateral — a trapezoid in the
oblique views — is the region of interest; pixels outside it are set to 0. The image is then cropped to the ROI's
bounding box (so the resized image spends its pixels on the box) and resized by area averaging. A state's views are
stacked as channels in view-name order.

With `equalise` (`train --look-training equalise`, models/look_training.py) the ROI's pixels are then replaced by
their rank among the view's ROI pixels (histogram equalisation), which no monotonic change of brightness alters.
With `register` (`train --look-training register` and its combinations) the projected polygon is first moved onto
the box as photographed (models/register.py), inside `preprocess_rgb`, so that every caller (training, evaluate,
predict, plan, the closed-loop policy) registers alike from the same arguments.

Decoding 18 000 PNGs takes minutes, so preprocessed states are cached per run, keyed by the preprocessing config
(`PreprocessConfig.key`); a retrain or an evaluation only decodes images the cache has not seen.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.description import BoxGeometry
from drivers.types import project
from models.data import Sample, StateImage
from models.register import REGISTER_VERSION, register_polygon

#: Bump when the meaning of a cached array changes (the cache key includes it).
PREPROCESS_VERSION = 1
#: `PreprocessConfig.channel`'s choices: what a view's pixels hold, one array per view or (with "gray+neutral") two.
CHANNELS = ("gray", "neutral", "gray+neutral")
#: `neutrality`'s damping (grey levels added to the largest channel): a dark pixel's channels are mostly noise, and
#: without it a shadow of two or three levels would read as neutral as the limestone.
NEUTRAL_DAMPING = 8.0


@dataclass(frozen=True)
class PreprocessConfig:
    """Output size (px) and ROI margin; `gray_weights` are the paper's Eq. 1 (R, G, B); `equalise`: histogram
    equalisation of the ROI (`equalise_roi`); `register`: the ROI moved onto the box as photographed
    (`models.register.register_polygon`) before the crop."""

    height: int = 72
    width: int = 96
    margin_px: float = 3.0
    gray_weights: tuple[float, float, float] = (0.30, 0.59, 0.11)
    equalise: bool = False
    register: bool = False
    #: What a pixel of the ROI holds: "gray" (the paper's Eq. 1), "neutral" (`neutrality`: how grey-white it is,
    #: which a change of light or exposure leaves, where the grey level carries the shading), or "gray+neutral":
    #: both, as two arrays per view (grey first), so a network can take the shading where it helps.
    channel: str = "gray"

    def __post_init__(self) -> None:
        if self.channel not in CHANNELS:
            raise ValueError(f"preprocess.channel: {self.channel!r}; known: {', '.join(CHANNELS)}")

    @property
    def channels_per_view(self) -> int:
        """How many arrays one view gives: a state of V views is V × this channels of the networks' input."""
        return len(self.channel.split("+"))

    @property
    def key(self) -> str:
        """What the cache file is named by: every field that changes the array. `equalise`, `register` and
        `channel` enter only when not their defaults, so the caches written before they existed (and every default
        model's) keep their names; `register` as the fit's version after the first
        (`models.register.REGISTER_VERSION`)."""
        d = asdict(self)
        for flag in ("equalise", "register"):
            if not d[flag]:
                del d[flag]
        if d["channel"] == "gray":
            del d["channel"]
        if self.register and REGISTER_VERSION > 1:
            d["register"] = REGISTER_VERSION
        blob = json.dumps(dict(d, version=PREPROCESS_VERSION), sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


def rim_corners_world(box: BoxGeometry) -> np.ndarray:
    """The inner top rim's corners (4, 3) in the world (`BoxGeometry.rim_corners_world`)."""
    return box.rim_corners_world()


def roi_polygon(image: StateImage, box: BoxGeometry) -> np.ndarray:
    """The trapezoid ROI (4, 2) in pixels of one image."""
    return project(rim_corners_world(box), image.position, image.quaternion, image.intrinsics)


def preprocess_rgb(rgb: np.ndarray, polygon: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Mask outside the ROI, grayscale by Eq. 1 (or `neutrality`), crop to the ROI's bounding box, resize: uint8
    (height, width), or (2, height, width) for "gray+neutral" (each as the single channel's would be).
    `polygon` is the rim as the recorded (commanded) pose projects it; with `cfg.register` it is first moved onto
    the box in `rgb` (or kept, where the fit is poor: models/register.py)."""
    if cfg.register:
        polygon = register_polygon(rgb, polygon).polygon
    h, w = rgb.shape[:2]
    centre = polygon.mean(axis=0)
    grown = centre + (polygon - centre) * (1 + cfg.margin_px / max(1.0, np.linalg.norm(polygon - centre, axis=1).min()))
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(grown * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    x0, y0 = np.floor(grown.min(axis=0)).astype(int)
    x1, y1 = np.ceil(grown.max(axis=0)).astype(int)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1 + 1), min(h, y1 + 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError("the box is not in the image")
    # the channel of the ROI's bounding box only: per pixel, so the same values as of the whole image, for less
    part = rgb[y0:y1, x0:x1]
    outs = []
    for channel in cfg.channel.split("+"):
        if channel == "neutral":
            crop = neutrality(part)
        else:
            wr, wg, wb = cfg.gray_weights
            crop = wr * part[:, :, 0].astype(np.float32) + wg * part[:, :, 1] + wb * part[:, :, 2]
        crop *= mask[y0:y1, x0:x1]
        out = cv2.resize(crop, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
        out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        outs.append(equalise_roi(out) if cfg.equalise else out)
    return outs[0] if len(outs) == 1 else np.stack(outs)


def neutrality(rgb: np.ndarray) -> np.ndarray:
    """(h, w) float32 in [1, 255]: 255 × min(R, G, B) / (max(R, G, B) + `NEUTRAL_DAMPING`). The limestone is grey to
    white (near 255 in any light), the box red (about 25): light, shading and exposure scale a pixel's three
    channels together, which leaves the ratio, where the grey level moves with them. What it does not carry is the
    shading of the pile's slopes; a white balance error moves it (40 mired: white reads about 190). At least 1, so
    the ROI (pixels > 0 after the mask) stays the ROI."""
    r, g, b = rgb[:, :, 0], rgb[:, :, 1], rgb[:, :, 2]
    lo = np.minimum(np.minimum(r, g), b).astype(np.float32)   # channel by channel: a reduction over an axis of 3
    hi = np.maximum(np.maximum(r, g), b).astype(np.float32)   # was most of a preprocessed state's time
    return np.maximum(255.0 * lo / (hi + NEUTRAL_DAMPING), 1.0)


def equalise_roi(gray: np.ndarray) -> np.ndarray:
    """Histogram equalisation over the ROI's pixels (those > 0; outside stays 0): a pixel's new level is
    1 + 254 × the share of ROI pixels at or below its level. Any monotonic change of the levels (exposure, gamma,
    contrast) that keeps their order gives the same output."""
    roi = gray > 0
    if not roi.any():
        return gray
    hist = np.bincount(gray[roi], minlength=256)
    lut = np.rint(1 + 254 * np.cumsum(hist) / roi.sum()).astype(np.uint8)
    lut[0] = 0
    return lut[gray]


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    return bgr[:, :, ::-1]


def preprocess_image(image: StateImage, box: BoxGeometry, cfg: PreprocessConfig) -> np.ndarray:
    return preprocess_rgb(read_rgb(image.path), roi_polygon(image, box), cfg)


def stack_views(arrays: list[np.ndarray]) -> np.ndarray:
    """(views × channels per view, height, width): `preprocess_rgb`'s arrays of a state's views, in view order,
    each view's channels together."""
    return np.concatenate([a[None] if a.ndim == 2 else a for a in arrays])


def preprocess_state(images: tuple[StateImage, ...], box: BoxGeometry, cfg: PreprocessConfig) -> np.ndarray:
    """(views × channels per view, height, width) uint8: the state's views stacked as channels."""
    return stack_views([preprocess_image(im, box, cfg) for im in images])


# --- cache ------------------------------------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """`$PSPD_CACHE_DIR`, else `~/.cache/pspd-lab/preprocessed`: outside the runs, which stay as `collect` wrote
    them."""
    env = os.environ.get("PSPD_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "pspd-lab" / "preprocessed"


def _cache_file(cache_dir: Path, run_id: str, cfg: PreprocessConfig) -> Path:
    return cache_dir / f"{run_id}-{cfg.key}.npz"


def _read_cache(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as z:
            keys, images = z["keys"], z["images"]
    except (OSError, ValueError, KeyError):
        return {}
    return {str(k): images[i] for i, k in enumerate(keys)}


def _write_cache(path: Path, table: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = sorted(table)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as f:
        np.savez(f, keys=np.array(keys), images=np.stack([table[k] for k in keys]))
    os.replace(tmp, path)


def state_images(samples: list[Sample], box: BoxGeometry, cfg: PreprocessConfig, cache_dir: Path | None = None,
                 workers: int = 2, progress=None, stats: dict | None = None) -> np.ndarray:
    """(n, views × channels per view, height, width) uint8 for `samples`, from the per-run cache where it has them.

    `progress(done, total)` is called as images are decoded. Decoding runs in `workers` threads (OpenCV releases
    the GIL while it decodes and resizes). `stats`, if given, is filled with what it cost: "states" (of `samples`),
    "decoded_states" (with at least one image decoded from PNG), "cached_states" (every image from the cache),
    "decoded_images", and "written_runs" (the runs whose cache file was written: only those with a new image).
    """
    cache_dir = default_cache_dir() if cache_dir is None else Path(cache_dir)
    tables: dict[str, dict[str, np.ndarray]] = {}
    for run_id in sorted({s.run_id for s in samples}):
        tables[run_id] = _read_cache(_cache_file(cache_dir, run_id, cfg))
    todo: dict[tuple[str, str], StateImage] = {}
    for s in samples:
        for im in s.images:
            if im.key not in tables[s.run_id]:
                todo[(s.run_id, im.key)] = im
    if todo:
        items = list(todo.items())
        cv2.setNumThreads(1)
        done = 0
        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            for ((run_id, key), _), arr in zip(items, pool.map(lambda kv: preprocess_image(kv[1], box, cfg), items)):
                tables[run_id][key] = arr
                done += 1
                if progress is not None:
                    progress(done, len(items))
        for run_id in {r for r, _ in todo}:
            _write_cache(_cache_file(cache_dir, run_id, cfg), tables[run_id])
    if stats is not None:
        decoded = sum(1 for s in samples if any((s.run_id, im.key) in todo for im in s.images))
        stats.update(states=len(samples), decoded_states=decoded, cached_states=len(samples) - decoded,
                     decoded_images=len(todo), written_runs=sorted({r for r, _ in todo}))
    c = cfg.channels_per_view
    out = np.empty((len(samples), len(samples[0].images) * c, cfg.height, cfg.width), dtype=np.uint8)
    for i, s in enumerate(samples):
        for j, im in enumerate(s.images):
            out[i, j * c:(j + 1) * c] = tables[s.run_id][im.key]
    return out
