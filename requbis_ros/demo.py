"""The demo: the whole mission in simulation, headless and unattended.

    make demo                      # or: python -m requbis_ros.demo --out output/demo
    make demo ARGS="--drive"       # the drive demo instead (requbis_ros.demo_drive)

It starts the whole suite with ``bringup`` (sim, two drivers, gait, mode manager) as
separate processes and then, as a plain ROS client, plays the mission through the same
services a user calls: both snakes crawl (``/set_gait``); both stand up (``/set_mode
biped``) and walk as bipeds at the same time; both lie down (``/set_mode snake``); the sim
places snake_b beside snake_a (``/sim/align_snakes``: the paper assumes their relative
location is known); they join (``/set_mode quadruped``) and creep; they split
(``/set_mode snake``). A progress line is printed for each step. All measurements are
from ground truth (``/<snake>/ground_truth``) and the nodes' own topics
(``/<snake>/joint_states``, ``/<snake>/stability``, ``/quadruped/stability``,
``/mode_state``).

Output (in ``--out``, default ``output/demo``): ``demo.gif`` (the sim's TinyRenderer frames,
``frames/``), ``quadruped_leg.png`` (ankle, knee and hip of leg 1 in quadruped walking, as
the paper's figure), ``biped_leg.png`` (the joints of one leg in biped walking),
``stability_margin.png`` (the model's margin over the run), ``summary.json`` and
``summary.md`` (the metrics of every step, the bag's size and per-topic counts), and the
run as a ROS 2 bag: ``run.mcap`` and ``metadata.yaml`` (every topic, recorded by the
recorder node that ``bringup --record`` starts; ``ros2 bag info output/demo``, Foxglove).
Exit status 1 when a step fails (the summary is
still written, with the failure).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from requbis_msgs.msg import ModeState, Stability
from requbis_msgs.srv import SetGait, SetMode
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from requbis_ros.bench_stack import stop_bringup
from requbis_ros.core import model
from requbis_ros.core.urdf import SNAKES
from requbis_ros.node_glue import LATCHED, LATEST
from requbis_ros.waiting import LatestMessage, ManualCallbackGroup

STALL = 30.0  # wall s without sim time moving: the sim is gone
WALL_PER_SIM = 20.0  # wall s per sim s a step may take at most (a real-time factor of 0.05)
@dataclass(frozen=True)
class Step:
    name: str  # progress label
    kind: str  # gait | mode | align
    arg: str = ""  # gait or mode name
    seconds: float = 0.0  # sim s to play a gait
    snakes: tuple[str, ...] = SNAKES  # who gets the gait (quadruped_creep: one name)


MISSION = (
    Step("crawl", "gait", "linear_progression", 15.0),
    Step("stand up", "mode", "biped"),
    Step("walk as two bipeds", "gait", "biped_walk", 30.0),
    Step("lie down", "mode", "snake"),
    Step("align", "align"),
    Step("join", "mode", "quadruped"),
    Step("walk as a quadruped", "gait", "quadruped_creep", 60.0, (SNAKES[0],)),
    Step("split", "mode", "snake"),
)


class MissionClient(Node):
    """Commands the mission and records everything it needs; all time is sim time."""

    def __init__(self):
        super().__init__("demo", parameter_overrides=[Parameter("use_sim_time", value=True)])
        self.poses: dict[str, np.ndarray] = {}
        self.joints: dict[str, list] = {s: [] for s in SNAKES}  # (t, q)
        self.margins: dict[str, list] = {s: [] for s in (*SNAKES, "quadruped")}  # (t, m)
        self.mode: ModeState | None = None
        # taken at each turn of spin_until (50 Hz), not at each message: an executor
        # wake-up per joint state (240 a sim second) would cost this client a core
        manual = ManualCallbackGroup()
        self._latest = [LatestMessage(self.create_subscription(
            t, f"/{s}/{topic}", cb(s), LATEST, callback_group=manual))
            for s in SNAKES for t, topic, cb in ((PoseStamped, "ground_truth", self._pose_cb),
                                                  (JointState, "joint_states", self._joints_cb))]
        for s in self.margins:
            self.create_subscription(Stability, f"/{s}/stability", self._margin_cb(s), 10)
        self.create_subscription(ModeState, "/mode_state", self._mode_cb, LATCHED)
        self.set_gait = self.create_client(SetGait, "/set_gait")
        self.set_mode = self.create_client(SetMode, "/set_mode")
        self.align = self.create_client(Trigger, "/sim/align_snakes")

    def now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _pose_cb(self, snake):
        def cb(msg: PoseStamped):
            p = msg.pose.position
            self.poses[snake] = np.array([p.x, p.y, p.z])
        return cb

    def _joints_cb(self, snake):
        names = model.joint_names(snake)

        def cb(msg: JointState):
            pos = dict(zip(msg.name, msg.position))
            t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            history = self.joints[snake]
            if all(n in pos for n in names) and (not history or t > history[-1][0]):
                history.append((t, [pos[n] for n in names]))
        return cb

    def _margin_cb(self, key):
        def cb(msg: Stability):
            if math.isfinite(msg.margin):
                self.margins[key].append((self.now(), msg.margin, msg.stance))
        return cb

    def _mode_cb(self, msg: ModeState):
        self.mode = msg

    def _take(self) -> bool:
        """Take the newest ground truth and joint states (their callbacks record them)."""
        for latest in self._latest:
            latest.take()
        return False

    def modes(self) -> dict:
        return dict(zip(self.mode.snakes, self.mode.modes)) if self.mode else {}

    def spin_until(self, cond, timeout: float, what: str, proc=None) -> None:
        """Spin until ``cond()``; fail after ``timeout`` wall s, or sooner if sim time
        stands still for STALL s (a slow machine only makes it take longer)."""
        deadline = time.monotonic() + timeout
        last_sim, last_move = self.now(), time.monotonic()
        while not self._take() and not cond():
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
        self.spin_until(fut.done, 30.0, what)
        return fut.result()


def start_bringup(rtf: float | None, frames: pathlib.Path, fps: float,
                  bag_dir: pathlib.Path | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "requbis_ros.bringup", "--sim-param", f"record_dir:={frames}",
           "--sim-param", f"record_fps:={fps}"]
    if rtf is not None:
        cmd += ["--real-time-factor", str(rtf)]
    if bag_dir is not None:
        cmd += ["--record", str(bag_dir)]
    return subprocess.Popen(cmd, start_new_session=True)


def play(node: MissionClient, step: Step, proc) -> dict:
    """Run one step; return its metrics (raises RuntimeError / TimeoutError on failure)."""
    t0 = node.now()
    start = {s: node.poses[s].copy() for s in SNAKES}
    out: dict = {"step": step.name, "start_s": round(t0, 2)}
    if step.kind == "gait":
        for s in step.snakes:
            r = node.call(node.set_gait, SetGait.Request(snake=s, gait=step.arg, speed=1.0),
                          f"/set_gait {s} {step.arg}")
            if not r.success:
                raise RuntimeError(f"/set_gait {s} {step.arg} refused: {r.message}")
        node.spin_until(lambda: node.now() - t0 >= step.seconds or any(
            m == "fault" for m in node.modes().values()),
            step.seconds * WALL_PER_SIM + 60, f"{step.arg} for {step.seconds:.0f} s", proc)
        for s in step.snakes:
            node.call(node.set_gait, SetGait.Request(snake=s, gait="stop", speed=1.0),
                      f"/set_gait {s} stop")
        if any(m == "fault" for m in node.modes().values()):
            raise RuntimeError(f"fault during {step.arg}: {node.mode.last_result}")
    elif step.kind == "mode":
        before = node.mode.last_result if node.mode else ""
        r = node.call(node.set_mode, SetMode.Request(mode=step.arg, snakes=[]),
                      f"/set_mode {step.arg}")
        if not r.accepted:
            raise RuntimeError(f"/set_mode {step.arg} refused: {r.message}")
        if not r.message.startswith("already"):  # a transition runs: wait for its result
            node.spin_until(lambda: node.mode is not None and not node.mode.transition
                            and node.mode.last_result != before,
                            60 * WALL_PER_SIM + 60, f"mode {step.arg}", proc)
        if set(node.modes().values()) != {step.arg}:
            raise RuntimeError(f"/set_mode {step.arg}: {node.mode.last_result}")
        out["result"] = node.mode.last_result
    elif step.kind == "align":
        r = node.call(node.align, Trigger.Request(), "/sim/align_snakes")
        if not r.success:
            raise RuntimeError(f"/sim/align_snakes: {r.message}")
        node.spin_until(lambda: node.now() - t0 > 1.0, 60, "the snakes to settle", proc)
    out["sim_s"] = round(node.now() - t0, 2)
    for s in SNAKES:
        d = node.poses[s] - start[s]
        out[f"{s}_moved_m"] = round(float(math.hypot(d[0], d[1])), 3)
    lows = [m for key in node.margins for (t, m, _) in node.margins[key] if t >= t0]
    if lows:
        out["min_margin_mm"] = round(1000 * min(lows), 1)
    return out


def run(out: pathlib.Path, fps: float, rtf: float, mission=MISSION) -> dict:
    frames = out / "frames"
    shutil.rmtree(frames, ignore_errors=True)
    frames.mkdir(parents=True)
    for old in ("run.mcap", "metadata.yaml"):  # the bag of the last run
        (out / old).unlink(missing_ok=True)
    wall0 = time.monotonic()
    proc = start_bringup(rtf, frames.resolve(), fps, bag_dir=out.resolve())
    rclpy.init()
    node = MissionClient()
    summary: dict = {"real_time_factor": 1.0 if rtf is None else rtf, "steps": [], "ok": False}
    try:
        node.spin_until(lambda: all(s in node.poses for s in SNAKES) and node.mode is not None
                        and node.set_gait.service_is_ready()
                        and node.set_mode.service_is_ready(), 90.0, "the suite", proc)
        for i, step in enumerate(mission, 1):
            print(f"[demo] step {i}/{len(mission)}: {step.name} ...", flush=True)
            wall = time.monotonic()
            try:
                m = play(node, step, proc)
            except (RuntimeError, TimeoutError) as e:
                summary["steps"].append({"step": step.name, "failed": str(e)})
                summary["failure"] = f"step {i} ({step.name}): {e}"
                raise
            m["wall_s"] = round(time.monotonic() - wall, 1)
            summary["steps"].append(m)
            moved = ", ".join(f"{s} {m[f'{s}_moved_m']:.3f} m" for s in SNAKES)
            print(f"[demo] step {i}/{len(mission)}: {step.name} done in {m['sim_s']:.1f} s "
                  f"sim ({moved})", flush=True)
        summary["ok"] = True
        # the whole run: from starting bringup to the end of the mission, on both clocks
        summary["wall_s"] = round(time.monotonic() - wall0, 1)
        summary["sim_s"] = round(node.now(), 1)
        summary["wall_per_sim"] = round(summary["wall_s"] / summary["sim_s"], 3)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = stop_bringup(proc)
        write_outputs(out, frames, fps, node, summary, mission)
    if code not in (0, None):
        raise RuntimeError(f"bringup exited with code {code}")
    return summary


def _spans(summary: dict) -> list[tuple[str, float, float]]:
    steps = [s for s in summary["steps"] if "start_s" in s]
    return [(s["step"], s["start_s"], s["start_s"] + s.get("sim_s", 0.0)) for s in steps]


def write_outputs(out: pathlib.Path, frames: pathlib.Path, fps: float, node: MissionClient,
                  summary: dict, mission) -> None:
    try:
        n = write_gif(out / "demo.gif", frames, fps)
        summary["gif"] = {"path": str(out / "demo.gif"), "frames": n}
    except RuntimeError as e:
        summary["gif"] = {"error": str(e)}
    summary["plots"] = write_plots(out, node, _spans(summary))
    summary["bag"] = bag_summary(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "summary.md").write_text(markdown(summary))
    print(f"[demo] wrote {out}/: demo.gif, {', '.join(summary['plots'])}, summary.json, "
          f"summary.md, run.mcap", flush=True)


def bag_summary(out: pathlib.Path) -> dict:
    """The recorded bag: path, size, duration, per-topic message counts."""
    from requbis_ros import bag

    try:
        info = bag.read_info(out)
    except (OSError, ValueError) as e:
        return {"error": str(e)}
    return {"path": info.path, "bytes": info.bytes, "closed": info.closed,
            "duration_s": round(info.duration_s, 1), "messages": info.messages,
            "topics": {name: t.count for name, t in sorted(info.topics.items())}}


def markdown(summary: dict) -> str:
    cols = ["step", "sim_s", "wall_s", "snake_a_moved_m", "snake_b_moved_m", "min_margin_mm",
            "result"]
    lines = ["# ReQuBiS mission (simulation)", "",
             f"Real-time factor {summary['real_time_factor']}; "
             f"{'completed' if summary['ok'] else 'FAILED: ' + summary.get('failure', '')}"
             + (f"; {summary['wall_s']} s wall for {summary['sim_s']} s sim "
                f"({summary['wall_per_sim']} wall s per sim s)" if "wall_s" in summary
                else ""), "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for s in summary["steps"]:
        row = [str(s.get(c, s.get("failed", "") if c == "result" else "")) for c in cols]
        lines.append("| " + " | ".join(row) + " |")
    b = summary.get("bag") or {}
    if "topics" in b:
        lines += ["", f"Bag: `{b['path']}`, {b['bytes'] / 1e6:.1f} MB, {b['messages']} messages "
                  f"in {b['duration_s']} s{'' if b['closed'] else ' (not closed)'}", "",
                  "| topic | messages |", "|---|---|"]
        lines += [f"| `{t}` | {n} |" for t, n in b["topics"].items()]
    elif b:
        lines += ["", f"Bag: {b.get('error')}"]
    return "\n".join(lines) + "\n"


def write_plots(out: pathlib.Path, node: MissionClient, spans) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    by_name = {name: (a, b) for name, a, b in spans}

    def joint_plot(fname, title, span, joints, labels):
        if span is None or not node.joints[SNAKES[0]]:
            return
        t = np.array([x[0] for x in node.joints[SNAKES[0]]])
        q = np.degrees(np.array([x[1] for x in node.joints[SNAKES[0]]]))
        sel = (t >= span[0]) & (t <= span[1])
        if sel.sum() < 2:
            return
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for j, label in zip(joints, labels):
            ax.plot(t[sel] - span[0], q[sel, j], label=label)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("joint angle (deg)")
        ax.set_title(title)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        written.append(fname)

    joint_plot("quadruped_leg.png", "Quadruped walking: leg 1 (snake_a joints 0-2)",
               by_name.get("walk as a quadruped"), (0, 1, 2),
               ("ankle (joint_0)", "knee (joint_1)", "hip (joint_2)"))
    joint_plot("biped_leg.png", "Biped walking: the joints of one leg (snake_a)",
               by_name.get("walk as two bipeds"), (0, 1, 2, 3),
               ("ankle (joint_0)", "knee (joint_1)", "hip yaw (joint_2)", "centre (joint_3)"))
    if any(node.margins.values()):
        fig, ax = plt.subplots(figsize=(10, 3.5))
        for key, vals in node.margins.items():
            if vals:
                ax.plot([v[0] for v in vals], [1000 * v[1] for v in vals], label=key, lw=1)
        for i, (name, a, b) in enumerate(spans):
            ax.axvspan(a, b, color=f"C{i % 10}", alpha=0.08)
            ax.text((a + b) / 2, 1.0, name, transform=ax.get_xaxis_transform(), ha="center",
                    va="top", fontsize=7, rotation=90)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("sim time (s)")
        ax.set_ylabel("static stability margin (mm)")
        ax.set_title("The model's static stability margin over the mission")
        ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "stability_margin.png", dpi=110)
        plt.close(fig)
        written.append("stability_margin.png")
    return written


def write_gif(path: pathlib.Path, frames: pathlib.Path, fps: float) -> int:
    """A GIF of the sim's frames, one per 1/fps sim seconds, played in real time."""
    from PIL import Image

    files = sorted(frames.glob("frame_*.png"))
    if not files:
        raise RuntimeError(f"the sim rendered no frames into {frames}")
    images = [Image.open(f).convert("RGB") for f in files]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps),
                   loop=0)
    return len(images)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--drive" in argv:  # the drive demo (requbis_ros.demo_drive): cmd_vel in every mode
        from requbis_ros import demo_drive

        return demo_drive.main([a for a in argv if a != "--drive"])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="output/demo", help="output folder (default output/demo)")
    ap.add_argument("--fps", type=float, default=4.0, help="GIF frames per sim second")
    ap.add_argument("--real-time-factor", type=float, default=None,
                    help="sim pacing (1 = real time, 0 = as fast as possible); default: the "
                         "sim's own (config/sim.yaml: 1)")
    args = ap.parse_args(argv)
    try:
        s = run(pathlib.Path(args.out), args.fps, args.real_time_factor)
    except (RuntimeError, TimeoutError) as e:
        print(f"[demo] failed: {e}", file=sys.stderr)
        return 1
    print(f"[demo] mission complete: {len(s['steps'])} steps", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
