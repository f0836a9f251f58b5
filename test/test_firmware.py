"""
The robot's C library (firmware/t3link, protocol v3) against the Python reference.

Everything is compiled once per test session with the system C compiler at
``-std=c99 -Wall -Wextra -Werror -pedantic`` (tools/firmware.py), plain and with
AddressSanitizer + UBSan; no compiler is a test failure with the reason, never a skip.
The C side is reached through ``t3link_cli`` (one request line, one answer line, doubles as
exact hex floats), so every comparison is of bytes and integers:

* every golden vector of docs/protocol.md, encoded by C, produced by the C robot link
  (ANNOUNCE at boot and over a block) and decoded by it as the document says;
* primitives (CRC, COBS, SHA-256, HMAC, fixed point) and whole frames (commands,
  telemetry, SEAL) against Python on random inputs;
* the C link and RobotLink side by side (``Twins``) behind a BridgeLink on a hostile
  channel (loss, outages, delay, replay, bit flips, truncation, forgeries and forgery
  bursts, garbage, the other mode's frames): the same frames sent, the same commands
  acted on, the same counters and state after every step, in both builds;
* the attacks of issue 13 that the robot defends against, replayed on the C link;
* the command watchdog; a long random-input loop over the link, plain and sanitized;
* the library's edges of issue 19 on the C side alone: FIPS 180-4 / RFC 4231 / RFC 8439
  vectors, the v3 key and epoch recipes, the MAC budget and STATUS page 4, the unsigned
  watchdog age, a failed init, no key in the link or in a simulated ATmega328P's RAM
  (simavr), stuck-rule epochs as subs, the two-slot boot counter cut at every byte;
* ``t3robot_host``, a robot built from the library with a simulated unicycle: its plant
  against the Python unicycle, its command line, in real time on a pty against a
  BridgeLink, and against the real serial_bridge node closing the loop of robot_chaotic
  (RMSE within the factor documented for the Python emulator).
"""

import contextlib
import hashlib
import hmac
import json
import os
from pathlib import Path
import random
import re
import shutil
import signal
import struct
import subprocess
import time
from typing import Dict, Iterator, List, Tuple
import warnings

import firmware                  # noqa: I100 (tools/, on the path through conftest)
from geometry_msgs.msg import TwistStamped, Vector3Stamped
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from ros_helpers import fresh_context, spin_until
from t3mpc_ros.core.plants import DriveLimiter, PlantSettings, UnicyclePlant
from t3mpc_ros.core.scenario import ClosedLoop
from t3mpc_ros.link import reference as p
from t3mpc_ros.link.ports import FdPort, PtyLink
from t3mpc_ros.nodes.common import QOS_DATA
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.serial_bridge import SerialBridgeNode
import test_serial_bridge as radio   # the radio closed loop's helpers and documented factor

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


# --------------------------------------------------------------------------------------------
# Build and the line protocol
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope='session')
def builds(tmp_path_factory) -> Dict[str, Dict[str, Path]]:
    """Compile the host programs once: {'plain': {...}, 'asan': {...}}."""
    out = tmp_path_factory.mktemp('firmware')
    try:
        return {'plain': firmware.build(out),
                'asan': firmware.build(out, firmware.SANITIZED, sanitize=True)}
    except firmware.FirmwareError as err:
        pytest.fail(str(err), pytrace=False)


