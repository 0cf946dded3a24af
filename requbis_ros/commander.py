"""Scripting the robot from Python: start or join a suite and drive it, as one object.

    from requbis_ros.commander import Commander

    with Commander.start(real_time_factor=0) as robot:     # bringup in sim, own ROS domain
        robot.set_gait("snake_a", "linear_progression")
        robot.wait_sim(5.0)
        print(robot.ground_truth("snake_a").position)

In the way nav2_simple_commander's BasicNavigator is one API over the nav2 servers, the
:class:`Commander` is one over the suite's services and topics (README, "Nodes"):
``/set_mode`` and ``/mode_state``, ``/set_gait`` (with its ``start`` time),
``/<agent>/cmd_vel`` with ``/<agent>/drive_status``, ``/<agent>/cmd_vel_limited`` and
``/<agent>/odom``, ``/<snake>/joint_states``, ``/<snake>/stability`` and
``/quadruped/stability``, ``/<snake>/ground_truth``, ``/clock`` and ``/sim/align_snakes``.

- :meth:`Commander.start` starts ``bringup`` (:func:`bringup_command`: sim by default, with
  bringup's options) as a subprocess on a ROS domain of its own (:class:`Suite`) and waits
  until it is up; :meth:`Commander.join` joins a suite running on the current domain;
  ``Commander(process)`` is the client of any bringup process (a test's, with its log).
- Requests answer a :class:`Result` (success, reason: the node's own words). Exceptions
  only for a stack that is gone (:class:`StackError`: the bringup exited, or a service
  that has no server) and for waits that time out (``TimeoutError``); every wait has a
  timeout and polls the executor, none sleeps a fixed time.
- Cheap for the stack's CPU: every topic is read when asked (``requbis_ros.waiting.
  LatestMessage`` in a ``ManualCallbackGroup``: the newest message is taken then, no
  executor wakes up for the ones in between), and a topic is subscribed to only from the
  first time it is asked for; only service answers go through the executor. A first read
  of a topic may so be None: wait for it (``robot.spin_until(lambda:
  robot.joint_states("snake_a"), 10, "joint states")``). The node has no ``use_sim_time``:
  sim time is ``/clock``'s newest message (:meth:`Commander.sim_time`).
- ``with`` closes it: the node, and the suite if this commander started it (SIGINT to
  bringup's process group, SIGKILL if it does not stop).
"""

from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.exceptions import InvalidTopicNameException
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from requbis_msgs.msg import ModeState
from requbis_msgs.msg import Stability as StabilityMsg
from requbis_msgs.srv import SetGait, SetMode
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from requbis_ros.core.echo import show
from requbis_ros.core.urdf import SNAKES
from requbis_ros.gait_node import STOP_WORDS
from requbis_ros.node_glue import LATCHED, LATEST
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

# Commander.start's own ROS domain is one of these (215..232: out of the 0..101 users pick
# and of the domains whose DDS ports fall into Linux's ephemeral range, 210..214)
OWN_DOMAINS = range(215, 233)
MAX_DOMAIN = 232  # the highest ROS domain id whose DDS ports exist on Linux
MODE_GONE = 5.0  # wall s without /mode_state (published every second) in set_mode: gone
WALL_PER_SIM = 20.0  # wall s a sim s may take at most by default (a real-time factor 0.05)
STALL = 60.0  # wall s without /clock moving before a wait on sim time gives up
CALL_TIMEOUT = 30.0  # wall s for a service to be there and to answer
DIAG_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)  # every node's
# every /mode_state message in order (a transition's start is seen, however short it is)
MODE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class StackError(RuntimeError):
    """The stack is gone: its bringup exited, or a service has no server."""


class Refused(RuntimeError):
    """A request the stack refused (:meth:`Result.check`)."""


@dataclass(frozen=True)
class Result:
    """A request's outcome; ``reason`` is the node's answer or the transition's result."""

    success: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.success

    def check(self, what: str = "request") -> Result:
        """This result if it succeeded, else :class:`Refused` ("<what> refused: reason")."""
        if not self.success:
            reason = self.reason
            raise Refused(f"{what}: {reason}" if reason.startswith("refused") else
                          f"{what} refused: {reason}")
        return self


