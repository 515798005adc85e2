"""The USB-1608FS-Plus driver through MCC's real `uldaq` package (PyPI 1.2.3), with only the C library libuldaq
replaced at its ctypes boundary (tests/drivers/loadlogger/fake_libuldaq.py): discovery, connect failures that leave
nothing open, the continuous scan and its circular buffer, overruns counted in samples, a lost link and reconnect,
calibration, a missing library; and, marked `hardware`, the same against a real device (pytest --run-hardware)."""

import ctypes
import ctypes.util
import gc
import importlib.metadata
import os
import sys

import numpy as np
import pytest

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.loadlogger.uldaq import VOLTS_TOL_V, UldaqLogger
from drivers.types import Calibration, LoadSamples
from orchestrator.runformat import loads
from tests.drivers.loadlogger.fake_libuldaq import (
    MR_CAL, FakeLibUldaq, LoadCells, ManualClock, ScriptedClock, UlError, Usb1608fsPlus, uldaq_over)

RATE = 1000.0
PACKET_SCANS = 8  # up to 1 kHz libuldaq moves one 64-byte packet per transfer: 32 samples, 8 scans of 4 channels


@pytest.fixture
def clock():
    return ManualClock()


@pytest.fixture
def lib(clock):
    return FakeLibUldaq([Usb1608fsPlus(clock=clock)])


@pytest.fixture
def ul(lib):
    with uldaq_over(lib) as module:
        yield module


@pytest.fixture
def logger(ul, lib):
    lg = UldaqLogger(buffer_s=0.1)
    lg.connect()
    yield lg
    lg.disconnect()
    assert lib.open_handles() == []


def scans(clock, n):
    """Let the pacer run n more scans (and half a period, off the tick)."""
    clock.advance((n + 0.5) / RATE if n else 0.0)


def calls_after(lib, name):
    """The C calls since the last `name`, leaving out ulGetErrMsg (uldaq's ULException fetches its message)."""
    later = lib.calls[len(lib.calls) - lib.calls[::-1].index(name):]
    return [c for c in later if c != "ulGetErrMsg"]


# --- the boundary -------------------------------------------------------------------------------------------------
def test_the_default_suite_runs_the_driver_through_mccs_uldaq_package(ul, lib, logger):
    assert importlib.metadata.version("uldaq") == "1.2.3"
    assert ul.__file__ == str(importlib.metadata.distribution("uldaq").locate_file("uldaq/__init__.py"))
    assert sys.modules["uldaq"] is ul
    assert sys.modules["uldaq.ul_c_interface"].lib is lib
    assert type(logger._device) is ul.DaqDevice and type(logger._ai) is ul.AiDevice
    assert lib.calls[:3] == ["ulGetDaqDeviceInventory", "ulCreateDaqDevice", "ulDevGetInfo"]
    assert "ulConnectDaqDevice" in lib.calls and lib.connected_handles() == [1]


def test_the_stand_in_keeps_libuldaqs_numbers_and_checks(ul, lib):
    """The codes (uldaq.h) agree with the package's ULError, and ulAInScan refuses what libuldaq refuses, with the
    code libuldaq uses (AiDevice.cpp:114-182), through the package's own argument conversion."""
    for e in UlError:
        assert ul.ULError[e.name] == e.value
    dev = ul.DaqDevice(ul.get_daq_device_inventory(ul.InterfaceType.USB)[0])
    try:
        dev.connect()
        ai = dev.get_ai_device()
        buf = ul.create_float_buffer(4, 100)
        se, r10, cont, dflt = ul.AiInputMode.SINGLE_ENDED, ul.Range.BIP10VOLTS, ul.ScanOption.CONTINUOUS, 0
        refused = {
            ul.ULError.BAD_INPUT_MODE: (0, 3, ul.AiInputMode.DIFFERENTIAL, r10, 100, RATE, cont, dflt, buf),
            ul.ULError.BAD_AI_CHAN: (5, 8, se, r10, 100, RATE, cont, dflt, buf),
            ul.ULError.BAD_RANGE: (0, 3, se, ul.Range.BIP2PT5VOLTS, 100, RATE, cont, dflt, buf),
            ul.ULError.BAD_RATE: (0, 3, se, r10, 100, 100_001.0, cont, dflt, buf),
        }
        for code, args in refused.items():
            with pytest.raises(ul.ULException) as e:
                ai.a_in_scan(*args)
            assert e.value.error_code == code
        with pytest.raises(ctypes.ArgumentError):
            ai.a_in_scan(0, 3, se, r10, 100.0, RATE, cont, dflt, buf)  # samples_per_channel is a C int
        # the pacer divider is truncated (IoDevice.cpp:174-201): 40 MHz / 6999.6 − 1 = 5713.6 → 5713
        assert ai.a_in_scan(0, 3, se, r10, 100, 6999.6, cont, dflt, buf) == 40e6 / 5714
        with pytest.raises(ul.ULException) as e:
            ai.a_in_scan(0, 3, se, r10, 100, RATE, cont, dflt, buf)
        assert e.value.error_code == ul.ULError.ALREADY_ACTIVE
        ai.scan_stop()
    finally:
        dev.disconnect()
        dev.release()


