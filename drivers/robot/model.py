"""One arm + tool as a kinematic and dynamic model, shared by Pinocchio (maths) and PyBullet (the simulated world).

`load_arm` composes the arm's URDF with the rig's tool (see `drivers.robot.urdf`), builds a Pinocchio model whose
root is moved to the arm's base pose (so every result is in the world frame), and reads the limits from that same
file. `load_pybullet` puts the very same file into a PyBullet world at the same base pose with the same joint order.
Units: m, rad, rad/s, rad/s², rad/s³, kg, N·m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as p

from drivers.errors import LimitViolation
from drivers.description import ArmPlacement, RigDescription
from drivers.types import Pose
from drivers.robot.urdf import ARM_SPECS, TOOL_FRAMES, composed_urdf

# KUKA publishes no acceleration or jerk limits for the iiwa. Assumed here (for every arm model, from its speed
# limits): a joint reaches full speed from rest in ACCEL_TIME_S and full acceleration in JERK_TIME_S, i.e.
# amax = vmax / ACCEL_TIME_S and jmax = amax / JERK_TIME_S. For the iiwa's A1 that is 7.4 rad/s² and 74 rad/s³,
# moderate values for a 30 kg arm carrying a light tool, well inside what its drives deliver.
ACCEL_TIME_S = 0.2
JERK_TIME_S = 0.1

GRAVITY_M_S2 = 9.81

# Rest configurations for arms whose joint count differs from the placement's 7-joint default (rad).
_DEFAULT_HOMES = {"ur5": (0.0, -1.2, 1.5, -1.9, -1.5708, 0.0)}


@dataclass(eq=False)
class ArmModel:
    """An arm with its tool at its base pose. Arrays are per joint in `joint_names` order (the URDF chain order).

    `tool_frame` is the tool's frame ("bucket" or "camera"; the flange for a bare arm); `payload_offset_m` is where a
    payload's mass sits in the tool frame by default (the bucket's volume centroid). `reach_m` bounds how far the tool
    frame can get from `shoulder_m` (the second joint's origin), for reachability messages. One Pinocchio Data is
    reused by every call, so an instance is not thread-safe (give each thread or process its own `load_arm`).
    """

    name: str
    robot: str
    tool: str
    urdf_path: Path
    base: np.ndarray
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray
    jmax: np.ndarray
    tau_max: np.ndarray
    home_q: np.ndarray
    flange_frame: str
    tool_frame: str
    payload_offset_m: np.ndarray
    shoulder_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    reach_m: float = 0.0
    pin_model: pin.Model = field(default=None, repr=False)
    pin_data: pin.Data = field(default=None, repr=False)

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def frame_id(self, frame: str = "tool") -> int:
        name = {"tool": self.tool_frame, "flange": self.flange_frame}.get(frame, frame)
        if not self.pin_model.existFrame(name):
            raise ValueError(f"{self.name}: no frame '{name}'")
        return self.pin_model.getFrameId(name)

    def joints(self, q) -> np.ndarray:
        """`q` as a float array of this arm's length; ValueError otherwise."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"{self.name}: expected {self.dof} joint values, got shape {q.shape}")
        return q

    def fk(self, q, frame: str = "tool") -> np.ndarray:
        """4 × 4 world transform of `frame` ("tool", "flange" or any URDF link name) at joints `q`."""
        fid = self.frame_id(frame)
        pin.forwardKinematics(self.pin_model, self.pin_data, self.joints(q))
        return pin.updateFramePlacement(self.pin_model, self.pin_data, fid).homogeneous

    def jacobian(self, q, frame: str = "tool") -> np.ndarray:
        """6 × dof Jacobian of `frame`: rows 0–2 the origin's linear velocity, rows 3–5 the angular velocity, both in
        world axes (m/s and rad/s per rad/s)."""
        fid = self.frame_id(frame)
        return pin.computeFrameJacobian(self.pin_model, self.pin_data, self.joints(q), fid,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def gravity_torques(self, q, payload_kg: float = 0.0, payload_offset_m=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Joint torques (N·m) holding the arm, its tool, and a point payload at `payload_offset_m` in the tool frame.

        The payload term is the gradient of its potential energy m·g·z(q): τ = m·g·Jz(q)ᵀ, with Jz the world-z row of
        the linear Jacobian of the payload point.
        """
        q = self.joints(q)
        tau = pin.computeGeneralizedGravity(self.pin_model, self.pin_data, q).copy()
        if payload_kg:
            J = self.jacobian(q, "tool")
            r = self.fk(q, "tool")[:3, :3] @ np.asarray(payload_offset_m, dtype=float)
            # Point velocity v_p = v_o + ω × r = v_o - r × ω, so its z row is Jv_z - (r × ·)_z Jω.
            jz = J[2] - (r[0] * J[4] - r[1] * J[3])
            tau += payload_kg * GRAVITY_M_S2 * jz
        return tau

    def check_limits(self, q, what: str) -> None:
        """Raise LimitViolation when a joint of `q` is outside its range (tolerance 1e-9 rad)."""
        q = self.joints(q)
        for i, name in enumerate(self.joint_names):
            if not self.lower[i] - 1e-9 <= q[i] <= self.upper[i] + 1e-9:
                raise LimitViolation(
                    f"{what}: joint {name} at {math.degrees(q[i]):.2f}° is outside its range "
                    f"[{math.degrees(self.lower[i]):.1f}°, {math.degrees(self.upper[i]):.1f}°]",
                    device=self.name, what=f"{what}: {name}", limit=(float(self.lower[i]), float(self.upper[i])),
                    value=float(q[i]))

    def check_torques(self, q, payload_kg: float = 0.0, what: str = "", payload_offset_m=None) -> np.ndarray:
        """Gravity torques at `q` with the payload; raise LimitViolation naming the most overloaded joint.

        The payload sits at `payload_offset_m` in the tool frame (default: `self.payload_offset_m`). Returns τ (N·m).
        """
        offset = self.payload_offset_m if payload_offset_m is None else payload_offset_m
        tau = self.gravity_torques(q, payload_kg, offset)
        ratio = np.abs(tau) / self.tau_max
        i = int(np.argmax(ratio))
        if ratio[i] > 1.0:
            over = ", ".join(f"{self.joint_names[k]} {abs(tau[k]):.1f}/{self.tau_max[k]:.0f} N·m"
                             for k in np.flatnonzero(ratio > 1.0))
            raise LimitViolation(
                f"{what}: holding {payload_kg:g} kg needs {abs(tau[i]):.1f} N·m at joint {self.joint_names[i]}, "
                f"above its {self.tau_max[i]:.0f} N·m limit (over: {over})",
                device=self.name, what=f"{what}: {self.joint_names[i]}" if what else self.joint_names[i],
                limit=float(self.tau_max[i]), value=float(abs(tau[i])))
        return tau


def base_transform(placement: ArmPlacement) -> np.ndarray:
    """4 × 4 world pose of the arm's base: its position and a yaw about world z."""
    c, s = math.cos(placement.base_yaw_rad), math.sin(placement.base_yaw_rad)
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = placement.base_xyz_m
    return t


def _move_root(model: pin.Model, base: np.ndarray) -> None:
    """Premultiply everything hanging from the universe by `base`, so Pinocchio works in the world frame."""
    b = pin.SE3(base[:3, :3], base[:3, 3])
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = b * model.jointPlacements[j]
    for i in range(1, len(model.frames)):
        f = model.frames[i]
        if f.parentJoint == 0:
            f.placement = b * f.placement
            model.frames[i] = f


def load_arm(placement: ArmPlacement, rig: RigDescription) -> ArmModel:
    """Build the model of `rig.robot_model` carrying `placement.tool` at `placement`'s base pose."""
    spec = ARM_SPECS.get(rig.robot_model)
    if spec is None:
        raise ValueError(f"unknown robot_model '{rig.robot_model}', expected one of {sorted(ARM_SPECS)}")
    tool = placement.tool
    path = composed_urdf(spec, tool, rig.bucket, rig.camera)
    model = pin.buildModelFromUrdf(str(path))
    if model.nq != model.nv or any(model.joints[j].nq != 1 for j in range(1, model.njoints)):
        raise ValueError(f"{path}: only 1-DoF revolute/prismatic joints are supported")
    base = base_transform(placement)
    _move_root(model, base)
    data = model.createData()
    dof = model.nq
    vmax = np.array(model.velocityLimit, dtype=float)
    amax = vmax / ACCEL_TIME_S
    home = np.array(placement.home_q_rad if len(placement.home_q_rad) == dof
                    else _DEFAULT_HOMES.get(spec.name, np.zeros(dof)), dtype=float)
    tool_frame = TOOL_FRAMES[tool] or spec.flange_link
    offset = np.array([0.0, 0.0, -rig.bucket.depth_m / 2]) if tool == "bucket" else np.zeros(3)
    arm = ArmModel(
        name=f"{spec.name}+{tool}", robot=spec.name, tool=tool, urdf_path=path, base=base,
        joint_names=tuple(model.names[1:]), lower=np.array(model.lowerPositionLimit, dtype=float),
        upper=np.array(model.upperPositionLimit, dtype=float), vmax=vmax, amax=amax, jmax=amax / JERK_TIME_S,
        tau_max=np.array(model.effortLimit, dtype=float), home_q=home, flange_frame=spec.flange_link,
        tool_frame=tool_frame, payload_offset_m=offset, pin_model=model, pin_data=data)
    arm.home_q = np.clip(arm.home_q, arm.lower, arm.upper)
    # Reach bound: the chain's joint-to-joint distances from the second joint out to the tool frame (triangle
    # inequality), evaluated at q = 0 where they are the fixed link offsets.
    pin.framesForwardKinematics(model, data, np.zeros(dof))
    origins = [data.oMi[j].translation.copy() for j in range(2, model.njoints)]
    origins.append(data.oMf[model.getFrameId(tool_frame)].translation.copy())
    arm.shoulder_m = origins[0]
    arm.reach_m = float(sum(np.linalg.norm(b - a) for a, b in zip(origins[:-1], origins[1:])))
    return arm


def _movable_joints(client: int, body: int) -> list[tuple[int, str]]:
    out = []
    for j in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, j, physicsClientId=client)
        if info[2] in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
            out.append((j, info[1].decode()))
    return out


def load_pybullet(client_id: int, model: ArmModel, q=None) -> int:
    """Load `model.urdf_path` into PyBullet at the base pose (fixed base, inertias from the file); returns the body id.

    The movable joints are checked to be exactly `model.joint_names` in order, so `set_pybullet_joints` and the
    Pinocchio model index joints the same way. The arm starts at `q` (default: home).
    """
    pos = model.base[:3, 3]
    quat = Pose.from_matrix(model.base).quaternion
    body = p.loadURDF(str(model.urdf_path), basePosition=pos.tolist(), baseOrientation=quat, useFixedBase=True,
                      flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client_id)
    names = tuple(name for _, name in _movable_joints(client_id, body))
    if names != model.joint_names:
        p.removeBody(body, physicsClientId=client_id)
        raise ValueError(f"{model.urdf_path}: PyBullet joints {names} differ from Pinocchio's {model.joint_names}")
    set_pybullet_joints(client_id, body, model.home_q if q is None else q)
    return body


def set_pybullet_joints(client: int, body: int, q) -> None:
    """Teleport the body's movable joints (URDF chain order) to `q` (rad), at rest."""
    joints = _movable_joints(client, body)
    q = np.asarray(q, dtype=float)
    if len(q) != len(joints):
        raise ValueError(f"body {body} has {len(joints)} movable joints, got {len(q)} values")
    for (j, _), qj in zip(joints, q):
        p.resetJointState(body, j, float(qj), 0.0, physicsClientId=client)


def pybullet_link_index(client: int, body: int, link: str) -> int:
    """PyBullet's index of the link named `link` (-1 for the base link)."""
    if p.getBodyInfo(body, physicsClientId=client)[0].decode() == link:
        return -1
    for j in range(p.getNumJoints(body, physicsClientId=client)):
        if p.getJointInfo(body, j, physicsClientId=client)[12].decode() == link:
            return j
    raise ValueError(f"body {body} has no link '{link}'")
