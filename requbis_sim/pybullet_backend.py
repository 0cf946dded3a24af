"""The driver's PyBullet backend: simulated servos of one snake in a shared world.

The PyBullet client is passed in (as in bullet3's minitaur environment), so tests can hand
a ``p.DIRECT`` client to :class:`PyBulletBackend`; the driver uses
:class:`SharedMemoryPyBulletBackend`, which connects to the sim node's shared-memory
server with :func:`connect_shared_memory`.

Servo model: ``POSITION_CONTROL`` per joint with ``force`` = the servo's stall torque
(:func:`requbis_ros.core.model.effort_limits`) and ``maxVelocity`` = its no-load speed
(:func:`~requbis_ros.core.model.velocity_limits`). ``torque(False)`` makes the joints limp
(``VELOCITY_CONTROL`` with force 0).

PyBullet shared memory, as measured with pybullet 3.2.7 and read in its sources:

- A ``SHARED_MEMORY_SERVER`` creates two System V segments, ``key`` and ``key + 1``
  (``MAX_SHARED_MEMORY_BLOCKS`` = 2, one client per block). The server's own in-process
  client uses block ``key + 1``, so **one** block, ``key``, is left for other processes.
- A block holds one command and one reply. Two processes using the same block at once
  overwrite each other's commands: replies go to the wrong client, or a client waits
  forever. Every client of block ``key`` must therefore hold :class:`ShmLock` (an
  ``flock`` on a file named after the key) around each PyBullet call; this module does
  so for every call it makes, so the two drivers can share the sim. Other processes that
  need the running sim's world (a benchmark, a camera) use :class:`SharedMemoryClient`,
  which takes the lock for them; a plain ``p.connect(p.SHARED_MEMORY)`` client breaks it.
- ``p.connect(p.SHARED_MEMORY)`` to a segment left behind by a killed server blocks
  forever inside PyBullet; :func:`connect_shared_memory` first checks, on Linux, that the
  process which created the segment is alive.
"""

from __future__ import annotations

import ctypes
import fcntl
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pybullet as p

from requbis_ros.backends.base import BackendError, JointReading, ServoBackend
from requbis_ros.core import model

from . import attachment_sim as att

# Seconds a PyBullet command may take before the client gives up (p.setTimeOut); a command
# normally takes well under a millisecond, so this only matters when the server has died.
COMMAND_TIMEOUT = 10.0  # s a shared-memory command may take before PyBullet drops the client
RECONNECT_PERIOD = 1.0  # s between reconnection attempts after the client was dropped


# --- System V shared-memory segments (Linux: /proc/sysvipc/shm) ------------------------


@dataclass(frozen=True)
class ShmSegment:
    key: int
    shmid: int
    creator_pid: int
    attached: int  # current attachments (a process may attach more than once)


def shm_segment(key: int) -> ShmSegment | None:
    """The System V segment with this key, or None (also where /proc/sysvipc is missing)."""
    try:
        with open("/proc/sysvipc/shm") as f:
            lines = f.read().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        cols = line.split()
        # key shmid perms size cpid lpid nattch ...
        if len(cols) >= 7 and int(cols[0]) == key:
            return ShmSegment(key, int(cols[1]), int(cols[4]), int(cols[6]))
    return None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def shm_server_pid(key: int) -> int | None:
    """Pid of the live PyBullet shared-memory server on ``key``, else None.

    Where /proc/sysvipc is not available this cannot be known and -1 is returned when
    nothing contradicts a live server (the caller then just tries to connect).
    """
    if not os.path.exists("/proc/sysvipc/shm"):
        return -1
    seg = shm_segment(key)
    if seg is None or not _pid_alive(seg.creator_pid):
        return None
    return seg.creator_pid


