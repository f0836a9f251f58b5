"""
Wire protocol (version 3) of the laptop <-> robot radio link (NRF24L01 over 9600 baud serial).

The byte layouts, MAC inputs, receiver rules, the threat model and golden byte vectors are
specified in ``docs/protocol.md``; this module is the reference implementation of that
document, for both ends:

* :class:`RobotLink` is the robot's end (what the firmware does): it verifies commands and
  produces its frame stream (telemetry, and every tenth frame a SEAL frame);
* :class:`BridgeLink` is the laptop's end: it produces commands and verifies the robot's
  stream.

Security in one paragraph (details in the document): the robot starts a new 32-bit
*epoch* at every boot; every command MAC covers the robot's id, the epoch, a 32-bit
command counter that never repeats for a key, and the robot *tick* (its frame number) the
laptop saw last, so a
command is valid only in the robot's current boot and only while that tick is at most
``freshness_ticks`` (10, 200 ms) old on the robot's own clock.  The laptop adopts an epoch
only from an authenticated ANNOUNCE seal that echoes one of its own recent counters.  Every
SEAL frame carries a 4-byte MAC over itself and the nine telemetry frames of its block, so
spoofed telemetry is detected within a block (0.2 s).  The robot latches a fail-safe stop
after ``failsafe_limit`` MAC failures within ``failsafe_window_ticks`` and computes at
most ``mac_budget`` MACs per tick.  Command values and telemetry poses are encrypted with
ChaCha20 (keystream per direction and per robot key), then MACed as sent.

Layers, from the wire inwards: ``0x00 + COBS(raw) + 0x00`` per frame; raw = body [+ 4-byte
truncated HMAC-SHA256] + CRC-16/CCITT-FALSE (little-endian); body = a header byte (version,
type, flags) and little-endian fixed-point fields (values encrypted on an authenticated link).
Pure standard library (no rclpy).
"""

import binascii
import collections
import dataclasses
import enum
import hmac
import math
import numbers
import os
import random
import stat
import struct
from typing import Callable, Deque, Dict, Iterator, List, Optional, Tuple, Union

from t3mpc_ros.core.settings import fail

# --------------------------------------------------------------------------------------------
# Link budget
# --------------------------------------------------------------------------------------------

#: Serial speed of the laptop <-> relay leg (8N1: 10 bits on the wire per byte).
BAUD = 9600
#: Control rate: one command and one robot frame per cycle.
RATE_HZ = 50
#: Bytes one direction can carry per cycle: 9600 / 10 / 50.
BUDGET_BYTES_PER_CYCLE = BAUD / 10.0 / RATE_HZ
#: Fraction of the budget the steady-state load may use.
BUDGET_LIMIT = 0.8
#: Largest nRF24L01 payload; every frame (COBS form, delimiters excluded) must fit in one.
RADIO_PAYLOAD_MAX = 32

# --------------------------------------------------------------------------------------------
# Header byte: bits 7-6 version, 5-4 type, 3-0 flags (docs/protocol.md section 4)
# --------------------------------------------------------------------------------------------

VERSION = 3
_VERSION_SHIFT = 6
_TYPE_SHIFT = 4
# Commands
FLAG_AUTH = 0x08
FLAG_STOP = 0x04
FLAG_SYNC = 0x02
FLAG_HELLO = 0x01
# Telemetry
FLAG_SATURATED = 0x04
_RESERVED_TLM = 0x0B
# Seal: bit 3 FAILSAFE, bits 2-0 page (0..4; 5..7 malformed)
FLAG_FAILSAFE = 0x08
_PAGE_MASK = 0x07

MAC_LEN = 4
CRC_LEN = 2
COUNTER_MAX = 0xFFFFFFFF
#: The robot starts a new epoch before its tick reaches 2**24 (93 h at 50 Hz), so a tick is
#: always sent in full by an ANNOUNCE seal (8 bits of seq + 16 bits of tick_hi).
TICK_LIMIT = 1 << 24
#: Frames per block: a SEAL frame at every tick that is a multiple of 10, authenticating the
#: nine telemetry frames before it (the SEAL at tick 0, the first frame after a boot,
#: authenticates none: it announces the new epoch at once).
BLOCK_FRAMES = 10
#: Width of the counter and echo fields of a normal authenticated command (4 bits each).
_NIBBLE = 0x0F
#: Normal authenticated commands are placed within 15 counters of the last accepted one.
COUNTER_WINDOW = 15
#: Domain-separation bytes at the start of every MAC input.
_DOMAIN_COMMAND = b'C'
_DOMAIN_ROBOT = b'R'
_DOMAIN_EPOCH = b'E'
_DOMAIN_ROBOT_KEY = b'I'
_DOMAIN_CIPHER = b'K'
#: Robot ids are u16: 0 for a lone robot, 1..N for a fleet of N (never on the wire).
ROBOT_ID_MAX = 0xFFFF

# Fixed-point scales (code = lround(value * scale), then saturated symmetrically).
CMD_V_SCALE = 1000.0      # mm/s per m/s
CMD_OMEGA_SCALE = 1000.0  # mrad/s per rad/s
TLM_POS_SCALE = 1000.0    # mm per m
TLM_THETA_SCALE = 1000.0  # mrad per rad
TLM_V_SCALE = 100.0       # units of 10 mm/s per m/s
TLM_OMEGA_SCALE = 40.0    # units of 25 mrad/s per rad/s
INT16_LIMIT = 32767       # symmetric saturation: -32768 is never emitted
INT8_LIMIT = 127          # symmetric saturation: -128 is never emitted


class FrameType(enum.IntEnum):
    """Frame type, as carried in bits 5-4 of the header byte (3 is reserved)."""

    COMMAND = 0
    TELEMETRY = 1
    SEAL = 2


class CommandKind(enum.Enum):
    """The four command layouts (docs/protocol.md section 5)."""

    NORMAL = 'normal'      # authenticated, 4-bit counter and echo
    SYNC = 'sync'          # authenticated, full 32-bit counter
    HELLO = 'hello'        # authenticated without epoch: asks the robot to announce itself
    PLAIN = 'plain'        # unauthenticated (bench only)


# Bodies (header included, MAC and CRC excluded), see docs/protocol.md section 5.
_CMD_BODY = struct.Struct('<BBhh')         # header, ce (counter4 << 4 | echo4), v, omega
_CMD_SYNC_BODY = struct.Struct('<BIBhh')   # header, counter, ce, v, omega
_CMD_BODY_HEAD = struct.Struct('<BB')      # header, ce (the values follow)
_CMD_SYNC_HEAD = struct.Struct('<BIB')     # header, counter, ce
_VALUES = struct.Struct('<hh')             # v, omega: encrypted on an authenticated link
_TLM_BODY = struct.Struct('<BBhhhbb')      # header, seq, x, y, theta, v, omega
_SEAL_BODY = struct.Struct('<BB7s')        # header, seq, page payload
_ANNOUNCE = struct.Struct('<IHB')          # epoch, tick bits 8..23, echo (low byte)
_CRC = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U16 = struct.Struct('<H')

#: Counters of the four STATUS pages of SEAL frames (pages 1-4), in wire order, with their
#: widths in bits.  Each is sent bit-inverted modulo 2**width (docs/protocol.md 5.6).
STATUS_PAGES = (
    (('accepted', 16), ('crc_errors', 16), ('mac_errors', 16), ('sequence_gaps', 8)),
    (('replays', 16), ('stale', 16), ('auth_mismatch', 16), ('watchdog_stops', 8)),
    (('unsynced', 16), ('window_rejects', 16), ('malformed', 16), ('failsafe_trips', 8)),
    (('dropped', 16), ('overruns', 16), ('failsafe_held', 16), ('hello', 8)),
)
STATUS_FIELDS = tuple(field for page in STATUS_PAGES for field in page)
_PAGE_STRUCT = struct.Struct('<HHHB')

#: Largest raw frame (SYNC command: 10 body + 4 MAC + 2 CRC) and its COBS form.
MAX_FRAME_LEN = _CMD_SYNC_BODY.size + MAC_LEN + CRC_LEN
MAX_ENCODED_LEN = MAX_FRAME_LEN + 1

KEY_MIN_LEN = 16
KEY_MAX_LEN = 64


class ProtocolError(ValueError):
    """An encoder or key argument is invalid (never raised by the decoders)."""


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

