"""
Scenario <-> node parameters: one naming convention for the whole graph.

Each node's parameters carry the names of the scenario fields they come from, so a
scenario YAML and the per-node parameter YAML files say the same thing in two shapes:

- ``plant``: the fields of PlantSettings; ``F.terms`` is one string of terms separated by
  ``;``, each ``kind coef i [j]`` (e.g. ``'sin 0.5 1; prod 0.3 2 3'``), ``d.*`` the fields of
  DisturbanceSettings with ``d.sinusoids`` as ``'amplitude frequency_hz phase; ...'``
  (strings, because a ROS parameter cannot be an empty array or a list of mappings);
  plus ``duration`` [s] (0 = run until stopped).
- ``reference``: the fields of ReferenceSettings, plus ``preview_length``.
- ``estimator``: ``estimator`` (t3 | it2 | t1 | none), ``target_model`` (chained | paper),
  ``fuzzy.<FuzzySettings field>`` (not ``kind``) and ``rls.<EstimatorSettings field>``.
- ``estimator`` and ``controller`` also: ``delay_samples`` (the scenario's; -1, auto, is
  a node parameter value only).
- ``controller``: ``model`` (paper | robot), ``plant_model``, ``mpc.<PaperMPCSettings
  field>`` and ``robot_mpc.<RobotMPCSettings field>``.

:func:`node_parameters` turns a validated scenario into these mappings (what ``bringup``
writes into each node's ``--params-file``); the ``*_settings`` functions turn a node's
parameter values back into core settings (what each node does at start-up and when a
parameter changes).
"""

import dataclasses
from typing import Any, Dict, Mapping

from t3mpc_ros.core.fuzzy import EstimatorSettings, FuzzySettings, INPUT_NAMES
from t3mpc_ros.core.mpc import PaperMPCSettings, RobotMPCSettings
from t3mpc_ros.core.plants import DisturbanceSettings, PlantSettings, Term, UnknownDynamicsSettings
from t3mpc_ros.core.references import CHAOTIC_FORMS, REFERENCE_KINDS, ReferenceSettings
from t3mpc_ros.core.scenario import horizon, Scenario, target_model
from t3mpc_ros.core.settings import field_range, from_mapping, SettingsError


