"""
Every number parameter has a closed range, and the range a node declares is the core's.

The scalar fields of the core settings dataclasses declare their closed range next to the
field (``t3mpc_ros.core.settings.bounded``); ``settings_specs`` turns it into the
descriptor's FloatingPointRange / IntegerRange, and the plant node's hand-written specs
repeat the PlantSettings / DisturbanceSettings ranges.  The tests check: (1) no integer or
double parameter of any node is without a range (and no core scalar field without one);
(2) each range that comes from a core field is the field's range, the core accepts both
ends and rejects the next representable value outside each end; (3) through the real
parameter service, a value outside a core-derived range is rejected with a reason (rclpy's
range check far outside, the core's check within rclpy's 1e-6 end tolerance) and the value
stays unchanged, while both ends are accepted.
"""

import dataclasses
import math

import pytest
from rclpy.parameter import Parameter
from ros_helpers import executor, ParamClient, probe, ros_context  # noqa: F401

from t3mpc_ros.core.fuzzy import EstimatorSettings, FuzzySettings
from t3mpc_ros.core.mpc import PaperMPCSettings, RobotMPCSettings
from t3mpc_ros.core.plants import DisturbanceSettings, PlantSettings
from t3mpc_ros.core.references import ReferenceSettings
from t3mpc_ros.core.settings import field_range, SettingsError
from t3mpc_ros.nodes import controller, estimator, plant, recorder, reference, serial_bridge
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.params import ParameterError

NODES = {'controller': controller, 'estimator': estimator, 'reference': reference,
         'plant': plant, 'serial_bridge': serial_bridge, 'recorder': recorder}

# (settings class, node, parameter-name prefix): where each class's fields become parameters.
SOURCES = [
    (PaperMPCSettings, 'controller', 'mpc.'),
    (RobotMPCSettings, 'controller', 'robot_mpc.'),
    (FuzzySettings, 'estimator', 'fuzzy.'),
    (EstimatorSettings, 'estimator', 'rls.'),
    (ReferenceSettings, 'reference', ''),
    (PlantSettings, 'plant', ''),
    (DisturbanceSettings, 'plant', 'd.'),
]

# The one range with an infinite end: .inf is robot_mpc.gradient_clip's "no clip" value.
INFINITE_ENDS = {'robot_mpc.gradient_clip'}

# Other fields to set when a field is at (or just past) an end, so that the cross-field
# checks (nu <= ny, p0 <= p_max, reachable bound_margin, ...) hold and only the range
# decides.  Keyed (class, field): a dict, or a function of the field's value giving one
# (track_width and wheel_speed_max are positive together or both 0).
COMPANIONS = {
    (PaperMPCSettings, 'ny'): {'nu': 1},
    (PaperMPCSettings, 'nu'): {'ny': 200},
    (FuzzySettings, 'spread_left'): {'clip_margin': 1e-6},
    (FuzzySettings, 'spread_right'): {'clip_margin': 1e-6},
    (FuzzySettings, 'clip_margin'): {'spread_left': 20.0, 'spread_right': 20.0},
    (FuzzySettings, 'alpha_lower'): {'alpha_upper': 100.0},
    (FuzzySettings, 'alpha_upper'): {'alpha_lower': 0.01},
    (EstimatorSettings, 'p0'): {'p_max': 1e8},
    (EstimatorSettings, 'p_max'): {'p0': 1e-6},
    (RobotMPCSettings, 'bound_margin'): {'a_max': 1000.0, 'alpha_max': 1000.0},
    (RobotMPCSettings, 'track_width'): lambda v: {'wheel_speed_max': 1.0 if v > 0 else 0.0},
    (RobotMPCSettings, 'wheel_speed_max'): lambda v: {'track_width': 0.3 if v > 0 else 0.0},
}
# A robot-MPC field at an end can make the default bound_margin unreachable in one sample
# (v_max = 100, a_max = 1e-3, T = 1e-4, ...): a zero margin is always reachable.
ROBOT_DEFAULT_COMPANIONS = {'bound_margin': 0.0}


def _specs(node):
    return {spec.name: spec for spec in NODES[node].SPECS}


def _bounded_fields():
    """Yield (class, node, parameter name, field name, (low, high)) for each ranged field."""
    for cls, node, prefix in SOURCES:
        for f in dataclasses.fields(cls):
            span = field_range(cls, f.name)
            if span is not None:
                yield cls, node, prefix + f.name, f.name, span


CORE_CASES = list(_bounded_fields())
CORE_IDS = ['{}.{}'.format(c[0].__name__, c[3]) for c in CORE_CASES]


def _build(cls, name, value):
    kwargs = dict(ROBOT_DEFAULT_COMPANIONS) if cls is RobotMPCSettings else {}
    companions = COMPANIONS.get((cls, name), {})
    kwargs.update(companions(value) if callable(companions) else companions)
    kwargs[name] = value
    return cls(**kwargs)


