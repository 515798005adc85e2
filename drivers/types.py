"""Reading and command types shared by every backend. SI units throughout: m, s, kg, N, N·m, V, rad."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A rigid transform: `position` [x, y, z] in m and `quaternion` [x, y, z, w] (PyBullet's order)."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def matrix(self) -> np.ndarray:
        """The 4 × 4 homogeneous matrix of this pose."""
        x, y, z, w = self.quaternion
        rot = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = self.position
        return out

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> "Pose":
        r = np.asarray(m)[:3, :3]
        # Shepperd's method: pick the largest diagonal term for numerical stability.
        tr = np.trace(r)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
        p = np.asarray(m)[:3, 3]
        return cls((float(p[0]), float(p[1]), float(p[2])), (float(x), float(y), float(z), float(w)))


@dataclass(frozen=True)
class JointTrajectory:
    """A sampled joint trajectory: `time_s` (n,), `positions`/`velocities`/`accelerations` (n, dof).

    Produced by the Ruckig planner; a backend executes it as timed waypoints. `duration_s` is the last time.
    """

    time_s: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1]) if len(self.time_s) else 0.0

    @property
    def target(self) -> np.ndarray:
        return self.positions[-1]


@dataclass(frozen=True)
class MotionResult:
    """What a finished motion reports: its duration in the device's time (simulated or real) and the final joints."""

    duration_s: float
    final_positions: np.ndarray


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention: x right, y down, z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy}


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion [x, y, z, w] (PyBullet's order, as in the cycle records)."""
    x, y, z, w = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def project(points_world: np.ndarray, position, quaternion, intrinsics: dict) -> np.ndarray:
    """Pixel coordinates (n, 2) of world points through an OpenCV-frame camera (z forward, x right, y down) at
    `position`/`quaternion` (a frame's camera pose) with `intrinsics` (fx, fy, cx, cy). Raises ValueError when a
    point lies behind the camera."""
    r = quat_to_matrix(quaternion)
    pc = (np.asarray(points_world, dtype=float) - np.asarray(position, dtype=float)) @ r
    if np.any(pc[:, 2] <= 1e-6):
        raise ValueError("a box corner lies behind the camera")
    u = intrinsics["fx"] * pc[:, 0] / pc[:, 2] + intrinsics["cx"]
    v = intrinsics["fy"] * pc[:, 1] / pc[:, 2] + intrinsics["cy"]
    return np.stack([u, v], axis=1)


def pinhole_from_vfov(width: int, height: int, vfov_deg: float) -> Intrinsics:
    """Square pixels, principal point at the image centre, the given vertical field of view (deg): an uncalibrated
    camera's intrinsics, for the simulated camera and for a real one without calibration alike."""
    fy = (height / 2) / math.tan(math.radians(vfov_deg) / 2)
    return Intrinsics(width=width, height=height, fx=fy, fy=fy, cx=(width - 1) / 2, cy=(height - 1) / 2)


@dataclass(frozen=True)
class Frame:
    """One captured image: `rgb` (h, w, 3) uint8, `time_s` on the device clock, the camera pose in the world."""

    rgb: np.ndarray
    time_s: float
    intrinsics: Intrinsics
    camera_pose: Pose | None = None


@dataclass(frozen=True)
class Calibration:
    """Per-channel linear calibration: kg = (volts - zero_v) * span_kg_per_v."""

    zero_v: tuple[float, ...]
    span_kg_per_v: tuple[float, ...]

    def to_kg(self, volts: np.ndarray) -> np.ndarray:
        return (np.asarray(volts) - np.asarray(self.zero_v)) * np.asarray(self.span_kg_per_v)

    def checked(self, channels: int) -> "Calibration":
        """This calibration, if it has one zero and one span per channel of a `channels`-channel logger."""
        if len(self.zero_v) != channels or len(self.span_kg_per_v) != channels:
            raise ValueError(f"calibration needs {channels} channels")
        return self


@dataclass(frozen=True)
class AdcCodes:
    """The integer codes behind a block's volts, as the converter gave them, so a run can store those instead of
    floats: volts = (codes − zero) × volts_per_code, per channel (for the USB-1608FS-Plus: offset binary, zero 32768,
    FS / 32768 V per code). `codes` is (n, channels) of an integer dtype."""

    codes: np.ndarray
    zero: tuple[float, ...]
    volts_per_code: tuple[float, ...]

    def to_volts(self) -> np.ndarray:
        """Exactly the float64 volts a driver computes from its codes with this formula."""
        return (np.asarray(self.codes, dtype=float) - np.asarray(self.zero)) * np.asarray(self.volts_per_code)

    @property
    def scale(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return tuple(self.zero), tuple(self.volts_per_code)


@dataclass(frozen=True)
class LoadSamples:
    """A block of logger samples: `time_s` (n,) on the logger clock, `volts` and `kg` (n, channels).

    `kg` applies the logger's calibration (not tared: tare is the orchestrator's job). `overload` (n, channels) is
    true where a cell was above its safe load or the ADC clipped. `adc` holds the converter's codes behind `volts`
    where the logger has them (None where it gives only volts).
    """

    time_s: np.ndarray
    volts: np.ndarray
    kg: np.ndarray
    overload: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=bool))
    adc: AdcCodes | None = None

    def __len__(self) -> int:
        return len(self.time_s)

    @staticmethod
    def concat(blocks: "list[LoadSamples]") -> "LoadSamples":
        """One block of several; it keeps the codes only if every non-empty block has them on one scale."""
        if not blocks:
            empty = np.zeros((0, 4))
            return LoadSamples(np.zeros(0), empty, empty, np.zeros((0, 4), dtype=bool))
        adc = None
        coded = [b.adc for b in blocks if len(b)]
        if coded and all(a is not None and a.scale == coded[0].scale for a in coded):
            adc = AdcCodes(np.concatenate([a.codes for a in coded]), coded[0].zero, coded[0].volts_per_code)
        return LoadSamples(np.concatenate([b.time_s for b in blocks]), np.concatenate([b.volts for b in blocks]),
                           np.concatenate([b.kg for b in blocks]), np.concatenate([b.overload for b in blocks]),
                           adc)
