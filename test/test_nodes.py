"""
The four nodes of the graph, in-process and as processes, seen through ROS itself.

In-process tests build the node under test on the test's own Context (ros_helpers'
fixtures) with ``context=``, ``parameter_overrides=`` or ``cli_args=``; a probe node beside
it reads the graph as ``ros2 topic list -t`` does, calls the real parameter and reset
services (as ``ros2 param describe/set`` and ``ros2 service call`` do) and plays the other
nodes' part by publishing their topics.  Process tests run a node module as a child (a bad
start-up YAML exits 2) and the ``controller`` executable of a colcon install tree, found the
way ``ros2 run`` finds it.

Inputs fed to the real-time controller: z = (0.5, -0.5, 0.5), r = 0 over the horizon,
fhat = 0.  The paper-mode MPC then commands u = (-13.0, 13.0, -12.5) in steady state
(measured with the core), far from zero, so a zero command is always the watchdog's and
never a computed one.  Accepted parameter changes are checked where they act: commands
stamped after the set_parameters response were computed after the change was accepted, so
they must all obey it (u2 <= the new u_max, |dv| <= a_max T across a robot-MPC rebuild, a
raised input_timeout releasing the watchdog, a new F or d in the plant's truth).
"""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
from typing import Any, Dict, List, Optional, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.time import Time
from ros_helpers import (child_env, DEADLINE_SEC, executor, LineReader,  # noqa: F401
                         ParamClient, probe, ros2_run_lookup, ros_context, spin_until,
                         spun, topic_types, wait_for_future)
from std_msgs.msg import Bool, Float64MultiArray
from std_srvs.srv import Trigger
from t3mpc_ros.nodes import controller as controller_module
from t3mpc_ros.nodes import estimator as estimator_module
from t3mpc_ros.nodes import plant as plant_module
from t3mpc_ros.nodes import reference as reference_module
from t3mpc_ros.nodes.common import QOS_DATA, QOS_READY, READY_TOPIC
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.layouts import (estimate_message, parse_estimate, parse_truth,
                                     preview_message)
from t3mpc_ros.nodes.plant import PlantNode
from t3mpc_ros.nodes.reference import ReferenceNode
import yaml

VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'
MULTIARRAY = 'std_msgs/msg/Float64MultiArray'
Z_FED = (0.5, -0.5, 0.5)        # the state the probe feeds the controller
T = 0.02

CLASSES = {'plant': PlantNode, 'reference': ReferenceNode, 'estimator': EstimatorNode,
           'controller': ControllerNode}
SPECS = {'plant': plant_module.SPECS, 'reference': reference_module.SPECS,
         'estimator': estimator_module.SPECS, 'controller': controller_module.SPECS}
# rclpy declares these itself on every node.
RCLPY_OWN = {'use_sim_time', 'start_type_description_service'}


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------

@pytest.fixture
def spawn(ros_context, executor):  # noqa: F811
    """Return make(name, overrides=None, **kwargs): build a node on the test's Context."""
    with spun(executor) as add:
        def make(name: str, overrides: Optional[Dict[str, Any]] = None, **kwargs):
            parameters = [Parameter(k, value=v) for k, v in (overrides or {}).items()]
            return add(CLASSES[name](context=ros_context, parameter_overrides=parameters,
                                     **kwargs))

        yield make


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class Recorder:
    """Record (stamp seconds or None, message) of a topic on the probe."""

    def __init__(self, probe, kind, topic: str, qos=QOS_DATA):  # noqa: F811
        self.items: List[Tuple[Optional[float], Any]] = []
        probe.create_subscription(kind, topic, self._on_message, qos)

    def _on_message(self, msg) -> None:
        header = getattr(msg, 'header', None)
        self.items.append((None if header is None else _seconds(header.stamp), msg))

    def __len__(self) -> int:
        return len(self.items)


def _vector(msg: Vector3Stamped) -> np.ndarray:
    return np.array([msg.vector.x, msg.vector.y, msg.vector.z])


def _is_zero(msg: Vector3Stamped) -> bool:
    return bool(np.all(_vector(msg) == 0.0))


def _twist(msg) -> np.ndarray:
    twist = msg.twist if isinstance(msg, TwistStamped) else msg
    return np.array([twist.linear.x, twist.angular.z])


def _mpc_statuses(diagnostics: Recorder, name: str = '/controller: mpc'):
    return [s for _, msg in diagnostics.items for s in msg.status if s.name == name]


def _values(status) -> Dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


class Feeder:
    """
    Publish the controller's four inputs from the probe at 1/T, stamped with wall time.

    The values are attributes the test may change; ``stopped`` names inputs not published.

    :param probe: the publishing node.
    :param n: preview rows (the controller's horizon).
    """

    def __init__(self, probe, n: int = 10):  # noqa: F811
        self.node = probe
        self.state = np.array(Z_FED)
        self.reference = np.zeros(3)
        self.preview = np.zeros((n, 3))
        self.fhat = 0.0
        self.gradient = np.zeros(3)
        self.stopped = set()
        self.every: Dict[str, int] = {}      # name -> publish every n-th tick only
        self.state_stamps: List[int] = []    # [ns] of every state published
        self.k = 0
        self.pubs = {
            'state': probe.create_publisher(Vector3Stamped, 'state', QOS_DATA),
            'reference': probe.create_publisher(Vector3Stamped, 'reference', QOS_DATA),
            'reference_preview': probe.create_publisher(Float64MultiArray, 'reference_preview',
                                                        QOS_DATA),
            'estimate': probe.create_publisher(Float64MultiArray, 'estimate', QOS_DATA)}
        probe.create_timer(T, self.publish)

    def publish(self) -> None:
        now = self.node.get_clock().now()
        t = now.nanoseconds * 1e-9
        messages = {}
        for name, values in (('state', self.state), ('reference', self.reference)):
            msg = Vector3Stamped()
            msg.header.stamp = now.to_msg()
            msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in values)
            messages[name] = msg
        messages['reference_preview'] = preview_message(self.k, t, self.preview, None)
        messages['estimate'] = estimate_message(self.k, t, self.fhat, self.gradient)
        for name, publisher in self.pubs.items():
            if name not in self.stopped and self.k % self.every.get(name, 1) == 0:
                publisher.publish(messages[name])
                if name == 'state':
                    self.state_stamps.append(now.nanoseconds)
        self.k += 1


def _realtime_controller(spawn, probe, model: str = 'paper', **overrides):  # noqa: F811
    """Build a real-time controller fed by a Feeder; return (node, feeder, controls)."""
    values = {'input_timeout': 0.5}
    if model == 'robot':
        values.update({'model': 'robot', 'plant_model': 'unicycle'})
    values.update(overrides)
    node = spawn('controller', values)
    feeder = Feeder(probe, n=node.n)
    controls = Recorder(probe, Vector3Stamped, 'control')
    return node, feeder, controls


# --------------------------------------------------------------------------------------------
# Topics and types in the graph
# --------------------------------------------------------------------------------------------

def _wait_for_graph(probe, executor, expected):  # noqa: F811
    """Wait until every expected topic has its type (as `ros2 topic list -t`); return graph."""
    assert spin_until(executor, lambda: all(
        kind in topic_types(probe).get(name, ()) for name, kind in expected.items()))
    graph = topic_types(probe)
    for name, kind in expected.items():
        assert graph[name] == [kind], name
    return graph