def release_stale_shm(key: int) -> list[int]:
    """Remove the segments ``key`` and ``key + 1`` that a dead server left behind.

    Returns the keys removed. Raises RuntimeError if a live process created one of them
    (another sim is using this key). Without /proc/sysvipc it does nothing.
    """
    removed = []
    for k in (key, key + 1):
        seg = shm_segment(k)
        if seg is None:
            continue
        if _pid_alive(seg.creator_pid) and seg.creator_pid != os.getpid():
            raise RuntimeError(
                f"shared-memory key {k} belongs to the running process {seg.creator_pid} "
                "(another sim?); choose another shm_key"
            )
        libc = ctypes.CDLL(None, use_errno=True)
        ipc_rmid = 0
        if libc.shmctl(ctypes.c_int(seg.shmid), ctypes.c_int(ipc_rmid), None) != 0:
            err = ctypes.get_errno()
            raise RuntimeError(f"cannot remove stale shared-memory key {k}: {os.strerror(err)}")
        removed.append(k)
    return removed


# --- the inter-process lock of block `key` --------------------------------------------


def _lock_dir() -> str:
    d = "/dev/shm"
    return d if os.path.isdir(d) and os.access(d, os.W_OK) else tempfile.gettempdir()


class ShmLock:
    """Exclusive use of PyBullet shared-memory block ``key`` by one call at a time.

    An ``flock`` on ``<dir>/requbis-pybullet-shm-<key>.lock`` (``/dev/shm`` when writable):
    it excludes other processes (the kernel drops it if the holder dies) and, with a
    re-entrant thread lock in front, other threads of this process.
    """

    def __init__(self, key: int, directory: str | None = None):
        self.key = int(key)
        self.path = os.path.join(directory or _lock_dir(), f"requbis-pybullet-shm-{self.key}.lock")
        self._thread_lock = threading.RLock()
        self._depth = 0
        self._fd: int | None = None

    def __enter__(self) -> "ShmLock":
        self._thread_lock.acquire()
        try:
            if self._depth == 0:
                if self._fd is None:
                    self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            self._depth += 1
        except BaseException:
            self._thread_lock.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._depth -= 1
            if self._depth == 0 and self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._thread_lock.release()

    def close(self) -> None:
        with self._thread_lock:
            if self._fd is not None and self._depth == 0:
                os.close(self._fd)
                self._fd = None

    @staticmethod
    def remove_file(key: int, directory: str | None = None) -> None:
        """Delete the lock file of ``key`` (the sim does at exit, when its segments are gone:
        clients still holding the old file only reach those dead segments). Best effort."""
        try:
            os.unlink(ShmLock(key, directory).path)
        except OSError:
            pass


class _NoLock:
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def close(self) -> None:
        return None


def connect_shared_memory(key: int, timeout: float, poll: float = 0.05,
                          lock: ShmLock | None = None) -> int:
    """Connect to the sim's shared-memory server on ``key``, waiting up to ``timeout`` s.

    Polls until a server is up (the sim may start after the driver), then connects holding
    ``lock`` (a :class:`ShmLock` of ``key``; one is made if not given). Returns the client
    id. Raises BackendError with the reason when the deadline passes.
    """
    lock = lock or ShmLock(key)
    deadline = time.monotonic() + max(0.0, timeout)
    reason = "no server yet"
    while True:
        pid = shm_server_pid(key)
        if pid is None:
            seg = shm_segment(key)
            reason = (f"no PyBullet shared-memory server with key {key} (is the sim running "
                      "with the same shm_key?)") if seg is None else (
                f"shared-memory key {key} was left by the dead process {seg.creator_pid}")
        else:
            with lock:
                cid = p.connect(p.SHARED_MEMORY, key=key)
            if cid >= 0:
                with lock:
                    p.setTimeOut(COMMAND_TIMEOUT, physicsClientId=cid)
                return cid
            reason = f"p.connect(SHARED_MEMORY, key={key}) failed"
        if time.monotonic() >= deadline:
            raise BackendError(f"cannot connect to the simulation within {timeout:g} s: {reason}")
        time.sleep(poll)


