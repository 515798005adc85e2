"""KST emulator: a simulated iiwa (a `SimArm` in the shared world) served as the KST server app serves a real one,
so the real `KstArm` client — and other KST clients, unchanged — run end to end against the simulator.

It follows the vendor's code, KST 1.7 LTS (`KUKA_Sunrise_server_source_code/KST_1.7_iiwa_universal_noFlange_LTS/`:
MatlabToolboxServer.java = MTS, BackgroundTask.java = BT, PTPmotionClass.java = PTP, StateVariablesOfRobot.java =
SVR, StringManipulationFunctions.java = SMF, MediaFlangeFunctions.java = MFF), quirks included:

- One shared command string (MTS `daCommand`, l.69). The socket thread stores every line in it, empty lines too
  (BT l.99), then dispatches by reading it again, so a clear in between loses the line. Socket-thread commands are
  answered at once, also during a motion: `end`, `jp_`, `cArtixanPosition*`, `stopDirectServoJoints`,
  `getJointsPositions`, `blueOn/Off`, the eight `pin1on`...`pin12off` and `getPin10/16/13/3/4` (BT l.101-186,
  491-592; no reply to any other `pin...`). Everything else is left for the main thread, which polls the string.
- **The late clear.** The main thread clears the string only after it has sent its reply (jRelVel MTS l.439-440;
  the end-of-motion `done` PTP l.430 then MTS l.349; `Torques*`/`Eef_*` SVR l.36-40, 71-75; TFtrans MTS l.192-193;
  the first ack of `doPTP!` l.388-389). A line that arrives between the reply and the clear is wiped and never
  answered; so is every main-thread line that arrives during a motion. `late_clear_s` is how long the main thread
  takes from its reply to the clear: on the cabinet the next statement, unless the thread is held up (a thread
  switch, a GC pause). An exception clears *before* its `nak` (MTS l.492-497), and re-attaches the flange as the
  tool (l.178-179).
- Dispatch by prefix in the server's order (`doPTPinCSRelEEF`, `…RelBase`, `…Circle1` before `doPTPinCS`), except
  `Eef_pos`, `Eef_force` and `Eef_moment`, which must match exactly (MTS l.457-474). Unknown commands get no reply.
- Parsing as the server parses: `StringTokenizer` on `_` (empty fields vanish); `jp_` and `cArtixanPosition_` store
  as many values as they get, so a short list updates only the first joints (BT l.598-631, 670-703); a malformed
  number there throws in the socket thread, which catches only IOException (BT l.190), so the thread dies and the
  app is silent from then on. `jRelVel` takes its second field (SMF l.9-16) and starts at 0 (MTS l.64), so a PTP
  before any `jRelVel` fails. `doPTPinJS` moves to the last staged `jp_` target, all zeros if none was staged
  (MTS l.92-112). `TFtrans` with exactly 6 values attaches the tool; with fewer, `nak` and the app ends; with 7 or
  more (an array overrun) or a malformed value, `nak` by the exception path and the app goes on (MTS l.185-217,
  504-542).
- The application's life (MTS l.117-120, BT l.80-92, 113-124, 190-203): it accepts one client within
  `accept_timeout_s` (60 s) of starting, or ends; after `end` it closes and ends. A client that leaves without
  `end` (or a link reset) leaves it spinning: `isConnected()` stays true, so it never accepts again, and later
  clients connect (the listen backlog) but get no answer until the app is restarted (`restart()`). In the default
  multi-session mode an app that *ended* (after `end`, a bad `TFtrans`, or an idle client) is started again at once,
  with a new accept window, fresh staged targets, jRelVel 0 and the flange tool, as an operator would start it
  again; `once=True` ends the emulator with the first app.

Motions: `done` at once, the simulated arm executes the motion at once in simulated time (the world's clock advances
by its duration, digging and pouring happen), then `done` in a separate write after duration × `speed_factor` s of
wall time (0: at once) and at least `min_ack_gap_s` after the first (iiwaPy3 reads one `recv` per reply). During the
wait `getJointsPositions` reports the joints along the motion. KST sets only `setJointVelocityRel` (PTP l.427):
velocity is scaled, acceleration and jerk are not (Sunrise's defaults; taken here as the full limits), so a joint
motion at s < 1 is shorter than the client's s-scaled plan. `jRelVel` outside (0, 1] fails the PTP (`done`, then
`nak`); LIN motions use it as mm/s (PTP l.451). `Eef_pos` and `doPTPinCS` are in Sunrise's World frame, which is
the robot's base moved by the station setup (`station_base`, identity by default).

Deviations, for a usable test server: `nak` (after the first `done`) for a target out of range, unreachable,
colliding (`target_check`) or a motion longer than `max_motion_s` (the cabinet would start a crawl at a tiny
jRelVel); a fault injected into the simulated arm resets the link; an optional `idle_timeout_s` ends the app of a
client that sends nothing (the cabinet has no read timeout, so a silent client would lock everyone out); lines over
64 KiB close the connection; conditional (`doPTP!`) motions with torque conditions run without them; servo, hand
guiding, circle and impedance modes are not emulated (no reply, except `handGuiding`/`preciseHandGuiding`, which
the LTS server only acknowledges). It binds 127.0.0.1 unless told otherwise; the protocol has no authentication.

This module is the simulated device only, beside the real client (drivers/arm/kst.py), as can_sim.py is beside
can.py; the `kst-emulator` console script, which builds a simulated rig to serve one of its arms, is
drivers/rigs/kst_emulator.py.
"""

