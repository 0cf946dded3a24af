"""The nodes' parameter tables (requbis_ros.node_glue) against the params files of config/
and against rclpy: every parameter a file gives is in its node's table with a compatible
type, and the defaults agree; declared from a table, a parameter has its descriptor, its
range in ``describe``, its checks and, read at start, its refusal at runtime."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import pytest
import yaml

from requbis_ros import node_glue
from requbis_ros.node_glue import PARAMETERS, ConfigError, find
from requbis_ros.nodes import node_specs

REPO = Path(__file__).resolve().parents[1]
# what a params file sets to another value than the node's default, on purpose
DELIBERATE = {
    ("driver.yaml", "connect_timeout"): "in simulation the sim may start after the drivers",
    ("driver_dynamixel.yaml", "backend"): "the real robot's file",
}
NOT_NODES = {"virtual_bus.yaml": "the emulator's flags, not a ROS node"}
STANDARD = {"use_sim_time"}  # rclpy's own


def _files() -> dict[str, str]:
    """params file -> the node (table) it is for, from the launch list."""
    specs = node_specs() + node_specs(real=True, ports={"snake_a": "/dev/null",
                                                        "snake_b": "/dev/null"})
    return {s.params_file: s.executable for s in specs if s.params_file}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _given(path: Path) -> dict:
    data = yaml.safe_load(path.read_text()) or {}
    out = {}
    for section in data.values() if isinstance(data, dict) else ():
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            out.update(_flat(section["ros__parameters"]))
    return out


def _compatible(kind: str, value) -> bool:
    scalar = {"bool": lambda v: isinstance(v, bool),
              "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "double": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
              "string": lambda v: isinstance(v, str)}
    if kind == "any":
        return True
    if kind.endswith("[]"):
        return isinstance(value, list) and all(scalar[kind[:-2]](v) for v in value)
    return scalar[kind](value)


def test_every_params_file_is_a_nodes_and_names_only_its_parameters():
    files = _files()
    with_params = sorted(p.name for p in (REPO / "config").glob("*.yaml") if _given(p))
    assert sorted(set(with_params) - set(NOT_NODES)) == sorted(files)
    assert set(files.values()) <= set(PARAMETERS)
    for file, node in files.items():
        for name, value in _given(REPO / "config" / file).items():
            if name in STANDARD:
                continue
            p = find(node, name)
            assert p is not None, f"{file}: {name} is no parameter of {node}"
            assert _compatible(p.kind, value), f"{file}: {name} = {value!r} is not {p.kind}"


def test_the_params_files_give_the_tables_defaults():
    for file, node in _files().items():
        for name, value in _given(REPO / "config" / file).items():
            p = find(node, name)
            if p is None or p.default is None or (file, name) in DELIBERATE:
                continue
            assert value == p.default, f"{file}: {name} = {value!r}, {node}'s default " \
                                       f"{p.default!r}"
    assert all((file, name) in {(f, n) for f in _files() for n in _given(REPO / "config" / f)}
               for file, name in DELIBERATE)


def test_the_sim_table_and_the_world_agree():
    from requbis_sim import world

    sim = PARAMETERS["sim"]
    assert sim["lateral_friction"].default == [world.DEFAULT_LATERAL_FRICTION] * 8
    assert sim["anisotropic_friction"].default == list(world.ISOTROPIC)
    assert tuple(sim["snakes"].default) == world.DEFAULT_SNAKES
    given = _given(REPO / "config" / "sim.yaml")
    for i, s in enumerate(sim["snakes"].default):  # the spawn family's default is the world's
        assert given[f"{s}.spawn"] == pytest.approx(world.default_spawn(i).as_list())


def test_each_default_passes_its_own_check_and_a_row_per_parameter():
    for node, table in PARAMETERS.items():
        for p in table.values():
            if p.default is not None:
                assert p.check(p.default) == p.default, (node, p.name)
        rows = node_glue.markdown(node).splitlines()
        assert rows[0] == "| name | type | default | range | description |"
        assert len(rows) == 2 + len(table)
        assert all(row.startswith(f"| `{name}` |") for row, name in zip(rows[2:], table))


def test_checks_and_their_reasons():
    mm = PARAMETERS["mode_manager"]
    assert mm["settle_time"].check(1) == 1.0 and isinstance(mm["settle_time"].check(1), float)
    with pytest.raises(ValueError, match=r"joint_state_timeout must be > 0 and <= 60, got 0"):
        mm["joint_state_timeout"].check(0.0)
    with pytest.raises(ValueError, match="must be a finite number"):
        mm["fall_tilt_deg"].check(math.inf)
    with pytest.raises(ValueError, match="must be a number"):
        mm["settle_time"].check("long")
    for number_as_text in ("90", ["0.1", 1.0]):  # a string parameter is not a number
        with pytest.raises(ValueError, match="must be a number"):
            PARAMETERS["sim"]["lateral_friction"].check(number_as_text)
    with pytest.raises(ValueError, match=r"peer_timeout must be >= 1 and <= 60"):
        mm["peer_timeout"].check(1e-9)  # below two heartbeats: every peer looks gone
    with pytest.raises(ValueError, match=r"upright_tilt_deg must be > 0 and <= 90"):
        mm["upright_tilt_deg"].check(180)  # no snake would be refused to rise
    with pytest.raises(ValueError, match=r"settle_time must be a number, got \[1.0, 2.0\]"):
        mm["settle_time"].check([1, 2])
    assert PARAMETERS["sim"]["lateral_friction"].check(0.7) == 0.7  # one for all links
    exclude = PARAMETERS["recorder"]["exclude"]
    assert exclude.check(None) == []  # `-p exclude:=[]`: ROS gives an empty list no type
    assert exclude.check(["", "/snake_a/_sim/joint_states"]) == ["", "/snake_a/_sim/joint_states"]
    for relative_or_pattern in ("snake_a/joint_states", "/snake_a/_sim/*"):
        with pytest.raises(ValueError, match="is not an absolute topic name"):
            PARAMETERS["live_view"]["exclude"].check([relative_or_pattern])
    with pytest.raises(ValueError, match=r"port must be >= 0 and <= 65535, got 70000"):
        PARAMETERS["live_view"]["port"].check(70000)
    assert find("gait", "gaits.rolling.ax_deg").name == "gaits.<gait>.<key>"
    assert find("gait", "gaits.rolling") is None
    assert find("sim", "snake_a.spawn").name == "<snake>.spawn"


@pytest.fixture
def ros():
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


def _node(context, table: str, **overrides):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    class Probe(node_glue.TableNode, Node):
        TABLE = table

    return Probe(f"probe_{table}", context=context, start_parameter_services=False,
                 parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def _result(node, params):
    from rcl_interfaces.msg import SetParametersResult

    try:
        node.check_changes(params)
    except ValueError as e:
        return SetParametersResult(successful=False, reason=str(e))
    return SetParametersResult(successful=True)


def test_a_table_declared_on_a_node(ros):
    from rclpy.parameter import Parameter

    node = _node(ros, "mode_manager", settle_time=2)
    try:
        values = node.declare_table()
        assert values["settle_time"] == 2.0 and values["snakes"] == ["snake_a", "snake_b"]
        d = node.describe_parameter("joint_state_timeout")
        assert d.description.startswith("s (of node and wall clock both)")
        assert d.additional_constraints == "> 0 and <= 60; changeable at runtime"
        assert d.dynamic_typing
        (r,) = d.floating_point_range
        assert (r.from_value, r.to_value) == (0.0, 60.0)
        assert node.describe_parameter("snakes").additional_constraints == "read at start"
        assert not node.describe_parameter("snakes").floating_point_range
        assert node.check_changes([Parameter("lead_time", value=0)]) == {"lead_time": 0.0}
        # set through rclpy after a describe: refused in the node's words, not rclpy's
        node.add_on_set_parameters_callback(lambda params: _result(node, params))
        (r,) = node.set_parameters([Parameter("joint_state_timeout", value=-1.0)])
        assert not r.successful and "joint_state_timeout must be > 0 and <= 60, got -1" \
            in r.reason, r.reason
        (r,) = node.set_parameters([Parameter("joint_state_timeout", value=2)])
        assert r.successful and node.get_parameter("joint_state_timeout").value == 2
        for name, value, reason in (
                ("snakes", ["snake_a"], "snakes is read at start (the snakes and their topics "
                                        "are made at start); restart the node to change it"),
                ("use_sim_time", True, "use_sim_time is read at start (the clock is chosen "
                                       "at start)"),
                ("lead_time", -1.0, "parameter lead_time must be >= 0 and <= 10, got -1")):
            with pytest.raises(ValueError) as e:
                node.check_changes([Parameter(name, value=value)])
            assert reason in str(e.value)
    finally:
        node.destroy_node()


def test_a_bad_value_at_start_is_a_config_error(ros):
    for overrides, reason in (({"rate": 0}, "parameter rate must be > 0, got 0"),
                              ({"baud_rate": 1.5}, "parameter baud_rate: "),
                              ({"watchdog_timeout": "x"}, "watchdog_timeout must be a number")):
        node = _node(ros, "driver", **overrides)
        try:
            with pytest.raises(ConfigError) as e:
                node.declare_table()
            assert reason in str(e.value)
        finally:
            node.destroy_node()


def test_an_integer_range_in_describe(ros):
    node = _node(ros, "live_view")
    try:
        assert node.declare_table()["port"] == 8765
        (r,) = node.describe_parameter("port").integer_range
        assert (r.from_value, r.to_value) == (0, 65535)
    finally:
        node.destroy_node()


def test_markdown_on_the_command_line(capsys):
    assert node_glue._cli(["--markdown", "gait"]) == 0
    out = capsys.readouterr().out
    assert "| `publish_period` | double | `0.1` | `> 0` | s between trajectory messages |" in out


def test_the_parameters_page_is_the_tables():
    page = (REPO / "docs" / "parameters.md").read_text()
    assert page == node_glue.parameters_page(), (
        "docs/parameters.md is not the tables: python -m requbis_ros.node_glue --page "
        "> docs/parameters.md")


def test_the_readme_names_parameters_of_the_tables_with_their_defaults():
    """Each README node table's `param` row names parameters of that node's table, and a
    default given in brackets after a name is the table's."""
    node, checked = None, 0
    for line in (REPO / "README.md").read_text().splitlines():
        m = re.match(r"\*\*`(\w+)`\*\*", line)
        if m:
            node = m.group(1)
        if not line.startswith("| param |"):
            continue
        assert node in PARAMETERS, line
        for name, given in re.findall(r"`([^`]+)`(?: \(([^;,)\s]+))?", line):
            p = find(node, name)
            assert p is not None, f"README: {node} has no parameter {name!r}"
            checked += 1
            if not given:
                continue
            d = p.default
            if isinstance(d, bool):
                assert given == str(d).lower(), (node, name, given, d)
            elif isinstance(d, (int, float)):
                assert float(given) == pytest.approx(d), (node, name, given, d)
            else:
                assert given == d, (node, name, given, d)
    assert checked >= 20


