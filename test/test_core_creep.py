"""The quadruped's creep gait (requbis_ros.core.creep) on the joined model. Plain pytest, no
ROS, no simulator."""

import numpy as np
import pytest

from requbis_ros.core import creep
from requbis_ros.core import quadruped as qd


def test_every_lift_of_a_generated_stride_has_a_positive_margin():
    p = creep.CreepParams()
    seq, rep = creep.creep_cycle(p)
    assert seq.snakes == qd.SNAKES
    assert sorted(rep.lift_margins) == sorted(qd.LEGS)
    assert rep.min_lift_margin >= p.min_margin > 0
    assert rep.check.min_margin_three >= p.min_margin  # every 3-foot sample, not only lifts
    assert rep.check.worst_torque_ratio < 0.6 and rep.check.worst_speed_ratio < 0.2
    # independently: at the pose each lift starts from, the CoM is inside the triangle of
    # the three other feet
    stances = seq.stances()
    lifts = [i for i in range(len(stances)) if stances[i] in qd.LIFT_STANCES
             and (i == 0 or stances[i - 1] == "four_feet")]
    assert len(lifts) == 4
    home = creep.home_pose(p)
    for i in lifts:
        q = home if i == 0 else {s: seq.keyframes[i - 1].q(s) for s in qd.SNAKES}
        pose = qd.base_for_stance(q["snake_a"], q["snake_b"], stances[i])
        assert pose.stability.margin > 0.0
        assert len(pose.feet) == 3 and qd.LIFT_STANCES[stances[i]] not in pose.feet
    # the cycle closes on its start and walks along +x (the body's longer axis)
    for s in qd.SNAKES:
        assert seq.keyframes[-1].q(s) == pytest.approx(home[s], abs=1e-9)
        assert np.abs(np.array([k.q(s)[qd.SPINE] for k in seq.keyframes])).max() == 0.0
    assert rep.stride == pytest.approx(0.12)
    # the mirrored order (every second stride of creep_sequence) is the mirror image
    mseq, mrep = creep.creep_cycle(creep.mirrored(p), check=False)
    assert creep.mirrored(p).order == ("rl", "fl", "rr", "fr")
    for leg, mg in rep.lift_margins.items():
        other = leg[0] + {"l": "r", "r": "l"}[leg[1]]
        assert mrep.lift_margins[other] == pytest.approx(mg, abs=1e-9)
    many, _ = creep.creep_sequence(p, strides=3, check=False)
    n = len(seq.keyframes)
    assert len(many.keyframes) == 3 * n
    assert many.keyframes[n + 1].q("snake_b") == pytest.approx(mseq.keyframes[1].q("snake_b"))
    assert many.keyframes[2 * n + 1].q("snake_a") == pytest.approx(seq.keyframes[1].q("snake_a"))
    with pytest.raises(qd.QuadrupedError, match="strides must be >= 1"):
        creep.creep_sequence(p, strides=0)
