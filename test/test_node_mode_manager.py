"""The mode manager as a process, against a fake robot played by this test.

The test is the whole world of the node: it publishes /clock (the node runs on sim time, so
a 6 s keyframe sequence plays in a fraction of a second), the drivers' joint states (the
joints follow the trajectories the node publishes, interpolated), /diagnostics and the
centre links' ground truth, and it serves /set_gait and /<snake>/set_attachment. So every
transition, refusal and fault can be played exactly, and fast.
"""

import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState, Stability  # noqa: E402
from requbis_msgs.srv import SetAttachment, SetGait, SetMode  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool, String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from requbis_ros.core import keyframes as kf  # noqa: E402
from requbis_ros.core import model  # noqa: E402

SNAKES = ("snake_a", "snake_b")
DT = 0.05  # sim s per step of the fake world
STAND = kf.load_sequence("snake_to_biped").keyframes[-1].q()
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _quat(r):
    """(x, y, z, w) of a rotation matrix, robust at 180 deg (Shepperd's method)."""
    t = np.trace(r)
    cands = [t, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        w = math.sqrt(1.0 + t) / 2.0
        return ((r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                (r[1, 0] - r[0, 1]) / (4 * w), w)
    i, j, m = (k - 1, k % 3, (k + 1) % 3)
    v = [0.0, 0.0, 0.0]
    v[i] = math.sqrt(max(0.0, 1.0 + 2 * r[i, i] - t)) / 2.0
    v[j] = (r[j, i] + r[i, j]) / (4 * v[i])
    v[m] = (r[m, i] + r[i, m]) / (4 * v[i])
    w = (r[m, j] - r[j, m]) / (4 * v[i])
    return (v[0], v[1], v[2], w)


class FakeRobot:
    """Clock, joint states that follow the node's trajectories, services, faults."""

    def __init__(self, ros: rosproc.RosClient):
        self.ros, n = ros, ros.node
        self.t = 100.0
        self.q = {s: np.zeros(7) for s in SNAKES}
        self.play: dict = {}  # snake -> (start, times, positions, q0)
        self.silent: set = set()  # snakes whose joint states stop
        self.partial: dict = {}  # snake -> joint index its joint states leave out
        self.gait_calls: list = []
        self.stops_in = 0.0  # what /set_gait stop answers: s until the motion has ended
        self.attach_calls: list = []
        self.attach_answer = (True, "attached")
        self.truth: dict = {}  # snake -> quaternion to publish as ground truth
        self.truth_pos: dict = {}  # snake -> its position (default 0)
        self.dead = False  # the sim died: no /clock, no joint states, no ground truth
        self.gait_beat: dict = {}  # snake -> the gait node's heartbeat on /<snake>/gait
        self._beat_at = 0.0
        self.clock = n.create_publisher(Clock, "/clock", 10)
        self.diag = n.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.js = {s: n.create_publisher(JointState, f"/{s}/joint_states", 10) for s in SNAKES}
        self.gt = {s: n.create_publisher(PoseStamped, f"/{s}/ground_truth", 10) for s in SNAKES}
        self.traj = {s: ros.subscribe(f"/{s}/joint_trajectory", JointTrajectory) for s in SNAKES}
        self.stab = {s: ros.subscribe(f"/{s}/stability", Stability) for s in SNAKES}
        self.seen = {s: 0 for s in SNAKES}
        self.state = ros.subscribe("/mode_state", ModeState, LATCHED)
        self.diag_in = ros.subscribe("/diagnostics", DiagnosticArray, 50)
        self.gait_pub = {s: n.create_publisher(String, f"/{s}/gait", LATCHED) for s in SNAKES}
        n.create_service(SetGait, "/set_gait", self._on_gait)
        for s in SNAKES:
            n.create_service(SetAttachment, f"/{s}/set_attachment", self._on_attach(s))
        self.set_mode = n.create_client(SetMode, "/set_mode")

    def _on_gait(self, req, res):
        self.gait_calls.append((req.snake, req.gait))
        res.success, res.message, res.stops_in = True, "stopped", self.stops_in
        return res

    def _on_attach(self, snake):
        def cb(req, res):
            self.attach_calls.append((snake, req.engage))
            res.success, res.message = self.attach_answer
            return res
        return cb

    def _follow(self, s: str) -> None:
        inbox = self.traj[s]
        for msg in inbox.since(self.seen[s]):
            st = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
                              for p in msg.points])
            self.play[s] = (st or self.t, times, np.array([list(p.positions)
                                                             for p in msg.points]),
                            self.q[s].copy())
        self.seen[s] = inbox.count
        if s not in self.play:
            return
        start, times, pos, q0 = self.play[s]
        dt = self.t - start
        if dt <= 0:
            return
        if dt >= times[-1]:
            self.q[s] = pos[-1].copy()
            return
        i = int(np.searchsorted(times, dt, side="right"))
        t0, p0 = (0.0, q0) if i == 0 else (times[i - 1], pos[i - 1])
        self.q[s] = p0 + (dt - t0) / (times[i] - t0) * (pos[i] - p0)

    def step(self) -> None:
        if time.monotonic() - self._beat_at >= 0.5:  # the gait node's heartbeat (steady)
            self._beat_at = time.monotonic()
            for s, gait in self.gait_beat.items():
                self.gait_pub[s].publish(String(data=gait))
        if self.dead:
            self.ros.spin_once(0.01)
            return
        self.t += DT
        sec = int(self.t)
        stamp = rclpy.time.Time(seconds=sec, nanoseconds=int((self.t - sec) * 1e9)).to_msg()
        self.clock.publish(Clock(clock=stamp))
        for s in SNAKES:
            self._follow(s)
            if s not in self.silent:
                keep = [i for i in range(7) if i != self.partial.get(s)]
                self.js[s].publish(JointState(name=[model.joint_names(s)[i] for i in keep],
                                              position=[float(self.q[s][i]) for i in keep]))
            if s in self.truth:
                msg = PoseStamped()
                o = msg.pose.orientation
                o.x, o.y, o.z, o.w = self.truth[s]
                pos = self.truth_pos.get(s, (0.0, 0.0, 0.0))
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = pos
                self.gt[s].publish(msg)
        self.ros.spin_once(0.002)

    def run_until(self, predicate, timeout: float = 30.0, message: str = "condition"):
        return rosproc.wait_until(predicate, timeout, message=message, pause=self.step)

    def mode_state(self):
        return self.state.last

    def modes(self) -> dict:
        m = self.state.last
        return dict(zip(m.snakes, m.modes)) if m else {}

    def tick_clock(self) -> None:
        """A millisecond of /clock and nothing else: the sim is alive (the node watches its
        clock on the steady clock), the world stands still."""
        self.t += 0.001
        sec = int(self.t)
        self.clock.publish(Clock(clock=rclpy.time.Time(
            seconds=sec, nanoseconds=int((self.t - sec) * 1e9)).to_msg()))

    def request(self, mode: str, snakes=()) -> SetMode.Response:
        fut = self.set_mode.call_async(SetMode.Request(mode=mode, snakes=list(snakes)))
        last = [time.monotonic()]

        def pause():
            self.ros.spin_once(0.01)  # the world stands still
            if time.monotonic() - last[0] > 0.2:
                last[0] = time.monotonic()
                self.tick_clock()
        rosproc.wait_until(fut.done, 10, message=f"/set_mode {mode} answered", pause=pause)
        return fut.result()

    def wait_modes(self, want: dict, timeout: float = 60.0) -> ModeState:
        self.run_until(lambda: all(self.modes().get(k) == v for k, v in want.items()),
                       timeout, f"modes {want} (now {self.modes()}, "
                                f"{self.state.last.last_result if self.state.last else ''})")
        return self.state.last

    def heard(self) -> dict:
        """{snake: (level, message)} of the node's newest /diagnostics statuses."""
        out = {}
        for msg in self.diag_in.since(0):
            for st in msg.status:
                if st.name.startswith("mode_manager: "):
                    out[st.name.split(": ", 1)[1]] = (st.level[0], st.message)
        return out

    def publish_driver_error(self, snake: str, text: str, level: int = 2) -> None:
        st = DiagnosticStatus(level=bytes([level]), name=f"/{snake}/driver: servo 3",
                              message=text, hardware_id="3")
        self.diag.publish(DiagnosticArray(status=[st]))


