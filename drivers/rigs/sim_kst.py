"""The `sim-kst` rig: the simulated lab with both arms behind the KST protocol. Each simulated arm is served by a KST
emulator (drivers.arm.kst_sim) on loopback and driven by the real KST client, so `collect --rig sim-kst`
exercises the client end to end.
"""

from __future__ import annotations

import threading
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drivers.arm.kst import xyzabc_to_matrix
from drivers.arm.kst_sim import KstEmulator, LoopbackKstArm
from drivers.rigs.bundle import Rig, SimParts
from drivers.rigs.sim import SimRigConfig, build_sim_rig
from drivers.robot.collision import CollisionChecker


class KstLoopback(BaseModel):
    """How the `sim-kst` rig's KST emulators serve the simulated arms (always on 127.0.0.1, free ports)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_factor: float = Field(0.0, ge=0, description="wall seconds per simulated motion second (0: at once)")
    check_collisions: bool = Field(True, description="nak joint targets that collide with the scene or the other "
                                                     "arm at its current joints")
    late_clear_s: float = Field(0.001, ge=0, le=1.0, description="the emulated server's time from a main-thread "
                                "reply to its clear of the command string (a line arriving meanwhile is lost)")
    station_base_xyzabc: tuple[float, float, float, float, float, float] = Field(
        (0.0,) * 6, description="each robot base in the emulated Sunrise World frame (mm, rad), told to the "
                                "emulators and to the clients, as a lab's station setup and rig file would")
    link_reset_at_cycles: tuple[int, ...] = Field((), description="cycles (ordinals from 0) at whose start the "
                                                  "link of `link_reset_arm` is reset at its next line (a fault)")
    link_reset_arm: Literal["dump", "camera"] = "dump"


class SimKstRigConfig(SimRigConfig):
    """The simulated lab with both arms behind the KST protocol on loopback."""

    backend: Literal["sim-kst"] = "sim-kst"
    kst: KstLoopback = KstLoopback()


def build_sim_kst_rig(config: SimKstRigConfig | None = None, seed: int = 0) -> Rig:
    """`build_sim_rig`, with both arms replaced by KST clients of emulators wrapping the same simulated arms (so
    digging, pouring and the simulated clock behave as on the plain sim rig, except that a KST joint motion scales
    velocity only and so takes its own time). Not connected: each emulator is the KST app on that arm's cabinet; it
    starts when its client connects and closes when it disconnects; an app left deaf by a link that dropped without
    `end` is restarted at the client's next connect, standing in for the operator who restarts it on the smartPAD.
    One lock serialises the two emulators' use of the shared world; the orchestrator itself calls the world
    (camera, logger, clock) only while no motion is in flight, since every KST motion call returns after the
    end-of-motion ack."""
    config = config or SimKstRigConfig()
    base = build_sim_rig(config, seed=seed)
    models, sims = base.models, base.sim.arms
    checker = CollisionChecker(config.description, models) if config.kst.check_collisions else None
    lock = threading.RLock()

    def target_check(role: str):
        other = "camera" if role == "dump" else "dump"

        def check(q: np.ndarray) -> None:
            # The other arm's joints as simulated: not through its joint_positions(), which draws injected faults.
            checker.check({role: q, other: sims[other].true_joint_positions()}, f"{role} arm target")
        return check if checker is not None else None

    station = xyzabc_to_matrix(config.kst.station_base_xyzabc)
    clients, emulators = {}, {}
    for role, sim in sims.items():
        model = models[role]
        emulators[role] = KstEmulator(sim, host="127.0.0.1", port=0, speed_factor=config.kst.speed_factor,
                                      late_clear_s=config.kst.late_clear_s, station_base=station,
                                      target_check=target_check(role), lock=lock)
        clients[role] = LoopbackKstArm(emulators[role], name=sim.name, role=role, base_to_world=model.base,
                                       station_base=station, lower=model.lower, upper=model.upper,
                                       limits=(model.vmax, model.amax, model.jmax), clock=base.clock.now)
    on_cycle = base.on_cycle
    if config.kst.link_reset_at_cycles:
        resets, arm, base_on_cycle = set(config.kst.link_reset_at_cycles), config.kst.link_reset_arm, base.on_cycle

        def on_cycle(k: int) -> None:
            base_on_cycle(k)
            if k in resets:
                emulators[arm].reset_link(on_next_line=True)
    return Rig(description=base.description, dump_arm=clients["dump"], camera_arm=clients["camera"],
               camera=base.camera, logger=base.logger, operator=base.operator, clock=base.clock, models=models,
               poses=base.poses, plan=base.plan, kind="sim-kst", truth=base.truth, on_cycle=on_cycle,
               sim=SimParts(world=base.sim.world, faults=base.sim.faults, arms=sims, emulators=emulators))
