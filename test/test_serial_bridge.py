"""
``serial_bridge`` over a pseudo-terminal: parameters, the wire, unplugging, the closed loop.

The bridge opens the slave of a pty through a symlink (``PtyLink``), as it would open
/dev/ttyUSB0; the robot's end is either the test itself (it reads and decodes the master's
bytes) or :class:`t3mpc_ros.emulator.RobotEmulator` on a thread.  Nothing needs
hardware.

The closed loop (one module fixture, about 25 s of real time) runs reference, estimator,
controller and serial_bridge in this process on robot_chaotic (model robot, unicycle, the
chaotic patrol reference, lateral drift F + d) against the emulated robot: 12 s clean,
faults in both directions (drop 10 %, flip 5 % of the frames) until 400 frames each way
have passed them (8 s at 50 Hz), clean again until the robot has reported its counters
twice more, then the controller is removed.  Checks on that run compare counters with
counters (frames sent, telemetry frames, the robot's STATUS counters, the fault
injectors'), not with elapsed time, except the required upper bound of the load.

Tracking over the radio versus simulation.  The offline ``ClosedLoop`` (what ``simulate``
and a lockstep bringup report) has no latency: the command for sample k acts on the state
of sample k.  Over the radio the loop is real time and each command acts 30-90 ms late (up
to 20 ms until the controller's next tick, the same until the bridge's next send, 15.6 ms
on the wire, up to 20 ms until the robot's next step, and 15.6 ms for the telemetry back;
three independent 50 Hz clocks, so the total depends on their phases), and poses are
quantised to 1 mm and 1 mrad.  RMSE after settling (from 2 s after the first command to
12 s), radio / offline, measured on the shared 2-core VM: on robot_chaotic (2 runs)
1.14-1.21 (x), 1.17-1.22 (tan theta), 0.88-1.02 (y), in the fault phase 0.71-1.03,
1.20-1.26, 0.79-0.89; on robot_perturbed, whose drift is larger (5 runs), 1.3-2.7, 1.1-1.4,
2.1-3.6 and 0.9-2.1, 1.0-1.1, 1.1-3.0.  The documented bound is RADIO_RMSE_FACTOR = 5 on
every chained state.  The RMSE is taken on
every state message, with the reference interpolated at its stamp.

The controller's input_timeout is 0.3 s here instead of 0.1 s: with every node and the
emulator in one process on a shared VM, scheduling stalls of about 100 ms occur (measured:
up to 107 ms between two state messages), trip the controller's watchdog, which zeroes the
command for a sample while the drift F + d keeps pushing, and the ratio then reached 9.  The
link's own fail-safes (bridge 0.1 s, robot 0.2 s) keep their defaults.
"""

import itertools
import math
import os
from pathlib import Path
import signal
import stat
import struct
import subprocess
import sys
import time
from typing import Any, Dict, List

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from ros_helpers import (child_env, DEADLINE_SEC, executor, fresh_context,  # noqa: F401
                         has_topics, LineReader, ParamClient, probe, ros_context, spin_until,
                         spun)
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.scenario import ClosedLoop, rmse, scenario_from_mapping
from t3mpc_ros.emulator import EmulatorSettings, EmulatorThread, RobotEmulator
from t3mpc_ros.link import reference as protocol
from t3mpc_ros.link.ports import PtyLink
from t3mpc_ros.nodes.common import QOS_DATA, QOS_DIAGNOSTICS
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.params import ParameterError
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.serial_bridge import CounterStore, SerialBridgeNode, SPECS

KEY = bytes(range(32))
MASTER = bytes(range(7, 39))
T = 0.02
RADIO_RMSE_FACTOR = 5.0
CLEAN_SEC = 12.0
FAULT_FRAMES = 400              # frames each way through the fault injectors (8 s at 50 Hz)
SETTLE_SEC = 2.0
DROP, FLIP = 0.1, 0.05
CONTROLLER_INPUT_TIMEOUT = 0.3


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _counter(directory: Path) -> Dict[str, Any]:
    return {'counter_file': str(directory / 'counter'), 'counter_file_init': True}


def _key_file(directory: Path, key: bytes = KEY) -> Path:
    path = directory / 'link.key'
    path.write_text(key.hex() + '\n')
    path.chmod(0o600)
    return path


def _overrides(values: Dict[str, Any]) -> List[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def binomial_ok(count: int, n: int, p: float, slack: int = 0) -> bool:
    """Return whether a count of n Bernoulli(p) draws is within 4.5 sigma (plus slack)."""
    return abs(count - n * p) <= 4.5 * math.sqrt(n * p * (1.0 - p)) + 1.0 + slack


class Wire:
    """
    The test as the robot: a RobotLink on the master end of a PtyLink.

    Every pump reads what the bridge wrote (the commands the robot accepts are kept) and,
    once per 20 ms of wall time, sends the robot's next frame: telemetry at (1, 2,
    ``heading``) or its SEAL, so the bridge can adopt the robot's epoch.
    """

    def __init__(self, link: PtyLink, heading=0.0, key=KEY, robot_id=0, jam_page=None,
                 junk=0):
        self.link = link
        self.data = bytearray()
        self.heading = heading
        self.robot = protocol.RobotLink(key, key is not None, robot_id=robot_id)
        self.jam_page = jam_page        # SEALs of this page never reach the bridge
        self.junk = junk                # junk candidates reaching the robot per frame
        self._next = 0.0
        self._frames: List[protocol.Command] = []

    def pump(self) -> None:
        now = time.monotonic()
        if now >= self._next:
            self._next = max(self._next + T, now - T)
            tick = self.robot.tick
            frame = self.robot.next_frame(1.0, 2.0, self.heading, 0.0, 0.0)
            if not (tick % 10 == 0 and protocol.seal_page(tick) == self.jam_page):
                self.link.port.write(frame)
            for i in range(self.junk):
                # Three bytes with a CRC that does not fit: a CRC-failed candidate.
                self.robot.feed(b'\x00' + protocol.cobs_encode(bytes([0xC8, i + 1, 0x55]))
                                + b'\x00')
        while True:
            chunk = self.link.port.read()
            if not chunk:
                return
            self.data += chunk
            self._frames += self.robot.feed(chunk)

    def commands(self) -> List[protocol.Command]:
        """Every command the robot accepted, in order."""
        return list(self._frames)

    def until(self, predicate):
        """Return a spin_until predicate that pumps first."""
        return lambda: (self.pump() or True) and predicate()


def _sent(wire: 'Wire') -> List[protocol.CommandWire]:
    """Every command frame the bridge wrote, parsed (not verified; values encrypted)."""
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    return [f for f in protocol.FrameReader(64, counts).feed(bytes(wire.data))
            if isinstance(f, protocol.CommandWire)]


def _spin_for(executor, seconds: float, also=None) -> None:  # noqa: F811
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.01)
        if also is not None:
            also()


@pytest.fixture
def link(tmp_path):
    pty = PtyLink(str(tmp_path / 'robot.tty'))
    yield pty
    pty.close()


@pytest.fixture
def make_bridge(ros_context, executor, tmp_path):  # noqa: F811
    """Return make(port, **overrides): a SerialBridgeNode spun by ``executor``."""
    key_file = _key_file(tmp_path)
    numbers = itertools.count()

    with spun(executor, shut_down=True) as add:
        def make(port: str, **values):
            params = {'port': port, 'key_file': str(key_file),
                      'counter_file': str(tmp_path / 'counter{}'.format(next(numbers))),
                      'counter_file_init': True}
            params.update(values)
            return add(SerialBridgeNode(context=ros_context,
                                        parameter_overrides=_overrides(params)))

        yield make


