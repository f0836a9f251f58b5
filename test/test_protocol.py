"""Tests of the radio-link wire protocol v3 (t3mpc_ros.link, docs/protocol.md)."""

import hashlib
import itertools
import math
import os
from pathlib import Path
import random
import re
import struct

from hypothesis import given, settings as hyp_settings, strategies as st
from hypothesis.stateful import invariant, rule, RuleBasedStateMachine
import pytest

from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.link import reference as p

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
EPOCH = 0x1A2B3C4D
K = p.CommandKind
ROOT = Path(__file__).resolve().parent.parent

# Golden vectors of docs/protocol.md section 14 (wire bytes, both delimiters included).
GOLDEN = {
    'hello': '0005cf452301025001010107de653a5e2ec000',
    'sync': '0005ca4623010c65a5cf79819cd734aeae6200',
    'normal': '000dc876899409ad0e3e73c88f0f00',
    'stop': '000dcc876cd0e1c639f11d3a7e9a00',
    'plain': '0009c02a9cffe8038c1100',
    'telemetry': '000dd007dc0536f711031eecadde00',
    'announce': '0008e00c4d3c2b1a0308467b725a8f29b900',
    'page1': '0010e12a8feefcfff8fffa66947bfadbac00',
    'boot': '0002e0054d3c2b1a010107da4c1b03a58700',
    'sync7': '0005ca4623010c65a5cf7981c659fd7ed43800',
    'telemetry_enc': '000dd007e2337bd145685f57b7e300',
    'page4': '0010e416d7fffeffe7fff9d0b929336c4c00',
    'boot7': '0002e0054d3c2b1a0101078d5ffe05013600',
}
K_CMD = bytes.fromhex('d692f9619576c13eadc889ffaa6c372c6037c4f598c29edd07ef0903c3c991d1')
K_TLM = bytes.fromhex('7d5755defb134fb07f3cd0366545b28b4ecc2c11e65dfcbcc3bc917811048461')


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


def ref_mac(message: bytes) -> bytes:
    """HMAC-SHA256 truncated to 4 bytes, written from hashlib (not the module's mac4)."""
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in KEY.ljust(64, b'\x00')) + message).digest()
    return hashlib.sha256(bytes(b ^ 0x5C for b in KEY.ljust(64, b'\x00')) + inner).digest()[:4]


def plain_bodies(tick: int, x0: float):
    """Return the clear telemetry bodies of the golden block ending before seal ``tick``."""
    return [struct.pack('<BBhhhbb', 0xD0, (tick - 9 + i) & 0xFF,
                        int(round(1000 * x0)) + 10 * i, 500, 250, 50, 0) for i in range(9)]


def ref_keystream(key: bytes, block: int, nonce: bytes) -> bytes:
    """One ChaCha20 block (the module's block function, checked against RFC 8439 below)."""
    return p.chacha20_block(key, block, nonce)


def ref_encrypt_body(body: bytes, tick: int, epoch: int = EPOCH) -> bytes:
    """Encrypt a telemetry body as section 6.3 says, from K_TLM and the block function."""
    stream = ref_keystream(K_TLM, tick >> 3, struct.pack('<I', epoch) + bytes(8))
    offset = 8 * (tick % 8)
    return body[:2] + bytes(a ^ b for a, b in zip(body[2:], stream[offset:offset + 8]))


def block_bodies(tick: int, x0: float):
    """Return the golden block's bodies as sent (encrypted) before seal tick ``tick``."""
    return [ref_encrypt_body(body, tick - 9 + i)
            for i, body in enumerate(plain_bodies(tick, x0))]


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
# Golden vectors: the module reproduces them, and they follow from the document's layouts
# (struct packing and a hashlib HMAC written here, not the module's builders)
# --------------------------------------------------------------------------------------------

def test_chacha20_block_is_rfc_8439():
    # RFC 8439 section 2.3.2: key 00..1f, nonce 00 00 00 09 00 00 00 4a 00 00 00 00, counter 1.
    block = p.chacha20_block(bytes(range(32)), 1, bytes.fromhex('000000090000004a00000000'))
    assert block.hex() == (
        '10f1e7e4d13b5915500fdd1fa32071c4c7d1f4c733c068030422aa9ac3d46c4e'
        'd2826446079faa0914c2d705d98b02a2b5129cd1de164eb9cbd083e8a2503c4e')
    # Section 2.4.2: the sunscreen text from counter 1.
    text = (b"Ladies and Gentlemen of the class of '99: If I could offer you only one tip "
            b'for the future, sunscreen would be it.')
    cipher = p.chacha20_xor(bytes(range(32)), 1, bytes.fromhex('000000000000004a00000000'),
                            text)
    assert cipher.hex() == (
        '6e2e359a2568f98041ba0728dd0d6981e97e7aec1d4360c20a27afccfd9fae0b'
        'f91b65c5524733ab8f593dabcd62b3571639d624e65152ab8f530c359f0861d8'
        '07ca0dbf500d6a6156a38e088a22b65e52bc514d16ccf806818ce91ab7793736'
        '5af90bbf74a35be6b40b8eedf2785e42874d')
    assert p.chacha20_xor(bytes(range(32)), 1, bytes.fromhex('000000000000004a00000000'),
                          cipher) == text
    with pytest.raises(p.ProtocolError, match='32-byte key'):
        p.chacha20_block(bytes(31), 0, bytes(12))


def test_derived_keys_and_epochs_are_the_documented_hmacs():
    def hmac_full(key, message):
        inner = hashlib.sha256(bytes(b ^ 0x36 for b in key.ljust(64, b'\x00')) + message)
        return hashlib.sha256(bytes(b ^ 0x5C for b in key.ljust(64, b'\x00'))
                              + inner.digest()).digest()

    keys = p.LinkKeys(KEY)
    assert keys.k_cmd == hmac_full(KEY, b'KC') == K_CMD
    assert keys.k_tlm == hmac_full(KEY, b'KT') == K_TLM
    assert p.robot_key(KEY, 7) == hmac_full(KEY, b'I\x07\x00')
    assert p.robot_key(KEY, 7).hex() == \
        'fcdeaaf303cf0bef00ea9c560fbd820168e9482f46bde7a7a15b3319a069db8e'
    assert p.robot_key(KEY, 1) != p.robot_key(KEY, 2)
    entropy = bytes(range(8))
    expected = struct.unpack('<I', hmac_full(KEY, b'E' + struct.pack('<HIH', 7, 5, 1)
                                             + entropy)[:4])[0]
    assert p.derive_epoch(KEY, 7, 5, 1, entropy) == expected == 0xFC9C9EF0
    assert p.derive_epoch(KEY, 0, 0, 0, bytes(8)) == 0x972B8782
    # Every input moves the epoch: an erased EEPROM (boot count back to 0) with new entropy
    # does not repeat one.
    assert len({p.derive_epoch(KEY, 7, 5, 1, entropy), p.derive_epoch(KEY, 6, 5, 1, entropy),
                p.derive_epoch(KEY, 7, 4, 1, entropy), p.derive_epoch(KEY, 7, 5, 0, entropy),
                p.derive_epoch(KEY, 7, 5, 1, bytes(8))}) == 5
    for bad in (-1, 65536, True, 1.0):
        with pytest.raises(p.ProtocolError, match='robot_id'):
            p.robot_key(KEY, bad)
    with pytest.raises(p.ProtocolError, match='entropy'):
        p.derive_epoch(KEY, 0, 0, 0, bytes(7))


