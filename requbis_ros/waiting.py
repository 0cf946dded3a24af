"""Taking a control loop's messages itself, without an executor in between.

rclpy's executors rebuild their wait set in Python on every wake-up (about half a
millisecond here) and add a thread hand-off when the loop is not their thread. A control
loop that waits for one or two topics every tick (the sim for its drivers' goals, a
driver for the sim's states) instead waits on them itself: :class:`SubscriptionWaiter`
holds an rcl wait set over those subscriptions and takes their messages in the caller's
thread, as rclpy's own :func:`rclpy.wait_for_message` does. A ping-pong of JointState
messages between two processes takes about 0.5 ms this way against about 1 ms through
two SingleThreadedExecutors (measured on the 2-core machine, docs/DESIGN.md).

The subscriptions are created on an ordinary node, in a :class:`ManualCallbackGroup`, so
the node's executor (for its services, timers and other topics) never takes them.
:class:`LatestMessage` is the same for a topic a node needs only now and then (the joint
states a gait node blends from): it takes the newest message when asked, and no executor
wakes up for the ones in between (each executor wake-up costs about 1.3 ms of CPU here).

:data:`SWITCH_INTERVAL`: the nodes with a control loop beside their executor thread set
Python's GIL switch interval to it (default 5 ms), so that a loop thread woken by its
topic waits at most that long for an executor thread's Python to give up the GIL.
"""

from __future__ import annotations

import threading

from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, ShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition

SWITCH_INTERVAL = 0.0005  # s, sys.setswitchinterval of the sim and the drivers


class ManualCallbackGroup(CallbackGroup):
    """A callback group no executor runs: its entities are taken by a waiter."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        return None


class SubscriptionWaiter:
    """Waits on ``subscriptions`` (created with ``callback_group=group``) and runs their
    callbacks in the calling thread. :meth:`wake` (any thread) ends a wait early."""

    def __init__(self, context, subscriptions=()):
        self.context = context
        self.subscriptions = list(subscriptions)
        self._wake = GuardCondition(None, None, context=context)
        self._sigint = SignalHandlerGuardCondition(context=context)
        self._wait_set = None

    def add(self, subscription) -> None:
        self.subscriptions.append(subscription)
        self._wait_set = None

    def wake(self) -> None:
        try:
            self._wake.trigger()
        except Exception:  # noqa: BLE001 - destroyed at shutdown
            pass

    def spin_once(self, timeout: float) -> int:
        """Wait up to ``timeout`` s (0: do not wait) for messages, run the callback of each
        message taken; returns how many. Returns 0 at once when the context is shut down
        or after :meth:`wake`."""
        if not self.context.ok():
            return 0
        if self._wait_set is None:
            self._wait_set = _rclpy.WaitSet(len(self.subscriptions), 2, 0, 0, 0, 0,
                                            self.context.handle)
        ws = self._wait_set
        ws.clear_entities()
        for sub in self.subscriptions:
            ws.add_subscription(sub.handle)
        ws.add_guard_condition(self._wake.handle)
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(max(0, int(timeout * 1e9)))
        ready = ws.get_ready_entities("subscription")
        taken = 0
        for sub in self.subscriptions:
            if sub.handle.pointer in ready:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
                if got is not None:
                    taken += 1
                    sub.callback(got[0])
        return taken

    def destroy(self) -> None:
        self._wait_set = None
        for gc in (self._wake, self._sigint):
            try:
                gc.destroy()
            except Exception:  # noqa: BLE001 - already gone
                pass


class LatestMessage:
    """The newest message of a topic, taken when asked for (:meth:`take`), not by an
    executor: ``node.create_subscription(..., callback_group=ManualCallbackGroup())``
    with depth 1, so that the middleware keeps only the newest."""

    def __init__(self, subscription):
        self.subscription = subscription
        self.last = None  # the newest message taken so far

    def take(self):
        """The newest message (also one taken before), or None if none came yet."""
        sub = self.subscription
        while True:
            try:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:  # noqa: BLE001 - destroyed at shutdown
                return self.last
            if got is None:
                return self.last
            self.last = got[0]
            if sub.callback is not None:
                sub.callback(self.last)


class SpinThread:
    """Spins ``executor`` in a daemon thread until :meth:`stop` or ``context`` shuts down.
    A callback that raises is logged and the executor spins on (rclpy's spin() ends at the
    first exception, which would leave that executor's services unanswered for good).

    :meth:`stop` ends the thread before it shuts the executor down. rclpy's
    ``Executor.shutdown`` called from another thread destroys the guard condition the
    spinning thread waits on: the sim and the drivers segfaulted that way, now and then,
    at SIGINT (faulthandler: the spinning thread in ``_wait_for_ready_callbacks``, the
    main thread joining it after ``shutdown``). ``Executor.wake`` does not end a
    ``spin_once`` (it only makes the executor rebuild its wait set), so the thread is
    woken by a guard condition of the executor's node with a callback: work that ends the
    ``spin_once``."""

    def __init__(self, executor, context, logger, name: str):
        self.executor, self.context, self.name = executor, context, name
        self._logger = logger
        self._stop = threading.Event()
        node = executor.get_nodes()[0]
        self._wake = node.create_guard_condition(lambda: None)
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.context.ok() and not self._stop.is_set():
            try:
                self.executor.spin_once()
            except (ExternalShutdownException, ShutdownException):
                return
            except Exception as e:  # noqa: BLE001
                if not self.context.ok() or self._stop.is_set():
                    return
                self._logger.error(f"{self.name}: a callback failed: {e!r}")

    def stop(self, timeout: float = 5.0) -> bool:
        """End the thread (waiting up to ``timeout`` s for a callback that runs), then shut
        the executor down. False if the thread is still in a callback: the executor is
        then left alone (a daemon thread; the process is about to end)."""
        self._stop.set()
        try:
            self._wake.trigger()
        except Exception:  # noqa: BLE001 - the context is shut down: the thread ends anyway
            pass
        self.thread.join(timeout)
        if self.thread.is_alive():
            return False
        self.executor.shutdown(timeout_sec=1.0)
        return True


class WaiterThread:
    """Runs the callbacks of ``waiter`` (a :class:`SubscriptionWaiter`) in a daemon thread
    of its own, ``setup`` called first in it (its scheduling, say), until :meth:`stop` or
    the context shuts down. A callback that raises is logged and the thread waits on."""

    def __init__(self, waiter: SubscriptionWaiter, logger, name: str, setup=None):
        self.waiter, self.name = waiter, name
        self._logger, self._setup = logger, setup
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        if self._setup is not None:
            self._setup()
        while self.waiter.context.ok() and not self._stop.is_set():
            try:
                self.waiter.spin_once(1.0)
            except Exception as e:  # noqa: BLE001
                if not self.waiter.context.ok() or self._stop.is_set():
                    return
                self._logger.error(f"{self.name}: a callback failed: {e!r}")

    def stop(self, timeout: float = 5.0) -> bool:
        """End the thread (waiting up to ``timeout`` s for a callback that runs), then let
        the wait set go. False if the thread is still in a callback."""
        self._stop.set()
        self.waiter.wake()
        self.thread.join(timeout)
        if self.thread.is_alive():
            return False
        self.waiter.destroy()
        return True