# --- discovery and connect ----------------------------------------------------------------------------------------
def test_finds_the_device_by_product_id_among_others(ul, lib):
    lib.others = [("USB-1208FS-Plus", 0xE8, "0000AAAA")]
    lg = UldaqLogger()
    lg.connect()
    assert lg.connected and lib.connected_handles() == [1]
    ident = lg.identity()
    assert ident["backend"] == "uldaq" and ident["serial"] == "01ABCDEF" and ident["product_id"] == "0x00EA"
    assert ident["model"] == "USB-1608FS-Plus"
    with pytest.raises(AlreadyConnected):
        lg.connect()
    lg.disconnect()
    assert not lg.connected and lib.open_handles() == []


def test_not_found_and_ambiguous_say_what_was_seen(ul, lib, clock):
    lib.others = [("USB-1208FS-Plus", 0xE8, "0000AAAA")]
    with pytest.raises(DeviceFault) as e:
        UldaqLogger(unique_id="99999999").connect()
    assert e.value.code == "NOT_FOUND" and not e.value.recoverable
    assert "01ABCDEF" in str(e.value) and "USB-1208FS-Plus" in str(e.value)
    lib.devices.append(Usb1608fsPlus("02ABCDEF", clock=clock))
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "AMBIGUOUS" and "01ABCDEF, 02ABCDEF" in str(e.value) and "unique_id" in str(e.value)
    lg = UldaqLogger(unique_id="02ABCDEF")
    lg.connect()
    assert lg.identity()["serial"] == "02ABCDEF"
    lg.disconnect()
    assert lib.open_handles() == []


def test_no_permission_says_udev_even_when_a_serial_is_set(ul, lib):
    """libuldaq lists a device libusb may not open with serial "NO PERMISSION" (UsbDaqDevice.cpp:561) and refuses
    to connect it with USB_DEV_NO_PERMISSION (:240-241)."""
    lib.device.permission = False
    for lg in (UldaqLogger(), UldaqLogger(unique_id="01ABCDEF")):
        with pytest.raises(DeviceFault) as e:
            lg.connect()
        assert e.value.code == "UL_USB_DEV_NO_PERMISSION" and "50-uldaq.rules" in str(e.value)
        assert not lg.connected and lib.open_handles() == []


def test_a_failed_connect_releases_the_device(ul, lib):
    """Interface claimed by another process: libuldaq's USB_INTERFACE_CLAIMED (UsbDaqDevice.cpp:345); the device
    object the driver created is released again, and the connect can simply be retried."""
    lib.device.claimed_elsewhere = True
    lg = UldaqLogger()
    with pytest.raises(DeviceFault) as e:
        lg.connect()
    assert e.value.code == "UL_USB_INTERFACE_CLAIMED"
    assert lib.open_handles() == [] and lib.calls[-2:] == ["ulDisconnectDaqDevice", "ulReleaseDaqDevice"]
    lib.device.claimed_elsewhere = False
    lg.connect()
    assert lg.connected
    lg.disconnect()


def test_an_interrupted_connect_releases_the_device(ul, lib, clock):
    """Not only uldaq's errors: whatever ends a connect half-way (here Ctrl+C just after libuldaq connected) leaves
    nothing open. It matters beyond tidiness: libuldaq hands the same handle to the next DaqDevice for this serial
    (DaqDeviceManager.cpp:211-232), so a half-connected object kept alive by a stored exception would, once freed,
    disconnect and release the handle under the reconnected driver (uldaq's DaqDevice.__del__)."""
    lib.interrupt_after = "ulConnectDaqDevice"
    lg = UldaqLogger()
    with pytest.raises(KeyboardInterrupt) as e:  # held, as a fault report holds the exception
        lg.connect()
    assert not lg.connected and lib.connected_handles() == [] and lib.open_handles() == []
    lg.connect()
    del e
    gc.collect()
    lg.start_scan(RATE)
    scans(clock, 8)
    assert len(lg.read(timeout_s=1.0)) == 8
    lg.disconnect()


