"""Tests of the radio-link wire protocol (t3mpc_ros.core.protocol, docs/protocol.md)."""

import hashlib
import hmac
import itertools
import math
import random
import struct

from hypothesis import given, settings as hyp_settings, strategies as st
import pytest

from t3mpc_ros.core import protocol_v1 as p
from t3mpc_ros.core.settings import from_mapping, SettingsError

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))

# Golden vectors of docs/protocol.md (wire bytes, both delimiters included).
GOLDEN_SYNC = '00054a4523010bf40106ff7e342854dfdc00'      # counter 0x12345, v 0.5, w -0.25
GOLDEN_AUTH = '000d4846d204f401b966de7fcd0b00'            # counter 0x12346, v 1.234, w 0.5
GOLDEN_STOP = '00034c470101010728956f4c372900'            # counter 0x12347, STOP
GOLDEN_UNAUTH = '0009402a9cffe803acc500'                  # seq 42, v -0.1, w 1.0
GOLDEN_TELEMETRY = '000d5007dc0536f711031eec993a00'       # seq 7, see test_golden_telemetry
GOLDEN_STATUS = '001160318feefcfff8fffdfffefffafeb7cf00'  # seq 0x31, see test_golden_status
STATUS = p.RobotStatus(accepted=70000, crc_errors=3, mac_errors=7, replays=2, auth_mismatch=1,
                       sequence_gaps=5, watchdog_stops=1)


