"""What every node of the suite shares: QoS profiles, ConfigError, the parameter tables,
the ``main`` of a node.

The parameter table of each node (:data:`PARAMETERS`, node -> parameter name ->
:class:`Param`) is the one home of its parameters: type, default, description, range,
and whether it may change at runtime. A node class with :class:`TableNode` among its
bases declares them all in one style (:meth:`TableNode.declare_table`: a
ParameterDescriptor with the description and the range as text; numbers dynamically
typed, so that ``-p rate:=50`` is a float) and checks each value against its range
(:class:`ConfigError` with the reason). A parameter not marked ``runtime`` is read at
start: :meth:`TableNode.check_changes` refuses a change of it at runtime, with the
reason. ``ros2 param describe`` shows each range as a FloatingPointRange /
IntegerRange; the node checks it itself, in its words (a range in the stored descriptor
would be checked by rclpy first, in its own).

The config/*.yaml params files give these parameters too; test/test_node_glue.py checks
that they name only parameters of the tables, with their types, and the tables'
defaults (bar the deliberate deployment settings it lists).

    python -m requbis_ros.node_glue --markdown driver   # the table as Markdown rows
"""

from __future__ import annotations

import argparse
import copy
import faulthandler
import gc
import math
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from requbis_ros.backends.base import ATTACHMENT_TIMEOUT
from requbis_ros.core.echo import show
from requbis_ros.core.model import N_LINKS
from requbis_ros.core.peers import HEARTBEAT
from requbis_ros.core.urdf import SNAKES

PACKAGE = "requbis_ros"
# every node process writes its threads' Python stacks to stderr on this signal and runs
# on (main); bringup sends it to a child that did not stop before it kills it
STACKS_SIGNAL = signal.SIGUSR1

# bringup starts the nodes after the sim only once the sim has said it runs alone on the
# domain: the sim writes a byte to the pipe whose write end this variable names
READY_FD_ENV = "REQUBIS_READY_FD"


def signal_ready() -> None:
    """Tell a waiting bringup (READY_FD_ENV) that this node is up; a no-op without one."""
    fd = os.environ.pop(READY_FD_ENV, "")
    if fd.isdigit():
        try:
            os.write(int(fd), b"1")
            os.close(int(fd))
        except OSError:
            pass  # bringup is gone

# -- QoS -------------------------------------------------------------------------------

#: a latched topic: its last message, also for a late subscriber
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: the newest message of a stream only
LATEST = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
#: every message, one waiting (the sim's servo states and commands)
RELIABLE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


def sim_bus(snake: str) -> str:
    """The namespace of a snake's sim bridge (the sim's servo states, goals, torque and
    rack: what the TTL bus is on the robot). Hidden (a name part starting with ``_``): no
    interface of the suite, so the recorder and the live view leave it out as rosbag2's
    ``record -a`` does, and a bag of a simulated run has the topics of a real one."""
    return f"/{snake}/_sim"


class ConfigError(ValueError):
    """The node's parameters are unusable; the message says why."""


def config_path(name: str) -> str | None:
    """The installed share/requbis_ros/config/<name> (a file or directory), else the
    repository's, else None."""
    try:
        from ament_index_python.packages import get_package_share_directory

        path = os.path.join(get_package_share_directory(PACKAGE), "config", name)
        if os.path.exists(path):
            return path
    except (ImportError, LookupError, ValueError, OSError):
        pass
    repo = Path(__file__).resolve().parents[1] / "config" / name
    return str(repo) if repo.exists() else None


def as_number(name: str, value):
    """A float parameter (or list of floats) given as int or float; ValueError otherwise."""
    try:
        if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
            return [as_number(name, v) for v in value]
        if isinstance(value, (bool, str)):  # (float() would take "90")
            raise TypeError
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name} must be a number (or a list of numbers), "
                         f"got {show(value)}") from None


# -- parameter tables ------------------------------------------------------------------

NUMBER_TYPES = ("double", "double[]")  # dynamically typed: an int is taken as a float
TYPES = {bool: "bool", int: "int", float: "double", str: "string"}