def test_a_device_without_analog_input_is_a_clear_fault_and_is_released(ul, lib):
    lib.has_ai = False  # uldaq's DaqDevice.get_ai_device() is then None
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "NO_AI" and "get_ai_device" in str(e.value)
    assert lib.open_handles() == []


def test_a_failed_device_creation_is_a_device_fault(ul, lib, monkeypatch):
    """ulCreateDaqDevice returns 0 and uldaq's DaqDevice() raises BAD_DESCRIPTOR (daq_device.py:40-42). The
    half-made object's __del__ later asks libuldaq about handle 0 and fails (BAD_DEV_HANDLE), which Python can only
    print as "Exception ignored": uldaq's quirk, caught here so that it is seen; the driver cannot prevent it."""
    ignored = []
    monkeypatch.setattr(sys, "unraisablehook", ignored.append)
    lib.create_fails = True
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "UL_BAD_DESCRIPTOR" and not e.value.recoverable
    del e  # the fault's cause holds the half-made object through its traceback
    gc.collect()
    assert [(u.object.__qualname__, u.exc_value.error_code) for u in ignored] == [
        ("DaqDevice.__del__", ul.ULError.BAD_DEV_HANDLE)]


# --- scan and read ------------------------------------------------------------------------------------------------
def test_continuous_scan_of_four_channels_at_a_rate_and_range(ul, lib, logger):
    with pytest.raises(NotConnected):
        UldaqLogger().start_scan(100.0)
    assert logger.start_scan(RATE) == RATE
    scan = lib.last_scan()
    assert (scan.low, scan.high, scan.range, scan.spc, scan.options) == (0, 3, ul.Range.BIP10VOLTS, 100, 8)
    with pytest.raises(DeviceFault) as e:
        logger.start_scan(RATE)
    assert e.value.code == "ALREADY_ACTIVE"
    logger.stop_scan()
    assert lib.calls[-1] == "ulAInScanStop"
    assert logger.start_scan(6999.6) == 40e6 / 5714  # what libuldaq's truncated pacer divider gives
    assert logger.identity()["rate_hz"] == 40e6 / 5714
    logger.stop_scan()
    with pytest.raises(LimitViolation):
        logger.start_scan(2e5)  # above 100 kS/s per channel
    lg = UldaqLogger(range_v=2, first_channel=4, buffer_s=0.05)
    logger.disconnect()
    lg.connect()
    lg.start_scan(RATE)
    scan = lib.last_scan()
    assert (scan.low, scan.high, scan.range, scan.spc) == (4, 7, ul.Range.BIP2VOLTS, 64)
    lg.disconnect()
    with pytest.raises(ValueError, match="range_v"):
        UldaqLogger(range_v=3)
    with pytest.raises(ValueError, match="first_channel"):
        UldaqLogger(first_channel=5)


def test_reads_follow_the_circular_buffer_across_its_wrap(lib, logger, clock):
    logger.start_scan(RATE)
    got = []
    for n in (32, 80, 96, 8, 64):  # 100 slots: the second read already wraps
        scans(clock, n)
        block = logger.read(timeout_s=1.0)
        assert len(block) == n and block.volts.shape == (n, 4)
        got.append(block)
    volts = np.concatenate([b.volts for b in got])
    scan = lib.last_scan()
    np.testing.assert_array_equal(np.concatenate([b.adc.codes for b in got]), scan.codes[:len(volts)])
    assert np.abs(volts - scan.volts[:len(volts)]).max() <= VOLTS_TOL_V  # what a scaled scan gives, to rounding
    assert np.all(np.abs(volts - (0.6 + np.array([0.012, -0.020, 0.006, 0.015]))) < 0.003)  # 0.5 kg per cell
    times = np.concatenate([b.time_s for b in got])
    np.testing.assert_allclose(np.diff(times), 1e-3)  # index / actual rate on one time base
    assert not np.concatenate([b.overload for b in got]).any()


