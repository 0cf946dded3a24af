"""Fuzz: 10 000 random and malformed trajectories and service calls against a running suite.

In ``make test`` (about 1 to 2 min); ``make fuzz`` runs it alone.

``bringup`` starts the whole simulated suite (sim in lockstep at real time, both drivers,
the gait node, the mode manager). A seeded generator (``FUZZ_SEED``, default below; the
seed is in the failure message) sends, in one run:

- 9 000 trajectories to ``/<snake>/joint_trajectory``, a quarter of them valid (random
  joints, points and timing within the limits, some stamped a little late), the rest
  malformed in every way the driver's rules name: non-finite values, positions past the
  limits, unknown, duplicate, empty and huge names, rows of the wrong length, no points,
  times that do not increase, stamps that end in the past, lie far ahead or are of the
  wall clock, too many names or points;
- 1 000 service calls: ``/set_mode`` and ``/set_gait`` with valid and invalid modes,
  snakes, gaits and speeds, and ``/<snake>/set_attachment``.

and checks, from what the nodes publish:

- no process dies (bringup stops all and exits if one does);
- every malformed trajectory is refused with a line in its driver's log, one each (valid
  ones may be refused as late, see there);
- no goal outside the joint limits is ever written to the servos (every goal the drivers
  send on ``/<snake>/_sim/joint_command``), and the sim refused none;
- no joint moves faster than its no-load speed (the measured joint states);
- the control loop never stops for more than 3 periods: in lockstep a driver that stalls
  holds the sim (up to ``lockstep_timeout``, then the sim steps on without it and counts a
  timeout), so every state the sim published was answered, no timeout, and the drivers'
  watchdogs (a stall on both clocks) never fired;
- every service call gets an answer;
- ``/mode_state`` stays truthful: every message names both snakes with known modes, and
  once the calls stop and no transition runs, a snake said to be a biped stands (ground
  truth of its centre link; in snake mode random trajectories may arch a snake up, which
  makes it no biped).
"""

from __future__ import annotations

import math
import os
import re
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)
from builtin_interfaces.msg import Duration, Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from requbis_msgs.msg import ModeState  # noqa: E402
from requbis_msgs.srv import SetAttachment, SetGait, SetMode  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from requbis_ros.commander import Commander  # noqa: E402
from requbis_ros.core import model as m  # noqa: E402

SNAKES = ("snake_a", "snake_b")
SEED = int(os.environ.get("FUZZ_SEED", "20261216"))
N_TRAJECTORIES = 9_000
N_CALLS = 1_000
BATCH = 4  # trajectories sent before waiting for their refusals: 2 per snake in flight,
          # beside the gait node's and the mode manager's (the drivers' subscriptions keep 10)
IN_FLIGHT = 4  # calls of one service waiting for their answers
LO, HI = m.joint_limits()
VMAX = m.velocity_limits()
# The servos' speed measured over 3 control periods (25 ms) and as they report it: at most
# SPEED_TOL of its no-load speed, except where the servo is at its stall torque (|effort| >=
# STALL of its limit): a joint pushed by the body (a fall) passes its no-load speed then, as
# a real servo back-driven does. Below it the sim's solver lets a joint pushed by contacts
# pass it by up to about 30 % (requbis_sim.world.SOLVER_ITERATIONS; seen here 1.16x, and
# 1.25x in a CI run, whether at the stall torque or not was not recorded)
SPEED_WINDOW = 3
SPEED_TOL = 1.4
STALL = 0.9
EMAX = m.effort_limits()
MODES = {"snake", "biped", "quadruped", "transition", "fault"}
GAITS = ["linear_progression", "lateral_undulation", "sidewinding", "rolling", "biped_walk",
         "quadruped_creep", "stop", ""]
STANDING_Z = 0.06  # m: the centre link of a standing biped is well above this (lying: 0.02)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _duration(t: float) -> Duration:
    sec = math.floor(t)
    return Duration(sec=int(sec), nanosec=min(int(round((t - sec) * 1e9)), 999_999_999))


def _time(t: float) -> Time:
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=min(int(round((t - sec) * 1e9)), 999_999_999))


