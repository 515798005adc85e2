"""A minimal `CornerForceSource` for tests: the box on its four cells, point masses that land, a settable clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.description import BoxGeometry
from drivers.sim.loadcells import LoadCellConfig

G = LoadCellConfig().gravity_m_s2  # the g the chain divides by, so kg in is kg out


def corner_split(mass_kg: float, x_m: float, y_m: float, box: BoxGeometry) -> np.ndarray:
    """kg on cells 1..4 for a point mass at (x, y) in the box frame: bilinear, so that x = L(m2+m3)/M and
    y = W(m3+m4)/M hold exactly."""
    u, v = x_m / box.length_m, y_m / box.width_m
    return mass_kg * np.array([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v])


@dataclass
class Landing:
    time_s: float
    split_kg: np.ndarray        # (4,) static kg per cell once landed
    impulse_ns: float = 0.0     # extra momentum delivered as a half-sine pulse, N·s in total
    pulse_s: float = 0.02


class FakeWorld:
    """The true forces: box tare (centred) plus every landed mass, with optional landing impacts; `t` is the clock."""

    def __init__(self, box: BoxGeometry | None = None, t0: float = 0.0) -> None:
        self.box = box or BoxGeometry()
        self.t = t0
        self.landings: list[Landing] = []
        self.corner_calls = 0

    def now(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s

    def drop(self, mass_kg: float, x_m: float, y_m: float, at_s: float | None = None, impulse_ns: float = 0.0,
             pulse_s: float = 0.02) -> None:
        t = self.t if at_s is None else at_s
        self.landings.append(Landing(t, corner_split(mass_kg, x_m, y_m, self.box), impulse_ns, pulse_s))

    def place_on_cell(self, mass_kg: float, cell: int, at_s: float | None = None) -> None:
        """A mass exactly over one cell (1..4): the whole weight on that cell, as for a two-point calibration."""
        split = np.zeros(4)
        split[cell - 1] = mass_kg
        self.landings.append(Landing(self.t if at_s is None else at_s, split))

    def static_kg(self, t: float) -> np.ndarray:
        kg = np.full(4, self.box.mass_kg / 4.0)
        for ld in self.landings:
            if ld.time_s <= t:
                kg = kg + ld.split_kg
        return kg

    def true_mass_kg(self, t: float) -> float:
        return float(self.static_kg(t).sum() - self.box.mass_kg)

    def corner_forces(self, times_s: np.ndarray) -> np.ndarray:
        self.corner_calls += 1
        t = np.asarray(times_s, dtype=float)[:, None]
        kg = np.full((len(t), 4), self.box.mass_kg / 4.0)
        for ld in self.landings:
            kg = kg + (t >= ld.time_s) * ld.split_kg
        force = kg * G
        for ld in self.landings:
            if ld.impulse_ns:
                # Half-sine pulse with area `impulse_ns`, shared between the cells like the mass itself.
                total = ld.split_kg.sum()
                tau = t - ld.time_s
                inside = (tau >= 0) & (tau < ld.pulse_s)
                peak = ld.impulse_ns * np.pi / (2 * ld.pulse_s)
                force = force + inside * peak * np.sin(np.pi * tau / ld.pulse_s) * (ld.split_kg / total)
        return force