def start_robot(tmp_path, silent=(), setup=None):
    """A fake robot (``silent``: snakes whose driver never speaks; ``setup(bot)`` before
    the node starts) and the node on it, up: its service ready, and each snake's driver
    heard (or not) on its /diagnostics."""
    ros = rosproc.RosClient("fake_robot")
    bot = FakeRobot(ros)
    bot.silent |= set(silent)
    if setup is not None:
        setup(bot)
    # the node asks for sim time: it must see the clock before its timers run
    bot.step()
    bot.proc = rosproc.start_node("mode_manager", params={"use_sim_time": True},
                                  log_dir=tmp_path)
    want = {s: 1 if s in silent else 0 for s in SNAKES}  # WARN: not heard yet

    def up() -> bool:  # (a setup may fault a snake at once: then any level will do)
        levels = {s: lv for s, (lv, _) in bot.heard().items()}
        return bot.state.last is not None and bot.set_mode.service_is_ready() and (
            levels == want if setup is None else set(levels) == set(SNAKES))
    try:
        bot.run_until(up, 30, f"the mode manager up, its /diagnostics {want}")
    except BaseException:
        bot.proc.stop()
        ros.close()
        raise
    return bot


@pytest.fixture
def robot(tmp_path):
    bot = start_robot(tmp_path)
    try:
        yield bot
    finally:
        bot.proc.stop()
        bot.ros.close()


