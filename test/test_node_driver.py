"""The driver node against the sim node, both as real processes (see rosproc).

One sim (real time, lockstep) and the snake_a driver (root namespace, ``-p
snake:=snake_a``, ``use_sim_time``) serve the whole module; the tests talk to them over
ROS only, from an rclpy context of their own in this process. The tests that kill, stop
or restart a sim run their own on another ROS domain (a second sim on one domain is
refused).
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from builtin_interfaces.msg import Duration, Time  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from requbis_ros import node_glue  # noqa: E402
from requbis_ros.core import model as m  # noqa: E402

SNAKE = "snake_a"
NAMES = m.joint_names(SNAKE)
LO, HI = m.joint_limits()
START = 60.0  # s for a process to come up on a loaded 2-core machine
# as bringup starts it: the clock holds at 0 until the driver takes part (a restarted sim's
# clock then surely goes back, which is how the driver knows; a sim left to run free before
# the driver's first read of it can pass the old one's time: the restart went unseen once)
SIM_WAITS = {"wait_for_drivers": [SNAKE]}
MOVE = 30.0  # s (wall) for a motion of about 1 s of sim time to finish
TOL = 0.03  # rad: reached the goal
STILL = 0.01  # rad: did not move
PERIOD = 1.0 / 120.0  # sim s: the control period (config/sim.yaml servo_rate)


def duration(t: float) -> Duration:
    sec = math.floor(t)
    return Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)))


def trajectory(names, points, stamp: float | None = None) -> JointTrajectory:
    """points: (time_from_start, positions[, velocities])."""
    msg = JointTrajectory(joint_names=list(names))
    if stamp is not None:
        sec = math.floor(stamp)
        msg.header.stamp = Time(sec=int(sec), nanosec=int(round((stamp - sec) * 1e9)))
    for pt in points:
        t, pos = pt[0], pt[1]
        vel = pt[2] if len(pt) > 2 else []
        msg.points.append(JointTrajectoryPoint(positions=[float(x) for x in pos],
                                               velocities=[float(x) for x in vel],
                                               time_from_start=duration(t)))
    return msg


def stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class System:
    def __init__(self, sim, driver, ros, logs, env):
        self.sim, self.driver, self.ros = sim, driver, ros
        self.logs, self.env = logs, env
        self.procs = [sim, driver]
        # deep: a loaded test process must not lose samples (120 Hz) while it is slow
        self.states = ros.subscribe(f"/{SNAKE}/joint_states", JointState, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.clock = ros.subscribe("/clock", Clock, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pub = ros.publisher(f"/{SNAKE}/joint_trajectory", JointTrajectory)

    def q(self) -> np.ndarray:
        return np.array(self.states.last.position)

    def sim_now(self) -> float:
        return stamp_s(self.clock.last.clock)

    def spin_until(self, predicate, timeout, message):
        return self.ros.spin_until(predicate, timeout, message, self.procs)

    def send(self, msg: JointTrajectory) -> int:
        """Publish; returns the driver's log offset from before, for wait_for_log."""
        offset = self.driver.log_offset()
        self.pub.publish(msg)
        return offset

    def wait_reached(self, goal, joints=None, tol=TOL, timeout=MOVE) -> np.ndarray:
        joints = list(range(m.N_JOINTS)) if joints is None else list(joints)
        goal = np.asarray(goal, dtype=float)

        def reached():
            return self.states.last is not None and np.all(
                np.abs(self.q()[joints] - goal) < tol)
        self.spin_until(reached, timeout, f"joints {joints} at {goal.round(3).tolist()} "
                        f"(now {self.q().round(3).tolist()})")
        return self.q()

    def window(self, sim_seconds: float, timeout: float = MOVE) -> list[JointState]:
        """Joint states over the next ``sim_seconds`` of sim time (by their stamps)."""
        first = self.states.count
        self.spin_until(lambda: self.states.count > first, timeout, "a joint state")
        t0 = stamp_s(self.states.since(first)[0].header.stamp)
        self.spin_until(lambda: stamp_s(self.states.last.header.stamp) >= t0 + sim_seconds,
                        timeout, f"{sim_seconds} s of joint states")
        return self.states.since(first)

    def wait_rest(self, joints=None, n: int = 10, timeout=MOVE, since: int = 0) -> None:
        """Until the last ``n`` joint states (after the first ``since``) show |v| < 0.02."""
        joints = list(range(m.N_JOINTS)) if joints is None else list(joints)

        def resting():
            last = self.states.since(since)[-n:]
            return len(last) == n and all(
                np.all(np.abs(np.array(s.velocity)[joints]) < 0.02) for s in last)
        self.spin_until(resting, timeout, f"joints {joints} to come to rest")

    def home(self) -> None:
        """All joints to 0, and wait until they are there and at rest."""
        self.send(trajectory(NAMES, [(0.5, [0.0] * m.N_JOINTS)]))
        self.wait_reached(np.zeros(m.N_JOINTS), tol=0.015)
        self.wait_rest()


