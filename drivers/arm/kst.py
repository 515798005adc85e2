"""KUKA Sunrise Toolbox (KST) client: one iiwa behind the KST server app, over its TCP text protocol.

The wire, as the KST server speaks it (docs/drivers.md has the full table): one ASCII command per line (LF), fields
separated by `_`; numeric replies are `v1_v2_..._vn_` + LF, acks are `done` / `nak`. Joint angles rad, Cartesian
x, y, z mm and A, B, C rad (KUKA's Z-Y'-X'' Euler angles); torques N·m, forces N. The server sends nothing on
connect and nothing after `end`; it answers an unknown command with silence, so every read here has a deadline.

Framing is strict: replies are split on LF from a byte buffer (several replies in one TCP segment, or one reply over
several segments, both work), a line longer than MAX_LINE_BYTES, a non-ASCII byte or a value that is not a plain
decimal number is a `DeviceFault` with code BAD_REPLY and closes the link (the stream can no longer be trusted).
A read that runs out of time raises `DriverTimeout` and remembers how many replies are still owed; the next call
first waits for (and discards) them, so a late reply is never taken for the answer to a later command.

Motions: a joint trajectory planned with Ruckig is executed as PTP joint motions (`doPTPinJS`) to its rest points —
the waypoints the planner stops at, where every joint velocity is zero — plus, for a trajectory that is not a straight
joint-space line between rest points, the points that keep it within `path_tolerance_rad` of its samples. Each PTP
gets the relative velocity that reproduces the planned segment time: s = T₁ / T, with T₁ the time-optimal duration of
the segment at full limits (Ruckig, the same limits as the planner) and T the planned one, since the planner scales
velocity by s, acceleration by s² and jerk by s³. A PTP waits for both acks: `done` at once, then `done` (or `nak`)
when the motion ends.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.types import JointTrajectory, MotionResult, Pose

log = logging.getLogger(__name__)

DEFAULT_PORT = 30001
MAX_LINE_BYTES = 4096          # the longest reply is 7 doubles (~180 bytes); anything far longer is not KST
REST_VELOCITY_RAD_S = 1e-9     # a sample is a rest point when every joint is slower than this
START_TOLERANCE_RAD = 1e-3     # a trajectory must start this close to where the arm is (as the simulated arm checks)
MIN_RELATIVE_VELOCITY = 1e-3   # jRelVel is a fraction in (0, 1]; below this a segment is not worth a PTP
CLOSE_WAIT_S = 1.0             # after `end`, how long disconnect() waits for the server to close its side

_NUMBER = re.compile(r"[+-]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?")


def bad_reply(device: str, what: str, line: str | bytes) -> DeviceFault:
    """A reply that is not what the protocol allows (not recoverable: the link is closed)."""
    shown = line if len(line) <= 80 else line[:77] + (b"..." if isinstance(line, bytes) else "...")
    return DeviceFault(f"malformed reply to {what}: {shown!r}", device=device, code="BAD_REPLY", recoverable=False)


def nak(device: str, what: str) -> DeviceFault:
    """The server answered `nak`: an exception on the cabinet (unreachable target, motion fault, bad value).

    Recoverable: the server goes on serving (and re-attaches the flange as the tool, which is what this client uses).
    """
    return DeviceFault(f"server rejected {what} (nak)", device=device, code="NAK", recoverable=True)


def format_number(x: float) -> str:
    """A float as the server's `Double.parseDouble` reads it back exactly (Python's shortest round-trip repr)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot send a non-finite value ({x})")
    return repr(x)


def parse_values(line: str, n: int, *, device: str = "", what: str = "") -> np.ndarray:
    """The n numbers of a `v1_..._vn_` reply; anything else (count, trailing `_`, NaN, words) is BAD_REPLY."""
    if not line.endswith("_"):
        raise bad_reply(device, what, line)
    fields = line[:-1].split("_")
    if len(fields) != n or not all(_NUMBER.fullmatch(f) for f in fields):
        raise bad_reply(device, what, line)
    values = np.array([float(f) for f in fields])
    if not np.all(np.isfinite(values)):
        raise bad_reply(device, what, line)
    return values


