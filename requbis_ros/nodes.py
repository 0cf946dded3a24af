"""The node processes of the simulated suite, one list for bringup and the launch file.

No ROS import: ``requbis_ros.bringup`` (pip-only machines) and ``launch/requbis.launch.py``
(``ros2 launch``) both build their processes from :func:`node_specs`, so the two cannot
start different sets of nodes, namespaces or parameters.
"""

from __future__ import annotations

import math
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


def node_specs(*, gui: bool | None = None, real_time_factor: float | None = None,
               shm_key: int | None = None, gait: bool = True, mode_manager: bool = True,
               snakes: tuple[str, ...] = SNAKES,
               sim_overrides: dict | None = None) -> list[NodeSpec]:
    """sim, a driver per snake, the gait node and the mode manager; None leaves a parameter
    to its file.

    ``sim_overrides``: more sim parameters (name to value), e.g. friction or recording.
    """
    sim_params: dict = dict(sim_overrides or {})
    if gui is not None:
        sim_params["gui"] = bool(gui)
    if real_time_factor is not None:
        rtf = float(real_time_factor)
        if not math.isfinite(rtf) or rtf < 0:
            raise ValueError(f"real_time_factor must be >= 0, got {real_time_factor!r}")
        sim_params["real_time_factor"] = rtf
    shm: dict = {}
    if shm_key is not None:
        shm["shm_key"] = int(shm_key)
    sim_params.update(shm)
    specs = [NodeSpec("sim", "sim", "requbis_sim.sim_node", "", "sim.yaml", sim_params)]
    for snake in snakes:
        specs.append(NodeSpec(
            f"driver_{snake}", "driver", "requbis_ros.driver_node", snake, "driver.yaml",
            {"snake": snake, "use_sim_time": True, **shm},
        ))
    if gait:
        specs.append(NodeSpec("gait", "gait", "requbis_ros.gait_node", "", "gaits.yaml",
                              {"use_sim_time": True}))
    if mode_manager:
        specs.append(NodeSpec("mode_manager", "mode_manager", "requbis_ros.mode_manager", "",
                              "mode_manager.yaml", {"use_sim_time": True}))
    return specs


def as_number(name: str, value):
    """A float parameter (or list of floats) given as int or float; ValueError otherwise."""
    try:
        if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
            return [float(v) for v in value]
        if isinstance(value, bool):
            raise TypeError
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name} must be a number (or a list of numbers), "
                         f"got {value!r}") from None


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


def parse_assignment(text: str) -> tuple[str, object]:
    """``name:=value`` with the value read as YAML (as ``-p`` does): ('name', value)."""
    import yaml

    name, sep, value = str(text).partition(":=")
    if not sep or not name.strip():
        raise ValueError(f"expected NAME:=VALUE, got {text!r}")
    return name.strip(), yaml.safe_load(value)


def ros_arg_value(value) -> str:
    """A parameter value as the YAML text of a ``-p name:=value`` argument."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(ros_arg_value(v) for v in value) + "]"
    return str(value)
