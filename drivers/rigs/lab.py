"""Rig files for real labs (`backend = "lab"`): the rig description plus one backend per device with its settings.

    backend = "lab"
    [description]             # drivers.description.RigDescription: where things are (shared with the simulated lab)
    [dump_arm]   backend = "kst", host, port, station_base_xyzabc, connect_wait_s   # the KST app on each cabinet
    [camera_arm] backend = "kst", host, port, station_base_xyzabc, connect_wait_s
    [camera]     backend = "opencv", source (index, path or URL), width, height, warm-up, ...
    [logger]     backend = "uldaq" (USB-1608FS-Plus) or "can" (CANopen load-cell amplifier), with [logger.calibration]
    [operator]   input = "/dev/tty"                      # where the operator's answers are read

Every section refuses unknown keys. Nothing from a rig file reaches a shell: hosts are checked to be host names or
IP literals, the camera source goes to `cv2.VideoCapture` only (a GStreamer pipeline only with `api = "gstreamer"`),
the CAN interface must be one python-can knows. A lab rig runs attended (drivers.operator.unattended.ConsoleOperator
asks for every manual step) on the host's monotonic clock, and reports no simulator truth. `build_lab_rig` opens
nothing: the engine connects the rig (the arms first, both at once, then the poses are solved, then the rest).
"""

from __future__ import annotations

import ipaddress
import re
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from drivers.description import RigDescription
from drivers.rigs.bundle import HostClock, Rig

_HOSTNAME = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]"
                       r"{0,62}[A-Za-z0-9])?)*")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CalibrationConfig(_Strict):
    """Per-channel linear calibration of the logger: kg = (signal − zero_v) · span_kg_per_v."""

    zero_v: tuple[float, float, float, float]
    span_kg_per_v: tuple[float, float, float, float]


class KstArmConfig(_Strict):
    """An iiwa behind the KST server app (MatlabToolboxServer) on its Sunrise cabinet."""

    backend: Literal["kst"]
    host: str = Field(description="the cabinet's address (host name or IP literal); KST's default is 172.31.1.147")
    port: int = Field(30001, ge=1, le=65535)
    default_relative_velocity: float = Field(0.2, gt=0, le=1, description="jRelVel when no limits are known")
    path_tolerance_rad: float = Field(1e-3, gt=0, description="allowed deviation of the PTP waypoint path")
    station_base_xyzabc: tuple[float, float, float, float, float, float] = Field(
        (0.0,) * 6, description="the robot's base in Sunrise's World frame, from the cabinet's station setup: x, y, "
                                "z mm and A, B, C rad (Eef_pos and doPTPinCS are in World); zeros in the default "
                                "station")
    connect_wait_s: float = Field(0.0, ge=0, le=600, description="how long the rig's worker keeps trying a refused "
                                  "connection, so the operator can start the KST app after collect says so (the "
                                  "app then waits 60 s for it); 0 fails at once")

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        try:
            ipaddress.ip_address(v)
            return v
        except ValueError:
            pass
        if not _HOSTNAME.fullmatch(v):
            raise ValueError(f"{v!r} is neither an IP address nor a host name")
        return v