def test_lockstep_graph_topics_types_and_clock(spawn, probe, executor):  # noqa: F811
    """Paper plant in lockstep: the contract's topics, their owners, QoS, and /clock."""
    sim = {'use_sim_time': True}
    spawn('reference', sim)
    spawn('estimator', dict(sim, target_model='paper'))
    spawn('controller', dict(sim, model='paper', plant_model='paper'))
    controls = Recorder(probe, Vector3Stamped, 'control')
    plant = spawn('plant', {'model': 'paper', 'lockstep': True, 'duration': 0.5,
                            'x0': [0.5, -0.5, 0.5], 'F.terms': 'sin 0.5 1'})
    expected = {
        '/state': VECTOR3_STAMPED, '/truth': MULTIARRAY, '/reference': VECTOR3_STAMPED,
        '/reference_preview': MULTIARRAY, '/estimate': MULTIARRAY, '/control': VECTOR3_STAMPED,
        '/clock': 'rosgraph_msgs/msg/Clock', '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
    graph = _wait_for_graph(probe, executor, expected)
    assert '/cmd_vel' not in graph and '/odom' not in graph
    owners = {'/state': 'plant', '/truth': 'plant', '/clock': 'plant', '/reference': 'reference',
              '/reference_preview': 'reference', '/estimate': 'estimator',
              '/control': 'controller'}
    for topic, owner in owners.items():
        publishers = probe.get_publishers_info_by_topic(topic)
        assert [p.node_name for p in publishers] == [owner], topic
        if topic != '/clock':
            qos = publishers[0].qos_profile
            assert qos.reliability == ReliabilityPolicy.RELIABLE, topic
            assert qos.durability == DurabilityPolicy.VOLATILE, topic
    readers = {'/state': {'estimator', 'controller'}, '/control': {'estimator', 'plant'},
               '/estimate': {'controller'}, '/reference_preview': {'controller'}}
    for topic, nodes in readers.items():
        assert nodes <= {s.node_name for s in probe.get_subscriptions_info_by_topic(topic)}
    # The loop runs in lockstep: a command for every sample k = 0..24, stamped t_k (and
    # perhaps one for the final state k = 25, which the plant no longer steps on).
    assert spin_until(executor, lambda: plant.finished)
    assert plant.plant.k == 25
    assert spin_until(executor, lambda: {round(t / T) for t, _ in controls.items} >=
                      set(range(25)))
    assert max(round(t / T) for t, _ in controls.items) <= 25
    assert all(abs(t / T - round(t / T)) < 1e-6 for t, _ in controls.items)


@pytest.mark.parametrize('stamped', [True, False])
def test_robot_graph_in_a_namespace_has_cmd_vel_and_odom(spawn, probe, executor,  # noqa: F811
                                                         stamped):
    """Robot mode, unicycle plant, real time, in /robot7: cmd_vel, odom, no /clock."""
    ns = ['--ros-args', '-r', '__ns:=/robot7']
    spawn('reference', {'kind': 'feasible', 'preview_length': 25}, cli_args=ns)
    spawn('estimator', cli_args=ns)
    spawn('controller', {'model': 'robot', 'plant_model': 'unicycle',
                         'cmd_vel_stamped': stamped}, cli_args=ns)
    spawn('plant', {'model': 'unicycle', 'cmd_vel_stamped': stamped}, cli_args=ns)
    twist = 'geometry_msgs/msg/TwistStamped' if stamped else 'geometry_msgs/msg/Twist'
    expected = {
        '/robot7/state': VECTOR3_STAMPED, '/robot7/truth': MULTIARRAY,
        '/robot7/odom': 'nav_msgs/msg/Odometry', '/robot7/reference': VECTOR3_STAMPED,
        '/robot7/reference_preview': MULTIARRAY, '/robot7/estimate': MULTIARRAY,
        '/robot7/control': VECTOR3_STAMPED, '/robot7/cmd_vel': twist,
        '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
    graph = _wait_for_graph(probe, executor, expected)
    assert '/clock' not in graph and '/state' not in graph
    assert [p.node_name for p in probe.get_publishers_info_by_topic('/robot7/cmd_vel')] == \
        ['controller']
    assert [(s.node_name, s.node_namespace) for s in
            probe.get_subscriptions_info_by_topic('/robot7/cmd_vel')] == [('plant', '/robot7')]
    # It runs: the plant answers cmd_vel with odom, the controller drives forward.
    commands = Recorder(probe, TwistStamped if stamped else Twist, '/robot7/cmd_vel')
    odom = Recorder(probe, Odometry, '/robot7/odom')
    assert spin_until(executor, lambda: len(commands) >= 20 and len(odom) >= 20)
    assert max(_twist(m)[0] for _, m in commands.items) > 0.05
    assert max(m.pose.pose.position.x for _, m in odom.items) > 0.0


# --------------------------------------------------------------------------------------------
# Parameters: descriptors, run-time rejection, start-up rejection, step boundary
# --------------------------------------------------------------------------------------------

DESCRIBE_CASES = {
    'controller': {'read_only': {'mpc.ny': True, 'mpc.nu': True, 'mpc.T': True, 'model': True,
                                 'robot_mpc.horizon': True, 'mpc.alpha': False,
                                 'mpc.u_max': False, 'input_timeout': False},
                   'float_range': {'input_timeout': (0.001, 10.0)},
                   'constraints': {'model': "one of: 'paper', 'robot'"}},
    'estimator': {'read_only': {'T': True, 'estimator': True, 'fuzzy.centers': True,
                                'rls.inputs': True, 'rls.forgetting': False},
                  'float_range': {'T': (1e-4, 1.0)},
                  'constraints': {'estimator': "one of: 't3', 'it2', 't1', 'none'"}},
    'plant': {'read_only': {'model': True, 'x0': True, 'substeps': True, 'F.terms': False,
                            'd.constant': False},
              'int_range': {'substeps': (1, 1000), 'd.seed': (0, 2 ** 31 - 1)},
              'float_range': {'d.noise_std': (0.0, 100.0), 'command_timeout': (0.001, 10.0)}},
    'reference': {'read_only': {'kind': True, 'preview_length': True, 'key_env': True},
                  'int_range': {'preview_length': (1, 1000)}},
}


@pytest.mark.parametrize('name', sorted(DESCRIBE_CASES))
def test_parameters_are_declared_with_descriptors(spawn, probe, executor, name):  # noqa: F811
    node = spawn(name)
    client = ParamClient(probe, executor, '/' + name)
    listed = client.names()
    specs = SPECS[name]
    assert {s.name for s in specs} == set(listed) - RCLPY_OWN
    described = client.describe(listed)
    for parameter in set(listed) - {'use_sim_time'}:       # rclpy's has no description
        assert described[parameter].description.strip(), parameter
    for spec in specs:
        descriptor = described[spec.name]
        assert descriptor.description == spec.full_description(), spec.name
        assert descriptor.type == spec.ros_type, spec.name
        assert descriptor.read_only == spec.read_only, spec.name
        assert descriptor.dynamic_typing is False, spec.name
    case = DESCRIBE_CASES[name]
    for parameter, read_only in case['read_only'].items():
        assert described[parameter].read_only is read_only, parameter
    for parameter, (low, high) in case.get('float_range', {}).items():
        assert [(r.from_value, r.to_value, r.step)
                for r in described[parameter].floating_point_range] == [(low, high, 0.0)]
    for parameter, (low, high) in case.get('int_range', {}).items():
        assert [(r.from_value, r.to_value, r.step)
                for r in described[parameter].integer_range] == [(low, high, 1)]
    for parameter, text in case.get('constraints', {}).items():
        assert text in described[parameter].additional_constraints, parameter
    # The values served are the ones the node runs on.
    served = client.get([s.name for s in specs])
    for spec in specs:
        value = node.params.values[spec.name]
        assert served[spec.name] == (list(value) if isinstance(value, tuple) else value)


BAD_VALUES = [
    # (node, overrides at start, parameter, bad value, fragments of the reason)
    ('controller', {'mpc.u_min': [-1.0, -1.0, -1.0], 'mpc.u_max': [1.0, 1.0, 1.0]},
     'mpc.u_max', [-2.0, -2.0, -2.0], ['PaperMPCSettings', 'u_max', 'greater than u_min']),
    ('controller', {}, 'mpc.ny', 5, ['read-only']),
    ('controller', {}, 'mpc.nu', 20, ['read-only']),
    ('controller', {}, 'input_timeout', 20.0, ['out of range']),
    ('controller', {}, 'mpc.alpha', 'fast', ['Wrong parameter type']),
    ('controller', {}, 'mpc.q_weights', [1.0, 2.0], ['q_weights']),
    # Outside the descriptor's range (the core's range): rclpy's own check rejects it.
    ('estimator', {}, 'rls.forgetting', 1.5, ['rls.forgetting', 'out of range', '1.5']),
    ('estimator', {}, 'rls.p0', -1.0, ['p0']),
    ('plant', {}, 'F.terms', 'garbage', ["F.terms = 'garbage' is invalid", "'garbage'",
                                         'kind coef i [j]']),
    ('plant', {}, 'F.terms', 'sin 0.5 7', ['F.terms']),
    ('plant', {}, 'd.sinusoids', '0.3 0.2', ['d.sinusoids', 'three numbers']),
    ('reference', {}, 'amplitude', [0.1, math.nan, 0.1], ['must not be NaN']),
]


@pytest.mark.parametrize('name, overrides, parameter, value, fragments', BAD_VALUES,
                         ids=['{}-{}-{}'.format(c[0], c[2], i) for i, c in enumerate(BAD_VALUES)])
def test_bad_parameter_is_rejected_with_reason_and_nothing_changes(
        spawn, probe, executor, name, overrides, parameter, value, fragments):  # noqa: F811
    node = spawn(name, overrides)
    client = ParamClient(probe, executor, '/' + name)
    names = [s.name for s in SPECS[name]]
    before = client.get(names)
    in_force = dict(node.params.values)
    result = client.set_one(parameter, value)
    assert result.successful is False
    for fragment in fragments:
        assert fragment in result.reason, result.reason
    assert client.get(names) == before
    assert node.params.pending == set()
    assert node.params.apply_pending() == set()       # a step boundary changes nothing
    assert dict(node.params.values) == in_force


def _params_file(tmp_path: Path, node: str, values: Dict[str, Any]) -> Path:
    path = tmp_path / '{}.yaml'.format(node)
    path.write_text(yaml.safe_dump({node: {'ros__parameters': values}},
                                   default_flow_style=None))
    return path


BAD_STARTUP = [
    ('controller', {'mpc.u_min': [-1.0, -1.0, -1.0], 'mpc.u_max': [-2.0, -2.0, -2.0]},
     ["node '/controller'", 'inconsistent', 'u_max', 'greater than u_min']),
    ('controller', {'mpc.ny': 0}, ["node '/controller'", "parameter 'mpc.ny'", 'out of range',
                                   'an integer, in [1, ']),
    ('estimator', {'rls.forgetting': 1.5}, ["node '/estimator'", 'forgetting', '1.5']),
    ('plant', {'F.terms': 'garbage'}, ["node '/plant'", "parameter 'F.terms'", "'garbage'"]),
]


@pytest.mark.parametrize('name, values, fragments', BAD_STARTUP,
                         ids=['{}-{}'.format(c[0], i) for i, c in enumerate(BAD_STARTUP)])
def test_bad_startup_yaml_exits_2_with_a_clear_message(tmp_path, name, values, fragments):
    path = _params_file(tmp_path, name, values)
    result = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.nodes.' + name, '--ros-args', '--params-file',
         str(path)], env=child_env(), cwd=tmp_path, capture_output=True, text=True,
        timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert 'cannot start' in output
    for fragment in fragments:
        assert fragment in output, output
    assert 'Traceback' not in output


def test_accepted_change_takes_effect_at_the_next_step(spawn, probe, executor):  # noqa: F811
    """Set mpc.u_max = (0.5, 0.5, inf) while running: every later command respects it."""
    node, _, controls = _realtime_controller(spawn, probe)
    assert spin_until(executor, lambda: len(controls) >= 10)
    assert max(_vector(m)[1] for _, m in controls.items) > 5.0     # unconstrained: ~13
    client = ParamClient(probe, executor, '/controller')
    result = client.set_one('mpc.u_max', [0.5, 0.5, math.inf])
    assert result.successful, result.reason
    # Commands stamped after the response were computed after the change was accepted.
    accepted_at = probe.get_clock().now().nanoseconds * 1e-9
    assert client.get(['mpc.u_max']) == {'mpc.u_max': [0.5, 0.5, math.inf]}

    def later():
        return [_vector(m) for t, m in controls.items if t > accepted_at]

    assert spin_until(executor, lambda: len(later()) >= 10)
    u2 = [u[1] for u in later()]
    assert max(u2) <= 0.5 + 1e-4
    assert min(u2) > 0.5 - 1e-3           # the new bound is active, not a zero command
    assert node.params.values['mpc.u_max'] == (0.5, 0.5, math.inf)


def test_plant_dynamics_change_applies_at_the_next_sample(spawn, probe, executor):  # noqa: F811
    """
    Lockstep plant driven by the probe: F.terms and d.constant changes reach the plant.

    The plant publishes truth = F(z_k) + d(t_k) for every sample: 0 with F = d = 0, then
    2.0 for F = 'const 2.0' and 2.5 once d.constant = 0.5 too.  The truth of sample k + 1
    also carries the input integrated over sample k: the command that answered k.
    """
    plant = spawn('plant', {'model': 'chained', 'lockstep': True, 'x0': [0.5, 0.5, 0.5]})
    truth: Dict[int, tuple] = {}

    def on_truth(msg):
        k, _, value, applied = parse_truth(msg)
        truth[k] = (value, applied.tolist())

    probe.create_subscription(Float64MultiArray, 'truth', on_truth, QOS_DATA)
    commands = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)

    def advance(k, u=(0.0, 0.0)):
        """Answer sample k with command u; return the truth of sample k + 1."""
        msg = Vector3Stamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(round(k * T * 1e9)),
                                                                10 ** 9)
        msg.vector.x, msg.vector.y = u
        commands.publish(msg)
        assert spin_until(executor, lambda: k + 1 in truth)
        return truth[k + 1]

    assert spin_until(executor, lambda: 0 in truth)
    assert truth[0] == (0.0, [0.0, 0.0, 0.0]) and advance(0) == (0.0, [0.0, 0.0, 0.0])
    client = ParamClient(probe, executor, '/plant')
    assert client.set_one('F.terms', 'const 2.0 1').successful
    assert advance(1, (0.25, -0.5)) == (2.0, [0.25, -0.5, 0.0])
    assert client.set_one('d.constant', 0.5).successful
    assert advance(2) == (2.5, [0.0, 0.0, 0.0])
    assert plant.plant.k == 3


