"""Join two snakes, play two-snake keyframe sequences on them and judge by ground truth
(no ROS), on a :class:`requbis_sim.sim_node.World` with both snakes.

The snakes are spawned lying side by side in the joined pose of
:mod:`requbis_ros.core.quadruped` (snake_b parallel at +y of snake_a, centre links' faces
touching). :func:`join` stands in for the attachment mechanism: once the centre links are
aligned (< 5 mm, the paper's figure) it adds a PyBullet fixed constraint between them.
The servos run at their real limits (POSITION_CONTROL, force = stall torque, maxVelocity =
no-load speed) through :func:`requbis_sim.keyframe_runner.command`, at 100 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from requbis_ros.core import keyframes as kf
from requbis_ros.core import model
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim.sim_node import Spawn, World

A, B = qd.SNAKE_A, qd.SNAKE_B
ALIGN_LIMIT = 0.005  # m, the paper's alignment before the rack engages
PB_CENTRE = model.CENTRE_LINK - 1  # PyBullet link index of link_3


def make_world(client: int, x: float = 0.0, y: float = 0.0, gap: float = 0.0,
               lateral_friction=0.5, mass_scale=None, **kwargs) -> World:
    """A world with both snakes lying straight in the joined pose (snake_b ``gap`` m
    further out than face to face). ``mass_scale``: {snake: 8 factors} on the links'
    masses (and inertias), for robustness runs."""
    z = model.LINK_HEIGHT / 2.0
    spawn = {A: Spawn(x, y, z), B: Spawn(x, y + model.LINK_WIDTH + gap, z)}
    w = World.create(client, snakes=[A, B], spawn=spawn, lateral_friction=lateral_friction,
                     **kwargs)
    if mass_scale:
        for s, scales in mass_scale.items():
            for i, k in enumerate(scales):
                info = p.getDynamicsInfo(w.bodies[s], i - 1, physicsClientId=client)
                p.changeDynamics(w.bodies[s], i - 1, mass=info[0] * float(k),
                                 localInertiaDiagonal=[v * float(k) for v in info[2]],
                                 physicsClientId=client)
    return w


def body_transform(world: World) -> np.ndarray:
    """Ground truth: snake_a's link_3 world transform (the quadruped's body frame)."""
    return kr.link_transform(world, A, model.CENTRE_LINK)


def alignment_error(world: World) -> float:
    """Distance (m) of snake_b's link_3 frame from where the joined pose puts it."""
    want = body_transform(world) @ qd.B_IN_A
    got = kr.link_transform(world, B, model.CENTRE_LINK)
    return float(np.linalg.norm(got[:3, 3] - want[:3, 3]))


def join(world: World) -> int:
    """Fix snake_b's link_3 to snake_a's at the joined pose; returns the constraint id.

    Refuses (ValueError, nothing changed) if they are more than 5 mm out of alignment.
    The centre bodies (links 3 and 4 of both) stop colliding with each other: joined,
    their faces stay pressed together (the magnets), which the constraint now holds.
    """
    err = alignment_error(world)
    if err > ALIGN_LIMIT:
        raise ValueError(f"centre links {err * 1000:.1f} mm out of alignment "
                         f"(> {ALIGN_LIMIT * 1000:.0f} mm): not joining")
    c = world.client_id
    ba, bb = world.bodies[A], world.bodies[B]
    com = model.link_com(model.CENTRE_LINK)  # PyBullet frames sit on the link's CoM
    parent = (qd.B_IN_A[:3, 3] - com).tolist()
    cid = p.createConstraint(ba, PB_CENTRE, bb, PB_CENTRE, p.JOINT_FIXED, [0, 0, 0],
                             parentFramePosition=parent, childFramePosition=(-com).tolist(),
                             physicsClientId=c)
    p.changeConstraint(cid, maxForce=500.0, physicsClientId=c)
    for i in (model.CENTRE_LINK, model.CENTRE_LINK + 1):
        for j in (model.CENTRE_LINK, model.CENTRE_LINK + 1):
            p.setCollisionFilterPair(ba, bb, i - 1, j - 1, 0, physicsClientId=c)
    return cid


def split(world: World, cid: int) -> None:
    """Remove the join (the rack retracts); the centre bodies collide again."""
    c = world.client_id
    p.removeConstraint(cid, physicsClientId=c)
    ba, bb = world.bodies[A], world.bodies[B]
    for i in (model.CENTRE_LINK, model.CENTRE_LINK + 1):
        for j in (model.CENTRE_LINK, model.CENTRE_LINK + 1):
            p.setCollisionFilterPair(ba, bb, i - 1, j - 1, 1, physicsClientId=c)


