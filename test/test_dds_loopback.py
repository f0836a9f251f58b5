"""
DDS traffic stays on loopback: two node processes talk, and hold sockets on 127.0.0.1 only.

A talker and a listener process (each through run_node, the nodes' real main) exchange a
geometry_msgs/Vector3Stamped and a labelled std_msgs/Float64MultiArray built and parsed with
t3mpc_ros.nodes.common.  Then every UDP and TCP socket of both processes, read from /proc,
must be bound to 127.0.0.1: nothing on 0.0.0.0, on another interface or on IPv6.

The children run with the package's Fast DDS profile (conftest sets
FASTRTPS_DEFAULT_PROFILES_FILE) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``.  Not
LOCALHOST: with LOCALHOST, rmw_fastrtps (Jazzy) appends a default 0.0.0.0 locator to the
profile's metatraffic unicast list, and the process then also holds UDP sockets on 0.0.0.0
and on the machine's other interfaces (measured with this profile: 0.0.0.0:<port> and
192.0.2.2:<port> on eth0), while without it every socket is on 127.0.0.1.
"""

import math
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys

from geometry_msgs.msg import Vector3Stamped
import numpy as np
import pytest
from rclpy.node import Node
from ros_helpers import child_env, DEADLINE_SEC, inet_sockets, LineReader, ROOT
from std_msgs.msg import Float64MultiArray

from t3mpc_ros.nodes.common import QOS_DATA, run_node
from t3mpc_ros.nodes.messages import (from_multiarray, from_vector3_stamped, seconds_to_stamp,
                                      to_multiarray, to_vector3_stamped)

VECTOR = (0.125, -2.5, math.pi)
STAMP_SEC = 12.75
TABLE = np.arange(10.0).reshape(2, 5) / 8.0
LABELS = ('sample', 'r1,r2,r3,u1r,u2r')
PADDING = (7.0, 0.14)


class Talker(Node):
    """Publish the vector and the table every 50 ms."""

    def __init__(self):
        super().__init__('loopback_talker')
        self.state_pub = self.create_publisher(Vector3Stamped, 'loopback/state', QOS_DATA)
        self.table_pub = self.create_publisher(Float64MultiArray, 'loopback/table', QOS_DATA)
        self.create_timer(0.05, self._publish)

    def _publish(self):
        self.state_pub.publish(to_vector3_stamped(VECTOR, seconds_to_stamp(STAMP_SEC), 'odom'))
        self.table_pub.publish(to_multiarray(TABLE, LABELS, padding=PADDING))


class Listener(Node):
    """Print what arrives, parsed strictly, once per topic."""

    def __init__(self):
        super().__init__('loopback_listener')
        self.seen = set()
        self.create_subscription(Vector3Stamped, 'loopback/state', self._state, QOS_DATA)
        self.create_subscription(Float64MultiArray, 'loopback/table', self._table, QOS_DATA)

    def _state(self, msg):
        if 'state' not in self.seen:
            self.seen.add('state')
            stamp, values = from_vector3_stamped(msg)
            print('state', repr(stamp), msg.header.frame_id, *map(repr, values.tolist()),
                  flush=True)

    def _table(self, msg):
        if 'table' not in self.seen:
            self.seen.add('table')
            parsed = from_multiarray(msg, LABELS, sizes=(None, 5), padding=len(PADDING))
            print('table', parsed.array.shape, repr(parsed.padding.tolist()),
                  repr(parsed.array.ravel().tolist()), flush=True)


def talker_main():
    return run_node(Talker)


def listener_main():
    return run_node(Listener)


