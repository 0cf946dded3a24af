"""bringup: starts sim, both drivers, gait and the mode manager as processes; SIGINT stops
them all; a child that dies takes bringup down with a non-zero exit. Also the node list
shared with the launch file (requbis_ros.nodes)."""

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rosproc  # test/rosproc.py

from requbis_ros import nodes

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "requbis.launch.py"


def run_bringup(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "requbis_ros.bringup", *args], cwd=REPO,
                          env=rosproc.test_env(), capture_output=True, text=True, timeout=60,
                          **kwargs)


def children(proc: rosproc.NodeProcess) -> dict[str, int]:
    """{label: pid} from bringup's start lines."""
    return {m.group(1): int(m.group(2)) for m in
            re.finditer(r"\[bringup\] started (\S+) \(pid (\d+)\)", proc.log_text())}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def kill_all(proc: rosproc.NodeProcess) -> None:
    """Last-resort cleanup so a failing test leaves nothing behind."""
    for pid in children(proc).values():
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    proc.stop(timeout=5.0)


EXPECTED = ["sim", "driver_snake_a", "driver_snake_b", "gait", "mode_manager"]


# --- the node list ------------------------------------------------------------------------

def test_node_specs():
    specs = nodes.node_specs(lockstep=False, real_time_factor=0.0, gui=True)
    assert [s.label for s in specs] == EXPECTED
    by = {s.label: s for s in specs}
    identity = by["sim"].parameters["identity"]  # a new one each time: the drivers follow it
    assert re.fullmatch(r"sim-[0-9a-f]{12}", identity)  # not a number to a -p argument
    assert by["sim"].parameters == {"gui": True, "real_time_factor": 0.0, "lockstep": False,
                                    "wait_for_drivers": ["snake_a", "snake_b"],
                                    "identity": identity}
    for snake in ("snake_a", "snake_b"):
        d = by[f"driver_{snake}"]
        assert d.namespace == snake and d.executable == "driver"
        assert d.parameters == {"snake": snake, "use_sim_time": True,
                                "sim_identity": identity}
    assert by["gait"].parameters == {"use_sim_time": True}
    assert by["gait"].namespace == ""
    assert by["mode_manager"].parameters == {"use_sim_time": True}
    assert [s.label for s in nodes.node_specs(gait=False)] == EXPECTED[:3] + EXPECTED[4:]
    # nothing forced over sim.yaml but the drivers the first step waits for and the identity
    one, two = nodes.node_specs(), nodes.node_specs(snakes=("snake_a",))
    assert one[0].parameters["identity"] != two[0].parameters["identity"]  # two suites
    assert one[0].parameters == {"wait_for_drivers": ["snake_a", "snake_b"],
                                 "identity": one[0].parameters["identity"]}
    assert two[0].parameters == {"wait_for_drivers": ["snake_a"],
                                 "identity": two[0].parameters["identity"]}
    given = nodes.node_specs(sim_overrides={"identity": "mine"})
    assert [s.parameters.get("sim_identity") for s in given[1:3]] == ["mine", "mine"]
    with pytest.raises(ValueError, match="sim_identity is set by the bringup itself"):
        nodes.node_specs(driver_overrides={"sim_identity": "x"})


def test_dry_run_commands():
    out = run_bringup("--dry-run", "--no-lockstep", "--real-time-factor", "2")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 5
    for line in lines:
        assert "--ros-args" in line
    assert "-p lockstep:=false" in lines[0] and "-p real_time_factor:=2.0" in lines[0]
    assert "-r __ns:=/snake_a" in lines[1] and "-p snake:=snake_a" in lines[1]
    assert "-p use_sim_time:=true" in lines[1] and "lockstep" not in lines[1]
    assert "-r __ns:=/snake_b" in lines[2]
    assert "gaits.yaml" in lines[3] and "-p use_sim_time:=true" in lines[3]
    assert "mode_manager.yaml" in lines[4] and "-p use_sim_time:=true" in lines[4]
    for line, spec in zip(lines, nodes.node_specs()):
        words = line.split()
        if "--params-file" in words:
            path = Path(words[words.index("--params-file") + 1])
            assert path.name == spec.params_file and path.is_file()
        else:  # only a file that does not exist is left out
            assert not (REPO / "config" / spec.params_file).is_file()


