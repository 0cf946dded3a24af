"""The robot's TF frames and description for bags and live views, without ROS.

What robot_state_publisher does in a ROS install, from the core's forward kinematics
(:func:`requbis_ros.core.model.link_frames`), for machines without it:

- :func:`joint_transforms`: per snake, the transform of every URDF joint (parent link ->
  child link: ``<snake>_link_i`` -> ``<snake>_link_{i+1}``) at the joint angles ``q``;
- :func:`root_transform`: ``world`` -> ``<snake>_link_0`` from the ground truth (the world
  pose of ``<snake>_link_3``, which the sim publishes) and ``q``;
- :func:`static_transforms`: the racks (``<snake>_link_3`` -> ``<snake>_rack_link``),
  drawn retracted: no topic carries the rack's travel;
- :func:`robot_description`: one URDF of both snakes under a ``world`` link (a floating
  joint each), as ``/robot_description`` carries for a viewer;
- :func:`encode_tf_message`: a list of transforms as the CDR bytes of a
  ``tf2_msgs/msg/TFMessage`` (the tf2_msgs package is not among the pip wheels, so the
  message is encoded here; :data:`TF_MESSAGE_DEFINITION` is its ``.msg`` text).

A transform is ``(parent, child, (x, y, z), (qx, qy, qz, qw))`` (:data:`Transform`): a
point in the child frame maps to the parent frame by the rotation, then the translation.
The joints' transforms come from the URDF's joint origins and axes (cheap: no matrices);
a test checks that their chain is :func:`model.link_frames`.
"""

from __future__ import annotations

import math
import re
import struct

import numpy as np

from . import model as m
from . import urdf

WORLD = "world"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
TF_MESSAGE_DEFINITION = "geometry_msgs/TransformStamped[] transforms\n"

# (parent, child, (x, y, z), (qx, qy, qz, qw)): child frame -> parent frame
Transform = tuple[str, str, tuple[float, float, float], tuple[float, float, float, float]]
_ORIGINS = tuple(tuple(float(v) for v in m.joint_origin_in_parent(i)) for i in range(m.N_JOINTS))
_LINK_NAMES: dict[str, list[str]] = {}


def joint_transforms(prefix: str, q) -> list[Transform]:
    """The 7 servo joints of snake ``prefix`` at angles ``q``: ``<prefix>_link_i`` ->
    ``<prefix>_link_{i+1}``, as the URDF has them (origin, then a turn about the axis)."""
    names = _LINK_NAMES.get(prefix) or _LINK_NAMES.setdefault(prefix, m.link_names(prefix))
    out = []
    for i in range(m.N_JOINTS):
        h = 0.5 * float(q[i])
        s = math.sin(h)
        rot = (0.0, s, 0.0, math.cos(h)) if m.JOINT_AXES[i] == "y" else (0.0, 0.0, s, math.cos(h))
        out.append((names[i], names[i + 1], _ORIGINS[i], rot))
    return out


def root_transform(q, centre_position, centre_orientation) -> tuple:
    """``world`` -> ``link_0`` as ((x, y, z), (qx, qy, qz, qw)) given the world pose of
    ``link_3`` (position, quaternion x y z w) at angles ``q``."""
    p, r = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    for _, _, origin, rot in joint_transforms("", q)[:m.CENTRE_LINK]:
        p, r = compose(p, r, origin, rot)
    ip, ir = invert(p, r)
    c = tuple(float(v) for v in centre_orientation)
    n = math.sqrt(sum(v * v for v in c))
    if not (n > 0 and math.isfinite(n)):
        raise ValueError(f"not a rotation quaternion: {centre_orientation}")
    c = tuple(v / n for v in c)
    return compose(tuple(float(v) for v in centre_position), c, ip, ir)


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _qrot(r, v):
    x, y, z, _ = _qmul(_qmul(r, (v[0], v[1], v[2], 0.0)), (-r[0], -r[1], -r[2], r[3]))
    return (x, y, z)


