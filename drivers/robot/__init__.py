"""Robot models: URDFs, kinematics, collisions and trajectories (Pinocchio, coal, Ruckig, PyBullet)."""

from drivers._quiet import import_pybullet_quietly

import_pybullet_quietly()