def test_a_snake_whose_driver_was_never_heard_is_refused_before_anything_moves(tmp_path):
    bot = start_robot(tmp_path, silent=["snake_b"])
    try:
        assert bot.heard()["snake_b"] == (
            1, "snake; no joint states from snake_b yet (is its driver running?)")
        assert bot.heard()["snake_a"] == (0, "snake")
        r = bot.request("biped", ["snake_b"])
        assert not r.accepted and "no joint states from snake_b yet" in r.message, r.message
        r = bot.request("quadruped")
        assert not r.accepted and "no joint states from snake_b yet" in r.message, r.message
        assert bot.gait_calls == [] and bot.traj["snake_b"].count == 0
        assert bot.modes() == {"snake_a": "snake", "snake_b": "snake"}
        # its driver comes up with a servo that does not answer: heard, not faulted, but
        # still no pose to stand up from
        bot.partial["snake_b"] = 3
        bot.silent.clear()
        bot.run_until(lambda: "lack snake_b_joint_3" in bot.heard()["snake_b"][1], 10,
                      "snake_b heard without joint 3")
        r = bot.request("biped", ["snake_b"])
        assert not r.accepted and "lack snake_b_joint_3" in r.message, r.message
        t0 = time.monotonic()
        bot.run_until(lambda: time.monotonic() - t0 > 2.0, 10)  # > joint_state_timeout
        assert bot.modes()["snake_b"] == "snake" and bot.heard()["snake_b"][0] == 1
        del bot.partial["snake_b"]  # all seven: said at once, and the same call works
        bot.run_until(lambda: bot.heard()["snake_b"][0] == 0, 10, "snake_b heard")
        assert bot.request("biped", ["snake_b"]).accepted
        bot.wait_modes({"snake_b": "biped"})
    finally:
        bot.proc.stop()
        bot.ros.close()


def test_initial_state_is_latched_and_refusals_change_nothing(robot):
    m = robot.mode_state()
    assert list(m.snakes) == list(SNAKES) and list(m.modes) == ["snake", "snake"]
    assert not m.attached and m.transition == ""
    cases = [("crab", [], "unknown mode 'crab'"),
             ("biped", ["snake_c"], "unknown snake 'snake_c'"),
             ("quadruped", ["snake_a"], "takes both snakes")]
    for mode, snakes, why in cases:
        r = robot.request(mode, snakes)
        assert not r.accepted and why in r.message, r.message
    assert robot.modes() == {"snake_a": "snake", "snake_b": "snake"}
    assert robot.traj["snake_a"].count == robot.traj["snake_b"].count == 0
    r = robot.request("snake")
    assert r.accepted and "already snake" in r.message


def test_two_agents_stand_up_in_parallel_and_lie_down(robot):
    r = robot.request("biped", ["snake_a"])
    assert r.accepted and "snake->biped [snake_a]" in r.message
    robot.run_until(lambda: robot.modes().get("snake_a") == "transition", 10)
    # while snake_a stands up: it is busy, snake_b is free
    r = robot.request("snake", ["snake_a"])
    assert not r.accepted and "snake_a is in the transition 'snake->biped'" in r.message
    r = robot.request("quadruped")
    assert not r.accepted and "in the transition" in r.message
    r = robot.request("biped", ["snake_b"])
    assert r.accepted
    m = robot.wait_modes({"snake_a": "biped", "snake_b": "biped"})
    assert "snake->biped done" in m.last_result
    assert ("snake_a", "stop") in robot.gait_calls and ("snake_b", "stop") in robot.gait_calls
    for s in SNAKES:  # the trajectory played the keyframes to their end, within the limits
        msg = robot.traj[s].last
        pos = np.array([list(p.positions) for p in msg.points])
        assert np.degrees(pos[-1]) == pytest.approx(np.degrees(STAND), abs=1e-6)
        lo, hi = model.joint_limits()
        assert (pos >= lo).all() and (pos <= hi).all()
    # the model's stability of a standing biped
    robot.run_until(lambda: robot.stab["snake_a"].last is not None
                    and robot.stab["snake_a"].last.stance == "both_feet", 10)
    st = robot.stab["snake_a"].last
    assert 0.0 < st.margin < 0.2 and len(st.support_polygon.points) >= 3 and st.com.z > 0.05
    r = robot.request("snake")
    assert r.accepted and "biped->snake [snake_a]" in r.message and "[snake_b]" in r.message
    robot.wait_modes({"snake_a": "snake", "snake_b": "snake"})
    assert np.abs(robot.q["snake_a"]).max() < 1e-6  # straight again
    robot.run_until(lambda: robot.stab["snake_a"].last.stance == "lying", 10)


