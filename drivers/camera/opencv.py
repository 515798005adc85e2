"""A real camera (or a video file or stream) through OpenCV's `cv2.VideoCapture`, behind `drivers.base.Camera`.

`VideoCapture` calls can block for good (a USB camera that stopped streaming, a network stream that stalled), so every
call on the capture runs in a short-lived worker thread and the caller waits at most its timeout. A call that does
not return in time is abandoned, not waited on: the capture is handed to that thread, which releases it if the call
ever returns, and the next `capture()` opens the source again (reconnect). Calls on one capture never overlap.

Checks on every frame: its size is the configured one; it is not black (mean below `black_max_mean`, on 0–255);
it is not stale (byte-identical to the previous frame `stale_repeats` times in a row — a live sensor's noise makes
identical frames impossible, so a repeat means the driver is handing out an old buffer). A black or stale frame is a
recoverable `DeviceFault` (the orchestrator retries); a stale feed or a failed read also reopens the source before
the next capture. Frame times are the host's monotonic clock when the read returned (the lab rig's clock).

Devices. A device index and a path to a device node (`/dev/video0`, a udev link such as `/dev/v4l/by-id/...`) get
the same settings: FOURCC, size, fps and a one-frame buffer. With `api = "any"` a device path is opened with V4L2:
OpenCV would try its file-name backends in priority order, FFMPEG first (videoio_registry.cpp), and those ignore
the size. A V4L2 device that another handle still streams from opens but cannot be configured: OpenCV's V4L2
backend gets EBUSY from VIDIOC_S_FMT, closes the device and reports `isOpened()` false (cap_v4l.cpp,
autosetup_capture_mode_v4l2 → closeDevice; isOpened is deviceHandle != -1). After a timeout the abandoned capture is
such a handle until its call returns (V4L2 gives up a read after its select timeout, 10 s by default). So an open
that fails on a device node that exists is retried with growing waits (50 ms doubling to 1 s, until the call's
deadline), woken early when an abandoned call ends; still failing, it is a recoverable `DeviceFault` BUSY in
`capture()` (the orchestrator retries) and OPEN_FAILED at `connect()`. A device node that has vanished (unplugged)
is `DeviceFault` CONNECTION_LOST in `capture()` (the fault policy disconnects and connects again) and OPEN_FAILED at
`connect()`. `disconnect()` releases the capture and waits (at most `release_wait_s`) for abandoned calls to end and
release theirs; it never raises.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import sys
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, NotConnected
from drivers.types import Frame, Intrinsics, Pose, pinhole_from_vfov

APIS = {"any": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "ffmpeg": cv2.CAP_FFMPEG, "gstreamer": cv2.CAP_GSTREAMER,
        "images": cv2.CAP_IMAGES}
BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.05, 1.0   # waits between tries to open a device that would not open
OPEN_TRY_S = 0.1                             # kept for the last try before the deadline


def redact(source: int | str) -> str:
    """The source as the manifest may record it: a URL's password removed."""
    return re.sub(r"(://[^:/@]+):[^@/]*@", r"\1:***@", str(source))


class _Call:
    """One call on a capture in its own thread; if the caller gives up, the thread releases the capture."""

    def __init__(self, cap, fn: Callable[[object], object], name: str) -> None:
        self.cap, self.fn = cap, fn
        self.lock = threading.Lock()
        self.done = self.abandoned = False
        self.value: object = None
        self.error: BaseException | None = None
        self.finished = threading.Event()  # set once the call returned (and, if abandoned, released its capture)
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        try:
            self.value = self.fn(self.cap)
        except BaseException as e:  # noqa: BLE001 - handed to the caller
            self.error = e
        with self.lock:
            self.done = True
            if self.abandoned:
                for cap in (self.cap, self.value):
                    if hasattr(cap, "release"):  # the abandoned capture, or one that opened too late
                        try:
                            cap.release()
                        except cv2.error:
                            pass
        self.finished.set()

    def wait(self, timeout_s: float) -> bool:
        """True when the call finished in time; False: abandoned (its thread owns the capture now)."""
        self.thread.start()
        self.thread.join(max(0.0, timeout_s))
        with self.lock:
            if not self.done:
                self.abandoned = True
                return False
        if self.error is not None:
            raise self.error
        return True


