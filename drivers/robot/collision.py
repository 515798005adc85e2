"""Collision checks of the rig's arms against each other, themselves and the fixed scene (Pinocchio + coal).

All collision geometry lives in one Pinocchio GeometryModel "scene": each arm's URDF collision shapes (already at the
arm's base pose, see `drivers.robot.model`) plus the fixed obstacles built from the rig description:

- `floor` (z = 0), the instrumented box (`box_floor`, `box_wall_x0` / `_xL` / `_y0` / `_yW` named by the box-frame side
  they close) and the `table` under it (its top one load-cell height below the box floor);
- the material bin (`bin_floor`, `bin_wall_*`, its length along world x, walls BIN_WALL_M thick) and its `bin_stand`.

The bin's material is not an obstacle: digging puts the bucket into it on purpose, so for the bucket only the bin's
walls and floor count. Names of colliding bodies read "<arm>/<link>" for arm links and the obstacle's name otherwise.
Units: m.
"""

from __future__ import annotations

from collections.abc import Mapping

import coal
import numpy as np
import pinocchio as pin

from drivers.errors import LimitViolation
from drivers.description import RigDescription
from drivers.robot.model import ArmModel

BIN_WALL_M = 0.01  # the rig gives the bin's inner size only
LOAD_CELL_HEIGHT_M = 0.03  # gap between the table top and the box's underside
TABLE_OVERHANG_M = 0.05
SELF_GAP = 3  # self-collision is checked between links at least this many joints apart (tool = one past the flange)


