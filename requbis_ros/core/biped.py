"""Biped walking planned on the model (no ROS): a planar sidestep along the chain.

The biped is one snake standing on its two feet (``snake_to_biped.yaml``): both feet flat,
toes inward, the chain in a vertical plane, the feet one behind the other along the chain
(the walking stance, ankles 230 mm apart along world x). The walk moves the robot ALONG
the chain, in the chain's plane, with the pitch joints only (yaw joints 2, 4 at 0: a 2-D
problem, 5 pitch joints, feet flat). One step (the paper's "shift the CoM over one foot,
lift the other, move it, put it down, shift back"): both feet down, shift the CoM over
the stance foot (both feet's poses held: ``pieces`` keyframes, each an IK with both feet
fixed, so that the joint interpolation between them keeps the feet within 0.7 mm of each
other, :func:`double_support_error`; one keyframe breaks the closed chain by 5 mm), lift
the other foot flat ``lift`` up, move it along the chain, put it down flat, CoM back to the
middle (both feet held). Step 0 moves foot B out (ankles 230 -> ankles_in + step_length);
then foot A in (to ankles_in), foot B out, ...: both feet advance step_length towards
foot B's side per 2 steps. Every keyframe is a planar IK on ``model.link_frames``
(:func:`planar_solve`); check_sequence passes every 20 ms sample (defaults: min margin
4.1 mm, on foot B as foot A lifts off at ankles 232 mm; torque 57 % of stall at
joint 5; speed 17 %).

CoM reach, the number that sets the step (this module's :func:`reach_pose`): the CoM
goes furthest over the stance foot with the stance-side knee and the swing ankle at the
110 deg limit (a projected-gradient search over the planar two-feet poses from random
starts ends there). Inset inside the toe edge, swing foot flat on the ground (5 mm up:
+0.5 mm): over foot A 9.8 / 7.3 / 4.7 / 2.2 / 0.9 mm at ankles 226 / 230 / 234 / 238 /
240 mm; over foot B (the attachment module's 21.5 g is on link 3) 7.7 / 5.2 / 2.6 / 0.0 /
-1.3 mm. Each foot must stand over the whole range [in, out], so foot B at "out" limits
it; "in" stops at 226 mm (the foot posts 2 mm apart; they touch at about 224 mm).
Defaults: ankles_in 226 mm, step_length 6 mm (out 232 mm), lift 10 mm (5 mm left the
swing foot touching at the start of the swing in the world: the servos sag).

Measured in the DIRECT world (requbis_sim.keyframe_runner, nominal servo limits; the
script that measures it: place the walking stance, run walk_sequence(steps=20), compare
the feet's ground-truth x), 20 steps from the walking stance, defaults: no fall, only
the feet touch; both feet's mean moves 56.3 mm along the chain (2.8 mm a step; the plan
58 mm: 97 %), and the whole robot turns 8.5 deg about the vertical (a slow slip in
double support, both feet alike: no relative yaw). Friction and link masses x0.9 /
x1.1 (both): 20 steps, no fall, 2.66 / 2.73 mm a step, 7.6 / 8.1 deg of turn. With lift
5 mm: 2.7 mm a step, 7.8 deg; x0.9 / x1.1 (both) and x0.9 / x1.1 (friction / masses):
2.63 / 2.80 / 2.63 mm a step, 7.2 / 7.6 / 7.0 deg of turn, all 20 steps without a fall.

Across the chain plane (world y) no statically stable gait without slip exists, found by
two earlier attempts (numbers kept here): with no roll joint only the hips' yaw moves the
swing foot in y, and it turns the flat foot about one vertical axis
(:func:`hip_yaw_pivot`: 87 mm from the stance ankle with the CoM over it, the midpoint
in the symmetric stance), so the swing foot's forward offset is tied to its yaw, dy =
-0.143 m x yaw with foot A standing and -0.087 m x yaw (the mirror) with foot B: the
two bands cross only at dy = 0, so the CoM can be shifted over the landed foot only where
it started. That plan marched in place with slip (0.2 mm a step, feet turned 8 to 13 deg).
:func:`mirror` (the chain reversed) is the reflection that swaps the feet and keeps
forward; with the yaw joints negated it is the 180 deg turn.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from . import keyframes as kf
from . import model as m

# the walking stance (deg), the end of snake_to_biped.yaml: feet flat, toes inward,
# ankles 230 mm apart (6 mm between the toes)
WALK_STANCE_DEG = (90.0, 50.0, 0.0, 80.0, 0.0, 50.0, 90.0)
LIMIT = m.JOINT_LIMIT


def mirror(q) -> np.ndarray:
    """The pose with the chain reversed (joint i <-> joint 6 - i): the reflection that
    swaps the feet and keeps forward (see the module doc)."""
    return np.asarray(q, dtype=float)[::-1].copy()


def feet_offset(q) -> tuple[float, float, float]:
    """Foot B relative to foot A, seen from above with foot A as in the walking stance:
    (dx along the chain, dy forward, yaw in rad, counter-clockwise from above), from the
    link frames (foot A's link z points down, its y backwards in the walking stance)."""
    rel = _rel_b(q)
    return float(rel[0, 3]), float(-rel[1, 3]), float(-math.atan2(rel[1, 0], rel[0, 0]))


def hip_yaw_pivot(q) -> float:
    """Where the hips' yaw turns the swing foot B about (foot A standing), to first order:
    the distance (m) from foot A's ankle, along the chain towards foot B, of the vertical
    axis about which foot B turns when joints 2 and 4 move it with its sole kept flat
    (no roll). For a planar pose (yaw joints at 0). 0.5 x the ankle distance means the
    midpoint; see the module doc for why this number stops the walk."""
    q = np.asarray(q, dtype=float)

    def out(qq):
        r = _rel_b(qq)
        return np.array([r[2, 1], r[1, 3], math.atan2(r[1, 0], r[0, 0])])  # roll, y, yaw

    o = out(q)
    jac = np.zeros((3, 2))
    for k, j in enumerate(m.YAW_JOINTS):
        dq = q.copy()
        dq[j] += 1e-6
        jac[:, k] = (out(dq) - o) / 1e-6
    v = jac[1:] @ np.array([-jac[0, 1], jac[0, 0]])  # (dy, dyaw) with no roll
    rel = _rel_b(q)
    # foot B's link y turns by dyaw about the pivot: dy = dyaw (x_B - x_pivot)
    return float(-(rel[0, 3] - v[0] / v[1]))


def _rel_b(q) -> np.ndarray:
    """Foot B's link frame in foot A's link frame."""
    return m.link_frames(q)[m.N_LINKS - 1]


PITCH = tuple(m.PITCH_JOINTS)  # joints 0, 1, 3, 5, 6: the walk keeps the yaw joints at 0
TOE_EDGE = m.TERMINAL_LINK - m.LINK_HEIGHT / 2.0  # m from a foot's ankle: the post's axis


def planar_feet(q, stance_foot: int) -> np.ndarray:
    """(x, z, pitch, inset) of a planar pose: the swing foot's link frame in the stance
    foot's (x along the chain, z down; pitch in rad, 0 = parallel soles) and the CoM's
    inset (m) inside the stance foot's toe edge along the chain (> 0: over the foot).
    ``stance_foot``: 0 = foot A, 1 = foot B."""
    q = np.asarray(q, dtype=float)
    rel = _rel_b(q)
    com = np.append(m.centre_of_mass(q), 1.0)
    if stance_foot == 1:
        rel = np.linalg.inv(rel)
        inset = TOE_EDGE - float((rel @ com)[0])
    else:
        inset = float(com[0]) + TOE_EDGE
    return np.array([rel[0, 3], rel[2, 3], math.atan2(rel[0, 2], rel[0, 0]), inset])


class PlanError(ValueError):
    """The planar IK found no pose inside the joint limits for a goal."""


def planar_solve(q0, stance_foot: int, x: float, z: float, inset: float | None = None,
                 hold=(), iterations: int = 60) -> np.ndarray:
    """Pitch joints (the yaw joints 0) that put the swing foot flat (parallel to the
    stance foot) at (x, z) in the stance foot's frame (:func:`planar_feet`), and the CoM
    at ``inset`` if given; joints in ``hold`` keep their value from ``q0``. Newton steps
    of least norm from ``q0`` (so the pose nearest it on the goal's set); raises
    PlanError when it does not converge inside the joint limits."""
    q = np.asarray(q0, dtype=float).copy()
    q[list(m.YAW_JOINTS)] = 0.0
    free = [j for j in PITCH if j not in hold]
    goal = np.array([x, z, 0.0] + ([] if inset is None else [inset]))
    n = len(goal)
    for _ in range(iterations):
        r = planar_feet(q, stance_foot)[:n] - goal
        if np.abs(r).max() < 1e-9:
            break
        jac = np.zeros((n, len(free)))
        for k, j in enumerate(free):
            dq = q.copy()
            dq[j] += 1e-7
            jac[:, k] = (planar_feet(dq, stance_foot)[:n] - goal - r) / 1e-7
        step = -np.linalg.lstsq(jac, r, rcond=None)[0]
        big = float(np.abs(step).max())
        if big > 0.05:
            step *= 0.05 / big
        q[free] += step
    r = planar_feet(q, stance_foot)[:n] - goal
    if np.abs(r).max() > 1e-7 or np.abs(q).max() > LIMIT + 1e-9:
        raise PlanError(f"no planar pose with the swing foot at x {x * 1000:.1f} mm, "
                        f"z {z * 1000:.1f} mm (residual {np.abs(r).max():.2g}, joints "
                        f"{np.round(np.degrees(q), 1).tolist()} deg)")
    return q


def reach_pose(q0, stance_foot: int, ankles: float, lift: float, reach: float) -> np.ndarray:
    """The pose that puts the CoM furthest over the stance foot with the swing foot
    flat, ``lift`` m up and ``ankles`` m from the stance ankle along the chain: the
    stance-side knee (joint 1 over foot A, 5 over foot B) and the swing ankle (6 / 0)
    at ``reach`` rad, the other three pitch joints solved (the CoM's reach is largest at
    this corner of the joint limits, a search over the planar poses: module doc)."""
    q = np.asarray(q0, dtype=float).copy()
    hold = (1, 6) if stance_foot == 0 else (5, 0)
    q[list(hold)] = reach
    x = -ankles if stance_foot == 0 else ankles
    return planar_solve(q, stance_foot, x, -lift, hold=hold)


def _closed_path(q0, q1, ankles: float, pieces: int) -> list:
    """Poses from q0 to q1 (both with the feet flat, ``ankles`` apart on the ground) that
    keep both feet where they are: the joint-space line projected back onto the
    two-feet constraint at ``pieces`` - 1 points, then q1."""
    out = []
    for k in range(1, pieces):
        s = k / pieces
        out.append(planar_solve(q0 + s * (q1 - q0), 0, -ankles, 0.0))
    out.append(np.asarray(q1, dtype=float).copy())
    return out


@dataclass(frozen=True)
class WalkParams:
    steps: int = 20
    step_length: float = 0.006  # m each foot moves along the chain per step (after step 0)
    ankles_in: float = 0.226  # m between the ankles with the feet in (tips 2 mm apart)
    lift: float = 0.010  # m the swing foot rises (the servos sag: 5 mm left it touching)
    reach_deg: float = 110.0  # the stance knee and swing ankle in single support
    shift_time: float = 1.5  # s
    lift_time: float = 0.5
    swing_time: float = 0.6
    down_time: float = 0.5
    centre_time: float = 1.5
    pieces: int = 3  # keyframes per double-support shift (feet held in between)


PHASES = ("shift", "lift", "swing", "down", "centre")


def _centre(ankles: float, stance_deg) -> np.ndarray:
    """Both feet flat ``ankles`` apart, the pose nearest the walking stance (CoM between
    the feet)."""
    return planar_solve(np.radians(stance_deg), 0, -ankles, 0.0)


def _step_poses(q_from, stance_foot: int, a0: float, a1: float, params: WalkParams,
                stance_deg) -> list:
    """One step: [(q, phase, stance)], from the centre pose at ankles a0 to the centre
    pose at a1, the swing foot moved along the chain by a1 - a0."""
    reach = math.radians(params.reach_deg)
    single = "foot_a" if stance_foot == 0 else "foot_b"
    shift = reach_pose(q_from, stance_foot, a0, 0.0, reach)
    lift = reach_pose(shift, stance_foot, a0, params.lift, reach)
    swing = reach_pose(lift, stance_foot, a1, params.lift, reach)
    down = reach_pose(swing, stance_foot, a1, 0.0, reach)
    centre = _centre(a1, stance_deg)
    out = []
    for k, q in enumerate(_closed_path(q_from, shift, a0, params.pieces)):
        out.append((q, "shift" if k == params.pieces - 1 else f"shift.{k + 1}", "both_feet"))
    out += [(lift, "lift", single), (swing, "swing", single), (down, "down", "both_feet")]
    for k, q in enumerate(_closed_path(down, centre, a1, params.pieces)):
        out.append((q, "centre" if k == params.pieces - 1 else f"centre.{k + 1}", "both_feet"))
    return out


@functools.lru_cache(maxsize=8)
def _plan_cached(params: WalkParams, stance_deg: tuple) -> tuple:
    """Step 0 (foot B out from the walking stance to ankles_in + step_length), step 1
    (foot A in, to ankles_in) and step 2 (foot B out again): steps 1, 2 are the cycle."""
    out = params.ankles_in + params.step_length
    start = _centre(-feet_offset(np.radians(stance_deg))[0], stance_deg)
    step0 = _step_poses(start, 0, -feet_offset(start)[0], out, params, stance_deg)
    step1 = _step_poses(step0[-1][0], 1, out, params.ankles_in, params, stance_deg)
    step2 = _step_poses(step1[-1][0], 0, params.ankles_in, out, params, stance_deg)
    return step0, step1, step2


def _plan(params: WalkParams, stance_deg) -> tuple:
    if params.step_length <= 0.0 or params.lift <= 0.0:
        raise ValueError(f"step_length and lift must be > 0, got {params.step_length}, "
                         f"{params.lift}")
    plan = _plan_cached(dataclasses.replace(params, steps=1),
                        tuple(float(v) for v in stance_deg))
    return [[(q.copy(), ph, st) for q, ph, st in step] for step in plan]


def _times(params: WalkParams) -> dict:
    p = params.pieces
    t = {"lift": params.lift_time, "swing": params.swing_time, "down": params.down_time}
    return t | {"shift": params.shift_time / p, "centre": params.centre_time / p}


def _add_step(frames, labels, poses, params, k):
    times = _times(params)
    for q, phase, stance in poses:
        frames.append(kf.Keyframe({kf.DEFAULT_SNAKE: q}, float(times[phase.split(".")[0]]),
                                  stance))
        labels.append(f"step {k}: {phase}")


def walk_sequence(params: WalkParams = WalkParams(), stance_deg=WALK_STANCE_DEG
                  ) -> tuple[kf.KeyframeSequence, list[str]]:
    """The keyframes of ``params.steps`` sidesteps along the chain from the walking stance.

    Keyframe 0 is the walking stance; step 0 moves foot B out (foot A stands) to
    ``ankles_in + step_length`` and ends at the pose ``c0`` (both feet down, the CoM
    between them); step 1 brings foot A in (foot B stands) to ``ankles_in``; step 2 moves
    foot B out again and ends at ``c0``; and so on: steps 1 and 2 are the periodic cycle
    of :func:`walk_cycle`, and each moves the feet ``step_length`` along the chain
    (towards foot B). Every step ends in double support (its "centre" keyframe). Returns
    the sequence and a label per keyframe ("step k: phase").
    """
    if params.steps < 1:
        raise ValueError(f"steps must be >= 1, got {params.steps}")
    step0, step1, step2 = _plan(params, stance_deg)
    frames: list = [kf.Keyframe({kf.DEFAULT_SNAKE: np.radians(stance_deg)}, 0.5, "both_feet")]
    labels = ["stand"]
    _add_step(frames, labels, step0, params, 0)
    for k in range(1, params.steps):
        _add_step(frames, labels, step1 if k % 2 == 1 else step2, params, k)
    return kf.KeyframeSequence("biped_walk", tuple(frames), "smoothstep"), labels


def walk_cycle(params: WalkParams = WalkParams(), stance_deg=WALK_STANCE_DEG
               ) -> tuple[np.ndarray, kf.KeyframeSequence, list[str]]:
    """One periodic cycle (2 steps) for streaming: ``(c0, cycle, labels)``.

    ``c0`` is the cycle's start and end pose (both feet down, the end of step 0 of
    :func:`walk_sequence`): a gait node enters it with step 0 (``walk_sequence`` with
    ``steps=1``), then repeats ``cycle`` (foot A in, then foot B out) from ``c0`` as
    often as it likes; its last keyframe is ``c0`` exactly.
    """
    step0, step1, step2 = _plan(params, stance_deg)
    frames: list = []
    labels: list[str] = []
    _add_step(frames, labels, step1, params, 1)
    _add_step(frames, labels, step2, params, 2)
    return step0[-1][0].copy(), kf.KeyframeSequence("biped_walk_cycle", tuple(frames),
                                                    "smoothstep"), labels


def double_support_error(seq: kf.KeyframeSequence, snake: str = kf.DEFAULT_SNAKE,
                         dt: float = 0.02) -> tuple[float, float, float]:
    """How far a sequence lets the feet move against each other while both are down:
    ``(max sole height difference m, max sole tilt rad, max drift m)`` over every
    both_feet keyframe and every ``dt`` sample of a motion between two both_feet
    keyframes (where the robot stands on both feet all the way): the height of foot A's
    sole in foot B's sole plane, the angle between the soles, and how far foot A moves
    relative to foot B from the keyframe the motion starts at. 0, 0, 0 for a plan that
    holds both feet (no slip); a keyframe-only check (``check_sequence``) cannot see it."""
    stances = seq.stances()
    height = tilt = drift = 0.0

    def rel(q):
        return np.linalg.inv(_rel_b(q))  # foot A in foot B's frame

    for i, k in enumerate(seq.keyframes):
        if stances[i] != "both_feet":
            continue
        samples = [k.q(snake)]
        if i > 0 and stances[i - 1] == "both_feet":
            q0, q1 = seq.keyframes[i - 1].q(snake), k.q(snake)
            n = max(1, int(math.ceil(k.duration / dt)))
            samples = [q0 + kf.profile(j / n, seq.interpolation) * (q1 - q0)
                       for j in range(n + 1)]
        r0 = rel(samples[0])
        for q in samples:
            r = rel(q)
            height = max(height, abs(float(r[2, 3])))
            tilt = max(tilt, math.acos(min(1.0, abs(float(r[2, 2])))))
            drift = max(drift, float(np.linalg.norm(r[:3, 3] - r0[:3, 3])))
    return height, tilt, drift