class OpenCVCamera:
    """A camera by device index, video file path or stream URL (drivers.base.Camera).

    `pose_source()` gives the camera's optical frame in the world (4 × 4 or Pose), e.g. from the camera arm's joints;
    without it frames carry no pose. `capture_factory(source, api)` makes the capture (cv2.VideoCapture; tests
    substitute one whose read blocks). `flush_frames` frames are grabbed and dropped before each capture, for
    cameras that buffer a few frames (V4L2 does) and would otherwise return one from before the arm stopped.
    """

    def __init__(self, source: int | str, *, name: str = "camera", api: str = "any", width: int = 640,
                 height: int = 480, fps: float | None = None, fourcc: str | None = None, warmup_frames: int = 5,
                 flush_frames: int = 0, open_timeout_s: float = 10.0, black_max_mean: float = 3.0,
                 stale_repeats: int = 1, loop: bool = False, intrinsics: Intrinsics | None = None,
                 pose_source: Callable[[], object] | None = None, release_wait_s: float = 2.0,
                 capture_factory: Callable[[int | str, int], object] | None = None) -> None:
        if api not in APIS:
            raise ValueError(f"api must be one of {sorted(APIS)}, got {api!r}")
        self.source = source
        self.name = name
        self.api = api
        self.width, self.height = int(width), int(height)
        self.fps = fps
        self.fourcc = fourcc
        self.warmup_frames = warmup_frames
        self.flush_frames = flush_frames
        self.open_timeout_s = open_timeout_s
        self.black_max_mean = black_max_mean
        self.stale_repeats = stale_repeats
        self.loop = loop
        self.intrinsics = intrinsics or pinhole_from_vfov(self.width, self.height, 58.0)
        if (self.intrinsics.width, self.intrinsics.height) != (self.width, self.height):
            raise ValueError("intrinsics are for another image size")
        self.pose_source = pose_source
        self.release_wait_s = release_wait_s
        self.capture_factory = capture_factory or cv2.VideoCapture
        self._abandoned: list[_Call] = []
        self._seen_node = False
        self._cap = None
        self._connected = False
        self._reopen = False
        self._last_digest: bytes | None = None
        self._repeats = 0
        self._backend_name = ""
        self.reconnects = 0

    # --- Connectable ---------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self, timeout_s: float = 10.0) -> None:
        """Open the source, set its format, drop the warm-up frames and check the frame size."""
        if self._connected:
            raise AlreadyConnected("connected already", device=self.name)
        self._open(time.monotonic() + min(timeout_s, self.open_timeout_s), warmup=True)
        self._connected = True

    def disconnect(self) -> None:
        """Release the capture; wait (at most `release_wait_s`) for abandoned calls to return and release theirs
        (a capture cannot be released under a call still running in it). Never raises."""
        self._connected = False
        self._release()
        deadline = time.monotonic() + self.release_wait_s
        for call in self._pending_abandoned():
            call.finished.wait(max(0.0, deadline - time.monotonic()))
        self._pending_abandoned()

    def identity(self) -> dict:
        return {"backend": "opencv", "source": redact(self.source), "api": self.api,
                "capture_backend": self._backend_name, "width": self.width, "height": self.height,
                "fps": self.fps, "intrinsics": self.intrinsics.as_dict()}

    # --- capture -------------------------------------------------------------------------------------------------
    def capture(self, timeout_s: float = 2.0) -> Frame:
        """One RGB frame (h, w, 3) uint8 with intrinsics and pose; reopens the source first if it was lost."""
        if not self._connected:
            raise NotConnected("capture before connect", device=self.name)
        deadline = time.monotonic() + timeout_s
        if self._reopen or self._cap is None:
            self._release()
            self._open(deadline, warmup=False)
            self.reconnects += 1
        bgr = self._call(self._cap, self._read_fresh, deadline, "read")
        t = time.monotonic()
        if bgr is None:
            self._reopen = True
            if self._vanished():
                raise self._lost()
            raise DeviceFault("no frame (end of the video or the camera stopped streaming)", device=self.name,
                              code="NO_FRAME")
        rgb = self._to_rgb(bgr)
        self._check(bgr, rgb)
        pose = None
        if self.pose_source is not None:
            p = self.pose_source()
            pose = p if isinstance(p, Pose) else Pose.from_matrix(np.asarray(p, dtype=float))
        return Frame(rgb=rgb, time_s=t, intrinsics=self.intrinsics, camera_pose=pose)

    def _read_fresh(self, cap):
        for _ in range(self.flush_frames):
            cap.grab()
        ok, frame = cap.read()
        if not ok and self.loop:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = cap.read()
        return frame if ok else None

    def _to_rgb(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)
        if frame.dtype != np.uint8:
            raise DeviceFault(f"frame dtype {frame.dtype}, expected uint8", device=self.name, code="BAD_FRAME")
        if frame.ndim == 2:
            rgb = cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
        elif frame.ndim == 3 and frame.shape[2] == 3:
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        elif frame.ndim == 3 and frame.shape[2] == 4:
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGRA2RGB)
        else:
            raise DeviceFault(f"frame shape {frame.shape} is not an image", device=self.name, code="BAD_FRAME")
        if rgb.shape[:2] != (self.height, self.width):
            self._reopen = True
            raise DeviceFault(f"frame is {rgb.shape[1]}x{rgb.shape[0]}, configured {self.width}x{self.height}",
                              device=self.name, code="RESOLUTION")
        return rgb

    @staticmethod
    def _digest(frame) -> bytes:
        return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest()

    def _check(self, raw: np.ndarray, rgb: np.ndarray) -> None:
        digest = self._digest(raw)
        self._repeats = self._repeats + 1 if digest == self._last_digest else 0
        self._last_digest = digest
        if self._repeats >= self.stale_repeats:
            self._reopen = True
            raise DeviceFault(f"stale feed: the same frame {self._repeats + 1} times in a row", device=self.name,
                              code="STALE_FRAME")
        if float(rgb.mean()) < self.black_max_mean:
            raise DeviceFault.black_frame(self.name)

    # --- the device ----------------------------------------------------------------------------------------------
    def device_node(self) -> str | None:
        """The device node behind the source: /dev/video<index> for an index (Linux; cap_v4l.cpp opens that name),
        the path itself for a path under /dev or one that resolves (or once resolved) to a character device; None for
        files and URLs."""
        if isinstance(self.source, int):
            return f"/dev/video{self.source}" if sys.platform.startswith("linux") else None
        if "://" in self.source or "!" in self.source:
            return None
        if self._seen_node or os.path.abspath(self.source).startswith("/dev/"):
            return self.source
        try:
            self._seen_node = stat.S_ISCHR(os.stat(self.source).st_mode)  # a link to one stays one when it goes
        except OSError:
            pass
        return self.source if self._seen_node else None

    def _is_device(self) -> bool:
        return isinstance(self.source, int) or self.device_node() is not None

    def _api(self) -> int:
        if self.api == "any" and isinstance(self.source, str) and sys.platform.startswith("linux") \
                and self.device_node() is not None:
            return cv2.CAP_V4L2
        return APIS[self.api]

    def _vanished(self) -> bool:
        node = self.device_node()
        return node is not None and not os.path.exists(node)

    def _lost(self) -> DeviceFault:
        return DeviceFault(f"connection dropped: {self.device_node()} is gone (camera unplugged or its USB link "
                           f"reset)", device=self.name, code="CONNECTION_LOST", recoverable=False)

    def _pending_abandoned(self) -> list[_Call]:
        self._abandoned = [c for c in self._abandoned if not c.finished.is_set()]
        return list(self._abandoned)

    # --- the capture object --------------------------------------------------------------------------------------
    def _open(self, deadline: float, warmup: bool) -> None:
        """Open the source (retrying a device that exists but will not open, see the module docstring), set it up;
        at connect (`warmup`) also drop the warm-up frames and check the first frame's size."""
        device = self._is_device()
        api = self._api()

        def open_(_):
            cap = self.capture_factory(self.source, api)
            if not cap.isOpened():
                cap.release()
                return None
            if self.fourcc:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
            if device:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
            return cap

        wait, tries = BACKOFF_FIRST_S, 0
        while True:
            tries += 1
            opener = _Call(None, open_, f"{self.name}-open")
            if not opener.wait(deadline - time.monotonic()):
                self._abandoned.append(opener)
                raise DriverTimeout(f"opening {redact(self.source)} did not finish in time", device=self.name)
            cap = opener.value
            if cap is not None:
                break
            src = redact(self.source)
            if self._vanished():
                if not warmup:
                    raise self._lost()
                raise DeviceFault(f"no such device {src!r}: is the camera plugged in? `ls -l /dev/v4l/by-id/` "
                                  f"lists the cameras by name", device=self.name, code="OPEN_FAILED",
                                  recoverable=False)
            retry = device or "://" in src
            left = deadline - time.monotonic() - OPEN_TRY_S  # time for a wait and one more try
            if not retry or left <= 0:
                if not retry or warmup:
                    hint = (f" after {tries} tries: busy? Another program (`fuser -v {self.device_node()}`) or a "
                            f"capture still ending may hold it") if device else ""
                    raise DeviceFault(f"cannot open {src!r} (api {self.api}){hint}", device=self.name,
                                      code="OPEN_FAILED", recoverable=False)
                why = "busy: an abandoned capture or another program still holds it" if device else "unreachable?"
                raise DeviceFault(f"{src!r} would not open in {tries} tries ({why}); retry", device=self.name,
                                  code="BUSY" if device else "OPEN_FAILED")
            pending = self._pending_abandoned()  # a capture still ending holds the device: wake when it is released
            if pending:
                pending[0].finished.wait(min(wait, left))
            else:
                time.sleep(min(wait, left))
            wait = min(2 * wait, BACKOFF_MAX_S)
        self._cap, self._reopen = cap, False
        self._last_digest, self._repeats = None, 0
        try:
            self._backend_name = str(cap.getBackendName())
        except (cv2.error, AttributeError):
            self._backend_name = ""
        for _ in range(self.warmup_frames if warmup else 0):
            frame = self._call(cap, lambda c: c.read()[1], deadline, "warm-up read")
            if frame is None:
                self._release()
                raise DeviceFault(f"{redact(self.source)!r} opened but gives no frames", device=self.name,
                                  code="NO_FRAME", recoverable=False)
        if warmup:
            frame = self._call(cap, self._read_fresh, deadline, "first read")
            if frame is None:
                self._release()
                raise DeviceFault(f"{redact(self.source)!r} opened but gives no frames", device=self.name,
                                  code="NO_FRAME", recoverable=False)
            self._last_digest = self._digest(frame)
            h, w = np.asarray(frame).shape[:2]
            if (h, w) != (self.height, self.width):
                self._release()
                raise DeviceFault(f"the source delivers {w}x{h}, the rig expects {self.width}x{self.height}",
                                  device=self.name, code="RESOLUTION", recoverable=False)
            if self.loop:
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # a file that loops starts at its first frame again
                self._last_digest = None

    def _call(self, cap, fn, deadline: float, what: str):
        call = _Call(cap, fn, f"{self.name}-{what}")
        if not call.wait(deadline - time.monotonic()):
            self._abandoned.append(call)
            if cap is self._cap:
                self._cap = None  # abandoned: the call's thread releases it when (if) it returns
            self._reopen = True
            raise DriverTimeout(f"{what} did not return in time; the source will be reopened", device=self.name)
        return call.value

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except cv2.error:
                pass
