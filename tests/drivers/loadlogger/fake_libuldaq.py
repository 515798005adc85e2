"""libuldaq, MCC's C library, replaced at its ctypes boundary, so that tests run the USB-1608FS-Plus driver through
MCC's real `uldaq` Python package (PyPI 1.2.3) and only the C library below it is a stand-in.

Where the boundary is: `uldaq/ul_c_interface.py:21-24` loads the library once, when the package is imported
(`lib = CDLL(find_library('uldaq') or 'libuldaq.so')`), then sets each function's `argtypes`; every other module
does `from .ul_c_interface import lib`, calls `lib.ulXxx(...)` and raises `ULException(err)` on a non-zero result.
`uldaq_over(lib)` imports a fresh copy of the package while `ctypes.CDLL` answers a `FakeLibUldaq` for that one
library, so every line above the C calls is MCC's. Each call goes through a real ctypes prototype built from the
package's own `argtypes` and the default `c_int` result (the package sets no `restype`), so arguments are converted
as they would be for the C library: a float where `c_int` is declared raises `ctypes.ArgumentError`, a buffer
arrives as `double*`, a descriptor by value.

Behaviour follows libuldaq's sources (github.com/mccdaq/uldaq, commit 1d84041 = v1.2.1; paths under src/), cited at
each place. Only what this project's driver reaches is modelled; any other C function, option or flag fails the
test loudly (`NotModelled`) rather than answering something libuldaq might not.

The device (`Usb1608fsPlus`) is a pacer in host time (`clock`, default `time.monotonic`): scan k of a running scan
is taken at t0 + (k + 1) / actual rate (an assumption: the sources do not say when the first conversion happens) and
reaches the host buffer in whole USB transfers, as libuldaq's transfer thread delivers it; here the delivery is
worked out whenever the driver asks for the scan status. The analog input
is four load cells with noise (`LoadCells`), quantised by a 16-bit ADC into raw codes 0…65535, which the scan's flags
turn into what libuldaq writes (AiUsbBase.cpp:246-268, AiDevice.cpp:353-401): volts with the per-channel factory
calibration (no flag), fractional calibrated counts (NOSCALEDATA), uncalibrated volts (NOCALIBRATEDATA), or the raw
codes themselves (both). The factory coefficients sit in the device's calibration EEPROM, which libuldaq loads at
connect and `ulMemRead` reads (region MR_CAL). Faults to inject: `unplug()`/`plug()`, `inject_overrun()`,
`permission = False`, `claimed_elsewhere = True`, an erased calibration EEPROM; several devices, and other MCC
products in the inventory.
"""

from __future__ import annotations

import ctypes
import importlib
import math
import os
import sys
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from enum import IntEnum

import numpy as np


class NotModelled(AssertionError):
    """The driver reached a libuldaq function, option or flag this stand-in does not model."""


class UlError(IntEnum):
    """libuldaq's error codes (src/uldaq.h:95-420, enum UlError)."""

    NO_ERROR = 0
    UNHANDLED_EXCEPTION = 1
    BAD_DEV_HANDLE = 2
    BAD_DEV_TYPE = 3
    USB_DEV_NO_PERMISSION = 4
    USB_INTERFACE_CLAIMED = 5
    DEV_NOT_FOUND = 6
    DEV_NOT_CONNECTED = 7
    DEAD_DEV = 8
    BAD_BUFFER_SIZE = 9
    BAD_BUFFER = 10
    BAD_MEM_TYPE = 11
    BAD_MEM_REGION = 12
    BAD_RANGE = 13
    BAD_AI_CHAN = 14
    BAD_INPUT_MODE = 15
    ALREADY_ACTIVE = 16
    OVERRUN = 18
    BAD_OPTION = 21
    BAD_RATE = 22
    BAD_BURSTIO_COUNT = 23
    BAD_INFO_ITEM = 32
    BAD_FLAG = 33
    BAD_SAMPLE_COUNT = 34
    BAD_ARG = 45
    NO_CONNECTION_ESTABLISHED = 73
    BAD_MEM_ADDRESS = 78
    MEM_ACCESS_DENIED = 79


# What ulGetErrMsg copies out for these codes (src/utility/ErrorMap.cpp:15-88; others "Error has no text", :131-142).
MESSAGES = {
    0: "No error has occurred", 1: "Unhandled internal exception", 2: "Invalid device handle",
    3: "This function cannot be used with this device", 4: "Insufficient permission to access this device",
    5: "USB interface is already claimed", 6: "Device not found", 7: "Device not connected or connection lost",
    8: "Device no longer responding", 9: "Buffer too small for operation", 10: "Invalid buffer",
    11: "Invalid memory type", 12: "Invalid memory region",
    13: "Invalid range", 14: "Invalid analog input channel specified", 15: "Invalid input mode specified",
    16: "A background process is already in progress",
    18: "FIFO overrun, data was not transferred from device fast enough", 21: "Invalid option specified",
    22: "Invalid sampling rate specified", 23: "Sample count cannot be greater than FIFO size for BURSTIO scans",
    32: "Invalid info item specified", 33: "Invalid flag specified", 34: "Invalid sample count specified",
    45: "Invalid argument", 73: "No connection established", 78: "Invalid memory address",
    79: "Memory access denied",
}