def test_bad_options():
    for args in (["--only", "nope"], ["--real-time-factor", "-1"], ["--bogus"],
                 ["--gait-param", "use_sim_time:=false"], ["--gait-param", "snakes:=[snake_a]"],
                 ["--no-gait", "--gait-param", "horizon:=0.5"], ["--gait-param", "horizon"],
                 ["--gait-param", "horizon:=[1, 2"], ["--gait-param", "plan_cache_dir:="],
                 ["--sim-param", "friction:={a: 1}"], ["--driver-param", "rate:=~"],
                 ["--only", "sim", "--gait-param", "horizon:=0.5"],
                 ["--only", "gait", "--driver-param", "rate:=50"],
                 ["--only", "gait", "--sim-param", "gui:=true"],
                 ["--stop-timeout", "0"], ["--stop-timeout", "nan"], ["--stop-timeout", "-5"]):
        out = run_bringup("--dry-run", *args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)


def test_a_misspelt_or_out_of_range_node_parameter_is_refused_before_anything_starts():
    """A review: ``--sim-param frcition:=0.3`` started the sim without it, with a warning
    in its log only."""
    for args, says in ((["--sim-param", "frcition:=0.3"], "--sim-param frcition: the sim "
                        "node has no such parameter; its parameters: gui,"),
                       (["--driver-param", "latency_timr:=1.0"], "the driver node has no "
                        "such parameter"),
                       (["--gait-param", "gait.rolling.wy:=1.0"], "the gait node has no "
                        "such parameter"),
                       (["--sim-param", "real_time_factor:=-3"], "real_time_factor must be"),
                       # each in range, but not a whole number of physics steps a period
                       (["--sim-param", "servo_rate:=70"], "240 / 70 = 3.43"),
                       (["--sim-param", "physics_rate:=100"], "100 / 120 = 0.833")):
        out = run_bringup("--dry-run", *args)
        assert out.returncode == 2 and says in out.stderr, (args, out.stderr)
    out = run_bringup("--dry-run", "--sim-param", "servo_rate:=60", "--sim-param",
                      "physics_rate:=480")
    assert out.returncode == 0, out.stderr
    out = run_bringup("--dry-run", "--sim-param", "lateral_friction:=0.5", "--gait-param",
                      "gaits.rolling.wy:=1.0", "--driver-param", "latency_timer:=1.0")
    assert out.returncode == 0, out.stderr
    # numbers as ROS reads them (YAML 1.1 takes 5e-2 for a string; a review)
    out = run_bringup("--dry-run", "--gait-param", "publish_period:=5e-2", "--sim-param",
                      "anisotropic_friction:=[1e-1,1.0,1.0]")
    assert out.returncode == 0, out.stderr
    assert "-p publish_period:=0.05" in out.stdout, out.stdout


def test_gait_parameters_reach_the_gait_node():
    out = run_bringup("--dry-run", "--gait-param", "plan_cache_dir:=none",
                      "--gait-param", "horizon:=0.5")
    assert out.returncode == 0, out.stderr
    (gait,) = [line for line in out.stdout.splitlines() if "gaits.yaml" in line]
    assert "-p plan_cache_dir:=none" in gait and "-p horizon:=0.5" in gait
    assert "plan_cache_dir" not in out.stdout.replace(gait, "")  # that node only
    real = nodes.node_specs(real=True, ports={"snake_a": "/x"},
                            gait_overrides={"plan_cache_dir": "/tmp/plans"})
    assert real[-1].parameters == {"use_sim_time": False, "snakes": ["snake_a"],
                                   "plan_cache_dir": "/tmp/plans"}



def test_recorder_and_live_view_parameters_reach_them_and_bad_ones_are_refused(tmp_path):
    out = run_bringup("--dry-run", "--record", str(tmp_path / "bag"), "--record-param",
                      "include_hidden:=true", "--foxglove", "8770", "--foxglove-param",
                      "exclude:=[/clock]")
    assert out.returncode == 0, out.stderr
    (rec,) = [line for line in out.stdout.splitlines() if "/recorder " in line]
    (view,) = [line for line in out.stdout.splitlines() if "/live_view " in line]
    assert "-p include_hidden:=true" in rec and "include_hidden" not in view
    assert "exclude:=[/clock]" in view and "exclude" not in rec
    for args, says in ((["--record-param", "include_hidden:=true"], "needs --record"),
                       (["--foxglove-param", "best_effort:=true"], "needs --foxglove"),
                       (["--record", "--record-param", "dir:=/elsewhere"], "dir: bringup sets"),
                       (["--foxglove", "--foxglove-param", "port:=1"], "port: bringup sets"),
                       (["--record", "--record-param", "incl_hidden:=true"],
                        "the recorder node has no such parameter"),
                       (["--record", "--record-param", "exclude:=[clock]"],
                        "not an absolute topic name")):
        out = run_bringup("--dry-run", *args)
        assert out.returncode == 2 and says in out.stderr, (args, out.stderr)


