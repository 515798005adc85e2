"""Registering the ROI on the box as photographed (issue 20): `train --look-training register` (and its
combinations; `PreprocessConfig.register`).

A run records the camera pose it commanded; a real camera (and the simulated one with `render.randomise` or a look's
mounting error) takes the photograph from a slightly different pose, so the box sits a few pixels away from where
the commanded pose projects its rim, and the ROI cut there lets the white background and the box's outer rim into its
edge (docs/model-report.md, "Why a small pose error costs so much"). This module moves the projected rim polygon onto
the box in the photograph itself, before the crop, so every path that preprocesses (training, evaluate, predict,
plan, the closed-loop policy) registers alike: it needs nothing but the photograph and the commanded polygon, which
is all `models.preprocess.preprocess_rgb` is given.

What it matches. The box is red in every look (its colour varies by a few per cent, its brightness by an exposure
stop, but red stays red: `redness`), and nothing else on the rig is. Along an edge of the opening that the camera
looks *over the top of* (an "open" edge: the far side of an oblique view, every side of the overhead view) the
photograph shows, from inside out, the far inner wall (red), the rim's top (red, `RIM_WALL_FRACTION` of the box's
side wide) and then the table or the background (not red): a red-to-not-red step just outside the rim. Along a
"walled" edge the outer wall hangs below the rim, red too, so there is no step there to match. Which edges are open
is read from the photograph (a band 12–30 px outside the commanded rim is red there on a walled edge; no pose error
in the bounds below reaches it). The fit is a similarity (shift, rotation about the polygon's centre, scale) that
maximises the step's contrast on the open edges, red at the rim's middle on all of them: a coarse grid of shifts
(`COARSE_STEP_PX`) and rotations, then a pattern search that halves its steps, all inside `MAX_SHIFT_PX`,
`MAX_ROTATION_DEG` and `MAX_SCALE`, so a bad photograph cannot send the ROI off.

When it falls back to the commanded polygon (`Registration.fell_back`, with its reason): fewer than two open edges
that are not parallel (a shift along them is then not seen), or a best contrast below `MIN_CONTRAST` (the step is not
there: something covers the rim, the photograph is black or saturated, the box is not where the pose says by more
than the bounds).

Why a similarity: the pose errors are a few millimetres and tenths of a degree at about 0.6 m, which move the image
by a few pixels and turn it by a fraction of a degree; the change of perspective they bring is well under a pixel at
the polygon's corners.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

#: Bump when the fit changes what it returns: the preprocessing cache's key carries it (`PreprocessConfig.key`), so a
#: cache of registered crops is never read by a different fit.
REGISTER_VERSION = 1
#: The rim's width as a fraction of the box's inner length and width (the default box: 6 mm walls, 0.40 × 0.25 m):
#: where the rim's outer edge lies, in the plane of the opening, from the inner polygon. Only the template's step
#: position depends on it (a wrong width moves the matched step by its error, at most a pixel or two here).
RIM_WALL_FRACTION = (0.006 / 0.40, 0.006 / 0.25)
#: Search bounds: a shift per image axis (px), a rotation (deg) and a scale (fraction), about the polygon's centre.
#: The `randomise` defaults (3 mm, 0.5° per axis) move the box by about 4.5 px s.d.; STRONG's mounting error by 9 px.
MAX_SHIFT_PX = 20.0
MAX_ROTATION_DEG = 2.0
MAX_SCALE = 0.03
MAX_KEYSTONE = 0.06
COARSE_STEP_PX = 2.0
COARSE_ROTATIONS_DEG = (-1.5, -0.75, 0.0, 0.75, 1.5)
#: The pattern search's levels: steps of 1 px (0.5°, 1 % scale) halved after each.
_PATTERN_LEVELS = 5
#: Below this contrast (the blurred redness just inside the rim's outer edge minus just outside, on the open edges;
#: 0.68 for a clean step, 0.59–0.67 on the photographs of every look measured) the step is not where the fit put it
#: and the commanded polygon is kept.
MIN_CONTRAST = 0.5
#: An edge is open when less than this share of a band 12–30 px outside the commanded rim is red.
OPEN_MAX_RED = 0.3
_SAMPLES_PER_EDGE, _COARSE_SAMPLES_PER_EDGE = 48, 16
#: The redness is blurred (Gaussian, this s.d. in px) so that the step has a slope the search can centre on (a sharp
#: step scores the same anywhere within a pixel or two of it); its two sides are sampled this far inside and outside
#: the rim's outer edge. A clean step then scores 2 Φ(1) − 1 = 0.68.
_BLUR_SD_PX = 1.5
_STEP_PX = 1.5
_OPEN_BAND_PX = (12.0, 30.0)


@dataclass(frozen=True)
class Registration:
    """The registered polygon (4, 2) and how it was found: the similarity (`shift_px` (x, y), `rotation_deg`,
    `scale`), the open edges, the best `contrast`, and `fell_back` (None, or why the commanded polygon was kept)."""

    polygon: np.ndarray
    shift_px: tuple[float, float]
    rotation_deg: float
    scale: float
    open_edges: tuple[int, ...]
    contrast: float
    fell_back: str | None


def redness(rgb: np.ndarray) -> np.ndarray:
    """(h, w) float32 in [0, 1]: how red each pixel is, R above the larger of G and B, 0 at a margin of 15 levels and
    1 from 60. Exposure moves the three channels together and white balance by a few per cent, so the box stays
    red (its R is several times its G and B) and the grey table and white background stay below it."""
    r = rgb[:, :, 0].astype(np.float32)
    m = np.maximum(rgb[:, :, 1], rgb[:, :, 2]).astype(np.float32)
    return np.clip((r - m - 15.0) / 45.0, 0.0, 1.0)


def _outward(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge i (corner i → i+1): its start, its direction (unit) and its outward normal (unit, away from the
    centre)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    d = b - a
    d = d / np.linalg.norm(d, axis=1, keepdims=True).clip(1e-9)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    centre = polygon.mean(axis=0)
    flip = np.einsum("ij,ij->i", (a + b) / 2 - centre, n) < 0
    n[flip] *= -1
    return a, d, n


def _rim_width_px(polygon: np.ndarray) -> np.ndarray:
    """The rim's width (px) beside each edge, in the image: the wall fraction of the adjacent sides' lengths (edge i
    runs along box x for even i, so its rim is `RIM_WALL_FRACTION[1]` of the neighbouring sides)."""
    lengths = np.linalg.norm(np.roll(polygon, -1, axis=0) - polygon, axis=1)
    across = (np.roll(lengths, 1) + np.roll(lengths, -1)) / 2      # the sides that run across edge i
    return across * np.array([RIM_WALL_FRACTION[(i + 1) % 2] for i in range(4)])


def _bilinear(img: np.ndarray, pts: np.ndarray, nearest: bool = False) -> np.ndarray:
    """`img` at (..., 2) points (x, y), bilinear (or the nearest pixel: a quarter of the work, for the coarse
    grid, whose steps are wider than a pixel); 0 outside the image."""
    h, w = img.shape
    x, y = pts[..., 0], pts[..., 1]
    if nearest:
        xi, yi = np.rint(x).astype(np.intp), np.rint(y).astype(np.intp)
        inside = (xi >= 0) & (yi >= 0) & (xi < w) & (yi < h)
        return np.where(inside, img[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], 0.0)
    x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    fx, fy = x - x0, y - y0
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    # the four neighbours by flat index (one `take` each: a quarter of 2-D fancy indexing's time, the same values)
    i = np.clip(y0, 0, h - 2) * w + np.clip(x0, 0, w - 2)
    flat = img.ravel()
    v = (flat.take(i) * (1 - fx) * (1 - fy) + flat.take(i + 1) * fx * (1 - fy)
         + flat.take(i + w) * (1 - fx) * fy + flat.take(i + w + 1) * fx * fy)
    return np.where(inside, v, 0.0)


def _edge_points(polygon: np.ndarray, offsets: np.ndarray, edges, samples: int = _SAMPLES_PER_EDGE,
                 outward: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Points along `edges` (the middle 80 % of each), moved outward by `offsets[i]` px: (len(edges), samples, 2).
    `outward`: `_outward(polygon)`, where the caller has it already."""
    a, d, n = _outward(polygon) if outward is None else outward
    lengths = np.linalg.norm(np.roll(polygon, -1, axis=0) - polygon, axis=1)
    t = np.linspace(0.1, 0.9, samples)
    return np.stack([a[i] + np.outer(t * lengths[i], d[i]) + offsets[i] * n[i] for i in edges])