from __future__ import annotations

import logging
import math
import re
import select
import socket
import struct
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
ACCEPT_TIMEOUT_S = 60.0           # MTS l.119: the app waits this long for its client, then ends
LATE_CLEAR_S = 0.001              # default reply-to-clear time of the main thread (a 1 ms hold-up)
IDLE_TIMEOUT_S = 600.0            # the console script ends a session silent this long (the class: no limit)
MAX_MOTION_S = 600.0              # a longer motion is refused (the planner's own bound, drivers.robot.trajectory)
LIN_KNOT_M = 0.01                 # LIN motions: an IK solution every 10 mm ...
LIN_KNOT_RAD = 0.05               # ... and every 0.05 rad of orientation change, joined by a cubic spline
LIN_MAX_JOINT_STEP_RAD = 0.25     # a larger joint change between knots means the IK changed configuration: nak
LIN_ANGULAR_SPEED_RAD_S = 1.0     # orientation speed, acceleration and jerk of LIN motions (assumed; KST sets
LIN_ACCEL_M_S2 = 1.0              # only the translational speed), translational acceleration and jerk
LIN_JERK_M_S3 = 10.0
LIN_ANGULAR_ACCEL_RAD_S2 = 2.0
LIN_ANGULAR_JERK_RAD_S3 = 20.0
GRAVITY_M_S2 = 9.81
MAX_LIN_LENGTH_M = 3.0           # a LIN target farther than this is out of reach (no IK knots are tried)
PIN_COMMANDS = ("pin1on", "pin1off", "pin11on", "pin11off", "pin2on", "pin2off", "pin12on", "pin12off")  # BT l.512-561
APP_ENDED = ("end", "terminated", "idle")  # ways an app run ends (the others leave it hung)
GET_PINS = ("getPin10", "getPin16", "getPin13", "getPin3", "getPin4")                                   # BT l.564-590

_JAVA_NUMBER = re.compile(r"\s*[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?[dDfF]?\s*")


def parse_double(field: str) -> float:
    """Java's `Double.parseDouble` for decimal input (it also takes surrounding blanks and a d/f suffix); anything
    else raises ValueError, as Java raises NumberFormatException."""
    if not _JAVA_NUMBER.fullmatch(field):
        raise ValueError(f"NumberFormatException: {field!r}")
    return float(field.strip().rstrip("dDfF"))


def tokens(line: str) -> list[str]:
    """`new StringTokenizer(line, "_")`: the fields between underscores, empty ones dropped."""
    return [f for f in line.split("_") if f]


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
                      dt: float = 0.004, max_duration_s: float = MAX_MOTION_S) -> JointTrajectory:
    """A straight-line flange motion (position lerp, orientation slerp) as a joint trajectory: IK at knots every
    LIN_KNOT_M / LIN_KNOT_RAD, a clamped cubic spline through them in the path parameter s ∈ [0, 1], and a
    jerk-limited s(t) (Ruckig) at `speed_m_s`. Raises LimitViolation when a knot is unreachable or the motion would
    take longer than `max_duration_s` (checked before any IK or sampling)."""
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
    if length > MAX_LIN_LENGTH_M:
        raise LimitViolation(f"LIN target {length:.2f} m away, beyond any iiwa's reach", what="LIN path",
                             limit=MAX_LIN_LENGTH_M, value=length)
    # Path speed limits in s units: the tighter of the translational and the rotational one.
    def lim(lin: float, rot: float) -> float:
        return min(lin / length if length > 1e-9 else math.inf, rot / angle if angle > 1e-9 else math.inf)
    profile = _one_dof_profile(1.0, lim(speed_m_s, LIN_ANGULAR_SPEED_RAD_S),
                               lim(LIN_ACCEL_M_S2, LIN_ANGULAR_ACCEL_RAD_S2), lim(LIN_JERK_M_S3, LIN_ANGULAR_JERK_RAD_S3))
    duration = float(profile.duration)
    if duration > max_duration_s:
        raise LimitViolation(f"the LIN motion would take {duration:.1f} s at {speed_m_s * 1000.0:g} mm/s, more than "
                             f"{max_duration_s:g} s", what="duration", limit=max_duration_s, value=duration)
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




