"""
Remove the shared-memory segments of Fast DDS participants that no process holds any more.

Fast DDS's shared-memory transport keeps each participant's segment in
``/dev/shm/fastrtps_<id>``, with a lock file ``fastrtps_<id>_el`` that the owner holds with
``flock`` while it lives.  A participant that does not exit properly (SIGKILL, which the
test suite sends on purpose, or a crash) leaves both behind, and the Fast DDS maintainers
name such leftovers as a cause of hangs and lost messages in later runs (eProsima/Fast-DDS
#1144: "shared-memory is corrupted and the next execution ... can be affected"; their
workaround is to clean /dev/shm).  A segment whose lock file nobody holds is stale: this
module removes it and its lock file.  A segment in use (by this user's or any other run
on the machine) keeps its lock held and is left alone; the port files
(``fastrtps_port<N>``) are not touched.

Used by ``test/conftest.py`` before any participant of a test run exists.
"""

import fcntl
import os
from pathlib import Path
from typing import List

SHM = Path('/dev/shm')
PREFIX = 'fastrtps_'
LOCK_SUFFIX = '_el'


def remove_stale(root: Path = SHM) -> List[str]:
    """
    Remove every stale Fast DDS segment under ``root``; return the names removed.

    :param root: the shared-memory directory (``/dev/shm``; a temporary one in tests).
    """
    removed = []
    try:
        locks = sorted(p for p in root.iterdir()
                       if p.name.startswith(PREFIX) and p.name.endswith(LOCK_SUFFIX)
                       and not p.name.startswith(PREFIX + 'port'))
    except OSError:
        return removed
    for lock in locks:
        try:
            fd = os.open(lock, os.O_RDONLY)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue                   # held: its participant is alive
            segment = lock.with_name(lock.name[:-len(LOCK_SUFFIX)])
            for path in (segment, lock):
                try:
                    path.unlink()
                    removed.append(path.name)
                except OSError:
                    pass
        finally:
            os.close(fd)
    return removed
