"""The quadruped's static creep gait, planned on the joined model (no ROS).

One stride moves the joined body by ``stride`` along its +x (the longer axis), one leg at
a time (:class:`CreepParams`): before each lift the body has put the CoM inside the
triangle of the other three feet, the stance feet never slip (inverse kinematics on
:mod:`requbis_ros.core.quadruped`'s model), and the whole cycle goes through that model's
checker (:func:`requbis_ros.core.quadruped.check_sequence`). :func:`creep_cycle` is one
stride from :func:`home_pose` back to it, :func:`creep_sequence` several, alternating the
legs' order so that the sideways drift cancels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import keyframes as kf
from .quadruped import (
    LEGS,
    SNAKE_A,
    SNAKE_B,
    SNAKES,
    QuadCheckReport,
    QuadrupedError,
    base_for_stance,
    check_sequence,
    pose_from_feet,
)


@dataclass(frozen=True)
class CreepParams:
    """A static creep gait along the body's +x (the longer axis of the joined body).

    Every foot goes from ``<front|rear>_start`` (its x relative to its hip, m) to
    ``start + stride`` when it swings, ``reach`` m out from its hip, the hips ``height``
    m above the ground. ``order``: the legs one at a time. ``body_moves``: 2 moves the
    body by stride / 2 after each pair of legs (default; the order's first two legs and
    last two), 1 moves it by the whole stride after all four have swung (the lab's gait).
    During a body move the stance feet stay where they are (inverse kinematics at
    ``body_steps`` intermediate keyframes), so the hips sweep back without the feet
    slipping. ``joint_speed`` (rad/s) sets each keyframe's duration from its largest
    joint motion (at least ``min_duration``). Every lift must leave the CoM at least
    ``min_margin`` m inside the triangle of the other three feet.
    """

    height: float = 0.08
    reach: float = 0.18
    stride: float = 0.12
    front_start: float = 0.02
    rear_start: float = -0.08
    clearance: float = 0.03
    order: tuple = ("rr", "fr", "rl", "fl")
    body_moves: int = 2
    joint_speed: float = math.radians(25.0)
    min_duration: float = 0.4
    body_steps: int = 4
    min_margin: float = 0.01
    interpolation: str = "linear"

    def validate(self) -> None:
        if sorted(self.order) != sorted(LEGS):
            raise QuadrupedError(f"order must name each leg once, got {list(self.order)}")
        if self.body_moves not in (1, 2):
            raise QuadrupedError(f"body_moves must be 1 or 2, got {self.body_moves}")
        for name in ("height", "reach", "stride", "clearance", "joint_speed", "min_duration"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise QuadrupedError(f"{name} must be > 0, got {v}")
        if self.body_steps < 1:
            raise QuadrupedError("body_steps must be >= 1")


@dataclass
class CreepReport:
    stride: float  # m the body moves per cycle (model)
    lift_margins: dict = field(default_factory=dict)  # leg -> margin (m) at its lift
    min_lift_margin: float = math.inf  # m, the smallest of lift_margins
    check: QuadCheckReport | None = None  # the checker's report over the cycle
    hip_sweep_deg: dict = field(default_factory=dict)  # leg -> hip sweep of its swing
    duration: float = 0.0
    notes: list = field(default_factory=list)  # per keyframe, what it does


def _foot_starts(p: CreepParams) -> dict[str, np.ndarray]:
    out = {}
    for leg, lg in LEGS.items():
        s = p.front_start if lg.front else p.rear_start
        y = p.reach if lg.left else -p.reach
        out[leg] = lg.hip_position() + np.array([s, y, -p.height])
    return out


def home_pose(p: CreepParams = CreepParams()) -> dict[str, np.ndarray]:
    """Joint angles of both snakes at the start (and end) of a creep cycle."""
    return pose_from_feet(_foot_starts(p))


def creep_cycle(p: CreepParams = CreepParams(), check: bool = True
                ) -> tuple[kf.KeyframeSequence, CreepReport]:
    """One stride of the creep gait as a two-snake keyframe sequence from
    :func:`home_pose` back to it (the body one stride further on).

    Before each lift the model puts the CoM in the triangle of the three other feet; a
    margin under ``p.min_margin`` raises QuadrupedError naming the leg. With ``check`` the
    whole cycle then goes through :func:`check_sequence` (every sample: limits, speed,
    margins, torques); its minimum margin over the three-foot samples is the stride's.
    """
    p.validate()
    feet = _foot_starts(p)  # in the frame of the body at the cycle's start
    body_x = 0.0
    q = pose_from_feet(feet)
    home = {s: v.copy() for s, v in q.items()}
    frames_out: list = []
    rep = CreepReport(stride=p.stride)

    def targets(lifted: str | None = None, up: float = 0.0) -> dict[str, np.ndarray]:
        out = {leg: f - np.array([body_x, 0.0, 0.0]) for leg, f in feet.items()}
        if lifted:
            out[lifted] = out[lifted] + np.array([0.0, 0.0, up])
        return out

    def add(qn: dict, stance: str, note: str) -> None:
        nonlocal q
        dq = max(float(np.abs(qn[s] - q[s]).max()) for s in SNAKES)
        dur = max(p.min_duration, dq / p.joint_speed * kf.PEAK_RATE[p.interpolation])
        frames_out.append(kf.Keyframe({s: qn[s].copy() for s in SNAKES}, round(dur, 3), stance))
        notes.append(note)
        q = qn

    def move_body(dx: float) -> None:
        nonlocal body_x
        x0 = body_x
        for k in range(1, p.body_steps + 1):
            body_x = x0 + dx * k / p.body_steps
            add(pose_from_feet(targets()), "four_feet", f"body +{dx * k / p.body_steps:.3f} m")

    notes: list[str] = []
    pairs = (p.order[:2], p.order[2:]) if p.body_moves == 2 else (p.order,)
    for group in pairs:
        for leg in group:
            stance = f"lift_{leg}"
            pose = base_for_stance(q[SNAKE_A], q[SNAKE_B], stance)
            mg = pose.stability.margin
            rep.lift_margins[leg] = mg
            if mg < p.min_margin:
                raise QuadrupedError(f"lifting leg {leg}: the CoM is {mg * 1000:.1f} mm inside "
                                     f"the triangle of the other feet, need "
                                     f"{p.min_margin * 1000:.1f} mm")
            lg = LEGS[leg]
            hip0 = q[lg.snake][lg.hip]
            add(pose_from_feet(targets(leg, p.clearance), q), stance, f"{leg}: lift")
            feet[leg] = feet[leg] + np.array([p.stride, 0.0, 0.0])
            add(pose_from_feet(targets(leg, p.clearance), q), stance, f"{leg}: swing")
            add(pose_from_feet(targets(), q), "four_feet", f"{leg}: down")
            rep.hip_sweep_deg[leg] = math.degrees(abs(q[lg.snake][lg.hip] - hip0))
        move_body(p.stride / len(pairs))
    for s in SNAKES:  # the cycle closes on its start pose (up to rounding)
        if np.abs(q[s] - home[s]).max() > 1e-6:
            raise AssertionError("creep cycle does not close")
    rep.min_lift_margin = min(rep.lift_margins.values())
    seq = kf.KeyframeSequence("creep_cycle", tuple(frames_out), p.interpolation, SNAKES)
    rep.notes = notes
    rep.duration = seq.duration
    if check:
        rep.check = check_sequence(seq, start=home, start_stance="four_feet",
                                   min_margin=min(p.min_margin, 0.0) + 1e-9)
    return seq, rep


def mirrored(p: CreepParams) -> CreepParams:
    """The same gait with the legs' order mirrored left/right (rr, fr, rl, fl ->
    rl, fl, rr, fr): the mirror image of the cycle, so its margins are the same."""
    swap = {"l": "r", "r": "l"}
    return replace(p, order=tuple(leg[0] + swap[leg[1]] for leg in p.order))


def creep_sequence(p: CreepParams = CreepParams(), strides: int = 1, check: bool = True,
                   alternate: bool = True) -> tuple[kf.KeyframeSequence, CreepReport]:
    """``strides`` creep cycles back to back (from and to :func:`home_pose`).

    ``alternate``: every second stride uses the mirrored order (:func:`mirrored`), so
    that the sideways drift of a side-first order cancels (in the world: -13 mm a stride
    with one order, about -2 mm a stride alternating). The report is the first cycle's
    (the mirrored one's margins are its mirror image).
    """
    if strides < 1:
        raise QuadrupedError(f"strides must be >= 1, got {strides}")
    cyc, rep = creep_cycle(p, check=check)
    frames_out = list(cyc.keyframes)
    if strides > 1:
        other = creep_cycle(mirrored(p), check=check)[0] if alternate else cyc
        for k in range(1, strides):
            frames_out += list(other.keyframes if k % 2 else cyc.keyframes)
    seq = kf.KeyframeSequence(f"creep_{strides}", tuple(frames_out), cyc.interpolation, SNAKES)
    return seq, rep
