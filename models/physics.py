"""The box's statics: loads ↔ (mass, CoG), and the lever rule for a point load on a rigid box on four cells.

Cells counter-clockwise from O: 1 (0, 0), 2 (L, 0), 3 (L, W), 4 (0, W). Four supports make the box statically
indeterminate; with a rigid box on four equal cells the reactions are planar in the cell positions, so a load `m` at
(x, y) gives mᵢ = m [1/4 + (x − L/2)(xᵢ − L/2)/L² + (y − W/2)(yᵢ − W/2)/W²]. That is the lever rule along each axis
with the twist (m1 + m3 − m2 − m4) zero; its inverse is the paper's x = L (m2 + m3)/M, y = W (m3 + m4)/M,
written once, in `orchestrator.processing.cog_xy`.
"""

from __future__ import annotations

import numpy as np

from orchestrator.processing import cog_xy

_SX = np.array([-1.0, 1.0, 1.0, -1.0])
_SY = np.array([-1.0, -1.0, 1.0, 1.0])


def lever_loads(mass, xy, length_m: float, width_m: float):
    """(…, 4) cell loads (kg) of point masses `mass` (…) at `xy` (…, 2) in the box frame. Works on numpy arrays and
    on torch tensors (the BPNN adds it as its prior)."""
    u = xy[..., 0:1] / length_m - 0.5
    v = xy[..., 1:2] / width_m - 0.5
    m = mass[..., None]
    if isinstance(m, np.ndarray):
        sx, sy = _SX, _SY
    else:
        import torch

        sx = torch.as_tensor(_SX, dtype=m.dtype, device=m.device)
        sy = torch.as_tensor(_SY, dtype=m.dtype, device=m.device)
    return m * (0.25 + 0.5 * u * sx + 0.5 * v * sy)


def cog_from_loads(loads, length_m: float, width_m: float, min_mass_kg: float = 0.02):
    """(CoG (n, 2), defined (n,)) of tared loads (n, 4); where the box is almost empty the CoG is the box centre.

    Row by row with the formula the engine records a cycle's CoG with (`orchestrator.processing.cog_xy`), so a
    label is the run's own number to the bit."""
    loads = np.asarray(loads, dtype=np.float64).reshape(-1, 4)
    rows = [cog_xy(cells, length_m, width_m, min_mass_kg) for cells in loads]
    ok = np.array([r is not None for r in rows], dtype=bool)
    centre = (length_m / 2, width_m / 2)
    cog = np.array([centre if r is None else r for r in rows], dtype=np.float64).reshape(-1, 2)
    return cog, ok


def physics_after(loads_before, bucket_kg, dump_xy, length_m: float, width_m: float) -> np.ndarray:
    """The physics baseline: the loads now plus the bucket's mass as a point load at the realised dump position."""
    return np.asarray(loads_before, dtype=np.float64) + lever_loads(np.asarray(bucket_kg, dtype=np.float64),
                                                                    np.asarray(dump_xy, dtype=np.float64),
                                                                    length_m, width_m)