def test_two_bipeds_join_directly_into_a_quadruped(robot):
    assert robot.request("biped").accepted
    robot.wait_modes({"snake_a": "biped", "snake_b": "biped"})
    r = robot.request("quadruped")
    assert r.accepted and "bipeds->quadruped" in r.message, r.message
    m = robot.wait_modes({"snake_a": "quadruped", "snake_b": "quadruped"}, 120)
    assert m.attached and robot.attach_calls == [("snake_a", True)]
    assert "bipeds->quadruped done" in m.last_result
    seq = kf.load_sequence("bipeds_to_quadruped")
    for s, role in zip(SNAKES, ("snake_a", "snake_b")):  # ends in the creep's stance
        assert np.allclose(robot.q[s], seq.keyframes[-1].q(role), atol=1e-9)


def test_snakes_out_of_alignment_are_refused_at_once(robot):
    level = (0.0, 0.0, 0.0, 1.0)
    robot.truth.update({"snake_a": level, "snake_b": level})
    robot.truth_pos.update({"snake_a": (0.0, -0.15, 0.02), "snake_b": (0.0, 0.15, 0.02)})
    t0 = robot.t
    robot.run_until(lambda: robot.t - t0 > 0.5, 10)  # ground truth flows
    r = robot.request("quadruped")
    assert not r.accepted and "not aligned for attaching" in r.message, r.message
    assert "250 mm" in r.message and "/sim/align_snakes" in r.message
    robot.truth_pos["snake_b"] = (0.001, -0.15 + 0.0515, 0.02)  # beside it, 1.8 mm off
    t0 = robot.t
    robot.run_until(lambda: robot.t - t0 > 0.5, 10)
    r = robot.request("quadruped")
    assert r.accepted, r.message
    robot.wait_modes({"snake_a": "quadruped", "snake_b": "quadruped"})
    assert robot.attach_calls == [("snake_a", True)] and robot.mode_state().attached
    r = robot.request("biped", ["snake_b"])  # not allowed from the present state
    assert not r.accepted and "biped is not allowed from quadruped" in r.message, r.message
    robot.truth.clear()  # the join held; the fake's ground truth is not a quadruped's
    r = robot.request("snake")
    assert r.accepted and "quadruped->snakes" in r.message
    m = robot.wait_modes({"snake_a": "snake", "snake_b": "snake"})
    assert not m.attached and robot.attach_calls[-1] == ("snake_a", False)
    assert np.abs(robot.q["snake_a"]).max() < 1e-6 and np.abs(robot.q["snake_b"]).max() < 1e-6


def test_a_refused_attachment_leaves_the_snakes_as_they_were(robot):
    robot.attach_answer = (False, "not aligned (position error 212.0 mm, angle error 0.1 deg; "
                                  "need < 5 mm, < 3 deg)")
    r = robot.request("quadruped")
    assert r.accepted and "snakes->quadruped" in r.message
    m = robot.wait_modes({"snake_a": "snake", "snake_b": "snake"})
    robot.run_until(lambda: "refused" in robot.mode_state().last_result, 10)
    m = robot.mode_state()
    assert "snakes->quadruped refused" in m.last_result and "not aligned" in m.last_result
    assert robot.attach_calls == [("snake_a", True)] and not m.attached
    assert robot.traj["snake_a"].count == 0  # nothing moved


def test_a_driver_fault_mid_transition_holds_and_recovers(robot):
    assert robot.request("biped", ["snake_a"]).accepted
    # half way up, snake_a's driver reports an overload
    robot.run_until(lambda: robot.play.get("snake_a") is not None
                    and robot.t - robot.play["snake_a"][0] > 2.5, 90, "half way")
    robot.publish_driver_error("snake_a", "overload: shut down, torque limit 0")
    m = robot.wait_modes({"snake_a": "fault"}, 20)
    assert "snake->biped failed: driver fault on snake_a" in m.last_result
    assert "overload" in m.last_result
    assert robot.modes()["snake_b"] == "snake"  # the other agent is unaffected
    # the node holds the pose it last read: a one-point trajectory, which the joints reach
    robot.run_until(lambda: len(robot.traj["snake_a"].last.points) == 1, 10, "the hold")
    held = np.array(robot.traj["snake_a"].last.points[0].positions)
    robot.run_until(lambda: np.abs(robot.q["snake_a"] - held).max() < 1e-9, 10, "held")
    t0 = robot.t
    robot.run_until(lambda: robot.t - t0 > 2.0, 10)
    assert np.abs(robot.q["snake_a"] - held).max() < 1e-9  # and stay there
    assert np.abs(held - STAND).max() > 0.3  # it stopped before the end
    r = robot.request("biped", ["snake_a"])
    assert not r.accepted and "snake_a is in fault" in r.message and "recover" in r.message
    r = robot.request("snake", ["snake_a"])  # the error is still there: recovery fails
    assert r.accepted and "recover" in r.message
    robot.wait_modes({"snake_a": "fault"})
    robot.publish_driver_error("snake_a", "ok", level=0)
    r = robot.request("snake", ["snake_a"])
    assert r.accepted
    m = robot.wait_modes({"snake_a": "snake"})
    assert "recover done" in m.last_result and np.abs(robot.q["snake_a"]).max() < 1e-6


