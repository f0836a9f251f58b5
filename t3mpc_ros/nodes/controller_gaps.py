"""
The controller's samples without a state (real time, robot mode; issue 23).

:class:`StateGaps` is a base of :class:`t3mpc_ros.nodes.controller.ControllerNode`.  Over
the radio every tenth telemetry frame is a SEAL, which carries no pose, so nothing answers
that sample (nodes.serial_bridge_commands).  With ``state_gaps: plan`` (the default) the
controller publishes, beside each command, the next move of its plan on ``cmd_vel_next``
(geometry_msgs/TwistStamped, stamped with the next sample's time: the state's stamp + T),
which the serial bridge sends for a sample that no command answered.  When the next state
comes two or more periods after the one answered before (the bridge stamps states on the
robot's tick grid), the MPC takes the move as the command of the first sample it skipped
and the last command as held over the others (core.mpc.robot_delay ``hold``), so that its
commands in flight, its limits and its warm start stay in step with what the robot did.
With ``hold`` nothing is published and the robot holds the last command over the gap.
Counted on /diagnostics: ``state_gaps`` (samples), ``long_gaps`` (gaps of more than
``MAX_GAP`` samples: the robot's watchdog, not a plan, decides what it did then).
"""

from geometry_msgs.msg import TwistStamped
from rclpy.time import Time

#: The longest gap [samples] taken as samples the robot drove through (a SEAL tick and a
#: frame lost beside it); beyond it the MPC is not told (its watchdog path decides).
MAX_GAP = 3


class StateGaps:
    """Publish the plan's next move and account for the samples without a state."""

    def _setup_gaps(self, values, create) -> None:
        self.next_pub = None
        self._next_msg = None
        self._next_cmd = None          # the move published for the sample after the last
        self._answered_t = None        # time [s] of the state answered last
        self.gap_fill = values['state_gaps']
        self.counts.update(state_gaps=0, long_gaps=0)
        if self.model == 'robot' and not self.lockstep and self.gap_fill == 'plan':
            self.next_pub = create(TwistStamped, 'cmd_vel_next', self.qos_data)
            self._next_msg = TwistStamped()
            self._next_msg.header.frame_id = 'base_link'

    def _forget_gaps(self) -> None:
        """Forget the last answer (a stop, a rebuilt MPC): the next state starts afresh."""
        self._answered_t = None
        self._next_cmd = None

    def _account_gap(self, t: float) -> None:
        """Tell the MPC of the samples since the state answered last (module docs)."""
        if self.model != 'robot':
            return
        last, self._answered_t = self._answered_t, t
        if last is None:
            return
        missing = int(round((t - last) / self.T)) - 1
        if missing < 1:
            return
        if missing > MAX_GAP:
            self.counts['long_gaps'] += 1
            return
        self.counts['state_gaps'] += missing
        self.mpc.hold(self._next_cmd if self.gap_fill == 'plan' else None)
        for _ in range(missing - 1):
            self.mpc.hold()

    def _publish_next(self, stamp) -> None:
        """Publish the plan's move for the sample after the state stamped ``stamp``."""
        self._next_cmd = None
        if self.next_pub is None or not self.context.ok() or self.shut_down:
            return
        self._next_cmd = cmd = self.mpc.planned_next()
        if self.next_pub.get_subscription_count() == 0:
            return          # the simulated plant: nothing reads it, no message to build
        msg = self._next_msg
        msg.header.stamp = Time(nanoseconds=Time.from_msg(stamp).nanoseconds +
                                int(round(self.T * 1e9))).to_msg()
        msg.twist.linear.x, msg.twist.angular.z = float(cmd[0]), float(cmd[1])
        self.next_pub.publish(msg)
