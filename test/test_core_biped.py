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


@pytest.fixture(scope="module")
def report(walk):
    seq, _ = walk
    return kf.check_sequence(seq, start=seq.keyframes[0].q(), start_stance="both_feet")


PER_STEP = 2 * biped.WalkParams().pieces + 3  # shift pieces, lift, swing, down, centre pieces


def test_three_steps_pass_the_check_with_a_positive_margin_at_every_sample(walk, report):
    seq, labels = walk
    assert len(seq.keyframes) == 1 + 3 * PER_STEP and len(labels) == len(seq.keyframes)
    rep = report
    assert rep.margins and min(m for _, _, m in rep.margins) > 0.003
    assert rep.worst_torque_ratio < 0.8


def test_twenty_steps_repeat_the_checked_steps(walk):
    """Steps 3.. repeat steps 1 and 2 keyframe for keyframe, so the check of 3 steps
    (every transition: stance -> step 0 -> 1 -> 2 -> 1) covers all 20."""
    seq3, _ = walk
    seq20, labels = biped.walk_sequence(biped.WalkParams(steps=20))
    assert len(seq20.keyframes) == 1 + 20 * PER_STEP and labels[-1] == "step 19: centre"
    assert sum(lab.endswith("centre") for lab in labels) == 20
    q3 = [k.q() for k in seq3.keyframes]
    for k in range(1, 20):
        ref = q3[1 + PER_STEP * (1 if k % 2 == 1 else 2):][:PER_STEP]
        got = [f.q() for f in seq20.keyframes[1 + PER_STEP * k:1 + PER_STEP * (k + 1)]]
        assert np.allclose(got, ref)
    lift2 = 1 + PER_STEP * 2 + biped.WalkParams().pieces
    assert seq20.keyframes[lift2 - 1].stance == "both_feet"
    assert seq20.keyframes[lift2].stance == "foot_a"  # even steps stand on foot A
    assert seq20.keyframes[lift2 + PER_STEP].stance == "foot_b"


def test_the_cycle_is_periodic_and_is_the_checked_steps_1_and_2(walk, report, cycle):
    """The cycle starts and ends at c0, the end of the gait node's entry (one step), and
    is keyframe for keyframe steps 1 and 2 of the checked 3-step walk, which start at c0:
    so the check of the 3 steps covers the entry, the cycle and its repetition."""
    c0, seq, labels = cycle
    assert np.array_equal(seq.keyframes[-1].q(), c0)
    entry, _ = biped.walk_sequence(biped.WalkParams(steps=1))  # the gait node's entry
    assert np.array_equal(entry.keyframes[-1].q(), c0)
    walk_seq, walk_labels = walk
    assert labels == walk_labels[1 + PER_STEP:]
    for a, b in zip(seq.keyframes, walk_seq.keyframes[1 + PER_STEP:], strict=True):
        assert np.array_equal(a.q(), b.q()) and a.stance == b.stance
        assert a.duration == b.duration
    assert report.min_margin > 0.003


def test_the_walk_is_planar_and_sidesteps_along_the_chain(walk):
    """Yaw joints 0 throughout; the swing foot flat, lift m up in single support; each
    step after step 0 moves one foot step_length along the chain (ankles in <-> out)."""
    seq, labels = walk
    p = biped.WalkParams()
    out = p.ankles_in + p.step_length
    for k, lab in zip(seq.keyframes, labels):
        q = k.q()
        assert np.all(q[list(biped.m.YAW_JOINTS)] == 0.0)
        if k.stance in ("foot_a", "foot_b"):
            x, z, pitch, inset = biped.planar_feet(q, 0 if k.stance == "foot_a" else 1)
            assert z == pytest.approx(-p.lift, abs=1e-6) and abs(pitch) < 1e-6, lab
            assert inset > 0.004, lab  # the CoM over the stance foot by the model
    ankles = {lab: -biped.feet_offset(k.q())[0] for k, lab in zip(seq.keyframes, labels)}
    assert ankles["stand"] == pytest.approx(0.2298, abs=1e-4)
    assert ankles["step 0: centre"] == pytest.approx(out, abs=1e-6)
    assert ankles["step 1: centre"] == pytest.approx(p.ankles_in, abs=1e-6)
    assert ankles["step 2: centre"] == pytest.approx(out, abs=1e-6)


def test_in_every_both_feet_keyframe_both_soles_are_on_one_plane(walk):
    seq, _ = walk
    for i, k in enumerate(seq.keyframes):
        if k.stance != "both_feet":
            continue
        rel = np.linalg.inv(biped.m.link_frames(k.q())[7])  # foot A in foot B's frame
        assert abs(rel[2, 3]) < 0.001, (i, rel[2, 3])  # same sole height
        assert np.degrees(np.arccos(min(1.0, abs(rel[2, 2])))) < 1.0, i  # parallel soles


def test_in_double_support_the_feet_stay_where_they_are(walk):
    """Between two both_feet keyframes the joint-space interpolation would break the
    closed chain (5 mm mid-shift with one keyframe per shift); the shift pieces keep the
    feet within 1 mm of each other's place at every 20 ms sample."""
    seq, _ = walk
    height, tilt, drift = biped.double_support_error(seq)
    assert height < 0.001 and np.degrees(tilt) < 0.5 and drift < 0.001
    coarse, _ = biped.walk_sequence(biped.WalkParams(steps=3, pieces=1))
    assert biped.double_support_error(coarse)[2] > 0.004  # the check sees the slip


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
    seq, labels = walk
    q = [k.q() for k in seq.keyframes]
    dx, dy, yaw = biped.feet_offset(q[0])
    assert dx == pytest.approx(-0.2298, abs=1e-3) and abs(dy) < 1e-9 and abs(yaw) < 1e-9
    dx, dy, yaw = biped.feet_offset(q[labels.index("step 0: down")])  # foot B out
    assert dx == pytest.approx(-0.232, abs=1e-6) and abs(dy) < 1e-9 and abs(yaw) < 1e-9


def test_the_hips_turn_the_swing_foot_about_a_pivot_off_the_midpoint(walk):
    """Why the walk cannot go across the chain plane (module doc): in the symmetric
    walking stance the hips' yaw turns foot B about the midpoint between the ankles;
    with the CoM over foot A (step 0's shift) about a point 80 to 90 mm from foot A's
    ankle, so foot B's forward offset would be tied to its yaw."""
    seq, labels = walk
    q = [k.q() for k in seq.keyframes]
    half = -biped.feet_offset(q[0])[0] / 2.0
    assert biped.hip_yaw_pivot(q[0]) == pytest.approx(half, abs=1e-6)
    assert 0.075 < biped.hip_yaw_pivot(q[labels.index("step 0: shift")]) < 0.095
