"""The JointState CDR codec of the sim bridge against rclpy's own serializer, both ways."""

from __future__ import annotations

import random

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from requbis_ros.joint_state_cdr import CdrError, JointStateCodec  # noqa: E402


def message(rng: random.Random, names, arrays, frame_id="") -> JointState:
    m = JointState()
    m.header.stamp.sec = rng.randrange(0, 2**31 - 1)
    m.header.stamp.nanosec = rng.randrange(0, 10**9)
    m.header.frame_id = frame_id
    m.name = list(names)
    m.position, m.velocity, m.effort = ([float(x) for x in a] for a in arrays)
    return m


@pytest.mark.parametrize("seed", range(40))
def test_encode_is_what_rclpy_reads(seed):
    rng = random.Random(seed)
    names = [f"snake_{rng.choice('ab')}_joint_{i}" + "x" * rng.randrange(4)
             for i in range(rng.randrange(0, 9))]
    n = len(names)
    arrays = [np.array([rng.uniform(-1e3, 1e3) for _ in range(k)])
              for k in (n, rng.choice([0, n]), rng.choice([0, n]))]
    frame = rng.choice(["", "w", "world", "ab"])
    ref = message(rng, names, arrays, frame)
    stamp = ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec
    data = JointStateCodec(names, frame).encode(stamp, *[a if len(a) else None for a in arrays])
    back = deserialize_message(data, JointState)
    assert back == ref
    # and decode reads rclpy's bytes (which carry uninitialised padding and a tail)
    t, got_names, q, v, e = JointStateCodec.decode(serialize_message(ref))
    assert t == stamp and got_names == names
    for a, b in zip((q, v, e), arrays):
        np.testing.assert_array_equal(a, b)


def test_decode_refuses_what_is_not_a_joint_state():
    good = JointStateCodec(["a", "b"]).encode(1, [1.0, 2.0], [0.0, 0.0], [0.0, 0.0])
    for bad in (b"", b"\x01\x00\x00\x00" + good[4:], good[:20], good[:-9]):
        with pytest.raises(CdrError):
            JointStateCodec.decode(bad)


@pytest.mark.parametrize("frame", ["", "a", "3f9c2a71d0e4", "sim é"])
def test_frame_id_read_from_rclpys_bytes(frame):
    """The sim's identity travels in the frame id: read back from what rclpy writes, and
    compared by one slice; another identity (also one that starts the same) is not it."""
    rng = random.Random(7)
    names = [f"snake_a_joint_{i}" for i in range(7)]
    data = serialize_message(message(rng, names, [np.zeros(7)] * 3, frame))
    assert JointStateCodec.frame_id_of(data) == frame
    assert JointStateCodec(names, frame).has_frame_id(data)
    for other in (frame + "x", frame[:-1], "b" + frame):
        if other != frame:
            assert not JointStateCodec(names, other).has_frame_id(data)


def test_frame_id_of_bytes_that_are_no_joint_state():
    for bad in (b"", b"\x00\x01\x00\x00" + b"\x00" * 8, b"\x01\x00\x00\x00" + b"\x00" * 20,
                b"\x00\x01\x00\x00" + b"\x00" * 8 + b"\xff\x00\x00\x00abc"):
        with pytest.raises(CdrError):
            JointStateCodec.frame_id_of(bad)
