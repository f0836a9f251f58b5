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
preview and estimate for k are all in (paired by stamp), as the offline loop does.

Real time, event-driven: the command for a state is computed as soon as the state and its
estimate (the estimate message carrying the state's stamp) are in, with the reference at
the state's time taken from the newest preview (published ahead of time, interpolated
between its rows), and published stamped with the state's stamp; the state-to-command
latency (now - that stamp) is reported as ``latency_*_ms``.  A state whose estimate is
later than ``estimate_wait`` is answered with the newest estimate (``late_estimates``).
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
from rclpy.time import Time
from std_msgs.msg import Bool, Float64MultiArray

from t3mpc_ros.core.delay import AUTO, auto_delay
from t3mpc_ros.core.mpc import command_to_chained, PaperMPC, RobotMPC
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, LogThrottle,
                                    PublishCounts, QOS_DATA, QOS_READY, READY_TOPIC, Ring,
                                    run_node, Watchdog)
from t3mpc_ros.nodes.controller_gaps import StateGaps
from t3mpc_ros.nodes.controller_params import SPECS
from t3mpc_ros.nodes.controller_report import ControllerReport
from t3mpc_ros.nodes.layouts import parse_estimate, parse_preview
from t3mpc_ros.nodes.params import declare_parameters, reason_from
from t3mpc_ros.nodes.scenario_params import paper_mpc_settings, robot_mpc_settings

INPUTS = ('state', 'reference', 'reference_preview', 'estimate')
REALTIME_INPUTS = ('state', 'reference_preview', 'estimate')     # watched in real time
MAX_PENDING = 200
KEPT = 8                 # real time: newest previews and estimates kept for pairing
# [s] an estimate answers the state whose stamp it carries; the layout holds t as float64
# seconds (~0.4 us resolution at today's epoch), so equality is to within this.
PAIR_TOLERANCE = 1e-4


def _interpolate(rows, base, n, frac):
    """
    Return rows base..base+n-1 moved ``frac`` (in [0, 1)) of a row on, linearly.

    Rows past the end of the preview repeat its last row (a preview that is late by more
    than its lead: the horizon's tail is held).
    """
    part = rows[base:base + n + 1]
    if part.shape[0] < n + 1:
        part = np.vstack([part, np.repeat(part[-1:], n + 1 - part.shape[0], axis=0)])
    if not frac:
        return part[:n]
    return part[:n] + frac * (part[1:] - part[:n])


