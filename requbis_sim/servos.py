"""The simulated servos of one snake, and its attachment rack, on the sim's PyBullet client.

Only the sim process touches PyBullet. :class:`SnakeServos` is what a snake's seven
Dynamixel servos are to the bus: goal registers that hold until the next goal, torque on or
off, and what the servos measure. The sim node (:mod:`requbis_sim.sim_node`) feeds it the
goals the driver sends on ``/<snake>/_sim/joint_command`` and publishes its :meth:`state` on
``/<snake>/_sim/joint_states``; tests hand it a ``p.DIRECT`` client.

Servo model: ``POSITION_CONTROL`` per joint with ``force`` = the servo's stall torque
(:func:`requbis_ros.core.model.effort_limits`) and ``maxVelocity`` = its no-load speed
(:func:`~requbis_ros.core.model.velocity_limits`), or a lower moving speed when the goal
gives one. ``torque(False)`` makes the joints limp (``VELOCITY_CONTROL`` with force 0);
``torque(True)`` holds the present positions, as a Dynamixel does when its torque is
enabled. A goal outside the joint limits, not finite or of the wrong length is refused
whole (ValueError) and nothing changes: a servo does not move to an angle past its limits.

:class:`AttachmentRequest` is one ``set_attachment`` call in progress: the rack deployed
or retracted as the SG-90 would, answered when the world has made or removed the joint
between the centre links (:mod:`requbis_sim.attachment_sim`), or with the reason it was
refused, or when ``timeout`` sim seconds have passed.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pybullet as p

from requbis_ros.core import model

from . import attachment_sim as att


class SnakeServos:
    """The servos of body ``body`` (joints named ``joint_names``) on client ``client_id``."""

    def __init__(self, client_id: int, body: int, joint_names: Sequence[str], lower, upper,
                 effort_limits=None, velocity_limits=None):
        self.client_id = client_id
        self.body = body
        self.joint_names = list(joint_names)
        n = len(self.joint_names)
        self.lower = np.asarray(lower, dtype=float).reshape(-1)
        self.upper = np.asarray(upper, dtype=float).reshape(-1)
        self.effort_limits = np.asarray(
            model.effort_limits() if effort_limits is None else effort_limits, dtype=float)
        self.velocity_limits = np.asarray(
            model.velocity_limits() if velocity_limits is None else velocity_limits, dtype=float)
        for what, a in (("lower", self.lower), ("upper", self.upper),
                        ("effort", self.effort_limits), ("velocity", self.velocity_limits)):
            if a.shape != (n,):
                raise ValueError(f"need {n} {what} limits, got {a.size}")
        by_name = {}
        for j in range(p.getNumJoints(body, physicsClientId=client_id)):
            info = p.getJointInfo(body, j, physicsClientId=client_id)
            by_name[info[1].decode()] = j
        missing = [name for name in self.joint_names if name not in by_name]
        if missing:
            raise ValueError(f"body {body} has no joints {missing}")
        self.joint_indices = [by_name[name] for name in self.joint_names]
        self._efforts = self.effort_limits.tolist()
        self.torque_on = True
        self.goals = np.array([s[0] for s in p.getJointStates(
            body, self.joint_indices, physicsClientId=client_id)])

    def check(self, positions, velocities=None) -> tuple[np.ndarray, np.ndarray]:
        """(goals, moving speeds) if they are a valid command, else ValueError with why.

        ``velocities``: moving speed per joint (rad/s, > 0, at most the no-load speed);
        None or empty = the no-load speed (a Dynamixel's moving speed 0)."""
        n = len(self.joint_names)
        q = np.asarray(positions, dtype=float).reshape(-1)
        if q.shape != (n,):
            raise ValueError(f"goal has {q.size} positions for {n} joints")
        if not np.all(np.isfinite(q)):
            bad = [self.joint_names[i] for i in np.nonzero(~np.isfinite(q))[0]]
            raise ValueError(f"non-finite goal for {bad}")
        outside = np.nonzero((q < self.lower) | (q > self.upper))[0]
        if outside.size:
            i = int(outside[0])
            raise ValueError(f"goal {self.joint_names[i]} = {q[i]:.4f} rad is outside its "
                             f"limits [{self.lower[i]:.4f}, {self.upper[i]:.4f}] rad")
        if velocities is None or len(velocities) == 0:
            return q, self.velocity_limits
        v = np.asarray(velocities, dtype=float).reshape(-1)
        if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"moving speeds must be {n} finite values > 0, got {v.tolist()}")
        return q, np.minimum(v, self.velocity_limits)

    def command(self, positions, velocities=None) -> None:
        """Write the goal registers (held until the next command); ValueError (nothing
        written) if the goal is refused or the torque is off."""
        q, v = self.check(positions, velocities)
        if not self.torque_on:
            raise ValueError("torque is off; enable it before sending goals")
        self._write(q, v)

    def _write(self, q: np.ndarray, v: np.ndarray) -> None:
        c = self.client_id
        for j, target, force, vmax in zip(self.joint_indices, q.tolist(), self._efforts,
                                          v.tolist()):
            p.setJointMotorControl2(self.body, j, p.POSITION_CONTROL, targetPosition=target,
                                    force=force, maxVelocity=vmax, physicsClientId=c)
        self.goals = q.copy()

    def torque(self, enable: bool) -> None:
        """On: hold the present positions (clipped into the limits). Off: limp joints."""
        if enable:
            present = self.state()[0]
            self.torque_on = True
            self._write(np.clip(present, self.lower, self.upper), self.velocity_limits)
            return
        for j in self.joint_indices:
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, targetVelocity=0.0,
                                    force=0.0, physicsClientId=self.client_id)
        self.torque_on = False

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Present (positions rad, velocities rad/s, efforts N m), as of the last step."""
        states = p.getJointStates(self.body, self.joint_indices,
                                  physicsClientId=self.client_id)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]),
                np.array([s[3] for s in states]))


# --- the attachment mechanism --------------------------------------------------------


class AttachmentRequest:
    """One ``set_attachment`` of ``snake`` in progress (see the module doc).

    Refusals are decided at once (:attr:`result` is then set); otherwise the rack is
    commanded and :meth:`poll` (after each physics step or tick) returns the result when
    the joint is made (engage) or gone (release) and the rack has stopped at its end, or
    when ``timeout`` sim seconds have passed (an engage that timed out retracts the rack).
    Everything is read from the world, so both snakes see the same joint.
    """

    def __init__(self, client_id: int, bodies: dict[str, int], snake: str, engage: bool,
                 now: float, timeout: float):
        self.client_id = client_id
        self.body = bodies[snake]
        self.snake = snake
        self.engage = bool(engage)
        self.started = now
        self.deadline = now + timeout
        self.timeout = timeout
        self.result: tuple[bool, str] | None = None
        self._done = None  # () -> bool: the joint as wanted
        self._success = self._failure = ""
        self._settled = att.RackState.retracted
        self._note = ""  # a release that retracted this rack but left the other's joint
        self._start(bodies)

    # -- deciding --

    def _start(self, bodies: dict[str, int]) -> None:
        c, me = self.client_id, self.body
        if not att.has_rack(c, me):
            self.result = (False, f"{self.snake} has no attachment rack (joint {self.snake}_rack)")
            return
        others = {n: b for n, b in bodies.items() if b != me and att.has_rack(c, b)}
        if not others:
            self.result = (False, "no other snake in the world")
            return
        here = att.centre_pose(c, me)[0]
        name, other = min(others.items(), key=lambda nb: float(
            np.linalg.norm(att.centre_pose(c, nb[1])[0] - here)))
        joined = att.joint_of(c, me)
        st = att.pair_state(c, me, other)
        mine, theirs, align = st.racks[0], st.racks[1], st.alignments[0]
        if joined is not None and joined[1] != other:
            name = att.body_name(c, joined[1])
        if self.engage:
            if joined is not None:
                self.result = (False, f"already attached to {name}")
            elif mine.moving:
                self.result = (False, f"the rack is moving ({mine.describe()})")
            elif not align.aligned:
                self.result = (False, (
                    f"not aligned with {name} ({align.describe()}; need < "
                    f"{1e3 * att.ALIGN_POSITION_TOL:g} mm, < "
                    f"{math.degrees(att.ALIGN_ANGLE_TOL):g} deg)"))
            else:
                self._move(True, lambda: (att.joint_of(c, me) or (0, None))[1] == other,
                           f"attached to {name} ({align.describe()})", f"no joint with {name}",
                           att.RackState.deployed)
            return
        if mine.moving:
            self.result = (False, f"the rack is moving ({mine.describe()})")
        elif joined is None:
            if mine.retracted:
                self.result = (False, "already released")
            else:
                self._move(False, lambda: True, "rack retracted (the snakes were not attached)",
                           "the rack did not retract")
        elif not mine.deployed:
            self.result = (False, (f"the joint with {name} is held by {name}'s rack; release "
                                   f"it from {name}"))
        elif theirs.deployed:
            self._move(False, lambda: True, "rack retracted", "the rack did not retract")
            self._note = (f", but {name}'s rack still holds the joint; release it from "
                          f"{name} too")
        else:
            self._move(False, lambda: att.joint_of(c, me) is None, f"released from {name}",
                       f"the joint with {name} is still there")

    def _move(self, deploy: bool, done, success: str, failure: str,
              settled=att.RackState.retracted) -> None:
        att.command_rack(self.client_id, self.body, deploy)
        self._done, self._success, self._failure, self._settled = done, success, failure, settled

    # -- following --

    def poll(self, now: float) -> tuple[bool, str] | None:
        """The result once the request is over (also the refusal), else None."""
        if self.result is not None:
            return self.result
        rack = att.rack_state(self.client_id, self.body)
        if self._settled.fget(rack) and not rack.moving and self._done():
            took = now - self.started
            text = f"{self._success}: rack {rack.describe()} after {took:.2f} s"
            self.result = (False, text + self._note) if self._note else (True, text)
        elif now >= self.deadline:
            if self.engage:  # never leave a rack out that did not join
                att.command_rack(self.client_id, self.body, False)
            self.result = (False, f"{self._failure} within {self.timeout:g} s (rack "
                                  f"{rack.describe()})" + ("; retracting it" if self.engage
                                                           else ""))
        return self.result
