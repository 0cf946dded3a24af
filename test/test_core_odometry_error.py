"""What the odometry knows of its own error (no ROS, no world): the biped's slip correction
(odometry.BipedSlip, its drive.yaml entry) and the covariance's random walk
(odometry.OdometryCovariance, NoiseRates, Calibration.snake_noise)."""

import math

import numpy as np
import pytest

from requbis_ros.core import biped_drive as bd
from requbis_ros.core import drive as dv
from requbis_ros.core import keyframes as kf
from requbis_ros.core import odometry as odo
from requbis_ros.core.drive_agent import LeggedDriver

D = math.radians


# --- the slip's application, by hand ---------------------------------------------------


def test_apply_slip_scales_the_raw_motion_in_the_corrected_frame():
    slip = odo.BipedSlip(yaw=1.2, translation=0.5)
    # raw: 10 mm forward and 0.1 rad left; the corrected pose heads +y (pi/2), so its
    # 5 mm forward are +y, and it turns by 0.12
    out = odo.apply_slip((1.0, 2.0, math.pi / 2), (0.0, 0.0, 0.0), (0.01, 0.0, 0.1), slip)
    assert out == pytest.approx([1.0, 2.005, math.pi / 2 + 0.12])
    # the raw motion is taken in the raw pose's own frame: heading pi, 20 mm to -x is
    # 20 mm forward
    out = odo.apply_slip((0.0, 0.0, 0.0), (5.0, 5.0, math.pi), (4.98, 5.0, math.pi), slip)
    assert out == pytest.approx([0.01, 0.0, 0.0])
    # the heading turns the scaled displacement: 10 mm forward, 0.5 and 90 deg: 5 mm left
    out = odo.apply_slip((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.01, 0.0, 0.0),
                         odo.BipedSlip(translation=0.5, heading=math.pi / 2))
    assert out == pytest.approx([0.0, 0.005, 0.0], abs=1e-15)


def test_apply_slip_turns_by_the_unwrapped_yaw_and_adds_the_drift():
    slip = odo.BipedSlip(yaw=1.5)
    out = odo.apply_slip((0.0, 0.0, 0.0), (0.0, 0.0, 3.1), (0.0, 0.0, 3.2), slip)
    assert out[2] == pytest.approx(0.15)  # not -2pi + ...: the raw yaw is unwrapped
    drift = odo.BipedSlip(drift=0.01)  # rad per second of gait time
    out = odo.apply_slip((0.0, 0.0, 0.3), (1.0, 1.0, 0.0), (1.0, 1.0, 0.0), drift, gait_dt=2.0)
    assert out == pytest.approx([0.0, 0.0, 0.32])


@pytest.mark.parametrize("bad", [{"yaw": 0.0}, {"yaw": -1.0}, {"translation": math.nan},
                                 {"yaw": 6.0}, {"drift": 0.5}, {"yaw": True},
                                 {"heading": 2.0}])
def test_a_slip_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match="biped slip"):
        odo.BipedSlip(**bad)


def _turn_played(slip, gait_dt_per_tick=0.0):
    c0, seqs, motion, _ = bd.gait("turn", 1, False)
    o = odo.BipedOdometry(c0)
    (seq,) = seqs
    for t in np.arange(0.0, seq.duration + 1e-9, 0.05):
        q = seq.sample(float(t), c0, kf.DEFAULT_SNAKE)
        o.update(q, bd.stance_between(*odo.seq_stance(seq, float(t), "both_feet")), slip,
                 gait_dt_per_tick)
    return o, motion


def test_biped_odometry_applies_the_factors_to_a_played_turn():
    o, motion = _turn_played(None)
    assert o.pose == pytest.approx(o.raw)  # no slip: the kinematics' pose itself
    assert o.pose[2] == pytest.approx(motion[2])
    o2, _ = _turn_played(odo.BipedSlip(yaw=1.2, translation=1.0))
    assert o2.pose[2] == pytest.approx(1.2 * motion[2], abs=1e-9)  # 12 deg for the 10
    assert o2.raw == pytest.approx(o.raw)  # the raw odometry is the same
    # the same turns with the translation halved: every step's translation halved
    o3, _ = _turn_played(odo.BipedSlip(yaw=1.0, translation=0.5))
    assert o3.pose[:2] == pytest.approx(0.5 * o.pose[:2], abs=1e-12)
    assert o3.pose[2] == pytest.approx(o.pose[2])
    # a drift of 0.002 rad per gait second over 171 ticks of 0.05 s
    o4, _ = _turn_played(odo.BipedSlip(drift=0.002), 0.05)
    n = len(np.arange(0.0, bd.gait("turn", 1, False)[1][0].duration + 1e-9, 0.05))
    assert o4.pose[2] - o.pose[2] == pytest.approx(0.002 * 0.05 * n)


def test_legged_driver_gives_the_playing_cycle_its_slip():
    c0, seqs, motion, _ = bd.gait("turn", 1, False)
    (seq,) = seqs
    drv = LeggedDriver("biped", {"s": kf.DEFAULT_SNAKE}, {"s": c0})
    drv.command("turn", "drive_turn", seq, 1.0, 0.0, {"s": c0},
                slip=odo.BipedSlip(yaw=1.25, drift=0.001))
    m = drv.motion
    start = m.t0 + m.blend_time
    for t in np.arange(0.0, start + seq.duration + 1e-9, 0.05):
        tau = max(0.0, min(m.tau(t), seq.duration))
        drv.odometry(float(t), {"s": seq.sample(tau, c0, kf.DEFAULT_SNAKE)})
    # the factor on the cycle's turn and the drift over its gait time (the blend has none)
    assert drv.pose[2] == pytest.approx(1.25 * motion[2] + 0.001 * seq.duration, abs=2e-3)


# --- drive.yaml's biped section ---------------------------------------------------------


def _biped(**entry):
    e = {"speeds": [0.5, 1.0], "yaw": [1.1, 1.2], "translation": [0.5, 0.6],
         "heading_deg": [0.0, 20.0], "drift_deg_s": [0.0, -0.1]}
    e.update(entry)
    return {"snake": {}, "biped": {"gaits": {"turn": {"plus": e}}}}


def test_the_biped_slip_loads_and_interpolates_over_speed():
    cal = dv.Calibration.from_mapping(_biped())
    s = cal.biped_slip("turn", +1, 0.75)
    assert (s.yaw, s.translation, s.drift, s.heading) == pytest.approx(
        (1.15, 0.55, D(-0.05), D(10)))
    assert cal.biped_slip("turn", +1, 2.0).yaw == pytest.approx(1.2)  # the nearest outside
    assert cal.biped_slip("turn", +1, 0.1).yaw == pytest.approx(1.1)
    assert cal.biped_slip("turn", -1, 1.0) == odo.NO_SLIP  # not calibrated: uncorrected
    assert "biped" not in cal.meta


@pytest.mark.parametrize("entry, message", [
    ({"yaw": [1.1]}, r"biped\.gaits\.turn\.plus\.yaw: a list of 2 numbers"),
    ({"yaw": [1.1, "x"]}, r"biped\.gaits\.turn\.plus\.yaw: 'x' is not a finite number"),
    ({"translation": [0.5, -0.2]}, r"biped\.gaits\.turn\.plus: biped slip translation"),
    ({"speeds": [1.0, 0.5]}, r"biped\.gaits\.turn\.plus\.speeds: not increasing"),
    ({"drift_deg_s": None}, r"biped\.gaits\.turn\.plus\.drift_deg_s: a list of 2"),
])
def test_the_loader_refuses_a_malformed_biped_entry(entry, message):
    with pytest.raises(ValueError, match=message):
        dv.Calibration.from_mapping(_biped(**entry))


def test_the_loader_refuses_a_missing_field_an_unknown_gait_or_direction():
    data = _biped()
    del data["biped"]["gaits"]["turn"]["plus"]["yaw"]
    with pytest.raises(ValueError, match=r"biped\.gaits\.turn\.plus: no 'yaw'"):
        dv.Calibration.from_mapping(data)
    data = _biped()
    data["biped"]["gaits"]["hop"] = data["biped"]["gaits"]["turn"]
    with pytest.raises(ValueError, match=r"biped\.gaits\.hop: not a biped gait"):
        dv.Calibration.from_mapping(data)
    data = _biped()
    data["biped"]["gaits"]["turn"]["left"] = data["biped"]["gaits"]["turn"]["plus"]
    with pytest.raises(ValueError, match=r"biped\.gaits\.turn: expected 'plus'"):
        dv.Calibration.from_mapping(data)


def test_the_shipped_calibration_has_every_biped_gait():
    cal = dv.Calibration.load()
    for gait, sign in (("turn", 1), ("turn", -1), ("twist_walk", 1), ("twist_walk", -1),
                       ("sidestep", 1)):
        assert (gait, sign) in cal.biped
    assert cal.biped_slip("turn", 1).yaw > 1.0  # the world turns more than the kinematics


# --- the covariance ---------------------------------------------------------------------


