"""
The shipped parameter files config/<node>.yaml: in sync with their scenario, and loadable.

Each file says it holds the chaotic scenario's values (the paper's Table 2); a test keeps it
equal to what ``node_parameters`` derives from config/scenarios/chaotic.yaml, and each node
is started from its file through ``--ros-args --params-file`` (as ``ros2 run`` users do),
so a file that a node would reject, or a key it does not declare, fails here.
"""

from pathlib import Path

import pytest
from ros_helpers import fresh_context, ROOT
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.plant import PlantNode
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
import yaml

# What a file for `ros2 run` changes on purpose: the plant runs in real time, with no end,
# and its clock starts at the first command.
STANDALONE = {'plant': {'duration': 0.0, 'lockstep': False, 'wait_command': True}}
NODES = {'reference': ReferenceNode, 'estimator': EstimatorNode,
         'controller': ControllerNode, 'plant': PlantNode}


def _load(name: str) -> dict:
    data = yaml.safe_load((ROOT / 'config' / (name + '.yaml')).read_text())
    assert list(data) == ['/**/' + name], 'one wildcard section per file'
    return data['/**/' + name]['ros__parameters']


def _plain(value):
    return list(value) if isinstance(value, (list, tuple)) else value


@pytest.mark.parametrize('name', sorted(NODES))
def test_the_file_holds_the_chaotic_scenario_values(name):
    expected = node_parameters(scenario_from_mapping(load_scenario_mapping('chaotic'),
                                                     'chaotic'))[name]
    expected = dict(expected, **STANDALONE.get(name, {}))
    assert _load(name) == {k: _plain(v) for k, v in expected.items()}


@pytest.mark.parametrize('name', sorted(NODES))
def test_the_node_starts_from_its_file(name, tmp_path: Path):
    path = ROOT / 'config' / (name + '.yaml')
    values = _load(name)
    with fresh_context(['--ros-args', '--params-file', str(path)]) as context:
        node = NODES[name](context=context, namespace='/robot7')    # the wildcard matches
        try:
            declared = set(node._parameters)
            assert set(values) <= declared, sorted(set(values) - declared)
            for key, value in values.items():
                got = node.get_parameter(key).value
                assert _plain(got) == pytest.approx(value) if isinstance(value, float) \
                    else _plain(got) == value, (key, got, value)
        finally:
            node.destroy_node()
