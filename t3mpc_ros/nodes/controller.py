"""
``controller``: the constrained MPC (paper mode or robot mode) at T = 0.02 s.

Subscribes ``state``, ``reference``, ``reference_preview`` and ``estimate``; publishes
``control`` (geometry_msgs/Vector3Stamped: the chained inputs u1, u2, u3 applied, u3 = 0 for
a two-input plant) and, in robot mode, ``cmd_vel`` (TwistStamped by default, Twist with
``cmd_vel_stamped: false``).  Diagnostics on /diagnostics at 1 Hz: solver status counts,
compute time per step (median, p99 and max over the last 500 steps), deadline misses
(compute > T), fallbacks, rejected inputs, watchdog trips and the messages published per
topic.  In robot mode also the hard cases the core detects (core.robot_mpc, "Hard cases"):
the standstill with a lateral offset (Brockett's condition: a smooth MPC at rest would
output zero forever), the manoeuvres run against it, and kinematically infeasible
references.  The status is WARN, with a message naming the condition, when at the last
step or at any step since the previous status a manoeuvre ran, the manoeuvres had given up
(the robot at rest off the goal and no attempts left: never silent), or the reference was
infeasible; each also gives a throttled warning in the log.  In paper mode the status
counts the steps whose plan had to exceed the soft output bounds (``output_softened``,
WARN when it grew since the previous status) and the largest change the bounds made to the
QP's own first move (``max_clip``).

Lockstep (use_sim_time): the command for sample k is computed as soon as state, reference,
preview and estimate for k are all in (paired by stamp), as the offline loop does.
Real time: a timer at 1/T uses the newest inputs; when any of them is older than
``input_timeout`` (or was never received) the watchdog publishes a zero command and a WARN
diagnostic, never the last command.  A non-finite command is never published: it is
replaced by zero and counted.  On shutdown (SIGINT/SIGTERM) a real-time controller
publishes one zero command, and every controller a last status with its final counters.
"""

import time

from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray

from t3mpc_ros.core.mpc_paper import PaperMPC, PaperMPCSettings
from t3mpc_ros.core.plants import PLANT_MODELS
from t3mpc_ros.core.robot_mpc import command_to_chained, RobotMPC, RobotMPCSettings
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, PublishCounts,
                                    QOS_DATA, run_node)
from t3mpc_ros.nodes.layouts import parse_estimate, parse_preview
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec, reason_from
from t3mpc_ros.nodes.scenario_params import (paper_mpc_settings, robot_mpc_settings,
                                             settings_specs)

INPUTS = ('state', 'reference', 'reference_preview', 'estimate')
MAX_PENDING = 200
LOG_THROTTLE_SEC = 5.0   # [s] between repeated warnings of one hard case in the log

SPECS = [
    ParamSpec('model', 'paper', 'controller: paper (feedback linearization (22) + delta-u QP, '
              'three inputs) or robot (LTV MPC on the two-input chained kinematics)',
              choices=('paper', 'robot'), read_only=True),
    ParamSpec('plant_model', 'paper', 'what is driven: paper (three inputs), chained (two '
              'inputs; paper mode then applies (22)) or unicycle (robot mode, cmd_vel)',
              choices=PLANT_MODELS, read_only=True),
    ParamSpec('input_timeout', 0.1, 'real time: an input older than this trips the watchdog '
              '(zero command)', range=(0.001, 10.0), unit='s'),
    ParamSpec('cmd_vel_stamped', True, 'publish cmd_vel as TwistStamped (Jazzy ros2_control '
              'default) rather than Twist', read_only=True),
] + settings_specs(PaperMPCSettings, 'mpc', read_only=('T', 'ny', 'nu', 'discretization')) + \
    settings_specs(RobotMPCSettings, 'robot_mpc', read_only=('T', 'horizon'))


