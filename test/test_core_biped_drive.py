"""The biped drive in the core (no ROS, no world): the turn in place on the hips' yaw
joints (biped_turn), the Twist-to-gait planner (biped_drive) and the biped's odometry."""

import math

import numpy as np
import pytest

from requbis_ros.core import biped_drive as bd
from requbis_ros.core import biped_turn as bt
from requbis_ros.core import odometry as odo
from requbis_ros.core.drive import Twist

D = math.radians


def test_biped_base_by_hand():
    # foot A at the origin heading +x, foot B 230 mm behind it along the chain (as in the
    # walking stance, seen from above): the feet's middles at -56 and -174 mm; left (y) is
    # from foot A's middle to foot B's (-x), so forward (x) is +y of the world
    base = odo.biped_base(np.zeros(3), np.array([-0.23, 0.0, 0.0]))
    assert base == pytest.approx([-0.115, 0.0, math.pi / 2])


def test_biped_odometry_stands_still_through_stance_changes():
    c0 = bd.gait("sidestep", 1, False)[0]
    o = odo.BipedOdometry(c0, (1.0, 2.0, 0.3))
    for stance in ("both_feet", "foot_a", "both_feet", "foot_b", "both_feet"):
        assert o.update(c0, stance) == pytest.approx([1.0, 2.0, 0.3])


def test_the_sidestep_on_the_model_moves_its_step_length_left():
    _, _, motion, duration = bd.gait("sidestep", 1, False)
    assert motion == pytest.approx((0.0, 0.006, 0.0), abs=1e-6)  # WalkParams.step_length
    assert duration == pytest.approx(2 * (1.5 + 0.5 + 0.6 + 0.5 + 1.5))


def test_turn_cycle_is_checked_and_turns_by_its_angle():
    c0, seq, labels, rep = bt.turn_cycle(bt.TurnParams(angle=D(10)))
    assert rep.min_margin > 0.002 and rep.worst_torque_ratio < 0.6
    assert seq.keyframes[-1].q() == pytest.approx(c0)
    motion = bd.model_motion(c0, (seq,))
    assert math.degrees(motion[2]) == pytest.approx(10.0, abs=1e-6)
    # both feet end as they started against each other: the whole biped turned
    P = bt._turn_poses(bt.TurnParams(angle=D(10)))
    assert bt.features(P["down2"], 1)[:6] == pytest.approx(bt.features(c0, 1)[:6], abs=1e-7)


def test_the_unloading_foot_pivots_in_the_double_support_shift():
    P = bt._turn_poses(bt.TurnParams(angle=D(10)))
    before, after = bt.features(P["down1"], 1), bt.features(P["shift2"], 1)
    # foot A keeps its place and stays flat in foot B's frame; only its yaw changes
    assert after[:5] == pytest.approx(before[:5], abs=1e-7)
    assert math.degrees(before[5]) == pytest.approx(10.0, abs=1e-6)
    assert 4.0 < math.degrees(after[5]) < 7.0  # 5.6 deg are left between the feet
    assert after[6] == pytest.approx(bt.features(P["shift2"], 1)[6])


def test_solve_keeps_a_pose_that_meets_its_goal():
    c0 = bd.gait("sidestep", 1, False)[0]
    f = bt.features(c0, 0)
    q = bt.solve(c0, 0, {"x": f[0], "y": f[1], "z": f[2], "yaw": f[5]})
    assert q == pytest.approx(c0, abs=1e-9)
    with pytest.raises(bt.TurnError, match="no pose"):
        bt.solve(c0, 0, {"x": 1.0})  # a metre away


@pytest.fixture(scope="module")
def drive():
    return bd.BipedDrive(check=False)


def test_plan_turn_by_hand(drive):
    # 10 deg in 8.5 s at speed 1: wz = 0.01 rad/s needs speed 0.01 / (D(10) / 8.5)
    plan = drive.plan(Twist(0.0, 0.0, 0.01))
    assert plan.gait == "turn"
    assert plan.speed == pytest.approx(0.01 / (D(10) / 8.5), rel=1e-6)
    assert plan.expected.wz == pytest.approx(0.01)
    plan = drive.plan(Twist(0.0, 0.0, -1.0))
    assert plan.speed == 1.0 and plan.expected.wz == pytest.approx(-D(10) / 8.5)
    assert any(lm.axis == "angular.z" and "at most" in lm.reason for lm in plan.limits)


def test_plan_sidestep_twist_walk_and_refusals(drive):
    plan = drive.plan(Twist(0.0, 0.0003, 0.0))
    assert plan.gait == "sidestep"
    assert plan.speed == pytest.approx(0.0003 / (0.006 / 9.2), rel=1e-4)
    plan = drive.plan(Twist(0.0, -0.0003, 0.0))
    assert plan.gait == "stop" and "towards foot A" in plan.refused
    plan = drive.plan(Twist(0.0003, 0.0, 0.0))
    assert plan.gait == "twist_walk" and len(plan.sequences) == 2
    assert plan.expected.vx == pytest.approx(0.0003)
    assert abs(plan.expected.wz) < 1e-9  # the two turns cancel
    back = drive.plan(Twist(-0.0003, 0.0, 0.004))
    assert back.gait == "twist_walk" and back.expected.vx == pytest.approx(-0.0003)
    (lim,) = [lm for lm in back.limits if lm.axis == "angular.z"]
    assert lim.applied == 0.0 and "do not compose" in lim.reason
    assert drive.plan(Twist()).gait == "stop"


def test_plan_with_the_calibrated_slip_gives_the_worlds_velocities(drive):
    # a slip that scales the turn by 1.2 and the walk's translation by its speed factor:
    # by hand, wz = 1.2 * speed * D(10) / 8.5, vx = speed * speed * (the model's vx at 1)
    def slip(name, sign, speed):
        if name == "turn":
            return odo.BipedSlip(yaw=1.2)
        return odo.BipedSlip(translation=max(speed, 1e-3))

    slipped = bd.BipedDrive(check=False, slip=slip)
    plan = slipped.plan(Twist(0.0, 0.0, 0.01))
    assert plan.speed == pytest.approx(0.01 / (1.2 * D(10) / 8.5), rel=1e-6)
    assert plan.expected.wz == pytest.approx(0.01)
    assert slipped.reach("angular.z") == pytest.approx(1.2 * D(10) / 8.5)
    top = drive.plan(Twist(1.0, 0.0, 0.0)).expected.vx  # the model's at speed 1
    assert slipped.reach("linear.x") == pytest.approx(top)
    plan = slipped.plan(Twist(top / 4, 0.0, 0.0))
    assert plan.gait == "twist_walk" and plan.speed == pytest.approx(0.5, abs=1e-6)
    assert plan.expected.vx == pytest.approx(top / 4, rel=1e-5)
    assert drive.plan(Twist(top / 4, 0.0, 0.0)).speed == pytest.approx(0.25)  # no slip
    plan = slipped.plan(Twist(0.0, 0.0, -1.0))  # past the reach: speed 1, said
    assert plan.speed == 1.0 and plan.expected.wz == pytest.approx(-1.2 * D(10) / 8.5)
    assert any(lm.axis == "angular.z" and "at most" in lm.reason for lm in plan.limits)
