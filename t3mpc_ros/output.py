"""Results as files: JSON that holds no NaN or infinity (they become null), table cells."""

import math
from typing import Any


def json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def cell(value: Any, digits: int = 4, exponent_below: float = 0.0) -> str:
    """
    Format one value of a Markdown table (report, benchmarks, compare).

    :param value: None and NaN give ``n/a`` (JSON null is a figure that could not be
        computed), an infinity ``inf`` / ``-inf``, a list or tuple ``(a, b, ...)`` of its
        elements' cells, anything but a float ``str(value)``.
    :param digits: decimals of a float.
    :param exponent_below: a nonzero float smaller than this in magnitude is written with
        two significant digits (``1.2e-05``) instead (0: never).
    """
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    if isinstance(value, (list, tuple)):
        return '(' + ', '.join(cell(v, digits, exponent_below) for v in value) + ')'
    if not isinstance(value, float):
        return str(value)
    if math.isinf(value):
        return 'inf' if value > 0 else '-inf'
    if value != 0.0 and abs(value) < exponent_below:
        return '{:.1e}'.format(value)
    return '{:.{}f}'.format(value, digits)