class Cli:
    """A running t3link_cli: ask(line) returns its answer line."""

    def __init__(self, path: Path):
        self.proc = subprocess.Popen([str(path)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)

    def ask(self, *words) -> str:
        self.proc.stdin.write(' '.join(str(w) for w in words) + '\n')
        answer = self.proc.stdout.readline().rstrip('\n')
        assert answer and not answer.startswith('BAD'), (words, answer)
        return answer

    def close(self) -> None:
        self.proc.stdin.close()
        assert self.proc.wait(timeout=30) == 0     # a sanitizer finding exits non-zero


@pytest.fixture(scope='session', params=['plain', 'asan'])
def cli(request, builds):
    """Run the line protocol, in the plain and in the sanitizer build."""
    tool = Cli(builds[request.param]['t3link_cli'])
    yield tool
    tool.close()


@pytest.fixture(scope='session')
def plain_cli(builds):
    """Run the plain build only (for the many-sample comparisons of pure functions)."""
    tool = Cli(builds['plain']['t3link_cli'])
    yield tool
    tool.close()


def test_no_compiler_is_a_failure_that_says_what_to_do():
    with pytest.raises(firmware.FirmwareError, match='no C compiler found.*install one'):
        firmware.find_compiler({'PATH': '/nonexistent', 'CC': 'no-such-cc'})


def test_a_warning_fails_the_build(tmp_path):
    # -Werror is in force: a host program with an unused variable does not build.
    bad = firmware.HOST / 'zz_warning_probe.c'
    bad.write_text('int main(void) { int unused; return 0; }\n')
    try:
        with pytest.raises(firmware.FirmwareError, match='unused'):
            firmware.build(tmp_path, programs=['zz_warning_probe'])
    finally:
        bad.unlink()


# The order in which t3link_cli prints the C link's counters.
COUNTS = ('accepted', 'crc_errors', 'mac_errors', 'sequence_gaps', 'replays', 'stale',
          'auth_mismatch', 'watchdog_stops', 'unsynced', 'window_rejects', 'malformed',
          'failsafe_trips', 'bytes_in', 'overruns', 'hello', 'failsafe_held', 'frames_lost',
          'largest_gap', 'epochs', 'dropped')


class Epochs:
    """A random source that hands out given epochs (RobotLink's rng, and the C link's)."""

    def __init__(self, epochs):
        self.epochs = list(epochs)

    def randrange(self, low, high):
        value = self.epochs.pop(0)
        assert low <= value < high
        return value


class Link:
    """The C robot link behind a Cli: feed bytes, read the commands and counters."""

    def __init__(self, tool: Cli, key=KEY, epochs=(0x1A2B3C4D,),
                 timeout_ms: int = 200, robot_id: int = 0):
        self.tool = tool
        assert tool.ask('epochs', *epochs) == 'ok'
        answer = tool.ask('link', key.hex() if key else '-', int(key is not None), timeout_ms,
                          robot_id)
        assert answer == 'ok', answer
        self.counts: Dict[str, int] = {}
        self.buffered = 0

    def feed(self, data: bytes, now_ms: int = 0) -> List[tuple]:
        """Return the commands to act on: (counter, v mm/s, omega mrad/s, stop, echo, age)."""
        commands = []
        for start in range(0, max(len(data), 1), 4000):
            answer = self.tool.ask('feed', now_ms, data[start:start + 4000].hex() or '-')
            match = re.fullmatch(r'cmds=(\S+) counts=(\S+) buffered=(\d+)', answer)
            assert match, answer
            commands += [tuple(int(v) for v in item.split(':'))
                         for item in match.group(1).split(',') if item != '-']
            self.counts = dict(zip(COUNTS, (int(v) for v in match.group(2).split(','))))
            self.buffered = int(match.group(3))
        return commands

    def next_frame(self, pose=(0.0, 0.0, 0.0, 0.0, 0.0)) -> bytes:
        return bytes.fromhex(self.tool.ask('next', *(float(v).hex() for v in pose)))

    def state(self) -> Dict[str, int]:
        values = [int(v) for v in self.tool.ask('state').split()]
        return dict(zip(('epoch', 'tick', 'have_last', 'last', 'echo_counter', 'failsafe'),
                        values))


def as_tuple(command: p.Command) -> tuple:
    """Return a Python command in the C link's integer units."""
    return (command.counter, round(command.v * 1000), round(command.omega * 1000),
            int(command.stop), command.echo_tick, command.age_ticks)


class Twins:
    """The C link and a Python RobotLink with the same key and epochs, fed the same bytes."""

    def __init__(self, tool: Cli, key=KEY, epochs=(0x1A2B3C4D,)):
        self.c = Link(tool, key, epochs)
        self.python = p.RobotLink(key, key is not None, rng=Epochs(epochs))
        self.seen = set()       # counters that were non-zero at some point (epochs reset them)

    def feed(self, data: bytes) -> List[tuple]:
        ours = self.c.feed(data)
        theirs = [as_tuple(c) for c in self.python.feed(data)]
        assert ours == theirs
        assert self.c.counts == self.python.counts
        self.seen |= {name for name, value in self.c.counts.items() if value}
        assert self.c.buffered == self.python._reader.buffered
        return ours

    def next_frame(self, pose=(0.0, 0.0, 0.0, 0.0, 0.0)) -> bytes:
        frame = self.c.next_frame(pose)
        assert frame == self.python.next_frame(*pose)
        state = self.c.state()
        assert (state['epoch'], state['tick'], state['echo_counter'], state['failsafe']) == (
            self.python.epoch, self.python.tick, self.python.echo_counter,
            int(self.python.failsafe))
        assert (self.python.last_counter if self.python.last_counter is not None else -1) == (
            state['last'] if state['have_last'] else -1)
        return frame

    def advance(self, ticks: int) -> None:
        for _ in range(ticks):
            self.next_frame()


# --------------------------------------------------------------------------------------------
# Golden vectors (docs/protocol.md), both ways
# --------------------------------------------------------------------------------------------

EPOCH = 0x1A2B3C4D


def golden_vectors() -> Dict[str, bytes]:
    """Return the wire bytes of every labelled vector of the golden-vector section."""
    text = (ROOT / 'docs' / 'protocol.md').read_text()
    start = re.search(r'^## \d+\. Golden vectors', text, re.M).start()
    section = text[start:]
    section = section[:section.index('\n## ', 5)]
    vectors = {}
    for label, body in re.findall(r'\*\*\((\w)\)(.*?)(?=\*\*\(\w\)|\Z)', section, re.S):
        wire = re.search(r'wire:((?:\s+[0-9a-f]{2})+)', body)
        assert wire, label
        vectors[label] = bytes.fromhex(''.join(wire.group(1).split()))
    return vectors


def golden_bodies(tick: int, x0: float) -> bytes:
    """
    Return the nine telemetry bodies of a golden block as on the wire (encrypted).

    x = x0 + 0.010 i, y 0.5, theta 0.25, v 0.5, omega 0, ticks tick - 9 .. tick - 1 of
    EPOCH under KEY.
    """
    keys = p.LinkKeys(KEY)
    return b''.join(p.telemetry_cipher(p.telemetry_body((tick - 9 + i) & 0xFF, x0 + 0.01 * i,
                                                        0.5, 0.25, 0.5, 0.0),
                                       keys, EPOCH, tick - 9 + i) for i in range(9))


# The values each vector documents, as t3link_cli's encoders take them (robot_id last).
GOLDEN_COMMANDS = {'a': ('hello', 0x12345, 0, 0, 0, 0, 0, 0),
                   'b': ('sync', 0x12346, EPOCH, 773, 500, -250, 0, 0),
                   'c': ('normal', 0x12347, EPOCH, 774, 1234, 500, 0, 0),
                   'd': ('normal', 0x12348, EPOCH, 775, 0, 0, 1, 0),
                   'e': ('plain', 42, 0, 0, -100, 1000, 0, 0),
                   'j': ('sync', 0x12346, EPOCH, 773, 500, -250, 0, 7)}
# seq, x, y, theta, v, omega, then (key, epoch, tick) for an encrypted one
GOLDEN_TELEMETRY = {'f': ((7, 1.5, -2.25, 0.7854, 0.3, -0.5), ()),
                    'k': ((7, 1.5, -2.25, 0.7854, 0.3, -0.5), (KEY.hex(), EPOCH, 775))}
# tick, payload, bodies, echo counter, robot_id
GOLDEN_SEALS = {
    'g': (780, p.announce_payload(EPOCH, 780, 0x12346), golden_bodies(780, 1.0), 0x12346, 0),
    'h': (810, p.status_payload(1, {'accepted': 70000, 'crc_errors': 3, 'mac_errors': 7,
                                    'sequence_gaps': 5}), golden_bodies(810, 1.21), 0, 0),
    'i': (0, p.announce_payload(EPOCH, 0, 0), b'', 0, 0),
    'l': (790, p.status_payload(4, {'dropped': 40, 'overruns': 1, 'failsafe_held': 24,
                                    'hello': 6}), golden_bodies(790, 1.09), 0, 0),
    'm': (0, p.announce_payload(EPOCH, 0, 0), b'', 0, 7)}


def test_every_golden_vector_of_the_document_is_covered():
    assert sorted(golden_vectors()) == sorted(
        {**GOLDEN_COMMANDS, **GOLDEN_TELEMETRY, **GOLDEN_SEALS})


def test_golden_vectors_encode_in_c(cli):
    vectors = golden_vectors()
    for label, (kind, *args) in GOLDEN_COMMANDS.items():
        key = '-' if kind == 'plain' else KEY.hex()
        assert cli.ask('cmd', kind, key, *args) == vectors[label].hex(), label
    for label, ((seq, *values), crypt) in GOLDEN_TELEMETRY.items():
        assert cli.ask('tlm', seq, *(float(v).hex() for v in values), *crypt) == \
            vectors[label].hex(), label
    for label, (tick, payload, bodies, echo, robot_id) in GOLDEN_SEALS.items():
        assert cli.ask('seal', tick, payload.hex(), _hex(bodies), KEY.hex(), EPOCH, echo,
                       0, robot_id) == vectors[label].hex(), label


def test_golden_vectors_come_out_of_and_go_into_the_robot_link(cli):
    vectors = golden_vectors()
    link = Link(cli, KEY, epochs=(EPOCH,))
    # The first frame after a boot is the ANNOUNCE of (i); robot_id 7's is (m).
    assert link.next_frame() == vectors['i']
    # The HELLO of (a) sets the echo; the link's own ANNOUNCE at tick 780 over the golden
    # block is (g) (its echo counter is that of the SYNC (b) the robot gets later; here a
    # HELLO with that counter does it): the link encrypts its bodies as the vector's are.
    assert link.feed(vectors['a']) == [] and link.counts['hello'] == 1
    assert link.state()['echo_counter'] == 0x12345
    link.feed(bytes.fromhex(cli.ask('cmd', 'hello', KEY.hex(), 0x12346, 0, 0, 0, 0, 0)))
    for tick in range(1, 771):
        link.next_frame()
    for i in range(9):
        link.next_frame((1.0 + 0.01 * i, 0.5, 0.25, 0.5, 0.0))
    assert link.next_frame() == vectors['g']
    assert Link(cli, KEY, epochs=(EPOCH,), robot_id=7).next_frame() == vectors['m']
    # As the document says: a robot whose newest frame is tick 775, fed (b), (c), (d) within
    # that tick, accepts (b) and (c) and drops (d) (the MAC budget of 2 spent); after its
    # next frame it accepts (d) and rejects a second (d) as a replay; after one more (c) is
    # a MAC failure; one at tick 786 rejects (b) and (c) as stale.
    robot = Link(cli, KEY, epochs=(EPOCH,))
    for _ in range(776):
        robot.next_frame()
    assert robot.feed(vectors['b'] + vectors['c'] + vectors['d']) == [
        (0x12346, 500, -250, 0, 773, 2), (0x12347, 1234, 500, 0, 774, 1)]
    assert robot.counts['dropped'] == 1 and robot.counts['mac_errors'] == 0
    robot.next_frame()
    assert robot.feed(vectors['d'] + vectors['d']) == [(0x12348, 0, 0, 1, 775, 1)]
    robot.next_frame()
    assert robot.feed(vectors['c']) == []
    assert (robot.counts['replays'], robot.counts['mac_errors']) == (1, 1)
    late = Link(cli, KEY, epochs=(EPOCH,))
    for _ in range(787):
        late.next_frame()
    assert late.feed(vectors['b'] + vectors['c']) == [] and late.counts['stale'] == 2
    # robot_id 7 accepts (j) and counts (b) as a MAC failure; robot_id 0 the reverse.
    for robot_id, good, bad in ((7, 'j', 'b'), (0, 'b', 'j')):
        robot = Link(cli, KEY, epochs=(EPOCH,), robot_id=robot_id)
        for _ in range(776):
            robot.next_frame()
        assert robot.feed(vectors[bad] + vectors[good]) == [(0x12346, 500, -250, 0, 773, 2)]
        assert robot.counts['mac_errors'] == 1
    # Plain (e) at a robot without key; the robot's own frames on its input are malformed.
    plain = Link(cli, None, epochs=(EPOCH,))
    assert plain.feed(vectors['e']) == [(0, -100, 1000, 0, -1, 0)]
    assert plain.feed(vectors['f'] + vectors['g'] + vectors['h']) == []
    assert plain.counts['malformed'] == 3


# --------------------------------------------------------------------------------------------
# Primitives and frames against Python, on random inputs
# --------------------------------------------------------------------------------------------

def _hex(data: bytes) -> str:
    return data.hex() or '-'


def test_crc_cobs_sha_hmac_agree_with_python(plain_cli):
    rng = random.Random(1)
    assert int(plain_cli.ask('crc', b'123456789'.hex()), 16) == 0x29B1
    for n in list(range(0, 80)) + [200, 254]:
        # Zero bytes are frequent, so COBS sees every block structure.
        data = bytes(rng.choice((0, rng.randrange(256))) for _ in range(n))
        assert int(plain_cli.ask('crc', _hex(data)), 16) == p.crc16(data)
        assert plain_cli.ask('cobs', _hex(data)) == p.cobs_encode(data).hex()
        assert plain_cli.ask('uncobs', p.cobs_encode(data).hex()) == _hex(data)
    for bad in (b'', b'\x05\x11', b'\x02\x11\x00', b'\x03\x11'):
        with pytest.raises(ValueError):
            p.cobs_decode(bad)
        assert plain_cli.ask('uncobs', _hex(bad)) == 'ERR'
    for n in (0, 1, 55, 56, 63, 64, 65, 119, 120, 200, 1000):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert plain_cli.ask('sha', _hex(data)) == hashlib.sha256(data).hexdigest()
        for key_len in (1, 16, 32, 64):
            key = bytes(rng.randrange(256) for _ in range(key_len))
            assert plain_cli.ask('hmac', key.hex(), _hex(data)) == hmac.digest(
                key, data, 'sha256').hex()


SCALES = ((1000.0, 32767), (100.0, 127), (40.0, 127))


def test_fixed_point_rounds_and_saturates_as_python(plain_cli):
    rng = random.Random(2)
    values = [0.0, -0.0, 0.0025, -0.0025, 0.0004, 40.0, -40.0, 1e300, -1e300, 32.7675,
              32.7665, -32.7675, 1.275, 1.27, 3.175, 3.1875, 5e-324, 0.49999999999999994,
              -0.49999999999999994, 0.004999999999999999, 0.005]
    values += [rng.uniform(-40.0, 40.0) for _ in range(300)]
    values += [(k + 0.5) / scale for k in range(-300, 300, 7) for scale, _ in SCALES]
    for value in values:
        for scale, limit in SCALES + ((1.0, 32767),):
            code, saturated = p.to_fixed(value, scale, limit)
            assert plain_cli.ask('fixed', value.hex(), scale.hex(), limit) == '{} {}'.format(
                code, int(saturated)), (value, scale)


def test_non_finite_values_never_reach_the_wire(plain_cli):
    # Python refuses to encode them; the robot cannot raise, so it sends 0 with SATURATED
    # (a pose the bridge does not publish) and clamps infinities.
    assert plain_cli.ask('fixed', 'nan', 1000.0.hex(), 32767) == '0 1'
    assert plain_cli.ask('fixed', 'inf', 1000.0.hex(), 32767) == '32767 1'
    assert plain_cli.ask('fixed', '-inf', 100.0.hex(), 127) == '-127 1'
    assert plain_cli.ask('pose', 0.0.hex(), 0.0.hex(), 'nan', 0.0.hex(), 0.0.hex()) == \
        '0 0 0 0 0 1'
    wire = bytes.fromhex(plain_cli.ask('tlm', 3, 'nan', 0.0.hex(), 0.0.hex(), 0.0.hex(),
                                       0.0.hex()))
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    frame, = p.FrameReader(64, counts).feed(wire)
    assert frame.saturated and frame.x == 0.0


def test_telemetry_and_seal_frames_agree_with_python(plain_cli):
    rng = random.Random(3)
    for _ in range(300):
        seq = rng.randrange(256)
        pose = (rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-20, 20),
                rng.uniform(-1.5, 1.5), rng.uniform(-4, 4))
        if rng.random() < 0.5:
            pose = tuple(round(v, rng.randrange(4)) for v in pose)    # ties and zeros
        assert plain_cli.ask('tlm', seq, *(v.hex() for v in pose)) == \
            p.telemetry_frame(seq, *pose).hex(), pose
        key = bytes(rng.randrange(256) for _ in range(rng.randrange(16, 65)))
        epoch, tick = rng.randrange(1, 2 ** 32), rng.randrange(p.TICK_LIMIT)
        assert plain_cli.ask('tlm', tick & 0xFF, *(v.hex() for v in pose), key.hex(), epoch,
                             tick) == p.telemetry_frame(tick & 0xFF, *pose, key=key,
                                                        epoch=epoch, tick=tick).hex(), pose
        tick = 10 * rng.randrange(p.TICK_LIMIT // 10)
        payload = bytes(rng.randrange(256) for _ in range(7))
        bodies = [bytes(rng.randrange(256) for _ in range(10)) for _ in range(9 if tick else 0)]
        key = bytes(rng.randrange(256) for _ in range(rng.randrange(16, 65)))
        epoch, echo = rng.randrange(1, 2 ** 32), rng.randrange(2 ** 32)
        failsafe, robot_id = rng.random() < 0.5, rng.randrange(2 ** 16)
        for k in (key, None):
            assert plain_cli.ask('seal', tick, payload.hex(), _hex(b''.join(bodies)),
                                 k.hex() if k else '-', epoch, echo, int(failsafe),
                                 robot_id) == \
                p.seal_frame(tick, payload, bodies, key=k, epoch=epoch, echo_counter=echo,
                             failsafe=failsafe, robot_id=robot_id).hex()


def test_command_frames_agree_with_python(plain_cli):
    rng = random.Random(4)
    kinds = {'normal': p.CommandKind.NORMAL, 'sync': p.CommandKind.SYNC,
             'hello': p.CommandKind.HELLO, 'plain': p.CommandKind.PLAIN}
    for _ in range(300):
        kind = rng.choice(sorted(kinds))
        counter, epoch = rng.randrange(1, 2 ** 32), rng.randrange(1, 2 ** 32)
        echo, stop = rng.randrange(p.TICK_LIMIT), rng.random() < 0.2
        v, w = rng.randrange(-32767, 32768), rng.randrange(-32767, 32768)
        key = None if kind == 'plain' else KEY
        robot_id = rng.randrange(2 ** 16)
        assert plain_cli.ask('cmd', kind, key.hex() if key else '-', counter, epoch, echo, v,
                             w, int(stop), robot_id) == p.command_frame(
            kinds[kind], v / 1000, w / 1000, counter=counter, key=key, epoch=epoch,
            echo_tick=echo, stop=stop, robot_id=robot_id).hex()


# --------------------------------------------------------------------------------------------
# The C link against RobotLink: genuine sessions, a hostile channel, the attacks of issue 13
# --------------------------------------------------------------------------------------------

def forged(body: bytes, rng: random.Random) -> bytes:
    """Return the wire frame of ``body`` with a random MAC and a right CRC (a forgery)."""
    raw = body + rng.randbytes(4)
    return b'\x00' + p.cobs_encode(raw + struct.pack('<H', p.crc16(raw))) + b'\x00'


def hostile_session(twins: Twins, rng: random.Random, cycles: int, key=KEY) -> Dict[str, int]:
    """
    Run a BridgeLink against the twins through a hostile channel; return what it did.

    Per cycle the robot sends its frame (the twins' frames must be equal) and the bridge its
    command; the channel delivers the command (or drops it, or delays it, or replays an
    older one, flips bits, cuts it short, forges a MAC, adds garbage or the other mode's
    frame) and, now and then, an outage of 20-40 cycles or a burst of forgeries (two per
    cycle for four cycles: the robot's MAC budget) that trips the fail-safe.  The twins
    compare commands, counters and state after every step.
    """
    bridge = p.BridgeLink(key, key is not None)
    other = p.BridgeLink(None if key else KEY, key is None)
    sent: List[bytes] = []
    delayed: List[bytes] = []
    done = dict.fromkeys(('accepted', 'outages', 'forgery_bursts'), 0)
    outage = burst = 0
    for k in range(cycles):
        bridge.feed(twins.next_frame((0.5 + 0.001 * k, 0.25, 0.1, 0.3, -0.2)))
        frame = bridge.command(rng.uniform(-1, 1), rng.uniform(-2, 2), rng.random() < 0.05)
        if frame is None:
            continue
        sent.append(frame)
        if outage:
            outage -= 1
            continue
        if burst:
            # A forgery burst goes on: two forged copies of the genuine body in front of it
            # (the robot's MAC budget of 2 spent on them: the genuine frame is dropped).
            burst -= 1
            body = p.cobs_decode(frame[1:-1])[:-6]
            done['accepted'] += len(twins.feed(forged(body, rng) + forged(body, rng) + frame))
            continue
        op = rng.random()
        if op < 0.6:
            piece = frame
        elif op < 0.62:
            outage = rng.randrange(20, 40)
            done['outages'] += 1
            continue
        elif op < 0.66:
            delayed.append(frame)
            piece = b''
        elif op < 0.7 and delayed:
            piece = delayed.pop(0)
        elif op < 0.72:
            piece = rng.choice(sent[-60:])
        elif op < 0.74:
            piece = frame + frame                               # a duplicate
        elif op < 0.78:
            flipped = bytearray(frame)
            for _ in range(rng.randrange(1, 4)):
                flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
            piece = bytes(flipped)
        elif op < 0.8:
            piece = frame[:rng.randrange(1, len(frame))]
        elif op < 0.83:
            piece = forged(p.cobs_decode(frame[1:-1])[:-6], rng)    # the genuine body
        elif op < 0.835:
            body = p.cobs_decode(frame[1:-1])[:-6]
            piece = forged(body, rng) + forged(body, rng)          # a forgery burst: 4 ticks
            burst = 3
            done['forgery_bursts'] += 1
        elif op < 0.86:
            piece = other.command(0.2, 0.2) or b''
        elif op < 0.93:
            piece = bytes(rng.choice((0, rng.randrange(256))) for _ in range(
                rng.randrange(1, 40))) + frame
        else:
            piece = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(60, 140))) + frame
        done['accepted'] += len(twins.feed(piece))
    return done


