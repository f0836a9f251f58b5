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
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from ros_helpers import child_env, DEADLINE_SEC, LineReader
import serial
from t3mpc_ros.cli import robot_emulator
from t3mpc_ros.core.plants import (DisturbanceSettings, PlantSettings, UnicyclePlant,
                                   UnknownDynamicsSettings)
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.emulator import EmulatorSettings, FaultInjector, RobotEmulator
from t3mpc_ros.link import reference as protocol
from t3mpc_ros.link.ports import PtyLink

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
    """Return (every frame the robot sent, the reader's counts), parsed without keys."""
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    return protocol.FrameReader(64, counts).feed(data), counts


def telemetry(data: bytes, key=KEY):
    """
    Return the telemetry frames the robot sent, decrypted with ``key`` (None: as sent).

    The epoch and the full tick come from the ANNOUNCE seals (in clear), the ticks between
    them from the seq: what a listener holding the key can read.
    """
    keys = protocol.LinkKeys(key) if key is not None else None
    out, epoch, tick = [], None, None
    for frame in robot_frames(data)[0]:
        if tick is not None:
            tick += (frame.seq - tick) & 0xFF
        if isinstance(frame, protocol.SealWire) and frame.page == 0:
            epoch, tick_hi, _ = struct.unpack('<IHB', frame.payload)
            tick = tick_hi << 8 | frame.seq
        elif isinstance(frame, protocol.TelemetryFrame):
            if keys is None:
                out.append(frame)
            elif tick is not None:
                clear = protocol.telemetry_cipher(frame.body, keys, epoch, tick)
                out.append(protocol.parse_payload(clear))
    return out


class Laptop:
    """
    The laptop's end on the fake clock: a BridgeLink that reads what the robot wrote.

    Called once per cycle (as ``drive``'s sender) it feeds the robot's new bytes to its
    link and returns the command frame of this cycle (b'' when there is none): v, omega and
    stop are attributes the test changes.
    """

    def __init__(self, port: 'FakePort', key=KEY, v=0.0, omega=0.0, stop=False,
                 counter_start=0):
        self.port = port
        self.link = protocol.BridgeLink(key, key is not None, counter_start=counter_start)
        self.v, self.omega, self.stop = v, omega, stop
        self.read = 0
        self.events = []
        self.sent = []
        self.active = True

    def __call__(self, k: int) -> bytes:
        written = self.port.written
        for _, data in written[self.read:]:
            self.events += self.link.feed(data)
        self.read = len(written)
        if not self.active:
            return b''
        frame = self.link.command(self.v, self.omega, self.stop)
        if frame is None:
            return b''
        self.sent.append(frame)
        return frame

    def pages(self):
        return [e for e in self.events if isinstance(e, protocol.StatusPage)]


