"""The dump's load on the box from Bullet's contacts: which bodies carry load into the box (roles), and the corner
forces of one physics step.

Split out of `drivers.sim.pour` (which calls it every physics step once material is in the box) because it is the
pour's hottest Python: ~70 contact points a step, a third of them between a dynamic particle and a support. The
selection runs as one filtered comprehension over a role table, not a branchy loop, since this is per step.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from drivers.description import BoxGeometry

# Body roles for the contact bookkeeping; the box, the pile and frozen particles carry load into the box.
_OTHER, _SUPPORT, _DYNAMIC, _FROZEN_ROLE = 0, 1, 2, 5
_SUPPORT_BIT = 1

# _PAIR[8 * role_a + role_b]: 1 when body A is dynamic and B a support, 2 the other way round, 0 for any other pair.
_PAIR = bytes(1 if (ra == _DYNAMIC and rb & _SUPPORT_BIT) else 2 if (rb == _DYNAMIC and ra & _SUPPORT_BIT) else 0
              for ra in range(8) for rb in range(8))


def support_rows(cid: int, roles: bytearray) -> list[tuple]:
    """One row per contact point of this step between a dynamic particle and a support: the three force magnitudes
    signed as the force on the support (normal, friction 1, friction 2), the three unit directions (normal,
    friction 1, friction 2, world) and the point on the support (world): 15 floats.

    Contacts are read unfiltered and selected here: a query filtered by body flips the normal but not the friction
    directions (reference). Bullet applies +(fₙ n + f₁ d₁ + f₂ d₂) to body A, n pointing from B to A.
    """
    pair = _PAIR
    sel = [cp for cp in pb.getContactPoints(physicsClientId=cid) if pair[8 * roles[cp[1]] + roles[cp[2]]]]
    # Body A dynamic: the support (B) takes −(…), at its point B; body B dynamic: the support (A) takes +(…) at A.
    return [((-cp[9], -cp[10], -cp[12]) + cp[7] + cp[11] + cp[13] + cp[6]) if roles[cp[1]] == _DYNAMIC else
            ((cp[9], cp[10], cp[12]) + cp[7] + cp[11] + cp[13] + cp[5]) for cp in sel]


def rows_load(rows: list[tuple], box: BoxGeometry, box_o: np.ndarray, box_R: np.ndarray) -> np.ndarray:
    """Corner forces (4,) N of the contact rows of `support_rows` on the box.

    A force f at height z above the cells (box frame, from the floor's centre) loads them with w = −f_z and first
    moments Sₓ = w x + z fₓ, S_y = w y + z f_y (moment balance of the plate about its centre).
    """
    a = np.array(rows)
    # Force on the support, world: sign · (fₙ n + f₁ d₁ + f₂ d₂) (the sign is folded into the magnitudes).
    f_world = np.einsum("mk,mkj->mj", a[:, :3], a[:, 3:12].reshape(-1, 3, 3))
    # Box frame (about the floor's centre, z from the cells' plane): rows are vectors, so v_box = v_world · R.
    f = f_world @ box_R
    p = (a[:, 12:15] - box_o) @ box_R - (box.length_m / 2, box.width_m / 2, -box.wall_m)
    wgt = -f[:, 2]
    fz = float(wgt.sum())
    sx = float(wgt @ p[:, 0] + f[:, 0] @ p[:, 2])
    sy = float(wgt @ p[:, 1] + f[:, 1] @ p[:, 2])
    return plate4(box.length_m / 2, box.width_m / 2, fz, sx, sy)


def plate4(a: float, b: float, f: float, sx: float, sy: float) -> np.ndarray:
    """`drivers.sim.pile.plate_reactions` for one load, in plain floats (it runs every physics step)."""
    qx, qy = sx / (4 * a), sy / (4 * b)
    return np.array([f / 4 - qx - qy, f / 4 + qx - qy, f / 4 + qx + qy, f / 4 - qx + qy])


__all__ = ["plate4", "rows_load", "support_rows"]