@pytest.mark.parametrize('seed', [21, 22, 23])
def test_the_c_link_is_robotlink_on_a_hostile_channel(cli, seed):
    rng = random.Random(seed)
    twins = Twins(cli, KEY, epochs=[rng.randrange(1, 2 ** 32) for _ in range(8)])
    done = hostile_session(twins, rng, 1000)
    # Every path was taken: genuine commands acted on, each kind of rejection counted.
    assert done['accepted'] > 100 and done['outages'] and done['forgery_bursts']
    assert {'crc_errors', 'mac_errors', 'replays', 'stale', 'unsynced', 'malformed',
            'overruns', 'auth_mismatch', 'sequence_gaps', 'hello', 'failsafe_trips',
            'failsafe_held'} <= twins.seen, twins.seen


def test_the_c_link_is_robotlink_without_authentication(cli):
    rng = random.Random(31)
    twins = Twins(cli, None, epochs=[7])
    done = hostile_session(twins, rng, 1200, key=None)
    assert done['accepted'] > 300
    assert {'replays', 'auth_mismatch', 'sequence_gaps', 'crc_errors'} <= twins.seen


def genuine_session(twins: Twins, cycles: int, bridge=None, tap=None) -> p.BridgeLink:
    """Run a BridgeLink against the twins on a clean channel, one frame each way per cycle."""
    bridge = bridge or p.BridgeLink(KEY)
    for _ in range(cycles):
        bridge.feed(twins.next_frame((1.0, 0.5, 0.1, 0.05, 0.0)))
        frame = bridge.command(0.3, 0.1)
        if frame is not None:
            if tap is not None:
                tap.append(frame)
            twins.feed(frame)
    return bridge