class CmdPublisher:
    """Publish cmd_vel (TwistStamped) from the probe at ``rate`` Hz while ``on``."""

    def __init__(self, node: Node, v: float = 0.3, omega: float = 0.1, rate: float = 50.0):
        self.node = node
        self.v, self.omega = v, omega
        self.on = True
        self.sent = 0
        self.pub = node.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
        node.create_timer(1.0 / rate, self._tick)

    def _tick(self) -> None:
        if not self.on:
            return
        msg = TwistStamped()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.twist.linear.x, msg.twist.angular.z = self.v, self.omega
        self.pub.publish(msg)
        self.sent += 1


class DiagnosticsLog:
    """Record the bridge's '<node>: link' statuses (level, message, values, stamp)."""

    def __init__(self, node: Node):
        self.items = []
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on, QOS_DIAGNOSTICS)

    def _on(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(': link'):
                self.items.append((_seconds(msg.header.stamp), status.level, status.message,
                                   {kv.key: kv.value for kv in status.values}))

    def levels(self):
        return [level for _, level, _, _ in self.items]


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

def test_parameters_are_declared_with_descriptors(link, make_bridge, probe, executor):  # noqa
    node = make_bridge(link.path)
    client = ParamClient(probe, executor, node.get_fully_qualified_name())
    names = [spec.name for spec in SPECS]
    assert set(names) <= set(client.names())
    descriptors = client.describe(names)
    for spec in SPECS:
        descriptor = descriptors[spec.name]
        assert descriptor.description == spec.full_description() and descriptor.description
        assert descriptor.read_only == spec.read_only
    assert descriptors['port'].read_only and descriptors['key_file'].read_only
    assert descriptors['command_timeout'].floating_point_range[0].from_value == 0.001
    # Run time: out of range and read-only are rejected with a reason; a good value sticks.
    assert not client.set_one('command_timeout', -1.0).successful
    rejected = client.set_one('port', '/dev/ttyUSB1')
    assert not rejected.successful and 'read-only' in rejected.reason
    assert not client.set_one('reconnect_min', 5.0).successful       # > reconnect_max
    assert client.set_one('command_timeout', 0.3).successful
    assert client.get(['command_timeout', 'port']) == {'command_timeout': 0.3,
                                                       'port': link.path}


@pytest.mark.parametrize('values, fragment', [
    ({'key_file': ''}, 'exactly one of key_file or key_env'),
    ({'key_env': 'T3MPC_SOME_KEY'}, 'exactly one of key_file or key_env'),
    ({'authenticate': False}, 'key_file must be empty'),
    ({'reconnect_min': 1.0, 'reconnect_max': 0.5}, 'reconnect_min'),
    ({'key_file': '/nonexistent/link.key'}, 'cannot read'),
    ({'port': ' '}, 'port'),
    ({'port': 'nonsense://robot'}, 'invalid'),
    ({'command_timeout': 0.0}, 'command_timeout'),
    ({'baud': 9600.0}, 'baud'),
    ({'counter_file': ''}, 'counter_file must name'),
    ({'counter_file_init': False}, 'counter_file_init: true'),
    ({'pose_v_max': 0.0}, 'pose_v_max'),
])
def test_bad_startup_parameters_are_rejected_with_a_reason(
        ros_context, tmp_path, values, fragment):  # noqa: F811
    params = {'port': str(tmp_path / 'missing.tty'), 'key_file': str(_key_file(tmp_path))}
    params.update(_counter(tmp_path))
    params.update(values)
    with pytest.raises(ParameterError, match=fragment):
        SerialBridgeNode(context=ros_context, parameter_overrides=_overrides(params))


def test_a_bad_key_is_rejected_without_showing_it(ros_context, tmp_path):  # noqa: F811
    short = bytes.fromhex('a1b2c3d4e5f60718')
    params = {'port': str(tmp_path / 'missing.tty'),
              'key_file': str(_key_file(tmp_path, short)), **_counter(tmp_path)}
    with pytest.raises(ParameterError) as err:
        SerialBridgeNode(context=ros_context, parameter_overrides=_overrides(params))
    assert '8 bytes' in str(err.value) and short.hex() not in str(err.value)


def test_authentication_off_only_explicitly(link, make_bridge, executor):  # noqa: F811
    node = make_bridge(link.path, authenticate=False, key_file='', counter_file='')
    wire = Wire(link, key=None)
    _spin_for(executor, 0.3, wire.pump)
    assert wire.commands() and all(c.echo_tick == -1 for c in wire.commands())
    keyed = protocol.RobotLink(KEY, epoch=5)
    keyed.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert keyed.feed(bytes(wire.data)) == [] and keyed.counts['auth_mismatch'] > 5
    assert node.link.authenticated is False


def test_counter_file_resumes_above_every_used_counter(tmp_path, monkeypatch):
    path = str(tmp_path / 'counter')
    with pytest.raises(ValueError, match='counter_file_init'):
        CounterStore(path)                      # missing: an error unless created explicitly
    store = CounterStore(path, reserve=100, create=True)
    assert store.start == 0 and int(Path(path).read_text()) == 100
    for counter in range(1, 251):
        store.before_use(counter)
        # Every counter used is at or below the mark on disk, written ahead of use.
        assert int(Path(path).read_text()) >= counter
    again = CounterStore(path, reserve=100)
    assert again.start >= 250
    # The file and its directory are fsynced at every reservation.
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, 'fsync', lambda fd: synced.append(os.fstat(fd).st_mode) or
                        real_fsync(fd))
    again.before_use(again.mark + 1)
    assert len(synced) == 2 and stat.S_ISREG(synced[0]) and stat.S_ISDIR(synced[1])
    Path(path).write_text('twelve\n')
    with pytest.raises(ValueError, match='counter_file'):
        CounterStore(path)


def test_a_counter_that_cannot_be_persisted_stops_the_sending(
        link, make_bridge, probe, executor, tmp_path):  # noqa: F811
    node = make_bridge(link.path, counter_reserve=20)
    diagnostics = DiagnosticsLog(probe)
    CmdPublisher(probe, 0.3, 0.0)
    wire = Wire(link)
    assert spin_until(executor, wire.until(lambda: any(not c.stop for c in wire.commands())))
    store = node._counters
    write = store.write

    def full_disk(mark):
        raise OSError(28, 'No space left on device')

    # The disk refuses writes: the bridge uses the counters it reserved, then stops.
    store.write = full_disk
    mark = store.mark
    assert spin_until(executor, wire.until(lambda: node.counts['counter_file_errors'] > 3))
    sent = node.counts['frames_sent']
    _spin_for(executor, 0.3, wire.pump)
    assert node.counts['frames_sent'] == sent and node.link.counter == mark
    assert max(c.counter for c in wire.commands()) <= mark
    assert spin_until(executor, lambda: diagnostics.items and
                      diagnostics.items[-1][1] == DiagnosticStatus.ERROR)
    assert 'cannot be written' in diagnostics.items[-1][2]
    # The robot stops on its own (no frame reaches it any more).
    assert int(Path(store.path).read_text()) == mark
    # Writable again: sending resumes above the old mark.
    store.write = write
    assert spin_until(executor, wire.until(lambda: node.counts['frames_sent'] > sent + 5))
    assert int(Path(store.path).read_text()) > mark
    assert spin_until(executor, lambda: diagnostics.items[-1][1] != DiagnosticStatus.ERROR)


# --------------------------------------------------------------------------------------------
# The wire, with the test as the robot
# --------------------------------------------------------------------------------------------

def _tail_after_driving(frames) -> List[protocol.Command]:
    moving = [i for i, f in enumerate(frames) if not f.stop]
    return frames[moving[-1] + 1:] if moving else []


