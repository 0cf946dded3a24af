"""Snake -> biped -> snake in a DIRECT PyBullet world (no ROS), judged by ground truth:
which links touch the ground (p.getContactPoints), the feet's tilt and the base's
roll/pitch against the model's stance, with the servos' real torque and speed limits."""

import math

import numpy as np
import pybullet as p
import pytest

from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_sim import keyframe_runner as kr
from requbis_sim.sim_node import World


@pytest.fixture
def world():
    c = p.connect(p.DIRECT)
    try:
        w = World.create(c, snakes=["snake_a"])
        kr.place(w, "snake_a", np.zeros(m.N_JOINTS), "lying")
        w.step(60)
        yield w
    finally:
        p.disconnect(c)


def test_snake_to_biped_to_snake(world):
    up = kf.load_sequence("snake_to_biped")
    r = kr.run_sequence(world, "snake_a", up, settle=0.5)
    end = r.final
    assert not r.fell, r.fall_reason
    assert end.contacts == {0, 7}, "stands on its two feet only"
    assert math.degrees(end.tilt_a) < 3 and math.degrees(end.tilt_b) < 3  # feet flat
    assert end.tilt is not None and math.degrees(end.tilt) < 3  # as the model's stance
    assert np.degrees(end.q) == pytest.approx(np.degrees(up.keyframes[-1].q()), abs=2.0)
    assert end.com[2] > 0.08  # the body is up (lying: 0.02)
    # the standing part of the motion never had another link on the ground
    standing = [o for o in r.observations if o.stance in kf.STANDING]
    assert standing and all(o.contacts <= {0, 7} for o in standing)

    down = kf.load_sequence("biped_to_snake")
    r = kr.run_sequence(world, "snake_a", down, settle=0.5, start_stance="both_feet")
    end = r.final
    assert not r.fell, r.fall_reason
    assert np.abs(np.degrees(end.q)).max() < 2.0  # straight
    assert end.com[2] == pytest.approx(m.LINK_HEIGHT / 2, abs=0.003)  # lying
    assert len(end.contacts) >= 4
    assert math.degrees(end.tilt_a) < 3  # link_0 flat: base roll and pitch ~0


def test_a_sequence_failing_its_check_is_refused_before_any_motion(world):
    bad = kf.parse_sequence({"keyframes": [
        {"duration": 1.0, "angles_deg": [0] * 7},
        {"duration": 0.1, "angles_deg": [0, 0, 0, 90, 0, 0, 0]}]})
    before = world.steps
    with pytest.raises(kf.KeyframeCheckError, match="keyframe 1: joint_3 needs"):
        kr.run_sequence(world, "snake_a", bad)
    assert world.steps == before


def test_biped_steps_in_the_world(world):
    """The walking generator (requbis_ros.core.biped): four steps (step 0 and the
    periodic pair) pass the model's check and are walked in the world: nothing but the
    feet ever touches, each swing has only the stance foot on the ground, foot B's first
    step carries it forward (world +y). The periodic steps march in place, with slip:
    with the CoM over the stance foot the hips turn the swing foot about a pivot that
    ties its forward offset to its yaw, and the CoM can then be shifted over the new foot
    only where it started (the module doc of biped, with numbers), so forward progress is
    not asserted: there is none to assert (0.2 mm a step over 20 steps)."""
    from requbis_ros.core import biped

    seq, _ = biped.walk_sequence(biped.WalkParams(steps=4))
    rep = kf.check_sequence(seq, start=seq.keyframes[0].q(), start_stance="both_feet")
    assert rep.min_margin > 0.0
    kr.place(world, "snake_a", seq.keyframes[0].q(), "both_feet")
    world.step(48)  # settle onto the feet (and drop the lying pose's contact points)
    b0 = kr.link_transform(world, "snake_a", 7)[1, 3]
    r = kr.run_sequence(world, "snake_a", seq, settle=0.5, start_stance="both_feet")
    assert not r.fell, r.fall_reason
    assert all(o.contacts <= {0, 7} for o in r.observations[5:])
    times = np.concatenate([[0.0], seq.times()])
    for k in range(4):  # the swing phase (keyframe 3 + 5k) of each step
        stance = {0} if k % 2 == 0 else {7}
        i = 3 + 5 * k
        during = [o.contacts for o in r.observations if times[i] + 0.1 < o.t < times[i + 1]]
        assert during and all(c == stance for c in during), k
    step0_end = [o for o in r.observations if o.t >= times[5]][0]
    fb = m.link_frames(step0_end.q, step0_end.base)[7]
    assert fb[1, 3] - b0 > 0.005