class IntrinsicsConfig(_Strict):
    """Calibrated pinhole intrinsics in pixels (OpenCV convention)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class OpenCVCameraConfig(_Strict):
    """A camera (or a video file / stream) read with `cv2.VideoCapture`."""

    backend: Literal["opencv"]
    source: int | str = Field(description="device index (0, 1, ...), a video file path, or a URL (rtsp/http)")
    api: Literal["any", "v4l2", "ffmpeg", "gstreamer", "images"] = "any"
    width: int | None = Field(None, gt=0, description="frame width, px (default: the description's camera)")
    height: int | None = Field(None, gt=0, description="frame height, px (default: the description's camera)")
    fps: float | None = Field(None, gt=0)
    fourcc: str | None = Field(None, min_length=4, max_length=4, description="e.g. 'MJPG' for USB cameras")
    warmup_frames: int = Field(5, ge=0, description="frames read and dropped after opening (auto exposure)")
    flush_frames: int = Field(0, ge=0, description="frames grabbed and dropped before each capture (buffered "
                                                   "USB cameras: 2-4 so the image is from after the arm stopped)")
    open_timeout_s: float = Field(10.0, gt=0)
    black_max_mean: float = Field(3.0, ge=0, description="a frame whose mean (0-255) is below this is black")
    stale_repeats: int = Field(1, ge=1, description="identical consecutive frames that make a stale feed")
    loop: bool = Field(False, description="video files: rewind at the end")
    intrinsics: IntrinsicsConfig | None = Field(None, description="default: a pinhole from the description's vfov")

    @model_validator(mode="after")
    def _no_pipeline(self) -> "OpenCVCameraConfig":
        if isinstance(self.source, str) and "!" in self.source and self.api != "gstreamer":
            raise ValueError("source looks like a GStreamer pipeline; set api = \"gstreamer\" to allow one")
        return self


class UldaqLoggerConfig(_Strict):
    """The MCC USB-1608FS-Plus through uldaq (Linux/macOS; `pip install 'pspd-lab[daq]'` and libuldaq)."""

    backend: Literal["uldaq"]
    unique_id: str | None = Field(None, description="the device's serial (several attached); default: the only one")
    range_v: Literal[1, 2, 5, 10] = Field(10, description="input range ±V (the device's four)")
    first_channel: int = Field(0, ge=0, le=4, description="cells on channels first..first+3")
    buffer_s: float = Field(10.0, gt=0, description="host circular buffer, seconds of samples")
    safe_load_kg: float = Field(7.5, gt=0, description="per cell; above it a sample is flagged overload")
    calibration: CalibrationConfig


class CanLoggerConfig(_Strict):
    """A CANopen load-cell amplifier (frame layout in drivers/loadlogger/can.py and docs/drivers.md)."""

    backend: Literal["can"]
    interface: str = Field("socketcan", description="python-can interface, e.g. socketcan, pcan, kvaser, virtual")
    channel: str = Field("can0")
    bitrate: int | None = Field(None, gt=0, description="bit/s; socketcan: checked against the interface's (set "
                                                         "with `ip link set can0 up type can bitrate N`)")
    node_id: int = Field(0x10, ge=1, le=127)
    digit_kg: float = Field(1e-4, gt=0, description="weight per count of the amplifier's int32 (0.1 g)")
    safe_load_kg: float = Field(7.5, gt=0)
    sdo_timeout_s: float = Field(1.0, gt=0)
    heartbeat_ms: int | None = Field(None, ge=0, le=65535, description="written to the node's heartbeat producer "
                                     "time 0x1017 at connect (0: off); default: the node's own setting")
    calibration: CalibrationConfig = CalibrationConfig(zero_v=(0.0,) * 4, span_kg_per_v=(1.0,) * 4)

    @model_validator(mode="after")
    def _socketcan_channel(self) -> "CanLoggerConfig":
        from drivers.loadlogger.can import IFNAME

        if self.interface == "socketcan" and not IFNAME.fullmatch(self.channel):
            raise ValueError(f"channel {self.channel!r} is not a network interface name (socketcan: 1-15 letters, "
                             f"digits, '_', '.' or '-', e.g. \"can0\")")
        return self

    @field_validator("interface")
    @classmethod
    def _known(cls, v: str) -> str:
        from can.interfaces import VALID_INTERFACES

        if v not in VALID_INTERFACES:
            raise ValueError(f"unknown python-can interface {v!r}; known: {', '.join(sorted(VALID_INTERFACES))}")
        return v


class OperatorConfig(_Strict):
    """Where the operator answers: the controlling terminal, or a named pipe / file another program writes."""

    input: str = "/dev/tty"


class LabRigConfig(_Strict):
    """A real lab: the description, and a backend per device."""

    backend: Literal["lab"] = "lab"
    description: RigDescription = RigDescription()
    max_payload_kg: float = Field(1.0, gt=0, description="payload the poses are checked for (torque limits)")
    dump_arm: KstArmConfig
    camera_arm: KstArmConfig
    camera: OpenCVCameraConfig
    logger: Annotated[UldaqLoggerConfig | CanLoggerConfig, Field(discriminator="backend")]
    operator: OperatorConfig = OperatorConfig()


class TerminalInput:
    """The operator's answers, one line at a time, from `path` (a rig worker process has no stdin of its own:
    multiprocessing gives it /dev/null, which would confirm every step unasked)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def readline(self) -> str:
        with open(self.path, encoding="utf-8", errors="replace") as f:
            return f.readline()


def check_lab_rig(cfg: LabRigConfig) -> None:
    """Checks that need no device: the operator's input can be opened (the rig runs attended)."""
    try:
        with open(cfg.operator.input, encoding="utf-8"):
            pass
    except OSError as e:
        raise ValueError(f"operator.input = {cfg.operator.input!r} cannot be opened ({e.strerror}): a lab rig runs "
                         "attended; start collect from a terminal, or point operator.input at a pipe") from e


def kst_arms(cfg: LabRigConfig, models: dict) -> dict:
    """The two KST clients of a lab rig, not connected."""
    from drivers.arm.kst import KstArm, xyzabc_to_matrix

    arms = {}
    for role in ("dump", "camera"):
        a, m = getattr(cfg, f"{role}_arm"), models[role]
        arms[role] = KstArm(a.host, a.port, name=f"{role}_arm", role=role, base_to_world=m.base,
                            station_base=xyzabc_to_matrix(a.station_base_xyzabc), lower=m.lower, upper=m.upper,
                            limits=(m.vmax, m.amax, m.jmax), default_relative_velocity=a.default_relative_velocity,
                            path_tolerance_rad=a.path_tolerance_rad,
                            refused_retry_s=0.5 if a.connect_wait_s > 0 else None)
    return arms