def test_stale_input_streams_stop_frames_not_the_last_command(
        link, make_bridge, probe, executor):  # noqa: F811
    make_bridge(link.path, command_timeout=0.1)
    diagnostics = DiagnosticsLog(probe)
    commands = CmdPublisher(probe, 0.3, 0.1)
    wire = Wire(link)
    # Counts, not time: wait for ten driving frames, then for 40 frames after the last one (a
    # bridge that kept sending the last command would never get there).
    assert spin_until(executor, wire.until(
        lambda: sum(not f.stop for f in wire.commands()) >= 10))
    commands.on = False
    assert spin_until(executor, wire.until(
        lambda: len(_tail_after_driving(wire.commands())) >= 40))
    frames = wire.commands()
    # HELLO frames until the robot's epoch is adopted (never accepted as commands), then a
    # SYNC frame and the STOP frames after connecting.
    assert frames[0].counter > 1 and all(f.stop for f in frames[:5])
    moving = [i for i, f in enumerate(frames) if not f.stop]
    assert moving and all((frames[i].v, frames[i].omega) == (0.3, 0.1) for i in moving)
    # Once the input went stale: STOP frames (v = omega = 0), still streamed every cycle.
    tail = _tail_after_driving(frames)
    assert all(f.stop and f.v == 0.0 and f.omega == 0.0 for f in tail)
    assert [f.counter for f in frames] == list(range(frames[0].counter,
                                                     frames[0].counter + len(frames)))
    assert all(f.age_ticks <= 10 for f in frames)
    assert spin_until(executor, lambda: diagnostics.items and
                      diagnostics.items[-1][3]['sending_stop'] == 'True')


def test_newest_command_wins_and_nothing_queues(link, make_bridge, probe, executor):  # noqa
    # Bursts of four commands; once the bridge has taken all four, every frame it encodes
    # carries the fourth (a queue would send the first three first).  Counted with the
    # bridge's own counters, not timed; a long command_timeout keeps a stall of this process
    # from turning a checked frame into a STOP frame.
    node = make_bridge(link.path, command_timeout=5.0)
    pub = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    wire = Wire(link)
    assert spin_until(executor, wire.until(
        lambda: pub.get_subscription_count() >= 1 and len(wire.commands()) >= 5))
    value = 0
    windows = []                     # (newest v, counters encoded after all four arrived)
    for _ in range(8):
        received = node.counts['commands_received']
        for _ in range(4):
            value += 1
            msg = TwistStamped()
            msg.twist.linear.x = 0.001 * value
            pub.publish(msg)
        assert spin_until(executor, lambda: node.counts['commands_received'] >= received + 4)
        after = node.link.counter
        assert spin_until(executor, wire.until(lambda: node.link.counter >= after + 2))
        windows.append((round(0.001 * value, 3), after, node.link.counter))
    assert spin_until(executor, wire.until(
        lambda: wire.commands()[-1].counter >= windows[-1][2]))
    frames = wire.commands()
    assert [f.counter for f in frames] == list(range(frames[0].counter,
                                                     frames[0].counter + len(frames)))
    for newest, after, last in windows:
        checked = [f for f in frames if after < f.counter <= last]
        assert len(checked) == last - after >= 2
        assert all(not f.stop and f.v == newest for f in checked), (newest, checked)
    sent = [f.v for f in frames if not f.stop]
    assert all(b >= a for a, b in zip(sent, sent[1:])) and sent[-1] == 0.032


def _publish_twist(publisher, v: float, stamp_ns: int) -> None:
    msg = TwistStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10 ** 9)
    msg.twist.linear.x = v
    publisher.publish(msg)


@pytest.mark.parametrize('fill', [True, False])
def test_a_cycle_with_no_newer_command_sends_the_plans_next_move_once(
        link, make_bridge, probe, executor, fill):  # noqa: F811
    # A sample without a state (a SEAL tick) has no command of its own: the cycle after
    # the one that carried the newest command sends the controller's next move for it (its
    # stamp is the command's + T), and then keeps it, never the older command again.  A
    # move stamped for another sample is never sent; fill_state_gaps false sends none.
    node = make_bridge(link.path, command_timeout=5.0, fill_state_gaps=fill)
    pub = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    nxt = probe.create_publisher(TwistStamped, 'cmd_vel_next', QOS_DATA)
    wire = Wire(link)
    # (Without fill the bridge does not subscribe; another test's bridge may still be
    # known to discovery, so its count is not what this one did.)
    assert node._fill_gaps is fill
    assert spin_until(executor, wire.until(
        lambda: pub.get_subscription_count() >= 1 and len(wire.commands()) >= 5 and
        (nxt.get_subscription_count() >= 1 or not fill)))
    base = probe.get_clock().now().nanoseconds
    period = int(T * 1e9)
    _publish_twist(pub, 0.1, base)
    _publish_twist(nxt, 0.9, base + 2 * period)         # not the next sample's
    assert spin_until(executor, wire.until(
        lambda: sum(1 for f in wire.commands() if not f.stop and f.v == 0.1) >= 3))
    _publish_twist(nxt, 0.2, base + period)
    start = len(wire.commands())
    assert spin_until(executor, wire.until(lambda: len(wire.commands()) >= start + 4))
    sent = [round(f.v, 3) for f in wire.commands() if not f.stop]
    assert 0.9 not in sent
    if fill:
        assert node.counts['planned_moves_sent'] == 1
        tail = sent[sent.index(0.2):]
        assert set(sent[:sent.index(0.2)]) == {0.1} and set(tail) == {0.2} and len(tail) >= 3
    else:
        assert node.counts['planned_moves_sent'] == 0 and set(sent) == {0.1}


def test_held_commands_act_at_one_delay_and_a_stop_goes_at_once(
        link, make_bridge, probe, executor):  # noqa: F811
    # delay_target 2: the probe answers every state at once (as a fast controller), and
    # every command acts exactly 2 samples after its state (the bridge's own measurement:
    # its frames are paced one per robot tick, so none is a matter of a millisecond); a
    # command that answers no state (a watchdog stop) is not held.
    node = make_bridge(link.path, command_timeout=5.0, delay_target=2, delay_pose_lead=1)
    pub = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    answered = []

    def answer(msg):
        answered.append(msg.header.stamp)
        _publish_twist(pub, 0.1, msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec)

    answering = probe.create_subscription(Vector3Stamped, 'state', answer, QOS_DATA)
    wire = Wire(link)
    assert spin_until(executor, wire.until(lambda: sum(node.delay_meter.histogram.values())
                                           >= 150), timeout_sec=60.0)
    histogram = dict(node.delay_meter.histogram)
    assert histogram.get(2, 0) >= 0.9 * sum(histogram.values()), histogram
    assert node.delay_meter.recommended == 2 and node._paced()
    # The stop: stamped with no state's time, it is the next frame's command (and no
    # command planned before it goes after it).
    probe.destroy_subscription(answering)
    sent = len(wire.commands())
    assert spin_until(executor, wire.until(lambda: len(wire.commands()) >= sent + 2))
    sent = len(wire.commands())
    _publish_twist(pub, 0.0, 1)
    assert spin_until(executor, wire.until(lambda: len(wire.commands()) >= sent + 4))
    assert [f.v for f in wire.commands()[-2:]] == [0.0, 0.0]


def test_the_delay_commands_are_held_to_is_on_diagnostics_at_once(
        link, make_bridge, probe, executor):  # noqa: F811
    # The controller and the estimator take the delay from /diagnostics: the bridge
    # publishes its status when it starts holding (and at each change), not at its next
    # 1 Hz report (its timer calls the bound method; this counts the other calls).
    node = make_bridge(link.path, command_timeout=5.0, delay_target=2, delay_pose_lead=1)
    diagnostics = DiagnosticsLog(probe)
    reports = []
    timer_report = node._report

    def report():
        reports.append(node.delay_meter.holding)
        timer_report()

    node._report = report
    pub = probe.create_publisher(TwistStamped, 'cmd_vel', QOS_DATA)
    probe.create_subscription(Vector3Stamped, 'state', lambda msg: _publish_twist(
        pub, 0.1, msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec), QOS_DATA)
    wire = Wire(link)
    assert spin_until(executor, wire.until(lambda: reports and any(
        item[3].get('delay_auto') == '2' for item in diagnostics.items)), timeout_sec=60.0)
    assert reports[0] == 2
    assert spin_until(executor, wire.until(
        lambda: sum(node.delay_meter.histogram.values()) >= 20), timeout_sec=60.0)
    assert reports == [2]             # one change, one report out of turn


