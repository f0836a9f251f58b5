"""
Helpers shared by the frozen settings dataclasses of the core.

Every core object is built from a frozen dataclass validated once in ``__post_init__``; a bad
value raises :class:`SettingsError` (a ``ValueError``) whose message names the dataclass, the
field, the offending value and what is allowed.  :func:`from_mapping` builds such a dataclass
from a YAML mapping and rejects unknown keys, so that a typo in a scenario file is an error
rather than a silently ignored setting.

Scalar numeric fields declare their allowed closed range next to the field with
:func:`bounded`; :func:`require_ranges` (called first in each ``__post_init__``) enforces it
and :func:`field_range` reads it back.  The node parameter descriptors take their
``FloatingPointRange`` / ``IntegerRange`` from the same declaration, so the range a node
advertises and the range the core accepts cannot drift apart.  Cross-field rules (``nu <=
ny``, ``p0 <= p_max``) stay hand-written in each ``__post_init__``.
"""

import dataclasses
import math
import numbers
from typing import Any, Mapping, Optional, Tuple, Type, TypeVar

T = TypeVar('T')

#: Cap on every MPC weight (docs/errors.md): larger ones only make the QP ill-conditioned (a
#: q_weight of 1e300 made every step fall back).
MAX_WEIGHT = 1.0e6


class SettingsError(ValueError):
    """A settings field has a value outside what is allowed."""


def fail(obj: Any, field: str, value: Any, allowed: str) -> None:
    """
    Raise a :class:`SettingsError` naming the field, the value and what is allowed.

    :param obj: the settings instance (its class name prefixes the field).
    :param field: field name.
    :param value: the rejected value.
    :param allowed: human-readable description of the allowed values.
    """
    raise SettingsError('{}.{} = {!r} is invalid: must be {}'.format(
        type(obj).__name__, field, value, allowed))