def test_golden_commands_from_the_module():
    assert p.command_frame(K.HELLO, 0, 0, counter=0x12345, key=KEY).hex() == GOLDEN['hello']
    assert p.command_frame(K.SYNC, 0.5, -0.25, counter=0x12346, key=KEY, epoch=EPOCH,
                           echo_tick=773).hex() == GOLDEN['sync']
    assert p.command_frame(K.NORMAL, 1.234, 0.5, counter=0x12347, key=KEY, epoch=EPOCH,
                           echo_tick=774).hex() == GOLDEN['normal']
    assert p.command_frame(K.NORMAL, 9.0, 9.0, counter=0x12348, key=KEY, epoch=EPOCH,
                           echo_tick=775, stop=True).hex() == GOLDEN['stop']
    assert p.command_frame(K.PLAIN, -0.1, 1.0, counter=42).hex() == GOLDEN['plain']
    assert p.telemetry_frame(7, 1.5, -2.25, 0.7854, 0.3, -0.5).hex() == GOLDEN['telemetry']
    assert p.command_frame(K.SYNC, 0.5, -0.25, counter=0x12346, key=KEY, epoch=EPOCH,
                           echo_tick=773, robot_id=7).hex() == GOLDEN['sync7']
    assert p.telemetry_frame(7, 1.5, -2.25, 0.7854, 0.3, -0.5, key=KEY, epoch=EPOCH,
                             tick=775).hex() == GOLDEN['telemetry_enc']


def test_golden_commands_follow_the_documented_layout():
    def command(head, values, epoch, counter, echo, robot_id=0):
        if head[0] != 0xCF:        # HELLO is not encrypted
            stream = ref_keystream(K_CMD, counter >> 4, bytes(12))
            offset = 4 * (counter % 16)
            values = bytes(a ^ b for a, b in zip(values, stream[offset:offset + 4]))
        body = head + values
        message = b'C' + struct.pack('<HIII', robot_id, epoch, counter, echo) + body
        return wire_of(body + ref_mac(message)).hex()

    assert command(struct.pack('<BIB', 0xCF, 0x12345, 0x50), bytes(4), 0, 0x12345, 0) == \
        GOLDEN['hello']
    assert command(struct.pack('<BIB', 0xCA, 0x12346, 0x65), struct.pack('<hh', 500, -250),
                   EPOCH, 0x12346, 773) == GOLDEN['sync']
    assert command(struct.pack('<BIB', 0xCA, 0x12346, 0x65), struct.pack('<hh', 500, -250),
                   EPOCH, 0x12346, 773, robot_id=7) == GOLDEN['sync7']
    assert command(struct.pack('<BB', 0xC8, 0x76), struct.pack('<hh', 1234, 500), EPOCH,
                   0x12347, 774) == GOLDEN['normal']
    assert command(struct.pack('<BB', 0xCC, 0x87), bytes(4), EPOCH, 0x12348, 775) == \
        GOLDEN['stop']
    assert wire_of(struct.pack('<BBhh', 0xC0, 42, -100, 1000)).hex() == GOLDEN['plain']
    clear = struct.pack('<BBhhhbb', 0xD0, 7, 1500, -2250, 785, 30, -20)
    assert wire_of(clear).hex() == GOLDEN['telemetry']
    assert wire_of(ref_encrypt_body(clear, 775)).hex() == GOLDEN['telemetry_enc']


def test_golden_seals_from_the_module_and_the_layout():
    keys = p.LinkKeys(KEY)
    bodies = block_bodies(780, 1.0)
    assert plain_bodies(780, 1.0) == [
        p.telemetry_body((771 + i) & 0xFF, 1.0 + 0.01 * i, 0.5, 0.25, 0.5, 0.0)
        for i in range(9)]
    assert bodies == [p.telemetry_cipher(body, keys, EPOCH, 771 + i)
                      for i, body in enumerate(plain_bodies(780, 1.0))]
    announce = p.seal_frame(780, p.announce_payload(EPOCH, 780, 0x12346), bodies, key=KEY,
                            epoch=EPOCH, echo_counter=0x12346)
    assert announce.hex() == GOLDEN['announce']
    seal_body = struct.pack('<BBIHB', 0xE0, 780 & 0xFF, EPOCH, 780 >> 8, 0x46)
    message = b'R' + struct.pack('<HII', 0, EPOCH, 780) + b''.join(bodies) + seal_body + \
        struct.pack('<I', 0x12346)
    assert len(message) == 114
    assert wire_of(seal_body + ref_mac(message)).hex() == GOLDEN['announce']
    counts = {'accepted': 70000, 'crc_errors': 3, 'mac_errors': 7, 'sequence_gaps': 5}
    assert p.seal_page(810) == 1 and p.seal_page(790) == 4
    page = p.seal_frame(810, p.status_payload(1, counts), block_bodies(810, 1.21), key=KEY,
                        epoch=EPOCH)
    assert page.hex() == GOLDEN['page1']
    seal_body = struct.pack('<BBHHHB', 0xE1, 810 & 0xFF, 0xFFFF - 4464, 0xFFFF - 3, 0xFFFF - 7,
                            0xFF - 5)
    message = b'R' + struct.pack('<HII', 0, EPOCH, 810) + b''.join(block_bodies(810, 1.21)) + \
        seal_body
    assert len(message) == 110
    assert wire_of(seal_body + ref_mac(message)).hex() == GOLDEN['page1']
    counts4 = {'dropped': 40, 'overruns': 1, 'failsafe_held': 24, 'hello': 6}
    page4 = p.seal_frame(790, p.status_payload(4, counts4), block_bodies(790, 1.09), key=KEY,
                         epoch=EPOCH)
    assert page4.hex() == GOLDEN['page4']
    seal_body = struct.pack('<BBHHHB', 0xE4, 790 & 0xFF, 0xFFFF - 40, 0xFFFF - 1, 0xFFFF - 24,
                            0xFF - 6)
    message = b'R' + struct.pack('<HII', 0, EPOCH, 790) + b''.join(block_bodies(790, 1.09)) + \
        seal_body
    assert wire_of(seal_body + ref_mac(message)).hex() == GOLDEN['page4']
    for robot_id, name in ((0, 'boot'), (7, 'boot7')):
        boot = p.seal_frame(0, p.announce_payload(EPOCH, 0, 0), [], key=KEY, epoch=EPOCH,
                            robot_id=robot_id)
        assert boot.hex() == GOLDEN[name]
        seal_body = struct.pack('<BBIHB', 0xE0, 0, EPOCH, 0, 0)
        message = b'R' + struct.pack('<HII', robot_id, EPOCH, 0) + seal_body + \
            struct.pack('<I', 0)
        assert wire_of(seal_body + ref_mac(message)).hex() == GOLDEN[name]


def test_every_golden_vector_of_the_document_is_tested_here():
    text = (ROOT / 'docs' / 'protocol.md').read_text()
    section = text[text.index('## 14. Golden vectors'):text.index('## 15.')]
    wires = re.findall(r'wire:((?:\s+[0-9a-f]{2})+)', section)
    assert sorted(''.join(w.split()) for w in wires) == sorted(GOLDEN.values())


def robot_at(tick: int, epoch: int = EPOCH, key=KEY, **settings) -> p.RobotLink:
    """Return a RobotLink in ``epoch`` whose newest frame is ``tick``."""
    robot = p.RobotLink(key, key is not None, p.LinkSettings(**settings), epoch=epoch)
    for _ in range(tick + 1):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    return robot


