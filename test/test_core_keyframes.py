"""The keyframe engine (requbis_ros.core.keyframes): files, validation, interpolation, the
stance base pose and the pre-run checks. No ROS, no simulator."""

import math

import numpy as np
import pytest

from requbis_ros.core import gait_motion
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import stability as st

BIPED = [90, 60, 0, 60, 0, 60, 90]  # the standing biped of snake_to_biped.yaml (deg)


def seq(*frames, interpolation="linear"):
    return kf.parse_sequence({"name": "t", "interpolation": interpolation,
                              "keyframes": list(frames)})


def frame(angles, duration=1.0, stance=None):
    d = {"duration": duration, "angles_deg": list(angles)}
    if stance:
        d["stance"] = stance
    return d


# --- files and validation -------------------------------------------------------------


@pytest.mark.parametrize("name", ["snake_to_biped", "biped_to_snake"])
def test_shipped_sequences_load_and_pass_their_checks(name):
    s = kf.load_sequence(name)
    start = np.radians(BIPED) if name == "biped_to_snake" else np.zeros(m.N_JOINTS)
    stance = "both_feet" if name == "biped_to_snake" else "lying"
    rep = kf.check_sequence(s, start=start, start_stance=stance)
    assert rep.samples > 100
    assert rep.min_margin > 0.02  # the standing part keeps 20 mm inside the feet
    assert rep.worst_torque_ratio < 0.5


def test_snake_to_biped_ends_standing_on_both_feet_as_the_paper_says():
    s = kf.load_sequence("snake_to_biped")
    first, last = s.keyframes[0], s.keyframes[-1]
    assert np.degrees(first.q())[[0, 6]] == pytest.approx([-90, -90])  # extreme motors 90
    assert np.degrees(first.q())[3] == pytest.approx(5)  # centre motor 5
    assert np.degrees(last.q())[[0, 6]] == pytest.approx([90, 90])  # extreme motors 90 at the end
    assert s.stances()[-1] == "both_feet"


def test_mapping_with_every_joint_equals_the_list():
    a = seq(frame(BIPED))
    b = kf.parse_sequence({"keyframes": [{"duration": 1.0, "angles_deg": {
        f"joint_{i}": v for i, v in enumerate(BIPED)}}]})
    c = kf.parse_sequence({"keyframes": [{"duration": 1.0, "angles_deg": {
        f"snake_a_joint_{i}": v for i, v in enumerate(BIPED)}}]})
    assert np.allclose(a.keyframes[0].q(), b.keyframes[0].q())
    assert np.allclose(a.keyframes[0].q(), c.keyframes[0].q())
    assert a.keyframes[0].q() == pytest.approx(np.radians(BIPED))


def test_per_snake_angles():
    s = kf.parse_sequence({"keyframes": [{"duration": 1.0, "angles_deg": {
        "snake_a": BIPED, "snake_b": [0] * 7}}]})
    assert s.snakes == ("snake_a", "snake_b")
    assert s.keyframes[0].q("snake_a") == pytest.approx(np.radians(BIPED))
    assert s.keyframes[0].q("snake_b") == pytest.approx(np.zeros(7))


@pytest.mark.parametrize("kfr, match", [
    ({"duration": 1.0, "angles_deg": {"joint_0": 0, "joint_9": 1}},
     r"unknown joints \['joint_9'\]"),
    ({"duration": 1.0, "angles_deg": {"joint_0": 0, "joint_1": 0}}, r"missing values for"),
    ({"duration": 1.0, "angles_deg": [0, 0, 0]}, r"3 angles, need 7"),
    ({"duration": 1.0, "angles_deg": [0, 0, None, 0, 0, 0, 0]}, r"joint_2 has no value"),
    ({"duration": 1.0, "angles_deg": [0, 0, "x", 0, 0, 0, 0]}, r"joint_2 = 'x' is not a number"),
    ({"duration": 0.0, "angles_deg": [0] * 7}, r"duration must be > 0"),
    ({"duration": -1, "angles_deg": [0] * 7}, r"duration must be > 0"),
    ({"angles_deg": [0] * 7}, r"missing duration"),
    ({"duration": 1.0}, r"missing angles_deg"),
    ({"duration": 1.0, "stance": "tripod", "angles_deg": [0] * 7}, r"unknown stance 'tripod'"),
    ({"duration": 1.0, "angles_deg": [0] * 7, "speed": 2}, r"unknown keys \['speed'\]"),
])
def test_invalid_keyframes_are_refused_with_the_keyframe_and_reason(kfr, match):
    good = frame([0] * 7)
    with pytest.raises(kf.KeyframeError, match=r"keyframe 1: .*" + match):
        kf.parse_sequence({"name": "bad", "keyframes": [good, kfr]})