# --- the real robot -----------------------------------------------------------------------

def test_node_specs_real():
    specs = nodes.node_specs(real=True, ports={"snake_b": "/dev/ttyUSB1",
                                               "snake_a": "/dev/ttyUSB0"},
                             attachment_ports={"snake_a": "/dev/ttyACM0"},
                             driver_overrides={"latency_timer": 1.0})
    assert [s.label for s in specs] == ["driver_snake_a", "driver_snake_b", "gait",
                                        "mode_manager"]
    a, b, gait, manager = specs
    assert manager.parameters == {"use_sim_time": False}
    assert a.params_file == b.params_file == "driver_dynamixel.yaml"
    assert (REPO / "config" / "driver_dynamixel.yaml").is_file()
    assert a.parameters == {"snake": "snake_a", "backend": "dynamixel", "use_sim_time": False,
                            "port": "/dev/ttyUSB0", "attachment_port": "/dev/ttyACM0",
                            "latency_timer": 1.0}
    assert b.namespace == "snake_b" and b.parameters["port"] == "/dev/ttyUSB1"
    assert "attachment_port" not in b.parameters
    assert gait.parameters == {"use_sim_time": False, "snakes": ["snake_a", "snake_b"]}
    one = nodes.node_specs(real=True, ports={"snake_b": "/dev/ttyUSB0"}, gait=True)
    assert [s.label for s in one] == ["driver_snake_b", "gait"]
    assert one[1].parameters["snakes"] == ["snake_b"]
    assert [s.label for s in nodes.node_specs(real=True, ports={"snake_a": "/x"},
                                              gait=False)] == ["driver_snake_a"]
    bad = [dict(), dict(ports={"snake_c": "/x"}), dict(ports={"snake_a": " "}),
           dict(ports={"snake_a": "/x"}, gui=True), dict(ports={"snake_a": "/x"}, lockstep=False),
           dict(ports={"snake_a": "/x"}, real_time_factor=0.5),
           dict(ports={"snake_a": "/x"}, sim_overrides={"gui": True}),
           dict(ports={"snake_a": "/x"}, attachment_ports={"snake_b": "/y"}),
           dict(ports={"snake_a": "/x"}, driver_overrides={"port": "/z"}),
           dict(ports={"snake_a": "/x"}, driver_overrides={"backend": "pybullet"})]
    for kwargs in bad:
        with pytest.raises(ValueError):
            nodes.node_specs(real=True, **kwargs)
    with pytest.raises(ValueError, match="real robot"):
        nodes.node_specs(ports={"snake_a": "/x"})  # a port without real
    assert nodes.parse_ports("snake_a:=/dev/a, snake_b:=/dev/b") == {
        "snake_a": "/dev/a", "snake_b": "/dev/b"}
    for text in (["snake_a=/dev/a"], ["snake_a:="], ["snake_a:=/a", "snake_a:=/b"]):
        with pytest.raises(ValueError):
            nodes.parse_ports(text)


def test_dry_run_real():
    out = run_bringup("--dry-run", "--real", "--port", "snake_a:=/dev/ttyUSB0",
                      "--driver-param", "latency_timer:=1.0")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 2, lines  # no sim, no driver for snake_b
    driver, gait = (shlex.split(line) for line in lines)
    assert "sim" not in " ".join(lines).replace("use_sim_time", "")
    path = Path(driver[driver.index("--params-file") + 1])
    assert path.name == "driver_dynamixel.yaml" and path.is_file()
    for arg in ("__ns:=/snake_a", "snake:=snake_a", "backend:=dynamixel",
                "use_sim_time:=false", "port:=/dev/ttyUSB0", "latency_timer:=1.0"):
        assert arg in driver, (arg, driver)
    assert "use_sim_time:=false" in gait and "snakes:=[snake_a]" in gait
    for args in (["--real"], ["--real", "--gui", "--port", "snake_a:=/x"],
                 ["--port", "snake_a:=/x"], ["--real", "--port", "snake_c:=/x"],
                 ["--real", "--port", "snake_a"], ["--real", "--port", "snake_a:=/x",
                                                   "--no-lockstep"],
                 ["--real", "--port", "snake_a:=/x", "--driver-param", "port:=/y"]):
        out = run_bringup("--dry-run", *args)
        assert out.returncode == 2 and "error" in out.stderr, (args, out.stdout, out.stderr)


