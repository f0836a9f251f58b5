"""
Test-wide set-up: DDS on loopback only, one ROS_DOMAIN_ID per test run, no display.

This runs before any test module imports rclpy, so every DDS participant a test starts
(in-process or in a child process, which inherits the environment) uses the package's
Fast DDS profile: UDPv4 on 127.0.0.1 plus shared memory, nothing on other interfaces.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'tools'))
import fastdds_shm  # noqa: E402, I100 (tools/ is not a package)
import ros_domain  # noqa: E402, I100

os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(ROOT / 'config' / 'fastdds_loopback.xml')
os.environ['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
# Not LOCALHOST: with it, rmw_fastrtps (Jazzy) adds a 0.0.0.0 discovery locator after
# loading the profile, which binds sockets on every interface (measured with /proc).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
# A domain of its own per test run, locked for the run's lifetime (tools/ros_domain.py), so
# that concurrent runs on this machine never see each other.
DOMAIN_ID, _DOMAIN_LOCK = ros_domain.acquire()
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
# Before any participant of this run exists: the shared-memory segments that earlier runs'
# killed processes left behind (tools/fastdds_shm.py).
fastdds_shm.remove_stale()
os.environ['MPLBACKEND'] = 'Agg'
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory):
    """
    Run `colcon build` (colcon from PyPI) on a copy of the package once per test run.

    :returns: the install prefix ``install/t3mpc_ros`` (used by test_packaging and the
        ``ros2 run``-style lookup in test_nodes).
    """
    work = tmp_path_factory.mktemp('colcon')
    src = work / 'src' / 't3mpc_ros'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'out', '__pycache__', '.pytest_cache'))
    colcon = Path(sys.executable).parent / 'colcon'
    env = dict(os.environ, COLCON_HOME=str(work / '.colcon'))
    result = subprocess.run(
        [str(colcon), 'build', '--base-paths', 'src', '--event-handlers', 'console_direct+'],
        cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return work / 'install' / 't3mpc_ros'
