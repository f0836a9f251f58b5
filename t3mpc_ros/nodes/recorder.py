"""
``recorder``: record the t3mpc_ros topics to a rosbag2 bag with the pure-Python rosbags library.

What is recorded.  By default every t3mpc_ros topic (docs/graph.md) of every robot
namespace: ``state``, ``odom``, ``reference``, ``reference_preview``, ``estimate``,
``control``, ``cmd_vel``, ``truth`` (relative names: they match ``/state``,
``/robot1/state``, ...), plus ``/diagnostics`` and ``/clock``.  ``topics`` changes that
list (a name starting with ``/`` is absolute); a non-empty ``regex`` replaces it (a topic is
recorded when the regex matches its whole name).  Topics are found through the graph API
every ``discovery_period`` seconds, so robots started later are picked up.  For the robot
namespaces in ``namespaces`` the recorder also subscribes at start-up, before any
publisher exists, to the documented topics with their documented types and QoS: these
subscriptions are what a launcher waits for (:func:`recorder_ready`) before it starts the
graph, so that not even the first sample is lost to discovery latency.  ``state`` is
subscribed last, so a plant that waits for its ``state`` subscribers (``wait_subscribers``)
finds the recorder's other subscriptions already announced.  That is not enough for the
other nodes' writers: each writer matches each reader on its own, and on a loaded machine
a controller started after the recorder was seen to match the recorder's ``control``
reader some 60 samples into a lockstep run, so the bag missed its first commands.  With
``state_last: true`` (bringup sets it) a namespace's ``state`` is subscribed only once its
``reference``, ``estimate`` and ``control`` each have a matched publisher; the plant, which
waits for that reader, then starts with every writer matched.

How.  Subscriptions are raw (``raw=True``): rclpy hands over the CDR bytes as they came off
the wire (serialized by the publisher with rclpy's/rmw's serializer), which are written
unchanged with rosbags' :class:`~rosbags.rosbag2.Writer`, so nothing is deserialized and
serialized again.  The message definition and type hash come from rosbags' typestore for
Jazzy (``Stores.ROS2_JAZZY``); a type that the typestore does not know is skipped with a
warning.  Subscriptions to discovered topics adapt their QoS to the publishers, as
``ros2 bag record`` does (RELIABLE only if every publisher is RELIABLE, TRANSIENT_LOCAL only
if every one is), with a history depth of ``queue_depth``.  Each topic's connection is added
to the bag at its first message, with the QoS profiles its publishers offer (graph API,
``get_publishers_info_by_topic``) as ``offered_qos_profiles``: rosbag2 format version 9, the
Jazzy format, in which metadata.yaml holds them as a YAML list (rosbags'
``dump_qos_v9``), so ``ros2 bag play`` republishes with the recorded QoS.

Time stamps.  A message's bag time stamp is its receive time on the node clock: sim time
from ``/clock`` with ``use_sim_time`` (lockstep), wall time otherwise.  Per topic the stamps
are made non-decreasing (a stamp earlier than the topic's previous one, e.g. after /clock
was reset, is raised to it and counted as ``clamped_stamps`` in the diagnostics), so every
topic's messages are in arrival order in the bag.  Messages of one lockstep sample share a
stamp; the sample itself is in the message (header stamp, or k in the data of the arrays).

Where.  Each run writes a fresh directory ``output_dir/<prefix>_<YYYYmmdd_HHMMSS_ffffff>``
(``_1``, ``_2``, ... appended if that name exists): rosbags refuses an existing path, and a
second run never touches the first.  With ``split.max_bytes`` or ``split.max_duration``
set, that directory holds the parts ``<name>_0000``, ``<name>_0001``, ... each a complete
bag of its own (rosbags writes one storage file per bag); ``report`` reads them in order.
With ``scenario_file`` set, the scenario YAML is stored in every part, as one
std_msgs/String message on ``/t3mpc_ros/scenario`` (in the data, so it survives a crash) and
in metadata.yaml's ``custom_data``; ``report`` takes the bounds and settling time from it.

Closing.  metadata.yaml (and the MCAP summary) is written only by ``Writer.close()``.  The
bag is closed on every path: SIGINT and SIGTERM end the spin loop and
:func:`~t3mpc_ros.nodes.common.run_node` calls :meth:`RecorderNode.on_shutdown`, which first
takes the messages still queued in the subscriptions (so every message that reached the
recorder is written), then closes; an external shutdown and an exception out of a callback
take the same path; a write error (disk full) closes the bag and stops the node with exit
code 1.  The last log line says where the bag is and how many messages it holds.

What a crash leaves (SIGKILL, power loss; measured in test/test_recorder.py).  Every
``flush_period`` seconds the recorder makes the data written so far durable: with mcap it
closes the pending chunk (rosbags keeps up to 1 MiB in memory) and flushes and fsyncs the
file; with sqlite3 it commits (rosbags commits only on close otherwise, so a crash would
lose everything).  After a crash the directory has no metadata.yaml and the .mcap no
summary or footer, so neither rosbags' Reader (no metadata.yaml: FileNotFoundError; the
.mcap file itself: "File end magic is invalid") nor ``ros2 bag`` reads it as it is;
``report`` says so.  A .db3 left by a crash is readable by itself (rosbags'
``Reader('BAG/BAG.db3')`` returns the committed rows).  Recover either with::

    recorder --recover BAG [BAG ...]      # or: python -m t3mpc_ros.nodes.recorder --recover

which reads every complete MCAP chunk (or every committed sqlite3 row) and writes a new,
complete bag ``BAG_recovered`` beside it (the original is left as it is): it holds every
message up to the last flush, i.e. all but at most the last ``flush_period`` seconds.
``report`` then reads ``BAG_recovered``, also in place of an unfinished part of a split
recording.
"""

