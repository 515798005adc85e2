"""Fault injection for simulated devices, set by config: a rate per opportunity, or at given cycles.

A simulated device asks `injector.fire(kind)` at each place where that fault could happen on a real rig (a motion,
a capture, a read); the injector answers from its own seeded RNG, so the same seed injects the same faults, and
keeps a log of what it fired so tests can check that every injected fault is accounted for.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

FaultKind = Literal[
    "arm.protective_stop",       # a motion ends early with a protective stop
    "arm.connection_lost",       # the arm stops answering for good
    "camera.timeout",            # a capture never returns a frame
    "camera.black_frame",        # a capture returns an all-black frame
    "camera.connection_lost",
    "logger.overrun",            # the scan buffer overflowed: samples lost, the scan stops
    "logger.stuck_channel",      # one channel repeats one code for the rest of the read
    "logger.connection_lost",
]


class FaultSpec(BaseModel):
    """One fault: fire with probability `rate` at each opportunity, and/or at the first opportunity of each cycle
    listed in `at_cycles`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: FaultKind
    rate: float = Field(0.0, ge=0.0, le=1.0)
    at_cycles: tuple[int, ...] = ()


class FaultConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    faults: tuple[FaultSpec, ...] = ()


@dataclass
class FiredFault:
    kind: str
    cycle: int | None
    detail: str = ""


@dataclass
class FaultInjector:
    """Decides when a configured fault fires. `cycle` is set by whoever runs the cycles (the orchestrator, via the
    simulated rig); faults listed by cycle fire once at that cycle's first opportunity."""

    config: FaultConfig = field(default_factory=FaultConfig)
    seed: int = 0
    cycle: int | None = None
    fired: list[FiredFault] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0xFA17])
        self._done_at: set[tuple[str, int]] = set()

    def set_cycle(self, cycle: int | None) -> None:
        self.cycle = cycle

    def fire(self, kind: str, detail: str = "") -> bool:
        hit = False
        for spec in self.config.faults:
            if spec.kind != kind:
                continue
            if self.cycle is not None and self.cycle in spec.at_cycles and (kind, self.cycle) not in self._done_at:
                self._done_at.add((kind, self.cycle))
                hit = True
            # Draw even when already hit so the random stream does not depend on the at_cycles list.
            if spec.rate > 0 and self._rng.random() < spec.rate:
                hit = True
        if hit:
            self.fired.append(FiredFault(kind, self.cycle, detail))
        return hit