# The attacks of issue 13 that concern the robot, against the C link (and, through the
# twins, with exactly RobotLink's outcome and counters).

def test_attack_replay_after_reboot_is_rejected(cli):
    recorded: List[bytes] = []
    genuine_session(Twins(cli, KEY, epochs=[0x11111111]), 300, tap=recorded)
    for wait in (0, 5, 11):
        twins = Twins(cli, KEY, epochs=[0x22222222 + wait])       # the robot rebooted
        twins.advance(30 + wait)
        accepted = []
        for frame in recorded:
            accepted += twins.feed(frame)
            twins.next_frame()
        counts = twins.python.counts
        assert accepted == [] and counts['accepted'] == 0
        assert counts['mac_errors'] + counts['stale'] + counts['unsynced'] + \
            counts['hello'] == len(recorded)


def test_attack_jam_and_replay_later_is_stale(cli):
    twins = Twins(cli, KEY, epochs=[0x33333333])
    bridge = genuine_session(twins, 300)
    jammed = []
    for _ in range(50):                   # the robot never gets these
        jammed.append(bridge.command(0.5, 0.0))
        bridge.feed(twins.next_frame())
    twins.advance(11)                     # played back 220 ms later, everything else jammed
    accepted = []
    for frame in jammed:
        accepted += twins.feed(frame)
        twins.next_frame()
    counts = twins.python.counts
    assert accepted == []
    assert counts['stale'] + counts['mac_errors'] + counts['unsynced'] >= len(jammed)


def synced_at(cli: Cli, tick: int, counter: int, v: float = 0.0) -> Twins:
    """Return twins in EPOCH whose newest frame is ``tick`` and that accepted a SYNC."""
    twins = Twins(cli, KEY, epochs=[EPOCH, 0x44444444])
    twins.advance(tick + 1)
    assert len(twins.feed(p.command_frame(p.CommandKind.SYNC, v, 0, counter=counter, key=KEY,
                                          epoch=EPOCH, echo_tick=tick))) == 1
    return twins


def test_attack_forged_sync_cannot_lock_out(cli):
    # (Two candidates per tick: within the MAC budget, each is checked.)
    twins = synced_at(cli, 50, 1000)
    rng = random.Random(2)
    K = p.CommandKind
    far = p.command_frame(K.SYNC, 0, 0, counter=0xFFFFFFFF, key=KEY, epoch=EPOCH, echo_tick=50)
    for k in range(5):
        if k % 2 == 0:
            twins.next_frame()
        assert twins.feed(forged(struct.pack('<BIBhh', 0xCA, 0xFFFFFFFF, 0xF2, 0, 0),
                                 rng)) == []
    assert twins.python.counts['mac_errors'] == 5
    assert twins.feed(far) == [] and twins.python.counts['window_rejects'] == 1
    follow = p.command_frame(K.NORMAL, 0.2, 0, counter=1001, key=KEY, epoch=EPOCH,
                             echo_tick=50)
    twins.next_frame()
    assert [c[0] for c in twins.feed(follow)] == [1001]


def test_attack_forgery_trips_the_failsafe_and_the_genuine_stream_releases_it(cli):
    twins = synced_at(cli, 60, 100, v=0.3)
    K = p.CommandKind
    rng = random.Random(7)
    for k in range(8):                    # two per tick: the MAC budget
        if k % 2 == 0:
            twins.next_frame()
        twins.feed(forged(struct.pack('<BBhh', 0xC8, (101 & 15) << 4 | (60 & 15), 1000, 0),
                          rng))
    assert twins.python.counts['mac_errors'] == 8 and twins.python.counts['dropped'] == 0
    assert twins.c.state()['failsafe'] == 1 and twins.c.counts['failsafe_trips'] == 1
    accepted = []
    for counter in range(101, 131):
        # The bridge's stream, a SYNC first (the forgeries, spread over the ticks of the
        # MAC budget, leave NORMAL frames unplaceable until one).
        twins.next_frame()
        accepted += twins.feed(p.command_frame(K.SYNC if counter == 101 else K.NORMAL, 0.3,
                                               0, counter=counter, key=KEY, epoch=EPOCH,
                                               echo_tick=twins.python.tick - 2))
    assert twins.c.state()['failsafe'] == 0 and twins.c.counts['failsafe_held'] == 24
    assert [c[0] for c in accepted] == list(range(125, 131))


def test_stuck_syncs_start_a_new_epoch(cli):
    twins = synced_at(cli, 50, 5000)
    for counter in (10, 26, 42):            # a key holder's counter that went back
        twins.next_frame()
        twins.feed(p.command_frame(p.CommandKind.SYNC, 0, 0, counter=counter, key=KEY,
                                   epoch=EPOCH, echo_tick=50))
    assert twins.c.state()['epoch'] == 0x44444444 and twins.c.state()['tick'] == 0


# --------------------------------------------------------------------------------------------
# The command watchdog
# --------------------------------------------------------------------------------------------

def test_the_watchdog_stops_the_robot_after_its_timeout(cli):
    link = Link(cli, KEY, epochs=(EPOCH,), timeout_ms=200)
    for _ in range(5):
        link.next_frame()
    K = p.CommandKind
    counter = iter(range(1, 100))

    def command(v, stop=False, kind=K.NORMAL):
        link.next_frame()                   # one command per tick (the MAC budget)
        return p.command_frame(kind, v, -0.1, counter=next(counter), key=KEY, epoch=EPOCH,
                               echo_tick=link.state()['tick'] - 1, stop=stop)

    assert cli.ask('drive', 0) == '0 0 0 0'                 # nothing received: standing
    assert link.feed(command(0.3, kind=K.SYNC), now_ms=1000)
    assert cli.ask('drive', 1000) == '1 300 -100 0'
    assert cli.ask('drive', 1200) == '1 300 -100 0'          # 200 ms old: still fresh
    assert cli.ask('drive', 1201) == '0 0 0 1'               # older: the watchdog stops it
    assert cli.ask('drive', 1250) == '0 0 0 1'               # counted once
    link.feed(command(0.2), now_ms=1300)
    assert cli.ask('drive', 1310) == '1 200 -100 1'
    link.feed(command(0.2, stop=True), now_ms=1320)
    assert cli.ask('drive', 1330) == '0 0 0 1'               # a STOP frame is no timeout
    # Across the wrap of the millisecond clock (49.7 days).
    link.feed(command(0.1), now_ms=2 ** 32 - 50)
    assert cli.ask('drive', 49) == '1 100 -100 1'
    assert cli.ask('drive', 151) == '0 0 0 2'
    assert link.feed(b'') == [] and link.counts['watchdog_stops'] == 2


# --------------------------------------------------------------------------------------------
# Issue 19: the library's primitives, safety edges and work bound (the C side alone)
# --------------------------------------------------------------------------------------------

def test_sha256_and_hmac_meet_fips_180_4_and_rfc_4231(plain_cli):
    # FIPS 180-4 (the NIST examples) and RFC 4231 test cases 1-4 and 5 (truncated), whose
    # keys the expansion takes (1..64 bytes).
    assert plain_cli.ask('sha', b'abc'.hex()) == (
        'ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad')
    assert plain_cli.ask('sha', b'abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq'
                         .hex()) == (
        '248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1')
    cases = [(b'\x0b' * 20, b'Hi There',
              'b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7'),
             (b'Jefe', b'what do ya want for nothing?',
              '5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843'),
             (b'\xaa' * 20, b'\xdd' * 50,
              '773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe'),
             (bytes(range(1, 26)), b'\xcd' * 50,
              '82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b')]
    for key, message, mac in cases:
        assert plain_cli.ask('hmac', key.hex(), message.hex()) == mac
    assert plain_cli.ask('hmac', (b'\x0c' * 20).hex(), b'Test With Truncation'.hex())[:32] == \
        'a3b6167473100ee06e0c796c2955552b'


def test_chacha20_meets_rfc_8439(plain_cli):
    # RFC 8439 section 2.3.2: key 00..1f, counter 1, nonce 000000090000004a00000000.
    assert plain_cli.ask('chacha', bytes(range(32)).hex(), 1, '000000090000004a00000000') == (
        '10f1e7e4d13b5915500fdd1fa32071c4c7d1f4c733c068030422aa9ac3d46c4e'
        'd2826446079faa0914c2d705d98b02a2b5129cd1de164eb9cbd083e8a2503c4e')


