"""
``reference``: publishes the reference r_k and a preview of the next samples.

``reference`` (geometry_msgs/Vector3Stamped) carries r_k, ``reference_preview``
(std_msgs/Float64MultiArray, layout in docs/graph.md) r_{k+1..k+n} and the reference inputs.
Kinds: chaotic (the corrected hyperchaotic (62) or the printed form; optionally keyed),
pulse, sine, constant and feasible (a kinematically feasible path for the two-input robot,
with its inputs).  With use_sim_time the node publishes sample k when ``/clock`` reaches
t_k (lockstep).  Its status on /diagnostics counts the messages published per topic (and a
last one at shutdown has the final counts).

Real time.  The patrol starts when the loop is closed: with ``start_on: ready`` (default)
the node holds its first sample (sample 0, re-stamped with the time of each publication)
until the controller's latched ``controller_ready`` (std_msgs/Bool) reads True, i.e. every
controller input is fresh and a command was computed from them; ``start_on: now`` starts
at once.  At the start, t_0 = now + T, and sample k is stamped t_k = t_0 + k T on a
wall-clock grid and published up to one period *before* t_k, with ``preview_lead`` extra
preview rows: the controller takes the reference at the time of each state it answers
from the newest preview (interpolating between rows), so the reference is never on the
path from a state to its command.  Held samples have k = 0; the first message with k >= 1
fixes t_0 = t_k - k T.

Keyed patrol: with ``key_file`` or ``key_env`` set, the chaotic initial condition is derived
from HMAC-SHA256(key, patrol_id): unpredictable without the key, reproducible with it.  The
key is read from the file or environment variable named by the parameter, never from YAML,
and never logged.  With ``key_horizon`` > 0 (needs the key) the route is also re-seeded
every key_horizon seconds (docs/patrol.md); the node holds the key, so the preview of the
next segments is exact.
"""

from geometry_msgs.msg import Vector3Stamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Bool, Float64MultiArray

from t3mpc_ros.core.references import make_reference, ReferenceSettings
from t3mpc_ros.link import load_key
from t3mpc_ros.nodes.common import (Diagnostics, FINAL_KEY, FinalStatus, PublishCounts, QOS_DATA,
                                    QOS_READY, READY_TOPIC, run_node)
from t3mpc_ros.nodes.layouts import PREVIEW_LABELS, preview_message
from t3mpc_ros.nodes.messages import MultiArrayBuffer
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec, reason_from
from t3mpc_ros.nodes.scenario_params import reference_settings, settings_specs
from t3mpc_ros.nodes.startup import destroy_on_failure

STRUCTURAL = ('kind', 'T', 'form', 'x0', 'time_scale', 'warmup', 'channels', 'feasible_x0',
              'key_horizon', 'key_blend', 'key_kick', 'key_spread')

SPECS = settings_specs(ReferenceSettings, read_only=STRUCTURAL) + [
    ParamSpec('preview_length', 10, 'number of future samples in reference_preview (the '
              'MPC horizon)', range=(1, 1000), read_only=True),
    ParamSpec('key_file', '', 'file holding the patrol key (32-128 hex digits, mode 600); empty '
              '= not keyed', read_only=True),
    ParamSpec('key_env', '', 'environment variable holding the patrol key in hex; empty = '
              'not keyed', read_only=True),
    ParamSpec('patrol_id', '', 'patrol id mixed with the key into the initial condition',
              read_only=True),
    ParamSpec('start_on', 'ready', 'real time: start the patrol when the controller reports '
              'all its inputs fresh (ready, on controller_ready), or at once (now); until '
              'then the first sample is held', choices=('ready', 'now'), read_only=True),
    ParamSpec('preview_lead', 5, 'real time: preview rows beyond preview_length, so that a '
              'state up to this many samples newer than the newest preview still finds its '
              'reference (the preview is published ahead of time)', range=(1, 1000),
              read_only=True),
]

# Real time: sample k is published when now >= t_k - PUBLISH_AHEAD * T, and a stall of
# more than CATCH_UP samples is skipped rather than published in a burst.
PUBLISH_AHEAD = 1
CATCH_UP = 10


