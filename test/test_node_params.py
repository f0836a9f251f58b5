"""
Declarative parameters on a real rclpy node, through the real parameter services.

A small node defined here declares a float with a range and a unit, a read-only int, an int
with a range, a string with choices, a float list with an element range and a validator, a
bool, and a cross-checked pair u_min < u_max.  The tests check the descriptors as
``ros2 param describe`` gets them, run-time rejection with a reason (values unchanged),
staging until apply_pending(), start-up rejection of a bad --params-file value
(ParameterError), and run_node's exit codes in a child process.
"""

import math
import signal
import subprocess
import sys
from types import MappingProxyType

import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter
from ros_helpers import (child_env, DEADLINE_SEC, executor, LineReader,  # noqa: F401
                         ParamClient, probe, ros_context, spin_until, spinning)

from t3mpc_ros.nodes.params import (declare_parameters, parameter_table_markdown,
                                    ParameterError, ParamSpec)

NODE_NAME = 'param_demo'


def _three_weights(value):
    return None if len(value) == 3 else 'must have exactly 3 elements'


def _bounds_ordered(proposed):
    if not proposed['u_min'] < proposed['u_max']:
        return 'u_min = {} must be < u_max = {}'.format(proposed['u_min'], proposed['u_max'])
    return None


SPECS = (
    ParamSpec('gain', 1.0, 'feedback gain', range=(0.0, 5.0), unit='1/s'),
    ParamSpec('horizon', 10, 'prediction horizon (samples)', range=(1, 50), read_only=True),
    ParamSpec('iterations', 25, 'solver iteration limit', range=(1, 1000)),
    ParamSpec('mode', 'paper', 'controller mode', choices=('paper', 'robot')),
    ParamSpec('u_min', -2.0, 'lower input bound', unit='m/s'),
    ParamSpec('u_max', 2.0, 'upper input bound', unit='m/s'),
    ParamSpec('weights', [1.0, 1.0, 1.0], 'output weights', range=(0.0, 100.0),
              validator=_three_weights, constraint='exactly 3 elements'),
    ParamSpec('verbose', False, 'log every step'),
)
DEFAULTS = {s.name: s.default for s in SPECS}


