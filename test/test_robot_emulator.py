"""
``robot_emulator``: the robot end of the radio link, on a fake clock, on a pty and in bringup.

Most tests drive :class:`RobotEmulator` with a fake clock and an in-memory port, polling
every 0.5 ms of fake time, so pacing, the watchdog and fault statistics are exact functions
of the inputs (no wall-clock timing).  The process tests run the executable on a pty and
``bringup --plant radio`` end to end.

Binomial tolerances: a count of n Bernoulli(p) draws is accepted within 4.5 standard
deviations, sqrt(n p (1 - p)), of n p, plus one (a false failure about once in 150 000
runs; the draws are seeded, so a given seed passes or fails every time).
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from ros_helpers import child_env, DEADLINE_SEC, LineReader
import serial
from t3mpc_ros import robot_emulator
from t3mpc_ros.core import protocol_v1 as protocol
from t3mpc_ros.core.plants import (DisturbanceSettings, PlantSettings, UnicyclePlant,
                                   UnknownDynamicsSettings)
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.robot_emulator import (EmulatorSettings, FaultInjector, PtyLink,
                                      RobotEmulator)

KEY = bytes(range(32))
T = 0.02
BYTE_TIME = 10.0 / 9600
POLL = 0.0005                      # fake-time poll period [s]
PLANT = PlantSettings(model='unicycle', x0=(0.0, 0.1, 0.0))
# robot_perturbed's unknown part: a lateral drift F(z) + d(t) in y.
PERTURBED = PlantSettings(
    model='unicycle', x0=(0.0, 0.1, 0.0),
    F=UnknownDynamicsSettings(terms=({'kind': 'sin', 'coef': 0.3, 'i': 1},)),
    d=DisturbanceSettings(constant=0.2, sinusoids=((0.1, 0.0795774715459477, 0.0),)))


class FakeClock:
    """A clock the test advances."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class FakePort:
    """In-memory port: ``inbox`` is what the laptop sent; ``written`` (time, bytes) the robot's."""

    def __init__(self, clock: FakeClock):
        self.clock = clock
        self.inbox = bytearray()
        self.written = []

    def read(self) -> bytes:
        data = bytes(self.inbox)
        self.inbox.clear()
        return data

    def write(self, data: bytes) -> int:
        self.written.append((self.clock.now, bytes(data)))
        return len(data)

    def close(self) -> None:
        pass

    def output(self) -> bytes:
        return b''.join(data for _, data in self.written)


def make(plant=PLANT, **settings):
    """Return (clock, port, emulator) on a fake clock and an in-memory port."""
    clock = FakeClock()
    port = FakePort(clock)
    emulator = RobotEmulator(plant, EmulatorSettings(**settings), KEY, True, port, clock)
    return clock, port, emulator


def drive(emulator, clock, port, until, sender=None, start=None):
    """
    Poll every POLL of fake time from ``start`` (default: now) up to ``until``.

    ``sender(k)`` is called once per 20 ms cycle k (at 5 ms into it) and returns the bytes the
    laptop writes then (or b'').
    """
    t = clock.now if start is None else start
    cycle = int(round(t / T))
    while t <= until + 1e-12:
        clock.now = t
        if sender is not None and t >= cycle * T + 0.005 - 1e-12:
            port.inbox += sender(cycle)
            cycle += 1
        emulator.poll(t)
        t = round(t + POLL, 9)


def robot_frames(data: bytes):
    """Return (every frame the robot sent: telemetry and STATUS, decoder stats)."""
    decoder = protocol.FrameDecoder(None, authenticate=False)
    return decoder.feed(data), decoder.stats


def telemetry(data: bytes):
    """Return (the telemetry frames the robot sent, decoder stats)."""
    frames, stats = robot_frames(data)
    return [f for f in frames if isinstance(f, protocol.TelemetryFrame)], stats


def statuses(data: bytes):
    """Return the robot's STATUS frames' counters, in order."""
    frames, _ = robot_frames(data)
    return [f.status for f in frames if isinstance(f, protocol.StatusFrame)]


