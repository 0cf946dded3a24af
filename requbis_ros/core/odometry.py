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
from dataclasses import dataclass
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


def se2_log_many(poses) -> np.ndarray:
    """:func:`se2_log` of every row of ``poses`` (..., 3), vectorised."""
    p = np.asarray(poses, dtype=float)
    x, y, w = p[..., 0], p[..., 1], p[..., 2]
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    s, c = np.sin(ws), np.cos(ws)
    k = ws / (2 * (1 - c))
    vx = np.where(small, x, k * (s * x + (1 - c) * y))
    vy = np.where(small, y, k * (-(1 - c) * x + s * y))
    return np.stack([vx, vy, w], axis=-1)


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


# --- how uncertain the odometry is (nav_msgs/Odometry's covariances) ---------------------

UNOBSERVED = 1e6  # variance of an axis a planar odometry does not estimate (z, roll, pitch)
FLOOR = 1e-12  # variance of an estimated axis before anything moved (not exactly known 0)
# What the joint encoders resolve of a pose: the AX-12A's step (300 deg over 1024, the
# coarser of the two servos; backends/dxl_protocol.py), a uniform error of +-1/2 step,
# over a lever of half the snake (foot to centre link) for x and y.
ENCODER_STEP = math.radians(300.0) / 1024  # rad
ENCODER_POSE_VAR = ((m.TERMINAL_LINK + 3 * m.NORMAL_LINK) ** 2 * ENCODER_STEP ** 2 / 12,
                    ENCODER_STEP ** 2 / 12)  # (m^2 each of x and y, rad^2 yaw)


@dataclass(frozen=True)
class NoiseRates:
    """Random-walk rates of a planar odometry's error: the variance of x and of y grows
    by ``xy_per_m`` m^2 per metre driven and ``xy_per_rad`` m^2 per radian turned, the
    yaw's by ``yaw_per_m`` rad^2 per metre and ``yaw_per_rad`` rad^2 per radian;
    ``source`` says where the numbers come from."""

    xy_per_m: float = 0.0
    xy_per_rad: float = 0.0
    yaw_per_m: float = 0.0
    yaw_per_rad: float = 0.0
    source: str = ""

    def __post_init__(self):
        for f in ("xy_per_m", "xy_per_rad", "yaw_per_m", "yaw_per_rad"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"noise rate {f} = {v!r}: not a finite number >= 0")


def _diag6(values) -> list[float]:
    out = [0.0] * 36
    for i, v in enumerate(values):
        out[7 * i] = float(v)
    return out


class OdometryCovariance:
    """The covariance of a planar odometry's pose and twist under a random-walk model
    (:class:`NoiseRates`): every motion adds to the pose's variance in proportion to its
    length and its turn, from the odometry's start (x and y alike, so the estimate does
    not depend on the frame; no cross terms). :meth:`add` each step of the pose; the rates
    may change between steps (a snake that stands up as a biped). 6x6 row-major over
    (x, y, z, roll, pitch, yaw), z, roll and pitch :data:`UNOBSERVED`."""

    def __init__(self):
        self.distance = 0.0  # m driven since the start
        self.angle = 0.0  # rad turned (either way) since the start
        self.var_xy = 0.0  # m^2, each of x and y
        self.var_yaw = 0.0  # rad^2
        self._step = (0.0, 0.0)  # the last step's (variance xy, yaw) added

    def add(self, before, after, rates: NoiseRates) -> None:
        """The pose moved from ``before`` to ``after`` (x, y, yaw; yaw unwrapped or not)."""
        d = relative(before, after)
        ds, da = float(math.hypot(d[0], d[1])), abs(float(d[2]))
        self.distance += ds
        self.angle += da
        vxy = rates.xy_per_m * ds + rates.xy_per_rad * da
        vyaw = rates.yaw_per_m * ds + rates.yaw_per_rad * da
        self.var_xy += vxy
        self.var_yaw += vyaw
        self._step = (vxy, vyaw)

    def pose(self) -> list[float]:
        """pose.covariance: 36 numbers, row-major."""
        xy, yaw = max(self.var_xy, FLOOR), max(self.var_yaw, FLOOR)
        return _diag6((xy, xy, UNOBSERVED, UNOBSERVED, UNOBSERVED, yaw))

    def twist(self, dt: float) -> list[float]:
        """twist.covariance of a twist that is the last step's motion over ``dt`` s: the
        random walk's variance of that step plus that of two poses read through the
        encoders (:data:`ENCODER_POSE_VAR`, also at rest), / dt^2 (vx, vy, wz; vz, wx, wy
        unobserved). Without an interval (the first message) no velocity is measured."""
        if not dt > 0:
            xy = yaw = UNOBSERVED
        else:
            xy, yaw = ((v + 2 * e) / (dt * dt) for v, e in zip(self._step, ENCODER_POSE_VAR))
        return _diag6((xy, xy, UNOBSERVED, UNOBSERVED, UNOBSERVED, yaw))