def start_pair(logs, env, suffix: str, sim_params=None, driver_params=None):
    sim = rosproc.start_node("sim", label=f"sim{suffix}", log_dir=logs, env=env,
                             params={"real_time_factor": 1.0, **SIM_WAITS,
                                     **(sim_params or {})})
    driver = rosproc.start_node(
        "driver", label=f"driver_snake_a{suffix}", log_dir=logs, env=env,
        params={"snake": SNAKE, "use_sim_time": True, "connect_timeout": START,
                **(driver_params or {})})
    return sim, driver


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    env = rosproc.isolated_env()
    logs = tmp_path_factory.mktemp("node_driver")
    sim, driver = start_pair(logs, env, "")
    ros = rosproc.RosClient("test_node_driver")
    try:
        s = System(sim, driver, ros, logs, env)
        sim.wait_for_log("world up", START)
        driver.wait_for_log("holding", START)
        ros.wait_for_subscribers(s.pub, 1, START, s.procs)
        s.spin_until(lambda: s.states.count >= 5 and s.clock.count >= 5, START,
                     "joint states and /clock")
        yield s
    finally:
        ros.close()
        driver.stop()
        sim.stop()


# --- (a) a valid trajectory moves the joints -------------------------------------------


def test_topics_in_the_root_namespace(system):
    topics = system.ros.topic_names()
    assert f"/{SNAKE}/joint_states" in topics and f"/{SNAKE}/joint_trajectory" in topics
    last = system.states.last
    assert list(last.name) == NAMES
    assert len(last.position) == len(last.velocity) == len(last.effort) == m.N_JOINTS


def test_ground_truth_pose_of_the_centre_link(system):
    """Before anything moved the snake: where it was spawned."""
    truth = system.ros.subscribe(f"/{SNAKE}/ground_truth", PoseStamped)
    system.spin_until(lambda: truth.count >= 3, START, "ground truth")
    msg = truth.last
    assert msg.header.frame_id == "world"
    assert abs(stamp_s(msg.header.stamp) - system.sim_now()) < 1.0
    pos = msg.pose.position
    # snake_a lies along +x at y = -0.15; link_3's frame sits on joint 2, 0.075 m before x = 0
    assert pos.y == pytest.approx(-0.15, abs=0.03)
    assert pos.z == pytest.approx(m.LINK_HEIGHT / 2, abs=0.01)
    assert -0.2 < pos.x < 0.05
    q = msg.pose.orientation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, rel_tol=1e-6)


def test_valid_trajectory_moves_the_joints(system):
    system.home()
    goal = [0.0, 0.0, 0.5, 0.0, -0.5, -0.3, 0.0]
    system.send(trajectory(NAMES, [(0.4, [0, 0, 0.25, 0, -0.25, -0.15, 0]), (0.8, goal)]))
    system.wait_reached(goal)
    # and it stays there
    for msg in system.window(0.3):
        assert np.all(np.abs(np.array(msg.position) - goal) < TOL)


def test_hermite_trajectory_with_velocities(system):
    system.home()
    goal = [0.3, 0.0, 0.4, 0.0, -0.4, -0.2, 0.0]
    pts = [(0.5, [g / 2 for g in goal], [g for g in goal]), (1.0, goal, [0.0] * 7)]
    system.send(trajectory(NAMES, pts))
    system.wait_reached(goal)


def test_future_start_stamp_waits(system):
    system.home()
    q0 = system.q()[2]
    start = system.sim_now() + 1.0
    system.send(trajectory(NAMES[2:3], [(0.3, [0.6])], stamp=start))
    # nothing before the start ...
    before = [msg for msg in system.window(0.5) if stamp_s(msg.header.stamp) < start - 0.05]
    assert before and all(abs(msg.position[2] - q0) < STILL for msg in before)
    # ... then it goes
    system.wait_reached([0.6], joints=[2])


# --- (b) malformed trajectories are refused without motion ------------------------------

GOOD = [0.4] * 7
MALFORMED = {
    "no_joint_names": (trajectory([], [(1.0, [])]), "no joint names"),
    "no_points": (trajectory(NAMES, []), "no points"),
    "unknown_joint": (trajectory(NAMES[:6] + ["snake_b_joint_6"], [(1.0, GOOD)]),
                      "unknown joint names"),
    "duplicate_joint": (trajectory([NAMES[2], NAMES[2]], [(1.0, [0.4, 0.4])]),
                        "duplicate joint names"),
    "negative_time": (trajectory(NAMES, [(-0.5, GOOD)]), "negative time_from_start"),
    "non_increasing_time": (trajectory(NAMES, [(1.0, GOOD), (1.0, [0.5] * 7)]),
                            "does not increase"),
    "decreasing_time": (trajectory(NAMES, [(1.0, GOOD), (0.5, [0.5] * 7)]),
                        "does not increase"),
    "outside_limits": (trajectory(NAMES, [(1.0, [0.4] * 6 + [HI[6] + 0.05])]),
                       "outside its limits"),
    "short_positions_row": (trajectory(NAMES, [(1.0, GOOD[:5])]), "5 positions for 7 joints"),
    "long_positions_row": (trajectory(NAMES, [(0.5, GOOD), (1.0, [0.4] * 8)]),
                           "8 positions for 7 joints"),
    "no_positions": (trajectory(NAMES, [(1.0, [], [0.1] * 7)]), "every point needs positions"),
    "wrong_velocities_row": (trajectory(NAMES, [(1.0, GOOD, [0.0] * 3)]),
                             "3 velocities for 7 joints"),
    "nan_position": (trajectory(NAMES, [(1.0, [0.4] * 6 + [math.nan])]),
                     "non-finite position"),
    "inf_velocity": (trajectory(NAMES, [(1.0, GOOD, [0.0] * 6 + [math.inf])]), "non-finite"),
    # a review: a first point at 0 s far from the joints made them jump at full speed
    "jump_at_once": (trajectory(NAMES, [(0.0, GOOD)]), "its first point, 0.000 s after its "
                     "start, lies 0.4\\d* rad from where"),
    "efforts": (trajectory(NAMES, [(1.0, GOOD)]), "point 0 has efforts"),
}
MALFORMED["efforts"][0].points[0].effort = [0.1] * 7