import datetime
import importlib
import os
from pathlib import Path
import re
import shutil
import sqlite3
import struct
import sys
import tempfile
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)
from rosbags.rosbag2 import Writer, WriterError
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import get_typestore, Stores

from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.nodes.common import Diagnostics, run_node
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec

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
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
BAG_VERSION = 9                 # rosbag2 metadata version of Jazzy
RECOVERED_SUFFIX = '_recovered'
DIAGNOSTICS_PERIOD = 1.0        # [s, wall]
#: state_last: the topics of a namespace heard before its state is subscribed (the writers
#: of the other nodes; the plant's own writers, state and truth, are matched by the plant).
STATE_AFTER = ('reference', 'estimate', 'control')
STATE_AFTER_PERIOD = 0.02       # [s, wall] between checks while a state waits

#: rosbags' type definitions for Jazzy: message definitions and RIHS01 hashes for the bag.
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

# QoS of the eager subscriptions (what the topics are published with, docs/graph.md); the
# depth is the recorder's queue_depth.  /clock: the plant publishes it RELIABLE (depth 10).
_OFFERED_DEPTH = 10


def _regex_reason(value: str) -> Optional[str]:
    try:
        re.compile(value)
    except re.error as err:
        return 'regex {!r} does not compile: {}'.format(value, err)
    return None


def _topics_reason(value: Tuple[str, ...]) -> Optional[str]:
    for name in value:
        if not re.fullmatch(r'/?[A-Za-z_~][A-Za-z0-9_/~]*', name) or '//' in name or \
                name.endswith('/'):
            return 'topic {!r} is not a valid ROS topic name'.format(name)
    return None


def _namespaces_reason(value: Tuple[str, ...]) -> Optional[str]:
    for ns in value:
        if ns != '/' and not re.fullmatch(r'(/[A-Za-z_][A-Za-z0-9_]*)+', ns):
            return 'namespace {!r} must be "/" or absolute like "/robot1"'.format(ns)
    return None


SPECS = [
    ParamSpec('output_dir', 'bags', 'directory under which each run gets a fresh, '
              'timestamped bag directory', read_only=True),
    ParamSpec('prefix', 't3mpc', 'name prefix of the bag directory', read_only=True,
              validator=lambda v: None if re.fullmatch(r'[A-Za-z0-9_.-]+', v) else
              'prefix {!r} must be letters, digits, _ . -'.format(v),
              constraint='letters, digits, _ . -'),
    ParamSpec('storage', 'mcap', 'rosbag2 storage plugin', choices=tuple(STORAGES),
              read_only=True),
    ParamSpec('topics', DEFAULT_TOPICS, 'topics to record: a name without a leading / '
              'matches that topic in every namespace (state: /state, /robot1/state, ...)',
              validator=_topics_reason, constraint='valid ROS topic names', read_only=True),
    ParamSpec('regex', '', 'if not empty, record the topics whose whole name matches this '
              'regular expression instead of the topics list', validator=_regex_reason,
              constraint='a Python regular expression', read_only=True),
    ParamSpec('namespaces', ['/'], 'robot namespaces whose t3mpc_ros topics are subscribed '
              'at start-up, before discovery (so that the first samples are recorded)',
              validator=_namespaces_reason, constraint='"/" or absolute namespaces',
              read_only=True),
    ParamSpec('queue_depth', 1000, 'history depth of the recorder subscriptions (messages '
              'buffered while a write is in progress)', range=(1, 100000), read_only=True),
    ParamSpec('discovery_period', 0.5, 'period of the graph look-up for new topics (wall '
              'time)', range=(0.01, 60.0), unit='s', read_only=True),
    ParamSpec('flush_period', 1.0, 'period at which written data is made durable (a crash '
              'loses at most this much; wall time)', range=(0.01, 3600.0), unit='s',
              read_only=True),
    ParamSpec('split.max_bytes', 0, 'start a new bag part when the part holds this many '
              'message bytes (0: no split by size)', range=(0, 2 ** 50), unit='B',
              read_only=True),
    ParamSpec('split.max_duration', 0.0, 'start a new bag part after this much node-clock '
              'time (0: no split by time)', range=(0.0, 1.0e9), unit='s', read_only=True),
    ParamSpec('scenario_file', '', 'scenario YAML stored in the bag for report (empty: '
              'none)', read_only=True),
    ParamSpec('state_last', False, "subscribe each namespace's state only once its "
              'reference, estimate and control each have a matched publisher (and every '
              'publisher the graph shows on them is matched): a plant that waits for its state '
              'readers (wait_subscribers) then starts only when the recorder hears the other '
              'nodes, so not even their first messages are lost to discovery; false: at '
              'start-up', read_only=True),
]


