"""
``plant``: the simulated robot (chained, paper three-input or unicycle) with unknown F and d.

Publishes ``state`` (geometry_msgs/Vector3Stamped, the chained state), ``truth`` (F + d and
the input integrated over the sample that led to the state, for evaluation), ``odom``
(nav_msgs/Odometry, unicycle only) and, in lockstep mode, ``/clock``.
Consumes ``control`` (geometry_msgs/Vector3Stamped: u1, u2, u3) for the chained and paper
plants and ``cmd_vel`` (TwistStamped, or Twist with ``cmd_vel_stamped: false``) for the
unicycle.  See docs/graph.md for the lockstep protocol.

Lockstep (``lockstep: true``): the plant owns ``/clock``; it holds sample k until the command
stamped t_k arrives, then integrates one sample and publishes k + 1.  Real time: a wall-clock
timer at 1/T integrates with the newest command, or with zero when the newest command is
older than ``command_timeout`` (a stale command must never keep a robot moving), on a
wall-clock grid: state k is stamped t_0 + k T, and a late tick integrates every sample
that has passed (``late_samples``), as a robot keeps moving while a computer stalls.  In real
time the plant also counts, once commands answer its states (they carry the stamp of the
state they answer), the samples integrated without the command for the state published
before (``missed_commands``: it came too late, or never).  Its status on /diagnostics
counts the messages published per topic, re-sends included (and a last one at shutdown has
the final counts).

Drive limits (``drive.a_max``, ``drive.alpha_max``; 0 = none, the default): the simulated
drive moves v and omega at most that much per second from the input applied over the
sample before, whatever it is sent, as a robot's drive does (ros2_control's
diff_drive_controller has the same limiter).  Real time needs it: a command that comes late
leaves the one before applied for one more sample, and the next one then jumps two of the
controller's steps.  A stop (the controller's watchdog, its shutdown zero, this node's
timeout zero) is then a ramp at those limits too.  The status counts the samples the limiter
moved (``drive_limited``) and the largest change it removed.
"""

import math
import time

from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from t3mpc_ros.core.delay import MAX_DELAY
from t3mpc_ros.core.plants import (Disturbance, DriveLimiter, make_plant, PLANT_MODELS,
                                   UnknownDynamics)
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, LogThrottle,
                                    PublishCounts, QOS_DATA, run_node)
from t3mpc_ros.nodes.layouts import TRUTH_LABELS, truth_message
from t3mpc_ros.nodes.messages import MultiArrayBuffer
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec, reason_from
from t3mpc_ros.nodes.scenario_params import parse_sinusoids, parse_terms, plant_settings
from t3mpc_ros.nodes.startup import destroy_on_failure

RESEND_PERIOD = 0.5     # [s, wall] re-send the held sample while waiting for a command
CATCH_UP_SAMPLES = 50   # real time: most samples one late tick integrates (1 s)
MATCH_GRACE_SEC = 2.0   # [s, wall] longest wait for known readers to match before sample 0
# [s, wall] lockstep: how often the readers are checked until sample 0 is out (then the
# check stops); at RESEND_PERIOD the start waited up to 0.5 s after the last reader matched.
START_CHECK_SEC = 0.02


def _x0_reason(value):
    if len(value) != 3 or not all(math.isfinite(v) for v in value):
        return 'x0 must be 3 finite numbers (chained z0, or pose x [m], y [m], theta [rad])'
    return None