# src/uldaq.h enum values
USB_IFC = 1                                        # :21 DaqDeviceInterface
AI_SINGLE_ENDED = 2                                # :435 AiInputMode
SS_IDLE, SS_RUNNING = 0, 1                         # :1094-1097 ScanStatus
SO_SINGLEIO, SO_BLOCKIO, SO_BURSTIO, SO_CONTINUOUS = 1, 2, 4, 8     # :1113-1141 ScanOption
SO_EXTCLOCK, SO_EXTTRIGGER, SO_PACEROUT = 16, 32, 256
AINSCAN_FF_NOSCALEDATA, AINSCAN_FF_NOCALIBRATEDATA = 1, 2          # :1155-1161
HAS_AI, HAS_AO, HAS_DIO, HAS_CTR, HAS_TMR, HAS_DAQI, HAS_DAQO = range(1, 8)   # :1808-1826 DevInfoItem
MR_CAL, MR_USER = 1, 2                                             # :1754-1768 MemRegion

USB_1608FS_PLUS = 0xEA                             # src/DaqDeviceId.h:58
PRODUCT_NAME = "USB-1608FS-Plus"                   # src/DaqDeviceManager.cpp:35
NO_PERMISSION = "NO PERMISSION"                    # src/usb/UsbDaqDevice.h:25
CLOCK_HZ = 40e6                                    # src/usb/Usb1608fsPlus.cpp:23
UINT_MAX = 2**32 - 1
NUM_CHANS = 8                                      # AiUsb1608fsPlus.cpp:22-23 (single-ended only, :36)
MAX_RATE, MAX_THROUGHPUT = 100_000.0, 400_000.0    # AiUsb1608fsPlus.cpp:29-30
MAX_BURST_RATE, MAX_BURST_THROUGHPUT = 100_000.0, 800_000.0        # :32-33
FIFO_SAMPLES = 64 * 1024 // 2                      # AiUsb1608fsPlus.h:53 FIFO_SIZE bytes / sample size 2 (:41)
SUPPORTED_OPTIONS = (SO_CONTINUOUS | SO_EXTTRIGGER | SO_EXTCLOCK | SO_SINGLEIO | SO_BLOCKIO | SO_BURSTIO
                     | SO_PACEROUT)                # AiUsb1608fsPlus.cpp:18 (DEFAULTIO is 0)
SUPPORTED_FLAGS = AINSCAN_FF_NOSCALEDATA | AINSCAN_FF_NOCALIBRATEDATA                 # AiUsb1608fsPlus.cpp:16
# Range code -> (full scale V, calibration gain index): ranges AiUsb1608fsPlus.cpp:301-307, gain index :251-275,
# scale/offset src/utility/EuScale.cpp:25-56 (span 2·FS, offset −FS); uldaq.h:530-548 for the codes.
RANGES = {5: (10.0, 0), 6: (5.0, 1), 9: (2.0, 3), 11: (1.0, 5)}
# The memory regions Usb1608fs_Plus declares (Usb1608fsPlus.cpp:38-39): region -> (start, size, readable).
MEM_REGIONS = {MR_CAL: (0, 768, True), MR_USER: (0, 256, True)}
CAL_COEF_COUNT = 64                                # AiUsb1608fsPlus.cpp:38-40: 64 coefficients from address 0 of MR_CAL
CAL_DATE_ADDR = 0x200                              # :39
MAX_CMD_READ_TRANSFER = 256                        # src/usb/UsbDaqDevice.h:35
RESOLUTION = 16                                    # AiUsb1608fsPlus.cpp:26; raw samples are 2-byte words (:41)
STAGE_RATE_S = 0.010                               # src/usb/UsbScanTransferIn.cpp:15
MAX_STAGE_BYTES = 16384                            # src/usb/UsbScanTransferIn.h:82


