"""
Wire protocol of the laptop <-> robot radio link (NRF24L01 relayed over 9600 baud serial).

The link carries one COMMAND (laptop -> robot) and one TELEMETRY frame (robot -> laptop) per
20 ms cycle; once per ``status_every`` = 50 cycles (1 s) the robot sends a STATUS frame with
its own link counters (commands accepted, CRC, MAC and replay rejections, ...) in place of
the telemetry frame, so that what the robot rejects (a forgery or replay attack is only
visible there) reaches the laptop.  At 9600 baud 8N1 a direction moves 960 bytes/s, i.e.
19.2 bytes per cycle; every frame fits in one cycle and the steady load each way stays
within 80 % of that, framing and authentication included.  The byte layouts,
the CRC and MAC parameters, the counter reconstruction and golden byte vectors are specified in
``docs/protocol.md``; this module is the reference implementation of that document.

Layers, from the wire inwards:

* delimiters: a sender writes ``0x00 + COBS(frame) + 0x00`` for every frame; a receiver treats
  any run of zero bytes as one delimiter, so a frame that follows a truncated one survives;
* COBS (consistent overhead byte stuffing) removes every 0x00 from the frame, for one byte of
  overhead (frames are far below 254 bytes);
* frame = body [+ 4-byte MAC] + CRC-16/CCITT-FALSE (little-endian) over everything before it;
* body: a header byte (version, type, flags), an 8-bit sequence number and int16/int8
  little-endian fixed-point values.

Commands are authenticated with HMAC-SHA256 truncated to 4 bytes over a 32-bit counter
(never sent in full in the steady state) and the body.  Telemetry is not authenticated: the
4 MAC bytes do not fit its budget (see the document for the consequences).

Pure standard library (no numpy, no rclpy).
"""

import binascii
import dataclasses
import enum
import hmac
import math
import numbers
import os
import struct
from typing import List, Optional, Union

from t3mpc_ros.core.settings import fail

# --------------------------------------------------------------------------------------------
# Link budget
# --------------------------------------------------------------------------------------------

#: Serial speed of the laptop <-> relay leg (8N1: 10 bits on the wire per byte).
BAUD = 9600
#: Control rate: one command and one telemetry frame per cycle.
RATE_HZ = 50
#: Bytes one direction can carry per cycle: 9600 / 10 / 50.
BUDGET_BYTES_PER_CYCLE = BAUD / 10.0 / RATE_HZ
#: Fraction of the budget the steady-state load may use.
BUDGET_LIMIT = 0.8
#: Largest nRF24L01 payload; every frame (COBS form, delimiters excluded) must fit in one.
RADIO_PAYLOAD_MAX = 32

# --------------------------------------------------------------------------------------------
# Header byte: bits 7-6 version, 5-4 type, 3 AUTH, 2 STOP/SATURATED, 1 SYNC, 0 reserved (0)
# --------------------------------------------------------------------------------------------

VERSION = 1
_VERSION_SHIFT = 6
_TYPE_SHIFT = 4
FLAG_AUTH = 0x08
FLAG_STOP = 0x04
FLAG_SATURATED = 0x04  # same bit as STOP, telemetry frames only
FLAG_SYNC = 0x02
_RESERVED_CMD = 0x01
_RESERVED_TLM = FLAG_AUTH | FLAG_SYNC | 0x01
_RESERVED_STATUS = 0x0F  # no flags are defined for STATUS frames

MAC_LEN = 4
CRC_LEN = 2
COUNTER_MAX = 0xFFFFFFFF

# Fixed-point scales (code = value * scale, rounded half away from zero, then saturated).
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
    STATUS = 2


# Body lengths (header included, MAC and CRC excluded), see docs/protocol.md.
_CMD_BODY = struct.Struct('<BBhh')        # header, seq, v, omega
_CMD_SYNC_BODY = struct.Struct('<BIhh')   # header, counter (its low byte is seq), v, omega
_TLM_BODY = struct.Struct('<BBhhhbb')     # header, seq, x, y, theta, v, omega
_CRC = struct.Struct('<H')
_COUNTER = struct.Struct('<I')

#: The counters of a STATUS frame in wire order, with their widths in bits.  Each is sent
#: modulo 2**width (it wraps); the receiver extends them (:class:`RobotCounters`).
STATUS_FIELDS = (('accepted', 16), ('crc_errors', 16), ('mac_errors', 16), ('replays', 16),
                 ('auth_mismatch', 16), ('sequence_gaps', 8), ('watchdog_stops', 8))
_STATUS_BODY = struct.Struct('<BB' + ''.join('H' if width == 16 else 'B'
                                             for _, width in STATUS_FIELDS))

#: Largest raw frame (STATUS: 14 body + 2 CRC) and its COBS form.
MAX_FRAME_LEN = max(_CMD_SYNC_BODY.size + MAC_LEN + CRC_LEN, _STATUS_BODY.size + CRC_LEN)
MAX_ENCODED_LEN = MAX_FRAME_LEN + 1

KEY_MIN_LEN = 16
KEY_MAX_LEN = 64


class ProtocolError(ValueError):
    """An encoder or key argument is invalid (never raised by the decoder)."""


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

def _sync_share_ok(sync_every: int) -> bool:
    """Return whether the mean authenticated command load stays within the 80 % limit."""
    return _mean_command_bytes(sync_every) <= BUDGET_LIMIT * BUDGET_BYTES_PER_CYCLE + 1e-9


