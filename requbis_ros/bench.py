"""Benchmarks: ``make bench`` prints a table and writes ``build/bench/results.json``.

Every figure is measured here, in one run, on this machine (a flat JSON object, name to
number); ratios are taken between measurements of the same run, never against a number
from elsewhere. Each stack is the whole suite started by ``bringup`` on a ROS domain of
its own; ``bench.load_avg_1min`` records the machine's load at the end.

- ``drive`` (``--drive-runs``): the drive's figures of docs/drive.md from ground truth in
  DIRECT worlds (``requbis_ros.bench_drive bench``: the core's planners and odometry, no
  ROS): ``drive.<mode>.vx_max_mps``, ``vy_max_mps``, ``wz_max_dps``, the ``*_half_ratio``,
  ``radius_m``, ``odom.<mode>.error_pct`` (and ``_max`` over the varied runs).
- ``drivestack``: the drive demo's courses through the whole stack (``requbis_ros.
  demo_drive``: Twist scripts on ``/<agent>/cmd_vel``, ground truth against
  ``/<agent>/odom``): ``odom.<mode>.stack_error_pct``, ``stack_path_m``,
  ``stack_yaw_error_deg``; the plot in build/bench/drive/.
- ``rtf`` (``--seconds``): ``sim.raw_real_time_factor``: the world stepped by PyBullet
  alone (DIRECT, the same bodies and physics rate, motor commands every step), measured
  before, between and after the stacks and averaged; ``sim.real_time_factor``: the whole
  stack free-running (real_time_factor 0) in lockstep, both snakes crawling (linear
  progression); ``sim.rtf_ratio`` = their ratio (goal >= 0.25);
  ``sim.real_time_factor_no_lockstep`` and ``sim.rtf_ratio_no_lockstep``: the same with
  the sim on its own clock.
- ``realtime`` (``--realtime-seconds``, ``--samples``): the stack at real time (the
  default configuration: real_time_factor 1, lockstep), both snakes crawling:
  ``sim.achieved_real_time_factor`` over the window (goal >= 0.98);
  ``driver.<snake>.missed_tick_fraction``: of the control ticks in the window, those
  whose goals reached the sim more than one control period (wall) after its states, or
  never (the sim's counters on /diagnostics; goal <= 0.01); then, snake_a stopped and
  snake_b crawling on, ``latency.trajectory_to_motor_p50_ms`` / ``_p99_ms``: from
  publishing a one-point JointTrajectory (zero stamp: now; at a uniformly random phase of
  the control period) to the goal for that joint
  arriving on ``/snake_a/_sim/joint_command`` (taken there by this process without an
  executor; the sim applies a goal as it arrives), ``latency.control_period_ms``.
- ``gaits`` (``--cycles``, ``--gait-rtf``): per snake gait, ground truth of the snake's
  centre link over whole cycles after one settling cycle, in body lengths (0.674 m) per
  cycle (``gait.<name>.body_lengths_per_cycle``, at real time) and the heading change per
  cycle (``gait.<name>.drift_deg_per_cycle``); the same at real_time_factor ``--gait-rtf``
  (0.3) and at real time beside two busy processes (``python -c "while True: pass"``):
  ``gait.<name>.rt_over_slow`` (goal within 0.9..1.1) and ``gait.<name>.loaded_over_idle``
  (goal within 0.95..1.05). Lateral undulation with anisotropic friction [0.1, 1, 1].
- ``busstream`` (``--bus-runs``, ``--bus-seconds``): ``bringup --real`` against two
  virtual buses (the Protocol 1.0 emulator, 1 ms FTDI latency timer) with both snakes
  streaming linear progression: joint states per wall second of each snake, by their
  stamps (the driver's reading times): ``driver.bus_loop_min_hz_per_s`` (the least second
  of all runs; goal >= 95), ``driver.bus_loop_runs_below_95hz`` and
  ``driver.bus_loop_median_hz``; by their receipt in this (normal-priority) process:
  ``driver.bus_loop_min_hz_per_s_received``.
- ``bus``: ``bus.hz``, ``bus.ratio_to_wire_limit``, ... the dynamixel loop alone against
  the virtual bus (requbis_ros.bench_bus); ``bus.fifo_*`` the same under SCHED_FIFO.
- ``legged``: the legged modes' figures in DIRECT worlds (requbis_ros.bench_legged).
- ``record`` (``--record-seconds``): the recorder's cost (``record.rtf_ratio``) and
  completeness (``record.lost_fraction``), bag bytes per second (requbis_ros.bench_record).

Run ``python -m requbis_ros.bench --help`` for options (``--only`` to run a subset).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import random
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager

import numpy as np

from requbis_ros.commander import OWN_DOMAINS, Commander, Pose, suite_env
from requbis_ros.core import model as m
from requbis_ros.core.urdf import SNAKES

BODY_LENGTH = sum(m.link_lengths())
RESULTS = pathlib.Path("build/bench/results.json")


# --- process handling ----------------------------------------------------------------


@contextmanager
def busy_processes(n: int):
    """``n`` processes that each keep a core busy, for as long as the block runs."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def load_avg() -> float:
    return os.getloadavg()[0]


