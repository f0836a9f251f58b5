"""
Declarative node parameters: one schema per parameter, checked at start-up and at run time.

Modelled on PickNikRobotics/generate_parameter_library (one spec per parameter with its
description and validation; fail fast at start-up, reject with a reason at run time, apply a
change by swapping in a new immutable snapshot) and on ros2/demos' introspection example (a
pure check that returns a reason, registered before the parameters are declared).

Each :class:`ParamSpec` becomes one declared parameter whose ``ParameterDescriptor`` carries
the description (with the unit), ``FloatingPointRange`` (step 0.0, continuous) or
``IntegerRange`` (step 1), ``read_only`` for structural parameters, static typing, and the
choices / element range / validator text in ``additional_constraints``.  The descriptor is
the one source of truth: :func:`parameter_table_markdown` renders the README table from it.

Start-up: :func:`declare_parameters` validates every initial value (from ``--params-file``
YAML or ``parameter_overrides``) and the cross-check on the full set; an invalid one raises
:class:`ParameterError` naming the node, the parameter, the value and what is allowed
(:func:`t3mpc_ros.nodes.common.run_node` logs it and exits with code 2).

Run time (``ros2 param set`` or the ``set_parameters`` service): rclpy itself rejects a wrong
type (``dynamic_typing`` is False), a read-only parameter and a value outside the descriptor
range; the on-set callback then checks the rest (finiteness, choices, element ranges, the
validator) and the cross-check on the proposed set (the values accepted so far, staged ones
included, with the proposed change).  A rejection returns the reason and leaves everything
unchanged.  An accepted change is *staged*: :attr:`ParamStore.values` changes only when the
node calls :meth:`ParamStore.apply_pending` at the start of a control step.  Every rejection
names the parameter: ours as ``name = value ...``, rclpy's read-only and range ones too
(rclpy's wrong-type one does not: ``ros2 param set`` / ``load`` print the name beside it).

A pre-set callback gives back the doubles that ``ros2 param load`` / ``set`` turn into text
(``1e-05``, ``inf``; :mod:`t3mpc_ros.nodes.param_text`), so a ``ros2 param dump`` loads.
"""

import array
import dataclasses
import math
import re
import threading
from types import MappingProxyType
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from t3mpc_ros.nodes.param_text import numbers_from_text

#: A validator or cross-check returns the reason for rejecting, or None to accept.
Reason = Optional[str]

# rclpy treats values within this relative tolerance of a range end as on the end
# (Node.PARAM_REL_TOL in _apply_floating_point_range); the element ranges of double arrays,
# which rclpy does not check, use the same rule so that both agree.
_REL_TOL = Node.PARAM_REL_TOL

_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*(\.[A-Za-z][A-Za-z0-9_]*)*$')


class ParameterError(ValueError):
    """A parameter value given at start-up is invalid (or a spec is malformed)."""


@dataclasses.dataclass(frozen=True)
class _Kind:
    """One supported parameter type."""

    ros_type: int       # rcl_interfaces ParameterType constant
    name: str           # ROS name of the type, as `ros2 param describe` prints it
    text: str           # what a value must be, for error messages
    example: str        # how to write one in YAML


_BOOL = _Kind(ParameterType.PARAMETER_BOOL, 'bool', 'a boolean', 'true')
_INT = _Kind(ParameterType.PARAMETER_INTEGER, 'integer', 'an integer', '3')
_DOUBLE = _Kind(ParameterType.PARAMETER_DOUBLE, 'double',
                'a float written with a decimal point', '1.0, not 1')
_STRING = _Kind(ParameterType.PARAMETER_STRING, 'string', 'a string', "'text'")
_DOUBLE_ARRAY = _Kind(ParameterType.PARAMETER_DOUBLE_ARRAY, 'double[]',
                      'a non-empty list of floats written with decimal points',
                      '[1.0, 2.0], not [1, 2]')
_INT_ARRAY = _Kind(ParameterType.PARAMETER_INTEGER_ARRAY, 'integer[]',
                   'a non-empty list of integers', '[0, 1, 2]')
