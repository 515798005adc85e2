"""The MCC USB-1608FS-Plus through MCC's `uldaq` (Linux, macOS), behind `drivers.base.LoadLogger`.

`import uldaq` loads the C library libuldaq at once and raises OSError when it is missing, so the module is imported
only at `connect()`, and ImportError or OSError becomes a `DeviceFault` (code NO_LIBRARY) saying how to install it.
The device is found by its USB product id 0xEA (vendor 0x09DB), or by its serial when several are attached. A user
without the udev rule sees it listed with the serial "NO PERMISSION" (libuldaq's placeholder when libusb may not open
it), which gets its own fault and hint. libuldaq bounds the USB calls itself (its control transfers time out after
1 s), so no call here blocks for long. A lost link (unplugged: libuldaq's DEV_NOT_CONNECTED, or DEAD_DEV from the
scan's transfers) is `DeviceFault.connection_lost`; `disconnect()` then releases everything and `connect()` may be
called again once the device is back.

Acquisition: a hardware-paced continuous scan of four single-ended channels (`first_channel`..+3) at one of the
device's ranges (±1, ±2, ±5, ±10 V), into a host circular buffer of `buffer_s` seconds that uldaq fills in the
background. `read()` takes every whole scan since the last read: `get_scan_status()` gives `current_total_count`
(samples of all channels since the start, so the number of new scans) and `current_index` (where the newest scan
begins in the buffer, so where to copy from); the two are checked against each other. libuldaq overwrites the
circular buffer sample by sample, so the overrun checks (before and after copying) count samples: once more samples
arrived than the buffer holds since the oldest unread one, it is gone. That, or the device's own OVERRUN (its FIFO was
not drained in time), is `DeviceFault` OVERRUN, and the orchestrator restarts the scan. After any error from the
scan status the scan is still stopped with `scan_stop()`, which joins libuldaq's transfer thread. Sample times are the
host's monotonic clock at the scan's start plus index / actual rate (the device's 40 MHz pacer, divider truncated by
libuldaq; its drift against the host is not corrected).

Samples are the ADC's own codes (`LoadSamples.adc`), so a run stores them as the logger gives them. What libuldaq
writes into the buffer depends on the scan's flags (libuldaq v1.2.1, github.com/mccdaq/uldaq commit 1d84041, src/):
the device sends 16-bit words, 0…65535, offset binary (AiUsb1608fsPlus.cpp:26, 41; AiUsbBase.cpp:239, 248), and
`AiUsbBase::processScanData16` (AiUsbBase.cpp:246-268) writes slope·code + offset, with (slope, offset) from
`AiDevice::getCalCoef` (AiDevice.cpp:353-401). With no flag that is volts: slope = cal_slope·lsb, offset =
cal_offset·lsb − FS (:379-380), lsb = 2·FS / 2^16 (:368; span 2·FS and offset −FS, EuScale.cpp:25-56). NOSCALEDATA
alone keeps the factory calibration, slope = cal_slope, offset = cal_offset (:392-393), and writes calibrated counts
that are neither rounded nor clipped (the clip is commented out, AiUsbBase.cpp:256-265; only the single-sample
`calibrateData` clips to 0…65535, AiDevice.cpp:340-348): fractions of a count, not codes. Only NOSCALEDATA together
with NOCALIBRATEDATA writes the raw code itself (AiUsbBase.cpp:250-251), so the scan uses both, and the driver
applies the factory calibration itself, with libuldaq's coefficients: at connect it reads them where libuldaq's
`loadAdcCoefficients` does (AiUsbBase.cpp:116-155): 64 (slope, offset) pairs of little-endian float32 from address 0
of the EEPROM's calibration region (MR_CAL, AiUsb1608fsPlus.cpp:38-40), the pair of channel c on a range at index
8·gain + c (gain 0, 1, 3, 5 for ±10, ±5, ±2, ±1 V, :251-275). Per channel, volts = (cal_slope·code + cal_offset)·lsb −
FS, written as `AdcCodes`' (code − zero) × volts_per_code with volts_per_code = cal_slope·lsb and zero =
(32768 − cal_offset) / cal_slope. That is libuldaq's scaled value in another order of operations: the two agree to
within VOLTS_TOL_V. The rig's calibration (zero and span per channel) turns volts into kg. `overload` marks a code at
0 or 65535, volts within 0.1 % of the range, or a cell above `safe_load_kg`.
"""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable

import numpy as np

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.types import AdcCodes, Calibration, LoadSamples

PRODUCT_ID = 0xEA
VENDOR_ID = 0x09DB
RANGES = {10: "BIP10VOLTS", 5: "BIP5VOLTS", 2: "BIP2VOLTS", 1: "BIP1VOLTS"}
GAIN_INDEX = {10: 0, 5: 1, 2: 3, 1: 5}  # libuldaq's calibration index of each range (AiUsb1608fsPlus.cpp:251-275)
CAL_COEF_COUNT = 64             # (slope, offset) float32 pairs from address 0 of MR_CAL (AiUsb1608fsPlus.cpp:38-40)
CODE_BITS = 16                  # resolution (AiUsb1608fsPlus.cpp:26): codes 0..65535, offset binary
CODE_MAX = 2**CODE_BITS - 1
# How far the volts derived from the codes may be from what libuldaq's scaled scan gives for the same codes: both are
# a few float64 roundings of values under 16 V (a unit in the last place there is 1.8e-15 V), and a compiler that
# fuses libuldaq's multiply-add rounds once less. 1e-12 V is 3e-9 of a code on ±10 V, 3e-8 on ±1 V.
VOLTS_TOL_V = 1e-12
MAX_CHANNEL_RATE_HZ = 100_000.0
MAX_TOTAL_RATE_HZ = 400_000.0
MIN_RATE_HZ = 40e6 / 2**32
RAIL_FRACTION = 0.999           # a sample this close to ± full scale is clipped
POLL_S = 0.002                  # how often read() looks for the first new scan
NO_PERMISSION = "NO PERMISSION"  # the serial libuldaq lists for a device libusb may not open
# libuldaq's answers for an unplugged device: DEV_NOT_CONNECTED from a control transfer (libusb NO_DEVICE), DEAD_DEV
# from the scan's bulk transfers or any other failed control transfer.
LINK_LOST = ("DEV_NOT_CONNECTED", "DEAD_DEV")
PERMISSION_HINT = ("install uldaq's udev rule (rules/50-uldaq.rules, then sudo udevadm control --reload and replug) "
                   "or run as a user allowed to open 09db:00ea")

INSTALL_HINT = (
    "install the uldaq Python package (pip install 'uldaq>=1.2', the project's daq extra) and the C library "
    "libuldaq: download the release tarball from github.com/mccdaq/uldaq, then ./configure && make && sudo make "
    "install (needs gcc, make and libusb-1.0-0-dev); run sudo ldconfig or set LD_LIBRARY_PATH=/usr/local/lib; "
    "install its udev rule (rules/50-uldaq.rules) so a normal user may open the device")


def load_uldaq():
    """The uldaq module, or a DeviceFault saying how to install what is missing."""
    try:
        return importlib.import_module("uldaq")
    except ImportError as e:
        raise DeviceFault(f"the uldaq package is not installed ({e}); {INSTALL_HINT}", device="logger",
                          code="NO_LIBRARY", recoverable=False) from e
    except OSError as e:
        raise DeviceFault(f"uldaq cannot load libuldaq ({e}); {INSTALL_HINT}", device="logger", code="NO_LIBRARY",
                          recoverable=False) from e