def test_a_jammed_status_page_and_junk_at_the_robot_make_the_link_warn(
        link, make_bridge, probe, executor):  # noqa: F811
    node = make_bridge(link.path, status_page_timeout=2.0)
    diagnostics = DiagnosticsLog(probe)
    CmdPublisher(probe, 0.2, 0.0)
    # The attacker jams every SEAL carrying STATUS page 1 and puts 13 junk payloads per
    # cycle on the robot's channel (the robot counts them; v2 warned of neither).
    wire = Wire(link, jam_page=1, junk=13)

    def warned():
        return any('STATUS page 1 not verified' in item[2] and 'unsynced' in item[2]
                   for item in diagnostics.items)

    # (The CRC errors are counted on page 1, the one jammed; the unsynced frames they cause
    # on page 3 show.)
    assert spin_until(executor, wire.until(warned)), [i[2] for i in diagnostics.items[-3:]]
    item = next(item for item in diagnostics.items
                if 'STATUS page 1 not verified' in item[2] and 'unsynced' in item[2])
    assert item[1] == DiagnosticStatus.WARN
    assert float(item[3]['status_page1_age_s']) == -1.0        # never verified
    assert all(float(item[3]['status_page{}_age_s'.format(page)]) >= 0.0
               for page in (2, 3, 4))
    assert int(item[3]['robot_unsynced']) > 0 and node.link.counts['blocks_verified'] > 0
    assert 'STATUS page 2' not in item[2]


def test_a_fleet_bridge_derives_its_robot_key_from_the_master(  # noqa: F811
        link, make_bridge, probe, executor, tmp_path):  # noqa: F811
    master_file = tmp_path / 'master.key'
    master_file.write_text(MASTER.hex() + '\n')
    master_file.chmod(0o600)
    node = make_bridge(link.path, key_file=str(master_file), key_is_master=True, robot_id=3)
    CmdPublisher(probe, 0.2, 0.0)
    wire = Wire(link, key=protocol.robot_key(MASTER, 3), robot_id=3)
    assert spin_until(executor, wire.until(lambda: any(not c.stop for c in wire.commands())))
    assert node.link.robot_id == 3 and node.link_stats()['robot_id'] == 3
    assert wire.robot.counts['mac_errors'] == 0


def test_a_bridge_for_another_robot_id_moves_nothing(link, make_bridge, probe, executor):  # noqa
    make_bridge(link.path, robot_id=2)
    CmdPublisher(probe, 0.2, 0.0)
    wire = Wire(link, robot_id=1)                  # same key, another robot
    _spin_for(executor, 1.5, wire.pump)
    assert wire.commands() == [] and wire.robot.counts['accepted'] == 0
    assert wire.robot.counts['hello'] == 0          # its HELLOs fail the MAC too


def test_a_robot_above_the_budget_makes_the_link_warn(link, make_bridge, probe, executor):  # noqa
    node = make_bridge(link.path)
    diagnostics = DiagnosticsLog(probe)
    robot = protocol.RobotLink(KEY)

    def flood():
        # Several robot frames per call, far more than 768 bytes/s.
        for _ in range(4):
            link.port.write(robot.next_frame(1.0, 2.0, 0.3, 0.0, 0.0))
        link.port.read()
        return any('link load above 80 %' in item[2] for item in diagnostics.items)

    assert spin_until(executor, flood)
    warned = next(item for item in diagnostics.items if 'link load above' in item[2])
    assert warned[1] == DiagnosticStatus.WARN
    assert float(warned[3]['bytes_in_per_s']) > 0.8 * 960
    assert node.link.counts['telemetry_frames'] > 0     # decoded (no epoch: none published)


def test_shutdown_sends_stop_frames_then_closes(link, make_bridge, probe, executor):  # noqa
    node = make_bridge(link.path, stop_frames=4)
    commands = CmdPublisher(probe, 0.3, 0.0)
    wire = Wire(link)
    assert spin_until(executor, wire.until(lambda: len(wire.commands()) > 10))
    _spin_for(executor, 0.2, wire.pump)
    assert not wire.commands()[-1].stop              # driving, input fresh
    executor.remove_node(node)
    node.on_shutdown()
    wire.pump()
    frames = wire.commands()
    # The STOP frames leave back to back: the robot acts on those its MAC budget checks in
    # that tick (at least the first), drops the others unchecked; all four were sent.
    assert frames[-1].stop and wire.robot.counts['dropped'] >= 1
    assert [f.stop for f in _sent(wire)[-5:]] == [False, True, True, True, True]
    assert not node.connected
    commands.on = False
    _spin_for(executor, 0.2)
    wire.pump()
    assert len(wire.commands()) == len(frames)       # nothing after closing


def test_unplug_and_replug_recover(link, make_bridge, probe, executor, tmp_path):  # noqa
    emulator = RobotEmulator(scenario().plant, EmulatorSettings(), KEY, True, link.port)
    thread = EmulatorThread(emulator).start()
    second = None
    try:
        node = make_bridge(link.path, reconnect_min=0.05, reconnect_max=0.4)
        diagnostics = DiagnosticsLog(probe)
        CmdPublisher(probe, 0.3, 0.0)
        states = []
        probe.create_subscription(Vector3Stamped, 'state', states.append, QOS_DATA)
        assert spin_until(executor, lambda: emulator.stats.applied == (0.3, 0.0))
        # Pull the cable: the robot's end closes.
        emulator.detach()
        link.close()
        assert spin_until(executor, lambda: not node.connected)
        assert spin_until(executor, lambda: DiagnosticStatus.ERROR in diagnostics.levels())
        error = [item for item in diagnostics.items if item[1] == DiagnosticStatus.ERROR][0]
        assert 'port error' in error[2] and error[3]['connected'] == 'False'
        assert spin_until(executor, lambda: emulator.stats.last_stop_cause == 'timeout')
        _spin_for(executor, 0.5)                       # retries fail meanwhile: no crash
        assert not node.connected
        # Plug it back in (a new /dev/pts/N behind the same link), tapping what arrives.
        second = PtyLink(link.path)
        tap = Tap(second.port)
        emulator.attach(tap)
        assert spin_until(executor, lambda: node.connected)
        before = len(states)
        assert spin_until(executor, lambda: emulator.stats.applied == (0.3, 0.0) and
                          len(states) > before + 10)
        counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
        frames = protocol.FrameReader(64, counts).feed(bytes(tap.data))
        # HELLO first (the robot may have rebooted meanwhile), then a SYNC and STOP frames.
        kinds = [f.kind for f in frames]
        assert kinds[0] == protocol.CommandKind.HELLO
        after = frames[kinds.index(protocol.CommandKind.SYNC):]
        assert len(after) > 5 and all(f.stop for f in after[:5])
        # Driving at 0.3 m/s (the robot applied it, above); on the wire the value is encrypted.
        assert not frames[-1].stop and frames[-1].values != struct.pack('<hh', 300, 0)
        stats = node.link_stats()
        assert stats['connections'] == 2 and stats['disconnections'] == 1
        assert spin_until(executor, lambda: diagnostics.levels()[-1] == DiagnosticStatus.OK)
    finally:
        thread.stop()
        if second is not None:
            second.close()


class Tap:
    """A port wrapper that records every byte the robot reads."""

    def __init__(self, port):
        self.port = port
        self.data = bytearray()

    def read(self) -> bytes:
        chunk = self.port.read()
        self.data += chunk
        return chunk

    def write(self, data: bytes) -> int:
        return self.port.write(data)

    def close(self) -> None:
        self.port.close()


def _ints(values: Dict[str, str], *keys: str) -> tuple:
    return tuple(int(values[key]) for key in keys)


