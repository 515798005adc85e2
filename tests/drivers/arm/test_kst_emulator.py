"""The KST emulator's wire behaviour seen from a raw socket, as a client other than ours (iiwaPy3) would see it, each
quirk checked against the server's Java (KST 1.7 LTS; MTS/BT/PTP/SVR/SMF/MFF as in drivers/arm/kst_sim.py):
exact lines, empty lines, prefix and exact dispatch, the two motion acks in separate writes, the shared command
string and its late clear, the parsers, one client per app and the app's life (accept window, `end`, a client gone
without `end`), loopback binding."""

import socket
import time

import numpy as np
import pytest

from drivers.arm.kst import FENCE, parse_values
from drivers.arm.kst_sim import KstEmulator
from drivers.rigs.kst_emulator import main


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=6) as r:
        yield r


@pytest.fixture
def emulator(rig):
    """The emulator as the suite runs it: late clear (1 ms) and accept window (60 s) on."""
    emu = KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, min_ack_gap_s=0.0)
    emu.start()
    yield emu
    emu.close()


class Raw:
    """A bare client: sends exact bytes, reads exact lines (with a deadline, so a missing reply fails the test)."""

    def __init__(self, address, timeout_s: float = 10.0) -> None:
        self.sock = socket.create_connection(address, timeout=timeout_s)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> str:
        while b"\n" not in self.buf:
            chunk = self.sock.recv(4096)
            assert chunk, "server closed the connection"
            self.buf += chunk
        out, _, self.buf = self.buf.partition(b"\n")
        return out.decode("ascii")

    def nothing_pending(self, wait_s: float = 0.2) -> bool:
        self.sock.settimeout(wait_s)
        try:
            return not self.buf and self.sock.recv(4096) == b"unreachable"
        except socket.timeout:
            return not self.buf
        finally:
            self.sock.settimeout(10.0)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw(emulator):
    r = Raw(emulator.address)
    yield r
    r.close()


def _ask(raw: Raw, *lines: str) -> list[str]:
    """One line, one reply, in turn, each after the previous reply's late clear: a line sent before it is wiped."""
    out = []
    for line in lines:
        raw.send(line.encode() + b"\n")
        out.append(raw.line())
        time.sleep(CLEAR_WAIT_S)
    return out


CLEAR_WAIT_S = 0.05  # longer than the fixture's 1 ms late clear (what iiwaPy3's 50 ms sleeps do)


def _eventually(check, timeout_s: float = 10.0) -> bool:
    """Wait for the emulator's threads to catch up (a synchronisation, not a timing requirement)."""
    end = time.monotonic() + timeout_s
    while not check():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def _fmt(q) -> str:
    return "_".join(repr(float(x)) for x in q)


def test_binds_loopback_by_default(emulator):
    assert emulator.address[0] == "127.0.0.1"
    assert emulator._listener.getsockname()[0] == "127.0.0.1"
    assert emulator.late_clear_s > 0 and emulator.accept_timeout_s == 60.0  # the suite runs with both


