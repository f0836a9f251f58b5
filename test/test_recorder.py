"""
The recorder: exact counts, rosbags decoding, storages, QoS, names, splits, signals, crashes.

Counts are taken at the source: the probe node publishes known, numbered messages and the
test counts what it published; the bag is read back with rosbags' Reader and deserialized
with rosbags' Jazzy typestore (never rclpy).  The probe publishes sample by sample and
waits for the recorder to have taken each one (a KEEP_LAST 10 publisher would otherwise
overwrite samples that a slow reader has not acknowledged, which is not what is tested).
Process tests run the recorder as ``python -m t3mpc_ros.nodes.recorder`` from
:func:`recorder_command`, as bringup will.
"""

import hashlib
import signal
import sqlite3
import subprocess
import sys

from geometry_msgs.msg import Vector3Stamped
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from ros_helpers import (child_env, executor, LineReader, probe, ros_context,  # noqa: F401
                         spin_until)
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import String
from t3mpc_ros.bags import (qos as bag_qos, recovery as bag_recovery, topics as bag_topics,
                            writer as bag_writer)
from t3mpc_ros.bags.reader import read_bag
from t3mpc_ros.graph import recording
from t3mpc_ros.nodes import recorder as rec
from t3mpc_ros.nodes.common import QOS_DATA
from t3mpc_ros.nodes.layouts import estimate_message, parse_estimate
from t3mpc_ros.nodes.messages import seconds_to_stamp
from t3mpc_ros.nodes.params import ParameterError
import yaml

T = 0.02


def read(bag):
    """Return (topic -> [(stamp, message)], topic -> connection) read with rosbags only."""
    out, connections = {}, {}
    with Reader(bag) as reader:
        for conn in reader.connections:
            connections[conn.topic] = conn
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append(
                (stamp, bag_writer.TYPESTORE.deserialize_cdr(raw, conn.msgtype)))
    return out, connections


@pytest.fixture
def recorders(ros_context, executor):  # noqa: F811
    """Return a factory of in-process recorders, destroyed (bag closed) after the test."""
    made = []

    def make(out, **params):
        overrides = [Parameter('output_dir', value=str(out))]
        overrides += [Parameter(name, value=value) for name, value in params.items()]
        node = rec.RecorderNode(context=ros_context, parameter_overrides=overrides)
        executor.add_node(node)
        made.append(node)
        return node

    yield make
    for node in made:
        node.close()
        executor.remove_node(node)
        node.destroy_node()


