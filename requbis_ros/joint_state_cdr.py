"""sensor_msgs/JointState as the bytes on the wire (CDR), for the sim bridge's hot topics.

The sim and the drivers exchange a JointState per snake every control period (120 Hz).
rclpy converts every message between Python objects and C structs on both sides, which
here costs more than the bytes (about 0.15 ms a message after a wake-up). The bridge's
loops therefore publish and take these messages serialized (rclpy's ``publish(bytes)``
and ``raw=True`` subscriptions) and read and write the few fields themselves with this
codec: the same JointState on the topic, for every other subscriber (``ros2 topic echo``,
the recorder, ...), and no Python message objects in the loops.

The format is what rclpy's :func:`rclpy.serialization.serialize_message` writes (Fast DDS,
CDR little endian, encapsulation ``00 01 00 00``): a 4-byte header, then ``int32 sec``,
``uint32 nanosec``, the frame id (``uint32`` length with the NUL, the bytes, the NUL), the
names (``uint32`` count, then each a string as above, each length 4-aligned), then
position, velocity and effort (``uint32`` count, and when not empty, 8-aligned float64s;
alignment counted from the end of the 4-byte header). test/test_joint_state_cdr.py checks the
codec against rclpy's serializer both ways.
"""

from __future__ import annotations

import struct
from typing import Sequence

import numpy as np

HEADER = b"\x00\x01\x00\x00"  # CDR little endian


class CdrError(ValueError):
    """Bytes that are not a JointState this codec reads."""


def _string(text: str, offset: int) -> tuple[bytes, int]:
    """A CDR string at ``offset`` (4-aligned before its length): (bytes, new offset)."""
    pad = (-offset) % 4
    raw = text.encode() + b"\x00"
    out = b"\x00" * pad + struct.pack("<I", len(raw)) + raw
    return out, offset + len(out)


def encode_prefix(names: Sequence[str], frame_id: str = "") -> bytes:
    """Everything after the stamp up to the position count: frame id and names. Fixed for
    a snake, so :class:`JointStateCodec` makes it once."""
    out, offset = b"", 12  # header 4 + sec 4 + nanosec 4
    part, offset = _string(frame_id, offset)
    out += part
    pad = (-offset) % 4
    out += b"\x00" * pad + struct.pack("<I", len(names))
    offset += pad + 4
    for name in names:
        part, offset = _string(name, offset)
        out += part
    return out


def _doubles(values, offset: int) -> tuple[bytes, int]:
    pad = (-offset) % 4
    n = 0 if values is None else len(values)
    out = b"\x00" * pad + struct.pack("<I", n)
    offset += pad + 4
    if n:
        pad = (4 - offset) % 8  # 8-aligned from the end of the 4-byte header
        out += b"\x00" * pad + np.asarray(values, dtype="<f8").tobytes()
        offset += pad + 8 * n
    return out, offset


def frame_id_field(frame_id: str) -> bytes:
    """The bytes of ``frame_id`` as it stands at offset 12 of a serialized JointState (its
    length, the text, the NUL): what :meth:`JointStateCodec.has_frame_id` compares."""
    raw = frame_id.encode() + b"\x00"
    return struct.pack("<I", len(raw)) + raw


class JointStateCodec:
    """Encodes JointStates for fixed ``names`` (and ``frame_id``); decodes any JointState."""

    def __init__(self, names: Sequence[str], frame_id: str = ""):
        self.names = list(names)
        self.frame_id = frame_id
        self._prefix = encode_prefix(self.names, frame_id)
        self._frame_field = frame_id_field(frame_id)

    def has_frame_id(self, data: bytes) -> bool:
        """Whether the serialized JointState ``data`` has this codec's frame id (one slice
        compared: the sim's identity on the hot topics, docs/DESIGN.md)."""
        return data[12:12 + len(self._frame_field)] == self._frame_field

    @staticmethod
    def frame_id_of(data: bytes) -> str:
        """The frame id of a serialized JointState; CdrError if the bytes are not one."""
        try:
            if data[:4] != HEADER:
                raise CdrError(f"not little-endian CDR (header {bytes(data[:4]).hex()})")
            n = struct.unpack_from("<I", data, 12)[0]
            if n == 0 or 16 + n > len(data):
                raise CdrError("the frame id runs past the end")
            return bytes(data[16:15 + n]).decode()
        except (struct.error, UnicodeDecodeError) as e:
            raise CdrError(f"not a JointState: {e}") from None

    def encode(self, stamp_ns: int, positions, velocities=None, efforts=None) -> bytes:
        """The serialized JointState (stamp in ns, arrays of len(names) or None = empty)."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        out = HEADER + struct.pack("<iI", sec, nanosec) + self._prefix
        offset = len(out)
        for values in (positions, velocities, efforts):
            part, offset = _doubles(values, offset)
            out += part
        return out

    @staticmethod
    def decode(data: bytes) -> tuple[int, list[str], np.ndarray, np.ndarray, np.ndarray]:
        """(stamp ns, names, positions, velocities, efforts) of a serialized JointState;
        CdrError if the bytes are not one."""
        try:
            if data[:4] != HEADER:
                raise CdrError(f"not little-endian CDR (header {bytes(data[:4]).hex()})")
            sec, nanosec = struct.unpack_from("<iI", data, 4)
            offset = 12
            n = struct.unpack_from("<I", data, offset)[0]
            offset += 4 + n
            names = []
            offset += (-offset) % 4
            count = struct.unpack_from("<I", data, offset)[0]
            offset += 4
            if count > len(data):
                raise CdrError(f"{count} names in {len(data)} bytes")
            for _ in range(count):
                offset += (-offset) % 4
                n = struct.unpack_from("<I", data, offset)[0]
                if n == 0 or offset + 4 + n > len(data):
                    raise CdrError("a name runs past the end")
                names.append(bytes(data[offset + 4:offset + 3 + n]).decode())
                offset += 4 + n
            arrays = []
            for _ in range(3):
                offset += (-offset) % 4
                n = struct.unpack_from("<I", data, offset)[0]
                offset += 4
                if n:
                    offset += (4 - offset) % 8
                    if offset + 8 * n > len(data):
                        raise CdrError("an array runs past the end")
                    arrays.append(np.frombuffer(data, dtype="<f8", count=n, offset=offset))
                    offset += 8 * n
                else:
                    arrays.append(np.empty(0))
        except (struct.error, UnicodeDecodeError, IndexError) as e:
            raise CdrError(f"not a JointState: {e}") from None
        return sec * 1_000_000_000 + nanosec, names, arrays[0], arrays[1], arrays[2]