_NICE_PROBE = """
import json, os, sys
from requbis_ros.node_glue import set_niceness
import threading
t = threading.Thread(target=threading.Event().wait, daemon=True)
t.start()  # a thread started before: reniced too
before = open("/proc/self/autogroup").read().split()[-1:]
print(repr(set_niceness(int(sys.argv[1]))))
print(max(os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir("/proc/self/task")),
      min(os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir("/proc/self/task")))
print(json.dumps([before, open("/proc/self/autogroup").read().split()[-1:]]))
"""


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="needs Linux autogroups")
@pytest.mark.parametrize("own_session", [True, False])
def test_set_niceness_renices_every_thread_and_only_its_own_autogroup(own_session):
    """The nodes with a ``nice`` parameter: every thread at it; the autogroup only for a
    process that leads its session (the caller's session, a shell's say, is left alone)."""
    import json
    import os
    import subprocess
    import sys

    # [] where the process is in no autogroup of its own (e.g. in a container whose
    # processes never started a session: they share the kernel's default group)
    mine = open("/proc/self/autogroup").read().split()[-1:]
    out = subprocess.run([sys.executable, "-c", _NICE_PROBE, "7"], capture_output=True,
                         text=True, timeout=60, start_new_session=own_session,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    problem, threads, group = out.stdout.split("\n")[:3]
    assert problem == "''"
    assert threads == "7 7"
    before, after = json.loads(group)
    if own_session:  # the probe's own group, from its setsid(): set when there is one
        assert after == (["7"] if before else [])
    else:
        assert before == after == mine
    assert open("/proc/self/autogroup").read().split()[-1:] == mine


def test_only_the_viewer_runs_below_the_control_loop():
    """The gait node's and the mode manager's trajectories feed the drivers: at a lower
    priority they arrived after their start on a busy machine and were refused."""
    assert PARAMETERS["live_view"]["nice"].default == 10
    for table in ("driver", "sim", "gait", "mode_manager", "recorder"):
        assert "nice" not in PARAMETERS[table]


def test_integer_and_boolean_parameters_are_type_checked():
    """A node that declares from its overrides gets the override's type: the check says."""
    n, b = node_glue.Param("n", 10, "an int", low=0, high=19), node_glue.Param("b", True, "a bool")
    assert n.check(7) == 7 and b.check(False) is False
    for bad in ("abc", 3.5, True, [1, 2]):
        with pytest.raises(ValueError, match="parameter n must be an integer"):
            n.check(bad)
    for bad in (1, "true", 0.0):
        with pytest.raises(ValueError, match="parameter b must be true or false"):
            b.check(bad)


def _fake_autogroup(monkeypatch, shown, refusals):
    """/proc/<pid>/autogroup reading ``shown`` and refusing the first ``refusals`` writes
    with EAGAIN; returns the list of the writes that went through."""
    import builtins
    import io

    real_open, written = builtins.open, []

    class Sink(io.StringIO):
        def close(self):
            written.append(self.getvalue())
            super().close()

    def fake_open(path, mode="r", *args, **kwargs):
        if not str(path).endswith("/autogroup"):
            return real_open(path, mode, *args, **kwargs)
        if "w" not in mode:
            return io.StringIO(shown)
        if refusals[0] > 0:
            refusals[0] -= 1
            raise BlockingIOError(11, "Resource temporarily unavailable")
        return Sink()

    monkeypatch.setattr(builtins, "open", fake_open)
    return written


def test_write_autogroup_waits_out_the_kernels_rate_limit(monkeypatch):
    """Without CAP_SYS_ADMIN the kernel takes one autogroup change every 100 ms."""
    written = _fake_autogroup(monkeypatch, "/autogroup-12 nice 0\n", refusals := [2])
    assert node_glue.write_autogroup("self", 10) == ""
    assert refusals == [0] and written == ["10"]
    written = _fake_autogroup(monkeypatch, "/autogroup-12 nice 0\n", [10 ** 6])
    assert "100 ms" in node_glue.write_autogroup("self", 10, wait=0.2)
    assert written == []


def test_write_autogroup_leaves_a_process_in_no_autogroup_alone(monkeypatch):
    """In a cgroup of its own (a container) the file reads empty: the autogroup is not in
    effect and nothing is written."""
    written = _fake_autogroup(monkeypatch, "", [0])
    assert node_glue.write_autogroup("self", 10) == ""
    assert written == []


_FIFO_PROBE = """
import json, os, sys, threading
import rclpy
from requbis_ros.node_glue import REALTIME_DROPPED, realtime_thread, set_thread_priority

class Log:
    said = []
    def info(self, m): self.said.append(("info", m))
    def warning(self, m): self.said.append(("warning", m))

class Node:
    log = Log()
    def get_logger(self): return self.log

rclpy.init()
ros = rclpy.create_node("fifo_probe")  # the middleware's threads (Fast DDS's)
before = threading.Thread(target=threading.Event().wait, daemon=True, name="before")
before.start()
applied = set_thread_priority(Node(), int(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "")
after = threading.Thread(target=threading.Event().wait, daemon=True, name="after")
after.start()  # started by the executor's thread: inherits the normal scheduler
asked, ready = [], threading.Event()
def loop():
    asked.append(realtime_thread())
    ready.set()
    threading.Event().wait()
threading.Thread(target=loop, daemon=True, name="loop").start()
ready.wait()
python = {t.native_id: t.name for t in threading.enumerate()}
policies = {}
for t in os.listdir("/proc/self/task"):
    with open(f"/proc/self/task/{t}/comm") as f:
        comm = f.read().strip()
    kind = python.get(int(t)) or ("dds" if comm.startswith("dds.") else "other native")
    policies.setdefault(kind, set()).add(
        (os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority))
print(json.dumps({"applied": applied, "asked": asked, "said": Node.log.said,
                  "policies": {k: sorted(v) for k, v in policies.items()}}))
"""


def _fifo_probe(*args):
    import json
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FIFO_PROBE, *args], capture_output=True,
                         text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="POSIX scheduling")
