"""
The node layer's Watchdog (on sim time), Diagnostics and PublishCounts, in-process.

A node with use_sim_time gets /clock from the probe, so the watchdog's notion of "stale"
follows simulated time exactly, with no wall-clock waits.
"""

import signal
import subprocess
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
import pytest
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import (child_env, executor, probe, ros_context, spin_until,  # noqa: F401
                         spinning)
from rosgraph_msgs.msg import Clock as ClockMsg

from t3mpc_ros.nodes.common import Diagnostics, PublishCounts, QOS_DATA, wait_for_acks, Watchdog
from t3mpc_ros.nodes.messages import seconds_to_stamp, stamp_to_seconds
from t3mpc_ros.nodes.params import ParameterError
from t3mpc_ros.nodes.startup import destroy_on_failure
from t3mpc_ros.nodes.status import published_counts


@pytest.fixture
def sim_node(ros_context, executor):  # noqa: F811
    with spinning(executor, Node('sim_node', context=ros_context, parameter_overrides=[
            Parameter('use_sim_time', value=True)])) as node:
        yield node


def _set_sim_time(executor, probe, node, publisher, seconds):  # noqa: F811
    publisher.publish(ClockMsg(clock=seconds_to_stamp(seconds)))
    assert spin_until(executor, lambda: node.get_clock().now().nanoseconds ==
                      int(round(seconds * 1e9)))


def test_watchdog_follows_sim_time(sim_node, probe, executor):  # noqa: F811
    clock_pub = probe.create_publisher(
        ClockMsg, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    _set_sim_time(executor, probe, sim_node, clock_pub, 10.0)
    watchdog = Watchdog(sim_node.get_clock(), 0.1, ('state', 'reference'))
    assert watchdog.stale() == ('state', 'reference')          # never received
    watchdog.feed('state')
    watchdog.feed('reference')
    assert watchdog.stale() == ()
    _set_sim_time(executor, probe, sim_node, clock_pub, 10.1)  # exactly the timeout: fresh
    assert watchdog.age('state') == pytest.approx(0.1, abs=1e-9)
    assert watchdog.stale() == ()
    watchdog.feed('reference')
    _set_sim_time(executor, probe, sim_node, clock_pub, 10.15)
    assert watchdog.stale() == ('state',)
    _set_sim_time(executor, probe, sim_node, clock_pub, 5.0)   # sim restarted: safe side
    assert watchdog.stale() == ('state', 'reference')
    with pytest.raises(KeyError):
        watchdog.feed('estimate')
    with pytest.raises(ValueError):
        watchdog.timeout_sec = 0.0


def test_diagnostics_reach_the_global_topic(ros_context, executor, probe):  # noqa: F811
    node = Node('controller', namespace='robot1', context=ros_context)
    executor.add_node(node)
    got = []
    probe.create_subscription(DiagnosticArray, '/diagnostics', got.append, 10)
    diagnostics = Diagnostics(node, 'sim')
    try:
        assert spin_until(executor, lambda: probe.count_publishers('/diagnostics') >= 1)

        def publish_and_wait():
            diagnostics.publish('mpc', 'WARN', 'fallback used',
                                {'fallbacks': 3, 'compute_ms': 0.1234567, 'ok': True})
            executor.spin_once(timeout_sec=0.05)
            return bool(got)
        assert spin_until(executor, publish_and_wait)
    finally:
        executor.remove_node(node)
        node.destroy_node()
    status = got[0].status[0]
    assert status.name == '/robot1/controller: mpc'
    assert status.level == DiagnosticStatus.WARN
    assert status.hardware_id == 'sim'
    assert status.message == 'fallback used'
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('fallbacks', '3'), ('compute_ms', '0.123457'), ('ok', 'True')]
    with pytest.raises(ValueError, match='not one of OK, WARN, ERROR, STALE'):
        diagnostics.status('mpc', 'FINE', '')


