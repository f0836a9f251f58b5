"""
The robot's C library (firmware/t3link) against the Python codec and the real bridge.

Everything is compiled once per test session with the system C compiler at
``-std=c99 -Wall -Wextra -Werror -pedantic`` (tools/firmware.py), plain and with
AddressSanitizer + UBSan; no compiler is a test failure with the reason, never a skip.
The C side is reached through ``t3link_cli`` (one request line, one answer line, doubles as
exact hex floats), so every comparison is of bytes and integers:

* the golden vectors of docs/protocol.md, encoded by C and decoded by C;
* primitives (CRC, COBS, SHA-256, HMAC, fixed point) and whole frames against Python on
  random inputs;
* the C receiver and the Python FrameDecoder fed the same hostile streams (losses,
  bursts beyond the window, replays, bit flips, truncations, garbage) in random chunks:
  the same commands accepted and the same counters, in both builds;
* the robot's stream schedule (telemetry, STATUS every 50th) and the command watchdog;
* a long random-input loop over the C receiver, plain and under the sanitizers;
* ``t3robot_host``, a robot built from the library with a simulated unicycle, on a pty
  against the real serial_bridge node, closing the loop of robot_chaotic.
"""

import hashlib
import hmac
import json
from pathlib import Path
import random
import re
import signal
import struct
import subprocess
from typing import Dict, List

import firmware                  # noqa: I100 (tools/, on the path through conftest)
from geometry_msgs.msg import TwistStamped, Vector3Stamped
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from ros_helpers import fresh_context, spin_until
from t3mpc_ros.core import protocol as p
from t3mpc_ros.core.plants import PlantSettings, UnicyclePlant
from t3mpc_ros.core.scenario import ClosedLoop
from t3mpc_ros.nodes.common import QOS_DATA
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.serial_bridge import SerialBridgeNode
from t3mpc_ros.robot_emulator import PtyLink
import test_serial_bridge as radio   # the radio closed loop's helpers and documented factor

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
STATS = ('bytes_in', 'frames_ok', 'crc_errors', 'mac_errors', 'auth_mismatch', 'replays',
         'sequence_gaps', 'frames_lost', 'largest_gap', 'malformed', 'overruns', 'resyncs',
         'foreign')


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


class Link:
    """The C robot link behind a Cli: feed bytes, read accepted commands and counters."""

    def __init__(self, tool: Cli, key=KEY, last: int = 0, timeout_ms: int = 200):
        self.tool = tool
        answer = tool.ask('link', key.hex() if key else '-', int(key is not None), last,
                          timeout_ms)
        assert answer == 'ok', answer
        self.stats: Dict[str, int] = {}
        self.buffered = 0

    def feed(self, data: bytes, now_ms: int = 0) -> List[tuple]:
        """Return the accepted commands (seq, counter, v mm/s, omega mrad/s, stop, auth)."""
        commands = []
        for start in range(0, max(len(data), 1), 4000):
            answer = self.tool.ask('feed', now_ms, data[start:start + 4000].hex() or '00')
            match = re.fullmatch(r'cmds=(\S*) stats=(\S+) buffered=(\d+)', answer)
            assert match, answer
            commands += [tuple(int(v) for v in item.split(':'))
                         for item in match.group(1).split(',') if item]
            self.stats = dict(zip(STATS, (int(v) for v in match.group(2).split(','))))
            self.buffered = int(match.group(3))
        return commands


def as_tuple(frame: p.CommandFrame) -> tuple:
    """Return a Python command in the C link's integer units."""
    return (frame.seq, frame.counter, round(frame.v * 1000), round(frame.omega * 1000),
            int(frame.stop), int(frame.authenticated))


# --------------------------------------------------------------------------------------------
# Golden vectors (docs/protocol.md section 11), both ways
# --------------------------------------------------------------------------------------------

