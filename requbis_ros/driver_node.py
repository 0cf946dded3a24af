"""The driver node: one snake's servos behind trajectory_msgs/JointTrajectory.

A ROS 2 managed (lifecycle) node. It follows joint trajectories like ros2_control's
joint_trajectory_controller (:mod:`requbis_ros.core.trajectory`) and publishes the joints'
states; the servos are reached through a backend chosen by the ``backend`` parameter
(:mod:`requbis_ros.backends`): ``sim`` (the sim node's servos over its topics,
:mod:`requbis_ros.backends.sim_bridge`; ``pybullet`` is an old name of it) or
``dynamixel`` (the real robot's Protocol 1.0 bus, :mod:`requbis_ros.backends.dynamixel`).

Lifecycle (``ros2 lifecycle set /<snake>/driver configure|activate|deactivate|cleanup|
shutdown``):

- configure: make and open the backend (sim: wait for the sim's joint states, up to
  ``connect_timeout``; dynamixel: open the port, ping and verify every servo, check / set
  return delay and status return level).
- activate: torque on holding the present positions (read back), start the control ticks.
- deactivate: stop the ticks, torque off. cleanup: close the backend.
- shutdown, SIGINT / SIGTERM and every error exit: torque off (best effort, each servo;
  the simulated servos keep holding) and close.
- ``autostart`` (default true) configures and activates at start, so ``ros2 run`` alone
  gives a working driver; if that fails the process ends with status 1 and the reason
  (e.g. the ID of a missing servo). With ``autostart:=false`` the node waits unconfigured.

Topics and services (relative names, see below for the namespace):
- ``joint_trajectory`` (in, trajectory_msgs/JointTrajectory). A zero ``header.stamp``
  starts it now, else at that stamp. A trajectory that fails validation (unknown or
  duplicate joints, no points, non-increasing times, positions outside the limits,
  rows of the wrong length, non-finite values) is refused with an error in the log,
  and the running trajectory keeps running. Joints it does not name hold. Refused too
  while the node is not active.
- ``joint_states`` (out, sensor_msgs/JointState) every control tick while active. Only
  the joints actually read in that tick are in the message (a servo that did not answer
  is left out, never republished with its old value); the stamp is the node clock at the
  tick: with the sim backend the sim time of the sim's state, with the dynamixel backend
  the time of the bus reads (the middle of the read phase) on the node clock.
- ``set_attachment`` (requbis_msgs/srv/SetAttachment): deploy / retract the attachment
  rack through the backend (dynamixel: the board on ``attachment_port``; sim: the
  simulated rack, which refuses to deploy unless the other snake is aligned and answers
  when the sim has made or removed the joint, see :mod:`requbis_sim.servos`).
- ``attached`` (out, std_msgs/Bool, latched: transient local, depth 1): whether the snake
  is joined to the other (sim: the joint exists in the world, so both snakes' drivers
  say so whoever deployed; dynamixel: the board's last known rack state, deployed = true).
  Published when it changes: after ``set_attachment`` and from a 2 Hz poll of the backend
  (steady clock); nothing while the backend cannot tell.
- ``rearm`` (std_srvs/srv/Trigger): write the torque limit back to servos that shut
  themselves down (overload / overheat), holding their present position.
- ``/diagnostics`` (out, diagnostic_msgs/DiagnosticArray): the driver's state, its control
  loop (``loop_hz``, missed ticks; WARN when more than 1 % of the ticks of the last
  ``LOOP_WINDOW`` s were missed) and the backend's statuses (dynamixel: the bus and each
  servo: voltage, temperature, load, error bits, communication errors; sim: the bridge),
  every 1/``diagnostics_rate`` s (wall) and at once when a level changes.

Namespace: ``ros2 run requbis_ros driver --ros-args -p snake:=snake_a`` (root namespace)
and ``... -r __ns:=/snake_a`` both give ``/snake_a/joint_trajectory`` etc.: in the root
namespace the topics and services get the prefix ``<snake>/``.

Parameters: the ``driver`` table of :data:`requbis_ros.node_glue.PARAMETERS` (type, default,
range and description of each; docs/parameters.md prints it). Every parameter is read at
start and refused at runtime with the reason, but ``watchdog_timeout``.

Threads: the control loop runs in a thread of its own, paced by the backend (the sim's
states) or by ``rate`` (steady clock); the node's executor (single-threaded: trajectories,
lifecycle, parameters, rearm, diagnostics) never runs a tick, so neither a burst of
trajectories nor a slow service call delays one; ``set_attachment`` (seconds long) and the
``attached`` poll run on a second node, ``<name>_attachment``, spun by a third thread.

Every tick: read the backend, publish the joint states, sample the trajectory, write the
setpoint (with a paced backend every tick: the sim waits for it). A sampled setpoint
outside the joint limits (possible only through cubic Hermite overshoot between valid
points) is refused: the trajectory is dropped and the last setpoint held. When servos
come back (re-probed, re-armed, port reconnected, the sim restarted) the running
trajectory is dropped and the present positions held. Backend errors are logged
(throttled) and the node keeps running.
"""

