"""
Wire constants of the link (docs/protocol.md sections 1, 4, 5).

Header bits, frame types and layouts, fixed-point scales, the STATUS pages, limits; the
error type and the checks every encoder shares (finite values, integer ranges, fixed
point with C's ``lround``).
"""

import enum
import math
import numbers
import struct
from typing import Tuple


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
VERSION_SHIFT = 6
TYPE_SHIFT = 4
# Commands
FLAG_AUTH = 0x08
FLAG_STOP = 0x04
FLAG_SYNC = 0x02
FLAG_HELLO = 0x01
# Telemetry
FLAG_SATURATED = 0x04
RESERVED_TLM = 0x0B
# Seal: bit 3 FAILSAFE, bits 2-0 page (0..4; 5..7 malformed)
FLAG_FAILSAFE = 0x08
PAGE_MASK = 0x07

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
NIBBLE = 0x0F
#: Normal authenticated commands are placed within 15 counters of the last accepted one.
COUNTER_WINDOW = 15
#: Domain-separation bytes at the start of every MAC input.
DOMAIN_COMMAND = b'C'
DOMAIN_ROBOT = b'R'
DOMAIN_EPOCH = b'E'
DOMAIN_ROBOT_KEY = b'I'
DOMAIN_CIPHER = b'K'
#: Robot ids are u16: 0 for a lone robot, 1..N for a fleet of N (never on the wire).
ROBOT_ID_MAX = 0xFFFF

# Fixed-point scales (code = lround(value * scale), then saturated symmetrically).
CMD_V_SCALE = 1000.0      # mm/s per m/s
CMD_OMEGA_SCALE = 1000.0  # mrad/s per rad/s
TLM_POS_SCALE = 1000.0    # mm per m
TLM_THETA_SCALE = 1000.0  # mrad per rad
#: The telemetry pose's quantum: x and y in m, theta in rad (the two scales are equal; the
#: estimator's state_resolution on the radio path, core.quantised).
TLM_RESOLUTION = 1.0 / TLM_POS_SCALE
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
CMD_BODY = struct.Struct('<BBhh')         # header, ce (counter4 << 4 | echo4), v, omega
CMD_SYNC_BODY = struct.Struct('<BIBhh')   # header, counter, ce, v, omega
CMD_BODY_HEAD = struct.Struct('<BB')      # header, ce (the values follow)
CMD_SYNC_HEAD = struct.Struct('<BIB')     # header, counter, ce
VALUES = struct.Struct('<hh')             # v, omega: encrypted on an authenticated link
TLM_BODY = struct.Struct('<BBhhhbb')      # header, seq, x, y, theta, v, omega
SEAL_BODY = struct.Struct('<BB7s')        # header, seq, page payload
ANNOUNCE_STRUCT = struct.Struct('<IHB')          # epoch, tick bits 8..23, echo (low byte)
CRC_STRUCT = struct.Struct('<H')
U32 = struct.Struct('<I')
U16 = struct.Struct('<H')

#: Counters of the four STATUS pages of SEAL frames (pages 1-4), in wire order, with their
#: widths in bits.  Each is sent bit-inverted modulo 2**width (docs/protocol.md 5.6).
STATUS_PAGES = (
    (('accepted', 16), ('crc_errors', 16), ('mac_errors', 16), ('sequence_gaps', 8)),
    (('replays', 16), ('stale', 16), ('auth_mismatch', 16), ('watchdog_stops', 8)),
    (('unsynced', 16), ('window_rejects', 16), ('malformed', 16), ('failsafe_trips', 8)),
    (('dropped', 16), ('overruns', 16), ('failsafe_held', 16), ('hello', 8)),
)
STATUS_FIELDS = tuple(field for page in STATUS_PAGES for field in page)
PAGE_STRUCT = struct.Struct('<HHHB')

#: Largest raw frame (SYNC command: 10 body + 4 MAC + 2 CRC) and its COBS form.
MAX_FRAME_LEN = CMD_SYNC_BODY.size + MAC_LEN + CRC_LEN
MAX_ENCODED_LEN = MAX_FRAME_LEN + 1

KEY_MIN_LEN = 16
KEY_MAX_LEN = 64


class ProtocolError(ValueError):
    """An encoder or key argument is invalid (never raised by the decoders)."""


#: The default SYNC period (LinkSettings.sync_every; the budget's default too).
SYNC_EVERY = 16


# --------------------------------------------------------------------------------------------
# Checks and fixed point
# --------------------------------------------------------------------------------------------

def require_robot_id(robot_id) -> int:
    """Return robot_id if it is an int in [0, ROBOT_ID_MAX]; raise ProtocolError otherwise."""
    return require_u('robot_id', robot_id, 0, ROBOT_ID_MAX)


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


def to_fixed(value: float, scale: float, limit: int) -> Tuple[int, bool]:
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


def require_finite(name: str, value) -> float:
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


def require_u(name: str, value, low: int, high: int) -> int:
    """Return value if it is an int in [low, high]; raise ProtocolError otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ProtocolError('{} = {!r} is invalid: must be an int in [{}, {}]'.format(
            name, value, low, high))
    return value


def header_byte(frame_type: FrameType, flags: int) -> int:
    """Compose a header byte."""
    return (VERSION << VERSION_SHIFT) | (int(frame_type) << TYPE_SHIFT) | flags
