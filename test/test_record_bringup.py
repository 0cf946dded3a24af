"""bringup --record / --foxglove and the launch file's record:=true / foxglove:=true:
the recorder first and the live view last, refusals before anything starts, and a
watching node that exits leaves the robot's nodes running."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import types

import pytest
import rosproc

from requbis_ros import nodes

REPO = rosproc.REPO
LAUNCH = REPO / "launch" / "requbis.launch.py"


def bringup(*args, timeout=60):
    env = rosproc.isolated_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "requbis_ros.bringup", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_dry_run_puts_the_recorder_first_and_the_live_view_last(tmp_path):
    r = bringup("--record", str(tmp_path / "bag"), "--foxglove", "8799", "--dry-run")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "recorder" in lines[0] and f"dir:={tmp_path / 'bag'}" in lines[0]
    assert "live_view" in lines[-1] and "port:=8799" in lines[-1]
    assert len(lines) == 2 + len(nodes.node_specs())
    assert not (tmp_path / "bag").exists()  # a dry run writes nothing


def test_bad_record_directory_and_taken_port_are_refused_before_anything_starts(tmp_path):
    (tmp_path / "file").write_text("x")
    r = bringup("--record", str(tmp_path / "file" / "bag"))
    assert r.returncode == 2 and "--record: cannot create the bag directory" in r.stderr
    assert "started" not in r.stdout
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "metadata.yaml").write_text("{}")
    r = bringup("--record", str(tmp_path / "old"))
    assert r.returncode == 2 and "metadata.yaml exists" in r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = bringup("--foxglove", str(port))
    assert r.returncode == 2 and f"--foxglove: port {port} on 127.0.0.1 is taken" in r.stderr
    assert "started" not in r.stdout


def test_a_watching_node_that_exits_leaves_the_others_running(tmp_path):
    """A required node (a recorder stands in: light) and a live view that cannot have its
    port: bringup says the view exited and keeps the other one; SIGINT stops it, exit 0."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        script = textwrap.dedent(f"""
            import sys
            from requbis_ros.bringup import Bringup
            from requbis_ros.nodes import NodeSpec
            specs = [NodeSpec("keeper", "no-such-exe", "requbis_ros.recorder_node",
                              parameters={{"dir": {str(tmp_path / "bag")!r}}}),
                     NodeSpec("view", "no-such-exe", "requbis_ros.live_view",
                              parameters={{"port": {port}}}, required=False)]
            sys.exit(Bringup(specs, 10.0).run())
        """)
        env = rosproc.isolated_env()
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
        proc = rosproc.NodeProcess("bringup", [sys.executable, "-c", script], env=env,
                                   log_dir=tmp_path).start()
        try:
            proc.wait_for_log(r"view exited \(exit code 1\); the other nodes run on", 60)
            proc.wait_for_log(r"recording into", 60)
            assert proc.alive()
        finally:
            assert proc.stop() == 0, proc.describe()
    assert proc.find_log(r"\[recorder\] bag closed")


def test_launch_file_adds_the_watching_nodes_without_shutdown_on_exit(monkeypatch, tmp_path):
    """The launch file against stand-ins for `launch` / `launch_ros` (not on PyPI)."""

    class Action:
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
    actions.DeclareLaunchArgument = actions.OpaqueFunction = actions.Shutdown = Action
    subs = types.ModuleType("launch.substitutions")
    subs.LaunchConfiguration = LaunchConfiguration
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = Action
    ament = types.ModuleType("ament_index_python.packages")
    ament.get_package_share_directory = lambda pkg: str(tmp_path)
    for name, mod in {"launch": launch, "launch.actions": actions,
                      "launch.substitutions": subs, "launch_ros": launch_ros,
                      "launch_ros.actions": ros_actions,
                      "ament_index_python.packages": ament}.items():
        monkeypatch.setitem(sys.modules, name, mod)
    ns: dict = {}
    exec(compile(LAUNCH.read_text(), str(LAUNCH), "exec"), ns)
    entities = ns["generate_launch_description"]()
    context = {e.args[0]: e.kwargs["default_value"] for e in entities if e.args}
    assert {k: context[k] for k in ("record", "record_dir", "foxglove", "foxglove_port")} == \
        {"record": "false", "record_dir": "", "foxglove": "false", "foxglove_port": "8765"}
    function = [e for e in entities if "function" in e.kwargs][0].kwargs["function"]
    plain = function(context)
    assert all(n.kwargs["on_exit"] is not None for n in plain)
    context.update(record="true", record_dir=str(tmp_path / "bag"), foxglove="true",
                   foxglove_port="8790")
    built = function(context)
    assert [n.kwargs["executable"] for n in built] == \
        ["recorder"] + [n.kwargs["executable"] for n in plain] + ["live_view"]
    assert built[0].kwargs["parameters"][-1]["dir"] == str(tmp_path / "bag")
    assert built[-1].kwargs["parameters"][-1]["port"] == 8790
    assert built[0].kwargs["on_exit"] is None and built[-1].kwargs["on_exit"] is None
    assert all(n.kwargs["on_exit"] is not None for n in built[1:-1])
    with pytest.raises(ValueError):
        function(dict(context, foxglove_port="99999"))