def _status_share_ok(status_every: int) -> bool:
    """Return whether the mean robot -> laptop load stays within the 80 % limit."""
    return robot_stream_bytes_per_cycle(status_every) <= \
        BUDGET_LIMIT * BUDGET_BYTES_PER_CYCLE + 1e-9


def _require_int(obj, field: str, value, low: int, high: int) -> None:
    """Fail unless value is an int (not bool) in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        fail(obj, field, value, 'an integer in [{}, {}]'.format(low, high))


@dataclasses.dataclass(frozen=True)
class LinkSettings:
    """
    Tunables of the link shared by encoders and decoders.

    :param replay_window: a non-sync authenticated command is accepted when its counter is in
        (last, last + replay_window]; also the forward window of the 8-bit sequence check of
        telemetry and unauthenticated commands (frames further ahead count as old).
    :param sync_every: an authenticating command encoder sends a SYNC frame (full 32-bit
        counter) as its first frame and then every ``sync_every`` frames; >= 9 keeps the mean
        command load <= 80 % of the budget (a sync frame is 18 bytes on the wire, others 15).
    :param buffer_cap: bytes the decoder buffers without seeing a delimiter before it discards
        them and skips to the next delimiter (bounds memory on endless garbage).
    :param resync_frames: telemetry and unauthenticated commands only: after this many
        consecutive CRC-valid frames outside the forward window (a restarted sender), the
        decoder accepts the next one and re-bases its sequence.
    :param status_every: the robot sends a STATUS frame in place of every
        ``status_every``-th telemetry frame (50: once a second at 50 Hz, poses at 49 Hz);
        >= 12 keeps the mean robot -> laptop load <= 80 % (a STATUS frame is 19 bytes on
        the wire, telemetry 15).
    """

    replay_window: int = 128
    sync_every: int = 25
    buffer_cap: int = 64
    resync_frames: int = 4
    status_every: int = 50

    def __post_init__(self):
        """Validate every field once."""
        _require_int(self, 'replay_window', self.replay_window, 1, 255)
        _require_int(self, 'sync_every', self.sync_every, 1, 10000)
        if not _sync_share_ok(self.sync_every):
            fail(self, 'sync_every', self.sync_every,
                 '>= 9 so that the mean command load stays <= 80 % of the budget')
        _require_int(self, 'buffer_cap', self.buffer_cap, MAX_ENCODED_LEN, 4096)
        _require_int(self, 'resync_frames', self.resync_frames, 1, 255)
        _require_int(self, 'status_every', self.status_every, 2, 10000)
        if not _status_share_ok(self.status_every):
            fail(self, 'status_every', self.status_every,
                 '>= 12 so that the mean robot -> laptop load stays <= 80 % of the budget')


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


def mac32(key: bytes, counter: int, body: bytes) -> bytes:
    """
    Compute a command's MAC: the first 4 bytes of HMAC-SHA256(key, counter_le32 || body).

    :param key: 16..64 byte secret.
    :param counter: 32-bit message counter (not necessarily on the wire).
    :param body: the frame body (header byte up to and including omega).
    :returns: 4 bytes.
    """
    return hmac.digest(key, _COUNTER.pack(counter) + body, 'sha256')[:MAC_LEN]


def _round_half_away(x: float) -> int:
    """Round to the nearest integer, halves away from zero (as C's lround)."""
    r = math.floor(abs(x) + 0.5)
    return int(r) if x >= 0.0 else -int(r)


def _fixed(value: float, scale: float, limit: int):
    """
    Return (code, saturated): value * scale rounded half away from zero, clamped to +-limit.

    ``saturated`` is True when the rounded code had to be clamped (a value that rounds to
    the limit itself is not saturated).  Values far out of range are clamped before the
    int conversion, so huge finite values cannot overflow anything.
    """
    scaled = value * scale
    if abs(scaled) > limit + 1:
        return (limit if scaled > 0 else -limit), True
    code = _round_half_away(scaled)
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


def _check_key(key, authenticate, who: str) -> Optional[bytes]:
    """Validate the (key, authenticate) pair of an encoder/decoder; never echo the key."""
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
# Stateless frame builders (used by the encoders and for golden vectors)
# --------------------------------------------------------------------------------------------

def encode_command(v: float, omega: float, *, counter: int, key: Optional[bytes],
                   stop: bool = False, sync: bool = False) -> bytes:
    """
    Build one COMMAND frame as written to the wire (delimiters included).

    :param v: linear speed [m/s]; sent as int16 mm/s, rounded half away from zero,
        saturated to +-32.767 m/s.  Sent as 0 when ``stop``.
    :param omega: angular rate [rad/s]; sent as int16 mrad/s, same rules.
    :param counter: 32-bit counter, 1..2**32-1; its low byte is the sequence number.
    :param key: MAC key (16..64 bytes), or None for an unauthenticated frame.
    :param stop: set the STOP flag (the robot must stop; values are sent as zero).
    :param sync: send the full counter (SYNC frame); authenticated frames only.
    :returns: the wire bytes ``00 COBS(frame) 00``.
    :raises ProtocolError: on non-finite values, a counter out of range or sync without key.
    """
    v = _finite('v', v)
    omega = _finite('omega', omega)
    if isinstance(counter, bool) or not isinstance(counter, int) or not (
            1 <= counter <= COUNTER_MAX):
        raise ProtocolError('counter = {!r} is invalid: must be an int in [1, {}]'.format(
            counter, COUNTER_MAX))
    if sync and key is None:
        raise ProtocolError('sync frames carry an authenticated counter: key required')
    if stop:
        v_code, w_code = 0, 0
    else:
        v_code, _ = _fixed(v, CMD_V_SCALE, INT16_LIMIT)
        w_code, _ = _fixed(omega, CMD_OMEGA_SCALE, INT16_LIMIT)
    flags = (FLAG_STOP if stop else 0) | (FLAG_AUTH if key is not None else 0)
    if sync:
        body = _CMD_SYNC_BODY.pack(_header(FrameType.COMMAND, flags | FLAG_SYNC), counter,
                                   v_code, w_code)
    else:
        body = _CMD_BODY.pack(_header(FrameType.COMMAND, flags), counter & 0xFF,
                              v_code, w_code)
    if key is not None:
        body += mac32(key, counter, body)
    return _frame(body)


def encode_telemetry(seq: int, x: float, y: float, theta: float, v: float,
                     omega: float) -> bytes:
    """
    Build one TELEMETRY frame as written to the wire (delimiters included).

    :param seq: 8-bit sequence number (0..255).
    :param x: position [m]; int16 mm, saturated to +-32.767 m.
    :param y: position [m]; int16 mm, saturated to +-32.767 m.
    :param theta: heading [rad]; wrapped to [-pi, pi] (math.remainder), then int16 mrad.
    :param v: measured linear speed [m/s]; int8 in 10 mm/s units, saturated to +-1.27 m/s.
    :param omega: measured angular rate [rad/s]; int8 in 25 mrad/s units, saturated to
        +-3.175 rad/s.
    :returns: the wire bytes; the SATURATED flag is set if x, y, v or omega saturated.
    :raises ProtocolError: on non-finite values or a bad seq.
    """
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFF:
        raise ProtocolError('seq = {!r} is invalid: must be an int in [0, 255]'.format(seq))
    x = _finite('x', x)
    y = _finite('y', y)
    theta = _finite('theta', theta)
    v = _finite('v', v)
    omega = _finite('omega', omega)
    x_code, sat_x = _fixed(x, TLM_POS_SCALE, INT16_LIMIT)
    y_code, sat_y = _fixed(y, TLM_POS_SCALE, INT16_LIMIT)
    # remainder() is exact and lands in [-pi, pi]; 1000 * pi rounds to 3142 < 32767.
    t_code, _ = _fixed(math.remainder(theta, 2.0 * math.pi), TLM_THETA_SCALE, INT16_LIMIT)
    v_code, sat_v = _fixed(v, TLM_V_SCALE, INT8_LIMIT)
    w_code, sat_w = _fixed(omega, TLM_OMEGA_SCALE, INT8_LIMIT)
    flags = FLAG_SATURATED if (sat_x or sat_y or sat_v or sat_w) else 0
    body = _TLM_BODY.pack(_header(FrameType.TELEMETRY, flags), seq, x_code, y_code, t_code,
                          v_code, w_code)
    return _frame(body)


@dataclasses.dataclass(frozen=True)
class RobotStatus:
    """
    The robot's own link counters, as a STATUS frame carries them (robot -> laptop).

    Counts since the robot's boot.  On the wire each is sent modulo 2**width
    (:data:`STATUS_FIELDS`: 16 bits, 8 for the last two), so a decoded frame holds the
    wrapped values; :class:`RobotCounters` extends them again on the receiving side.

    :param accepted: command frames the robot accepted (u16 on the wire).
    :param crc_errors: command candidates whose CRC failed (u16).
    :param mac_errors: CRC-valid authenticated commands whose MAC fit no acceptable counter:
        forged, tampered, wrong key, or out of the window until the next SYNC (u16).
    :param replays: authentic but not fresh commands: duplicates and older frames (u16).
    :param auth_mismatch: commands without a MAC at the authenticating robot (u16).
    :param sequence_gaps: accepted commands that followed lost ones (u8).
    :param watchdog_stops: times the robot stopped on its own because no valid command had
        arrived within its timeout (u8).
    :raises ProtocolError: unless every field is a non-negative int.
    """

    accepted: int = 0
    crc_errors: int = 0
    mac_errors: int = 0
    replays: int = 0
    auth_mismatch: int = 0
    sequence_gaps: int = 0
    watchdog_stops: int = 0

    def __post_init__(self):
        """Check that every counter is a non-negative int."""
        for name, _ in STATUS_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ProtocolError('RobotStatus.{} = {!r} is invalid: must be an int '
                                    '>= 0'.format(name, value))

    def wrapped(self) -> 'RobotStatus':
        """Return the values as the wire carries them (each modulo 2**width)."""
        return RobotStatus(**{name: getattr(self, name) & ((1 << width) - 1)
                              for name, width in STATUS_FIELDS})


def encode_status(seq: int, status: RobotStatus) -> bytes:
    """
    Build one STATUS frame as written to the wire (delimiters included).

    :param seq: 8-bit sequence number (0..255), shared with the robot's telemetry frames.
    :param status: the robot's counters; each is sent modulo 2**width (it wraps).
    :returns: the wire bytes (19 of them).
    :raises ProtocolError: on a bad seq or status.
    """
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFF:
        raise ProtocolError('seq = {!r} is invalid: must be an int in [0, 255]'.format(seq))
    if not isinstance(status, RobotStatus):
        raise ProtocolError('status must be a RobotStatus, got {}'.format(
            type(status).__name__))
    # Each counter is sent bit-inverted: small counts, the common case, then hold no zero
    # byte (0x0003 becomes FC FF, not 03 00).  Zero bytes make COBS code bytes, and a bit
    # error in a code byte moves zeros around (a re-framing the CRC catches only with
    # probability 1 - 2**-16, docs/protocol.md section 3); zero-free frames do not have it.
    body = _STATUS_BODY.pack(_header(FrameType.STATUS, 0), seq,
                             *(~getattr(status, name) & ((1 << width) - 1)
                               for name, width in STATUS_FIELDS))
    return _frame(body)


# --------------------------------------------------------------------------------------------
# Budget
# --------------------------------------------------------------------------------------------

def wire_length(frame_type: FrameType, authenticated: bool, sync: bool = False) -> int:
    """
    Bytes one frame occupies on the serial wire: 2 delimiters + COBS(body [+ MAC] + CRC).

    :param frame_type: FrameType.COMMAND, TELEMETRY or STATUS.
    :param authenticated: whether the frame carries a MAC (commands only).
    :param sync: a SYNC command (full counter; authenticated commands only).
    :returns: the byte count.
    :raises ProtocolError: for combinations the protocol does not define.
    """
    frame_type = FrameType(frame_type)
    if frame_type in (FrameType.TELEMETRY, FrameType.STATUS):
        if authenticated or sync:
            raise ProtocolError('robot frames are neither authenticated nor sync')
        body = _TLM_BODY if frame_type == FrameType.TELEMETRY else _STATUS_BODY
        raw = body.size + CRC_LEN
    else:
        if sync and not authenticated:
            raise ProtocolError('sync frames exist only with authentication')
        raw = (_CMD_SYNC_BODY.size if sync else _CMD_BODY.size) + CRC_LEN
        raw += MAC_LEN if authenticated else 0
    # COBS adds exactly one byte below 254 bytes; the sender writes both delimiters.
    return raw + 1 + 2


def _mean_command_bytes(sync_every: int) -> float:
    """Mean wire bytes per cycle of authenticated commands: one sync frame per sync_every."""
    normal = wire_length(FrameType.COMMAND, True)
    synced = wire_length(FrameType.COMMAND, True, sync=True)
    return ((sync_every - 1) * normal + synced) / sync_every


def wire_bytes_per_cycle(frame_type: FrameType, authenticated: bool,
                         sync_every: int = LinkSettings.sync_every) -> float:
    """
    Steady-state wire bytes per 20 ms cycle for one frame per cycle of the given type.

    :param frame_type: FrameType.COMMAND or FrameType.TELEMETRY.
    :param authenticated: commands with MAC (the mean includes one SYNC frame per
        ``sync_every`` frames).
    :param sync_every: SYNC period of authenticated commands, in frames.
    :returns: bytes per cycle, to compare with BUDGET_BYTES_PER_CYCLE (19.2).
    """
    frame_type = FrameType(frame_type)
    if frame_type == FrameType.COMMAND and authenticated:
        return _mean_command_bytes(sync_every)
    return float(wire_length(frame_type, authenticated))


def robot_stream_bytes_per_cycle(status_every: int = LinkSettings.status_every) -> float:
    """
    Steady-state wire bytes per cycle the robot sends: telemetry, one STATUS per status_every.

    :param status_every: STATUS period in frames (LinkSettings.status_every).
    :returns: ((status_every - 1) x 15 + 19) / status_every; 15.08 for the default 50.
    """
    telemetry = wire_length(FrameType.TELEMETRY, False)
    status = wire_length(FrameType.STATUS, False)
    return ((status_every - 1) * telemetry + status) / status_every


# --------------------------------------------------------------------------------------------
# Encoders
# --------------------------------------------------------------------------------------------

class CommandEncoder:
    """
    Stateful COMMAND encoder: assigns the counter and the sequence, schedules SYNC frames.

    The first frame carries counter ``counter_start + 1``.  The counter must never repeat for
    a key: a bridge that restarts must resume above the highest counter it has used (persist
    it) or use a fresh key, otherwise the robot rejects its frames as replays.
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), counter_start: int = 0):
        """
        Build the encoder.

        :param key: 16..64 byte MAC key, or None together with authenticate=False.
        :param authenticate: must be False, explicitly, when key is None.
        :param settings: link settings (sync period).
        :param counter_start: the last counter already used with this key (0..2**32-2).
        :raises ProtocolError: on an invalid key/authenticate pair or counter_start.
        """
        self._key = _check_key(key, authenticate, 'CommandEncoder')
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('CommandEncoder: settings must be a LinkSettings')
        if isinstance(counter_start, bool) or not isinstance(counter_start, int) or not (
                0 <= counter_start < COUNTER_MAX):
            raise ProtocolError(
                'CommandEncoder: counter_start = {!r} must be an int in [0, {}]'.format(
                    counter_start, COUNTER_MAX - 1))
        self._settings = settings
        self._counter = counter_start
        self._frames = 0

    @property
    def counter(self) -> int:
        """Counter of the last frame encoded (counter_start before the first)."""
        return self._counter

    @property
    def authenticated(self) -> bool:
        """Whether frames carry a MAC."""
        return self._key is not None

    def encode(self, v: float, omega: float, stop: bool = False) -> bytes:
        """
        Encode the next command.

        :param v: linear speed [m/s] (finite; saturated to +-32.767).
        :param omega: angular rate [rad/s] (finite; saturated to +-32.767).
        :param stop: STOP flag: the robot stops; v and omega are sent as zero.
        :returns: the wire bytes (delimiters included).
        :raises ProtocolError: (a ValueError) on non-finite input; the counter is not used up.
        :raises OverflowError: when the 32-bit counter is exhausted (rotate the key).
        """
        if self._counter >= COUNTER_MAX:
            raise OverflowError('CommandEncoder: 32-bit counter exhausted; rotate the key')
        sync = self._key is not None and self._frames % self._settings.sync_every == 0
        frame = encode_command(v, omega, counter=self._counter + 1, key=self._key,
                               stop=bool(stop), sync=sync)
        self._counter += 1
        self._frames += 1
        return frame


class TelemetryEncoder:
    """
    Stateful encoder of the robot's stream (the robot, or an emulated robot): assigns seq.

    TELEMETRY and STATUS frames share one sequence.  The robot sends a STATUS frame instead
    of telemetry whenever :attr:`status_due` is true: every ``settings.status_every``-th
    frame (frames status_every - 1, 2 status_every - 1, ... counting from 0), so the first
    frame after boot is a pose.
    """

    def __init__(self, seq_start: int = 0, settings: LinkSettings = LinkSettings()):
        """
        Build the encoder.

        :param seq_start: sequence number of the first frame (0..255).
        :param settings: link settings (STATUS period).
        """
        if isinstance(seq_start, bool) or not isinstance(seq_start, int) or not (
                0 <= seq_start <= 0xFF):
            raise ProtocolError('TelemetryEncoder: seq_start = {!r} must be in [0, 255]'.format(
                seq_start))
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('TelemetryEncoder: settings must be a LinkSettings')
        self._seq = seq_start
        self._status_every = settings.status_every
        self._frames = 0

    @property
    def status_due(self) -> bool:
        """Return whether the next frame should be a STATUS frame."""
        return self._frames % self._status_every == self._status_every - 1

    def encode(self, x: float, y: float, theta: float, v: float, omega: float) -> bytes:
        """
        Encode the next telemetry frame (see :func:`encode_telemetry` for units and ranges).

        :returns: the wire bytes (delimiters included).
        :raises ProtocolError: (a ValueError) on non-finite input.
        """
        frame = encode_telemetry(self._seq, x, y, theta, v, omega)
        self._advance()
        return frame

    def encode_status(self, status: RobotStatus) -> bytes:
        """
        Encode the next frame as a STATUS frame (see :func:`encode_status`).

        :param status: the robot's counters.
        :returns: the wire bytes (delimiters included).
        :raises ProtocolError: on a bad status.
        """
        frame = encode_status(self._seq, status)
        self._advance()
        return frame

    def _advance(self) -> None:
        self._seq = (self._seq + 1) & 0xFF
        self._frames += 1


# --------------------------------------------------------------------------------------------
# Decoder
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CommandFrame:
    """
    An accepted COMMAND.

    :param seq: 8-bit sequence number on the wire.
    :param counter: the 32-bit counter (authenticated: reconstructed and MAC-verified;
        unauthenticated: the decoder's local extension of seq, not verified).
    :param v: linear speed [m/s] (0.0 in a STOP frame).
    :param omega: angular rate [rad/s] (0.0 in a STOP frame).
    :param stop: STOP flag.
    :param authenticated: whether a MAC was verified.
    """

    seq: int
    counter: int
    v: float
    omega: float
    stop: bool
    authenticated: bool


@dataclasses.dataclass(frozen=True)
class TelemetryFrame:
    """
    An accepted TELEMETRY frame.

    :param seq: 8-bit sequence number.
    :param x: position [m], resolution 1 mm, range +-32.767 m.
    :param y: position [m].
    :param theta: heading [rad] in [-3.142, 3.142] (wrapped; unwrap on the receiving side).
    :param v: measured speed [m/s], resolution 0.01, range +-1.27.
    :param omega: measured angular rate [rad/s], resolution 0.025, range +-3.175.
    :param saturated: the sender clamped x, y, v or omega.
    """

    seq: int
    x: float
    y: float
    theta: float
    v: float
    omega: float
    saturated: bool


@dataclasses.dataclass(frozen=True)
class StatusFrame:
    """
    An accepted STATUS frame: the robot's link counters.

    :param seq: 8-bit sequence number (the same sequence as telemetry).
    :param status: the counters as sent, i.e. modulo 2**width each (see RobotStatus).
    """

    seq: int
    status: RobotStatus


DecodedFrame = Union[CommandFrame, TelemetryFrame, StatusFrame]


@dataclasses.dataclass(frozen=True)
class DecoderStats:
    """
    Counters of a :class:`FrameDecoder` (a snapshot).

    :param bytes_in: bytes fed.
    :param frames_ok: frames accepted and returned.
    :param crc_errors: COBS-valid candidates whose CRC failed.
    :param mac_errors: CRC-valid commands whose MAC matched no acceptable counter (forgery,
        tampering, wrong key, or a frame out of the replay window before the next SYNC).
    :param auth_mismatch: commands without MAC at an authenticating decoder, or with MAC at a
        decoder without key; rejected.
    :param replays: authentic but not fresh frames: duplicates and older frames (including
        MAC-verified replays of commands up to 256 counters old).
    :param sequence_gaps: accepted frames that followed a gap in the sequence.
    :param frames_lost: total sequence numbers/counters skipped between accepted frames.
    :param largest_gap: most sequence numbers/counters skipped at once (a robot whose
        commands are lost this many in a row is without one for that many periods).
    :param malformed: bad COBS, wrong length, unknown version/type, reserved bits set, or
        more than ``buffer_cap`` bytes without a delimiter.
    :param overruns: times the buffer cap was hit (also counted in malformed).
    :param resyncs: sequence re-bases of telemetry / unauthenticated commands.
    """

    bytes_in: int = 0
    frames_ok: int = 0
    crc_errors: int = 0
    mac_errors: int = 0
    auth_mismatch: int = 0
    replays: int = 0
    sequence_gaps: int = 0
    frames_lost: int = 0
    largest_gap: int = 0
    malformed: int = 0
    overruns: int = 0
    resyncs: int = 0


class _SeqTracker:
    """Freshness of an unauthenticated 8-bit sequence stream (telemetry, plain commands)."""

    def __init__(self):
        self.last: Optional[int] = None  # last accepted seq, None before the first frame
        self.extended = 0                # local count of seq advances
        self.stale_run = 0               # consecutive CRC-valid frames outside the window


class FrameDecoder:
    """
    Streaming decoder for both directions: feed it bytes, get accepted frames back.

    It never raises on input bytes, keeps at most ``settings.buffer_cap`` bytes buffered,
    rejects bad CRCs and MACs, drops duplicates and old frames and counts all of it in
    :attr:`stats`.
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), last_counter: int = 0):
        """
        Build the decoder.

        :param key: 16..64 byte MAC key, or None together with authenticate=False (then
            only unauthenticated commands are accepted).  Telemetry never needs the key.
        :param authenticate: must be False, explicitly, when key is None.
        :param settings: link settings (replay window, buffer cap, resync rule).
        :param last_counter: highest command counter already accepted with this key (a robot
            that persists it across reboots passes it here); 0 for a fresh key.
        :raises ProtocolError: on an invalid key/authenticate pair or last_counter.
        """
        self._key = _check_key(key, authenticate, 'FrameDecoder')
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('FrameDecoder: settings must be a LinkSettings')
        if isinstance(last_counter, bool) or not isinstance(last_counter, int) or not (
                0 <= last_counter <= COUNTER_MAX):
            raise ProtocolError('FrameDecoder: last_counter = {!r} must be in [0, {}]'.format(
                last_counter, COUNTER_MAX))
        self._settings = settings
        self._last_counter = last_counter
        self._counter_synced = False  # gaps are counted only after a first accepted command
        self._buf = bytearray()
        self._skipping = False
        self._stats = {f.name: 0 for f in dataclasses.fields(DecoderStats)}
        self._tlm = _SeqTracker()        # the robot's stream: TELEMETRY and STATUS frames
        self._plain_cmd = _SeqTracker()

    @property
    def stats(self) -> DecoderStats:
        """Snapshot of the counters."""
        return DecoderStats(**self._stats)

    @property
    def buffered(self) -> int:
        """Return the number of bytes held, never more than settings.buffer_cap."""
        return len(self._buf)

    @property
    def last_counter(self) -> int:
        """Highest authenticated command counter accepted so far (persist it on a robot)."""
        return self._last_counter

    def feed(self, data: bytes) -> List[DecodedFrame]:
        """
        Consume bytes from the wire.

        :param data: any bytes (split anywhere, garbage allowed).
        :returns: the frames accepted from these bytes, in order.
        """
        data = bytes(data)
        self._stats['bytes_in'] += len(data)
        out: List[DecodedFrame] = []
        pieces = data.split(b'\x00')
        last_index = len(pieces) - 1
        cap = self._settings.buffer_cap
        for index, piece in enumerate(pieces):
            delimited = index < last_index  # a delimiter follows this piece
            if self._skipping:
                # Inside an over-long run: drop bytes until the next delimiter.
                self._skipping = not delimited
                continue
            if len(self._buf) + len(piece) > cap:
                self._buf.clear()
                self._stats['overruns'] += 1
                self._stats['malformed'] += 1
                self._skipping = not delimited
                continue
            self._buf += piece
            if delimited and self._buf:
                frame = self._decode(bytes(self._buf))
                self._buf.clear()
                if frame is not None:
                    self._stats['frames_ok'] += 1
                    out.append(frame)
        return out

    # -- one delimited candidate ---------------------------------------------------------

    def _decode(self, encoded: bytes) -> Optional[DecodedFrame]:
        """Decode one delimited candidate; return the frame or None (counted)."""
        try:
            raw = cobs_decode(encoded)
        except ValueError:
            self._stats['malformed'] += 1
            return None
        if len(raw) < 1 + CRC_LEN:
            self._stats['malformed'] += 1
            return None
        payload, crc = raw[:-CRC_LEN], _CRC.unpack(raw[-CRC_LEN:])[0]
        if crc16(payload) != crc:
            self._stats['crc_errors'] += 1
            return None
        header = payload[0]
        if header >> _VERSION_SHIFT != VERSION:
            self._stats['malformed'] += 1
            return None
        frame_type = (header >> _TYPE_SHIFT) & 0x03
        if frame_type == FrameType.COMMAND:
            return self._command(header, payload)
        if frame_type == FrameType.TELEMETRY:
            return self._telemetry(header, payload)
        if frame_type == FrameType.STATUS:
            return self._status(header, payload)
        self._stats['malformed'] += 1
        return None

    def _status(self, header: int, payload: bytes) -> Optional[StatusFrame]:
        """Check layout and freshness of a CRC-valid STATUS payload (robot stream)."""
        if header & _RESERVED_STATUS or len(payload) != _STATUS_BODY.size:
            self._stats['malformed'] += 1
            return None
        _, seq, *values = _STATUS_BODY.unpack(payload)
        if not self._fresh(self._tlm, seq):
            return None
        return StatusFrame(seq=seq, status=RobotStatus(   # sent bit-inverted (encode_status)
            **{name: ~value & ((1 << width) - 1)
               for (name, width), value in zip(STATUS_FIELDS, values)}))

    def _telemetry(self, header: int, payload: bytes) -> Optional[TelemetryFrame]:
        """Check layout and freshness of a CRC-valid telemetry payload."""
        if header & _RESERVED_TLM or len(payload) != _TLM_BODY.size:
            self._stats['malformed'] += 1
            return None
        _, seq, x, y, theta, v, omega = _TLM_BODY.unpack(payload)
        if not self._fresh(self._tlm, seq):
            return None
        return TelemetryFrame(seq=seq, x=x / TLM_POS_SCALE, y=y / TLM_POS_SCALE,
                              theta=theta / TLM_THETA_SCALE, v=v / TLM_V_SCALE,
                              omega=omega / TLM_OMEGA_SCALE,
                              saturated=bool(header & FLAG_SATURATED))

    def _command(self, header: int, payload: bytes) -> Optional[CommandFrame]:
        """Check layout, authentication and freshness of a CRC-valid command payload."""
        auth = bool(header & FLAG_AUTH)
        sync = bool(header & FLAG_SYNC)
        body_len = _CMD_SYNC_BODY.size if sync else _CMD_BODY.size
        expected = body_len + (MAC_LEN if auth else 0)
        if header & _RESERVED_CMD or (sync and not auth) or len(payload) != expected:
            self._stats['malformed'] += 1
            return None
        if auth != (self._key is not None):
            self._stats['auth_mismatch'] += 1
            return None
        body = payload[:body_len]
        if sync:
            _, counter, v, omega = _CMD_SYNC_BODY.unpack(body)
            seq = counter & 0xFF
        else:
            _, seq, v, omega = _CMD_BODY.unpack(body)
        stop = bool(header & FLAG_STOP)
        if auth:
            counter = self._authentic_counter(body, payload[body_len:], seq,
                                              counter if sync else None)
            if counter is None:
                return None
        else:
            if not self._fresh(self._plain_cmd, seq):
                return None
            counter = self._plain_cmd.extended
        if stop:
            v, omega = 0, 0
        return CommandFrame(seq=seq, counter=counter, v=v / CMD_V_SCALE,
                            omega=omega / CMD_OMEGA_SCALE, stop=stop, authenticated=auth)

    # -- freshness -----------------------------------------------------------------------

    def _authentic_counter(self, body: bytes, tag: bytes, seq: int,
                           full: Optional[int]) -> Optional[int]:
        """
        Return the verified fresh counter of an authenticated command, or None (counted).

        Non-sync frames: delta = (seq - last) mod 256.  A delta in [1, window] means the
        counter last + delta, which must carry a valid MAC.  Otherwise (or when that MAC
        fails) the frame is tested against the most recent counter <= last with the same
        low byte: a valid MAC there is a replay, anything else a MAC error.
        """
        last = self._last_counter
        if full is not None:
            if not self._mac_ok(full, body, tag):
                self._stats['mac_errors'] += 1
                return None
            if full <= last:
                self._stats['replays'] += 1
                return None
            self._advance(full)
            return full
        delta = (seq - last) & 0xFF
        if 1 <= delta <= self._settings.replay_window:
            candidate = last + delta
            if candidate <= COUNTER_MAX and self._mac_ok(candidate, body, tag):
                self._advance(candidate)
                return candidate
        old = last - ((last - seq) & 0xFF)
        if old >= 1 and self._mac_ok(old, body, tag):
            self._stats['replays'] += 1
        else:
            self._stats['mac_errors'] += 1
        return None

    def _mac_ok(self, counter: int, body: bytes, tag: bytes) -> bool:
        """Constant-time check of a MAC for a given counter."""
        return hmac.compare_digest(mac32(self._key, counter, body), tag)

    def _gap(self, skipped: int) -> None:
        """Count a gap of ``skipped`` frames before an accepted one."""
        self._stats['sequence_gaps'] += 1
        self._stats['frames_lost'] += skipped
        self._stats['largest_gap'] = max(self._stats['largest_gap'], skipped)

    def _advance(self, counter: int) -> None:
        """Accept a command counter: update the gap statistics and the window."""
        if self._counter_synced:
            skipped = counter - self._last_counter - 1
            if skipped > 0:
                self._gap(skipped)
        self._counter_synced = True
        self._last_counter = counter

    def _fresh(self, tracker: _SeqTracker, seq: int) -> bool:
        """
        Decide whether an unauthenticated seq is new; update the tracker and statistics.

        delta = (seq - last) mod 256: 0 is a duplicate, 1..window is new (delta - 1 frames
        were lost), larger is old, unless ``resync_frames`` such frames came in a row.
        """
        if tracker.last is None:
            tracker.last = seq
            tracker.extended = seq
            return True
        delta = (seq - tracker.last) & 0xFF
        if 1 <= delta <= self._settings.replay_window:
            if delta > 1:
                self._gap(delta - 1)
        elif delta != 0 and tracker.stale_run + 1 >= self._settings.resync_frames:
            self._stats['resyncs'] += 1
        else:
            if delta != 0:
                tracker.stale_run += 1
            self._stats['replays'] += 1
            return False
        tracker.stale_run = 0
        tracker.last = seq
        tracker.extended += delta
        return True


