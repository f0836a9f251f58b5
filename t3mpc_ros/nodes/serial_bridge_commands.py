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
* **One delay for every command** (``delay_target``, issue 23).  The bridge's 50 Hz cycle
  runs on its own clock, so a command that came a few milliseconds after its state acted
  a sample earlier than one that came later, and the share of each changed from run to
  run with the cycle's phase (measured: 1:625 2:170 in one run, 2:954 in another), while
  the controller compensates one delay.  With a target D (or -1, auto: the 90th
  percentile of the delays the commands would have had at the first cycle after they
  came) each command is held until the cycle whose frame acts at its state's tick +
  ``delay_pose_lead`` + D, and the plan's next move one tick later; a command that comes
  too late for it goes at once (its delay is above the target, in the histogram).  0
  sends the newest command at each cycle.  When the target changes (auto: first known, or
  moved by the recent delays), /diagnostics carries it at once.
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
from typing import Dict, Optional, Tuple

from geometry_msgs.msg import TwistStamped
from rclpy.time import Time

from t3mpc_ros.core.delay import AUTO
from t3mpc_ros.core.plants import chained_to_unicycle_inputs

#: A planned move is the next one of the newest command when its stamp is the command's plus
#: one period within this [ns] (both come from the same state stamp).
_STAMP_SLACK_NS = 1_000_000
#: Holding: each frame is written when its end reaches the robot between these [s] before
#: the tick it acts at.  The lower bound is the robot's margin: the emulator reads its port
#: every 2 ms, and the firmware on a simulated ATmega328P reads nothing within 3 ms of its
#: tick and verifies a command in 3.2-4.3 ms, so a frame must land 6 ms before the tick to
#: act at it (measured with a probe sweeping the phase, firmware/README.md).  The window is
#: wider than the bridge's poll period (5 ms), so that every tick gets its frame.
PACE_WINDOW = (0.008, 0.016)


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
        # Holding (delay_target): robot tick it is planned to act at -> (v, omega, arrival,
        # the state's tick or None for a next move), and the one the robot has now.
        self._plans: Dict[int, Tuple[float, float, float, Optional[int]]] = {}
        self._held: Optional[Tuple[float, float, float, Optional[int]]] = None
        self._held_new = False          # the held entry was chosen this cycle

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
            self._plan(self._command, stamp_ns, 0)

    def _on_cmd_vel_next(self, msg: TwistStamped) -> None:
        v, w = msg.twist.linear.x, msg.twist.angular.z
        if not (math.isfinite(v) and math.isfinite(w)):
            self.counts['bad_commands'] += 1
            self._next = None
            return
        stamp_ns = Time.from_msg(msg.header.stamp).nanoseconds
        self._next = (v, w, time.monotonic(), stamp_ns)
        if self._fill_gaps:
            self._plan(self._next, stamp_ns - self._period_ns, 1)

    def _target(self) -> Optional[int]:
        """Return the delay commands are held to [samples], or None (no holding now)."""
        if self.control_input:
            return None
        target = self.params.values['delay_target']
        if target == AUTO:
            target = self.delay_meter.target
        return target or None

    def _plan(self, entry, stamp_ns: int, lead: int) -> None:
        """
        Plan a command (``lead`` 0) or a next move (1) answering the state stamped ``stamp_ns``.

        Without a target (or a stamp not of ours: a watchdog stop) nothing is planned and
        the cycles send the newest command.  A command's earliest delay (what it would have
        at the next cycle) feeds the auto target.
        """
        meter = self.delay_meter
        state_tick = meter.tick_of(stamp_ns)
        if state_tick is None:
            if lead == 0:
                meter.command(stamp_ns)       # counted as an unknown stamp
                if self._held is not None:
                    # Not an answer to a state: a stop (the controller's watchdog) goes at
                    # once, and replaces every plan.
                    self._plans.clear()
                    self._held = (entry[0], entry[1], entry[2], -1)
            return
        if lead == 0:
            now = time.monotonic()
            cycle = now if self._paced() or self._sent_at is None else \
                max(now, self._sent_at + self._period)
            earliest = meter.act_tick(cycle + PACE_WINDOW[0], self._command_air)
            if earliest is not None:
                meter.offered(earliest - meter.pose_lead - state_tick)
        target = self._target()
        if target != meter.holding:
            meter.holding = target
            # The controller and the estimator compensate the delay the commands are held
            # to (delay_auto on /diagnostics): at once, not at the next 1 Hz report, or for
            # up to a second the commands act at one delay while both assume another
            # (measured: a change 3 -> 2 at start-up, x2 0.038 after settling).
            self._report()
        if target is None:
            if lead == 0:
                meter.command(stamp_ns)       # measured at its first frame (meter.sent)
            return
        tick = state_tick + meter.pose_lead + target + lead
        if lead == 0 or tick not in self._plans:       # a command wins over a move
            self._plans[tick] = (entry[0], entry[1], entry[2], state_tick if lead == 0 else None)

    def _paced(self) -> bool:
        """Tell whether frames are paced to the robot's ticks (holding, its ticks placed)."""
        return self._target() is not None and self.delay_meter.act_tick(0.0, 0.0) is not None

    def _pace_due(self, now: float) -> Optional[int]:
        """
        Return the tick a frame written now acts at when it is time to write it, else None.

        Paced (holding): one frame per robot tick, written when it reaches the robot within
        ``PACE_WINDOW`` before the tick, so that the tick a frame acts at is never a
        matter of a millisecond (a free-running 50 Hz cycle sat wherever it started).
        """
        low, high = PACE_WINDOW
        arrival = now + self._command_air
        tick = self.delay_meter.act_tick(now + low, self._command_air)
        if tick is None or tick == self._paced_tick:
            return None
        margin = self.delay_meter.tick_time(tick) - arrival
        return tick if margin < high else None

    def _due(self, now: float) -> Optional[Tuple[float, float, float, Optional[int]]]:
        """
        Return the entry for the frame written now (holding), or None when not holding.

        The one planned for the tick the frame acts at, else the newest planned before it
        (late: it goes at once), else the one the robot has (hold it one cycle more).
        """
        if self._target() is None:
            self._plans.clear()
            return None
        tick = self.delay_meter.act_tick(now + PACE_WINDOW[0], self._command_air)
        if tick is None:
            return None
        due = [t for t in self._plans if t <= tick]
        self._held_new = bool(due)
        if due:
            chosen = max(due)
            self._held = self._plans[chosen]
            for t in due:
                if t < chosen and self._plans[t][3] is not None:
                    self.delay_meter.superseded += 1
                del self._plans[t]
        return self._held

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
            held = self._due(now)
            if held is not None:
                if now - held[2] > self.params.values['command_timeout']:
                    return 0.0, 0.0, True, 'stale'
                self._choice = 'held'
                return held[0], held[1], False, ''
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

    def _carried(self, written: float) -> None:
        """Take note that a frame written at ``written`` carried the cycle's command."""
        if self._choice == 'held':
            if self._held_new:
                self._held_new = False
                if self._held[3] is None:
                    self.counts['planned_moves_sent'] += 1
                elif self._held[3] >= 0:
                    self.delay_meter.applied(self._held[3], written, self._command_air)
        elif self._choice == 'next':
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
