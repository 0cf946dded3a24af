"""Velocity commands for one biped (no ROS): Twist -> a checked walk cycle and a speed.

The biped's base (:func:`requbis_ros.core.odometry.biped_base`): the middle of its feet,
y from foot A's middle towards foot B's (along the chain; REP 103 left), x forward
(across the chain's plane), z up. Three gaits, every one a keyframe cycle from and to
the sidestep cycle's centre pose (:func:`requbis_ros.core.biped.walk_cycle`'s c0), so
that one follows another at a cycle's end, each checked on the model
(:func:`keyframes.check_sequence`) before it is played:

- angular.z: the turn in place (:mod:`requbis_ros.core.biped_turn`), ``TURN_ANGLE`` a
  cycle, played at speed |wz| / (angle / cycle time) <= 1;
- linear.y > 0: the sidestep along the chain towards foot B (``biped_walk``,
  :func:`biped.walk_cycle`): step_length a cycle. linear.y < 0 is refused: the sidestep
  towards foot A is not planned (the attachment module on link 3 makes the chain
  asymmetric; biped.py plans foot B's side only);
- linear.x: the twisting walk: a turn by -angle with foot B swinging first, then by
  +angle with foot A first (biped_turn's ``first``); each turn's pivot is off the base
  (the hips' yaw turns a foot about an axis 87 mm from the other ankle), so the pair
  moves the base forward and leaves its heading. Backwards: the signs swapped. Measured
  in the world it makes about half the model's progress (docs/drive.md).

The gaits do not compose: of two or three axes the one with the largest share of its
reach is kept, the others limited to 0 with the reason. The velocities (the speed a
command needs, the reach, the expected Twist) are the world's when the planner has the
calibrated slip (``slip``: config/drive.yaml's ``biped:`` by speed, what the world did
beyond the leg odometry, :class:`requbis_ros.core.odometry.BipedSlip`), else the model's
(the leg odometry over the planned cycle, no slip): the world turns about 16 % more than
the model and walks about half as far, so without the slip a command's units say what
the model does, not what the robot does.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import biped as bp
from . import biped_turn as bt
from . import keyframes as kf
from . import odometry as odo
from .drive import Limit, Twist

TURN_ANGLE = math.radians(10.0)  # rad a turn cycle (the world turns 17-21 % more)
WALK_ANGLE = math.radians(15.0)  # rad of each turn of the twisting walk (10: half the speed)


@dataclass(frozen=True)
class BipedPlan:
    gait: str  # "turn", "sidestep", "twist_walk" or "stop"
    sequences: tuple  # keyframe cycles to play in turn, from and to c0
    speed: float  # in (0, 1]
    per_cycle: tuple  # (dx, dy, dyaw) of the base over the sequences (the model's)
    duration: float  # s of the sequences at speed 1
    expected: Twist
    limits: tuple = ()
    refused: str = ""
    sign: int = 1  # the gait's direction (drive.yaml's plus / minus)


def model_motion(c0, sequences) -> np.ndarray:
    """(dx, dy, dyaw) of the base over ``sequences`` played from c0 on the model: the
    biped's leg odometry fed the planned joint angles and stances (no slip)."""
    o = odo.BipedOdometry(c0)
    start = np.asarray(c0, float)
    for seq in sequences:
        for t in np.arange(0.0, seq.duration + 1e-9, 0.05):
            q = seq.sample(float(t), start, kf.DEFAULT_SNAKE)
            o.update(q, stance_between(*odo.seq_stance(seq, float(t), "both_feet")))
        start = seq.keyframes[-1].q(kf.DEFAULT_SNAKE)
    d = odo.relative(np.zeros(3), o.pose)
    d[2] = o.pose[2]
    return d


def stance_between(before, after) -> str:
    """A single support at either end holds from the lift's start to the landing's end."""
    for s in (before, after):
        if s in ("foot_a", "foot_b"):
            return s
    return "both_feet"


@functools.lru_cache(maxsize=8)
def gait(name: str, sign: int = 1, check: bool = True):
    """(c0, sequences, model per-cycle motion, duration) of a biped drive gait; each
    sequence checked on the model when ``check``."""
    if name == "turn":
        c0, seq, _, _ = bt.turn_cycle(bt.TurnParams(angle=sign * TURN_ANGLE), check=check)
        seqs = (seq,)
    elif name == "sidestep":
        c0, seq, _ = bp.walk_cycle()
        if check:
            kf.check_sequence(seq, start=c0, start_stance="both_feet")
        seqs = (seq,)
    elif name == "twist_walk":
        c0, s1, _, _ = bt.turn_cycle(bt.TurnParams(angle=-sign * WALK_ANGLE, first="b"),
                                     check=check)
        _, s2, _, _ = bt.turn_cycle(bt.TurnParams(angle=sign * WALK_ANGLE, first="a"),
                                    check=check)
        seqs = (s1, s2)
    else:
        raise ValueError(f"unknown biped gait {name!r}")
    motion = model_motion(c0, seqs)
    return c0, seqs, tuple(float(v) for v in motion), float(sum(s.duration for s in seqs))


