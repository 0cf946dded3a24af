"""Biped walking as the paper describes it, planned on the model (no ROS).

The biped is one snake standing on its two feet (``snake_to_biped.yaml``): both feet flat,
toes inward, the chain in a vertical plane, so the feet lie one behind the other along the
chain and "forward" is across the chain plane (world y when foot A points along x).
One step (paper, "Walking gaits, For Biped"): shift the CoM over the stance foot (both
feet down), lift the other foot, swing it forward, put it down, shift the CoM back to the
middle. Every pose is solved by a small numerical IK on the model (forward kinematics of
``model.link_frames``): the swing foot's position and flatness (its yaw is left free:
with no roll joint the hips' yaw turns it as it moves it) and the CoM's ground
projection ``com_inset`` inside the stance foot's toe edge; the CoM is kept inside the
stance foot's face by the model, and :func:`requbis_ros.core.keyframes.check_sequence`
verifies it (margin at every 20 ms sample, torques, speed) on the generated keyframes
before anything runs.

Periodicity: step 0 (foot B swings) ends at a pose c0; the next step (foot A swings)
is solved to land foot A exactly where mirror(c0) (:func:`mirror`: the chain reversed,
joint i <-> joint 6 - i) puts it, and ends at mirror(c0); the step after is that step
mirrored and ends at c0 again. So steps 1, 2 form a cycle (:func:`walk_cycle`) that
repeats exactly and ``walk_sequence`` gives any number of steps; every keyframe and 20 ms
sample passes ``check_sequence`` (min margin 1.2 mm, worst static torque 56 % of the
AX-12A's stall at the stance knee, speed well inside).

Symmetry (exact on the model, test_core_biped): the plain reversal :func:`mirror` is
the REFLECTION that swaps the feet and keeps forward: foot A in foot B's frame for
mirror(q) is D (foot B in foot A's frame for q) D, D = diag(-1, 1, 1) (x -> -x along
the chain, y and z kept, the relative yaw keeps its sign). The reversal with the yaw
joints 2, 4 negated is instead the 180 deg turn about the vertical (Rz(pi) on both
sides), which sends forward backwards. The masses are nearly symmetric: the attachment
module (21.5 g) rides on link 3 only, so the CoM maps to within about 2 mm.

Status, measured: it does NOT walk forward, and no statically stable gait without
slip can, across the chain plane (numbers from the model, this module's helpers):

- With the CoM over the stance foot (it reaches only ~8 mm past the toe edge, at the
  joint limits), the single-support shape is pinned, and the hips' yaw (the only joints
  that move the swing foot in y; by the chain-plane symmetry the pitch joints cannot,
  to first order) turns the flat swing foot about one vertical axis,
  :func:`hip_yaw_pivot`: 87 mm from the stance ankle (28 mm past the midpoint towards
  the stance foot; 115 mm, the midpoint, in the symmetric walking stance). So the swing
  foot's forward offset is tied to its yaw: dy = -0.143 m x yaw (foot A standing),
  within a band about 0.5 mm wide at 4 deg of yaw and 1.5 mm at 8 to 12 deg (IK with
  the CoM 3 mm inside the toe edge; dy = 5 mm at yaw 0 has no solution, nor 10 mm at
  -3 deg; 10 mm at -4 deg has).
- After a step the CoM must be shifted over the foot that just landed. With foot A
  standing the landing is on A's band, dy = -0.143 yaw; to bring the CoM over foot B
  the same placement must also be on B's band, which by the mirror symmetry is
  dy = -0.087 yaw. The two bands cross only at yaw = 0, dy = 0 (within their ~1 mm
  width): the only placement the CoM can leave both ways is the one the step started
  from. Any periodic gait with the headings restored moves the feet by the band width
  at most, about 1 mm a cycle, and the plain chain reversal keeps the relative yaw, so
  its cycle moves each foot by dy (1 + cos yaw) - dx sin yaw: zero on the self-mirror
  placement dy = -dx tan(yaw / 2) (foot B turned about the midpoint).
- The plan below lands foot B at dy 10 mm, yaw -3.8 deg (on A's band), and its
  "centre" phase then turns foot B on the ground to -5.1 deg (the self-mirror
  placement): a slip of 1.3 deg the model's IK allows because it leaves the yaw free in
  double support. Its both_feet keyframes do not keep the soles on one plane either
  (test_core_biped, xfail): step 0's "shift" and "down" leave foot B 2.9 mm off foot A's
  sole plane and tilted 1.3 / 1.7 deg (the IK stops short); in the periodic step's
  "shift" the swing foot is 20 mm up and tilted 10.7 deg, in its "down" 91 mm up and
  tilted 18 deg, so it lands only in "centre". check_sequence accepts this (it finds a
  ground plane through both feet for the both_feet stance and does not ask that the
  feet stay where they are), and in the world the robot stands on one foot in those
  keyframes and lets the feet slip: 20 steps without a fall, but after them foot A is
  17 mm behind and foot B 25 mm ahead of where they started, both turned (-8 / -13 deg):
  0.2 mm a step of mean forward progress, slip, not walking. With friction and link
  masses x0.9 / x1.1 (all four pairs): 20 steps, no fall, mean progress -0.05 to
  +0.6 mm a step, the feet turned -2 to -16 deg.

The geometry leaves little room. The feet are 112 mm long with their toes inward; the
closest they get without touching is tip to tip (ankles 225 mm apart). In the chain's
plane the CoM then reaches at most about 8 mm inside one foot's face, at the joint
limits (a grid search over the planar two-feet poses; 0 mm or less at ankles 245 mm
apart, -16 mm at 265 mm), and there is no roll joint. Ways out, not done here: progress
along the chain (an inchworm: the ankles 225 to 245 mm apart, about 10 to 20 mm a
cycle), a gait that lets a foot pivot on the ground (slip, the real robot's likely
way), or more CoM reach (joint limits past 110 deg, a lighter swing leg).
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


def _com_rel(q) -> np.ndarray:
    return m.centre_of_mass(q)


def _foot_face_point(frame: np.ndarray, foot: int, down_sign: float,
                     from_toe: float | None = None) -> np.ndarray:
    """A point on the mid-line of a foot's flat face (world): ``from_toe`` m from the
    toe edge (the post's axis) towards the ankle, or the face's centre (None).
    ``foot``: 0 = foot A (link_0), 1 = foot B (link_7)."""
    x0, x1 = m.link_span(0 if foot == 0 else m.N_LINKS - 1)
    r = m.LINK_HEIGHT / 2.0
    toe, ankle = (x0 + r, x1) if foot == 0 else (x1 - r, x0)
    x = (toe + ankle) / 2.0 if from_toe is None else toe + math.copysign(from_toe, ankle - toe)
    local = np.array([x, 0.0, down_sign * m.LINK_HEIGHT / 2.0, 1.0])
    return (frame @ local)[:3]


def _rot_err(r_now: np.ndarray, r_goal: np.ndarray) -> np.ndarray:
    e = r_goal @ r_now.T
    return 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])


@dataclass
class Pose:
    q: np.ndarray
    foot_a: np.ndarray  # world 4x4 of link_0
    foot_b: np.ndarray  # world 4x4 of link_7


def world_feet(q, stance_foot: int, stance_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World frames of both feet with the stance foot held at ``stance_world``."""
    rel = _rel_b(q)
    if stance_foot == 0:
        return stance_world, stance_world @ rel
    return stance_world @ np.linalg.inv(rel), stance_world


def solve(q0, stance_foot: int, stance_world: np.ndarray, swing_goal: np.ndarray,
          com_goal: np.ndarray, iterations: int = 200, w_com: float = 1.0,
          max_step: float = 0.02, w_yaw: float = 0.0) -> np.ndarray:
    """Joint angles with the stance foot at ``stance_world``, the swing foot's frame at
    ``swing_goal`` (4x4 world) and the CoM's ground projection at ``com_goal`` (x, y).

    Damped least squares on a numerical Jacobian, angles clipped inside the limits."""
    q = np.asarray(q0, dtype=float).copy()

    def residual(qq):
        fa, fb = world_feet(qq, stance_foot, stance_world)
        swing = fb if stance_foot == 0 else fa
        com = fa @ np.append(_com_rel(qq), 1.0)
        return np.concatenate([
            (swing[:3, 3] - swing_goal[:3, 3]) * 1e4,
            np.cross(swing[:3, 2], swing_goal[:3, 2]) * 1e3,  # flat
            np.cross(swing[:3, 0], swing_goal[:3, 0]) * w_yaw,  # parallel: soft (no roll joint)
            (com[:2] - com_goal[:2]) * 10.0 * w_com,
        ])

    lam = 1e-2
    for _ in range(iterations):
        r = residual(q)
        if float(r @ r) < 1e-12:
            break
        jac = np.zeros((len(r), m.N_JOINTS))
        h = 1e-6
        for j in range(m.N_JOINTS):
            dq = q.copy()
            dq[j] += h
            jac[:, j] = (residual(dq) - r) / h
        step = np.linalg.solve(jac.T @ jac + lam * np.eye(m.N_JOINTS), -jac.T @ r)
        big = float(np.abs(step).max())
        if big < 1e-7:
            break
        if big > max_step:  # small steps: stay on the branch of the starting pose
            step *= max_step / big
        q = np.clip(q + step, -LIMIT, LIMIT)
    return q


@dataclass(frozen=True)
class WalkParams:
    steps: int = 20
    step_length: float = 0.02  # m each foot moves forward (world y) per step, after the first
    lift: float = 0.012  # m the swing foot rises
    shift_time: float = 1.0  # s
    lift_time: float = 0.5
    swing_time: float = 1.0
    down_time: float = 0.5
    centre_time: float = 0.5
    com_inset: float = 0.008  # m: the CoM target, this far inside the stance foot's toe edge


def _plan(params: WalkParams, stance_deg=WALK_STANCE_DEG) -> tuple[list, list]:
    """The planned poses (copies of a cached plan: the IK takes seconds)."""
    # the poses do not depend on the number of steps: one plan for all step counts
    step0, step1 = _plan_cached(dataclasses.replace(params, steps=1),
                                tuple(float(v) for v in stance_deg))
    return [p.copy() for p in step0], [p.copy() for p in step1]


@functools.lru_cache(maxsize=8)
def _plan_cached(params: WalkParams, stance_deg: tuple) -> tuple[list, list]:
    """IK of step 0 (foot B swings from the walking stance) and of the periodic step
    (foot A swings), both on the model; see :func:`walk_sequence`."""
    q = np.radians(stance_deg)
    base = kf.base_for_stance(q, "both_feet").base
    fa, fb = world_feet(q, 0, base)
    down_a = -1.0 if fa[2, 2] > 0 else 1.0  # which face of a foot is down (link z sign)
    down_b = -1.0 if fb[2, 2] > 0 else 1.0
    # step 0: foot A stands, foot B swings to step_length / 2 ahead (yaw left free)
    com_goal = _foot_face_point(fa, 0, down_a, params.com_inset)[:2]
    step0 = [solve(q, 0, fa, fb, com_goal)]  # shift the CoM over foot A
    up = fb.copy()
    up[2, 3] += params.lift
    step0.append(solve(step0[-1], 0, fa, up, com_goal))  # lift
    goal = fb.copy()
    goal[1, 3] = fa[1, 3] + params.step_length / 2.0
    lifted = goal.copy()
    lifted[2, 3] += params.lift
    step0.append(solve(step0[-1], 0, fa, lifted, com_goal))  # swing
    step0.append(solve(step0[-1], 0, fa, goal, com_goal))  # down
    fa, fb = world_feet(step0[-1], 0, fa)
    mid = (_foot_face_point(fa, 0, down_a) + _foot_face_point(fb, 1, down_b)) / 2.0
    c0 = solve(step0[-1], 0, fa, goal, mid[:2])  # CoM back to the middle
    step0.append(c0)
    # the periodic step: foot B stands, foot A swings and lands where the mirror of c0
    # (the chain reversed) puts it, so that the step ends exactly at mirror(c0); the
    # step after it is this one mirrored, which ends at c0 again
    fa, fb = world_feet(c0, 1, fb)
    end = mirror(c0)
    land = world_feet(end, 1, fb)[0]
    com_goal = _foot_face_point(fb, 1, down_b, params.com_inset)[:2]
    step1 = [solve(step0[0][::-1].copy(), 1, fb, fa, com_goal)]
    up = fa.copy()
    up[2, 3] += params.lift
    step1.append(solve(step1[-1], 1, fb, up, com_goal))
    lifted = land.copy()
    lifted[2, 3] += params.lift
    step1.append(solve(step1[-1], 1, fb, lifted, com_goal, w_yaw=1e3, w_com=0.3))
    step1.append(solve(step1[-1], 1, fb, land, com_goal, w_yaw=1e3, w_com=0.3))
    step1.append(end)
    return step0, step1


PHASES = ("shift", "lift", "swing", "down", "centre")


def _add_step(frames, labels, poses, params, k, foot_a_stands):
    times = (params.shift_time, params.lift_time, params.swing_time, params.down_time,
             params.centre_time)
    single = "foot_a" if foot_a_stands else "foot_b"
    stances = ("both_feet", single, single, "both_feet", "both_feet")
    for qq, dur, stance, phase in zip(poses, times, stances, PHASES):
        frames.append(kf.Keyframe({kf.DEFAULT_SNAKE: np.asarray(qq).copy()}, float(dur), stance))
        labels.append(f"step {k}: {phase}")


def walk_sequence(params: WalkParams = WalkParams(), stance_deg=WALK_STANCE_DEG
                  ) -> tuple[kf.KeyframeSequence, list[str]]:
    """The keyframes of ``params.steps`` biped steps from the walking stance.

    Keyframe 0 is the walking stance; step 0 swings foot B (foot A stands) and ends at
    the pose ``c0`` (both feet down, CoM between them); step 1 swings foot A and ends at
    ``mirror(c0)`` (the chain reversed: joint i <-> joint 6 - i); step 2 is step 1
    mirrored and ends at ``c0``; and so on, so steps 1 and 2 form the periodic cycle of
    :func:`walk_cycle`. Returns the sequence and a label per keyframe (phase names).
    """
    if params.steps < 1:
        raise ValueError(f"steps must be >= 1, got {params.steps}")
    step0, step1 = _plan(params, stance_deg)
    frames: list = []
    labels: list[str] = []
    frames.append(kf.Keyframe({kf.DEFAULT_SNAKE: np.radians(stance_deg)}, 0.5, "both_feet"))
    labels.append("stand")
    _add_step(frames, labels, step0, params, 0, True)
    for k in range(1, params.steps):
        poses = step1 if k % 2 == 1 else [p[::-1].copy() for p in step1]
        _add_step(frames, labels, poses, params, k, k % 2 == 0)
    return kf.KeyframeSequence("biped_walk", tuple(frames), "smoothstep"), labels


def walk_cycle(params: WalkParams = WalkParams(), stance_deg=WALK_STANCE_DEG
               ) -> tuple[np.ndarray, kf.KeyframeSequence, list[str]]:
    """One periodic cycle (2 steps) for streaming: ``(c0, cycle, labels)``.

    ``c0`` is the cycle's start and end pose (both feet down, the end of step 0 of
    :func:`walk_sequence`): a gait node enters it with step 0 (``walk_sequence`` with
    ``steps=1``), then repeats ``cycle`` (foot A swings, then foot B) from ``c0`` as
    often as it likes; its last keyframe is ``c0`` exactly.
    """
    step0, step1 = _plan(params, stance_deg)
    frames: list = []
    labels: list[str] = []
    _add_step(frames, labels, step1, params, 1, False)
    _add_step(frames, labels, [p[::-1].copy() for p in step1], params, 2, True)
    return step0[-1].copy(), kf.KeyframeSequence("biped_walk_cycle", tuple(frames),
                                                 "smoothstep"), labels