def test_launch_file_uses_the_shared_node_list():
    text = LAUNCH.read_text()
    compile(text, str(LAUNCH), "exec")  # syntax only: no `launch` package on PyPI
    assert "from requbis_ros.nodes import" in text and "node_specs(" in text
    for arg in ("gui", "real_time_factor", "lockstep", "real", "latency_timer"):
        assert f'DeclareLaunchArgument("{arg}"' in text


# --- the processes ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    pytest.importorskip("rclpy")
    from requbis_ros.commander import Commander

    proc = rosproc.start_bringup(log_dir=tmp_path_factory.mktemp("bringup"))
    robot = Commander(proc, name="test_bringup_observer")
    try:
        yield proc, robot
    finally:
        robot.close()
        if proc.alive():
            kill_all(proc)


def seven_joints(robot, snakes=("snake_a", "snake_b")) -> bool:
    return all((j := robot.joint_states(s)) is not None and len(j.positions) == 7
               for s in snakes)


def test_bringup_starts_everything(suite):
    proc, robot = suite
    rosproc.wait_until(lambda: set(children(proc)) == set(EXPECTED), 60.0,
                       message="a start line per node", procs=[proc])
    deadline = time.monotonic() + 40.0
    robot.spin_until(lambda: robot.sim_time() is not None, 40.0, "/clock")
    t0 = robot.sim_time()
    robot.spin_until(lambda: robot.sim_time() > t0, deadline - time.monotonic(),
                     "/clock advancing")
    robot.spin_until(lambda: seven_joints(robot), 40.0,
                     "/snake_a/joint_states and /snake_b/joint_states")
    assert all(alive(pid) for pid in children(proc).values()), proc.describe()


def test_a_second_suite_on_the_domain_stops_at_its_sim(suite, tmp_path):
    """A second bringup on the same ROS domain: its sim finds the first and exits, and none
    of its other nodes was started (its drivers, gait node and mode manager would have
    talked to the first suite's: a review saw the second suite's drivers drive it, and its
    mode manager's /mode_state make the first suite's gait node roll a biped over)."""
    proc, robot = suite
    second = rosproc.start_bringup(log_dir=tmp_path)
    try:
        code = second.wait_exit(90)
    except BaseException:
        kill_all(second)
        raise
    text = second.log_text()
    assert code == 1 and "another sim (started" in text, text
    assert set(children(second)) == {"sim"}, text
    n = robot.sim_time()  # the first suite runs on
    robot.spin_until(lambda: robot.sim_time() > n, 30.0, "/clock advancing")
    assert all(alive(pid) for pid in children(proc).values()), proc.describe()


def test_sigint_stops_all_children(suite):
    proc = suite[0]
    pids = children(proc)
    assert set(pids) == set(EXPECTED)
    proc.proc.send_signal(signal.SIGINT)
    try:
        code = proc.wait_exit(30)
    except AssertionError:
        kill_all(proc)
        raise
    assert code == 0, proc.describe(80)
    leftovers = [label for label, pid in pids.items() if alive(pid)]
    assert not leftovers, f"{leftovers} still running:{proc.describe(80)}"
    assert "did not stop" not in proc.log_text(), proc.describe(300)  # with its stacks


_HANGS_AT_SIGINT = """
import time
from requbis_ros import node_glue

class Node:
    def destroy_node(self):
        pass

def spin(node):
    print("spinning", flush=True)
    while True:  # a node whose stop hangs
        try:
            time.sleep(60)
        except KeyboardInterrupt:
            pass

node_glue.main(Node, name="hangs", what="x", spin=spin)
"""


