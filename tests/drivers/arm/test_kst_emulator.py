"""The KST emulator's wire behaviour seen from a raw socket, as a client other than ours (iiwaPy3) would see it:
exact lines, empty lines, prefix and exact dispatch, the two motion acks in separate writes, nak, one client at a
time, the accept timeout, loopback binding."""

import socket

import numpy as np
import pytest

from drivers.arm.kst import parse_values
from drivers.arm.kst_emulator import KstEmulator, main


@pytest.fixture(scope="module")
def rig():
    from drivers.sim.rig import build_sim_rig

    r = build_sim_rig(seed=6)
    yield r
    r.extras["world"].close()


@pytest.fixture
def emulator(rig):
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
    """One line, one reply, in turn: main-thread commands sent together would overwrite each other."""
    out = []
    for line in lines:
        raw.send(line.encode() + b"\n")
        out.append(raw.line())
    return out


def _fmt(q) -> str:
    return "_".join(repr(float(x)) for x in q)


def test_binds_loopback_by_default(emulator):
    assert emulator.address[0] == "127.0.0.1"
    assert emulator._listener.getsockname()[0] == "127.0.0.1"


def test_iiwapy3_session_lines_work_unchanged(rig, emulator, raw):
    """The exact lines iiwaPy3 sends (its jp_ is followed by an empty line), read one reply per request."""
    q = rig.dump_arm.joint_positions()
    raw.send(b"TFtrans_0_0_100_0_0_0\n")
    assert raw.line() == "done"
    raw.send(b"getJointsPositions\n")
    np.testing.assert_array_equal(parse_values(raw.line(), 7), q)
    target = np.round(q + [0.1, 0.05, 0.0, 0.05, 0.0, -0.05, 0.0], 4)
    raw.send(b"jRelVel_0.2_\n")
    assert raw.line() == "done"
    raw.send(f"jp_{'_'.join(str(x) for x in target)}_\n\n".encode())
    assert raw.line() == "done"
    raw.send(b"doPTPinJS\n")
    assert raw.line() == "done" and raw.line() == "done"
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), target, atol=1e-12)
    raw.send(b"Eef_pos\n")
    xyzabc = parse_values(raw.line(), 6)
    model = rig.extras["models"]["dump"]
    tcp = model.fk(target, "flange")
    tcp = tcp @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])  # the 100 mm tool
    np.testing.assert_allclose(xyzabc[:3], tcp[:3, 3] * 1000.0, atol=1e-6)
    raw.send(b"jRelVel_30_\n")
    assert raw.line() == "done"
    goal = xyzabc.copy()
    goal[2] -= 20.0
    raw.send(f"cArtixanPosition_{_fmt(goal)}_\n\n".encode())
    assert raw.line() == "done"
    raw.send(b"doPTPinCS\n")
    assert raw.line() == "done" and raw.line() == "done"
    raw.send(b"Eef_pos\n")
    np.testing.assert_allclose(parse_values(raw.line(), 6)[:3], goal[:3], atol=0.1)
    raw.send(b"Torques_ext_J\n")
    assert len(parse_values(raw.line(), 7)) == 7
    raw.send(b"Eef_force\n")
    assert len(parse_values(raw.line(), 3)) == 3
    raw.send(b"end\n")
    assert raw.sock.recv(100) == b""  # no reply to end: the server closes


def test_two_motion_acks_in_separate_writes(rig, emulator, raw):
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q + 0.02)}_") == ["done", "done"]
    with emulator.lock:  # the motion cannot run: only the first ack can have been written
        raw.send(b"doPTPinJS\n")
        assert raw.line() == "done"
        assert raw.nothing_pending()
    assert raw.line() == "done"
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), q + 0.02, atol=1e-12)


def test_main_thread_commands_share_one_slot_during_a_motion(rig, emulator, raw):
    """While the motion thread is busy, a second main-thread line overwrites the first (no queue, as on the
    cabinet): only the last one is answered, after the end-of-motion ack."""
    q = rig.dump_arm.joint_positions()
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(q - 0.02)}_") == ["done", "done"]
    with emulator.lock:
        raw.send(b"doPTPinJS\n")
        assert raw.line() == "done"
        raw.send(b"Torques_ext_J\n")
        raw.send(b"Eef_force\n")
        assert raw.nothing_pending()
    assert raw.line() == "done"
    assert len(parse_values(raw.line(), 3)) == 3  # Eef_force's three values; Torques_ext_J was overwritten
    assert raw.nothing_pending()


