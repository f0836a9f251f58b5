"""
Sample pairing: one robot's messages, as they come, paired into the samples of its run.

The one implementation that bringup's monitors (:mod:`t3mpc_ros.graph.monitors`, live) and
``report`` (:mod:`t3mpc_ros.bags.report`, a bag in its order) feed, so that both build the
same samples from the same messages.  ROS-free: stamps are integer nanoseconds, times
float seconds, values plain numbers and arrays.  Samples are handed on as they are final
(:meth:`take`) and forgotten, so that what a pairing keeps stays bounded over any duration
(:meth:`retained`).

Lockstep (:class:`LockstepPairing`): sample k holds the messages of index k = round(t / T)
(header stamps; ``estimate`` and ``truth`` carry k); it is final when every topic has one.

Real time (:class:`RealtimePairing`): the run is the patrol, from the reference's t_0 (the
first preview with k >= 1: t_0 = t_k - k T), and its samples are the states stamped
t >= t_0, in order.  Sample j pairs state j with the input the robot got after it, the
estimate and the truth carrying its stamp, and the reference at its time, interpolated
between the reference samples around it (the plant's clock and the reference's grid are
independent).  The input is the one the plant reports having integrated, in the truth of
the next state (a late command, a watchdog stop and the plant's own timeout zero are what
they were); without it (the radio path), the command stamped like state j, else the one
before.  The state before the first of the patrol is sample -1 (the robot is already moving
then): the rates of sample 0 are taken from its input.  A sample is final once everything
it pairs is in (its command, estimate and truth, the next state and its truth, a reference
after it), or :data:`WINDOW` states later with what came (a lost or very late message; a
command not in by then counts as missed).
"""

import bisect
from collections import deque
from dataclasses import dataclass
import math
from typing import Any, Deque, Dict, List, Optional

import numpy as np

from t3mpc_ros.core.mpc import command_to_chained

#: States after an unfinished sample at which it is closed with what came (real time):
#: at 50 Hz, a message 1 s later than its state's successors counts as lost.
WINDOW = 50


#: Estimates and truths carry t as float64 seconds (resolution ~0.4 us today): they are
#: keyed to 10 us, and looked up at the state's key and its neighbours.
PAIR_SEC = 1e-5


NAMES = ('state', 'reference', 'control', 'estimate', 'truth')


@dataclass
class Sample:
    """
    One paired sample: sample index j (-1: the one before the run) and what it pairs.

    :ivar z: chained state (3,); :ivar r: reference (3,) (None for j = -1); :ivar u: the
        input as on the ``control`` topic (u1, u2, u3); :ivar fhat: the estimate;
        :ivar truth: F + d (NaN when not recorded); :ivar gap: samples since the entry
        before (a real-time plant that caught up after a late tick published only its last
        state); :ivar answered: the state's own command came (real time: False counts as a
        missed command).
    """

    j: int
    z: np.ndarray
    r: Optional[np.ndarray]
    u: np.ndarray
    fhat: float
    truth: float = math.nan
    gap: int = 1
    answered: bool = True


def sample_index(t: float, T: float) -> int:
    """Return the sample index k = round(t / T) of a lockstep stamp t [s]."""
    return int(round(t / T))


class LockstepPairing:
    """
    Lockstep messages keyed by sample index; sample k is final when every topic has one.

    :param truth: whether ``truth`` is part of a sample (a bag without it: NaN is used).
    """

    def __init__(self, truth: bool = True):
        self.names = NAMES if truth else NAMES[:4]
        self.tables: Dict[str, Dict[int, Any]] = {name: {} for name in self.names}
        self.count = 0          # samples handed on (k = 0 .. count - 1)
        self.resent = 0         # messages of a sample already recorded (the plant re-sends)

    def add(self, name: str, k: int, value: Any) -> None:
        """Record the ``name`` message of sample k (a re-sent one: counted, the first kept)."""
        table = self.tables[name]
        if k < self.count or k in table:
            self.resent += 1
            return
        table[k] = value

    def value(self, name: str, k: int) -> Any:
        """Return the recorded ``name`` of sample k not yet handed on, or None."""
        return self.tables[name].get(k)

    def take(self) -> List[Sample]:
        """Return the samples that became final, in order, and forget them."""
        out = []
        k = self.count
        while all(k in table for table in self.tables.values()):
            values = {name: table.pop(k) for name, table in self.tables.items()}
            out.append(Sample(k, values['state'], values['reference'], values['control'],
                              values['estimate'], values.get('truth', math.nan)))
            k += 1
        self.count = k
        return out

    def retained(self) -> int:
        """Return how many messages are held (those of samples not final yet)."""
        return sum(len(table) for table in self.tables.values())


