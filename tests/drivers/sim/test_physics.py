"""The pour's settings (`[physics]` of a sim rig file): validated, and used by the world."""

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.description import RigDescription
from drivers.rigs.sim import SimRigConfig
from drivers.sim.contacts import _PAIR, _DYNAMIC, _FROZEN_ROLE, _OTHER, _SUPPORT
from drivers.sim.physics import PhysicsConfig
from drivers.sim.world import SimWorld
from tests.drivers.sim.test_world import pour

RIG = RigDescription()


def test_a_rig_file_sets_the_physics_and_bad_values_name_the_key():
    cfg = SimRigConfig.model_validate({"physics": {"solver_iterations": 7, "contact_every_steps": 2}})
    assert cfg.physics.solver_iterations == 7 and cfg.physics.contact_every_steps == 2
    assert SimRigConfig().physics == PhysicsConfig()
    with pytest.raises(ValidationError, match="solver_iterations"):
        SimRigConfig.model_validate({"physics": {"solver_iterations": 0}})
    with pytest.raises(ValidationError, match="settle_iterations"):
        SimRigConfig.model_validate({"physics": {"settle_iterations": 5}})
    with pytest.raises(ValidationError, match="freeze_speed_m_s"):
        PhysicsConfig(freeze_speed_m_s=0.05, settle_speed_m_s=0.03)


def test_the_role_table_selects_dynamic_particles_on_supports_only():
    def pair(a, b):
        return _PAIR[8 * a + b]

    assert pair(_DYNAMIC, _SUPPORT) == 1 and pair(_DYNAMIC, _FROZEN_ROLE) == 1
    assert pair(_SUPPORT, _DYNAMIC) == 2 and pair(_FROZEN_ROLE, _DYNAMIC) == 2
    assert pair(_DYNAMIC, _DYNAMIC) == 0 and pair(_DYNAMIC, _OTHER) == 0 and pair(_SUPPORT, _FROZEN_ROLE) == 0


def test_fewer_solver_iterations_and_sparser_contacts_still_pour_the_load():
    """The levers change the data, not its bookkeeping: the load is conserved, the trace ends at the statics."""
    fast = PhysicsConfig(solver_iterations=5, contact_every_steps=2)
    results = {}
    for name, phys in (("today", PhysicsConfig()), ("fast", fast)):
        world = SimWorld(RIG, seed=4, physics=phys)
        res = pour(world, (0.2, 0.125), 0.45)
        win = world._windows[-1]
        assert res.landed_kg + res.spill_kg + res.retained_kg == pytest.approx(0.45, rel=1e-9)
        assert res.steps > 0 and res.settled
        np.testing.assert_allclose(win.forces[-1], world._static_forces())
        results[name] = (res, len(win.times))
        world.close()
    (today, n_today), (quick, n_quick) = results["today"], results["fast"]
    # Contacts read every 2nd step: about half the trace samples per physics step.
    assert n_quick / quick.steps < 0.7 * n_today / today.steps
