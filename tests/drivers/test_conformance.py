"""Every backend honours the device contracts of drivers.base the same way: Protocol membership, connect and
disconnect semantics, NotConnected before connect, AlreadyConnected on a second connect, an identity for the
manifest, readings with the documented types and units."""

from contextlib import contextmanager
from functools import partial

import numpy as np
import pytest

from drivers.base import Arm, Camera, Connectable, LoadLogger, Operator
from drivers.errors import AlreadyConnected, NotConnected
from drivers.types import Frame, LoadSamples, MotionResult, Pose


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=3) as r:
        yield r


BACKENDS = {
    "sim_dump_arm": (lambda rig: rig.dump_arm, Arm),
    "sim_camera_arm": (lambda rig: rig.camera_arm, Arm),
    "sim_camera": (lambda rig: rig.camera, Camera),
    "sim_loadlogger": (lambda rig: rig.logger, LoadLogger),
}


@contextmanager
def kst_arm(rig, tmp_path, role: str):
    """The KST client against an emulator of the simulated arm, over a loopback socket."""
    from drivers.arm.kst_sim import KstEmulator
    from tests.drivers.arm.kst_support import client_for

    sim = rig.dump_arm if role == "dump" else rig.camera_arm
    with KstEmulator(sim, port=0, speed_factor=0.0) as emu:
        yield client_for(emu, rig.models[role], clock=rig.clock.now, name=f"kst_{role}_arm")


@contextmanager
def opencv_camera(rig, tmp_path, role=None):
    """The OpenCV camera on a 640 × 480 video file written here, posed by the simulated camera arm."""
    import cv2

    from drivers.camera.opencv import OpenCVCamera

    path = tmp_path / "conformance.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    for k in range(12):
        out.write(np.full((480, 640, 3), 60 + 10 * k, np.uint8))
    out.release()
    yield OpenCVCamera(str(path), warmup_frames=1, pose_source=rig.camera_arm.tool_pose)


@contextmanager
def uldaq_logger(rig, tmp_path, role=None):
    """The USB-1608FS-Plus driver through MCC's uldaq package over the libuldaq stand-in, scanning in real time."""
    from drivers.loadlogger.uldaq import UldaqLogger
    from tests.drivers.loadlogger.fake_libuldaq import FakeLibUldaq, uldaq_over

    with uldaq_over(FakeLibUldaq()):
        yield UldaqLogger()


@contextmanager
def can_logger(rig, tmp_path, role=None):
    """The CAN load logger against the simulated amplifier on python-can's virtual bus."""
    from drivers.loadlogger.can import CanLoadLogger
    from drivers.loadlogger.can_sim import SimCanAmplifier

    with SimCanAmplifier(channel="pspd-conformance", node_id=0x11, heartbeat_s=0.02):
        yield CanLoadLogger(interface="virtual", channel="pspd-conformance", node_id=0x11)


REAL_BACKENDS = {
    "kst_dump_arm": (partial(kst_arm, role="dump"), Arm),
    "kst_camera_arm": (partial(kst_arm, role="camera"), Arm),
    "opencv_camera": (opencv_camera, Camera),
    "uldaq_loadlogger": (uldaq_logger, LoadLogger),
    "can_loadlogger": (can_logger, LoadLogger),
}


@pytest.fixture(params=sorted(BACKENDS) + sorted(REAL_BACKENDS))
def device(request, rig, tmp_path):
    if request.param in REAL_BACKENDS:
        make, proto = REAL_BACKENDS[request.param]
        with make(rig, tmp_path) as dev:
            try:
                yield dev, proto
            finally:
                if dev.connected:
                    dev.disconnect()
        return
    get, proto = BACKENDS[request.param]
    dev = get(rig)
    if dev.connected:
        dev.disconnect()
    yield dev, proto
    if dev.connected:
        dev.disconnect()


def _one_call(dev):
    if isinstance(dev, Arm):
        return dev.joint_positions(timeout_s=1.0)
    if isinstance(dev, Camera):
        return dev.capture(timeout_s=5.0)
    return dev.read(timeout_s=1.0)


def test_satisfies_its_protocol(device):
    dev, proto = device
    assert isinstance(dev, proto) and isinstance(dev, Connectable)
    assert isinstance(dev.name, str) and dev.name


def test_not_connected_then_connected_then_already(device):
    dev, _ = device
    assert not dev.connected
    with pytest.raises(NotConnected):
        _one_call(dev)
    dev.connect(timeout_s=5.0)
    assert dev.connected
    with pytest.raises(AlreadyConnected):
        dev.connect(timeout_s=5.0)
    ident = dev.identity()
    assert isinstance(ident, dict) and ident
    dev.disconnect()
    assert not dev.connected
    with pytest.raises(NotConnected):
        _one_call(dev)


def test_readings_have_documented_types(device):
    dev, _ = device
    dev.connect(timeout_s=5.0)
    if isinstance(dev, Arm):
        q = dev.joint_positions(timeout_s=1.0)
        assert q.shape == (dev.dof,) == (7,)
        assert isinstance(dev.flange_pose(timeout_s=1.0), Pose)
        assert dev.measured_torques(timeout_s=1.0).shape == (7,)
        res = dev.move_to(q + 0.05, velocity_override=0.5, timeout_s=30.0)
        assert isinstance(res, MotionResult) and res.duration_s > 0
        np.testing.assert_allclose(dev.joint_positions(), q + 0.05, atol=1e-6)
        dev.move_to(q, velocity_override=0.5, timeout_s=30.0)
        dev.stop()
    elif isinstance(dev, Camera):
        f = dev.capture(timeout_s=5.0)
        assert isinstance(f, Frame) and f.rgb.dtype == np.uint8 and f.rgb.shape == (480, 640, 3)
        assert f.intrinsics.width == 640 and f.camera_pose is not None
    else:
        rate = dev.start_scan(1000.0)
        assert abs(rate - 1000.0) < 1.0
        s = dev.read(timeout_s=1.0)
        assert isinstance(s, LoadSamples) and s.kg.shape[1] == dev.channels == 4
        dev.stop_scan()


def test_operators_satisfy_the_protocol(rig):
    from drivers.operator.unattended import ConsoleOperator

    assert isinstance(rig.operator, Operator) and isinstance(ConsoleOperator(), Operator)


def test_disconnect_is_safe_twice_and_connect_works_again_after_it(device):
    """What the engine's reconnection relies on (orchestrator.engine: _reconnect): `disconnect()` never raises,
    also on a device already closed, and a `connect()` after it gives a working device again."""
    dev, _ = device
    dev.connect(timeout_s=5.0)
    if isinstance(dev, LoadLogger):
        dev.start_scan(1000.0)
    dev.disconnect()
    dev.disconnect()
    assert not dev.connected
    dev.connect(timeout_s=5.0)
    assert dev.connected
    if isinstance(dev, LoadLogger):
        dev.start_scan(1000.0)
        import time
        time.sleep(0.05)  # real-time backends: let a few scans arrive
    _one_call(dev)
    dev.disconnect()
