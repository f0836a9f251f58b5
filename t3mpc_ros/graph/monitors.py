"""
The run's monitors: one robot's messages paired into samples and their figures, as they come.

:class:`Monitor` (lockstep) and :class:`RealtimeMonitor` feed the one pairing of
:mod:`t3mpc_ros.core.pairing` (``report`` feeds it a bag) and hand each final sample to a
:class:`t3mpc_ros.core.run_metrics.RunMetrics`, so that what they keep does not grow with the
run's duration.  Each state is checked as it comes for where simulate would stop
(``found``; :class:`t3mpc_ros.graph.watch.DivergenceWatch` reads it).
"""

from typing import Optional

import numpy as np

from t3mpc_ros.core.pairing import LockstepPairing, RealtimePairing, sample_index
from t3mpc_ros.core.run_metrics import RunMetrics, stop_reason
from t3mpc_ros.core.scenario import Scenario


def _matched(node, prefix: str, subscriptions, names) -> bool:
    """
    Return whether each named topic has a publisher matched to its subscription.

    Matched is DDS endpoint matching, which delivery needs.  The graph's publisher count
    comes from separate discovery traffic: a writer can be in the graph before it has
    matched this reader, and what it publishes meanwhile is lost to the reader (a volatile
    topic).  A topic without a subscription here falls back to the graph count.
    """
    for name in names:
        subscription = subscriptions.get(name)
        if subscription is None:
            if node.count_publishers(prefix + name) == 0:
                return False
        elif subscription.get_publisher_count() == 0:
            return False
    return True


class Monitor:
    """
    A node's subscriptions that pair one robot's lockstep samples and take their figures.

    Samples are keyed by k = round(stamp / T), so they pair exactly, and the command of
    sample k is the ``control`` message stamped t_k (:class:`LockstepPairing`).  State k
    (k >= 1) is checked against reference k as simulate checks it.  (Real time:
    :class:`RealtimeMonitor`.)

    :param keep_trace: also keep the Trace (``run.trace``; tests): memory then grows.
    """

    def __init__(self, node, ns: str, scenario: Scenario, subscribe_state: bool = True,
                 keep_trace: bool = False):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        self.pairing = LockstepPairing()
        self.run = RunMetrics(scenario, keep_trace)
        #: (sample k, stop reason, why) of the first state where simulate would stop.
        self.found = None
        self._seen = False
        prefix = (ns + '/') if ns else ''
        self._node, self._prefix = node, prefix
        self.subscriptions = {}
        for topic, kind in (('reference', Vector3Stamped), ('control', Vector3Stamped)):
            self.subscriptions[topic] = node.create_subscription(
                kind, prefix + topic, lambda msg, name=topic: self._vector(name, msg), QOS_DATA)
        self.subscriptions['estimate'] = node.create_subscription(
            Float64MultiArray, prefix + 'estimate', self._estimate, QOS_DATA)
        self.subscriptions['truth'] = node.create_subscription(
            Float64MultiArray, prefix + 'truth', self._truth, QOS_DATA)
        if subscribe_state:
            self.subscribe_state()

    def subscribe_state(self) -> None:
        """Subscribe ``state`` (once): a plant that waits for its readers then starts."""
        if 'state' not in self.subscriptions:
            from geometry_msgs.msg import Vector3Stamped
            from t3mpc_ros.nodes.common import QOS_DATA
            self.subscriptions['state'] = self._node.create_subscription(
                Vector3Stamped, self._prefix + 'state',
                lambda msg: self._vector('state', msg), QOS_DATA)

    def matched(self, names) -> bool:
        """Return whether each of these topics has a publisher matched to this monitor."""
        return _matched(self._node, self._prefix, self.subscriptions, names)

    def _put(self, name, k, value):
        pairing = self.pairing
        pairing.add(name, k, value)
        if name in ('state', 'reference'):
            self._seen = self._seen or name == 'state'
            z, r = pairing.value('state', k), pairing.value('reference', k)
            if self.found is None and k >= 1 and z is not None and r is not None:
                reason, why = stop_reason(self.scenario, k * self.T, z, r)
                if reason:
                    self.found = (k, reason, why)
        for sample in pairing.take():
            self.run.add(sample)

    def _vector(self, name, msg):
        stamp = msg.header.stamp
        k = sample_index(stamp.sec + stamp.nanosec * 1e-9, self.T)
        self._put(name, k, np.array([msg.vector.x, msg.vector.y, msg.vector.z]))

    def _estimate(self, msg):
        from t3mpc_ros.nodes.layouts import parse_estimate
        k, _, fhat, _ = parse_estimate(msg)
        self._put('estimate', k, fhat)

    def _truth(self, msg):
        from t3mpc_ros.nodes.layouts import parse_truth
        k, _, value, _ = parse_truth(msg)
        self._put('truth', k, value)

    def states_seen(self) -> bool:
        """Return whether a state has come in."""
        return self._seen

    def complete(self) -> int:
        """Return the number of leading samples for which everything was recorded."""
        return self.pairing.count

    def finish(self) -> None:
        """End the run (lockstep: every sample is final as it completes)."""

    def result(self) -> Optional[dict]:
        """Return the run's figures (``metrics`` keys; None without a sample)."""
        return self.run.result()


