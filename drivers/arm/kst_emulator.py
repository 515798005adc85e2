"""KST emulator: a simulated iiwa (a `SimArm` in the shared world) served over the KST text protocol on TCP, so the
real `KstArm` client — and other KST clients, unchanged — run end to end against the simulator.

Wire behaviour, as the KST server app has it (docs/drivers.md): line input (LF or CR LF), empty lines ignored without
a reply; commands dispatched by prefix in a fixed order (longest first where prefixes overlap, e.g. `doPTPinCSRelEEF`
before `doPTPinCS`), except `Eef_pos`, `Eef_force` and `Eef_moment`, which must match exactly; an unknown command
gets no reply (the real server is silent; `nak_unknown=True` answers `nak` instead). Replies are ASCII: `done`,
`nak`, or values `v1_..._vn_` in Java's `Double.toString` format. A motion sends `done` at once and a second `done`
in a separate write when it has ended; a target that is out of range, unreachable or colliding, or a fault during
the motion, replaces the second `done` with `nak`, and (as on the cabinet) re-attaches the flange as the tool.

Like the real server, commands are handled by two threads per session: the socket thread answers `getJointsPositions`,
staging (`jp_`, `cArtixanPosition_`) and `end` at once, also during a motion; every other command goes to one
shared slot that the motion thread polls (a second such line arriving before the first is taken overwrites it).

Timing: the simulated arm executes a motion at once in simulated time (the world's clock advances by the planned
duration, digging and pouring happen); the end-of-motion ack then follows after duration × `speed_factor` seconds of
wall time (1: real time, 0: at once) and at least `min_ack_gap_s` after the first (some clients, e.g. iiwaPy3, read
with one `recv` and hang if both acks arrive in one segment). While the wall-clock wait lasts, `getJointsPositions`
reports the joints interpolated along the motion. A joint motion is planned like the simulated arm's own moves
(Ruckig), with `jRelVel` as the override s (velocity × s, acceleration × s², jerk × s³); a real iiwa's
`setJointVelocityRel` shapes its own profile, so its durations differ.

Deviations from the cabinet, for a usable test server: it serves one client at a time, then waits for the next
(`once=True` ends after the first session like the app does); a client that connects while another is served is
closed at once; a client that leaves without `end` ends the session (the real server would spin); a malformed
number in `jp_`/`cArtixanPosition_` gets `nak` (the real socket thread would probably die). It binds 127.0.0.1
unless told otherwise; the protocol has no authentication.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import select
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from decimal import Decimal

import numpy as np

from drivers.arm.kst import DEFAULT_PORT, KstArm, matrix_to_xyzabc, xyzabc_to_matrix
from drivers.errors import DeviceFault
from drivers.types import JointTrajectory

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 65536
DEFAULT_RELATIVE_VELOCITY = 0.1   # before any jRelVel
LIN_KNOT_M = 0.01                 # LIN motions: an IK solution every 10 mm ...
LIN_KNOT_RAD = 0.05               # ... and every 0.05 rad of orientation change, joined by a cubic spline
LIN_MAX_JOINT_STEP_RAD = 0.25     # a larger joint change between knots means the IK changed configuration: nak
LIN_ANGULAR_SPEED_RAD_S = 1.0     # orientation speed, acceleration and jerk of LIN motions (assumed; KST sets
LIN_ACCEL_M_S2 = 1.0              # only the translational speed), translational acceleration and jerk
LIN_JERK_M_S3 = 10.0
LIN_ANGULAR_ACCEL_RAD_S2 = 2.0
LIN_ANGULAR_JERK_RAD_S3 = 20.0
GRAVITY_M_S2 = 9.81

_JAVA_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def java_double(x: float) -> str:
    """`Double.toString`: plain decimal for 1e-3 ≤ |x| < 1e7 (always with a fraction), else `d.dddE±n`."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    if x == 0.0:
        return "-0.0" if math.copysign(1.0, x) < 0 else "0.0"
    if 1e-3 <= abs(x) < 1e7:
        return repr(x)
    sign, digits, exp = Decimal(repr(x)).as_tuple()
    digits = list(digits)
    while len(digits) > 1 and digits[-1] == 0:
        digits.pop()
        exp += 1
    mantissa = f"{digits[0]}." + ("".join(map(str, digits[1:])) or "0")
    return ("-" if sign else "") + f"{mantissa}E{len(digits) - 1 + exp}"


