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

import importlib
from pathlib import Path
import re
import sqlite3
import sys
from typing import Dict, List, Optional, Sequence, Tuple

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.interfaces import Qos
from rosbags.rosbag2 import WriterError

from t3mpc_ros.bags.qos import adapted_qos, documented_qos, OFFERED_DEPTH, to_rosbags_qos
from t3mpc_ros.bags.recovery import recover, RecoveryError
from t3mpc_ros.bags.topics import (DEFAULT_TOPICS, expected_topics, robot_topic, ROBOT_TOPICS,
                                   SCENARIO_TOPIC, state_namespace, TopicFilter)
from t3mpc_ros.bags.writer import BagWriter, STORAGES, TYPESTORE
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.nodes.common import Diagnostics, run_node
from t3mpc_ros.nodes.params import declare_parameters, ParamSpec
from t3mpc_ros.nodes.startup import destroy_on_failure
DIAGNOSTICS_PERIOD = 1.0        # [s, wall]
#: state_last: the topics of a namespace heard before its state is subscribed (the writers
#: of the other nodes; the plant's own writers, state and truth, are matched by the plant).
STATE_AFTER = ('reference', 'estimate', 'control')
STATE_AFTER_PERIOD = 0.02       # [s, wall] between checks while a state waits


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
# --------------------------------------------------------------------------------------------
# QoS conversion
# --------------------------------------------------------------------------------------------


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

    @destroy_on_failure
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
                ns = state_namespace(topic)
                if self.state_after and ns is not None:
                    self.pending_state[ns] = topic
                    continue
                self._subscribe(topic, msgtype, documented_qos(self.depth))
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
            if all(self._heard(robot_topic(ns, name)) for name in self.state_after):
                del self.pending_state[ns]
                self._subscribe(state_topic, ROBOT_TOPICS['state'], documented_qos(self.depth))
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
        return offered or [to_rosbags_qos(documented_qos(OFFERED_DEPTH))]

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
        stored = bag.counts.get(SCENARIO_TOPIC, 0)
        # What the bag holds (its metadata's counts), the stored scenario included.
        self.get_logger().info('closed {}: {} messages on {} topics (received {}{}){}'.format(
            bag.path, bag.messages, len(bag.counts), received,
            ', and the scenario stored in {} part(s)'.format(stored) if stored else '',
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
# --------------------------------------------------------------------------------------------
# Recovery of a bag that was not closed
# --------------------------------------------------------------------------------------------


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