# ------------------------------------------------------------------- (1) every range is there
@pytest.mark.parametrize('node', sorted(NODES))
def test_every_number_parameter_has_a_range(node):
    for spec in NODES[node].SPECS:
        if spec.type_name not in ('integer', 'double'):
            continue
        assert spec.range is not None, '{}: {} has no range'.format(node, spec.name)
        descriptor = spec.descriptor()
        if spec.type_name == 'integer':
            assert [(r.from_value, r.to_value, r.step) for r in descriptor.integer_range] == \
                [(spec.range[0], spec.range[1], 1)], spec.name
            assert not descriptor.floating_point_range, spec.name
        else:
            # step 0.0: continuous (rclpy then checks only the two ends).
            assert [(r.from_value, r.to_value, r.step)
                    for r in descriptor.floating_point_range] == \
                [(spec.range[0], spec.range[1], 0.0)], spec.name
            assert not descriptor.integer_range, spec.name
        finite = all(math.isfinite(b) for b in spec.range)
        assert finite or spec.name in INFINITE_ENDS, '{}: {} range {} is not finite'.format(
            node, spec.name, spec.range)


@pytest.mark.parametrize('cls', [c for c, _, _ in SOURCES], ids=lambda c: c.__name__)
def test_every_scalar_core_field_declares_its_range(cls):
    for f in dataclasses.fields(cls):
        scalar = isinstance(f.default, (int, float)) and not isinstance(f.default, bool)
        assert scalar == (field_range(cls, f.name) is not None), \
            '{}.{}: a scalar number field needs bounded(), nothing else has one'.format(
                cls.__name__, f.name)


# ---------------------------------------------------------- (2) the descriptor is the core's
@pytest.mark.parametrize('cls, node, parameter, name, span', CORE_CASES, ids=CORE_IDS)
def test_node_range_is_the_core_range(cls, node, parameter, name, span):
    specs = _specs(node)
    assert parameter in specs, '{} has no parameter {}'.format(node, parameter)
    assert specs[parameter].range == span
    integral = isinstance(span[0], int)
    assert specs[parameter].type_name == ('integer' if integral else 'double')


@pytest.mark.parametrize('cls, node, parameter, name, span', CORE_CASES, ids=CORE_IDS)
def test_core_accepts_both_ends_and_rejects_just_outside(cls, node, parameter, name, span):
    low, high = span
    assert getattr(_build(cls, name, low), name) == low
    assert getattr(_build(cls, name, high), name) == high
    if isinstance(low, int):
        outside = [low - 1, high + 1, float(low)]       # and an int field takes no float
    else:
        outside = [math.nextafter(low, -math.inf), math.nan]
        if math.isfinite(high):
            outside.append(math.nextafter(high, math.inf))
        else:
            assert parameter in INFINITE_ENDS
    for value in outside:
        with pytest.raises(SettingsError, match=r'{}\.{} = .* must be an? \w+ in \['.format(
                cls.__name__, name)):
            _build(cls, name, value)


def test_ranges_are_closed_at_rclpy_tolerance_by_the_core():
    # rclpy accepts a double within a relative 1e-6 of an end; the core does not, and the
    # node's cross-check builds the settings, so a node accepts exactly [low, high].
    low, high = field_range(EstimatorSettings, 'forgetting')
    spec = _specs('estimator')['rls.forgetting']
    nudged = high * (1.0 + 1e-7)
    assert spec.check(nudged) is None          # rclpy's rule, mirrored by ParamSpec
    with pytest.raises(SettingsError, match='forgetting'):
        EstimatorSettings(forgetting=nudged)


# ------------------------------------------------------- (3) through the parameter service
def test_out_of_range_core_parameter_is_rejected_by_the_service(
        ros_context, probe, executor):  # noqa: F811
    node = EstimatorNode(context=ros_context)
    executor.add_node(node)
    try:
        client = ParamClient(probe, executor, '/estimator')
        described = client.describe(['rls.forgetting'])['rls.forgetting']
        assert [(r.from_value, r.to_value, r.step)
                for r in described.floating_point_range] == [(0.5, 1.0, 0.0)]
        before = client.get(['rls.forgetting'])
        in_force = dict(node.params.values)
        # Far outside: rclpy's own range check, before any callback.
        far = client.set_one('rls.forgetting', 1.5)
        assert not far.successful
        assert 'rls.forgetting' in far.reason and 'out of range' in far.reason, far.reason
        # Inside rclpy's end tolerance but outside the core's closed range: the core's
        # reason, through the node's cross-check.
        near = client.set_one('rls.forgetting', 1.0 + 5e-7)
        assert not near.successful
        assert 'EstimatorSettings.forgetting' in near.reason, near.reason
        assert 'in [0.5, 1.0]' in near.reason, near.reason
        below = client.set_one('rls.forgetting', math.nextafter(0.5, 0.0))
        assert not below.successful and 'forgetting' in below.reason, below.reason
        assert client.get(['rls.forgetting']) == before
        assert node.params.pending == set()
        assert node.params.apply_pending() == set()
        assert dict(node.params.values) == in_force
        # Both ends are allowed by the descriptor and the core alike.
        for end in (1.0, 0.5):
            assert client.set_one('rls.forgetting', end).successful, end
            assert client.get(['rls.forgetting']) == {'rls.forgetting': end}
        assert node.params.apply_pending() == {'rls.forgetting'}
        assert node.params['rls.forgetting'] == 0.5
    finally:
        executor.remove_node(node)
        node.destroy_node()


def test_out_of_range_core_parameter_at_start_up_names_the_range(ros_context):  # noqa: F811
    with pytest.raises(ParameterError) as caught:
        EstimatorNode(context=ros_context,
                      parameter_overrides=[Parameter('rls.p_max', value=1e9)])
    message = str(caught.value)
    for fragment in ("node '/estimator'", "parameter 'rls.p_max'", 'in [1e-06, 100000000.0]'):
        assert fragment in message, message
