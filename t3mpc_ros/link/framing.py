"""
Framing of the link (docs/protocol.md sections 2, 3, 9).

CRC-16/CCITT-FALSE, COBS, the delimiters, the byte-stream reader with its buffer cap,
and the 8-bit sequence rule.  No frame layouts and no keys here.
"""

import binascii
from typing import Any, Dict, Iterator, Optional

from t3mpc_ros.link.wire import (CRC_LEN, CRC_STRUCT)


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


def encode_frame(raw_without_crc: bytes) -> bytes:
    """Append the CRC, COBS-encode and add both delimiters: the exact bytes a sender writes."""
    raw = raw_without_crc + CRC_STRUCT.pack(crc16(raw_without_crc))
    return b'\x00' + cobs_encode(raw) + b'\x00'


class Deframer:
    """
    Split a byte stream into CRC-valid payloads: delimiters, COBS, buffer cap, CRC.

    It knows no frame layout: :meth:`_accept` takes each CRC-valid payload (here: as it is;
    :class:`t3mpc_ros.link.codec.FrameReader` parses it).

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

    def feed(self, data: bytes) -> list:
        """Consume bytes; return the well-formed frames they complete, in order."""
        return list(self.frames(data))

    def frames(self, data: bytes) -> Iterator:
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

    def _candidate(self, encoded: bytes) -> Optional[Any]:
        try:
            raw = cobs_decode(encoded)
        except ValueError:
            self.counts['malformed'] += 1
            return None
        if len(raw) < 1 + CRC_LEN:
            self.counts['malformed'] += 1
            return None
        payload, crc = raw[:-CRC_LEN], CRC_STRUCT.unpack(raw[-CRC_LEN:])[0]
        if crc16(payload) != crc:
            self.counts['crc_errors'] += 1
            return None
        return self._accept(payload)

    def _accept(self, payload: bytes):
        """Return what the reader yields for a CRC-valid payload (here: the payload)."""
        return payload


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