_STRING_ARRAY = _Kind(ParameterType.PARAMETER_STRING_ARRAY, 'string[]',
                      'a non-empty list of strings', "['a', 'b']")
_NUMERIC = (_INT, _DOUBLE, _DOUBLE_ARRAY, _INT_ARRAY)
_ARRAYS = (_DOUBLE_ARRAY, _INT_ARRAY, _STRING_ARRAY)
_TEXTUAL = (_STRING, _STRING_ARRAY)


def _kind_of(name: str, value: Any) -> _Kind:
    """Return the kind of a default value, or raise ParameterError for an unsupported one."""
    if isinstance(value, bool):
        return _BOOL
    if isinstance(value, int):
        return _INT
    if isinstance(value, float):
        return _DOUBLE
    if isinstance(value, str):
        return _STRING
    if isinstance(value, (list, tuple)):
        # rclpy types a parameter from its default; an empty list would be typed as a byte
        # array, and a mixed int/float list is rejected, so both are errors here.
        if value and all(isinstance(v, float) for v in value):
            return _DOUBLE_ARRAY
        if value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return _INT_ARRAY
        if value and all(isinstance(v, str) for v in value):
            return _STRING_ARRAY
    raise ParameterError(
        'ParamSpec {!r}: default {!r} is not supported: must be a bool, int, float, str, or '
        'a non-empty list of floats (written 1.0, not 1), of ints or of strings'.format(
            name, value))


def _freeze(value: Any) -> Any:
    """Return an immutable, plain-Python copy of a parameter value (arrays become tuples)."""
    if isinstance(value, (list, tuple, array.array)):
        return tuple(value)
    return value


