"""The driver node: one snake's servos behind trajectory_msgs/JointTrajectory.

A ROS 2 managed (lifecycle) node. It follows joint trajectories like ros2_control's
joint_trajectory_controller (:mod:`requbis_ros.core.trajectory`) and publishes the joints'
states; the servos are reached through a backend chosen by the ``backend`` parameter
(:mod:`requbis_ros.backends`): ``pybullet`` (the sim node's world) or ``dynamixel`` (the
real robot's Protocol 1.0 bus, :mod:`requbis_ros.backends.dynamixel`).

Lifecycle (``ros2 lifecycle set /<snake>/driver configure|activate|deactivate|cleanup|
shutdown``):

- configure: make and open the backend (pybullet: connect to the sim; dynamixel: open the
  port, ping and verify every servo, check / set return delay and status return level).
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
  tick (sim time under ``use_sim_time``), or with the dynamixel backend the time of the
  bus reads (the middle of the read phase) on the node clock.
- ``set_attachment`` (requbis_msgs/srv/SetAttachment): deploy / retract the attachment
  rack through the backend (dynamixel: the board on ``attachment_port``; pybullet: the
  simulated rack, which refuses to deploy unless the other snake is aligned and answers
  when the sim has made or removed the joint, see :mod:`requbis_sim.attachment_sim`).
- ``attached`` (out, std_msgs/Bool, latched: transient local, depth 1): whether the snake
  is joined to the other (pybullet: the joint exists in the world, so both snakes' drivers
  say so whoever deployed; dynamixel: the board's last known rack state, deployed = true).
  Published when it changes: after ``set_attachment`` and from a 2 Hz poll of the backend
  (steady clock); nothing while the backend cannot tell.
- ``rearm`` (std_srvs/srv/Trigger): write the torque limit back to servos that shut
  themselves down (overload / overheat), holding their present position.
- ``/diagnostics`` (out, diagnostic_msgs/DiagnosticArray): the driver's state and the
  backend's statuses (dynamixel: the bus and each servo: voltage, temperature, load,
  error bits, communication errors), every 1/``diagnostics_rate`` s and at once when a
  level changes.

Namespace: ``ros2 run requbis_ros driver --ros-args -p snake:=snake_a`` (root namespace)
and ``... -r __ns:=/snake_a`` both give ``/snake_a/joint_trajectory`` etc.: in the root
namespace the topics and services get the prefix ``<snake>/``.

Parameters: ``snake`` (snake_a), ``backend`` (pybullet), ``rate`` (100 Hz control ticks on
the node clock), ``autostart`` (true), ``diagnostics_rate`` (10 Hz); pybullet:
``shm_key`` (12347), ``connect_timeout`` (10 s); dynamixel: ``port`` (/dev/ttyUSB0),
``baud_rate`` (1000000), ``servos`` (servo table file, "" = config/servos.yaml),
``latency_timer`` (16 ms: the USB adapter latency the timeouts assume, as the SDK's
LATENCY_TIMER; 1 with the FTDI udev rule), ``return_delay_time`` (0, 2 us units),
``status_return_level`` (2), ``set_servo_settings`` (true: write those two when they
differ), ``ping_retries`` (3), ``read_retries`` (1), ``drop_after`` (3 cycles),
``reprobe_period`` (1 s), ``reconnect_max_backoff`` (2 s), ``busy_wait`` (0 = wait in
select only; N = poll the port from N us before a reply is due: a few % more loop rate on
a machine with a spare core, less on a loaded one), ``attachment_port`` ("" = no board),
``attachment_timeout`` (10 s; also pybullet's: wall s for the joint to form or go); and the
standard ``use_sim_time``.

Every tick: read the backend, publish the joint states, sample the trajectory, write the
setpoint. A sampled setpoint outside the joint limits (possible only through cubic Hermite
overshoot between valid points) is refused: the trajectory is dropped and the last
setpoint held. When servos come back (re-probed, re-armed, port reconnected) the running
trajectory is dropped and the present positions held. Backend errors are logged
(throttled) and the node keeps running.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.clock import Clock, ClockType
from rclpy.logging import get_logger
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from requbis_msgs.srv import SetAttachment
from requbis_ros.backends import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    BackendError,
    DiagStatus,
    ServoBackend,
    make_backend,
)
from requbis_ros.core import model
from requbis_ros.nodes import as_number
from requbis_ros.core.trajectory import TrajectoryError, TrajectoryFollower, parse_trajectory

THROTTLE_S = 2.0  # s between repeats of the same backend error in the log
ATTACHED_POLL_S = 0.5  # s (steady clock) between looks at the backend's attachment state
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE

# name -> (default, description, number): the dynamixel backend's parameters
DYNAMIXEL_PARAMETERS = {
    "port": ("/dev/ttyUSB0", "dynamixel: serial port of the bus adapter", False),
    "baud_rate": (1_000_000, "dynamixel: bus rate in bps", False),
    "servos": ("", "dynamixel: servo table YAML ('' = config/servos.yaml)", False),
    "latency_timer": (16.0, "dynamixel: USB latency (ms) the timeouts assume", True),
    "return_delay_time": (0, "dynamixel: wanted return delay (2 us units)", False),
    "status_return_level": (2, "dynamixel: wanted status return level (1 or 2)", False),
    "set_servo_settings": (True, "dynamixel: write those two when they differ", False),
    "ping_retries": (3, "dynamixel: PINGs per servo at configure", False),
    "read_retries": (1, "dynamixel: re-reads of a damaged reply per cycle", False),
    "drop_after": (3, "dynamixel: missed cycles before a servo is dropped", False),
    "reprobe_period": (1.0, "dynamixel: s between PINGs of a dropped servo", True),
    "reconnect_max_backoff": (2.0, "dynamixel: longest wait between reconnects (s)", True),
    "busy_wait": (0.0, "dynamixel: us of polling before a reply is due (0 = off)", True),
    "attachment_port": ("", "dynamixel: attachment board port ('' = none)", False),
    "attachment_timeout": (10.0, "s for a rack motion (pybullet: wall s for the joint)", True),
}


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


def trajectory_arrays(msg: JointTrajectory):
    """(joint_names, times, positions, velocities) of a message, as plain lists."""
    times = [pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9 for pt in msg.points]
    positions = [list(pt.positions) for pt in msg.points]
    velocities = [list(pt.velocities) for pt in msg.points]
    return list(msg.joint_names), times, positions, velocities


def diagnostic_status(prefix: str, d: DiagStatus) -> DiagnosticStatus:
    return DiagnosticStatus(
        level=bytes([d.level]), name=f"{prefix}{d.name}", message=d.message,
        hardware_id=d.hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in d.values.items()])


class DriverNode(LifecycleNode):
    def __init__(self, backend: ServoBackend | None = None, **kwargs):
        """``backend``: use this one instead of making it from the parameters (tests)."""
        super().__init__("driver", **kwargs)

        def declare(name, default, text, number=False):
            # number: accept ints for floats (`-p rate:=50`) and check the type here
            desc = ParameterDescriptor(description=text, dynamic_typing=number)
            value = self.declare_parameter(name, default, desc).value
            return as_number(name, value) if number else value

        self.snake = str(declare("snake", "snake_a", "URDF prefix of the snake"))
        self.backend_name = str(declare("backend", "pybullet",
                                        "servo backend: pybullet, dynamixel"))
        self.rate = declare("rate", 100.0, "control ticks per second (node clock)", True)
        self.autostart = bool(declare("autostart", True, "configure and activate at start"))
        diag_rate = declare("diagnostics_rate", 10.0, "/diagnostics messages per second", True)
        self._options = {
            "snake": self.snake,
            "shm_key": int(declare("shm_key", 12347, "pybullet: the sim's shared-memory key")),
            "connect_timeout": declare("connect_timeout", 10.0,
                                       "s to wait for the backend to open", True),
        }
        for name, (default, text, number) in DYNAMIXEL_PARAMETERS.items():
            self._options[name] = declare(name, default, text, number)
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if not (diag_rate > 0 and math.isfinite(diag_rate)):
            raise ValueError(f"diagnostics_rate must be > 0, got {diag_rate}")

        self.joint_names = model.joint_names(self.snake)
        self.lower, self.upper = model.joint_limits()
        self._given_backend = backend
        self.backend: ServoBackend | None = None
        self.active = False
        self.last_error = ""
        self._timer = None
        self._setpoint: np.ndarray | None = None
        self._written: np.ndarray | None = None
        self.follower: TrajectoryFollower | None = None
        self._diag_levels: tuple = ()
        self._diag_prefix = f"{self.get_fully_qualified_name()}: "
        self._use_sim_time = bool(self.get_parameter("use_sim_time").value)

        prefix, warning = topic_prefix(self.get_namespace(), self.snake)
        if warning:
            self.get_logger().warn(warning)
        self._state_pub = self.create_publisher(JointState, f"{prefix}joint_states", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._traj_sub = self.create_subscription(
            JointTrajectory, f"{prefix}joint_trajectory", self._on_trajectory, 10)
        # the attachment's motion takes up to seconds: its own group, off the control ticks
        self._attach_group = MutuallyExclusiveCallbackGroup()
        self._attach_srv = self.create_service(
            SetAttachment, f"{prefix}set_attachment", self._on_set_attachment,
            callback_group=self._attach_group)
        self._attached_pub = self.create_publisher(Bool, f"{prefix}attached", LATCHED)
        self._attached: bool | None = None  # last published
        self._attached_timer = self.create_timer(
            ATTACHED_POLL_S, self._poll_attached, callback_group=self._attach_group,
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._rearm_srv = self.create_service(Trigger, f"{prefix}rearm", self._on_rearm)
        self._diag_timer = self.create_timer(1.0 / diag_rate, self._publish_diagnostics)

    # -- lifecycle transitions --

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.backend = self._given_backend or make_backend(
                self.backend_name, self.joint_names, model.joint_limits()[0],
                model.joint_limits()[1], **self._options)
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
            self.backend.torque(True)  # holds the present positions
            present = self.backend.read().positions
        except BackendError as e:
            self._torque_off()
            return self._fail("activate", e, close=False)
        self._setpoint = np.clip(present, self.lower, self.upper)
        self._written = None
        self.follower = TrajectoryFollower(self._setpoint)  # holds the present positions
        self.active = True
        self._timer = self.create_timer(1.0 / self.rate, self._tick)
        self.get_logger().info(
            f"{self.snake}: backend {self.backend_name}, {self.rate:g} Hz, topics "
            f"{self._traj_sub.topic_name} -> {self._state_pub.topic_name}; holding "
            f"{np.round(self._setpoint, 3).tolist()}")
        self._publish_diagnostics()
        return SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_ticks()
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

    def _stop_ticks(self) -> None:
        self.active = False
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def _torque_off(self) -> None:
        if self.backend is None:
            return
        try:
            self.backend.torque(False)
        except BackendError as e:
            self.get_logger().warn(f"torque off failed: {e}")

    def _close(self) -> None:
        if self.backend is not None:
            self.backend.close()
            self.backend = None

    def release(self) -> None:
        """Stop, torque off if the backend wants it at exit (real servos), close; idempotent."""
        self._stop_ticks()
        if self.backend is None:
            return
        if self.backend.torque_off_at_exit:
            self._torque_off()
        self._close()

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # -- callbacks --

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if not self.active:
            self.get_logger().error("trajectory refused: the driver is not active (lifecycle "
                                    "state: activate it first)")
            return
        stamp = msg.header.stamp
        start = self._now() if (stamp.sec == 0 and stamp.nanosec == 0) else (
            stamp.sec + stamp.nanosec * 1e-9)
        names, times, positions, velocities = trajectory_arrays(msg)
        try:
            traj = parse_trajectory(self.joint_names, self.lower, self.upper, names, times,
                                    positions, velocities, start)
        except TrajectoryError as e:
            self.get_logger().error(f"trajectory refused: {e}")
            return
        self.follower.set(traj)
        self.get_logger().debug(
            f"trajectory accepted: {len(times)} points for {names}, start {start:.3f} s")

    def _tick(self) -> None:
        if not self.active or self.backend is None:
            return
        now = self.get_clock().now()
        reading = None
        try:
            reading = self.backend.read()
        except BackendError as e:
            self._log_events()
            self.get_logger().error(f"read failed: {e}", throttle_duration_sec=THROTTLE_S)
        else:
            fresh = reading.fresh_mask()
            if fresh.any():
                idx = np.nonzero(fresh)[0]
                msg = JointState()
                stamp = now
                if not self._use_sim_time:
                    age = max(0.0, time.monotonic() - reading.stamp)
                    stamp = now - Duration(nanoseconds=int(age * 1e9))
                msg.header.stamp = stamp.to_msg()
                msg.name = [self.joint_names[i] for i in idx]
                msg.position = reading.positions[idx].tolist()
                msg.velocity = reading.velocities[idx].tolist()
                msg.effort = reading.efforts[idx].tolist()
                self._publish(self._state_pub, msg)
            self._log_events()
            resync = self.backend.take_resync()
            if resync is not None and np.any(resync):
                held = self._setpoint.copy()
                held[resync] = np.clip(reading.positions[resync], self.lower[resync],
                                       self.upper[resync])
                self.follower.hold(held)
                self._setpoint = held
                self._written = None
                names = [self.joint_names[i] for i in np.nonzero(resync)[0]]
                self.get_logger().warn(f"servos of {names} are back: trajectory cancelled, "
                                       "holding the present positions")

        setpoint = self.follower.sample(now.nanoseconds * 1e-9)
        bad = ~np.isfinite(setpoint) | (setpoint < self.lower) | (setpoint > self.upper)
        if np.any(bad):
            i = int(np.nonzero(bad)[0][0])
            self.get_logger().error(
                f"trajectory dropped: its setpoint {self.joint_names[i]} = {setpoint[i]:.4f} "
                f"rad leaves the limits [{self.lower[i]:.4f}, {self.upper[i]:.4f}] (Hermite "
                "overshoot between points); holding the last setpoint")
            self.follower.hold(self._setpoint)
            setpoint = self._setpoint
        self._setpoint = setpoint
        if self._written is not None and np.array_equal(setpoint, self._written):
            pass  # the servos hold their goals; nothing new to send
        else:
            try:
                self.backend.write(setpoint)
            except BackendError as e:
                self.get_logger().error(f"write failed: {e}", throttle_duration_sec=THROTTLE_S)
            else:
                self._written = setpoint.copy()
        self._publish_diagnostics(only_if_changed=True)

    def _log_events(self) -> None:
        for level, text in self.backend.take_events():
            if level >= DIAG_ERROR:
                self.get_logger().error(text)
            elif level == DIAG_WARN:
                self.get_logger().warn(text)
            else:
                self.get_logger().info(text)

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
        values = {"snake": self.snake, "backend": self.backend_name, "state": state,
                  "rate_hz": self.rate}
        if self.last_error:
            level, msg = DIAG_ERROR, f"{state}: {self.last_error}"
        elif self.active:
            level, msg = DIAG_OK, "active"
        else:
            level, msg = DIAG_WARN, f"{state} (not driving the servos)"
        return DiagStatus(level, "driver", msg, f"{self.snake}", values)

    def _publish_diagnostics(self, only_if_changed: bool = False) -> None:
        statuses = [self._driver_status()]
        backend = self.backend
        if backend is not None:
            try:
                statuses += backend.diagnostics()
            except Exception as e:  # noqa: BLE001 - diagnostics must never stop the node
                statuses.append(DiagStatus(DIAG_ERROR, "backend", f"diagnostics failed: {e}"))
        levels = tuple((d.name, d.level) for d in statuses)
        if only_if_changed and levels == self._diag_levels:
            return
        self._diag_levels = levels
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


def main(args=None) -> int:
    rclpy.init(args=args)
    node = None
    rc = 0
    executor = None
    try:
        node = DriverNode()
        # set_attachment blocks for the rack's motion (up to seconds; in the sim until the
        # world has made the joint): a second thread keeps the control ticks going
        # meanwhile (its own callback group). Both backends' calls are thread-safe.
        executor = MultiThreadedExecutor(num_threads=2)
        if node.autostart:
            if node.trigger_configure() != SUCCESS:
                raise StartupError(node.last_error or "configure failed")
            if node.trigger_activate() != SUCCESS:
                raise StartupError(node.last_error or "activate failed")
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (StartupError, BackendError, ValueError, ParameterException) as e:
        get_logger("driver").fatal(f"cannot run the driver: {e}")
        rc = 1
    except Exception:
        if rclpy.ok():
            raise
        # else: SIGINT/SIGTERM shut the context down in the middle of spinning
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
            # rclpy 7 (Jazzy) does not wait there for callbacks already handed to the
            # MultiThreadedExecutor's thread pool: let them finish before the node goes, or
            # they fail on destroyed handles ("exception was never retrieved" at exit)
            pool = getattr(executor, "_executor", None)
            if pool is not None:
                pool.shutdown(wait=True)
        if node is not None:
            node.release()  # torque off (real servos) + close, also after SIGINT / errors
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - best effort at exit
                pass
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
