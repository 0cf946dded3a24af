"""The direct bipeds -> quadruped keyframes (config/keyframes/bipeds_to_quadruped.yaml) on
the model: where they start and end, the two-snake checker's verdict, the swings' clearance,
and the ``*_bent`` stances (the spine free) the joined bipeds need."""

import math

import numpy as np
import pytest

from requbis_ros.core import bipeds_to_quadruped as bq
from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd

A, B = qd.SNAKE_A, qd.SNAKE_B


@pytest.fixture(scope="module")
def seq():
    return kf.load_sequence(bq.NAME)


def test_it_starts_from_the_standing_biped_and_ends_in_the_creep_home_pose(seq):
    biped = kf.load_sequence("snake_to_biped").keyframes[-1].q()
    assert np.degrees(biped) == pytest.approx([90, 50, 0, 80, 0, 50, 90])
    first, last = seq.keyframes[0], seq.keyframes[-1]
    home = creep.home_pose()
    for s in qd.SNAKES:
        assert np.abs(first.q(s) - biped).max() < 1e-9
        assert np.abs(last.q(s) - home[s]).max() < math.radians(0.01)
    assert first.stance == "four_feet_bent" and last.stance == "four_feet"


def test_two_bipeds_side_by_side_are_in_the_joined_pose():
    """Same pose, chain planes 50 mm apart: snake_b's centre link is where B_IN_A puts it,
    so the rack can engage while both stand; they rest on four flat feet, 50 mm margin
    (half the 100 mm width of two feet side by side)."""
    q = bq.biped_stance()
    st = qd.base_for_stance(q, q, "four_feet_bent")
    fr = qd.frames(q, q, st.body)
    want = fr[A][m.CENTRE_LINK] @ qd.B_IN_A
    assert np.abs(fr[B][m.CENTRE_LINK] - want).max() < 1e-12
    assert st.feet == ("fl", "fr", "rl", "rr") and st.gap == 0.0
    assert st.stability.margin == pytest.approx(2 * m.LINK_WIDTH / 2, abs=1e-6)
    # a flat foot up: the three other soles still hold the CoM well inside (39 mm)
    for leg in qd.LEGS:
        mg = qd.base_for_stance(q, q, f"lift_{leg}_bent").stability.margin
        assert 0.035 < mg < 0.045


def test_the_checker_passes_it_from_the_joined_bipeds(seq):
    q = bq.biped_stance()
    rep = qd.check_sequence(seq, start={A: q, B: q}, start_stance="four_feet_bent",
                            min_margin=0.010)
    assert rep.min_margin_three > 0.012  # 13.3 mm, the fourth foot's lift (rl)
    assert rep.worst_torque_ratio < 0.5  # 43 %: snake_a's knee 5 while rr swings
    assert rep.worst_speed_ratio < 0.2
    assert 20.0 < seq.duration < 35.0
    assert all(abs(math.degrees(v)) <= 108.0 + 1e-6 for k in seq.keyframes
               for s in qd.SNAKES for v in k.q(s))  # 2 deg inside the limits


def test_each_swing_clears_the_ground_and_the_other_links(seq):
    q = bq.biped_stance()
    plan = bq.Plan(seq, body=qd.base_for_stance(q, q, "four_feet").body)
    rep = bq.swing_report(plan)
    assert sorted(rep) == sorted(qd.LEGS)
    for leg, (low, pen) in rep.items():
        # the first lift segment starts on the heel edge: 1.5 mm at its first sample
        assert low > 0.001, leg
        assert pen <= bq.TOUCH, leg  # the faces side by side touch, nothing goes in


def test_bent_stances_free_the_spine_and_nothing_else():
    q = bq.biped_stance()
    one = {"keyframes": [{"duration": 0.5, "stance": "four_feet",
                          "angles_deg": {s: np.degrees(q).tolist() for s in qd.SNAKES}}]}
    with pytest.raises(kf.KeyframeCheckError, match="spine joint"):
        qd.check_sequence(kf.parse_sequence(one), start_stance="four_feet")
    one["keyframes"][0]["stance"] = "four_feet_bent"
    rep = qd.check_sequence(kf.parse_sequence(one), start_stance="four_feet_bent")
    assert rep.min_margin == pytest.approx(0.05, abs=1e-6)
    # the single-snake checker still refuses quadruped stances, bent ones too
    with pytest.raises(kf.KeyframeCheckError, match="quadruped"):
        kf.check_sequence(kf.parse_sequence(one), snake=A)
    assert qd.straight("lift_fl_bent") == "lift_fl" and qd.lifted_leg("lift_fl_bent") == "fl"
    assert qd._stance_for("four_feet_bent", "lift_rr_bent", False) == "lift_rr_bent"
    assert qd._stance_for("four_feet_bent", "four_feet", False) == "four_feet_bent"
    assert qd._stance_for("four_feet", "lift_rr", False) == "lift_rr"


def test_leg_ik_refuses_a_spot_out_of_reach():
    q = bq.biped_stance()
    qq = {A: q.copy(), B: q.copy()}
    body = qd.base_for_stance(q, q, "four_feet").body
    with pytest.raises(qd.QuadrupedError, match="leg rr: no joint angles"):
        bq.leg_ik(qq, body, "rr", [0.0, -0.4, 0.0], m.JOINT_LIMIT)