def _format(value: Any) -> str:
    """Format a value as it would be written in YAML (tuples as lists)."""
    if isinstance(value, tuple):
        return '[' + ', '.join(_format(v) for v in value) + ']'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return repr(value)


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """
    The schema of one node parameter.

    :param name: parameter name; dots make groups (``mpc.ny``).
    :param default: default value; its type fixes the parameter type: bool, int, float, str,
        or a non-empty list of floats, ints or strings (stored as a tuple).  Floats may be
        infinite (e.g. "no bound") unless a range is given; NaN is never accepted.
    :param description: what the parameter means (the descriptor's description).
    :param range: inclusive (low, high) for an int, a float, or every element of a number
        list.  Int parameters need int bounds; float bounds are converted to float and may
        be infinite (then that end, e.g. ``.inf`` for "no bound", is an allowed value).
    :param choices: the allowed values of a string (or of every element of a string list).
    :param read_only: structural parameter (horizon length, serial port): set at start-up
        only; rclpy rejects later changes.
    :param validator: ``value -> reason or None`` for any other rule, given the frozen value
        (tuples for lists) after the type, range and choices checks passed.
    :param constraint: human-readable text of what ``validator`` enforces (shown in the
        descriptor's additional_constraints and the README table).
    :param unit: unit of the value, appended to the description as ``[unit]``.
    :raises ParameterError: when the spec itself is malformed or its default is invalid.
    """

    name: str
    default: Any
    description: str
    range: Optional[Tuple[float, float]] = None  # noqa: A003 (the schema's word for it)
    choices: Optional[Tuple[str, ...]] = None
    read_only: bool = False
    validator: Optional[Callable[[Any], Reason]] = dataclasses.field(default=None,
                                                                     compare=False)
    constraint: str = ''
    unit: str = ''

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ParameterError('ParamSpec {!r}: the name must be letters, digits and '
                                 'underscores, dot-separated, starting with a letter'.format(
                                     self.name))
        kind = _kind_of(self.name, self.default)
        object.__setattr__(self, 'default', _freeze(self.default))
        if not isinstance(self.description, str) or not self.description.strip():
            raise ParameterError('ParamSpec {!r}: needs a non-empty description'.format(
                self.name))
        if self.range is not None:
            object.__setattr__(self, 'range', self._checked_range(kind))
        if self.choices is not None:
            choices = tuple(self.choices)
            if kind not in _TEXTUAL or not choices or \
                    not all(isinstance(c, str) for c in choices) or \
                    len(set(choices)) != len(choices):
                raise ParameterError('ParamSpec {!r}: choices {!r} must be distinct strings '
                                     'of a string parameter'.format(self.name, self.choices))
            object.__setattr__(self, 'choices', choices)
        if self.validator is not None and not callable(self.validator):
            raise ParameterError('ParamSpec {!r}: validator {!r} is not callable'.format(
                self.name, self.validator))
        reason = self.check(self.default)
        if reason is not None:
            raise ParameterError('ParamSpec {!r}: the default is invalid: {}'.format(
                self.name, reason))

    def _checked_range(self, kind: _Kind) -> Tuple[Any, Any]:
        if kind not in _NUMERIC:
            raise ParameterError('ParamSpec {!r}: a range needs a number parameter'.format(
                self.name))
        bounds = tuple(self.range)
        numbers = len(bounds) == 2 and all(
            isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds)
        integral = kind in (_INT, _INT_ARRAY)
        if integral and numbers and all(isinstance(b, int) for b in bounds):
            low, high = bounds
        elif not integral and numbers and not any(math.isnan(b) for b in bounds):
            # An infinite end is allowed where .inf is itself a meaningful value ("no
            # bound"): rclpy accepts inf there, since math.isclose(inf, inf) is True.
            low, high = float(bounds[0]), float(bounds[1])
        else:
            raise ParameterError('ParamSpec {!r}: range {!r} must be (low, high) with '
                                 '{} bounds'.format(self.name, self.range,
                                                    'int' if integral else 'number (not NaN)'))
        if not low < high:
            raise ParameterError('ParamSpec {!r}: range {!r} needs low < high'.format(
                self.name, self.range))
        return low, high

    @property
    def kind(self) -> _Kind:
        """Return the parameter kind fixed by the default."""
        return _kind_of(self.name, self.default)

    @property
    def ros_type(self) -> int:
        """Return the rcl_interfaces ParameterType constant of this parameter."""
        return self.kind.ros_type

    @property
    def type_name(self) -> str:
        """Return the ROS type name (bool, integer, double, string, double[], string[])."""
        return self.kind.name

    def allowed(self) -> str:
        """Return a human-readable description of the allowed values."""
        parts = [self.kind.text]
        if self.range is not None:
            prefix = 'each element ' if self.kind in _ARRAYS else ''
            low, high = self.range
            parts.append('{}in [{}, {}]'.format(prefix, _format(low), _format(high)))
        if self.choices is not None:
            prefix = 'each ' if self.kind is _STRING_ARRAY else ''
            parts.append('{}one of {}'.format(prefix, ', '.join(repr(c) for c in self.choices)))
        if self.constraint:
            parts.append(self.constraint)
        return ', '.join(parts)

    def full_description(self) -> str:
        """Return the description with the unit appended (the descriptor's description)."""
        return '{} [{}]'.format(self.description, self.unit) if self.unit else self.description

    def descriptor(self) -> ParameterDescriptor:
        """Return a new ParameterDescriptor for this parameter (rclpy mutates the one given)."""
        kind = self.kind
        descriptor = ParameterDescriptor(
            name=self.name, type=kind.ros_type, description=self.full_description(),
            read_only=self.read_only, dynamic_typing=False)
        constraints = []
        if self.range is not None:
            low, high = self.range
            if kind is _INT:
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
            elif kind is _DOUBLE:
                descriptor.floating_point_range = [
                    FloatingPointRange(from_value=low, to_value=high, step=0.0)]
            else:
                # rcl_interfaces ranges apply to scalars only; the element range is text.
                constraints.append('each element in [{}, {}]'.format(_format(low),
                                                                     _format(high)))
        if self.choices is not None:
            constraints.append('{}one of: {}'.format(
                'each ' if kind is _STRING_ARRAY else '',
                ', '.join(repr(c) for c in self.choices)))
        if self.constraint:
            constraints.append(self.constraint)
        descriptor.additional_constraints = '; '.join(constraints)
        return descriptor

    def check(self, value: Any) -> Reason:
        """
        Return why ``value`` is not allowed for this parameter, or None if it is.

        :param value: a candidate value (rclpy arrays and lists are accepted for lists).
        :returns: ``'<name> = <value> is invalid: must be ...'`` or None.
        """
        reason = self._reason(value)
        if reason is None:
            return None
        return '{} = {} is invalid: {}'.format(self.name, _format(_freeze(value)), reason)

    def _reason(self, value: Any) -> Reason:
        kind = self.kind
        if not _has_kind(kind, value):
            return 'must be {} (e.g. {})'.format(kind.text, kind.example)
        value = _freeze(value)
        elements = value if isinstance(value, tuple) else (value,)
        if kind in (_DOUBLE, _DOUBLE_ARRAY) and any(math.isnan(v) for v in elements):
            return 'must not be NaN'
        if self.range is not None:
            low, high = self.range
            if not all(_within(v, low, high) for v in elements):
                return 'must be {}in [{}, {}]'.format(
                    'with each element ' if kind in _ARRAYS else '',
                    _format(low), _format(high))
        if self.choices is not None and not all(v in self.choices for v in elements):
            return 'must be {}one of {}'.format('each ' if kind is _STRING_ARRAY else '',
                                                ', '.join(repr(c) for c in self.choices))
        if self.validator is not None:
            return self.validator(value)
        return None