def test_plant_drive_limits_ramp_a_jump_and_count_it(spawn, probe, executor):  # noqa: F811
    """
    A unicycle plant with drive.a_max = 1 (a_max T = 0.02) commanded from rest to v = 0.05.

    Lockstep, so each command is applied over its own sample: the applied v (in truth, and
    odom's twist: the speed the robot had) goes 0.02, 0.04, 0.05; the first two are
    limited, and the node counts them.
    """
    plant = spawn('plant', {'model': 'unicycle', 'lockstep': True, 'drive.a_max': 1.0,
                            'drive.alpha_max': 5.0})
    applied: Dict[int, List[float]] = {}
    odom_v: Dict[int, float] = {}

    def on_truth(msg):
        k, _, _, values = parse_truth(msg)
        applied[k] = values.tolist()

    def on_odom(msg):
        odom_v[int(round(Time.from_msg(msg.header.stamp).nanoseconds * 1e-9 / T))] = \
            msg.twist.twist.linear.x

    probe.create_subscription(Float64MultiArray, 'truth', on_truth, QOS_DATA)
    probe.create_subscription(Odometry, 'odom', on_odom, QOS_DATA)
    commands = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    assert spin_until(executor, lambda: 0 in applied)
    for k in range(3):
        msg = TwistStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(round(k * T * 1e9)),
                                                                10 ** 9)
        msg.twist.linear.x = 0.05
        commands.publish(msg)
        assert spin_until(executor, lambda: k + 1 in applied)
    assert [round(applied[k][0], 12) for k in (1, 2, 3)] == [0.02, 0.04, 0.05]
    assert spin_until(executor, lambda: 3 in odom_v)
    assert [round(odom_v[k], 12) for k in (1, 2, 3)] == [0.02, 0.04, 0.05]
    assert plant.drive.limited == 2