def test_golden_commands_are_accepted_as_the_document_says():
    robot = robot_at(775)
    frames = [bytes.fromhex(GOLDEN[name]) for name in ('sync', 'normal', 'stop')]
    accepted = robot.feed(b''.join(frames))
    assert [(c.counter, c.age_ticks, c.stop) for c in accepted] == [
        (0x12346, 2, False), (0x12347, 1, False)]
    assert accepted[0].v == 0.5 and accepted[0].omega == -0.25
    assert accepted[1].v == 1.234 and accepted[1].omega == 0.5
    assert robot.counts['dropped'] == 1 and robot.counts['accepted'] == 2
    robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)                    # tick 776: a new budget
    stop, = robot.feed(frames[2])
    assert (stop.counter, stop.age_ticks, stop.stop, stop.v, stop.omega) == (
        0x12348, 1, True, 0.0, 0.0)
    assert robot.feed(frames[2]) == [] and robot.counts['replays'] == 1
    robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert robot.feed(frames[1]) == [] and robot.counts['mac_errors'] == 1
    late = robot_at(786)
    assert late.feed(frames[0] + frames[1]) == [] and late.counts['stale'] == 2
    unplaced = robot_at(775)
    assert unplaced.feed(frames[1]) == [] and unplaced.counts['unsynced'] == 1
    assert late.counts['mac_errors'] == unplaced.counts['mac_errors'] == 0
    assert late.counts['dropped'] == unplaced.counts['dropped'] == 0
    hello = robot_at(775)
    assert hello.feed(bytes.fromhex(GOLDEN['hello'])) == []
    assert hello.echo_counter == 0x12345 and hello.counts['hello'] == 1
    # robot_id binds: robot 7 takes (j), robot 0 does not, and the reverse for (b).
    seven = p.RobotLink(KEY, robot_id=7, epoch=EPOCH)
    zero = robot_at(775)
    for _ in range(776):
        seven.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert [c.counter for c in seven.feed(bytes.fromhex(GOLDEN['sync7']))] == [0x12346]
    assert seven.feed(frames[0]) == [] and seven.counts['mac_errors'] == 1
    assert zero.feed(bytes.fromhex(GOLDEN['sync7'])) == [] and zero.counts['mac_errors'] == 1


def test_golden_seals_verify_at_the_laptop():
    bridge = p.BridgeLink(KEY, counter_start=0x12346 + 50)   # the echo is 50 counters old

    def block(tick, x0, seal):
        # Each frame at its tick by the laptop's clock (it bounds the ticks it believes).
        events = []
        for i in range(9):
            events += bridge.feed(p.telemetry_frame(
                (tick - 9 + i) & 0xFF, x0 + 0.01 * i, 0.5, 0.25, 0.5, 0.0, key=KEY,
                epoch=EPOCH, tick=tick - 9 + i), now=(tick - 9 + i) * 0.02)
        return events + bridge.feed(bytes.fromhex(GOLDEN[seal]), now=tick * 0.02)

    # Before the ANNOUNCE the laptop knows neither epoch nor tick: no pose can be read.
    events = block(780, 1.0, 'announce')
    assert events == [] and bridge.epoch == EPOCH and bridge.latest_tick == 780
    assert bridge.counts['epochs_adopted'] == 1 and bridge.counts['blocks_verified'] == 1
    events = block(790, 1.09, 'page4')
    assert [round(e.x, 3) for e in events[:-1]] == [round(1.09 + 0.01 * i, 3) for i in range(9)]
    assert events[-1] == p.StatusPage(epoch=EPOCH, page=4, failsafe=False, values={
        'dropped': 40, 'overruns': 1, 'failsafe_held': 24, 'hello': 6})
    events = block(810, 1.21, 'page1')
    assert events[-1] == p.StatusPage(epoch=EPOCH, page=1, failsafe=False, values={
        'accepted': 4464, 'crc_errors': 3, 'mac_errors': 7, 'sequence_gaps': 5})
    assert bridge.counts['spoof_detected'] == 0
    # Another robot's bridge (robot_id 7) takes none of robot 0's seals.
    bridge = p.BridgeLink(KEY, counter_start=0x12346 + 50, robot_id=7)
    block(780, 1.0, 'announce')
    assert bridge.epoch is None and bridge.counts['bad_seals'] == 1


# --------------------------------------------------------------------------------------------
# Fixed point and rounding
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('x, expected', [
    (0.5, 1), (-0.5, -1), (1.5, 2), (2.5, 3), (-2.5, -3), (0.49999999999999994, 0),
    (-0.49999999999999994, 0), (4503599627370495.5, 4503599627370496), (0.0, 0), (-0.0, 0),
    (1e-300, 0), (2.4999999999999996, 2)])
def test_lround_is_c_lround(x, expected):
    assert p.lround(x) == expected


@given(st.floats(min_value=-1e6, max_value=1e6))
def test_lround_matches_exact_decimal_rounding(x):
    from decimal import Decimal, ROUND_HALF_UP
    assert p.lround(x) == int(Decimal(x).quantize(Decimal(1), rounding=ROUND_HALF_UP))


def test_telemetry_rounds_as_lround():
    # 0.004999999999999999 x 100 = 0.49999999999999994 in double: lround gives 0.
    near = p.telemetry_body(0, 0.0, 0.0, 0.0, 0.004999999999999999, 0.0)
    assert struct.unpack('<BBhhhbb', near)[5] == 0
    assert struct.unpack('<BBhhhbb', p.telemetry_body(0, 0, 0, 0, 0.005, 0))[5] == 1
    assert struct.unpack('<BBhh', raw_of(p.command_frame(
        K.PLAIN, 0.0025, -0.0025, counter=1))[:6])[2:] == (3, -3)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, None, 'fast', True])
def test_non_finite_or_non_number_raises_and_uses_nothing(bad):
    bridge = p.BridgeLink(KEY)
    with pytest.raises(ValueError):
        bridge.command(bad, 0.0)
    assert bridge.counter == 0
    robot = robot_at(0)                 # the next frame (tick 1) is telemetry
    with pytest.raises(ValueError):
        robot.next_frame(0.0, bad, 0.0, 0.0, 0.0)
    assert robot.tick == 1


def test_telemetry_saturation_and_theta_wrap():
    frame = p.parse_payload(raw_of(p.telemetry_frame(1, 40.0, 0.0, 3 * math.pi, 0.0, 0.0))[:-2])
    assert frame.saturated and frame.x == 32.767
    assert abs(frame.theta) == pytest.approx(math.pi, abs=1e-3)
    frame = p.parse_payload(raw_of(p.telemetry_frame(1, 32.767, 0.0, 0.0, 1.27, 0.0))[:-2])
    assert not frame.saturated


# --------------------------------------------------------------------------------------------
# Budget
# --------------------------------------------------------------------------------------------

def test_budget_constants_and_frame_lengths():
    assert p.BUDGET_BYTES_PER_CYCLE == pytest.approx(19.2)
    limit = p.BUDGET_LIMIT * p.BUDGET_BYTES_PER_CYCLE
    lengths = {name: len(bytes.fromhex(GOLDEN[name])) for name in GOLDEN}
    assert lengths == {'hello': 19, 'sync': 19, 'normal': 15, 'stop': 15, 'plain': 11,
                       'telemetry': 15, 'announce': 18, 'page1': 18, 'boot': 18,
                       'sync7': 19, 'telemetry_enc': 15, 'page4': 18, 'boot7': 18}
    assert p.wire_length(p.FrameType.COMMAND, K.NORMAL) == 15
    assert p.wire_length(p.FrameType.COMMAND, K.SYNC) == 19
    assert p.wire_length(p.FrameType.SEAL) == 18
    assert p.mean_command_bytes() == 15.25 <= limit
    assert p.robot_stream_bytes_per_cycle() == 15.3 <= limit
    assert max(lengths.values()) <= p.BUDGET_BYTES_PER_CYCLE
    assert max(lengths.values()) - 2 <= p.RADIO_PAYLOAD_MAX
    assert p.mean_command_bytes(12) <= limit < p.mean_command_bytes(11)
    with pytest.raises(SettingsError, match='sync_every'):
        p.LinkSettings(sync_every=11)
    with pytest.raises(SettingsError, match='sync_every'):
        p.LinkSettings(sync_every=17)