def find_body(client_id: int, name: str, lock=None) -> int:
    """Unique id of the body whose URDF robot name is ``name``; BackendError if none.

    A shared-memory client caches the body list from when it connected; bodies another
    client loaded since then appear after ``syncBodyInfo``, which is done when needed.
    """
    with lock or _NoLock():
        for sync in (False, True):
            if sync:
                p.syncBodyInfo(physicsClientId=client_id)
            for i in range(p.getNumBodies(physicsClientId=client_id)):
                b = p.getBodyUniqueId(i, physicsClientId=client_id)
                if p.getBodyInfo(b, physicsClientId=client_id)[1].decode() == name:
                    return b
    raise BackendError(f"no body named {name!r} in the PyBullet world")


class SharedMemoryClient:
    """A shared-memory client of the sim for any other process (benchmarks, a camera).

    Every PyBullet function called through it holds the :class:`ShmLock` of the key, as it
    must while the drivers run (see the module doc), and gets ``physicsClientId``::

        sim = SharedMemoryClient(key, timeout=30.0)
        body = sim.find_body("snake_a")
        torque = sim.getJointState(body, 3)[3]
        sim.close()

    Hold the lock briefly: the drivers wait for it. Poll in loops with a short sleep
    rather than back to back, or the drivers' ticks are delayed.
    """

    def __init__(self, key: int, timeout: float = 10.0):
        self.key = int(key)
        self.lock = ShmLock(self.key)
        self.client_id = connect_shared_memory(self.key, timeout, lock=self.lock)

    def __getattr__(self, name: str):
        fn = getattr(p, name)
        if not callable(fn):
            return fn

        def call(*args, **kwargs):
            kwargs.setdefault("physicsClientId", self.client_id)
            with self.lock:
                return fn(*args, **kwargs)

        call.__name__ = name
        return call

    def find_body(self, name: str) -> int:
        return find_body(self.client_id, name, self.lock)

    def close(self) -> None:
        """Disconnect; never raises (the sim may be gone already)."""
        try:
            with self.lock:
                p.disconnect(physicsClientId=self.client_id)
        except Exception:  # noqa: BLE001
            pass
        self.lock.close()

    def __enter__(self) -> "SharedMemoryClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- the backend ----------------------------------------------------------------------


