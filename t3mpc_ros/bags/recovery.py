"""
Recovering a bag that was not closed: every complete MCAP chunk or committed sqlite3 row.

What a crash leaves and how ``recorder --recover`` is used: :mod:`t3mpc_ros.nodes.recorder`.
"""

from pathlib import Path
import shutil
import sqlite3
import struct
import tempfile
from typing import Iterator, Optional, Tuple

from rosbags.rosbag2 import Writer
from rosbags.rosbag2.metadata import parse_qos

from t3mpc_ros.bags.writer import BAG_VERSION, STORAGES, TYPESTORE

RECOVERED_SUFFIX = '_recovered'


class RecoveryError(Exception):
    """The path is not an unfinished bag, or its data cannot be read."""


_MCAP_MAGIC = b'\x89MCAP0\r\n'


def _str(buf: bytes, pos: int) -> Tuple[str, int]:
    (size,) = struct.unpack_from('<I', buf, pos)
    return buf[pos + 4:pos + 4 + size].decode('utf-8'), pos + 4 + size


def _records(buf: bytes, pos: int) -> Iterator[Tuple[int, bytes]]:
    """Yield (opcode, body) of the complete MCAP records from pos; stop at a cut one."""
    while pos + 9 <= len(buf):
        opcode = buf[pos]
        (size,) = struct.unpack_from('<Q', buf, pos + 1)
        end = pos + 9 + size
        if end > len(buf):
            return              # the crash cut this record
        yield opcode, buf[pos + 9:end]
        pos = end


def _mcap_messages(path: Path):
    """
    Yield ('schema'|'channel'|'message', ...) items of the complete records of a .mcap.

    Handles what rosbags' writer writes: schema, channel and message records inside
    uncompressed chunks (and, for robustness, at the top level); stops at the footer or at
    the first incomplete record.
    """
    buf = path.read_bytes()
    if not buf.startswith(_MCAP_MAGIC):
        raise RecoveryError('{} is not an MCAP file (bad magic)'.format(path))

    def inner(records):
        for opcode, body in records:
            if opcode == 0x03:                  # schema: id, name, encoding, data
                (sid,) = struct.unpack_from('<H', body, 0)
                name, pos = _str(body, 2)
                _, pos = _str(body, pos)
                yield 'schema', sid, name
            elif opcode == 0x04:                # channel: id, schema id, topic, enc, meta
                cid, sid = struct.unpack_from('<HH', body, 0)
                topic, pos = _str(body, 4)
                _, pos = _str(body, pos)
                (size,) = struct.unpack_from('<I', body, pos)
                meta, end, pos = {}, pos + 4 + size, pos + 4
                while pos < end:
                    key, pos = _str(body, pos)
                    meta[key], pos = _str(body, pos)
                yield 'channel', cid, sid, topic, meta.get('offered_qos_profiles', '')
            elif opcode == 0x05:                # message: channel, sequence, log time, ...
                cid, _, log_time, _ = struct.unpack_from('<HIQQ', body, 0)
                yield 'message', cid, log_time, body[22:]
            elif opcode == 0x06:                # chunk
                pos = 28
                compression, pos = _str(body, pos)
                (size,) = struct.unpack_from('<Q', body, pos)
                if compression:
                    raise RecoveryError('{}: compressed chunks ({}) are not supported'.format(
                        path, compression))
                data = body[pos + 8:pos + 8 + size]
                yield from inner(_records(data, 0))
            elif opcode in (0x02, 0x0F):        # footer / data end: the file was closed
                return

    yield from inner(_records(buf, len(_MCAP_MAGIC)))


def _read_mcap(path: Path):
    schemas, channels = {}, {}
    for item in _mcap_messages(path):
        if item[0] == 'schema':
            schemas[item[1]] = item[2]
        elif item[0] == 'channel':
            _, cid, sid, topic, qos = item
            channels[cid] = (topic, schemas.get(sid, ''), qos)
        elif item[1] in channels:
            topic, msgtype, qos = channels[item[1]]
            yield topic, msgtype, qos, item[2], item[3]