def _has_kind(kind: _Kind, value: Any) -> bool:
    """Return whether value has exactly the type of kind (no int for float, no bool for int)."""
    if kind is _BOOL:
        return isinstance(value, bool)
    if kind is _INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is _DOUBLE:
        return isinstance(value, float)
    if kind is _STRING:
        return isinstance(value, str)
    if not isinstance(value, (list, tuple, array.array)) or len(value) == 0:
        return False
    if kind is _INT_ARRAY:
        return all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    element = float if kind is _DOUBLE_ARRAY else str
    return all(isinstance(v, element) for v in value)


def _within(value: float, low: float, high: float) -> bool:
    """Return whether low <= value <= high, the ends with rclpy's tolerance."""
    if isinstance(value, int) or math.isinf(value):
        return low <= value <= high
    return (low <= value <= high or math.isclose(value, low, rel_tol=_REL_TOL)
            or math.isclose(value, high, rel_tol=_REL_TOL))


class ParamStore:
    """
    A node's parameter values: the snapshot in force plus accepted, staged changes.

    Built by :func:`declare_parameters`.  Thread-safe: the parameter services may run on
    another executor thread than the control step.

    :ivar specs: read-only mapping name -> :class:`ParamSpec`.
    :ivar rejected: number of run-time changes rejected so far (for diagnostics).
    """

    def __init__(self, node: Node, specs: Sequence[ParamSpec],
                 cross_check: Optional[Callable[[Dict[str, Any]], Reason]] = None):
        names = [s.name for s in specs]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ParameterError('duplicate ParamSpec name(s): {}'.format(', '.join(duplicates)))
        self.specs: Mapping[str, ParamSpec] = MappingProxyType({s.name: s for s in specs})
        self.rejected = 0
        self._node_name = node.get_fully_qualified_name()
        # use_sim_time is fixed once the node runs: switched live, a real-time node's clock
        # (and its diagnostics stamps) would jump to 0 and its timers stop.
        self._sim_time = bool(node.get_parameter('use_sim_time').value) \
            if node.has_parameter('use_sim_time') else None
        self._cross_check = cross_check
        self._lock = threading.Lock()
        self._declaring = True
        self._startup_reason: Reason = None
        self._accepted: Dict[str, Any] = {}     # values rclpy holds (in force + staged)
        self._pending: Set[str] = set()
        self._values: Mapping[str, Any] = MappingProxyType({})

    @property
    def values(self) -> Mapping[str, Any]:
        """Return the read-only snapshot in force (it changes only in apply_pending)."""
        return self._values

    def __getitem__(self, name: str) -> Any:
        """Return the value in force of one parameter."""
        return self._values[name]

    @property
    def pending(self) -> Set[str]:
        """Return the names of accepted changes not yet applied."""
        with self._lock:
            return set(self._pending)

    def apply_pending(self) -> Set[str]:
        """
        Swap in the staged changes; call at the start of a control step.

        :returns: names whose value in force changed (empty if nothing was staged or a
            parameter was set back to the value in force).
        """
        with self._lock:
            if not self._pending:
                return set()
            old = self._values
            self._values = MappingProxyType(dict(self._accepted))
            self._pending.clear()
        return {name for name, value in self._values.items() if old[name] != value}

    # The callbacks below are registered on the node before any parameter is declared.

    def _from_text(self, parameters: List[Parameter]) -> List[Parameter]:
        """Pre-set: give back the doubles that rclpy's re-parsing turned into text."""
        out = []
        for parameter in parameters:
            spec = self.specs.get(parameter.name)
            numbers = None if spec is None or parameter.type_ not in (
                Parameter.Type.STRING, Parameter.Type.STRING_ARRAY) else \
                numbers_from_text(spec.type_name, parameter.value)
            if numbers is None:
                out.append(parameter)
                continue
            kind = Parameter.Type.DOUBLE if spec.kind is _DOUBLE else \
                Parameter.Type.DOUBLE_ARRAY
            out.append(Parameter(parameter.name, kind, _declared_value(numbers)))
        return out

    def _on_set(self, parameters: List[Parameter]) -> SetParametersResult:
        """Check proposed values (rclpy already checked type, read_only and ranges)."""
        for parameter in parameters:
            if parameter.name == 'use_sim_time' and self._sim_time is not None and \
                    parameter.value is not None and bool(parameter.value) != self._sim_time:
                return self._reject('use_sim_time: fixed at start-up (it is {}); restart the '
                                    'node to change it'.format(str(self._sim_time).lower()))
        ours = [p for p in parameters if p.name in self.specs]
        if not ours:
            # Not ours (use_sim_time, or parameters the node declares itself): leave them to
            # their owners, as rclpy asks of on-set callbacks.
            return SetParametersResult(successful=True)
        for parameter in ours:
            reason = self.specs[parameter.name].check(parameter.value)
            if reason is not None:
                return self._reject(reason)
        if self._declaring:
            # Declared one by one; the cross-check runs once all are declared.
            return SetParametersResult(successful=True)
        if self._cross_check is not None:
            with self._lock:
                proposed = dict(self._accepted)
            proposed.update((p.name, _freeze(p.value)) for p in ours)
            reason = self._cross_check(proposed)
            if reason is not None:
                # Name what was set, with its value, first: the rule may be phrased after
                # its other side (mpc.u_max = [-1.0, ...] breaks 'u_min <= 0 <= u_max').
                return self._reject('{} rejected: {}'.format(', '.join(
                    '{} = {}'.format(p.name, _format(_freeze(p.value))) for p in ours), reason))
        return SetParametersResult(successful=True)

    def _on_accepted(self, parameters: List[Parameter]) -> None:
        """Stage values that rclpy has accepted and stored."""
        with self._lock:
            for parameter in parameters:
                if parameter.name in self.specs:
                    self._accepted[parameter.name] = _freeze(parameter.value)
                    if not self._declaring:
                        self._pending.add(parameter.name)

    def _reject(self, reason: str) -> SetParametersResult:
        if self._declaring:
            self._startup_reason = reason
        else:
            self.rejected += 1
        return SetParametersResult(successful=False, reason=reason)

    def _declare(self, node: Node) -> None:
        """Declare every spec, validate the start-up values, take the first snapshot."""
        for spec in self.specs.values():
            self._startup_reason = None
            try:
                node.declare_parameter(spec.name, _declared_value(spec.default),
                                       spec.descriptor())
            except InvalidParameterTypeException as err:
                raise ParameterError(
                    "node '{}': parameter '{}' has the wrong type at start-up (parameter file "
                    'or overrides): {}; allowed: {} (e.g. {})'.format(
                        self._node_name, spec.name, err, spec.allowed(),
                        spec.kind.example)) from None
            except InvalidParameterValueException as err:
                # Our own reason names parameter and value; rclpy's range rejection is
                # quoted as it is (it names both too).
                detail = self._startup_reason or str(err)
                raise ParameterError(
                    "node '{}': parameter '{}' has an invalid start-up value: {}; allowed: "
                    '{}'.format(self._node_name, spec.name, detail, spec.allowed())) from None
        with self._lock:
            values = dict(self._accepted)
        if self._cross_check is not None:
            reason = self._cross_check(dict(values))
            if reason is not None:
                raise ParameterError(
                    "node '{}': the start-up parameters are inconsistent: {}; given: {}".format(
                        self._node_name, reason, ', '.join(
                            '{}={}'.format(k, _format(v)) for k, v in sorted(values.items()))))
        with self._lock:
            self._values = MappingProxyType(values)
            self._declaring = False


