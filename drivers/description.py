"""The rig description: where things are and how big they are, as data shared by the simulated and the real rig.

Which backend drives each device is a separate choice (a rig file, drivers.rigs); this module only says what the lab
looks like. It imports nothing of the project, so the simulated world, the device simulators, the robot models and
the models package can all read it without depending on how a rig is assembled.

World frame: z up, origin on the floor at the dumping arm's base. Box frame: origin at load cell 1 (corner O of the
paper), x along the long side, y along the short side, z up from the box floor; cells are numbered counter-clockwise
seen from above: 1 at (0, 0), 2 at (L, 0), 3 at (L, W), 4 at (0, W).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmPlacement(_Strict):
    """An arm's base in the world and its rest configuration."""

    base_xyz_m: Vec3
    base_yaw_rad: float = 0.0
    tool: str = Field(description="tool mounted on the flange: 'bucket' or 'camera'")
    home_q_rad: tuple[float, ...] = (0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0)


class BoxGeometry(_Strict):
    """The instrumented box (the truck body): inner size, wall, its tare mass, and the load cells at its corners."""

    length_m: float = Field(0.40, gt=0, description="inner length, box x")
    width_m: float = Field(0.25, gt=0, description="inner width, box y")
    depth_m: float = Field(0.15, gt=0, description="inner depth")
    wall_m: float = Field(0.006, gt=0)
    mass_kg: float = Field(1.2, gt=0, description="empty box, carried by the cells and removed by tare")
    origin_xyz_m: Vec3 = Field((0.675, -0.20, 0.25), description="world position of cell 1 at the box floor")
    yaw_rad: float = Field(math.pi / 2, description="world yaw of the box x axis")

    def box_to_world(self) -> np.ndarray:
        """4 × 4 transform from box frame to world frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        t = np.eye(4)
        t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        t[:3, 3] = self.origin_xyz_m
        return t

    def rim_corners_world(self) -> np.ndarray:
        """The inner top rim's corners (4, 3) in the world, counter-clockwise from above cell 1: the box's opening,
        which the networks' region of interest and the reports' outline are drawn from."""
        L, W, D = self.length_m, self.width_m, self.depth_m
        corners = np.array([[0, 0, D, 1], [L, 0, D, 1], [L, W, D, 1], [0, W, D, 1]], dtype=float)
        return (self.box_to_world() @ corners.T).T[:, :3]

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy)
        return (xy[..., 0] >= 0) & (xy[..., 0] <= self.length_m) & (xy[..., 1] >= 0) & (xy[..., 1] <= self.width_m)


class BinGeometry(_Strict):
    """The material bin beside the dumping arm, where the bucket digs."""

    center_xyz_m: Vec3 = Field((0.0, -0.55, 0.10), description="world position of the bin floor's centre")
    length_m: float = 0.40
    width_m: float = 0.30
    depth_m: float = 0.20
    fill_height_m: float = Field(0.12, description="height of the material surface above the bin floor")


class BucketGeometry(_Strict):
    """The bucket tool. Its frame `bucket` sits at the centre of the opening, z out of the opening (up when carrying),
    x towards the lip the material pours over; tipping turns z towards +x."""

    length_m: float = 0.11
    width_m: float = 0.09
    depth_m: float = 0.06
    wall_m: float = 0.004
    mass_kg: float = Field(0.35, description="3D-printed bucket and its mount")
    standoff_m: float = Field(0.10, description="flange to the bucket's opening along the flange z axis")


class CameraGeometry(_Strict):
    """The camera on the camera arm's flange; image size and vertical field of view."""

    width_px: int = Field(640, gt=0)
    height_px: int = Field(480, gt=0)
    vfov_deg: float = Field(58.0, gt=0, lt=170)
    standoff_m: float = Field(0.05, description="flange to the optical centre along the flange z axis")
    near_m: float = 0.05
    far_m: float = 3.0


class Viewpoint(_Strict):
    """A camera viewpoint: the optical centre in the box frame and the point (box frame) it looks at."""

    name: str
    eye_box_m: Vec3
    target_box_m: Vec3


