"""
Counters and their store.

The robot's STATUS counters extended on the laptop (docs/protocol.md section 10), and
the laptop's persisted command-counter high-water mark (section 9).
"""

import os
from typing import Dict, Optional

from t3mpc_ros.link.bridge import StatusPage
from t3mpc_ros.link.wire import (COUNTER_MAX, STATUS_FIELDS)


class RobotCounters:
    """
    Totals of the robot's counters, extended from the wrapped values of its STATUS pages.

    Counters count from 0 in each robot epoch.  Per field, the increment since the previous
    verified page of the same epoch is ``(new - old) mod 2**width``, exact while fewer than
    2**(width - 1) increments pass between two (one page every 1.2 s: 32768 for u16 fields
    is far above what the radio can deliver; the u8 fields, gaps, watchdog stops and
    fail-safe trips, are bounded by the 50 Hz commands).  The first page of a new epoch
    counts its values as they are.
    """

    def __init__(self):
        """Start with no page seen."""
        self._epoch: Optional[int] = None
        self._last: Dict[str, int] = {}
        self._totals = {name: 0 for name, _ in STATUS_FIELDS}
        self.pages = 0
        self.epochs = 0

    @property
    def totals(self) -> Optional[Dict[str, int]]:
        """Return the totals over all epochs seen, or None before the first page."""
        return None if self._epoch is None else dict(self._totals)

    def update(self, page: StatusPage) -> Dict[str, int]:
        """Take one verified page; return the increments of its counters."""
        if page.epoch != self._epoch:
            self._epoch = page.epoch
            self._last = {}
            self.epochs += 1
        increments = {}
        widths = dict(STATUS_FIELDS)
        for name, value in page.values.items():
            old = self._last.get(name)
            increments[name] = value if old is None else (value - old) & (
                (1 << widths[name]) - 1)
            self._totals[name] += increments[name]
            self._last[name] = value
        self.pages += 1
        return increments


#: Counters reserved per write of counter_file (60 s at 50 Hz).
COUNTER_RESERVE = 3000


class CounterStore:
    """
    Persist the command counter's high-water mark H: every counter <= H may have been used.

    On start the bridge resumes after H.  Before a counter above the stored mark is used,
    :meth:`before_use` writes a new mark ``reserve`` counters ahead: to a temporary file,
    fsynced, renamed over the file, and the directory fsynced, so that a power loss cannot
    roll the mark back.  A crash loses at most the unused rest of a reservation, never
    reuses a counter.  A failed write raises, and the counter is not used.

    :param path: the file (one decimal integer).
    :param reserve: counters reserved per write.
    :param create: create a missing file at 0 (the first use of a key); otherwise a missing
        file is an error, since it cannot be told from a lost one.
    :raises ValueError: if the file is missing (without ``create``) or holds something else.
    :raises OSError: if the first reservation cannot be written.
    """

    def __init__(self, path: str, reserve: int = COUNTER_RESERVE, create: bool = False):
        self.path = path
        self.reserve = reserve
        try:
            with open(path, 'r', encoding='ascii') as handle:
                text = handle.read(64).strip()
        except FileNotFoundError:
            if not create:
                raise ValueError(
                    'counter_file {!r} does not exist: without it a counter could be reused; '
                    'set counter_file_init: true to create it (only the first time a key is '
                    'used)'.format(path)) from None
            text = '0'
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError('counter_file {!r}: cannot read ({})'.format(
                path, getattr(err, 'strerror', None) or type(err).__name__)) from None
        if not text.isdigit() or int(text) >= COUNTER_MAX:
            raise ValueError('counter_file {!r}: must hold one integer in [0, {}) '
                             '(the highest counter that may have been used)'.format(
                                 path, COUNTER_MAX))
        self.start = int(text)
        self.mark = self.start
        self.write(self.start + self.reserve)

    def write(self, mark: int) -> None:
        """Persist ``mark`` (file and directory fsynced); raises OSError on failure."""
        mark = min(mark, COUNTER_MAX - 1)
        temporary = '{}.tmp'.format(self.path)
        with open(temporary, 'w', encoding='ascii') as handle:
            handle.write('{}\n'.format(mark))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, self.path)
        directory = os.open(os.path.dirname(os.path.abspath(self.path)), os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)
        self.mark = mark

    def before_use(self, counter: int) -> None:
        """Make sure ``counter`` is below the stored mark (write a new one if it is not)."""
        if counter > self.mark:
            self.write(counter + self.reserve)
