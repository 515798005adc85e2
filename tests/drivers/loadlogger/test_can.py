"""The CAN load logger against the simulated amplifier on python-can's virtual bus: the frames it sends, readings
and their time base, tare, a stuck and a silent channel, lost frames, a sensor error, a missing node; the socketcan
interface checks (bitrate, down, bus-off) on iproute2's JSON; a node without heartbeats; size-less SDO uploads
(0x42); a lost link (the bus going away, the node powered off or restarted) and connecting again."""

import itertools
import json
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
    with pytest.raises(DeviceFault) as e:  # `ip` says: Device "pspd-nosuchcan" does not exist.
        CanLoadLogger(interface="socketcan", channel="pspd-nosuchcan").connect(timeout_s=0.2)
    assert e.value.code == "CAN_OPEN_FAILED" and "pspd-nosuchcan" in str(e.value)
    with pytest.raises(ValueError, match="network interface name"):
        CanLoadLogger(interface="socketcan", channel="can0; reboot")


# --- socketcan: the interface's bitrate and state, from `ip -details -json link show dev <channel>` ------------------
# No CAN or vcan interface can be made on this machine (`ip link add dev vcan0 type vcan`: "Error: Unknown device
# type."; AF_CAN sockets: errno 97), so these samples are assembled from what iproute2 prints, not captured: the
# link object and its "flags", "operstate", "linkinfo"/"info_kind"/"info_data" (iproute2 v6.1.0 ip/ipaddress.c:86,
# 135, 238-256) and the CAN part of info_data (ip/iplink_can.c:431 "state", 438-444 "berr_counter", 448-452
# "restart_ms", 455-470 "bittiming" with "bitrate" and the sample point as a string, 507 "bittiming_bitrate" for a
# controller with fixed bitrates, 633 "clock"). The timing figures are consistent (a gs_usb adapter at 48 MHz: brp 6
# → tq 125 ns; 1 + 6 + 7 + 2 = 16 tq = 2 µs a bit = 500 kbit/s; sample point 14/16 = 0.875). On a lab machine,
# `ip -details -json link show dev can0` of the real adapter can replace them.
def ip_link(ifname="can0", *, kind="can", up=True, bitrate=500_000, state="ERROR-ACTIVE", fixed=False) -> str:
    link = {"ifindex": 4, "ifname": ifname, "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
            "mtu": 16, "qdisc": "pfifo_fast", "operstate": "UP" if up else "DOWN", "linkmode": "DEFAULT",
            "group": "default", "txqlen": 10, "link_type": "can" if kind == "can" else "none", "promiscuity": 0,
            "allmulti": 0, "min_mtu": 0, "max_mtu": 0, "linkinfo": {"info_kind": kind}, "num_tx_queues": 1,
            "num_rx_queues": 1, "gso_max_size": 65536, "gso_max_segs": 65535}
    if kind == "can":
        data = {"state": state, "berr_counter": {"tx": 0, "rx": 0}, "restart_ms": 0}
        if fixed:
            data.update(bittiming_bitrate=bitrate or 0, bitrate_const=[125000, 250000, 500000, 1000000])
        else:
            data["bittiming"] = {"bitrate": bitrate or 0, "sample_point": "0.875", "tq": 125, "prop_seg": 6,
                                 "phase_seg1": 7, "phase_seg2": 2, "sjw": 1, "brp": 6}
            data["bittiming_const"] = {"name": "gs_usb", "tseg1": {"min": 1, "max": 16}, "tseg2": {"min": 1, "max": 8},
                                       "sjw": {"min": 1, "max": 4}, "brp": {"min": 1, "max": 1024}, "brp_inc": 1}
        data["clock"] = 48_000_000
        link["linkinfo"]["info_data"] = data
    return json.dumps([link])


