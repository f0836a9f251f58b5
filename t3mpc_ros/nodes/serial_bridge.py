r"""
``serial_bridge``: the laptop end of the NRF24L01 radio link (9600 baud serial).

It takes the controller's command, sends it to the robot as authenticated COMMAND frames at
a fixed 50 Hz, and turns the robot's TELEMETRY frames back into the topics the simulated
plant publishes, so the rest of the graph cannot tell a radio robot from a simulated one.
The wire format is docs/protocol.md version 3 (``t3mpc_ros.link.BridgeLink``): the
bridge adopts the robot's epoch from an authenticated ANNOUNCE (sending HELLO frames until
then), echoes the robot's newest tick in every command, at most the last verified tick plus
the periods its own clock counted since (the robot drops commands older than 200 ms of its
own time), verifies every block of telemetry by its SEAL frame, and decrypts commands'
values and poses (ChaCha20 per robot key and direction).  The link state it acts on comes
only from authenticated frames or is bounded by its own clock since the last one
(docs/protocol.md section 8).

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
  stamped with the pose's time on the robot's clock (``state_stamp``,
  :mod:`t3mpc_ros.nodes.serial_bridge_commands`).  A pose the robot flagged
  SATURATED is not published; a heading beyond ``theta_limit_deg`` gives odom but no state
  (the chained map needs |theta| < 90 deg).
* ``/diagnostics`` at 1 Hz and at every (dis)connection: status ``<node>: link``, its
  values and levels documented in :mod:`t3mpc_ros.nodes.serial_bridge_status`.

Behaviour:

* Sending: a wall-clock timer at 50 Hz encodes the newest command (newest value wins, no
  queue), or the controller's next move for a sample without a state (``fill_state_gaps``,
  subscribed on ``cmd_vel_next``, geometry_msgs/TwistStamped).  A command older than
  ``command_timeout`` (or none yet, or a non-finite one) makes it stream STOP frames (v =
  omega = 0), never the last command.  If the port still holds more than a frame of unsent
  bytes, the cycle is skipped (a slow adapter must not build a queue of old commands).
* Receiving: a timer every ``poll_period`` reads what the port holds (``in_waiting``, at
  least one byte so that a hang-up shows up as an error); the executor never blocks (the
  port's handling, sending and receiving: :mod:`t3mpc_ros.nodes.serial_bridge_port`).
* Unplug/replug: any serial.SerialException / OSError of the port closes it, reports ERROR
  on /diagnostics and retries with exponential backoff (``reconnect_min`` doubling up to
  ``reconnect_max``).  After each (re)connection it flushes the input, forgets commands
  and poses from before, forgets the robot's epoch (HELLO frames until a fresh ANNOUNCE;
  the counter carries on, statistics accumulate), and sends ``zero_frames_after_connect``
  STOP frames before any command.
* Telemetry: a pose is published as it arrives unless it is implausible (further than
  ``pose_v_max`` x elapsed ticks x 20 ms from the last accepted pose, or turned more than
  ``pose_omega_max`` allows) or a spoof was detected and no block has verified since.
* Shutdown (``on_shutdown``, called by run_node while the context is still valid): sends
  ``stop_frames`` STOP frames, waits (bounded) for them to leave, closes the port.
* Keys: ``key_file`` or ``key_env`` names where the key is (docs/protocol.md section 11);
  the key itself is never a parameter and never logged.  ``robot_id`` names the robot (it is
  bound into every MAC); with ``key_is_master: true`` the key is a fleet's master key and
  the bridge derives the robot's own key from it (``robot_key(master, robot_id)``).
  ``authenticate: false`` (with no key) is the only way to run unauthenticated.
  ``counter_file`` (required with a key) persists the command counter's high-water mark,
  reserved 3000 counters (60 s) ahead and fsynced with its directory, so that a restarted
  bridge never reuses a counter with the same key; a missing file is an error unless
  ``counter_file_init: true`` creates it (the first use of a key).  A mark that cannot be
  written stops the sending (the robot stops on its watchdog) and the link reports ERROR
  until it can be written again.  A counter file rolled back (restored from a backup) is
  recovered from the robot's authenticated echo ahead of it (docs/protocol.md 8.1).

Run on a real robot (set the FTDI latency timer to 1 ms first; its 16 ms default holds
received bytes for most of a cycle)::

    echo 1 | sudo tee /sys/bus/usb-serial/devices/ttyUSB0/latency_timer
    ros2 run t3mpc_ros serial_bridge --ros-args -p port:=/dev/ttyUSB0 \
        -p key_file:=$HOME/.config/t3mpc/link.key -p counter_file:=$HOME/.cache/t3mpc/counter \
        -p counter_file_init:=true      # the first time only

Without hardware, ``robot_emulator --pty /tmp/robot.tty --key-file link.key`` plays the
robot on a pseudo-terminal, and ``-p port:=/tmp/robot.tty`` connects to it.
"""

import collections
import math
import time
from typing import Deque, Dict, Optional, Tuple