@dataclass(frozen=True)
class Param:
    """One parameter of a node. ``low`` / ``high``: its range (``low_open``: ``low`` itself
    is refused); ``runtime``: it may change while the node runs (else it is read at
    start and a change is refused, with ``why`` if given). A name with ``<...>`` in it
    is a family (``<snake>.spawn``): the node declares its members itself
    (:meth:`TableNode.declare_member`). ``type``: from the default unless given
    (``any``: dynamically typed, the node checks)."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    runtime: bool = False
    why: str = ""
    type: str = ""
    choices: tuple = ()  # the values a string (or each item of a list) may take
    topics: bool = False  # a list of absolute topic names ('' items ignored)

    @property
    def kind(self) -> str:
        if self.type:
            return self.type
        d = self.default
        if isinstance(d, (list, tuple)):
            return f"{TYPES[type(d[0])]}[]"
        return TYPES[type(d)]

    @property
    def family(self) -> bool:
        return "<" in self.name

    @property
    def bounded(self) -> bool:
        return self.low is not None or self.high is not None

    def range_text(self) -> str:
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"<= {self.high:g}")
        return " and ".join(parts)

    def check(self, value):
        """``value`` as the node uses it (numbers as floats), within the range; ValueError
        with the reason."""
        if value is None and self.kind.endswith("[]"):
            value = []  # `-p name:=[]`: an empty list has no type in ROS, so no value
        if self.topics:
            from rclpy.exceptions import InvalidTopicNameException
            from rclpy.validate_full_topic_name import validate_full_topic_name

            for t in value:
                try:
                    if t:
                        validate_full_topic_name(t)
                except InvalidTopicNameException as e:
                    raise ValueError(f"parameter {self.name}: {t!r} is not an absolute "
                                     f"topic name (as /snake_a/joint_states): "
                                     f"{str(e).splitlines()[0]}") from None
        if self.kind in NUMBER_TYPES:
            value = as_number(self.name, value)
            if isinstance(value, list) and self.kind == "double":
                raise ValueError(f"parameter {self.name} must be a number, got {show(value)}")
            if isinstance(value, float) and not math.isfinite(value) and self.bounded:
                raise ValueError(f"parameter {self.name} must be a finite number, "
                                 f"got {show(value)}")
        # a node that declares from its overrides (the gait node) gets the override's type
        if self.kind == "int" and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"parameter {self.name} must be an integer, got {show(value)}")
        if self.kind == "bool" and not isinstance(value, bool):
            raise ValueError(f"parameter {self.name} must be true or false, got {show(value)}")
        if isinstance(value, (int, float)) and not isinstance(value, bool) and (
                (self.low is not None and (value < self.low or
                                           (self.low_open and value == self.low)))
                or (self.high is not None and value > self.high)):
            raise ValueError(f"parameter {self.name} must be {self.range_text()}, "
                             f"got {value:g}")
        if self.choices:
            many = isinstance(value, (list, tuple)) or hasattr(value, "tolist")
            items = list(value) if many else [value]
            if not items or any(v not in self.choices for v in items) or (
                    len(set(map(str, items))) < len(items)):
                raise ValueError(
                    f"parameter {self.name} must be " + ("a list of distinct names of "
                    if many else "one of ") + f"{list(self.choices)}, got {show(value)}")
        return value

    def descriptor(self):
        """Its ParameterDescriptor: the description, the range as text, read at start or
        changeable (the range as numbers only in ``describe``: :class:`TableNode`)."""
        from rcl_interfaces.msg import ParameterDescriptor

        notes = [self.range_text()] if self.bounded else []
        notes.append("changeable at runtime" if self.runtime else "read at start")
        return ParameterDescriptor(
            description=self.description, additional_constraints="; ".join(notes),
            dynamic_typing=self.kind in NUMBER_TYPES or self.kind == "any")

    def describe_range(self, d) -> None:
        """Give the descriptor ``d`` the range as an IntegerRange or FloatingPointRange."""
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange

        if self.kind == "int":
            big = 2 ** 63 - 1
            d.integer_range = [IntegerRange(
                from_value=-big if self.low is None else int(self.low),
                to_value=big if self.high is None else int(self.high))]
        else:
            d.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if self.low is None else float(self.low),
                to_value=math.inf if self.high is None else float(self.high))]

    def markdown_row(self) -> str:
        default = "" if self.default is None else f"`{_yaml_text(self.default)}`"
        text = self.description + ("" if not self.runtime else " (changeable at runtime)")
        rng = self.range_text()
        return (f"| `{self.name}` | {self.kind} | {default} | {rng and f'`{rng}`'} | "
                f"{text.replace('|', '/').replace('<', '&lt;')} |")  # no HTML tag


def _yaml_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value) if value == "" else value
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_text(v) for v in value) + "]"
    return repr(value) if isinstance(value, float) else str(value)


def _table(*params: Param) -> dict[str, Param]:
    return {p.name: p for p in params}


_POSITIVE = {"low": 0.0, "low_open": True}
_DYNAMIXEL = [  # the dynamixel backend's, given to it as options (the driver's others too)
    Param("port", "/dev/ttyUSB0", "dynamixel: serial port of the bus adapter"),
    Param("baud_rate", 1_000_000, "dynamixel: bus rate in bps"),
    Param("servos", "", "dynamixel: servo table YAML ('' = config/servos.yaml)"),
    Param("latency_timer", 16.0, "dynamixel: USB latency (ms) the timeouts assume (1 with "
          "the FTDI udev rule)"),
    Param("return_delay_time", 0, "dynamixel: wanted return delay (2 us units)"),
    Param("status_return_level", 2, "dynamixel: wanted status return level (1 or 2)"),
    Param("set_servo_settings", True, "dynamixel: write those two when they differ"),
    Param("ping_retries", 3, "dynamixel: PINGs per servo at configure"),
    Param("read_retries", 1, "dynamixel: re-reads of a damaged reply per cycle; also the "
          "retries of each exchange when a servo is activated or comes back"),
    Param("drop_after", 3, "dynamixel: missed cycles before a servo is dropped"),
    Param("reprobe_period", 1.0, "dynamixel: s between PINGs of a dropped servo"),
    Param("reconnect_max_backoff", 2.0, "dynamixel: longest wait between reconnects (s)"),
    Param("busy_wait", 0.0, "dynamixel: us of polling before a reply is due (0 = off)"),
    Param("attachment_port", "", "dynamixel: attachment board port ('' = none)"),
    Param("attachment_timeout", ATTACHMENT_TIMEOUT, "wall s for a rack motion (sim: for the "
          "sim's answer)"),
]
#: the live view's: below the sim's and the drivers' (0), so that a viewer never delays a
#: control tick (not the gait node's nor the mode manager's: their trajectories must reach
#: the drivers before they start; docs/DESIGN.md, "CPU priority")
_NICE = Param("nice", 10, "CPU niceness of the process, 0..19 (the sim and the drivers run "
              "at 0); a process that leads its own session (bringup starts every node so) "
              "sets its scheduling autogroup's", low=0, high=19,
              why="it is applied at start")
#: the control loop's (the sim's and the drivers'): a real-time priority, as ros2_control's
#: controller manager takes for its loop (its thread_priority, 50), so that no other
#: process on the machine delays a tick (docs/DESIGN.md, "CPU priority")
_PRIORITY = Param("thread_priority", 50, "SCHED_FIFO priority of the control loop's "
                  "thread and the middleware's (not the executor's), 1..98; 0 = the normal "
                  "scheduler. Needs CAP_SYS_NICE or an "
                  "rtprio limit (docs/real_robot.md); without it a warning and the normal "
                  "scheduler", low=0, high=98, why="it is applied at start")
_TAP = [  # the recorder's and the live view's
    Param("exclude", [""], "topics not to take (absolute names)", topics=True),
    Param("include_hidden", False, "also take the hidden topics (a name part starting with "
          "_: the sim bridge's /<snake>/_sim/*, 120 Hz each way), as rosbag2's "
          "--include-hidden-topics"),
    Param("snakes", list(SNAKES), "snakes whose TF is made", choices=SNAKES),
    Param("tf_rate", 50.0, "TF per joint-state second without ground truth", **_POSITIVE),
    Param("best_effort", False, "take topics that are not latched best effort: the "
          "publishers then keep no acknowledgements for this reader, but big messages "
          "(UDP fragments) are lost when it falls behind; false: reliable when every "
          "publisher is, as rosbag2 does"),
]

PARAMETERS: dict[str, dict[str, Param]] = {
    "driver": _table(
        Param("snake", "snake_a", "URDF prefix of the snake", choices=SNAKES),
        Param("backend", "sim", "servo backend: sim, dynamixel"),
        Param("rate", 100.0, "control ticks per second (dynamixel; the sim's states pace "
              "the sim backend)", **_POSITIVE),
        Param("autostart", True, "configure and activate at start"),
        Param("diagnostics_rate", 1.0, "/diagnostics messages per wall s", **_POSITIVE),
        Param("connect_timeout", 10.0, "s to wait for the backend to open", **_POSITIVE),
        Param("state_timeout", 2.0, "sim: s without a state from the sim that is an error",
              **_POSITIVE),
        Param("sim_identity", "", "sim: the identity of the sim to follow (the frame id of "
              "its states); '' = the first heard, and after it fell silent for state_timeout "
              "the next"),
        Param("watchdog_timeout", 0.2, "s between two ticks, on the driver's clock and the "
              "wall clock both, after which the running trajectory is dropped",
              runtime=True, **_POSITIVE),
        _PRIORITY,
        *_DYNAMIXEL),
    "gait": _table(
        Param("snakes", ["snake_a", "snake_b"], "snakes the node plays gaits for (a list, "
              "or one name)", type="any"),
        Param("publish_period", 0.1, "s between trajectory messages", **_POSITIVE),
        Param("horizon", 1.0, "s of motion in each message (must exceed publish_period)",
              **_POSITIVE),
        Param("point_period", 0.05, "s between the points of a message", **_POSITIVE),
        Param("start_lead", 0.3, "s from the start pose to the blend (the first message's "
              "lag)", **_POSITIVE),
        Param("max_speed", 0.0, "speed cap; 0: per gait, the speed at which the fastest "
              "joint reaches its velocity limit", low=0.0),
        Param("cmd_vel_timeout", 0.5, "s without a cmd_vel after which the drive stops",
              **_POSITIVE),
        Param("drive_linear", "crawl", "the snake drive's gait for linear.x: crawl, "
              "undulation"),
        Param("drive_lateral", "roll", "the snake drive's gait for linear.y: roll"),
        Param("odom_frame", "odom", "frame of the drive's odometry"),
        Param("plan_cache_dir", "", "where the legged gaits' checked plans are kept across "
              "runs ('' = $ROS_HOME/requbis_ros/plans, ROS_HOME defaulting to ~/.ros; "
              "'none' = not kept)"),
        Param("gaits.<gait>.<key>", None, "a snake gait's parameter; the gaits of "
              "config/gaits.yaml are the base layer", type="any")),
    "mode_manager": _table(
        Param("snakes", ["snake_a", "snake_b"], "the two snakes", choices=SNAKES,
              why="the snakes and their topics are made at start"),
        Param("initial_mode", "snake", "what the snakes are when it starts",
              why="it is the mode at start"),
        Param("settle_time", 0.5, "s held after a keyframe sequence before its end is "
              "checked", low=0.0, high=60.0, runtime=True),
        Param("tracking_tolerance_deg", 10.0, "joint error at the end of a sequence that is "
              "a failure", high=180.0, runtime=True, **_POSITIVE),
        Param("fall_tilt_deg", 45.0, "body off the model's stance (sim ground truth): a "
              "fall", high=90.0, runtime=True, **_POSITIVE),
        Param("upright_tilt_deg", 30.0, "a snake rolled more onto its side is refused to "
              "rise (sim)", high=90.0, runtime=True, **_POSITIVE),
        Param("joint_state_timeout", 1.0, "s (of node and wall clock both) without joint "
              "states: driver gone", high=60.0, runtime=True, **_POSITIVE),
        Param("peer_timeout", 1.5, "s (wall) without /clock or the gait node's heartbeat: "
              "gone (at least two heartbeats)", low=2 * HEARTBEAT, high=60.0, runtime=True),
        Param("service_timeout", 10.0, "s (wall) for /set_gait and /<snake>/set_attachment "
              "answers", high=600.0, runtime=True, **_POSITIVE),
        Param("point_period", 0.05, "s between the points of a keyframe trajectory",
              high=1.0, runtime=True, **_POSITIVE),
        Param("lead_time", 0.3, "s (node clock) from publishing a trajectory to its start: "
              "what a message may lag and still reach the drivers before it", low=0.0,
              high=10.0, runtime=True),
        Param("stability_rate", 2.0, "Hz of /<snake>/stability (up to 50 ms of model a "
              "snake); 0 = off", low=0.0, high=50.0, runtime=True),
        Param("keyframe_dir", "", "keyframe directory ('' = the installed "
              "config/keyframes)", why="the keyframes are loaded from it at start")),
    "sim": _table(
        Param("gui", False, "open the PyBullet GUI (needs a display)"),
        Param("physics_rate", 240.0, "physics steps per sim second", low=20.0, high=10000.0),
        # at least 20: a tick at most 50 ms, a quarter of the drivers' watchdog_timeout
        Param("servo_rate", 120.0, "servo states (control periods) per sim second; "
              "physics_rate / servo_rate must be whole", low=20.0, high=1000.0),
        Param("clock_rate", 20.0, "/clock messages per sim second", **_POSITIVE),
        Param("real_time_factor", 1.0, "sim seconds per wall second; 0 = as fast as "
              "possible", low=0.0),
        Param("lockstep", True, "step on only when every driver has answered"),
        Param("lockstep_timeout", 1.0, "wall s to wait for a driver's answer", **_POSITIVE),
        replace(_PRIORITY, description=_PRIORITY.description + "; only when paced at "
                "real time or slower (0 < real_time_factor <= 1) without the GUI: a faster "
                "sim is a batch job"),
        Param("attachment_timeout", 3.0, "sim s for the rack's joint to form or go",
              **_POSITIVE),
        Param("snakes", list(SNAKES), "URDF prefixes of the snakes", choices=SNAKES),
        Param("wait_for_drivers", None, "snakes whose drivers must take part before the "
              "first step (none: step at once)", type="string[]"),
        Param("ground_truth_rate", 50.0, "ground-truth poses per sim s; 0 = off", low=0.0),
        Param("lateral_friction", [0.5] * N_LINKS, "friction coefficient per link (8) or "
              "for all (1)"),
        Param("anisotropic_friction", [1.0, 1.0, 1.0], "friction scale along link x, y, z: "
              "3 values or 8 x 3"),
        Param("self_collision", True, "links of a snake collide"),
        Param("record_dir", "", "write rendered frames here; '' = off"),
        Param("record_fps", 5.0, "rendered frames per sim second (> 0 when recording)"),
        Param("record_size", [360, 240], "[width, height] of the frames"),
        Param("discovery_wait", 3.0, "s to look for another sim on this ROS domain at start",
              low=0.0),
        Param("identity", "", "this sim's identity: the frame id of its joint states, which "
              "its drivers' goals must carry ('' = a random one; bringup gives its drivers "
              "and its sim one)"),
        Param("<snake>.spawn", None, "[x, y, z, yaw] of <snake>_link_0 at start (default: "
              "side by side)", type="double[]")),
    "recorder": _table(
        Param("dir", "", "bag directory (created; must not hold a bag); required"),
        Param("name", "run", "bag file name without .mcap"),
        Param("chunk_period", 1.0, "wall s between chunks", **_POSITIVE),
        Param("chunk_bytes", 1_000_000, "bytes of messages per chunk"),
        Param("compression", "zstd", "chunk compression: zstd, lz4, none"),
        Param("batch_period", 0.05, "wall s between takes", **_POSITIVE),
        Param("depth", 500, "messages kept per topic between takes", low=1),
        *_TAP,
        Param("tf", True, "make /tf, /tf_static, /robot_description"),
        Param("diagnostics_period", 1.0, "wall s between diagnostics", **_POSITIVE)),
    "live_view": _table(
        Param("host", "127.0.0.1", "address to serve on (0.0.0.0: other machines too)"),
        Param("port", 8765, "WebSocket port", low=0, high=65535),
        Param("batch_period", 0.05, "wall s between takes", **_POSITIVE),
        Param("depth", 100, "messages kept per topic between takes", low=1),
        _NICE,
        *_TAP),
}


def find(table: str, name: str) -> Param | None:
    """The parameter of ``table`` that ``name`` is (also a member of one of its families)."""
    params = PARAMETERS[table]
    if name in params:
        return params[name]
    for p in params.values():
        if p.family and re.fullmatch(re.sub(r"<[^>]*>", r"[^.]+", re.escape(p.name)), name):
            return p
    return None


def set_niceness(nice: int) -> str:
    """Every thread of this process at niceness ``nice`` (threads started later inherit
    it) and, when the process leads its own session, its scheduling autogroup too: with
    autogroups (Linux's default) the kernel shares the CPU between sessions first, so a
    thread's niceness only orders it among its own session's. bringup starts every node
    in a session of its own; a node started from a shell shares the shell's autogroup,
    which is left alone. '' when done, else what could not be done (e.g. a niceness
    below the present one, which needs privileges)."""
    problems = []
    for tid in _threads():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except ProcessLookupError:
            pass  # a thread that has ended
        except OSError as e:
            problems.append(f"thread niceness {nice}: {e.strerror}")
            break
    if os.getsid(0) == os.getpid():
        problem = write_autogroup("self", nice)
        if problem:
            problems.append(problem)
    return "; ".join(problems)


IDENTITY = re.compile(r"[A-Za-z0-9_.-]{1,64}")  # a sim's identity (the sim and its drivers)


def steps_per_tick(physics_rate: float, servo_rate: float) -> int:
    """Physics steps per control period of the sim; ValueError unless a whole number
    (the sim's check, which bringup makes before it starts anything)."""
    steps = physics_rate / servo_rate
    if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
        raise ValueError(f"physics_rate / servo_rate must be a whole number of steps, got "
                         f"{physics_rate:g} / {servo_rate:g} = {steps:.3g}")
    return int(round(steps))


def check_identity(name: str, value: str) -> str:
    """``value`` if '' or a sim identity (1-64 of A-Z a-z 0-9 _ . -), else ValueError."""
    if value and not IDENTITY.fullmatch(value):
        raise ValueError(f"{name} must be 1-64 characters of A-Z a-z 0-9 _ . - (or '' for "
                         f"any), got {show(value)}")
    return value


RUNAWAY_SHARE = 0.9  # of one core, over RUNAWAY_WINDOW: a real-time process that spins
RUNAWAY_WINDOW = 2.0  # s (wall)


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def set_thread_priority(node, priority: int, why_not: str = "",
                        window: float = RUNAWAY_WINDOW, this_thread: bool = False) -> bool:
    """SCHED_FIFO ``priority`` for the threads of the control loop; 0, or ``why_not``
    given, leaves the normal scheduler. Logged either way; a refusal (no privilege) is a
    warning, not an error. True when applied.

    Put at it now: every thread that Python's ``threading`` did not start (the
    middleware's: Fast DDS's receive and event threads, which deliver the loop's
    messages; the threads they start later inherit it) and, with ``this_thread``, the
    calling one (the sim's stepping loop). The other Python threads stay at the normal
    scheduler, the executor's above all (it deserialises and checks trajectories of up
    to 10 000 points: seconds of a core in a burst, which must delay nothing); threads
    they start inherit that. A control loop started later takes the priority with
    :func:`realtime_thread`.

    A thread at that priority that never waits would keep its core from every ordinary
    process (two of them, the machine; a thread of the same priority in the same process
    too, so the node could not even stop it): a watchdog thread one priority above
    (:func:`_watch_runaway`) puts every thread back at the normal scheduler, and says so,
    when the real-time threads together use more than RUNAWAY_SHARE of a core over
    ``window`` s (the normal threads' CPU does not count). node_glue.main also goes back
    to the normal scheduler when the node stops."""
    global _priority
    log = node.get_logger()
    if priority <= 0 or why_not:
        if priority > 0:
            log.info(f"parameter thread_priority {priority} not applied: {why_not}")
        return False
    python = {t.native_id for t in threading.enumerate()}
    if this_thread:
        python.discard(threading.get_native_id())
    problem = ""
    for tid in _threads():
        if tid in python:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            pass  # a thread that has ended
        except (OSError, AttributeError) as e:
            problem = getattr(e, "strerror", None) or str(e)
            normal_scheduling()
            break
    if problem:
        log.warning(f"parameter thread_priority {priority}: SCHED_FIFO refused ({problem}): "
                    "the control loop runs at the normal priority, and other processes can "
                    "delay its ticks; give the user an rtprio limit (docs/real_robot.md) or "
                    "set thread_priority 0 to silence this")
        return False
    with _priority_lock:
        _priority = priority
    watchdog = threading.Thread(target=_watch_runaway, args=(log, window), daemon=True,
                                name="rt-watchdog")
    watchdog.start()
    for above in (priority + 1, priority):  # above the loop's, where the limit allows
        try:
            os.sched_setscheduler(watchdog.native_id, os.SCHED_FIFO, os.sched_param(above))
            break
        except OSError:
            continue
    log.info(f"SCHED_FIFO priority {priority} (parameter thread_priority) for the "
             f"middleware's threads{' and this one' if this_thread else ''}; the executor's "
             "at the normal scheduler")
    return True


_priority = 0  # what set_thread_priority applied; 0 once back at the normal scheduler
_priority_lock = threading.Lock()  # realtime_thread against the watchdog's drop


def realtime_thread() -> bool:
    """The calling thread (a control loop started after :func:`set_thread_priority`) at
    the priority that applied; False, and nothing changed, where none did or the process
    is back at the normal scheduler."""
    with _priority_lock:
        if _priority <= 0:
            return False
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_priority))
        except OSError:
            return False
        return True