def test_keys_and_epochs_are_the_v3_recipes(plain_cli):
    # v3-spec sections 3, 4, 6, computed here with the standard library's HMAC.
    def mac(key, message):
        return hmac.digest(key, message, 'sha256')

    assert plain_cli.ask('cipherkey', KEY.hex(), 'C') == mac(KEY, b'KC').hex()
    assert plain_cli.ask('cipherkey', KEY.hex(), 'T') == mac(KEY, b'KT').hex()
    for robot_id in (0, 1, 7, 65535):
        assert plain_cli.ask('robotkey', KEY.hex(), robot_id) == mac(
            KEY, b'I' + struct.pack('<H', robot_id)).hex()
    entropy = bytes.fromhex('0123456789abcdef')
    for robot_id, boots, sub in ((0, 0, 0), (1, 1, 0), (1, 1, 1), (3, 2 ** 32 - 1, 65535)):
        expected = struct.unpack('<I', mac(KEY, b'E' + struct.pack(
            '<HIH', robot_id, boots, sub) + entropy)[:4])[0] or 1
        assert int(plain_cli.ask('epoch', KEY.hex(), robot_id, boots, sub,
                                 entropy.hex())) == expected


def c_command(tool: Cli, kind: str, counter: int, echo: int, v: int = 0, w: int = 0,
              stop: bool = False, epoch: int = EPOCH, key: bytes = KEY,
              robot_id: int = 0) -> bytes:
    """Return a command frame made by the C encoder (v3)."""
    return bytes.fromhex(tool.ask('cmd', kind, key.hex() if key else '-', counter, epoch,
                                  echo, v, w, int(stop), robot_id))


def unframe(wire: bytes) -> bytes:
    """Return the raw bytes (CRC checked and removed) of one delimited frame."""
    raw = p.cobs_decode(wire[1:-1])
    assert struct.unpack('<H', raw[-2:])[0] == p.crc16(raw[:-2])
    return raw[:-2]


def test_command_values_cross_the_air_encrypted_then_maced(plain_cli):
    # v3-spec section 4: the 4 value bytes of NORMAL and SYNC XORed with bytes
    # 4 (c mod 16) .. + 3 of ChaCha20 block c >> 4 under K_cmd, zero nonce; the MAC over the
    # bytes as sent.  HELLO and PLAIN stay in clear.
    k_cmd = hmac.digest(KEY, b'KC', 'sha256').hex()
    for kind, counter, at in (('normal', 5, 2), ('normal', 37, 2), ('sync', 0x12346, 6)):
        raw = unframe(c_command(plain_cli, kind, counter, 3, 1234, -500, robot_id=2))
        stream = bytes.fromhex(plain_cli.ask('chacha', k_cmd, counter >> 4, '00' * 12))
        pad = stream[4 * (counter % 16):4 * (counter % 16) + 4]
        assert bytes(a ^ b for a, b in zip(raw[at:at + 4], pad)) == struct.pack('<hh', 1234,
                                                                                -500)
        prefix = b'C' + struct.pack('<HIII', 2, EPOCH, counter, 3 if kind == 'normal' else 3)
        assert raw[-4:] == hmac.digest(KEY, prefix + raw[:-4], 'sha256')[:4]
    hello = unframe(c_command(plain_cli, 'hello', 9, 0))
    assert hello[6:10] == bytes(4) and hello[0] == 0xCF
    plain = unframe(c_command(plain_cli, 'plain', 9, 0, 100, -100, key=None))
    assert plain[0] == 0xC0 and plain[2:6] == struct.pack('<hh', 100, -100)


def synced_c_link(tool: Cli, tick: int = 20, counter: int = 100, epochs=(EPOCH, 0x5555)):
    """Return a C link whose newest frame is ``tick``, synced at ``counter`` (next tick)."""
    link = Link(tool, KEY, epochs=epochs)
    for _ in range(tick + 1):
        link.next_frame()
    assert len(link.feed(c_command(tool, 'sync', counter, tick, 300))) == 1
    link.next_frame()
    return link


def test_the_mac_budget_checks_cheap_things_first_and_drops_the_rest(cli):
    """
    v3-spec section 5: at most T3_MAC_BUDGET = 2 MAC computations per tick.

    Before v3 every CRC-valid forgery cost a MAC (two SHA-256 compressions, 391,000 cycles
    on the chip), without bound: a flood froze the robot's loop (issue 19 point 2).
    """
    link = synced_c_link(cli)
    tick = 21
    rng = random.Random(5)

    def forgery(counter):
        raw = bytes([0xC8, (counter & 15) << 4 | (tick & 15)]) + rng.randbytes(8)
        return b'\x00' + bytes.fromhex(cli.ask('cobs', (raw + struct.pack(
            '<H', p.crc16(raw))).hex())) + b'\x00'

    # Three forgeries and a genuine command in one tick: two MACs fail, the third forgery
    # and the genuine command are dropped unchecked (no state change, no fail-safe count).
    assert link.feed(b''.join(forgery(101) for _ in range(3)) +
                     c_command(cli, 'normal', 101, tick, 200)) == []
    assert (link.counts['mac_errors'], link.counts['dropped']) == (2, 2)
    # Cheap rejections cost nothing: five stale frames, then the genuine one is checked.
    link.next_frame()
    tick += 1
    stale = c_command(cli, 'normal', 102, (tick - 12) & 15)
    got = link.feed(stale * 5 + c_command(cli, 'normal', 102, tick, 250))
    assert [c[:2] for c in got] == [(102, 250)]
    assert link.counts['stale'] == 5 and link.counts['dropped'] == 2
    # A HELLO takes from the budget as well.
    link.next_frame()
    hello = c_command(cli, 'hello', 500, 0)
    assert link.feed(hello * 3) == [] and link.counts['hello'] == 2
    assert link.counts['dropped'] == 3 and link.state()['failsafe'] == 0


def test_status_page_4_reports_dropped_overruns_held_and_hello(cli):
    link = synced_c_link(cli)
    link.feed(c_command(cli, 'hello', 7, 0) * 3 + bytes(range(1, 100)) + b'\x00')
    counts = link.counts
    assert (counts['dropped'], counts['overruns'], counts['hello']) == (1, 1, 2)
    while link.state()['tick'] != 70:                  # block 7: STATUS page 1 + 3 = 4
        link.next_frame()
    raw = unframe(link.next_frame())
    assert raw[0] == 0xE4 and raw[1] == 70
    a, b, d, e = struct.unpack('<HHHB', raw[2:9])
    assert (a ^ 0xFFFF, b ^ 0xFFFF, d ^ 0xFFFF, e ^ 0xFF) == (
        counts['dropped'], counts['overruns'], counts['failsafe_held'], counts['hello'])


def test_the_watchdog_age_is_unsigned_at_2_31_and_at_the_wrap(cli):
    """
    Issue 19 point 3: the command watchdog never un-expires.

    On the old code the age was a signed 32-bit difference: 2^31 ms after the last command
    it read as -2^31 (fresh), and t3_link_drive answered 1 with the old command again.
    """
    link = Link(cli, KEY, epochs=(EPOCH,), timeout_ms=200)
    for _ in range(5):
        link.next_frame()
    assert link.feed(c_command(cli, 'sync', 1, 4, 300, -100), now_ms=1000)
    assert cli.ask('drive', 1100) == '1 300 -100 0'
    assert cli.ask('drive', 1000 + 2 ** 31) == '0 0 0 1'
    assert cli.ask('drive', 1000 + 2 ** 31 + 1) == '0 0 0 1'
    assert cli.ask('drive', (1000 + 2 ** 32 - 1) % 2 ** 32) == '0 0 0 1'
    assert cli.ask('drive', 999) == '0 0 0 1'       # before the arrival: 2^32 - 1 ms old
    # Across the wrap of the millisecond clock (49.7 days): fresh for 200 ms, then stopped.
    link.next_frame()
    assert link.feed(c_command(cli, 'normal', 2, 5, 100, -100), now_ms=2 ** 32 - 50)
    assert cli.ask('drive', 2 ** 32 - 1) == '1 100 -100 1'
    assert cli.ask('drive', 149) == '1 100 -100 1'
    assert cli.ask('drive', 151) == '0 0 0 2'


@pytest.mark.parametrize('key, auth', [(bytes(8), 1), (None, 1), (KEY, 0), (bytes(65), 1)])
def test_a_failed_init_accepts_nothing_and_never_drives(cli, key, auth):
    """
    Issue 19 point 4: an init that fails leaves a link that accepts nothing.

    On the old code t3_link_init with an 8-byte key returned -1 and left an
    unauthenticated link: a PLAIN command was accepted and drove.
    """
    assert cli.ask('epochs', EPOCH) == 'ok'
    assert cli.ask('link', key.hex() if key else '-', auth, 200) == 'ERR'
    for _ in range(3):
        frame = bytes.fromhex(cli.ask('next', *(0.0.hex(),) * 5))
    answer = cli.ask('feed', 0, (c_command(cli, 'plain', 1, 0, 300, key=None) +
                                 c_command(cli, 'sync', 5, 1, 300)).hex())
    assert answer.startswith('cmds=- ')
    assert cli.ask('drive', 10) == '0 0 0 0'
    # It still sends its stream (no MAC), and every SEAL says FAILSAFE.
    assert unframe(frame)[0] == 0xD0
    for _ in range(8):                                  # up to tick 10, a SEAL
        frame = bytes.fromhex(cli.ask('next', *(0.0.hex(),) * 5))
    assert unframe(frame)[0] & 0xF8 == 0xE8 and unframe(frame)[-4:] == bytes(4)


def key_windows(key: bytes, width: int = 8):
    """Yield every ``width``-byte window of the key and of its two HMAC pad blocks."""
    for pad in (0x00, 0x36, 0x5C):
        padded = bytes(b ^ pad for b in key)
        for at in range(len(key) - width + 1):
            yield padded[at:at + width]


