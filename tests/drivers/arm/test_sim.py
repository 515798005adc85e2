"""The simulated arm: kinematic motion in simulated time, limits checked before moving, noisy torque sensing that
carries the payload, faults, and the bucket's effects on the world (dig loads it, tipping over the box pours)."""

import numpy as np
import pytest

from drivers.errors import DeviceFault, DriverTimeout, LimitViolation, NotConnected
from drivers.rigs.sim import SimRigConfig, build_sim_rig
from drivers.sim.faults import FaultConfig, FaultSpec
from orchestrator.rigs import payload_estimator


@pytest.fixture(scope="module")
def rig():
    with build_sim_rig(seed=5) as r:
        r.connect_all()
        yield r


def _go(rig, targets, override=0.8):
    arm = rig.dump_arm
    traj = rig.plan([arm.joint_positions(), *targets], arm="dump", override=override)
    return arm.move_trajectory(traj, timeout_s=60.0)


def test_dig_loads_the_bucket_and_torques_weigh_it(rig):
    world, poses = rig.sim.world, rig.poses
    assert world.bucket_content_kg == 0.0
    t0 = world.now()
    res = _go(rig, [poses.dig_lift, poses.dig, poses.dig_lift])
    assert world.now() - t0 == pytest.approx(res.duration_s)  # motions take simulated time
    load = world.bucket_content_kg
    assert 0.05 <= load <= world.bucket_capacity_kg
    _go(rig, [poses.approach[5], poses.hold[5]])
    estimate = payload_estimator(rig.models["dump"])
    q = rig.dump_arm.joint_positions()
    est = np.mean([estimate(rig.dump_arm.measured_torques(), q) for _ in range(20)])
    assert est == pytest.approx(load, abs=0.05)
    # tipping over the box pours the load: the bucket empties and the pile grows by what landed
    before = world.truth()["box_mass_kg"]
    _go(rig, [poses.tip[5], poses.approach[5], poses.dig_lift])
    assert world.bucket_content_kg == 0.0
    truth = world.truth()
    landed = truth["box_mass_kg"] - before
    assert landed + truth["last_pour"]["spill_kg"] == pytest.approx(load, rel=0.01)
    assert landed > 0.5 * load


def test_limits_are_checked_before_anything_moves(rig):
    arm, world = rig.dump_arm, rig.sim.world
    q0, t0 = arm.joint_positions(), world.now()
    traj = rig.plan([q0, q0 + 0.1], arm="dump")
    bad = traj.positions.copy()
    bad[-1, 3] = 3.0  # A4 beyond ±120°
    from drivers.types import JointTrajectory
    with pytest.raises(LimitViolation, match="joint 4"):
        arm.move_trajectory(JointTrajectory(traj.time_s, bad, traj.velocities, traj.accelerations), 60.0)
    np.testing.assert_array_equal(arm.joint_positions(), q0)
    assert world.now() == t0
    with pytest.raises(DriverTimeout):
        arm.move_trajectory(traj, timeout_s=traj.duration_s / 2)
    np.testing.assert_array_equal(arm.joint_positions(), q0)


def test_protective_stop_stops_partway_and_connection_loss_is_final():
    cfg = SimRigConfig(faults=FaultConfig(faults=(FaultSpec(kind="arm.protective_stop", at_cycles=(1,)),
                                                  FaultSpec(kind="arm.connection_lost", at_cycles=(2,)))))
    with build_sim_rig(cfg, seed=1) as r:
        r.connect_all()
        arm, world = r.dump_arm, r.sim.world
        r.on_cycle(1)
        q0, t0 = arm.joint_positions(), world.now()
        traj = r.plan([q0, r.poses.dig_lift], arm="dump")
        with pytest.raises(DeviceFault) as e:
            arm.move_trajectory(traj, 60.0)
        assert e.value.code == "PROTECTIVE_STOP" and e.value.recoverable
        q = arm.joint_positions()
        assert not np.allclose(q, r.poses.dig_lift) and world.now() - t0 < traj.duration_s
        arm.move_to(r.poses.dig_lift, 0.8, 60.0)  # recovers: a new motion from where it stopped
        np.testing.assert_allclose(arm.joint_positions(), r.poses.dig_lift, atol=1e-9)
        r.on_cycle(2)
        with pytest.raises(DeviceFault) as e:
            arm.joint_positions()
        assert e.value.code == "CONNECTION_LOST" and not e.value.recoverable
        with pytest.raises(NotConnected):
            arm.joint_positions()
