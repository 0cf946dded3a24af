"""Odometry from what the robot itself knows (no ROS, no ground truth): planar poses
(x, y, yaw) in the ``odom`` frame.

- Snakes (:class:`SnakeOdometry`): the calibrated displacement per gait cycle
  (``config/drive.yaml``, :mod:`requbis_ros.core.drive`) integrated over the gait's phase:
  the pose advances by the cycle's (dx, dy, dyaw) times the fraction of a cycle played.
  The base is the snake's *virtual chassis* (:func:`snake_chassis`): the mass-weighted
  mean of the links' centres and the body's principal axis seen from above, from foot A
  towards foot B (Rollinson and Choset, "Virtual chassis for snake robots", IROS 2011),
  computed from the joint angles alone; link_3's own heading swings with the wave.
- Legged modes (:class:`LegOdometry`): the feet that stand on the ground do not move; the
  body's pose is the rigid planar motion that keeps them where they were put down,
  from the measured joint angles (forward kinematics) and which feet stand (the gait's
  stance, which the planner knows). A foot that lands is put where the kinematics says it
  is; a foot that lifts is forgotten.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from . import model as m

_MASSES = np.array(m.link_masses())


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def compose(pose, delta) -> np.ndarray:
    """Pose (x, y, yaw) moved by ``delta`` = (dx, dy, dyaw) given in its own frame."""
    x, y, yaw = (float(v) for v in pose)
    dx, dy, dth = (float(v) for v in delta)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, yaw + dth])


def relative(a, b) -> np.ndarray:
    """Pose b in the frame of pose a: (dx, dy, dyaw)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], wrap(b[2] - a[2])])


def se2_exp(twist) -> np.ndarray:
    """The relative pose (dx, dy, dyaw) reached by moving with the constant body twist
    (vx, vy, wz) for a unit of time (an arc of constant curvature)."""
    vx, vy, w = (float(v) for v in twist)
    if abs(w) < 1e-9:
        return np.array([vx, vy, w])
    s, c = math.sin(w), math.cos(w)
    return np.array([(s * vx - (1 - c) * vy) / w, ((1 - c) * vx + s * vy) / w, w])


def se2_log(pose) -> np.ndarray:
    """The constant body twist that reaches the relative pose (dx, dy, dyaw) in a unit of
    time: the inverse of :func:`se2_exp` (|dyaw| < pi)."""
    x, y, w = (float(v) for v in pose)
    if abs(w) < 1e-9:
        return np.array([x, y, w])
    s, c = math.sin(w), math.cos(w)
    k = w / (2 * (1 - c))
    return np.array([k * (s * x + (1 - c) * y), k * (-(1 - c) * x + s * y), w])


def chassis_of_points(points, masses=_MASSES) -> np.ndarray:
    """(x, y, yaw) of the virtual chassis of the links' centres ``points`` (8, 3): the
    mass-weighted mean of their x, y and the direction of their principal axis, the
    sign chosen to point from the first point towards the last (foot A to foot B)."""
    pts = np.asarray(points, dtype=float)[:, :2]
    w = np.asarray(masses, dtype=float)
    c = (w[:, None] * pts).sum(axis=0) / w.sum()
    d = pts - c
    cov = (w[:, None] * d).T @ d
    vals, vecs = np.linalg.eigh(cov)
    axis = vecs[:, int(np.argmax(vals))]
    if float(axis @ (pts[-1] - pts[0])) < 0:
        axis = -axis
    return np.array([c[0], c[1], math.atan2(axis[1], axis[0])])


def snake_chassis(q, base: np.ndarray | None = None) -> np.ndarray:
    """The virtual chassis (x, y, yaw) of a snake at joint angles q, with link_0's world
    transform ``base`` (default identity: the chassis in link_0's frame, seen along
    link_0's z)."""
    frames = m.link_frames(q, base)
    pts = np.array([(f @ np.append(m.link_com(i), 1.0))[:3] for i, f in enumerate(frames)])
    return chassis_of_points(pts)


class SnakeOdometry:
    """Dead reckoning of a snake from the gait it plays: :meth:`advance` with the cycles
    played since the last call and the calibrated per-cycle motion (dx, dy, dyaw: the
    chassis' pose after one cycle in its frame at the cycle's start) of the gait then in
    force (:attr:`requbis_ros.core.drive.SnakePlan.per_cycle`).

    Within a cycle the pose moves along the arc of constant curvature that ends at the
    cycle's (dx, dy, dyaw) (:func:`se2_log`): exact at whole cycles, a model between."""

    def __init__(self, pose=(0.0, 0.0, 0.0)):
        self.pose = np.asarray(pose, dtype=float).copy()
        self.distance = 0.0  # m travelled (path length of the model)

    def advance(self, cycles: float, per_cycle) -> np.ndarray:
        """Move by ``cycles`` (may be negative: the wave runs backwards) of a gait whose
        whole cycle moves the chassis by ``per_cycle`` = (dx, dy, dyaw) in its frame."""
        twist = se2_log(per_cycle) * float(cycles)
        self.pose = compose(self.pose, se2_exp(twist))
        self.distance += float(math.hypot(twist[0], twist[1]))  # the arc's length
        return self.pose.copy()