def test_invalid_sequences_are_refused():
    with pytest.raises(kf.KeyframeError, match="non-empty list"):
        kf.parse_sequence({"keyframes": []})
    with pytest.raises(kf.KeyframeError, match="unknown interpolation"):
        kf.parse_sequence({"interpolation": "cubic", "keyframes": [frame([0] * 7)]})
    with pytest.raises(kf.KeyframeError, match="cannot read"):
        kf.load_sequence("no_such_sequence")


# --- interpolation --------------------------------------------------------------------


def test_linear_interpolation_between_keyframes():
    s = seq(frame([0] * 7, 1.0), frame([10, 20, 0, 0, 0, 0, -30], 2.0))
    assert s.duration == pytest.approx(3.0)
    mid = np.degrees(s.sample(2.0))  # halfway through the second segment
    assert mid == pytest.approx([5, 10, 0, 0, 0, 0, -15])
    assert np.degrees(s.sample(99.0)) == pytest.approx([10, 20, 0, 0, 0, 0, -30])
    # the motion into keyframe 0 starts from the given start pose
    start = np.radians([20] * 7)
    assert np.degrees(s.sample(0.5, start)) == pytest.approx([10] * 7)


@pytest.mark.parametrize("kind, peak", [("minimum_jerk", 1.875), ("smoothstep", 1.5)])
def test_smooth_profiles_start_and_end_at_rest(kind, peak):
    assert kf.profile(0.5, kind) == pytest.approx(0.5)
    h = 1e-4
    assert (kf.profile(h, kind) - kf.profile(0.0, kind)) / h == pytest.approx(0.0, abs=1e-3)
    assert (kf.profile(1.0, kind) - kf.profile(1 - h, kind)) / h == pytest.approx(0.0, abs=1e-3)
    rate = (kf.profile(0.5 + h, kind) - kf.profile(0.5 - h, kind)) / (2 * h)
    assert rate == pytest.approx(peak, rel=1e-3) and kf.PEAK_RATE[kind] == peak
    s = seq(frame([0] * 7), frame([40] + [0] * 6), interpolation=kind)
    assert math.degrees(s.sample(1.25)[0]) < 10.0  # slower than linear at the start


# --- base pose for a stance -----------------------------------------------------------


def test_lying_straight_rests_every_link_on_the_ground():
    pose = kf.base_for_stance(np.zeros(7), "lying")
    assert pose.contact_links == tuple(range(8))
    for f in m.link_frames(np.zeros(7), pose.base):
        assert f[2, 3] == pytest.approx(m.LINK_HEIGHT / 2)