def test_the_control_loop_runs_at_a_real_time_priority_or_says_why_not(system):
    """thread_priority 50 (the default): the paced sim's stepping loop (its main thread),
    the driver's control loop and the middleware's threads (Fast DDS's, named dds.*) of
    both at SCHED_FIFO 50, where the privilege allows; the driver's executor (its main
    thread) and its other spin threads at the normal scheduler, so that a burst of
    trajectories there delays nothing; otherwise the log says it was refused."""
    import os

    for proc in (system.sim, system.driver):
        log = proc.log_text()
        if "SCHED_FIFO refused" in log:
            continue  # an unprivileged user: the warning is the behaviour
        assert "SCHED_FIFO priority 50 (parameter thread_priority) for the middleware's " \
            "threads" in log, proc.describe()
        threads = {}
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            with open(f"/proc/{proc.pid}/task/{tid}/comm") as f:
                comm = f.read().strip()
            threads[int(tid)] = (comm, os.sched_getscheduler(int(tid)),
                                 os.sched_getparam(int(tid)).sched_priority)
        fifo50, watchdog = (os.SCHED_FIFO, 50), (os.SCHED_FIFO, 51)
        dds = [t[1:] for t in threads.values() if t[0].startswith("dds.")]
        assert dds and set(dds) == {fifo50}, (proc.label, threads)
        assert [t[1:] for t in threads.values()].count(watchdog) == 1, (proc.label, threads)
        main = threads[proc.pid][1:]
        others = [t[1:] for tid, t in threads.items()
                  if tid != proc.pid and not t[0].startswith("dds.") and t[1:] != watchdog]
        if proc is system.sim:
            assert main == fifo50, threads  # the stepping loop
            assert (os.SCHED_OTHER, 0) in others, threads  # the services' executor
        else:
            assert main == (os.SCHED_OTHER, 0), threads  # the executor: trajectories
            assert fifo50 in others, threads  # the control loop
            assert others.count((os.SCHED_OTHER, 0)) >= 2, threads  # the spin threads


def _cpu_s(pid: int, tid: int) -> float:
    with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
        return int(f.read().split()[0]) * 1e-9


