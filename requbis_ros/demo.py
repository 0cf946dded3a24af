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
import os
import pathlib
import shutil
import sys
import time
from dataclasses import dataclass

import numpy as np
from requbis_msgs.msg import Stability

from requbis_ros.commander import WALL_PER_SIM, Commander
from requbis_ros.core import model
from requbis_ros.core.urdf import SNAKES

STALL = 30.0  # wall s without sim time moving: the sim is gone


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


class Records:
    """What the mission records, all on sim time: each snake's joint states (taken at each
    turn of the commander's waits, 50 Hz, not at each message: an executor wake-up per
    joint state, 240 a sim second, would cost this client a core) and every stability
    margin."""

    def __init__(self):
        self.robot: Commander | None = None
        self.joints: dict[str, list] = {s: [] for s in SNAKES}  # (t, q)
        self.margins: dict[str, list] = {s: [] for s in (*SNAKES, "quadruped")}  # (t, m)

    def attach(self, robot: Commander) -> None:
        self.robot = robot
        for key in self.margins:
            robot.node.create_subscription(Stability, f"/{key}/stability",
                                           self._margin_cb(key), 10)

    def _margin_cb(self, key):
        def cb(msg: Stability):
            if math.isfinite(msg.margin):
                self.margins[key].append((self.robot.sim_time(), msg.margin, msg.stance))
        return cb

    def take(self) -> None:
        for s in SNAKES:
            j = self.robot.joint_states(s)
            names = model.joint_names(s)
            history = self.joints[s]
            if j is not None and all(n in j.positions for n in names) and (
                    not history or j.stamp > history[-1][0]):
                history.append((j.stamp, [j.positions[n] for n in names]))

    def wait(self, cond, timeout: float, what: str) -> None:
        """Wait for ``cond()``, recording; fails after ``timeout`` wall s, or sooner if sim
        time stands still for STALL s (a slow machine only makes it take longer)."""
        self.robot.spin_until(cond, timeout, what, every=self.take, stall=STALL)


def play(rec: Records, step: Step) -> dict:
    """Run one step; return its metrics (raises RuntimeError / TimeoutError on failure)."""
    robot = rec.robot
    t0 = robot.sim_time()
    start = {s: robot.ground_truth(s).position for s in SNAKES}
    out: dict = {"step": step.name, "start_s": round(t0, 2)}

    def faulted() -> bool:
        return any(m == "fault" for m in robot.modes().values())

    if step.kind == "gait":
        for s in step.snakes:
            robot.set_gait(s, step.arg).check(f"/set_gait {s} {step.arg}")
        rec.wait(lambda: robot.sim_time() - t0 >= step.seconds or faulted(),
                 step.seconds * WALL_PER_SIM + 60, f"{step.arg} for {step.seconds:.0f} s")
        for s in step.snakes:
            robot.stop_gait(s)
        if faulted():
            raise RuntimeError(f"fault during {step.arg}: {robot.mode_state().last_result}")
    elif step.kind == "mode":
        r = robot.set_mode(step.arg)
        if not r.success:
            raise RuntimeError(f"/set_mode {step.arg}: {r.reason}")
        out["result"] = robot.mode_state().last_result
    elif step.kind == "align":
        robot.align_snakes().check("/sim/align_snakes")
        rec.wait(lambda: robot.sim_time() - t0 > 1.0, 60, "the snakes to settle")
    out["sim_s"] = round(robot.sim_time() - t0, 2)
    for s in SNAKES:
        d = robot.ground_truth(s).position - start[s]
        out[f"{s}_moved_m"] = round(float(math.hypot(d[0], d[1])), 3)
    lows = [m for key in rec.margins for (t, m, _) in rec.margins[key] if t >= t0]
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
    rec = Records()
    summary: dict = {"real_time_factor": 1.0 if rtf is None else rtf, "steps": [], "ok": False}
    robot = None
    try:  # on this shell's ROS domain, to be watched from another
        robot = Commander.start(
            domain=int(os.environ.get("ROS_DOMAIN_ID", "0")), name="demo",
            real_time_factor=rtf, record=out.resolve(),
            sim_params={"record_dir": frames.resolve(), "record_fps": fps})
        rec.attach(robot)
        for i, step in enumerate(mission, 1):
            print(f"[demo] step {i}/{len(mission)}: {step.name} ...", flush=True)
            wall = time.monotonic()
            try:
                m = play(rec, step)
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
        summary["sim_s"] = round(robot.sim_time(), 1)
        summary["wall_per_sim"] = round(summary["wall_s"] / summary["sim_s"], 3)
    finally:
        if robot is not None:
            robot.close()
        write_outputs(out, frames, fps, rec, summary, mission)
    code = robot.suite.returncode
    if code not in (0, None):
        raise RuntimeError(f"bringup exited with code {code}")
    return summary


def _spans(summary: dict) -> list[tuple[str, float, float]]:
    steps = [s for s in summary["steps"] if "start_s" in s]
    return [(s["step"], s["start_s"], s["start_s"] + s.get("sim_s", 0.0)) for s in steps]


def write_outputs(out: pathlib.Path, frames: pathlib.Path, fps: float, rec: Records,
                  summary: dict, mission) -> None:
    try:
        n = write_gif(out / "demo.gif", frames, fps)
        summary["gif"] = {"path": str(out / "demo.gif"), "frames": n}
    except RuntimeError as e:
        summary["gif"] = {"error": str(e)}
    summary["plots"] = write_plots(out, rec, _spans(summary))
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


def write_plots(out: pathlib.Path, rec: Records, spans) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    by_name = {name: (a, b) for name, a, b in spans}

    def joint_plot(fname, title, span, joints, labels):
        if span is None or not rec.joints[SNAKES[0]]:
            return
        t = np.array([x[0] for x in rec.joints[SNAKES[0]]])
        q = np.degrees(np.array([x[1] for x in rec.joints[SNAKES[0]]]))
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
    if any(rec.margins.values()):
        fig, ax = plt.subplots(figsize=(10, 3.5))
        for key, vals in rec.margins.items():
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
    ap.add_argument("--drive", action="store_true",
                    help="the drive demo instead (requbis_ros.demo_drive: cmd_vel in every "
                         "mode; its own options: --drive --help)")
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
