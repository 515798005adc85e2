"""The simulated camera: protocol, frames, intrinsics and the injected faults."""

import math

import numpy as np
import pytest

from drivers.base import Camera
from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, NotConnected
from drivers.camera.sim import SimCamera
from drivers.description import CameraGeometry, RigDescription
from drivers.sim.faults import FaultConfig, FaultInjector, FaultSpec
from drivers.sim.render import look_at
from drivers.sim.world import SimWorld

RIG = RigDescription()
GEOMETRY = CameraGeometry(width_px=96, height_px=72)


@pytest.fixture(scope="module")
def world():
    w = SimWorld(RIG, seed=0)
    yield w
    w.close()


def pose():
    return look_at(RIG.box_to_world((0.2, -0.3, 0.45)), RIG.box_to_world((0.2, 0.125, 0.0)))


def camera(world, *kinds, name="cam"):
    faults = FaultInjector(FaultConfig(faults=tuple(FaultSpec(kind=k, at_cycles=(1,)) for k in kinds)), cycle=1)
    cam = SimCamera(world, pose, GEOMETRY, faults=faults, name=name)
    cam.connect()
    return cam, faults


def test_satisfies_the_camera_protocol(world):
    cam = SimCamera(world, pose, GEOMETRY)
    assert isinstance(cam, Camera)
    assert not cam.connected
    with pytest.raises(NotConnected):
        cam.capture()
    cam.connect()
    with pytest.raises(AlreadyConnected):
        cam.connect()
    ident = cam.identity()
    assert ident["backend"] == "sim" and ident["width"] == 96
    cam.disconnect()
    assert not cam.connected


def test_capture_renders_the_box_with_intrinsics_and_pose(world):
    cam, _ = camera(world)
    t0 = world.now()
    frame = cam.capture(timeout_s=1.0)
    assert frame.rgb.shape == (72, 96, 3) and frame.rgb.dtype == np.uint8
    assert frame.rgb.max() > 0
    assert frame.time_s == pytest.approx(t0 + cam.frame_period_s)
    k = frame.intrinsics
    assert (k.width, k.height) == (96, 72)
    assert k.fy == pytest.approx(36 / math.tan(math.radians(GEOMETRY.vfov_deg / 2))) and k.fx == k.fy
    assert frame.camera_pose.matrix() == pytest.approx(pose(), abs=1e-9)
    # The red box fills the middle of the view.
    centre = frame.rgb[30:45, 40:56].reshape(-1, 3).astype(int)
    assert (centre[:, 0] > centre[:, 1] + 50).mean() > 0.5


def test_timeout_fault_waits_the_timeout_in_sim_time(world):
    cam, faults = camera(world, "camera.timeout")
    t0 = world.now()
    with pytest.raises(DriverTimeout) as err:
        cam.capture(timeout_s=0.7)
    assert err.value.timeout_s == 0.7 and world.now() == pytest.approx(t0 + 0.7)
    assert [f.kind for f in faults.fired] == ["camera.timeout"]
    assert cam.capture().rgb.max() > 0   # fired once for the cycle; the next capture works


def test_black_frame_fault_returns_an_all_zero_image(world):
    cam, _ = camera(world, "camera.black_frame")
    frame = cam.capture()
    assert frame.rgb.shape == (72, 96, 3) and not frame.rgb.any()
    assert cam.capture().rgb.any()


def test_connection_lost_fault_disconnects(world):
    cam, _ = camera(world, "camera.connection_lost")
    with pytest.raises(DeviceFault) as err:
        cam.capture()
    assert err.value.code == "CONNECTION_LOST" and not err.value.recoverable
    assert not cam.connected
    with pytest.raises(NotConnected):
        cam.capture()
    cam.connect()
    assert cam.capture().rgb.any()
