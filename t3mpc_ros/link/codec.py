"""
The codec of the link (docs/protocol.md section 5).

Stateless frame builders for both ends (and the golden vectors), the parsed frame
types, and the reader that yields them.
"""

import dataclasses
import math
from typing import Dict, List, Optional, Tuple, Union

from t3mpc_ros.link.auth import (check_key, command_mac_input, LinkKeys, mac4, seal_mac_input,
                                 telemetry_cipher, xor)
from t3mpc_ros.link.framing import (Deframer, encode_frame)
from t3mpc_ros.link.wire import (ANNOUNCE_STRUCT, BLOCK_FRAMES, CMD_BODY, CMD_BODY_HEAD,
                                 CMD_OMEGA_SCALE, CMD_SYNC_BODY, CMD_SYNC_HEAD, CMD_V_SCALE,
                                 CommandKind, COUNTER_MAX, FLAG_AUTH, FLAG_FAILSAFE, FLAG_HELLO,
                                 FLAG_SATURATED, FLAG_STOP, FLAG_SYNC, FrameType, header_byte,
                                 INT16_LIMIT, INT8_LIMIT, MAC_LEN, NIBBLE, PAGE_MASK, PAGE_STRUCT,
                                 ProtocolError, require_finite, require_robot_id, require_u,
                                 RESERVED_TLM, SEAL_BODY, STATUS_PAGES, TICK_LIMIT, TLM_BODY,
                                 TLM_OMEGA_SCALE, TLM_POS_SCALE, TLM_THETA_SCALE, TLM_V_SCALE,
                                 to_fixed, TYPE_SHIFT, VALUES, VERSION, VERSION_SHIFT)


def command_codes(v: float, omega: float, stop: bool) -> Tuple[int, int]:
    """Return the int16 wire codes of (v, omega); (0, 0) when stop is set."""
    v = require_finite('v', v)
    omega = require_finite('omega', omega)
    if stop:
        return 0, 0
    return (to_fixed(v, CMD_V_SCALE, INT16_LIMIT)[0],
            to_fixed(omega, CMD_OMEGA_SCALE, INT16_LIMIT)[0])