REALTIME_DROPPED = threading.Event()  # set when _watch_runaway put this process back


def _thread_cpu(tid: int) -> float | None:
    """CPU s a thread of this process has used (None: it has ended)."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:  # ns, as the scheduler counts
            return int(f.read().split()[0]) * 1e-9
    except FileNotFoundError:
        pass
    except (OSError, ValueError, IndexError):
        try:  # a kernel without schedstat: utime + stime in clock ticks
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            pass
    return None


def _realtime_cpu(skip: int) -> dict[int, float]:
    """{tid: CPU s} of this process's threads at a real-time policy, but ``skip``."""
    out = {}
    for tid in _threads():
        try:
            if tid == skip or os.sched_getscheduler(tid) not in (os.SCHED_FIFO, os.SCHED_RR):
                continue
        except OSError:
            continue  # a thread that has ended
        cpu = _thread_cpu(tid)
        if cpu is not None:
            out[tid] = cpu
    return out


def _watch_runaway(log, window: float) -> None:
    """Every ``window`` s, the CPU time over the window of the threads at a real-time
    policy at both of its ends (the watchdog's own aside); more than RUNAWAY_SHARE of a
    core is a loop that does not wait: back to the normal scheduler, said once, and the
    watch ends. The threads at the normal scheduler cannot starve anything: theirs does
    not count."""
    me = threading.get_native_id()
    last = _realtime_cpu(me)
    while True:
        time.sleep(window)
        now = _realtime_cpu(me)
        share = sum(cpu - last[tid] for tid, cpu in now.items() if tid in last) / window
        last = now
        if share > RUNAWAY_SHARE:
            with _priority_lock:
                REALTIME_DROPPED.set()
                normal_scheduling()
            log.error(f"the real-time threads of this process used {share:.0%} of a core "
                      f"for {window:g} s (a loop that does not wait?): every thread is back "
                      "at the normal scheduler, so that the machine's other processes run")
            return


