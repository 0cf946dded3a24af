"""Bags and TF without ROS nodes: the TF chain against the core's FK, TFMessage bytes
against independent decoders (rosbags, mcap_ros2), the bag writer against rosbags'
rosbag2 reader and mcap's reader, a full disk, a writer that was not closed."""

from __future__ import annotations

import functools
import io
import os
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from requbis_ros import bag, msgdefs
from requbis_ros.core import model, tf_frames

RNG = np.random.default_rng(12)


def random_pose():
    q = RNG.normal(size=4)
    return RNG.uniform(-2, 2, 3).tolist(), (q / np.linalg.norm(q)).tolist()


def chain(transforms, root: str) -> dict[str, np.ndarray]:
    """Every frame's pose in ``root`` from (parent, child, p, q) edges."""
    poses = {root: np.eye(4)}
    pending = list(transforms)
    while pending:
        for t in list(pending):
            if t[0] in poses:
                poses[t[1]] = poses[t[0]] @ tf_frames.to_matrix(t)
                pending.remove(t)
                break
        else:
            raise AssertionError(f"frames not connected to {root}: {pending}")
    return poses


def test_tf_chain_is_the_core_fk_rooted_at_the_ground_truth():
    lo, hi = model.joint_limits()
    for _ in range(20):
        q = RNG.uniform(lo, hi)
        position, orientation = random_pose()
        centre = tf_frames.pose_matrix(position, orientation)
        rp, rq = tf_frames.root_transform(q.tolist(), position, orientation)
        edges = [(tf_frames.WORLD, "snake_b_link_0", rp, rq)]
        edges += tf_frames.joint_transforms("snake_b", q)
        poses = chain(edges, tf_frames.WORLD)
        base = poses["snake_b_link_0"]
        frames = model.link_frames(q, base)
        assert np.allclose(frames[model.CENTRE_LINK], centre, atol=1e-12)
        for i, f in enumerate(frames):
            assert np.allclose(poses[f"snake_b_link_{i}"], f, atol=1e-12), i


def test_tf_message_bytes_decode_with_independent_readers():
    from mcap_ros2._dynamic import generate_dynamic

    q = RNG.uniform(-1, 1, 7)
    edges = tf_frames.joint_transforms("snake_a", q) + tf_frames.static_transforms("snake_a")
    data = tf_frames.encode_tf_message(3_250_000_001, edges)
    store = _store()  # rosbags' own tf2_msgs definition
    msg = store.deserialize_cdr(data, "tf2_msgs/msg/TFMessage")
    decode = generate_dynamic(tf_frames.TF_MESSAGE_TYPE,
                              msgdefs.definition(tf_frames.TF_MESSAGE_TYPE))
    msg2 = decode[tf_frames.TF_MESSAGE_TYPE](data)
    assert len(msg.transforms) == len(msg2.transforms) == len(edges)
    for t, t2, (parent, child, p, r) in zip(msg.transforms, msg2.transforms, edges):
        for m in (t, t2):
            assert (m.header.stamp.sec, m.header.stamp.nanosec) == (3, 250_000_001)
            assert (m.header.frame_id, m.child_frame_id) == (parent, child)
            tr, ro = m.transform.translation, m.transform.rotation
            assert np.allclose([tr.x, tr.y, tr.z], p) and np.allclose([ro.x, ro.y, ro.z, ro.w], r)
    assert [(s, e) for s, e in tf_frames.decode_tf_message(data)] == \
        [(3_250_000_001, e) for e in edges]


def test_robot_description_has_every_frame_tf_gives():
    root = ET.fromstring(tf_frames.robot_description())
    links = {e.get("name") for e in root.findall("link")}
    joints = {(j.find("parent").get("link"), j.find("child").get("link")): j.get("type")
              for j in root.findall("joint")}
    assert len(root.findall("material")) == 3  # defined once for both snakes
    for s in ("snake_a", "snake_b"):
        edges = [(tf_frames.WORLD, f"{s}_link_0")] + [
            e[:2] for e in tf_frames.joint_transforms(s, np.zeros(7))
            + tf_frames.static_transforms(s)]
        assert joints[(tf_frames.WORLD, f"{s}_link_0")] == "floating"
        for parent, child in edges:
            assert parent in links and child in links
            assert (parent, child) in joints
    assert len(joints) == 2 * (model.N_JOINTS + 2)