def connect_arms(cfg: LabRigConfig, arms: dict, connect_timeout_s: float, say=None) -> dict[str, BaseException]:
    """Connect the arms (by role) at once, first thing when the rig connects: each KST app accepts its client only
    within 60 s of being started (MatlabToolboxServer l.119), and has no read timeout once connected, so nothing
    slow may come between the operator starting the apps and these connects. With `connect_wait_s` a refused
    connection is retried until the app listens. Returns the failures by device name."""
    import sys
    import threading

    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    waits = {role: getattr(cfg, f"{role}_arm").connect_wait_s for role in arms}
    if any(waits.values()):
        say(f"[operator] start the KST app (MatlabToolboxServer) on both smartPADs now: waiting up to "
            f"{max(waits.values()):g} s for " + " and ".join(f"{a.name} at {a.host}:{a.port}" for a in arms.values()))
    errors: dict[str, BaseException] = {}

    def connect(role: str) -> None:
        try:
            arms[role].connect(max(connect_timeout_s, waits[role]))
        except Exception as e:  # noqa: BLE001 - collected and reported with every other device's
            errors[f"{role}_arm"] = e

    threads = [threading.Thread(target=connect, args=(role,), daemon=True) for role in arms]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors


def build_lab_rig(cfg: LabRigConfig, seed: int = 0) -> Rig:
    """The lab's devices from their rig-file sections, none of them opened (`seed` is unused: a real lab draws
    nothing). The poses are solved when the rig connects, once its arms are up (their KST apps' 60 s accept
    window); `Rig.connect_all` tries every device and raises all failures together (ConnectErrors)."""
    from drivers.operator.unattended import ConsoleOperator
    from drivers.rigs.motion import Planner, arm_models, solve_poses

    models = arm_models(cfg.description)
    arms = kst_arms(cfg, models)
    camera_model = models["camera"]

    def camera_pose():
        return camera_model.fk(arms["camera"].joint_positions(timeout_s=2.0), "tool")

    return Rig(description=cfg.description, dump_arm=arms["dump"], camera_arm=arms["camera"],
               camera=build_camera(cfg.camera, cfg.description, camera_pose), logger=build_logger(cfg.logger),
               operator=ConsoleOperator(stream_in=TerminalInput(cfg.operator.input)), clock=HostClock(),
               models=models, poses=lambda: solve_poses(cfg.description, models, cfg.max_payload_kg),
               plan=Planner(models), kind="lab",
               connect_arms=lambda waiting, timeout_s: connect_arms(cfg, waiting, timeout_s))


def build_camera(c: OpenCVCameraConfig, description: RigDescription, pose_source=None):
    from drivers.camera.opencv import OpenCVCamera, pinhole_from_vfov
    from drivers.types import Intrinsics

    width, height = c.width or description.camera.width_px, c.height or description.camera.height_px
    if c.intrinsics is not None:
        k = Intrinsics(width, height, c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy)
    else:
        k = pinhole_from_vfov(width, height, description.camera.vfov_deg)
    return OpenCVCamera(c.source, api=c.api, width=width, height=height, fps=c.fps, fourcc=c.fourcc,
                        warmup_frames=c.warmup_frames, flush_frames=c.flush_frames, open_timeout_s=c.open_timeout_s,
                        black_max_mean=c.black_max_mean, stale_repeats=c.stale_repeats, loop=c.loop, intrinsics=k,
                        pose_source=pose_source)


def build_logger(c: UldaqLoggerConfig | CanLoggerConfig):
    from drivers.types import Calibration

    cal = Calibration(zero_v=c.calibration.zero_v, span_kg_per_v=c.calibration.span_kg_per_v)
    if c.backend == "uldaq":
        from drivers.loadlogger.uldaq import UldaqLogger

        return UldaqLogger(unique_id=c.unique_id, range_v=c.range_v, first_channel=c.first_channel,
                           buffer_s=c.buffer_s, safe_load_kg=c.safe_load_kg, calibration=cal)
    from drivers.loadlogger.can import CanLoadLogger

    return CanLoadLogger(interface=c.interface, channel=c.channel, bitrate=c.bitrate, node_id=c.node_id,
                         digit_kg=c.digit_kg, safe_load_kg=c.safe_load_kg, sdo_timeout_s=c.sdo_timeout_s,
                         heartbeat_ms=c.heartbeat_ms, calibration=cal)
