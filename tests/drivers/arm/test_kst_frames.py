"""`Eef_pos` and `doPTPinCS` are in Sunrise's World frame (SVR l.113-132, PTP l.434-456: getCurrentCartesianPosition
and lin() of a frame in World), which is the robot base only in the default station setup. With a station that moves
the base in World, the client's `station_base` (the rig file's `station_base_xyzabc`) maps World to the rig once."""

import numpy as np
import pytest

from drivers.arm.kst import matrix_to_xyzabc, parse_values, xyzabc_to_matrix
from drivers.arm.kst_sim import KstEmulator
from drivers.types import Pose
from tests.drivers.arm.kst_support import client_for

STATION = xyzabc_to_matrix([400.0, -250.0, 120.0, np.deg2rad(35.0), np.deg2rad(-4.0), np.deg2rad(3.0)])


@pytest.fixture(scope="module")
def rig():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=11) as r:
        yield r


@pytest.fixture
def emulator(rig):
    with KstEmulator(rig.dump_arm, port=0, speed_factor=0.0, station_base=STATION) as emu:
        yield emu


def test_eef_pos_is_in_world_and_the_client_maps_it_to_the_rig(rig, emulator):
    model = rig.models["dump"]
    arm = client_for(emulator, model, station_base=STATION)
    naive = client_for(emulator, model)  # taking World for the base
    arm.connect(timeout_s=5.0)
    try:
        want = model.fk(rig.dump_arm.joint_positions(), "flange")
        np.testing.assert_allclose(arm.flange_pose().matrix(), want, atol=1e-9)
        world = STATION @ np.linalg.inv(model.base) @ want  # what the cabinet reports: the flange in World
        raw = arm._values("Eef_pos", 6, 2.0)
        np.testing.assert_allclose(raw, matrix_to_xyzabc(world), atol=1e-6)
    finally:
        arm.disconnect()
    naive.connect(timeout_s=5.0)
    try:
        assert np.linalg.norm(naive.flange_pose().matrix()[:3, 3] - want[:3, 3]) > 0.3
    finally:
        naive.disconnect()


def test_a_linear_motion_reaches_a_rig_world_goal_through_the_station(rig, emulator):
    model = rig.models["dump"]
    arm = client_for(emulator, model, station_base=STATION, clock=rig.clock.now)
    arm.connect(timeout_s=5.0)
    try:
        q0 = arm.joint_positions()
        start = arm.flange_pose().matrix()
        goal = start.copy()
        goal[:3, 3] += [0.02, -0.01, -0.03]
        arm.move_linear(Pose.from_matrix(goal), speed_m_s=0.05, timeout_s=30.0)
        np.testing.assert_allclose(model.fk(rig.dump_arm.joint_positions(), "flange")[:3, 3], goal[:3, 3], atol=1e-4)
        sent = [x for x in emulator.received if x.startswith("cArtixanPosition_")][-1]
        world = STATION @ np.linalg.inv(model.base) @ goal
        np.testing.assert_allclose(parse_values(sent[len("cArtixanPosition_"):], 6)[:3], world[:3, 3] * 1000.0,
                                   atol=1e-6)  # the target went out in World, mm
        arm.move_to(q0, velocity_override=1.0, timeout_s=30.0)
    finally:
        arm.disconnect()
