"""Play a snake gait on one snake in a DIRECT PyBullet world (no ROS), judged by ground truth.

The runner steps the world itself: every control tick (100 Hz, as the driver) it sets the
servos' position targets from a motion (anything with ``state(t) -> (positions,
velocities)``, e.g. :class:`requbis_ros.core.steering.DriveMotion`, or a plain function of
time giving the joint angles), with the servos' real limits (POSITION_CONTROL, force =
stall torque, maxVelocity = no-load speed, :func:`requbis_sim.keyframe_runner.command`),
and records the ground truth of the snake's *virtual chassis* every ``observe_every`` s:
the mass-weighted mean of the links' centres (world x, y) and the heading of the body's
principal axis seen from above, pointing from foot A towards foot B (Rollinson and
Choset's virtual chassis, in the ground plane). The chassis is what the snake drive's
velocities and odometry refer to (:mod:`requbis_ros.core.odometry`), because link_3's
own heading swings with the wave.

This is what the calibration of ``config/drive.yaml`` (:mod:`requbis_ros.bench_drive`)
and the snake drive's world tests use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pybullet as p

from requbis_ros.core import model
from requbis_ros.core import odometry as odo
from requbis_sim import keyframe_runner as kr
from requbis_sim.world import ISOTROPIC, Spawn, World

SNAKE = "snake_a"
_MASSES = np.array(model.link_masses())


def make_world(client: int, lateral_friction=0.5, anisotropic_friction=ISOTROPIC,
               mass_scale=None, yaw: float = 0.0, snake: str = SNAKE) -> World:
    """One snake lying straight, its middle at the origin, heading ``yaw``.
    ``mass_scale``: 8 factors on the links' masses (and inertias)."""
    half = 3 * model.NORMAL_LINK
    spawn = Spawn(-half * math.cos(yaw), -half * math.sin(yaw), model.LINK_HEIGHT / 2, yaw)
    w = World.create(client, snakes=[snake], spawn={snake: spawn},
                     lateral_friction=lateral_friction,
                     anisotropic_friction=anisotropic_friction)
    if mass_scale is not None:
        body = w.bodies[snake]
        for i, k in enumerate(mass_scale):
            info = p.getDynamicsInfo(body, i - 1, physicsClientId=client)
            p.changeDynamics(body, i - 1, mass=info[0] * float(k),
                             localInertiaDiagonal=[v * float(k) for v in info[2]],
                             physicsClientId=client)
    return w


def link_centres(world: World, snake: str = SNAKE) -> np.ndarray:
    """(8, 3) world positions of the links' centres (ground truth)."""
    c, body = world.client_id, world.bodies[snake]
    states = p.getLinkStates(body, list(range(model.N_LINKS - 1)),
                             computeForwardKinematics=True, physicsClientId=c)
    t0 = kr.link0_transform(world, snake)
    out = [(t0 @ np.append(model.link_com(0), 1.0))[:3]]
    for i, s in enumerate(states, start=1):
        r = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        out.append(np.asarray(s[4]) + r @ model.link_com(i))
    return np.array(out)


def chassis(world: World, snake: str = SNAKE) -> np.ndarray:
    """Ground truth (x, y, yaw) of the snake's virtual chassis (module doc)."""
    return odo.chassis_of_points(link_centres(world, snake))


@dataclass
class SnakeRun:
    times: list = field(default_factory=list)
    poses: list = field(default_factory=list)  # (x, y, yaw) ground truth, yaw unwrapped
    q: list = field(default_factory=list)  # measured joint angles
    tilts: list = field(default_factory=list)  # rad, link_3's roll/pitch (rolling turns it)

    @property
    def max_tilt(self) -> float:
        return max(self.tilts, default=0.0)

    def pose(self, t: float) -> np.ndarray:
        """Ground-truth chassis pose at the observation nearest time t."""
        i = int(np.argmin(np.abs(np.asarray(self.times) - t)))
        return np.asarray(self.poses[i])


def run(world: World, motion, duration: float, t0: float = 0.0, control_rate: float = 100.0,
        observe_every: float = 0.1, snake: str = SNAKE,
        on_tick: Callable[[float, np.ndarray], None] | None = None) -> SnakeRun:
    """Play ``motion`` (``state(t)`` or a function t -> q) from motion time ``t0`` for
    ``duration`` s; observations at t0, every ``observe_every`` s and at the end.
    ``on_tick(t, q_measured)`` is called every control tick (odometry under test)."""
    state = motion.state if hasattr(motion, "state") else (lambda t: (motion(t), None))
    per_tick = max(1, int(round(world.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * world.physics_rate)))
    n = int(round(duration * world.physics_rate))
    res = SnakeRun()
    last_yaw = None
    for k in range(n + 1):
        t = t0 + k / world.physics_rate
        if k % per_tick == 0:
            kr.command(world, snake, state(t)[0])
            if on_tick is not None:
                on_tick(t, world.joint_positions(snake))
        if k % obs_every == 0 or k == n:
            pose = chassis(world, snake)
            if last_yaw is not None:  # unwrap
                pose[2] = last_yaw + (pose[2] - last_yaw + math.pi) % (2 * math.pi) - math.pi
            last_yaw = pose[2]
            res.times.append(t)
            res.poses.append(pose)
            res.q.append(world.joint_positions(snake))
            r = kr.link_transform(world, snake, model.CENTRE_LINK)
            res.tilts.append(math.acos(min(1.0, abs(float(r[2, 2])))))
        if k < n:
            world.step()
    return res