def _require_int(obj, field: str, value, low: int, high: int) -> None:
    """Fail unless value is an int (not bool) in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        fail(obj, field, value, 'an integer in [{}, {}]'.format(low, high))


@dataclasses.dataclass(frozen=True)
class LinkSettings:
    """
    Tunables of the link; both ends must use the same values (the defaults are the protocol).

    :param freshness_ticks: the robot rejects a command whose echoed tick is older than this
        many of its frames (10: 200 ms); at most 15, the reach of the 4-bit echo.
    :param placement_ticks: the robot places a normal (4-bit counter) command only while
        the ticks since its last accepted command plus the authenticated frames it has
        received since (stale or rejected ones) are at most this many; otherwise the
        bridge may have used more than 15 counters since, and it waits for a SYNC frame.
    :param sync_every: the bridge sends a SYNC frame (full counter) first and then every
        ``sync_every`` frames; >= 12 keeps the mean command load <= 80 % of the budget.
    :param sync_window: a SYNC counter is accepted only within (last, last + sync_window].
    :param stuck_limit: this many authentic, fresh SYNC frames rejected in a row (old or
        beyond the window: the counters of robot and bridge no longer meet) make the robot
        start a new epoch, so that the bridge re-synchronises (only a key holder can cause it).
    :param hello_every: without an epoch the bridge sends a HELLO frame every this many
        cycles (and nothing in between).
    :param echo_window: the bridge adopts an epoch only from an ANNOUNCE that echoes one of
        its last ``echo_window`` counters (100: 2 s).
    :param failsafe_limit: MAC failures within ``failsafe_window_ticks`` that latch the
        robot's fail-safe stop.
    :param failsafe_window_ticks: window of the MAC failure count [robot ticks] (50: 1 s).
    :param failsafe_resume: consecutive accepted commands, with no MAC failure in between,
        that release the fail-safe (25: 0.5 s of the genuine stream).
    :param buffer_cap: bytes a receiver buffers without a delimiter before it discards them.
    :param resync_frames: an unauthenticated sequence re-bases after this many consecutive
        frames outside its window whose numbers follow each other (a restarted sender).
    :param seq_window: forward window of the 8-bit sequences (robot stream, plain commands).
    :param mac_budget: MAC computations (HELLO, SYNC, NORMAL alike) the robot makes per tick
        (between two :meth:`RobotLink.next_frame` calls); a candidate that passes the cheap
        checks when they are spent is dropped unchecked (``dropped``), so a flood of
        forgeries cannot take more of the robot's CPU than this.
    """

    freshness_ticks: int = 10
    placement_ticks: int = 12
    sync_every: int = 16
    sync_window: int = 1 << 16
    stuck_limit: int = 3
    hello_every: int = 2
    echo_window: int = 100
    failsafe_limit: int = 8
    failsafe_window_ticks: int = 50
    failsafe_resume: int = 25
    buffer_cap: int = 64
    resync_frames: int = 4
    seq_window: int = 128
    mac_budget: int = 2

    def __post_init__(self):
        """Validate every field once."""
        _require_int(self, 'freshness_ticks', self.freshness_ticks, 1, _NIBBLE)
        _require_int(self, 'placement_ticks', self.placement_ticks, 1, COUNTER_WINDOW - 1)
        _require_int(self, 'sync_every', self.sync_every, 1, COUNTER_WINDOW + 1)
        if mean_command_bytes(self.sync_every) > BUDGET_LIMIT * BUDGET_BYTES_PER_CYCLE:
            fail(self, 'sync_every', self.sync_every,
                 '>= 12 so that the mean command load stays <= 80 % of the budget')
        _require_int(self, 'sync_window', self.sync_window, 1, COUNTER_MAX)
        _require_int(self, 'stuck_limit', self.stuck_limit, 1, 255)
        _require_int(self, 'hello_every', self.hello_every, 2, 1000)
        _require_int(self, 'echo_window', self.echo_window, 1, 255)
        _require_int(self, 'failsafe_limit', self.failsafe_limit, 1, 255)
        _require_int(self, 'failsafe_window_ticks', self.failsafe_window_ticks, 1, 65535)
        _require_int(self, 'failsafe_resume', self.failsafe_resume, 1, 65535)
        _require_int(self, 'buffer_cap', self.buffer_cap, MAX_ENCODED_LEN, 4096)
        _require_int(self, 'resync_frames', self.resync_frames, 1, 255)
        _require_int(self, 'seq_window', self.seq_window, 1, 255)
        _require_int(self, 'mac_budget', self.mac_budget, 1, 16)


# --------------------------------------------------------------------------------------------
# Primitives: CRC, COBS, MAC, fixed point
# --------------------------------------------------------------------------------------------

def crc16(data: bytes) -> int:
    """
    CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR.

    :param data: bytes to check.
    :returns: the CRC (0..0xFFFF); ``crc16(b'123456789') == 0x29B1``.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """
    COBS-encode data: the result contains no 0x00 byte and is len(data) + 1 bytes long.

    (for len(data) <= 254; one more byte per further 254 bytes).  Delimiters are not added.

    :param data: any bytes.
    :returns: the stuffed bytes.
    """
    out = bytearray(b'\x00')
    code_at = 0
    code = 1
    closed_full_block = False
    for byte in data:
        closed_full_block = False
        if byte:
            out.append(byte)
            code += 1
            if code == 0xFF:
                # A full block of 254 non-zero bytes implies no zero after it.
                out[code_at] = code
                code_at = len(out)
                out.append(0)
                code = 1
                closed_full_block = True
        else:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
    if closed_full_block:
        # Data ended exactly after a full block: no empty trailing block (canonical COBS).
        out.pop()
    else:
        out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """
    Decode one COBS block sequence (delimiters already removed).

    :param data: the stuffed bytes (no 0x00 allowed).
    :returns: the original bytes.
    :raises ValueError: on an empty input, a 0x00 byte or a code byte pointing past the end.
    """
    if not data:
        raise ValueError('COBS: empty input')
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError('COBS: zero byte at offset {}'.format(i))
        end = i + code
        if end > n:
            raise ValueError('COBS: block at offset {} runs past the end'.format(i))
        block = data[i + 1:end]
        if 0 in block:
            raise ValueError('COBS: zero byte inside block at offset {}'.format(i))
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def mac4(key: bytes, message: bytes) -> bytes:
    """Return the first 4 bytes of HMAC-SHA256(key, message)."""
    return hmac.digest(key, message, 'sha256')[:MAC_LEN]


def command_mac_input(robot_id: int, epoch: int, counter: int, echo_tick: int,
                      body: bytes) -> bytes:
    """
    Return the MAC input of a command: 'C' || robot_id || epoch || counter || echo_tick || body.

    robot_id is u16, the three others u32, all little-endian; a HELLO frame uses epoch =
    echo_tick = 0.  ``body`` is the frame as sent (command values encrypted): 21 bytes for
    NORMAL, 25 for SYNC / HELLO, one SHA-256 block after the key's pads.
    """
    return _DOMAIN_COMMAND + struct.pack('<HIII', robot_id, epoch, counter, echo_tick) + body


def seal_mac_input(robot_id: int, epoch: int, tick: int, bodies: List[bytes],
                   seal_body: bytes, echo_counter: Optional[int] = None) -> bytes:
    """
    Return the MAC input of a SEAL frame.

    'R' || robot_id u16 || epoch || tick (of the seal) || the telemetry bodies of the block
    as sent (encrypted), in tick order (ticks tick-9 .. tick-1; none at tick 0) || the seal's
    own body || (ANNOUNCE page only) the full 32-bit echoed counter.
    """
    message = _DOMAIN_ROBOT + struct.pack('<HII', robot_id, epoch, tick) + b''.join(bodies) \
        + seal_body
    if echo_counter is not None:
        message += _U32.pack(echo_counter)
    return message


# --------------------------------------------------------------------------------------------
# Keys: per-robot keys, the epoch function, ChaCha20 (docs/protocol.md sections 6 and 11)
# --------------------------------------------------------------------------------------------

def _require_robot_id(robot_id) -> int:
    return _require_u('robot_id', robot_id, 0, ROBOT_ID_MAX)


def robot_key(master: bytes, robot_id: int) -> bytes:
    """
    Derive robot ``robot_id``'s link key from a fleet's master key.

    ``HMAC-SHA256(master, 'I' || robot_id u16)``, 32 bytes: each robot holds only its own key,
    so a robot that is opened up gives away neither the master nor another robot's key.

    :param master: the master key (16..64 bytes, the key file format).
    :param robot_id: 0..65535 (a fleet of N uses 1..N).
    """
    _check_key(master, True, 'robot_key')
    return hmac.digest(bytes(master), _DOMAIN_ROBOT_KEY + _U16.pack(_require_robot_id(robot_id)),
                       'sha256')


def derive_epoch(key: bytes, robot_id: int, boot_count: int, sub: int,
                 entropy: bytes) -> int:
    """
    Return the epoch a robot starts (docs/protocol.md section 7.2).

    The first 4 bytes (LE) of HMAC-SHA256(key, 'E' || robot_id u16 || boot_count u32 || sub
    u16 || entropy[8]), 1 if they are 0.

    :param key: the robot's key.
    :param robot_id: the robot's id.
    :param boot_count: the EEPROM boot counter (written before use).
    :param sub: epochs started in this boot before this one (stuck rule, tick limit).
    :param entropy: 8 bytes gathered at boot (watchdog jitter on the chip), so an erased
        EEPROM that repeats a boot count does not repeat an epoch.
    """
    _check_key(key, True, 'derive_epoch')
    _require_u('boot_count', boot_count, 0, COUNTER_MAX)
    _require_u('sub', sub, 0, 0xFFFF)
    if not isinstance(entropy, (bytes, bytearray)) or len(entropy) != 8:
        raise ProtocolError('entropy must be 8 bytes, got {!r} of length {}'.format(
            type(entropy).__name__, len(entropy) if hasattr(entropy, '__len__') else '?'))
    message = _DOMAIN_EPOCH + struct.pack('<HIH', _require_robot_id(robot_id), boot_count,
                                          sub) + bytes(entropy)
    epoch = _U32.unpack(hmac.digest(bytes(key), message, 'sha256')[:4])[0]
    return epoch or 1


_CHACHA_CONSTANTS = struct.unpack('<4I', b'expand 32-byte k')
_MASK32 = 0xFFFFFFFF


def _rotl(value: int, bits: int) -> int:
    return ((value << bits) | (value >> (32 - bits))) & _MASK32


def _quarter_round(state: List[int], a: int, b: int, c: int, d: int) -> None:
    """RFC 8439 section 2.1 on four words of ``state``, in place."""
    state[a] = (state[a] + state[b]) & _MASK32
    state[d] = _rotl(state[d] ^ state[a], 16)
    state[c] = (state[c] + state[d]) & _MASK32
    state[b] = _rotl(state[b] ^ state[c], 12)
    state[a] = (state[a] + state[b]) & _MASK32
    state[d] = _rotl(state[d] ^ state[a], 8)
    state[c] = (state[c] + state[d]) & _MASK32
    state[b] = _rotl(state[b] ^ state[c], 7)


def chacha20_block(key: bytes, counter: int, nonce: bytes) -> bytes:
    """
    Return one 64-byte ChaCha20 keystream block (RFC 8439 section 2.3, 20 rounds).

    :param key: 32 bytes (8 little-endian words).
    :param counter: the 32-bit block counter.
    :param nonce: 12 bytes (3 little-endian words).
    """
    if len(key) != 32 or len(nonce) != 12:
        raise ProtocolError('ChaCha20 needs a 32-byte key and a 12-byte nonce, got {} and '
                            '{} bytes'.format(len(key), len(nonce)))
    _require_u('counter', counter, 0, _MASK32)
    initial = list(_CHACHA_CONSTANTS) + list(struct.unpack('<8I', key)) + [counter] + \
        list(struct.unpack('<3I', nonce))
    state = list(initial)
    for _ in range(10):          # 10 double rounds: columns, then diagonals
        _quarter_round(state, 0, 4, 8, 12)
        _quarter_round(state, 1, 5, 9, 13)
        _quarter_round(state, 2, 6, 10, 14)
        _quarter_round(state, 3, 7, 11, 15)
        _quarter_round(state, 0, 5, 10, 15)
        _quarter_round(state, 1, 6, 11, 12)
        _quarter_round(state, 2, 7, 8, 13)
        _quarter_round(state, 3, 4, 9, 14)
    return struct.pack('<16I', *((w + i) & _MASK32 for w, i in zip(state, initial)))