def require_finite(obj: Any, field: str, value: float) -> None:
    """Fail unless value is a finite real number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        fail(obj, field, value, 'a finite number')


def require_magnitude(obj: Any, field: str, value: Any, cap: float) -> None:
    """
    Fail unless value (a number or a sequence of numbers) is finite with |value| <= cap.

    The caps keep a run inside the floating-point range: a state, coefficient or amplitude
    beyond them only overflows (docs/errors.md lists them).
    """
    items = value if isinstance(value, (tuple, list)) else (value,)
    for item in items:
        if isinstance(item, bool) or not isinstance(item, numbers.Real) or \
                not abs(item) <= cap:        # False for NaN
            fail(obj, field, value, 'finite with |value| <= {:g}{}'.format(
                cap, ' for each element' if items is value else ''))


def require_positive(obj: Any, field: str, value: float) -> None:
    """Fail unless value is finite and > 0."""
    require_finite(obj, field, value)
    if value <= 0.0:
        fail(obj, field, value, '> 0')


def require_range(obj: Any, field: str, value: float, low: float, high: float,
                  low_open: bool = False, high_open: bool = False) -> None:
    """Fail unless low <= value <= high (with optional open ends)."""
    require_finite(obj, field, value)
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if too_low or too_high:
        fail(obj, field, value, 'in {}{}, {}{}'.format(
            '(' if low_open else '[', low, high, ')' if high_open else ']'))


#: Key of a dataclass field's metadata holding its closed range (low, high).
RANGE = 'range'


def bounded(default: Any, low: Any, high: Any) -> Any:
    """
    Return a dataclass field with ``default`` whose allowed values are the closed [low, high].

    The range is closed because ROS parameter ranges are (``FloatingPointRange`` and
    ``IntegerRange`` include both ends).  An int default makes an integer field (ints only,
    int bounds); a float default a real field (bounds stored as floats; ints such as 1 from a
    YAML file are accepted as values).  ``high`` may be ``math.inf`` for a field whose "no
    bound" value is ``.inf``; rclpy accepts inf at an infinite end (``math.isclose(inf, inf)``).

    :param default: the field's default, inside [low, high].
    :param low: smallest allowed value.
    :param high: largest allowed value, >= low.
    :raises TypeError: if the declaration itself is inconsistent (a programming error).
    """
    integral = isinstance(default, int) and not isinstance(default, bool)
    if integral:
        if not all(isinstance(b, int) and not isinstance(b, bool) for b in (low, high)):
            raise TypeError('bounded({!r}, {!r}, {!r}): an integer field needs integer '
                            'bounds'.format(default, low, high))
    elif isinstance(default, float):
        low, high = float(low), float(high)
        if math.isnan(low) or math.isnan(high):
            raise TypeError('bounded({!r}): NaN bound'.format(default))
    else:
        raise TypeError('bounded({!r}): the default must be an int or a float'.format(default))
    if not low <= default <= high:
        raise TypeError('bounded({!r}, {!r}, {!r}): the default is outside the range'.format(
            default, low, high))
    return dataclasses.field(default=default, metadata={RANGE: (low, high)})


def field_range(cls: Any, name: str) -> Optional[Tuple[Any, Any]]:
    """
    Return the closed range (low, high) declared with :func:`bounded`, or None.

    :param cls: a settings dataclass (or an instance of one).
    :param name: field name.
    :raises KeyError: if cls has no field of that name.
    """
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get(RANGE)
    raise KeyError('{} has no field {!r}'.format(getattr(cls, '__name__', cls), name))


def require_ranges(obj: Any) -> None:
    """
    Fail unless every field declared with :func:`bounded` has a value in its closed range.

    Integer fields take integers only (not bools, not 2.0); real fields take ints and floats
    (not bools, not NaN).  The ends are exact: rclpy accepts a double within a relative 1e-6
    of an end (``Node.PARAM_REL_TOL``), and the nodes validate every change by building the
    settings, so such a value is rejected here and a node accepts exactly [low, high].

    :param obj: a settings dataclass instance.
    """
    for f in dataclasses.fields(obj):
        span = f.metadata.get(RANGE)
        if span is None:
            continue
        low, high = span
        value = getattr(obj, f.name)
        if isinstance(low, int):
            ok = (not isinstance(value, bool) and isinstance(value, numbers.Integral)
                  and low <= value <= high)
            kind = 'an integer'
        else:
            ok = (not isinstance(value, bool) and isinstance(value, numbers.Real)
                  and low <= value <= high)       # False for NaN
            kind = 'a number'
        if not ok:
            fail(obj, f.name, value, '{} in [{}, {}]'.format(kind, low, high))


def require_choice(obj: Any, field: str, value: Any, choices) -> None:
    """Fail unless value is one of choices."""
    if value not in choices:
        fail(obj, field, value, 'one of {}'.format(', '.join(repr(c) for c in choices)))


def _freeze(value: Any) -> Any:
    """Turn YAML lists into tuples (recursively) so that frozen dataclasses stay hashable."""
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def from_mapping(cls: Type[T], data: Mapping[str, Any], where: str = '') -> T:
    """
    Build the settings dataclass ``cls`` from a mapping, rejecting unknown keys.

    :param cls: a dataclass type.
    :param data: mapping of field name to value (e.g. a YAML section); None means defaults.
    :param where: where the mapping came from, for error messages (e.g. 'scenario.mpc').
    :returns: a validated instance of ``cls``.
    :raises SettingsError: on an unknown key or an invalid value.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise SettingsError('{}: expected a mapping of {} fields, got {!r}'.format(
            where or cls.__name__, cls.__name__, data))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in set(data) - names)
    if unknown:
        raise SettingsError('{}: unknown key(s) {} for {}; allowed: {}'.format(
            where or cls.__name__, ', '.join(unknown), cls.__name__, ', '.join(sorted(names))))
    try:
        return cls(**{k: _freeze(v) for k, v in data.items()})
    except SettingsError as err:
        if where:       # say where the bad value came from (file and section)
            raise SettingsError('{}: {}'.format(where, err)) from None
        raise
    except (TypeError, ValueError, OverflowError) as err:
        # A value of a type no validator expected (a mapping for a number, a huge int): the
        # input is at fault, so it is reported like any other bad value.
        raise SettingsError('{}: invalid value for {}: {}'.format(
            where or cls.__name__, cls.__name__, ' '.join(str(err).split()))) from None
