"""The servo backend interface of the driver node (see docs/DESIGN.md).

A backend talks to one snake's seven servos: the simulated ones of the sim node, over its
topics (:mod:`requbis_ros.backends.sim_bridge`), or the Dynamixel Protocol 1.0 bus of the
real robot (:mod:`requbis_ros.backends.dynamixel`). The driver node only uses this
interface, and picks the implementation by name with
:func:`requbis_ros.backends.factory.make_backend` (its ``backend`` parameter).

Rules every backend follows:
- Joint order is the order of ``joint_names`` given to the constructor.
- ``write`` refuses (raises :class:`BackendError`, writes nothing) any goal outside
  ``[lower, upper]`` or not finite. It never clamps: a clamped goal would be a motion
  nobody asked for.
- Errors are :class:`BackendError` with a message a user can act on; ``close`` never raises.
- A backend may narrow the joint limits it was given (the dynamixel backend takes its
  servo table's); the driver validates trajectories against ``backend.lower/upper``.

Lifecycle of the driver node (a ROS 2 managed node) on a backend:
configure = :meth:`open`; activate = :meth:`torque` (True), which holds the present
positions, then :meth:`read` (what the driver holds); deactivate = ``torque(False)``;
cleanup = :meth:`close`; shutdown and every error exit = ``torque(False)`` (if
:attr:`torque_off_at_exit`) then ``close``.

Pacing: a backend whose :attr:`~ServoBackend.paced` is true paces the control loop itself:
its :meth:`read` waits for the next reading (the sim's next state), and the driver ticks
once per reading, at the reading's ``clock_ns``, writing every tick; :meth:`wake` makes a
waiting read return. Otherwise (the bus) the driver ticks at its own ``rate``.

Optional hooks with defaults: :meth:`diagnostics`, :meth:`take_resync`,
:meth:`take_events`, :meth:`rearm`, :meth:`set_attachment`, :meth:`attached`,
:meth:`wake`.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


class BackendError(RuntimeError):
    """The backend cannot do what was asked; the message says why."""


@dataclass(frozen=True)
class JointReading:
    """One reading of all joints, in the backend's joint order (SI units).

    ``stamp`` is the backend's own time of the reading, ``time.monotonic()`` seconds;
    ``clock_ns``, when the backend knows it, the reading's time on the node clock (the sim's
    states: their sim time), at which the driver then ticks and stamps its messages.
    """

    positions: np.ndarray  # rad
    velocities: np.ndarray  # rad/s
    efforts: np.ndarray  # N m
    stamp: float = field(default_factory=time.monotonic)
    #: Which joints were read in this reading (bool per joint); None = all of them. The
    #: values of the others are the last known ones and must not be published as new.
    fresh: np.ndarray | None = None
    clock_ns: int | None = None
    #: The reading as a serialized sensor_msgs/JointState (the node's joint names, in order,
    #: stamped with ``clock_ns``), when the backend has it: the driver publishes it as is.
    raw: bytes | None = None

    def fresh_mask(self) -> np.ndarray:
        n = len(self.positions)
        return np.ones(n, dtype=bool) if self.fresh is None else np.asarray(self.fresh, bool)


#: wall s a backend's :meth:`~ServoBackend.set_attachment` waits for the rack motion to end
#: (the board's; the sim's answer, which the sim gives within its own attachment_timeout
#: of sim time: at a real-time factor below 1 that is longer in wall time). The driver's
#: parameter ``attachment_timeout`` defaults to it.
ATTACHMENT_TIMEOUT = 10.0

# diagnostic_msgs/DiagnosticStatus levels, without importing ROS here
DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


@dataclass
class DiagStatus:
    """One diagnostic_msgs/DiagnosticStatus as plain data (the driver converts it)."""

    level: int
    name: str
    message: str
    hardware_id: str = ""
    values: dict = field(default_factory=dict)  # key -> value (str() when published)


class ServoBackend(abc.ABC):
    """Goal positions out, joint states in, for a fixed list of joints."""

    #: Whether the driver turns the torque off before closing at exit (real servos: yes,
    #: best effort; simulated ones keep holding their last goals).
    torque_off_at_exit: bool = True
    #: Whether :meth:`read` waits for the next reading and so paces the control loop (see
    #: the module doc); False: the driver paces it at its ``rate``.
    paced: bool = False

    def __init__(self, joint_names: Sequence[str], lower, upper):
        self.joint_names = list(joint_names)
        n = len(self.joint_names)
        self.lower = np.asarray(lower, dtype=float).reshape(-1)
        self.upper = np.asarray(upper, dtype=float).reshape(-1)
        if n == 0:
            raise ValueError("a backend needs at least one joint")
        if self.lower.shape != (n,) or self.upper.shape != (n,):
            raise ValueError(f"need {n} lower and upper limits, got {self.lower.size} and "
                             f"{self.upper.size}")
        if np.any(self.lower > self.upper):
            raise ValueError("a lower joint limit is above its upper limit")

    # --- the interface ----------------------------------------------------------------

    @abc.abstractmethod
    def open(self) -> None:
        """Connect and configure; raise BackendError with the reason if impossible."""

    @abc.abstractmethod
    def read(self) -> JointReading:
        """Present positions, velocities and efforts; raise BackendError on failure."""

    @abc.abstractmethod
    def write(self, positions: np.ndarray) -> None:
        """Goal positions for all joints; refuse (BackendError) any outside the limits."""

    @abc.abstractmethod
    def torque(self, enable: bool) -> None:
        """Enable (hold the present position) or disable (limp) every joint's torque."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection; best effort, never raises."""

    # --- optional hooks (defaults for backends without them) -----------------------------

    def diagnostics(self) -> list[DiagStatus]:
        """Per-servo / per-bus statuses for /diagnostics; default none."""
        return []

    def take_resync(self) -> np.ndarray | None:
        """Joints (bool mask) whose servo came back (re-probed, re-armed, reconnected) since
        the last call: the driver drops the running trajectory and holds their present
        positions, so nothing jumps to an old setpoint. Default: never."""
        return None

    def take_events(self) -> list[tuple[int, str]]:
        """(level, text) of what happened since the last call (a servo dropped, back, shut
        down; the port lost, reconnected), for the driver's log. Default: none."""
        return []

    def rearm(self) -> tuple[bool, str]:
        """Re-arm servos that shut themselves down (overload, overheat); (ok, message)."""
        return False, "re-arm is not available in this backend"

    def set_attachment(self, engage: bool) -> tuple[bool, str]:
        """Deploy (True) or retract (False) the attachment rack; (ok, message)."""
        return False, "set_attachment is not available in this backend yet"

    def attached(self) -> bool | None:
        """Whether the snake is attached to the other now; None when it cannot tell. The
        driver polls it (a few Hz, from its attachment thread) for ``attached``."""
        return None

    def wake(self) -> None:
        """Make a :meth:`read` that waits (a paced backend) return at once; default none."""

    # --- helpers for implementations --------------------------------------------------

    def check_goal(self, positions) -> np.ndarray:
        """``positions`` as a float array if it is a valid goal, else raise BackendError."""
        q = np.asarray(positions, dtype=float).reshape(-1)
        n = len(self.joint_names)
        if q.shape != (n,):
            raise BackendError(f"goal has {q.size} positions for {n} joints")
        if not np.all(np.isfinite(q)):
            bad = [self.joint_names[i] for i in np.nonzero(~np.isfinite(q))[0]]
            raise BackendError(f"non-finite goal for {bad}; nothing written")
        outside = np.nonzero((q < self.lower) | (q > self.upper))[0]
        if outside.size:
            i = int(outside[0])
            raise BackendError(
                f"goal {self.joint_names[i]} = {q[i]:.4f} rad is outside its limits "
                f"[{self.lower[i]:.4f}, {self.upper[i]:.4f}] rad; nothing written"
            )
        return q

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
