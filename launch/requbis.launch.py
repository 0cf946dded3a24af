"""Launch the simulated ReQuBiS suite: sim, a driver per snake, the gait node and the mode
manager.

    ros2 launch requbis_ros requbis.launch.py [gui:=true] [real_time_factor:=1.0]
        [shm_key:=12347] [gait:=false]

The node list is requbis_ros.nodes.node_specs, shared with ``requbis_ros.bringup`` (the
launcher for machines without ``ros2 launch``), so both start the same processes with the
same namespaces and parameters: each gets share/requbis_ros/config/<node>.yaml when it
exists, then the overrides (use_sim_time for the drivers and the gait node). Empty
real_time_factor / shm_key keep the values of the yaml files. If any node exits, the
launch shuts down, as bringup does.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from requbis_ros.nodes import PACKAGE, node_specs, parse_bool, parse_optional


def _nodes(context, *args, **kwargs):
    def arg(name):
        return LaunchConfiguration(name).perform(context)

    specs = node_specs(
        gui=parse_bool(arg("gui")),
        real_time_factor=parse_optional(arg("real_time_factor"), float),
        shm_key=parse_optional(arg("shm_key"), int),
        gait=parse_bool(arg("gait")),
    )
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
            on_exit=Shutdown(reason=f"{spec.label} exited"),
        ))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("gui", default_value="false",
                              description="PyBullet GUI (needs a display)"),
        DeclareLaunchArgument("real_time_factor", default_value="",
                              description="sim pacing: 1 real time, 0 as fast as possible; "
                                          "empty: config/sim.yaml"),
        DeclareLaunchArgument("shm_key", default_value="",
                              description="PyBullet shared-memory key of sim and drivers; "
                                          "empty: the yaml files"),
        DeclareLaunchArgument("gait", default_value="true",
                              description="start the gait node"),
        OpaqueFunction(function=_nodes),
    ])
