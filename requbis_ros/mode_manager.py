"""The mode manager: guarded mode switching by service, and the model's stability live.

    ros2 run requbis_ros mode_manager [--ros-args -p use_sim_time:=true]

Service ``/set_mode`` (requbis_msgs/srv/SetMode) checks a request against the mode graph
(requbis_ros.core.modes) and answers at once: accepted, or refused with the reason (unknown
mode or snake, not allowed from the present state, a transition already running on that
snake, a fault to recover from first, a snake it has no pose of). An accepted transition
then runs in the node's timer, step by step (stop the gait through ``/set_gait``, keyframes
from config/keyframes published as one JointTrajectory per snake on
``/<snake>/joint_trajectory``, the rack through ``/<snake>/set_attachment``). Before a
keyframe step it checks the sequence from the present pose on the model (joint limits,
speed, static margin, torques); during it, it watches for a fall (the centre link's ground
truth, in simulation, against the model's stance: past ``fall_tilt_deg``;
requbis_ros.core.truth_checks), a driver fault (an ERROR on ``/diagnostics`` from the
snake's driver) and a driver gone (no ``/<snake>/joint_states`` for ``joint_state_timeout``
s, of the node clock and of the wall clock both: a slow simulation is not a fault); at its
end it checks that the joints reached the last keyframe. A failure before anything moved (a
refused attachment, a sequence that fails its check, a snake asked to rise that lies rolled
onto its side: ``upright_tilt_deg``, sim ground truth) leaves the snakes in their mode,
with the reason in ``last_result``; a failure after it stops the snakes' gaits, holds their
present pose and reports ``fault`` with the reason, until a request for ``snake`` lays them
down (the ``recover`` transition). Falls and driver faults are also watched outside
transitions (falls while standing). A way down that the model refuses from the present pose
(``biped_to_snake``, ``quadruped_to_snakes``), and the recovery of snakes that stand, are
planned by requbis_ros.core.recovery and checked the same way; a snake that faulted in
snake mode lies, and straightens where it lies. ``initial_mode`` is compared with each
snake's first pose: a biped that does not stand, or (sim ground truth agreeing) a snake
that stands as a biped (a restarted node), is put in fault with the reason at once.

A watchdog on the steady clock (requbis_ros.core.peers, 4 Hz) faults the snakes when a
peer is gone, in any deployment: the sim (``/clock`` still for ``peer_timeout``), a driver
(no joint states, both clocks) or the gait node (no heartbeat on ``/<snake>/gait`` for
``peer_timeout``, while that snake's gait plays). The transitions' timer runs on the node
clock and stops with the sim; the watchdog and ``/mode_state``'s 1 s timer do not.
``/set_mode`` keeps up to SERVICE_DEPTH (100) requests waiting.

``/mode_state`` (requbis_msgs/msg/ModeState, transient local: a late ``ros2 topic echo``
gets the present state) on every change and every second. ``/<snake>/stability``
(requbis_msgs/msg/Stability) at ``stability_rate``: the model's CoM, support polygon and
margin for the stance the joint angles rest in. ``/diagnostics`` every second and on a
change: per snake (``mode_manager: <snake>``) its mode and ``driver_heard``: OK; WARN
before its driver's first joint states or while they lack a joint (a transition of that
snake is refused then, before anything moves); ERROR when the watchdog finds the driver,
or the sim, gone. A client knows it may switch modes once every snake's driver is heard
(:meth:`requbis_ros.commander.Commander.wait_ready`).

Parameters: the ``mode_manager`` table of :data:`requbis_ros.node_glue.PARAMETERS` (type, default,
range and description of each; docs/parameters.md prints it): ``snakes``,
``initial_mode``, ``keyframe_dir`` and ``use_sim_time`` are read at start (refused at
runtime with the reason); the others are checked and applied at once.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point32, PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration as RosDuration
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_services_default
from requbis_msgs.msg import ModeState, Stability
from requbis_msgs.srv import SetAttachment, SetGait, SetMode
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from requbis_ros import node_glue
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model, recovery, truth_checks
from requbis_ros.core import modes as mg
from requbis_ros.core import quadruped as qd
from requbis_ros.core import stability as stab
from requbis_ros.core.echo import clip, show, show_list
from requbis_ros.core.peers import PeerWatch
from requbis_ros.node_glue import LATCHED, LATEST, ConfigError, TableNode, config_path
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

NODE_NAME = "mode_manager"
DIAG_OK, DIAG_WARN, DIAG_ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
STANCE_GAP = 0.005  # m a stance foot may be off the floor by the model (servo sag)
FALL_PERIOD = 0.2  # s (wall) between two fall checks of a snake: the model costs ~6 ms
# the stance a snake rests in, per mode: where a sequence starts, what stability evaluates
MODE_STANCES = {"snake": ("lying",), "biped": ("foot_a", "foot_b", "both_feet"),
                mg.TRANSITION: ("foot_a", "foot_b", "both_feet", "lying"),
                mg.FAULT: ("foot_a", "foot_b", "both_feet", "lying")}
START_STANCE = {"snake": "lying", "biped": "both_feet", "quadruped": "four_feet"}
# the same for two-snake (joined) sequences: two bipeds side by side stand on four flat feet
JOINED_START_STANCE = {"snake": "lying", "biped": "four_feet_bent", "quadruped": "four_feet"}
WATCHDOG_PERIOD = 0.25  # s (steady) between two looks at the peers
RISE = ("snake_to_biped", "snakes_to_quadruped")  # sequences that rise from the floor
WAYS_DOWN = ("biped_to_snake", "quadruped_to_snakes")  # planned anew when refused
RECOVER = "recover"  # lie down straight from a fault (planned when standing)
#: s (steady) after its start that this node waits for each driver's latched
#: /<snake>/attached before it judges the snake without it: a latched message missed at
#: matching comes with its writer's next heartbeat (Fast DDS: every 3 s), and a restarted
#: node over the joined quadruped judged it two free snakes when the message came 1.5 s late
RACK_WAIT = 5.0
SERVICE_DEPTH = 100  # /set_mode requests waiting at once; more are dropped by the middleware


class StepFailed(Exception):
    """A transition step failed; the message says why."""


def _duration(seconds: float) -> Duration:
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _rotation(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass
class _Snake:
    name: str
    joints: list[str]
    traj_pub: object
    stability_pub: object
    attach_client: object
    q: np.ndarray | None = None  # last joint_states, joint order
    q_time: float | None = None  # node clock (sim time in simulation) when it arrived
    q_wall: float | None = None  # and time.monotonic()
    q_count: int = 0  # joint states with every joint taken so far
    heard_count: int = 0  # joint states taken so far, complete or not (the driver is there)
    heard_wall: float | None = None  # time.monotonic() of the last of those
    missing: tuple = ()  # joints the last joint states lacked (a servo that did not answer)
    truth: np.ndarray | None = None  # centre link's world rotation (sim ground truth)
    truth_pos: np.ndarray | None = None  # and its position
    truth_time: float | None = None  # node clock
    driver_error: str = ""  # the driver's latest ERROR on /diagnostics, '' when none
    fall_checked: float = 0.0  # time.monotonic() of the last fall check (5 Hz at most)
    gait: str | None = None  # /<snake>/gait from the gait node (None: never heard)
    gait_count: int = 0  # /<snake>/gait messages (the gait node's heartbeat) taken so far
    gait_gone: bool = False  # the gait node's heartbeat stopped (a stop is then moot)
    judged: bool = False  # its pose was compared with the mode this node started with
    start_pose: tuple | None = None  # (q, truth) as first known: what that compares
    attached: bool | None = None  # its driver's /<snake>/attached (None: not heard)
    seen: dict = field(default_factory=dict)  # peer -> count at the watchdog's last look
    inputs: list = field(default_factory=list)  # LatestMessage of joint states, ground truth

    def take_inputs(self) -> None:
        """Take the newest joint states and ground truth (their callbacks set q, truth)."""
        for latest in self.inputs:
            latest.take()


@dataclass
class _Run:
    """A transition being played: the step index and what that step waits for."""

    t: mg.Transition
    from_modes: dict
    step: int = -1
    moved: bool = False
    futures: list = field(default_factory=list)
    deadline: float = 0.0  # wall clock, for service calls
    seq: kf.KeyframeSequence | None = None
    seq_start: float | None = None  # node clock s at which the keyframes start
    check: object = None  # concurrent.futures.Future of the sequence's model check
    stop_by: tuple | None = None  # (node clock s by which the gaits must have stopped, s)
    targets: dict = field(default_factory=dict)  # snake -> last keyframe q

    def describe(self) -> str:
        n = len(self.t.steps)
        where = f"step {self.step + 1}/{n} {self.t.steps[self.step]}" if self.step >= 0 else ""
        return f"{self.t.name} [{', '.join(self.t.snakes)}] {where}".strip()


class ModeManager(TableNode, Node):
    TABLE = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        p = self.declare_table()
        try:
            self.state = mg.RobotState.initial(tuple(p["snakes"]), str(p["initial_mode"]))
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.p = p
        self._keyframe_dir = Path(p["keyframe_dir"] or config_path("keyframes")
                                  or kf.KEYFRAME_DIR)
        self._tol = math.radians(p["tracking_tolerance_deg"])
        self._fall = math.radians(p["fall_tilt_deg"])
        self._runs: list[_Run] = []
        self._checker = ThreadPoolExecutor(max_workers=2, thread_name_prefix="check")
        self._sequences: dict[str, kf.KeyframeSequence] = {}
        self._planners: dict[bool, recovery.WayDown] = {}  # joined? -> the way-down planner
        self._planner_lock = threading.Lock()  # the two check threads build them once
        self._peers = PeerWatch(timeout=p["peer_timeout"])
        self._started = time.monotonic()
        self._warned: set[str] = set()  # peers gone that faulted nobody, warned once
        self._state_pub = self.create_publisher(ModeState, "/mode_state", LATCHED)
        self._gait_client = self.create_client(SetGait, "/set_gait")
        self.snakes: dict[str, _Snake] = {}
        for name in self.state.snakes:
            s = _Snake(name, model.joint_names(name),
                       self.create_publisher(JointTrajectory, f"/{name}/joint_trajectory", 10),
                       self.create_publisher(Stability, f"/{name}/stability", 10),
                       self.create_client(SetAttachment, f"/{name}/set_attachment"))
            # taken at each tick (20 Hz), not at each of the driver's (120 Hz) or the
            # sim's (50 Hz): an executor wake-up per message would cost this node a core
            manual = ManualCallbackGroup()
            # the gait node's heartbeat (2 Hz) too: the newest is enough
            s.inputs = [LatestMessage(self.create_subscription(
                JointState, f"/{name}/joint_states", self._on_joint_states(s), LATEST,
                callback_group=manual)), LatestMessage(self.create_subscription(
                    PoseStamped, f"/{name}/ground_truth", self._on_truth(s), LATEST,
                    callback_group=manual)), LatestMessage(self.create_subscription(
                        String, f"/{name}/gait", self._on_gait(s), LATCHED,
                        callback_group=manual)), LatestMessage(self.create_subscription(
                            Bool, f"/{name}/attached", self._on_attached(s), LATCHED,
                            callback_group=manual))]
            self.snakes[name] = s
        self.roles = dict(zip(self.state.snakes, qd.SNAKES))  # who plays snake_a / snake_b
        self._quad_pub = self.create_publisher(Stability, "/quadruped/stability", 10)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        d = qos_profile_services_default  # with room for many callers at once
        service_qos = QoSProfile(history=d.history, depth=SERVICE_DEPTH,
                                 reliability=d.reliability, durability=d.durability)
        self.create_service(SetMode, "/set_mode", self._on_set_mode, qos_profile=service_qos)
        self.create_timer(0.05, self._tick)  # the transitions, on the node (sim) clock
        steady = Clock(clock_type=ClockType.STEADY_TIME)  # runs when the sim does not
        self.create_timer(1.0, self._publish_state, clock=steady)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_levels: list = []  # of the last /diagnostics published
        self._driver_problems: dict[str, str] = {}  # snake: the watchdog's verdict on it
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)  # and on a change
        self.create_timer(WATCHDOG_PERIOD, self._watchdog, clock=steady)
        self._stability_timer = None
        self._set_stability_rate(p["stability_rate"])
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._publish_state()
        self.get_logger().info(f"ready: {self._modes_text()}; /set_mode to switch")

    # -- inputs --

    def _on_joint_states(self, s: _Snake):
        index = {n: i for i, n in enumerate(s.joints)}

        def cb(msg: JointState):
            if len(msg.position) != len(msg.name):
                return
            q = np.full(len(s.joints), np.nan)
            for n, v in zip(msg.name, msg.position):
                if n in index:
                    q[index[n]] = v
            s.heard_count, s.heard_wall = s.heard_count + 1, time.monotonic()
            s.missing = tuple(s.joints[i] for i in np.nonzero(~np.isfinite(q))[0])
            if not s.missing:
                s.q, s.q_time, s.q_wall = q, self._now(), time.monotonic()
                s.q_count += 1
        return cb

    def _on_truth(self, s: _Snake):
        def cb(msg: PoseStamped):
            r = _rotation(msg.pose.orientation)
            pos = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
            if np.isfinite(r).all() and np.isfinite(pos).all():
                s.truth, s.truth_pos, s.truth_time = r, pos, self._now()
        return cb

    def _on_attached(self, s: _Snake):
        def cb(msg: Bool):
            s.attached = bool(msg.data)
        return cb

    def _on_gait(self, s: _Snake):
        def cb(msg: String):
            s.gait = msg.data
            s.gait_count += 1
        return cb

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for s in self.snakes.values():
            mine = [d for d in msg.status if d.name.startswith(f"/{s.name}/")]
            if not mine:
                continue
            errors = [clip(f"{d.name.split(': ', 1)[-1]}: {d.message}") for d in mine
                      if d.level[0] >= DIAG_ERROR]
            s.driver_error = errors[0] if errors else ""

    # -- parameters at runtime --

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Parameters read at start are refused with the reason; the others are checked
        (all of them before any is applied) and applied at once."""
        try:
            new = self.check_changes(params)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        for name, v in new.items():
            self.p[name] = v
            if name == "stability_rate":
                self._set_stability_rate(v)
        self._tol = math.radians(self.p["tracking_tolerance_deg"])
        self._fall = math.radians(self.p["fall_tilt_deg"])
        self._peers.timeout = self.p["peer_timeout"]
        if new:
            self.get_logger().info("parameters set: " + ", ".join(
                f"{k} {v:g}" for k, v in new.items()))
        return SetParametersResult(successful=True)

    def _set_stability_rate(self, rate: float) -> None:
        if self._stability_timer is not None:
            self.destroy_timer(self._stability_timer)
            self._stability_timer = None
        if rate > 0:
            self._stability_timer = self.create_timer(1.0 / rate, self._publish_stability)

    # -- the peers, on the steady clock --

    def _watchdog(self) -> None:
        """The sim, the drivers and the gait node judged on the steady clock
        (requbis_ros.core.peers): this timer runs when the sim's clock has stopped."""
        self._peers.tick(time.monotonic())
        if self._sim_time():
            self._peers.clock(self._now())
        now = self._now()
        for name, s in self.snakes.items():
            s.take_inputs()
            if not s.judged:
                self._judge_start(s)
            for peer, count in ((f"driver:{name}", s.heard_count),
                                (f"gait:{name}", s.gait_count)):
                if s.seen.get(peer, 0) != count:
                    s.seen[peer] = count
                    self._peers.heard(peer)
                    self._warned.discard(peer)
            if s.gait_count and self._peers.silence(f"gait:{name}") is not None:
                s.gait_gone = self._peers.silence(f"gait:{name}") > self._peers.timeout
        verdicts = self._peers.judge(
            self.state.snakes, sim_time=self._sim_time(),
            gaits={n: s.gait for n, s in self.snakes.items()},
            drivers_silent={n: (now - s.q_time if s.q_time is not None and self._sim_time()
                                else None) for n, s in self.snakes.items()},
            joint_state_timeout=self.p["joint_state_timeout"])
        self._driver_problems = {n: v.reason for v in verdicts for n in v.snakes
                                 if v.peer in ("sim", f"driver:{n}")}
        for v in verdicts:
            hit = [n for n in v.snakes if self.state.mode(n) != mg.FAULT]
            if hit:
                run = next((r for r in self._runs if set(r.t.snakes) & set(hit)), None)
                self._fault(run, hit, v.reason)
            elif not v.snakes and v.peer not in self._warned:
                self._warned.add(v.peer)
                self.get_logger().warning(f"{v.reason}; gaits cannot be started or stopped")
            if v.peer.startswith("gait:"):  # what it last said plays no more
                self.snakes[v.peer.split(":", 1)[1]].gait = None
        self._publish_diagnostics(changed_only=True)  # a driver heard first, or lost

    def _judge_start(self, s: _Snake) -> None:
        """Once, when its pose is known (and ground truth, in simulation, or RACK_WAIT
        after this node started; and its driver's /<snake>/attached, or RACK_WAIT): a
        snake whose pose contradicts the mode this node started in (``initial_mode``; a
        restarted node over a standing biped) is put in fault, with the reason, before a
        gait can take it for what it is not. A biped stands on its feet; a snake stands so
        only near the known biped motions and, since the model alone takes a crawl's arch
        for a stance, only where ground truth agrees (the real robot: initial_mode is
        trusted). What is judged is the pose (and ground truth) first known: a /set_gait
        that comes at once moves the snake while the rack's state is awaited, and a
        crawl's arch, judged a second later, was once taken for a biped's stance."""
        if self.state.mode(s.name) not in ("snake", "biped"):
            s.judged = True  # left the initial mode already (or the quadruped's: not judged)
            return
        if s.q is None:
            return
        truth = self._truth(s)
        waited = time.monotonic() - self._started
        if truth is None and self._sim_time() and waited < RACK_WAIT:
            return  # the ground truth may still come (after a restart, discovery under load
            #         took longer than peer_timeout: a standing biped went unjudged)
        if s.start_pose is None:  # the pose as it was when first known: a gait started
            s.start_pose = (s.q.copy(), truth)  # meanwhile moves it (a crawl's arch,
            #                                     judged later, looked like a stance)
        if s.attached is None and waited < RACK_WAIT:
            return  # the rack's state may still come
        s.judged = True
        q, truth = s.start_pose
        stands = truth_checks.stands([q], [truth], self._fall, False)
        said = f"this node started with initial_mode {self.state.mode(s.name)}"
        if s.attached:  # joined: the quadruped (its way down also detaches them)
            self._fault(None, [s.name], f"{s.name}'s rack is deployed (/{s.name}/attached) "
                        f"but {said}: set_mode snake lays both down and detaches them (or "
                        "start this node with initial_mode quadruped)", known=False,
                        attached=True)
            return
        if self.state.mode(s.name) == "biped" and not stands:
            why = (f"{s.name} does not stand on its feet ({said}): set_mode snake lays it "
                   "straight")
        elif self.state.mode(s.name) == "snake" and stands and truth is not None and \
                self._planner(False).nearest({kf.DEFAULT_SNAKE: q})[0][0] <= \
                recovery.TOLERANCE:
            why = (f"{s.name} stands on its feet as a biped ({said}): set_mode snake lays "
                   "it down (or start this node with initial_mode biped)")
        else:
            return
        self._fault(None, [s.name], why, known=False)

    def _sim_time(self) -> bool:
        return bool(self.get_parameter("use_sim_time").value)

    # -- the service --

    def _on_set_mode(self, req: SetMode.Request, res: SetMode.Response) -> SetMode.Response:
        for s in self.snakes.values():
            s.take_inputs()
        asked = f"set_mode {show(req.mode)} {show_list(req.snakes)}"
        try:
            transitions = mg.plan(self.state, req.mode, list(req.snakes), bent=[
                s.name for s in self.snakes.values() if s.q is not None
                and np.max(np.abs(s.q)) > model.STRAIGHT_TOLERANCE])
        except mg.ModeRefused as e:
            res.accepted, res.message = False, f"refused: {e}"
            self.get_logger().warning(f"{asked}: {res.message}")
            return res
        if not transitions:
            res.accepted, res.message = True, f"already {req.mode}"
            return res
        unknown = [self._no_pose(self.snakes[n]) for t in transitions for n in t.snakes
                   if self.snakes[n].q is None]
        if unknown:  # before anything moves (a driver still starting, or none)
            res.accepted, res.message = False, f"refused: {'; '.join(unknown)}"
            self.get_logger().warning(f"{asked}: {res.message}")
            return res
        if any(st.kind == "attach" for t in transitions for st in t.steps):
            why = self._misaligned()
            if why:
                res.accepted, res.message = False, f"refused: {why}"
                self.get_logger().warning(f"{asked}: {res.message}")
                return res
        for t in transitions:
            self._runs.append(_Run(t, {s: self.state.mode(s) for s in t.snakes}))
            for name in t.snakes:  # it leaves the initial mode: nothing left to judge
                self.snakes[name].judged = True
        mg.begin(self.state, transitions)
        names = "; ".join(f"{t.name} [{', '.join(t.snakes)}]" for t in transitions)
        res.accepted, res.message = True, f"accepted: {names}"
        self.get_logger().info(f"{asked}: {res.message}")
        self._publish_state()
        return res

    def _misaligned(self) -> str:
        """Why the snakes cannot attach, from the centre links' ground truth (sim; '' when
        aligned or unknown: on the real robot the attachment step finds out)."""
        a, b = (self.snakes[n] for n in self.state.snakes)
        if any(self._truth(s) is None for s in (a, b)):
            return ""
        ta, tb = np.eye(4), np.eye(4)
        ta[:3, :3], ta[:3, 3] = a.truth, a.truth_pos
        tb[:3, :3], tb[:3, 3] = b.truth, b.truth_pos
        return truth_checks.misalignment(a.name, ta, b.name, tb)

    def _truth(self, s: _Snake) -> np.ndarray | None:
        """The snake's centre link's ground-truth rotation, None when there is none as new
        as 1 s (the real robot: never)."""
        return None if s.truth is None or self._now() - s.truth_time > 1.0 else s.truth

    # -- running transitions --

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _tick(self) -> None:
        for s in self.snakes.values():
            s.take_inputs()
        for run in list(self._runs):
            try:
                self._advance(run)
            except StepFailed as e:
                self._failed(run, str(e))
        self._watch()

    def _advance(self, run: _Run) -> None:
        if run.step >= 0 and not self._step_done(run):
            return
        run.step += 1
        if run.step == len(run.t.steps):
            self._runs.remove(run)
            mg.finish(self.state, run.t)
            self.get_logger().info(f"{run.t.name} [{', '.join(run.t.snakes)}] done")
            self._publish_state()
            return
        step = run.t.steps[run.step]
        self.get_logger().info(f"{run.describe()}")
        self._start_step(run, step)
        self._publish_state()

    def _start_step(self, run: _Run, step: mg.Step) -> None:
        run.futures, run.deadline = [], time.monotonic() + self.p["service_timeout"]
        run.stop_by = None
        if step.kind == "stop_gait":
            # a gait node whose heartbeat stopped plays nothing: nothing to stop (its
            # service may still look ready for the middleware's lease, and never answer)
            live = [s for s in step.snakes if not self.snakes[s].gait_gone]
            if self._gait_client.service_is_ready():
                run.futures = [self._gait_client.call_async(SetGait.Request(
                    snake=s, gait="stop", speed=1.0)) for s in live]
        elif step.kind in ("attach", "detach"):
            client = self.snakes[step.snakes[0]].attach_client
            if not client.service_is_ready():
                raise StepFailed(f"no driver serves {client.srv_name}")
            run.futures = [client.call_async(SetAttachment.Request(
                engage=(step.kind == "attach")))]
        elif step.kind == "keyframes":
            self._start_keyframes(run, step)
        else:  # a step kind the graph has and this node does not: a programming error
            raise StepFailed(f"unknown step {step.kind!r}")

    def _sequence(self, name: str) -> kf.KeyframeSequence:
        if name not in self._sequences:
            try:
                self._sequences[name] = kf.load_sequence(self._keyframe_dir / f"{name}.yaml")
            except (OSError, kf.KeyframeError) as e:
                raise StepFailed(f"keyframes {name!r}: {e}") from None
        return self._sequences[name]

    def _no_pose(self, s: _Snake) -> str:
        """Why this node has no pose of ``s`` (its driver unheard, or a joint missing)."""
        if s.heard_wall is None:
            return f"no joint states from {s.name} yet (is its driver running?)"
        if s.missing and time.monotonic() - s.heard_wall <= self.p["joint_state_timeout"]:
            return (f"the joint states of {s.name} lack {', '.join(s.missing)} (a servo that "
                    "does not answer?)")
        return f"no joint states from {s.name} (is its driver running?)"

    def _fresh_q(self, s: _Snake) -> np.ndarray:
        limit = self.p["joint_state_timeout"]
        if s.q is None or (self._now() - s.q_time > limit
                           and time.monotonic() - s.q_wall > limit):
            raise StepFailed(self._no_pose(s))
        return s.q.copy()

    def _start_keyframes(self, run: _Run, step: mg.Step) -> None:
        """Check the sequence from the present poses on the model, in a worker thread (it
        takes a second or two: the node keeps serving meanwhile); :meth:`_play` sends it.
        A snake asked to rise from the floor must lie upright (sim ground truth); a way
        down that the model refuses from the present pose (or a recovery of a snake that
        stands) is planned (requbis_ros.core.recovery) and checked instead. A snake that
        faulted in snake mode, or is straightened in it, lies on the floor (its gaits never
        stand; the crawl's arch on both ends stands by the model's test): it straightens
        where it lies."""
        seq = self._sequence(step.sequence)
        # a joint read a hair past its limit (the servo's give) starts from the limit: the
        # driver refuses a point outside them (a review: the way down of a walk from joint_1
        # read at 1.9212 rad was refused, and the biped faulted)
        lo, hi = model.joint_limits()
        starts = {name: np.clip(self._fresh_q(self.snakes[name]), lo, hi)
                  for name in step.snakes}
        joined = set(seq.snakes) == set(qd.SNAKES)
        stances = {name: (JOINED_START_STANCE if joined else START_STANCE).get(
            run.from_modes.get(name, "")) for name in starts}
        if step.sequence in RISE:
            for name in step.snakes:
                self._check_upright(self.snakes[name])
        way = None
        if step.sequence in WAYS_DOWN:
            way = "fallback"
        elif (step.sequence == RECOVER
              and any("snake" not in (self.state.fault_from.get(n), run.from_modes.get(n))
                      for n in step.snakes)
              and self._stands(step.snakes, joined=len(starts) == 2)):
            way = "plan"
        run.seq, run.seq_start, run.targets = seq, None, {}
        run.check = self._checker.submit(self._check_sequence, seq, starts, stances, way)

    def _check_upright(self, s: _Snake) -> None:
        """A snake that lies rolled onto its side (still rolling, or left so) cannot rise:
        refused before anything moves. Sim only (ground truth); the real robot cannot tell."""
        truth = self._truth(s)
        if truth is None:
            return
        roll = recovery.roll_from_upright(truth)
        limit = math.radians(self.p["upright_tilt_deg"])
        if roll > limit:
            raise StepFailed(
                f"{s.name} is not lying upright: its centre link is rolled "
                f"{math.degrees(roll):.0f} deg off its belly (at most "
                f"{self.p['upright_tilt_deg']:g}); stop its gait where it lies upright, or "
                f"roll it back (e.g. a short rolling gait)")

    def _stands(self, snakes, joined: bool) -> bool:
        """Whether the snakes rest standing by the model (joint angles) and, where ground
        truth tells, have not fallen (their body within fall_tilt_deg of that stance)."""
        return truth_checks.stands([self.snakes[n].q for n in snakes],
                                   [self._truth(self.snakes[n]) for n in snakes], self._fall,
                                   joined)

    def _key(self, seq: kf.KeyframeSequence, snake: str) -> str:
        """The key of ``snake``'s angles in ``seq`` (its role in a two-snake sequence)."""
        return self.roles[snake] if self.roles[snake] in seq.snakes else kf.DEFAULT_SNAKE

    def _check_sequence(self, seq: kf.KeyframeSequence, starts: dict, stances: dict,
                        way: str | None = None) -> tuple:
        """(starts, the sequence to play, a note): ``seq`` checked from ``starts``; with
        ``way`` "fallback" a way down planned when ``seq`` fails, with "plan" one planned
        at once (a recovery while standing)."""
        failed = None
        if way != "plan":
            try:
                self._check(seq, starts, stances)
                return starts, seq, ""
            except StepFailed as e:
                if way is None:
                    raise
                failed = str(e)
        joined = len(starts) == 2
        names = list(starts)
        poses = ({self.roles[n]: q for n, q in starts.items()} if joined
                 else {kf.DEFAULT_SNAKE: starts[names[0]]})
        try:
            plan = self._planner(joined).plan(poses)
        except recovery.NoWayDown as e:
            why = f"{failed}; and no way down was found: {e}" if failed else \
                f"no way down from the present pose of {', '.join(names)}: {e}"
            raise StepFailed(why) from None
        note = (f"{failed}; " if failed else "") + f"way down: {plan.description}"
        return starts, plan.sequence, note

    def _check(self, seq: kf.KeyframeSequence, starts: dict, stances: dict) -> None:
        try:
            if set(seq.snakes) == set(qd.SNAKES):  # the two snakes joined
                stance = next(iter(stances.values()))
                qd.check_sequence(seq, start={self.roles[n]: q for n, q in starts.items()},
                                  start_stance=stance)
            else:
                for name, q0 in starts.items():
                    kf.check_sequence(seq, start=q0, snake=self._key(seq, name),
                                      start_stance=stances[name])
        except (kf.KeyframeCheckError, qd.QuadrupedError, KeyError, ValueError) as e:
            raise StepFailed(f"keyframes {seq.name} from the present pose of "
                             f"{', '.join(starts)}: {e}") from None

    def _planner(self, joined: bool) -> recovery.WayDown:
        """The way-down planner (built once, in a check thread: the walk's IK takes a
        second or two)."""
        with self._planner_lock:
            if joined not in self._planners:
                build = recovery.quadruped_way_down if joined else recovery.biped_way_down
                self._planners[joined] = build(self._sequence)
            return self._planners[joined]

    def _play(self, run: _Run, starts: dict, seq: kf.KeyframeSequence, note: str) -> None:
        """Publish the checked sequence, one trajectory per snake, from the checked poses."""
        if note:
            self.get_logger().warning(f"{run.describe()}: {note}")
        run.seq = seq
        lead = self.p["lead_time"]
        now = self.get_clock().now()
        stamp = (now + RosDuration(seconds=lead)).to_msg()
        for name, q0 in starts.items():
            if np.abs(self._fresh_q(self.snakes[name]) - q0).max() > self._tol:
                raise StepFailed(f"{name} moved while its keyframes were checked")
            times, pos = kf.sampled(seq, q0, self._key(seq, name), self.p["point_period"])
            msg = JointTrajectory(joint_names=self.snakes[name].joints)
            msg.header.stamp = stamp
            msg.points = [JointTrajectoryPoint(positions=[float(v) for v in row],
                                               time_from_start=_duration(t))
                          for t, row in zip(times, pos)]
            self.snakes[name].traj_pub.publish(msg)
            run.targets[name] = pos[-1]
        run.moved = True
        run.seq_start = now.nanoseconds * 1e-9 + lead

    def _step_done(self, run: _Run) -> bool:
        step = run.t.steps[run.step]
        if step.kind == "keyframes":
            if run.seq_start is None:  # the model check is running
                if not run.check.done():
                    return False
                self._play(run, *run.check.result())  # raises the check's StepFailed
                return False
            elapsed = self._now() - run.seq_start
            for name in step.snakes:
                self._check_snake(self.snakes[name], run.seq, elapsed)
            if elapsed < run.seq.duration + self.p["settle_time"]:
                return False
            for name, target in run.targets.items():
                q = self._fresh_q(self.snakes[name])
                err = np.abs(q - target)
                j = int(np.argmax(err))
                if err[j] > self._tol:
                    raise StepFailed(
                        f"{name} did not reach the end of {run.seq.name}: joint_{j} is "
                        f"{math.degrees(err[j]):.0f} deg off (blocked, or a servo at its "
                        f"torque limit)")
            return True
        if step.kind == "stop_gait" and all(self.snakes[n].gait_gone for n in step.snakes):
            return True  # the gait node went away: it plays nothing, no answer will come
        if not all(f.done() for f in run.futures):
            if time.monotonic() > run.deadline:
                raise StepFailed(f"{step}: no answer within {self.p['service_timeout']:.0f} s")
            return False
        if step.kind == "stop_gait" and any(self.snakes[n].gait not in (None, "stop")
                                            and not self.snakes[n].gait_gone
                                            for n in step.snakes):
            # a legged gait stops at its next double support, a legged drive at its
            # cycle's end (the answer's stops_in): seconds of the node clock, and as long
            # again as service_timeout for the news to come
            if run.stop_by is None:
                wait = self.p["service_timeout"] + max(
                    [0.0] + [f.result().stops_in for f in run.futures
                             if f.result() is not None and math.isfinite(f.result().stops_in)])
                run.stop_by = (self._now() + wait, wait)
            if self._now() > run.stop_by[0]:
                raise StepFailed(f"{step}: the gait did not stop within "
                                 f"{run.stop_by[1]:.0f} s")
            return False
        for f in run.futures:
            r = f.result()
            if r is not None and not r.success:
                raise StepFailed(f"{step} refused: {clip(r.message)}")
        if step.kind == "attach":
            run.moved = True
            self.state.attached = True
        elif step.kind == "detach":
            self.state.attached = False
        return True

    def _check_snake(self, s: _Snake, seq: kf.KeyframeSequence | None = None,
                     elapsed: float = 0.0) -> None:
        """Raise StepFailed on a driver fault, a driver gone, or a fall."""
        if s.driver_error:
            raise StepFailed(f"driver fault on {s.name}: {s.driver_error}")
        self._fresh_q(s)
        if self._truth(s) is None:
            return  # no ground truth (the real robot): no fall check
        now = time.monotonic()
        if now - s.fall_checked < FALL_PERIOD:
            return
        s.fall_checked = now
        cands = truth_checks.stances_to_check(seq, elapsed, self.state.mode(s.name))
        if not cands:
            return
        qs = [self.snakes[n].q for n in self.state.snakes]  # joined: the body is the first's
        joined_q = qs if s.name == self.state.snakes[0] and all(
            q is not None for q in qs) else None
        why = truth_checks.fall(s.name, s.q, s.truth, cands, self._fall, joined_q)
        if why:
            raise StepFailed(why)

    def _watch(self) -> None:
        """Faults outside transitions: a driver fault, a driver gone, a biped that fell."""
        busy = {s for r in self._runs for s in r.t.snakes}
        for name, s in self.snakes.items():
            if name in busy or self.state.mode(name) == mg.FAULT or s.q is None:
                continue
            try:
                self._check_snake(s)
            except StepFailed as e:
                self._fault(None, [name], str(e))

    def _failed(self, run: _Run, reason: str) -> None:
        self._runs.remove(run)
        if not run.moved:  # nothing moved: the snakes stay where they were
            for s, mode in run.from_modes.items():
                self.state.running.pop(s, None)
                self.state.modes[s] = mode
            self.state.last_result = f"{run.t.name} refused: {reason}"
            self.get_logger().warning(self.state.last_result)
            self._publish_state()
            return
        self._fault(run, list(run.t.snakes), reason)

    def _fault(self, run: _Run | None, snakes: list[str], reason: str,
               known: bool = True, attached: bool | None = None) -> None:
        mg.fail(self.state, run.t if run else None, snakes, reason, attached=attached,
                known=known)
        faulted = [s for s, m in self.state.modes.items() if m == mg.FAULT]
        for other in [r for r in self._runs if set(r.t.snakes) & set(faulted)]:
            self._runs.remove(other)  # a joined partner's transition stops too
        for name in faulted:
            self._hold(self.snakes[name])
            if self._gait_client.service_is_ready() and not self.snakes[name].gait_gone:
                self._gait_client.call_async(SetGait.Request(snake=name, gait="stop", speed=1.0))
        self.get_logger().error(self.state.last_result)
        self._publish_state()

    def _hold(self, s: _Snake) -> None:
        """Hold the present pose: replaces whatever trajectory the driver is playing. A
        joint read a hair past its limit (a servo's give under load) is held at the limit:
        the driver refuses any goal outside."""
        if s.q is None:
            return
        lo, hi = model.joint_limits()
        msg = JointTrajectory(joint_names=s.joints)
        msg.points = [JointTrajectoryPoint(positions=[float(v) for v in np.clip(s.q, lo, hi)],
                                           time_from_start=_duration(0.05))]
        s.traj_pub.publish(msg)

    def destroy_node(self) -> None:
        self._checker.shutdown(wait=False, cancel_futures=True)
        super().destroy_node()

    # -- outputs --

    def _modes_text(self) -> str:
        return ", ".join(f"{s} {m}" for s, m in self.state.modes.items())

    def _publish_state(self) -> None:
        msg = ModeState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.snakes = list(self.state.snakes)
        msg.modes = [self.state.modes[s] for s in self.state.snakes]
        msg.attached = self.state.attached
        msg.transition = "; ".join(r.describe() for r in self._runs)
        msg.last_result = self.state.last_result
        self._state_pub.publish(msg)

    def _publish_diagnostics(self, changed_only: bool = False) -> None:
        """Per snake its mode and whether its driver is heard (the watchdog's verdict, a
        joint missing, never heard); with ``changed_only``, only when a level changed."""
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        for name, s in self.snakes.items():
            s.take_inputs()
            mode = self.state.mode(name)
            problem = self._driver_problems.get(name)  # the watchdog's verdict
            if problem:
                level, text = DIAG_ERROR, f"{mode}; {problem}"
            elif s.heard_wall is None or s.missing:
                level, text = DIAG_WARN, f"{mode}; {self._no_pose(s)}"
            else:
                level, text = DIAG_OK, mode
            age = "never" if s.heard_wall is None else f"{time.monotonic() - s.heard_wall:.3f}"
            msg.status.append(DiagnosticStatus(
                level=bytes([level]), name=f"{NODE_NAME}: {name}", hardware_id=name,
                message=text, values=[
                    KeyValue(key="mode", value=mode),
                    KeyValue(key="driver_heard", value="no" if s.heard_wall is None else "yes"),
                    KeyValue(key="joint_states_age_s", value=age)]))
        levels = [st.level for st in msg.status]
        if changed_only and levels == self._diag_levels:
            return
        self._diag_levels = levels
        self._diag_pub.publish(msg)

    def _joined(self) -> bool:
        return self.state.attached or all(m == "quadruped" for m in self.state.modes.values())

    def _publish_stability(self) -> None:
        """The model's stability of each snake (and of the joined quadruped) for the stance
        its joint angles rest in. Several stances may fit the measured angles within the
        model's tolerance (a servo's sag lifts a foot by a millimetre or two); a body on
        the floor settles on the one that holds it, so the most stable one is published."""
        for s in self.snakes.values():
            s.take_inputs()
        stamp = self.get_clock().now().to_msg()
        for name, s in self.snakes.items():
            if s.q is None:
                continue
            best = (None, None)
            for stance in MODE_STANCES.get(self.state.mode(name), MODE_STANCES[mg.FAULT]):
                try:
                    pose = kf.base_for_stance(s.q, stance)
                except ValueError:
                    continue
                r = stab.evaluate(model.centre_of_mass(s.q, pose.base), pose.contacts)
                if best[1] is None or r.margin > best[1].margin:
                    best = (stance, r)
            s.stability_pub.publish(_stability_msg(stamp, f"{name}_support", *best))
        if self._joined():
            qs = [self.snakes[n].q for n in self.state.snakes]
            if any(q is None for q in qs):
                return
            best = (None, None)
            for stance in ("four_feet",) + tuple(qd.LIFT_STANCES):
                try:
                    pose = qd.base_for_stance(*qs, stance)
                except (qd.QuadrupedError, ValueError):
                    continue
                if pose.gap <= STANCE_GAP and (best[1] is None
                                               or pose.stability.margin > best[1].margin):
                    best = (stance, pose.stability)
            self._quad_pub.publish(_stability_msg(stamp, "quadruped_support", *best))


def _stability_msg(stamp, frame: str, stance: str | None, r) -> Stability:
    msg = Stability()
    msg.header.stamp, msg.header.frame_id = stamp, frame
    if r is None:
        msg.stance, msg.margin = "", math.nan
        return msg
    msg.stance, msg.margin = stance, float(r.margin)
    msg.com.x, msg.com.y, msg.com.z = (float(v) for v in r.com)
    msg.support_polygon.points = [Point32(x=float(x), y=float(y), z=0.0) for x, y in r.polygon]
    return msg


def main(args=None) -> int:
    return node_glue.main(ModeManager, args, name=NODE_NAME, what="bad configuration",
                          exit_code=2)


if __name__ == "__main__":
    sys.exit(main())