def fit_planar(local: np.ndarray, world: np.ndarray) -> tuple[float, np.ndarray]:
    """The rigid planar motion (yaw, t) with R(yaw) local + t closest to ``world`` (least
    squares, Kabsch in 2-D) for k >= 1 point pairs; with one point the yaw is None."""
    local, world = np.asarray(local, float)[:, :2], np.asarray(world, float)[:, :2]
    cl, cw = local.mean(axis=0), world.mean(axis=0)
    a, b = local - cl, world - cw
    s = float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum())
    c = float((a * b).sum())
    yaw = math.atan2(s, c) if len(local) > 1 and abs(s) + abs(c) > 1e-12 else None
    th = 0.0 if yaw is None else yaw
    r = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return yaw, cw - r @ cl


class LegOdometry:
    """Leg odometry of a legged agent (module doc).

    ``feet(q) -> {foot: (x, y, z) in the base frame}`` gives the foot contact points from
    the measured joint angles (``q`` as the caller keeps it, e.g. {snake: angles});
    ``yaw_of(q, planted)`` optionally gives the base's yaw relative to a planted foot's
    frame when a single foot stands (a flat foot fixes the yaw; a point foot does not),
    as (foot, yaw of the base in that foot's frame).

    :meth:`update` each tick with the measured joint angles and the names of the feet on
    the ground. With two or more planted feet the base pose is the least-squares rigid
    motion keeping them where they were put down; with one, the position follows that
    foot and the yaw follows the foot's frame (``foot_yaw``) or stays."""

    def __init__(self, feet, pose=(0.0, 0.0, 0.0), foot_yaw=None):
        self._feet = feet
        self._foot_yaw = foot_yaw
        self.pose = np.asarray(pose, dtype=float).copy()
        self.world: dict[str, np.ndarray] = {}  # planted foot -> its world (x, y)
        self.world_yaw: dict[str, float] = {}  # planted foot -> its frame's world yaw
        self.distance = 0.0
        self._last = self.pose.copy()

    def _to_world(self, pose, pts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        r = np.array([[c, -s], [s, c]])
        return {k: r @ np.asarray(v, float)[:2] + pose[:2] for k, v in pts.items()}

    def update(self, q, planted: Sequence[str]) -> np.ndarray:
        pts = self._feet(q)
        planted = [f for f in planted if f in pts]
        kept = [f for f in planted if f in self.world]
        yaws = self._foot_yaw(q) if self._foot_yaw is not None else {}
        if len(kept) >= 2:
            yaw, t = fit_planar(np.array([pts[f] for f in kept]),
                                np.array([self.world[f] for f in kept]))
            self.pose = np.array([t[0], t[1], self.pose[2] + wrap(yaw - self.pose[2])])
        elif len(kept) == 1:
            f = kept[0]
            yaw = self.pose[2]
            if f in yaws and f in self.world_yaw:
                yaw = self.world_yaw[f] - yaws[f]  # foot's world yaw minus its yaw in base
                yaw = self.pose[2] + wrap(yaw - self.pose[2])
            c, s = math.cos(yaw), math.sin(yaw)
            r = np.array([[c, -s], [s, c]])
            xy = self.world[f] - r @ np.asarray(pts[f], float)[:2]
            self.pose = np.array([xy[0], xy[1], yaw])
        # feet that lifted are forgotten; feet that landed are put where they are now
        w = self._to_world(self.pose, pts)
        self.world = {f: (self.world[f] if f in self.world else w[f]) for f in planted}
        self.world_yaw = {f: (self.world_yaw[f] if f in self.world_yaw else
                              self.pose[2] + yaws[f]) for f in planted if f in yaws}
        self.distance += float(np.hypot(*(self.pose[:2] - self._last[:2])))
        self._last = self.pose.copy()
        return self.pose.copy()


# --- the quadruped and the biped ---------------------------------------------------------


def seq_stance(seq, t: float, start_stance: str | None = None) -> tuple[str | None, str | None]:
    """(stance the motion at time t comes from, stance it goes to) of a keyframe sequence;
    equal when holding or moving within one stance."""
    i, s = seq.locate(min(max(t, 0.0), seq.duration))
    stances = seq.stances()
    before = start_stance if i == 0 else stances[i - 1]
    before = stances[i] if before is None else before
    return (stances[i], stances[i]) if s >= 1.0 else (before, stances[i])


def quad_planted(before: str | None, after: str | None) -> tuple[str, ...]:
    """The legs standing while the quadruped moves from stance ``before`` to ``after``:
    a leg lifted at either end is off the ground (it lifts from the start of the motion
    into its lift and lands at the end of the motion out of it)."""
    from . import quadruped as qd

    up = {qd.lifted_leg(before), qd.lifted_leg(after)} - {None}
    if qd.straight(before) == "lying" or qd.straight(after) == "lying":
        return ()
    return tuple(leg for leg in qd.LEGS if leg not in up)


def quad_feet(q) -> dict[str, np.ndarray]:
    """Foot contact points of the four legs in the quadruped's base frame (the middle of
    the hips, :data:`quad_turn.BASE_IN_BODY`) from ``q`` = {snake: joint angles}."""
    from . import quad_turn as qt
    from . import quadruped as qd

    off = np.array([qt.BASE_IN_BODY[0], qt.BASE_IN_BODY[1], 0.0])
    return {leg: qd.foot_contact(q[lg.snake], leg) - off for leg, lg in qd.LEGS.items()}


class QuadOdometry(LegOdometry):
    """Leg odometry of the joined quadruped's base (:func:`quad_feet`): ``update(q,
    planted)`` with q = {snake: measured joint angles} and the standing legs
    (:func:`quad_planted` of the gait's stances)."""

    def __init__(self, pose=(0.0, 0.0, 0.0)):
        super().__init__(quad_feet, pose)