class ManualClock:
    """A host clock the test moves by hand, so the pacer produces exactly the scans a test asks for."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class ScriptedClock:
    """Answers the given times one call after another, then the last one for ever (the device reads its clock once
    per ulAInScan and once per ulAInScanStatus)."""

    def __init__(self, times: Sequence[float]) -> None:
        self.times = list(times)
        self.calls = 0

    def __call__(self) -> float:
        t = self.times[min(self.calls, len(self.times) - 1)]
        self.calls += 1
        return t


class LoadCells:
    """Four strain-gauge cells through a bridge amplifier on CH0..CH3 (`wiring`), the volts the ADC sees.

    Default figures from /work/shared/reference/usb-1608fs-plus.md §3: gain 300 puts a 5 kg cell's rated load at 6 V
    on the ±10 V range (1.2 V/kg), a null offset of a few tens of mV, about 1 LSB (0.3 mV) of noise (an assumption
    there). `kg` is four loads, or a callable of the sample times giving an (n, 4) array. Unwired channels read noise.
    """

    def __init__(self, kg: Sequence[float] | Callable[[np.ndarray], np.ndarray] = (0.5, 0.5, 0.5, 0.5), *,
                 zero_v: Sequence[float] = (0.012, -0.020, 0.006, 0.015), v_per_kg: float = 1.2,
                 noise_v: float = 3e-4, wiring: Sequence[int] = (0, 1, 2, 3), seed: int = 0) -> None:
        self.kg, self.zero_v, self.v_per_kg, self.noise_v = kg, tuple(zero_v), v_per_kg, noise_v
        self.wiring = tuple(wiring)
        self.rng = np.random.default_rng(seed)

    def volts(self, t: np.ndarray, channels: Sequence[int]) -> np.ndarray:
        kg = self.kg(t) if callable(self.kg) else np.broadcast_to(np.asarray(self.kg, float), (len(t), 4))
        out = self.rng.normal(0.0, self.noise_v, (len(t), len(channels))) if self.noise_v else np.zeros((len(t),
                                                                                                        len(channels)))
        for cell, ch in enumerate(self.wiring):
            if ch in channels:
                out[:, list(channels).index(ch)] += self.zero_v[cell] + self.v_per_kg * kg[:, cell]
        return out


class Usb1608fsPlus:
    """One USB-1608FS-Plus on the bus: serial, analog input, calibration EEPROM, and what can go wrong with it."""

    def __init__(self, serial: str = "01ABCDEF", *, cells: LoadCells | None = None,
                 clock: Callable[[], float] = time.monotonic, seed: int = 0, packet_bytes: int = 64) -> None:
        self.serial = serial
        self.cells = cells or LoadCells(seed=seed)
        self.clock = clock
        # The bulk IN endpoint's max packet size: 64 bytes on this full-speed device (DAQFlex reference p.30). libuldaq
        # sizes its transfers in multiples of it (AiUsbBase.cpp:157-187), so with four channels every transfer holds
        # whole scans; a smaller value exists only to exercise a driver's sample arithmetic with partial scans.
        self.packet_bytes = packet_bytes
        self.plugged = True
        self.permission = True           # False: no udev rule, libusb_open fails with LIBUSB_ERROR_ACCESS
        self.claimed_elsewhere = False   # another process holds the interface
        self.generation = 0              # bumped at each unplug: an open libusb handle from before is dead
        self.unplugged_at: dict[int, float] = {}
        self.overrun_at: float | None = None
        # The calibration region of the EEPROM (MR_CAL, 768 bytes, Usb1608fsPlus.cpp:38): the factory calibration,
        # (slope, offset in counts) per gain index × channel, as 64 pairs of little-endian float32 from address 0
        # (AiUsbBase.cpp:118-147, AiUsb1608fsPlus.cpp:38-40; index 8·gain + channel, :273). The calibration date at
        # 0x200 (:39, read by AiUsbBase.cpp:348-376) is left zero here: nothing reads it.
        rng = np.random.default_rng(zlib.crc32(serial.encode()))
        coefs = np.column_stack([1.0 + rng.normal(0, 2e-4, CAL_COEF_COUNT), rng.normal(0, 3.0, CAL_COEF_COUNT)])
        self.cal_memory = bytearray(MEM_REGIONS[MR_CAL][1])
        self.cal_memory[:8 * CAL_COEF_COUNT] = coefs.astype("<f4").tobytes()

    @property
    def cal(self) -> np.ndarray:
        """(64, 2) slope and offset as libuldaq holds them: the EEPROM's float32 as double (AiUsbBase.cpp:144-145,
        CalCoef of doubles in ul_internal.h:85-89)."""
        coefs = np.frombuffer(bytes(self.cal_memory[:8 * CAL_COEF_COUNT]), "<f4")
        return coefs.reshape(CAL_COEF_COUNT, 2).astype(float)

    def unplug(self) -> None:
        """Pull the cable: libusb reports NO_DEVICE on every transfer from now on, for every handle opened before."""
        self.plugged = False
        self.unplugged_at[self.generation] = self.clock()
        self.generation += 1

    def plug(self) -> None:
        self.plugged = True

    def inject_overrun(self) -> None:
        """The on-board FIFO overflows now (the host stopped draining it): the device's status shows the overrun bit."""
        self.overrun_at = self.clock()