def test_parse_ip_link_reads_bitrate_state_and_kind():
    from drivers.loadlogger.can import CanLink, parse_ip_link

    assert parse_ip_link(ip_link(), "can0") == CanLink("can0", "can", True, 500_000, "ERROR-ACTIVE")
    assert parse_ip_link(ip_link(bitrate=1_000_000, fixed=True), "can0").bitrate == 1_000_000  # bittiming_bitrate
    down = parse_ip_link(ip_link(up=False, bitrate=0, state="STOPPED"), "can0")
    assert not down.up and down.bitrate is None and down.state == "STOPPED"
    assert parse_ip_link(ip_link("vcan0", kind="vcan"), "vcan0") == CanLink("vcan0", "vcan", True, None, None)
    with pytest.raises(ValueError, match="does not describe can1"):
        parse_ip_link(ip_link(), "can1")
    with pytest.raises(ValueError, match="no JSON"):
        parse_ip_link("can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16", "can0")


class IpStub:
    """`ip` for the driver: the output given, and the arguments it was run with."""

    def __init__(self, out: str | BaseException) -> None:
        self.out, self.calls = out, []

    def __call__(self, args, timeout_s):
        self.calls.append((list(args), timeout_s))
        if isinstance(self.out, BaseException):
            raise self.out
        return self.out


def test_socketcan_bitrate_is_checked_against_the_interface_not_passed_to_python_can(amp, channel):
    ip = IpStub(ip_link("can0", bitrate=500_000))
    lg = CanLoadLogger(interface="socketcan", channel="can0", bitrate=1_000_000, node_id=NODE,
                       bus_factory=amp.bus_factory, ip_runner=ip)
    with pytest.raises(DeviceFault) as e:
        lg.connect(timeout_s=5.0)
    assert e.value.code == "BITRATE_MISMATCH" and not e.value.recoverable
    assert "500000" in str(e.value) and "sudo ip link set can0 up type can bitrate 1000000" in str(e.value)
    assert amp.bus_requests == [] and not lg.connected  # refused before the bus was opened
    assert ip.calls[0][0] == ["-details", "-json", "link", "show", "dev", "can0"] and 0 < ip.calls[0][1] <= 2.0

    ip.out = ip_link("can0", bitrate=1_000_000)
    lg.connect(timeout_s=5.0)
    try:
        assert "bitrate" not in amp.bus_requests[-1]  # SocketcanBus would drop it into **kwargs unused
        assert amp.bus_requests[-1]["interface"] == "socketcan"
        assert lg.identity()["interface_bitrate"] == 1_000_000
    finally:
        lg.disconnect()


@pytest.mark.parametrize(("out", "code", "fix"), [
    (ip_link(up=False, bitrate=0, state="STOPPED"), "CAN_DOWN", "sudo ip link set can0 up type can bitrate 1000000"),
    (ip_link(bitrate=1_000_000, state="BUS-OFF"), "BUS_OFF", "termination"),
    (OSError("the `ip` command (iproute2) is not installed"), "BITRATE_UNKNOWN", "remove `bitrate`"),
    (LookupError('Device "can0" does not exist.'), "CAN_OPEN_FAILED", "plugged in"),
    (LookupError('Option "-json" is unknown, try "ip -help".'), "BITRATE_UNKNOWN", "4.14 or later"),
])
def test_socketcan_interface_problems_name_their_fix(out, code, fix):
    lg = CanLoadLogger(interface="socketcan", channel="can0", bitrate=1_000_000, ip_runner=IpStub(out),
                       bus_factory=lambda **kw: pytest.fail("the bus must not be opened"))
    with pytest.raises(DeviceFault) as e:
        lg.connect(timeout_s=1.0)
    assert e.value.code == code and fix in str(e.value) and not e.value.recoverable


def test_a_vcan_interface_has_no_bitrate_to_check(amp):
    lg = CanLoadLogger(interface="socketcan", channel="vcan0", bitrate=1_000_000, node_id=NODE,
                       bus_factory=amp.bus_factory, ip_runner=IpStub(ip_link("vcan0", kind="vcan")))
    lg.connect(timeout_s=5.0)
    assert lg.identity()["interface_bitrate"] is None
    lg.disconnect()


# --- heartbeat producer time 0 and size-less uploads ---------------------------------------------------------------
def test_a_node_without_heartbeats_is_found_by_sdo(channel):
    with SimCanAmplifier(channel=channel, node_id=NODE, heartbeat_s=0):
        lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE)
        lg.connect(timeout_s=5.0)
        try:
            assert lg.identity()["serial"] == "5EED1234" and lg.identity()["heartbeat_ms"] == 0
            assert lg.start_scan(200.0) == 200.0
            assert len(collect(lg, 10)) >= 10
        finally:
            lg.disconnect()