class UldaqLogger:
    """Four load cells on a USB-1608FS-Plus (drivers.base.LoadLogger).

    `api` is the uldaq module (default: imported at connect).
    `clock()` is the host clock the sample times are on (the lab rig's `HostClock` uses time.monotonic too).
    """

    channels = 4

    def __init__(self, *, name: str = "logger", unique_id: str | None = None, range_v: int = 10,
                 first_channel: int = 0, buffer_s: float = 10.0, safe_load_kg: float = 7.5,
                 calibration: Calibration | None = None, api=None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if range_v not in RANGES:
            raise ValueError(f"range_v must be one of {sorted(RANGES)} (±V), got {range_v}")
        if not 0 <= first_channel <= 8 - self.channels:
            raise ValueError(f"first_channel must be 0..{8 - self.channels}, got {first_channel}")
        self.name = name
        self.unique_id = unique_id
        self.range_v = range_v
        self.first_channel = first_channel
        self.buffer_s = buffer_s
        self.safe_load_kg = safe_load_kg
        self._calibration = calibration or Calibration(zero_v=(0.0,) * 4, span_kg_per_v=(1.0,) * 4)
        self._api = api
        self.clock = clock
        self._ul = None
        self._device = None
        self._ai = None
        self._descriptor = None
        self._scan: dict | None = None
        self._rate_hz: float | None = None
        self._scale: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    # --- Connectable ---------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._ai is not None

    def connect(self, timeout_s: float = 10.0) -> None:
        """Find the device by product id (and serial), connect, and take its analog-input subsystem.

        Any failure after the device object exists disconnects and releases it again, so a failed connect leaves
        nothing open and may simply be retried. libuldaq's own USB timeouts bound the calls (`timeout_s` is not
        needed to stop them)."""
        if self._ai is not None:
            raise AlreadyConnected("connected already", device=self.name)
        ul = self._api if self._api is not None else load_uldaq()
        desc = self._find(ul)
        device = None
        try:
            device = ul.DaqDevice(desc)
            device.connect()
            ai = device.get_ai_device()  # uldaq 1.2: None when the device has no analog input
            if ai is None:
                raise DeviceFault(f"{desc.product_name} (serial {desc.unique_id}) reports no analog-input subsystem "
                                  "(uldaq's get_ai_device() is None), which this driver needs", device=self.name,
                                  code="NO_AI", recoverable=False)
            scale = self._code_scale(ul, device, desc)
        except BaseException as e:
            if device is not None:
                self._close(device)
            if isinstance(e, ul.ULException):
                raise self._fault(ul, e, "connecting") from e
            raise
        self._ul, self._device, self._ai, self._descriptor = ul, device, ai, desc
        self._scale = scale

    def _code_scale(self, ul, device, desc) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(zero, volts_per_code) per channel from the factory calibration in the device's EEPROM, read as libuldaq's
        loadAdcCoefficients reads it (AiUsbBase.cpp:116-155; float32 widened to double, :144-145): volts =
        (code − zero) × volts_per_code is libuldaq's (cal_slope·code + cal_offset)·lsb − FS (AiDevice.cpp:379-380)."""
        raw = device.mem_read(ul.MemRegion.CAL, 0, 8 * CAL_COEF_COUNT)
        coefs = np.frombuffer(bytes(raw), dtype="<f4").reshape(CAL_COEF_COUNT, 2).astype(float)
        # 8 single-ended channels per gain index (AiUsb1608fsPlus.cpp:273)
        index = 8 * GAIN_INDEX[self.range_v] + self.first_channel + np.arange(self.channels)
        slope, offset = coefs[index, 0], coefs[index, 1]
        if not (np.all(np.isfinite(coefs[index])) and np.all(slope > 0)):
            raise DeviceFault(f"{desc.product_name} (serial {desc.unique_id}) has no usable factory calibration for "
                              f"±{self.range_v} V, channels {index.tolist()} of MR_CAL: slopes {slope.tolist()}, "
                              f"offsets {offset.tolist()}", device=self.name, code="BAD_CALIBRATION",
                              recoverable=False)
        lsb = 2.0 * self.range_v / 2.0**CODE_BITS      # AiDevice.cpp:368 with the range's span (EuScale.cpp:25-56)
        # (s·c + o)·lsb − FS = s·lsb·(c − (FS/lsb − o)/s), and FS/lsb = 2^15 exactly.
        zero = (2.0**(CODE_BITS - 1) - offset) / slope
        return tuple(float(z) for z in zero), tuple(float(v) for v in slope * lsb)

    def _find(self, ul):
        """The one descriptor to open, or a DeviceFault saying what was seen instead."""
        try:
            found = list(ul.get_daq_device_inventory(ul.InterfaceType.USB))
        except ul.ULException as e:
            raise self._fault(ul, e, "listing USB devices") from e
        ours = [d for d in found if d.product_id == PRODUCT_ID]
        locked = [d for d in ours if d.unique_id == NO_PERMISSION]
        if self.unique_id is None and len(ours) > 1:
            hint = f"; {PERMISSION_HINT}" if locked else ""
            raise DeviceFault("several USB-1608FS-Plus attached (serials "
                              f"{', '.join(d.unique_id for d in ours)}); set logger.unique_id{hint}",
                              device=self.name, code="AMBIGUOUS", recoverable=False)
        match = ours if self.unique_id is None else [d for d in ours if d.unique_id == self.unique_id]
        if not match and locked:
            raise DeviceFault(f"{len(locked)} USB-1608FS-Plus found that this user may not open (libuldaq lists its "
                              f"serial as {NO_PERMISSION!r}), so serial {self.unique_id} cannot be checked; "
                              f"{PERMISSION_HINT}", device=self.name, code="UL_USB_DEV_NO_PERMISSION",
                              recoverable=False)
        if not match:
            seen = ", ".join(f"{d.product_name} (0x{d.product_id:X}, serial {d.unique_id})" for d in found) or "none"
            want = f" with serial {self.unique_id}" if self.unique_id else ""
            raise DeviceFault(f"no USB-1608FS-Plus (product id 0x{PRODUCT_ID:X}){want} found; devices seen: {seen}",
                              device=self.name, code="NOT_FOUND", recoverable=False)
        return match[0]

    def disconnect(self) -> None:
        """Stop the scan, disconnect and release the device. Never raises, also after the link was lost (libuldaq's
        disconnect then only closes its libusb handle), and `connect()` works again afterwards."""
        self.stop()
        device, self._device, self._ai = self._device, None, None
        if device is not None:
            self._close(device)

    def identity(self) -> dict:
        d = self._descriptor
        return {"backend": "uldaq", "model": getattr(d, "product_name", "USB-1608FS-Plus"),
                "vendor_id": f"0x{VENDOR_ID:04X}", "product_id": f"0x{PRODUCT_ID:04X}",
                "serial": getattr(d, "unique_id", self.unique_id), "dev_string": getattr(d, "dev_string", None),
                "channels": self.channels, "first_channel": self.first_channel, "range_v": self.range_v,
                "buffer_s": self.buffer_s, "rate_hz": self._rate_hz}

    # --- scan ----------------------------------------------------------------------------------------------------
    @property
    def rate_hz(self) -> float | None:
        """The actual per-channel rate of the running scan, Hz."""
        return self._rate_hz

    def start_scan(self, rate_hz: float = 1000.0) -> float:
        """Start the continuous scan; returns the pacer's actual per-channel rate (Hz)."""
        ul, ai = self._ul, self._require()
        if self._scan is not None:
            raise DeviceFault("a scan is already running", device=self.name, code="ALREADY_ACTIVE")
        max_rate = min(MAX_CHANNEL_RATE_HZ, MAX_TOTAL_RATE_HZ / self.channels)
        if not MIN_RATE_HZ <= rate_hz <= max_rate:
            raise LimitViolation(f"scan rate {rate_hz} Hz outside {MIN_RATE_HZ:.4g}..{max_rate:g} Hz",
                                 device=self.name, what="rate_hz", limit=(MIN_RATE_HZ, max_rate), value=rate_hz)
        per_channel = max(64, math.ceil(self.buffer_s * rate_hz))
        buf = ul.create_float_buffer(self.channels, per_channel)
        try:
            actual = float(ai.a_in_scan(self.first_channel, self.first_channel + self.channels - 1,
                                        ul.AiInputMode.SINGLE_ENDED, getattr(ul.Range, RANGES[self.range_v]),
                                        per_channel, float(rate_hz), ul.ScanOption.CONTINUOUS,
                                        ul.AInScanFlag.NOSCALEDATA | ul.AInScanFlag.NOCALIBRATEDATA, buf))
        except ul.ULException as e:
            raise self._fault(ul, e, "starting the scan") from e
        view = np.ctypeslib.as_array(buf)
        self._scan = {"buf": buf, "view": view, "slots": per_channel, "t0": self.clock(), "read": 0}
        self._rate_hz = actual
        return actual

    def stop_scan(self) -> None:
        self._require()
        scan, self._scan = self._scan, None
        if scan is not None:
            try:
                self._ai.scan_stop()
            except self._ul.ULException as e:
                raise self._fault(self._ul, e, "stopping the scan") from e

    def stop(self) -> None:
        """Stop acquisition at once; never raises."""
        scan, self._scan = self._scan, None
        if scan is not None and self._ai is not None:
            try:
                self._ai.scan_stop()
            except Exception:  # noqa: BLE001 - a stop must not fail
                pass

    def read(self, timeout_s: float = 2.0) -> LoadSamples:
        """Every whole scan since the last read, with its codes; waits up to `timeout_s` for the first one
        (DriverTimeout)."""
        self._require()
        scan = self._scan
        if scan is None:
            raise DeviceFault("no scan has been started", device=self.name, code="NO_SCAN")
        deadline = time.monotonic() + timeout_s
        while True:
            total, index = self._status()
            new = total // self.channels - scan["read"]
            if new > 0:
                break
            if time.monotonic() >= deadline:
                raise DriverTimeout(f"no new samples within {timeout_s:g} s", device=self.name, timeout_s=timeout_s)
            time.sleep(POLL_S)
        slots = scan["slots"]
        self._check_overwritten(total, scan)
        newest = (scan["read"] + new - 1) % slots
        if index != newest * self.channels:
            raise DeviceFault(f"scan status inconsistent: current_index {index}, expected {newest * self.channels} "
                              f"for {total} samples", device=self.name, code="BAD_STATUS", recoverable=True)
        k = scan["read"] + np.arange(new)
        rows = (k % slots)[:, None] * self.channels + np.arange(self.channels)
        data = scan["view"][rows]
        after, _ = self._status()
        self._check_overwritten(after, scan)  # uldaq kept writing while the scans were copied
        scan["read"] += new
        # Both flags make libuldaq write the device's word as it is (AiUsbBase.cpp:250-251); anything else (a custom
        # scale set on a channel, AiUsbBase.cpp:268) would not be a code. NaN fails every comparison.
        whole = (data >= 0) & (data <= CODE_MAX) & (np.floor(data) == data)
        if not whole.all():
            self.stop()
            raise DeviceFault(f"uldaq returned values that are not 16-bit codes (e.g. {data[~whole][0]!r}) from a "
                              "NOSCALEDATA | NOCALIBRATEDATA scan", device=self.name, code="BAD_DATA",
                              recoverable=False)
        codes = data.astype(np.uint16)
        times = scan["t0"] + k / self._rate_hz
        adc = AdcCodes(codes, *self._scale)
        volts = adc.to_volts()
        kg = self._calibration.to_kg(volts)
        overload = ((codes == 0) | (codes == CODE_MAX) | (np.abs(volts) >= RAIL_FRACTION * self.range_v)
                    | (kg > self.safe_load_kg))
        return LoadSamples(times, volts, kg, overload, adc)

    def _check_overwritten(self, total: int, scan: dict) -> None:
        """OVERRUN once the oldest unread sample has been overwritten: libuldaq writes the circular buffer one sample
        at a time, so this counts samples, not scans (a partly written scan already destroys the oldest one)."""
        if total - scan["read"] * self.channels > scan["slots"] * self.channels:
            self.stop()
            raise DeviceFault.overrun(self.name)

    def _status(self) -> tuple[int, int]:
        ul = self._ul
        try:
            status, transfer = self._ai.get_scan_status()
        except ul.ULException as e:
            self.stop()  # the scan ended in error; scan_stop() still joins libuldaq's transfer thread
            if e.error_code == ul.ULError.OVERRUN:
                raise DeviceFault.overrun(self.name) from e
            raise self._fault(ul, e, "reading the scan status") from e
        if status != ul.ScanStatus.RUNNING:
            self.stop()
            raise DeviceFault("the scan stopped by itself", device=self.name, code="SCAN_STOPPED")
        return int(transfer.current_total_count), int(transfer.current_index)

    # --- calibration ---------------------------------------------------------------------------------------------
    @property
    def calibration(self) -> Calibration:
        return self._calibration

    def set_calibration(self, calibration: Calibration) -> None:
        self._calibration = calibration.checked(self.channels)

    # --- helpers -------------------------------------------------------------------------------------------------
    def _require(self):
        if self._ai is None:
            raise NotConnected("not connected", device=self.name)
        return self._ai

    def _fault(self, ul, e, doing: str) -> DeviceFault:
        """A ULException as a DeviceFault: a lost link is CONNECTION_LOST, anything else UL_<libuldaq's name>."""
        code = getattr(e.error_code, "name", str(e.error_code))
        if code in LINK_LOST:
            fault = DeviceFault.connection_lost(self.name)
            fault.add_note(f"uldaq, {doing}: {e}")
            return fault
        hint = f"; {PERMISSION_HINT}" if code == "USB_DEV_NO_PERMISSION" else ""
        return DeviceFault(f"{doing}: {e}{hint}", device=self.name, code=f"UL_{code}", recoverable=False)

    @staticmethod
    def _close(device) -> None:
        for call in ("disconnect", "release"):
            try:
                getattr(device, call)()
            except Exception:  # noqa: BLE001 - closing must not fail
                pass