def _iiwapy3_session(rig, raw, sleep_s: float = 0.05) -> None:
    """iiwaPy3's exact wire behaviour (python_client, 7fa30af): one recv per reply, a 50 ms sleep after each reply
    in PTP.send, none after the end-of-motion ack or in the getters, and the empty line after jp_/cArtixanPosition_
    (Senders adds a newline, send() another)."""
    q = rig.dump_arm.joint_positions()
    raw.send(b"TFtrans_0_0_100_0_0_0\n")
    assert raw.line() == "done"
    time.sleep(sleep_s)  # mySock's constructor returns; a tutorial's first call comes later
    raw.send(b"getJointsPositions\n")
    np.testing.assert_array_equal(parse_values(raw.line(), 7), q)
    target = np.round(q + [0.1, 0.05, 0.0, 0.05, 0.0, -0.05, 0.0], 4)
    raw.send(b"jRelVel_0.2_\n")
    assert raw.line() == "done"
    time.sleep(sleep_s)
    raw.send(f"jp_{'_'.join(str(x) for x in target)}_\n\n".encode())
    assert raw.line() == "done"
    time.sleep(sleep_s)
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done"
    time.sleep(sleep_s)
    assert raw.line() == "done"
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), target, atol=1e-12)
    raw.send(b"Eef_pos\n")  # at once after the end-of-motion ack, as Tutorial_PTPmotion.py does
    xyzabc = parse_values(raw.line(), 6)
    model = rig.models["dump"]
    tcp = model.fk(target, "flange")
    tcp = tcp @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])  # the 100 mm tool
    np.testing.assert_allclose(xyzabc[:3], tcp[:3, 3] * 1000.0, atol=1e-6)
    time.sleep(0.2)
    raw.send(b"jRelVel_30_\n")
    assert raw.line() == "done"
    time.sleep(sleep_s)
    goal = xyzabc.copy()
    goal[2] -= 20.0
    raw.send(f"cArtixanPosition_{_fmt(goal)}_\n\n".encode())
    assert raw.line() == "done"
    time.sleep(sleep_s)
    raw.send(b"doPTPinCS\n")
    assert raw.line() == "done"
    time.sleep(sleep_s)
    assert raw.line() == "done"
    raw.send(b"Eef_pos\n")
    np.testing.assert_allclose(parse_values(raw.line(), 6)[:3], goal[:3], atol=0.1)
    time.sleep(0.1)
    raw.send(b"Torques_ext_J\n")
    assert len(parse_values(raw.line(), 7)) == 7
    time.sleep(0.1)
    raw.send(b"Eef_force\n")
    assert len(parse_values(raw.line(), 3)) == 3
    raw.send(b"end\n")
    assert raw.sock.recv(100) == b""  # no reply to end: the server closes


def test_iiwapy3_session_lines_work_unchanged(rig):
    """Against `kst-emulator` as the console script starts it (the clear follows the reply, as on a cabinet whose
    main thread is not held up), iiwaPy3's session runs through."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, late_clear_s=0.0) as emu:
        raw = Raw(emu.address)
        try:
            _iiwapy3_session(rig, raw)
        finally:
            raw.close()
        assert list(emu.wiped) == []


def test_iiwapy3_getter_right_after_a_motion_is_wiped_by_a_late_clear(rig, emulator):
    """iiwaPy3 sleeps 50 ms after most replies, but sends `Eef_pos` the moment the end-of-motion `done` arrives;
    with the main thread held up 1 ms before its clear (MTS l.349), that line is wiped and never answered."""
    raw = Raw(emulator.address)
    try:
        q = rig.dump_arm.joint_positions()
        assert _ask(raw, "jRelVel_0.2_", f"jp_{_fmt(q + 0.01)}_") == ["done", "done"]
        raw.send(b"doPTPinJS\n")
        assert raw.line() == "done" and raw.line() == "done"
        raw.send(b"Eef_pos\n")
        assert raw.nothing_pending(0.3)  # iiwaPy3 sets no timeout: it would block here for ever
        assert list(emulator.wiped) == ["Eef_pos"]
    finally:
        raw.close()


def test_the_late_clear_wipes_a_line_that_arrives_before_it(rig):
    """jRelVel: ack, then the clear (MTS l.439-440). Here the main thread takes 0.3 s between the two: a line sent
    at once is wiped, one sent after the clear is answered; a socket-thread line is answered either way."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, late_clear_s=0.3) as emu:
        raw = Raw(emu.address)
        try:
            raw.send(b"jRelVel_0.5_\n")
            assert raw.line() == "done"
            raw.send(b"getJointsPositions\n")  # the socket thread answers at once, clear or no clear
            assert len(parse_values(raw.line(), 7)) == 7
            raw.send(b"Eef_pos\n")             # the main thread's string, wiped 0.3 s after the jRelVel ack
            assert raw.nothing_pending(0.5)
            assert list(emu.wiped) == ["Eef_pos"]
            raw.send(b"Eef_pos\n")             # after the clear: answered (and cleared 0.3 s later)
            assert len(parse_values(raw.line(), 6)) == 6
        finally:
            raw.close()


