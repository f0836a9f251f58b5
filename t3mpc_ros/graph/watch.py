"""Watching a run: divergence as each state arrives, and the controllers' /diagnostics status."""

import dataclasses
import itertools
import math
import time
from typing import Dict, List, Tuple

import numpy as np

from t3mpc_ros.core.scenario import divergence, Scenario, Trace


class DivergenceWatch:
    """
    Every robot's states checked as they come, so that a diverging run stops at once.

    The check is simulate's (:func:`_stop`): a non-finite state (the plant then holds it,
    and the run would only end at its timeout), a chained state farther than
    ``divergence_error`` from the reference, or a unicycle beyond ``theta_limit_deg`` (the
    plant stops there too).  :meth:`poll` checks the states the monitors recorded since its
    last call; it has no subscription of its own (the plant starts once it counts its
    expected subscribers on ``state``).  Lockstep: state k (k >= 1) against reference k,
    exactly as simulate checks it.  Real time: each state against the newest reference
    received (the monitor's ``states`` and ``references``); the recorded patrol is checked
    again after the run (:func:`stopped_at`), with the reference at each state's time.

    :param monitors: ns -> the robot's :class:`Monitor` or :class:`RealtimeMonitor`.
    :param scenario: the scenario run.
    :param lockstep: the mode.
    """

    def __init__(self, monitors: Dict[str, object], scenario: Scenario, lockstep: bool):
        self.scenario = scenario
        self.monitors = monitors
        self.lockstep = lockstep
        #: ns -> (sample k in lockstep, else None; stop reason; why) of its first state
        #: that stops the run.
        self.found: Dict[str, tuple] = {}
        # Lockstep: the next sample to check; real time: the states checked so far.
        self._next = dict.fromkeys(monitors, 1 if lockstep else 0)

    def poll(self) -> None:
        """Check the states the monitors recorded since the last call."""
        for ns, monitor in self.monitors.items():
            if ns not in self.found:
                (self._poll_lockstep if self.lockstep else self._poll_realtime)(ns, monitor)

    def _poll_lockstep(self, ns: str, monitor) -> None:
        states, references = monitor.data['state'], monitor.data['reference']
        k = self._next[ns]
        while ns not in self.found and k in states and k in references:
            reason, why = _stop(self.scenario, k * self.scenario.plant.T, states[k],
                                references[k])
            if reason:
                self.found[ns] = (k, reason, why)
            k += 1
        self._next[ns] = k

    def _poll_realtime(self, ns: str, monitor) -> None:
        states = monitor.states               # stamp [ns] -> z, in arrival order
        new = len(states) - self._next[ns]
        if new <= 0 or not monitor.references:
            return
        self._next[ns] = len(states)
        r = monitor.references[-1][1]
        first = next(iter(states))
        # The newest `new` states, oldest first (reversed() of a dict does not copy it).
        for stamp, z in reversed(list(itertools.islice(reversed(states.items()), new))):
            reason, why = _stop(self.scenario, (stamp - first) * 1e-9, z, r)
            if reason:
                self.found[ns] = (None, reason,
                                  why and why + ' (of the states received, t from the first)')
                return


def trace_head(trace: Trace, count: int) -> Trace:
    """Return the first ``count`` samples of a trace."""
    return dataclasses.replace(trace, **{
        f.name: getattr(trace, f.name)[:count] for f in dataclasses.fields(Trace)
        if isinstance(getattr(trace, f.name), list)})      # the per-sample lists


def _stop(scenario: Scenario, t: float, z, r) -> Tuple[str, str]:
    """
    Return (stop reason, why) if simulate would stop at state z (time t, reference r).

    ('theta_limit', '') when a unicycle's heading atan(z2) is beyond ``theta_limit_deg``
    (where ``Plant.step`` flags the step and the plant node stops); ('diverged', why) for
    :func:`t3mpc_ros.core.scenario.divergence`; else ('', '').
    """
    plant = scenario.plant
    if plant.model == 'unicycle' and np.isfinite(z[1]) and \
            abs(math.atan(z[1])) > math.radians(plant.theta_limit_deg):
        return 'theta_limit', ''
    why = divergence(scenario, t, z, r)
    return ('diverged', why) if why else ('', '')


