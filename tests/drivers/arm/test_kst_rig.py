"""The `sim-kst` rig: both arms through the KST client against emulators of the simulated arms, end to end."""

import json

import numpy as np
import pytest

from drivers.errors import DeviceFault
from tests.orchestrator.runcheck import SMALL_PROTOCOL, check_complete, only_run, run_collect


def test_collect_on_sim_kst_end_to_end(tmp_path):
    small = tmp_path / "small.toml"
    small.write_text(SMALL_PROTOCOL)
    out = tmp_path / "runs"
    r = run_collect("--rig", "sim-kst", "--positions", "2", "--cycles", "2", "--protocol", str(small), "--out",
                    str(out), "--seed", "4")
    assert r.returncode == 0, r.stderr
    run = only_run(out)
    recs = check_complete(run, 2, 2)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["rig"]["backend"] == "sim-kst"
    devices = manifest["devices"]["worker1"]
    assert devices["dump_arm"]["backend"] == devices["camera_arm"]["backend"] == "kst"
    assert sum(rec["valid"] for rec in recs) >= 3
    for rec in recs:
        assert rec["timings_s"]["hold"] >= 0.5 and rec["timings_s"]["dig"] > 1.0  # simulated time moved
        assert len(rec["images"]) >= 2 and rec["sim_truth"]["bucket_mass_kg"] > 0  # it dug and it poured
        if rec["valid"]:
            assert rec["box_mass_after_kg"] == pytest.approx(rec["sim_truth"]["box_mass_after_kg"], abs=0.01)


def test_sim_kst_rig_in_process_moves_the_simulated_arms_and_closes_its_servers():
    from drivers.rigs.sim_kst import build_sim_kst_rig

    with build_sim_kst_rig(seed=2) as rig:
        rig.connect_all(timeout_s=5.0)
        emu = rig.sim.emulators["dump"]
        assert emu.address[0] == "127.0.0.1" and emu.port
        q0 = rig.dump_arm.joint_positions()
        traj = rig.plan([q0, rig.poses.dig_lift, rig.poses.dig, rig.poses.dig_lift], arm="dump", override=0.6)
        t0 = rig.clock.now()
        res = rig.dump_arm.move_trajectory(traj, timeout_s=30.0)
        assert rig.sim.world.bucket_content_kg > 0  # the emulated motion dug through the material
        # Simulated time moved by what the emulated arm took: jRelVel scales velocity only, so less than the plan.
        assert res.duration_s == pytest.approx(rig.clock.now() - t0) and 0 < res.duration_s < traj.duration_s
        np.testing.assert_allclose(rig.sim.arms["dump"].joint_positions(), rig.poses.dig_lift)
        into_table = rig.poses.camera_home + [0, 1.9, 0, 0, 0, 0, 0]  # within range, but through the table
        with pytest.raises(DeviceFault) as e:  # the server refuses a colliding target: nak
            rig.camera_arm.move_to(into_table, 0.5, timeout_s=10.0)
        assert e.value.code == "NAK"
        np.testing.assert_allclose(rig.camera_arm.joint_positions(), rig.poses.camera_home)
    assert all(e.port is None and e._acceptor is None for e in rig.sim.emulators.values())