def golden_vectors() -> Dict[str, bytes]:
    """Return the wire bytes of every labelled vector of docs/protocol.md section 11."""
    text = (ROOT / 'docs' / 'protocol.md').read_text()
    section = text[text.index('## 11. Golden vectors'):]
    section = section[:section.index('\n## ', 5)]
    vectors = {}
    for label, body in re.findall(r'\*\*\((\w)\)(.*?)(?=\*\*\(\w\)|\Z)', section, re.S):
        wire = re.search(r'wire:((?:\s+[0-9a-f]{2})+)', body)
        assert wire, label
        vectors[label] = bytes.fromhex(''.join(wire.group(1).split()))
    return vectors


# The values each vector documents, as the C encoder takes them.
GOLDEN_COMMANDS = {'a': (0x12345, 1, 500, -250, 0), 'b': (0x12346, 0, 1234, 500, 0),
                   'c': (0x12347, 0, 0, 0, 1)}
GOLDEN_PLAIN = {'d': (42, 0, -100, 1000, 0)}
GOLDEN_TELEMETRY = {'e': (7, 1.5, -2.25, 0.7854, 0.3, -0.5)}
GOLDEN_STATUS = {'f': (0x31, 70000, 3, 7, 2, 1, 5, 1)}


def test_every_golden_vector_of_the_document_is_covered():
    assert sorted(golden_vectors()) == sorted(
        {**GOLDEN_COMMANDS, **GOLDEN_PLAIN, **GOLDEN_TELEMETRY, **GOLDEN_STATUS})


def test_golden_vectors_encode_in_c(cli):
    vectors = golden_vectors()
    for label, args in GOLDEN_COMMANDS.items():
        assert cli.ask('cmd', KEY.hex(), *args) == vectors[label].hex(), label
    for label, args in GOLDEN_PLAIN.items():
        assert cli.ask('cmd', '-', *args) == vectors[label].hex(), label
    for label, (seq, *values) in GOLDEN_TELEMETRY.items():
        assert cli.ask('tlm', seq, *(float(v).hex() for v in values)) == vectors[label].hex()
    for label, args in GOLDEN_STATUS.items():
        assert cli.ask('status', *args) == vectors[label].hex(), label


def test_golden_vectors_decode_in_c(cli):
    vectors = golden_vectors()
    link = Link(cli, KEY, last=0x12344)
    accepted = link.feed(vectors['a'] + vectors['b'] + vectors['c'] + vectors['b'])
    assert accepted == [(counter & 0xFF, counter, v, w, stop, 1)
                        for counter, _, v, w, stop in GOLDEN_COMMANDS.values()]
    assert link.stats['replays'] == 1 and link.stats['frames_ok'] == 3
    plain = Link(cli, None)
    assert plain.feed(vectors['d']) == [(42, 42, -100, 1000, 0, 0)]
    # The robot's own frames are CRC-valid but not for it: counted, never a command.
    assert link.feed(vectors['e'] + vectors['f']) == [] and link.stats['foreign'] == 2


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
              32.7665, -32.7675, 1.275, 1.27, 3.175, 3.1875, 5e-324]
    values += [rng.uniform(-40.0, 40.0) for _ in range(300)]
    values += [(k + 0.5) / scale for k in range(-300, 300, 7) for scale, _ in SCALES]
    for value in values:
        for scale, limit in SCALES:
            code, saturated = p._fixed(value, scale, limit)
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
    frame = p.FrameDecoder(None, authenticate=False).feed(bytes.fromhex(plain_cli.ask(
        'tlm', 3, 'nan', 0.0.hex(), 0.0.hex(), 0.0.hex(), 0.0.hex())))
    assert frame[0].saturated and frame[0].x == 0.0


def test_telemetry_and_status_frames_agree_with_python(plain_cli):
    rng = random.Random(3)
    for _ in range(400):
        seq = rng.randrange(256)
        pose = (rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-20, 20),
                rng.uniform(-1.5, 1.5), rng.uniform(-4, 4))
        if rng.random() < 0.5:
            pose = tuple(round(v, rng.randrange(4)) for v in pose)    # ties and zeros
        assert plain_cli.ask('tlm', seq, *(v.hex() for v in pose)) == \
            p.encode_telemetry(seq, *pose).hex(), pose
        counts = [rng.choice((0, 1, rng.randrange(300), rng.randrange(2 ** 32)))
                  for _ in p.STATUS_FIELDS]
        status = p.RobotStatus(*counts)
        assert plain_cli.ask('status', seq, *counts) == p.encode_status(seq, status).hex()