def test_plant_drive_limits_need_a_robot_model(tmp_path):
    """drive.* on the three-input paper plant (no v, omega) is refused at start-up."""
    path = _params_file(tmp_path, 'plant', {'model': 'paper', 'drive.a_max': 1.0})
    result = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.nodes.plant', '--ros-args', '--params-file',
         str(path)], env=child_env(), cwd=tmp_path, capture_output=True, text=True,
        timeout=60)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert 'drive.a_max' in output and 'chained or unicycle' in output, output


def test_realtime_plant_with_wait_command_starts_at_the_first_command(
        spawn, probe, executor):  # noqa: F811
    """
    wait_command holds the real-time clock until a command has come in, then it runs.

    No state for 25 periods without a command (the timer ticks meanwhile); then one zero
    TwistStamped, and the states come.
    """
    plant = spawn('plant', {'model': 'unicycle', 'wait_command': True})
    states = []
    probe.create_subscription(Vector3Stamped, 'state', states.append, QOS_DATA)
    commands = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    assert spin_until(executor, lambda: commands.get_subscription_count() >= 1)
    ticks = []
    probe.create_timer(T, lambda: ticks.append(1))
    assert spin_until(executor, lambda: len(ticks) >= 25)
    assert states == [] and not plant.started
    commands.publish(TwistStamped())
    assert spin_until(executor, lambda: len(states) >= 5)
    assert plant.started


def test_timeout_change_applies_while_the_watchdog_holds(spawn, probe, executor):  # noqa: F811
    """
    A tripped watchdog still reaches the step boundary where changes are applied.

    With input_timeout = 1 ms and the state fed every 100 ms, the state is stale at least
    four steps in five, so the command is mostly zero; raising the timeout to 0.5 s must
    bring the real command back at every step.
    """
    node, feeder, controls = _realtime_controller(spawn, probe, input_timeout=0.001)
    feeder.every['state'] = 5
    # Stops before the first command computed from fresh inputs are start-up waiting.
    assert spin_until(executor, lambda: node.counts['watchdog'] +
                      node.counts['startup_stale'] >= 20)
    client = ParamClient(probe, executor, '/controller')
    assert client.set_one('input_timeout', 0.5).successful
    accepted_at = probe.get_clock().now().nanoseconds * 1e-9

    def later():
        return [m for t, m in controls.items if t > accepted_at]

    assert spin_until(executor, lambda: len(later()) >= 20 and
                      not any(_is_zero(m) for m in later()[-10:]))
    assert node.params.values['input_timeout'] == 0.5


def test_robot_change_keeps_the_acceleration_bound(spawn, probe, executor):  # noqa: F811
    """
    A run-time change rebuilds the robot MPC without forgetting the command in force.

    a_max = 1 m/s^2 at T = 0.02 s allows |v_k - v_{k-1}| <= 0.02 m/s.  A rebuilt MPC that
    started again from rest would command about 0.02 m/s right after the change, a jump
    of several tenths of a m/s from the speed the robot is driving at.
    """
    node, _, _ = _realtime_controller(spawn, probe, 'robot')
    commands = Recorder(probe, TwistStamped, 'cmd_vel')

    def speeds():
        return [_twist(m)[0] for _, m in commands.items]

    assert spin_until(executor, lambda: max(map(abs, speeds()), default=0.0) > 0.2)
    client = ParamClient(probe, executor, '/controller')
    counted = node.mpc.counters.steps
    result = client.set_one('robot_mpc.q_weights', [310.0, 1.0, 300.0])
    assert result.successful, result.reason
    accepted_at = probe.get_clock().now().nanoseconds * 1e-9
    assert spin_until(executor, lambda: sum(t > accepted_at for t, _ in commands.items) >= 10)
    assert node.params.values['robot_mpc.q_weights'] == (310.0, 1.0, 300.0)
    # The rebuilt MPC goes on with the run's counters (what /diagnostics reports).
    assert node.mpc.counters.steps >= counted + 10
    a_max_step = node.params.values['robot_mpc.a_max'] * T
    jumps = [abs(b - a) for a, b in zip(speeds(), speeds()[1:])]
    assert max(jumps) <= a_max_step + 1e-9, max(jumps)


