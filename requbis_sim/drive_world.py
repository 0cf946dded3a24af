"""The legged drive in DIRECT PyBullet worlds (no ROS), judged by ground truth.

:func:`quadruped_ready` joins two snakes and stands them up as the quadruped
(``snakes_to_quadruped.yaml``, :mod:`requbis_sim.quadruped_runner`); :func:`play_quad`
plays stride sequences of the steerable creep (:mod:`requbis_ros.core.quad_turn`) at a
speed factor, the servos at their real limits, feeding the leg odometry
(:class:`requbis_ros.core.odometry.QuadOdometry`) the measured joint angles and the planned
stances at every 100 Hz control tick, and records the ground truth of the base frame (the
middle of the hips) beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import odometry as odo
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim import quadruped_runner as qr


def quadruped_ready(client: int, **world_kwargs):
    """Two snakes joined and standing in the creep's home pose; raises RuntimeError with
    the reason when the join or the stand-up fails."""
    w = qr.make_world(client, **world_kwargs)
    w.step(60)
    qr.join(w)
    r = qr.run_sequence(w, kf.load_sequence("snakes_to_quadruped"), settle=1.0)
    e = r.final
    if r.fell or e.feet() != tuple(sorted(qd.LEGS)) or e.non_feet():
        raise RuntimeError(f"the quadruped did not stand: {r.fall_reason or e.feet()}")
    return w


def quad_base(world) -> np.ndarray:
    """Ground truth (x, y, yaw) of the quadruped's base (the middle of the hips)."""
    body = qr.body_transform(world)
    c = (body @ np.array([qd.m.NORMAL_LINK, qd.m.LINK_WIDTH / 2, 0.0, 1.0]))[:2]
    return np.array([c[0], c[1], math.atan2(body[1, 0], body[0, 0])])


@dataclass
class QuadDriveRun:
    times: list = field(default_factory=list)
    truth: list = field(default_factory=list)  # (x, y, yaw), yaw unwrapped
    odom: list = field(default_factory=list)
    fell: bool = False
    fall_reason: str = ""

    def final_error(self) -> tuple[float, float]:
        """(position error m, yaw error rad) of the odometry against ground truth, both
        relative to their own start."""
        t0, t1 = np.asarray(self.truth[0]), np.asarray(self.truth[-1])
        o0, o1 = np.asarray(self.odom[0]), np.asarray(self.odom[-1])
        dt, do = odo.relative(t0, t1), odo.relative(o0, o1)
        return float(np.hypot(*(dt[:2] - do[:2]))), float(odo.wrap(dt[2] - do[2]))

    def distance(self) -> float:
        """Ground-truth path length of the base (m), every observation."""
        xy = np.asarray(self.truth)[:, :2]
        return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))


def play_quad(world, sequences, speed: float = 1.0, control_rate: float = 100.0,
              observe_every: float = 0.25, run: QuadDriveRun | None = None,
              odometry: odo.QuadOdometry | None = None) -> QuadDriveRun:
    """Play each (two-snake) sequence from the home pose at ``speed``; odometry and
    ground truth as in the module doc. Stops at a fall (body tilt past 45 deg, or a
    link other than a foot on the ground while four or three feet stand)."""
    run = QuadDriveRun() if run is None else run
    odometry = odo.QuadOdometry(quad_base(world)) if odometry is None else odometry
    per_tick = max(1, int(round(world.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * world.physics_rate)))
    if not run.times:
        run.times.append(0.0)
        run.truth.append(quad_base(world))
        run.odom.append(odometry.pose.copy())
    t_off = run.times[-1]
    home = creep.home_pose()
    for seq in sequences:
        n = int(math.ceil(seq.duration / speed * world.physics_rate))
        for k in range(n + 1):
            t = min(k / world.physics_rate * speed, seq.duration)
            if k % per_tick == 0:
                for s in qd.SNAKES:
                    kr.command(world, s, seq.sample(t, home[s], s))
                q = {s: world.joint_positions(s) for s in qd.SNAKES}
                odometry.update(q, odo.quad_planted(*odo.seq_stance(seq, t, "four_feet")))
            if k % obs_every == 0 or k == n:
                obs = qr.observe(world, t)
                why = qr.fall_check(obs, True)
                pose = quad_base(world)
                last = run.truth[-1][2]
                pose[2] = last + odo.wrap(pose[2] - last)
                run.times.append(t_off + k / world.physics_rate)
                run.truth.append(pose)
                run.odom.append(odometry.pose.copy())
                if why:
                    run.fell, run.fall_reason = True, why
                    return run
            if k < n:
                world.step()
        t_off = run.times[-1]
    return run


# --- the biped ----------------------------------------------------------------------------

BIPED = "snake_a"


def biped_stance(before: str | None, after: str | None) -> str:
    """The stance while moving from ``before`` to ``after``: a single support at either
    end holds from the start of the lift to the end of the landing."""
    for s in (before, after):
        if s in ("foot_a", "foot_b"):
            return s
    return "both_feet"


