"""The USB-1608FS-Plus driver against a stand-in of the uldaq API (tests/drivers/loadlogger/fake_uldaq.py): discovery
by product id, the continuous scan, circular-buffer reads, overrun, calibration, a missing library; and, marked
`hardware`, the same against a real device (pytest --run-hardware)."""

import sys

import numpy as np
import pytest

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.loadlogger.uldaq import UldaqLogger
from drivers.types import Calibration
from tests.drivers.loadlogger.fake_uldaq import DaqDeviceDescriptor, FakeBoard, FakeUldaq, volts


@pytest.fixture
def board():
    return FakeBoard()


@pytest.fixture
def logger(board):
    lg = UldaqLogger(api=FakeUldaq(board), buffer_s=0.1)
    lg.connect()
    yield lg
    lg.disconnect()


def test_finds_the_device_by_product_id_among_others(board):
    board.others = (DaqDeviceDescriptor("USB-1208LS", 0x7A, "0000AAAA", "USB-1208LS"),)
    lg = UldaqLogger(api=FakeUldaq(board))
    lg.connect()
    assert lg.connected and board.open_devices == 1
    ident = lg.identity()
    assert ident["backend"] == "uldaq" and ident["serial"] == "01ABCDEF" and ident["product_id"] == "0x00EA"
    with pytest.raises(AlreadyConnected):
        lg.connect()
    lg.disconnect()
    assert not lg.connected and board.open_devices == 0 and ("release",) in board.log


def test_not_found_ambiguous_and_no_permission_are_clear(board):
    with pytest.raises(DeviceFault) as e:
        UldaqLogger(api=FakeUldaq(board, attached=False)).connect()
    assert e.value.code == "NOT_FOUND" and not e.value.recoverable
    with pytest.raises(DeviceFault) as e:
        UldaqLogger(api=FakeUldaq(board), unique_id="99999999").connect()
    assert e.value.code == "NOT_FOUND" and "01ABCDEF" in str(e.value)  # it says what it saw
    twin = FakeBoard()
    board.others = (twin.descriptor,)
    with pytest.raises(DeviceFault) as e:
        UldaqLogger(api=FakeUldaq(board)).connect()
    assert e.value.code == "AMBIGUOUS"
    board.others = ()
    board.no_permission = True
    with pytest.raises(DeviceFault) as e:
        UldaqLogger(api=FakeUldaq(board)).connect()
    assert e.value.code == "UL_USB_DEV_NO_PERMISSION" and "udev" in str(e.value)
    assert board.open_devices == 0


def test_continuous_scan_of_four_channels_at_a_rate_and_range(board, logger):
    with pytest.raises(NotConnected):
        UldaqLogger(api=FakeUldaq(board)).start_scan(100.0)
    rate = logger.start_scan(1000.0)
    assert rate == 1000.0
    name, low, high, rng, per_channel, asked = board.log[-1]
    assert (name, low, high, rng, asked) == ("a_in_scan", 0, 3, "BIP10VOLTS", 1000.0)
    assert per_channel == 100  # buffer_s = 0.1 s
    with pytest.raises(DeviceFault) as e:
        logger.start_scan(1000.0)
    assert e.value.code == "ALREADY_ACTIVE"
    logger.stop_scan()
    with pytest.raises(LimitViolation):
        logger.start_scan(2e5)  # above 100 kS/s per channel
    with pytest.raises(ValueError):
        UldaqLogger(range_v=3)


def test_reads_follow_the_circular_buffer_across_its_wrap(board, logger):
    logger.start_scan(1000.0)
    got = []
    for n in (30, 80, 99, 1, 64):  # 100 slots: the second read already wraps
        board.advance(n)
        block = logger.read(timeout_s=1.0)
        assert len(block) == n and block.volts.shape == (n, 4)
        got.append(block)
    k = np.arange(30 + 80 + 99 + 1 + 64)
    volts_all = np.concatenate([b.volts for b in got])
    np.testing.assert_allclose(volts_all, [[volts(i, c) for c in range(4)] for i in k])
    times = np.concatenate([b.time_s for b in got])
    np.testing.assert_allclose(np.diff(times), 1e-3)  # index / actual rate on one time base
    assert not np.concatenate([b.overload for b in got]).any()


def test_unread_samples_beyond_the_buffer_are_an_overrun(board, logger):
    logger.start_scan(1000.0)
    board.advance(101)
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "OVERRUN" and ("scan_stop",) in board.log
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "NO_SCAN"
    logger.start_scan(1000.0)  # what the orchestrator does after an overrun
    board.advance(5)
    assert len(logger.read(timeout_s=1.0)) == 5


def test_a_device_overrun_is_an_overrun(board, logger):
    logger.start_scan(1000.0)
    board.advance(10)
    logger.read(timeout_s=1.0)
    board.inject_overrun()
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "OVERRUN"


def test_no_new_samples_times_out_and_unplugging_is_final(board, logger):
    logger.start_scan(1000.0)
    with pytest.raises(DriverTimeout):
        logger.read(timeout_s=0.05)
    board.unplugged = True
    with pytest.raises(DeviceFault) as e:
        logger.read(timeout_s=1.0)
    assert e.value.code == "CONNECTION_LOST" and not e.value.recoverable


def test_calibration_zero_and_span_per_channel_and_overload(board):
    board.signal = lambda k, c: 10.5 if (c == 3 and k == 2) else 1.0 + 0.5 * c
    cal = Calibration(zero_v=(1.0, 1.5, 2.0, 2.5), span_kg_per_v=(2.0, 4.0, 1.0, 8.0))
    lg = UldaqLogger(api=FakeUldaq(board), calibration=cal)
    lg.connect()
    try:
        assert lg.calibration == cal
        lg.start_scan(500.0)
        board.advance(4)
        block = lg.read(timeout_s=1.0)
        np.testing.assert_allclose(block.kg[0], 0.0)  # each channel's zero
        lg.set_calibration(Calibration(zero_v=(0.0,) * 4, span_kg_per_v=(1.0, 2.0, 3.0, 0.5)))
        board.advance(1)
        np.testing.assert_allclose(lg.read(timeout_s=1.0).kg[0], [1.0, 3.0, 6.0, 1.25])
        assert block.overload[2, 3] and block.overload.sum() == 1  # clipped at the ±10 V rail
        with pytest.raises(ValueError):
            lg.set_calibration(Calibration(zero_v=(0.0,), span_kg_per_v=(1.0,)))
    finally:
        lg.disconnect()


def test_a_missing_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "uldaq", None)  # import uldaq → ImportError
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "NO_LIBRARY" and "pip install 'uldaq>=1.2'" in str(e.value) and "libuldaq" in str(e.value)


def test_a_missing_libuldaq_says_how_to_install(monkeypatch, tmp_path):
    pkg = tmp_path / "uldaq"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(  # what uldaq does when CDLL('libuldaq.so') fails
        "raise OSError('libuldaq.so: cannot open shared object file: No such file or directory')\n")
    monkeypatch.delitem(sys.modules, "uldaq", raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(DeviceFault) as e:
        UldaqLogger().connect()
    assert e.value.code == "NO_LIBRARY" and "libuldaq.so" in str(e.value) and "./configure" in str(e.value)
    assert "uldaq" not in sys.modules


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
