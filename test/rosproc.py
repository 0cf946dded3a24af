"""Test helpers for node tests: node processes, an in-process ROS client, polling waits.

Node processes (:func:`start_node`) run the installed executables from
``install/requbis_ros/lib/requbis_ros/`` when colcon has built them and the workspace
environment is active (what ``ros2 run`` runs), else ``python -m <module>`` from the source
tree; ``REQUBIS_TEST_FROM_SOURCE=1`` forces the source. Each process writes stdout and
stderr to a log file, which the tests can poll (:meth:`NodeProcess.wait_for_log`) and
which failures quote. :meth:`NodeProcess.stop`
sends SIGINT and escalates to SIGTERM and SIGKILL; processes still running when Python
exits are stopped the same way.

The ROS environment comes from the caller (``make test`` sets ``ROS_DOMAIN_ID`` per run and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``); :func:`isolated_env` only fills in what is
missing, for a bare ``pytest`` run.

A whole suite (:func:`start_bringup`) is bringup with its log here, and its client the
commander (``requbis_ros.commander.Commander(process)``), as a user's script has.

Waits poll with deadlines (:func:`wait_until`, :meth:`RosClient.spin_until`) and never
sleep for a fixed time: on a loaded 2-core machine a process may need seconds to start.

Example::

    env = rosproc.isolated_env()
    sim = rosproc.start_node("sim", log_dir=tmp)
    sim.wait_for_log("world up", timeout=30)
    ros = rosproc.RosClient()
    states = ros.subscribe("/snake_a/joint_states", JointState)
    ros.spin_until(lambda: states.last is not None, 20, procs=[sim])
    ...
    ros.close(); sim.stop()
"""

from __future__ import annotations

import atexit
import collections
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

REPO = Path(__file__).resolve().parents[1]
INSTALL_LIB = REPO / "install" / "requbis_ros" / "lib" / "requbis_ros"

# executable name (setup.py console_scripts) -> module with main()
MODULES = {
    "sim": "requbis_sim.sim_node",
    "driver": "requbis_ros.driver_node",
    "gait": "requbis_ros.gait_node",
    "mode_manager": "requbis_ros.mode_manager",
    "recorder": "requbis_ros.recorder_node",
    "live_view": "requbis_ros.live_view",
}

DEFAULT_STOP_TIMEOUT = 15.0


# --- environment ----------------------------------------------------------------------


