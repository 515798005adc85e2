"""The CAN load logger against the simulated amplifier on python-can's virtual bus: the frames it sends, readings
and their time base, tare, a stuck and a silent channel, lost frames, a sensor error, a missing node."""

import itertools
import struct

import can
import numpy as np
import pytest

from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.loadlogger.can import CanLoadLogger
from drivers.loadlogger.can_sim import SimCanAmplifier
from orchestrator.processing import stuck_channels

_channels = itertools.count()
NODE = 0x21


@pytest.fixture
def channel():
    return f"pspd-test-can-{next(_channels)}"


@pytest.fixture
def amp(channel):
    a = SimCanAmplifier(channel=channel, node_id=NODE, loads_kg=(0.3, 0.5, 0.7, 0.9), heartbeat_s=0.02)
    a.start()
    yield a
    a.close()


@pytest.fixture
def logger(amp, channel):
    lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE)
    lg.connect(timeout_s=5.0)
    yield lg
    lg.disconnect()


def collect(lg, n: int, timeout_s: float = 10.0):
    """Read until at least n samples have come (each read waits for the next ones)."""
    blocks, got = [], 0
    while got < n:
        b = lg.read(timeout_s=timeout_s)
        blocks.append(b)
        got += len(b)
    from drivers.types import LoadSamples

    return LoadSamples.concat(blocks)


def test_readings_scaling_and_time_base(amp, logger):
    assert logger.identity()["serial"] == "5EED1234" and logger.state == 0x7F  # pre-operational after connect
    with pytest.raises(AlreadyConnected):
        logger.connect()
    assert logger.start_scan(200.0) == 200.0
    s = collect(logger, 60)
    assert s.kg.shape[1] == 4 and s.volts.shape == s.kg.shape
    np.testing.assert_allclose(s.kg.mean(axis=0), [0.3, 0.5, 0.7, 0.9], atol=2e-4)  # digits of 0.1 g
    assert np.all(np.abs(np.round(s.volts / 1e-4) - s.volts / 1e-4) < 1e-6)  # whole digits
    steps = np.diff(s.time_s)  # counter × period on one time base (its anchor settles on the lowest latency)
    assert np.all(steps > 0) and np.median(steps) == pytest.approx(0.005, abs=1e-9)
    assert not s.overload.any()
    logger.stop_scan()
    logger.read(timeout_s=1.0)  # what was still in flight
    assert len(logger.read(timeout_s=1.0)) == 0  # stopped: nothing new, no wait


def test_the_frames_the_driver_sends(amp, logger, channel):
    spy = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        logger.start_scan(500.0)
        logger.tare(cell=2)
        logger.stop_scan()
        seen = []
        while len(seen) < 4 and (m := spy.recv(timeout=2.0)) is not None:  # heartbeats keep coming: count
            if m.arbitration_id in (0x000, 0x600 + NODE):
                seen.append((m.arbitration_id, bytes(m.data)))
    finally:
        spy.shutdown()
    assert seen == [
        (0x600 + NODE, bytes([0x23, 0x10, 0x21, 0x00]) + struct.pack("<I", 2000)),  # period 2000 µs
        (0x000, bytes([0x01, NODE])),                                                 # NMT start
        (0x600 + NODE, bytes([0x2F, 0x00, 0x21, 0x02, 0x01, 0, 0, 0])),               # tare cell 2
        (0x000, bytes([0x80, NODE])),                                                 # NMT pre-operational
    ]


def test_tare_zeroes_all_cells_or_one(amp, logger):
    logger.start_scan(200.0)
    collect(logger, 5)
    logger.tare()
    logger.read(timeout_s=1.0)  # samples from before the tare's reply
    np.testing.assert_allclose(collect(logger, 20).kg.mean(axis=0), 0.0, atol=2e-4)
    amp.loads_kg = amp.loads_kg + [0.0, 1.0, 0.0, 0.25]
    collect(logger, 5)
    logger.tare(cell=2)
    logger.read(timeout_s=1.0)
    np.testing.assert_allclose(collect(logger, 20).kg.mean(axis=0), [0.0, 0.0, 0.0, 0.25], atol=3e-4)
    with pytest.raises(ValueError):
        logger.tare(cell=5)


def test_a_stuck_channel_repeats_one_value_and_the_orchestrator_flags_it(amp, logger):
    logger.start_scan(500.0)
    collect(logger, 5)
    amp.freeze(3)
    logger.read(timeout_s=1.0)
    s = collect(logger, 80)
    assert stuck_channels(s.volts) == [3]
    assert np.ptp(s.volts[:, 2]) == 0 and np.ptp(s.volts[:, 1]) > 0


def test_a_silent_channel_is_a_stuck_channel_fault(amp, logger):
    logger.start_scan(500.0)
    collect(logger, 5)
    amp.silence(2)
    with pytest.raises(DeviceFault) as e:
        for _ in range(100):
            logger.read(timeout_s=0.2)
    assert e.value.code == "STUCK_CHANNEL" and "cell 2" in str(e.value) and e.value.recoverable


def test_lost_frames_are_an_overrun_and_a_restart_recovers(amp, logger):
    logger.start_scan(500.0)
    collect(logger, 5)
    amp.lose(3)
    with pytest.raises(DeviceFault) as e:
        for _ in range(100):
            logger.read(timeout_s=1.0)
    assert e.value.code == "OVERRUN"
    logger.stop_scan()
    logger.start_scan(500.0)
    assert len(collect(logger, 10)) >= 10


def test_a_sensor_error_is_a_fault(amp, logger):
    logger.start_scan(500.0)
    collect(logger, 5)
    amp.sensor_error(4)
    with pytest.raises(DeviceFault) as e:
        for _ in range(100):
            logger.read(timeout_s=1.0)
    assert e.value.code == "SENSOR_ERROR" and "[4]" in str(e.value)


def test_overload_calibration_and_limits(amp, logger):
    amp.loads_kg = np.array([0.3, 8.0, 0.3, 0.3])
    logger.set_calibration(logger.calibration.__class__(zero_v=(0.3, 0.0, 0.3, 0.0), span_kg_per_v=(1, 1, 2, 1)))
    logger.start_scan(200.0)
    s = collect(logger, 10)
    assert s.overload[:, 1].all() and not s.overload[:, [0, 2, 3]].any()  # the amplifier's OVERLOAD bit
    np.testing.assert_allclose(s.kg.mean(axis=0), [0.0, 8.0, 0.0, 0.3], atol=5e-4)
    with pytest.raises(DeviceFault) as e:
        logger.start_scan(200.0)
    assert e.value.code == "ALREADY_ACTIVE"
    logger.stop_scan()
    with pytest.raises(LimitViolation):
        logger.start_scan(5000.0)
    with pytest.raises(DeviceFault) as e:
        logger._sdo_write(0x2200, 0, 1, 1)  # an object the node does not have
    assert e.value.code == "SDO_ABORT" and "06020000" in str(e.value)


def test_no_node_on_the_bus_times_out_and_a_bad_interface_is_typed(channel):
    lg = CanLoadLogger(interface="virtual", channel=channel, node_id=5)
    with pytest.raises(NotConnected):
        lg.read()
    with pytest.raises(DriverTimeout):
        lg.connect(timeout_s=0.2)
    assert not lg.connected
    with pytest.raises(DeviceFault) as e:
        CanLoadLogger(interface="socketcan", channel="pspd-no-such-can").connect(timeout_s=0.2)
    assert e.value.code == "CAN_OPEN_FAILED"