class PyBulletBackend(ServoBackend):
    """Servos of the body named ``body_name`` in the world of PyBullet client ``client_id``.

    The body is found by its URDF robot name (the snake's prefix, e.g. ``snake_a``); joint
    names are mapped to PyBullet joint indices with ``getJointInfo``. ``effort_limits``
    and ``velocity_limits`` default to the model's servos (7 joints). ``body_timeout``:
    how long :meth:`open` waits for the body to appear (the sim loads it after starting).
    ``lock`` guards every PyBullet call (see the module doc); none is needed for DIRECT.
    ``attachment_timeout``: wall seconds :meth:`set_attachment` waits for the joint to form
    or go (the sim makes it, :mod:`requbis_sim.attachment_sim`); ``attachment_poll``: s
    between looks at the world meanwhile.
    """

    torque_off_at_exit = False  # the simulated servos keep holding when the driver exits

    def __init__(self, client_id: int, body_name: str, joint_names: Sequence[str], lower, upper,
                 *, effort_limits=None, velocity_limits=None, lock=None,
                 body_timeout: float = 0.0, attachment_timeout: float = 3.0,
                 attachment_poll: float = 0.05):
        super().__init__(joint_names, lower, upper)
        n = len(self.joint_names)
        self.client_id = client_id
        self.body_name = body_name
        self.effort_limits = np.asarray(
            model.effort_limits() if effort_limits is None else effort_limits, dtype=float)
        self.velocity_limits = np.asarray(
            model.velocity_limits() if velocity_limits is None else velocity_limits, dtype=float)
        if self.effort_limits.shape != (n,) or self.velocity_limits.shape != (n,):
            raise ValueError(f"need {n} effort and velocity limits")
        self.body_timeout = float(body_timeout)
        self.attachment_timeout = float(attachment_timeout)
        self.attachment_poll = float(attachment_poll)
        if not (self.attachment_timeout > 0 and self.attachment_poll > 0):
            raise ValueError("attachment_timeout and attachment_poll must be > 0")
        self._lock = lock or _NoLock()
        self.body: int | None = None
        self.joint_indices: list[int] = []
        self.has_rack = False
        self._last_joint: int | None = None  # id of the joint last seen (ids are not reused)
        self._torque_on = True

    # -- interface --

    def open(self) -> None:
        if self.client_id is None or self.client_id < 0:
            raise BackendError("no PyBullet client")
        deadline = time.monotonic() + self.body_timeout
        while True:
            try:
                self.body = find_body(self.client_id, self.body_name, self._lock)
                break
            except p.error as e:
                raise BackendError(f"PyBullet client {self.client_id}: {e}") from e
            except BackendError:
                if time.monotonic() >= deadline:
                    raise
            time.sleep(0.05)
        with self._lock:
            names = {}
            for j in range(p.getNumJoints(self.body, physicsClientId=self.client_id)):
                info = p.getJointInfo(self.body, j, physicsClientId=self.client_id)
                names[info[1].decode()] = j
        missing = [n for n in self.joint_names if n not in names]
        if missing:
            raise BackendError(f"body {self.body_name!r} has no joints {missing}")
        self.joint_indices = [names[n] for n in self.joint_names]
        with self._lock:
            self.has_rack = att.has_rack(self.client_id, self.body)
        self._torque_on = True

    def read(self) -> JointReading:
        self._require_open()
        try:
            with self._lock:
                states = p.getJointStates(self.body, self.joint_indices,
                                          physicsClientId=self.client_id)
        except p.error as e:
            raise BackendError(f"reading {self.body_name}'s joints failed: {e}") from e
        if states is None or len(states) != len(self.joint_indices):
            raise BackendError(f"reading {self.body_name}'s joints failed: bad reply")
        return JointReading(
            positions=np.array([s[0] for s in states]),
            velocities=np.array([s[1] for s in states]),
            efforts=np.array([s[3] for s in states]),
            stamp=time.monotonic(),
        )

    def write(self, positions) -> None:
        self._require_open()
        q = self.check_goal(positions)
        if not self._torque_on:
            raise BackendError("torque is off; enable it before writing goals")
        try:
            with self._lock:
                for j, target, force, vmax in zip(self.joint_indices, q, self.effort_limits,
                                                  self.velocity_limits):
                    p.setJointMotorControl2(
                        self.body, j, p.POSITION_CONTROL, targetPosition=float(target),
                        force=float(force), maxVelocity=float(vmax),
                        physicsClientId=self.client_id)
        except p.error as e:
            raise BackendError(f"writing {self.body_name}'s goals failed: {e}") from e

    def torque(self, enable: bool) -> None:
        self._require_open()
        try:
            if enable:
                present = self.read().positions
                self._torque_on = True
                # Like a Dynamixel: enabling torque holds the present position.
                self.write(np.clip(present, self.lower, self.upper))
            else:
                with self._lock:
                    for j in self.joint_indices:
                        p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL,
                                                targetVelocity=0.0, force=0.0,
                                                physicsClientId=self.client_id)
                self._torque_on = False
        except p.error as e:
            raise BackendError(f"setting {self.body_name}'s torque failed: {e}") from e

    def close(self) -> None:
        self.body = None

    # -- the attachment mechanism --

    def set_attachment(self, engage: bool) -> tuple[bool, str]:
        """Deploy (True) or retract (False) this snake's rack, as the SG-90 would.

        Engage: refused, the rack not moving, unless the other snake's centre module is
        aligned with it (< 5 mm, < 3 deg of the attached pose); then deploys and waits until
        the sim has made the joint. Release: retracts and waits until the joint is gone.
        Everything is read from the world (both snakes' drivers see the same joint).
        """
        try:
            return self._set_attachment(bool(engage))
        except BackendError as e:
            return False, str(e)
        except p.error as e:
            return False, f"the simulation did not answer: {e}"

    def attached(self) -> bool | None:
        """Whether this snake is joined to another in the world now."""
        if self.body is None or not self.has_rack:
            return None
        try:
            with self._lock:
                return self._joint() is not None
        except p.error:
            return None

    def _joint(self) -> tuple[int, int] | None:
        """(constraint id, other body) of this snake's attachment joint, from the server.

        Once a joint has been seen, the server is asked whether that one still exists
        (``getConstraintState``, one round trip; PyBullet prints "createConstraint failed"
        when it is gone); else the user-data tag is looked up after a sync
        (:func:`attachment_sim.joint_of`), which costs several round trips.
        """
        c = self.client_id
        if self._last_joint is not None:  # one round trip while joined, no sync
            bodies = att.constraint_alive(c, self._last_joint)
            if bodies is not None and self.body in bodies:
                return self._last_joint, bodies[1] if bodies[0] == self.body else bodies[0]
            self._last_joint = None
        found = att.joint_of(c, self.body, sync=True)
        if found is not None and att.constraint_alive(c, found[0]) is None:
            found = None  # a stale tag
        self._last_joint = None if found is None else found[0]
        return found

    def _set_attachment(self, engage: bool) -> tuple[bool, str]:
        self._require_open()
        c, me = self.client_id, self.body
        if not self.has_rack:
            return False, f"{self.body_name} has no attachment rack (joint {self.body_name}_rack)"
        with self._lock:
            others = {n: b for n, b in att.snakes(c, sync=True).items() if b != me}
            if not others:
                return False, "no other snake in the world"
            here = att.centre_pose(c, me)[0]
            name, other = min(others.items(), key=lambda nb: float(
                np.linalg.norm(att.centre_pose(c, nb[1])[0] - here)))
            joined = self._joint()
            st = att.pair_state(c, me, other)
        mine, theirs, align = st.racks[0], st.racks[1], st.alignments[0]
        if joined is not None and joined[1] != other:
            name = att.body_name(c, joined[1])
        if engage:
            if joined is not None:
                return False, f"already attached to {name}"
            if mine.moving:
                return False, f"the rack is moving ({mine.describe()})"
            if not align.aligned:
                return False, (
                    f"not aligned with {name} ({align.describe()}; need < "
                    f"{1e3 * att.ALIGN_POSITION_TOL:g} mm, < "
                    f"{math.degrees(att.ALIGN_ANGLE_TOL):g} deg)")
            return self._move_rack(True, lambda: (self._joint() or (0, None))[1] == other,
                                   f"attached to {name} ({align.describe()})",
                                   f"no joint with {name}", settled=att.RackState.deployed)
        if mine.moving:
            return False, f"the rack is moving ({mine.describe()})"
        if joined is None:
            if mine.retracted:
                return False, "already released"
            return self._move_rack(False, lambda: True,
                                   "rack retracted (the snakes were not attached)",
                                   "the rack did not retract")
        if not mine.deployed:
            return False, (f"the joint with {name} is held by {name}'s rack; release it "
                           f"from {name}")
        if theirs.deployed:
            ok, text = self._move_rack(False, lambda: True, "rack retracted",
                                       "the rack did not retract")
            return False, (f"{text}, but {name}'s rack still holds the joint; release it "
                           f"from {name} too")
        return self._move_rack(False, lambda: self._joint() is None, f"released from {name}",
                               f"the joint with {name} is still there")

    def _move_rack(self, deploy: bool, done, success: str, failure: str,
                   settled=att.RackState.retracted) -> tuple[bool, str]:
        """Command the rack and poll the world until ``done()`` and the rack has stopped at
        its end (``settled``: a RackState property), or time out."""
        with self._lock:
            att.command_rack(self.client_id, self.body, deploy)
        t0 = time.monotonic()
        while True:
            with self._lock:
                rack = att.rack_state(self.client_id, self.body)
                finished = settled.fget(rack) and not rack.moving and done()
            if finished:
                took = time.monotonic() - t0
                return True, f"{success}: rack {rack.describe()} after {took:.2f} s"
            if time.monotonic() - t0 >= self.attachment_timeout:
                break
            time.sleep(self.attachment_poll)
        if deploy:  # never leave a rack out that did not join
            with self._lock:
                att.command_rack(self.client_id, self.body, False)
        return False, (f"{failure} within {self.attachment_timeout:g} s (rack {rack.describe()})"
                       + ("; retracting it" if deploy else ""))

    # -- helpers --

    def _require_open(self) -> None:
        if self.body is None:
            raise BackendError("backend is not open")


