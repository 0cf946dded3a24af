"""The live view: the running suite in the Foxglove app, through a WebSocket (foxglove-sdk).

    ros2 run requbis_ros live_view [--ros-args -p port:=8765]
    bringup --foxglove [PORT]              # with the suite

Serves every topic of the graph as the publishers serialized it (CDR, with the
``ros2msg`` definitions: :class:`requbis_ros.topic_tap.TopicTap`, taken every
``batch_period`` without an executor) plus ``/tf`` made from the joint states and ground
truth, ``/tf_static`` and ``/robot_description`` (:class:`requbis_ros.topic_tap.TfSynth`),
on ``ws://<host>:<port>`` (foxglove.sdk.v1 protocol). In the Foxglove app: "Open
connection", "Foxglove WebSocket", that URL; ``config/foxglove_layout.json`` opens the
panels (docs/recording.md). A client that subscribes to a latched topic
(``/robot_description``, ``/mode_state``, ...) gets its last message at once. Messages of
topics nobody watches are not sent.

A port that cannot be had (taken by another program) is refused at start, exit 1, with
the host and port in the message. Parameters: the ``live_view`` table of
:data:`requbis_ros.node_glue.PARAMETERS` (docs/parameters.md prints it).
"""

from __future__ import annotations

import queue
import sys
import threading
import time

from rclpy.exceptions import ParameterException
from rclpy.node import Node

from requbis_ros import msgdefs, node_glue
from requbis_ros.core import tf_frames
from requbis_ros.node_glue import TableNode
from requbis_ros.topic_tap import (
    DESCRIPTION_TOPIC,
    STRING_TYPE,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    TfSynth,
    TopicTap,
    batch_scheduling,
)

STOP = threading.Event()


class LiveViewError(Exception):
    pass


class _Listener:
    """foxglove-sdk's server callbacks (its own thread): subscriptions go to the loop."""

    def __init__(self):
        self.subscribed: queue.SimpleQueue = queue.SimpleQueue()

    def on_subscribe(self, client, channel) -> None:
        self.subscribed.put(channel.id)


class LiveViewNode(TableNode, Node):
    """Forwards the tap's messages to a Foxglove WebSocket server (:meth:`run`)."""

    TABLE = "live_view"

    def __init__(self, **kwargs):
        import foxglove

        super().__init__("live_view", start_parameter_services=False, **kwargs)

        p = self.declare_table()
        self.host = str(p["host"])
        port = p["port"]
        self.batch_period = p["batch_period"]
        self.snakes = list(p["snakes"])
        self._fg = foxglove
        self.listener = _Listener()
        try:
            self.server = foxglove.start_server(name="requbis", host=self.host, port=int(port),
                                                server_listener=self.listener)
        except RuntimeError as e:
            raise LiveViewError(f"cannot serve the live view on {self.host}:{int(port)}: {e} "
                                "(another program has this port? choose another with "
                                "port:=N / --foxglove N)") from None
        self.port = self.server.port
        self.channels: dict[int, object] = {}
        self.latched: dict[int, bytes] = {}  # channel id -> last message, re-sent on subscribe
        self.tap = TopicTap(self, self._on_topic, self._on_message, depth=p["depth"],
                            exclude=[t for t in p["exclude"] if t],
                            best_effort=p["best_effort"], include_hidden=p["include_hidden"],
                            skip={TF_TOPIC, TF_STATIC_TOPIC, DESCRIPTION_TOPIC})
        self.synth = TfSynth(self.snakes, p["tf_rate"])
        tf_def = msgdefs.definition(tf_frames.TF_MESSAGE_TYPE)
        self._tf = self._channel(TF_TOPIC, tf_frames.TF_MESSAGE_TYPE, tf_def)
        for topic, type_name, definition, data in (
                (TF_STATIC_TOPIC, tf_frames.TF_MESSAGE_TYPE, tf_def,
                 TfSynth.static_message(self.snakes)),
                (DESCRIPTION_TOPIC, STRING_TYPE, msgdefs.definition(STRING_TYPE),
                 TfSynth.description_message(self.snakes))):
            ch = self._channel(topic, type_name, definition)
            self.latched[ch.id()] = data
        self.sent = 0
        self.get_logger().info(f"live view on ws://{self.host}:{self.port} (Foxglove: Open "
                               "connection, Foxglove WebSocket)")

    def _channel(self, topic: str, type_name: str, definition: str):
        ch = self._fg.Channel(topic, schema=self._fg.Schema(
            name=type_name, encoding="ros2msg", data=definition.encode()),
            message_encoding="cdr")
        self.channels[ch.id()] = ch
        return ch

    def _on_topic(self, topic) -> None:
        topic.key = self._channel(topic.name, topic.type, topic.definition)

    def _on_message(self, topic, data, recv_ns, pub_ns, seq) -> None:
        ch = topic.key
        if topic.latched:
            self.latched[ch.id()] = data
        if ch.has_sinks():
            ch.log(data, log_time=recv_ns)
            self.sent += 1
        for _stamp, tf in self.synth.feed(topic.name, data):
            if self._tf.has_sinks():
                self._tf.log(tf, log_time=recv_ns)
                self.sent += 1

    def run(self) -> None:
        while not STOP.is_set() and self.context.ok():
            start = time.monotonic()
            self.tap.discover()
            self.tap.take_all()
            while True:
                try:
                    cid = self.listener.subscribed.get_nowait()
                except queue.Empty:
                    break
                if cid in self.latched and cid in self.channels:
                    self.channels[cid].log(self.latched[cid], log_time=time.time_ns())
            time.sleep(max(0.0, self.batch_period - (time.monotonic() - start)))

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass


def main(args=None) -> int:
    batch_scheduling()
    return node_glue.main(LiveViewNode, args, name="live_view", what="refused",
                          errors=(LiveViewError, ValueError, ParameterException),
                          spin=LiveViewNode.run, close=LiveViewNode.close, stop=STOP)


if __name__ == "__main__":
    sys.exit(main())