def normal_scheduling() -> None:
    """Every thread of this process at SCHED_OTHER (a no-op where none is real-time); no
    thread takes a real-time priority after this (:func:`realtime_thread`)."""
    global _priority
    _priority = 0
    for tid in _threads():
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass


def write_autogroup(pid, nice: int, wait: float = 2.0) -> str:
    """Set the autogroup niceness of process ``pid`` ('self' or a number); '' when done,
    else why not. Without CAP_SYS_ADMIN the kernel takes one such write every 100 ms,
    machine-wide, and refuses the others with EAGAIN: tried again for up to ``wait`` s."""
    deadline = time.monotonic() + wait
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            if not f.read().strip():
                return ""  # in no autogroup (a cgroup of its own, as in a container)
    except FileNotFoundError:
        return ""  # no autogroups (not Linux, or a kernel without them)
    while True:
        try:
            with open(f"/proc/{pid}/autogroup", "w") as f:
                f.write(str(nice))
            return ""
        except FileNotFoundError:
            return ""  # no autogroups (not Linux, or a kernel without them)
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return (f"autogroup niceness {nice}: the kernel's limit of one change every "
                        f"100 ms (without CAP_SYS_ADMIN) still refused it after {wait:g} s")
            time.sleep(0.05)
        except OSError as e:
            return f"autogroup niceness {nice}: {e.strerror}"


