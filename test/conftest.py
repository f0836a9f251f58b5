"""
Test-wide set-up: DDS on loopback only, one ROS_DOMAIN_ID per test run, no display.

This runs before any test module imports rclpy, so every DDS participant a test starts
(in-process or in a child process, which inherits the environment) uses the package's
Fast DDS profile: UDPv4 on 127.0.0.1 plus shared memory, nothing on other interfaces.
"""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(ROOT / 'config' / 'fastdds_loopback.xml')
os.environ['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
# Not LOCALHOST: with it, rmw_fastrtps (Jazzy) adds a 0.0.0.0 discovery locator after
# loading the profile, which binds sockets on every interface (measured with /proc).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
# Distinct per test run (pid based), within the range Fast DDS accepts (0..232).
os.environ['ROS_DOMAIN_ID'] = str(101 + os.getpid() % 100)
os.environ['MPLBACKEND'] = 'Agg'
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
