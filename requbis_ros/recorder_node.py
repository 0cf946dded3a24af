"""The recorder node: every topic of the suite into one ROS 2 bag (rosbag2, MCAP storage).

    ros2 run requbis_ros recorder --ros-args -p dir:=bags/run1
    bringup --record [DIR]                 # with the suite (ros2 launch ... record:=true)

Writes ``<dir>/<name>.mcap`` and ``<dir>/metadata.yaml`` (:mod:`requbis_ros.bag`: what
``ros2 bag info/play`` and Foxglove read): every topic it finds, as the publishers
serialized it (:class:`requbis_ros.topic_tap.TopicTap`: raw subscriptions, taken every
``batch_period`` without an executor; a shared-memory receive port deep enough for the
seconds this batch-scheduled process may wait for a core on a saturated machine,
:func:`requbis_ros.topic_tap.deep_receive_port`), with its receive and publish time; plus ``/tf``
made from the joint states and ground truth (:class:`requbis_ros.topic_tap.TfSynth`),
``/tf_static`` and ``/robot_description``, so a viewer shows the robot with no other
package.

Refused at start with the reason, exit 1, nothing written: a directory that cannot be
created or written, or that already holds a bag. While running: when the disk cannot give
the space the bag keeps ahead (a full disk), the recorder stops recording, closes the bag
(complete up to then) and says why in its log and on ``/diagnostics`` (name ``recorder:
bag``, ERROR), and keeps running idle until stopped, so bringup and the robot go on.
SIGINT / SIGTERM: the messages waiting are taken, the bag closed, exit 0. Killed (SIGKILL,
power loss): the file is readable up to its last complete chunk, at most ``chunk_period``
(wall) or ``chunk_bytes`` of messages before the kill is lost, and metadata.yaml counts
up to that chunk (``python -m requbis_ros.bag info|recover``).

Parameters: the ``recorder`` table of :data:`requbis_ros.node_glue.PARAMETERS` (type, default,
range and description of each; docs/parameters.md prints it); ``dir`` is required.
"""

from __future__ import annotations

import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.exceptions import ParameterException
from rclpy.node import Node

from requbis_ros import bag, msgdefs, node_glue
from requbis_ros.core import tf_frames
from requbis_ros.node_glue import TableNode
from requbis_ros.topic_tap import (
    DESCRIPTION_TOPIC,
    LATCHED_QOS,
    STRING_TYPE,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    VOLATILE_QOS,
    TfSynth,
    TopicTap,
    batch_scheduling,
    deep_receive_port,
)

OK, WARN, ERROR = b"\x00", b"\x01", b"\x02"
STOP = threading.Event()  # SIGINT / SIGTERM


