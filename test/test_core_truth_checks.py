"""The mode manager's checks of ground truth against the model (requbis_ros.core.truth_checks):
falls and the alignment before attaching. Plain pytest, no ROS, no simulator."""

import math

import numpy as np
import pytest

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd
from requbis_ros.core import truth_checks as tc

FALL = math.radians(45.0)


def _rot_x(deg: float) -> np.ndarray:
    return m.rot_x(math.radians(deg))[:3, :3]


def _biped():
    """A snake standing on both feet (the end of snake_to_biped) and its centre link's
    world rotation by the model."""
    q = kf.load_sequence("snake_to_biped").keyframes[-1].q(kf.DEFAULT_SNAKE)
    pose = kf.base_for_stance(q, "both_feet")
    return q, m.link_frames(q, pose.base)[m.CENTRE_LINK][:3, :3]


def test_the_stances_to_judge_by_follow_the_sequence_and_the_mode():
    up = kf.load_sequence("snake_to_biped")  # lying, lying, both_feet, both_feet
    assert tc.stances_to_check(up, 0.5, "transition") == ()  # still on the floor
    assert tc.stances_to_check(up, 3.0, "transition") == ()  # rising from it
    assert tc.stances_to_check(up, 5.0, "transition") == ("both_feet",)
    assert tc.stances_to_check(up, 99.0, "transition") == ("both_feet",)  # held at its end
    assert tc.stances_to_check(None, 0.0, "biped") == ("foot_a", "foot_b", "both_feet")
    assert tc.stances_to_check(None, 0.0, "quadruped") == ("four_feet",)
    assert tc.stances_to_check(None, 0.0, "snake") == ()


def test_a_biped_falls_past_the_limit_off_its_stance():
    q, r = _biped()
    assert tc.fall("snake_a", q, r, kf.STANDING, FALL) == ""
    # yaw does not count, roll does
    assert tc.fall("snake_a", q, m.rot_z(2.0)[:3, :3] @ r, kf.STANDING, FALL) == ""
    assert tc.fall("snake_a", q, _rot_x(40.0) @ r, kf.STANDING, FALL) == ""
    assert tc.fall("snake_a", q, _rot_x(60.0) @ r, kf.STANDING, FALL) == \
        "snake_a fell: its body is 60 deg off the model's stance"
    # joint angles the model has no standing pose for: it cannot tell
    assert tc.fall("snake_a", np.zeros(m.N_JOINTS), _rot_x(90.0), kf.STANDING, FALL) == ""


def test_the_joined_quadruped_is_judged_on_its_body():
    home = creep.home_pose()
    qs = (home[qd.SNAKE_A], home[qd.SNAKE_B])
    body = qd.resolve_stance(*qs).body[:3, :3]
    four = ("four_feet",)
    assert tc.fall("snake_a", qs[0], body, four, FALL, joined_q=qs) == ""
    tilted = _rot_x(-50.0) @ body
    assert tc.fall("snake_a", qs[0], tilted, four, FALL, joined_q=qs) == \
        "snake_a fell: its body is 50 deg off the model's stance"
    # snake_b's truth is not the body: no judgement
    assert tc.fall("snake_b", qs[1], tilted, four, FALL, joined_q=None) == ""
    assert tc.stands(list(qs), [body, None], FALL, joined=True)
    assert tc.stands(list(qs), [None, None], FALL, joined=True)  # no truth: the model says
    assert not tc.stands(list(qs), [tilted, None], FALL, joined=True)
    assert not tc.stands([qs[0], None], [body, None], FALL, joined=True)
    lying = [np.zeros(m.N_JOINTS)] * 2
    assert not tc.stands(lying, [None, None], FALL, joined=True)


def test_bipeds_stand_while_the_model_and_the_truth_say_so():
    q, r = _biped()
    assert tc.stands([q, q], [r, None], FALL, joined=False)
    assert not tc.stands([q, q], [r, _rot_x(80.0) @ r], FALL, joined=False)
    assert not tc.stands([q, np.zeros(m.N_JOINTS)], [None, None], FALL, joined=False)


def test_alignment_before_attaching():
    a = m.trans(0.4, -0.2, 0.025) @ m.rot_z(0.7)
    beside = a @ qd.B_IN_A
    assert tc.alignment_error(a, beside) == pytest.approx((0.0, 0.0), abs=1e-7)
    assert tc.misalignment("snake_a", a, "snake_b", beside) == ""
    near = beside @ m.trans(0.004, 0.0, 0.0) @ m.rot_z(math.radians(2.5))
    assert tc.misalignment("snake_a", a, "snake_b", near) == ""
    off = beside @ m.trans(0.0, 0.008, 0.0)
    assert tc.alignment_error(a, off) == pytest.approx((0.008, 0.0), abs=1e-7)
    assert tc.misalignment("snake_a", a, "snake_b", off) == (
        "the snakes are not aligned for attaching: snake_b's centre module is 8 mm and 0 deg "
        "from its place beside snake_a's (need < 5 mm, < 3 deg; in simulation "
        "/sim/align_snakes)")
    turned = beside @ m.rot_z(math.radians(4.0))
    assert "0 mm and 4 deg" in tc.misalignment("snake_a", a, "snake_b", turned)