# --------------------------------------------------------------------------------------------
# Topic selection
# --------------------------------------------------------------------------------------------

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


def _topic(ns: str, name: str) -> str:
    ns = '' if ns in ('', '/') else ns.rstrip('/')
    return '{}/{}'.format(ns, name)


def _state_namespace(topic: str) -> Optional[str]:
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
        pairs += [(_topic(ns, name), kind) for name, kind in ROBOT_TOPICS.items()
                  if name != 'state']
    pairs += [(_topic(ns, 'state'), ROBOT_TOPICS['state']) for ns in namespaces]
    seen, out = set(), []
    for pair in pairs:
        if pair not in seen and (selected is None or selected(pair[0])):
            seen.add(pair)
            out.append(pair)
    return out


# --------------------------------------------------------------------------------------------
# QoS conversion
# --------------------------------------------------------------------------------------------

def _enum(kind, policy) -> object:
    """Map an rclpy QoS policy enum to the rosbags enum of the same name (UNKNOWN if none)."""
    return kind.__members__.get(getattr(policy, 'name', ''), kind.UNKNOWN)


def _qos_time(duration) -> QosTime:
    nanoseconds = int(duration.nanoseconds)
    return QosTime(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


def to_rosbags_qos(profile: QoSProfile) -> Qos:
    """
    Return an rclpy QoS profile as a rosbags :class:`~rosbags.interfaces.Qos`.

    Durations keep their nanoseconds (rmw's "infinite", 2^63 - 1 ns, becomes
    sec 9223372036, nsec 854775807, as rosbag2 writes it).
    """
    return Qos(history=_enum(QosHistory, profile.history), depth=int(profile.depth),
               reliability=_enum(QosReliability, profile.reliability),
               durability=_enum(QosDurability, profile.durability),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=_enum(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def _documented_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def adapted_qos(offered: Sequence[QoSProfile], depth: int) -> QoSProfile:
    """
    Return the subscription QoS that matches every offered profile (as ``ros2 bag`` does).

    RELIABLE only if every publisher is RELIABLE, TRANSIENT_LOCAL only if every one is;
    otherwise BEST_EFFORT / VOLATILE, which every publisher serves.
    """
    reliable = bool(offered) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def message_class(msgtype: str):
    """Return the rclpy message class of a type name like ``geometry_msgs/msg/Twist``."""
    parts = msgtype.split('/')
    if len(parts) != 3 or not all(parts):
        raise ValueError('{!r} is not a type name like pkg/msg/Name'.format(msgtype))
    module = importlib.import_module('{}.{}'.format(parts[0], parts[1]))
    return getattr(module, parts[2])


# --------------------------------------------------------------------------------------------
# Bag writing (no rclpy)
# --------------------------------------------------------------------------------------------

def _stamp_name(prefix: str) -> str:
    return '{}_{}'.format(prefix, datetime.datetime.now().strftime('%Y%m%d_%H%M%S_%f'))


class BagWriter:
    """
    Write messages into a fresh recording directory, in parts when split limits are set.

    :param parent: directory under which the recording directory is created (made if
        needed).
    :param storage: ``'mcap'`` or ``'sqlite3'``.
    :param prefix: name prefix of the recording directory.
    :param split_bytes: start a new part when a part would exceed this many message bytes
        (0: never).
    :param split_ns: start a new part when a message is this many ns after the part's
        first one (0: never).
    :param scenario: scenario YAML text stored in every part, or None.
    :param start_ns: time stamp of the scenario message of the first part [ns].
    :raises OSError: when the directory cannot be created.
    """

    def __init__(self, parent: Path, storage: str = 'mcap', prefix: str = 't3mpc',
                 split_bytes: int = 0, split_ns: int = 0, scenario: Optional[str] = None,
                 start_ns: int = 0):
        if storage not in STORAGES:
            raise ValueError('storage {!r} is not one of {}'.format(storage, ', '.join(STORAGES)))
        self.parent = Path(parent)
        self.storage = storage
        self.split_bytes = int(split_bytes)
        self.split_ns = int(split_ns)
        self.scenario = scenario
        self.split = self.split_bytes > 0 or self.split_ns > 0
        self.parts: List[Path] = []
        self.counts: Dict[str, int] = {}        # topic -> messages written, over all parts
        self.messages = 0
        self.closed = False
        self._writer: Optional[Writer] = None
        self._connections = {}
        self._part_bytes = 0
        self._part_start: Optional[int] = None
        self._dirty = False
        self.parent.mkdir(parents=True, exist_ok=True)
        stem = _stamp_name(prefix)
        if self.split:
            self.path = self._fresh(lambda p: p.mkdir(), stem)
            self._open_part(start_ns)
        else:
            self.path = self._fresh(self._open_writer, stem)
            self._after_open(start_ns)

    def _fresh(self, create: Callable[[Path], None], stem: str) -> Path:
        """Create the first free ``stem``, ``stem_1``, ... (atomically: mkdir) and return it."""
        for i in range(1000):
            path = self.parent / (stem if i == 0 else '{}_{}'.format(stem, i))
            try:
                create(path)
            except (FileExistsError, WriterError):
                if path.exists():
                    continue
                raise
            return path
        raise FileExistsError('no free name {}_N under {}'.format(stem, self.parent))

    def _open_writer(self, path: Path) -> None:
        writer = Writer(path, version=BAG_VERSION, storage_plugin=STORAGES[self.storage])
        writer.open()           # mkdir: raises WriterError if the path appeared meanwhile
        self._writer = writer
        self.parts.append(path)

    def _open_part(self, start_ns: int) -> None:
        name = '{}_{:04d}'.format(self.path.name, len(self.parts))
        self._open_writer(self.path / name)
        self._after_open(start_ns)

    def _after_open(self, start_ns: int) -> None:
        self._connections = {}
        self._part_bytes = 0
        self._part_start = None
        if self.scenario is not None:
            self._writer.set_custom_data(SCENARIO_KEY, self.scenario)
            qos = to_rosbags_qos(QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
            conn = self._writer.add_connection(SCENARIO_TOPIC, SCENARIO_TYPE,
                                               typestore=TYPESTORE, offered_qos_profiles=[qos])
            text = TYPESTORE.types[SCENARIO_TYPE](data=self.scenario)
            self._writer.write(conn, int(start_ns),
                               bytes(TYPESTORE.serialize_cdr(text, SCENARIO_TYPE)))
            self._dirty = True

    @property
    def bag_path(self) -> Path:
        """Return the path to hand to ``report``: the bag, or the folder of its parts."""
        return self.path

    def write(self, topic: str, msgtype: str, data: bytes, timestamp: int,
              offered: Callable[[], Sequence[Qos]] = tuple) -> None:
        """
        Write one serialized message.

        :param topic: topic name.
        :param msgtype: type name (``geometry_msgs/msg/Vector3Stamped``), known to TYPESTORE.
        :param data: CDR bytes (with the 4-byte encapsulation header, as rclpy gives them).
        :param timestamp: bag time stamp [ns].
        :param offered: returns the offered QoS profiles; called when the topic's connection
            is added to the current part (its first message there).
        """
        if self.closed:
            raise WriterError('bag {} is closed'.format(self.path))
        if self.split and self._part_start is not None and (
                (self.split_bytes and self._part_bytes + len(data) > self.split_bytes) or
                (self.split_ns and timestamp - self._part_start >= self.split_ns)):
            self._writer.close()
            self._open_part(timestamp)
        key = (topic, msgtype)
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                               offered_qos_profiles=list(offered()))
            self._connections[key] = conn
        self._writer.write(conn, int(timestamp), data)
        if self._part_start is None:
            self._part_start = int(timestamp)
        self._part_bytes += len(data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.messages += 1
        self._dirty = True

    def flush(self) -> None:
        """
        Make everything written so far durable (what survives a crash).

        rosbags 0.11 has no public flush: for mcap the pending chunk (kept in memory up to
        1 MiB) is closed into the file, which is flushed and fsynced; for sqlite3 the open
        transaction is committed (rosbags commits only on close).
        """
        if self.closed or not self._dirty:
            return
        storage = self._writer.storage
        if isinstance(storage, McapWriter):
            if storage.chunk.msgs:
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        elif isinstance(storage, Sqlite3Writer):
            storage.conn.commit()
        self._dirty = False

    def close(self) -> None:
        """Close the current part (writes its summary and metadata.yaml); idempotent."""
        if self.closed:
            return
        self.closed = True
        writer, self._writer = self._writer, None
        try:
            writer.close()
        except (OSError, WriterError):
            writer.abort()
            raise


# --------------------------------------------------------------------------------------------
# The node
# --------------------------------------------------------------------------------------------

class RecorderNode(Node):
    """
    The bag recorder.

    :param node_name: ROS node name.
    :param kwargs: passed to rclpy Node (context, parameter_overrides, cli_args, ...).
    :raises ParameterError: bad parameters; ``OSError``: the output directory or scenario
        file cannot be used (both end the process with exit code 2 in ``main``).
    """

    def __init__(self, node_name: str = 'recorder', **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, SPECS)
        values = self.params.values
        self.filter = TopicFilter(values['topics'], values['regex'])
        self.depth = int(values['queue_depth'])
        self.subscriptions_by_key: Dict[Tuple[str, str], object] = {}
        self.received: Dict[str, int] = {}
        self.skipped: Dict[Tuple[str, str], str] = {}
        self.clamped = 0
        self.failed = False
        self._last_stamp: Dict[str, int] = {}
        scenario = None
        if values['scenario_file']:
            scenario = Path(values['scenario_file']).read_text(encoding='utf-8')
        self.bag: Optional[BagWriter] = BagWriter(
            Path(values['output_dir']), values['storage'], values['prefix'],
            values['split.max_bytes'], int(round(values['split.max_duration'] * 1e9)),
            scenario, self.get_clock().now().nanoseconds)
        try:
            self.diagnostics = Diagnostics(self, 'recorder')
            self.state_after = STATE_AFTER if values['state_last'] else ()
            # namespace -> its state topic, while the state subscription waits (state_last)
            self.pending_state: Dict[str, str] = {}
            for topic, msgtype in expected_topics(values['namespaces'], self.filter):
                ns = _state_namespace(topic)
                if self.state_after and ns is not None:
                    self.pending_state[ns] = topic
                    continue
                self._subscribe(topic, msgtype, _documented_qos(self.depth))
            self._state_timer = None
            if self.pending_state:
                self._state_timer = self.create_timer(
                    STATE_AFTER_PERIOD, self._subscribe_state_when_heard,
                    clock=Clock(clock_type=ClockType.STEADY_TIME))
            wall = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(values['discovery_period'], self.discover, clock=wall)
            self.create_timer(values['flush_period'], self.flush, clock=wall)
            self.create_timer(DIAGNOSTICS_PERIOD, self._report, clock=wall)
        except BaseException:
            self.bag.close()
            raise
        self.get_logger().info('recording to {}'.format(self.bag.path))

    # ------------------------------------------------------------------ subscriptions
    def _subscribe(self, topic: str, msgtype: str, qos: QoSProfile) -> None:
        key = (topic, msgtype)
        if msgtype not in TYPESTORE.fielddefs:
            self._skip(key, 'type {} is not in the rosbags Jazzy typestore'.format(msgtype))
            return
        try:
            kind = message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as err:
            self._skip(key, 'type {} cannot be imported: {}'.format(msgtype, err))
            return
        self.subscriptions_by_key[key] = self.create_subscription(
            kind, topic, lambda data, key=key: self._on_message(key, data), qos, raw=True)

    def _subscribe_state_when_heard(self) -> None:
        """Subscribe each pending ``state`` once its namespace's STATE_AFTER topics are heard."""
        for ns, state_topic in list(self.pending_state.items()):
            if all(self._heard(_topic(ns, name)) for name in self.state_after):
                del self.pending_state[ns]
                self._subscribe(state_topic, ROBOT_TOPICS['state'], _documented_qos(self.depth))
                self.get_logger().info('subscribed {}: {} matched'.format(
                    state_topic, ', '.join(self.state_after)))
        if not self.pending_state:
            self._state_timer.cancel()

    def _heard(self, topic: str) -> bool:
        # Matched is DDS endpoint matching, what delivery needs; the graph count comes from
        # separate discovery traffic, so a writer can be in the graph and not matched yet.
        subscriptions = [sub for (name, _), sub in self.subscriptions_by_key.items()
                         if name == topic]
        if not subscriptions:
            return self.count_publishers(topic) > 0
        matched = sum(sub.get_publisher_count() for sub in subscriptions)
        return matched > 0 and matched >= self.count_publishers(topic)

    def _skip(self, key: Tuple[str, str], reason: str) -> None:
        if key not in self.skipped:
            self.skipped[key] = reason
            self.get_logger().warning('not recording {}: {}'.format(key[0], reason))

    def discover(self) -> None:
        """Subscribe to every selected topic (and type) of the graph not subscribed yet."""
        if self.bag is None:
            return
        for topic, types in self.get_topic_names_and_types():
            if not self.filter(topic):
                continue
            for msgtype in types:
                key = (topic, msgtype)
                if key in self.subscriptions_by_key or key in self.skipped or \
                        topic in self.pending_state.values():
                    continue
                offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)
                           if info.topic_type == msgtype]
                if offered:       # a topic with subscribers only has nothing to record yet
                    self._subscribe(topic, msgtype, adapted_qos(offered, self.depth))

    def offered_qos(self, topic: str, msgtype: str) -> List[Qos]:
        """Return the QoS profiles the publishers of a topic offer (documented one if none)."""
        offered = [to_rosbags_qos(info.qos_profile)
                   for info in self.get_publishers_info_by_topic(topic)
                   if info.topic_type == msgtype]
        return offered or [to_rosbags_qos(_documented_qos(_OFFERED_DEPTH))]

    # ------------------------------------------------------------------ writing
    def _on_message(self, key: Tuple[str, str], data: bytes) -> None:
        if self.bag is None:
            return
        topic, msgtype = key
        self.received[topic] = self.received.get(topic, 0) + 1
        stamp = self.get_clock().now().nanoseconds
        last = self._last_stamp.get(topic)
        if last is not None and stamp < last:
            stamp = last                # keep each topic's stamps non-decreasing
            self.clamped += 1
        self._last_stamp[topic] = stamp
        try:
            self.bag.write(topic, msgtype, data, stamp,
                           lambda: self.offered_qos(topic, msgtype))
        except (OSError, WriterError) as err:
            self._fail('writing {} failed: {}'.format(topic, err))

    def _fail(self, reason: str) -> None:
        """Close the bag after a write error and stop the node (exit code 1)."""
        self.get_logger().fatal(reason)
        self.failed = True
        self.close()
        self.context.try_shutdown()

    def flush(self) -> None:
        """Make the data written so far durable (see :meth:`BagWriter.flush`)."""
        if self.bag is None:
            return
        try:
            self.bag.flush()
        except (OSError, sqlite3.Error) as err:
            self._fail('flushing {} failed: {}'.format(self.bag.path, err))

    def drain(self) -> int:
        """Write the messages still queued in the subscriptions; return how many."""
        taken = 0
        for key, sub in list(self.subscriptions_by_key.items()):
            while self.bag is not None:
                with sub.handle:
                    item = sub.handle.take_message(sub.msg_type, True)
                if item is None:
                    break
                self._on_message(key, item[0])
                taken += 1
        return taken

    def close(self) -> Optional[Path]:
        """Close the bag (idempotent); return its path, or None if it was closed already."""
        bag, self.bag = self.bag, None
        if bag is None:
            return None
        try:
            bag.close()
        except (OSError, WriterError) as err:
            self.failed = True
            self.get_logger().error('closing {} failed: {}; run `recorder --recover {}`'.format(
                bag.path, err, bag.parts[-1]))
            return bag.path
        received = sum(self.received.values())
        self.get_logger().info('closed {}: {} messages on {} topics (received {}){}'.format(
            bag.path, bag.messages, len(bag.counts), received,
            ', {} parts'.format(len(bag.parts)) if bag.split else ''))
        return bag.path

    def on_shutdown(self) -> None:
        """Write what is still queued, then close (run_node calls this after spinning)."""
        if self.bag is not None and self.context.ok():
            self.drain()
        self.close()

    def _report(self) -> None:
        if self.bag is None:
            return
        level = 'WARN' if self.skipped else 'OK'
        self.diagnostics.publish('recording', level, str(self.bag.path), {
            'messages': self.bag.messages, 'topics': len(self.bag.counts),
            'parts': len(self.bag.parts), 'storage': self.bag.storage,
            'subscriptions': len(self.subscriptions_by_key), 'skipped_topics': len(self.skipped),
            'clamped_stamps': self.clamped})


# --------------------------------------------------------------------------------------------
# Launching from bringup
# --------------------------------------------------------------------------------------------

def _yaml_string(text: str) -> str:
    """Return text as a single-quoted YAML scalar (``-p name:=value`` parses YAML)."""
    return "'{}'".format(str(text).replace("'", "''"))


def recorder_command(out_dir, namespaces: Sequence[str], params_file=None, *,
                     use_sim_time: bool = False, scenario_file=None,
                     storage: Optional[str] = None, node_name: str = 'recorder',
                     state_last: bool = False, python: str = sys.executable) -> List[str]:
    """
    Return the argv that starts the recorder as a child process.

    ``python -m t3mpc_ros.nodes.recorder --ros-args -r __node:=NAME [--params-file FILE]
    -p output_dir:=DIR -p namespaces:=[...] [-p use_sim_time:=true] ...``; ``-p`` values
    win over the parameter file.  Start it before the graph and wait for
    :func:`recorder_ready` before starting the nodes (see the module docstring).

    :param out_dir: directory under which the bag directory is created.
    :param namespaces: robot namespaces (``''`` or ``'/'`` for the root namespace).
    :param params_file: optional parameter file (keyed ``/**/recorder`` or the node name).
    :param use_sim_time: stamp with sim time (lockstep runs).
    :param scenario_file: scenario YAML to store in the bag for ``report``.
    :param storage: ``'mcap'`` (default) or ``'sqlite3'``.
    :param node_name: node name (two recorders need two names).
    :param state_last: set the ``state_last`` parameter (see the module docstring).
    :param python: interpreter to run.
    """
    spaces = [ns if ns not in ('', '/') else '/' for ns in namespaces] or ['/']
    cmd = [python, '-m', 't3mpc_ros.nodes.recorder', '--ros-args', '-r',
           '__node:=' + node_name]
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    cmd += ['-p', 'output_dir:=' + _yaml_string(out_dir),
            '-p', 'namespaces:=[{}]'.format(', '.join(_yaml_string(ns) for ns in spaces))]
    if use_sim_time:
        cmd += ['-p', 'use_sim_time:=true']
    if state_last:
        cmd += ['-p', 'state_last:=true']
    if scenario_file is not None:
        cmd += ['-p', 'scenario_file:=' + _yaml_string(scenario_file)]
    if storage is not None:
        cmd += ['-p', 'storage:=' + _yaml_string(storage)]
    return cmd


def recorder_ready(node: Node, namespaces: Sequence[str], node_name: str = 'recorder',
                   selected: Optional[Callable[[str], bool]] = None,
                   state_last: bool = False) -> bool:
    """
    Return whether the recorder's start-up subscriptions are visible in the graph.

    Call it from any node (e.g. bringup's monitor) in a spin loop after starting the
    recorder and before starting the graph's nodes.  It checks every (topic, type) of
    :func:`expected_topics` for a subscription of the node named ``node_name``.

    :param node: a node of the caller's context (its graph cache is used).
    :param namespaces: the namespaces given to :func:`recorder_command`.
    :param node_name: the recorder's node name.
    :param selected: the recorder's :class:`TopicFilter` if it was started with other
        ``topics`` / ``regex`` than the defaults.
    :param state_last: the recorder runs with ``state_last``: its ``state`` subscriptions
        come later, so they are not waited for.
    """
    for topic, _ in expected_topics(namespaces, selected):
        if state_last and _state_namespace(topic) is not None:
            continue
        if not any(info.node_name == node_name
                   for info in node.get_subscriptions_info_by_topic(topic)):
            return False
    return True


def recordings(out_dir) -> List[Path]:
    """Return the recording directories under out_dir, oldest first (by their time stamp)."""
    out = Path(out_dir)
    if not out.is_dir():
        return []
    pattern = re.compile(r'.+_\d{8}_\d{6}_\d{6}(_\d+)?$')
    return sorted((p for p in out.iterdir() if p.is_dir() and pattern.match(p.name)),
                  key=lambda p: re.sub(r'^.*?_(\d{8}_\d{6}_\d{6})', r'\1', p.name))


# --------------------------------------------------------------------------------------------
# Recovery of a bag that was not closed
# --------------------------------------------------------------------------------------------

class RecoveryError(Exception):
    """The path is not an unfinished bag, or its data cannot be read."""


_MCAP_MAGIC = b'\x89MCAP0\r\n'


def _str(buf: bytes, pos: int) -> Tuple[str, int]:
    (size,) = struct.unpack_from('<I', buf, pos)
    return buf[pos + 4:pos + 4 + size].decode('utf-8'), pos + 4 + size


def _records(buf: bytes, pos: int) -> Iterator[Tuple[int, bytes]]:
    """Yield (opcode, body) of the complete MCAP records from pos; stop at a cut one."""
    while pos + 9 <= len(buf):
        opcode = buf[pos]
        (size,) = struct.unpack_from('<Q', buf, pos + 1)
        end = pos + 9 + size
        if end > len(buf):
            return              # the crash cut this record
        yield opcode, buf[pos + 9:end]
        pos = end


def _mcap_messages(path: Path):
    """
    Yield ('schema'|'channel'|'message', ...) items of the complete records of a .mcap.

    Handles what rosbags' writer writes: schema, channel and message records inside
    uncompressed chunks (and, for robustness, at the top level); stops at the footer or at
    the first incomplete record.
    """
    buf = path.read_bytes()
    if not buf.startswith(_MCAP_MAGIC):
        raise RecoveryError('{} is not an MCAP file (bad magic)'.format(path))

    def inner(records):
        for opcode, body in records:
            if opcode == 0x03:                  # schema: id, name, encoding, data
                (sid,) = struct.unpack_from('<H', body, 0)
                name, pos = _str(body, 2)
                _, pos = _str(body, pos)
                yield 'schema', sid, name
            elif opcode == 0x04:                # channel: id, schema id, topic, enc, meta
                cid, sid = struct.unpack_from('<HH', body, 0)
                topic, pos = _str(body, 4)
                _, pos = _str(body, pos)
                (size,) = struct.unpack_from('<I', body, pos)
                meta, end, pos = {}, pos + 4 + size, pos + 4
                while pos < end:
                    key, pos = _str(body, pos)
                    meta[key], pos = _str(body, pos)
                yield 'channel', cid, sid, topic, meta.get('offered_qos_profiles', '')
            elif opcode == 0x05:                # message: channel, sequence, log time, ...
                cid, _, log_time, _ = struct.unpack_from('<HIQQ', body, 0)
                yield 'message', cid, log_time, body[22:]
            elif opcode == 0x06:                # chunk
                pos = 28
                compression, pos = _str(body, pos)
                (size,) = struct.unpack_from('<Q', body, pos)
                if compression:
                    raise RecoveryError('{}: compressed chunks ({}) are not supported'.format(
                        path, compression))
                data = body[pos + 8:pos + 8 + size]
                yield from inner(_records(data, 0))
            elif opcode in (0x02, 0x0F):        # footer / data end: the file was closed
                return

    yield from inner(_records(buf, len(_MCAP_MAGIC)))


def _read_mcap(path: Path):
    schemas, channels = {}, {}
    for item in _mcap_messages(path):
        if item[0] == 'schema':
            schemas[item[1]] = item[2]
        elif item[0] == 'channel':
            _, cid, sid, topic, qos = item
            channels[cid] = (topic, schemas.get(sid, ''), qos)
        elif item[1] in channels:
            topic, msgtype, qos = channels[item[1]]
            yield topic, msgtype, qos, item[2], item[3]


def _read_sqlite(path: Path):
    # Open a copy: the crash left a hot rollback journal; sqlite rolls the uncommitted
    # transaction back on open, which needs write access, and the original stays as it is.
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        shutil.copy2(path, copy)
        journal = path.with_name(path.name + '-journal')
        if journal.exists():
            shutil.copy2(journal, copy.with_name(copy.name + '-journal'))
        conn = sqlite3.connect(str(copy))
        try:
            topics = {row[0]: row[1:] for row in conn.execute(
                'SELECT id, name, type, offered_qos_profiles FROM topics')}
            for topic_id, stamp, data in conn.execute(
                    'SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                if topic_id in topics:
                    name, msgtype, qos = topics[topic_id]
                    yield name, msgtype, qos, int(stamp), bytes(data)
        finally:
            conn.close()


def _storage_file(path: Path) -> Path:
    if not path.is_dir():
        raise RecoveryError('{} is not a directory'.format(path))
    if (path / 'metadata.yaml').exists():
        raise RecoveryError('{} has a metadata.yaml: it was closed and needs no '
                            'recovery'.format(path))
    files = sorted(path.glob('*.mcap')) + sorted(path.glob('*.db3'))
    if len(files) != 1:
        raise RecoveryError('{} holds {} .mcap/.db3 files; expected the one a recorder '
                            'writes'.format(path, len(files)))
    return files[0]


def read_unfinished(path) -> Iterator[Tuple[str, str, str, int, bytes]]:
    """
    Yield the recoverable messages of an unfinished bag, in the order they were written.

    :param path: the bag directory left by a crashed recorder (no metadata.yaml).
    :returns: iterator of (topic, type, offered QoS YAML, stamp [ns], CDR bytes).
    :raises RecoveryError: not an unfinished bag.
    """
    source = _storage_file(Path(path))
    reader = _read_mcap if source.suffix == '.mcap' else _read_sqlite
    yield from reader(source)


def recover(path, out: Optional[Path] = None) -> Tuple[Path, int]:
    """
    Rewrite an unfinished bag (no metadata.yaml) into a new complete bag.

    :param path: the bag directory left by a crashed recorder (holding ``NAME.mcap`` or
        ``NAME.db3``).
    :param out: the new bag directory (default ``PATH_recovered``); must not exist.
    :returns: (new bag path, number of messages recovered).
    :raises RecoveryError: not an unfinished bag, nothing readable, or ``out`` exists.
    """
    path = Path(path)
    source = _storage_file(path)
    out = Path(out) if out is not None else path.with_name(path.name + RECOVERED_SUFFIX)
    if out.exists():
        raise RecoveryError('{} exists already; remove it or choose another --out'.format(out))
    storage = 'mcap' if source.suffix == '.mcap' else 'sqlite3'
    writer = Writer(out, version=BAG_VERSION, storage_plugin=STORAGES[storage])
    count = 0
    try:
        writer.open()
        connections = {}
        for topic, msgtype, qos, stamp, data in read_unfinished(path):
            key = (topic, msgtype)
            if key not in connections:
                if msgtype not in TYPESTORE.fielddefs:
                    connections[key] = None
                else:
                    connections[key] = writer.add_connection(
                        topic, msgtype, typestore=TYPESTORE,
                        offered_qos_profiles=parse_qos(qos) if qos else [])
            if connections[key] is not None:
                writer.write(connections[key], stamp, data)
                count += 1
        writer.close()
    except (struct.error, UnicodeDecodeError, sqlite3.Error, RecoveryError) as err:
        _discard(writer, out)
        if isinstance(err, RecoveryError):
            raise
        raise RecoveryError('{}: unreadable data: {}'.format(source, err)) from None
    except BaseException:
        _discard(writer, out)
        raise
    return out, count


def _discard(writer: Writer, out: Path) -> None:
    """Abort a recovery and remove its output (created by it: it did not exist before)."""
    writer.abort()
    shutil.rmtree(out, ignore_errors=True)


def recover_main(argv: Sequence[str]) -> int:
    """Run ``recorder --recover BAG [BAG ...] [--out DIR]``; return the exit status."""
    parser = OneLineParser(
        prog='recorder --recover', description='rewrite bags left unfinished by a crash '
        '(no metadata.yaml) into new complete bags NAME_recovered')
    parser.add_argument('bags', nargs='+', help='unfinished bag directories')
    parser.add_argument('--out', help='output bag directory (one bag only)')
    args = parser.parse_args(argv)
    if args.out is not None and len(args.bags) != 1:
        print('recorder --recover: --out needs exactly one bag', file=sys.stderr)
        return 2
    status = 0
    for bag in args.bags:
        try:
            out, count = recover(bag, args.out)
        except (RecoveryError, OSError) as err:
            print('recorder --recover: {}'.format(err), file=sys.stderr)
            status = 2
            continue
        print('recovered {} messages from {} into {}'.format(count, bag, out))
    return status


def main(args: Optional[List[str]] = None) -> int:
    """Run the recorder node (``ros2 run t3mpc_ros recorder``), or ``--recover`` bags."""
    argv = list(sys.argv if args is None else args)
    if '--recover' in argv:
        ros_args = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
        at = argv.index('--recover')
        if at < ros_args:
            return recover_main(argv[at + 1:ros_args])
    from t3mpc_ros.nodes.startup import check_startup     # before rclpy.init
    if check_startup('recorder', SPECS, argv):
        return 2
    nodes: List[RecorderNode] = []

    def factory(node_name: str = 'recorder') -> RecorderNode:      # (the logger's name)
        node = RecorderNode(node_name)
        nodes.append(node)
        return node

    status = run_node(factory, args)
    return 1 if status == 0 and nodes and nodes[0].failed else status


if __name__ == '__main__':
    raise SystemExit(main())