def test_the_link_keeps_no_raw_key(cli):
    # v3-spec section 7: after init only the pad states and the two ChaCha20 keys.
    Link(cli, KEY)
    state = bytes.fromhex(cli.ask('linkbytes'))
    assert not [w for w in key_windows(KEY) if w in state]
    for derived in (hmac.digest(KEY, b'KC', 'sha256'), hmac.digest(KEY, b'KT', 'sha256')):
        assert derived in state


AVR_TOOLS = 'apt-get install -y gcc-avr avr-libc simavr'


def avr_program(name: str, directory: Path, defines: Tuple[str, ...] = ()) -> Path:
    """Compile firmware/host/<name>.c with the library for the ATmega328P (strict)."""
    if shutil.which('avr-gcc') is None or shutil.which('simavr') is None:
        pytest.fail('avr-gcc and simavr are needed for this test: ' + AVR_TOOLS,
                    pytrace=False)
    elf = directory / (name + ''.join(defines) + '.elf')
    sources = [firmware.HOST / (name + '.c')] + firmware.library_sources()
    result = subprocess.run(
        ['avr-gcc'] + firmware.AVR_FLAGS + firmware.STRICT + list(defines) +
        ['-I', str(firmware.LIBRARY)] +
        [str(source) for source in sources] + ['-lm', '-o', str(elf)],
        capture_output=True, text=True, cwd=directory)
    assert result.returncode == 0, result.stderr
    return elf


def chip_output(elf: Path) -> str:
    """Run an ELF in simavr (ATmega328P, 16 MHz); return its UART text without colours."""
    result = subprocess.run(['simavr', '-m', 'atmega328p', '-f', '16000000', str(elf)],
                            capture_output=True, text=True, timeout=300)
    return re.sub(r'\x1b\[[0-9;]*m', '', result.stdout + result.stderr)


def run_on_chip(elf: Path) -> Dict[str, int]:
    """Run an ELF in simavr; return its "NAME VALUE" lines."""
    return {name: int(value)
            for name, value in re.findall(r'^(\w+) (\d+)\.?$', chip_output(elf), re.M)}


def test_no_key_is_left_in_the_chips_ram(tmp_path):
    """
    Issue 19 point 6: the key wipe survives the optimiser; no raw key in RAM after init.

    On the old code avr-gcc removed the memset of pad_state's block (a dead store), so the
    key ^ opad block stayed on the stack: this scan of the ATmega328P's RAM found 25 of
    its 8-byte windows after t3_hmac_init (hmac_hits 25).
    """
    found = run_on_chip(avr_program('t3_avr_secrets', tmp_path))
    assert found == {'hmac_hits': 0, 'link_hits': 0, 'init': 1, 'wiped': 1}


@pytest.mark.parametrize('defines', [(), ('-DT3_SHA256_PORTABLE',)],
                         ids=['assembly', 'portable-c'])
def test_the_chips_sha256_is_hashlibs_in_both_builds(tmp_path, defines):
    """
    The AVR build's compression (t3_sha256_avr.S, or the C one with T3_SHA256_PORTABLE).

    Every length from 0 to 130 bytes (one, two and three blocks, each padding case),
    hashed and HMACed on the simulated chip, byte for byte as Python's hashlib and hmac.
    """
    text = chip_output(avr_program('t3_avr_vectors', tmp_path, defines))
    digests = {(kind, int(length)): digest for kind, length, digest in
               re.findall(r'^(sha|hmac) (\d+) ([0-9a-f]{64})', text, re.M)}
    assert len(digests) == 2 * 131 and re.search(r'^vectors 262', text, re.M)
    key = bytes(range(32))
    for (kind, length), digest in digests.items():
        message = bytes((7 * i + length) % 256 for i in range(length))
        want = (hashlib.sha256(message) if kind == 'sha' else
                hmac.new(key, message, 'sha256')).hexdigest()
        assert digest == want, (kind, length)


def test_the_primitives_fit_the_chip(tmp_path):
    # The cycle counts of t3_avr_bench (exact and repeatable in simavr); the link-level
    # budgets (per frame, per tick, under floods) are tools/firmware.py cycles'.  The
    # assembly compression measured 21,366 cycles per block and 44,246 per HMAC of a SYNC
    # (the C one: 32,039 and 65,512): issue 19's aim of 50,000 per HMAC, with margin.
    cycles = run_on_chip(avr_program('t3_avr_bench', tmp_path))
    assert 160000 <= cycles['delay_10ms'] <= 160200              # the timer is right
    assert cycles['sha256_block'] <= 22000
    assert cycles['hmac_normal'] <= 46000 and cycles['hmac_sync'] <= 46000
    assert cycles['chacha20_block'] <= 25000
    assert cycles['sha256_block'] * 2 < cycles['hmac_sync']      # two compressions


def test_stuck_rule_epochs_are_subs_of_the_boot(cli):
    """
    Issue 19 point 5: stuck-rule epochs need no EEPROM write.

    The old epoch function took no argument, so the sketch drew every epoch from a new boot
    count and wrote the EEPROM for each: three replays of the newest genuine SYNC forced a
    write.  Now the link passes sub (0 at init, then 1, 2, ...) and the firmware derives
    those epochs from the boot count it already wrote.
    """
    link = synced_c_link(cli, tick=50, counter=5000, epochs=(EPOCH, 0x4444, 0x5555))
    assert cli.ask('subs') == '0'
    for counter in (10, 26, 42):            # a key holder's counter that went back
        link.feed(c_command(cli, 'sync', counter, 51))
        link.next_frame()
    assert link.state()['epoch'] == 0x4444 and cli.ask('subs') == '0 1'
    for _ in range(3):
        link.next_frame()
    sync = c_command(cli, 'sync', 9000, 2, epoch=0x4444)
    link.feed(sync)
    link.next_frame()
    link.feed(sync * 2)
    link.next_frame()
    link.feed(sync)
    assert link.state()['epoch'] == 0x5555 and cli.ask('subs') == '0 1 2'


def eeprom_slot(count: int) -> bytes:
    """Return one boot-counter slot: 'B', count u32, CRC-16 of those five bytes."""
    body = b'B' + struct.pack('<I', count)
    return body + struct.pack('<H', p.crc16(body))


@pytest.mark.parametrize('start', [(None, None), (255, 254), (0xFFFF, 0xFFFE),
                                   (0x00FFFFFE, 0x00FFFFFF), (7, None)])
def test_the_boot_counter_survives_a_reset_at_every_byte(plain_cli, start):
    """
    Issue 19 point 5: no reset during a boot-counter write gives a count used before.

    The old sketch kept one u32 written low byte first: a reset between the byte writes of
    255 -> 256 stored 0 + 0 * 256 ... = 0 (low byte written, the rest not), a smaller
    count, so old epochs came back.  Here every boot is cut after each of its 7 byte writes
    in turn, the cut byte left as it was, 0x00, 0xFF or a random value; the next boot must
    give a count above every count used before, and so must the boots after it.
    """
    rng = random.Random(str(start))
    slots = b''.join(eeprom_slot(c) if c is not None else b'\xff' * 7 for c in start)
    for writes in range(8):
        for torn in (-1, 0x00, 0xFF, rng.randrange(256)):
            assert plain_cli.ask('eeprom', slots.hex()) == 'ok'
            used = int(plain_cli.ask('bootcount'))
            result, count, _ = plain_cli.ask('boot', writes, torn).split()
            assert int(result) == (0 if writes == 7 else -1) or (writes == 6 and torn >= 0)
            if int(result) == 0:                 # not cut (or the cut byte came out right)
                assert int(count) == used + 1
                used = int(count)
            for _ in range(3):
                result, count, _ = plain_cli.ask('boot', -1, -1).split()
                assert int(result) == 0 and int(count) > used
                used = int(count)


def test_the_boot_counter_starts_on_an_erased_eeprom_and_refuses_to_wrap(plain_cli):
    assert plain_cli.ask('eeprom', 'ff' * 14) == 'ok'
    assert [plain_cli.ask('boot', -1, -1).split()[:2] for _ in range(3)] == [
        ['0', '1'], ['0', '2'], ['0', '3']]
    assert plain_cli.ask('eeprom', (eeprom_slot(2 ** 32 - 1) + eeprom_slot(5)).hex()) == 'ok'
    assert plain_cli.ask('boot', -1, -1).split()[:2] == ['-1', '0']


def test_the_library_manifests_are_complete_and_agree():
    # The Arduino library manager's fields (library.properties) and PlatformIO's
    # (library.json): the same name, version and dependency on RF24 (t3link_rf24.h).
    text = (firmware.LIBRARY / 'library.properties').read_text()
    props = dict(line.split('=', 1) for line in text.splitlines() if '=' in line)
    assert {'name', 'version', 'author', 'maintainer', 'sentence', 'paragraph', 'category',
            'url', 'architectures', 'depends'} <= set(props)
    assert props['depends'] == 'RF24' and props['url'].startswith('https://')
    manifest = json.loads((firmware.LIBRARY / 'library.json').read_text())
    assert (manifest['name'], manifest['version']) == (props['name'], props['version'])
    assert props['version'].split('.')[0] == '3' and 'nrf24/RF24' in manifest['dependencies']
    assert manifest['homepage'] == props['url']


# --------------------------------------------------------------------------------------------
# Long random-input loop (libFuzzer is not used: no clang on the reference machine)
# --------------------------------------------------------------------------------------------

