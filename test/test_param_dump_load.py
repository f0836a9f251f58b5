"""
``ros2 param dump`` then ``ros2 param load``: every node's parameters come back as they were.

The round trip is the Jazzy ros2 CLI's (ros2cli 0.32), through the same rclpy functions:

* dump (ros2param/verb/dump.py): list the node's parameters, get their values
  (``parameter_value_to_python``), nest the dotted names into mappings under
  ``{node: {ros__parameters: ...}}`` and print ``yaml.dump(..., default_flow_style=False)``
  (``.inf``, ``1.0e-05``);
* load (ros2param.api.load_parameter_file): ``AsyncParameterClient.load_parameter_file``,
  which reads the file with ``rclpy.parameter.parameter_dict_from_yaml_file``, where each
  value is re-parsed from its ``str()`` by ``get_parameter_value`` (PyYAML, YAML 1.1:
  ``1e-05`` and ``inf`` are strings), then set through the node's parameter service.

Before the nodes turned such strings back into doubles (nodes/params.py), every ``.inf``
bound and ``mpc.eps_abs: 1.0e-05`` failed with ``Wrong parameter type``.  Checked: the
re-parsing itself (rclpy's, unchanged, still yields strings for those), the round trip of
every node's full parameter set, with each shipped config/*.yaml (the four node files and
every scenario's node parameters), through the pure functions and through live nodes; a
dump is also a ``--params-file`` the node starts from; ``ros2 param set`` with such text;
every rejection names the parameter set; ``use_sim_time`` cannot be switched on a live node.
"""

import math
from pathlib import Path

import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.parameter import get_parameter_value, Parameter, parameter_dict_from_yaml_file
from ros_helpers import (executor, fresh_context, ParamClient, probe, ROOT,  # noqa: F401
                         ros_context, spin_until, wait_for_future)
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.nodes import controller, estimator, plant, recorder, reference, serial_bridge
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.param_text import numbers_from_text
from t3mpc_ros.nodes.plant import PlantNode
from t3mpc_ros.nodes.recorder import RecorderNode
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.serial_bridge import SerialBridgeNode
import yaml

MODULES = {'reference': reference, 'estimator': estimator, 'controller': controller,
           'plant': plant, 'serial_bridge': serial_bridge, 'recorder': recorder}
CONFIG_NODES = ('reference', 'estimator', 'controller', 'plant')
SCENARIOS = sorted(p.stem for p in (ROOT / 'config' / 'scenarios').glob('*.yaml'))
READ_ONLY = 'Trying to set a read-only parameter: {}.'


def _plain(value):
    return list(value) if isinstance(value, (list, tuple)) or \
        type(value).__name__ == 'array' else value


def _same(a, b) -> bool:
    """Return whether two parameter values are equal, type included (inf == inf)."""
    a, b = _plain(a), _plain(b)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _dump(node_name: str, values: dict, path: Path) -> Path:
    """Write values as ``ros2 param dump`` prints them (dotted names nested, block style)."""
    tree: dict = {}
    for name in sorted(values):
        *groups, leaf = name.split('.')
        branch = tree
        for group in groups:
            branch = branch.setdefault(group, {})
        branch[leaf] = values[name]
    path.write_text(yaml.dump({node_name: {'ros__parameters': tree}},
                              default_flow_style=False), encoding='utf-8')
    return path


def _reloaded(path: Path) -> dict:
    """Return name -> rclpy Parameter as ``ros2 param load`` sends them (before the node)."""
    return {name: Parameter.from_parameter_msg(msg)
            for name, msg in parameter_dict_from_yaml_file(str(path), True).items()}


def _node_value(spec, parameter: Parameter):
    """Return what the node takes from a loaded parameter (its pre-set step)."""
    if parameter.type_ in (Parameter.Type.STRING, Parameter.Type.STRING_ARRAY):
        numbers = numbers_from_text(spec.type_name, parameter.value)
        if numbers is not None:
            return list(numbers) if isinstance(numbers, tuple) else numbers
    return parameter.value


def _full_set(node: str, scenario: str) -> dict:
    """Every parameter of a node: its defaults, then the scenario's values for it."""
    values = {spec.name: _plain(spec.default) for spec in MODULES[node].SPECS}
    if scenario:
        params = node_parameters(scenario_from_mapping(load_scenario_mapping(scenario),
                                                       scenario))
        values.update({k: _plain(v) for k, v in params.get(node, {}).items()})
    return values


# ------------------------------------------------------------ rclpy's re-parsing, unchanged
def test_rclpy_still_reads_exponents_and_inf_as_text(tmp_path):
    # What the nodes undo: if rclpy ever stops doing this, the conversion is dead code.
    path = _dump('/controller', {'a': 1.0e-05, 'b': [math.inf, -math.inf], 'c': [-math.inf, 1.0],
                                 'd': 0.5, 'e': 1.0e20}, tmp_path / 'p.yaml')
    assert '1.0e-05' in path.read_text() and '.inf' in path.read_text()
    got = _reloaded(path)
    assert (got['a'].type_, got['a'].value) == (Parameter.Type.STRING, '1e-05')
    assert (got['b'].type_, got['b'].value) == (Parameter.Type.STRING_ARRAY, ['inf', '-inf'])
    assert (got['c'].type_, got['c'].value) == (Parameter.Type.STRING, '[-inf, 1.0]')
    assert (got['d'].type_, got['d'].value) == (Parameter.Type.DOUBLE, 0.5)
    assert (got['e'].type_, got['e'].value) == (Parameter.Type.STRING, '1e+20')


