"""The biped turning in place with its hip yaw joints (no ROS), planned on the model.

The biped (:mod:`requbis_ros.core.biped`) stands in its chain's plane on two flat feet,
ankles 230 mm apart along the chain, toes inward. Its only joints that turn about the
vertical are the hips' yaw joints 2 and 4, and with a foot in the air they turn that foot
about a vertical axis. One turn (two steps) by an angle theta:

1. both feet down: the CoM over foot A (the sidestep's double-support shift);
2. foot B lifts flat, turns by theta about the vertical (the yaw joints; the CoM held
   where it is over foot A, foot B left free to go where the legs take it: least motion),
   and comes down flat;
3. both feet down, the feet now turned by theta against each other: the CoM goes over
   foot B (a closed-chain motion: every keyframe an IK with both feet held);
4. foot A lifts flat and comes down where it stood against foot B at the start (turned by
   theta with it), the CoM held over foot B;
5. both feet down in the relative pose of the start: the CoM back to the middle (the
   sidestep's planar centring).

Every pose is a 3-D inverse kinematics (:func:`solve`: Gauss-Newton steps of least norm
on the seven joints); the sequence goes through :func:`keyframes.check_sequence` (margin,
torques, speed at every 20 ms sample) and :func:`biped.double_support_error`. The turn of
the base (the middle of the feet) per cycle is what the model's leg odometry gives over
the planned keyframes (:func:`turn_motion`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import biped as bp
from . import keyframes as kf
from . import model as m

LIMIT = m.JOINT_LIMIT


class TurnError(ValueError):
    """No pose for a goal of the turn (out of reach, a joint past its limit)."""


def _swing_rel(q, stance_foot: int) -> np.ndarray:
    """The swing foot's link frame in the stance foot's (stance 0: foot A)."""
    rel = m.link_frames(q)[m.N_LINKS - 1]
    return rel if stance_foot == 0 else np.linalg.inv(rel)


def _com_in(q, stance_foot: int) -> np.ndarray:
    com = np.append(m.centre_of_mass(q), 1.0)
    if stance_foot == 0:
        return com[:3]
    return (np.linalg.inv(m.link_frames(q)[m.N_LINKS - 1]) @ com)[:3]


def features(q, stance_foot: int) -> np.ndarray:
    """(x, y, z, tilt_x, tilt_y, yaw) of the swing foot in the stance foot's frame (tilt:
    the x, y parts of the swing foot's z axis, 0 = soles parallel) and the CoM's (x, y)
    in the stance foot's frame."""
    r = _swing_rel(q, stance_foot)
    c = _com_in(q, stance_foot)
    return np.array([r[0, 3], r[1, 3], r[2, 3], r[0, 2], r[1, 2],
                     math.atan2(r[1, 0], r[0, 0]), c[0], c[1]])


def solve(q0, stance_foot: int, goal: dict, iterations: int = 80,
          max_step: float = 0.05) -> np.ndarray:
    """Joint angles from ``q0`` (least motion) meeting ``goal``: a mapping of some of the
    feature names ``x, y, z, tilt_x, tilt_y, yaw, com_x, com_y`` (:func:`features`) to
    their values. Raises TurnError when it does not converge inside the joint limits."""
    names = ("x", "y", "z", "tilt_x", "tilt_y", "yaw", "com_x", "com_y")
    idx = [names.index(k) for k in goal]
    target = np.array([goal[k] for k in goal], dtype=float)
    q = np.asarray(q0, dtype=float).copy()

    def res(qq):
        r = features(qq, stance_foot)[idx] - target
        if "yaw" in goal:
            k = list(goal).index("yaw")
            r[k] = (r[k] + math.pi) % (2 * math.pi) - math.pi
        return r

    for _ in range(iterations):
        r = res(q)
        if np.abs(r).max() < 1e-9:
            break
        jac = np.zeros((len(idx), m.N_JOINTS))
        for j in range(m.N_JOINTS):
            dq = q.copy()
            dq[j] += 1e-7
            jac[:, j] = (res(dq) - r) / 1e-7
        # active set: a joint at its limit that the step pushes outwards stays there
        fixed: set = set()
        for _k in range(m.N_JOINTS):
            free = [j for j in range(m.N_JOINTS) if j not in fixed]
            step = np.zeros(m.N_JOINTS)
            step[free] = -np.linalg.lstsq(jac[:, free], r, rcond=None)[0]
            big = float(np.abs(step).max())
            if big > max_step:
                step *= max_step / big
            over = [j for j in free if abs(q[j] + step[j]) > LIMIT + 1e-12]
            if not over:
                break
            fixed.update(over)
        q = np.clip(q + step, -LIMIT, LIMIT)
    r = res(q)
    if np.abs(r).max() > 1e-7:
        raise TurnError(f"no pose for {goal} (residual {np.abs(r).max():.2g}, joints "
                        f"{np.round(np.degrees(q), 1).tolist()} deg)")
    return q