def test_the_fence_is_answered_twice_without_moving_and_nothing_is_cleared_after_it(rig, emulator, raw):
    """`doPTP!inJS` with no torque condition: ack, clear, ack, no motion (MTS l.380-398, PTP l.47-53). A line sent
    the moment the second ack arrives is not wiped."""
    q = rig.dump_arm.joint_positions()
    time.sleep(CLEAR_WAIT_S)
    raw.send(f"{FENCE}\n".encode())
    assert raw.line() == "done" and raw.line() == "done"
    raw.send(b"Eef_pos\n")
    assert len(parse_values(raw.line(), 6)) == 6
    np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)
    assert list(emulator.wiped) == []


def test_two_motion_acks_in_separate_writes(rig, emulator, raw):
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q + 0.02)}_") == ["done", "done"]
    with emulator.lock:  # the motion cannot run: only the first ack can have been written
        raw.send(b"doPTPinJS\n")
        assert raw.line() == "done"
        assert raw.nothing_pending()
    assert raw.line() == "done"
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), q + 0.02, atol=1e-12)


def test_main_thread_commands_sent_during_a_motion_are_wiped_at_its_end(rig, emulator, raw):
    """While the main thread is in move(), lines overwrite the shared string and the clear after the motion
    (MTS l.349) wipes what is left: neither command is ever answered (no queue, as on the cabinet)."""
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q - 0.02)}_") == ["done", "done"]
    with emulator.lock:
        raw.send(b"doPTPinJS\n")
        assert raw.line() == "done"
        raw.send(b"Torques_ext_J\n")
        raw.send(b"Eef_force\n")
        assert raw.nothing_pending()
    assert raw.line() == "done"
    assert raw.nothing_pending()
    assert list(emulator.wiped) == ["Eef_force"]


def test_joints_are_answered_during_a_motion_in_real_time(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=2.0) as emu:
        raw = Raw(emu.address)
        try:
            q = rig.dump_arm.joint_positions()
            target = q + np.array([0.3, 0, 0, 0, 0, 0, 0])
            assert _ask(raw, "jRelVel_1.0_", f"jp_{_fmt(target)}_") == ["done"] * 2
            raw.send(b"doPTPinJS\n")
            assert raw.line() == "done"
            raw.send(b"getJointsPositions\n")  # the socket thread answers while the motion thread waits
            during = parse_values(raw.line(), 7)
            assert raw.line() == "done"  # the end-of-motion ack comes after the answer
            assert q[0] - 1e-9 <= during[0] <= target[0] + 1e-9
            np.testing.assert_allclose(during[1:], q[1:], atol=1e-9)  # on the straight joint line
        finally:
            raw.close()


def test_dispatch_is_by_prefix_except_the_exact_eef_commands(rig, emulator, raw):
    raw.send(b"\n\r\n\nEef_posX\nEef_forceOfTheTool\ngetJointsPositions\n")  # ignored, ignored, answered
    assert len(parse_values(raw.line(), 7)) == 7
    raw.send(b"getJointsPositions_with_a_suffix_\n")  # a prefix match
    assert len(parse_values(raw.line(), 7)) == 7
    assert raw.nothing_pending()
    before = rig.models["dump"].fk(rig.dump_arm.joint_positions(), "flange")
    assert _ask(raw, "jRelVel_20_", "cArtixanPosition_0_0_-15_0_0_0_", "doPTPinCSRelBase") == ["done"] * 3
    assert raw.line() == "done"  # a relative LIN, not taken for doPTPinCS
    time.sleep(CLEAR_WAIT_S)
    after = rig.models["dump"].fk(rig.dump_arm.joint_positions(), "flange")
    np.testing.assert_allclose(after[:3, 3] - before[:3, 3], [0.0, 0.0, -0.015], atol=1e-4)
    raw.send(b"doPTPinCSCircle1_\n")  # matched before doPTPinCS; not emulated, so the motion ends in nak
    assert raw.line() == "done" and raw.line() == "nak"
    raw.send(b"getPin3\n")
    assert raw.line() == "1" and raw.line() == ""  # MFF l.94-103: always 1 (no flange), two LFs
    raw.send(b"blueOn\n")
    assert raw.line() == "done"