# The legged agents' rates: their worst measured course (docs/drive.md, "Odometry
# covariances"), a planar error e after a path s of the odometry at 10 Hz (the sway
# included: what OdometryCovariance sums) giving e^2 / 2 / s on each axis, a yaw error
# after an angle turned the yaw's.
QUAD_NOISE = NoiseRates(
    xy_per_m=0.12 ** 2 / 2 / 0.96, yaw_per_rad=math.radians(7.6) ** 2 / (math.pi / 2),
    source="the quadruped's worst course through the stack (2026-12-16 run 1): 120 mm off "
           "after a path of 0.96 m, yaw 7.6 deg off after a 90 deg turn in place")
BIPED_NOISE = NoiseRates(
    xy_per_m=0.0077 ** 2 / 2 / 0.126, yaw_per_rad=math.radians(5.2) ** 2 / math.radians(237),
    source="the biped's bench course with the slip correction (2026-12-20, bench_drive "
           "bench --only biped --runs 2): at worst 7.7 mm off after 126 mm of odometry "
           "path, yaw 5.2 deg off after 237 deg turned")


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

    ``feet(q) -> {foot: (x, y, z) in the base frame}`` gives the feet's contact points from
    the measured joint angles (``q`` as the caller keeps it, e.g. {snake: angles}).
    ``foot_yaw(q) -> {foot: yaw of the foot's frame in the base frame}`` (optional) lets a
    single standing flat foot carry the yaw. ``rolling(q) -> {foot: (direction (2,) in the
    base frame, angle rad, radius m)}`` (optional) models a rounded foot that rolls without
    slipping: its contact point moves along the ground by radius x the change of the
    angle since it landed, along the direction (the quadruped's foot posts).

    :meth:`update` each tick with the measured joint angles and the names of the feet on
    the ground. With two or more standing feet the base pose is the least-squares rigid
    motion keeping them where they were put down (moved by their rolling); with one, the
    position follows that foot and the yaw follows its frame (``foot_yaw``) or stays."""

    def __init__(self, feet, pose=(0.0, 0.0, 0.0), foot_yaw=None, rolling=None):
        self._feet = feet
        self._foot_yaw = foot_yaw
        self._rolling = rolling
        self.pose = np.asarray(pose, dtype=float).copy()
        self.world: dict[str, np.ndarray] = {}  # standing foot -> world (x, y) at landing
        self.world_yaw: dict[str, float] = {}  # standing foot -> its frame's world yaw
        self._roll0: dict[str, tuple] = {}  # standing foot -> (world direction, angle, r)
        self.distance = 0.0
        self._last = self.pose.copy()

    def _rot(self, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s], [s, c]])

    def _where(self, f: str, rolls: Mapping) -> np.ndarray:
        """Where standing foot f's contact is now: where it landed, rolled since."""
        if f not in self._roll0 or f not in rolls:
            return self.world[f]
        d, a0, r = self._roll0[f]
        return self.world[f] + r * (rolls[f][1] - a0) * d

    def update(self, q, planted: Sequence[str]) -> np.ndarray:
        pts = self._feet(q)
        planted = [f for f in planted if f in pts]
        kept = [f for f in planted if f in self.world]
        yaws = self._foot_yaw(q) if self._foot_yaw is not None else {}
        rolls = self._rolling(q) if self._rolling is not None else {}
        if len(kept) >= 2:
            yaw, t = fit_planar(np.array([pts[f] for f in kept]),
                                np.array([self._where(f, rolls) for f in kept]))
            self.pose = np.array([t[0], t[1], self.pose[2] + wrap(yaw - self.pose[2])])
        elif len(kept) == 1:
            f = kept[0]
            yaw = self.pose[2]
            if f in yaws and f in self.world_yaw:
                yaw = self.world_yaw[f] - yaws[f]  # the foot's world yaw minus its yaw in base
                yaw = self.pose[2] + wrap(yaw - self.pose[2])
            xy = self._where(f, rolls) - self._rot(yaw) @ np.asarray(pts[f], float)[:2]
            self.pose = np.array([xy[0], xy[1], yaw])
        # feet that lifted are forgotten; feet that landed are put where they are now
        r = self._rot(self.pose[2])
        for f in [f for f in self.world if f not in planted]:
            self.world.pop(f)
            self.world_yaw.pop(f, None)
            self._roll0.pop(f, None)
        for f in planted:
            if f in self.world:
                continue
            self.world[f] = r @ np.asarray(pts[f], float)[:2] + self.pose[:2]
            if f in yaws:
                self.world_yaw[f] = self.pose[2] + yaws[f]
            if f in rolls:
                d, a, rad = rolls[f]
                self._roll0[f] = (r @ np.asarray(d, float), float(a), float(rad))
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


def quad_rolling(q) -> dict[str, tuple]:
    """Per leg, how its rounded foot post rolls (:class:`LegOdometry`'s ``rolling``): the
    post is a cylinder of radius quadruped.POST_R across the foot (axis = the foot link's
    y); rolling by an angle a about its axis moves the contact by POST_R x a along
    axis x z on the ground."""
    from . import quadruped as qd

    out = {}
    for leg, lg in qd.LEGS.items():
        rel = m.link_frames(np.asarray(q[lg.snake], float))
        centre = np.eye(4) if lg.snake == qd.SNAKE_A else qd.B_IN_A
        f = centre @ np.linalg.inv(rel[m.CENTRE_LINK]) @ rel[lg.foot]
        a = f[:3, 1] / np.linalg.norm(f[:3, 1])
        u = np.cross(a, [0.0, 0.0, 1.0])
        x = f[:3, 0]
        out[leg] = (u[:2] / max(np.linalg.norm(u[:2]), 1e-9),
                    math.atan2(-float(x[2]), float(x @ u)), qd.POST_R)
    return out


class QuadOdometry(LegOdometry):
    """Leg odometry of the joined quadruped's base (:func:`quad_feet`, the posts rolling
    as :func:`quad_rolling` says): ``update(q, planted)`` with q = {snake: measured joint
    angles} and the standing legs (:func:`quad_planted` of the gait's stances).
    ``rolling=False`` treats the contacts as fixed points (for comparison)."""

    def __init__(self, pose=(0.0, 0.0, 0.0), rolling: bool = True):
        super().__init__(quad_feet, pose, rolling=quad_rolling if rolling else None)


FOOT_CENTRE = m.TERMINAL_LINK / 2.0  # m from the ankle along the foot's x, to its middle


def _biped_feet_planar(q) -> np.ndarray:
    """Foot B's planar pose (x, y, yaw) in foot A's ground frame (foot A's link frame
    turned half round x: z up; the standing feet's link z axes point down)."""
    rel = m.link_frames(np.asarray(q, float))[m.N_LINKS - 1]
    return np.array([rel[0, 3], -rel[1, 3], -math.atan2(rel[1, 0], rel[0, 0])])


def biped_base(foot_a, foot_b) -> np.ndarray:
    """The biped's base (x, y, yaw) from its feet's planar poses (link frames' origins =
    the ankles, yaw of their x axes): the middle of the feet's centres, y from foot A's
    centre towards foot B's (REP 103 left; the sidestep walks that way), x forward."""
    ca = compose(foot_a, (-FOOT_CENTRE, 0.0, 0.0))[:2]
    cb = compose(foot_b, (FOOT_CENTRE, 0.0, 0.0))[:2]
    y = cb - ca
    mid = (ca + cb) / 2
    return np.array([mid[0], mid[1], math.atan2(y[1], y[0]) - math.pi / 2])


@dataclass(frozen=True)
class BipedSlip:
    """What the world does beyond the biped's leg odometry in one drive gait (the feet
    pivot and slip more than the kinematics sees), as factors on the odometry's motion:
    ``yaw`` = world yaw per cycle / odometry yaw per cycle; ``translation`` and
    ``heading``: the world's planar displacement per cycle is the odometry's scaled by
    ``translation`` and turned by ``heading`` (rad; least squares over the calibration's
    cycles, the displacements as complex numbers: the pivots push the turn's drift
    sideways too); ``drift``: the yaw the world adds in a
    gait that does not turn (the twisting walk, the sidestep), in rad per second of gait
    time (the gait's own clock: played at speed factor s, s seconds a second). Measured
    in the DIRECT world by ``python -m requbis_ros.bench_drive calibrate`` into
    config/drive.yaml (``biped:``), read by :class:`requbis_ros.core.drive.Calibration`.
    The default corrects nothing."""

    yaw: float = 1.0
    translation: float = 1.0
    drift: float = 0.0
    heading: float = 0.0

    def __post_init__(self):
        for name, what, within, text in (
                ("yaw", "factor", lambda v: 0.0 < v <= 5.0, "(0, 5]"),
                ("translation", "factor", lambda v: 0.0 < v <= 5.0, "(0, 5]"),
                ("drift", "rad/s", lambda v: abs(v) <= 0.1, "[-0.1, 0.1]"),
                ("heading", "rad", lambda v: abs(v) <= math.pi / 2, "[-pi/2, pi/2]")):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not math.isfinite(v) or not within(v):
                order = f"{name} {what} {v!r}" if what == "factor" else f"{name} {v!r} {what}"
                raise ValueError(f"biped slip {order}: not a number in {text}")


NO_SLIP = BipedSlip()


def apply_slip(pose, raw_before, raw_after, slip: BipedSlip, gait_dt: float = 0.0) -> np.ndarray:
    """``pose`` moved by the raw odometry's motion from ``raw_before`` to ``raw_after``
    (in raw_before's frame), its translation scaled by ``slip.translation`` and turned by
    ``slip.heading``, its turn (unwrapped) scaled by ``slip.yaw``, plus ``slip.drift`` x
    ``gait_dt`` (s of gait time)."""
    d = relative(raw_before, raw_after)
    d[2] = float(raw_after[2]) - float(raw_before[2])
    c, s = math.cos(slip.heading), math.sin(slip.heading)
    k = slip.translation
    return compose(pose, (k * (c * d[0] - s * d[1]), k * (s * d[0] + c * d[1]),
                          slip.yaw * d[2] + slip.drift * float(gait_dt)))


class BipedOdometry:
    """Leg odometry of a biped (module doc): the pose of the *anchor* foot (the one
    standing, or of two standing the one that landed last) is known in ``odom``; the other
    foot's from the joint angles (forward kinematics); the base (:func:`biped_base`)
    from both. ``update(q, stance, slip, gait_dt)`` with the plan's stance (``foot_a``,
    ``foot_b`` or ``both_feet``), the calibrated :class:`BipedSlip` of the gait being
    played (default none) and the gait time played since the last update (for its
    drift). The turn in place lets an unloading foot pivot in double support
    (:mod:`biped_turn`): anchoring on the foot that landed last follows the one that does
    not. ``raw`` is the kinematics' pose; ``pose`` integrates its motion tick by tick,
    scaled by the slip factors (:func:`apply_slip`)."""

    def __init__(self, q0, base=(0.0, 0.0, 0.0)):
        rel = _biped_feet_planar(q0)
        base0 = biped_base(np.zeros(3), rel)  # the base with foot A at the origin
        # foot A's pose that puts the base at ``base``
        self.anchor = "a"
        self.anchor_pose = compose(np.asarray(base, float), relative(base0, np.zeros(3)))
        self.pose = np.asarray(base, float).copy()
        self.raw = self.pose.copy()
        self._last_single: str | None = None

    def feet(self, q) -> tuple[np.ndarray, np.ndarray]:
        """World planar poses of foot A and foot B now."""
        rel = _biped_feet_planar(q)
        if self.anchor == "a":
            return self.anchor_pose, compose(self.anchor_pose, rel)
        inv = relative(rel, np.zeros(3))  # foot A in foot B's ground frame
        return compose(self.anchor_pose, inv), self.anchor_pose

    def update(self, q, stance: str | None, slip: BipedSlip | None = None,
               gait_dt: float = 0.0) -> np.ndarray:
        fa, fb = self.feet(q)
        # the foot that stands alone is the anchor; in double support the one that stood
        # alone last (the other has just landed: it is put where it is and becomes the
        # anchor)
        if stance == "foot_a" and self.anchor != "a":
            self.anchor, self.anchor_pose = "a", fa
        elif stance == "foot_b" and self.anchor != "b":
            self.anchor, self.anchor_pose = "b", fb
        elif stance == "both_feet" and self._last_single is not None:
            landed = "b" if self._last_single == "foot_a" else "a"
            if self.anchor != landed:
                self.anchor, self.anchor_pose = landed, (fb if landed == "b" else fa)
        if stance in ("foot_a", "foot_b"):
            self._last_single = stance
        fa, fb = self.feet(q)
        base = biped_base(fa, fb)
        base[2] = self.raw[2] + wrap(base[2] - self.raw[2])
        slip = NO_SLIP if slip is None else slip
        if slip == NO_SLIP and np.array_equal(self.pose, self.raw):
            self.pose = base.copy()  # never corrected: the kinematics' pose as it is
        else:
            self.pose = apply_slip(self.pose, self.raw, base, slip, gait_dt)
        self.raw = base
        return self.pose.copy()