# --------------------------------------------------------------------------------------------
# The robot's counters on the receiving side
# --------------------------------------------------------------------------------------------

class RobotCounters:
    """
    Totals of the robot's counters, extended from the wrapped values of its STATUS frames.

    Per field, the increment since the previous STATUS frame is
    ``(new - old) mod 2**width``, which is exact while fewer than 2**(width - 1) increments
    (32768; 128 for the 8-bit fields) pass between two received STATUS frames.  An
    increment of half the range or more is a counter that went backwards: the robot
    restarted and counts from 0 again, so the new values themselves are the increments, for
    every field (and :attr:`restarts` counts it).  The first frame's values are all new.

    The bounds hold with margin at one STATUS frame a second: the robot's radio cannot
    deliver 32768 frames a second (each nRF24L01 transmission takes over 130 us of PLL
    settling plus its air time, a few thousand payloads a second at most), and gaps and
    watchdog stops need accepted commands, which come at 50 Hz (at most 25 gaps and
    fewer watchdog stops a second, so 8-bit fields survive 5 s of lost STATUS frames).
    """

    def __init__(self):
        """Start with no frame seen."""
        self._last: Optional[RobotStatus] = None
        self._totals = {name: 0 for name, _ in STATUS_FIELDS}
        self.frames = 0
        self.restarts = 0

    @property
    def totals(self) -> Optional[RobotStatus]:
        """Return the extended totals, or None before the first STATUS frame."""
        return None if self._last is None else RobotStatus(**self._totals)

    def update(self, status: RobotStatus) -> RobotStatus:
        """
        Take the counters of one accepted STATUS frame.

        :param status: the frame's (wrapped) counters.
        :returns: the increments since the previous frame.
        """
        increments = {}
        restarted = False
        for name, width in STATUS_FIELDS:
            new = getattr(status, name)
            if self._last is None:
                increments[name] = new
                continue
            increments[name] = (new - getattr(self._last, name)) & ((1 << width) - 1)
            restarted |= increments[name] >= 1 << (width - 1)
        if restarted:
            # One counter that went backwards means the robot restarted: all of them count
            # from 0 again, including those that happen to be above their old values.
            increments = {name: getattr(status, name) for name, _ in STATUS_FIELDS}
        for name, increment in increments.items():
            self._totals[name] += increment
        self._last = status
        self.frames += 1
        self.restarts += int(restarted)
        return RobotStatus(**increments)


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

