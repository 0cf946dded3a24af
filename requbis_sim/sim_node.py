"""The simulation node: the only PyBullet client, stepping the world in its own process.

The sim owns one world (:class:`requbis_sim.world.World`: ground plane, both snakes, the
attachment mechanism) on a ``p.DIRECT`` client (``p.GUI`` with ``gui:=true``) and is, per
snake, what the servo bus is to the real robot's driver (the topic-based pattern of
ros-controls' topic_based_hardware_interfaces and Isaac Sim's joint bridge):

- ``/<snake>/_sim/joint_command`` (in, sensor_msgs/JointState): the servos' goal positions
  by joint name (all seven), optionally moving speeds in ``velocity`` (rad/s; empty = the
  no-load speed); ``header.stamp`` = the stamp of the state it answers. A goal is held
  until the next one, as a servo's goal register is; one outside the joint limits, not
  finite or naming other joints is refused whole (logged) and nothing changes.
- ``/<snake>/_sim/joint_states`` (out, sensor_msgs/JointState): what the servos measure
  (position, velocity, effort), stamped with sim time, every control period
  (``servo_rate``).
- ``/<snake>/_sim/attached`` (out, std_msgs/Bool, latched): the attachment joint exists.
- ``/<snake>/_sim/set_torque`` (std_srvs/SetBool): torque on (the servos hold their present
  positions) or off (limp).
- ``/<snake>/_sim/set_attachment`` (requbis_msgs/SetAttachment): deploy or retract the rack
  (:class:`requbis_sim.servos.AttachmentRequest`); answers when the world has made or
  removed the joint, with the reason it refused, or after ``attachment_timeout`` sim s.

Lockstep (``lockstep``, default true): after publishing the states of a control period the
sim steps on only when every driver taking part has answered them with its goals, the way
ros2_control runs inside Gazebo; a slow or loaded machine then slows the simulated clock
instead of changing what the robot does. A driver takes part from its first command on,
and stops when it turns its torque off, or when it has not answered for
``lockstep_timeout`` wall seconds (reported; it takes part again with its next command).
Without lockstep the sim runs on its own clock, as the bus does, and late goals show as
late or missed ticks on ``/diagnostics``. ``real_time_factor`` paces the physics steps in
both modes (0: as fast as the machine and, in lockstep, the drivers allow).

Also: ``/clock`` (rosgraph_msgs/Clock) at ``clock_rate`` (sim time = steps / physics_rate;
the drivers tick on their states' stamps, not on /clock, and every /clock message wakes
every node on sim time: about 1.3 ms of CPU each here); ``/<snake>/ground_truth``
(geometry_msgs/PoseStamped, frame ``world``, at ``ground_truth_rate``: the URDF frame of
``<snake>_link_3``, on the axis of joint 2);
``/sim/align_snakes`` (std_srvs/Trigger): snake_b to lie straight in the attached pose
beside snake_a (:meth:`World.place_beside`); ``/diagnostics`` (1 Hz wall): the achieved
real-time factor and, per snake, ticks answered, late (more than one control period of
wall time after the state, at a real-time factor > 0), missed (not answered before the
next period, lockstep off) and lockstep timeouts; ``record_dir``: frames rendered with the
TinyRenderer every 1/record_fps sim s (the demo's GIF; rendering costs wall time, never
sim time).

Parameters: the ``sim`` table of :data:`requbis_ros.node_glue.PARAMETERS` (type, default,
range and description of each; docs/parameters.md prints it); config/sim.yaml sets them
for the launch; all are read at start (a change at runtime is refused).
``wait_for_drivers`` (bringup and the launch file name every snake they start a driver
for): the clock holds at 0, the states of the first instant republished every control
period, until each of those drivers takes part, so every driver starts from the world's
first state. ``discovery_wait``: at start the
sim looks that long for an older sim on its ROS domain (their start times on the latched
``/sim/started``) and refuses to run beside one; it also stops when it discovers one later.
``identity`` ('' = a random one): the frame id of every state it publishes; a goal whose
frame id is not it (a second suite's driver, following its own sim) is ignored, counted
(``foreign_goals`` on /diagnostics) and logged once per identity. Bringup gives the sim
and its drivers (``sim_identity``) one.

Threads: the stepping loop (:meth:`SimNode.run`, the main thread) makes every PyBullet
call and takes the drivers' commands itself (:class:`requbis_ros.waiting.SubscriptionWaiter`:
no executor between the loop and its topics); the node's executor (parameters and
services) runs in a thread of its own, whose service callbacks hand their work to the
loop and wait for it (so an attachment can take sim time).
"""

