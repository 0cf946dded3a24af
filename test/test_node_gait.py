"""The gait node as a process: /set_gait, trajectories on /<snake>/joint_trajectory, refusals.

The node runs on the wall clock here (no sim); this test plays the driver's part by
publishing /<snake>/joint_states. snake_c never gets joint states until a test sends them,
to check that a start waits for the pose.
"""

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from rclpy.duration import Duration  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState  # noqa: E402
from requbis_msgs.srv import SetGait  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from requbis_ros.core import model  # noqa: E402
from requbis_ros.core.gait_motion import hermite, max_speed  # noqa: E402
from requbis_ros.core.gaits import load_gaits  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SNAKES = ("snake_a", "snake_b", "snake_c")
PERIOD = 0.1
HORIZON = 0.4
LEAD = 0.2  # start_lead
LO, HI = model.joint_limits()
VLIM = model.velocity_limits()
START_POSE = {"snake_a": np.zeros(7), "snake_b": np.full(7, 0.3)}


def stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def arrays(msg: JointTrajectory):
    t = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
    pos = np.array([list(p.positions) for p in msg.points])
    vel = np.array([list(p.velocities) for p in msg.points])
    return t, pos, vel


def evaluate(msg: JointTrajectory, dt: float) -> np.ndarray:
    """The message's positions at dt after its stamp, Hermite between its points."""
    t, pos, vel = arrays(msg)
    if dt >= t[-1]:
        return pos[-1]
    i = int(np.searchsorted(t, dt, side="right"))
    p, _ = hermite(pos[i - 1], vel[i - 1], pos[i], vel[i], t[i] - t[i - 1], dt - t[i - 1])
    return p


def check_well_formed(msg: JointTrajectory, snake: str) -> None:
    assert list(msg.joint_names) == model.joint_names(snake)
    t, pos, vel = arrays(msg)
    assert len(t) >= 1
    assert t[0] == 0.0
    assert np.all(np.diff(t) > 0)
    assert pos.shape == vel.shape == (len(t), 7)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))
    assert np.all(pos >= LO) and np.all(pos <= HI)
    assert np.all(np.abs(vel) <= VLIM + 1e-9)
    if len(t) > 1:
        assert t[-1] == pytest.approx(HORIZON, abs=1e-6)
        # implied velocities between points are within the limits too
        assert np.all(np.abs(np.diff(pos, axis=0)) / np.diff(t)[:, None] <= VLIM)


def check_continuous(msgs, tol=2e-3) -> None:
    """Each message starts where the previous one was at its stamp: no jumps. Stamps lie
    on the plan's grid of points, and a message sent before the plan starts is stamped
    with its start, as the one before it."""
    for a, b in zip(msgs, msgs[1:]):
        dt = stamp(b) - stamp(a)
        assert 0.0 <= dt < HORIZON, dt
        assert np.max(np.abs(evaluate(a, dt) - arrays(b)[1][0])) < tol, dt