@dataclass
class QuadObservation:
    t: float
    q: dict  # snake -> measured joint angles
    body: np.ndarray  # ground truth body frame (snake_a link_3)
    contacts: dict  # snake -> frozenset of URDF links touching the ground
    tilt: float  # rad, the body's z axis off the vertical (roll/pitch)
    stance: str | None = None
    margin: float | None = None  # model margin from the measured pose (standing only)

    def feet(self) -> tuple[str, ...]:
        return tuple(sorted(qd.FOOT_OF[(s, i)] for s in qd.SNAKES for i in self.contacts[s]
                            if (s, i) in qd.FOOT_OF))

    def non_feet(self) -> list[tuple[str, int]]:
        return [(s, i) for s in qd.SNAKES for i in sorted(self.contacts[s])
                if (s, i) not in qd.FOOT_OF]

    def centre(self) -> np.ndarray:
        """World position of the middle of the four hips (ground truth)."""
        return (self.body @ np.array([model.NORMAL_LINK, model.LINK_WIDTH / 2, 0, 1.0]))[:3]


@dataclass
class QuadRun:
    observations: list = field(default_factory=list)
    duration: float = 0.0
    fell: bool = False
    fall_reason: str = ""
    fall_time: float | None = None
    check: qd.QuadCheckReport | None = None

    @property
    def final(self) -> QuadObservation:
        return self.observations[-1]


def observe(world: World, t: float) -> QuadObservation:
    body = body_transform(world)
    return QuadObservation(t, {s: world.joint_positions(s) for s in qd.SNAKES}, body,
                           {s: kr.ground_contacts(world, s) for s in qd.SNAKES},
                           math.acos(min(1.0, abs(float(body[2, 2])))))


def fall_check(obs: QuadObservation, standing: bool, max_tilt: float = math.radians(45)) -> str:
    if obs.tilt > max_tilt:
        return f"body roll/pitch {math.degrees(obs.tilt):.0f} deg"
    if standing and obs.non_feet():
        return f"links {obs.non_feet()} touch the ground"
    return ""


def run_sequence(world: World, seq: kf.KeyframeSequence, start=None, settle: float = 0.5,
                 control_rate: float = 100.0, observe_every: float = 0.05,
                 check: bool = True, start_stance: str | None = "lying",
                 stop_on_fall: bool = True, margins: bool = False,
                 max_tilt: float = math.radians(45), **check_kwargs) -> QuadRun:
    """Play a two-snake sequence from the present pose (or ``start``: {snake: q}), hold
    the last keyframe ``settle`` s; ground truth observations every ``observe_every`` s.
    ``check``: :func:`quadruped.check_sequence` first (raises, nothing moves).
    A fall: the body's roll/pitch past ``max_tilt`` (45 deg; the joined bipeds stand with
    their body pitched 40 deg), or, while the stance is standing, any link but a foot on
    the ground. ``margins``: also evaluate the model margin of the measured pose at each
    standing observation (slower)."""
    q0 = {s: world.joint_positions(s) for s in qd.SNAKES} if start is None else \
        {s: np.asarray(start[s], float) for s in qd.SNAKES}
    res = QuadRun()
    if check:
        res.check = qd.check_sequence(seq, start=q0, start_stance=start_stance, **check_kwargs)
    stances = seq.stances()
    per_tick = max(1, int(round(world.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * world.physics_rate)))
    total = seq.duration + settle
    n = int(math.ceil(total * world.physics_rate))
    for k in range(n + 1):
        t = k / world.physics_rate
        tt = min(t, seq.duration)
        if k % per_tick == 0:
            for s in qd.SNAKES:
                kr.command(world, s, seq.sample(tt, q0[s], s))
        if k % obs_every == 0 or k == n:
            obs = observe(world, t)
            i, ph = seq.locate(tt)
            before = start_stance if i == 0 else stances[i - 1]
            obs.stance = stances[i] if ph >= 1.0 else before
            # standing: holding a standing keyframe, or moving between two standing ones
            # (on the way down to lying or up from it the body may touch the ground)
            standing = (stances[i] in qd.STANDING if ph >= 1.0 else
                        before in qd.STANDING and stances[i] in qd.STANDING)
            if margins and standing:
                obs.margin = qd.quadruped_stability(obs.q[A], obs.q[B], obs.body).margin
            res.observations.append(obs)
            why = fall_check(obs, standing, max_tilt)
            if why and not res.fell:
                res.fell, res.fall_reason, res.fall_time = True, why, t
                if stop_on_fall:
                    break
        if k < n:
            world.step()
    res.duration = total
    return res
