"""Shared, once-per-session robot fixtures: the default rig, its two arm models, the collision checker, the poses."""

import pybullet as p
import pytest

from drivers.description import RigDescription
from drivers.robot.collision import CollisionChecker
from drivers.robot.model import load_arm
from drivers.robot.poses import solve_rig_poses


@pytest.fixture(scope="session")
def rig():
    return RigDescription()


@pytest.fixture(scope="session")
def dump(rig):
    return load_arm(rig.dump_arm, rig)


@pytest.fixture(scope="session")
def camera(rig):
    return load_arm(rig.camera_arm, rig)


@pytest.fixture(scope="session")
def checker(rig, dump, camera):
    return CollisionChecker(rig, {"dump": dump, "camera": camera})


@pytest.fixture(scope="session")
def poses(rig, dump, camera, checker):
    return solve_rig_poses(rig, dump, camera, checker)


@pytest.fixture
def bullet():
    client = p.connect(p.DIRECT)
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
    yield client
    p.disconnect(client)