@dataclass(frozen=True)
class TurnParams:
    angle: float = math.radians(10.0)  # rad per cycle, counter-clockwise from above > 0
    lift: float = 0.010  # m
    walk: bp.WalkParams = bp.WalkParams()  # the sidestep's stance, reach and timing
    turn_time: float = 1.0  # s for the swing foot's turn in the air
    pieces: int = 3  # keyframes per double-support shift
    first: str = "b"  # the foot that swings first ("b": the CoM goes over foot A first)


def _closed(q0, q1, stance_foot: int, rel: np.ndarray, pieces: int) -> list:
    """Poses from q0 to q1 keeping the swing foot at ``rel`` (x, y, z, tilt_x, tilt_y,
    yaw) in the stance foot's frame: the joint-space line projected back at pieces - 1
    points, then q1."""
    out = []
    goal = dict(zip(("x", "y", "z", "tilt_x", "tilt_y", "yaw"), rel))
    for k in range(1, pieces):
        s = k / pieces
        out.append(solve(q0 + s * (q1 - q0), stance_foot, goal))
    out.append(np.asarray(q1, dtype=float).copy())
    return out


@functools.lru_cache(maxsize=16)
def _turn_poses(params: TurnParams) -> dict:
    if params.first not in ("a", "b"):
        raise TurnError(f"first must be 'a' or 'b', got {params.first!r}")
    w = params.walk
    reach = math.radians(w.reach_deg)
    c0 = bp._plan(w, bp.WALK_STANCE_DEG)[0][-1][0]  # the sidestep cycle's centre pose
    ankles = -bp.feet_offset(c0)[0]
    lift = params.lift
    flat = {"tilt_x": 0.0, "tilt_y": 0.0}
    pose = ("x", "y", "z", "tilt_x", "tilt_y", "yaw")
    s1 = 0 if params.first == "b" else 1  # the first stance foot (0: foot A)
    s2 = 1 - s1
    back = {0: -1.0, 1: +1.0}  # the sign of x, in a stance foot's frame, to its tip
    # 1. CoM over the first stance foot (planar, the sidestep's reach pose), the other up
    shift1 = bp.reach_pose(c0, s1, ankles, 0.0, reach)
    up1 = bp.reach_pose(shift1, s1, ankles, lift, reach)
    # 2. the swing foot turns in the air by theta against the stance foot (flat, at its
    # height; where it goes across the chain is the yaw joints' pivot), then down. The
    # feet's z axes point down, so a turn counter-clockwise seen from above is a negative
    # yaw there. No roll joint: the CoM cannot be held across the chain (it moves 0.8 mm
    # a degree; the margin is checked)
    yaw = -params.angle
    turn1 = solve(up1, s1, {"z": features(up1, s1)[2], "yaw": yaw} | flat)
    down1 = solve(turn1, s1, {"z": 0.0, "yaw": yaw} | flat)
    # 3. CoM over the other foot, as far in along it as the sidestep's shift puts it.
    # With the feet turned against each other and no roll joint, the closed chain cannot
    # move the CoM with both feet held (biped.py's finding): the first stance foot, as it
    # unloads, pivots on the floor about its ankle (its place and flatness held, its yaw
    # free): of 10 deg between the feet 5.6 deg are left at the end of the shift
    target = features(bp.reach_pose(c0, s2, ankles, 0.0, reach), s2)[6]
    held = dict(zip(pose[:5], features(down1, s2)[:5]))
    shift2 = _move_com(down1, s2, held, target, back[s2])
    # 4. the first stance foot up, then down where it stood against the other at the
    # start (turned with it)
    start_rel = features(c0, s2)[:6]
    fs = features(shift2, s2)
    up2 = solve(shift2, s2, {"z": fs[2] - lift, "yaw": fs[5]} | flat)
    over = dict(zip(pose, start_rel))
    turn2 = solve(up2, s2, over | {"z": start_rel[2] - lift})
    down2 = solve(turn2, s2, over)
    return dict(c0=c0, s1=s1, s2=s2, shift1=shift1, up1=up1, turn1=turn1, down1=down1,
                shift2=shift2, up2=up2, turn2=turn2, down2=down2, start_rel=start_rel)


