"""The quadruped drive in the core (no ROS, no world): the steerable creep (quad_turn), the
Twist-to-stride planner (quad_drive) and the leg odometry, with hand-computed cases."""

import math

import numpy as np
import pytest

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import odometry as odo
from requbis_ros.core import quad_drive as qdr
from requbis_ros.core import quad_turn as qt
from requbis_ros.core import quadruped as qd
from requbis_ros.core.drive import Twist

D = math.radians
P = creep.CreepParams()


def test_straight_stride_is_the_creep_keyframe_for_keyframe():
    a, _ = creep.creep_cycle(P, check=False)
    b, rep = qt.turn_cycle((P.stride, 0.0, 0.0), P, check=False, order=P.order)
    assert len(a.keyframes) == len(b.keyframes) and rep.sways == 0
    for x, y in zip(a.keyframes, b.keyframes):
        assert (x.duration, x.stance) == (y.duration, y.stance)
        for s in qd.SNAKES:
            assert x.q(s) == pytest.approx(y.q(s), abs=1e-12)


def test_base_motion_as_the_body_frames_by_hand():
    # the base sits at (75, 25) mm in the body frame; turning it by 90 deg moves the body's
    # origin from (-75, -25) mm off the base to R(90) (-75, -25) = (25, -75) mm off it
    assert qt.body_motion((0.0, 0.0, D(90))) == pytest.approx((0.1, -0.05, D(90)))
    assert qt.body_motion((0.02, -0.01, 0.0)) == pytest.approx((0.02, -0.01, 0.0))


def _model_odometry(seq) -> np.ndarray:
    """Leg odometry fed the planned joint angles and stances every 50 ms. The plan holds
    each standing post's lowest point where it is (the post turns in place), so the
    odometry that models the posts rolling (the world's) is not the plan's."""
    o = odo.QuadOdometry(rolling=False)
    home = creep.home_pose(P)
    for t in np.arange(0.0, seq.duration + 1e-9, 0.05):
        q = {s: seq.sample(float(t), home[s], s) for s in qd.SNAKES}
        o.update(q, odo.quad_planted(*odo.seq_stance(seq, float(t), "four_feet")))
    return o.pose


@pytest.mark.parametrize("motion", [(0.0, 0.0, D(-10)), (0.08, 0.0, D(8)), (0.0, 0.03, 0.0)])
def test_stride_moves_the_base_as_asked_on_the_model(motion):
    seq, rep = qt.turn_cycle(motion, P, check=False)
    assert rep.min_lift_margin >= P.min_margin
    # the planned stance feet stay put (up to the joint-space interpolation between the
    # keyframes: up to 0.6 mm a stride), so the leg odometry over the planned stride is the
    # stride's motion of the base
    pose = _model_odometry(seq)
    assert pose[:2] == pytest.approx(motion[:2], abs=1e-3)
    assert pose[2] == pytest.approx(motion[2], abs=D(0.1))
    assert seq.keyframes[-1].q(qd.SNAKE_A) == pytest.approx(creep.home_pose(P)[qd.SNAKE_A])


def test_turn_in_place_sways_and_passes_the_full_check():
    seq, rep = qt.checked_cycle((0.0, 0.0, D(10.0)), P)
    assert rep.sways > 0  # without the sways the front lifts had 7-9 mm of margin
    assert rep.check.min_margin_three > 0.005
    assert rep.check.worst_torque_ratio < 1.0
    assert all(k.stance in qd.STANDING for k in seq.keyframes)


def test_strides_the_legs_cannot_make_are_refused_with_the_reason():
    with pytest.raises(qd.QuadrupedError, match=r"dyaw 20\.0 deg.*ankle"):
        qt.turn_cycle((0.0, 0.0, D(20)), P, check=False)
    with pytest.raises(qd.QuadrupedError, match="out of reach"):
        qt.turn_cycle((-0.1, 0.0, 0.0), P, check=False)
    with pytest.raises(qd.QuadrupedError, match="finite"):
        qt.turn_cycle((math.nan, 0.0, 0.0), P, check=False)


