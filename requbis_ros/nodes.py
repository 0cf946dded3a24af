"""The node processes of the suite, one list for bringup and the launch file.

No ROS import: ``requbis_ros.bringup`` (pip-only machines) and ``launch/requbis.launch.py``
(``ros2 launch``) both build their processes from :func:`node_specs`, so the two cannot
start different sets of nodes, namespaces or parameters. Two set-ups: the simulation
(default: sim, a sim driver per snake, gait, all on sim time) and the real robot
(``real=True``: a dynamixel driver per snake given a serial port, gait, wall-clock time,
no sim).
"""

from __future__ import annotations

import math
import re
import secrets
from dataclasses import dataclass, field

from requbis_ros.core.urdf import SNAKES

PACKAGE = "requbis_ros"


@dataclass(frozen=True)
class NodeSpec:
    label: str  # unique name for messages: sim, driver_snake_a, gait
    executable: str  # console script in lib/requbis_ros (what `ros2 run` runs)
    module: str  # the same entry point for `python -m` when not installed
    namespace: str = ""  # "" = global, else the snake's namespace (no slashes)
    params_file: str = ""  # file name in share/requbis_ros/config; used only if it exists
    parameters: dict = field(default_factory=dict)  # overrides, applied after the file
    required: bool = True  # False: its exit leaves the others running (recorder, live view)


def node_specs(*, gui: bool | None = None, real_time_factor: float | None = None,
               lockstep: bool | None = None, gait: bool = True, mode_manager: bool = True,
               snakes: tuple[str, ...] = SNAKES,
               sim_overrides: dict | None = None, real: bool = False,
               ports: dict[str, str] | None = None,
               attachment_ports: dict[str, str] | None = None,
               driver_overrides: dict | None = None,
               gait_overrides: dict | None = None) -> list[NodeSpec]:
    """The nodes to start; None leaves a parameter to its file.

    Simulation (``real`` False): sim, a driver per snake of ``snakes`` (config/driver.yaml,
    backend sim), the gait node and the mode manager, every node but sim with
    ``use_sim_time``. ``lockstep`` False: the sim runs on its own clock.
    ``sim_overrides``: more sim parameters (name to value), e.g. friction or recording.
    The sim gets an ``identity`` (its ``identity`` override, else a new random one) and
    every driver the same as ``sim_identity``: the drivers follow that sim only, never a
    second suite's on the same ROS domain (docs/DESIGN.md).

    Real robot (``real`` True): no sim; a driver for each snake of ``ports`` ({snake: serial
    port of its bus adapter}, at least one) with config/driver_dynamixel.yaml (backend
    dynamixel), its ``port`` and, if given, ``attachment_ports[snake]``; the gait node for
    those snakes; the mode manager when both snakes have a port; ``use_sim_time`` false
    everywhere. The sim-only options (``gui``, ``real_time_factor``, ``lockstep``,
    ``sim_overrides``) are refused there.

    ``driver_overrides``: more driver parameters for every driver (e.g. latency_timer);
    ``gait_overrides``: more gait node parameters (e.g. plan_cache_dir).
    ValueError on a bad combination.
    """
    drivers: dict = dict(driver_overrides or {})
    for reserved in ("snake", "backend", "use_sim_time", "port", "attachment_port",
                     "sim_identity"):
        if reserved in drivers:
            raise ValueError(f"driver parameter {reserved} is set by the bringup itself"
                             + (" (use the port options)" if "port" in reserved else ""))
    gaits: dict = dict(gait_overrides or {})
    for reserved in ("use_sim_time", "snakes"):
        if reserved in gaits:
            raise ValueError(f"gait parameter {reserved} is set by the bringup itself")
    if gaits and not gait:
        raise ValueError("gait parameters given, but no gait node")
    if real:
        sim_only = {"gui": gui, "real_time_factor": real_time_factor, "lockstep": lockstep,
                    "sim parameters": sim_overrides or None}
        given = [name for name, value in sim_only.items() if value is not None and
                 (value or name == "lockstep")]
        if given:
            raise ValueError(f"{', '.join(given)}: simulation options, not for the real robot")
        ports = dict(ports or {})
        unknown = sorted(set(ports) - set(SNAKES)) + sorted(
            set(attachment_ports or {}) - set(SNAKES))
        if unknown:
            raise ValueError(f"unknown snakes {unknown}; snakes are {list(SNAKES)}")
        if not ports:
            raise ValueError("the real robot needs the serial port of at least one snake, "
                             "e.g. snake_a:=/dev/ttyUSB0")
        empty = [snake for snake, port in ports.items() if not str(port).strip()]
        if empty:
            raise ValueError(f"empty port for {empty}")
        lonely = sorted(set(attachment_ports or {}) - set(ports))
        if lonely:
            raise ValueError(f"attachment port for {lonely}, which have no bus port")
        specs = []
        real_snakes = [s for s in SNAKES if s in ports]
        for snake in real_snakes:
            # backend also here: a missing yaml must not leave the driver on pybullet
            params = {"snake": snake, "backend": "dynamixel", "use_sim_time": False,
                      "port": str(ports[snake])}
            if (attachment_ports or {}).get(snake):
                params["attachment_port"] = str(attachment_ports[snake])
            params.update(drivers)
            specs.append(NodeSpec(f"driver_{snake}", "driver", "requbis_ros.driver_node",
                                  snake, "driver_dynamixel.yaml", params))
        if gait:
            specs.append(NodeSpec("gait", "gait", "requbis_ros.gait_node", "", "gaits.yaml",
                                  {"use_sim_time": False, "snakes": real_snakes, **gaits}))
        if mode_manager and len(real_snakes) == len(SNAKES):
            specs.append(NodeSpec("mode_manager", "mode_manager", "requbis_ros.mode_manager",
                                  "", "mode_manager.yaml", {"use_sim_time": False}))
        return specs
    if ports or attachment_ports:
        raise ValueError("serial ports are for the real robot (real=True)")
    sim_params: dict = dict(sim_overrides or {})
    if gui is not None:
        sim_params["gui"] = bool(gui)
    if real_time_factor is not None:
        rtf = float(real_time_factor)
        if not math.isfinite(rtf) or rtf < 0:
            raise ValueError(f"real_time_factor must be >= 0, got {real_time_factor!r}")
        sim_params["real_time_factor"] = rtf
    if lockstep is not None:
        sim_params["lockstep"] = bool(lockstep)
    # the first step waits for these drivers: a run does not depend on when they came up
    sim_params.setdefault("wait_for_drivers", list(snakes))
    # the drivers follow this sim only: a second suite's sim on the domain is not theirs
    # (a letter first: a -p value of digits only would be read as an integer)
    identity = sim_params.setdefault("identity", f"sim-{secrets.token_hex(6)}")
    specs = [NodeSpec("sim", "sim", "requbis_sim.sim_node", "", "sim.yaml", sim_params)]
    for snake in snakes:
        specs.append(NodeSpec(
            f"driver_{snake}", "driver", "requbis_ros.driver_node", snake, "driver.yaml",
            {"snake": snake, "use_sim_time": True, "sim_identity": identity, **drivers},
        ))
    if gait:
        specs.append(NodeSpec("gait", "gait", "requbis_ros.gait_node", "", "gaits.yaml",
                              {"use_sim_time": True, **gaits}))
    if mode_manager:
        specs.append(NodeSpec("mode_manager", "mode_manager", "requbis_ros.mode_manager", "",
                              "mode_manager.yaml", {"use_sim_time": True}))
    return specs