def vector(k, stamp_k=None):
    msg = Vector3Stamped()
    msg.header.stamp = seconds_to_stamp((k if stamp_k is None else stamp_k) * T)
    msg.header.frame_id = 'chained'
    msg.vector.x, msg.vector.y, msg.vector.z = float(k), -0.5 * k, k / 7.0
    return msg


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_records_exactly_what_was_published(storage, recorders, executor, probe,  # noqa: F811
                                            tmp_path):
    node = recorders(tmp_path, storage=storage, use_sim_time=True, discovery_period=0.05)
    clock = probe.create_publisher(ClockMsg, '/clock', 10)
    state = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)       # eager
    estimate = probe.create_publisher(type(estimate_message(0, 0.0, 0.0, [0.0] * 3)),
                                      'estimate', QOS_DATA)                # eager
    control = probe.create_publisher(Vector3Stamped, '/robot2/control', QOS_DATA)  # found
    other = probe.create_publisher(String, '/other', 10)                    # not selected
    assert ('/state', bag_topics.ROBOT_TOPICS['state']) in node.subscriptions_by_key
    publishers = (clock, state, estimate, control)
    assert spin_until(executor, lambda: all(p.get_subscription_count() for p in publishers))
    n = 60
    sent = {'/clock': 0, '/state': 0, '/estimate': 0, '/robot2/control': 0}
    for k in range(n):
        clock.publish(ClockMsg(clock=seconds_to_stamp(k * T)))
        state.publish(vector(k))
        estimate.publish(estimate_message(k, k * T, 0.1 * k, [1.0, 2.0, float(k)]))
        control.publish(vector(k))
        other.publish(String(data='not recorded'))
        for topic in sent:
            sent[topic] += 1
        assert spin_until(executor, lambda: all(node.received.get(t, 0) == c
                                                for t, c in sent.items()))
    path = node.bag.path
    assert node.close() == path
    assert node.close() is None                       # idempotent
    messages, connections = read(path)
    assert {t: len(m) for t, m in messages.items() if t != '/diagnostics'} == sent
    assert '/other' not in messages
    for topic in ('/state', '/robot2/control'):
        assert [m.vector.x for _, m in messages[topic]] == [float(k) for k in range(n)]
        assert [m.vector.y for _, m in messages[topic]] == [-0.5 * k for k in range(n)]
        assert [m.vector.z for _, m in messages[topic]] == [k / 7.0 for k in range(n)]
        assert [m.header.stamp.nanosec + m.header.stamp.sec * 10 ** 9
                for _, m in messages[topic]] == [round(k * T * 1e9) for k in range(n)]
        assert all(m.header.frame_id == 'chained' for _, m in messages[topic])
    decoded = [parse_estimate(m) for _, m in messages['/estimate']]
    assert [(k, fhat) for k, _, fhat, _ in decoded] == [(k, 0.1 * k) for k in range(n)]
    assert [g.tolist() for *_, g in decoded] == [[1.0, 2.0, float(k)] for k in range(n)]
    assert [m.clock.sec * 10 ** 9 + m.clock.nanosec for _, m in messages['/clock']] == \
        [round(k * T * 1e9) for k in range(n)]
    # Bag stamps: receive time on sim time, non-decreasing per topic; a sample's message
    # arrives after /clock = t_k was published, and its clock callback may run just after it.
    for topic in sent:
        stamps = [s for s, _ in messages[topic]]
        assert stamps == sorted(stamps)
        for k, s in enumerate(stamps):
            assert round((k - 1) * T * 1e9) <= s <= round(k * T * 1e9), (topic, k, s)
    conn = connections['/state']
    assert conn.msgtype == 'geometry_msgs/msg/Vector3Stamped'
    assert conn.digest == bag_writer.TYPESTORE.hash_rihs01(conn.msgtype)
    offered = conn.ext.offered_qos_profiles
    assert [q.reliability for q in offered] == [QosReliability.RELIABLE]
    assert [q.durability for q in offered] == [QosDurability.VOLATILE]
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == storage
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert topics['/state']['message_count'] == n
    assert topics['/state']['topic_metadata']['offered_qos_profiles'][0]['reliability'] == \
        'reliable'
    assert list(path.glob('*.mcap' if storage == 'mcap' else '*.db3'))


def test_regex_replaces_the_topic_list(recorders, executor, probe, tmp_path):  # noqa: F811
    node = recorders(tmp_path, regex='/robot2/.*', discovery_period=0.05)
    assert not any(t == '/state' for t, _ in node.subscriptions_by_key)    # filtered eagerly
    mine = probe.create_publisher(Vector3Stamped, '/robot2/state', QOS_DATA)
    root = probe.create_publisher(Vector3Stamped, '/state', QOS_DATA)
    assert spin_until(executor, lambda: mine.get_subscription_count() == 1)
    for k in range(5):
        mine.publish(vector(k))
        root.publish(vector(k))
        assert spin_until(executor, lambda: node.received.get('/robot2/state', 0) == k + 1)
    assert root.get_subscription_count() == 0
    path = node.close()
    messages, _ = read(path)
    assert set(messages) == {'/robot2/state'} and len(messages['/robot2/state']) == 5


