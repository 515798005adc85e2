"""The KST client over real loopback sockets: against the emulator of a simulated arm, late clear and accept window
on (getters, PTP, LIN, nak, timeouts of a motion, measured durations, the station frame) and against scripted
servers (replies split or merged across segments, silence, garbage, `end` on every path)."""

import socket
import threading

import numpy as np
import pytest

from drivers.arm.kst import DELIMITER, FENCE, KstArm, abc_to_matrix, matrix_to_abc, parse_values, ptp_waypoints
from drivers.arm.kst_sim import KstEmulator, java_double
from drivers.errors import AlreadyConnected, DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.types import Pose
from tests.drivers.arm.kst_support import ScriptedServer, client_for


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=5) as r:
        yield r


@pytest.fixture
def emulator(rig):
    emu = KstEmulator(rig.dump_arm, port=0, speed_factor=0.0)
    emu.start()
    yield emu
    emu.close()


@pytest.fixture
def arm(rig, emulator):
    a = client_for(emulator, rig.models["dump"], clock=rig.clock.now)
    a.connect(timeout_s=5.0)
    yield a
    a.disconnect()


def _home(rig, arm):
    """Put the arm back at its home through the client (tests share the simulated arm)."""
    q = arm.joint_positions()
    if np.abs(q - rig.poses.dump_home).max() > 1e-9:
        arm.move_trajectory(rig.plan([q, rig.poses.dump_home], arm="dump", override=1.0), timeout_s=30.0)


# --- getters -------------------------------------------------------------------------------------------------------
def test_getters_report_the_simulated_arm_in_si_units(rig, arm):
    sim = rig.dump_arm
    np.testing.assert_array_equal(arm.joint_positions(), sim.joint_positions())  # exact: Java doubles round-trip
    got, want = arm.flange_pose(), sim.flange_pose()
    np.testing.assert_allclose(got.position, want.position, atol=1e-9)  # mm on the wire, m here
    np.testing.assert_allclose(got.matrix()[:3, :3], want.matrix()[:3, :3], atol=1e-9)
    tau = arm.measured_torques()
    gravity = rig.models["dump"].gravity_torques(sim.joint_positions())
    assert tau.shape == (7,) and np.abs(tau - gravity).max() < 1.0  # gravity plus 0.15 N·m sensor noise
    ext = arm.external_torques()
    assert ext.shape == (7,) and np.abs(ext).max() < 1.0  # an empty bucket: nothing but noise
    force, moment = arm.external_wrench()
    assert force.shape == moment.shape == (3,)
    assert arm.identity()["backend"] == "kst"


def test_state_errors(rig, emulator, arm):
    with pytest.raises(AlreadyConnected):
        arm.connect()
    other = client_for(emulator, rig.models["dump"])
    with pytest.raises(NotConnected):
        other.joint_positions()
    with pytest.raises(DriverTimeout) as e:  # one client per app: the second is never answered
        other.connect(timeout_s=0.5)
    assert "restarted on the smartPAD" in str(e.value) and not other.connected
    assert arm.joint_positions().shape == (7,)  # the first client is unaffected


