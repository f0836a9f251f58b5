"""
Scenario settings: the validated :class:`Scenario` and :func:`scenario_from_mapping`.

The keys of a scenario mapping and their bounds are described in
:mod:`t3mpc_ros.core.scenario`, which re-exports every public name of this module (import
them from there).  This module holds the dataclass, its parsing and validation; the closed
loop and the metrics stay in :mod:`~t3mpc_ros.core.scenario`.
"""

from dataclasses import dataclass
import math
from typing import Any, Dict, Mapping, Optional

from t3mpc_ros.core.delay import MAX_DELAY
from t3mpc_ros.core.fuzzy import EstimatorSettings, FuzzySettings
from t3mpc_ros.core.mpc import PaperMPCSettings, RobotMPCSettings
from t3mpc_ros.core.plants import PlantSettings
from t3mpc_ros.core.references import ReferenceSettings
from t3mpc_ros.core.settings import from_mapping, SettingsError

MODELS = ('paper', 'robot')
ESTIMATORS = ('t3', 'it2', 't1', 'none')
_TOP_KEYS = {'name', 'description', 'duration', 'settle_time', 'model', 'estimator', 'plant',
             'reference', 'mpc', 'robot_mpc', 'fuzzy', 'rls', 'divergence_error',
             'max_fallback_share', 'delay_samples'}
_SECTIONS = ('plant', 'reference', 'mpc', 'robot_mpc', 'fuzzy', 'rls')
#: Longest simulated run [s]: one day (4.3 M samples at T = 0.02 s).
MAX_DURATION = 86400.0
#: Default and allowed range of divergence_error [m] and of max_fallback_share.
DIVERGENCE_ERROR = 50.0
DIVERGENCE_ERROR_RANGE = (1.0e-3, 1.0e6)
MAX_FALLBACK_SHARE = 0.1


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; build it with :func:`scenario_from_mapping`."""

    name: str
    description: str
    duration: float
    settle_time: float
    model: str
    estimator: str
    plant: PlantSettings
    reference: ReferenceSettings
    mpc: PaperMPCSettings
    robot_mpc: Optional[RobotMPCSettings]   # None in paper mode
    fuzzy: FuzzySettings
    rls: EstimatorSettings
    divergence_error: float = DIVERGENCE_ERROR
    max_fallback_share: float = MAX_FALLBACK_SHARE
    delay_samples: int = 0

    @property
    def steps(self) -> int:
        """Return the number of samples in the run."""
        return int(round(self.duration / self.plant.T))


def _robot_settings(data, where):
    return from_mapping(RobotMPCSettings, data, where)


def _section(data: Mapping[str, Any], key: str, source: str) -> Dict[str, Any]:
    """Return a copy of section ``key`` (a mapping, or empty when missing or null)."""
    value = data.get(key)
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise SettingsError('{}: {} = {!r} is invalid: must be a mapping of its fields '
                            '(key: value lines under {}:)'.format(source, key, value, key))
    return dict(value)


def _number(source: str, key: str, value: Any, low: float, high: float) -> float:
    """Return value as a float if it is a number in [low, high], else raise SettingsError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value) or not low <= value <= high:
        raise SettingsError('{}: {} = {!r} is invalid: must be a number in [{}, {}]'.format(
            source, key, value, low, high))
    return float(value)


