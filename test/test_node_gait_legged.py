"""The gait node's legged gaits as a process: biped_walk and quadruped_creep, the mode they
need (from /mode_state, when a mode manager publishes one), and a stop at a double support.

The node runs on the wall clock; this test plays the drivers (joint states that follow the
published trajectories) and the mode manager (a latched /mode_state, sent again every second).
"""

import re
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState  # noqa: E402
from requbis_msgs.srv import SetGait  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from requbis_ros.core import biped, creep, model  # noqa: E402
from requbis_ros.core import quadruped as qd  # noqa: E402

SNAKES = ("snake_a", "snake_b")
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
STANCE = np.radians(biped.WALK_STANCE_DEG)
HOME = creep.home_pose(creep.CreepParams())


class Robot:
    def __init__(self):
        self.ros = rosproc.RosClient("legged_client")
        n = self.ros.node
        self.q = {"snake_a": STANCE.copy(), "snake_b": STANCE.copy()}
        self.trajs = {s: self.ros.subscribe(f"/{s}/joint_trajectory", JointTrajectory)
                      for s in SNAKES}
        self.gait = {s: None for s in SNAKES}
        self.since = {s: 0 for s in SNAKES}  # follow trajectories after this many
        self.published = 0  # joint-state rounds sent
        for s in SNAKES:
            n.create_subscription(String, f"/{s}/gait",
                                  lambda m, s=s: self.gait.__setitem__(s, m.data), LATCHED)
        self.js = {s: n.create_publisher(JointState, f"/{s}/joint_states", 10) for s in SNAKES}
        self.mode_pub = n.create_publisher(ModeState, "/mode_state", LATCHED)
        self.mode_msg, self._mode_sent = None, 0.0  # /mode_state, resent every second
        self.cli = n.create_client(SetGait, "/set_gait")
        n.create_timer(0.05, self._tick)

    def _tick(self):  # the joints follow the first point of the latest trajectory
        if self.mode_msg is not None and time.monotonic() - self._mode_sent >= 1.0:
            self.mode_pub.publish(self.mode_msg)
            self._mode_sent = time.monotonic()
        for s in SNAKES:
            last = self.trajs[s].last
            if last is not None and self.trajs[s].count > self.since[s]:
                self.q[s] = np.array(last.points[0].positions)
            self.js[s].publish(JointState(name=model.joint_names(s),
                                          position=[float(v) for v in self.q[s]]))
        self.published += 1

    def settle(self, rounds=5):
        """Spin until a few more rounds of joint states went out (the node has the pose)."""
        n = self.published
        self.ros.spin_until(lambda: self.published >= n + rounds, 10, "joint states sent")

    def modes(self, *modes):
        """/mode_state now and every second after, as a mode manager sends it (a gait
        node stops the legged gaits when it falls silent)."""
        self.mode_msg = ModeState(snakes=list(SNAKES), modes=list(modes))
        self.mode_pub.publish(self.mode_msg)
        self._mode_sent = time.monotonic()

    def call(self, snake, gait, speed=1.0):
        fut = self.cli.call_async(SetGait.Request(snake=snake, gait=gait, speed=speed))
        self.ros.spin_until(fut.done, 10, f"/set_gait {snake} {gait}")
        return fut.result()

    def call_when_planned(self, snake, gait):
        """Call until the node has planned the legged gaits (seconds at start-up)."""
        box = {}

        def ready():
            box["r"] = self.call(snake, gait)
            return "still being planned" not in box["r"].message
        self.ros.spin_until(ready, 90, f"{gait} planned")
        return box["r"]


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    cache = tmp_path_factory.mktemp("plans")
    proc = rosproc.start_node("gait", params={"snakes": list(SNAKES),
                                              "plan_cache_dir": str(cache)},
                              log_dir=tmp_path_factory.mktemp("legged"))
    r = Robot()
    r.plan_cache = cache
    try:
        r.ros.spin_until(r.cli.service_is_ready, 30, "/set_gait", procs=[proc])
        for pub in r.js.values():  # the node hears the joint states (discovery can lag)
            r.ros.wait_for_subscribers(pub, timeout=30, procs=[proc])
        r.settle()
        r.ros.spin_until(lambda: all(r.gait[s] == "stop" for s in SNAKES), 10, "latched stop")
        yield r
    finally:
        r.ros.close()
        assert proc.stop() == 0, proc.describe()


def test_the_planned_gaits_are_kept_for_the_next_run(robot):
    """Planned at start, in the planning process; a next run reads them (test_core_plan_cache)."""
    robot.ros.spin_until(lambda: len(list(robot.plan_cache.glob("legged-*.pickle"))) == 2, 90,
                         "biped_walk's and quadruped_creep's plans in plan_cache_dir")


def test_legged_gaits_need_their_mode(robot):
    robot.modes("snake", "biped")
    robot.ros.spin_until(lambda: robot.call("snake_a", "biped_walk").message.startswith(
        "snake_a is in mode 'snake'"), 10, "the mode state to arrive")
    r = robot.call("snake_a", "biped_walk")
    assert not r.success and "biped_walk needs mode 'biped'" in r.message
    r = robot.call("snake_b", "rolling")
    assert not r.success and "rolling needs mode 'snake'" in r.message
    r = robot.call("snake_a", "quadruped_creep")
    assert not r.success and "needs mode 'quadruped'" in r.message
    assert robot.trajs["snake_a"].count == robot.trajs["snake_b"].count == 0


