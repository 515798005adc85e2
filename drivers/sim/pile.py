"""The settled pile in the box as a mass map on a height-field grid (box frame, kg per cell).

Why a mass map: settled dumps are baked out of the particle simulation so the cost per dump stays flat as the box
fills (/work/shared/reference/granular-sim.md); the mass map keeps the exact truth (total mass, centre of gravity,
corner loads) and the surface the next dump lands on, height = mass / (bulk density × cell area).
Grid: `nx` cells along box x (length), `ny` along box y (width); array index [iy, ix]; cell centres at
((ix + ½)·dx, (iy + ½)·dy). The walls are closed boundaries: relaxation never moves mass across them.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.description import BoxGeometry
from drivers.sim.material import MaterialConfig

G = 9.81


class Pile:
    """Mass map of the material in the box, with slope relaxation to the angle of repose and load-cell statics."""

    def __init__(self, box: BoxGeometry, material: MaterialConfig, cell_m: float = 0.005,
                 kernel_radii: float = 2.0) -> None:
        self.box = box
        self.material = material
        self.nx = max(2, round(box.length_m / cell_m))
        self.ny = max(2, round(box.width_m / cell_m))
        self.dx = box.length_m / self.nx
        self.dy = box.width_m / self.ny
        self.x_m = (np.arange(self.nx) + 0.5) * self.dx
        self.y_m = (np.arange(self.ny) + 0.5) * self.dy
        self.mass = np.zeros((self.ny, self.nx))
        # Height per kg in a cell: 1 / (ρ_bulk · A_cell).
        self._h_per_kg = 1.0 / (material.bulk_density_kg_m3 * self.dx * self.dy)
        self.kernel_radii = kernel_radii
        self.version = 0

    @property
    def cell_area_m2(self) -> float:
        return self.dx * self.dy

    def heights_m(self) -> np.ndarray:
        """(ny, nx) surface height above the box floor, m."""
        return self.mass * self._h_per_kg

    @property
    def mass_kg(self) -> float:
        return float(self.mass.sum())

    def cog_m(self) -> tuple[float, float] | None:
        """Centre of gravity [x, y] in the box frame (m), or None when empty."""
        m = self.mass_kg
        if m <= 1e-12:
            return None
        return float((self.mass.sum(axis=0) * self.x_m).sum() / m), float((self.mass.sum(axis=1) * self.y_m).sum() / m)

    def empty(self) -> None:
        self.mass[:] = 0.0
        self.version += 1

    def deposit(self, xy_m: np.ndarray, mass_kg: np.ndarray, radius_m: np.ndarray) -> float:
        """Add particles' mass at their settled xy (box frame, m); returns the mass added (kg).

        Each particle is spread uniformly over the cells whose centres lie within `kernel_radii` × r of it (a
        coarse particle stands for several stones; over 2r a lone 8 mm particle makes a 4.5 mm mound, below the
        angle of repose, instead of a one-cell spike; a flank made of many particles keeps its slope, since
        averaging does not change a linear slope). Points near a wall keep only the cells inside; a particle
        covering no cell centre goes to its nearest cell.
        """
        xy = np.atleast_2d(np.asarray(xy_m, dtype=float))
        m = np.asarray(mass_kg, dtype=float).ravel()
        r = np.asarray(radius_m, dtype=float).ravel()
        if len(m) == 0:
            return 0.0
        fx = xy[:, 0] / self.dx - 0.5
        fy = xy[:, 1] / self.dy - 0.5
        reach = self.kernel_radii * r
        span = int(math.ceil(reach.max() / min(self.dx, self.dy))) + 1
        off = np.arange(-span, span + 1)
        ox, oy = np.meshgrid(off, off)
        ix = np.rint(fx).astype(int)[:, None] + ox.ravel()[None, :]
        iy = np.rint(fy).astype(int)[:, None] + oy.ravel()[None, :]
        d2 = ((ix - fx[:, None]) * self.dx) ** 2 + ((iy - fy[:, None]) * self.dy) ** 2
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        w = ((d2 <= reach[:, None] ** 2) & inside).astype(float)
        none = w.sum(axis=1) == 0
        if none.any():
            # The nearest cell inside the grid takes the whole particle.
            cx = np.clip(np.rint(fx[none]).astype(int), 0, self.nx - 1)
            cy = np.clip(np.rint(fy[none]).astype(int), 0, self.ny - 1)
            np.add.at(self.mass, (cy, cx), m[none])
        keep = ~none
        if keep.any():
            wk = w[keep] / w[keep].sum(axis=1, keepdims=True) * m[keep, None]
            sel = wk > 0
            np.add.at(self.mass, (iy[keep][sel], ix[keep][sel]), wk[sel])
        self.version += 1
        return float(m.sum())

    def relax(self, tol_m: float = 2e-4, max_iter: int = 400) -> int:
        """Let slopes steeper than the angle of repose avalanche until none is; returns the passes used.

        Cellular relaxation on the height field over the 4 link directions (x and y links of length dx, dy; the two
        diagonals of length √(dx²+dy²)). Across a link whose drop |Δh| exceeds ℓ·tanφ, half the excess
        e = |Δh| − ℓ·tanφ moves downhill, which levels an isolated link to exactly the critical slope. Each
        direction is applied to all its links at once from the heights the previous direction left, so a cell gives
        at most half its height to each side (never negative), a chain of steep links cannot overshoot (a link's new
        excess is what its neighbours passed on, ≥ 0), and uphill and downhill are treated alike (no drift of the
        centre of gravity). Moving mass, not height, conserves it to round-off. Links to outside the grid do not
        exist, so walls hold material back. Passes run on the window around the remaining excess (padded so an
        avalanche can run on). Stops when every excess < tol.
        """
        tan_phi = self.material.tan_repose
        h = self.heights_m()
        diag = math.hypot(self.dx, self.dy)
        links = [((0, 1), self.dx * tan_phi), ((1, 0), self.dy * tan_phi), ((1, 1), diag * tan_phi),
                 ((1, -1), diag * tan_phi)]
        passes = 0
        pad = 6
        while passes < max_iter:
            excess = _excess_box(h, links, tol_m)
            if excess is None:
                break
            y0, y1, x0, x1 = excess
            win = h[max(0, y0 - pad): y1 + pad + 1, max(0, x0 - pad): x1 + pad + 1]
            for _ in range(min(8, max_iter - passes)):
                passes += 1
                worst = 0.0
                for (sy, sx), crit in links:
                    a, b = _link_views(win, sy, sx)
                    d = a - b
                    e = np.abs(d)
                    e -= crit
                    np.maximum(e, 0.0, out=e)
                    worst = max(worst, float(e.max()))
                    flow = np.copysign(0.5 * e, d)
                    a -= flow
                    b += flow
                if worst < tol_m:
                    break
        self.mass = h / self._h_per_kg
        self.version += 1
        return passes

    def corner_forces_N(self, g: float = G) -> np.ndarray:
        """(4,) reactions of the load cells (cells 1..4, N) to the pile's weight, box tare excluded.

        A rigid box on four equal springs at (±a, ±b) from the centre of the floor takes a vertical load F with
        moments Sₓ = Σ wᵢ xᵢ, S_y = Σ wᵢ yᵢ (about the centre) as Rᵢ = F/4 + xᵢ Sₓ/(4a²) + yᵢ S_y/(4b²).
        """
        w = self.mass * g
        return plate_reactions(self.box, float(w.sum()),
                               float((w.sum(axis=0) * (self.x_m - self.box.length_m / 2)).sum()),
                               float((w.sum(axis=1) * (self.y_m - self.box.width_m / 2)).sum()))


def median_flank_slope_deg(pile: Pile, wall_clearance_m: float = 0.02) -> float:
    """The pile's angle of repose as measured: the median surface slope (degrees) of the cells between 30 % and 90 %
    of the peak height, `wall_clearance_m` or more from the walls (a wall holds material steeper than it stands).

    Shared by the tests (a fill stands at 35–40°) and benchmarks/rig_realism.py (does a faster rig keep it?).
    NaN when no cell qualifies (an empty or flat box)."""
    h = pile.heights_m()
    if h.max() <= 0.0:
        return float("nan")
    gy, gx = np.gradient(h, pile.dy, pile.dx)
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    X, Y = np.meshgrid(pile.x_m, pile.y_m)
    away = np.minimum.reduce([X, pile.box.length_m - X, Y, pile.box.width_m - Y]) > wall_clearance_m
    sel = (h > 0.3 * h.max()) & (h < 0.9 * h.max()) & away
    return float(np.median(slope[sel])) if sel.any() else float("nan")


def plate_reactions(box: BoxGeometry, force_n, sx_nm, sy_nm) -> np.ndarray:
    """Corner reactions (…, 4) N of a rigid plate on four equal springs at the box corners.

    `force_n` is the downward load, `sx_nm`/`sy_nm` its first moments Σ F·x, Σ F·y about the floor's centre (box
    axes). Cells are numbered from O counter-clockwise: 1 (−a, −b), 2 (+a, −b), 3 (+a, +b), 4 (−a, +b).
    """
    a, b = box.length_m / 2, box.width_m / 2
    f = np.asarray(force_n, dtype=float)[..., None]
    sx = np.asarray(sx_nm, dtype=float)[..., None]
    sy = np.asarray(sy_nm, dtype=float)[..., None]
    xi = np.array([-a, a, a, -a])
    yi = np.array([-b, -b, b, b])
    return f / 4 + xi * sx / (4 * a * a) + yi * sy / (4 * b * b)


def _excess_box(h: np.ndarray, links, tol_m: float) -> tuple[int, int, int, int] | None:
    """Bounding rows/columns (y0, y1, x0, x1, inclusive) of the cells on a link steeper than critical + tol."""
    mask = np.zeros(h.shape, dtype=bool)
    for (sy, sx), crit in links:
        a, b = _link_views(h, sy, sx)
        ma, mb = _link_views(mask, sy, sx)
        steep = np.abs(a - b) > crit + tol_m
        ma |= steep
        mb |= steep
    if not mask.any():
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


def _link_views(h: np.ndarray, sy: int, sx: int) -> tuple[np.ndarray, np.ndarray]:
    """Views (a, b) of h such that b[i] is a[i]'s neighbour at offset (sy, sx); writes go through to h."""
    ny, nx = h.shape

    def rng(s: int, n: int) -> tuple[slice, slice]:
        if s > 0:
            return slice(0, n - s), slice(s, n)
        if s < 0:
            return slice(-s, n), slice(0, n + s)
        return slice(0, n), slice(0, n)

    (ya, yb), (xa, xb) = rng(sy, ny), rng(sx, nx)
    return h[ya, xa], h[yb, xb]
