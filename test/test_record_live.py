"""The live view as a process, seen by a WebSocket client speaking Foxglove's protocol:
channels advertised with their ros2msg schemas, a subscribed frame transform and joint
state decoded (mcap_ros2, from the advertised schema) and checked against what was
published and the core's FK, the latched URDF on subscribing, a port that is taken."""

from __future__ import annotations

import json
import socket
import struct
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from geometry_msgs.msg import PoseStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from requbis_ros.core import model, tf_frames  # noqa: E402

START = 30.0
SNAKE = "snake_b"
BASE = tf_frames.pose_matrix([-0.1, 0.3, 0.02], [0.0, 0.0, -0.2, 0.98])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FoxgloveClient:
    def __init__(self, port: int):
        from websockets.sync.client import connect

        self._connection = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                   open_timeout=10)
        self.ws = self._connection.__enter__()
        self.channels: dict[str, dict] = {}
        self.subs: dict[int, dict] = {}

    def pump(self, timeout=0.05):
        """Read what has come: advertisements (JSON) and messages (binary, opcode 1)."""
        got = []
        try:
            while True:
                frame = self.ws.recv(timeout=timeout)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        for ch in msg["channels"]:
                            self.channels[ch["topic"]] = ch
                elif frame[0] == 1:
                    sub, log_time = struct.unpack_from("<IQ", frame, 1)
                    got.append((self.subs[sub]["topic"], log_time, frame[13:]))
                timeout = 0.001
        except TimeoutError:
            pass
        return got

    def subscribe(self, topic: str, sub_id: int):
        ch = self.channels[topic]
        self.subs[sub_id] = ch
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]}))

    def decoder(self, topic: str):
        from mcap_ros2._dynamic import generate_dynamic

        ch = self.channels[topic]
        assert (ch["encoding"], ch["schemaEncoding"]) == ("cdr", "ros2msg")
        return generate_dynamic(ch["schemaName"], ch["schema"])[ch["schemaName"]]

    def close(self):
        self._connection.__exit__(None, None, None)


def test_live_view_serves_tf_joint_states_and_the_urdf(tmp_path):
    env = rosproc.isolated_env()
    port = free_port()
    ros = rosproc.RosClient("test_record_live")
    view = rosproc.start_node("live_view", params={"port": port}, log_dir=tmp_path, env=env)
    client = None
    try:
        view.wait_for_log(rf"live view on ws://127\.0\.0\.1:{port}", START)
        js = ros.publisher(f"/{SNAKE}/joint_states", JointState, 10)
        gt = ros.publisher(f"/{SNAKE}/ground_truth", PoseStamped, 10)
        client = FoxgloveClient(port)
        q = np.array([0.3, -0.5, 0.7, 0.2, -0.4, 0.6, -0.1])
        msg = JointState(name=model.joint_names(SNAKE), position=q.tolist(),
                         velocity=[0.0] * 7, effort=[0.5, 0.4, 0.3, 0.2, 0.1, 0.0, -0.1])

        def advertised():
            js.publish(msg)  # the view advertises a topic once it has taken it
            client.pump()
            return {"/tf", "/robot_description", f"/{SNAKE}/joint_states",
                    f"/{SNAKE}/ground_truth"} <= set(client.channels)

        ros.spin_until(advertised, START, "the channels", [view])
        client.subscribe("/tf", 1)
        client.subscribe(f"/{SNAKE}/joint_states", 2)
        client.subscribe("/robot_description", 3)
        centre = model.link_frames(q, BASE)[model.CENTRE_LINK]
        pose = PoseStamped()
        pose.header.frame_id = "world"
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = centre[:3, 3]
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = tf_frames.quaternion(centre)
        seen: dict[str, list] = {}
        k = 0

        def received():
            nonlocal k
            k += 1
            stamp = (k, 0)
            msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
            pose.header.stamp.sec, pose.header.stamp.nanosec = stamp
            js.publish(msg)
            gt.publish(pose)
            for topic, _, data in client.pump(0.05):
                if topic == "/tf":  # rooted at the ground truth, or (before the view had
                    # any: the two topics come in no order) at the snake's first link
                    tf = client.decoder("/tf")(data)
                    topic = "/tf world" if any(t.header.frame_id == "world"
                                               for t in tf.transforms) else "/tf"
                seen.setdefault(topic, []).append(data)
            return {"/tf world", f"/{SNAKE}/joint_states", "/robot_description"} <= set(seen)

        ros.spin_until(received, START, "a frame transform, a joint state and the URDF", [view])
        state = client.decoder(f"/{SNAKE}/joint_states")(seen[f"/{SNAKE}/joint_states"][-1])
        assert list(state.name) == model.joint_names(SNAKE)
        assert np.allclose(state.position, q) and np.allclose(state.effort, msg.effort)
        for data in seen.get("/tf", []):  # the frames of the joint states alone
            assert client.decoder("/tf")(data).transforms[0].header.frame_id == \
                f"{SNAKE}_link_0"
        tf = client.decoder("/tf")(seen["/tf world"][-1])
        poses = {"world": np.eye(4)}
        for t in tf.transforms:
            tr, ro = t.transform.translation, t.transform.rotation
            poses[t.child_frame_id] = poses[t.header.frame_id] @ tf_frames.pose_matrix(
                (tr.x, tr.y, tr.z), (ro.x, ro.y, ro.z, ro.w))
        for i, frame in enumerate(model.link_frames(q, BASE)):
            assert np.allclose(poses[f"{SNAKE}_link_{i}"], frame, atol=1e-9), i
        urdf = client.decoder("/robot_description")(seen["/robot_description"][0])
        assert urdf.data == tf_frames.robot_description()
        assert view.alive()
    finally:
        if client is not None:
            client.close()
        assert view.stop() == 0
        ros.close()


def test_taken_port_is_named_in_the_error(tmp_path):
    env = rosproc.isolated_env()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        view = rosproc.start_node("live_view", params={"port": port}, log_dir=tmp_path, env=env)
        t0 = time.monotonic()
        assert view.wait_exit(START) == 1
        assert time.monotonic() - t0 < START
        assert view.find_log(rf"refused: cannot serve the live view on 127\.0\.0\.1:{port}: "
                             r".*Address already in use")
