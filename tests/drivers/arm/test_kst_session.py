"""A KST session's ends: `end` on every path that owns a connection (a KST app whose client leaves without it spins
and answers nobody until restarted, BT l.95-97), a lost link followed by disconnect() and connect() (what the
orchestrator's reconnect does), and a refused connection retried while the app is being started."""

import socket
import threading

import numpy as np
import pytest

from drivers.arm.kst import KstArm
from drivers.arm.kst_sim import KstEmulator
from drivers.errors import DeviceFault, DriverTimeout
from tests.drivers.arm.kst_support import ScriptedServer, client_for


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=10) as r:
        yield r


def test_a_connect_that_gets_no_answer_sends_end_before_closing():
    seen = []

    def script(c):
        c.expect("TFtrans_")      # never answered
        seen.append(c.readline())  # what the client sends before it closes

    server = ScriptedServer(script, handshake=False)
    client = KstArm("127.0.0.1", server.port, name="scripted")
    try:
        with pytest.raises(DriverTimeout):
            client.connect(timeout_s=0.3)
        assert not client.connected
    finally:
        server.close()
    assert seen == ["end"]


def test_a_malformed_reply_sends_end_before_closing():
    seen = []

    def script(c):
        c.expect("getJointsPositions")
        c.send(b"garbage_\n")
        seen.append(c.readline())

    server = ScriptedServer(script)
    client = KstArm("127.0.0.1", server.port, name="scripted")
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DeviceFault) as e:
            client.joint_positions(timeout_s=5.0)
        assert e.value.code == "BAD_REPLY" and not client.connected
    finally:
        server.close()
    assert seen == ["end"]


def test_after_a_lost_link_disconnect_never_raises_and_connect_opens_a_new_session(rig):
    """A link reset mid-session: the call fails CONNECTION_LOST; disconnect() is quiet; the app is now deaf, as a
    cabinet's is (connect gets no answer and says to restart it); after the restart connect opens a new session."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0) as emu:
        arm = client_for(emu, rig.models["dump"])
        arm.connect(timeout_s=5.0)
        q = arm.joint_positions()
        emu.reset_link(on_next_line=True)
        with pytest.raises(DeviceFault) as e:
            arm.move_to(q + 0.01, velocity_override=0.5, timeout_s=5.0)
        assert e.value.code == "CONNECTION_LOST" and not arm.connected
        arm.disconnect()
        arm.disconnect()
        with pytest.raises(DriverTimeout) as e:
            arm.connect(timeout_s=0.5)
        assert "restarted on the smartPAD" in str(e.value)
        emu.restart()
        arm.connect(timeout_s=5.0)
        np.testing.assert_array_equal(arm.joint_positions(), q)
        arm.move_to(q + 0.01, velocity_override=0.5, timeout_s=5.0)
        arm.move_to(q, velocity_override=0.5, timeout_s=5.0)
        arm.disconnect()
        assert emu.sessions == 2  # the deaf app accepted no one


def test_a_clean_end_lets_the_next_session_in(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0) as emu:
        arm = client_for(emu, rig.models["dump"])
        for _ in range(3):
            arm.connect(timeout_s=5.0)
            assert arm.joint_positions().shape == (7,)
            arm.disconnect()
        assert emu.sessions == 3 and emu.received[-1] == "end"


def test_a_refused_connection_is_retried_while_the_app_starts(rig):
    """The operator starts the app after collect is waiting: connect keeps trying a refused port until it listens
    (well inside the app's 60 s window), or its timeout ends."""
    probe = socket.create_server(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    emu = KstEmulator(rig.dump_arm, port=port, speed_factor=0.0)
    starter = threading.Timer(0.3, emu.start)
    arm = KstArm("127.0.0.1", port, name="waiting", refused_retry_s=0.05)
    try:
        starter.start()
        arm.connect(timeout_s=10.0)  # refused until the timer starts the app
        assert arm.joint_positions().shape == (7,)
    finally:
        starter.join()
        arm.disconnect()
        emu.close()
    with pytest.raises(DeviceFault) as e:  # without the retry a refused port fails at once
        KstArm("127.0.0.1", port, name="nobody").connect(timeout_s=2.0)
    assert e.value.code == "CONNECT_FAILED"