def stopped_at(scenario: Scenario, trace: Trace) -> tuple:
    """
    Return (j, reason, why) of the first sample j >= 1 of a trace that stops the run.

    That is, where simulate would have stopped (:func:`_stop`); (None, '', '') if none.
    simulate's run of the same scenario then has j samples.
    """
    for j in range(1, len(trace.t)):
        reason, why = _stop(scenario, trace.t[j], trace.z[j], trace.r[j])
        if reason:
            return j, reason, why
    return None, '', ''


class ControllerStatus:
    """
    The newest ``<ns>/controller: mpc`` status of every robot, as the monitor receives it.

    :param node: the monitor node (subscribes ``/diagnostics``).
    :param spaces: the robot namespaces.
    """

    def __init__(self, node, spaces: List[str]):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile
        from t3mpc_ros.nodes.common import DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS
        self.names = {_topic(ns, 'controller') + ': mpc': ns for ns in spaces}
        self.plant_names = {_topic(ns, 'plant') + ': simulation': ns for ns in spaces}
        self.link_names = {_topic(ns, 'serial_bridge') + ': link': ns for ns in spaces}
        #: ns -> the newest status of its serial bridge (the radio path's delay, issue 23).
        self.links: Dict[str, dict] = {}
        self.latest: Dict[str, dict] = {}
        #: ns -> the newest status of its simulated plant (the drive limiter's counts).
        self.plants: Dict[str, dict] = {}
        # Deeper than the publishers' 10: while bringup stops the nodes it does not spin,
        # and every node's last status (and the recorder's) arrives then; a KEEP_LAST 10
        # reader could drop a controller's final status under 10 newer arrays.
        qos = QoSProfile(history=QOS_DIAGNOSTICS.history, depth=DIAGNOSTICS_DEPTH,
                         reliability=QOS_DIAGNOSTICS.reliability,
                         durability=QOS_DIAGNOSTICS.durability)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, qos)

    def _on_diagnostics(self, msg):
        from t3mpc_ros.nodes.status import status_values
        for status in msg.status:
            ns = self.names.get(status.name)
            if ns is not None:
                self.latest[ns] = status_values(status)
            elif status.name in self.plant_names:
                self.plants[self.plant_names[status.name]] = status_values(status)
            elif status.name in self.link_names:
                self.links[self.link_names[status.name]] = status_values(status)

    def final(self, ns: str) -> bool:
        """Return whether the controller's last status (published at shutdown) is in."""
        from t3mpc_ros.nodes.common import FINAL_KEY
        return self.latest.get(ns, {}).get(FINAL_KEY) is True

    def wait_final(self, node, executor, spaces) -> None:
        """
        Spin ``node`` alone until the final status of every namespace given is in (bounded).

        The node moves from ``executor`` to an executor of its own for the wait: the shared
        EventsExecutor still holds queued events of the composed nodes that were just
        removed (``--single-process``), and spinning it would run their callbacks on
        destroyed nodes.
        """
        from rclpy.executors import SingleThreadedExecutor
        executor.remove_node(node)
        alone = SingleThreadedExecutor(context=node.context)
        alone.add_node(node)
        try:
            deadline = time.monotonic() + FINAL_STATUS_SEC
            while not all(self.final(ns) for ns in spaces) and time.monotonic() < deadline:
                alone.spin_once(timeout_sec=0.05)
        finally:
            alone.shutdown()


# Wall-clock bound for the final controller statuses to arrive once the nodes stopped [s]
# (an upper bound only: the wait ends as soon as they are all in).
FINAL_STATUS_SEC = 5.0


DIAGNOSTICS_DEPTH = 1000  # the monitor's /diagnostics queue (see ControllerStatus)


def _topic(ns: str, name: str) -> str:
    return '{}/{}'.format(ns, name) if ns else '/' + name
