"""The gait node's drive as a process: cmd_vel per agent, refusals, the non-finite drop,
the saturation report, the blend of a new command, the timeout, and odometry.

The node runs on the wall clock; this test plays the drivers (joint states that follow the
published trajectories) and, where a test needs one, the mode manager (a latched
/mode_state). One node for the module (its start-up is most of the cost).
"""

import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from geometry_msgs.msg import Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState  # noqa: E402
from requbis_msgs.srv import SetGait  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from requbis_ros.core import creep, model  # noqa: E402
from requbis_ros.core import drive as dv  # noqa: E402
from requbis_ros.core import odometry as odo  # noqa: E402
from requbis_ros.core import quadruped as qd  # noqa: E402

SNAKES = ("snake_a", "snake_b")
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# the node latches its status with depth 1; the test reads every one of them (a reader of
# depth 1 keeps only the newest of two that arrive between two spins)
STATUS_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
TIMEOUT = 0.5
PERIOD = 0.1


def stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def twist(vx=0.0, vy=0.0, wz=0.0, **extra) -> Twist:
    m = Twist()
    m.linear.x, m.linear.y, m.angular.z = float(vx), float(vy), float(wz)
    for k, v in extra.items():
        part, axis = k.split("_")
        setattr(getattr(m, part), axis, float(v))
    return m


def yaw(msg: Odometry) -> float:
    o = msg.pose.pose.orientation
    return 2.0 * math.atan2(o.z, o.w)