# --------------------------------------------------------------------------------------------
# The receiver against FrameDecoder on hostile streams
# --------------------------------------------------------------------------------------------

def _robot_frame_in(data: bytes) -> bool:
    """Whether some candidate of data is a CRC-valid robot-stream frame (type 1 or 2)."""
    for piece in data.split(b'\x00'):
        try:
            raw = p.cobs_decode(piece)
        except ValueError:
            continue
        if len(raw) >= 3 and p.crc16(raw[:-2]) == struct.unpack('<H', raw[-2:])[0] and \
                (raw[0] >> 4) & 3 in (1, 2):
            return True
    return False


def hostile_stream(rng: random.Random, key, start: int, n: int) -> bytes:
    """
    Genuine commands from a start counter, with what a bad channel and an attacker do.

    Losses (single and bursts beyond the replay window), replays of older frames, bit
    flips and truncations of genuine frames, forged MACs, other keys, random garbage with
    zeros and long zero-free runs past the buffer cap.
    """
    authenticate = key is not None
    encoder = p.CommandEncoder(key, authenticate=authenticate, counter_start=start)
    # A sender in the other mode (no MAC at a robot with a key, and the reverse), and one
    # with another key.
    other = p.CommandEncoder(None if authenticate else OTHER_KEY,
                             authenticate=not authenticate)
    wrong = p.CommandEncoder(OTHER_KEY, counter_start=start)
    history: List[bytes] = []
    out = bytearray()
    for _ in range(n):
        frame = encoder.encode(rng.uniform(-2, 2), rng.uniform(-3, 3), rng.random() < 0.1)
        history.append(frame)
        wrong.encode(0.0, 0.0)
        op = rng.random()
        if op < 0.55:
            piece = frame
        elif op < 0.6:
            piece = b''                                        # lost
        elif op < 0.61:
            for _ in range(rng.randrange(100, 300)):           # a long outage
                history.append(encoder.encode(0.1, 0.1))
            piece = b''
        elif op < 0.7:
            piece = rng.choice(history[-300:])                 # replay
        elif op < 0.78:
            flipped = bytearray(frame)
            for _ in range(rng.randrange(1, 4)):
                flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
            piece = bytes(flipped)
        elif op < 0.82:
            piece = frame[:rng.randrange(1, len(frame))]       # cut short
        elif op < 0.86:
            raw = bytearray(p.cobs_decode(frame[1:-1])[:-2])   # forged MAC, right CRC
            if authenticate:
                raw[-4:] = bytes(rng.randrange(256) for _ in range(4))
            piece = b'\x00' + p.cobs_encode(bytes(raw) + struct.pack(
                '<H', p.crc16(bytes(raw)))) + b'\x00'
        elif op < 0.88:
            piece = other.encode(0.5, 0.5)                      # the other mode
        elif op < 0.9:
            piece = wrong.encode(0.5, 0.5)                      # another key
        elif op < 0.95:
            piece = bytes(rng.choice((0, rng.randrange(256))) for _ in range(
                rng.randrange(1, 40)))
        else:
            piece = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(60, 140)))
        if _robot_frame_in(piece):
            continue
        out += piece
    assert not _robot_frame_in(bytes(out))
    return bytes(out)


@pytest.mark.parametrize('key, start, seed', [
    (KEY, 0, 11), (KEY, 0x12344, 12), (KEY, 2 ** 32 - 12000, 13), (None, 0, 14),
    (None, 0, 15)], ids=['key', 'key-resumed', 'key-near-wrap', 'no-auth', 'no-auth-2'])
