"""The attachment mechanism in the simulated world (requbis_sim.attachment_sim), no ROS.

World on DIRECT clients: the rack's timing, the magnets' range, the fixed joint made only
when a deployed rack meets an aligned module, and removed when it retracts; then the
sim's set_attachment request (requbis_sim.servos.AttachmentRequest), one test per answer,
with the world stepped as the sim node steps it.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from requbis_ros.core import model as m
from requbis_sim import attachment_sim as att
from requbis_sim.servos import AttachmentRequest
from requbis_sim.world import Spawn, World, attached_spawns

RATE = 240.0
LO, HI = m.joint_limits()


@pytest.fixture
def make_world():
    clients = []

    def make(**kwargs) -> World:
        c = p.connect(p.DIRECT)
        clients.append(c)
        return World.create(c, physics_rate=RATE, **kwargs)

    yield make
    for c in clients:
        p.disconnect(physicsClientId=c)


def step_until(world: World, predicate, seconds: float) -> float | None:
    """Step until ``predicate()``; the sim time it took, or None after ``seconds``."""
    t0 = world.sim_time
    while world.sim_time - t0 < seconds:
        if predicate():
            return world.sim_time - t0
        world.step()
    return None


def joint(world: World) -> int | None:
    return world.attachment_state().joint


def centre(world: World, snake: str) -> np.ndarray:
    return att.centre_pose(world.client_id, world.bodies[snake])[0]


def gap(world: World) -> float:
    """Distance between the magnet faces along snake_a's rack axis (m)."""
    return float(world.attachment_state().alignments[0].offset[1] * m.rack_side("snake_a"))


def joined(make_world) -> World:
    world = make_world(spawn=attached_spawns(gap=0.0005))
    world.set_rack("snake_a", True)
    assert step_until(world, lambda: joint(world) is not None, 1.0) is not None
    return world


# --- the mechanism's numbers --------------------------------------------------------------


def test_design_numbers():
    assert m.RACK_TRAVEL == pytest.approx(0.025)  # halfway into a 50 mm module
    assert m.PINION_RADIUS * math.radians(90) == pytest.approx(m.RACK_TRAVEL)
    assert m.RACK_TRAVEL / m.RACK_SPEED == pytest.approx(0.30)  # 90 deg at 300 deg/s
    assert m.RACK_SPEED < m.SG90_SPEED * m.PINION_RADIUS  # the board is slower than the SG-90
    assert m.RACK_FORCE == pytest.approx(0.1765 / 0.015915, rel=1e-3)  # 11.1 N
    assert att.JOINT_MAX_FORCE == pytest.approx(m.RACK_FORCE + att.MAGNET_MAX_FORCE)
    # the board emulator ramps the horn at the speed the sim's rack has
    from requbis_sim.attachment_board import BoardConfig

    cfg = BoardConfig()
    assert math.radians(cfg.ramp_dps) == pytest.approx(m.RACK_HORN_SPEED)
    assert (cfg.deploy_dd - cfg.retract_dd) / 10 == pytest.approx(90.0)


def test_magnet_force_curve():
    assert att.magnet_force(0.0) == pytest.approx(att.MAGNET_MAX_FORCE)
    assert att.magnet_force(0.005) == pytest.approx(att.MAGNET_MAX_FORCE / 4)
    forces = [att.magnet_force(g) for g in np.linspace(0, att.CAPTURE_RANGE, 21)]
    assert all(a > b for a, b in zip(forces[:-1], forces[1:]))
    assert att.magnet_force(att.CAPTURE_RANGE) == 0.0
    assert att.magnet_force(0.05) == 0.0