@dataclass(frozen=True)
class Pose:
    stamp: float  # sim s
    position: np.ndarray  # x, y, z (m, world)
    orientation: np.ndarray  # quaternion x, y, z, w

    @property
    def yaw(self) -> float:
        """The heading of the link's x axis projected on the ground (rad)."""
        x, y, z, w = self.orientation
        return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))

    @classmethod
    def of(cls, msg: PoseStamped) -> Pose:
        p, q = msg.pose.position, msg.pose.orientation
        return cls(_seconds(msg.header.stamp), np.array([p.x, p.y, p.z]),
                   np.array([q.x, q.y, q.z, q.w]))


@dataclass(frozen=True)
class Joints:
    stamp: float  # s, the node's clock
    positions: dict[str, float]  # rad, by joint name


@dataclass(frozen=True)
class Stability:
    stamp: float  # s, of the joint states used
    stance: str  # "" when no stance fits
    margin: float  # m, NaN when no stance fits
    com: np.ndarray  # m, support frame


def busy(state: ModeState) -> bool:
    """A transition runs in this /mode_state."""
    return bool(state.transition) or "transition" in state.modes


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _ignore(msg) -> None:
    """The callback of a subscription whose messages LatestMessage takes."""


# --- the suite's process ------------------------------------------------------------------


def bringup_command(*, real_time_factor: float | None = None, lockstep: bool = True,
                    gait: bool = True, sim_params: dict | None = None,
                    record: str | os.PathLike | bool | None = None,
                    args: tuple | list = ()) -> list[str]:
    """The bringup command line: the installed executable (as ``ros2 run`` runs it), else
    ``python -m requbis_ros.bringup``; ``real_time_factor`` None leaves the sim's own,
    ``sim_params`` adds ``--sim-param NAME:=VALUE``, ``record`` True records into the
    default directory, a path there; ``args`` are more of bringup's options (``--real``,
    ``--port ...``)."""
    from requbis_ros.bringup import executable, installed_dirs

    cmd = executable("bringup", "requbis_ros.bringup", installed_dirs()[0]) + list(args)
    if real_time_factor is not None:
        cmd += ["--real-time-factor", str(real_time_factor)]
    if not lockstep:
        cmd.append("--no-lockstep")
    if not gait:
        cmd.append("--no-gait")
    for name, value in (sim_params or {}).items():
        cmd += ["--sim-param", f"{name}:={value}"]
    if record:
        cmd += ["--record"] + ([] if record is True else [str(record)])
    return cmd


