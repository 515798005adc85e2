"""A CANopen load-cell amplifier with four cells, through python-can, behind `drivers.base.LoadLogger`.

Frame layout (CiA 461-2 style: weight and status per cell in a TPDO; commands by SDO; 11-bit identifiers; N is the
amplifier's node id, 1..127; all integers little-endian):

| id           | direction      | content                                                                          |
|--------------|----------------|----------------------------------------------------------------------------------|
| 0x000        | host → all     | NMT [cmd, N]: 0x01 start (operational: TPDOs flow), 0x80 pre-operational (they stop) |
| 0x700 + N    | amp → host     | heartbeat [state]: 0x00 boot-up, 0x05 operational, 0x7F pre-operational           |
| 0x180 + N, 0x280 + N, 0x380 + N, 0x480 + N | amp → host | TPDO1..4 = cell 1..4, 8 bytes: int32 net weight in digits (bytes 0–3), status (4), sample counter (5, uint8, the same in the four TPDOs of one sample), 0 (6–7) |
| 0x600 + N    | host → amp     | SDO request, expedited: [cmd, index lo, index hi, sub, data 0–3]                  |
| 0x580 + N    | amp → host     | SDO response: 0x60 write done, 0x4F/0x4B/0x43 read with 1/2/4 bytes, 0x80 abort (code in data) |

Status bits: 0x01 OVERLOAD (cell above its range), 0x02 UNDERLOAD, 0x04 MOTION (not stable), 0x08 TARED (net ≠
gross), 0x10 SENSOR_ERROR (bridge or ADC fault: the value is not a measurement). One digit is `digit_kg`
(default 0.1 g). Objects: 0x2110:00 UNSIGNED32 sample period in µs (all four TPDOs each period); 0x2100:sub tare
(write UNSIGNED8 1; sub 0 = all cells, 1..4 = one cell: its current gross becomes its zero); 0x1018:04 serial
number (UNSIGNED32). Bus load: four 8-byte frames per sample, about 0.5 Mbit/s at 1 kHz — use a 1 Mbit/s bus for
1 kHz, or 500 kbit/s up to about 400 Hz.

What the driver reports: `volts` carries the amplifier's net signal in its own unit (digits × digit_kg, i.e. kg by
the amplifier's scaling), and the rig's calibration (default zero 0, span 1) maps it to kg. Samples are assembled
by counter from the four TPDOs; a counter that skips (a frame lost on the bus or in the host) is an OVERRUN, a cell
whose TPDO has not come for `max_missing` samples in a row is a STUCK_CHANNEL fault, a SENSOR_ERROR bit a
SENSOR_ERROR fault. Sample times: index × period from the sample counter, on the host's monotonic clock through an
anchor at the lowest latency seen (receive time − index × period), which moves by at most half a period per sample
so times always increase; the amplifier's clock drift against the host is not otherwise corrected.
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable

import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.types import Calibration, LoadSamples

NMT_ID, HEARTBEAT_BASE, SDO_TX_BASE, SDO_RX_BASE = 0x000, 0x700, 0x600, 0x580
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
NMT_START, NMT_PRE_OPERATIONAL = 0x01, 0x80
STATE_OPERATIONAL, STATE_PRE_OPERATIONAL = 0x05, 0x7F
OBJ_TARE, OBJ_PERIOD_US, OBJ_IDENTITY = 0x2100, 0x2110, 0x1018
OVERLOAD, UNDERLOAD, MOTION, TARED, SENSOR_ERROR = 0x01, 0x02, 0x04, 0x08, 0x10
MIN_PERIOD_US, MAX_PERIOD_US = 500, 1_000_000
BUFFER_SAMPLES = 120_000        # unread samples kept (2 min at 1 kHz); beyond that, the oldest are lost: OVERRUN
POLL_S = 0.002


def tpdo_data(digits: int, status: int, counter: int) -> bytes:
    """The 8 data bytes of one cell's TPDO: int32 weight in digits, status, sample counter, two zero bytes."""
    return struct.pack("<iBBH", int(digits), status & 0xFF, counter & 0xFF, 0)


def sdo_abort_code(data: bytes) -> int:
    return struct.unpack_from("<I", data, 4)[0]