class Robot:
    def __init__(self):
        self.ros = rosproc.RosClient("drive_client")
        n = self.ros.node
        self.q = {s: np.zeros(7) for s in SNAKES}
        self.trajs = {s: self.ros.subscribe(f"/{s}/joint_trajectory", JointTrajectory)
                      for s in SNAKES}
        self.first_points = {s: [] for s in SNAKES}  # (stamp, positions) of every trajectory
        self.gait = {s: None for s in SNAKES}
        self.status, self.limited, self.odom, self.cmd = {}, {}, {}, {}
        for a in SNAKES + ("quadruped",):
            self.status[a] = self.ros.subscribe(f"/{a}/drive_status", String, STATUS_QOS)
            self.limited[a] = self.ros.subscribe(f"/{a}/cmd_vel_limited", Twist, LATCHED)
            self.odom[a] = self.ros.subscribe(f"/{a}/odom", Odometry)
            self.cmd[a] = n.create_publisher(Twist, f"/{a}/cmd_vel", 10)
        self.gait_log = {s: [] for s in SNAKES}  # (wall s received, gait): every change
        for s in SNAKES:
            n.create_subscription(String, f"/{s}/gait", self._gait_cb(s), QoSProfile(
                depth=10, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL))  # (keeps a change between takes)
        self.js = {s: n.create_publisher(JointState, f"/{s}/joint_states", 10) for s in SNAKES}
        self.mode_pub = n.create_publisher(ModeState, "/mode_state", LATCHED)
        self.mode_msg, self._mode_sent = None, 0.0  # /mode_state, resent every second
        self.cli = n.create_client(SetGait, "/set_gait")
        self._seen = {s: 0 for s in SNAKES}
        n.create_timer(0.05, self._tick)
        self.procs = []

    def _gait_cb(self, s):
        def cb(m):
            self.gait[s] = m.data
            if not self.gait_log[s] or self.gait_log[s][-1][1] != m.data:
                self.gait_log[s].append((time.monotonic(), m.data))
        return cb

    def _tick(self):  # the joints follow the first point of the latest trajectory
        if self.mode_msg is not None and time.monotonic() - self._mode_sent >= 1.0:
            self.mode_pub.publish(self.mode_msg)
            self._mode_sent = time.monotonic()
        for s in SNAKES:
            inbox = self.trajs[s]
            if inbox.count > self._seen[s]:
                for m in inbox.since(self._seen[s]):
                    self.first_points[s].append((stamp(m), np.array(m.points[0].positions)))
                self._seen[s] = inbox.count
                self.q[s] = self.first_points[s][-1][1]
            self.js[s].publish(JointState(name=model.joint_names(s),
                                          position=[float(v) for v in self.q[s]]))

    def spin_until(self, cond, timeout=15.0, what="condition"):
        return self.ros.spin_until(cond, timeout, what, procs=self.procs)

    def spin_for(self, seconds):
        wall = time.monotonic
        end = wall() + seconds
        while wall() < end:
            self.ros.spin_once(0.02)

    def send(self, agent, msg):
        self.cmd[agent].publish(msg)

    def drain(self, agent) -> int:
        """Wait until every command sent to ``agent`` so far has been handled; the status
        count after it. A non-finite Twist is the marker: the node drops it and says so,
        and one topic's messages are handled in order (/mode_state, another topic, is not
        ordered with them: a command sent before a mode change may be handled after it)."""
        n = self.status[agent].count
        self.send(agent, twist(vx=math.nan))
        self.status_after(agent, n, ["dropped", "linear.x = nan"])
        return self.status[agent].count

    def handled(self, agent, msg) -> list[str]:
        """Send ``msg`` and return every status it caused (up to the drain marker)."""
        n = self.drain(agent)
        self.send(agent, msg)
        m = self.drain(agent)
        return [x.data for x in self.status[agent].since(n)][:m - n - 1]

    def status_after(self, agent, n, words, timeout=15.0):
        """The first drive_status after the n-th that has every one of ``words``."""
        def found():
            for m in self.status[agent].since(n):
                if all(w in m.data for w in words):
                    return m.data
            return None
        return self.spin_until(found, timeout, f"/{agent}/drive_status with {words}")

    def modes(self, *modes):
        """/mode_state now and every second after, as a mode manager sends it (a gait
        node stops the legged gaits when it falls silent)."""
        self.mode_msg = ModeState(snakes=list(SNAKES), modes=list(modes))
        self.mode_pub.publish(self.mode_msg)
        self._mode_sent = time.monotonic()

    def call(self, snake, gait, speed=1.0):
        fut = self.cli.call_async(SetGait.Request(snake=snake, gait=gait, speed=speed))
        self.spin_until(fut.done, 10, f"/set_gait {snake} {gait}")
        return fut.result()

    def keep_driving(self, agent, msg, seconds):
        """Send ``msg`` at 10 Hz for ``seconds`` of wall time (a teleop's stream)."""
        wall = time.monotonic
        end = wall() + seconds
        nxt = 0.0
        while wall() < end:
            if wall() >= nxt:
                self.send(agent, msg)
                nxt = wall() + 0.1
            self.ros.spin_once(0.02)


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    proc = rosproc.start_node(
        "gait", params={"snakes": list(SNAKES), "cmd_vel_timeout": TIMEOUT,
                        "publish_period": PERIOD},
        log_dir=tmp_path_factory.mktemp("drive"))
    r = Robot()
    r.procs = [proc]
    try:
        r.spin_until(r.cli.service_is_ready, 30, "/set_gait")
        for pub in list(r.js.values()) + list(r.cmd.values()):
            r.ros.wait_for_subscribers(pub, timeout=30, procs=[proc])
        r.spin_until(lambda: all(r.gait[s] == "stop" for s in SNAKES), 10, "latched stop")
        r.spin_until(lambda: all(r.odom[s].count > 0 for s in SNAKES), 15, "odom")
        r.proc = proc
        yield r
    finally:
        r.ros.close()
        assert proc.stop() == 0, proc.describe()


