"""A way down from every standing or walking pose, planned and checked on the model (no ROS).

The mode manager lays a biped down with ``biped_to_snake`` and the joined quadruped with
``quadruped_to_snakes``. Both start with a short move into their first keyframe, which
the model accepts only from near a resting stance: from the middle of a step (one foot
in the air, or the CoM over one foot) that move would pull the CoM out of the support
polygon (issue 10, case 4: "static margin -0.7 mm" from a mid-step pose, and nothing else
brought the biped down). :class:`WayDown` plans from any pose near a known motion:

- the known motions are checked keyframe sequences (:class:`Path`): the transitions
  (snake_to_biped, biped_to_snake, snakes_to_quadruped, quadruped_to_snakes,
  bipeds_to_quadruped) and the legged gaits (the biped walk's entry and cycle, the
  quadruped creep). Between two keyframes a sequence moves on a straight line in joint
  space whatever its time profile, so any part of it, forwards or backwards, is a path
  whose poses the model has seen;
- from the pose nearest the present one on each path (within ``tolerance``), it follows
  the path forwards or backwards to the ground (the end of a path that ends lying, or the
  start of one that starts lying) or to a resting keyframe (both feet down, or four),
  from which the way down (the ``tail``: biped_to_snake, quadruped_to_snakes) goes on,
  preferring a rest pose near the tail's start (the CoM between the feet);
- a route never lifts a foot that is on the ground (it stops before a keyframe where
  a foot leaves the ground, going forwards, or where one landed, going backwards): from
  one foot it puts the other down first, with the CoM still over the stance foot, then
  brings the CoM back between the feet;
- the plan is one linear keyframe sequence: a slow move from the present pose into the
  path (at most ``blend_fraction`` of the servos' speed), the route's keyframes (on each
  segment the path's own time, so never faster than the path's mean speed), then the
  tail. Each candidate is checked from the present pose (:func:`keyframes.check_sequence`
  or :func:`quadruped.check_sequence`: limits, speed, static margin, torques) before it
  is returned; the candidates are tried shortest first. The tail is checked once per
  resting pose (cached): the part before it is what differs from pose to pose.

For one snake, when no route along the known motions passes, the tail is tried from the
present pose at once (a pose off every path's stance: a lifted foot come down under the
servos' sag), then straightening where it stands (every joint slowly to 0, the feet
checked for as long as they carry it: a crawl's arch). :meth:`WayDown.plan` raises
:class:`NoWayDown` with the reasons when no candidate passes
(e.g. a pose far from every known motion). Single-snake poses are keyed
``keyframes.DEFAULT_SNAKE``; joined ones by the roles ``snake_a`` / ``snake_b``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from . import creep
from . import keyframes as kf
from . import model as m
from . import quadruped as qd

DOUBLE = ("both_feet", "four_feet", "four_feet_bent")  # resting: every foot down
SINGLE = ("foot_a", "foot_b") + tuple(qd.LIFT_STANCES) + tuple(
    s + qd.BENT for s in qd.LIFT_STANCES)  # a foot in the air
TOLERANCE = math.radians(10.0)  # how far the present pose may be from a path's pose
BLEND_FRACTION = 0.25  # of the servos' no-load speed, for the move into the path
MIN_DURATION = 0.05  # s of a keyframe of the plan
SAMPLE = 0.05  # s between the path poses compared with the present pose
CANDIDATES = 6  # routes checked at most before giving up
CENTRED = math.radians(8.0)  # a rest pose this near the tail's start is preferred
STRAIGHTEN_FRACTION = 0.1  # of the servos' no-load speed, straightening where it stands


class NoWayDown(ValueError):
    """No checked way down from this pose; the message says why."""


@dataclass(frozen=True)
class Path:
    """A checked keyframe sequence the robot may be found on: ``start`` is the pose (per
    key) its keyframe 0 is reached from, ``start_stance`` the stance it rests in there."""

    name: str
    seq: kf.KeyframeSequence
    start: Mapping[str, np.ndarray]
    start_stance: str | None

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.start)


@dataclass(frozen=True)
class Plan:
    sequence: kf.KeyframeSequence  # linear, from the present pose to the ground
    description: str
    start_stance: str | None  # the stance the present pose rests in (the check's start)


def _lifts(before: str | None, after: str | None) -> bool:
    return before in DOUBLE and after in SINGLE


def _lands(before: str | None, after: str | None) -> bool:
    return before in SINGLE and after in DOUBLE


@dataclass(frozen=True)
class _Route:
    """Keyframes (pose per key, stance, duration) from the path point on; what follows."""

    path: Path
    t: float  # where on the path it joins it
    forward: bool
    frames: tuple  # ((poses, stance, duration), ...)
    stance: str | None  # the stance at the path point (and of the present pose, near it)
    tail: bool  # the way down follows (else it ends on the ground)
    end: Mapping[str, np.ndarray]  # the pose it ends in
    end_stance: str | None

    @property
    def duration(self) -> float:
        return float(sum(d for _, _, d in self.frames))

    def describe(self) -> str:
        way = "forwards" if self.forward else "backwards"
        return (f"{self.path.name} {way} from t = {self.t:.2f} s for {self.duration:.2f} s "
                f"to {'a rest pose' if self.tail else 'the ground'}")


class WayDown:
    """The planner over ``paths`` with the way down ``tail`` (played from a resting pose);
    ``check(seq, start, start_stance)`` checks a plan on the model (raises
    KeyframeCheckError)."""

    def __init__(self, paths: Sequence[Path], tail: kf.KeyframeSequence,
                 check: Callable, tolerance: float = TOLERANCE,
                 blend_fraction: float = BLEND_FRACTION, fallbacks: bool = False):
        if not paths:
            raise ValueError("no paths")
        self.paths = list(paths)
        self.tail = tail
        self.check = check
        self.fallbacks = fallbacks  # one snake: the tail at once, then straightening
        self.tolerance = float(tolerance)
        self.blend_fraction = float(blend_fraction)
        self.keys = self.paths[0].keys
        self._samples = [self._sample(p) for p in self.paths]
        self._tail_checked: dict[bytes, str | None] = {}  # rest pose -> failure or None

    # -- the library -------------------------------------------------------------------

    @staticmethod
    def _sample(path: Path) -> tuple[np.ndarray, np.ndarray]:
        seq = path.seq
        n = max(2, int(math.ceil(seq.duration / SAMPLE)) + 1)
        times = np.linspace(0.0, seq.duration, n)
        times = np.unique(np.concatenate([times, seq.times()]))
        poses = np.array([np.concatenate([seq.sample(float(t), path.start[k], k)
                                          for k in path.keys]) for t in times])
        return times, poses

    def nearest(self, poses: Mapping[str, np.ndarray]) -> list[tuple[float, Path, float]]:
        """(distance rad, path, time on it) of the nearest pose on each path, nearest first."""
        q = np.concatenate([np.asarray(poses[k], dtype=float) for k in self.keys])
        out = []
        for path, (times, samples) in zip(self.paths, self._samples):
            d = np.abs(samples - q).max(axis=1)
            i = int(np.argmin(d))
            out.append((float(d[i]), path, float(times[i])))
        return sorted(out, key=lambda x: x[0])

    # -- routes ------------------------------------------------------------------------

    def _pose(self, path: Path, t: float) -> dict:
        return {k: path.seq.sample(t, path.start[k], k) for k in path.keys}

    def _routes(self, path: Path, t: float) -> list[_Route]:
        seq = path.seq
        ends = seq.times()
        stances = seq.stances()
        n = len(seq.keyframes)
        i, _ = seq.locate(t)
        t0 = 0.0 if i == 0 else float(ends[i - 1])
        before = path.start_stance if i == 0 else stances[i - 1]
        point = self._pose(path, t)
        here = self._stance_at(point, before, stances[i])
        seg = seq.keyframes[i].duration

        def frac(a: Mapping, b: Mapping, c: Mapping) -> float:
            """How much of the line a -> b is left from c on (joint-space share)."""
            span = max(float(np.abs(b[k] - a[k]).max()) for k in path.keys)
            if span < 1e-9:
                return 0.0
            return max(float(np.abs(b[k] - c[k]).max()) for k in path.keys) / span

        def pose_at(j: int) -> dict:
            if j < 0:
                return {k: np.asarray(path.start[k], dtype=float) for k in path.keys}
            return {k: seq.keyframes[j].q(k) for k in path.keys}

        routes = []
        # forwards: the rest of segment i, then whole segments, up to a lift
        frames = []
        left = frac(pose_at(i - 1), pose_at(i), point)
        if left > 1e-6:
            frames.append((pose_at(i), stances[i], seg * left))
        for j in range(i, n):
            if j > i:
                if _lifts(stances[j - 1], stances[j]):
                    break
                frames.append((pose_at(j), stances[j], seq.keyframes[j].duration))
            elif _lifts(before, stances[i]) and t - t0 < 1e-9:
                break  # at the very start of a lift: going on would lift the foot
            if stances[j] in DOUBLE:
                routes.append(_Route(path, t, True, tuple(frames), here, True,
                                     pose_at(j), stances[j]))
            elif j == n - 1 and stances[j] not in SINGLE:
                routes.append(_Route(path, t, True, tuple(frames), here, False,
                                     pose_at(j), stances[j]))
        # backwards: segment i back to its start, then whole segments, up to a landing
        frames = []
        done = frac(pose_at(i), pose_at(i - 1), point)
        if done > 1e-6:
            frames.append((pose_at(i - 1), before, seg * done))
        for j in range(i, -1, -1):
            if j < i:
                if _lands(path.start_stance if j == 0 else stances[j - 1], stances[j]):
                    break
                frames.append((pose_at(j - 1), path.start_stance if j == 0 else
                               stances[j - 1], seq.keyframes[j].duration))
            elif _lands(before, stances[i]) and ends[i] - t < 1e-9:
                break  # just landed: going back would lift the foot again
            stance = path.start_stance if j == 0 else stances[j - 1]
            if stance in DOUBLE:
                routes.append(_Route(path, t, False, tuple(frames), here, True,
                                     pose_at(j - 1), stance))
            elif j == 0 and stance not in SINGLE:
                routes.append(_Route(path, t, False, tuple(frames), here, False,
                                     pose_at(-1), stance))
        return routes

    def _stance_at(self, point: Mapping, before: str | None, after: str | None) -> str | None:
        """The stance a path's pose rests in on a segment from stance ``before`` to
        ``after``: the one with a foot up on the way into or out of it (as the checks take
        it), else the model's (a standing one where the feet carry the body)."""
        if before == after:
            return before
        up = [x for x in (before, after) if x in SINGLE]
        if up:
            return up[0]
        if set(self.keys) == set(qd.SNAKES):
            return "lying" if "lying" in (before, after) else after
        stance, _ = kf.resolve_stance(point[kf.DEFAULT_SNAKE], (before, after))
        return stance if stance is not None else after

    # -- plans -------------------------------------------------------------------------

    def _blend_time(self, a: Mapping, b: Mapping) -> float:
        vmax = m.velocity_limits() * self.blend_fraction
        need = max(float(np.max(np.abs(np.asarray(b[k]) - np.asarray(a[k])) / vmax))
                   for k in self.keys)
        return max(0.2, need)

    def _sequence(self, poses: Mapping, route: _Route, point: Mapping,
                  with_tail: bool) -> kf.KeyframeSequence:
        frames = [kf.Keyframe(dict(point), self._blend_time(poses, point), route.stance)]
        for pose, stance, duration in route.frames:
            frames.append(kf.Keyframe(dict(pose), max(MIN_DURATION, duration), stance))
        if with_tail and route.tail:
            frames += list(self.tail.keyframes)
        return kf.KeyframeSequence(f"way_down_{route.path.name}", tuple(frames), "linear",
                                   self.tail.snakes)

    def _check_tail(self, route: _Route) -> str | None:
        key = np.concatenate([route.end[k] for k in self.keys]).tobytes() + \
            str(route.end_stance).encode()
        if key not in self._tail_checked:
            try:
                self.check(self.tail, route.end, route.end_stance)
                self._tail_checked[key] = None
            except kf.KeyframeCheckError as e:
                self._tail_checked[key] = str(e)
        return self._tail_checked[key]

    def plan(self, poses: Mapping[str, np.ndarray]) -> Plan:
        """The shortest checked way down from ``poses`` (key -> joint angles), or
        NoWayDown with the reasons. A joint read past its limit (a servo's give under
        load) is planned from the limit: the driver's setpoint, from which the move
        starts, never leaves the limits."""
        lo, hi = m.joint_limits()
        poses = {k: np.clip(np.asarray(poses[k], dtype=float), lo, hi) for k in self.keys}
        try:
            return self._along_known_motions(poses)
        except NoWayDown as e:
            if not self.fallbacks:
                raise
            why = [str(e)]
        for what, fallback in ((f"{self.tail.name} at once", self._tail_at_once),
                               ("straightening where it stands", self._straightened)):
            try:
                return fallback(poses)
            except kf.KeyframeCheckError as e:
                why.append(f"{what}: {e}")
        raise NoWayDown("; ".join(why))

    def _tail_at_once(self, poses: Mapping[str, np.ndarray]) -> Plan:
        """The tail from the present pose (checked; raises KeyframeCheckError), as the
        lying down from a standing pose is first tried: where the present pose is off
        every path's stance (a foot the path has lifted has come down, the servos sagging
        under load: "no ground plane puts the stance 'foot_b' on the ground")."""
        stance, _ = kf.resolve_stance(poses[self.keys[0]], kf.STANDING + ("lying",))
        self.check(self.tail, poses, stance)
        return Plan(self.tail, f"{self.tail.name} from the present pose ({stance}, "
                               f"{self.tail.duration:.1f} s)", stance)

    def _straightened(self, poses: Mapping[str, np.ndarray]) -> Plan:
        """Straighten where it stands (checked; raises KeyframeCheckError): every joint on
        a straight line to 0 at STRAIGHTEN_FRACTION of the servos' speed, the margin and
        the torques checked on its feet for as long as its feet can carry it (after that
        its body is on the floor). The way down from poses no known motion passes near,
        e.g. the arch of a linear progression stopped on both ends."""
        vmax = m.velocity_limits() * STRAIGHTEN_FRACTION
        zero = {k: np.zeros(m.N_JOINTS) for k in self.keys}
        duration = max(0.5, max(float(np.max(np.abs(poses[k]) / vmax)) for k in self.keys))
        stance, _ = kf.resolve_stance(poses[self.keys[0]], kf.STANDING + ("lying",))
        seq = kf.KeyframeSequence("way_down_straighten",
                                  (kf.Keyframe(zero, duration, "lying"),), "linear",
                                  self.tail.snakes)
        self.check(seq, poses, stance)
        return Plan(seq, f"straightening where it stands ({stance}, {duration:.1f} s)",
                    stance)

    def _along_known_motions(self, poses: Mapping[str, np.ndarray]) -> Plan:
        found = [(d, p, t) for d, p, t in self.nearest(poses) if d <= self.tolerance]
        if not found:
            d, p, t = self.nearest(poses)[0]
            raise NoWayDown(f"the pose is {math.degrees(d):.0f} deg from every known motion "
                            f"(nearest: {p.name} at t = {t:.2f} s; at most "
                            f"{math.degrees(self.tolerance):.0f} deg)")
        cands = []
        tail_start = {k: self.tail.keyframes[0].q(k) for k in self.keys}
        for d, path, t in found:
            point = self._pose(path, t)
            for r in self._routes(path, t):
                total = self._blend_time(poses, point) + r.duration + (
                    self.tail.duration if r.tail else 0.0)
                # a rest pose like the tail's start (the CoM between the feet) first
                off = max(float(np.abs(r.end[k] - tail_start[k]).max()) for k in self.keys) \
                    if r.tail else 0.0
                cands.append((off > CENTRED, total, d, r, point))
        cands.sort(key=lambda c: c[:3])
        why = []
        for _, total, _, route, point in cands[:CANDIDATES]:
            if route.tail:
                failed = self._check_tail(route)
                if failed:
                    why.append(f"{route.describe()}: {self.tail.name} from there: {failed}")
                    continue
            prefix = self._sequence(poses, route, point, with_tail=False)
            try:
                self.check(prefix, poses, route.stance)
            except kf.KeyframeCheckError as e:
                why.append(f"{route.describe()}: {e}")
                continue
            then = f" then {self.tail.name}" if route.tail else ""
            return Plan(self._sequence(poses, route, point, with_tail=True),
                        f"{route.describe()}{then} ({total:.1f} s)", route.stance)
        if not cands:
            raise NoWayDown("no route down along the nearest known motions")
        raise NoWayDown("no checked way down: " + "; ".join(why[:3]))