def test_thread_priority_puts_the_middleware_and_the_loop_at_sched_fifo_or_says_why_not():
    """The sim's and the drivers' loop: the middleware's threads (Fast DDS's) at once, a
    control loop that asks (realtime_thread); the executor's thread and the Python threads
    it starts stay at the normal scheduler. Where the privilege is missing (an
    unprivileged user, a container without real-time runtime) a warning says so and
    nothing changes."""
    other = [[os.SCHED_OTHER, 0]]
    r = _fifo_probe("7")
    if r["applied"]:
        fifo = [[os.SCHED_FIFO, 7]]
        assert r["policies"]["dds"] == fifo and r["policies"]["loop"] == fifo, r
        assert r["policies"]["rt-watchdog"] == [[os.SCHED_FIFO, 8]], r
        for thread in ("MainThread", "before", "after"):
            assert r["policies"][thread] == other, r
        assert r["asked"] == [True]
        assert r["said"] == [["info", "SCHED_FIFO priority 7 (parameter thread_priority) for "
                              "the middleware's threads; the executor's at the normal "
                              "scheduler"]]
    else:
        assert {p for v in r["policies"].values() for p in map(tuple, v)} == {tuple(other[0])}
        assert r["said"][0][0] == "warning" and "SCHED_FIFO refused" in r["said"][0][1]
        assert r["asked"] == [False]
    for args in (["0"], ["50", "the sim runs free (real_time_factor 0)"]):
        off = _fifo_probe(*args)
        assert not off["applied"] and off["asked"] == [False], off
        assert {p for v in off["policies"].values() for p in map(tuple, v)} == \
            {tuple(other[0])}, off
    assert off["said"] == [["info", "parameter thread_priority 50 not applied: the sim runs "
                            "free (real_time_factor 0)"]]