def test_only_the_eight_pin_commands_are_acknowledged(emulator, raw):
    """BT l.512-561: pin1on/off, pin11on/off, pin2on/off, pin12on/off; any other `pin...` gets no reply."""
    for name in ("pin1on", "pin11off", "pin2on", "pin12off"):
        raw.send(f"{name}\n".encode())
        assert raw.line() == "done"
    raw.send(b"pin3on\n")
    assert raw.nothing_pending()
    raw.send(b"getPin7\n")
    assert raw.nothing_pending()


def test_unknown_commands_get_no_reply(rig, emulator, raw):
    raw.send(b"startSmartImpedanceJoints_1_0_0_0_500_50_10_\n")  # iiwaPy3's renamed command: the server is silent
    assert raw.nothing_pending()
    raw.send(b"getJointsPositions\n")  # and goes on serving
    assert len(parse_values(raw.line(), 7)) == 7


def test_parsing_as_the_server_parses(rig, emulator, raw):
    """jp_ stores as many values as it gets (BT l.598-631); jRelVel takes its second field (SMF l.9-16); a bad
    number in jRelVel fails in the main thread (nak, MTS l.492-497); jRelVel > 1 is refused by the PTP."""
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, f"jp_{_fmt(q)}_", "jp_1_2_3") == ["done", "done"]  # three joints restaged, four kept
    assert _ask(raw, "jRelVel_fast_", "jRelVel_1.5_") == ["nak", "done"]
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done" and raw.line() == "nak"  # setJointVelocityRel(1.5) fails before moving
    time.sleep(CLEAR_WAIT_S)
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q)}_") == ["done", "done"]
    out = q.copy()
    out[3] = 2.6  # beyond A4's ±120°
    assert _ask(raw, f"jp_{_fmt(out)}_", "doPTPinJS") == ["done"] * 2
    assert raw.line() == "nak"
    time.sleep(CLEAR_WAIT_S)
    assert _ask(raw, "jRelVel_30_", "cArtixanPosition_5000_0_0_0_0_0_", "doPTPinCS") == ["done"] * 3
    assert raw.line() == "nak"  # 5 m away: out of reach
    np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)


def test_a_first_ptp_without_jrelvel_fails_and_doptpinjs_moves_to_the_last_staged_target(rig, emulator, raw):
    """jRelVel starts at 0 (MTS l.64), so the first PTP fails; doPTPinJS moves to whatever jp_ staged last, even
    for a second motion with nothing new staged."""
    q = rig.dump_arm.joint_positions()
    target = q + 0.03
    assert _ask(raw, f"jp_{_fmt(target)}_") == ["done"]
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done" and raw.line() == "nak"  # setJointVelocityRel(0)
    np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)
    time.sleep(CLEAR_WAIT_S)
    assert _ask(raw, "jRelVel_0.5_") == ["done"]
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done" and raw.line() == "done"
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), target, atol=1e-12)
    time.sleep(CLEAR_WAIT_S)
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q)}_", "doPTPinJS") == ["done"] * 3
    assert raw.line() == "done"


