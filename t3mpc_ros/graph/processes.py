"""The graph's child processes: one environment for all of them, supervision, orderly stops."""

import ctypes
import os
from pathlib import Path
import signal
import subprocess
import time
from typing import Dict, List, Optional, Sequence

_PR_SET_PDEATHSIG = 1


def _die_with_parent():
    """In the child: get SIGTERM when bringup dies, whatever the way (no orphans)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def child_env(extra_paths: Sequence[str] = (), **overrides: str) -> Dict[str, str]:
    """
    Return the environment of every child process: this one's, the package importable.

    The one child environment of the package: bringup's nodes, the benchmarks' runs, the
    tests' children and tools/dev.py all take it.  The source tree holding this package
    (when it is one) comes first on PYTHONPATH, so a child runs the same code as its
    parent; ``extra_paths`` follow it, then the inherited entries.

    :param extra_paths: further PYTHONPATH entries (the test directory, for the tests).
    :param overrides: variables set on top.
    """
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent.parent)
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    first = [root] if (Path(root) / 't3mpc_ros').is_dir() else []
    first += [str(p) for p in extra_paths]
    env['PYTHONPATH'] = os.pathsep.join(first + [p for p in paths if p not in first])
    env.update(overrides)
    return env


class Supervisor:
    """Start, watch and stop the child processes."""

    def __init__(self):
        self.children: List[tuple] = []          # (label, Popen)
        self.stopping = False

    def start(self, label: str, cmd: List[str]):
        proc = subprocess.Popen(cmd, env=child_env(), preexec_fn=_die_with_parent)
        self.children.append((label, proc))

    def exit_code(self, label: str) -> Optional[int]:
        """Return the exit code of the child ``label`` (None: not started or still running)."""
        for name, proc in self.children:
            if name == label:
                return proc.poll()
        return None

    def failed(self) -> Optional[str]:
        """Return a message naming the first child that exited on its own, or None."""
        for label, proc in self.children:
            code = proc.poll()
            if code is not None and not self.stopping:
                return 'node {} (pid {}) exited with code {}'.format(label, proc.pid, code)
        return None

    def stop(self):
        """SIGINT every child, then SIGTERM, then SIGKILL stragglers; wait for all."""
        self.stopping = True
        for sig, grace in ((signal.SIGINT, STOP_GRACE), (signal.SIGTERM, STOP_GRACE),
                           (signal.SIGKILL, 1.0)):
            alive = [p for _, p in self.children if p.poll() is None]
            if not alive:
                return
            for proc in alive:
                proc.send_signal(sig)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)


STOP_GRACE = 5.0          # [s] after SIGINT before SIGTERM, and again before SIGKILL