from __future__ import annotations

import collections
import sys
import threading
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.serialization import deserialize_message
from requbis_msgs.srv import SetAttachment
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from requbis_ros import node_glue
from requbis_ros.backends import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    BackendError,
    DiagStatus,
    ServoBackend,
)
from requbis_ros.backends.factory import make_backend
from requbis_ros.core import model
from requbis_ros.core.trajectory import (
    TrajectoryError,
    TrajectoryFollower,
    message_arrays,
    parse_trajectory,
)
from requbis_ros.node_glue import LATCHED, TableNode
from requbis_ros.waiting import (
    SWITCH_INTERVAL,
    ManualCallbackGroup,
    SpinThread,
    SubscriptionWaiter,
    WaiterThread,
)

THROTTLE_S = 2.0  # s between repeats of the same backend error in the log
TRAJECTORY_DEPTH = 10  # trajectories the subscription keeps, and the big ones that wait
FAST_TRAJECTORY_BYTES = 65536  # serialized: parsed at the loop's priority up to this size
FAST_PARSE_SHARE = 0.05  # of a core the trajectory thread may parse at that priority
FAST_PARSE_BURST = 0.02  # CPU s of it that may be spent at once (a gait stream: 2 ms a s)
READ_RETRY_S = 0.01  # wall s before a read that failed is tried again
ATTACHED_POLL_S = 0.5  # s (steady clock) between looks at the backend's attachment state
LOOP_WINDOW = 2.0  # wall s over which the control loop's rate and missed ticks are judged
MISSED_WARN = 0.01  # fraction of missed ticks in that window that makes it a WARN
LEVEL_CHECK_S = 0.1  # wall s between the loop's looks at the diagnostic levels
MEASURED_AGE = 0.5  # wall s a reading stays where the joints are, for a trajectory's start
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE

# the driver's own parameters; the others of its table are options of the backend
OWN_PARAMETERS = ("backend", "rate", "autostart", "diagnostics_rate", "watchdog_timeout",
                  "thread_priority")


class StartupError(RuntimeError):
    """autostart could not configure or activate the node."""


def topic_prefix(namespace: str, snake: str) -> tuple[str, str | None]:
    """(prefix for the relative topic names, warning or None) for this node namespace."""
    if namespace in ("", "/"):
        return f"{snake}/", None
    if namespace.rstrip("/") == f"/{snake}":
        return "", None
    return "", (f"namespace {namespace!r} is not '/{snake}': topics are "
                f"{namespace.rstrip('/')}/joint_trajectory and .../joint_states")


def diagnostic_status(prefix: str, d: DiagStatus) -> DiagnosticStatus:
    return DiagnosticStatus(
        level=bytes([d.level]), name=f"{prefix}{d.name}", message=d.message,
        hardware_id=d.hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in d.values.items()])


