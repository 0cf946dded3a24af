"""Legged agents driven by velocity commands (no ROS): what a gait node keeps for a biped
or for the joined quadruped, beside :class:`requbis_ros.core.drive.SnakeDriver` for a snake.

A :class:`LeggedDriver` plays the cycle of a plan (:class:`~requbis_ros.core.biped_drive.
BipedPlan`'s sequences, or the checked stride of a :class:`~requbis_ros.core.quad_drive.
QuadPlan`) over and over as a :class:`~requbis_ros.core.gait_motion.LeggedMotion`. Every
drive cycle starts and ends in the same rest pose (the biped's sidestep centre pose c0,
the quadruped's home pose), so:

- a command of another cycle (another gait, direction or stride shape) is taken at the
  end of the present cycle (``next``): within one gait cycle, never mid-stride;
- a command of the same cycle at another speed changes the speed now (the keyframes
  are checked at speed 1; any speed in (0, 1] is slower);
- :meth:`stop` ends at the present cycle's end (a double support in the rest pose);
  a command arriving before then replaces the stop.

The biped's first cycle starts from the walk stance the mode manager leaves it in: its
gait has the sidestep's first step (stance -> c0) as entry. The odometry is the leg
odometry of :mod:`requbis_ros.core.odometry`, fed the measured joint angles and the
stance the plan is in at that time.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from . import keyframes as kf
from . import odometry as odo
from . import quadruped as qd
from .gait_motion import LeggedGait, LeggedMotion, sample_on_grid

REST = {"biped": "both_feet", "quadruped": "four_feet"}


def cycle_of(sequences, name: str) -> kf.KeyframeSequence:
    """One keyframe sequence of ``sequences`` played in turn (each from the last's end)."""
    seqs = list(sequences)
    if len(seqs) == 1:
        return seqs[0]
    if len({s.interpolation for s in seqs}) != 1 or len({s.snakes for s in seqs}) != 1:
        raise ValueError("the sequences of a cycle need one interpolation and one snake set")
    return kf.KeyframeSequence(name, tuple(k for s in seqs for k in s.keyframes),
                               seqs[0].interpolation, seqs[0].snakes)


class LeggedDriver:
    """One legged agent driven by plans (module doc). ``kind``: ``biped`` or ``quadruped``;
    ``roles``: snake name -> the key of its angles in the sequences (a biped: its snake ->
    keyframes.DEFAULT_SNAKE; the quadruped: each snake -> snake_a / snake_b);
    ``start``: snake -> the pose the gait's entry starts from (``entry`` given) or the
    cycle's rest pose; ``pose``: the odometry's start (x, y, yaw) in odom."""

    def __init__(self, kind: str, roles: Mapping[str, str], start: Mapping[str, np.ndarray],
                 entry: kf.KeyframeSequence | None = None, pose=(0.0, 0.0, 0.0)):
        if kind not in REST:
            raise ValueError(f"unknown legged kind {kind!r}")
        self.kind, self.roles = kind, dict(roles)
        self.start = {s: np.asarray(q, float) for s, q in start.items()}
        self.entry = entry
        self.motion: LeggedMotion | None = None
        self.key = None  # the cycle the motion plays
        self.next: tuple | None = None  # (switch time, LeggedMotion, key) at the cycle's end
        self.pose = np.asarray(pose, float).copy()
        self._odom = None
        self._slips: dict = {}  # cycle key -> the biped's BipedSlip for its cycle
        self._gait_t: tuple | None = None  # (motion, its gait time) at the last odometry

    # -- queries --

    @property
    def snakes(self) -> tuple[str, ...]:
        return tuple(self.roles)

    def active(self, now: float) -> bool:
        """Playing, or holding its last cycle's end until the tick that drops it."""
        return self.motion is not None

    def cycle_end(self, now: float) -> float:
        """The first end of a cycle (or of the entry) at or after ``now``."""
        m = self.motion
        start = m.t0 + m.blend_time
        if now < start - 1e-9:  # still blending into the gait (at a rest pose)
            return start
        tau = m.tau(now)  # (after a speed change the gait time at ``start`` is mid-cycle)
        e = m.gait.entry.duration if m.gait.entry is not None else 0.0
        if tau <= e + 1e-9:
            k = e
        else:
            p = m.gait.period()
            k = e + math.ceil((tau - e) / p - 1e-9) * p
        return start + (k - m.tau0) / m.speed

    def stance(self, now: float) -> str | None:
        """The stance the plan is in at ``now`` (moving between two: the one with a foot up)."""
        rest = REST[self.kind]
        m = self.motion
        if m is None or now < m.t0 + m.blend_time:
            return rest
        t = min(now, m.end) if m.end is not None else now
        seq, ts, _ = m.gait._locate(m.tau(t))
        before, after = odo.seq_stance(seq, ts, rest)
        if self.kind == "biped":
            for s in (before, after):
                if s in ("foot_a", "foot_b"):
                    return s
            return rest
        return before if qd.lifted_leg(before) else after

    def planted(self, now: float) -> tuple[str, ...]:
        """The quadruped's standing legs at ``now``."""
        m = self.motion
        if m is None or now < m.t0 + m.blend_time:
            return tuple(qd.LEGS)
        t = min(now, m.end) if m.end is not None else now
        seq, ts, _ = m.gait._locate(m.tau(t))
        return odo.quad_planted(*odo.seq_stance(seq, ts, REST[self.kind]))

    # -- commands --

    def _gait(self, name: str, cycle: kf.KeyframeSequence) -> LeggedGait:
        return LeggedGait(name, cycle, self.start, self.roles, self.entry)

    def command(self, key, name: str, cycle: kf.KeyframeSequence, speed: float, now: float,
                poses: Mapping[str, np.ndarray], slip: odo.BipedSlip | None = None) -> str:
        """Play ``cycle`` (identified by ``key``) at ``speed``; ``poses``: the measured
        joint angles (used when nothing plays); ``slip``: a biped's calibrated slip of the
        cycle at that speed (its odometry applies it while the cycle plays, not in the
        entry). Returns what happens, for the log. Raises ValueError (nothing changed)
        when the poses are not a pose of the gait."""
        self._slips[key] = odo.NO_SLIP if slip is None else slip
        if self.motion is None:
            self.motion = LeggedMotion(self._gait(name, cycle), speed, now, poses)
            self.key, self.next = key, None
            return f"starting {name} (period {cycle.duration / speed:.1f} s)"
        if key == self.key and self.next is None:
            self.motion.end = None  # a stop not reached yet is cancelled
            self.motion.set_speed(speed, now)
            return f"{name} at speed {speed:.3g}"
        t_switch = self.cycle_end(now)
        if self.next is not None and self.next[0] > t_switch + 1e-9:
            t_switch = self.next[0]
        m = self.motion
        at = {s: m.state(s, t_switch)[0] for s in self.snakes}
        nxt = LeggedMotion(self._gait(name, cycle), speed, t_switch, at)
        self.motion.end = t_switch
        self.next = (t_switch, nxt, key)
        return f"{name} from the present cycle's end, in {max(0.0, t_switch - now):.1f} s"

    def stop(self, now: float) -> float:
        """Stop at the present cycle's end; returns when (the motion ends there)."""
        if self.motion is None:
            return now
        t_end = self.next[0] if self.next is not None else self.cycle_end(now)
        self.next = None
        self.motion.end = t_end
        return t_end

    def tick(self, now: float) -> bool:
        """Take the next cycle in when its time has come; returns False once the motion
        has ended with nothing after it (the caller sends the rest pose one last time)."""
        if self.next is not None and now >= self.next[0]:
            _, self.motion, self.key = self.next
            self.next = None
        if self.motion is not None and self.motion.end is not None and now >= self.motion.end \
                and self.next is None:
            return False
        return self.motion is not None

    def finish(self) -> None:
        self.motion, self.key, self.next = None, None, None

    def state(self, snake: str, t: float):
        if self.next is not None and t >= self.next[0]:
            return self.next[1].state(snake, t)
        return self.motion.state(snake, t)

    def points(self, snake: str, now: float, horizon: float, step: float):
        """(first, offsets, positions, velocities) of ``snake`` on the clock's grid of
        ``step`` from 0, across a cycle switch (as the snakes' drive)."""
        return sample_on_grid(lambda t: self.state(snake, t), now, 0.0, horizon, step)

    # -- odometry --

    def odometry(self, now: float, q: Mapping[str, np.ndarray]) -> np.ndarray:
        """Update the leg odometry with the measured angles ``q`` (snake -> angles) at
        ``now``; returns the pose (x, y, yaw) in odom."""
        if self.kind == "biped":
            (snake,) = self.snakes
            if self._odom is None:
                self._odom = odo.BipedOdometry(q[snake], self.pose)
            slip, dt = self._slip_now(now)
            self.pose = self._odom.update(q[snake], self.stance(now), slip, dt)
        else:
            if self._odom is None:
                self._odom = odo.QuadOdometry(self.pose)
            by_role = {self.roles[s]: np.asarray(v, float) for s, v in q.items()}
            self.pose = self._odom.update(by_role, self.planted(now))
        return self.pose.copy()

    def _slip_now(self, now: float) -> tuple[odo.BipedSlip, float]:
        """The slip of the cycle playing at ``now`` (none in the entry and the blend) and
        the gait time it played since the last call (0 at a switch of cycle)."""
        m, key = self.motion, self.key
        if self.next is not None and now >= self.next[0]:
            _, m, key = self.next
        if m is None:
            self._gait_t = None
            return odo.NO_SLIP, 0.0
        t = min(now, m.end) if m.end is not None else now
        tau = m.tau(t)
        e = m.gait.entry.duration if m.gait.entry is not None else 0.0
        last = self._gait_t
        self._gait_t = (m, tau)
        if tau <= e or t < m.t0 + m.blend_time:
            return odo.NO_SLIP, 0.0
        dt = max(0.0, tau - max(last[1], e)) if last is not None and last[0] is m else 0.0
        return self._slips.get(key, odo.NO_SLIP), dt