ROBOT_REJECTIONS = ('robot_mac_errors', 'robot_stale', 'robot_auth_mismatch')


def test_forged_and_replayed_commands_show_on_the_bridge_diagnostics(
        link, make_bridge, probe, executor):  # noqa: F811
    # Commands are verified on the robot: what it rejects reaches the laptop only in its
    # STATUS pages.  The attacker's frames are handed to the emulated robot as a radio in
    # range would deliver them (RobotEmulator.inject), past the serial leg.
    emulator = RobotEmulator(scenario().plant, EmulatorSettings(), KEY, True)
    tap = Tap(link.port)
    emulator.attach(tap)
    thread = EmulatorThread(emulator).start()
    try:
        make_bridge(link.path, robot_rejection_hold=3.0)
        diagnostics = DiagnosticsLog(probe)
        CmdPublisher(probe, 0.3, 0.0)
        # First a clean link: the robot's counters arrive and show no rejection.
        assert spin_until(executor, lambda: emulator.stats.applied == (0.3, 0.0) and any(
            int(item[3]['robot_commands_accepted']) > 30 for item in diagnostics.items)), (
                emulator.stats, diagnostics.items[-1:])
        clean = [item for item in diagnostics.items
                 if int(item[3]['robot_commands_accepted']) > 0]
        assert all(_ints(item[3], *ROBOT_REJECTIONS) == (0, 0, 0) and
                   'attack' not in item[2] for item in clean)
        # Genuine frames the robot has read (the tap saw them), recorded 0.5 s and more ago.
        genuine = [b'\x00' + piece + b'\x00' for piece in bytes(tap.data).split(b'\x00')
                   if piece][-40:-25]
        replayed = genuine[:4]
        # Forged: a SYNC frame with a fresh echo, a made-up MAC and a correct CRC (three,
        # below the fail-safe's limit of eight, so the genuine stream keeps driving).
        tick = emulator.stats.tick - 1
        forged = []
        for i in range(3):
            raw = struct.pack('<BIBhh', 0xCA, 7 + 16 * i, (7 << 4) | tick % 16, 1000, 0) + \
                bytes([i, 0x5A, 0xA5, 0x3C])
            raw += protocol.crc16(raw).to_bytes(2, 'little')
            forged.append(b'\x00' + protocol.cobs_encode(raw) + b'\x00')
        unauthenticated = [protocol.command_frame(protocol.CommandKind.PLAIN, 1.0, 1.0,
                                                  counter=i + 1) for i in range(3)]
        base = emulator.stats.link
        # One a tick: with the genuine command, the robot's MAC budget (2 a tick) checks all.
        for frame in forged + replayed + unauthenticated:
            emulator.inject([frame])
            _spin_for(executor, 0.025)
        # The robot rejects them all and counts them; its next STATUS pages tell the bridge,
        # which reports them as robot-side counters with a WARN.  (A stall of this process
        # can make genuine commands stale too: counted on top, never fewer.)

        # (One that meets a tick whose MAC budget a genuine command and another injected one
        # spent is dropped unchecked: counted too, on STATUS page 4.)
        def reported(item):
            mac, stale, plain = _ints(item[3], *ROBOT_REJECTIONS)
            dropped, = _ints(item[3], 'robot_dropped')
            return mac + stale + dropped >= base['mac_errors'] + base['stale'] + \
                base['dropped'] + 7 and plain == base['auth_mismatch'] + 3

        assert spin_until(executor, lambda: any(reported(item) for item in diagnostics.items)), (
            emulator.stats.link, [{k: v for k, v in item[3].items() if k.startswith('robot_')}
                                  for item in diagnostics.items[-1:]])
        link_counts = emulator.stats.link
        assert link_counts['mac_errors'] + link_counts['dropped'] - base['mac_errors'] - \
            base['dropped'] >= 3
        assert link_counts['auth_mismatch'] - base['auth_mismatch'] == 3
        assert emulator.stats.injected_frames == 10 and not emulator.stats.failsafe
        first = next(item for item in diagnostics.items if reported(item))
        assert first[1] == DiagnosticStatus.WARN, first
        assert 'possible forgery or replay attack' in first[2], first[2]
        dropped = int(first[3]['robot_dropped']) - base['dropped']
        assert int(first[3]['robot_rejections_recent']) >= 10 - dropped
        # Genuine commands still drive the robot; the laptop side saw nothing of the attack.
        assert emulator.stats.applied == (0.3, 0.0)
        assert first[3]['crc_errors'] == '0' and first[3]['spoof_detected'] == '0'
        # When the hold (3 s here) has passed without new rejections, the link is OK again;
        # the totals stay.
        assert spin_until(executor, lambda: diagnostics.levels()[-1] == DiagnosticStatus.OK)
        last = diagnostics.items[-1][3]
        assert sum(_ints(last, *ROBOT_REJECTIONS)) >= 10 - dropped
        assert last['robot_rejections_recent'] == '0'
        assert int(last['robot_commands_accepted']) > int(first[3]['robot_commands_accepted'])
    finally:
        thread.stop()


def test_spoofed_telemetry_is_detected_withheld_and_warned(
        link, make_bridge, probe, executor):  # noqa: F811
    # An attacker who sends each tick first (issue 13: 1000 of 1000 fake poses accepted in
    # version 1): the genuine frame of the same tick arrives with another body, the bridge
    # detects it within that tick, withholds poses until a block verifies and WARNs.
    node = make_bridge(link.path, robot_rejection_hold=2.0)
    diagnostics = DiagnosticsLog(probe)
    states = []
    probe.create_subscription(Vector3Stamped, 'state', states.append, QOS_DATA)
    wire = Wire(link)
    assert spin_until(executor, wire.until(lambda: node.link.epoch is not None and states))
    robot = wire.robot
    while robot.tick % 10 in (9, 0):         # not at a SEAL tick
        wire._next = 0.0
        wire.pump()
    fake = protocol.telemetry_frame(robot.tick & 0xFF, 1.004, 2.0, 0.0, 0.0, 0.0)
    link.port.write(fake)                    # plausible, and first: published
    wire._next = 0.0
    wire.pump()                              # the genuine frame of that tick
    assert spin_until(executor, wire.until(lambda: node.link.counts['spoof_detected'] >= 1))
    assert node.link.counts['seq_conflicts'] == 1 and not node.link.trusted
    withheld = node.link.counts['poses_withheld']
    assert spin_until(executor, wire.until(lambda: any(
        'spoofed telemetry detected' in item[2] for item in diagnostics.items)))
    warned = next(item for item in diagnostics.items if 'spoofed telemetry' in item[2])
    # (The block's SEAL, over the genuine body, then fails against the spoofed one: 2.)
    assert warned[1] == DiagnosticStatus.WARN and int(warned[3]['spoof_detected']) >= 1
    # The next verified block restores the link: poses flow again.
    assert spin_until(executor, wire.until(lambda: node.link.trusted and
                                           node.link.counts['poses_withheld'] > withheld))
    count = len(states)
    assert spin_until(executor, wire.until(lambda: len(states) > count + 5))


def test_the_executable_stops_the_robot_on_sigint_and_keeps_the_key_secret(
        link, probe, executor, tmp_path):  # noqa: F811
    proc = subprocess.Popen(
        [sys.executable, '-m', 't3mpc_ros.nodes.serial_bridge', '--ros-args', '-p',
         'port:=' + link.path, '-p', 'key_env:=T3MPC_TEST_LINK_KEY', '-p', 'stop_frames:=3',
         '-p', 'counter_file:=' + str(tmp_path / 'counter'), '-p', 'counter_file_init:=true'],
        env=child_env(T3MPC_TEST_LINK_KEY=KEY.hex()), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    output = LineReader(proc.stdout)
    CmdPublisher(probe, 0.2, 0.0)
    wire = Wire(link)
    try:
        assert spin_until(executor, lambda: (wire.pump() or True) and any(
            not f.stop for f in wire.commands()))
        proc.send_signal(signal.SIGINT)
        assert spin_until(executor, lambda: (wire.pump() or True) and proc.poll() is not None)
        assert proc.wait(timeout=DEADLINE_SEC) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wire.pump()
    frames = wire.commands()
    # The input was fresh to the end: the last frames are the shutdown's STOP frames.
    assert [f.stop for f in _sent(wire)[-4:]] == [False, True, True, True]
    assert frames[-1].stop
    output.wait_for('never matches', timeout_sec=1.0)
    assert KEY.hex() not in '\n'.join(output.lines)


def test_a_bad_start_up_exits_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.nodes.serial_bridge', '--ros-args', '-p',
         'port:=' + str(tmp_path / 'tty')], env=child_env(), capture_output=True, text=True,
        timeout=60)
    assert proc.returncode == 2
    assert 'key_file or key_env' in proc.stdout + proc.stderr


