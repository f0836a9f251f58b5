"""
Authentication and keys of the link (docs/protocol.md sections 6, 7.2, 11).

The MAC inputs, per-robot keys, the epoch function, ChaCha20 and the link's derived
keys, the key file format.
"""

import hmac
import os
import stat
import struct
from typing import List, Optional, Tuple

from t3mpc_ros.link.wire import (COUNTER_MAX, DOMAIN_CIPHER, DOMAIN_COMMAND, DOMAIN_EPOCH,
                                 DOMAIN_ROBOT, DOMAIN_ROBOT_KEY, KEY_MAX_LEN, KEY_MIN_LEN, MAC_LEN,
                                 ProtocolError, require_robot_id, require_u, U16, U32)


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
    return DOMAIN_COMMAND + struct.pack('<HIII', robot_id, epoch, counter, echo_tick) + body


def seal_mac_input(robot_id: int, epoch: int, tick: int, bodies: List[bytes],
                   seal_body: bytes, echo_counter: Optional[int] = None) -> bytes:
    """
    Return the MAC input of a SEAL frame.

    'R' || robot_id u16 || epoch || tick (of the seal) || the telemetry bodies of the block
    as sent (encrypted), in tick order (ticks tick-9 .. tick-1; none at tick 0) || the seal's
    own body || (ANNOUNCE page only) the full 32-bit echoed counter.
    """
    message = DOMAIN_ROBOT + struct.pack('<HII', robot_id, epoch, tick) + b''.join(bodies) \
        + seal_body
    if echo_counter is not None:
        message += U32.pack(echo_counter)
    return message


# --------------------------------------------------------------------------------------------
# Per-robot keys, the epoch function, ChaCha20
# --------------------------------------------------------------------------------------------

def robot_key(master: bytes, robot_id: int) -> bytes:
    """
    Derive robot ``robot_id``'s link key from a fleet's master key.

    ``HMAC-SHA256(master, 'I' || robot_id u16)``, 32 bytes: each robot holds only its own key,
    so a robot that is opened up gives away neither the master nor another robot's key.

    :param master: the master key (16..64 bytes, the key file format).
    :param robot_id: 0..65535 (a fleet of N uses 1..N).
    """
    check_key(master, True, 'robot_key')
    return hmac.digest(bytes(master), DOMAIN_ROBOT_KEY + U16.pack(require_robot_id(robot_id)),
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
    check_key(key, True, 'derive_epoch')
    require_u('boot_count', boot_count, 0, COUNTER_MAX)
    require_u('sub', sub, 0, 0xFFFF)
    if not isinstance(entropy, (bytes, bytearray)) or len(entropy) != 8:
        raise ProtocolError('entropy must be 8 bytes, got {!r} of length {}'.format(
            type(entropy).__name__, len(entropy) if hasattr(entropy, '__len__') else '?'))
    message = DOMAIN_EPOCH + struct.pack('<HIH', require_robot_id(robot_id), boot_count,
                                         sub) + bytes(entropy)
    epoch = U32.unpack(hmac.digest(bytes(key), message, 'sha256')[:4])[0]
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
    require_u('counter', counter, 0, _MASK32)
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


def xor(data: bytes, stream: bytes) -> bytes:
    """Return data XOR stream, byte by byte (as long as the shorter of the two)."""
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
        self.k_cmd = hmac.digest(self.mac, DOMAIN_CIPHER + b'C', 'sha256')
        self.k_tlm = hmac.digest(self.mac, DOMAIN_CIPHER + b'T', 'sha256')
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
            nonce = U32.pack(epoch) + bytes(8)
            self._tlm_block = (index, chacha20_block(self.k_tlm, tick >> 3, nonce))
        offset = 8 * (tick & 7)
        return self._tlm_block[1][offset:offset + 8]


def telemetry_cipher(body: bytes, keys: LinkKeys, epoch: int, tick: int) -> bytes:
    """
    Encrypt or decrypt a 10-byte telemetry body: XOR bytes 2..9 with the tick's keystream.

    Header and seq stay in clear.  The same call undoes it.
    """
    return body[:2] + xor(body[2:], keys.telemetry_stream(epoch, tick))


def check_key(key, authenticate, who: str) -> Optional[bytes]:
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


# --------------------------------------------------------------------------------------------
# Key files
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
        # The type is checked before the file is opened for reading (opening a FIFO blocks
        # until a writer comes), and again on the open descriptor (O_NONBLOCK: a FIFO put
        # there in between does not block either).
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise ProtocolError('{}: not a regular file'.format(where))
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, 'O_CLOEXEC', 0))
        with os.fdopen(descriptor, 'rb') as handle:
            mode = os.fstat(handle.fileno()).st_mode
            content = handle.read(_KEY_FILE_MAX + 1) if stat.S_ISREG(mode) else b''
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
