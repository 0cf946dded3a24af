"""Play a checked keyframe sequence on a :class:`requbis_sim.sim_node.World` body (no ROS).

The runner steps the world itself: every control tick (default 100 Hz, as the driver) it
sets the servos' position targets from the sequence, with the servos' real limits
(POSITION_CONTROL, force = stall torque, maxVelocity = no-load speed, as the drivers set
them), and records ground truth: link_0's pose, the joint angles, which links touch the
ground (``p.getContactPoints`` against the plane). This is what the tests and the tuning
of ``config/keyframes/*.yaml`` use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from requbis_ros.core import keyframes as kf
from requbis_ros.core import model

FEET = (kf.FOOT_A, kf.FOOT_B)


@dataclass
class Observation:
    t: float  # s since the run started
    q: np.ndarray  # measured joint angles, rad
    base: np.ndarray  # 4x4 world transform of link_0's URDF frame
    contacts: frozenset  # URDF link indices (0..7) touching the ground
    tilt_a: float  # rad, foot A's face against the ground (0 = flat, either face down)
    tilt_b: float  # rad, the same for foot B
    com: np.ndarray  # world CoM (model, from measured q and base)
    tilt: float | None = None  # rad, link_0's roll/pitch off the model's pose for the stance
    stance: str | None = None


@dataclass
class RunResult:
    observations: list = field(default_factory=list)
    duration: float = 0.0  # s of sim time played (sequence + settle)
    fell: bool = False
    fall_reason: str = ""
    fall_time: float | None = None

    @property
    def final(self) -> Observation:
        return self.observations[-1]


def link0_transform(world, snake: str) -> np.ndarray:
    """World transform of link_0's URDF frame (PyBullet reports the inertial frame)."""
    c, body = world.client_id, world.bodies[snake]
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
    lpos, lorn = p.getDynamicsInfo(body, -1, physicsClientId=c)[3:5]
    ipos, iorn = p.invertTransform(lpos, lorn)
    upos, uorn = p.multiplyTransforms(pos, orn, ipos, iorn)
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion(uorn)).reshape(3, 3)
    t[:3, 3] = upos
    return t


def link_transform(world, snake: str, link: int) -> np.ndarray:
    if link == 0:
        return link0_transform(world, snake)
    s = p.getLinkState(world.bodies[snake], link - 1, computeForwardKinematics=True,
                       physicsClientId=world.client_id)
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
    t[:3, 3] = s[4]
    return t


def _face_tilt(t: np.ndarray) -> float:
    return math.acos(min(1.0, abs(float(t[2, 2]))))


def ground_contacts(world, snake: str) -> frozenset:
    pts = p.getContactPoints(bodyA=world.bodies[snake], bodyB=world.plane,
                             physicsClientId=world.client_id)
    return frozenset(int(c[3]) + 1 for c in pts)


def observe(world, snake: str, t: float) -> Observation:
    q = world.joint_positions(snake)
    base = link0_transform(world, snake)
    return Observation(t, q, base, ground_contacts(world, snake), _face_tilt(base),
                       _face_tilt(link_transform(world, snake, model.N_LINKS - 1)),
                       model.centre_of_mass(q, base))


def command(world, snake: str, q) -> None:
    effort, speed = model.effort_limits(), model.velocity_limits()
    body, c = world.bodies[snake], world.client_id
    for j in range(model.N_JOINTS):
        p.setJointMotorControl2(body, j, p.POSITION_CONTROL, targetPosition=float(q[j]),
                                force=float(effort[j]), maxVelocity=float(speed[j]),
                                physicsClientId=c)


def place(world, snake: str, q, stance: str = "lying",
          xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0), lift: float = 0.001) -> None:
    """Reset a snake to joint angles q resting in ``stance`` (model base pose), servos
    holding q. ``lift`` raises it a little so that it settles onto the ground."""
    c, body = world.client_id, world.bodies[snake]
    pose = kf.base_for_stance(q, stance, xy_yaw)
    t = pose.base.copy()
    t[2, 3] += lift
    lpos, lorn = p.getDynamicsInfo(body, -1, physicsClientId=c)[3:5]
    orn = _quat(t[:3, :3])
    pos, orn = p.multiplyTransforms(t[:3, 3].tolist(), orn, lpos, lorn)
    p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)
    p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
    for j in range(model.N_JOINTS):
        p.resetJointState(body, j, float(q[j]), 0.0, physicsClientId=c)
    command(world, snake, q)


