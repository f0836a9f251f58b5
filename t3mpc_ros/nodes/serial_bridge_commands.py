"""
The serial bridge's commands: what each 50 Hz cycle sends, and the stamps of the states.

:class:`BridgeCommands` is a base of :class:`t3mpc_ros.nodes.serial_bridge.SerialBridgeNode`
(it has no constructor: the node sets what it uses, :meth:`_reset_commands` the rest).

* **The command of a cycle.**  The newest command received (cmd_vel, or the chained
  control input), STOP after a connection, without a command, or when it is older than
  ``command_timeout``.
* **Samples without a state** (issue 23).  Every tenth telemetry frame is a SEAL, which
  carries no pose (docs/protocol.md), so no command answers that sample: the cycle after
  it would send the newest command again and the robot would hold it over two samples.
  Measured offline (core.scenario.ClosedLoop ``state_gap_period`` 10, 20 s, RMSE after
  settling against a state at every sample) that costs robot_chaotic x1 1.31 x,
  robot_perturbed x3 1.64 x and robot_feasible x2 0.0009 -> 0.012.  The controller
  publishes, beside each command, the next move of its plan (``cmd_vel_next``, stamped
  with the next sample's time); with ``fill_state_gaps`` a cycle that has no command newer
  than the one it last sent sends that move instead, once (``planned_moves_sent``).  The
  controller takes it as the command of the sample it skipped (core.mpc.robot_delay).
* **States on the robot's clock.**  The robot's tick of every telemetry frame places its
  ticks on the laptop's clock (core.delay.LinkDelayMeter: a frame of tick n is not read
  before tick n's time plus its air time, so the earliest reads give the offset), and
  ``state`` and ``odom`` are stamped with the pose's own time, tick n + ``delay_pose_lead``,
  instead of the frame's arrival, which jitters by the bridge's poll, the port and the
  scheduler.  The controller reads the reference at that time and sees a sample without a
  state as a stamp two periods after the previous one.
"""

import math
import time
from typing import Optional, Tuple

from geometry_msgs.msg import TwistStamped
from rclpy.time import Time

from t3mpc_ros.core.plants import chained_to_unicycle_inputs

#: A planned move is the next one of the newest command when its stamp is the command's plus
#: one period within this [ns] (both come from the same state stamp).
_STAMP_SLACK_NS = 1_000_000


class BridgeCommands:
    """The serial bridge's command choice per cycle and its state stamps (module docs)."""

    def _reset_commands(self) -> None:
        """Forget every command (at start-up and at each connection)."""
        # (a, b, arrival [monotonic s], stamp [ns] or None), and whether a frame carried it.
        self._command: Optional[Tuple[float, float, float, Optional[int]]] = None
        self._command_sent = False
        # The controller's next move for the sample after the command's: (v, omega,
        # arrival, stamp [ns]), until a frame carries it.
        self._next: Optional[Tuple[float, float, float, int]] = None
        self._choice = ''               # what the last command_to_send chose: command, next

    def _set_command(self, a: float, b: float, stamp_ns: Optional[int] = None) -> None:
        if not (math.isfinite(a) and math.isfinite(b)):
            self.counts['bad_commands'] += 1
            self._command = None              # send STOP from the next cycle on
            self.throttled.log('nonfinite_command', 1.0, 'error',
                               'non-finite command ({}, {}) ignored; sending STOP'.format(a, b))
            return
        self.counts['commands_received'] += 1
        self._command = (a, b, time.monotonic(), stamp_ns)
        self._command_sent = False

    def _on_cmd_vel(self, msg) -> None:
        stamped = isinstance(msg, TwistStamped)
        twist = msg.twist if stamped else msg
        stamp_ns = Time.from_msg(msg.header.stamp).nanoseconds if stamped else None
        self._set_command(twist.linear.x, twist.angular.z, stamp_ns)
        if stamped and self._command is not None:
            self.delay_meter.command(stamp_ns)

    def _on_cmd_vel_next(self, msg: TwistStamped) -> None:
        v, w = msg.twist.linear.x, msg.twist.angular.z
        if not (math.isfinite(v) and math.isfinite(w)):
            self.counts['bad_commands'] += 1
            self._next = None
            return
        self._next = (v, w, time.monotonic(), Time.from_msg(msg.header.stamp).nanoseconds)

    def _on_control(self, msg) -> None:
        self._set_command(msg.vector.x, msg.vector.y)

    def _planned_move(self, now: float) -> Optional[Tuple[float, float]]:
        """Return the controller's next move when this cycle has nothing newer, else None."""
        if not self._command_sent or self._next is None:
            return None
        v, w, arrival, stamp_ns = self._next
        stamp = self._command[3]
        if stamp is None or abs(stamp_ns - stamp - self._period_ns) > _STAMP_SLACK_NS or \
                now - arrival > self.params.values['command_timeout']:
            return None
        return v, w

    def command_to_send(self, now: float) -> Tuple[float, float, bool, str]:
        """
        Return (v m/s, omega rad/s, stop, reason) for the frame sent at ``now``.

        ``reason`` is '' for a command (the newest, or the controller's next move for a
        sample without a state) and names why a STOP frame is sent otherwise: 'after
        connect', 'no command', 'stale', 'no heading' (control input, no telemetry).
        """
        self._choice = ''
        if self._zeros_left > 0:
            return 0.0, 0.0, True, 'after connect'
        if self._command is None:
            return 0.0, 0.0, True, 'no command'
        a, b, arrival, _ = self._command
        if now - arrival > self.params.values['command_timeout']:
            return 0.0, 0.0, True, 'stale'
        if not self.control_input:
            planned = self._planned_move(now) if self._fill_gaps else None
            self._choice = 'command' if planned is None else 'next'
            return (a, b, False, '') if planned is None else (planned[0], planned[1],
                                                              False, '')
        if self._z is None:
            return 0.0, 0.0, True, 'no heading'
        try:
            v, omega = chained_to_unicycle_inputs(self._z, (a, b),
                                                  self.params.values['theta_limit_deg'])
        except ValueError:
            return 0.0, 0.0, True, 'no heading'
        self._choice = 'command'
        return v, omega, False, ''

    def _carried(self) -> None:
        """Take note that a frame carried the cycle's command (command_to_send's choice)."""
        if self._choice == 'next':
            # The move is the robot's command now: the next cycles repeat it, not the older
            # command, until a newer one comes (the controller holds it too).  The older
            # command's arrival still decides when it is stale.
            v, w, _, stamp_ns = self._next
            self._command = (v, w, self._command[2], stamp_ns)
            self._command_sent = True
            self._next = None
            self.counts['planned_moves_sent'] += 1
        elif self._choice == 'command':
            self._command_sent = True

    def _pose_stamp(self, tick: int):
        """
        Return the stamp (builtin_interfaces/Time) of the pose of robot tick ``tick``.

        Its time on the robot's clock placed on ours (module docs); the clock's now before
        the first telemetry frame has placed the ticks.
        """
        mono = self.delay_meter.pose_time(tick)
        if mono is None:
            return self.get_clock().now().to_msg()
        ns = time.time_ns() + int(round((mono - time.monotonic()) * 1e9))
        return Time(nanoseconds=ns).to_msg()
