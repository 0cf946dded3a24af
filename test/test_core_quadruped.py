"""The quadruped model (requbis_ros.core.quadruped): joined pose, CoM, stances, margins,
torques, the two-snake checker (the creep gait: test_core_creep.py). Plain pytest, no ROS,
no simulator."""

import math

import numpy as np
import pytest

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd

Z = np.zeros(m.N_JOINTS)


def _sideways(reach=0.18, height=0.08):
    """All four feet straight out sideways from their hips (x offset 0)."""
    feet = {}
    for leg, lg in qd.LEGS.items():
        feet[leg] = lg.hip_position() + np.array([0.0, reach if lg.left else -reach, -height])
    return qd.pose_from_feet(feet)


def test_joined_com_of_two_straight_snakes_by_hand():
    masses = np.array(m.link_masses())
    # link centres along x in link_0's frame: foot A, six 75 mm links, foot B
    xs = np.array([-0.056] + [0.075 * (i - 1) + 0.0375 for i in range(1, 7)] + [0.45 + 0.056])
    x_link3 = 0.15  # link_3's frame (the body frame) sits on joint 2, 150 mm from joint 0
    x = float(masses @ xs / masses.sum()) - x_link3
    com = qd.centre_of_mass(Z, Z)
    # equal snakes: halfway between their centre lines (0 and 50 mm), on the axis height
    assert com == pytest.approx([x, 0.025, 0.0], abs=1e-9)
    # the middle of the body (x = 75 mm), less the 21.5 g attachment on link_3 (37.5 mm back)
    assert x == pytest.approx(0.075 - 0.0215 * 0.0375 / 0.670, abs=1e-9)
    # snake_b's link_3 frame: 50 mm to the side, same orientation (parallel)
    fr = qd.frames(Z, Z)
    assert fr["snake_b"][3] == pytest.approx(m.trans(0, 0.05, 0), abs=1e-12)
    assert fr["snake_b"][0][:3, 3] == pytest.approx([-0.15, 0.05, 0.0], abs=1e-12)
    assert qd.total_mass() == pytest.approx(1.34)


def test_leg_ik_puts_each_foot_where_asked_and_refuses_out_of_reach():
    for leg, lg in qd.LEGS.items():
        for dx in (-0.05, 0.0, 0.05):  # rear hips reach -110 deg at +0.065
            y = 0.18 if lg.left else -0.18
            target = lg.hip_position() + np.array([dx, y, -0.08])
            q = qd.pose_from_feet({leg: target})
            assert qd.foot_contact(q[lg.snake], leg) == pytest.approx(target, abs=1e-9)
    # straight out sideways: hip -90 for snake_a (legs to -y), +90 for snake_b (mirror)
    q = _sideways()
    assert math.degrees(q["snake_a"][2]) == pytest.approx(-90)
    assert math.degrees(q["snake_a"][4]) == pytest.approx(-90)
    assert q["snake_b"] == pytest.approx(qd.mirror(q["snake_a"]))
    with pytest.raises(qd.QuadrupedError, match="out of reach"):
        qd.leg_ik("fr", [0.15, -0.40, -0.08])
    with pytest.raises(qd.QuadrupedError, match="hip .* outside"):
        qd.leg_ik("fr", [0.15 - 0.15, -0.10, -0.08])  # far behind the front hip