def test_a_fall_while_standing_is_a_fault(robot):
    assert robot.request("biped", ["snake_b"]).accepted
    robot.wait_modes({"snake_b": "biped"})
    pose = kf.base_for_stance(STAND, "both_feet")
    r = model.link_frames(STAND, pose.base)[model.CENTRE_LINK][:3, :3]
    robot.truth["snake_b"] = _quat(r)  # upright, as the model says: no fault
    t0 = robot.t
    robot.run_until(lambda: robot.t - t0 > 2.0, 20)
    assert robot.modes()["snake_b"] == "biped"
    c, s = math.cos(math.radians(60)), math.sin(math.radians(60))
    robot.truth["snake_b"] = _quat(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ r)
    m = robot.wait_modes({"snake_b": "fault"}, 20)
    assert "snake_b fell" in m.last_result and "60 deg" in m.last_result


def test_a_driver_gone_is_a_fault(robot):
    robot.run_until(lambda: robot.stab["snake_b"].last is not None, 10)
    robot.silent.add("snake_b")
    t0, wall = robot.t, time.monotonic()
    m = robot.wait_modes({"snake_b": "fault"}, 20)
    # joint_state_timeout, on the node's (sim) clock and the wall clock both
    assert robot.t - t0 >= 1.0 and time.monotonic() - wall >= 1.0
    assert "no joint states from snake_b" in m.last_result
    assert robot.modes()["snake_a"] == "snake"


# --- issue 10: hostile input and dying peers ------------------------------------------


def test_a_dead_sim_is_a_fault_within_two_seconds(robot):
    """Case 5: the sim dies (no /clock, no joint states): the node's timers on sim time
    stop, its watchdog on the steady clock does not: a fault with the reason, and
    /mode_state goes on."""
    assert robot.request("biped", ["snake_a"]).accepted
    robot.wait_modes({"snake_a": "biped"})
    robot.dead = True
    t0 = time.monotonic()
    n = robot.state.count
    m = robot.wait_modes({"snake_a": "fault", "snake_b": "fault"}, 20)
    took = time.monotonic() - t0
    assert "no /clock for" in m.last_result and "the sim is gone" in m.last_result
    assert took < 5.0, took  # 1.5 s of silence + a 0.25 s tick, plus this machine's load
    robot.run_until(lambda: robot.state.count > n + 2, 10, "/mode_state while the sim is dead")


@pytest.fixture(scope="module")
def walk_poses():
    """Two mid-step poses of the biped walk (planned before the fake world runs: it
    stands still while this test computes, and the node would take that for a dead sim)."""
    from requbis_ros.core import biped

    c0, cycle, _ = biped.walk_cycle(biped.WalkParams(steps=1))
    # foot A lifted, foot B stands; foot B swings, foot A stands
    return cycle.sample(2.0, c0), cycle.sample(6.9, c0)


def test_the_gait_node_killed_mid_step_is_noticed_and_the_biped_comes_down(walk_poses, robot):
    """Case 4: snake_a walks (biped_walk, the gait node's heartbeat on /snake_a/gait) and
    is left with a foot in the air when the gait node dies: a fault within about 2 s, a
    hold; then set_mode snake brings it down with a planned way down (biped_to_snake from
    that pose fails the model's check), without waiting for the dead gait node. snake_b,
    left mid-step by its (live, stopped) gait, lies down through biped->snake the same way."""
    mid_step, other_step = walk_poses
    assert robot.request("biped").accepted
    robot.wait_modes({"snake_a": "biped", "snake_b": "biped"}, 120)
    for s, q in (("snake_a", mid_step), ("snake_b", other_step)):
        robot.play.pop(s)
        robot.q[s] = q
    robot.gait_beat.update({"snake_a": "biped_walk", "snake_b": "stop"})
    wall = time.monotonic()
    robot.run_until(lambda: time.monotonic() - wall > 1.2, 10)  # heartbeats: it is there
    robot.gait_beat.pop("snake_a")  # killed (snake_b's topic goes on: a gait node per snake)
    wall, calls = time.monotonic(), len(robot.gait_calls)
    m = robot.wait_modes({"snake_a": "fault"}, 20)
    assert time.monotonic() - wall < 5.0
    assert "the gait node is gone: no /snake_a/gait for" in m.last_result
    assert "while it played biped_walk" in m.last_result
    assert robot.modes()["snake_b"] == "biped"
    robot.run_until(lambda: len(robot.traj["snake_a"].last.points) == 1, 10, "the hold")
    r = robot.request("snake", ["snake_a"])
    assert r.accepted and "recover" in r.message
    m = robot.wait_modes({"snake_a": "snake"}, 180)
    assert "recover done" in m.last_result
    assert np.abs(robot.q["snake_a"]).max() < 1e-6  # lying straight
    assert ("snake_a", "stop") not in robot.gait_calls[calls:]  # nobody to stop
    assert robot.proc.find_log(r"recover \[snake_a\].*way down: biped_walk .* then "
                               r"biped_to_snake")
    r = robot.request("snake", ["snake_b"])
    assert r.accepted and "biped->snake [snake_b]" in r.message
    m = robot.wait_modes({"snake_b": "snake"}, 180)
    assert "biped->snake done" in m.last_result and np.abs(robot.q["snake_b"]).max() < 1e-6
    assert robot.proc.find_log(r"biped->snake \[snake_b\].*keyframes biped_to_snake from "
                               r"the present pose of snake_b: .*static margin.*; way down: "
                               r"biped_walk")