def test_thread_priority_refused_is_a_warning_not_an_error(monkeypatch):
    said = []

    class Node:
        def get_logger(self):
            return type("L", (), {"warning": lambda _, m: said.append(m),
                                  "info": lambda _, m: said.append(m)})()

    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert node_glue.set_thread_priority(Node(), 50) is False
    assert len(said) == 1 and "SCHED_FIFO refused (Operation not permitted)" in said[0]
    assert "rtprio" in said[0]


# both probes: a node whose logger keeps what it is told
_PROBE_HEAD = """
import os, sys, threading, time
from requbis_ros.node_glue import REALTIME_DROPPED, realtime_thread, set_thread_priority

said = []
class Node:
    def get_logger(self):
        return type("L", (), {"info": lambda _, m: said.append(m),
                              "warning": lambda _, m: said.append(m),
                              "error": lambda _, m: said.append(m)})()
"""

_RUNAWAY_PROBE = _PROBE_HEAD + """
def spin(until):  # a loop that never waits, at a real-time priority
    while os.sched_getscheduler(0) == os.SCHED_FIFO and time.monotonic() < until:
        pass

def rt_spin(until):  # a control loop started later, which takes the priority
    assert realtime_thread()
    spin(until)

if not set_thread_priority(Node(), 10, window=0.3, this_thread=sys.argv[1] == "main"):
    print("refused")
else:
    t0 = time.monotonic()
    if sys.argv[1] == "main":  # the sim's stepping loop
        spin(t0 + 5.0)
    else:  # in a thread of its own, the main thread waiting (the driver's loop)
        t = threading.Thread(target=rt_spin, args=(t0 + 5.0,))
        t.start()
        t.join()
    print(os.sched_getscheduler(0) == os.SCHED_OTHER and REALTIME_DROPPED.is_set(),
          round(time.monotonic() - t0, 1))
    print(said[-1])
"""


