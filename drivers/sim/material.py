"""The bulk material (limestone) and the dig's load distribution, as validated config.

Coarse-graining: the real stones are about 10 mm across (~1.4 g); simulating them at that size costs about 4× more
per dump than spheres of 8 mm radius (/work/shared/reference/granular-sim.md), so each simulated particle (16 mm,
~6 g) stands for about four stones. Mass is conserved exactly (the particle masses of a load are scaled to sum to
it), the bulk density of the settled pile is a parameter of the height field, and the contact parameters are
calibrated so the pile stands at the limestone's angle of repose; what is lost is detail below a particle's size
(a 0.45 kg load is ~75 particles) and the stones' shapes (spheres with rolling resistance instead).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.description import BucketGeometry


class MaterialConfig(BaseModel):
    """Limestone, coarse-grained. Densities kg/m³, lengths m, angles degrees; friction coefficients dimensionless.

    Friction and restitution are the coefficients of one contact; Bullet multiplies the two bodies' values, so the
    world gives each body the square root. Calibration (the 12-dump fill of tests/drivers/sim/test_world.py: 8 mm,
    1/240 s, 10 solver iterations, seeds 0–5): friction 0.4 (reference), rolling resistance 0.01 m (the spheres stand
    in for angular stones, which do not roll) and restitution 0 (a loose bed swallows impacts) leave the flanks at
    the angle of repose after the height field's relaxation (median flank slope 37–38°, upper flanks fitted at
    29–39°); with Bullet's raw product (0.4 × 0.4 = 0.16) or rolling resistance 0.0005 m the pile spreads to 10–25°.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    particle_density_kg_m3: float = Field(2700.0, gt=0, description="solid limestone")
    bulk_density_kg_m3: float = Field(1600.0, gt=0, description="loose pile; sets height-field heights from mass")
    angle_of_repose_deg: float = Field(38.0, ge=20.0, le=55.0, description="limestone: 35–40°")
    particle_radius_m: float = Field(0.008, gt=0.002, le=0.03,
                                     description="mean simulated radius (coarse-grained: real stones ~10 mm across)")
    radius_spread: float = Field(0.2, ge=0.0, lt=0.6,
                                 description="radii spread uniformly over mean × (1 ± spread)")
    radius_bins: int = Field(5, ge=1, le=16,
                             description="distinct radii: one collision shape each, so shapes are reused, not leaked")
    lateral_friction: float = Field(0.4, ge=0.0, description="friction coefficient of a contact")
    rolling_friction_m: float = Field(0.01, ge=0.0,
                                      description="a particle's rolling resistance arm (torque / normal force, m)")
    spinning_friction_m: float = Field(0.0005, ge=0.0)
    restitution: float = Field(0.0, ge=0.0, le=1.0, description="coefficient of restitution of a contact")
    colour_rgb: tuple[float, float, float] = Field((0.72, 0.71, 0.68), description="limestone grey, 0..1")

    @model_validator(mode="after")
    def _check(self) -> "MaterialConfig":
        if self.bulk_density_kg_m3 >= self.particle_density_kg_m3:
            raise ValueError("bulk density must be below the particle density (a pile has voids)")
        return self

    @property
    def packing_fraction(self) -> float:
        return self.bulk_density_kg_m3 / self.particle_density_kg_m3

    @property
    def tan_repose(self) -> float:
        return math.tan(math.radians(self.angle_of_repose_deg))

    def bin_radii_m(self) -> np.ndarray:
        """The `radius_bins` radii (m), evenly spaced over mean × (1 ± spread)."""
        if self.radius_bins == 1 or self.radius_spread == 0:
            return np.full(self.radius_bins, self.particle_radius_m)
        return self.particle_radius_m * np.linspace(1 - self.radius_spread, 1 + self.radius_spread, self.radius_bins)

    def mean_particle_mass_kg(self) -> float:
        """Mean mass of one particle when the bins are drawn with equal probability."""
        r = self.bin_radii_m()
        return float(np.mean(4.0 / 3.0 * math.pi * r**3) * self.particle_density_kg_m3)

    def particles_for(self, mass_kg: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Split a load into particles: (bin index (n,), mass kg (n,)) with Σ mass = `mass_kg` exactly.

        The count is the load over the mean particle mass; each particle's mass is proportional to its r³, scaled so
        the load is conserved (the density of the simulated spheres deviates from 2.7 g/cm³ by the rounding, ≤ a
        particle's share).
        """
        if mass_kg <= 0:
            return np.zeros(0, dtype=int), np.zeros(0)
        n = max(1, round(mass_kg / self.mean_particle_mass_kg()))
        bins = rng.integers(0, self.radius_bins, size=n)
        r3 = self.bin_radii_m()[bins] ** 3
        return bins, mass_kg * r3 / r3.sum()


def bucket_cavity_volume_m3(bucket: BucketGeometry) -> float:
    """Inner volume of the bucket: its outer length × width × depth less the walls and the floor."""
    w = bucket.wall_m
    return (bucket.length_m - 2 * w) * (bucket.width_m - 2 * w) * (bucket.depth_m - w)


def bucket_capacity_kg(bucket: BucketGeometry, material: MaterialConfig, heap_factor: float = 1.25) -> float:
    """Most the bucket can carry: the struck (level-full) cavity at bulk density times a heap factor for the cone
    above the opening (1.25 is a typical heaped/struck ratio for a loader bucket)."""
    return bucket_cavity_volume_m3(bucket) * material.bulk_density_kg_m3 * heap_factor


class LoadDistribution(BaseModel):
    """The mass one dig puts in the bucket, kg.

    The paper (sec. 4.2) prepared loads "within a large variation": fullness below 50 % when irregular stones jam,
    90–110 % for a normal dig, above 130 % when the face collapses into the bucket; its measured bucket masses fit
    N(0.4379, 0.06866) kg. `kind="mixture"` (default) draws a normal dig N(nominal, sd_fraction × nominal) with
    probability 1 − poor_weight − collapse_weight, a poor dig uniform over `poor_range` × nominal, or a collapse
    uniform over `collapse_range` × nominal; its mean is about the paper's. `kind="normal"` is the paper's fit,
    N(paper_mean_kg, paper_sd_kg). Either is truncated to [min_kg, bucket capacity] by redrawing.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["mixture", "normal"] = "mixture"
    nominal_kg: float = Field(0.45, gt=0, description="a 100 % full dig")
    sd_fraction: float = Field(0.10, ge=0, description="spread of a normal dig, fraction of nominal")
    poor_weight: float = Field(0.12, ge=0, le=1)
    poor_range: tuple[float, float] = (0.30, 0.70)
    collapse_weight: float = Field(0.10, ge=0, le=1)
    collapse_range: tuple[float, float] = (1.20, 1.45)
    paper_mean_kg: float = 0.4379
    paper_sd_kg: float = 0.06866
    min_kg: float = Field(0.05, ge=0)

    @model_validator(mode="after")
    def _check(self) -> "LoadDistribution":
        if self.poor_weight + self.collapse_weight > 1:
            raise ValueError("poor_weight + collapse_weight must not exceed 1")
        for name in ("poor_range", "collapse_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name}: need 0 <= low <= high, got {(lo, hi)}")
        return self

    def _draw(self, rng: np.random.Generator) -> float:
        if self.kind == "normal":
            return float(rng.normal(self.paper_mean_kg, self.paper_sd_kg))
        u = rng.random()
        if u < self.poor_weight:
            return float(rng.uniform(*self.poor_range) * self.nominal_kg)
        if u < self.poor_weight + self.collapse_weight:
            return float(rng.uniform(*self.collapse_range) * self.nominal_kg)
        return float(rng.normal(self.nominal_kg, self.sd_fraction * self.nominal_kg))

    def sample(self, rng: np.random.Generator, capacity_kg: float) -> float:
        """One dig's mass in kg, within [min_kg, capacity_kg]."""
        if capacity_kg <= self.min_kg:
            raise ValueError(f"bucket capacity {capacity_kg:.3f} kg is below min_kg {self.min_kg:.3f} kg")
        for _ in range(1000):
            m = self._draw(rng)
            if self.min_kg <= m <= capacity_kg:
                return m
        return float(np.clip(m, self.min_kg, capacity_kg))
