r"""
``serial_bridge``: the laptop end of the NRF24L01 radio link (9600 baud serial).

It takes the controller's command, sends it to the robot as authenticated COMMAND frames at
a fixed 50 Hz, and turns the robot's TELEMETRY frames back into the topics the simulated
plant publishes, so the rest of the graph cannot tell a radio robot from a simulated one.
The wire format is docs/protocol.md (``t3mpc_ros.core.protocol``).

Topics (relative, as the plant's):

* subscribes ``cmd_vel`` (geometry_msgs/TwistStamped, or Twist with ``cmd_vel_stamped:
  false``; linear.x = v [m/s], angular.z = omega [rad/s]) with ``command_input: cmd_vel``
  (the default), or ``control`` (geometry_msgs/Vector3Stamped, chained u1, u2) with
  ``command_input: control``, converted to (v, omega) at the newest telemetry heading:
  v = u1 / cos(theta), omega = u2 cos^2(theta);
* publishes ``state`` (geometry_msgs/Vector3Stamped, frame ``chained``: z = (x, tan theta,
  y) of the telemetry pose, core.plants.unicycle_to_chained) and ``odom``
  (nav_msgs/Odometry, ``odom`` -> ``base_link``: pose and the measured v, omega, with the
  quantisation variances of the wire format), one of each per accepted telemetry frame,
  stamped with the arrival time (the robot sends no clock).  A pose the robot flagged
  SATURATED is not published; a heading beyond ``theta_limit_deg`` gives odom but no state
  (the chained map needs |theta| < 90 deg).
* ``/diagnostics`` at 1 Hz and at every (dis)connection: status ``<node>: link`` with the
  link statistics (frames and bytes each way, bytes/s against the 960 bytes/s budget, CRC
  failures, sequence gaps, age of the last valid telemetry, reconnections) from both ends:

  - laptop side, what the bridge's own decoder saw of the robot's stream (telemetry and
    STATUS frames, which carry no MAC, so there is no laptop-side MAC counter):
    ``crc_errors``, ``malformed``, ``overruns``, ``replays`` (duplicate or old robot
    frames), ``sequence_gaps``, ``frames_lost``, ``resyncs``, ``frames_ok``, and
    ``auth_mismatch`` (commands arriving on the telemetry input, e.g. an echoing
    ``loop://``);
  - robot side, the counters the robot reports in its STATUS frames (once a second, in
    place of a telemetry frame; commands are verified there, so a forgery or replay attack
    is only visible there): ``robot_commands_accepted``, ``robot_crc_errors``,
    ``robot_mac_errors``, ``robot_replays``, ``robot_auth_mismatch`` (commands without
    MAC), ``robot_sequence_gaps``, ``robot_watchdog_stops``: the robot's totals, extended
    past their 16/8-bit wire widths (core.protocol.RobotCounters; -1 before the first
    STATUS frame), ``robot_counter_restarts`` (robot reboots seen as counters going back),
    ``robot_status_age_s`` and ``robot_rejections_recent`` (MAC + replay + no-MAC
    rejections reported within ``robot_rejection_hold``).  While that is non-zero the
    level is WARN and the message says the robot rejected commands: a possible forgery or
    replay attack (or a wrong key, or the burst a robot reboot causes: docs/protocol.md
    6.3).

  The level is also WARN when telemetry is older than ``telemetry_timeout``, when STOP is
  streamed for stale input, and when the load of either direction is above 80 % of the
  budget over the rate window (judged on its bytes less one largest frame, 19 bytes: a
  frame at the window's edge is timing, not load); the message lists every reason.

Behaviour:

* Sending: a wall-clock timer at 50 Hz encodes the newest command (newest value wins, no
  queue).  A command older than ``command_timeout`` (or none yet, or a non-finite one)
  makes it stream STOP frames (v = omega = 0), never the last command.  If the port still
  holds more than a frame of unsent bytes, the cycle is skipped (a slow adapter must not
  build a queue of old commands).
* Receiving: a timer every ``poll_period`` reads what the port holds (``in_waiting``, at
  least one byte so that a hang-up shows up as an error); the executor never blocks.
* Unplug/replug: any serial.SerialException / OSError of the port closes it, reports ERROR
  on /diagnostics and retries with exponential backoff (``reconnect_min`` doubling up to
  ``reconnect_max``).  After each (re)connection it flushes the input, forgets commands
  and poses from before, starts a new telemetry decoder (statistics accumulate), restarts
  the command encoder at the next counter with a SYNC frame, and sends
  ``zero_frames_after_connect`` STOP frames before any command.
* Shutdown (``on_shutdown``, called by run_node while the context is still valid): sends
  ``stop_frames`` STOP frames, waits (bounded) for them to leave, closes the port.
* Keys: ``key_file`` or ``key_env`` names where the key is (docs/protocol.md section 9);
  the key itself is never a parameter and never logged.  ``authenticate: false`` (with no
  key) is the only way to run unauthenticated.  ``counter_file`` persists the command
  counter's high-water mark so that a restarted bridge does not reuse counters with the
  same key (the robot would reject them as replays); without it, use a fresh key per
  session or restart the robot.

Run on a real robot (set the FTDI latency timer to 1 ms first; its 16 ms default holds
received bytes for most of a cycle)::

    echo 1 | sudo tee /sys/bus/usb-serial/devices/ttyUSB0/latency_timer
    ros2 run t3mpc_ros serial_bridge --ros-args -p port:=/dev/ttyUSB0 \
        -p key_file:=$HOME/.config/t3mpc/link.key -p counter_file:=$HOME/.cache/t3mpc/counter

Without hardware, ``robot_emulator --pty /tmp/robot.tty --key-file link.key`` plays the
robot on a pseudo-terminal, and ``-p port:=/tmp/robot.tty`` connects to it.
"""

