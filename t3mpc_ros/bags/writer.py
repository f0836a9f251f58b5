"""Writing a bag with rosbags (no rclpy node): :class:`BagWriter`, durable every flush period."""

import datetime
import os
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

from rclpy.qos import DurabilityPolicy, QoSProfile
from rosbags.interfaces import Qos
from rosbags.rosbag2 import Writer, WriterError
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import get_typestore, Stores

from t3mpc_ros.bags.qos import to_rosbags_qos
from t3mpc_ros.bags.topics import SCENARIO_KEY, SCENARIO_TOPIC, SCENARIO_TYPE

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


BAG_VERSION = 9                 # rosbag2 metadata version of Jazzy


#: rosbags' type definitions for Jazzy: message definitions and RIHS01 hashes for the bag.
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _stamp_name(prefix: str) -> str:
    return '{}_{}'.format(prefix, datetime.datetime.now().strftime('%Y%m%d_%H%M%S_%f'))


class BagWriter:
    """
    Write messages into a fresh recording directory, in parts when split limits are set.

    :param parent: directory under which the recording directory is created (made if
        needed).
    :param storage: ``'mcap'`` or ``'sqlite3'``.
    :param prefix: name prefix of the recording directory.
    :param split_bytes: start a new part when a part would exceed this many message bytes
        (0: never).
    :param split_ns: start a new part when a message is this many ns after the part's
        first one (0: never).
    :param scenario: scenario YAML text stored in every part, or None.
    :param start_ns: time stamp of the scenario message of the first part [ns].
    :raises OSError: when the directory cannot be created.
    """

    def __init__(self, parent: Path, storage: str = 'mcap', prefix: str = 't3mpc',
                 split_bytes: int = 0, split_ns: int = 0, scenario: Optional[str] = None,
                 start_ns: int = 0):
        if storage not in STORAGES:
            raise ValueError('storage {!r} is not one of {}'.format(storage, ', '.join(STORAGES)))
        self.parent = Path(parent)
        self.storage = storage
        self.split_bytes = int(split_bytes)
        self.split_ns = int(split_ns)
        self.scenario = scenario
        self.split = self.split_bytes > 0 or self.split_ns > 0
        self.parts: List[Path] = []
        self.counts: Dict[str, int] = {}        # topic -> messages in the bag, all parts
        self.messages = 0
        self.closed = False
        self._writer: Optional[Writer] = None
        self._connections = {}
        self._part_bytes = 0
        self._part_start: Optional[int] = None
        self._dirty = False
        self.parent.mkdir(parents=True, exist_ok=True)
        stem = _stamp_name(prefix)
        if self.split:
            self.path = self._fresh(lambda p: p.mkdir(), stem)
            self._open_part(start_ns)
        else:
            self.path = self._fresh(self._open_writer, stem)
            self._after_open(start_ns)

    def _fresh(self, create: Callable[[Path], None], stem: str) -> Path:
        """Create the first free ``stem``, ``stem_1``, ... (atomically: mkdir) and return it."""
        for i in range(1000):
            path = self.parent / (stem if i == 0 else '{}_{}'.format(stem, i))
            try:
                create(path)
            except (FileExistsError, WriterError):
                if path.exists():
                    continue
                raise
            return path
        raise FileExistsError('no free name {}_N under {}'.format(stem, self.parent))

    def _open_writer(self, path: Path) -> None:
        writer = Writer(path, version=BAG_VERSION, storage_plugin=STORAGES[self.storage])
        writer.open()           # mkdir: raises WriterError if the path appeared meanwhile
        self._writer = writer
        self.parts.append(path)

    def _open_part(self, start_ns: int) -> None:
        name = '{}_{:04d}'.format(self.path.name, len(self.parts))
        self._open_writer(self.path / name)
        self._after_open(start_ns)

    def _after_open(self, start_ns: int) -> None:
        self._connections = {}
        self._part_bytes = 0
        self._part_start = None
        if self.scenario is not None:
            self._writer.set_custom_data(SCENARIO_KEY, self.scenario)
            qos = to_rosbags_qos(QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
            conn = self._writer.add_connection(SCENARIO_TOPIC, SCENARIO_TYPE,
                                               typestore=TYPESTORE, offered_qos_profiles=[qos])
            text = TYPESTORE.types[SCENARIO_TYPE](data=self.scenario)
            self._writer.write(conn, int(start_ns),
                               bytes(TYPESTORE.serialize_cdr(text, SCENARIO_TYPE)))
            # Counted with the others: the counts are what the bag holds (its metadata's).
            self.counts[SCENARIO_TOPIC] = self.counts.get(SCENARIO_TOPIC, 0) + 1
            self.messages += 1
            self._dirty = True

    @property
    def bag_path(self) -> Path:
        """Return the path to hand to ``report``: the bag, or the folder of its parts."""
        return self.path

    def write(self, topic: str, msgtype: str, data: bytes, timestamp: int,
              offered: Callable[[], Sequence[Qos]] = tuple) -> None:
        """
        Write one serialized message.

        :param topic: topic name.
        :param msgtype: type name (``geometry_msgs/msg/Vector3Stamped``), known to TYPESTORE.
        :param data: CDR bytes (with the 4-byte encapsulation header, as rclpy gives them).
        :param timestamp: bag time stamp [ns].
        :param offered: returns the offered QoS profiles; called when the topic's connection
            is added to the current part (its first message there).
        """
        if self.closed:
            raise WriterError('bag {} is closed'.format(self.path))
        if self.split and self._part_start is not None and (
                (self.split_bytes and self._part_bytes + len(data) > self.split_bytes) or
                (self.split_ns and timestamp - self._part_start >= self.split_ns)):
            self._writer.close()
            self._open_part(timestamp)
        key = (topic, msgtype)
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                               offered_qos_profiles=list(offered()))
            self._connections[key] = conn
        self._writer.write(conn, int(timestamp), data)
        if self._part_start is None:
            self._part_start = int(timestamp)
        self._part_bytes += len(data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.messages += 1
        self._dirty = True

    def flush(self) -> None:
        """
        Make everything written so far durable (what survives a crash).

        rosbags 0.11 has no public flush: for mcap the pending chunk (kept in memory up to
        1 MiB) is closed into the file, which is flushed and fsynced; for sqlite3 the open
        transaction is committed (rosbags commits only on close).
        """
        if self.closed or not self._dirty:
            return
        storage = self._writer.storage
        if isinstance(storage, McapWriter):
            if storage.chunk.msgs:
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        elif isinstance(storage, Sqlite3Writer):
            storage.conn.commit()
        self._dirty = False

    def close(self) -> None:
        """Close the current part (writes its summary and metadata.yaml); idempotent."""
        if self.closed:
            return
        self.closed = True
        writer, self._writer = self._writer, None
        try:
            writer.close()
        except (OSError, WriterError):
            writer.abort()
            raise