def biped_ready(client: int, lateral_friction=0.5, mass_scale=None):
    """One snake risen as a biped (snake_to_biped.yaml) and taken into the walk cycle's
    centre pose (the sidestep's step 0); raises RuntimeError when it falls."""
    from requbis_ros.core import biped as bp
    from requbis_sim import snake_runner as sr

    w = sr.make_world(client, lateral_friction=lateral_friction, mass_scale=mass_scale,
                      snake=BIPED)
    kr.place(w, BIPED, np.zeros(qd.m.N_JOINTS), "lying")
    w.step(60)
    r = kr.run_sequence(w, BIPED, kf.load_sequence("snake_to_biped"), settle=0.5)
    if r.fell:
        raise RuntimeError(f"the biped fell rising: {r.fall_reason}")
    seq, _ = bp.walk_sequence(bp.WalkParams(steps=1))
    r = kr.run_sequence(w, BIPED, seq, settle=0.3, check=False, start_stance="both_feet")
    if r.fell:
        raise RuntimeError(f"the biped fell on its first step: {r.fall_reason}")
    return w


def biped_base(world) -> np.ndarray:
    """Ground truth (x, y, yaw) of the biped's base (odometry.biped_base of the feet)."""
    out = []
    for link in (0, qd.m.N_LINKS - 1):
        t = kr.link_transform(world, BIPED, link)
        # the planar pose of the foot's link frame: its x axis's heading from above
        out.append(np.array([t[0, 3], t[1, 3], math.atan2(t[1, 0], t[0, 0])]))
    return odo.biped_base(*out)


@dataclass
class BipedDriveRun(QuadDriveRun):
    pass


def play_biped(world, sequences, start, speed: float = 1.0, control_rate: float = 100.0,
               observe_every: float = 0.1, run: BipedDriveRun | None = None,
               odometry: odo.BipedOdometry | None = None, slips=None) -> BipedDriveRun:
    """Play each single-snake sequence from ``start`` (the pose it starts from) at
    ``speed``, the biped's odometry fed the measured joint angles, the planned stance and
    the sequence's :class:`~requbis_ros.core.odometry.BipedSlip` (``slips``: one per
    sequence, or None: no correction) every control tick; ground truth of the base beside
    it. Stops at a fall (a link other than a foot on the ground, or the base's roll/pitch
    past 45 deg off the model's)."""
    run = BipedDriveRun() if run is None else run
    if odometry is None:
        odometry = odo.BipedOdometry(world.joint_positions(BIPED), biped_base(world))
    per_tick = max(1, int(round(world.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * world.physics_rate)))
    if not run.times:
        run.times.append(0.0)
        run.truth.append(biped_base(world))
        run.odom.append(odometry.pose.copy())
    t_off = run.times[-1]
    sequences = list(sequences)
    slips = [None] * len(sequences) if slips is None else list(slips)
    if len(slips) != len(sequences):
        raise ValueError(f"{len(slips)} slips for {len(sequences)} sequences")
    for seq, slip in zip(sequences, slips):
        n = int(math.ceil(seq.duration / speed * world.physics_rate))
        t_last = 0.0  # gait time of the odometry's last update (for the slip's drift)
        for k in range(n + 1):
            t = min(k / world.physics_rate * speed, seq.duration)
            stance = biped_stance(*odo.seq_stance(seq, t, "both_feet"))
            if k % per_tick == 0:
                kr.command(world, BIPED, seq.sample(t, start, kf.DEFAULT_SNAKE))
                odometry.update(world.joint_positions(BIPED), stance, slip, t - t_last)
                t_last = t
            if k % obs_every == 0 or k == n:
                obs = kr.observe(world, BIPED, t)
                obs.tilt = kr.model_tilt(obs, (stance,))
                why = kr.fall_check(obs, True)
                pose = biped_base(world)
                last = run.truth[-1][2]
                pose[2] = last + odo.wrap(pose[2] - last)
                run.times.append(t_off + k / world.physics_rate)
                run.truth.append(pose)
                run.odom.append(odometry.pose.copy())
                if why:
                    run.fell, run.fall_reason = True, why
                    return run
            if k < n:
                world.step()
        t_off = run.times[-1]
        start = seq.keyframes[-1].q(kf.DEFAULT_SNAKE)
    return run


def foot_friction_torque(client: int, lateral_friction: float = 0.5, ramp: float = 0.4,
                         seconds: float = 4.0, slip_deg: float = 1.0) -> tuple[float, float]:
    """The torque about the vertical at which the biped's foot A, carrying the whole
    robot (the turn cycle's pose with foot B up), pivots on the floor: a torque about the
    world z axis on foot A growing at ``ramp`` N m/s; returns (torque N m when foot A has
    turned ``slip_deg``, the normal force N). The world's friction is Coulomb's at the
    foot's contact points (PyBullet's lateral friction; no spinning friction is set)."""
    import pybullet as p

    from requbis_ros.core import biped_turn as bt

    w = biped_ready(client, lateral_friction=lateral_friction)
    c0, seq, labels, _ = bt.turn_cycle(bt.TurnParams(), check=False)
    i = labels.index("foot B up")
    kr.run_sequence(w, BIPED, seq.__class__(seq.name, seq.keyframes[:i + 1],
                                            seq.interpolation), start=c0, settle=0.5,
                    check=False, start_stance="both_feet")
    body = w.bodies[BIPED]
    yaw0 = math.atan2(*kr.link_transform(w, BIPED, 0)[[1, 0], 0])
    weight = float(sum(qd.m.link_masses())) * 9.81
    n = int(seconds * w.physics_rate)
    for k in range(n):
        tau = ramp * k / w.physics_rate
        p.applyExternalTorque(body, -1, [0.0, 0.0, tau], p.WORLD_FRAME,
                              physicsClientId=client)
        w.step()
        yaw = math.atan2(*kr.link_transform(w, BIPED, 0)[[1, 0], 0])
        if abs(math.degrees(odo.wrap(yaw - yaw0))) > slip_deg:
            return tau, weight
    return math.inf, weight
