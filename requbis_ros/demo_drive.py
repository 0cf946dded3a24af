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
import os
import pathlib
import sys
import time

import numpy as np

from requbis_ros.commander import STALL, Commander
from requbis_ros.core import biped_drive as bdv
from requbis_ros.core import drive as dv
from requbis_ros.core import model, tf_frames
from requbis_ros.core import odometry as odo
from requbis_ros.core.urdf import SNAKES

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


def joints(robot: Commander, snake: str) -> np.ndarray | None:
    """The snake's joint angles in the model's order, or None."""
    j = robot.joint_states(snake)
    names = model.joint_names(snake)
    if j is None or not all(n in j.positions for n in names):
        return None
    return np.array([j.positions[n] for n in names])


def truth(robot: Commander, kind: str) -> np.ndarray:
    """Ground truth (x, y, yaw) of snake_a's (or the quadruped's) base."""
    p = robot.ground_truth(A)
    q = None if kind == "quadruped" else joints(robot, A)
    return gt_base(kind, q, p.position, p.orientation)


class Course:
    """One mode's drive: ground truth and odometry sampled at 10 Hz sim, relative to the
    start."""

    def __init__(self, robot: Commander, kind: str, agent: str):
        self.c, self.kind, self.agent = robot, kind, agent
        self.truth, self.odom, self.times, self.log = [], [], [], []
        self._t0 = self._o0 = None
        self._next = 0.0

    def sample(self) -> None:
        c = self.c
        t = c.sim_time()
        od = c.odom(self.agent)
        if (t < self._next or od is None or c.ground_truth(A) is None
                or joints(c, A) is None):
            return
        self._next = t + 0.1
        gt = truth(c, self.kind)
        if self._t0 is None:
            self._t0, self._o0 = gt, od
        tr, o = odo.relative(self._t0, gt), odo.relative(self._o0, od)
        for series, v in ((self.truth, tr), (self.odom, o)):
            if series:  # unwrapped yaw
                v[2] = series[-1][2] + odo.wrap(v[2] - series[-1][2])
            series.append(v)
        self.times.append(t)

    def send(self, twist: dv.Twist) -> None:
        self.c.cmd_vel(self.agent, *twist.as_tuple())

    def status(self) -> str:
        return self.c.drive_status(self.agent) or ""

    def drive(self, twist: dv.Twist, seconds: float, wait_start: str | None = None,
              timeout: float = 900.0) -> None:
        """Send ``twist`` at 10 Hz sim for ``seconds`` sim s (after the status shows
        ``wait_start``: a legged plan being checked)."""
        c = self.c
        state = {"next": 0.0, "t0": None}
        before = self.status()

        def tick():
            t = c.sim_time()
            if t >= state["next"]:
                self.send(twist)
                state["next"] = t + 0.1
            self.sample()
            s = self.status()
            if state["t0"] is None and (wait_start is None or (
                    s.startswith(f"driving {wait_start}") and s != before)):
                state["t0"] = t
            if s.startswith("refused"):  # (the mode state may reach the gait node later)
                state.setdefault("refused_at", t)
                if t - state["refused_at"] > 5.0:
                    raise RuntimeError(f"/{self.agent}/cmd_vel refused: {s}")
            else:
                state.pop("refused_at", None)
        c.spin_until(lambda: state["t0"] is not None and c.sim_time() - state["t0"] >= seconds,
                     timeout, f"{self.agent} driving {twist}", every=tick, stall=STALL)
        self.log.append({"twist": twist.as_tuple(), "sim_s": seconds, "status": self.status()})

    def stop_legged(self, timeout: float = 300.0) -> None:
        """A zero Twist: the legged drive stops at its cycle's end."""
        self.send(dv.Twist())
        self.c.spin_until(lambda: self.status().startswith("stopped"), timeout,
                          f"{self.agent} to stop", every=self.sample, stall=STALL)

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


def set_mode(robot: Commander, mode: str, snakes) -> None:
    r = robot.set_mode(mode, snakes, timeout=1800)
    if not r.success:
        raise RuntimeError(f"/set_mode {mode}: {r.reason}")


