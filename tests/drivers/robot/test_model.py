"""The arm models: the iiwa's data-sheet figures, the tool frames, and PyBullet agreeing with Pinocchio."""

import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from drivers.errors import LimitViolation
from drivers.description import RigDescription
from drivers.robot.model import load_arm, load_pybullet, pybullet_link_index, set_pybullet_joints
from drivers.robot.urdf import ASSETS

DEG = math.pi / 180


def test_iiwa_urdf_matches_kuka_data_sheet(dump):
    root = ET.parse(ASSETS / "iiwa14.urdf").getroot()
    joints = [j for j in root.findall("joint") if j.get("type") == "revolute"]
    axes = [tuple(float(x) for x in j.find("axis").get("xyz").split()) for j in joints]
    assert axes == [(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)]
    np.testing.assert_allclose(dump.upper, np.array([170, 120, 170, 120, 170, 120, 175]) * DEG, atol=1e-9)
    np.testing.assert_allclose(dump.lower, -dump.upper)
    np.testing.assert_allclose(dump.vmax, np.array([85, 85, 100, 75, 130, 135, 135]) * DEG, atol=1e-9)
    np.testing.assert_allclose(dump.tau_max, [320, 320, 176, 176, 110, 40, 40])
    # Link offsets along the straight arm at q = 0, in the arm's own base frame.
    flange_z = (np.linalg.inv(dump.base) @ dump.fk(np.zeros(7), "flange"))[2, 3]
    joint_z = [(np.linalg.inv(dump.base) @ np.append(dump.pin_data.oMi[j].translation, 1))[2] for j in range(1, 8)]
    np.testing.assert_allclose([joint_z[1], joint_z[3] - joint_z[1], joint_z[5] - joint_z[3], flange_z - joint_z[5]],
                               [0.36, 0.42, 0.40, 0.126], atol=1e-12)
    arm_mass = sum(float(link.find("inertial/mass").get("value")) for link in root.findall("link"))
    assert 28.0 <= arm_mass <= 32.0
    assert not root.findall(".//mesh")


def test_limits_derived_from_documented_assumptions(dump):
    assert np.all(dump.amax > dump.vmax) and np.all(dump.jmax > dump.amax)
    np.testing.assert_allclose(dump.amax * 0.2, dump.vmax)


def test_bucket_frame_conventions(rig, dump):
    q = np.array([0.3, -0.4, 0.5, -1.0, 0.2, 0.7, -0.6])
    flange_to_bucket = np.linalg.inv(dump.fk(q, "flange")) @ dump.fk(q, "tool")
    np.testing.assert_allclose(flange_to_bucket[:3, 3], [0, 0, rig.bucket.standoff_m], atol=1e-12)
    # The flange axis is the bucket's y axis: turning the last joint tips the bucket about its own y.
    np.testing.assert_allclose(flange_to_bucket[:3, 1], [0, 0, 1], atol=1e-12)
    q2 = q.copy()
    q2[-1] += 0.5
    tipped = np.linalg.inv(dump.fk(q, "tool")) @ dump.fk(q2, "tool")
    np.testing.assert_allclose(tipped[:3, 3], 0, atol=1e-12)
    np.testing.assert_allclose(tipped[:3, 2], [math.sin(0.5), 0, math.cos(0.5)], atol=1e-12)  # z turns towards +x
    # The bucket's body lies below its opening (z out of the opening) and the lip wall is at +x.
    geoms = pin.buildGeomFromUrdf(dump.pin_model, str(dump.urdf_path), pin.COLLISION)
    frame = dump.pin_model.getFrameId("bucket")
    parts = [g for g in geoms.geometryObjects if g.parentFrame == frame]
    bucket_in_joint = dump.pin_model.frames[frame].placement
    centres = [(bucket_in_joint.inverse() * g.placement).translation for g in parts]
    assert len(parts) >= 5 and all(c[2] < 0 for c in centres)
    assert max(c[0] for c in centres) == pytest.approx(rig.bucket.length_m / 2 + rig.bucket.wall_m / 2)
    assert dump.pin_model.inertias[7].mass == pytest.approx(0.9 + rig.bucket.mass_kg)