def _plain(value: Any) -> Any:
    """Turn tuples into lists (ROS parameter arrays) and ints in float fields stay ints."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _fields(settings, skip=()) -> Dict[str, Any]:
    return {f.name: _plain(getattr(settings, f.name)) for f in dataclasses.fields(settings)
            if f.name not in skip}


def format_terms(terms) -> str:
    """Format F terms as ``'kind coef i j; ...'``."""
    return '; '.join('{} {!r} {} {}'.format(t.kind, float(t.coef), t.i, t.j) for t in terms)


def parse_terms(text: str) -> tuple:
    """
    Parse ``'kind coef i [j]; ...'`` into Term objects.

    :raises SettingsError: naming the term that is malformed.
    """
    terms = []
    for chunk in (c.strip() for c in text.split(';')):
        if not chunk:
            continue
        parts = chunk.split()
        try:
            if len(parts) not in (3, 4):
                raise ValueError
            j = int(parts[3]) if len(parts) == 4 else 1
            terms.append(Term(kind=parts[0], coef=float(parts[1]), i=int(parts[2]), j=j))
        except ValueError as err:
            raise SettingsError('F.terms: term {!r} is invalid: must be "kind coef i [j]" '
                                'with kind const|linear|sin|cos|square|prod{}'.format(
                                    chunk, (': ' + str(err)) if str(err) else '')) from None
    return tuple(terms)


def format_sinusoids(sinusoids) -> str:
    """Format disturbance sinusoids as ``'amplitude frequency_hz phase; ...'``."""
    return '; '.join(' '.join(repr(float(v)) for v in s) for s in sinusoids)


def parse_sinusoids(text: str) -> tuple:
    """Parse ``'amplitude frequency_hz phase; ...'``; SettingsError on a malformed triple."""
    out = []
    for chunk in (c.strip() for c in text.split(';')):
        if not chunk:
            continue
        try:
            values = tuple(float(v) for v in chunk.split())
        except ValueError:
            values = ()
        if len(values) != 3:
            raise SettingsError('d.sinusoids: {!r} is invalid: must be three numbers '
                                '"amplitude frequency_hz phase_rad"'.format(chunk))
        out.append(values)
    return tuple(out)


def plant_parameters(plant: PlantSettings, duration: float = 0.0) -> Dict[str, Any]:
    """Node parameters of the plant node for PlantSettings."""
    params = _fields(plant, skip=('F', 'd'))
    params['F.terms'] = format_terms(plant.F.terms)
    d = plant.d
    params.update({'d.constant': d.constant, 'd.sinusoids': format_sinusoids(d.sinusoids),
                   'd.noise_std': d.noise_std, 'd.seed': d.seed})
    params['duration'] = float(duration)
    return params


def plant_settings(values: Mapping[str, Any]) -> PlantSettings:
    """Build PlantSettings from plant-node parameter values (SettingsError if invalid)."""
    data = {f.name: values[f.name] for f in dataclasses.fields(PlantSettings)
            if f.name in values and f.name not in ('F', 'd')}
    data['F'] = UnknownDynamicsSettings(terms=parse_terms(values.get('F.terms', '')))
    data['d'] = DisturbanceSettings(
        constant=values.get('d.constant', 0.0),
        sinusoids=parse_sinusoids(values.get('d.sinusoids', '')),
        noise_std=values.get('d.noise_std', 0.0), seed=values.get('d.seed', 0))
    return from_mapping(PlantSettings, data, 'plant parameters')


def prefixed(values: Mapping[str, Any], prefix: str) -> Dict[str, Any]:
    """Return the entries of values whose name starts with ``prefix.``, prefix removed."""
    start = prefix + '.'
    return {k[len(start):]: v for k, v in values.items() if k.startswith(start)}


def node_parameters(scenario: Scenario) -> Dict[str, Dict[str, Any]]:
    """
    Return ``{node name: {parameter: value}}`` for the plant, reference, estimator and controller.

    Values are plain Python (lists, floats, ints, str, bool), ready for a params YAML.
    """
    reference = _fields(scenario.reference)
    # A delay-compensating controller plans from delay_samples on: that many rows more.
    reference['preview_length'] = horizon(scenario) + scenario.delay_samples
    estimator = {'estimator': scenario.estimator,
                 'target_model': target_model(scenario.plant.model),
                 'T': scenario.plant.T, 'delay_samples': scenario.delay_samples,
                 'plant_model': scenario.plant.model}
    fuzzy = _fields(scenario.fuzzy, skip=('kind',))
    if not fuzzy['input_scale']:
        fuzzy['input_scale'] = [1.0] * scenario.fuzzy.n_inputs
    estimator.update({'fuzzy.' + k: v for k, v in fuzzy.items()})
    rls = _fields(scenario.rls, skip=('input_scale',))
    estimator.update({'rls.' + k: v for k, v in rls.items()})
    controller = {'model': scenario.model, 'plant_model': scenario.plant.model,
                  'delay_samples': scenario.delay_samples}
    controller.update({'mpc.' + k: v for k, v in _fields(scenario.mpc).items()})
    if scenario.robot_mpc is not None:
        controller.update({'robot_mpc.' + k: v
                           for k, v in _fields(scenario.robot_mpc).items()})
    return {'plant': plant_parameters(scenario.plant, scenario.duration),
            'reference': reference, 'estimator': estimator, 'controller': controller}


def estimator_settings(values: Mapping[str, Any]):
    """Return (kind, FuzzySettings, EstimatorSettings) from estimator-node parameters."""
    kind = values.get('estimator', 't3')
    fuzzy = dict(prefixed(values, 'fuzzy'))
    fuzzy['kind'] = 't3' if kind == 'none' else kind
    return (kind, from_mapping(FuzzySettings, fuzzy, 'estimator parameters fuzzy'),
            from_mapping(EstimatorSettings, prefixed(values, 'rls'), 'estimator parameters rls'))


def reference_settings(values: Mapping[str, Any]) -> ReferenceSettings:
    """Build ReferenceSettings from reference-node parameter values."""
    names = {f.name for f in dataclasses.fields(ReferenceSettings)}
    return from_mapping(ReferenceSettings, {k: v for k, v in values.items() if k in names},
                        'reference parameters')


def paper_mpc_settings(values: Mapping[str, Any]) -> PaperMPCSettings:
    """Build PaperMPCSettings from controller-node parameter values (``mpc.*``)."""
    return from_mapping(PaperMPCSettings, prefixed(values, 'mpc'), 'controller parameters mpc')


def robot_mpc_settings(values: Mapping[str, Any]):
    """Build RobotMPCSettings from controller-node parameter values (``robot_mpc.*``)."""
    return from_mapping(RobotMPCSettings, prefixed(values, 'robot_mpc'),
                        'controller parameters robot_mpc')


def field_docs(cls) -> Dict[str, str]:
    """
    Return {field: description} from a settings dataclass's own documentation.

    Two styles are used in the core: ``:param name: text`` in the class docstring and a
    trailing ``#: text`` comment on the field line.  The node parameter descriptors are
    built from these, so the core's documentation is the one source of truth.
    """
    import inspect
    import re
    docs: Dict[str, str] = {}
    doc = inspect.getdoc(cls) or ''
    for match in re.finditer(r':param (\w+):(.*?)(?=\n\s*:param |\Z)', doc, re.S):
        docs[match.group(1)] = ' '.join(match.group(2).split())
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        source = ''
    for match in re.finditer(r'^\s+(\w+)\s*:[^=\n]*=.*?#:\s*(.+)$', source, re.M):
        docs.setdefault(match.group(1), match.group(2).strip())
    return docs


#: The allowed values of the core's string fields, so that their descriptors list them as
#: ``additional_constraints`` (``ros2 param describe``), not only in the description.
CHOICES = {
    (ReferenceSettings, 'kind'): REFERENCE_KINDS,
    (ReferenceSettings, 'form'): CHAOTIC_FORMS,
    (PaperMPCSettings, 'discretization'): ('exact', 'paper'),
    (RobotMPCSettings, 'reject_stop'): ('ramp', 'zero'),
    (EstimatorSettings, 'inputs'): INPUT_NAMES,
}


def settings_specs(cls, prefix: str = '', skip=(), read_only=(), defaults=None):
    """
    Return ParamSpecs for the fields of a settings dataclass (``prefix.field`` names).

    Defaults are the dataclass defaults (tuples become lists; an empty tuple needs an entry
    in ``defaults`` because a ROS parameter cannot be an empty array), descriptions come from
    :func:`field_docs`, and each scalar field's closed range (declared next to the field
    with :func:`t3mpc_ros.core.settings.bounded`) becomes the descriptor's
    ``FloatingPointRange`` / ``IntegerRange``: the core's declaration is the one source, so
    the advertised range and the accepted one cannot differ.  Values are validated by
    building the dataclass in the node's cross-check, so the core's own validation gives the
    rejection reason (and decides at a range end, where rclpy allows a relative 1e-6).
    """
    from t3mpc_ros.nodes.params import ParamSpec
    docs = field_docs(cls)
    defaults = dict(defaults or {})
    specs = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = defaults.get(f.name, f.default)
        if isinstance(default, tuple):
            default = list(default)
        if isinstance(default, list) and not default:
            raise ValueError('{}.{} needs a non-empty default for a ROS parameter'.format(
                cls.__name__, f.name))
        name = prefix + '.' + f.name if prefix else f.name
        specs.append(ParamSpec(name, default, docs.get(f.name, f.name),
                               range=field_range(cls, f.name), read_only=f.name in read_only,
                               choices=CHOICES.get((cls, f.name))))
    return specs
