"""How the pour is simulated: the solver and the thresholds that decide when a dump has settled, as validated config
(the rig file's `[physics]` section, `drivers.rigs.sim.SimRigConfig.physics`).

Why a section of its own: these are the levers of the pour's cost (issue 16), and each one changes the data, so each
must be measurable side by side (`benchmarks/rig_realism.py`) and recorded with the rig in the run manifest. The
defaults are the values the material was calibrated with (drivers/sim/material.py) and every run so far was
collected with; a rig file that leaves the section out collects exactly the same data as before it existed.

The physics step itself (1/240 s) is not here: at 1/120 s particles tunnel out of the box
(/work/shared/reference/granular-sim.md), so it is not a lever.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

DT = 1.0 / 240.0            # physics step, s: 1/120 lets particles tunnel out of the box (reference)


class PhysicsConfig(BaseModel):
    """The pour's solver and settling thresholds. Speeds m/s, times s, angles degrees."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    solver_iterations: int = Field(10, ge=1, le=100,
                                   description="Bullet's constraint-solver iterations per step (the calibration's 10)")
    settle_speed_m_s: float = Field(0.03, gt=0.0, le=1.0,
                                    description="the dump has settled when no dynamic particle is faster")
    freeze_speed_m_s: float = Field(0.02, gt=0.0, le=1.0,
                                    description="a particle in the box this slow for two checks in a row turns static")
    check_every_steps: int = Field(6, ge=1, le=48,
                                   description="physics steps between the settle, freeze and spill checks (6 = 25 ms)")
    contact_every_steps: int = Field(1, ge=1, le=8,
                                     description="read the contact forces on the box every n-th step once material "
                                                 "is in it; the load trace is interpolated in between")
    spawn_margin_deg: float = Field(5.0, ge=0.0, le=30.0,
                                    description="spawn the particles this much tilt before the content would move")
    settle_cap_s: float = Field(3.0, gt=0.0, le=30.0,
                                description="longest the material may go on moving after the bucket's motion, s")

    @model_validator(mode="after")
    def _check(self) -> "PhysicsConfig":
        if self.freeze_speed_m_s > self.settle_speed_m_s:
            raise ValueError(f"physics.freeze_speed_m_s ({self.freeze_speed_m_s}) must not exceed "
                             f"physics.settle_speed_m_s ({self.settle_speed_m_s}): a particle frozen while faster "
                             "than 'settled' would stop a dump that has not settled; lower freeze_speed_m_s")
        return self


__all__ = ["DT", "PhysicsConfig"]
