"""A simulated CANopen load-cell amplifier that speaks the frame layout of `drivers.loadlogger.can` on a python-can bus
(the in-process `virtual` interface by default), so the real CAN driver runs against it unchanged.

It sends a boot-up message and then a heartbeat (python-can's `send_periodic`), answers NMT and expedited SDO
(sample period 0x2110, tare 0x2100, serial 0x1018:04; anything else is aborted with the CANopen codes), and while
operational sends the four cell TPDOs every sample period from one thread, catching up in bursts when it wakes late
(the sample clock is exact; frames arrive in bursts). Loads are set per cell (`loads_kg`, gross kg) or come from
`source(t)`; each sample adds Gaussian noise of `noise_kg`. Faults for tests: `freeze(cell)` (the cell repeats its
value), `silence(cell)` (its TPDO stops), `lose(n)` (the next n samples are not sent), `sensor_error(cell)`.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.loadlogger.can import (HEARTBEAT_BASE, MAX_PERIOD_US, MIN_PERIOD_US, NMT_ID, NMT_PRE_OPERATIONAL,
                                    NMT_START, OBJ_IDENTITY, OBJ_PERIOD_US, OBJ_TARE, OVERLOAD, SDO_RX_BASE,
                                    SDO_TX_BASE, SENSOR_ERROR, STATE_OPERATIONAL, STATE_PRE_OPERATIONAL, TARED,
                                    TPDO_BASES, UNDERLOAD, tpdo_data)

ABORT_NO_OBJECT, ABORT_NO_SUB, ABORT_RANGE, ABORT_COMMAND = 0x06020000, 0x06090011, 0x06090030, 0x05040001
MAX_BURST = 200   # samples sent per wake-up at most


class SimCanAmplifier:
    """One amplifier node on a bus; `start()` it, `close()` it (joins its thread, shuts its bus)."""

    def __init__(self, *, interface: str = "virtual", channel: str = "pspd-can", node_id: int = 0x10,
                 loads_kg=(0.3, 0.3, 0.3, 0.3), source: Callable[[float], np.ndarray] | None = None,
                 noise_kg: float = 2e-4, digit_kg: float = 1e-4, range_kg: float = 7.5, heartbeat_s: float = 0.05,
                 serial: int = 0x5EED1234, seed: int = 0) -> None:
        self.interface, self.channel, self.node_id = interface, channel, node_id
        self.loads_kg = np.array(loads_kg, dtype=float)
        self.source = source
        self.noise_kg, self.digit_kg, self.range_kg = noise_kg, digit_kg, range_kg
        self.heartbeat_s = heartbeat_s
        self.serial = serial
        self.rng = np.random.default_rng(seed)
        self.tare_kg = np.zeros(4)
        self.period_us = 10_000
        self.state = STATE_PRE_OPERATIONAL
        self.frozen: dict[int, int] = {}
        self.silent: set[int] = set()
        self.errors: set[int] = set()
        self.to_lose = 0
        self.sent_samples = 0
        self._lock = threading.Lock()
        self._bus = None
        self._heartbeat = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = 0.0
        self._k = 0
        self._last_digits = np.zeros(4, dtype=np.int64)

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def start(self) -> "SimCanAmplifier":
        import can

        self._bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False)
        self._stop.clear()
        self._bus.send(self._msg(HEARTBEAT_BASE + self.node_id, bytes([0x00])))  # boot-up
        self._heartbeat = self._bus.send_periodic(self._msg(HEARTBEAT_BASE + self.node_id, bytes([self.state])),
                                                  self.heartbeat_s)
        self._thread = threading.Thread(target=self._run, name=f"can-amp-{self.node_id}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> "SimCanAmplifier":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- faults --------------------------------------------------------------------------------------------------
    def freeze(self, cell: int) -> None:
        """Cell `cell` (1..4) repeats its last value from now on (a stuck ADC)."""
        with self._lock:
            self.frozen[cell] = int(self._last_digits[cell - 1])

    def silence(self, cell: int) -> None:
        with self._lock:
            self.silent.add(cell)

    def lose(self, samples: int) -> None:
        with self._lock:
            self.to_lose += samples

    def sensor_error(self, cell: int) -> None:
        with self._lock:
            self.errors.add(cell)

    # --- the node ------------------------------------------------------------------------------------------------
    @staticmethod
    def _msg(arbitration_id: int, data: bytes):
        import can

        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)

    def _set_state(self, state: int) -> None:
        self.state = state
        if self._heartbeat is not None:
            self._heartbeat.modify_data(self._msg(HEARTBEAT_BASE + self.node_id, bytes([state])))

    def _gross(self, t: float) -> np.ndarray:
        base = self.source(t) if self.source is not None else self.loads_kg
        return np.asarray(base, dtype=float) + self.rng.normal(0.0, self.noise_kg, 4)

    def _run(self) -> None:
        while not self._stop.is_set():
            wait = 0.02
            if self.state == STATE_OPERATIONAL:
                period = self.period_us * 1e-6
                now = time.monotonic()
                burst = 0
                while self._t0 + self._k * period <= now and burst < MAX_BURST:
                    self._sample(self._t0 + self._k * period)
                    burst += 1
                wait = max(0.0, min(wait, self._t0 + self._k * period - time.monotonic()))
            msg = self._bus.recv(timeout=wait)
            if msg is not None:
                self._handle(msg)

    def _sample(self, t: float) -> None:
        with self._lock:
            counter = self._k & 0xFF
            self._k += 1
            if self.to_lose > 0:
                self.to_lose -= 1
                return
            gross = self._gross(t)
            digits = np.clip(np.round((gross - self.tare_kg) / self.digit_kg), -2**31, 2**31 - 1).astype(np.int64)
            for cell, value in self.frozen.items():
                digits[cell - 1] = value
            self._last_digits = digits
            frames = []
            for c in range(1, 5):
                if c in self.silent:
                    continue
                status = (OVERLOAD if gross[c - 1] > self.range_kg else 0) | \
                         (UNDERLOAD if gross[c - 1] < -0.1 * self.range_kg else 0) | \
                         (TARED if self.tare_kg[c - 1] != 0 else 0) | (SENSOR_ERROR if c in self.errors else 0)
                frames.append(self._msg(TPDO_BASES[c - 1] + self.node_id,
                                        tpdo_data(int(digits[c - 1]), status, counter)))
            self.sent_samples += 1
        for f in frames:
            self._bus.send(f)

    def _handle(self, msg) -> None:
        data = bytes(msg.data)
        if msg.arbitration_id == NMT_ID and len(data) == 2 and data[1] in (0, self.node_id):
            if data[0] == NMT_START and self.state != STATE_OPERATIONAL:
                self._t0, self._k = time.monotonic(), 0
                self._set_state(STATE_OPERATIONAL)
            elif data[0] in (NMT_PRE_OPERATIONAL, 0x02):
                self._set_state(STATE_PRE_OPERATIONAL)
        elif msg.arbitration_id == SDO_TX_BASE + self.node_id and len(data) == 8:
            self._bus.send(self._msg(SDO_RX_BASE + self.node_id, self._sdo(data)))

    def _sdo(self, req: bytes) -> bytes:
        cmd, index, sub = req[0], *struct.unpack_from("<HB", req, 1)
        head = struct.pack("<HB", index, sub)

        def abort(code: int) -> bytes:
            return bytes([0x80]) + head + struct.pack("<I", code)

        value = int.from_bytes(req[4:8], "little")
        if cmd == 0x40:
            if index == OBJ_IDENTITY:
                return bytes([0x43]) + head + struct.pack("<I", self.serial) if sub == 4 else abort(ABORT_NO_SUB)
            if index == OBJ_PERIOD_US and sub == 0:
                return bytes([0x43]) + head + struct.pack("<I", self.period_us)
            return abort(ABORT_NO_OBJECT)
        if cmd not in (0x2F, 0x2B, 0x23):
            return abort(ABORT_COMMAND)
        if index == OBJ_PERIOD_US:
            if sub != 0:
                return abort(ABORT_NO_SUB)
            if not MIN_PERIOD_US <= value <= MAX_PERIOD_US:
                return abort(ABORT_RANGE)
            self.period_us = value
        elif index == OBJ_TARE:
            if sub > 4:
                return abort(ABORT_NO_SUB)
            if value != 1:
                return abort(ABORT_RANGE)
            with self._lock:
                gross = self._gross(time.monotonic()) if self.source is not None else self.loads_kg
                cells = range(4) if sub == 0 else [sub - 1]
                for c in cells:
                    self.tare_kg[c] = gross[c]
        else:
            return abort(ABORT_NO_OBJECT)
        return bytes([0x60]) + head + b"\0\0\0\0"
