"""
``controller``: the constrained MPC (paper mode or robot mode) at T = 0.02 s.

Subscribes ``state``, ``reference_preview``, ``estimate`` and, in lockstep, ``reference``
(in real time the references come from the preview alone); publishes ``control``
(geometry_msgs/Vector3Stamped: the chained inputs u1, u2, u3 applied, u3 = 0 for a
two-input plant) and, in robot mode, ``cmd_vel`` (TwistStamped by default, Twist with
``cmd_vel_stamped: false``) and, in real time, ``cmd_vel_next`` (the plan's next move for a
sample without a state, nodes.controller_gaps).  Diagnostics on /diagnostics at 1 Hz:
solver status counts, compute time per step (median, p99 and max over the last 500 steps),
deadline misses (compute > T), fallbacks, rejected inputs, watchdog trips and the messages
published per topic.  In robot mode also the hard cases the core detects (core.mpc.robot,
"Hard cases"): the standstill with a lateral offset (Brockett's condition: a smooth MPC at
rest would output zero forever), the manoeuvres run against it, and kinematically
infeasible references.  The status is WARN, with a message naming the condition, when at
the last step or at any step since the previous status a manoeuvre ran, the manoeuvres had
given up (the robot at rest off the goal and no attempts left: never silent), or the
reference was infeasible; each also gives a throttled warning in the log.  In paper mode
the status counts the steps whose plan had to exceed the soft output bounds
(``output_softened``, WARN when it grew since the previous status) and the largest change
the bounds made to the QP's own first move (``max_clip``).

Lockstep (use_sim_time): the command for sample k is computed as soon as state, reference,
preview and estimate for k are all in (paired by stamp), as the offline loop does (the
inputs' callbacks and this pairing: nodes.controller_inputs).

Real time, event-driven: the command for a state is computed as soon as the state and its
estimate (the estimate message carrying the state's stamp) are in, with the reference at
the state's time taken from the newest preview (published ahead of time, interpolated
between its rows), and published stamped with the state's stamp; the state-to-command
latency (now - that stamp) is reported as ``latency_*_ms``.  A state whose estimate is
later than ``estimate_wait`` is answered with the newest estimate (``late_estimates``;
the answer path, the deadline and the stops are in nodes.controller_realtime).
The timer at 1/T is only the deadline and the watchdog: when an input arrived longer
than ``input_timeout`` ago (or never came), or a state is older than that by its stamp (a
backlog behind a stalled process: ``old_states``), it publishes a stop, never the last
command: in robot
mode a ramp down at the acceleration limits (``watchdog_stop: ramp``, default) or zero at
once (``zero``: a hard stop); in paper mode zero.  Stale inputs before the controller was
first ready are start-up waiting (``startup_stale``, zero commands, status OK), apart from
``watchdog`` trips during operation (WARN).  The latched ``controller_ready``
(std_msgs/Bool) turns True with the first command computed from fresh inputs (the
reference's start gate) and False while the watchdog holds.  OSQP may take at most
``solver_time_share`` of T per QP; a QP stopped by it takes the core's bounded fallback,
counted.  A non-finite command is never published: it is replaced by zero and counted.
On shutdown (SIGINT/SIGTERM) a real-time controller publishes one zero command (a hard
stop: the node is going away), and every controller a last status with its final counters.

Input delay (``delay_samples`` = D > 0, robot mode or paper mode on the three-input plant;
core.mpc.robot, *Input delay*, core.mpc.paper.PaperMPC.predict_delayed): the
command for the state of sample k acts from sample k + D, so the MPC plans from the state
predicted D samples on through the commands still in flight, with the reference of the
samples k + D + 1 .. (lockstep: preview rows D .., the reference publishing D more rows;
real time: the preview at the state's time + D T).  ``delay_samples: -1`` (auto) takes D
from the link's measurement (``delay_auto`` in the serial bridge's /diagnostics status of
this namespace, core.delay), 0 until one comes; ``delay_samples`` on /diagnostics is the D
in use (``delay_from``: parameter or link).
"""

from collections import deque
import time

from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Bool, Float64MultiArray

from t3mpc_ros.core.delay import AUTO
from t3mpc_ros.core.mpc import command_to_chained, PaperMPC, RobotMPC
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, LogThrottle,
                                    PublishCounts, QOS_DATA, QOS_READY, READY_TOPIC, Ring,
                                    run_node, Watchdog)
