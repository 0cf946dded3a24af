"""Benchmarks: ``make bench`` prints a table and writes ``build/bench/results.json``.

Every figure is measured here, in one run, on this machine (a flat JSON object, name to
number):

- ``gait.<name>.body_lengths_per_cycle``: ground-truth displacement of the snake's centre
  link on the ground plane over whole gait cycles, in body lengths (0.674 m) per cycle,
  with the full stack (sim, driver, gait node), the sim paced at ``--gait-rtf`` (0.3:
  on 2 cores the PyBullet shared-memory server's busy-waiting thread takes one core, and
  at real time the drivers then miss control ticks; ``gait.real_time_factor`` records it).
- ``gait.<name>.drift_deg_per_cycle``: change of heading of the centre link's long axis
  per cycle (absolute value): how much the gait turns the snake.
- ``sim.real_time_factor``: sim seconds per wall second with both snakes, both drivers and
  the gait node up and both snakes crawling, the sim free-running (real_time_factor 0).
- ``sim.raw_real_time_factor``: the same world stepped by PyBullet alone (DIRECT, the same
  bodies, physics rate and motor commands every step), in the same run.
- ``latency.trajectory_to_motor_p50_ms`` / ``_p99_ms``: wall time from publishing a
  JointTrajectory to the simulated motor target having changed, seen from a separate
  shared-memory client as the sign flip of the joint's applied motor torque (so the figure
  includes ROS delivery, the driver's control tick and the physics step that applies it).

- ``bus.hz``, ``bus.ratio_to_wire_limit``, ``bus.naive_hz``, ``bus.fixed_*``: the dynamixel
  loop against the virtual bus with wire timing (requbis_ros.bench_bus documents the
  figures and the limits); ``bus.fifo_*``: the same under SCHED_FIFO, when permitted.

Run ``python -m requbis_ros.bench --help`` for options (``--only`` to run a subset).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import numpy as np

from requbis_ros.core import model as m
from requbis_ros.core.urdf import SNAKES

BODY_LENGTH = sum(m.link_lengths())
RESULTS = pathlib.Path("build/bench/results.json")


# --- process handling ----------------------------------------------------------------


class Stack:
    """The suite started through bringup, on a fresh shared-memory key."""

    def __init__(self, rtf: float, gait: bool = True, sim_params: dict | None = None):
        self.shm_key = random.randint(20000, 60000)
        cmd = [sys.executable, "-m", "requbis_ros.bringup", "--shm-key", str(self.shm_key),
               "--real-time-factor", str(rtf)]
        if not gait:
            cmd.append("--no-gait")
        for name, value in (sim_params or {}).items():
            cmd += ["--sim-param", f"{name}:={value}"]
        self.proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Client:
    """An rclpy node for the benchmarks, on sim time."""

    def __init__(self, name: str):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.parameter import Parameter
        from requbis_msgs.srv import SetGait
        from rosgraph_msgs.msg import Clock

        self.rclpy = rclpy
        self.node = rclpy.create_node(
            name, parameter_overrides=[Parameter("use_sim_time", value=True)])
        self.poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.clock = None
        for s in SNAKES:
            self.node.create_subscription(PoseStamped, f"/{s}/ground_truth", self._pose(s), 10)
        self.node.create_subscription(Clock, "/clock", self._clock, 10)
        self.set_gait = self.node.create_client(SetGait, "/set_gait")
        self.SetGait = SetGait

    def _pose(self, snake):
        def cb(msg):
            p, q = msg.pose.position, msg.pose.orientation
            self.poses[snake] = (np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))

        return cb

    def _clock(self, msg):
        self.clock = msg.clock.sec + msg.clock.nanosec * 1e-9

    def spin_until(self, cond, timeout: float, what: str, stack: Stack | None = None):
        deadline = time.monotonic() + timeout
        while not cond():
            if stack is not None and not stack.alive():
                raise RuntimeError(f"the stack died while waiting for {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            self.rclpy.spin_once(self.node, timeout_sec=0.02)

    def gait(self, snake: str, gait: str) -> None:
        fut = self.set_gait.call_async(self.SetGait.Request(snake=snake, gait=gait, speed=1.0))
        self.spin_until(fut.done, 10.0, f"set_gait {snake} {gait}")
        if not fut.result().success:
            raise RuntimeError(f"set_gait {snake} {gait}: {fut.result().message}")

    def close(self):
        self.node.destroy_node()


def heading(quat: np.ndarray) -> float:
    x, y, z, w = quat
    # world direction of the link's x axis, projected on the ground
    ax = 1 - 2 * (y * y + z * z)
    ay = 2 * (x * y + w * z)
    return math.atan2(ay, ax)


# --- benchmarks ----------------------------------------------------------------------


def bench_gaits(cycles: float, rtf: float) -> dict:
    import yaml

    from requbis_ros.core.gaits import SNAKE_GAITS, load_gaits
    from requbis_ros.gait_node import default_params_file

    with open(default_params_file(), encoding="utf-8") as f:
        gaits = load_gaits(yaml.safe_load(f)["gait"]["ros__parameters"]["gaits"])
    out = {"gait.real_time_factor": rtf}
    for name in SNAKE_GAITS:
        # lateral undulation needs anisotropic friction on flat ground (README, Simulation)
        sim_params = {"anisotropic_friction": "[0.1,1.0,1.0]"} if name == "lateral_undulation" \
            else {}
        period = gaits[name].period()
        with Stack(rtf=rtf, sim_params=sim_params) as stack:
            c = Client("bench_gait")
            try:
                c.spin_until(lambda: all(s in c.poses for s in SNAKES) and c.clock is not None
                             and c.set_gait.service_is_ready(), 60, "the stack", stack)
                c.gait("snake_a", name)
                t_start = c.clock
                # one cycle to settle into the gait, then measure whole cycles
                c.spin_until(lambda: c.clock >= t_start + period, 60 + 2 * period / rtf, "settle",
                             stack)
                p0, q0 = c.poses["snake_a"]
                t0 = c.clock
                h0, h_prev, turned = heading(q0), heading(q0), 0.0

                def done():
                    nonlocal h_prev, turned
                    h = heading(c.poses["snake_a"][1])
                    turned += math.remainder(h - h_prev, 2 * math.pi)
                    h_prev = h
                    return c.clock >= t0 + cycles * period

                c.spin_until(done, 60 + 3 * cycles * period / rtf, f"{name} cycles", stack)
                p1, _ = c.poses["snake_a"]
                n = (c.clock - t0) / period
                dist = float(np.hypot(*(p1 - p0)[:2]))
                out[f"gait.{name}.body_lengths_per_cycle"] = dist / BODY_LENGTH / n
                out[f"gait.{name}.drift_deg_per_cycle"] = abs(math.degrees(turned)) / n
                print(f"  {name}: {dist:.3f} m in {n:.2f} cycles, turned "
                      f"{math.degrees(turned):+.1f} deg (h0 {math.degrees(h0):.0f} deg)",
                      flush=True)
            finally:
                c.close()
    return out


def bench_rtf(seconds: float) -> dict:
    from requbis_sim.world import World

    # raw PyBullet stepping of the same world, same motor commands, no ROS
    raw = World.benchmark_raw(seconds=seconds)
    with Stack(rtf=0.0) as stack:
        c = Client("bench_rtf")
        try:
            c.spin_until(lambda: c.clock is not None and c.set_gait.service_is_ready(), 60,
                         "the stack", stack)
            for s in SNAKES:
                c.gait(s, "linear_progression")
            sim0, wall0 = c.clock, time.monotonic()
            c.spin_until(lambda: time.monotonic() - wall0 >= seconds, seconds + 30, "rtf", stack)
            rtf = (c.clock - sim0) / (time.monotonic() - wall0)
        finally:
            c.close()
    return {"sim.real_time_factor": rtf, "sim.raw_real_time_factor": raw}


def bench_latency(samples: int) -> dict:
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from requbis_sim.pybullet_backend import SharedMemoryClient

    joint = 3
    names = m.joint_names("snake_a")
    lat = []
    with Stack(rtf=1.0, gait=False) as stack:
        c = Client("bench_latency")
        try:
            pub = c.node.create_publisher(JointTrajectory, "/snake_a/joint_trajectory", 10)
            c.spin_until(lambda: c.clock is not None and pub.get_subscription_count() > 0, 60,
                         "the driver", stack)
            # the drivers share the sim's one client slot through its lock (pybullet_backend)
            sim = SharedMemoryClient(stack.shm_key, timeout=30.0)
            body = sim.find_body("snake_a")
            target = 0.3
            for k in range(samples + 5):
                target = -target
                msg = JointTrajectory(joint_names=[names[joint]])
                msg.points = [JointTrajectoryPoint(positions=[target],
                                                   time_from_start=Duration(sec=0, nanosec=0))]
                t_pub = time.perf_counter()
                pub.publish(msg)
                deadline = t_pub + 2.0
                while True:
                    torque = sim.getJointState(body, joint)[3]
                    if torque * target > 0 and abs(torque) > 0.05:
                        break
                    if time.perf_counter() > deadline:
                        raise TimeoutError("the motor target did not change within 2 s")
                    time.sleep(0.0002)  # poll gently: the drivers wait for the same lock
                if k >= 5:  # the first few warm up discovery and caches
                    lat.append((time.perf_counter() - t_pub) * 1000.0)
                # let the joint start moving before the next flip
                t_wait = time.perf_counter() + 0.05
                while time.perf_counter() < t_wait:
                    c.rclpy.spin_once(c.node, timeout_sec=0.01)
            sim.close()
        finally:
            c.close()
    return {"latency.trajectory_to_motor_p50_ms": float(np.percentile(lat, 50)),
            "latency.trajectory_to_motor_p99_ms": float(np.percentile(lat, 99))}


def bench_bus_figures(seconds: float) -> dict:
    """bench_bus with normal scheduling, then (a process of its own, if the user may)
    the backend's loop and the emulator under SCHED_FIFO priority 10 (``bus.fifo_*``)."""
    import json
    import subprocess
    import sys

    from requbis_ros.bench_bus import REPO, bench_bus

    out = bench_bus(seconds)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [
        p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    run = subprocess.run([sys.executable, "-m", "requbis_ros.bench_bus", str(seconds),
                          "--fifo", "10", "--no-naive"], capture_output=True, text=True,
                         env=env, timeout=60 + 4 * seconds)
    if run.returncode == 0:
        out.update(json.loads(run.stdout))
    else:
        print(f"bench: no SCHED_FIFO figures (bus.fifo_*): {run.stderr.strip()[-300:]}",
              file=sys.stderr)
    return out


def bench_legged_figures(runs: int) -> dict:
    from requbis_ros.bench_legged import bench_legged

    return bench_legged(runs)


BENCHES = {
    "bus": lambda a: bench_bus_figures(a.seconds),
    "legged": lambda a: bench_legged_figures(a.runs),
    "gaits": lambda a: bench_gaits(a.cycles, a.gait_rtf),
    "rtf": lambda a: bench_rtf(a.seconds),
    "latency": lambda a: bench_latency(a.samples),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHES), help="run only these")
    ap.add_argument("--cycles", type=float, default=4.0, help="gait cycles measured")
    ap.add_argument("--gait-rtf", type=float, default=0.3, help="sim pacing for the gaits")
    ap.add_argument("--seconds", type=float, default=10.0, help="wall seconds for RTF")
    ap.add_argument("--samples", type=int, default=200, help="latency samples")
    ap.add_argument("--runs", type=int, default=10, help="runs per transformation (legged)")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)

    import rclpy

    rclpy.init()
    results: dict = {}
    path = pathlib.Path(args.out)
    if path.exists():  # other suites' figures stay; ours are replaced
        results.update(json.loads(path.read_text()))
    try:
        for name in args.only or BENCHES:
            print(f"[bench] {name}", flush=True)
            results.update(BENCHES[name](args))
    finally:
        rclpy.try_shutdown()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    width = max(len(k) for k in results)
    print(f"\n{'figure':<{width}}  value")
    for k in sorted(results):
        print(f"{k:<{width}}  {results[k]:.4g}")
    print(f"\nwritten to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
