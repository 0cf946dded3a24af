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