def suite_env(domain: int, base: dict | None = None) -> dict:
    """``base`` (default: this environment) on ROS domain ``domain`` (localhost only unless
    set), as bringup gives it to its children (requbis_ros.bringup.child_env: an
    installed requbis_ros first, this source tree after it)."""
    from requbis_ros.bringup import child_env

    env = child_env(base)
    env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def stop_group(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """SIGINT to a process's group (a process started with ``start_new_session``),
    SIGKILL after ``timeout`` s; its exit status."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait()
    return proc.returncode


class Suite:
    """bringup (:func:`bringup_command`'s options) in a session of its own on ROS domain
    ``domain`` (default: one of OWN_DOMAINS); ``quiet`` drops its stdout."""

    def __init__(self, *, domain: int | None = None, quiet: bool = False, **options):
        self.domain = random.choice(OWN_DOMAINS) if domain is None else int(domain)
        self.env = suite_env(self.domain)
        self.proc = subprocess.Popen(bringup_command(**options), env=self.env,
                                     start_new_session=True,
                                     stdout=subprocess.DEVNULL if quiet else None)

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def alive(self) -> bool:
        return self.returncode is None

    def stop(self, timeout: float = 30.0) -> int:
        return stop_group(self.proc, timeout)


# --- the client ---------------------------------------------------------------------------


class Commander:
    """A ROS client of a suite: an rclpy context, node and executor of its own on the
    suite's domain. ``suite``: the bringup process (anything with ``alive()`` and
    ``env``, e.g. a :class:`Suite`; its death ends every wait with :class:`StackError`),
    or None to join whatever runs on ``domain`` (default: ``ROS_DOMAIN_ID``)."""

    def __init__(self, suite=None, *, name: str = "commander", domain: int | None = None,
                 own: bool = False):
        if domain is None:
            env = suite.env if suite is not None else os.environ
            domain = int(env.get("ROS_DOMAIN_ID", "0"))
        if not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN:
            raise ValueError(f"ROS domain must be an integer in 0..{MAX_DOMAIN}, got {domain!r}")
        self.suite, self.domain, self._own = suite, domain, own
        self._closed = False
        self._mode_heard = None  # wall s of the newest /mode_state taken
        self.call_timeout = CALL_TIMEOUT
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._manual = ManualCallbackGroup()
        self._topics: dict[str, LatestMessage] = {}
        self._heard: dict[str, bool] = {}  # snake: the mode manager has heard its driver
        self._clients: dict[str, Any] = {}
        self._publishers: dict[str, Any] = {}
        self._mode_busy = False  # a /mode_state with a transition came since it was reset

    # -- starting, joining, closing --

    @classmethod
    def start(cls, *, timeout: float = 120.0, name: str = "commander", **options) -> Commander:
        """Start a suite (:class:`Suite`: ``domain``, ``quiet`` and :func:`bringup_command`'s
        options) and wait until it is up (:meth:`wait_ready`); closing it stops the suite."""
        suite = Suite(**options)
        try:
            robot = cls(suite, name=name, own=True)
        except BaseException:
            suite.stop()
            raise
        args = list(options.get("args", ()))
        real = "--real" in args  # the mode manager runs when both snakes have a port
        return robot._ready(timeout, sim=not real, gait=options.get("gait", True),
                            modes=not real or args.count("--port") > 1)

    @classmethod
    def join(cls, *, domain: int | None = None, timeout: float = 60.0, sim: bool = True,
             gait: bool = True, modes: bool = True, drivers: bool = True,
             name: str = "commander") -> Commander:
        """Join the suite running on ``domain`` (default: ``ROS_DOMAIN_ID``) once it is up
        (:meth:`wait_ready`'s ``sim``, ``gait``, ``modes`` and ``drivers``)."""
        return cls(name=name, domain=domain)._ready(timeout, sim=sim, gait=gait, modes=modes,
                                                    drivers=drivers)

    def _ready(self, timeout: float, **needs) -> Commander:
        """This commander once :meth:`wait_ready`; closed if the suite does not come up."""
        try:
            self.wait_ready(timeout, **needs)
        except BaseException:
            self.close()
            raise
        return self

    def wait_ready(self, timeout: float = 90.0, *, sim: bool = True, gait: bool = True,
                   modes: bool = True, drivers: bool = True) -> None:
        """Until the suite answers: ``sim``: /clock and both snakes' ground truth; ``gait``:
        /set_gait; ``modes``: /set_mode and a /mode_state, and with ``drivers`` the mode
        manager hearing every driver (:meth:`drivers_heard`; False for drivers that are
        not activated yet). The timeout names what is still missing."""
        needs: list[tuple[str, Callable[[], Any]]] = []
        if sim:
            needs.append(("/clock", self.sim_time))
            needs += [(f"/{s}/ground_truth", lambda s=s: self.ground_truth(s)) for s in SNAKES]
        if gait:
            needs.append(("/set_gait", self._client(SetGait, "/set_gait").service_is_ready))
        if modes:
            needs.append(("/set_mode", self._client(SetMode, "/set_mode").service_is_ready))
            needs.append(("/mode_state", self.mode_state))
            if drivers:
                needs.append(("the mode manager hearing every driver", self.drivers_heard))
        missing = [what for what, _ in needs]

        def ready() -> bool:
            missing[:] = [what for what, up in needs if not up()]
            return not missing

        try:
            self.spin_until(ready, timeout, f"the suite on ROS domain {self.domain}")
        except TimeoutError:
            raise TimeoutError(f"the suite on ROS domain {self.domain} is not up after "
                               f"{timeout:g} s: still no {', '.join(missing)}") from None

    def close(self) -> None:
        """Destroy the node (and stop the suite when :meth:`start` started it)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.executor.shutdown()
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
        finally:
            if self._own:
                self.suite.stop()

    def __enter__(self) -> Commander:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- waiting --

    def check_alive(self, what: str = "") -> None:
        """StackError if the suite this commander watches has exited, or this commander
        is closed."""
        if self._closed:
            raise StackError("this commander is closed")
        if self.suite is not None and not self.suite.alive():
            from requbis_ros.bringup import describe

            code = self.suite.returncode
            text = f"the stack exited ({describe(code) if code is not None else 'gone'})"
            detail = getattr(self.suite, "describe", None)
            raise StackError(text + (f" while waiting for {what}" if what else "")
                             + (detail() if detail else ""))

    def spin_until(self, cond: Callable[[], Any], timeout: float, what: str = "condition",
                   period: float = 0.02, every: Callable[[], Any] | None = None,
                   stall: float | None = None) -> Any:
        """Spin the executor until ``cond()`` is truthy (returned); ``every()`` runs before
        each look. TimeoutError after ``timeout`` wall s, or after ``stall`` wall s of
        /clock standing still; StackError when the suite exits."""
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout >= 0):
            raise ValueError(f"timeout must be a finite number of s >= 0, got {timeout!r}")
        self.check_alive(what)
        deadline = time.monotonic() + timeout
        last_sim, last_move = self.sim_time(), time.monotonic()
        while True:
            self._take_mode()
            if every is not None:
                every()
            value = cond()
            if value:
                return value
            self.check_alive(what)
            now = time.monotonic()
            if stall is not None:
                sim = self.sim_time()
                if sim != last_sim:
                    last_sim, last_move = sim, now
                elif sim is not None and now - last_move > stall:
                    raise TimeoutError(f"sim time stood still for {stall:.0f} s waiting for "
                                       f"{what}")
            if now > deadline:
                raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
            self.executor.spin_once(timeout_sec=period)

    def wait_sim(self, seconds: float, timeout: float | None = None,
                 every: Callable[[], Any] | None = None) -> float:
        """Until ``seconds`` of sim time have passed (default timeout: WALL_PER_SIM wall s
        per sim s, plus a minute); the sim time then."""
        t0 = self.spin_until(self.sim_time, self.call_timeout, "/clock")
        timeout = 60 + WALL_PER_SIM * seconds if timeout is None else timeout
        return self.spin_until(lambda: (t := self.sim_time()) >= t0 + seconds and t, timeout,
                               f"{seconds:g} s of sim time", period=0.05, every=every,
                               stall=STALL)

    # -- topics, read when asked --

    def latest(self, topic: str, msg_type, qos: QoSProfile = LATEST):
        """The newest message on ``topic`` (subscribed from the first call: that call
        gives None unless the topic is latched; wait with :meth:`spin_until`), or None."""
        self.check_alive()
        reader = self._topics.get(topic)
        if reader is None:
            reader = self._topics[topic] = LatestMessage(self._subscribe(
                msg_type, topic, _ignore, qos))
        return reader.take()

    def _subscribe(self, msg_type, topic: str, callback, qos):
        try:
            return self.node.create_subscription(msg_type, topic, callback, qos,
                                                 callback_group=self._manual)
        except InvalidTopicNameException:
            raise ValueError(f"not a topic name: {show(topic)}") from None

    def sim_time(self) -> float | None:
        msg = self.latest("/clock", Clock)
        return None if msg is None else _seconds(msg.clock)

    def ground_truth(self, snake: str) -> Pose | None:
        """The sim's pose of the snake's centre link."""
        msg = self.latest(f"/{snake}/ground_truth", PoseStamped)
        return None if msg is None else Pose.of(msg)

    def joint_states(self, snake: str) -> Joints | None:
        msg = self.latest(f"/{snake}/joint_states", JointState)
        if msg is None:
            return None
        return Joints(_seconds(msg.header.stamp), dict(zip(msg.name, msg.position)))

    def stability(self, agent: str) -> Stability | None:
        """The model's static stability of a snake or of the ``quadruped`` (mode manager)."""
        msg = self.latest(f"/{agent}/stability", StabilityMsg)
        if msg is None:
            return None
        return Stability(_seconds(msg.header.stamp), msg.stance, msg.margin,
                         np.array([msg.com.x, msg.com.y, msg.com.z]))

    def odom(self, agent: str) -> np.ndarray | None:
        """The gait node's odometry of an agent: x, y (m, frame odom), yaw (rad)."""
        msg = self.latest(f"/{agent}/odom", Odometry)
        if msg is None:
            return None
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        return np.array([p.x, p.y, 2 * math.atan2(o.z, o.w)])

    def drive_status(self, agent: str) -> str | None:
        msg = self.latest(f"/{agent}/drive_status", String, LATCHED)
        return None if msg is None else msg.data

    def cmd_vel_limited(self, agent: str) -> tuple[float, float, float] | None:
        """What the gait carries out (vx, vy, wz) after saturation."""
        msg = self.latest(f"/{agent}/cmd_vel_limited", Twist, LATCHED)
        return None if msg is None else (msg.linear.x, msg.linear.y, msg.angular.z)

    # -- modes --

    def _take_mode(self) -> ModeState | None:
        reader = self._topics.get("/mode_state")
        return None if reader is None else reader.take()

    def _on_mode(self, msg: ModeState) -> None:  # each message, in order
        self._mode_heard = time.monotonic()
        if busy(msg):
            self._mode_busy = True

    def drivers_heard(self) -> bool:
        """Whether the mode manager's newest /diagnostics say it has heard every snake's
        driver (it refuses a transition of a snake it never heard from)."""
        self.check_alive()
        if "/diagnostics" not in self._topics:
            self._topics["/diagnostics"] = LatestMessage(self._subscribe(
                DiagnosticArray, "/diagnostics", self._on_diagnostics, DIAG_QOS))
        self._topics["/diagnostics"].take()
        return all(self._heard.get(s) for s in SNAKES)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:  # each message, in order
        for st in msg.status:
            who, _, snake = st.name.partition(": ")
            if who == "mode_manager" and snake in SNAKES:
                self._heard[snake] = any(kv.key == "driver_heard" and kv.value == "yes"
                                         for kv in st.values)

    def mode_state(self) -> ModeState | None:
        """The newest /mode_state (subscribed from the first call)."""
        self.check_alive()
        if "/mode_state" not in self._topics:
            self._topics["/mode_state"] = LatestMessage(self._subscribe(
                ModeState, "/mode_state", self._on_mode, MODE_QOS))
        return self._take_mode()

    def modes(self) -> dict[str, str]:
        """{snake: mode} of the newest /mode_state ({} before one came)."""
        msg = self.mode_state()
        return dict(zip(msg.snakes, msg.modes)) if msg else {}

    def set_mode(self, mode: str, snakes=(), timeout: float = 60 + 60 * WALL_PER_SIM
                 ) -> Result:
        """``/set_mode`` and, when accepted, wait for the transition to end: success when
        the snakes (all when none are named) are in ``mode``; the reason is the node's
        refusal, or the transition's ``last_result``. StackError when the mode manager
        stops publishing /mode_state (every second) for MODE_GONE s meanwhile."""
        snakes = [snakes] if isinstance(snakes, str) else list(snakes)
        self.mode_state()
        self._mode_busy = False
        r = self._call(SetMode, "/set_mode", SetMode.Request(mode=mode, snakes=snakes),
                       f"/set_mode {mode}")
        if not r.accepted or r.message.startswith("already"):
            return Result(bool(r.accepted), r.message)
        heard = time.monotonic()

        def ended() -> ModeState | None:  # a transition was seen, and none runs now
            m = self.mode_state()
            last = max(heard, self._mode_heard or heard)
            if time.monotonic() - last > MODE_GONE:
                raise StackError(f"the mode manager is gone: no /mode_state for "
                                 f"{MODE_GONE:g} s during the transition to {mode}")
            return m if self._mode_busy and not busy(m) else None

        state = self.spin_until(ended, timeout, f"the transition to {mode}", stall=STALL)
        now = dict(zip(state.snakes, state.modes))
        return Result(all(now.get(s) == mode for s in (snakes or state.snakes)),
                      state.last_result)

    # -- gaits, driving, the sim --

    def set_gait(self, snake: str, gait: str, speed: float = 1.0, start: float = 0.0) -> Result:
        """``/set_gait``: start, change or stop (``gait="stop"``) a snake's gait; ``start``:
        the sim time to start at (0: at once). A gait accepted to start at once is waited
        for until the gait node says it plays it (latched ``/<snake>/gait``): a start the
        node holds back for its first /clock or joint states has not happened yet, and a
        script that then waits on sim time would wait beside a snake at rest. TimeoutError
        when it does not start within ``call_timeout`` (the start then cancelled)."""
        if not (isinstance(start, (int, float)) and math.isfinite(start)
                and 0 <= start < 2**31):
            raise ValueError(f"start must be a sim time in s in [0, 2^31), got {start!r}")
        req = SetGait.Request(snake=snake, gait=gait, speed=float(speed))
        req.start.sec, req.start.nanosec = divmod(round(start * 1e9), 1_000_000_000)
        r = self._call(SetGait, "/set_gait", req, f"/set_gait {snake} {gait}")
        if r.success and not start and gait not in STOP_WORDS:
            def plays() -> bool:
                msg = self.latest(f"/{snake}/gait", String, LATCHED)
                return msg is not None and msg.data == gait
            try:
                self.spin_until(plays, self.call_timeout, f"{snake} to start {gait}",
                                stall=STALL)
            except TimeoutError as e:  # not left to start later, behind the caller's back
                stop = self._call(SetGait, "/set_gait", SetGait.Request(
                    snake=snake, gait="stop", speed=1.0), f"/set_gait {snake} stop")
                raise TimeoutError(f"{e}; the start is cancelled: {stop.message}") from None
        return Result(bool(r.success), r.message)

    def stop_gait(self, snake: str) -> Result:
        return self.set_gait(snake, "stop")

    def cmd_vel(self, agent: str, vx: float = 0.0, vy: float = 0.0, wz: float = 0.0) -> None:
        """One Twist on ``/<agent>/cmd_vel`` (m/s, rad/s in the agent's base frame); the
        gait node stops the drive after 0.5 s without one: send them continuously."""
        self.check_alive()
        pub = self._publishers.get(agent)
        if pub is None:
            try:
                pub = self.node.create_publisher(Twist, f"/{agent}/cmd_vel", 10)
            except InvalidTopicNameException:
                raise ValueError(f"not an agent's name: {show(agent)}") from None
            self._publishers[agent] = pub
        msg = Twist()
        msg.linear.x, msg.linear.y, msg.angular.z = float(vx), float(vy), float(wz)
        pub.publish(msg)

    def align_snakes(self) -> Result:
        """``/sim/align_snakes``: the sim places snake_b beside snake_a (for joining)."""
        r = self._call(Trigger, "/sim/align_snakes", Trigger.Request(), "/sim/align_snakes")
        return Result(bool(r.success), r.message)

    # -- services --

    def _client(self, srv_type, name: str):
        self.check_alive()
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(srv_type, name)
        return client

    def _call(self, srv_type, name: str, req, what: str):
        """The answer of ``name``; StackError if it has no server (for call_timeout s) or
        loses it, TimeoutError without an answer within call_timeout."""
        client = self._client(srv_type, name)
        try:
            self.spin_until(client.service_is_ready, self.call_timeout, what)
        except TimeoutError:
            raise StackError(f"no {name} server for {self.call_timeout:.0f} s: is the stack "
                             f"running on ROS domain {self.domain}?") from None
        fut = client.call_async(req)

        def answered() -> bool:
            if not fut.done() and not client.service_is_ready():
                raise StackError(f"the {name} server went away before answering {what}")
            return fut.done()

        self.spin_until(answered, self.call_timeout, f"the answer to {what}")
        return fut.result()