def test_connect_to_a_closed_port_is_a_typed_error():
    probe = socket.create_server(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with pytest.raises(DeviceFault) as e:
        KstArm("127.0.0.1", port, name="nobody").connect(timeout_s=2.0)
    assert e.value.code == "CONNECT_FAILED" and not e.value.recoverable


# --- PTP motion ----------------------------------------------------------------------------------------------------
def test_trajectory_runs_as_ptp_motions_through_its_waypoints(rig, emulator, arm):
    _home(rig, arm)
    q0 = arm.joint_positions()
    poses = rig.poses
    traj = rig.plan([q0, poses.dig_lift, poses.dig, poses.dig_lift], arm="dump", override=0.6)
    t0 = rig.clock.now()
    emulator.received.clear()
    res = arm.move_trajectory(traj, timeout_s=30.0)
    np.testing.assert_allclose(res.final_positions, poses.dig_lift, atol=1e-12)
    np.testing.assert_allclose(rig.dump_arm.joint_positions(), poses.dig_lift, atol=1e-12)
    lines = [x for x in emulator.received if x != FENCE]
    assert set(emulator.wiped) <= {FENCE}  # only fences are ever lost to the late clear
    assert lines[0] == "getJointsPositions" and lines[-1] == "getJointsPositions"
    motion = [x for x in lines if x != DELIMITER]
    assert [x.split("_")[0] for x in motion] == ["jRelVel", "jp", "doPTPinJS"] * 3
    for k, target in enumerate([poses.dig_lift, poses.dig, poses.dig_lift]):
        np.testing.assert_array_equal(parse_values(motion[3 * k + 1][3:], 7), target)
        relvel = float(motion[3 * k].split("_")[1])
        assert 0.55 < relvel <= 0.6  # the planner's override, recovered from the planned segment time
    _home(rig, arm)


def test_a_motion_takes_what_the_arm_took_not_what_was_planned(rig, emulator, arm):
    """jRelVel is setJointVelocityRel: it scales velocity only (PTP l.427), so at s < 1 the arm accelerates harder
    than the s-scaled plan and arrives early. The result's duration is the measured one, on the rig's clock."""
    _home(rig, arm)
    q0 = arm.joint_positions()
    traj = rig.plan([q0, rig.poses.dig_lift], arm="dump", override=0.3)
    t0 = rig.clock.now()
    res = arm.move_trajectory(traj, timeout_s=30.0)
    elapsed = rig.clock.now() - t0
    assert res.duration_s == pytest.approx(elapsed, abs=1e-9)  # what the (simulated) arm took
    assert res.duration_s < traj.duration_s - 0.1               # not the plan: acceleration was not scaled
    _home(rig, arm)


def test_move_to_and_limits_checked_before_sending(rig, emulator, arm):
    _home(rig, arm)
    q = arm.joint_positions()
    res = arm.move_to(q + 0.05, velocity_override=0.5, timeout_s=30.0)
    np.testing.assert_allclose(res.final_positions, q + 0.05, atol=1e-12)
    emulator.received.clear()
    bad = q.copy()
    bad[1] = 3.0  # A2 is ±120°
    with pytest.raises(LimitViolation):
        arm.move_to(bad, velocity_override=0.5, timeout_s=5.0)
    far = rig.plan([q, q + 0.2], arm="dump")
    with pytest.raises(LimitViolation):  # does not start where the arm is
        arm.move_trajectory(far, timeout_s=5.0)
    assert [x for x in emulator.received if not x.startswith("getJoints")] == []  # nothing was sent to move
    _home(rig, arm)


def test_nak_for_an_unreachable_target_is_a_recoverable_fault(rig, emulator):
    loose = KstArm(*emulator.address, name="no_limits")  # no model limits: the server has to refuse
    loose.connect(timeout_s=5.0)
    try:
        q = loose.joint_positions()
        bad = q.copy()
        bad[3] = 2.5  # A4 is ±120°
        with pytest.raises(DeviceFault) as e:
            loose.move_to(bad, velocity_override=0.3, timeout_s=10.0)
        assert e.value.code == "NAK" and e.value.recoverable
        np.testing.assert_array_equal(loose.joint_positions(), q)  # nothing moved, the link still works
    finally:
        loose.disconnect()


def test_nak_for_a_colliding_target(rig):
    def no_entry(q):
        if q[0] > -1.0:
            raise LimitViolation("target collides with the box", what="box")

    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, target_check=no_entry) as emu:
        a = client_for(emu, rig.models["dump"])
        a.connect(timeout_s=5.0)
        try:
            q = a.joint_positions()
            target = q.copy()
            target[0] = -0.5
            with pytest.raises(DeviceFault) as e:
                a.move_trajectory(rig.plan([q, target], arm="dump"), timeout_s=10.0)
            assert e.value.code == "NAK"
            np.testing.assert_array_equal(a.joint_positions(), q)
        finally:
            a.disconnect()