def values_reply(values) -> str:
    return "".join(java_double(v) + "_" for v in values) + "\n"


def _numbers(line: str, n: int) -> list[float]:
    """The n numeric fields after the command name (StringTokenizer on `_`: empty fields vanish)."""
    fields = [f for f in line.split("_") if f][1:]
    if len(fields) != n or not all(_JAVA_NUMBER.fullmatch(f) for f in fields):
        raise ValueError(f"expected {n} numbers in {line!r}")
    return [float(f) for f in fields]


class _Drop(Exception):
    """The simulated arm lost its connection: the session ends without a reply (a pulled cable)."""


def _one_dof_profile(length: float, vmax: float, amax: float, jmax: float):
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [length]
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [vmax], [amax], [jmax]
    traj = Trajectory(1)
    if Ruckig(1).calculate(inp, traj) != Result.Working:
        raise ValueError("no path-time profile for the LIN motion")
    return traj


def linear_trajectory(model, q0: np.ndarray, target_flange_world: np.ndarray, speed_m_s: float,
                      dt: float = 0.004) -> JointTrajectory:
    """A straight-line flange motion (position lerp, orientation slerp) as a joint trajectory: IK at knots every
    LIN_KNOT_M / LIN_KNOT_RAD, a clamped cubic spline through them in the path parameter s ∈ [0, 1], and a
    jerk-limited s(t) (Ruckig) at `speed_m_s`. Raises LimitViolation when a knot is unreachable."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    from drivers.errors import LimitViolation
    from drivers.robot.kinematics import solve_ik

    t0 = model.fk(q0, "flange")
    t1 = np.asarray(target_flange_world, dtype=float)
    p0, p1 = t0[:3, 3], t1[:3, 3]
    rots = Rotation.from_matrix(np.stack([t0[:3, :3], t1[:3, :3]]))
    length = float(np.linalg.norm(p1 - p0))
    angle = float((rots[1] * rots[0].inv()).magnitude())
    if length < 1e-7 and angle < 1e-7:
        return JointTrajectory(np.zeros(1), q0[None].copy(), np.zeros((1, len(q0))), np.zeros((1, len(q0))))
    # Path speed limits in s units: the tighter of the translational and the rotational one.
    def lim(lin: float, rot: float) -> float:
        return min(lin / length if length > 1e-9 else math.inf, rot / angle if angle > 1e-9 else math.inf)
    profile = _one_dof_profile(1.0, lim(speed_m_s, LIN_ANGULAR_SPEED_RAD_S),
                               lim(LIN_ACCEL_M_S2, LIN_ANGULAR_ACCEL_RAD_S2), lim(LIN_JERK_M_S3, LIN_ANGULAR_JERK_RAD_S3))
    n = max(2, math.ceil(length / LIN_KNOT_M), math.ceil(angle / LIN_KNOT_RAD)) + 1
    s_knots = np.linspace(0.0, 1.0, n)
    slerp = Slerp([0.0, 1.0], rots)
    qs = [np.asarray(q0, dtype=float)]
    for s in s_knots[1:]:
        pose = np.eye(4)
        pose[:3, :3] = slerp([s]).as_matrix()[0]
        pose[:3, 3] = (1 - s) * p0 + s * p1
        q = solve_ik(model, pose, "LIN target", seed=qs[-1], frame="flange", pos_tol_m=1e-5, rot_tol_rad=1e-4)
        step = float(np.abs(q - qs[-1]).max())
        if step > LIN_MAX_JOINT_STEP_RAD:
            raise LimitViolation(f"LIN path needs a {step:.2f} rad joint jump at s={s:.2f} (configuration change)",
                                 what="LIN path", limit=LIN_MAX_JOINT_STEP_RAD, value=step)
        qs.append(q)
    spline = CubicSpline(s_knots, np.array(qs), bc_type="clamped")
    duration = float(profile.duration)
    times = np.append(np.arange(0.0, duration, dt), duration)
    if len(times) > 1 and times[-1] - times[-2] < 1e-9:
        times = times[:-1]
    s, sd, sdd = (np.array([profile.at_time(float(t))[i][0] for t in times]) for i in range(3))
    s = np.clip(s, 0.0, 1.0)
    d1, d2 = spline(s, 1), spline(s, 2)
    q = spline(s)
    q[0], q[-1] = qs[0], qs[-1]
    qd = d1 * sd[:, None]
    qdd = d2 * (sd ** 2)[:, None] + d1 * sdd[:, None]
    qd[-1] = qdd[-1] = 0.0
    return JointTrajectory(times, q, qd, qdd)


class _Session:
    """One client: the socket thread (`_read_loop`) and the motion thread (`_main_loop`) of the KST server."""

    def __init__(self, server: "KstEmulator", conn: socket.socket) -> None:
        self.server = server
        self.conn = conn
        self.over = threading.Event()
        self.cond = threading.Condition()
        self.slot: str | None = None
        self.write_lock = threading.Lock()
        self.jpos: np.ndarray | None = None
        self.cart: list[float] | None = None
        self.relvel = DEFAULT_RELATIVE_VELOCITY
        self.tool = np.eye(4)
        self.moving: tuple[JointTrajectory, float, float] | None = None
        self.reader = threading.Thread(target=self._read_loop, name="kst-socket", daemon=True)
        self.main = threading.Thread(target=self._main_loop, name="kst-main", daemon=True)

    def start(self) -> None:
        self.reader.start()
        self.main.start()

    def finish(self) -> None:
        """End the session: wake both threads and the acceptor, shut the socket (its close waits for them)."""
        if not self.over.is_set():
            self.over.set()
            try:
                self.conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.server.wake()
        with self.cond:
            self.cond.notify_all()

    def join(self) -> None:
        for t in (self.reader, self.main):
            if t.is_alive() and t is not threading.current_thread():
                t.join()
        try:
            self.conn.close()
        except OSError:
            pass

    def send(self, text: str) -> None:
        with self.write_lock:
            if self.over.is_set():
                return
            try:
                self.conn.sendall(text.encode("ascii"))
            except OSError:
                self.finish()

    # --- socket thread -------------------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        buf = bytearray()
        try:
            while not self.over.is_set():
                try:
                    chunk = self.conn.recv(4096)
                except OSError:
                    break
                if not chunk:
                    break
                buf += chunk
                while not self.over.is_set():
                    nl = buf.find(b"\n")
                    if nl < 0:
                        break
                    raw = bytes(buf[:nl]).rstrip(b"\r")
                    del buf[:nl + 1]
                    self._line(raw)
                if len(buf) > MAX_LINE_BYTES:
                    log.warning("kst-emulator: a line longer than %d bytes; closing the session", MAX_LINE_BYTES)
                    break
        finally:
            self.finish()

    def _line(self, raw: bytes) -> None:
        if not raw:
            return
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            log.warning("kst-emulator: ignored a non-ASCII line %r", raw[:80])
            return
        self.server.received.append(line)
        entry = self.server.dispatch(line)
        if entry is None:
            log.warning("kst-emulator: unknown command %r (no reply, as on the cabinet)", line[:80])
            if self.server.nak_unknown:
                self.send("nak\n")
            return
        thread, handler = entry
        if thread == "socket":
            try:
                handler(self, line)
            except _Drop:
                self.finish()
            except Exception as e:  # noqa: BLE001 - a bad command must never kill the server
                log.warning("kst-emulator: %s failed: %s", line[:40], e)
                self.send("nak\n")
            return
        with self.cond:
            if self.slot is not None:
                log.warning("kst-emulator: %r overwrote %r before it was taken (one shared slot)", line, self.slot)
            self.slot = line
            self.cond.notify_all()

    # --- main (motion) thread ------------------------------------------------------------------------------------
    def _main_loop(self) -> None:
        while True:
            with self.cond:
                while self.slot is None and not self.over.is_set():
                    self.cond.wait()
                if self.over.is_set():
                    return
                line, self.slot = self.slot, None
            _, handler = self.server.dispatch(line)
            try:
                handler(self, line)
            except _Drop:
                self.finish()
            except Exception as e:  # noqa: BLE001 - the cabinet logs, answers nak and re-attaches the flange
                log.info("kst-emulator: %s -> nak (%s)", line[:40], e)
                self.tool = np.eye(4)
                self.send("nak\n")

    def motion(self, plan: Callable[[], JointTrajectory]) -> None:
        """First `done` now; execute `plan()` (which moves the simulated arm); second `done` when it has ended."""
        self.send("done\n")
        t0 = time.monotonic()
        traj = None
        try:
            traj = self.server.locked(plan)
        finally:
            self._wait_end(t0, traj)
        self.send("done\n")

    def _wait_end(self, t0: float, traj: JointTrajectory | None) -> None:
        duration = traj.duration_s * self.server.speed_factor if traj is not None else 0.0
        if traj is not None and self.server.speed_factor > 0:
            self.moving = (traj, t0, self.server.speed_factor)
        try:
            self.over.wait(max(0.0, t0 + max(duration, self.server.min_ack_gap_s) - time.monotonic()))
        finally:
            self.moving = None

    def current_joints(self) -> np.ndarray:
        m = self.moving
        if m is not None:
            traj, t0, factor = m
            elapsed = (time.monotonic() - t0) / factor
            if elapsed < traj.duration_s:
                return np.array([np.interp(elapsed, traj.time_s, traj.positions[:, j])
                                 for j in range(traj.positions.shape[1])])
            return traj.positions[-1].copy()
        return self.server.locked(self.server.arm_call(lambda arm: arm.joint_positions()))


class KstEmulator:
    """A KST server for one simulated arm. `start()` serves in background threads (tests, the `sim-kst` rig);
    `serve_forever()` blocks (the console script). `port=0` picks a free port (see `port` after `start()`).

    `target_check(q)` may raise LimitViolation for a joint target (e.g. a collision with the other arm or the
    scene); the motion then ends in `nak`. `lock` serialises access to the simulated world when several emulators
    share it (one world, two arms). `received` keeps the last command lines, for tests and debugging.
    """

    def __init__(self, arm, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, speed_factor: float = 1.0,
                 min_ack_gap_s: float = 0.0, accept_timeout_s: float | None = None, once: bool = False,
                 target_check: Callable[[np.ndarray], None] | None = None, lock: threading.RLock | None = None,
                 nak_unknown: bool = False) -> None:
        if speed_factor < 0 or min_ack_gap_s < 0:
            raise ValueError("speed_factor and min_ack_gap_s must be >= 0")
        self.arm = arm
        self.host = host
        self.requested_port = int(port)
        self.port: int | None = None
        self.speed_factor = speed_factor
        self.min_ack_gap_s = min_ack_gap_s
        self.accept_timeout_s = accept_timeout_s
        self.once = once
        self.target_check = target_check
        self.lock = lock or threading.RLock()
        self.nak_unknown = nak_unknown
        self.received: deque[str] = deque(maxlen=1000)
        self.sessions = 0
        self.accept_timed_out = False
        self._listener: socket.socket | None = None
        self._wake: tuple[socket.socket, socket.socket] | None = None
        self._acceptor: threading.Thread | None = None
        self._session: _Session | None = None
        self._closing = threading.Event()
        self._done = threading.Event()
        self._table = self._build_table()

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def start(self) -> "KstEmulator":
        if self._acceptor is not None:
            raise RuntimeError("emulator already started")
        self._closing.clear()
        self._done.clear()
        self._listener = socket.create_server((self.host, self.requested_port), backlog=4)
        self.port = self._listener.getsockname()[1]
        self._wake = socket.socketpair()
        if not self.arm.connected:
            self.arm.connect()
        self._acceptor = threading.Thread(target=self._accept_loop, name="kst-accept", daemon=True)
        self._acceptor.start()
        return self

    def serve_forever(self) -> None:
        """Serve until `close()` (from a signal handler or another thread), the end of the first session with
        `once`, or the accept timeout."""
        if self._acceptor is None:
            self.start()
        self._done.wait()
        self.close()

    def close(self) -> None:
        """Stop accepting, end the session, close every socket and join every thread. Idempotent."""
        self._closing.set()
        self.wake()
        if self._session is not None:
            self._session.finish()
        if self._acceptor is not None and self._acceptor is not threading.current_thread():
            self._acceptor.join()
        self._acceptor = None
        session, self._session = self._session, None  # re-read: the acceptor may have started one meanwhile
        if session is not None:
            session.finish()
            session.join()
        for s in (self._listener, *(self._wake or ())):
            if s is not None:
                s.close()
        self._listener, self._wake = None, None
        self._done.set()

    def wake(self) -> None:
        """Make the acceptor look again (closing, or a session ended)."""
        wake = self._wake
        if wake is not None:
            try:
                wake[1].send(b"x")
            except OSError:
                pass

    def __enter__(self) -> "KstEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def address(self) -> tuple[str, int]:
        return self.host, int(self.port or self.requested_port)

    def _accept_loop(self) -> None:
        deadline = None if self.accept_timeout_s is None else time.monotonic() + self.accept_timeout_s
        try:
            while not self._closing.is_set():
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                ready, _, _ = select.select([self._listener, self._wake[0]], [], [], timeout)
                if self._closing.is_set():
                    return
                if not ready:
                    log.warning("kst-emulator: no client within %g s; closing (as the KST app does)",
                                self.accept_timeout_s)
                    self.accept_timed_out = True
                    return
                if self._wake[0] in ready:
                    self._wake[0].recv(4096)
                if self.once and self._session is not None and self._session.over.is_set():
                    self._session.join()
                    return
                if self._listener not in ready:
                    continue
                try:
                    conn, _ = self._listener.accept()
                except OSError:
                    continue
                deadline = None
                current = self._session
                if current is not None and not current.over.is_set():
                    log.warning("kst-emulator: a second client was refused (one client at a time)")
                    conn.close()
                    continue
                if current is not None:
                    current.join()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.sessions += 1
                self._session = _Session(self, conn)
                self._session.start()
        finally:
            self._listener.close()  # like the app: no more clients once it has ended (close() is idempotent)
            self._done.set()

    # --- dispatch ------------------------------------------------------------------------------------------------
    def _build_table(self) -> list[tuple[str, bool, str, Callable]]:
        """(name, exact, thread, handler) in the order they are tried: prefixes that extend others come first."""
        s, m = "socket", "main"
        return [
            ("end", False, s, lambda ses, line: ses.finish()),
            ("jp_", False, s, self._stage_joints),
            ("cArtixanPositionCirc1_", False, s, self._stage_circle),
            ("cArtixanPositionCirc2_", False, s, self._stage_circle),
            ("cArtixanPosition_", False, s, self._stage_cartesian),
            ("getJointsPositions", False, s, lambda ses, line: ses.send(values_reply(ses.current_joints()))),
            ("blueOn", False, s, lambda ses, line: ses.send("done\n")),
            ("blueOff", False, s, lambda ses, line: ses.send("done\n")),
            ("getPin", False, s, lambda ses, line: ses.send("0\n\n")),
            ("pin", False, s, lambda ses, line: ses.send("done\n")),
            ("stopDirectServoJoints", False, s, lambda ses, line: ses.send("done\n")),
            ("TFtrans", False, m, self._tool),
            ("jRelVel", False, m, self._relative_velocity),
            ("doPTPinJS", False, m, self._ptp_joints),
            ("doPTPinCSRelEEF", False, m, lambda ses, line: self._lin(ses, "tool")),
            ("doPTPinCSRelBase", False, m, lambda ses, line: self._lin(ses, "base")),
            ("doPTPinCSCircle1", False, m, self._circle),
            ("doPTPinCS", False, m, lambda ses, line: self._lin(ses, "absolute")),
            ("Torques_ext_J", False, m, lambda ses, line: ses.send(values_reply(self._external_torques()))),
            ("Torques_m_J", False, m, lambda ses, line: ses.send(values_reply(self._measured_torques()))),
            ("Eef_force", True, m, lambda ses, line: ses.send(values_reply(self._wrench(ses)[0]))),
            ("Eef_moment", True, m, lambda ses, line: ses.send(values_reply(self._wrench(ses)[1]))),
            ("Eef_pos", True, m, self._pose),
        ]

    def dispatch(self, line: str) -> tuple[str, Callable] | None:
        for name, exact, thread, handler in self._table:
            if (line == name) if exact else line.startswith(name):
                return thread, handler
        return None

    # --- simulated arm access ------------------------------------------------------------------------------------
    def locked(self, fn: Callable[[], object]):
        with self.lock:
            return fn()

    def arm_call(self, fn: Callable) -> Callable[[], object]:
        """`fn(arm)` with a lost connection of the simulated arm turned into dropping the client."""
        def call():
            try:
                return fn(self.arm)
            except DeviceFault as e:
                if e.code == "CONNECTION_LOST":
                    raise _Drop() from e
                raise
        return call

    @property
    def _model(self):
        return self.arm.model

    def _base(self) -> np.ndarray:
        return np.asarray(self._model.base, dtype=float)

    def _flange_world(self) -> np.ndarray:
        return self._model.fk(self.arm.joint_positions(), "flange")

    # --- handlers ------------------------------------------------------------------------------------------------
    def _stage_joints(self, ses: _Session, line: str) -> None:
        ses.jpos = np.array(_numbers(line, 7))
        ses.send("done\n")

    def _stage_cartesian(self, ses: _Session, line: str) -> None:
        ses.cart = _numbers(line, 6)
        ses.send("done\n")

    def _stage_circle(self, ses: _Session, line: str) -> None:
        _numbers(line, 6)
        ses.send("done\n")

    def _tool(self, ses: _Session, line: str) -> None:
        try:
            values = _numbers(line, 6)
        except ValueError:
            ses.send("nak\n")
            ses.finish()  # the cabinet's app ends on a bad TFtrans
            return
        ses.tool = xyzabc_to_matrix(values)
        ses.send("done\n")

    def _relative_velocity(self, ses: _Session, line: str) -> None:
        ses.relvel = _numbers(line, 1)[0]
        ses.send("done\n")

    def _ptp_joints(self, ses: _Session, line: str) -> None:
        target, relvel = ses.jpos, ses.relvel

        def plan() -> JointTrajectory:
            if target is None:
                raise ValueError("doPTPinJS without a staged jp_ target")
            if not 0.0 < relvel <= 1.0:
                raise ValueError(f"relative joint velocity {relvel} outside (0, 1]")
            arm = self.arm
            q0 = self.arm_call(lambda a: a.joint_positions())()
            self._model.check_limits(target, "PTP target")
            if self.target_check is not None:
                self.target_check(target)
            traj = arm.planner([q0, target], override=relvel)
            self.arm_call(lambda a: a.move_trajectory(traj, math.inf))()
            return traj
        ses.motion(plan)

    def _lin(self, ses: _Session, kind: str) -> None:
        cart, speed_mm_s, tool = ses.cart, ses.relvel, ses.tool

        def plan() -> JointTrajectory:
            if cart is None:
                raise ValueError("LIN without a staged cArtixanPosition_ target")
            if not speed_mm_s > 0:
                raise ValueError(f"Cartesian velocity {speed_mm_s} mm/s must be positive")
            q0 = self.arm_call(lambda a: a.joint_positions())()
            tcp_world = self._model.fk(q0, "flange") @ tool
            offset = np.asarray(cart[:3], dtype=float) / 1000.0
            if kind == "absolute":
                target_tcp = self._base() @ xyzabc_to_matrix(cart)
            elif kind == "base":
                target_tcp = tcp_world.copy()
                target_tcp[:3, 3] += self._base()[:3, :3] @ offset
            else:
                target_tcp = tcp_world.copy()
                target_tcp[:3, 3] += tcp_world[:3, :3] @ offset
            traj = linear_trajectory(self._model, q0, target_tcp @ np.linalg.inv(tool), speed_mm_s / 1000.0)
            if self.target_check is not None:
                self.target_check(traj.positions[-1])
            self.arm_call(lambda a: a.move_trajectory(traj, math.inf))()
            return traj
        ses.motion(plan)

    def _circle(self, ses: _Session, line: str) -> None:
        def plan() -> JointTrajectory:
            raise ValueError("circular motions are not emulated")
        ses.motion(plan)

    def _pose(self, ses: _Session, line: str) -> None:
        def read():
            flange = self.arm_call(lambda a: self._model.fk(a.joint_positions(), "flange"))()
            return matrix_to_xyzabc(np.linalg.inv(self._base()) @ flange @ ses.tool)
        ses.send(values_reply(self.locked(read)))

    def _measured_torques(self) -> np.ndarray:
        return self.locked(self.arm_call(lambda arm: arm.measured_torques()))

    def _external_torques(self) -> np.ndarray:
        """Measured minus the model's torques without payload (KST sets no load data): the carried load + noise."""
        def read():
            arm = self.arm
            tau = self.arm_call(lambda a: a.measured_torques())()
            return tau - self._model.gravity_torques(arm.joint_positions(), payload_kg=0.0)
        return self.locked(read)

    def _wrench(self, ses: _Session) -> tuple[np.ndarray, np.ndarray]:
        """Force (N) and moment (N·m, about the TCP) of the carried load, in the base frame's axes."""
        def read():
            q = self.arm_call(lambda a: a.joint_positions())()
            world = getattr(self.arm, "world", None)
            mass = float(getattr(world, "bucket_content_kg", 0.0)) if self.arm.role == "dump" else 0.0
            r_base = self._base()[:3, :3].T
            force = r_base @ np.array([0.0, 0.0, -mass * GRAVITY_M_S2])
            tcp = self._model.fk(q, "flange") @ ses.tool
            tool = self._model.fk(q, "tool")
            load_at = tool[:3, :3] @ np.asarray(self._model.payload_offset_m) + tool[:3, 3]
            moment = np.cross(r_base @ (load_at - tcp[:3, 3]), force)
            return force, moment
        return self.locked(read)