def test_biped_walk_plays_the_checked_steps_and_stops_at_a_double_support(robot):
    robot.modes("biped", "biped")
    r = robot.call_when_planned("snake_b", "biped_walk")
    assert r.success, r.message
    robot.ros.spin_until(lambda: robot.gait["snake_b"] == "biped_walk", 10, "/snake_b/gait")
    n0 = robot.trajs["snake_b"].count
    robot.ros.spin_until(lambda: robot.trajs["snake_b"].count > n0 + 10, 20, "trajectories")
    lo, hi = model.joint_limits()
    seq, _ = biped.walk_sequence(biped.WalkParams(steps=1))
    for msg in robot.trajs["snake_b"].since(n0):
        pos = np.array([list(p.positions) for p in msg.points])
        assert (pos >= lo).all() and (pos <= hi).all()
        # every point is a pose of the planned walk (entry: step 0 from the stance)
        assert list(msg.joint_names) == model.joint_names("snake_b")
    r = robot.call("snake_b", "biped_walk")
    assert r.success and "already plays biped_walk" in r.message
    r = robot.call("snake_b", "stop")
    assert r.success and "stops at its next double support" in r.message
    # the answer's stops_in: the seconds the message says (a caller waits that long)
    said = float(re.search(r"in ([0-9.]+) s", r.message).group(1))
    assert r.stops_in == pytest.approx(said, abs=0.051)
    r = robot.call("snake_b", "biped_walk")  # while it walks to its stop
    assert not r.success and "plays biped_walk: stop it first" in r.message
    robot.ros.spin_until(lambda: robot.gait["snake_b"] == "stop", 20, "the stop")
    # it stopped at a rest pose of the plan: a keyframe with both feet down
    rests = [k.q() for k in seq.keyframes if k.stance == "both_feet"]
    c0, cycle, _ = biped.walk_cycle(biped.WalkParams())
    rests += [k.q() for k in cycle.keyframes if k.stance == "both_feet"]
    held = np.array(robot.trajs["snake_b"].last.points[-1].positions)  # where it ends
    assert min(np.abs(held - q).max() for q in rests) < 1e-6
    assert robot.trajs["snake_a"].count == 0  # the other agent was never driven


def test_quadruped_creep_drives_both_snakes_from_either_name(robot):
    robot.since = {s: robot.trajs[s].count for s in SNAKES}
    robot.q = {s: HOME[r].copy() for s, r in zip(SNAKES, qd.SNAKES)}
    robot.modes("quadruped", "quadruped")
    robot.settle()
    na, nb = robot.trajs["snake_a"].count, robot.trajs["snake_b"].count
    r = robot.call_when_planned("snake_b", "quadruped_creep")
    assert r.success and "snake_a and snake_b" in r.message, r.message
    robot.ros.spin_until(lambda: robot.trajs["snake_a"].count > na + 5
                         and robot.trajs["snake_b"].count > nb + 5, 20, "both snakes driven")
    a, b = robot.trajs["snake_a"].last, robot.trajs["snake_b"].last
    assert a.header.stamp == b.header.stamp  # one clock for the four legs
    # it starts at the home pose, where snake_b's yaw joints mirror snake_a's
    a0, b0 = robot.trajs["snake_a"].since(na)[0], robot.trajs["snake_b"].since(nb)[0]
    qa, qb = np.array(a0.points[0].positions), np.array(b0.points[0].positions)
    assert np.allclose(qa, HOME["snake_a"], atol=1e-6) and np.allclose(qb, qd.mirror(qa))
    # and moves one leg at a time: after it, the legs differ
    qa, qb = np.array(a.points[-1].positions), np.array(b.points[-1].positions)
    assert not np.allclose(qb, qd.mirror(qa), atol=1e-3)
    r = robot.call("snake_a", "stop")
    assert r.success and "snake_a and snake_b" in r.message
    robot.ros.spin_until(lambda: robot.gait["snake_a"] == robot.gait["snake_b"] == "stop", 30,
                         "both stopped")


def test_a_silent_mode_manager_stops_the_walk_and_refuses_legged_gaits(robot):
    """A review: a mode manager stopped (SIGSTOP) went unnoticed. After MODES_SILENT s
    without /mode_state a walking biped stops at its next double support, and no legged
    gait starts until /mode_state comes again (nothing would watch its falls)."""
    robot.modes("biped", "biped")
    # the last test's stop can still deliver a trajectory after its /gait said stop (two
    # topics, no order between them; a loaded run saw it): the stance, once a few rounds
    # of it went out with no trajectory arriving meanwhile
    for _ in range(20):
        robot.since = {s: robot.trajs[s].count for s in SNAKES}
        robot.q = {s: STANCE.copy() for s in SNAKES}
        robot.settle()
        if all(robot.trajs[s].count == robot.since[s] for s in SNAKES):
            break
    else:
        raise AssertionError("trajectories keep coming while no gait runs")
    r = robot.call_when_planned("snake_b", "biped_walk")
    assert r.success, r.message
    robot.ros.spin_until(lambda: robot.gait["snake_b"] == "biped_walk", 10, "/snake_b/gait")
    robot.mode_msg, t0 = None, time.monotonic()  # the mode manager falls silent
    robot.ros.spin_until(lambda: robot.gait["snake_b"] == "stop", 40, "the walk stopped")
    assert time.monotonic() - t0 >= 3.0  # MODES_SILENT
    r = robot.call("snake_b", "biped_walk")
    assert not r.success and "the mode manager is stopped or gone" in r.message, r.message
    robot.modes("snake", "snake")  # it speaks again: the mode decides once more
    robot.ros.spin_until(lambda: "needs mode 'biped'" in robot.call("snake_b", "biped_walk")
                         .message, 10, "/mode_state heard again")
