"""Join two snakes, play two-snake keyframe sequences on them and judge by ground truth
(no ROS), on a :class:`requbis_sim.sim_node.World` with both snakes.

The snakes are spawned lying side by side in the joined pose of
:mod:`requbis_ros.core.quadruped` (snake_b parallel at +y of snake_a, centre links' faces
touching, plus the simulated mechanism's 2 mm face gap). :func:`join` deploys snake_a's
rack and the world's attachment mechanism (requbis_sim.attachment_sim) makes the joint,
as it does for the drivers' ``set_attachment``.
The servos run at their real limits (POSITION_CONTROL, force = stall torque, maxVelocity =
no-load speed) through :func:`requbis_sim.keyframe_runner.command`, at 100 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from requbis_ros.core import keyframes as kf
from requbis_ros.core import model
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim.world import Spawn, World, attached_spawns

A, B = qd.SNAKE_A, qd.SNAKE_B
PB_CENTRE = model.CENTRE_LINK - 1  # PyBullet link index of link_3


def make_world(client: int, x: float = 0.0, y: float = 0.0, gap: float = 0.0005,
               lateral_friction=0.5, mass_scale=None, **kwargs) -> World:
    """A world with both snakes lying straight side by side in the attached pose of the
    simulated mechanism (sim_node.attached_spawns: snake_b ``gap`` m further out than
    the mechanism's face gap). ``mass_scale``: {snake: 8 factors} on the links' masses
    (and inertias), for robustness runs (:func:`requbis_sim.world.random_variation`)."""
    z = model.LINK_HEIGHT / 2.0
    spawn = attached_spawns(A, B, at=Spawn(x, y, z), gap=gap)
    w = World.create(client, snakes=[A, B], spawn=spawn, lateral_friction=lateral_friction,
                     **kwargs)
    for s, scales in (mass_scale or {}).items():
        w.scale_masses(s, scales)
    return w


def body_transform(world: World) -> np.ndarray:
    """Ground truth: snake_a's link_3 world transform (the quadruped's body frame)."""
    return kr.link_transform(world, A, model.CENTRE_LINK)


def alignment_error(world: World) -> float:
    """Distance (m) of snake_b's centre module from where snake_a's rack joins it."""
    return world.attachment_state(A, B).alignments[0].position_error


def join(world: World, timeout: float = 2.0) -> int:
    """Deploy snake_a's rack (the simulated mechanism: requbis_sim.attachment_sim) and step
    until the world has made the joint; returns its constraint id. Raises ValueError
    (the rack retracted again) when the joint does not form within ``timeout`` sim s,
    e.g. when the centre modules are more than 5 mm / 3 deg out of alignment."""
    world.set_rack(A, True)
    for _ in range(int(timeout * world.physics_rate)):
        world.step()
        st = world.attachment_state(A, B)
        if st.joint is not None:
            return st.joint
    world.set_rack(A, False)
    world.step(int(0.5 * world.physics_rate))
    al = world.attachment_state(A, B).alignments[0]
    raise ValueError(f"no joint after {timeout:.1f} s: position error "
                     f"{al.position_error * 1000:.1f} mm, angle {math.degrees(al.angle):.1f} deg")


def split(world: World, timeout: float = 2.0) -> None:
    """Retract the rack and step until the joint is gone (ValueError if it stays)."""
    world.set_rack(A, False)
    for _ in range(int(timeout * world.physics_rate)):
        world.step()
        if world.attachment_state(A, B).joint is None:
            return
    raise ValueError(f"the joint is still there {timeout:.1f} s after the retract")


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
