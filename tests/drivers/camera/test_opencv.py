"""The OpenCV camera on video files this test writes with cv2.VideoWriter: frames in RGB with intrinsics and pose,
warm-up, end of stream and reconnect, stale and black frames, the wrong size, a missing source, and a read that
blocks (a stand-in capture object: the only way to make VideoCapture.read hang on purpose)."""

import threading

import cv2
import numpy as np
import pytest

from drivers.camera.opencv import OpenCVCamera, redact
from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, NotConnected

W, H = 640, 480


def write_video(path, frames):
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()
    return path


def numbered(n: int) -> list[np.ndarray]:
    """BGR frames: a grey background, a fixed red block (BGR 0,0,255) and a white bar that moves with the frame
    number (so consecutive frames differ)."""
    frames = []
    for k in range(n):
        f = np.full((H, W, 3), 90, np.uint8)
        f[40:140, 40:140] = (0, 0, 255)
        f[300:380, 40 + 60 * k:100 + 60 * k] = 255
        frames.append(f)
    return frames


@pytest.fixture
def video(tmp_path):
    return write_video(tmp_path / "moving.avi", numbered(8))


def test_frames_come_in_rgb_with_intrinsics_and_pose(video):
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    cam = OpenCVCamera(str(video), warmup_frames=2, pose_source=lambda: pose)
    cam.connect(timeout_s=10.0)
    try:
        f = cam.capture(timeout_s=5.0)
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        block = f.rgb[60:120, 60:120].reshape(-1, 3).mean(axis=0)
        assert block[0] > 200 and block[2] < 60  # red in RGB order
        assert f.intrinsics.width == W and f.intrinsics.fx > 0
        assert f.camera_pose.position == (1.0, 2.0, 3.0)
        assert cam.identity()["backend"] == "opencv"
        with pytest.raises(AlreadyConnected):
            cam.connect()
    finally:
        cam.disconnect()
    with pytest.raises(NotConnected):
        cam.capture()


def test_end_of_the_file_then_reconnect_starts_again(video):
    cam = OpenCVCamera(str(video), warmup_frames=0)
    cam.connect(timeout_s=10.0)
    try:
        got = [cam.capture(timeout_s=5.0) for _ in range(7)]  # the first of 8 frames was read at connect
        with pytest.raises(DeviceFault) as e:
            cam.capture(timeout_s=5.0)
        assert e.value.code == "NO_FRAME" and e.value.recoverable
        again = cam.capture(timeout_s=5.0)  # reopened: from the first frame
        assert cam.reconnects == 1
        assert np.abs(again.rgb.astype(int) - got[0].rgb.astype(int)).mean() > 1.0  # frame 0, not frame 1
    finally:
        cam.disconnect()


def test_loop_rewinds_a_file(video):
    cam = OpenCVCamera(str(video), warmup_frames=0, loop=True)
    cam.connect(timeout_s=10.0)
    try:
        frames = [cam.capture(timeout_s=5.0) for _ in range(12)]
        assert len(frames) == 12 and cam.reconnects == 0
    finally:
        cam.disconnect()


def test_stale_and_black_frames_are_recoverable_faults(tmp_path):
    still = write_video(tmp_path / "still.avi", [numbered(1)[0]] * 4)
    cam = OpenCVCamera(str(still), warmup_frames=0)
    cam.connect(timeout_s=10.0)
    try:
        cam.capture(timeout_s=5.0)  # the same image as the first read at connect: a stale feed
    except DeviceFault as e:
        assert e.code == "STALE_FRAME" and e.recoverable
    else:
        pytest.fail("a repeated frame was not detected")
    finally:
        cam.disconnect()
    dark = write_video(tmp_path / "dark.avi", [np.zeros((H, W, 3), np.uint8) + k for k in range(3)])
    cam = OpenCVCamera(str(dark), warmup_frames=0)
    cam.connect(timeout_s=10.0)
    try:
        with pytest.raises(DeviceFault) as e:
            cam.capture(timeout_s=5.0)
        assert e.value.code == "BLACK_FRAME"
    finally:
        cam.disconnect()


def test_wrong_size_and_missing_source_fail_at_connect(video, tmp_path):
    with pytest.raises(DeviceFault) as e:
        OpenCVCamera(str(video), width=320, height=240).connect(timeout_s=10.0)
    assert e.value.code == "RESOLUTION" and not e.value.recoverable
    with pytest.raises(DeviceFault) as e:
        OpenCVCamera(str(tmp_path / "nothing.avi")).connect(timeout_s=10.0)
    assert e.value.code == "OPEN_FAILED"


class StuckCapture:
    """A capture whose read blocks until released, as a camera that stopped streaming does."""

    def __init__(self, gate: threading.Event) -> None:
        self.gate = gate
        self.released = threading.Event()

    def isOpened(self):
        return True

    def set(self, prop, value):
        return True

    def getBackendName(self):
        return "STUCK"

    def grab(self):
        return True

    def read(self):
        self.gate.wait(30)
        return False, None

    def release(self):
        self.released.set()


def test_a_blocking_read_is_abandoned_and_the_camera_reconnects(video):
    gate = threading.Event()
    stuck = StuckCapture(gate)
    made = []

    def factory(source, api):
        made.append(source)
        return stuck if len(made) == 2 else cv2.VideoCapture(source, api)

    cam = OpenCVCamera(str(video), warmup_frames=0, capture_factory=factory)
    cam.connect(timeout_s=10.0)
    try:
        cam._reopen = True  # force the next capture to reopen: this time the source hangs
        with pytest.raises(DriverTimeout):
            cam.capture(timeout_s=0.3)
        assert not stuck.released.is_set()  # still blocked; its thread owns it
        f = cam.capture(timeout_s=10.0)  # a fresh capture of the file
        assert f.rgb.shape == (H, W, 3) and len(made) == 3
        gate.set()
        assert stuck.released.wait(10)  # released once the blocked read returned
    finally:
        gate.set()
        cam.disconnect()


def test_urls_are_recorded_without_passwords():
    assert redact("rtsp://admin:secret@10.0.0.5:554/stream") == "rtsp://admin:***@10.0.0.5:554/stream"
    assert redact(0) == "0"
