"""Smoke test of the build environment (temporary; replace once real tests exist).

Checks that ROS 2 (rclpy, the RMW), the generated requbis_msgs interfaces and the
third-party modules import, and that colcon installed the console scripts where
`ros2 run` looks for them. Run through `make test` (env.sh sourced).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ('sim', 'driver', 'gait', 'bringup')


def test_rclpy_node_roundtrip():
    import rclpy
    from rclpy.node import Node

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = Node('requbis_env_smoke', context=context)
        assert node.get_name() == 'requbis_env_smoke'
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_child_process_imports_rclpy():
    # The wheels need LD_LIBRARY_PATH; a child must inherit a consistent environment.
    code = 'import rclpy, requbis_msgs.srv, requbis_msgs.msg; print("ok")'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == 'ok'


@pytest.mark.parametrize('srv, request_fields, response_fields', [
    ('SetGait', {'snake': 'string', 'gait': 'string', 'speed': 'double',
                 'start': 'builtin_interfaces/Time'},
     {'success': 'boolean', 'message': 'string', 'stops_in': 'double'}),
    ('SetMode', {'mode': 'string', 'snakes': 'sequence<string>'},
     {'accepted': 'boolean', 'message': 'string'}),
    ('SetAttachment', {'engage': 'boolean'},
     {'success': 'boolean', 'message': 'string'}),
])
def test_requbis_srv_fields(srv, request_fields, response_fields):
    import requbis_msgs.srv

    srv_type = getattr(requbis_msgs.srv, srv)
    assert srv_type.Request.get_fields_and_field_types() == request_fields
    assert srv_type.Response.get_fields_and_field_types() == response_fields


def test_mode_state_fields():
    from requbis_msgs.msg import ModeState

    assert ModeState.get_fields_and_field_types() == {
        'header': 'std_msgs/Header',
        'snakes': 'sequence<string>',
        'modes': 'sequence<string>',
        'attached': 'boolean',
        'transition': 'string',
        'last_result': 'string',
    }
    msg = ModeState(snakes=['a', 'b'], modes=['snake', 'snake'], attached=False)
    assert list(msg.modes) == ['snake', 'snake']


def test_third_party_modules_import():
    import dynamixel_sdk
    import pybullet

    assert hasattr(pybullet, 'connect')
    assert hasattr(dynamixel_sdk, 'PortHandler')


def test_ament_index_finds_packages():
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    share = Path(get_package_share_directory('requbis_ros'))
    assert (share / 'package.xml').is_file()
    assert Path(get_package_prefix('requbis_msgs')).is_dir()


@pytest.mark.parametrize('script', SCRIPTS)
def test_console_script_installed(script):
    path = REPO / 'install' / 'requbis_ros' / 'lib' / 'requbis_ros' / script
    assert path.is_file(), f'{path} missing: run make setup'
    assert os.access(path, os.X_OK)
