"""Simulated iiwa arm: kinematics and limits from the robot model, motions in simulated time, noisy joint-torque
sensing, and the physical side effects of moving the bucket through the shared world (digging in the bin loads
it; tipping it over the box pours the load).

Arm motions are kinematic: the arm follows the planned trajectory exactly in simulated time (the clock advances by
its duration), which is how a position-controlled iiwa behaves within its limits. Physics runs only where material
moves (the pour).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.sim.faults import FaultInjector
from drivers.types import JointTrajectory, MotionResult, Pose

POUR_TILT_RAD = math.radians(45.0)  # a trajectory tilting the loaded bucket beyond this pours it
POSE_STRIDE = 5                     # trajectory samples (4 ms each) per bucket pose handed to the world


class SimArm:
    """One simulated arm. `role` is 'dump' (carries the bucket) or 'camera'."""

    def __init__(self, world, model, body_id: int | None, *, role: str, name: str, seed: int = 0,
                 faults: FaultInjector | None = None, planner: Callable[..., JointTrajectory] | None = None,
                 checker: Callable[[JointTrajectory], None] | None = None,
                 dig_mass: Callable[[np.random.Generator], float] | None = None,
                 in_material: Callable[[np.ndarray], bool] | None = None,
                 torque_noise_nm: float = 0.15, q0: np.ndarray | None = None) -> None:
        self.world = world
        self.model = model
        self.body_id = body_id
        self.role = role
        self.name = name
        self.dof = model.dof
        self.faults = faults
        self.planner = planner
        self.checker = checker
        self.dig_mass = dig_mass
        self.in_material = in_material or (lambda xyz: False)
        self.torque_noise_nm = torque_noise_nm
        self._rng = np.random.default_rng([seed, 0xA53])
        self._q = np.array(q0 if q0 is not None else np.zeros(self.dof), dtype=float)
        self._connected = False
        self.last_trajectory: JointTrajectory | None = None
        self._show()

    # --- Connectable ---------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self, timeout_s: float = 10.0) -> None:
        if self._connected:
            raise AlreadyConnected("connected already", device=self.name)
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def identity(self) -> dict:
        return {"backend": "sim", "model": self.model.name, "role": self.role, "dof": self.dof,
                "urdf": str(self.model.urdf_path.name)}

    def _require(self) -> None:
        if not self._connected:
            raise NotConnected("call connect() first", device=self.name)
        if self.faults is not None and self.faults.fire("arm.connection_lost", self.name):
            self._connected = False
            raise DeviceFault.connection_lost(self.name)

    # --- readings --------------------------------------------------------------------------------------------------
    def joint_positions(self, timeout_s: float = 2.0) -> np.ndarray:
        self._require()
        return self._q.copy()

    def flange_pose(self, timeout_s: float = 2.0) -> Pose:
        self._require()
        return Pose.from_matrix(self.model.fk(self._q, frame="flange"))

    def tool_pose(self) -> np.ndarray:
        return self.model.fk(self._q, frame="tool")

    def true_joint_positions(self) -> np.ndarray:
        """The joints as simulated, past the link: no connection check and no injected fault drawn. For the
        simulator's own checks (a KST emulator's collision check of the other arm), never for the orchestrator."""
        return self._q.copy()

    def payload_kg(self) -> float:
        """The load this arm carries: what is in the bucket on the dumping arm, nothing on the camera arm."""
        return self.world.bucket_content_kg if self.role == "dump" else 0.0

    def measured_torques(self, timeout_s: float = 2.0) -> np.ndarray:
        """Joint torques of a still arm: gravity of links, tool and the bucket's load, plus sensor noise."""
        self._require()
        tau = self.model.gravity_torques(self._q, payload_kg=self.payload_kg())
        return tau + self._rng.normal(0.0, self.torque_noise_nm, self.dof)

    # --- motion ----------------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Nothing to halt: a simulated motion runs to its end (or its protective stop) inside `move_trajectory`,
        in simulated time and in the caller's thread, so no motion is ever in flight when a stop can be asked."""

    def move_to(self, target: np.ndarray, velocity_override: float, timeout_s: float) -> MotionResult:
        self._require()
        if self.planner is None:
            raise LimitViolation("this arm has no planner", device=self.name)
        traj = self.planner([self._q, np.asarray(target, dtype=float)], override=velocity_override)
        return self.move_trajectory(traj, timeout_s)

    def move_trajectory(self, trajectory: JointTrajectory, timeout_s: float) -> MotionResult:
        self._require()
        q = trajectory.positions
        if np.abs(q[0] - self._q).max() > 1e-3:
            raise LimitViolation(f"trajectory starts {np.abs(q[0] - self._q).max():.4f} rad away from the arm",
                                 device=self.name, what="trajectory start", limit=1e-3)
        lo, hi = self.model.lower, self.model.upper
        bad = np.argwhere((q < lo - 1e-9) | (q > hi + 1e-9))
        if bad.size:
            i, j = bad[0]
            raise LimitViolation(f"joint {j + 1} at t={trajectory.time_s[i]:.3f} s: {q[i, j]:.4f} rad outside "
                                 f"[{lo[j]:.4f}, {hi[j]:.4f}]", device=self.name, what=f"joint {j + 1}",
                                 limit=(lo[j], hi[j]), value=q[i, j])
        if self.checker is not None:
            self.checker(trajectory)
        duration = trajectory.duration_s
        if self.faults is not None and self.faults.fire("arm.protective_stop", self.name):
            k = int(self._rng.integers(1, max(2, len(q))))
            self._follow(trajectory, k)
            raise DeviceFault.protective_stop(self.name, f"at t={trajectory.time_s[k - 1]:.2f} s of {duration:.2f} s")
        if duration > timeout_s:
            raise DriverTimeout(f"motion of {duration:.1f} s exceeds the call timeout", device=self.name,
                                timeout_s=timeout_s)
        self._follow(trajectory, len(q))
        return MotionResult(duration, self._q.copy())

    def _follow(self, trajectory: JointTrajectory, n: int) -> None:
        """Carry out the first n samples: dig if the bucket passes through the material, pour if it tips loaded."""
        t, q = trajectory.time_s[:n], trajectory.positions[:n]
        if self.role == "dump" and n > 1:
            # The bucket's path at 20 ms steps (and the last sample): the world interpolates poses between them,
            # and the bucket moves at most about 2 cm in 20 ms. Cuts the forward kinematics five-fold.
            keep = np.unique(np.r_[np.arange(0, n, POSE_STRIDE), n - 1])
            t, q = t[keep], q[keep]
            tools = [self.model.fk(qi, frame="tool") for qi in q]
            inside = np.flatnonzero([self.in_material(T[:3, 3]) for T in tools])
            if inside.size and self.world.bucket_content_kg <= 0.0 and self.dig_mass is not None:
                self.world.load_bucket(self.dig_mass(self._rng))
            # Only what happens after the bucket leaves the material can pour it.
            k0 = int(inside[-1]) + 1 if inside.size else 0
            tilts = np.array([math.acos(max(-1.0, min(1.0, T[2, 2]))) for T in tools[k0:]])
            if self.world.bucket_content_kg > 0.0 and tilts.size and (tilts > POUR_TILT_RAD).any():
                self.world.advance(float(t[k0] - t[0]))
                self.world.pour(list(zip(t[k0:] - t[k0], tools[k0:])), duration_s=float(t[-1] - t[k0]))
                self._q = q[-1].copy()
                self._show()
                return
        self.world.advance(float(t[-1] - t[0]) if len(t) > 1 else 0.0)
        self._q = q[-1].copy()
        self._show()

    def _show(self) -> None:
        if self.body_id is not None:
            self.world.set_joint_positions(self.body_id, self._q)
