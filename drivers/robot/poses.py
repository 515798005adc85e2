"""The rig's named joint configurations, solved and checked once before anything moves.

Dumping arm: `home`, `dig` (bucket in the bin below the material surface, opening up), `dig_lift` (the same, raised
clear of the bin), and per dump point i (1..N, row-major as `DumpGrid.points`): `hold[i]` (opening level, its centre
`grid.lip_height_m` above the box floor over the point) and `tip[i]` (the same opening centre, the bucket turned
`tip_angle_rad` about its y axis so the material pours over the lip), and `approach[i]` (hold raised so the bucket
enters and leaves the box vertically). Camera arm: `home` and one configuration per
viewpoint (optical centre at the eye, z towards the target, image rows level with the floor when reachable, else any
roll about the optical axis).

Every configuration is checked for joint range, collisions (with the other arm where it stands in that phase: the
camera arm at home while the dumping arm digs and dumps; the dumping arm at dig_lift or home while the camera
photographs), gravity torques with the largest payload, and the straight joint-space moves between consecutive
waypoints. Any failure raises LimitViolation naming the point and the limit. Units: m, rad, kg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.errors import LimitViolation
from drivers.description import RigDescription
from drivers.robot.collision import CollisionChecker
from drivers.robot.kinematics import solve_ik
from drivers.robot.model import ArmModel

TIP_ANGLE_RAD = math.radians(120.0)
# Horizontal direction of the bucket's y axis (= the flange axis) while holding over the box and digging: along the
# box's long side the wrist stays beside the point, far enough from the shoulder for the elbow's 120° range.
HOLD_FLANGE_DIR = (0.0, 1.0, 0.0)
DIG_FLANGE_DIR = (1.0, 0.0, 0.0)
WRIST_RADIUS_M = 0.07  # wrist housing around A6, for centring it in the bin
LIFT_CLEARANCE_M = 0.08  # bucket bottom above the higher of the bin's and the box's rims at dig_lift
APPROACH_RISE_M = 0.10  # approach[i] is hold[i] raised this much: the bucket enters and leaves the box vertically
MOTION_STEP_RAD = 0.05  # joint-space resolution of the move checks


@dataclass(frozen=True)
class RigPoses:
    """Joint configurations (rad) by name, and the tool poses (4 × 4, world) they were solved for."""

    dump_home: np.ndarray
    dig: np.ndarray
    dig_lift: np.ndarray
    hold: dict[int, np.ndarray]
    tip: dict[int, np.ndarray]
    approach: dict[int, np.ndarray]
    camera_home: np.ndarray
    views: dict[str, np.ndarray]
    targets: dict[str, np.ndarray]
    max_payload_kg: float
    tip_angle_rad: float

    def dump_cycle(self, position_id: int) -> list[np.ndarray]:
        """Waypoints of one dig → hold → dump → return pass for dump point `position_id` (all checked moves)."""
        i = position_id
        return [self.dig_lift, self.dig, self.dig_lift, self.approach[i], self.hold[i], self.tip[i], self.approach[i],
                self.dig_lift]


def level_bucket_pose(opening_xyz, flange_dir) -> np.ndarray:
    """Bucket frame with its opening centre at `opening_xyz`, opening up, y axis along the horizontal `flange_dir`."""
    y = np.asarray(flange_dir, dtype=float)
    y = y / np.linalg.norm(y)
    z = np.array([0.0, 0.0, 1.0])
    t = np.eye(4)
    t[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    t[:3, 3] = opening_xyz
    return t


def tipped(pose: np.ndarray, angle_rad: float) -> np.ndarray:
    """`pose` turned by `angle_rad` about its own y axis (z towards +x: the pouring direction)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    r = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ r
    return out


def look_at(eye, target) -> np.ndarray:
    """Camera pose (OpenCV axes) at `eye` with z towards `target` and y (image down) as close to world down as it
    can be, i.e. a level horizon."""
    eye, target = np.asarray(eye, dtype=float), np.asarray(target, dtype=float)
    z = target - eye
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    y = down - (down @ z) * z
    if np.linalg.norm(y) < 1e-6:  # looking straight down: pick image down along world -x
        y = np.array([-1.0, 0.0, 0.0]) - z[0] * z
    y /= np.linalg.norm(y)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    t[:3, 3] = eye
    return t