def _box_shapes(name: str, inner: tuple[float, float, float], wall: float, to_world: np.ndarray,
                origin_xy: tuple[float, float]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """An open-top box: inner size (x, y, z) with its inner floor corner at `origin_xy` (local frame, z = 0)."""
    lx, ly, lz = inner
    x0, y0 = origin_xy
    parts = [
        ("floor", (x0 + lx / 2, y0 + ly / 2, -wall / 2), (lx + 2 * wall, ly + 2 * wall, wall)),
        ("wall_x0", (x0 - wall / 2, y0 + ly / 2, (lz - wall) / 2), (wall, ly + 2 * wall, lz + wall)),
        ("wall_xL", (x0 + lx + wall / 2, y0 + ly / 2, (lz - wall) / 2), (wall, ly + 2 * wall, lz + wall)),
        ("wall_y0", (x0 + lx / 2, y0 - wall / 2, (lz - wall) / 2), (lx, wall, lz + wall)),
        ("wall_yW", (x0 + lx / 2, y0 + ly + wall / 2, (lz - wall) / 2), (lx, wall, lz + wall)),
    ]
    out = []
    for part, centre, size in parts:
        t = np.eye(4)
        t[:3, 3] = centre
        out.append((f"{name}_{part}", to_world @ t, np.array(size)))
    return out


def scene_obstacles(rig: RigDescription) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, 4 × 4 world pose of the box centre, size xyz) of every fixed obstacle."""
    box, bn = rig.box, rig.bin
    out = [("floor", _translation((0.0, 0.0, -0.05)), np.array([6.0, 6.0, 0.1]))]
    out += _box_shapes("box", (box.length_m, box.width_m, box.depth_m), box.wall_m, box.box_to_world(), (0.0, 0.0))
    top = box.origin_xyz_m[2] - box.wall_m - LOAD_CELL_HEIGHT_M
    if top > 0:
        c = box.box_to_world() @ np.array([box.length_m / 2, box.width_m / 2, 0.0, 1.0])
        t = box.box_to_world().copy()
        t[:3, 3] = (c[0], c[1], top / 2)
        size = (box.length_m + 2 * (box.wall_m + TABLE_OVERHANG_M), box.width_m + 2 * (box.wall_m + TABLE_OVERHANG_M),
                top)
        out.append(("table", t, np.array(size)))
    out += _box_shapes("bin", (bn.length_m, bn.width_m, bn.depth_m), BIN_WALL_M, _translation(bn.center_xyz_m),
                       (-bn.length_m / 2, -bn.width_m / 2))
    stand = bn.center_xyz_m[2] - BIN_WALL_M
    if stand > 0:
        out.append(("bin_stand", _translation((bn.center_xyz_m[0], bn.center_xyz_m[1], stand / 2)),
                    np.array([bn.length_m + 2 * BIN_WALL_M, bn.width_m + 2 * BIN_WALL_M, stand])))
    return out


def _translation(xyz) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = xyz
    return t


class CollisionChecker:
    """Checks joint configurations of the rig's arms (keyed by role, e.g. "dump" and "camera") for contact.

    Pairs checked: every link of one arm against every link of the other; every link against every obstacle (the base
    link and first joint's link are not checked against the floor they stand on); and, with `self_collision`, each
    arm's links (tool included) against its own links at least SELF_GAP joints away.
    """

    def __init__(self, rig: RigDescription, arms: Mapping[str, ArmModel], *, self_collision: bool = True) -> None:
        self.arms = dict(arms)
        self.scene = pin.GeometryModel()
        self._names: list[str] = []
        self._arm_geoms: dict[str, list[tuple[int, int, pin.SE3]]] = {}
        ranks: dict[int, tuple[str, int]] = {}
        for role, arm in self.arms.items():
            geoms = pin.buildGeomFromUrdf(arm.pin_model, str(arm.urdf_path), pin.COLLISION)
            entries = []
            for g in geoms.geometryObjects:
                link = arm.pin_model.frames[g.parentFrame].name
                k = self._add(f"{role}/{link}", g.geometry, g.parentJoint, g.placement)
                entries.append((k, g.parentJoint, g.placement.copy()))
                rank = arm.dof + 1 if link == arm.tool_frame and arm.tool != "none" else g.parentJoint
                ranks[k] = (role, rank)
            self._arm_geoms[role] = entries
        self._obstacles: list[int] = []
        for name, pose, size in scene_obstacles(rig):
            k = self._add(name, coal.Box(*size), 0, pin.SE3(pose[:3, :3], pose[:3, 3]))
            self._obstacles.append(k)
        for a in ranks:
            for b in ranks:
                if b <= a:
                    continue
                (ra, ka), (rb, kb) = ranks[a], ranks[b]
                if ra != rb or (self_collision and abs(ka - kb) >= SELF_GAP):
                    self.scene.addCollisionPair(pin.CollisionPair(a, b))
            for o in self._obstacles:
                if self._names[o] == "floor" and ranks[a][1] <= 1:
                    continue
                self.scene.addCollisionPair(pin.CollisionPair(a, o))
        self.data = pin.GeometryData(self.scene)
        for o in self._obstacles:
            self.data.oMg[o] = self.scene.geometryObjects[o].placement
        self._margin = None
        # A bounding sphere per shape (its local AABB's), to skip the pairs that cannot touch: of the ~700 pairs
        # most are far apart in any pose, and an exact test costs ~3 µs a pair. The sphere encloses the shape, so a
        # pair whose spheres are further apart than the margin cannot collide: the result is the exhaustive one's.
        radius, centre = [], []
        for g in self.scene.geometryObjects:
            g.geometry.computeLocalAABB()
            radius.append(g.geometry.aabb_radius)
            centre.append(np.array(g.geometry.aabb_center, dtype=float))
        self._radius = np.array(radius)
        self._centre_local = centre
        self._first = np.array([cp.first for cp in self.scene.collisionPairs], dtype=np.int64)
        self._second = np.array([cp.second for cp in self.scene.collisionPairs], dtype=np.int64)
        self._reach = self._radius[self._first] + self._radius[self._second]

    def _add(self, name: str, geometry, parent_joint: int, placement: pin.SE3) -> int:
        obj = pin.GeometryObject(f"{len(self._names)}:{name}", parent_joint, placement, geometry)
        self._names.append(name)
        return self.scene.addGeometryObject(obj)

    @property
    def obstacle_names(self) -> list[str]:
        return [self._names[o] for o in self._obstacles]

    def _update(self, q_by_arm: Mapping[str, np.ndarray], margin_m: float) -> None:
        missing = set(self.arms) - set(q_by_arm)
        if missing:
            raise ValueError(f"joint positions missing for arm(s) {sorted(missing)}")
        for role, arm in self.arms.items():
            q = arm.joints(q_by_arm[role])
            pin.forwardKinematics(arm.pin_model, arm.pin_data, q)
            oMi = arm.pin_data.oMi
            for k, joint, placement in self._arm_geoms[role]:
                self.data.oMg[k] = oMi[joint] * placement
        if margin_m != self._margin:
            for req in self.data.collisionRequests:
                req.security_margin = margin_m
            self._margin = margin_m

    def _candidates(self, margin_m: float) -> np.ndarray:
        """Indices of the pairs whose bounding spheres are within `margin_m` (plus 1 mm of slack) of each other."""
        centres = np.array([m.act(c) for m, c in zip(self.data.oMg, self._centre_local)])
        gap = np.linalg.norm(centres[self._first] - centres[self._second], axis=1) - self._reach
        return np.flatnonzero(gap <= margin_m + 1e-3)

    def colliding_pairs(self, q_by_arm: Mapping[str, np.ndarray], margin_m: float = 0.0) -> list[tuple[str, str]]:
        """Sorted, de-duplicated (body, body) pairs closer than `margin_m` (0: touching or overlapping)."""
        self._update(q_by_arm, margin_m)
        hits = set()
        for i in self._candidates(margin_m):
            if pin.computeCollision(self.scene, self.data, int(i)):
                pair = self.scene.collisionPairs[int(i)]
                hits.add(tuple(sorted((self._names[pair.first], self._names[pair.second]))))
        return sorted(hits)

    def colliding_pairs_exhaustive(self, q_by_arm: Mapping[str, np.ndarray], margin_m: float = 0.0
                                   ) -> list[tuple[str, str]]:
        """`colliding_pairs` by testing every pair exactly (what the bounding-sphere pre-test must agree with)."""
        self._update(q_by_arm, margin_m)
        pin.computeCollisions(self.scene, self.data, False)
        hits = set()
        for i, pair in enumerate(self.scene.collisionPairs):
            if self.data.collisionResults[i].isCollision():
                hits.add(tuple(sorted((self._names[pair.first], self._names[pair.second]))))
        return sorted(hits)

    def check(self, q_by_arm: Mapping[str, np.ndarray], what: str, margin_m: float = 0.0) -> None:
        """Raise LimitViolation naming the first colliding pair (and how many more) at waypoint `what`."""
        pairs = self.colliding_pairs(q_by_arm, margin_m)
        if pairs:
            a, b = pairs[0]
            more = f" (and {len(pairs) - 1} more: {', '.join(f'{x}–{y}' for x, y in pairs[1:4])})" if len(
                pairs) > 1 else ""
            raise LimitViolation(f"{what}: {a} collides with {b}{more} (margin {margin_m * 1000:g} mm)",
                                 what=f"{what}: {a}–{b}", limit=margin_m, value=pairs)

    def check_motion(self, q_from: Mapping[str, np.ndarray], q_to: Mapping[str, np.ndarray], what: str,
                     step_rad: float = 0.05, margin_m: float = 0.0) -> None:
        """Check the straight joint-space path between two rig configurations (the shape of a phase-synchronised
        Ruckig move) at steps no larger than `step_rad` on any joint; raise LimitViolation naming the pair."""
        span = max(float(np.max(np.abs(np.asarray(q_to[r]) - np.asarray(q_from[r])))) for r in self.arms)
        n = max(1, int(np.ceil(span / step_rad)))
        for s in np.linspace(0.0, 1.0, n + 1):
            q = {r: (1 - s) * np.asarray(q_from[r], dtype=float) + s * np.asarray(q_to[r], dtype=float)
                 for r in self.arms}
            self.check(q, f"{what} (at {s:.0%} of the move)", margin_m)
