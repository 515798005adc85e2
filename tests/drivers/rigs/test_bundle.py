"""A rig is built unopened, connected by whoever runs it, and owns its devices and world: closing it (or leaving its
`with`) disconnects every device and closes the world, once."""

import pybullet as pb

from drivers.rigs.sim import build_sim_rig


def test_a_built_rig_is_not_connected_and_closing_it_closes_everything_once():
    said = []
    with build_sim_rig(seed=0) as rig:
        assert not any(dev.connected for dev in rig.devices.values())
        rig.on_connected = lambda: said.append(sorted(name for name, d in rig.devices.items() if d.connected))
        rig.connect_all()
        assert said == [["camera", "camera_arm", "dump_arm", "logger"]]  # told once every device is up
        client = rig.sim.world.client_id
        assert pb.isConnected(physicsClientId=client)
    assert not any(dev.connected for dev in rig.devices.values())
    assert not pb.isConnected(physicsClientId=client)
    rig.close()  # a second close does nothing


def test_the_planner_bound_to_an_arm_plans_what_the_rig_plans():
    with build_sim_rig(seed=0) as rig:
        q0 = rig.poses.dump_home
        traj = rig.plan([q0, rig.poses.dig_lift], arm="dump", override=0.5)
        bound = rig.plan.for_arm("dump")([q0, rig.poses.dig_lift], override=0.5)
        assert traj.duration_s == bound.duration_s > 0