from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
import serial

from t3mpc_ros import link as protocol
from t3mpc_ros.core.delay import LinkDelayMeter
from t3mpc_ros.core.plants import unicycle_to_chained
from t3mpc_ros.link import budget
from t3mpc_ros.link.counters import CounterStore
from t3mpc_ros.nodes.common import Diagnostics, LogThrottle, QOS_DATA, run_node
from t3mpc_ros.nodes.params import declare_parameters, ParameterError
from t3mpc_ros.nodes.serial_bridge_commands import BridgeCommands
from t3mpc_ros.nodes.serial_bridge_params import cross_check, SPECS
from t3mpc_ros.nodes.serial_bridge_port import BridgePort, MAX_BACKLOG, SEND_PERIOD
from t3mpc_ros.nodes.serial_bridge_status import BridgeStatus
from t3mpc_ros.nodes.startup import destroy_on_failure

#: Telemetry frames over which the robot's tick offset is the earliest read (1 s).
OFFSET_FRAMES = 50
#: The largest frame on the wire either way (a SYNC command, 19 bytes; a SEAL is 18).
LARGEST_FRAME = max(budget.wire_length(protocol.FrameType.SEAL), MAX_BACKLOG)
#: Window of the reported byte rates [s]: long enough that one frame more or less at its
#: ends (timer jitter) moves the rate by 1.5 bytes/s, not the 15 of a 1 s window.
RATE_WINDOW = 10.0
#: Variances of the wire quantisation (uniform over one LSB: LSB^2 / 12), for odom.
_VAR_POSITION = 0.001 ** 2 / 12.0      # 1 mm
_VAR_HEADING = 0.001 ** 2 / 12.0       # 1 mrad
_VAR_SPEED = 0.01 ** 2 / 12.0          # 10 mm/s
_VAR_RATE = 0.025 ** 2 / 12.0          # 25 mrad/s