def test_heartbeat_ms_is_written_to_0x1017(channel):
    with SimCanAmplifier(channel=channel, node_id=NODE, heartbeat_s=0) as amp:
        lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE, heartbeat_ms=20)
        lg.connect(timeout_s=5.0)
        try:
            assert amp.heartbeat_ms == 20 and lg.identity()["heartbeat_ms"] == 20
            assert lg.state == 0x7F  # heartbeats come now
            assert lg._sdo_read(0x1017, 0, size=2) == 20
            with pytest.raises(DeviceFault) as e:
                lg._sdo_write(0x1017, 0, 20, 4)  # 0x1017 is UNSIGNED16: a 4-byte write is refused
            assert e.value.code == "SDO_ABORT" and "06070010" in str(e.value)
        finally:
            lg.disconnect()


def test_expedited_uploads_without_size_are_read(channel):
    with SimCanAmplifier(channel=channel, node_id=NODE, sdo_size_indicated=False, serial=0x0BADCAFE) as amp:
        spy = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE)
            lg.connect(timeout_s=5.0)
            try:
                assert lg.identity()["serial"] == "0BADCAFE" and lg.identity()["heartbeat_ms"] == 50
                lg.start_scan(250.0)
                assert lg._sdo_read(0x2110, 0, size=4) == 4000
            finally:
                lg.disconnect()
            replies = []
            while (m := spy.recv(timeout=0)) is not None:
                if m.arbitration_id == 0x580 + NODE and m.data[0] != 0x60:
                    replies.append(m.data[0])
            assert replies and set(replies) == {0x42}
        finally:
            spy.shutdown()
    assert amp.period_us == 4000


def test_upload_value_follows_the_command_byte():
    from drivers.loadlogger.can import upload_value

    head = bytes([0x17, 0x10, 0x00])
    assert upload_value(bytes([0x4B]) + head + bytes([0x14, 0x00, 0xEE, 0xEE]), 2) == 20    # 2 bytes indicated
    assert upload_value(bytes([0x4F]) + head + bytes([0x07, 0xEE, 0xEE, 0xEE]), 4) == 7     # 1 byte indicated
    assert upload_value(bytes([0x47]) + head + bytes([1, 2, 3, 0xEE]), 4) == 0x030201        # 3 bytes
    assert upload_value(bytes([0x43]) + head + bytes([1, 2, 3, 4]), 2) == 0x04030201         # 4 bytes indicated
    assert upload_value(bytes([0x42]) + head + bytes([0x14, 0x00, 0xEE, 0xEE]), 2) == 20    # size from the object
    assert upload_value(bytes([0x41]) + head + bytes([9, 0, 0, 0]), 4) is None               # segmented: no
    assert upload_value(bytes([0x60]) + head + bytes(4), 4) is None


# --- a lost link and connecting again -------------------------------------------------------------------------------
def read_until_fault(lg, reads: int = 200) -> DeviceFault:
    """Read as the fault policy does (a timeout is retried) until a DeviceFault comes."""
    for _ in range(reads):
        try:
            lg.read(timeout_s=0.5)
        except DriverTimeout:
            continue
        except DeviceFault as e:
            return e
    pytest.fail(f"no fault in {reads} reads")


def test_the_bus_going_away_is_connection_lost_and_connect_works_after_it(amp, channel):
    lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE, bus_factory=amp.bus_factory)
    lg.connect(timeout_s=5.0)
    lg.start_scan(200.0)
    collect(lg, 5)
    bus, rx = lg._bus, lg._rx_thread
    amp.unplug()
    fault = read_until_fault(lg)
    assert fault.code == "CONNECTION_LOST" and not fault.recoverable and "Cannot operate on a closed bus" in str(fault)
    with pytest.raises(DeviceFault) as e:
        lg.tare()  # a send on the closed bus: the same
    assert e.value.code == "CONNECTION_LOST"
    lg.stop()      # never raises
    lg.disconnect()  # never raises; the receive thread ends, the bus is shut down
    assert not lg.connected and not rx.is_alive() and bus._is_shutdown
    with pytest.raises(DeviceFault) as e:
        lg.connect(timeout_s=1.0)  # still unplugged: python-can cannot open it
    assert e.value.code == "CAN_OPEN_FAILED" and not lg.connected
    amp.plug()
    lg.connect(timeout_s=5.0)
    try:
        assert lg.state == 0x7F and lg.start_scan(200.0) == 200.0
        assert len(collect(lg, 10)) >= 10
    finally:
        lg.disconnect()