@pytest.fixture(scope="module")
def quad():
    return qdr.QuadDrive(P)


def test_plan_forward_by_hand(quad):
    # the straight stride is the largest forward one: 0.12 m in 18.294 s at speed 1
    plan = quad.plan(Twist(0.003, 0.0, 0.0))
    assert plan.motion == pytest.approx((0.12, 0.0, 0.0))
    assert plan.duration == pytest.approx(18.294, abs=1e-3)
    assert plan.speed == pytest.approx(0.003 * 18.294 / 0.12, rel=1e-3)
    assert plan.expected.vx == pytest.approx(0.003) and plan.limits == ()
    plan = quad.plan(Twist(0.01, 0.0, 0.0))  # more than the checked speed gives
    assert plan.speed == 1.0
    (lim,) = plan.limits
    assert lim.axis == "linear.x" and lim.applied == pytest.approx(0.12 / 18.294, rel=1e-3)
    assert "largest stride" in lim.reason


def test_plan_turn_in_place_and_arc(quad):
    plan = quad.plan(Twist(0.0, 0.0, D(0.5)))
    dx, dy, dyaw = plan.motion
    assert (dx, dy) == (0.0, 0.0) and math.degrees(dyaw) == pytest.approx(12.0, abs=0.6)
    assert plan.expected.wz == pytest.approx(D(0.5), rel=0.01)
    plan = quad.plan(Twist(0.003, 0.0, D(-0.3)))
    dx, dy, dyaw = plan.motion
    # the stride's shape follows the command: dyaw / dx = wz / vx
    assert dyaw / dx == pytest.approx(D(-0.3) / 0.003, rel=0.05)
    assert plan.expected.vx == pytest.approx(0.003, rel=0.05)
    assert quad.plan(Twist()).speed == 0.0


# --- leg odometry ----------------------------------------------------------------------


def test_leg_odometry_by_hand():
    # two feet at (+-0.1, 0) in the base frame; the base moves 0.02 m forward over them
    # (the feet move back in the base frame) and then turns by 90 deg about its origin
    feet = {"a": np.array([0.1, 0.0, 0.0]), "b": np.array([-0.1, 0.0, 0.0])}
    o = odo.LegOdometry(lambda q: q, pose=(1.0, 2.0, 0.0))
    o.update(feet, ["a", "b"])
    assert o.pose == pytest.approx([1.0, 2.0, 0.0])
    o.update({k: v - [0.02, 0, 0] for k, v in feet.items()}, ["a", "b"])
    assert o.pose == pytest.approx([1.02, 2.0, 0.0])
    # seen from the base turned by +90 deg, the feet at (0.1 - 0.02, 0) appear at (0, -0.08)
    o.update({"a": np.array([0.0, -0.08, 0.0]), "b": np.array([0.0, 0.12, 0.0])}, ["a", "b"])
    assert o.pose == pytest.approx([1.02, 2.0, D(90)])
    # foot a lifts, moves and lands at (0, -0.2) in the base frame: it is put there
    o.update({"a": np.array([5.0, 5.0, 0.0]), "b": np.array([0.0, 0.12, 0.0])}, ["b"])
    assert o.pose == pytest.approx([1.02, 2.0, D(90)])
    o.update({"a": np.array([0.0, -0.2, 0.0]), "b": np.array([0.0, 0.12, 0.0])}, ["a", "b"])
    assert o.world["a"] == pytest.approx([1.22, 2.0])


def test_rolling_posts_by_hand():
    # leg fr in the home pose; turning its ankle by +0.1 rad changes the post's roll angle
    # by 0.1 rad about its axis, so a rolling post's contact moves 0.1 x 20 mm
    q = creep.home_pose(P)
    a = odo.quad_rolling(q)["fr"]
    q2 = {s: v.copy() for s, v in q.items()}
    q2[qd.SNAKE_A][qd.LEGS["fr"].ankle] += 0.1
    b = odo.quad_rolling(q2)["fr"]
    assert abs(b[1] - a[1]) == pytest.approx(0.1, abs=1e-9)
    assert a[2] == qd.POST_R == 0.02
    assert np.linalg.norm(a[0]) == pytest.approx(1.0)