def _top_level(data: Mapping[str, Any], source: str) -> tuple:
    """
    Check the top-level keys and scalars of a scenario mapping (not its sections).

    :returns: (model, estimator, duration, settle_time, divergence_error,
        max_fallback_share, delay_samples).
    :raises SettingsError: naming the key and value that are wrong.
    """
    if not isinstance(data, Mapping):
        raise SettingsError('{}: a scenario must be a mapping, got {!r}'.format(source, data))
    unknown = sorted((str(k) for k in set(data) - _TOP_KEYS))
    if unknown:
        raise SettingsError('{}: unknown key(s) {}; allowed: {}'.format(
            source, ', '.join(unknown), ', '.join(sorted(_TOP_KEYS))))
    model = data.get('model', 'paper')
    if not isinstance(model, str) or model not in MODELS:
        raise SettingsError('{}: model = {!r} is invalid: must be one of {}'.format(
            source, model, ', '.join(MODELS)))
    estimator = data.get('estimator', 't3')
    if not isinstance(estimator, str) or estimator not in ESTIMATORS:
        raise SettingsError('{}: estimator = {!r} is invalid: must be one of {}'.format(
            source, estimator, ', '.join(ESTIMATORS)))
    for key in ('name', 'description'):
        if key in data and not isinstance(data[key], (str, int, float)):
            raise SettingsError('{}: {} = {!r} is invalid: must be text'.format(
                source, key, data[key]))
    duration = _number(source, 'duration', data.get('duration', 25.0), 0.0, MAX_DURATION)
    settle = _number(source, 'settle_time', data.get('settle_time', 2.0), 0.0, MAX_DURATION)
    if duration <= settle:
        raise SettingsError('{}: duration = {} must exceed settle_time = {}'.format(
            source, duration, settle))
    divergence = _number(source, 'divergence_error',
                         data.get('divergence_error', DIVERGENCE_ERROR), *DIVERGENCE_ERROR_RANGE)
    share = _number(source, 'max_fallback_share',
                    data.get('max_fallback_share', MAX_FALLBACK_SHARE), 0.0, 1.0)
    delay = data.get('delay_samples', 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= MAX_DELAY:
        raise SettingsError('{}: delay_samples = {!r} is invalid: must be an integer in [0, {}] '
                            '(0: no delay compensation)'.format(source, delay, MAX_DELAY))
    return model, estimator, duration, settle, divergence, share, delay


def scenario_from_mapping(data: Mapping[str, Any], source: str = 'scenario') -> Scenario:
    """
    Validate a scenario mapping and build its settings objects.

    :param data: the parsed YAML mapping.
    :param source: where it came from (file name), for error messages.
    :raises SettingsError: naming the key and value that are wrong.
    """
    model, estimator, duration, settle, divergence, share, delay = _top_level(data, source)
    sections = {key: _section(data, key, source) for key in _SECTIONS}
    plant = from_mapping(PlantSettings, sections['plant'], source + ': plant')
    steps = int(round(duration / plant.T))
    if steps < 1 or settle > (steps - 1) * plant.T + 1e-9:
        raise SettingsError('{}: duration = {} with settle_time = {} and T = {} leaves no sample '
                            'after the settling time: make duration >= settle_time + 2 T'.format(
                                source, duration, settle, plant.T))
    if delay and model == 'paper' and plant.model != 'paper':
        raise SettingsError('{}: delay_samples = {} in paper mode needs plant.model: paper '
                            '(the two-input command of (22) cannot be predicted over the '
                            'delay; robot mode compensates it on a chained or unicycle '
                            'plant)'.format(source, delay))
    if model == 'paper' and plant.model == 'unicycle':
        raise SettingsError('{}: plant.model = unicycle needs model: robot (the paper-mode MPC '
                            'commands chained or three-input plants)'.format(source))
    if model == 'robot' and plant.model == 'paper':
        raise SettingsError('{}: plant.model = paper (three inputs) needs model: paper'.format(
            source))
    reference_data = sections['reference']
    reference_data.setdefault('T', plant.T)
    reference = from_mapping(ReferenceSettings, reference_data, source + ': reference')
    if abs(reference.T - plant.T) > 1e-12:
        raise SettingsError('{}: reference.T = {} differs from plant.T = {}'.format(
            source, reference.T, plant.T))
    mpc_data = sections['mpc']
    mpc_data.setdefault('T', plant.T)
    mpc = from_mapping(PaperMPCSettings, mpc_data, source + ': mpc')
    robot = None
    if model == 'robot':
        robot_data = sections['robot_mpc']
        robot_data.setdefault('T', plant.T)
        robot = _robot_settings(robot_data, source + ': robot_mpc')
    elif sections['robot_mpc']:
        raise SettingsError('{}: robot_mpc is given but model is paper'.format(source))
    fuzzy_data = sections['fuzzy']
    if 'kind' in fuzzy_data:
        raise SettingsError('{}: fuzzy.kind is set by the top-level estimator key'.format(source))
    fuzzy_data['kind'] = 't3' if estimator == 'none' else estimator
    fuzzy = from_mapping(FuzzySettings, fuzzy_data, source + ': fuzzy')
    rls = from_mapping(EstimatorSettings, sections['rls'], source + ': rls')
    if len(rls.inputs) != fuzzy.n_inputs:
        raise SettingsError('{}: rls.inputs = {} has {} name(s) but fuzzy.n_inputs = {}: they '
                            'must agree (one FLS input per name)'.format(
                                source, list(rls.inputs), len(rls.inputs), fuzzy.n_inputs))
    return Scenario(str(data.get('name', source)), str(data.get('description', '')),
                    duration, settle, model, estimator, plant, reference, mpc,
                    robot, fuzzy, rls, divergence, share, delay)
