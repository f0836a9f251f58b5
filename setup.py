"""Packaging for t3mpc_ros (ament_python)."""

from glob import glob
import os

from setuptools import find_packages, setup

package_name = 't3mpc_ros'
version = '0.1.0'  # keep equal to package.xml and t3mpc_ros/__init__.py (a test checks)

# name -> module:function; installed to lib/t3mpc_ros/ (setup.cfg), where `ros2 run` looks.
executables = {
    'simulate': 't3mpc_ros.cli.simulate:main',
    'bringup': 't3mpc_ros.bringup:main',
    'reference': 't3mpc_ros.nodes.reference:main',
    'estimator': 't3mpc_ros.nodes.estimator:main',
    'controller': 't3mpc_ros.nodes.controller:main',
    'plant': 't3mpc_ros.nodes.plant:main',
    'recorder': 't3mpc_ros.nodes.recorder:main',
    'report': 't3mpc_ros.report:main',
    'serial_bridge': 't3mpc_ros.nodes.serial_bridge:main',
    'robot_emulator': 't3mpc_ros.cli.robot_emulator:main',
    'benchmark': 't3mpc_ros.benchmark:main',
    'compare': 't3mpc_ros.cli.compare:main',
    'patrol_security': 't3mpc_ros.cli.patrol_security:main',
}

setup(
    name=package_name,
    version=version,
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'),
         glob('config/*.yaml') + glob('config/*.xml')),
        (os.path.join('share', package_name, 'config', 'scenarios'),
         glob('config/scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='t3mpc_ros developers',
    maintainer_email='t3mpc@example.com',
    description='Constrained MPC with an online type-3 fuzzy model for chained-form robots.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': ['{} = {}'.format(k, v) for k, v in executables.items()],
    },
)