class TableNode:
    """A node mixin (before Node / LifecycleNode in the bases) for a node with a table in
    :data:`PARAMETERS` (``TABLE``, its key): :meth:`declare_table` declares and checks
    them, :meth:`check_changes` judges a change at runtime, and ``describe_parameter``
    gives each with its range as a FloatingPointRange or IntegerRange, which the node
    checks itself, with its reasons (:meth:`Param.check`)."""

    TABLE = ""

    def declare_table(self) -> dict[str, Any]:
        """Declare every parameter of the table (the families are the node's to declare,
        :meth:`declare_member`); {name: checked value}; ConfigError with the reason."""
        values = {p.name: self.declare_member(p)
                  for p in PARAMETERS[self.TABLE].values() if not p.family}
        if "nice" in values:
            problem = set_niceness(values["nice"])
            if problem:
                self.get_logger().warning(f"parameter nice: {problem}")
        unknown = [n for n in getattr(self, "_parameter_overrides", {})
                   if find(self.TABLE, n) is None and not self.has_parameter(n)]
        if unknown:  # rclpy ignores an override nobody declares: say so
            from requbis_ros.core.echo import show_list

            self.get_logger().warning(
                f"unknown parameter(s) {show_list(unknown)} ignored: not parameters of "
                f"{self.TABLE} (docs/parameters.md)")
        return values

    def declare_member(self, p: Param, name: str | None = None, default=None):
        """Declare ``p`` (or its family's member ``name``, with ``default``) and return its
        checked value; ConfigError with the reason. One declared already (from the
        parameter overrides) is declared again with its descriptor, the same value."""
        from rclpy.exceptions import ParameterException
        from rclpy.parameter import Parameter

        name = name or p.name
        default = p.default if default is None else default
        if self.has_parameter(name):
            default = self.get_parameter(name).value
            self.undeclare_parameter(name)
        if default is None and p.kind == "string[]":  # typed, no value: none
            default = Parameter.Type.STRING_ARRAY
        try:
            return p.check(self.declare_parameter(name, default, p.descriptor()).value)
        except (ParameterException, ValueError, TypeError) as e:
            text = str(e)
            raise ConfigError(text if text.startswith("parameter ") else
                              f"parameter {name}: {text}") from None

    def check_changes(self, params) -> dict[str, Any]:
        """{name: checked value} of a change at runtime, or ValueError with the reason for
        the first parameter that is read at start (not ``runtime`` in the table; also
        use_sim_time and the families) or has a value outside its range."""
        out = {}
        for prm in params:
            p = PARAMETERS[self.TABLE].get(prm.name)
            if p is None or not p.runtime:
                why = p.why if p is not None else \
                    "the clock is chosen at start" if prm.name == "use_sim_time" else ""
                why = f" ({why})" if why else ""
                raise ValueError(f"{prm.name[:200]} is read at start{why}; restart the node "
                                 "to change it")
            out[p.name] = p.check(prm.value)
        return out

    def describe_parameter(self, name: str):
        d = super().describe_parameter(name)
        p = find(self.TABLE, name)
        if p is not None and p.bounded:
            d = copy.deepcopy(d)  # not the stored one, which rclpy checks
            p.describe_range(d)
        return d