def with_observers(specs: list[NodeSpec], *, record_dir: str | None = None,
                   foxglove_port: int | None = None, record_overrides: dict | None = None,
                   view_overrides: dict | None = None) -> list[NodeSpec]:
    """``specs`` (of :func:`node_specs`) with the nodes that watch the others:
    ``record_dir``: the recorder, first (up before the others, it subscribes to each topic
    within half a second of its first publisher), writing a bag there;
    ``foxglove_port``: the live view on that port, last; ``record_overrides`` and
    ``view_overrides``: more of their parameters. Neither is ``required``: if one exits,
    the robot runs on. ValueError on a bad value."""
    snakes = [s.parameters["snake"] for s in specs if s.executable == "driver"]
    out = list(specs)
    if record_dir is not None:
        if not str(record_dir).strip():
            raise ValueError("empty record directory")
        out.insert(0, NodeSpec("recorder", "recorder", "requbis_ros.recorder_node", "", "",
                               {**(record_overrides or {}), "dir": str(record_dir),
                                "snakes": snakes}, required=False))
    if foxglove_port is not None:
        if isinstance(foxglove_port, bool) or int(foxglove_port) != foxglove_port \
                or not 0 < int(foxglove_port) <= 65535:
            raise ValueError(f"foxglove port must be 1..65535, got {foxglove_port!r}")
        out.append(NodeSpec("live_view", "live_view", "requbis_ros.live_view", "", "",
                            {**(view_overrides or {}), "port": int(foxglove_port),
                             "snakes": snakes}, required=False))
    return out


def parse_ports(items) -> dict[str, str]:
    """``snake:=path`` items (a list, or one comma-separated string) -> {snake: path}."""
    if isinstance(items, str):
        items = [x for x in items.split(",") if x.strip()]
    out: dict[str, str] = {}
    for item in items or ():
        snake, sep, path = str(item).partition(":=")
        snake, path = snake.strip(), path.strip()
        if not sep or not snake or not path:
            raise ValueError(f"expected SNAKE:=PORT (e.g. snake_a:=/dev/ttyUSB0), got {item!r}")
        if snake in out:
            raise ValueError(f"two ports for {snake}")
        out[snake] = path
    return out


def parse_bool(text: str) -> bool:
    t = str(text).strip().lower()
    if t in ("true", "1", "yes", "on"):
        return True
    if t in ("false", "0", "no", "off"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def parse_optional(text: str, kind):
    """'' (or 'none') -> None, else kind(text)."""
    t = str(text).strip()
    return None if t.lower() in ("", "none") else kind(t)


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def parse_assignment(text: str) -> tuple[str, object]:
    """``name:=value`` with the value read as YAML (as ``-p`` does): ('name', value)."""
    import yaml

    name, sep, value = str(text).partition(":=")
    if not sep or not name.strip():
        raise ValueError(f"expected NAME:=VALUE, got {text!r}")
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise ValueError(f"{name.strip()}: not a YAML value: {value!r} ({e})") from None
    if parsed is None or isinstance(parsed, dict):  # no ROS parameter holds either
        raise ValueError(f"{name.strip()}: no value a parameter can take: {value!r} (a "
                         "string, number, bool or list)")
    if "'" in value or '"' in value:  # quoted: a string as given
        return name.strip(), parsed
    if isinstance(parsed, list):
        return name.strip(), [_float_text(v) for v in parsed]
    return name.strip(), _float_text(parsed)


def _float_text(value):
    """A string that ROS reads as a double (``5e-2``: YAML 1.1 wants ``5.0e-2``) as that
    float; any other value as it is."""
    if isinstance(value, str):
        try:
            return float(value) if _FLOAT.fullmatch(value) else value
        except ValueError:
            return value
    return value


def ros_arg_value(value) -> str:
    """A parameter value as the YAML text of a ``-p name:=value`` argument."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(ros_arg_value(v) for v in value) + "]"
    return str(value)