class DemoNode(Node):
    """A node with the specs above; prints a line from its on_shutdown hook."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        try:
            self.params = declare_parameters(self, SPECS, cross_check=_bounds_ordered)
        except ParameterError:
            # A half-built node would otherwise keep its parameter services in the graph
            # (the traceback holds it): a client could match them and wait forever.
            self.destroy_node()
            raise

    def on_shutdown(self) -> None:
        print('on_shutdown called', flush=True)


@pytest.fixture
def demo(ros_context, executor):  # noqa: F811
    with spinning(executor, DemoNode(context=ros_context)) as node:
        yield node


@pytest.fixture
def client(demo, probe, executor):  # noqa: F811
    return ParamClient(probe, executor, '/' + NODE_NAME)


def _as_list(value):
    return list(value) if isinstance(value, tuple) else value


def test_every_parameter_has_its_descriptor(demo, client):
    names = [s.name for s in SPECS]
    assert set(names) <= set(client.names())
    described = client.describe(names)
    for spec in SPECS:
        descriptor = described[spec.name]
        assert descriptor.type == spec.ros_type
        assert descriptor.description == spec.full_description()
        assert descriptor.read_only == spec.read_only
        assert descriptor.dynamic_typing is False
    gain = described['gain']
    assert gain.type == ParameterType.PARAMETER_DOUBLE
    assert gain.description == 'feedback gain [1/s]'
    assert [(r.from_value, r.to_value, r.step) for r in gain.floating_point_range] == \
        [(0.0, 5.0, 0.0)]
    horizon = described['horizon']
    assert horizon.read_only is True
    assert [(r.from_value, r.to_value, r.step) for r in horizon.integer_range] == [(1, 50, 1)]
    assert "one of: 'paper', 'robot'" in described['mode'].additional_constraints
    weights = described['weights']
    assert weights.type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert weights.additional_constraints == 'each element in [0.0, 100.0]; exactly 3 elements'
    assert client.get(names) == {k: _as_list(v) for k, v in DEFAULTS.items()}
    assert dict(demo.params.values) == DEFAULTS


@pytest.mark.parametrize('name, value, reason', [
    ('gain', 7.5, 'out of range'),                      # rclpy: descriptor range
    ('gain', -0.1, 'out of range'),
    ('gain', math.nan, 'out of range'),
    ('gain', 'fast', 'Wrong parameter type'),           # rclpy: static typing
    ('gain', 2, 'Wrong parameter type'),                # an int for a float
    ('iterations', 0, 'out of range'),
    ('iterations', 2.5, 'Wrong parameter type'),
    ('verbose', 1, 'Wrong parameter type'),
    ('horizon', 20, 'read-only'),                       # rclpy: read_only
    ('mode', 'bogus', "mode = 'bogus' is invalid: must be one of 'paper', 'robot'"),
    ('weights', [1.0, -1.0, 1.0], 'must be with each element in [0.0, 100.0]'),
    ('weights', [1.0, 1.0], 'must have exactly 3 elements'),     # validator
    ('weights', [1.0, math.nan, 1.0], 'must not be NaN'),
    ('u_min', 3.0, 'u_min = 3.0 must be < u_max = 2.0'),       # cross-check
    ('u_max', -2.0, 'u_min = -2.0 must be < u_max = -2.0'),
])
def test_bad_value_is_rejected_with_reason_and_nothing_changes(demo, client, name, value,
                                                               reason):
    names = [s.name for s in SPECS]
    before = client.get(names)
    result = client.set_one(name, value)
    assert result.successful is False
    assert reason in result.reason
    assert client.get(names) == before
    assert dict(demo.params.values) == DEFAULTS
    assert demo.params.pending == set()
    assert demo.params.apply_pending() == set()
    assert dict(demo.params.values) == DEFAULTS


def test_a_rejected_value_names_the_parameter_that_was_set(demo, client):
    # The cross-check's rule reads after u_min; setting u_max must still name u_max first.
    result = client.set_one('u_max', -2.0)
    assert not result.successful
    assert result.reason == 'u_max = -2.0 rejected: u_min = -2.0 must be < u_max = -2.0', \
        result.reason


def test_use_sim_time_is_fixed_at_start_up(demo, client):
    result = client.set_one('use_sim_time', True)
    assert not result.successful
    assert result.reason.startswith('use_sim_time: fixed at start-up (it is false)')
    assert demo.get_parameter('use_sim_time').value is False
    assert client.set_one('use_sim_time', False).successful      # the same value: no change


def test_our_rejections_are_counted(demo, client):
    assert demo.params.rejected == 0
    assert not client.set_one('mode', 'bogus').successful       # our check
    assert not client.set_one('gain', 7.5).successful           # rclpy's range check
    assert not client.set_one('u_min', 3.0).successful          # our cross-check
    assert demo.params.rejected == 2


def test_accepted_values_are_staged_until_apply_pending(demo, client):
    results = client.set_parameters(gain=2.5, mode='robot', weights=[2.0, 3.0, 4.0],
                                    iterations=100)
    assert all(r.successful for r in results.values()), results
    # rclpy holds the new values at once (`ros2 param get` shows them) ...
    assert client.get(['gain', 'mode', 'weights', 'iterations']) == {
        'gain': 2.5, 'mode': 'robot', 'weights': [2.0, 3.0, 4.0], 'iterations': 100}
    # ... but the node runs on the old snapshot until its next step boundary.
    snapshot = demo.params.values
    assert isinstance(snapshot, MappingProxyType)
    assert dict(snapshot) == DEFAULTS
    with pytest.raises(TypeError):
        snapshot['gain'] = 3.0
    assert demo.params.pending == {'gain', 'mode', 'weights', 'iterations'}
    assert demo.params.apply_pending() == {'gain', 'mode', 'weights', 'iterations'}
    assert demo.params.values['gain'] == 2.5
    assert demo.params['mode'] == 'robot'
    assert demo.params.values['weights'] == (2.0, 3.0, 4.0)
    assert dict(snapshot) == DEFAULTS                   # the old snapshot did not move
    assert demo.params.apply_pending() == set()
    # Setting a value equal to the one in force is accepted but changes nothing.
    assert client.set_one('gain', 2.5).successful
    assert demo.params.apply_pending() == set()


def test_cross_check_sees_staged_values_and_atomic_sets(demo, client):
    assert client.set_one('u_max', 0.5).successful              # staged, not applied
    assert demo.params.values['u_max'] == 2.0
    result = client.set_one('u_min', 1.0)                       # 1.0 < 2.0 in force, but
    assert not result.successful                                # not < the staged 0.5
    assert 'u_min = 1.0 must be < u_max = 0.5' in result.reason
    # Moving both bounds past each other needs an atomic set.
    assert not client.set_one('u_min', 3.0).successful
    assert client.set_atomically(u_min=3.0, u_max=4.0).successful
    assert demo.params.apply_pending() == {'u_min', 'u_max'}
    assert (demo.params['u_min'], demo.params['u_max']) == (3.0, 4.0)


def _write_params(tmp_path, body: str):
    path = tmp_path / 'params.yaml'
    lines = ['{}:'.format(NODE_NAME), '  ros__parameters:']
    lines += ['    ' + line for line in body.strip().splitlines()]
    path.write_text('\n'.join(lines) + '\n')
    return path


def test_params_file_values_form_the_first_snapshot(ros_context, tmp_path):  # noqa: F811
    path = _write_params(tmp_path, """