def run_session(cycles, robot=None, bridge=None, latency=1, on_cycle=None):
    """
    Run a robot and a bridge against each other, one frame each way per cycle.

    Frames take ``latency`` cycles to arrive.  Returns (robot, bridge, accepted commands,
    events, bytes sent each way).
    """
    robot = robot or p.RobotLink(KEY, rng=random.Random(3))
    bridge = bridge or p.BridgeLink(KEY)
    up, down, accepted, events = [], [], [], []
    sent = [0, 0]
    for k in range(cycles):
        frame = robot.next_frame(1.0 + 0.001 * k, 0.5, 0.1, 0.05, 0.0)
        sent[1] += len(frame)
        down.append(frame)
        if on_cycle is not None:
            on_cycle(k, robot, bridge, up, down)
        if len(down) > latency:
            events += bridge.feed(down.pop(0))
        command = bridge.command(0.3, 0.1)
        if command is not None:
            sent[0] += len(command)
            up.append(command)
        if len(up) > latency:
            accepted += robot.feed(up.pop(0))
    return robot, bridge, accepted, events, sent


def test_genuine_session_runs_at_full_rate_within_the_budget():
    robot, bridge, accepted, events, sent = run_session(1600)
    # Adoption within the first ANNOUNCE blocks, then one command per cycle.
    assert bridge.counts['epochs_adopted'] == 1
    first = accepted[0].counter
    assert [c.counter for c in accepted] == list(range(first, first + len(accepted)))
    assert len(accepted) >= 1600 - 40
    assert {c.age_ticks for c in accepted} == {2}
    assert all(robot.counts[name] == 0 for name in (
        'mac_errors', 'stale', 'replays', 'unsynced', 'failsafe_trips', 'window_rejects'))
    assert bridge.counts['spoof_detected'] == 0 and bridge.counts['pose_implausible'] == 0
    poses = [e for e in events if isinstance(e, p.TelemetryFrame)]
    # One seal in ten, one frame in flight, and none of the 18 before the first fresh
    # ANNOUNCE (tick 20): without epoch and tick the laptop cannot decrypt a pose.
    assert len(poses) == 1600 - 1 - 160 - 18
    # Seals at ticks 0 and 10 come before the first HELLO was answered: not verified.
    assert bridge.counts['blocks_verified'] == 160 - 2
    # Steady-state bytes per cycle, measured on the encoders' output after adoption.
    limit = p.BUDGET_LIMIT * p.BUDGET_BYTES_PER_CYCLE
    assert sent[1] / 1600 == pytest.approx(15.3, abs=0.01) and sent[1] / 1600 <= limit
    assert sent[0] / 1600 <= limit


def test_status_pages_carry_the_robot_counters():
    robot, bridge, accepted, events, _ = run_session(400)
    pages = [e for e in events if isinstance(e, p.StatusPage)]
    assert {page.page for page in pages} == {1, 2, 3, 4}
    counters = p.RobotCounters()
    for page in pages:
        counters.update(page)
    last_page1 = [page for page in pages if page.page == 1][-1]
    assert counters.totals['accepted'] == last_page1.values['accepted'] <= len(accepted)
    assert counters.totals['mac_errors'] == 0 and counters.epochs == 1


def test_robot_counters_extend_wrapped_values_per_epoch():
    counters = p.RobotCounters()
    counters.update(p.StatusPage(1, 1, {'accepted': 65000, 'sequence_gaps': 250}, False))
    inc = counters.update(p.StatusPage(1, 1, {'accepted': 100, 'sequence_gaps': 3}, False))
    assert inc == {'accepted': 636, 'sequence_gaps': 9}
    inc = counters.update(p.StatusPage(2, 1, {'accepted': 7, 'sequence_gaps': 0}, False))
    assert inc == {'accepted': 7, 'sequence_gaps': 0}
    assert counters.totals['accepted'] == 65000 + 636 + 7 and counters.epochs == 2


# --------------------------------------------------------------------------------------------
# Robustness of the framing
# --------------------------------------------------------------------------------------------

def reader():
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    return p.FrameReader(64, counts), counts


@hyp_settings(max_examples=300)
@given(st.binary(max_size=3000))
def test_ends_never_raise_and_accept_nothing_from_garbage(data):
    robot = robot_at(20)
    assert robot.feed(data) == [] or robot.counts['accepted'] == 0
    assert robot.counts['accepted'] == 0
    bridge = p.BridgeLink(KEY)
    bridge.feed(data)
    assert bridge.counts['blocks_verified'] == 0 and bridge.epoch is None


@given(st.binary(max_size=200), st.binary(max_size=200),
       st.lists(st.integers(min_value=0, max_value=400), max_size=20))
def test_frames_survive_garbage_and_any_chunking(before, after, cuts):
    frames = [p.command_frame(K.PLAIN, 0.01 * i, 0.0, counter=i + 1) for i in range(10)]
    stream = before + b''.join(frames) + after
    points = sorted({c for c in cuts if c <= len(stream)})
    read, _ = reader()
    got = []
    for a, b in zip([0] + points, points + [len(stream)]):
        got += read.feed(stream[a:b])
    assert [f.nibble for f in got if isinstance(f, p.CommandWire)][-10:] == list(range(1, 11))


def test_memory_bounded_and_truncated_frames_recovered():
    read, counts = reader()
    rng = random.Random(99)
    garbage = bytes(b or 1 for b in rng.randbytes(1 << 18))
    for i in range(0, len(garbage), 1000):
        read.feed(garbage[i:i + 1000])
        assert read.buffered <= 64
    assert counts['overruns'] >= 1
    first, second = (p.command_frame(K.PLAIN, 0.0, 0.0, counter=c) for c in (1, 2))
    for cut in range(1, len(first) - 1):
        read, _ = reader()
        assert [f.nibble for f in read.feed(first[:cut] + second)] == [2], cut


def flip(data: bytes, bits) -> bytes:
    out = bytearray(data)
    for bit in bits:
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def codewords():
    bodies = block_bodies(780, 1.0)
    return {
        'normal': raw_of(bytes.fromhex(GOLDEN['normal'])),
        'sync': raw_of(bytes.fromhex(GOLDEN['sync'])),
        'plain': raw_of(bytes.fromhex(GOLDEN['plain'])),
        'telemetry': raw_of(p.telemetry_frame(3, 1.0, 2.0, 0.5, 0.2, 0.1)),
        'seal': raw_of(p.seal_frame(790, p.status_payload(1, {'accepted': 3}), bodies,
                                    key=KEY, epoch=EPOCH)),
    }


@pytest.mark.parametrize('name', ['normal', 'sync', 'plain', 'telemetry', 'seal'])
def test_crc_detects_every_1_2_3_bit_error_exhaustively(name):
    # The CRC's guarantee (Hamming distance 4 up to 32751 data bits) on body [+ MAC] + CRC.
    raw = codewords()[name]
    nbits = 8 * len(raw)
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(nbits), k):
            bad = flip(raw, bits)
            assert p.crc16(bad[:-2]) != struct.unpack('<H', bad[-2:])[0], bits


@pytest.mark.parametrize('name', ['normal', 'plain', 'telemetry', 'seal'])
def test_no_small_error_on_the_wire_passes_the_framing(name):
    # A flipped COBS code byte or delimiter moves zeros around (not a low-weight error of
    # the CRC codeword): the whole pipeline is checked on every 1-, 2- and 3-bit error of
    # the wire frame, delimiters included (these frames hold no zero byte in raw).
    raw = codewords()[name]
    assert 0 not in raw
    wire = b'\x00' + p.cobs_encode(raw) + b'\x00'
    read, counts = reader()
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(8 * len(wire)), k):
            assert read.feed(flip(wire, bits)) == [], bits
    read.feed(b'\x00')
    assert len(read.feed(wire)) == 1