class _Drop(Exception):
    """The simulated arm lost its connection: the link goes down without a reply (a pulled cable)."""


class _SocketThreadDied(Exception):
    """A RuntimeException in BackgroundTask.run() (a malformed number): the socket thread is gone (BT l.190)."""


class _VelocityScaled:
    """An arm model whose velocity limits are scaled by s and whose acceleration and jerk are not: what a PTP with
    only `setJointVelocityRel(s)` gets (PTP l.427)."""

    def __init__(self, model, s: float) -> None:
        self._model = model
        self.vmax = np.asarray(model.vmax, dtype=float) * s

    def __getattr__(self, name):
        return getattr(self._model, name)


def sunrise_ptp(model, q0: np.ndarray, target: np.ndarray, relative_velocity: float,
                max_duration_s: float = MAX_MOTION_S) -> JointTrajectory:
    """The joint trajectory of `ptp(target).setJointVelocityRel(s)`: velocity × s, acceleration and jerk at the full
    limits. Raises ValueError (Sunrise's IllegalArgumentException) for s outside (0, 1], LimitViolation before
    sampling for a motion longer than `max_duration_s`."""
    from drivers.robot.trajectory import plan_trajectory

    if not 0.0 < relative_velocity <= 1.0:
        raise ValueError(f"setJointVelocityRel({relative_velocity}): must be in (0, 1]")
    return plan_trajectory([q0, target], _VelocityScaled(model, relative_velocity), 1.0,
                           max_duration_s=max_duration_s)