# --------------------------------------------------------------------------------------------
# Watchdog, NaN inputs, estimator reset
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('stale', ['state', 'reference_preview', 'estimate'])
def test_watchdog_zeroes_the_command_when_an_input_stops(spawn, probe, executor,  # noqa: F811
                                                         stale):
    node, feeder, controls = _realtime_controller(spawn, probe)
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')
    # Zero commands until every input has arrived once, then real ones.
    assert spin_until(executor, lambda: sum(not _is_zero(m) for _, m in controls.items) >= 10)
    start = next(i for i, (_, m) in enumerate(controls.items) if not _is_zero(m))
    assert not any(_is_zero(m) for _, m in controls.items[start:])
    feeder.stopped.add(stale)
    fed = len(controls)

    def trailing_zeros():
        count = 0
        for _, msg in reversed(controls.items[fed:]):
            if not _is_zero(msg):
                break
            count += 1
        return count

    assert spin_until(executor, lambda: trailing_zeros() >= 10)
    after = [m for _, m in controls.items[fed:]]
    first_zero = next(i for i, m in enumerate(after) if _is_zero(m))
    # Once tripped, every command is exactly zero while the input stays away ...
    assert all(_is_zero(m) for m in after[first_zero:])
    # ... and the command before the trip was a real one: zero is not "the last command".
    last = controls.items[fed + first_zero - 1][1]
    assert np.abs(_vector(last)).max() > 5.0
    assert node.counts['watchdog'] >= 10

    def warned():
        return any(s.name == '/controller: mpc' and s.level == DiagnosticStatus.WARN and
                   s.message == 'watchdog: stale input: ' + stale
                   for _, msg in diagnostics.items for s in msg.status)

    assert spin_until(executor, warned)
    # The input comes back: control resumes.
    feeder.stopped.clear()
    resumed = len(controls)
    assert spin_until(executor, lambda: any(
        np.abs(_vector(m)).max() > 5.0 for _, m in controls.items[resumed:]))


def test_shutdown_sends_a_zero_command_and_final_counters(spawn, probe,  # noqa: F811
                                                          executor):  # noqa: F811
    node, feeder, controls = _realtime_controller(spawn, probe, model='robot')
    commands = Recorder(probe, TwistStamped, 'cmd_vel')
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')
    assert spin_until(executor, lambda: sum(
        np.abs(_twist(m)).max() > 0.0 for _, m in commands.items) >= 10)
    # As run_nodes does on SIGINT: the node is no longer spun, then on_shutdown.
    executor.remove_node(node)
    feeder.stopped.update(controller_module.INPUTS)
    steps = node.counts['steps']
    before = node.publish_counts.counts['/cmd_vel']      # published so far, maybe not all in
    node.on_shutdown()

    def final_status():
        found = [_values(s) for s in _mpc_statuses(diagnostics)]
        return any(v.get('final') == 'True' for v in found)

    # Wait for the final status and for every command the node published (counted at the
    # source, the zero included), whatever the delivery lag of a loaded machine.
    assert spin_until(executor, lambda: final_status() and len(commands) ==
                      node.publish_counts.counts['/cmd_vel'])
    final = next(v for v in map(_values, _mpc_statuses(diagnostics)) if v.get('final') == 'True')
    assert final['steps'] == str(steps)
    assert int(final['published:/cmd_vel']) == node.publish_counts.counts['/cmd_vel'] == \
        before + 1
    assert int(final['published:/control']) == node.publish_counts.counts['/control']
    assert not np.any(_twist(commands.items[-1][1]))      # the last one is the stop
    assert _is_zero(controls.items[-1][1])
    executor.add_node(node)          # for the fixture's clean-up


BROCKETT = 'standstill with a lateral offset (Brockett)'


@pytest.mark.parametrize('attempts, condition', [(3, 'manoeuvre running'),
                                                 (0, 'no more manoeuvres')],
                         ids=['manoeuvre', 'gave-up'])
def test_robot_standstill_with_a_lateral_offset_is_reported(spawn, probe,  # noqa: F811
                                                            executor, capfd,  # noqa: F811
                                                            attempts, condition):
    """
    At rest with a lateral offset (Brockett): a WARN that names the condition, never silence.

    The fed state z = (0, 0, 0.3) is 0.3 m off the line of the goal, a reference at rest at
    the origin (standstill_tolerance is 0.02 m), and the robot starts at rest.  With
    attempts left the core starts a manoeuvre (the fed state never moves, so it runs for
    its whole length: 577 steps, measured with the core alone); with none the core only
    detects the condition, which a status must report.
    """
    node, feeder, _ = _realtime_controller(
        spawn, probe, 'robot', **{'robot_mpc.standstill_max_attempts': attempts})
    feeder.state = np.array([0.0, 0.0, 0.3])
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')

    def warned():
        return [s for s in _mpc_statuses(diagnostics) if s.level == DiagnosticStatus.WARN
                and BROCKETT in s.message and condition in s.message]

    assert spin_until(executor, lambda: bool(warned()))
    values = _values(warned()[0])
    assert int(values['standstill_detected']) >= 1
    assert int(values['manoeuvres']) == (1 if attempts else 0)
    assert values['infeasible_reference_steps'] == '0'
    # The log says it too (rcutils writes to this process's stderr).
    assert spin_until(executor, lambda: BROCKETT in capfd.readouterr().err, timeout_sec=5.0)


def test_robot_unreachable_standstill_goal_is_refused_with_a_warn(
        spawn, probe, executor, capfd):  # noqa: F811
    """
    A goal at rest whose heading is beyond theta_max: refused at once, a WARN names it.

    Issue 10: an 80 deg goal heading with theta_max 30 deg planned a 34-hour manoeuvre and
    nothing was flagged.  The fed state is at rest 1 m off the goal's line.
    """
    node, feeder, _ = _realtime_controller(spawn, probe, 'robot',
                                           **{'robot_mpc.theta_max_deg': 30.0})
    feeder.state = np.zeros(3)
    feeder.preview = np.tile([0.0, math.tan(math.radians(80.0)), 1.0], (node.n, 1))
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')
    text = 'standstill goal refused: its heading 80.0 deg is beyond robot_mpc.theta_max_deg'

    def warned():
        return [s for s in _mpc_statuses(diagnostics) if s.level == DiagnosticStatus.WARN
                and text in s.message]

    assert spin_until(executor, lambda: bool(warned()))
    values = _values(warned()[0])
    assert int(values['unreachable_goal']) >= 1 and values['manoeuvres'] == '0'
    assert spin_until(executor, lambda: text in capfd.readouterr().err, timeout_sec=5.0)