def abc_to_matrix(a: float, b: float, c: float) -> np.ndarray:
    """KUKA A, B, C (rad) as a rotation matrix: R = Rz(A) · Ry(B) · Rx(C)."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array([
        [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
        [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
        [-sb, cb * sc, cb * cc],
    ])


def matrix_to_abc(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `abc_to_matrix`, B in [-π/2, π/2]; at B = ±π/2 (gimbal lock) C is taken as 0."""
    r = np.asarray(r, dtype=float)
    b = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:
        return math.atan2(-r[0, 1], r[1, 1]), b, 0.0
    return math.atan2(r[1, 0], r[0, 0]), b, math.atan2(r[2, 1], r[2, 2])


def xyzabc_to_matrix(values: Sequence[float]) -> np.ndarray:
    """4 × 4 transform from KST's x, y, z (mm) and A, B, C (rad); the result is in m."""
    t = np.eye(4)
    t[:3, :3] = abc_to_matrix(*values[3:6])
    t[:3, 3] = np.asarray(values[:3], dtype=float) / 1000.0
    return t


def matrix_to_xyzabc(t: np.ndarray) -> list[float]:
    """KST's x, y, z (mm) and A, B, C (rad) of a 4 × 4 transform in m."""
    t = np.asarray(t, dtype=float)
    return [*(t[:3, 3] * 1000.0).tolist(), *matrix_to_abc(t[:3, :3])]


def rest_to_rest_duration(a: np.ndarray, b: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
                          jmax: np.ndarray) -> float:
    """Time-optimal, phase-synchronised rest-to-rest duration from a to b at these limits (s), as the planner plans."""
    from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

    n = len(a)
    inp = InputParameter(n)
    inp.current_position, inp.target_position = list(map(float, a)), list(map(float, b))
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (list(map(float, x)) for x in (vmax, amax, jmax))
    inp.synchronization = Synchronization.Phase
    traj = Trajectory(n)
    if Ruckig(n).calculate(inp, traj) != Result.Working:
        raise ValueError(f"no rest-to-rest motion from {a} to {b}")
    return float(traj.duration)


def ptp_waypoints(trajectory: JointTrajectory, tolerance_rad: float) -> list[int]:
    """Sample indices the trajectory is executed through as PTP motions: its rest points, then (Douglas–Peucker)
    the farthest sample of any piece that leaves the straight joint-space line by more than `tolerance_rad`.
    The first index (the start) is included."""
    q, v = trajectory.positions, trajectory.velocities
    n = len(q)
    if n < 2:
        return [0]
    inner = np.flatnonzero(np.all(np.abs(v[1:-1]) <= REST_VELOCITY_RAD_S, axis=1)) + 1
    rest = [0, *inner.tolist(), n - 1]

    def split(i: int, j: int) -> list[int]:
        if j - i < 2:
            return [j]
        d = q[j] - q[i]
        dd = float(d @ d)
        seg = q[i + 1:j] - q[i]
        lam = np.clip(seg @ d / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(seg))
        dev = np.abs(seg - lam[:, None] * d).max(axis=1)
        k = int(np.argmax(dev))
        if dev[k] <= tolerance_rad:
            return [j]
        m = i + 1 + k
        return split(i, m) + split(m, j)

    out = [0]
    for i, j in zip(rest[:-1], rest[1:]):
        if j > i:
            out += split(i, j)
    return out