def test_triangle_margin_of_a_lifted_leg_by_hand():
    reach = 0.18
    q = _sideways(reach)
    pose = qd.base_for_stance(q["snake_a"], q["snake_b"], "lift_fr")
    assert pose.feet == ("fl", "rl", "rr") and pose.gap == pytest.approx(0.0, abs=1e-9)
    assert pose.body[2, 3] == pytest.approx(0.08, abs=1e-9)  # hips 80 mm up, level
    assert pose.body[:3, :3] == pytest.approx(np.eye(3), abs=1e-9)
    # each foot post touches along a 50 mm line along x (its axis is the knee's, along x)
    w = 0.05 + reach
    rr_front, fl_front = np.array([0.025, -reach]), np.array([0.175, w])
    com = pose.com[:2]
    d = fl_front - rr_front
    n = np.array([d[1], -d[0]]) / np.linalg.norm(d)  # towards the lifted front right foot
    hand = float((rr_front - com) @ n)  # the CoM's distance behind the diagonal
    assert hand > 0.015
    assert pose.stability.margin == pytest.approx(hand, abs=1e-6)
    # on four feet a rectangle, x from the rear feet's back ends (-25 mm) to the front feet's
    # front ends (175 mm): the CoM (1.2 mm behind the middle) is nearest the rear edge
    four = qd.base_for_stance(q["snake_a"], q["snake_b"], "four_feet")
    assert four.feet == ("fl", "fr", "rl", "rr")
    assert four.stability.margin == pytest.approx(four.com[0] + 0.025, abs=1e-6)
    assert four.stability.margin < 0.175 - four.com[0]
    # the live publisher's call on the same (measured) pose gives the same answer
    live = qd.quadruped_stability(q["snake_a"], q["snake_b"], four.body)
    assert live.margin == pytest.approx(four.stability.margin, abs=1e-6)


def test_foot_forces_and_gravity_torques():
    pts = {"a": np.array([[0.0, 0.0, 0.0]]), "b": np.array([[0.3, 0.0, 0.0]]),
           "c": np.array([[0.0, 0.3, 0.0]])}
    f = qd.foot_forces(np.array([0.1, 0.1, 0.1]), pts, 9.0)
    assert f == pytest.approx({"a": 3.0, "b": 3.0, "c": 3.0})
    q = _sideways()
    tau = qd.gravity_torques(q["snake_a"], q["snake_b"], "four_feet")
    # the hips turn about the vertical: gravity puts no torque on them
    for s in qd.SNAKES:
        assert tau[s][[2, 4]] == pytest.approx([0, 0], abs=1e-9)
    # mirror image: the same torque magnitudes on both snakes
    assert np.abs(tau["snake_a"]) == pytest.approx(np.abs(tau["snake_b"]), abs=1e-6)
    # a knee holds a quarter of the weight at the foot's lever, less its own leg's share
    lever = 0.18 - qd.COXA  # knee axis to the post contact, horizontally
    assert abs(tau["snake_a"][1]) < qd.total_mass() * 9.81 / 4 * lever
    assert abs(tau["snake_a"][1]) > 0.5 * qd.total_mass() * 9.81 / 4 * lever
    assert qd.gravity_torques(Z, Z, "lying")["snake_a"] == pytest.approx(Z)


def test_transition_files_are_two_snake_sequences_that_pass_the_checker():
    up = kf.load_sequence("snakes_to_quadruped")
    down = kf.load_sequence("quadruped_to_snakes")
    home = creep.home_pose()
    for seq, start_stance in ((up, "lying"), (down, "four_feet")):
        assert seq.snakes == qd.SNAKES
        rep = qd.check_sequence(seq, start_stance=start_stance)
        assert rep.min_margin > 0.05 and rep.worst_torque_ratio < 0.5
    for s in qd.SNAKES:  # the stand-up ends where the creep gait starts
        assert np.degrees(up.keyframes[-1].q(s)) == pytest.approx(np.degrees(home[s]), abs=0.06)
        assert np.degrees(down.keyframes[0].q(s)) == pytest.approx(np.degrees(home[s]), abs=0.06)
        assert down.keyframes[-1].q(s) == pytest.approx(Z)
    # the one-snake checker does not take a quadruped's sequence for one of its own
    with pytest.raises(kf.KeyframeCheckError, match="keyframe 2: stance four_feet is a quadruped"):
        kf.check_sequence(up, snake="snake_a")


