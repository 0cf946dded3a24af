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
from requbis_sim.world import World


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


def test_biped_sidesteps_along_the_chain_in_the_world(world):
    """The walking generator (requbis_ros.core.biped, checked on the model by
    test_core_biped): step 0 and one periodic cycle (foot A in, foot B out) walked in the
    world: nothing but the feet ever touches, each swing has only the stance foot on the
    ground, and the cycle carries both feet along the chain towards foot B, by ground
    truth more than half the planned step_length (20 steps, measured outside the test:
    2.7 mm a step, 93 % of the plan; module doc)."""
    from requbis_ros.core import biped

    params = biped.WalkParams(steps=3)
    seq, labels = biped.walk_sequence(params)
    kr.place(world, "snake_a", seq.keyframes[0].q(), "both_feet")
    world.step(48)  # settle onto the feet (and drop the lying pose's contact points)
    a0, b0 = (kr.link_transform(world, "snake_a", i)[:3, 3] for i in (0, 7))
    along = (b0 - a0) * np.array([1.0, 1.0, 0.0])
    along /= np.linalg.norm(along)
    # check=False: the same keyframes pass check_sequence in test_core_biped
    r = kr.run_sequence(world, "snake_a", seq, settle=0.5, start_stance="both_feet",
                        check=False)
    assert not r.fell, r.fall_reason
    assert all(o.contacts <= {0, 7} for o in r.observations)
    times = np.concatenate([[0.0], seq.times()])
    for k in range(3):  # the swing keyframe of each step: only the stance foot down
        i = labels.index(f"step {k}: swing")  # (its second half: the servos lag the lift)
        stance = {0} if k % 2 == 0 else {7}
        half = (times[i - 1] + times[i]) / 2.0
        during = [o.contacts for o in r.observations if half < o.t < times[i]]
        assert during and all(c == stance for c in during), k

    def mid_at(t):
        o = [o for o in r.observations if o.t >= t][0]
        f = m.link_frames(o.q, o.base)
        return (f[0][:3, 3] + f[7][:3, 3]) / 2.0

    cycle = mid_at(times[labels.index("step 2: centre") + 1] + 0.4) - mid_at(
        times[labels.index("step 0: centre") + 1])
    assert cycle @ along > 0.5 * params.step_length, cycle
    assert abs(cycle @ np.array([-along[1], along[0], 0.0])) < 0.5 * params.step_length