def test_publish_counts_count_at_the_source(ros_context, executor, probe):  # noqa: F811
    """Counts per resolved topic, zero until published; the status keys parse back."""
    node = Node('plant', namespace='robot3', context=ros_context)
    with spinning(executor, node):
        counts = PublishCounts(node)
        state = counts.create_publisher(Vector3Stamped, 'state', QOS_DATA)
        clock = counts.create_publisher(ClockMsg, '/clock', 10)
        assert counts.values() == {'published:/clock': 0, 'published:/robot3/state': 0}
        received = []
        probe.create_subscription(Vector3Stamped, '/robot3/state', received.append, QOS_DATA)
        assert spin_until(executor, lambda: state.get_subscription_count() == 1)
        for _ in range(7):
            state.publish(Vector3Stamped())      # the same sample re-sent counts each time
        clock.publish(ClockMsg())
        wait_for_acks(counts.publishers)
        assert spin_until(executor, lambda: len(received) == 7)
        assert counts.values() == {'published:/clock': 1, 'published:/robot3/state': 7}
        text = {key: str(value) for key, value in counts.values().items()}
        text['published'] = '3'                  # an unrelated key is not a topic count
        assert published_counts(text) == {'/clock': 1, '/robot3/state': 7}


def test_stamp_conversions():
    stamp = seconds_to_stamp(12.000000001)
    assert (stamp.sec, stamp.nanosec) == (12, 1)
    assert stamp_to_seconds(stamp) == pytest.approx(12.000000001, abs=1e-12)
    with pytest.raises(ValueError):
        seconds_to_stamp(-0.5)


def test_an_idle_process_does_not_poll(monkeypatch):
    """
    run_nodes waits in slices of SPIN_SLICE_SEC: an idle node wakes a few times a second.

    The node does nothing but end the run after 0.5 s (a one-shot timer calling
    rclpy.shutdown, an external shutdown); every spin_once call is counted.  With the 1 ms
    slices of an earlier version this was about 500 calls, each a wake-up of an idle
    process; now it is at most one per slice plus the timer's own event.
    """
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor
    from t3mpc_ros.nodes import common

    calls = []

    class CountingExecutor:
        def __init__(self):
            self._inner = EventsExecutor()

        def spin_once(self, timeout_sec=None):
            calls.append(timeout_sec)
            self._inner.spin_once(timeout_sec=timeout_sec)

        def __getattr__(self, name):
            return getattr(self._inner, name)

    class Idle(Node):
        def __init__(self):
            super().__init__('idle_probe')
            self.timer = self.create_timer(0.5, self._end)

        def _end(self):
            self.timer.cancel()
            rclpy.shutdown()

    monkeypatch.setattr(common, 'EventsExecutor', CountingExecutor)
    before = signal.getitimer(signal.ITIMER_REAL)[0]      # pytest-timeout's, if any
    assert common.run_nodes([Idle], args=['idle']) == common.EXIT_OK
    # The shutdown's bound (a kernel alarm) gave the timer of this process back.
    after = signal.getitimer(signal.ITIMER_REAL)[0]
    assert (after > 0.0) == (before > 0.0) and after <= before
    assert signal.getsignal(signal.SIGALRM) is not signal.SIG_DFL or before == 0.0
    assert calls and all(t == common.SPIN_SLICE_SEC for t in calls)
    # 0.5 s / 0.1 s slices = 5 wake-ups, the timer's event and the external shutdown; a
    # few more on a loaded machine, never hundreds.
    assert len(calls) <= 15, len(calls)


def test_a_shutdown_that_hangs_is_ended_by_the_kernel(tmp_path):
    # A node whose shutdown never returns (here a sleep; seen: Fast DDS spinning inside
    # destroy_node with the GIL held) is ended by SIGALRM's default action at the bound.
    script = tmp_path / 'hang.py'
    script.write_text(
        'import time\n'
        'import rclpy\n'
        'from rclpy.node import Node\n'
        'from t3mpc_ros.nodes import common\n'
        'common.SHUTDOWN_BOUND_SEC = 1.0\n'
        'class Hang(Node):\n'
        '    def __init__(self):\n'
        "        super().__init__('hang_probe')\n"
        '        self.create_timer(0.2, rclpy.shutdown)\n'
        '    def on_shutdown(self):\n'
        '        time.sleep(60.0)\n'
        "raise SystemExit(common.run_nodes([Hang], args=['hang']))\n", encoding='utf-8')
    proc = subprocess.run([sys.executable, str(script)], env=child_env(), cwd=tmp_path,
                          capture_output=True, text=True, timeout=50)
    assert proc.returncode == -signal.SIGALRM, (proc.returncode, proc.stderr[-2000:])
    # Where it hung, from faulthandler: the main thread's stack down to the sleep.
    assert 'Current thread' in proc.stderr and 'in on_shutdown' in proc.stderr, proc.stderr


