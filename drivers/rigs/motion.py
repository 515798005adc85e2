"""The motion side of a rig, the same for every backend: both arms' models from the description, every named pose
solved and checked, and the planner. The simulated and the lab rig (and the pre-run check) all go through here, so
a pose or a trajectory cannot differ between them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Callable

from drivers.description import RigDescription
from drivers.robot.collision import CollisionChecker
from drivers.robot.model import ArmModel, load_arm
from drivers.robot.poses import RigPoses, solve_rig_poses
from drivers.robot.trajectory import plan_trajectory
from drivers.types import JointTrajectory

ROLES = ("dump", "camera")


def arm_models(description: RigDescription) -> dict[str, ArmModel]:
    """Both arms' models (URDF, limits, base in the world) by role, 'dump' first (the order of their bodies in a
    simulated world)."""
    return {"dump": load_arm(description.dump_arm, description),
            "camera": load_arm(description.camera_arm, description)}


def solve_poses(description: RigDescription, models: dict[str, ArmModel], max_payload_kg: float) -> RigPoses:
    """Solve and check every pose of the rig: reach, joint range, torques with `max_payload_kg` in the bucket and
    collisions (with the scene and between the arms). Raises LimitViolation naming the first that fails."""
    checker = CollisionChecker(description, models)
    return solve_rig_poses(description, models["dump"], models["camera"], checker, max_payload_kg=max_payload_kg)


@dataclass(frozen=True)
class Planner:
    """Time-optimal rest-to-rest trajectories (Ruckig) through joint waypoints, within an arm's scaled limits."""

    models: dict[str, ArmModel]

    def __call__(self, waypoints: Sequence[Sequence[float]], arm: str = "dump",
                 override: float = 1.0) -> JointTrajectory:
        """`arm` is 'dump' or 'camera'; `override` scales velocity, acceleration and jerk limits, (0, 1]."""
        return plan_trajectory(waypoints, self.models[arm], override)

    def for_arm(self, arm: str) -> Callable[..., JointTrajectory]:
        """This planner bound to one arm: `plan(waypoints, override=1.0)`, what a simulated arm plans `move_to` with."""
        return partial(self, arm=arm)
