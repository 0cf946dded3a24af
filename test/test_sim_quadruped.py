"""Two snakes -> quadruped -> two creep strides -> snakes in a DIRECT PyBullet world (no
ROS), with the servos' real torque and speed limits, judged by ground truth: which links
touch the ground (p.getContactPoints), the body's (snake_a link_3's) pose."""

import math

import numpy as np
import pybullet as p
import pytest

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim import quadruped_runner as qr
from requbis_sim.world import random_variation

ALL_FEET = ("fl", "fr", "rl", "rr")


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    try:
        yield c
    finally:
        p.disconnect(c)


def test_the_robustness_runs_vary_friction_and_masses_within_the_spread(client):
    fric, masses = random_variation(None, qd.SNAKES)
    assert np.array_equal(fric, np.full(m.N_LINKS, 0.5)) and masses is None
    fric, masses = random_variation(np.random.default_rng(3), qd.SNAKES)
    again = random_variation(np.random.default_rng(3), qd.SNAKES)
    assert np.array_equal(fric, again[0]) and fric.shape == (m.N_LINKS,)
    assert np.all(np.abs(fric / 0.5 - 1.0) <= 0.1) and np.ptp(fric) > 0
    assert sorted(masses) == sorted(qd.SNAKES)
    assert not np.array_equal(masses[qd.SNAKE_A], masses[qd.SNAKE_B])
    assert all(np.all(np.abs(v - 1.0) <= 0.1) for v in masses.values())
    # applied: each link weighs its mass times its factor, and has its friction
    w = qr.make_world(client, lateral_friction=fric)
    body = w.bodies[qd.SNAKE_B]

    def masses_of() -> np.ndarray:
        return np.array([p.getDynamicsInfo(body, i - 1, physicsClientId=client)[0]
                         for i in range(m.N_LINKS)])

    before = masses_of()
    w.scale_masses(qd.SNAKE_B, masses[qd.SNAKE_B])
    assert np.allclose(masses_of(), before * masses[qd.SNAKE_B])
    assert [p.getDynamicsInfo(body, i - 1, physicsClientId=client)[1]
            for i in range(m.N_LINKS)] == pytest.approx(fric)


def test_join_refuses_snakes_out_of_alignment(client):
    w = qr.make_world(client, gap=0.008)
    w.step(24)
    with pytest.raises(ValueError, match=r"no joint .* position error 8\.\d mm"):
        qr.join(w)
    assert w.attachment_state().joint is None


def test_join_stand_walk_two_strides_lie_down_split(client):
    w = qr.make_world(client)
    w.step(60)
    assert qr.alignment_error(w) < 0.001
    qr.join(w)

    up = kf.load_sequence("snakes_to_quadruped")
    r = qr.run_sequence(w, up, settle=1.0)
    end = r.final
    assert not r.fell, r.fall_reason
    assert end.feet() == ALL_FEET and end.non_feet() == [], "stands on its four feet only"
    assert math.degrees(end.tilt) < 3.0
    assert end.body[2, 3] == pytest.approx(creep.CreepParams().height, abs=0.005)

    params = creep.CreepParams()
    seq, rep = creep.creep_cycle(params)
    assert rep.check.min_margin_three > 0.01
    cycles = (seq, creep.creep_cycle(creep.mirrored(params), check=False)[0])
    heading = end.body[:3, 0] * [1, 1, 0]
    heading /= np.linalg.norm(heading)
    pos = [end.centre()]
    for stride in range(2):
        seq = cycles[stride]  # as creep_sequence: the second stride mirrors the order
        stances = seq.stances()
        r = qr.run_sequence(w, seq, settle=0.0, check=False, start_stance="four_feet",
                            start=creep.home_pose(params))
        assert not r.fell, f"stride {stride}: {r.fall_reason} at {r.fall_time:.1f} s"
        assert max(math.degrees(o.tilt) for o in r.observations) < 10.0
        assert all(o.non_feet() == [] for o in r.observations), "only feet touch"
        # each swing really lifts its foot: in the middle of the swing keyframe the
        # ground truth shows the other three feet only
        times = np.concatenate([[0.0], seq.times()])
        for i, st in enumerate(stances):
            if st in qd.LIFT_STANCES and i > 0 and stances[i - 1] == st:
                mid = (times[i] + times[i + 1]) / 2
                o = min(r.observations, key=lambda o: abs(o.t - mid))
                leg = qd.LIFT_STANCES[st]
                assert o.feet() == tuple(x for x in ALL_FEET if x != leg), (stride, st)
        pos.append(r.final.centre())
        step = float((pos[-1] - pos[-2]) @ heading)
        assert step >= 0.11, f"stride {stride}: {step:.3f} m"
        assert r.final.feet() == ALL_FEET

    down = kf.load_sequence("quadruped_to_snakes")
    r = qr.run_sequence(w, down, settle=1.0, start_stance="four_feet")
    assert not r.fell, r.fall_reason
    qr.split(w)
    assert w.attachment_state().joint is None
    w.step(120)
    for s in qd.SNAKES:  # both lie flat and straight again
        assert np.abs(np.degrees(w.joint_positions(s))).max() < 3.0
        for i in range(m.N_LINKS):
            assert kr.link_transform(w, s, i)[2, 3] == pytest.approx(m.LINK_HEIGHT / 2,
                                                                     abs=0.004)
