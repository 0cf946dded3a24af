"""Trajectory validation and following (requbis_ros.core.trajectory); no ROS needed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from requbis_ros.core import model as m
from requbis_ros.core.trajectory import (
    Trajectory,
    TrajectoryError,
    TrajectoryFollower,
    message_arrays,
    parse_trajectory,
)

JOINTS = m.joint_names("snake_a")
LO, HI = m.joint_limits()
N = m.N_JOINTS


def parse(names, times, positions, velocities=None, start=0.0, **kw) -> Trajectory:
    return parse_trajectory(JOINTS, LO, HI, names, times, positions, velocities, start, **kw)


def j(*indices) -> list[str]:
    return [JOINTS[i] for i in indices]


# --- rejections ---------------------------------------------------------------------


@pytest.mark.parametrize("names, times, positions, velocities, start, reason", [
    ([], [1.0], [[]], None, 0.0, "no joint names"),
    (j(0), [], [], None, 0.0, "no points"),
    (["snake_b_joint_0"], [1.0], [[0.1]], None, 0.0, "unknown joint names"),
    (["elbow"], [1.0], [[0.1]], None, 0.0, "unknown joint names"),
    (j(2, 2), [1.0], [[0.1, 0.2]], None, 0.0, "duplicate joint names"),
    (j(1), [math.nan], [[0.1]], None, 0.0, "non-finite time_from_start"),
    (j(1), [0.5, math.inf], [[0.1], [0.2]], None, 0.0, "non-finite time_from_start"),
    (j(1), [-0.1], [[0.1]], None, 0.0, "negative time_from_start"),
    (j(1), [1.0, 1.0], [[0.1], [0.2]], None, 0.0, "does not increase at point 1"),
    (j(1), [1.0, 2.0, 1.5], [[0.1], [0.2], [0.3]], None, 0.0, "does not increase at point 2"),
    (j(1), [1.0], [[HI[1] + 0.01]], None, 0.0, "outside its limits"),
    (j(1, 4), [1.0, 2.0], [[0.0, 0.0], [0.0, LO[4] - 1e-6]], None, 0.0, "outside its limits"),
    (j(1), [1.0], [[math.nan]], None, 0.0, "non-finite position"),
    (j(1), [1.0], [[math.inf]], None, 0.0, "non-finite position"),
    (j(1, 2), [1.0], [[0.1]], None, 0.0, "1 positions for 2 joints"),
    (j(1), [1.0, 2.0], [[0.1]], None, 0.0, "positions: 1 rows for 2 points"),
    (j(1), [1.0], [[]], None, 0.0, "every point needs positions"),
    (j(1, 2), [1.0, 2.0], [[0.1, 0.1], [0.2]], None, 0.0, "point 1: 1 positions for 2 joints"),
    (j(1, 2), [1.0], [[0.1, 0.1]], [[0.0]], 0.0, "1 velocities for 2 joints"),
    (j(1), [1.0, 2.0], [[0.1], [0.2]], [[0.0], []], 0.0, "0 velocities for 1 joints"),
    (j(1), [1.0, 2.0], [[0.1], [0.2]], [[0.0]], 0.0, "velocities: 1 rows for 2 points"),
    (j(1), [1.0], [[0.1]], [[math.nan]], 0.0, "non-finite"),
    (j(1), [1.0], [[0.1]], None, math.nan, "non-finite start time"),
])
def test_rejections(names, times, positions, velocities, start, reason):
    with pytest.raises(TrajectoryError, match=reason):
        parse(names, times, positions, velocities, start)


def test_trajectory_error_is_a_value_error():
    assert issubclass(TrajectoryError, ValueError)


def test_accepts_limits_exactly_and_first_point_at_zero():
    tr = parse(j(0, 6), [0.0, 1.0], [[LO[0], HI[6]], [HI[0], LO[6]]], start=3.0)
    assert tr.joints == (0, 6)
    assert tr.end == pytest.approx(4.0)
    assert tr.velocities is None


def test_empty_velocity_rows_mean_positions_only():
    tr = parse(j(3), [1.0, 2.0], [[0.1], [0.2]], [[], []])
    assert tr.velocities is None


def test_joint_order_follows_the_message():
    tr = parse(j(5, 1), [1.0], [[0.5, -0.5]])
    assert tr.joints == (5, 1)
    f = TrajectoryFollower(np.zeros(N))
    f.set(tr)
    out = f.sample(1.0)
    assert out[5] == pytest.approx(0.5) and out[1] == pytest.approx(-0.5)


# --- interpolation ------------------------------------------------------------------


def test_linear_interpolation_from_the_held_setpoint():
    start = np.linspace(-0.3, 0.3, N)
    f = TrajectoryFollower(start)
    goal = np.full(N, 0.5)
    f.set(parse(JOINTS, [2.0], [goal.tolist()], start=10.0))
    assert f.sample(10.0) == pytest.approx(start)
    assert f.sample(11.0) == pytest.approx((start + goal) / 2)
    assert f.sample(11.5) == pytest.approx(start + 0.75 * (goal - start))
    assert f.sample(12.0) == pytest.approx(goal)
    assert f.sample(100.0) == pytest.approx(goal)  # holds the last point
    assert f.done(12.0) and not f.done(11.9)


def test_linear_interpolation_between_points():
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(2), [1.0, 3.0, 4.0], [[1.0], [-1.0], [0.0]], start=0.0))
    samples = {0.5: 0.5, 1.0: 1.0, 2.0: 0.0, 2.5: -0.5, 3.0: -1.0, 3.5: -0.5, 4.0: 0.0, 9.0: 0.0}
    for t, expected in samples.items():
        assert f.sample(t)[2] == pytest.approx(expected), t


def test_hermite_meets_positions_and_velocities():
    f = TrajectoryFollower(np.zeros(N))
    times = [1.0, 2.0, 3.5]
    pos = [[0.4], [0.9], [0.2]]
    vel = [[0.8], [0.0], [-0.3]]
    f.set(parse(j(4), times, pos, vel, start=0.0))
    h = 1e-6
    for t, p_expected, v_expected in zip(times, pos, vel):
        assert f.sample(t)[4] == pytest.approx(p_expected[0], abs=1e-12)
        if t < times[-1]:
            slope = (f.sample(t + h)[4] - f.sample(t - h)[4]) / (2 * h)
            assert slope == pytest.approx(v_expected[0], abs=1e-4)
    # the first segment starts at rest from the held setpoint
    assert (f.sample(h)[4] - f.sample(0.0)[4]) / h == pytest.approx(0.0, abs=1e-4)
    # smooth (continuous slope) at the inner point
    left = (f.sample(2.0)[4] - f.sample(2.0 - h)[4]) / h
    right = (f.sample(2.0 + h)[4] - f.sample(2.0)[4]) / h
    assert left == pytest.approx(right, abs=1e-3)
    assert f.sample(10.0)[4] == pytest.approx(0.2)


def test_hermite_differs_from_linear_inside_a_segment():
    lin, her = TrajectoryFollower(np.zeros(N)), TrajectoryFollower(np.zeros(N))
    lin.set(parse(j(1), [1.0], [[1.0]]))
    her.set(parse(j(1), [1.0], [[1.0]], [[0.0]]))
    assert lin.sample(0.25)[1] == pytest.approx(0.25)
    assert her.sample(0.25)[1] == pytest.approx(3 * 0.25**2 - 2 * 0.25**3)  # smoothstep


def test_hermite_can_overshoot_the_points():
    """Valid points, large velocities: the curve leaves the limits (the driver refuses it)."""
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(2), [0.2, 1.2], [[0.0], [0.0]], [[30.0], [0.0]]))
    peak = max(f.sample(t)[2] for t in np.linspace(0.2, 1.2, 101))
    assert peak > HI[2]


# --- replacement, partial trajectories, start times -----------------------------------


def test_partial_trajectory_holds_the_other_joints():
    hold = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])
    f = TrajectoryFollower(hold)
    f.set(parse(j(3), [1.0], [[1.0]]))
    for t in (0.0, 0.5, 1.0, 5.0):
        out = f.sample(t)
        others = [i for i in range(N) if i != 3]
        assert out[others] == pytest.approx(hold[others])
    assert f.sample(5.0)[3] == pytest.approx(1.0)


def test_new_trajectory_replaces_the_running_one_from_its_start():
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(1, 2), [2.0], [[1.0, -1.0]], start=0.0))
    assert f.sample(1.0)[[1, 2]] == pytest.approx([0.5, -0.5])
    # B names joint 2 and joint 5, starting at t = 1.5
    f.set(parse(j(2, 5), [1.0], [[0.5, 0.8]], start=1.5))
    assert f.sample(1.4)[[1, 2]] == pytest.approx([0.7, -0.7])  # A until B's start
    at_takeover = f.sample(1.5)
    assert at_takeover[[1, 2, 5]] == pytest.approx([0.75, -0.75, 0.0])
    out = f.sample(2.0)
    # joint 1 (named by A only) keeps its setpoint from the takeover; it no longer follows A
    assert out[1] == pytest.approx(0.75)
    # joint 2 goes from A's value at the takeover to B's point
    assert out[2] == pytest.approx(-0.75 + 0.5 * (0.5 + 0.75))
    assert out[5] == pytest.approx(0.4)
    assert f.sample(10.0)[[1, 2, 5]] == pytest.approx([0.75, 0.5, 0.8])


def test_future_start_waits_and_keeps_the_current_one_running():
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(0), [1.0], [[1.0]], start=0.0))
    assert f.sample(0.0)[0] == pytest.approx(0.0)  # A takes over at this sample
    f.set(parse(j(0), [1.0], [[-1.0]], start=5.0))
    assert f.sample(0.5)[0] == pytest.approx(0.5)
    assert f.sample(4.9)[0] == pytest.approx(1.0)
    assert not f.done(4.9)  # one still pending
    assert f.sample(5.0)[0] == pytest.approx(1.0)
    assert f.sample(5.5)[0] == pytest.approx(0.0)
    assert f.sample(6.0)[0] == pytest.approx(-1.0)
    assert f.done(6.0)


def test_future_start_from_rest():
    f = TrajectoryFollower(np.full(N, 0.2))
    f.set(parse(JOINTS, [1.0], [[0.0] * N], start=3.0))
    assert f.active is None
    assert f.sample(2.0) == pytest.approx(np.full(N, 0.2))
    assert f.active is None
    f.sample(3.0)
    assert f.active is not None
    assert f.sample(3.5) == pytest.approx(np.full(N, 0.1))


def test_a_later_message_replaces_a_pending_one():
    """One pending slot: a trajectory not yet sampled is replaced by the next one set."""
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(0), [1.0], [[1.0]], start=5.0))
    f.set(parse(j(0), [1.0], [[-1.0]], start=5.0))
    assert f.sample(7.0)[0] == pytest.approx(-1.0)


def test_start_in_the_past_takes_over_at_once():
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(0), [2.0], [[1.0]], start=-1.0))
    assert f.sample(0.0)[0] == pytest.approx(0.5)


def test_hold_drops_running_and_pending():
    f = TrajectoryFollower(np.zeros(N))
    f.set(parse(j(0), [1.0], [[1.0]], start=0.0))
    f.sample(0.5)
    f.set(parse(j(0), [1.0], [[-1.0]], start=9.0))
    here = f.sample(0.5)
    f.hold(here)
    assert f.active is None and f.done(0.5)
    assert f.sample(20.0) == pytest.approx(here)


def test_follower_copies_its_inputs():
    initial = np.zeros(N)
    f = TrajectoryFollower(initial)
    initial[:] = 1.0
    assert f.sample(0.0) == pytest.approx(np.zeros(N))
    out = f.sample(0.0)
    out[:] = 5.0
    assert f.sample(0.0) == pytest.approx(np.zeros(N))


def test_two_trajectories_between_samples_each_take_over_at_their_start():
    # A starts now, B in the future; both arrive before the follower is sampled again.
    f = TrajectoryFollower(np.zeros(len(JOINTS)))
    f.set(parse(j(0), [1.0], [[1.0]], start=0.0))
    f.set(parse(j(0), [1.0], [[-1.0]], start=0.5))
    assert f.sample(0.25)[0] == pytest.approx(0.25)  # A runs until B starts
    assert f.sample(0.5)[0] == pytest.approx(0.5)
    assert f.sample(1.0)[0] == pytest.approx(0.5 + 0.5 * (-1.0 - 0.5))  # B from A's 0.5
    assert f.sample(2.0)[0] == pytest.approx(-1.0)


def test_a_new_trajectory_drops_queued_ones_that_start_later():
    f = TrajectoryFollower(np.zeros(len(JOINTS)))
    f.set(parse(j(0), [1.0], [[1.0]], start=2.0))
    f.set(parse(j(0), [1.0], [[-1.0]], start=1.0))  # replaces the one queued for t = 2
    assert f.sample(1.5)[0] == pytest.approx(-0.5)
    assert f.sample(3.0)[0] == pytest.approx(-1.0)


# --- stamps judged against the driver's clock (issue 10, cases 1 and 9) ---------------

VMAX = m.velocity_limits()


def follower(q0=None) -> TrajectoryFollower:
    return TrajectoryFollower(np.zeros(N) if q0 is None else q0, VMAX, JOINTS)


def test_a_trajectory_that_ends_in_the_past_is_refused():
    """Case 1: a 4 s trajectory stamped 30 s ago (a standing biped fell from it)."""
    with pytest.raises(TrajectoryError, match=r"ends in the past: stamp 70\.000 s \+ 4\.000 s "
                                              r"ends 26\.000 s before the driver's clock"):
        parse(JOINTS, [4.0], [[0.0] * N], start=70.0, now=100.0)
    # JTC's rule: ending exactly now is not in the past
    tr = parse(JOINTS, [4.0], [[0.0] * N], start=96.0, now=100.0)
    assert tr.start == 100.0 and tr.times.tolist() == [0.0] and tr.late == 4.0


def test_far_future_and_wall_clock_stamps_are_refused():
    with pytest.raises(TrajectoryError, match=r"lies 20\.000 s ahead .* more than the 10 s"):
        parse(j(0), [1.0], [[0.1]], start=120.0, now=100.0)
    wall = 1.76e9  # a client without use_sim_time stamps with the wall clock
    with pytest.raises(TrajectoryError, match="wall-clock stamp sent to a driver on sim time"):
        parse(j(0), [1.0], [[0.1]], start=wall, now=100.0)
    with pytest.raises(TrajectoryError, match="sim-time stamp sent to a driver on the wall"):
        parse(j(0), [1.0], [[0.1]], start=100.0, now=wall)
    assert parse(j(0), [1.0], [[0.1]], start=109.0, now=100.0).start == 109.0
    assert parse(j(0), [1.0], [[0.1]], start=130.0, now=100.0, max_ahead=60.0).start == 130.0
    assert parse(j(0), [1.0], [[0.1]], start=1e12).start == 1e12  # no clock: not judged


def test_a_late_trajectory_skips_its_past_and_moves_from_the_present_setpoint():
    """Case 1: stamped 1.02 s ago, a ramp: the past points are dropped, the rest is played
    on its own times from the setpoint held now, with no step faster than the ramp's own
    (JTC would jump to where the ramp is at now)."""
    times = np.arange(1, 81) * 0.05  # 4 s, a point every 50 ms
    ramp = [[0.4 * t] for t in times]  # joint 1 at 0.4 rad/s
    f = follower()
    f.set(parse(j(1), [1.0], [[0.0]], start=0.0, now=0.0))  # holds 0 on joint 1
    f.sample(10.0)
    tr = parse(j(1), times.tolist(), ramp, start=8.98, now=10.0)
    assert tr.skipped == 20 and tr.late == pytest.approx(1.02)
    assert tr.start == 10.0 and len(tr.points_at) == 80  # takes over now, on its own times
    assert tr.points_at[0] == pytest.approx(9.03) and tr.points_at[-1] == pytest.approx(12.98)
    with pytest.raises(TrajectoryError, match=r"where it would be now lies 0\.408 rad from the "
                                              r"present setpoint: joining it within 0\.05 s "
                                              r"needs 8\.16 rad/s on snake_a_joint_1, more than "
                                              r"its limit 6\.18"):
        f.set(tr)  # 0.408 rad off its curve now: refused, nothing changed
    assert f.active.end == 1.0 and f.sample(10.01)[1] == 0.0
    # the same ramp, the setpoint where its own curve is now (a stream from the same sender)
    f.hold(np.array([0, 0.408, 0, 0, 0, 0, 0.0]))
    f.set(tr)
    prev, t = f.sample(10.0)[1], 10.0
    assert prev == pytest.approx(0.408)  # takes over from the present setpoint
    while t < 13.0:
        t += 0.01
        cur = f.sample(t)[1]
        assert abs(cur - prev) <= 0.4 * 0.01 + 1e-9  # never faster than the ramp
        prev = cur
    assert f.sample(14.0)[1] == pytest.approx(1.6)  # and ends where it ends


def test_a_stream_a_little_late_is_taken_however_soon_its_next_point_comes():
    """A gait node's stream, stamped with its clock, arrives a few ms to 0.3 s after its
    stamp; each message lies on the curve the driver plays. The move into a next point 8 ms
    away is fast by the ratio of those times, but the setpoint is on the curve: taken,
    every message, and the setpoint never moves faster than the curve (a judgement of the
    move into the next point refused every message of a rolling gait and stopped it)."""
    w, amp = 2.618, 1.0  # a joint at 1 rad amplitude, 2.6 rad/s peak: under its limit
    f = follower()
    rng = np.random.default_rng(3)
    t, prev = 0.0, 0.0
    for k in range(40):
        stamp = 0.1 * k
        times = np.arange(9) * 0.05  # 0.4 s of points every 50 ms, Hermite
        pos = [[amp * math.sin(w * (stamp + x))] for x in times]
        vel = [[amp * w * math.cos(w * (stamp + x))] for x in times]
        now = stamp + (float(rng.uniform(0.001, 0.3)) if k else 0.0)  # the first on time
        while t < now:
            cur = f.sample(t)[2]
            assert abs(cur - prev) <= amp * w * 0.01 + 1e-3  # at most the curve's speed
            prev, t = cur, t + 0.01
        f.set(parse(j(2), times.tolist(), pos, vel, start=stamp, now=t))
    assert f.sample(t)[2] == pytest.approx(amp * math.sin(w * t), abs=0.02)


def test_a_message_late_by_a_whole_point_joins_its_curve_at_that_point():
    """A keyframe stream's message stamped one point (0.05 s) before the driver's clock:
    its first point falls on now exactly. It is where the curve is now, not a move into a
    point 0 s away (which any rounding off the setpoint made an infinite speed: a
    fresh-clone run refused such a message and the transition failed)."""
    f = follower()
    f.hold(np.array([0, 0, 0, 0.3 + 1e-9, 0, 0, 0.0]))  # a hair off the curve
    tr = parse(j(3), [0.05, 0.1], [[0.3], [0.35]], start=9.95, now=10.0)
    assert tr.skipped == 1 and tr.joined[0] == 0.3
    f.set(tr)
    assert f.sample(10.05)[3] == pytest.approx(0.35)


def test_a_late_trajectory_far_from_its_curve_is_refused_by_the_hermite_curve():
    f = follower()  # joint 2 held at 0
    # Hermite 0 -> 0.2 over 0.5 s arriving at 6 rad/s: at 0.1 s past point 0 it lies below 0
    tr = parse(j(2), [0.5, 1.0], [[0.0], [0.2]], [[0.0], [6.0]], start=9.4, now=10.0)
    assert tr.skipped == 1 and tr.start == 10.0 and tr.points_at.tolist() == [9.9, 10.4]
    assert tr.joined[0] == pytest.approx(0.104 * 0.2 - 0.032 * 0.5 * 6.0)
    f.set(tr)  # 0.075 rad from the setpoint: joined in 0.05 s at 1.5 rad/s
    tr = parse(j(2), [0.5, 1.0], [[1.5], [1.8]], start=9.4, now=10.0)
    with pytest.raises(TrajectoryError, match="lies 1.56 rad .* on snake_a_joint_2"):
        f.set(tr)


def test_the_catch_up_is_judged_from_the_setpoint_a_queued_trajectory_leaves():
    f = follower()
    f.set(parse(j(0), [0.1], [[1.0]], start=5.0, now=4.0))  # queued: joint 0 at 1 by 5.1
    late = parse(j(0), [0.1, 2.0], [[0.0], [1.0]], start=4.5, now=6.0)
    f.set(late)  # its curve at 6.0 (0.74) lies 0.26 rad from 1.0 (the queued one's end)
    assert f.sample(6.0)[0] == pytest.approx(1.4 / 1.9)  # sampled on its own curve
    f2 = follower()
    f2.set(parse(j(0), [0.1], [[1.0]], start=5.0, now=4.0))
    with pytest.raises(TrajectoryError, match="snake_a_joint_0"):
        f2.set(parse(j(0), [0.1, 1.52], [[0.0], [0.0]], start=4.5, now=6.0))


def test_sizes_are_refused_first_and_echoed_bounded():
    """Cases 2 and 9: 30 000 repeated names and 10^6 points are refused by their count,
    before any per-item work; a 1 MB name is named in a few dozen characters."""
    with pytest.raises(TrajectoryError, match="30000 joint names, more than this driver's 7"):
        parse([JOINTS[0]] * 30_000, [1.0], [[0.0] * 30_000])
    with pytest.raises(TrajectoryError, match="1000000 points, more than the 10000"):
        parse(j(0), [0.0] * 1_000_000, [[0.0]] * 1_000_000)
    huge = "x" * 1_000_000
    with pytest.raises(TrajectoryError) as e:
        parse([huge], [1.0], [[0.0]])
    assert "(1000000 characters)" in str(e.value) and len(str(e.value)) < 400
    many = [f"bogus_{i}" for i in range(7)]
    with pytest.raises(TrajectoryError) as e:
        parse(many, [1.0], [[0.0] * 7])
    assert "3 more" in str(e.value)
    with pytest.raises(TrajectoryError, match=r"point 0: 1000000 positions for 1 joints"):
        parse(j(0), [1.0], [[0.0] * 1_000_000])


def test_message_arrays_refuses_too_many_points_before_reading_them():
    class Points:
        def __len__(self):
            return 10_001

        def __iter__(self):
            raise AssertionError("converted before the size check")

    with pytest.raises(TrajectoryError, match="10001 points"):
        message_arrays(JOINTS, Points())

    class D:
        sec, nanosec = 1, 500_000_000

    class P:
        time_from_start, positions, velocities, accelerations, effort = \
            D(), [0.1] * N, [], [], []

    names, times, pos, vel = message_arrays(JOINTS, [P()])
    tr = parse(names, times, pos, vel, start=0.0)
    assert tr.times.tolist() == [1.5] and tr.velocities is None


def test_efforts_and_bad_accelerations_are_refused():
    """A review: a point's efforts and accelerations were never looked at. Efforts are
    refused (the servos take positions; JTC refuses them too), accelerations are one
    finite number per joint or none (and not followed)."""
    class D:
        sec, nanosec = 1, 0

    def point(acc=(), eff=()):
        p = type("P", (), {})()
        p.time_from_start, p.positions, p.velocities = D(), [0.1] * N, []
        p.accelerations, p.effort = list(acc), list(eff)
        return p

    with pytest.raises(TrajectoryError, match="point 1 has efforts"):
        message_arrays(JOINTS, [point(), point(eff=[0.5] * N)])
    for acc in ([0.0] * (N - 1), [0.0] * (N - 1) + [math.nan], [math.inf] * N):
        with pytest.raises(TrajectoryError, match=f"point 0: accelerations must be {N} "):
            message_arrays(JOINTS, [point(acc=acc)])
    names, times, pos, vel = message_arrays(JOINTS, [point(acc=[1.0] * N)])
    assert times == [1.0]


def test_a_stream_plays_the_same_setpoints_whichever_message_plays_them():
    """Two messages of one stream, stamped at two points of its grid (as the gait node
    sends them), share their points to the last bit; a driver that took the second (late,
    at any moment) samples exactly what one that kept the first does. (Summed in seconds,
    the shared points' times differed in the last bits, and so did the setpoints.)"""
    step = 50_000_000  # ns

    def message(first_ns, now):
        offsets = [k * step for k in range(21)]
        at = [(first_ns + o) * 1e-9 for o in offsets]
        pos = [[0.8 * math.sin(2.618 * t + 0.3 * j) for j in range(N)] for t in at]
        vel = [[0.8 * 2.618 * math.cos(2.618 * t + 0.3 * j) for j in range(N)] for t in at]
        stamp = first_ns // 10**9 + (first_ns % 10**9) * 1e-9  # as the driver reads it
        return parse(JOINTS, [o * 1e-9 for o in offsets], pos, vel, start=stamp, now=now)

    ticks = [4_350_000_000 + k * 8_333_333 for k in range(60)]  # 120 Hz from 4.35 s
    one = follower()
    one.hold(message(4_350_000_000, 4.35).positions[0])
    one.set(message(4_350_000_000, 4.35))
    for arrival in (4.41, 4.47, 4.6):  # the second, stamped a grid point later, arrives late
        two = follower()
        two.hold(message(4_350_000_000, 4.35).positions[0])
        two.set(message(4_350_000_000, 4.35))
        for ns in ticks:
            t = ns * 1e-9
            if two.active is not None and t >= arrival and two.active.start < arrival:
                two.set(message(4_400_000_000, t))
            assert np.array_equal(one.sample(t), two.sample(t)), (arrival, t)


def test_points_and_segments_faster_than_the_joints_are_refused():
    """Speeds are judged by set() (the parse knows no limits), within SPEED_TOLERANCE."""
    vmax = m.velocity_limits()
    f = follower()
    # the review's whip: one pose, velocities 8x the servos' speed
    whip = parse(j(*range(N)), [0.5, 1.0], [[0.0] * N] * 2, [[50.0] * N] * 2, start=1.0)
    with pytest.raises(TrajectoryError, match=r"a point's velocity \(point 0\) needs 50 rad/s"):
        f.set(whip)
    # a Hermite whose point velocities are within the limits but whose peak is not
    v = float(vmax[2])
    hump = parse(j(2), [0.5, 0.6], [[0.0], [1.0]], [[v], [v]], start=1.0)
    with pytest.raises(TrajectoryError, match=r"between two points \(point 0 to 1\) .* on "
                                             r"snake_a_joint_2"):
        f.set(hump)
    # linear: the mean speed of a segment
    quick = parse(j(3), [0.5, 0.55], [[0.0], [0.4]], start=1.0)  # 8 rad/s
    with pytest.raises(TrajectoryError, match=r"needs 8 rad/s on snake_a_joint_3"):
        f.set(quick)
    assert f.active is None and f.sample(2.0).tolist() == [0.0] * N  # nothing changed
    # at the limit (and within the tolerance) it is taken
    at_limit = parse(j(3), [0.5, 0.6], [[0.0], [0.1 * float(vmax[3]) * 1.04]], start=1.0)
    f.set(at_limit)
    assert f.sample(1.6)[3] == pytest.approx(0.1 * float(vmax[3]) * 1.04)


def test_a_first_point_far_from_the_joints_at_once_is_refused():
    """A review: a trajectory stamped 0 whose first point at 0 s lay far from the joints
    was taken, and the joints jumped there at the servos' full speed. Judged from where
    the joints are (a hold of the measured pose starts there, whatever the setpoint)."""
    vmax = m.velocity_limits()
    f = TrajectoryFollower(np.zeros(N), vmax, JOINTS)
    here = np.full(N, 0.3)  # measured: the joints lag their setpoint 0
    jump = parse(JOINTS, [0.0], [[1.0] * N], start=10.0, now=10.0)
    with pytest.raises(TrajectoryError, match=r"its first point, 0.000 s after its start, "
                                              r"lies 0.7 rad from where snake_a_joint_0 is"):
        f.set(jump, here, 10.0)
    assert f.sample(10.0).tolist() == [0.0] * N  # nothing changed
    hold = parse(JOINTS, [0.0], [here.tolist()], start=10.0, now=10.0)
    f.set(hold, here + 0.2, 10.0)  # a pose measured a little before: 0.2 / 0.05 s < vmax
    assert f.sample(10.0) == pytest.approx(here)
    f.set(parse(JOINTS, [1.0], [[1.0] * N], start=10.0, now=10.0), here, 10.0)  # 0.7 rad/s
    f.set(jump, np.full(N, np.nan), 10.0)  # where the joints are is not known: not judged
    # queued for later: judged from the nearer of the joints and the setpoint then (a
    # review: stamped 0.5 s ahead, 1.5 rad away at 0 s, it jumped)
    with pytest.raises(TrajectoryError, match="its first point"):
        f.set(parse(JOINTS, [0.0], [[-1.0] * N], start=12.0, now=10.0), here, 10.0)
    f.set(parse(JOINTS, [0.0], [[1.0] * N], start=12.0, now=10.0), here, 10.0)  # the
    # setpoint at 12 s: the 1 s move above has ended there
    f.set(parse(JOINTS, [0.0], [here.tolist()], start=13.0, now=10.0), here, 10.0)  # where
    # the joints are now, though the setpoint at 13 s is 1.0
