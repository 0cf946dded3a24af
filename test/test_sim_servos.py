"""The sim's servo model (requbis_sim.servos.SnakeServos) on DIRECT clients, no ROS.

Position control at the servo's no-load speed and stall torque (model.velocity_limits,
model.effort_limits); goals outside the limits are refused whole; torque off goes limp and
torque on holds the present pose. And the driver's backends by name (backends.factory).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from requbis_ros.backends import BackendError
from requbis_ros.backends.base import ATTACHMENT_TIMEOUT
from requbis_ros.backends.factory import make_backend
from requbis_ros.backends.sim_bridge import SimBridgeBackend
from requbis_ros.core import model as m
from requbis_ros.core import urdf
from requbis_sim.servos import SnakeServos
from requbis_sim.world import World

SNAKE = "snake_a"
NAMES = m.joint_names(SNAKE)
LO, HI = m.joint_limits()
VMAX = m.velocity_limits()
EFFORT = m.effort_limits()
RATE = 240.0
G = 9.81


@pytest.fixture
def ground():
    """One snake lying on the ground plane (the sim's World), and its servos."""
    c = p.connect(p.DIRECT)
    world = World.create(c, snakes=[SNAKE], physics_rate=RATE)
    servos = SnakeServos(c, world.bodies[SNAKE], NAMES, LO, HI)
    world.step(120)  # settle
    yield world, servos
    p.disconnect(physicsClientId=c)


def lever(payload_on_link_1: float | None = None):
    """The snake held straight out horizontally from a fixed link_0: a cantilever.

    Returns (client, body, servos, required torque of joint 0 in N m).
    """
    c = p.connect(p.DIRECT)
    p.setGravity(0, 0, -G, physicsClientId=c)
    p.setTimeStep(1.0 / RATE, physicsClientId=c)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, f"{SNAKE}.urdf")
        Path(path).write_text(urdf.render(SNAKE))
        body = p.loadURDF(path, [0, 0, 1.0], useFixedBase=True, physicsClientId=c)
    masses = list(m.link_masses())
    if payload_on_link_1 is not None:
        p.changeDynamics(body, 0, mass=payload_on_link_1, physicsClientId=c)  # link_1
        masses[1] = payload_on_link_1
    frames = m.link_frames(np.zeros(m.N_JOINTS))
    required = sum(masses[k] * G * (frames[k][0, 3] + m.link_com(k)[0]) for k in range(1, 8))
    servos = SnakeServos(c, body, NAMES, LO, HI)
    servos.command(np.zeros(m.N_JOINTS))
    return c, body, servos, required


def step(c: int, n: int) -> None:
    for _ in range(n):
        p.stepSimulation(physicsClientId=c)


# --- joints -------------------------------------------------------------------------


def test_joints_are_mapped_by_name(ground):
    world, servos = ground
    assert servos.body == world.bodies[SNAKE]
    assert servos.joint_indices == list(range(m.N_JOINTS))
    q, v, e = servos.state()
    for a in (q, v, e):
        assert a.shape == (m.N_JOINTS,)
    assert np.all(np.abs(q) < 0.05)  # lying straight


def test_joint_order_is_the_given_order(ground):
    world, _ = ground
    servos = SnakeServos(world.client_id, world.bodies[SNAKE], list(reversed(NAMES)), LO, HI)
    assert servos.joint_indices == list(reversed(range(m.N_JOINTS)))


def test_unknown_joints_and_bad_limits_are_refused(ground):
    world, _ = ground
    wrong = NAMES[:6] + ["snake_a_joint_9"]
    with pytest.raises(ValueError, match="no joints"):
        SnakeServos(world.client_id, world.bodies[SNAKE], wrong, LO, HI)
    with pytest.raises(ValueError, match="lower limits"):
        SnakeServos(world.client_id, world.bodies[SNAKE], NAMES, LO[:6], HI)


# --- goals --------------------------------------------------------------------------


