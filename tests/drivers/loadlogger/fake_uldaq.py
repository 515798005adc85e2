"""A stand-in for the `uldaq` module's surface that the USB-1608FS-Plus driver uses, and nothing more: inventory,
DaqDevice, the AI subsystem's continuous scan into a ctypes buffer, scan status, and ULException with the enum
values of uldaq's ul_enums. Enough behaviour to test the driver at this boundary (uldaq's checks of range, mode,
channel order and rate; the circular buffer; OVERRUN once the scan has stopped).

The device produces scans when told (`advance(n)`) or, with `realtime=True`, at its rate on the monotonic clock.
Scan k of channel c reads `signal(k, c)` volts (default: 0.01·c + 1e-4·k, so each sample says where it came from).
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from enum import IntEnum, IntFlag


class InterfaceType(IntFlag):
    USB = 1
    BLUETOOTH = 2
    ETHERNET = 4
    ANY = 7


class AiInputMode(IntEnum):
    DIFFERENTIAL = 1
    SINGLE_ENDED = 2


class Range(IntEnum):
    BIP10VOLTS = 5
    BIP5VOLTS = 6
    BIP2PT5VOLTS = 8
    BIP2VOLTS = 9
    BIP1VOLTS = 11


class ScanOption(IntFlag):
    DEFAULTIO = 0
    SINGLEIO = 1
    BLOCKIO = 2
    BURSTIO = 4
    CONTINUOUS = 8
    EXTCLOCK = 16
    EXTTRIGGER = 32


class AInScanFlag(IntFlag):
    DEFAULT = 0
    NOSCALEDATA = 1
    NOCALIBRATEDATA = 2


class ScanStatus(IntEnum):
    IDLE = 0
    RUNNING = 1


class ULError(IntEnum):
    NO_ERROR = 0
    USB_DEV_NO_PERMISSION = 4
    BAD_RANGE = 13
    OVERRUN = 18
    BAD_RATE = 23
    DEV_NOT_CONNECTED = 38


class ULException(Exception):
    def __init__(self, error_code) -> None:
        self.error_code = ULError(error_code)
        self.error_message = self.error_code.name.replace("_", " ").lower()
        super().__init__(f"{self.error_code}: {self.error_message}")


@dataclass
class DaqDeviceDescriptor:
    product_name: str = "USB-1608FS-Plus"
    product_id: int = 0xEA
    unique_id: str = "01ABCDEF"
    dev_string: str = "USB-1608FS-Plus (01ABCDEF)"


@dataclass
class TransferStatus:
    current_scan_count: int = 0
    current_total_count: int = 0
    current_index: int = -1


def create_float_buffer(channel_count: int, samples_per_channel: int):
    return (ctypes.c_double * (channel_count * samples_per_channel))()


SUPPORTED_RANGES = {Range.BIP10VOLTS: 10.0, Range.BIP5VOLTS: 5.0, Range.BIP2VOLTS: 2.0, Range.BIP1VOLTS: 1.0}


class FakeAi:
    def __init__(self, board: "FakeBoard") -> None:
        self.board = board
        self.scan: dict | None = None
        self.overrun = False

    def a_in_scan(self, low, high, mode, rng, samples_per_channel, rate, options, flags, data) -> float:
        if rng not in SUPPORTED_RANGES:
            raise ULException(ULError.BAD_RANGE)
        if mode != AiInputMode.SINGLE_ENDED or not 0 <= low <= high <= 7:
            raise ULException(ULError.BAD_RANGE)
        n = high - low + 1
        if not 40e6 / 2**32 <= rate <= min(100_000, 400_000 / n):
            raise ULException(ULError.BAD_RATE)
        assert options & ScanOption.CONTINUOUS and len(data) >= n * samples_per_channel
        divider = max(0, round(40e6 / rate) - 1)  # the 40 MHz pacer
        actual = 40e6 / (divider + 1)
        self.scan = {"low": low, "n": n, "slots": samples_per_channel, "rate": actual, "data": data,
                     "fs": SUPPORTED_RANGES[Range(rng)], "made": 0, "t0": time.monotonic()}
        self.overrun = False
        self.board.log.append(("a_in_scan", low, high, Range(rng).name, samples_per_channel, rate))
        return actual

    def _produce(self) -> None:
        s = self.scan
        target = s["made"] + self.board.pending
        self.board.pending = 0
        if self.board.realtime:
            target = max(target, int((time.monotonic() - s["t0"]) * s["rate"]))
        for k in range(s["made"], target):
            base = (k % s["slots"]) * s["n"]
            for c in range(s["n"]):
                v = self.board.signal(k, s["low"] + c)
                s["data"][base + c] = max(-s["fs"], min(s["fs"], v))
        s["made"] = target

    def get_scan_status(self):
        if self.board.unplugged:
            raise ULException(ULError.DEV_NOT_CONNECTED)
        if self.overrun:
            raise ULException(ULError.OVERRUN)
        if self.scan is None:
            return ScanStatus.IDLE, TransferStatus()
        self._produce()
        made = self.scan["made"]
        index = ((made - 1) % self.scan["slots"]) * self.scan["n"] if made else -1
        return ScanStatus.RUNNING, TransferStatus(made, made * self.scan["n"], index)

    def scan_stop(self) -> None:
        self.scan = None
        self.board.log.append(("scan_stop",))


class FakeInfo:
    def has_ai_device(self) -> bool:
        return True


class FakeDaqDevice:
    def __init__(self, board: "FakeBoard") -> None:
        self.board = board
        self.is_open = False

    def connect(self) -> None:
        if self.board.no_permission:
            raise ULException(ULError.USB_DEV_NO_PERMISSION)
        self.is_open = True
        self.board.open_devices += 1

    def get_info(self) -> FakeInfo:
        return FakeInfo()

    def get_ai_device(self) -> FakeAi:
        return self.board.ai

    def disconnect(self) -> None:
        if self.is_open:
            self.is_open = False
            self.board.open_devices -= 1

    def release(self) -> None:
        self.board.log.append(("release",))


class FakeBoard:
    """The one attached device the fake module reports (plus `others` descriptors, e.g. other MCC products)."""

    def __init__(self, realtime: bool = False, signal=None, descriptor: DaqDeviceDescriptor | None = None,
                 others: tuple[DaqDeviceDescriptor, ...] = ()) -> None:
        self.realtime = realtime
        self.signal = signal or (lambda k, c: 0.01 * c + 1e-4 * k)
        self.descriptor = descriptor or DaqDeviceDescriptor()
        self.others = others
        self.pending = 0
        self.no_permission = False
        self.unplugged = False
        self.open_devices = 0
        self.log: list[tuple] = []
        self.ai = FakeAi(self)

    def advance(self, scans: int) -> None:
        """The device takes this many more scans (written into the buffer at the next status call)."""
        self.pending += scans

    def inject_overrun(self) -> None:
        """The FIFO overflowed: the scan stops and the next status call raises OVERRUN."""
        self.ai.scan = None
        self.ai.overrun = True


class FakeUldaq:
    """The module surface: pass an instance as `UldaqLogger(api=...)`."""

    InterfaceType = InterfaceType
    AiInputMode = AiInputMode
    Range = Range
    ScanOption = ScanOption
    AInScanFlag = AInScanFlag
    ScanStatus = ScanStatus
    ULError = ULError
    ULException = ULException
    create_float_buffer = staticmethod(create_float_buffer)

    def __init__(self, board: FakeBoard | None = None, attached: bool = True) -> None:
        self.board = board or FakeBoard()
        self.attached = attached

    def get_daq_device_inventory(self, interface_type):
        assert interface_type & InterfaceType.USB
        return [*self.board.others, *([self.board.descriptor] if self.attached else [])]

    def DaqDevice(self, descriptor) -> FakeDaqDevice:  # noqa: N802 - uldaq's class name
        if descriptor is not self.board.descriptor:
            raise ULException(ULError.DEV_NOT_CONNECTED)
        return FakeDaqDevice(self.board)


def volts(k: int, c: int) -> float:
    """The default signal, for checks."""
    return 0.01 * c + 1e-4 * k