def test_attached_spawns_put_the_modules_in_the_attached_pose(make_world):
    world = make_world(spawn=attached_spawns(gap=0.002, offset=(0.003, 0, 0)))
    a_to_b, b_to_a = world.attachment_state().alignments
    assert a_to_b.offset == pytest.approx([0.003, 0.002 * m.rack_side("snake_a"), 0], abs=1e-9)
    assert a_to_b.angle == pytest.approx(0.0, abs=1e-6)
    assert b_to_a.position_error == pytest.approx(a_to_b.position_error, abs=1e-9)
    assert world.attachment_state().joint is None
    assert all(r.retracted and not r.moving for r in world.attachment_state().racks)


# --- magnets ------------------------------------------------------------------------------


@pytest.mark.parametrize("start_gap, closes", [(0.006, True), (0.0085, False)])
def test_magnets_pull_within_range_and_not_beyond(make_world, start_gap, closes):
    """Weightless snakes side by side, no floor: only the magnets act between them (the
    floor pushes snakes spawned touching it up and apart by tens of um in 0.5 s)."""
    world = make_world(spawn=attached_spawns(gap=start_gap), gravity=0.0)
    p.removeBody(world.plane, physicsClientId=world.client_id)
    a, b = world.bodies["snake_a"], world.bodies["snake_b"]
    force = att.apply_magnets(world.client_id, a, b)
    faces = start_gap + att.FACE_GAP  # the spawn's gap is from the attached pose
    assert force == pytest.approx(att.magnet_force(faces), rel=1e-3)
    world.step(120)  # 0.5 s
    if closes:  # until the feet touch (see att.FACE_GAP)
        assert abs(gap(world)) < 0.0005, f"gap {gap(world) * 1e3:.2f} mm after 0.5 s"
        assert joint(world) is None  # magnets alone make no joint
    else:
        assert force == 0.0
        assert gap(world) == pytest.approx(start_gap, abs=1e-5)


# --- the joint ----------------------------------------------------------------------------


def test_aligned_deploy_makes_the_joint_in_the_rack_travel_time(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    world.step(24)
    assert joint(world) is None
    world.set_rack("snake_a", True)
    took = step_until(world, lambda: joint(world) is not None, 1.0)
    travel_time = m.RACK_TRAVEL / m.RACK_SPEED
    assert took is not None and travel_time - 0.05 < took < travel_time + 0.1, took
    info = p.getConstraintInfo(joint(world), physicsClientId=world.client_id)
    assert info[4] == p.JOINT_FIXED
    assert info[10] == pytest.approx(att.JOINT_MAX_FORCE)
    assert {info[0], info[2]} == set(world.bodies.values())
    assert info[1] == info[3] == m.CENTRE_LINK - 1
    world.step(48)
    st = world.attachment_state()
    assert st.racks[0].deployed and not st.racks[0].moving and st.racks[1].retracted
    assert st.alignments[0].position_error < 0.001


def test_joined_snakes_move_as_one(make_world):
    """Push snake_a along its body: joined, snake_b comes along; not joined, it stays."""
    def push(world: World) -> tuple[float, float]:
        a0, b0 = centre(world, "snake_a"), centre(world, "snake_b")
        for _ in range(60):  # 0.25 s
            p.applyExternalForce(world.bodies["snake_a"], m.CENTRE_LINK - 1, [8.0, 0, 0],
                                 centre(world, "snake_a").tolist(), p.WORLD_FRAME,
                                 physicsClientId=world.client_id)
            world.step()
        world.step(60)
        return (float(centre(world, "snake_a")[0] - a0[0]),
                float(centre(world, "snake_b")[0] - b0[0]))

    world = joined(make_world)
    da, db = push(world)
    assert da > 0.02, f"snake_a moved {da * 1e3:.1f} mm"
    # the pair turns a little (snake_b drags on one side), the joint does not give
    assert db > 0.8 * da, f"{da * 1e3:.1f} mm vs {db * 1e3:.1f} mm"
    joint_error = world.attachment_state().alignments[0]
    assert joint_error.position_error < 0.0005 and joint_error.angle < math.radians(0.5)

    loose = make_world(spawn=attached_spawns(gap=0.0005))
    loose.step(24)
    da, db = push(loose)
    assert da > 0.03 and abs(db) < 0.002, (da, db)


def test_misaligned_by_10_mm_makes_no_joint(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005, offset=(0.010, 0.0, 0.0)))
    world.set_rack("snake_a", True)
    assert step_until(world, lambda: joint(world) is not None, 1.0) is None
    st = world.attachment_state()
    assert st.racks[0].deployed  # the rack went out (into the other module's wall, really)
    assert st.alignments[0].position_error == pytest.approx(0.010, abs=0.001)