def binomial_ok(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 4.5 * math.sqrt(n * p * (1.0 - p)) + 1.0


# --------------------------------------------------------------------------------------------
# Telemetry and pacing
# --------------------------------------------------------------------------------------------

def test_telemetry_every_period_and_paced_at_the_baud_rate():
    clock, port, emulator = make()
    drive(emulator, clock, port, END)
    frames, stats = robot_frames(port.output())
    # One frame at start-up, then one per period; all valid, none lost; frames 49 and 99
    # are STATUS frames in place of telemetry, in the same sequence.
    assert abs(len(frames) - (2.0 / T + 1)) <= 1
    status_at = [k for k, f in enumerate(frames) if isinstance(f, protocol.StatusFrame)]
    assert status_at == [49, 99]
    assert len(frames) - 2 == emulator.stats.telemetry_frames
    assert emulator.stats.status_frames == 2
    assert stats.crc_errors == stats.malformed == stats.frames_lost == 0
    assert [f.seq for f in frames] == [k % 256 for k in range(len(frames))]
    poses, _ = telemetry(port.output())
    assert all((f.x, f.y, f.theta, f.v, f.omega) == (0.0, 0.1, 0.0, 0.0, 0.0) for f in poses)
    # Pacing: between any two writes no more bytes leave than the wire carries meanwhile.
    times = np.array([t for t, _ in port.written])
    sizes = np.cumsum([len(d) for _, d in port.written])
    carried = (times[None, :] - times[:, None]) / BYTE_TIME + 1.0
    sent = sizes[None, :] - sizes[:, None]
    upper = np.triu(np.ones_like(sent, dtype=bool), 1)
    assert np.all(sent[upper] <= carried[upper] + 1e-6)
    # 15 bytes per 20 ms with a 19-byte STATUS frame in 50: 754 bytes/s, 78.5 % of 960
    # (below the 80 % limit).
    rate = sizes[-1] / (times[-1] - times[0] + BYTE_TIME)
    assert rate <= 0.8 * 960
    assert rate == pytest.approx(754.0, rel=0.02)
    assert sizes[-1] == 15 * (len(frames) - 2) + 19 * 2


def test_commands_cross_the_wire_one_byte_time_per_byte():
    clock, port, emulator = make()
    drive(emulator, clock, port, 0.1)
    encoder = protocol.CommandEncoder(KEY)
    frame = encoder.encode(0.4, 0.0)             # first frame: SYNC, 18 bytes
    port.inbox += frame
    start = clock.now
    while emulator.stats.commands == 0:
        clock.now = round(clock.now + 0.0001, 9)
        emulator.poll(clock.now)
    # The decoder sees the frame when its last byte has arrived, not before.
    assert clock.now - start == pytest.approx(len(frame) * BYTE_TIME, abs=2e-4)


def test_a_sender_above_the_budget_builds_a_backlog():
    def at_budget(k):
        return encoder.encode(0.1, 0.0)

    def twice(k):
        return encoder.encode(0.1, 0.0) + encoder.encode(0.1, 0.0)

    for sender, backlog in ((at_budget, 18), (twice, 300)):
        clock, port, emulator = make()
        encoder = protocol.CommandEncoder(KEY)
        drive(emulator, clock, port, 2.0, sender)
        stats = emulator.stats
        if sender is at_budget:
            assert stats.rx_backlog_max <= backlog        # one frame at a time
        else:
            assert stats.rx_backlog_max > backlog         # 36 bytes per 19.2 of wire


# --------------------------------------------------------------------------------------------
# Driving, limits, watchdog
# --------------------------------------------------------------------------------------------

# 17 ms after a step its telemetry (15 bytes, 15.6 ms) is out and the next step not due.
END = 2.017


def _drive_then_quiet(plant, v, omega, seconds=1.0, until=END, **settings):
    clock, port, emulator = make(plant, **settings)
    encoder = protocol.CommandEncoder(KEY)

    def sender(k):
        return encoder.encode(v, omega) if k * T < seconds else b''

    drive(emulator, clock, port, until, sender)
    return emulator, port


@pytest.mark.parametrize('plant', [PLANT, PERTURBED], ids=['no_F_d', 'lateral_drift'])
def test_the_robot_moves_as_the_core_plant_with_its_unknown_dynamics(plant):
    # Every step's input must be in the telemetry to replay it: no STATUS frame in 2 s.
    emulator, port = _drive_then_quiet(plant, 0.4, 0.25, status_every=10000)
    frames, _ = telemetry(port.output())
    stats = emulator.stats
    # Replay the inputs the telemetry reports (0.4 and 0.25 are exact in both fixed-point
    # formats) on the core plant, from the first step after parking.
    applied = [(f.v, f.omega) for f in frames[1 + stats.parked_periods:]]
    assert len(applied) == stats.steps
    assert set(applied) == {(0.4, 0.25), (0.0, 0.0)}
    replay = UnicyclePlant(plant)
    for u in applied:
        replay.step(u)
    assert np.allclose(stats.pose, replay.state, rtol=0.0, atol=1e-12)
    # The telemetry pose is the plant pose to the millimetre.
    assert abs(frames[-1].x - stats.pose[0]) <= 0.0005
    assert abs(frames[-1].y - stats.pose[1]) <= 0.0005
    if plant is PERTURBED:
        # F and d act: the same inputs without them end elsewhere.
        still = UnicyclePlant(PLANT)
        for u in applied:
            still.step(u)
        assert abs(still.state[1] - stats.pose[1]) > 0.05


def test_parked_until_the_first_driving_command():
    clock, port, emulator = make(PERTURBED)
    encoder = protocol.CommandEncoder(KEY)
    # STOP frames only (a bridge without input): the drift must not move a parked robot.
    drive(emulator, clock, port, 1.0, lambda k: encoder.encode(0.0, 0.0, stop=True))
    stats = emulator.stats
    assert stats.steps == 0 and stats.parked_periods >= 45
    assert stats.pose == PERTURBED.x0
    drive(emulator, clock, port, 1.5, lambda k: encoder.encode(0.3, 0.0))
    assert emulator.stats.steps > 0 and emulator.stats.pose[0] > 0.0


def test_the_robot_enforces_its_own_speed_limits():
    emulator, port = _drive_then_quiet(PLANT, 2.0, -5.0, v_max=1.0, omega_max=1.5)
    frames, _ = telemetry(port.output())
    assert max(f.v for f in frames) == 1.0
    assert min(f.omega for f in frames) == -1.5
    assert emulator.stats.limited > 0


@pytest.mark.parametrize('timeout', [0.1, 0.2, 0.25])
def test_the_robot_stops_on_its_own_within_its_timeout(timeout):
    emulator, port = _drive_then_quiet(PLANT, 0.4, 0.0, command_timeout=timeout)
    stats = emulator.stats
    assert stats.stop_reason == 'timeout' and stats.last_stop_cause == 'timeout'
    assert stats.watchdog_stops == stats.stops == 1
    # Stopped at the first step after the timeout had passed.
    assert timeout < stats.last_stop_delay_s <= timeout + T + 1e-9
    frames, _ = telemetry(port.output())
    tail = frames[-int(0.5 / T):]
    assert all(f.v == 0.0 for f in tail) and len({f.x for f in tail}) == 1


def test_a_stop_frame_stops_the_robot_at_once():
    clock, port, emulator = make()
    encoder = protocol.CommandEncoder(KEY)

    def sender(k):
        return encoder.encode(0.4, 0.0, stop=k * T >= 0.5)

    drive(emulator, clock, port, 1.5, sender)
    stats = emulator.stats
    assert stats.last_stop_cause == 'stop frame' and stats.watchdog_stops == 0
    # The STOP frame came one cycle after the last driving command.
    assert stats.last_stop_delay_s <= 2 * T + 18 * BYTE_TIME
    assert stats.stop_frames > 40


def test_forged_tampered_replayed_and_unauthenticated_commands_do_not_move_it():
    clock, port, emulator = make()
    wrong = protocol.CommandEncoder(bytes(range(1, 33)))
    plain = protocol.CommandEncoder(None, authenticate=False)
    genuine = protocol.CommandEncoder(KEY)
    recorded = [genuine.encode(0.4, 0.0) for _ in range(30)]

    def tampered(k):
        # A genuine normal frame with v changed and the CRC recomputed (an attacker can).
        raw = bytearray(protocol.cobs_decode(recorded[1 + k % 29][1:-1]))
        raw[2] ^= 0x01               # low byte of v
        raw[-2:] = protocol.crc16(bytes(raw[:-2])).to_bytes(2, 'little')
        return b'\x00' + protocol.cobs_encode(bytes(raw)) + b'\x00'

    def playback():
        frames = iter(recorded)
        return lambda k: next(frames, b'')

    drive(emulator, clock, port, 0.6, lambda k: wrong.encode(0.4, 0.0))
    drive(emulator, clock, port, 1.2, lambda k: plain.encode(0.4, 0.0))
    drive(emulator, clock, port, 1.8, tampered)
    stats = emulator.stats
    assert stats.commands == 0 and stats.steps == 0 and stats.pose == PLANT.x0
    assert stats.decoder.mac_errors >= 29 + 29 and stats.decoder.auth_mismatch >= 29
    # Genuine frames are accepted once; played again, every one is a replay.
    drive(emulator, clock, port, 2.5, playback())
    assert emulator.stats.commands == 30 and emulator.stats.steps > 0
    drive(emulator, clock, port, 3.2, playback())
    stats = emulator.stats
    assert stats.commands == 30 and stats.decoder.replays == 30
    assert stats.applied == (0.0, 0.0) and stats.last_stop_cause == 'timeout'


def test_status_frames_report_what_the_robot_rejected():
    clock, port, emulator = make()
    genuine = protocol.CommandEncoder(KEY)
    recorded = []

    def sender(k):
        # Genuine commands for 0.5 s, lost every tenth (gaps), then nothing (watchdog).
        if k * T >= 0.5:
            return b''
        frame = genuine.encode(0.3, 0.0)
        recorded.append(frame)
        return frame if k % 10 != 7 else b''

    drive(emulator, clock, port, 0.7, sender)
    # An attacker's radio: 6 forged (random MAC, right CRC), 4 replayed genuine, 3 without
    # MAC, and 2 frames with a broken CRC.
    body = protocol.cobs_decode(recorded[3][1:-1])[:6]
    forged = [_wire(body + bytes([i, 1, 2, 3])) for i in range(6)]
    plain = protocol.CommandEncoder(None, authenticate=False)
    broken = [bytearray(f) for f in recorded[1:3]]
    for frame in broken:
        frame[4] ^= 0x10
    emulator.inject(forged + recorded[10:14] + [plain.encode(0.5, 0.0) for _ in range(3)] +
                    [bytes(f) for f in broken])
    drive(emulator, clock, port, 2.017)
    stats = emulator.stats
    assert stats.injected_frames == 15 and stats.commands == 25 - 2
    decoder = stats.decoder
    assert (decoder.mac_errors, decoder.replays, decoder.auth_mismatch) == (6, 4, 3)
    assert decoder.crc_errors == 2 and decoder.sequence_gaps == 2
    assert stats.watchdog_stops == 1
    reports = statuses(port.output())
    assert len(reports) == 2 == stats.status_frames
    # Frame 49 (t = 0.98 s) and 99 (1.98 s): both after everything happened; both exact.
    assert reports[-1] == reports[0] == protocol.RobotStatus(
        accepted=23, crc_errors=2, mac_errors=6, replays=4, auth_mismatch=3,
        sequence_gaps=2, watchdog_stops=1)


def _wire(payload: bytes) -> bytes:
    """Frame a payload with a correct CRC, as an attacker who knows the format can."""
    raw = payload + protocol.crc16(payload).to_bytes(2, 'little')
    return b'\x00' + protocol.cobs_encode(raw) + b'\x00'


def test_status_counters_wrap_and_the_laptop_extends_them():
    # 70000 accepted commands do not fit 16 bits; the receiver's totals stay exact.
    clock, port, emulator = make(status_every=12)
    encoder = protocol.CommandEncoder(KEY)
    counters = protocol.RobotCounters()
    seen = 0
    for _ in range(10):
        emulator.inject([encoder.encode(0.1, 0.0) for _ in range(7000)])
        drive(emulator, clock, port, clock.now + 12 * T)     # one STATUS frame
        for status in statuses(port.output())[seen:]:
            counters.update(status)
            seen += 1
    assert emulator.stats.commands == 70000
    assert counters.totals.accepted == 70000 and counters.restarts == 0
    assert statuses(port.output())[-1].accepted == 70000 - 65536


# --------------------------------------------------------------------------------------------
# Fault injection
# --------------------------------------------------------------------------------------------

def test_fault_injector_rates_and_one_bit_per_flip():
    injector = FaultInjector(0.1, 0.05, seed=3)
    frame = bytes(range(1, 14))
    results = [injector.apply(frame) for _ in range(20000)]
    counts = injector.counts
    assert counts.frames == 20000
    assert counts.dropped == sum(1 for r in results if not r)
    assert binomial_ok(counts.dropped, 20000, 0.1)
    assert binomial_ok(counts.flipped, 20000 - counts.dropped, 0.05)
    changed = [r for r in results if r and r != frame]
    assert len(changed) == counts.flipped
    assert all(sum(bin(a ^ b).count('1') for a, b in zip(r, frame)) == 1 for r in changed)
    again = FaultInjector(0.1, 0.05, seed=3)
    assert [again.apply(frame) for _ in range(20000)] == results
    other = FaultInjector(0.1, 0.05, seed=4)
    assert [other.apply(frame) for _ in range(20000)] != results


def test_telemetry_faults_show_in_the_receiver_statistics():
    clock, port, emulator = make()
    drive(emulator, clock, port, 0.1)           # a clean first frame starts the sequence
    emulator.set_faults(0.1, 0.05, seed=7, faults='telemetry')
    drive(emulator, clock, port, 40.0)
    emulator.set_faults(0.0, 0.0)               # clean last frames close any gap
    drive(emulator, clock, port, 40.117)
    faults = emulator.stats.telemetry_faults
    frames, stats = robot_frames(port.output())   # STATUS frames are faulted as poses are
    assert binomial_ok(faults.dropped, faults.frames, 0.1)
    assert binomial_ok(faults.flipped, faults.frames - faults.dropped, 0.05)
    # Every injected fault is exactly one lost frame at the receiver; a flip is a CRC error,
    # or two rejected candidates when it made a zero byte; nothing bad is accepted.
    assert stats.frames_lost == faults.dropped + faults.flipped
    assert len(frames) == faults.frames - faults.dropped - faults.flipped
    rejected = stats.crc_errors + stats.malformed
    assert faults.flipped <= rejected <= 2 * faults.flipped
    assert emulator.stats.command_faults.frames == 0


def test_command_faults_show_in_the_robot_statistics_and_it_keeps_driving():
    clock, port, emulator = make()
    encoder = protocol.CommandEncoder(KEY)
    drive(emulator, clock, port, 0.1, lambda k: encoder.encode(0.3, 0.0))
    emulator.set_faults(0.1, 0.05, seed=11, faults='commands')
    drive(emulator, clock, port, 30.0, lambda k: encoder.encode(0.3, 0.0))
    emulator.set_faults(0.0, 0.0, faults='commands')
    drive(emulator, clock, port, 30.2, lambda k: encoder.encode(0.3, 0.0))
    stats = emulator.stats
    faults = stats.command_faults
    assert faults.frames >= 1490
    assert binomial_ok(faults.dropped, faults.frames, 0.1)
    assert binomial_ok(faults.flipped, faults.frames - faults.dropped, 0.05)
    decoder = stats.decoder
    assert decoder.frames_lost == faults.dropped + faults.flipped
    assert faults.flipped <= decoder.crc_errors + decoder.malformed <= 2 * faults.flipped
    assert decoder.mac_errors == 0 and decoder.replays == 0
    # Ten frames in a row would have to be lost for the watchdog to stop it.
    assert stats.watchdog_stops == 0 and stats.applied == (0.3, 0.0)


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('field, value', [('baud', 0), ('command_timeout', 0.0),
                                          ('command_timeout', math.nan), ('v_max', -1.0),
                                          ('drop_rate', 1.5), ('flip_rate', -0.1),
                                          ('fault_seed', -1), ('faults', 'sideways'),
                                          ('status_every', 11)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(SettingsError, match='EmulatorSettings.{}'.format(field)):
        EmulatorSettings(**{field: value})


def test_the_emulator_checks_its_plant_and_budget_and_key():
    with pytest.raises(SettingsError, match='unicycle'):
        RobotEmulator(PlantSettings(model='chained'), EmulatorSettings(), KEY)
    with pytest.raises(SettingsError, match='80 %'):
        RobotEmulator(PLANT, EmulatorSettings(baud=2400), KEY)
    with pytest.raises(protocol.ProtocolError, match='authenticate=False'):
        RobotEmulator(PLANT, EmulatorSettings(), None)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('args, fragment', [
    (['--no-auth', '--drop-rate', '2'], 'drop_rate'),
    ([], '--no-auth'),
    (['--key-file', '/nonexistent/key'], 'cannot read'),
    (['--no-auth', '--scenario', 'chaotic'], 'unicycle'),
    (['--no-auth', '--scenario', '/nonexistent.yaml'], 'does not exist'),
    (['--no-auth', '--F-terms', 'wobble 1 1'], 'F.terms'),
    (['--no-auth', '--x0', '0', '0', '3'], 'theta'),
    (['--no-auth', '--baud', '1200'], '80 %'),
    (['--no-auth', '--duration', '-1'], '--duration'),
])
def test_bad_input_exits_2_with_a_clear_message(tmp_path, capsys, args, fragment):
    code = robot_emulator.main(['--pty', str(tmp_path / 'tty')] + args)
    assert code == 2
    assert fragment in capsys.readouterr().err
    assert not (tmp_path / 'tty').exists()


def test_a_missing_port_exits_2(capsys):
    assert robot_emulator.main(['--port', '/dev/nonexistent-tty', '--no-auth']) == 2
    assert '/dev/nonexistent-tty' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:          # argparse: neither --pty nor --port
        robot_emulator.build_parser().parse_args(['--no-auth'])
    assert exit_info.value.code == 2


def test_the_executable_plays_the_robot_on_a_pty_until_sigterm(tmp_path):
    link = tmp_path / 'robot.tty'
    stats_file = tmp_path / 'stats.json'
    proc = subprocess.Popen(
        [sys.executable, '-m', 't3mpc_ros.robot_emulator', '--pty', str(link),
         '--key-env', 'T3MPC_TEST_LINK_KEY', '--scenario', 'robot_feasible',
         '--stats-file', str(stats_file), '--report-period', '0.5'],
        env=child_env(T3MPC_TEST_LINK_KEY=KEY.hex()), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    output = LineReader(proc.stdout)
    try:
        assert output.wait_for('ready on') is not None
        port = serial.serial_for_url(str(link), baudrate=9600, timeout=0)
        encoder = protocol.CommandEncoder(KEY)
        decoder = protocol.FrameDecoder(None, authenticate=False)
        frames = []
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            port.write(encoder.encode(0.3, 0.0))
            time.sleep(T)
            frames += decoder.feed(port.read(max(port.in_waiting, 1)))
        port.close()
        assert len(frames) > 20 and frames[-1].x > 0.05 and frames[-1].v == 0.3
        assert output.wait_for(r'"commands": [1-9]') is not None     # periodic report
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=DEADLINE_SEC) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    output.wait_for('stopped after')
    stats = json.loads(stats_file.read_text())
    assert stats['commands'] > 40 and stats['decoder']['crc_errors'] == 0
    assert stats['decoder']['mac_errors'] == 0
    assert KEY.hex() not in '\n'.join(output.lines)


def test_pty_link_follows_replug(tmp_path):
    link_path = str(tmp_path / 'tty')
    first = PtyLink(link_path)
    name = first.slave_name
    port = serial.serial_for_url(link_path, baudrate=9600, timeout=0)
    first.port.write(b'\x01\x02\x00')
    time.sleep(0.05)
    assert port.read(16) == b'\x01\x02\x00'           # raw mode: bytes pass unchanged
    first.close()
    with pytest.raises(serial.SerialException):       # the cable is out
        port.read(1)
    port.close()
    second = PtyLink(link_path)
    try:
        assert os.path.realpath(link_path) == second.slave_name
        again = serial.serial_for_url(link_path, baudrate=9600, timeout=0)
        again.write(b'\x05\x00')
        time.sleep(0.05)
        assert second.port.read() == b'\x05\x00'
        again.close()
    finally:
        second.close()
    assert name.startswith('/dev/pts/')


# --------------------------------------------------------------------------------------------
# bringup --plant radio
# --------------------------------------------------------------------------------------------

def test_bringup_radio_path_closes_the_loop_over_the_emulator(tmp_path):
    out = tmp_path / 'radio_run'
    proc = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.bringup', '--plant', 'radio', '--scenario',
         'robot_perturbed', '--duration', '6', '--out', str(out)],
        env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert 'runs in real time' in proc.stdout
    result = json.loads((out / 'result.json').read_text())[0]
    assert result['steps'] == 300 and result['plant'] == 'unicycle'
    assert all(math.isfinite(v) for v in result['rmse_after_settle'])
    assert result['estimator_rmse'] is None           # no truth over a radio link
    radio = result['radio']
    assert radio['commands'] > 250 and radio['steps'] > 250
    assert radio['decoder']['crc_errors'] == radio['decoder']['mac_errors'] == 0
    # The bridges stopped before the emulators: the robot's last stop is a STOP frame.
    assert radio['last_stop_cause'] == 'stop frame'
    key = (out / 'radio' / 'link.key').read_text().strip()
    assert oct((out / 'radio' / 'link.key').stat().st_mode & 0o777) == '0o600'
    assert key not in proc.stdout + proc.stderr


def test_bringup_radio_needs_robot_mode(tmp_path):
    proc = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.bringup', '--plant', 'radio', '--scenario',
         'chaotic', '--out', str(tmp_path / 'x')],
        env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'model: robot' in proc.stderr
    assert not Path(tmp_path / 'x' / 'radio').exists()