def _transform(pts: np.ndarray, centre: np.ndarray, params: np.ndarray) -> np.ndarray:
    """`pts` (n, 2) under each transform of `params` (k, 6: shift x, shift y, rotation deg, scale, keystone x, y)
    about `centre`: (k, n, 2). The keystone is the perspective row of a homography, per 1000 px from the centre (a
    rotation θ of the camera about an image axis gives about 1000 θ / f: 0.02 for 0.5° at f = 433 px)."""
    params = np.atleast_2d(np.asarray(params, dtype=float))
    th = np.radians(params[:, 2])
    c, sn, s = np.cos(th)[:, None], np.sin(th)[:, None], params[:, 3][:, None]
    q = pts - centre
    if params[:, 4:].any():
        wgt = 1.0 + (params[:, 4][:, None] * q[:, 0] + params[:, 5][:, None] * q[:, 1]) / 1000.0
        x = centre[0] + s * (c * q[:, 0] - sn * q[:, 1]) / wgt + params[:, 0][:, None]
        y = centre[1] + s * (sn * q[:, 0] + c * q[:, 1]) / wgt + params[:, 1][:, None]
    else:                       # no keystone: the division by exactly 1 left out (the same values)
        x = centre[0] + s * (c * q[:, 0] - sn * q[:, 1]) + params[:, 0][:, None]
        y = centre[1] + s * (sn * q[:, 0] + c * q[:, 1]) + params[:, 1][:, None]
    return np.stack([x, y], axis=-1)