def reference_crc(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE written from its parameters (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def raw_of(wire: bytes) -> bytes:
    """Strip the delimiters and undo COBS: body [+ MAC] + CRC."""
    assert wire[0] == 0 and wire[-1] == 0
    return p.cobs_decode(wire[1:-1])


def wire_of(payload: bytes) -> bytes:
    """Frame a payload (body [+ MAC]) the way a sender does, with a correct CRC."""
    raw = payload + struct.pack('<H', p.crc16(payload))
    return b'\x00' + p.cobs_encode(raw) + b'\x00'


def auth_stream(n, counter_start=0, link=p.LinkSettings()):
    """Return n authenticated command frames with distinct values."""
    enc = p.CommandEncoder(KEY, settings=link, counter_start=counter_start)
    return [enc.encode(0.001 * (i % 500), -0.002 * (i % 300)) for i in range(n)]


# --------------------------------------------------------------------------------------------
# CRC and COBS
# --------------------------------------------------------------------------------------------

def test_crc_check_value():
    assert p.crc16(b'123456789') == 0x29B1
    assert reference_crc(b'123456789') == 0x29B1


@given(st.binary(max_size=64))
def test_crc_matches_bitwise_reference(data):
    assert p.crc16(data) == reference_crc(data)


@pytest.mark.parametrize('data, encoded', [
    (b'\x00', b'\x01\x01'),
    (b'\x00\x00', b'\x01\x01\x01'),
    (b'\x00\x11\x00', b'\x01\x02\x11\x01'),
    (b'\x11\x22\x00\x33', b'\x03\x11\x22\x02\x33'),
    (b'\x11\x22\x33\x44', b'\x05\x11\x22\x33\x44'),
    (b'\x11\x00\x00\x00', b'\x02\x11\x01\x01\x01'),
    (bytes(range(1, 255)), b'\xff' + bytes(range(1, 255))),
    (bytes(range(0, 255)), b'\x01\xff' + bytes(range(1, 255))),
    (bytes(range(1, 256)), b'\xff' + bytes(range(1, 255)) + b'\x02\xff'),
    (bytes(range(2, 256)) + b'\x00', b'\xff' + bytes(range(2, 256)) + b'\x01\x01'),
    (bytes(range(3, 256)) + b'\x00\x01', b'\xfe' + bytes(range(3, 256)) + b'\x02\x01'),
    (b'', b'\x01'),
])
def test_cobs_reference_vectors(data, encoded):
    # Vectors of the COBS paper / Wikipedia article.
    assert p.cobs_encode(data) == encoded
    assert p.cobs_decode(encoded) == data


@given(st.binary(max_size=700))
def test_cobs_round_trip_and_overhead(data):
    encoded = p.cobs_encode(data)
    assert 0 not in encoded
    assert p.cobs_decode(encoded) == data
    assert len(encoded) <= len(data) + 1 + len(data) // 254
    if len(data) <= 254:
        assert len(encoded) == len(data) + 1


@pytest.mark.parametrize('bad', [b'', b'\x00', b'\x03\x11', b'\x02\x00', b'\x05\x11\x00\x22\x33'])
def test_cobs_decode_rejects_malformed(bad):
    with pytest.raises(ValueError):
        p.cobs_decode(bad)


# --------------------------------------------------------------------------------------------
# Golden vectors
# --------------------------------------------------------------------------------------------

def test_golden_authenticated_commands_encode():
    enc = p.CommandEncoder(KEY, counter_start=0x12344)
    assert enc.encode(0.5, -0.25).hex() == GOLDEN_SYNC          # first frame is SYNC
    assert enc.encode(1.234, 0.5).hex() == GOLDEN_AUTH
    assert enc.encode(0.0, 0.0, stop=True).hex() == GOLDEN_STOP
    assert enc.counter == 0x12347


def test_golden_authenticated_commands_decode():
    dec = p.FrameDecoder(KEY, last_counter=0x12344)
    frames = dec.feed(bytes.fromhex(GOLDEN_SYNC + GOLDEN_AUTH + GOLDEN_STOP))
    assert frames == [
        p.CommandFrame(seq=0x45, counter=0x12345, v=0.5, omega=-0.25, stop=False,
                       authenticated=True),
        p.CommandFrame(seq=0x46, counter=0x12346, v=1.234, omega=0.5, stop=False,
                       authenticated=True),
        p.CommandFrame(seq=0x47, counter=0x12347, v=0.0, omega=0.0, stop=True,
                       authenticated=True),
    ]
    assert dec.last_counter == 0x12347
    assert dec.stats.frames_ok == 3 and dec.stats.mac_errors == 0


def test_golden_vectors_layout_independently():
    # Recompute MAC and CRC with hmac/hashlib/reference CRC, following the document.
    raw = raw_of(bytes.fromhex(GOLDEN_AUTH))
    body, tag, crc = raw[:6], raw[6:10], raw[10:]
    assert body == struct.pack('<BBhh', 0x48, 0x46, 1234, 500)
    expected_tag = hmac.new(KEY, struct.pack('<I', 0x12346) + body, hashlib.sha256).digest()[:4]
    assert tag == expected_tag
    assert crc == struct.pack('<H', reference_crc(body + tag))
    sync = raw_of(bytes.fromhex(GOLDEN_SYNC))
    assert sync[:9] == struct.pack('<BIhh', 0x4A, 0x12345, 500, -250)
    unauth = raw_of(bytes.fromhex(GOLDEN_UNAUTH))
    assert unauth == struct.pack('<BBhhH', 0x40, 42, -100, 1000,
                                 reference_crc(struct.pack('<BBhh', 0x40, 42, -100, 1000)))


def test_golden_unauthenticated_command():
    assert p.encode_command(-0.1, 1.0, counter=42, key=None).hex() == GOLDEN_UNAUTH
    dec = p.FrameDecoder(None, authenticate=False)
    assert dec.feed(bytes.fromhex(GOLDEN_UNAUTH)) == [
        p.CommandFrame(seq=42, counter=42, v=-0.1, omega=1.0, stop=False,
                       authenticated=False)]


def test_golden_telemetry():
    enc = p.TelemetryEncoder(seq_start=7)
    wire = enc.encode(1.5, -2.25, 0.7854, 0.3, -0.5)
    assert wire.hex() == GOLDEN_TELEMETRY
    assert raw_of(wire)[:10] == struct.pack('<BBhhhbb', 0x50, 7, 1500, -2250, 785, 30, -20)
    dec = p.FrameDecoder(None, authenticate=False)
    assert dec.feed(bytes.fromhex(GOLDEN_TELEMETRY)) == [
        p.TelemetryFrame(seq=7, x=1.5, y=-2.25, theta=0.785, v=0.3, omega=-0.5,
                         saturated=False)]


def test_golden_status():
    # accepted = 70000 is sent modulo 2**16: 4464 = 0x1170; every counter bit-inverted.
    wire = p.encode_status(0x31, STATUS)
    assert wire.hex() == GOLDEN_STATUS and len(wire) == 19
    body = struct.pack('<BBHHHHHBB', 0x60, 0x31, 0xFFFF - 4464, 0xFFFF - 3, 0xFFFF - 7,
                       0xFFFF - 2, 0xFFFF - 1, 0xFF - 5, 0xFF - 1)
    assert raw_of(wire) == body + struct.pack('<H', reference_crc(body))
    assert 0 not in raw_of(wire)      # small counts inverted: no zero byte, one COBS block
    dec = p.FrameDecoder(None, authenticate=False)
    assert dec.feed(bytes.fromhex(GOLDEN_STATUS)) == [p.StatusFrame(
        seq=0x31, status=p.RobotStatus(accepted=4464, crc_errors=3, mac_errors=7, replays=2,
                                       auth_mismatch=1, sequence_gaps=5, watchdog_stops=1))]
    # An authenticating decoder (the robot's) reads robot frames without a key as well.
    assert len(p.FrameDecoder(KEY).feed(wire)) == 1


# --------------------------------------------------------------------------------------------
# Fixed point: round trip, rounding, saturation, non-finite input
# --------------------------------------------------------------------------------------------

def decode_one(wire, key=KEY, **kwargs):
    dec = p.FrameDecoder(key, authenticate=key is not None, **kwargs)
    frames = dec.feed(wire)
    assert len(frames) == 1, dec.stats
    return frames[0]


value = st.floats(min_value=-32.767, max_value=32.767)


@given(value, value, st.booleans(), st.integers(min_value=1, max_value=p.COUNTER_MAX),
       st.booleans())
def test_command_round_trip(v, omega, stop, counter, sync):
    wire = p.encode_command(v, omega, counter=counter, key=KEY, stop=stop, sync=sync)
    last = counter - 1 if sync else max(0, counter - 1)
    frame = decode_one(wire, last_counter=last)
    assert frame.counter == counter and frame.seq == counter & 0xFF
    assert frame.stop == stop and frame.authenticated
    if stop:
        assert frame.v == 0.0 and frame.omega == 0.0
    else:
        # Resolution 1 mm/s and 1 mrad/s: error at most half a unit.
        assert abs(frame.v - v) <= 0.0005 + 1e-12
        assert abs(frame.omega - omega) <= 0.0005 + 1e-12
        assert round(frame.v * 1000) / 1000 == frame.v  # a whole number of mm/s


@given(value, value)
def test_unauthenticated_command_round_trip(v, omega):
    frame = decode_one(p.encode_command(v, omega, counter=5, key=None), key=None)
    assert abs(frame.v - v) <= 0.0005 + 1e-12 and abs(frame.omega - omega) <= 0.0005 + 1e-12
    assert not frame.authenticated


@pytest.mark.parametrize('v, expected', [
    (0.0025, 0.003), (-0.0025, -0.003), (0.0015, 0.002), (0.0004, 0.0), (-0.0006, -0.001),
    (32.767, 32.767), (32.7674, 32.767), (32.7675, 32.767), (40.0, 32.767),
    (-40.0, -32.767), (1e300, 32.767), (-1e300, -32.767),
])
def test_command_rounding_half_away_and_saturation(v, expected):
    frame = decode_one(p.encode_command(v, v, counter=1, key=KEY))
    assert frame.v == expected and frame.omega == expected


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, None, 'fast', True])
def test_non_finite_or_non_number_raises(bad):
    enc = p.CommandEncoder(KEY)
    for args in ((bad, 0.0), (0.0, bad)):
        with pytest.raises(ValueError):
            enc.encode(*args)
        with pytest.raises(ValueError):
            enc.encode(*args, stop=True)
    assert enc.counter == 0  # a rejected input does not use up a counter
    with pytest.raises(ValueError):
        p.TelemetryEncoder().encode(0.0, 0.0, bad, 0.0, 0.0)
    with pytest.raises(ValueError):
        p.encode_command(bad, 0.0, counter=1, key=None)


