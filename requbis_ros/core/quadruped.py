"""The quadruped: two snakes joined at their centre links (no ROS).

Joined pose (``B_IN_A``): snake_b lies **parallel** to snake_a at +y, centre links side by
side with their faces touching: snake_b's ``link_3`` frame is snake_a's translated by
``LINK_WIDTH`` (50 mm) along snake_a's +y, same orientation. snake_a's attachment module
(+y face of its ``link_3``) faces snake_b. Parallel (not reversed) keeps the four hips on a
rectangle (hips at x = 0 and 0.15 m of ``link_3``'s frame for both snakes); the price is
that snake_b's yaw joints (2, 4) mirror snake_a's (negated) while the pitch joints take
the same values.

The body frame is snake_a's ``link_3`` URDF frame (what ``/snake_a/ground_truth`` reports):
origin on the axis of snake_a's joint 2, x along the snakes (the walking direction, the
longer axis of the joined body), y towards snake_b, z up. The spine joints (3) stay at 0 so
that links 3 and 4 of both snakes form one rigid body; the legs are

====  =========  =================  ====================================
leg   snake      hip, knee, ankle   foot link
====  =========  =================  ====================================
fr    snake_a    joint 4, 5, 6      link_7 (front right, walking +x)
rr    snake_a    joint 2, 1, 0      link_0
fl    snake_b    joint 4, 5, 6      link_7
rl    snake_b    joint 2, 1, 0      link_0
====  =========  =================  ====================================

Each leg is a hexapod-style leg: hip yaw, a 75 mm coxa (link 2 / 5), knee pitch, a 75 mm
femur (link 1 / 6), ankle pitch, and the 112 mm foot whose rounded post (radius
``LINK_HEIGHT / 2``) touches the ground. Positive knee and ankle angles turn the leg down.

Stances (``keyframes.QUADRUPED_STANCES``): ``four_feet`` and ``lift_<leg>``, plus ``lying``
(both snakes on the ground, not checked for stability). Each standing stance has a
``_bent`` twin (``four_feet_bent``, ``lift_<leg>_bent``): the same feet on the ground with
the spine joints free, as when the joined bipeds stand (their spines at 80 deg) on the way
to the quadruped (``config/keyframes/bipeds_to_quadruped.yaml``); the plain stances hold
the spines at 0.

The creep gait planned on this model is :mod:`requbis_ros.core.creep`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from . import keyframes as kf
from . import model as m
from . import stability as st
from .urdf import SNAKES

SNAKE_A, SNAKE_B = SNAKES
B_IN_A = m.trans(0.0, m.LINK_WIDTH, 0.0)  # snake_b's link_3 frame in snake_a's link_3 frame
SPINE = 3  # joint 3 of each snake, held at 0
SPINE_TOLERANCE = math.radians(2.0)  # a measured start pose may sag this much under load

LIFT_STANCES = {f"lift_{leg}": leg for leg in ("fl", "fr", "rl", "rr")}
BENT = "_bent"  # suffix: the stance with the spine joints free
_STRAIGHT = ("four_feet",) + tuple(LIFT_STANCES)
BENT_STANCES = tuple(x + BENT for x in _STRAIGHT)
STANCES = ("lying",) + _STRAIGHT + BENT_STANCES
STANDING = _STRAIGHT + BENT_STANCES
assert set(STANDING) == set(kf.QUADRUPED_STANCES)


def straight(stance: str | None) -> str | None:
    """The stance without its ``_bent`` suffix (the feet on the ground are the same)."""
    if stance is not None and stance.endswith(BENT):
        return stance[:-len(BENT)]
    return stance


def lifted_leg(stance: str | None) -> str | None:
    """The leg a (bent or straight) lift stance holds up, else None."""
    return LIFT_STANCES.get(straight(stance))

POST_R = m.LINK_HEIGHT / 2.0  # radius of the foot post (as in the URDF)
COXA = m.NORMAL_LINK  # hip -> knee
FEMUR = m.NORMAL_LINK  # knee -> ankle
POST = m.TERMINAL_LINK - POST_R  # ankle -> centre of the foot post
TOLERANCE = 0.002  # m: a point this close to the ground plane touches it


@dataclass(frozen=True)
class Leg:
    name: str
    snake: str
    hip: int
    knee: int
    ankle: int
    foot: int  # link index of the foot
    front: bool
    left: bool

    @property
    def joints(self) -> tuple[int, int, int]:
        return (self.hip, self.knee, self.ankle)

    def hip_position(self) -> np.ndarray:
        """Hip axis position in the body frame (spine straight)."""
        return np.array([2 * m.NORMAL_LINK if self.front else 0.0,
                         m.LINK_WIDTH if self.left else 0.0, 0.0])


LEGS: dict[str, Leg] = {
    "fr": Leg("fr", SNAKE_A, 4, 5, 6, m.N_LINKS - 1, True, False),
    "rr": Leg("rr", SNAKE_A, 2, 1, 0, 0, False, False),
    "fl": Leg("fl", SNAKE_B, 4, 5, 6, m.N_LINKS - 1, True, True),
    "rl": Leg("rl", SNAKE_B, 2, 1, 0, 0, False, True),
}
FOOT_OF = {(leg.snake, leg.foot): leg.name for leg in LEGS.values()}


class QuadrupedError(ValueError):
    """A pose or parameter set the quadruped cannot take; the message says why."""


def _cross(a, b) -> np.ndarray:
    """np.cross for 3-vectors (rows), without its overhead on small arrays."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _as_q(q, what: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (m.N_JOINTS,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{what}: need {m.N_JOINTS} finite joint angles, got {q!r}")
    return q