def test_joint_state_and_pose_are_read_from_their_cdr_bytes():
    from rosbags.typesys import Stores, get_typestore

    q = RNG.uniform(-1, 1, 7)
    stamp, names, positions = tf_frames.parse_joint_state(_joint_state_cdr(42, q))
    assert stamp == 42 * 10**9 + 5 and names == model.joint_names("snake_a")
    assert np.allclose(positions, q)
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    pose = T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=7, nanosec=9),
                                        frame_id="world"),
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1, y=2, z=3),
                                         orientation=T["geometry_msgs/msg/Quaternion"](
                                             x=0.1, y=0.2, z=0.3, w=0.9)))
    data = bytes(store.serialize_cdr(pose, "geometry_msgs/msg/PoseStamped"))
    assert tf_frames.parse_pose_stamped(data) == (7 * 10**9 + 9, (1, 2, 3), (0.1, 0.2, 0.3, 0.9))


def test_message_definitions_have_every_dependency_once():
    text = msgdefs.definition("requbis_msgs/msg/Stability")
    deps = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert deps == ["std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                    "geometry_msgs/msg/Point", "geometry_msgs/msg/Polygon",
                    "geometry_msgs/msg/Point32"]
    assert text.count(msgdefs.SEPARATOR) == len(deps)
    with pytest.raises(msgdefs.DefinitionNotFound):
        msgdefs.definition("no_such_msgs/msg/Thing")