def test_no_new_samples_times_out(logger, clock):
    logger.start_scan(RATE)
    scans(clock, PACKET_SCANS - 1)  # taken, but not yet a whole transfer
    with pytest.raises(DriverTimeout):
        logger.read(timeout_s=0.05)
    scans(clock, 1)
    assert len(logger.read(timeout_s=1.0)) == PACKET_SCANS


def test_unread_samples_beyond_the_buffer_are_an_overrun(lib, logger, clock):
    logger.start_scan(RATE)
    scans(clock, 104)  # 100 slots
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "OVERRUN" and lib.calls[-1] == "ulAInScanStop"
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "NO_SCAN"
    logger.stop_scan()
    logger.start_scan(RATE)  # what the orchestrator does after an overrun
    scans(clock, 8)
    assert len(logger.read(timeout_s=1.0)) == 8


@pytest.mark.parametrize("times, what", [((0.0, 0.0655), "before the copy"),
                                         ((0.0, 0.0645, 0.0655), "while copying")])
def test_a_partly_overwritten_scan_is_an_overrun(ul, lib, times, what):
    """libuldaq overwrites its circular buffer sample by sample, so a scan is lost as soon as its first sample is
    overwritten, before the newer scan is complete. Transfers of 3 samples (not the 64-byte packets of a real
    USB-1608FS-Plus, whose transfers hold whole scans) make the count stop between scans: 64 slots = 256 samples,
    and at 65.5 scans 258 samples have arrived, 2 of them over the oldest unread scan."""
    lib.devices[0] = Usb1608fsPlus(clock=ScriptedClock(times), packet_bytes=6)
    lg = UldaqLogger(buffer_s=0.05)
    lg.connect()
    try:
        lg.start_scan(RATE)
        with pytest.raises(DeviceFault) as e:
            lg.read(timeout_s=1.0)
        assert e.value.code == "OVERRUN", what
        assert lib.calls[-1] == "ulAInScanStop"
    finally:
        lg.disconnect()


def test_a_device_overrun_stops_the_scan_and_is_an_overrun(lib, logger, clock):
    """The device's FIFO overflowed: libuldaq ends the scan and get_scan_status raises OVERRUN; the driver still
    calls scan_stop(), which joins libuldaq's transfer thread (AiUsbBase.cpp:77-87)."""
    logger.start_scan(RATE)
    scans(clock, 16)
    logger.read(timeout_s=1.0)
    lib.device.inject_overrun()
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "OVERRUN" and isinstance(e.value.__cause__, sys.modules["uldaq"].ULException)
    assert calls_after(lib, "ulAInScanStatus") == ["ulAInScanStop"] and lib.unjoined_transfer_threads() == []
    logger.stop_scan()
    logger.start_scan(RATE)
    scans(clock, 8)
    assert len(logger.read(timeout_s=1.0)) == 8


# --- a lost link --------------------------------------------------------------------------------------------------
def test_unplugging_mid_scan_is_a_lost_connection_and_reconnect_works(lib, logger, clock):
    """Unplugged, the scan's transfers fail and libuldaq reports DEAD_DEV (UsbScanTransferIn.cpp:195-197); the stop
    command then fails with DEV_NOT_CONNECTED (UsbDaqDevice.cpp:431-432). What the orchestrator's reconnect does:
    disconnect(), then connect() until the device is back."""
    logger.start_scan(RATE)
    scans(clock, 16)
    logger.read(timeout_s=1.0)
    lib.device.unplug()
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "CONNECTION_LOST" and not e.value.recoverable
    assert e.value.__cause__.error_code == sys.modules["uldaq"].ULError.DEAD_DEV
    assert lib.unjoined_transfer_threads() == []  # scan_stop() answered DEV_NOT_CONNECTED but still joined it
    logger.disconnect()
    assert not logger.connected and lib.open_handles() == []
    with pytest.raises(DeviceFault) as e:
        logger.connect()
    assert e.value.code == "NOT_FOUND"
    lib.device.plug()
    logger.connect()
    logger.start_scan(RATE)
    scans(clock, 8)
    assert len(logger.read(timeout_s=1.0)) == 8


def test_a_scan_on_an_unplugged_device_is_a_lost_connection(ul, lib, logger):
    lib.device.unplug()
    with pytest.raises(DeviceFault) as e:
        logger.start_scan(RATE)
    assert e.value.code == "CONNECTION_LOST" and e.value.__cause__.error_code == ul.ULError.DEV_NOT_CONNECTED
    logger.disconnect()
    assert lib.open_handles() == []