class Generator:
    """Trajectories and calls, each either valid or malformed in one named way."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def _names(self, snake: str, k: int) -> list[str]:
        return list(self.rng.choice(m.joint_names(snake), size=k, replace=False))

    def _positions(self, idx, n: int) -> np.ndarray:
        lo, hi = LO[idx], HI[idx]
        return lo + (hi - lo) * self.rng.random((n, len(idx)))

    def trajectory(self, snake: str, now: float) -> tuple[JointTrajectory, bool]:
        """(message, malformed)."""
        rng = self.rng
        names = m.joint_names(snake)
        k = int(rng.integers(1, 8))
        idx = sorted(rng.choice(7, size=k, replace=False))
        jn = [names[i] for i in idx]
        n = int(rng.integers(1, 6))
        pos, vel, stamp = self._positions(idx, n), None, 0.0
        # points far enough apart for the joints' speeds (half of them: a Hermite's peak
        # lies above its mean), or the driver refuses them as too fast
        gaps = np.max(np.abs(np.diff(pos, axis=0)) / (0.5 * VMAX[idx]), axis=1)
        times = np.cumsum(np.maximum(rng.uniform(0.05, 1.0, n), np.concatenate([[0], gaps])))
        # and the first point late enough to be reached from anywhere (the driver refuses a
        # first point farther from the joints than their speed covers in its time)
        times += max(0.0, float(np.max((HI[idx] - LO[idx]) / (0.5 * VMAX[idx]))) - times[0])
        if rng.random() < 0.3:
            vel = rng.uniform(-1.0, 1.0, (n, k))
        kind = rng.choice(["valid", "valid_late", "nan", "inf", "past_limit", "unknown",
                           "other_snake", "duplicate", "empty_name", "short_row",
                           "long_row", "vel_row", "no_points", "no_names", "no_positions",
                           "times", "ended", "far_future", "too_fast", "wall_clock",
                           "effort", "acceleration", "many_names", "many_points",
                           "huge_name"],
                          p=[0.2, 0.05] + [0.744 / 20] * 20 + [0.002] * 3)  # the big ones rare
        acc = eff = None
        if kind == "valid_late":  # started a little before now, ends well after; the
            stamp = max(now - 0.02, 1e-3)  # catch-up into its first point is slow enough
            times = times + 2.0
        elif kind in ("nan", "inf"):
            bad = math.nan if kind == "nan" else rng.choice([math.inf, -math.inf])
            target = pos if vel is None or rng.random() < 0.5 else vel
            target[rng.integers(n), rng.integers(k)] = bad
        elif kind == "past_limit":
            p, j = int(rng.integers(n)), int(rng.integers(k))
            over = float(10.0 ** rng.uniform(-5, 1))
            pos[p, j] = HI[idx[j]] + over if rng.random() < 0.5 else LO[idx[j]] - over
        elif kind == "unknown":
            jn[int(rng.integers(k))] = "joint_" + "".join(rng.choice(list("xyz_09"), 8))
        elif kind == "other_snake":
            other = SNAKES[1 - SNAKES.index(snake)]
            jn[int(rng.integers(k))] = m.joint_names(other)[int(rng.integers(7))]
        elif kind == "duplicate":
            if k == 1:
                jn, pos = jn * 2, np.repeat(pos, 2, axis=1)
                vel = None if vel is None else np.repeat(vel, 2, axis=1)
            else:
                jn[1] = jn[0]
        elif kind == "empty_name":
            jn[int(rng.integers(k))] = ""
        elif kind == "huge_name":
            jn[int(rng.integers(k))] = "q" * int(rng.integers(10_000, 200_000))
        elif kind == "short_row":
            pos = [list(r) for r in pos]
            pos[int(rng.integers(n))].pop()
        elif kind == "long_row":
            pos = [list(r) for r in pos]
            pos[int(rng.integers(n))].append(0.0)
        elif kind == "vel_row":
            vel = [list(r) for r in rng.uniform(-1, 1, (n, k))]
            vel[int(rng.integers(n))].append(0.0)
        elif kind == "no_points":
            n, times, pos, vel = 0, [], [], None
        elif kind == "no_names":
            jn = []
            pos = [[] for _ in range(n)]
            vel = None
        elif kind == "no_positions":
            pos = [[] for _ in range(n)]
            vel = rng.uniform(-1, 1, (n, k))
        elif kind == "times":  # (a negative time is no Duration: not sendable)
            if n == 1:
                n, times = 2, np.append(times, times[0])
                pos = np.vstack([pos, pos])
                vel = None if vel is None else np.vstack([vel, vel])
            i = int(rng.integers(1, n))
            times[i] = max(times[i - 1] - float(rng.uniform(0, 0.5)), 0.0)
        elif kind == "ended":
            stamp = now - float(times[-1]) - float(rng.uniform(0.5, 30.0))
            if stamp < 0.01:  # too early in the run for a stamp that ends in the past
                kind, stamp = "valid", 0.0
        elif kind == "far_future":
            stamp = now + float(rng.uniform(30.0, 1e6))  # now: this test's view, seconds behind
        elif kind == "wall_clock":
            stamp = time.time()
        elif kind == "too_fast":  # a point's velocity, or a segment, 2-20x a joint's speed
            j = int(rng.integers(k))
            over = float(VMAX[idx[j]] * rng.uniform(2.0, 20.0))
            if n == 1 or rng.random() < 0.5:
                vel = np.zeros((n, k)) if vel is None else vel
                vel[int(rng.integers(n)), j] = over * rng.choice([-1.0, 1.0])
            else:
                i = int(rng.integers(1, n))
                pos[i, j] = pos[i - 1, j] + (0.2 if pos[i - 1, j] < 0 else -0.2)
                times[i:] += (times[i - 1] + 0.2 / over) - times[i]  # 0.2 rad at `over`
                vel = None  # linear: its mean speed is `over`
        elif kind == "effort":  # the servos take no efforts
            eff = rng.uniform(-1.0, 1.0, (n, k))
        elif kind == "acceleration":  # one finite number per joint, or none
            acc = rng.uniform(-1.0, 1.0, (n, k + int(rng.choice([-1, 1]))))
            if k == 1 or rng.random() < 0.5:
                acc = rng.uniform(-1.0, 1.0, (n, k))
                acc[int(rng.integers(n)), int(rng.integers(k))] = math.nan
        elif kind == "many_names":
            jn = [names[0]] * int(rng.integers(8, 40_000))
            pos = [[0.0] * len(jn)]
            times, vel, n = times[:1], None, 1
        elif kind == "many_points":
            n = int(rng.integers(10_001, 12_000))
            times, pos, vel = np.arange(1, n + 1) * 0.01, np.zeros((n, k)), None
        msg = JointTrajectory(joint_names=jn)
        if stamp:
            msg.header.stamp = _time(stamp)
        for i in range(n):
            msg.points.append(JointTrajectoryPoint(
                positions=[float(x) for x in pos[i]],
                velocities=[] if vel is None else [float(x) for x in vel[i]],
                accelerations=[] if acc is None else [float(x) for x in acc[i]],
                effort=[] if eff is None else [float(x) for x in eff[i]],
                time_from_start=_duration(float(times[i]))))
        return msg, kind not in ("valid", "valid_late")

    def call(self):
        """(service name, request)."""
        rng = self.rng
        what = rng.choice(["set_mode", "set_gait", "set_attachment"], p=[0.48, 0.5, 0.02])
        if what == "set_mode":
            mode = rng.choice(["snake", "biped", "quadruped", "fault", "", "Snake",
                               "x" * int(rng.integers(1, 100_000))],
                              p=[0.25, 0.25, 0.1, 0.1, 0.1, 0.1, 0.1])
            snakes = [list(s) for s in ([], ["snake_a"], ["snake_b"], list(SNAKES),
                                        ["snake_c"], ["snake_a", "snake_a"])]
            return "/set_mode", SetMode.Request(mode=str(mode),
                                                snakes=snakes[int(rng.integers(len(snakes)))])
        if what == "set_gait":
            speed = float(rng.choice([1.0, 0.5, 2.0, 0.0, -1.0, math.nan, math.inf, 1e-300,
                                      1e300]))
            snake = str(rng.choice(list(SNAKES) + ["snake_c", ""]))
            return "/set_gait", SetGait.Request(snake=snake, gait=str(rng.choice(GAITS)),
                                                speed=speed)
        snake = str(rng.choice(SNAKES))
        return f"/{snake}/set_attachment", SetAttachment.Request(engage=bool(rng.random() < 0.5))


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _refusals(text: str, snake: str) -> int:
    return len(re.findall(rf"\[{snake}\.driver\]: trajectory refused: ", text))


def _late(text: str, snake: str) -> int:
    """Refusals by the catch-up rule (of valid trajectories that arrived late)."""
    return len(re.findall(rf"\[{snake}\.driver\]: trajectory refused: it started ", text))


@pytest.fixture
def suite(tmp_path):
    proc = rosproc.start_bringup(log_dir=tmp_path)
    robot = Commander(proc, name="test_fuzz")
    try:
        yield proc, robot
    finally:
        robot.close()
        if proc.alive():
            proc.stop(timeout=20.0)


@pytest.mark.fuzz
@pytest.mark.timeout(900)
def test_ten_thousand_random_and_malformed_inputs(suite):
    proc, robot = suite
    node = robot.node
    seed_note = f"(FUZZ_SEED={SEED})"
    states = {s: rosproc.inbox(node, f"/{s}/joint_states", JointState, DEEP) for s in SNAKES}
    goals = {s: rosproc.inbox(node, f"/{s}/_sim/joint_command", JointState, DEEP)
             for s in SNAKES}
    truth = {s: rosproc.inbox(node, f"/{s}/ground_truth", PoseStamped, 10) for s in SNAKES}
    mode_state = rosproc.inbox(node, "/mode_state", ModeState, LATCHED)
    diagnostics = rosproc.inbox(node, "/diagnostics", DiagnosticArray, DEEP)
    pubs = {s: node.create_publisher(JointTrajectory, f"/{s}/joint_trajectory", 1000)
            for s in SNAKES}
    # deep reply readers: a Fast DDS reply reader keeps every client's replies of that
    # service, the mode manager's calls of /set_gait too (docs/HOSTILE.md, case 8)
    clients = {name: node.create_client(t, name, qos_profile=QoSProfile(depth=100))
               for name, t in (
        ("/set_mode", SetMode), ("/set_gait", SetGait),
        ("/snake_a/set_attachment", SetAttachment), ("/snake_b/set_attachment", SetAttachment))}

    robot.spin_until(lambda: all(i.count > 10 for i in states.values())
                   and mode_state.last is not None
                   and all(c.service_is_ready() for c in clients.values())
                   and all(p.get_subscription_count() >= 1 for p in pubs.values()),
                   120.0, "the suite up (joint states, /mode_state, services)")

    gen = Generator(SEED)
    malformed = {s: 0 for s in SNAKES}
    pending = []
    sent = 0
    calls_every = (N_TRAJECTORIES + N_CALLS) // N_CALLS
    n_calls = 0

    def call(name, req) -> None:
        """Call, with at most IN_FLIGHT calls of one service waiting (a caller waits for its
        answer; /set_mode's queue holds 100, the others 10)."""
        robot.spin_until(lambda: sum(not f.done() for n, _, f in pending if n == name)
                       < IN_FLIGHT, 120.0, f"an answer from {name} {seed_note}")
        pending.append((name, req, clients[name].call_async(req)))

    def driver_caught_up() -> bool:
        text = proc.log_text()
        return all(_refusals(text, s) - _late(text, s) >= malformed[s] for s in SNAKES)

    while sent < N_TRAJECTORIES:
        for _ in range(BATCH):
            if sent >= N_TRAJECTORIES:
                break
            snake = SNAKES[sent % 2]
            now = _stamp(states[snake].last)
            msg, bad = gen.trajectory(snake, now)
            pubs[snake].publish(msg)
            malformed[snake] += bad
            sent += 1
            if sent % calls_every == 0 and n_calls < N_CALLS:
                call(*gen.call())
                n_calls += 1
        robot.spin_until(driver_caught_up, 120.0,
                       f"the drivers' refusals of {malformed} malformed trajectories "
                       f"{seed_note}")
    while n_calls < N_CALLS:
        call(*gen.call())
        n_calls += 1
    assert sent + n_calls >= 10_000

    # every call answered
    robot.spin_until(lambda: all(f.done() for _, _, f in pending), 180.0,
                   f"answers to all {len(pending)} calls "
                   f"({sum(not f.done() for _, _, f in pending)} open) {seed_note}")
    # one refusal per malformed trajectory. Valid ones may be refused as late (the catch-up
    # rule: "it started ..."; this test's view of the clock lags when it is busy, and a
    # valid trajectory moves a snake off the curve of the gait node's stream) and the
    # gait node's stream as ended (a message that lags more than its horizon)
    text = proc.log_text()
    for s in SNAKES:
        late = _late(text, s)
        ended = len(re.findall(rf"\[{s}\.driver\]: trajectory refused: it ends in the past",
                               text))
        others = _refusals(text, s) - late
        assert malformed[s] <= others <= malformed[s] + ended, (s, malformed[s], others,
                                                                 ended, seed_note)

    # let every transition end, then /mode_state against ground truth
    def settled():
        st = mode_state.last
        return st is not None and not st.transition and "transition" not in st.modes
    robot.spin_until(settled, 120.0, "no transition running")

    def truthful():  # a biped stands (in snake mode any pose goes: an arch is no biped)
        st = mode_state.last
        return all(truth[snake].last.pose.position.z > STANDING_Z
                   for snake, mode in zip(st.snakes, st.modes) if mode == "biped")
    robot.spin_until(lambda: all(i.last is not None for i in truth.values()), 10.0,
                   "ground truth")
    try:
        robot.spin_until(truthful, 15.0, "/mode_state agreeing with ground truth")
    except TimeoutError:
        pytest.fail(f"/mode_state {list(mode_state.last.modes)} against the centre links' "
                    f"heights {[round(truth[s].last.pose.position.z, 3) for s in SNAKES]} m "
                    f"(standing above {STANDING_Z} m) {seed_note}")
    for msg in mode_state.since(0):
        assert list(msg.snakes) == list(SNAKES), msg
        assert set(msg.modes) <= MODES, msg.modes

    assert "control loop stalled" not in proc.log_text(), seed_note
    diags = {st.name: {kv.key: kv.value for kv in st.values}
             for msg in diagnostics.since(0) for st in msg.status}
    sim_servos = {s: diags[f"sim: {s} servos"] for s in SNAKES}

    # no process died
    assert proc.alive(), proc.describe()
    assert "exited" not in proc.log_text(), proc.describe()

    for s in SNAKES:
        names = m.joint_names(s)
        # no goal outside the limits reached the servos
        written = goals[s].since(0)
        # a goal a tick, as a joint state: the goals of the whole run (how many ticks a
        # run has depends on the machine's load; a loaded run had 996 of them)
        ticks = len(states[s].since(0))
        assert ticks > 100 and len(written) >= 0.9 * ticks, \
            f"{s}: {len(written)} goals seen for {ticks} joint states"
        for g in written:
            idx = [names.index(n) for n in g.name]
            q = np.array(g.position)
            assert np.all((q >= LO[idx]) & (q <= HI[idx])), (s, g.name, q)
        # the control loop never stopped: the sim (in lockstep) had every state answered,
        # no lockstep timeout, and the driver's watchdog never saw a stall
        servos = sim_servos[s]
        assert servos["member"] == "True" and servos["timeouts"] == "0", (s, servos)
        assert int(servos["answers"]) >= int(servos["ticks"]) - 2, (s, servos)
        # no joint faster than its limit unless back-driven at its stall torque (over each
        # window of intervals between the states this test received: a busy test process
        # may miss some, the mean speed is still bounded; and the speed the servo reports)
        js = states[s].since(0)
        t = np.array([_stamp(x) for x in js])
        assert np.all(np.diff(t) > 0), f"{s}: joint-state stamps not increasing"
        full = [x for x in js if len(x.position) == len(x.velocity) == len(x.effort) == 7]
        assert len(full) > 0.9 * len(js), f"{s}: {len(full)} of {len(js)} states complete"
        q, v, e = (np.array([getattr(x, f) for x in full]) for f in ("position", "velocity",
                                                                     "effort"))
        tq = np.array([_stamp(x) for x in full])
        stalled = np.abs(e) >= STALL * EMAX
        w = SPEED_WINDOW
        windows = [(f"over {w} states", np.abs(q[w:] - q[:-w]) / (tq[w:] - tq[:-w])[:, None],
                    np.any([stalled[k:len(full) - w + k] for k in range(w + 1)], axis=0)),
                   ("reported", np.abs(v), stalled)]
        for how, speed, back_driven in windows:
            ratio = np.where(back_driven, 0.0, speed / VMAX)
            worst = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            assert ratio.max() <= SPEED_TOL, (
                f"{s}: {names[worst[1]]} at {speed[worst]:.2f} rad/s {how}, "
                f"{ratio.max():.2f}x its limit {VMAX[worst[1]]:.2f} rad/s below its stall "
                f"torque, at t={tq[worst[0]]:.3f} s {seed_note}")
    assert "command refused" not in proc.log_text()  # the sim refused no goal
