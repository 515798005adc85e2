"""benchmarks/rig_realism.py's bookkeeping: the figures from cycle records, and the rig-config overrides."""

import importlib.util
from pathlib import Path

import pytest
from pydantic import ValidationError

_spec = importlib.util.spec_from_file_location(
    "rig_realism", Path(__file__).resolve().parents[3] / "benchmarks" / "rig_realism.py")
rr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rr)


def record(fill, after_kg, cog, commanded, landed, sensor_kg, sensor_cog, spill=0.0):
    return {"valid": True, "fill_id": fill, "commanded_xy_m": list(commanded), "box_mass_after_kg": sensor_kg,
            "cog_after_m": list(sensor_cog),
            "sim_truth": {"box_mass_after_kg": after_kg, "cog_after_m": list(cog), "landed_kg": landed,
                          "bucket_mass_kg": landed + spill, "spill_kg": spill}}


def test_the_landed_material_is_found_from_the_piles_moments():
    # Dump 1 lands 0.4 kg at (0.10, 0.05) for a commanded (0.10, 0.06): 10 mm off. Dump 2 lands 0.4 kg at
    # (0.20, 0.05), exactly where commanded, which moves the pile's CoG to (0.15, 0.05).
    recs = [record("f", 0.4, (0.10, 0.05), (0.10, 0.06), 0.4, 0.402, (0.1003, 0.05)),
            record("f", 0.8, (0.15, 0.05), (0.20, 0.05), 0.4, 0.799, (0.15, 0.0504), spill=0.05)]
    fig = rr.figures([{"records": recs, "pours": [(1, 0.2, 400), (2, 0.2, 420)], "slopes": [38.0], "cpu_s": 1.0}])
    assert fig["landed-commanded mm mean"] == pytest.approx(5.0, abs=1e-6)
    assert fig["landed-commanded mm p95"] == pytest.approx(9.5, abs=1e-6)
    assert fig["mass err p95 g"] == pytest.approx(1.0 + 0.95 * (2.0 - 1.0), abs=1e-6)
    assert fig["CoG err p95 mm"] == pytest.approx(0.3 + 0.95 * (0.4 - 0.3), abs=1e-6)
    assert fig["spill g mean"] == pytest.approx(25.0) and fig["bucket g mean"] == pytest.approx(425.0)
    assert fig["steps / pour"] == 410 and fig["CPU s / cycle"] == 0.5 and fig["repose deg (median)"] == 38.0


def test_overrides_are_typed_and_a_wrong_key_names_itself():
    cfg = rr.rig_config("sim", ["physics.solver_iterations=5", "material.particle_radius_m=0.009"])
    assert cfg.physics.solver_iterations == 5 and cfg.material.particle_radius_m == 0.009
    with pytest.raises(ValidationError, match="solver_iteration"):
        rr.rig_config("sim", ["physics.solver_iteration=5"])
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        rr.rig_config("sim", ["physics.solver_iterations"])