# --------------------------------------------------------------------------------------------
# The closed loop over the radio
# --------------------------------------------------------------------------------------------

def scenario(duration: float = 25.0):
    data = load_scenario_mapping('robot_chaotic')
    data['duration'] = duration
    return scenario_from_mapping(data, 'robot_chaotic')


class Run:
    """What the closed-loop fixture recorded."""

    def __init__(self):
        self.states: List[tuple] = []       # (stamp, z1, z2, z3)
        self.references: List[tuple] = []
        self.commands: List[tuple] = []     # (stamp, v, omega)
        self.odom: List[Odometry] = []
        self.marks: Dict[str, float] = {}   # ROS time of phase boundaries
        self.emulator: Dict[str, Any] = {}  # phase -> EmulatorStats
        self.bridge: Dict[str, Dict[str, Any]] = {}
        self.topics = {}

    def rmse(self, start: float, end: float) -> np.ndarray:
        """RMSE of z - r over the state messages stamped in [start, end]."""
        states = np.array(self.states)
        refs = np.array(self.references)
        chosen = states[(states[:, 0] >= start) & (states[:, 0] <= end)]
        err = np.stack([chosen[:, i] - np.interp(chosen[:, 0], refs[:, 0], refs[:, i])
                        for i in (1, 2, 3)], axis=1)
        return np.asarray(rmse(err))


def _now(node) -> float:
    return node.get_clock().now().nanoseconds * 1e-9


