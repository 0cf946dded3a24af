"""Joint trajectories: validation and execution, as ros2_control's joint_trajectory_controller.

No ROS here: the driver node converts trajectory_msgs/JointTrajectory into plain arrays
(:func:`message_arrays` does it from the message's fields, sizes first) and calls
:func:`parse_trajectory` with its clock's ``now``, then :meth:`TrajectoryFollower.set`, and
samples the :class:`TrajectoryFollower` every control tick.

Semantics:
- ``start`` is the absolute start time (s); the driver maps a zero header stamp to now.
- Points have strictly increasing ``time_from_start`` (the first may be 0).
- The segment from the setpoint held at ``start`` to the first point is interpolated
  over the first point's time_from_start; later segments between consecutive points.
- Positions only: linear interpolation. Positions and velocities on every point: cubic
  Hermite, so the velocities are met at the points.
- After the last point the last position is held.
- A new trajectory replaces the running one from its own start time on (a late one: from
  its arrival, below), and any queued one that would take over at or after it; joints it
  does not name keep the setpoint they had when it took over. Several trajectories may
  arrive between two samples: each takes over at its own time, in order.

Stamps, judged against the driver's clock ``now`` when the trajectory arrives (as
joint_trajectory_controller does, with two differences named below):
- it ends (stamp + last time_from_start) before now: refused (JTC: "ends in the past");
- it starts more than ``max_ahead`` (default :data:`MAX_AHEAD`, 10 s) after now: refused
  (JTC queues it, in silence). A wall-clock stamp sent to a driver on sim time lies about
  1.7e9 s ahead; the reason says so;
- it started before now and ends after, with points already past (at or before now): it
  is sampled on its own curve from ``now`` on, as JTC does (its times kept as sent, on
  its stamp: the setpoints it gives do not depend on when it arrived, so a stream of
  messages on one curve plays the same motion however late each comes), when the
  setpoint held then lies within what the joints' velocity limits cover in
  :data:`CATCH_UP` (50 ms) of where that curve is at now; else
  :meth:`TrajectoryFollower.set` refuses it (a 4 s trajectory stamped 1 s ago would
  otherwise jump at the servos' full speed). A stream a little late (a gait node's,
  stamped with its own now, its messages on one curve) is taken seamlessly, however soon
  its next point comes;
- it started before now with no point past: it takes over at ``now`` from the setpoint
  held then into its first point, refused when that move needs more than the velocity
  limits in the time left.

Speeds (unlike JTC, which leaves them to the hardware): a trajectory with a point velocity,
or a segment between two of its points (linear: its mean speed; Hermite: its exact peak),
faster than a joint's velocity limit by more than :data:`SPEED_TOLERANCE` is refused by
:meth:`TrajectoryFollower.set` (a Hermite through one pose with velocities of 50 rad/s
whipped the joints at the servos' full speed until it left the joint limits). The move
into the first point of a trajectory that starts now (a zero stamp, say) is judged from
where the joints are measured, not from the setpoint (a hold of the measured pose starts
there, whatever the setpoint), allowing :data:`CATCH_UP` for the pose's age: a first point
at 0 s far from the joints would make them jump at the servos' full speed. One queued
for later is judged from the nearer of where the joints are and the setpoint it will take
over from (stamped 0.5 s ahead, a first point at 0 s 1.5 rad away jumped).

Sizes are checked first and in linear time (more joint names than the driver has, more
than ``max_points`` points, rows of the wrong length), and a refusal never echoes
unbounded input (:mod:`requbis_ros.core.echo`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from .echo import show_list
from .gait_motion import hermite_peak_velocity

MAX_AHEAD = 10.0  # s a stamp may lie ahead of the driver's clock
MAX_POINTS = 10_000  # points in one trajectory (100 s at 100 Hz)
CATCH_UP = 0.05  # s a late trajectory may take to join its own curve, at the velocity limits
SPEED_TOLERANCE = 0.05  # a point or segment may exceed a joint's velocity limit by this share
MAX_NS_STAMP = 9.0e9  # s: a stamp this large is summed in seconds (int64 nanoseconds end)
CLOCKS_APART = 1.0e6  # s: a stamp this far from the clock is of another clock (sim vs wall)


class TrajectoryError(ValueError):
    """A trajectory that must be refused; the message says why."""


@dataclass(frozen=True)
class Trajectory:
    joints: tuple[int, ...]  # indices into the driver's joint list
    points_at: np.ndarray  # (n_points,) absolute time of each point, s (see point_times)
    positions: np.ndarray  # (n_points, n_joints_named)
    velocities: np.ndarray | None  # same shape, or None
    start: float  # when it takes over, s: its stamp, or the clock on arrival for a late one
    #               (the move from the setpoint held then into its first point starts here)
    late: float = 0.0  # s its stamp lay before the clock when it arrived (its part skipped)
    skipped: int = 0  # points of the message at or before now (not replayed)
    joined: np.ndarray | None = None  # where its own curve is at ``start`` (when skipped)

    @property
    def end(self) -> float:
        return float(self.points_at[-1])

    @property
    def times(self) -> np.ndarray:
        """Each point's time after ``start``."""
        return self.points_at - self.start


