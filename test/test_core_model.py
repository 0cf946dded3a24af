"""The robot model (requbis_ros.core.model) against PyBullet and the rendered URDF files.

PyBullet loads the URDF rendered from the model; its forward kinematics must give the
same link frames as the model's DH kinematics, so planning (model) and simulation
(PyBullet) agree. No ROS needed.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from requbis_ros.core import model as m
from requbis_ros.core import urdf

REPO = Path(__file__).resolve().parents[1]
PREFIX = "snake_a"


def random_base(rng: np.random.Generator) -> np.ndarray:
    """A random rigid transform: position within 1 m, uniformly random rotation."""
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion([x, y, z, w])).reshape(3, 3)
    t[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return t


def quat_of(t: np.ndarray) -> list[float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method, numerically safe)."""
    r = t[:3, :3]
    tr = np.trace(r)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, \
            (r[1, 0] - r[0, 1]) / s
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        w = (r[k, j] - r[j, k]) / s
        x, y, z = v
    return [x, y, z, w]


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) of the rotation between two rotation matrices."""
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


@pytest.fixture(scope="module")
def sim():
    """A DIRECT client with the rendered snake loaded (no gravity: kinematics only)."""
    client = p.connect(p.DIRECT)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, f"{PREFIX}.urdf")
        Path(path).write_text(urdf.render(PREFIX))
        body = p.loadURDF(path, physicsClientId=client)
    yield client, body
    p.disconnect(physicsClientId=client)


def place(client: int, body: int, q: np.ndarray, base: np.ndarray) -> None:
    """Put link_0's URDF frame at ``base`` and the joints at ``q``.

    PyBullet's base pose is the base's inertial frame: base * (inertial frame in link_0).
    """
    local_pos, local_orn = p.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]
    inertial = np.eye(4)
    inertial[:3, :3] = np.array(p.getMatrixFromQuaternion(local_orn)).reshape(3, 3)
    inertial[:3, 3] = local_pos
    world = base @ inertial
    p.resetBasePositionAndOrientation(body, world[:3, 3].tolist(), quat_of(world),
                                      physicsClientId=client)
    for j, qj in enumerate(q):
        p.resetJointState(body, j, float(qj), physicsClientId=client)


def pybullet_link_frames(client: int, body: int) -> list[np.ndarray]:
    """World transforms of the URDF link frames link_1..7 (PyBullet links 0..6)."""
    out = []
    for j in range(m.N_JOINTS):
        state = p.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=client)
        t = np.eye(4)
        t[:3, :3] = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        t[:3, 3] = state[4]
        out.append(t)
    return out


def random_q(rng: np.random.Generator) -> np.ndarray:
    lo, hi = m.joint_limits()
    return rng.uniform(lo, hi)


def test_pybullet_structure_matches_model(sim):
    client, body = sim
    assert p.getBodyInfo(body, physicsClientId=client)[1].decode() == PREFIX
    # the 7 servo joints keep PyBullet indices 0..6; the attachment rack comes after them
    assert p.getNumJoints(body, physicsClientId=client) == m.N_JOINTS + 1
    rack = p.getJointInfo(body, m.N_JOINTS, physicsClientId=client)
    assert rack[1].decode() == f"{PREFIX}_rack"
    assert rack[2] == p.JOINT_PRISMATIC
    assert rack[16] == m.CENTRE_LINK - 1  # on link_3
    assert (rack[8], rack[9]) == pytest.approx((0.0, m.RACK_TRAVEL), rel=1e-5)
    assert rack[10] == pytest.approx(m.RACK_FORCE, rel=1e-5)
    assert rack[11] == pytest.approx(m.RACK_SPEED, rel=1e-5)
    assert rack[13] == pytest.approx((0, m.rack_side(PREFIX), 0))
    # visual only: no collision shape, so it cannot touch the ground or the snake
    assert p.getCollisionShapeData(body, m.N_JOINTS, physicsClientId=client) == ()
    lo, hi = m.joint_limits()
    for j in range(m.N_JOINTS):
        info = p.getJointInfo(body, j, physicsClientId=client)
        assert info[1].decode() == f"{PREFIX}_joint_{j}"
        assert info[2] == p.JOINT_REVOLUTE
        assert info[12].decode() == f"{PREFIX}_link_{j + 1}"  # child link j+1 = index j
        # the URDF has 6 significant digits
        assert info[8] == pytest.approx(lo[j], rel=1e-5)
        assert info[9] == pytest.approx(hi[j], rel=1e-5)
        assert info[10] == pytest.approx(m.effort_limits()[j], rel=1e-5)
        assert info[11] == pytest.approx(m.velocity_limits()[j], rel=1e-5)
        axis = {"y": (0, 1, 0), "z": (0, 0, 1)}[m.JOINT_AXES[j]]
        assert info[13] == pytest.approx(axis)


def test_forward_kinematics_matches_pybullet(sim):
    """50 random joint vectors within the limits, each with a random base pose: < 1 mm."""
    client, body = sim
    rng = np.random.default_rng(20240611)
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(50):
        q, base = random_q(rng), random_base(rng)
        place(client, body, q, base)
        expected = m.link_frames(q, base)
        got = pybullet_link_frames(client, body)
        for i, t in enumerate(got, start=1):
            worst_pos = max(worst_pos, float(np.linalg.norm(t[:3, 3] - expected[i][:3, 3])))
            worst_rot = max(worst_rot, rotation_angle(t, expected[i]))
    assert worst_pos < 1e-3, f"link frame positions differ by up to {worst_pos:.2e} m"
    assert worst_rot < 1e-3, f"link frame orientations differ by up to {worst_rot:.2e} rad"


def test_base_frame_round_trip(sim):
    """The inertial-frame conversion of DESIGN.md: PyBullet's base pose back to link_0."""
    client, body = sim
    rng = np.random.default_rng(7)
    base = random_base(rng)
    place(client, body, np.zeros(m.N_JOINTS), base)
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=client)
    local_pos, local_orn = p.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]
    inv_pos, inv_orn = p.invertTransform(local_pos, local_orn)
    frame_pos, frame_orn = p.multiplyTransforms(pos, orn, inv_pos, inv_orn)
    assert np.allclose(frame_pos, base[:3, 3], atol=1e-9)
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion(frame_orn)).reshape(3, 3)
    assert rotation_angle(t, base) < 1e-6
    assert local_pos == pytest.approx(tuple(m.link_com(0)))


