"""The biped walking generator (requbis_ros.core.biped), on the model only."""

import numpy as np
import pytest

from requbis_ros.core import biped
from requbis_ros.core import keyframes as kf


@pytest.fixture(scope="module")
def walk():
    return biped.walk_sequence(biped.WalkParams(steps=3))


@pytest.fixture(scope="module")
def cycle():
    return biped.walk_cycle(biped.WalkParams())


def test_three_steps_pass_the_check_with_a_positive_margin_at_every_sample(walk):
    seq, labels = walk
    assert len(seq.keyframes) == 1 + 3 * 5 and len(labels) == len(seq.keyframes)
    rep = kf.check_sequence(seq, start=seq.keyframes[0].q(), start_stance="both_feet")
    assert rep.margins and min(m for _, _, m in rep.margins) > 0.0
    assert rep.worst_torque_ratio < 1.0


def test_twenty_steps_repeat_the_checked_steps(walk):
    """Steps 3.. repeat steps 1 and 2 keyframe for keyframe, so the check of 3 steps
    (every transition: stance -> step 0 -> 1 -> 2 -> 1) covers all 20."""
    seq3, _ = walk
    seq20, labels = biped.walk_sequence(biped.WalkParams(steps=20))
    assert len(seq20.keyframes) == 1 + 20 * 5 and labels[-1] == "step 19: centre"
    q3 = [k.q() for k in seq3.keyframes]
    for k in range(1, 20):
        ref = q3[1 + 5 * (1 if k % 2 == 1 else 2):][:5]
        got = [f.q() for f in seq20.keyframes[1 + 5 * k:6 + 5 * k]]
        assert np.allclose(got, ref)
    assert seq20.keyframes[1 + 5 * 2].stance == "both_feet"
    assert seq20.keyframes[2 + 5 * 2].stance == "foot_a"  # even steps stand on foot A


def test_the_cycle_is_periodic_and_passes_the_check_from_its_start(cycle):
    c0, seq, labels = cycle
    assert np.array_equal(seq.keyframes[-1].q(), c0)
    assert np.allclose(seq.keyframes[4].q(), c0[::-1])  # half way: the mirror of c0
    rep = kf.check_sequence(seq, start=c0, start_stance="both_feet")
    assert rep.min_margin > 0.0
    twice = kf.KeyframeSequence("two", seq.keyframes + seq.keyframes, seq.interpolation)
    kf.check_sequence(twice, start=c0, start_stance="both_feet")  # it repeats


def test_bad_step_count_is_refused():
    with pytest.raises(ValueError, match="steps"):
        biped.walk_sequence(biped.WalkParams(steps=0))


def test_the_chain_reversal_is_the_reflection_that_keeps_forward():
    """mirror(q) puts foot A relative to foot B where q puts foot B relative to foot A,
    reflected x -> -x (y, z and the sign of the relative yaw kept); negating the yaw
    joints as well gives the 180 deg turn instead (x, y -> -x, -y)."""
    from requbis_ros.core import model as m

    rng = np.random.default_rng(7)
    reflect, turn = np.diag([-1.0, 1, 1, 1]), np.diag([-1.0, -1, 1, 1])
    yaw_sign = np.ones(m.N_JOINTS)
    yaw_sign[list(m.YAW_JOINTS)] = -1.0
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, m.N_JOINTS)
        b_in_a = m.link_frames(q)[7]
        a_in_b = np.linalg.inv(m.link_frames(biped.mirror(q))[7])
        assert np.allclose(a_in_b, reflect @ b_in_a @ reflect, atol=1e-12)
        a_in_b = np.linalg.inv(m.link_frames(biped.mirror(q) * yaw_sign)[7])
        assert np.allclose(a_in_b, turn @ b_in_a @ turn, atol=1e-12)
        assert not np.allclose(turn, reflect)
        # the CoM maps too, but for the attachment module riding on link 3 only
        com = np.append(m.centre_of_mass(q), 1.0)
        com_m = np.linalg.inv(m.link_frames(biped.mirror(q))[7]) @ np.append(
            m.centre_of_mass(biped.mirror(q)), 1.0)
        assert np.abs(com_m - reflect @ com).max() < 0.003


def test_feet_offset_reads_the_planned_step(walk):
    seq, _ = walk
    q = [k.q() for k in seq.keyframes]
    dx, dy, yaw = biped.feet_offset(q[0])
    assert dx == pytest.approx(-0.2298, abs=1e-3) and abs(dy) < 1e-9 and abs(yaw) < 1e-9
    dx, dy, yaw = biped.feet_offset(q[4])  # step 0 down: foot B forward, turned clockwise
    assert dy == pytest.approx(0.01, abs=1e-4) and np.degrees(yaw) < -3.0


def test_the_hips_turn_the_swing_foot_about_a_pivot_off_the_midpoint(walk):
    """Why the walk marches in place (module doc): in the symmetric walking stance the
    hips' yaw turns foot B about the midpoint between the ankles; with the CoM over foot
    A (step 0's shift and lift) about a point 80 to 90 mm from foot A's ankle, so foot B's
    forward offset is tied to its yaw, and differently for each stance foot."""
    seq, _ = walk
    q = [k.q() for k in seq.keyframes]
    half = -biped.feet_offset(q[0])[0] / 2.0
    assert biped.hip_yaw_pivot(q[0]) == pytest.approx(half, abs=1e-6)
    for k in (1, 2):  # step 0: shift, lift (planar: the yaw joints at 0)
        assert abs(q[k][2]) < 1e-9 and abs(q[k][4]) < 1e-9
        assert 0.075 < biped.hip_yaw_pivot(q[k]) < 0.095


@pytest.mark.xfail(strict=True, reason="the periodic step is not kinematically consistent "
                   "(see the biped module doc): the planner leaves the feet free in double "
                   "support")
def test_in_every_both_feet_keyframe_both_soles_are_on_one_plane(walk):
    seq, _ = walk
    for i, k in enumerate(seq.keyframes):
        if k.stance != "both_feet":
            continue
        rel = np.linalg.inv(biped.m.link_frames(k.q())[7])  # foot A in foot B's frame
        assert abs(rel[2, 3]) < 0.001, (i, rel[2, 3])  # same sole height
        assert np.degrees(np.arccos(min(1.0, abs(rel[2, 2])))) < 1.0, i  # parallel soles