class _App:
    """One run of the KST server application with its one client: BackgroundTask's socket thread (`_read_loop`) and
    MatlabToolboxServer's main loop (`_main_loop`), sharing `command` (daCommand) as the Java does."""

    def __init__(self, server: "KstEmulator", conn: socket.socket) -> None:
        self.server = server
        self.conn = conn
        self.over = threading.Event()
        self.ended = ""                 # "end", "terminated", "idle": the app ended; "drop", "reset", "dead": hung
        self.cond = threading.Condition()
        self.command = ""               # MTS daCommand
        self.seq = 0                    # bumped by every assignment from the socket thread
        self.taken = 0                  # seq of the command the main thread is handling
        self.write_lock = threading.Lock()
        self.jpos = np.zeros(7)         # MTS l.92-112: all zeros until staged
        self.cart = np.zeros(6)
        self.relvel = 0.0               # MTS l.64: a static double, never initialised
        self.tool = np.eye(4)
        self.busy = False
        self.moving: tuple[JointTrajectory, float, float] | None = None
        self.reset_on_next_line = False
        self.reader = threading.Thread(target=self._read_loop, name="kst-socket", daemon=True)
        self.main = threading.Thread(target=self._main_loop, name="kst-main", daemon=True)

    def start(self) -> None:
        self.reader.start()
        self.main.start()

    def finish(self, how: str) -> None:
        """End this app run (the first reason wins) and wake everyone; the socket is shut so both threads return."""
        with self.cond:
            first = not self.over.is_set()
            if first:
                self.ended = how
                self.over.set()
            self.cond.notify_all()
        if first and how in APP_ENDED:
            self.server.app_ended()  # its server socket closes first (BT l.196-199): queued clients are reset
        try:
            if how == "reset":  # an abortive close: the client sees a reset, not an orderly end
                self.conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                self.conn.shutdown(socket.SHUT_RD)
                self.conn.close()
            elif how != "dead":  # a dead socket thread leaves the connection open and silent
                self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.server.wake()

    def join(self, close: bool = True) -> None:
        for t in (self.reader, self.main):
            if t.is_alive() and t is not threading.current_thread():
                t.join()
        if close:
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
                pass  # BT.sendCommand prints the IOException and returns false; the loss shows up as EOF

    def set_command(self, value: str) -> None:
        with self.cond:
            self.command = value
            self.seq += 1
            self.cond.notify_all()

    def reply_and_clear(self, text: str) -> None:
        """Send a reply, then `daCommand=""` `late_clear_s` later: whatever arrived after the command was taken
        (during a motion, or after the reply) is wiped. With `late_clear_s` 0 reply and clear are one step."""
        if self.server.late_clear_s == 0:
            with self.cond:
                self.send(text)
                self.command = ""
            return
        self.send(text)
        if self.server.late_clear_s > 0:
            self.over.wait(self.server.late_clear_s)
        with self.cond:
            if self.seq != self.taken and self.command:
                log.info("kst-emulator: the late clear wiped %r (it arrived before the main thread cleared)",
                            self.command[:80])
                self.server.wiped.append(self.command)
            self.command = ""

    # --- socket thread (BackgroundTask.run) -----------------------------------------------------------------------
    def _read_loop(self) -> None:
        buf = bytearray()
        idle = self.server.idle_timeout_s
        last = time.monotonic()
        how = "drop"
        try:
            while not self.over.is_set():
                try:
                    self.conn.settimeout(None if idle is None else max(0.05, last + idle - time.monotonic()))
                    chunk = self.conn.recv(4096)
                except socket.timeout:
                    if self.busy or time.monotonic() < last + idle:
                        continue
                    log.warning("kst-emulator: no line from the client for %g s; ending its session (the cabinet "
                                "has no such timeout)", idle)
                    how = "idle"
                    break
                except OSError:
                    break
                if not chunk:
                    break  # the client left; without `end` the app spins (BT l.95-97)
                last = time.monotonic()
                buf += chunk
                while not self.over.is_set():
                    nl = buf.find(b"\n")
                    if nl < 0:
                        break
                    raw = bytes(buf[:nl])
                    del buf[:nl + 1]
                    self._line(raw[:-1] if raw.endswith(b"\r") else raw)
                if len(buf) > MAX_LINE_BYTES:
                    log.warning("kst-emulator: a line longer than %d bytes; closing the connection", MAX_LINE_BYTES)
                    break
        except _SocketThreadDied as e:
            log.warning("kst-emulator: %s: the socket thread died, as the cabinet's does (BT l.190 catches only "
                        "IOException); the app is silent until restarted", e)
            how = "dead"
        except _Drop:
            how = "reset"
        finally:
            self.finish(how)

    def _line(self, raw: bytes) -> None:
        if self.reset_on_next_line:
            raise _Drop()
        line = raw.decode("latin-1")
        self.set_command(line)                      # BT l.99: every line, empty ones too
        if line:
            self.server.received.append(line)
        with self.cond:
            cmd = self.command                      # the dispatch reads the shared string again
        if not cmd:
            return
        entry = self.server.socket_handler(cmd)
        if entry is None:
            return  # left for the main thread (or unknown: no reply)
        try:
            entry(self, cmd)
        except ValueError as e:
            raise _SocketThreadDied(f"{cmd[:40]!r}: {e}") from e

    # --- main thread (MatlabToolboxServer.run) --------------------------------------------------------------------
    def _main_loop(self) -> None:
        seen = 0
        while True:
            with self.cond:
                while not self.over.is_set() and (self.seq == seen or not self.command):
                    self.cond.wait()
                if self.over.is_set():
                    return
                cmd, seen = self.command, self.seq
                self.taken = seen
            handler = self.server.main_handler(cmd)
            if handler is None:
                continue  # an unknown command stays in the string until the next line overwrites it
            self.busy = True
            try:
                handler(self, cmd)
            except _Drop:
                self.finish("reset")
            except Exception as e:  # noqa: BLE001 - MTS l.492-497: log, clear, nak, then the flange tool again
                log.info("kst-emulator: %s -> nak (%s)", cmd[:40], e)
                with self.cond:
                    self.command = ""
                self.send("nak\n")
                self.tool = np.eye(4)
            finally:
                self.busy = False

    def motion(self, plan: Callable[[], JointTrajectory], first_ack: bool = True, clear_after: bool = True) -> None:
        """`done` now; execute `plan()` (which moves the simulated arm); `done` when it has ended; the late clear."""
        if first_ack:
            self.send("done\n")
        t0 = time.monotonic()
        traj = None
        try:
            traj = self.server.locked(plan)
        finally:
            self._wait_end(t0, traj)
        if clear_after:
            self.reply_and_clear("done\n")
        else:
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
    """A KST server app for one simulated arm, started again after each session it ends (`once=False`).

    `start()` serves in background threads (tests, the `sim-kst` rig); `serve_forever()` blocks (the console
    script). `port=0` picks a free port (see `port` after `start()`; `restart()` keeps it). `state` is "listening"
    (waiting for a client within its accept window), "serving", "hung" (lost its client without `end`: silent until
    `restart()`), "ended" or "closed". `target_check(q)` may raise LimitViolation for a joint target (a collision);
    the motion then ends in `nak`. `lock` serialises access to the simulated world when several emulators share it.
    `station_base` (4 × 4, m) is the robot base in Sunrise's World frame (the station setup). `received` keeps the
    last command lines and `wiped` the lines the late clear erased, for tests and debugging.
    """

    def __init__(self, arm, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, speed_factor: float = 1.0,
                 min_ack_gap_s: float = 0.0, accept_timeout_s: float | None = ACCEPT_TIMEOUT_S, once: bool = False,
                 late_clear_s: float = LATE_CLEAR_S, idle_timeout_s: float | None = None,
                 max_motion_s: float = MAX_MOTION_S, station_base: np.ndarray | None = None,
                 target_check: Callable[[np.ndarray], None] | None = None, lock: threading.RLock | None = None
                 ) -> None:
        if speed_factor < 0 or min_ack_gap_s < 0 or late_clear_s < 0 or max_motion_s <= 0:
            raise ValueError("speed_factor, min_ack_gap_s and late_clear_s must be >= 0, max_motion_s > 0")
        if (accept_timeout_s is not None and accept_timeout_s <= 0) or (idle_timeout_s is not None
                                                                        and idle_timeout_s <= 0):
            raise ValueError("accept_timeout_s and idle_timeout_s must be positive (or None for no limit)")
        self.arm = arm
        self.host = host
        self.requested_port = int(port)
        self.port: int | None = None
        self.speed_factor = speed_factor
        self.min_ack_gap_s = min_ack_gap_s
        self.accept_timeout_s = accept_timeout_s
        self.once = once
        self.late_clear_s = late_clear_s
        self.idle_timeout_s = idle_timeout_s
        self.max_motion_s = max_motion_s
        self.station_base = np.eye(4) if station_base is None else np.asarray(station_base, dtype=float)
        self.target_check = target_check
        self.lock = lock or threading.RLock()
        self.received: deque[str] = deque(maxlen=1000)
        self.wiped: deque[str] = deque(maxlen=1000)
        self.sessions = 0
        self.accept_timed_out = False
        self.state = "closed"
        self._listener: socket.socket | None = None
        self._wake: tuple[socket.socket, socket.socket] | None = None
        self._acceptor: threading.Thread | None = None
        self._app: _App | None = None
        self._closing = threading.Event()
        self._done = threading.Event()
        self._socket_table, self._main_table = self._build_tables()

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def start(self) -> "KstEmulator":
        """Start the app: listen, and accept one client within the accept window."""
        if self._acceptor is not None:
            raise RuntimeError("emulator already started")
        self._closing.clear()
        self._done.clear()
        self.accept_timed_out = False
        self._listener = self._listen(self.port or self.requested_port)
        self.port = self._listener.getsockname()[1]
        self._wake = socket.socketpair()
        if not self.arm.connected:
            self.arm.connect()
        self.state = "listening"
        self._acceptor = threading.Thread(target=self._accept_loop, name="kst-accept", daemon=True)
        self._acceptor.start()
        return self

    def restart(self) -> "KstEmulator":
        """What the operator does on the smartPAD: stop the app (hung or not) and start it again, same port."""
        port = self.port
        self.close()
        self.port = port
        return self.start()

    def serve_forever(self) -> None:
        """Serve until `close()` (from a signal handler or another thread), the end of the first app with `once`,
        or an accept window that runs out."""
        if self._acceptor is None:
            self.start()
        self._done.wait()
        self.close()

    def close(self) -> None:
        """Stop the app and the emulator: every socket closed, every thread joined. Idempotent."""
        self._closing.set()
        self.wake()
        app = self._app
        if app is not None:
            app.finish("closed")
        if self._acceptor is not None and self._acceptor is not threading.current_thread():
            self._acceptor.join()
        self._acceptor = None
        app, self._app = self._app, None  # re-read: the acceptor may have started one meanwhile
        if app is not None:
            app.finish("closed")
            app.join()
        for s in (self._listener, *(self._wake or ())):
            if s is not None:
                s.close()
        self._listener, self._wake = None, None
        self.port = None
        self.state = "closed"
        self._done.set()

    def reset_link(self, on_next_line: bool = False) -> None:
        """A link fault for tests: the connection is reset (an abortive close) now, or when the client's next line
        arrives (before it is answered). The app is then hung, as the cabinet's is, until `restart()`."""
        app = self._app
        if app is None or app.over.is_set():
            return
        if on_next_line:
            app.reset_on_next_line = True
        else:
            app.finish("reset")

    def app_ended(self) -> None:
        """The app's server socket closes (clients queued behind its one client are reset); in multi-session mode
        the operator starts the app again at once, so a new one listens on the same port."""
        old, self._listener = self._listener, None
        if old is not None:
            old.close()
        if not (self.once or self._closing.is_set()):
            self._listener = self._listen(self.port)

    def wake(self) -> None:
        """Make the acceptor look again (closing, or an app run ended)."""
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

    def _listen(self, port: int) -> socket.socket:
        # Backlog 50, as java.net.ServerSocket(port): clients beyond the one being served connect and wait unanswered.
        return socket.create_server((self.host, port), backlog=50)

    def _wait(self, timeout: float | None, listening: bool = True) -> list:
        watch = [self._listener, self._wake[0]] if listening else [self._wake[0]]
        ready, _, _ = select.select(watch, [], [], timeout)
        if self._wake[0] in ready:
            self._wake[0].recv(4096)
        return ready

    def _accept_loop(self) -> None:
        try:
            while not self._closing.is_set():
                conn = self._accept_one()
                if conn is None:
                    return
                self.state = "serving"
                self.sessions += 1
                app = self._app = _App(self, conn)
                app.start()
                while not app.over.is_set() and not self._closing.is_set():
                    self._wait(None, listening=False)
                if self._closing.is_set():
                    return
                app.join(close=app.ended != "dead")
                if app.ended in APP_ENDED:
                    if self.once:
                        self.state = "ended"
                        return
                    self.state = "listening"
                    continue
                log.warning("kst-emulator: the client left without `end` (%s); like the cabinet's, this app spins "
                            "and never answers again: restart it", app.ended)
                self.state = "hung"
                while not self._closing.is_set():
                    self._wait(None, listening=False)
                return
        finally:
            if self._closing.is_set() or self.state == "ended":
                self._done.set()

    def _accept_one(self) -> socket.socket | None:
        """One client within the accept window (MTS l.119, BT l.84-91), or None: closing, or the app ended."""
        deadline = None if self.accept_timeout_s is None else time.monotonic() + self.accept_timeout_s
        while not self._closing.is_set():
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready = self._wait(timeout)
            if self._closing.is_set():
                return None
            if not ready:
                log.warning("kst-emulator: no client within %g s; the app ends (as the KST app does)",
                            self.accept_timeout_s)
                self.accept_timed_out = True
                self.state = "ended"
                self._listener.close()
                return None
            if self._listener not in ready:
                continue
            try:
                conn, _ = self._listener.accept()
            except OSError:
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return conn
        return None

    # --- dispatch ------------------------------------------------------------------------------------------------
    def _build_tables(self):
        """(name, exact, handler) in the order the server tests them: BT l.101-186, 491-592 (socket thread) and
        MTS l.185-474 (main thread)."""
        def done(app, cmd):
            app.send("done\n")
            app.set_command("")

        socket_table = [
            ("end", False, self._end),
            ("jp_", False, self._stage_joints),
            ("cArtixanPositionCirc1", False, self._stage_circle),
            ("cArtixanPositionCirc2", False, self._stage_circle),
            ("cArtixanPosition", False, self._stage_cartesian),
            ("stopDirectServoJoints", False, done),
            ("getJointsPositions", False, self._joints),
            ("blueOn", False, done),
            ("blueOff", False, done),
            *((name, False, done) for name in PIN_COMMANDS),
            *((name, False, self._get_pin) for name in GET_PINS),
        ]
        main_table = [
            ("TFtrans", False, self._tool),
            ("handGuiding", False, self._ack_and_clear),
            ("preciseHandGuiding", False, self._ack_and_clear),
            ("doPTPinJS", False, self._ptp_joints),
            ("doPTPinCSRelEEF", False, lambda app, cmd: self._lin(app, "tool")),
            ("doPTPinCSRelBase", False, lambda app, cmd: self._lin(app, "world")),
            ("doPTPinCSCircle1", False, self._circle),
            ("doPTPinCS", False, lambda app, cmd: self._lin(app, "absolute")),
            ("doPTP!inJS", False, lambda app, cmd: self._conditional(app, cmd, "js")),
            ("doPTP!inCS", False, lambda app, cmd: self._conditional(app, cmd, "cs")),
            ("doPTP!CSCircle1", False, lambda app, cmd: self._conditional(app, cmd, "js")),  # sic, MTS l.431
            ("jRelVel", False, self._relative_velocity),
            ("Torques_ext_J", False, lambda app, cmd: self._values(app, self._external_torques())),
            ("Torques_m_J", False, lambda app, cmd: self._values(app, self._measured_torques())),
            ("Eef_force", True, lambda app, cmd: self._values(app, self._wrench(app)[0])),
            ("Eef_moment", True, lambda app, cmd: self._values(app, self._wrench(app)[1])),
            ("Eef_pos", True, lambda app, cmd: self._values(app, self._pose(app))),
        ]
        return socket_table, main_table

    @staticmethod
    def _find(table, cmd: str):
        for name, exact, handler in table:
            if (cmd == name) if exact else cmd.startswith(name):
                return handler
        return None

    def socket_handler(self, cmd: str):
        return self._find(self._socket_table, cmd)

    def main_handler(self, cmd: str):
        return self._find(self._main_table, cmd)

    # --- simulated arm access ------------------------------------------------------------------------------------
    def locked(self, fn: Callable[[], object]):
        with self.lock:
            return fn()

    def arm_call(self, fn: Callable) -> Callable[[], object]:
        """`fn(arm)` with a lost connection of the simulated arm turned into a link reset."""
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

    def _world_to_rig(self) -> np.ndarray:
        """Sunrise's World frame in the rig's world: rig ← base ← World (the station setup puts the base in World)."""
        return np.asarray(self._model.base, dtype=float) @ np.linalg.inv(self.station_base)

    # --- socket-thread handlers ----------------------------------------------------------------------------------
    @staticmethod
    def _end(app: _App, cmd: str) -> None:
        """BT l.113-124, 196-199: no reply; the loops end, the socket and the server socket close."""
        app.set_command("")  # (the Java leaves "end" in the string; nothing reads it again)
        app.finish("end")

    @staticmethod
    def _store(target: np.ndarray, cmd: str) -> None:
        """BT getTheJoints / getEEFpos: store as many values as given (at most len(target)); a malformed one
        raises after the ones before it were stored."""
        for j, field in enumerate(tokens(cmd)[1:len(target) + 1]):
            target[j] = parse_double(field)

    def _stage_joints(self, app: _App, cmd: str) -> None:
        self._store(app.jpos, cmd)
        app.send("done\n")
        app.set_command("")

    def _stage_cartesian(self, app: _App, cmd: str) -> None:
        self._store(app.cart, cmd)
        app.send("done\n")
        app.set_command("")

    def _stage_circle(self, app: _App, cmd: str) -> None:
        self._store(np.zeros(6), cmd)
        app.send("done\n")
        app.set_command("")

    def _joints(self, app: _App, cmd: str) -> None:
        app.send(values_reply(app.current_joints()))
        app.set_command("")

    @staticmethod
    def _get_pin(app: _App, cmd: str) -> None:
        app.send("1\n\n")  # MFF l.94-103: the noFlange server reads no input and always answers 1, then two LFs
        app.set_command("")

    # --- main-thread handlers ------------------------------------------------------------------------------------
    @staticmethod
    def _ack_and_clear(app: _App, cmd: str) -> None:
        app.reply_and_clear("done\n")

    @staticmethod
    def _values(app: _App, values) -> None:
        app.reply_and_clear(values_reply(values))

    def _tool(self, app: _App, cmd: str) -> None:
        fields = tokens(cmd)[1:]
        if len(fields) > 6:
            raise IndexError("ArrayIndexOutOfBoundsException: 6")  # val[6] of a double[6]: the exception path
        values = [parse_double(f) for f in fields]
        if len(values) != 6:
            app.send("nak\n")
            app.set_command("")
            log.warning("kst-emulator: TFtrans with %d values; the app ends (as the KST app does)", len(values))
            app.finish("terminated")
            return
        app.tool = xyzabc_to_matrix(values)
        app.reply_and_clear("done\n")

    def _relative_velocity(self, app: _App, cmd: str) -> None:
        fields = tokens(cmd)
        app.relvel = parse_double(fields[1] if len(fields) > 1 else fields[0])  # SMF l.9-16
        app.reply_and_clear("done\n")

    def _ptp_joints(self, app: _App, cmd: str, first_ack: bool = True, clear_after: bool = True) -> None:
        target, relvel = app.jpos.copy(), app.relvel

        def plan() -> JointTrajectory:
            q0 = self.arm_call(lambda a: a.joint_positions())()
            self._model.check_limits(target, "PTP target")
            if self.target_check is not None:
                self.target_check(target)
            traj = sunrise_ptp(self._model, q0, target, relvel, self.max_motion_s)
            self.arm_call(lambda a: a.move_trajectory(traj, math.inf))()
            return traj
        app.motion(plan, first_ack, clear_after)

    def _lin(self, app: _App, kind: str, first_ack: bool = True, clear_after: bool = True) -> None:
        cart, speed_mm_s, tool = app.cart.copy(), app.relvel, app.tool

        def plan() -> JointTrajectory:
            if not speed_mm_s > 0:
                raise ValueError(f"setCartVelocity({speed_mm_s}): must be positive")
            q0 = self.arm_call(lambda a: a.joint_positions())()
            tcp = self._model.fk(q0, "flange") @ tool
            world = self._world_to_rig()
            if kind == "absolute":   # PTP l.434-456: the staged frame, in World
                target_tcp = world @ xyzabc_to_matrix(cart)
            elif kind == "world":    # PTP l.496-515 (`RelWorld`): the offset added in World's axes
                target_tcp = tcp.copy()
                target_tcp[:3, 3] += world[:3, :3] @ (cart[:3] / 1000.0)
            else:                    # PTP l.518-534: linRel, in the TCP's axes
                target_tcp = tcp.copy()
                target_tcp[:3, 3] += tcp[:3, :3] @ (cart[:3] / 1000.0)
            traj = linear_trajectory(self._model, q0, target_tcp @ np.linalg.inv(tool), speed_mm_s / 1000.0,
                                     max_duration_s=self.max_motion_s)
            if self.target_check is not None:
                self.target_check(traj.positions[-1])
            self.arm_call(lambda a: a.move_trajectory(traj, math.inf))()
            return traj
        app.motion(plan, first_ack, clear_after)

    def _circle(self, app: _App, cmd: str) -> None:
        def plan() -> JointTrajectory:
            raise ValueError("circular motions are not emulated")
        app.motion(plan)

    def _conditional(self, app: _App, cmd: str, kind: str) -> None:
        """`doPTP!…`: (index, min, max) torque conditions (SMF l.18-35); ack, clear, then the motion and its `done`
        with no clear after it (MTS l.380-433, PTP l.44-130). With no condition it does not move (PTP l.47-53)."""
        fields = tokens(cmd)[1:]
        if len(fields) % 3:
            raise ValueError("NoSuchElementException: torque conditions come in threes")
        for f in fields:
            parse_double(f)
        app.reply_and_clear("done\n")
        if not fields:
            app.send("done\n")
            return
        if kind == "js":
            self._ptp_joints(app, cmd, first_ack=False, clear_after=False)
        else:
            self._lin(app, "absolute", first_ack=False, clear_after=False)

    def _pose(self, app: _App) -> list[float]:
        """SVR l.113-132: the TCP frame in World, mm and rad."""
        def read():
            flange = self.arm_call(lambda a: self._model.fk(a.joint_positions(), "flange"))()
            return matrix_to_xyzabc(np.linalg.inv(self._world_to_rig()) @ flange @ app.tool)
        return self.locked(read)

    def _measured_torques(self) -> np.ndarray:
        return self.locked(self.arm_call(lambda arm: arm.measured_torques()))

    def _external_torques(self) -> np.ndarray:
        """Measured minus the model's torques without payload (KST sets no load data): the carried load + noise."""
        def read():
            arm = self.arm
            tau = self.arm_call(lambda a: a.measured_torques())()
            return tau - self._model.gravity_torques(arm.joint_positions(), payload_kg=0.0)
        return self.locked(read)

    def _wrench(self, app: _App) -> tuple[np.ndarray, np.ndarray]:
        """Force (N) and moment (N·m, about the TCP) of the carried load, in the robot base's axes."""
        def read():
            q = self.arm_call(lambda a: a.joint_positions())()
            mass = float(self.arm.payload_kg())
            r_base = np.asarray(self._model.base, dtype=float)[:3, :3].T
            force = r_base @ np.array([0.0, 0.0, -mass * GRAVITY_M_S2])
            tcp = self._model.fk(q, "flange") @ app.tool
            tool = self._model.fk(q, "tool")
            load_at = tool[:3, :3] @ np.asarray(self._model.payload_offset_m) + tool[:3, 3]
            moment = np.cross(r_base @ (load_at - tcp[:3, 3]), force)
            return force, moment
        return self.locked(read)


