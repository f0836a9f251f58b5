"""
``controller``: the constrained MPC (paper mode or robot mode) at T = 0.02 s.

Subscribes ``state``, ``reference``, ``reference_preview`` and ``estimate``; publishes
``control`` (geometry_msgs/Vector3Stamped: the chained inputs u1, u2, u3 applied, u3 = 0 for
a two-input plant) and, in robot mode, ``cmd_vel`` (TwistStamped by default, Twist with
``cmd_vel_stamped: false``).  Diagnostics on /diagnostics at 1 Hz: solver status counts,
compute time per step (median, p99 and max over the last 500 steps), deadline misses
(compute > T), fallbacks, rejected inputs and watchdog trips.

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
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray

from t3mpc_ros.core.mpc_paper import PaperMPC, PaperMPCSettings
from t3mpc_ros.core.plants import PLANT_MODELS
from t3mpc_ros.core.robot_mpc import command_to_chained, RobotMPC, RobotMPCSettings
from t3mpc_ros.nodes.common import Diagnostics, QOS_DATA, run_node
from t3mpc_ros.nodes.layouts import parse_estimate, parse_preview
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec, reason_from
from t3mpc_ros.nodes.scenario_params import (paper_mpc_settings, robot_mpc_settings,
                                             settings_specs)

INPUTS = ('state', 'reference', 'reference_preview', 'estimate')
MAX_PENDING = 200
SHUTDOWN_ACK_SEC = 0.5   # [s] per publisher, for the last messages to be acknowledged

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


class ControllerNode(Node):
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
        self.control_pub = self.create_publisher(Vector3Stamped, 'control', QOS_DATA)
        self.cmd_pub = None
        if self.model == 'robot':
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self.cmd_pub = self.create_publisher(kind, 'cmd_vel', QOS_DATA)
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
        if self.model == 'paper':
            settings = paper_mpc_settings(values)
            v_prev = getattr(getattr(self, 'mpc', None), 'v_prev', None)
            self.mpc = PaperMPC(settings)
            if v_prev is not None:
                self.mpc.reset(v_prev)
            self.n = settings.ny
        else:
            settings = robot_mpc_settings(values)
            # Keep the command in force: a fresh MPC assumes the robot at rest, and its
            # rate limits would brake a moving robot at once (|dv| up to v_max in one step).
            cmd_prev = getattr(getattr(self, 'mpc', None), 'cmd_prev', None)
            self.mpc = RobotMPC(settings)
            if cmd_prev is not None:
                self.mpc.reset(cmd_prev)
            self.n = settings.horizon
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
        self.get_logger().warning('dropped a {} message: {}'.format(topic, reason),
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

    def _report(self):
        counters = self.mpc.counters
        values = dict(self.counts)
        values.update({'model': self.model, 'plant_model': self.plant_model,
                       'fallbacks': counters.fallbacks, 'rejected_inputs': counters.rejected,
                       'last_status': self.last_status,
                       'statuses': ' '.join('{}={}'.format(k, v)
                                            for k, v in sorted(counters.statuses.items()))})
        if self.compute:
            c = np.asarray(self.compute) * 1e6
            values.update({'compute_median_us': round(float(np.median(c)), 1),
                           'compute_p99_us': round(float(np.percentile(c, 99)), 1),
                           'compute_max_us': round(float(c.max()), 1)})
        level, message = 'OK', 'running'
        if self.watchdog_tripped:
            level, message = 'WARN', self.last_status
        elif counters.fallbacks or self.counts['nonfinite_out']:
            level, message = 'WARN', 'solver fallbacks used'
        self.diagnostics.publish('mpc', level, message, values)

    def on_shutdown(self):
        """
        End the run: a zero command in real time, and a last status with the final counters.

        The 1 Hz status would otherwise leave up to a second of steps uncounted on
        /diagnostics (and in a bag's report).  In real time a robot driver that holds the
        last command until its own timeout gets an explicit stop; in lockstep the plant
        stops with the run, and an extra command would only be a message for a step that
        never comes.  Both waits are bounded: a subscriber that never acknowledges does not
        hold up the shutdown.
        """
        if not self.context.ok():
            return
        publishers = [self.diagnostics.publisher]
        if not self.lockstep:
            self._publish(np.zeros(3), np.zeros(2), self.get_clock().now().to_msg())
            publishers += [pub for pub in (self.control_pub, self.cmd_pub) if pub is not None]
        self._report()
        for publisher in publishers:
            publisher.wait_for_all_acked(Duration(seconds=SHUTDOWN_ACK_SEC))


def main(args=None):
    """Run the controller node (``ros2 run t3mpc_ros controller``)."""
    return run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
