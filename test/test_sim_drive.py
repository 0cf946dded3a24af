"""The drive in DIRECT PyBullet worlds (no ROS), judged by ground truth: each mode moves
the way linear.x / linear.y say and turns the way angular.z says (REP 103: positive is
counter-clockwise seen from above), and its odometry follows. Short runs (a few gait
cycles or one stride each); the longer measurements are in requbis_ros.bench_drive."""

import math

import pybullet as p
import pytest

from requbis_ros.core import drive as dv
from requbis_ros.core import odometry as odo
from requbis_sim import snake_runner as sr

D = math.radians


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    try:
        yield c
    finally:
        p.disconnect(c)


@pytest.fixture(scope="module")
def snake_drive():
    return dv.SnakeDrive()


def _course(client, drive, twist, seconds):
    c = sr.drive_course(client, drive, [(seconds, twist)])
    plan = c.plans[0][2]
    assert not plan.refused, plan.refused
    return c, plan


@pytest.mark.parametrize("vx, wz", [(0.03, D(6)), (-0.03, D(-3))])
def test_snake_crawl_moves_and_turns_as_commanded(client, snake_drive, vx, wz):
    c, plan = _course(client, snake_drive, dv.Twist(vx, 0.0, wz), 10.0)
    assert plan.limits == () or all(lm.axis == "linear.y" for lm in plan.limits)
    # after the start blend and the first cycle, over whole cycles
    t0 = c.times[-1] - 2 / plan.cycles_per_second
    d = c.between(t0, c.times[-1])
    dt = c.times[-1] - t0
    v, w = odo.se2_log(d)[0] / dt, d[2] / dt
    assert math.copysign(1, v) == math.copysign(1, vx) and math.copysign(1, w) == \
        math.copysign(1, wz), (v, w)
    assert v / vx == pytest.approx(1.0, abs=0.2)
    assert w / wz == pytest.approx(1.0, abs=0.25)
    assert max(c.tilts) < D(60), "the snake stays upright"
    err, yaw_err = c.final_error()
    assert err < 0.25 * c.distance() + 0.01
    assert abs(math.degrees(yaw_err)) < 10


def test_snake_roll_moves_sideways_left(client, snake_drive):
    c, plan = _course(client, snake_drive, dv.Twist(0.0, 0.04, 0.0), 8.0)
    assert plan.gait == "roll"
    d = c.between(c.times[0], c.times[-1])
    assert d[1] > 0.15 and abs(d[1]) > 3 * abs(d[0]), d
    err, _ = c.final_error()
    assert err < 0.25 * c.distance() + 0.01


def test_quadruped_arc_stride_goes_forward_and_left(client):
    from requbis_ros.core import quad_drive as qdr
    from requbis_ros.core import quad_turn as qt
    from requbis_sim import drive_world as dw

    plan = qdr.QuadDrive().plan(dv.Twist(0.004, 0.0, D(0.5)))
    assert plan.motion[0] > 0.05 and plan.motion[2] > D(5), plan.motion
    seq, rep = qt.turn_cycle(plan.motion, check=False, order=plan.order)
    w = dw.quadruped_ready(client)
    r = dw.play_quad(w, [seq])
    assert not r.fell, r.fall_reason
    d = odo.relative(r.truth[0], r.truth[-1])
    assert d[0] == pytest.approx(plan.motion[0], rel=0.2)
    assert d[2] == pytest.approx(plan.motion[2], rel=0.2)  # counter-clockwise, as wz > 0
    err, yaw_err = r.final_error()
    assert err < 0.1 * math.hypot(d[0], d[1]), (err, d)  # the leg odometry, posts rolling
    assert abs(yaw_err) < D(2)


def test_biped_turns_counter_clockwise_for_positive_wz(client):
    from requbis_ros.core import biped_drive as bd
    from requbis_sim import drive_world as dw

    plan = bd.BipedDrive(check=False).plan(dv.Twist(0.0, 0.0, 0.02))
    assert plan.gait == "turn"
    c0 = bd.gait("turn", 1, False)[0]
    w = dw.biped_ready(client)
    r = dw.play_biped(w, plan.sequences, c0)
    assert not r.fell, r.fall_reason
    d = odo.relative(r.truth[0], r.truth[-1])
    # the model turns 10 deg a cycle; the world 11.5-12.4 (friction 0.3-0.8: docs/drive.md)
    assert 8.0 < math.degrees(d[2]) < 14.0, d
    assert math.hypot(d[0], d[1]) < 0.015
    err, yaw_err = r.final_error()
    assert err < 0.01 and abs(math.degrees(yaw_err)) < 4.0
