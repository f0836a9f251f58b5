"""
What /proc says of a process: CPU time, start time, children, resident size, command line.

And each node's share of a core over a run (:class:`CpuMeter`).  The one place that reads
/proc (bringup and the benchmarks).
"""

import os
from pathlib import Path
import time
from typing import Dict, List, Optional

from t3mpc_ros.graph.processes import Supervisor


def _stat_fields(pid) -> Optional[List[str]]:
    """Return the fields of /proc/PID/stat after the command name (field 3 of stat(5) on)."""
    try:
        with open('/proc/{}/stat'.format(pid), 'r', encoding='ascii') as handle:
            return handle.read().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None


def process_cpu_seconds(pid: int) -> Optional[float]:
    """Return the CPU time (user + system) process ``pid`` used so far [s], from /proc."""
    fields = _stat_fields(pid)
    if fields is None:
        return None
    # utime is field 14 of stat(5), stime 15.
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def child_pids(pid: int) -> List[int]:
    """Return the pids of the direct children of pid (every thread's children)."""
    found: List[int] = []
    try:
        tasks = list(Path('/proc/{}/task'.format(pid)).iterdir())
    except OSError:
        return found
    for task in tasks:
        try:
            found += [int(p) for p in (task / 'children').read_text().split()]
        except OSError:
            continue
    return found


def rss_kib(pid) -> Optional[int]:
    """Return the resident size of a process [KiB] (VmRSS of /proc/PID/status), or None."""
    try:
        with open('/proc/{}/status'.format(pid), 'r', encoding='ascii') as handle:
            for line in handle:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def command_line(pid: int) -> Optional[List[str]]:
    """Return the argv of a process (/proc/PID/cmdline), or None if it cannot be read."""
    try:
        return Path('/proc/{}/cmdline'.format(pid)).read_bytes().decode().split('\0')
    except (OSError, UnicodeDecodeError):
        return None


class CpuMeter:
    """
    CPU used by the node processes over the measured window of a real-time run.

    The window opens when every patrol has started (start-up and imports are not counted)
    and closes when the run is complete.  Per child process (label ``<ns>/<node>``) the
    share of one core; with ``--single-process`` the whole bringup process (the monitor
    included), shared equally among the robots.

    :param supervisor: the node processes' :class:`Supervisor`.
    :param single: the nodes run in this process.
    """

    def __init__(self, supervisor: 'Supervisor', single: bool):
        self.supervisor = supervisor
        self.single = single
        self.started = None
        self._first: Dict[str, float] = {}
        self.shares: Dict[str, float] = {}

    def _sample(self) -> Dict[str, float]:
        if self.single:
            return {'': time.process_time()}
        # This process too (bringup's monitor takes every message of every robot): reported
        # apart (``monitor``), never in a robot's share.
        found = {MONITOR_LABEL: time.process_time()}
        for label, proc in self.supervisor.children:
            seconds = process_cpu_seconds(proc.pid)
            if seconds is not None:
                found[label] = seconds
        return found

    def start(self) -> None:
        """Open the window."""
        self.started = time.monotonic()
        self._first = self._sample()

    def stop(self) -> None:
        """Close the window and keep each process's share of one core."""
        if self.started is None or self.shares:
            return
        wall = time.monotonic() - self.started
        last = self._sample()
        self.shares = {label: (last[label] - self._first[label]) / wall
                       for label in last if label in self._first and wall > 0.0}

    def share(self, ns: str, robots: int) -> Optional[dict]:
        """
        Return {'per_node': {node: share}, 'total': share, ...} of one robot, or None.

        ``monitor``: the share of bringup's own process (its monitor), for the whole run
        (all robots), except with ``--single-process`` (the nodes are in it too).
        """
        found = self._share(ns, robots)
        if found is not None and MONITOR_LABEL in self.shares:
            found['monitor'] = round(self.shares[MONITOR_LABEL], 4)
        return found

    def _share(self, ns: str, robots: int) -> Optional[dict]:
        if not self.shares:
            return None
        if self.single:
            return {'per_node': {}, 'total': round(self.shares[''] / robots, 4),
                    'scope': 'single process / robots'}
        if any(label.startswith(FLEET_PREFIX) for label in self.shares):
            mine = {label[len(FLEET_PREFIX):]: round(value / robots, 4)
                    for label, value in self.shares.items()
                    if label.startswith(FLEET_PREFIX)}
            return {'per_node': mine, 'total': round(sum(mine.values()), 4),
                    'scope': 'per-kind processes / robots'}
        if ROBOT_PREFIX + ns in self.shares:
            return {'per_node': {}, 'total': round(self.shares[ROBOT_PREFIX + ns], 4),
                    'scope': 'robot process'}
        prefix = '{}/'.format(ns)
        mine = {label[len(prefix):]: round(value, 4) for label, value in self.shares.items()
                if label.startswith(prefix) and '/' not in label[len(prefix):]}
        return {'per_node': mine, 'total': round(sum(mine.values()), 4),
                'scope': 'node processes'}


def since_process_start() -> Optional[float]:
    """Return the wall seconds since this process started (interpreter start-up included)."""
    fields = _stat_fields('self')
    if fields is None:
        return None
    # starttime is field 22 of stat(5), in clock ticks since boot.
    return time.clock_gettime(time.CLOCK_BOOTTIME) - int(fields[19]) / os.sysconf('SC_CLK_TCK')


FLEET_PREFIX = 'fleet/'   # --per-kind: the label of the process hosting one node kind


ROBOT_PREFIX = 'robot:'   # --per-robot: the label of the process hosting one robot's nodes


MONITOR_LABEL = '@bringup'  # CpuMeter: this process (the monitor), apart from the robots