def test_camera_frame_is_opencv_on_the_flange_axis(rig, camera):
    q = np.array([-0.2, 0.6, 0.1, -1.1, 0.4, 0.8, 1.3])
    flange_to_camera = np.linalg.inv(camera.fk(q, "flange")) @ camera.fk(q, "tool")
    np.testing.assert_allclose(flange_to_camera[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(flange_to_camera[:3, 3], [0, 0, rig.camera.standoff_m], atol=1e-12)


def test_composed_urdf_is_deterministic_and_self_contained(rig, dump):
    again = load_arm(rig.dump_arm, rig)
    assert again.urdf_path == dump.urdf_path and dump.urdf_path.exists()
    other = load_arm(rig.dump_arm, RigDescription(bucket=rig.bucket.model_copy(update={"depth_m": 0.07})))
    assert other.urdf_path != dump.urdf_path
    text = load_arm(rig.camera_arm, RigDescription(robot_model="panda")).urdf_path.read_text()
    assert "package://" not in text and "panda_hand" not in text and "panda_finger" not in text


ARMS = [(robot, role) for robot in ("iiwa14", "panda", "ur5") for role in ("dump", "camera")]


@pytest.mark.parametrize("robot,role", ARMS)
def test_pybullet_and_pinocchio_agree_on_forward_kinematics(bullet, robot, role):
    rig = RigDescription(robot_model=robot)
    model = load_arm(rig.dump_arm if role == "dump" else rig.camera_arm, rig)
    body = load_pybullet(bullet, model)
    links = {frame: pybullet_link_index(bullet, body, getattr(model, f"{frame}_frame")) for frame in ("tool", "flange")}
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(model.lower, model.upper)
        set_pybullet_joints(bullet, body, q)
        for frame, link in links.items():
            state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=bullet)
            expected = model.fk(q, frame)
            np.testing.assert_allclose(state[4], expected[:3, 3], atol=1e-6)
            rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            np.testing.assert_allclose(rot, expected[:3, :3], atol=1e-6)


@pytest.mark.parametrize("role", ["dump", "camera"])
def test_pybullet_and_pinocchio_agree_on_gravity_torques(bullet, rig, dump, camera, role):
    model = dump if role == "dump" else camera
    body = load_pybullet(bullet, model)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(model.lower, model.upper)
        set_pybullet_joints(bullet, body, q)
        zeros = [0.0] * model.dof
        tau = p.calculateInverseDynamics(body, q.tolist(), zeros, zeros, physicsClientId=bullet)
        np.testing.assert_allclose(tau, model.gravity_torques(q), atol=1e-6)


def test_payload_torques_are_the_gradient_of_its_potential_energy(dump):
    rng = np.random.default_rng(11)
    mass, offset = 2.5, np.array([0.02, -0.03, -0.04])
    for _ in range(5):
        q = rng.uniform(dump.lower, dump.upper)
        height = lambda x: (dump.fk(x) @ np.append(offset, 1.0))[2]  # noqa: E731
        grad = np.array([(height(q + e) - height(q - e)) / 2e-6 for e in np.eye(7) * 1e-6])
        added = dump.gravity_torques(q, mass, offset) - dump.gravity_torques(q)
        np.testing.assert_allclose(added, mass * 9.81 * grad, atol=1e-6)


def test_excess_payload_names_the_overloaded_joint(dump):
    reach_out = np.array([0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0])
    dump.check_torques(reach_out, 1.0, "reach out")
    with pytest.raises(LimitViolation) as err:
        dump.check_torques(reach_out, 50.0, "reach out")
    joint = err.value.what.split(": ")[1]
    assert joint in dump.joint_names
    i = dump.joint_names.index(joint)
    assert err.value.limit == dump.tau_max[i] and err.value.value > err.value.limit
    assert "50 kg" in str(err.value) and joint in str(err.value)


def test_joint_range_violation_names_the_joint(dump):
    q = dump.home_q.copy()
    q[3] = dump.upper[3] + 0.01
    with pytest.raises(LimitViolation, match="A4") as err:
        dump.check_limits(q, "somewhere")
    assert err.value.what == "somewhere: A4"


def test_ur5_gets_its_own_home_and_tool(rig):
    ur5 = load_arm(rig.dump_arm, RigDescription(robot_model="ur5"))
    assert ur5.dof == 6 and ur5.home_q.shape == (6,)
    assert ur5.tool_frame == "bucket" and ur5.pin_model.existFrame("bucket")