@functools.cache
def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _joint_state_cdr(k: int, q) -> bytes:
    """A sensor_msgs/JointState in CDR, built by rosbags (no rclpy)."""
    store = _store()
    T = store.types
    msg = T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k, nanosec=5),
                                        frame_id=""),
        name=model.joint_names("snake_a"), position=np.asarray(q, float),
        velocity=np.zeros(7), effort=np.zeros(7))
    return bytes(store.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def _write_bag(directory, n=400, chunk_bytes=20_000, close=True):
    w = bag.BagWriter(directory, "run", chunk_bytes=chunk_bytes)
    qos = [bag.qos_dict(1, 10, 1, 2, 1)]
    js = w.add_topic("/snake_a/joint_states", "sensor_msgs/msg/JointState",
                     msgdefs.definition("sensor_msgs/msg/JointState"), qos, "RIHS01_" + "0" * 64)
    tf = w.add_topic("/tf", tf_frames.TF_MESSAGE_TYPE,
                     msgdefs.definition(tf_frames.TF_MESSAGE_TYPE), qos)
    sent = []
    for k in range(n):
        q = RNG.uniform(-1, 1, 7)
        t = 1_800_000_000_000_000_000 + k * 1_000_000
        w.write(js, _joint_state_cdr(k, q), t, t - 500, k + 1)
        if k % 4 == 0:
            w.write(tf, tf_frames.encode_tf_message(k, tf_frames.joint_transforms("snake_a", q)),
                    t, t)
        sent.append(q)
    return w, (w.close() if close else None), sent


def test_bag_reads_back_with_rosbags_and_mcap(tmp_path, monkeypatch, capsys):
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    _, summary, sent = _write_bag(tmp_path / "b")
    assert summary.counts == {"/snake_a/joint_states": 400, "/tf": 100}
    store = _store()
    with Reader(tmp_path / "b") as reader:  # metadata.yaml as rosbag2 writes it
        assert reader.message_count == 500
        conns = {c.topic: c for c in reader.connections}
        assert conns["/snake_a/joint_states"].msgtype == "sensor_msgs/msg/JointState"
        assert conns["/snake_a/joint_states"].msgcount == 400
        assert conns["/tf"].msgtype == "tf2_msgs/msg/TFMessage"
        assert conns["/snake_a/joint_states"].digest == "RIHS01_" + "0" * 64
        got = [store.deserialize_cdr(raw, c.msgtype).position
               for c, _, raw in reader.messages([conns["/snake_a/joint_states"]])]
    assert np.allclose(got, sent)
    with open(tmp_path / "b" / "run.mcap", "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s.statistics.message_count == 500
        assert {s.schemas[c.schema_id].data.decode() for c in s.channels.values()} == {
            msgdefs.definition("sensor_msgs/msg/JointState"),
            msgdefs.definition(tf_frames.TF_MESSAGE_TYPE)}
        msgs = list(r.iter_messages())
        assert len(msgs) == 500 and all(m.publish_time <= m.log_time for _, _, m in msgs)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert "serialized_metadata" in meta["rosbag2"] and meta["rosbag2"]["ROS_DISTRO"]
    info = bag.read_info(tmp_path / "b")
    assert info.closed and info.messages == 500
    out = io.StringIO()
    assert bag.export_csv(tmp_path / "b", "/snake_a/joint_states", out) == 400
    rows = out.getvalue().splitlines()
    assert rows[0].split(",")[:5] == ["log_time_s", "publish_time_s", "header.stamp.sec",
                                      "header.stamp.nanosec", "header.frame_id"]
    assert float(rows[1].split(",")[rows[0].split(",").index("position.3")]) == \
        pytest.approx(sent[0][3])
    # the command line: -o - is standard output, as no -o is (a review: it made a file "-")
    monkeypatch.chdir(tmp_path)
    assert bag.main(["csv", str(tmp_path / "b"), "/snake_a/joint_states", "-o", "-"]) == 0
    assert capsys.readouterr().out.splitlines() == rows and not (tmp_path / "-").exists()


def test_bag_refuses_what_it_cannot_write(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(bag.BagError, match="cannot create the bag directory"):
        bag.BagWriter(tmp_path / "file" / "bag")
    _write_bag(tmp_path / "old", n=4)
    before = sorted(p.name for p in (tmp_path / "old").iterdir())
    with pytest.raises(bag.BagError, match="exists"):
        bag.BagWriter(tmp_path / "old")
    assert sorted(p.name for p in (tmp_path / "old").iterdir()) == before
    with pytest.raises(bag.BagError, match="compression"):
        bag.BagWriter(tmp_path / "c", compression="gzip")


def test_unclosed_bag_reads_to_its_last_chunk_and_recovers(tmp_path):
    from rosbags.rosbag2 import Reader

    w, _, _ = _write_bag(tmp_path / "k", n=400, close=False)
    w.flush()
    shutil.copytree(tmp_path / "k", tmp_path / "killed")  # as a SIGKILL leaves it
    w.close()
    killed = tmp_path / "killed"
    with open(killed / "run.mcap", "ab") as f:
        f.write(b"\x06" + b"\x00" * 20)  # and a chunk cut off in the middle
    info = bag.read_info(killed)
    assert not info.closed and "breaks off" in info.note
    assert info.topics["/snake_a/joint_states"].count == 400
    s = bag.recover(killed, tmp_path / "fixed")
    assert s.counts == {"/snake_a/joint_states": 400, "/tf": 100}
    with Reader(tmp_path / "fixed") as reader:
        assert reader.message_count == 500


def test_full_disk_stops_the_writer_with_a_closed_bag(tmp_path, monkeypatch):
    from rosbags.rosbag2 import Reader

    calls = {"n": 0}
    real = bag._Space.ensure

    def ensure(self, end):
        calls["n"] += 1
        return real(self, end) if calls["n"] < 5 else False  # the disk fills

    monkeypatch.setattr(bag._Space, "ensure", ensure)
    w, _, _ = _write_bag(tmp_path / "full", n=400, chunk_bytes=4000, close=False)
    assert w.stopped.startswith("disk full") and w.closed
    s = w.summary()
    assert 0 < s.messages < 500 and w.dropped == 500 - s.messages
    with Reader(tmp_path / "full") as reader:
        assert reader.message_count == s.messages
    assert bag.read_info(tmp_path / "full").closed


def test_foxglove_layout_names_the_suites_topics_and_its_own_panels():
    import json
    import re

    layout = json.loads((Path(__file__).resolve().parents[1] / "config"
                         / "foxglove_layout.json").read_text())
    panels = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    suite = {f"/{s}/{t}" for s in ("snake_a", "snake_b") for t in ("joint_states", "stability")}
    suite |= {"/quadruped/stability", "/mode_state", "/robot_description"}
    text = json.dumps(layout["configById"])
    used = set(re.findall(r'"(?:value|topicPath)": "(/[^".]+)', text))
    used |= set(layout["configById"]["3D!robot"]["topics"])
    assert used and used <= suite, used - suite


def test_odometry_becomes_the_odom_to_base_transform():
    """TfSynth turns /<agent>/odom (the gait node's odometry) into odom -> <agent>_base."""
    pytest.importorskip("rclpy")
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    from requbis_ros.topic_tap import TfSynth

    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    msg.header.frame_id, msg.child_frame_id = "odom", "quadruped_base"
    msg.pose.pose.position.x, msg.pose.pose.position.y = 0.25, -0.5
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = 0.6, 0.8
    msg.pose.covariance[0] = 7.0  # (after the pose: not read as it)
    data = bytes(serialize_message(msg))
    assert tf_frames.parse_odometry(data) == (12 * 10**9 + 345, "odom", "quadruped_base",
                                              (0.25, -0.5, 0.0), (0.0, 0.0, 0.6, 0.8))
    synth = TfSynth(("snake_a", "snake_b"))
    (stamp, tf), = synth.feed("/quadruped/odom", data)
    assert stamp == 12 * 10**9 + 345
    assert tf_frames.decode_tf_message(tf) == [
        (stamp, ("odom", "quadruped_base", (0.25, -0.5, 0.0), (0.0, 0.0, 0.6, 0.8)))]
    msg.child_frame_id = "snake_b_base"
    assert len(synth.feed("/snake_b/odom", bytes(serialize_message(msg)))) == 1
    assert synth.feed("/snake_c/odom", data) == []  # not an agent of these snakes


def test_a_disk_that_fills_at_the_metadata_is_a_full_disk_too(tmp_path, monkeypatch):
    """metadata.yaml needs its own bytes beside the space kept in the bag: the disk can
    fill just then (seen in a fresh-clone run). It is the disk full, said so, and the bag
    is closed in its kept space with a metadata.yaml that agrees."""
    import errno as errno_

    from rosbags.rosbag2 import Reader

    calls = {"n": 0}
    real = bag.BagWriter._write_metadata

    def write_metadata(self, flushed):
        calls["n"] += 1
        if calls["n"] == 3:  # the third chunk's: no space left just then
            raise OSError(errno_.ENOSPC, "No space left on device")
        return real(self, flushed)

    monkeypatch.setattr(bag.BagWriter, "_write_metadata", write_metadata)
    w, _, _ = _write_bag(tmp_path / "full", n=400, chunk_bytes=4000, close=False)
    assert w.stopped.startswith("disk full: cannot write metadata.yaml") and w.closed
    s = w.summary()
    with Reader(tmp_path / "full") as reader:
        assert reader.message_count == s.messages > 0
    info = bag.read_info(tmp_path / "full")
    assert info.closed and sum(t.count for t in info.topics.values()) == s.messages


def test_deep_receive_port_profile_is_written_and_removed(monkeypatch):
    """The tap's Fast DDS profile (a deep shared-memory receive port) is offered to the
    participant through the profile variables and removed after; a user's profile stays."""
    from requbis_ros import topic_tap

    for var in topic_tap._PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.delenv("RMW_IMPLEMENTATION", raising=False)
    done, note = topic_tap.deep_receive_port(4096)
    path = Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert note == "" and os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] == str(path)
    root = ET.parse(path).getroot()
    ns = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    assert root.find(".//d:port_queue_capacity", ns).text == "4096"
    assert {e.text for e in root.findall(".//d:userTransports/d:transport_id", ns)} == {
        e.text for e in root.findall(".//d:transport_descriptor/d:transport_id", ns)}
    done()
    assert not path.exists()
    assert not any(var in os.environ for var in topic_tap._PROFILE_VARS)
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/somewhere/mine.xml")
    done, note = topic_tap.deep_receive_port()
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" in note
    done()
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/somewhere/mine.xml"


def _tap_subscriptions(offers: dict, **tap_options) -> dict:
    """{topic: (reliability, durability)} of what a TopicTap subscribes to on a fake graph
    whose ``offers`` are {topic: [(reliability, durability) per publisher]}."""
    from types import SimpleNamespace

    from rclpy.qos import QoSProfile

    from requbis_ros.topic_tap import TopicTap

    class Node:
        def __init__(self):
            self.qos = {}

        def get_topic_names_and_types(self):
            return [(t, ["std_msgs/msg/String"]) for t in offers]

        def get_publishers_info_by_topic(self, topic):
            return [SimpleNamespace(qos_profile=QoSProfile(depth=5, reliability=r, durability=d),
                                    topic_type_hash="") for r, d in offers[topic]]

        def create_subscription(self, cls, topic, cb, qos, **kw):
            self.qos[topic] = (qos.reliability, qos.durability)
            return object()

        def count_publishers(self, topic):
            return len(offers[topic])

    node = Node()
    TopicTap(node, lambda t: None, lambda *a: None, logger=SimpleNamespace(
        warning=print), **tap_options).discover(force=True)
    return node.qos


def test_tap_takes_latched_topics_reliable_and_the_others_as_asked():
    """QoS of the tap's subscriptions: latched topics reliable and transient local; the
    others reliable where every publisher is (rosbag2's rule), best effort with
    ``best_effort=True`` (no acknowledgements for the publishers)."""
    from rclpy.qos import DurabilityPolicy as D
    from rclpy.qos import ReliabilityPolicy as R

    offers = {"/latched": [(R.RELIABLE, D.TRANSIENT_LOCAL)],
              "/reliable": [(R.RELIABLE, D.VOLATILE), (R.RELIABLE, D.VOLATILE)],
              "/mixed": [(R.RELIABLE, D.VOLATILE), (R.BEST_EFFORT, D.VOLATILE)]}
    assert _tap_subscriptions(offers) == {"/latched": (R.RELIABLE, D.TRANSIENT_LOCAL),
                                          "/reliable": (R.RELIABLE, D.VOLATILE),
                                          "/mixed": (R.BEST_EFFORT, D.VOLATILE)}
    assert _tap_subscriptions(offers, best_effort=True) == {
        "/latched": (R.RELIABLE, D.TRANSIENT_LOCAL), "/reliable": (R.BEST_EFFORT, D.VOLATILE),
        "/mixed": (R.BEST_EFFORT, D.VOLATILE)}


def test_tap_leaves_hidden_and_excluded_topics_out_unless_asked():
    """rosbag2's ``record -a`` rule: hidden topics (a name part starting with ``_``, the
    sim bridge's) are not taken unless ``include_hidden``; ``exclude`` always wins."""
    from rclpy.qos import DurabilityPolicy as D
    from rclpy.qos import ReliabilityPolicy as R

    from requbis_ros.node_glue import sim_bus

    bridge = f"{sim_bus('snake_a')}/joint_states"
    names = ["/snake_a/joint_states", bridge, "/_private/x", "/clock"]
    offers = {t: [(R.RELIABLE, D.VOLATILE)] for t in names}

    def taken(**kw):
        return set(_tap_subscriptions(offers, **kw))

    assert bridge == "/snake_a/_sim/joint_states"
    assert taken() == {"/snake_a/joint_states", "/clock"}
    assert taken(include_hidden=True) == set(names)
    assert taken(include_hidden=True, exclude=[bridge, "/clock"]) == {
        "/snake_a/joint_states", "/_private/x"}


def test_tap_counts_gaps_of_one_publisher_and_not_a_second_ones_numbers():
    """``lost`` counts gaps in one publisher's sequence numbers. A second publisher that
    comes and goes between two counts of the publishers (rclpy gives no publisher id)
    makes the numbers go back: no gap is counted from them (a review saw 5363 "lost")."""
    from types import SimpleNamespace

    from requbis_ros.topic_tap import Topic, TopicTap

    queue: list[int] = []

    class Handle:
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def take_message(self, cls, raw):
            if not queue:
                return None
            return b"x", {"publication_sequence_number": queue.pop(0),
                          "received_timestamp": 0, "source_timestamp": 0}

    publishers = {"n": 1}
    node = SimpleNamespace(count_publishers=lambda name: publishers["n"])
    tap = TopicTap(node, lambda t: None, lambda *a: None, logger=SimpleNamespace())
    topic = Topic("/t", "std_msgs/msg/String", [], "", "", False, publishers=1,
                  subscription=SimpleNamespace(handle=Handle(), msg_type=None))
    tap.topics["/t"] = topic

    def take(*seqs):
        queue.extend(seqs)
        tap.take_all()

    take(1, 2, 3, 5)  # 4 lost
    assert (topic.lost, topic.count) == (1, 4)
    take(1, 2, 6, 7)  # another publisher's 1, 2 before the count: not gaps
    assert topic.lost == 1 and topic.mixed
    tap.count_publishers()  # it has gone: counting starts again
    take(8, 9, 12)  # 10, 11 lost
    assert topic.lost == 3 and not topic.mixed
    publishers["n"] = 2
    tap.count_publishers()
    take(13, 20, 1, 30)  # two publishers: no gaps counted
    assert topic.lost == 3