def _coarse_objective(red: np.ndarray, centre: np.ndarray, templates, grid: np.ndarray) -> np.ndarray:
    """`score`'s objective on the coarse grid (shift x, shift y, rotation; (len(grid), len(grid), rotations)),
    nearest pixel: each template point is turned once per rotation, rounded, and read at every grid shift from a
    zero-padded copy of `red` (the shifts are whole pixels, so rounding then shifting is rounding the shifted point).
    The same samples as transforming all 2 205 candidates (their float32 means summed in another order), at a
    fraction of the arithmetic: this grid was most of a registration's time."""
    g = np.rint(grid).astype(np.intp)
    assert np.array_equal(g, grid), "the coarse grid's shifts are whole pixels"
    h, w = red.shape
    out = np.zeros((len(grid), len(grid), len(COARSE_ROTATIONS_DEG)))
    weights = (1.0, -1.0, 0.25)
    params = np.array([[0.0, 0.0, rot, 1.0, 0.0, 0.0] for rot in COARSE_ROTATIONS_DEG])
    turned = np.rint(_transform(np.concatenate(templates), centre, params)).astype(np.intp)    # (rotations, n, 2)
    xs, ys = turned[..., 0], turned[..., 1]
    pad = int(max(0, -xs.min(), -ys.min(), xs.max() - w + 1, ys.max() - h + 1)) + int(np.abs(g).max()) + 1
    padded = np.pad(red, pad)
    for k in range(len(COARSE_ROTATIONS_DEG)):
        xi, yi = xs[k] + pad, ys[k] + pad
        # samples (points, shift x, shift y)
        v = padded[yi[:, None, None] + g[None, None, :], xi[:, None, None] + g[None, :, None]]
        start = 0
        for t, wgt in zip(templates, weights):
            out[:, :, k] += wgt * v[start:start + len(t)].mean(axis=0)
            start += len(t)
    return out