from __future__ import annotations

import collections
import os
import queue
import secrets
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from requbis_msgs.srv import SetAttachment
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import SetBool, Trigger

from requbis_ros import node_glue
from requbis_ros.core import model
from requbis_ros.core.echo import show
from requbis_ros.joint_state_cdr import CdrError, JointStateCodec
from requbis_ros.node_glue import LATCHED, PARAMETERS, RELIABLE, TableNode, sim_bus
from requbis_ros.waiting import (
    SWITCH_INTERVAL,
    LatestMessage,
    ManualCallbackGroup,
    SpinThread,
    SubscriptionWaiter,
)

from . import attachment_sim
from .servos import AttachmentRequest, SnakeServos
from .world import Spawn, World, default_spawn

LATCHED_ALL = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)  # every sim's sample
MAX_LAG = 0.1  # wall s behind the pacing schedule after which it stops catching up
DIAG_PERIOD = 1.0  # wall s between /diagnostics messages
ATTACHED_PERIOD = 0.1  # sim s between looks at the attachment joints
WAIT_LOG_PERIOD = 10.0  # wall s between two "waiting for the drivers" lines
SERVICE_WAIT = 120.0  # wall s a service call waits for the loop before it gives up
THROTTLE_S = 2.0
FOREIGN_LOGGED = 8  # foreign identities logged per snake (then counted only)


def time_msg(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


@dataclass
class _Bus:
    """One snake's servo bus: its servos, topics, and how its driver answers."""

    servos: SnakeServos
    codec: JointStateCodec  # the states and goals go serialized (joint_state_cdr)
    state_pub: object
    attached_pub: object
    member: bool = False  # in lockstep: the sim waits for this driver's answer
    answered_ns: int = -1  # stamp of the last state a command answered
    attached: bool | None = None
    # counters for /diagnostics (since start)
    ticks: int = 0  # states published while the driver took part
    answers: int = 0
    late: int = 0
    missed: int = 0
    timeouts: int = 0
    refused: int = 0
    foreign: int = 0  # goals with another sim's identity (a second suite's): ignored
    foreign_ids: set = field(default_factory=set)  # (logged once each, up to FOREIGN_LOGGED)
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))