def test_robot_infeasible_reference_is_reported(spawn, probe, executor):  # noqa: F811
    """
    A reference that is not kinematically feasible gives a WARN with its residual.

    The preview steps r3 by 0.5 m between two samples with r1 and r2 constant: the
    kinematic residual |r3' - r2 r1'| is 0.5 m / T = 25 m/s there, far above the default
    infeasible_tolerance of 0.05 m/s (and the reference is not at rest: no standstill).
    """
    node, feeder, _ = _realtime_controller(spawn, probe, 'robot')
    preview = np.zeros((node.n, 3))
    preview[node.n // 2:, 2] = 0.5
    feeder.preview = preview
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')

    def warned():
        return [s for s in _mpc_statuses(diagnostics) if s.level == DiagnosticStatus.WARN
                and 'reference not kinematically feasible' in s.message]

    assert spin_until(executor, lambda: bool(warned()))
    status = warned()[0]
    values = _values(status)
    assert int(values['infeasible_reference_steps']) >= 1
    assert float(values['infeasible_residual_max']) == pytest.approx(0.5 / T, rel=1e-6)
    assert 'residual 25 m/s' in status.message and BROCKETT not in status.message
    assert values['standstill_detected'] == '0'


@pytest.mark.parametrize('gaps', ['plan', 'hold'])
def test_a_robot_controller_answers_a_state_gap_with_its_plans_next_move(
        spawn, probe, executor, gaps):  # noqa: F811
    # Every other state missing (as a SEAL tick every other sample): each gap is one
    # sample the MPC is told of (state_gaps), and with 'plan' every command comes with the
    # plan's next move on cmd_vel_next, stamped one period after it.
    node, feeder, _ = _realtime_controller(spawn, probe, 'robot', state_gaps=gaps)
    feeder.preview = np.array([[0.2 * T * (i + 1), 0.0, 0.0] for i in range(node.n)])
    feeder.every['state'] = 2
    commands = Recorder(probe, TwistStamped, 'cmd_vel')
    moves = Recorder(probe, TwistStamped, 'cmd_vel_next')
    assert spin_until(executor, lambda: node.counts['steps'] >= 12)
    assert node.counts['state_gaps'] >= 8 and node.counts['long_gaps'] == 0
    if gaps == 'hold':
        assert len(moves) == 0 and node.next_pub is None
        return
    assert spin_until(executor, lambda: len(moves) >= 8)
    answered = [stamp for stamp, _ in commands.items]
    for stamp, msg in moves.items[:8]:
        assert min(abs(stamp - T - a) for a in answered) < 1e-5, stamp
        assert np.isfinite([msg.twist.linear.x, msg.twist.angular.z]).all()


def test_paper_mode_reports_softened_output_bounds(spawn, probe, executor):  # noqa: F811
    # x3 = 1 with |x3| <= 0.5 and |v| <= 2: no plan gets the next prediction inside, so the
    # soft bounds' slack is used; the status says so (a hard QP would be infeasible here).
    node, feeder, controls = _realtime_controller(
        spawn, probe, **{'mpc.u_min': [-2.0] * 3, 'mpc.u_max': [2.0] * 3,
                         'mpc.y_min': [-10.0, -10.0, -0.5], 'mpc.y_max': [10.0, 10.0, 0.5]})
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')
    feeder.state = np.array([0.0, 0.0, 1.0])
    feeder.reference = np.array([0.0, 0.0, 1.0])
    feeder.preview[:] = feeder.reference

    def softened():
        for _, msg in diagnostics.items:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if (status.name == '/controller: mpc' and status.level == DiagnosticStatus.WARN
                        and 'output bounds softened' in status.message
                        and int(values['output_softened']) > 0):
                    return True
        return False

    assert spin_until(executor, softened)
    assert node.mpc.counters.softened > 0 and node.mpc.counters.fallbacks == 0
    assert all(np.all(np.abs(_vector(m)[:2]) <= 2.0 + 1e-9) for _, m in controls.items)


NAN_CASES = [('paper', 'state'), ('paper', 'preview'), ('paper', 'fhat'),
             ('robot', 'state'), ('robot', 'preview'), ('robot', 'fhat'),
             ('robot', 'gradient')]


@pytest.mark.parametrize('model, where', NAN_CASES)
def test_nan_input_never_gives_a_nan_command(spawn, probe, executor, model,  # noqa: F811
                                             where):
    node, feeder, controls = _realtime_controller(spawn, probe, model)
    commands = Recorder(probe, TwistStamped, 'cmd_vel') if model == 'robot' else None
    assert spin_until(executor, lambda: len(controls) >= 5)
    if where == 'state':
        feeder.state = np.array([0.5, math.nan, 0.5])
    elif where == 'preview':
        feeder.preview = feeder.preview.copy()
        feeder.preview[0, 0] = math.nan
    elif where == 'fhat':
        feeder.fhat = math.nan
    else:
        feeder.gradient = np.array([0.0, math.nan, 0.0])
    fed = len(controls)
    assert spin_until(executor, lambda: len(controls) >= fed + 20)
    assert all(np.isfinite(_vector(m)).all() for _, m in controls.items)
    if commands is not None:
        assert spin_until(executor, lambda: len(commands) >= 20)
        assert all(np.isfinite(_twist(m)).all() for _, m in commands.items)
    # The NaN did reach the controller: the core rejected it or the node replaced it.
    assert node.mpc.counters.rejected + node.counts['nonfinite_out'] >= 10


# --------------------------------------------------------------------------------------------
# Real time: the start gate, commands answering states, the bounded step, the ramp down
# --------------------------------------------------------------------------------------------

def _previews(probe):  # noqa: F811
    """Record (k, t_k) of every reference_preview message on the probe."""
    seen: List[Tuple[int, float]] = []

    def on_preview(msg):
        seen.append((int(msg.data[0]), float(msg.data[1])))

    probe.create_subscription(Float64MultiArray, 'reference_preview', on_preview, QOS_DATA)
    return seen


@pytest.mark.parametrize('ready_first', [False, True], ids=['ready-later', 'ready-latched'])
def test_reference_holds_its_first_sample_until_the_controller_is_ready(
        spawn, probe, executor, ready_first):  # noqa: F811
    """
    start_on ready: sample 0 only, until controller_ready reads True; then t_k = t_0 + k T.

    ready-latched: the True is published before the reference exists (nodes started one
    by one); the latched topic still delivers it, and the patrol starts at once.
    """
    ready = probe.create_publisher(Bool, READY_TOPIC, QOS_READY)
    if ready_first:
        ready.publish(Bool(data=True))
    node = spawn('reference', {'preview_length': 10})
    seen = _previews(probe)
    if not ready_first:
        assert spin_until(executor, lambda: len(seen) >= 25)
        assert {k for k, _ in seen} == {0} and node.t0_ns is None
        assert node.held >= 25
        ready.publish(Bool(data=True))
    assert spin_until(executor, lambda: sum(k >= 1 for k, _ in seen) >= 20)
    started = [(k, t) for k, t in seen if k >= 1]
    t0 = started[0][1] - started[0][0] * T
    # Every sample once, in order, on the grid (stamps are exact nanoseconds).
    ks = [k for k, _ in started]
    assert ks == list(range(ks[0], ks[0] + len(ks)))
    assert all(abs(t - (t0 + k * T)) < 1e-6 for k, t in started)
    assert node.t0_ns is not None and abs(node.t0_ns * 1e-9 - t0) < 1e-6


def test_reference_start_on_now_needs_no_controller(spawn, probe, executor):  # noqa: F811
    node = spawn('reference', {'start_on': 'now'})
    seen = _previews(probe)
    assert spin_until(executor, lambda: sum(k >= 1 for k, _ in seen) >= 10)
    assert node.held == 0


def test_commands_answer_states_with_their_stamp(spawn, probe, executor):  # noqa: F811
    """
    Event-driven: each command carries the stamp of the state it answers; latency reported.

    The probe holds every input back at first: the zero commands then are start-up waiting
    (``startup_stale``), not watchdog trips, and controller_ready is False until the first
    command computed from fresh inputs.
    """
    node, feeder, controls = _realtime_controller(spawn, probe)
    readiness: List[bool] = []
    probe.create_subscription(Bool, READY_TOPIC, lambda msg: readiness.append(msg.data),
                              QOS_READY)
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')
    feeder.stopped.update(controller_module.INPUTS)
    assert spin_until(executor, lambda: node.counts['startup_stale'] >= 10)
    assert node.counts['watchdog'] == 0 and not node.ever_ready
    assert all(_is_zero(m) for _, m in controls.items)
    feeder.stopped.clear()
    assert spin_until(executor, lambda: sum(not _is_zero(m) for _, m in controls.items) >= 30)
    assert readiness and readiness[-1] is True and False in readiness
    computed = [m for _, m in controls.items if not _is_zero(m)]
    stamps = set(feeder.state_stamps)
    for msg in computed:
        assert Time.from_msg(msg.header.stamp).nanoseconds in stamps
    assert node.counts['watchdog'] == 0

    def latency_status():
        return [_values(s) for s in _mpc_statuses(diagnostics)
                if 'latency_p99_ms' in _values(s)]

    assert spin_until(executor, lambda: bool(latency_status()))
    values = latency_status()[-1]
    assert 0.0 < float(values['latency_median_ms']) <= float(values['latency_p99_ms'])
    assert values['ready'] == 'True'


def test_a_tiny_solver_budget_gives_counted_bounded_fallbacks(spawn, probe,  # noqa: F811
                                                              executor):  # noqa: F811
    """
    solver_time_share set to 1e-6 of T (20 ns) while driving: OSQP stops at once, every step.

    Each such step takes the bounded fallback (the shifted previous plan while it lasts,
    then hold-and-decay), is counted with OSQP's status, and the commands keep the
    acceleration limits across the change.
    """
    node, feeder, _ = _realtime_controller(spawn, probe, 'robot')
    commands = Recorder(probe, TwistStamped, 'cmd_vel')
    feeder.state = np.array([0.0, 0.0, 0.0])
    feeder.preview = np.column_stack([np.linspace(0.2, 5.0, node.n), np.zeros(node.n),
                                      np.zeros(node.n)])
    assert spin_until(executor, lambda: any(_twist(m)[0] > 0.2 for _, m in commands.items))
    # (The default budget, T / 2, can run out too on a loaded machine: counted the same.)
    before = dict(node.mpc.counters.statuses)
    client = ParamClient(probe, executor, '/controller')
    assert client.set_one('solver_time_share', 1e-6).successful
    counters = node.mpc.counters
    limited = 'fallback_run_time_limit_reached'
    assert spin_until(executor, lambda: counters.statuses.get(limited, 0) >=
                      before.get(limited, 0) + 20)
    assert counters.fallbacks == counters.steps - counters.statuses['solved'] - \
        counters.statuses.get('solved inaccurate', 0)
    speeds = [_twist(m)[0] for _, m in commands.items]
    a_max_step = node.params.values['robot_mpc.a_max'] * T
    assert all(abs(b - a) <= a_max_step + 1e-9 for a, b in zip(speeds, speeds[1:]))


def test_watchdog_ramps_down_at_the_acceleration_limits(spawn, probe, executor):  # noqa: F811
    """
    Robot mode, watchdog_stop ramp (default): a stopped state input decelerates the robot.

    Driven to speed first (the reference runs ahead), then the state stops: the commands
    go to zero in steps of at most a_max T (never a jump to zero), and the trips count.
    """
    node, feeder, _ = _realtime_controller(spawn, probe, 'robot', input_timeout=0.1)
    commands = Recorder(probe, TwistStamped, 'cmd_vel')
    feeder.state = np.array([0.0, 0.0, 0.0])
    feeder.preview = np.column_stack([np.linspace(0.2, 5.0, node.n), np.zeros(node.n),
                                      np.zeros(node.n)])
    assert spin_until(executor, lambda: any(_twist(m)[0] > 0.2 for _, m in commands.items))
    feeder.stopped.add('state')
    moving = len(commands)
    assert spin_until(executor, lambda: node.counts['watchdog'] >= 5 and
                      _twist(commands.items[-1][1])[0] == 0.0)
    speeds = [_twist(m)[0] for _, m in commands.items]
    a_max_step = node.params.values['robot_mpc.a_max'] * T
    assert all(abs(b - a) <= a_max_step + 1e-9 for a, b in zip(speeds, speeds[1:]))
    assert max(speeds[moving:]) > a_max_step        # it did ramp: not a jump to zero


def test_nan_state_gives_a_finite_estimate(spawn, probe, executor):  # noqa: F811
    node = spawn('estimator')
    states = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    estimates = Recorder(probe, Float64MultiArray, 'estimate')
    start = probe.get_clock().now().nanoseconds
    for k in range(12):
        msg = Vector3Stamped()
        # Stamped one sample apart: every state after the first is learnt from.
        msg.header.stamp = Time(nanoseconds=start + k * int(T * 1e9)).to_msg()
        msg.vector.x, msg.vector.y, msg.vector.z = 0.1 * k, math.nan if k % 3 else 0.2, 0.3
        states.publish(msg)
        assert spin_until(executor, lambda: len(estimates) > k)
    for _, msg in estimates.items:
        _, _, fhat, gradient = parse_estimate(msg)
        assert math.isfinite(fhat) and np.isfinite(gradient).all()
    assert node.skipped_updates == 0


def test_estimator_learns_only_across_one_sample(spawn, probe, executor):  # noqa: F811
    """Real time: a state 3 T after the previous one (a plant that caught up) is not learnt."""
    node = spawn('estimator')
    states = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    estimates = Recorder(probe, Float64MultiArray, 'estimate')
    start = probe.get_clock().now().nanoseconds
    for i, k in enumerate((0, 1, 2, 5, 6)):
        msg = Vector3Stamped()
        msg.header.stamp = Time(nanoseconds=start + k * int(T * 1e9)).to_msg()
        msg.vector.x, msg.vector.y, msg.vector.z = 0.1 * k, 0.2, 0.05 * k
        states.publish(msg)
        assert spin_until(executor, lambda: len(estimates) > i)
    assert node.skipped_updates == 1
    assert node.estimator.n_updates + node.estimator.n_rejected == 3


@pytest.mark.parametrize('delay, learnt', [(0, 4), (1, 2)])
def test_estimator_pairs_each_sample_with_the_command_by_its_stamp(
        spawn, probe, executor, delay, learnt):  # noqa: F811
    """
    Real time: the input over [z_j, z_k] is the command answering the state D before z_j.

    States 0, 1, 2, 4, 5, 6 (sample 3 has none, as a SEAL tick), each answered by a command
    stamped like it.  D = 0 learns [0, 1], [1, 2], [4, 5], [5, 6]; D = 1 only [1, 2] and
    [5, 6]: [0, 1] and [4, 5] were driven by commands answering states -1 and 3, which
    never came (counting commands instead would have paired them with others).
    """
    node = spawn('estimator', {'delay_samples': delay, 'plant_model': 'unicycle'})
    states = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    controls = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)
    estimates = Recorder(probe, Float64MultiArray, 'estimate')
    start = probe.get_clock().now().nanoseconds
    for i, k in enumerate((0, 1, 2, 4, 5, 6)):
        stamp = Time(nanoseconds=start + k * int(T * 1e9)).to_msg()
        for publisher, values in ((states, (0.1 * k, 0.2, 0.05 * k)),
                                  (controls, (0.3, 0.01 * k, 0.0))):
            msg = Vector3Stamped()
            msg.header.stamp = stamp
            msg.vector.x, msg.vector.y, msg.vector.z = values
            publisher.publish(msg)
            if publisher is states:
                assert spin_until(executor, lambda: len(estimates) > i)
        assert spin_until(executor, lambda: len(node._answers) > i)
    assert node.skipped_updates == 1
    assert node.estimator.n_updates + node.estimator.n_rejected == learnt
    assert node.unpaired_updates == 4 - learnt


