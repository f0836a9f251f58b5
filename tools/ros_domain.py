"""
Give each run its own ROS_DOMAIN_ID: a lock file per domain, held while the run lasts.

A pid-based id (``pid % 100``) lets two concurrent runs collide one time in a hundred, and
two test runs on one domain see each other's topics.  Here a run takes the first domain,
starting at a pid-based offset, whose lock file it can ``flock`` exclusively; the lock goes
with the open file, so it is released when the run ends, however it ends (a crash or
SIGKILL included), and a stale lock file is harmless.  Children inherit the domain through
the environment and share it with their parent, as intended.

Used by ``tools/dev.py`` (run, shell) and ``test/conftest.py`` (one domain per test run).
Runs that do not use it (another ROS 2 system on this machine) are not seen; their usual
domain 0 is never handed out.
"""

import fcntl
import os
from pathlib import Path
import tempfile
from typing import IO, Optional, Tuple

#: Fast DDS's default port mapping allows domain ids 0..232; 0 is left to other ROS systems.
LOW, HIGH = 1, 232


def lock_directory() -> Path:
    """Return the directory of the lock files (shared by every user of this machine's /tmp)."""
    return Path(tempfile.gettempdir()) / 't3mpc_ros-domains'


def acquire(low: int = LOW, high: int = HIGH,
            start: Optional[int] = None) -> Tuple[int, IO[str]]:
    """
    Lock a free domain id in [low, high] and return it with the open lock file.

    Keep the file open as long as the domain is in use (closing it releases the domain).

    :param low: smallest id handed out.
    :param high: largest id handed out.
    :param start: where the search starts (default: the process id), so that concurrent
        runs seldom race for the same lock.
    :raises RuntimeError: when every id in the range is locked by another run.
    """
    directory = lock_directory()
    directory.mkdir(mode=0o777, exist_ok=True)
    span = high - low + 1
    first = (os.getpid() if start is None else start) % span
    for offset in range(span):
        domain = low + (first + offset) % span
        handle = open(directory / '{}.lock'.format(domain), 'a')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:                      # held by another run (BlockingIOError), or no
            handle.close()                   # permission on another user's lock file
            continue
        return domain, handle
    raise RuntimeError('every ROS_DOMAIN_ID in {}..{} is in use by another run (lock files '
                       'in {})'.format(low, high, directory))