def binomial_ok(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 4.5 * math.sqrt(n * p * (1.0 - p)) + 1.0


def adopted(emulator, clock, port, laptop, until=1.0):
    """Drive until the laptop has adopted the robot's epoch; return the time."""
    while laptop.link.epoch is None:
        assert clock.now < until, 'no epoch adopted'
        drive(emulator, clock, port, clock.now + T, laptop)
    return clock.now


# --------------------------------------------------------------------------------------------
# Telemetry and pacing
# --------------------------------------------------------------------------------------------

def test_telemetry_every_period_and_paced_at_the_baud_rate():
    clock, port, emulator = make()
    drive(emulator, clock, port, 2.0195)        # the SEAL of tick 100 (18.75 ms) is out
    frames, counts = robot_frames(port.output())
    # One frame at start-up (tick 0, a SEAL announcing the epoch), then one per period;
    # every tenth is a SEAL, all in one sequence.
    assert abs(len(frames) - (2.0 / T + 1)) <= 1
    seal_at = [k for k, f in enumerate(frames) if isinstance(f, protocol.SealWire)]
    assert seal_at == list(range(0, len(frames), 10))
    assert len(frames) - len(seal_at) == emulator.stats.telemetry_frames
    assert emulator.stats.status_frames == len(seal_at)
    assert counts['crc_errors'] == counts['malformed'] == 0
    assert [f.seq for f in frames] == [k % 256 for k in range(len(frames))]
    assert all((f.x, f.y, f.theta, f.v, f.omega) == (0.0, 0.1, 0.0, 0.0, 0.0)
               for f in telemetry(port.output()))
    # Pacing: between any two writes no more bytes leave than the wire carries meanwhile.
    times = np.array([t for t, _ in port.written])
    sizes = np.cumsum([len(d) for _, d in port.written])
    carried = (times[None, :] - times[:, None]) / BYTE_TIME + 1.0
    sent = sizes[None, :] - sizes[:, None]
    upper = np.triu(np.ones_like(sent, dtype=bool), 1)
    assert np.all(sent[upper] <= carried[upper] + 1e-6)
    # 15 bytes per 20 ms with an 18-byte SEAL in 10: 765 bytes/s, 79.7 % of 960.
    rate = sizes[-1] / (times[-1] - times[0] + BYTE_TIME)
    assert rate <= 0.8 * 960
    assert rate == pytest.approx(765.0, rel=0.02)
    assert sizes[-1] == 15 * (len(frames) - len(seal_at)) + 18 * len(seal_at)


def test_commands_cross_the_wire_one_byte_time_per_byte():
    clock, port, emulator = make()
    drive(emulator, clock, port, 0.1)
    tick = int(round(clock.now / T))
    frame = protocol.command_frame(protocol.CommandKind.SYNC, 0.4, 0.0, counter=1, key=KEY,
                                   epoch=emulator.stats.epoch, echo_tick=tick - 1)
    port.inbox += frame
    start = clock.now
    while emulator.stats.commands == 0:
        assert clock.now < start + 0.1
        clock.now = round(clock.now + 0.0001, 9)
        emulator.poll(clock.now)
    # The robot sees the frame when its last byte has arrived, not before.
    assert clock.now - start == pytest.approx(len(frame) * BYTE_TIME, abs=2e-4)


def test_a_sender_above_the_budget_builds_a_backlog():
    for twice, backlog in ((False, 2 * 19), (True, 300)):
        clock, port, emulator = make()
        laptop = Laptop(port, v=0.1)

        def sender(k):
            frame = laptop(k)
            return frame + frame if twice else frame

        drive(emulator, clock, port, 2.0, sender)
        if twice:
            assert emulator.stats.rx_backlog_max > backlog   # 30-38 bytes per 19.2 of wire
        else:
            assert emulator.stats.rx_backlog_max <= backlog  # one frame at a time


# --------------------------------------------------------------------------------------------
# Driving, limits, watchdog
# --------------------------------------------------------------------------------------------

# 17 ms after a step its telemetry (15 bytes, 15.6 ms) is out and the next step not due.
END = 2.017


def _drive_then_quiet(plant, v, omega, seconds=1.0, until=END, **settings):
    """Drive with (v, omega) for ``seconds`` after the epoch is adopted, then send nothing."""
    clock, port, emulator = make(plant, **settings)
    laptop = Laptop(port, v=v, omega=omega)
    start = adopted(emulator, clock, port, laptop)
    inputs = []
    step = emulator.plant.step
    emulator.plant.step = lambda u: inputs.append(tuple(u)) or step(u)

    def sender(k):
        laptop.active = k * T < start + seconds
        return laptop(k)

    drive(emulator, clock, port, until + start, sender)
    return emulator, port, inputs


@pytest.mark.parametrize('plant', [PLANT, PERTURBED], ids=['no_F_d', 'lateral_drift'])
def test_the_robot_moves_as_the_core_plant_with_its_unknown_dynamics(plant):
    emulator, port, inputs = _drive_then_quiet(plant, 0.4, 0.25)
    stats = emulator.stats
    assert len(inputs) == stats.steps and set(inputs) == {(0.4, 0.25), (0.0, 0.0)}
    # The telemetry reports the input of each step (0.4 and 0.25 are exact in both fixed
    # point formats); the SEAL ticks carry none.
    frames = telemetry(port.output())
    reported = {f.seq: (f.v, f.omega) for f in frames}
    assert any(u == (0.4, 0.25) for u in reported.values())
    replay = UnicyclePlant(plant)
    for u in inputs:
        replay.step(u)
    assert np.allclose(stats.pose, replay.state, rtol=0.0, atol=1e-12)
    # The telemetry pose is the plant pose to the millimetre.
    assert abs(frames[-1].x - stats.pose[0]) <= 0.0005
    assert abs(frames[-1].y - stats.pose[1]) <= 0.0005
    if plant is PERTURBED:
        # F and d act: the same inputs without them end elsewhere.
        still = UnicyclePlant(PLANT)
        for u in inputs:
            still.step(u)
        assert abs(still.state[1] - stats.pose[1]) > 0.05


def test_parked_until_the_first_driving_command():
    clock, port, emulator = make(PERTURBED)
    laptop = Laptop(port, stop=True)
    # STOP frames only (a bridge without input): the drift must not move a parked robot.
    drive(emulator, clock, port, 1.0, laptop)
    stats = emulator.stats
    assert stats.steps == 0 and stats.parked_periods >= 45 and stats.stop_frames > 20
    assert stats.pose == PERTURBED.x0
    laptop.stop, laptop.v = False, 0.3
    drive(emulator, clock, port, 1.5, laptop)
    assert emulator.stats.steps > 0 and emulator.stats.pose[0] > 0.0


def test_the_robot_enforces_its_own_speed_limits():
    emulator, port, _ = _drive_then_quiet(PLANT, 2.0, -5.0, v_max=1.0, omega_max=1.5)
    frames = telemetry(port.output())
    assert max(f.v for f in frames) == 1.0
    assert min(f.omega for f in frames) == -1.5
    assert emulator.stats.limited > 0


@pytest.mark.parametrize('hard_stop', [False, True], ids=['ramp', 'hard_stop'])
def test_the_drive_keeps_its_acceleration_limits(hard_stop):
    # From rest to (0.4, 1.0) and, after the watchdog's timeout, back to zero: with a_max = 1
    # and alpha_max = 5 a step moves v by at most 0.02 and omega by 0.1 (T = 0.02).
    emulator, _, inputs = _drive_then_quiet(PLANT, 0.4, 1.0, a_max=1.0, alpha_max=5.0,
                                            hard_stop=hard_stop)
    v = np.array([u[0] for u in inputs])
    omega = np.array([u[1] for u in inputs])
    assert v[:20] == pytest.approx(0.02 * np.arange(1, 21), abs=1e-12)
    assert omega[:10] == pytest.approx(0.1 * np.arange(1, 11), abs=1e-12)
    assert v.max() == pytest.approx(0.4, abs=1e-12) and v[-1] == omega[-1] == 0.0
    stop = int(np.argmax(v[20:] < 0.4)) + 20           # the first step after the timeout
    ramped = len(v) if not hard_stop else stop
    assert np.all(np.abs(np.diff(np.r_[0.0, v[:ramped]])) <= 0.02 + 1e-12)
    assert np.all(np.abs(np.diff(np.r_[0.0, omega[:ramped]])) <= 0.1 + 1e-12)
    # A sample is counted once, whichever of its inputs was limited (omega's ten steps
    # are within v's twenty).
    if hard_stop:
        assert v[stop] == 0.0 and omega[stop] == 0.0
        assert emulator.stats.drive_limited == 19
    else:
        assert v[stop:stop + 20] == pytest.approx(0.4 - 0.02 * np.arange(1, 21), abs=1e-12)
        assert emulator.stats.drive_limited == 19 + 19
    # The plant was driven with what the drive applied, and it says so.
    assert emulator.stats.applied == (0.0, 0.0)


@pytest.mark.parametrize('timeout', [0.1, 0.2, 0.25])
def test_the_robot_stops_on_its_own_within_its_timeout(timeout):
    emulator, port, _ = _drive_then_quiet(PLANT, 0.4, 0.0, command_timeout=timeout)
    stats = emulator.stats
    assert stats.stop_reason == 'timeout' and stats.last_stop_cause == 'timeout'
    assert stats.watchdog_stops == stats.stops == 1
    # Stopped at the first step after the timeout had passed.
    assert timeout < stats.last_stop_delay_s <= timeout + T + 1e-9
    tail = telemetry(port.output())[-int(0.4 / T):]
    assert all(f.v == 0.0 for f in tail) and len({f.x for f in tail}) == 1


def test_a_stop_frame_stops_the_robot_at_once():
    clock, port, emulator = make()
    laptop = Laptop(port, v=0.4)
    start = adopted(emulator, clock, port, laptop)

    def sender(k):
        laptop.stop = k * T >= start + 0.5
        return laptop(k)

    drive(emulator, clock, port, start + 1.5, sender)
    stats = emulator.stats
    assert stats.last_stop_cause == 'stop frame' and stats.watchdog_stops == 0
    # The STOP frame came one cycle after the last driving command.
    assert stats.last_stop_delay_s <= 2 * T + 19 * BYTE_TIME
    assert stats.stop_frames > 40


def _wire(payload: bytes) -> bytes:
    """Frame a payload with a correct CRC, as an attacker who knows the format can."""
    raw = payload + protocol.crc16(payload).to_bytes(2, 'little')
    return b'\x00' + protocol.cobs_encode(raw) + b'\x00'


def test_forged_tampered_replayed_and_unauthenticated_commands_do_not_move_it():
    clock, port, emulator = make()
    wrong = Laptop(port, key=bytes(range(1, 33)), v=0.4)   # cannot even adopt the epoch
    plain = Laptop(port, key=None, v=0.4)
    drive(emulator, clock, port, 0.6, wrong)
    assert wrong.link.epoch is None and wrong.link.counts['spoof_detected'] > 0
    drive(emulator, clock, port, 1.2, plain)
    stats = emulator.stats
    assert stats.link['mac_errors'] >= 10 and stats.link['auth_mismatch'] >= 29
    assert stats.link['failsafe_trips'] == 1           # the wrong key's HELLOs latched it
    # A genuine session, recorded; then tampered copies and a later replay.
    genuine = Laptop(port, v=0.4, counter_start=wrong.link.counter + plain.link.counter)
    start = adopted(emulator, clock, port, genuine, until=3.0)
    drive(emulator, clock, port, start + 0.6, genuine)
    recorded = list(genuine.sent)
    genuine.active = False
    drive(emulator, clock, port, start + 1.2, genuine)  # the watchdog stops it
    moved, x = emulator.stats.commands, emulator.stats.pose[0]
    assert moved > 0 and not emulator.stats.failsafe   # the genuine stream released it

    def tampered(k):
        raw = bytearray(protocol.cobs_decode(recorded[-1 - k % 20][1:-1]))
        raw[2] ^= 0x01               # low byte of v (NORMAL) or of the counter (SYNC)
        return _wire(bytes(raw[:-2]))

    frames = iter(recorded)
    drive(emulator, clock, port, start + 1.8, tampered)
    drive(emulator, clock, port, start + 3.0, lambda k: next(frames, b''))
    stats = emulator.stats
    assert stats.commands == moved and stats.pose[0] == x
    assert stats.applied == (0.0, 0.0)
    assert stats.link['stale'] + stats.link['unsynced'] + stats.link['mac_errors'] > 50


def test_status_pages_report_what_the_robot_rejected():
    clock, port, emulator = make()
    laptop = Laptop(port, v=0.3)
    start = adopted(emulator, clock, port, laptop)
    dropped = []

    def sender(k):
        # Genuine commands for 0.5 s, lost every tenth (gaps), then nothing (watchdog).
        laptop.active = k * T < start + 0.5
        frame = laptop(k)
        if frame and k % 10 == 7:
            dropped.append(frame)
            return b''
        return frame

    drive(emulator, clock, port, start + 0.7, sender)
    # An attacker's radio: 3 forged (random MAC, right CRC, fresh echo), 4 recorded
    # genuine, 3 without MAC, and 2 frames with a broken CRC.
    tick = int(round(clock.now / T)) - 1
    forged = [_wire(struct.pack('<BIBhh', 0xCA, 7 + 16 * i, 7 << 4 | tick % 16, 500, 0) +
                    bytes([i, 1, 2, 3])) for i in range(3)]
    plain = [protocol.command_frame(protocol.CommandKind.PLAIN, 0.5, 0.0, counter=i + 1)
             for i in range(3)]
    commands = [f for f in laptop.sent if protocol.cobs_decode(f[1:-1])[0] != 0xCF]
    broken = []
    for frame in commands[1:3]:
        raw = bytearray(protocol.cobs_decode(frame[1:-1]))
        raw[-1] ^= 0x40                # the CRC no longer fits
        broken.append(b'\x00' + protocol.cobs_encode(bytes(raw)) + b'\x00')
    # Two a tick: the robot checks at most mac_budget = 2 MACs per tick (its own test).
    frames = forged + commands[1:5] + plain + broken
    for i in range(0, len(frames), 2):
        emulator.inject(frames[i:i + 2])
        drive(emulator, clock, port, clock.now + T, laptop)
    drive(emulator, clock, port, start + 4.0, laptop)
    stats = emulator.stats
    assert stats.injected_frames == 12 and stats.commands == len(commands) - len(dropped)
    link = stats.link
    assert link['auth_mismatch'] == 3 and link['crc_errors'] == 2
    # A recorded frame is stale, or its echo aliases to a recent tick and the MAC fails, or
    # (a normal frame, the robot idle since) it cannot be placed.
    assert link['mac_errors'] + link['stale'] + link['unsynced'] == 3 + 4
    assert link['mac_errors'] >= 3
    assert link['sequence_gaps'] == len(dropped) and stats.watchdog_stops == 1
    assert link['failsafe_trips'] == 0         # at most 7 failures: below the limit of 8
    assert link['dropped'] == 0
    # The laptop's totals from the verified STATUS pages equal the robot's counters.
    counters = protocol.RobotCounters()
    for page in laptop.pages():
        counters.update(page)
    totals = counters.totals
    for name, _ in protocol.STATUS_FIELDS:
        assert totals[name] == link[name], name
    assert laptop.link.counts['spoof_detected'] == 0


def test_status_counters_wrap_and_the_laptop_extends_them():
    # 70000 stale commands (no MAC computed, so no budget limits them) do not fit 16 bits;
    # the laptop's totals stay exact.  Staleness is judged before the counter (the frame
    # is not authenticated yet), so one frame sent 7000 times is 7000 stale commands.
    clock, port, emulator = make()
    laptop = Laptop(port)
    adopted(emulator, clock, port, laptop)
    counter = laptop.link.counter + 10
    laptop.active = False
    for _ in range(10):
        tick = int(round(clock.now / T)) - 1
        counter += 1
        emulator.inject([protocol.command_frame(
            protocol.CommandKind.NORMAL, 0.1, 0.0, counter=counter, key=KEY,
            epoch=emulator.stats.epoch, echo_tick=tick - 12)] * 7000)
        drive(emulator, clock, port, clock.now + 1.7, laptop)   # every page once
    assert emulator.stats.link['stale'] == 70000
    counters = protocol.RobotCounters()
    for page in laptop.pages():
        counters.update(page)
    assert counters.totals['stale'] == 70000
    assert [p for p in laptop.pages() if p.page == 2][-1].values['stale'] == 70000 - 65536


def test_a_reboot_starts_a_new_epoch_the_old_commands_die_and_the_laptop_follows():
    clock, port, emulator = make()
    laptop = Laptop(port, v=0.3)
    start = adopted(emulator, clock, port, laptop)
    drive(emulator, clock, port, start + 0.5, laptop)
    first = emulator.stats.epoch
    recorded = list(laptop.sent)
    emulator.reboot()
    assert emulator.stats.epoch != first and emulator.stats.reboots == 1
    emulator.inject(recorded)
    drive(emulator, clock, port, start + 1.5, laptop)
    stats = emulator.stats
    assert laptop.link.epoch == stats.epoch and laptop.link.counts['epochs_adopted'] == 2
    assert stats.link['accepted'] > 20 and stats.applied == (0.3, 0.0)
    assert stats.link['failsafe_trips'] == 0 or not stats.failsafe


def test_the_failsafe_stops_a_driving_robot_and_the_genuine_stream_releases_it():
    clock, port, emulator = make()
    laptop = Laptop(port, v=0.3)
    start = adopted(emulator, clock, port, laptop)
    drive(emulator, clock, port, start + 0.5, laptop)
    assert emulator.stats.applied == (0.3, 0.0)
    tick = int(round(clock.now / T)) - 1
    body = bytes([0xCA]) + (7).to_bytes(4, 'little') + bytes([0x70 | tick % 16]) + bytes(4)
    forged = [_wire(body + bytes([i, 9, 9, 9])) for i in range(8)]
    for frame in forged:      # one a tick: with the laptop's, the 2 MACs a tick (mac_budget)
        emulator.inject([frame])
        drive(emulator, clock, port, clock.now + T, laptop)
    drive(emulator, clock, port, clock.now + T, laptop)
    stats = emulator.stats
    assert stats.failsafe and stats.stop_reason == 'failsafe' and stats.failsafe_stops == 1
    assert stats.link['failsafe_trips'] == 1
    drive(emulator, clock, port, clock.now + 0.25, laptop)     # the next SEAL reports it
    assert emulator.stats.failsafe and laptop.link.robot_failsafe
    drive(emulator, clock, port, clock.now + 0.7, laptop)
    stats = emulator.stats
    assert not stats.failsafe and stats.applied == (0.3, 0.0)
    assert laptop.link.robot_failsafe is False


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
    laptop = protocol.BridgeLink(KEY)
    laptop.feed(port.output())
    counts = laptop.counts
    assert binomial_ok(faults.dropped, faults.frames, 0.1)
    assert binomial_ok(faults.flipped, faults.frames - faults.dropped, 0.05)
    # Every injected fault is exactly one lost frame at the receiver; a flip is a CRC error,
    # or two rejected candidates when it made a zero byte; nothing bad is accepted.
    assert counts['frames_lost'] == faults.dropped + faults.flipped
    assert counts['telemetry_frames'] + counts['seal_frames'] == \
        faults.frames - faults.dropped - faults.flipped
    assert faults.flipped <= counts['crc_errors'] + counts['malformed'] <= 2 * faults.flipped
    assert counts['spoof_detected'] == 0 and emulator.stats.command_faults.frames == 0


def test_command_faults_show_in_the_robot_statistics_and_it_keeps_driving():
    clock, port, emulator = make()
    laptop = Laptop(port, v=0.3)
    start = adopted(emulator, clock, port, laptop)
    drive(emulator, clock, port, start + 0.2, laptop)
    emulator.set_faults(0.1, 0.05, seed=11, faults='commands')
    drive(emulator, clock, port, start + 30.0, laptop)
    emulator.set_faults(0.0, 0.0, faults='commands')
    drive(emulator, clock, port, start + 30.2, laptop)
    stats = emulator.stats
    faults = stats.command_faults
    assert faults.frames >= 1490
    assert binomial_ok(faults.dropped, faults.frames, 0.1)
    assert binomial_ok(faults.flipped, faults.frames - faults.dropped, 0.05)
    link = stats.link
    assert link['frames_lost'] == faults.dropped + faults.flipped
    assert faults.flipped <= link['crc_errors'] + link['malformed'] <= 2 * faults.flipped
    assert link['mac_errors'] == link['replays'] == link['stale'] == link['unsynced'] == 0
    # Ten frames in a row would have to be lost for the watchdog to stop it.
    assert stats.watchdog_stops == 0 and stats.applied == (0.3, 0.0)


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('field, value', [('baud', 0), ('command_timeout', 0.0),
                                          ('command_timeout', math.nan), ('v_max', -1.0),
                                          ('drop_rate', 1.5), ('flip_rate', -0.1),
                                          ('fault_seed', -1), ('faults', 'sideways'),
                                          ('a_max', -1.0), ('alpha_max', math.inf),
                                          ('hard_stop', 'yes')])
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
    (['--no-auth', '--a-max', '-2'], 'a_max'),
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
        [sys.executable, '-m', 't3mpc_ros.cli.robot_emulator', '--pty', str(link),
         '--key-env', 'T3MPC_TEST_LINK_KEY', '--scenario', 'robot_feasible',
         '--stats-file', str(stats_file), '--report-period', '0.5'],
        env=child_env(T3MPC_TEST_LINK_KEY=KEY.hex()), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    output = LineReader(proc.stdout)
    try:
        assert output.wait_for('ready on') is not None
        port = serial.serial_for_url(str(link), baudrate=9600, timeout=0)
        laptop = protocol.BridgeLink(KEY)
        frames = []
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:
            frame = laptop.command(0.3, 0.0)
            if frame is not None:
                port.write(frame)
            time.sleep(T)
            frames += laptop.feed(port.read(max(port.in_waiting, 1)))
        port.close()
        assert laptop.epoch is not None
        frames = [f for f in frames if isinstance(f, protocol.TelemetryFrame)]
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
    assert stats['commands'] > 40 and stats['link']['crc_errors'] == 0
    assert stats['link']['mac_errors'] == 0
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
        [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--plant', 'radio', '--scenario',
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
    assert radio['link']['crc_errors'] == radio['link']['mac_errors'] == 0
    # The bridges stopped before the emulators: the robot's last stop is a STOP frame.
    assert radio['last_stop_cause'] == 'stop frame'
    # bringup gave the robot's drive the scenario's limits: the stop ramped down at them.
    assert radio['drive_limited'] > 0
    key = (out / 'radio' / 'link.key').read_text().strip()
    assert oct((out / 'radio' / 'link.key').stat().st_mode & 0o777) == '0o600'
    assert key not in proc.stdout + proc.stderr
    # The robot holds only its own key (robot id 1), derived from the master.
    robot_key = (out / 'radio' / 'root.key').read_text().strip()
    assert robot_key == protocol.robot_key(bytes.fromhex(key), 1).hex() != key
    assert oct((out / 'radio' / 'root.key').stat().st_mode & 0o777) == '0o600'


def test_bringup_gives_each_radio_robot_its_own_key_id_and_counter_file(tmp_path):
    from t3mpc_ros.graph import params as bringup
    from t3mpc_ros.cli.files import load_scenario_mapping
    from t3mpc_ros.core.scenario import scenario_from_mapping
    import yaml
    scenario = scenario_from_mapping(load_scenario_mapping('robot_perturbed'))
    master_file = bringup.write_link_key(tmp_path)
    master = protocol.load_key(str(master_file), None)
    files = {}
    for robot_id, ns in enumerate(bringup.namespaces('', 3), start=1):
        files[ns] = bringup.write_radio_files(scenario, ns, tmp_path, master_file)
        files[ns].update(bringup.write_robot_key(files[ns], master_file, robot_id))
    keys, counters = set(), set()
    for robot_id, ns in enumerate(bringup.namespaces('', 3), start=1):
        robot_key = files[ns]['robot_key'].read_text().strip()
        assert robot_key == protocol.robot_key(master, robot_id).hex()
        assert files[ns]['robot_key'].stat().st_mode & 0o077 == 0
        params = yaml.safe_load(files[ns]['serial_bridge'].read_text())
        values = params['/**/serial_bridge']['ros__parameters']
        assert values['robot_id'] == robot_id and values['key_is_master'] is True
        assert values['key_file'] == str(master_file.resolve())
        keys.add(robot_key)
        counters.add(values['counter_file'])
    assert len(keys) == len(counters) == 3


def test_bringup_radio_needs_robot_mode(tmp_path):
    proc = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--plant', 'radio', '--scenario',
         'chaotic', '--out', str(tmp_path / 'x')],
        env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'model: robot' in proc.stderr
    assert not Path(tmp_path / 'x' / 'radio').exists()
