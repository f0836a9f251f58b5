"""
Give each run its own ROS_DOMAIN_ID: a lock file per domain, held while the run lasts.

A pid-based id (``pid % 100``) lets two concurrent runs collide one time in a hundred, and
two test runs on one domain see each other's topics.  Here a run takes the first domain,
starting at a pid-based offset, whose lock file it can ``flock`` exclusively; the lock goes
with the open file, so it is released when the run ends, however it ends (a crash or
SIGKILL included), and a stale lock file is harmless.  Children inherit the domain through
the environment and share it with their parent, as intended.

Ids are 1..101: on Linux, domains above 101 put DDS ports into the ephemeral port range
(32768-60999), where they can clash with ports the OS hands out (ROS 2, "The ROS_DOMAIN_ID");
0 is left to other ROS 2 systems on the machine.  The lock files live in
``$TMPDIR/t3mpc_ros-domains`` (sticky and writable by all, so that runs of different users
see each other's locks); if that directory cannot be used, a per-user directory is used and
only this user's runs are kept apart.

Used by ``tools/dev.py`` (run, shell) and ``test/conftest.py`` (one domain per test run).
"""

import fcntl
import os
from pathlib import Path
import tempfile
from typing import Optional, Tuple

LOW, HIGH = 1, 101


def lock_directories() -> Tuple[Path, Path]:
    """Return the shared lock directory and the per-user fallback."""
    base = Path(tempfile.gettempdir())
    return base / 't3mpc_ros-domains', base / 't3mpc_ros-domains-{}'.format(os.getuid())


def _usable(directory: Path, shared: bool) -> bool:
    """Create the directory if needed; return whether this user can create files in it."""
    try:
        directory.mkdir(exist_ok=True)
        if shared:
            try:
                os.chmod(directory, 0o1777)     # the umask cut the mode down: all may lock
            except PermissionError:
                pass                            # another user's directory: as it is
    except OSError:                             # e.g. a file of that name
        return False
    return directory.is_dir() and os.access(directory, os.W_OK | os.X_OK)


def _try_lock(path: Path) -> Optional[int]:
    """Return an open descriptor holding an exclusive lock on path, or None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)
    except OSError:                             # another user's file we may not open
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:                             # held by another run
        os.close(fd)
        return None
    return fd


def acquire(low: int = LOW, high: int = HIGH, start: Optional[int] = None) -> Tuple[int, int]:
    """
    Lock a free domain id in [low, high] and return it with the lock's file descriptor.

    Keep the descriptor open as long as the domain is in use (``os.close`` releases it).

    :param low: smallest id handed out.
    :param high: largest id handed out.
    :param start: where the search starts (default: the process id), so that concurrent
        runs seldom race for the same lock.
    :raises RuntimeError: when every id in the range is locked by another run, or no lock
        directory can be used.
    """
    shared, private = lock_directories()
    directory = shared if _usable(shared, True) else private
    if directory is private and not _usable(private, False):
        raise RuntimeError('cannot create lock files for ROS_DOMAIN_ID in {} or {}'.format(
            shared, private))
    span = high - low + 1
    first = (os.getpid() if start is None else start) % span
    for offset in range(span):
        domain = low + (first + offset) % span
        fd = _try_lock(directory / '{}.lock'.format(domain))
        if fd is not None:
            return domain, fd
    raise RuntimeError('every ROS_DOMAIN_ID in {}..{} is in use by another run (lock files '
                       'in {})'.format(low, high, directory))