def compose(p1, r1, p2, r2):
    """(p1, r1) then (p2, r2): the pose of frame 2 given in frame 1's parent."""
    d = _qrot(r1, p2)
    return (p1[0] + d[0], p1[1] + d[1], p1[2] + d[2]), _qmul(r1, r2)


def invert(p, r):
    ri = (-r[0], -r[1], -r[2], r[3])
    d = _qrot(ri, p)
    return (-d[0], -d[1], -d[2]), ri


def static_transforms(prefix: str) -> list[Transform]:
    """The rack link on its prismatic joint at 0 (retracted), on the centre link."""
    origin = (float(m.link_com(m.CENTRE_LINK)[0]), 0.0, 0.0)  # the URDF joint's origin
    return [(f"{prefix}_link_{m.CENTRE_LINK}", f"{prefix}_rack_link", origin,
             (0.0, 0.0, 0.0, 1.0))]


def from_matrix(parent: str, child: str, t: np.ndarray) -> Transform:
    t = np.asarray(t, dtype=float)
    return (parent, child, tuple(float(v) for v in t[:3, 3]), quaternion(t))


def to_matrix(transform: Transform) -> np.ndarray:
    return pose_matrix(transform[2], transform[3])


def pose_matrix(position, quaternion) -> np.ndarray:
    """4x4 from a position (x, y, z) and a quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quaternion)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (n > 0 and math.isfinite(n)):
        raise ValueError(f"not a rotation quaternion: {quaternion}")
    x, y, z, w = x / n, y / n, z / n, w / n
    t = np.eye(4)
    t[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    t[:3, 3] = [float(v) for v in position]
    return t


def quaternion(t: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation of ``t`` (w >= 0)."""
    r = np.asarray(t, dtype=float)[:3, :3]
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, \
            (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, \
            (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, \
            (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, \
            (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return x / n, y / n, z / n, w / n


# --- CDR (XCDR1, little endian) of tf2_msgs/msg/TFMessage ---------------------------


def _string(buf: bytearray, text: str) -> None:
    data = text.encode() + b"\0"
    buf += b"\0" * (-len(buf) % 4)
    buf += struct.pack("<I", len(data))
    buf += data


def encode_tf_message(stamp_ns: int, transforms) -> bytes:
    """CDR bytes of a TFMessage: each :data:`Transform` stamped ``stamp_ns``.

    Alignment is counted from the end of the 4-byte encapsulation header, as rmw does."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise ValueError(f"stamp out of range: {stamp_ns} ns")
    buf = bytearray()
    buf += struct.pack("<I", len(transforms))
    for parent, child, (x, y, z), (qx, qy, qz, qw) in transforms:
        buf += b"\0" * (-len(buf) % 4)
        buf += struct.pack("<iI", sec, nsec)
        _string(buf, parent)
        _string(buf, child)
        buf += b"\0" * (-len(buf) % 8)
        buf += struct.pack("<7d", x, y, z, qx, qy, qz, qw)
    return b"\x00\x01\x00\x00" + bytes(buf)


def decode_tf_message(data: bytes) -> list[tuple[int, Transform]]:
    """The inverse of :func:`encode_tf_message`: (stamp_ns, transform) per transform
    (for tests and tools; any CDR TFMessage of a little-endian writer)."""
    if data[:2] != b"\x00\x01":
        raise ValueError("not little-endian CDR")
    body, pos = memoryview(data)[4:], 0

    def align(n):
        nonlocal pos
        pos += -pos % n

    def u32():
        nonlocal pos
        align(4)
        v = struct.unpack_from("<I", body, pos)[0]
        pos += 4
        return v

    def string():
        nonlocal pos
        n = u32()
        s = bytes(body[pos:pos + n - 1]).decode()
        pos += n
        return s

    out = []
    for _ in range(u32()):
        align(4)
        sec, nsec = struct.unpack_from("<iI", body, pos)
        pos += 8
        parent, child = string(), string()
        align(8)
        x, y, z, qx, qy, qz, qw = struct.unpack_from("<7d", body, pos)
        pos += 56
        out.append((sec * 1_000_000_000 + nsec, (parent, child, (x, y, z), (qx, qy, qz, qw))))
    return out


# --- reading the two messages TF is made of, straight from their CDR bytes -----------
# (rclpy's deserialize_message builds Python message objects: about a millisecond each)


class _Cdr:
    __slots__ = ("data", "pos")

    def __init__(self, data: bytes):
        if data[:2] != b"\x00\x01":
            raise ValueError("not little-endian CDR")
        self.data, self.pos = memoryview(data)[4:], 0

    def u32(self) -> int:
        self.pos += -self.pos % 4
        v = _U32.unpack_from(self.data, self.pos)[0]
        self.pos += 4
        return v

    def string(self) -> str:
        n = self.u32()
        s = bytes(self.data[self.pos:self.pos + n - 1]).decode()
        self.pos += n
        return s

    def doubles(self, n: int) -> tuple:
        self.pos += -self.pos % 8
        v = struct.unpack_from(f"<{n}d", self.data, self.pos)
        self.pos += 8 * n
        return v

    def header(self) -> int:
        sec, nsec = _STAMP.unpack_from(self.data, 0)
        self.pos = 8
        self.string()  # frame_id
        return sec * 1_000_000_000 + nsec


_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")


def parse_joint_state(data: bytes) -> tuple[int, list[str], tuple]:
    """(stamp ns, names, positions) of a serialized sensor_msgs/JointState."""
    r = _Cdr(data)
    stamp = r.header()
    names = [r.string() for _ in range(r.u32())]
    positions = r.doubles(r.u32())
    return stamp, names, positions


def parse_pose_stamped(data: bytes) -> tuple[int, tuple, tuple]:
    """(stamp ns, (x, y, z), (qx, qy, qz, qw)) of a serialized geometry_msgs/PoseStamped."""
    r = _Cdr(data)
    stamp = r.header()
    v = r.doubles(7)
    return stamp, v[:3], v[3:]


def parse_odometry(data: bytes) -> tuple[int, str, str, tuple, tuple]:
    """(stamp ns, frame_id, child_frame_id, (x, y, z), (qx, qy, qz, qw)) of a serialized
    nav_msgs/Odometry."""
    r = _Cdr(data)
    sec, nsec = _STAMP.unpack_from(r.data, 0)
    r.pos = 8
    frame = r.string()
    child = r.string()
    v = r.doubles(7)
    return sec * 1_000_000_000 + nsec, frame, child, v[:3], v[3:]


# --- the robot description -----------------------------------------------------------


def robot_description(snakes=urdf.SNAKES) -> str:
    """One URDF with both snakes: a ``world`` root link and a floating joint
    ``world`` -> ``<snake>_link_0`` each (placed by TF), materials once."""
    materials, bodies = {}, []
    for prefix in snakes:
        text = urdf.render(prefix)
        inner = text.split("\n", 1)[1]  # drop the XML declaration
        inner = re.sub(r"<!--.*?-->\n", "", inner)
        inner = re.sub(r"<robot name=\"[^\"]*\">\n", "", inner).replace("</robot>\n", "")
        for mat in re.findall(r"  <material name=\"[^\"]+\"><color rgba=\"[^\"]+\"/></material>\n",
                              inner):
            materials[mat] = None
            inner = inner.replace(mat, "")
        bodies.append(inner.rstrip("\n"))
        bodies.append("\n".join([
            f'  <joint name="{WORLD}_to_{prefix}" type="floating">',
            f'    <parent link="{WORLD}"/>',
            f'    <child link="{prefix}_link_0"/>',
            "  </joint>"]))
    return ('<?xml version="1.0"?>\n'
            "<!-- Generated by requbis_ros.core.tf_frames from requbis_ros/core/model.py. -->\n"
            '<robot name="requbis">\n' + "".join(materials) + f'  <link name="{WORLD}"/>\n'
            + "\n".join(bodies) + "\n</robot>\n")
