"""The layering of the packages, read from their source (ast, nothing is imported): no
import circle among the modules of requbis_ros and requbis_sim; requbis_ros/core imports
neither ROS nor anything of the repository outside the core; and the nodes and backends
of requbis_ros import nothing from requbis_sim. Plain pytest, no ROS.

Every import counts, also the ones inside functions (a circle that only a late import lets
load is still a circle for a reader).
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("requbis_ros", "requbis_sim")

# Top-level modules that are ROS 2 (client library, interfaces, launch, tools).
ROS_MODULES = {"rclpy", "rcl_interfaces", "builtin_interfaces", "rosidl_runtime_py",
               "rosidl_parser", "launch", "launch_ros", "ament_index_python", "rosbag2_py",
               "tf2_ros", "rosgraph_msgs", "requbis_msgs", "std_srvs", "rosidl_generator_py"}

# The modules of requbis_ros that are the simulator's client in their own process, and
# why: benchmarks all. The nodes and backends are not among them: they reach the sim
# through its ROS topics and the virtual bus through a serial port, as the real robot.
SIM_IN_PROCESS = {
    "requbis_ros.bench": "sim.raw_real_time_factor steps a DIRECT World alone",
    "requbis_ros.bench_legged": "the legged modes' figures in DIRECT worlds",
    "requbis_ros.bench_drive": "the drive and odometry figures in DIRECT worlds",
    "requbis_ros.bench_bus": "sets the virtual bus' latency model and reads its timing "
                             "through the emulator's control socket client",
}


def is_ros(module: str) -> bool:
    top = module.split(".")[0]
    return top in ROS_MODULES or top.endswith(("_msgs", "_srvs", "_interfaces"))


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def imports(name: str, path: Path, known) -> set[str]:
    """Every module ``name`` imports: the repository's by their full name (a name taken
    from a package is its submodule when there is one, else the package), others by the
    name written."""
    out = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for a in node.names:
                sub = f"{source}.{a.name}"
                out.add(sub if sub in known else source)
    return out - {name}


@functools.lru_cache(maxsize=1)
def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports(name, path, mods) for name, path in mods.items()}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import circle [a, b, ..., a] among the modules of ``edges``, or None."""
    state: dict[str, int] = {}  # 1 on the path, 2 done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(edges[n] & edges.keys()):
            if state.get(m) == 1:
                return path[path.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_circles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c", "x"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"a.b"}, "a.b": {"a"}}) == ["a", "a.b", "a"]


def test_the_graph_sees_relative_late_and_package_imports(tmp_path):
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .a import X\n")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n    import numpy\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("from .. import a\nfrom ..a import f\n")
    known = {"p", "p.a", "p.sub", "p.sub.b"}
    assert imports("p", pkg / "__init__.py", known) == {"p.a"}
    assert imports("p.a", pkg / "a.py", known) == {"p.sub.b", "numpy"}
    assert imports("p.sub.b", pkg / "sub" / "b.py", known) == {"p.a"}


def test_no_import_circle():
    edges = graph()
    assert {"requbis_ros.core.model", "requbis_ros.backends.dxl_protocol",
            "requbis_sim.virtual_bus"} <= edges.keys()  # both packages were read
    cycle = find_cycle(edges)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_core_imports_no_ros_and_nothing_above_it():
    for name, deps in graph().items():
        if name != "requbis_ros.core" and not name.startswith("requbis_ros.core."):
            continue
        assert not {d for d in deps if is_ros(d)}, f"{name} imports ROS"
        ours = {d for d in deps if d.split(".")[0] in PACKAGES}
        above = {d for d in ours if d != "requbis_ros.core"
                 and not d.startswith("requbis_ros.core.")}
        assert not above, f"{name} imports {sorted(above)} from outside the core"


def test_only_in_process_users_of_the_simulator_import_requbis_sim():
    users = {name for name, deps in graph().items() if name.startswith("requbis_ros")
             and any(d.split(".")[0] == "requbis_sim" for d in deps)}
    assert users == set(SIM_IN_PROCESS)  # every listed one still does: the list stays true


# what the node glue may take from the repository: the core and the backends' interface
GLUE_BELOW = ("requbis_ros.core", "requbis_ros.backends.base")


def test_the_node_glue_sits_below_every_node():
    """requbis_ros.node_glue is imported by the nodes (and by the sim bridge): it imports
    none of them, only the core and requbis_ros.backends.base (no ROS but rclpy's)."""
    deps = graph()["requbis_ros.node_glue"]
    ours = {d for d in deps if d.split(".")[0] in PACKAGES}
    assert ours and all(any(d == b or d.startswith(b + ".") for b in GLUE_BELOW)
                        for d in ours), sorted(ours)
    users = {name for name, d in graph().items() if "requbis_ros.node_glue" in d}
    assert {"requbis_ros.driver_node", "requbis_ros.gait_node", "requbis_ros.mode_manager",
            "requbis_ros.recorder_node", "requbis_ros.live_view",
            "requbis_sim.sim_node"} <= users
