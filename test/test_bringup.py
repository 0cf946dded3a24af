"""bringup: starts sim, both drivers, gait and the mode manager as processes; SIGINT stops
them all; a child that dies takes bringup down with a non-zero exit. Also the node list
shared with the launch file (requbis_ros.nodes)."""

import os
import re
import signal
import subprocess
import sys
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


def start_bringup(log_dir: Path, *args: str) -> rosproc.NodeProcess:
    return rosproc.start_node("bringup", extra_args=list(args), log_dir=log_dir)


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
    specs = nodes.node_specs(shm_key=123, real_time_factor=0.0, gui=True)
    assert [s.label for s in specs] == EXPECTED
    by = {s.label: s for s in specs}
    assert by["sim"].parameters == {"gui": True, "real_time_factor": 0.0, "shm_key": 123}
    for snake in ("snake_a", "snake_b"):
        d = by[f"driver_{snake}"]
        assert d.namespace == snake and d.executable == "driver"
        assert d.parameters == {"snake": snake, "use_sim_time": True, "shm_key": 123}
    assert by["gait"].parameters == {"use_sim_time": True}
    assert by["gait"].namespace == ""
    assert by["mode_manager"].parameters == {"use_sim_time": True}
    assert [s.label for s in nodes.node_specs(gait=False)] == EXPECTED[:3] + EXPECTED[4:]
    assert nodes.node_specs()[0].parameters == {}  # nothing forced over sim.yaml


def test_dry_run_commands():
    out = run_bringup("--dry-run", "--shm-key", "4242", "--real-time-factor", "2")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 5
    for line in lines:
        assert "--ros-args" in line
    assert "-p shm_key:=4242" in lines[0] and "-p real_time_factor:=2.0" in lines[0]
    assert "-r __ns:=/snake_a" in lines[1] and "-p snake:=snake_a" in lines[1]
    assert "-p use_sim_time:=true" in lines[1] and "-p shm_key:=4242" in lines[1]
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
    for args in (["--only", "nope"], ["--real-time-factor", "-1"], ["--bogus"]):
        out = run_bringup("--dry-run", *args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)


def test_launch_file_uses_the_shared_node_list():
    text = LAUNCH.read_text()
    compile(text, str(LAUNCH), "exec")  # syntax only: no `launch` package on PyPI
    assert "from requbis_ros.nodes import" in text and "node_specs(" in text
    for arg in ("gui", "real_time_factor", "shm_key"):
        assert f'DeclareLaunchArgument("{arg}"' in text


# --- the processes ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    pytest.importorskip("rclpy")
    from rclpy.qos import qos_profile_sensor_data
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    rosproc.test_env()
    proc = start_bringup(tmp_path_factory.mktemp("bringup"),
                         "--shm-key", str(rosproc.unique_shm_key()))
    ros = rosproc.RosClient("test_bringup_observer")
    try:
        clock = ros.subscribe("/clock", Clock, qos_profile_sensor_data)
        states = {s: ros.subscribe(f"/{s}/joint_states", JointState, qos_profile_sensor_data)
                  for s in ("snake_a", "snake_b")}
        yield proc, ros, clock, states
    finally:
        ros.close()
        if proc.alive():
            kill_all(proc)


def test_bringup_starts_everything(suite):
    proc, ros, clock, states = suite
    rosproc.wait_until(lambda: set(children(proc)) == set(EXPECTED), 20.0,
                       message="a start line per node", procs=[proc])

    def sim_time(m):
        return m.clock.sec + m.clock.nanosec * 1e-9

    ros.spin_until(lambda: clock.count >= 2 and sim_time(clock.last) > sim_time(clock.messages[0]),
                   40.0, "/clock advancing", procs=[proc])
    ros.spin_until(lambda: all(s.last is not None and len(s.last.position) == 7
                               for s in states.values()),
                   40.0, "/snake_a/joint_states and /snake_b/joint_states", procs=[proc])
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
    assert "did not stop; killing" not in proc.log_text()


def test_a_dying_child_stops_bringup(tmp_path):
    proc = start_bringup(tmp_path, "--shm-key", str(rosproc.unique_shm_key()))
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
    assert declared == {"gui": "false", "real_time_factor": "", "shm_key": "", "gait": "true"}
    opaque = [e for e in entities if "function" in e.kwargs][0]
    context = {"gui": "true", "real_time_factor": "0.5", "shm_key": "777", "gait": "true"}
    built = opaque.kwargs["function"](context)
    specs = nodes.node_specs(gui=True, real_time_factor=0.5, shm_key=777)
    assert [n.kwargs["executable"] for n in built] == [s.executable for s in specs]
    assert [n.kwargs["namespace"] for n in built] == [s.namespace or None for s in specs]
    for n, s in zip(built, specs):
        assert n.kwargs["package"] == "requbis_ros"
        files = [p for p in n.kwargs["parameters"] if isinstance(p, str)]
        dicts = [p for p in n.kwargs["parameters"] if isinstance(p, dict)]
        assert files == ([str(share / "config" / "gaits.yaml")] if s.label == "gait" else [])
        assert dicts == [s.parameters]
    context["gait"] = "false"
    assert len(opaque.kwargs["function"](context)) == 4
