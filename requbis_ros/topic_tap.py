"""Every topic of the graph, serialized, taken in batches: what the recorder and the live
view are fed with.

:class:`TopicTap` finds the topics (``get_topic_names_and_types``, every
``discover_period``) and subscribes to each with ``raw=True`` (the CDR bytes as the
publisher sent them, no deserialization) in a :class:`requbis_ros.waiting.ManualCallbackGroup`:
no executor ever wakes up for them. The owner's loop calls :meth:`TopicTap.take_all`
every batch period (e.g. 50 ms), which takes every message waiting in every subscription
(each rcl take a few microseconds; an executor wake-up per message would cost about
1.3 ms of CPU here). The middleware keeps the messages between two batches (history
``depth``), and stamps each with its receive time and the publisher's send time, so
batching changes no time in the bag. QoS as rosbag2 chooses it: reliable unless a
publisher is best effort, transient local when every publisher is (latched topics: their
last message comes on subscribing), depth ``depth``; with ``best_effort=True`` the topics
that are not latched best effort (no acknowledgements for the publishers, but big
messages, sent in UDP fragments, lost when the reader falls behind: docs/DESIGN.md). A
topic is taken once it has a publisher; ``exclude`` is left out, and so are hidden topics
(a name part starting with ``_``, e.g. the sim bridge's) unless ``include_hidden``, as
rosbag2's ``record -a`` leaves them out.

:class:`TfSynth` makes ``/tf`` (tf2_msgs/TFMessage, CDR; :mod:`requbis_ros.core.tf_frames`)
from the joint states the tap sees: with a snake's ground truth (sim), one message per
ground-truth pose, ``world`` -> ``link_0`` and the seven joints, at the pose's stamp,
from the joint states of that stamp (the drivers relay the sim's state of the same
tick); without ground truth (real robot), the joints alone at ``tf_rate`` per sim/node
second of the joint states' stamps; and, for every ``/<agent>/odom`` (nav_msgs/Odometry:
the gait node's odometry of a snake or of the quadruped), ``odom`` -> the agent's base
frame at the message's stamp (the odometry's tree, beside the ground truth's ``world``).
Also the latched ``/tf_static`` (racks) and ``/robot_description`` (the URDF of both
snakes).
"""

from __future__ import annotations

import collections
import importlib
import os
import struct
import tempfile
import time
from dataclasses import dataclass, field

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from requbis_ros import msgdefs
from requbis_ros.bag import qos_dict
from requbis_ros.core import tf_frames
from requbis_ros.core.urdf import SNAKES
from requbis_ros.waiting import ManualCallbackGroup

_STAMP = struct.Struct("<iI")
LATCHED_QOS = [qos_dict(1, 1, 1, 1, 1)]  # keep_last 1, reliable, transient_local
VOLATILE_QOS = [qos_dict(1, 100, 1, 2, 1)]
TF_TOPIC, TF_STATIC_TOPIC, DESCRIPTION_TOPIC = "/tf", "/tf_static", "/robot_description"
STRING_TYPE = "std_msgs/msg/String"


