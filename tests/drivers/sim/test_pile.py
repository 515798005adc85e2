"""The pile's mass map: deposit, slope relaxation, statics on the four cells."""

import math

import numpy as np
import pytest

from drivers.description import BoxGeometry
from drivers.sim.material import MaterialConfig
from drivers.sim.pile import G, Pile, median_flank_slope_deg, plate_reactions

BOX = BoxGeometry()


def make_pile(**material) -> Pile:
    return Pile(BOX, MaterialConfig(**material))


def max_slope_deg(p: Pile) -> float:
    h = p.heights_m()
    sx = np.abs(np.diff(h, axis=1)).max() / p.dx
    sy = np.abs(np.diff(h, axis=0)).max() / p.dy
    sd = max(np.abs(h[1:, 1:] - h[:-1, :-1]).max(), np.abs(h[1:, :-1] - h[:-1, 1:]).max()) / math.hypot(p.dx, p.dy)
    return math.degrees(math.atan(max(sx, sy, sd)))


def flank_angle_deg(p: Pile, y_row: int) -> float:
    """Slope of the rising flank along x on one row, fitted between 20 % and 80 % of the row's peak."""
    h = p.heights_m()[y_row]
    top = int(np.argmax(h))
    prof, x = h[: top + 1], p.x_m[: top + 1]
    sel = (prof > 0.2 * h[top]) & (prof < 0.8 * h[top])
    return math.degrees(math.atan(np.polyfit(x[sel], prof[sel], 1)[0]))


def test_grid_covers_the_box_floor():
    p = make_pile()
    assert (p.nx, p.ny) == (80, 50)
    assert p.x_m[0] == pytest.approx(0.0025) and p.x_m[-1] == pytest.approx(0.3975)
    assert p.mass_kg == 0 and p.cog_m() is None


def test_deposit_keeps_mass_and_heights_follow_bulk_density():
    p = make_pile()
    xy = np.array([[0.2, 0.1], [0.001, 0.001], [0.399, 0.249]])
    added = p.deposit(xy, np.array([0.01, 0.02, 0.03]), np.full(3, 0.008))
    assert added == pytest.approx(0.06) and p.mass_kg == pytest.approx(0.06)
    assert p.heights_m().sum() * p.cell_area_m2 * 1600 == pytest.approx(0.06)
    # Corner particles stay in the box, near their corner.
    assert p.mass[0, 0] > 0 and p.mass[-1, -1] > 0


def test_relax_conserves_mass_and_limits_slopes_to_the_angle_of_repose():
    p = make_pile()
    p.mass[25, 40] = 3.0   # a 3 kg column in one cell: far steeper than any pile can stand
    p.relax(tol_m=1e-4, max_iter=5000)
    assert p.mass_kg == pytest.approx(3.0, rel=1e-12)
    assert p.mass.min() >= 0
    assert max_slope_deg(p) <= 38.0 + 1.5
    # The column became a cone standing at the angle of repose.
    assert flank_angle_deg(p, 25) == pytest.approx(38.0, abs=3.0)
    assert p.cog_m() == pytest.approx((p.x_m[40], p.y_m[25]), abs=1e-3)


def test_the_measured_angle_of_repose_follows_the_material():
    """The figure the tests and benchmarks/rig_realism.py read: the cone's median flank slope, NaN on no pile."""
    assert math.isnan(median_flank_slope_deg(make_pile()))
    angles = []
    for repose in (32.0, 42.0):
        p = make_pile(angle_of_repose_deg=repose)
        p.mass[25, 40] = 3.0
        p.relax(tol_m=1e-4, max_iter=5000)
        angles.append(median_flank_slope_deg(p))
    assert angles[0] == pytest.approx(32.0, abs=3.0) and angles[1] == pytest.approx(42.0, abs=3.0)


def test_walls_hold_material_back():
    p = make_pile()
    p.mass[0, 0] = 2.0
    p.relax(max_iter=5000)
    assert p.mass_kg == pytest.approx(2.0, rel=1e-12)
    x, y = p.cog_m()
    # Piled into the corner: the centre of a quarter cone sits well inside it, but on the corner's side.
    assert x < 0.1 and y < 0.1
    assert p.heights_m()[0, 0] == p.heights_m().max()


def test_statics_recover_mass_and_the_papers_cog():
    p = make_pile()
    p.deposit(np.array([[0.3, 0.06], [0.1, 0.2]]), np.array([0.8, 0.4]), np.full(2, 0.008))
    r = p.corner_forces_N()
    m = r / G
    assert m.sum() == pytest.approx(1.2)
    x, y = p.cog_m()
    # Paper sec. 4.2: x = L (m2 + m3) / M, y = W (m3 + m4) / M.
    assert BOX.length_m * (m[1] + m[2]) / m.sum() == pytest.approx(x, abs=1e-9)
    assert BOX.width_m * (m[2] + m[3]) / m.sum() == pytest.approx(y, abs=1e-9)


def test_plate_reactions_balance_force_and_moments():
    f, sx, sy = 10.0, 0.3, -0.2
    r = plate_reactions(BOX, f, sx, sy)
    xi = np.array([-0.2, 0.2, 0.2, -0.2])
    yi = np.array([-0.125, -0.125, 0.125, 0.125])
    assert r.sum() == pytest.approx(f)
    assert (r * xi).sum() == pytest.approx(sx)
    assert (r * yi).sum() == pytest.approx(sy)
    assert plate_reactions(BOX, f, 0, 0) == pytest.approx(np.full(4, f / 4))


def test_empty_resets():
    p = make_pile()
    p.deposit(np.array([[0.2, 0.1]]), np.array([0.5]), np.array([0.008]))
    v = p.version
    p.empty()
    assert p.mass_kg == 0 and p.cog_m() is None and p.version > v
    assert p.corner_forces_N() == pytest.approx(np.zeros(4))