def roll_from_upright(rotation) -> float:
    """How far (rad, 0..pi) a link with this world rotation (3x3) is rolled about its own
    x axis (the chain) from lying upright: its z axis up, as the model lies (the yaw
    joints' axes vertical). Pitch along the chain does not count."""
    r = np.asarray(rotation, dtype=float)
    return abs(math.atan2(float(r[2, 1]), float(r[2, 2])))


# --- the libraries of the robot's motions ---------------------------------------------


def _first(seq: kf.KeyframeSequence, keys) -> dict:
    return {k: seq.keyframes[0].q(k) for k in keys}


def _last(seq: kf.KeyframeSequence, keys) -> dict:
    return {k: seq.keyframes[-1].q(k) for k in keys}


def check_single(dt: float = 0.02) -> Callable:
    """The model's check of a one-snake plan (keyframes.check_sequence, every ``dt`` s)."""
    def check(seq: kf.KeyframeSequence, start: Mapping, start_stance) -> None:
        kf.check_sequence(seq, start=start[kf.DEFAULT_SNAKE], start_stance=start_stance, dt=dt)
    return check


def check_joined(dt: float = 0.05) -> Callable:
    """The model's check of a joined plan (quadruped.check_sequence, every ``dt`` s)."""
    def check(seq: kf.KeyframeSequence, start: Mapping, start_stance) -> None:
        qd.check_sequence(seq, start=start, start_stance=start_stance, dt=dt)
    return check