def _two(qa, qb, duration=1.0, stance=None):
    return {"duration": duration, "stance": stance,
            "angles_deg": {"snake_a": list(np.degrees(qa)), "snake_b": list(np.degrees(qb))}}


def test_checker_refuses_with_keyframe_and_reason():
    home = creep.home_pose()
    a, b = home["snake_a"], home["snake_b"]
    # too fast: a hip turns 20 deg in 0.05 s (the servo: 330 deg/s, 80 % of it allowed)
    fast_a = a.copy()
    fast_a[4] += math.radians(20)
    seq = kf.parse_sequence({"keyframes": [_two(a, b, stance="four_feet"),
                                           _two(fast_a, b, 0.05)]})
    with pytest.raises(kf.KeyframeCheckError, match=r"keyframe 1: snake_a joint_4 needs 400 deg/s"):
        qd.check_sequence(seq, start_stance="four_feet")
    # standing on "four feet" with the knees and ankles flat: the body is on the ground
    flat = {s: home[s].copy() for s in qd.SNAKES}
    for s in qd.SNAKES:
        flat[s][[0, 1, 5, 6]] = 0.0
    seq = kf.parse_sequence({"keyframes": [_two(a, b, stance="four_feet"),
                                           _two(flat["snake_a"], flat["snake_b"], 5.0)]})
    with pytest.raises(kf.KeyframeCheckError, match="keyframe 1 .*link_. would touch the ground"):
        qd.check_sequence(seq, start_stance="four_feet")
    # the lab's gait (one body move a stride) lifts its third leg with 3 mm of margin:
    # the model's generator refuses it at a 10 mm requirement, naming the leg ...
    lab = creep.CreepParams(body_moves=1, min_margin=0.01)
    with pytest.raises(qd.QuadrupedError, match="lifting leg rl: the CoM is 3.3 mm inside"):
        creep.creep_cycle(lab, check=False)
    # ... and the checker refuses the generated sequence at the keyframe lifting it
    seq, rep = creep.creep_cycle(creep.CreepParams(body_moves=1, min_margin=0.0), check=False)
    lift_rl = seq.stances().index("lift_rl")
    with pytest.raises(kf.KeyframeCheckError,
                       match=rf"keyframe {lift_rl} .*static margin 3.\d mm < 10.0 mm in stance "
                             "lift_rl"):
        qd.check_sequence(seq, start=creep.home_pose(), start_stance="four_feet",
                          min_margin=0.01, check_torque=False, dt=0.1)
    # a hip past its limit
    bad = a.copy()
    bad[2] = math.radians(-115)
    seq = kf.parse_sequence({"keyframes": [_two(bad, b, stance="four_feet")]})
    with pytest.raises(kf.KeyframeCheckError, match="keyframe 0: snake_a joint_2 = -115.0 deg"):
        qd.check_sequence(seq)


def test_trajectory_points_replay_the_sequence_per_snake():
    seq, _ = creep.creep_sequence(creep.CreepParams(), strides=2, check=False)
    home = creep.home_pose()
    for s in qd.SNAKES:
        t, pos = qd.trajectory_points(seq, s, start=home[s])
        assert t == pytest.approx(seq.times())  # linear: one point per keyframe
        assert pos[-1] == pytest.approx(home[s], abs=1e-9)
        # linear interpolation between the points (the trajectory follower's) is the
        # sequence itself, e.g. half-way through keyframe 4
        mid = (t[3] + t[4]) / 2
        assert (pos[3] + pos[4]) / 2 == pytest.approx(seq.sample(mid, home[s], s))
    smooth = kf.KeyframeSequence("s", seq.keyframes[:3], "smoothstep", qd.SNAKES)
    t, pos = qd.trajectory_points(smooth, "snake_a", start=home["snake_a"], dt=0.1)
    assert len(t) > 3 and np.all(np.diff(t) > 0)
    assert pos[5] == pytest.approx(smooth.sample(t[5], home["snake_a"], "snake_a"))
