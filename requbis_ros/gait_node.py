"""The gait node: plays snake gaits as streams of short joint trajectories.

    ros2 run requbis_ros gait [--ros-args --params-file config/gaits.yaml -p use_sim_time:=true]

Service ``/set_gait`` (requbis_msgs/srv/SetGait) starts, changes or stops the gait of one
snake (``gait`` empty or ``stop`` stops it). For each snake that plays a gait, every
``publish_period`` (node clock: sim time under ``use_sim_time``) the node publishes a
trajectory_msgs/JointTrajectory on ``/<snake>/joint_trajectory`` with points every
``point_period`` over ``horizon`` seconds (positions and velocities, for the driver's
Hermite interpolation), sampled on the plan's own grid of points and stamped with the
first (the last at or before now; the start, before the plan starts): each message of a
stream carries the same points, so what the driver plays does not depend on how late the
node or its messages were. A message that comes after the last one's points have run out
(this node starved for more than the horizon less a period) is warned about: the driver
held the last point meanwhile. Nothing is published to a snake before a gait is asked for, and
nothing after it was stopped (a stop publishes one trajectory that holds the current pose).
The active gait of each snake is latched on ``/<snake>/gait`` (std_msgs/String, ``stop``
when none). Starting from rest or switching gait blends into the gait within the joint
velocity limits (requbis_ros.core.gait_motion); from rest the start pose is the last
``/<snake>/joint_states``, so a start waits for the first one (and, in sim, for /clock),
and the blend starts ``start_lead`` after it. With a start time (SetGait ``start``) the
pose is that of the first joint states stamped at or after it: two runs, or two snakes,
given one start time start alike.

Velocity commands (issue 11, :mod:`requbis_ros.drive_ros`): geometry_msgs/Twist on
``/<snake>/cmd_vel`` (snake or biped mode) and ``/quadruped/cmd_vel`` (both snakes in
quadruped mode on /mode_state), planned by the core (:mod:`requbis_ros.core.drive`,
:mod:`~requbis_ros.core.drive_agent`); published: ``/<agent>/cmd_vel_limited`` (the
expected Twist after saturation), ``/<agent>/drive_status`` (what it does, limits,
refusals), ``/<agent>/odom`` (nav_msgs/Odometry, ``odom_frame`` -> ``<agent>_base``, the
drive's own odometry). No command for ``cmd_vel_timeout`` s stops the drive as ``/set_gait
stop`` does (a snake holds its pose, a legged agent stops at its cycle's end, its rest
pose); a refused command changes nothing and is not queued; a non-finite one is dropped.

Parameters: the ``gait`` table of :data:`requbis_ros.node_glue.PARAMETERS` (type, default,
range and description of each; docs/parameters.md prints it), all read at start. The
gaits of the installed config/gaits.yaml (or the repository's, when not installed) are the
base layer of the ``gaits.<gait>.<key>`` parameters; parameter overrides (params files,
``-p``) replace them key by key. A bad configuration
exits with status 2 and the reason.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import yaml
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Twist as TwistMsg
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from requbis_msgs.msg import ModeState
from requbis_msgs.srv import SetGait
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from requbis_ros import drive_ros, node_glue
from requbis_ros.core import biped, creep, model
from requbis_ros.core import keyframes as kf
from requbis_ros.core import quadruped as qd
from requbis_ros.core.drive import Calibration, SnakeDrive, SnakeDriver, Twist
from requbis_ros.core.drive_agent import LeggedDriver
from requbis_ros.core.echo import show
from requbis_ros.core.gait_motion import (
    LeggedGait,
    LeggedMotion,
    SnakeMotion,
    check_within_limits,
    max_speed,
)
from requbis_ros.core.gaits import GaitError, SinusoidGait, load_gaits
from requbis_ros.core.odometry import OdometryCovariance
from requbis_ros.core.peers import HEARTBEAT
from requbis_ros.core.plan_cache import PlanCache
from requbis_ros.node_glue import LATCHED, PARAMETERS, ConfigError, TableNode, config_path
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

NODE_NAME = "gait"
# joint states: the newest half second (at 120 Hz), taken when a start needs them (a start
# time needs the states of its instant, however long this node took to look)
STATES_QOS = QoSProfile(depth=60, reliability=ReliabilityPolicy.BEST_EFFORT)
STOP_WORDS = ("", "stop")
MAX_CYCLE_TIME = 3600.0  # s: a speed at which one cycle takes longer is refused
MAX_START_AHEAD = 3600.0  # s a start time may lie ahead of the clock
ANCHOR_AHEAD = 5.0  # s joint states may be stamped ahead of this node's clock for a start
STALL = 1.0  # steady s between two runs of the stream's timer that mean the node was stalled
MODES_WAIT = 2.0  # steady s the stream waits after a stall for /mode_state (sent at 1 Hz)
MODES_SILENT = 3.0  # steady s without /mode_state (1 Hz) that mean the mode manager is gone

# legged gaits: the mode their snakes must be in (when a mode manager publishes /mode_state)
LEGGED = {"biped_walk": "biped", "quadruped_creep": "quadruped"}
QUADRUPED = "quadruped"  # the joined agent's name: /quadruped/cmd_vel, /quadruped/odom
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def plan_legged(name: str):
    """The keyframes of a legged gait (run in a worker process: seconds of model work)."""
    if name == "biped_walk":
        # (entry: step 0 from the stance, the 2-step cycle); steps=1 for both: one IK
        return (biped.walk_sequence(biped.WalkParams(steps=1))[0],
                biped.walk_cycle(biped.WalkParams(steps=1))[1])
    # two strides: the second mirrors the leg order (the drift cancels)
    return creep.creep_sequence(creep.CreepParams(), strides=2)[0]


def _plan_worker(conn, cache_dir: str | None) -> None:
    """The planning process: sends (gait, plan or the exception) for every legged gait,
    kept in ``cache_dir`` across runs (None: not kept). A Ctrl-C in the terminal reaches
    the whole process group: the node stops this process (a daemon) itself, so it ignores
    SIGINT rather than print a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cache = PlanCache(cache_dir)
    for name in LEGGED:
        try:
            conn.send((name, cache.get("legged", (name,), functools.partial(plan_legged, name))))
        except Exception as e:  # noqa: BLE001 - the node reports it
            conn.send((name, RuntimeError(str(e))))
    conn.close()


def plan_cache_dir(value: str) -> str | None:
    """The plan cache's directory for parameter plan_cache_dir (None: not kept)."""
    if value.strip().lower() == "none":
        return None
    if value.strip():
        return os.path.expanduser(value)
    home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(home, "requbis_ros", "plans")