def _declared_value(value: Any) -> Any:
    """Return the value to hand to rclpy (lists, not tuples, for arrays)."""
    return list(value) if isinstance(value, tuple) else value


def declare_parameters(node: Node, specs: Iterable[ParamSpec],
                       cross_check: Optional[Callable[[Dict[str, Any]], Reason]] = None
                       ) -> ParamStore:
    """
    Declare every spec on ``node`` and validate the start-up values.

    The checks are registered before the first declaration, so that start-up values go
    through the same checks as run-time changes.

    :param node: the rclpy node (constructed with its ``cli_args`` / ``parameter_overrides``).
    :param specs: the node's parameter specs (names must be distinct).
    :param cross_check: ``proposed -> reason or None`` over a dict of *all* the specs' values
        (e.g. ``u_min < u_max``); at run time ``proposed`` holds the values accepted so far
        (staged ones included) updated with the change being set.
    :returns: the node's :class:`ParamStore`, whose snapshot holds the start-up values.
    :raises ParameterError: if a start-up value is invalid or the cross-check rejects the
        start-up set; the message names the node, the parameter, the value and what is
        allowed.
    """
    store = ParamStore(node, list(specs), cross_check)
    # rclpy hands every pre-set callback the original list and joins their results, so a
    # node registers this one only (no node here registers another).
    node.add_pre_set_parameters_callback(store._from_text)
    node.add_on_set_parameters_callback(store._on_set)
    node.add_post_set_parameters_callback(store._on_accepted)
    store._declare(node)
    return store