def test_a_stop_that_takes_longer_than_the_service_timeout_is_waited_for(robot):
    """A legged cmd_vel drive stops at its cycle's end, 20 s away at a slow speed (a
    review: biped->snake was refused, 'the gait did not stop within 10 s'). /set_gait
    stop says how long (stops_in); the mode manager waits that and service_timeout more."""
    assert robot.request("biped", ["snake_a"]).accepted
    robot.wait_modes({"snake_a": "biped"}, 120)
    robot.gait_beat["snake_a"] = "drive_twist_walk"
    wall = time.monotonic()
    robot.run_until(lambda: time.monotonic() - wall > 1.2, 10)  # its heartbeat is heard
    robot.stops_in = 14.0
    calls = len(robot.gait_calls)
    assert robot.request("snake", ["snake_a"]).accepted
    robot.run_until(lambda: ("snake_a", "stop") in robot.gait_calls[calls:], 10, "the stop")
    t_stop = robot.t
    robot.run_until(lambda: robot.t - t_stop > 12.0, 60, "12 s of the drive's cycle")
    assert robot.modes()["snake_a"] == "transition", robot.state.last.last_result
    robot.gait_beat["snake_a"] = "stop"  # the cycle's end
    m = robot.wait_modes({"snake_a": "snake"}, 120)
    assert "biped->snake done" in m.last_result


def test_fifty_callers_at_once_all_get_an_answer(robot):
    """Case 8: 50 clients call /set_mode at once: the service takes them all (its queue
    was 10 deep: 40 were never answered). Every reply reaches every caller's reader (the
    middleware does not filter replies), so each caller needs a queue as deep as the
    calls in flight (here 64; docs/nodes.md: the limit). Case 9: a hostile mode name comes
    back bounded."""
    qos = QoSProfile(depth=64, reliability=ReliabilityPolicy.RELIABLE)
    clients = [robot.ros.node.create_client(SetMode, "/set_mode", qos_profile=qos)
               for _ in range(50)]
    robot.run_until(lambda: all(c.service_is_ready() for c in clients), 30, "clients")
    huge = "m" * 1_000_000
    futs = [c.call_async(SetMode.Request(mode=huge if i == 0 else ("crab" if i % 2 else "snake")))
            for i, c in enumerate(clients)]

    def pause():
        for _ in range(25):  # one reply taken per executor turn: many turns per step
            robot.ros.spin_once(0.0)
        robot.step()  # the clock and the joint states (a clock alone, for the seconds a
        # loaded machine takes to answer 50, faulted the snakes: their drivers gone)
    rosproc.wait_until(lambda: all(f.done() for f in futs), 60, message="50 answers",
                       pause=pause)
    answers = [f.result() for f in futs]
    assert "(1000000 characters)" in answers[0].message and len(answers[0].message) < 400
    assert all(not a.accepted and "unknown mode 'crab'" in a.message for a in answers[1::2])
    assert all(a.accepted and "already snake" in a.message for a in answers[2::2]), \
        [a.message for a in answers[2::2]]
    assert robot.modes() == {"snake_a": "snake", "snake_b": "snake"}


