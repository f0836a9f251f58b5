"""
The laptop <-> robot radio link, protocol version 3 (docs/protocol.md), without ROS.

Modules, from the wire inwards: :mod:`~t3mpc_ros.link.wire` (constants, layouts, errors),
:mod:`~t3mpc_ros.link.framing` (CRC, COBS, the frame reader, sequences),
:mod:`~t3mpc_ros.link.codec` (frame builders and parsed frames),
:mod:`~t3mpc_ros.link.auth` (MAC inputs, keys, epochs, ChaCha20),
:mod:`~t3mpc_ros.link.robot` (the robot's end), :mod:`~t3mpc_ros.link.bridge` (the
laptop's end), :mod:`~t3mpc_ros.link.counters` (the robot's counters on the laptop, the
persisted command counter), :mod:`~t3mpc_ros.link.budget` (the 9600-baud load budget),
:mod:`~t3mpc_ros.link.settings`, :mod:`~t3mpc_ros.link.ports` (serial ports, a pty pair).

This package exports what a user of the link needs: the two ends, their settings and
results, the keys.  Frame-level functions are in their modules (the protocol's tests and
the C differential tests take them all from :mod:`t3mpc_ros.link.reference`).
"""

from t3mpc_ros.link.auth import (derive_epoch, load_key, robot_key)
from t3mpc_ros.link.bridge import (BridgeLink, PoseLimits, StatusPage)
from t3mpc_ros.link.budget import LoadMeter
from t3mpc_ros.link.codec import TelemetryFrame
from t3mpc_ros.link.counters import (CounterStore, RobotCounters)
from t3mpc_ros.link.robot import (Command, RobotLink)
from t3mpc_ros.link.settings import LinkSettings
from t3mpc_ros.link.wire import (BAUD, CommandKind, FrameType, ProtocolError, RATE_HZ)

__all__ = [
    'BAUD', 'BridgeLink', 'Command', 'CommandKind', 'CounterStore', 'derive_epoch',
    'FrameType', 'LinkSettings', 'load_key', 'LoadMeter', 'PoseLimits', 'ProtocolError',
    'RATE_HZ', 'robot_key', 'RobotCounters', 'RobotLink', 'StatusPage', 'TelemetryFrame',
]