SPECS = [
    ParamSpec('model', 'chained', 'plant model: chained (two inputs, eq. 1/21), paper '
              '(three inputs, ERRATA section 2) or unicycle (pose x, y, theta; inputs v, '
              'omega)', choices=PLANT_MODELS, read_only=True),
    ParamSpec('T', 0.02, 'sample time', range=(1e-4, 1.0), unit='s', read_only=True),
    ParamSpec('substeps', 4, 'RK4 sub-steps per sample (inputs held)', range=(1, 1000),
              read_only=True),
    ParamSpec('x0', [0.0, 0.0, 0.0], 'initial chained state z0, or initial pose (x, y, '
              'theta) for the unicycle', validator=_x0_reason, read_only=True),
    ParamSpec('theta_limit_deg', 80.0, 'unicycle: |theta| beyond this stops the run (the '
              'chained map needs |theta| < 90 deg)', range=(1.0, 89.0), unit='deg',
              read_only=True),
    ParamSpec('F.terms', '', 'unknown dynamics F(z) as "kind coef i [j]; ..." with kind '
              'const|linear|sin|cos|square|prod (e.g. "sin 0.5 1; prod 0.3 2 3")',
              validator=reason_from(parse_terms)),
    ParamSpec('d.constant', 0.0, 'constant part of the perturbation d(t)', range=(-100.0, 100.0)),
    ParamSpec('d.sinusoids', '', 'sinusoids of d(t) as "amplitude frequency_hz phase_rad; ..."',
              validator=reason_from(parse_sinusoids)),
    ParamSpec('d.noise_std', 0.0, 'std of white noise in d, held over each sample',
              range=(0.0, 100.0)),
    ParamSpec('d.seed', 0, 'seed of the noise in d', range=(0, 2 ** 31 - 1)),
    ParamSpec('input_delay', 0, 'samples from a command to the sample it first acts over '
              "(the radio path's delay, reproduced deterministically: core.delay.InputDelay); "
              "0 = none.  The delay comes before the drive's limits, as the radio comes "
              "before the robot's drive", range=(0, MAX_DELAY), read_only=True),
    ParamSpec('input_delay_jitter', 0, 'extra delay per command, drawn uniformly from 0 to '
              'this many samples (seeded; commands stay in order, and one overtaken within '
              'its sample never acts)', range=(0, MAX_DELAY), read_only=True),
    ParamSpec('input_delay_seed', 0, 'seed of the delay jitter', range=(0, 2 ** 31 - 1),
              read_only=True),
    ParamSpec('lockstep', False, 'own /clock and advance one sample per command (use with '
              'use_sim_time on the other nodes)', read_only=True),
    ParamSpec('wait_subscribers', 0, 'hold sample 0 (lockstep) or the start of the clock (real '
              'time) until state has this many subscribers, matched (bringup sets it so that '
              'no node, monitor or recorder misses a sample)',
              range=(0, 1000), read_only=True),
    ParamSpec('wait_command', False, 'real time: hold the start of the clock, as '
              'wait_subscribers does, until a first command (control, or cmd_vel for the '
              'unicycle) has come in: a reliable reader delivers in order, so commands a '
              'controller sent before our reader matched its writer hold back every later one '
              'until DDS repairs the gap (seen: the first four answers in one burst after tick '
              '5, and the controller then planned from speeds the robot never had).  bringup '
              'sets it (the controller sends zero commands while it waits for its inputs)',
              read_only=True),
    ParamSpec('duration', 0.0, 'stop stepping after this simulated time (0 = never)',
              range=(0.0, 1.0e6), unit='s'),
    ParamSpec('command_timeout', 0.1, 'real time: a command older than this is replaced by '
              'zero', range=(0.001, 10.0), unit='s'),
    ParamSpec('cmd_vel_stamped', True, 'unicycle: cmd_vel is TwistStamped (Jazzy '
              'ros2_control default) rather than Twist', read_only=True),
    ParamSpec('frame_id', 'odom', 'frame of odom and state', read_only=True),
    ParamSpec('drive.a_max', 0.0, "the drive's own limit on |dv/dt| (as diff_drive_controller's "
              "speed limiter): each sample's v moves at most a_max T from the one before, "
              "whatever was commanded (a late command, a stop, the timeout's zero); counted as "
              'drive_limited.  0 = none (chained and unicycle models; bringup sets the '
              "scenario's robot limits in real time)", range=(0.0, 1000.0), unit='m/s^2',
              read_only=True),
    ParamSpec('drive.alpha_max', 0.0, "the drive's own limit on |domega/dt|, as drive.a_max; "
              '0 = none', range=(0.0, 1000.0), unit='rad/s^2', read_only=True),
]


def _cross_check(values):
    reason = reason_from(plant_settings)(values)
    if reason is None and values['model'] == 'paper' and \
            (values['drive.a_max'] > 0.0 or values['drive.alpha_max'] > 0.0):
        reason = ("drive.a_max and drive.alpha_max limit a robot's (v, omega): they need "
                  'model chained or unicycle, not paper (set them to 0)')
    return reason


