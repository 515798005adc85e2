"""A rig as the orchestrator sees it: the four device kinds, an operator, a clock, the arms' models, the solved poses
and the motion planner; on a simulated rig also the world behind the devices (`SimParts`).

Built, never connected, by a builder (`drivers.rigs.sim.build_sim_rig`, `drivers.rigs.sim_kst.build_sim_kst_rig`,
`drivers.rigs.lab.build_lab_rig`); the engine connects it (`connect_all`) and only calls the devices through their
Protocols. A rig owns what it was built with: `close()` (or leaving `with build_...() as rig:`) disconnects every
device and closes the simulated world, once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol

from drivers.base import Arm, Camera, LoadLogger, Operator
from drivers.errors import ConnectErrors
from drivers.description import RigDescription

if TYPE_CHECKING:  # annotations only: a lab rig never imports the simulator
    from drivers.arm.kst_sim import KstEmulator
    from drivers.arm.sim import SimArm
    from drivers.rigs.motion import Planner
    from drivers.robot.model import ArmModel
    from drivers.robot.poses import RigPoses
    from drivers.sim.faults import FaultInjector
    from drivers.sim.world import SimWorld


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
class SimParts:
    """What only a simulated rig has: the world its devices share, the fault injector they draw from, the simulated
    arms (on a `sim-kst` rig the ones behind the KST emulators, not the rig's arms) and, on `sim-kst`, the
    emulators by role. Tests and benchmarks look through these; the engine never does."""

    world: SimWorld
    faults: FaultInjector
    arms: dict[str, SimArm]
    emulators: dict[str, KstEmulator] = field(default_factory=dict)


#: Connects the two arms (by role, only those not connected yet) within `timeout_s`; returns failures by device name.
ArmConnector = Callable[[dict[str, Arm], float], dict[str, BaseException]]


class Rig:
    """The devices, clock, models, poses and planner of one rig, and what a simulated rig adds.

    `poses` may be given solved, or as a function that solves them: a lab rig solves its poses only once its arms
    are connected (see `connect_all`). `truth` (the cycle's simulator truth, the run format's sim_truth) and
    `on_cycle` (told the rig's cycle ordinal, from 0, as each cycle starts) are None on a real rig. `on_connected`,
    set by whoever runs the rig, is called each time `connect_all` has connected every device: a worker's hello
    (the devices' identities for the manifest) waits for it, since a real device's serial or port is known only
    once it is connected.
    """

    def __init__(self, *, description: RigDescription, dump_arm: Arm, camera_arm: Arm, camera: Camera,
                 logger: LoadLogger, operator: Operator, clock: Clock, models: dict[str, ArmModel],
                 poses: RigPoses | Callable[[], RigPoses], plan: Planner, kind: str,
                 truth: Callable[[], dict] | None = None, on_cycle: Callable[[int], None] | None = None,
                 sim: SimParts | None = None, connect_arms: ArmConnector | None = None) -> None:
        self.description = description
        self.dump_arm = dump_arm
        self.camera_arm = camera_arm
        self.camera = camera
        self.logger = logger
        self.operator = operator
        self.clock = clock
        self.models = models
        self.plan = plan
        self.kind = kind
        self.truth = truth
        self.on_cycle = on_cycle
        self.sim = sim
        self.on_connected: Callable[[], None] | None = None
        self._connect_arms = connect_arms
        self._poses, self._solve_poses = (None, poses) if callable(poses) else (poses, None)
        self._closed = False

    @property
    def poses(self) -> RigPoses:
        """Every named joint configuration, solved and checked (solved on first use if the builder deferred it)."""
        if self._poses is None:
            self._poses = self._solve_poses()
        return self._poses

    @property
    def devices(self) -> dict[str, Arm | Camera | LoadLogger]:
        return {"dump_arm": self.dump_arm, "camera_arm": self.camera_arm, "camera": self.camera,
                "logger": self.logger}

    def connect_all(self, timeout_s: float = 10.0) -> None:
        """Connect every device not connected yet; report all failures together (ConnectErrors), not the first.

        The arms come first (on a lab rig both at once, each KST app accepting its client only within 60 s of its
        start), then the poses are solved if they were deferred, then the camera and the logger. What did connect
        stays connected: `close()` undoes it."""
        errors: dict[str, BaseException] = {}
        arms = {"dump": self.dump_arm, "camera": self.camera_arm}
        waiting = {role: arm for role, arm in arms.items() if not arm.connected}
        if self._connect_arms is not None and waiting:
            errors.update(self._connect_arms(waiting, timeout_s))
        else:
            for role, arm in waiting.items():
                self._connect(f"{role}_arm", arm, timeout_s, errors)
        self.poses  # noqa: B018 - solved now if deferred: after the arms' connects, before anything slow
        self._connect("camera", self.camera, timeout_s, errors)
        self._connect("logger", self.logger, timeout_s, errors)
        if errors:
            raise ConnectErrors({name: errors[name] for name in self.devices if name in errors})
        if self.on_connected is not None:
            self.on_connected()

    @staticmethod
    def _connect(name: str, dev, timeout_s: float, errors: dict[str, BaseException]) -> None:
        try:
            if not dev.connected:
                dev.connect(timeout_s)
        except Exception as e:  # noqa: BLE001 - collected and re-raised together
            errors[name] = e

    def stop_all(self) -> None:
        """Stop both arms and the scan at once; never raises (called from fault and interrupt paths)."""
        for dev in (self.dump_arm, self.camera_arm, self.logger):
            try:
                dev.stop()
            except Exception:  # noqa: BLE001 - a stop must reach every device
                pass

    def disconnect_all(self) -> None:
        """Disconnect every device; never raises. The rig can be connected again (the engine reconnects a lost link
        device by device; this is for the end of a rig's use)."""
        for dev in self.devices.values():
            try:
                dev.disconnect()
            except Exception:  # noqa: BLE001
                pass

    def close(self) -> None:
        """Disconnect every device, then close the simulated world; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        self.disconnect_all()
        if self.sim is not None:
            self.sim.world.close()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def identities(self) -> dict[str, dict]:
        """Each device's identity for the manifest, with the logger's calibration in force."""
        out = {name: dev.identity() for name, dev in self.devices.items()}
        cal = self.logger.calibration
        out["logger"]["calibration"] = {"zero_v": list(cal.zero_v), "span_kg_per_v": list(cal.span_kg_per_v)}
        return out