class RealtimeMonitor:
    """
    Record one robot's real-time run, paired by the stamp of each state.

    The pairing is :class:`t3mpc_ros.core.pairing.RealtimePairing` (the run is the patrol
    from the reference's t_0; each state with the input the plant reports having applied
    after it, the estimate and truth of its stamp and the reference at its time); each
    state is checked against the newest reference received.  States whose own command
    never came are counted in ``missed``.

    :param node: the monitor node.
    :param ns: the robot namespace.
    :param scenario: the scenario run.
    :param truth: subscribe ``truth`` (False on the radio path: NaN is used).
    :param subscribe_state: subscribe ``state`` now; False: at :meth:`subscribe_state`
        (``--per-robot``: the plants, which wait for this reader, start together once every
        robot's process is up, not while the others still start).
    :param keep_trace: also keep the Trace (``run.trace``; tests): memory then grows.
    """

    def __init__(self, node, ns: str, scenario: Scenario, truth: bool = True,
                 subscribe_state: bool = True, keep_trace: bool = False):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        self.truth = truth
        self.pairing = RealtimePairing(self.T, scenario.plant.model == 'unicycle', truth)
        self.run = RunMetrics(scenario, keep_trace)
        #: (None, stop reason, why) of the first state received where simulate would stop.
        self.found = None
        self._first = None        # stamp [ns] of the first state received
        prefix = (ns + '/') if ns else ''
        self._node, self._prefix = node, prefix
        create = node.create_subscription
        self.subscriptions = {}
        if subscribe_state:
            self.subscribe_state()
        for name, kind, callback in (
                ('control', Vector3Stamped, self._control),
                ('reference', Vector3Stamped, self._reference),
                ('reference_preview', Float64MultiArray, self._preview),
                ('estimate', Float64MultiArray, self._estimate),
                ('truth', Float64MultiArray, self._truth)):
            if name != 'truth' or truth:
                self.subscriptions[name] = create(kind, prefix + name, callback, QOS_DATA)

    def subscribe_state(self) -> None:
        """Subscribe ``state`` (once): a plant that waits for its readers then starts."""
        if 'state' not in self.subscriptions:
            from geometry_msgs.msg import Vector3Stamped
            from t3mpc_ros.nodes.common import QOS_DATA
            self.subscriptions['state'] = self._node.create_subscription(
                Vector3Stamped, self._prefix + 'state', self._state, QOS_DATA)

    def matched(self, names) -> bool:
        """Return whether each of these topics has a publisher matched to this monitor."""
        return _matched(self._node, self._prefix, self.subscriptions, names)

    @property
    def t0(self) -> Optional[float]:
        """Return the patrol's start t_0 [s] once a preview gave it, else None."""
        return self.pairing.t0

    @property
    def missed(self) -> int:
        """Return the samples of the run whose own command never came."""
        return self.run.missed

    def drop_preview(self) -> None:
        """
        Unsubscribe ``reference_preview`` once t_0 is known (called between spin slices).

        The monitor reads only t_0 from it, and the previews are the largest messages of
        the graph (n rows of 5): a fleet's monitor would otherwise take every one of them.
        """
        if self.t0 is not None and 'reference_preview' in self.subscriptions:
            self._node.destroy_subscription(self.subscriptions.pop('reference_preview'))

    @staticmethod
    def _ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    @staticmethod
    def _xyz(msg) -> np.ndarray:
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z])

    def _feed(self) -> None:
        for sample in self.pairing.take():
            self.run.add(sample)

    def _state(self, msg):
        stamp, z = self._ns(msg.header.stamp), self._xyz(msg)
        self._first = stamp if self._first is None else self._first
        r = self.pairing.newest_reference
        if self.found is None and r is not None:
            reason, why = stop_reason(self.scenario, (stamp - self._first) * 1e-9, z, r)
            if reason:
                self.found = (None, reason,
                              why and why + ' (of the states received, t from the first)')
        self.pairing.add_state(stamp, z)
        self._feed()

    def _control(self, msg):
        self.pairing.add_control(self._ns(msg.header.stamp), self._xyz(msg))
        self._feed()

    def _reference(self, msg):
        self.pairing.add_reference(self._ns(msg.header.stamp), self._xyz(msg))
        self._feed()

    def _preview(self, msg):
        self.pairing.add_preview(msg.data[0], msg.data[1])
        self._feed()

    # The monitor takes every message of every robot (a fleet of 10: 3000 a second), so it
    # reads t_k and the first value where the layouts put them (docs/graph.md: k, t_k,
    # then the values) instead of checking each layout in full as the nodes do.
    def _estimate(self, msg):
        data = msg.data
        if len(data) >= 3:
            self.pairing.add_estimate(data[1], data[2])
            self._feed()

    def _truth(self, msg):
        data = msg.data
        if len(data) >= 3:
            self.pairing.add_truth(data[1], data[2],
                                   np.array(data[3:6]) if len(data) >= 6 else None)
            self._feed()

    def states_seen(self) -> bool:
        """Return whether a state has come in."""
        return self._first is not None

    def complete(self) -> int:
        """Return the number of samples of the patrol paired so far."""
        return self.pairing.count

    def finish(self) -> None:
        """End the run: pair the samples still open with what came."""
        for sample in self.pairing.finish():
            self.run.add(sample)

    def result(self) -> Optional[dict]:
        """Return the run's figures (``metrics`` keys; None without a sample)."""
        return self.run.result()