def test_a_child_that_does_not_stop_leaves_its_stacks_and_is_killed(tmp_path):
    from requbis_ros import bringup

    log = tmp_path / "child.log"
    with open(log, "w") as out:
        child = subprocess.Popen([sys.executable, "-c", _HANGS_AT_SIGINT], stdout=out,
                                 stderr=subprocess.STDOUT, start_new_session=True,
                                 env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    try:
        rosproc.wait_until(lambda: "spinning" in log.read_text(), 30.0,
                           message="the child spinning")
        b = bringup.Bringup([], stop_timeout=0.5)
        b.procs = [(nodes.NodeSpec("hangs", "hangs", "hangs"), child)]
        b.stop_all()
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    text = log.read_text()
    assert re.search(r'Current thread .*\n  File .*line \d+ in spin', text), text


def test_a_dying_child_stops_bringup(tmp_path):
    proc = rosproc.start_bringup(log_dir=tmp_path)
    try:
        rosproc.wait_until(lambda: set(children(proc)) == set(EXPECTED), 20.0,
                           message="a start line per node", procs=[proc])
        pids = children(proc)
        os.kill(pids["driver_snake_b"], signal.SIGKILL)
        code = proc.wait_exit(30)
    except BaseException:
        kill_all(proc)
        raise
    text = proc.log_text()
    assert code != 0, text
    assert "driver_snake_b" in text and "SIGKILL" in text, text
    leftovers = [label for label, pid in pids.items() if alive(pid)]
    assert not leftovers, f"{leftovers} still running:\n{text}"


# the recorder's and live view's launch arguments, off (test_record_bringup.py tests them on)
WATCHERS = {"record": "false", "record_dir": "", "foxglove": "false", "foxglove_port": "8765"}


def test_launch_file_builds_the_nodes_with_stub_launch(monkeypatch, tmp_path):
    """Run the launch file against stand-ins for `launch` / `launch_ros` (not on PyPI)."""
    import types

    class Recorder:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    launch = types.ModuleType("launch")
    launch.LaunchDescription = lambda entities: entities
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = Recorder
    actions.OpaqueFunction = Recorder
    actions.Shutdown = Recorder
    subs = types.ModuleType("launch.substitutions")
    subs.LaunchConfiguration = LaunchConfiguration
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = Recorder
    share = tmp_path / "share"
    (share / "config").mkdir(parents=True)
    (share / "config" / "gaits.yaml").write_text("{}\n")
    ament = types.ModuleType("ament_index_python.packages")
    ament.get_package_share_directory = lambda pkg: str(share)
    for name, mod in {"launch": launch, "launch.actions": actions,
                      "launch.substitutions": subs, "launch_ros": launch_ros,
                      "launch_ros.actions": ros_actions,
                      "ament_index_python.packages": ament}.items():
        monkeypatch.setitem(sys.modules, name, mod)
    ns: dict = {}
    exec(compile(LAUNCH.read_text(), str(LAUNCH), "exec"), ns)
    entities = ns["generate_launch_description"]()
    declared = {e.args[0]: e.kwargs["default_value"] for e in entities
                if isinstance(e, Recorder) and e.args}
    assert declared == {"gui": "false", "real_time_factor": "", "lockstep": "", "gait": "true",
                        "real": "false", "port_snake_a": "", "port_snake_b": "",
                        "attachment_port_snake_a": "", "attachment_port_snake_b": "",
                        "latency_timer": "", **WATCHERS}
    opaque = [e for e in entities if "function" in e.kwargs][0]
    context = {"gui": "true", "real_time_factor": "0.5", "lockstep": "false", "gait": "true",
               "real": "false", "port_snake_a": "", "port_snake_b": "",
               "attachment_port_snake_a": "", "attachment_port_snake_b": "",
               "latency_timer": "", **WATCHERS}
    built = opaque.kwargs["function"](context)
    specs = nodes.node_specs(gui=True, real_time_factor=0.5, lockstep=False)
    assert [n.kwargs["executable"] for n in built] == [s.executable for s in specs]
    assert [n.kwargs["namespace"] for n in built] == [s.namespace or None for s in specs]
    identity = built[0].kwargs["parameters"][-1]["identity"]  # a new one each call
    for n, s in zip(built, specs):
        assert n.kwargs["package"] == "requbis_ros"
        files = [p for p in n.kwargs["parameters"] if isinstance(p, str)]
        dicts = [p for p in n.kwargs["parameters"] if isinstance(p, dict)]
        assert files == ([str(share / "config" / "gaits.yaml")] if s.label == "gait" else [])
        same = {k: identity if k in ("identity", "sim_identity") else v
                for k, v in s.parameters.items()}
        assert dicts == [same]  # the drivers follow the sim the launch starts
    context["gait"] = "false"
    assert len(opaque.kwargs["function"](context)) == 4
    # the real robot: one driver per given port, no sim, the same list as bringup --real
    (share / "config" / "driver_dynamixel.yaml").write_text("{}\n")
    context = dict(context, gui="false", real_time_factor="", lockstep="", gait="true",
                   real="true", port_snake_b="/dev/ttyUSB1", latency_timer="1.0")
    built = opaque.kwargs["function"](context)
    specs = nodes.node_specs(real=True, ports={"snake_b": "/dev/ttyUSB1"},
                             driver_overrides={"latency_timer": 1.0})
    assert [n.kwargs["executable"] for n in built] == ["driver", "gait"]
    assert [n.kwargs["namespace"] for n in built] == ["snake_b", None]
    for n, s in zip(built, specs):
        assert [p for p in n.kwargs["parameters"] if isinstance(p, dict)] == [s.parameters]
    assert built[0].kwargs["parameters"][0] == str(share / "config" / "driver_dynamixel.yaml")
    assert specs[0].parameters["port"] == "/dev/ttyUSB1"
    with pytest.raises(ValueError):  # a sim option on the real robot is refused
        opaque.kwargs["function"](dict(context, gui="true"))
    with pytest.raises(ValueError):  # no port at all
        opaque.kwargs["function"](dict(context, port_snake_b=""))


def test_bringup_real_against_virtual_buses(tmp_path):
    """bringup --real with both snakes on two virtual_bus processes (one a snake): both
    dynamixel drivers come up on wall-clock time, torque on; SIGINT stops everything and
    every servo's torque is off."""
    pytest.importorskip("rclpy")
    from requbis_ros.commander import Commander
    from requbis_sim.virtual_bus import ControlClient

    env = rosproc.test_env()
    buses, links, socks = [], {}, {}
    robot = proc = None
    try:
        for snake in ("snake_a", "snake_b"):
            link, sock = str(tmp_path / f"{snake}.tty"), str(tmp_path / f"{snake}.sock")
            cmd = rosproc.node_command("virtual_bus", "requbis_sim.virtual_bus") + [
                "--snake", snake, "--link", link, "--control", sock, "--return-delay", "0"]
            benv = dict(env)
            if cmd[0] == sys.executable:
                benv["PYTHONPATH"] = str(REPO) + os.pathsep + benv.get("PYTHONPATH", "")
            bus = rosproc.NodeProcess(f"bus_{snake}", cmd, env=benv, log_dir=tmp_path).start()
            buses.append(bus)
            bus.wait_for_log("virtual_bus: control", 60.0)
            links[snake], socks[snake] = link, sock
        # latency_timer 25: a loaded machine's stalls must not look like silent servos
        proc = rosproc.start_bringup("--real", "--port", f"snake_a:={links['snake_a']}",
                                     "--port", f"snake_b:={links['snake_b']}",
                                     "--driver-param", "latency_timer:=25.0", log_dir=tmp_path)
        expected = {"driver_snake_a", "driver_snake_b", "gait", "mode_manager"}
        rosproc.wait_until(lambda: set(children(proc)) == expected, 20.0,
                           message="the start lines, no sim", procs=[proc])
        robot = Commander(proc, name="test_bringup_real_observer")
        robot.spin_until(lambda: seven_joints(robot), 60.0, "joint_states of both real snakes",
                         every=lambda: [bus.check_alive() for bus in buses])
        for s in ("snake_a", "snake_b"):  # wall-clock stamps: use_sim_time is false
            stamp = robot.joint_states(s).stamp
            assert abs(stamp - time.time()) < 60.0, stamp

        def torques(snake):
            with ControlClient(socks[snake]) as c:
                return [s["torque_enable"] for s in c.send("status")["servos"]]

        rosproc.wait_until(lambda: all(torques(s) == [1] * 7 for s in socks), 30.0,
                           message="torque on (activated)", procs=[proc, *buses])
        pids = children(proc)
        proc.proc.send_signal(signal.SIGINT)
        assert proc.wait_exit(30) == 0, proc.describe(80)
        assert not [label for label, pid in pids.items() if alive(pid)]
        assert all(torques(s) == [0] * 7 for s in socks), {s: torques(s) for s in socks}
    finally:
        if robot is not None:
            robot.close()
        if proc is not None and proc.alive():
            kill_all(proc)
        for bus in buses:
            bus.stop()