def test_joints_are_answered_during_a_motion_in_real_time(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=2.0) as emu:
        raw = Raw(emu.address)
        try:
            q = rig.dump_arm.joint_positions()
            target = q + np.array([0.3, 0, 0, 0, 0, 0, 0])
            assert _ask(raw, "jRelVel_1.0_", f"jp_{_fmt(target)}_", "doPTPinJS") == ["done"] * 3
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
    before = rig.extras["models"]["dump"].fk(rig.dump_arm.joint_positions(), "flange")
    assert _ask(raw, "jRelVel_20_", "cArtixanPosition_0_0_-15_0_0_0_", "doPTPinCSRelBase") == ["done"] * 3
    assert raw.line() == "done"  # a relative LIN, not taken for doPTPinCS
    after = rig.extras["models"]["dump"].fk(rig.dump_arm.joint_positions(), "flange")
    np.testing.assert_allclose(after[:3, 3] - before[:3, 3], [0.0, 0.0, -0.015], atol=1e-4)
    raw.send(b"doPTPinCSCircle1_\n")  # matched before doPTPinCS; not emulated, so the motion ends in nak
    assert raw.line() == "done" and raw.line() == "nak"
    raw.send(b"getPin3\n")
    assert raw.line() == "0" and raw.line() == ""  # the getPin reply ends in two LFs
    raw.send(b"blueOn\n")
    assert raw.line() == "done"


def test_unknown_commands_get_no_reply_unless_asked_for_nak(rig, emulator, raw):
    raw.send(b"startSmartImpedanceJoints_1_0_0_0_500_50_10_\n")  # iiwaPy3's renamed command: the server is silent
    assert raw.nothing_pending()
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, nak_unknown=True) as strict:
        r = Raw(strict.address)
        try:
            r.send(b"startSmartImpedanceJoints_1_0_0_0_500_50_10_\n")
            assert r.line() == "nak"
        finally:
            r.close()


def test_nak_for_bad_values_and_unreachable_targets(rig, emulator, raw):
    q = rig.dump_arm.joint_positions()
    raw.send(b"jp_1_2_3\n")  # seven numbers needed
    assert raw.line() == "nak"
    raw.send(b"jRelVel_fast_\n")
    assert raw.line() == "nak"
    raw.send(b"jRelVel_1.5_\n")  # accepted when staged ...
    assert raw.line() == "done"
    assert _ask(raw, f"jp_{_fmt(q)}_", "doPTPinJS") == ["done", "done"]
    assert raw.line() == "nak"  # ... refused by the motion
    out = q.copy()
    out[3] = 2.6  # beyond A4's ±120°
    assert _ask(raw, "jRelVel_0.5_", f"jp_{_fmt(out)}_", "doPTPinJS") == ["done"] * 3
    assert raw.line() == "nak"
    assert _ask(raw, "jRelVel_30_", "cArtixanPosition_5000_0_0_0_0_0_", "doPTPinCS") == ["done"] * 3
    assert raw.line() == "nak"  # 5 m away: no IK solution
    np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)


def test_a_bad_tool_transform_ends_the_session(emulator, raw):
    raw.send(b"TFtrans_0_0_100\n")
    assert raw.line() == "nak"
    assert raw.sock.recv(100) == b""


def test_one_client_at_a_time_and_once(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, once=True) as emu:
        first = Raw(emu.address)
        second = Raw(emu.address)
        try:
            assert second.sock.recv(100) == b""  # refused while the first is served
            first.send(b"getJointsPositions\n")
            assert len(parse_values(first.line(), 7)) == 7
            first.send(b"end\n")
            assert first.sock.recv(100) == b""
            emu._done.wait(10)
            with pytest.raises(OSError):  # like the KST app, it ended with the session
                Raw(emu.address, timeout_s=2.0).close()
        finally:
            first.close()
            second.close()


def test_a_lost_arm_connection_drops_the_client(rig, emulator, raw):
    class Cut:
        def fire(self, kind, detail=""):
            return kind == "arm.connection_lost"

    saved, rig.dump_arm.faults = rig.dump_arm.faults, Cut()
    try:
        raw.send(b"getJointsPositions\n")
        assert raw.sock.recv(100) == b""
    finally:
        rig.dump_arm.faults = saved


def test_accept_timeout_ends_the_server(rig):
    emu = KstEmulator(rig.dump_arm, port=0, accept_timeout_s=0.2)
    emu.serve_forever()  # returns once nobody connected in time
    assert emu.accept_timed_out


def test_console_script_serves_and_times_out(capsys):
    assert main(["--port", "0", "--speed", "0", "--accept-timeout", "0.3", "--arm", "camera"]) == 1
    assert main(["--speed", "-1"]) == 2