def markdown(node: str) -> str:
    """``node``'s parameter table as Markdown: a header and one row a parameter."""
    rows = ["| name | type | default | range | description |", "|---|---|---|---|---|"]
    return "\n".join(rows + [p.markdown_row() for p in PARAMETERS[node].values()])


def parameters_page() -> str:
    """docs/parameters.md: every node's table (test_node_glue keeps the page equal to it;
    ``python -m requbis_ros.node_glue --page > docs/parameters.md`` writes it)."""
    parts = ["# Parameters of every node", "",
             "Generated from the tables in `requbis_ros/node_glue.py` (`python -m "
             "requbis_ros.node_glue --page > docs/parameters.md`; a test keeps it equal). "
             "A parameter read at start is refused at runtime with the reason; the "
             "description says which may change at runtime. `config/*.yaml` sets some of "
             "them for the launch (e.g. `connect_timeout: 30` for the drivers in sim)."]
    for node in PARAMETERS:
        parts += ["", f"## `{node}`", "", markdown(node)]
    return "\n".join(parts) + "\n"


# -- main ------------------------------------------------------------------------------

class _StartError(Exception):
    """A node that could not be made (its reason: a ValueError's)."""


def after_sigint(timeout: float = 2.0) -> None:
    """Call on KeyboardInterrupt, before anything of rclpy is torn down: wait (up to
    ``timeout`` s) until rclpy's signal thread has shut the context down.

    At SIGINT that thread triggers every registered SIGINT guard condition (one per
    executor and per SubscriptionWaiter), walking a list that it does not lock, and then
    shuts the contexts down; Python raises KeyboardInterrupt in the main thread as soon as
    the first trigger wakes it. A guard condition destroyed meanwhile (an executor shut
    down) frees that list under the walk: the nodes segfaulted now and then at Ctrl-C
    (faulthandler: no Python thread current, the main thread in Executor.shutdown). Once
    the context is shut down, the walk is over."""
    import rclpy

    deadline = time.monotonic() + timeout
    while rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.002)


