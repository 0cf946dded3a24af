"""The drive demo: every mode driven through a course by Twist commands, through ROS.

    make demo ARGS="--drive"       # or: python -m requbis_ros.demo_drive --out output/drive

It starts the suite with ``bringup`` (sim, drivers, gait, mode manager) and, as a plain ROS
client on sim time, sends geometry_msgs/Twist on ``/<agent>/cmd_vel`` at 10 Hz from a
script, as a teleop or a planner would: snake_a crawls a 1 m square (four 1 m legs at
half its top speed, four 90 deg arcs at its tightest turn); snake_a stands up
(``/set_mode biped``), turns 90 deg and takes a few steps forward; it lies down, the sim
places snake_b beside it (``/sim/align_snakes``), they join (``/set_mode quadruped``) and
the quadruped walks 0.5 m forward and turns 90 deg in place. A legged command starts
once the gait node has planned and checked its cycle (``/<agent>/drive_status``: seconds
of wall time the first time), and lasts a whole number of cycles; a zero Twist then stops
it at its cycle's end.

Ground truth (``/<snake>/ground_truth`` and ``/<snake>/joint_states``: the base frames of
docs/drive.md from the sim's link poses) against ``/<agent>/odom`` (the gait node's own
odometry), both relative to where the course started: ``drive_courses.png`` (top-down,
one panel per mode) and ``drive_summary.json`` (per mode: the odometry's final error as a
share of the path driven, the yaw error, what was commanded and what came). Exit status 1
when a step fails.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import subprocess
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from requbis_msgs.msg import ModeState
from requbis_msgs.srv import SetMode
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from requbis_ros.bench_stack import stop_bringup
from requbis_ros.core import biped_drive as bdv
from requbis_ros.core import drive as dv
from requbis_ros.core import model, tf_frames
from requbis_ros.core import odometry as odo
from requbis_ros.core.urdf import SNAKES
from requbis_ros.node_glue import LATCHED, LATEST
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

STALL = 60.0  # wall s without sim time moving: the sim is gone
A, B = SNAKES


def gt_base(kind: str, q, p, r, q_b=None, p_b=None, r_b=None) -> np.ndarray:
    """Ground truth (x, y, yaw) of a base (docs/drive.md's frames) from the sim's pose of
    link_3 (p, r) and the joint angles q."""
    if kind == "quadruped":
        body = tf_frames.pose_matrix(p, r)
        c = (body @ np.array([model.NORMAL_LINK, model.LINK_WIDTH / 2, 0.0, 1.0]))[:2]
        return np.array([c[0], c[1], math.atan2(body[1, 0], body[0, 0])])
    t0 = tf_frames.pose_matrix(*tf_frames.root_transform(q, p, r))
    if kind == "snake":
        return odo.snake_chassis(q, base=t0)
    frames = model.link_frames(q, t0)
    feet = [np.array([f[0, 3], f[1, 3], math.atan2(f[1, 0], f[0, 0])])
            for f in (frames[0], frames[model.N_LINKS - 1])]
    return odo.biped_base(*feet)


class DriveClient(Node):
    def __init__(self):
        super().__init__("drive_demo", parameter_overrides=[Parameter("use_sim_time", value=True)])
        self.gt: dict[str, tuple] = {}
        self.q: dict[str, np.ndarray] = {}
        self.odom: dict[str, np.ndarray] = {}
        self.status: dict[str, str] = {}
        self.mode: ModeState | None = None
        manual = ManualCallbackGroup()
        self._latest = []
        for s in SNAKES:
            self._latest.append(LatestMessage(self.create_subscription(
                PoseStamped, f"/{s}/ground_truth", self._gt_cb(s), LATEST,
                callback_group=manual)))
            self._latest.append(LatestMessage(self.create_subscription(
                JointState, f"/{s}/joint_states", self._js_cb(s), LATEST,
                callback_group=manual)))
        self.cmd = {}
        for agent in (*SNAKES, "quadruped"):
            self.create_subscription(Odometry, f"/{agent}/odom", self._odom_cb(agent), 10)
            self.create_subscription(String, f"/{agent}/drive_status", self._status_cb(agent),
                                     LATCHED)
            self.cmd[agent] = self.create_publisher(Twist, f"/{agent}/cmd_vel", 10)
        self.create_subscription(ModeState, "/mode_state", self._mode_cb, LATCHED)
        self.set_mode = self.create_client(SetMode, "/set_mode")
        self.align = self.create_client(Trigger, "/sim/align_snakes")

    def now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _gt_cb(self, s):
        def cb(m: PoseStamped):
            p, o = m.pose.position, m.pose.orientation
            self.gt[s] = ((p.x, p.y, p.z), (o.x, o.y, o.z, o.w))
        return cb

    def _js_cb(self, s):
        names = model.joint_names(s)

        def cb(m: JointState):
            pos = dict(zip(m.name, m.position))
            if all(n in pos for n in names):
                self.q[s] = np.array([pos[n] for n in names])
        return cb

    def _odom_cb(self, agent):
        def cb(m: Odometry):
            o = m.pose.pose.orientation
            self.odom[agent] = np.array([m.pose.pose.position.x, m.pose.pose.position.y,
                                         2 * math.atan2(o.z, o.w)])
        return cb

    def _status_cb(self, agent):
        def cb(m: String):
            self.status[agent] = m.data
        return cb

    def _mode_cb(self, m):
        self.mode = m

    def modes(self) -> dict:
        return dict(zip(self.mode.snakes, self.mode.modes)) if self.mode else {}

    def spin_until(self, cond, timeout: float, what: str, proc=None, every=None) -> None:
        deadline = time.monotonic() + timeout
        last_sim, last_move = self.now(), time.monotonic()
        while True:
            for latest in self._latest:
                latest.take()
            if every is not None:
                every()
            if cond():
                return
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"bringup exited with code {proc.returncode}")
            now = time.monotonic()
            if self.now() != last_sim:
                last_sim, last_move = self.now(), now
            elif now - last_move > STALL:
                raise TimeoutError(f"sim time stood still for {STALL:.0f} s waiting for {what}")
            if now > deadline:
                raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
            rclpy.spin_once(self, timeout_sec=0.02)

    def call(self, client, req, what: str):
        fut = client.call_async(req)
        self.spin_until(fut.done, 60.0, what)
        return fut.result()

    def truth(self, kind: str) -> np.ndarray:
        if kind == "quadruped":
            return gt_base(kind, None, *self.gt[A])
        return gt_base(kind, self.q[A], *self.gt[A])


class Course:
    """One mode's drive: ground truth and odometry sampled at 10 Hz sim, relative to the
    start."""

    def __init__(self, client: DriveClient, kind: str, agent: str):
        self.c, self.kind, self.agent = client, kind, agent
        self.truth, self.odom, self.times, self.log = [], [], [], []
        self._t0 = self._o0 = None
        self._next = 0.0

    def sample(self) -> None:
        c = self.c
        t = c.now()
        if t < self._next or self.agent not in c.odom or A not in c.gt or A not in c.q:
            return
        self._next = t + 0.1
        truth, od = c.truth(self.kind), c.odom[self.agent].copy()
        if self._t0 is None:
            self._t0, self._o0 = truth, od
        tr, o = odo.relative(self._t0, truth), odo.relative(self._o0, od)
        for series, v in ((self.truth, tr), (self.odom, o)):
            if series:  # unwrapped yaw
                v[2] = series[-1][2] + odo.wrap(v[2] - series[-1][2])
            series.append(v)
        self.times.append(t)

    def send(self, twist: dv.Twist) -> None:
        m = Twist()
        m.linear.x, m.linear.y, m.angular.z = twist.as_tuple()
        self.c.cmd[self.agent].publish(m)

    def drive(self, twist: dv.Twist, seconds: float, proc, wait_start: str | None = None,
              timeout: float = 900.0) -> None:
        """Send ``twist`` at 10 Hz sim for ``seconds`` sim s (after the status shows
        ``wait_start``: a legged plan being checked)."""
        c = self.c
        state = {"next": 0.0, "t0": None}
        before = c.status.get(self.agent, "")

        def tick():
            t = c.now()
            if t >= state["next"]:
                self.send(twist)
                state["next"] = t + 0.1
            self.sample()
            s = c.status.get(self.agent, "")
            if state["t0"] is None and (wait_start is None or (
                    s.startswith(f"driving {wait_start}") and s != before)):
                state["t0"] = t
            if s.startswith("refused"):  # (the mode state may reach the gait node later)
                state.setdefault("refused_at", t)
                if t - state["refused_at"] > 5.0:
                    raise RuntimeError(f"/{self.agent}/cmd_vel refused: {s}")
            else:
                state.pop("refused_at", None)
        c.spin_until(lambda: state["t0"] is not None and c.now() - state["t0"] >= seconds,
                     timeout, f"{self.agent} driving {twist}", proc, every=tick)
        self.log.append({"twist": twist.as_tuple(), "sim_s": seconds,
                         "status": c.status.get(self.agent, "")})

    def stop_legged(self, proc, timeout: float = 300.0) -> None:
        """A zero Twist: the legged drive stops at its cycle's end."""
        c = self.c
        self.send(dv.Twist())
        c.spin_until(lambda: c.status.get(self.agent, "").startswith("stopped"), timeout,
                     f"{self.agent} to stop", proc, every=self.sample)

    def summary(self) -> dict:
        """The odometry's final error over the distance driven: the ground truth's path
        sampled once a sim second (``path_m``: a legged base sways within a step, which
        the 10 Hz samples would count as distance: ``path_10hz_m``), and over the net
        displacement (``net_m``)."""
        tr, o = np.array(self.truth), np.array(self.odom)
        times = np.array(self.times)
        keep = [0]
        for i in range(1, len(times)):
            if times[i] - times[keep[-1]] >= 1.0:
                keep.append(i)
        keep.append(len(times) - 1)
        path = float(np.sum(np.hypot(*np.diff(tr[keep, :2], axis=0).T)))
        path10 = float(np.sum(np.hypot(*np.diff(tr[:, :2], axis=0).T)))
        net = float(np.hypot(*tr[-1, :2]))
        err = float(np.hypot(*(o[-1, :2] - tr[-1, :2])))
        return {"path_m": round(path, 4), "path_10hz_m": round(path10, 4),
                "net_m": round(net, 4), "error_m": round(err, 4),
                "error_pct": round(100 * err / path, 1) if path > 0 else None,
                "error_pct_net": round(100 * err / net, 1) if net > 0 else None,
                "truth_end": [round(float(v), 4) for v in tr[-1]],
                "odom_end": [round(float(v), 4) for v in o[-1]],
                "yaw_truth_deg": round(math.degrees(tr[-1, 2]), 1),
                "yaw_odom_deg": round(math.degrees(o[-1, 2]), 1),
                "sim_s": round(self.times[-1] - self.times[0], 1), "commands": self.log}


def set_mode(c: DriveClient, mode: str, snakes, proc) -> None:
    before = c.mode.last_result if c.mode else ""
    r = c.call(c.set_mode, SetMode.Request(mode=mode, snakes=list(snakes)), f"/set_mode {mode}")
    if not r.accepted:
        raise RuntimeError(f"/set_mode {mode} refused: {r.message}")
    if not r.message.startswith("already"):
        c.spin_until(lambda: c.mode is not None and not c.mode.transition
                     and c.mode.last_result != before, 1800, f"mode {mode}", proc)
    got = {s: c.modes().get(s) for s in (snakes or SNAKES)}
    if set(got.values()) != {mode}:
        raise RuntimeError(f"/set_mode {mode}: {c.mode.last_result}")


def snake_course(c: DriveClient, proc) -> Course:
    d = dv.SnakeDrive()
    v = d.plan(dv.Twist(1.0)).expected.vx / 2
    w = d.plan(dv.Twist(v, 0.0, 10.0)).expected.wz
    course = Course(c, "snake", A)
    for _ in range(4):
        course.drive(dv.Twist(v), 1.0 / v, proc)
        course.drive(dv.Twist(v, 0.0, w), math.pi / 2 / w, proc)
    course.send(dv.Twist())
    return course


def biped_course(c: DriveClient, proc) -> Course:
    from requbis_ros.core import biped

    course = Course(c, "biped", A)
    turn = bdv.BipedDrive(check=False)  # (the gait node checks; this only reads rates)
    wz = turn.reach("angular.z")
    cycle = bdv.gait("turn", 1, check=False)[3]
    # the first cycle starts with the sidestep's first step (the stance to its centre pose)
    entry = biped.walk_sequence(biped.WalkParams(steps=1))[0].duration
    n = int(round(math.pi / 2 / bdv.TURN_ANGLE))
    course.drive(dv.Twist(0.0, 0.0, wz), entry + (n - 1) * cycle + 1.0, proc,
                 wait_start="drive_turn")
    course.stop_legged(proc)
    vx = turn.reach("linear.x")
    walk = bdv.gait("twist_walk", 1, check=False)[3]
    course.drive(dv.Twist(vx), walk + 1.0, proc, wait_start="drive_twist_walk")  # two pairs
    course.stop_legged(proc)
    return course


def quad_course(c: DriveClient, proc) -> Course:
    from requbis_ros.core.quad_drive import QuadDrive

    q = QuadDrive()
    course = Course(c, "quadruped", "quadruped")
    fwd = q.plan(dv.Twist(1.0))
    strides = int(round(0.5 / fwd.motion[0]))
    course.drive(dv.Twist(fwd.expected.vx), (strides - 1) * fwd.stride_time + 1.0, proc,
                 wait_start="drive_creep")
    course.stop_legged(proc)
    turn = q.plan(dv.Twist(0.0, 0.0, 1.0))
    strides = int(round(math.pi / 2 / turn.motion[2]))
    course.drive(dv.Twist(0.0, 0.0, turn.expected.wz), (strides - 1) * turn.stride_time + 1.0,
                 proc,
                 wait_start="drive_creep")
    course.stop_legged(proc)
    return course


def plot(out: pathlib.Path, courses: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(courses), figsize=(5 * len(courses), 4.8))
    axes = np.atleast_1d(axes)
    for ax, (name, course) in zip(axes, courses.items()):
        tr, o = np.array(course.truth), np.array(course.odom)
        ax.plot(tr[:, 0], tr[:, 1], label="ground truth (sim)")
        ax.plot(o[:, 0], o[:, 1], "--", label="/odom (the robot's own)")
        ax.plot([0], [0], "ko", ms=4)
        s = course.summary()
        ax.set_title(f"{name}: odom error {s['error_m'] * 1000:.0f} mm "
                     f"({s['error_pct']} % of {s['path_m']:.2f} m)\n"
                     f"yaw truth {s['yaw_truth_deg']} deg, odom {s['yaw_odom_deg']} deg",
                     fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x at the start (m)")
        ax.set_ylabel("y at the start (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "drive_courses.png", dpi=110)
    plt.close(fig)
    return "drive_courses.png"


def run(out: pathlib.Path, rtf: float | None, only=("snake", "biped", "quadruped")) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    # snake_b lies 3 m away (its default spawn, 0.15 m beside snake_a, is on the square's
    # last leg); /sim/align_snakes brings it beside snake_a for the quadruped
    cmd = [sys.executable, "-m", "requbis_ros.bringup", "--sim-param",
           "snake_b.spawn:=[-0.225,3.0,0.02,0.0]"]
    if rtf is not None:
        cmd += ["--real-time-factor", str(rtf)]
    proc = subprocess.Popen(cmd, start_new_session=True)
    rclpy.init()
    c = DriveClient()
    courses: dict[str, Course] = {}
    summary: dict = {"ok": False, "modes": {}}
    try:
        c.spin_until(lambda: all(s in c.gt for s in SNAKES) and c.mode is not None
                     and c.set_mode.service_is_ready() and A in c.odom, 120, "the suite", proc)
        if "snake" in only:
            print("[drive] snake_a: the 1 m square ...", flush=True)
            courses["snake"] = snake_course(c, proc)
        if "biped" in only:
            print("[drive] snake_a stands up ...", flush=True)
            set_mode(c, "biped", [A], proc)
            print("[drive] biped: 90 deg turn, then a few steps (the first plans take a "
                  "while) ...", flush=True)
            courses["biped"] = biped_course(c, proc)
            set_mode(c, "snake", [A], proc)
        if "quadruped" in only:
            print("[drive] align and join ...", flush=True)
            r = c.call(c.align, Trigger.Request(), "/sim/align_snakes")
            if not r.success:
                raise RuntimeError(f"/sim/align_snakes: {r.message}")
            set_mode(c, "quadruped", [], proc)
            print("[drive] quadruped: 0.5 m forward, 90 deg turn ...", flush=True)
            courses["quadruped"] = quad_course(c, proc)
        summary["ok"] = True
    except (RuntimeError, TimeoutError) as e:
        summary["failure"] = str(e)
        print(f"[drive] failed: {e}", file=sys.stderr, flush=True)
    finally:
        summary["wall_s"] = round(time.monotonic() - wall0, 1)
        summary["sim_s"] = round(c.now(), 1)
        c.destroy_node()
        rclpy.try_shutdown()
        stop_bringup(proc)
        done = {k: v for k, v in courses.items() if len(v.truth) > 1}
        for k, v in done.items():
            summary["modes"][k] = v.summary()
        if done:
            summary["plot"] = plot(out, done)
        (out / "drive_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (out / "drive_traces.json").write_text(json.dumps({k: {
            "t": v.times, "truth": np.asarray(v.truth).tolist(),
            "odom": np.asarray(v.odom).tolist()} for k, v in done.items()}) + "\n")
        print(f"[drive] wrote {out}/drive_summary.json"
              + (", drive_courses.png" if done else ""), flush=True)
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="output/drive", help="output folder (default output/drive)")
    ap.add_argument("--real-time-factor", type=float, default=None,
                    help="sim pacing (1 = real time, 0 = as fast as possible)")
    ap.add_argument("--only", nargs="+", choices=("snake", "biped", "quadruped"),
                    default=("snake", "biped", "quadruped"), help="the modes to drive")
    args = ap.parse_args(argv)
    s = run(pathlib.Path(args.out), args.real_time_factor, tuple(args.only))
    for k, m in s["modes"].items():
        print(f"[drive] {k}: odom error {m['error_m']:.3f} m = {m['error_pct']} % of "
              f"{m['path_m']:.3f} m; yaw truth {m['yaw_truth_deg']} odom {m['yaw_odom_deg']}")
    return 0 if s["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