def _start(main_name):
    code = 'import sys, test_dds_loopback as t; sys.exit(t.{}())'.format(main_name)
    env = child_env(ROS_AUTOMATIC_DISCOVERY_RANGE='SYSTEM_DEFAULT')
    return subprocess.Popen([sys.executable, '-c', code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _off_loopback(sockets):
    return [s for s in sockets if s.address != '127.0.0.1']


def test_socket_inspection_sees_what_a_process_binds():
    # The detector itself: a socket on 127.0.0.1 and one on 0.0.0.0, both found and told
    # apart, so a DDS socket off loopback cannot go unnoticed.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as local, \
            socket.socket(socket.AF_INET, socket.SOCK_STREAM) as anywhere:
        local.bind(('127.0.0.1', 0))
        anywhere.bind(('0.0.0.0', 0))
        anywhere.listen()
        found = inet_sockets(os.getpid())
        assert ('udp', '127.0.0.1', local.getsockname()[1]) in [s[:3] for s in found]
        assert ('tcp', '0.0.0.0', anywhere.getsockname()[1], '0A') in found
        assert ('tcp', '0.0.0.0', anywhere.getsockname()[1], '0A') in _off_loopback(found)


def test_two_node_processes_talk_over_loopback_only():
    assert Path(os.environ['FASTRTPS_DEFAULT_PROFILES_FILE']) == \
        ROOT / 'config' / 'fastdds_loopback.xml'
    listener = _start('listener_main')
    talker = _start('talker_main')
    children = (listener, talker)
    try:
        heard = LineReader(listener.stdout)
        state = heard.wait_for('^state ')
        table = heard.wait_for('^table ')
        assert state == 'state {!r} odom {}'.format(STAMP_SEC, ' '.join(map(repr, VECTOR)))
        assert table == 'table (2, 5) {!r} {!r}'.format(list(PADDING), TABLE.ravel().tolist())
        for child in children:
            sockets = inet_sockets(child.pid)
            assert any(s.proto == 'udp' for s in sockets), sockets
            assert _off_loopback(sockets) == [], sockets
        for child in children:
            child.send_signal(signal.SIGINT)
        for child in children:
            child.wait(timeout=DEADLINE_SEC)
    finally:
        for child in children:
            child.kill()
            child.wait()
    for name, child in zip(('listener', 'talker'), children):
        # -14 (SIGALRM): its shutdown hung and run_node's bound ended it; stderr has where.
        assert child.returncode == 0, (name, child.returncode, child.stderr.read()[-4000:])


@pytest.mark.parametrize('labels, sizes, padding, message', [
    (('row', 'r1,r2,r3,u1r,u2r'), (None, 5), 2, "dims labelled ['sample'"),
    (LABELS, (None, 4), 2, "dim 'r1,r2,r3,u1r,u2r' has size 5, expected 4"),
    (LABELS, (3, 5), 2, "dim 'sample' has size 2, expected 3"),
    (LABELS, (None, 5), 0, 'data_offset is 2, expected 0'),
])
def test_multiarray_parser_is_strict(labels, sizes, padding, message):
    msg = to_multiarray(TABLE, LABELS, padding=PADDING)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == \
        [('sample', 2, 10), ('r1,r2,r3,u1r,u2r', 5, 5)]
    with pytest.raises(ValueError) as caught:
        from_multiarray(msg, labels, sizes, padding)
    assert message in str(caught.value)


def test_multiarray_parser_rejects_inconsistent_strides_and_lengths():
    msg = to_multiarray(TABLE, LABELS, padding=PADDING)
    parsed = from_multiarray(msg, LABELS, (None, 5), 2)
    assert parsed.padding.tolist() == list(PADDING)
    np.testing.assert_array_equal(parsed.array, TABLE)
    msg.layout.dim[0].stride = 5
    with pytest.raises(ValueError, match='strides'):
        from_multiarray(msg, LABELS, (None, 5), 2)
    msg = to_multiarray(TABLE, LABELS, padding=PADDING)
    msg.data = msg.data[:-1]
    with pytest.raises(ValueError, match='11 data elements, the layout needs 12'):
        from_multiarray(msg, LABELS, (None, 5), 2)


def test_vector3_stamped_round_trip():
    stamp, values = from_vector3_stamped(to_vector3_stamped(VECTOR, seconds_to_stamp(1.5)))
    assert stamp == 1.5
    assert tuple(values) == VECTOR
    with pytest.raises(ValueError, match='expected 3 values'):
        to_vector3_stamped((1.0, 2.0), seconds_to_stamp(0.0))


def test_multiarray_buffer_refills_one_message_and_rebuilds_on_a_new_shape():
    from t3mpc_ros.nodes.messages import MultiArrayBuffer
    buffer = MultiArrayBuffer(LABELS)
    first = buffer.fill(TABLE, PADDING)
    layout = first.layout
    second = buffer.fill(TABLE + 1.0, PADDING)
    # The same message and layout, refilled: it parses as a fresh one would.
    assert second is first and second.layout is layout
    parsed = from_multiarray(second, LABELS, (None, 5), 2)
    np.testing.assert_array_equal(parsed.array, TABLE + 1.0)
    assert parsed.padding.tolist() == list(PADDING)
    # A new shape gets a new layout; a layout is never shared with to_multiarray's.
    third = buffer.fill(TABLE[:1], PADDING)
    assert third.layout.dim[0].size == 1 and layout.dim[0].size == TABLE.shape[0]
    np.testing.assert_array_equal(from_multiarray(third, LABELS, (None, 5), 2).array,
                                  TABLE[:1])
    assert to_multiarray(TABLE, LABELS, PADDING).layout is not third.layout


def test_stale_shared_memory_segments_are_removed_and_live_ones_kept(tmp_path):
    # A segment whose lock file nobody holds is a leftover of a killed participant; one
    # whose lock is held (here by this test, as a live participant holds its own) stays,
    # and so do the port files.
    import fcntl
    import fastdds_shm
    for name in ('fastrtps_0123456789abcdef', 'fastrtps_0123456789abcdef_el',
                 'fastrtps_fedcba9876543210', 'fastrtps_fedcba9876543210_el',
                 'fastrtps_port7411', 'fastrtps_port7411_el', 'other'):
        (tmp_path / name).write_bytes(b'x')
    held = os.open(tmp_path / 'fastrtps_fedcba9876543210_el', os.O_RDONLY)
    try:
        fcntl.flock(held, fcntl.LOCK_EX)
        removed = fastdds_shm.remove_stale(tmp_path)
    finally:
        os.close(held)
    assert removed == ['fastrtps_0123456789abcdef', 'fastrtps_0123456789abcdef_el']
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        'fastrtps_fedcba9876543210', 'fastrtps_fedcba9876543210_el', 'fastrtps_port7411',
        'fastrtps_port7411_el', 'other']
    assert fastdds_shm.remove_stale(tmp_path / 'missing') == []