def freeze_heap() -> None:
    """Leave the objects made so far (modules, the node, its backend) out of every later
    garbage collection (``gc.freeze``). A full collection of a driver's 42 000 objects of
    its start held the GIL for 110 ms, and the other driver's for 158 ms 27 ms later (their
    allocation counts run in step), in a 60 s busstream run: each control loop, real-time
    priority or not, waited 11-16 ticks. Frozen, a full collection takes 0.4-1.4 ms.
    Call once the node is up; objects made later are collected as before."""
    gc.freeze()


def main(make_node: Callable, args=None, *, name: str, what: str, errors: tuple = (ConfigError,),
         exit_code: int = 1, spin: Callable | None = None, close: Callable | None = None,
         stop=None) -> int:
    """Run a node process: init, ``make_node()``, ``spin(node)`` (default rclpy.spin),
    ``close(node)`` and destroy it however that ended, shut down; the exit code.

    SIGINT / SIGTERM (rclpy's handlers; ``stop``, a threading.Event: handlers that set it
    instead, for a node whose ``spin`` watches it) and an external shutdown end it with
    0, as does an error raised after the context was shut down; one of ``errors`` with
    ``exit_code``, its reason logged as fatal by the logger ``name`` (``<what>: <reason>``);
    any other exception propagates."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.logging import get_logger
    from rclpy.signals import SignalHandlerOptions

    try:  # where a node hangs, on demand (best effort: a stderr without a file, say)
        faulthandler.register(STACKS_SIGNAL, all_threads=True)
    except (AttributeError, ValueError, OSError, RuntimeError):
        pass
    try:
        rclpy.init(args=args, signal_handler_options=(
            None if stop is None else SignalHandlerOptions.NO))
    except Exception as e:  # noqa: BLE001 - e.g. RCLError of a malformed --ros-args
        get_logger(name).fatal(f"{what}: rclpy cannot start with these arguments: {e}")
        return exit_code
    if stop is not None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, frame: stop.set())
    node = None
    code = 0
    try:
        try:
            node = make_node()
        except ValueError as e:  # also rclpy's own, e.g. an empty list for a parameter
            raise _StartError(str(e)) from None
        freeze_heap()
        (spin or rclpy.spin)(node)
    except KeyboardInterrupt:
        after_sigint()
    except ExternalShutdownException:
        pass
    except (_StartError, *errors) as e:
        if rclpy.ok():
            text = str(e)  # bounded: a reason may hold a value given (show() cuts those)
            if len(text) > 1000:
                text = f"{text[:1000]}... ({len(text)} characters)"
            get_logger(name).fatal(f"{what}: {text}")
            code = exit_code
    except Exception:
        if rclpy.ok():
            raise
        # else: SIGINT / SIGTERM shut the context down in the middle: a clean stop
    finally:
        normal_scheduling()  # a shutdown that loops must not hold a core at real time
        if node is not None:
            if close is not None:
                close(node)
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - best effort at exit
                pass
        rclpy.try_shutdown()
    return code


def _cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m requbis_ros.node_glue",
                                 description="The nodes' parameter tables.")
    ap.add_argument("--markdown", metavar="NODE", choices=sorted(PARAMETERS),
                    help="print NODE's parameter table as Markdown")
    ap.add_argument("--page", action="store_true",
                    help="print docs/parameters.md (every node's table)")
    a = ap.parse_args(argv)
    if a.page:
        sys.stdout.write(parameters_page())
    elif a.markdown is not None:
        print(markdown(a.markdown))
    else:
        ap.print_help()
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