import collections
import math
import os
import time
from typing import Any, Deque, Dict, List, Optional, Tuple

from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
import serial

from t3mpc_ros.core import protocol_v1 as protocol
from t3mpc_ros.core.plants import chained_to_unicycle_inputs, unicycle_to_chained
from t3mpc_ros.nodes.common import Diagnostics, QOS_DATA, run_node
from t3mpc_ros.nodes.params import declare_parameters, ParameterError, ParamSpec

#: Send period: one command per cycle of the link (50 Hz).
SEND_PERIOD = 1.0 / protocol.RATE_HZ
#: Bytes read per poll at most (a pty or adapter never holds more in normal operation).
READ_MAX = 4096
#: Unsent bytes in the port above which a cycle is skipped (one SYNC frame).  Writes are
#: non-blocking (write_timeout 0): pyserial's timed write raises a timeout after a stall
#: even when every byte went out, and its non-blocking write spins on a full buffer, so
#: the bridge writes only when the port has room and counts short writes.
MAX_BACKLOG = protocol.wire_length(protocol.FrameType.COMMAND, True, sync=True)
#: The largest frame on the wire either way (STATUS, 19 bytes; a SYNC command is 18).
LARGEST_FRAME = max(protocol.wire_length(protocol.FrameType.STATUS, False), MAX_BACKLOG)
#: Counters reserved per write of counter_file (60 s at 50 Hz).
COUNTER_RESERVE = 3000
#: Window of the reported byte rates [s]: long enough that one frame more or less at its
#: ends (timer jitter) moves the rate by 1.5 bytes/s, not the 15 of a 1 s window.
RATE_WINDOW = 10.0
#: Variances of the wire quantisation (uniform over one LSB: LSB^2 / 12), for odom.
_VAR_POSITION = 0.001 ** 2 / 12.0      # 1 mm
_VAR_HEADING = 0.001 ** 2 / 12.0       # 1 mrad
_VAR_SPEED = 0.01 ** 2 / 12.0          # 10 mm/s
_VAR_RATE = 0.025 ** 2 / 12.0          # 25 mrad/s