class SerialBridgeNode(BridgePort, BridgeCommands, BridgeStatus, Node):
    """
    The laptop end of the radio link.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node (context, parameter_overrides, cli_args, ...).
    :raises ParameterError: on invalid parameters, an unreadable or invalid key, a bad
        counter_file or a port URL pyserial does not know (run_node: exit code 2).
    """

    @destroy_on_failure
    def __init__(self, node_name: str = 'serial_bridge', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=cross_check)
        values = self.params.values
        self.port_name = values['port']
        self.baud = values['baud']
        self.budget = self.baud / 10.0              # bytes/s each way, 8N1
        self._key = self._load_key(values)
        self.link = self._make_link(values)
        self._persist_error = ''              # set while the counter cannot be persisted
        # The robot's counters (kept over reconnections: it is the same robot).
        self.robot = protocol.RobotCounters()
        self._status_at: Optional[float] = None
        self._verified_at: Optional[float] = None
        # (arrival, {counter: increment}) of STATUS pages reporting new rejections, and
        # (time, kind) of spoofs and implausible poses, within robot_rejection_hold.
        self._rejections: Deque[Tuple[float, Dict[str, int]]] = collections.deque()
        self._noise: Deque[Tuple[float, Dict[str, int]]] = collections.deque()
        self._alarms: Deque[Tuple[float, str]] = collections.deque()
        self.state_pub = self.create_publisher(Vector3Stamped, 'state', QOS_DATA)
        self.odom_pub = self.create_publisher(Odometry, 'odom', QOS_DATA)
        self.control_input = values['command_input'] == 'control'
        if self.control_input:
            self.create_subscription(Vector3Stamped, 'control', self._on_control, QOS_DATA)
        else:
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self.create_subscription(kind, 'cmd_vel', self._on_cmd_vel, QOS_DATA)
        self._fill_gaps = values['fill_state_gaps'] and not self.control_input and \
            values['cmd_vel_stamped']
        if self._fill_gaps:
            self.create_subscription(TwistStamped, 'cmd_vel_next', self._on_cmd_vel_next,
                                     QOS_DATA)
        self._period_ns = int(round(1e9 / protocol.RATE_HZ))
        self._period = SEND_PERIOD
        # Air time of a command frame [s] (a NORMAL one: what a cycle sends when in sync).
        self._command_air = budget.wire_length(protocol.FrameType.COMMAND,
                                               protocol.CommandKind.NORMAL) * 10.0 / self.baud
        self._tick_stamps = values['state_stamp'] == 'tick'
        self.diagnostics = Diagnostics(self, self.port_name)
        self.throttled = LogThrottle(self.get_logger())
        self.port = None
        self._backoff = values['reconnect_min']
        self._next_attempt = 0.0
        self._connected_at: Optional[float] = None
        self._zeros_left = 0
        self._sent_at: Optional[float] = None
        self._reset_commands()
        self._z = None                       # newest chained state (for control input)
        self._telemetry_at: Optional[float] = None
        self._sent_stop = False
        self._last_error = ''
        self.counts = dict.fromkeys(
            ('frames_sent', 'stop_frames_sent', 'bytes_out', 'bytes_in', 'telemetry_frames',
             'status_frames', 'commands_received', 'bad_commands', 'pose_saturated',
             'pose_beyond_limit', 'short_writes', 'send_skipped',
             'bytes_skipped_at_connect', 'connections', 'disconnections', 'send_stalls',
             'counter_file_errors', 'planned_moves_sent'), 0)
        self._syncing = True
        # (time, bytes_out, bytes_in) at each report, for the rates over RATE_WINDOW.
        self._load = protocol.LoadMeter(self.budget, LARGEST_FRAME, RATE_WINDOW)
        self._since_connect = (time.monotonic(), 0, 0)
        # Issue 23: the state-to-application delay, from the link's own facts (core.delay).
        # The offset is the earliest read of the newest 50 frames (1 s), so that the stamps
        # follow a robot whose ticks slipped (an emulator or simulated chip behind the wall
        # clock) within a second.
        self.delay_meter = LinkDelayMeter(
            protocol.RATE_HZ ** -1.0, budget.wire_length(protocol.FrameType.TELEMETRY) *
            10.0 / self.baud, pose_lead=values['delay_pose_lead'], window=OFFSET_FRAMES)
        self._open(startup=True)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(SEND_PERIOD, self._on_send, clock=wall)
        self._paced_tick: Optional[int] = None    # the tick the last paced frame acts at
        self.create_timer(values['poll_period'], self._on_poll, clock=wall)
        self.create_timer(1.0, self._report, clock=wall)
        self.get_logger().info('serial_bridge on {} at {} baud, commands from {}, '
                               'authentication {}'.format(
                                   self.port_name, self.baud, values['command_input'],
                                   'on (key from {})'.format(
                                       'file' if values['key_file'] else 'environment')
                                   if values['authenticate'] else 'OFF'))

    # ------------------------------------------------------------------ set-up
    def _make_link(self, values) -> protocol.BridgeLink:
        """
        Open the counter file (if named) and return the link, numbering frames on from it.

        :raises ParameterError: when the counter file or the pose limits are unusable.
        """
        self._counters = None
        counter_start = 0
        if values['counter_file']:
            try:
                self._counters = CounterStore(values['counter_file'],
                                              reserve=values['counter_reserve'],
                                              create=values['counter_file_init'])
            except (ValueError, OSError) as err:
                raise ParameterError("node '{}': {}".format(
                    self.get_fully_qualified_name(), err)) from None
            counter_start = self._counters.start
        try:
            limits = protocol.PoseLimits(values['pose_v_max'], values['pose_omega_max'])
        except ValueError as err:
            raise ParameterError("node '{}': {}".format(
                self.get_fully_qualified_name(), err)) from None
        return protocol.BridgeLink(
            self._key, values['authenticate'], counter_start=counter_start, limits=limits,
            before_use=None if self._counters is None else self._counters.before_use,
            robot_id=values['robot_id'])

    def _load_key(self, values) -> Optional[bytes]:
        """Load the key named by key_file / key_env (errors name the source, not the key)."""
        if not values['authenticate']:
            return None
        try:
            key = protocol.load_key(values['key_file'] or None, values['key_env'] or None)
            if values['key_is_master']:
                key = protocol.robot_key(key, values['robot_id'])
            return key
        except protocol.ProtocolError as err:
            raise ParameterError("node '{}': {}".format(
                self.get_fully_qualified_name(), err)) from None

    # ------------------------------------------------------------------ telemetry
    def _on_telemetry(self, frame: protocol.TelemetryFrame) -> None:
        self.counts['telemetry_frames'] += 1
        if frame.saturated:
            # docs/protocol.md 5.5: a clamped pose is not a pose.
            self.counts['pose_saturated'] += 1
            self._z = None
            return
        self._telemetry_at = time.monotonic()
        self.delay_meter.telemetry(frame.tick, self._telemetry_at)
        if not self.context.ok():
            return
        stamp = self._pose_stamp(frame.tick) if self._tick_stamps else \
            self.get_clock().now().to_msg()
        self._publish_odom(frame, stamp)
        try:
            z = unicycle_to_chained((frame.x, frame.y, frame.theta),
                                    self.params.values['theta_limit_deg'])
        except ValueError:
            self.counts['pose_beyond_limit'] += 1
            self._z = None
            self.throttled.log('heading_limit', 1.0, 'warning',
                               'heading {:.3f} rad is beyond theta_limit_deg: state not '
                               'published'.format(frame.theta))
            return
        self._z = z
        msg = Vector3Stamped()
        msg.header.stamp = stamp
        msg.header.frame_id = 'chained'
        msg.vector.x, msg.vector.y, msg.vector.z = (float(c) for c in z)
        self.state_pub.publish(msg)
        self.delay_meter.state(Time.from_msg(stamp).nanoseconds, frame.tick)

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
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('serial_bridge', SPECS, args) or run_node(SerialBridgeNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