class SharedMemoryPyBulletBackend(PyBulletBackend):
    """A :class:`PyBulletBackend` that connects to the sim node's world itself.

    :meth:`open` waits up to ``timeout`` s for the sim (:func:`connect_shared_memory`) and
    for the body; :meth:`close` disconnects (the joints keep their last goals).
    """

    def __init__(self, key: int, body_name: str, joint_names: Sequence[str], lower, upper,
                 *, timeout: float = 10.0, **kwargs):
        self.key = int(key)
        self.timeout = float(timeout)
        self._reconnect_tried = 0.0
        super().__init__(None, body_name, joint_names, lower, upper, lock=ShmLock(self.key),
                         body_timeout=self.timeout, **kwargs)

    def open(self) -> None:
        if self.client_id is None:
            self.client_id = connect_shared_memory(self.key, self.timeout, lock=self._lock)
        super().open()

    def _reconnect(self, error: BackendError) -> None:
        """After a failed call: PyBullet drops a shared-memory client whose command waited
        past COMMAND_TIMEOUT (a sim starved of CPU), and the sim may restart. If the client
        is gone, connect again (at most every RECONNECT_PERIOD s) and find the body again;
        re-raises ``error`` (or the reason the reconnection failed) meanwhile."""
        if self.client_id is not None:
            try:
                with self._lock:
                    if p.isConnected(physicsClientId=self.client_id):
                        raise error  # connected: a real failure of that call
            except p.error:
                pass
        now = time.monotonic()
        if now - self._reconnect_tried < RECONNECT_PERIOD:
            raise error
        self._reconnect_tried = now
        cid, self.client_id = self.client_id, None
        if cid is not None:
            try:
                with self._lock:
                    p.disconnect(physicsClientId=cid)
            except Exception:  # noqa: BLE001 - it is gone already
                pass
        self.client_id = connect_shared_memory(self.key, 0.0, lock=self._lock)
        super().open()

    def read(self) -> JointReading:
        try:
            if self.client_id is None:
                raise BackendError("lost the simulation (no shared-memory client)")
            return super().read()
        except BackendError as e:
            self._reconnect(e)
            return super().read()

    def write(self, positions) -> None:
        try:
            if self.client_id is None:
                raise BackendError("lost the simulation (no shared-memory client)")
            super().write(positions)
        except BackendError as e:
            self._reconnect(e)
            super().write(positions)

    def close(self) -> None:
        super().close()
        cid, self.client_id = self.client_id, None
        if cid is not None:
            try:
                with self._lock:
                    p.disconnect(physicsClientId=cid)
            except Exception:  # noqa: BLE001 - best effort, never raises
                pass
        try:
            self._lock.close()
        except Exception:  # noqa: BLE001
            pass