def fuzz(builds, build: str, rounds: int, seed: int) -> Dict[str, int]:
    """Run t3link_fuzz; return its totals (it exits 1 on a violated invariant)."""
    result = subprocess.run([str(builds[build]['t3link_fuzz']), str(rounds), str(seed)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return {k: int(v) for k, v in (item.split('=') for item in result.stdout.split())}


@pytest.mark.parametrize('build, rounds', [('plain', 3000), ('asan', 100)])
def test_random_input_loop_returns_only_fresh_genuine_commands(builds, build, rounds):
    # 3000 rounds of seed 7 exited 1 at round 1142 on the old harness ("accepted below the
    # commands returned": it summed a round's returns while the link restarts its counts
    # with each stuck-rule epoch); the invariant is now checked per epoch, at every byte.
    counts = fuzz(builds, build, rounds, 7)
    # The harness checks each returned command against what the genuine sender made; here
    # only that the loop ran and genuine commands got through the garbage.
    assert counts['rounds'] == rounds and counts['bytes'] > 1000 * rounds
    assert counts['genuine'] > counts['returned'] > 10 * rounds
    assert build == 'asan' or counts['epochs'] > 0      # stuck-rule epochs were crossed


def test_every_fuzz_seed_is_its_own_stream(builds):
    # On the old harness the seed was taken | 1, so seeds 2k and 2k + 1 ran the same loop.
    runs = [fuzz(builds, 'plain', 20, seed) for seed in (6, 7, 8)]
    assert runs[0] != runs[1] != runs[2] and runs[0] != runs[2]


# --------------------------------------------------------------------------------------------
# The host robot: its plant, its command line, and the loop with serial_bridge
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('a_max, alpha_max', [(0.0, 0.0), (1.0, 5.0), (0.7, 0.0)])
def test_the_host_robot_integrates_the_python_unicycle(builds, a_max, alpha_max):
    # The plant and the drive's acceleration limits (t3_drive) against core.plants: the
    # emulator's and the simulated plant's DriveLimiter.
    plant = PlantSettings(model='unicycle', x0=(0.2, -0.1, 0.3), substeps=3, F={'terms': [
        {'kind': kind, 'coef': 0.05 * (n + 1), 'i': 1 + n % 3, 'j': 1 + (n + 1) % 3}
        for n, kind in enumerate(('const', 'linear', 'sin', 'cos', 'square', 'prod'))]},
        d={'constant': 0.02, 'sinusoids': [(0.03, 0.5, 0.2)]})
    python = UnicyclePlant(plant)
    drive = DriveLimiter(plant.T, a_max, alpha_max, chained=False)
    for _ in range(150):
        python.step(drive((0.4, -0.35), 0.0))
    result = subprocess.run([str(builds['plain']['t3robot_host'])] + firmware.plant_args(plant) +
                            ['--a-max', repr(a_max), '--alpha-max', repr(alpha_max),
                             '--simulate', '150', '0.4', '-0.35'],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    *pose, limited = result.stdout.split()
    assert [float(v) for v in pose] == pytest.approx(list(python.state), abs=1e-12)
    # 0.4 m/s at 0.02 (0.014) m/s per sample: 19 (28) samples limited; omega within them.
    assert int(limited) == drive.limited == {0.0: 0, 1.0: 19, 0.7: 28}[a_max]


@pytest.mark.parametrize('args, fragment', [
    (['--no-auth'], 'give --fd N or --port PATH'),
    (['--fd', '0'], 'give --key-file F, or --no-auth'),
    (['--fd', '0', '--key-file', '/nonexistent'], 'a readable file holding a 16..64-byte'),
    (['--fd', '0', '--no-auth', '--F', 'cube', '1', '1', '1'], 'const, linear, sin'),
    (['--fd', '0', '--no-auth', '--T', '0.01'], '>= 0.02 s'),
    (['--fd', '0', '--no-auth', '--v-max', 'fast'], 'a finite number'),
    (['--fd', '0', '--no-auth', '--a-max', '-1'], '>= 0 m/s^2'),
    (['--fd', '0', '--no-auth', '--alpha-max', '-0.5'], '>= 0 rad/s^2'),
    (['--fd', '0', '--no-auth', '--robot-id', '65536'], 'an integer in 0..65535'),
    (['--fd', '0', '--no-auth', '--robot-id', '1.5'], 'an integer in 0..65535'),
    (['--fd', '0', '--no-auth', '--entropy', '00ff'], '16 hex digits'),
    (['--bogus'], 'option'),
])
def test_the_host_robot_rejects_bad_arguments(builds, args, fragment):
    result = subprocess.run([str(builds['plain']['t3robot_host'])] + args,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and fragment in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_the_key_header_carries_the_bridge_key_and_stays_private(tmp_path):
    key_file = tmp_path / 'link.key'
    key_file.write_text(KEY.hex() + '\n')
    key_file.chmod(0o600)
    header = tmp_path / 'link_key.h'
    assert firmware.main(['key-header', str(key_file), str(header)]) == 0
    assert header.stat().st_mode & 0o777 == 0o600
    text = header.read_text()
    assert bytes(int(v, 16) for v in re.findall(r'0x([0-9a-f]{2})', text)) == KEY
    assert 'T3_LINK_KEY[32]' in text
    # The bridge's rules: a key file others can read is refused (exit 2, no header).
    key_file.chmod(0o644)
    other = tmp_path / 'other.h'
    assert firmware.main(['key-header', str(key_file), str(other)]) == 2
    assert not other.exists()


def test_the_host_robot_refuses_a_fifo_for_a_key_without_hanging(builds, tmp_path):
    fifo = tmp_path / 'key.fifo'
    os.mkfifo(fifo)
    result = subprocess.run([str(builds['plain']['t3robot_host']), '--fd', '0', '--key-file',
                             str(fifo)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and 'a readable file' in result.stderr


def test_the_host_robots_epochs_are_derived_from_its_boot_count(builds, plain_cli, tmp_path):
    # v3-spec section 6 on the host robot: one boot per run counted in its EEPROM file
    # before use, the epoch t3_epoch_derive(key, robot_id, boot_count, 0, entropy).
    key_file = tmp_path / 'robot.key'
    key_file.write_text(KEY.hex() + '\n')
    key_file.chmod(0o600)
    eeprom, stats = tmp_path / 'eeprom.bin', tmp_path / 'stats.json'
    entropy = '0011223344556677'
    seen = []
    for boot in (1, 2, 3):
        read_end, write_end = os.pipe()
        result = subprocess.run(
            [str(builds['plain']['t3robot_host']), '--fd', str(read_end), '--key-file',
             str(key_file), '--robot-id', '4', '--eeprom', str(eeprom), '--entropy', entropy,
             '--duration', '0.2', '--stats', str(stats)],
            pass_fds=(read_end,), capture_output=True, text=True, timeout=60)
        os.close(read_end)
        os.close(write_end)
        assert result.returncode == 0, result.stderr
        run = json.loads(stats.read_text())
        assert (run['boot_count'], run['robot_id']) == (boot, 4)
        assert run['epoch'] == int(plain_cli.ask('epoch', KEY.hex(), 4, boot, 0, entropy))
        seen.append(run['epoch'])
    assert len(set(seen)) == 3 and eeprom.stat().st_size == 14


#: SCHED_FIFO priority of a closed loop's laptop side and its simulated robot (low: the
#: kernel's own threads and anything a user gives priority stay above it).
LOOP_PRIORITY = 10


@contextlib.contextmanager
def loop_priority() -> Iterator[bool]:
    """
    Run this thread, and the threads and processes it starts meanwhile, at SCHED_FIFO.

    Why: a closed loop's laptop side in one process (bridge, estimator, controller,
    reference on one executor) waits for the CPU at each wake-up behind whatever else runs.
    Beside two busy loops on the 2-core VM, a 20 ms timer woke up to 14 ms late (p99; 40 ms
    at most), the controller's state-to-command latency went from 9 ms (median) to 28-73 ms,
    the link's delay from 3 samples to 3..11, and robot_chaotic left the documented factor or
    diverged in 4 of 6 runs, the robot's counters clean (stale 0, watchdog stops 0).  A
    control loop gets real-time scheduling on a real laptop for the same reason (ros2_control
    runs its update loop at SCHED_FIFO when it may); the simulated robot stands in for a
    microcontroller that nothing else runs on.  The loop uses about a third of a core, so it
    takes little from the rest.  Where the policy is refused (no CAP_SYS_NICE), the loop runs
    as before, with a warning.

    :returns: whether the priority was taken.
    """
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LOOP_PRIORITY))
    except (AttributeError, OSError) as err:
        warnings.warn('closed loop without real-time priority ({}): two CPU hogs beside it '
                      'can delay its laptop side past the tracking bound'.format(err))
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, old[0], old[1])


class HostRobot:
    """t3robot_host on the master of a PtyLink; SIGTERM on exit, then its statistics."""

    def __init__(self, program: Path, directory: Path, plant: List[str] = ()):
        key_file = directory / 'link.key'
        key_file.write_text(KEY.hex() + '\n')
        key_file.chmod(0o600)
        self.link = PtyLink(str(directory / 'robot.tty'))
        self._stats_file = directory / 'robot.json'
        self.proc = subprocess.Popen(
            [str(program), '--fd', str(self.link.port.fd), '--key-file', str(key_file),
             '--stats', str(self._stats_file)] + list(plant),
            pass_fds=(self.link.port.fd,), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        self.key_file = key_file
        self.stats: Dict = {}

    def __enter__(self) -> 'HostRobot':
        assert self.proc.stdout.readline().strip() == 'ready', self.proc.stderr.read()
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=30) == 0, self.proc.stderr.read()
        self.link.close()
        self.stats = json.loads(self._stats_file.read_text())


def test_the_host_robot_answers_a_bridgelink_on_a_pty_in_real_time(builds, tmp_path):
    bridge = p.BridgeLink(KEY)
    poses = []

    def run(seconds: float, v: float, stop: bool) -> None:
        # One command per 20 ms of the wall clock; everything the robot sent, decoded.
        end = time.monotonic() + seconds
        next_send = time.monotonic()
        while time.monotonic() < end:
            poses.extend(e for e in bridge.feed(port.read())
                         if isinstance(e, p.TelemetryFrame))
            if time.monotonic() >= next_send:
                next_send += 0.02
                frame = bridge.command(v, 0.0, stop)
                if frame is not None:
                    port.write(frame)
            time.sleep(0.002)

    # The drive's acceleration limit (t3_drive): 1 m/s^2, 0.02 m/s per 20 ms tick.
    with HostRobot(builds['plain']['t3robot_host'], tmp_path, ['--a-max', '1.0']) as robot:
        # The laptop's end: the pty's slave, as the bridge opens /dev/ttyUSB0.
        port = FdPort(os.open(robot.link.path, os.O_RDWR | os.O_NOCTTY), robot.link.path)
        try:
            run(3.0, 0.3, False)
            moving = len(poses)
            run(0.5, 0.0, True)
        finally:
            port.close()
    stats = robot.stats
    counts = bridge.counts
    # The bridge adopted the robot's epoch and verified its blocks: no spoof, no bad seal.
    assert counts['epochs_adopted'] == 1 and counts['blocks_verified'] > 5
    assert counts['spoof_detected'] == counts['bad_seals'] == counts['crc_errors'] == 0
    assert bridge.epoch == stats['epoch']
    # The robot acted on the stream (no MAC failure on a clean pty) and drove along x at
    # 0.3 m/s (F = d = 0) until the STOP frames, then stood still.
    assert stats['counts']['accepted'] > 50 and stats['counts']['mac_errors'] == 0
    assert stats['failsafe'] == 0 and stats['applied'] == [0.0, 0.0]
    assert moving > 50 and poses[moving - 1].x > poses[0].x + 0.3
    assert abs(poses[-1].y) < 0.01 and stats['pose'][0] == pytest.approx(poses[-1].x, abs=0.02)
    # The step to 0.3 m/s and the STOP both ramped at the limit: 14 limited ticks each (more
    # only if the robot's watchdog stopped it in between, on a loaded machine), and no
    # change between telemetry frames beyond 0.02 m/s per tick between them (the SEAL
    # ticks carry no pose; v is sent in steps of 0.01 m/s).
    if stats['watchdog_stops_total'] == 0:
        assert stats['drive_limited'] == 28
    else:
        assert stats['drive_limited'] > 28
    for a, b in zip(poses, poses[1:]):
        assert abs(b.v - a.v) <= 0.02 * ((b.seq - a.seq) % 256) + 0.01 + 1e-9


@pytest.fixture(scope='module')
def host_robot_run(builds, tmp_path_factory):
    """
    Run the radio closed loop of test_serial_bridge with the C robot for the emulator.

    robot_chaotic (robot mode, unicycle, lateral drift F + d): reference, estimator,
    controller and the serial_bridge node in this process, t3robot_host on the master of
    the pty the bridge opens; clean for radio.CLEAN_SEC after the first driving command,
    then the controller is removed and the robot must stop; then SIGTERM and the robot's
    final statistics.
    """
    directory = tmp_path_factory.mktemp('host_robot')
    sc = radio.scenario(40.0)
    params = node_parameters(sc)
    params['controller']['input_timeout'] = radio.CONTROLLER_INPUT_TIMEOUT
    run = radio.Run()
    host = builds['plain']['t3robot_host']
    with loop_priority(), HostRobot(host, directory, firmware.plant_args(sc.plant)) as robot, \
            fresh_context() as context:
        spinner = EventsExecutor(context=context)
        bridge = SerialBridgeNode(context=context, parameter_overrides=radio._overrides(
            {'port': robot.link.path, 'key_file': str(robot.key_file),
             'counter_file': str(directory / 'counter'), 'counter_file_init': True}))
        watcher = Node('host_robot_probe', context=context)
        nodes = [bridge, watcher]
        diagnostics = radio.DiagnosticsLog(watcher)
        for topic, into in (('state', run.states), ('reference', run.references)):
            watcher.create_subscription(Vector3Stamped, topic, lambda m, into=into: into.append(
                (radio._seconds(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)), QOS_DATA)
        watcher.create_subscription(TwistStamped, 'cmd_vel', lambda m: run.commands.append(
            (radio._seconds(m.header.stamp), m.twist.linear.x, m.twist.angular.z)), QOS_DATA)
        try:
            for node in nodes:
                spinner.add_node(node)
            assert spin_until(spinner, lambda: len(run.states) > 5)
            for cls, name in ((EstimatorNode, 'estimator'), (ControllerNode, 'controller'),
                              (ReferenceNode, 'reference')):
                node = cls(context=context, parameter_overrides=radio._overrides(params[name]))
                nodes.append(node)
                spinner.add_node(node)
            assert spin_until(spinner, lambda: any(v != 0.0 for _, v, _ in run.commands))
            run.marks['start'] = next(t for t, v, _ in run.commands if v != 0.0)
            elapsed = radio._now(watcher) - run.marks['start']
            radio._spin_for(spinner, radio.CLEAN_SEC - elapsed)
            reported = bridge.counts['status_frames']
            assert spin_until(spinner, lambda: bridge.counts['status_frames'] >= reported + 3)
            run.bridge['clean'] = bridge.link_stats()
            run.bridge['delay'] = bridge.delay_meter.summary()
            run.bridge['controller'] = dict(nodes[3].counts)
            run.bridge['controller'].update(nodes[3].compute.summary('compute', 'us', 1e6))
            run.bridge['controller'].update(nodes[3].latency.summary('latency', 'ms', 1e-6, 3))
            spinner.remove_node(nodes[3])                    # the controller
            run.marks['controller_stopped'] = radio._now(watcher)
            radio._spin_for(spinner, 1.0)
            run.diagnostics = list(diagnostics.items)
        finally:
            for node in nodes:
                spinner.remove_node(node)
            bridge.on_shutdown()
            run.bridge['stopped'] = bridge.link_stats()
            for node in nodes:
                node.destroy_node()
            spinner.shutdown()
    run.robot = robot.stats
    run.offline = ClosedLoop(sc).run(int(round(
        (run.marks['controller_stopped'] - run.marks['start']) / sc.plant.T)) + 1)
    return run


def test_the_host_robot_closes_the_loop_within_the_documented_factor(host_robot_run):
    start = host_robot_run.marks['start']
    measured = host_robot_run.rmse(start + radio.SETTLE_SEC, start + radio.CLEAN_SEC)
    offline = radio._offline_rmse(host_robot_run, radio.SETTLE_SEC, radio.CLEAN_SEC)
    # What the laptop's side did, for a failure: the link's delay [samples], the bridge's
    # send stalls, the controller's counters, compute and state-to-command latency.
    laptop = {'delay': host_robot_run.bridge['delay']['histogram'],
              'send_stalls': host_robot_run.bridge['clean']['send_stalls'],
              'controller': host_robot_run.bridge['controller']}
    print('host robot closed loop: RMSE / offline', (measured / offline).tolist(), laptop)
    assert np.all(np.isfinite(measured))
    assert np.all(measured <= radio.RADIO_RMSE_FACTOR * offline), (measured, offline,
                                                                   laptop)


def test_the_host_robot_and_the_bridge_agree_on_the_link(host_robot_run):
    robot, clean = host_robot_run.robot, host_robot_run.bridge['clean']
    counts = robot['counts']
    # One epoch, adopted by the bridge; the robot acted on the bridge's commands (the pty
    # loses nothing; the bridge's first frames are HELLOs, and stale ones are what a stall
    # of this shared process makes) and rejected nothing as forged.
    assert counts['epochs'] == 1 and robot['failsafe'] == 0
    # (650 or more at 50 Hz; a loaded machine delays the bridge's timer and makes some stale)
    assert counts['accepted'] > 200 and counts['mac_errors'] == counts['crc_errors'] == 0
    assert counts['malformed'] == counts['replays'] == counts['auth_mismatch'] == 0
    assert counts['accepted'] + counts['stale'] + counts['unsynced'] + counts['hello'] <= \
        host_robot_run.bridge['stopped']['frames_sent']
    # The robot's stream verified at the bridge, and its STATUS pages reached it.
    assert clean['crc_errors'] == clean['malformed'] == 0
    assert clean['telemetry_frames'] > 300 and clean['status_frames'] >= 3
    assert 0 < clean['robot_commands_accepted'] <= counts['accepted']
    assert clean['robot_mac_errors'] == clean['robot_replays'] == 0
    # Once the controller was gone the bridge streamed STOP and the robot stood still.
    assert robot['applied'] == [0.0, 0.0] and robot['stops'] >= 1