class RecorderNode(TableNode, Node):
    """Takes the tap's messages into a :class:`requbis_ros.bag.BagWriter` (:meth:`run`)."""

    TABLE = "recorder"

    def __init__(self, **kwargs):
        super().__init__("recorder", start_parameter_services=False, **kwargs)

        p = self.declare_table()
        directory = str(p["dir"])
        self.chunk_period = p["chunk_period"]
        self.batch_period = p["batch_period"]
        self.snakes = list(p["snakes"])
        self.make_tf = bool(p["tf"])
        self.diag_period = p["diagnostics_period"]
        if not directory.strip():
            raise ValueError("parameter dir (the bag directory) is required")
        self.writer = bag.BagWriter(directory, str(p["name"]), chunk_bytes=p["chunk_bytes"],
                                    compression=str(p["compression"]))
        self.reason = ""  # why recording stopped early
        made = {TF_TOPIC, TF_STATIC_TOPIC, DESCRIPTION_TOPIC} if self.make_tf else set()
        self.tap = TopicTap(self, self._on_topic, self._on_message, depth=p["depth"],
                            exclude=[t for t in p["exclude"] if t], skip=made,
                            best_effort=p["best_effort"], include_hidden=p["include_hidden"])
        self.synth = TfSynth(self.snakes, p["tf_rate"]) if self.make_tf else None
        if self.make_tf:
            now = time.time_ns()
            self._tf_id = self.writer.add_topic(TF_TOPIC, tf_frames.TF_MESSAGE_TYPE,
                                                msgdefs.definition(tf_frames.TF_MESSAGE_TYPE),
                                                VOLATILE_QOS)
            sid = self.writer.add_topic(TF_STATIC_TOPIC, tf_frames.TF_MESSAGE_TYPE,
                                        msgdefs.definition(tf_frames.TF_MESSAGE_TYPE),
                                        LATCHED_QOS)
            self.writer.write(sid, TfSynth.static_message(self.snakes), now, now)
            did = self.writer.add_topic(DESCRIPTION_TOPIC, STRING_TYPE,
                                        msgdefs.definition(STRING_TYPE), LATCHED_QOS)
            self.writer.write(did, TfSynth.description_message(self.snakes), now, now)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.get_logger().info(f"recording into {self.writer.path}")

    # -- the tap's callbacks --

    def _on_topic(self, topic) -> None:
        try:
            topic.key = self.writer.add_topic(topic.name, topic.type, topic.definition,
                                              topic.qos, topic.type_hash)
        except ValueError as e:
            self.get_logger().warning(str(e))
            topic.key = None
            return
        self.get_logger().info(f"recording {topic.name} ({topic.type}, "
                               f"{'latched' if topic.latched else 'volatile'})")

    def _on_message(self, topic, data, recv_ns, pub_ns, seq) -> None:
        if topic.key is None:
            return
        self.writer.write(topic.key, data, recv_ns, pub_ns, seq)
        if self.synth is not None:
            for stamp, tf in self.synth.feed(topic.name, data):
                self.writer.write(self._tf_id, tf, recv_ns, recv_ns)

    # -- the loop --

    def run(self) -> None:
        next_chunk = next_diag = time.monotonic()
        while not STOP.is_set() and self.context.ok():
            if not self.writer.stopped:
                self.tap.discover()
                self.tap.take_all()
            now = time.monotonic()
            if now >= next_chunk:
                self.writer.flush()
                next_chunk = now + self.chunk_period
            if self.writer.stopped and not self.reason:
                self.reason = self.writer.stopped
                s = self.writer.summary()
                self.tap.close()  # no more messages to this node: the stack runs as before
                self.get_logger().error(
                    f"recording stopped: {self.reason}; the bag {s.path} holds {s.messages} "
                    f"messages ({s.bytes / 1e6:.1f} MB); the other nodes are not affected")
                self._publish_diagnostics()
            if now >= next_diag:
                self._publish_diagnostics()
                next_diag = now + self.diag_period
            time.sleep(max(0.0, self.batch_period - (time.monotonic() - now)))

    def _publish_diagnostics(self) -> None:
        s = self.writer.summary()
        lost = sum(t.lost for t in self.tap.topics.values())
        if self.reason:
            level, text = ERROR, f"stopped: {self.reason}"
        else:
            level, text = (WARN, f"{lost} messages lost") if lost else (OK, "recording")
        values = {"path": s.path, "topics": len(self.writer.topics), "messages": s.messages,
                  "bytes": s.bytes, "lost": lost, "taken": self.tap.stats.taken}
        for t in self.writer.topics.values():  # given to the bag / in chunks on disk
            values[f"count {t.name}"] = t.count
            values[f"flushed {t.name}"] = t.flushed
        for t in self.tap.topics.values():
            if t.lost:
                values[f"lost {t.name}"] = t.lost
        msg = DiagnosticArray(status=[DiagnosticStatus(
            level=level, name="recorder: bag", hardware_id="recorder", message=text,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])])
        msg.header.stamp = self.get_clock().now().to_msg()
        try:
            self._diag_pub.publish(msg)
        except Exception:  # noqa: BLE001 - shutting down
            pass

    def close(self) -> bag.BagSummary:
        """Take what is waiting and close the bag (idempotent)."""
        if not self.writer.closed and self.context.ok():
            try:
                self.tap.take_all()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        s = self.writer.close() if not self.writer.closed else self.writer.summary()
        lost = sum(t.lost for t in self.tap.topics.values())
        state = f"stopped early: {self.reason}" if self.reason else "closed"
        print(f"[recorder] bag {state}: {s.path}, {s.messages} messages of {len(s.counts)} "
              f"topics, {s.bytes / 1e6:.2f} MB, {s.duration_s:.1f} s"
              + (f", {lost} lost (sequence gaps)" if lost else ""), flush=True)
        return s


def main(args=None) -> int:
    batch_scheduling()
    done, note = deep_receive_port()  # messages kept while this process is not scheduled

    def make_node() -> RecorderNode:
        try:
            node = RecorderNode()
        finally:
            done()  # the participant has read the profile
        if note:
            node.get_logger().info(f"receive port left at the middleware's default: {note}")
        return node

    try:
        return node_glue.main(make_node, args, name="recorder", what="refused",
                              errors=(bag.BagError, ValueError, ParameterException),
                              spin=RecorderNode.run, close=RecorderNode.close, stop=STOP)
    finally:
        done()  # also when rclpy.init failed


if __name__ == "__main__":
    sys.exit(main())