relative = odo.relative  # pose b in the frame of pose a: (dx, dy, dyaw)

@dataclass
class PerCycle:
    per_cycle: np.ndarray  # mean (dx, dy, dyaw) of one cycle in the chassis frame at its start
    spread: np.ndarray  # the standard deviation of the cycles' (dx, dy, dyaw)
    max_tilt: float  # rad, link_3's largest roll/pitch while measuring
    run: SnakeRun


def measure_per_cycle(client: int, params, speed: float, cycles: int = 3, settle: int = 1,
                      **world_kwargs) -> PerCycle:
    """Lay one snake straight, start ``params`` at ``speed`` with a DriveMotion (its blend
    from the straight pose), let it settle ``settle`` cycles, then measure ``cycles``
    cycles: each cycle's chassis motion in the chassis frame at the cycle's start, taken
    at the same gait phase (ground truth)."""
    from requbis_ros.core.steering import DriveMotion

    w = make_world(client, **world_kwargs)
    w.step(24)
    mot = DriveMotion(params, speed, 0.0, w.joint_positions(SNAKE))
    period = params.period() / speed
    t_meas = mot.t_start + settle * period
    r = run(w, mot, t_meas + cycles * period, observe_every=period / 24)
    marks = [r.pose(t_meas + k * period) for k in range(cycles + 1)]
    d = np.array([relative(a, b) for a, b in zip(marks, marks[1:])])
    start = int(np.searchsorted(r.times, t_meas))
    return PerCycle(d.mean(axis=0), d.std(axis=0), float(max(r.tilts[start:])), r)


@dataclass
class Course:
    times: list = field(default_factory=list)
    truth: list = field(default_factory=list)  # ground-truth chassis (x, y, yaw), unwrapped
    odom: list = field(default_factory=list)  # the snake's odometry, started at the truth
    plans: list = field(default_factory=list)  # (t, twist, SnakePlan)
    tilts: list = field(default_factory=list)

    def final_error(self) -> tuple[float, float]:
        """(position m, yaw rad) error of the odometry at the end (both from the same start)."""
        t1, o1 = np.asarray(self.truth[-1]), np.asarray(self.odom[-1])
        return float(np.hypot(*(t1[:2] - o1[:2]))), float(odo.wrap(t1[2] - o1[2]))

    def distance(self) -> float:
        xy = np.asarray(self.truth)[:, :2]
        return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))

    def between(self, t0: float, t1: float) -> np.ndarray:
        """Ground truth motion (dx, dy, dyaw) from t0 to t1 in the chassis frame at t0."""
        i = int(np.argmin(np.abs(np.asarray(self.times) - t0)))
        j = int(np.argmin(np.abs(np.asarray(self.times) - t1)))
        a, b = np.asarray(self.truth[i]), np.asarray(self.truth[j])
        d = relative(a, b)
        d[2] = b[2] - a[2]  # unwrapped
        return d


def drive_course(client: int, drive, script, control_rate: float = 100.0,
                 observe_every: float = 0.1, snake: str = SNAKE, world=None,
                 **world_kwargs) -> Course:
    """Drive one snake through ``script`` = [(seconds, Twist), ...] with a
    :class:`requbis_ros.core.drive.SnakeDriver` (the planner, the motion, the odometry),
    in a DIRECT world (one snake lying straight at the origin, or ``world``); ground truth
    of the virtual chassis beside the odometry every ``observe_every`` s."""
    from requbis_ros.core.drive import SnakeDriver

    w = make_world(client, **world_kwargs) if world is None else world
    w.step(24)
    out = Course()
    start = chassis(w, snake)
    driver = SnakeDriver(drive, start)
    per_tick = max(1, int(round(w.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * w.physics_rate)))
    starts, k = {}, 0
    for seconds, twist in script:  # the physics step at which each command is sent
        starts.setdefault(k, []).append(twist)
        k += int(round(seconds * w.physics_rate))
    last_yaw = start[2]
    for k in range(k + 1):
        t = k / w.physics_rate
        for twist in starts.get(k, ()):
            out.plans.append((t, twist, driver.command(twist, t, q0=w.joint_positions(snake))))
        if k % per_tick == 0 and driver.motion is not None:
            kr.command(w, snake, driver.state(t)[0])
        if k % obs_every == 0:
            pose = chassis(w, snake)
            pose[2] = last_yaw + odo.wrap(pose[2] - last_yaw)
            last_yaw = pose[2]
            out.times.append(t)
            out.truth.append(pose)
            out.odom.append(driver.odometry(t))
            r = kr.link_transform(w, snake, model.CENTRE_LINK)
            out.tilts.append(math.acos(min(1.0, abs(float(r[2, 2])))))
        w.step()
    return out