def test_a_send_error_from_python_can_is_connection_lost(amp, channel):
    class Failing:
        """python-can's SocketcanBus.send when the interface went down: CanOperationError (socketcan.py _send_once)."""

        def __init__(self, bus):
            self.bus, self.fail = bus, False

        def send(self, msg, timeout=None):
            if self.fail:
                raise can.CanOperationError("Failed to transmit: Network is down", 100)
            self.bus.send(msg, timeout)

        def recv(self, timeout=None):
            return self.bus.recv(timeout)

        def shutdown(self):
            self.bus.shutdown()

    made = []
    lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE,
                       bus_factory=lambda **kw: made.append(Failing(can.Bus(**kw))) or made[-1])
    lg.connect(timeout_s=5.0)
    made[-1].fail = True
    with pytest.raises(DeviceFault) as e:
        lg.tare()
    assert e.value.code == "CONNECTION_LOST" and "Network is down" in str(e.value)
    with pytest.raises(DeviceFault) as e:
        lg.read(timeout_s=0.1)
    assert e.value.code == "CONNECTION_LOST"
    lg.disconnect()
    assert made[-1].bus._is_shutdown


def test_a_node_powered_off_is_connection_lost_by_heartbeat_and_reconnects_after_power_on(amp, channel):
    lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE)
    lg.connect(timeout_s=5.0)
    lg.start_scan(200.0)
    collect(lg, 5)
    amp.power_off()
    fault = read_until_fault(lg)
    assert fault.code == "CONNECTION_LOST" and "no heartbeat" in str(fault)
    lg.disconnect()
    with pytest.raises(DriverTimeout, match="no answer from CAN node"):
        lg.connect(timeout_s=0.3)
    amp.power_on()
    lg.connect(timeout_s=5.0)
    try:
        lg.start_scan(200.0)
        assert len(collect(lg, 10)) >= 10
    finally:
        lg.disconnect()


def test_a_node_without_heartbeats_powered_off_is_connection_lost_at_the_next_read(channel):
    with SimCanAmplifier(channel=channel, node_id=NODE, heartbeat_s=0) as amp:
        lg = CanLoadLogger(interface="virtual", channel=channel, node_id=NODE, sdo_timeout_s=0.2)
        lg.connect(timeout_s=5.0)
        try:
            lg.start_scan(200.0)
            collect(lg, 5)
            amp.power_off()
            fault = read_until_fault(lg)
            assert fault.code == "CONNECTION_LOST" and "does not answer an SDO read" in str(fault)
        finally:
            lg.disconnect()


def test_a_node_that_restarts_is_connection_lost(amp, logger):
    logger.start_scan(200.0)
    collect(logger, 5)
    amp.power_off()
    amp.power_on()  # boot-up: the period and tare are gone, the node is pre-operational
    fault = read_until_fault(logger)
    assert fault.code == "CONNECTION_LOST" and "restarted" in str(fault)


def test_the_rig_file_passes_heartbeat_ms_and_refuses_a_bad_socketcan_channel():
    from pydantic import ValidationError

    from drivers.rigs.lab import CanLoggerConfig, build_logger

    lg = build_logger(CanLoggerConfig(backend="can", channel="can1", bitrate=500_000, heartbeat_ms=100))
    assert (lg.channel, lg.bitrate, lg.heartbeat_ms) == ("can1", 500_000, 100)
    with pytest.raises(ValidationError, match="not a network interface name"):
        CanLoggerConfig(backend="can", channel="can0 type can bitrate 1")
    with pytest.raises(ValidationError, match="heartbeat_ms"):
        CanLoggerConfig(backend="can", heartbeat_ms=70000)
    assert CanLoggerConfig(backend="can", interface="pcan", channel="PCAN_USBBUS1").channel == "PCAN_USBBUS1"