@pytest.fixture(scope='module')
def radio_run(tmp_path_factory):
    directory = tmp_path_factory.mktemp('radio')
    key_file = _key_file(directory)
    sc = scenario(40.0)    # about 25 s are used; the rest is room for a slow fault phase
    params = node_parameters(sc)
    params['controller']['input_timeout'] = CONTROLLER_INPUT_TIMEOUT
    run = Run()
    link = PtyLink(str(directory / 'robot.tty'))
    emulator = RobotEmulator(sc.plant, EmulatorSettings(), KEY, True, link.port)
    thread = EmulatorThread(emulator).start()
    with fresh_context() as context:
        spinner = EventsExecutor(context=context)
        nodes = []
        try:
            bridge = SerialBridgeNode(context=context, parameter_overrides=_overrides(
                {'port': link.path, 'key_file': str(key_file), **_counter(directory),
                 # The emulator reports the pose after its tick's step (as bringup sets).
                 'delay_pose_lead': 1}))
            watcher = Node('radio_probe', context=context)
            nodes += [bridge, watcher]
            diagnostics = DiagnosticsLog(watcher)
            watcher.create_subscription(
                Vector3Stamped, 'state', lambda m: run.states.append(
                    (_seconds(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)), QOS_DATA)
            watcher.create_subscription(
                Vector3Stamped, 'reference', lambda m: run.references.append(
                    (_seconds(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)), QOS_DATA)
            watcher.create_subscription(
                TwistStamped, 'cmd_vel', lambda m: run.commands.append(
                    (_seconds(m.header.stamp), m.twist.linear.x, m.twist.angular.z)), QOS_DATA)
            watcher.create_subscription(Odometry, 'odom', run.odom.append, QOS_DATA)
            for node in nodes:
                spinner.add_node(node)
            assert spin_until(spinner, lambda: len(run.states) > 5)
            # As bringup's radio path: the reference last, so it does not run ahead.
            for cls, name in ((EstimatorNode, 'estimator'), (ControllerNode, 'controller'),
                              (ReferenceNode, 'reference')):
                node = cls(context=context, parameter_overrides=_overrides(params[name]))
                nodes.append(node)
                spinner.add_node(node)
            controller = nodes[3]
            assert spin_until(spinner, lambda: any(v != 0.0 for _, v, _ in run.commands))
            run.marks['start'] = next(t for t, v, _ in run.commands if v != 0.0)
            run.topics = dict(watcher.get_topic_names_and_types())
            _spin_for(spinner, CLEAN_SEC - (_now(watcher) - run.marks['start']))
            run.marks['faults'] = _now(watcher)
            run.emulator['clean'] = emulator.stats
            run.bridge['clean'] = bridge.link_stats()
            emulator.set_faults(DROP, FLIP, seed=5, faults='both')
            clean = run.emulator['clean']
            assert spin_until(spinner, lambda: min(
                emulator.stats.command_faults.frames - clean.command_faults.frames,
                emulator.stats.telemetry_faults.frames - clean.telemetry_faults.frames)
                >= FAULT_FRAMES, timeout_sec=60.0)
            run.emulator['faults_end'] = emulator.stats
            emulator.set_faults(0.0, 0.0)
            run.marks['faults_end'] = _now(watcher)
            # Clean frames close the last gaps; four more STATUS pages (each page at least
            # once) make sure that the robot's counters the bridge holds include everything
            # the faults did.
            reported = bridge.counts['status_frames']
            assert spin_until(spinner, lambda: bridge.counts['status_frames'] >= reported + 4)
            run.emulator['faults'] = emulator.stats
            run.bridge['faults'] = bridge.link_stats()
            # Stop the controller (no longer spun: it publishes nothing more; destroyed with
            # the others, since the EventsExecutor may still hold an event of it); the
            # robot must stop within its timeout.
            spinner.remove_node(controller)
            run.marks['controller_stopped'] = _now(watcher)
            run.controller_stopped_at = time.monotonic()     # the emulator's clock
            _spin_for(spinner, 1.0)
            run.emulator['stopped'] = emulator.stats
            _spin_for(spinner, 0.5)
            run.emulator['later'] = emulator.stats
            run.diagnostics = list(diagnostics.items)
            run.offline = ClosedLoop(sc).run(int(round(
                (run.marks['controller_stopped'] - run.marks['start']) / sc.plant.T)) + 1)
            run.scenario = sc
        finally:
            bridge_node = nodes[0] if nodes else None
            for node in nodes:
                spinner.remove_node(node)
            if bridge_node is not None:
                bridge_node.on_shutdown()
            for node in nodes:
                node.destroy_node()
            spinner.shutdown()
            thread.stop()
            link.close()
    return run


def _offline_rmse(run: Run, start: float, end: float) -> np.ndarray:
    a = run.offline.arrays()
    chosen = (a['t'] >= start) & (a['t'] <= end)
    return np.asarray(rmse((a['z'] - a['r'])[chosen]))


def test_radio_loop_tracks_within_the_documented_factor_of_simulation(radio_run):
    start = radio_run.marks['start']
    radio = radio_run.rmse(start + SETTLE_SEC, start + CLEAN_SEC)
    offline = _offline_rmse(radio_run, SETTLE_SEC, CLEAN_SEC)
    assert np.all(np.isfinite(radio))
    clean = radio_run.emulator['clean']
    assert np.all(radio <= RADIO_RMSE_FACTOR * offline), (radio, offline, str(clean.link),
                                                          clean.watchdog_stops,
                                                          clean.late_resyncs)


def test_the_loop_keeps_working_with_faults(radio_run):
    start, end = radio_run.marks['faults'], radio_run.marks['faults_end']
    radio = radio_run.rmse(start, end)
    offline = _offline_rmse(radio_run, start - radio_run.marks['start'],
                            end - radio_run.marks['start'])
    bridge = radio_run.bridge['faults']
    assert np.all(radio <= RADIO_RMSE_FACTOR * offline), (radio, offline, str({
        key: bridge[key] for key in ('spoof_detected', 'bad_seals', 'seq_conflicts',
                                     'poses_withheld', 'pose_implausible', 'pose_beyond_limit',
                                     'blocks_verified', 'blocks_unverified', 'send_stalls')}),
        str(radio_run.emulator['faults'].link))
    stats = radio_run.emulator['faults']
    # The losses never left the robot without a command for its timeout: fewer commands
    # lost in a row than timeout / T.  (Its watchdog may still act if this process stalls
    # that long, all nodes and the emulator sharing one interpreter: seen once on a loaded
    # machine, so the stops themselves are not counted here, only what the faults did.)
    assert stats.link['largest_gap'] < EmulatorSettings().command_timeout / T


def _delta(first: Dict[str, str], last: Dict[str, str], key: str) -> int:
    return int(last[key]) - int(first[key])


def test_link_load_each_way_stays_within_80_percent_of_960(radio_run):
    window = [(t, values) for t, _, _, values in radio_run.diagnostics
              if radio_run.marks['start'] <= t <= radio_run.marks['faults']]
    assert len(window) >= 2
    (t0, first), (t1, last) = window[0], window[-1]
    assert float(first['budget_bytes_per_s']) == 960.0
    # Laptop -> robot, from the bridge's own counters: the bytes are exactly those of the
    # frames it sent (15 each, 19 for the SYNC frame of every 16), so the load per cycle is
    # the mean frame, within 80 % of 19.2 bytes.
    c0, c1 = int(first['command_counter']), int(last['command_counter'])
    frames = _delta(first, last, 'frames_sent')
    assert frames == c1 - c0 > 0 and _delta(first, last, 'short_writes') == 0
    out_bytes = _delta(first, last, 'bytes_out')
    # (After a stall of this process's send timer the next frame is a SYNC too: the stall
    # left out at least one frame of 15 bytes, so the 4 more bytes add no load per second.)
    syncs = (out_bytes - 15 * frames) / 4
    stalls = _delta(first, last, 'send_stalls')
    assert syncs == int(syncs) and frames / 16 - 1 <= syncs <= frames / 16 + 1 + stalls, (
        out_bytes, frames, stalls)
    assert (out_bytes - 4 * stalls) / frames <= 0.8 * 19.2
    # Robot -> laptop: 15 bytes per pose and 18 per SEAL (one in 10 of the robot's ticks,
    # lost frames included: a stalled machine loses frames at the robot's full transmit
    # buffer), up to one frame read in part at each end of the window.
    poses = _delta(first, last, 'telemetry_frames')
    seals = _delta(first, last, 'seal_frames')
    lost = _delta(first, last, 'frames_lost')
    in_bytes = _delta(first, last, 'bytes_in')
    assert poses > 0 and abs(seals - (poses + seals + lost) / 10) <= 2, (poses, seals, lost)
    assert abs(in_bytes - (15 * poses + 18 * seals)) <= 2 * 18, (in_bytes, poses, seals)
    assert (15 * poses + 18 * seals) / (poses + seals) <= 0.8 * 19.2
    # Every block of the clean phase verified, but those a stall cut.
    assert _delta(first, last, 'spoof_detected') == 0
    assert _delta(first, last, 'blocks_verified') >= seals - 2 - lost
    # The requirement itself, against the wall clock: at most 80 % of 960 bytes/s each way
    # (a stall of this process can only lower a measured rate).
    out_rate, in_rate = out_bytes / (t1 - t0), in_bytes / (t1 - t0)
    assert out_rate <= 0.8 * 960 and in_rate <= 0.8 * 960, (out_rate, in_rate)


def test_fault_statistics_match_the_injected_rates(radio_run):
    before, during = radio_run.emulator['clean'], radio_run.emulator['faults_end']
    after = radio_run.emulator['faults']
    bridge0, bridge1 = radio_run.bridge['clean'], radio_run.bridge['faults']
    for faults0, faults1 in ((before.command_faults, during.command_faults),
                             (before.telemetry_faults, during.telemetry_faults)):
        frames = faults1.frames - faults0.frames
        dropped = faults1.dropped - faults0.dropped
        flipped = faults1.flipped - faults0.flipped
        assert frames >= FAULT_FRAMES                 # the fixture waited for them
        # (slack 3: a frame may pass between a snapshot and the change of the rates)
        assert binomial_ok(dropped, frames, DROP, 3)
        assert flipped > 0 and binomial_ok(flipped, frames - dropped, FLIP, 3)
    # Robot side: each injected fault is one lost command; flips are CRC errors (or two
    # malformed halves), never MAC errors, never accepted.
    tele = after.telemetry_faults
    cmd = after.command_faults
    d0, d1 = before.link, after.link
    injected = (cmd.dropped - before.command_faults.dropped +
                cmd.flipped - before.command_faults.flipped)
    flips = cmd.flipped - before.command_faults.flipped
    # (A gap longer than placement_ticks waits for the next SYNC: frames lost then are
    # counted as unsynced, not in frames_lost.)
    # Frames the robot received but did not accept (stale after a stall of this process,
    # or unplaced until the next SYNC) are counter gaps too.
    dropped = sum(d1[key] - d0[key] for key in ('stale', 'unsynced'))
    lost = d1['frames_lost'] - d0['frames_lost']
    assert abs(lost - injected - dropped) <= 2, (lost, injected, dropped)
    rejected = (d1['crc_errors'] + d1['malformed']) - (d0['crc_errors'] + d0['malformed'])
    assert flips - 2 <= rejected <= 2 * flips + 2
    assert d1['mac_errors'] == d0['mac_errors'] == 0 and d1['failsafe_trips'] == 0
    # ... and the same robot-side counters as the bridge publishes them, from the robot's
    # STATUS pages (the fixture waited for four after the faults ended, so they are final).
    assert bridge1['robot_crc_errors'] == d1['crc_errors'] > bridge0['robot_crc_errors']
    assert bridge1['robot_sequence_gaps'] == d1['sequence_gaps']
    assert bridge1['robot_watchdog_stops'] == after.watchdog_stops
    assert (bridge1['robot_mac_errors'], bridge1['robot_replays'],
            bridge1['robot_auth_mismatch']) == (0, 0, 0)
    assert bridge1['robot_epochs'] == 1 and bridge1['spoof_detected'] == 0
    # Noise is no attack: no rejection warning at any time of the run.
    assert not any('attack' in item[2] for item in radio_run.diagnostics)
    # Laptop side, from the bridge's own statistics (what /diagnostics carries).
    injected = (tele.dropped - before.telemetry_faults.dropped + tele.flipped -
                before.telemetry_faults.flipped +
                after.tx_frames_dropped - before.tx_frames_dropped)
    flips = tele.flipped - before.telemetry_faults.flipped
    assert abs((bridge1['frames_lost'] - bridge0['frames_lost']) - injected) <= 2
    rejected = (bridge1['crc_errors'] + bridge1['malformed']) - \
        (bridge0['crc_errors'] + bridge0['malformed'])
    assert flips - 2 <= rejected <= 2 * flips + 2
    assert bridge1['sequence_gaps'] > bridge0['sequence_gaps']


def test_stopping_the_controller_stops_the_robot_within_its_timeout(radio_run):
    stopped, later = radio_run.emulator['stopped'], radio_run.emulator['later']
    timeout = EmulatorSettings().command_timeout
    assert stopped.applied == (0.0, 0.0)
    # The bridge went stale (0.1 s) and streamed STOP frames, normally before the robot's
    # own watchdog (0.2 s) had to act (measured 0.12-0.14 s); if this process stalls the
    # watchdog may act first.  Either way: stopped within the robot's timeout of the
    # controller, up to one physics step of the emulator.
    assert stopped.last_stop_cause in ('stop frame', 'timeout')
    assert 0.0 < stopped.last_stop_at - radio_run.controller_stopped_at <= timeout + T
    assert stopped.stops == radio_run.emulator['faults'].stops + 1
    # Standing: only the unknown drift F + d moves it, never a command.
    assert later.applied == (0.0, 0.0) and later.stop_frames > stopped.stop_frames


STALL_WARNINGS = ('command input stale: streaming STOP', 'no valid telemetry for',
                  'no authenticated telemetry block for', 'the robot dropped')


def test_diagnostics_carry_the_link_statistics(radio_run):
    _, level, message, values = radio_run.diagnostics[-1]
    for key in ('frames_sent', 'telemetry_frames', 'status_frames', 'crc_errors',
                'sequence_gaps', 'frames_lost', 'bytes_out_per_s', 'bytes_in_per_s',
                'budget_bytes_per_s', 'load_out_pct', 'load_in_pct', 'telemetry_age_s',
                'connected', 'disconnections', 'robot_commands_accepted', 'robot_crc_errors',
                'robot_mac_errors', 'robot_replays', 'robot_auth_mismatch',
                'robot_sequence_gaps', 'robot_watchdog_stops', 'robot_status_age_s',
                'robot_rejections_recent', 'robot_epochs', 'robot_stale', 'robot_failsafe',
                'robot_failsafe_trips', 'blocks_verified', 'spoof_detected',
                'pose_implausible', 'epochs_adopted', 'verified_age_s'):
        assert key in values, key
    clean = [item for item in radio_run.diagnostics
             if radio_run.marks['start'] + 1.0 <= item[0] <= radio_run.marks['faults']]
    assert clean
    # A clean link is OK, and OK means what it says.  The only WARN a healthy link may show
    # is the one a stall of the test process itself causes (all nodes and the emulator share
    # one interpreter here; a loaded CI machine once held the command stream past
    # command_timeout = 0.1 s): stale command or telemetry, and then the values show it.
    # An ERROR, a load above the budget or a rejection never.
    timeout = next(spec.default for spec in SPECS if spec.name == 'telemetry_timeout')
    assert any(item[1] == DiagnosticStatus.OK for item in clean), clean
    for _, lvl, msg, vals in clean:
        age = float(vals['telemetry_age_s'])
        if lvl == DiagnosticStatus.OK:
            assert msg == 'link up' and 0.0 <= age <= timeout, (msg, vals)
            assert vals['sending_stop'] == 'False'
            continue
        assert lvl == DiagnosticStatus.WARN, (lvl, msg)
        parts = msg.split('; ')
        assert all(part.startswith(STALL_WARNINGS) for part in parts), msg
        assert any(p.startswith('no valid telemetry') for p in parts) == (age > timeout), msg
        assert any(p.startswith('command input') for p in parts) == (
            vals['sending_stop'] == 'True'), msg
    # End to end, in counts: over the clean phase the robot accepted what the bridge sent.
    # Its counters are those of its latest page 1 (once per 60 frames), so each end of the
    # window may lag by up to 60 frames and the few in flight.
    first, last = clean[0][3], clean[-1][3]
    accepted = _delta(first, last, 'robot_commands_accepted')
    sent = _delta(first, last, 'frames_sent')
    assert accepted > 0 and abs(accepted - sent) <= 2 * (60 + 5), (accepted, sent)
    assert _delta(first, last, 'robot_crc_errors') == 0
    # Gaps only where this process stalled (the robot drops commands more than 200 ms late).
    assert _delta(first, last, 'robot_sequence_gaps') <= _delta(first, last, 'robot_stale') + \
        _delta(first, last, 'robot_unsynced')
    # After the controller stopped: streaming STOP is reported.
    assert level == DiagnosticStatus.WARN and 'STOP' in message


def test_the_graph_sees_the_plant_topics(radio_run):
    topics = radio_run.topics
    assert 'geometry_msgs/msg/Vector3Stamped' in topics['/state']
    assert 'nav_msgs/msg/Odometry' in topics['/odom']
    assert 'geometry_msgs/msg/TwistStamped' in topics['/cmd_vel']
    odom = radio_run.odom[-1]
    assert odom.header.frame_id == 'odom' and odom.child_frame_id == 'base_link'
    theta = 2.0 * math.atan2(odom.pose.pose.orientation.z, odom.pose.pose.orientation.w)
    pose = radio_run.emulator['later'].pose
    assert abs(odom.pose.pose.position.x - pose[0]) < 0.05
    assert abs(theta - pose[2]) < 0.01
    assert odom.pose.covariance[0] > 0.0


def test_twist_input(link, make_bridge, probe, executor):  # noqa: F811
    make_bridge(link.path, cmd_vel_stamped=False)
    pub = probe.create_publisher(Twist, 'cmd_vel', QOS_DATA)
    wire = Wire(link)

    def publish():
        msg = Twist()
        msg.linear.x, msg.angular.z = 0.25, -0.5
        pub.publish(msg)
        wire.pump()

    _spin_for(executor, 1.0, publish)
    assert any((f.v, f.omega) == (0.25, -0.5) and not f.stop for f in wire.commands())
    assert has_topics(probe, {'/cmd_vel': 'geometry_msgs/msg/Twist'})


def test_control_input_is_converted_at_the_telemetry_heading(
        link, make_bridge, probe, executor):  # noqa: F811
    make_bridge(link.path, command_input='control')
    pub = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)
    states = []
    probe.create_subscription(Vector3Stamped, 'state', states.append, QOS_DATA)
    wire = Wire(link, heading=1.6)                     # beyond theta_limit_deg

    def publish():
        msg = Vector3Stamped()
        msg.vector.x, msg.vector.y = 0.3, 0.2          # chained u1, u2
        pub.publish(msg)
        wire.pump()

    assert spin_until(executor, lambda: (publish() or True) and len(wire.commands()) > 10)
    # No usable heading: u cannot be turned into (v, omega), so STOP.
    assert wire.commands() and all(f.stop for f in wire.commands())
    wire.heading = 0.5
    _spin_for(executor, 1.0, publish)
    moving = [f for f in wire.commands() if not f.stop]
    # v = u1 / cos(theta), omega = u2 cos^2(theta), to the 1 mm/s of the wire.
    assert moving
    assert moving[-1].v == pytest.approx(0.3 / math.cos(0.5), abs=0.0006)
    assert moving[-1].omega == pytest.approx(0.2 * math.cos(0.5) ** 2, abs=0.0006)
    # The state is the chained map of the telemetry pose (1, 2, 0.5): (x, tan theta, y).
    assert states and (states[-1].vector.x, states[-1].vector.z) == (1.0, 2.0)
    assert states[-1].vector.y == pytest.approx(math.tan(0.5), abs=1e-12)


def test_a_pyserial_url_works_as_the_port(make_bridge, probe, executor):  # noqa: F811
    # loop:// echoes what is written: the bridge reads its own HELLO frames back (no robot
    # announces an epoch), counts them as commands on its input and stays connected.
    node = make_bridge('loop://')
    CmdPublisher(probe, 0.2, 0.0)
    assert spin_until(executor, lambda: node.link_stats()['commands_on_input'] > 10)
    stats = node.link_stats()
    assert stats['connected'] and stats['disconnections'] == 0
    assert stats['frames_sent'] >= stats['commands_on_input'] and stats['crc_errors'] == 0
    assert stats['telemetry_frames'] == stats['status_frames'] == 0
    assert stats['hello_sent'] == stats['frames_sent'] and not stats['epoch_adopted']
    # No robot: no STATUS page, so the robot-side counters are unknown (-1), not zero.
    assert stats['robot_mac_errors'] == stats['robot_commands_accepted'] == -1
    assert stats['robot_status_age_s'] == -1.0