@pytest.mark.parametrize("joint, goal", [(2, 1.0), (1, -0.8), (6, -1.0)])
def test_goal_moves_the_joint_no_faster_than_its_speed_limit(ground, joint, goal):
    world, servos = ground
    target = np.zeros(m.N_JOINTS)
    target[joint] = goal
    servos.command(target)
    speeds, positions = [], []
    for _ in range(int(1.5 * RATE)):
        world.step()
        q, v, _ = servos.state()
        speeds.append(abs(v[joint]))
        positions.append(q[joint])
    assert abs(positions[-1] - goal) < 0.02, positions[-1]
    # it ran at the servo's speed limit, and not faster (3 % for the solver)
    assert max(speeds) <= VMAX[joint] * 1.03
    assert max(speeds) >= VMAX[joint] * 0.8
    reached = next(i for i, q in enumerate(positions) if abs(q - goal) < 0.02) / RATE
    assert reached >= (abs(goal) - 0.02) / (VMAX[joint] * 1.03)


def test_a_moving_speed_caps_the_joint_speed(ground):
    world, servos = ground
    target = np.zeros(m.N_JOINTS)
    target[2] = 1.0
    slow = VMAX.copy()
    slow[2] = 1.0  # rad/s
    servos.command(target, slow)
    speeds = []
    for _ in range(int(0.5 * RATE)):
        world.step()
        speeds.append(abs(servos.state()[1][2]))
    assert max(speeds) <= 1.0 * 1.03
    assert max(speeds) >= 0.8
    with pytest.raises(ValueError, match="moving speeds"):
        servos.command(target, np.zeros(m.N_JOINTS))  # 0 is not a speed here


def test_goal_outside_the_limits_is_refused_and_nothing_changes(ground):
    world, servos = ground
    first = np.zeros(m.N_JOINTS)
    first[2] = 0.5
    servos.command(first)
    world.step(int(0.5 * RATE))
    other = np.full(m.N_JOINTS, -0.4)
    other[4] = HI[4] + 0.01  # one joint outside: the whole goal is refused
    with pytest.raises(ValueError, match="outside its limits"):
        servos.command(other)
    other[4] = LO[4] - 1.0
    with pytest.raises(ValueError, match="outside its limits"):
        servos.command(other)
    world.step(int(1.0 * RATE))
    q = servos.state()[0]
    assert q[2] == pytest.approx(0.5, abs=0.02)  # still the first goal
    others = [i for i in range(m.N_JOINTS) if i != 2]
    assert np.all(np.abs(q[others]) < 0.05), q
    assert servos.goals[2] == pytest.approx(0.5)


@pytest.mark.parametrize("goal, reason", [
    (np.full(m.N_JOINTS, np.nan), "non-finite"),
    (np.array([0.0, 0.0, np.inf, 0.0, 0.0, 0.0, 0.0]), "non-finite"),
    (np.zeros(6), "6 positions for 7 joints"),
    (np.zeros(8), "8 positions for 7 joints"),
])
def test_malformed_goals_are_refused(ground, goal, reason):
    _, servos = ground
    with pytest.raises(ValueError, match=reason):
        servos.command(goal)


def test_limits_are_inclusive(ground):
    _, servos = ground
    servos.command(HI.copy())
    servos.command(LO.copy())


# --- torque -------------------------------------------------------------------------


def test_lever_within_the_torque_limit_holds_and_reports_the_effort():
    c, _, servos, required = lever()
    try:
        assert required < EFFORT[0]  # 1.5 N m of 2.5: the MX-28 holds the snake straight out
        step(c, int(1.0 * RATE))
        q, _, e = servos.state()
        # PyBullet's solver (50 iterations) leaves a steady error under load: about 0.05 rad
        # at joint 1 (1.1 of 1.5 N m) here; a loaded AX-12A also gives way by a few degrees.
        assert np.all(np.abs(q) < 0.07), q
        assert abs(e[0]) == pytest.approx(required, rel=0.05)
    finally:
        p.disconnect(physicsClientId=c)