def test_doptpinjs_with_nothing_staged_moves_to_all_zeros(rig):
    """A new app's jpos is all zeros (MTS l.92-112): doPTPinJS before any jp_ moves the arm upright."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, late_clear_s=0.0) as emu:
        raw = Raw(emu.address)
        q = rig.dump_arm.joint_positions()
        try:
            assert _ask(raw, "jRelVel_1.0_", "doPTPinJS") == ["done", "done"]
            assert raw.line() == "done"
            np.testing.assert_allclose(rig.dump_arm.joint_positions(), np.zeros(7), atol=1e-12)
            assert _ask(raw, f"jp_{_fmt(q)}_", "doPTPinJS") == ["done", "done"]
            assert raw.line() == "done"
        finally:
            raw.close()


def test_a_tiny_jrelvel_is_refused_before_anything_is_planned(rig, emulator, raw):
    """A motion that would last longer than max_motion_s (600 s) is refused with nak: its duration is known before
    a single sample is computed, so a near-zero jRelVel costs no time or memory."""
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, "jRelVel_1e-9_", f"jp_{_fmt(q + 0.5)}_") == ["done", "done"]
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done" and raw.line() == "nak"
    time.sleep(CLEAR_WAIT_S)
    assert _ask(raw, "jRelVel_1e-9_", "cArtixanPosition_0_0_-15_0_0_0_", "doPTPinCSRelBase") == ["done"] * 3
    assert raw.line() == "nak"
    np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)


@pytest.mark.parametrize("values, goes_on", [
    ("0_0_100", False),          # fewer than 6: nak, and the app ends (MTS l.209-216)
    ("0_0_100_0_0_0_7", True),   # 7: val[6] overruns a double[6]: nak by the exception path, the app goes on
    ("0_0_x_0_0_0", True),       # a malformed number: the same exception path
])
def test_a_bad_tool_transform(emulator, raw, values, goes_on):
    raw.send(f"TFtrans_{values}\n".encode())
    assert raw.line() == "nak"
    if goes_on:
        raw.send(b"getJointsPositions\n")
        assert len(parse_values(raw.line(), 7)) == 7
    else:
        assert raw.sock.recv(100) == b""


def test_a_malformed_number_kills_the_socket_thread(rig, emulator, raw):
    """BT.run catches only IOException (l.190): the NumberFormatException of `jp_1_x` ends the socket thread and
    nothing is answered again, to this client or any other, until the app is restarted."""
    raw.send(b"jp_1_x_3_4_5_6_7_\n")
    assert raw.nothing_pending()
    raw.send(b"getJointsPositions\n")
    assert raw.nothing_pending()
    assert _eventually(lambda: emulator.state == "hung")
    emulator.restart()
    fresh = Raw(emulator.address)
    try:
        fresh.send(b"getJointsPositions\n")
        assert len(parse_values(fresh.line(), 7)) == 7
    finally:
        fresh.close()


def test_one_client_per_app_and_once(rig):
    """The app accepts once (BT l.85): a second client connects (the listen backlog) but is never answered, and is
    reset when the app ends after the first client's `end`; with once=True the emulator ends with the app."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, once=True) as emu:
        first = Raw(emu.address)
        second = Raw(emu.address)
        try:
            second.send(b"getJointsPositions\n")
            assert second.nothing_pending()
            first.send(b"getJointsPositions\n")
            assert len(parse_values(first.line(), 7)) == 7
            first.send(b"end\n")
            assert first.sock.recv(100) == b""
            with pytest.raises(OSError):  # reset with the app's server socket
                assert second.sock.recv(100) == b""
                second.sock.recv(100)
            emu._done.wait(10)
            assert emu.state == "ended"
            with pytest.raises(OSError):  # like the KST app, it ended with the session
                Raw(emu.address, timeout_s=2.0).close()
        finally:
            first.close()
            second.close()


