"""A rig as the orchestrator sees it: the four device kinds, a clock, the solved poses and the motion planner.

Built by a backend factory (`drivers.sim.rig.build_sim_rig` for the simulated lab); the orchestrator only calls
the devices through their Protocols. `truth` is present on simulated rigs only (sim_truth of the run format).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from drivers.base import Arm, Camera, LoadLogger, Operator
from drivers.errors import ConnectErrors
from drivers.rig import RigDescription


class Clock(Protocol):
    """The rig's time base: simulated on a sim rig (sleep advances the world), the host's monotonic clock on a real
    one. Logger sample times and phase boundaries are on this clock."""

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class HostClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))


@dataclass
class Rig:
    description: RigDescription
    dump_arm: Arm
    camera_arm: Arm
    camera: Camera
    logger: LoadLogger
    operator: Operator
    clock: Clock
    poses: Any                      # drivers.robot.poses.RigPoses
    plan: Callable[..., Any]        # plan(waypoints, arm="dump"|"camera", override) -> JointTrajectory
    truth: Callable[[], dict] | None = None
    on_cycle: Callable[[int], None] | None = None   # told the rig's cycle ordinal (from 0) as each cycle starts
    kind: str = "sim"
    extras: dict = field(default_factory=dict)

    @property
    def devices(self) -> dict[str, Any]:
        return {"dump_arm": self.dump_arm, "camera_arm": self.camera_arm, "camera": self.camera,
                "logger": self.logger}

    def connect_all(self, timeout_s: float = 10.0) -> None:
        """Connect every device; report all failures together rather than the first one."""
        errors: dict[str, BaseException] = {}
        for name, dev in self.devices.items():
            try:
                if not dev.connected:
                    dev.connect(timeout_s)
            except Exception as e:  # noqa: BLE001 - collected and re-raised together
                errors[name] = e
        if errors:
            raise ConnectErrors(errors)

    def stop_all(self) -> None:
        """Stop both arms and the scan at once; never raises (called from fault and interrupt paths)."""
        for dev in (self.dump_arm, self.camera_arm, self.logger):
            try:
                dev.stop()
            except Exception:  # noqa: BLE001 - a stop must reach every device
                pass

    def disconnect_all(self) -> None:
        for dev in self.devices.values():
            try:
                dev.disconnect()
            except Exception:  # noqa: BLE001
                pass

    def identities(self) -> dict[str, dict]:
        """Each device's identity for the manifest, with the logger's calibration in force."""
        out = {name: dev.identity() for name, dev in self.devices.items()}
        cal = self.logger.calibration
        out["logger"]["calibration"] = {"zero_v": list(cal.zero_v), "span_kg_per_v": list(cal.span_kg_per_v)}
        return out