def test_receiver_agrees_with_the_python_decoder(cli, key, start, seed):
    rng = random.Random(seed)
    data = hostile_stream(rng, key, start, 1500)
    link = Link(cli, key, last=start)
    python = p.FrameDecoder(key, authenticate=key is not None, last_counter=start)
    position = 0
    c_frames, py_frames = [], []
    while position < len(data):
        size = rng.choice((1, 2, rng.randrange(1, 30), rng.randrange(30, 400)))
        chunk = data[position:position + size]
        position += size
        c_frames += link.feed(chunk)
        py_frames += [as_tuple(f) for f in python.feed(chunk)]
        assert link.buffered == python.buffered
    assert c_frames == py_frames
    expected = {name: getattr(python.stats, name) for name in STATS if name != 'foreign'}
    assert {name: link.stats[name] for name in expected} == expected
    assert link.stats['foreign'] == 0
    # The stream exercised every path.
    stats = python.stats
    assert len(py_frames) > 300 and stats.replays and stats.crc_errors and stats.malformed
    assert stats.overruns and stats.sequence_gaps and stats.auth_mismatch
    assert (stats.mac_errors > 0) == (key is not None)


# --------------------------------------------------------------------------------------------
# The robot's stream and its watchdog
# --------------------------------------------------------------------------------------------

def test_the_robot_stream_follows_the_status_schedule_with_its_counters(cli):
    link = Link(cli, KEY)
    encoder = p.CommandEncoder(KEY)
    genuine = [encoder.encode(0.01 * i, -0.02 * i) for i in range(30)]
    assert len(link.feed(b''.join(genuine + genuine[3:5]))) == 30
    expected_status = p.RobotStatus(accepted=30, replays=2)
    python = p.TelemetryEncoder()
    pose = (1.25, -0.5, 0.3, 0.2, -0.4)
    for _ in range(120):
        if python.status_due:
            expected = python.encode_status(expected_status)
        else:
            expected = python.encode(*pose)
        assert cli.ask('next', *(v.hex() for v in pose)) == expected.hex()


def test_the_watchdog_stops_the_robot_after_its_timeout(cli):
    link = Link(cli, KEY, timeout_ms=200)
    encoder = p.CommandEncoder(KEY)
    assert cli.ask('drive', 0) == '0 0 0 0'                 # nothing received: standing
    assert link.feed(encoder.encode(0.3, -0.1), now_ms=1000)
    assert cli.ask('drive', 990) == '1 300 -100 0'           # a step processed late
    assert cli.ask('drive', 1100) == '1 300 -100 0'
    assert cli.ask('drive', 1200) == '1 300 -100 0'          # 200 ms old: still fresh
    assert cli.ask('drive', 1201) == '0 0 0 1'               # older: the watchdog stops it
    assert cli.ask('drive', 1250) == '0 0 0 1'               # counted once
    link.feed(encoder.encode(0.2, 0.0), now_ms=1300)
    assert cli.ask('drive', 1310) == '1 200 0 1'
    link.feed(encoder.encode(0.2, 0.0, stop=True), now_ms=1320)
    assert cli.ask('drive', 1330) == '0 0 0 1'               # a STOP frame is no timeout
    # Across the wrap of the millisecond clock (49.7 days).
    link.feed(encoder.encode(0.1, 0.0), now_ms=2 ** 32 - 50)
    assert cli.ask('drive', 49) == '1 100 0 1'
    assert cli.ask('drive', 151) == '0 0 0 2'