class _Checks:
    """Joint range, collision and torque checks of one arm's configuration, the other arm standing still."""

    def __init__(self, checker: CollisionChecker, role: str, model: ArmModel, others: dict[str, np.ndarray],
                 payload_kg: float) -> None:
        self.checker, self.role, self.model, self.others, self.payload = checker, role, model, others, payload_kg

    def __call__(self, q: np.ndarray, what: str) -> None:
        self.model.check_limits(q, what)
        for name, q_other in self.others.items():
            self.checker.check({self.role: q, **q_other}, what if len(self.others) == 1 else f"{what} ({name})")
        self.model.check_torques(q, self.payload, what)


def solve_rig_poses(rig: RigDescription, dump_model: ArmModel, camera_model: ArmModel, checker: CollisionChecker,
                    *, max_payload_kg: float = 1.0, tip_angle_rad: float = TIP_ANGLE_RAD,
                    check_motions: bool = True) -> RigPoses:
    """Solve and check every named configuration of the rig (see the module docstring); raise LimitViolation on the
    first unreachable, colliding or overloaded one, naming it."""
    targets: dict[str, np.ndarray] = {}
    cam_home = camera_model.home_q.copy()
    dump_home = dump_model.home_q.copy()
    at_cam_home = {"camera home": {"camera": cam_home}}
    dump_checks = _Checks(checker, "dump", dump_model, at_cam_home, max_payload_kg)
    dump_checks(dump_home, "dump home")
    _Checks(checker, "camera", camera_model, {"dump home": {"dump": dump_home}}, 0.0)(cam_home, "camera home")

    def solve_dump(what: str, target: np.ndarray, seed, extra=None) -> np.ndarray:
        targets[what] = target

        def accept(q):
            dump_checks(q, what)
            if extra is not None:
                extra(q)
        return solve_ik(dump_model, target, what, seed, accept=accept)

    b = rig.bucket
    bin_ = rig.bin
    surface = bin_.center_xyz_m[2] + bin_.fill_height_m
    # Opening centre half a bucket below the surface, shifted along the flange axis so the bucket and the wrist
    # behind it (flange standoff + 0.126 m to A6, plus the wrist housing) are centred in the bin.
    behind = b.standoff_m + float(np.linalg.norm(dump_model.fk(dump_model.home_q, "flange")[:3, 3]
                                                 - _wrist_centre(dump_model, dump_model.home_q)))
    shift = (behind + WRIST_RADIUS_M - (b.width_m / 2 + b.wall_m)) / 2
    u = np.asarray(DIG_FLANGE_DIR, dtype=float)
    dig_xyz = np.asarray(bin_.center_xyz_m) + shift * u
    dig_xyz[2] = surface - b.depth_m / 2
    dig = solve_dump("dig", level_bucket_pose(dig_xyz, u), dump_home)
    lift_xyz = dig_xyz.copy()
    rims = max(bin_.center_xyz_m[2] + bin_.depth_m, rig.box.origin_xyz_m[2] + rig.box.depth_m)
    lift_xyz[2] = rims + b.depth_m + b.wall_m + LIFT_CLEARANCE_M
    dig_lift = solve_dump("dig_lift", level_bucket_pose(lift_xyz, u), dig)

    points = rig.dump_points_box()
    hold: dict[int, np.ndarray] = {}
    tip: dict[int, np.ndarray] = {}
    approach: dict[int, np.ndarray] = {}
    for i in _nearest_first_order(points):
        pid = i + 1
        what = f"dump point {pid}"
        xyz = rig.box_to_world((points[i, 0], points[i, 1], rig.grid.lip_height_m))
        target = level_bucket_pose(xyz, HOLD_FLANGE_DIR)
        above = target.copy()
        above[2, 3] += APPROACH_RISE_M
        tip_target = tipped(target, tip_angle_rad)

        def solve_rest(q_hold, what=what, pid=pid, above=above, tip_target=tip_target):
            # The flange axis is the bucket's y axis, so the last joint alone tips the bucket; IK refines from there.
            turned = q_hold.copy()
            turned[-1] += tip_angle_rad
            tip[pid] = solve_dump(f"{what}: tip", tip_target, turned)
            approach[pid] = solve_dump(f"{what}: approach", above, q_hold)
        hold[pid] = solve_dump(f"{what}: hold", target, _nearest_solved(points, i, hold) if hold else dig_lift,
                               extra=solve_rest)

    views: dict[str, np.ndarray] = {}
    cam_checks = _Checks(checker, "camera", camera_model,
                         {"dump at dig_lift": {"dump": dig_lift}, "dump home": {"dump": dump_home}}, 0.0)
    seed = cam_home
    for vp in rig.viewpoints:
        what = f"viewpoint {vp.name}"
        target = look_at(rig.box_to_world(vp.eye_box_m), rig.box_to_world(vp.target_box_m))
        targets[what] = target
        try:
            q = solve_ik(camera_model, target, what, seed, accept=lambda q, w=what: cam_checks(q, w))
        except LimitViolation:
            q = solve_ik(camera_model, target, what, seed, free_tool_z=True,
                         accept=lambda q, w=what: cam_checks(q, w))
        views[vp.name] = seed = q

    poses = RigPoses(dump_home=dump_home, dig=dig, dig_lift=dig_lift, hold=dict(sorted(hold.items())),
                     tip=dict(sorted(tip.items())), approach=dict(sorted(approach.items())), camera_home=cam_home,
                     views=views, targets=targets,
                     max_payload_kg=max_payload_kg, tip_angle_rad=tip_angle_rad)
    if check_motions:
        _check_moves(poses, checker)
    return poses