def batch_scheduling() -> None:
    """SCHED_BATCH for this process and the threads it starts (call before rclpy.init):
    the kernel then never lets its wake-ups preempt a running task. A recorder woken by
    each of the stack's messages would otherwise cut into the sim's and the drivers' ticks
    (the lockstep's critical path) on a busy machine; its share of the CPU stays the same,
    so it keeps up (the middleware holds the messages until it takes them)."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass  # not Linux: ordinary scheduling


SHM_PORT_MESSAGES = 16384  # a tap's shared-memory receive port, in messages (see below)
_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>requbis_tap_shm</transport_id>
        <type>SHM</type>
        <port_queue_capacity>{messages}</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>requbis_tap_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="requbis_tap" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>requbis_tap_shm</transport_id>
          <transport_id>requbis_tap_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""
_PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def deep_receive_port(messages: int = SHM_PORT_MESSAGES):
    """Before rclpy.init: this process's Fast DDS participant gets a shared-memory receive
    port of ``messages`` messages (the same transports as Fast DDS's builtin ones: SHM and
    UDPv4). Returns ``(done, note)``: call ``done()`` once the node exists (the profile is
    read when the participant is made; its file is removed then); ``note`` says why
    nothing was changed, else ''.

    Why: every message of the graph to a tap passes through that one port, whose default
    capacity (512) is 0.18 s of the free-running stack's traffic (2800 messages/s). A tap's
    process runs SCHED_BATCH beside a stack that saturates the cores, and is now and then
    not scheduled for longer than that (receive latencies of 0.3 s seen): the port
    overflows, the messages pushed meanwhile are dropped, and the publishers cannot send
    them again (histories of depth 1 to 10 have moved on): lost from the bag, on every topic
    at once. 16384 messages hold several seconds of it (a port holds descriptors; the data stay in
    the senders' segments)."""
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return (lambda: None), "not Fast DDS: its default receive queues"
    for var in _PROFILE_VARS:
        if os.environ.get(var):
            return (lambda: None), f"{var} is set: that profile is used as it is"
    fd, path = tempfile.mkstemp(prefix="requbis-tap-", suffix=".xml")
    with os.fdopen(fd, "w") as f:
        f.write(_PROFILE.format(messages=int(messages)))
    for var in _PROFILE_VARS:  # Fast DDS 2 reads the first, 3 the second
        os.environ[var] = path

    def done() -> None:
        for var in _PROFILE_VARS:
            os.environ.pop(var, None)
        try:
            os.unlink(path)
        except OSError:
            pass

    return done, ""


def message_class(type_name: str):
    """The Python class of 'pkg/msg/Type' (ImportError / AttributeError if not installed)."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def hidden(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/"))


def stamp_ns(data: bytes) -> int:
    """The header stamp of a serialized message that starts with a std_msgs/Header."""
    sec, nsec = _STAMP.unpack_from(data, 4)
    return sec * 1_000_000_000 + nsec


@dataclass
class Topic:
    name: str
    type: str
    qos: list  # offered QoS profiles (rosbag2 metadata form)
    type_hash: str
    definition: str
    latched: bool
    subscription: object = None
    publishers: int = 0
    count: int = 0
    lost: int = 0  # gaps in the publisher's sequence numbers (one publisher only)
    last_seq: int | None = None
    mixed: bool = False  # numbers went back: another publisher's, until publishers are counted
    key: object = None  # the owner's handle (bag topic id, Foxglove channel)


@dataclass
class Stats:
    taken: int = 0
    bytes: int = 0
    topics: int = 0
    skipped: dict = field(default_factory=dict)  # topic -> why it is not taken


class TopicTap:
    """Raw subscriptions to every topic; ``on_topic(topic)`` when one is added,
    ``on_message(topic, data, recv_ns, pub_ns, seq)`` for each message taken."""

    def __init__(self, node, on_topic, on_message, *, depth: int = 500, exclude=(),
                 skip=(), best_effort: bool = False, include_hidden: bool = False,
                 discover_period: float = 0.5, logger=None):
        self.node = node
        self.include_hidden = bool(include_hidden)
        self.best_effort = bool(best_effort)
        self.on_topic, self.on_message = on_topic, on_message
        self.depth = int(depth)
        self.exclude = set(exclude)
        self.skip = set(skip)  # names the owner makes itself
        self.discover_period = float(discover_period)
        self.topics: dict[str, Topic] = {}
        self.stats = Stats()
        self._group = ManualCallbackGroup()
        self._next_discover = 0.0
        self._log = logger or node.get_logger()

    def discover(self, force: bool = False) -> list[Topic]:
        now = time.monotonic()
        if not force and now < self._next_discover:
            return []
        self._next_discover = now + self.discover_period
        added = []
        for name, types in self.node.get_topic_names_and_types():
            if name in self.topics or name in self.exclude or (
                    hidden(name) and not self.include_hidden):
                continue
            if name in self.skip:
                self._skip(name, "made by this node")
                continue
            if len(types) != 1:
                self._skip(name, f"more than one type: {types}")
                continue
            infos = self.node.get_publishers_info_by_topic(name)
            if not infos:
                continue  # no publisher yet: look again later
            topic = self._subscribe(name, types[0], infos)
            if topic is not None:
                added.append(topic)
        self.count_publishers()
        return added

    def _skip(self, name: str, why: str) -> None:
        if self.stats.skipped.get(name) != why:
            self.stats.skipped[name] = why
            self._log.warning(f"not taking {name}: {why}")

    def _subscribe(self, name: str, type_name: str, infos) -> Topic | None:
        try:
            cls = message_class(type_name)
        except (ImportError, AttributeError, ValueError):
            self._skip(name, f"its type {type_name} is not installed here")
            return None
        try:
            definition = msgdefs.definition(type_name)
        except msgdefs.DefinitionNotFound as e:
            self._log.warning(f"{name}: {e}; recorded without a message definition")
            definition = ""
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos
                       ) and (latched or not self.best_effort)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                         reliability=ReliabilityPolicy.RELIABLE if reliable
                         else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                         else DurabilityPolicy.VOLATILE)
        offered = []
        for i in infos:
            p = i.qos_profile
            offered.append(qos_dict(p.history, p.depth, p.reliability, p.durability,
                                    p.liveliness, p.deadline.nanoseconds, p.lifespan.nanoseconds,
                                    p.liveliness_lease_duration.nanoseconds,
                                    p.avoid_ros_namespace_conventions))
        type_hash = str(infos[0].topic_type_hash or "")
        topic = Topic(name, type_name, offered, type_hash if type_hash.startswith("RIHS") else "",
                      definition,
                      latched, publishers=len(infos))
        topic.subscription = self.node.create_subscription(
            cls, name, lambda _msg: None, qos, raw=True, callback_group=self._group)
        self.topics[name] = topic
        self.stats.topics = len(self.topics)
        self.on_topic(topic)
        return topic

    def close(self) -> None:
        """Unsubscribe from everything: the publishers stop sending to this node."""
        for t in self.topics.values():
            if t.subscription is not None:
                try:
                    self.node.destroy_subscription(t.subscription)
                except Exception:  # noqa: BLE001 - shutting down
                    pass
                t.subscription = None

    def count_publishers(self) -> None:
        for t in self.topics.values():
            n = self.node.count_publishers(t.name)
            if n != t.publishers or t.mixed:  # other publishers: their numbers start anew
                t.last_seq, t.mixed = None, False
            t.publishers = n

    def take_all(self) -> int:
        """Take every message waiting; returns how many."""
        n = 0
        on_message = self.on_message
        for topic in self.topics.values():
            if topic.subscription is None:
                continue
            handle = topic.subscription.handle
            msg_type = topic.subscription.msg_type
            while True:
                try:
                    with handle:
                        got = handle.take_message(msg_type, True)
                except Exception:  # noqa: BLE001 - destroyed at shutdown
                    return n
                if got is None:
                    break
                data, info = got
                seq = info.get("publication_sequence_number") or 0
                last = topic.last_seq
                if last is not None and seq <= last:
                    # a second publisher came before the next count (rclpy gives no
                    # publisher id to tell their numbers apart): no gaps counted till then
                    topic.mixed = True
                elif topic.publishers == 1 and not topic.mixed and last is not None \
                        and seq > last + 1:
                    topic.lost += seq - last - 1
                topic.last_seq = seq
                topic.count += 1
                n += 1
                self.stats.bytes += len(data)
                on_message(topic, data, info["received_timestamp"], info["source_timestamp"], seq)
        self.stats.taken += n
        return n


class TfSynth:
    """/tf from joint states and ground truth (see the module doc)."""

    def __init__(self, snakes=SNAKES, tf_rate: float = 50.0):
        self.snakes = list(snakes)
        self.period_ns = int(1e9 / tf_rate) if tf_rate > 0 else 0
        self._states = {s: collections.deque(maxlen=64) for s in self.snakes}  # (stamp, data)
        self._gt_pending = {s: collections.deque(maxlen=256) for s in self.snakes}
        self._has_gt: set[str] = set()
        self._last_tf: dict[str, int] = {}
        self._names = {s: [f"{s}_joint_{i}" for i in range(7)] for s in self.snakes}
        self.by_topic = {}
        for s in self.snakes:
            self.by_topic[f"/{s}/joint_states"] = (s, "joints")
            self.by_topic[f"/{s}/ground_truth"] = (s, "ground_truth")
        for agent in self.snakes + (["quadruped"] if len(self.snakes) == 2 else []):
            self.by_topic[f"/{agent}/odom"] = (agent, "odom")
        self.made = 0

    @staticmethod
    def static_message(snakes=SNAKES) -> bytes:
        transforms = [t for s in snakes for t in tf_frames.static_transforms(s)]
        return tf_frames.encode_tf_message(0, transforms)

    @staticmethod
    def description_message(snakes=SNAKES) -> bytes:
        from rclpy.serialization import serialize_message
        from std_msgs.msg import String

        return serialize_message(String(data=tf_frames.robot_description(snakes)))

    def _q(self, snake: str, data: bytes):
        _, names, positions = tf_frames.parse_joint_state(data)
        if names == self._names[snake]:
            return positions
        pos = dict(zip(names, positions))
        try:
            return [pos[n] for n in self._names[snake]]
        except KeyError:
            return None  # a driver leaves out a servo that did not answer

    def feed(self, topic: str, data: bytes) -> list[tuple[int, bytes]]:
        """A message of ``topic``; returns the TF messages (stamp_ns, CDR) it completes."""
        what = self.by_topic.get(topic)
        if what is None:
            return []
        snake, kind = what
        out = []
        if kind == "odom":
            try:
                stamp, frame, child, p, q = tf_frames.parse_odometry(data)
            except (ValueError, struct.error, UnicodeDecodeError):
                return []
            if not frame or not child:
                return []
            self.made += 1
            return [(stamp, tf_frames.encode_tf_message(stamp, [(frame, child, p, q)]))]
        if kind == "ground_truth":
            self._has_gt.add(snake)
            self._gt_pending[snake].append((stamp_ns(data), data))
        else:
            stamp = stamp_ns(data)
            self._states[snake].append((stamp, data))
            if snake not in self._has_gt and self.period_ns:
                last = self._last_tf.get(snake)
                if last is None or stamp >= last + self.period_ns or stamp < last:
                    q = self._q(snake, data)
                    if q is not None:
                        self._last_tf[snake] = stamp
                        out.append((stamp, tf_frames.encode_tf_message(
                            stamp, tf_frames.joint_transforms(snake, q))))
        pending = self._gt_pending[snake]
        while pending:
            stamp, gt = pending[0]
            states = self._states[snake]
            if not states or states[-1][0] < stamp:
                break  # its joint state has not come yet
            pending.popleft()
            made = self._with_ground_truth(snake, stamp, gt)
            if made is not None:
                out.append(made)
        self.made += len(out)
        return out

    def _with_ground_truth(self, snake: str, stamp: int, data: bytes):
        """The TF of a ground-truth pose from the joint state nearest its stamp (a joint
        state of that stamp or later has come); None without a full joint state."""
        states = self._states[snake]
        best = min(states, key=lambda s: abs(s[0] - stamp))
        q = self._q(snake, best[1])
        if q is None:
            return None
        _, position, orientation = tf_frames.parse_pose_stamped(data)
        try:
            rp, rq = tf_frames.root_transform(q, position, orientation)
        except ValueError:
            return None
        transforms = [(tf_frames.WORLD, f"{snake}_link_0", rp, rq)]
        transforms += tf_frames.joint_transforms(snake, q)
        return stamp, tf_frames.encode_tf_message(stamp, transforms)