class RealtimePairing:
    """
    Real-time messages paired by each state's stamp (see the module docstring).

    :param T: the sample time [s].
    :param unicycle: the plant reports (v, omega): mapped to chained inputs at each state.
    :param truth: ``truth`` is recorded (False on the radio path: NaN, commands only).
    """

    def __init__(self, T: float, unicycle: bool, truth: bool = True):
        self.T = T
        self.unicycle = unicycle
        self.truth = truth
        self.t0: Optional[float] = None
        self.count = 0                  # samples handed on
        self.newest_reference: Optional[np.ndarray] = None
        self._pending: Deque[int] = deque()     # state stamps not handed on, in order
        self._states: Dict[int, np.ndarray] = {}
        self._controls: Dict[int, np.ndarray] = {}
        self._estimates: Dict[int, float] = {}
        self._truths: Dict[int, float] = {}
        self._applied: Dict[int, np.ndarray] = {}
        self._ref_stamps: List[int] = []        # sorted
        self._refs: Dict[int, np.ndarray] = {}
        self._started = False                   # the patrol's first state is known
        self._last_stamp: Optional[int] = None   # the state of the entry handed on last
        self._u_prev = np.zeros(3)
        self._fhat_prev = 0.0
        self._out: List[Sample] = []

    # ---------------------------------------------------------------- the messages
    def add_state(self, stamp: int, z: np.ndarray) -> None:
        """Record a state (``stamp`` [ns])."""
        if stamp not in self._states:
            self._pending.append(stamp)
        self._states[stamp] = z
        self._advance(False)

    def add_control(self, stamp: int, u: np.ndarray) -> None:
        """Record a command (stamped with the state it answers, or the controller's time)."""
        self._controls[stamp] = u
        self._advance(False)

    def add_reference(self, stamp: int, r: np.ndarray) -> None:
        """Record a reference sample (a re-sent stamp keeps its newest value)."""
        if stamp not in self._refs:
            if not self._ref_stamps or stamp > self._ref_stamps[-1]:
                self._ref_stamps.append(stamp)
            else:
                bisect.insort(self._ref_stamps, stamp)
        self._refs[stamp] = r
        self.newest_reference = r
        self._advance(False)

    def add_preview(self, k: float, t: float) -> None:
        """Record a preview's (k, t_k): the first with k >= 1 gives t_0."""
        if self.t0 is None and k >= 1:
            self.t0 = t - k * self.T
            self._advance(False)

    def add_estimate(self, t: float, fhat: float) -> None:
        """Record an estimate of the state stamped t [s]."""
        self._estimates[int(round(t / PAIR_SEC))] = fhat
        self._advance(False)

    def add_truth(self, t: float, value: float, applied: Optional[np.ndarray]) -> None:
        """Record a truth of the state stamped t [s] (and the input integrated up to it)."""
        key = int(round(t / PAIR_SEC))
        self._truths[key] = value
        if applied is not None:
            self._applied[key] = applied
        self._advance(False)

    def take(self) -> List[Sample]:
        """Return the samples that became final (sample -1 first), in order."""
        out, self._out = self._out, []
        return out

    def finish(self) -> List[Sample]:
        """Close every sample whose state is in (the run is over); return them."""
        self._advance(True)
        return self.take()

    def retained(self) -> int:
        """Return how many messages are held (those of samples not final yet)."""
        return (len(self._pending) + len(self._controls) + len(self._estimates) +
                len(self._truths) + len(self._applied) + len(self._refs))

    # ---------------------------------------------------------------- pairing
    @staticmethod
    def _lookup(table, stamp: int):
        key = int(round(stamp * 1e-9 / PAIR_SEC))
        for candidate in (key, key - 1, key + 1):
            if candidate in table:
                return table[candidate]
        return None

    def _applied_after(self, index: int) -> Optional[np.ndarray]:
        """Return the chained input the robot got after state ``_pending[index]``, if known."""
        if index + 1 >= len(self._pending):
            return None
        applied = self._lookup(self._applied, self._pending[index + 1])
        if applied is None:
            return None
        if not self.unicycle:
            return np.array(applied, float)
        z = self._states[self._pending[index]]
        return np.append(command_to_chained(z[1], applied[:2]), 0.0)

    def _ready(self, index: int) -> bool:
        """Return whether everything state ``_pending[index]`` pairs with is in."""
        if index + 1 >= len(self._pending):
            return False
        stamp = self._pending[index]
        # Its own command too, though the input is the applied one when truth is there: a
        # state whose command never comes (a watchdog stop is stamped with the controller's
        # time, never a state's) waits WINDOW states, and then counts as missed.
        if stamp not in self._controls or self._lookup(self._estimates, stamp) is None:
            return False
        if not self._ref_stamps or self._ref_stamps[-1] <= stamp:
            return False
        if not self.truth:
            return True
        return (self._lookup(self._truths, stamp) is not None and
                self._lookup(self._applied, self._pending[index + 1]) is not None)

    def _advance(self, final: bool) -> None:
        if self.t0 is None:
            self._bound_before_start()
            return
        if not self._started:
            if not self._pending:
                return
            start = int(round(self.t0 * 1e9)) - 1000    # 1 us: t_0 itself is in
            first = bisect.bisect_left(self._pending, start)
            if first >= len(self._pending):
                self._bound_before_start()
                return
            # Sample -1 needs sample 0's pairing (the input reported with state 0).
            if not (final or self._ready(first) or len(self._pending) - first > WINDOW):
                return
            self._start(first)
        while self._pending:
            if not (self._ready(0) or len(self._pending) > WINDOW):
                if not final or (len(self._pending) == 1 and
                                 self._pending[0] not in self._controls):
                    return      # at the end, a last state without its command is not in
            self._emit()

    def _start(self, first: int) -> None:
        """Hand on sample -1 and forget the states before the patrol."""
        u_before = self._applied_after(first - 1) if first >= 1 else None
        before = self._pending[first - 1] if u_before is not None else None
        if before is None:
            # Without that report, the newest answered state before the patrol.
            for index in range(first - 1, -1, -1):
                if self._pending[index] in self._controls:
                    before = self._pending[index]
                    u_before = self._controls[before]
                    break
        self._last_stamp = before
        if before is not None:
            fhat = self._lookup(self._estimates, before)
            self._u_prev, self._fhat_prev = u_before, 0.0 if fhat is None else fhat
            self._out.append(Sample(-1, self._states[before], None, self._u_prev,
                                    self._fhat_prev))
        for _ in range(first):
            self._forget(self._pending.popleft())
        self._started = True

    def _emit(self) -> None:
        """Hand on the sample of the oldest pending state."""
        stamp = self._pending[0]
        u = self._controls.get(stamp)
        answered = u is not None
        applied = self._applied_after(0)
        # Without the plant's report (the radio path) the input of this entry is the
        # command answering its state, and the one before answered the state before: a
        # sample without a state between them (a SEAL tick) makes them two apart.
        last, self._last_stamp = self._last_stamp, stamp
        gap = 1 if last is None else max(1, int(round((stamp - last) / (self.T * 1e9))))
        if applied is not None:
            u = applied
            gap = max(1, int(round((self._pending[1] - stamp) / (self.T * 1e9))))
        elif u is None:
            u = self._u_prev
        fhat = self._lookup(self._estimates, stamp)
        fhat = self._fhat_prev if fhat is None else fhat
        truth = self._lookup(self._truths, stamp) if self.truth else None
        self._out.append(Sample(self.count, self._states[stamp], self._reference_at(stamp), u,
                                fhat, math.nan if truth is None else truth, gap,
                                answered))
        self.count += 1
        self._u_prev, self._fhat_prev = u, fhat
        self._forget(self._pending.popleft())

    def _reference_at(self, stamp: int) -> np.ndarray:
        """Return the reference at a state's time, interpolated between its samples."""
        stamps = self._ref_stamps
        if not stamps:
            return np.zeros(3)
        t = stamp * 1e-9
        i = bisect.bisect_right(stamps, stamp)
        if i == 0:
            return self._refs[stamps[0]]
        if i == len(stamps):
            return self._refs[stamps[-1]]
        t_a, t_b = stamps[i - 1] * 1e-9, stamps[i] * 1e-9
        r_a, r_b = self._refs[stamps[i - 1]], self._refs[stamps[i]]
        w = (t - t_a) / (t_b - t_a) if t_b > t_a else 0.0
        return r_a + w * (r_b - r_a)

    def _forget(self, stamp: int) -> None:
        """Drop a handed-on (or pre-patrol) state and what only it and older ones pair."""
        del self._states[stamp]
        for old in [s for s in self._controls if s <= stamp]:
            del self._controls[old]
        key = int(round(stamp * 1e-9 / PAIR_SEC)) + 1
        for table in (self._estimates, self._truths, self._applied):
            for old in [k for k in table if k <= key]:
                del table[old]
        # The reference at or before the next state's time is the left end of its interval.
        keep = bisect.bisect_right(self._ref_stamps, stamp) - 1
        if keep > 0:
            for old in self._ref_stamps[:keep]:
                del self._refs[old]
            del self._ref_stamps[:keep]

    def _bound_before_start(self) -> None:
        """Before the patrol starts, keep only the newest WINDOW states and their messages."""
        while len(self._pending) > WINDOW:
            self._forget(self._pending.popleft())