class KstArm:
    """One iiwa through the KST server (drivers.base.Arm).

    `base_to_world` (4 × 4, m) places the robot's base frame in the rig's world frame, so `flange_pose` is in world
    coordinates like the simulated arm's. `lower`/`upper` (rad) and `limits` = (vmax, amax, jmax) (rad/s, rad/s²,
    rad/s³) are the planner's model limits: with them a trajectory is checked before anything is sent and each PTP
    gets the relative velocity that reproduces the planned timing; without them every PTP runs at
    `default_relative_velocity`. `clock()` measures motion durations (the host's monotonic clock on a real rig; the
    simulated clock when the server is the emulator of a simulated arm).

    The client never sends a tool transform other than zero (`TFtrans` with zeros at connect, which doubles as the
    check that a KST server is answering), so `Eef_pos` is the flange pose. Safe from several threads: one request is
    on the wire at a time. `stop()` cannot abort a PTP motion in progress — KST has no command for it (use the
    smartPAD); it keeps the remaining waypoint motions of the trajectory from being sent.
    """

    dof = 7

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, name: str = "arm", role: str = "",
                 base_to_world: np.ndarray | None = None, lower: Sequence[float] | None = None,
                 upper: Sequence[float] | None = None,
                 limits: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
                 default_relative_velocity: float = 0.2, path_tolerance_rad: float = 1e-3,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not 0.0 < default_relative_velocity <= 1.0:
            raise ValueError(f"default_relative_velocity must be in (0, 1], got {default_relative_velocity}")
        self.host = host
        self.port = int(port)
        self.name = name
        self.role = role
        self.base_to_world = np.eye(4) if base_to_world is None else np.asarray(base_to_world, dtype=float)
        self.lower = None if lower is None else np.asarray(lower, dtype=float)
        self.upper = None if upper is None else np.asarray(upper, dtype=float)
        self.limits = None if limits is None else tuple(np.asarray(x, dtype=float) for x in limits)
        self.default_relative_velocity = default_relative_velocity
        self.path_tolerance_rad = path_tolerance_rad
        self.clock = clock
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._owed = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()

    # --- Connectable ---------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self, timeout_s: float = 10.0) -> None:
        """Open the TCP link and check that a KST server answers (TFtrans with a zero tool → `done`)."""
        with self._lock:
            if self._sock is not None:
                raise AlreadyConnected("connected already", device=self.name)
            deadline = time.monotonic() + timeout_s
            try:
                sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
            except socket.timeout as e:
                raise DriverTimeout(f"no TCP connection to {self.host}:{self.port} within {timeout_s:g} s",
                                    device=self.name, timeout_s=timeout_s) from e
            except OSError as e:
                raise DeviceFault(f"cannot connect to {self.host}:{self.port}: {e.strerror or e} (is the KST "
                                  f"server app running on the cabinet?)", device=self.name, code="CONNECT_FAILED",
                                  recoverable=False) from e
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock, self._buf, self._owed = sock, bytearray(), 0
            self._stop.clear()
            try:
                self._expect_done("TFtrans_0.0_0.0_0.0_0.0_0.0_0.0", deadline, "TFtrans (connection check)")
            except DeviceFault as e:
                self._close()
                if e.code == "CONNECTION_LOST":
                    raise DeviceFault(f"{self.host}:{self.port} closed the connection at once (a KST server "
                                      f"serves one client; is another one connected?)", device=self.name,
                                      code="CONNECT_FAILED", recoverable=False) from e
                raise
            except DriverTimeout:
                self._close()
                raise

    def disconnect(self) -> None:
        """Send `end` (the server replies nothing and closes), wait briefly for its close, close. Never raises."""
        with self._lock:
            sock = self._sock
            if sock is None:
                return
            try:
                sock.sendall(b"end\n")
                sock.shutdown(socket.SHUT_WR)
                sock.settimeout(CLOSE_WAIT_S)
                while sock.recv(4096):
                    pass
            except OSError:
                pass
            self._close()

    def identity(self) -> dict:
        return {"backend": "kst", "protocol": "KUKA Sunrise Toolbox text over TCP", "host": self.host,
                "port": self.port, "role": self.role, "dof": self.dof, "model": "iiwa 14 R820"}

    # --- readings --------------------------------------------------------------------------------------------------
    def joint_positions(self, timeout_s: float = 2.0) -> np.ndarray:
        """Joint angles (rad), `getJointsPositions`."""
        return self._values("getJointsPositions", 7, timeout_s)

    def flange_pose(self, timeout_s: float = 2.0) -> Pose:
        """The flange in the world frame, from `Eef_pos` (base frame, mm and rad) converted to m."""
        xyzabc = self._values("Eef_pos", 6, timeout_s)
        return Pose.from_matrix(self.base_to_world @ xyzabc_to_matrix(xyzabc))

    def measured_torques(self, timeout_s: float = 2.0) -> np.ndarray:
        """Measured joint torques (N·m), `Torques_m_J`."""
        return self._values("Torques_m_J", 7, timeout_s)

    def external_torques(self, timeout_s: float = 2.0) -> np.ndarray:
        """External joint torques (N·m), `Torques_ext_J`: measured minus the model's (KST sets no payload, so a
        carried load shows up here)."""
        return self._values("Torques_ext_J", 7, timeout_s)

    def external_wrench(self, timeout_s: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """External force (N) and moment (N·m) at the flange, `Eef_force` and `Eef_moment`."""
        deadline = time.monotonic() + timeout_s
        force = self._values("Eef_force", 3, timeout_s)
        return force, self._values("Eef_moment", 3, max(0.0, deadline - time.monotonic()))

    # --- motion ----------------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Keep any remaining waypoint motion from being sent (no lock, no I/O: safe from a signal handler)."""
        self._stop.set()

    def move_to(self, target: np.ndarray, velocity_override: float, timeout_s: float) -> MotionResult:
        """One PTP joint motion with the server's own planner at `velocity_override` (0, 1] (`jRelVel`)."""
        target = self._joints(target, "target")
        if not 0.0 < velocity_override <= 1.0:
            raise ValueError(f"velocity_override must be in (0, 1], got {velocity_override}")
        self._check_range(target[None], np.zeros(1))
        deadline = time.monotonic() + timeout_s
        t0 = self.clock()
        with self._lock:
            self._stop.clear()
            self._ptp(target, velocity_override, deadline)
            final = self.joint_positions(self._left(deadline))
        return MotionResult(self.clock() - t0, final)

    def move_trajectory(self, trajectory: JointTrajectory, timeout_s: float) -> MotionResult:
        """Execute a planned trajectory as PTP motions through its waypoints (see the module docstring).

        Raises LimitViolation, with nothing sent, when the trajectory leaves the joint range or does not start
        where the arm is; `DeviceFault` NAK when the server rejects a target or faults during a motion."""
        q, t = np.asarray(trajectory.positions, dtype=float), np.asarray(trajectory.time_s, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.dof or len(q) == 0:
            raise ValueError(f"trajectory positions must be (n, {self.dof}), got {q.shape}")
        self._check_range(q, t)
        deadline = time.monotonic() + timeout_s
        t0 = self.clock()
        with self._lock:
            self._stop.clear()
            now = self.joint_positions(self._left(deadline))
            gap = float(np.abs(q[0] - now).max())
            if gap > START_TOLERANCE_RAD:
                raise LimitViolation(f"trajectory starts {gap:.4f} rad away from the arm", device=self.name,
                                     what="trajectory start", limit=START_TOLERANCE_RAD, value=gap)
            idx = ptp_waypoints(trajectory, self.path_tolerance_rad)
            for i, j in zip(idx[:-1], idx[1:]):
                if np.abs(q[j] - q[i]).max() < 1e-12:
                    continue
                if self._stop.is_set():
                    raise DeviceFault("motion stopped by request before the next waypoint", device=self.name,
                                      code="STOPPED", recoverable=False)
                self._ptp(q[j], self._relative_velocity(q[i], q[j], float(t[j] - t[i])), deadline)
            final = self.joint_positions(self._left(deadline))
        return MotionResult(self.clock() - t0, final)

    def move_linear(self, target: Pose, speed_m_s: float, timeout_s: float) -> MotionResult:
        """A straight-line flange motion to `target` (world frame) at `speed_m_s` (`doPTPinCS`, velocity in mm/s)."""
        if not speed_m_s > 0:
            raise ValueError(f"speed_m_s must be positive, got {speed_m_s}")
        base = np.linalg.inv(self.base_to_world) @ target.matrix()
        xyzabc = matrix_to_xyzabc(base)
        deadline = time.monotonic() + timeout_s
        t0 = self.clock()
        with self._lock:
            self._stop.clear()
            self._expect_done(f"jRelVel_{format_number(speed_m_s * 1000.0)}_", deadline, "jRelVel")
            self._expect_done("cArtixanPosition_" + "_".join(map(format_number, xyzabc)) + "_", deadline,
                              "cArtixanPosition")
            self._motion("doPTPinCS", deadline)
            final = self.joint_positions(self._left(deadline))
        return MotionResult(self.clock() - t0, final)

    # --- protocol --------------------------------------------------------------------------------------------------
    def _ptp(self, target: np.ndarray, relative_velocity: float, deadline: float) -> None:
        self._expect_done(f"jRelVel_{format_number(relative_velocity)}_", deadline, "jRelVel")
        self._expect_done("jp_" + "_".join(map(format_number, target)) + "_", deadline, "jp")
        self._motion("doPTPinJS", deadline)

    def _motion(self, command: str, deadline: float) -> None:
        """A motion command: `done` at once, then `done` when the motion has ended (or `nak` if it failed)."""
        with self._lock:
            self._send(command, deadline, owed=2)
            if self._ack(command, deadline) == "nak":
                self._owed = 0  # rejected before it started: no end-of-motion ack follows
                raise nak(self.name, command)
            if self._ack(command, deadline) == "nak":
                raise nak(self.name, f"{command} (fault during the motion)")

    def _relative_velocity(self, a: np.ndarray, b: np.ndarray, duration_s: float) -> float:
        if self.limits is None or duration_s <= 0:
            return self.default_relative_velocity
        fastest = rest_to_rest_duration(a, b, *self.limits)
        return float(min(1.0, max(MIN_RELATIVE_VELOCITY, fastest / duration_s)))

    def _check_range(self, q: np.ndarray, t: np.ndarray) -> None:
        if self.lower is None or self.upper is None:
            return
        bad = np.argwhere((q < self.lower - 1e-9) | (q > self.upper + 1e-9))
        if bad.size:
            i, j = bad[0]
            raise LimitViolation(f"joint {j + 1} at t={t[i]:.3f} s: {q[i, j]:.4f} rad outside "
                                 f"[{self.lower[j]:.4f}, {self.upper[j]:.4f}]", device=self.name,
                                 what=f"joint {j + 1}", limit=(float(self.lower[j]), float(self.upper[j])),
                                 value=float(q[i, j]))

    def _joints(self, q, what: str) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{what}: expected {self.dof} finite joint values, got {q!r}")
        return q

    def _values(self, command: str, n: int, timeout_s: float) -> np.ndarray:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            self._send(command, deadline, owed=1)
            line = self._line(deadline, command)
            try:
                return parse_values(line, n, device=self.name, what=command)
            except DeviceFault as e:
                self._fail(e)

    def _expect_done(self, command: str, deadline: float, what: str) -> None:
        with self._lock:
            self._send(command, deadline, owed=1)
            if self._ack(what, deadline) == "nak":
                raise nak(self.name, what)

    def _ack(self, what: str, deadline: float) -> str:
        line = self._line(deadline, what)
        if line not in ("done", "nak"):
            self._fail(bad_reply(self.name, what, line))
        return line

    def _send(self, command: str, deadline: float, owed: int) -> None:
        """Drain replies still owed from a timed-out call, then send one command line; `owed` replies expected."""
        sock = self._require()
        while self._owed:
            late = self._line(deadline, "a late reply")
            log.warning("%s: discarded a late reply %r", self.name, late)
        try:
            sock.settimeout(max(1e-3, self._left(deadline)))
            sock.sendall(command.encode("ascii") + b"\n")
        except socket.timeout as e:
            self._fail(DeviceFault("send blocked: the server is not reading", device=self.name, code="SEND_BLOCKED",
                                   recoverable=False), e)
        except OSError as e:
            self._fail(DeviceFault.connection_lost(self.name), e)
        self._owed = owed

    def _line(self, deadline: float, what: str) -> str:
        """The next reply line (empty lines skipped: `getPin` replies end in two LFs), within the deadline."""
        sock = self._require()
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                raw = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                if raw.endswith(b"\r"):
                    raw = raw[:-1]
                if not raw:
                    continue
                if len(raw) > MAX_LINE_BYTES or not raw.isascii():
                    self._fail(bad_reply(self.name, what, raw))
                self._owed = max(0, self._owed - 1)
                return raw.decode("ascii")
            if len(self._buf) > MAX_LINE_BYTES:
                self._fail(bad_reply(self.name, what, bytes(self._buf)))
            left = self._left(deadline)
            if left <= 0:
                raise DriverTimeout(f"no reply to {what} in time", device=self.name)
            try:
                sock.settimeout(left)
                chunk = sock.recv(4096)
            except socket.timeout:
                raise DriverTimeout(f"no reply to {what} in time", device=self.name) from None
            except OSError as e:
                self._fail(DeviceFault.connection_lost(self.name), e)
            if not chunk:
                self._fail(DeviceFault.connection_lost(self.name))
            self._buf += chunk

    @staticmethod
    def _left(deadline: float) -> float:
        return deadline - time.monotonic()

    def _require(self) -> socket.socket:
        if self._sock is None:
            raise NotConnected("call connect() first", device=self.name)
        return self._sock

    def _fail(self, error: DeviceFault, cause: BaseException | None = None):
        """Close the link and raise: after a lost connection or a malformed reply the stream is unusable."""
        self._close()
        raise error from cause

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        self._buf, self._owed = bytearray(), 0
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass
