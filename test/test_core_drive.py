"""The snake drive in the core (no ROS, no world): steerable waves, their continuous
motion, the Twist-to-gait mapping on hand-made calibrations (hand-computed cases), the
committed calibration file, and the snake odometry."""

import math

import numpy as np
import pytest
import yaml

from requbis_ros.core import drive as dv
from requbis_ros.core import model as m
from requbis_ros.core import odometry as odo
from requbis_ros.core.gaits import load_gaits
from requbis_ros.core.steering import DriveMotion, WaveParams, lerp

D = math.radians
W = 5 * math.pi / 6
PERIOD = 2 * math.pi / W  # 2.4 s


# --- WaveParams ------------------------------------------------------------------------


def test_wave_angles_by_hand():
    p = WaveParams(ay=D(60), dy=D(120))
    q = p.angles(0.0)
    # joint n: 60 sin(n 120 deg): joint 1 sin 120, joint 3 sin 360, joint 5 sin 600 = sin 240
    assert np.degrees(q) == pytest.approx([0, 51.9615, 0, 0, 0, -51.9615, 0], abs=1e-3)
    q = WaveParams(ay=D(60), dy=D(120), bias=D(10), taper=0.5).angles(0.0)
    # taper: joint 1 x (1 - 0.5), joint 5 x (1 + 0.5); the bias on joints 2 and 4 only
    assert np.degrees(q) == pytest.approx([0, 25.9808, 10, 0, 10, -77.9423, 0], abs=1e-3)
    q = WaveParams(ay=D(60), dy=D(120), direction=-1.0).angles(0.0)
    assert math.degrees(q[1]) == pytest.approx(-51.9615, abs=1e-3)
    # lateral wave with a phase: joint 2 at sin(2 dx + phx) = sin(45 - 45) = 0, joint 4 at
    # sin(90 - 45) = sin 45; a quarter period on, sin(90 + 0) and sin(90 + 45)
    p = WaveParams(ax=D(12), dx=D(22.5), phx=D(-45))
    assert math.degrees(p.angles(0.0)[2]) == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(p.angles(0.0)[4]) == pytest.approx(12 * math.sin(D(45)), abs=1e-9)
    assert math.degrees(p.angles(PERIOD / 4)[2]) == pytest.approx(12.0, abs=1e-9)


def test_wave_is_the_paper_gait_without_additions():
    cfg = yaml.safe_load((dv.CONFIG.parent / "gaits.yaml").read_text())
    gaits = load_gaits(cfg["gait"]["ros__parameters"]["gaits"])
    rng = np.random.default_rng(3)
    for name, g in gaits.items():
        p = WaveParams.from_gait(g)
        for tau in rng.uniform(0, 10, 20):
            assert p.angles(tau) == pytest.approx(g.angles(tau), abs=1e-12), name


def test_wave_limits_and_lerp():
    p = WaveParams(ay=D(60), dy=D(120))
    # the AX-12A's 6.18 rad/s over the vertical joints' peak rate 60 deg x 5 pi / 6
    assert p.max_speed() == pytest.approx(m.velocity_limits()[1] / (D(60) * W), rel=1e-9)
    a, b = WaveParams(ay=D(60), bias=0.0), WaveParams(ay=D(40), bias=D(10), direction=-1.0)
    h = lerp(a, b, 0.5)
    assert (math.degrees(h.ay), math.degrees(h.bias), h.direction) == pytest.approx((50, 5, 0))
    with pytest.raises(ValueError, match="not finite"):
        WaveParams(bias=math.nan)
    assert WaveParams(ax=D(30), bias=D(20)).peak_angles()[2] == pytest.approx(D(50))


# --- DriveMotion -----------------------------------------------------------------------


def _continuous(mot, t, dv=0.05):
    """No jump at t: over 0.2 ms the positions move no more than the servos' speed allows
    and the velocities by less than dv."""
    a, va = mot.state(t - 1e-4)
    b, vb = mot.state(t + 1e-4)
    assert np.all(np.abs(b - a) <= 2e-4 * m.velocity_limits())
    assert np.abs(vb - va).max() < dv


def test_motion_starts_with_a_blend_then_plays_the_wave():
    p = WaveParams(ay=D(60), dy=D(120))
    mot = DriveMotion(p, 1.0, 10.0, np.zeros(m.N_JOINTS))
    assert mot.blending(10.0) and mot.t_start > 10.0
    assert mot.state(10.0)[0] == pytest.approx(np.zeros(m.N_JOINTS))
    tau0 = mot.tau(mot.t_start)
    t = mot.t_start + 0.7
    assert mot.tau(t) == pytest.approx(tau0 + 0.7)
    assert mot.state(t)[0] == pytest.approx(p.angles(tau0 + 0.7), abs=1e-12)
    _continuous(mot, mot.t_start)
    # the velocity is the wave's rate (d/dtau of the angles) at speed 1
    h = 1e-6
    rate = (p.angles(tau0 + 0.7 + h) - p.angles(tau0 + 0.7 - h)) / (2 * h)
    assert mot.state(t)[1] == pytest.approx(rate, abs=1e-5)


def test_command_ramps_in_within_a_cycle():
    p = WaveParams(ay=D(60), dy=D(120))
    mot = DriveMotion(p, 1.0, 0.0, p.angles(0.0), tau0=0.0)
    assert mot.t_start == pytest.approx(0.2)  # the shortest blend: already on the wave
    now = 5.0
    tau_now = mot.tau(now)
    assert tau_now == pytest.approx(4.8)
    q = WaveParams(ay=D(60), dy=D(120), bias=D(10), ax=D(12), dx=D(22.5), phx=D(-45))
    ramp = mot.command(q, 2.0, now)
    # one cycle of the new wave at the faster speed: 2.4 s / 2
    assert ramp == pytest.approx(PERIOD / 2)
    # the phase: the mean speed over a smoothstep ramp is the mean of the two
    assert mot.tau(now + ramp) == pytest.approx(tau_now + ramp * 1.5)
    assert mot.tau(now + ramp + 1.0) == pytest.approx(tau_now + ramp * 1.5 + 2.0)
    assert mot.params(now + ramp) == q
    assert mot.state(now + ramp + 0.3)[0] == pytest.approx(q.angles(mot.tau(now + ramp + 0.3)))
    for t in (now, now + ramp / 2, now + ramp):
        _continuous(mot, t)
    lo, hi = m.joint_limits()
    for t in np.linspace(now, now + ramp, 50):
        pos, vel = mot.state(t)
        assert np.all(np.abs(vel) <= m.velocity_limits() + 1e-6)
        assert np.all(pos >= lo) and np.all(pos <= hi)


def test_command_to_speed_zero_holds_the_pose():
    p = WaveParams(ay=D(60), dy=D(120))
    mot = DriveMotion(p, 1.0, 0.0, p.angles(0.0), tau0=0.0)
    ramp = mot.command(p, 0.0, 3.0)
    assert ramp == pytest.approx(PERIOD)
    tau_end = mot.tau(3.0 + ramp)
    assert tau_end == pytest.approx(mot.tau(3.0) + ramp * 0.5)
    a, b = mot.state(3.0 + ramp + 1.0), mot.state(3.0 + ramp + 5.0)
    assert a[0] == pytest.approx(b[0]) and np.abs(b[1]).max() < 1e-9
    assert mot.cycles(0.0, 100.0) == pytest.approx(tau_end / PERIOD)


def test_direction_reversal_blends_through_a_standing_wave():
    p = WaveParams(ay=D(60), dy=D(120))
    mot = DriveMotion(p, 1.0, 0.0, p.angles(0.0), tau0=0.0)
    ramp = mot.command(WaveParams(ay=D(60), dy=D(120), direction=-1.0), 1.0, 2.0)
    mid = mot.params(2.0 + ramp / 2)
    assert mid.direction == pytest.approx(0.0)
    for t in np.linspace(2.0, 2.0 + ramp, 9):
        _continuous(mot, t)


# --- the mapping on hand-made calibrations ------------------------------------------------


def _calibration() -> dv.Calibration:
    """crawl: 0.1 m a cycle forward whatever the speed, dyaw = 0.2 u rad a cycle; back
    -0.1 m and -0.1 u rad; roll: 0.15 m a cycle to the left (phi > 0), -0.15 to the right,
    not steered. One cycle lasts 2.4 s / speed."""
    def table(speeds, steers, dx, dy, dyaw):
        shape = (len(speeds), len(steers))
        u = np.broadcast_to(np.asarray(steers, float), shape)
        return {"dx_m": np.full(shape, dx).tolist(), "dy_m": np.full(shape, dy).tolist(),
                "dyaw_deg": np.degrees(dyaw * u).tolist(), "tipped": np.zeros(shape, bool).tolist()}

    crawl = dv.FAMILIES["crawl"]
    return dv.Calibration.from_mapping({"snake": {
        "crawl": {"axis": "linear.x", "wave": dv.wave_to_mapping(crawl.wave),
                  "steer": {"plus": dv.steer_to_mapping(crawl.steer[1]),
                            "minus": dv.steer_to_mapping(crawl.steer[-1])},
                  "speeds": [1.0, 2.0], "steers": [-1.0, 0.0, 1.0],
                  "tables": {"plus": table([1, 2], [-1, 0, 1], 0.1, 0.0, 0.2),
                             "minus": table([1, 2], [-1, 0, 1], -0.1, 0.0, -0.1)}},
        "roll": {"axis": "linear.y", "flip": "phi", "steerable": False,
                 "wave": dv.wave_to_mapping(dv.FAMILIES["roll"].wave),
                 "steer": {"plus": {}, "minus": {}}, "speeds": [1.0, 2.0], "steers": [0.0],
                 "tables": {"plus": table([1, 2], [0], 0.0, 0.15, 0.0),
                            "minus": table([1, 2], [0], 0.0, -0.15, 0.0)}}}})


@pytest.fixture(scope="module")
def drive():
    return dv.SnakeDrive(_calibration())


def test_forward_with_a_turn_by_hand(drive):
    # vx = 0.1 m x s / 2.4 s = 0.05 -> s = 1.2; curvature wz / vx = 1 rad/m = 0.2 u / 0.1
    # -> u = 0.5: bias 5 deg and a lateral wave of 6 deg
    plan = drive.plan(dv.Twist(0.05, 0.0, 0.05))
    assert (plan.gait, plan.sign) == ("crawl", 1)
    assert plan.speed == pytest.approx(1.2, abs=1e-9)
    assert plan.steer == pytest.approx(0.5, abs=1e-9)
    assert math.degrees(plan.params.bias) == pytest.approx(5.0)
    assert math.degrees(plan.params.ax) == pytest.approx(6.0)
    assert plan.params.direction == 1.0
    # the expected twist is the mean of the arc that ends at the cycle's pose
    assert plan.per_cycle == pytest.approx((0.1, 0.0, 0.1))
    assert plan.expected.wz == pytest.approx(0.05, rel=1e-9)
    assert plan.expected.vx == pytest.approx(0.05 * odo.se2_log((0.1, 0, 0.1))[0] / 0.1)
    # the arc's mean twist has a sideways part, half a cycle's chord angle: vy = -0.0025,
    # under the 10 % of vx at which the sideways slip is reported
    assert plan.expected.vy == pytest.approx(0.5 * odo.se2_log((0.1, 0, 0.1))[1])
    assert plan.expected.vy == pytest.approx(-0.0025, abs=1e-5)
    assert plan.limits == ()
    assert plan.cycles_per_second == pytest.approx(0.5)


def test_backward_turning_left_by_hand(drive):
    # back: dx -0.1, dyaw -0.1 u; wz / vx = -1 = -0.1 u / -0.1 -> u = -1
    plan = drive.plan(dv.Twist(-0.05, 0.0, 0.05))
    assert (plan.gait, plan.sign, plan.params.direction) == ("crawl", -1, -1.0)
    assert plan.steer == pytest.approx(-1.0)
    assert plan.speed == pytest.approx(1.2, abs=1e-9)
    assert plan.expected.wz == pytest.approx(0.05, rel=1e-9)
    # u = -1 backwards: minus the backward steer (bias 8 deg, lateral wave 6 deg)
    assert math.degrees(plan.params.bias) == pytest.approx(-8.0)


def test_saturation_is_reported_never_silent(drive):
    plan = drive.plan(dv.Twist(0.2, 0.0, 0.0))  # top speed 2: 0.1 m x 2 / 2.4 s
    assert plan.speed == pytest.approx(2.0)
    assert plan.expected.vx == pytest.approx(0.1 * 2 / 2.4)
    (lim,) = plan.limits
    assert lim.axis == "linear.x" and lim.requested == 0.2
    assert lim.applied == pytest.approx(0.0833333, rel=1e-5)
    assert "reach" in lim.reason
    plan = drive.plan(dv.Twist(0.05, 0.0, 1.0))  # curvature 20 rad/m, the crawl has 2
    assert plan.steer == pytest.approx(1.0)
    lims = {lm.axis: lm for lm in plan.limits}
    assert lims["angular.z"].applied == pytest.approx(plan.expected.wz)
    assert plan.expected.wz == pytest.approx(0.2 * 1.2 / 2.4, rel=1e-3)
    assert "full steering range" in lims["angular.z"].reason
    # however far past the reach (a review's 1e300 gave the slowest speed: rounding)
    for vx in (0.2, 1e6, 1e16, 1e300, -1e300):
        plan = drive.plan(dv.Twist(vx, 0.0, 0.0))
        assert plan.speed == pytest.approx(2.0), vx
        (lim,) = plan.limits
        assert lim.requested == vx and abs(lim.applied) == pytest.approx(0.1 * 2 / 2.4), vx


def test_turn_in_place_refused_and_stop(drive):
    plan = drive.plan(dv.Twist(0.0, 0.0, 0.3))
    assert plan.params is None and "cannot turn in place" in plan.refused
    plan = drive.plan(dv.Twist())
    assert plan.gait == "stop" and plan.speed == 0.0 and plan.refused == ""
    with pytest.raises(dv.DriveError, match="not a finite"):
        dv.Twist(math.inf, 0.0, 0.0)
    with pytest.raises(dv.DriveError):
        dv.Twist(0.0, math.nan, 0.0)


def test_sideways_is_the_roll_and_does_not_compose_with_forward(drive):
    plan = drive.plan(dv.Twist(0.0, -0.05, 0.0))
    # -0.15 m x s / 2.4 s = -0.05 -> s = 0.8, phi = -90 deg
    assert (plan.gait, plan.sign) == ("roll", -1)
    assert plan.speed == pytest.approx(0.8)
    assert math.degrees(plan.params.phi) == pytest.approx(-45.0 * 2)
    # both: 0.02 / 0.0833 = 24 % of the crawl's reach against 0.06 / 0.125 = 48 % of the roll's
    plan = drive.plan(dv.Twist(0.02, 0.06, 0.0))
    assert plan.gait == "roll"
    lims = {lm.axis: lm for lm in plan.limits}
    assert lims["linear.x"].applied == 0.0 and "do not compose" in lims["linear.x"].reason
    plan = drive.plan(dv.Twist(0.0, 0.05, 0.1))  # the roll is not steered
    assert plan.expected.wz == pytest.approx(0.0)
    assert {lm.axis for lm in plan.limits} == {"angular.z"}


def test_tipped_entries_narrow_the_steering():
    cal = _calibration()
    tb = cal.tables[("crawl", 1)]
    tb.tipped[:, 2] = True  # u = +1 tipped at some speed
    assert tb.valid_steer() == (-1.0, 0.0)
    d = dv.SnakeDrive(cal)
    plan = d.plan(dv.Twist(0.05, 0.0, 0.05))  # wants u = 0.5: only u <= 0 is allowed
    assert plan.steer == pytest.approx(0.0)
    (lim,) = [lm for lm in plan.limits if lm.axis == "angular.z"]
    assert "tipped over beyond u in [-1.00, +0.00]" in lim.reason


# --- the committed calibration --------------------------------------------------------