class _Scan:
    """libuldaq's state for one analog-input scan: IoDevice's mScanInfo (IoDevice.cpp:67-99) and the transfer state."""

    def __init__(self, dev: "_DaqDevice", phys: Usb1608fsPlus, low: int, high: int, rng: int, spc: int,
                 rate: float, options: int, flags: int, stage_samples: int, data) -> None:
        self.phys, self.low, self.high, self.range, self.spc = phys, low, high, rng, spc
        self.nch = high - low + 1
        self.size = self.nch * spc                                  # dataBufferSize (IoDevice.cpp:89)
        self.rate, self.options, self.flags, self.stage = rate, options, flags, stage_samples  # flags: :82
        self.recycle = bool(options & SO_CONTINUOUS)                # IoDevice.cpp:85
        self.view = np.ctypeslib.as_array(data, shape=(self.size,))  # the caller's double[]: libuldaq writes there
        self.generation = dev.link_generation
        self.t0 = phys.clock()
        self.total = 0                                              # totalSampleTransferred
        self._codes = np.zeros((64, self.nch), np.uint16)           # every scan's raw codes so far (the oracle)
        self._n = 0
        self.end_t: float | None = None
        full_scale, gain = RANGES[rng]
        idx = NUM_CHANS * gain + np.arange(low, high + 1)           # getCalCoefIndex (AiUsb1608fsPlus.cpp:251-275)
        self.fs, self.cal = full_scale, dev.cal_coefs[idx]          # the coefficients loaded at connect

    @property
    def codes(self) -> np.ndarray:
        """(scans, channels) uint16: the raw codes the device has sent, or will send, for each scan so far."""
        return self._codes[:self._n]

    @property
    def volts(self) -> np.ndarray:
        """(scans, channels): what a scaled scan (flags DEFAULT) gives for these codes, whatever this scan's flags."""
        return self.convert(self.codes, 0)

    @property
    def data(self) -> np.ndarray:
        """(scans, channels): what libuldaq writes into the buffer for these codes under this scan's flags."""
        return self.convert(self.codes, self.flags)

    def coefficients(self, flags: int) -> tuple[np.ndarray, np.ndarray]:
        """Per channel, the (slope, offset) libuldaq applies to a raw code under `flags`: AiDevice::getCalCoef
        (AiDevice.cpp:353-401) with lsb = span / 2^16 (:368) and the range's span 2·FS and offset −FS
        (EuScale.cpp:25-56, via DaqDevice::getEuScaling, :364)."""
        span, eu_offset = 2 * self.fs, -(2 * self.fs / 2.0)
        lsb = span / 2.0**RESOLUTION
        cal_slope, cal_offset = self.cal[:, 0], self.cal[:, 1]
        ones = np.ones(self.nch)
        if not flags & AINSCAN_FF_NOSCALEDATA:
            if flags & AINSCAN_FF_NOCALIBRATEDATA:
                return lsb * ones, eu_offset * ones                         # :372-376
            return cal_slope * lsb, cal_offset * lsb + eu_offset            # :379-380
        if flags & AINSCAN_FF_NOCALIBRATEDATA:
            return ones, 0.0 * ones                                         # :385-389
        return cal_slope, cal_offset                                        # :392-393: calibrated counts

    def convert(self, codes: np.ndarray, flags: int) -> np.ndarray:
        """What AiUsbBase::processScanData16 (AiUsbBase.cpp:233-290) writes for raw `codes` (n, channels): the raw
        code itself when both NOSCALEDATA and NOCALIBRATEDATA are set (:250-251), else slope·raw + offset with the
        coefficients for `flags` (:254), neither rounded nor clipped (the clip is commented out, :256-265, so with
        NOSCALEDATA alone the buffer holds fractional calibrated counts, also below 0 or above 65535); then the
        channel's custom scale, slope 1 and offset 0 unless set (:268, AiDevice.cpp:478-488)."""
        raw = np.asarray(codes, dtype=float)
        if flags & AINSCAN_FF_NOSCALEDATA and flags & AINSCAN_FF_NOCALIBRATEDATA:
            data = raw
        else:
            slope, offset = self.coefficients(flags)
            data = slope * raw + offset
        return 1.0 * data + 0.0

    def _make(self, n: int) -> None:
        """Scans [made so far, n): the cells' volts through the ADC, as the raw codes the device sends."""
        k = np.arange(self._n, n)
        if not len(k):
            return
        analog = self.phys.cells.volts(self.t0 + (k + 1) / self.rate, range(self.low, self.high + 1))
        # The raw code the device sends is the ideal one bent by its own gain and offset error, which the factory
        # coefficients undo (volts = slope·raw·lsb + offset·lsb − FS, AiDevice.cpp:379-380); the raw code is a 16-bit
        # word, 0…65535 (AiUsbBase.cpp:239, 248), so the ADC clips there.
        lsb = 2 * self.fs / 2.0**RESOLUTION
        slope, offset = self.cal[:, 0], self.cal[:, 1]
        raw = np.clip(np.rint(((analog + self.fs) / lsb - offset) / slope), 0, 2**RESOLUTION - 1)
        if n > len(self._codes):
            grown = np.zeros((max(n, 2 * len(self._codes)), self.nch), np.uint16)
            grown[:self._n] = self._codes[:self._n]
            self._codes = grown
        self._codes[self._n:n] = raw
        self._n = n

    def advance(self, now: float) -> None:
        """Deliver what the device has sent by `now` (or by the scan's end) into the buffer, in whole transfers."""
        t = now if self.end_t is None else min(now, self.end_t)
        produced = max(0, math.floor((t - self.t0) * self.rate)) * self.nch
        target = produced // self.stage * self.stage              # whole transfers (UsbScanTransferIn.cpp:150-170)
        if not self.recycle and produced >= self.size:
            target = self.size                                    # a finite scan's last transfer may be short
        if target <= self.total:
            return
        last = -(-target // self.nch)
        self._make(last)
        first = self.total // self.nch
        # Sample s is channel s mod nch: libuldaq steps its coefficient index with each sample (AiUsbBase.cpp:271,
        # 286-287).
        written = self.convert(self._codes[first:last], self.flags).ravel()
        s = np.arange(self.total, target)
        self.view[s % self.size] = written[s - first * self.nch]  # circular when recycling (AiUsbBase.cpp:276-284)
        self.total = target


class _DaqDevice:
    """libuldaq's DaqDevice object for one descriptor (Usb1608fs_Plus: AI, DIO and counter, Usb1608fsPlus.cpp:25-27)."""

    def __init__(self, handle: int, descriptor, has_ai: bool) -> None:
        self.handle, self.descriptor, self.has_ai = handle, descriptor, has_ai
        self.connected = False                    # mConnected
        self.link: Usb1608fsPlus | None = None    # the device behind the open libusb handle
        self.link_generation = -1
        self.state = SS_IDLE                      # mScanState
        self.scan: _Scan | None = None            # mScanInfo of the last scan
        self.xfer_error = 0                       # UsbScanTransferIn::mXferError
        self.state_thread = False                 # the transfer-state thread of the last scan, not yet joined
        self.cal_coefs = np.zeros((0, 2))         # AiUsbBase's mCalCoefs: loaded from the EEPROM at connect

    def link_ok(self) -> bool:
        return self.link is not None and self.link.plugged and self.link.generation == self.link_generation

    def control(self) -> int:
        """A control transfer's result (UsbDaqDevice::send, UsbDaqDevice.cpp:411-449)."""
        if not self.connected:
            return UlError.NO_CONNECTION_ESTABLISHED
        if not self.link_ok():
            return UlError.DEV_NOT_CONNECTED      # LIBUSB_ERROR_NO_DEVICE (:431-432)
        return 0

    def stop_background(self) -> int:
        """AiUsbBase::stopBackground (AiUsbBase.cpp:53-87): send the stop command, cancel the transfers, join the
        transfer-state thread, go idle, and only then report the command's error."""
        err = self.control()
        self.state_thread = False
        self.state = SS_IDLE
        return err

    def disconnect(self) -> None:
        """UsbDaqDevice::disconnect (UsbDaqDevice.cpp:204-214): a running scan is stopped, errors swallowed
        (IoDevice.cpp:34-45), then the libusb handle is closed; nothing here can fail."""
        if self.connected:
            if self.state == SS_RUNNING:
                self.stop_background()
            self.link, self.connected = None, False


class _CFunction:
    """One symbol of the library: takes the package's `argtypes`, and calls through a real ctypes prototype."""

    def __init__(self, lib: "FakeLibUldaq", name: str) -> None:
        self.__name__ = name
        self._lib = lib
        self.argtypes = None
        self.restype = ctypes.c_int
        self._caught: list[BaseException] = []
        self._thunk = None
        self._thunk_types = None

    def _prototype(self):
        """The C function pointer for the current prototype, made once (a CDLL's function object is one, too)."""
        types = (self.restype, tuple(self.argtypes))
        if self._thunk_types != types:
            impl = getattr(self._lib, "_" + self.__name__)

            def body(*c_args):
                try:
                    return int(impl(*c_args))
                except BaseException as e:  # noqa: BLE001 - re-raised by __call__, outside the C frame
                    self._caught.append(e)
                    return UlError.UNHANDLED_EXCEPTION

            self._thunk, self._thunk_types = ctypes.CFUNCTYPE(self.restype, *self.argtypes)(body), types
        return self._thunk

    def __call__(self, *args):
        if getattr(self._lib, "_" + self.__name__, None) is None or self.argtypes is None:
            raise NotModelled(f"libuldaq stand-in: {self.__name__} is not modelled")
        mark = len(self._caught)
        result = self._prototype()(*args)
        if len(self._caught) > mark:
            error = self._caught[mark]
            del self._caught[mark:]
            raise error
        self._lib.calls.append(self.__name__)
        if self._lib.interrupt_after == self.__name__:
            self._lib.interrupt_after = None
            raise KeyboardInterrupt  # Ctrl+C during the C call surfaces once Python runs again
        return result


class FakeLibUldaq:
    """What `CDLL('libuldaq.so')` returns here: the C functions the driver reaches, over simulated devices.

    `devices` are the USB-1608FS-Plus on the bus, in bus order; `others` are (product name, product id, serial) of
    other MCC products, listed in the inventory only. `calls` records every C call in order. `has_ai = False` makes
    ulDevGetInfo deny an analog-input subsystem (no USB-1608FS-Plus does: only to test a driver's check);
    `create_fails = True` makes ulCreateDaqDevice return 0, its answer to any exception inside (ulc.cpp:85-111).
    `interrupt_after = "ulXxx"` raises KeyboardInterrupt once that call has returned, as a Ctrl+C that arrived
    during the C call does (ctypes cannot interrupt C code; the signal is handled at the next Python instruction).
    """

    def __init__(self, devices: Sequence[Usb1608fsPlus] | None = None,
                 others: Sequence[tuple[str, int, str]] = ()) -> None:
        self.devices = list(devices) if devices is not None else [Usb1608fsPlus()]
        self.others = list(others)
        self.calls: list[str] = []
        self.has_ai = True
        self.create_fails = False
        self.interrupt_after: str | None = None
        self.created: dict[int, _DaqDevice] = {}  # DaqDeviceManager's mCreatedDevicesMap
        self._next_handle = 1                     # DaqDevice.cpp:27, 51-54

    def __getattr__(self, name: str) -> _CFunction:
        if not name.startswith("ul"):
            raise AttributeError(name)
        fn = _CFunction(self, name)
        setattr(self, name, fn)                   # a CDLL caches its function objects too
        return fn

    # --- for tests ---------------------------------------------------------------------------------------------------
    @property
    def device(self) -> Usb1608fsPlus:
        return self.devices[0]

    def open_handles(self) -> list[int]:
        """Handles created and not released: the driver must leave none behind."""
        return sorted(self.created)

    def connected_handles(self) -> list[int]:
        return sorted(h for h, d in self.created.items() if d.connected)

    def unjoined_transfer_threads(self) -> list[int]:
        """Handles whose last scan's transfer-state thread was never joined: only ulAInScanStop (or the next
        ulAInScan) joins it, also after the scan ended by itself (UsbScanTransferIn.cpp:380-423)."""
        return sorted(h for h, d in self.created.items() if d.state_thread)

    def last_scan(self) -> _Scan:
        scans = [d.scan for d in self.created.values() if d.scan is not None]
        assert scans, "no scan was started"
        return scans[-1]

    # --- discovery and connection ----------------------------------------------------------------------------------
    def _fill(self, desc, name: str, pid: int, serial: str) -> None:
        desc._product_name = name.encode()
        desc._product_id = pid
        desc._dev_interface = USB_IFC
        desc._dev_string = name.encode()
        desc._unique_id = serial.encode()

    def _ulGetDaqDeviceInventory(self, interfaces, descs, num):  # noqa: N802 - the C names
        """ulc.cpp:35-57: copy all if *num is large enough, else BAD_BUFFER_SIZE; *num = how many there are.
        A device this user may not open is listed with serial "NO PERMISSION" (UsbDaqDevice.cpp:539-565)."""
        found = []
        if interfaces & USB_IFC:
            found += [(PRODUCT_NAME, USB_1608FS_PLUS, d.serial if d.permission else NO_PERMISSION)
                      for d in self.devices if d.plugged]
            found += list(self.others)
        err = 0
        if num[0] >= len(found):
            struct = type(descs.contents)
            for i, entry in enumerate(found):
                d = struct()
                self._fill(d, *entry)
                descs[i] = d
        else:
            err = UlError.BAD_BUFFER_SIZE
        num[0] = len(found)
        return err

    def _ulCreateDaqDevice(self, desc):  # noqa: N802
        """ulc.cpp:85-111 → UlDaqDeviceManager::createDaqDevice (UlDaqDeviceManager.cpp:155-340): the device object
        already created for this product id and serial is handed out again (DaqDeviceManager.cpp:211-232)."""
        if self.create_fails:
            return 0
        if desc._product_id != USB_1608FS_PLUS:
            raise NotModelled(f"creating product 0x{desc._product_id:X}")
        for h, dev in self.created.items():
            if dev.descriptor._product_id == desc._product_id and dev.descriptor._unique_id == desc._unique_id:
                return h
        h, self._next_handle = self._next_handle, self._next_handle + 1
        self.created[h] = _DaqDevice(h, type(desc).from_buffer_copy(desc), self.has_ai)
        return h

    def _dev(self, handle) -> _DaqDevice | None:
        return self.created.get(handle)               # DaqDeviceManager::getActualDeviceHandle (:198-209)

    def _ulGetDaqDeviceDescriptor(self, handle, out):  # noqa: N802
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE             # ulc.cpp:140-157
        out[0] = dev.descriptor
        return 0

    def _ulDevGetInfo(self, handle, item, index, value):  # noqa: N802
        """ulc.cpp:2683-2749; the subsystems Usb1608fs_Plus creates (Usb1608fsPlus.cpp:25-27, DaqDevice.cpp:144-150)."""
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE
        has = {HAS_AI: dev.has_ai, HAS_AO: False, HAS_DIO: True, HAS_CTR: True, HAS_TMR: False, HAS_DAQI: False,
               HAS_DAQO: False}
        if item not in has:
            raise NotModelled(f"ulDevGetInfo item {item}")
        value[0] = int(has[item])
        return 0

    def _ulConnectDaqDevice(self, handle):  # noqa: N802
        """ulc.cpp:159-189 → UsbDaqDevice::connect (UsbDaqDevice.cpp:176-202): a connected device is disconnected
        first; establishConnection (:231-370) refuses a "NO PERMISSION" serial, finds the device on the bus by
        product id and serial (DEV_NOT_FOUND otherwise) and claims its interface."""
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE
        dev.disconnect()
        serial = dev.descriptor._unique_id.decode()
        if serial == NO_PERMISSION:
            return UlError.USB_DEV_NO_PERMISSION      # :240-241
        phys = next((d for d in self.devices if d.plugged and d.serial == serial), None)
        if phys is None:
            return UlError.DEV_NOT_FOUND              # :364-365
        if phys.claimed_elsewhere:
            return UlError.USB_INTERFACE_CLAIMED      # :340-346
        dev.link, dev.link_generation, dev.connected = phys, phys.generation, True
        # initializeIoDevices (:197, DaqDevice.cpp:273-277) → AiUsb1608fs_Plus::initialize (AiUsb1608fsPlus.cpp:57-69)
        # → loadAdcCoefficients (AiUsbBase.cpp:116-155): the factory coefficients, read once per connect.
        dev.cal_coefs = phys.cal
        return 0

    def _ulIsDaqDeviceConnected(self, handle, connected):  # noqa: N802
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE             # ulc.cpp:222-244
        connected[0] = int(dev.connected)
        return 0

    def _ulDisconnectDaqDevice(self, handle):  # noqa: N802
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE             # ulc.cpp:191-220
        dev.disconnect()
        return 0

    def _ulReleaseDaqDevice(self, handle):  # noqa: N802
        """ulc.cpp:273-302: the device object is deleted, and its destructor disconnects (UsbDaqDevice.cpp:71-75)."""
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE
        dev.disconnect()
        del self.created[handle]
        return 0

    # --- analog input ----------------------------------------------------------------------------------------------
    def _ai(self, handle) -> tuple[_DaqDevice | None, int]:
        dev = self._dev(handle)
        if dev is None:
            return None, UlError.BAD_DEV_HANDLE
        if not dev.has_ai:
            return None, UlError.BAD_DEV_TYPE         # ulc.cpp:381-392
        return dev, 0

    def _ulAInScan(self, handle, low, high, mode, rng, spc, rate_ptr, options, flags, data):  # noqa: N802, PLR0911
        """ulc.cpp:370-407 → AiUsb1608fs_Plus::aInScan (AiUsb1608fsPlus.cpp:93-145), argument checks in the order
        of AiDevice::check_AInScan_Args (AiDevice.cpp:114-182)."""
        dev, err = self._ai(handle)
        if dev is None:
            return err
        if not rate_ptr:
            return UlError.BAD_ARG
        rate = rate_ptr[0]
        n = high - low + 1
        if not options & (SO_SINGLEIO | SO_BLOCKIO | SO_BURSTIO | SO_CONTINUOUS) and spc * n <= FIFO_SAMPLES \
                and rate > 1000.0:
            options |= SO_BURSTIO                     # AiUsb1608fsPlus.cpp:100-103
        if dev.state == SS_RUNNING:
            return UlError.ALREADY_ACTIVE
        io = options & (SO_SINGLEIO | SO_BLOCKIO | SO_BURSTIO)
        if io & (io - 1):
            return UlError.BAD_OPTION                 # two I/O modes at once
        if mode != AI_SINGLE_ENDED:
            return UlError.BAD_INPUT_MODE             # isInputModeSupported: single-ended only
        if low < 0 or high < 0 or low >= NUM_CHANS or high >= NUM_CHANS or low > high:
            return UlError.BAD_AI_CHAN
        if rng not in RANGES:
            return UlError.BAD_RANGE
        if not data:
            return UlError.BAD_BUFFER
        if options & ~SUPPORTED_OPTIONS:
            return UlError.BAD_OPTION
        if flags & ~SUPPORTED_FLAGS:
            return UlError.BAD_FLAG
        burst = options & SO_BURSTIO
        if not options & SO_EXTCLOCK and (
                rate > (MAX_BURST_RATE if burst else MAX_RATE)
                or rate * n > (MAX_BURST_THROUGHPUT if burst else MAX_THROUGHPUT)):
            return UlError.BAD_RATE
        if rate <= 0.0:
            return UlError.BAD_RATE
        if spc < 1:                                   # mMinScanSampleCount (IoDevice.cpp:14)
            return UlError.BAD_SAMPLE_COUNT
        if burst:
            if spc * n > FIFO_SAMPLES:
                return UlError.BAD_BURSTIO_COUNT
            if options & SO_CONTINUOUS:
                return UlError.BAD_OPTION
        if not dev.connected:
            return UlError.NO_CONNECTION_ESTABLISHED
        if options & SO_EXTCLOCK and options & SO_PACEROUT:
            return UlError.BAD_OPTION                 # AiUsb1608fsPlus.cpp:107-108
        if options & (SO_EXTCLOCK | SO_EXTTRIGGER | SO_BURSTIO):
            raise NotModelled(f"ulAInScan options 0x{options:X}")
        # Transfer size (AiUsbBase.cpp:157-198): one packet at a time up to 1 kHz unless BLOCKIO, else about 10 ms of
        # data rounded up to whole packets, at most the buffer (per channel, as libuldaq computes it) and 16 KiB.
        packet = dev.link.packet_bytes
        if options & SO_SINGLEIO or (not options & SO_BLOCKIO and rate <= 1000.0):
            stage = packet
        else:
            stage = int(n * rate * 2 * STAGE_RATE_S)
            if stage % packet:
                stage += packet - stage % packet
            if stage > spc * 2:
                stage = spc * 2 - (spc * 2) % packet
            stage = min(max(stage, packet), MAX_STAGE_BYTES)
        err = dev.control()                           # CMD_AINSCAN_CONFIG (:122, :169)
        if err:
            return err
        period = CLOCK_HZ / rate                      # IoDevice::calcPacerPeriod (IoDevice.cpp:174-201): truncated
        if period > 0:
            period -= 1
        period = int(min(period, UINT_MAX))
        actual = CLOCK_HZ / (1 + period)
        dev.xfer_error = 0                            # initilizeTransfers (UsbScanTransferIn.cpp:56-66, :73)
        dev.state_thread = True
        dev.scan = _Scan(dev, dev.link, low, high, rng, spc, actual, options, flags, max(1, stage // 2), data)
        err = dev.control()                           # CMD_AINSCAN_START (:134); on failure stopBackground (:138-141)
        if err:
            dev.stop_background()
            return err
        dev.state = SS_RUNNING
        rate_ptr[0] = actual                          # ulc.cpp:386-387
        return 0

    def _ulAInScanStatus(self, handle, status, xfer):  # noqa: N802
        """ulc.cpp:409-441 → AiUsbBase::getStatus (AiUsbBase.cpp:25-44): the counts always, and the transfer error
        once the scan is no longer running."""
        dev, err = self._ai(handle)
        if dev is None:
            return err
        if not status or not xfer:
            return UlError.BAD_ARG
        scan = dev.scan
        if dev.state == SS_RUNNING:
            phys = scan.phys
            now = phys.clock()
            lost = phys.unplugged_at.get(scan.generation) if phys.generation != scan.generation else None
            if lost is not None:                      # transfers end with LIBUSB_TRANSFER_NO_DEVICE → DEAD_DEV
                scan.end_t, dev.xfer_error = lost, UlError.DEAD_DEV   # (UsbScanTransferIn.cpp:190-198)
            elif phys.overrun_at is not None and phys.overrun_at >= scan.t0:
                # the transfer thread's checkScanState sees the overrun bit (AiUsbBase.cpp:89-114, Usb1608fsPlus.cpp:29)
                # and terminates the scan (UsbScanTransferIn.cpp:334-345)
                scan.end_t, dev.xfer_error = phys.overrun_at, UlError.OVERRUN
                phys.overrun_at = None
            scan.advance(now)
            if scan.end_t is not None or (not scan.recycle and scan.total >= scan.size):
                dev.state = SS_IDLE                   # UsbScanTransferIn.cpp:362-366
        x = xfer.contents
        total = scan.total if scan is not None else 0
        if total == 0:                                # IoDevice::getXferStatus (IoDevice.cpp:107-140)
            x._current_index, x._current_total_count, x._current_scan_count = -1, 0, 0
        elif total >= scan.nch:
            x._current_index = (total - total % scan.nch - scan.nch) % scan.size
            x._current_total_count, x._current_scan_count = total, total // scan.nch
        else:
            x._current_index, x._current_total_count, x._current_scan_count = -1, total, 0
        status[0] = dev.state
        return dev.xfer_error if dev.state != SS_RUNNING else 0

    def _ulAInScanStop(self, handle):  # noqa: N802
        """ulc.cpp:477-509: stopBackground whether or not a scan runs (its error, e.g. DEV_NOT_CONNECTED on an
        unplugged device, comes after the scan went idle). The transfer error stays for later status calls."""
        dev, err = self._ai(handle)
        if dev is None:
            return err
        return dev.stop_background()

    # --- memory -----------------------------------------------------------------------------------------------------
    def _ulMemRead(self, handle, region, address, buffer, count):  # noqa: N802
        """ulc.cpp:2491-2518 → DaqDevice::memRead (DaqDevice.cpp:685-690): check_MemRW_Args (:699-730) on the regions
        Usb1608fs_Plus declares (Usb1608fsPlus.cpp:38-39), then UsbDaqDevice::memRead_MultiCmd (UsbDaqDevice.cpp:
        592-598, 701-745; multi-command memory, Usb1608fsPlus.cpp:36): control transfers of at most 256 bytes
        (UsbDaqDevice.h:35) from `address`.
        Only the calibration region is modelled."""
        dev = self._dev(handle)
        if dev is None:
            return UlError.BAD_DEV_HANDLE
        if region not in MEM_REGIONS:
            if region & sum(MEM_REGIONS):
                raise NotModelled(f"ulMemRead of regions 0x{region:X} at once")
            return UlError.BAD_MEM_REGION             # :725-726
        start, size, readable = MEM_REGIONS[region]
        if not readable:
            return UlError.MEM_ACCESS_DENIED          # :710-711
        end = start + size - 1
        if address < start or address > end or (address + count - 1) % 2**32 > end:   # unsigned int sum, :716-720
            return UlError.BAD_MEM_ADDRESS
        if not buffer:
            return UlError.BAD_BUFFER                 # :722-723
        if not dev.connected:
            return UlError.NO_CONNECTION_ESTABLISHED  # :728-729
        if region != MR_CAL:
            raise NotModelled(f"ulMemRead of region 0x{region:X}")
        memory = dev.link.cal_memory
        for at in range(address, address + count, MAX_CMD_READ_TRANSFER):
            err = dev.control()                       # one queryCmd per chunk (UsbDaqDevice.cpp:731-742)
            if err:
                return err
            n = min(MAX_CMD_READ_TRANSFER, address + count - at)
            ctypes.memmove(ctypes.addressof(buffer.contents) + at - address, bytes(memory[at:at + n]), n)
        return 0

    def _ulGetErrMsg(self, code, buffer):  # noqa: N802
        """ulc.cpp:2551-2567 with ErrorMap::getErrorMsg (ErrorMap.cpp:131-142)."""
        if not buffer:
            return UlError.BAD_BUFFER
        msg = MESSAGES.get(code, "Error has no text").encode() + b"\0"
        ctypes.memmove(buffer, msg, len(msg))
        return 0


@contextmanager
def uldaq_over(lib: FakeLibUldaq) -> Iterator[object]:
    """MCC's `uldaq` package, freshly imported over `lib`, in `sys.modules` for the duration (then as it was before).

    `ctypes.CDLL` is replaced only while the package imports, and only for the library named uldaq, so nothing else
    is touched and `import uldaq` inside the driver finds this copy.
    """
    def ours(name: str) -> bool:
        return name == "uldaq" or name.startswith("uldaq.")

    saved = {k: v for k, v in sys.modules.items() if ours(k)}
    for k in saved:
        del sys.modules[k]
    real_cdll = ctypes.CDLL

    def cdll(name, *args, **kwargs):
        if name is not None and "uldaq" in os.path.basename(str(name)):
            return lib
        return real_cdll(name, *args, **kwargs)

    ctypes.CDLL = cdll
    try:
        module = importlib.import_module("uldaq")
    finally:
        ctypes.CDLL = real_cdll
    assert sys.modules["uldaq.ul_c_interface"].lib is lib
    try:
        yield module
    finally:
        for k in [k for k in sys.modules if ours(k)]:
            del sys.modules[k]
        sys.modules.update(saved)