@given(st.floats(min_value=-32.767, max_value=32.767),
       st.floats(min_value=-32.767, max_value=32.767),
       st.floats(min_value=-100.0, max_value=100.0),
       st.floats(min_value=-1.27, max_value=1.27),
       st.floats(min_value=-3.175, max_value=3.175),
       st.integers(min_value=0, max_value=255))
def test_telemetry_round_trip(x, y, theta, v, omega, seq):
    frame = decode_one(p.encode_telemetry(seq, x, y, theta, v, omega), key=None)
    assert frame.seq == seq and not frame.saturated
    assert abs(frame.x - x) <= 0.0005 + 1e-12 and abs(frame.y - y) <= 0.0005 + 1e-12
    assert -3.142 <= frame.theta <= 3.142
    # Same angle modulo 2 pi, within half a mrad.
    assert abs(math.remainder(frame.theta - theta, 2 * math.pi)) <= 0.0005 + 1e-9
    assert abs(frame.v - v) <= 0.005 + 1e-12
    assert abs(frame.omega - omega) <= 0.0125 + 1e-12


@pytest.mark.parametrize('args, field, expected', [
    ((40.0, 0, 0, 0, 0), 'x', 32.767), ((0, -40.0, 0, 0, 0), 'y', -32.767),
    ((0, 0, 0, 2.0, 0), 'v', 1.27), ((0, 0, 0, 0, -9.0), 'omega', -3.175),
])
def test_telemetry_saturation_sets_flag(args, field, expected):
    frame = decode_one(p.encode_telemetry(0, *args), key=None)
    assert getattr(frame, field) == expected and frame.saturated


counter = st.integers(min_value=0, max_value=1 << 40)


@given(st.integers(min_value=0, max_value=255), counter, counter, counter, counter, counter,
       counter, counter)
def test_status_round_trip(seq, accepted, crc, mac, replays, plain, gaps, stops):
    status = p.RobotStatus(accepted=accepted, crc_errors=crc, mac_errors=mac, replays=replays,
                           auth_mismatch=plain, sequence_gaps=gaps, watchdog_stops=stops)
    frame = decode_one(p.encode_status(seq, status), key=None)
    assert frame == p.StatusFrame(seq=seq, status=status.wrapped())
    for (name, width) in p.STATUS_FIELDS:
        assert getattr(frame.status, name) == getattr(status, name) % (1 << width)


@pytest.mark.parametrize('bad', [-1, True, 1.0, None])
def test_status_counters_must_be_non_negative_ints(bad):
    with pytest.raises(ValueError, match='RobotStatus.mac_errors'):
        p.RobotStatus(mac_errors=bad)
    with pytest.raises(ValueError):
        p.encode_status(256, p.RobotStatus())
    with pytest.raises(ValueError):
        p.TelemetryEncoder().encode_status((1, 2, 3))


def test_telemetry_theta_wraps_instead_of_saturating():
    frame = decode_one(p.encode_telemetry(0, 0, 0, 7 * math.pi / 2, 0, 0), key=None)
    assert frame.theta == -1.571 and not frame.saturated


# --------------------------------------------------------------------------------------------
# Budget
# --------------------------------------------------------------------------------------------

def test_budget_constants_and_limits():
    assert p.BAUD == 9600 and p.RATE_HZ == 50 and p.BUDGET_BYTES_PER_CYCLE == 19.2
    limit = 0.8 * p.BUDGET_BYTES_PER_CYCLE
    cmd = p.wire_bytes_per_cycle(p.FrameType.COMMAND, True)
    tlm = p.wire_bytes_per_cycle(p.FrameType.TELEMETRY, False)
    plain = p.wire_bytes_per_cycle(p.FrameType.COMMAND, False)
    assert cmd == pytest.approx(15.12) and cmd <= limit
    assert tlm == 15.0 and tlm <= limit
    assert plain == 11.0
    # Robot -> laptop: 49 telemetry frames and one STATUS frame of 19 bytes per 50 cycles.
    robot = p.robot_stream_bytes_per_cycle()
    assert p.wire_length(p.FrameType.STATUS, False) == 19 < 19.2   # fits in one cycle
    assert robot == pytest.approx((49 * 15 + 19) / 50) == pytest.approx(15.08)
    assert robot <= limit
    assert p.robot_stream_bytes_per_cycle(12) <= limit < p.robot_stream_bytes_per_cycle(11)
    # The occasional SYNC frame still fits in one cycle (no backlog builds up).
    assert p.wire_length(p.FrameType.COMMAND, True, sync=True) == 18 < 19.2
    with pytest.raises(ValueError):
        p.wire_bytes_per_cycle(p.FrameType.TELEMETRY, True)