# --- rtf: the stack against PyBullet alone ------------------------------------------


def raw_rtf(seconds: float) -> float:
    from requbis_sim.world import World

    return World.benchmark_raw(seconds=seconds)


def stack_rtf(seconds: float, lockstep: bool) -> float:
    """Sim seconds per wall second of the free-running stack, both snakes crawling."""
    with Commander.start(real_time_factor=0.0, lockstep=lockstep, quiet=True,
                         name="bench_rtf") as c:
        crawl(c, SNAKES)
        c.wait_sim(1.0)  # into the gait
        sim0, wall0 = c.sim_time(), time.monotonic()
        c.spin_until(lambda: time.monotonic() - wall0 >= seconds, seconds + 60, "rtf",
                     period=0.1)
        return (c.sim_time() - sim0) / (time.monotonic() - wall0)


def crawl(c: Commander, snakes, gait: str = "linear_progression") -> None:
    for s in snakes:
        c.set_gait(s, gait).check(f"/set_gait {s} {gait}")


def bench_rtf(seconds: float) -> dict:
    raws = [raw_rtf(seconds / 2)]
    lockstep = stack_rtf(seconds, True)
    raws.append(raw_rtf(seconds / 2))
    free = stack_rtf(seconds, False)
    raws.append(raw_rtf(seconds / 2))
    raw_lock, raw_free = (raws[0] + raws[1]) / 2, (raws[1] + raws[2]) / 2
    print(f"  raw {', '.join(f'{r:.2f}' for r in raws)}; stack lockstep {lockstep:.2f}, "
          f"no lockstep {free:.2f}", flush=True)
    return {"sim.raw_real_time_factor": float(np.mean(raws)),
            "sim.real_time_factor": lockstep, "sim.rtf_ratio": lockstep / raw_lock,
            "sim.real_time_factor_no_lockstep": free,
            "sim.rtf_ratio_no_lockstep": free / raw_free}


# --- realtime: rtf 1, missed ticks, latency -------------------------------------------