class LoopStats:
    """Ticks and missed ticks of the control loop, over the last LOOP_WINDOW wall s.

    A tick is missed when its period passed without one: with the driver's own pacing, a
    tick that came more than a period late; with a paced backend, a state of the sim the
    loop never read (a gap of more than one period between the states' times, the period
    being the shortest gap seen)."""

    def __init__(self):
        self.ticks = 0
        self.missed = 0
        self._recent: collections.deque = collections.deque()  # (wall, missed, busy s)
        self._recent_missed = 0
        self._period_ns: int | None = None
        self._last_ns: int | None = None

    def tick(self, missed: int = 0, clock_ns: int | None = None, busy: float = 0.0) -> None:
        if clock_ns is not None:
            if self._last_ns is not None and clock_ns > self._last_ns:
                gap = clock_ns - self._last_ns
                self._period_ns = gap if self._period_ns is None else min(self._period_ns, gap)
                missed += max(0, round(gap / self._period_ns) - 1)
            elif self._last_ns is not None and clock_ns < self._last_ns:
                self._period_ns = None  # the sim restarted
            self._last_ns = clock_ns
        now = time.monotonic()
        self.ticks += 1
        self.missed += missed
        self._recent.append((now, missed, busy))
        self._recent_missed += missed
        while self._recent[0][0] < now - LOOP_WINDOW:
            self._recent_missed -= self._recent.popleft()[1]

    def missed_fraction(self) -> float:
        """Of the ticks due in the last window, the fraction missed."""
        n = len(self._recent)
        return self._recent_missed / (n + self._recent_missed) if n else 0.0

    def window(self) -> tuple[float, float, float]:
        """(ticks per second, missed fraction, longest tick in s) of the last window."""
        recent = list(self._recent)
        if len(recent) < 2:
            return 0.0, 0.0, 0.0
        span = max(time.monotonic() - recent[0][0], 1e-9)
        return len(recent) / span, self.missed_fraction(), max(b for _, _, b in recent)