def _read_sqlite(path: Path):
    # Open a copy: the crash left a hot rollback journal; sqlite rolls the uncommitted
    # transaction back on open, which needs write access, and the original stays as it is.
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        shutil.copy2(path, copy)
        journal = path.with_name(path.name + '-journal')
        if journal.exists():
            shutil.copy2(journal, copy.with_name(copy.name + '-journal'))
        conn = sqlite3.connect(str(copy))
        try:
            topics = {row[0]: row[1:] for row in conn.execute(
                'SELECT id, name, type, offered_qos_profiles FROM topics')}
            for topic_id, stamp, data in conn.execute(
                    'SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                if topic_id in topics:
                    name, msgtype, qos = topics[topic_id]
                    yield name, msgtype, qos, int(stamp), bytes(data)
        finally:
            conn.close()


def _storage_file(path: Path) -> Path:
    if not path.is_dir():
        raise RecoveryError('{} is not a directory'.format(path))
    if (path / 'metadata.yaml').exists():
        raise RecoveryError('{} has a metadata.yaml: it was closed and needs no '
                            'recovery'.format(path))
    files = sorted(path.glob('*.mcap')) + sorted(path.glob('*.db3'))
    if len(files) != 1:
        raise RecoveryError('{} holds {} .mcap/.db3 files; expected the one a recorder '
                            'writes'.format(path, len(files)))
    return files[0]


def read_unfinished(path) -> Iterator[Tuple[str, str, str, int, bytes]]:
    """
    Yield the recoverable messages of an unfinished bag, in the order they were written.

    :param path: the bag directory left by a crashed recorder (no metadata.yaml).
    :returns: iterator of (topic, type, offered QoS YAML, stamp [ns], CDR bytes).
    :raises RecoveryError: not an unfinished bag.
    """
    source = _storage_file(Path(path))
    reader = _read_mcap if source.suffix == '.mcap' else _read_sqlite
    yield from reader(source)


def recover(path, out: Optional[Path] = None) -> Tuple[Path, int]:
    """
    Rewrite an unfinished bag (no metadata.yaml) into a new complete bag.

    :param path: the bag directory left by a crashed recorder (holding ``NAME.mcap`` or
        ``NAME.db3``).
    :param out: the new bag directory (default ``PATH_recovered``); must not exist.
    :returns: (new bag path, number of messages recovered).
    :raises RecoveryError: not an unfinished bag, nothing readable, or ``out`` exists.
    """
    path = Path(path)
    source = _storage_file(path)
    out = Path(out) if out is not None else path.with_name(path.name + RECOVERED_SUFFIX)
    if out.exists():
        raise RecoveryError('{} exists already; remove it or choose another --out'.format(out))
    storage = 'mcap' if source.suffix == '.mcap' else 'sqlite3'
    writer = Writer(out, version=BAG_VERSION, storage_plugin=STORAGES[storage])
    count = 0
    try:
        writer.open()
        connections = {}
        for topic, msgtype, qos, stamp, data in read_unfinished(path):
            key = (topic, msgtype)
            if key not in connections:
                if msgtype not in TYPESTORE.fielddefs:
                    connections[key] = None
                else:
                    connections[key] = writer.add_connection(
                        topic, msgtype, typestore=TYPESTORE,
                        offered_qos_profiles=parse_qos(qos) if qos else [])
            if connections[key] is not None:
                writer.write(connections[key], stamp, data)
                count += 1
        writer.close()
    except (struct.error, UnicodeDecodeError, sqlite3.Error, RecoveryError) as err:
        _discard(writer, out)
        if isinstance(err, RecoveryError):
            raise
        raise RecoveryError('{}: unreadable data: {}'.format(source, err)) from None
    except BaseException:
        _discard(writer, out)
        raise
    return out, count


def _discard(writer: Writer, out: Path) -> None:
    """Abort a recovery and remove its output (created by it: it did not exist before)."""
    writer.abort()
    shutil.rmtree(out, ignore_errors=True)