from t3mpc_ros.nodes.controller_gaps import StateGaps
from t3mpc_ros.nodes.controller_inputs import ControllerInputs, INPUTS
from t3mpc_ros.nodes.controller_params import SPECS
from t3mpc_ros.nodes.controller_realtime import ControllerRealtime
from t3mpc_ros.nodes.controller_report import ControllerReport
from t3mpc_ros.nodes.params import declare_parameters, reason_from
from t3mpc_ros.nodes.scenario_params import paper_mpc_settings, robot_mpc_settings
from t3mpc_ros.nodes.startup import destroy_on_failure

REALTIME_INPUTS = ('state', 'reference_preview', 'estimate')     # watched in real time
KEPT = 8                 # real time: newest previews and estimates kept for pairing


class ControllerNode(ControllerInputs, ControllerRealtime, StateGaps, ControllerReport,
                     FinalStatus, Node):
    """
    The MPC controller.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node.
    """

    @destroy_on_failure
    def __init__(self, node_name: str = 'controller', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=self._cross_check)
        values = self.params.values
        self.model = values['model']
        self.plant_model = values['plant_model']
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.delay_auto = values['delay_samples'] == AUTO
        self.delay = 0 if self.delay_auto else values['delay_samples']
        self._build()
        self.publish_counts = PublishCounts(self)
        create = self.publish_counts.create_publisher
        self.control_pub = create(Vector3Stamped, 'control', QOS_DATA)
        # Messages built once and refilled per command (publish serializes at once).
        self._control_msg = Vector3Stamped()
        self._control_msg.header.frame_id = 'chained'
        self.cmd_pub = None
        if self.model == 'robot':
            kind = TwistStamped if values['cmd_vel_stamped'] else Twist
            self.cmd_pub = create(kind, 'cmd_vel', QOS_DATA)
            self._cmd_msg = kind()
            if kind is TwistStamped:
                self._cmd_msg.header.frame_id = 'base_link'
        self.ready_pub = None if self.lockstep else create(Bool, READY_TOPIC, QOS_READY)
        self.create_subscription(Vector3Stamped, 'state', self._on_state, QOS_DATA)
        if self.lockstep:
            # Lockstep pairs every input of sample k; in real time the references come from
            # the preview, and this topic would only be one more message per step to take.
            self.create_subscription(Vector3Stamped, 'reference', self._on_reference,
                                     QOS_DATA)
        self.create_subscription(Float64MultiArray, 'reference_preview', self._on_preview,
                                 QOS_DATA)
        self.create_subscription(Float64MultiArray, 'estimate', self._on_estimate, QOS_DATA)
        self.diagnostics = Diagnostics(self, 'controller')
        if self.delay_auto:
            from diagnostic_msgs.msg import DiagnosticArray
            from t3mpc_ros.nodes.common import DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS
            self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                     self._on_diagnostics, QOS_DIAGNOSTICS)
        self.throttled = LogThrottle(self.get_logger())
        self.pending = {name: {} for name in INPUTS}     # lockstep: k -> payload
        # Real time: the state not yet answered (z, stamp, t [s], arrival [monotonic s]),
        # the newest estimates (t, (fhat, grad)) and previews (t_k, rows, inputs).
        self.waiting = None
        self.estimates = deque(maxlen=KEPT)
        self.previews = deque(maxlen=KEPT)
        self.watchdog = Watchdog(self.get_clock(), values['input_timeout'],
                                 INPUTS if self.lockstep else REALTIME_INPUTS)
        self.ever_ready = False
        self.ready = None            # the value last published on controller_ready
        self.done_k = -1
        self.last_command = None
        self.counts = {'steps': 0, 'watchdog': 0, 'deadline_misses': 0, 'nonfinite_out': 0,
                       'bad_messages': 0, 'startup_stale': 0, 'late_estimates': 0,
                       'superseded_states': 0, 'preview_gaps': 0, 'preview_short': 0,
                       'old_states': 0}
        self.qos_data = QOS_DATA
        self._setup_gaps(values, create)
        self.compute = Ring()
        self.latency = Ring()        # real time: state stamp -> command published [ns]
        self.watchdog_tripped = False
        self.shut_down = False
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
        if proposed['model'] == 'paper' and proposed['delay_samples'] != 0 and \
                proposed['plant_model'] != 'paper':
            return ('delay_samples in paper mode needs plant_model paper (the two-input '
                    'command of (22) is not predicted over the delay): set 0')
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
            self.mpc = PaperMPC(settings, self.delay)
            if old is not None:
                self.mpc.reset(old.v_prev)
            self.n = settings.ny
        else:
            settings = robot_mpc_settings(values)
            # Keep the command in force: a fresh MPC assumes the robot at rest, and its
            # rate limits would brake a moving robot at once (|dv| up to v_max in one step).
            self.mpc = RobotMPC(settings, self.delay)
            if old is not None:
                self.mpc.reset(old.cmd_prev)
            self.n = settings.horizon
        if old is not None:
            # The diagnostics' counters are the run's, not the latest MPC's: a run-time
            # parameter change must not reset the fallbacks reported so far.
            self.mpc.counters = old.counters
        self.T = settings.T
        if not self.lockstep:
            # The bounded step.  Lockstep has no deadline, and a bound on wall time there
            # would make a run depend on the machine's load (it must equal simulate).
            self.mpc.set_time_limit(values['solver_time_share'] * self.T)
        if hasattr(self, 'watchdog'):
            self.watchdog.timeout_sec = values['input_timeout']

    # ---------------------------------------------------------------- steps
    def _apply_changes(self):
        """Apply accepted parameter changes (at a step boundary), rebuilding the MPC."""
        if self.params.apply_pending():
            self._build()
            self._forget_gaps()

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
        self.compute.add(elapsed)
        self.counts['steps'] += 1
        if self.lockstep and elapsed > self.T:
            self.counts['deadline_misses'] += 1
        self.last_status = result.status
        if not (np.isfinite(chained).all() and np.isfinite(cmd).all()):
            self.counts['nonfinite_out'] += 1
            self.throttled.log('nonfinite', 1.0, 'error', 'non-finite command replaced by zero')
            self.mpc.reset()
            chained, cmd = np.zeros(3), np.zeros(2)
        self._publish(chained, cmd, stamp)

    def _publish(self, chained, cmd, stamp):
        self.last_command = (chained, cmd, stamp)
        if not self.context.ok() or self.shut_down:   # SIGINT came during a callback, or
            return                                     # the final status is out: silence
        msg = self._control_msg
        msg.header.stamp = stamp
        msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in chained)
        self.control_pub.publish(msg)
        if self.cmd_pub is not None:
            out = self._cmd_msg
            if isinstance(out, TwistStamped):
                out.header.stamp = stamp
                twist = out.twist
            else:
                twist = out
            twist.linear.x, twist.angular.z = float(cmd[0]), float(cmd[1])
            self.cmd_pub.publish(out)

    def _report(self, final=False):
        counters = self.mpc.counters
        values = dict(self.counts)
        values.update({'model': self.model, 'plant_model': self.plant_model,
                       'delay_samples': self.delay,
                       'delay_from': 'link' if self.delay_auto else 'parameter',
                       'fallbacks': counters.fallbacks, 'rejected_inputs': counters.rejected,
                       'last_status': self.last_status,
                       'statuses': ' '.join('{}={}'.format(k, v)
                                            for k, v in sorted(counters.statuses.items()))})
        values.update(self.publish_counts.values())
        values[FINAL_KEY] = final
        warnings = self._robot_report(values) if self.model == 'robot' else \
            self._paper_report(values)
        values.update(self.compute.summary('compute', 'us', 1e6))
        if not self.lockstep:
            values['ready'] = bool(self.ready)
            values.update(self.latency.summary('latency', 'ms', 1e-6, 3))
        if self.watchdog_tripped:
            warnings.insert(0, self.last_status)
        elif counters.fallbacks or self.counts['nonfinite_out']:
            warnings.append('solver fallbacks used')
        waiting = not (self.lockstep or self.ever_ready)
        if final:
            idle = 'stopped'
        else:
            idle = (self.last_status or 'waiting for inputs') if waiting else 'running'
        level, message = ('WARN', '; '.join(warnings)) if warnings else ('OK', idle)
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
        self.shut_down = True      # an event still queued must not follow the final status
        super().on_shutdown()


def main(args=None):
    """Run the controller node (``ros2 run t3mpc_ros controller``)."""
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('controller', SPECS, args) or run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
