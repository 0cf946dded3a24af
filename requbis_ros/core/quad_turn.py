"""A steerable creep for the quadruped (no ROS): one stride moves the body by a planar
(dx, dy, dyaw) in its own frame, every step checked on the model before it is taken.

The straight creep of :mod:`requbis_ros.core.quadruped` (:func:`~quadruped.creep_cycle`)
moves each foot by ``stride`` along x and the body after each pair of legs. Here the
stride is a planar rigid motion T = (dx, dy, dyaw) of the body (x forward, y left, yaw
counter-clockwise from above, REP 103): every foot swings from where it stands to where
the home pose puts it relative to the body at the end of the stride (T applied to its home
position), and the body moves by half of T (linearly in x, y and yaw) after each pair of
legs, the stance feet held where they are by inverse kinematics at ``body_steps``
intermediate keyframes, so nothing slips. With T = (stride, 0, 0) this is the straight
creep, keyframe for keyframe (a test checks it). So a stride turns the body in place (dx =
dy = 0), along an arc (dx and dyaw), sideways (dy), or any mix the legs reach.

Leg order: forward (dx >= 0) rr, fr, rl, fl as the straight creep; backward the mirror
image front/back (fr, rr, fl, rl); for each the left/right mirror (:func:`quadruped.mirrored`)
is the alternate stride. :func:`turn_cycle` tries the orders and keeps the one whose
smallest lift margin is largest; a stride that needs a joint past its limit, a foot out of
reach, or a lift with the CoM less than ``min_margin`` inside the other three feet raises
QuadrupedError with the reason. ``check`` runs :func:`quadruped.check_sequence` over the
whole stride (limits, speed, margins at every 50 ms sample, static torques): the gait node
runs it before a stride of a new shape is taken (about 7 s of CPU; a stride takes 18 s).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from . import creep
from . import keyframes as kf
from . import quadruped as qd

FORWARD_ORDER = ("rr", "fr", "rl", "fl")
BACKWARD_ORDER = ("fr", "rr", "fl", "rl")


def _along(motion, s: float) -> tuple[float, float, float]:
    """The body frame's pose a fraction s of the way through the base's motion (the base
    moving linearly in x, y and yaw)."""
    return body_motion(tuple(s * v for v in motion))


def _apply(pose, pt: np.ndarray) -> np.ndarray:
    """A body-frame point moved by the planar body pose (x, y, yaw)."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * pt[0] - s * pt[1], y + s * pt[0] + c * pt[1], pt[2]])


def _inverse(pose, pt: np.ndarray) -> np.ndarray:
    """A point of the stride-start frame in the body frame at ``pose``."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    d = np.array([pt[0] - x, pt[1] - y])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], pt[2]])


@dataclass
class TurnReport:
    motion: tuple  # (dx, dy, dyaw) of the stride (m, m, rad)
    order: tuple  # the legs' order used
    lift_margins: dict  # leg -> model margin (m) at its lift
    min_lift_margin: float
    duration: float  # s at speed 1
    check: qd.QuadCheckReport | None = None
    hip_sweep_deg: dict | None = None
    sways: int = 0  # body sways added before lifts


# The quadruped's base frame (REP 103 base_link) is the middle of the four hips, x along
# the body (the walking direction), y towards snake_b, level; its origin is there in the
# body frame (snake_a's link_3, whose origin is on the rear-right hip): a turn in place
# turns about it. quadruped_runner.QuadObservation.centre() is the same point.
BASE_IN_BODY = np.array([qd.m.NORMAL_LINK, qd.m.LINK_WIDTH / 2.0])


def body_motion(motion) -> tuple[float, float, float]:
    """The stride's motion (dx, dy, dyaw) of the base frame as the body frame's: the
    same rotation, the translation of the body's origin."""
    dx, dy, dyaw = motion
    c, s = math.cos(dyaw), math.sin(dyaw)
    bx, by = BASE_IN_BODY
    # body origin = base origin - BASE_IN_BODY; after the motion: T_base * (-BASE_IN_BODY)
    return (dx + bx - (c * bx - s * by), dy + by - (s * bx + c * by), dyaw)


SWAY_BELOW = 0.025  # m: a lift margin under this sways the body first
SWAY_MAX = 0.04  # m, the longest sway


def _incentre(pts: np.ndarray) -> np.ndarray:
    a, b, c = pts[:, :2]
    la, lb, lc = np.linalg.norm(b - c), np.linalg.norm(c - a), np.linalg.norm(a - b)
    return (la * a + lb * b + lc * c) / (la + lb + lc)