@pytest.mark.parametrize('payload', [
    bytes([0x48]) + bytes(9),                      # version 1
    bytes([0x88]) + bytes(9),                      # version 2 (NORMAL of v2)
    bytes([0x90]) + bytes(9),                      # version 2 (telemetry of v2)
    bytes([0xA0]) + bytes(12),                     # version 2 (ANNOUNCE of v2)
    bytes([0xF0]) + bytes(9),                      # type 3
    bytes([0xC9]) + bytes(9),                      # HELLO without SYNC
    bytes([0xCB]) + bytes(13),                     # HELLO without STOP
    bytes([0xC2]) + bytes(13),                     # SYNC without AUTH
    bytes([0xD1]) + bytes(9),                      # telemetry reserved bit
    bytes([0xE5]) + bytes(12),                     # seal page 5
    bytes([0xEF]) + bytes(12),                     # seal page 7 with FAILSAFE
    bytes([0xC8]) + bytes(8),                      # short
    struct.pack('<BIB', 0xCA, 0x12346, 0x75) + bytes(8),   # nibble differs from counter
])
def test_layout_errors_are_malformed(payload):
    read, counts = reader()
    assert read.feed(wire_of(payload)) == []
    assert counts['malformed'] == 1 and counts['crc_errors'] == 0


# --------------------------------------------------------------------------------------------
# The attacks of issue 13 at the protocol level (the emulator and bridge tests repeat them
# end to end)
# --------------------------------------------------------------------------------------------

def record(cycles=300):
    """Run a genuine session; return (robot, bridge, the bridge's frames as sent)."""
    recorded = []

    def tap(k, robot, bridge, up, down):
        if up:
            recorded.append(up[-1])

    robot, bridge, accepted, _, _ = run_session(cycles, on_cycle=tap)
    assert len(accepted) > cycles - 60
    return robot, bridge, recorded


def test_attack_replay_after_reboot_is_rejected():
    _, _, recorded = record()
    mac_errors = 0
    for wait in range(16):          # every phase of the replay against the robot's ticks
        robot = p.RobotLink(KEY, rng=random.Random(wait))    # the robot rebooted
        for _ in range(30 + wait):
            robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        accepted = []
        for frame in recorded:
            accepted += robot.feed(frame)
            robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        assert accepted == [] and robot.counts['accepted'] == 0
        # Stale echoes, SYNC frames of another epoch (MAC), normal frames that cannot be
        # placed; HELLO frames never move the robot.
        assert robot.counts['mac_errors'] + robot.counts['stale'] + \
            robot.counts['unsynced'] + robot.counts['hello'] == len(recorded)
        mac_errors += robot.counts['mac_errors']
    assert mac_errors > 0         # where the echoes look fresh, the SYNC frames fail the MAC


def _stalled_bridge(use_clock: bool):
    """
    Run a session in which the bridge's reader stalls for 0.5 s while its sender goes on.

    The echo it would send is then 25 ticks old, and 25 & 15 aliases to a recent tick.
    Returns (robot, bridge, commands the robot accepted after the stall).
    """
    robot = p.RobotLink(KEY, rng=random.Random(5))
    bridge = p.BridgeLink(KEY)
    clock = [0.0]

    def now():
        return clock[0] if use_clock else None

    def cycle(read=True):
        clock[0] += 0.02
        frame = robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        if read:
            bridge.feed(frame, now())
        command = bridge.command(0.2, 0.0, now=now())
        return robot.feed(command) if command is not None else []

    for _ in range(100):
        cycle()
    assert bridge.epoch is not None
    accepted = []
    for _ in range(25):
        accepted += cycle(read=False)
    for _ in range(30):
        accepted += cycle()
    return robot, bridge, accepted


def test_a_stalled_reader_makes_mac_failures_without_the_clock():
    robot, bridge, _ = _stalled_bridge(use_clock=False)
    assert robot.counts['mac_errors'] > 0


def test_the_bridge_holds_commands_whose_echo_is_too_old_and_resumes_with_a_sync():
    robot, bridge, accepted = _stalled_bridge(use_clock=True)
    assert robot.counts['mac_errors'] == 0 and robot.counts['stale'] == 0
    assert not robot.failsafe
    # From freshness_ticks periods after the last pose on, every cycle of the stall is held
    # back (the cycle at exactly the bound may fall on either side of it by the clock's
    # rounding).
    held = 25 - p.LinkSettings().freshness_ticks
    assert held <= bridge.counts['echo_too_old'] <= held + 1
    # The first frame after the stall is a SYNC, and the stream goes on from it.
    assert accepted and len(accepted) >= 28
    counters = [c.counter for c in accepted]
    assert counters == sorted(counters)


def test_attack_jam_and_replay_later_is_stale():
    robot, bridge, recorded = record()
    # The attacker jams the link and records 50 frames the robot never gets...
    jammed = []
    for _ in range(50):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        jammed.append(bridge.command(0.5, 0.0))
        bridge.feed(robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0))
    # ...and plays them back 11 ticks (220 ms) later, in order, jamming everything else.
    for _ in range(11):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    stale = robot.counts['stale']
    accepted = []
    for frame in jammed:
        accepted += robot.feed(frame)
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert accepted == []
    assert robot.counts['stale'] - stale + robot.counts['mac_errors'] + \
        robot.counts['unsynced'] == len(jammed)


def test_replay_within_the_bound_is_only_a_delay():
    robot = robot_at(100, mac_budget=16)     # all in one tick (the budget: its own test)
    frames = [p.command_frame(K.SYNC if i == 0 else K.NORMAL, 0.1 * i, 0.0, counter=500 + i,
                              key=KEY, epoch=EPOCH, echo_tick=100) for i in range(5)]
    for _ in range(9):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert [c.counter for c in robot.feed(b''.join(frames))] == list(range(500, 505))
    assert robot.feed(b''.join(frames)) == []           # never twice, never reordered
    assert robot.feed(b''.join(reversed(frames))) == []


def test_attack_forged_sync_cannot_lock_out():
    robot = robot_at(50, mac_budget=16)
    sync = p.command_frame(K.SYNC, 0, 0, counter=1000, key=KEY, epoch=EPOCH, echo_tick=50)
    assert len(robot.feed(sync)) == 1
    body = struct.pack('<BIBhh', 0xCA, 0xFFFFFFFF, 0xF2, 0, 0)
    rng = random.Random(2)
    for _ in range(5):
        assert robot.feed(wire_of(body + rng.randbytes(4))) == []       # no key: MAC fails
    # Even with the key, a SYNC beyond sync_window is refused; the counter stays.
    far = p.command_frame(K.SYNC, 0, 0, counter=0xFFFFFFFF, key=KEY, epoch=EPOCH, echo_tick=50)
    assert robot.feed(far) == [] and robot.counts['window_rejects'] == 1
    assert robot.last_counter == 1000
    follow = p.command_frame(K.NORMAL, 0.2, 0, counter=1001, key=KEY, epoch=EPOCH,
                             echo_tick=50)
    assert [c.counter for c in robot.feed(follow)] == [1001]


def test_stuck_syncs_start_a_new_epoch():
    robot = robot_at(50, stuck_limit=3, mac_budget=16)
    first = robot.epoch
    robot.feed(p.command_frame(K.SYNC, 0, 0, counter=5000, key=KEY, epoch=EPOCH, echo_tick=50))
    for counter in (10, 26, 42):          # a key holder's counter that went back
        robot.feed(p.command_frame(K.SYNC, 0, 0, counter=counter, key=KEY, epoch=first,
                                   echo_tick=50))
    assert robot.epoch != first and robot.tick == 0 and robot.last_counter is None