# --------------------------------------------------------------------------------------------
# Long random-input loop (libFuzzer is not used: no clang on the reference machine)
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('build, rounds', [('plain', 5000), ('asan', 300)])
def test_random_input_loop_accepts_only_fresh_genuine_frames(builds, build, rounds):
    result = subprocess.run([str(builds[build]['t3link_fuzz']), str(rounds), '7'],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    counts = dict(item.split('=') for item in result.stdout.split())
    assert int(counts['rounds']) == rounds and int(counts['bytes']) > 300 * rounds
    # Every genuine frame survives the garbage, replays and mutations around it (the
    # leading delimiter), and nothing else is accepted (the harness checks each one).
    assert int(counts['accepted']) == int(counts['genuine']) > 30 * rounds


# --------------------------------------------------------------------------------------------
# The host robot: its plant, its command line, and the loop with serial_bridge
# --------------------------------------------------------------------------------------------

def plant_args(plant: PlantSettings) -> List[str]:
    """Return t3robot_host's plant options for a unicycle's settings (noise is not modelled)."""
    assert plant.model == 'unicycle' and plant.d.noise_std == 0.0
    args = ['--x0'] + [repr(float(v)) for v in plant.x0]
    for term in plant.F.terms:
        args += ['--F', term.kind, repr(term.coef), str(term.i), str(term.j)]
    args += ['--d-constant', repr(plant.d.constant)]
    for amplitude, frequency, phase in plant.d.sinusoids:
        args += ['--d-sin', repr(amplitude), repr(frequency), repr(phase)]
    return args + ['--T', repr(plant.T), '--substeps', str(plant.substeps)]


def test_the_host_robot_integrates_the_python_unicycle(builds):
    plant = PlantSettings(model='unicycle', x0=(0.2, -0.1, 0.3), substeps=3, F={'terms': [
        {'kind': kind, 'coef': 0.05 * (n + 1), 'i': 1 + n % 3, 'j': 1 + (n + 1) % 3}
        for n, kind in enumerate(('const', 'linear', 'sin', 'cos', 'square', 'prod'))]},
        d={'constant': 0.02, 'sinusoids': [(0.03, 0.5, 0.2)]})
    python = UnicyclePlant(plant)
    for _ in range(150):
        python.step((0.4, -0.2))
    result = subprocess.run([str(builds['plain']['t3robot_host'])] + plant_args(plant) +
                            ['--simulate', '150', '0.4', '-0.2'],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    pose = [float(v) for v in result.stdout.split()]
    assert pose == pytest.approx(list(python.state), abs=1e-12)


@pytest.mark.parametrize('args, fragment', [
    (['--no-auth'], 'give --fd N or --port PATH'),
    (['--fd', '0'], 'give --key-file F, or --no-auth'),
    (['--fd', '0', '--key-file', '/nonexistent'], 'a readable file holding a 16..64-byte'),
    (['--fd', '0', '--no-auth', '--F', 'cube', '1', '1', '1'], 'const, linear, sin'),
    (['--fd', '0', '--no-auth', '--T', '0.01'], '>= 0.02 s'),
    (['--fd', '0', '--no-auth', '--v-max', 'fast'], 'a finite number'),
    (['--bogus'], 'option'),
])
def test_the_host_robot_rejects_bad_arguments(builds, args, fragment):
    result = subprocess.run([str(builds['plain']['t3robot_host'])] + args,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and fragment in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


@pytest.fixture(scope='module')
def host_robot_run(builds, tmp_path_factory):
    """
    Run the radio closed loop of test_serial_bridge with the C robot for the emulator.

    robot_chaotic (robot mode, unicycle, lateral drift F + d): reference, estimator,
    controller and serial_bridge in this process, t3robot_host on the master of the pty
    the bridge opens; clean for radio.CLEAN_SEC after the first driving command, then the
    controller is removed and the robot must stop; then SIGTERM and the robot's final
    statistics.
    """
    directory = tmp_path_factory.mktemp('host_robot')
    key_file = radio._key_file(directory)
    sc = radio.scenario(40.0)
    params = node_parameters(sc)
    params['controller']['input_timeout'] = radio.CONTROLLER_INPUT_TIMEOUT
    run = radio.Run()
    link = PtyLink(str(directory / 'robot.tty'))
    stats_file = directory / 'robot.json'
    robot = subprocess.Popen(
        [str(builds['plain']['t3robot_host']), '--fd', str(link.port.fd), '--key-file',
         str(key_file), '--stats', str(stats_file)] + plant_args(sc.plant),
        pass_fds=(link.port.fd,), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert robot.stdout.readline().strip() == 'ready'
    try:
        with fresh_context() as context:
            spinner = EventsExecutor(context=context)
            bridge = SerialBridgeNode(context=context, parameter_overrides=radio._overrides(
                {'port': link.path, 'key_file': str(key_file)}))
            watcher = Node('host_robot_probe', context=context)
            nodes = [bridge, watcher]
            diagnostics = radio.DiagnosticsLog(watcher)
            for topic, into in (('state', run.states), ('reference', run.references)):
                watcher.create_subscription(
                    Vector3Stamped, topic, lambda m, into=into: into.append(
                        (_seconds(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)),
                    QOS_DATA)
            watcher.create_subscription(
                TwistStamped, 'cmd_vel', lambda m: run.commands.append(
                    (_seconds(m.header.stamp), m.twist.linear.x, m.twist.angular.z)), QOS_DATA)
            try:
                for node in nodes:
                    spinner.add_node(node)
                assert spin_until(spinner, lambda: len(run.states) > 5)
                for cls, name in ((EstimatorNode, 'estimator'), (ControllerNode, 'controller'),
                                  (ReferenceNode, 'reference')):
                    node = cls(context=context,
                               parameter_overrides=radio._overrides(params[name]))
                    nodes.append(node)
                    spinner.add_node(node)
                assert spin_until(spinner, lambda: any(v != 0.0 for _, v, _ in run.commands))
                run.marks['start'] = next(t for t, v, _ in run.commands if v != 0.0)
                radio._spin_for(spinner, radio.CLEAN_SEC -
                                (radio._now(watcher) - run.marks['start']))
                reported = bridge.counts['status_frames']
                assert spin_until(spinner, lambda: bridge.counts['status_frames'] >= reported + 1)
                run.bridge['clean'] = bridge.link_stats()
                spinner.remove_node(nodes[3])                    # the controller
                run.marks['controller_stopped'] = radio._now(watcher)
                radio._spin_for(spinner, 1.0)
                run.diagnostics = list(diagnostics.items)
                run.bridge['stopped'] = bridge.link_stats()
            finally:
                for node in nodes:
                    spinner.remove_node(node)
                bridge.on_shutdown()
                for node in nodes:
                    node.destroy_node()
                spinner.shutdown()
    finally:
        robot.send_signal(signal.SIGTERM)
        assert robot.wait(timeout=30) == 0, robot.stderr.read()
        link.close()
    run.robot = json.loads(stats_file.read_text())
    run.offline = ClosedLoop(sc).run(int(round(
        (run.marks['controller_stopped'] - run.marks['start']) / sc.plant.T)) + 1)
    return run


def test_the_host_robot_closes_the_loop_within_the_documented_factor(host_robot_run):
    start = host_robot_run.marks['start']
    measured = host_robot_run.rmse(start + radio.SETTLE_SEC, start + radio.CLEAN_SEC)
    offline = radio._offline_rmse(host_robot_run, radio.SETTLE_SEC, radio.CLEAN_SEC)
    assert np.all(np.isfinite(measured))
    assert np.all(measured <= radio.RADIO_RMSE_FACTOR * offline), (measured, offline)


def test_the_host_robot_and_the_bridge_agree_on_the_link(host_robot_run):
    robot, clean = host_robot_run.robot, host_robot_run.bridge['clean']
    decoder = robot['decoder']
    # The robot accepted every command the bridge sent (the pty loses nothing), up to the
    # frames in flight at SIGTERM; nothing was rejected either way.
    sent = host_robot_run.bridge['stopped']['frames_sent']
    assert 0 <= sent - decoder['frames_ok'] <= 5 and decoder['frames_ok'] > 500
    assert all(decoder[key] == 0 for key in ('crc_errors', 'mac_errors', 'replays',
                                             'auth_mismatch', 'malformed', 'foreign'))
    assert clean['crc_errors'] == clean['malformed'] == clean['replays'] == 0
    assert clean['telemetry_frames'] > 500 and clean['status_frames'] >= 10
    # The robot's STATUS frames reached the bridge: its counters as the bridge reports them.
    assert 0 < clean['robot_commands_accepted'] <= decoder['frames_ok']
    assert (clean['robot_mac_errors'], clean['robot_replays'],
            clean['robot_auth_mismatch'], clean['robot_counter_restarts']) == (0, 0, 0, 0)
    # Once the controller was gone the bridge streamed STOP and the robot stood still.
    assert robot['applied'] == [0.0, 0.0] and robot['stops'] >= 1
    assert robot['telemetry_frames'] + robot['status_frames'] >= clean['telemetry_frames']