def test_committed_calibration_follows_rep103():
    cal = dv.Calibration.load()
    assert {"crawl", "roll", "undulation"} <= set(cal.families)
    for name, sign in cal.tables:
        tb = cal.tables[(name, sign)]
        assert tb.dx.shape == (len(tb.speeds), len(tb.steers))
    fwd, back = cal.tables[("crawl", 1)], cal.tables[("crawl", -1)]
    j0 = int(np.argmin(np.abs(fwd.steers)))
    assert np.all(fwd.dx[:, j0] > 0.05) and np.all(back.dx[:, j0] < -0.05)
    # a positive u turns the crawl counter-clockwise going forward (and clockwise going
    # back along the same arc), monotonically over the valid range
    for tb, s in ((fwd, 1), (back, -1)):
        lo, hi = tb.valid_steer()
        cols = (tb.steers >= lo) & (tb.steers <= hi)
        assert np.all(s * np.diff(tb.dyaw[:, cols], axis=1) > 0)
    roll = cal.tables[("roll", 1)], cal.tables[("roll", -1)]
    assert np.all(roll[0].dy > 0.1) and np.all(roll[1].dy < -0.1)
    d = dv.SnakeDrive(cal)
    plan = d.plan(dv.Twist(0.03, 0.0, math.radians(5)))
    assert plan.gait == "crawl" and plan.steer > 0
    assert plan.expected.vx == pytest.approx(0.03, rel=0.02)
    assert plan.expected.wz == pytest.approx(math.radians(5), rel=0.05)


# --- snake odometry -----------------------------------------------------------------------


def test_se2_exp_log_by_hand():
    # a quarter circle of radius 1: the twist (pi/2, 0, pi/2) ends at (1, 1, pi/2)
    assert odo.se2_exp((math.pi / 2, 0.0, math.pi / 2)) == pytest.approx([1, 1, math.pi / 2])
    assert odo.se2_log((1.0, 1.0, math.pi / 2)) == pytest.approx([math.pi / 2, 0, math.pi / 2])
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = rng.uniform([-1, -1, -3], [1, 1, 3])
        assert odo.se2_exp(odo.se2_log(pose)) == pytest.approx(pose)


def test_snake_odometry_integrates_cycles():
    o = odo.SnakeOdometry()
    for _ in range(6):
        o.advance(0.5, (0.1, 0.0, 0.0))
    assert o.pose == pytest.approx([0.3, 0.0, 0.0])
    # four quarter cycles of a quarter circle of radius 1 (one cycle: (1, 1, pi/2)):
    o = odo.SnakeOdometry((2.0, 0.0, math.pi / 2))
    for _ in range(4):
        o.advance(1.0, (1.0, 1.0, math.pi / 2))
    assert o.pose[:2] == pytest.approx([2.0, 0.0], abs=1e-9)
    assert o.pose[2] == pytest.approx(math.pi / 2 + 2 * math.pi)
    assert o.distance == pytest.approx(2 * math.pi)  # the circle's length
    # half a cycle of it lands on the arc (not on the chord's midpoint)
    o = odo.SnakeOdometry()
    o.advance(0.5, (1.0, 1.0, math.pi / 2))
    assert o.pose == pytest.approx([math.sin(math.pi / 4), 1 - math.cos(math.pi / 4),
                                    math.pi / 4])


def test_virtual_chassis():
    # lying straight: the chassis is the links' mass centre, heading along the body (+x)
    x, y, yaw = odo.snake_chassis(np.zeros(m.N_JOINTS))
    masses = np.array(m.link_masses())
    frames = m.link_frames(np.zeros(m.N_JOINTS))
    xs = np.array([(f @ np.append(m.link_com(i), 1.0))[0] for i, f in enumerate(frames)])
    assert x == pytest.approx(float(masses @ xs / masses.sum()))
    assert (y, yaw) == pytest.approx((0.0, 0.0), abs=1e-12)
    # points turned by 30 deg and moved: the chassis turns and moves with them
    pts = np.array([(f @ np.append(m.link_com(i), 1.0))[:3] for i, f in enumerate(frames)])
    c, s = math.cos(D(30)), math.sin(D(30))
    moved = pts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [1.0, 2.0, 0.0]
    cx, cy, cyaw = odo.chassis_of_points(moved)
    assert cyaw == pytest.approx(D(30))
    assert (cx, cy) == pytest.approx((1.0 + c * x, 2.0 + s * x))


@pytest.mark.parametrize("text", ["a: [", "", "- 1\n- 2\n", "snake: 3\n", "snake:\n  crawl: {}\n"])
def test_a_broken_calibration_file_is_a_value_error_naming_it(tmp_path, text):
    path = tmp_path / "drive.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=str(path)):
        dv.Calibration.load(path)