def test_attack_forgery_trips_the_failsafe_and_only_the_genuine_stream_releases_it():
    robot = robot_at(60)
    sync = p.command_frame(K.SYNC, 0.3, 0, counter=100, key=KEY, epoch=EPOCH, echo_tick=60)
    assert len(robot.feed(sync)) == 1
    rng = random.Random(7)
    counter = 100
    for i in range(8):
        if i % 2 == 0:
            robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)     # two MAC checks per tick
        body = struct.pack('<BBhh', 0xC8, ((counter + 1) & 15) << 4 | (60 & 15), 1000, 0)
        robot.feed(wire_of(body + rng.randbytes(4)))
    assert robot.failsafe and robot.counts['failsafe_trips'] == 1
    assert robot.counts['mac_errors'] == 8
    accepted = []
    for i in range(30):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        counter += 1
        # The eight failures count as received frames: the genuine stream is placed again
        # from its first SYNC (as the bridge sends one every 16 frames).
        accepted += robot.feed(p.command_frame(
            K.SYNC if i == 0 else K.NORMAL, 0.3, 0, counter=counter, key=KEY, epoch=EPOCH,
            echo_tick=robot.tick - 2))
    # 25 consecutive authentic commands release it; the 25th is the first acted on.
    assert not robot.failsafe and robot.counts['failsafe_held'] == 24
    assert [c.counter for c in accepted] == list(range(125, 131))


def test_failsafe_window_lets_sparse_noise_through():
    robot = robot_at(10)
    rng = random.Random(8)
    for k in range(400):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        if k % 8 == 0:                      # 6 failures per 50 ticks: below the limit
            body = struct.pack('<BIBhh', 0xCA, 7, 0x70 | (robot.tick - 1) & 15, 0, 0)
            robot.feed(wire_of(body + rng.randbytes(4)))
    assert robot.counts['mac_errors'] == 50 and not robot.failsafe


def feed_block(bridge, start, x0, spoof=None):
    """Feed the bridge telemetry ticks start .. start+8 and return its poses."""
    out = []
    for i in range(9):
        x = x0 + 0.01 * i
        if spoof is not None:
            out += bridge.feed(p.telemetry_frame((start + i) & 0xFF, spoof, 0.5, 0.25, 0, 0))
        out += bridge.feed(p.telemetry_frame((start + i) & 0xFF, x, 0.5, 0.25, 0.5, 0.0))
    return out


def continue_session(robot, bridge, frames):
    """Feed the bridge the robot's next ``frames`` frames; return the poses published."""
    out = []
    for _ in range(frames):
        out += bridge.feed(robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0))
        bridge.command(0.3, 0.1)              # the laptop's clock: one period per frame
    return out


def test_attack_spoofed_telemetry_first_is_detected_within_a_tick():
    robot, bridge, _, _, _ = run_session(200)
    continue_session(robot, bridge, 2)      # ticks 200 (a seal) and 201
    tick = robot.tick
    assert bridge.feed(p.telemetry_frame(tick & 0xFF, 5.0, 5.0, 0.0, 0.0, 0.0)) == []
    assert bridge.counts['pose_implausible'] == 1     # noise after decryption: not published
    # Without the key a pose cannot be chosen: the laptop decrypts it to noise.
    spoofed = p.telemetry_frame((tick + 1) & 0xFF, 1.21, 0.5, 0.1, 0.0, 0.0)
    assert bridge.feed(spoofed) == []                 # a tick ahead of the clock
    assert bridge.counts['pose_implausible'] + bridge.counts['poses_ahead'] == 2
    assert continue_session(robot, bridge, 2) == []   # the genuine ticks: the second differs
    assert bridge.counts['seq_conflicts'] == 1 and bridge.counts['spoof_detected'] == 1
    assert not bridge.trusted
    withheld = bridge.counts['poses_withheld']
    assert continue_session(robot, bridge, 7) == []   # withheld until a block verifies
    assert bridge.counts['poses_withheld'] - withheld == 7 - 1
    # The seal of this block covers the spoofed bodies: it fails too; the next verifies.
    events = continue_session(robot, bridge, 30)
    assert len([e for e in events if isinstance(e, p.TelemetryFrame)]) == 18
    assert bridge.trusted
    assert bridge.counts['bad_seals'] == 1


def test_after_a_long_jam_poses_wait_for_a_verified_seal():
    # Found by HostileLink: after a jam of 34-38 ticks the plausibility bound is wide
    # enough that a forged CRC-only frame's noise passed it and was published.  Now a frame
    # more than two blocks after the last verified tick waits for its own block's SEAL.
    robot, bridge, _, _, _ = run_session(200)
    continue_session(robot, bridge, 2)               # ticks 200 (a seal, verified) and 201
    for _ in range(38):                              # ticks 202..239 never arrive
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
        bridge.command(0.3, 0.1)
    withheld = bridge.counts['poses_withheld']
    events = continue_session(robot, bridge, 20)     # ticks 240..259
    ticks = [e.tick for e in events if isinstance(e, p.TelemetryFrame)]
    assert ticks == list(range(251, 260))            # after the seal of tick 250 verifies
    assert bridge.counts['poses_withheld'] - withheld == 9
    assert bridge.trusted and bridge.counts['bad_seals'] == 0


def test_attack_spoofed_block_fails_the_seal_and_a_forged_status_is_not_taken():
    robot, bridge, _, _, _ = run_session(200)
    fake = p.RobotLink(OTHER_KEY, epoch=bridge.epoch)    # the attacker has no key
    for _ in range(robot.tick):
        fake.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
    verified = bridge.counts['blocks_verified']
    # The attacker jams the robot and sends a whole block and its seal instead.
    events = []
    for _ in range(20):
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)              # jammed
        events += bridge.feed(fake.next_frame(1.205, 0.5, 0.1, 0.0, 0.0))
        bridge.command(0.3, 0.1)
    # (The first seal, tick 200, finds its block incomplete: frame 199 was in flight.)
    assert bridge.counts['bad_seals'] == 1 and bridge.counts['spoof_detected'] == 1
    assert bridge.counts['blocks_verified'] == verified
    assert not any(isinstance(e, p.StatusPage) for e in events) and not bridge.trusted
    # Encrypted under another key, the attacker's poses decrypt to noise: none published.
    assert [e for e in events if isinstance(e, p.TelemetryFrame)] == []
    assert bridge.counts['pose_implausible'] == 9
    # The genuine robot is heard again: its first seal covers bodies the laptop got from the
    # attacker (a second alarm), the next two verify and the laptop trusts the link again.
    continue_session(robot, bridge, 21)
    assert bridge.counts['bad_seals'] == 2
    assert bridge.trusted and bridge.counts['blocks_verified'] == verified + 2


def test_announce_of_an_earlier_boot_is_never_adopted():
    recorded = []

    def tap(k, robot, bridge, up, down):
        recorded.append(down[-1])

    robot, bridge, _, _, _ = run_session(200, on_cycle=tap)
    # A bridge whose counter has moved on (restarted): authentic but stale, not adopted.
    near = p.BridgeLink(KEY, counter_start=bridge.counter + 300)
    # One whose counter moved on further: no candidate echo fits, counted as a forgery.
    far = p.BridgeLink(KEY, counter_start=bridge.counter + 3000)
    for later in (near, far):
        for frame in recorded:
            later.feed(frame)
            later.command(0.0, 0.0)
        assert later.epoch is None and later.counts['epochs_adopted'] == 0
    assert near.counts['announces_stale'] >= 8 and near.counts['spoof_detected'] == 0
    assert far.counts['bad_seals'] >= 8 and far.counts['announces_stale'] == 0