def test_state_last_subscribes_state_once_the_other_writers_matched(
        recorders, executor, probe, tmp_path):  # noqa: F811
    # bringup's start gate: the plant waits for its state readers, so a recorder that
    # subscribes state only after it matched reference, estimate and control loses none of
    # their first messages (seen: a controller matched 60 samples into a lockstep run).
    node = recorders(tmp_path, state_last=True, namespaces=['/', '/robot2'])
    topics = [name for name, _ in node.subscriptions_by_key]
    assert '/state' not in topics and '/robot2/state' not in topics
    assert '/control' in topics and '/robot2/estimate' in topics
    assert spin_until(executor, lambda: recording.recorder_ready(
        probe, ['/', '/robot2'], state_last=True))
    state = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    writers = {name: probe.create_publisher(kind, name, QOS_DATA) for name, kind in (
        ('reference', Vector3Stamped), ('control', Vector3Stamped))}
    # Two of the three writers, and the state's own: still held (estimate not heard).
    assert not spin_until(executor, lambda: '/state' in [
        name for name, _ in node.subscriptions_by_key], timeout_sec=1.0)
    assert all(w.get_subscription_count() == 1 for w in writers.values())
    estimate_type = type(estimate_message(0, 0.0, 0.0, [0.0] * 3))
    writers['estimate'] = probe.create_publisher(estimate_type, 'estimate', QOS_DATA)
    assert spin_until(executor, lambda: state.get_subscription_count() == 1)
    # The other namespace is held on its own, and the discovery timer did not subscribe it.
    node.discover()
    assert '/robot2/state' not in [name for name, _ in node.subscriptions_by_key]
    assert node.pending_state == {'/robot2': '/robot2/state'}


def test_filter_and_expected_topics():
    selected = bag_topics.TopicFilter(['state', '/clock'])
    assert selected('/state') and selected('/robot1/state') and selected('/clock')
    assert not selected('/robot1/clock') and not selected('/mystate')
    pairs = bag_topics.expected_topics(['/', '/robot1'])
    assert pairs[-2:] == [('/state', bag_topics.ROBOT_TOPICS['state']),
                          ('/robot1/state', bag_topics.ROBOT_TOPICS['state'])]
    assert ('/robot1/cmd_vel', 'geometry_msgs/msg/TwistStamped') in pairs
    assert pairs[:2] == list(bag_topics.GLOBAL_TOPICS.items())
    assert len(pairs) == len(set(pairs)) == 2 + 2 * len(bag_topics.ROBOT_TOPICS)


def test_bad_parameters_are_refused_before_any_directory(ros_context, tmp_path):  # noqa: F811
    for name, value in (('storage', 'rosbag1'), ('regex', '('), ('topics', ['bad name']),
                        ('namespaces', ['robot1'])):
        with pytest.raises(ParameterError, match=name):
            rec.RecorderNode(context=ros_context, parameter_overrides=[
                Parameter('output_dir', value=str(tmp_path / 'bags')),
                Parameter(name, value=value)])
    assert not (tmp_path / 'bags').exists()


def test_a_second_run_never_overwrites_the_first(recorders, tmp_path, monkeypatch):
    first = recorders(tmp_path)
    first_path = first.close()
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in first_path.iterdir()}
    second = recorders(tmp_path)
    second_path = second.close()
    assert second_path != first_path and second_path.parent == first_path.parent
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in first_path.iterdir()} == before
    assert recording.recordings(tmp_path) == [first_path, second_path]
    # Two runs in the same microsecond: the name gets a suffix instead of failing.
    monkeypatch.setattr(bag_writer, '_stamp_name',
                        lambda prefix: prefix + '_20250101_000000_000000')
    bags = [bag_writer.BagWriter(tmp_path / 'same') for _ in range(3)]
    for bag in bags:
        bag.close()
    assert [b.path.name for b in bags] == ['t3mpc_20250101_000000_000000',
                                           't3mpc_20250101_000000_000000_1',
                                           't3mpc_20250101_000000_000000_2']
    assert all((b.path / 'metadata.yaml').is_file() for b in bags)


def _serialized(k):
    return serialize_message(vector(k))          # rclpy's serializer, as on the wire