def test_planted_legs_follow_the_stances():
    assert odo.quad_planted("four_feet", "lift_rr") == ("fr", "fl", "rl")
    assert odo.quad_planted("lift_rr", "four_feet") == ("fr", "fl", "rl")
    assert odo.quad_planted("four_feet", "four_feet") == ("fr", "rr", "fl", "rl")
    assert odo.quad_planted("lying", "four_feet") == ()
    seq = kf.KeyframeSequence("s", (kf.Keyframe({"*": np.zeros(7)}, 1.0, "four_feet"),
                                    kf.Keyframe({"*": np.zeros(7)}, 1.0, "lift_fl")))
    assert odo.seq_stance(seq, 0.5) == ("four_feet", "four_feet")
    assert odo.seq_stance(seq, 1.5) == ("four_feet", "lift_fl")
    assert odo.seq_stance(seq, 2.0) == ("lift_fl", "lift_fl")


def test_legged_driver_takes_a_new_stride_at_the_cycle_end_and_stops_there():
    """core.drive_agent: a command of another stride starts at the present stride's end
    (the home pose, no jump), a speed change at once with the gait time continuous, a stop
    at the stride's end; the leg odometry moves forward with the planned stride."""
    from requbis_ros.core.drive_agent import LeggedDriver

    home = creep.home_pose(creep.CreepParams())
    roles = {"left": qd.SNAKE_A, "right": qd.SNAKE_B}
    start = {s: home[r] for s, r in roles.items()}
    fwd, _ = qt.turn_cycle((0.12, 0.0, 0.0), check=False)
    turn = fwd  # another plan's key, the same stride (one shape to plan: seconds)
    d = LeggedDriver("quadruped", roles, start)
    d.command("fwd", "fwd", fwd, 1.0, 0.0, start)
    t_start = d.motion.t0 + d.motion.blend_time
    assert d.cycle_end(1.0) == pytest.approx(t_start + fwd.duration)
    # same stride at half the speed: the gait time goes on from where it is
    tau = d.motion.tau(3.0)
    d.command("fwd", "fwd", fwd, 0.5, 3.0, start)
    assert d.motion.tau(3.0) == pytest.approx(tau) and d.motion.tau(5.0) == pytest.approx(tau + 1)
    end = d.cycle_end(3.0)
    assert end == pytest.approx(3.0 + (fwd.duration - tau) / 0.5)
    # another stride: queued for the stride's end, where the two meet at the home pose
    text = d.command("turn", "turn", turn, 1.0, 3.0, start)
    assert "present cycle's end" in text and d.next[0] == pytest.approx(end)
    for s, r in roles.items():
        before, after = d.state(s, end - 1e-6)[0], d.state(s, end + 1e-6)[0]
        assert np.allclose(before, home[r], atol=1e-4) and np.allclose(after, home[r], atol=1e-4)
    assert d.tick(end + 0.01) and d.key == "turn" and d.next is None
    t_stop = d.stop(end + 1.0)
    assert t_stop == pytest.approx(d.motion.t0 + d.motion.blend_time + turn.duration)
    assert d.tick(t_stop - 0.01) and not d.tick(t_stop + 0.01)
    # odometry of a stride played exactly as planned: the base moves by the stride
    o = LeggedDriver("quadruped", roles, start)
    o.command("fwd", "fwd", fwd, 1.0, 0.0, start)
    t0 = o.motion.t0 + o.motion.blend_time
    for t in np.arange(0.0, t0 + fwd.duration + 0.2, 0.2):
        pose = o.odometry(float(t), {s: o.state(s, float(t))[0] for s in roles})
    # (the odometry lets the posts roll, the plan holds their lowest points: +10 %, the
    # world's way, docs/drive.md)
    assert 0.115 < pose[0] < 0.14 and abs(pose[1]) < 0.01 and abs(pose[2]) < 0.02
