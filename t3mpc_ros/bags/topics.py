"""What a run records: the package's topics per robot and globally, and the topic filter."""

import re
from typing import Callable, Dict, List, Optional, Sequence, Tuple

#: The t3mpc_ros topics of one robot (relative names) and their types (docs/graph.md).
ROBOT_TOPICS: Dict[str, str] = {
    'state': 'geometry_msgs/msg/Vector3Stamped',
    'odom': 'nav_msgs/msg/Odometry',
    'reference': 'geometry_msgs/msg/Vector3Stamped',
    'reference_preview': 'std_msgs/msg/Float64MultiArray',
    'estimate': 'std_msgs/msg/Float64MultiArray',
    'control': 'geometry_msgs/msg/Vector3Stamped',
    'cmd_vel': 'geometry_msgs/msg/TwistStamped',
    'truth': 'std_msgs/msg/Float64MultiArray',
}


#: The global topics the graph uses.
GLOBAL_TOPICS: Dict[str, str] = {
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
}


DEFAULT_TOPICS = list(ROBOT_TOPICS) + list(GLOBAL_TOPICS)


#: Bag-only topic holding the scenario YAML (std_msgs/String), written by the recorder.
SCENARIO_TOPIC = '/t3mpc_ros/scenario'


SCENARIO_TYPE = 'std_msgs/msg/String'


SCENARIO_KEY = 't3mpc_ros.scenario'


class TopicFilter:
    """
    Decide which topics are recorded.

    :param topics: names to record; without a leading ``/`` a name matches that last
        component in any namespace, with it the absolute name only.
    :param regex: if not empty, used instead of ``topics``: a topic is recorded when the
        regex matches its whole name (``re.fullmatch``).
    """

    def __init__(self, topics: Sequence[str], regex: str = ''):
        self.absolute = {t for t in topics if t.startswith('/')}
        self.relative = {t for t in topics if not t.startswith('/')}
        self.regex = re.compile(regex) if regex else None

    def __call__(self, name: str) -> bool:
        """Return whether topic ``name`` (fully qualified) is recorded."""
        if self.regex is not None:
            return self.regex.fullmatch(name) is not None
        if name in self.absolute:
            return True
        return any(name == '/' + rel or name.endswith('/' + rel) for rel in self.relative)


def robot_topic(ns: str, name: str) -> str:
    ns = '' if ns in ('', '/') else ns.rstrip('/')
    return '{}/{}'.format(ns, name)


def state_namespace(topic: str) -> Optional[str]:
    """Return the namespace of a robot's ``state`` topic (``'/'`` for ``/state``), else None."""
    if topic == '/state':
        return '/'
    if topic.endswith('/state'):
        return topic[:-len('/state')]
    return None


def expected_topics(namespaces: Sequence[str],
                    selected: Optional[Callable[[str], bool]] = None) -> List[Tuple[str, str]]:
    """
    Return the (topic, type) pairs subscribed at start-up for these robot namespaces.

    The global topics come first and every ``state`` topic last (see the module docstring).

    :param namespaces: robot namespaces, ``'/'`` or ``''`` for the root namespace.
    :param selected: topic filter (default: all of them).
    """
    pairs = list(GLOBAL_TOPICS.items())
    for ns in namespaces:
        pairs += [(robot_topic(ns, name), kind) for name, kind in ROBOT_TOPICS.items()
                  if name != 'state']
    pairs += [(robot_topic(ns, 'state'), ROBOT_TOPICS['state']) for ns in namespaces]
    seen, out = set(), []
    for pair in pairs:
        if pair not in seen and (selected is None or selected(pair[0])):
            seen.add(pair)
            out.append(pair)
    return out