def command_frame(kind: CommandKind, v: float, omega: float, *, counter: int,
                  key: Union[None, bytes, LinkKeys] = None, epoch: int = 0,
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
    require_u('counter', counter, 1, COUNTER_MAX)
    if kind == CommandKind.HELLO:
        stop, v, omega, epoch, echo_tick = True, 0.0, 0.0, 0, 0
    v_code, w_code = command_codes(v, omega, stop)
    stop_flag = FLAG_STOP if stop else 0
    if kind == CommandKind.PLAIN:
        return encode_frame(CMD_BODY.pack(header_byte(FrameType.COMMAND, stop_flag),
                                          counter & 0xFF, v_code, w_code))
    if key is None:
        raise ProtocolError('{} command frames are authenticated: key required'.format(
            kind.value))
    keys = key if isinstance(key, LinkKeys) else LinkKeys(check_key(key, True, 'command'))
    require_robot_id(robot_id)
    if kind != CommandKind.HELLO:
        require_u('epoch', epoch, 1, COUNTER_MAX)
        require_u('echo_tick', echo_tick, 0, TICK_LIMIT - 1)
    ce = (counter & NIBBLE) << 4 | (echo_tick & NIBBLE)
    values = VALUES.pack(v_code, w_code)
    if kind != CommandKind.HELLO:
        values = xor(values, keys.command_stream(counter))
    if kind == CommandKind.NORMAL:
        body = CMD_BODY_HEAD.pack(header_byte(FrameType.COMMAND, FLAG_AUTH | stop_flag), ce)
    else:
        flags = FLAG_AUTH | stop_flag | FLAG_SYNC | (FLAG_HELLO if kind == CommandKind.HELLO
                                                     else 0)
        body = CMD_SYNC_HEAD.pack(header_byte(FrameType.COMMAND, flags), counter, ce)
    body += values
    return encode_frame(body + mac4(keys.mac, command_mac_input(robot_id, epoch, counter,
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
    require_u('seq', seq, 0, 0xFF)
    x, y, theta = require_finite('x', x), require_finite('y', y), require_finite('theta', theta)
    v, omega = require_finite('v', v), require_finite('omega', omega)
    x_code, sat_x = to_fixed(x, TLM_POS_SCALE, INT16_LIMIT)
    y_code, sat_y = to_fixed(y, TLM_POS_SCALE, INT16_LIMIT)
    # remainder() is exact and lands in [-pi, pi]; 1000 * pi rounds to 3142 < 32767.
    t_code, _ = to_fixed(math.remainder(theta, 2.0 * math.pi), TLM_THETA_SCALE, INT16_LIMIT)
    v_code, sat_v = to_fixed(v, TLM_V_SCALE, INT8_LIMIT)
    w_code, sat_w = to_fixed(omega, TLM_OMEGA_SCALE, INT8_LIMIT)
    flags = FLAG_SATURATED if (sat_x or sat_y or sat_v or sat_w) else 0
    return TLM_BODY.pack(header_byte(FrameType.TELEMETRY, flags), seq, x_code, y_code, t_code,
                         v_code, w_code)


def telemetry_frame(seq: int, x: float, y: float, theta: float, v: float, omega: float, *,
                    key: Union[None, bytes, LinkKeys] = None, epoch: int = 0,
                    tick: Optional[int] = None) -> bytes:
    """
    Build one TELEMETRY frame as written to the wire (see :func:`telemetry_body`).

    Without ``key`` the body is sent in clear (an unauthenticated link); with it, bytes 2..9
    are encrypted for ``epoch`` and the full ``tick`` (whose low byte must be ``seq``).
    """
    body = telemetry_body(seq, x, y, theta, v, omega)
    if key is None:
        return encode_frame(body)
    keys = key if isinstance(key, LinkKeys) else LinkKeys(check_key(key, True, 'telemetry'))
    require_u('epoch', epoch, 1, COUNTER_MAX)
    require_u('tick', tick, 0, TICK_LIMIT - 1)
    if tick & 0xFF != seq:
        raise ProtocolError('tick = {} does not end in seq = {}'.format(tick, seq))
    return encode_frame(telemetry_cipher(body, keys, epoch, tick))


def status_payload(page: int, counters: Dict[str, int]) -> bytes:
    """
    Return the 7-byte payload of STATUS page 1..4: its counters, bit-inverted.

    Each counter is sent as ``~count mod 2**width``: small counts, the common case, then hold
    no zero byte (3 is FC FF, not 03 00), which keeps the frame clear of COBS re-framing.
    """
    fields = STATUS_PAGES[page - 1]
    return PAGE_STRUCT.pack(*(~counters.get(name, 0) & ((1 << width) - 1)
                              for name, width in fields))


def announce_payload(epoch: int, tick: int, echo_counter: int) -> bytes:
    """Return the 7-byte payload of an ANNOUNCE page: epoch, tick bits 8..23, echo's low byte."""
    return ANNOUNCE_STRUCT.pack(epoch, (tick >> 8) & 0xFFFF, echo_counter & 0xFF)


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
    require_u('tick', tick, 0, TICK_LIMIT - 1)
    if tick % BLOCK_FRAMES:
        raise ProtocolError('tick = {} is not a seal tick (a multiple of 10)'.format(tick))
    if len(payload) != 7 or len(bodies) != (BLOCK_FRAMES - 1 if tick else 0):
        raise ProtocolError('a seal needs a 7-byte payload and the 9 telemetry bodies of '
                            'its block (none at tick 0)')
    page = seal_page(tick)
    header = header_byte(FrameType.SEAL, page | (FLAG_FAILSAFE if failsafe else 0))
    body = SEAL_BODY.pack(header, tick & 0xFF, payload)
    if key is None:
        return encode_frame(body + bytes(MAC_LEN))
    key = key.mac if isinstance(key, LinkKeys) else key
    message = seal_mac_input(require_robot_id(robot_id), epoch, tick, bodies, body,
                             echo_counter if page == 0 else None)
    return encode_frame(body + mac4(key, message))


# --------------------------------------------------------------------------------------------
# Parsed frames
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
    if header >> VERSION_SHIFT != VERSION:
        return None
    frame_type = (header >> TYPE_SHIFT) & 0x03
    flags = header & 0x0F
    if frame_type == FrameType.COMMAND:
        return _parse_command(flags, payload)
    if frame_type == FrameType.TELEMETRY:
        if flags & RESERVED_TLM or len(payload) != TLM_BODY.size:
            return None
        _, seq, x, y, theta, v, omega = TLM_BODY.unpack(payload)
        return TelemetryFrame(seq=seq, x=x / TLM_POS_SCALE, y=y / TLM_POS_SCALE,
                              theta=theta / TLM_THETA_SCALE, v=v / TLM_V_SCALE,
                              omega=omega / TLM_OMEGA_SCALE,
                              saturated=bool(flags & FLAG_SATURATED), body=bytes(payload))
    if frame_type == FrameType.SEAL:
        page = flags & PAGE_MASK
        if page > len(STATUS_PAGES) or len(payload) != SEAL_BODY.size + MAC_LEN:
            return None
        body = bytes(payload[:SEAL_BODY.size])
        _, seq, page_bytes = SEAL_BODY.unpack(body)
        return SealWire(seq=seq, page=page, failsafe=bool(flags & FLAG_FAILSAFE),
                        payload=page_bytes, body=body, mac=bytes(payload[SEAL_BODY.size:]))
    return None


def _parse_command(flags: int, payload: bytes) -> Optional[CommandWire]:
    auth, stop = bool(flags & FLAG_AUTH), bool(flags & FLAG_STOP)
    sync, hello = bool(flags & FLAG_SYNC), bool(flags & FLAG_HELLO)
    if not auth:
        if sync or hello or len(payload) != CMD_BODY.size:
            return None
        _, seq, v, omega = CMD_BODY.unpack(payload)
        kind, counter, nibble, echo, body, tag = CommandKind.PLAIN, None, seq, 0, payload, b''
    elif sync:
        if len(payload) != CMD_SYNC_BODY.size + MAC_LEN or (hello and not stop):
            return None
        body, tag = payload[:CMD_SYNC_BODY.size], payload[CMD_SYNC_BODY.size:]
        _, counter, ce, v, omega = CMD_SYNC_BODY.unpack(body)
        nibble, echo = ce >> 4, ce & NIBBLE
        kind = CommandKind.HELLO if hello else CommandKind.SYNC
        # The SYNC frame repeats the counter's low nibble; HELLO echoes nothing.
        if nibble != counter & NIBBLE or counter == 0 or (hello and (echo or v or omega)):
            return None
    else:
        if hello or len(payload) != CMD_BODY.size + MAC_LEN:
            return None
        body, tag = payload[:CMD_BODY.size], payload[CMD_BODY.size:]
        _, ce, v, omega = CMD_BODY.unpack(body)
        kind, counter, nibble, echo = CommandKind.NORMAL, None, ce >> 4, ce & NIBBLE
    if stop and not auth:
        v, omega = 0, 0     # a receiver applies zero whatever the fields hold
    return CommandWire(kind=kind, stop=stop, counter=counter, nibble=nibble, echo=echo,
                       v_code=v, omega_code=omega, body=bytes(body), mac=bytes(tag),
                       values=bytes(body[-VALUES.size:]))


class FrameReader(Deframer):
    """
    Split a byte stream into well-formed frames: :class:`Deframer` and :func:`parse_payload`.

    Never raises on input bytes and keeps at most ``buffer_cap`` bytes.  Counts ``crc_errors``
    (COBS-valid candidates with a wrong CRC), ``malformed`` (bad COBS, too short, over-long
    runs, and what :func:`parse_payload` rejects) and ``overruns`` in :attr:`counts`; yields
    :class:`CommandWire`, :class:`TelemetryFrame` and :class:`SealWire`.
    """

    def _accept(self, payload: bytes) -> Optional[WireFrame]:
        frame = parse_payload(payload)
        if frame is None:
            self.counts['malformed'] += 1
        return frame