def test_disconnect_after_a_lost_link_never_raises(ul, lib, logger, clock):
    logger.start_scan(RATE)
    scans(clock, 8)
    lib.device.unplug()
    logger.stop()  # scan_stop answers DEV_NOT_CONNECTED: swallowed
    assert calls_after(lib, "ulAInScan") == ["ulAInScanStop"]
    logger.disconnect()
    logger.disconnect()
    assert not logger.connected and lib.open_handles() == []
    lib.device.plug()
    logger.connect()
    assert logger.connected


# --- calibration --------------------------------------------------------------------------------------------------
def test_calibration_zero_and_span_per_channel_and_overload(ul, lib, clock):
    def kg(t):
        out = np.tile([0.0, 1.0, 2.0, 3.0], (len(t), 1))
        out[1, 3] = 9.0  # 10.8 V: the ADC's rail
        return out

    lib.devices[0] = Usb1608fsPlus(clock=clock, cells=LoadCells(kg, noise_v=0.0))
    zero = (0.012, -0.020, 0.006, 0.015)
    cal = Calibration(zero_v=zero, span_kg_per_v=(1 / 1.2,) * 4)
    lg = UldaqLogger(calibration=cal)
    lg.connect()
    try:
        assert lg.calibration == cal
        lg.start_scan(500.0)
        clock.advance(8.5 / 500.0)
        block = lg.read(timeout_s=1.0)
        lsb = 20.0 / 2**16
        analog = np.array(zero) + 1.2 * kg(np.zeros(8))
        inside = np.ones((8, 4), bool)
        inside[1, 3] = False
        assert np.all(np.abs(block.volts - analog)[inside] <= lsb)  # calibrated back to within an LSB
        assert np.all(np.abs(block.kg - [0.0, 1.0, 2.0, 3.0])[inside] <= lsb / 1.2)
        assert block.overload[1, 3] and block.overload.sum() == 1  # at the ±10 V rail
        lg.set_calibration(Calibration(zero_v=(0.0,) * 4, span_kg_per_v=(1.0, 2.0, 3.0, 0.5)))
        clock.advance(8 / 500.0)
        np.testing.assert_allclose(lg.read(timeout_s=1.0).kg[0], np.array([1.0, 2.0, 3.0, 0.5]) * analog[0],
                                   atol=3 * lsb)
        with pytest.raises(ValueError):
            lg.set_calibration(Calibration(zero_v=(0.0,), span_kg_per_v=(1.0,)))
    finally:
        lg.disconnect()


# --- codes -------------------------------------------------------------------------------------------------------
FULL_SCALE = {10: 10.0, 5: 5.0, 2: 2.0, 1: 1.0}
RANGE_NAME = {10: "BIP10VOLTS", 5: "BIP5VOLTS", 2: "BIP2VOLTS", 1: "BIP1VOLTS"}
GAIN = {10: 0, 5: 1, 2: 3, 1: 5}  # AiUsb1608fsPlus.cpp:251-275


def sweep(range_v):
    """Load cells whose volts sweep each channel, out of phase, a little beyond both rails (noise off), as a function
    of the sample times: two runs of the stand-in started at the same clock time see the same signal."""
    fs = FULL_SCALE[range_v]

    def kg(t):
        phase = 2 * np.pi * 5.0 * (t[:, None] - 1000.0) + np.arange(4)
        return (1.03 * fs * np.sin(phase) - np.array([0.012, -0.020, 0.006, 0.015])) / 1.2

    return LoadCells(kg, noise_v=0.0)


def scaled_scan(range_v, first_channel, n, cal_memory):
    """What MCC's package gives from a plain (flags DEFAULT, scaled) continuous scan of first_channel..+3 at RATE for
    n scans, with the codes behind it: a fresh stand-in whose device has the calibration EEPROM `cal_memory` and sees
    `sweep` on those channels, its clock started where the other test's was."""
    clock = ManualClock()
    cells = sweep(range_v)
    cells.wiring = tuple(first_channel + c for c in range(4))
    dev = Usb1608fsPlus(clock=clock, cells=cells)
    dev.cal_memory[:] = cal_memory
    lib = FakeLibUldaq([dev])
    with uldaq_over(lib) as ul:
        daq = ul.DaqDevice(ul.get_daq_device_inventory(ul.InterfaceType.USB)[0])
        try:
            daq.connect()
            ai = daq.get_ai_device()
            buf = ul.create_float_buffer(4, 1000)
            ai.a_in_scan(first_channel, first_channel + 3, ul.AiInputMode.SINGLE_ENDED,
                         getattr(ul.Range, RANGE_NAME[range_v]), 1000, RATE, ul.ScanOption.CONTINUOUS,
                         ul.AInScanFlag.DEFAULT, buf)
            scans(clock, n)
            status, xfer = ai.get_scan_status()
            assert status == ul.ScanStatus.RUNNING and xfer.current_scan_count == n
            ai.scan_stop()
            return np.ctypeslib.as_array(buf)[:4 * n].reshape(n, 4).copy(), lib.last_scan().codes[:n].copy()
        finally:
            daq.disconnect()
            daq.release()