class ControllerNode(StateGaps, ControllerReport, FinalStatus, Node):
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

    # ------------------------------------------------------------- messages
    def _k(self, t):
        return int(round(t / self.T))

    def _store(self, name, k, payload):
        table = self.pending[name]
        table[k] = payload
        while len(table) > MAX_PENDING:
            del table[min(table)]
        self._try_lockstep(k)

    @staticmethod
    def _vector(msg):
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z], float)

    def _on_state(self, msg):
        t = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9
        if self.lockstep:
            self._store('state', self._k(t), (self._vector(msg), msg.header.stamp))
            return
        self.watchdog.feed('state')
        if self.waiting is not None:
            # Its estimate never came before the next state: that state got no command.
            self.counts['superseded_states'] += 1
            self.counts['deadline_misses'] += 1
        self.waiting = (self._vector(msg), msg.header.stamp, t, time.monotonic())
        self._answer_if_paired()

    def _on_reference(self, msg):
        t = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9      # lockstep only
        self._store('reference', self._k(t), self._vector(msg))

    def _on_preview(self, msg):
        try:
            k, t, preview, inputs = parse_preview(msg)
        except ValueError as err:
            self._bad('reference_preview', err)
            return
        need = self.n + (self.delay if self.lockstep else 0)
        if preview.shape[0] < need:
            self._bad('reference_preview', 'has {} samples, the horizon needs {}{}'.format(
                preview.shape[0], need, ' (delay_samples included)' if self.delay else ''))
            return
        if self.lockstep:
            rows = slice(self.delay, self.delay + self.n)   # from the sample it will act at
            self._store('reference_preview', k, (preview[rows],
                                                 None if inputs is None else inputs[rows]))
            return
        self.watchdog.feed('reference_preview')
        self.previews.append((t, preview, inputs))

    def _on_estimate(self, msg):
        try:
            k, t, fhat, grad = parse_estimate(msg)
        except ValueError as err:
            self._bad('estimate', err)
            return
        if self.lockstep:
            self._store('estimate', k, (fhat, grad))
            return
        self.watchdog.feed('estimate')
        self.estimates.append((t, (fhat, grad)))
        self._answer_if_paired()

    def _on_diagnostics(self, msg):
        """delay_samples auto: take the link's measured delay (at a step boundary)."""
        from t3mpc_ros.nodes.common import status_values
        delay = auto_delay(((st.name, status_values(st)) for st in msg.status),
                           self.get_namespace())
        if delay is not None and delay != self.delay and \
                (self.model == 'robot' or self.plant_model == 'paper'):
            self.get_logger().info('delay_samples auto: compensating {} sample(s), the '
                                   "link's measurement (delay_auto)".format(delay))
            self.delay = delay
            self.mpc.set_delay(delay)

    def _bad(self, topic, reason):
        self.counts['bad_messages'] += 1
        self.throttled.log('bad_' + topic, 1.0, 'warning',
                           'dropped an invalid {} message: {}'.format(topic, reason))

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

    # ------------------------------------------------------------ real time
    def _answer_if_paired(self):
        """Answer the waiting state once the estimate carrying its stamp is in."""
        if self.waiting is None:
            return
        t = self.waiting[2]
        for t_est, estimate in reversed(self.estimates):
            if abs(t_est - t) <= PAIR_TOLERANCE:
                self._answer(estimate)
                return

    def _preview_at(self, t):
        """
        Return (r_{t+T..t+nT} (n, 3), inputs (n, 2) or None) from the newest fitting preview.

        The preview of sample k (stamp t_k) holds r at t_k + (i + 1) T, i = 0, 1, ...; a
        state at t needs r at t + j T, j = 1..n: rows s + j - 1 with s = (t - t_k) / T,
        interpolated linearly between neighbouring rows (s is fractional: the plant's clock
        and the reference's grid are independent).  The newest preview with t_k <= t is
        used; None when the state time is past its last row (the reference is more than
        its whole preview late); rows missing at the end are held (``preview_short``).
        """
        for t_k, rows, inputs in reversed(self.previews):
            shift = (t - t_k) / self.T
            if shift < -PAIR_TOLERANCE / self.T:
                continue                   # published ahead: for a later state
            shift = max(shift, 0.0)
            base = int(shift)
            frac = shift - base
            if frac < PAIR_TOLERANCE / self.T:
                frac = 0.0
            if base >= rows.shape[0]:
                return None
            if base + self.n + (frac > 0.0) > rows.shape[0]:
                self.counts['preview_short'] += 1
            return (_interpolate(rows, base, self.n, frac),
                    None if inputs is None else _interpolate(inputs, base, self.n, frac))
        return None

    def _answer(self, estimate):
        """Compute and publish the command for the waiting state (real time)."""
        z, stamp, t, _ = self.waiting
        self.waiting = None
        self._apply_changes()
        if self.watchdog.stale():
            return                       # the deadline timer stops the robot
        age = time.time_ns() - Time.from_msg(stamp).nanoseconds
        if age > self.params.values['input_timeout'] * 1e9:
            # Arrived in time order but late (a backlog behind a stalled process): a command
            # for it would act on where the robot was, not where it is.
            self.counts['old_states'] += 1
            self.counts['deadline_misses'] += 1
            self._stop(stamp, 'state {:.0f} ms old'.format(age * 1e-6))
            return
        preview = self._preview_at(t + self.delay * self.T)
        if preview is None:
            self.counts['preview_gaps'] += 1
            self._stop(stamp, 'no reference preview reaches the state time')
            return
        if self.watchdog_tripped:
            self.get_logger().info('inputs fresh again; control resumes')
            self.watchdog_tripped = False
        self._account_gap(t)
        self._step(z, preview, estimate, stamp)
        self._publish_next(stamp)
        latency = time.time_ns() - Time.from_msg(stamp).nanoseconds
        self.latency.add(latency)
        if latency > self.T * 1e9:
            self.counts['deadline_misses'] += 1
        self.ever_ready = True
        self._set_ready(True)

    def _set_ready(self, ready):
        if self.ready is not ready and self.context.ok() and not self.shut_down:
            self.ready = ready
            self.ready_pub.publish(Bool(data=ready))

    def _on_timer(self):
        """Deadline and watchdog (real time): the commands themselves are event-driven."""
        # The step boundary: apply staged changes here too, so that a change to
        # input_timeout also reaches a controller whose watchdog holds the command.
        self._apply_changes()
        stale = self.watchdog.stale()
        if stale:
            self._stop(self.get_clock().now().to_msg(), 'stale input: ' + ', '.join(stale))
            return
        waiting = self.waiting
        if waiting is not None and self.estimates and \
                time.monotonic() - waiting[3] > self.params.values['estimate_wait']:
            self.counts['late_estimates'] += 1
            self._answer(self.estimates[-1][1])

    def _stop(self, stamp, reason):
        """
        Stop for stale inputs: zero, or a ramp down at the acceleration limits (robot mode).

        Before the controller was first ready this is the start-up wait (zero commands,
        counted as ``startup_stale``); afterwards a watchdog trip (counted, WARN, logged).
        """
        self._set_ready(False)
        self._forget_gaps()
        if not self.ever_ready:
            self.counts['startup_stale'] += 1
            self.last_status = 'waiting for inputs: ' + reason
            self.mpc.reset()
            self._publish(np.zeros(3), np.zeros(2), stamp)
            return
        self.counts['watchdog'] += 1
        ramp = self.model == 'robot' and self.params.values['watchdog_stop'] == 'ramp'
        if not self.watchdog_tripped:
            self.get_logger().warning('watchdog: {}; {}'.format(
                reason, 'ramping down at the acceleration limits' if ramp
                else 'publishing zero commands'))
        self.watchdog_tripped = True
        self.last_status = 'watchdog: ' + reason
        # The stop forgets any manoeuvre: the last step's hard cases no longer hold.
        self.hard_case = dict(self.hard_case, standstill=False, manoeuvre=False,
                              infeasible=False)
        if ramp:
            cmd = self.mpc.ramp_down()
            self._publish(np.append(self.mpc.u_prev, 0.0), cmd, stamp)
            return
        self.mpc.reset()
        self._publish(np.zeros(3), np.zeros(2), stamp)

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