def test_odometry_at_rest_has_the_frames_and_stays(robot):
    robot.spin_until(lambda: robot.odom["snake_a"].count >= 2, what="two odometry messages")
    m = robot.odom["snake_a"].last  # (the first has no interval, so no velocity measured)
    assert m.header.frame_id == "odom" and m.child_frame_id == "snake_a_base"
    assert robot.odom["snake_b"].last.child_frame_id == "snake_b_base"
    assert (m.pose.pose.position.x, m.pose.pose.position.y, yaw(m)) == (0.0, 0.0, 0.0)
    # covariances: nothing driven yet, so the pose's x, y, yaw all but 0, the twist's what
    # the encoders resolve; z, roll, pitch unobserved
    for cov in (m.pose.covariance, m.twist.covariance):
        assert [cov[i] for i in (14, 21, 28)] == [1e6] * 3
        assert all(v == 0.0 for i, v in enumerate(cov) if i % 7)
    assert 0.0 < m.pose.covariance[0] == m.pose.covariance[7] < 1e-9
    assert 0.0 < m.pose.covariance[35] < 1e-9
    exy, eyaw = odo.ENCODER_POSE_VAR  # over an interval of at most 0.2 s
    assert 2 * exy / 0.2 ** 2 <= m.twist.covariance[0] == m.twist.covariance[7] < 1.0
    assert 2 * eyaw / 0.2 ** 2 <= m.twist.covariance[35] < 1.0
    assert robot.odom["quadruped"].count == 0  # not joined: no quadruped odometry
    assert robot.trajs["snake_a"].count == robot.trajs["snake_b"].count == 0


def test_non_finite_command_is_dropped_and_changes_nothing(robot):
    n = robot.status["snake_a"].count
    robot.send("snake_a", twist(vx=math.nan))
    text = robot.status_after("snake_a", n, ["dropped", "linear.x = nan", "not finite"])
    assert text.startswith("dropped")
    robot.send("snake_a", twist(vx=0.02, angular_x=math.inf))
    robot.status_after("snake_a", n + 1, ["dropped", "angular.x = inf"])
    robot.spin_for(3 * PERIOD)
    assert robot.trajs["snake_a"].count == 0 and robot.gait["snake_a"] == "stop"
    assert robot.proc.find_log("cmd_vel dropped") is not None


def test_refusals_say_why_once_and_change_nothing(robot):
    log0 = robot.proc.log_offset()
    n = robot.status["snake_a"].count
    for _ in range(5):  # a teleop repeats its command: the reason is logged once
        robot.send("snake_a", twist(wz=0.2))
        robot.spin_for(0.05)
    text = robot.status_after("snake_a", n, ["refused", "cannot turn in place"])
    assert "tightest radius" in text
    robot.spin_for(3 * PERIOD)
    assert robot.proc.log_text()[log0:].count("cannot turn in place") == 1
    # the quadruped without a mode manager saying the snakes are joined
    n = robot.status["quadruped"].count
    robot.send("quadruped", twist(vx=0.005))
    robot.status_after("quadruped", n, ["refused", "no mode manager reports the snakes joined"])
    # a snake in a transition, in fault, joined: refused, never queued
    def probe(words):  # a turn in place is refused in every mode: the reason names the mode
        n = robot.status["snake_a"].count
        robot.spin_until(lambda: (robot.send("snake_a", twist(wz=0.2)) or any(
            all(w in m.data for w in words) for m in robot.status["snake_a"].since(n))), 10,
            f"a refusal with {words}")
    for mode, words in (("transition", ["in transition", "not queued"]),
                        ("fault", ["in fault"]),
                        ("quadruped", ["joined as a quadruped", "/quadruped/cmd_vel"])):
        robot.modes(mode, "snake")
        probe(words)
        said = robot.handled("snake_a", twist(vx=0.02))  # what it would do in snake mode
        assert len(said) == 1 and all(w in said[0] for w in words), said
    robot.modes("snake", "snake")
    probe(["cannot turn in place"])
    robot.spin_for(5 * PERIOD)  # the refused command does not start when the mode allows
    assert robot.trajs["snake_a"].count == 0 and robot.gait["snake_a"] == "stop"
    # /set_gait keeps working beside the drive: a gait it plays refuses cmd_vel
    assert robot.call("snake_b", "linear_progression").success
    n = robot.status["snake_b"].count
    robot.send("snake_b", twist(vx=0.02))
    robot.status_after("snake_b", n, ["refused", "moved by /set_gait (linear_progression)"])
    assert robot.call("snake_b", "stop").success
    robot.spin_until(lambda: robot.gait["snake_b"] == "stop", 10, "snake_b stopped")