# The telemetry decoder's counters on /diagnostics.  Not mac_errors: telemetry and STATUS
# frames carry no MAC, and a decoder without key rejects commands as auth_mismatch, so it
# would always be 0 (the robot's MAC failures are robot_mac_errors); not bytes_in, which is
# the port's count (it includes bytes_skipped_at_connect); not largest_gap, a maximum that
# does not add up over connections.
_STATS_KEYS = tuple(f for f in protocol.DecoderStats.__dataclass_fields__
                    if f not in ('mac_errors', 'bytes_in', 'largest_gap'))
# Robot-side keys: the STATUS field, published as robot_<key>.
_ROBOT_KEYS = tuple(('commands_accepted' if name == 'accepted' else name, name)
                    for name, _ in protocol.STATUS_FIELDS)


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
    ParamSpec('key_file', '', 'file holding the link key (hex or raw, 16-64 bytes); the key '
              'is never a parameter itself', read_only=True),
    ParamSpec('key_env', '', 'environment variable holding the link key in hex',
              read_only=True),
    ParamSpec('counter_file', '', 'file persisting the command counter high-water mark '
              'across restarts (empty: counters start at 1; use a fresh key per session)',
              read_only=True),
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
              'attack) in a STATUS frame, the link stays WARN this long', range=(0.5, 3600.0),
              unit='s'),
    ParamSpec('poll_period', 0.005, 'period of the non-blocking read of the port',
              range=(0.001, 0.02), unit='s', read_only=True),
    ParamSpec('theta_limit_deg', 89.0, 'a telemetry heading beyond this is not published as '
              'state (the chained map z2 = tan(theta) needs |theta| < 90 deg)',
              range=(1.0, 89.9), unit='deg'),
    ParamSpec('frame_id', 'odom', 'frame of odom', read_only=True),
    ParamSpec('child_frame_id', 'base_link', 'child frame of odom', read_only=True),
]


def _cross_check(values: Dict[str, Any]) -> Optional[str]:
    """Cross-parameter rules: the backoff range, and the key source vs authenticate."""
    if values['reconnect_min'] > values['reconnect_max']:
        return 'reconnect_min = {} must be <= reconnect_max = {}'.format(
            values['reconnect_min'], values['reconnect_max'])
    sources = [name for name in ('key_file', 'key_env') if values[name]]
    if values['authenticate'] and len(sources) != 1:
        return ('authenticate is true: set exactly one of key_file or key_env (got {}); '
                'authenticate: false disables authentication explicitly'.format(
                    ' and '.join(sources) or 'neither'))
    if not values['authenticate'] and sources:
        return 'authenticate is false: {} must be empty'.format(' and '.join(sources))
    return None


class CounterStore:
    """
    Persist the command counter's high-water mark H: every counter <= H may have been used.

    On start the encoder resumes after H; before any counter above the stored mark is used,
    the store writes a new mark ``reserve`` counters ahead, so the file is written once per
    ``reserve`` frames, atomically (a temporary file renamed over it).  A crash loses at most
    the unused rest of a reservation, never reuses a counter.

    :param path: the file (one decimal integer; missing means 0).
    :param reserve: counters reserved per write.
    :raises ValueError: if the file holds something else.
    """

    def __init__(self, path: str, reserve: int = COUNTER_RESERVE):
        self.path = path
        self.reserve = reserve
        try:
            with open(path, 'r', encoding='ascii') as handle:
                text = handle.read(64).strip()
        except FileNotFoundError:
            text = '0'
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError('counter_file {!r}: cannot read ({})'.format(
                path, getattr(err, 'strerror', None) or type(err).__name__)) from None
        if not text.isdigit() or int(text) >= protocol.COUNTER_MAX:
            raise ValueError('counter_file {!r}: must hold one integer in [0, {}) '
                             '(the highest counter that may have been used)'.format(
                                 path, protocol.COUNTER_MAX))
        self.start = int(text)
        self.mark = self.start
        self.reserve_from(self.start)

    def reserve_from(self, counter: int) -> None:
        """Write a mark ``reserve`` counters above ``counter``; raises OSError on failure."""
        mark = min(counter + self.reserve, protocol.COUNTER_MAX - 1)
        temporary = '{}.tmp'.format(self.path)
        with open(temporary, 'w', encoding='ascii') as handle:
            handle.write('{}\n'.format(mark))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, self.path)
        self.mark = mark

    def used(self, counter: int) -> None:
        """Record that ``counter`` was used; extend the reservation when it is exhausted."""
        if counter >= self.mark:
            self.reserve_from(counter)


