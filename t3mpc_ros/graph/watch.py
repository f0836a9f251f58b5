"""Watching a run: divergence as each state arrives, and the controllers' /diagnostics status."""

import time
from typing import Dict, List


class DivergenceWatch:
    """
    Every robot's states checked as they come, so that a diverging run stops at once.

    The check is simulate's (:func:`t3mpc_ros.core.run_metrics.stop_reason`): a non-finite
    state (the plant then holds it, and the run would only end at its timeout), a chained
    state farther than ``divergence_error`` from the reference, or a unicycle beyond
    ``theta_limit_deg`` (the plant stops there too).  The monitors check each state as it
    arrives (``found``); :meth:`poll` collects what they found.  Lockstep: state k (k >= 1)
    against reference k, exactly as simulate checks it.  Real time: each state against the
    newest reference received; the patrol's samples are checked again as they are paired,
    with the reference at each state's time (``RunMetrics.stopped``).

    :param monitors: ns -> the robot's :class:`Monitor` or :class:`RealtimeMonitor`.
    """

    def __init__(self, monitors: Dict[str, object]):
        self.monitors = monitors
        #: ns -> (sample k in lockstep, else None; stop reason; why) of its first state
        #: that stops the run.
        self.found: Dict[str, tuple] = {}

    def poll(self) -> None:
        """Collect the stopping states the monitors found since the last call."""
        for ns, monitor in self.monitors.items():
            if ns not in self.found and monitor.found is not None:
                self.found[ns] = monitor.found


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
