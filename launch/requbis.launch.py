"""Launch the ReQuBiS suite: the simulation (default) or the real robot (real:=true).

    ros2 launch requbis_ros requbis.launch.py [gui:=true] [real_time_factor:=1.0]
        [lockstep:=false] [gait:=false]
    ros2 launch requbis_ros requbis.launch.py real:=true port_snake_a:=/dev/ttyUSB0
        [port_snake_b:=/dev/ttyUSB1] [attachment_port_snake_a:=/dev/ttyACM0]
        [latency_timer:=1.0] [gait:=false]
    ... [record:=true [record_dir:=DIR]] [foxglove:=true [foxglove_port:=8765]]

The node list is requbis_ros.nodes.node_specs, shared with ``requbis_ros.bringup`` (the
launcher for machines without ``ros2 launch``), so both start the same processes with the
same namespaces and parameters: each gets share/requbis_ros/config/<file>.yaml when it
exists, then the overrides. Simulation: sim, a sim driver per snake, gait and the mode
manager, on sim time; empty real_time_factor / lockstep keep the values of the yaml
files. Real robot: no sim, a dynamixel driver (config/driver_dynamixel.yaml) for each
snake with a non-empty port_<snake>, gait for those snakes and the mode manager when both
have one, use_sim_time false; empty latency_timer keeps the yaml's. record:=true adds the
recorder (a bag of every topic but the hidden ones in record_dir, default
output/bags/requbis_<date>-<time>), foxglove:=true the live view. If any node but those
two exits, the launch shuts down, as bringup does.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from requbis_ros.nodes import (
    PACKAGE,
    SNAKES,
    node_specs,
    parse_bool,
    parse_optional,
    with_observers,
)


def _nodes(context, *args, **kwargs):
    def arg(name):
        return LaunchConfiguration(name).perform(context)

    if parse_bool(arg("real")):
        latency = parse_optional(arg("latency_timer"), float)
        specs = node_specs(
            real=True,
            gui=parse_bool(arg("gui")) or None,  # refused by node_specs when true
            real_time_factor=parse_optional(arg("real_time_factor"), float),
            lockstep=parse_optional(arg("lockstep"), parse_bool),
            gait=parse_bool(arg("gait")),
            ports={s: arg(f"port_{s}") for s in SNAKES if arg(f"port_{s}").strip()},
            attachment_ports={s: arg(f"attachment_port_{s}") for s in SNAKES
                              if arg(f"attachment_port_{s}").strip()},
            driver_overrides={} if latency is None else {"latency_timer": latency},
        )
    else:
        specs = node_specs(
            gui=parse_bool(arg("gui")),
            real_time_factor=parse_optional(arg("real_time_factor"), float),
            lockstep=parse_optional(arg("lockstep"), parse_bool),
            gait=parse_bool(arg("gait")),
            ports={s: arg(f"port_{s}") for s in SNAKES if arg(f"port_{s}").strip()},
        )
    record_dir = None
    if parse_bool(arg("record")):
        import time

        record_dir = os.path.abspath(arg("record_dir").strip() or os.path.join(
            "output", "bags", time.strftime("requbis_%Y_%m_%d-%H_%M_%S")))
    specs = with_observers(specs, record_dir=record_dir,
                           foxglove_port=int(arg("foxglove_port"))
                           if parse_bool(arg("foxglove")) else None)
    config = os.path.join(get_package_share_directory(PACKAGE), "config")
    actions = []
    for spec in specs:
        parameters = []
        path = os.path.join(config, spec.params_file) if spec.params_file else ""
        if path and os.path.isfile(path):
            parameters.append(path)
        if spec.parameters:
            parameters.append(dict(spec.parameters))
        actions.append(Node(
            package=PACKAGE,
            executable=spec.executable,
            namespace=spec.namespace or None,
            parameters=parameters,
            output="screen",
            on_exit=Shutdown(reason=f"{spec.label} exited") if spec.required else None,
        ))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("gui", default_value="false",
                              description="PyBullet GUI (needs a display)"),
        DeclareLaunchArgument("real_time_factor", default_value="",
                              description="sim pacing: 1 real time, 0 as fast as possible; "
                                          "empty: config/sim.yaml"),
        DeclareLaunchArgument("lockstep", default_value="",
                              description="the sim waits for the drivers each control period "
                                          "(false: its own clock); empty: config/sim.yaml"),
        DeclareLaunchArgument("gait", default_value="true",
                              description="start the gait node"),
        DeclareLaunchArgument("real", default_value="false",
                              description="the real robot: dynamixel drivers, no sim"),
        *[DeclareLaunchArgument(f"port_{s}", default_value="",
                                description=f"real: serial port of {s}'s bus adapter "
                                            "(empty: no driver for it)") for s in SNAKES],
        *[DeclareLaunchArgument(f"attachment_port_{s}", default_value="",
                                description=f"real: {s}'s attachment board (empty: none)")
          for s in SNAKES],
        DeclareLaunchArgument("latency_timer", default_value="",
                              description="real: ms USB latency the driver's timeouts assume "
                                          "(1.0 with the FTDI udev rule); empty: the yaml"),
        DeclareLaunchArgument("record", default_value="false",
                              description="also record every topic (not the hidden ones) "
                                          "into a bag (recorder)"),
        DeclareLaunchArgument("record_dir", default_value="",
                              description="the bag directory; empty: "
                                          "output/bags/requbis_<date>-<time>"),
        DeclareLaunchArgument("foxglove", default_value="false",
                              description="also serve the live view for the Foxglove app"),
        DeclareLaunchArgument("foxglove_port", default_value="8765",
                              description="the live view's WebSocket port"),
        OpaqueFunction(function=_nodes),
    ])