class CanLoadLogger:
    """Four cells on a CANopen amplifier (drivers.base.LoadLogger); frame layout in the module docstring.

    `bus_factory(**kwargs)` makes the python-can bus (default `can.Bus`); the interface name, channel and bitrate
    come from the rig file and go to python-can only.
    """

    channels = 4

    def __init__(self, *, name: str = "logger", interface: str = "socketcan", channel: str = "can0",
                 bitrate: int | None = None, node_id: int = 0x10, digit_kg: float = 1e-4, safe_load_kg: float = 7.5,
                 sdo_timeout_s: float = 1.0, calibration: Calibration | None = None, max_missing: int = 10,
                 bus_factory: Callable[..., object] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {node_id}")
        self.name = name
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.node_id = node_id
        self.digit_kg = digit_kg
        self.safe_load_kg = safe_load_kg
        self.sdo_timeout_s = sdo_timeout_s
        self.max_missing = max_missing
        self._calibration = calibration or Calibration(zero_v=(0.0,) * 4, span_kg_per_v=(1.0,) * 4)
        self.bus_factory = bus_factory
        self.clock = clock
        self._bus = None
        self._notifier = None
        self._lock = threading.Lock()
        self._sdo_lock = threading.Lock()
        self._sdo_replies: queue.Queue = queue.Queue()
        self._heartbeat = threading.Event()
        self.state: int | None = None
        self.serial: int | None = None
        self.bad_frames = 0
        self._scanning = False
        self._period_s: float | None = None
        self._reset_assembly()

    # --- Connectable ---------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._bus is not None

    def connect(self, timeout_s: float = 10.0) -> None:
        """Open the bus, wait for the node's heartbeat, read its serial, put it in pre-operational (no TPDOs)."""
        if self._bus is not None:
            raise AlreadyConnected("connected already", device=self.name)
        import can

        ids = [HEARTBEAT_BASE, SDO_RX_BASE, *TPDO_BASES]
        kwargs = {"interface": self.interface, "channel": self.channel, "receive_own_messages": False,
                  "can_filters": [{"can_id": b + self.node_id, "can_mask": 0x7FF, "extended": False} for b in ids]}
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        try:
            bus = (self.bus_factory or can.Bus)(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise DeviceFault(f"cannot open CAN interface {self.interface!r} channel {self.channel!r}: {e}",
                              device=self.name, code="CAN_OPEN_FAILED", recoverable=False) from e
        self._heartbeat.clear()
        self._bus = bus
        self._notifier = can.Notifier(bus, [self._on_message], timeout=0.05)
        try:
            if not self._heartbeat.wait(timeout_s):
                raise DriverTimeout(f"no heartbeat from CAN node {self.node_id} (0x{HEARTBEAT_BASE + self.node_id:X})"
                                    f" within {timeout_s:g} s: wiring, node id or bitrate?", device=self.name,
                                    timeout_s=timeout_s)
            self.serial = self._sdo_read(OBJ_IDENTITY, 4)
            self._nmt(NMT_PRE_OPERATIONAL)
        except (DriverTimeout, DeviceFault):
            self._close()
            raise

    def disconnect(self) -> None:
        """Stop the TPDOs, stop the receive thread, shut the bus. Never raises."""
        if self._bus is not None:
            try:
                self._nmt(NMT_PRE_OPERATIONAL)
            except Exception:  # noqa: BLE001 - closing must not fail
                pass
        self._close()

    def identity(self) -> dict:
        return {"backend": "can", "model": "CANopen load-cell amplifier (4 cells)", "interface": self.interface,
                "channel": self.channel, "bitrate": self.bitrate, "node_id": self.node_id,
                "serial": None if self.serial is None else f"{self.serial:08X}", "digit_kg": self.digit_kg,
                "channels": self.channels, "rate_hz": None if self._period_s is None else 1.0 / self._period_s}

    # --- scan ----------------------------------------------------------------------------------------------------
    @property
    def rate_hz(self) -> float | None:
        return None if self._period_s is None else 1.0 / self._period_s

    def start_scan(self, rate_hz: float = 1000.0) -> float:
        """Set the sample period (0x2110, µs) and start the node (NMT operational); returns the actual rate, Hz."""
        self._require()
        if self._scanning:
            raise DeviceFault("a scan is already running", device=self.name, code="ALREADY_ACTIVE")
        period_us = round(1e6 / rate_hz) if rate_hz > 0 else 0
        if not MIN_PERIOD_US <= period_us <= MAX_PERIOD_US:
            lo, hi = 1e6 / MAX_PERIOD_US, 1e6 / MIN_PERIOD_US
            raise LimitViolation(f"scan rate {rate_hz} Hz outside {lo:g}..{hi:g} Hz", device=self.name,
                                 what="rate_hz", limit=(lo, hi), value=rate_hz)
        self._sdo_write(OBJ_PERIOD_US, 0, period_us, 4)
        with self._lock:
            self._reset_assembly()
            self._period_s = period_us * 1e-6
            self._scanning = True
        self._nmt(NMT_START)
        return 1.0 / self._period_s

    def stop_scan(self) -> None:
        """Stop the TPDOs (NMT pre-operational); samples received before stay readable."""
        self._require()
        self._nmt(NMT_PRE_OPERATIONAL)
        with self._lock:
            self._scanning = False

    def stop(self) -> None:
        """Stop acquisition at once; never raises."""
        try:
            if self._bus is not None:
                self._nmt(NMT_PRE_OPERATIONAL)
        except Exception:  # noqa: BLE001 - a stop must not fail
            pass
        self._scanning = False

    def tare(self, cell: int | None = None, timeout_s: float | None = None) -> None:
        """Zero one cell (1..4) or all of them in the amplifier (0x2100): its current gross becomes its zero."""
        self._require()
        if cell is not None and not 1 <= cell <= self.channels:
            raise ValueError(f"cell must be 1..{self.channels}, got {cell}")
        self._sdo_write(OBJ_TARE, cell or 0, 1, 1, timeout_s)

    def read(self, timeout_s: float = 2.0) -> LoadSamples:
        """Every sample assembled since the last read; while scanning, waits up to `timeout_s` for the first."""
        self._require()
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                fault, self._fault = self._fault, None
                if fault is not None:
                    self._samples.clear()
                    raise fault
                if self._samples or not self._scanning or self._period_s is None:
                    rows = list(self._samples)
                    self._samples.clear()
                    break
            if time.monotonic() >= deadline:
                raise DriverTimeout(f"no samples within {timeout_s:g} s", device=self.name, timeout_s=timeout_s)
            time.sleep(POLL_S)
        if self._period_s is None:
            raise DeviceFault("no scan has been started", device=self.name, code="NO_SCAN")
        if not rows:
            empty = np.zeros((0, self.channels))
            return LoadSamples(np.zeros(0), empty, empty.copy(), np.zeros((0, self.channels), dtype=bool))
        times = np.array([r[0] for r in rows], dtype=float)
        digits = np.array([r[1] for r in rows], dtype=float)
        status = np.array([r[2] for r in rows], dtype=np.uint8)
        signal = digits * self.digit_kg
        kg = self._calibration.to_kg(signal)
        overload = (status & (OVERLOAD | UNDERLOAD)).astype(bool) | (kg > self.safe_load_kg)
        return LoadSamples(times, signal, kg, overload)

    # --- receive thread ------------------------------------------------------------------------------------------
    def _reset_assembly(self) -> None:
        self._pending: OrderedDict[int, dict[int, tuple[int, int]]] = OrderedDict()
        self._samples: deque = deque()
        self._missing = [0] * self.channels
        self._last_counter: int | None = None
        self._k = -1
        self._anchor = float("inf")
        self._fault: DeviceFault | None = None

    def _on_message(self, msg) -> None:
        """Runs in python-can's Notifier thread: sort frames; faults are raised by the next read()."""
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid == HEARTBEAT_BASE + self.node_id:
            if len(data) >= 1:
                self.state = data[0]
                self._heartbeat.set()
            return
        if cid == SDO_RX_BASE + self.node_id:
            self._sdo_replies.put(data)
            return
        cell = next((i + 1 for i, b in enumerate(TPDO_BASES) if cid == b + self.node_id), None)
        if cell is None:
            return
        if len(data) != 8:
            self.bad_frames += 1
            return
        digits, status, counter, _ = struct.unpack("<iBBH", data)
        now = self.clock()
        with self._lock:
            if not self._scanning:
                return
            entry = self._pending.setdefault(counter, {})
            entry[cell] = (digits, status)
            if len(entry) == self.channels:
                del self._pending[counter]
                self._emit(counter, entry, now)
            while len(self._pending) > 2:
                _, stale = self._pending.popitem(last=False)
                for c in range(1, self.channels + 1):
                    if c not in stale:
                        self._missing[c - 1] += 1
                        if self._missing[c - 1] >= self.max_missing and self._fault is None:
                            self._fault = DeviceFault(
                                f"cell {c} has sent no value for {self._missing[c - 1]} samples (TPDO 0x"
                                f"{TPDO_BASES[c - 1] + self.node_id:X} missing)", device=self.name,
                                code="STUCK_CHANNEL")

    def _emit(self, counter: int, entry: dict[int, tuple[int, int]], now: float) -> None:
        if self._last_counter is None:
            step = 1
        else:
            step = (counter - self._last_counter) % 256
        self._last_counter = counter
        self._missing = [0] * self.channels
        if step != 1 and self._fault is None:
            self._fault = DeviceFault.overrun(self.name)
        self._k += max(step, 1)
        statuses = [entry[c][1] for c in range(1, self.channels + 1)]
        bad = [c for c, s in enumerate(statuses, start=1) if s & SENSOR_ERROR]
        if bad and self._fault is None:
            self._fault = DeviceFault(f"cell(s) {bad} report a sensor error", device=self.name, code="SENSOR_ERROR")
        # The time base: anchor + k · period, the anchor moving down to the lowest latency seen, by at most half a
        # period per sample so that times keep increasing.
        earliest = now - self._k * self._period_s
        if self._anchor == float("inf"):
            self._anchor = earliest
        elif earliest < self._anchor:
            self._anchor = max(earliest, self._anchor - self._period_s / 2)
        if len(self._samples) >= BUFFER_SAMPLES:
            self._samples.popleft()
            if self._fault is None:
                self._fault = DeviceFault.overrun(self.name)
        self._samples.append((self._anchor + self._k * self._period_s,
                              [entry[c][0] for c in range(1, self.channels + 1)], statuses))

    # --- NMT and SDO ---------------------------------------------------------------------------------------------
    def _send(self, arbitration_id: int, data: bytes) -> None:
        import can

        bus = self._require()
        try:
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False), timeout=1.0)
        except can.CanError as e:
            raise DeviceFault(f"CAN send failed: {e}", device=self.name, code="CAN_SEND_FAILED") from e

    def _nmt(self, command: int) -> None:
        self._send(NMT_ID, bytes([command, self.node_id]))

    def _sdo(self, request: bytes, timeout_s: float | None) -> bytes:
        timeout = self.sdo_timeout_s if timeout_s is None else timeout_s
        index, sub = struct.unpack_from("<HB", request, 1)
        with self._sdo_lock:
            while not self._sdo_replies.empty():
                self._sdo_replies.get_nowait()
            self._send(SDO_TX_BASE + self.node_id, request)
            deadline = time.monotonic() + timeout
            while True:
                try:
                    reply = self._sdo_replies.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    raise DriverTimeout(f"no SDO reply for 0x{index:04X}:{sub:02X} within {timeout:g} s",
                                        device=self.name, timeout_s=timeout) from None
                if len(reply) != 8:
                    raise DeviceFault(f"malformed SDO reply {reply.hex()}", device=self.name, code="BAD_REPLY")
                if struct.unpack_from("<HB", reply, 1) != (index, sub):
                    continue  # an answer to an earlier, timed-out request
                if reply[0] == 0x80:
                    raise DeviceFault(f"SDO 0x{index:04X}:{sub:02X} aborted, code 0x{sdo_abort_code(reply):08X}",
                                      device=self.name, code="SDO_ABORT")
                return reply

    def _sdo_write(self, index: int, sub: int, value: int, size: int, timeout_s: float | None = None) -> None:
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        payload = int(value).to_bytes(size, "little").ljust(4, b"\0")
        reply = self._sdo(struct.pack("<BHB", cmd, index, sub) + payload, timeout_s)
        if reply[0] != 0x60:
            raise DeviceFault(f"unexpected SDO reply {reply.hex()}", device=self.name, code="BAD_REPLY")

    def _sdo_read(self, index: int, sub: int, timeout_s: float | None = None) -> int:
        reply = self._sdo(struct.pack("<BHB", 0x40, index, sub) + b"\0" * 4, timeout_s)
        sizes = {0x4F: 1, 0x4B: 2, 0x47: 3, 0x43: 4}
        if reply[0] not in sizes:
            raise DeviceFault(f"unexpected SDO reply {reply.hex()}", device=self.name, code="BAD_REPLY")
        return int.from_bytes(reply[4:4 + sizes[reply[0]]], "little")

    # --- calibration and helpers ---------------------------------------------------------------------------------
    @property
    def calibration(self) -> Calibration:
        return self._calibration

    def set_calibration(self, calibration: Calibration) -> None:
        self._calibration = calibration.checked(self.channels)

    def _require(self):
        if self._bus is None:
            raise NotConnected("not connected", device=self.name)
        return self._bus

    def _close(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier, self._bus = None, None
        self._scanning = False
        if notifier is not None:
            notifier.stop()
        if bus is not None:
            bus.shutdown()
