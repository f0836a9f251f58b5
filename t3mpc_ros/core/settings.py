"""
Helpers shared by the frozen settings dataclasses of the core.

Every core object is built from a frozen dataclass validated once in ``__post_init__``; a bad
value raises :class:`SettingsError` (a ``ValueError``) whose message names the dataclass, the
field, the offending value and what is allowed.  :func:`from_mapping` builds such a dataclass
from a YAML mapping and rejects unknown keys, so that a typo in a scenario file is an error
rather than a silently ignored setting.
"""

import dataclasses
import math
from typing import Any, Mapping, Type, TypeVar

T = TypeVar('T')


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
    unknown = sorted(set(data) - names)
    if unknown:
        raise SettingsError('{}: unknown key(s) {} for {}; allowed: {}'.format(
            where or cls.__name__, ', '.join(unknown), cls.__name__, ', '.join(sorted(names))))
    try:
        return cls(**{k: _freeze(v) for k, v in data.items()})
    except SettingsError as err:
        if where:       # say where the bad value came from (file and section)
            raise SettingsError('{}: {}'.format(where, err)) from None
        raise
