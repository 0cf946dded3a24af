"""Complete ROS 2 message definitions (``ros2msg``) for bag schemas, without ROS tools.

rosbag2 stores, per topic type, the type's ``.msg`` text followed by every type it uses,
each after a line of 80 ``=`` and a line ``MSG: <package>/msg/<Type>`` (rosbag2's
docs/message_definition_encoding.md); Foxglove, ``mcap`` and ``rosbags`` decode messages
from that text alone. :func:`definition` builds it from the installed ``.msg`` files: those
of every package on ``AMENT_PREFIX_PATH`` (``<prefix>/share/<package>/msg/<Type>.msg``, as
ament_index finds them; in a pip install the venv is such a prefix). ``tf2_msgs/msg/
TFMessage``, which the pip wheels lack, is built in (:mod:`requbis_ros.core.tf_frames`).
"""

from __future__ import annotations

import functools
import os
import re

from requbis_ros.core.tf_frames import TF_MESSAGE_DEFINITION, TF_MESSAGE_TYPE

SEPARATOR = "=" * 80
BUILT_IN = {TF_MESSAGE_TYPE: TF_MESSAGE_DEFINITION}
PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
              "int32", "uint32", "int64", "uint64", "string", "wstring", "time", "duration"}


class DefinitionNotFound(LookupError):
    pass


def split_type(type_name: str) -> tuple[str, str]:
    """'sensor_msgs/msg/JointState' or 'sensor_msgs/JointState' -> ('sensor_msgs', 'JointState')."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a message type name: {type_name!r}")


def _prefixes() -> list[str]:
    return [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    """The ``.msg`` text of one type (no dependencies)."""
    package, name = split_type(type_name)
    full = f"{package}/msg/{name}"
    if full in BUILT_IN:
        return BUILT_IN[full]
    for prefix in _prefixes():
        path = os.path.join(prefix, "share", package, "msg", f"{name}.msg")
        if os.path.isfile(path):
            with open(path, encoding="utf-8") as f:
                return f.read()
    raise DefinitionNotFound(f"no {name}.msg of package {package} under AMENT_PREFIX_PATH")


def dependencies(type_name: str, text: str) -> list[str]:
    """The message types (``pkg/msg/Type``) the fields of ``text`` use, in order, once."""
    package, _ = split_type(type_name)
    out: list[str] = []
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2 or "=" in tokens[1]:  # blank, comment, or a constant
            continue
        base = re.sub(r"(<=\d+)?(\[[^\]]*\])?$", "", tokens[0])
        if base in PRIMITIVES:
            continue
        if "/" in base:
            dep_package, dep_name = split_type(base)
        elif base == "Header":  # ROS 1 shorthand, still accepted by rosidl
            dep_package, dep_name = "std_msgs", "Header"
        else:
            dep_package, dep_name = package, base
        full = f"{dep_package}/msg/{dep_name}"
        if full not in out:
            out.append(full)
    return out


@functools.lru_cache(maxsize=None)
def definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name`` (DefinitionNotFound if any
    ``.msg`` is missing)."""
    package, name = split_type(type_name)
    root = f"{package}/msg/{name}"
    texts = {root: msg_text(root)}
    order: list[str] = []
    stack = list(reversed(dependencies(root, texts[root])))
    while stack:
        dep = stack.pop()
        if dep in texts:
            continue
        texts[dep] = msg_text(dep)
        order.append(dep)
        stack.extend(reversed(dependencies(dep, texts[dep])))
    parts = [texts[root].rstrip("\n")]
    for dep in order:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{texts[dep].rstrip(chr(10))}")
    return "\n".join(parts) + "\n"
