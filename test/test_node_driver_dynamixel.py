"""The driver node with ``backend:=dynamixel`` against the ``virtual_bus`` executable.

Both are real processes (see rosproc): the virtual bus emulates snake_a's seven servos on
a pty (no wire timing) with its JSON control socket for fault injection and register
reads; the driver runs in the namespace /snake_a with autostart. The tests talk to the
driver over ROS only (topics, services, lifecycle services, /diagnostics) and look at the
servos' registers through the control socket. Faults are injected one at a time and
removed again, so the tests share one bus and one driver.

The driver reports a fault on /diagnostics in its first control cycle after seeing it
(a few ms here); the deadlines below are generous for a loaded 2-core machine, and the
measured delays are printed (pytest -s).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from builtin_interfaces.msg import Duration  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from requbis_msgs.srv import SetAttachment  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from requbis_ros.core import model as m  # noqa: E402
from requbis_sim.virtual_bus import ControlClient  # noqa: E402

SNAKE = "snake_a"
NS = f"/{SNAKE}"
NAMES = m.joint_names(SNAKE)
IDS = list(range(1, 8))
START = 60.0  # s for a process to come up on a loaded 2-core machine
WAIT = 20.0  # s for something the driver does within a few cycles
QUERY_AGAIN = 2.0  # s without a reply to a query before it is asked again
FAULT = 10.0  # s: generous deadline for a fault to show on /diagnostics
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def ticks(q: float, dxl_id: int) -> int:
    if dxl_id in (1, 7):
        return round(2048 + q / (2 * math.pi) * 4096)
    return round(512 + q / math.radians(300) * 1024)


def trajectory(names, points) -> JointTrajectory:
    msg = JointTrajectory(joint_names=list(names))
    for t, pos in points:
        sec = math.floor(t)
        msg.points.append(JointTrajectoryPoint(
            positions=[float(x) for x in pos],
            time_from_start=Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)))))
    return msg


def start_bus(logs, env, name: str, servos: str | None = None):
    link, sock = str(logs / f"{name}.tty"), str(logs / f"{name}.sock")
    cmd = rosproc.node_command("virtual_bus", "requbis_sim.virtual_bus") + [
        "--link", link, "--control", sock, "--return-delay", "0"]
    cmd += ["--servos", servos] if servos else ["--snake", SNAKE]
    env = dict(env)
    if cmd[0] == sys.executable:
        env["PYTHONPATH"] = str(rosproc.REPO) + ":" + env.get("PYTHONPATH", "")
    proc = rosproc.NodeProcess(name, cmd, env=env, log_dir=logs).start()
    proc.wait_for_log("virtual_bus: control", START)
    return proc, link, sock


def start_driver(logs, env, link, label="driver", **params):
    # latency_timer 25: 52 ms before a reply counts as missing (a loaded machine's stalls
    # must not look like a silent servo)
    p = {"snake": SNAKE, "backend": "dynamixel", "port": link, "latency_timer": 25.0,
         "reprobe_period": 0.2, "reconnect_max_backoff": 0.5}
    p.update(params)
    return rosproc.start_node("driver", label=label, namespace=NS, params=p, log_dir=logs,
                              env=env)


class System:
    def __init__(self, bus, driver, ros, control, logs, env, link):
        self.bus, self.driver, self.ros, self.control = bus, driver, ros, control
        self.logs, self.env, self.link = logs, env, link
        self.procs = [bus, driver]
        self.states = ros.subscribe(f"{NS}/joint_states", JointState)
        self.diag = ros.subscribe("/diagnostics", DiagnosticArray)
        self.pub = ros.publisher(f"{NS}/joint_trajectory", JointTrajectory)
        node = ros.node
        self.rearm = node.create_client(Trigger, f"{NS}/rearm")
        self.attach = node.create_client(SetAttachment, f"{NS}/set_attachment")
        self.change_state = node.create_client(ChangeState, f"{NS}/driver/change_state")
        self.get_state = node.create_client(GetState, f"{NS}/driver/get_state")

    # -- helpers --
    def spin_until(self, predicate, timeout, message):
        return self.ros.spin_until(predicate, timeout, message, self.procs)

    def send(self, cmd, **args):
        reply = self.control.send(cmd, **args)
        assert reply.get("ok"), reply
        return reply

    def register(self, dxl_id: int, address: int, size: int = 2) -> int:
        data = self.send("read", id=dxl_id, address=address, length=size)["data"]
        return int.from_bytes(bytes(data), "little")

    def registers(self, address: int, size: int = 2) -> list[int]:
        return [self.register(i, address, size) for i in IDS]

    def call(self, client, request, timeout=WAIT):
        self.spin_until(lambda: client.service_is_ready(), START, f"service {client.srv_name}")
        future = client.call_async(request)
        if isinstance(request, GetState.Request):  # a query: asked again while unanswered
            # service_is_ready says the server has our request reader, not that it has
            # our reply reader; a server that has not discovered it within 100 ms drops the
            # reply ("failed to send response (timeout)", ros2/ros2#1253): seen once on a
            # loaded machine, right after the driver's start
            def answered():
                nonlocal future, asked
                if not future.done() and time.monotonic() > asked + QUERY_AGAIN:
                    client.remove_pending_request(future)
                    future, asked = client.call_async(request), time.monotonic()
                return future.done()

            asked = time.monotonic()
            self.spin_until(answered, timeout, f"reply of {client.srv_name}")
            return future.result()
        self.spin_until(future.done, timeout, f"reply of {client.srv_name}")
        return future.result()

    def status(self, name_part: str) -> DiagnosticStatus | None:
        """The newest status whose name contains ``name_part``."""
        for msg in reversed(self.diag.messages):
            for st in msg.status:
                if name_part in st.name:
                    return st
        return None

    def wait_status(self, name_part, level, text="", timeout=FAULT, since=None):
        """Until a status (received after message ``since``) has ``level`` and ``text``;
        returns (status, seconds waited)."""
        since = self.diag.count if since is None else since
        t0 = time.monotonic()

        def found():
            for msg in reversed(self.diag.since(since)):
                for st in msg.status:
                    if name_part in st.name and st.level == level and (
                            text in st.message):
                        return st
            return None
        st = self.spin_until(found, timeout, f"{name_part!r} at level {level} {text!r} "
                             f"(last: {self.status(name_part)})")
        return st, time.monotonic() - t0

    def values(self, st: DiagnosticStatus) -> dict:
        return {kv.key: kv.value for kv in st.values}

    def q(self) -> dict:
        last = self.states.last
        return dict(zip(last.name, last.position))

    def wait_at(self, goal, tol=0.02, timeout=WAIT):
        goal = np.asarray(goal, float)

        def there():
            if self.states.last is None or len(self.states.last.name) != 7:
                return False
            return np.all(np.abs(np.array(self.states.last.position) - goal) < tol)
        self.spin_until(there, timeout, f"joints at {goal.round(3).tolist()}")

    def home(self):
        self.pub.publish(trajectory(NAMES, [(0.3, [0.0] * 7)]))
        self.wait_at(np.zeros(7))

    def lifecycle(self, transition: int) -> bool:
        return self.call(self.change_state, ChangeState.Request(
            transition=Transition(id=transition))).success

    def state(self) -> int:
        return self.call(self.get_state, GetState.Request()).current_state.id


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    env = rosproc.isolated_env()
    logs = tmp_path_factory.mktemp("node_driver_dynamixel")
    from requbis_sim.attachment_board import AttachmentBoard

    board = AttachmentBoard().start()
    bus, link, sock = start_bus(logs, env, "virtual_bus")
    driver = start_driver(logs, env, link, attachment_port=board.port)
    ros = rosproc.RosClient("test_node_driver_dynamixel")
    control = ControlClient(sock)
    try:
        s = System(bus, driver, ros, control, logs, env, link)
        s.board = board
        driver.wait_for_log("holding", START)
        ros.wait_for_subscribers(s.pub, 1, START, s.procs)
        s.spin_until(lambda: s.states.count >= 5 and s.diag.count >= 2, START,
                     "joint states and diagnostics")
        yield s
    finally:
        control.close()
        ros.close()
        driver.stop()
        bus.stop()
        board.stop()


# --- configure, activate, follow --------------------------------------------------------


def test_autostart_configures_and_activates(system):
    s = system
    assert s.state() == State.PRIMARY_STATE_ACTIVE
    assert s.registers(24, 1) == [1] * 7  # torque on
    assert s.registers(5, 1) == [0] * 7  # return delay set from the factory 250 to 0
    assert s.status("driver: driver").level == OK
    for i in IDS:
        st, _ = s.wait_status(f"servo {i} ", OK, since=0)
        v = s.values(st)
        assert v["voltage_V"] == "12.0" and v["temperature_C"] == "30"
        assert v["model"] == ("MX-28" if i in (1, 7) else "AX-12A")
    # every joint, in order (a tick's joint states leave out a servo that did not answer in
    # it: on a loaded machine the emulator can be late for one)
    s.spin_until(lambda: s.states.last is not None and list(s.states.last.name) == NAMES,
                 WAIT, f"joint states of {NAMES}")


def test_trajectory_moves_the_goal_registers(system):
    s = system
    s.home()
    goal = [0.4, -0.3, 0.5, 0.2, -0.5, 0.3, -0.4]
    s.pub.publish(trajectory(NAMES, [(1.0, goal)]))
    seen = set()

    def followed():
        reg = s.register(3, 30)
        seen.add(reg)
        return s.registers(30) == [ticks(q, i) for q, i in zip(goal, IDS)]
    s.spin_until(followed, WAIT, "goal registers at the trajectory's end")
    # the goal went there through intermediate setpoints, not in one jump
    assert len([v for v in seen if ticks(0.0, 3) < v < ticks(0.5, 3)]) >= 2, sorted(seen)
    assert all(v != 0 for v in s.registers(32))  # moving speed never 0 (= no control)
    s.wait_at(goal)  # the servos moved there and the joint states read it from the bus


def test_joint_states_are_the_bus_readings(system):
    s = system
    s.home()
    s.spin_until(lambda: s.registers(36) == [ticks(0.0, i) for i in IDS], WAIT,
                 "servos at rest at 0")
    n = s.states.count
    s.spin_until(lambda: s.states.count > n + 5, WAIT, "joint states")
    window = s.states.since(n)
    assert sum(list(msg.name) == NAMES for msg in window) >= len(window) // 2
    for msg in window:  # (a reply missed under load leaves its joint out, never stale)
        assert set(msg.name) <= set(NAMES)
        assert np.all(np.abs(np.array(msg.position)) < 0.003)
    # stamped with the time of the reads, on the node (wall) clock
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    assert abs(stamp - time.time()) < 5.0


def test_lifecycle_deactivate_and_activate(system):
    s = system
    assert s.lifecycle(Transition.TRANSITION_DEACTIVATE)
    assert s.state() == State.PRIMARY_STATE_INACTIVE
    assert s.registers(24, 1) == [0] * 7  # torque off
    since = s.driver.log_offset()
    s.pub.publish(trajectory(NAMES, [(0.3, [0.2] * 7)]))
    s.driver.wait_for_log("trajectory refused: the driver is not active", WAIT, since=since)
    s.send("position", id=2, position=600, goal_too=False)  # moved by hand while limp
    assert s.register(2, 30) != 600
    assert s.lifecycle(Transition.TRANSITION_ACTIVATE)
    assert s.registers(24, 1) == [1] * 7
    assert s.register(2, 30) == 600  # holds where it was found
    s.home()


# --- faults ----------------------------------------------------------------------------


def test_silent_servo(system):
    s = system
    s.home()
    since = s.diag.count
    s.send("silence", id=3)
    st, first = s.wait_status("servo 3 ", WARN, "no valid reply", since=since)
    st, dropped = s.wait_status("servo 3 ", ERROR, "dropped from the loop", since=since)
    print(f"\nsilence: WARN after {first * 1e3:.0f} ms, ERROR (dropped) after "
          f"{dropped * 1e3:.0f} ms")
    assert s.wait_status("driver: bus", WARN, "IDs [3] dropped", since=since)
    # its stale value is not republished; the others carry on and still move
    n = s.states.count
    s.pub.publish(trajectory([NAMES[1], NAMES[3]], [(0.3, [0.3, -0.3])]))
    s.spin_until(lambda: abs(s.q().get(NAMES[1], 0) - 0.3) < 0.02, WAIT, "joint 1 moved")
    assert all(NAMES[2] not in msg.name for msg in s.states.since(n)[2:])
    assert s.driver.alive()
    since = s.diag.count
    s.send("silence", id=3, on=False)
    s.wait_status("servo 3 ", OK, since=since)
    s.spin_until(lambda: NAMES[2] in s.states.last.name, WAIT, "joint 2 published again")
    s.home()


def test_corrupt_replies(system):
    s = system
    before = int(s.values(s.status("servo 4 "))["corrupt_replies"])
    since = s.diag.count
    s.send("corrupt", count=3, id=4)
    s.spin_until(lambda: int(s.values(s.status("servo 4 "))["corrupt_replies"]) >= before + 3,
                 FAULT, "the damaged replies counted")
    st = s.status("servo 4 ")
    assert int(s.values(st)["retries"]) >= 1
    assert s.driver.alive()
    s.wait_status("servo 4 ", OK, since=since)


def test_overload_shutdown_and_rearm(system):
    s = system
    s.home()
    since = s.diag.count
    s.send("overload", id=1)
    st, delay = s.wait_status("servo 1 ", ERROR, "overload shutdown", since=since)
    print(f"\noverload: ERROR after {delay * 1e3:.0f} ms")
    assert s.values(st)["torque_limit"] == "0"
    res = s.call(s.rearm, Trigger.Request())
    assert not res.success and "again" in res.message  # the cause is still there
    s.send("overload", id=1, on=False)
    res = s.call(s.rearm, Trigger.Request())
    assert res.success and "re-armed ID 1" in res.message, res.message
    assert s.register(1, 34) == 1023
    s.wait_status("servo 1 ", OK)
    s.home()  # and it drives again


def test_voltage_out_of_range(system):
    s = system
    since = s.diag.count
    s.send("voltage", volts=5.0)
    st, delay = s.wait_status("servo 2 ", WARN, "input voltage 5.0 V", since=since)
    print(f"\nvoltage: WARN after {delay * 1e3:.0f} ms")
    assert s.values(st)["voltage_V"] == "5.0"
    since = s.diag.count
    s.send("voltage", volts=12.0)
    s.wait_status("servo 2 ", OK, since=since)
    assert s.driver.alive()


def test_unplug_and_replug(system):
    s = system
    s.home()
    since = s.diag.count
    s.send("unplug")
    st, delay = s.wait_status("driver: bus", ERROR, "port lost", since=since)
    print(f"\nunplug: ERROR after {delay * 1e3:.0f} ms")
    n = s.states.count
    # meanwhile the servos lose power (torque off) and one is moved by hand
    s.send("power_cycle")
    s.send("position", id=5, position=600, goal_too=False)
    assert s.register(5, 30) != 600 and s.registers(24, 1) == [0] * 7
    assert s.driver.alive()
    since = s.diag.count
    s.send("replug")
    st, _ = s.wait_status("driver: bus", OK, since=since)
    assert int(s.values(st)["reconnects"]) >= 1
    s.spin_until(lambda: s.states.count > n + 5, WAIT, "joint states again")
    # re-arming runs in the driver's own time: wait for torque to be back on every servo
    s.spin_until(lambda: s.registers(24, 1) == [1] * 7, WAIT, "torque on again")
    # verified again and torque-safe: goal = where it is (no jump), then torque as before
    assert s.register(5, 30) == 600 and s.registers(24, 1) == [1] * 7
    assert s.registers(5, 1) == [0] * 7  # return delay checked again (EEPROM kept it)
    s.home()


def test_set_attachment(system):
    """The driver reaches the attachment board (its emulator on a pty) through pyserial."""
    s = system
    res = s.call(s.attach, SetAttachment.Request(engage=True))
    assert res.success and "rack deployed" in res.message, res.message
    assert abs(s.board.horn_deg - 90.0) < 5.0
    res = s.call(s.attach, SetAttachment.Request(engage=False))
    assert res.success and "retracted" in res.message, res.message
    assert abs(s.board.horn_deg) < 5.0
    assert s.values(s.status("driver: bus"))["attachment"] == "retracted" or s.spin_until(
        lambda: s.values(s.status("driver: bus"))["attachment"] == "retracted", WAIT,
        "the attachment state on /diagnostics")


# --- start-up failures and exit --------------------------------------------------------


def test_missing_servo_fails_naming_the_id(system):
    bus, link, _ = start_bus(system.logs, system.env, "bus_missing_4",
                             servos="1:mx,2:ax,3:ax,5:ax,6:ax,7:mx")
    try:
        driver = rosproc.start_node(
            "driver", label="driver_missing", namespace="/missing", log_dir=system.logs,
            env=system.env, params={"snake": SNAKE, "backend": "dynamixel", "port": link,
                                    "latency_timer": 25.0, "ping_retries": 2})
        assert driver.wait_exit(START) == 1
        text = driver.log_text()
        assert "cannot run the driver" in text and "ID 4 (snake_a_joint_3, AX-12A)" in text
        assert "Traceback" not in text
    finally:
        bus.stop()


def test_sigint_turns_the_torque_off(system):
    s = system
    assert s.registers(24, 1) == [1] * 7
    assert s.driver.stop() == 0
    assert "Traceback" not in s.driver.log_text()
    assert s.registers(24, 1) == [0] * 7


# --- the sim backend through the same lifecycle -----------------------------------


def test_sim_backend_lifecycle(tmp_path):
    """configure = wait for the sim's states, activate = hold the present positions,
    deactivate = limp, activate again, and autostart false waits unconfigured."""
    env = rosproc.isolated_env()
    sim = rosproc.start_node("sim", log_dir=tmp_path, env=env)
    driver = rosproc.start_node(
        "driver", label="driver_sim", namespace=NS, log_dir=tmp_path, env=env,
        params={"snake": SNAKE, "use_sim_time": True, "autostart": False,
                "connect_timeout": START})
    ros = rosproc.RosClient("test_sim_lifecycle")
    try:
        s = System(sim, driver, ros, None, tmp_path, env, "")
        assert s.state() == State.PRIMARY_STATE_UNCONFIGURED
        st, _ = s.wait_status("driver: driver", WARN, "unconfigured")
        assert s.lifecycle(Transition.TRANSITION_CONFIGURE)
        assert s.state() == State.PRIMARY_STATE_INACTIVE
        assert s.states.count == 0  # nothing published before activation
        assert s.lifecycle(Transition.TRANSITION_ACTIVATE)
        driver.wait_for_log("holding", WAIT)
        s.spin_until(lambda: s.states.count >= 5, WAIT, "joint states")
        s.pub.publish(trajectory(NAMES[2:3], [(0.5, [0.5])]))
        s.spin_until(lambda: abs(s.q()[NAMES[2]] - 0.5) < 0.03, START, "joint 2 moved")
        assert s.lifecycle(Transition.TRANSITION_DEACTIVATE)
        n = s.states.count
        s.spin_until(lambda: s.status("driver: driver") is not None and "inactive" in s.status(
            "driver: driver").message, WAIT, "inactive on /diagnostics")
        assert s.states.count <= n + 1
        assert s.lifecycle(Transition.TRANSITION_ACTIVATE)
        assert s.lifecycle(Transition.TRANSITION_DEACTIVATE)
        assert s.lifecycle(Transition.TRANSITION_CLEANUP)
        assert s.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert driver.stop() == 0 and "Traceback" not in driver.log_text()
    finally:
        ros.close()
        driver.stop()
        sim.stop()