def test_a_snake_on_its_side_is_refused_before_it_moves_and_parameters_at_runtime(robot):
    """Case 10: snake_b lies rolled 80 deg onto its side (a rolling gait stopped there):
    asked to stand, it is refused before anything moves while snake_a stands up. Case 6:
    parameters read at start are refused at runtime with the reason, bad values too; the
    others are applied (upright_tilt_deg 85: then snake_b may rise)."""
    c, s_ = math.cos(math.radians(80)), math.sin(math.radians(80))
    robot.truth["snake_b"] = _quat(np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]]))
    t0 = robot.t
    robot.run_until(lambda: robot.t - t0 > 0.5, 10)  # ground truth flows
    r = robot.request("biped")
    assert r.accepted
    robot.run_until(lambda: "not lying upright" in robot.mode_state().last_result, 60)
    m = robot.mode_state()
    assert "snake->biped refused: snake_b is not lying upright: its centre link is rolled " \
           "80 deg" in m.last_result
    assert robot.modes()["snake_b"] == "snake" and robot.traj["snake_b"].count == 0
    robot.wait_modes({"snake_a": "biped"}, 120)
    for name, value, why in (
            ("use_sim_time", False, "use_sim_time is read at start"),
            ("snakes", ["snake_a", "snake_c"], "snakes is read at start"),
            ("keyframe_dir", "/tmp", "keyframe_dir is read at start"),
            ("joint_state_timeout", -1.0, "must be > 0"),
            ("fall_tilt_deg", math.inf, "must be a finite number"),
            ("settle_time", "long", "")):  # a string for a double: rclpy refuses the type
        # the world goes on meanwhile: its clock stopped 1.5 s is a dead sim (a loaded run)
        (res,) = rosproc.set_parameters(robot.ros, "mode_manager", {name: value},
                                        pause=robot.step)
        assert not res.successful and why in res.reason, (name, res.reason)
    (res,) = rosproc.set_parameters(robot.ros, "mode_manager", {"upright_tilt_deg": 85.0},
                                    pause=robot.step)
    assert res.successful, res.reason
    r = robot.request("biped", ["snake_b"])
    assert r.accepted
    robot.run_until(lambda: robot.traj["snake_b"].count > 0, 60, "snake_b rises")
    robot.truth.pop("snake_b")  # (the fake's ground truth does not rise with it)
    robot.wait_modes({"snake_b": "biped"}, 120)
    assert robot.proc.find_log(r"parameters set: upright_tilt_deg 85")


# --- a hostile review of issue 10 (2026-12-21) ----------------------------------------


def test_a_snake_faulted_mid_crawl_straightens_where_it_lies(robot):
    """A snake faulted while crawling: the linear progression's arch on both ends (the
    measured pose of a review's driver stopped mid-crawl), which the model's test takes for
    a stance, was refused ("no way down ... 28 deg from every known motion"). It faulted in
    snake mode, so it lies: the recovery straightens it."""
    arch = np.array([-0.01, 0.84, 0.0, 0.85, 0.0, 1.17, -0.01])
    robot.q["snake_a"] = arch.copy()
    pose = kf.base_for_stance(arch, "both_feet")
    robot.truth["snake_a"] = _quat(model.link_frames(arch, pose.base)[model.CENTRE_LINK][:3, :3])
    robot.silent.add("snake_a")
    robot.wait_modes({"snake_a": "fault"}, 20)
    robot.silent.discard("snake_a")
    t0 = robot.t  # its driver speaks again before the recovery is asked for (a loaded run:
    robot.run_until(lambda: robot.t - t0 > 0.5, 10)  # "no joint states from snake_a")
    r = robot.request("snake", ["snake_a"])
    assert r.accepted, r.message
    m = robot.wait_modes({"snake_a": "snake"}, 60)
    assert "recover done" in m.last_result and np.abs(robot.q["snake_a"]).max() < 1e-6


def test_a_snake_left_bent_by_a_stopped_gait_straightens_on_set_mode_snake(robot):
    """A review: a crawl stopped where it was left the snake bent (the stop holds the pose),
    the sim's alignment refused it ("not lying straight"), and ``set_mode snake`` answered
    "already snake": no call straightened it. Now it straightens (the crawl's arch, which
    the model's test takes for a stance, lies: it straightens where it lies); a snake that
    lies straight is left alone."""
    arch = np.array([-0.01, 0.84, 0.0, 0.85, 0.0, 1.17, -0.01])
    robot.q["snake_a"] = arch.copy()
    robot.run_until(lambda: robot.request("snake", ["snake_a"]).message
                    == "accepted: straighten [snake_a]", 10, "the straightening accepted")
    m = robot.wait_modes({"snake_a": "snake"}, 60)
    assert "straighten done" in m.last_result and np.abs(robot.q["snake_a"]).max() < 1e-6
    assert ("snake_a", "stop") in robot.gait_calls  # its gait stopped first
    r = robot.request("snake")
    assert r.accepted and r.message == "already snake", r.message


def test_a_joint_read_past_its_limit_starts_a_sequence_from_the_limit(robot):
    """A review: a biped's way down was planned from joint_1 read at 1.9212 rad (the
    servo's give past the 1.9199 limit), its first point lay there, the driver refused the
    trajectory and the biped faulted. The sequence starts from the limit."""
    lo, hi = model.joint_limits()
    robot.q["snake_a"] = np.zeros(7)
    robot.q["snake_a"][1] = hi[1] + 0.0015  # bent: set_mode snake straightens it
    before = robot.traj["snake_a"].count
    robot.run_until(lambda: robot.request("snake", ["snake_a"]).message
                    == "accepted: straighten [snake_a]", 10, "the straightening accepted")
    robot.run_until(lambda: robot.traj["snake_a"].count > before, 30, "its trajectory")
    msg = robot.traj["snake_a"].last
    pos = np.array([p.positions for p in msg.points])
    assert np.all(pos >= lo - 1e-12) and np.all(pos <= hi + 1e-12), pos[:2]
    robot.wait_modes({"snake_a": "snake"}, 60)


