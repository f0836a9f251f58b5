"""
The serial bridge node's parameters, with descriptors, and their cross-parameter rules.

``SPECS`` is the table the node declares and docs/parameters.md is generated from.
"""

from typing import Any, Dict, Optional

from t3mpc_ros import link as protocol
from t3mpc_ros.core.delay import MAX_DELAY
from t3mpc_ros.link import wire
from t3mpc_ros.link.counters import COUNTER_RESERVE
from t3mpc_ros.nodes.params import ParamSpec


def _port_reason(value: str) -> Optional[str]:
    if not value.strip():
        return 'port must name a device (/dev/ttyUSB0) or a pyserial URL (socket://h:p)'
    return None


SPECS = [
    ParamSpec('port', '/dev/ttyUSB0', 'serial device or pyserial URL (serial_for_url: a '
              'path, a pty, loop://, socket://host:port)', validator=_port_reason,
              constraint='non-empty', read_only=True),
    ParamSpec('baud', protocol.BAUD, 'baud rate of the serial leg (8N1); the protocol is '
              'sized for 9600', range=(1200, 4000000), unit='baud', read_only=True),
    ParamSpec('command_input', 'cmd_vel', 'cmd_vel (Twist[Stamped]: v, omega) or control '
              '(Vector3Stamped chained u1, u2, converted at the telemetry heading)',
              choices=('cmd_vel', 'control'), read_only=True),
    ParamSpec('cmd_vel_stamped', True, 'cmd_vel is TwistStamped (Jazzy ros2_control '
              'default) rather than Twist', read_only=True),
    ParamSpec('command_timeout', 0.1, 'a command older than this is stale: STOP frames are '
              'sent instead', range=(0.001, 10.0), unit='s'),
    ParamSpec('authenticate', True, 'authenticate commands (HMAC); false only for bench '
              'work, and then key_file and key_env must be empty', read_only=True),
    ParamSpec('key_file', '', 'file holding the link key (32-128 hex digits, mode 600); the key '
              'is never a parameter itself', read_only=True),
    ParamSpec('key_env', '', 'environment variable holding the link key in hex',
              read_only=True),
    ParamSpec('robot_id', 0, 'id of the robot this bridge talks to (bound into every MAC; 0 '
              'for a lone robot, 1..N in a fleet)', range=(0, wire.ROBOT_ID_MAX),
              read_only=True),
    ParamSpec('key_is_master', False, 'the key is a fleet master key: the bridge derives '
              'the robot key HMAC-SHA256(master, "I" || robot_id) (the robot holds only that)',
              read_only=True),
    ParamSpec('counter_file', '', 'file persisting the command counter high-water mark '
              'across restarts; required with authentication (a counter is never reused '
              'for a key)', read_only=True),
    ParamSpec('counter_reserve', COUNTER_RESERVE, 'counters reserved per write of '
              'counter_file (3000: one write a minute at 50 Hz; a crash skips at most this '
              'many)', range=(1, 1000000), read_only=True),
    ParamSpec('counter_file_init', False, 'create a missing counter_file at 0 (only for '
              'the first use of a key; otherwise a missing file is an error)',
              read_only=True),
    ParamSpec('pose_v_max', 2.54, 'plausibility: a pose further from the last accepted one '
              'than this speed allows is not published (default: twice the telemetry limit, '
              'room for the unknown drift F + d on top of the commanded speed)',
              range=(0.01, 100.0), unit='m/s', read_only=True),
    ParamSpec('pose_omega_max', 6.35, 'plausibility: the same for the heading',
              range=(0.01, 100.0), unit='rad/s', read_only=True),
    ParamSpec('telemetry_auth_timeout', 0.5, 'the link WARNs when no telemetry block has '
              'verified for this long (spoofing, or heavy loss)', range=(0.2, 60.0),
              unit='s'),
    ParamSpec('status_page_timeout', 4.0, "the link WARNs when one of the robot's STATUS "
              'pages (1-4, each every 1.6 s) has not verified for this long (a jammed SEAL '
              'hides its counters)', range=(2.0, 600.0), unit='s'),
    ParamSpec('stop_frames', 3, 'STOP frames sent on shutdown', range=(1, 50)),
    ParamSpec('zero_frames_after_connect', 5, 'STOP frames sent after each (re)connection '
              'before any command', range=(1, 500)),
    ParamSpec('reconnect_min', 0.1, 'first reconnection delay after a port error (doubles '
              'per failure)', range=(0.01, 60.0), unit='s'),
    ParamSpec('reconnect_max', 2.0, 'longest reconnection delay', range=(0.01, 600.0),
              unit='s'),
    ParamSpec('telemetry_timeout', 0.2, 'telemetry older than this makes the link WARN',
              range=(0.001, 10.0), unit='s'),
    ParamSpec('robot_rejection_hold', 5.0, 'after the robot reports rejected commands (MAC '
              'failures, replays, commands without MAC: a possible forgery or replay '
              'attack) in a STATUS page, the link stays WARN this long', range=(0.5, 3600.0),
              unit='s'),
    ParamSpec('poll_period', 0.005, 'period of the non-blocking read of the port',
              range=(0.001, 0.02), unit='s', read_only=True),
    ParamSpec('delay_pose_lead', 0, 'for the delay measurement (core.delay, issue 23): 0 when '
              'the telemetry of tick n carries the pose measured at the tick (the t3robot '
              'firmware), 1 when it carries the pose after the step of the tick '
              '(robot_emulator; bringup --plant radio sets it)', range=(0, 1),
              read_only=True),
    ParamSpec('state_stamp', 'tick', "stamp of state and odom: tick (the pose's time on the "
              "robot's clock, tick + delay_pose_lead, placed on ours by the earliest reads; "
              'nodes.serial_bridge_commands) or arrival (when the frame was read)',
              choices=('tick', 'arrival'), read_only=True),
    ParamSpec('fill_state_gaps', True, "send the controller's next move (cmd_vel_next) at a "
              'cycle with no command newer than the last one sent: the sample of a SEAL '
              'frame has no state, so nothing answers it (stamped cmd_vel only)',
              read_only=True),
    ParamSpec('delay_target', 0, 'hold each command until the cycle whose frame acts this '
              'many samples after the state it answers (the delay the controller compensates; '
              'its next move one sample later), so that every command has one delay; -1 = '
              'auto (the 90th percentile of the delays the commands would have had without '
              'holding, published as delay_auto); 0 = send the newest command at each cycle',
              range=(-1, MAX_DELAY), read_only=True),
    ParamSpec('theta_limit_deg', 89.0, 'a telemetry heading beyond this is not published as '
              'state (the chained map z2 = tan(theta) needs |theta| < 90 deg)',
              range=(1.0, 89.9), unit='deg'),
    ParamSpec('frame_id', 'odom', 'frame of odom', read_only=True),
    ParamSpec('child_frame_id', 'base_link', 'child frame of odom', read_only=True),
]


def cross_check(values: Dict[str, Any]) -> Optional[str]:
    """Cross-parameter rules: the backoff range, and the key source vs authenticate."""
    if values['reconnect_min'] > values['reconnect_max']:
        return 'reconnect_min = {} must be <= reconnect_max = {}'.format(
            values['reconnect_min'], values['reconnect_max'])
    sources = [name for name in ('key_file', 'key_env') if values[name]]
    if values['authenticate'] and len(sources) != 1:
        return ('authenticate is true: set exactly one of key_file or key_env (got {}); '
                'authenticate: false disables authentication explicitly'.format(
                    ' and '.join(sources) or 'neither'))
    if values['authenticate'] and not values['counter_file']:
        return ('authenticate is true: counter_file must name the file that persists the '
                'command counter (with counter_file_init: true the first time)')
    if not values['authenticate'] and sources:
        return 'authenticate is false: {} must be empty'.format(' and '.join(sources))
    if not values['authenticate'] and values['key_is_master']:
        return 'authenticate is false: key_is_master must be false (there is no key)'
    return None