class Client:
    """Plays the drivers' part (joint_states) and records what the gait node publishes."""

    def __init__(self):
        self.ros = rosproc.RosClient("test_gait_client")
        self.node = self.ros.node
        self.trajs = {s: [] for s in SNAKES}
        self.gait = {s: None for s in SNAKES}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.js_pubs = {}
        for s in SNAKES:
            self.node.create_subscription(JointTrajectory, f"/{s}/joint_trajectory",
                                          lambda m, s=s: self.trajs[s].append(m), 50)
            self.node.create_subscription(String, f"/{s}/gait",
                                          lambda m, s=s: self.gait.__setitem__(s, m.data), latched)
            self.js_pubs[s] = self.node.create_publisher(JointState, f"/{s}/joint_states", 10)
        self.poses = dict(START_POSE)
        self.ahead = {s: 0.0 for s in SNAKES}  # s the joint states' stamps lie ahead of now
        self.published = {s: [] for s in SNAKES}  # (stamp, pose) of each joint state sent
        self.node.create_timer(0.05, self._publish_joint_states)
        self.cli = self.node.create_client(SetGait, "/set_gait")
        self.procs = []

    def _publish_joint_states(self):
        for s, q in self.poses.items():
            msg = JointState(name=model.joint_names(s), position=[float(x) for x in q])
            msg.header.stamp = (self.node.get_clock().now()
                                + Duration(seconds=self.ahead[s])).to_msg()
            self.js_pubs[s].publish(msg)
            self.published[s].append((stamp(msg), np.array(q, dtype=float)))

    def spin_until(self, cond, timeout=10.0, what="condition"):
        return self.ros.spin_until(cond, timeout, what, procs=self.procs)

    def spin_for(self, seconds):
        """Observe for a while (to check that nothing arrives); no fixed sleep."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.ros.spin_once(0.02)

    def call(self, snake, gait, speed=1.0, start=0.0):
        req = SetGait.Request(snake=snake, gait=gait, speed=float(speed))
        req.start.sec, req.start.nanosec = divmod(round(start * 1e9), 1_000_000_000)
        fut = self.cli.call_async(req)
        self.spin_until(fut.done, 10.0, f"/set_gait {snake} {gait}")
        return fut.result()

    def wait_count(self, snake, n, timeout=10.0):
        self.spin_until(lambda: len(self.trajs[snake]) >= n, timeout,
                        f"{n} trajectories on {snake}")

    def close(self):
        self.ros.close()


@pytest.fixture(scope="module")
def gaits():
    cfg = yaml.safe_load((REPO / "config" / "gaits.yaml").read_text())
    return load_gaits(cfg["gait"]["ros__parameters"]["gaits"])


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    rosproc.test_env()
    proc = rosproc.start_node(
        "gait", params={"snakes": list(SNAKES), "publish_period": PERIOD, "horizon": HORIZON,
                        "start_lead": LEAD},
        log_dir=tmp_path_factory.mktemp("gait"))
    client = Client()
    client.procs = [proc]
    try:
        client.spin_until(client.cli.service_is_ready, 30.0, "/set_gait")
        # discovery both ways: our joint_states reach it, its trajectories would reach us
        client.spin_until(lambda: all(
            client.node.count_subscribers(f"/{s}/joint_states") >= 1
            and client.node.count_publishers(f"/{s}/joint_trajectory") >= 1 for s in SNAKES),
            15.0, "discovery")
        yield client, proc
    finally:
        client.close()
        code = proc.stop()
        assert code == 0, f"gait node exited with {code} on SIGINT:{proc.describe()}"


def test_nothing_published_before_a_gait_is_asked_for(node):
    client, proc = node
    client.spin_until(lambda: all(client.gait[s] == "stop" for s in SNAKES), 10.0,
                      "latched /<snake>/gait = stop")
    client.spin_for(5 * PERIOD)
    assert all(len(client.trajs[s]) == 0 for s in SNAKES)


@pytest.mark.parametrize("snake, gait, speed, words", [
    ("snake_a", "slither", 1.0, ["unknown gait", "slither"]),
    ("snake_z", "rolling", 1.0, ["unknown snake", "snake_z"]),
    ("snake_a", "rolling", 0.0, ["speed", "> 0"]),
    ("snake_a", "rolling", -1.0, ["speed", "> 0"]),
    ("snake_a", "rolling", math.nan, ["not finite"]),
    ("snake_a", "rolling", math.inf, ["not finite"]),
    ("snake_a", "rolling", 1e6, ["too fast", "at most"]),
    # issue 10, case 9: a gait that would not move within an hour
    ("snake_a", "rolling", 1e-300, ["too slow", "more than 3600 s", "at least 0.00"]),
    ("snake_a", "linear_progression", 1e-4, ["too slow", "2.4e+04 s"]),
])
def test_refusals_before_start(node, snake, gait, speed, words):
    client, _ = node
    res = client.call(snake, gait, speed)
    assert not res.success
    for w in words:
        assert w in res.message, res.message
    assert all(len(client.trajs[s]) == 0 for s in SNAKES)


def test_too_fast_is_relative_to_the_velocity_limits(node, gaits):
    client, _ = node
    limit, _ = max_speed(gaits["linear_progression"])
    res = client.call("snake_a", "linear_progression", limit * 1.01)
    assert not res.success and "too fast" in res.message
    assert f"{limit:.3f}" in res.message


def test_start_publishes_to_that_snake_only(node):
    client, _ = node
    res = client.call("snake_a", "linear_progression", 1.0)
    assert res.success, res.message
    client.wait_count("snake_a", 10)
    client.spin_until(lambda: client.gait["snake_a"] == "linear_progression", 5.0, "/gait")
    msgs = list(client.trajs["snake_a"])
    for m in msgs:
        check_well_formed(m, "snake_a")
    first = msgs[0]
    _, pos, vel = arrays(first)
    assert np.allclose(pos[0], START_POSE["snake_a"])  # blends from the measured pose
    assert np.allclose(vel[0], 0.0)  # from rest
    check_continuous(msgs)
    # stamps lie on the plan's grid of points (0.05 s): a timer late by a few ms moves one
    # stamp a point later, the next one's interval shorter (a loaded CI run saw as many
    # 0.05 s as 0.15 s steps). Over the stream they advance a publish_period a message.
    s = np.array([stamp(m) for m in msgs])
    moving = np.flatnonzero(s > s[0])
    assert moving.size, s  # the stamps advance once the plan has started
    begin = int(moving[0]) - 1  # the last one stamped with the start
    assert len(s) - 1 - begin >= 4
    assert (s[-1] - s[begin]) / (len(s) - 1 - begin) == pytest.approx(PERIOD, abs=0.03)
    assert len(client.trajs["snake_b"]) == 0 and len(client.trajs["snake_c"]) == 0


def test_refusals_while_running_change_nothing(node):
    client, _ = node
    for gait, speed in (("rolling", 0.0), ("rolling", math.nan), ("slither", 1.0),
                        ("rolling", 1e3)):
        res = client.call("snake_a", gait, speed)
        assert not res.success
    res = client.call("snake_z", "stop")
    assert not res.success and "unknown snake" in res.message
    n = len(client.trajs["snake_a"])
    client.wait_count("snake_a", n + 3)
    assert client.gait["snake_a"] == "linear_progression"
    check_continuous(client.trajs["snake_a"])
    assert len(client.trajs["snake_b"]) == 0


def test_same_gait_and_speed_is_a_no_op(node):
    client, _ = node
    res = client.call("snake_a", "linear_progression", 1.0)
    assert res.success and "already" in res.message


def test_speed_change_is_continuous(node):
    client, _ = node
    n = len(client.trajs["snake_a"])
    res = client.call("snake_a", "linear_progression", 2.0)
    assert res.success, res.message
    client.wait_count("snake_a", n + 5)
    msgs = client.trajs["snake_a"]
    for m in msgs[n:]:
        check_well_formed(m, "snake_a")
    check_continuous(msgs)


def test_switching_gait_blends(node):
    client, _ = node
    n = len(client.trajs["snake_a"])
    res = client.call("snake_a", "rolling", 1.0)
    assert res.success, res.message
    client.spin_until(lambda: client.gait["snake_a"] == "rolling", 5.0, "/gait = rolling")
    client.wait_count("snake_a", n + 8)
    msgs = client.trajs["snake_a"]
    for m in msgs[n:]:
        check_well_formed(m, "snake_a")
    check_continuous(msgs)


def test_second_snake_independent(node):
    client, _ = node
    res = client.call("snake_b", "sidewinding", 0.5)
    assert res.success, res.message
    client.wait_count("snake_b", 4)
    msgs = client.trajs["snake_b"]
    for m in msgs:
        check_well_formed(m, "snake_b")
    assert np.allclose(arrays(msgs[0])[1][0], START_POSE["snake_b"])
    check_continuous(msgs)
    assert client.gait["snake_a"] == "rolling"


def test_stop_freezes_then_silence(node):
    client, _ = node
    for snake in ("snake_a", "snake_b"):
        n = len(client.trajs[snake])
        res = client.call(snake, "stop")
        assert res.success, res.message
        client.spin_until(lambda: client.gait[snake] == "stop", 5.0, f"{snake} /gait = stop")
        client.spin_for(6 * PERIOD)
        msgs = client.trajs[snake]
        assert len(msgs) > n
        last = msgs[-1]
        t, pos, vel = arrays(last)
        assert len(t) == 1 and np.allclose(vel, 0.0)  # one point: hold the pose
        # stamped 0: held from the driver's now (a point at 0 s stamped with the gait's
        # clock would end in the past on the driver's clock, and be refused)
        assert stamp(last) == 0.0
        check_well_formed(last, snake)
        check_continuous(msgs[:-1])
        prev = msgs[-2]  # the hold is a pose of the stream it ends
        gap = min(np.max(np.abs(evaluate(prev, dt) - pos[0]))
                  for dt in np.linspace(0.0, HORIZON, 400))
        assert gap < 5e-3, gap
        count = len(msgs)
        client.spin_for(5 * PERIOD)
        assert len(client.trajs[snake]) == count  # nothing after the freeze
        res = client.call(snake, "")
        assert res.success and "already stopped" in res.message


def test_restart_after_stop(node):
    client, _ = node
    n = len(client.trajs["snake_a"])
    res = client.call("snake_a", "lateral_undulation", 1.0)
    assert res.success, res.message
    client.wait_count("snake_a", n + 3)
    check_well_formed(client.trajs["snake_a"][n], "snake_a")
    assert client.call("snake_a", "stop").success


def test_start_waits_for_the_pose(node):
    client, _ = node
    res = client.call("snake_c", "rolling", 1.0)
    assert res.success and "joint_states" in res.message, res.message
    client.spin_for(3 * PERIOD)
    assert len(client.trajs["snake_c"]) == 0
    client.poses["snake_c"] = np.full(7, -0.2)
    client.wait_count("snake_c", 3)
    msgs = client.trajs["snake_c"]
    assert np.allclose(arrays(msgs[0])[1][0], -0.2)
    for m in msgs:
        check_well_formed(m, "snake_c")
    assert client.call("snake_c", "stop").success


def test_a_start_begins_on_the_drivers_clock_when_this_nodes_lags(node):
    """A loaded run at real_time_factor 0: the gait node's /clock lagged the driver's by a
    second, its crawl started 0.9 s in the past by the driver's clock, and the driver
    refused the start and every message after it. A start from rest begins start_lead
    after the later of the node's clock and the joint states' stamps (a stamp more than
    5 s ahead is of something else, and not followed)."""
    client, _ = node
    for ahead, want in ((1.5, 1.5), (30.0, 0.0)):
        client.ahead["snake_c"] = ahead
        n = len(client.published["snake_c"])
        client.spin_until(lambda: len(client.published["snake_c"]) > n + 2, 5.0,
                          "joint states stamped ahead")
        before = len(client.trajs["snake_c"])
        now = client.node.get_clock().now().nanoseconds * 1e-9
        assert client.call("snake_c", "rolling", 1.0).success
        client.wait_count("snake_c", before + 1)
        first = client.trajs["snake_c"][before]
        assert stamp(first) - now == pytest.approx(want + LEAD, abs=0.5), (ahead, LEAD)
        assert client.call("snake_c", "stop").success
    client.ahead["snake_c"] = 0.0


def test_a_start_time_is_not_taken_from_joint_states_stamped_far_ahead(node):
    """A review: joint states faked 1000 s ahead of the clock set a timed start's instant,
    and the stream that followed, stamped 1000 s ahead, was refused by the driver. Such a
    joint state is not taken for the start: the first one stamped near the clock is."""
    client, _ = node
    client.ahead["snake_c"] = 1000.0
    start = client.node.get_clock().now().nanoseconds * 1e-9 + 0.5
    res = client.call("snake_c", "rolling", 1.0, start=start)
    assert res.success, res.message
    n = len(client.published["snake_c"])
    client.spin_until(lambda: len(client.published["snake_c"]) > n + 15, 10.0,
                      "joint states stamped far ahead, past the start")
    assert client.gait["snake_c"] != "rolling"  # not started from those
    client.ahead["snake_c"] = 0.0
    client.spin_until(lambda: client.gait["snake_c"] == "rolling", 10.0, "the start")
    assert client.call("snake_c", "stop").success


def test_a_start_time_starts_from_the_pose_of_that_instant(node):
    """The blend starts start_lead after the first joint states
    stamped at or after the start, from their pose; the first message is stamped then."""
    client, _ = node
    now = client.node.get_clock().now().nanoseconds * 1e-9
    for start, speed, gait, words in (
            (now - 1.0, 1.0, "rolling", ["is not after the gait node's clock"]),
            (now + 7200.0, 1.0, "rolling", ["more than 3600 s", "another clock"]),
            (now + 1.0, 1.0, "biped_walk", ["a start time is for the snake gaits"])):
        res = client.call("snake_b", gait, speed, start=start)
        assert not res.success and all(w in res.message for w in words), res.message
    n = len(client.trajs["snake_b"])
    start = client.node.get_clock().now().nanoseconds * 1e-9 + 0.5
    res = client.call("snake_b", "sidewinding", 1.0, start=start)
    assert res.success and f"starts at {start:.3f} s" in res.message, res.message

    def ramp():  # each joint state another pose: the one taken is known by its stamp
        client.poses["snake_b"] = np.full(7, 0.2 + 1e-3 * len(client.published["snake_b"]))
        return len(client.trajs["snake_b"]) > n

    client.spin_until(ramp, 10.0, "the first trajectory after the start")
    client.poses["snake_b"] = START_POSE["snake_b"]
    first = client.trajs["snake_b"][n]
    taken, pose = next((t, q) for t, q in client.published["snake_b"] if t >= start)
    assert stamp(first) == pytest.approx(taken + LEAD, abs=1e-6)
    assert np.allclose(arrays(first)[1][0], pose)
    check_well_formed(first, "snake_b")
    res = client.call("snake_b", "rolling", 1.0, start=start + 10.0)
    assert not res.success and "stop it first" in res.message, res.message
    assert client.call("snake_b", "stop").success


@pytest.mark.parametrize("args, words", [
    ({"gaits.rolling.ax_deg": 200.0}, ["rolling", "joint limit"]),
    ({"gaits.crawl.ax_deg": 10.0}, ["unknown gaits", "crawl"]),
    ({"gaits.rolling.amp": 1.0}, ["unknown parameter", "amp"]),
    ({"horizon": 0.05}, ["horizon"]),
    ({"snakes": ["snake_a", "snake_a"]}, ["duplicates"]),
])
def test_bad_config_exits_non_zero(tmp_path, args, words):
    proc = rosproc.start_node("gait", params=args, log_dir=tmp_path)
    try:
        code = proc.wait_exit(30)
    finally:
        proc.stop()
    text = proc.log_text()
    assert code == 2, text
    for w in words:
        assert w in text, text


def test_hostile_names_come_back_bounded(node):
    """Issue 10, case 9: a 1 MB name is refused and named in a few dozen characters."""
    client, proc = node
    huge = "x" * 1_000_000
    for snake, gait, what in ((huge, "rolling", "unknown snake"),
                              ("snake_a", huge, "unknown gait")):
        res = client.call(snake, gait, 1.0)
        assert not res.success and what in res.message
        assert "(1000000 characters)" in res.message and len(res.message) < 400
    line = proc.wait_for_log(r"/set_gait .*unknown gait.*", 10.0)
    assert len(line.group(0)) < 1000  # the log line is bounded too


def test_heartbeat_and_parameters_read_at_start(node):
    """The latched /<snake>/gait is republished every half second of the steady clock (the
    mode manager watches it: a dead gait node is noticed); parameters read at start,
    use_sim_time among them, are refused at runtime with the reason (case 6)."""
    client, _ = node
    beats = []
    sub = client.node.create_subscription(String, "/snake_c/gait", beats.append, 10)
    try:
        t0 = time.monotonic()
        client.spin_until(lambda: len(beats) >= 4, 10.0, "4 heartbeats")
        assert time.monotonic() - t0 > 1.0  # at 2 Hz, not a burst
        assert all(b.data == "stop" for b in beats)
    finally:
        client.node.destroy_subscription(sub)
    for name, value in (("use_sim_time", True), ("publish_period", 0.2),
                        ("snakes", ["snake_a"])):
        (r,) = rosproc.set_parameters(client.ros, "gait", {name: value})
        assert not r.successful and f"{name} is read at start" in r.reason, r.reason


def test_a_snake_in_fault_is_sent_nothing_more(node):
    """A snake the mode manager reports in fault: its gait stops and nothing more is sent
    to it (the mode manager holds its pose; a gait node stalled through the fault played
    on from where its plan was, a review found); the other snakes' gaits go on."""
    client, _ = node
    for s in ("snake_a", "snake_b"):
        res = client.call(s, "linear_progression", 1.0)
        assert res.success, res.message
    n = {s: len(client.trajs[s]) for s in SNAKES}
    client.spin_until(lambda: all(len(client.trajs[s]) > n[s] + 2 for s in ("snake_a", "snake_b")),
                      10.0, "both streaming")
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = client.node.create_publisher(ModeState, "/mode_state", latched)
    try:
        pub.publish(ModeState(snakes=list(SNAKES), modes=["fault", "snake", "snake"]))
        client.spin_until(lambda: client.gait["snake_a"] == "stop", 5.0, "snake_a /gait = stop")
        client.spin_for(2 * PERIOD)  # one sent before the stop may still be on its way
        count_a, count_b = len(client.trajs["snake_a"]), len(client.trajs["snake_b"])
        client.spin_for(6 * PERIOD)
        assert len(client.trajs["snake_a"]) == count_a  # nothing, not even a hold
        assert len(client.trajs["snake_b"]) > count_b and client.gait["snake_b"] != "stop"
        res = client.call("snake_a", "linear_progression", 1.0)
        assert not res.success and "fault" in res.message, res.message
    finally:
        pub.publish(ModeState(snakes=list(SNAKES), modes=["snake"] * len(SNAKES)))
        client.call("snake_b", "stop")
        client.node.destroy_publisher(pub)