def test_dh_frames_sit_on_the_joint_axes():
    """Origins of DH frames F_0..F_6 = link frames 1..7 (on joints 0..6); F_7 = foot B's tip."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, base = random_q(rng), random_base(rng)
        dh, links = m.dh_frames(q, base), m.link_frames(q, base)
        for i in range(m.N_JOINTS):
            assert np.allclose(dh[i][:3, 3], links[i + 1][:3, 3], atol=1e-12)
            # DH z is the joint axis
            axis = links[i + 1][:3, :3] @ {"y": [0, 1, 0], "z": [0, 0, 1]}[m.JOINT_AXES[i]]
            assert np.allclose(dh[i][:3, 2], axis, atol=1e-12)
        tip = links[7] @ np.array([m.TERMINAL_LINK, 0, 0, 1.0])
        assert np.allclose(dh[7][:3, 3], tip[:3], atol=1e-12)


def test_straight_pose_geometry():
    frames = m.link_frames(np.zeros(m.N_JOINTS))
    xs = [f[0, 3] for f in frames]
    expected = [0.0] + [i * m.NORMAL_LINK for i in range(m.N_JOINTS)]
    assert np.allclose(xs, expected)
    total = sum(m.link_lengths())
    assert total == pytest.approx(2 * 0.112 + 6 * 0.075)


def test_urdf_files_are_the_rendering():
    for prefix in urdf.SNAKES:
        path = REPO / "urdf" / f"{prefix}.urdf"
        assert path.is_file(), f"{path} missing: python -m requbis_ros.core.urdf --write urdf"
        assert path.read_text() == urdf.render(prefix), (
            f"{path} is stale: python -m requbis_ros.core.urdf --write urdf")


def test_masses(sim):
    client, body = sim
    masses = m.link_masses()
    assert len(masses) == m.N_LINKS
    assert all(x > 0 for x in masses)
    assert sum(masses) == pytest.approx(m.total_mass())
    assert m.total_mass() == pytest.approx(m.SNAKE_MASS)
    # the attachment is 43 g = 3.21 % of both snakes (paper)
    assert 2 * m.ATTACHMENT_MASS / (2 * m.total_mass()) == pytest.approx(0.0321, abs=5e-4)
    servo_total = sum(s.mass for s in m.SERVOS)
    assert servo_total == pytest.approx(2 * 0.072 + 5 * 0.0546)
    pb = [p.getDynamicsInfo(body, i - 1, physicsClientId=client)[0] for i in range(m.N_LINKS)]
    # the model's link_3 includes the rack, which PyBullet has as a link of its own
    rack = p.getDynamicsInfo(body, m.N_JOINTS, physicsClientId=client)[0]
    assert rack == pytest.approx(m.RACK_MASS, rel=1e-5)
    pb[m.CENTRE_LINK] += rack
    assert pb == pytest.approx(list(masses), rel=1e-5)


def pybullet_com(client: int, body: int) -> np.ndarray:
    """All PyBullet links, the rack (retracted: its mass sits on link_3's) included."""
    n = p.getNumJoints(body, physicsClientId=client)
    masses = [p.getDynamicsInfo(body, i - 1, physicsClientId=client)[0] for i in range(n + 1)]
    points = [p.getBasePositionAndOrientation(body, physicsClientId=client)[0]]
    for j in range(n):
        points.append(p.getLinkState(body, j, computeForwardKinematics=True,
                                     physicsClientId=client)[0])  # link CoM in the world
    return (np.array(masses)[:, None] * np.array(points)).sum(axis=0) / sum(masses)


def test_centre_of_mass_matches_pybullet(sim):
    client, body = sim
    rng = np.random.default_rng(11)
    for _ in range(20):
        q, base = random_q(rng), random_base(rng)
        place(client, body, q, base)
        assert np.allclose(m.centre_of_mass(q, base), pybullet_com(client, body), atol=1e-6)


def test_centre_of_mass_straight_and_moved():
    q0 = np.zeros(m.N_JOINTS)
    com = m.centre_of_mass(q0)
    masses = np.array(m.link_masses())
    starts = [m.link_frames(q0)[i][0, 3] for i in range(m.N_LINKS)]
    xs = [s + m.link_com(i)[0] for i, s in enumerate(starts)]
    assert com == pytest.approx([float(masses @ xs / masses.sum()), 0.0, 0.0])
    # near the middle of the body: the attachment on link 3 pulls it slightly towards foot A
    middle = (-m.TERMINAL_LINK + 6 * m.NORMAL_LINK + m.TERMINAL_LINK) / 2
    assert abs(com[0] - middle) < 0.01
    # the CoM moves with the base as a rigid body
    rng = np.random.default_rng(5)
    q, base = random_q(rng), random_base(rng)
    local = m.centre_of_mass(q)
    assert np.allclose(m.centre_of_mass(q, base), (base @ np.append(local, 1.0))[:3], atol=1e-12)
    # lifting foot B (joint 5 negative turns x towards +z) raises the CoM
    lifted = q0.copy()
    lifted[5] = -1.0
    assert m.centre_of_mass(lifted)[2] > 0.005


def test_dh_frames_reject_wrong_shape():
    with pytest.raises(ValueError):
        m.dh_frames(np.zeros(6))