gain: 4.5
horizon: 20
mode: robot
u_min: -1.0
u_max: 0.5
weights: [0.5, 1.5, 2.5]
verbose: true
""")
    node = DemoNode(context=ros_context, cli_args=['--ros-args', '--params-file', str(path)])
    try:
        assert dict(node.params.values) == dict(
            DEFAULTS, gain=4.5, horizon=20, mode='robot', u_min=-1.0, u_max=0.5,
            weights=(0.5, 1.5, 2.5), verbose=True)
        assert node.params.apply_pending() == set()
    finally:
        node.destroy_node()


@pytest.mark.parametrize('body, expected', [
    ('gain: 9.0', ["node '/param_demo'", "parameter 'gain'", '9.0',
                   'allowed: a float written with a decimal point, in [0.0, 5.0]']),
    ('gain: 2', ["node '/param_demo'", "parameter 'gain'", 'wrong type', "'2'", 'INTEGER',
                 'e.g. 1.0, not 1']),
    ('horizon: 0', ["parameter 'horizon'", 'value: 0', 'in [1, 50]']),
    ('mode: fast', ["parameter 'mode'", "mode = 'fast' is invalid",
                    "one of 'paper', 'robot'"]),
    ('weights: [1.0, 2.0]', ["parameter 'weights'", 'weights = [1.0, 2.0] is invalid',
                             'exactly 3 elements']),
    ('weights: [1, 2, 3]', ["parameter 'weights'", 'wrong type', 'INTEGER_ARRAY',
                            '[1.0, 2.0], not [1, 2]']),
    ('u_min: 3.0', ["node '/param_demo'", 'inconsistent', 'u_min = 3.0 must be < u_max = 2.0',
                    'u_max=2.0', 'u_min=3.0']),
])
def test_bad_params_file_value_fails_construction(ros_context, tmp_path,  # noqa: F811
                                                  body, expected):
    path = _write_params(tmp_path, body)
    with pytest.raises(ParameterError) as caught:
        DemoNode(context=ros_context, cli_args=['--ros-args', '--params-file', str(path)])
    message = str(caught.value)
    for text in expected:
        assert text in message, message


def test_bad_parameter_override_fails_construction(ros_context):  # noqa: F811
    with pytest.raises(ParameterError, match=r"parameter 'iterations'.*value: 5000"):
        DemoNode(context=ros_context, parameter_overrides=[Parameter('iterations', value=5000)])


def _run_demo(params_path):
    code = ('import sys; from test_node_params import DemoNode; '
            'from t3mpc_ros.nodes.common import run_node; sys.exit(run_node(DemoNode))')
    return subprocess.Popen(
        [sys.executable, '-c', code, '--ros-args', '--params-file', str(params_path)],
        env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_run_node_exits_2_with_the_reason(tmp_path):
    proc = _run_demo(_write_params(tmp_path, 'gain: 9.0'))
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 2, err
    assert 'cannot start' in err
    assert "node '/param_demo': parameter 'gain'" in err and '9.0' in err
    assert 'Traceback' not in err


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_run_node_serves_parameters_and_exits_0_on_signal(tmp_path, ros_context,  # noqa: F811
                                                          executor, probe,  # noqa: F811
                                                          signum):
    proc = _run_demo(_write_params(tmp_path, 'gain: 0.5'))
    out = LineReader(proc.stdout)
    try:
        # The child's parameter services answer across processes (`ros2 param set`).
        client = ParamClient(probe, executor, '/' + NODE_NAME)
        assert client.get(['gain']) == {'gain': 0.5}
        rejected = client.set_one('gain', 9.0)
        assert not rejected.successful and 'out of range' in rejected.reason
        assert client.set_one('gain', 1.5).successful
        assert client.get(['gain']) == {'gain': 1.5}
        proc.send_signal(signum)
        proc.wait(timeout=DEADLINE_SEC)
    finally:
        proc.kill()
        proc.wait()
    err = proc.stderr.read()
    assert proc.returncode == 0, err
    assert out.wait_for('^on_shutdown called$', timeout_sec=5.0) is not None
    assert 'Traceback' not in err


def test_node_leaves_the_graph_after_shutdown(ros_context, executor, probe):  # noqa: F811
    node = DemoNode(context=ros_context)
    executor.add_node(node)

    def visible():
        return (NODE_NAME, '/') in probe.get_node_names_and_namespaces()
    assert spin_until(executor, visible)
    executor.remove_node(node)
    node.destroy_node()
    assert spin_until(executor, lambda: not visible())


def test_parameter_table_is_rendered_from_the_descriptors(demo, client):
    table = parameter_table_markdown(SPECS).splitlines()
    assert table[0] == '| parameter | type | default | allowed | read-only | description |'
    assert len(table) == 2 + len(SPECS)
    rows = {row.split('|')[1].strip().strip('`'): row for row in table[2:]}
    assert rows['gain'] == ('| `gain` | double | `1.0` | [0.0, 5.0] | no | '
                            'feedback gain [1/s] |')
    assert rows['horizon'] == ('| `horizon` | integer | `10` | [1, 50] | yes | '
                               'prediction horizon (samples) |')
    assert rows['weights'] == ('| `weights` | double[] | `[1.0, 1.0, 1.0]` | each element '
                               'in [0.0, 100.0]; exactly 3 elements | no | output weights |')
    # The description column is the live descriptor's text, as the service reports it.
    described = client.describe([s.name for s in SPECS])
    for name, row in rows.items():
        assert row.split('|')[-2].strip() == described[name].description


@pytest.mark.parametrize('kwargs, message', [
    ({'name': 'w', 'default': [1, 2.0], 'description': 'd'}, 'is not supported'),
    ({'name': 'w', 'default': [], 'description': 'd'}, 'is not supported'),
    ({'name': 'w', 'default': None, 'description': 'd'}, 'is not supported'),
    ({'name': '2x', 'default': 1.0, 'description': 'd'}, 'the name must be'),
    ({'name': 'x', 'default': 1.0, 'description': ' '}, 'non-empty description'),
    ({'name': 'x', 'default': 'a', 'description': 'd', 'range': (0.0, 1.0)},
     'a range needs a number'),
    ({'name': 'x', 'default': 1, 'description': 'd', 'range': (0.0, 2.0)}, 'int bounds'),
    ({'name': 'x', 'default': 1.0, 'description': 'd', 'range': (2.0, 0.0)}, 'low < high'),
    ({'name': 'x', 'default': 1.0, 'description': 'd', 'range': (0.0, math.nan)},
     'number (not NaN) bounds'),
    ({'name': 'x', 'default': 1.0, 'description': 'd', 'choices': ('a',)}, 'choices'),
    ({'name': 'x', 'default': 9.0, 'description': 'd', 'range': (0.0, 5.0)},
     'the default is invalid: x = 9.0 is invalid: must be in [0.0, 5.0]'),
    ({'name': 'x', 'default': 'c', 'description': 'd', 'choices': ('a', 'b')},
     "must be one of 'a', 'b'"),
])
def test_malformed_spec_is_refused(kwargs, message):
    with pytest.raises(ParameterError) as caught:
        ParamSpec(**kwargs)
    assert message in str(caught.value)


def test_an_infinite_range_end_is_an_allowed_value(ros_context, executor, probe):  # noqa: F811
    """A range end of .inf ("no bound", e.g. robot_mpc.gradient_clip) is a value rclpy takes."""
    spec = ParamSpec('clip', 0.1, 'gradient bound', range=(0.0, math.inf))
    assert spec.check(math.inf) is None
    assert spec.check(-0.1) == 'clip = -0.1 is invalid: must be in [0.0, inf]'
    assert spec.check(math.nan) == 'clip = nan is invalid: must not be NaN'
    with spinning(executor, Node('inf_demo', context=ros_context)) as node:
        store = declare_parameters(node, [spec])
        client = ParamClient(probe, executor, '/inf_demo')
        described = client.describe(['clip'])['clip']
        assert [(r.from_value, r.to_value, r.step) for r in described.floating_point_range] \
            == [(0.0, math.inf, 0.0)]
        assert client.set_one('clip', math.inf).successful       # math.isclose(inf, inf)
        assert client.get(['clip']) == {'clip': math.inf}
        rejected = client.set_one('clip', -0.1)
        assert not rejected.successful and 'out of range' in rejected.reason
        assert store.apply_pending() == {'clip'} and store['clip'] == math.inf


def test_unbounded_floats_may_be_infinite_but_never_nan():
    spec = ParamSpec('u_max', [math.inf, 1.0], 'upper bounds')
    assert spec.check((math.inf, -math.inf)) is None
    assert spec.check((math.nan, 1.0)) == 'u_max = [nan, 1.0] is invalid: must not be NaN'
    bounded = ParamSpec('gain', 1.0, 'gain', range=(0.0, 5.0))
    assert bounded.check(math.inf) == 'gain = inf is invalid: must be in [0.0, 5.0]'
