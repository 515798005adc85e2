"""The assembled simulated rig: its commissioning calibration makes the tared cells weigh the pile within the
issue's bounds (0.5 % of mass, 5 mm of CoG), through the whole chain: world, cells, ADC, logger, processing."""

import numpy as np
import pytest

from drivers.rigs.sim import SimRigConfig, build_sim_rig, commission_calibration
from orchestrator.processing import cog_xy, find_stable


def _stable(rig, settle_s=2.0):
    rig.clock.sleep(settle_s)
    s = rig.logger.read()
    r = find_stable(s.time_s, s.kg, window_s=0.5, band_kg=0.004, rate_hz=1000.0, cutoff_hz=5.0)
    assert r is not None
    return r.cells_kg


def test_tared_cells_weigh_the_pile_within_half_a_percent():
    rig = build_sim_rig(seed=9)
    world, poses, box = rig.sim.world, rig.poses, rig.description.box
    try:
        rig.connect_all()
        rig.logger.start_scan(1000.0)
        zero = _stable(rig)
        arm = rig.dump_arm
        arm.move_trajectory(rig.plan([arm.joint_positions(), poses.dig_lift]), 60.0)
        for position in (1, 5, 9, 3):
            world.load_bucket(0.45)  # as a dig leaves it, above the bin
            for targets in ([poses.approach[position], poses.hold[position]],
                            [poses.tip[position], poses.approach[position], poses.dig_lift]):
                arm.move_trajectory(rig.plan([arm.joint_positions(), *targets]), 60.0)
            cells = _stable(rig) - zero
            truth = world.truth()
            assert cells.sum() == pytest.approx(truth["box_mass_kg"], rel=0.005)
            np.testing.assert_allclose(cog_xy(cells, box.length_m, box.width_m), truth["cog_box_m"], atol=0.005)
    finally:
        world.close()


def test_commissioning_finds_each_cells_span_and_differs_by_seed():
    cfg = SimRigConfig()
    a, b = commission_calibration(cfg, seed=1), commission_calibration(cfg, seed=2)
    nominal = cfg.loadcells.nominal_calibration().span_kg_per_v
    assert a == commission_calibration(cfg, seed=1)
    assert a.span_kg_per_v != b.span_kg_per_v
    ratio = np.asarray(a.span_kg_per_v) / np.asarray(nominal)
    assert np.all(np.abs(ratio - 1) < 0.04) and np.any(np.abs(ratio - 1) > 0.002)  # the ±2.5 % spread, found