def test_saturation_is_published_and_the_timeout_stops(robot):
    n = robot.status["snake_b"].count
    nl = robot.limited["snake_b"].count
    t_pub = time.monotonic()
    n_gait = len(robot.gait_log["snake_b"])
    robot.send("snake_b", twist(vx=1.0))
    text = robot.status_after("snake_b", n, ["driving crawl", "limited: linear.x +1 ->"])
    robot.spin_until(lambda: robot.limited["snake_b"].count > nl, 10, "cmd_vel_limited")
    lim = robot.limited["snake_b"].last
    top = dv.SnakeDrive().plan(dv.Twist(1.0)).expected.vx
    assert lim.linear.x == pytest.approx(top, rel=1e-6) and 0.03 < lim.linear.x < 0.1, text
    # one command and no more: it drives, then stops by itself as /set_gait stop does
    # (/<snake>/gait is latched with depth 1: the history, not the last, shows both)
    robot.spin_until(lambda: [g for _, g in robot.gait_log["snake_b"][n_gait:]][-2:] == [
        "drive_crawl", "stop"], 10, "/snake_b/gait drive_crawl, then stop")
    t_stop = robot.gait_log["snake_b"][-1][0]
    # the stop's hold: one point (it may come after /snake_b/gait: two topics, no order)
    robot.spin_until(lambda: len(robot.trajs["snake_b"].last.points) == 1, 10, "the hold")
    # and the status saying why (a third topic: it may come after both)
    robot.spin_until(lambda: "no cmd_vel for 0.5 s" in robot.status["snake_b"].last.data, 10,
                     "the status: no cmd_vel for 0.5 s")
    assert t_stop - t_pub >= TIMEOUT  # not before the timeout (the node's clock: wall)


def test_drive_blends_a_turn_in_within_a_cycle_and_odometry_follows(robot):
    drive = dv.SnakeDrive()
    straight, turn = dv.Twist(0.03), dv.Twist(0.03, 0.0, 0.1)
    p_straight, p_turn = drive.plan(straight), drive.plan(turn)
    assert p_turn.params.bias > np.radians(5)  # the hand-picked command steers clearly
    x0 = robot.odom["snake_a"].last.pose.pose.position.x
    var0 = robot.odom["snake_a"].last.pose.covariance[0]
    n_start = len(robot.first_points["snake_a"])
    robot.keep_driving("snake_a", twist(vx=0.03), 3.0)
    o = robot.odom["snake_a"].last
    assert o.pose.pose.position.x - x0 > 0.02, o.pose.pose  # forward: +x (REP 103)
    assert abs(o.pose.pose.position.y) < 0.02 and abs(yaw(o)) < 0.05
    assert o.twist.twist.linear.x > 0.01
    # the variance grew by the calibration's rate per metre driven (straight: the path is
    # about the displacement); the twist's is that of its last step
    rate = dv.Calibration.load().snake_noise(("crawl", "roll")).xy_per_m
    grown = (o.pose.covariance[0] - var0) / (rate * (o.pose.pose.position.x - x0))
    assert 0.99 < grown < 1.3, grown
    assert o.pose.covariance[7] == o.pose.covariance[0] and o.pose.covariance[14] == 1e6
    assert 0.0 < o.twist.covariance[0] < 1.0 and o.twist.covariance[21] == 1e6
    n_change = len(robot.first_points["snake_a"])
    t_change = robot.ros.node.get_clock().now().nanoseconds * 1e-9
    yaw0 = yaw(o)
    cycle = p_turn.params.period() / max(p_turn.speed, p_straight.speed)  # the ramp
    full = p_turn.params.period() / p_turn.speed  # one cycle of the new wave
    robot.keep_driving("snake_a", twist(vx=0.03, wz=0.1), 1.3 * cycle + full + 0.3)
    lim = robot.limited["snake_a"].last
    assert lim.angular.z == pytest.approx(p_turn.expected.wz, rel=1e-6)
    pts = [p for p in robot.first_points["snake_a"][n_start:] if p[0] > 0]  # (holds: stamp 0)
    n_change -= n_start + sum(1 for p in robot.first_points["snake_a"][n_start:n_change]
                              if p[0] <= 0)
    # continuous: each trajectory starts where the one before was heading (velocity limits)
    q = np.array([p for _, p in pts])
    ts = np.array([t for t, _ in pts])
    assert np.all(np.abs(np.diff(q, axis=0)) <= model.velocity_limits() * np.diff(ts)[:, None]
                  * 1.5 + 1e-3)
    # before the change the lateral joints swing about 0, one cycle after it about the bias
    before = q[max(0, n_change - 25):n_change]
    window = (ts > t_change + 1.3 * cycle) & (ts <= t_change + 1.3 * cycle + full)
    after = q[window & (np.arange(len(ts)) >= n_change)]
    assert abs(np.degrees(before[:, 2].mean())) < 3.0
    assert len(after) >= 20
    bias = np.degrees(p_turn.params.bias)
    assert np.degrees(after[:, 2].mean()) == pytest.approx(bias, abs=2.5)
    assert np.degrees(after[:, 4].mean()) == pytest.approx(bias, abs=2.5)
    # and the odometry turns counter-clockwise for +angular.z (REP 103)
    o = robot.odom["snake_a"].last
    assert yaw(o) - yaw0 > 0.1, (yaw(o), yaw0)
    assert o.twist.twist.angular.z > 0.02
    assert o.pose.covariance[35] > 1e-9  # the yaw's variance grew with the distance
    robot.spin_until(lambda: robot.gait["snake_a"] == "stop", 10, "the timeout's stop")