def test_the_driver_reads_the_raw_codes_and_applies_the_factory_calibration(ul, lib, logger, clock):
    """NOSCALEDATA alone would give calibrated counts, fractional and unclipped (AiUsbBase.cpp:254-265); with
    NOCALIBRATEDATA too libuldaq writes the device's own codes (:250-251), and the driver applies the factory
    coefficients it read from MR_CAL, as libuldaq would have: volts per code = cal_slope·lsb, zero =
    (32768 − cal_offset) / cal_slope (AiDevice.cpp:368, 379-380)."""
    logger.start_scan(RATE)
    scan = lib.last_scan()
    assert scan.flags == ul.AInScanFlag.NOSCALEDATA | ul.AInScanFlag.NOCALIBRATEDATA
    assert "ulMemRead" in lib.calls[:lib.calls.index("ulAInScan")]
    scans(clock, 40)
    block = logger.read(timeout_s=1.0)
    assert block.adc is not None and block.adc.codes.dtype == np.uint16
    np.testing.assert_array_equal(block.adc.codes, scan.codes[:40])
    np.testing.assert_array_equal(block.adc.codes, scan.data[:40])  # what libuldaq wrote: the codes themselves
    assert np.array_equal(block.adc.to_volts(), block.volts)        # volts are the codes' volts, bit for bit
    np.testing.assert_array_equal(block.kg, logger.calibration.to_kg(block.volts))
    cal = lib.device.cal[8 * GAIN[10] + np.arange(4)]
    lsb = 20.0 / 2**16
    np.testing.assert_array_equal(block.adc.volts_per_code, cal[:, 0] * lsb)
    np.testing.assert_array_equal(block.adc.zero, (32768.0 - cal[:, 1]) / cal[:, 0])


@pytest.mark.parametrize("range_v, first_channel", [(10, 0), (5, 2), (2, 4), (1, 1)])
def test_volts_from_codes_are_what_a_scaled_scan_gives_for_the_same_signal(ul, lib, clock, range_v, first_channel):
    """The same signal through a plain scaled scan (MCC's package, flags DEFAULT) on a twin stand-in: the driver's
    volts agree to VOLTS_TOL_V, over the whole range and past both rails, where the ADC clips and the calibrated
    value lies beyond ±FS; the stand-in's twin sees the same codes."""
    n = 992  # 124 transfers of 8 scans, inside a 1000-scan buffer
    cells = sweep(range_v)
    cells.wiring = tuple(first_channel + c for c in range(4))
    lib.devices[0] = Usb1608fsPlus(clock=clock, cells=cells)
    lg = UldaqLogger(range_v=range_v, first_channel=first_channel, buffer_s=1.0)
    lg.connect()
    try:
        lg.start_scan(RATE)
        scans(clock, n)
        block = lg.read(timeout_s=1.0)
    finally:
        lg.disconnect()
    assert len(block) == n
    twin_volts, twin_codes = scaled_scan(range_v, first_channel, n, lib.device.cal_memory)
    np.testing.assert_array_equal(block.adc.codes, twin_codes)
    assert {0, 65535} <= set(np.unique(block.adc.codes)) and block.overload.any()
    fs = FULL_SCALE[range_v]
    assert twin_volts.max() > fs or twin_volts.min() < -fs  # calibrated, not clipped (AiUsbBase.cpp:256-265)
    err = np.abs(block.volts - twin_volts).max()
    assert err <= VOLTS_TOL_V
    assert err <= 4 * np.spacing(fs)  # in fact at most one unit in the last place of FS


