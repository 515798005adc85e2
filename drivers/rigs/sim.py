"""The simulated lab assembled: one shared PyBullet world, two simulated arms, the camera on the camera arm, the
load logger under the box, an unattended operator that empties the box, and the solved, checked poses.

`SimRigConfig` is the whole configuration of a simulated rig (what `--rig sim` means, or a TOML file with
`backend = "sim"`); it lands in the run manifest, so a run can be reproduced from it and its seed. The devices come
back not connected; the rig owns its world (`with build_sim_rig() as rig:` closes it).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drivers.arm.sim import SimArm
from drivers.camera.sim import SimCamera
from drivers.loadlogger.sim import SimLoadLogger
from drivers.operator.unattended import UnattendedOperator
from drivers.description import RigDescription
from drivers.rigs.bundle import Rig, SimParts
from drivers.rigs.motion import Planner, arm_models, solve_poses
from drivers.robot.model import load_pybullet
from drivers.robot.trajectory import check_trajectory
from drivers.sim.faults import FaultConfig, FaultInjector
from drivers.sim.loadcells import LoadCellConfig
from drivers.sim.material import LoadDistribution, MaterialConfig
from drivers.sim.physics import PhysicsConfig
from drivers.sim.pile import G
from drivers.sim.render import RenderConfig
from drivers.sim.world import SimWorld
from drivers.types import Calibration


class SimRigConfig(BaseModel):
    """Everything that makes one simulated rig; every section is validated and unknown keys are refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Literal["sim"] = "sim"
    description: RigDescription = RigDescription()
    material: MaterialConfig = MaterialConfig()
    dig: LoadDistribution = LoadDistribution()
    loadcells: LoadCellConfig = LoadCellConfig()
    render: RenderConfig = RenderConfig()
    physics: PhysicsConfig = PhysicsConfig()
    faults: FaultConfig = FaultConfig()
    torque_noise_nm: float = Field(0.15, ge=0, description="joint torque sensor noise, N·m rms")
    max_payload_kg: float = Field(1.0, gt=0, description="payload the poses are checked for (torque limits)")
    gui: bool = False


class _SimClock:
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def now(self) -> float:
        return self.world.now()

    def sleep(self, seconds: float) -> None:
        self.world.advance(max(0.0, seconds))


class _CalibrationBench:
    """The commissioning bench: the empty box on its cells, and a reference mass that can sit right over one cell.

    A CornerForceSource with its own clock, so calibrating never touches the world's time or pile."""

    def __init__(self, box_mass_kg: float) -> None:
        self.t = 0.0
        self.cells_kg = np.full(4, box_mass_kg / 4.0)

    def now(self) -> float:
        return self.t

    def corner_forces(self, times_s: np.ndarray) -> np.ndarray:
        return np.tile(self.cells_kg * G, (len(times_s), 1))


def commission_calibration(config: SimRigConfig, seed: int, reference_kg: float = 2.0) -> Calibration:
    """Two-point calibration of each cell, as a lab does at commissioning: read the empty box, then a reference
    mass placed right over each cell in turn; span = reference / (loaded − empty volts). It reads the same cells as
    the rig's logger (same seed) through the whole signal chain, so it knows no hidden parameter."""
    bench = _CalibrationBench(config.description.box.mass_kg)
    logger = SimLoadLogger(bench, config.loadcells, seed=seed)
    logger.connect()
    logger.start_scan(1000.0)

    def settled_volts() -> np.ndarray:
        bench.t += 2.0
        block = logger.read()
        return block.volts[block.time_s > bench.t - 1.0].mean(axis=0)

    empty = settled_volts()
    spans = []
    for cell in range(4):
        bench.cells_kg[cell] += reference_kg
        spans.append(reference_kg / (settled_volts()[cell] - empty[cell]))
        bench.cells_kg[cell] -= reference_kg
    logger.disconnect()
    return Calibration(zero_v=tuple(float(v) for v in empty), span_kg_per_v=tuple(float(s) for s in spans))


def build_sim_rig(config: SimRigConfig | None = None, seed: int = 0) -> Rig:
    """The simulated lab of `config` (the defaults if None), its randomness drawn from `seed`; not connected."""
    config = config or SimRigConfig()
    d = config.description
    models = arm_models(d)
    poses = solve_poses(d, models, config.max_payload_kg)
    plan = Planner(models)
    world = SimWorld(d, config.material, seed=seed, gui=config.gui, render_config=config.render,
                     physics=config.physics)
    faults = FaultInjector(config.faults, seed=seed)
    bodies = {k: load_pybullet(world.client_id, m) for k, m in models.items()}
    bin_ = d.bin
    bx, by, bz = bin_.center_xyz_m

    def in_material(xyz: np.ndarray) -> bool:
        """The bucket's opening is below the material surface inside the bin."""
        return (abs(xyz[0] - bx) < bin_.length_m / 2 and abs(xyz[1] - by) < bin_.width_m / 2
                and xyz[2] < bz + bin_.fill_height_m)

    dump = SimArm(world, models["dump"], bodies["dump"], role="dump", name="dump_arm", seed=seed, faults=faults,
                  planner=plan.for_arm("dump"), checker=lambda tr: check_trajectory(tr, models["dump"], 1.0),
                  dig_mass=lambda rng: config.dig.sample(rng, world.bucket_capacity_kg), in_material=in_material,
                  torque_noise_nm=config.torque_noise_nm, q0=poses.dump_home)
    cam_arm = SimArm(world, models["camera"], bodies["camera"], role="camera", name="camera_arm", seed=seed + 1,
                     faults=faults, planner=plan.for_arm("camera"),
                     checker=lambda tr: check_trajectory(tr, models["camera"], 1.0),
                     torque_noise_nm=config.torque_noise_nm, q0=poses.camera_home)
    camera = SimCamera(world, cam_arm.tool_pose, d.camera, faults=faults)
    logger = SimLoadLogger(world, config.loadcells, seed=seed, faults=faults)
    logger.set_calibration(commission_calibration(config, seed))
    operator = UnattendedOperator({"empty_box": world.empty_box})

    mark = {"pours": None}

    def on_cycle(k: int) -> None:
        faults.set_cycle(k)
        mark["pours"] = world.pours

    def truth() -> dict:
        """The cycle's truth; the pour keys are null when this cycle did not pour (it failed before its dump)."""
        t = world.truth()
        last = (t.get("last_pour") or {}) if world.pours != mark["pours"] else {}
        return {"bucket_mass_kg": last.get("bucket_mass_kg"), "landed_kg": last.get("landed_kg"),
                "retained_kg": last.get("retained_kg"), "spill_kg": last.get("spill_kg"),
                "box_mass_after_kg": t["box_mass_kg"], "cog_after_m": t["cog_box_m"],
                "spill_total_kg": t.get("spill_kg_total")}

    return Rig(description=d, dump_arm=dump, camera_arm=cam_arm, camera=camera, logger=logger, operator=operator,
               clock=_SimClock(world), models=models, poses=poses, plan=plan, kind="sim", truth=truth,
               on_cycle=on_cycle, sim=SimParts(world=world, faults=faults, arms={"dump": dump, "camera": cam_arm}))
