"""
The controller's inputs: the subscriptions' callbacks, and the lockstep pairing by sample.

:class:`ControllerInputs` is a base of :class:`t3mpc_ros.nodes.controller.ControllerNode`
(its behaviour is documented there).  Each callback parses and checks its message (an
invalid one is dropped, counted as ``bad_messages`` and logged, throttled), then:

* in lockstep, stores the payload by its sample k (at most ``MAX_PENDING`` samples per
  input) and steps sample k once state, reference, preview and estimate for k are all in
  (``_try_lockstep``; a sample the plant sent again is answered again);
* in real time, feeds the watchdog, keeps the newest previews and estimates and lets the
  state be answered once its estimate is in (:mod:`t3mpc_ros.nodes.controller_realtime`).

``delay_samples: -1`` (auto) takes the link's measured delay from /diagnostics
(``_on_diagnostics``, core.delay.auto_delay).
"""

import time

import numpy as np
from rclpy.time import Time

from t3mpc_ros.core.delay import auto_delay
from t3mpc_ros.nodes.layouts import parse_estimate, parse_preview

INPUTS = ('state', 'reference', 'reference_preview', 'estimate')
MAX_PENDING = 200


class ControllerInputs:
    """The input callbacks of the controller (a base class of ControllerNode)."""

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

    # ------------------------------------------------------------- lockstep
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
