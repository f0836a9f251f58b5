"""
Reading a bag without rclpy: its parts (a split or recovered recording) and its messages.

Read with rosbags' Reader and deserialized with the rosbags typestore for Jazzy
(``Stores.ROS2_JAZZY``; a connection whose type hash differs from Jazzy's is refused).
"""

from dataclasses import dataclass, field
from pathlib import Path
import sqlite3
from typing import Any, Dict, List, Optional, Tuple

from rosbags.rosbag2 import Reader, ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import get_typestore, Stores

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


VECTOR = 'geometry_msgs/msg/Vector3Stamped'


ARRAY = 'std_msgs/msg/Float64MultiArray'


DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'


STRING = 'std_msgs/msg/String'


#: Topics of one robot the trace is built from, and their types; truth is optional, the
#: preview gives a real-time patrol's start t_0.
ROBOT_INPUTS = {'state': VECTOR, 'reference': VECTOR, 'control': VECTOR, 'estimate': ARRAY,
                'truth': ARRAY, 'reference_preview': ARRAY}


REQUIRED = ('state', 'reference', 'control', 'estimate')


SCENARIO_TOPIC = '/t3mpc_ros/scenario'      # see t3mpc_ros.nodes.recorder


RECOVERED_SUFFIX = '_recovered'


class ReportError(Exception):
    """Bad input: the message says what is wrong and, where possible, what to do."""


def _is_bag(path: Path) -> bool:
    return (path / 'metadata.yaml').is_file()


def _unfinished(path: Path) -> ReportError:
    return ReportError(
        '{} was not closed (it has a storage file but no metadata.yaml): the recorder '
        'crashed or was killed.  Run `recorder --recover {}` and report {}{}'.format(
            path, path, path, RECOVERED_SUFFIX))


def bag_parts(path) -> List[Path]:
    """
    Return the bag directories of a recording, in order.

    :param path: a bag directory, its storage file, or the folder of a split recording.
    :raises ReportError: when it is none of these, or a part was not closed.
    """
    path = Path(path)
    if not path.exists():
        raise ReportError('{} does not exist'.format(path))
    if path.is_file():
        if path.suffix in ('.mcap', '.db3') and _is_bag(path.parent):
            return [path.parent]
        raise ReportError('{} is a file, not a rosbag2 bag (give the bag directory, the one '
                          'holding metadata.yaml)'.format(path))
    if _is_bag(path):
        return [path]
    if any(path.glob('*.mcap')) or any(path.glob('*.db3')):
        raise _unfinished(path)
    parts = []
    names = sorted(d for d in path.iterdir() if d.is_dir() and d.name.startswith(
        path.name + '_') and d.name[len(path.name) + 1:].isdigit())
    for part in names:
        recovered = part.with_name(part.name + RECOVERED_SUFFIX)
        if _is_bag(part):
            parts.append(part)
        elif _is_bag(recovered):
            parts.append(recovered)
        else:
            raise _unfinished(part)
    if not parts:
        raise ReportError('{} is not a rosbag2 bag: no metadata.yaml, no .mcap or .db3 file '
                          'and no bag parts {}_NNNN in it'.format(path, path.name))
    return parts


def bag_namespace(topic: str, name: str) -> Optional[str]:
    """Return the namespace of ``<ns>/<name>`` ('' for ``/<name>``), or None."""
    if topic == '/' + name:
        return ''
    if topic.endswith('/' + name):
        return topic[:-len(name) - 1]
    return None


def _wanted(topic: str, msgtype: str) -> bool:
    if topic == '/diagnostics':
        return msgtype == DIAGNOSTICS
    if topic == SCENARIO_TOPIC:
        return msgtype == STRING
    return any(bag_namespace(topic, name) is not None and msgtype == kind
               for name, kind in ROBOT_INPUTS.items())


@dataclass
class BagData:
    """What report needs from a bag: the selected messages, deserialized, in bag order."""

    parts: List[Path]
    storage: str
    messages: List[Tuple[int, str, Any]] = field(default_factory=list)   # (stamp, topic, msg)
    counts: Dict[str, int] = field(default_factory=dict)                 # every topic
    types: Dict[str, str] = field(default_factory=dict)
    start_ns: Optional[int] = None
    end_ns: Optional[int] = None

    @property
    def topics(self) -> List[str]:
        """Return the recorded topic names, sorted."""
        return sorted(self.counts)


def read_bag(path) -> BagData:
    """
    Read the topics report uses from a bag with rosbags (Jazzy typestore).

    :raises ReportError: not a bag, not closed, truncated or corrupt, foreign type
        definitions.
    """
    parts = bag_parts(path)
    data = BagData(parts, '')
    for part in parts:
        try:
            with Reader(part) as reader:
                _read_part(reader, part, data)
        except (ReaderError, SerdeError, sqlite3.Error) as err:
            raise ReportError('{} cannot be read as a rosbag2 bag (truncated or corrupt?): '
                              '{}'.format(part, err or type(err).__name__)) from None
        except FileNotFoundError as err:
            raise ReportError('{}: a file of the bag is missing: {}'.format(part, err)) from None
    files = [f for part in parts for f in (list(part.glob('*.mcap')) + list(part.glob('*.db3')))]
    data.storage = ', '.join(sorted({'mcap' if f.suffix == '.mcap' else 'sqlite3' for f in files}))
    return data


def _read_part(reader: Reader, part: Path, data: BagData) -> None:
    wanted = []
    for conn in reader.connections:
        data.counts[conn.topic] = data.counts.get(conn.topic, 0) + conn.msgcount
        data.types.setdefault(conn.topic, conn.msgtype)
        if not _wanted(conn.topic, conn.msgtype):
            continue
        expected = TYPESTORE.hash_rihs01(conn.msgtype)
        if conn.digest and conn.digest != expected:
            raise ReportError('{}: topic {} has type {} with hash {}, not the Jazzy one {}'.format(
                part, conn.topic, conn.msgtype, conn.digest, expected))
        wanted.append(conn)
    if reader.message_count:
        data.start_ns = min(reader.start_time, data.start_ns if data.start_ns is not None
                            else reader.start_time)
        data.end_ns = max(reader.end_time, data.end_ns or 0)
    if not wanted:
        return
    for conn, stamp, raw in reader.messages(connections=wanted):
        data.messages.append((stamp, conn.topic, TYPESTORE.deserialize_cdr(raw, conn.msgtype)))
