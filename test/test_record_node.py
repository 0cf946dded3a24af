"""The recorder as a process: a bag of what this test publishes, read back with rosbags
(an independent rosbag2 reader); its /tf against the core's FK; a recorder killed mid-run;
a full disk (a tmpfs in a mount namespace of the recorder's own); refusals at start.

The test plays the suite's part: it publishes /snake_a/joint_states and
/snake_a/ground_truth with matching stamps (the world pose of link_3 computed from a
known base and the joints), a latched /mode_state and a volatile counter topic.
"""

from __future__ import annotations

import os
import shutil
import signal
import time

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState  # noqa: E402
from sensor_msgs.msg import Image, JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from requbis_ros import bag, msgdefs  # noqa: E402
from requbis_ros.core import model, tf_frames  # noqa: E402

START = 30.0
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
SNAKE = "snake_a"
N_STATES, GT_EVERY = 240, 3
BASE = tf_frames.pose_matrix([0.4, -0.2, 0.03], [0.0, 0.0, 0.38, 0.925])
RNG = np.random.default_rng(3)


class Recorder:
    """A recorder process and what its /diagnostics say."""

    def __init__(self, ros, directory, logs, env, prefix=(), **params):
        self.ros = ros
        self.diag = {}
        self._inbox = ros.subscribe("/diagnostics", DiagnosticArray, 50)
        params = {"dir": str(directory), "chunk_period": 0.2, "diagnostics_period": 0.2,
                  **params}
        if prefix:
            cmd = list(prefix) + rosproc.node_command("recorder") + rosproc.ros_args(params)
            env = dict(env)
            env["PYTHONPATH"] = os.pathsep.join([str(rosproc.REPO)] + [
                p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
            self.proc = rosproc.NodeProcess("recorder", cmd, env=env, log_dir=logs).start()
        else:
            self.proc = rosproc.start_node("recorder", params=params, log_dir=logs, env=env)
        self.proc.wait_for_log(r"recording into", START)

    def status(self) -> dict:
        for msg in self._inbox.since(0):
            for st in msg.status:
                if st.name == "recorder: bag":
                    self.diag = {kv.key: kv.value for kv in st.values}
                    self.diag["message"] = st.message
                    self.diag["level"] = st.level[0]
        self._inbox.clear()
        self._inbox.count = 0
        return self.diag

    def wait_status(self, cond, what, timeout=START):
        return self.ros.spin_until(lambda: cond(self.status()), timeout, what, [self.proc])


@pytest.fixture(scope="module")
def ros():
    client = rosproc.RosClient("test_record_node")
    yield client
    client.close()


@pytest.fixture
def env(tmp_path):
    return rosproc.isolated_env()


def joint_state(k: int, q) -> JointState:
    msg = JointState(name=model.joint_names(SNAKE), position=[float(v) for v in q],
                     velocity=[0.0] * 7, effort=[0.01 * k] * 7)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 10**9 // 120, 10**9)
    return msg


def ground_truth(stamp, q) -> PoseStamped:
    centre = model.link_frames(q, BASE)[model.CENTRE_LINK]
    msg = PoseStamped()
    msg.header.stamp, msg.header.frame_id = stamp, "world"
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in centre[:3, 3])
    o.x, o.y, o.z, o.w = tf_frames.quaternion(centre)
    return msg


def test_bag_holds_every_topic_as_published_and_tf_is_the_fk(ros, env, tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    js = ros.publisher(f"/{SNAKE}/joint_states", JointState, 10)
    gt = ros.publisher(f"/{SNAKE}/ground_truth", PoseStamped, 10)
    mode = ros.publisher("/mode_state", ModeState, LATCHED)
    mode.publish(ModeState(snakes=["snake_a", "snake_b"], modes=["snake", "biped"],
                           last_result="latched before the recorder"))
    rec = Recorder(ros, tmp_path / "bag", tmp_path, env)
    for pub in (js, gt):
        ros.wait_for_subscribers(pub, 1, START, [rec.proc])
    t0 = time.time_ns()
    qs = RNG.uniform(-1.2, 1.2, (N_STATES, 7))
    # the first ground truth in the bag before any joint state: until then a snake has no
    # ground truth and each joint state makes a /tf of its own (the real robot's case);
    # the two topics are taken apart, in no order between them (CI saw one such /tf more)
    gt.publish(ground_truth(joint_state(0, qs[0]).header.stamp, qs[0]))
    rec.wait_status(lambda s: int(s.get(f"count /{SNAKE}/ground_truth", 0)) == 1,
                    "the first ground truth in the bag")
    for k, q in enumerate(qs):
        msg = joint_state(k, q)
        js.publish(msg)
        if k % GT_EVERY == 0 and k:
            gt.publish(ground_truth(msg.header.stamp, q))
        if k % 40 == 39:  # within the recorder's history between two takes
            ros.spin_until(lambda k=k: int(rec.status().get(f"count /{SNAKE}/joint_states", 0))
                           >= k + 1 - 40, START, "the recorder to keep up", [rec.proc])
    rec.wait_status(lambda s: int(s.get(f"count /{SNAKE}/joint_states", 0)) == N_STATES
                    and int(s.get(f"count /{SNAKE}/ground_truth", 0)) == N_STATES // GT_EVERY
                    and int(s.get("count /mode_state", 0)) == 1, "every message in the bag")
    t1 = time.time_ns()
    assert rec.proc.stop() == 0
    assert rec.proc.find_log(r"\[recorder\] bag closed: .*run\.mcap")

    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(tmp_path / "bag") as reader:  # reads metadata.yaml, as ros2 bag does
        conns = {c.topic: c for c in reader.connections}
        expect = {f"/{SNAKE}/joint_states": ("sensor_msgs/msg/JointState", N_STATES),
                  f"/{SNAKE}/ground_truth": ("geometry_msgs/msg/PoseStamped",
                                             N_STATES // GT_EVERY),
                  "/mode_state": ("requbis_msgs/msg/ModeState", 1),
                  "/tf": ("tf2_msgs/msg/TFMessage", N_STATES // GT_EVERY),
                  "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
                  "/robot_description": ("std_msgs/msg/String", 1)}
        for topic, (msgtype, count) in expect.items():
            assert conns[topic].msgtype == msgtype, topic
            assert conns[topic].msgcount == count, topic
            assert conns[topic].msgdef.data == msgdefs.definition(msgtype), topic
        assert conns["/mode_state"].ext.offered_qos_profiles[0].durability.name == \
            "TRANSIENT_LOCAL"
        assert conns[f"/{SNAKE}/joint_states"].digest.startswith("RIHS01_")
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg(conns["/mode_state"].msgdef.data,
                                          "requbis_msgs/msg/ModeState"))
        got = {t: [] for t in expect}
        for conn, stamp, raw in reader.messages():
            assert t0 - 5 * 10**9 <= stamp <= t1
            if conn.topic in got:
                got[conn.topic].append(store.deserialize_cdr(raw, conn.msgtype))
    assert np.allclose([m.position for m in got[f"/{SNAKE}/joint_states"]], qs)
    assert got["/mode_state"][0].last_result == "latched before the recorder"
    assert got["/robot_description"][0].data == tf_frames.robot_description()
    # every /tf: world -> link_0 -> ... -> link_7 is the FK of the joints of its stamp
    by_stamp = {k * 10**9 // 120: q for k, q in enumerate(qs)}
    for msg in got["/tf"]:
        stamps = {(t.header.stamp.sec, t.header.stamp.nanosec) for t in msg.transforms}
        assert len(stamps) == 1
        sec, nsec = stamps.pop()
        q = by_stamp[sec * 10**9 + nsec]
        poses = {"world": np.eye(4)}
        for t in msg.transforms:
            tr, ro = t.transform.translation, t.transform.rotation
            poses[t.child_frame_id] = poses[t.header.frame_id] @ tf_frames.pose_matrix(
                (tr.x, tr.y, tr.z), (ro.x, ro.y, ro.z, ro.w))
        for i, frame in enumerate(model.link_frames(q, BASE)):
            assert np.allclose(poses[f"{SNAKE}_link_{i}"], frame, atol=1e-9), i
    # publish times come from the publisher, log times from the recorder's receipt
    from mcap.reader import make_reader

    with open(tmp_path / "bag" / "run.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=[f"/{SNAKE}/joint_states"]):
            assert m.publish_time <= m.log_time < m.publish_time + 5 * 10**9


def test_hidden_topics_are_recorded_only_with_include_hidden(ros, env, tmp_path):
    """The sim's bus (``/<snake>/_sim/*``) is hidden: left out, as ``ros2 bag record -a``
    leaves it out, unless ``include_hidden``."""
    from requbis_ros.node_glue import sim_bus

    hidden = ros.publisher(f"{sim_bus(SNAKE)}/joint_states", JointState, 10)
    shown = ros.publisher("/hidden_test/shown", String, 10)
    for include in (False, True):
        rec = Recorder(ros, tmp_path / f"bag_{include}", tmp_path, env,
                       include_hidden=include)
        # both publishers were up before it: its discovery that took one saw the other
        ros.wait_for_subscribers(shown, 1, START, [rec.proc])
        if include:
            ros.wait_for_subscribers(hidden, 1, START, [rec.proc])
        for k in range(5):
            shown.publish(String(data=str(k)))
            hidden.publish(joint_state(k, np.zeros(7)))
        rec.wait_status(lambda s: int(s.get("count /hidden_test/shown", 0)) == 5 and (
            not include or int(s.get(f"count {hidden.topic_name}", 0)) == 5),
            "the messages in the bag")
        assert rec.proc.stop() == 0
        topics = bag.read_info(tmp_path / f"bag_{include}").topics
        assert "/hidden_test/shown" in topics
        assert (hidden.topic_name in topics) == include, sorted(topics)


def test_killed_recorder_leaves_a_bag_readable_to_its_last_chunk(ros, env, tmp_path):
    from rosbags.rosbag2 import Reader

    pub = ros.publisher("/test/counter", String, 100)
    rec = Recorder(ros, tmp_path / "bag", tmp_path, env)
    ros.wait_for_subscribers(pub, 1, START, [rec.proc])
    sent = 0

    def publish_some():
        nonlocal sent
        for _ in range(20):
            pub.publish(String(data=f"{sent}"))
            sent += 1
        return int(rec.status().get("flushed /test/counter", 0)) >= 200

    ros.spin_until(publish_some, START, "200 messages in chunks on disk", [rec.proc])
    for _ in range(20):
        pub.publish(String(data=f"{sent}"))
        sent += 1
    rec.proc.proc.send_signal(signal.SIGKILL)
    rec.proc.wait_exit(10)
    info = bag.read_info(tmp_path / "bag")
    assert not info.closed
    got = info.topics["/test/counter"].count
    assert 200 <= got <= sent  # what was lost: the chunk being built when it was killed
    # metadata.yaml names the file and counts up to a chunk on disk (rewritten per chunk)
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    meta = meta["rosbag2_bagfile_information"]
    assert meta["relative_file_paths"] == ["run.mcap"]
    assert 200 <= meta["message_count"] <= info.messages
    # mcap's own reader, record by record, up to where the file breaks off
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader
    from mcap_ros2.decoder import DecoderFactory

    values = []
    with open(tmp_path / "bag" / "run.mcap", "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        try:
            for _, ch, _, msg in reader.iter_decoded_messages(topics=["/test/counter"],
                                                              log_time_order=False):
                values.append(int(msg.data))
        except EndOfFile:  # the file ends without its summary (or in a chunk cut off)
            pass
    assert values == list(range(got))
    s = bag.recover(tmp_path / "bag", tmp_path / "fixed")
    with Reader(tmp_path / "fixed") as reader:
        assert reader.message_count == s.messages == info.messages


def test_full_disk_stops_recording_with_a_closed_bag(ros, env, tmp_path):
    """The recorder in a mount namespace of its own with a 12 MB tmpfs as its disk."""
    from rosbags.rosbag2 import Reader

    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is needed for the full-disk test")
    disk = tmp_path / "disk"
    disk.mkdir()
    user = [] if os.geteuid() == 0 else ["--user", "--map-root-user"]
    prefix = ["unshare", *user, "--mount", "--propagation", "private", "sh", "-c",
              f'mount -t tmpfs -o size=12m tmpfs "{disk}" && exec "$0" "$@"']
    pub = ros.publisher("/test/image", Image, 100)
    rec = Recorder(ros, disk / "bag", tmp_path, env, prefix=prefix, chunk_bytes=300_000)
    ros.wait_for_subscribers(pub, 1, START, [rec.proc])
    img = Image(height=100, width=1000, encoding="mono8", step=1000)
    sent = 0

    def publish_some():
        nonlocal sent
        for _ in range(5):
            img.data = os.urandom(100_000)  # incompressible: 0.5 MB a call
            pub.publish(img)
            sent += 1
        return rec.status().get("level") == 2

    try:
        ros.spin_until(publish_some, 60, "the recorder to stop on the full disk", [rec.proc])
    except rosproc.WaitTimeout as e:  # (once in a fresh-clone run, 2026-12-20: say more)
        raise AssertionError(f"{e}\nsent {sent} images; the recorder's last /diagnostics: "
                             f"{rec.diag}; subscribers {pub.get_subscription_count()}; "
                             f"disk: {os.listdir(f'/proc/{rec.proc.pid}/root{disk}')}") from None
    rec.proc.wait_for_log(r"recording stopped: disk full", 10)
    assert rec.proc.alive()  # idle, not gone: bringup and the robot go on
    assert "disk full" in rec.status()["message"]
    ros.spin_until(lambda: pub.get_subscription_count() == 0, 20,
                   "the recorder to unsubscribe (the publishers send it nothing more)",
                   [rec.proc])
    inside = f"/proc/{rec.proc.pid}/root{disk}/bag"  # the tmpfs, seen through the recorder
    with Reader(inside) as reader:
        images = [c for c in reader.connections if c.topic == "/test/image"][0]
        n = sum(1 for _ in reader.messages([images]))
        assert images.msgcount == n and 10 <= n <= sent  # 12 MB of 100 kB images, at most
    info = bag.read_info(inside)
    assert info.closed and info.topics["/test/image"].count == n
    assert rec.proc.stop() == 0


def test_unwritable_directory_is_refused_at_start(env, tmp_path):
    (tmp_path / "file").write_text("not a directory")
    proc = rosproc.start_node("recorder", params={"dir": str(tmp_path / "file" / "bag")},
                              log_dir=tmp_path, env=env)
    assert proc.wait_exit(START) == 1
    assert proc.find_log(r"refused: cannot create the bag directory .*file/bag")
    existing = tmp_path / "old"
    existing.mkdir()
    (existing / "run.mcap").write_bytes(b"")
    proc = rosproc.start_node("recorder", params={"dir": str(existing)}, log_dir=tmp_path,
                              env=env)
    assert proc.wait_exit(START) == 1
    assert proc.find_log(r"refused: .*run\.mcap exists")
    assert sorted(p.name for p in existing.iterdir()) == ["run.mcap"]
    # a topic name to leave out that could never match: refused before anything is made
    proc = rosproc.start_node("recorder", params={"dir": str(tmp_path / "new"),
                                                  "exclude": ["/snake_a/_sim/*"]},
                              log_dir=tmp_path, env=env)
    assert proc.wait_exit(START) == 1
    assert proc.find_log(r"'/snake_a/_sim/\*' is not an absolute topic name")
    assert not (tmp_path / "new").exists()