def test_lever_beyond_the_torque_limit_sags():
    c, _, servos, required = lever(payload_on_link_1=4.0)
    try:
        assert required > 1.15 * EFFORT[0]
        sag = []
        for _ in range(int(1.0 * RATE)):
            step(c, 1)
            q, _, e = servos.state()
            sag.append(q[0])
            # the motor never gives more than the servo's stall torque
            assert abs(e[0]) <= EFFORT[0] * (1 + 1e-6)
        assert abs(sag[-1]) > 0.3, sag[-1]  # the lever dropped
    finally:
        p.disconnect(physicsClientId=c)


def test_torque_off_goes_limp_and_on_holds_where_it_is():
    c, _, servos, _ = lever()
    try:
        step(c, int(0.5 * RATE))
        servos.torque(False)
        with pytest.raises(ValueError, match="torque is off"):
            servos.command(np.zeros(m.N_JOINTS))
        step(c, int(0.5 * RATE))
        limp = servos.state()[0]
        assert abs(limp[0]) > 0.3  # fell under its own weight
        servos.torque(True)
        held = servos.state()[0]
        step(c, int(0.5 * RATE))
        # holds the pose it had when enabled (within what its servos can carry)
        assert servos.state()[0][0] == pytest.approx(held[0], abs=0.1)
        servos.command(np.zeros(m.N_JOINTS))
        step(c, int(1.5 * RATE))
        assert np.all(np.abs(servos.state()[0]) < 0.07)
    finally:
        p.disconnect(physicsClientId=c)


# --- the driver's backends by name --------------------------------------------------


def test_make_backend_by_name():
    for name in ("sim", "pybullet"):  # pybullet: the old name, kept for existing configs
        b = make_backend(name, NAMES, LO, HI, snake=SNAKE, connect_timeout=3.0)
        assert isinstance(b, SimBridgeBackend)
        assert b.snake == SNAKE and b.connect_timeout == 3.0
        assert b.torque_off_at_exit is False and b.paced is True
    with pytest.raises(BackendError, match="unknown backend 'ur5'"):
        make_backend("ur5", NAMES, LO, HI)
    with pytest.raises(BackendError, match="needs a port"):
        make_backend("dynamixel", NAMES, LO, HI)


def test_one_attachment_timeout_for_the_driver_and_its_backends():
    from requbis_ros.node_glue import PARAMETERS

    sim = make_backend("sim", NAMES, LO, HI, snake=SNAKE)
    bus = make_backend("dynamixel", NAMES, LO, HI, snake=SNAKE, port="/dev/null")  # not opened
    assert PARAMETERS["driver"]["attachment_timeout"].default == ATTACHMENT_TIMEOUT
    assert sim.attachment_timeout == bus.attachment_timeout == ATTACHMENT_TIMEOUT
    assert make_backend("dynamixel", NAMES, LO, HI, port="/dev/null",
                        attachment_timeout=2.5).attachment_timeout == 2.5


def test_the_sim_backend_checks_its_parameters():
    with pytest.raises(ValueError):
        SimBridgeBackend(SNAKE, NAMES, LO[:6], HI)
    with pytest.raises(ValueError):
        SimBridgeBackend(SNAKE, NAMES, HI, LO)
    with pytest.raises(ValueError, match="state_timeout"):
        SimBridgeBackend(SNAKE, NAMES, LO, HI, state_timeout=0.0)
    with pytest.raises(BackendError, match="not open"):
        SimBridgeBackend(SNAKE, NAMES, LO, HI).read()
    for bad in ("two words", "x" * 65, "\u00e9"):  # a sim identity is a frame id we write
        with pytest.raises(ValueError, match="sim_identity must be 1-64 characters"):
            make_backend("sim", NAMES, LO, HI, snake=SNAKE, sim_identity=bad)
    assert make_backend("sim", NAMES, LO, HI, snake=SNAKE,
                        sim_identity="a1.b-c_D").identity == "a1.b-c_D"