class SimCounters:
    """The sim's per-snake counters from /diagnostics ("sim: <snake> servos")."""

    def __init__(self, client: Commander):
        from diagnostic_msgs.msg import DiagnosticArray

        self.values: dict[str, dict] = {}
        client.node.create_subscription(DiagnosticArray, "/diagnostics", self._cb, 50)

    def _cb(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith("sim: ") and st.name.endswith(" servos"):
                self.values[st.name[5:-7]] = {kv.key: kv.value for kv in st.values}

    def ints(self, snake: str) -> dict:
        v = self.values.get(snake, {})
        return {k: int(v[k]) for k in ("ticks", "late", "missed", "timeouts") if k in v}


@contextmanager
def instrument_priority(priority: int = 50):
    """This process's threads at SCHED_FIFO ``priority`` meanwhile (yields True), so that
    the bench's own wake-ups are not counted in a latency it times; the normal scheduler
    after. Yields False where the privilege is missing (then the figure includes them)."""
    tids = [int(t) for t in os.listdir("/proc/self/task")]
    try:
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        applied = True
    except OSError:
        applied = False
    try:
        yield applied
    finally:
        from requbis_ros.node_glue import normal_scheduling

        normal_scheduling()


def bench_realtime(seconds: float, samples: int) -> dict:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from requbis_ros.node_glue import sim_bus
    from requbis_ros.waiting import ManualCallbackGroup, SubscriptionWaiter

    out = {}
    with Commander.start(real_time_factor=1.0, quiet=True, name="bench_realtime") as c:
        counters = SimCounters(c)
        crawl(c, SNAKES)
        c.wait_sim(2.0)
        c.spin_until(lambda: all(counters.ints(s).get("ticks") for s in SNAKES), 10.0,
                     "the sim's counters")
        first = {s: counters.ints(s) for s in SNAKES}
        sim0, wall0 = c.sim_time(), time.monotonic()
        c.spin_until(lambda: time.monotonic() - wall0 >= seconds, seconds + 60,
                     "the real-time window", period=0.1)
        sim1, wall1 = c.sim_time(), time.monotonic()
        t_end = time.monotonic()
        c.spin_until(lambda: time.monotonic() - t_end > 1.5, 5.0, "the last counters",
                     period=0.1)  # the sim publishes them every second
        out["sim.achieved_real_time_factor"] = (sim1 - sim0) / (wall1 - wall0)
        for s in SNAKES:
            a, b = first[s], counters.ints(s)
            ticks = b["ticks"] - a["ticks"]
            bad = (b["late"] - a["late"]) + (b["missed"] - a["missed"])
            out[f"driver.{s}.missed_tick_fraction"] = bad / ticks if ticks else math.nan
            out[f"driver.{s}.lockstep_timeouts"] = b["timeouts"] - a["timeouts"]
        # latency on snake_a, stopped; snake_b crawls on
        c.stop_gait("snake_a").check("/set_gait snake_a stop")
        c.wait_sim(1.0)
        joint = 3
        name = m.joint_names("snake_a")[joint]
        pub = c.node.create_publisher(JointTrajectory, "/snake_a/joint_trajectory", 10)
        waiter = SubscriptionWaiter(c.context)
        got: list = []
        waiter.add(c.node.create_subscription(
            JointState, f"{sim_bus('snake_a')}/joint_command", lambda msg: got.append(
                (time.perf_counter(), msg.position[joint])),
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
            callback_group=ManualCallbackGroup()))
        c.spin_until(lambda: pub.get_subscription_count() > 0, 30.0, "the driver")
        c.spin_until(lambda: waiter.spin_once(0.05) or len(got) > 10, 30.0, "commands")
        with instrument_priority() as fifo:
            lat = _latency_samples(pub, waiter, got, name, joint, samples)
        waiter.destroy()
        out["latency.trajectory_to_motor_p50_ms"] = float(np.percentile(lat, 50))
        out["latency.trajectory_to_motor_p99_ms"] = float(np.percentile(lat, 99))
        out["latency.control_period_ms"] = 1e3 / 120.0
        out["latency.instrument_fifo"] = float(fifo)
    return out


def _latency_samples(pub, waiter, got: list, name: str, joint: int, samples: int) -> list:
    """ms from publishing a one-point trajectory for ``name`` to its goal in ``got``."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    # steps of 0.2 rad at once about the goal the joint holds (the crawl stopped it
    # anywhere): the driver refuses a first point farther from the joints than their
    # speed covers in core.trajectory.CATCH_UP (50 ms)
    centre, step = got[-1][1], 0.1
    lat = []
    phase = np.random.default_rng(0)
    for k in range(samples + 5):
        step = -step
        target = centre + step
        msg = JointTrajectory(joint_names=[name])
        msg.points = [JointTrajectoryPoint(positions=[target], time_from_start=Duration())]
        # this loop wakes on the goals, which leave right after each tick: publishing
        # at once would always just miss a tick (the worst phase); a client's
        # trajectory comes at any time of the control period
        time.sleep(phase.uniform(0.0, 1.0 / 120.0))
        got.clear()
        t_pub = time.perf_counter()
        pub.publish(msg)
        deadline = t_pub + 2.0
        while not any(abs(q - target) < 1e-9 for _, q in got):
            if time.perf_counter() > deadline:
                raise TimeoutError("no goal for the trajectory within 2 s")
            waiter.spin_once(0.05)
        t_goal = next(t for t, q in got if abs(q - target) < 1e-9)
        if k >= 5:  # the first few warm up discovery and caches
            lat.append((t_goal - t_pub) * 1e3)
        t_wait = time.perf_counter() + 0.05  # the joint moves a little
        while time.perf_counter() < t_wait:
            waiter.spin_once(0.01)
    return lat


# --- gaits: displacement per cycle at real time, slowed, and loaded ---------------------


GAIT_START = 4.0  # sim s: the gaits start here (the stack is up, the snakes settled)
GAIT_LEAD = 0.3  # s from a start time to the blend's start (the gait node's lead)


def gait_run(name: str, cycles: float, rtf: float, period: float, busy: int = 0
             ) -> tuple[float, float, np.ndarray]:
    """(body lengths per cycle, |heading change| deg per cycle, track) of snake_a's gait,
    started at sim time GAIT_START (``/set_gait`` with a start time) and measured on the
    sim's own ground-truth stamps from one cycle after the blend for ``cycles`` cycles;
    track: (stamp, x, y) of every ground-truth pose of that window."""
    from geometry_msgs.msg import PoseStamped

    # lateral undulation needs anisotropic friction on flat ground (docs/model.md, Simulation);
    # snake_b lies 3 m away: rolling and sidewinding move snake_a sideways, into snake_b at
    # its default spawn 0.3 m beside it within a cycle or two (then they measured the crash)
    sim_params = {"snake_b.spawn": "[-0.225,3.0,0.02,0.0]"}
    if name == "lateral_undulation":
        sim_params["anisotropic_friction"] = "[0.1,1.0,1.0]"
    t0 = GAIT_START + GAIT_LEAD + period
    t1 = t0 + cycles * period
    poses: list[Pose] = []  # every ground-truth pose of snake_a, by its stamp
    with busy_processes(busy), Commander.start(real_time_factor=rtf, sim_params=sim_params,
                                               quiet=True, name="bench_gait") as c:
        c.node.create_subscription(PoseStamped, "/snake_a/ground_truth",
                                   lambda msg: poses.append(Pose.of(msg)), 100)
        c.set_gait("snake_a", name, start=GAIT_START).check(f"/set_gait snake_a {name}")
        c.spin_until(lambda: poses and poses[-1].stamp >= t1,
                     60 + 4 * (t1 - GAIT_START) / rtf, f"{name} cycles", period=0.05)
    track = np.array([(p.stamp, *p.position[:2], p.yaw) for p in poses
                      if t0 - 0.05 <= p.stamp <= t1 + 0.05])
    at = [np.interp(t, track[:, 0], track[:, k]) for t in (t0, t1) for k in (1, 2)]
    dist = float(np.hypot(at[2] - at[0], at[3] - at[1]))
    inside = track[(track[:, 0] >= t0) & (track[:, 0] <= t1)]
    turned = float(np.sum(np.remainder(np.diff(inside[:, 3]) + math.pi, 2 * math.pi) - math.pi))
    return dist / BODY_LENGTH / cycles, abs(math.degrees(turned)) / cycles, track[:, :3]


def track_spread(a: np.ndarray, b: np.ndarray) -> float:
    """The largest distance (m) between two runs' tracks at the stamps both have."""
    common, ia, ib = np.intersect1d(a[:, 0], b[:, 0], return_indices=True)
    if not len(common):
        return math.inf
    return float(np.max(np.hypot(*(a[ia, 1:3] - b[ib, 1:3]).T)))


def bench_gaits(cycles: float, slow_rtf: float) -> dict:
    import yaml

    from requbis_ros.core.gaits import SNAKE_GAITS, load_gaits
    from requbis_ros.node_glue import config_path

    with open(config_path("gaits.yaml"), encoding="utf-8") as f:
        gaits = load_gaits(yaml.safe_load(f)["gait"]["ros__parameters"]["gaits"])
    out = {"gait.slow_real_time_factor": slow_rtf}
    for name in SNAKE_GAITS:
        period = gaits[name].period()
        rt, drift, track_rt = gait_run(name, cycles, 1.0, period)
        slow, _, track_slow = gait_run(name, cycles, slow_rtf, period)
        loaded, _, track_loaded = gait_run(name, cycles, 1.0, period, busy=2)
        spread = max(track_spread(track_rt, track_slow), track_spread(track_rt, track_loaded))
        out[f"gait.{name}.body_lengths_per_cycle"] = rt
        out[f"gait.{name}.drift_deg_per_cycle"] = drift
        out[f"gait.{name}.body_lengths_per_cycle_slow"] = slow
        out[f"gait.{name}.body_lengths_per_cycle_loaded"] = loaded
        out[f"gait.{name}.rt_over_slow"] = rt / slow
        out[f"gait.{name}.loaded_over_idle"] = loaded / rt
        out[f"gait.{name}.track_spread_mm"] = 1e3 * spread
        print(f"  {name}: {rt:.4f} BL/cycle at real time, {slow:.4f} at {slow_rtf:g}, "
              f"{loaded:.4f} beside two busy processes; drift {drift:.2f} deg/cycle; the "
              f"three tracks at most {1e3 * spread:.3g} mm apart", flush=True)
    return out


# --- busstream: the dynamixel drivers streaming a gait against virtual buses -------------


def bus_stream_run(seconds: float, tmp: str) -> tuple[dict, dict]:
    """Joint states of each snake per wall second while both stream linear progression:
    by their stamps (the driver's reading times: its loop's rate) and by their receipt
    here (what a client sees, this process's own delays included)."""
    from sensor_msgs.msg import JointState

    from requbis_ros.bench_bus import start_virtual_bus
    from requbis_ros.bench_bus import stop as stop_bus
    from requbis_ros.waiting import ManualCallbackGroup, SubscriptionWaiter

    buses, links = [], {}
    try:
        for s in SNAKES:
            proc, links[s], _ = start_virtual_bus(tmp, s)
            buses.append(proc)
        args = ("--real", *[a for s in SNAKES for a in ("--port", f"{s}:={links[s]}")],
                "--driver-param", "latency_timer:=1.0")
        with Commander.start(args=args, quiet=True, name="bench_busstream") as c:
            counts = {s: [] for s in SNAKES}  # (stamp, receipt): wall clock, s
            waiter = SubscriptionWaiter(c.context)
            for s in SNAKES:
                waiter.add(c.node.create_subscription(
                    JointState, f"/{s}/joint_states", lambda msg, s=s: counts[s].append(
                        (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9,
                         time.time())), 500,  # 5 s of them: none lost if this waits
                    callback_group=ManualCallbackGroup()))
            t_ready = time.monotonic()
            while time.monotonic() - t_ready < 30 and not all(counts.values()):
                waiter.spin_once(0.1)
            crawl(c, SNAKES)
            t0 = time.time() + 1.0  # from a second after the start (the stamps' clock)
            for s in SNAKES:
                counts[s].clear()
            while time.time() < t0 + seconds + 0.5:  # the last second's stamps arrive
                c.check_alive("the joint states")
                waiter.spin_once(0.1)
            waiter.destroy()
            stamped, received = {}, {}
            for s in SNAKES:
                for out, t in ((stamped, np.array([x for x, _ in counts[s]])),
                               (received, np.array([y for _, y in counts[s]]))):
                    out[s] = [int(np.sum((t >= t0 + k) & (t < t0 + k + 1)))
                              for k in range(int(seconds))]
            return stamped, received
    finally:
        for bus in buses:
            stop_bus(bus)


def bench_bus_stream(runs: int, seconds: float) -> dict:
    def spans(counts):
        return ", ".join(f"{s} {min(v)}..{max(v)}" for s, v in counts.items())

    lows, lows_received, below, all_hz = [], [], 0, []
    for run in range(runs):
        with tempfile.TemporaryDirectory(prefix="requbis-busstream-") as tmp:
            per_s, received = bus_stream_run(seconds, tmp)
        low = min(min(v) for v in per_s.values())
        lows.append(low)
        lows_received.append(min(min(v) for v in received.values()))
        below += low < 95
        all_hz += [x for v in per_s.values() for x in v]
        print(f"  run {run + 1}/{runs}: least second {low} Hz by the stamps ({spans(per_s)});"
              f" as received here {spans(received)}", flush=True)
    return {"driver.bus_loop_min_hz_per_s": float(min(lows)),
            "driver.bus_loop_min_hz_per_s_received": float(min(lows_received)),
            "driver.bus_loop_runs_below_95hz": float(below),
            "driver.bus_loop_median_hz": float(np.median(all_hz)),
            "driver.bus_loop_runs": float(runs)}


# --- the dynamixel loop alone, and the legged modes --------------------------------------


def bench_bus_figures(seconds: float) -> dict:
    """bench_bus with normal scheduling, then (a process of its own, if the user may)
    the backend's loop and the emulator under SCHED_FIFO priority 10 (``bus.fifo_*``)."""
    from requbis_ros.bench_bus import bench_bus

    out = bench_bus(seconds)
    run = subprocess.run([sys.executable, "-m", "requbis_ros.bench_bus", str(seconds),
                          "--fifo", "10", "--no-naive"], capture_output=True, text=True,
                         env=suite_env(int(os.environ.get("ROS_DOMAIN_ID", "0"))),
                         timeout=60 + 4 * seconds)
    if run.returncode == 0:
        out.update(json.loads(run.stdout))
    else:
        print(f"bench: no SCHED_FIFO figures (bus.fifo_*): {run.stderr.strip()[-300:]}",
              file=sys.stderr)
    return out


def bench_record_figures(seconds: float) -> dict:
    from requbis_ros.bench_record import bench_record

    return bench_record(seconds)


def bench_legged_figures(runs: int) -> dict:
    from requbis_ros.bench_legged import bench_legged

    return bench_legged(runs)


def bench_drive_figures(runs: int) -> dict:
    """The drive's figures from ground truth in DIRECT worlds (requbis_ros.bench_drive:
    the core's planners and odometry without ROS; about 10 min)."""
    from requbis_ros.bench_drive import bench

    return bench(runs=runs)


def bench_drive_stack_figures() -> dict:
    """The drive demo's courses through the whole stack (requbis_ros.demo_drive: bringup,
    Twist scripts on /<agent>/cmd_vel, ground truth against /<agent>/odom; tens of
    minutes): ``odom.<mode>.stack_error_pct`` and the path driven."""
    from requbis_ros import demo_drive

    s = demo_drive.run(pathlib.Path("build/bench/drive"), None,
                       domain=random.choice(OWN_DOMAINS))  # a domain of its own
    out = {}
    for mode, fig in s["modes"].items():
        if fig.get("error_pct") is not None:
            out[f"odom.{mode}.stack_error_pct"] = float(fig["error_pct"])
            out[f"odom.{mode}.stack_path_m"] = float(fig["path_m"])
            out[f"odom.{mode}.stack_yaw_error_deg"] = float(fig["yaw_odom_deg"]
                                                            - fig["yaw_truth_deg"])
    if not s["ok"]:
        print(f"bench: the drive demo failed: {s.get('failure')}", file=sys.stderr)
    return out


BENCHES = {
    "drive": lambda a: bench_drive_figures(a.drive_runs),
    "drivestack": lambda a: bench_drive_stack_figures(),
    "bus": lambda a: bench_bus_figures(a.seconds),
    "busstream": lambda a: bench_bus_stream(a.bus_runs, a.bus_seconds),
    "legged": lambda a: bench_legged_figures(a.runs),
    "rtf": lambda a: bench_rtf(a.seconds),
    "realtime": lambda a: bench_realtime(a.realtime_seconds, a.samples),
    "gaits": lambda a: bench_gaits(a.cycles, a.gait_rtf),
    "record": lambda a: bench_record_figures(a.record_seconds),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHES), help="run only these")
    ap.add_argument("--cycles", type=float, default=4.0, help="gait cycles measured")
    ap.add_argument("--gait-rtf", type=float, default=0.3, help="the slowed gait runs' pacing")
    ap.add_argument("--seconds", type=float, default=10.0, help="wall s of each RTF window")
    ap.add_argument("--realtime-seconds", type=float, default=60.0,
                    help="wall s of the real-time window")
    ap.add_argument("--samples", type=int, default=200, help="latency samples")
    ap.add_argument("--runs", type=int, default=10, help="runs per transformation (legged)")
    ap.add_argument("--bus-runs", type=int, default=10, help="runs of busstream")
    ap.add_argument("--bus-seconds", type=float, default=60.0, help="wall s of each busstream run")
    ap.add_argument("--record-seconds", type=float, default=8.0,
                    help="wall s per segment without / with the recorder (6 with)")
    ap.add_argument("--drive-runs", type=int, default=2,
                    help="runs with friction and masses varied (drive)")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)

    results: dict = {}
    path = pathlib.Path(args.out)
    if path.exists():  # other suites' figures stay; ours are replaced
        results.update(json.loads(path.read_text()))
    for name in args.only or BENCHES:
        print(f"[bench] {name} (load {load_avg():.1f})", flush=True)
        results.update(BENCHES[name](args))
    results["bench.load_avg_1min"] = load_avg()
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
