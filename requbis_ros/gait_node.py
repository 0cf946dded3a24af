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

Parameters (read at start): ``snakes``, ``publish_period``, ``horizon``, ``point_period``,
``start_lead`` (s from the start pose to the blend: what the first message may lag),
``max_speed`` (0: derived per gait from the velocity limits; > 0: also at most this) and
``gaits.<gait>.<key>`` as in config/gaits.yaml. The installed config/gaits.yaml (or the
repository's, when not installed) is the base layer; parameter overrides (params files,
``-p``) replace it key by key. A bad configuration exits with status 2 and the reason.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import re
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
import yaml
from builtin_interfaces.msg import Duration
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from requbis_msgs.msg import ModeState
from requbis_msgs.srv import SetGait
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from requbis_ros.core import biped, creep, model
from requbis_ros.core import keyframes as kf
from requbis_ros.core import quadruped as qd
from requbis_ros.core.echo import show
from requbis_ros.core.gait_motion import (
    LeggedGait,
    LeggedMotion,
    SnakeMotion,
    check_within_limits,
    max_speed,
)
from requbis_ros.core.gaits import GaitError, SinusoidGait, load_gaits
from requbis_ros.core.peers import HEARTBEAT
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

NODE_NAME = "gait"
# joint states: the newest half second (at 120 Hz), taken when a start needs them (a start
# time needs the states of its instant, however long this node took to look)
STATES_QOS = QoSProfile(depth=60, reliability=ReliabilityPolicy.BEST_EFFORT)
STOP_WORDS = ("", "stop")
MAX_CYCLE_TIME = 3600.0  # s: a speed at which one cycle takes longer is refused
MAX_START_AHEAD = 3600.0  # s a start time may lie ahead of the clock
# legged gaits: the mode their snakes must be in (when a mode manager publishes /mode_state)
LEGGED = {"biped_walk": "biped", "quadruped_creep": "quadruped"}
DEFAULTS = {
    "snakes": ["snake_a", "snake_b"],
    "publish_period": 0.1,
    "horizon": 1.0,
    "point_period": 0.05,
    "start_lead": 0.3,
    "max_speed": 0.0,
}
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def plan_legged(name: str):
    """The keyframes of a legged gait (run in a worker process: seconds of model work)."""
    if name == "biped_walk":
        # (entry: step 0 from the stance, the 2-step cycle); steps=1 for both: one IK
        return (biped.walk_sequence(biped.WalkParams(steps=1))[0],
                biped.walk_cycle(biped.WalkParams(steps=1))[1])
    # two strides: the second mirrors the leg order (the drift cancels)
    return creep.creep_sequence(creep.CreepParams(), strides=2)[0]


def _plan_worker(conn) -> None:
    """The planning process: sends (gait, plan or the exception) for every legged gait.
    A Ctrl-C in the terminal reaches the whole process group: the node stops this process
    (a daemon) itself, so it ignores SIGINT rather than print a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in LEGGED:
        try:
            conn.send((name, plan_legged(name)))
        except Exception as e:  # noqa: BLE001 - the node reports it
            conn.send((name, RuntimeError(str(e))))
    conn.close()


class ConfigError(Exception):
    """The node's parameters are unusable; the message says why."""


def default_params_file() -> str | None:
    """The installed share/requbis_ros/config/gaits.yaml, else the repository's, else None."""
    try:
        from ament_index_python.packages import get_package_share_directory

        path = os.path.join(get_package_share_directory("requbis_ros"), "config", "gaits.yaml")
        if os.path.isfile(path):
            return path
    except (ImportError, LookupError, ValueError, OSError):
        pass
    repo = Path(__file__).resolve().parents[1] / "config" / "gaits.yaml"
    return str(repo) if repo.is_file() else None


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def read_params_file(path: str) -> dict:
    """Flat {name: value} of this node's section (``gait`` or ``/**``) of a params file."""
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read {path}: {e}") from e
    params = {}
    for key in ("/**", NODE_NAME, "/" + NODE_NAME):
        section = data.get(key) if isinstance(data, dict) else None
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            params.update(_flatten(section["ros__parameters"]))
    return params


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
    states: LatestMessage | None = None  # joint_states, taken when a start needs the pose
    commanded: np.ndarray | None = None  # last commanded positions