def _runaway_probe(probe, where):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", probe, where], capture_output=True,
                         text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    if out.stdout.strip() == "refused":
        pytest.skip("no privilege for SCHED_FIFO here (the refusal is tested above)")
    return out.stdout


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="POSIX scheduling")
@pytest.mark.parametrize("where", ["main", "thread"])
def test_a_real_time_process_that_spins_is_put_back_at_the_normal_scheduler(where):
    """A 100 % loop at SCHED_FIFO keeps a core from every ordinary process (two of them,
    the machine), and from the node's own threads of that priority: the watchdog one
    priority above puts the process back after a window (0.3 s here) of it."""
    out = _runaway_probe(_RUNAWAY_PROBE, where)
    back, took = out.split("\n")[0].split()
    assert back == "True" and float(took) < 3.0, out
    assert "of a core" in out and "normal scheduler" in out


_BURST_PROBE = _PROBE_HEAD + """
if not set_thread_priority(Node(), 10, window=0.3):
    print("refused")
else:
    done, policy = threading.Event(), []
    def control_loop():  # at real time, waiting for its next state
        assert realtime_thread()
        while not done.wait(0.005):
            pass
        policy.append(os.sched_getscheduler(0))
    loop = threading.Thread(target=control_loop)
    loop.start()
    t0, c0 = time.monotonic(), time.thread_time()
    # the executor's burst: 2 s of CPU, 6 windows of a core where it has one (beside busy
    # processes it gets less of one, and takes longer)
    while time.thread_time() - c0 < 2.0 and time.monotonic() < t0 + 30.0:
        sum(range(1000))
    spent = time.thread_time() - c0
    done.set()
    loop.join()
    print(REALTIME_DROPPED.is_set(), policy == [os.SCHED_FIFO],
          os.sched_getscheduler(0) == os.SCHED_OTHER, round(spent, 2))
    print(said)
"""


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="POSIX scheduling")
def test_a_burst_of_the_executors_thread_keeps_the_control_loop_at_real_time():
    """A hostile review's burst (30 trajectories of 10 000 points to a driver: seconds of
    its executor's thread, which deserialises and checks them) is CPU at the normal
    scheduler, which delays no other process: the watchdog does not count it, and the
    control loop, waiting at SCHED_FIFO meanwhile, keeps its priority."""
    out = _runaway_probe(_BURST_PROBE, "burst")
    dropped, loop_fifo, main_other, spent = out.split("\n")[0].split()
    assert float(spent) > 1.0, out  # the burst did use a core for 3 windows and more
    assert (dropped, loop_fifo, main_other) == ("False", "True", "True"), out


_FREEZE_CHILD = """
import gc, sys
from requbis_ros import node_glue

class Node:
    def destroy_node(self):
        pass

def spin(node):
    made_after = [[k] for k in range(1000)]  # objects of the run: collected as ever
    print(gc.get_freeze_count(), len(gc.get_objects()), flush=True)

sys.exit(node_glue.main(Node, [], name="frozen", what="x", spin=spin))
"""


def test_a_node_process_leaves_the_objects_of_its_start_out_of_the_collections():
    """node_glue.main freezes the heap before it spins: a full collection of the start's
    objects held a driver's GIL (its control loop) for 110-160 ms."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FREEZE_CHILD], capture_output=True,
                         text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    frozen, tracked = (int(v) for v in out.stdout.split())
    assert frozen > 10_000  # rclpy and the suite's modules
    assert 1000 <= tracked < 5_000  # what collections still scan: the run's own