@pytest.mark.parametrize('model', ['chained', 'unicycle'])
def test_nan_command_leaves_the_plant_state_finite(spawn, probe, executor,  # noqa: F811
                                                   model):
    plant = spawn('plant', {'model': model, 'x0': [0.5, 0.1, 0.5]})
    states = Recorder(probe, Vector3Stamped, 'state')
    if model == 'unicycle':
        publisher = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    else:
        publisher = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)

    def send():
        if model == 'unicycle':
            msg = TwistStamped()
            msg.twist.linear.x, msg.twist.angular.z = math.nan, 0.1
        else:
            msg = Vector3Stamped()
            msg.vector.x, msg.vector.y = 0.1, math.nan
        msg.header.stamp = probe.get_clock().now().to_msg()
        publisher.publish(msg)

    probe.create_timer(T, send)
    assert spin_until(executor, lambda: plant.stale >= 10 and len(states) >= 10)
    assert plant.commands == 0             # every command was refused
    assert all(np.isfinite(_vector(m)).all() for _, m in states.items)


def test_estimator_reset_forgets_what_was_learnt(spawn, probe, executor):  # noqa: F811
    """
    Learn from 30 lockstep samples, then reset through ~/reset (std_srvs/Trigger).

    A sample whose state repeats the previous one under zero input has the identification
    target F + d = 0; from theta = 0 the RLS update with a zero error leaves theta = 0, so
    the estimate published for it is exactly 0 after a reset, while before the reset the
    same kind of sample gives the learnt, non-zero estimate.
    """
    node = spawn('estimator', {'use_sim_time': True})
    states = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    controls = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)
    estimates: Dict[int, Tuple[float, np.ndarray]] = {}
    diagnostics = Recorder(probe, DiagnosticArray, '/diagnostics')

    def on_estimate(msg):
        k, _, fhat, gradient = parse_estimate(msg)
        estimates[k] = (fhat, gradient)

    probe.create_subscription(Float64MultiArray, 'estimate', on_estimate, QOS_DATA)

    def stamped(k, values):
        msg = Vector3Stamped()
        msg.header.stamp.sec, nanoseconds = divmod(int(round(k * T * 1e9)), 10 ** 9)
        msg.header.stamp.nanosec = nanoseconds
        msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in values)
        return msg

    def sample(k, z, u_before):
        """Publish u_{k-1} (if k > 0) and z_k; return the estimate published for k."""
        if k > 0:
            controls.publish(stamped(k - 1, [u_before[0], u_before[1], 0.0]))
        states.publish(stamped(k, z))
        assert spin_until(executor, lambda: k in estimates)
        return estimates[k]

    def health():
        return [{v.key: v.value for v in s.values} for _, msg in diagnostics.items
                for s in msg.status if s.name == '/estimator: estimator health']

    n = 30
    zs = [(0.4 * math.sin(0.2 * k), 0.5 * math.cos(0.15 * k), 0.3 * math.sin(0.1 * k) + 0.02 * k)
          for k in range(n)]
    us = [(0.5 * math.sin(0.3 * k), 0.2 * math.cos(0.2 * k)) for k in range(n)]
    for k in range(n):
        sample(k, zs[k], us[k - 1] if k else (0.0, 0.0))
    learnt, _ = sample(n, zs[-1], (0.0, 0.0))
    assert abs(learnt) > 1e-3
    assert spin_until(executor, lambda: any(
        h['resets'] == '0' and float(h['theta_norm']) > 0.0 for h in health()))

    client = probe.create_client(Trigger, '/estimator/reset')
    assert client.wait_for_service(timeout_sec=DEADLINE_SEC)
    response = wait_for_future(executor, client.call_async(Trigger.Request()))
    assert response.success is True
    assert 'reset' in response.message
    assert not np.any(node.estimator.theta)

    fhat, gradient = sample(n + 1, zs[-1], (0.0, 0.0))
    assert fhat == 0.0
    assert not np.any(gradient)
    assert spin_until(executor, lambda: any(
        h['resets'] == '1' and h['theta_norm'] == '0' for h in health()))


