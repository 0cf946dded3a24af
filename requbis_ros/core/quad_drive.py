"""Velocity commands for the quadruped (no ROS): Twist -> a checked stride and a speed.

The quadruped's base frame is the middle of the four hips (:data:`quad_turn.BASE_IN_BODY`),
x along the body (the walking direction), y towards snake_b, z up (REP 103). A command
(vx, vy, wz) becomes a stride of the steerable creep (:func:`quad_turn.turn_cycle`): a
planar motion m = (dx, dy, dyaw) of the base per stride, played at a speed factor s in
(0, 1] (1 = the checked timing, 25 deg/s of joint speed), so that s m / T(m) is the
command, T(m) the stride's duration at speed 1.

The stride's shape follows the command's direction: m = k (vx, vy, wz) T0 with T0 = 1 s,
k as large as the legs allow (bisection with :func:`quad_turn.turn_cycle`'s model checks:
reach, joint limits, the CoM 10 mm inside every lift's triangle), rounded to 5 mm / 0.5
deg, then s = the command over what the stride gives at speed 1, at most 1. A command
beyond what the largest stride gives at speed 1 is saturated along its direction (every
axis scaled alike) and each axis's limit reported; an axis the rounding moved by more
than 5 % is reported too. Measured envelope (docs/drive.md): dx -30..+120 mm, dy +-40 mm,
dyaw +-12 deg a stride in place, arcs to 20 deg at dx 40 mm.

Before a stride of a new shape is taken, :func:`quad_turn.checked_cycle` checks all of it
(every 50 ms sample: limits, speed, margin, torques); :meth:`QuadDrive.plan` does it when
``check`` is true (seconds of CPU; cached by shape).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from . import creep
from . import quad_turn as qt
from . import quadruped as qd
from .drive import Limit, Twist

ROUND_LINEAR = 0.005  # m, stride shapes are rounded to this (the plans' cache hits)
ROUND_YAW = math.radians(0.5)
# the largest stride along each axis alone (model envelope, docs/drive.md): the bisection
# starts inside twice these
REACH = (0.12, 0.04, math.radians(12.0))


@dataclass(frozen=True)
class QuadPlan:
    motion: tuple  # (dx, dy, dyaw) of the base per stride
    speed: float  # in (0, 1]
    duration: float  # s per stride at speed 1
    expected: Twist
    order: tuple = ()
    limits: tuple = ()
    refused: str = ""
    margin: float = math.nan  # m, the smallest lift margin (model)

    @property
    def stride_time(self) -> float:
        return self.duration / self.speed if self.speed > 0 else math.inf


def _round(m) -> tuple:
    return (round(m[0] / ROUND_LINEAR) * ROUND_LINEAR, round(m[1] / ROUND_LINEAR) * ROUND_LINEAR,
            round(m[2] / ROUND_YAW) * ROUND_YAW)


@functools.lru_cache(maxsize=512)
def _feasible(m: tuple, params: creep.CreepParams):
    try:
        return qt.turn_cycle(m, params, check=False)[1]
    except qd.QuadrupedError:
        return None


class QuadDrive:
    """Twist -> :class:`QuadPlan` for the joined quadruped (module doc)."""

    def __init__(self, params: creep.CreepParams = creep.CreepParams(), iterations: int = 7):
        self.params = params
        self.iterations = iterations

    def largest(self, direction) -> tuple[tuple, object]:
        """The largest feasible stride along ``direction`` (dx, dy, dyaw per unit):
        (rounded motion, its TurnReport) or ((0, 0, 0), None)."""
        n = max(abs(direction[i]) / REACH[i] for i in range(3))
        if n == 0:
            return (0.0, 0.0, 0.0), None
        unit = [d / n for d in direction]  # the largest axis at its reach
        lo, hi, best = 0.0, 2.0, None
        for _ in range(self.iterations):
            mid = (lo + hi) / 2
            m = _round([mid * u for u in unit])
            rep = _feasible(m, self.params)
            if rep is not None:
                lo, best = mid, (m, rep)
            else:
                hi = mid
        if best is None:  # even small steps fail: try the smallest rounded step
            m = _round([0.05 * u for u in unit])
            rep = _feasible(m, self.params)
            if rep is not None:
                best = (m, rep)
        return best if best is not None else ((0.0, 0.0, 0.0), None)

    def plan(self, twist: Twist, check: bool = False) -> QuadPlan:
        if twist.is_zero():
            return QuadPlan((0.0, 0.0, 0.0), 0.0, math.inf, Twist())
        want = twist.as_tuple()
        m, rep = self.largest(want)
        if rep is None:
            return QuadPlan((0.0, 0.0, 0.0), 0.0, math.inf, Twist(), refused=(
                "no stride of the creep goes that way: every shape tried failed the model's "
                "checks (reach, joint limits, the CoM 10 mm inside each lift's triangle)"))
        if check:
            qt.checked_cycle(m, self.params)
        v1 = [x / rep.duration for x in m]  # at speed 1
        # speed: the command's size over the stride's, along the command's direction
        num = sum(w * v for w, v in zip(_scaled(want), _scaled(v1)))
        den = sum(v * v for v in _scaled(v1))
        s = num / den if den > 0 else 0.0
        limits = []
        if s > 1.0:
            s = 1.0
        exp = Twist(*(s * v for v in v1))
        saturated = num / den > 1.0 if den > 0 else True
        for axis, w, e in zip(("linear.x", "linear.y", "angular.z"), want, exp.as_tuple()):
            tol = max(0.05 * abs(w), 1e-5 if axis != "angular.z" else 1e-4)
            if abs(e - w) > tol:
                why = (f"the creep's largest stride this way is ({m[0] * 1000:.0f} mm, "
                       f"{m[1] * 1000:.0f} mm, {math.degrees(m[2]):.1f} deg) in "
                       f"{rep.duration:.1f} s at the checked speed"
                       if saturated else
                       f"the stride's shape is rounded to {ROUND_LINEAR * 1000:.0f} mm / "
                       f"{math.degrees(ROUND_YAW):.1f} deg")
                limits.append(Limit(axis, w, e, why))
        return QuadPlan(m, s, rep.duration, exp, rep.order, tuple(limits),
                        margin=rep.min_lift_margin)


def _scaled(v) -> list:
    return [v[i] / REACH[i] for i in range(3)]