def test_budget_matches_real_encoder_output():
    frames = auth_stream(1000)
    assert sum(map(len, frames)) / len(frames) == pytest.approx(
        p.wire_bytes_per_cycle(p.FrameType.COMMAND, True))
    assert all(len(f) - 2 <= p.RADIO_PAYLOAD_MAX for f in frames)
    tlm = p.TelemetryEncoder()
    assert all(len(tlm.encode(i, -i, i, 1, -1)) == 15 for i in range(50))
    assert len(p.CommandEncoder(None, authenticate=False).encode(1, 1)) == 11


def test_sync_period_is_limited_by_budget():
    assert p.LinkSettings(sync_every=9).sync_every == 9
    with pytest.raises(SettingsError, match='sync_every'):
        p.LinkSettings(sync_every=8)
    assert from_mapping(p.LinkSettings, {'replay_window': 64}).replay_window == 64
    with pytest.raises(SettingsError):
        from_mapping(p.LinkSettings, {'window': 64})
    with pytest.raises(SettingsError, match='buffer_cap'):
        p.LinkSettings(buffer_cap=8)
    assert p.LinkSettings(status_every=12).status_every == 12
    with pytest.raises(SettingsError, match='status_every'):
        p.LinkSettings(status_every=11)


def test_robot_stream_schedule_and_load_match_the_real_encoder():
    enc = p.TelemetryEncoder(seq_start=250)
    frames = []
    for k in range(1000):
        if enc.status_due:
            frames.append(enc.encode_status(p.RobotStatus(accepted=k, mac_errors=k % 7)))
        else:
            frames.append(enc.encode(0.001 * k, -0.002 * k, 0.01 * k, 0.5, -0.5))
    assert all(len(f) - 2 <= p.RADIO_PAYLOAD_MAX for f in frames)
    assert sum(map(len, frames)) / len(frames) == pytest.approx(
        p.robot_stream_bytes_per_cycle())
    dec = p.FrameDecoder(None, authenticate=False)
    got = dec.feed(b''.join(frames))
    # One sequence for both kinds: no gaps; STATUS at frames 49, 99, ... (a pose first).
    assert [f.seq for f in got] == [(250 + k) & 0xFF for k in range(1000)]
    kinds = [k for k, f in enumerate(got) if isinstance(f, p.StatusFrame)]
    assert kinds == list(range(49, 1000, 50))
    assert dec.stats.sequence_gaps == 0 and dec.stats.frames_ok == 1000
    assert got[99].status == p.RobotStatus(accepted=99, mac_errors=99 % 7)
    # A lost STATUS frame is a gap of the robot's stream, as a lost pose is.
    dec = p.FrameDecoder(None, authenticate=False)
    dec.feed(b''.join(frames[:49] + frames[50:60]))
    assert dec.stats.sequence_gaps == 1 and dec.stats.frames_lost == 1


def test_status_layout_errors_are_malformed():
    raw = raw_of(p.encode_status(3, STATUS))
    body = raw[:-2]
    dec = p.FrameDecoder(None, authenticate=False)
    for bad in (bytes([0x61]) + body[1:], bytes([0x68]) + body[1:], body[:-1], body + b'\x01',
                bytes([0x70]) + body[1:]):     # reserved bits, AUTH, short, long, type 3
        assert dec.feed(wire_of(bad)) == []
    assert dec.stats.malformed == 5 and dec.stats.crc_errors == 0
    assert len(dec.feed(wire_of(body))) == 1


# --------------------------------------------------------------------------------------------
# Decoder robustness
# --------------------------------------------------------------------------------------------

@hyp_settings(max_examples=300)
@given(st.binary(max_size=3000))
def test_decoder_never_raises_and_accepts_no_garbage(data):
    dec = p.FrameDecoder(KEY)
    assert dec.feed(data) == []
    assert dec.stats.bytes_in == len(data) and dec.stats.frames_ok == 0
    assert dec.buffered <= p.LinkSettings().buffer_cap
    plain = p.FrameDecoder(None, authenticate=False)
    plain.feed(data)  # may in principle accept a CRC-valid frame; must not raise
    assert plain.stats.bytes_in == len(data)


@given(st.binary(max_size=200), st.binary(max_size=200))
def test_frame_survives_garbage_before_and_after(before, after):
    wire = auth_stream(1)[0]
    dec = p.FrameDecoder(KEY)
    frames = dec.feed(before + wire + after)
    assert len(frames) == 1 and frames[0].counter == 1


@given(st.lists(st.integers(min_value=0, max_value=15 * 20), max_size=30))
def test_chunking_does_not_matter(cuts):
    stream = b''.join(auth_stream(20))
    points = sorted({c for c in cuts if c <= len(stream)})
    dec = p.FrameDecoder(KEY)
    frames = []
    for a, b in zip([0] + points, points + [len(stream)]):
        frames += dec.feed(stream[a:b])
    assert [f.counter for f in frames] == list(range(1, 21))


def test_random_garbage_with_zeros_accepts_nothing():
    rng = random.Random(1234)
    garbage = rng.randbytes(1 << 20)
    dec = p.FrameDecoder(KEY)
    for i in range(0, len(garbage), 4096):
        assert dec.feed(garbage[i:i + 4096]) == []
    stats = dec.stats
    assert stats.frames_ok == 0 and stats.bytes_in == 1 << 20
    assert stats.crc_errors + stats.malformed > 1000