def isolated_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for this process and its node processes.

    Sets in ``os.environ``, where missing: ``ROS_DOMAIN_ID`` (random 1..100),
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``ROS_LOG_DIR`` (a temporary directory).
    Call it before ``rclpy.init``. Returns a copy with unbuffered output for children.
    """
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="requbis-ros-log-"))
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONFAULTHANDLER"] = "1"  # a crash in a node prints its threads' stacks
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "1"  # line-buffered log lines
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env.update(extra or {})
    return env


# The first name of isolated_env, used by other test modules; not a test itself.
test_env = isolated_env
test_env.__test__ = False


def _installed(executable: str) -> Path | None:
    """The colcon-installed script, if it exists and this environment can run it."""
    script = INSTALL_LIB / executable
    if os.environ.get("REQUBIS_TEST_FROM_SOURCE") == "1":
        return None
    if not (script.is_file() and os.access(script, os.X_OK)):
        return None
    # the script needs the workspace environment (install/setup.bash, env.sh): its
    # site-packages on PYTHONPATH; without it the script cannot find its package
    path = os.environ.get("PYTHONPATH", "").split(os.pathsep)
    sites = (REPO / "install" / "requbis_ros" / "lib").glob("python3*/site-packages")
    if not any(str(site) in path for site in sites):
        return None
    with open(script, "rb") as f:
        first = f.readline().decode(errors="replace").strip()
    if first.startswith("#!"):
        interpreter = first[2:].split()[0] if first[2:].split() else ""
        if interpreter and not os.access(interpreter, os.X_OK):
            return None  # built by another environment (e.g. a deleted .venv)
    return script


def node_command(executable: str, module: str | None = None) -> list[str]:
    """Command running ``executable``: the installed script, else ``python -m module``."""
    script = _installed(executable)
    if script is not None:
        return [str(script)]
    return [sys.executable, "-m", module or MODULES[executable]]


def _format_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    return str(v)


def ros_args(params: Mapping[str, Any] | None = None, remaps: Mapping[str, str] | None = None,
             namespace: str | None = None, name: str | None = None,
             log_level: str | None = None, params_file: str | os.PathLike | None = None
             ) -> list[str]:
    """``--ros-args`` for a node: parameters (``-p``), remaps and namespace (``-r``).

    Empty (no ``--ros-args`` at all) when there is nothing to pass.
    """
    args = ["--ros-args"]
    if params_file:
        args += ["--params-file", str(params_file)]
    for k, v in (params or {}).items():
        args += ["-p", f"{k}:={_format_value(v)}"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    if name:
        args += ["-r", f"__node:={name}"]
    for k, v in (remaps or {}).items():
        args += ["-r", f"{k}:={v}"]
    if log_level:
        args += ["--log-level", log_level]
    return args if len(args) > 1 else []  # nothing to pass: no bare --ros-args


def other_domain_env(env: Mapping[str, str]) -> dict[str, str]:
    """``env`` on another ROS domain (101..200, away from make test's 1..100): for a second
    sim in a test, which on the same domain would be refused (or mix with the first)."""
    out = dict(env)
    base = int(env.get("ROS_DOMAIN_ID", "0"))
    out["ROS_DOMAIN_ID"] = str(101 + (base + random.randint(1, 98)) % 100)
    return out


# --- polling --------------------------------------------------------------------------


class WaitTimeout(AssertionError):
    pass


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.02,
               message: str = "condition", procs: Iterable["NodeProcess"] = (),
               pause: Callable[[], Any] | None = None) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` s.

    Between polls it sleeps ``interval`` s, or calls ``pause`` (e.g. spins a node).
    Fails early, with the log tails, if one of ``procs`` exits.
    """
    procs = list(procs)
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        for proc in procs:
            proc.check_alive()
        if time.monotonic() >= deadline:
            raise WaitTimeout(f"timed out after {timeout:g} s waiting for {message}"
                              + "".join(p.describe() for p in procs))
        if pause is None:
            time.sleep(interval)
        else:
            pause()


# --- node processes -------------------------------------------------------------------

_LIVE: set["NodeProcess"] = set()  # started and not yet stopped


class NodeProcess:
    """One node (or any command) in its own process, output to ``log_path``."""

    def __init__(self, label: str, cmd: Sequence[str], env: Mapping[str, str] | None = None,
                 log_dir: str | os.PathLike | None = None, cwd: str | os.PathLike | None = None):
        self.label = label
        self.cmd = list(cmd)
        self.env = dict(env if env is not None else isolated_env())
        log_dir = Path(log_dir or tempfile.mkdtemp(prefix="requbis-test-"))
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"{label}-{time.strftime('%H%M%S')}-{id(self):x}.log"
        self.cwd = str(cwd or REPO)
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self) -> "NodeProcess":
        self._log = open(self.log_path, "wb")
        self._log.write(("$ " + " ".join(self.cmd) + "\n").encode())
        self._log.flush()
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=self.env, cwd=self.cwd,
                                     start_new_session=True)
        _LIVE.add(self)
        return self

    # -- state --

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll() if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def check_alive(self) -> None:
        if not self.alive():
            raise AssertionError(f"{self.label} exited with {self.returncode}" + self.describe())

    # -- output --

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_offset(self) -> int:
        """Current length of the log: pass it as ``since`` to look only at newer output."""
        return len(self.log_text())

    def describe(self, lines: int = 40) -> str:
        tail = "\n".join(self.log_text().splitlines()[-lines:])
        return f"\n--- {self.label} (pid {self.proc.pid if self.proc else '-'}, " \
               f"rc {self.returncode}) log {self.log_path}:\n{tail}\n---"

    def find_log(self, pattern: str | re.Pattern, since: int = 0) -> re.Match | None:
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        return rx.search(self.log_text(), since)

    def wait_for_log(self, pattern: str | re.Pattern, timeout: float, since: int = 0,
                     allow_exit: bool = False) -> re.Match:
        """Poll the log for a regex (from offset ``since``); fail if the process exits first."""
        def found():
            m = self.find_log(pattern, since)
            if m is None and not allow_exit:
                self.check_alive()
            return m
        try:
            return wait_until(found, timeout, interval=0.05, message=f"{pattern!r} in the log")
        except WaitTimeout as e:
            raise WaitTimeout(str(e) + self.describe()) from None

    # -- ending --

    def wait_exit(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise WaitTimeout(f"{self.label} still running after {timeout:g} s"
                              + self.describe()) from None

    def stop(self, timeout: float = DEFAULT_STOP_TIMEOUT) -> int:
        """SIGINT (as Ctrl-C), then SIGTERM, then SIGKILL; returns the exit status."""
        if self.proc is None:
            return 0
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait()
        if self._log:
            self._log.close()
            self._log = None
        _LIVE.discard(self)
        return rc

    def __enter__(self) -> "NodeProcess":
        return self if self.proc else self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def start_node(executable: str, *, label: str | None = None,
               params: Mapping[str, Any] | None = None, remaps: Mapping[str, str] | None = None,
               namespace: str | None = None, name: str | None = None,
               log_level: str | None = None, params_file: str | os.PathLike | None = None,
               extra_args: Sequence[str] = (), env: Mapping[str, str] | None = None,
               log_dir: str | os.PathLike | None = None, module: str | None = None
               ) -> NodeProcess:
    """Start a node executable (see :func:`node_command`) with the given ROS arguments."""
    cmd = node_command(executable, module) + list(extra_args) + ros_args(
        params, remaps, namespace, name, log_level, params_file)
    env = dict(env if env is not None else isolated_env())
    if cmd[0] == sys.executable:  # from source: the checkout's packages come first
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return NodeProcess(label or executable, cmd, env=env, log_dir=log_dir).start()


def start_bringup(*args: str, log_dir: str | os.PathLike | None = None,
                  env: Mapping[str, str] | None = None, **options) -> NodeProcess:
    """bringup (requbis_ros.commander.bringup_command: ``args`` and its options) on this
    environment's ROS domain, its output (and every node's) to its log; its client is
    ``Commander(process)``."""
    from requbis_ros.commander import bringup_command, suite_env

    env = isolated_env() if env is None else dict(env)
    return NodeProcess("bringup", bringup_command(args=args, **options),
                       env=suite_env(int(env["ROS_DOMAIN_ID"]), env), log_dir=log_dir).start()


@atexit.register
def stop_all() -> None:
    """Stop every process started here that is still running (also at interpreter exit)."""
    for proc in list(_LIVE):
        try:
            proc.stop(timeout=5.0)
        except Exception:  # noqa: BLE001
            pass


# --- in-process ROS client ------------------------------------------------------------


class Inbox:
    """Messages received on one subscription, newest last."""

    def __init__(self, maxlen: int = 100_000):
        self.messages: collections.deque = collections.deque(maxlen=maxlen)
        self.count = 0

    def __call__(self, msg) -> None:
        self.messages.append(msg)
        self.count += 1

    @property
    def last(self):
        return self.messages[-1] if self.messages else None

    def since(self, count: int) -> list:
        """Messages received after the first ``count`` (as counted by ``self.count``)."""
        n = self.count - count
        return list(self.messages)[-n:] if n > 0 else []

    def clear(self) -> None:
        self.messages.clear()


def inbox(node, topic: str, msg_type, qos=10) -> Inbox:
    """Every message on ``topic`` (through ``node``'s executor) into a new :class:`Inbox`."""
    box = Inbox()
    node.create_subscription(msg_type, topic, box, qos)
    return box


class RosClient:
    """A client of single node processes: a commander's rclpy context, node and executor
    (requbis_ros.commander; nothing subscribed until asked), with the tests' waits."""

    def __init__(self, name: str = "test_client", env: Mapping[str, str] | None = None):
        """``env``: the ROS domain of this environment (e.g. :func:`other_domain_env`)."""
        from requbis_ros.commander import Commander

        isolated_env()
        self.commander = Commander(name=name, domain=int((env or os.environ)["ROS_DOMAIN_ID"]))
        self.context, self.node = self.commander.context, self.commander.node
        self.executor = self.commander.executor

    def subscribe(self, topic: str, msg_type, qos=10) -> Inbox:
        return inbox(self.node, topic, msg_type, qos)

    def publisher(self, topic: str, msg_type, qos=10):
        return self.node.create_publisher(msg_type, topic, qos)

    def spin_once(self, timeout: float = 0.02) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def spin_until(self, predicate: Callable[[], Any], timeout: float,
                   message: str = "condition", procs: Iterable[NodeProcess] = ()) -> Any:
        """Spin until ``predicate()`` is truthy (returned), failing after ``timeout`` s."""
        return wait_until(predicate, timeout, message=message, procs=procs,
                          pause=lambda: self.spin_once(0.02))

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = 20.0,
                             procs: Iterable[NodeProcess] = ()) -> None:
        self.spin_until(lambda: publisher.get_subscription_count() >= count, timeout,
                        f"{count} subscriber(s) on {publisher.topic_name}", procs)

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = 20.0,
                            procs: Iterable[NodeProcess] = ()) -> None:
        self.spin_until(lambda: self.node.count_publishers(topic) >= count, timeout,
                        f"{count} publisher(s) on {topic}", procs)

    def topic_names(self) -> set[str]:
        return {name for name, _ in self.node.get_topic_names_and_types()}

    def close(self) -> None:
        self.commander.close()


def set_parameters(client: RosClient, node: str, values: Mapping[str, Any],
                   timeout: float = 10.0, pause: Callable[[], Any] | None = None) -> list:
    """Set parameters of a running node through its ``<node>/set_parameters`` service, one
    request; returns the rcl_interfaces SetParametersResult of each (in order). ``pause``:
    what to do between looks (default: spin ``client``), e.g. a fake world's step, which must
    go on meanwhile (a new client's discovery can take seconds on a loaded machine)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    name = node if node.startswith("/") else "/" + node
    cli = client.node.create_client(SetParameters, f"{name}/set_parameters")
    pause = pause or (lambda: client.spin_once(0.02))
    try:
        wait_until(cli.service_is_ready, timeout, message=f"{name}/set_parameters",
                   pause=pause)
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                for k, v in values.items()])
        fut = cli.call_async(req)
        wait_until(fut.done, timeout, message=f"{name}/set_parameters answered", pause=pause)
        return list(fut.result().results)
    finally:
        client.node.destroy_client(cli)