# --- kinematics -----------------------------------------------------------------------


def link3_in_link0(q) -> np.ndarray:
    return m.link_frames(q)[m.CENTRE_LINK]


def frames(q_a, q_b, body: np.ndarray | None = None) -> dict[str, list[np.ndarray]]:
    """World transforms of the 8 URDF link frames of each snake, given snake_a's link_3
    world transform ``body`` (default identity)."""
    body = np.eye(4) if body is None else np.asarray(body, dtype=float)
    out = {}
    for snake, q, centre in ((SNAKE_A, q_a, body), (SNAKE_B, q_b, body @ B_IN_A)):
        q = _as_q(q, snake)
        rel = m.link_frames(q)
        base = centre @ np.linalg.inv(rel[m.CENTRE_LINK])
        out[snake] = [base @ f for f in rel]
    return out


def link0_transforms(q_a, q_b, body: np.ndarray) -> dict[str, np.ndarray]:
    """World transform of each snake's link_0 (its base, as PyBullet places it)."""
    fr = frames(q_a, q_b, body)
    return {s: fr[s][0] for s in SNAKES}


def _link_coms(fr: Mapping[str, list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    masses = np.array(m.link_masses() * 2)
    pts = np.array([(f @ np.append(m.link_com(i), 1.0))[:3]
                    for s in SNAKES for i, f in enumerate(fr[s])])
    return masses, pts


def centre_of_mass(q_a, q_b, body: np.ndarray | None = None) -> np.ndarray:
    """Whole-body CoM of the two joined snakes (world, given snake_a's link_3 pose)."""
    masses, pts = _link_coms(frames(q_a, q_b, body))
    return (masses[:, None] * pts).sum(axis=0) / masses.sum()


def total_mass() -> float:
    return 2.0 * m.total_mass()


def _post_centre(frame: np.ndarray, foot: int) -> np.ndarray:
    x = -POST if foot == 0 else POST
    return (frame @ np.array([x, 0.0, 0.0, 1.0]))[:3]


def post_points(frame: np.ndarray, foot: int, up: np.ndarray) -> np.ndarray:
    """The two ends of the foot post's lowest line along ``-up`` (2 x 3, frame's coords).

    The post is a cylinder across the foot (axis = the foot frame's y); its lowest
    generator is the centre line moved by the radius along the part of -up square to the
    axis.
    """
    up = np.asarray(up, dtype=float)
    c = _post_centre(frame, foot)
    axis = frame[:3, 1]
    v = -up - float(-up @ axis) * axis
    n = float(np.linalg.norm(v))
    v = -axis if n < 1e-9 else v / n  # axis vertical: its end faces; take the rim centre
    half = m.LINK_WIDTH / 2.0
    return np.array([c + POST_R * v + half * axis, c + POST_R * v - half * axis])


def _box_corners(frame: np.ndarray, x0: float, x1: float) -> np.ndarray:
    hw, hh = m.LINK_WIDTH / 2.0, m.LINK_HEIGHT / 2.0
    local = np.array([[x, y, z, 1.0] for x in (x0, x1) for y in (-hw, hw) for z in (-hh, hh)])
    return (frame @ local.T).T[:, :3]


def _foot_points(frame: np.ndarray, foot: int, up: np.ndarray) -> np.ndarray:
    x0, x1 = (-POST, 0.0) if foot == 0 else (0.0, POST)
    return np.vstack([_box_corners(frame, x0, x1), post_points(frame, foot, up)])


def support_points(fr: Mapping[str, list[np.ndarray]], up: np.ndarray
                   ) -> dict[tuple[str, int], np.ndarray]:
    """Per (snake, link), the points of its collision shape that can bear on a ground
    plane with normal ``up``: box corners; a foot's box (ankle to post centre) and its
    post's lowest line."""
    out = {}
    for s in SNAKES:
        for i, f in enumerate(fr[s]):
            if i in (0, m.N_LINKS - 1):
                out[(s, i)] = _foot_points(f, i, up)
            else:
                out[(s, i)] = st.link_corners(f, i)
    return out


def foot_contact(q, leg: str, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Midpoint of the foot post's lowest line of ``leg``, in the body frame (body level
    unless ``up`` says otherwise), for the leg's snake at joint angles q."""
    lg = LEGS[leg]
    q = _as_q(q, lg.snake)
    rel = m.link_frames(q)
    centre = np.eye(4) if lg.snake == SNAKE_A else B_IN_A
    f = centre @ np.linalg.inv(rel[m.CENTRE_LINK]) @ rel[lg.foot]
    return post_points(f, lg.foot, np.asarray(up, float)).mean(axis=0)


def leg_ik(leg: str, target) -> tuple[float, float, float]:
    """(hip, knee, ankle) angles (rad) that put ``leg``'s post contact (the middle of its
    lowest line, body level) at ``target`` = (x, y, z) in the body frame.

    Raises QuadrupedError when the point is out of reach or needs a joint past its limit.
    """
    lg = LEGS[leg]
    p = np.asarray(target, dtype=float) - lg.hip_position()
    theta = math.atan2(p[1], p[0])
    rho = math.hypot(p[0], p[1])
    u, w = rho - COXA, p[2] + POST_R  # post centre from the knee, in the leg's plane
    d = math.hypot(u, w)
    if d > FEMUR + POST - 1e-9 or d < abs(POST - FEMUR) + 1e-9:
        raise QuadrupedError(f"leg {leg}: foot at {np.round(target, 3).tolist()} is out of "
                             f"reach ({d * 1000:.0f} mm from the knee)")
    gamma = math.atan2(-w, u)  # below horizontal
    beta = math.acos((FEMUR**2 + d * d - POST**2) / (2 * FEMUR * d))
    a = gamma - beta  # femur below horizontal: ankle above the knee-post line
    b = math.atan2(-(w + FEMUR * math.sin(a)), u - FEMUR * math.cos(a))
    hip = theta if lg.front else _wrap(math.pi - theta)
    out = (hip, a, b - a)
    lim = m.JOINT_LIMIT
    for name, v in zip(("hip", "knee", "ankle"), out):
        if abs(v) > lim + 1e-9:
            raise QuadrupedError(f"leg {leg}: {name} {math.degrees(v):.1f} deg is outside "
                                 f"+-{math.degrees(lim):.0f} deg for the foot at "
                                 f"{np.round(target, 3).tolist()}")
    return out


def pose_from_feet(feet: Mapping[str, Sequence[float]], base=None) -> dict[str, np.ndarray]:
    """Joint angles of both snakes (spine 0) putting each leg's foot at feet[leg] (body
    frame); legs not named keep their angles from ``base`` ({snake: q}, default 0)."""
    q = {s: (np.zeros(m.N_JOINTS) if base is None else np.array(base[s], dtype=float))
         for s in SNAKES}
    for leg, target in feet.items():
        lg = LEGS[leg]
        q[lg.snake][list(lg.joints)] = leg_ik(leg, target)
    for s in SNAKES:
        q[s][SPINE] = 0.0
    return q


def mirror(q) -> np.ndarray:
    """snake_b's angles for the pose mirroring snake_a's ``q`` across the joining plane:
    yaw joints negated, pitch joints equal."""
    q = np.array(q, dtype=float)
    q[list(m.YAW_JOINTS)] *= -1.0
    return q


# --- stances --------------------------------------------------------------------------


@dataclass(frozen=True)
class QuadStance:
    stance: str
    body: np.ndarray  # 4x4 world transform of snake_a's link_3 with the ground at z = 0
    contacts: np.ndarray  # (k, 3) world points on the ground (the stance feet's)
    feet: tuple[str, ...]  # legs whose feet touch
    gap: float  # m, the highest a stance foot is above the ground (0 = all touch)
    com: np.ndarray  # world CoM
    stability: st.Stability


def _plane_through(points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    n = _cross(points[1] - points[0], points[2] - points[0])
    k = float(np.linalg.norm(n))
    if k < 1e-12:
        return None
    n /= k
    if n[2] < 0:
        n = -n
    return n, points[0]


def _fit_plane(fr, feet: Sequence[str], up0: np.ndarray, iterations: int = 6):
    """Iterate: the lowest point of each of three feet along -up, the plane through them.

    A flat foot has several lowest points; when the first ones found are in line (e.g.
    three flat feet side by side), the widest triangle of lowest points is taken."""
    up = up0
    res = None
    for _ in range(iterations):
        low, ties = [], []
        for leg in feet:
            lg = LEGS[leg]
            pts = _foot_points(fr[lg.snake][lg.foot], lg.foot, up)
            h = pts @ up
            low.append(pts[np.argmin(h)])
            ties.append(pts[h <= h.min() + 1e-6])
        low = np.array(low)
        if float(np.linalg.norm(_cross(low[1] - low[0], low[2] - low[0]))) < 1e-6:
            best = max(((a, b, c) for a in ties[0] for b in ties[1] for c in ties[2]),
                       key=lambda t: float(np.linalg.norm(_cross(t[1] - t[0], t[2] - t[0]))))
            low = np.array(best)
        res = _plane_through(low)
        if res is None:
            return None
        if float(res[0] @ up) > 1.0 - 1e-12:
            break
        up = res[0]
    return res


def base_for_stance(q_a, q_b, stance: str, xy_yaw: tuple[float, float, float] = (0, 0, 0),
                    tolerance: float = TOLERANCE) -> QuadStance:
    """The body's world transform that rests the quadruped on z = 0 in ``stance``.

    ``four_feet``: the plane under all four feet with every other point above it; when the
    four do not lie in one plane the body rests on the three whose triangle holds the CoM
    (``gap`` says how high the fourth is). ``lift_<leg>``: the plane through the other
    three feet; the lifted foot must not be below it. ``lying``: the body level on its
    lowest points. Any other link below the plane (it would touch the ground) raises
    QuadrupedError, as does a lifted foot below the ground. ``xy_yaw`` places the body
    frame's origin at (x, y) with heading yaw.
    """
    if stance not in STANCES:
        raise ValueError(f"unknown quadruped stance {stance!r}; use one of {list(STANCES)}")
    stance = straight(stance)  # a bent stance rests on the same feet
    q_a, q_b = _as_q(q_a, SNAKE_A), _as_q(q_b, SNAKE_B)
    fr = frames(q_a, q_b)
    up0 = np.array([0.0, 0.0, 1.0])
    if stance == "lying":
        pts = np.vstack(list(support_points(fr, up0).values()))
        plane = (up0, pts[np.argmin(pts[:, 2])])
        candidates = [(plane, ())]
    elif stance == "four_feet":
        legs = tuple(LEGS)
        candidates = [(_fit_plane(fr, tri, up0), tri)
                      for tri in [tuple(x for x in legs if x != skip) for skip in legs]]
    else:
        tri = tuple(x for x in LEGS if x != LIFT_STANCES[stance])
        candidates = [(_fit_plane(fr, tri, up0), tri)]
    masses, link_coms = _link_coms(fr)
    com_local = (masses[:, None] * link_coms).sum(axis=0) / masses.sum()
    best, why = None, "no plane fits"
    for plane, tri in candidates:
        if plane is None:
            continue
        n, p0 = plane
        sp = support_points(fr, n)
        heights = {k: v @ n - p0 @ n for k, v in sp.items()}
        low = {k: float(h.min()) for k, h in heights.items()}
        others = [k for k in sp if k not in FOOT_OF and low[k] < tolerance]
        feet_low = {FOOT_OF[k]: low[k] for k in FOOT_OF}
        if others:
            s, i = others[0]
            why = f"{s} link_{i} would touch the ground ({low[others[0]] * 1000:.1f} mm)"
            if stance != "lying":
                continue
        if stance == "lying":
            touching = [k for k in sp if low[k] < tolerance]
        else:
            below = [leg for leg, h in feet_low.items() if h < -tolerance]
            if below:
                why = (f"foot {below[0]} would be below the ground "
                       f"({feet_low[below[0]] * 1000:.1f} mm)")
                continue
            stance_feet = [x for x in LEGS if stance == "four_feet" or x != LIFT_STANCES[stance]]
            touching = [(LEGS[x].snake, LEGS[x].foot) for x in stance_feet
                        if feet_low[x] < tolerance]
        r = kf._rotation_onto_z(n)
        pts = np.vstack([sp[k][heights[k] < tolerance] for k in touching])
        flat = (r @ (pts - p0).T).T
        c2 = r @ (com_local - p0)
        mg = st.margin(c2[:2], st.convex_hull(flat[:, :2]))
        gap = max([0.0] + [feet_low[x] for x in LEGS
                           if stance == "four_feet" or (stance != "lying"
                                                         and x != LIFT_STANCES[stance])])
        score = (mg > 0, -gap, mg)
        if best is None or score > best[0]:
            best = (score, n, p0, touching, gap)
    if best is None:
        raise QuadrupedError(f"stance {stance}: {why}")
    _, n, p0, touching, gap = best
    t = np.eye(4)
    t[:3, :3] = kf._rotation_onto_z(n)
    t[:3, 3] = -t[:3, :3] @ p0
    x, y, yaw = xy_yaw
    heading = t[:3, 0]
    cur = math.atan2(heading[1], heading[0]) if math.hypot(heading[0], heading[1]) > 1e-6 else 0
    t = m.rot_z(yaw - cur) @ t
    t[:2, 3] = (x, y)
    wfr = {s: [t @ f for f in fr[s]] for s in SNAKES}
    sp = support_points(wfr, np.array([0.0, 0.0, 1.0]))
    pts = np.vstack([sp[k][sp[k][:, 2] < tolerance] for k in touching]) if touching else \
        np.zeros((0, 3))
    com = t[:3, :3] @ com_local + t[:3, 3]
    feet = tuple(sorted(FOOT_OF[k] for k in touching if k in FOOT_OF))
    return QuadStance(stance, t, pts, feet, float(gap), com, st.evaluate(com, pts))


def contacts(q_a, q_b, body: np.ndarray, ground_z: float = 0.0,
             tolerance: float = 0.005) -> dict[tuple[str, int], np.ndarray]:
    """Per (snake, link) touching the ground at the given (e.g. measured) body pose, its
    points within ``tolerance`` of z = ground_z."""
    sp = support_points(frames(q_a, q_b, body), np.array([0.0, 0.0, 1.0]))
    return {k: v[v[:, 2] <= ground_z + tolerance] for k, v in sp.items()
            if (v[:, 2] <= ground_z + tolerance).any()}


def feet_in_contact(q_a, q_b, body: np.ndarray, **kw) -> tuple[str, ...]:
    """Legs whose feet are within tolerance of the ground at the given body pose."""
    return tuple(sorted(FOOT_OF[k] for k in contacts(q_a, q_b, body, **kw) if k in FOOT_OF))


def quadruped_stability(q_a, q_b, base: np.ndarray | None = None, stance: str | None = None,
                        ground_z: float = 0.0, tolerance: float = 0.005) -> st.Stability:
    """CoM, support polygon and static margin of the joined quadruped.

    ``base``: snake_a's link_3 world transform (e.g. measured, for a live publisher); the
    support is then the feet's points within ``tolerance`` of z = ground_z. Without a
    base, the model's resting pose for ``stance`` (default: ``four_feet``) is used.
    """
    if base is None:
        return base_for_stance(q_a, q_b, stance or "four_feet").stability
    pts = [v for k, v in contacts(q_a, q_b, base, ground_z, tolerance).items() if k in FOOT_OF]
    pts = np.vstack(pts) if pts else np.zeros((0, 3))
    return st.evaluate(centre_of_mass(q_a, q_b, base), pts)


# --- static torques -------------------------------------------------------------------


def foot_forces(com: np.ndarray, feet_points: Mapping[str, np.ndarray], weight: float
                ) -> dict[str, float]:
    """Vertical ground reactions (N) at the feet's contact centroids that hold ``weight``
    at ``com``: exact for three feet, the least-squares (smallest) set for four, refit
    on three when one would pull."""
    legs = list(feet_points)
    while True:
        c = np.array([np.asarray(feet_points[x]).reshape(-1, 3).mean(axis=0) for x in legs])
        a = np.vstack([np.ones(len(legs)), c[:, 0], c[:, 1]])
        b = weight * np.array([1.0, com[0], com[1]])
        f = np.linalg.lstsq(a, b, rcond=None)[0]
        if (f >= -1e-9).all() or len(legs) <= 3:
            return dict(zip(legs, f.tolist()))
        legs.pop(int(np.argmin(f)))


def gravity_torques(q_a, q_b, stance: str, pose: QuadStance | None = None
                    ) -> dict[str, np.ndarray]:
    """Static torque (N m) each joint of each snake holds in ``stance`` against gravity.

    The feet's vertical reactions come from :func:`foot_forces`; a joint of a leg side
    (joints 0..2 hold links 0..j, joints 3..6 hold links j+1..7) carries the weight of the
    links beyond it and the reaction on its foot. ``lying``: zeros.
    """
    if stance not in STANDING:
        return {s: np.zeros(m.N_JOINTS) for s in SNAKES}
    pose = pose or base_for_stance(q_a, q_b, stance)
    fr = frames(q_a, q_b, pose.body)
    g = np.array([0.0, 0.0, -9.81])
    sp = support_points(fr, np.array([0.0, 0.0, 1.0]))
    feet_pts = {}
    for leg in pose.feet:
        lg = LEGS[leg]
        pts = sp[(lg.snake, lg.foot)]
        feet_pts[leg] = pts[pts[:, 2] < TOLERANCE]
    forces = foot_forces(pose.com, feet_pts, total_mass() * 9.81)
    out = {}
    masses = np.array(m.link_masses())
    for s in SNAKES:
        coms = np.array([(f @ np.append(m.link_com(i), 1.0))[:3] for i, f in enumerate(fr[s])])
        tau = np.zeros(m.N_JOINTS)
        for j in range(m.N_JOINTS):
            f_child = fr[s][j + 1]
            axis = f_child[:3, 1] if m.JOINT_AXES[j] == "y" else f_child[:3, 2]
            o = f_child[:3, 3]
            side = list(range(0, j + 1)) if j < SPINE else list(range(j + 1, m.N_LINKS))
            mom = _cross(masses[side, None] * (coms[side] - o), g).sum(axis=0)
            for leg, fz in forces.items():
                lg = LEGS[leg]
                if lg.snake == s and lg.foot in side:
                    mom += _cross(feet_pts[leg].mean(axis=0) - o, np.array([0.0, 0.0, fz]))
            tau[j] = float(mom @ axis)
        out[s] = tau
    return out


# --- checking a two-snake keyframe sequence ------------------------------------------


@dataclass
class QuadCheckReport:
    samples: int = 0
    min_margin: float = math.inf  # m, over the standing samples
    min_margin_at: int | None = None
    min_margin_three: float = math.inf  # m, over the samples with a leg lifted
    worst_torque_ratio: float = 0.0
    worst_torque: tuple | None = None  # (snake, joint, keyframe)
    worst_speed_ratio: float = 0.0
    margins: list = field(default_factory=list)  # (t, keyframe, stance, margin)


def _stance_for(before: str | None, after: str | None, end: bool) -> str | None:
    """The stance a sample is checked in: at a keyframe its own; on the way between two
    stances, the one with fewer feet (a lift is checked on three feet from its start),
    bent (spine free) if either end is."""
    if end or before == after:
        return after
    cands = [s for s in (before, after) if s is not None]
    bent = BENT if any(s in BENT_STANCES for s in cands) else ""
    lifts = [straight(s) for s in cands if lifted_leg(s)]
    if lifts:
        return lifts[0] + bent
    # between lying and four feet: standing wherever the feet carry the body
    return "four_feet" + bent if "four_feet" in map(straight, cands) else after


def check_sequence(seq: kf.KeyframeSequence, start: Mapping[str, np.ndarray] | None = None,
                   dt: float = 0.05, min_margin: float = 0.0,
                   start_stance: str | None = "lying", speed_fraction: float = 0.8,
                   torque_fraction: float = 1.0, check_torque: bool = True) -> QuadCheckReport:
    """Check a two-snake sequence before it runs; raise KeyframeCheckError at the first
    failure (keyframe index and reason), as :func:`keyframes.check_sequence` does:

    joint limits (keyframes and samples every ``dt``), the spine joints at 0 whenever the
    quadruped stands (not in the ``_bent`` stances), the servos' speed (``speed_fraction``
    of no-load), the static margin (>= ``min_margin``) of the CoM over the stance's feet
    (four, or the three of a lift, checked from the start of the motion into the lift to
    the end of the motion out of it), no other link on the ground, and the gravity
    torques against the servos' stall torque (``torque_fraction``). Samples on the way
    between ``lying`` and ``four_feet`` are checked standing where the four feet can carry
    the body and skipped where another link still rests on the ground.
    """
    missing = [s for s in SNAKES if s not in seq.snakes]
    if missing:
        raise kf.KeyframeCheckError(0, f"the sequence has no angles for {missing}")
    bad = [s for s in seq.stances() if s is not None and s not in STANCES]
    if bad:
        raise kf.KeyframeCheckError(seq.stances().index(bad[0]),
                                    f"stance {bad[0]} is not a quadruped stance")
    lo, hi = m.joint_limits()
    vmax = m.velocity_limits() * speed_fraction
    effort = m.effort_limits() * torque_fraction
    rep = QuadCheckReport()
    stances = seq.stances()
    prev = None if start is None else {s: np.asarray(start[s], dtype=float) for s in SNAKES}
    t_start = 0.0
    for i, key in enumerate(seq.keyframes):
        q1 = {s: key.q(s) for s in SNAKES}
        q0 = q1 if prev is None else prev
        for s in SNAKES:
            out = np.nonzero((q1[s] < lo - 1e-9) | (q1[s] > hi + 1e-9))[0]
            if out.size:
                j = int(out[0])
                raise kf.KeyframeCheckError(
                    i, f"{s} joint_{j} = {math.degrees(q1[s][j]):.1f} deg is outside its "
                       f"limits [{math.degrees(lo[j]):.0f}, {math.degrees(hi[j]):.0f}] deg")
            speed = np.abs(q1[s] - q0[s]) / key.duration * kf.PEAK_RATE[seq.interpolation]
            ratio = speed / m.velocity_limits()
            rep.worst_speed_ratio = max(rep.worst_speed_ratio, float(ratio.max()))
            over = np.nonzero(speed > vmax)[0]
            if over.size:
                j = int(over[np.argmax(ratio[over])])
                raise kf.KeyframeCheckError(
                    i, f"{s} joint_{j} needs {math.degrees(speed[j]):.0f} deg/s over "
                       f"{key.duration:.3g} s, more than {speed_fraction:.0%} of the servo's "
                       f"{math.degrees(m.velocity_limits()[j]):.0f} deg/s")
        before = start_stance if i == 0 else stances[i - 1]
        n = max(1, int(math.ceil(key.duration / dt)))
        for k in range(1, n + 1):
            s_ = k / n
            t = t_start + s_ * key.duration
            prof = kf.profile(s_, seq.interpolation)
            q = {s: q0[s] + prof * (q1[s] - q0[s]) for s in SNAKES}
            rep.samples += 1
            stance = _stance_for(before, stances[i], k == n)
            if stance not in STANDING:
                continue
            if stance not in BENT_STANCES and any(abs(q[s][SPINE]) > SPINE_TOLERANCE
                                                  for s in SNAKES):
                raise kf.KeyframeCheckError(
                    i, f"stance {stance} with a spine joint (joint_3) "
                       f"{max(abs(math.degrees(q[s][SPINE])) for s in SNAKES):.1f} deg off 0", t)
            try:
                pose = base_for_stance(q[SNAKE_A], q[SNAKE_B], stance)
            except QuadrupedError as e:
                lying_way = "lying" in (before, stances[i]) and k < n
                if lying_way and "would touch the ground" in str(e):
                    continue  # still resting on the body on the way up or down
                raise kf.KeyframeCheckError(i, str(e), t) from None
            mg = pose.stability.margin
            rep.margins.append((t, i, stance, mg))
            if mg < rep.min_margin:
                rep.min_margin, rep.min_margin_at = mg, i
            if lifted_leg(stance):
                rep.min_margin_three = min(rep.min_margin_three, mg)
            if mg < min_margin:
                raise kf.KeyframeCheckError(
                    i, f"static margin {mg * 1000:.1f} mm < {min_margin * 1000:.1f} mm in "
                       f"stance {stance} (CoM outside the support polygon)", t)
            if check_torque:
                tau = gravity_torques(q[SNAKE_A], q[SNAKE_B], stance, pose)
                for s in SNAKES:
                    r = np.abs(tau[s]) / m.effort_limits()
                    j = int(np.argmax(r))
                    if r[j] > rep.worst_torque_ratio:
                        rep.worst_torque_ratio, rep.worst_torque = float(r[j]), (s, j, i)
                    if abs(tau[s][j]) > effort[j]:
                        raise kf.KeyframeCheckError(
                            i, f"{s} joint_{j} must hold {abs(tau[s][j]):.2f} N m against "
                               f"gravity, more than its servo's {effort[j]:.2f} N m", t)
        prev = q1
        t_start += key.duration
    return rep


def trajectory_points(seq: kf.KeyframeSequence, snake: str, start=None,
                      dt: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(time_from_start (n,), positions (n, 7)) of ``snake`` for a JointTrajectory that
    plays ``seq`` from ``start`` (the setpoint the follower holds when it begins).

    A linear sequence is exact with one point per keyframe (the trajectory follower
    interpolates positions-only points linearly); other profiles are sampled every dt.
    """
    if seq.interpolation == "linear":
        times = seq.times()
    else:
        times = np.arange(dt, seq.duration + 1e-9, dt)
        times = np.unique(np.concatenate([times, seq.times()]))
    pos = np.array([seq.sample(float(t), start, snake) for t in times])
    return np.asarray(times, dtype=float), pos


def resolve_stance(q_a, q_b, tolerance: float = TOLERANCE) -> QuadStance | None:
    """The stance the joined quadruped rests in at these joint angles (for a live
    publisher that does not know which leg is up): among the standing stances whose
    feet all reach the ground (gap within ``tolerance``), the one with the body most
    level; None when none fits."""
    best, best_tilt = None, math.inf
    for stance in STANDING:
        try:
            pose = base_for_stance(q_a, q_b, stance)
        except (QuadrupedError, ValueError):
            continue
        if pose.gap > tolerance:
            continue
        tilt = math.acos(min(1.0, max(-1.0, float(pose.body[2, 2]))))
        if tilt < best_tilt - 1e-9:
            best, best_tilt = pose, tilt
    return best