def _quat(r: np.ndarray) -> list[float]:
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    if w > 1e-6:
        return [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                (r[1, 0] - r[0, 1]) / (4 * w), w]
    # 180 deg rotation: axis from the largest diagonal element
    i = int(np.argmax(np.diag(r)))
    axis = np.zeros(3)
    axis[i] = math.sqrt(max(0.0, (r[i, i] + 1.0) / 2.0))
    for k in range(3):
        if k != i:
            axis[k] = r[i, k] / (2.0 * axis[i])
    return [axis[0], axis[1], axis[2], 0.0]


def model_tilt(obs: Observation, stances) -> float | None:
    """Angle (rad) between link_0's measured z axis and the z axis the model gives it for
    the measured joint angles resting in one of ``stances`` (the base's roll/pitch
    error), or None when the model has no standing pose for them."""
    return kf.stance_tilt(obs.q, stances, 0, obs.base[:3, :3])


def fall_check(obs: Observation, standing: bool, max_tilt: float = math.radians(45.0)) -> str:
    """Why this observation is a fall ('' if it is not): while standing, a link other than
    a foot on the ground, or the base's roll/pitch off the model's stance past 45 deg."""
    if standing:
        others = sorted(obs.contacts - set(FEET))
        if others:
            return f"links {others} touch the ground"
        if obs.tilt is not None and obs.tilt > max_tilt:
            return f"base roll/pitch {math.degrees(obs.tilt):.0f} deg off the stance"
    return ""


def run_sequence(world, snake: str, seq: kf.KeyframeSequence, start=None, settle: float = 1.0,
                 control_rate: float = 100.0, observe_every: float = 0.05,
                 check: bool = True, stop_on_fall: bool = False,
                 start_stance: str | None = "lying", **check_kwargs) -> RunResult:
    """Play ``seq`` on ``snake`` from its present pose (or ``start``), then hold the last
    keyframe for ``settle`` s; return the ground-truth observations.

    ``check``: run :func:`keyframes.check_sequence` first (raises KeyframeCheckError).
    A fall is recorded (``fell``) when a standing keyframe's stance sees another link on
    the ground or a foot tilt past 45 deg.
    """
    q_start = world.joint_positions(snake) if start is None else np.asarray(start, float)
    key = snake if snake in seq.snakes else kf.DEFAULT_SNAKE
    if check:
        kf.check_sequence(seq, start=q_start, snake=key, start_stance=start_stance,
                          **check_kwargs)
    stances = seq.stances()
    res = RunResult()
    steps_per_tick = max(1, int(round(world.physics_rate / control_rate)))
    obs_every = max(1, int(round(observe_every * world.physics_rate)))
    total = seq.duration + settle
    n = int(math.ceil(total * world.physics_rate))
    for k in range(n + 1):
        t = k / world.physics_rate
        if k % steps_per_tick == 0:
            command(world, snake, seq.sample(min(t, seq.duration), q_start, key))
        if k % obs_every == 0 or k == n:
            obs = observe(world, snake, t)
            tt = min(t, seq.duration)
            i, s = seq.locate(tt)
            before = start_stance if i == 0 else stances[i - 1]
            nominal = seq.stance_at(tt, start_stance)
            cands = (nominal,) if s >= 1.0 or before == stances[i] else (before, stances[i])
            obs.stance = nominal
            standing = all(c in kf.STANDING for c in cands)
            if standing:
                obs.tilt = model_tilt(obs, cands)
            res.observations.append(obs)
            why = fall_check(obs, standing)
            if why and not res.fell:
                res.fell, res.fall_reason, res.fall_time = True, why, t
                if stop_on_fall:
                    break
        if k < n:
            world.step()
    res.duration = total
    return res
