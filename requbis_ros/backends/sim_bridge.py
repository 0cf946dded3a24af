"""The driver's simulation backend: the sim node's servos over ROS topics (no PyBullet here).

The sim (:mod:`requbis_sim.sim_node`, another process) is to this backend what the servo
bus is to the dynamixel backend. Per snake it publishes what the servos measure on
``/<snake>/_sim/joint_states`` every control period, takes goals on
``/<snake>/_sim/joint_command`` (sensor_msgs/JointState, names and positions; a goal is
held until the next one), switches the torque with ``/<snake>/_sim/set_torque``
(std_srvs/SetBool) and moves the attachment rack with ``/<snake>/_sim/set_attachment``.

- :meth:`read` returns the next state the sim publishes, waiting for it (up to
  ``state_timeout`` wall s, then BackendError): the sim's states pace the driver's control
  ticks (:attr:`paced`), as replies pace a bus loop. A state is returned once; a state
  that was not returned before the next one arrived is skipped, never returned late. The
  reading carries the state's sim time (``clock_ns``): the driver ticks at that time.
- :meth:`write` publishes the goals stamped with the state they answer, which is what the
  sim's lockstep waits for; a goal outside the limits is refused (BackendError), as always.
- Both go serialized (:mod:`requbis_ros.joint_state_cdr`): no rclpy message objects in the
  loop; the reading carries the state's bytes, which the driver republishes as its joint
  states.
- A sim that restarts (its clock goes back) is reported and :meth:`take_resync` makes the
  driver hold the present positions, as after a servo that came back; a sim that stops is
  reported by :meth:`read` and on ``/diagnostics`` and survived.
- Each sim has an identity, the frame id of its states. The backend follows one sim:
  ``sim_identity`` (bringup gives its sim's) or else the first it hears, and a new one
  only after the one followed fell silent for ``state_timeout`` (a restarted sim). States
  of any other sim (a second suite's on the same domain) are not used, counted and logged
  once per identity; the goals carry the identity followed, and a sim ignores goals that
  do not carry its own.

The backend's ROS entities live on a node of their own, ``/<snake>/sim_bridge``: the states
are taken by :meth:`read` itself, in the control loop's thread
(:class:`requbis_ros.waiting.SubscriptionWaiter`, no executor in between), and the node's
executor, in a thread of its own, serves the rest (the attached topic, the service calls,
which can then wait from any thread). The rclpy context is passed in (the driver's), so
the bridge shares its process's DDS participant.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Sequence

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from requbis_msgs.srv import SetAttachment
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from ..core.echo import show
from ..joint_state_cdr import CdrError, JointStateCodec
from ..node_glue import LATCHED, RELIABLE, check_identity, sim_bus
from ..waiting import ManualCallbackGroup, SpinThread, SubscriptionWaiter
from .base import (
    ATTACHMENT_TIMEOUT,
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    BackendError,
    DiagStatus,
    JointReading,
    ServoBackend,
)

FOREIGN_LOGGED = 8  # other sims' identities logged (then counted only)


class SimBridgeBackend(ServoBackend):
    """One snake's simulated servos, reached through the sim node's topics."""

    torque_off_at_exit = False  # the simulated servos keep holding when the driver exits
    paced = True  # read() waits for the sim's next state: the sim paces the control ticks

    def __init__(self, snake: str, joint_names: Sequence[str], lower, upper, *,
                 context=None, connect_timeout: float = 10.0, state_timeout: float = 2.0,
                 service_timeout: float = 5.0,
                 attachment_timeout: float = ATTACHMENT_TIMEOUT, sim_identity: str = ""):
        super().__init__(joint_names, lower, upper)
        for name, value in (("connect_timeout", connect_timeout),
                            ("state_timeout", state_timeout),
                            ("service_timeout", service_timeout),
                            ("attachment_timeout", attachment_timeout)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.snake = snake
        self.context = context
        self.connect_timeout = float(connect_timeout)
        self.state_timeout = float(state_timeout)
        self.service_timeout = float(service_timeout)
        self.attachment_timeout = float(attachment_timeout)
        self.topic = sim_bus(snake)
        self._index = {n: i for i, n in enumerate(self.joint_names)}
        self.fixed_identity = check_identity("sim_identity", sim_identity)
        self.identity = self.fixed_identity  # of the sim followed
        self._following = bool(self.fixed_identity)  # (else: none heard yet)
        self._codec = JointStateCodec(self.joint_names, self.identity)  # the goals
        self._foreign = 0  # states of another sim, not used
        self._foreign_at = -float("inf")  # monotonic s of the last of them
        self._new_sim = False  # following a new identity: resync at its first state
        self._foreign_ids: set[str] = set()  # logged once each (up to FOREIGN_LOGGED)
        self._lock = threading.Lock()  # events and resync: set by read(), taken by others
        self._state: tuple | None = None  # (stamp ns, q, v, e, monotonic receipt)
        self._seq = 0  # states received
        self._taken = 0  # seq of the state read() returned last
        self._answer_ns = 0  # stamp of that state: what write() answers
        self._woken = False
        self._attached: bool | None = None
        self._torque_on = False
        self._resync = False
        self._events: list[tuple[int, str]] = []
        self._bad_names = ""
        self._lost = False
        self._restarts = 0
        self._node = None
        self._executor = None
        self._thread: threading.Thread | None = None

    # -- connection --

    def open(self) -> None:
        if self._node is not None:
            return
        context = self.context or rclpy.get_default_context()
        if not context.ok():
            raise BackendError("the ROS context is shut down")
        # not the process's -p/-r arguments: no use_sim_time (its /clock subscription would
        # wake this node's executor for nothing), no parameter services
        self._node = rclpy.create_node("sim_bridge", namespace=f"/{self.snake}",
                                       context=context, use_global_arguments=False,
                                       start_parameter_services=False)
        self._pub = self._node.create_publisher(JointState, f"{self.topic}/joint_command",
                                                RELIABLE)
        self._waiter = SubscriptionWaiter(context, [self._node.create_subscription(
            JointState, f"{self.topic}/joint_states", self._on_state, RELIABLE,
            callback_group=ManualCallbackGroup(), raw=True)])
        self._node.create_subscription(Bool, f"{self.topic}/attached", self._on_attached,
                                       LATCHED)
        self._torque_client = self._node.create_client(SetBool, f"{self.topic}/set_torque")
        self._attach_client = self._node.create_client(SetAttachment,
                                                       f"{self.topic}/set_attachment")
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self._node)
        self._thread = SpinThread(self._executor, context, self._node.get_logger(),
                                  f"{self.snake}-sim-bridge")
        deadline = time.monotonic() + self.connect_timeout
        while not (self._seq or self._bad_names) and time.monotonic() < deadline:
            if not context.ok():  # Ctrl-C while waiting for the sim
                self.close()
                raise BackendError("interrupted while waiting for the sim")
            self._waiter.spin_once(deadline - time.monotonic())
        got = self._seq > 0
        if self._bad_names:
            reason = self._bad_names
        elif not got and self._foreign:
            reason = (f"no joint states of the sim {self.fixed_identity} (sim_identity) on "
                      f"{self.topic}/joint_states within {self.connect_timeout:g} s; "
                      f"{self._foreign} of another sim ({', '.join(sorted(self._foreign_ids))})"
                      f" on ROS domain {os.environ.get('ROS_DOMAIN_ID', '0')} not used")
        elif not got:
            reason = (f"no joint states on {self.topic}/joint_states within "
                      f"{self.connect_timeout:g} s (is the sim running, on this ROS domain?)")
        else:
            self._torque_on = True  # the sim's servos start holding their positions
            return
        self.close()
        raise BackendError(reason)

    def close(self) -> None:
        node, self._node = self._node, None
        if node is None:
            return
        try:
            if self._thread is not None:
                self._thread.stop(timeout=2.0)
            self._waiter.destroy()
            node.destroy_node()
        except Exception:  # noqa: BLE001 - best effort, never raises
            pass

    # -- the sim's topics (states: taken by read(); attached: the bridge's executor) --

    def _on_state(self, data: bytes) -> None:
        n = len(self.joint_names)
        if not (self._following and self._codec.has_frame_id(data)) and \
                not self._follow(data):
            return
        try:
            stamp_ns, names, q, v, e = JointStateCodec.decode(data)
        except CdrError as err:
            self._bad_names = f"the sim's states on {self.topic}/joint_states: {err}"
            return
        if names != self.joint_names:
            try:
                order = np.argsort([self._index[name] for name in names])
            except KeyError:
                order = []
            if len(order) != n:
                self._bad_names = (f"the sim's states on {self.topic}/joint_states are for "
                                   f"{names[:8]}, not {self.joint_names}")
                return
            data = None  # not in the driver's order: it builds its own joint states
        else:
            order = slice(None)
        if not (len(q) == len(v) == len(e) == n):
            self._bad_names = (f"the sim's states on {self.topic}/joint_states have "
                               f"{len(q)}/{len(v)}/{len(e)} values for {n} joints")
            return
        q, v, e = q[order].copy(), v[order].copy(), e[order].copy()
        with self._lock:
            if self._state is not None and (stamp_ns < self._state[0] or self._new_sim):
                self._restarts += 1
                self._resync = True
                self._torque_on = True  # a new sim's servos hold their positions
                self._events.append((DIAG_WARN, (
                    f"{self.snake}: the sim restarted (" + (
                        f"a new identity, {self.identity}" if self._new_sim else
                        f"its clock went back from {self._state[0] * 1e-9:.3f} to "
                        f"{stamp_ns * 1e-9:.3f} s") + "): holding the present positions")))
            self._new_sim = False
            if self._lost:
                self._lost = False
                self._events.append((DIAG_OK, f"{self.snake}: joint states from the sim again"))
            self._state = (stamp_ns, q, v, e, time.monotonic(), data)
            self._seq += 1

    def _follow(self, data: bytes) -> bool:
        """A state whose frame id is not the identity followed: True when it is to be used
        (the first sim heard, or a new one after the one followed fell silent for
        state_timeout: followed from now on), else False (counted; logged once per
        identity)."""
        try:
            other = JointStateCodec.frame_id_of(data)
        except CdrError as err:
            self._bad_names = f"the sim's states on {self.topic}/joint_states: {err}"
            return False
        state = self._state
        silent = state is None or time.monotonic() - state[4] > self.state_timeout
        if not self.fixed_identity and (not self._following or silent):
            with self._lock:
                if self._following:
                    self._events.append((DIAG_WARN, (
                        f"{self.snake}: following a new sim (identity {show(other)}): the "
                        f"sim {self.identity} has sent no state for "
                        f"{time.monotonic() - state[4]:.1f} s")))
                else:
                    self._events.append((DIAG_OK, f"{self.snake}: following the sim "
                                                  f"{show(other)} (its identity)"))
                self.identity = other
                self._codec = JointStateCodec(self.joint_names, other)
                self._new_sim = state is not None
                self._following = True
            return True
        self._foreign += 1
        self._foreign_at = time.monotonic()
        if other not in self._foreign_ids and len(self._foreign_ids) < FOREIGN_LOGGED:
            self._foreign_ids.add(other)
            with self._lock:
                self._events.append((DIAG_ERROR, (
                    f"{self.snake}: a second sim (identity {show(other)}) publishes on "
                    f"{self.topic}/joint_states on ROS domain "
                    f"{os.environ.get('ROS_DOMAIN_ID', '0')}: its states are not used; this "
                    f"driver follows the sim {show(self.identity)}"
                    + (" (sim_identity)" if self.fixed_identity else "")
                    + " (logged once per identity; counted as foreign_states)")))
        return False

    def _on_attached(self, msg: Bool) -> None:
        self._attached = bool(msg.data)

    # -- interface --

    def read(self) -> JointReading:
        """The sim's next state (see the module doc); BackendError after state_timeout."""
        self._require_open()
        self._woken = False
        deadline = time.monotonic() + self.state_timeout
        while self._seq == self._taken:
            remaining = deadline - time.monotonic()
            if not self._waiter.context.ok():  # shut down (Ctrl-C): not a silent sim
                raise BackendError("interrupted: the node is shutting down")
            if self._woken or remaining <= 0:
                if not self._woken and not self._lost:
                    self._lost = True
                    with self._lock:
                        self._events.append((DIAG_ERROR, (
                            f"{self.snake}: no joint states from the sim for "
                            f"{self.state_timeout:g} s (is it running?)")))
                raise BackendError(
                    "interrupted" if self._woken else
                    f"no joint states on {self.topic}/joint_states for {self.state_timeout:g} s")
            self._waiter.spin_once(remaining)
        stamp_ns, q, v, e, received, raw = self._state
        self._taken = self._seq
        self._answer_ns = stamp_ns
        return JointReading(positions=q, velocities=v, efforts=e, stamp=received,
                            clock_ns=stamp_ns, raw=raw)

    def wake(self) -> None:
        """Make a read() that is waiting return (BackendError 'interrupted')."""
        self._woken = True
        if self._node is not None:
            self._waiter.wake()

    def write(self, positions) -> None:
        self._require_open()
        q = self.check_goal(positions)
        if not self._torque_on:
            raise BackendError("torque is off; enable it before writing goals")
        try:
            self._pub.publish(self._codec.encode(self._answer_ns, q))
        except Exception as e:  # noqa: BLE001 - the context is shutting down
            raise BackendError(f"publishing the goals failed: {e}") from e

    def torque(self, enable: bool) -> None:
        self._require_open()
        ok, text = self._call(self._torque_client, SetBool.Request(data=bool(enable)),
                              self.service_timeout)
        if not ok:
            raise BackendError(f"torque {'on' if enable else 'off'}: {text}")
        self._torque_on = bool(enable)

    def set_attachment(self, engage: bool) -> tuple[bool, str]:
        if self._node is None:
            return False, "the backend is not open"
        return self._call(self._attach_client, SetAttachment.Request(engage=bool(engage)),
                          self.attachment_timeout)

    def attached(self) -> bool | None:
        return self._attached

    def take_resync(self) -> np.ndarray | None:
        with self._lock:
            resync, self._resync = self._resync, False
        return np.ones(len(self.joint_names), dtype=bool) if resync else None

    def take_events(self) -> list[tuple[int, str]]:
        with self._lock:
            events, self._events = self._events, []
        return events

    def diagnostics(self) -> list[DiagStatus]:
        state, lost = self._state, self._lost
        age = time.monotonic() - state[4] if state is not None else float("inf")
        values = {"topic": f"{self.topic}/joint_states", "states": self._seq,
                  "restarts": self._restarts, "state_age_s": f"{age:.3f}",
                  "sim_identity": self.identity, "foreign_states": self._foreign,
                  "sim_time": f"{state[0] * 1e-9:.3f}" if state else ""}
        if lost:
            return [DiagStatus(DIAG_ERROR, "sim bridge", f"no joint states from the sim for "
                               f"{age:.1f} s", self.snake, values)]
        if time.monotonic() - self._foreign_at < max(self.state_timeout, 5.0):
            return [DiagStatus(DIAG_WARN, "sim bridge", f"joint states from the sim "
                               f"{self.identity}; those of another sim on this domain not "
                               f"used ({self._foreign} so far)", self.snake, values)]
        return [DiagStatus(DIAG_OK, "sim bridge", "joint states from the sim", self.snake,
                           values)]

    # -- helpers --

    def _call(self, client, request, timeout: float) -> tuple[bool, str]:
        """(success, message) of a service call of the sim, waiting up to ``timeout`` s."""
        if not client.wait_for_service(timeout_sec=min(timeout, self.service_timeout)):
            return False, f"the sim's service {client.srv_name} is not available"
        try:
            res = client.call(request, timeout_sec=timeout)
        except Exception as e:  # noqa: BLE001 - e.g. the context shut down meanwhile
            return False, f"{client.srv_name} failed: {e}"
        if res is None:
            return False, f"no answer from {client.srv_name} within {timeout:g} s"
        return bool(res.success), str(res.message)

    def _require_open(self) -> None:
        if self._node is None:
            raise BackendError("backend is not open")