def reason_from(check: Callable[[Any], Any]) -> Callable[[Any], Reason]:
    """
    Turn a function that raises ValueError on a bad value into a validator / cross-check.

    The core validates its settings by raising (SettingsError is a ValueError); a ParamSpec
    validator or a node's cross-check returns the reason instead.  ``reason_from(f)(value)``
    is ``str(error)`` if ``f(value)`` raised a ValueError, else None.
    """
    def validator(value: Any) -> Reason:
        try:
            check(value)
        except ValueError as err:
            return str(err)
        return None
    return validator


def _table_cell(text: str) -> str:
    return text.replace('|', '\\|').replace('\n', ' ')


def parameter_table_markdown(specs: Iterable[ParamSpec]) -> str:
    """
    Return the Markdown parameter table of a node, rendered from the descriptors.

    Columns: parameter, type, default, allowed (range, choices, other constraints),
    read-only, description (with unit).  The README's tables are generated from this, or
    checked against it, so the descriptors stay the one source of truth.

    :param specs: the node's specs, in the order to list them.
    :returns: the table, one row per spec, without a trailing newline.
    """
    rows = ['| parameter | type | default | allowed | read-only | description |',
            '|---|---|---|---|---|---|']
    for spec in specs:
        descriptor = spec.descriptor()
        allowed = []
        if descriptor.floating_point_range:
            span = descriptor.floating_point_range[0]
            allowed.append('[{}, {}]'.format(_format(span.from_value), _format(span.to_value)))
        if descriptor.integer_range:
            span = descriptor.integer_range[0]
            allowed.append('[{}, {}]'.format(span.from_value, span.to_value))
        if descriptor.additional_constraints:
            allowed.append(descriptor.additional_constraints)
        rows.append('| `{}` | {} | `{}` | {} | {} | {} |'.format(
            spec.name, spec.type_name, _table_cell(_format(spec.default)),
            _table_cell('; '.join(allowed)), 'yes' if descriptor.read_only else 'no',
            _table_cell(descriptor.description)))
    return '\n'.join(rows)