@pytest.mark.parametrize('split', [{'split_bytes': 500}, {'split_ns': 10 * 10 ** 9}])
def test_split_parts_are_complete_bags_read_in_order(split, tmp_path):
    bag = bag_writer.BagWriter(tmp_path, 'mcap', scenario='name: demo\n', **split)
    for k in range(100):
        bag.write('/state', 'geometry_msgs/msg/Vector3Stamped', _serialized(k), k * 10 ** 9)
    bag.close()
    assert len(bag.parts) > 3 and all(p.parent == bag.path for p in bag.parts)
    counts = []
    for part in bag.parts:
        messages, _ = read(part)
        counts.append(len(messages['/state']))
        assert [m.data for _, m in messages[bag_topics.SCENARIO_TOPIC]] == ['name: demo\n']
        meta = yaml.safe_load((part / 'metadata.yaml').read_text())
        assert meta['rosbag2_bagfile_information']['custom_data'] == {
            bag_topics.SCENARIO_KEY: 'name: demo\n'}
    assert sum(counts) == 100
    # The writer's counts (the recorder's closing line) are the bag's: the scenario included.
    totals = [yaml.safe_load((part / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['message_count'] for part in bag.parts]
    assert bag.messages == sum(totals) == 100 + len(bag.parts)
    assert set(bag.counts) == {'/state', bag_topics.SCENARIO_TOPIC}
    assert bag.counts[bag_topics.SCENARIO_TOPIC] == len(bag.parts)
    data = read_bag(bag.path)
    values = [m.vector.x for _, topic, m in data.messages if topic == '/state']
    assert values == [float(k) for k in range(100)]


def _publish_until(executor, publisher, sent, predicate):  # noqa: F811
    """Publish numbered /state messages, one per spin slice, until predicate() holds."""
    def step():
        publisher.publish(vector(len(sent)))
        sent.append(len(sent))
        return predicate()
    return spin_until(executor, step, slice_sec=0.002)


def _start(tmp_path, storage, name, *extra):
    # A name of its own: the in-process recorders of earlier tests may linger in the graph
    # cache for a moment, and recorder_ready must see this one.
    cmd = recording.recorder_command(tmp_path / 'bags', ['/'], storage=storage,
                                     node_name=name) + list(extra)
    assert cmd[:4] == [sys.executable, '-m', 't3mpc_ros.nodes.recorder', '--ros-args']
    proc = subprocess.Popen(cmd, env=child_env(), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    return proc, LineReader(proc.stdout)


@pytest.mark.parametrize('sig, storage', [(signal.SIGINT, 'mcap'),
                                          (signal.SIGTERM, 'sqlite3')],
                         ids=['SIGINT-mcap', 'SIGTERM-sqlite3'])
def test_a_signal_leaves_a_complete_bag(sig, storage, executor, probe, tmp_path):  # noqa: F811
    proc, output = _start(tmp_path, storage, 'recorder_signal')
    try:
        assert spin_until(executor, lambda: recording.recorder_ready(
            probe, ['/'], 'recorder_signal'))
        pub = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1)
        sent = []
        assert _publish_until(executor, pub, sent, lambda: len(sent) >= 300)
        proc.send_signal(sig)
        _publish_until(executor, pub, sent, lambda: proc.poll() is not None)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    closed = output.wait_for(r'closed .*: \d+ messages')
    assert closed is not None, '\n'.join(output.lines)
    (path,) = recording.recordings(tmp_path / 'bags')
    assert (path / 'metadata.yaml').is_file()
    messages, _ = read(path)
    assert '/state' in messages, '\n'.join(output.lines)
    values = [int(m.vector.x) for _, m in messages['/state']]
    # Reliable delivery: the bag holds a gap-free prefix of what was published, at least
    # everything published before the signal; and all that reached the recorder.
    assert values == list(range(len(values))) and 300 <= len(values) <= len(sent)
    total = sum(len(m) for m in messages.values())
    assert 'closed {}: {} messages'.format(path, total) in closed
    assert '(received {})'.format(total) in closed


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_crash_leaves_a_recoverable_bag(storage, executor, probe, tmp_path):  # noqa: F811
    proc, output = _start(tmp_path, storage, 'recorder_crash', '-p', 'flush_period:=0.1')
    try:
        assert spin_until(executor, lambda: recording.recorder_ready(
            probe, ['/'], 'recorder_crash'))
        (path,) = recording.recordings(tmp_path / 'bags')
        pub = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1)
        sent = []

        def durable():
            """Return how many /state messages a crash now would leave recoverable."""
            if storage == 'mcap':
                return sum(1 for item in bag_recovery.read_unfinished(path) if item[0] == '/state')
            # A consistent read of the live database (shared lock): the committed rows.
            db = sqlite3.connect('file:{}?mode=ro'.format(next(path.glob('*.db3'))), uri=True)
            try:
                return db.execute('SELECT count(*) FROM messages m JOIN topics t ON '
                                  "m.topic_id = t.id WHERE t.name = '/state'").fetchone()[0]
            finally:
                db.close()

        assert _publish_until(executor, pub, sent, lambda: len(sent) >= 200)
        assert spin_until(executor, lambda: durable() >= 200, slice_sec=0.1)
        proc.kill()                                    # SIGKILL: nothing runs on the way out
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (path / 'metadata.yaml').exists()
    with pytest.raises(FileNotFoundError):
        Reader(path).open()                            # rosbags cannot read it as it is
    if storage == 'sqlite3':
        # ... but it reads the committed rows of the .db3 file itself.
        with Reader(next(path.glob('*.db3'))) as reader:
            assert sum(1 for c, *_ in reader.messages() if c.topic == '/state') >= 200
    result = subprocess.run([sys.executable, '-m', 't3mpc_ros.nodes.recorder', '--recover',
                             str(path)], env=child_env(), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    recovered = path.with_name(path.name + bag_recovery.RECOVERED_SUFFIX)
    assert str(recovered) in result.stdout
    messages, connections = read(recovered)
    values = [int(m.vector.x) for _, m in messages['/state']]
    assert values == list(range(len(values))) and 200 <= len(values) <= len(sent)
    assert connections['/state'].ext.offered_qos_profiles[0].reliability == \
        QosReliability.RELIABLE
    stamps = [s for s, _ in messages['/state']]
    assert stamps == sorted(stamps)
    again = subprocess.run([sys.executable, '-m', 't3mpc_ros.nodes.recorder', '--recover',
                            str(recovered)], env=child_env(), capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and 'needs no recovery' in again.stderr
    assert 'Traceback' not in again.stderr


def test_recover_refuses_what_is_not_an_unfinished_bag(tmp_path):
    with pytest.raises(bag_recovery.RecoveryError, match='not a directory'):
        bag_recovery.recover(tmp_path / 'missing')
    with pytest.raises(bag_recovery.RecoveryError, match='0 .mcap/.db3 files'):
        bag_recovery.recover(tmp_path)
    (tmp_path / 'x.mcap').write_bytes(b'not mcap')
    with pytest.raises(bag_recovery.RecoveryError, match='bad magic'):
        bag_recovery.recover(tmp_path, tmp_path / 'out')
    assert not (tmp_path / 'out').exists()


def test_qos_conversion_and_adaptation():
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    assert bag_qos.adapted_qos([reliable], 50).reliability == ReliabilityPolicy.RELIABLE
    assert bag_qos.adapted_qos([reliable, best_effort], 50).reliability == \
        ReliabilityPolicy.BEST_EFFORT
    assert bag_qos.adapted_qos([reliable], 50).depth == 50
    qos = bag_qos.to_rosbags_qos(reliable)
    assert qos.reliability == QosReliability.RELIABLE and qos.depth == 10
    assert qos.durability == QosDurability.VOLATILE
