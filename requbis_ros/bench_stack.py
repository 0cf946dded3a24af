"""The suite started for a benchmark and a client of it: :class:`Stack` (bringup on a ROS
domain of its own) and :class:`Client` (an rclpy context and node on that domain), used by
:mod:`requbis_ros.bench` and :mod:`requbis_ros.bench_record`.
"""

from __future__ import annotations

import math
import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import numpy as np

from requbis_ros.core.urdf import SNAKES

REPO = pathlib.Path(__file__).resolve().parents[1]


def stack_env(domain: int) -> dict:
    """The environment of a process on ROS domain ``domain`` (localhost only), with this
    checkout first on the Python path."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + paths)
    return env



def heading(quat: np.ndarray) -> float:
    x, y, z, w = quat
    # world direction of the link's x axis, projected on the ground
    ax = 1 - 2 * (y * y + z * z)
    ay = 2 * (x * y + w * z)
    return math.atan2(ay, ax)


class Stack:
    """The suite started through bringup on a ROS domain of its own (210..230)."""

    def __init__(self, rtf: float, gait: bool = True, lockstep: bool = True,
                 sim_params: dict | None = None, args: tuple = ()):
        self.domain = random.randint(210, 230)
        self.env = stack_env(self.domain)
        cmd = [sys.executable, "-m", "requbis_ros.bringup", *args]
        if rtf is not None:
            cmd += ["--real-time-factor", str(rtf)]
        if not gait:
            cmd.append("--no-gait")
        if not lockstep:
            cmd.append("--no-lockstep")
        for name, value in (sim_params or {}).items():
            cmd += ["--sim-param", f"{name}:={value}"]
        self.proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                                     env=self.env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Client:
    """An rclpy context and node on a stack's domain; ground truth and /clock are taken
    when asked for (requbis_ros.waiting.LatestMessage), so this process costs the stack
    little CPU."""

    def __init__(self, name: str, stack: Stack, track: str | None = None):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from requbis_msgs.srv import SetGait
        from rosgraph_msgs.msg import Clock

        from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

        self.rclpy, self.stack = rclpy, stack
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=stack.domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        manual = ManualCallbackGroup()
        self._poses = {s: LatestMessage(self.node.create_subscription(
            PoseStamped, f"/{s}/ground_truth", _ignore, latest, callback_group=manual))
            for s in SNAKES}
        self._clock = LatestMessage(self.node.create_subscription(
            Clock, "/clock", _ignore, latest, callback_group=manual))
        self.set_gait = self.node.create_client(SetGait, "/set_gait")
        self.SetGait = SetGait
        self.track: list[tuple[float, float, float, float]] = []  # (stamp, x, y, heading)
        if track is not None:  # every ground-truth pose of that snake, by its stamp
            self.node.create_subscription(PoseStamped, f"/{track}/ground_truth",
                                          self._on_track, 100)

    def _on_track(self, msg) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.track.append((stamp, p.x, p.y, heading(np.array([q.x, q.y, q.z, q.w]))))

    def pose(self, snake: str):
        msg = self._poses[snake].take()
        if msg is None:
            return None
        p, q = msg.pose.position, msg.pose.orientation
        return np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])

    @property
    def clock(self) -> float | None:
        msg = self._clock.take()
        return None if msg is None else msg.clock.sec + msg.clock.nanosec * 1e-9

    def spin_until(self, cond, timeout: float, what: str, period: float = 0.02):
        deadline = time.monotonic() + timeout
        while not cond():
            if not self.stack.alive():
                raise RuntimeError(f"the stack died while waiting for {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            self.executor.spin_once(timeout_sec=period)

    def wait_ready(self, timeout: float = 90.0) -> None:
        self.spin_until(lambda: self.clock is not None and self.set_gait.service_is_ready()
                        and all(self.pose(s) is not None for s in SNAKES), timeout,
                        "the stack")

    def gait(self, snake: str, gait: str, speed: float = 1.0, start: float = 0.0) -> None:
        """``start``: sim time to start at (0: at once)."""
        req = self.SetGait.Request(snake=snake, gait=gait, speed=speed)
        req.start.sec, req.start.nanosec = divmod(round(start * 1e9), 1_000_000_000)
        fut = self.set_gait.call_async(req)
        self.spin_until(fut.done, 30.0, f"set_gait {snake} {gait}")
        if not fut.result().success:
            raise RuntimeError(f"set_gait {snake} {gait}: {fut.result().message}")

    def wait_sim(self, seconds: float, rtf: float) -> None:
        """Until ``seconds`` of sim time have passed (wall deadline from the pacing)."""
        t0 = self.clock
        self.spin_until(lambda: self.clock >= t0 + seconds, 60 + 4 * seconds / max(rtf, 0.05),
                        f"{seconds} s of sim time", period=0.05)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _ignore(msg) -> None:
    """A subscription's callback where LatestMessage takes the messages (rclpy wants one)."""


def stop_bringup(proc: subprocess.Popen) -> int:
    """SIGINT to a bringup's process group (SIGKILL after 20 s); its exit status."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait()
    return proc.returncode