class PlantNode(FinalStatus, Node):
    """
    The simulated plant.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node (context, parameter_overrides, cli_args, ...).
    """

    @destroy_on_failure
    def __init__(self, node_name: str = 'plant', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=_cross_check)
        values = self.params.values
        self.settings = plant_settings(values)
        self.plant = make_plant(self.settings)
        self.T = self.settings.T
        self.lockstep = bool(values['lockstep'])
        self.unicycle = self.settings.model == 'unicycle'
        self.publish_counts = PublishCounts(self)
        create = self.publish_counts.create_publisher
        self.state_pub = create(Vector3Stamped, 'state', QOS_DATA)
        self.truth_pub = create(Float64MultiArray, 'truth', QOS_DATA)
        self.odom_pub = create(Odometry, 'odom', QOS_DATA) if self.unicycle else None
        self.clock_pub = create(ClockMsg, '/clock', 10) if self.lockstep else None
        self._truth_buffer = MultiArrayBuffer(TRUTH_LABELS)
        # The input integrated over the last sample (sent with ``truth``: what the robot
        # got, a late command held, a watchdog stop or our own timeout's zero included).
        self._applied = np.zeros(3)
        self.drive = DriveLimiter(self.T, values['drive.a_max'], values['drive.alpha_max'],
                                  chained=not self.unicycle)
        self._state_msg = Vector3Stamped()
        self._state_msg.header.frame_id = 'chained'
        self._odom_msg = Odometry()
        self._odom_msg.child_frame_id = 'base_link'
        self._data_publishers = [pub for pub in (self.state_pub, self.truth_pub, self.odom_pub,
                                                 self.clock_pub) if pub is not None]
        self._ready_since = None      # wall time at which state first had its subscribers
        self._told_wait = False       # the wait for a first command was logged
        if self.unicycle:
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self._command_sub = self.create_subscription(kind, 'cmd_vel', self._on_cmd_vel,
                                                         QOS_DATA)
        else:
            self._command_sub = self.create_subscription(Vector3Stamped, 'control',
                                                         self._on_control, QOS_DATA)
        self.diagnostics = Diagnostics(self, 'plant')
        self.throttled = LogThrottle(self.get_logger())
        self.commands = 0
        self.stale = 0
        self.missed = 0               # real time: samples without the answer to the last state
        self.late_samples = 0         # real time: samples integrated by a late tick
        self.grid_shifts = 0          # real time: the grid moved back onto the timer's phase
        self._grid_t0 = None          # real time: wall time of sample 0 [ns]
        self._period = int(round(self.T * 1e9))
        self.answered = 0             # real time: samples with it
        self._state_ns = None         # real time: stamp of the last state published [ns]
        self.finished = False
        self._last = None            # (u, receive time) of the newest command
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.started = not self.lockstep and values['wait_subscribers'] == 0 and \
            not values['wait_command']
        if self.lockstep:
            self._start_if_ready()
            self.create_timer(RESEND_PERIOD, self._resend, clock=wall)
            self._start_check = self.create_timer(START_CHECK_SEC, self._check_start,
                                                  clock=wall)
        else:
            self.create_timer(self.T, self._realtime_step, clock=wall)
        self.create_timer(1.0, self._report, clock=wall)

    # ------------------------------------------------------------------ helpers
    def _stamp_time(self):
        if self.lockstep:
            return Time(nanoseconds=int(round(self.plant.k * self.T * 1e9)))
        # Real time: sample k was taken at t_0 + k T on the plant's own wall-clock grid.
        return Time(nanoseconds=self._grid_t0 + self.plant.k * self._period)

    def _publish_sample(self):
        """Publish /clock (lockstep), state, truth and odom for the current sample."""
        if not self.context.ok():      # shutting down (SIGINT arrived during a callback)
            return
        now = self._stamp_time()
        self._state_ns = now.nanoseconds
        if self.clock_pub is not None:
            self.clock_pub.publish(ClockMsg(clock=now.to_msg()))
        z = self.plant.chained_state
        msg = self._state_msg           # refilled: publish serializes at once
        msg.header.stamp = now.to_msg()
        vector = msg.vector
        vector.x, vector.y, vector.z = float(z[0]), float(z[1]), float(z[2])
        self.state_pub.publish(msg)
        self.truth_pub.publish(truth_message(self.plant.k, now.nanoseconds * 1e-9,
                                             self.plant.truth(), self._applied,
                                             self._truth_buffer))
        if self.odom_pub is not None:
            self._publish_odom(now)

    def _publish_odom(self, now):
        x, y, theta = self.plant.state
        odom = self._odom_msg           # refilled (an Odometry is costly to build)
        odom.header.stamp = now.to_msg()
        odom.header.frame_id = self.params.values['frame_id']
        pose = odom.pose.pose
        pose.position.x = float(x)
        pose.position.y = float(y)
        pose.orientation.z = math.sin(theta / 2.0)
        pose.orientation.w = math.cos(theta / 2.0)
        # The speeds the robot had over the last sample (after the drive's limits, a held
        # command or a timeout's zero), not the newest command.
        twist = odom.twist.twist
        twist.linear.x = float(self._applied[0])
        twist.angular.z = float(self._applied[1])
        self.odom_pub.publish(odom)

    def _done(self):
        duration = self.params.values['duration']
        return duration > 0.0 and self.plant.k * self.T >= duration - 1e-9

    def _apply_changes(self):
        """At a sample boundary: swap in accepted changes of the unknown F and d."""
        if any(name.startswith(('F.', 'd.')) for name in self.params.apply_pending()):
            self.settings = plant_settings(self.params.values)
            self.plant.settings = self.settings
            self.plant.F = UnknownDynamics(self.settings.F)
            self.plant.d = Disturbance(self.settings.d, self.settings.T)

    def _advance(self, u, samples=1, publish=True):
        """Integrate ``samples`` samples with u held, then publish the newest sample."""
        self._apply_changes()
        u = np.asarray(u, float)
        for _ in range(samples):
            applied = self.plant.delay(u) if self.plant.delay.active else u
            if self.drive.active:      # tan(theta) for the chained map (not for a unicycle)
                applied = self.drive(u, self.plant.chained_state[1] if self.drive.chained
                                     else 0.0)
            step = self.plant.step(applied, delayed=True)
            self._applied[:] = 0.0
            self._applied[:applied.size] = applied
            if not step.ok:
                self.finished = True
                self.get_logger().error('plant stopped at t = {:.2f} s: {}'.format(
                    step.t, step.status))
            if self._done():
                self.finished = True
            if self.finished:
                break
        if publish:
            self._publish_sample()

    def _accept(self, u, stamp):
        """Handle a command (u, its header stamp or None for an unstamped Twist)."""
        u = np.asarray(u, float)
        if not np.isfinite(u).all():
            self.stale += 1
            self.throttled.log('nonfinite_command', 1.0, 'error',
                               'non-finite command {} ignored'.format(u.tolist()))
            return
        self.commands += 1
        self._last = (u, self.get_clock().now(),
                      None if stamp is None else Time.from_msg(stamp).nanoseconds)
        if self.lockstep and self.started and not self.finished:
            if stamp is None:
                self.throttled.log('unstamped_command', 1.0, 'error',
                                   'lockstep needs stamped commands (TwistStamped)')
                return
            k = int(round(Time.from_msg(stamp).nanoseconds * 1e-9 / self.T))
            if k == self.plant.k:
                self._advance(u)

    def _on_control(self, msg: Vector3Stamped):
        n = self.plant.n_inputs
        u = [msg.vector.x, msg.vector.y, msg.vector.z][:n]
        self._accept(u, msg.header.stamp)

    def _on_cmd_vel(self, msg):
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        stamp = msg.header.stamp if isinstance(msg, TwistStamped) else None
        self._accept([twist.linear.x, twist.angular.z], stamp)

    def _start_if_ready(self):
        """
        Start once ``state`` has its subscribers and they have matched.

        Lockstep: publish sample 0 then.  Real time: the wall-clock grid starts at the next
        tick, so no reader misses the first states (bringup's monitor measures the run
        from them; a real robot has no such wait, and ``wait_subscribers: 0`` starts at
        once).

        Reliable, volatile topics lose a sample to a reader that matches after it was sent,
        and each of our writers matches each reader on its own: a recorder already matched
        on ``state`` may not yet be on ``truth`` or ``/clock`` (seen once as a bag short of
        sample 0 on a loaded machine).  So we also wait until every reader the graph knows
        on each topic we publish has matched our writer; a reader that can never match (a
        QoS it is incompatible with) holds us at most MATCH_GRACE_SEC, then a warning.
        """
        wanted = self.params.values['wait_subscribers']
        if self.state_pub.get_subscription_count() < wanted:
            return
        if self.params.values['wait_command'] and not self.lockstep and self._last is None:
            if not self._told_wait:
                self._told_wait = True
                self.get_logger().info('waiting for a first command on {} before the clock '
                                       'starts (wait_command)'.format(
                                           self._command_sub.topic_name))
            return
        now = time.monotonic()
        if self._ready_since is None:
            self._ready_since = now
        unmatched = [pub.topic_name for pub in self._data_publishers
                     if pub.get_subscription_count() < self.count_subscribers(pub.topic_name)]
        if unmatched:
            if now - self._ready_since < MATCH_GRACE_SEC:
                return
            self.get_logger().warning('starting with readers not yet matched on {}'.format(
                ', '.join(unmatched)))
        self.started = True
        if self.lockstep:
            self._publish_sample()

    def _check_start(self):
        if not self.started:
            self._start_if_ready()
        if self.started:
            self._start_check.cancel()

    def _resend(self):
        if not self.started:
            self._start_if_ready()
        elif not self.finished:
            self._publish_sample()

    def _realtime_step(self):
        """
        Integrate up to now on the wall-clock grid with the newest command; publish the state.

        A robot keeps moving while this process is descheduled: a tick that comes late
        integrates every sample that has passed (at most CATCH_UP_SAMPLES), with the newest
        command while it is younger than command_timeout and zero after, as the robot
        would; the simulated time stays on the wall clock that the reference runs on.
        Only the newest state is published.
        """
        if self.finished:
            return
        if not self.started:
            self._start_if_ready()
            if not self.started:
                return
        now = self.get_clock().now().nanoseconds
        if self._grid_t0 is None:
            self._grid_t0 = now - self._period        # this tick ends sample 0 -> 1
        # Samples passed by now, to the nearest (timer jitter moves a tick either way).
        due = (now - self._grid_t0 + self._period // 2) // self._period - self.plant.k
        if due < 1:
            return          # a burst of missed ticks (the executor catching up): done
        if due > 1:
            self.late_samples += due - 1
        # Never a state stamped in the future: a tick that comes before its sample's time
        # (the first tick was late, and the timer keeps its own phase: the grid was then
        # anchored half a period off; seen in a per-robot process, latencies of -5 ms)
        # moves the grid back onto the timer's phase, once.
        ahead = self._grid_t0 + (self.plant.k + due) * self._period - now
        if ahead > 0:
            self._grid_t0 -= ahead
            self.grid_shifts += 1
        samples = min(due, CATCH_UP_SAMPLES)
        timeout_ns = self.params.values['command_timeout'] * 1e9
        held = 0            # samples (of those passed) for which the newest command holds
        if self._last is not None:
            # The robot applies the command until its own timeout, then stops: sample j of
            # those passed starts at t_0 + (k + j) T.
            start = self._grid_t0 + self.plant.k * self._period
            age = start - self._last[1].nanoseconds
            held = min(samples, max(0, int((timeout_ns - age) // self._period) + 1))
            if held < samples:
                self.stale += 1
            if self._last[2] is not None and self._state_ns is not None:
                if self._last[2] == self._state_ns:
                    self.answered += 1
                elif self.answered:
                    self.missed += 1
        if held:
            self._advance(self._last[0], held, publish=held == samples)
        if held < samples:
            self._advance(np.zeros(self.plant.n_inputs), samples - held)

    def _report(self, final=False):
        values = {'sample': self.plant.k, 'time_s': round(self.plant.t, 4),
                  'commands': self.commands, 'stale_or_bad_commands': self.stale,
                  'model': self.settings.model}
        if self.drive.active:
            values.update({'drive_limited': self.drive.limited,
                           'drive_max_excess_v': round(self.drive.max_excess[0], 6),
                           'drive_max_excess_omega': round(self.drive.max_excess[1], 6)})
        if not self.lockstep:
            values.update({'answered_commands': self.answered,
                           'missed_commands': self.missed, 'late_samples': self.late_samples,
                           'grid_shifts': self.grid_shifts})
        values.update(self.publish_counts.values())
        values[FINAL_KEY] = final
        # The last status (at shutdown) of a plant stopped before its end says so.
        message = 'finished' if self.finished else 'stopped' if final else 'running'
        self.diagnostics.publish('simulation', 'OK' if not self.finished else 'WARN', message,
                                 values)


def main(args=None):
    """Run the plant node (``ros2 run t3mpc_ros plant``)."""
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('plant', SPECS, args) or run_node(PlantNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