class LoopbackKstArm(KstArm):
    """A `KstArm` that owns its emulator, for the `sim-kst` rig: `connect()` starts the emulator's app (a free
    loopback port), `disconnect()` sends `end` and closes it, so a worker process has nothing else to tear down.

    A connect to an app that is hung (its client left without `end`, or the link was reset) or has ended restarts
    it first: what the operator does on the smartPAD (on a real cabinet nothing answers until then)."""

    def __init__(self, emulator: KstEmulator, **kwargs) -> None:
        super().__init__(emulator.host, 0, **kwargs)
        self.emulator = emulator
        self.restarts = 0

    def connect(self, timeout_s: float = 10.0) -> None:
        if not self.connected:
            if self.emulator.state == "closed":
                self.emulator.start()
            elif self.emulator.state in ("hung", "ended"):
                log.warning("%s: the emulated KST app is %s; restarting it (an operator would restart the app on "
                            "the smartPAD)", self.name, self.emulator.state)
                self.emulator.restart()
                self.restarts += 1
            self.port = self.emulator.address[1]
        super().connect(timeout_s)

    def disconnect(self) -> None:
        super().disconnect()
        self.emulator.close()

    def identity(self) -> dict:
        return {**super().identity(), "server": "kst-emulator (simulated arm)"}