def test_memory_bounded_on_endless_non_zero_garbage():
    rng = random.Random(99)
    garbage = bytes(b or 1 for b in rng.randbytes(1 << 20))
    dec = p.FrameDecoder(KEY)
    for i in range(0, len(garbage), 1000):
        dec.feed(garbage[i:i + 1000])
        assert dec.buffered <= 64
    assert dec.stats.overruns >= 1 and dec.stats.frames_ok == 0
    # The first delimiter ends the discarded run: the next frame is decoded.
    assert len(dec.feed(auth_stream(1)[0])) == 1


def test_frame_after_truncated_frame_is_recovered():
    first, second = auth_stream(2)
    for cut in range(1, len(first) - 1):
        dec = p.FrameDecoder(KEY)
        frames = dec.feed(first[:cut] + second)
        assert [f.counter for f in frames] == [2], cut
    # A byte lost in the middle of the first frame.
    dec = p.FrameDecoder(KEY)
    assert [f.counter for f in dec.feed(first[:5] + first[6:] + second)] == [2]
    assert dec.stats.crc_errors + dec.stats.malformed == 1


def flip(data: bytes, bits) -> bytes:
    out = bytearray(data)
    for bit in bits:
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def codewords():
    return {
        'auth': raw_of(auth_stream(2)[1]),
        'sync': raw_of(auth_stream(1)[0]),
        'plain': raw_of(p.encode_command(0.3, -0.2, counter=9, key=None)),
        'telemetry': raw_of(p.encode_telemetry(3, 1.0, 2.0, 0.5, 0.2, 0.1)),
        'status': raw_of(p.encode_status(3, STATUS)),
    }


@pytest.mark.parametrize('name', ['auth', 'sync', 'plain', 'telemetry', 'status'])
def test_crc_detects_every_1_2_3_bit_error_exhaustively(name):
    # The CRC's guarantee (Hamming distance 4 up to 32751 data bits) holds for the bits it
    # covers: body [+ MAC] + CRC before COBS.  Checked exhaustively (64 to 120 bits).
    raw = codewords()[name]
    nbits = 8 * len(raw)
    checked = 0
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(nbits), k):
            bad = flip(raw, bits)
            assert p.crc16(bad[:-2]) != struct.unpack('<H', bad[-2:])[0], bits
            checked += 1
    assert checked == nbits + math.comb(nbits, 2) + math.comb(nbits, 3)


@pytest.mark.parametrize('name, key', [('auth', KEY), ('plain', None), ('telemetry', None),
                                       ('status', None)],
                         ids=['auth', 'plain', 'telemetry', 'status'])
def test_decoder_rejects_every_small_error_on_the_wire(name, key):
    # On the wire a flipped COBS code byte or delimiter moves zeros around, which is not a
    # low-weight error of the CRC codeword, so the guarantee above does not carry over; this
    # checks the whole pipeline (COBS, length, CRC, MAC) exhaustively on every 1-, 2- and
    # 3-bit error of the 11- to 19-byte wire frame, delimiters included.
    wire = b'\x00' + p.cobs_encode(codewords()[name]) + b'\x00'
    dec = p.FrameDecoder(key, authenticate=key is not None)
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(8 * len(wire)), k):
            assert dec.feed(flip(wire, bits)) == [], bits
    assert dec.stats.frames_ok == 0
    dec.feed(b'\x00')
    assert len(dec.feed(wire)) == 1  # not wedged


