"""Reading a node's /diagnostics status back (no rclpy: ``report`` uses it on bags)."""

from typing import Any, Dict, Mapping

#: Key of the status a node publishes as it shuts down, with its final counters
#: (``'True'`` there, ``'False'`` in the periodic ones).
FINAL_KEY = 'final'


#: Prefix of the per-topic publish counts in a status: ``published:/robot1/state``.
PUBLISHED_PREFIX = 'published:'


def status_values(status: Any) -> Dict[str, Any]:
    """
    Return the key/values of a DiagnosticStatus with the values parsed back.

    The inverse of :func:`_value_text` as far as it goes: integers, floats and
    ``'True'`` / ``'False'`` become int, float and bool; other text stays text.  Works on
    rclpy's and rosbags' messages alike (both have ``values`` of ``key`` / ``value``).

    :param status: a diagnostic_msgs/DiagnosticStatus.
    """
    values: Dict[str, Any] = {}
    for pair in status.values:
        text = pair.value
        value: Any = {'True': True, 'False': False}.get(text, text)
        for kind in (int, float):
            if value is text:
                try:
                    value = kind(text)
                except ValueError:
                    pass
        values[pair.key] = value
    return values


def published_counts(values: Mapping[str, str]) -> Dict[str, int]:
    """
    Return topic -> count from the key/values of a status (the inverse of ``values()``).

    :param values: a status's values as a mapping key -> text (KeyValue pairs).
    """
    return {key[len(PUBLISHED_PREFIX):]: int(value) for key, value in values.items()
            if key.startswith(PUBLISHED_PREFIX)}