def test_a_run_stores_the_drivers_codes_and_gives_back_its_volts_bit_for_bit(ul, lib, logger, clock):
    """orchestrator.runformat.loads.encode keeps the codes (no float32 `volts`, no `kg`) and decode, through the
    saved .npz, gives back the driver's float64 volts and kg to the last bit."""
    cal = Calibration(zero_v=(0.61, 0.58, 0.61, 0.62), span_kg_per_v=(0.83, 0.84, 0.82, 0.85))
    logger.set_calibration(cal)
    rate = logger.start_scan(RATE)
    blocks = []
    for n in (16, 56, 24):
        scans(clock, n)
        blocks.append(logger.read(timeout_s=1.0))
    out = loads.encode(blocks, rate, logger.calibration)
    assert "codes" in out and "volts" not in out and "kg" not in out
    assert out["codes"].dtype == np.uint16
    got = loads.decode(loads.from_npz(loads.to_npz(out)))
    s = LoadSamples.concat(blocks)
    assert got.volts.dtype == np.float64 and got.volts.tobytes() == s.volts.tobytes()
    assert got.kg.tobytes() == s.kg.tobytes()
    np.testing.assert_array_equal(got.overload, s.overload)
    np.testing.assert_allclose(got.time_s, s.time_s, rtol=0, atol=loads.TIME_TOL_S)


def test_a_device_without_a_factory_calibration_is_refused_and_released(ul, lib):
    """An erased EEPROM (0xFF: float32 NaN) gives no coefficients to turn codes into volts."""
    lib.device.cal_memory[:] = b"\xff" * len(lib.device.cal_memory)
    lg = UldaqLogger()
    with pytest.raises(DeviceFault) as e:
        lg.connect()
    assert e.value.code == "BAD_CALIBRATION" and not e.value.recoverable and "MR_CAL" in str(e.value)
    assert not lg.connected and lib.open_handles() == []


def test_values_that_are_not_codes_are_a_fault(ul, lib, logger, clock, monkeypatch):
    logger.start_scan(RATE)
    scan = lib.last_scan()
    monkeypatch.setattr(scan, "convert", lambda codes, flags: codes + 0.25)  # e.g. a custom scale set elsewhere
    scans(clock, 8)
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "BAD_DATA" and not e.value.recoverable and lib.calls[-1] == "ulAInScanStop"


def test_the_stand_in_honours_the_scan_flags_as_libuldaq_does(ul, lib, clock):
    """Per AiUsbBase.cpp:250-268 and AiDevice.cpp:353-401, for the same codes: no flag, calibrated volts;
    NOSCALEDATA, calibrated counts (fractional, not clipped); NOCALIBRATEDATA, code·lsb − FS; both, the codes."""
    lib.devices[0] = Usb1608fsPlus(clock=clock, cells=sweep(10))
    dev = ul.DaqDevice(ul.get_daq_device_inventory(ul.InterfaceType.USB)[0])
    f = ul.AInScanFlag
    got = {}
    try:
        dev.connect()
        ai = dev.get_ai_device()
        for flags in (f.DEFAULT, f.NOSCALEDATA, f.NOCALIBRATEDATA, f.NOSCALEDATA | f.NOCALIBRATEDATA):
            buf = ul.create_float_buffer(4, 200)
            ai.a_in_scan(0, 3, ul.AiInputMode.SINGLE_ENDED, ul.Range.BIP10VOLTS, 200, RATE,
                         ul.ScanOption.CONTINUOUS, flags, buf)
            scans(clock, 192)
            ai.get_scan_status()
            ai.scan_stop()
            scan = lib.last_scan()
            got[int(flags)] = (np.ctypeslib.as_array(buf)[:4 * 192].reshape(192, 4).copy(), scan.codes[:192].copy())
    finally:
        dev.disconnect()
        dev.release()
    cal = lib.device.cal[np.arange(4)]
    lsb = 20.0 / 2**16
    for flags, (data, codes) in got.items():
        raw = codes.astype(float)
        expected = {0: cal[:, 0] * lsb * raw + (cal[:, 1] * lsb - 10.0), 1: cal[:, 0] * raw + cal[:, 1],
                    2: lsb * raw - 10.0, 3: raw}[flags]
        np.testing.assert_array_equal(data, expected)
    counts, codes = got[1]
    assert np.any(counts != np.rint(counts)) and {0, 65535} <= set(np.unique(codes))
    assert counts.min() < 0 or counts.max() > 65535  # AiUsbBase.cpp:256-265: the clip is commented out