def gait_definitions() -> dict:
    """The gaits of the installed config/gaits.yaml (or the repository's), flat:
    {"gaits.<gait>.<key>": value}; {} without the file. The base layer of the gait
    parameters: a bare ``ros2 run requbis_ros gait`` plays them, and parameter overrides
    replace them key by key."""
    path = config_path("gaits.yaml")
    if path is None:
        return {}
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f) or {}
        gaits = data[NODE_NAME]["ros__parameters"]["gaits"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise ConfigError(f"cannot read the gaits of {path}: {e!r}") from e
    return {f"gaits.{gait}.{key}": value for gait, keys in gaits.items()
            for key, value in keys.items()}


@dataclass
class _Snake:
    name: str
    joints: list[str]
    traj_pub: object
    gait_pub: object
    motion: SnakeMotion | None = None
    legged: LeggedMotion | None = None  # a legged gait (shared by both snakes when joined)
    gait: str = "stop"  # name of the gait of `motion` / `legged`
    pending: tuple[str, float, int] | None = None  # (gait, speed, start ns or 0) waiting
    #                                                for the pose / the clock / its start
    start_state: tuple[int, np.ndarray] | None = None  # (stamp ns, pose) at that start
    sent_until: float | None = None  # node s where the points of the last message end
    measured: np.ndarray | None = None  # last joint_states positions, joint order
    measured_ns: int = 0  # their stamp (the driver's clock)
    states: LatestMessage | None = None  # joint_states, taken when a start needs the pose
    commanded: np.ndarray | None = None  # last commanded positions
    driven_by: str | None = None  # the agent whose cmd_vel drives it (drive_ros)


@dataclass
class _Agent:
    """One agent driven by cmd_vel: a snake (snake or biped mode) or the quadruped."""

    name: str
    snakes: tuple
    odom_pub: object
    limited_pub: object
    status_pub: object
    base_frame: str
    mode: str | None = None  # the mode it is driven in, while driven
    snake_drv: SnakeDriver | None = None
    legged: LeggedDriver | None = None
    twist: Twist | None = None  # the last command taken
    last_cmd: float | None = None  # node time of the last finite command
    status: str = ""
    pose: np.ndarray | None = None
    odom_t: float | None = None
    cov: OdometryCovariance = field(default_factory=OdometryCovariance)  # of the odometry
    planning: bool = False
    refused: str = ""  # the last refusal logged (a repeated one is not logged again)


class GaitNode(TableNode, Node):
    TABLE = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(
            NODE_NAME, automatically_declare_parameters_from_overrides=True, **kwargs
        )
        self._read_config(self.declare_table())
        self._epoch_ns: int | None = None
        self._last_t: float | None = None
        self._last_wall: float | None = None  # steady s of the last _on_timer
        self._stalled_at: float | None = None  # steady s of a stall seen; None: streaming
        self._lo, self._hi = model.joint_limits()

        self._snakes: dict[str, _Snake] = {}
        for name in self._snake_names:
            s = _Snake(
                name=name,
                joints=model.joint_names(name),
                traj_pub=self.create_publisher(JointTrajectory, f"/{name}/joint_trajectory", 10),
                gait_pub=self.create_publisher(String, f"/{name}/gait", LATCHED),
            )
            # taken when a start needs the pose, not each of the driver's ticks (an
            # executor wake-up per joint state would cost this node a core at 120 Hz)
            s.states = LatestMessage(self.create_subscription(
                JointState, f"/{name}/joint_states", self._joint_states_cb(s), STATES_QOS,
                callback_group=ManualCallbackGroup()))
            s.gait_pub.publish(String(data="stop"))
            self._snakes[name] = s

        self._modes: dict[str, str] | None = None  # from /mode_state, once one arrives
        self._modes_wall = 0.0  # time.monotonic() of the last /mode_state (or this node's stall)
        self._modes_silent = False  # the mode manager is taken for gone (it fell silent)
        self._setup_drive()
        self.create_subscription(ModeState, "/mode_state", self._on_mode_state, LATCHED)
        self._legged: dict[str, object] = {}  # gait -> its plan, or the Exception it raised
        threading.Thread(target=self._plan_legged, name="plan_legged", daemon=True).start()
        self.create_service(SetGait, "/set_gait", self._on_set_gait)
        self.create_timer(self._publish_period, self._on_timer)
        # the heartbeat the mode manager watches (requbis_ros.core.peers), on the steady
        # clock: it goes on when the sim's clock stops, and stops only with this node
        self.create_timer(HEARTBEAT, self._heartbeat, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        limits = ", ".join(f"{g} {v:.2f}" for g, v in self._max_speed.items())
        self.get_logger().info(
            f"ready: snakes {self._snake_names}, gaits {list(self._gaits) + list(LEGGED)}; "
            f"max speed {limits}; /set_gait to start one")

    # --- configuration -------------------------------------------------------------------

    def _read_config(self, p: dict) -> None:
        snakes = p["snakes"]
        snakes = [snakes] if isinstance(snakes, str) else list(snakes)
        if not snakes:
            raise ConfigError("parameter snakes is empty")
        bad = [s for s in snakes if not isinstance(s, str) or not _NAME_RE.match(s)]
        if bad:
            raise ConfigError(f"parameter snakes: invalid snake names {bad}")
        if len(set(snakes)) != len(snakes):
            raise ConfigError(f"parameter snakes has duplicates: {snakes}")
        self._snake_names = snakes
        self._publish_period = p["publish_period"]
        self._cmd_vel_timeout = p["cmd_vel_timeout"]
        self._odom_frame = str(p["odom_frame"])
        self._plan_cache = plan_cache_dir(str(p["plan_cache_dir"]))
        if self._plan_cache is not None:
            problem = PlanCache(self._plan_cache).problem
            if problem:
                self.get_logger().warning(f"plans are not kept across runs: {problem}")
                self._plan_cache = None
        if not _NAME_RE.match(self._odom_frame):
            raise ConfigError(f"parameter odom_frame: not a frame name: {self._odom_frame!r}")
        path = config_path("drive.yaml")
        try:
            cal = Calibration.load(path) if path else Calibration.load()
            self._snake_drive = SnakeDrive(cal, linear=str(p["drive_linear"]),
                                           lateral=str(p["drive_lateral"]))
            self._calibration = cal
            self._noise = drive_ros.noise_rates(cal, self._snake_drive.linear,
                                                self._snake_drive.lateral)
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"drive (drive_linear, drive_lateral, "
                              f"{path or 'config/drive.yaml'}): {e}") from e
        self._horizon = p["horizon"]
        self._point_period = p["point_period"]
        if self._horizon <= self._publish_period:
            raise ConfigError(
                f"horizon ({self._horizon} s) must exceed publish_period "
                f"({self._publish_period} s), or the driver runs out of trajectory")
        if self._point_period > self._horizon:
            raise ConfigError(f"point_period ({self._point_period} s) exceeds horizon")
        self._start_lead = p["start_lead"]
        cap = p["max_speed"]

        family = PARAMETERS[NODE_NAME]["gaits.<gait>.<key>"]
        base = gait_definitions()
        given = {f"gaits.{key}" for key in self.get_parameters_by_prefix("gaits")}
        for name in sorted(set(base) | given):
            self.declare_member(family, name, base.get(name))
        cfg: dict[str, dict] = {}
        for key, param in self.get_parameters_by_prefix("gaits").items():
            gait, _, sub = key.partition(".")
            if not sub:
                raise ConfigError(f"parameter gaits.{key}: expected gaits.<gait>.<parameter>")
            cfg.setdefault(gait, {})[sub] = param.value
        try:
            self._gaits: dict[str, SinusoidGait] = load_gaits(cfg)
        except (GaitError, ValueError, TypeError) as e:
            raise ConfigError(f"gait parameters: {e}") from e
        vlim = model.velocity_limits()
        self._max_speed: dict[str, float] = {}
        self._limiting_joint: dict[str, int] = {}
        for name, g in self._gaits.items():
            derived, joint = max_speed(g, vlim)
            self._max_speed[name] = min(derived, float(cap)) if cap > 0 else derived
            self._limiting_joint[name] = joint
            period = g.period()
            span = period if math.isfinite(period) else 1.0
            try:
                check_within_limits([g.angles(t) for t in np.linspace(0.0, span, 256)])
            except ValueError as e:
                raise ConfigError(f"gait {name}: {e}") from e

    def _on_set_parameters(self, params) -> SetParametersResult:
        try:
            self.check_changes(params)  # (the gaits' times run on the start's clock)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    def _heartbeat(self) -> None:
        for s in self._snakes.values():
            s.gait_pub.publish(String(data=s.gait))

    # --- time ----------------------------------------------------------------------------

    def _now(self) -> tuple[int, float] | None:
        """(nanoseconds, seconds since the node's epoch); None while the clock reads 0."""
        ns = self.get_clock().now().nanoseconds
        if ns <= 0:
            return None
        if self._epoch_ns is None:  # a whole second: the same times in every run
            self._epoch_ns = ns - ns % 1_000_000_000
        return ns, (ns - self._epoch_ns) * 1e-9

    def _anchor(self, snakes, t: float) -> float:
        """The drivers' time as near as this node knows it (node s), where a start from rest
        begins and a stop holds: the later of ``t`` (this node's clock) and the stamps of the
        snakes' newest joint states, the drivers' clock that judges the trajectories, when
        those lie ahead by less than ANCHOR_AHEAD. Under load this node's /clock (20 Hz,
        best effort) lagged the drivers' by a second at real_time_factor 0 (a loaded run: a
        crawl's start came 0.9 s late, the driver refused it and every message after it)."""
        ahead = [(s.measured_ns - self._epoch_ns) * 1e-9 - t for s in snakes
                 if s.measured_ns and self._epoch_ns is not None]
        ahead = [a for a in ahead if 0.0 < a < ANCHOR_AHEAD]
        return t + max(ahead, default=0.0)

    # --- callbacks -----------------------------------------------------------------------

    def _joint_states_cb(self, snake: _Snake):
        def cb(msg: JointState):
            if len(msg.position) != len(msg.name):
                return
            pos = dict(zip(msg.name, msg.position))
            if all(j in pos for j in snake.joints):
                q = np.array([pos[j] for j in snake.joints], dtype=float)
                if np.all(np.isfinite(q)):
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    snake.measured, snake.measured_ns = q, stamp
                    start = snake.pending[2] if snake.pending else 0
                    if start and snake.start_state is None and stamp >= start:
                        # not a stamp far ahead of this node's clock (a review: a fake
                        # joint state 1000 s ahead set the start, and every message of
                        # the stream was refused)
                        now = self._now()
                        if now is None or stamp - now[0] < ANCHOR_AHEAD * 1e9:
                            snake.start_state = (stamp, q)

        return cb

    def _plan_legged(self) -> None:
        """Plan the legged gaits (seconds of inverse kinematics and model checks) in a
        daemon process, so that this node's timers keep their rate (a thread would hold
        the GIL) and a SIGINT does not wait for it; a request before its plan is ready is
        refused with the reason."""
        ctx = multiprocessing.get_context("spawn")  # no fork of a process running rclpy
        receiver, sender = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_plan_worker, args=(sender, self._plan_cache), name="plan_legged",
                           daemon=True)
        proc.start()
        sender.close()
        try:
            for _ in LEGGED:
                name, result = receiver.recv()
                self._legged[name] = result
                if isinstance(result, Exception):
                    self.get_logger().error(f"{name} cannot be planned: {result}")
        except (EOFError, OSError):
            for name in LEGGED:
                self._legged.setdefault(name, RuntimeError("the planning process ended"))
        proc.join(timeout=5.0)

    def _legged_gait(self, gait: str, snake: str) -> LeggedGait:
        """The LeggedGait of ``gait`` for ``snake`` (raises ValueError with the reason)."""
        plan = self._legged.get(gait)
        if plan is None:
            raise ValueError(f"{gait} is still being planned (model checks at start-up); "
                             f"try again in a few seconds")
        if isinstance(plan, Exception):
            raise ValueError(f"{gait} could not be planned: {plan}")
        if gait == "biped_walk":
            entry, cycle = plan
            return LeggedGait(gait, cycle, {snake: np.radians(biped.WALK_STANCE_DEG)},
                              {snake: kf.DEFAULT_SNAKE}, entry)
        if len(self._snake_names) != 2:
            raise ValueError("quadruped_creep needs exactly two snakes in parameter snakes")
        roles = dict(zip(self._snake_names, qd.SNAKES))  # the first snake plays snake_a
        home = creep.home_pose(creep.CreepParams())
        return LeggedGait(gait, plan, {s: home[r] for s, r in roles.items()}, roles)

    def _on_mode_state(self, msg: ModeState) -> None:
        self._modes = dict(zip(msg.snakes, msg.modes))
        self._stalled_at = None
        self._modes_wall = time.monotonic()
        if self._modes_silent:
            self._modes_silent = False
            self.get_logger().info("/mode_state again: legged gaits may start")
        for name, mode in self._modes.items():
            snake = self._snakes.get(name)
            if mode == "fault" and snake is not None and snake.driven_by is None and (
                    snake.motion is not None or snake.legged is not None
                    or snake.pending is not None):
                self._drop(snake)
        self._drive_mode_changed()

    def _drop(self, snake: _Snake) -> None:
        """A snake in fault: its gait (and a joined partner's) stops and nothing more is
        sent; the mode manager holds its pose (a hold of this node's plan could be far from
        it: a gait node that was stopped for a while plays on from where its plan is)."""
        mates = [s for s in self._snakes.values()
                 if snake.legged is not None and s.legged is snake.legged] or [snake]
        for s in mates:
            gait = s.pending[0] if s.pending is not None else s.gait
            s.motion = s.legged = s.pending = None
            s.gait = "stop"
            s.gait_pub.publish(String(data="stop"))
            self.get_logger().warning(f"{s.name} is in fault (/mode_state): {gait} stopped, "
                                      "nothing more sent to it")

    def _watch_modes(self, wall: float) -> None:
        """A mode manager that was heard and fell silent (SIGSTOP, killed) for MODES_SILENT
        s: nothing watches the legged gaits' falls any more. They stop at their next rest
        pose (as /set_gait stop does) and none starts until /mode_state comes again; the
        snake gaits go on."""
        if self._modes is None or self._modes_silent or wall - self._modes_wall <= MODES_SILENT:
            return
        self._modes_silent = True
        stopped, plans = [], set()
        for s in self._snakes.values():
            if s.driven_by is None and (s.legged is not None or (
                    s.pending is not None and s.pending[0] in LEGGED)):
                stopped.append(s.name)
                if s.legged is None or id(s.legged) not in plans:  # mates stop as one
                    plans.add(id(s.legged))
                    self._stop(s)
        for agent in self._agents.values():
            if agent.mode in ("biped", "quadruped"):
                stopped.append(agent.name)
                self._drive_stop(agent, self._silence())
        self.get_logger().error(self._silence() + (
            f"; stopping {', '.join(stopped)} at a rest pose" if stopped else ""))

    def _silence(self) -> str:
        """Why no legged gait may start while the mode manager is silent."""
        return (f"no /mode_state for {time.monotonic() - self._modes_wall:.1f} s: the mode "
                "manager is stopped or gone, and legged gaits need it (it watches their "
                "falls)")

    def _mode_refusal(self, snake: str, gait: str) -> str | None:
        """Why ``gait`` may not start on ``snake`` in the mode the mode manager reports."""
        if self._modes is None:
            return None  # no mode manager: the user knows what the robot is doing
        if gait in LEGGED and self._modes_silent:
            return self._silence()
        need = LEGGED.get(gait, "snake")
        have = self._modes.get(snake)
        if have is None or have == need:
            return None
        return f"{snake} is in mode {have!r}; {gait} needs mode {need!r} (/set_mode)"

    def _on_set_gait(self, req: SetGait.Request, res: SetGait.Response) -> SetGait.Response:
        start_ns = req.start.sec * 1_000_000_000 + req.start.nanosec
        res.success, res.message = self._set_gait(req.snake, req.gait, req.speed, start_ns)
        if res.success and req.gait in STOP_WORDS:
            res.stops_in = self._stops_in(req.snake)
        at = f" at {start_ns * 1e-9:.3f} s" if start_ns else ""
        text = (f"/set_gait {show(req.snake)} {show(req.gait)} {req.speed:g}{at}: "
                f"{res.message}")
        # (rclpy refuses one call site logging at two severities)
        if res.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        return res

    def _stops_in(self, name: str) -> float:
        """s of this node's clock until the stopped motion of snake ``name`` has ended: a
        legged gait's at its double support, a legged drive's at its cycle's end."""
        snake, now = self._snakes.get(name), self._now()
        if snake is None or now is None:
            return 0.0
        agent = self._agents.get(snake.driven_by) if snake.driven_by is not None else None
        ends = [m.end for m in (snake.legged, agent.legged.motion if agent is not None and
                                agent.legged is not None else None)
                if m is not None and m.end is not None]
        return max([0.0] + [end - now[1] for end in ends])

    def _set_gait(self, snake_name: str, gait: str, speed: float,
                  start_ns: int = 0) -> tuple[bool, str]:
        snake = self._snakes.get(snake_name)
        if snake is None:
            return False, f"unknown snake {show(snake_name)}; known: {', '.join(self._snakes)}"
        if snake.driven_by is not None:
            agent = self._agents[snake.driven_by]
            if gait in STOP_WORDS:
                return True, self._drive_stop(agent, "/set_gait stop")
            return False, (f"{snake.name} is driven by /{agent.name}/cmd_vel: stop it first "
                           f"(/set_gait stop, or no cmd_vel for {self._cmd_vel_timeout:g} s)")
        if gait in STOP_WORDS:
            return True, self._stop(snake)
        if gait not in self._gaits and gait not in LEGGED:
            known = list(self._gaits) + list(LEGGED)
            return False, (f"unknown gait {show(gait)}; known: {', '.join(known)} "
                           f"(or '' / 'stop' to stop)")
        speed = float(speed)
        if not math.isfinite(speed):
            return False, f"speed {speed} is not finite"
        if speed <= 0.0:
            return False, f"speed must be > 0, got {speed:g} (use gait 'stop' to stop)"
        period = self._period(gait)
        if math.isfinite(period) and period / speed > MAX_CYCLE_TIME:
            return False, (f"speed {speed:g} is too slow: one cycle of {gait} would take "
                           f"{period / speed:.3g} s, more than {MAX_CYCLE_TIME:.0f} s (at least "
                           f"{period / MAX_CYCLE_TIME:.3g})")
        why = self._mode_refusal(snake.name, gait)
        if why:
            return False, why
        if snake.legged is not None:
            if snake.gait == gait and snake.legged.end is None:
                return True, f"{snake.name} already plays {gait}"
            return False, (f"{snake.name} plays {snake.gait}: stop it first (it stops at its "
                           f"next double support)")
        if start_ns and gait in LEGGED:
            return False, f"a start time is for the snake gaits; {gait} starts at once"
        if gait in LEGGED:
            return self._start_legged(snake, gait, speed)
        limit = self._max_speed[gait]
        if speed > limit:
            j = self._limiting_joint[gait]
            return False, (f"speed {speed:g} too fast for {gait}: at most {limit:.3f} "
                           f"(joint {j} would exceed its velocity limit "
                           f"{model.velocity_limits()[j]:.2f} rad/s)")
        now = self._now()
        if start_ns:
            why = self._start_refusal(snake, start_ns, now)
            if why:
                return False, why
        if snake.motion is not None and now is not None:
            t = now[1]
            if snake.gait == gait:
                if speed == snake.motion.speed:
                    return True, f"{snake.name} already plays {gait} at speed {speed:g}"
                snake.motion.set_speed(speed, t)
                self._publish(snake, now[1])
                return True, f"{snake.name}: {gait} speed {speed:g}"
            p, v = snake.motion.state(t)
            self._begin(snake, gait, speed, t, p, v)
            self._publish(snake, now[1])
            return True, f"{snake.name}: switching to {gait} at speed {speed:g}"
        snake.pending, snake.start_state = (gait, speed, start_ns), None
        if start_ns:
            return True, (f"{snake.name}: {gait} at speed {speed:g} starts at "
                          f"{start_ns * 1e-9:.3f} s, from the pose of that instant")
        if self._try_start(snake):
            return True, f"{snake.name}: starting {gait} at speed {speed:g}"
        wait = "/clock" if now is None else f"/{snake.name}/joint_states (start pose)"
        return True, f"{snake.name}: {gait} at speed {speed:g} accepted; starts on {wait}"

    def _start_refusal(self, snake: _Snake, start_ns: int, now) -> str | None:
        """Why a snake gait may not start at ``start_ns`` (None: it may)."""
        if snake.motion is not None or snake.legged is not None:
            return (f"{snake.name} plays {snake.gait}: a start time starts a gait from rest; "
                    "stop it first")
        if start_ns < 0:
            return f"start {start_ns * 1e-9:.3f} s is negative"
        if now is not None and start_ns <= now[0]:
            return (f"start {start_ns * 1e-9:.3f} s is not after the gait node's clock "
                    f"({now[0] * 1e-9:.3f} s)")
        if now is not None and start_ns - now[0] > MAX_START_AHEAD * 1e9:
            return (f"start {start_ns * 1e-9:.3f} s lies more than {MAX_START_AHEAD:.0f} s "
                    f"after the gait node's clock ({now[0] * 1e-9:.3f} s): a time of "
                    "another clock (sim vs wall)?")
        return None

    def _period(self, gait: str) -> float:
        """One cycle of ``gait`` at speed 1 (s); inf when it is unknown yet (a legged gait
        still being planned) or the gait does not repeat."""
        if gait in self._gaits:
            return float(self._gaits[gait].period())
        plan = self._legged.get(gait)
        if plan is None or isinstance(plan, Exception):
            return math.inf
        cycle = plan[1] if gait == "biped_walk" else plan
        return float(cycle.duration)

    def _start_legged(self, snake: _Snake, gait: str, speed: float) -> tuple[bool, str]:
        now = self._now()
        if now is None:
            return False, f"{gait} needs the clock (/clock under use_sim_time)"
        try:
            g = self._legged_gait(gait, snake.name)
            snakes = [self._snakes[s] for s in g.snakes]
            for s in snakes:
                s.states.take()
            missing = [s.name for s in snakes if s.measured is None]
            if missing:
                raise ValueError(f"no joint states yet from {', '.join(missing)}")
            busy = [s.name for s in snakes if s is not snake and (s.motion or s.legged)]
            if busy:
                raise ValueError(f"{', '.join(busy)} plays a gait: stop it first")
            # a joint read a hair past its limit (the servo's give) starts from the limit
            # ahead by what a message may lag, as a snake gait's start (a review at
            # real_time_factor 0 under load: the walk's first message came 1.26 s late)
            motion = LeggedMotion(g, speed, self._anchor(snakes, now[1]) + self._start_lead, {
                s.name: np.clip(s.measured, self._lo, self._hi) for s in snakes})
        except ValueError as e:
            return False, str(e)
        for s in snakes:
            s.motion, s.pending, s.legged, s.gait = None, None, motion, gait
            s.sent_until = None
            s.gait_pub.publish(String(data=gait))
            self._publish(s, now[1])
        who = " and ".join(s.name for s in snakes)
        return True, (f"{who}: starting {gait} at speed {speed:g} (period "
                      f"{g.period() / speed:.1f} s)")

    def _on_timer(self) -> None:
        wall = time.monotonic()
        gap = wall - (self._last_wall or wall)
        self._last_wall = wall
        if gap > STALL and self._modes is not None:  # (SIGSTOP, a frozen machine): a snake
            # may have faulted meanwhile; stream on only with the mode manager's news
            self._stalled_at = self._modes_wall = wall  # its silence counts from now
            self.get_logger().warning(f"this node did not run for {gap:.1f} s: streaming "
                                      "again after the next /mode_state")
        if self._stalled_at is not None:
            if wall - self._stalled_at < MODES_WAIT:
                return
            self._stalled_at = None
            self.get_logger().warning(f"no /mode_state for {MODES_WAIT:g} s after a stall: "
                                      "streaming on")
        self._watch_modes(wall)
        now = self._now()
        if now is None:
            return
        ns, t = now
        if self._last_t is not None and t < self._last_t:
            jump = t - self._last_t
            self.get_logger().warning(f"clock jumped back {-jump:.3f} s; gaits continue")
            for s in self._snakes.values():
                if s.motion is not None:
                    s.motion.shift(jump)
            for legged in {id(s.legged): s.legged for s in self._snakes.values()
                           if s.legged is not None}.values():
                legged.shift(jump)
            for agent in self._agents.values():
                if agent.mode is not None:
                    self._drive_stop(agent, "the clock jumped back")
        self._last_t = t
        self._drive_tick(ns, t)
        for s in self._snakes.values():
            if s.driven_by is not None:
                continue
            if s.pending is not None:
                self._try_start(s)
            elif s.motion is not None:
                self._publish(s, t)
            elif s.legged is not None:
                if s.legged.end is not None and t >= s.legged.end:
                    self._publish(s, t)  # the rest pose, held from now on
                    s.legged, s.gait = None, "stop"
                    s.gait_pub.publish(String(data="stop"))
                    self.get_logger().info(f"{s.name}: stopped at a double support")
                else:
                    self._publish(s, t)

    # --- drive: cmd_vel and odometry (issue 11; requbis_ros.drive_ros) -------------------

    def _setup_drive(self) -> None:
        names = [(s, (s,)) for s in self._snake_names]
        if len(self._snake_names) == 2:
            names.append((QUADRUPED, tuple(self._snake_names)))
        self._agents: dict[str, _Agent] = {}
        for name, snakes in names:
            a = _Agent(
                name=name, snakes=snakes,
                odom_pub=self.create_publisher(Odometry, f"/{name}/odom", 10),
                limited_pub=self.create_publisher(TwistMsg, f"/{name}/cmd_vel_limited", LATCHED),
                status_pub=self.create_publisher(String, f"/{name}/drive_status", LATCHED),
                base_frame=f"{name}_base", pose=np.zeros(3))
            self.create_subscription(TwistMsg, f"/{name}/cmd_vel",
                                     lambda msg, a=a: self._on_cmd_vel(a, msg), 10)
            self._agents[name] = a
        self._planner = None  # (process, connection), started at the first legged command

    def _say(self, agent: _Agent, text: str, level: str = "info") -> None:
        """Publish ``text`` on /<agent>/drive_status and log it, once while it holds."""
        if text == agent.status:
            return
        agent.status = text
        agent.status_pub.publish(String(data=text))
        log = self.get_logger()
        if level == "warning":
            log.warning(f"/{agent.name}/cmd_vel: {text}")
        elif level == "debug":
            log.debug(f"/{agent.name}/cmd_vel: {text}")
        else:
            log.info(f"/{agent.name}/cmd_vel: {text}")

    def _refuse(self, agent: _Agent, why: str) -> None:
        text = f"refused: {why}"
        if text == agent.refused:  # said already: published again, not logged again
            agent.status = text
            agent.status_pub.publish(String(data=text))
            return
        agent.refused = text
        self._say(agent, text, "warning")

    def _drive_mode(self, agent: _Agent) -> tuple[str | None, str]:
        """(the mode ``agent`` can be driven in now, "") or (None, why not)."""
        modes = self._modes
        if agent.name == QUADRUPED:
            if modes is None:
                return None, ("no mode manager reports the snakes joined (/mode_state); "
                              "the quadruped is driven only when it does")
            have = [modes.get(s) for s in agent.snakes]
            if all(m == "quadruped" for m in have):
                return (None, self._silence()) if self._modes_silent else ("quadruped", "")
            return None, (f"the snakes are not joined as a quadruped (modes "
                          f"{dict(zip(agent.snakes, have))})")
        if modes is None:
            return "snake", ""  # no mode manager: a snake lies as a snake
        have = modes.get(agent.name)
        if have == "biped" and self._modes_silent:
            return None, self._silence()
        if have in ("snake", "biped"):
            return have, ""
        if have == "quadruped":
            return None, f"{agent.name} is joined as a quadruped: drive /{QUADRUPED}/cmd_vel"
        if have in ("transition", "fault"):
            return None, f"{agent.name} is in {have}: a command is not queued; send it again after"
        return None, f"{agent.name} is in mode {have!r}, which cannot be driven"

    def _on_cmd_vel(self, agent: _Agent, msg: TwistMsg) -> None:
        twist, why, unused = drive_ros.twist_of(msg)
        if twist is None:
            self.get_logger().warning(f"/{agent.name}/cmd_vel dropped ({why}); nothing changes",
                                      throttle_duration_sec=1.0)
            agent.status_pub.publish(String(data=f"dropped: {why}"))
            agent.status = f"dropped: {why}"
            return
        now = self._now()
        if now is None:
            self._refuse(agent, "no clock yet (/clock under use_sim_time)")
            return
        t = now[1]
        mode, why = self._drive_mode(agent)
        if mode is None:
            self._refuse(agent, why)
            return
        if agent.mode is not None and agent.mode != mode:
            self._refuse(agent, f"driven in mode {agent.mode!r} until it stops")
            return
        busy = [s for s in agent.snakes if self._snakes[s].driven_by not in (None, agent.name)
                or (self._snakes[s].driven_by is None and (
                    self._snakes[s].motion or self._snakes[s].legged or self._snakes[s].pending))]
        if busy:
            s = self._snakes[busy[0]]
            who = (f"/{s.driven_by}/cmd_vel" if s.driven_by else f"/set_gait ({s.gait})")
            self._refuse(agent, f"{s.name} is moved by {who}: stop it first")
            return
        agent.last_cmd = t
        if agent.twist == twist and agent.mode is not None:
            return  # the same command again: it keeps the drive alive
        if mode == "snake":
            self._drive_snake(agent, twist, unused, now)
        else:
            self._drive_legged(agent, mode, twist, unused, now)

    def _claim(self, agent: _Agent, mode: str, gait: str) -> None:
        agent.mode = mode
        for name in agent.snakes:
            s = self._snakes[name]
            s.driven_by = agent.name
            if s.gait != gait:
                s.gait = gait
                s.gait_pub.publish(String(data=gait))

    def _release(self, agent: _Agent) -> None:
        agent.mode, agent.snake_drv, agent.legged, agent.twist = None, None, None, None
        agent.planning = False
        for name in agent.snakes:
            s = self._snakes[name]
            if s.driven_by == agent.name:
                s.driven_by, s.gait = None, "stop"
                s.gait_pub.publish(String(data="stop"))

    def _limited(self, agent: _Agent, expected: Twist) -> None:
        agent.limited_pub.publish(drive_ros.fill_twist(TwistMsg(), expected))

    def _drive_snake(self, agent: _Agent, twist: Twist, unused, now) -> None:
        ns, t = now
        snake = self._snakes[agent.name]
        q0 = None
        if agent.snake_drv is None:
            if twist.is_zero():
                agent.twist = twist
                self._limited(agent, Twist())
                self._say(agent, "stopped (a zero command)")
                return
            snake.states.take()
            if snake.measured is None:
                self._refuse(agent, f"no /{snake.name}/joint_states yet (the start pose)")
                return
            q0 = np.clip(snake.measured, self._lo, self._hi)
            agent.snake_drv = SnakeDriver(self._snake_drive, pose=agent.pose)
            # the blend starts ahead by what a message may lag (as a /set_gait start)
            t = t + self._horizon - self._publish_period
        plan = agent.snake_drv.command(twist, t, q0=q0)
        if plan.refused:
            if agent.snake_drv.motion is None:
                agent.snake_drv = None
            self._refuse(agent, plan.refused)
            return
        agent.twist = twist
        self._claim(agent, "snake", f"drive_{plan.gait}" if plan.params is not None
                    else snake.gait if snake.driven_by else "drive")
        agent.refused = ""
        self._limited(agent, plan.expected)
        if plan.params is None:
            self._say(agent, "standing: a zero command holds the wave still (the drive "
                             f"ends after {self._cmd_vel_timeout:g} s without a command)")
        else:
            self._say(agent, drive_ros.describe(
                f"{plan.gait} (speed factor {plan.speed:.2f}, steer {plan.steer:+.2f})",
                plan.expected, plan.limits + unused))
        self._publish_drive(agent, now[1])

    def _drive_legged(self, agent: _Agent, mode: str, twist: Twist, unused, now) -> None:
        ns, t = now
        if twist.is_zero():
            agent.twist = twist
            self._limited(agent, Twist())
            if agent.legged is not None and agent.legged.motion is not None:
                end = agent.legged.stop(t)
                self._say(agent, f"stopping at the present cycle's end, in {end - t:.1f} s")
            else:
                self._say(agent, "stopped (a zero command)")
            return
        for name in agent.snakes:
            self._snakes[name].states.take()
        missing = [s for s in agent.snakes if self._snakes[s].measured is None]
        if missing:
            self._refuse(agent, f"no joint states yet from {', '.join(missing)}")
            return
        if self._planner is None:
            ctx = multiprocessing.get_context("spawn")
            mine, theirs = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=drive_ros.plan_worker,
                               args=(theirs, self._plan_cache, self._calibration),
                               name="plan_drive", daemon=True)
            proc.start()
            theirs.close()
            self._planner = (proc, mine)
        agent.twist = twist
        agent.planning = True
        if agent.mode is None:
            self._claim(agent, mode, "drive_planning")
        self._planner[1].send((agent.name, mode, twist.as_tuple()))
        self._say(agent, f"planning {mode} for linear.x {twist.vx:+.4f} linear.y "
                         f"{twist.vy:+.4f} angular.z {twist.wz:+.4f} (model checks; the present "
                         f"motion goes on)", "debug")
        self._pending_unused = getattr(self, "_pending_unused", {})
        self._pending_unused[agent.name] = unused

    def _take_plans(self, now) -> None:
        if self._planner is None:
            return
        conn = self._planner[1]
        try:
            while conn.poll():
                name, kind, tw, plan, seq, error = conn.recv()
                agent = self._agents[name]
                if agent.twist is None or agent.twist.as_tuple() != tw or agent.mode != kind:
                    continue  # an older command, or the drive ended meanwhile
                self._apply_legged(agent, kind, plan, seq, error, now)
        except (EOFError, OSError):
            self.get_logger().error("the drive's planning process ended; legged drive off")
            self._planner = None
            for agent in self._agents.values():
                if agent.planning:
                    self._refuse(agent, "the planning process ended")
                    self._drive_stop(agent, "no planner")

    def _apply_legged(self, agent: _Agent, kind: str, plan, seq, error: str, now) -> None:
        ns, t = now
        agent.planning = False
        idle = agent.legged is None or agent.legged.motion is None
        if error or plan is None or plan.refused or seq is None:
            self._refuse(agent, error or (plan.refused if plan is not None else "no plan"))
            if idle:
                self._release(agent)
            return
        cycle, entry = seq
        if agent.legged is None:
            if kind == "biped":
                roles = {agent.name: kf.DEFAULT_SNAKE}
                start = {agent.name: np.radians(biped.WALK_STANCE_DEG)}
            else:
                roles = dict(zip(agent.snakes, qd.SNAKES))
                home = creep.home_pose(creep.CreepParams())
                start = {s: home[r] for s, r in roles.items()}
            agent.legged = LeggedDriver(kind, roles, start, entry, pose=agent.pose)
        key = (plan.gait, tuple(plan.per_cycle)) if kind == "biped" else tuple(plan.motion)
        name = f"drive_{plan.gait}" if kind == "biped" else "drive_creep"
        poses = {s: np.clip(self._snakes[s].measured, self._lo, self._hi)
                 for s in agent.snakes}
        slip = self._calibration.biped_slip(plan.gait, plan.sign, plan.speed) \
            if kind == "biped" else None
        try:
            what = agent.legged.command(key, name, cycle, plan.speed, t, poses, slip)
        except ValueError as e:
            self._refuse(agent, str(e))
            if idle:
                self._release(agent)
            return
        self._claim(agent, kind, name)
        agent.refused = ""
        self._limited(agent, plan.expected)
        unused = getattr(self, "_pending_unused", {}).get(agent.name, ())
        self._say(agent, drive_ros.describe(f"{name}, {what}", plan.expected,
                                            tuple(plan.limits) + tuple(unused)))
        self._publish_drive(agent, t)

    def _drive_stop(self, agent: _Agent, why: str) -> str:
        """Stop ``agent``'s drive as /set_gait stop does: a snake holds its pose now, a
        legged agent stops at its present cycle's end (its rest pose)."""
        now = self._now()
        if agent.legged is not None and agent.legged.motion is not None and now is not None:
            end = agent.legged.stop(now[1])
            agent.twist = None
            self._say(agent, f"stopping ({why}) at the present cycle's end, in "
                             f"{max(0.0, end - now[1]):.1f} s")
            return f"{agent.name}: stops at its cycle's end in {max(0.0, end - now[1]):.1f} s"
        if agent.snake_drv is not None and agent.snake_drv.motion is not None and now is not None:
            agent.pose = agent.snake_drv.odometry(now[1])
            pose, _ = agent.snake_drv.state(now[1])
            snake = self._snakes[agent.name]
            self._send(snake, 0, [0], pose[None, :], np.zeros((1, len(pose))))
        self._release(agent)
        self._say(agent, f"stopped ({why}); holding the pose")
        return f"{agent.name} stopped; holding its pose"

    def _drive_mode_changed(self) -> None:
        for agent in self._agents.values():
            if agent.mode is None or agent.twist is None:
                continue  # none, or a legged one already stopping at its cycle's end
            mode, why = self._drive_mode(agent)
            if mode != agent.mode:
                self._drive_stop(agent, f"mode changed: {why or mode}")

    def _drive_tick(self, ns: int, t: float) -> None:
        self._take_plans((ns, t))
        for agent in self._agents.values():
            if agent.mode is not None and agent.last_cmd is not None and \
                    t - agent.last_cmd > self._cmd_vel_timeout and agent.twist is not None:
                self._drive_stop(agent, f"no cmd_vel for {self._cmd_vel_timeout:g} s")
            if agent.legged is not None and agent.legged.motion is not None:
                if not agent.legged.tick(t):
                    self._publish_drive(agent, t)  # the rest pose, held from now on
                    self._odometry(agent, ns, t)
                    agent.legged.finish()
                    if not agent.planning:
                        self._release(agent)
                        self._say(agent, "stopped at its cycle's end")
                    continue
            if agent.mode is not None and (agent.snake_drv is not None
                                           or agent.legged is not None
                                           and agent.legged.motion is not None):
                self._publish_drive(agent, t)
            self._odometry(agent, ns, t)

    def _publish_drive(self, agent: _Agent, t: float) -> None:
        if agent.snake_drv is not None and agent.snake_drv.motion is not None:
            snake = self._snakes[agent.name]
            first, offsets, pos, vel = agent.snake_drv.points(t, self._horizon,
                                                              self._point_period)
            self._send(snake, self._epoch_ns + first, offsets, pos, vel)
        elif agent.legged is not None and agent.legged.motion is not None:
            for name in agent.snakes:
                first, offsets, pos, _ = agent.legged.points(name, t, self._horizon,
                                                             self._point_period)
                self._send(self._snakes[name], self._epoch_ns + first, offsets, pos, None)

    def _odometry(self, agent: _Agent, ns: int, t: float) -> None:
        """Publish /<agent>/odom: the agent's own estimate (never ground truth), for the
        agents the mode allows (the snakes apart, or the quadruped joined)."""
        joined = self._modes is not None and len(self._snake_names) == 2 and all(
            self._modes.get(s) == "quadruped" for s in self._snake_names)
        if (agent.name == QUADRUPED) != joined:
            return
        before = agent.pose.copy()
        if agent.snake_drv is not None and agent.snake_drv.motion is not None:
            agent.pose = agent.snake_drv.odometry(t)
        elif agent.legged is not None and agent.legged.motion is not None:
            for name in agent.snakes:
                self._snakes[name].states.take()
            if all(self._snakes[s].measured is not None for s in agent.snakes):
                agent.pose = agent.legged.odometry(
                    t, {s: self._snakes[s].measured for s in agent.snakes})
        dt = t - agent.odom_t if agent.odom_t is not None else 0.0
        vel = drive_ros.body_velocity(before, agent.pose, dt) \
            if agent.odom_t is not None else np.zeros(3)
        agent.odom_t = t
        kind = QUADRUPED if agent.name == QUADRUPED else (
            "biped" if agent.legged is not None and agent.legged.motion is not None
            else "snake")
        agent.cov.add(before, agent.pose, self._noise[kind])
        msg = Odometry()
        msg.header.stamp = Time(nanoseconds=ns).to_msg()
        msg.header.frame_id = self._odom_frame
        msg.child_frame_id = agent.base_frame
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(agent.pose[0]), \
            float(agent.pose[1])
        q = drive_ros.yaw_quaternion(float(agent.pose[2]))
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(vel[0]), float(vel[1])
        msg.twist.twist.angular.z = float(vel[2])
        msg.pose.covariance = agent.cov.pose()
        msg.twist.covariance = agent.cov.twist(dt)
        agent.odom_pub.publish(msg)

    # --- motion --------------------------------------------------------------------------

    def _try_start(self, snake: _Snake) -> bool:
        """Start the pending gait from rest if the clock runs and the pose is known (with a
        start time: the pose of that instant, once its joint states have come)."""
        now = self._now()
        snake.states.take()
        if snake.pending is None or now is None:
            return False
        gait, speed, start_ns = snake.pending
        if start_ns:
            if snake.start_state is None:
                return False
            stamp_ns, pose = snake.start_state
            late = (stamp_ns - start_ns) * 1e-9
            if late > self._point_period:
                self.get_logger().warning(
                    f"{snake.name}: the joint states of {start_ns * 1e-9:.3f} s were gone when "
                    f"this node looked; starting from those {late:.3f} s later")
            t = (stamp_ns - self._epoch_ns) * 1e-9
        else:
            pose = snake.measured if snake.measured is not None else snake.commanded
            if pose is None:
                return False
            t = self._anchor([snake], now[1])
        snake.pending, snake.start_state = None, None
        pose = np.clip(pose, self._lo, self._hi)
        # the blend starts ahead by what a message may lag and still reach the driver
        # before it: the driver holds its setpoint until then, however late that message
        # came (up to the lead), and every later message lies on the same points
        self._begin(snake, gait, speed, t + self._start_lead, pose, np.zeros_like(pose))
        self._publish(snake, now[1])
        return True

    def _begin(self, snake: _Snake, gait: str, speed: float, t: float, p, v) -> None:
        snake.motion = SnakeMotion(snake.name, self._gaits[gait], speed, t, p, v)
        snake.sent_until = None
        snake.gait = gait
        snake.gait_pub.publish(String(data=gait))
        self.get_logger().info(
            f"{snake.name}: blending into {gait} over {snake.motion.blend.duration:.2f} s")

    def _stop(self, snake: _Snake) -> str:
        if snake.legged is not None:
            now = self._now()
            end = snake.legged.stop_at_rest(now[1] if now else snake.legged.t0)
            left = max(0.0, end - (now[1] if now else end))
            mates = [s for s in self._snakes.values() if s.legged is snake.legged]
            if now is not None:  # the plan now ends at the rest pose: replace the one sent
                for s in mates:
                    self._publish(s, now[1])
            who = " and ".join(s.name for s in mates)
            return f"{who}: {snake.gait} stops at its next double support, in {left:.1f} s"
        if snake.motion is None:
            if snake.pending is not None:
                snake.pending = None
                return f"{snake.name} stopped (its pending start is cancelled)"
            return f"{snake.name} already stopped"
        now = self._now()
        if now is not None:
            # where the driver's setpoint is now: the curve at its clock (a review: on this
            # node's lagging clock the hold lay 0.375 rad behind the joints, and was refused)
            snake.states.take()
            pose, _ = snake.motion.state(self._anchor([snake], now[1]))
            # stamp 0: the driver holds it from its own now (a stamp of the gait's now,
            # a point at 0 s, would end in the past on the driver's clock: refused)
            self._send(snake, 0, [0], pose[None, :], np.zeros((1, len(pose))))
        snake.motion = None
        snake.gait = "stop"
        snake.gait_pub.publish(String(data="stop"))
        return f"{snake.name} stopped; holding its pose"

    def _publish(self, snake: _Snake, t: float) -> None:
        """The plan from the last point of its grid at or before ``t`` (its start, if that
        lies ahead), stamped with that point's time: every message of a stream carries
        the same points, so what the driver plays does not depend on when they came."""
        if snake.legged is not None:
            first, offsets, pos, _ = snake.legged.points(snake.name, t, self._horizon,
                                                         self._point_period)
            vel = None  # positions only: the driver interpolates linearly, so a keyframe
            # that ends on a joint limit is never overshot between points (a Hermite may)
        else:
            first, offsets, pos, vel = snake.motion.points(t, self._horizon, self._point_period)
        if snake.sent_until is not None and t > snake.sent_until + self._point_period:
            self.get_logger().warning(
                f"{snake.name}: the last trajectory ran out {t - snake.sent_until:.2f} s ago "
                "(this node fell behind by more than the horizon): the driver held its last "
                "point meanwhile", throttle_duration_sec=5.0)
        snake.sent_until = (first + offsets[-1]) * 1e-9
        self._send(snake, self._epoch_ns + first, offsets, pos, vel)

    def _send(self, snake: _Snake, ns: int, times_ns, pos, vel) -> None:
        """Publish the points at ``times_ns`` (ns after stamp ``ns``; 0: the driver's now)."""
        try:
            check_within_limits(pos)  # true by construction; never publish outside
        except ValueError as e:
            self.get_logger().error(f"{snake.name}: not publishing, {e}; stopping the gait")
            snake.motion, snake.pending, snake.legged, snake.gait = None, None, None, "stop"
            snake.gait_pub.publish(String(data="stop"))
            return
        msg = JointTrajectory()
        msg.header.stamp = Time(nanoseconds=ns).to_msg()
        msg.joint_names = list(snake.joints)
        for i, (dt_ns, p) in enumerate(zip(times_ns, pos)):
            sec, nanosec = divmod(int(dt_ns), 10**9)
            msg.points.append(JointTrajectoryPoint(
                positions=[float(x) for x in p],
                velocities=[] if vel is None else [float(x) for x in vel[i]],
                time_from_start=Duration(sec=sec, nanosec=nanosec),
            ))
        snake.traj_pub.publish(msg)
        snake.commanded = np.array(pos[0], dtype=float)


def main(args=None) -> int:
    return node_glue.main(GaitNode, args, name=NODE_NAME, what="bad configuration",
                          exit_code=2)


if __name__ == "__main__":
    sys.exit(main())