class BipedDrive:
    """Twist -> :class:`BipedPlan` for one biped (module doc). ``check``: run the model
    checks of a gait the first time it is planned (seconds; kept in memory, and across
    runs in ``cache``, a :class:`requbis_ros.core.plan_cache.PlanCache`). ``slip``:
    ``(gait, sign, speed) -> BipedSlip`` (:meth:`requbis_ros.core.drive.Calibration.
    biped_slip`): the velocities are then the world's; None: the model's."""

    def __init__(self, check: bool = True, cache=None, slip=None):
        self.check = check
        self.cache = cache
        self.slip = slip

    def _gait(self, name: str, sign: int) -> tuple:
        args = (name, sign, self.check)
        return gait(*args) if self.cache is None else self.cache.get(
            "biped_gait", args, lambda: gait(*args))

    def rate(self, name: str, sign: int, speed: float = 1.0) -> np.ndarray:
        """(vx, vy, wz) of the base playing gait ``name`` in direction ``sign`` at
        ``speed``: its cycle's motion (with the slip at that speed, when there is one) per
        wall second (a cycle of ``duration`` s at speed 1 takes duration / speed)."""
        _, _, motion, duration = self._gait(name, sign)
        if self.slip is not None:
            motion = odo.apply_slip(np.zeros(3), np.zeros(3), motion,
                                    self.slip(name, sign, speed), duration)
        return speed * np.asarray(motion, float) / duration

    def _speed(self, name: str, sign: int, k: int, want: float) -> float:
        """The speed in (0, 1] at which component ``k`` of the gait's rate is ``want`` in
        size (``want`` at most the size at speed 1): proportional without the slip; with
        it (the factors change with speed) the first crossing on a grid, then halving."""
        def size(s):
            return abs(float(self.rate(name, sign, s)[k]))

        top = size(1.0)
        if self.slip is None or want >= top:
            return min(1.0, want / top)
        grid = np.linspace(0.0, 1.0, 101)
        i = next(i for i, s in enumerate(grid) if s > 0 and size(s) >= want)
        lo, hi = float(grid[i - 1]), float(grid[i])
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if size(mid) < want else (lo, mid)
        return hi

    def reach(self, axis: str) -> float:
        """The largest |velocity| along ``axis`` (at speed 1, its positive direction)."""
        name = {"linear.x": "twist_walk", "linear.y": "sidestep", "angular.z": "turn"}[axis]
        k = {"linear.x": 0, "linear.y": 1, "angular.z": 2}[axis]
        return abs(float(self.rate(name, 1)[k]))

    def plan(self, twist: Twist) -> BipedPlan:
        if twist.is_zero():
            return BipedPlan("stop", (), 0.0, (0.0, 0.0, 0.0), math.inf, Twist())
        want = twist.as_tuple()
        axes = ("linear.x", "linear.y", "angular.z")
        shares = [abs(w) / self.reach(a) if abs(w) > 0 else 0.0 for a, w in zip(axes, want)]
        k = int(np.argmax(shares))
        limits = []
        for i, a in enumerate(axes):
            if i != k and abs(want[i]) > 0:
                limits.append(Limit(a, want[i], 0.0, (
                    f"the biped's gaits do not compose: {axes[k]} is kept (the larger "
                    f"share of its gait's reach, {shares[k]:.0%} against {shares[i]:.0%})")))
        w = want[k]
        if k == 1 and w < 0:
            return BipedPlan("stop", (), 0.0, (0.0, 0.0, 0.0), math.inf, Twist(), refused=(
                "linear.y < 0 (towards foot A): the sidestep is planned towards foot B "
                "only (biped.py); send linear.y > 0 or turn round (angular.z)"))
        name = ("twist_walk", "sidestep", "turn")[k]
        sign = 1 if w > 0 else -1
        _, seqs, motion, duration = self._gait(name, sign)
        top = self.rate(name, sign)[k]
        if abs(w) > abs(top):
            limits.append(Limit(axes[k], w, float(top), (
                f"the {name} gives at most {abs(top):.4g} at the checked timing "
                "(speed 1)")))
        speed = self._speed(name, sign, k, abs(w))
        exp = Twist(*(float(v) for v in self.rate(name, sign, speed)))
        for i, a in enumerate(axes):  # what else the gait does (the turn's pivot drift)
            tol = 0.005 if a == "angular.z" else 2e-4
            if i != k and abs(exp.as_tuple()[i]) > tol:
                limits = [lm for lm in limits if lm.axis != a]
                limits.append(Limit(a, want[i], exp.as_tuple()[i],
                                    f"the {name} moves this way too (its plan)"))
        return BipedPlan(name, seqs, speed, motion, duration, exp, tuple(limits), sign=sign)