def test_after_a_stall_the_stream_waits_for_the_modes(node):
    """The gait node stopped (SIGSTOP) for longer than STALL while its snake faulted: once
    it runs again it streams nothing before it has read /mode_state, so the snake is sent
    nothing (its timer would run before the subscription, and play on from its plan)."""
    client, proc = node
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = client.node.create_publisher(ModeState, "/mode_state", latched)
    try:
        pub.publish(ModeState(snakes=list(SNAKES), modes=["snake"] * len(SNAKES)))
        res = client.call("snake_a", "linear_progression", 1.0)
        assert res.success, res.message
        n = len(client.trajs["snake_a"])
        client.spin_until(lambda: len(client.trajs["snake_a"]) > n + 2
                          and client.gait["snake_a"] == "linear_progression", 10.0, "streaming")
        t_stop = client.node.get_clock().now().nanoseconds * 1e-9
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            pub.publish(ModeState(snakes=list(SNAKES), modes=["fault", "snake", "snake"]))
            client.spin_for(1.5)  # > STALL; what was sent before the stop comes in
            count = len(client.trajs["snake_a"])
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        client.spin_until(lambda: client.gait["snake_a"] == "stop", 10.0, "snake_a /gait = stop")
        client.spin_for(4 * PERIOD)
        # a message the node was publishing when it was stopped goes out after it resumes (a
        # loaded run); one planned after the stall would be stamped after it
        late = [stamp(m) - t_stop for m in client.trajs["snake_a"][count:]]
        assert all(t < 0.5 for t in late), f"streamed after the stall: {late}"
        client.spin_until(lambda: "streaming again after the next /mode_state"
                          in proc.log_text(), 5.0, "the stall in the log")
    finally:
        pub.publish(ModeState(snakes=list(SNAKES), modes=["snake"] * len(SNAKES)))
        client.node.destroy_publisher(pub)


def test_a_silent_mode_manager_refuses_legged_gaits_and_leaves_the_snake_gaits(node):
    """A mode manager that fell silent (SIGSTOP, killed) for MODES_SILENT s: a legged gait
    is refused with the reason (a walk stops: test_node_gait_legged), a snake gait starts."""
    client, proc = node
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = client.node.create_publisher(ModeState, "/mode_state", latched)
    try:
        said = proc.log_text().count("no /mode_state for")  # (after earlier tests' modes)
        pub.publish(ModeState(snakes=list(SNAKES), modes=["biped", "snake", "snake"]))
        client.spin_until(lambda: proc.log_text().count("no /mode_state for") > said, 10.0,
                          "the silence in the log")
        res = client.call("snake_a", "biped_walk", 1.0)
        assert not res.success and "the mode manager is stopped or gone" in res.message, \
            res.message
        res = client.call("snake_b", "linear_progression", 1.0)
        assert res.success, res.message
        assert client.call("snake_b", "stop").success
    finally:
        pub.publish(ModeState(snakes=list(SNAKES), modes=["snake"] * len(SNAKES)))
        client.node.destroy_publisher(pub)
