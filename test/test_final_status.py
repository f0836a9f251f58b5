"""
The status a node publishes as it shuts down says it stopped, never ``running``.

Issue 10: the plant's last /diagnostics status (``final`` true, published at shutdown)
still said ``running``.  Each node is built in this process on a fresh Context and its
status is read from what ``Diagnostics.publish`` sent.
"""

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.parameter import Parameter
from ros_helpers import ros_context  # noqa: F401
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.plant import PlantNode


def _statuses(node):
    """Wrap the node's Diagnostics.publish; return the list of (level, message, values)."""
    sent = []
    publish = node.diagnostics.publish_all

    def record(statuses):
        for status in statuses:
            sent.append((status.level, status.message,
                         {pair.key: pair.value for pair in status.values}))
        return publish(statuses)

    node.diagnostics.publish_all = record
    return sent


def test_final_statuses_say_stopped(ros_context):  # noqa: F811
    for cls, overrides in ((PlantNode, {'lockstep': False}), (PlantNode, {'lockstep': True}),
                           (ControllerNode, {}), (EstimatorNode, {})):
        node = cls(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        try:
            sent = _statuses(node)
            node._report()
            node._report(final=True)
        finally:
            node.destroy_node()
        (_, running, periodic), (level, message, final) = sent
        assert periodic['final'] == 'False' and final['final'] == 'True'
        assert message == 'stopped' and level == DiagnosticStatus.OK, (cls, overrides, sent)
        assert running != 'stopped', (cls, sent)
