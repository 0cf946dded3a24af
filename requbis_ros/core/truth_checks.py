"""Ground truth against the model: has a snake fallen, are two snakes aligned to attach (no
ROS).

The mode manager (:mod:`requbis_ros.mode_manager`) asks these questions of the centre
links' ground truth (``/<snake>/ground_truth``, simulation only; the real robot has none,
and its callers then skip them) while it plays a transition or holds a mode.

- A fall: the vertical seen from the snake's centre link as measured and as the model
  gives it for the snake's joint angles, resting in the stance it should be in
  (:func:`stances_to_check`), more than a limit apart (:func:`fall`). For the joined
  quadruped the body is snake_a's centre link (``link_3``), the model's
  :func:`~requbis_ros.core.quadruped.resolve_stance` of both snakes' joint angles.
- An alignment: snake_b's centre module within ``ALIGN_POSITION`` and ``ALIGN_ANGLE`` of
  where joining puts it beside snake_a's (:data:`~requbis_ros.core.quadruped.B_IN_A`),
  before the racks deploy (:func:`misalignment`).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import keyframes as kf
from . import model
from . import quadruped as qd

ALIGN_POSITION, ALIGN_ANGLE = 0.005, math.radians(3.0)  # before attaching (the paper: 5 mm)
STANDING = set(kf.STANDING) | set(qd.STANDING)  # the stances a fall is judged against


def tilt_between(model_rotation: np.ndarray, measured_rotation: np.ndarray) -> float:
    """Angle (rad) between the vertical seen from two frames (world rotations, 3x3 or the
    4x4 transforms): their roll/pitch apart; yaw does not count."""
    up_model = np.asarray(model_rotation, dtype=float)[2, :3]
    up_measured = np.asarray(measured_rotation, dtype=float)[2, :3]
    return math.acos(min(1.0, max(-1.0, float(up_model @ up_measured))))


def stances_to_check(seq: kf.KeyframeSequence | None, elapsed: float,
                     mode: str) -> tuple[str, ...]:
    """The standing stances a snake should rest in now, to judge a fall against; () when
    there is none to judge by.

    During ``seq`` (``elapsed`` s into it): those of the keyframe it moves from and of the
    one it moves to (none while it rises from the floor or lies down to it). Outside a
    sequence, by its ``mode``: a biped's stances, the quadruped's ``four_feet``, none for
    a snake.
    """
    if seq is not None:
        t = min(max(elapsed, 0.0), seq.duration)
        i, phase = seq.locate(t)
        stances = seq.stances()
        before = stances[i - 1] if i > 0 else None
        cands = tuple(c for c in {before, stances[i]} if c in STANDING)
        if phase < 1.0 and before not in STANDING:
            return ()  # rising from or lying down to the floor: no stance to compare
        return cands
    return kf.STANDING if mode == "biped" else (("four_feet",) if mode == "quadruped" else ())


def fall(name: str, q, truth: np.ndarray, stances: Sequence[str], limit: float,
         joined_q: Sequence | None = None) -> str:
    """Why snake ``name`` has fallen ('' when it has not, or the model cannot tell): its
    centre link's measured rotation ``truth`` more than ``limit`` rad off the model's for
    joint angles ``q`` in the best fitting of ``stances``.

    Joined stances (the quadruped's) judge the body, snake_a's centre link: ``joined_q``
    is (q of snake_a, q of snake_b) when ``name`` plays snake_a, else None (no judgement).
    """
    if any(c in qd.STANDING for c in stances):
        pose = None if joined_q is None else qd.resolve_stance(*joined_q)
        if pose is None:
            return ""
        tilt = tilt_between(pose.body, truth)
    else:
        tilt = kf.stance_tilt(q, stances, model.CENTRE_LINK, truth)
    if tilt is not None and tilt > limit:
        return f"{name} fell: its body is {math.degrees(tilt):.0f} deg off the model's stance"
    return ""


def stands(qs: Sequence, truths: Sequence, limit: float, joined: bool) -> bool:
    """Whether snakes rest standing by the model (their joint angles ``qs``; None: not
    known) and, where ground truth tells (``truths``: the centre links' rotations, None
    where there is none), have not fallen (within ``limit`` rad of that stance). Joined:
    the two snakes as the quadruped, judged on the first one's truth (the body)."""
    if any(q is None for q in qs):
        return False
    if joined:
        pose = qd.resolve_stance(*qs)
        if pose is None:
            return False
        if truths[0] is None:
            return True
        return tilt_between(pose.body, truths[0]) <= limit
    for q, truth in zip(qs, truths):
        if kf.resolve_stance(q, kf.STANDING)[0] is None:
            return False
        if truth is not None:
            tilt = kf.stance_tilt(q, kf.STANDING, model.CENTRE_LINK, truth)
            if tilt is None or tilt > limit:
                return False
    return True


def alignment_error(truth_a: np.ndarray, truth_b: np.ndarray) -> tuple[float, float]:
    """(m, rad): how far snake_b's centre link (``truth_b``, its world transform 4x4) is
    from where joining puts it beside snake_a's (``truth_a``)."""
    err = np.linalg.inv(truth_a @ qd.B_IN_A) @ truth_b
    pos = float(np.linalg.norm(err[:3, 3]))
    ang = math.acos(min(1.0, max(-1.0, (np.trace(err[:3, :3]) - 1.0) / 2.0)))
    return pos, ang


def misalignment(name_a: str, truth_a: np.ndarray, name_b: str, truth_b: np.ndarray) -> str:
    """Why the two snakes cannot attach ('' when they can): :func:`alignment_error` not
    within ``ALIGN_POSITION`` and ``ALIGN_ANGLE``."""
    pos, ang = alignment_error(truth_a, truth_b)
    if pos < ALIGN_POSITION and ang < ALIGN_ANGLE:
        return ""
    return (f"the snakes are not aligned for attaching: {name_b}'s centre module is "
            f"{pos * 1000:.0f} mm and {math.degrees(ang):.0f} deg from its place beside "
            f"{name_a}'s (need < {ALIGN_POSITION * 1000:.0f} mm, "
            f"< {math.degrees(ALIGN_ANGLE):.0f} deg; in simulation /sim/align_snakes)")
