"""A way down from every standing or walking pose (requbis_ros.core.recovery); no ROS.

Issue 10, case 4: the gait node died mid-step and biped_to_snake was refused from that
pose ("static margin -0.7 mm"): no call brought the biped down. Here poses are sampled
along every legged gait and transition (each phase of the biped walk's steps, the rise
and the lying down, the quadruped's creep and its transitions) and each must get a way
down that the model accepts from that very pose and that ends lying straight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from requbis_ros.core import biped
from requbis_ros.core import keyframes as kf
from requbis_ros.core import quadruped as qd
from requbis_ros.core import recovery as rc

ONE = kf.DEFAULT_SNAKE


@pytest.fixture(scope="module")
def single():
    """As the mode manager plans: checked every 20 ms."""
    return rc.biped_way_down()


@pytest.fixture(scope="module")
def sweep():
    """For the sweep over the phases: the same checks every 50 ms (2.5x cheaper; the
    model check is most of this test's time)."""
    return rc.biped_way_down(dt=0.05)


@pytest.fixture(scope="module")
def joined():
    return rc.quadruped_way_down()


def path(planner, name) -> rc.Path:
    return next(p for p in planner.paths if p.name == name)


def pose_on(p: rc.Path, t: float) -> dict:
    return {k: p.seq.sample(t, p.start[k], k) for k in p.keys}


def assert_way_down(planner, poses, plan: rc.Plan):
    seq = plan.sequence
    stances = [plan.start_stance] + seq.stances()
    for a, b in zip(stances, stances[1:]):  # a foot on the ground never leaves it
        assert not (a in rc.DOUBLE and b in rc.SINGLE), (plan.description, stances)
    last = seq.keyframes[-1]
    for k in planner.keys:
        assert np.abs(last.q(k)).max() < 1e-9  # lying straight
    assert stances[-1] in ("lying", None)
    # the move into the known motion is slow (a quarter of the servos' speed at most)
    first = seq.keyframes[0]
    for k in planner.keys:
        speed = np.abs(first.q(k) - poses[k]) / first.duration
        assert (speed <= 0.25 * kf.m.velocity_limits() + 1e-9).all()


# the biped walk, each phase mid-way: shift (step 1), lift (1), swing (2), down (2),
# centre (1); the entry step's shift and swing
CYCLE = [1.25, 1.75, 6.9, 7.45, 4.35]
ENTRY = [1.25, 2.8]


@pytest.mark.parametrize("name, times", [
    ("biped_walk", CYCLE), ("biped_walk (entry)", ENTRY),
    ("snake_to_biped", [3.2, 5.0]), ("biped_to_snake", [1.0, 2.5]),
])
def test_a_way_down_from_every_phase_of_the_biped(sweep, name, times):
    p = path(sweep, name)
    for t in times:
        poses = pose_on(p, t)
        plan = sweep.plan(poses)
        assert_way_down(sweep, poses, plan)


@pytest.mark.parametrize("name, times", [
    ("quadruped_creep", [1.5, 5.0, 11.5]),  # a leg lifted, swinging; the body moving
    ("bipeds_to_quadruped", [5.0, 28.0]),
    ("snakes_to_quadruped", [4.0]), ("quadruped_to_snakes", [2.0]),
])
def test_a_way_down_from_every_phase_of_the_quadruped(joined, name, times):
    p = path(joined, name)
    for t in times:
        poses = pose_on(p, t)
        plan = joined.plan(poses)
        assert_way_down(joined, poses, plan)


def test_the_mid_step_pose_of_the_issue_gets_down_where_biped_to_snake_is_refused(single):
    """One foot in the air (the lift of step 1): biped_to_snake straight from there is
    refused by the model; the plan puts the foot back down, brings the CoM between the
    feet, then lies down, and the model accepts the whole of it from that pose."""
    poses = pose_on(path(single, "biped_walk"), 2.0)
    b2s = kf.load_sequence("biped_to_snake")
    stance, _ = kf.resolve_stance(poses[ONE], kf.STANDING)
    assert stance == "foot_b"
    with pytest.raises(kf.KeyframeCheckError, match="static margin"):
        kf.check_sequence(b2s, start=poses[ONE], start_stance=stance)
    plan = single.plan(poses)  # checked by the model every 20 ms, as the mode manager does
    assert "biped_walk" in plan.description and "then biped_to_snake" in plan.description
    assert_way_down(single, poses, plan)


def test_the_plan_is_checked_whole_as_it_is_played(joined):
    """The planner checks the part before the tail from the pose and the tail once per
    rest pose; the whole sequence passes the model's check from the pose as well."""
    poses = pose_on(path(joined, "quadruped_creep"), 2.6)
    plan = joined.plan(poses)
    assert "then quadruped_to_snakes" in plan.description
    qd.check_sequence(plan.sequence, start=poses, start_stance=plan.start_stance)


def test_a_measured_pose_off_the_plan_by_a_servo_sag(sweep):
    """Foot A stands, foot B swings; the servos sag a degree or two, the stance knee reads
    past its 110 deg limit (planned from the limit, where the driver's setpoint is)."""
    poses = pose_on(path(sweep, "biped_walk"), 6.9)
    assert poses[ONE][1] == pytest.approx(math.radians(110.0))
    sag = poses[ONE] + np.radians([0.0, 1.5, 0.0, -1.0, 0.0, 1.0, 0.0])
    plan = sweep.plan({ONE: sag})
    assert_way_down(sweep, {ONE: np.clip(sag, *kf.m.joint_limits())}, plan)


def test_no_way_down_far_from_every_known_motion(sweep):
    odd = np.radians([100.0, -100.0, 60.0, 100.0, -60.0, -100.0, 100.0])
    with pytest.raises(rc.NoWayDown, match=r"deg from every known motion \(nearest: "):
        sweep.plan({ONE: odd})


def test_the_paths_and_their_way_down_match_the_gait_node(sweep):
    """The planner's walk is the gait node's: the same entry and cycle keyframes."""
    wd = sweep
    params = biped.WalkParams(steps=1)
    c0, cycle, _ = biped.walk_cycle(params)
    p = path(wd, "biped_walk")
    assert np.allclose(p.start[ONE], c0)
    assert len(p.seq.keyframes) == len(cycle.keyframes)
    assert all(np.allclose(a.q(), b.q()) for a, b in zip(p.seq.keyframes, cycle.keyframes))
    assert wd.tail.name == "biped_to_snake"


def test_a_linear_progression_stopped_anywhere_straightens_where_it_stands(single):
    """The crawl's arch on both ends stands by the model but lies far from every known
    motion (a review: "28 deg from every known motion", no way down): every phase of the
    linear progression gets a checked straightening, slow and ending lying straight."""
    import yaml

    from requbis_ros.core import drive
    from requbis_ros.core.gaits import load_gaits

    cfg = yaml.safe_load((drive.CONFIG.parent / "gaits.yaml").read_text())
    gait = load_gaits(cfg["gait"]["ros__parameters"]["gaits"])["linear_progression"]
    for t in np.linspace(0.0, gait.period(), 8, endpoint=False):
        q = gait.angles(float(t))
        plan = single.plan({ONE: q})
        assert plan.description.startswith("straightening where it stands"), plan.description
        (last,) = plan.sequence.keyframes
        assert np.abs(last.q(ONE)).max() < 1e-9 and last.stance == "lying"
        speed = np.abs(q) / last.duration
        assert (speed <= rc.STRAIGHTEN_FRACTION * kf.m.velocity_limits() + 1e-9).all()


def test_a_walk_pose_with_its_lifted_foot_come_down_lies_down_at_once(single):
    """A review: a driver stopped mid-walk, the servos sagging a few degrees: the lifted
    foot had come down below the path's stance, every route was refused ("no ground plane
    puts the stance 'foot_b' on the ground") and the biped stood in fault. The tail
    (biped_to_snake) from the present pose, checked, lays it down. (Poses: the walk's, with
    the joints 4 deg off at random; these failed before.)"""
    poses = np.radians([[36.3, 110.0, -3.7, 56.1, -3.6, 53.9, 110.0],
                        [108.9, 51.1, 3.2, 58.4, 3.4, 110.0, 34.6],
                        [110.0, 43.9, 0.1, 59.9, 4.0, 109.8, 33.7]])
    for q in poses:
        plan = single.plan({ONE: q})
        assert plan.description.startswith("biped_to_snake from the present pose"), \
            plan.description
        last = plan.sequence.keyframes[-1]
        assert np.abs(last.q(ONE)).max() < 1e-9