def test_watchdog_on_the_system_clock(ros_context):  # noqa: F811
    """Without sim time the watchdog reads the system clock: ages match the node clock."""
    import time
    node = Node('wall_node', context=ros_context)
    try:
        watchdog = Watchdog(node.get_clock(), 0.005, ('state',))
        assert watchdog.stale() == ('state',) and watchdog.age('state') is None
        before = node.get_clock().now().nanoseconds
        watchdog.feed('state')
        after = node.get_clock().now().nanoseconds
        age = watchdog.age('state')
        assert 0.0 <= age <= (node.get_clock().now().nanoseconds - before) * 1e-9
        assert before <= watchdog._last['state'] <= after
        time.sleep(0.01)          # at least twice the timeout
        assert watchdog.stale() == ('state',)
        watchdog.feed('state')
        watchdog.timeout_sec = 60.0
        assert watchdog.stale() == ()
    finally:
        node.destroy_node()


def test_log_throttle_logs_once_per_period():
    """The log throttle passes a key's first message, then none until its period is over."""
    from t3mpc_ros.nodes.common import LogThrottle

    class Recorder:
        def __init__(self):
            self.lines = []

        def warning(self, message):
            self.lines.append(message)

    logger = Recorder()
    throttle = LogThrottle(logger)
    for i in range(50):
        throttle.log('a', 60.0, 'warning', 'a{}'.format(i))
        throttle.log('b', 60.0, 'warning', 'b{}'.format(i))
        throttle.log('c', 0.0, 'warning', 'c{}'.format(i))
    # One key does not silence another; a zero period passes every message.
    assert logger.lines[:3] == ['a0', 'b0', 'c0']
    assert logger.lines.count('a0') == 1 and not any(x in logger.lines for x in ('a1', 'b1'))
    assert sum(line.startswith('c') for line in logger.lines) == 50


class _HalfBuilt(Node):
    """A node whose start-up fails after it subscribed (as a bad serial_bridge port)."""

    @destroy_on_failure
    def __init__(self, node_name: str = 'half_built', fail: bool = True, **kwargs):
        super().__init__(node_name, **kwargs)
        self.create_subscription(Vector3Stamped, 'state', self._on_state, QOS_DATA)
        if fail:
            raise ParameterError('bad value')

    def _on_state(self, msg):
        pass


def test_a_node_that_fails_to_start_leaves_nothing_on_the_graph(
        ros_context, probe):  # noqa: F811
    with pytest.raises(ParameterError, match='bad value'):
        _HalfBuilt(context=ros_context)
    # The subscription's callback refers back to the node: without the decorator it stays
    # on the graph until a garbage collection (the context's teardown would name it).
    assert probe.count_subscribers('state') == 0
    assert 'half_built' not in probe.get_node_names()
    kept = _HalfBuilt(context=ros_context, fail=False)
    assert probe.count_subscribers('state') == 1
    kept.destroy_node()


def test_a_node_that_rclpy_refuses_gives_rclpys_own_error(ros_context):  # noqa: F811
    # Node.__init__ itself raised: before rcl made the node, and after (a half-built node
    # that destroy_node cannot take apart).
    with pytest.raises(Exception, match='node name'):
        _HalfBuilt('not a valid name', context=ros_context)
    with pytest.raises(InvalidParameterTypeException, match='use_sim_time'):
        _HalfBuilt(context=ros_context, parameter_overrides=[
            Parameter('use_sim_time', value='yes')])