def test_the_stand_in_reads_the_calibration_eeprom_as_libuldaq_does(ul, lib):
    """ulMemRead (DaqDevice.cpp:685-730, UsbDaqDevice.cpp:701-745) on MR_CAL, 768 bytes (Usb1608fsPlus.cpp:38)."""
    dev = ul.DaqDevice(ul.get_daq_device_inventory(ul.InterfaceType.USB)[0])
    try:
        with pytest.raises(ul.ULException) as e:
            dev.mem_read(ul.MemRegion.CAL, 0, 512)
        assert e.value.error_code == ul.ULError.NO_CONNECTION_ESTABLISHED
        dev.connect()
        assert dev.mem_read(ul.MemRegion.CAL, 0, 768) == lib.device.cal_memory
        assert dev.mem_read(ul.MemRegion.CAL, 500, 20) == lib.device.cal_memory[500:520]
        for region, address, count, code in [(ul.MemRegion.CAL, 760, 16, ul.ULError.BAD_MEM_ADDRESS),
                                             (ul.MemRegion.CAL, 768, 1, ul.ULError.BAD_MEM_ADDRESS),
                                             (ul.MemRegion.SETTINGS, 0, 8, ul.ULError.BAD_MEM_REGION)]:
            with pytest.raises(ul.ULException) as e:
                dev.mem_read(region, address, count)
            assert e.value.error_code == code
        assert MR_CAL == ul.MemRegion.CAL
        lib.device.unplug()
        with pytest.raises(ul.ULException) as e:
            dev.mem_read(ul.MemRegion.CAL, 0, 512)
        assert e.value.error_code == ul.ULError.DEV_NOT_CONNECTED
    finally:
        dev.disconnect()
        dev.release()


# --- a missing library --------------------------------------------------------------------------------------------
@pytest.fixture
def no_uldaq(monkeypatch):
    """No uldaq module imported, and whatever a failed import leaves behind removed again afterwards."""
    for k in [k for k in sys.modules if k == "uldaq" or k.startswith("uldaq.")]:
        monkeypatch.delitem(sys.modules, k)
    yield
    for k in [k for k in sys.modules if k == "uldaq" or k.startswith("uldaq.")]:
        del sys.modules[k]


def test_a_missing_package_says_how_to_install(no_uldaq, monkeypatch):
    monkeypatch.setitem(sys.modules, "uldaq", None)  # import uldaq → ImportError
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "NO_LIBRARY" and "pip install 'uldaq>=1.2'" in str(e.value) and "libuldaq" in str(e.value)


def test_a_missing_libuldaq_says_how_to_install(no_uldaq, monkeypatch, tmp_path):
    """The real package, and a library path where there is none: uldaq's CDLL() raises OSError at import."""
    missing = str(tmp_path / "libuldaq.so")
    real = ctypes.util.find_library
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: missing if name == "uldaq" else real(name))
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "NO_LIBRARY" and missing in str(e.value) and "./configure" in str(e.value)
    assert isinstance(e.value.__cause__, OSError) and not os.path.exists(missing)


# --- a real device ------------------------------------------------------------------------------------------------
@pytest.mark.hardware
def test_real_device_scans_four_channels():
    lg = UldaqLogger(range_v=10)
    lg.connect(timeout_s=5.0)
    try:
        rate = lg.start_scan(1000.0)
        assert abs(rate - 1000.0) < 1.0
        block = lg.read(timeout_s=2.0)
        more = lg.read(timeout_s=2.0)
        assert block.volts.shape[1] == 4 and len(more) > 0
        assert np.all(np.abs(block.volts) <= 10.0)
        assert block.adc is not None and block.adc.codes.dtype == np.uint16  # the device's own codes
        assert np.array_equal(block.adc.to_volts(), block.volts)
        assert more.time_s[0] > block.time_s[-1]
        lg.stop_scan()
    finally:
        lg.disconnect()


@pytest.mark.hardware
def test_real_device_restarts_after_a_deliberate_overrun():
    lg = UldaqLogger(range_v=10, buffer_s=0.05)
    lg.connect(timeout_s=5.0)
    try:
        lg.start_scan(10_000.0)
        import time
        time.sleep(0.5)  # ten times the buffer: the host cannot keep up
        with pytest.raises(DeviceFault) as e:
            lg.read(timeout_s=2.0)
        assert e.value.code == "OVERRUN"
        lg.start_scan(1000.0)
        assert len(lg.read(timeout_s=2.0)) > 0
    finally:
        lg.disconnect()