def _wrist_centre(model: ArmModel, q) -> np.ndarray:
    """Origin of the joint before the last two (the wrist centre of a spherical-ish wrist), world frame."""
    model.fk(q, "flange")
    return model.pin_data.oMi[model.pin_model.njoints - 2].translation.copy()


def _nearest_first_order(points: np.ndarray) -> list[int]:
    """Visit order for continuity: start at point 1, then always the unsolved point nearest to a solved one."""
    order = [0]
    left = set(range(1, len(points)))
    while left:
        nxt = min(left, key=lambda j: (min(np.linalg.norm(points[j] - points[k]) for k in order), j))
        order.append(nxt)
        left.remove(nxt)
    return order


def _nearest_solved(points: np.ndarray, i: int, solved: dict[int, np.ndarray]) -> np.ndarray:
    pid = min(solved, key=lambda k: (np.linalg.norm(points[k - 1] - points[i]), k))
    return solved[pid]


def _check_moves(poses: RigPoses, checker: CollisionChecker) -> None:
    """Straight joint-space moves between consecutive waypoints, the other arm standing where it is in that phase."""
    cam = poses.camera_home
    dump_moves = [("dump home → dig_lift", poses.dump_home, poses.dig_lift),
                  ("dig_lift → dig", poses.dig_lift, poses.dig)]
    for pid in poses.hold:
        cycle = poses.dump_cycle(pid)[2:]
        names = ["dig_lift", "approach", "hold", "tip", "approach", "dig_lift"]
        dump_moves += [(f"dump point {pid}: {na} → {nb}", a, b)
                       for na, nb, a, b in zip(names[:-1], names[1:], cycle[:-1], cycle[1:])]
    for what, a, b in dump_moves:
        checker.check_motion({"dump": a, "camera": cam}, {"dump": b, "camera": cam}, what, MOTION_STEP_RAD)
    chain = [("camera home", poses.camera_home)] + [(f"viewpoint {n}", q) for n, q in poses.views.items()]
    chain.append(("camera home", poses.camera_home))
    for (na, a), (nb, b) in zip(chain[:-1], chain[1:]):
        checker.check_motion({"dump": poses.dig_lift, "camera": a}, {"dump": poses.dig_lift, "camera": b},
                             f"{na} → {nb}", MOTION_STEP_RAD)