def chacha20_xor(key: bytes, counter: int, nonce: bytes, data: bytes) -> bytes:
    """
    Encrypt (or decrypt) ``data`` with ChaCha20 from block ``counter`` on (RFC 8439 2.4).

    :param key: 32 bytes.
    :param counter: the first block's counter.
    :param nonce: 12 bytes.
    :param data: plaintext or ciphertext.
    """
    out = bytearray()
    for start in range(0, len(data), 64):
        block = chacha20_block(key, counter + start // 64, nonce)
        out += bytes(a ^ b for a, b in zip(data[start:start + 64], block))
    return bytes(out)


def _xor(data: bytes, stream: bytes) -> bytes:
    return bytes(a ^ b for a, b in zip(data, stream))


class LinkKeys:
    """
    One robot key expanded for the link: the MAC key and the two ChaCha20 keys.

    ``K_cmd = HMAC-SHA256(key, 'K' || 'C')`` for the command values, ``K_tlm = HMAC-SHA256(key,
    'K' || 'T')`` for the telemetry bodies.  A command uses keystream bytes ``4 (c mod 16)
    .. + 3`` of block ``c >> 4`` (nonce zero) for counter ``c``; telemetry bytes ``8 (tick mod
    8) .. + 7`` of block ``tick >> 3`` with nonce ``epoch u32 || 8 zero bytes``.  The last
    block of each direction is kept, so one block serves 16 commands or 8 telemetry frames.

    :param key: the robot's key (16..64 bytes).
    """

    def __init__(self, key: bytes):
        self.mac = bytes(key)
        self.k_cmd = hmac.digest(self.mac, _DOMAIN_CIPHER + b'C', 'sha256')
        self.k_tlm = hmac.digest(self.mac, _DOMAIN_CIPHER + b'T', 'sha256')
        self._cmd_block: Tuple[Optional[int], bytes] = (None, b'')
        self._tlm_block: Tuple[Optional[Tuple[int, int]], bytes] = (None, b'')

    def command_stream(self, counter: int) -> bytes:
        """Return the 4 keystream bytes of command counter ``counter``."""
        index = counter >> 4
        if self._cmd_block[0] != index:
            self._cmd_block = (index, chacha20_block(self.k_cmd, index, bytes(12)))
        offset = 4 * (counter & 15)
        return self._cmd_block[1][offset:offset + 4]

    def telemetry_stream(self, epoch: int, tick: int) -> bytes:
        """Return the 8 keystream bytes of the telemetry frame of ``tick`` in ``epoch``."""
        index = (epoch, tick >> 3)
        if self._tlm_block[0] != index:
            nonce = _U32.pack(epoch) + bytes(8)
            self._tlm_block = (index, chacha20_block(self.k_tlm, tick >> 3, nonce))
        offset = 8 * (tick & 7)
        return self._tlm_block[1][offset:offset + 8]


def telemetry_cipher(body: bytes, keys: LinkKeys, epoch: int, tick: int) -> bytes:
    """
    Encrypt or decrypt a 10-byte telemetry body: XOR bytes 2..9 with the tick's keystream.

    Header and seq stay in clear.  The same call undoes it.
    """
    return body[:2] + _xor(body[2:], keys.telemetry_stream(epoch, tick))


def lround(x: float) -> int:
    """
    Round to the nearest integer, halves away from zero, exactly as C's ``lround``.

    ``floor(|x| + 0.5)`` is not the same: the addition rounds, so 0.49999999999999994 gave 1.
    Here the fraction ``|x| - floor(|x|)`` is exact in binary floating point (no rounding),
    so it is compared with 0.5 exactly.
    """
    magnitude = abs(x)
    whole = math.floor(magnitude)
    code = int(whole) + (1 if magnitude - whole >= 0.5 else 0)
    return code if x >= 0.0 else -code


def _fixed(value: float, scale: float, limit: int) -> Tuple[int, bool]:
    """
    Return (code, saturated): lround(value * scale) clamped to +-limit.

    ``saturated`` is True when the rounded code had to be clamped (a value that rounds to
    the limit itself is not saturated).  Values far out of range are clamped before the int
    conversion, so huge finite values cannot overflow anything.
    """
    scaled = value * scale
    if abs(scaled) > limit + 1:
        return (limit if scaled > 0 else -limit), True
    code = lround(scaled)
    if abs(code) > limit:
        return (limit if code > 0 else -limit), True
    return code, False


def _finite(name: str, value) -> float:
    """Return value as float; raise ProtocolError unless it is a finite real number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ProtocolError('{} = {!r} is invalid: must be a finite real number'.format(
            name, value))
    as_float = float(value)
    if not math.isfinite(as_float):
        raise ProtocolError(
            '{} = {!r} is not finite: NaN/inf are never encoded, send a STOP frame '
            'instead'.format(name, value))
    return as_float


def _require_u(name: str, value, low: int, high: int) -> int:
    """Return value if it is an int in [low, high]; raise ProtocolError otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ProtocolError('{} = {!r} is invalid: must be an int in [{}, {}]'.format(
            name, value, low, high))
    return value


def _check_key(key, authenticate, who: str) -> Optional[bytes]:
    """Validate the (key, authenticate) pair of an end of the link; never echo the key."""
    if not isinstance(authenticate, bool):
        raise ProtocolError('{}: authenticate must be True or False, got {!r}'.format(
            who, authenticate))
    if key is None:
        if authenticate:
            raise ProtocolError(
                '{}: key is None; pass authenticate=False explicitly to run the link '
                'without authentication'.format(who))
        return None
    if not authenticate:
        raise ProtocolError(
            '{}: a key was given with authenticate=False; pass key=None to disable '
            'authentication'.format(who))
    if not isinstance(key, (bytes, bytearray)):
        raise ProtocolError('{}: key must be bytes, got {}'.format(who, type(key).__name__))
    if not KEY_MIN_LEN <= len(key) <= KEY_MAX_LEN:
        raise ProtocolError('{}: key is {} bytes long, must be {}..{} bytes'.format(
            who, len(key), KEY_MIN_LEN, KEY_MAX_LEN))
    return bytes(key)


def _frame(raw_without_crc: bytes) -> bytes:
    """Append the CRC, COBS-encode and add both delimiters: the exact bytes a sender writes."""
    raw = raw_without_crc + _CRC.pack(crc16(raw_without_crc))
    return b'\x00' + cobs_encode(raw) + b'\x00'


def _header(frame_type: FrameType, flags: int) -> int:
    """Compose a header byte."""
    return (VERSION << _VERSION_SHIFT) | (int(frame_type) << _TYPE_SHIFT) | flags


# --------------------------------------------------------------------------------------------
# Stateless frame builders (used by both ends and for the golden vectors)
# --------------------------------------------------------------------------------------------

def _command_codes(v: float, omega: float, stop: bool) -> Tuple[int, int]:
    v = _finite('v', v)
    omega = _finite('omega', omega)
    if stop:
        return 0, 0
    return _fixed(v, CMD_V_SCALE, INT16_LIMIT)[0], _fixed(omega, CMD_OMEGA_SCALE, INT16_LIMIT)[0]


def command_frame(kind: CommandKind, v: float, omega: float, *, counter: int,
                  key: Union[None, bytes, 'LinkKeys'] = None, epoch: int = 0,
                  echo_tick: int = 0, stop: bool = False, robot_id: int = 0) -> bytes:
    """
    Build one COMMAND frame as written to the wire (delimiters included).

    :param kind: NORMAL, SYNC, HELLO (always STOP, v = omega = 0, epoch = echo = 0) or
        PLAIN (unauthenticated; counter's low byte is the seq).
    :param v: linear speed [m/s]; int16 mm/s, lround, saturated to +-32.767 m/s.
    :param omega: angular rate [rad/s]; int16 mrad/s, same rules.
    :param counter: 32-bit command counter, 1..2**32-1.
    :param key: MAC key (16..64 bytes); required unless PLAIN.
    :param epoch: the robot's epoch (1..2**32-1) for NORMAL and SYNC.
    :param echo_tick: full robot tick echoed (NORMAL and SYNC; its low 4 bits are sent).
    :param stop: STOP flag (the robot stops; values sent as zero, then encrypted).
    :param robot_id: the addressed robot's id (in the MAC only).
    :returns: the wire bytes ``00 COBS(raw) 00``: NORMAL and SYNC values encrypted with the
        counter's keystream (section 6.3), then MACed as sent.
    :raises ProtocolError: on non-finite values or arguments out of range.
    """
    _require_u('counter', counter, 1, COUNTER_MAX)
    if kind == CommandKind.HELLO:
        stop, v, omega, epoch, echo_tick = True, 0.0, 0.0, 0, 0
    v_code, w_code = _command_codes(v, omega, stop)
    stop_flag = FLAG_STOP if stop else 0
    if kind == CommandKind.PLAIN:
        return _frame(_CMD_BODY.pack(_header(FrameType.COMMAND, stop_flag), counter & 0xFF,
                                     v_code, w_code))
    if key is None:
        raise ProtocolError('{} command frames are authenticated: key required'.format(
            kind.value))
    keys = key if isinstance(key, LinkKeys) else LinkKeys(_check_key(key, True, 'command'))
    _require_robot_id(robot_id)
    if kind != CommandKind.HELLO:
        _require_u('epoch', epoch, 1, COUNTER_MAX)
        _require_u('echo_tick', echo_tick, 0, TICK_LIMIT - 1)
    ce = (counter & _NIBBLE) << 4 | (echo_tick & _NIBBLE)
    values = _VALUES.pack(v_code, w_code)
    if kind != CommandKind.HELLO:
        values = _xor(values, keys.command_stream(counter))
    if kind == CommandKind.NORMAL:
        body = _CMD_BODY_HEAD.pack(_header(FrameType.COMMAND, FLAG_AUTH | stop_flag), ce)
    else:
        flags = FLAG_AUTH | stop_flag | FLAG_SYNC | (FLAG_HELLO if kind == CommandKind.HELLO
                                                     else 0)
        body = _CMD_SYNC_HEAD.pack(_header(FrameType.COMMAND, flags), counter, ce)
    body += values
    return _frame(body + mac4(keys.mac, command_mac_input(robot_id, epoch, counter,
                                                          echo_tick, body)))


def telemetry_body(seq: int, x: float, y: float, theta: float, v: float,
                   omega: float) -> bytes:
    """
    Return the 10-byte body of a TELEMETRY frame (header .. omega, no CRC).

    :param seq: low 8 bits of the robot tick.
    :param x: position [m]; int16 mm, saturated to +-32.767 m.
    :param y: position [m]; int16 mm, saturated to +-32.767 m.
    :param theta: heading [rad]; wrapped to [-pi, pi] (math.remainder), then int16 mrad.
    :param v: measured linear speed [m/s]; int8 in 10 mm/s units (+-1.27 m/s).
    :param omega: measured angular rate [rad/s]; int8 in 25 mrad/s units (+-3.175 rad/s).
    :raises ProtocolError: on non-finite values or a bad seq.
    """
    _require_u('seq', seq, 0, 0xFF)
    x, y, theta = _finite('x', x), _finite('y', y), _finite('theta', theta)
    v, omega = _finite('v', v), _finite('omega', omega)
    x_code, sat_x = _fixed(x, TLM_POS_SCALE, INT16_LIMIT)
    y_code, sat_y = _fixed(y, TLM_POS_SCALE, INT16_LIMIT)
    # remainder() is exact and lands in [-pi, pi]; 1000 * pi rounds to 3142 < 32767.
    t_code, _ = _fixed(math.remainder(theta, 2.0 * math.pi), TLM_THETA_SCALE, INT16_LIMIT)
    v_code, sat_v = _fixed(v, TLM_V_SCALE, INT8_LIMIT)
    w_code, sat_w = _fixed(omega, TLM_OMEGA_SCALE, INT8_LIMIT)
    flags = FLAG_SATURATED if (sat_x or sat_y or sat_v or sat_w) else 0
    return _TLM_BODY.pack(_header(FrameType.TELEMETRY, flags), seq, x_code, y_code, t_code,
                          v_code, w_code)


def telemetry_frame(seq: int, x: float, y: float, theta: float, v: float, omega: float, *,
                    key: Union[None, bytes, 'LinkKeys'] = None, epoch: int = 0,
                    tick: Optional[int] = None) -> bytes:
    """
    Build one TELEMETRY frame as written to the wire (see :func:`telemetry_body`).

    Without ``key`` the body is sent in clear (an unauthenticated link); with it, bytes 2..9
    are encrypted for ``epoch`` and the full ``tick`` (whose low byte must be ``seq``).
    """
    body = telemetry_body(seq, x, y, theta, v, omega)
    if key is None:
        return _frame(body)
    keys = key if isinstance(key, LinkKeys) else LinkKeys(_check_key(key, True, 'telemetry'))
    _require_u('epoch', epoch, 1, COUNTER_MAX)
    _require_u('tick', tick, 0, TICK_LIMIT - 1)
    if tick & 0xFF != seq:
        raise ProtocolError('tick = {} does not end in seq = {}'.format(tick, seq))
    return _frame(telemetry_cipher(body, keys, epoch, tick))


def status_payload(page: int, counters: Dict[str, int]) -> bytes:
    """
    Return the 7-byte payload of STATUS page 1..4: its counters, bit-inverted.

    Each counter is sent as ``~count mod 2**width``: small counts, the common case, then hold
    no zero byte (3 is FC FF, not 03 00), which keeps the frame clear of COBS re-framing.
    """
    fields = STATUS_PAGES[page - 1]
    return _PAGE_STRUCT.pack(*(~counters.get(name, 0) & ((1 << width) - 1)
                               for name, width in fields))


def announce_payload(epoch: int, tick: int, echo_counter: int) -> bytes:
    """Return the 7-byte payload of an ANNOUNCE page: epoch, tick bits 8..23, echo's low byte."""
    return _ANNOUNCE.pack(epoch, (tick >> 8) & 0xFFFF, echo_counter & 0xFF)


def seal_page(tick: int) -> int:
    """
    Return the page a SEAL frame at robot tick ``tick`` carries.

    Block b = tick // 10: ANNOUNCE (0) on even blocks, STATUS pages 1..4 in turn on odd
    ones, so an ANNOUNCE every 0.4 s and each STATUS page every 1.6 s.
    """
    block = tick // BLOCK_FRAMES
    return 0 if block % 2 == 0 else 1 + (block // 2) % len(STATUS_PAGES)


def seal_frame(tick: int, payload: bytes, bodies: List[bytes], *, key: Optional[bytes],
               epoch: int, echo_counter: int = 0, failsafe: bool = False,
               robot_id: int = 0) -> bytes:
    """
    Build one SEAL frame as written to the wire (delimiters included).

    :param tick: the seal's robot tick (a multiple of 10); its low byte is the seq.
    :param payload: 7 bytes: :func:`announce_payload` or :func:`status_payload` of the page
        :func:`seal_page` gives for this tick.
    :param bodies: the nine telemetry bodies of the block as sent (encrypted with
        :func:`telemetry_cipher` on an authenticated link; ticks tick-9 .. tick-1, none at
        tick 0).
    :param key: MAC key, or None on an unauthenticated link (the MAC field is then zero).
    :param epoch: the robot's epoch.
    :param echo_counter: the full echoed command counter (ANNOUNCE page; in the MAC only).
    :param failsafe: the robot's fail-safe is latched.
    :param robot_id: the robot's id (in the MAC only).
    :returns: the wire bytes (18 of them).
    """
    _require_u('tick', tick, 0, TICK_LIMIT - 1)
    if tick % BLOCK_FRAMES:
        raise ProtocolError('tick = {} is not a seal tick (a multiple of 10)'.format(tick))
    if len(payload) != 7 or len(bodies) != (BLOCK_FRAMES - 1 if tick else 0):
        raise ProtocolError('a seal needs a 7-byte payload and the 9 telemetry bodies of '
                            'its block (none at tick 0)')
    page = seal_page(tick)
    header = _header(FrameType.SEAL, page | (FLAG_FAILSAFE if failsafe else 0))
    body = _SEAL_BODY.pack(header, tick & 0xFF, payload)
    if key is None:
        return _frame(body + bytes(MAC_LEN))
    key = key.mac if isinstance(key, LinkKeys) else key
    message = seal_mac_input(_require_robot_id(robot_id), epoch, tick, bodies, body,
                             echo_counter if page == 0 else None)
    return _frame(body + mac4(key, message))


# --------------------------------------------------------------------------------------------
# Budget
# --------------------------------------------------------------------------------------------

def wire_length(frame_type: FrameType, kind: Optional[CommandKind] = None) -> int:
    """
    Bytes one frame occupies on the serial wire: 2 delimiters + COBS(raw).

    :param frame_type: COMMAND (give ``kind``), TELEMETRY or SEAL.
    :param kind: the command layout.
    :returns: the byte count.
    """
    frame_type = FrameType(frame_type)
    if frame_type == FrameType.TELEMETRY:
        raw = _TLM_BODY.size + CRC_LEN
    elif frame_type == FrameType.SEAL:
        raw = _SEAL_BODY.size + MAC_LEN + CRC_LEN
    elif kind == CommandKind.PLAIN:
        raw = _CMD_BODY.size + CRC_LEN
    elif kind == CommandKind.NORMAL:
        raw = _CMD_BODY.size + MAC_LEN + CRC_LEN
    elif kind in (CommandKind.SYNC, CommandKind.HELLO):
        raw = _CMD_SYNC_BODY.size + MAC_LEN + CRC_LEN
    else:
        raise ProtocolError('wire_length: a COMMAND needs its kind')
    # COBS adds exactly one byte below 254 bytes; the sender writes both delimiters.
    return raw + 1 + 2


def mean_command_bytes(sync_every: int = LinkSettings.sync_every) -> float:
    """Mean wire bytes per cycle of authenticated commands: one SYNC per sync_every frames."""
    normal = wire_length(FrameType.COMMAND, CommandKind.NORMAL)
    synced = wire_length(FrameType.COMMAND, CommandKind.SYNC)
    return ((sync_every - 1) * normal + synced) / sync_every


def robot_stream_bytes_per_cycle() -> float:
    """Mean wire bytes per cycle of the robot: nine telemetry frames and one SEAL per block."""
    return ((BLOCK_FRAMES - 1) * wire_length(FrameType.TELEMETRY)
            + wire_length(FrameType.SEAL)) / BLOCK_FRAMES


# --------------------------------------------------------------------------------------------
# Framing and parsing (no keys, no state beyond the byte buffer)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CommandWire:
    """
    A CRC-valid, well-formed COMMAND as parsed (nothing verified yet).

    :param kind: the layout.
    :param stop: STOP flag.
    :param counter: the full counter (SYNC, HELLO), else None.
    :param nibble: the counter's low 4 bits (authenticated) or its low byte (PLAIN).
    :param echo: the echoed tick's low 4 bits (authenticated kinds).
    :param v_code: v in mm/s as sent (PLAIN: 0 with STOP; authenticated: still encrypted).
    :param omega_code: omega in mrad/s as sent (likewise).
    :param body: the bytes the MAC covers after its prefix.
    :param mac: the 4 MAC bytes (b'' for PLAIN).
    :param values: the 4 value bytes as sent (v, omega; encrypted on an authenticated link).
    """

    kind: CommandKind
    stop: bool
    counter: Optional[int]
    nibble: int
    echo: int
    v_code: int
    omega_code: int
    body: bytes
    mac: bytes
    values: bytes = b'\x00' * 4


@dataclasses.dataclass(frozen=True)
class TelemetryFrame:
    """
    A TELEMETRY frame (the laptop's view).

    :param seq: low 8 bits of the robot tick.
    :param x: position [m], resolution 1 mm.
    :param y: position [m].
    :param theta: heading [rad] in [-3.142, 3.142].
    :param v: measured speed [m/s], resolution 0.01.
    :param omega: measured angular rate [rad/s], resolution 0.025.
    :param saturated: the sender clamped x, y, v or omega.
    :param body: the 10 bytes the block's seal covers, as sent (encrypted on an
        authenticated link; the pose fields are then the decrypted ones).
    :param tick: the full robot tick (0 until the laptop knows it).
    """

    seq: int
    x: float
    y: float
    theta: float
    v: float
    omega: float
    saturated: bool
    body: bytes
    tick: int = 0


@dataclasses.dataclass(frozen=True)
class SealWire:
    """
    A CRC-valid, well-formed SEAL frame as parsed (MAC not verified).

    :param seq: low 8 bits of the robot tick.
    :param page: 0 ANNOUNCE, 1-4 STATUS.
    :param failsafe: FAILSAFE flag.
    :param payload: the 7 page bytes.
    :param body: header, seq, payload (9 bytes).
    :param mac: the 4 MAC bytes.
    """

    seq: int
    page: int
    failsafe: bool
    payload: bytes
    body: bytes
    mac: bytes


WireFrame = Union[CommandWire, TelemetryFrame, SealWire]


def parse_payload(payload: bytes) -> Optional[WireFrame]:
    """
    Parse a CRC-checked payload (raw without CRC); None if it is malformed.

    Checks version, type, reserved bits and the exact length for the flags.
    """
    header = payload[0]
    if header >> _VERSION_SHIFT != VERSION:
        return None
    frame_type = (header >> _TYPE_SHIFT) & 0x03
    flags = header & 0x0F
    if frame_type == FrameType.COMMAND:
        return _parse_command(flags, payload)
    if frame_type == FrameType.TELEMETRY:
        if flags & _RESERVED_TLM or len(payload) != _TLM_BODY.size:
            return None
        _, seq, x, y, theta, v, omega = _TLM_BODY.unpack(payload)
        return TelemetryFrame(seq=seq, x=x / TLM_POS_SCALE, y=y / TLM_POS_SCALE,
                              theta=theta / TLM_THETA_SCALE, v=v / TLM_V_SCALE,
                              omega=omega / TLM_OMEGA_SCALE,
                              saturated=bool(flags & FLAG_SATURATED), body=bytes(payload))
    if frame_type == FrameType.SEAL:
        page = flags & _PAGE_MASK
        if page > len(STATUS_PAGES) or len(payload) != _SEAL_BODY.size + MAC_LEN:
            return None
        body = bytes(payload[:_SEAL_BODY.size])
        _, seq, page_bytes = _SEAL_BODY.unpack(body)
        return SealWire(seq=seq, page=page, failsafe=bool(flags & FLAG_FAILSAFE),
                        payload=page_bytes, body=body, mac=bytes(payload[_SEAL_BODY.size:]))
    return None


def _parse_command(flags: int, payload: bytes) -> Optional[CommandWire]:
    auth, stop = bool(flags & FLAG_AUTH), bool(flags & FLAG_STOP)
    sync, hello = bool(flags & FLAG_SYNC), bool(flags & FLAG_HELLO)
    if not auth:
        if sync or hello or len(payload) != _CMD_BODY.size:
            return None
        _, seq, v, omega = _CMD_BODY.unpack(payload)
        kind, counter, nibble, echo, body, tag = CommandKind.PLAIN, None, seq, 0, payload, b''
    elif sync:
        if len(payload) != _CMD_SYNC_BODY.size + MAC_LEN or (hello and not stop):
            return None
        body, tag = payload[:_CMD_SYNC_BODY.size], payload[_CMD_SYNC_BODY.size:]
        _, counter, ce, v, omega = _CMD_SYNC_BODY.unpack(body)
        nibble, echo = ce >> 4, ce & _NIBBLE
        kind = CommandKind.HELLO if hello else CommandKind.SYNC
        # The SYNC frame repeats the counter's low nibble; HELLO echoes nothing.
        if nibble != counter & _NIBBLE or counter == 0 or (hello and (echo or v or omega)):
            return None
    else:
        if hello or len(payload) != _CMD_BODY.size + MAC_LEN:
            return None
        body, tag = payload[:_CMD_BODY.size], payload[_CMD_BODY.size:]
        _, ce, v, omega = _CMD_BODY.unpack(body)
        kind, counter, nibble, echo = CommandKind.NORMAL, None, ce >> 4, ce & _NIBBLE
    if stop and not auth:
        v, omega = 0, 0     # a receiver applies zero whatever the fields hold
    return CommandWire(kind=kind, stop=stop, counter=counter, nibble=nibble, echo=echo,
                       v_code=v, omega_code=omega, body=bytes(body), mac=bytes(tag),
                       values=bytes(body[-_VALUES.size:]))


class FrameReader:
    """
    Split a byte stream into CRC-valid payloads: delimiters, COBS, buffer cap, CRC.

    Never raises on input bytes and keeps at most ``buffer_cap`` bytes.  Counts ``crc_errors``
    (COBS-valid candidates with a wrong CRC), ``malformed`` (bad COBS, too short, over-long
    runs, and what :func:`parse_payload` rejects) and ``overruns`` in :attr:`counts`.
    """

    def __init__(self, buffer_cap: int, counts: Dict[str, int]):
        self._cap = buffer_cap
        self._buf = bytearray()
        self._skipping = False
        self.counts = counts

    @property
    def buffered(self) -> int:
        """Return the bytes held, never more than the cap."""
        return len(self._buf)

    def feed(self, data: bytes) -> List[WireFrame]:
        """Consume bytes; return the well-formed frames they complete, in order."""
        return list(self.frames(data))

    def frames(self, data: bytes) -> Iterator[WireFrame]:
        """
        Consume bytes, yielding each well-formed frame as soon as its delimiter is read.

        A receiver that acts on each frame before the next is taken (the robot: section 7.3
        counts the bad candidates *before* a command, not those after it in the same chunk)
        sees the same counts whatever the chunking.  Consume the iterator fully.
        """
        data = bytes(data)
        self.counts['bytes_in'] += len(data)
        pieces = data.split(b'\x00')
        last_index = len(pieces) - 1
        for index, piece in enumerate(pieces):
            delimited = index < last_index  # a delimiter follows this piece
            if self._skipping:
                # Inside an over-long run: drop bytes until the next delimiter.
                self._skipping = not delimited
                continue
            if len(self._buf) + len(piece) > self._cap:
                self._buf.clear()
                self.counts['overruns'] += 1
                self.counts['malformed'] += 1
                self._skipping = not delimited
                continue
            self._buf += piece
            if delimited and self._buf:
                frame = self._candidate(bytes(self._buf))
                self._buf.clear()
                if frame is not None:
                    yield frame

    def _candidate(self, encoded: bytes) -> Optional[WireFrame]:
        try:
            raw = cobs_decode(encoded)
        except ValueError:
            self.counts['malformed'] += 1
            return None
        if len(raw) < 1 + CRC_LEN:
            self.counts['malformed'] += 1
            return None
        payload, crc = raw[:-CRC_LEN], _CRC.unpack(raw[-CRC_LEN:])[0]
        if crc16(payload) != crc:
            self.counts['crc_errors'] += 1
            return None
        frame = parse_payload(payload)
        if frame is None:
            self.counts['malformed'] += 1
        return frame


class SeqTracker:
    """
    Freshness of an 8-bit sequence (the robot's stream at the laptop, plain commands).

    delta = (seq - last) mod 256: 0 is a duplicate, 1..window is new (delta - 1 lost),
    larger is old.  A restarted sender is let through after ``resync_frames`` old frames
    *in a row whose numbers follow each other* (each one more than the previous): frames of
    the genuine stream interleaved with stale ones never add up to a resync.
    """

    NEW, DUPLICATE, OLD, RESYNC = 'new', 'duplicate', 'old', 'resync'

    def __init__(self, window: int, resync_frames: int):
        self.window = window
        self.resync_frames = resync_frames
        self.last: Optional[int] = None   # last accepted seq
        self.extended = 0                 # local extension of the accepted sequence
        self.delta = 0                    # of the last accepted frame
        self._run = 0                     # length of the current run of consecutive old frames
        self._run_seq = 0                 # seq of the run's last frame

    def check(self, seq: int) -> str:
        """Classify seq and, when it is accepted (NEW or RESYNC), advance to it."""
        if self.last is None:
            self.last, self.extended, self.delta = seq, 0, 0
            return self.NEW
        delta = (seq - self.last) & 0xFF
        if delta == 0:
            self._run = 0
            return self.DUPLICATE
        if delta <= self.window:
            self._run = 0
            self.last, self.extended, self.delta = seq, self.extended + delta, delta
            return self.NEW
        self._run = self._run + 1 if self._run and seq == (self._run_seq + 1) & 0xFF else 1
        self._run_seq = seq
        if self._run < self.resync_frames:
            return self.OLD
        self._run = 0
        # A new base: the extension jumps by a full window so it never goes back.
        self.last, self.extended, self.delta = seq, self.extended + 256, 0
        return self.RESYNC


# --------------------------------------------------------------------------------------------
# The robot's end
# --------------------------------------------------------------------------------------------

#: The robot's link counters: those of :data:`STATUS_FIELDS`, plus what is not on the wire
#: (in the order the C library prints them: pages 1-3, then the rest, ``dropped`` last).
ROBOT_COUNTERS = tuple(name for name, _ in STATUS_FIELDS[:12]) + (
    'bytes_in', 'overruns', 'hello', 'failsafe_held', 'frames_lost', 'largest_gap', 'epochs',
    'dropped')


@dataclasses.dataclass(frozen=True)
class Command:
    """
    A command the robot accepted and acts on.

    :param counter: the verified 32-bit counter (plain: the local extension of seq).
    :param v: linear speed [m/s] (0.0 with STOP).
    :param omega: angular rate [rad/s] (0.0 with STOP).
    :param stop: STOP flag.
    :param echo_tick: the robot tick the laptop echoed (verified; plain: -1).
    :param age_ticks: robot ticks between the echoed tick and the robot's newest frame.
    """

    counter: int
    v: float
    omega: float
    stop: bool
    echo_tick: int
    age_ticks: int


class RobotLink:
    """
    The robot's end of the link: verify commands, produce the telemetry / SEAL stream.

    This is what the firmware implements (docs/protocol.md section 7); the emulator runs it.
    Call :meth:`next_frame` once per period with the pose (it returns a TELEMETRY frame, or
    the block's SEAL frame when due), and :meth:`feed` with received bytes (it returns the
    commands to act on).  :attr:`failsafe` is true while the fail-safe is latched: the robot
    must stand still.

    :param key: link key (16..64 bytes), or None together with authenticate=False.
    :param authenticate: accept only authenticated commands (False must be explicit).
    :param settings: link settings.
    :param epoch: the first epoch (1..2**32-1); None takes one from ``epoch_fn`` or ``rng``.
    :param rng: source of epochs when there is no ``epoch_fn`` (``random.SystemRandom()`` by
        default).
    :param robot_id: this robot's id (0..65535), bound into every MAC.
    :param epoch_fn: ``epoch_fn(sub)`` returns the epoch to start, ``sub`` the number of
        epochs started before it since this link was made (the firmware: :func:`derive_epoch`
        of the EEPROM boot count, ``sub`` and the boot's entropy).
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), epoch: Optional[int] = None,
                 rng: Optional[random.Random] = None, robot_id: int = 0,
                 epoch_fn: Optional[Callable[[int], int]] = None):
        key = _check_key(key, authenticate, 'RobotLink')
        self._keys = LinkKeys(key) if key is not None else None
        self._key = key
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('RobotLink: settings must be a LinkSettings')
        self.settings = settings
        self.robot_id = _require_robot_id(robot_id)
        self._rng = rng if rng is not None else random.SystemRandom()
        self._epoch_fn = epoch_fn
        self._sub = 0                   # epochs started so far (the epoch function's sub)
        self.counts: Dict[str, int] = dict.fromkeys(ROBOT_COUNTERS, 0)
        self._reader = FrameReader(settings.buffer_cap, self.counts)
        self._plain = SeqTracker(settings.seq_window, settings.resync_frames)
        self._macs_left = settings.mac_budget   # restored by next_frame only
        self.new_epoch(epoch)

    # -- epoch ---------------------------------------------------------------------------
    def new_epoch(self, epoch: Optional[int] = None) -> None:
        """
        Start a new epoch: what a boot does (counters from 0, tick 0, no counter accepted).

        :param epoch: the new epoch, or None to take one from the epoch function or draw one
            (never 0).
        """
        if epoch is None:
            if self._epoch_fn is not None:
                epoch = self._epoch_fn(self._sub)
            else:
                epoch = self._rng.randrange(1, COUNTER_MAX + 1)
        self._sub += 1
        self.epoch = _require_u('epoch', epoch, 1, COUNTER_MAX)
        epochs = self.counts['epochs'] + 1
        for name in ROBOT_COUNTERS:
            if name != 'bytes_in':
                self.counts[name] = 0
        self.counts['epochs'] = epochs
        self.tick = 0                   # tick of the next frame
        self._last: Optional[int] = None
        self._last_tick = 0
        self._since_accept = 0          # authenticated frames received since the last accept
        self._bad_at_accept = 0         # crc_errors + malformed at the last accept
        self.echo_counter = 0           # highest authentic HELLO / SYNC counter seen
        self._failures: Deque[int] = collections.deque()
        self.failsafe = False
        self._fresh_run = 0
        self._stuck = 0
        self._bodies: List[bytes] = []

    @property
    def last_counter(self) -> Optional[int]:
        """Return the highest command counter accepted in this epoch (None before one)."""
        return self._last

    # -- transmit ------------------------------------------------------------------------
    def next_frame(self, x: float, y: float, theta: float, v: float, omega: float) -> bytes:
        """
        Return the robot's frame for this period: telemetry, or the SEAL when due.

        :raises ProtocolError: on non-finite values (the tick is not used up).
        """
        tick = self.tick
        if tick % BLOCK_FRAMES == 0:
            page = seal_page(tick)
            payload = (announce_payload(self.epoch, tick, self.echo_counter) if page == 0
                       else status_payload(page, self.counts))
            frame = seal_frame(tick, payload, self._bodies, key=self._key, epoch=self.epoch,
                               echo_counter=self.echo_counter, failsafe=self.failsafe,
                               robot_id=self.robot_id)
            self._bodies = []
        else:
            body = telemetry_body(tick & 0xFF, x, y, theta, v, omega)
            if self._keys is not None:
                body = telemetry_cipher(body, self._keys, self.epoch, tick)
            self._bodies.append(body)
            frame = _frame(body)
        self._macs_left = self.settings.mac_budget     # a new tick: a new MAC budget
        self.tick += 1
        if self.tick >= TICK_LIMIT:
            self.new_epoch()
        return frame

    def count(self, name: str, increment: int = 1) -> None:
        """Add to one of the robot's counters (e.g. ``watchdog_stops``, kept by the robot)."""
        self.counts[name] += increment

    # -- receive -------------------------------------------------------------------------
    def feed(self, data: bytes) -> List[Command]:
        """Consume received bytes; return the commands to act on, in order."""
        out = []
        # Each frame is judged before the next is parsed (section 7.3 counts the bad
        # candidates received before a command, whatever the chunking: the C library's way).
        for frame in self._reader.frames(data):
            if not isinstance(frame, CommandWire):
                self.counts['malformed'] += 1       # a robot frame on the command input
                continue
            command = self._command(frame)
            if command is not None:
                out.append(command)
        return out

    def _command(self, frame: CommandWire) -> Optional[Command]:
        if (frame.kind == CommandKind.PLAIN) != (self._key is None):
            self.counts['auth_mismatch'] += 1
            return None
        if frame.kind == CommandKind.PLAIN:
            return self._plain_command(frame)
        if frame.kind == CommandKind.HELLO:
            if not self._spend_mac():
                return None
            if self._mac_ok(0, frame.counter, 0, frame):
                self.counts['hello'] += 1
                self.echo_counter = max(self.echo_counter, frame.counter)
            return None
        now = self.tick - 1                  # the robot's newest frame
        echo_tick = now - ((now - frame.echo) & _NIBBLE)
        # Candidates that failed the CRC or the layout may have been frames with counters too.
        received = self._since_accept + self.counts['crc_errors'] + self.counts['malformed'] \
            - self._bad_at_accept
        placeable = self._last is not None and \
            now - self._last_tick + received <= self.settings.placement_ticks
        if now < 0 or echo_tick < 0 or now - echo_tick > self.settings.freshness_ticks:
            self._since_accept += 1
            self.counts['stale'] += 1        # no MAC is computed for a stale frame
            return None
        if frame.kind == CommandKind.SYNC:
            counter = frame.counter
        elif not placeable:
            self._since_accept += 1
            self.counts['unsynced'] += 1     # waiting for a SYNC frame; no MAC computed
            return None
        else:
            counter = self._last + ((frame.nibble - self._last) & _NIBBLE)
        if counter > COUNTER_MAX:
            self._since_accept += 1          # beyond the counter's range: cannot be placed
            return None
        if not self._spend_mac():
            return None                      # dropped: no state changes, not "received"
        self._since_accept += 1
        if not self._mac_ok(self.epoch, counter, echo_tick, frame):
            return None
        sync = frame.kind == CommandKind.SYNC
        if sync:
            self.echo_counter = max(self.echo_counter, counter)
        if self._last is not None and counter <= self._last:
            self.counts['replays'] += 1
            return self._stuck_sync() if sync else None
        if sync and self._last is not None and counter - self._last > self.settings.sync_window:
            self.counts['window_rejects'] += 1
            return self._stuck_sync()
        if sync:
            self._stuck = 0
        if self._last is not None and counter - self._last > 1:
            self._gap(counter - self._last - 1)
        self._last, self._last_tick, self._since_accept = counter, now, 0
        self._bad_at_accept = self.counts['crc_errors'] + self.counts['malformed']
        self.counts['accepted'] += 1
        if self.failsafe:
            self._fresh_run += 1
            if self._fresh_run < self.settings.failsafe_resume:
                self.counts['failsafe_held'] += 1
                return None
            self.failsafe = False
        v_code, w_code = (0, 0) if frame.stop else _VALUES.unpack(
            _xor(frame.values, self._keys.command_stream(counter)))
        return Command(counter=counter, v=v_code / CMD_V_SCALE,
                       omega=w_code / CMD_OMEGA_SCALE, stop=frame.stop,
                       echo_tick=echo_tick, age_ticks=now - echo_tick)

    def _spend_mac(self) -> bool:
        """Take one MAC computation from this tick's budget; count a drop when it is spent."""
        if self._macs_left <= 0:
            self.counts['dropped'] += 1
            return False
        self._macs_left -= 1
        return True

    def _plain_command(self, frame: CommandWire) -> Optional[Command]:
        verdict = self._plain.check(frame.nibble)
        if verdict in (SeqTracker.DUPLICATE, SeqTracker.OLD):
            self.counts['replays'] += 1
            return None
        if self._plain.delta > 1:
            self._gap(self._plain.delta - 1)
        self.counts['accepted'] += 1
        return Command(counter=self._plain.extended, v=frame.v_code / CMD_V_SCALE,
                       omega=frame.omega_code / CMD_OMEGA_SCALE, stop=frame.stop,
                       echo_tick=-1, age_ticks=0)

    def _gap(self, skipped: int) -> None:
        self.counts['sequence_gaps'] += 1
        self.counts['frames_lost'] += skipped
        self.counts['largest_gap'] = max(self.counts['largest_gap'], skipped)

    def _mac_ok(self, epoch: int, counter: int, echo_tick: int, frame: CommandWire) -> bool:
        """Check a command MAC (constant time); count a failure towards the fail-safe."""
        expected = mac4(self._key, command_mac_input(self.robot_id, epoch, counter, echo_tick,
                                                     frame.body))
        if hmac.compare_digest(expected, frame.mac):
            return True
        self._mac_failure()
        return False

    def _mac_failure(self) -> None:
        self.counts['mac_errors'] += 1
        now = self.tick - 1
        self._failures.append(now)
        while self._failures and now - self._failures[0] >= self.settings.failsafe_window_ticks:
            self._failures.popleft()
        self._fresh_run = 0
        if not self.failsafe and len(self._failures) >= self.settings.failsafe_limit:
            self.failsafe = True
            self.counts['failsafe_trips'] += 1

    def _stuck_sync(self) -> None:
        """Count an authentic fresh SYNC that was rejected; renew the epoch at the limit."""
        self._stuck += 1
        if self._stuck >= self.settings.stuck_limit:
            self.new_epoch()
        return None


# --------------------------------------------------------------------------------------------
# The laptop's end
# --------------------------------------------------------------------------------------------

#: How far ahead of its own counter the laptop looks for an authentic ANNOUNCE echo (blocks of
#: 256 counters: 64 x 256 = 16384, 5.5 min of commands): a counter file rolled back by up to
#: that much is recovered from the robot's announced high-water mark.
ROLLBACK_SEARCH = 64
#: Counters skipped beyond such an echo: the counters the earlier process may have used after
#: the robot's last authentic HELLO / SYNC (one reservation of the counter file, 60 s).
ROLLBACK_MARGIN = 3000

#: The laptop end's counters (BridgeLink.counts).
BRIDGE_COUNTERS = (
    'bytes_in', 'crc_errors', 'malformed', 'overruns', 'telemetry_frames', 'seal_frames',
    'replays', 'sequence_gaps', 'frames_lost', 'resyncs', 'commands_on_input',
    'blocks_verified', 'blocks_unverified', 'spoof_detected', 'seq_conflicts', 'bad_seals',
    'pose_implausible', 'poses_withheld', 'epochs_adopted', 'epoch_changes',
    'announces_stale', 'hello_sent', 'commands_sent', 'echo_too_old', 'echo_bounded',
    'poses_ahead', 'counter_recoveries')


@dataclasses.dataclass(frozen=True)
class PoseLimits:
    """
    The plausibility check of poses: the largest motion between two frames.

    :param v_max: a position may move by at most v_max x (ticks between the frames) x period,
        plus 2 mm of quantisation [m/s].
    :param omega_max: the heading likewise [rad/s] (plus 2 mrad).
    :param period: robot tick period [s].
    """

    v_max: float = 1.27
    omega_max: float = 3.175
    period: float = 1.0 / RATE_HZ

    def __post_init__(self):
        """Validate the limits."""
        for name in ('v_max', 'omega_max', 'period'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0.0):
                fail(self, name, value, 'a finite number > 0')

    def plausible(self, previous: TelemetryFrame, ticks: int, pose: TelemetryFrame) -> bool:
        """Return whether ``pose``, ``ticks`` after ``previous``, is physically reachable."""
        span = max(ticks, 1) * self.period
        jump = math.hypot(pose.x - previous.x, pose.y - previous.y)
        turn = abs(math.remainder(pose.theta - previous.theta, 2.0 * math.pi))
        return jump <= self.v_max * span + 0.002 and turn <= self.omega_max * span + 0.002


@dataclasses.dataclass(frozen=True)
class StatusPage:
    """
    A verified STATUS page of the robot (its counters in this epoch, as sent: wrapped).

    :param epoch: the epoch the counts belong to.
    :param page: 1, 2 or 3.
    :param values: counter name -> value modulo 2**width.
    :param failsafe: the robot's fail-safe was latched when it sent it.
    """

    epoch: int
    page: int
    values: Dict[str, int]
    failsafe: bool


RobotEvent = Union[TelemetryFrame, StatusPage]


class BridgeLink:
    """
    The laptop's end of the link: produce commands, verify the robot's stream.

    Call :meth:`command` once per send period (it returns the frame to write, or None when
    nothing is to be sent this cycle) and :meth:`feed` with received bytes (it returns the
    poses to publish and the verified STATUS pages).  Without an epoch (at start, after a
    robot reboot) it sends HELLO frames until an authenticated, fresh ANNOUNCE arrives.

    :param key: link key, or None together with authenticate=False.
    :param authenticate: False must be explicit.
    :param settings: link settings (the robot's).
    :param counter_start: every counter <= this may have been used with the key.
    :param before_use: called with a counter before it is used (persist a reservation; an
        exception stops the frame and propagates, the counter stays unused).
    :param limits: the pose plausibility limits.
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), counter_start: int = 0,
                 before_use: Optional[Callable[[int], None]] = None,
                 limits: PoseLimits = PoseLimits(), robot_id: int = 0):
        self._key = _check_key(key, authenticate, 'BridgeLink')
        self._keys = LinkKeys(self._key) if self._key is not None else None
        self.robot_id = _require_robot_id(robot_id)
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('BridgeLink: settings must be a LinkSettings')
        self.settings = settings
        self.counter = _require_u('counter_start', counter_start, 0, COUNTER_MAX - 1)
        self._before_use = before_use
        self.limits = limits
        self.counts: Dict[str, int] = dict.fromkeys(BRIDGE_COUNTERS, 0)
        self._reader = FrameReader(settings.buffer_cap, self.counts)
        self.epoch: Optional[int] = None
        self._cycle = 0                 # cycles since the epoch was set or lost
        self._tracker = SeqTracker(settings.seq_window, settings.resync_frames)
        self._offset: Optional[int] = None    # full tick = extended + offset (once known)
        self._bodies: Dict[int, bytes] = {}   # extended index -> telemetry body
        self._latest: Optional[int] = None    # extended index of the newest robot frame
        self._latest_at: Optional[float] = None  # caller's clock when it arrived [s]
        self.trusted = True             # False from a detected spoof to the next verified block
        # Plausibility base: (extended index or None after a resync, pose, laptop cycle).
        self._reference: Optional[Tuple[Optional[int], TelemetryFrame, int]] = None
        self.robot_failsafe = False
        # The invariant (docs/protocol.md 8.0): what the laptop echoes is bounded by the last
        # *verified* tick plus the periods its own clock counted since.
        self._cycles = 0                        # command() calls, the laptop's own clock
        self._now: Optional[float] = None       # newest caller's clock [s]
        self._verified_tick: Optional[int] = None
        self._verified_cycle = 0
        self._verified_at: Optional[float] = None
        #: Laptop clock [s] of the last verified STATUS page, per page (1..4).
        self.page_verified_at: Dict[int, float] = {}

    # -- state ---------------------------------------------------------------------------
    @property
    def authenticated(self) -> bool:
        """Return whether the link runs with a key."""
        return self._key is not None

    def _tick_bound(self) -> Optional[int]:
        """Return the highest robot tick the laptop's clock allows since the last verification."""
        if self._verified_tick is None:
            return None
        elapsed = self._cycles - self._verified_cycle
        if self._now is not None and self._verified_at is not None:
            elapsed = max(elapsed, int((self._now - self._verified_at) / self.limits.period))
        return self._verified_tick + elapsed + 1

    @property
    def latest_tick(self) -> Optional[int]:
        """
        Return the full tick of the newest robot frame (None until the tick is known).

        Authenticated link: at most the last verified tick plus the periods counted by the
        laptop (its :meth:`command` calls, or the ``now`` clock) since, plus one, so that
        CRC-only frames cannot move the echo ahead (pre-play).
        """
        if self._offset is None or self._latest is None:
            return None
        tick = self._latest + self._offset
        if self._key is None:
            return tick
        bound = self._tick_bound()
        if bound is None:
            return None
        return min(tick, bound)

    def lose_epoch(self) -> None:
        """Forget the epoch (a new connection, or a robot that announced another one)."""
        self.epoch = None
        self._cycle = 0

    def resync(self) -> None:
        """Make the next command a SYNC frame (after a stall of the sender, for instance)."""
        if self.epoch is not None:
            self._cycle = 0

    def reconnect(self) -> None:
        """
        Start over on a new connection: no epoch, no tick, an empty receive buffer.

        The counter and the counts carry on (the counter never goes back for a key).
        """
        self.lose_epoch()
        self._reader = FrameReader(self.settings.buffer_cap, self.counts)
        self._tracker = SeqTracker(self.settings.seq_window, self.settings.resync_frames)
        self._offset = None
        self._bodies.clear()
        self._latest = None
        self._latest_at = None
        self._reference = None
        self.trusted = True
        self.robot_failsafe = False
        self._verified_tick = None
        self._verified_at = None

    # -- commands ------------------------------------------------------------------------
    def command(self, v: float, omega: float, stop: bool = False,
                now: Optional[float] = None) -> Optional[bytes]:
        """
        Return the frame to send this cycle (None: nothing to send).

        Without an epoch: a HELLO every ``hello_every`` cycles.  With one: a NORMAL frame,
        or a SYNC frame first and every ``sync_every`` frames, echoing the newest robot tick.

        With ``now`` (the clock :meth:`feed` was given), nothing is sent while the newest robot
        frame is more than ``freshness_ticks`` periods old (counted as ``echo_too_old``): the
        robot would reject such a command as stale, and once the echo is 16 or more ticks old
        its 4 bits alias to a recent tick, which the robot verifies with the wrong tick and
        counts as a MAC failure (a stall of this process would push the robot towards its
        fail-safe).  The robot's watchdog stops it meanwhile.

        :raises ProtocolError: on non-finite values (no counter is used).
        :raises OverflowError: when the 32-bit counter is exhausted (rotate the key).
        :raises OSError: from ``before_use`` (the counter could not be persisted).
        """
        _command_codes(v, omega, stop)       # validate before using up anything
        if now is not None:
            self._now = now
        self._cycles += 1
        cycle = self._cycle
        self._cycle += 1
        if self._key is None:
            return self._send(CommandKind.PLAIN, v, omega, stop)
        if self.epoch is None or self.latest_tick is None:
            if cycle % self.settings.hello_every:
                return None
            self.counts['hello_sent'] += 1
            return self._send(CommandKind.HELLO, 0.0, 0.0, True)
        if now is not None and self._latest_at is not None and \
                now - self._latest_at > self.settings.freshness_ticks * self.limits.period:
            self.counts['echo_too_old'] += 1
            self._cycle = 0          # the next frame is a SYNC: the robot may need one to place
            return None
        if self._latest + self._offset > self.latest_tick:
            self.counts['echo_bounded'] += 1  # newer frames than the clock allows: not echoed
        kind = CommandKind.SYNC if cycle % self.settings.sync_every == 0 else CommandKind.NORMAL
        return self._send(kind, v, omega, stop)

    def _send(self, kind: CommandKind, v: float, omega: float, stop: bool) -> bytes:
        if self.counter >= COUNTER_MAX:
            raise OverflowError('BridgeLink: 32-bit counter exhausted; rotate the key')
        counter = self.counter + 1
        if self._before_use is not None:
            self._before_use(counter)
        frame = command_frame(kind, v, omega, counter=counter, key=self._keys,
                              epoch=self.epoch or 0, echo_tick=self.latest_tick or 0,
                              stop=stop, robot_id=self.robot_id)
        self.counter = counter
        self.counts['commands_sent'] += 1
        return frame

    # -- the robot's stream --------------------------------------------------------------
    def feed(self, data: bytes, now: Optional[float] = None) -> List[RobotEvent]:
        """
        Consume received bytes; return poses to publish and verified STATUS pages.

        :param now: the caller's clock [s] (monotonic), for the echo age in :meth:`command`.
        """
        out: List[RobotEvent] = []
        if now is not None:
            self._now = now
        latest = self._latest
        for frame in self._reader.feed(data):
            if isinstance(frame, CommandWire):
                self.counts['commands_on_input'] += 1    # e.g. an echoing loop://
                continue
            event = self._robot_frame(frame)
            if event is not None:
                out.append(event)
        if now is not None and self._latest != latest:
            self._latest_at = now
        return out

    def _robot_frame(self, frame) -> Optional[RobotEvent]:
        verdict = self._tracker.check(frame.seq)
        if verdict == SeqTracker.DUPLICATE:
            previous = self._bodies.get(self._tracker.extended)
            if isinstance(frame, TelemetryFrame) and previous is not None \
                    and previous != frame.body:
                # Two different frames with one tick: someone else transmits.
                self.counts['seq_conflicts'] += 1
                self._spoof()
            else:
                self.counts['replays'] += 1
            return None
        if verdict == SeqTracker.OLD:
            self.counts['replays'] += 1
            return None
        if verdict == SeqTracker.RESYNC:
            self.counts['resyncs'] += 1
            self._offset = None              # the tick must be learned again (fresh ANNOUNCE)
            self._bodies.clear()
            if self._reference is not None:
                # Kept (a resync must not open the door to a teleport), but its index is
                # meaningless now: the distance is bounded by the laptop's clock instead.
                self._reference = (None,) + self._reference[1:]
        elif self._tracker.delta > 1:
            self.counts['sequence_gaps'] += 1
            self.counts['frames_lost'] += self._tracker.delta - 1
        index = self._tracker.extended
        self._latest = index
        for old in [k for k in self._bodies if k < index - 2 * BLOCK_FRAMES]:
            del self._bodies[old]
        if isinstance(frame, TelemetryFrame):
            self._bodies[index] = frame.body
            return self._telemetry(frame, index)
        self.counts['seal_frames'] += 1
        return self._seal(frame, index)

    def _decrypted(self, body: bytes, index: int) -> Optional[TelemetryFrame]:
        """Return the pose of a stored body (decrypted with its full tick), None if unknown."""
        if self._keys is None:
            frame = parse_payload(body)
        elif self._offset is None or self.epoch is None:
            return None                      # without the tick the pose cannot be read
        else:
            frame = parse_payload(telemetry_cipher(body, self._keys, self.epoch,
                                                   index + self._offset))
        if not isinstance(frame, TelemetryFrame):
            return None
        return dataclasses.replace(frame, body=body)

    def _telemetry(self, wire: TelemetryFrame, index: int) -> Optional[TelemetryFrame]:
        self.counts['telemetry_frames'] += 1
        if not self.trusted:
            self.counts['poses_withheld'] += 1
            return None
        frame = self._decrypted(wire.body, index)
        if frame is None:
            self.counts['poses_withheld'] += 1
            return None
        bound = self._tick_bound()
        if self._key is not None and (bound is None or index + self._offset > bound):
            self.counts['poses_ahead'] += 1     # a tick the laptop's clock does not allow yet
            return None
        if self._reference is not None and not frame.saturated:
            ref_index, ref_frame, ref_cycle = self._reference
            # After a resync the index distance is unknown: the laptop's clock bounds it.
            ticks = index - ref_index if ref_index is not None else \
                self._cycles - ref_cycle + 1
            if not self.limits.plausible(ref_frame, ticks, frame):
                self.counts['pose_implausible'] += 1
                return None
        if not frame.saturated:
            self._reference = (index, frame, self._cycles)
        tick = index + self._offset if self._offset is not None else 0
        return dataclasses.replace(frame, tick=tick)

    def _spoof(self) -> None:
        self.counts['spoof_detected'] += 1
        self.trusted = False

    def _seal(self, seal: SealWire, index: int) -> Optional[StatusPage]:
        self.robot_failsafe = seal.failsafe
        bodies = [self._bodies.get(k) for k in range(index - BLOCK_FRAMES + 1, index)]
        complete = all(body is not None for body in bodies)
        if seal.page == 0:
            return self._announce(seal, index, bodies if complete else None)
        if self.epoch is None or self._offset is None or not complete:
            self.counts['blocks_unverified'] += 1
            return None
        tick = index + self._offset
        if self._key is not None and not self._seal_ok(seal, self.epoch, tick, bodies, None):
            self.counts['bad_seals'] += 1
            self._spoof()
            return None
        self._verified(index)
        page = STATUS_PAGES[seal.page - 1]
        values = _PAGE_STRUCT.unpack(seal.payload)
        return StatusPage(epoch=self.epoch, page=seal.page, failsafe=seal.failsafe,
                          values={name: ~value & ((1 << width) - 1)
                                  for (name, width), value in zip(page, values)})

    def _seal_ok(self, seal: SealWire, epoch: int, tick: int, bodies: List[bytes],
                 echo_counter: Optional[int]) -> bool:
        message = seal_mac_input(self.robot_id, epoch, tick, bodies, seal.body, echo_counter)
        return hmac.compare_digest(mac4(self._key, message), seal.mac)

    def _announce(self, seal: SealWire, index: int,
                  bodies: Optional[List[bytes]]) -> None:
        epoch, tick_hi, echo = _ANNOUNCE.unpack(seal.payload)
        tick = tick_hi << 8 | seal.seq
        if tick == 0:
            bodies = []
        if bodies is None or epoch == 0 or tick % BLOCK_FRAMES:
            self.counts['blocks_unverified'] += 1
            return None
        fresh = False
        if self._key is None:
            fresh = True
        else:
            # The echo is the robot's highest authentic HELLO / SYNC counter; its full value
            # is in the MAC.  Candidates: the most recent of our counters with that low byte,
            # then up to 7 x 256 older ones (an old echo after a long outage is authentic
            # but not fresh: no adoption, and no false alarm).
            newest = self.counter - ((self.counter - echo) & 0xFF)
            match = next((c for c in (newest - 256 * j for j in range(8))
                          if c >= 0 and self._seal_ok(seal, epoch, tick, bodies, c)), None)
            if match is None:
                # An authentic echo *ahead* of our counter: the robot saw counters of ours
                # that this process does not know, so the counter file was rolled back.
                match = next((c for c in (newest + 256 * j
                                          for j in range(1, ROLLBACK_SEARCH + 1))
                              if c <= COUNTER_MAX and
                              self._seal_ok(seal, epoch, tick, bodies, c)), None)
                if match is not None:
                    self._recover_counter(match)
                    return None
            if match is None:
                self.counts['bad_seals'] += 1
                self._spoof()
                return None
            fresh = match >= 1 and self.counter - match < self.settings.echo_window
        if epoch == self.epoch and self._offset is None and not (
                fresh and (self._verified_tick is None or tick > self._verified_tick)):
            # After a resync only a fresh ANNOUNCE, newer than the last verified tick, sets
            # the tick again: a recorded block of this boot replayed after a forced resync
            # echoes an old counter (same-boot replay).
            self.counts['announces_stale'] += 1
            return None
        if epoch == self.epoch:
            if self._offset is not None and self._offset != tick - index:
                # An authentic ANNOUNCE of this epoch at another tick: a recorded block
                # played back ahead of the genuine frames.
                self.counts['bad_seals'] += 1
                self._spoof()
                return None
            self._offset = tick - index
        elif fresh:
            self.epoch = epoch
            self._offset = tick - index
            self._cycle = 0                   # the next command is a SYNC frame
            self.counts['epochs_adopted'] += 1
        else:
            self.counts['announces_stale'] += 1
            if self.epoch is not None:
                # The robot runs another epoch (a reboot), or this is a recorded ANNOUNCE:
                # ask with HELLO frames; only a fresh ANNOUNCE sets the epoch again.
                self.counts['epoch_changes'] += 1
                self.lose_epoch()
            return None
        self._verified(index)
        return None

    def _recover_counter(self, seen: int) -> None:
        """
        Move the counter past ``seen``, an authentic echo ahead of it (a rolled-back file).

        The counter goes to ``seen + ROLLBACK_MARGIN`` (persisted through ``before_use``
        first) and the epoch is dropped: HELLO frames with the new counter make the robot's
        next ANNOUNCE fresh again, within a few hundred ms instead of (seen - counter) / 25 s.
        """
        target = min(seen + ROLLBACK_MARGIN, COUNTER_MAX - 1)
        if self._before_use is not None:
            self._before_use(target)
        self.counter = target
        self.counts['counter_recoveries'] += 1
        self.lose_epoch()

    def _verified(self, index: int) -> None:
        self.counts['blocks_verified'] += 1
        self.trusted = True
        self._verified_tick = index + self._offset
        self._verified_cycle = self._cycles
        self._verified_at = self._now
        last = self._bodies.get(index - 1)
        if last is not None:
            frame = self._decrypted(last, index - 1)
            if frame is not None and not frame.saturated:
                self._reference = (index - 1, frame, self._cycles)   # verified: the new base


# --------------------------------------------------------------------------------------------
# The robot's counters on the laptop
# --------------------------------------------------------------------------------------------

class RobotCounters:
    """
    Totals of the robot's counters, extended from the wrapped values of its STATUS pages.

    Counters count from 0 in each robot epoch.  Per field, the increment since the previous
    verified page of the same epoch is ``(new - old) mod 2**width``, exact while fewer than
    2**(width - 1) increments pass between two (one page every 1.2 s: 32768 for u16 fields
    is far above what the radio can deliver; the u8 fields, gaps, watchdog stops and
    fail-safe trips, are bounded by the 50 Hz commands).  The first page of a new epoch
    counts its values as they are.
    """

    def __init__(self):
        """Start with no page seen."""
        self._epoch: Optional[int] = None
        self._last: Dict[str, int] = {}
        self._totals = {name: 0 for name, _ in STATUS_FIELDS}
        self.pages = 0
        self.epochs = 0

    @property
    def totals(self) -> Optional[Dict[str, int]]:
        """Return the totals over all epochs seen, or None before the first page."""
        return None if self._epoch is None else dict(self._totals)

    def update(self, page: StatusPage) -> Dict[str, int]:
        """Take one verified page; return the increments of its counters."""
        if page.epoch != self._epoch:
            self._epoch = page.epoch
            self._last = {}
            self.epochs += 1
        increments = {}
        widths = dict(STATUS_FIELDS)
        for name, value in page.values.items():
            old = self._last.get(name)
            increments[name] = value if old is None else (value - old) & (
                (1 << widths[name]) - 1)
            self._totals[name] += increments[name]
            self._last[name] = value
        self.pages += 1
        return increments


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

_HEX_DIGITS = frozenset('0123456789abcdefABCDEF')
# A hex key of 64 bytes plus generous whitespace; anything larger is not a key file.
_KEY_FILE_MAX = 4 * KEY_MAX_LEN


def parse_key(text: str, where: str) -> bytes:
    """
    Decode the one key format: 32..128 hex digits, surrounding whitespace ignored.

    :param text: the text of the file or of the environment variable.
    :param where: names the source in errors (never the content).
    :raises ProtocolError: on anything else.
    """
    stripped = text.strip()
    count = len(stripped)
    if not stripped or any(c not in _HEX_DIGITS for c in stripped) or count % 2:
        raise ProtocolError(
            '{}: the key must be {}..{} hexadecimal digits (an even number; no 0x prefix, '
            'no other characters), found {} characters that are not'.format(
                where, 2 * KEY_MIN_LEN, 2 * KEY_MAX_LEN, count))
    key = bytes.fromhex(stripped)
    if not KEY_MIN_LEN <= len(key) <= KEY_MAX_LEN:
        raise ProtocolError('{}: key is {} bytes long, must be {}..{} bytes ({}..{} hex '
                            'digits)'.format(where, len(key), KEY_MIN_LEN, KEY_MAX_LEN,
                                             2 * KEY_MIN_LEN, 2 * KEY_MAX_LEN))
    return key


def load_key(path: Optional[str], env: Optional[str]) -> bytes:
    """
    Load the link key from a file or an environment variable (exactly one of them).

    Both hold the same format (:func:`parse_key`: hex digits).  A key file must be a regular
    file readable by its owner only (no group or other permission bits: ``chmod 600``).
    Error messages name the source and the length, never the key.

    :raises ProtocolError: (a ValueError) on no/both sources, an unreadable or too open
        file, a missing variable, or a key in another format.
    """
    if (path is None) == (env is None):
        raise ProtocolError('load_key: give exactly one of path or env (got {})'.format(
            'both' if path is not None else 'neither'))
    if env is not None:
        where = 'environment variable {!r}'.format(env)
        value = os.environ.get(env)
        if value is None:
            raise ProtocolError('{} is not set'.format(where))
        return parse_key(value, where)
    where = 'key file {!r}'.format(path)
    try:
        with open(path, 'rb') as handle:
            mode = os.fstat(handle.fileno()).st_mode
            content = handle.read(_KEY_FILE_MAX + 1)
    except OSError as err:
        raise ProtocolError('{}: cannot read ({})'.format(
            where, err.strerror or type(err).__name__)) from None
    if not stat.S_ISREG(mode):
        raise ProtocolError('{}: not a regular file'.format(where))
    if mode & 0o077:
        raise ProtocolError('{}: mode {:04o} lets group or others access the key; '
                            'chmod 600 it'.format(where, stat.S_IMODE(mode)))
    if len(content) > _KEY_FILE_MAX:
        raise ProtocolError('{}: file is larger than {} bytes, not a key file'.format(
            where, _KEY_FILE_MAX))
    try:
        text = content.decode('ascii')
    except UnicodeDecodeError:
        raise ProtocolError('{}: the key must be hexadecimal text (found non-ASCII '
                            'bytes)'.format(where)) from None
    return parse_key(text, where)


# --------------------------------------------------------------------------------------------
# Link load, as the laptop measures it
# --------------------------------------------------------------------------------------------

class LoadMeter:
    """
    Byte rates each way over a sliding window, and whether the link is above its budget.

    The bridge calls :meth:`poll` at every read of the port and :meth:`sample` at every
    report with its byte counters.  The rates are bytes over the window (up to ``window``
    seconds, the samples' own span).  The budget judgement allows two things that are not
    load: one frame more than the window's duration carries (the frame at its start edge),
    and the bytes that arrived during a stall of the process just before the window start
    (they are read late, so counted in the window; at most a stall's worth at the baud
    rate).

    :param budget: bytes per second of the link (baud / 10).
    :param largest_frame: the largest frame on the wire either way [bytes].
    :param window: longest window [s].
    """

    def __init__(self, budget: float, largest_frame: int, window: float = 10.0):
        self.budget = budget
        self.largest_frame = largest_frame
        self.window = window
        self.rates = (0.0, 0.0)
        self.over_budget = False
        self._samples: List[tuple] = []     # (time, bytes_out, bytes_in, longest poll gap)
        self._last_poll: Optional[float] = None
        self._gap = 0.0

    def reset(self, now: float) -> None:
        """Forget the history (a new connection starts at ``now``)."""
        self._samples = []
        self._last_poll = now
        self._gap = 0.0
        self.rates = (0.0, 0.0)
        self.over_budget = False

    def poll(self, now: float) -> None:
        """Note a read of the port at ``now`` (the gap since the last one may be a stall)."""
        if self._last_poll is not None:
            self._gap = max(self._gap, now - self._last_poll)
        self._last_poll = now

    def sample(self, now: float, bytes_out: int, bytes_in: int) -> None:
        """Add the byte counters at ``now``; update :attr:`rates` and :attr:`over_budget`."""
        self._samples.append((now, bytes_out, bytes_in, self._gap))
        self._gap = 0.0
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window:
            del self._samples[0]
        start, out0, in0, _ = self._samples[0]
        span = now - start
        if span <= 0.5:
            return
        out_bytes, in_bytes = bytes_out - out0, bytes_in - in0
        self.rates = (out_bytes / span, in_bytes / span)
        stall = max(entry[3] for entry in self._samples[1:])
        allowance = self.largest_frame + self.budget * stall
        self.over_budget = max(out_bytes, in_bytes) - allowance > BUDGET_LIMIT * self.budget * span