class SimNode(TableNode, Node):
    """Parameters and services; :meth:`run` steps the world (see the module doc)."""

    TABLE = "sim"

    def __init__(self, **kwargs):
        super().__init__("sim", **kwargs)
        if self.get_parameter("use_sim_time").value:
            self.get_logger().warn("the sim provides /clock and never uses sim time itself")
            self.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, False)])

        prm = self.declare_table()
        self.gui = bool(prm["gui"])
        self.physics_rate = prm["physics_rate"]
        self.servo_rate = prm["servo_rate"]
        self.real_time_factor = prm["real_time_factor"]
        self.lockstep = bool(prm["lockstep"])
        self.lockstep_timeout = prm["lockstep_timeout"]
        self.attachment_timeout = prm["attachment_timeout"]
        clock_rate = prm["clock_rate"]
        self.snakes = list(prm["snakes"])
        self.wait_for_drivers = list(prm["wait_for_drivers"] or [])
        unknown = [s for s in self.wait_for_drivers if s not in self.snakes]
        if unknown:
            raise ValueError(f"wait_for_drivers names {unknown}, not among the snakes "
                             f"{self.snakes}")
        # in the frame id of every state; a goal must carry it (another suite's drivers,
        # following another sim on this domain, would otherwise drive this one)
        self.identity = node_glue.check_identity("identity", str(prm["identity"])) or \
            f"sim-{secrets.token_hex(6)}"
        gt_rate = prm["ground_truth_rate"]
        self.record_dir = str(prm["record_dir"])
        record_fps = prm["record_fps"]
        self.record_size = [int(v) for v in prm["record_size"]]
        spawn = {}
        for i, s in enumerate(self.snakes):
            v = self.declare_member(PARAMETERS["sim"]["<snake>.spawn"], f"{s}.spawn",
                                    default_spawn(i).as_list())
            if len(v) != 4:
                raise ValueError(f"{s}.spawn needs [x, y, z, yaw], got {v}")
            spawn[s] = Spawn(*map(float, v))
        self.steps_per_tick = node_glue.steps_per_tick(self.physics_rate, self.servo_rate)
        self._gt_period = 1.0 / gt_rate if gt_rate > 0 else 0.0
        self._clock_period = 1.0 / clock_rate
        self._next_clock = 0.0
        if self.record_dir and not (record_fps > 0 and len(self.record_size) == 2
                                    and min(self.record_size) > 0):
            raise ValueError("record_fps must be > 0 and record_size [width, height] > 0")
        self._record_every = max(1, round(self.physics_rate / record_fps)) if self.record_dir \
            else 0
        world_kwargs = dict(snakes=self.snakes, spawn=spawn, physics_rate=self.physics_rate,
                            lateral_friction=prm["lateral_friction"],
                            anisotropic_friction=prm["anisotropic_friction"],
                            self_collision=bool(prm["self_collision"]))
        World(-1, **world_kwargs)  # validate the parameters before connecting

        self.client_id = p.connect(p.GUI if self.gui else p.DIRECT)
        if self.client_id < 0:
            raise RuntimeError("PyBullet could not start" + (" its GUI (no display?)"
                                                             if self.gui else ""))
        self.world = World.create(self.client_id, **world_kwargs)
        lo, hi = model.joint_limits()

        # the servo buses: their commands are taken by the stepping loop, not the executor
        self._waiter = SubscriptionWaiter(self.context)
        manual = ManualCallbackGroup()
        self.buses: dict[str, _Bus] = {}
        for s in self.snakes:
            names = model.joint_names(s)
            self.buses[s] = _Bus(
                SnakeServos(self.client_id, self.world.bodies[s], names, lo, hi),
                JointStateCodec(names, frame_id=self.identity),
                self.create_publisher(JointState, f"{sim_bus(s)}/joint_states", RELIABLE),
                self.create_publisher(Bool, f"{sim_bus(s)}/attached", LATCHED))
            self._waiter.add(self.create_subscription(
                JointState, f"{sim_bus(s)}/joint_command", self._command_cb(s), RELIABLE,
                callback_group=manual, raw=True))
            self.create_service(SetBool, f"{sim_bus(s)}/set_torque", self._torque_cb(s))
            self.create_service(SetAttachment, f"{sim_bus(s)}/set_attachment",
                                self._attachment_cb(s))
        self.create_service(Trigger, "/sim/align_snakes", self._on_align)
        self._watch_for_another_sim(prm["discovery_wait"])
        node_glue.signal_ready()  # alone on the domain: bringup starts the other nodes
        self.add_on_set_parameters_callback(self._on_set_parameters)  # all declared now
        self._clock_pub = self.create_publisher(Clock, "/clock", RELIABLE)
        self._gt_pubs = {s: self.create_publisher(PoseStamped, f"/{s}/ground_truth", 10)
                         for s in self.snakes}
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

        self._requests: queue.SimpleQueue = queue.SimpleQueue()  # (fn, done, box)
        self._pending: list = []  # (AttachmentRequest, done, box)
        self._next_wait_log = 0.0  # wall s of the next "waiting for the drivers" line
        self._tick_ns = 0  # stamp of the states last published
        self._tick_wall = 0.0  # when they were published
        self._wall_period = 0.0  # wall s of a control period at the real-time factor
        self.wall_elapsed = 0.0
        self._sim_start = 0.0
        self._service_executor = SingleThreadedExecutor(context=self.context)
        self._service_executor.add_node(self)
        self._services_thread = SpinThread(self._service_executor, self.context,
                                           self.get_logger(), "sim-services")
        self.get_logger().info(
            f"world up: {', '.join(self.snakes)}, {self.physics_rate:g} Hz physics, servos "
            f"at {self.servo_rate:g} Hz, real_time_factor {self.real_time_factor:g}, "
            f"lockstep {'on' if self.lockstep else 'off'}, identity {self.identity} (the "
            "frame id of its joint states; goals without it are ignored)")
        # after the world is loaded (seconds of CPU that RLIMIT_RTTIME would take for a
        # runaway thread); this thread (the stepping loop) and the middleware's, not the
        # services' executor
        node_glue.set_thread_priority(self, prm["thread_priority"], this_thread=True, why_not=(
            "the sim runs free (real_time_factor 0)" if self.real_time_factor <= 0 else
            f"real_time_factor {self.real_time_factor:g}: faster than real time is a batch "
            "job" if self.real_time_factor > 1 else
            "the GUI renders in the sim's thread" if self.gui else ""))

    def _watch_for_another_sim(self, wait: float) -> None:
        """Two sims on one domain make two clocks and two worlds answer the same drivers.
        Each sim publishes its start time on ``/sim/started`` (latched); the younger one
        refuses to run, at start (after up to ``wait`` s of discovery) or as soon as it
        discovers the older one (:meth:`_check_for_an_older_sim`)."""
        self._started = time.time()
        self._older: float | None = None

        def cb(msg: Float64) -> None:
            if msg.data < self._started - 1e-6:
                self._older = msg.data if self._older is None else min(self._older, msg.data)

        self._started_in = LatestMessage(self.create_subscription(
            Float64, "/sim/started", cb, LATCHED_ALL, callback_group=ManualCallbackGroup()))
        self.create_publisher(Float64, "/sim/started", LATCHED_ALL).publish(
            Float64(data=self._started))
        deadline = time.monotonic() + max(0.0, wait)
        while not self._check_for_an_older_sim() and time.monotonic() < deadline:
            time.sleep(0.05)

    def _check_for_an_older_sim(self) -> bool:
        """False, or raises RuntimeError naming the domain when an older sim runs there."""
        self._started_in.take()
        if self._older is None:
            return False
        raise RuntimeError(
            f"another sim (started {self._started - self._older:.1f} s before this one) is "
            f"running on ROS domain {os.environ.get('ROS_DOMAIN_ID', '0')}: two there would "
            "mix the clocks and the drivers of both; stop it or set another ROS_DOMAIN_ID")

    def _on_set_parameters(self, params) -> SetParametersResult:
        try:  # (use_sim_time false: what the sim set itself)
            self.check_changes([q for q in params if q.name != "use_sim_time" or q.value])
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    # -- the stepping loop (every PyBullet call is made here) --

    def run(self) -> None:
        """Step the world until the context shuts down (SIGINT)."""
        world, rtf = self.world, self.real_time_factor
        step_wall = 1.0 / (self.physics_rate * rtf) if rtf else 0.0
        self._wall_period = step_wall * self.steps_per_tick
        ns_per_step = 1e9 / self.physics_rate
        next_gt = next_attached = 0.0
        wall0 = next_step = time.monotonic()
        self._sim_start = world.sim_time
        window = (wall0, world.sim_time)
        next_diag = wall0 + DIAG_PERIOD
        while self.context.ok():
            now_sim = world.sim_time
            self._serve_requests(now_sim)
            stamp_ns = round(world.steps * ns_per_step)
            stamp = time_msg(stamp_ns)
            # before the first step, until the drivers of wait_for_drivers take part, the
            # clock holds at 0 and the first states go out again each control period (wall),
            # not counted as ticks
            holding = world.steps == 0 and self._drivers_missing(now_sim)
            self._publish_states(stamp, stamp_ns, count=not holding)
            if now_sim >= next_attached:
                self._publish_attached()
                next_attached = now_sim + ATTACHED_PERIOD
            if self._gt_period and now_sim >= next_gt:
                self._publish_ground_truth(stamp)
                next_gt = max(next_gt + self._gt_period, now_sim)
            if holding:
                period = 1.0 / self.servo_rate
                self._spin_bus(period, until=time.monotonic() + period)
                next_step = time.monotonic()
                window = (next_step, world.sim_time)  # the real-time factor from the start
                continue
            if self.lockstep:
                self._wait_for_answers(stamp_ns)
            for _ in range(self.steps_per_tick):
                if step_wall:
                    next_step += step_wall
                    delay = next_step - time.monotonic()
                    if delay < -MAX_LAG:
                        next_step = time.monotonic()  # fell behind: no burst to catch up
                    self._spin_bus(max(0.0, delay), until=next_step)
                world.step()
                if self._record_every and world.steps % self._record_every == 0:
                    self._record_frame(world.steps // self._record_every)
            if not step_wall:
                self._spin_bus(0.0)
            now = time.monotonic()
            self.wall_elapsed = now - wall0
            if now >= next_diag:
                self._check_for_an_older_sim()
                window = self._publish_diagnostics(now, window)
                next_diag = now + DIAG_PERIOD

    def _drivers_missing(self, now_sim: float) -> bool:
        """Before the first step: are drivers of ``wait_for_drivers`` not taking part yet?
        (Logged every WAIT_LOG_PERIOD wall s.) Each driver then starts from the world's
        first state, so the run does not depend on when the processes came up."""
        missing = [s for s in self.wait_for_drivers if not self.buses[s].member]
        if missing and time.monotonic() >= self._next_wait_log:
            self._next_wait_log = time.monotonic() + WAIT_LOG_PERIOD
            self.get_logger().info(
                f"waiting for the drivers of {', '.join(missing)} to take part before the "
                "first step (wait_for_drivers); the clock holds at 0")
        return bool(missing)

    def _spin_bus(self, timeout: float, until: float | None = None) -> None:
        """Take the drivers' commands: wait up to ``timeout`` s (until ``until``, wall),
        or only take what is there (0)."""
        self._waiter.spin_once(timeout)
        while until is not None and self.context.ok():
            timeout = until - time.monotonic()
            if timeout <= 0.0:
                return
            self._waiter.spin_once(timeout)

    def _wait_for_answers(self, stamp_ns: int) -> None:
        deadline = self._tick_wall + self.lockstep_timeout
        while self.context.ok():
            self._serve_requests(self.world.sim_time)  # e.g. a driver turning its torque off
            waiting = [s for s, b in self.buses.items()
                       if b.member and b.answered_ns != stamp_ns]
            if not waiting:
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                for s in waiting:
                    bus = self.buses[s]
                    bus.member = False
                    bus.timeouts += 1
                    self.get_logger().warn(
                        f"lockstep: {s}'s driver did not answer the states of "
                        f"{stamp_ns * 1e-9:.3f} s within {self.lockstep_timeout:g} s (wall): "
                        "stepping on without it until it answers again")
                return
            self._waiter.spin_once(remaining)

    def _command_cb(self, snake: str):
        bus = self.buses[snake]
        names = bus.codec.names
        index = {n: i for i, n in enumerate(names)}
        n = len(names)

        def cb(data: bytes) -> None:
            now = time.monotonic()
            if not bus.codec.has_frame_id(data):
                self._foreign_goal(snake, bus, data)
                return
            try:
                stamp_ns, got, q, v, _ = JointStateCodec.decode(data)
            except CdrError as e:
                bus.refused += 1
                self.get_logger().error(f"{snake}: command refused: {e}",
                                        throttle_duration_sec=THROTTLE_S)
                return
            if stamp_ns == self._tick_ns:
                bus.latencies.append(now - self._tick_wall)
                if self._wall_period and now - self._tick_wall > self._wall_period:
                    bus.late += 1
            try:
                if len(got) != n or len(q) != n or (got != names and set(got) != set(index)):
                    raise ValueError(f"need positions for exactly the joints {names}, got "
                                     f"{len(q)} for {got[:n + 1]}")
                if len(v) and len(v) != n:
                    raise ValueError(f"need {n} moving speeds, got {len(v)}")
                if got != names:  # another order: by name
                    order = np.argsort([index[name] for name in got])
                    q, v = q[order], v[order] if len(v) else v
                bus.servos.command(q, v if len(v) else None)
            except ValueError as e:
                bus.refused += 1
                self.get_logger().error(f"{snake}: command refused: {e}",
                                        throttle_duration_sec=THROTTLE_S)
            if not bus.member and bus.servos.torque_on:
                bus.member = True  # takes part in the lockstep from now on
                if self.lockstep:
                    self.get_logger().info(f"lockstep: {snake}'s driver takes part")
            bus.answered_ns = max(bus.answered_ns, stamp_ns)
            if stamp_ns == self._tick_ns:
                bus.answers += 1

        return cb

    def _foreign_goal(self, snake: str, bus: _Bus, data: bytes) -> None:
        """A goal not stamped with this sim's identity: counted, logged once per identity,
        not applied, no answer in the lockstep."""
        bus.foreign += 1
        try:
            other = JointStateCodec.frame_id_of(data)
        except CdrError as e:
            other = f"(unreadable: {e})"
        if other in bus.foreign_ids or len(bus.foreign_ids) >= FOREIGN_LOGGED:
            return
        bus.foreign_ids.add(other)
        self.get_logger().error(
            f"{snake}: goals on {sim_bus(snake)}/joint_command for another sim (identity "
            f"{show(other)}, this sim's is {self.identity}) ignored: a second suite's driver "
            f"on ROS domain {os.environ.get('ROS_DOMAIN_ID', '0')}? (counted as "
            "foreign_goals on /diagnostics; logged once per identity)")

    def _publish_states(self, stamp, stamp_ns: int, count: bool = True) -> None:
        for bus in self.buses.values():
            if bus.member and count:
                bus.ticks += 1
                if not self.lockstep and self._tick_ns and bus.answered_ns < self._tick_ns:
                    bus.missed += 1
        self._tick_ns, self._tick_wall = stamp_ns, time.monotonic()
        for bus in self.buses.values():
            bus.state_pub.publish(bus.codec.encode(stamp_ns, *bus.servos.state()))
        if self.world.sim_time >= self._next_clock:  # after: the drivers' states go first
            self._clock_pub.publish(Clock(clock=stamp))
            self._next_clock = max(self._next_clock + self._clock_period, self.world.sim_time)

    def _publish_attached(self) -> None:
        for snake, bus in self.buses.items():
            body = self.world.bodies[snake]
            if not attachment_sim.has_rack(self.client_id, body):
                continue
            value = attachment_sim.joint_of(self.client_id, body) is not None
            if value != bus.attached:
                bus.attached = value
                bus.attached_pub.publish(Bool(data=value))

    def _publish_ground_truth(self, stamp) -> None:
        for snake, pub in self._gt_pubs.items():
            (x, y, z), (qx, qy, qz, qw) = self.world.centre_link_pose(snake)
            msg = PoseStamped()
            msg.header.stamp = stamp
            msg.header.frame_id = "world"
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = qx, qy, qz, qw
            pub.publish(msg)

    def _record_frame(self, index: int) -> None:
        """One rendered frame as <record_dir>/frame_<index>.png (sim time = index / fps)."""
        from PIL import Image

        os.makedirs(self.record_dir, exist_ok=True)
        image = self.world.render(*self.record_size)
        Image.fromarray(image).save(os.path.join(self.record_dir, f"frame_{index:06d}.png"))

    # -- requests from the service thread, served between two control periods --

    def _serve_requests(self, now: float) -> None:
        while True:
            try:
                fn, done, box = self._requests.get_nowait()
            except queue.Empty:
                break
            try:
                result = fn()
            except ValueError as e:
                result = (False, str(e))
            if isinstance(result, AttachmentRequest):
                self._pending.append((result, done, box))
            else:
                box.append(result)
                done.set()
        for item in list(self._pending):
            request, done, box = item
            result = request.poll(now)
            if result is not None:
                self._pending.remove(item)
                box.append(result)
                done.set()

    def _ask_loop(self, fn) -> tuple[bool, str]:
        """Run ``fn`` in the stepping loop; (success, message) when it is done."""
        done, box = threading.Event(), []
        self._requests.put((fn, done, box))
        self._waiter.wake()  # the loop may be waiting for a driver's answer: serve it now
        if not done.wait(SERVICE_WAIT):
            return False, f"the simulation did not serve the request within {SERVICE_WAIT:g} s"
        return box[0]

    def _torque_cb(self, snake: str):
        bus = self.buses[snake]

        def set_torque(on: bool):
            bus.servos.torque(on)
            if not on:
                bus.member = False
            return True, f"{snake}: torque {'on, holding the present positions' if on else 'off'}"

        def cb(req: SetBool.Request, res: SetBool.Response):
            on = bool(req.data)
            res.success, res.message = self._ask_loop(lambda: set_torque(on))
            self.get_logger().info(res.message)
            return res

        return cb

    def _attachment_cb(self, snake: str):
        def cb(req: SetAttachment.Request, res: SetAttachment.Response):
            engage = bool(req.engage)
            res.success, res.message = self._ask_loop(lambda: AttachmentRequest(
                self.client_id, self.world.bodies, snake, engage, self.world.sim_time,
                self.attachment_timeout))
            self._log_result(res.success, f"{snake} set_attachment engage={engage}: "
                                          f"{res.message}")
            return res

        return cb

    def _on_align(self, req, res):
        res.success, res.message = self._ask_loop(lambda: (True, self.world.place_beside()))
        self._log_result(res.success, f"/sim/align_snakes: {res.message}")
        return res

    def _log_result(self, ok: bool, text: str) -> None:
        # two call sites: rclpy refuses one call site that changes its severity
        if ok:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)

    # -- diagnostics --

    def _publish_diagnostics(self, now: float, window: tuple[float, float]):
        wall0, sim0 = window
        sim = self.world.sim_time
        rtf = (sim - sim0) / (now - wall0) if now > wall0 else 0.0
        target = self.real_time_factor
        slow = bool(target) and rtf < 0.8 * target
        statuses = [DiagnosticStatus(
            level=bytes([1 if slow else 0]), name="sim: world", hardware_id="sim",
            message=(f"real-time factor {rtf:.2f} of {target:g}" if target else
                     f"free-running at real-time factor {rtf:.2f}"),
            values=[KeyValue(key=k, value=str(v)) for k, v in (
                ("real_time_factor", f"{rtf:.4f}"), ("target_real_time_factor", target),
                ("sim_time", f"{sim:.3f}"), ("lockstep", self.lockstep),
                ("servo_rate", self.servo_rate), ("physics_rate", self.physics_rate))])]
        for snake, bus in self.buses.items():
            lat = np.array(bus.latencies) * 1e3 if bus.latencies else np.zeros(1)
            behind = bus.ticks and (bus.late + bus.missed) > 0.01 * bus.ticks
            level = 1 if (behind or bus.timeouts or bus.refused or bus.foreign) else 0
            statuses.append(DiagnosticStatus(
                level=bytes([level]), name=f"sim: {snake} servos", hardware_id=snake,
                message=("driver taking part" if bus.member else "no driver answering")
                + (f"; {bus.timeouts} lockstep timeouts" if bus.timeouts else "")
                + (f"; {bus.foreign} goals for another sim ignored" if bus.foreign else "")
                + (f"; {bus.late + bus.missed} of {bus.ticks} ticks late or missed"
                   if behind else ""),
                values=[KeyValue(key=k, value=str(v)) for k, v in (
                    ("member", bus.member), ("ticks", bus.ticks), ("answers", bus.answers),
                    ("late", bus.late), ("missed", bus.missed), ("timeouts", bus.timeouts),
                    ("refused", bus.refused), ("foreign_goals", bus.foreign),
                    ("identity", self.identity),
                    ("answer_p50_ms", f"{np.percentile(lat, 50):.3f}"),
                    ("answer_p99_ms", f"{np.percentile(lat, 99):.3f}"),
                    ("torque_on", bus.servos.torque_on))]))
        msg = DiagnosticArray(status=statuses)
        msg.header.stamp = time_msg(round(sim * 1e9))
        self._diag_pub.publish(msg)
        if slow:
            self.get_logger().warn(
                f"real-time factor {rtf:.2f} < {target:g}: the machine (or, in lockstep, a "
                "driver) is too slow for this physics_rate", throttle_duration_sec=30.0)
        return now, sim

    # -- lifecycle --

    def achieved_real_time_factor(self) -> float:
        if self.wall_elapsed <= 0:
            return 0.0
        return (self.world.sim_time - self._sim_start) / self.wall_elapsed

    def shutdown(self) -> None:
        """Stop the service thread, answer waiting callers, disconnect; idempotent."""
        for _, done, box in self._pending:
            box.append((False, "the simulation stopped"))
            done.set()
        self._pending = []
        self._services_thread.stop(timeout=5.0)  # before the node goes: it holds handles
        self._waiter.destroy()
        # after SIGINT the context is gone: log without the node's /rosout publisher
        log = self.get_logger() if self.context.ok() else get_logger("sim.shutdown")
        log.info(f"stopped after {self.world.steps} steps ({self.world.sim_time:.2f} sim s), "
                 f"real-time factor {self.achieved_real_time_factor():.2f}")
        try:
            p.disconnect(physicsClientId=self.client_id)
        except p.error:
            pass


def main(args=None) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL)
    return node_glue.main(SimNode, args, name="sim", what="cannot run the sim",
                          errors=(RuntimeError, ValueError, ParameterException),
                          spin=SimNode.run, close=SimNode.shutdown)


if __name__ == "__main__":
    raise SystemExit(main())