class GaitNode(Node):
    def __init__(self, **kwargs):
        super().__init__(
            NODE_NAME, automatically_declare_parameters_from_overrides=True, **kwargs
        )
        self._declare_base_layer()
        self._read_config()
        self._epoch_ns: int | None = None
        self._last_t: float | None = None
        self._lo, self._hi = model.joint_limits()

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._snakes: dict[str, _Snake] = {}
        for name in self._snake_names:
            s = _Snake(
                name=name,
                joints=model.joint_names(name),
                traj_pub=self.create_publisher(JointTrajectory, f"/{name}/joint_trajectory", 10),
                gait_pub=self.create_publisher(String, f"/{name}/gait", latched),
            )
            # taken when a start needs the pose, not each of the driver's ticks (an
            # executor wake-up per joint state would cost this node a core at 120 Hz)
            s.states = LatestMessage(self.create_subscription(
                JointState, f"/{name}/joint_states", self._joint_states_cb(s), STATES_QOS,
                callback_group=ManualCallbackGroup()))
            s.gait_pub.publish(String(data="stop"))
            self._snakes[name] = s

        self._modes: dict[str, str] | None = None  # from /mode_state, once one arrives
        self.create_subscription(ModeState, "/mode_state", self._on_mode_state, latched)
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
            f"ready: snakes {self._snake_names}, gaits {list(self._gaits)}; "
            f"max speed {limits}; /set_gait to start one")

    # --- configuration -------------------------------------------------------------------

    def _declare_base_layer(self) -> None:
        base = dict(DEFAULTS)
        path = default_params_file()
        if path is not None:
            base.update(read_params_file(path))
        for name, value in base.items():
            if not self.has_parameter(name):
                try:
                    self.declare_parameter(name, value)
                except Exception as e:  # noqa: BLE001 - rclpy raises several types here
                    raise ConfigError(f"{path or 'defaults'}: parameter {name}: {e}") from e

    def _read_config(self) -> None:
        def get(name):
            return self.get_parameter(name).value

        snakes = get("snakes")
        if isinstance(snakes, str):
            snakes = [snakes]
        snakes = list(snakes or [])
        if not snakes:
            raise ConfigError("parameter snakes is empty")
        bad = [s for s in snakes if not isinstance(s, str) or not _NAME_RE.match(s)]
        if bad:
            raise ConfigError(f"parameter snakes: invalid snake names {bad}")
        if len(set(snakes)) != len(snakes):
            raise ConfigError(f"parameter snakes has duplicates: {snakes}")
        self._snake_names = snakes

        def positive(name):
            v = get(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"parameter {name} must be a positive number, got {v!r}")
            return float(v)

        self._publish_period = positive("publish_period")
        self._horizon = positive("horizon")
        self._point_period = positive("point_period")
        if self._horizon <= self._publish_period:
            raise ConfigError(
                f"horizon ({self._horizon} s) must exceed publish_period "
                f"({self._publish_period} s), or the driver runs out of trajectory")
        if self._point_period > self._horizon:
            raise ConfigError(f"point_period ({self._point_period} s) exceeds horizon")
        self._start_lead = positive("start_lead")
        cap = get("max_speed")
        if isinstance(cap, bool) or not isinstance(cap, (int, float)) or not math.isfinite(cap) \
                or cap < 0:
            raise ConfigError(f"parameter max_speed must be >= 0 (0: from the velocity limits), "
                              f"got {cap!r}")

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
        fixed = set(DEFAULTS) | {"use_sim_time"}  # (the gaits' times run on the start's clock)
        for p in params:
            if p.name in fixed or p.name.startswith("gaits."):
                return SetParametersResult(
                    successful=False, reason=f"{p.name} is read at start; restart the node")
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

    # --- callbacks -----------------------------------------------------------------------

    def _joint_states_cb(self, snake: _Snake):
        def cb(msg: JointState):
            if len(msg.position) != len(msg.name):
                return
            pos = dict(zip(msg.name, msg.position))
            if all(j in pos for j in snake.joints):
                q = np.array([pos[j] for j in snake.joints], dtype=float)
                if np.all(np.isfinite(q)):
                    snake.measured = q
                    start = snake.pending[2] if snake.pending else 0
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    if start and snake.start_state is None and stamp >= start:
                        snake.start_state = (stamp, q)

        return cb

    def _plan_legged(self) -> None:
        """Plan the legged gaits (seconds of inverse kinematics and model checks) in a
        daemon process, so that this node's timers keep their rate (a thread would hold
        the GIL) and a SIGINT does not wait for it; a request before its plan is ready is
        refused with the reason."""
        ctx = multiprocessing.get_context("spawn")  # no fork of a process running rclpy
        receiver, sender = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_plan_worker, args=(sender,), name="plan_legged", daemon=True)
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

    def _mode_refusal(self, snake: str, gait: str) -> str | None:
        """Why ``gait`` may not start on ``snake`` in the mode the mode manager reports."""
        if self._modes is None:
            return None  # no mode manager: the user knows what the robot is doing
        need = LEGGED.get(gait, "snake")
        have = self._modes.get(snake)
        if have is None or have == need:
            return None
        return f"{snake} is in mode {have!r}; {gait} needs mode {need!r} (/set_mode)"

    def _on_set_gait(self, req: SetGait.Request, res: SetGait.Response) -> SetGait.Response:
        start_ns = req.start.sec * 1_000_000_000 + req.start.nanosec
        res.success, res.message = self._set_gait(req.snake, req.gait, req.speed, start_ns)
        at = f" at {start_ns * 1e-9:.3f} s" if start_ns else ""
        text = (f"/set_gait {show(req.snake)} {show(req.gait)} {req.speed:g}{at}: "
                f"{res.message}")
        # (rclpy refuses one call site logging at two severities)
        if res.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        return res

    def _set_gait(self, snake_name: str, gait: str, speed: float,
                  start_ns: int = 0) -> tuple[bool, str]:
        snake = self._snakes.get(snake_name)
        if snake is None:
            return False, f"unknown snake {show(snake_name)}; known: {', '.join(self._snakes)}"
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
            motion = LeggedMotion(g, speed, now[1], {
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
        now = self._now()
        if now is None:
            return
        _, t = now
        if self._last_t is not None and t < self._last_t:
            jump = t - self._last_t
            self.get_logger().warning(f"clock jumped back {-jump:.3f} s; gaits continue")
            for s in self._snakes.values():
                if s.motion is not None:
                    s.motion.shift(jump)
            for legged in {id(s.legged): s.legged for s in self._snakes.values()
                           if s.legged is not None}.values():
                legged.shift(jump)
        self._last_t = t
        for s in self._snakes.values():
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
            t = now[1]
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
            pose, _ = snake.motion.state(now[1])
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
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = GaitNode()
        rclpy.spin(node)
    except ConfigError as e:
        print(f"gait: bad configuration: {e}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
