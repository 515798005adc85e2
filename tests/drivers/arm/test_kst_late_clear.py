"""The server's late clear (MTS l.439-440, l.349; SVR l.36-40, 71-75; MTS l.192-193): the main thread clears the shared
command string only after its reply, so a line sent the moment the reply arrives can be wiped. A client without the
fence loses its motion to it; the client's fence survives any clear delay, and a reply that never comes (a lost line)
does not wedge the link."""

import numpy as np
import pytest

from drivers.arm.kst import DELIMITER, FENCE
from drivers.arm.kst_sim import KstEmulator
from drivers.errors import DriverTimeout
from tests.drivers.arm.kst_support import ScriptedServer, UnfencedKstArm, client_for

HELD_UP_S = 0.3  # a main thread held up this long between its reply and its clear (a GC pause, say)
JOINTS = b"0.1_0.2_0.3_-1.5707_0.0_1.5708_1.2E-4_\n"


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=9) as r:
        yield r


def test_a_client_without_the_fence_loses_its_motion_to_the_late_clear(rig):
    """Each main-thread reply (TFtrans, jRelVel) is followed by the next line at once; one that reaches the main
    thread's string before its clear (here jRelVel after TFtrans, or doPTPinJS after jRelVel) is wiped, no reply
    ever comes and the arm does not move."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, late_clear_s=HELD_UP_S) as emu:
        arm = client_for(emu, rig.models["dump"], cls=UnfencedKstArm)
        arm.connect(timeout_s=5.0)
        try:
            q = arm.joint_positions()
            with pytest.raises(DriverTimeout):
                arm.move_to(q + 0.05, velocity_override=0.5, timeout_s=2.0)
            assert set(emu.wiped) & {"jRelVel_0.5_", "doPTPinJS"}
            np.testing.assert_array_equal(rig.dump_arm.joint_positions(), q)
        finally:
            arm.disconnect()


def test_the_fenced_client_survives_a_long_late_clear(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, late_clear_s=HELD_UP_S) as emu:
        arm = client_for(emu, rig.models["dump"], clock=rig.clock.now)
        arm.connect(timeout_s=5.0)
        try:
            q = arm.joint_positions()
            arm.move_to(q + 0.05, velocity_override=0.5, timeout_s=10.0)
            np.testing.assert_allclose(rig.dump_arm.joint_positions(), q + 0.05, atol=1e-12)
            assert np.asarray(arm.flange_pose().position).shape == (3,)
            assert arm.measured_torques().shape == (7,)
            force, moment = arm.external_wrench(timeout_s=5.0)  # two main-thread replies back to back
            assert force.shape == moment.shape == (3,)
            arm.move_to(q, velocity_override=1.0, timeout_s=10.0)
        finally:
            arm.disconnect()
        assert emu.wiped and set(emu.wiped) == {FENCE}  # the clear was met, and only fences were lost to it


def test_the_default_emulator_exercises_the_fence(rig):
    """The suite's emulator (a 1 ms late clear): fences get wiped, real commands never."""
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0) as emu:
        arm = client_for(emu, rig.models["dump"], clock=rig.clock.now)
        arm.connect(timeout_s=5.0)
        try:
            q = arm.joint_positions()
            traj = rig.plan([q, rig.poses.dig_lift, q], arm="dump", override=0.8)
            arm.move_trajectory(traj, timeout_s=30.0)
            for _ in range(3):
                arm.external_wrench()
        finally:
            arm.disconnect()
        assert set(emu.wiped) <= {FENCE} and arm.fences > 0


def test_a_reply_that_never_comes_does_not_wedge_the_link():
    """A line lost for good (here the server just never answers jRelVel): the call times out; the next call fences,
    reads up to a delimiter's reply and goes on, instead of waiting for the lost reply on every later call."""
    def script(c):
        c.expect("jRelVel")                   # never answered
        c.expect(DELIMITER)                   # the next call resynchronises (its fence answered by LineConn)
        c.send(JOINTS)
        c.expect("getJointsPositions")
        c.send(JOINTS)
        c.expect("end")

    server = ScriptedServer(script)
    from drivers.arm.kst import KstArm

    client = KstArm("127.0.0.1", server.port, name="scripted")
    try:
        client.connect(timeout_s=5.0)
        with pytest.raises(DriverTimeout):
            client.move_to(np.zeros(7), 0.5, timeout_s=0.3)
        assert client.joint_positions(timeout_s=5.0)[0] == 0.1
        client.disconnect()
    finally:
        server.close()
    assert server.error is None, server.error


def test_a_fence_answered_twice_leaves_no_stray_ack():
    """A fence resent because the first was slow, not wiped: both get answered (four acks, the last after the
    delimiter's reply); none of them is taken for the next command's reply."""
    joints2 = b"0.5_0.2_0.3_-1.5707_0.0_1.5708_1.2E-4_\n"

    def script(c):
        c.expect(FENCE)          # slow: not answered before the client sends it again
        c.expect(FENCE)
        c.send(b"done\ndone\n")  # the first fence's acks
        c.send(b"done\n")        # the second's first ack
        c.expect(DELIMITER)
        c.send(JOINTS)
        c.send(b"done\n")        # the second's second ack, after the delimiter's reply
        c.expect("getJointsPositions")
        c.send(joints2)
        c.expect("end")

    server = ScriptedServer(script, fences=False)
    from drivers.arm.kst import KstArm

    client = KstArm("127.0.0.1", server.port, name="scripted")
    try:
        client.connect(timeout_s=5.0)
        assert client.joint_positions(timeout_s=5.0)[0] == 0.5
        client.disconnect()
    finally:
        server.close()
    assert server.error is None, server.error