def biped_way_down(load: Callable[[str], kf.KeyframeSequence] = kf.load_sequence,
                   dt: float = 0.02) -> WayDown:
    """One snake: snake_to_biped, biped_to_snake and the biped walk (entry and cycle, as
    the gait node plans it); the tail biped_to_snake. ``load(name)`` gives a keyframe
    file's sequence; ``dt`` the check's step (the mode manager's: keyframes.check_sequence's
    default). The walk's planning takes a second or two of IK."""
    from . import biped

    one = (kf.DEFAULT_SNAKE,)
    up, down = load("snake_to_biped"), load("biped_to_snake")
    params = biped.WalkParams(steps=1)
    entry = biped.walk_sequence(params)[0]
    c0, cycle, _ = biped.walk_cycle(params)
    stance = {kf.DEFAULT_SNAKE: np.radians(biped.WALK_STANCE_DEG)}
    paths = [Path("snake_to_biped", up, {kf.DEFAULT_SNAKE: np.zeros(m.N_JOINTS)}, "lying"),
             Path("biped_to_snake", down, _first(down, one), "both_feet"),
             Path("biped_walk (entry)", entry, stance, "both_feet"),
             Path("biped_walk", cycle, {kf.DEFAULT_SNAKE: c0}, "both_feet")]
    return WayDown(paths, down, check_single(dt), fallbacks=True)


def quadruped_way_down(load: Callable[[str], kf.KeyframeSequence] = kf.load_sequence,
                       dt: float = 0.05) -> WayDown:
    """The joined snakes: snakes_to_quadruped, quadruped_to_snakes, bipeds_to_quadruped
    and the creep (two strides, as the gait node plans it); the tail quadruped_to_snakes;
    ``dt`` the check's step (quadruped.check_sequence's default)."""
    keys = qd.SNAKES
    up, down, b2q = (load(n) for n in ("snakes_to_quadruped", "quadruped_to_snakes",
                                       "bipeds_to_quadruped"))
    walk = creep.creep_sequence(creep.CreepParams(), strides=2, check=False)[0]
    zeros = {k: np.zeros(m.N_JOINTS) for k in keys}
    paths = [Path("snakes_to_quadruped", up, zeros, "lying"),
             Path("quadruped_to_snakes", down, _first(down, keys), "four_feet"),
             Path("bipeds_to_quadruped", b2q, _first(b2q, keys), "four_feet_bent"),
             Path("quadruped_creep", walk, _last(walk, keys), "four_feet")]
    return WayDown(paths, down, check_joined(dt))