class LoopbackKstArm(KstArm):
    """A `KstArm` that owns its emulator: the emulator starts (on a free loopback port) at `connect()` and closes
    at `disconnect()`, so a rig built in a worker process needs nothing else to tear down."""

    def __init__(self, emulator: KstEmulator, **kwargs) -> None:
        super().__init__(emulator.host, 0, **kwargs)
        self.emulator = emulator

    def connect(self, timeout_s: float = 10.0) -> None:
        if not self.connected and self.emulator.port is None:
            self.emulator.start()
            self.port = self.emulator.address[1]
        super().connect(timeout_s)

    def disconnect(self) -> None:
        super().disconnect()
        self.emulator.close()
        self.emulator.port = None

    def identity(self) -> dict:
        return {**super().identity(), "server": "kst-emulator (simulated arm)"}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kst-emulator", description="""One simulated iiwa served over the KUKA Sunrise
Toolbox (KST) protocol, for KST clients to run against without a robot.

Examples:
    kst-emulator                                  # 127.0.0.1:30001, the dumping arm, real-time motions
    kst-emulator --port 30002 --arm camera        # the camera arm on another port
    kst-emulator --speed 0 --once                 # motions end at once; exit after one client, like the KST app
    kst-emulator --accept-timeout 60              # give up when no client connects within 60 s, like the KST app
""", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; the protocol has no "
                                                     "authentication, so think twice before binding others)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})")
    p.add_argument("--arm", choices=("dump", "camera"), default="dump", help="which arm of the simulated rig")
    p.add_argument("--speed", type=float, default=1.0, help="wall seconds per simulated motion second (default 1)")
    p.add_argument("--accept-timeout", type=float, default=None, metavar="S", help="end if no client within S s")
    p.add_argument("--once", action="store_true", help="end after the first client's session")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated rig")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="kst-emulator: %(message)s")
    if args.speed < 0 or not 0 <= args.port <= 65535:
        print("kst-emulator: --speed must be >= 0 and --port in 0..65535", file=sys.stderr)
        return 2
    if args.host not in ("127.0.0.1", "::1", "localhost"):
        log.warning("binding %s: anyone who can reach it can move the simulated arm", args.host)
    from drivers.robot.collision import CollisionChecker
    from drivers.sim.rig import build_sim_rig

    rig = build_sim_rig(seed=args.seed)
    arm = rig.dump_arm if args.arm == "dump" else rig.camera_arm
    other = rig.camera_arm if args.arm == "dump" else rig.dump_arm
    models = rig.extras["models"]
    checker = CollisionChecker(rig.description, models)
    other_role = "camera" if args.arm == "dump" else "dump"
    other.connect()

    def target_check(q: np.ndarray) -> None:
        checker.check({args.arm: q, other_role: other.joint_positions()}, "PTP target")

    emulator = KstEmulator(arm, host=args.host, port=args.port, speed_factor=args.speed, min_ack_gap_s=0.05,
                           accept_timeout_s=args.accept_timeout, once=args.once, target_check=target_check)
    try:
        emulator.start()
    except OSError as e:
        print(f"kst-emulator: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        rig.extras["world"].close()
        return 2
    log.info("serving the %s arm on %s:%d (speed factor %g)", args.arm, *emulator.address, args.speed)
    old = {sig: signal.signal(sig, lambda *_: threading.Thread(target=emulator.close, daemon=True).start())
           for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        emulator.serve_forever()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        rig.extras["world"].close()
    return 1 if emulator.accept_timed_out else 0


if __name__ == "__main__":
    sys.exit(main())