def snake_course(c: Commander) -> Course:
    d = dv.SnakeDrive()
    v = d.plan(dv.Twist(1.0)).expected.vx / 2
    w = d.plan(dv.Twist(v, 0.0, 10.0)).expected.wz
    course = Course(c, "snake", A)
    for _ in range(4):
        course.drive(dv.Twist(v), 1.0 / v)
        course.drive(dv.Twist(v, 0.0, w), math.pi / 2 / w)
    course.send(dv.Twist())
    return course


def biped_course(c: Commander) -> Course:
    from requbis_ros.core import biped

    course = Course(c, "biped", A)
    turn = bdv.BipedDrive(check=False)  # (the gait node checks; this only reads rates)
    wz = turn.reach("angular.z")
    cycle = bdv.gait("turn", 1, check=False)[3]
    # the first cycle starts with the sidestep's first step (the stance to its centre pose)
    entry = biped.walk_sequence(biped.WalkParams(steps=1))[0].duration
    n = int(round(math.pi / 2 / bdv.TURN_ANGLE))
    course.drive(dv.Twist(0.0, 0.0, wz), entry + (n - 1) * cycle + 1.0,
                 wait_start="drive_turn")
    course.stop_legged()
    vx = turn.reach("linear.x")
    walk = bdv.gait("twist_walk", 1, check=False)[3]
    course.drive(dv.Twist(vx), walk + 1.0, wait_start="drive_twist_walk")  # two pairs
    course.stop_legged()
    return course


def quad_course(c: Commander) -> Course:
    from requbis_ros.core.quad_drive import QuadDrive

    q = QuadDrive()
    course = Course(c, "quadruped", "quadruped")
    fwd = q.plan(dv.Twist(1.0))
    strides = int(round(0.5 / fwd.motion[0]))
    course.drive(dv.Twist(fwd.expected.vx), (strides - 1) * fwd.stride_time + 1.0,
                 wait_start="drive_creep")
    course.stop_legged()
    turn = q.plan(dv.Twist(0.0, 0.0, 1.0))
    strides = int(round(math.pi / 2 / turn.motion[2]))
    course.drive(dv.Twist(0.0, 0.0, turn.expected.wz), (strides - 1) * turn.stride_time + 1.0,
                 wait_start="drive_creep")
    course.stop_legged()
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


def run(out: pathlib.Path, rtf: float | None, only=("snake", "biped", "quadruped"),
        domain: int | None = None) -> dict:
    """``domain``: the suite's ROS domain (default: this shell's)."""
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    courses: dict[str, Course] = {}
    summary: dict = {"ok": False, "modes": {}}
    c = None
    try:
        # snake_b lies 3 m away (its default spawn, 0.15 m beside snake_a, is on the square's
        # last leg); /sim/align_snakes brings it beside snake_a for the quadruped
        c = Commander.start(domain=int(os.environ.get("ROS_DOMAIN_ID", "0")) if domain is None
                            else domain, name="drive_demo", real_time_factor=rtf,
                            sim_params={"snake_b.spawn": "[-0.225,3.0,0.02,0.0]"})
        c.spin_until(lambda: c.odom(A) is not None, 120, f"/{A}/odom")
        if "snake" in only:
            print("[drive] snake_a: the 1 m square ...", flush=True)
            courses["snake"] = snake_course(c)
        if "biped" in only:
            print("[drive] snake_a stands up ...", flush=True)
            set_mode(c, "biped", [A])
            print("[drive] biped: 90 deg turn, then a few steps (the first plans take a "
                  "while) ...", flush=True)
            courses["biped"] = biped_course(c)
            set_mode(c, "snake", [A])
        if "quadruped" in only:
            print("[drive] align and join ...", flush=True)
            c.align_snakes().check("/sim/align_snakes")
            set_mode(c, "quadruped", [])
            print("[drive] quadruped: 0.5 m forward, 90 deg turn ...", flush=True)
            courses["quadruped"] = quad_course(c)
        summary["ok"] = True
    except (RuntimeError, TimeoutError) as e:
        summary["failure"] = str(e)
        print(f"[drive] failed: {e}", file=sys.stderr, flush=True)
    finally:
        summary["wall_s"] = round(time.monotonic() - wall0, 1)
        if c is not None:
            summary["sim_s"] = round(c.sim_time() or 0.0, 1)
            c.close()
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