def test_robot_reboot_and_bridge_restart_recover():
    def reboot(k, robot, bridge, up, down):
        if k == 400:
            robot.new_epoch()

    robot, bridge, accepted, _, _ = run_session(800, on_cycle=reboot)
    assert bridge.counts['epochs_adopted'] == 2 and bridge.counts['epoch_changes'] == 1
    assert robot.counts['mac_errors'] == 0 and robot.counts['failsafe_trips'] == 0
    after = [c for c in accepted if c.counter > 400]
    assert len(after) > 300
    restarted = p.BridgeLink(KEY, counter_start=bridge.counter + 3000)
    robot2, bridge2, accepted2, _, _ = run_session(300, robot=robot, bridge=restarted)
    assert bridge2.counts['epochs_adopted'] == 1 and len(accepted2) > 250
    assert robot.counts['window_rejects'] == 0 and robot.counts['mac_errors'] == 0


# --------------------------------------------------------------------------------------------
# Sequences
# --------------------------------------------------------------------------------------------

def test_resync_needs_a_consecutive_run():
    tracker = p.SeqTracker(128, 4)
    assert tracker.check(60) == tracker.NEW
    verdicts = [tracker.check(s) for s in [200, 9, 201, 9, 202, 9, 203]]
    assert tracker.RESYNC not in verdicts and tracker.last == 60
    verdicts = [tracker.check(s) for s in [0, 1, 2, 3]]
    assert verdicts == [tracker.OLD] * 3 + [tracker.RESYNC] and tracker.last == 3
    assert tracker.check(4) == tracker.NEW
    tracker = p.SeqTracker(128, 4)
    tracker.check(60)
    assert [tracker.check(s) for s in [200, 201, 61, 202, 203]][-1] == tracker.OLD


def test_plain_link_round_trip_without_keys():
    robot = p.RobotLink(None, authenticate=False, epoch=5)
    bridge = p.BridgeLink(None, authenticate=False)
    robot, bridge, accepted, events, _ = run_session(100, robot=robot, bridge=bridge)
    assert len(accepted) == 99 and bridge.epoch == 5
    with pytest.raises(ValueError, match='authenticate=False'):
        p.RobotLink(None)
    with pytest.raises(ValueError, match='key=None'):
        p.BridgeLink(KEY, authenticate=False)
    assert robot_at(3).feed(p.command_frame(K.PLAIN, 1.0, 0.0, counter=1)) == []


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

SECRET = bytes(range(100, 132))


def assert_secret_absent(message: str):
    for form in (SECRET.hex(), SECRET.hex().upper(), repr(SECRET), SECRET.hex()[:16]):
        assert form not in message


def key_file(path, content, mode=0o600):
    path.write_bytes(content)
    os.chmod(path, mode)
    return str(path)


def test_load_key_one_format_for_file_and_env(tmp_path, monkeypatch):
    text = SECRET.hex()
    assert p.load_key(key_file(tmp_path / 'k', (text + '\n').encode()), None) == SECRET
    monkeypatch.setenv('T3MPC_TEST_KEY', text.upper())
    assert p.load_key(None, 'T3MPC_TEST_KEY') == SECRET
    # The text that gave a 48-byte raw key from a file in version 1 is now rejected alike.
    for content in (SECRET.hex()[:40] + 'zz', '0x' + text, text + 'a'):
        with pytest.raises(ValueError, match='hexadecimal'):
            p.load_key(key_file(tmp_path / 'bad', content.encode()), None)
        monkeypatch.setenv('T3MPC_TEST_KEY', content)
        with pytest.raises(ValueError, match='hexadecimal'):
            p.load_key(None, 'T3MPC_TEST_KEY')
    with pytest.raises(ValueError, match='hexadecimal'):
        p.load_key(key_file(tmp_path / 'raw', SECRET), None)


@pytest.mark.parametrize('mode', [0o640, 0o604, 0o660, 0o644, 0o700 | 0o020])
def test_load_key_refuses_a_file_open_to_group_or_others(tmp_path, mode):
    path = key_file(tmp_path / 'k', SECRET.hex().encode(), mode)
    with pytest.raises(ValueError, match='chmod 600') as err:
        p.load_key(path, None)
    assert_secret_absent(str(err.value))
    os.chmod(path, 0o400)
    assert p.load_key(path, None) == SECRET


def test_load_key_errors_never_show_the_key(tmp_path, monkeypatch):
    cases = [(key_file(tmp_path / 'short', SECRET[:15].hex().encode()), None),
             (key_file(tmp_path / 'long', (SECRET * 3).hex().encode()), None),
             (str(tmp_path / 'missing'), None), (None, 'T3MPC_UNSET_VARIABLE_XYZ'),
             (None, None), (str(tmp_path / 'short'), 'T3MPC_SHORT')]
    monkeypatch.setenv('T3MPC_SHORT', SECRET.hex()[:30])
    cases.append((None, 'T3MPC_SHORT'))
    for path, env in cases:
        with pytest.raises(ValueError) as err:
            p.load_key(path, env)
        message = str(err.value)
        assert_secret_absent(message)
        assert err.value.__cause__ is None
        if path is not None and env is None:
            assert path in message
        if env is not None and path is None:
            assert env in message
    with pytest.raises(ValueError, match='15 bytes'):
        p.load_key(str(tmp_path / 'short'), None)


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
    largest = p.wire_length(p.FrameType.COMMAND, p.CommandKind.SYNC)
    steady = 15.3 * 50           # the robot's stream, 765 bytes/s (79.7 %)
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


# --------------------------------------------------------------------------------------------
# A hostile channel against a legitimate session: the invariant, by Hypothesis
# --------------------------------------------------------------------------------------------

MASTER = bytes(range(64, 96))


