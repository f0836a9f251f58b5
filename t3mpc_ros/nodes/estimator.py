"""
``estimator``: the online T3-FLS (or IT2 / T1) estimate of the unknown F + d.

Subscribes ``state`` (the chained state) and ``control`` (the chained inputs applied), and
publishes ``estimate`` (std_msgs/Float64MultiArray: k, t_k, fhat, dfhat/dz; docs/graph.md).
For each new state z_k it first learns from the last sample, with the measured
F + d = identification_target(z_{k-1}, u_{k-1}, z_k) (recursive least squares with
forgetting, core.fuzzy), then publishes fhat(z_k) and its gradient.  With use_sim_time
(lockstep) states and controls are paired by their stamps, exactly as the offline loop
does; in real time by stamps too: the control answering the previous state (D samples
before it with a delay), and a state that does not follow the previous one by T (+-T/2,
from the stamps) is predicted at but not learnt from (``skipped_updates``), nor is one
whose acting command never came or is unsure (``unpaired_updates``: a sample without a
state, driven by the plan's next move, a command that came late, or with auto the samples
before the link's first delay and, after it changes, as many as the larger of the old and
the new delay, plus one).  With an input delay
(``delay_samples`` = D, as the controller's) the input that acted over a sample is the
command answering the state D samples earlier (lockstep: the control stamped t_{k-D});
-1 (auto) takes D from the link's measurement, as the controller does.  ``~/reset``
(std_srvs/Trigger) forgets what was learnt (theta = 0, P = p0 I).  With
``state_resolution`` (the radio's 1 mm / 1 mrad pose: bringup sets it for --plant radio)
it learns from and predicts at the state the rounded pose allows, predicted over the inputs
applied (core.quantised.QuantisedState; across a sample without a state too, with the
last input known where a command is missing), instead of the rounded state itself
(diagnostics: ``quantised_states``, ``quantised_clipped``).  ``estimator: none`` publishes
zeros.  Its status on /diagnostics counts the messages published per topic (and
a last one at shutdown has the final counts).
"""

from collections import deque, OrderedDict
import math

from geometry_msgs.msg import Vector3Stamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from t3mpc_ros.core.delay import AUTO, auto_delay, MAX_DELAY
from t3mpc_ros.core.fuzzy import (EstimatorSettings, FuzzySettings, identification_target,
                                  OnlineEstimator)
from t3mpc_ros.core.plants import PLANT_MODELS
from t3mpc_ros.core.quantised import QuantisedState
from t3mpc_ros.core.scenario import applied_chained
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, PublishCounts, QOS_DATA,
                                    run_node)
from t3mpc_ros.nodes.layouts import ESTIMATE_LABELS, estimate_message
from t3mpc_ros.nodes.messages import MultiArrayBuffer
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec, reason_from
from t3mpc_ros.nodes.scenario_params import estimator_settings, settings_specs
from t3mpc_ros.nodes.startup import destroy_on_failure

MAX_PENDING = 200      # samples of state/control kept while waiting for their partner
#: state_resolution: samples between two states across which the estimate is predicted
#: (a SEAL tick makes two); a longer loss restarts it from the measurement.
MAX_STATE_GAP = 5

SPECS = [
    ParamSpec('estimator', 't3', 'fuzzy system: t3 (type-3, the paper), it2 (interval '
              'type-2), t1 (type-1), or none (publish fhat = 0)',
              choices=('t3', 'it2', 't1', 'none'), read_only=True),
    ParamSpec('target_model', 'chained', 'plant model of the identification target: chained '
              "(z3' = F + z2 u1 + d) or paper (z3' = F + d + u3)",
              choices=('chained', 'paper'), read_only=True),
    ParamSpec('T', 0.02, 'sample time', range=(1e-4, 1.0), unit='s', read_only=True),
    ParamSpec('plant_model', 'chained', 'what the commands drive, for the input delay: '
              "unicycle (a command's (v, omega) act at the heading the robot has when they "
              'act: its chained inputs are taken there) or chained / paper (as published)',
              choices=PLANT_MODELS, read_only=True),
    ParamSpec('delay_samples', 0, "the input delay in samples, as the controller's: each "
              'sample is paired with the command answering the state this many samples '
              'before (the input that acted over it); 0 = none, -1 = auto (the serial '
              "bridge's measurement of this namespace, delay_auto on /diagnostics)",
              range=(AUTO, MAX_DELAY), read_only=True),
    ParamSpec('state_resolution', 0.0, 'the quantum of the pose the states come from (x, y '
              'in m, theta in rad; the radio telemetry: 0.001): learn from the state the '
              'rounded pose allows, predicted over the inputs applied '
              '(core.quantised); 0 = the states are exact', range=(0.0, 0.1),
              unit='m, rad', read_only=True),
] + settings_specs(FuzzySettings, 'fuzzy', skip=('kind',),
                   read_only=('n_inputs', 'centers', 'spread_left', 'spread_right',
                              'alpha_lower', 'alpha_upper', 'input_scale', 'clip_margin'),
                   defaults={'input_scale': (1.0, 1.0, 1.0)}) + \
    settings_specs(EstimatorSettings, 'rls', skip=('input_scale',), read_only=('inputs',))


