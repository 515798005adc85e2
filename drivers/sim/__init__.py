"""The simulated lab: world, material, pile, load cells and fault injection."""

from drivers._quiet import import_pybullet_quietly

import_pybullet_quietly()