@pytest.mark.parametrize("sign", [1, -1])
def test_biped_rests_flat_on_both_feet(sign):
    q = sign * np.radians(BIPED)
    pose = kf.base_for_stance(q, "both_feet", xy_yaw=(0.3, -0.2, 0.5))
    frames = m.link_frames(q, pose.base)
    assert pose.contact_links == (0, 7)
    for foot in (0, 7):  # both feet flat: face on z = 0, frame z axis vertical
        assert frames[foot][2, 3] == pytest.approx(m.LINK_HEIGHT / 2, abs=1e-9)
        assert abs(frames[foot][2, 2]) == pytest.approx(1.0, abs=1e-9)
    allpts = np.vstack(kf.support_corners(frames))
    assert allpts[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    # the contacts are centred on the requested point
    assert pose.contacts[:, :2].mean(axis=0) == pytest.approx([0.3, -0.2])
    # the body stands above its feet: joint 3 (link_4's frame) is the apex, 170 mm up
    assert frames[4][2, 3] == pytest.approx(0.02 + 0.075 + 0.15 * math.sin(math.radians(30)))
    assert frames[4][2, 3] == max(f[2, 3] for f in frames)
    s = st.evaluate(m.centre_of_mass(q, pose.base), pose.contacts)
    assert s.margin == pytest.approx(m.LINK_WIDTH / 2)  # planar pose: half the foot width


def test_one_foot_stance_puts_that_foot_flat_and_the_other_in_the_air():
    q = np.radians([90, 90, 0, 0, 0, 0, 0])  # foot A flat, shin up, body out horizontally
    pose = kf.base_for_stance(q, "foot_a")
    frames = m.link_frames(q, pose.base)
    assert pose.contact_links == (0,)
    assert frames[0][2, 3] == pytest.approx(m.LINK_HEIGHT / 2)
    assert frames[7][2, 3] > 0.05
    # with both feet down there is no one-foot rest
    with pytest.raises(ValueError, match="foot_a"):
        kf.base_for_stance(np.radians(BIPED), "foot_a")


def test_resolve_stance_prefers_one_foot_when_the_other_is_lifted():
    assert kf.resolve_stance(np.radians(BIPED), ("both_feet", "foot_a"))[0] == "both_feet"
    lifted = np.radians([90, 90, 0, 0, 0, 0, 0])
    assert kf.resolve_stance(lifted, ("both_feet", "foot_a"))[0] == "foot_a"
    assert kf.resolve_stance(np.radians(BIPED), ("lying", "foot_b")) == ("lying", None)


# --- static torques -------------------------------------------------------------------


def test_gravity_torque_of_a_horizontal_cantilever_by_hand():
    # foot A flat, link 1 vertical, links 2..7 straight out horizontally from joint 1:
    # joint 1 holds sum(m_i g x_i), x_i = horizontal distance of link i's CoM from joint 1.
    q = np.radians([90, 90, 0, 0, 0, 0, 0])
    masses = m.link_masses()
    xs = [m.NORMAL_LINK * (k + 0.5) for k in range(5)] + [5 * m.NORMAL_LINK + m.TERMINAL_LINK / 2]
    by_hand = 9.81 * sum(mi * x for mi, x in zip(masses[2:], xs))
    tau = kf.gravity_torques(q, "foot_a")
    assert abs(tau[1]) == pytest.approx(by_hand, rel=1e-9)
    # joint 0's axis is 75 mm below joint 1, on the same vertical: the same moment
    assert abs(tau[0]) == pytest.approx(by_hand, rel=1e-9)
    # the lateral joints' axes are horizontal here, along the body: no gravity moment
    assert tau[2] == pytest.approx(0.0, abs=1e-12) and tau[4] == pytest.approx(0.0, abs=1e-12)
    # 1.11 N m: the AX-12A at joint 1 holds it, at 74 % of its 1.5 N m stall torque
    assert abs(tau[1]) == pytest.approx(1.108, abs=1e-3)
    assert 0.7 < abs(tau[1]) / m.effort_limits()[1] < 0.8


def test_gravity_torques_are_small_in_the_biped_stance():
    tau = kf.gravity_torques(np.radians(BIPED), "both_feet")
    assert np.all(np.abs(tau) / m.effort_limits() < 0.2)
    assert np.all(kf.gravity_torques(np.zeros(7), "lying") == 0)


# --- refusals -------------------------------------------------------------------------


def test_refuses_a_keyframe_outside_the_joint_limits():
    s = seq(frame([0] * 7), frame([0, 0, 0, 115, 0, 0, 0]))
    with pytest.raises(kf.KeyframeCheckError, match=r"keyframe 1: joint_3 = 115.0 deg is outside") \
            as e:
        kf.check_sequence(s)
    assert e.value.index == 1


def test_refuses_a_segment_faster_than_the_servo():
    # 90 deg in 0.2 s = 450 deg/s; the AX-12A does 354 deg/s unloaded (80 %: 283)
    s = seq(frame([0] * 7), frame([0] * 7), frame([0, 0, 90, 0, 0, 0, 0], 0.2))
    with pytest.raises(kf.KeyframeCheckError, match=r"keyframe 2: joint_2 needs 450 deg/s") as e:
        kf.check_sequence(s)
    assert e.value.index == 2
    # minimum jerk needs 1.875 x the linear peak: 90 deg in 0.5 s is fine linear, not smoothed
    kf.check_sequence(seq(frame([0] * 7), frame([0, 0, 90, 0, 0, 0, 0], 0.5)))
    with pytest.raises(kf.KeyframeCheckError, match="keyframe 1: joint_2 needs 338 deg/s"):
        kf.check_sequence(seq(frame([0] * 7), frame([0, 0, 90, 0, 0, 0, 0], 0.5),
                              interpolation="minimum_jerk"))


def test_refuses_a_pose_whose_com_leaves_the_support_polygon():
    # standing on foot A with the body leaning out to 45 deg: the CoM is far off the foot
    s = seq(frame([90, 0, 0, 0, 0, 0, 0], stance="foot_a"),
            frame([45, 0, 0, 0, 0, 0, 0], 2.0, stance="foot_a"))
    msg = r"keyframe 1 .*static margin .* stance foot_a"
    with pytest.raises(kf.KeyframeCheckError, match=msg) as e:
        kf.check_sequence(s, check_torque=False)
    assert e.value.index == 1 and 0.0 < e.value.time < 3.0


def test_refuses_a_pose_the_servos_cannot_hold():
    s = seq(frame(BIPED, stance="both_feet"))
    with pytest.raises(kf.KeyframeCheckError, match=r"keyframe 0 .*: joint_1 must hold 0.20 N m"):
        kf.check_sequence(s, torque_fraction=0.01)


def test_refuses_a_standing_keyframe_that_cannot_stand():
    # "both_feet" lying straight: every link is on the ground, not only the feet
    s = seq(frame([0] * 7, stance="both_feet"))
    msg = r"keyframe 0 .*: stance both_feet: no ground plane"
    with pytest.raises(kf.KeyframeCheckError, match=msg):
        kf.check_sequence(s)


def test_report_figures():
    rep = kf.check_sequence(seq(frame(BIPED, stance="both_feet"), frame(BIPED, 1.0)))
    assert rep.min_margin == pytest.approx(m.LINK_WIDTH / 2)
    assert 0.0 < rep.worst_torque_ratio < 0.2
    assert rep.worst_speed_ratio == 0.0


def test_cycle_gait_repeats_a_sequence_and_differentiates_it():
    seq = kf.parse_sequence({"interpolation": "smoothstep", "keyframes": [
        {"duration": 1.0, "angles_deg": [10, 0, 0, 0, 0, 0, 0]},
        {"duration": 2.0, "angles_deg": [0, 0, 0, 20, 0, 0, 0]},
        {"duration": 1.0, "angles_deg": [0, 0, 0, 0, 0, 0, 0]}]})
    g = kf.CycleGait(seq)
    assert g.period() == 4.0
    assert np.allclose(g.start_pose(), 0.0)
    for tau in (0.0, 1.0, 3.0, 4.0, 8.0):  # keyframes, and the start pose every period
        want = {0.0: 0, 1.0: 10, 3.0: 0, 4.0: 0, 8.0: 0}[tau]
        assert np.degrees(g.angles(tau))[0] == pytest.approx(want, abs=1e-9)
    assert np.degrees(g.angles(2.0))[3] == pytest.approx(10.0)  # half way, smoothstep
    assert np.allclose(g.angles(5.5), g.angles(1.5))  # periodic
    h = 1e-6
    for tau in np.linspace(0.05, 3.95, 40):  # velocities are the derivative of the angles
        num = (g.angles(tau + h) - g.angles(tau - h)) / (2 * h)
        assert np.allclose(g.velocities(tau), num, atol=1e-5)
    peak = gait_motion.peak_velocities(g)
    assert peak[0] == pytest.approx(math.radians(10) * 1.5, rel=1e-3)  # smoothstep peak 1.5
    with pytest.raises(kf.KeyframeError, match="two keyframes"):
        kf.CycleGait(kf.parse_sequence({"keyframes": [{"duration": 1.0, "angles_deg": [0] * 7}]}))


def test_sampled_points_end_on_the_last_keyframe():
    seq = kf.load_sequence("snake_to_biped")
    times, pos = kf.sampled(seq, np.zeros(7), period=0.05)
    assert times[0] == pytest.approx(0.05) and times[-1] == pytest.approx(seq.duration)
    assert np.all(np.diff(times) > 0)
    assert np.allclose(pos[-1], seq.keyframes[-1].q())
    assert np.allclose(pos[19], seq.sample(1.0, np.zeros(7)))