# --------------------------------------------------------------------------------------------
# The colcon install tree and a `ros2 run`-style lookup of the controller
# --------------------------------------------------------------------------------------------

def test_ros2_run_lookup_starts_the_controller(colcon_install, probe, executor,  # noqa: F811
                                               tmp_path):
    prefix = colcon_install
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    # Only the install tree: no source checkout on the path (cwd is a scratch directory).
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site),
               PYTHONUNBUFFERED='1')
    exe = ros2_run_lookup(env['AMENT_PREFIX_PATH'].split(os.pathsep), 't3mpc_ros',
                          'controller')
    path = _params_file(tmp_path, 'controller',
                        {'mpc.ny': 8, 'mpc.nu': 8, 'input_timeout': 0.25})
    # ros2 run executes the file itself (its shebang names the interpreter).
    proc = subprocess.Popen([str(exe), '--ros-args', '--params-file', str(path)], env=env,
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    output = LineReader(proc.stdout)
    try:
        assert spin_until(executor, lambda: ('controller', '/') in
                          probe.get_node_names_and_namespaces()), output.lines
        client = ParamClient(probe, executor, '/controller')
        assert client.get(['mpc.ny', 'mpc.nu', 'input_timeout', 'model']) == {
            'mpc.ny': 8, 'mpc.nu': 8, 'input_timeout': 0.25, 'model': 'paper'}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=DEADLINE_SEC) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    output.wait_for(r'$^', timeout_sec=1.0)        # drain what is left
    assert not any('Traceback' in line for line in output.lines), output.lines


def test_realtime_plant_never_stamps_a_state_in_the_future(ros_context):  # noqa: F811
    """
    A late first tick: the grid is moved back onto the timer's phase, once.

    The plant's clock is replaced by a fake one and its tick called by hand: the first
    tick at t = 0 anchors the grid, the timer's next ticks come 8 ms before the grid times
    (the first was 8 ms late).  Without the shift each state would be stamped 8 ms ahead of
    the time it was published (a negative state-to-command latency); with it every stamp
    is at or before its tick, one shift is counted, and every tick publishes one sample.
    """
    from rclpy.time import Time

    class FakeClock:
        def __init__(self):
            self.ns = 1_000_000_000

        def now(self):
            return Time(nanoseconds=self.ns)

    node = PlantNode(context=ros_context, parameter_overrides=[
        Parameter('model', value='unicycle'), Parameter('x0', value=[0.0, 0.0, 0.0])])
    try:
        clock = FakeClock()
        node.get_clock = lambda: clock
        period = int(round(T * 1e9))
        start = clock.ns
        ticks = [start] + [start + k * period - 8_000_000 for k in range(1, 20)]
        stamps = []
        for tick in ticks:
            clock.ns = tick
            node._realtime_step()
            stamps.append(node._state_ns)
        assert all(stamp <= tick for stamp, tick in zip(stamps, ticks)), \
            [(s - t) * 1e-6 for s, t in zip(stamps, ticks)]
        assert node.grid_shifts == 1 and node.plant.k == len(ticks)
        assert len(set(stamps)) == len(ticks)
    finally:
        node.destroy_node()
