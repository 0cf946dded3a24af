"""Start the suite as separate processes, for machines without ``ros2 launch``.

    ros2 run requbis_ros bringup [--gui] [--real-time-factor X] [--no-lockstep] [--no-gait]
                                 [--sim-param NAME:=VALUE ...] [--driver-param NAME:=VALUE ...]
                                 [--gait-param NAME:=VALUE ...]
    ros2 run requbis_ros bringup --real --port snake_a:=/dev/ttyUSB0 [--port snake_b:=...]
                                 [--attachment-port snake_a:=/dev/ttyACM0 ...] [--no-gait]
                                 [--driver-param latency_timer:=1.0 ...] [--gait-param ...]
    ros2 run requbis_ros bringup ... [--record [DIR]] [--foxglove [PORT]]
    python -m requbis_ros.bringup ...

Simulation (default): starts ``sim``, one ``driver`` per snake (namespace /<snake>),
``gait`` and ``mode_manager``, on sim time. Real robot (``--real``): no sim; one
``driver`` with the dynamixel backend (config/driver_dynamixel.yaml) for each snake given
a ``--port``, ``gait`` for those snakes, and ``mode_manager`` when both snakes are given,
on wall-clock time. The list is requbis_ros.nodes.node_specs, shared with
launch/requbis.launch.py; each node gets ``--ros-args``, the installed config file as
``--params-file`` when it exists, and ``-p`` overrides. Executables come from
<prefix of requbis_ros>/lib/requbis_ros; when the package is not installed,
``python -m <module>`` from this source tree.

``--record [DIR]`` also starts the recorder (a bag of every topic but the hidden ones in
DIR, default output/bags/requbis_<date>-<time>), ``--foxglove [PORT]`` the live view
(default 8765), ``--record-param`` / ``--foxglove-param NAME:=VALUE`` more of their
parameters; both are checked before anything starts (a directory that cannot be written or already
holds a bag, a port that is taken: refused, exit 2), and if one of them exits later the
robot's nodes run on.

The nodes after the sim start once the sim has said it is up and alone on the ROS domain
(a byte on a pipe, REQUBIS_READY_FD): a second suite on a domain stops at its sim, before
any of its drivers, gait node or mode manager could talk to the first suite's.

Every child runs in a session of its own, so a Ctrl-C in the terminal reaches bringup only
and each child gets exactly one SIGINT, from bringup. SIGINT or SIGTERM stops all children
(SIGINT, then SIGKILL after --stop-timeout) and exits 0; a second signal kills at once. If a
child exits on its own, bringup stops the others and exits 1, naming the node and its exit
status. Children are also asked to stop (SIGTERM) if bringup itself dies (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import select
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from requbis_ros.node_glue import (
    PARAMETERS,
    READY_FD_ENV,
    STACKS_SIGNAL,
    config_path,
    find,
    steps_per_tick,
)
from requbis_ros.nodes import (
    PACKAGE,
    NodeSpec,
    node_specs,
    parse_assignment,
    parse_ports,
    ros_arg_value,
    with_observers,
)

PR_SET_PDEATHSIG = 1
STACKS_WAIT = 0.5  # s between asking a child that did not stop for its stacks and SIGKILL
SIM_READY_TIMEOUT = 120.0  # s the other nodes wait for the sim to say it is up
REPO = Path(__file__).resolve().parents[1]


def installed_dirs() -> tuple[str | None, str | None]:
    """(lib/requbis_ros, config dir): the installed ones, else (None, the repository's)."""
    lib = config = None
    try:
        from ament_index_python.packages import get_package_prefix, get_package_share_directory

        candidate = os.path.join(get_package_prefix(PACKAGE), "lib", PACKAGE)
        lib = candidate if os.path.isdir(candidate) else None
        candidate = os.path.join(get_package_share_directory(PACKAGE), "config")
        config = candidate if os.path.isdir(candidate) else None
    except (ImportError, LookupError, ValueError, OSError):
        pass
    if config is None and (REPO / "config").is_dir():
        config = str(REPO / "config")
    return lib, config


def child_env(base: dict | None = None) -> dict:
    """The environment of the children: ``base`` (default: this one), plus this source tree
    on PYTHONPATH (for the ``python -m`` fallback; installed executables find their
    installed package first)."""
    env = dict(os.environ if base is None else base)
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if str(REPO) not in paths:
        env["PYTHONPATH"] = os.pathsep.join(paths + [str(REPO)])
    return env


def executable(name: str, module: str, lib: str | None) -> list[str]:
    """The installed executable ``name`` in ``lib``, else ``python -m module``."""
    exe = os.path.join(lib, name) if lib else None
    if exe and os.path.isfile(exe) and os.access(exe, os.X_OK):
        return [exe]
    return [sys.executable, "-m", module]


def command(spec: NodeSpec, lib: str | None, config: str | None) -> list[str]:
    cmd = executable(spec.executable, spec.module, lib) + ["--ros-args"]
    if spec.namespace:
        cmd += ["-r", f"__ns:=/{spec.namespace}"]
    if config and spec.params_file:
        path = os.path.join(config, spec.params_file)
        if os.path.isfile(path):
            cmd += ["--params-file", path]
    for name, value in spec.parameters.items():
        cmd += ["-p", f"{name}:={ros_arg_value(value)}"]
    return cmd


def _child_setup(parent: int):
    def setup():
        # the child gets SIGTERM when bringup dies, even by SIGKILL (Linux)
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:  # bringup died before prctl took effect
            os._exit(1)

    return setup


def describe(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class Bringup:
    def __init__(self, specs: list[NodeSpec], stop_timeout: float):
        self.specs = specs
        self.stop_timeout = stop_timeout
        self.procs: list[tuple[NodeSpec, subprocess.Popen]] = []
        self.signals = 0

    def _on_signal(self, signum, frame):
        self.signals += 1
        if self.signals == 1:
            print(f"[bringup] {signal.Signals(signum).name}: stopping all nodes", flush=True)

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._on_signal)
        lib, config = installed_dirs()
        env = child_env()
        failed = None
        try:
            for spec in self.specs:
                if self.signals or failed is not None:
                    break
                cmd = command(spec, lib, config)
                ready_r = ready_w = None
                if spec.executable == "sim":  # the others once it runs alone on the domain
                    ready_r, ready_w = os.pipe()
                proc = subprocess.Popen(
                    cmd, env=env if ready_w is None else dict(env, **{READY_FD_ENV: str(ready_w)}),
                    start_new_session=True, preexec_fn=_child_setup(os.getpid()),
                    pass_fds=() if ready_w is None else (ready_w,))
                self.procs.append((spec, proc))
                print(f"[bringup] started {spec.label} (pid {proc.pid}): {shlex.join(cmd)}",
                      flush=True)
                if ready_r is not None:
                    os.close(ready_w)
                    if not self._wait_ready(spec, proc, ready_r):
                        failed = (spec, proc.returncode)
            watched = list(self.procs)
            while not self.signals and failed is None:
                for spec, proc in watched:
                    if proc.poll() is not None and not spec.required:
                        print(f"[bringup] {spec.label} exited ({describe(proc.returncode)}); "
                              "the other nodes run on", file=sys.stderr, flush=True)
                        watched.remove((spec, proc))
                        break
                    if proc.poll() is not None:
                        failed = (spec, proc.returncode)
                        break
                else:
                    time.sleep(0.1)
        finally:
            if failed is not None:
                print(f"[bringup] node {failed[0].label} exited on its own "
                      f"({describe(failed[1])}); stopping the others", file=sys.stderr, flush=True)
            self.stop_all()
        if failed is not None:
            print(f"[bringup] failed: {failed[0].label} {describe(failed[1])}", file=sys.stderr,
                  flush=True)
            return 1
        return 0

    def _wait_ready(self, spec: NodeSpec, proc: subprocess.Popen, fd: int) -> bool:
        """Until the sim says it is up and alone on the domain (a byte on ``fd``); False when
        it exits first (another sim on the domain: nothing else is started, so no node of
        this suite talks to the other's). After SIM_READY_TIMEOUT s the others start
        anyway (a sim that never says, e.g. an older one), with a warning."""
        deadline = time.monotonic() + SIM_READY_TIMEOUT
        try:
            while not self.signals:
                ready, _, _ = select.select([fd], [], [], 0.1)
                if ready:
                    if os.read(fd, 1):
                        return True
                    proc.wait()  # the sim closed the pipe: it has exited
                    return False
                if proc.poll() is not None:
                    return False
                if time.monotonic() > deadline:
                    print(f"[bringup] {spec.label} has not said it is up after "
                          f"{SIM_READY_TIMEOUT:g} s; starting the other nodes", flush=True)
                    return True
            return True  # a signal: run() stops
        finally:
            os.close(fd)

    def stop_all(self) -> None:
        signalled = self.signals
        for spec, proc in reversed(self.procs):
            if proc.poll() is None:
                self._kill(proc, signal.SIGINT)
        deadline = time.monotonic() + self.stop_timeout
        while any(p.poll() is None for _, p in self.procs):
            if time.monotonic() > deadline or self.signals > max(signalled, 1):
                break  # too slow, or a further signal: kill now
            time.sleep(0.05)
        slow = [(spec, proc) for spec, proc in self.procs if proc.poll() is None]
        if self.signals > max(signalled, 1):
            slow = []  # a further signal: killed at once, no stacks asked for
        for spec, proc in slow:  # where each one hangs, in its log, before it goes
            print(f"[bringup] {spec.label} did not stop; its threads' stacks, then killing "
                  "it", file=sys.stderr, flush=True)
            try:
                os.kill(proc.pid, STACKS_SIGNAL)
            except ProcessLookupError:
                pass
        if slow:
            time.sleep(STACKS_WAIT)  # faulthandler writes at once, from its signal handler
        for spec, proc in self.procs:
            if proc.poll() is None:
                self._kill(proc, signal.SIGKILL)
            proc.wait()
        for spec, proc in self.procs:
            if proc.returncode not in (0, -signal.SIGINT, 130):
                print(f"[bringup] {spec.label}: {describe(proc.returncode)}", flush=True)

    @staticmethod
    def _kill(proc: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(proc.pid, sig)  # the child's own process group (its session)
        except ProcessLookupError:
            pass


def default_record_dir() -> str:
    return os.path.join("output", "bags", time.strftime("requbis_%Y_%m_%d-%H_%M_%S"))


def check_record_dir(path: str) -> str:
    """The bag directory as an absolute path, if a bag can be written there (ValueError)."""
    from requbis_ros.bag import METADATA, BagError, check_directory

    try:
        directory = check_directory(path).resolve()
    except BagError as e:
        raise ValueError(f"--record: {e}") from None
    for name in ("run.mcap", METADATA):
        if (directory / name).exists():
            raise ValueError(f"--record: {directory / name} exists: record into another "
                             "directory or remove the old bag")
    return str(directory)


def check_port(port: int, host: str = "127.0.0.1") -> None:
    """ValueError naming the port if the live view could not listen on it."""
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as e:
            raise ValueError(f"--foxglove: port {port} on {host} is taken or not allowed "
                             f"({e.strerror}); choose another: --foxglove PORT") from None
        except OverflowError:
            raise ValueError(f"--foxglove: port must be 1..65535, got {port}") from None


def checked_overrides(flag: str, table: str, given) -> dict:
    """``NAME:=VALUE`` assignments for the ``table`` node, each a parameter it has, with a
    value in its range; ValueError naming the first that is not (the node itself would only
    warn about a misspelt name, and start without it)."""
    out = {}
    for text in given:
        name, value = parse_assignment(text)
        if name != "use_sim_time":
            param = find(table, name)
            if param is None:
                raise ValueError(f"{flag} {name}: the {table} node has no such parameter; "
                                 f"its parameters: {', '.join(PARAMETERS[table])}")
            param.check(value)
        out[name] = value
    return out


def check_sim_rates(overrides: dict) -> None:
    """The sim's physics_rate / servo_rate as it will read them (its defaults, sim.yaml,
    then ``--sim-param``) whole; ValueError if not (the sim would refuse them at start,
    after the other nodes had started)."""
    names = ("physics_rate", "servo_rate")
    values = {n: PARAMETERS["sim"][n].default for n in names}
    path = config_path("sim.yaml")
    if path:
        with open(path) as f:
            given = (yaml.safe_load(f) or {}).get("sim", {}).get("ros__parameters", {})
        values.update({n: float(given[n]) for n in names if n in given})
    values.update({n: overrides[n] for n in names if n in overrides})
    steps_per_tick(**values)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="bringup", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gui", action="store_true", help="PyBullet GUI (needs a display)")
    ap.add_argument("--real-time-factor", type=float, metavar="X",
                    help="sim pacing: 1 real time, 0 as fast as possible (default: sim.yaml)")
    ap.add_argument("--no-lockstep", action="store_true",
                    help="the sim runs on its own clock, not waiting for the drivers")
    ap.add_argument("--no-gait", action="store_true", help="do not start the gait node")
    ap.add_argument("--sim-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="another sim parameter, e.g. anisotropic_friction:=[0.1,1.0,1.0]")
    ap.add_argument("--driver-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="another parameter of every driver, e.g. latency_timer:=1.0")
    ap.add_argument("--gait-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="another gait node parameter, e.g. plan_cache_dir:=none")
    ap.add_argument("--real", action="store_true",
                    help="the real robot: dynamixel drivers for the snakes given --port, no sim, "
                         "use_sim_time false")
    ap.add_argument("--port", action="append", default=[], metavar="SNAKE:=PORT",
                    help="with --real: the bus adapter of a snake, e.g. snake_a:=/dev/ttyUSB0")
    ap.add_argument("--attachment-port", action="append", default=[], metavar="SNAKE:=PORT",
                    help="with --real: a snake's attachment board, e.g. snake_a:=/dev/ttyACM0")
    ap.add_argument("--only", nargs="+", metavar="NODE",
                    help="start only these nodes (labels: sim, driver_<snake>, gait, "
                         "mode_manager, recorder, live_view)")
    ap.add_argument("--record", nargs="?", const="", metavar="DIR",
                    help="also record every topic (not the hidden ones: the sim's bus) into a "
                         "bag in DIR (default output/bags/requbis_<date>-<time>)")
    ap.add_argument("--foxglove", nargs="?", const=8765, type=int, metavar="PORT",
                    help="also serve the live view for the Foxglove app (default port 8765)")
    ap.add_argument("--record-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="another recorder parameter, e.g. include_hidden:=true")
    ap.add_argument("--foxglove-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="another live view parameter, e.g. include_hidden:=true")
    ap.add_argument("--stop-timeout", type=float, default=10.0, metavar="S",
                    help="seconds to wait after SIGINT before SIGKILL (default 10)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    args, ros_args = ap.parse_known_args(argv)
    if ros_args and ros_args != ["--ros-args"]:  # `ros2 run` may append --ros-args
        ap.error(f"unrecognised arguments: {' '.join(ros_args)}")
    if not (math.isfinite(args.stop_timeout) and args.stop_timeout > 0):
        ap.error(f"--stop-timeout must be a number of seconds > 0, got {args.stop_timeout}")
    try:
        if not args.real and (args.port or args.attachment_port):
            raise ValueError("--port and --attachment-port need --real")
        overrides = {table: checked_overrides(flag, table, given) for flag, table, given in (
            ("--sim-param", "sim", args.sim_param), ("--driver-param", "driver",
                                                     args.driver_param),
            ("--gait-param", "gait", args.gait_param),
            ("--record-param", "recorder", args.record_param),
            ("--foxglove-param", "live_view", args.foxglove_param))}
        for flag, table, on, needs, own in (
                ("--record-param", "recorder", args.record, "--record", "dir"),
                ("--foxglove-param", "live_view", args.foxglove, "--foxglove", "port")):
            if overrides[table] and on is None:
                raise ValueError(f"{flag} needs {needs}")
            for name in (own, "snakes"):
                if name in overrides[table]:
                    raise ValueError(f"{flag} {name}: bringup sets it")
        if not args.real:
            check_sim_rates(overrides["sim"])
        specs = node_specs(gui=True if args.gui else None,
                           real_time_factor=args.real_time_factor,
                           lockstep=False if args.no_lockstep else None,
                           gait=not args.no_gait,
                           sim_overrides=overrides["sim"],
                           driver_overrides=overrides["driver"],
                           gait_overrides=overrides["gait"],
                           real=args.real, ports=parse_ports(args.port),
                           attachment_ports=parse_ports(args.attachment_port))
        record_dir = None
        if args.record is not None:
            record_dir = args.record or default_record_dir()
            record_dir = (os.path.abspath(record_dir) if args.dry_run
                          else check_record_dir(record_dir))
        if args.foxglove is not None and not args.dry_run:
            check_port(args.foxglove)
        specs = with_observers(specs, record_dir=record_dir, foxglove_port=args.foxglove,
                               record_overrides=overrides["recorder"],
                               view_overrides=overrides["live_view"])
    except ValueError as e:
        ap.error(str(e))
    if args.only:
        labels = [s.label for s in specs]
        unknown = [n for n in args.only if n not in labels]
        if unknown:
            ap.error(f"--only: unknown nodes {unknown}; nodes are {labels}")
        specs = [s for s in specs if s.label in args.only]
        for flag, given, node in (("--sim-param", args.sim_param, "sim"),
                                  ("--driver-param", args.driver_param, "driver"),
                                  ("--gait-param", args.gait_param, "gait")):
            if given and not any(s.executable == node for s in specs):
                ap.error(f"{flag} given, but --only starts no {node} node")
    if args.dry_run:
        lib, config = installed_dirs()
        for spec in specs:
            print(shlex.join(command(spec, lib, config)))
        return 0
    return Bringup(specs, args.stop_timeout).run()


if __name__ == "__main__":
    sys.exit(main())
