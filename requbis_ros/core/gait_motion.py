"""Joint motion of a snake gait over time: velocities, speed limits, blends, trajectory points.

No ROS here (numpy only); :mod:`requbis_ros.gait_node` is the thin ROS wrapper.

A gait is played by its phase ``tau`` (gait time, s), which advances by ``speed * dt``:
the joint angles are ``gait.angles(tau)`` and the joint velocities ``speed *
gait_velocities(gait, tau)``. A speed change re-anchors tau, so positions never jump.

Starting from rest or switching gait, a :class:`SnakeMotion` first blends from the current
state (position, velocity) to the gait's state at a chosen phase with one cubic Hermite
segment whose duration keeps every joint under its velocity limit and inside its joint
limits; the gait then continues from that phase. All times are absolute (node clock, s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .gaits import MODIFIED_JOINTS, SinusoidGait, terminal_modifier
from .model import N_JOINTS, joint_limits, velocity_limits

BLEND_FRACTION = 0.5  # share of the velocity limit the blend's distance term may use
BLEND_MIN_TIME = 0.2  # s, shortest blend
BLEND_MAX_TIME = 30.0  # s, longest blend


def modifier_derivative(phi):
    """d terminal_modifier / d phi, by central difference of gaits.terminal_modifier.

    Differentiating the one definition (rather than a copy of its formula) keeps this in
    step with it; the modifier is smooth (|2/3 cos phi| <= 2/3), so the error is ~1e-10.
    """
    h = 1e-6
    if np.ndim(phi) == 0:  # the gait node's case, at every trajectory point: no numpy
        return (terminal_modifier(float(phi) + h) - terminal_modifier(float(phi) - h)) / (2 * h)
    tm = np.vectorize(terminal_modifier, otypes=[float])
    return (tm(np.asarray(phi, dtype=float) + h) - tm(np.asarray(phi, dtype=float) - h)) / (2 * h)


def gait_velocities(gait, tau: float) -> np.ndarray:
    """d angles / d tau (rad per s of gait time) at gait time tau; analytic. A gait other
    than a SinusoidGait (a keyframes.CycleGait) gives its own ``velocities``."""
    if not isinstance(gait, SinusoidGait):
        return gait.velocities(tau)
    dq = np.zeros(N_JOINTS)
    s = gait.direction
    for n in range(1, N_JOINTS - 1):
        if n % 2 == 0:
            dq[n] = gait.ax * gait.wx * math.cos(gait.wx * tau + s * n * gait.dx)
        else:
            x = gait.wy * tau + s * n * gait.dy + gait.phi
            dq[n] = gait.ay * gait.wy * math.cos(x)
            if gait.modifier and n in MODIFIED_JOINTS:
                dq[n] *= modifier_derivative(gait.ay * math.sin(x))
    return dq


def peak_velocities(gait: SinusoidGait, samples: int = 4096) -> np.ndarray:
    """Peak |d angle / d tau| of every joint over the gait (speed 1).

    Each joint's motion depends on one phase variable x (its sinusoid's argument), so the
    peak is a maximum over x in [0, 2 pi), independent of the gait's other frequency.
    Unmodified joints peak at |A w|; modified joints are sampled densely. Another gait (a
    keyframes.CycleGait) is sampled densely over its period.
    """
    if not isinstance(gait, SinusoidGait):
        taus = np.linspace(0.0, gait.period(), samples, endpoint=False)
        return np.max(np.abs([gait.velocities(t) for t in taus]), axis=0)
    peak = np.zeros(N_JOINTS)
    x = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
    for n in range(1, N_JOINTS - 1):
        if n % 2 == 0:
            peak[n] = abs(gait.ax * gait.wx)
        elif gait.modifier and n in MODIFIED_JOINTS:
            dphi = gait.ay * gait.wy * np.cos(x)
            peak[n] = float(np.max(np.abs(modifier_derivative(gait.ay * np.sin(x)) * dphi)))
        else:
            peak[n] = abs(gait.ay * gait.wy)
    return peak


def max_speed(gait: SinusoidGait, vlim: np.ndarray | None = None) -> tuple[float, int]:
    """Largest speed whose peak joint velocities stay within ``vlim`` (default the servos').

    Returns (speed, limiting joint index); (inf, -1) for a gait that does not move.
    """
    vlim = velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
    peak = peak_velocities(gait)
    best, joint = math.inf, -1
    for j in range(N_JOINTS):
        if peak[j] > 0.0 and vlim[j] / peak[j] < best:
            best, joint = vlim[j] / peak[j], j
    return best, joint


def hermite(p0, v0, p1, v1, duration: float, t):
    """Cubic Hermite from (p0, v0) at t=0 to (p1, v1) at t=duration: (positions, velocities).

    ``t`` may be a scalar or a 1-D array (then the results have a leading time axis).
    """
    p0, v0, p1, v1 = (np.asarray(a, dtype=float) for a in (p0, v0, p1, v1))
    s = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)[..., None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    pos = h00 * p0 + h10 * duration * v0 + h01 * p1 + h11 * duration * v1
    d00 = 6 * s**2 - 6 * s
    d10 = 3 * s**2 - 4 * s + 1
    d01 = -d00
    d11 = 3 * s**2 - 2 * s
    vel = (d00 * p0 + d01 * p1) / duration + d10 * v0 + d11 * v1
    return pos, vel


def hermite_peak_velocity(p0, v0, p1, v1, duration: float) -> np.ndarray:
    """Exact peak |velocity| of each joint over a Hermite segment (a quadratic in s)."""
    p0, v0, p1, v1 = (np.asarray(a, dtype=float) for a in (p0, v0, p1, v1))
    d = (p0 - p1) / duration
    a = 6 * d + 3 * v0 + 3 * v1
    b = -6 * d - 4 * v0 - 2 * v1
    c = v0
    peak = np.maximum(np.abs(c), np.abs(a + b + c))
    with np.errstate(divide="ignore", invalid="ignore"):
        sv = np.where(a != 0.0, -b / (2 * a), -1.0)
    inside = (sv > 0.0) & (sv < 1.0)
    vertex = np.abs(a * sv**2 + b * sv + c)
    return np.where(inside, np.maximum(peak, vertex), peak)


@dataclass(frozen=True)
class Blend:
    start: float  # absolute time, s
    duration: float
    p0: np.ndarray
    v0: np.ndarray
    p1: np.ndarray
    v1: np.ndarray

    @property
    def end(self) -> float:
        return self.start + self.duration

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Before ``start`` a blend from rest holds its start (a gait started ahead)."""
        if t < self.start and not np.any(self.v0):
            return self.p0.copy(), np.zeros_like(self.p0)
        return hermite(self.p0, self.v0, self.p1, self.v1, self.duration, t - self.start)


def _within(pos: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(pos >= lo) and np.all(pos <= hi))


def plan_blend(p0, v0, p1, v1, vlim=None, fraction: float = BLEND_FRACTION,
               min_time: float = BLEND_MIN_TIME) -> tuple[float, np.ndarray, np.ndarray]:
    """Duration (and the end-point velocities used) of a blend that respects the limits.

    The first guess gives the distance term 1.5 |d| / T (the Hermite's peak from rest to
    rest) ``fraction`` of each joint's velocity limit; the duration then grows until the
    exact peak velocity is within the limits. If the segment would leave the joint limits
    (a boundary velocity pointing outwards), the velocities are dropped, first at the start,
    then at both ends: a rest-to-rest Hermite is monotone, so it stays between p0 and p1.
    Returns (duration, v0_used, v1_used).
    """
    vlim = velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
    lo, hi = joint_limits()
    p0, v0, p1, v1 = (np.asarray(a, dtype=float) for a in (p0, v0, p1, v1))
    zero = np.zeros_like(p0)
    dist = np.abs(p1 - p0)
    guess = max(min_time, float(np.max(1.5 * dist / (fraction * vlim))))
    for a, b in ((v0, v1), (zero, v1), (zero, zero)):
        duration = guess
        while duration <= BLEND_MAX_TIME:
            if np.all(hermite_peak_velocity(p0, a, p1, b, duration) <= vlim):
                break
            duration *= 1.2
        else:
            continue
        pos, _ = hermite(p0, a, p1, b, duration, np.linspace(0.0, duration, 201))
        if _within(pos, lo, hi):
            return duration, a, b
    raise ValueError("no blend within the velocity and joint limits")  # pragma: no cover


def nearest_phase(gait: SinusoidGait, pose, vlim=None, samples: int = 64) -> float:
    """Gait time tau in one period whose pose is quickest to reach from ``pose``."""
    period = gait.period()
    if not math.isfinite(period):
        return 0.0
    vlim = velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
    pose = np.asarray(pose, dtype=float)
    taus = np.linspace(0.0, period, samples, endpoint=False)
    cost = [float(np.max(np.abs(gait.angles(t) - pose) / vlim)) for t in taus]
    return float(taus[int(np.argmin(cost))])


class SnakeMotion:
    """The commanded motion of one snake playing one gait (after an optional blend).

    ``state(t)`` gives the commanded (positions, velocities) at absolute time t.
    """

    def __init__(self, name: str, gait: SinusoidGait, speed: float, now: float,
                 p0, v0, tau0: float | None = None, vlim=None):
        self.name = name
        self.gait = gait
        self.vlim = velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
        self.speed = float(speed)
        p0 = np.asarray(p0, dtype=float)
        tau0 = nearest_phase(gait, p0, self.vlim) if tau0 is None else float(tau0)
        self._blend_to(now, p0, np.asarray(v0, dtype=float), tau0)

    def _blend_to(self, now: float, p0: np.ndarray, v0: np.ndarray, tau0: float) -> None:
        p1 = self.gait.angles(tau0)
        v1 = self.speed * gait_velocities(self.gait, tau0)
        duration, v0u, v1u = plan_blend(p0, v0, p1, v1, self.vlim)
        # if plan_blend had to end at rest (v1u = 0), the gait's velocity steps up from 0
        # after the blend; positions stay continuous
        self.blend: Blend | None = Blend(now, duration, p0, v0u, p1, v1u)
        self.t_anchor = now + duration
        self.tau_anchor = tau0
        self.t_grid = now  # where the points are sampled from (:func:`grid_ns`)

    def tau(self, t: float) -> float:
        return self.tau_anchor + self.speed * (t - self.t_anchor)

    def blending(self, t: float) -> bool:
        return self.blend is not None and t < self.blend.end

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.blending(t):
            return self.blend.state(t)
        tau = self.tau(t)
        return self.gait.angles(tau), self.speed * gait_velocities(self.gait, tau)

    def set_speed(self, speed: float, now: float) -> None:
        """Change the speed from ``now`` on; positions stay continuous."""
        if self.blending(now):
            # re-plan the blend from the current state to the same target phase
            p, v = self.state(now)
            tau0 = self.tau_anchor
            self.speed = float(speed)
            self._blend_to(now, p, v, tau0)
            return
        self.tau_anchor = self.tau(now)
        self.t_anchor = self.t_grid = now
        self.speed = float(speed)
        self.blend = None

    def shift(self, dt: float) -> None:
        """Move the plan by dt in time (after a clock jump)."""
        self.t_anchor += dt
        self.t_grid += dt
        if self.blend is not None:
            b = self.blend
            self.blend = Blend(b.start + dt, b.duration, b.p0, b.v0, b.p1, b.v1)

    def points(self, now: float, horizon: float, step: float):
        """(first, offsets, positions, velocities) over ``horizon`` s on the plan's grid
        (:func:`grid_points`): ``first`` its point at or before ``now`` (ns of this clock),
        ``offsets`` the points' ns after it."""
        return sample_on_grid(self.state, now, self.t_grid, horizon, step)


def sample_on_grid(state, now: float, anchor: float, horizon: float, step: float):
    """(first, offsets, positions, velocities) of ``state(t) -> (positions, velocities)``
    at the times :func:`grid_points` gives: what every stream's message carries."""
    first, offsets, at = grid_points(now, anchor, horizon, step)
    states = [state(t) for t in at]
    return first, offsets, np.array([p for p, _ in states]), np.array([v for _, v in states])


def grid_points(now: float, anchor: float, horizon: float, step: float):
    """Sampling times of a stream's message at ``now``: (first, offsets, times). ``first``:
    the point of the grid ``anchor + k * step`` (k >= 0) last at or before now (the anchor
    when now lies before it) in whole nanoseconds of the clock; ``offsets``: ns after it,
    every ``step`` over ``horizon``; ``times``: first + offsets in s. Sums of whole
    nanoseconds give the points two messages share the same times (and so the same values)
    to the last bit, and the driver sums a stamp and its points the same way
    (:func:`requbis_ros.core.trajectory.point_times`): what it plays does not depend on
    when each message was sent or arrived."""
    k = max(0, math.floor((now - anchor) / step + 1e-9))
    step_ns = round(step * 1e9)
    first = round(anchor * 1e9) + k * step_ns
    offsets = step_ns * np.arange(max(1, int(math.floor(horizon / step + 1e-9))) + 1)
    return first, offsets, (first + offsets) * 1e-9


def check_within_limits(positions) -> None:
    """Raise ValueError if any position is outside model.joint_limits()."""
    lo, hi = joint_limits()
    pos = np.asarray(positions, dtype=float)
    bad = np.argwhere((pos < lo) | (pos > hi) | ~np.isfinite(pos))
    if bad.size:
        p, j = (int(x) for x in bad[0])
        raise ValueError(f"point {p}: joint {j} = {pos[p, j]:.4f} rad outside the joint limits")


# --- legged gaits: keyframe cycles on one clock for one or both snakes ----------------

LEGGED_REST_STANCES = ("both_feet", "four_feet")  # double support: a gait may stop there
LEGGED_START_TOLERANCE = math.radians(5.0)  # how far from a rest pose a legged gait starts
LEGGED_BLEND_FRACTION = 0.25  # share of the velocity limit a legged gait's blend may use


@dataclass(frozen=True)
class LeggedGait:
    """A legged gait for one or more snakes: an optional ``entry`` sequence played once
    from ``start`` (the stance the gait starts in), then ``cycle`` over and over (its last
    keyframe is where it starts and ends). Two-snake sequences are keyed by the roles in
    ``roles`` (snake name -> key in the sequences; a single-snake one uses DEFAULT_SNAKE).
    Gait time tau runs from 0 at ``start``. It may stop (and restart) only at the end of a
    keyframe whose stance is double support (``rest_times``), where the model has checked
    that it stands."""

    name: str
    cycle: "object"  # keyframes.KeyframeSequence
    start: Mapping[str, np.ndarray]  # snake -> pose at tau = 0
    roles: Mapping[str, str]  # snake -> key of its angles in the sequences
    entry: "object" = None  # keyframes.KeyframeSequence | None

    @property
    def snakes(self) -> tuple[str, ...]:
        return tuple(self.roles)

    def _entry_duration(self) -> float:
        return self.entry.duration if self.entry is not None else 0.0

    def period(self) -> float:
        return self.cycle.duration

    def _locate(self, tau: float):
        """(sequence, time in it, start pose of its first segment per snake)."""
        e = self._entry_duration()
        if tau < e:
            return self.entry, tau, self.start
        t = (tau - e) % self.period()
        last = self.cycle.keyframes[-1]
        return self.cycle, t, {s: last.q(k) for s, k in self.roles.items()}

    def angles(self, snake: str, tau: float) -> np.ndarray:
        seq, t, starts = self._locate(tau)
        return seq.sample(t, starts[snake], self.roles[snake])

    def velocities(self, snake: str, tau: float) -> np.ndarray:
        from .keyframes import profile_rate

        seq, t, starts = self._locate(tau)
        i, s = seq.locate(t)
        k = self.roles[snake]
        q0 = starts[snake] if i == 0 else seq.keyframes[i - 1].q(k)
        kfm = seq.keyframes[i]
        return profile_rate(s, seq.interpolation) / kfm.duration * (kfm.q(k) - q0)

    def rest_times(self, until: float) -> list[float]:
        """Gait times in [0, until] at which it stands in double support."""
        out = [0.0]
        t = 0.0
        if self.entry is not None:
            for kfm in self.entry.keyframes:
                t += kfm.duration
                if kfm.stance in LEGGED_REST_STANCES:
                    out.append(t)
        base = t
        ends = np.cumsum([k.duration for k in self.cycle.keyframes])
        rest = [float(e) for e, k in zip(ends, self.cycle.keyframes)
                if k.stance in LEGGED_REST_STANCES]
        n = 0
        while base + n * self.period() <= until:
            out += [base + n * self.period() + r for r in rest if base + n * self.period() + r
                    <= until]
            n += 1
        return sorted(set(out))

    def nearest_rest(self, poses: Mapping[str, np.ndarray]) -> tuple[float, float]:
        """(tau, worst joint distance in rad) of the rest pose nearest to ``poses``, over
        the entry and one cycle."""
        best = (0.0, math.inf)
        for tau in self.rest_times(self._entry_duration() + self.period()):
            d = max(float(np.max(np.abs(self.angles(s, tau) - np.asarray(poses[s], float))))
                    for s in self.snakes)
            if d < best[1] - 1e-9:
                best = (tau, d)
        return best


class LeggedMotion:
    """A LeggedGait played on one clock for all its snakes: a short rest-to-rest blend
    from the present poses into the rest pose nearest to them, then the gait at
    ``speed`` (at most 1: the keyframes' checked timing). :meth:`stop_at_rest` ends it at
    the next rest pose; after ``end`` it holds there."""

    def __init__(self, gait: LeggedGait, speed: float, now: float,
                 poses: Mapping[str, np.ndarray], vlim=None):
        if not 0.0 < speed <= 1.0:
            raise ValueError(f"speed of a legged gait must be in (0, 1], got {speed:g}")
        tau0, dist = gait.nearest_rest(poses)
        if dist > LEGGED_START_TOLERANCE:
            raise ValueError(f"{', '.join(gait.snakes)} not in a pose of {gait.name}: the "
                             f"nearest is {math.degrees(dist):.1f} deg away (at most "
                             f"{math.degrees(LEGGED_START_TOLERANCE):.0f})")
        self.gait, self.speed = gait, float(speed)
        vlim = velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
        self.p0 = {s: np.asarray(poses[s], dtype=float).copy() for s in gait.snakes}
        self.p1 = {s: gait.angles(s, tau0) for s in gait.snakes}
        # rest to rest, linear in time: peak speed = distance / duration
        self.blend_time = max(0.05, max(float(np.max(np.abs(self.p1[s] - self.p0[s]) /
                                                     (LEGGED_BLEND_FRACTION * vlim)))
                                        for s in gait.snakes))
        self.t0, self.tau0 = float(now), tau0
        self.end: float | None = None  # absolute time it stops (holds) at, once stopping

    def tau(self, t: float) -> float:
        return self.tau0 + self.speed * max(0.0, t - self.t0 - self.blend_time)

    def state(self, snake: str, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.end is not None and t > self.end:
            t = self.end
            hold = True
        else:
            hold = False
        dt = t - self.t0
        if dt < self.blend_time:
            s = max(0.0, dt) / self.blend_time
            v = (self.p1[snake] - self.p0[snake]) / self.blend_time
            return self.p0[snake] + s * (self.p1[snake] - self.p0[snake]), \
                (np.zeros_like(v) if hold or dt < 0 else v)
        tau = self.tau(t)
        vel = self.speed * self.gait.velocities(snake, tau)
        return self.gait.angles(snake, tau), (np.zeros_like(vel) if hold else vel)

    def shift(self, dt: float) -> None:
        """Move the plan by dt in time (after a clock jump)."""
        self.t0 += dt
        if self.end is not None:
            self.end += dt

    def set_speed(self, speed: float, now: float) -> None:
        """Play on at ``speed`` from ``now`` (the gait time stays continuous)."""
        if not 0.0 < speed <= 1.0:
            raise ValueError(f"speed of a legged gait must be in (0, 1], got {speed:g}")
        if now > self.t0 + self.blend_time:
            self.tau0 = self.tau(now)
            self.t0 = now - self.blend_time
        self.speed = float(speed)

    def stop_at_rest(self, now: float) -> float:
        """Stop at the next rest pose at or after ``now``; returns that absolute time."""
        if self.end is not None:
            return self.end
        start = self.t0 + self.blend_time
        if now <= start:
            self.end = start
            return self.end
        tau_now = self.tau(now)
        horizon = tau_now + self.gait.period() + 1e-6
        rest = [r for r in self.gait.rest_times(horizon) if r >= tau_now - 1e-9]
        self.end = start + (rest[0] - self.tau0) / self.speed
        return self.end

    def points(self, snake: str, now: float, horizon: float, step: float):
        """(first, offsets, positions, velocities) of ``snake`` on the plan's grid, as
        :meth:`SnakeMotion.points`."""
        return sample_on_grid(lambda t: self.state(snake, t), now, self.t0, horizon, step)