class ReferenceNode(FinalStatus, Node):
    """
    The reference generator.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node.
    """

    @destroy_on_failure
    def __init__(self, node_name: str = 'reference', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS, cross_check=reason_from(reference_settings))
        values = self.params.values
        key = None
        if values['key_file'] or values['key_env']:
            key = load_key(values['key_file'] or None, values['key_env'] or None)
        self.keyed = key is not None
        self.key, self.patrol_id = key, values['patrol_id']
        self.reference = make_reference(reference_settings(values), key=key,
                                        patrol_id=values['patrol_id'])
        self.T = self.reference.T
        self.n = int(values['preview_length'])
        self.publish_counts = PublishCounts(self)
        create = self.publish_counts.create_publisher
        self.ref_pub = create(Vector3Stamped, 'reference', QOS_DATA)
        self.preview_pub = create(Float64MultiArray, 'reference_preview', QOS_DATA)
        self._preview_buffer = MultiArrayBuffer(PREVIEW_LABELS)
        self._ref_msg = Vector3Stamped()
        self._ref_msg.header.frame_id = 'chained'
        self.diagnostics = Diagnostics(self, 'reference')
        self.k = -1
        self.published = 0
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self.start_on = values['start_on']
        self.rows = self.n
        self.ready = False       # the controller's latest readiness
        self.t0_ns = None        # real time: t_0 of the patrol (None: first sample held)
        self.held = 0            # held samples published
        if self.sim_time:
            self.create_subscription(ClockMsg, '/clock', self._on_clock, 10)
        else:
            self.rows = self.n + int(values['preview_lead'])
            if self.start_on == 'ready':
                self.create_subscription(Bool, READY_TOPIC, self._on_ready, QOS_READY)
            self.create_timer(self.T, self._on_timer, clock=wall)
        self.create_timer(1.0, self._report, clock=wall)

    def _rebuild(self):
        """Apply accepted parameter changes at a sample boundary."""
        if self.params.apply_pending():
            self.reference = make_reference(reference_settings(self.params.values),
                                            key=self.key, patrol_id=self.patrol_id)

    def publish(self, k: int, stamp: Time):
        """Publish r_k and the preview r_{k+1..k+rows} stamped ``stamp``."""
        if not self.context.ok():      # shutting down
            return
        self._rebuild()
        r = self.reference.value(k)
        msg = self._ref_msg             # refilled: publish serializes at once
        msg.header.stamp = stamp.to_msg()
        vector = msg.vector
        vector.x, vector.y, vector.z = float(r[0]), float(r[1]), float(r[2])
        self.ref_pub.publish(msg)
        self.preview_pub.publish(preview_message(
            k, stamp.nanoseconds * 1e-9, self.reference.preview(k, self.rows),
            self.reference.input_preview(k, self.rows), self._preview_buffer))
        self.published += 1

    def _on_clock(self, msg: ClockMsg):
        t = Time.from_msg(msg.clock)
        k = int(round(t.nanoseconds * 1e-9 / self.T))
        # A repeated /clock (the plant re-sends a held sample) re-sends r_k too, so that a
        # subscriber that matched late still gets it; the controller ignores duplicates.
        if k >= self.k:
            self.k = k
            self.publish(k, Time(nanoseconds=int(round(k * self.T * 1e9))))

    def _on_ready(self, msg: Bool):
        if bool(msg.data) and not self.ready and self.t0_ns is None:
            self.get_logger().info('controller ready: the patrol starts')
        self.ready = bool(msg.data)

    def _on_timer(self):
        now = self.get_clock().now().nanoseconds
        period = int(round(self.T * 1e9))
        if self.t0_ns is None:
            if not (self.ready or self.start_on == 'now'):
                self.held += 1
                self.publish(0, Time(nanoseconds=now))
                return
            self.t0_ns = now + period
        due = (now - self.t0_ns) // period + PUBLISH_AHEAD      # newest k with t_k - T <= now
        if due - self.k > CATCH_UP:
            self.k = due - CATCH_UP
        while self.k < due:
            self.k += 1
            self.publish(self.k, Time(nanoseconds=self.t0_ns + self.k * period))

    def _report(self, final=False):
        values = {'sample': self.k, 'published': self.published, 'keyed': self.keyed,
                  'preview_length': self.n, 'preview_rows': self.rows}
        if not self.sim_time:
            values.update({'start_on': self.start_on, 'started': self.t0_ns is not None,
                           'held_samples': self.held, 'controller_ready': self.ready})
        values.update(self.publish_counts.values())
        values[FINAL_KEY] = final
        self.diagnostics.publish('reference', 'OK', self.reference.name, values)


def main(args=None):
    """Run the reference node (``ros2 run t3mpc_ros reference``)."""
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    return check_startup('reference', SPECS, args) or run_node(ReferenceNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
