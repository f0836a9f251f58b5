"""
The run's monitors: every sample of the chained state, reference, command, estimate, truth.

:class:`Monitor` pairs lockstep samples by their index; :class:`RealtimeMonitor` pairs real-time
states with the command, estimate and truth carrying their stamp and the reference at their
time.
"""

import bisect
from typing import List, Optional

import numpy as np

from t3mpc_ros.core.mpc import command_to_chained
from t3mpc_ros.core.scenario import Scenario, Trace, trace_from_samples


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
    A node's subscriptions that record every sample of one robot in lockstep.

    Samples are keyed by k = round(stamp / T), so they pair exactly, and the command of
    sample k is the ``control`` message stamped t_k.  (Real time: :class:`RealtimeMonitor`.)
    """

    def __init__(self, node, ns: str, scenario: Scenario, subscribe_state: bool = True):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        names = ('state', 'reference', 'control', 'estimate', 'truth')
        self.data = {name: {} for name in names}
        self._complete = 0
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
        self.data[name][k] = value

    def _vector(self, name, msg):
        stamp = msg.header.stamp
        k = int(round((stamp.sec + stamp.nanosec * 1e-9) / self.T))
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
        return bool(self.data['state'])

    def complete(self) -> int:
        """Return the number of leading samples for which everything was recorded."""
        # Incremental: called after every spin slice, so it must not rescan from k = 0
        # (a rescan made the monitor fall behind and lose samples on long runs).
        k = self._complete
        while all(k in table for table in self.data.values()):
            k += 1
        self._complete = k
        return k

    def trace(self, limit: Optional[int] = None) -> Trace:
        """Build the Trace of the recorded samples (at most ``limit``), as ClosedLoop does."""
        count = self.complete() if limit is None else min(self.complete(), limit)
        return trace_from_samples(self.scenario, self.data, count)


class RealtimeMonitor:
    """
    Record one robot's real-time run, paired by the stamp of each state.

    The run is the patrol: it starts at the reference's t_0 (known from the first preview
    with k >= 1: t_0 = t_k - k T; before it the reference holds its first sample) and its
    samples are the states stamped t >= t_0, in order.  Sample j pairs state j with the
    input the robot got after it, the estimate and the truth carrying its stamp, and the
    reference at its time, interpolated between the reference samples around it (the
    plant's clock and the reference's grid are independent).  The input is the one the
    plant reports having integrated, in the truth of the next state it published: a
    command that came late (the one before held), a watchdog stop (stamped with the
    controller's time, not a state's: the command table never pairs it) and the plant's
    own timeout zero are all what they were, so the rates are those the robot went
    through.  Without that truth (the radio path, or the last sample before the next
    state is in) it is the command stamped like state j, or the one before when there is
    none.  States left without their command (late or lost) are counted in ``missed``.
    The state before the first of the patrol is sample -1: the robot is already moving
    when the patrol starts (it drove to the held first reference sample), so the rates
    of the first sample are measured from the input it had then, not from rest.

    :param node: the monitor node.
    :param ns: the robot namespace.
    :param scenario: the scenario run.
    :param truth: subscribe ``truth`` (False on the radio path: NaN is used).
    :param subscribe_state: subscribe ``state`` now; False: at :meth:`subscribe_state`
        (``--per-robot``: the plants, which wait for this reader, start together once every
        robot's process is up, not while the others still start).
    """

    def __init__(self, node, ns: str, scenario: Scenario, truth: bool = True,
                 subscribe_state: bool = True):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        self.truth = truth
        self.t0 = None
        self.states = {}          # stamp [ns] -> z
        self._order = []          # state stamps in arrival order (= stamp order: one writer)
        self._first = None        # index in _order of the first state of the patrol
        self.controls = {}        # stamp [ns] -> u (the stamp of the state it answers)
        self.estimates = {}       # round(t / PAIR) -> fhat
        self.truths = {}          # round(t / PAIR) -> F + d
        self.applied = {}         # round(t / PAIR) -> the input integrated up to t (3,)
        self.references = []      # (t [s], r) in arrival order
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
        self.missed = 0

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

    def drop_preview(self) -> None:
        """
        Unsubscribe ``reference_preview`` once t_0 is known (called between spin slices).

        The monitor reads only t_0 from it, and the previews are the largest messages of
        the graph (n rows of 5): a fleet's monitor would otherwise take every one of them.
        """
        if self.t0 is not None and 'reference_preview' in self.subscriptions:
            self._node.destroy_subscription(self.subscriptions.pop('reference_preview'))

    # Estimates and truths carry t as float64 seconds (resolution ~0.4 us today): they are
    # keyed to 10 us, and looked up at the state's key and its neighbours.
    _PAIR = 1e-5

    @staticmethod
    def _ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    @staticmethod
    def _xyz(msg) -> np.ndarray:
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z])

    def _state(self, msg):
        stamp = self._ns(msg.header.stamp)
        if stamp not in self.states:
            self._order.append(stamp)
        self.states[stamp] = self._xyz(msg)

    def _control(self, msg):
        self.controls[self._ns(msg.header.stamp)] = self._xyz(msg)

    def _reference(self, msg):
        self.references.append((self._ns(msg.header.stamp) * 1e-9, self._xyz(msg)))

    def _preview(self, msg):
        k, t = msg.data[0], msg.data[1]
        if self.t0 is None and k >= 1:
            self.t0 = t - k * self.T

    # The monitor takes every message of every robot (a fleet of 10: 3000 a second), so it
    # reads t_k and the first value where the layouts put them (docs/graph.md: k, t_k,
    # then the values) instead of checking each layout in full as the nodes do.
    def _estimate(self, msg):
        data = msg.data
        if len(data) >= 3:
            self.estimates[int(round(data[1] / self._PAIR))] = data[2]

    def _truth(self, msg):
        data = msg.data
        if len(data) >= 3:
            key = int(round(data[1] / self._PAIR))
            self.truths[key] = data[2]
            if len(data) >= 6:
                self.applied[key] = np.array(data[3:6])

    def _lookup(self, table, stamp_ns):
        key = int(round(stamp_ns * 1e-9 / self._PAIR))
        for candidate in (key, key - 1, key + 1):
            if candidate in table:
                return table[candidate]
        return None

    def _run_stamps(self) -> List[int]:
        if self.t0 is None:
            return []
        if self._first is None:
            start = int(round(self.t0 * 1e9)) - 1000    # 1 us: t_0 itself is in
            self._first = bisect.bisect_left(self._order, start)
        return self._order[self._first:]

    def states_seen(self) -> bool:
        """Return whether a state has come in."""
        return bool(self._order)

    def _before_patrol(self) -> Optional[int]:
        """Return the stamp of the newest answered state before the patrol, if any."""
        for stamp in reversed(self._order[:self._first or 0]):
            if stamp in self.controls:
                return stamp
        return None

    def _applied_after(self, index: int) -> Optional[np.ndarray]:
        """
        Return the chained input the robot got after state ``_order[index]``, if reported.

        The plant's truth of the next state it published carries the input it integrated
        over the last sample before it (after a late tick, the last of those it caught up;
        they share one command unless its timeout zeroed the rest, and then the zero is what
        came last).  A unicycle's (v, omega) is mapped to the chained inputs at the state's
        heading, as the controller maps its commands (and as the trace maps them back).
        """
        if index + 1 >= len(self._order):
            return None
        applied = self._lookup(self.applied, self._order[index + 1])
        if applied is None:
            return None
        if self.scenario.plant.model != 'unicycle':
            return np.array(applied, float)
        z = self.states[self._order[index]]
        return np.append(command_to_chained(z[1], applied[:2]), 0.0)

    def complete(self) -> int:
        """Return the number of samples of the patrol whose state has been answered or passed."""
        if self.t0 is None or not self._order:
            return 0
        self._run_stamps()
        count = len(self._order) - self._first
        return max(0, count - (0 if self._order[-1] in self.controls else 1))

    def _reference_at(self, t: float, times: np.ndarray, values: np.ndarray) -> np.ndarray:
        i = int(np.searchsorted(times, t, side='right'))
        if i == 0:
            return values[0]
        if i == len(times):
            return values[-1]
        t_a, t_b = times[i - 1], times[i]
        w = (t - t_a) / (t_b - t_a) if t_b > t_a else 0.0
        return values[i - 1] + w * (values[i] - values[i - 1])

    def trace(self, limit: Optional[int] = None) -> Trace:
        """Build the Trace of the patrol's samples (at most ``limit`` and the scenario's steps)."""
        stamps = self._run_stamps()[:self.complete()]
        if limit is not None:
            stamps = stamps[:limit]
        # Reference samples by time (held samples before t_0 are r_0 too); a re-sent stamp
        # keeps its newest value.
        by_time = dict(self.references)
        times = np.array(sorted(by_time))
        values = np.array([by_time[t] for t in times]) if len(times) else np.zeros((1, 3))
        data = {name: {} for name in ('state', 'reference', 'control', 'estimate', 'truth')}
        u_prev, fhat_prev = np.zeros(3), 0.0
        first = self._first or 0
        # Sample -1 is the state before the patrol with the input the plant reports after
        # it; without that report, the newest answered state before the patrol.
        u_before = self._applied_after(first - 1) if first >= 1 and stamps else None
        before = self._order[first - 1] if u_before is not None else self._before_patrol()
        if u_before is None and before is not None:
            u_before = self.controls[before]
        if before is not None:
            # Sample -1: the robot is moving when the patrol starts (it drove to the held
            # first reference sample), so the first rates are measured from this input.
            u_prev = u_before
            fhat = self._lookup(self.estimates, before)
            fhat_prev = 0.0 if fhat is None else fhat
            data['state'][-1] = self.states[before]
            data['control'][-1] = u_prev
            data['estimate'][-1] = fhat_prev
        self.missed = 0
        # Entry j's input is the one reported with the next state; a plant that caught up
        # after a late tick published only the last of the samples it integrated, so the
        # inputs of entries j - 1 and j are that many samples apart, and the rates are taken
        # over them (gaps).
        gaps, period = [], self.T * 1e9
        last = before
        for j, stamp in enumerate(stamps):
            u = self.controls.get(stamp)
            if u is None:
                self.missed += 1
            applied = self._applied_after(first + j)
            # Without the plant's report (the radio path) the input of entry j is the
            # command answering state j, and the one before answered the state before: a
            # sample without a state between them (a SEAL tick) makes them two apart.
            gap = 1 if last is None else max(1, int(round((stamp - last) / period)))
            last = stamp
            if applied is not None:
                u = applied
                gap = max(1, int(round((self._order[first + j + 1] - stamp) / period)))
            elif u is None:
                u = u_prev
            gaps.append(gap)
            fhat = self._lookup(self.estimates, stamp)
            fhat = fhat_prev if fhat is None else fhat
            truth = self._lookup(self.truths, stamp) if self.truth else None
            data['state'][j] = self.states[stamp]
            data['reference'][j] = self._reference_at(stamp * 1e-9, times, values)
            data['control'][j] = u
            data['estimate'][j] = fhat
            if truth is not None:
                data['truth'][j] = truth
            u_prev, fhat_prev = u, fhat
        trace = trace_from_samples(self.scenario, data, len(stamps))
        trace.gaps = gaps[:len(trace.t)]
        return trace