def register_polygon(rgb: np.ndarray, polygon: np.ndarray) -> Registration:
    """The commanded rim polygon (4, 2) moved onto the box in `rgb` (h, w, 3 uint8), or kept (see the module)."""
    polygon = np.asarray(polygon, dtype=float)
    # Only the pixels the search can reach: the polygon's bounding box, grown by the bounds and the bands.
    h, w = rgb.shape[:2]
    reach = MAX_SHIFT_PX + _OPEN_BAND_PX[1] + 16
    x0, y0 = (max(0, int(v)) for v in np.floor(polygon.min(axis=0) - reach))
    x1, y1 = int(min(w, np.ceil(polygon[:, 0].max() + reach))), int(min(h, np.ceil(polygon[:, 1].max() + reach)))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return Registration(polygon, (0.0, 0.0), 0.0, 1.0, (), 0.0, "the box is not in the image")
    origin = np.array([x0, y0], dtype=float)
    red = redness(rgb[y0:y1, x0:x1])
    polygon = polygon - origin
    rim = _rim_width_px(polygon)
    geom = _outward(polygon)
    band = np.stack([_edge_points(polygon, rim + o, range(4), outward=geom) for o in np.linspace(*_OPEN_BAND_PX, 7)],
                    axis=1)
    outside_red = _bilinear(red, band).mean(axis=(1, 2))
    open_edges = tuple(int(i) for i in np.flatnonzero(outside_red < OPEN_MAX_RED))
    keep = Registration(polygon + origin, (0.0, 0.0), 0.0, 1.0, open_edges, 0.0, None)
    a, d, _ = geom
    crossing = any(abs(d[i, 0] * d[j, 1] - d[i, 1] * d[j, 0]) > 0.5 for i in open_edges for j in open_edges)
    if not crossing:
        return replace(keep, fell_back="fewer than two open edges that are not parallel")
    centre = polygon.mean(axis=0)
    red = cv2.GaussianBlur(red, (0, 0), _BLUR_SD_PX)
    templates = {}
    for n in (_COARSE_SAMPLES_PER_EDGE, _SAMPLES_PER_EDGE):
        templates[n] = (_edge_points(polygon, rim - _STEP_PX, open_edges, n, geom).reshape(-1, 2),
                        _edge_points(polygon, rim + _STEP_PX, open_edges, n, geom).reshape(-1, 2),
                        _edge_points(polygon, rim / 2, range(4), n, geom).reshape(-1, 2))
    samples = _COARSE_SAMPLES_PER_EDGE

    def score(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(objective, contrast) of each row of `params` (k, 6): the step's contrast on the open edges, plus a
        quarter of the redness at the rim's middle on every edge (which keeps the fit off a step further out).
        The three templates go through one transform and one look-up (the same arithmetic per point)."""
        inner, outer, middle = templates[samples]
        nearest = samples == _COARSE_SAMPLES_PER_EDGE
        pts = np.concatenate([inner, outer, middle])
        v = _bilinear(red, _transform(pts, centre, params), nearest)
        a, b = len(inner), len(inner) + len(outer)
        r_in, r_out, r_mid = v[:, :a].mean(axis=1), v[:, a:b].mean(axis=1), v[:, b:].mean(axis=1)
        return r_in - r_out + 0.25 * r_mid, r_in - r_out

    lo = np.array([-MAX_SHIFT_PX, -MAX_SHIFT_PX, -MAX_ROTATION_DEG, 1 - MAX_SCALE, -MAX_KEYSTONE, -MAX_KEYSTONE])
    if len(open_edges) < 4:     # a keystone tilts the walled edge, which nothing in the photograph then holds
        lo[4:] = 0.0
    hi = -lo + np.array([0, 0, 0, 2, 0, 0])
    grid = np.arange(-MAX_SHIFT_PX, MAX_SHIFT_PX + 1e-9, COARSE_STEP_PX)
    tx, ty, rot = np.meshgrid(grid, grid, COARSE_ROTATIONS_DEG, indexing="ij")
    zero = np.zeros(tx.size)
    coarse = np.stack([tx.ravel(), ty.ravel(), rot.ravel(), np.ones(tx.size), zero, zero], axis=1)
    objective = _coarse_objective(red, centre, templates[samples], grid).ravel()
    identity = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    best = coarse[int(np.argmax(objective))] if objective.max() > score(identity)[0][0] + 1e-9 else identity
    samples = _SAMPLES_PER_EDGE
    best_s = float(score(best)[0][0])
    # Pattern search: all twelve one-axis moves at once, the best taken while it improves; then halve the steps.
    steps = np.array([COARSE_STEP_PX / 2, COARSE_STEP_PX / 2, 0.5, 0.01, 0.01, 0.01])
    moves = np.concatenate([np.diag(steps), -np.diag(steps)])
    if len(open_edges) < 4:     # the keystone's moves are clipped to no move: never better than staying, not scored
        moves = moves[np.abs(moves[:, 4:]).sum(axis=1) == 0]
    for _ in range(_PATTERN_LEVELS):
        for _ in range(20):
            cand = np.clip(best + moves, lo, hi)
            s = score(cand)[0]
            k = int(np.argmax(s))
            if s[k] <= best_s + 1e-9:
                break
            best, best_s = cand[k], float(s[k])
        moves = moves / 2
    best = tuple(float(v) for v in best)
    contrast = float(score(np.array(best))[1][0])
    out = Registration(_transform(polygon, centre, np.array(best))[0] + origin, (best[0], best[1]), best[2], best[3],
                       open_edges, contrast, None)
    if contrast < MIN_CONTRAST:
        return replace(keep, contrast=contrast, fell_back=f"contrast {contrast:.2f} below {MIN_CONTRAST}")
    return out

