"""Material config and the dig's load distribution."""

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.description import BucketGeometry
from drivers.sim.material import LoadDistribution, MaterialConfig, bucket_capacity_kg, bucket_cavity_volume_m3


def test_defaults_are_limestone():
    m = MaterialConfig()
    assert m.particle_density_kg_m3 == 2700 and 1500 <= m.bulk_density_kg_m3 <= 1700
    assert 35 <= m.angle_of_repose_deg <= 40
    assert m.particle_radius_m == 0.008 and m.lateral_friction == 0.4
    assert 0.5 < m.packing_fraction < 0.7


def test_config_rejects_unknown_keys_and_impossible_densities():
    with pytest.raises(ValidationError):
        MaterialConfig(colour="grey")
    with pytest.raises(ValidationError):
        MaterialConfig(bulk_density_kg_m3=2800)


def test_particles_conserve_the_load_exactly():
    m = MaterialConfig()
    rng = np.random.default_rng(0)
    for load in (0.05, 0.4379, 0.9):
        bins, mass = m.particles_for(load, rng)
        assert mass.sum() == pytest.approx(load, rel=1e-12)
        assert abs(len(mass) - load / m.mean_particle_mass_kg()) <= 1
        radii = m.bin_radii_m()[bins]
        # Heavier particles are the bigger ones: mass ∝ r³.
        assert np.allclose(mass / radii**3, (mass / radii**3)[0])
    assert len(m.particles_for(0.0, rng)[1]) == 0


def test_bucket_capacity_comes_from_its_geometry():
    b = BucketGeometry()
    vol = bucket_cavity_volume_m3(b)
    assert vol == pytest.approx((0.11 - 0.008) * (0.09 - 0.008) * (0.06 - 0.004))
    assert bucket_capacity_kg(b, MaterialConfig(), heap_factor=1.0) == pytest.approx(vol * 1600)
    # Room for an overfull (collapse) dig of 130 % of the nominal 0.45 kg.
    assert bucket_capacity_kg(b, MaterialConfig()) > 1.3 * 0.45


def test_default_digs_span_the_papers_wide_variation():
    dist = LoadDistribution()
    cap = bucket_capacity_kg(BucketGeometry(), MaterialConfig())
    rng = np.random.default_rng(1)
    draws = np.array([dist.sample(rng, cap) for _ in range(4000)])
    frac = draws / dist.nominal_kg
    assert (frac < 0.5).mean() > 0.02 and (frac > 1.3).mean() > 0.02
    assert draws.min() >= dist.min_kg and draws.max() <= cap
    assert draws.mean() == pytest.approx(0.4379, abs=0.02)


def test_paper_fit_and_seeding():
    dist = LoadDistribution(kind="normal")
    a = [dist.sample(np.random.default_rng(7), 0.9) for _ in range(3)]
    b = [dist.sample(np.random.default_rng(7), 0.9) for _ in range(3)]
    assert a == b
    draws = np.array([dist.sample(np.random.default_rng(i), 0.9) for i in range(2000)])
    assert draws.mean() == pytest.approx(0.4379, abs=0.006)
    assert draws.std() == pytest.approx(0.06866, rel=0.1)


def test_sample_is_capped_by_the_bucket():
    dist = LoadDistribution(nominal_kg=2.0, sd_fraction=0.0, poor_weight=0.0, collapse_weight=0.0)
    assert dist.sample(np.random.default_rng(0), 0.9) == pytest.approx(0.9)
    with pytest.raises(ValueError):
        dist.sample(np.random.default_rng(0), 0.01)
