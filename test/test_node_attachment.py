"""/<snake>/set_attachment and /<snake>/attached through ROS, sim and drivers as processes.

Two worlds: the default spawn (0.30 m apart: every engage is refused, nothing moves), and
the two snakes spawned side by side in the attached pose (``snake_a.spawn`` /
``snake_b.spawn`` from ``world.attached_spawns``), where snake_a joins them and both
drivers report it.
"""

from __future__ import annotations

import pytest

rclpy = pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.srv import SetAttachment  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402

from requbis_sim.world import attached_spawns  # noqa: E402

START = 60.0  # s for a process to come up on a loaded 2-core machine
CALL = 30.0  # s for a service answer (the rack's motion included)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Attachment:
    def __init__(self, ros, procs):
        self.ros, self.procs = ros, procs
        self.clients = {s: ros.node.create_client(SetAttachment, f"/{s}/set_attachment")
                        for s in ("snake_a", "snake_b")}
        self.attached = {s: ros.subscribe(f"/{s}/attached", Bool, LATCHED)
                         for s in ("snake_a", "snake_b")}

    def call(self, snake: str, engage: bool) -> SetAttachment.Response:
        client = self.clients[snake]
        self.ros.spin_until(lambda: client.service_is_ready(), START,
                            f"/{snake}/set_attachment", self.procs)
        future = client.call_async(SetAttachment.Request(engage=engage))
        self.ros.spin_until(future.done, CALL, f"/{snake}/set_attachment answer", self.procs)
        return future.result()

    def wait_attached(self, snake: str, value: bool) -> None:
        inbox = self.attached[snake]
        self.ros.spin_until(lambda: inbox.last is not None and inbox.last.data == value,
                            START, f"/{snake}/attached = {value}", self.procs)


def start_system(logs, env, snakes, sim_params=None):
    sim = rosproc.start_node("sim", log_dir=logs, env=env,
                             params={"real_time_factor": 1.0, **(sim_params or {})})
    drivers = [rosproc.start_node(
        "driver", label=f"driver_{s}", namespace=f"/{s}", log_dir=logs, env=env,
        params={"snake": s, "use_sim_time": True, "connect_timeout": START,
                "attachment_timeout": CALL / 2})
        for s in snakes]
    return [sim] + drivers


def stop(procs):
    for proc in reversed(procs):
        proc.stop()


def test_engage_refused_when_not_aligned(tmp_path):
    env = rosproc.isolated_env()
    procs = start_system(tmp_path, env, ["snake_a"])
    ros = rosproc.RosClient("test_node_attachment_refused")
    try:
        procs[1].wait_for_log("holding", START)
        att = Attachment(ros, procs)
        res = att.call("snake_a", True)
        assert not res.success
        # default spawn: snake_b 0.30 m to +y, where snake_a's rack wants it 52 mm to +y
        assert res.message.startswith("not aligned with snake_b (position error 248."), \
            res.message
        assert res.message.endswith("need < 5 mm, < 3 deg)")
        att.wait_attached("snake_a", False)
        res = att.call("snake_a", False)
        assert (res.success, res.message) == (False, "already released")
        assert "Traceback" not in procs[1].log_text()
    finally:
        ros.close()
        stop(procs)


def test_engage_and_release_side_by_side(tmp_path):
    env = rosproc.isolated_env()
    spawn = attached_spawns(gap=0.0005)
    params = {f"{s}.spawn": [float(v) for v in sp.as_list()] for s, sp in spawn.items()}
    procs = start_system(tmp_path, env, ["snake_a", "snake_b"], params)
    ros = rosproc.RosClient("test_node_attachment_joined")
    try:
        for proc in procs[1:]:
            proc.wait_for_log("holding", START)
        att = Attachment(ros, procs)
        att.wait_attached("snake_a", False)
        att.wait_attached("snake_b", False)
        res = att.call("snake_a", True)
        assert res.success, res.message
        assert res.message.startswith("attached to snake_b"), res.message
        att.wait_attached("snake_a", True)
        att.wait_attached("snake_b", True)  # snake_b's driver sees the joint from its poll
        res = att.call("snake_b", True)
        assert (res.success, res.message) == (False, "already attached to snake_a")
        res = att.call("snake_b", False)
        assert not res.success and "held by snake_a's rack" in res.message, res.message
        res = att.call("snake_a", False)
        assert res.success and res.message.startswith("released from snake_b"), res.message
        att.wait_attached("snake_a", False)
        att.wait_attached("snake_b", False)
        for proc in procs:
            assert "Traceback" not in proc.log_text()
    finally:
        ros.close()
        stop(procs)