def test_retracting_the_rack_removes_the_joint(make_world):
    world = joined(make_world)
    world.step(24)
    world.set_rack("snake_a", False)
    took = step_until(world, lambda: joint(world) is None, 0.5)
    assert took is not None and took < 0.05, took  # 1 mm of retraction at 83 mm/s
    assert p.getNumConstraints(physicsClientId=world.client_id) == 0
    assert step_until(world, lambda: world.attachment_state().racks[0].retracted, 0.5)


def test_either_rack_holds_the_same_joint(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    world.set_rack("snake_b", True)
    assert step_until(world, lambda: joint(world) is not None, 1.0) is not None
    uid = joint(world)
    world.set_rack("snake_a", True)
    world.step(120)
    assert joint(world) == uid and p.getNumConstraints(physicsClientId=world.client_id) == 1
    world.set_rack("snake_b", False)
    world.step(120)
    assert joint(world) == uid  # snake_a's rack still holds it
    world.set_rack("snake_a", False)
    assert step_until(world, lambda: joint(world) is None, 0.5) is not None


# --- set_attachment: one request, answered when the world has done it --------------------


def attach(world: World, engage: bool, snake: str = "snake_a",
           timeout: float = 3.0) -> tuple[bool, str]:
    """What ``/<snake>/_sim/set_attachment`` answers: the request, the world stepped as the
    sim node steps it (a look after each tick of 2 steps) until it is over."""
    request = AttachmentRequest(world.client_id, world.bodies, snake, engage, world.sim_time,
                                timeout)
    while (result := request.poll(world.sim_time)) is None:
        world.step(2)
    return result


def attached(world: World, snake: str) -> bool:
    return att.joint_of(world.client_id, world.bodies[snake]) is not None


def rack(world: World, snake: str = "snake_a") -> att.RackState:
    return att.rack_state(world.client_id, world.bodies[snake])


def roll(world: World, snake: str, angle: float) -> None:
    """Turn ``snake`` about the x axis through its centre link's middle."""
    c, body = world.client_id, world.bodies[snake]
    mid = centre(world, snake)
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
    q = p.getQuaternionFromEuler([angle, 0, 0])
    r = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
    p.resetBasePositionAndOrientation(body, (mid + r @ (np.array(pos) - mid)).tolist(),
                                      p.multiplyTransforms([0, 0, 0], q, [0, 0, 0], orn)[1],
                                      physicsClientId=c)


def test_engage_and_release(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    assert not attached(world, "snake_a") and not attached(world, "snake_b")
    t0 = world.sim_time
    ok, text = attach(world, True)
    assert ok, text
    assert text.startswith("attached to snake_b"), text
    # the rack's travel, 0.30 s of sim time, and the joint's settling
    assert 0.25 <= world.sim_time - t0 <= 0.6, world.sim_time - t0
    assert attached(world, "snake_a") and attached(world, "snake_b")  # the one joint
    assert attach(world, True, "snake_b") == (False, "already attached to snake_a")
    assert attach(world, True) == (False, "already attached to snake_b")
    ok, text = attach(world, False)
    assert ok and text.startswith("released from snake_b"), text
    assert not attached(world, "snake_a") and not attached(world, "snake_b")
    assert attach(world, False) == (False, "already released")


def test_refused_when_not_aligned_without_moving_the_rack(make_world):
    world = make_world()  # the default spawn: 0.30 m apart, racks facing away
    ok, text = attach(world, True)
    assert not ok
    assert text.startswith("not aligned with snake_b (position error ")
    assert text.endswith("need < 5 mm, < 3 deg)")
    world.step(120)
    assert rack(world).retracted and not rack(world).moving
    assert not attached(world, "snake_a")


@pytest.mark.parametrize("offset, turn, reason", [
    ((0.010, 0.0, 0.0), 0.0, "position error 10.0 mm"),
    ((0.0, 0.0, 0.0), math.radians(5.0), "angle error 5.0 deg"),
])
def test_refusal_names_the_error(make_world, offset, turn, reason):
    world = make_world(spawn=attached_spawns(gap=0.0025 if turn else 0.0005, offset=offset))
    if turn:
        roll(world, "snake_b", turn)
    ok, text = attach(world, True)
    assert not ok and reason in text, text
    world.step(24)
    assert rack(world).retracted


def test_refused_while_the_rack_moves(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    world.set_rack("snake_a", True)
    world.step(24)  # 0.1 s of the 0.3 s travel
    ok, text = attach(world, True)
    assert not ok and text.startswith("the rack is moving"), text
    ok, text = attach(world, False)
    assert not ok and text.startswith("the rack is moving"), text


def test_without_another_snake(make_world):
    world = make_world(snakes=["snake_a"])
    assert attach(world, True) == (False, "no other snake in the world")


def test_times_out_and_retracts(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    ok, text = attach(world, True, timeout=0.05)  # shorter than the rack's 0.3 s travel
    assert not ok and "no joint with snake_b within 0.05 s" in text and "retracting" in text
    world.step(240)
    assert rack(world).retracted and joint(world) is None


def test_release_of_a_joint_the_other_rack_holds(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    world.set_rack("snake_b", True)
    assert step_until(world, lambda: joint(world) is not None, 1.0) is not None
    ok, text = attach(world, False)
    assert not ok
    assert text == "the joint with snake_b is held by snake_b's rack; release it from snake_b"
    assert joint(world) is not None


def test_release_when_both_racks_hold_the_joint(make_world):
    world = make_world(spawn=attached_spawns(gap=0.0005))
    assert attach(world, True, "snake_b")[0]
    world.set_rack("snake_a", True)
    world.step(120)
    ok, text = attach(world, False)
    assert not ok and text.startswith("rack retracted"), text
    assert text.endswith("but snake_b's rack still holds the joint; release it from snake_b "
                         "too"), text
    assert rack(world).retracted and joint(world) is not None


def test_without_a_rack_joint(make_world, monkeypatch):
    world = make_world(spawn={"snake_a": Spawn(0, 0, 0.02), "snake_b": Spawn(0, 0.3, 0.02)})
    body = world.bodies["snake_a"]
    real = att.has_rack
    # as for a body loaded from a URDF without the mechanism
    monkeypatch.setattr(att, "has_rack", lambda c, b: False if b == body else real(c, b))
    assert attach(world, True) == (False, "snake_a has no attachment rack (joint snake_a_rack)")


def test_place_beside_aligns_two_lying_snakes_and_refuses_otherwise(make_world):
    world = make_world()  # default spawn: 0.30 m apart
    world.step(30)
    assert not world.attachment_state().alignments[0].aligned
    with pytest.raises(ValueError, match="snake_b is not lying straight"):
        p.resetJointState(world.bodies["snake_b"], 3, 0.5, 0.0, physicsClientId=world.client_id)
        world.place_beside()
    p.resetJointState(world.bodies["snake_b"], 3, 0.0, 0.0, physicsClientId=world.client_id)
    text = world.place_beside()
    assert text.startswith("snake_b placed beside snake_a")
    world.step(60)
    al = world.attachment_state().alignments[0]
    assert al.aligned and al.position_error < 0.002, al
    world.set_rack("snake_a", True)
    world.step(int(0.5 * world.physics_rate))
    assert world.attachment_state().joint is not None