def test_quadruped_drive_needs_the_joined_mode_and_plans_a_checked_stride(robot):
    robot.spin_until(lambda: robot.gait["snake_a"] == robot.gait["snake_b"] == "stop", 10,
                     "the snakes stopped")
    robot.spin_for(3 * PERIOD)  # (a last hold on its way)
    home = creep.home_pose(creep.CreepParams())
    robot.q = {s: home[r].copy() for s, r in zip(SNAKES, qd.SNAKES)}
    robot.modes("quadruped", "quadruped")
    robot.spin_until(lambda: robot.odom["quadruped"].count > 0, 10, "/quadruped/odom")
    assert robot.odom["quadruped"].last.child_frame_id == "quadruped_base"
    n = robot.status["quadruped"].count
    na = robot.trajs["snake_a"].count
    nb = robot.trajs["snake_b"].count

    def started():
        robot.send("quadruped", twist(vx=0.004))
        return any("driving drive_creep" in m.data for m in robot.status["quadruped"].since(n))
    # the first stride of a shape is model-checked in the planning process (seconds)
    robot.spin_until(started, 120, "the checked stride")
    assert any("planning quadruped" in m.data for m in robot.status["quadruped"].since(n))
    robot.spin_until(lambda: robot.trajs["snake_a"].count > na + 3
                     and robot.trajs["snake_b"].count > nb + 3, 10, "both snakes driven")
    a, b = robot.trajs["snake_a"].last, robot.trajs["snake_b"].last
    assert a.header.stamp == b.header.stamp
    assert robot.gait["snake_a"] == robot.gait["snake_b"] == "drive_creep"
    lim = robot.limited["quadruped"].last
    assert lim.linear.x == pytest.approx(0.004, rel=0.05) and abs(lim.angular.z) < 1e-4
    # a snake's own cmd_vel is refused while joined
    ns = robot.status["snake_a"].count
    robot.send("snake_a", twist(vx=0.02))
    robot.status_after("snake_a", ns, ["refused", "joined as a quadruped"])
    # no more commands: it stops at the stride's end (the home pose), as announced
    robot.status_after("quadruped", n, ["stopping", "no cmd_vel for 0.5 s", "cycle's end"])