class DriverNode(TableNode, LifecycleNode):
    TABLE = "driver"

    def __init__(self, backend: ServoBackend | None = None, **kwargs):
        """``backend``: use this one instead of making it from the parameters (tests)."""
        super().__init__("driver", **kwargs)
        p = self.declare_table()
        node_glue.set_thread_priority(self, p["thread_priority"])
        self.snake = str(p["snake"])
        self.backend_name = str(p["backend"])
        self.rate = p["rate"]
        self.autostart = bool(p["autostart"])
        self.watchdog_timeout = p["watchdog_timeout"]
        self._options = {"context": self.context,
                         **{k: v for k, v in p.items() if k not in OWN_PARAMETERS}}
        diag_rate = p["diagnostics_rate"]

        self.joint_names = model.joint_names(self.snake)
        self.lower, self.upper = model.joint_limits()
        self._given_backend = backend
        self.backend: ServoBackend | None = None
        self.active = False
        self.last_error = ""
        self._setpoint: np.ndarray | None = None
        self._written: np.ndarray | None = None
        self.follower: TrajectoryFollower | None = None
        self._reading = None  # the loop's latest reading (the trajectories' first moves)
        self._follower_lock = threading.Lock()  # the trajectory callback vs the loop
        self._io_lock = threading.RLock()  # the loop's backend I/O vs rearm and transitions
        self._loop_thread: threading.Thread | None = None
        self._running = False
        self._tick_ns: int | None = None  # the backend's time of the last tick (paced)
        self._last_tick: tuple[int, float] | None = None  # (clock ns, wall s) of the last tick
        self._stop = threading.Event()
        self.stats = LoopStats()
        self._diag_lock = threading.Lock()
        self._next_level_check = 0.0
        self._diag_levels: tuple = ()
        self._diag_prefix = f"{self.get_fully_qualified_name()}: "
        self._use_sim_time = bool(self.get_parameter("use_sim_time").value)

        prefix, warning = topic_prefix(self.get_namespace(), self.snake)
        if warning:
            self.get_logger().warn(warning)
        self._state_pub = self.create_publisher(JointState, f"{prefix}joint_states", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # taken by a thread of its own at the loop's priority, not by the executor, so
        # that a trajectory that comes just before a tick plays in it (through the executor,
        # at the normal scheduler beside the sim and the planners, 30-43 % missed it);
        # a big one is parsed by the executor (_take_trajectory)
        self._traj_sub = self.create_subscription(
            JointTrajectory, f"{prefix}joint_trajectory", self._take_trajectory,
            TRAJECTORY_DEPTH, callback_group=ManualCallbackGroup(), raw=True)
        self._big: collections.deque = collections.deque()  # serialized, for the executor
        self._big_lock = threading.Lock()
        self._fast_budget, self._fast_at = FAST_PARSE_BURST, time.monotonic()  # CPU s
        self._big_wake = self.create_guard_condition(self._on_big_trajectories)
        self._traj_thread = WaiterThread(
            SubscriptionWaiter(self.context, [self._traj_sub]), self.get_logger(),
            "driver-trajectories", setup=node_glue.realtime_thread)
        self._rearm_srv = self.create_service(Trigger, f"{prefix}rearm", self._on_rearm)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(1.0 / diag_rate, self._publish_diagnostics,
                                             clock=steady)
        # set_attachment waits for the rack's motion (up to seconds): a node and thread of
        # its own, so that it holds up neither the ticks nor this node's callbacks
        # (not the process's -p arguments: its clock would subscribe /clock for nothing)
        self._attach_node = rclpy.create_node(f"{self.get_name()}_attachment",
                                              namespace=self.get_namespace(),
                                              context=self.context, use_global_arguments=False,
                                              start_parameter_services=False)
        self._attach_node.create_service(SetAttachment, f"{prefix}set_attachment",
                                         self._on_set_attachment)
        self._attached_pub = self._attach_node.create_publisher(Bool, f"{prefix}attached",
                                                                LATCHED)
        self._attached: bool | None = None  # last published
        self._attach_node.create_timer(ATTACHED_POLL_S, self._poll_attached, clock=steady)
        self._attach_executor = SingleThreadedExecutor(context=self.context)
        self._attach_executor.add_node(self._attach_node)
        self._attach_thread = SpinThread(self._attach_executor, self.context,
                                         self.get_logger(), "driver-attachment")
        self.add_on_set_parameters_callback(self._on_set_parameters)  # all declared now

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Parameters are read at start (the backend, its port, the rates, the clock); only
        ``watchdog_timeout`` changes at runtime."""
        try:
            new = self.check_changes(params)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        self.watchdog_timeout = new.get("watchdog_timeout", self.watchdog_timeout)
        return SetParametersResult(successful=True)

    # -- lifecycle transitions --

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.backend = self._given_backend or make_backend(
                self.backend_name, self.joint_names, model.joint_limits()[0],
                model.joint_limits()[1], **self._options)
            if self.backend.paced:
                self.get_logger().info(f"{self.snake}: waiting for the backend "
                                       f"{self.backend_name} (up to "
                                       f"{self._options['connect_timeout']:g} s)")
            self.backend.open()
        except (BackendError, ValueError) as e:
            return self._fail("configure", e)
        self.lower, self.upper = self.backend.lower, self.backend.upper
        self.last_error = ""
        self.get_logger().info(f"{self.snake}: configured backend {self.backend_name}")
        self._publish_diagnostics()
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            with self._io_lock:
                self.backend.torque(True)  # holds the present positions
                present = self.backend.read().positions
        except BackendError as e:
            self._torque_off()
            return self._fail("activate", e, close=False)
        self._setpoint = np.clip(present, self.lower, self.upper)
        self._written = None
        self._reading = None
        with self._follower_lock:
            self.follower = TrajectoryFollower(  # holds the present positions
                self._setpoint, model.velocity_limits(), self.joint_names)
        self.active = True
        self._start_loop()
        pace = ("paced by the backend" if self.backend.paced else f"{self.rate:g} Hz")
        self.get_logger().info(
            f"{self.snake}: backend {self.backend_name}, ticks {pace}, topics "
            f"{self._traj_sub.topic_name} -> {self._state_pub.topic_name}; holding "
            f"{np.round(self._setpoint, 3).tolist()}")
        self._publish_diagnostics()
        return SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_loop()
        self._torque_off()
        self.get_logger().info(f"{self.snake}: deactivated, torque off")
        self._publish_diagnostics()
        return SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close()
        self.get_logger().info(f"{self.snake}: cleaned up, backend closed")
        return SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return SUCCESS

    def _fail(self, what: str, e: Exception, close: bool = True) -> TransitionCallbackReturn:
        self.last_error = str(e)
        self.get_logger().error(f"{what} failed: {e}")
        if close:
            self._close()
        self._publish_diagnostics()
        return FAILURE

    # -- helpers --

    def _start_loop(self) -> None:
        self._running = True
        self._stop.clear()
        self._loop_thread = threading.Thread(target=self._loop, name="driver-loop",
                                             daemon=True)
        self._loop_thread.start()

    def _stop_loop(self) -> None:
        self._last_tick = None  # a deactivation is no stall
        self.active = False
        self._running = False
        self._stop.set()
        thread, self._loop_thread = self._loop_thread, None
        if thread is not None and thread is not threading.current_thread():
            if self.backend is not None:
                self.backend.wake()
            thread.join(timeout=5.0)

    def _torque_off(self) -> None:
        if self.backend is None:
            return
        try:
            with self._io_lock:
                self.backend.torque(False)
        except BackendError as e:
            self.get_logger().warn(f"torque off failed: {e}")

    def _close(self) -> None:
        if self.backend is not None:
            self.backend.close()
            self.backend = None

    def release(self) -> None:
        """Stop, torque off if the backend wants it at exit (real servos), close; idempotent."""
        self._stop_loop()
        if self.backend is None:
            return
        if self.backend.torque_off_at_exit:
            self._torque_off()
        self._close()

    def _now(self) -> float:
        """Now, for a trajectory stamped zero: the time of the last tick with a paced
        backend (the sim's time, which /clock only follows at its rate), else the clock."""
        if self._tick_ns is not None and self.backend is not None and self.backend.paced:
            return self._tick_ns * 1e-9
        return self.get_clock().now().nanoseconds * 1e-9

    # -- callbacks --

    def _take_trajectory(self, raw: bytes) -> None:
        """A trajectory as it comes (serialized), in the trajectory thread: one of up to
        FAST_TRAJECTORY_BYTES is parsed here at once while this thread's parsing stays
        within FAST_PARSE_SHARE of a core; a bigger one, one past that budget (a flood),
        and any that comes while one waits (to keep their order) is parsed by the
        executor's thread, at the normal scheduler: a flood at a real-time priority would
        take a core from everything else (and the runaway guard would drop the loop's
        priority for good)."""
        now = time.monotonic()
        with self._big_lock:
            self._fast_budget = min(FAST_PARSE_BURST, self._fast_budget + FAST_PARSE_SHARE * (
                now - self._fast_at))
            self._fast_at = now
            if self._big or len(raw) > FAST_TRAJECTORY_BYTES or self._fast_budget <= 0.0:
                if len(self._big) >= TRAJECTORY_DEPTH:
                    self.get_logger().error(
                        f"trajectory refused: {len(self._big)} trajectories wait to be parsed "
                        "(more than this driver takes in: slow down)",
                        throttle_duration_sec=THROTTLE_S)
                    return
                self._big.append(raw)
                self._big_wake.trigger()
                return
        t0 = time.thread_time()
        self._parse_trajectory(raw)
        with self._big_lock:
            self._fast_budget -= time.thread_time() - t0

    def _on_big_trajectories(self) -> None:
        """The executor's part of :meth:`_take_trajectory`: the waiting ones in order."""
        while True:
            with self._big_lock:
                if not self._big:
                    return
                raw = self._big[0]
            try:
                self._parse_trajectory(raw)
            finally:
                with self._big_lock:
                    self._big.popleft()

    def _parse_trajectory(self, raw: bytes) -> None:
        """Deserialize and take a trajectory; one that is no JointTrajectory (a raw
        publisher's bytes) is refused with the reason."""
        try:
            msg = deserialize_message(raw, JointTrajectory)
        except Exception as e:  # noqa: BLE001 - rclpy raises RMWError and others
            self.get_logger().error(f"trajectory refused: {len(raw)} bytes that are no "
                                    f"JointTrajectory ({type(e).__name__})",
                                    throttle_duration_sec=THROTTLE_S)
            return
        self._on_trajectory(msg)

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if not self.active:
            self.get_logger().error("trajectory refused: the driver is not active (lifecycle "
                                    "state: activate it first)")
            return
        stamp = msg.header.stamp
        now = self._now()
        start = now if (stamp.sec == 0 and stamp.nanosec == 0) else (
            stamp.sec + stamp.nanosec * 1e-9)
        try:
            names, times, positions, velocities = message_arrays(msg.joint_names, msg.points)
            traj = parse_trajectory(self.joint_names, self.lower, self.upper, names, times,
                                    positions, velocities, start, now=now)
            measured = self._measured()
            with self._follower_lock:
                if self.follower is not None:
                    self.follower.set(traj, measured, now)
        except TrajectoryError as e:
            self.get_logger().error(f"trajectory refused: {e}")
            return
        self.get_logger().debug(
            f"trajectory accepted: {len(times)} points for {len(names)} joints, start "
            f"{traj.start:.3f} s (stamped {traj.late:.3f} s late, {traj.skipped} skipped)")

    def _measured(self) -> np.ndarray | None:
        """Where the joints are by the loop's latest reading (NaN for a servo that did
        not answer it), or None without a reading of the last MEASURED_AGE wall s."""
        reading = self._reading
        if reading is None or time.monotonic() - reading.stamp > MEASURED_AGE:
            return None
        return np.where(reading.fresh_mask(), reading.positions, np.nan)

    # -- the control loop (its own thread) --

    def _loop(self) -> None:
        node_glue.realtime_thread()  # thread_priority, where it applied (the executor's
        #                              thread, which started this one, is not at it)
        backend = self.backend
        try:
            if backend.paced:
                while self._running:
                    try:
                        reading = backend.read()
                    except BackendError as e:
                        if not self.context.ok():
                            return  # shutting down: the read fails at once from now on
                        if self._running:
                            self._log_events()
                            self.get_logger().error(f"read failed: {e}",
                                                    throttle_duration_sec=THROTTLE_S)
                        # never again at once: a read that fails without waiting would
                        # spin (at a real-time priority, a core nothing else gets)
                        self._stop.wait(READ_RETRY_S)
                        continue
                    t1 = time.monotonic()
                    self._tick(reading)
                    self.stats.tick(clock_ns=reading.clock_ns, busy=time.monotonic() - t1)
                return
            period = 1.0 / self.rate
            next_t = time.monotonic()
            while self._running:
                next_t += period
                delay = next_t - time.monotonic()
                missed = 0
                if delay > 0:
                    if self._stop.wait(delay):
                        break
                elif delay < -period:  # a whole period late: those ticks are lost
                    missed = int(-delay / period)
                    next_t = time.monotonic()
                t1 = time.monotonic()
                self._tick(None)
                self.stats.tick(missed=missed, busy=time.monotonic() - t1)
        except Exception as e:  # noqa: BLE001 - a loop that dies must say so
            if self._running and self.context.ok():
                self.last_error = f"control loop stopped: {e!r}"
                self.get_logger().fatal(self.last_error)
                self._publish_diagnostics()

    def _tick(self, reading) -> None:
        with self._io_lock:
            if self.backend is None or not self._running:
                return
            self._tick_io(reading)
        now = time.monotonic()
        if now >= self._next_level_check:  # a level change goes out within LEVEL_CHECK_S
            self._next_level_check = now + LEVEL_CHECK_S
            self._publish_diagnostics(only_if_changed=True)

    def _tick_io(self, reading) -> None:
        """One tick: read, the goal out (first: with the sim, the lockstep waits for it),
        then the joint states."""
        backend = self.backend
        now_ns = self.get_clock().now().nanoseconds
        if reading is None:
            try:
                reading = backend.read()
            except BackendError as e:
                self._log_events()
                self.get_logger().error(f"read failed: {e}", throttle_duration_sec=THROTTLE_S)
        repeated = False  # the sim's states of one instant again (its clock holds at 0
        #                   until the drivers take part): answered, not republished
        if reading is not None:
            self._reading = reading
        if reading is not None and reading.clock_ns is not None:
            repeated = reading.clock_ns == self._tick_ns
            now_ns = self._tick_ns = reading.clock_ns
        self._watchdog(now_ns, reading)
        resync = backend.take_resync() if reading is not None else None
        if resync is not None and np.any(resync):
            held = self._setpoint.copy()
            held[resync] = np.clip(reading.positions[resync], self.lower[resync],
                                   self.upper[resync])
            with self._follower_lock:
                self.follower.hold(held)
            self._setpoint = held
            self._written = None
            names = [self.joint_names[i] for i in np.nonzero(resync)[0]]
            self.get_logger().warn(f"servos of {names} are back: trajectory cancelled, "
                                   "holding the present positions")
        self._write_setpoint(backend, now_ns)
        if reading is not None and not repeated:
            self._publish_joint_states(reading, now_ns)
            self._log_events()

    def _watchdog(self, now_ns: int, reading) -> None:
        """A gap since the last tick of more than ``watchdog_timeout`` on the driver's clock
        and on the wall clock (the driver was stopped, or starved): the running trajectory
        is dropped and the measured pose held. Resuming it would send the servos at full
        speed to where the trajectory has got to meanwhile (a keyframe the mode manager
        cancelled while this driver was stopped, say)."""
        wall = time.monotonic()
        last, self._last_tick = self._last_tick, (now_ns, wall)
        if last is None:
            return
        gap_clock, gap_wall = (now_ns - last[0]) * 1e-9, wall - last[1]
        if min(gap_clock, gap_wall) <= self.watchdog_timeout:
            return
        held = self._setpoint.copy()
        if reading is not None:
            fresh = reading.fresh_mask()
            held[fresh] = np.clip(reading.positions[fresh], self.lower[fresh], self.upper[fresh])
        with self._follower_lock:
            running = not self.follower.done(now_ns * 1e-9)
            self.follower.hold(held)
        self._setpoint = held
        self.get_logger().warn(
            f"control loop stalled {gap_wall:.2f} s (wall), {gap_clock:.2f} s (driver's clock): "
            + ("trajectory dropped, " if running else "") + "holding the measured pose")

    def _write_setpoint(self, backend: ServoBackend, now_ns: int) -> None:
        with self._follower_lock:
            setpoint = self.follower.sample(now_ns * 1e-9)
            bad = ~np.isfinite(setpoint) | (setpoint < self.lower) | (setpoint > self.upper)
            if np.any(bad):
                i = int(np.nonzero(bad)[0][0])
                self.get_logger().error(
                    f"trajectory dropped: its setpoint {self.joint_names[i]} = "
                    f"{setpoint[i]:.4f} rad leaves the limits [{self.lower[i]:.4f}, "
                    f"{self.upper[i]:.4f}] (Hermite overshoot between points); holding the "
                    "last setpoint")
                self.follower.hold(self._setpoint)
                setpoint = self._setpoint
        self._setpoint = setpoint
        if not backend.paced and self._written is not None and \
                np.array_equal(setpoint, self._written):
            return  # the servos hold their goals; nothing new to send
        try:
            backend.write(setpoint)
        except BackendError as e:
            if self.context.ok():  # at shutdown the publishers' context is gone: not a fault
                self.get_logger().error(f"write failed: {e}", throttle_duration_sec=THROTTLE_S)
        else:
            self._written = setpoint.copy()

    def _publish_joint_states(self, reading, now_ns: int) -> None:
        """The joints read in this tick, stamped with the reading's time on the node clock
        (the sim's states: their sim time; the bus: now less the reading's age)."""
        if reading.raw is not None and reading.fresh is None:
            self._publish(self._state_pub, reading.raw)  # the sim's state, as it came
            return
        if reading.clock_ns is not None or self._use_sim_time:
            stamp_ns = now_ns
        else:
            stamp_ns = now_ns - int(max(0.0, time.monotonic() - reading.stamp) * 1e9)
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        if reading.fresh is None:
            msg.name = self.joint_names
            msg.position = reading.positions.tolist()
            msg.velocity = reading.velocities.tolist()
            msg.effort = reading.efforts.tolist()
        else:
            idx = np.nonzero(reading.fresh_mask())[0]
            if not idx.size:
                return
            msg.name = [self.joint_names[i] for i in idx]
            msg.position = reading.positions[idx].tolist()
            msg.velocity = reading.velocities[idx].tolist()
            msg.effort = reading.efforts[idx].tolist()
        self._publish(self._state_pub, msg)

    def _log_events(self) -> None:
        for level, text in self.backend.take_events():
            if level >= DIAG_ERROR:
                self.get_logger().error(text)
            elif level == DIAG_WARN:
                self.get_logger().warn(text)
            else:
                self.get_logger().info(text)

    # -- services --

    def _on_set_attachment(self, req: SetAttachment.Request, res: SetAttachment.Response):
        backend = self.backend
        if backend is None:
            res.success, res.message = False, "the driver is not configured"
        else:
            res.success, res.message = backend.set_attachment(bool(req.engage))
        text = f"set_attachment engage={req.engage}: {res.message}"
        if res.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        self._poll_attached()
        return res

    def _poll_attached(self) -> None:
        """Publish ``attached`` when the backend's answer changes (None: cannot tell)."""
        backend = self.backend
        if backend is None:
            return
        try:
            value = backend.attached()
        except Exception as e:  # noqa: BLE001 - a poll must never stop the node
            self.get_logger().warn(f"attachment state: {e}", throttle_duration_sec=THROTTLE_S)
            return
        if value is None or value == self._attached:
            return
        self._attached = bool(value)
        self._publish(self._attached_pub, Bool(data=self._attached))
        self.get_logger().info(f"{self.snake}: attached = {self._attached}")

    def _on_rearm(self, req: Trigger.Request, res: Trigger.Response):
        if self.backend is None:
            res.success, res.message = False, "the driver is not configured"
        else:
            with self._io_lock:
                res.success, res.message = self.backend.rearm()
        text = f"rearm: {res.message}"
        if res.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        self._publish_diagnostics()
        return res

    # -- diagnostics --

    def _driver_status(self) -> DiagStatus:
        state = "active" if self.active else ("inactive" if self.backend is not None
                                              else "unconfigured")
        values = {"snake": self.snake, "backend": self.backend_name, "state": state}
        if self.last_error:
            level, msg = DIAG_ERROR, f"{state}: {self.last_error}"
        elif self.active:
            level, msg = DIAG_OK, "active"
        else:
            level, msg = DIAG_WARN, f"{state} (not driving the servos)"
        return DiagStatus(level, "driver", msg, f"{self.snake}", values)

    def _loop_level(self) -> int:
        return DIAG_WARN if self.active and (self.stats.missed_fraction() > MISSED_WARN
                                             or node_glue.REALTIME_DROPPED.is_set()) \
            else DIAG_OK

    def _loop_status(self) -> DiagStatus:
        hz, missed, busy = self.stats.window()
        values = {"loop_hz": f"{hz:.1f}", "ticks": self.stats.ticks,
                  "missed_ticks": self.stats.missed,
                  "missed_fraction": f"{missed:.4f}", "tick_max_ms": f"{1e3 * busy:.2f}",
                  "paced_by": "backend" if self.backend and self.backend.paced
                  else f"rate {self.rate:g} Hz"}
        if not self.active:
            return DiagStatus(DIAG_OK, "control loop", "stopped", self.snake, values)
        if missed > MISSED_WARN:
            return DiagStatus(DIAG_WARN, "control loop",
                              f"behind: {100 * missed:.1f} % of the ticks of the last "
                              f"{LOOP_WINDOW:g} s missed ({hz:.0f} Hz)", self.snake, values)
        if node_glue.REALTIME_DROPPED.is_set():
            return DiagStatus(DIAG_WARN, "control loop",
                              f"{hz:.0f} Hz, at the normal scheduler since its real-time "
                              "guard saw a core used up (see the log): other processes can "
                              "delay its ticks; restart the driver", self.snake, values)
        return DiagStatus(DIAG_OK, "control loop", f"{hz:.0f} Hz", self.snake, values)

    def _publish_diagnostics(self, only_if_changed: bool = False) -> None:
        """Every 1/diagnostics_rate s, and from each tick when a level has changed."""
        statuses = [self._driver_status()]
        backend = self.backend
        if backend is not None:
            try:
                statuses += backend.diagnostics()
            except Exception as e:  # noqa: BLE001 - diagnostics must never stop the node
                statuses.append(DiagStatus(DIAG_ERROR, "backend", f"diagnostics failed: {e}"))
        levels = (self._loop_level(),) + tuple((d.name, d.level) for d in statuses)
        with self._diag_lock:
            if only_if_changed and levels == self._diag_levels:
                return
            self._diag_levels = levels
        statuses.insert(1, self._loop_status())
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [diagnostic_status(self._diag_prefix, d) for d in statuses]
        self._publish(self._diag_pub, msg)

    def _publish(self, publisher, msg) -> None:
        try:
            publisher.publish(msg)
        except Exception:  # noqa: BLE001
            if self.context.ok():
                raise
            # SIGINT shut the context down while a tick was running: nothing to publish to

    def destroy_node(self) -> None:
        self._traj_thread.stop(timeout=5.0)  # before the node goes: they hold its handles
        self._attach_thread.stop(timeout=5.0)
        self._attach_node.destroy_node()
        super().destroy_node()


def _spin(node: DriverNode) -> None:
    """Configure and activate (``autostart``), then spin the node's executor (its
    lifecycle, parameters, rearm and diagnostics; the ticks and the trajectories have a
    thread each of their own)."""
    executor = SingleThreadedExecutor()
    try:
        if node.autostart:
            if node.trigger_configure() != SUCCESS:
                raise StartupError(node.last_error or "configure failed")
            if node.trigger_activate() != SUCCESS:
                raise StartupError(node.last_error or "activate failed")
            node_glue.freeze_heap()  # the backend's objects too
        executor.add_node(node)
        executor.spin()
    except KeyboardInterrupt:
        node_glue.after_sigint()  # before the executor's guard conditions go
        raise
    finally:
        executor.shutdown(timeout_sec=2.0)


def main(args=None) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL)
    # release: torque off (real servos) + close, also after SIGINT / errors
    return node_glue.main(DriverNode, args, name="driver", what="cannot run the driver",
                          errors=(StartupError, BackendError, ValueError, ParameterException),
                          spin=_spin, close=DriverNode.release)


if __name__ == "__main__":
    sys.exit(main())
