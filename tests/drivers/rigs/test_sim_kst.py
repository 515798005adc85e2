"""The `sim-kst` rig's KST apps after a link fault: a link reset at a configured cycle fails the next call with
CONNECTION_LOST; disconnect() then connect() (the orchestrator's reconnect) gets a working session again, and a
connect to an app left deaf by the drop restarts it first (the operator's restart on the smartPAD)."""

import time

import numpy as np
import pytest

from drivers.errors import DeviceFault
from drivers.rigs.sim_kst import KstLoopback, SimKstRigConfig, build_sim_kst_rig


@pytest.fixture
def rig():
    station = (250.0, 100.0, 0.0, 0.3, 0.0, 0.0)  # a non-identity station setup, told to emulators and clients
    cfg = SimKstRigConfig(kst=KstLoopback(link_reset_at_cycles=(1,), station_base_xyzabc=station))
    with build_sim_kst_rig(cfg, seed=3) as r:
        r.connect_all(timeout_s=5.0)
        yield r


def test_a_link_reset_then_disconnect_and_connect_carries_on(rig):
    arm, sim = rig.dump_arm, rig.sim.arms["dump"]
    model = rig.models["dump"]
    rig.on_cycle(0)
    q = arm.joint_positions()
    np.testing.assert_allclose(arm.flange_pose().matrix(), model.fk(q, "flange"), atol=1e-9)  # through World
    rig.on_cycle(1)  # the dump arm's link resets at its next line
    with pytest.raises(DeviceFault) as e:
        arm.move_to(q + 0.02, velocity_override=0.5, timeout_s=5.0)
    assert e.value.code == "CONNECTION_LOST"
    assert rig.sim.emulators["dump"].state == "hung" or not arm.connected
    arm.disconnect()
    arm.connect(timeout_s=5.0)
    np.testing.assert_array_equal(arm.joint_positions(), sim.joint_positions())
    arm.move_to(q + 0.02, velocity_override=0.5, timeout_s=5.0)
    np.testing.assert_allclose(sim.joint_positions(), q + 0.02, atol=1e-12)
    arm.move_to(q, velocity_override=0.5, timeout_s=5.0)


def test_a_connect_to_a_deaf_app_restarts_it(rig):
    arm, emu = rig.dump_arm, rig.sim.emulators["dump"]
    emu.reset_link(on_next_line=True)
    with pytest.raises(DeviceFault):
        arm.joint_positions(timeout_s=5.0)
    assert not arm.connected
    for _ in range(1000):  # let the emulator's acceptor notice (a synchronisation, not a timing requirement)
        if emu.state == "hung":
            break
        time.sleep(0.01)
    assert emu.state == "hung"
    arm.connect(timeout_s=5.0)  # no disconnect in between: the app is still deaf, so it is restarted
    assert arm.restarts == 1 and arm.joint_positions().shape == (7,)