def point_times(stamp: float, times) -> np.ndarray:
    """Absolute times of points ``times`` after ``stamp``, summed in whole nanoseconds (as
    the message carries them): two messages of one stream, stamped at two points of its
    grid, give their shared points the same times to the last bit, so the setpoints
    sampled between them do not depend on which message is playing."""
    times = np.asarray(times, dtype=float)
    if not abs(stamp) < MAX_NS_STAMP:  # (no clock to judge it against: kept as it is)
        return stamp + times
    return (round(stamp * 1e9) + np.round(times * 1e9).astype(np.int64)) * 1e-9


def message_arrays(joint_names: Sequence[str], points, max_points: int = MAX_POINTS):
    """(joint_names, times, positions, velocities) as plain lists from a JointTrajectory's
    ``joint_names`` and ``points`` (each with ``time_from_start.sec / .nanosec``,
    ``positions``, ``velocities``, ``accelerations``, ``effort``; duck-typed, no ROS
    import), refusing (TrajectoryError) a message of more than ``max_points`` points
    before converting any, a point with efforts (the servos take positions and moving
    speeds; joint_trajectory_controller refuses them too) and accelerations that are not
    one finite number per joint. Accelerations are not followed (the segments are linear,
    or cubic Hermite with velocities)."""
    if len(points) > max_points:
        raise TrajectoryError(f"{len(points)} points, more than the {max_points} a trajectory "
                              f"may have")
    k = len(joint_names)
    for i, p in enumerate(points):
        if len(p.effort):
            raise TrajectoryError(f"point {i} has efforts: this driver commands positions "
                                  "(and moving speeds) only; send no efforts")
        acc = p.accelerations
        if len(acc) and (len(acc) != k or not np.all(np.isfinite(np.asarray(acc, float)))):
            raise TrajectoryError(f"point {i}: accelerations must be {k} finite numbers (one "
                                  f"per joint) or none, got {show_list(list(acc))}")
    times = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points]
    return (list(joint_names), times, [p.positions for p in points],
            [p.velocities for p in points])


