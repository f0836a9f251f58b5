"""
The robot's end of the radio link, emulated: settings and faults, the robot, its thread.

The executable is :mod:`t3mpc_ros.cli.robot_emulator`.
"""

from t3mpc_ros.emulator.robot import EmulatorThread, RobotEmulator
from t3mpc_ros.emulator.settings import (EmulatorSettings, EmulatorStats, FaultCounts,
                                         FaultInjector)

__all__ = ['EmulatorSettings', 'EmulatorStats', 'EmulatorThread', 'FaultCounts',
           'FaultInjector', 'RobotEmulator']