def test_zero_bytes_expose_a_frame_to_cobs_reframing_at_the_crc_probability():
    # The limit of the test above: a frame whose raw bytes hold zeros (here a pose at the
    # origin, standing still) has several COBS code bytes, and a flipped code byte moves
    # zeros around, which the length checks do not see; the CRC then rejects the result
    # with probability 1 - 2**-16 only.  Every 1- and 2-bit error is still rejected; of
    # the 3-bit errors a few are not, each with a flipped code byte (none in the data).
    # Hence STATUS counters are sent bit-inverted (no zero byte for small counts).
    raw = raw_of(p.encode_telemetry(3, 0.0, 0.1, 0.0, 0.0, 0.0))
    assert raw.count(0) >= 5
    encoded = p.cobs_encode(raw)
    wire = b'\x00' + encoded + b'\x00'
    codes, at = {1}, 1             # wire offsets of the COBS code bytes
    while at + encoded[at - 1] < len(wire) - 1:
        at += encoded[at - 1]
        codes.add(at)
    dec = p.FrameDecoder(None, authenticate=False)
    accepted, touching = [], 0
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(8 * len(wire)), k):
            on_code = any(bit // 8 in codes for bit in bits)
            touching += on_code
            if dec.feed(flip(wire, bits)):
                accepted.append((k, on_code))
            dec.feed(b'\x00')
    assert all(k == 3 and on_code for k, on_code in accepted), accepted
    assert len(accepted) <= touching / 2 ** 16, (len(accepted), touching)


# --------------------------------------------------------------------------------------------
# Authentication and replay protection
# --------------------------------------------------------------------------------------------

def test_forged_tampered_and_wrong_key_commands_are_rejected():
    wire = auth_stream(2)[1]  # counter 2, non-sync
    raw = raw_of(wire)
    body = raw[:6]
    rng = random.Random(5)
    dec = p.FrameDecoder(KEY, last_counter=1)
    # Forged: random MAC, correct CRC.
    for _ in range(200):
        assert dec.feed(wire_of(body + rng.randbytes(4))) == []
    assert dec.stats.mac_errors == 200
    # Tampered: one bit of v flipped, CRC recomputed by the attacker.
    for bit in range(16, 48):
        assert dec.feed(wire_of(flip(raw[:10], [bit]))) == []
    assert dec.stats.mac_errors == 232
    # Wrong key, otherwise a perfectly valid frame.
    other = p.CommandEncoder(OTHER_KEY, counter_start=1).encode(0.002, 0.0)
    assert dec.feed(other) == []
    assert dec.stats.mac_errors == 233 and dec.stats.crc_errors == 0
    assert dec.last_counter == 1
    assert len(dec.feed(wire)) == 1  # the genuine frame still passes afterwards


def test_forged_sync_cannot_move_the_counter():
    body = struct.pack('<BIhh', 0x4A, 0xFFFFFFF0, 1000, 0)
    dec = p.FrameDecoder(KEY)
    assert dec.feed(wire_of(body + b'\x01\x02\x03\x04')) == []
    assert dec.stats.mac_errors == 1 and dec.last_counter == 0


def test_replays_are_rejected_and_counted():
    frames = auth_stream(40)
    dec = p.FrameDecoder(KEY)
    assert len(dec.feed(frames[0] + frames[1])) == 2
    assert dec.feed(frames[1]) == []                   # immediate duplicate
    assert dec.stats.replays == 1
    assert len(dec.feed(b''.join(frames[2:30]))) == 28
    assert dec.feed(frames[10] + frames[0] + frames[25]) == []  # old, old SYNC, old
    assert dec.stats.replays == 4 and dec.stats.mac_errors == 0
    assert len(dec.feed(frames[30])) == 1


def test_very_old_replay_is_rejected():
    frames = auth_stream(600)
    dec = p.FrameDecoder(KEY)
    assert len(dec.feed(b''.join(frames))) == 600
    for old in (frames[5], frames[300], frames[343]):  # 595, 300 and 257 counters old
        assert dec.feed(old) == []
    assert dec.stats.replays + dec.stats.mac_errors == 3
    assert dec.last_counter == 600


def test_authentication_must_be_disabled_explicitly():
    for cls in (p.CommandEncoder, p.FrameDecoder):
        with pytest.raises(ValueError, match='authenticate=False'):
            cls(None)
        with pytest.raises(ValueError):
            cls(KEY, authenticate=False)
        cls(None, authenticate=False)
        with pytest.raises(ValueError) as err:
            cls(b'0123456789abcde')  # 15 bytes
        assert '0123456789abcde' not in str(err.value)
        with pytest.raises(ValueError):
            cls(bytes(65))


def test_authentication_mode_mismatch_is_rejected():
    dec = p.FrameDecoder(KEY)
    assert dec.feed(p.encode_command(0.1, 0.0, counter=1, key=None)) == []
    plain = p.FrameDecoder(None, authenticate=False)
    assert plain.feed(auth_stream(1)[0]) == []
    assert dec.stats.auth_mismatch == 1 and plain.stats.auth_mismatch == 1


def test_wrap_around_over_300_frames():
    for link in (p.LinkSettings(), p.LinkSettings(sync_every=250)):
        dec = p.FrameDecoder(KEY, settings=link)
        frames = dec.feed(b''.join(auth_stream(300, counter_start=100, link=link)))
        assert [f.counter for f in frames] == list(range(101, 401))
        assert [f.seq for f in frames] == [c & 0xFF for c in range(101, 401)]
        assert dec.stats.sequence_gaps == 0 and dec.stats.replays == 0
    enc = p.CommandEncoder(None, authenticate=False)
    dec = p.FrameDecoder(None, authenticate=False)
    frames = dec.feed(b''.join(enc.encode(0.1, 0.1) for _ in range(300)))
    assert [f.counter for f in frames] == list(range(1, 301))
    tlm = p.TelemetryEncoder(seq_start=200)
    frames = dec.feed(b''.join(tlm.encode(0, 0, 0, 0, 0) for _ in range(300)))
    assert [f.seq for f in frames] == [(200 + i) & 0xFF for i in range(300)]
    assert dec.stats.frames_ok == 600 and dec.stats.sequence_gaps == 0


def test_gaps_are_counted():
    dropped = {5, 10, 11, 12, 255, 256, 257}
    frames = auth_stream(300)
    dec = p.FrameDecoder(KEY)
    got = dec.feed(b''.join(f for i, f in enumerate(frames) if i not in dropped))
    assert len(got) == 300 - len(dropped)
    assert dec.stats.sequence_gaps == 3 and dec.stats.frames_lost == 7
    assert dec.stats.largest_gap == 3                # 10, 11, 12 and 255, 256, 257
    tlm = p.TelemetryEncoder()
    tframes = [tlm.encode(i, 0, 0, 0, 0) for i in range(300)]
    tdec = p.FrameDecoder(None, authenticate=False)
    got = tdec.feed(b''.join(f for i, f in enumerate(tframes) if i not in dropped))
    assert len(got) == 300 - len(dropped)
    assert tdec.stats.sequence_gaps == 3 and tdec.stats.frames_lost == 7
    assert tdec.stats.largest_gap == 3


def test_outage_beyond_window_recovers_at_next_sync():
    frames = auth_stream(400)  # SYNC at frames 0, 25, 50, ...
    dec = p.FrameDecoder(KEY)
    assert len(dec.feed(b''.join(frames[:10]))) == 10
    # 200 frames lost (> replay_window = 128): frames 210..224 cannot be placed.
    assert dec.feed(b''.join(frames[210:225])) == []
    assert dec.stats.mac_errors == 15
    got = dec.feed(b''.join(frames[225:240]))
    assert [f.counter for f in got] == list(range(226, 241))
    assert dec.stats.frames_lost == 215 and dec.stats.largest_gap == 215


def test_rebooted_receiver_resyncs_on_sync_frame():
    frames = auth_stream(80, counter_start=5_000_000)
    dec = p.FrameDecoder(KEY)  # robot lost its counter: last_counter = 0
    got = dec.feed(b''.join(frames[30:80]))
    assert got[0].counter == 5_000_051 and len(got) == 30  # from the SYNC at frame 50 on
    # A receiver that persisted a higher counter rejects the whole stream as replays.
    dec = p.FrameDecoder(KEY, last_counter=6_000_000)
    assert dec.feed(b''.join(frames)) == []
    assert dec.stats.replays == 4  # the SYNC frames; the others cannot be placed
    assert dec.stats.mac_errors == 76


def test_unauthenticated_stream_resyncs_after_sender_restart():
    dec = p.FrameDecoder(None, authenticate=False)
    assert len(dec.feed(b''.join(p.encode_telemetry(s, 0, 0, 0, 0, 0)
                                 for s in range(100, 140)))) == 40
    # The robot restarts at seq 20, which looks 119 frames old (outside the 128 window).
    got = dec.feed(b''.join(p.encode_telemetry(s, 0, 0, 0, 0, 0) for s in range(20, 30)))
    assert [f.seq for f in got] == list(range(23, 30))
    assert dec.stats.resyncs == 1 and dec.stats.replays == 3


channel_op = st.one_of(
    st.tuples(st.just('send'), st.integers(0, 0)),
    st.tuples(st.just('drop'), st.integers(1, 200)),
    st.tuples(st.just('replay'), st.integers(1, 400)),
    st.tuples(st.just('corrupt'), st.integers(0, 10 ** 6)),
    st.tuples(st.just('truncate'), st.integers(1, 14)),
    st.tuples(st.just('garbage'), st.integers(0, 10 ** 6)),
)


@hyp_settings(max_examples=150, deadline=None)
@given(st.lists(channel_op, max_size=60))
def test_hostile_channel_accepts_only_fresh_genuine_frames(ops):
    # A channel that drops, replays, corrupts, truncates and injects: whatever it does, the
    # receiver accepts only frames that were sent, each once, with increasing counters.
    enc = p.CommandEncoder(KEY)
    sent = {}
    history = []
    dec = p.FrameDecoder(KEY)
    accepted = []
    for op, arg in ops:
        frame = enc.encode(0.001 * (enc.counter % 997), -0.001 * (enc.counter % 991))
        sent[enc.counter] = frame
        history.append(frame)
        rng = random.Random(arg)
        if op == 'send':
            chunk = frame
        elif op == 'drop':
            for _ in range(arg - 1):
                enc.encode(0.0, 0.0)
            continue
        elif op == 'replay':
            chunk = history[max(0, len(history) - 1 - arg)]
        elif op == 'corrupt':
            chunk = flip(frame, [rng.randrange(8 * len(frame))])
        elif op == 'truncate':
            chunk = frame[:arg]
        else:
            chunk = rng.randbytes(rng.randrange(40)) + frame
        accepted += dec.feed(chunk)
    counters = [f.counter for f in accepted]
    assert counters == sorted(set(counters))
    for f in accepted:
        assert p.FrameDecoder(KEY, last_counter=f.counter - 1).feed(sent[f.counter]) == [f]
    assert dec.stats.frames_ok == len(accepted)


def test_counter_exhaustion_raises():
    enc = p.CommandEncoder(KEY, counter_start=p.COUNTER_MAX - 1)
    frame = decode_one(enc.encode(0, 0), last_counter=p.COUNTER_MAX - 1)
    assert frame.counter == p.COUNTER_MAX
    with pytest.raises(OverflowError):
        enc.encode(0, 0)


# --------------------------------------------------------------------------------------------
# The robot's counters, extended on the laptop
# --------------------------------------------------------------------------------------------

def test_robot_counters_extend_the_wrapped_wire_values():
    counters = p.RobotCounters()
    assert counters.totals is None
    first = counters.update(p.RobotStatus(accepted=65530, mac_errors=3, sequence_gaps=250))
    assert first == p.RobotStatus(accepted=65530, mac_errors=3, sequence_gaps=250)
    # accepted wraps 65530 -> 14 (+20), sequence_gaps 250 -> 4 (+10): increments stay right.
    step = counters.update(p.RobotStatus(accepted=70000 % 65536, mac_errors=5,
                                         sequence_gaps=260 % 256))
    assert step == p.RobotStatus(accepted=4470, mac_errors=2, sequence_gaps=10)
    assert counters.totals == p.RobotStatus(accepted=70000, mac_errors=5, sequence_gaps=260)
    assert counters.restarts == 0 and counters.frames == 2
    # The robot restarted: its counters went back; the new values are new.
    step = counters.update(p.RobotStatus(accepted=40, mac_errors=1))
    assert step == p.RobotStatus(accepted=40, mac_errors=1)
    assert counters.restarts == 1
    assert counters.totals == p.RobotStatus(accepted=70040, mac_errors=6, sequence_gaps=260)
    # A restart (seen on accepted, 1000 -> 30) restarts every counter: mac_errors 1 -> 3
    # then counts 3 new failures, not 2, although it did not go backwards itself.
    counters.update(p.RobotStatus(accepted=1000, mac_errors=1))
    step = counters.update(p.RobotStatus(accepted=30, mac_errors=3))
    assert step == p.RobotStatus(accepted=30, mac_errors=3) and counters.restarts == 2


@given(st.lists(st.tuples(*[st.integers(min_value=0, max_value=(1 << (w - 1)) - 1)
                            for _, w in p.STATUS_FIELDS]), min_size=1, max_size=40))
def test_robot_counters_are_exact_below_half_the_range_per_frame(steps):
    # Whatever the increments between two STATUS frames (below half the wire range), the
    # extended totals equal the robot's true totals, across any number of wraps.
    true = dict.fromkeys((name for name, _ in p.STATUS_FIELDS), 0)
    counters = p.RobotCounters()
    for increments in steps:
        for (name, _), inc in zip(p.STATUS_FIELDS, increments):
            true[name] += inc
        counters.update(p.RobotStatus(**true).wrapped())
        assert counters.totals == p.RobotStatus(**true)
    assert counters.restarts == 0


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

SECRET = bytes(range(100, 132))


def assert_secret_absent(message: str):
    for form in (SECRET.hex(), SECRET.hex().upper(), repr(SECRET), SECRET.hex()[:16]):
        assert form not in message


def test_load_key_from_hex_file_raw_file_and_env(tmp_path, monkeypatch):
    hex_file = tmp_path / 'key.hex'
    hex_file.write_text(SECRET.hex() + '\n')
    assert p.load_key(str(hex_file), None) == SECRET
    raw_file = tmp_path / 'key.bin'
    raw_file.write_bytes(SECRET)
    assert p.load_key(str(raw_file), None) == SECRET
    monkeypatch.setenv('T3MPC_TEST_KEY', SECRET.hex().upper())
    assert p.load_key(None, 'T3MPC_TEST_KEY') == SECRET


def test_load_key_errors_never_show_the_key(tmp_path, monkeypatch):
    short = SECRET[:15]
    cases = []
    f = tmp_path / 'short.hex'
    f.write_text(short.hex())
    cases.append((str(f), None))
    f = tmp_path / 'long.bin'
    f.write_bytes(SECRET * 3)
    cases.append((str(f), None))
    f = tmp_path / 'odd.hex'
    f.write_text(SECRET.hex() + 'a')
    cases.append((str(f), None))
    cases.append((str(tmp_path / 'missing'), None))
    monkeypatch.setenv('T3MPC_BAD_HEX', SECRET.hex() + 'zz')
    cases.append((None, 'T3MPC_BAD_HEX'))
    monkeypatch.setenv('T3MPC_SHORT', SECRET.hex()[:30])
    cases.append((None, 'T3MPC_SHORT'))
    cases.append((None, 'T3MPC_UNSET_VARIABLE_XYZ'))
    cases.append((None, None))
    cases.append((str(f), 'T3MPC_SHORT'))
    for path, env in cases:
        with pytest.raises(ValueError) as err:
            p.load_key(path, env)
        message = str(err.value)
        assert_secret_absent(message)
        assert err.value.__cause__ is None
        assert err.value.__context__ is None or err.value.__suppress_context__
        if path is not None and env is None:
            assert path in message
        if env is not None and path is None:
            assert env in message
    with pytest.raises(ValueError, match='15 bytes'):
        p.load_key(str(tmp_path / 'short.hex'), None)


# --------------------------------------------------------------------------------------------
# LoadMeter: the bridge's load judgement
# --------------------------------------------------------------------------------------------

def _drive(meter, rate, seconds, t0=0.0, stall_at=None, stall=0.0, counts=(0, 0)):
    """
    Feed a LoadMeter as the bridge does: a read every 5 ms, a report every second.

    Bytes arrive at ``rate`` per second each way; during a stall (no reads, no reports,
    from ``stall_at`` for ``stall`` s) they wait in the port and the first read after it
    takes them all.  After the stall the report runs before the read, the order that puts
    the late bytes into the next window.  Returns the over_budget flags of the reports.
    """
    out, arrived_in = counts
    read_in = arrived_in
    t, next_report, flags = t0, t0 + 1.0, []
    while t < t0 + seconds:
        if stall_at is not None and stall_at <= t < stall_at + stall:
            t = stall_at + stall
            arrived = rate * t
            meter.sample(t, int(rate * t), read_in)   # report first, the backlog not yet read
            flags.append(meter.over_budget)
            next_report = t + 1.0
            meter.poll(t)
            read_in = int(arrived)
            continue
        t += 0.005
        meter.poll(t)
        read_in = int(rate * t)
        if t >= next_report:
            meter.sample(t, int(rate * t), read_in)
            flags.append(meter.over_budget)
            next_report += 1.0
    return flags


def test_load_meter_a_stall_is_not_over_budget_but_a_flood_is():
    budget = 960.0
    largest = p.wire_length(p.FrameType.STATUS, False)
    steady = 15.08 * 50          # the robot's stream, 754 bytes/s (78.5 %)
    meter = p.LoadMeter(budget, largest, 10.0)
    meter.reset(0.0)
    flags = _drive(meter, steady, 25.0, stall_at=3.0, stall=0.6)
    assert not any(flags)
    assert meter.rates[1] == pytest.approx(steady, rel=0.02)
    # Without the stall allowance the same run is judged over budget once the window
    # starts just after the stall (10 s later): what the allowance is for.
    naive = p.LoadMeter(budget, largest, 10.0)
    naive.poll = lambda now: None
    naive.reset(0.0)
    assert any(_drive(naive, steady, 25.0, stall_at=3.0, stall=0.6))
    # A robot sending at 1.2 x the limit is over budget, stall or not.
    flood = p.LoadMeter(budget, largest, 10.0)
    flood.reset(0.0)
    flags = _drive(flood, 1.2 * 0.8 * budget, 12.0, stall_at=3.0, stall=0.6)
    assert flags[-1] and sum(flags) >= len(flags) - 2
