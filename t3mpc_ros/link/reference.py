"""
The whole reference implementation of the link in one namespace, for tests.

docs/protocol.md calls ``t3mpc_ros.link`` the reference of the C library; the protocol's
own tests and the C differential tests (test/test_firmware.py) compare against every layer
of it, so they take it from here (``from t3mpc_ros.link import reference as p``).  Code
imports from the package or from the modules.
"""

from t3mpc_ros.link.auth import (chacha20_block, chacha20_xor, command_mac_input, derive_epoch,
                                 LinkKeys, load_key, mac4, parse_key, robot_key, seal_mac_input,
                                 telemetry_cipher)
from t3mpc_ros.link.bridge import (BRIDGE_COUNTERS, BridgeLink, PoseLimits, RobotEvent,
                                   ROLLBACK_MARGIN, ROLLBACK_SEARCH, StatusPage)
from t3mpc_ros.link.budget import (LoadMeter, mean_command_bytes, robot_stream_bytes_per_cycle,
                                   wire_length)
from t3mpc_ros.link.codec import (announce_payload, command_frame, CommandWire, FrameReader,
                                  parse_payload, seal_frame, seal_page, SealWire, status_payload,
                                  telemetry_body, telemetry_frame, TelemetryFrame, WireFrame)
from t3mpc_ros.link.counters import (COUNTER_RESERVE, CounterStore, RobotCounters)
from t3mpc_ros.link.framing import (cobs_decode, cobs_encode, crc16, Deframer, SeqTracker)
from t3mpc_ros.link.robot import (Command, ROBOT_COUNTERS, RobotLink)
from t3mpc_ros.link.settings import LinkSettings
from t3mpc_ros.link.wire import (BAUD, BLOCK_FRAMES, BUDGET_BYTES_PER_CYCLE, BUDGET_LIMIT,
                                 CMD_OMEGA_SCALE, CMD_V_SCALE, CommandKind, COUNTER_MAX,
                                 COUNTER_WINDOW, CRC_LEN, FLAG_AUTH, FLAG_FAILSAFE, FLAG_HELLO,
                                 FLAG_SATURATED, FLAG_STOP, FLAG_SYNC, FrameType, INT16_LIMIT,
                                 INT8_LIMIT, KEY_MAX_LEN, KEY_MIN_LEN, lround, MAC_LEN,
                                 MAX_ENCODED_LEN, MAX_FRAME_LEN, ProtocolError, RADIO_PAYLOAD_MAX,
                                 RATE_HZ, ROBOT_ID_MAX, STATUS_FIELDS, STATUS_PAGES, SYNC_EVERY,
                                 TICK_LIMIT, TLM_OMEGA_SCALE, TLM_POS_SCALE, TLM_THETA_SCALE,
                                 TLM_V_SCALE, to_fixed, VERSION)

__all__ = [
    'announce_payload', 'BAUD', 'BLOCK_FRAMES', 'BRIDGE_COUNTERS', 'BridgeLink',
    'BUDGET_BYTES_PER_CYCLE', 'BUDGET_LIMIT', 'chacha20_block', 'chacha20_xor', 'CMD_OMEGA_SCALE',
    'CMD_V_SCALE', 'cobs_decode', 'cobs_encode', 'Command', 'command_frame', 'command_mac_input',
    'CommandKind', 'CommandWire', 'COUNTER_MAX', 'COUNTER_RESERVE', 'COUNTER_WINDOW',
    'CounterStore', 'crc16', 'CRC_LEN', 'Deframer', 'derive_epoch', 'FLAG_AUTH', 'FLAG_FAILSAFE',
    'FLAG_HELLO', 'FLAG_SATURATED', 'FLAG_STOP', 'FLAG_SYNC', 'FrameReader', 'FrameType',
    'INT16_LIMIT', 'INT8_LIMIT', 'KEY_MAX_LEN', 'KEY_MIN_LEN', 'LinkKeys', 'LinkSettings',
    'load_key', 'LoadMeter', 'lround', 'mac4', 'MAC_LEN', 'MAX_ENCODED_LEN', 'MAX_FRAME_LEN',
    'mean_command_bytes', 'parse_key', 'parse_payload', 'PoseLimits', 'ProtocolError',
    'RADIO_PAYLOAD_MAX', 'RATE_HZ', 'ROBOT_COUNTERS', 'ROBOT_ID_MAX', 'robot_key',
    'robot_stream_bytes_per_cycle', 'RobotCounters', 'RobotEvent', 'RobotLink', 'ROLLBACK_MARGIN',
    'ROLLBACK_SEARCH', 'seal_frame', 'seal_mac_input', 'seal_page', 'SealWire', 'SeqTracker',
    'STATUS_FIELDS', 'STATUS_PAGES', 'status_payload', 'StatusPage', 'SYNC_EVERY',
    'telemetry_body', 'telemetry_cipher', 'telemetry_frame', 'TelemetryFrame', 'TICK_LIMIT',
    'TLM_OMEGA_SCALE', 'TLM_POS_SCALE', 'TLM_THETA_SCALE', 'TLM_V_SCALE', 'to_fixed', 'VERSION',
    'wire_length', 'WireFrame',
]
