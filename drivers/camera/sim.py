"""Simulated camera: renders the shared world from wherever the camera arm holds it, with injectable faults.

A sibling of the real OpenCV camera behind the same `drivers.base.Camera` protocol; the orchestrator cannot tell
them apart except by `identity()`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, NotConnected
from drivers.description import CameraGeometry
from drivers.sim.faults import FaultInjector
from drivers.sim.look import Look
from drivers.sim.world import SimWorld
from drivers.types import Frame, Pose, pinhole_from_vfov


class SimCamera:
    """A pinhole camera rendered by the world's renderer (TinyRenderer unless `render.renderer` chose EGL).

    `pose_provider()` returns the 4 × 4 world pose of the optical frame (OpenCV axes: z along the optical axis, x
    right, y down), e.g. the camera arm's `camera` tool frame. Each capture takes `frame_period_s` of simulated time
    (one frame at 30 fps). Faults, asked of `faults` at each capture: "camera.connection_lost" (the device drops
    off: `DeviceFault` CONNECTION_LOST, disconnected), "camera.timeout" (no frame: `DriverTimeout` once the call's
    timeout has passed in simulated time), "camera.black_frame" (an all-zero image is returned; the orchestrator's
    validity check has to catch it).

    The world's `render.look` (drivers.sim.look) is what varies between this camera's photographs: each capture
    draws its own light, exposure, white balance, noise and pose error from the camera's own streams (the rig's
    seed and the camera's name, photograph by photograph), renders from the commanded pose moved by the pose error
    and develops the image; the frame's `camera_pose` stays the commanded one, as a real rig records it. Off (the
    default), a frame is exactly what the renderer drew.
    """

    def __init__(self, world: SimWorld, pose_provider: Callable[[], np.ndarray], geometry: CameraGeometry,
                 faults: FaultInjector | None = None, name: str = "camera", frame_period_s: float = 1.0 / 30.0) -> None:
        self.world = world
        self.pose_provider = pose_provider
        self.geometry = geometry
        self.faults = faults
        self.name = name
        self.frame_period_s = frame_period_s
        self.intrinsics = pinhole_from_vfov(geometry.width_px, geometry.height_px, geometry.vfov_deg)
        look = world.render_config.look
        self.look = Look(look, world.seed, name) if look.enabled else None
        self.photographs = 0                # rendered so far; photograph n draws look n
        self._connected = False

    def connect(self, timeout_s: float = 10.0) -> None:
        if self._connected:
            raise AlreadyConnected("already connected", device=self.name)
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def identity(self) -> dict:
        """What made the images, for the run manifest: the renderer actually used (an "auto" world that fell back
        says "tiny"), what it ran on, whether only what changed was redrawn, and the look (`render.look`: its preset
        and every parameter, and the mounting error drawn for this rig)."""
        g, w = self.geometry, self.world
        model = "PyBullet EGL pinhole" if w.renderer == "egl" else "PyBullet TinyRenderer pinhole"
        return {"backend": "sim", "model": model, "serial": self.name,
                "width": g.width_px, "height": g.height_px, "vfov_deg": g.vfov_deg,
                "intrinsics": self.intrinsics.as_dict(), "renderer": w.renderer,
                "renderer_detail": w.renderer_detail, "renderer_requested": w.render_config.renderer,
                "render_incremental": w.renders_incrementally,
                "look": self.look.describe() if self.look else {**w.render_config.look.model_dump(mode="json"),
                                                                "enabled": False}}

    def _fire(self, kind: str) -> bool:
        return self.faults is not None and self.faults.fire(kind, self.name)

    def capture(self, timeout_s: float = 2.0) -> Frame:
        """One RGB frame (h, w, 3) uint8 stamped with the simulated time at its end, with intrinsics and pose."""
        if not self._connected:
            raise NotConnected("capture before connect", device=self.name)
        if self._fire("camera.connection_lost"):
            self._connected = False
            raise DeviceFault.connection_lost(self.name)
        if self._fire("camera.timeout"):
            self.world.advance(timeout_s)
            raise DriverTimeout(f"no frame within {timeout_s:.2f} s", device=self.name, timeout_s=timeout_s)
        pose = np.asarray(self.pose_provider(), dtype=float)
        k = self.intrinsics
        if self._fire("camera.black_frame"):
            rgb = np.zeros((k.height, k.width, 3), dtype=np.uint8)
        elif self.look is None:
            rgb = self.world.render(pose, k, self.geometry.near_m, self.geometry.far_m)
            self.photographs += 1
        else:
            rc = self.world.render_config
            shot = self.look.shot(self.photographs, rc.light_direction, rc.diffuse)
            rgb = self.world.render(self.look.view(pose, shot), k, self.geometry.near_m, self.geometry.far_m,
                                    light_direction=shot.light_direction, diffuse=shot.diffuse)
            rgb = self.look.develop(rgb, shot)
            self.photographs += 1
        self.world.advance(self.frame_period_s)
        return Frame(rgb=rgb, time_s=self.world.now(), intrinsics=k, camera_pose=Pose.from_matrix(pose))