def test_a_burst_of_big_trajectories_leaves_the_loop_at_real_time(system):
    """A hostile review's burst: trajectories of 10 000 points, which the driver's executor
    (its main thread, at the normal scheduler) deserialises and checks, back to back for
    three of the runaway guard's windows (sent 8 at a time, below the subscription's depth
    of 10, the next as soon as the executor has taken them). The guard counts only the
    real-time threads: it does not fire, the control loop stays at SCHED_FIFO and its
    /diagnostics OK (the process's CPU, as the guard counted before, fires)."""
    import os

    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import serialize_message

    if "SCHED_FIFO refused" in system.driver.log_text():
        pytest.skip("no privilege for SCHED_FIFO here (the warning is tested above)")
    pid = system.driver.pid
    diags = system.ros.subscribe("/diagnostics", DiagnosticArray)
    hold = serialize_message(trajectory(  # the pose held, for 100 s
        NAMES, [(0.01 * (i + 1), system.q().tolist()) for i in range(10_000)]))

    def idle() -> bool:  # the executor's thread waits (has taken what was sent)
        with open(f"/proc/{pid}/task/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "S"

    since, cpu0, sent = system.driver.log_offset(), _cpu_s(pid, pid), 0
    want = 3 * node_glue.RUNAWAY_WINDOW  # s of the executor's CPU
    while _cpu_s(pid, pid) - cpu0 < want:
        chunk = _cpu_s(pid, pid)
        for _ in range(8):
            system.pub.publish(hold)
        sent += 8
        assert sent <= 400, "the burst took no CPU of the driver's executor"
        system.spin_until(lambda: idle() and _cpu_s(pid, pid) - chunk > 0.2, MOVE,
                          "the driver's executor to take 8 of them")
    system.send(trajectory(NAMES, [(1.0, [0.0] * 6)]))  # the end: after the burst, refused
    system.driver.wait_for_log("trajectory refused: point 0: 6 positions", MOVE, since=since)
    after = diags.count

    def loop_statuses():  # the driver's (1 Hz), over two of the guard's windows after it
        found = [st for msg in diags.since(after) for st in msg.status
                 if st.name.endswith(": control loop")]
        return found if len(found) > 2 * node_glue.RUNAWAY_WINDOW else None

    system.spin_until(loop_statuses, MOVE, "the driver's diagnostics")
    statuses = [st for msg in diags.since(0) for st in msg.status
                if st.name.endswith(": control loop")]
    assert [st.message for st in statuses if "normal scheduler" in st.message] == []
    assert "of a core for" not in system.driver.log_text()[since:]  # the guard's line
    fifo = [t for t in os.listdir(f"/proc/{pid}/task")
            if os.sched_getscheduler(int(t)) == os.SCHED_FIFO]
    assert len(fifo) > 2, fifo  # the loop, the middleware's, the watchdog: not dropped
    system.home()


@pytest.fixture(scope="module")
def at_rest(system):
    system.home()
    return system


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_trajectory_is_refused_without_motion(at_rest, case):
    system = at_rest
    msg, reason = MALFORMED[case]
    before = system.q()
    since = system.send(msg)
    system.driver.wait_for_log(rf"trajectory refused: .*{reason}", MOVE, since=since)
    window = system.window(0.3)  # the driver keeps publishing, and nothing moves
    assert len(window) >= 10
    moved = max(float(np.max(np.abs(np.array(s.position) - before))) for s in window)
    assert moved < STILL, f"{case}: joints moved by {moved:.4f} rad"


STAMPED = {  # (seconds from the sim's now, or None for the wall clock; reason)
    "ends_in_the_past": (-30.0, "ends in the past"),  # issue 10 case 1: a biped fell
    "far_future": (60.0, "ahead of the driver's clock"),
    "wall_clock": (None, "a wall-clock stamp sent to a driver on sim time"),
}


@pytest.mark.parametrize("case", sorted(STAMPED))
def test_stamps_are_judged_against_the_drivers_clock(at_rest, case):
    system = at_rest
    offset, reason = STAMPED[case]
    before = system.q()
    stamp = time.time() if offset is None else system.sim_now() + offset
    since = system.send(trajectory(NAMES, [(2.0, [0.3] * 7), (4.0, [0.5] * 7)], stamp=stamp))
    system.driver.wait_for_log(rf"trajectory refused: .*{reason}", MOVE, since=since)
    window = system.window(0.3)
    moved = max(float(np.max(np.abs(np.array(s.position) - before))) for s in window)
    assert moved < STILL, f"{case}: joints moved by {moved:.4f} rad"


def test_oversized_trajectories_are_refused_before_they_stall_the_loop(at_rest):
    """Issue 10 case 2: 30 000 repeated names (a quadratic duplicate check stalled the loop
    for 20 s) and 20 000 points are refused by their sizes; the loop keeps its ticks."""
    system = at_rest
    for msg, reason in (
            (trajectory([NAMES[0]] * 30_000, [(1.0, [0.1] * 30_000)]), "more than this driver"),
            (trajectory(NAMES, [(0.01 * (i + 1), [0.1] * 7) for i in range(20_000)]),
             "more than the 10000")):
        since = system.send(msg)
        system.driver.wait_for_log(rf"trajectory refused: .*{reason}", MOVE, since=since)
    window = system.window(1.0)
    stamps = np.array([stamp_s(s.header.stamp) for s in window])
    assert np.max(np.diff(stamps)) <= 3 * PERIOD + 1e-6, np.max(np.diff(stamps))


def test_a_big_trajectory_and_a_small_one_after_it_play_in_their_order(at_rest):
    """A small trajectory is parsed by the trajectory thread at once, a big one (more than
    FAST_TRAJECTORY_BYTES serialized) by the executor; one that comes after a big one plays
    after it, as sent: the small one's goal is where the joint ends."""
    from rclpy.serialization import serialize_message

    from requbis_ros.driver_node import FAST_TRAJECTORY_BYTES

    system = at_rest
    n = 2000
    big = trajectory(NAMES, [(2.0 * (i + 1) / n, [0.0, 0.0, 0.3 * (i + 1) / n, 0.0, 0.0, 0.0,
                                                   0.0]) for i in range(n)])
    assert len(serialize_message(big)) > FAST_TRAJECTORY_BYTES
    small = trajectory(NAMES[2:3], [(1.0, [-0.3])])
    assert len(serialize_message(small)) <= FAST_TRAJECTORY_BYTES
    system.send(big)
    system.send(small)
    system.wait_reached([-0.3], joints=[2])
    for msg in system.window(2.5):  # the big one's 2 s do not come back after it
        assert abs(msg.position[2] + 0.3) < TOL


def test_bytes_that_are_no_trajectory_are_refused_and_the_driver_runs_on(at_rest):
    """A raw publisher's bytes on joint_trajectory (rclpy publishes bytes as they are), a
    big lot and a small lot behind a big trajectory: refused with the reason (a review:
    the big ones, parsed by the executor, ended the driver and, on the bus, the torque)."""
    system = at_rest
    garbage = b"\x00\x01\x00\x00" + b"\xff" * 69_996
    big = trajectory(NAMES, [(2.0 * (i + 1) / 2000, [0.0] * 7) for i in range(2000)])
    since = system.driver.log_offset()
    for msg in (garbage, big, garbage[:200]):  # (the refusal's log line is throttled)
        system.pub.publish(msg)
    system.driver.wait_for_log("trajectory refused: .* bytes that are no JointTrajectory",
                               MOVE, since=since)
    goal = [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]
    system.send(trajectory(NAMES, [(0.5, goal)]))
    system.wait_reached(goal)
    assert system.driver.alive()
    assert "Traceback" not in system.driver.log_text()


def test_malformed_trajectory_leaves_the_running_one_running(system):
    system.home()
    system.send(trajectory(NAMES[2:3], [(1.5, [0.7])]))
    system.spin_until(lambda: system.q()[2] > 0.1, MOVE, "the motion to start")
    since = system.send(MALFORMED["outside_limits"][0])
    system.driver.wait_for_log("trajectory refused", MOVE, since=since)
    system.wait_reached([0.7], joints=[2])


def test_valid_trajectory_after_malformed_ones_still_works(system):
    system.home()
    for msg, _ in MALFORMED.values():
        system.send(msg)
    goal = [0.0, 0.0, -0.4, 0.0, 0.4, 0.0, 0.0]
    system.send(trajectory(NAMES, [(0.6, goal)]))
    system.wait_reached(goal)


def test_hermite_overshoot_outside_the_limits_is_dropped(system):
    """Valid points whose cubic leaves the limits: dropped at the bad sample, then held.
    Within the speeds (faster is refused at once): a bump 0 -> 0 over 1.5 s leaving at
    6 rad/s and coming back at -6 rad/s peaks at 1.5 x 6 / 4 = 2.25 rad, past 1.92."""
    system.home()
    since = system.send(trajectory(NAMES[2:3], [(0.2, [0.0], [6.0]), (1.7, [0.0], [-6.0])]))
    system.driver.wait_for_log("trajectory dropped: .*snake_a_joint_2", MOVE, since=since)
    # it goes to the last setpoint before the bad sample (about 1.8 rad) and holds it
    system.spin_until(lambda: system.q()[2] > 1.0, MOVE, "the swing up")
    system.wait_rest([2], since=system.states.count)
    later = system.window(0.5)
    trace = [(round(stamp_s(s.header.stamp), 3), round(s.position[2], 4)) for s in later]
    assert all(abs(s.position[2] - later[0].position[2]) < STILL for s in later), trace
    assert all(LO[2] <= s.position[2] <= HI[2] for s in later)
    system.home()


# --- (c) sim time ----------------------------------------------------------------------


def test_joint_states_are_stamped_with_sim_time(system):
    c0 = system.clock.count
    s0 = system.states.count
    system.spin_until(lambda: system.states.count >= s0 + 50, MOVE, "50 joint states")
    clock = [stamp_s(c.clock) for c in system.clock.since(c0)]
    stamps = [stamp_s(s.header.stamp) for s in system.states.since(s0)]
    assert stamps == sorted(stamps)
    assert stamps[-1] < 1e6  # not the wall clock (1.7e9 s)
    # on the sim clock: within a few control ticks of the /clock messages seen meanwhile
    assert min(clock) - 0.5 <= stamps[0] and stamps[-1] <= max(clock) + 0.5
    # one per state of the sim (servo_rate 120 Hz); in lockstep the driver answers every one
    ticks = np.diff(stamps)
    assert np.all(np.abs(ticks - 1 / 120.0) < 1e-6), sorted(set(np.round(ticks, 5)))


def test_clock_at_its_rate(system):
    c0 = system.clock.count
    system.spin_until(lambda: system.clock.count >= c0 + 10, MOVE, "10 /clock messages")
    ticks = np.diff([stamp_s(c.clock) for c in system.clock.since(c0)])
    assert np.all(ticks > 0)
    assert np.min(ticks) == pytest.approx(1 / 20.0, abs=1e-6)  # clock_rate 20 Hz


def test_the_servos_speed_limit_holds_through_ros(system):
    """A trajectory a little faster than the servo (the driver takes 5 % over the limit):
    the joint moves at its no-load speed."""
    system.home()
    s0 = system.states.count
    vmax = m.velocity_limits()[2]
    system.send(trajectory(NAMES[2:3], [(1.5 / (1.045 * vmax), [1.5])]))
    system.wait_reached([1.5], joints=[2])
    v = [abs(msg.velocity[2]) for msg in system.states.since(s0)]
    assert max(v) <= vmax * 1.03, max(v)
    assert max(v) >= vmax * 0.8, max(v)  # it did run at the servo's speed
    system.home()


# --- (d) partial trajectories ---------------------------------------------------------


def test_partial_trajectory_leaves_the_other_joints_holding(system):
    system.home()
    start = system.wait_reached(np.zeros(m.N_JOINTS))
    system.send(trajectory([NAMES[4], NAMES[2]], [(0.6, [-0.5, 0.5])]))
    end = system.wait_reached([-0.5, 0.5], joints=[4, 2])
    others = [0, 1, 3, 5, 6]
    assert np.all(np.abs(end[others] - start[others]) < TOL), end
    # a second partial one moves joint 5 and leaves 2 and 4 where the first put them
    system.send(trajectory([NAMES[5]], [(0.4, [-0.3])]))
    end = system.wait_reached([-0.3, -0.5, 0.5], joints=[5, 4, 2])
    system.home()


# --- a second driver, in its namespace ----------------------------------------------


def test_second_driver_in_its_namespace(system):
    """snake_b by ``-r __ns:=/snake_b``: its own topics; both drivers share the sim."""
    driver_b = rosproc.start_node(
        "driver", label="driver_snake_b", namespace="/snake_b", log_dir=system.logs,
        env=system.env, params={"snake": "snake_b", "use_sim_time": True,
                                "connect_timeout": START})
    try:
        procs = system.procs + [driver_b]
        driver_b.wait_for_log("holding", START)
        states_b = system.ros.subscribe("/snake_b/joint_states", JointState)
        pub_b = system.ros.publisher("/snake_b/joint_trajectory", JointTrajectory)
        system.ros.wait_for_subscribers(pub_b, 1, START, procs)
        system.ros.spin_until(lambda: states_b.count > 0, START, "snake_b joint states", procs)
        assert list(states_b.last.name) == m.joint_names("snake_b")
        names_b = m.joint_names("snake_b")
        pub_b.publish(trajectory(names_b, [(0.5, [0, 0, 0.6, 0, 0, 0, 0])]))
        system.send(trajectory(NAMES, [(0.5, [0, 0, -0.6, 0, 0, 0, 0])]))
        system.ros.spin_until(
            lambda: abs(states_b.last.position[2] - 0.6) < TOL and abs(system.q()[2] + 0.6)
            < TOL, MOVE, "both snakes at their goals", procs)
        # a snake_a trajectory is not for snake_b's driver
        since = driver_b.log_offset()
        pub_b.publish(trajectory(NAMES, [(0.5, [0.0] * 7)]))
        driver_b.wait_for_log("trajectory refused: unknown joint names", MOVE, since=since)
        assert driver_b.stop() == 0
        assert "Traceback" not in driver_b.log_text()
    finally:
        driver_b.stop()
    system.home()


# --- failures at start --------------------------------------------------------------


def test_unknown_backend_exits_nonzero(system):
    proc = rosproc.start_node("driver", label="driver_bad_backend", log_dir=system.logs,
                              env=system.env, params={"backend": "ur5"})
    rc = proc.wait_exit(START)
    assert rc != 0
    assert "unknown backend 'ur5'" in proc.log_text()


def test_a_second_sim_on_the_domain_is_refused(system):
    proc = rosproc.start_node("sim", label="sim_second", log_dir=system.logs, env=system.env)
    assert proc.wait_exit(START) != 0
    text = proc.log_text()
    assert "another sim (started" in text and "is running on ROS domain" in text, text
    n = system.states.count  # the running sim and driver are unaffected
    system.spin_until(lambda: system.states.count > n + 10, MOVE, "joint states")


def _sim_identity(proc) -> str:
    match = proc.wait_for_log(r"identity (sim-[0-9a-f]{12}) \(the frame id", START)
    return match.group(1)


def test_a_second_sims_states_and_goals_are_not_used(system):
    """A second suite on the domain (its sim, its drivers): states with another sim's
    identity in the frame id are not used by the driver, which follows its sim (logged
    once), and goals with another identity are ignored by the sim (counted, logged once),
    so neither suite's nodes drive the other's snakes."""
    from diagnostic_msgs.msg import DiagnosticArray

    from requbis_ros.joint_state_cdr import JointStateCodec

    ident = _sim_identity(system.sim)
    assert f"following the sim '{ident}'" in system.driver.log_text(), system.driver.describe()
    diags = system.ros.subscribe("/diagnostics", DiagnosticArray)
    intruder = JointStateCodec(NAMES, "intruder")
    states_pub = system.ros.publisher(f"/{SNAKE}/_sim/joint_states", JointState)
    goals_pub = system.ros.publisher(f"/{SNAKE}/_sim/joint_command", JointState)
    system.ros.wait_for_subscribers(states_pub, 1, START, system.procs)
    system.ros.wait_for_subscribers(goals_pub, 1, START, system.procs)
    n, driver_since, sim_since = system.states.count, system.driver.log_offset(), \
        system.sim.log_offset()
    before = system.q()
    far = int((system.sim_now() + 100.0) * 1e9)  # if used, the driver's clock would jump
    sent = [0]

    def send_some():  # one of each per spin of the client
        states_pub.publish(intruder.encode(far + sent[0], [0.7] * 7, [0.0] * 7, [0.0] * 7))
        goals_pub.publish(intruder.encode(far + sent[0], [0.7] * 7))
        sent[0] += 1
        return sent[0] >= 40

    system.spin_until(send_some, MOVE, "40 states and goals of another sim sent")
    system.driver.wait_for_log(
        r"a second sim \(identity 'intruder'\) publishes on /snake_a/_sim/joint_states on "
        r"ROS domain \d+: its states are not used; this driver follows the sim '"
        + ident + "'", MOVE, since=driver_since)
    system.sim.wait_for_log(
        r"snake_a: goals on /snake_a/_sim/joint_command for another sim \(identity "
        rf"'intruder', this sim's is {ident}\) ignored", MOVE, since=sim_since)

    def counted():  # foreign goals counted by the sim, none applied (not all 40 need be:
        # its reader keeps the last 10, and on a loaded machine it falls behind)
        for msg in diags.since(0):
            for st in msg.status:
                if st.name == "sim: snake_a servos":
                    values = {kv.key: kv.value for kv in st.values}
                    if 1 <= int(values["foreign_goals"]) <= 40:
                        return values
        return None

    values = system.spin_until(counted, MOVE, "the sim's foreign_goals counted")
    assert values["identity"] == ident and values["refused"] == "0", values
    window = system.states.since(n)
    assert window and all(msg.header.frame_id == ident for msg in window)
    moved = max(float(np.max(np.abs(np.array(msg.position) - before))) for msg in window)
    assert moved < 0.05, moved  # neither the states' 0.7 nor the goals' came through
    assert max(stamp_s(msg.header.stamp) for msg in window) < far * 1e-9 - 50.0
    for proc, line in ((system.driver, "a second sim (identity 'intruder')"),
                       (system.sim, "for another sim (identity 'intruder'")):
        assert proc.log_text().count(line) == 1, proc.describe()  # once, not per message
    n = system.states.count  # and both run on
    system.spin_until(lambda: system.states.count > n + 10, MOVE, "joint states")


def test_a_driver_given_another_sims_identity_takes_none_of_its_states(system):
    """A second suite's driver (bringup gave it its own sim's identity) beside this sim: it
    never follows this one, and says why it cannot start."""
    proc = rosproc.start_node("driver", label="driver_other_suite", log_dir=system.logs,
                              env=system.env, params={"sim_identity": "other-suite",
                                                      "connect_timeout": 3.0})
    assert proc.wait_exit(START) == 1, proc.describe()
    text = proc.log_text()
    ident = _sim_identity(system.sim)
    assert ("no joint states of the sim other-suite (sim_identity) on "
            "/snake_a/_sim/joint_states within 3 s;") in text, text
    assert f"of another sim ({ident}) on ROS domain" in text, text
    assert "following the sim" not in text, text


def test_driver_without_sim_exits_nonzero(system):
    env = rosproc.other_domain_env(system.env)
    proc = rosproc.start_node("driver", label="driver_no_sim", log_dir=system.logs, env=env,
                              params={"connect_timeout": 0.5})
    rc = proc.wait_exit(START)
    # exit 1, not an abort at exit (a service thread left spinning: "terminate called")
    assert rc == 1, proc.describe()
    assert "no joint states on /snake_a/_sim/joint_states within 0.5 s" in proc.log_text()
    assert "Fatal Python error" not in proc.log_text(), proc.describe()


@pytest.fixture
def own_pair(system, request):
    """A sim and driver of their own, on another ROS domain, and a client there."""
    env = rosproc.other_domain_env(system.env)
    suffix = "_" + request.node.name[5:30]
    sim, driver = start_pair(system.logs, env, suffix, driver_params={"state_timeout": 1.0})
    ros = rosproc.RosClient("test_own_pair", env=env)
    pair = System(sim, driver, ros, system.logs, env)
    try:
        driver.wait_for_log("holding", START)
        ros.wait_for_subscribers(pair.pub, 1, START, pair.procs)
        # /clock too: its subscription matches on its own (seen not to, within a motion,
        # on a loaded machine; sim_now() needs it)
        pair.spin_until(lambda: pair.states.count >= 5 and pair.clock.count >= 1, START,
                        "joint states and /clock")
        yield pair
    finally:
        ros.close()
        for proc in (pair.driver, pair.sim, sim):  # pair.sim: a test may have restarted it
            proc.stop()


def test_the_first_step_waits_for_the_drivers(system):
    """wait_for_drivers (as bringup sets it): the clock holds at 0, the world's first state
    republished, until the driver takes part; the driver starts from that state (the
    joints' exact zeros), not from wherever the world had got to when it came up."""
    env = rosproc.other_domain_env(system.env)
    sim = rosproc.start_node("sim", label="sim_wait", log_dir=system.logs, env=env,
                             params={"real_time_factor": 1.0, "wait_for_drivers": [SNAKE]})
    ros = rosproc.RosClient("test_first_step", env=env)
    driver = None
    try:
        raw = ros.subscribe(f"/{SNAKE}/_sim/joint_states", JointState, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        sim.wait_for_log(f"waiting for the drivers of {SNAKE} to take part", START)
        ros.spin_until(lambda: raw.count >= 10, START, "the states of the first instant", [sim])
        first = raw.since(0)
        assert {stamp_s(msg.header.stamp) for msg in first} == {0.0}
        assert all(list(msg.position) == [0.0] * m.N_JOINTS for msg in first)
        driver = rosproc.start_node("driver", label="driver_wait", log_dir=system.logs,
                                    env=env, params={"snake": SNAKE, "use_sim_time": True,
                                                     "connect_timeout": START})
        driver.wait_for_log(r"holding \[0\.0(, 0\.0){6}\]", START)
        sim.wait_for_log(f"lockstep: {SNAKE}'s driver takes part", START)
        ros.spin_until(lambda: stamp_s(raw.last.header.stamp) > 0.5, MOVE, "sim time to run",
                       [sim, driver])
    finally:
        ros.close()
        for proc in (driver, sim):
            if proc is not None:
                proc.stop()


def test_lockstep_waits_for_the_driver_then_steps_on(own_pair):
    """A driver that stops answering (SIGSTOP) stops sim time until lockstep_timeout (1 s
    wall), which the sim reports; then it steps on; the driver takes part again."""
    pair = own_pair
    pair.spin_until(lambda: pair.clock.count > 3, MOVE, "/clock")
    pair.driver.proc.send_signal(signal.SIGSTOP)
    try:
        t0 = pair.sim_now()
        since = pair.sim.log_offset()
        pair.sim.wait_for_log("lockstep: snake_a's driver did not answer", MOVE, since=since)
        stalled = pair.sim_now()
        assert stalled - t0 < 0.2, (t0, stalled)  # it waited: sim time barely moved
        pair.spin_until(lambda: pair.sim_now() > stalled + 1.0, MOVE, "sim time to run on")
    finally:
        pair.driver.proc.send_signal(signal.SIGCONT)
    pair.sim.wait_for_log("lockstep: snake_a's driver takes part", MOVE, since=since)
    goal = [0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0]
    pair.send(trajectory(NAMES, [(0.5, goal)]))
    pair.wait_reached(goal)


def test_a_stopped_driver_drops_its_trajectory_instead_of_catching_up(own_pair):
    """The watchdog (issue 10, case 3): a driver stopped in the middle of a slow motion,
    while the sim ran on without it, does not resume the trajectory where it has got to
    (which would send the joint there at full speed): it holds the measured pose."""
    pair = own_pair
    pair.home()
    pair.send(trajectory(NAMES[2:3], [(4.0, [1.5])]))
    pair.spin_until(lambda: pair.q()[2] > 0.3, MOVE, "the slow motion under way")
    pair.driver.proc.send_signal(signal.SIGSTOP)
    try:
        since = pair.sim.log_offset()
        pair.sim.wait_for_log("lockstep: snake_a's driver did not answer", MOVE, since=since)
        stopped_at = pair.sim_now()
        pair.spin_until(lambda: pair.sim_now() > stopped_at + 1.5, MOVE, "the sim to run on")
    finally:
        # its log before it runs again: it says the stall within ms of SIGCONT, before
        # this process looked (a fresh-clone run missed the line that way)
        since = pair.driver.log_offset()
        pair.driver.proc.send_signal(signal.SIGCONT)
    pair.driver.wait_for_log(r"control loop stalled .* trajectory dropped, holding the "
                             r"measured pose", MOVE, since=since)
    n = pair.states.count
    pair.spin_until(lambda: pair.states.count > n + 60, MOVE, "joint states after")
    after = [msg.position[2] for msg in pair.states.since(n)]
    # where it was when the driver stopped (the servo held that goal), not on to 1.5
    assert max(after) - min(after) < 0.05 and max(after) < 0.9, (min(after), max(after))


def test_parameters_read_at_start_are_refused_at_runtime(system):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    client = system.ros.node.create_client(SetParameters, "/driver/set_parameters")
    system.spin_until(client.service_is_ready, START, "/driver/set_parameters")

    def set_param(name, value):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        fut = client.call_async(SetParameters.Request(
            parameters=[ParameterMsg(name=name, value=v)]))
        system.spin_until(fut.done, MOVE, f"set {name}")
        return fut.result().results[0]

    r = set_param("rate", 50.0)
    assert not r.successful and "read at start" in r.reason, r.reason
    r = set_param("watchdog_timeout", 0.5)
    assert r.successful, r.reason
    r = set_param("watchdog_timeout", -1.0)
    assert not r.successful and "must be > 0" in r.reason, r.reason
    n = system.states.count  # and the driver runs on
    system.spin_until(lambda: system.states.count > n + 10, MOVE, "joint states")


def test_stale_states_are_not_published_and_a_restarted_sim_is_survived(own_pair):
    """The sim stopped (SIGSTOP): no joint states, never old ones again; the sim killed:
    reported and survived; a new sim: the driver holds its present pose (the new world's),
    not the old setpoint, and follows trajectories again."""
    pair = own_pair
    goal = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]
    pair.send(trajectory(NAMES, [(0.4, goal)]))
    pair.wait_reached(goal)
    pair.sim.proc.send_signal(signal.SIGSTOP)
    try:
        since = pair.driver.log_offset()
        pair.driver.wait_for_log("no joint states from the sim for 1 s", MOVE, since=since)
        pair.spin_until(lambda: True, 0.1, "")
        n = pair.states.count
        pair.driver.wait_for_log("read failed", MOVE, since=since)
        assert pair.states.count == n  # nothing republished while the sim is silent
    finally:
        pair.sim.proc.send_signal(signal.SIGCONT)
    pair.sim.proc.kill()
    pair.sim.wait_exit(START)
    first = pair.driver.wait_for_log("read failed", MOVE, since=pair.driver.log_offset())
    pair.driver.wait_for_log("read failed", MOVE, since=first.end())
    errors = pair.driver.log_text()[first.start():].count("read failed")
    assert errors <= 3, f"{errors} read errors logged: not throttled"
    assert pair.driver.alive()
    since, old_states = pair.driver.log_offset(), pair.states.count
    pair.sim = rosproc.start_node("sim", label="sim_restarted", log_dir=pair.logs,
                                  env=pair.env, params={"real_time_factor": 1.0, **SIM_WAITS})
    pair.procs = [pair.sim, pair.driver]
    pair.driver.wait_for_log("the sim restarted", START, since=since)
    pair.driver.wait_for_log("trajectory cancelled, holding the present positions", MOVE,
                             since=since)
    # the new world's snake lies straight, and the driver holds that (not joint 2 at 0.5);
    # judged on the new world's states (the old world's last ten rested at 0.5 too: a
    # loaded fresh-clone run took them for the new world's, 2026-12-21)
    pair.wait_rest(since=old_states)
    assert abs(pair.q()[2]) < STILL * 3, pair.q()
    pair.send(trajectory(NAMES, [(0.4, goal)]))
    pair.wait_reached(goal)
    assert "Traceback" not in pair.driver.log_text()


# --- shutdown (last: it ends the module's processes) --------------------------------------


def test_clean_shutdown_on_sigint(system):
    assert system.driver.stop() == 0
    assert system.sim.stop() == 0
    for proc in (system.driver, system.sim):
        assert "Traceback" not in proc.log_text(), proc.describe()
    assert "stopped after" in system.sim.log_text()