class SerialBridgeNode(Node):
    """
    The laptop end of the radio link.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node (context, parameter_overrides, cli_args, ...).
    :raises ParameterError: on invalid parameters, an unreadable or invalid key, a bad
        counter_file or a port URL pyserial does not know (run_node: exit code 2).
    """

    def __init__(self, node_name: str = 'serial_bridge', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=_cross_check)
        values = self.params.values
        self.port_name = values['port']
        self.baud = values['baud']
        self.budget = self.baud / 10.0              # bytes/s each way, 8N1
        self._key = self._load_key(values)
        self._counters = None
        counter_start = 0
        if values['counter_file']:
            try:
                self._counters = CounterStore(values['counter_file'])
            except (ValueError, OSError) as err:
                raise ParameterError("node '{}': {}".format(
                    self.get_fully_qualified_name(), err)) from None
            counter_start = self._counters.start
        self.encoder = protocol.CommandEncoder(self._key, values['authenticate'],
                                               counter_start=counter_start)
        self.decoder = protocol.FrameDecoder(None, authenticate=False)   # robot stream only
        self._retired = dict.fromkeys(_STATS_KEYS, 0)     # stats of earlier connections
        # The robot's counters (kept over reconnections: it is the same robot).
        self.robot = protocol.RobotCounters()
        self._status_at: Optional[float] = None
        # (arrival, MAC errors, replays, commands without MAC) of STATUS frames reporting new
        # rejections, within robot_rejection_hold.
        self._rejections: Deque[Tuple[float, int, int, int]] = collections.deque()
        self.state_pub = self.create_publisher(Vector3Stamped, 'state', QOS_DATA)
        self.odom_pub = self.create_publisher(Odometry, 'odom', QOS_DATA)
        self.control_input = values['command_input'] == 'control'
        if self.control_input:
            self.create_subscription(Vector3Stamped, 'control', self._on_control, QOS_DATA)
        else:
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self.create_subscription(kind, 'cmd_vel', self._on_cmd_vel, QOS_DATA)
        self.diagnostics = Diagnostics(self, self.port_name)
        self.port = None
        self._backoff = values['reconnect_min']
        self._next_attempt = 0.0
        self._connected_at: Optional[float] = None
        self._zeros_left = 0
        self._command: Optional[Tuple[float, float, float]] = None   # (a, b, arrival)
        self._z = None                       # newest chained state (for control input)
        self._telemetry_at: Optional[float] = None
        self._sent_stop = False
        self._last_error = ''
        self.counts = dict.fromkeys(
            ('frames_sent', 'stop_frames_sent', 'bytes_out', 'bytes_in', 'telemetry_frames',
             'status_frames', 'commands_received', 'bad_commands', 'pose_saturated',
             'pose_beyond_limit', 'unexpected_frames', 'short_writes', 'send_skipped',
             'bytes_skipped_at_connect', 'connections', 'disconnections',
             'counter_file_errors'), 0)
        self._syncing = True
        # (time, bytes_out, bytes_in) at each report, for the rates over RATE_WINDOW.
        self._load = protocol.LoadMeter(self.budget, LARGEST_FRAME, RATE_WINDOW)
        self._since_connect = (time.monotonic(), 0, 0)
        self._open(startup=True)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(SEND_PERIOD, self._on_send, clock=wall)
        self.create_timer(values['poll_period'], self._on_poll, clock=wall)
        self.create_timer(1.0, self._report, clock=wall)
        self.get_logger().info('serial_bridge on {} at {} baud, commands from {}, '
                               'authentication {}'.format(
                                   self.port_name, self.baud, values['command_input'],
                                   'on (key from {})'.format(
                                       'file' if values['key_file'] else 'environment')
                                   if values['authenticate'] else 'OFF'))

    # ------------------------------------------------------------------ set-up
    def _load_key(self, values) -> Optional[bytes]:
        """Load the key named by key_file / key_env (errors name the source, not the key)."""
        if not values['authenticate']:
            return None
        try:
            return protocol.load_key(values['key_file'] or None, values['key_env'] or None)
        except protocol.ProtocolError as err:
            raise ParameterError("node '{}': {}".format(
                self.get_fully_qualified_name(), err)) from None

    # ------------------------------------------------------------------ port
    def _open(self, startup: bool = False) -> bool:
        """Try to open the port; on success reset the link state (see the module doc)."""
        values = self.params.values
        # Devices and ptys: non-blocking writes (see MAX_BACKLOG).  pyserial's URL handlers
        # read write_timeout their own way (loop:// refuses every write with 0), and their
        # writes do not block on a full device buffer, so they get None.
        write_timeout = None if '://' in self.port_name else 0
        try:
            port = serial.serial_for_url(self.port_name, baudrate=self.baud, timeout=0,
                                         write_timeout=write_timeout, exclusive=True)
        except serial.SerialException as err:
            self._failed(err, opening=True)
            return False
        except ValueError as err:
            # Not a device that is missing but a URL pyserial does not know: bad input.
            if startup:
                raise ParameterError("node '{}': port {!r} is invalid: {}".format(
                    self.get_fully_qualified_name(), self.port_name, err)) from None
            self._failed(err, opening=True)
            return False
        try:
            port.reset_input_buffer()        # bytes from before the connection are stale
        except (serial.SerialException, OSError) as err:
            port.close()
            self._failed(err, opening=True)
            return False
        now = time.monotonic()
        self.port = port
        self._connected_at = now
        self._backoff = values['reconnect_min']
        self._zeros_left = values['zero_frames_after_connect']
        self._command = None
        self._z = None
        self._telemetry_at = None
        self._syncing = True                  # skip to the first delimiter (see _on_poll)
        self._retire_decoder()
        if self.counts['frames_sent']:
            # The robot may have missed more than the replay window: lead with a SYNC frame
            # (a new encoder's first frame) carrying the next counter.
            self.encoder = protocol.CommandEncoder(
                self._key, self._key is not None, counter_start=self.encoder.counter)
        self.counts['connections'] += 1
        self._since_connect = (now, self.counts['bytes_out'], self.counts['bytes_in'])
        self._load.reset(now)
        self.get_logger().info('connected to {}'.format(self.port_name))
        if not startup:
            self._report()
        return True

    def _retire_decoder(self) -> None:
        stats = self.decoder.stats
        for key in _STATS_KEYS:
            self._retired[key] += getattr(stats, key)
        self.decoder = protocol.FrameDecoder(None, authenticate=False)

    def _failed(self, err: Exception, opening: bool = False) -> None:
        """Handle a port error: close, report ERROR, schedule a reconnection with backoff."""
        was_open = self.port is not None
        if self.port is not None:
            try:
                self.port.close()
            except (serial.SerialException, OSError):
                pass                          # already gone: the error is reported below
            self.port = None
            self.counts['disconnections'] += 1
        self._last_error = '{}: {}'.format(type(err).__name__, err)
        delay = self._backoff
        self._next_attempt = time.monotonic() + delay
        self._backoff = min(2.0 * self._backoff, self.params.values['reconnect_max'])
        self.get_logger().error('{} {}: {}; retrying in {:.2f} s'.format(
            'cannot open' if opening else 'lost', self.port_name, err, delay),
            throttle_duration_sec=5.0)
        if was_open:
            self._report()

    @property
    def connected(self) -> bool:
        """Return whether the port is open."""
        return self.port is not None

    # ------------------------------------------------------------------ commands
    def _set_command(self, a: float, b: float) -> None:
        if not (math.isfinite(a) and math.isfinite(b)):
            self.counts['bad_commands'] += 1
            self._command = None              # send STOP from the next cycle on
            self.get_logger().error('non-finite command ({}, {}) ignored; sending STOP'.format(
                a, b), throttle_duration_sec=1.0)
            return
        self.counts['commands_received'] += 1
        self._command = (a, b, time.monotonic())

    def _on_cmd_vel(self, msg) -> None:
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        self._set_command(twist.linear.x, twist.angular.z)

    def _on_control(self, msg: Vector3Stamped) -> None:
        self._set_command(msg.vector.x, msg.vector.y)

    def command_to_send(self, now: float) -> Tuple[float, float, bool, str]:
        """
        Return (v m/s, omega rad/s, stop, reason) for the frame sent at ``now``.

        ``reason`` is '' for a command and names why a STOP frame is sent otherwise:
        'after connect', 'no command', 'stale', 'no heading' (control input, no telemetry).
        """
        if self._zeros_left > 0:
            return 0.0, 0.0, True, 'after connect'
        if self._command is None:
            return 0.0, 0.0, True, 'no command'
        a, b, arrival = self._command
        if now - arrival > self.params.values['command_timeout']:
            return 0.0, 0.0, True, 'stale'
        if not self.control_input:
            return a, b, False, ''
        if self._z is None:
            return 0.0, 0.0, True, 'no heading'
        try:
            v, omega = chained_to_unicycle_inputs(self._z, (a, b),
                                                  self.params.values['theta_limit_deg'])
        except ValueError:
            return 0.0, 0.0, True, 'no heading'
        return v, omega, False, ''

    def _on_send(self) -> None:
        self.params.apply_pending()
        if self.port is None:
            return
        if self._backlog() > MAX_BACKLOG:
            self.counts['send_skipped'] += 1
            return
        v, omega, stop, _ = self.command_to_send(time.monotonic())
        if self._zeros_left > 0:
            self._zeros_left -= 1
        self._send(v, omega, stop)

    def _backlog(self) -> int:
        """Return the bytes the port has not sent yet (0 where the port cannot tell)."""
        try:
            return int(self.port.out_waiting)
        except (NotImplementedError, serial.SerialException, OSError):
            return 0

    def _send(self, v: float, omega: float, stop: bool) -> bool:
        """Encode and write one command frame; return whether it was written."""
        try:
            frame = self.encoder.encode(v, omega, stop=stop)
        except OverflowError as err:
            self._last_error = str(err)
            self.get_logger().fatal(str(err), throttle_duration_sec=10.0)
            return False
        if self._counters is not None:
            try:
                self._counters.used(self.encoder.counter)
            except OSError as err:
                self.counts['counter_file_errors'] += 1
                self.get_logger().error('counter_file: {}'.format(err),
                                        throttle_duration_sec=10.0)
        try:
            written = self.port.write(frame)
        except serial.SerialTimeoutException:
            written = 0                       # a URL handler that could not take it now
        except (serial.SerialException, OSError) as err:
            self._failed(err)
            return False
        written = len(frame) if written is None else written
        self.counts['bytes_out'] += written
        if written < len(frame):
            # The frame is cut short; the next frame's leading 0x00 lets the robot recover.
            self.counts['short_writes'] += 1
            return False
        self.counts['frames_sent'] += 1
        if stop:
            self.counts['stop_frames_sent'] += 1
        self._sent_stop = stop
        return True

    # ------------------------------------------------------------------ telemetry
    def _on_poll(self) -> None:
        self._load.poll(time.monotonic())
        if self.port is None:
            if time.monotonic() >= self._next_attempt:
                self._open()
            return
        try:
            # At least one byte: with timeout=0 that returns b'' at once when nothing is
            # there, but raises when the device is gone (in_waiting alone may not).
            data = self.port.read(min(max(self.port.in_waiting, 1), READ_MAX))
        except (serial.SerialException, OSError) as err:
            self._failed(err)
            return
        if not data:
            return
        self.counts['bytes_in'] += len(data)
        if self._syncing:
            # The flush at connection time may have cut a frame: start at a delimiter, so
            # that its tail is not counted as a CRC error.  Every frame starts with 0x00,
            # so skipping through the first one loses no complete frame.
            cut = data.find(b'\x00')
            skipped = len(data) if cut < 0 else cut + 1
            self.counts['bytes_skipped_at_connect'] += skipped
            data = data[skipped:]
            self._syncing = cut < 0
        for frame in self.decoder.feed(data):
            if isinstance(frame, protocol.TelemetryFrame):
                self._on_telemetry(frame)
            elif isinstance(frame, protocol.StatusFrame):
                self._on_status(frame)
            else:
                self.counts['unexpected_frames'] += 1

    def _on_status(self, frame: protocol.StatusFrame) -> None:
        """Take the robot's counters; remember new rejections for the WARN."""
        self.counts['status_frames'] += 1
        now = time.monotonic()
        self._status_at = now
        new = self.robot.update(frame.status)
        if new.mac_errors or new.replays or new.auth_mismatch:
            self._rejections.append((now, new.mac_errors, new.replays, new.auth_mismatch))
            self.get_logger().warning(
                'the robot rejected {} forged or tampered (MAC), {} replayed and {} '
                'unauthenticated commands: possible attack'.format(
                    new.mac_errors, new.replays, new.auth_mismatch),
                throttle_duration_sec=5.0)

    def _recent_rejections(self, now: float) -> Tuple[int, int, int]:
        """Return (MAC errors, replays, without MAC) reported within robot_rejection_hold."""
        hold = self.params.values['robot_rejection_hold']
        while self._rejections and now - self._rejections[0][0] > hold:
            self._rejections.popleft()
        return tuple(sum(item[i] for item in self._rejections) for i in (1, 2, 3))

    def _on_telemetry(self, frame: protocol.TelemetryFrame) -> None:
        self.counts['telemetry_frames'] += 1
        if frame.saturated:
            # docs/protocol.md 5.5: a clamped pose is not a pose.
            self.counts['pose_saturated'] += 1
            self._z = None
            return
        self._telemetry_at = time.monotonic()
        if not self.context.ok():
            return
        stamp = self.get_clock().now().to_msg()
        self._publish_odom(frame, stamp)
        try:
            z = unicycle_to_chained((frame.x, frame.y, frame.theta),
                                    self.params.values['theta_limit_deg'])
        except ValueError:
            self.counts['pose_beyond_limit'] += 1
            self._z = None
            self.get_logger().warning('heading {:.3f} rad is beyond theta_limit_deg: state not '
                                      'published'.format(frame.theta),
                                      throttle_duration_sec=1.0)
            return
        self._z = z
        msg = Vector3Stamped()
        msg.header.stamp = stamp
        msg.header.frame_id = 'chained'
        msg.vector.x, msg.vector.y, msg.vector.z = (float(c) for c in z)
        self.state_pub.publish(msg)

    def _publish_odom(self, frame: protocol.TelemetryFrame, stamp) -> None:
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = self.params.values['frame_id']
        odom.child_frame_id = self.params.values['child_frame_id']
        odom.pose.pose.position.x = frame.x
        odom.pose.pose.position.y = frame.y
        odom.pose.pose.orientation.z = math.sin(frame.theta / 2.0)
        odom.pose.pose.orientation.w = math.cos(frame.theta / 2.0)
        odom.twist.twist.linear.x = frame.v
        odom.twist.twist.angular.z = frame.omega
        pose_cov = [0.0] * 36
        pose_cov[0] = pose_cov[7] = _VAR_POSITION
        pose_cov[35] = _VAR_HEADING
        twist_cov = [0.0] * 36
        twist_cov[0] = _VAR_SPEED
        twist_cov[35] = _VAR_RATE
        odom.pose.covariance = pose_cov
        odom.twist.covariance = twist_cov
        self.odom_pub.publish(odom)

    # ------------------------------------------------------------------ statistics
    def link_stats(self) -> Dict[str, Any]:
        """
        Return the link statistics (what /diagnostics carries), as a dict.

        Byte rates: ``bytes_*_per_s`` over the last 10 s (since the connection if shorter)
        and ``bytes_*_per_s_mean`` since the last connection, against ``budget_bytes_per_s``
        (baud / 10) and its 80 % ``limit_bytes_per_s``.  Laptop-side decoder counters (the
        robot's stream: crc_errors, malformed, sequence_gaps, frames_lost, ...) accumulate
        over connections; ``robot_*`` are the robot's own counters from its STATUS frames
        (-1 before the first), see the module documentation.
        """
        now = time.monotonic()
        rates = self._load.rates
        decoder = self.decoder.stats
        stats: Dict[str, Any] = {'port': self.port_name, 'connected': self.connected}
        stats.update(self.counts)
        stats.update({key: self._retired[key] + getattr(decoder, key) for key in _STATS_KEYS})
        totals = self.robot.totals
        stats.update({'robot_' + key: -1 if totals is None else getattr(totals, name)
                      for key, name in _ROBOT_KEYS})
        stats['robot_counter_restarts'] = self.robot.restarts
        stats['robot_status_age_s'] = (now - self._status_at) if self._status_at is not None \
            else -1.0
        stats['robot_rejections_recent'] = sum(self._recent_rejections(now))
        since, out0, in0 = self._since_connect
        elapsed = now - since
        stats.update({
            'budget_bytes_per_s': self.budget,
            'limit_bytes_per_s': protocol.BUDGET_LIMIT * self.budget,
            'bytes_out_per_s': rates[0], 'bytes_in_per_s': rates[1],
            'load_out_pct': 100.0 * rates[0] / self.budget,
            'load_in_pct': 100.0 * rates[1] / self.budget,
            'bytes_out_per_s_mean': (self.counts['bytes_out'] - out0) / elapsed
            if self.connected and elapsed > 0.0 else 0.0,
            'bytes_in_per_s_mean': (self.counts['bytes_in'] - in0) / elapsed
            if self.connected and elapsed > 0.0 else 0.0,
            'telemetry_age_s': (now - self._telemetry_at) if self._telemetry_at is not None
            else -1.0,
            'command_counter': self.encoder.counter,
            'sending_stop': self._sent_stop,
            'last_error': self._last_error,
        })
        return stats

    def _report(self) -> None:
        if not self.context.ok():
            return
        now = time.monotonic()
        if self.connected:
            self._load.sample(now, self.counts['bytes_out'], self.counts['bytes_in'])
        else:
            self._load.reset(now)
        stats = self.link_stats()
        age = stats['telemetry_age_s']
        timeout = self.params.values['telemetry_timeout']
        warnings: List[str] = []
        mac, replays, plain = self._recent_rejections(now)
        if mac or replays or plain:
            # First: of all the warnings this is the one that may mean an attacker.
            warnings.append(
                'the robot rejected {} commands in the last {:g} s ({} MAC failures, {} '
                'replays, {} without MAC): possible forgery or replay attack'.format(
                    mac + replays + plain, self.params.values['robot_rejection_hold'], mac,
                    replays, plain))
        if age < 0.0 or age > timeout:
            warnings.append('no valid telemetry' + (
                ' for {:.2f} s'.format(age) if age >= 0.0 else ' yet'))
        if self._load.over_budget:
            warnings.append('link load above 80 % of the budget')
        if self._sent_stop:
            warnings.append('command input stale: streaming STOP')
        if not self.connected:
            level, message = 'ERROR', 'port error: {}'.format(self._last_error)
        elif warnings:
            level, message = 'WARN', '; '.join(warnings)
        else:
            level, message = 'OK', 'link up'
        self.diagnostics.publish('link', level, message, stats)

    # ------------------------------------------------------------------ shutdown
    def on_shutdown(self) -> None:
        """Send ``stop_frames`` STOP frames, wait (bounded) for them to leave, close."""
        if self.port is None:
            return
        count = self.params.values['stop_frames']
        for _ in range(count):
            if not self._send(0.0, 0.0, True):
                break
        if self.port is None:
            return
        # Bytes on the wire take 10 / baud s each; wait for them (a pty drains at once).
        deadline = time.monotonic() + count * MAX_BACKLOG * 10.0 / self.baud + 0.05
        while self._backlog() > 0 and time.monotonic() < deadline:
            time.sleep(0.002)
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass                              # closing a port that is gone
        self.port = None


def main(args=None):
    """Run the serial bridge (``ros2 run t3mpc_ros serial_bridge``)."""
    return run_node(SerialBridgeNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