class EstimatorNode(FinalStatus, Node):
    """
    The online fuzzy estimator.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node.
    """

    @destroy_on_failure
    def __init__(self, node_name: str = 'estimator', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=reason_from(estimator_settings))
        values = self.params.values
        self.kind, fuzzy, rls = estimator_settings(values)
        self.estimator = None if self.kind == 'none' else OnlineEstimator(fuzzy, rls)
        self.T = float(values['T'])
        self.target_model = values['target_model']
        self.n_u = 3 if self.target_model == 'paper' else 2
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.publish_counts = PublishCounts(self)
        self.pub = self.publish_counts.create_publisher(Float64MultiArray, 'estimate', QOS_DATA)
        self._estimate_buffer = MultiArrayBuffer(ESTIMATE_LABELS)
        self.create_subscription(Vector3Stamped, 'state', self._on_state, QOS_DATA)
        self.create_subscription(Vector3Stamped, 'control', self._on_control, QOS_DATA)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.plant_model = values['plant_model']
        self.delay_auto = values['delay_samples'] == AUTO
        self.delay = 0 if self.delay_auto else values['delay_samples']
        # auto: no sample is learnt from before the link's first delay, nor for the few
        # samples after it changes (_on_diagnostics); they count as unpaired updates.
        self._delay_known = not self.delay_auto
        self._unsure = 0
        resolution = float(values['state_resolution'])
        self.quantised = QuantisedState(resolution, self.T) if resolution > 0.0 else None
        # Real time: the newest commands, oldest first (the one D before the newest acted).
        self.recent_controls = deque(maxlen=MAX_DELAY + 1)
        self._headings = {}      # state stamp [ns] -> its x2 (what its command was made at)
        # Real time: stamp of the state each command answered [ns] -> (x2, u), newest last.
        self._answers = OrderedDict()
        if self.delay_auto:
            from diagnostic_msgs.msg import DiagnosticArray
            from t3mpc_ros.nodes.common import DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS
            from t3mpc_ros.nodes.status import status_values
            self._status_values = status_values
            self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                     self._on_diagnostics, QOS_DIAGNOSTICS)
        self.diagnostics = Diagnostics(self, 'estimator')
        self.states = {}         # lockstep: k -> z_k
        self.controls = {}       # lockstep: k -> u_k
        self.k_next = 0          # lockstep: next sample to publish
        self.prev = None         # (k, z, u_before) of the last published sample
        self.last_control = None
        self.u_before = np.zeros(self.n_u)   # input applied before the current sample
        self.published = 0
        self.last_message = None
        self.errors = []         # recent |target - prediction|
        self.bad_messages = 0
        self.resets = 0
        self.skipped_updates = 0   # real time: states not one sample after the previous
        self.unpaired_updates = 0  # real time: no command answered the state D before
        self._prev_ns = None       # real time: stamp of the previous state [ns]
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._report, clock=wall)

    def _apply_changes(self):
        """Apply accepted parameter changes at a sample boundary, keeping theta and P."""
        if self.params.apply_pending() and self.estimator is not None:
            _, _, rls = estimator_settings(self.params.values)
            self.estimator = self.estimator.with_settings(rls)

    # ----------------------------------------------------------------- messages
    @staticmethod
    def _vector(msg):
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z], float)

    def _k(self, stamp):
        return int(round(Time.from_msg(stamp).nanoseconds * 1e-9 / self.T))

    def _on_control(self, msg: Vector3Stamped):
        u = self._vector(msg)[:self.n_u]
        # The heading of the state it answers (by its stamp: a command re-sent for an
        # older sample must not take the newest state's).
        stamp_ns = Time.from_msg(msg.header.stamp).nanoseconds
        x2 = self._headings.get(stamp_ns)
        if x2 is None:
            x2 = 0.0 if self.prev is None else float(self.prev[1][1])
        sent = (x2, u)
        if self.lockstep:
            self.controls[self._k(msg.header.stamp)] = sent
            self._trim(self.controls)
            self._process()
        else:
            self.recent_controls.append(sent)
            if len(self.recent_controls) > self.delay:
                self.last_control = self.recent_controls[-1 - self.delay]
            self._answers[stamp_ns] = sent
            while len(self._answers) > MAX_DELAY + 8:
                self._answers.popitem(last=False)

    def _on_diagnostics(self, msg):
        delay = auto_delay(((st.name, self._status_values(st)) for st in msg.status),
                           self.get_namespace())
        if delay is not None and (delay != self.delay or not self._delay_known):
            # Which command acted over a sample is unsure until the commands answering
            # states before the change have acted: not learnt from (measured: learning
            # through a start-up's changes 0 -> 3 -> 2 left fhat 0.015 rms for 3 s where
            # it is 2e-4 after, on robot_feasible where F + d = 0).
            self._unsure = max(self.delay, delay) + 1
            self.delay = delay
            self._delay_known = True

    def _on_state(self, msg: Vector3Stamped):
        z = self._vector(msg)
        if self.lockstep:
            k = self._k(msg.header.stamp)
            if k == self.k_next - 1 and self.last_message is not None:
                self.pub.publish(self.last_message)    # re-sent sample: re-send its estimate
                return
            self.states[k] = (z, msg.header.stamp)
            self._trim(self.states)
            self._process()
            return
        u = self._applied(self.last_control) if self.last_control is not None \
            else np.zeros(self.n_u)
        k = 0 if self.prev is None else self.prev[0] + 1
        # The identification target is over one sample: a state that does not follow the
        # previous one by T (a sample lost, or a plant that caught up after a stall) is
        # not learnt from, only predicted at.
        stamp_ns = Time.from_msg(msg.header.stamp).nanoseconds
        prev_ns, self._prev_ns = self._prev_ns, stamp_ns
        gap = None if prev_ns is None else (stamp_ns - prev_ns) * 1e-9
        learn = gap is not None and abs(gap - self.T) <= 0.5 * self.T
        if gap is not None and not learn:
            self.skipped_updates += 1
        if learn and (not self._delay_known or self._unsure > 0):
            learn = False
            self.unpaired_updates += 1
        if self._unsure > 0:
            self._unsure -= 1
        if learn and self._answers:
            # The command that acted over [previous state, this one] answered the state D
            # samples before the previous one, found by its stamp (the states are on the
            # robot's tick grid): counting commands would shift by one after every sample
            # without a state (a SEAL tick) for the next D samples.  When none did (that
            # sample had no state: the plan's next move acted, or a command came late),
            # this sample is not learnt from.  Before any command the robot is at rest.
            sent = self._answer_to(prev_ns - int(round(self.delay * self.T * 1e9)))
            if sent is None:
                learn = False
                self.unpaired_updates += 1
            else:
                u = self._applied(sent)
        inputs = None
        if self.quantised is not None and gap is not None:
            inputs = self._inputs_over(prev_ns, gap, u)
        self._sample(k, z, msg.header.stamp, u, learn, inputs)

    def _inputs_over(self, prev_ns: int, gap: float, u_first):
        """
        Return the inputs applied over each sample between the previous state and this one.

        One per sample of ``gap`` [s] (two across a sample without a state): the command
        answering the state D samples before each, else the one before it (a sample the
        plan's next move drove); () beyond MAX_STATE_GAP samples (the estimate restarts
        from the measurement).
        """
        samples = int(round(gap / self.T))
        if samples < 1 or samples > MAX_STATE_GAP:
            self.quantised.reset()
            return ()
        inputs = [u_first]
        period_ns = int(round(self.T * 1e9))
        for j in range(1, samples):
            sent = self._answer_to(prev_ns + (j - self.delay) * period_ns)
            inputs.append(inputs[-1] if sent is None else self._applied(sent))
        return inputs

    def _answer_to(self, stamp_ns: int):
        """Return the (x2, u) of the command answering the state stamped ``stamp_ns``."""
        slack = 0.25 * self.T * 1e9
        for stamp, sent in reversed(self._answers.items()):
            if abs(stamp - stamp_ns) <= slack:
                return sent
            if stamp < stamp_ns - slack:
                return None
        return None

    def _applied(self, sent):
        """
        Return the chained input the command ``sent`` = (x2 of its state, u) acted with.

        It acted over the sample that starts at the last state published (self.prev), and
        its chained inputs are taken there, as the offline loop takes them.
        """
        if not self.delay or self.prev is None:
            return sent[1]            # it acts at the state it answered
        return applied_chained(sent, self.prev[1][1], self.plant_model)

    @staticmethod
    def _trim(table):
        while len(table) > MAX_PENDING:
            del table[min(table)]

    def _process(self):
        """Lockstep: publish every sample whose state (and previous control) is in."""
        while self.k_next in self.states:
            k = self.k_next
            j = k - 1 - self.delay           # the command that acted over [k - 1, k]
            if j >= 0 and j not in self.controls:
                return                       # wait for u_j
            z, stamp = self.states.pop(k)
            u = self._applied(self.controls.pop(j)) if j >= 0 else np.zeros(self.n_u)
            self._sample(k, z, stamp, u)
            self.k_next = k + 1

    def _sample(self, k, z, stamp, u_last, learn=True, inputs=None):
        """
        Learn from (z_{k-1}, u_{k-1}, z_k) (if ``learn``), then publish the estimate at z_k.

        ``inputs``: those applied since the previous state, for ``state_resolution``
        (None: u_last over one sample).
        """
        self._apply_changes()
        received_x2 = float(z[1])
        if self.quantised is not None:
            # (A non-finite state restarts the estimate from the next one.)
            z = self.quantised.update(z, (u_last,) if inputs is None else inputs)
        if not np.isfinite(z).all():
            self.bad_messages += 1
        est = self.estimator
        if est is not None and self.prev is not None and learn:
            k_prev, z_prev, u_before_prev = self.prev
            if np.isfinite(z).all() and np.isfinite(z_prev).all() and \
                    np.isfinite(u_last).all():
                target = identification_target(z_prev, u_last, z, self.T, self.target_model)
                step = est.update(z_prev, u_before_prev, target)
                if step.accepted and math.isfinite(step.error):
                    self.errors.append(abs(step.error))
                    del self.errors[:-200]
        self.u_before = u_last
        if est is None:
            fhat, grad = 0.0, np.zeros(3)
        else:
            fhat, grad = est.predict(z, u_last), est.gradient(z, u_last)
        t = Time.from_msg(stamp).nanoseconds * 1e-9
        self.last_message = estimate_message(k, t, fhat, grad, self._estimate_buffer)
        if self.context.ok():          # not shutting down
            self.pub.publish(self.last_message)
        self.published += 1
        self.prev = (k, z, u_last)
        if self.delay or self.delay_auto:
            self._headings[Time.from_msg(stamp).nanoseconds] = received_x2
            self._trim(self._headings)

    def _on_reset(self, request, response):
        if self.estimator is not None:
            self.estimator.reset()
        self.errors.clear()
        self.resets += 1
        response.success = True
        response.message = 'estimator reset: theta = 0, P = p0 I'
        self.get_logger().info(response.message)
        return response

    def _report(self, final=False):
        est = self.estimator
        values = {'kind': self.kind, 'published': self.published, 'resets': self.resets,
                  'delay_samples': self.delay,
                  'bad_messages': self.bad_messages}
        if not self.lockstep:
            values['skipped_updates'] = self.skipped_updates
            values['unpaired_updates'] = self.unpaired_updates
        if self.quantised is not None:
            # States taken after an earlier one, and coordinates whose prediction was
            # outside the rounded pose's box (an unknown drift, or an input not known).
            values['quantised_states'] = self.quantised.measured
            values['quantised_clipped'] = self.quantised.clipped
        values.update(self.publish_counts.values())
        values[FINAL_KEY] = final
        level, message = 'OK', 'stopped' if final else 'learning'
        if est is not None:
            values.update({'updates': est.n_updates, 'rejected': est.n_rejected,
                           'theta_norm': round(float(np.linalg.norm(est.theta)), 6)})
            if self.errors:
                values['mean_abs_prediction_error'] = round(float(np.mean(self.errors)), 6)
            if not np.isfinite(est.theta).all():
                level, message = 'ERROR', 'non-finite consequents'
        else:
            message = 'disabled (fhat = 0)'
        self.diagnostics.publish('estimator health', level, message, values)


def main(args=None):
    """Run the estimator node (``ros2 run t3mpc_ros estimator``)."""
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('estimator', SPECS, args) or run_node(EstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