def default_viewpoints() -> tuple[Viewpoint, ...]:
    # The paper's two oblique views, from beyond the long side at y = 0 (the camera arm's side) and beyond the short
    # side at x = 0, and one from above the middle of the box. Both oblique views stand on the same side: 8 % of the
    # floor is hidden from both and every slope facing +x or +y faces away. From overhead every inner wall and the
    # whole floor are in sight, so where the pile meets each wall (its height there) shows; see docs/model-report.md.
    return (
        Viewpoint(name="long_side", eye_box_m=(0.20, -0.20, 0.60), target_box_m=(0.20, 0.125, 0.0)),
        Viewpoint(name="short_side", eye_box_m=(-0.22, 0.05, 0.42), target_box_m=(0.20, 0.125, 0.0)),
        Viewpoint(name="overhead", eye_box_m=(0.20, 0.09, 0.50), target_box_m=(0.20, 0.125, 0.0)),
    )


class DumpGrid(_Strict):
    """The grid of commanded dump points over the box (box frame), numbered row-major from O: 1..rows*cols."""

    rows: int = Field(3, ge=1)
    cols: int = Field(3, ge=1)
    margin_fraction: float = Field(0.25, ge=0, lt=0.5, description="outer points this fraction of L/W from walls")
    lip_height_m: float = Field(0.22, gt=0, description="height of the bucket opening above the box floor")

    def points(self, box: BoxGeometry) -> np.ndarray:
        fx = np.linspace(self.margin_fraction, 1 - self.margin_fraction, self.cols) if self.cols > 1 else [0.5]
        fy = np.linspace(self.margin_fraction, 1 - self.margin_fraction, self.rows) if self.rows > 1 else [0.5]
        return np.array([[x * box.length_m, y * box.width_m] for y in fy for x in fx])


class RigDescription(_Strict):
    """The whole lab: two arms, box, bin, bucket, camera, viewpoints and dump grid."""

    # Homes keep both arms clear of each other and of the box: the dumping arm rests above the bin, the camera arm
    # leans back and looks over the box from above. The camera arm stands 0.3 m towards the bin's end so that the
    # short-side viewpoint is within its wrist's ±120° (from y = 0 it was out of reach).
    dump_arm: ArmPlacement = ArmPlacement(base_xyz_m=(0.0, 0.0, 0.0), tool="bucket",
                                          home_q_rad=(-math.pi / 2, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0))
    camera_arm: ArmPlacement = ArmPlacement(base_xyz_m=(1.05, -0.30, 0.0), base_yaw_rad=math.pi, tool="camera",
                                            home_q_rad=(0.0, -0.4, 0.0, -1.0, 0.0, 1.2, 0.0))
    box: BoxGeometry = BoxGeometry()
    bin: BinGeometry = BinGeometry()
    bucket: BucketGeometry = BucketGeometry()
    camera: CameraGeometry = CameraGeometry()
    viewpoints: tuple[Viewpoint, ...] = Field(default_factory=default_viewpoints)
    grid: DumpGrid = DumpGrid()
    robot_model: str = Field("iiwa14", description="'iiwa14' (the project's URDF) or an example-robot-data arm")

    @model_validator(mode="after")
    def _check(self) -> "RigDescription":
        names = [v.name for v in self.viewpoints]
        if len(set(names)) != len(names):
            raise ValueError(f"viewpoints: names must be unique, got {names}")
        return self

    def dump_points_box(self) -> np.ndarray:
        """(N, 2) commanded dump points in the box frame; position_id i is row i-1."""
        return self.grid.points(self.box)

    def box_to_world(self, xyz_box) -> np.ndarray:
        p = np.append(np.asarray(xyz_box, dtype=float), 1.0)
        return (self.box.box_to_world() @ p)[:3]

    def world_to_box(self, xyz_world) -> np.ndarray:
        p = np.append(np.asarray(xyz_world, dtype=float), 1.0)
        return (np.linalg.inv(self.box.box_to_world()) @ p)[:3]
