"""
Parameter values that the ros2 CLI turned into text, given back as the doubles they were.

``ros2 param load`` (rclpy's ``parameter_dict_from_yaml_file``) and ``ros2 param set``
(``get_parameter_value``) re-parse every value from its Python ``str()`` with PyYAML (YAML
1.1), whose floats need a decimal point: ``str(1e-05)`` is ``'1e-05'`` and ``str(inf)`` is
``'inf'``, both strings to it, however the file wrote them (``1.0e-05``, ``.inf``).  A
double parameter of 1e-05, or a bound of ``.inf``, dumped by ``ros2 param dump``, would then
come back as a string and be refused for its type.  The nodes' pre-set callback
(:mod:`t3mpc_ros.nodes.params`) hands such a value to :func:`numbers_from_text` before rclpy
checks the type.  ROS-free.
"""

import array
from typing import Any, Optional


def _float_text(text: str) -> Optional[float]:
    """Return the float a text stands for (``1e-05``, ``inf``, ``-inf``), or None."""
    text = text.strip()
    try:
        int(text)
    except ValueError:
        pass
    else:
        return None         # an integer is not a double here either (floats are written 1.0)
    try:
        return float(text)
    except ValueError:
        return None


def numbers_from_text(kind_name: str, value: Any) -> Optional[Any]:
    """
    Return the double (list) that rclpy's re-parsing turned into text, or None.

    rclpy's ``get_parameter_value(str(value))`` (``ros2 param load`` / ``set``) reads a
    double whose ``str()`` has no decimal point (``1e-05``, ``inf``) as a string; a list
    with such an element becomes a string list (``['inf', 'inf', 'inf']``) when every
    element did, else the text of the whole list (``'[-inf, 1.0]'``).

    :param kind_name: the parameter's ROS type name (``double`` or ``double[]``; any other
        gives None).
    :param value: the value as rclpy received it.
    :returns: the float, or the tuple of floats, that ``value`` was written from; None
        when it is not such a text (it then goes to rclpy's type check unchanged).
    """
    if kind_name == 'double' and isinstance(value, str):
        return _float_text(value)
    if kind_name != 'double[]':
        return None
    if isinstance(value, str):
        text = value.strip()
        if not (text.startswith('[') and text.endswith(']')):
            return None
        value = text[1:-1].split(',')
    if not isinstance(value, (list, tuple, array.array)) or len(value) == 0:
        return None
    numbers = []
    for element in value:
        number = element if isinstance(element, float) else \
            _float_text(element) if isinstance(element, str) else None
        if number is None:
            return None
        numbers.append(number)
    return tuple(numbers)