def test_the_next_app_serves_the_next_client_after_end(rig, emulator):
    """Multi-session mode models the app started again after each `end`: fresh state (jRelVel 0 again)."""
    a = Raw(emulator.address)
    assert _ask(a, "jRelVel_0.5_") == ["done"]
    a.send(b"end\n")
    assert a.sock.recv(100) == b""
    a.close()
    b = Raw(emulator.address)
    try:
        q = rig.dump_arm.joint_positions()
        assert _ask(b, f"jp_{_fmt(q + 0.01)}_", "doPTPinJS") == ["done", "done"]
        assert b.line() == "nak"  # the new app's jRelVel is 0 again
        assert emulator.sessions == 2
    finally:
        b.close()


def test_a_client_gone_without_end_leaves_the_app_deaf_until_restarted(rig, emulator):
    """BT l.95-97: without `end`, isConnected() stays true and hasNextLine() is false: the app spins, accepts no
    one, and every later client connects but gets no answer, until the operator restarts it."""
    a = Raw(emulator.address)
    a.send(b"getJointsPositions\n")
    assert len(parse_values(a.line(), 7)) == 7
    a.close()  # no `end`
    b = Raw(emulator.address)
    try:
        b.send(b"getJointsPositions\n")
        assert b.nothing_pending(0.5)
        assert _eventually(lambda: emulator.state == "hung")
    finally:
        b.close()
    emulator.restart()
    c = Raw(emulator.address)
    try:
        c.send(b"getJointsPositions\n")
        assert len(parse_values(c.line(), 7)) == 7
    finally:
        c.close()


def test_a_link_reset_drops_the_client_and_hangs_the_app(rig, emulator, raw):
    raw.send(b"getJointsPositions\n")
    assert len(parse_values(raw.line(), 7)) == 7
    emulator.reset_link(on_next_line=True)
    raw.send(b"getJointsPositions\n")
    with pytest.raises(ConnectionResetError):
        while raw.sock.recv(100):
            pass
    assert _eventually(lambda: emulator.state == "hung")


def test_a_lost_arm_connection_resets_the_link(rig, emulator, raw):
    class Cut:
        def fire(self, kind, detail=""):
            return kind == "arm.connection_lost"

    saved, rig.dump_arm.faults = rig.dump_arm.faults, Cut()
    try:
        raw.send(b"getJointsPositions\n")
        with pytest.raises(ConnectionResetError):
            while raw.sock.recv(100):
                pass
    finally:
        rig.dump_arm.faults = saved
        rig.dump_arm.connect()
    assert _eventually(lambda: emulator.state == "hung")


def test_a_silent_client_is_dropped_after_the_idle_timeout(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, idle_timeout_s=0.3) as emu:
        silent = Raw(emu.address)
        try:
            assert silent.sock.recv(100) == b""  # closed once it has said nothing for 0.3 s
        finally:
            silent.close()
        nxt = Raw(emu.address)
        try:
            nxt.send(b"getJointsPositions\n")
            assert len(parse_values(nxt.line(), 7)) == 7
        finally:
            nxt.close()


def test_accept_timeout_ends_the_server(rig):
    emu = KstEmulator(rig.dump_arm, port=0, accept_timeout_s=0.2)
    emu.serve_forever()  # returns once nobody connected in time
    assert emu.accept_timed_out


def test_the_accept_window_restarts_with_each_app(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, accept_timeout_s=0.5) as emu:
        a = Raw(emu.address)
        a.send(b"end\n")
        assert a.sock.recv(100) == b""
        a.close()
        assert emu._done.wait(10) and emu.accept_timed_out  # the next app's window ran out
        with pytest.raises(OSError):
            Raw(emu.address, timeout_s=2.0).close()


def test_console_script_serves_and_times_out(capsys):
    assert main(["--port", "0", "--speed", "0", "--accept-timeout", "0.3", "--arm", "camera"]) == 1
    assert main(["--speed", "-1"]) == 2
    assert main(["--idle-timeout", "-1"]) == 2