@pytest.mark.parametrize('kind, text, expected', [
    ('double', '1e-05', 1e-05), ('double', 'inf', math.inf), ('double', '-inf', -math.inf),
    ('double', '1e+20', 1e20), ('double[]', ['inf', '-inf'], (math.inf, -math.inf)),
    ('double[]', '[-inf, 1.0, 1e-05]', (-math.inf, 1.0, 1e-05)),
    ('double', '3', None), ('double', 'abc', None), ('double[]', '[1, 2]', None),
    ('double[]', '[]', None), ('double[]', 'inf', None), ('string', 'inf', None),
    ('double[]', ['inf', 'x'], None), ('integer', '1e3', None),
])
def test_numbers_from_text(kind, text, expected):
    assert numbers_from_text(kind, text) == expected


# ------------------------------------------- every node's full parameter set, pure functions
CASES = [(node, '') for node in MODULES] + [
    (node, scenario) for scenario in SCENARIOS for node in CONFIG_NODES]


@pytest.mark.parametrize('node, scenario', CASES, ids=['{}-{}'.format(n, s or 'defaults')
                                                       for n, s in CASES])
def test_a_dump_reloads_to_the_same_values(node, scenario, tmp_path):
    specs = {spec.name: spec for spec in MODULES[node].SPECS}
    values = _full_set(node, scenario)
    loaded = _reloaded(_dump('/' + node, values, tmp_path / 'dump.yaml'))
    assert set(loaded) == set(values)
    for name, parameter in loaded.items():
        spec = specs[name]
        taken = _node_value(spec, parameter)
        assert spec.check(taken) is None, (name, parameter.type_, parameter.value)
        assert _same(taken, values[name]), (name, parameter.type_, parameter.value)


def test_the_shipped_controller_file_needs_the_conversion(tmp_path):
    # The report: config/controller.yaml's .inf bounds and 1.0e-05 tolerances.
    values = _full_set('controller', 'chaotic')
    loaded = _reloaded(_dump('/controller', values, tmp_path / 'dump.yaml'))
    as_text = sorted(n for n, p in loaded.items()
                     if p.type_ in (Parameter.Type.STRING, Parameter.Type.STRING_ARRAY)
                     and not isinstance(values[n], str) and not _is_strings(values[n]))
    assert {'mpc.eps_abs', 'mpc.eps_rel', 'mpc.u_max', 'mpc.u_min', 'mpc.du_max',
            'mpc.y_min'} <= set(as_text), as_text


def _is_strings(value) -> bool:
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


# ---------------------------------------------------------------------------- live nodes
def _make(node: str, context, tmp_path: Path):
    if node in CONFIG_NODES:
        cls = {'reference': ReferenceNode, 'estimator': EstimatorNode,
               'controller': ControllerNode, 'plant': PlantNode}[node]
        return cls(context=context, cli_args=[
            '--ros-args', '--params-file', str(ROOT / 'config' / (node + '.yaml'))])
    if node == 'serial_bridge':
        return SerialBridgeNode(context=context, parameter_overrides=[
            Parameter('port', value='loop://'), Parameter('authenticate', value=False)])
    return RecorderNode(context=context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'bags'))])


def _destroy(node) -> None:
    if isinstance(node, RecorderNode):
        node.close()                    # the bag is closed before the node goes
    elif isinstance(node, SerialBridgeNode):
        node.on_shutdown()
    node.destroy_node()


@pytest.fixture
def live(ros_context, executor, probe, tmp_path):  # noqa: F811
    """Return make(kind): the node, spun by ``executor``, and a ParamClient of it."""
    made = []

    def make(kind):
        node = _make(kind, ros_context, tmp_path)
        made.append(node)
        executor.add_node(node)
        return node, ParamClient(probe, executor, node.get_fully_qualified_name())

    yield make
    for node in made:
        executor.remove_node(node)
        _destroy(node)


@pytest.mark.parametrize('kind', sorted(MODULES))
def test_ros2_param_dump_then_load_on_a_live_node(kind, live, executor,  # noqa: F811
                                                  tmp_path):
    node, client = live(kind)
    names = sorted(client.names())
    before = client.get(names)
    in_force = dict(node.params.values)
    path = _dump(node.get_fully_qualified_name(), before, tmp_path / 'dump.yaml')
    future = client.client.load_parameter_file(str(path), use_wildcard=True)
    response = wait_for_future(executor, future)
    sent = list(parameter_dict_from_yaml_file(str(path), True))
    assert len(response.results) == len(sent) == len(names)
    read_only = {name for name, d in client.describe(names).items() if d.read_only}
    for name, result in zip(sent, response.results):
        if name in read_only:
            assert (result.successful, result.reason) == (False, READ_ONLY.format(name))
        else:
            assert result.successful, (name, result.reason)
    after = client.get(names)
    assert all(_same(after[n], before[n]) for n in names), \
        [(n, before[n], after[n]) for n in names if not _same(after[n], before[n])]
    # Every writable parameter was set again, to the value in force (the node's own step
    # may have applied the staged changes already).
    node.params.apply_pending()
    assert dict(node.params.values) == in_force