def test_covariance_grows_with_distance_and_angle_by_hand():
    rates = odo.NoiseRates(xy_per_m=1e-4, xy_per_rad=2e-5, yaw_per_m=3e-4, yaw_per_rad=1e-3)
    c = odo.OdometryCovariance()
    p0 = c.pose()
    assert len(p0) == 36 and 0.0 < p0[0] == p0[7] < 1e-9  # nothing moved: not exactly 0
    assert p0[14] == p0[21] == p0[28] == odo.UNOBSERVED
    c.add((0.0, 0.0, 0.0), (3.0, 4.0, 0.0), rates)  # 5 m
    c.add((3.0, 4.0, 0.0), (3.0, 4.0, math.pi / 2), rates)  # a quarter turn in place
    c.add((3.0, 4.0, math.pi / 2), (3.0, 3.0, math.pi / 2), rates)  # 1 m backwards
    assert c.distance == pytest.approx(6.0) and c.angle == pytest.approx(math.pi / 2)
    p = c.pose()
    assert p[0] == p[7] == pytest.approx(6 * 1e-4 + math.pi / 2 * 2e-5)
    assert p[35] == pytest.approx(6 * 3e-4 + math.pi / 2 * 1e-3)
    assert p[14] == p[21] == p[28] == odo.UNOBSERVED
    assert sum(v for i, v in enumerate(p) if i % 7) == 0.0  # diagonal
    # the twist of the last step (1 m in 0.5 s): its variance and two encoder readings' / dt^2
    exy, eyaw = odo.ENCODER_POSE_VAR
    t = c.twist(0.5)
    assert t[0] == t[7] == pytest.approx((1e-4 + 2 * exy) / 0.25)
    assert t[35] == pytest.approx((3e-4 + 2 * eyaw) / 0.25)
    assert t[14] == t[21] == t[28] == odo.UNOBSERVED
    assert c.twist(0.0)[0] == odo.UNOBSERVED  # no interval: no velocity measured
    assert odo.OdometryCovariance().twist(0.0)[0] == odo.UNOBSERVED


def test_a_twist_at_rest_is_known_to_the_encoders_step():
    """Not exactly: a pose read through the encoders is off by up to half a step."""
    from requbis_ros.backends.dxl_protocol import AX12A

    assert odo.ENCODER_STEP == pytest.approx(
        math.radians(AX12A.position_range_deg) / AX12A.position_resolution)
    t = odo.OdometryCovariance().twist(0.1)  # the odometry's 10 Hz
    sd_v, sd_w = math.sqrt(t[0]), math.sqrt(t[35])
    assert 0.003 < sd_v < 0.01 and t[7] == t[0]  # m/s: 0.34 m x 0.29 deg, twice, in 0.1 s
    assert math.radians(0.5) < sd_w < math.radians(2.0)  # rad/s


def test_covariance_rates_may_change_between_steps():
    c = odo.OdometryCovariance()
    c.add((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), odo.NoiseRates(xy_per_m=1e-4))
    c.add((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), odo.NoiseRates(xy_per_m=1e-2))
    assert c.pose()[0] == pytest.approx(1e-4 + 1e-2)


def test_noise_rates_refuse_negative_or_nan():
    with pytest.raises(ValueError, match="xy_per_m"):
        odo.NoiseRates(xy_per_m=-1.0)
    with pytest.raises(ValueError, match="yaw_per_rad"):
        odo.NoiseRates(yaw_per_rad=math.nan)


def test_snake_noise_is_the_calibration_spread_per_metre():
    # two cells: 50 mm a cycle with a spread of 1 mm, and one that tipped (not counted)
    tb = dv.Table(np.array([1.0]), np.array([0.0, 1.0]), np.array([[0.03, 0.04]]),
                  np.array([[0.04, 0.03]]), np.zeros((1, 2)), np.array([[False, True]]))
    cal = dv.Calibration(tables={("x", 1): tb}, spread={("x", 1): np.array([[0.001, 0.5]])})
    n = cal.snake_noise(("x",))
    assert n.xy_per_m == pytest.approx(0.001 ** 2 / 2 / 0.05)  # half on each axis
    assert n.yaw_per_m == pytest.approx(dv.SNAKE_YAW_PER_M) and "spread" in n.source
    with pytest.raises(ValueError, match="no spread_m"):
        cal.snake_noise(("y",))
    # the shipped calibration: the worst of the families the drive uses
    shipped = dv.Calibration.load().snake_noise(("crawl", "roll"))
    assert 1e-6 < shipped.xy_per_m < 1e-3 and "roll" in shipped.source