class HostileLink(RuleBasedStateMachine):
    """
    A robot and a bridge, the channel between them in the attacker's hands.

    The attacker records everything either end sends, jams (drops), reorders, delays,
    replays recorded frames in either direction at any later time, forges frames (random
    MACs with correct CRCs, fresh echoes; CRC-only telemetry at any seq), forces resyncs
    of the laptop's sequence, and a second robot (its own key and id from the same master)
    shares the channel.  The robot reboots and the bridge restarts, with its persisted
    counter or from a rolled-back counter file, at any time.  The laptop's clock is
    :attr:`cycle` (one per period).  Invariants, after every step:

    * every command the robot acts on was sent by the legitimate bridge to this robot, in
      the robot's current epoch, echoing a tick of that epoch at most ``freshness_ticks``
      old when it is accepted, never twice, and **at most 200 ms (10 periods) after the
      laptop made it, by the laptop's clock**;
    * every pose the bridge publishes is one **this robot sent in this epoch, at most 200 ms
      plus one period (11 periods) earlier** by the laptop's clock.
    """

    def __init__(self):
        super().__init__()
        self.rng = random.Random(0)
        self.key = p.robot_key(MASTER, 1)
        self.robot = p.RobotLink(self.key, rng=self.rng, robot_id=1)
        self.other = p.RobotLink(p.robot_key(MASTER, 2), rng=random.Random(5), robot_id=2)
        self.bridge = p.BridgeLink(self.key, robot_id=1)
        self.up, self.down = [], []          # in flight
        self.recorded_up, self.recorded_down = [], []
        self.ledger = {}                     # (epoch, counter) -> (echo tick, laptop cycle)
        self.sent_poses = {}                 # (epoch, tick) -> (x, laptop cycle)
        self.accepted_counters = set()
        self.accepted = 0
        self.published = 0
        self.cycle = 0

    def _robot_feed(self, data: bytes):
        for command in self.robot.feed(data):
            key = (self.robot.epoch, command.counter)
            assert key in self.ledger, command
            echo, made = self.ledger[key]
            assert echo == command.echo_tick <= self.robot.tick - 1
            assert self.robot.tick - 1 - echo <= self.robot.settings.freshness_ticks
            assert self.cycle - made <= self.robot.settings.freshness_ticks, (self.cycle, made)
            assert key not in self.accepted_counters
            self.accepted_counters.add(key)
            self.accepted += 1

    def _bridge_feed(self, data: bytes):
        for event in self.bridge.feed(data):
            if isinstance(event, p.TelemetryFrame):
                sent = self.sent_poses.get((self.bridge.epoch, event.tick))
                assert sent is not None, event
                assert abs(sent[0] - event.x) < 0.0006, (sent, event)
                assert self.cycle - sent[1] <= self.robot.settings.freshness_ticks + 1
                self.published += 1

    def _robot_frame(self) -> bytes:
        tick = self.robot.tick
        x = 1.0 + 0.001 * (tick % 500)
        self.sent_poses[(self.robot.epoch, tick)] = (x, self.cycle)
        return self.robot.next_frame(x, 0.5, 0.1, 0.0, 0.0)

    def _bridge_command(self, v: float, omega: float):
        command = self.bridge.command(v, omega)
        if command is not None:
            raw = p.cobs_decode(command[1:-1])
            if raw[0] & p.FLAG_AUTH and not raw[0] & p.FLAG_HELLO:
                self.ledger[(self.bridge.epoch, self.bridge.counter)] = (
                    self.bridge.latest_tick, self.cycle)
        return command

    @rule(cycles=st.integers(min_value=1, max_value=30))
    def genuine_cycles(self, cycles):
        """Run the legitimate session: a frame each way per cycle, delivered a cycle later."""
        for _ in range(cycles):
            self.cycle += 1
            frame = self._robot_frame()
            self.down.append(frame)
            self.recorded_down.append(frame)
            while len(self.down) > 1:
                self._bridge_feed(self.down.pop(0))
            command = self._bridge_command(0.3, 0.1)
            if command is not None:
                self.up.append(command)
                self.recorded_up.append(command)
            while len(self.up) > 1:
                self._robot_feed(self.up.pop(0))

    @rule(ticks=st.integers(min_value=1, max_value=40))
    def jam_both_ways(self, ticks):
        """Nothing gets through while the robot's clock runs (and the bridge keeps sending)."""
        for _ in range(ticks):
            self.cycle += 1
            self.recorded_down.append(self._robot_frame())
            command = self._bridge_command(0.5, 0.0)
            if command is not None:
                self.recorded_up.append(command)
        self.up.clear()
        self.down.clear()

    @rule(data=st.data())
    def replay_to_robot(self, data):
        """Play recorded laptop frames to the robot, in any order, any time later."""
        if self.recorded_up:
            frames = data.draw(st.lists(st.sampled_from(self.recorded_up), max_size=20))
            for frame in frames:
                self._robot_feed(frame)

    @rule(data=st.data())
    def replay_to_bridge(self, data):
        """Play recorded robot frames to the bridge (old blocks, old ANNOUNCEs)."""
        if self.recorded_down:
            for frame in data.draw(st.lists(st.sampled_from(self.recorded_down), max_size=20)):
                self._bridge_feed(frame)

    @rule(data=st.data(), forged=st.booleans())
    def force_resync(self, data, forged):
        """Four frames in a row behind the laptop's window: recorded ones, or CRC-only forged."""
        if forged or len(self.recorded_down) < 4:
            seq = data.draw(st.integers(min_value=0, max_value=255))
            frames = [p.telemetry_frame((seq + i) & 0xFF, 1.2, 0.5, 0.1, 0.0, 0.0)
                      for i in range(4)]
        else:
            start = data.draw(st.integers(min_value=0, max_value=len(self.recorded_down) - 4))
            frames = self.recorded_down[start:start + 4]
        for frame in frames:
            self._bridge_feed(frame)

    @rule(seed=st.integers(min_value=0, max_value=2 ** 32 - 1), ahead=st.integers(1, 128))
    def forge_telemetry_ahead(self, seed, ahead):
        """Send a CRC-only telemetry frame some ticks ahead of the stream (pre-play)."""
        latest = self.bridge.latest_tick or 0
        rng = random.Random(seed)
        self._bridge_feed(p.telemetry_frame((latest + ahead) & 0xFF, rng.uniform(-3, 3),
                                            0.5, 0.1, 0.0, 0.0))

    @rule()
    def reorder(self):
        """Swap the frames in flight."""
        self.up.reverse()
        self.down.reverse()

    @rule(seed=st.integers(min_value=0, max_value=2 ** 32 - 1), sync=st.booleans())
    def forge(self, seed, sync):
        """Forged commands with a fresh echo and correct CRC, and forged telemetry."""
        rng = random.Random(seed)
        tick = max(self.robot.tick - 1, 0)
        ce = rng.randrange(16) << 4 | tick % 16
        if sync:
            body = struct.pack('<BIBhh', 0xCA, (rng.getrandbits(28) << 4) | ce >> 4, ce,
                               1000, 0)
        else:
            body = struct.pack('<BBhh', 0xC8, ce, 1000, 0)
        self._robot_feed(wire_of(body + rng.randbytes(4)))
        self._bridge_feed(p.telemetry_frame(rng.randrange(256), 5.0, 5.0, 0.0, 0.0, 0.0))

    @rule(cycles=st.integers(min_value=1, max_value=20))
    def second_robot(self, cycles):
        """
        Put another robot of the fleet on the channel (ours is jammed meanwhile).

        Its frames reach our laptop, our laptop's commands reach it; it acts on none.
        """
        for _ in range(cycles):
            self.cycle += 1
            self.recorded_down.append(self._robot_frame())     # ours is jammed meanwhile
            self._bridge_feed(self.other.next_frame(3.0, 3.0, 0.0, 0.0, 0.0))
            command = self._bridge_command(0.4, 0.0)
            if command is not None:
                assert self.other.feed(command) == []
                self.recorded_up.append(command)
        self.up.clear()
        self.down.clear()

    @rule()
    def reboot_robot(self):
        self.robot.new_epoch()

    @rule()
    def restart_bridge(self):
        """Restart the bridge: it resumes above its persisted counter (reserve 3000)."""
        self.bridge = p.BridgeLink(self.key, counter_start=self.bridge.counter + 3000,
                                   robot_id=1)
        self.up.clear()

    @rule(back=st.integers(min_value=1, max_value=3000))
    def restart_bridge_rolled_back(self, back):
        """Restart from a counter file rolled back by ``back`` counters."""
        self.bridge = p.BridgeLink(self.key, counter_start=max(0, self.bridge.counter - back),
                                   robot_id=1)
        self.up.clear()

    @invariant()
    def the_robot_is_fail_safe_or_consistent(self):
        assert self.robot.last_counter is None or \
            (self.robot.epoch, self.robot.last_counter) in self.ledger
        assert self.other.counts['accepted'] == 0


TestHostileLink = HostileLink.TestCase
TestHostileLink.settings = hyp_settings(max_examples=60, stateful_step_count=40,
                                        deadline=None)


def test_hostile_link_machine_drives_genuine_sessions_through():
    # The machine's invariant holds trivially if nothing is ever accepted: a fixed run of
    # its rules (reboots and restarts included) accepts genuine commands.
    machine = HostileLink()
    machine.genuine_cycles(60)
    machine.reboot_robot()
    machine.genuine_cycles(60)
    machine.restart_bridge()
    machine.genuine_cycles(80)
    machine.jam_both_ways(30)
    machine.genuine_cycles(60)
    machine.restart_bridge_rolled_back(2000)
    machine.genuine_cycles(80)
    machine.second_robot(10)
    machine.genuine_cycles(60)
    # (after the 30-tick jam, the poses up to the next verified SEAL are withheld: up to 19)
    assert machine.accepted > 250 and machine.published > 230