@pytest.mark.parametrize('kind', CONFIG_NODES)
def test_a_dump_is_a_params_file_the_node_starts_from(kind, live, tmp_path):
    node, client = live(kind)
    names = sorted(client.names())
    before = client.get(names)
    path = _dump(node.get_fully_qualified_name(), before, tmp_path / 'dump.yaml')
    cls = type(node)
    with fresh_context(['--ros-args', '--params-file', str(path)]) as context:
        again = cls(context=context)
        try:
            got = {n: _plain(again.get_parameter(n).value) for n in names}
        finally:
            again.destroy_node()
    assert all(_same(got[n], before[n]) for n in names)


def _as_cli_text(name: str, text: str) -> Parameter:
    """Return the parameter ``ros2 param set NODE name text`` sends (get_parameter_value)."""
    return Parameter.from_parameter_msg(ParameterMsg(name=name,
                                                     value=get_parameter_value(text)))


def test_ros2_param_set_with_exponent_and_inf_text(live, executor):  # noqa: F811
    node, client = live('controller')

    def set_text(name, text):
        future = client.client.set_parameters([_as_cli_text(name, text)])
        return wait_for_future(executor, future).results[0]

    assert set_text('mpc.eps_abs', '1e-06').successful
    assert set_text('mpc.u_max', '[inf, inf, 1.0]').successful
    assert set_text('mpc.du_min', '[-inf, -inf, -inf]').successful
    assert client.get(['mpc.eps_abs', 'mpc.u_max']) == {
        'mpc.eps_abs': 1e-06, 'mpc.u_max': [math.inf, math.inf, 1.0]}
    assert spin_until(executor, lambda: node.params.apply_pending() is not None and
                      node.params['mpc.eps_abs'] == 1e-06)
    result = set_text('mpc.u_max', '[inf, nan, 1.0]')
    assert not result.successful
    assert result.reason.startswith('mpc.u_max = [inf, nan, 1.0] is invalid: must not be NaN')
    result = set_text('mpc.eps_abs', 'abc')             # not a number: rclpy's type check
    assert not result.successful and 'Wrong parameter type' in result.reason
    assert node.params['mpc.u_max'] == (math.inf, math.inf, 1.0)


# ----------------------------------------------------------- every rejection names itself
REJECTIONS = [
    # (node, parameter, value, what the reason must hold besides "<name> = <value>")
    ('controller', 'mpc.u_max', [-1.0, -1.0, -1.0], 'u_min <= 0 <= u_max'),
    ('controller', 'mpc.u_min', [1.0, 1.0, 1.0], 'u_min <= 0 <= u_max'),
    ('controller', 'mpc.y_max', [-math.inf, 1.0, 1.0], 'greater than y_min'),
    ('estimator', 'rls.p0', 20000.0, 'p_max'),
    ('estimator', 'rls.p_max', 50.0, 'p0'),
    ('reference', 'sine_frequency_hz', [0.5, -1.0, 0.5], 'three frequencies in [0, 100'),
    ('plant', 'F.terms', 'bogus 1.0 1', 'kind coef i [j]'),
    ('serial_bridge', 'reconnect_max', 0.05, 'reconnect_min = 0.1 must be <= reconnect_max'),
]


@pytest.mark.parametrize('kind, name, value, rule', REJECTIONS,
                         ids=['{}-{}'.format(k, n) for k, n, _, _ in REJECTIONS])
def test_a_rejection_names_the_parameter_set_and_the_rule(kind, name, value, rule, live):
    node, client = live(kind)
    before = client.get([name])
    result = client.set_one(name, value)
    assert not result.successful
    shown = '[{}]'.format(', '.join(repr(v) for v in value)) if isinstance(value, list) \
        else repr(value)
    assert result.reason.startswith('{} = {} '.format(name, shown)), result.reason
    assert rule in result.reason, result.reason
    assert client.get([name]) == before


def test_use_sim_time_cannot_be_switched_on_a_live_real_time_node(
        live, probe, executor):  # noqa: F811
    from diagnostic_msgs.msg import DiagnosticArray
    node, client = live('controller')
    result = client.set_one('use_sim_time', True)
    assert not result.successful
    assert result.reason == ('use_sim_time: fixed at start-up (it is false); restart the node '
                             'to change it')
    assert client.get(['use_sim_time']) == {'use_sim_time': False}
    assert not node.get_clock().ros_time_is_active
    # The symptom of the issue: a switched node stamped its diagnostics 0.
    stamps = []
    probe.create_subscription(DiagnosticArray, '/diagnostics',
                              lambda msg: stamps.append(msg.header.stamp.sec), 10)
    assert spin_until(executor, lambda: len(stamps) >= 2)
    assert all(sec > 0 for sec in stamps), stamps