def _cycle(p: creep.CreepParams, motion, order, sway_below: float = SWAY_BELOW,
           sway_max: float = SWAY_MAX) -> tuple[kf.KeyframeSequence, TurnReport]:
    dx, dy, dyaw = body_motion(motion)
    home_feet = creep._foot_starts(p)  # body frame at the stride's start = its "world"
    world = {leg: f.copy() for leg, f in home_feet.items()}
    body = (0.0, 0.0, 0.0)
    q = qd.pose_from_feet(home_feet)
    home = {s: v.copy() for s, v in q.items()}
    frames: list = []
    margins: dict = {}
    sweeps: dict = {}
    sways = 0

    def targets(at=None, lifted: str | None = None, up: float = 0.0) -> dict:
        at = body if at is None else at
        out = {leg: _inverse(at, f) for leg, f in world.items()}
        if lifted:
            out[lifted] = out[lifted] + np.array([0.0, 0.0, up])
        return out

    def add(qn: dict, stance: str) -> None:
        nonlocal q
        dq = max(float(np.abs(qn[s] - q[s]).max()) for s in qd.SNAKES)
        dur = max(p.min_duration, dq / p.joint_speed * kf.PEAK_RATE[p.interpolation])
        frames.append(kf.Keyframe({s: qn[s].copy() for s in qd.SNAKES}, round(dur, 3), stance))
        q = qn

    def lift_margin(qq, leg) -> float:
        return qd.base_for_stance(qq[qd.SNAKE_A], qq[qd.SNAKE_B], f"lift_{leg}").stability.margin

    def sway(leg: str) -> None:
        """Move the body (four feet down, held) so that the CoM goes towards the middle of
        the other three feet, as far as the legs reach (at most sway_max)."""
        nonlocal body, sways
        com = qd.centre_of_mass(q[qd.SNAKE_A], q[qd.SNAKE_B])  # body frame
        com_w = _apply(body, com)[:2]
        tri = np.array([world[x] for x in qd.LEGS if x != leg])
        d = _incentre(tri) - com_w
        n = float(np.linalg.norm(d))
        if n > sway_max:
            d *= sway_max / n
        best = (lift_margin(q, leg), None, None)
        for k in (1.0, 0.75, 0.5, 0.25):
            at = (body[0] + k * d[0], body[1] + k * d[1], body[2])
            try:
                qn = qd.pose_from_feet(targets(at))
            except qd.QuadrupedError:
                continue
            mg = lift_margin(qn, leg)
            if mg > best[0] + 1e-4:
                best = (mg, at, qn)
                break
        if best[1] is not None:
            body = best[1]
            add(best[2], "four_feet")
            sways += 1

    end = (dx, dy, dyaw)
    groups = (order[:2], order[2:]) if p.body_moves == 2 else (tuple(order),)
    for g, group in enumerate(groups):
        for leg in group:
            stance = f"lift_{leg}"
            if lift_margin(q, leg) < sway_below:
                sway(leg)
            mg = lift_margin(q, leg)
            margins[leg] = mg
            if mg < p.min_margin:
                raise qd.QuadrupedError(
                    f"lifting leg {leg}: the CoM is {mg * 1000:.1f} mm inside the triangle of "
                    f"the other feet, need {p.min_margin * 1000:.1f} mm")
            lg = qd.LEGS[leg]
            hip0 = q[lg.snake][lg.hip]
            add(qd.pose_from_feet(targets(lifted=leg, up=p.clearance), q), stance)
            world[leg] = _apply(end, home_feet[leg])
            add(qd.pose_from_feet(targets(lifted=leg, up=p.clearance), q), stance)
            add(qd.pose_from_feet(targets(), q), "four_feet")
            sweeps[leg] = math.degrees(abs(q[lg.snake][lg.hip] - hip0))
        b0 = body
        b1 = _along(motion, (g + 1) / len(groups))
        for k in range(1, p.body_steps + 1):
            f = k / p.body_steps
            body = tuple(a + f * (b - a) for a, b in zip(b0, b1))
            add(qd.pose_from_feet(targets()), "four_feet")
    for s in qd.SNAKES:
        if np.abs(q[s] - home[s]).max() > 1e-6:  # pragma: no cover - by construction
            raise AssertionError("the stride does not end in the home pose")
    seq = kf.KeyframeSequence("turn_cycle", tuple(frames), p.interpolation, qd.SNAKES)
    rep = TurnReport(tuple(float(v) for v in motion), tuple(order), margins,
                     min(margins.values()), seq.duration, hip_sweep_deg=sweeps, sways=sways)
    return seq, rep


def orders_for(dx: float) -> tuple[tuple, tuple]:
    """The legs' orders to try for a stride moving the body by dx along x."""
    return (FORWARD_ORDER, BACKWARD_ORDER) if dx >= 0 else (BACKWARD_ORDER, FORWARD_ORDER)


def turn_cycle(motion, p: creep.CreepParams = creep.CreepParams(), check: bool = True,
               order=None) -> tuple[kf.KeyframeSequence, TurnReport]:
    """One stride moving the body by ``motion`` = (dx, dy, dyaw) (module doc), from
    :func:`quadruped.home_pose` back to it; ``order`` forces the legs' order, else the
    orders of :func:`orders_for` and their left/right mirrors are tried and the one with
    the largest smallest lift margin is kept. Raises QuadrupedError naming the reason
    when no order works."""
    motion = tuple(float(v) for v in motion)
    if not all(math.isfinite(v) for v in motion):
        raise qd.QuadrupedError(f"stride motion must be finite, got {motion}")
    p.validate()
    if order is not None:
        cands = [tuple(order)]
    else:
        cands = []
        for o in orders_for(motion[0]):
            cands += [o, creep.mirrored(replace(p, order=o)).order]
    best, why = None, ""
    for o in cands:
        try:
            seq, rep = _cycle(p, motion, o)
        except qd.QuadrupedError as e:
            why = why or str(e)
            continue
        if best is None or rep.min_lift_margin > best[1].min_lift_margin + 1e-9:
            best = (seq, rep)
    if best is None:
        raise qd.QuadrupedError(
            f"no leg order makes the stride (dx {motion[0] * 1000:.0f} mm, dy "
            f"{motion[1] * 1000:.0f} mm, dyaw {math.degrees(motion[2]):.1f} deg): {why}")
    seq, rep = best
    if check:
        rep.check = qd.check_sequence(seq, start=creep.home_pose(p), start_stance="four_feet",
                                      min_margin=min(p.min_margin, 0.0) + 1e-9)
    return seq, rep


@functools.lru_cache(maxsize=64)
def checked_cycle(motion: tuple, p: creep.CreepParams = creep.CreepParams()
                  ) -> tuple[kf.KeyframeSequence, TurnReport]:
    """:func:`turn_cycle` with the full check, cached by (motion, params): what a gait
    node plays (the quadruped drive quantizes its strides so that the cache is hit)."""
    return turn_cycle(motion, p, check=True)
