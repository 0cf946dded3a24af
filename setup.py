from glob import glob

from setuptools import setup

package_name = 'requbis_ros'


def share(subdir=''):
    return f'share/{package_name}/{subdir}'.rstrip('/')


setup(
    name=package_name,
    version='0.1.0',
    packages=[
        'requbis_ros',
        'requbis_ros.core',
        'requbis_ros.backends',
        'requbis_sim',
    ],
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{package_name}']),
        (share(), ['package.xml']),
        (share('config'), sorted(glob('config/*.yaml')) + sorted(glob('config/*.json'))),
        (share('config/keyframes'), sorted(glob('config/keyframes/*.yaml'))),
        (share('urdf'), sorted(glob('urdf/*.urdf'))),
        (share('launch'), sorted(glob('launch/*.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ReQuBiS maintainers',
    maintainer_email='requbis@example.com',
    description='ROS 2 nodes of the ReQuBiS reconfigurable snake robot.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim = requbis_sim.sim_node:main',
            'driver = requbis_ros.driver_node:main',
            'gait = requbis_ros.gait_node:main',
            'mode_manager = requbis_ros.mode_manager:main',
            'bringup = requbis_ros.bringup:main',
            'recorder = requbis_ros.recorder_node:main',
            'live_view = requbis_ros.live_view:main',
            'virtual_bus = requbis_sim.virtual_bus:main',
            'attachment_board = requbis_sim.attachment_board:main',
        ],
    },
)