def parse_trajectory(
    known_joints: Sequence[str],
    lower: Sequence[float],
    upper: Sequence[float],
    joint_names: Sequence[str],
    times: Sequence[float],
    positions: Sequence[Sequence[float]],
    velocities: Sequence[Sequence[float]] | None,
    start: float,
    *,
    now: float | None = None,
    max_ahead: float = MAX_AHEAD,
    max_points: int = MAX_POINTS,
) -> Trajectory:
    """Check a trajectory completely and return it, or raise TrajectoryError.

    ``start``: its absolute start (the driver maps a zero stamp to ``now``). ``now``: the
    driver's clock when it arrived; with it the stamp is judged (module doc), without it
    (None) it is not. Sizes first, each check linear in the message's size."""
    n_known = len(known_joints)
    if len(joint_names) == 0:
        raise TrajectoryError("no joint names")
    if len(joint_names) > n_known:
        raise TrajectoryError(f"{len(joint_names)} joint names, more than this driver's "
                              f"{n_known} joints")
    if len(times) == 0:
        raise TrajectoryError("no points")
    if len(times) > max_points:
        raise TrajectoryError(f"{len(times)} points, more than the {max_points} a trajectory "
                              f"may have")
    index = {n: i for i, n in enumerate(known_joints)}
    unknown = [n for n in joint_names if not isinstance(n, str) or n not in index]
    if unknown:
        raise TrajectoryError(
            f"unknown joint names {show_list(unknown)}; this driver has {list(known_joints)}"
        )
    seen: set[str] = set()
    dup: list[str] = []
    for n in joint_names:
        if n in seen and n not in dup:
            dup.append(n)
        seen.add(n)
    if dup:
        raise TrajectoryError(f"duplicate joint names {sorted(dup)}")
    k = len(joint_names)
    t = np.asarray(times, dtype=float)
    if not np.all(np.isfinite(t)):
        raise TrajectoryError("non-finite time_from_start")
    if t[0] < 0.0:
        raise TrajectoryError(f"point 0 has negative time_from_start {t[0]:.6g} s")
    bad = np.nonzero(np.diff(t) <= 0.0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise TrajectoryError(
            f"time_from_start does not increase at point {i} ({t[i - 1]:.6g} s then {t[i]:.6g} s)"
        )
    pos = _matrix("positions", positions, len(t), k)
    if pos is None:
        raise TrajectoryError("every point needs positions")
    vel = _matrix("velocities", velocities, len(t), k) if velocities is not None else None
    joints = tuple(index[n] for n in joint_names)
    lo = np.asarray(lower, dtype=float)[list(joints)]
    hi = np.asarray(upper, dtype=float)[list(joints)]
    outside = np.argwhere((pos < lo) | (pos > hi))
    if outside.size:
        p, j = (int(x) for x in outside[0])
        raise TrajectoryError(
            f"point {p}: {joint_names[j]} = {pos[p, j]:.4f} rad is outside its limits "
            f"[{lo[j]:.4f}, {hi[j]:.4f}] rad"
        )
    if not math.isfinite(start):
        raise TrajectoryError("non-finite start time")
    at = point_times(start, t)
    if now is None or start >= now:
        if now is not None and start - now > max_ahead:
            raise TrajectoryError(
                f"its stamp {start:.3f} s lies {start - now:.3f} s ahead of the driver's clock "
                f"({now:.3f} s), more than the {max_ahead:g} s allowed"
                + (_clocks_hint(start, now) or "; stamp it nearer (or 0: start at once)"))
        return Trajectory(joints, at, pos, vel, float(start))
    end = float(at[-1])
    if end < now:
        raise TrajectoryError(
            f"it ends in the past: stamp {start:.3f} s + {t[-1]:.3f} s ends {now - end:.3f} s "
            f"before the driver's clock ({now:.3f} s)"
            + (_clocks_hint(start, now) or "; stamp it now (or 0: start at once)"))
    # points at or before now are past: a point that falls on now exactly (a stream's
    # message late by a whole number of its points) is where its curve is now, joined as
    # such; as "the next point, 0 s away" any rounding between it and the setpoint held
    # would need an infinite speed (a fresh-clone run refused a keyframe stream so)
    first = int(np.searchsorted(at, now, side="right"))  # first point after now
    tr = Trajectory(joints, at, pos, vel, float(now), late=float(now - start), skipped=first)
    if first > 0:  # points past: sampled on its own curve, on its own times, from now on
        return replace(tr, joined=_interpolate(tr, pos[0], now))
    return tr  # no point past: the move into its first point starts now, on the time left


def _clocks_hint(stamp: float, now: float) -> str:
    if abs(stamp - now) < CLOCKS_APART:
        return ""
    if stamp > now:
        return ("; a wall-clock stamp sent to a driver on sim time? (stamp 0 starts at once, "
                "or stamp with the sim's /clock)")
    return ("; a sim-time stamp sent to a driver on the wall clock? (stamp 0 starts at once, "
            "or stamp with the driver's clock)")


def _matrix(what: str, rows, n_points: int, k: int) -> np.ndarray | None:
    """Rows of per-point values; None when every row is empty (field not used). Lengths
    first (no copy of a row that is too long)."""
    if len(rows) != n_points:
        raise TrajectoryError(f"{what}: {len(rows)} rows for {n_points} points")
    lengths = [len(r) for r in rows]
    if not any(lengths):
        return None
    for i, n in enumerate(lengths):
        if n != k:
            raise TrajectoryError(f"point {i}: {n} {what} for {k} joints")
    try:
        a = np.asarray([list(r) for r in rows], dtype=float)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{what}: values that are not numbers") from None
    if not np.all(np.isfinite(a)):
        p, j = (int(x) for x in np.argwhere(~np.isfinite(a))[0])
        one = {"positions": "position", "velocities": "velocity"}[what]
        raise TrajectoryError(f"point {p}: non-finite {one} for joint {j}")
    return a


class TrajectoryFollower:
    """Setpoints for every joint from the running trajectory (see module doc).

    ``velocity_limits`` (rad/s per joint, optional): a trajectory that started before the
    driver's clock is refused by :meth:`set` when the move from the held setpoint into
    its first point still to come would need more; ``joint_names`` name the joints in
    that refusal."""

    def __init__(self, initial: Sequence[float], velocity_limits: Sequence[float] | None = None,
                 joint_names: Sequence[str] | None = None):
        self._hold = np.asarray(initial, dtype=float).copy()
        self._active: Trajectory | None = None
        self._seed: np.ndarray | None = None  # setpoints of the named joints at its start
        self._queue: list[Trajectory] = []  # not started yet, by start time
        self._vmax = None if velocity_limits is None else np.asarray(velocity_limits, float)
        self._names = list(joint_names) if joint_names is not None else None

    @property
    def active(self) -> Trajectory | None:
        return self._active

    def hold(self, positions: Sequence[float]) -> None:
        """Drop any trajectory and hold these positions."""
        self._hold = np.asarray(positions, dtype=float).copy()
        self._active = None
        self._queue = []

    def set(self, traj: Trajectory, measured: Sequence[float] | None = None,
            now: float | None = None) -> None:
        """Queue ``traj``; it takes over at its start time (see :meth:`sample`). Raises
        TrajectoryError, changing nothing, for a trajectory faster than the velocity limits
        (see the module doc: Speeds), one that started before the clock (``traj.late``)
        whose move from the setpoint held at its start into its first point would exceed
        them, or one whose first point lies farther from where the joints are
        (``measured``, NaN where not known; for one queued for later, from the nearer of
        that and the setpoint it takes over from) than the limits cover in its time plus
        CATCH_UP."""
        if self._vmax is not None:
            self._check_speeds(traj)
            if traj.late > 0.0:
                self._check_catch_up(traj)
            elif measured is not None and now is not None:
                self._check_first_move(traj, np.asarray(measured, dtype=float), now)
        self._queue = [t for t in self._queue if t.start < traj.start] + [traj]

    def _setpoint_at(self, t: float) -> np.ndarray:
        """The setpoint at time ``t`` as :meth:`sample` will give it, the queue played."""
        hold, active, seed = self._hold, self._active, self._seed
        for q in self._queue:
            if q.start >= t:  # set() drops these
                break
            hold = _evaluate(hold, active, seed, q.start)
            active, seed = q, hold[list(q.joints)].copy()
        return _evaluate(hold, active, seed, t)

    def _check_first_move(self, traj: Trajectory, measured: np.ndarray, now: float) -> None:
        """The move into the first point, from where the joints are (one that starts now)
        or, for one queued for later, from the nearer of that and the setpoint it will
        take over from (a review: a first point at 0 s, 1.5 rad away, stamped 0.5 s ahead
        jumped)."""
        j = list(traj.joints)
        q = measured[j]
        p1, t1 = traj.positions[0], float(traj.points_at[0] - traj.start)
        gap = np.where(np.isfinite(q), np.abs(p1 - q), np.inf)
        if traj.start - now > CATCH_UP:
            gap = np.minimum(gap, np.abs(p1 - self._setpoint_at(traj.start)[j]))
        gap = np.where(np.isfinite(gap), gap, 0.0)
        need = gap / (t1 + CATCH_UP)
        vmax = self._vmax[list(traj.joints)]
        ratio = need / vmax
        j = int(np.argmax(ratio))
        if ratio[j] > 1.0 + SPEED_TOLERANCE:
            raise TrajectoryError(
                f"its first point, {t1:.3f} s after its start, lies {gap[j]:.3g} rad from "
                f"where {self._joint_name(traj.joints[j])} is: reaching it needs "
                f"{need[j]:.3g} rad/s, more than its limit {vmax[j]:.3g} rad/s; give the "
                "first point more time (or start from where the joints are)")

    def _check_speeds(self, traj: Trajectory) -> None:
        vmax = self._vmax[list(traj.joints)]
        p, v = traj.positions, traj.velocities
        dt = np.diff(traj.points_at)[:, None]
        checks = []
        if v is not None:
            checks.append(("a point's velocity", np.abs(v), 0))
        if len(p) > 1:
            seg = (np.abs(np.diff(p, axis=0)) / dt if v is None else
                   hermite_peak_velocity(p[:-1], v[:-1], p[1:], v[1:], dt))
            checks.append(("the move between two points", seg, 1))
        for what, speed, nxt in checks:
            ratio = speed / vmax
            if ratio.max() > 1.0 + SPEED_TOLERANCE:
                i, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
                at = f"point {i}" + (f" to {i + 1}" if nxt else "")
                raise TrajectoryError(
                    f"{what} ({at}) needs {speed[i, j]:.3g} rad/s on "
                    f"{self._joint_name(traj.joints[j])}, more than its limit "
                    f"{vmax[j]:.3g} rad/s")

    def _joint_name(self, joint: int) -> str:
        return self._names[joint] if self._names else f"joint {joint}"

    def _check_catch_up(self, traj: Trajectory) -> None:
        p0 = self._setpoint_at(traj.start)[list(traj.joints)]  # when traj takes over
        vmax = self._vmax[list(traj.joints)]
        if traj.joined is not None:
            # a stream's next message: the present setpoint lies on (or near) its curve;
            # what counts is how far it is from where the curve is now, not how soon the
            # next point comes (a few ms after now, on a stream a little late)
            need = np.abs(traj.joined - p0) / CATCH_UP
            what = (f"where it would be now lies {{gap:.3g}} rad from the present setpoint: "
                    f"joining it within {CATCH_UP:g} s")
        else:  # no point past: the move into its first point, on what is left of its time
            p1, t1 = traj.positions[0], float(traj.points_at[0] - traj.start)
            if traj.velocities is None:
                need = np.abs(p1 - p0) / t1 if t1 > 0 else np.where(p1 == p0, 0.0, math.inf)
            else:
                need = hermite_peak_velocity(p0, np.zeros_like(p0), p1, traj.velocities[0],
                                             t1) if t1 > 0 else np.where(p1 == p0, 0.0, math.inf)
            what = f"reaching its first point in {t1:.3f} s from the present setpoint"
        over = np.nonzero(need > vmax)[0]
        if over.size:
            j = int(over[np.argmax(need[over] / vmax[over])])
            name = self._joint_name(traj.joints[j])
            gap = float(abs(traj.joined[j] - p0[j])) if traj.joined is not None else 0.0
            raise TrajectoryError(
                f"it started {traj.late:.3f} s before the driver's clock ({traj.skipped} "
                f"point(s) past); {what.format(gap=gap)} needs {need[j]:.3g} rad/s on {name}, "
                f"more than its limit {vmax[j]:.3g} rad/s; stamp it now (or 0: start at once)")

    def sample(self, now: float) -> np.ndarray:
        while self._queue and now >= self._queue[0].start:
            traj = self._queue.pop(0)
            current = self._evaluate(traj.start)
            self._hold = current.copy()
            self._active = traj
            self._seed = current[list(traj.joints)].copy()
        return self._evaluate(now)

    def done(self, now: float) -> bool:
        return not self._queue and (self._active is None or now >= self._active.end)

    def _evaluate(self, now: float) -> np.ndarray:
        return _evaluate(self._hold, self._active, self._seed, now)


def _evaluate(hold: np.ndarray, tr: Trajectory | None, seed, now: float) -> np.ndarray:
    out = hold.copy()
    if tr is None:
        return out
    out[list(tr.joints)] = _interpolate(tr, seed, now)
    return out


def _interpolate(tr: Trajectory, seed: np.ndarray, t: float) -> np.ndarray:
    """The setpoints of ``tr`` at absolute time ``t`` (``seed``: those it took over from)."""
    times, pos = tr.points_at, tr.positions
    if t >= times[-1]:
        return pos[-1].copy()
    i = int(np.searchsorted(times, t, side="right"))  # segment ends at point i
    if i == 0 and t <= tr.start:
        return seed.copy()
    t0 = tr.start if i == 0 else times[i - 1]
    p0 = seed if i == 0 else pos[i - 1]
    p1 = pos[i]
    h = times[i] - t0
    s = (t - t0) / h
    if tr.velocities is None:
        return p0 + s * (p1 - p0)
    v0 = np.zeros_like(p0) if i == 0 else tr.velocities[i - 1]
    v1 = tr.velocities[i]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1