def _pivot_path(q0, q1, stance_foot: int, pieces: int) -> list:
    """Poses from q0 to q1 with the other foot flat at its place in the stance foot's
    frame and its yaw free (it pivots), the CoM along the way: the joint-space line
    projected back."""
    held = dict(zip(("x", "y", "z", "tilt_x", "tilt_y"), features(q0, stance_foot)[:5]))
    out = []
    for k in range(1, pieces):
        s = k / pieces
        qs = q0 + s * (q1 - q0)
        out.append(solve(qs, stance_foot, held | {"com_x": features(qs, stance_foot)[6]}))
    out.append(np.asarray(q1, dtype=float).copy())
    return out


def _move_com(q, stance_foot: int, held: dict, target: float, back: float,
              steps: int = 8) -> np.ndarray:
    """Both feet held (``held``: the swing foot's pose in the stance foot's frame), the
    CoM moved along the stance foot's x to ``target`` in ``steps`` goals (each solved
    from the last), or as far as the joints go: the last reachable goal, if it is within
    6 mm of the target (``back``: the sign of x back towards the other foot)."""
    x0 = features(q, stance_foot)[6]
    last, err = None, None
    for k in range(1, steps + 1):
        try:
            q = solve(q, stance_foot, held | {"com_x": x0 + (target - x0) * k / steps})
            last = k
        except TurnError as e:
            err = e
            break
    if last is None or (target - x0) * (steps - last) / steps * back < -0.006 - 1e-9 or (
            last < steps and abs(target - x0) * (steps - last) / steps > 0.006):
        raise err if err is not None else TurnError("the CoM did not move")
    return q


def turn_cycle(params: TurnParams = TurnParams(), check: bool = True
               ) -> tuple[np.ndarray, kf.KeyframeSequence, list[str], object]:
    """One turn cycle for streaming, as :func:`biped.walk_cycle`: ``(c0, cycle, labels,
    report)``; c0 is the sidestep cycle's centre pose (where it starts and ends), the
    report :func:`keyframes.check_sequence`'s (None without ``check``)."""
    if not (math.isfinite(params.angle) and abs(params.angle) <= math.radians(30)):
        raise TurnError(f"turn angle must be within +-30 deg, got {params.angle!r}")
    P = _turn_poses(params)
    w = params.walk
    c0 = P["c0"]
    times = {"shift": w.shift_time / params.pieces, "lift": w.lift_time,
             "turn": params.turn_time, "down": w.down_time,
             "centre": w.centre_time / params.pieces}
    frames, labels = [], []

    def add(q, phase, stance, label):
        frames.append(kf.Keyframe({kf.DEFAULT_SNAKE: np.asarray(q, float)},
                                  float(times[phase]), stance))
        labels.append(label)

    name = {0: "A", 1: "B"}
    s1, s2 = P["s1"], P["s2"]
    single = {0: "foot_a", 1: "foot_b"}
    for k, q in enumerate(bp._closed_path(c0, P["shift1"], -bp.feet_offset(c0)[0],
                                          params.pieces)):
        add(q, "shift", "both_feet", f"shift over foot {name[s1]} {k + 1}")
    add(P["up1"], "lift", single[s1], f"foot {name[s2]} up")
    add(P["turn1"], "turn", single[s1], f"foot {name[s2]} turns")
    add(P["down1"], "down", "both_feet", f"foot {name[s2]} down")
    for k, q in enumerate(_pivot_path(P["down1"], P["shift2"], s2, params.pieces)):
        add(q, "shift", "both_feet", f"shift over foot {name[s2]}, foot {name[s1]} pivots "
                                     f"{k + 1}")
    add(P["up2"], "lift", single[s2], f"foot {name[s1]} up")
    add(P["turn2"], "turn", single[s2], f"foot {name[s1]} turns")
    add(P["down2"], "down", "both_feet", f"foot {name[s1]} down")
    for k, q in enumerate(_closed(P["down2"], c0, s2, P["start_rel"], params.pieces)):
        add(q, "centre", "both_feet", f"centre {k + 1}")
    seq = kf.KeyframeSequence("biped_turn_cycle", tuple(frames), "smoothstep")
    rep = None
    if check:
        rep = kf.check_sequence(seq, start=c0, start_stance="both_feet")
    return c0.copy(), seq, labels, rep