_HEX_DIGITS = frozenset(b'0123456789abcdefABCDEF')
# Hex key of 64 bytes plus generous whitespace; anything larger is not a key file.
_KEY_FILE_MAX = 4 * KEY_MAX_LEN


def _parse_hex(text: bytes, where: str) -> bytes:
    """Decode hex text; the error names where it came from, never the content."""
    try:
        return bytes.fromhex(text.decode('ascii'))
    except (UnicodeDecodeError, ValueError):
        raise ProtocolError('{}: key is not valid hexadecimal (expected {}..{} hex '
                            'digits)'.format(where, 2 * KEY_MIN_LEN, 2 * KEY_MAX_LEN)) from None


def load_key(path: Optional[str], env: Optional[str]) -> bytes:
    """
    Load the link's MAC key from a file or an environment variable (exactly one of them).

    File: if its content, stripped of surrounding whitespace, consists only of hex digits it
    is read as hex (recommended: ``python3 -c 'import secrets; print(secrets.token_hex(32))'``);
    otherwise the file's bytes are the key as is.  Environment variable: hex.  The key must
    be 16..64 bytes.  Error messages name the source and the length, never the key.

    :param path: key file path, or None.
    :param env: name of an environment variable holding the key in hex, or None.
    :returns: the key bytes.
    :raises ProtocolError: (a ValueError) on no/both sources, unreadable file, missing
        variable, bad hex or bad length.
    """
    if (path is None) == (env is None):
        raise ProtocolError('load_key: give exactly one of path or env (got {})'.format(
            'both' if path is not None else 'neither'))
    if path is not None:
        where = 'key file {!r}'.format(path)
        try:
            with open(path, 'rb') as handle:
                content = handle.read(_KEY_FILE_MAX + 1)
        except OSError as err:
            raise ProtocolError('{}: cannot read ({})'.format(
                where, err.strerror or type(err).__name__)) from None
        if len(content) > _KEY_FILE_MAX:
            raise ProtocolError('{}: file is larger than {} bytes, not a key file'.format(
                where, _KEY_FILE_MAX))
        stripped = content.strip()
        if stripped and all(b in _HEX_DIGITS for b in stripped):
            key = _parse_hex(stripped, where)
        else:
            key = content
    else:
        where = 'environment variable {!r}'.format(env)
        value = os.environ.get(env)
        if value is None:
            raise ProtocolError('{} is not set'.format(where))
        key = _parse_hex(value.strip().encode('utf-8', 'replace'), where)
    if not KEY_MIN_LEN <= len(key) <= KEY_MAX_LEN:
        raise ProtocolError('{}: key is {} bytes long, must be {}..{} bytes'.format(
            where, len(key), KEY_MIN_LEN, KEY_MAX_LEN))
    return key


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
    rate).  Over a short window either is more than the 14 bytes/s between the robot's 754
    and the 768 limit.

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