def test_motion_timeout_then_the_late_ack_is_drained(rig):
    """The call gives up while the arm moves (a real-time motion of about a second); the next call waits for the
    end-of-motion ack before its own reply."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=1.0) as emu:
        arm = client_for(emu, rig.models["dump"], clock=rig.clock.now)
        arm.connect(timeout_s=5.0)
        try:
            q = arm.joint_positions()
            target = q + [0.5, 0, 0, 0, 0, 0, 0]
            with pytest.raises(DriverTimeout):
                arm.move_to(target, velocity_override=0.3, timeout_s=0.3)
            np.testing.assert_allclose(arm.joint_positions(timeout_s=10.0), target, atol=1e-12)
            assert arm.connected
            arm.move_to(q, velocity_override=1.0, timeout_s=10.0)
        finally:
            arm.disconnect()


def test_linear_motion_reaches_the_pose_along_a_line(rig, emulator, arm):
    _home(rig, arm)
    start = arm.flange_pose()
    goal_m = start.matrix()
    goal_m[:3, 3] += [0.03, 0.0, -0.02]
    res = arm.move_linear(Pose.from_matrix(goal_m), speed_m_s=0.05, timeout_s=30.0)
    got = arm.flange_pose()
    np.testing.assert_allclose(got.position, goal_m[:3, 3], atol=1e-4)
    np.testing.assert_allclose(got.matrix()[:3, :3], goal_m[:3, :3], atol=1e-3)
    assert res.duration_s >= np.linalg.norm([0.03, 0.02]) / 0.05  # no faster than the commanded speed (s)
    cmds = [x for x in emulator.received if x.startswith(("jRelVel", "cArtixan", "doPTPin"))]
    assert cmds[0] == "jRelVel_50.0_" and cmds[1].startswith("cArtixanPosition_") and cmds[2] == "doPTPinCS"
    model = rig.models["dump"]
    np.testing.assert_allclose(model.fk(rig.dump_arm.joint_positions(), "flange")[:3, 3], goal_m[:3, 3], atol=1e-4)
    _home(rig, arm)


def test_disconnect_sends_end_and_the_server_takes_the_next_client(rig, emulator):
    a = client_for(emulator, rig.models["dump"])
    a.connect(timeout_s=5.0)
    a.disconnect()
    assert not a.connected and emulator.received[-1] == "end"
    a.connect(timeout_s=5.0)  # one client at a time, one after another
    assert a.joint_positions().shape == (7,)
    a.disconnect()
    assert emulator.sessions >= 2


# --- framing and bad servers ---------------------------------------------------------------------------------------
JOINTS = b"0.1_0.2_0.3_-1.5707_0.0_1.5708_1.2E-4_\n"


def _scripted(script, **kw):
    server = ScriptedServer(script, **kw)
    client = KstArm("127.0.0.1", server.port, name="scripted")
    return server, client


def test_one_reply_split_over_segments_and_several_in_one():
    def script(c):
        c.expect(FENCE)  # after TFtrans's reply: the fence (here answered at once, as with no pending clear)
        c.send(b"done\ndone\n")
        c.expect("getJointsPositions")
        for k in range(0, len(JOINTS), 5):  # one reply in eight writes
            c.send(JOINTS[k:k + 5])
        c.expect("jRelVel_0.5_")
        c.send(b"done\n")
        c.expect(FENCE)
        c.send(b"done\n")
        c.send(b"done\n")
        c.expect("jp_")
        c.send(b"done\n")
        c.expect("doPTPinJS")
        c.send(b"done\ndone\n")  # both motion acks in one segment
        c.expect(FENCE)
        c.send(b"done\ndone\n" + JOINTS[:10])  # both fence acks and part of the next reply in one segment
        c.expect("getJointsPositions")
        c.send(JOINTS[10:])
        c.expect("end")

    server, client = _scripted(script, fences=False)
    try:
        client.connect(timeout_s=5.0)
        np.testing.assert_array_equal(client.joint_positions(timeout_s=5.0),
                                      [0.1, 0.2, 0.3, -1.5707, 0.0, 1.5708, 1.2e-4])
        res = client.move_to(np.zeros(7), velocity_override=0.5, timeout_s=5.0)
        assert res.final_positions[6] == 1.2e-4
        client.disconnect()
    finally:
        server.close()
    assert server.error is None, server.error


def test_a_silent_server_times_out_and_a_late_reply_is_not_taken_for_the_next():
    """After a call that gave up, the next one fences and reads up to a delimiter's reply first: the late reply,
    and the delimiter's, are dropped."""
    late = threading.Event()

    def script(c):
        c.expect("getJointsPositions")
        late.wait(10)
        c.send(b"9.0_9.0_9.0_9.0_9.0_9.0_9.0_\n")  # the answer to the call that timed out
        c.expect(DELIMITER)                        # (the fence before it was answered by LineConn)
        c.send(b"5.0_5.0_5.0_5.0_5.0_5.0_5.0_\n")
        c.expect("getJointsPositions")
        c.send(JOINTS)
        c.expect("end")

    server, client = _scripted(script)
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DriverTimeout):
            client.joint_positions(timeout_s=0.2)
        late.set()
        assert client.joint_positions(timeout_s=5.0)[0] == 0.1
        client.disconnect()
    finally:
        server.close()
    assert server.error is None, server.error


def test_a_server_that_never_answers_the_connection_check_times_out():
    stop = threading.Event()
    server, client = _scripted(lambda c: stop.wait(10), handshake=False)
    try:
        with pytest.raises(DriverTimeout):
            client.connect(timeout_s=0.3)
        assert not client.connected
    finally:
        stop.set()
        server.close()


