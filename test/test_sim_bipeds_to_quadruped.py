"""Two bipeds side by side -> attach -> bipeds_to_quadruped.yaml -> the quadruped in the
creep home pose, in a DIRECT PyBullet world (no ROS) with the servos' real limits, judged
by ground truth (requbis_sim.bipeds_world): no fall, only feet ever touch, every swing
lifts its foot, it ends on four feet in home_pose, level at the gait's 80 mm."""


import pybullet as p
import pytest

from requbis_sim import bipeds_world as bw
from requbis_sim import quadruped_runner as qr


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    try:
        yield c
    finally:
        p.disconnect(c)


def test_bipeds_side_by_side_join_and_become_the_quadruped(client):
    o = bw.run(client)
    assert o.align_mm < 5.0  # the mechanism joins within 5 mm
    r = o.run
    assert not r.fell, f"{r.fall_reason} at {r.fall_time} s"
    assert all(ob.non_feet() == [] for ob in r.observations), "only feet touch"
    assert o.swing_feet_ok, o.swing_misses
    assert o.tilt_error_deg < 6.0  # the body pitched as the model says (40 deg -> 0)
    assert o.end_feet == ("fl", "fr", "rl", "rr") and o.end_non_feet == []
    assert o.end_tilt_deg < 3.0
    assert o.end_height == pytest.approx(0.08, abs=0.005)
    assert o.end_q_error_deg < 3.0
    assert o.ok


def test_bipeds_out_of_line_are_not_joined(client):
    w = bw.place_bipeds(client, gap=0.02)  # beyond the magnets' 10 mm reach
    assert qr.alignment_error(w) > 0.005
    with pytest.raises(ValueError, match="no joint after"):
        qr.join(w)
    assert w.attachment_state().joint is None