class ControllerNode(FinalStatus, Node):
    """
    The MPC controller.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node.
    """

    def __init__(self, node_name: str = 'controller', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=self._cross_check)
        values = self.params.values
        self.model = values['model']
        self.plant_model = values['plant_model']
        self._build()
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.publish_counts = PublishCounts(self)
        create = self.publish_counts.create_publisher
        self.control_pub = create(Vector3Stamped, 'control', QOS_DATA)
        self.cmd_pub = None
        if self.model == 'robot':
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self.cmd_pub = create(kind, 'cmd_vel', QOS_DATA)
        self.create_subscription(Vector3Stamped, 'state', self._on_state, QOS_DATA)
        self.create_subscription(Vector3Stamped, 'reference', self._on_reference, QOS_DATA)
        self.create_subscription(Float64MultiArray, 'reference_preview', self._on_preview,
                                 QOS_DATA)
        self.create_subscription(Float64MultiArray, 'estimate', self._on_estimate, QOS_DATA)
        self.diagnostics = Diagnostics(self, 'controller')
        self.pending = {name: {} for name in INPUTS}     # lockstep: k -> payload
        self.latest = dict.fromkeys(INPUTS)    # real time: (payload, receive time)
        self.done_k = -1
        self.last_command = None
        self.counts = {'steps': 0, 'watchdog': 0, 'deadline_misses': 0, 'nonfinite_out': 0,
                       'bad_messages': 0}
        self.compute = []
        self.watchdog_tripped = False
        self.last_status = ''
        # Robot mode: the hard cases of the last step (core RobotStep flags), the largest
        # kinematic residual of a reference seen, and the core counters at the last status
        # (a condition that came and went between two statuses still gives a WARN).
        self.hard_case = {'standstill': False, 'manoeuvre': False, 'infeasible': False,
                          'residual': 0.0}
        self.residual_max = 0.0
        self.residual_window = 0.0   # the largest since the previous status
        self.reported = {'standstill': 0, 'manoeuvres': 0, 'infeasible_reference': 0}
        self.last_unreachable = None     # heading of a refused goal since the last status
        self.reported_softened = 0   # paper mode: MPCCounters.softened at the last status
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        if not self.lockstep:
            self.create_timer(self.T, self._on_timer)
        self.create_timer(1.0, self._report, clock=wall)

    # ------------------------------------------------------------- settings
    def _cross_check(self, proposed):
        if proposed['model'] == 'paper' and proposed['plant_model'] == 'unicycle':
            return 'plant_model unicycle needs model robot (paper mode has no cmd_vel)'
        if proposed['model'] == 'robot' and proposed['plant_model'] == 'paper':
            return 'plant_model paper (three inputs) needs model paper'
        build = paper_mpc_settings if proposed['model'] == 'paper' else robot_mpc_settings
        return reason_from(build)(proposed)

    def _build(self):
        """(Re)build the MPC from the current parameter values."""
        values = self.params.values
        old = getattr(self, 'mpc', None)
        if self.model == 'paper':
            settings = paper_mpc_settings(values)
            self.mpc = PaperMPC(settings)
            if old is not None:
                self.mpc.reset(old.v_prev)
            self.n = settings.ny
        else:
            settings = robot_mpc_settings(values)
            # Keep the command in force: a fresh MPC assumes the robot at rest, and its
            # rate limits would brake a moving robot at once (|dv| up to v_max in one step).
            self.mpc = RobotMPC(settings)
            if old is not None:
                self.mpc.reset(old.cmd_prev)
            self.n = settings.horizon
        if old is not None:
            # The diagnostics' counters are the run's, not the latest MPC's: a run-time
            # parameter change must not reset the fallbacks reported so far.
            self.mpc.counters = old.counters
        self.T = settings.T

    # ------------------------------------------------------------- messages
    def _k(self, t):
        return int(round(t / self.T))

    def _store(self, name, k, payload):
        if self.lockstep:
            table = self.pending[name]
            table[k] = payload
            while len(table) > MAX_PENDING:
                del table[min(table)]
            self._try_lockstep(k)
        else:
            self.latest[name] = (payload, self.get_clock().now())

    @staticmethod
    def _vector(msg):
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z], float)

    def _on_state(self, msg):
        t = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9
        self._store('state', self._k(t), (self._vector(msg), msg.header.stamp))

    def _on_reference(self, msg):
        t = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9
        self._store('reference', self._k(t), self._vector(msg))

    def _on_preview(self, msg):
        try:
            k, _, preview, inputs = parse_preview(msg)
        except ValueError as err:
            self._bad('reference_preview', err)
            return
        if preview.shape[0] < self.n:
            self._bad('reference_preview', 'has {} samples, the horizon needs {}'.format(
                preview.shape[0], self.n))
            return
        self._store('reference_preview', k, (preview[:self.n],
                                             None if inputs is None else inputs[:self.n]))

    def _on_estimate(self, msg):
        try:
            k, _, fhat, grad = parse_estimate(msg)
        except ValueError as err:
            self._bad('estimate', err)
            return
        self._store('estimate', k, (fhat, grad))

    def _bad(self, topic, reason):
        self.counts['bad_messages'] += 1
        self.get_logger().warning('dropped an invalid {} message: {}'.format(topic, reason),
                                  throttle_duration_sec=1.0)

    # ---------------------------------------------------------------- steps
    def _try_lockstep(self, k):
        if k == self.done_k and self.last_command is not None:
            self._publish(*self.last_command)     # the plant re-sent sample k: answer again
            return
        if k < self.done_k or not all(k in self.pending[name] for name in INPUTS):
            return
        payload = {name: self.pending[name].pop(k) for name in INPUTS}
        for table in self.pending.values():
            for old in [j for j in table if j <= k]:
                del table[old]
        self.done_k = k
        z, stamp = payload['state']
        self._step(z, payload['reference_preview'], payload['estimate'], stamp)

    def _on_timer(self):
        # The step boundary: apply staged changes here, not only in _step, so that a change
        # to input_timeout also reaches a controller whose watchdog holds the command.
        self._apply_changes()
        now = self.get_clock().now()
        timeout = self.params.values['input_timeout']
        stale = [name for name, item in self.latest.items()
                 if item is None or (now - item[1]).nanoseconds * 1e-9 > timeout]
        if stale:
            self._zero(now.to_msg(), 'stale input: ' + ', '.join(stale))
            return
        if self.watchdog_tripped:
            self.get_logger().info('inputs fresh again; control resumes')
            self.watchdog_tripped = False
        z, _ = self.latest['state'][0]
        self._step(z, self.latest['reference_preview'][0], self.latest['estimate'][0],
                   now.to_msg())

    def _zero(self, stamp, reason):
        """Watchdog: publish a zero command and forget the plan (we really sent zero)."""
        self.counts['watchdog'] += 1
        if not self.watchdog_tripped:
            self.get_logger().warning('watchdog: {}; publishing zero commands'.format(reason))
        self.watchdog_tripped = True
        self.last_status = 'watchdog: ' + reason
        self.mpc.reset()
        # The reset forgot any manoeuvre: the last step's hard cases no longer hold.
        self.hard_case = dict(self.hard_case, standstill=False, manoeuvre=False,
                              infeasible=False)
        self._publish(np.zeros(3), np.zeros(2), stamp)

    def _apply_changes(self):
        """Apply accepted parameter changes (at a step boundary), rebuilding the MPC."""
        if self.params.apply_pending():
            self._build()

    def _step(self, z, preview, estimate, stamp):
        self._apply_changes()
        fhat, grad = estimate
        start = time.perf_counter()
        if self.model == 'paper':
            if self.plant_model == 'paper':
                result = self.mpc.step(z, preview[0], fhat)
                chained = np.asarray(result.command, float)
            else:
                result = self.mpc.two_input_command(z, preview[0], fhat)
                chained = np.append(result.command, 0.0)
            cmd = np.zeros(2)
        else:
            result = self.mpc.step(z, preview[0], preview[1], (fhat, grad))
            self._note_hard_cases(result)
            cmd = np.asarray(result.cmd, float)
            if self.plant_model == 'unicycle':
                chained = np.append(command_to_chained(z[1], cmd), 0.0)
            else:
                chained = np.append(np.asarray(result.u, float), 0.0)
        elapsed = time.perf_counter() - start
        self.compute.append(elapsed)
        del self.compute[:-500]
        self.counts['steps'] += 1
        if elapsed > self.T:
            self.counts['deadline_misses'] += 1
        self.last_status = result.status
        if not (np.isfinite(chained).all() and np.isfinite(cmd).all()):
            self.counts['nonfinite_out'] += 1
            self.get_logger().error('non-finite command replaced by zero',
                                    throttle_duration_sec=1.0)
            self.mpc.reset()
            chained, cmd = np.zeros(3), np.zeros(2)
        self._publish(chained, cmd, stamp)

    def _note_hard_cases(self, result):
        """Keep the robot step's hard-case flags for the status; warn in the log (throttled)."""
        if result.unreachable_goal:
            self.last_unreachable = float(result.goal_heading_deg)
        self.hard_case = {'standstill': bool(result.standstill_condition),
                          'manoeuvre': bool(result.manoeuvre),
                          'infeasible': bool(result.infeasible_reference),
                          'residual': float(result.infeasibility)}
        if result.infeasible_reference:
            self.residual_max = max(self.residual_max, float(result.infeasibility))
            self.residual_window = max(self.residual_window, float(result.infeasibility))
        # One call site per case: rclpy throttles per call site, so a frequent case must not
        # silence another.
        if result.unreachable_goal:
            self.get_logger().warning(self._unreachable_text(result.goal_heading_deg),
                                      throttle_duration_sec=LOG_THROTTLE_SEC)
        elif result.standstill_condition and not result.manoeuvre:
            self.get_logger().warning(self._standstill_text(),
                                      throttle_duration_sec=LOG_THROTTLE_SEC)
        elif result.manoeuvre:
            self.get_logger().warning(self._manoeuvre_text(),
                                      throttle_duration_sec=LOG_THROTTLE_SEC)
        if result.infeasible_reference:
            self.get_logger().warning(self._infeasible_text(float(result.infeasibility)),
                                      throttle_duration_sec=LOG_THROTTLE_SEC)

    def _standstill_text(self):
        return ('standstill with a lateral offset (Brockett): at rest off the goal and no '
                'more manoeuvres (robot_mpc.standstill_max_attempts = {} per standstill); '
                'the robot stays at rest'.format(self.mpc.settings.standstill_max_attempts))

    def _unreachable_text(self, heading_deg):
        return ('standstill goal refused: its heading {:.1f} deg is beyond robot_mpc.'
                'theta_max_deg = {:g} deg, so no manoeuvre can end there; the robot does '
                'not drive'.format(heading_deg, self.mpc.settings.theta_max_deg))

    def _manoeuvre_text(self):
        return ('standstill with a lateral offset (Brockett): manoeuvre running ({} started '
                'in this run, at most {} per standstill)'.format(
                    self.mpc.counters.manoeuvres, self.mpc.settings.standstill_max_attempts))

    def _infeasible_text(self, residual):
        return ('reference not kinematically feasible: residual {:.3g} m/s > '
                'robot_mpc.infeasible_tolerance = {:.3g} m/s; tracking its feasible '
                'part'.format(residual, self.mpc.settings.infeasible_tolerance))

    def _robot_report(self, values):
        """
        Add the robot hard cases to the status values; return the WARN messages.

        A case counts if it holds at the last step or held at any step since the previous
        status (from the core counters' increase), so that a short one is not missed by a
        1 Hz status.  A detection that starts no manoeuvre is one after the manoeuvres gave
        up (each manoeuvre start is also a detection).
        """
        counters = self.mpc.counters
        case = self.hard_case
        new = {key: getattr(counters, key) - count for key, count in self.reported.items()}
        gave_up = case['standstill'] and not case['manoeuvre']
        values.update({
            'standstill_detected': counters.standstill, 'manoeuvres': counters.manoeuvres,
            'manoeuvre_active': case['manoeuvre'], 'standstill_gave_up': gave_up,
            'unreachable_goal': counters.unreachable_goal,
            'infeasible_reference_steps': counters.infeasible_reference,
            'infeasible_reference': case['infeasible'],
            'infeasible_residual_last': case['residual'],
            'infeasible_residual_max': self.residual_max,
            'clipped_commands': counters.clipped, 'max_clip': counters.max_clip})
        messages = []
        if self.last_unreachable is not None:
            messages.append(self._unreachable_text(self.last_unreachable))
            self.last_unreachable = None
        elif gave_up or new['standstill'] > new['manoeuvres']:
            messages.append(self._standstill_text())
        elif case['manoeuvre'] or new['manoeuvres']:
            messages.append(self._manoeuvre_text())
        if new['infeasible_reference']:
            messages.append('{} ({} step(s) since the last status)'.format(
                self._infeasible_text(self.residual_window), new['infeasible_reference']))
        self.reported = {key: getattr(counters, key) for key in self.reported}
        self.residual_window = 0.0
        return messages

    def _paper_report(self, values):
        """
        Add the paper-mode QP facts to the status values; return the WARN messages.

        ``output_softened``: steps whose plan exceeds the soft output bounds (y could not
        be kept inside with the input bounds); ``max_clip``: the largest change the bounds
        made to the QP's own first move (solver tolerance when all is well).
        """
        counters = self.mpc.counters
        values.update({'output_softened': counters.softened, 'max_clip': counters.max_clip})
        new = counters.softened - self.reported_softened
        self.reported_softened = counters.softened
        if new:
            self.get_logger().warning(
                'output bounds exceeded by the plan in {} step(s): the input bounds cannot '
                'keep y inside them'.format(new), throttle_duration_sec=5.0)
            return ['output bounds softened in {} step(s) since the last status'.format(new)]
        return []

    def _publish(self, chained, cmd, stamp):
        self.last_command = (chained, cmd, stamp)
        if not self.context.ok():      # shutting down (SIGINT arrived during a callback)
            return
        msg = Vector3Stamped()
        msg.header.stamp = stamp
        msg.header.frame_id = 'chained'
        msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in chained)
        self.control_pub.publish(msg)
        if self.cmd_pub is not None:
            twist = Twist()
            twist.linear.x, twist.angular.z = float(cmd[0]), float(cmd[1])
            if self.params.values['cmd_vel_stamped']:
                out = TwistStamped()
                out.header.stamp = stamp
                out.header.frame_id = 'base_link'
                out.twist = twist
                self.cmd_pub.publish(out)
            else:
                self.cmd_pub.publish(twist)

    def _report(self, final=False):
        counters = self.mpc.counters
        values = dict(self.counts)
        values.update({'model': self.model, 'plant_model': self.plant_model,
                       'fallbacks': counters.fallbacks, 'rejected_inputs': counters.rejected,
                       'last_status': self.last_status,
                       'statuses': ' '.join('{}={}'.format(k, v)
                                            for k, v in sorted(counters.statuses.items()))})
        values.update(self.publish_counts.values())
        values[FINAL_KEY] = final
        warnings = self._robot_report(values) if self.model == 'robot' else \
            self._paper_report(values)
        if self.compute:
            c = np.asarray(self.compute) * 1e6
            values.update({'compute_median_us': round(float(np.median(c)), 1),
                           'compute_p99_us': round(float(np.percentile(c, 99)), 1),
                           'compute_max_us': round(float(c.max()), 1)})
        if self.watchdog_tripped:
            warnings.insert(0, self.last_status)
        elif counters.fallbacks or self.counts['nonfinite_out']:
            warnings.append('solver fallbacks used')
        level, message = ('WARN', '; '.join(warnings)) if warnings else \
            ('OK', 'stopped' if final else 'running')
        self.diagnostics.publish('mpc', level, message, values)

    def on_shutdown(self):
        """
        End the run: a zero command in real time, and a last status with the final counters.

        The 1 Hz status would otherwise leave up to a second of steps uncounted on
        /diagnostics (and in a bag's report).  In real time a robot driver that holds the
        last command until its own timeout gets an explicit stop; in lockstep the plant
        stops with the run, and an extra command would only be a message for a step that
        never comes.  The status (``final: True``) counts the messages published per topic,
        and the node then waits until every reader acknowledged them (bounded per
        publisher: a subscriber that never acknowledges does not hold up the shutdown).
        """
        if self.context.ok() and not self.lockstep:
            self._publish(np.zeros(3), np.zeros(2), self.get_clock().now().to_msg())
        super().on_shutdown()


def main(args=None):
    """Run the controller node (``ros2 run t3mpc_ros controller``)."""
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('controller', SPECS, args) or run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