@pytest.mark.parametrize("reply", [
    b"0.1_0.2_0.3_\n",                                  # too few values
    b"0.1_0.2_0.3_0.4_0.5_0.6_0.7\n",                   # no trailing separator
    b"0.1_0.2_0.3_0.4_0.5_0.6_NaN_\n",                  # not a finite number
    b"0.1_0.2_0.3_0.4_0.5_0.6_0x1p3_\n",                # not a decimal number
    b"done\n",                                          # an ack where values were due
    b"0.1_0.2_0.3_0.4_0.5_0.6_\xff_\n",                 # not ASCII
    b"1" * 5000,                                        # no line end in sight
])
def test_malformed_values_are_a_typed_error_and_close_the_link(reply):
    def script(c):
        c.expect("getJointsPositions")
        c.send(reply)
        c.readline()

    server, client = _scripted(script)
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DeviceFault) as e:
            client.joint_positions(timeout_s=5.0)
        assert e.value.code == "BAD_REPLY" and not e.value.recoverable
        assert not client.connected
    finally:
        client.disconnect()
        server.close()


def test_a_garbled_ack_and_a_dropped_connection_are_typed_errors():
    def script(c):
        c.expect("jRelVel")
        c.send(b"dome\n")
        c.readline()

    server, client = _scripted(script)
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DeviceFault) as e:
            client.move_to(np.zeros(7), 0.5, timeout_s=5.0)
        assert e.value.code == "BAD_REPLY"
    finally:
        server.close()

    def drop(c):
        c.expect("Torques_m_J")
        c.send(b"1.0_2.0_")
        c.conn.shutdown(socket.SHUT_RDWR)

    server, client = _scripted(drop)
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DeviceFault) as e:
            client.measured_torques(timeout_s=5.0)
        assert e.value.code == "CONNECTION_LOST" and not client.connected
    finally:
        server.close()


def test_eef_pos_converts_mm_to_m_and_abc_to_the_rotation():
    def script(c):
        c.expect("Eef_pos")
        c.send(b"100.0_-200.0_1306.0_0.5_-0.25_3.141592653589793_\n")
        c.expect("end")

    server = ScriptedServer(script)
    base = np.eye(4)
    base[:3, 3] = [1.0, 2.0, 0.0]
    client = KstArm("127.0.0.1", server.port, name="scripted", base_to_world=base)
    try:
        client.connect(timeout_s=5.0)
        pose = client.flange_pose(timeout_s=5.0)
        np.testing.assert_allclose(pose.position, [1.1, 1.8, 1.306])
        np.testing.assert_allclose(pose.matrix()[:3, :3], abc_to_matrix(0.5, -0.25, np.pi), atol=1e-12)
        client.disconnect()
    finally:
        server.close()
    assert server.error is None, server.error


# --- helpers -------------------------------------------------------------------------------------------------------
def test_abc_round_trip_and_java_number_format():
    rng = np.random.default_rng(0)
    for a, b, c in rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], (50, 3)):
        np.testing.assert_allclose(matrix_to_abc(abc_to_matrix(a, b, c)), (a, b, c), atol=1e-12)
    assert [java_double(x) for x in (0.0, 1.0, -1.5707, 1.2e-4, 1e7, 123.25, -0.001)] == \
        ["0.0", "1.0", "-1.5707", "1.2E-4", "1.0E7", "123.25", "-0.001"]
    for x in (1.2e-4, 3.5e12, -7.25e-9):
        assert float(java_double(x)) == x


def test_waypoints_are_rest_points_and_a_curved_path_gets_more(rig):
    traj = rig.plan([rig.poses.dump_home, rig.poses.dig_lift, rig.poses.dig], arm="dump")
    idx = ptp_waypoints(traj, 1e-3)
    assert len(idx) == 3 and idx[-1] == len(traj.time_s) - 1
    np.testing.assert_array_equal(traj.positions[idx[1]], rig.poses.dig_lift)
    from drivers.types import JointTrajectory

    t = np.linspace(0.0, 1.0, 101)
    q = np.zeros((101, 7))
    q[:, 0], q[:, 1] = t, 0.2 * np.sin(np.pi * t)  # an arc, never at rest inside
    v = np.gradient(q, t, axis=0)
    v[0] = v[-1] = 0.0
    arc = ptp_waypoints(JointTrajectory(t, q, v, np.zeros_like(q)), 1e-3)
    assert len(arc) > 3
    pieces = np.array([q[i] for i in arc])
    assert np.abs(np.interp(t, pieces[:, 0], pieces[:, 1]) - q[:, 1]).max() < 2e-3