def test_a_restarted_node_over_a_standing_biped_reports_a_fault(tmp_path):
    """A mode manager (re)started with initial_mode snake over a biped that stands (its
    pose and ground truth): /mode_state said snake, and a rolling gait then rolled the
    biped over (a review). It is a fault with the reason, and the way down brings it to
    the ground; the other snake, lying straight, is a snake."""
    def standing(bot):
        bot.q["snake_a"] = STAND.copy()
        pose = kf.base_for_stance(STAND, "both_feet")
        bot.truth["snake_a"] = _quat(model.link_frames(STAND, pose.base)[model.CENTRE_LINK][:3, :3])
        bot.truth["snake_b"] = (0.0, 0.0, 0.0, 1.0)
    bot = start_robot(tmp_path, setup=standing)
    try:
        m = bot.wait_modes({"snake_a": "fault"}, 20)
        assert "snake_a stands on its feet as a biped" in m.last_result
        assert "initial_mode snake" in m.last_result
        t0 = bot.t
        bot.run_until(lambda: bot.t - t0 > 2.0, 20)
        assert bot.modes()["snake_b"] == "snake"
        r = bot.request("snake", ["snake_a"])
        assert r.accepted, r.message
        m = bot.wait_modes({"snake_a": "snake"}, 90)
        assert "recover done" in m.last_result and np.abs(bot.q["snake_a"]).max() < 1e-6
    finally:
        bot.proc.stop()
        bot.ros.close()


def test_the_start_is_judged_on_the_pose_first_known_not_one_a_gait_moved_to(tmp_path):
    """The start judgment waits for the rack's state (RACK_WAIT; this fake robot publishes
    none); a gait started at once moves the snake meanwhile. What is judged is the pose
    first known, lying straight: no fault, though the snake stands as a biped when the
    wait ends (a crawl's arch, judged a second into the crawl, was taken for a stance)."""
    from requbis_ros.mode_manager import RACK_WAIT

    def lying(bot):
        bot.truth["snake_a"] = bot.truth["snake_b"] = (0.0, 0.0, 0.0, 1.0)
    bot = start_robot(tmp_path, setup=lying)
    try:
        bot.q["snake_a"] = STAND.copy()  # what a gait made of it meanwhile
        pose = kf.base_for_stance(STAND, "both_feet")
        bot.truth["snake_a"] = _quat(model.link_frames(STAND, pose.base)[model.CENTRE_LINK][:3, :3])
        t0 = time.monotonic()
        bot.run_until(lambda: time.monotonic() - t0 > RACK_WAIT + 2.0, RACK_WAIT + 20)
        assert bot.modes() == {"snake_a": "snake", "snake_b": "snake"}, \
            bot.state.last.last_result
    finally:
        bot.proc.stop()
        bot.ros.close()


def test_a_restarted_node_over_the_joined_quadruped_reports_a_fault(tmp_path):
    """A mode manager (re)started with initial_mode snake over the joined quadruped (the
    drivers' /<snake>/attached true): /mode_state said two snakes, not attached, and a
    rolling gait and a stand were then accepted (a review: the biped fell). Both are in
    fault, attached, and the recovery lays them down and detaches them."""
    from requbis_ros.core import creep
    from requbis_ros.core import quadruped as qd

    home = creep.home_pose(creep.CreepParams())
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def joined(bot):
        bot.q = {s: home[r].copy() for s, r in zip(SNAKES, qd.SNAKES)}
        bot.attached_pubs = {s: bot.ros.node.create_publisher(Bool, f"/{s}/attached", latched)
                             for s in SNAKES}
        for pub in bot.attached_pubs.values():
            pub.publish(Bool(data=True))
    bot = start_robot(tmp_path, setup=joined)
    try:
        m = bot.wait_modes({"snake_a": "fault", "snake_b": "fault"}, 20)
        assert m.attached and "rack is deployed" in m.last_result, m.last_result
        r = bot.request("snake")
        assert r.accepted, r.message
        m = bot.wait_modes({"snake_a": "snake", "snake_b": "snake"}, 120)
        assert not m.attached and "recover done" in m.last_result, m.last_result
        assert ("snake_a", False) in bot.attach_calls or ("snake_b", False) in bot.attach_calls
        assert all(np.abs(bot.q[s]).max() < 1e-6 for s in SNAKES)
    finally:
        bot.proc.stop()
        bot.ros.close()
