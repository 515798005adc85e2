"""Device contracts: small runtime-checkable capability Protocols composed into the device kinds.

The orchestrator depends on these and nothing else; a backend (simulated or real) satisfies them structurally, with
no base class. Every call that talks to a device takes `timeout_s` and raises `drivers.errors.DriverTimeout` when it
runs out. Units are SI, angles rad.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from drivers.types import Calibration, Frame, JointTrajectory, LoadSamples, MotionResult, Pose


@runtime_checkable
class Connectable(Protocol):
    """Open and close the link to a device. `name` identifies it in errors and in the run manifest."""

    name: str

    def connect(self, timeout_s: float = 10.0) -> None: ...

    def disconnect(self) -> None: ...

    @property
    def connected(self) -> bool: ...

    def identity(self) -> dict:
        """Model, serial or backend, firmware: what the run manifest records about the device."""
        ...


@runtime_checkable
class Stoppable(Protocol):
    def stop(self) -> None:
        """Stop any motion or acquisition at once. Must be safe to call at any time, from a signal handler too."""
        ...


@runtime_checkable
class Arm(Connectable, Stoppable, Protocol):
    """A 7-joint arm (iiwa 14 R820). Positions rad, torques N·m, poses in the world frame."""

    dof: int

    def joint_positions(self, timeout_s: float = 2.0) -> np.ndarray: ...

    def flange_pose(self, timeout_s: float = 2.0) -> Pose: ...

    def measured_torques(self, timeout_s: float = 2.0) -> np.ndarray: ...

    def move_trajectory(self, trajectory: JointTrajectory, timeout_s: float) -> MotionResult:
        """Execute a planned joint trajectory; returns when the motion has ended."""
        ...

    def move_to(self, target: np.ndarray, velocity_override: float, timeout_s: float) -> MotionResult:
        """Move to a joint target with the device's own planner at `velocity_override` (0, 1] of the limits."""
        ...


@runtime_checkable
class Camera(Connectable, Protocol):
    def capture(self, timeout_s: float = 2.0) -> Frame: ...


@runtime_checkable
class LoadLogger(Connectable, Stoppable, Protocol):
    """A multi-channel load-cell logger with a continuous hardware-paced scan."""

    channels: int

    def start_scan(self, rate_hz: float) -> float:
        """Start a continuous scan of every channel; returns the rate the device actually runs at."""
        ...

    def stop_scan(self) -> None: ...

    def read(self, timeout_s: float = 2.0) -> LoadSamples:
        """All samples acquired since the last read (or the scan start)."""
        ...

    @property
    def calibration(self) -> Calibration: ...

    def set_calibration(self, calibration: Calibration) -> None: ...


@runtime_checkable
class Operator(Protocol):
    """Manual steps on a real rig (place the box, empty it): ask and wait for confirmation."""

    def request(self, step: str, message: str, timeout_s: float | None = None) -> bool:
        """Ask for `step`; True once done, False when declined. Raises DriverTimeout when nobody answers."""
        ...
